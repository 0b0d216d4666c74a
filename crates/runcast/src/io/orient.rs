//! Bringing a volume's index axes to the renderer's orientation.
//!
//! The default camera looks along +y with +z up and +x to the right of the image (camera.rs), so
//! a head is upright and facing the viewer when index x runs to the patient's left, y to the
//! back and z up: the LPS patient frame of DICOM and ITK. Readers hand over the direction of
//! each index axis in LPS; axes are flipped and, for axis-aligned data acquired in another plane
//! (sagittal, coronal), reordered to match. Nothing is resampled: oblique data keeps its grid
//! and is drawn with its axes matched to the nearest patient axes, and the metadata says so.

use crate::error::{Error, Result};
use crate::volume::Scalars;

/// What the reader found, for `runcast info`, and how the data was rearranged.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Plan {
    /// Output axis `o` is source axis `src_of[o]`.
    pub src_of: [usize; 3],
    /// Indexed by source axis: reverse it.
    pub flip: [bool; 3],
    /// Largest angle between an index axis and its nearest patient axis, in degrees.
    pub oblique_deg: f64,
    /// Letters each source axis points to, e.g. "RAS".
    pub code: String,
}

impl Plan {
    pub fn is_identity(&self) -> bool {
        self.src_of == [0, 1, 2] && self.flip == [false; 3]
    }
}

/// Plans the rearrangement for index-axis directions `axes[i]` in LPS, or `None` if they are
/// degenerate (zero, non-finite, or not spanning a volume). Each index axis goes to a patient axis of its own, the
/// assignment nearest overall (the largest sum of |cos|), so that axes at exactly 45° to
/// two patient axes still get one each; ties go to index order.
pub(crate) fn plan(axes: [[f64; 3]; 3]) -> Option<Plan> {
    let mut unit = [[0.0f64; 3]; 3];
    for (u, a) in unit.iter_mut().zip(&axes) {
        let len = a.iter().map(|x| x * x).sum::<f64>().sqrt();
        if !len.is_finite() || len < 1e-12 {
            return None;
        }
        *u = a.map(|x| x / len);
    }
    // Parallel or coplanar axes span no volume.
    let [a, b, c] = unit;
    let det = a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
        + a[2] * (b[0] * c[1] - b[1] * c[0]);
    if det.abs() <= 1e-6 {
        return None;
    }
    const PERMS: [[usize; 3]; 6] = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    let score = |p: &[usize; 3]| (0..3).map(|i| unit[i][p[i]].abs()).sum::<f64>();
    let mut best = PERMS[0];
    for p in &PERMS[1..] {
        // Strictly better only (with a margin for rounding), so ties keep index order.
        if score(p) > score(&best) + 1e-9 {
            best = *p;
        }
    }
    let mut src_of = [usize::MAX; 3];
    let mut flip = [false; 3];
    let mut worst_cos: f64 = 1.0;
    let mut code = String::new();
    for (i, &k) in best.iter().enumerate() {
        let c = unit[i][k];
        src_of[k] = i;
        flip[i] = c < 0.0;
        worst_cos = worst_cos.min(c.abs());
        code.push(match (k, c < 0.0) {
            (0, false) => 'L',
            (0, true) => 'R',
            (1, false) => 'P',
            (1, true) => 'A',
            (2, false) => 'S',
            _ => 'I',
        });
    }
    let oblique_deg = worst_cos.clamp(-1.0, 1.0).acos().to_degrees();
    Some(Plan {
        src_of,
        flip,
        oblique_deg,
        code,
    })
}

/// Applies `plan` to dims, spacing and data; returns the new ones and a line for the metadata.
pub(crate) fn apply(
    plan: &Plan,
    dims: [usize; 3],
    spacing: [f32; 3],
    scalars: Scalars,
) -> Result<([usize; 3], [f32; 3], Scalars, String)> {
    let n = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    if n != Some(scalars.len()) {
        return Err(Error::format(format!(
            "dimensions {}x{}x{} do not match {} voxels",
            dims[0],
            dims[1],
            dims[2],
            scalars.len()
        )));
    }
    let out_dims = plan.src_of.map(|a| dims[a]);
    let out_spacing = plan.src_of.map(|a| spacing[a]);
    let scalars = match scalars {
        Scalars::U8(v) => Scalars::U8(rearrange(v, dims, plan)?),
        Scalars::U16(v) => Scalars::U16(rearrange(v, dims, plan)?),
        Scalars::I16(v) => Scalars::I16(rearrange(v, dims, plan)?),
        Scalars::F32(v) => Scalars::F32(rearrange(v, dims, plan)?),
    };
    Ok((out_dims, out_spacing, scalars, describe(plan)))
}

fn describe(plan: &Plan) -> String {
    let axis = ['x', 'y', 'z'];
    let flipped: Vec<String> = (0..3)
        .filter(|&i| plan.flip[i])
        .map(|i| axis[i].to_string())
        .collect();
    let mut s = format!("file axes point {}", plan.code);
    if plan.is_identity() {
        s.push_str(", as rendered");
    } else {
        s.push_str("; rendered as LPS");
        if plan.src_of != [0, 1, 2] {
            let order: String = plan.src_of.iter().map(|&a| axis[a]).collect();
            s.push_str(&format!(", axes reordered (file {order} → x y z)"));
        }
        if !flipped.is_empty() {
            s.push_str(&format!(", {} flipped", flipped.join(" and ")));
        }
    }
    if plan.oblique_deg > 0.5 {
        s.push_str(&format!(
            "; not axis-aligned (oblique by up to {:.1}°): drawn on the index grid, not resampled",
            plan.oblique_deg
        ));
    }
    s
}

/// Reverses `v`, of dimensions `d`, along the axes `flip` names.
fn flip_in_place<T>(v: &mut [T], d: [usize; 3], flip: [bool; 3]) {
    let (nx, ny, nz) = (d[0], d[1], d[2]);
    let slice = nx * ny;
    if slice == 0 || nz == 0 || v.len() != slice * nz {
        return;
    }
    if flip[0] {
        v.chunks_exact_mut(nx).for_each(<[T]>::reverse);
    }
    if flip[1] {
        for s in v.chunks_exact_mut(slice) {
            for y in 0..ny / 2 {
                let (a, b) = s.split_at_mut((ny - 1 - y) * nx);
                a[y * nx..(y + 1) * nx].swap_with_slice(&mut b[..nx]);
            }
        }
    }
    if flip[2] {
        for z in 0..nz / 2 {
            let (a, b) = v.split_at_mut((nz - 1 - z) * slice);
            a[z * slice..(z + 1) * slice].swap_with_slice(&mut b[..slice]);
        }
    }
}

/// `v` in the plan's order: as it is where the plan changes nothing, flipped in place where
/// it only flips, else a copy in memory reserved first (an error, not an abort, where there
/// is none).
fn rearrange<T: Copy>(mut v: Vec<T>, d: [usize; 3], plan: &Plan) -> Result<Vec<T>> {
    if plan.is_identity() {
        return Ok(v);
    }
    if plan.src_of == [0, 1, 2] {
        // Flips alone are swaps in place: most NIfTI files are RAS, flipped in x and y.
        flip_in_place(&mut v, d, plan.flip);
        return Ok(v);
    }
    copied(&v, d, plan)
}

/// `v` in the plan's order, as a copy.
fn copied<T: Copy>(v: &[T], d: [usize; 3], plan: &Plan) -> Result<Vec<T>> {
    let stride = [1usize, d[0], d[0] * d[1]];
    let od = plan.src_of.map(|a| d[a]);
    let mut start = 0usize;
    let mut step = [0isize; 3];
    for (s, &a) in step.iter_mut().zip(&plan.src_of) {
        if plan.flip[a] {
            start += (d[a] - 1) * stride[a];
            *s = -(stride[a] as isize);
        } else {
            *s = stride[a] as isize;
        }
    }
    let mut out = super::room_for(v.len(), "the volume turned to LPS")?;
    for z in 0..od[2] {
        for y in 0..od[1] {
            let base = start as isize + z as isize * step[2] + y as isize * step[1];
            out.extend((0..od[0]).map(|x| v[(base + x as isize * step[0]) as usize]));
        }
    }
    Ok(out)
}

/// Direction cosines as written in RAS (NIfTI) turned into LPS.
pub(crate) fn ras_to_lps(axes: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
    axes.map(|a| [-a[0], -a[1], a[2]])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_and_flips() {
        let p = plan([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]).unwrap();
        assert!(p.is_identity());
        assert_eq!(p.code, "LPS");
        // NIfTI's usual RAS: x and y flip.
        let p = plan(ras_to_lps([
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
        ]))
        .unwrap();
        assert_eq!(p.flip, [true, true, false]);
        assert_eq!(p.code, "RAS");
        let v: Vec<u8> = (0..8).collect();
        let (d, _, s, text) = apply(&p, [2, 2, 2], [1.0; 3], Scalars::U8(v)).unwrap();
        assert_eq!(d, [2, 2, 2]);
        let Scalars::U8(s) = s else { panic!() };
        assert_eq!(s, [3, 2, 1, 0, 7, 6, 5, 4]);
        assert!(text.contains("x and y flipped"), "{text}");
    }

    /// Flips done in place are the flips of a copy, for every combination of axes.
    #[test]
    fn flips_in_place_match_copies() {
        let d = [3, 4, 5];
        let v: Vec<u16> = (0..60).collect();
        for k in 0..8 {
            let mut p = plan([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]).unwrap();
            p.flip = [k & 1 != 0, k & 2 != 0, k & 4 != 0];
            let mut w = v.clone();
            flip_in_place(&mut w, d, p.flip);
            assert_eq!(w, copied(&v, d, &p).unwrap(), "flips {:?}", p.flip);
            assert_eq!(rearrange(v.clone(), d, &p).unwrap(), w);
        }
    }

    #[test]
    fn sagittal_is_reordered_and_oblique_reported() {
        // Index x runs anterior→posterior, y superior→inferior, z right→left (a sagittal stack).
        let p = plan([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]).unwrap();
        assert_eq!(p.src_of, [2, 0, 1]);
        assert_eq!(p.flip, [false, true, false]);
        let v: Vec<u16> = (0..24).collect();
        let (d, sp, s, _) = apply(&p, [2, 3, 4], [1.0, 2.0, 3.0], Scalars::U16(v)).unwrap();
        assert_eq!(d, [4, 2, 3]);
        assert_eq!(sp, [3.0, 1.0, 2.0]);
        let Scalars::U16(s) = s else { panic!() };
        // Output (0,0,0): source x=0, y=last (flipped), z=0 → index 0 + 2*2 = 4.
        assert_eq!(s[0], 4);
        // Output x steps along source z (stride 6).
        assert_eq!(s[1], 10);
        let t = 10f64.to_radians();
        let p = plan([
            [t.cos(), t.sin(), 0.0],
            [-t.sin(), t.cos(), 0.0],
            [0.0, 0.0, 1.0],
        ])
        .unwrap();
        assert!(p.is_identity());
        assert!(
            describe(&p).contains("oblique by up to 10.0°"),
            "{}",
            describe(&p)
        );
        // Exactly 45° to two patient axes: each index axis still gets one (it was taken as
        // degenerate, both going to the same one).
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let p = plan([[h, h, 0.0], [-h, h, 0.0], [0.0, 0.0, 2.0]]).unwrap();
        assert!(p.is_identity(), "{:?}", p.src_of);
        assert!((p.oblique_deg - 45.0).abs() < 1e-6);
        let p = plan([[h, -h, 0.0], [h, h, 0.0], [0.0, 0.0, 1.0]]).unwrap();
        assert_eq!((p.src_of, p.flip), ([0, 1, 2], [false; 3]));
        assert!(plan([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]).is_none());
        assert!(plan([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]]).is_none());
        assert!(plan([[0.0; 3], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]).is_none());
    }
}
