//! Ray–box clipping, samples at a fixed step on a global lattice along each ray, trilinear
//! interpolation and central-difference gradients.
//!
//! Sample k of a ray sits at t = (span.first + k) · step: a lattice fixed by the ray, not by
//! where it enters the box, so two bricks of one volume sample a ray at the same points.

use crate::camera::Ray;
use crate::error::{Error, Result};
use crate::volume::{Domain, Scalars, Volume};
use glam::{Vec3, Vec4};

/// The stretch of one ray inside the volume: samples `first .. first + count` of its lattice.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Span {
    pub first: i64,
    pub count: u32,
}

/// Samples a volume along rays. Cheap to create; holds only a borrow of the volume.
#[derive(Clone, Copy)]
pub struct Sampler<'a> {
    vol: &'a Volume,
    step: f32,
    inv_spacing: Vec3,
    spacing: Vec3,
    box_max: Vec3,
    hi: [f32; 3],
    /// Per axis: the last cell's first voxel, so that a cell's far corner stays inside.
    last_cell: [u32; 3],
    stride: [usize; 3],
    /// Per axis: from a cell's first corner to its far one (0 on an axis one voxel thick).
    corner: [usize; 3],
    domain: Domain,
    /// Whether [`Self::trilinear4`] may be used: its cell indices go through `f32`, exact
    /// only for axes of up to 2^24 voxels.
    wide: bool,
}

/// The most samples a ray may take: a 2048³ volume at a twentieth of a voxel takes 71,000.
pub const MAX_RAY_SAMPLES: f32 = 100_000.0;

impl<'a> Sampler<'a> {
    /// `step` is in world units; `None` means one voxel of the smallest spacing.
    pub fn new(vol: &'a Volume, step: Option<f32>) -> Result<Self> {
        let sp = vol.spacing();
        let min_sp = sp.iter().copied().fold(f32::INFINITY, f32::min);
        let step = step.unwrap_or(min_sp);
        if !(step.is_finite() && step >= min_sp * 0.05 && step <= min_sp * 64.0) {
            return Err(Error::Invalid(format!(
                "step {step} must be within 0.05..64 times the smallest spacing ({min_sp})"
            )));
        }
        // The longest ray, along the diagonal, at this step: a header's slip of units (a
        // spacing of 1e-6 beside 1) would make it millions of samples and a render that never
        // ends.
        // In f64: the square of a huge extent overflows f32.
        let diagonal = vol
            .extent()
            .iter()
            .map(|&e| e as f64 * e as f64)
            .sum::<f64>()
            .sqrt()
            .min(f32::MAX as f64) as f32;
        if diagonal / step > MAX_RAY_SAMPLES {
            // A larger step helps only if one within the step's range is enough.
            let fix = if diagonal / (min_sp * 64.0) <= MAX_RAY_SAMPLES {
                // The quotient rounds: up to the first step this check accepts.
                let mut least = (diagonal / MAX_RAY_SAMPLES).max(min_sp * 0.05);
                while diagonal / least > MAX_RAY_SAMPLES {
                    least = f32::from_bits(least.to_bits() + 1);
                }
                format!("correct the spacing with --spacing, or take a step of at least {least}")
            } else {
                "correct the spacing with --spacing (no step is large enough)".to_string()
            };
            return Err(Error::Invalid(format!(
                "rays through this volume would take up to {:.3e} samples at step {step} (at most \
                 {MAX_RAY_SAMPLES}): its spacing {sp:?} makes it {:.3e} steps of the smallest \
                 side across; {fix}",
                diagonal / step,
                diagonal / min_sp
            )));
        }
        let d = vol.dims();
        let stride = [1, d[0], d[0] * d[1]];
        Ok(Sampler {
            vol,
            step,
            inv_spacing: Vec3::ONE / Vec3::from(sp),
            spacing: Vec3::from(sp),
            box_max: Vec3::from(vol.extent()),
            hi: std::array::from_fn(|i| (d[i] - 1) as f32),
            last_cell: std::array::from_fn(|i| (d[i].saturating_sub(2)) as u32),
            stride,
            corner: std::array::from_fn(|i| if d[i] >= 2 { stride[i] } else { 0 }),
            domain: vol.domain(),
            wide: d.iter().all(|&n| n <= 1 << 24),
        })
    }

    pub fn step(&self) -> f32 {
        self.step
    }
    /// Step relative to the smallest spacing: the exponent of opacity correction.
    pub fn step_ratio(&self) -> f32 {
        let sp = self.vol.spacing();
        self.step / sp.iter().copied().fold(f32::INFINITY, f32::min)
    }
    pub fn volume(&self) -> &'a Volume {
        self.vol
    }
    pub fn domain(&self) -> Domain {
        self.domain
    }

    /// Clips a ray against the volume box.
    pub fn span(&self, ray: &Ray) -> Span {
        let mut t0 = 0.0f32;
        let mut t1 = f32::INFINITY;
        for a in 0..3 {
            let o = ray.origin[a];
            let d = ray.dir[a];
            let (lo, hi) = (0.0, self.box_max[a]);
            if d.abs() < 1e-12 {
                // A ten-thousandth of a voxel: in scale with volumes of any size.
                let tol = 1e-4 * self.spacing[a];
                if o < lo - tol || o > hi + tol {
                    return Span::default();
                }
            } else {
                let inv = 1.0 / d;
                let (mut a0, mut a1) = ((lo - o) * inv, (hi - o) * inv);
                if a0 > a1 {
                    std::mem::swap(&mut a0, &mut a1);
                }
                t0 = t0.max(a0);
                t1 = t1.min(a1);
            }
        }
        // Negated so that NaN bounds (a ray parallel to a slab) count as a miss too.
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(t1 >= t0) || !t1.is_finite() {
            return Span::default();
        }
        let first = (t0 / self.step).ceil() as i64;
        let last = (t1 / self.step).floor() as i64;
        if last < first {
            return Span::default();
        }
        Span {
            first,
            count: (last - first + 1).min(u32::MAX as i64) as u32,
        }
    }

    /// Index-space position of sample `k` of the lattice (absolute lattice index).
    #[inline(always)]
    pub fn position(&self, ray: &Ray, k: i64) -> Vec3 {
        (ray.origin + ray.dir * (k as f32 * self.step)) * self.inv_spacing
    }

    /// Appends the span's samples, in domain units (not yet quantised), to `out`.
    pub fn samples(&self, ray: &Ray, span: Span, out: &mut Vec<f32>) {
        out.reserve(span.count as usize);
        let (s, o) = (self.domain.scale as f32, self.domain.offset as f32);
        match self.vol.scalars() {
            Scalars::U8(d) => self.fill(d, ray, span, out, |v| v),
            Scalars::U16(d) => self.fill(d, ray, span, out, |v| v),
            Scalars::I16(d) => self.fill(d, ray, span, out, |v| v),
            Scalars::F32(d) => self.fill(d, ray, span, out, |v| v * s + o),
        }
    }

    #[inline(always)]
    fn fill<T: Copy + Into<f32>>(
        &self,
        d: &[T],
        ray: &Ray,
        span: Span,
        out: &mut Vec<f32>,
        map: impl Fn(f32) -> f32,
    ) {
        let n = span.count as i64;
        let mut k = 0;
        while self.wide && k + 4 <= n {
            out.extend(self.trilinear4(d, ray, span.first + k).to_array().map(&map));
            k += 4;
        }
        for k in k..n {
            let p = self.position(ray, span.first + k);
            out.push(map(self.trilinear(d, p)));
        }
    }

    /// Interpolated value at an index-space position, in data units.
    #[inline(always)]
    pub fn value_at(&self, p: Vec3) -> f32 {
        match self.vol.scalars() {
            Scalars::U8(d) => self.trilinear(d, p),
            Scalars::U16(d) => self.trilinear(d, p),
            Scalars::I16(d) => self.trilinear(d, p),
            Scalars::F32(d) => self.trilinear(d, p),
        }
    }

    #[inline(always)]
    fn trilinear<T: Copy + Into<f32>>(&self, d: &[T], p: Vec3) -> f32 {
        let mut base = 0usize;
        let mut f = [0f32; 3];
        for a in 0..3 {
            let x = p[a].clamp(0.0, self.hi[a]);
            // The last cell is [hi-1, hi]: clamp the cell index so i0 + 1 stays inside.
            let i0 = (x as u32).min(self.last_cell[a]);
            f[a] = x - i0 as f32;
            base += i0 as usize * self.stride[a];
        }
        cell(d, base, self.corner, f)
    }

    /// Samples `k..k + 4` of the ray's lattice: lane by lane the arithmetic of
    /// [`Self::position`] and [`Self::trilinear`], so the values are the same to the bit.
    /// Building a run image spends most of its time here. Each corner of the four cells is
    /// read into one vector, which the compiler builds in an integer register for integer
    /// voxels and converts at once; the blend is then seven vector steps for four samples.
    #[inline(always)]
    fn trilinear4<T: Copy + Into<f32>>(&self, d: &[T], ray: &Ray, k: i64) -> Vec4 {
        let p = self.axes4(ray, k);
        let mut base = [0usize; 4];
        let mut f = [Vec4::ZERO; 3];
        for (a, fa) in f.iter_mut().enumerate() {
            let x = p[a].max(Vec4::ZERO).min(Vec4::splat(self.hi[a]));
            // x ≥ 0 and the last cell an integer: truncating x clamped to it is the clamped
            // truncation, in one vector conversion each way.
            let i0 = truncate(x.min(Vec4::splat(self.last_cell[a] as f32)));
            *fa = x - i0.as_vec4();
            for (b, i) in base.iter_mut().zip(i0.to_array()) {
                *b += i as usize * self.stride[a];
            }
        }
        let [ox, oy, oz] = self.corner;
        let quad = ox
            .checked_add(oy)
            .and_then(|s| s.checked_add(oz))
            .and_then(|span| Quad::new(d, base, span));
        let Some(quad) = quad else {
            // Not reached: the cells are clamped inside the volume.
            let fl = f.map(|v| v.to_array());
            return Vec4::from_array(std::array::from_fn(|l| {
                cell(d, base[l], self.corner, [fl[0][l], fl[1][l], fl[2][l]])
            }));
        };
        let corner = |k: usize| quad.corner(k);
        let (yz, zx, yx) = (oz + oy, oz + ox, oy + ox);
        interpolate([0, ox, oy, yx, oz, zx, yz, yz + ox].map(corner), f)
    }

    /// Whether the four-at-a-time calls ([`Self::positions4`], [`Self::values4`],
    /// [`Self::gradients`]) take their vector path on this volume.
    pub fn wide(&self) -> bool {
        self.wide
    }

    /// [`Self::position`] of samples `k..k + 4`, as the four-at-a-time calls compute them.
    #[inline(always)]
    pub fn positions4(&self, ray: &Ray, k: i64) -> [Vec3; 4] {
        by_lane(self.axes4(ray, k))
    }

    /// The index-space positions of samples `k..k + 4`, an axis to a vector: lane by lane the
    /// arithmetic of [`Self::position`].
    #[inline(always)]
    fn axes4(&self, ray: &Ray, k: i64) -> [Vec4; 3] {
        let t = Vec4::new(k as f32, (k + 1) as f32, (k + 2) as f32, (k + 3) as f32) * self.step;
        std::array::from_fn(|a| {
            (Vec4::splat(ray.origin[a]) + Vec4::splat(ray.dir[a]) * t) * self.inv_spacing[a]
        })
    }

    /// [`Self::value_at`] at samples `k..k + 4` of the ray's lattice, in data units, to the
    /// bit (one at a time where [`Self::wide`] is false).
    #[inline]
    pub fn values4(&self, ray: &Ray, k: i64) -> Vec4 {
        if !self.wide {
            return Vec4::from_array(std::array::from_fn(|l| {
                self.value_at(self.position(ray, k + l as i64))
            }));
        }
        match self.vol.scalars() {
            Scalars::U8(d) => self.trilinear4(d, ray, k),
            Scalars::U16(d) => self.trilinear4(d, ray, k),
            Scalars::I16(d) => self.trilinear4(d, ray, k),
            Scalars::F32(d) => self.trilinear4(d, ray, k),
        }
    }

    /// Appends the gradients ([`Self::gradient`]) at samples `first .. first + count` of the
    /// ray's lattice to `out`, four at a time where their cells allow, to the bit as one at
    /// a time. Shading a run image as it is built spends most of its time here.
    pub fn gradients(&self, ray: &Ray, first: i64, count: usize, out: &mut Vec<Vec3>) {
        out.reserve(count);
        match self.vol.scalars() {
            Scalars::U8(d) => self.fill_gradients(d, ray, first, count, out),
            Scalars::U16(d) => self.fill_gradients(d, ray, first, count, out),
            Scalars::I16(d) => self.fill_gradients(d, ray, first, count, out),
            Scalars::F32(d) => self.fill_gradients(d, ray, first, count, out),
        }
    }

    #[inline(always)]
    fn fill_gradients<T: Copy + Into<f32>>(
        &self,
        d: &[T],
        ray: &Ray,
        first: i64,
        count: usize,
        out: &mut Vec<Vec3>,
    ) {
        let n = count as i64;
        let mut k = 0;
        while self.wide && k + 4 <= n {
            out.extend(self.gradient4(d, ray, first + k));
            k += 4;
        }
        for k in k..n {
            out.push(self.gradient(self.position(ray, first + k)));
        }
    }

    /// Gradients at samples `k..k + 4`: where all four are inside (see
    /// [`Self::differences`]), their six cells each are blended four at a time, their
    /// corners read as in [`Self::trilinear4`].
    #[inline(always)]
    fn gradient4<T: Copy + Into<f32>>(&self, d: &[T], ray: &Ray, k: i64) -> [Vec3; 4] {
        let p = self.axes4(ray, k);
        let inside = (0..3).all(|a| {
            p[a].cmpge(Vec4::ONE).all()
                && (p[a] + Vec4::splat(2.0))
                    .cmple(Vec4::splat(self.hi[a]))
                    .all()
        });
        let [sx, sy, sz] = self.stride;
        // One slice per sample holding all six cells: from `sz` before its first corner to
        // the far corner of the cell `sz` after it.
        let reach = sz.checked_mul(2).and_then(|r| r.checked_add(sx + sy + sz));
        let windows = (inside && reach.is_some()).then(|| {
            let mut base = [0usize; 4];
            let mut f = [Vec4::ZERO; 3];
            for (a, fa) in f.iter_mut().enumerate() {
                // Inside, 1 <= p < 2^24: truncation is `as usize`.
                let i = truncate(p[a]);
                *fa = p[a] - i.as_vec4();
                for (b, i) in base.iter_mut().zip(i.to_array()) {
                    *b += i as usize * self.stride[a];
                }
            }
            let lo = base.map(|b| b.checked_sub(sz));
            let quad = match (lo, reach) {
                ([Some(a), Some(b), Some(c), Some(e)], Some(r)) => Quad::new(d, [a, b, c, e], r),
                _ => None,
            };
            quad.map(|q| (q, f))
        });
        let Some((quad, f)) = windows.flatten() else {
            return by_lane(p).map(|p| self.gradient(p));
        };
        let corner = |k: usize| quad.corner(k);
        let cell = |o: usize| {
            interpolate(
                [0, sx, sy, sy + sx, sz, sz + sx, sz + sy, sz + sy + sx].map(|c| corner(o + c)),
                f,
            )
        };
        let gx = cell(sz + sx) - cell(sz - sx);
        let gy = cell(sz + sy) - cell(sz - sy);
        let gz = cell(2 * sz) - cell(0);
        let two = 2.0 * self.spacing;
        by_lane([gx, gy, gz]).map(|g| g / two)
    }

    /// World-space gradient by central differences of the interpolated field, one voxel apart.
    pub fn gradient(&self, p: Vec3) -> Vec3 {
        let g = match self.vol.scalars() {
            Scalars::U8(d) => self.differences(d, p),
            Scalars::U16(d) => self.differences(d, p),
            Scalars::I16(d) => self.differences(d, p),
            Scalars::F32(d) => self.differences(d, p),
        };
        g / (2.0 * self.spacing)
    }

    /// `f(p + e) − f(p − e)` along each axis. Away from the border the six lookups are one
    /// voxel from `p` and share its cell's fractions and index, so they are computed once.
    #[inline(always)]
    fn differences<T: Copy + Into<f32>>(&self, d: &[T], p: Vec3) -> Vec3 {
        let inside = (0..3).all(|a| p[a] >= 1.0 && p[a] + 2.0 <= self.hi[a]);
        if !inside {
            let at = |q: Vec3| self.trilinear(d, q);
            return Vec3::new(
                at(p + Vec3::X) - at(p - Vec3::X),
                at(p + Vec3::Y) - at(p - Vec3::Y),
                at(p + Vec3::Z) - at(p - Vec3::Z),
            );
        }
        let i = [p.x as usize, p.y as usize, p.z as usize];
        let f = [p.x - i[0] as f32, p.y - i[1] as f32, p.z - i[2] as f32];
        let [sx, sy, sz] = self.stride;
        let base = i[0] + i[1] * sy + i[2] * sz;
        let cell = |b: usize| cell(d, b, self.stride, f);
        Vec3::new(
            cell(base + sx) - cell(base - sx),
            cell(base + sy) - cell(base - sy),
            cell(base + sz) - cell(base - sz),
        )
    }
}

/// Trilinear interpolation at fractions `f` in the cell whose first corner is voxel `b`, its
/// other corners `off` further along each axis. Callers keep the cell inside the volume
/// (`trilinear` clamps, `differences` checks first).
#[inline(always)]
fn cell<T: Copy + Into<f32>>(d: &[T], b: usize, off: [usize; 3], f: [f32; 3]) -> f32 {
    interpolate(corners(d, b, off), f)
}

/// The values at the corners of the cell whose first corner is voxel `b` (x fastest, then y,
/// then z), with one bounds check for the whole cell instead of one per corner.
#[inline(always)]
fn corners<T: Copy + Into<f32>>(d: &[T], b: usize, off: [usize; 3]) -> [f32; 8] {
    let [ox, oy, oz] = off;
    match d.get(b..=b + ox + oy + oz) {
        Some(c) => [0, ox, oy, oy + ox, oz, oz + ox, oz + oy, oz + oy + ox]
            .map(|k| c.get(k).map_or(0.0, |&v| v.into())),
        None => [0.0; 8],
    }
}

/// The trilinear blend of a cell's corners `g` (x fastest, then y, then z) at fractions `f`:
/// one formula for a sample (`f32`) and four (`Vec4`), so both round alike.
#[inline(always)]
fn interpolate<V>(g: [V; 8], f: [V; 3]) -> V
where
    V: Copy + std::ops::Add<Output = V> + std::ops::Sub<Output = V> + std::ops::Mul<Output = V>,
{
    let c00 = g[0] + (g[1] - g[0]) * f[0];
    let c10 = g[2] + (g[3] - g[2]) * f[0];
    let c01 = g[4] + (g[5] - g[4]) * f[0];
    let c11 = g[6] + (g[7] - g[6]) * f[0];
    let c0 = c00 + (c10 - c00) * f[1];
    let c1 = c01 + (c11 - c01) * f[1];
    c0 + (c1 - c0) * f[2]
}

/// Four 3-vectors from their x, y and z lanes.
#[inline(always)]
fn by_lane(v: [Vec4; 3]) -> [Vec3; 4] {
    let [x, y, z] = v.map(|a| a.to_array());
    std::array::from_fn(|l| Vec3::new(x[l], y[l], z[l]))
}

/// Four stretches of a volume (each sample's cell, or all six cells of its gradient), read
/// one value of all four at a time.
struct Quad<'a, T> {
    c: [&'a [T]; 4],
    /// Each stretch holds `span + 1` values.
    span: usize,
}

impl<'a, T: Copy + Into<f32>> Quad<'a, T> {
    /// The stretches of `span + 1` values from each of `starts`, if they all lie in `d`.
    #[inline(always)]
    fn new(d: &'a [T], starts: [usize; 4], span: usize) -> Option<Self> {
        let [a, b, c, e] = starts.map(|s| s.checked_add(span).and_then(|e| d.get(s..=e)));
        Some(Quad {
            c: [a?, b?, c?, e?],
            span,
        })
    }

    /// Value `k` (at most `span`) of each stretch, as one vector. For integer voxels the
    /// compiler builds it in an integer register and converts the four at once.
    #[inline(always)]
    fn corner(&self, k: usize) -> Vec4 {
        debug_assert!(k <= self.span);
        let k = k.min(self.span);
        let [a, b, c, e] = self.c;
        // SAFETY: each stretch holds `span + 1` values (`new`) and `k <= span`. Checked
        // reads, a branch per corner, made sampling about a tenth slower.
        unsafe {
            Vec4::new(
                (*a.get_unchecked(k)).into(),
                (*b.get_unchecked(k)).into(),
                (*c.get_unchecked(k)).into(),
                (*e.get_unchecked(k)).into(),
            )
        }
    }
}

/// `x` truncated to integers, for lanes in `0 ..= 2^24` (see [`Sampler::wide`]): one
/// conversion, where glam converts lane by lane with Rust's saturating casts.
#[inline(always)]
fn truncate(x: Vec4) -> glam::IVec4 {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: SSE2 is part of x86-64's baseline, and any 128 bits are four valid `i32`.
        let v: [i32; 4] =
            unsafe { std::mem::transmute(std::arch::x86_64::_mm_cvttps_epi32(x.into())) };
        glam::IVec4::from_array(v)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        x.as_ivec4()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::Scalars;

    #[test]
    fn rays_of_millions_of_samples_are_refused() {
        let vol = Volume::new([8; 3], [1e-6, 1.0, 1.0], Scalars::U8(vec![0; 512])).unwrap();
        let e = Sampler::new(&vol, None).err().unwrap().to_string();
        assert!(e.contains("--spacing") && e.contains("no step"), "{e}");
        // Where a step within its range would do, the message names the smallest, exactly as
        // printed (some quotients round to a step just short of it).
        for k in 0..40 {
            let sp = [
                1e-4,
                if k == 0 { 1.5 } else { 1.0 + 0.0137 * k as f32 },
                1.5,
            ];
            let near = Volume::new([64; 3], sp, Scalars::U8(vec![0; 1 << 18])).unwrap();
            let e = Sampler::new(&near, None).err().unwrap().to_string();
            let least: f32 = e.rsplit("at least ").next().unwrap().parse().unwrap();
            assert!(Sampler::new(&near, Some(least)).is_ok(), "{e}");
        }
        // The same file with its spacing given, and a thin slice in millimetres.
        let ok = vol.with_spacing([1.0; 3]).unwrap();
        assert!(Sampler::new(&ok, None).is_ok());
        let slice = Volume::new(
            [256, 256, 1],
            [5e-4, 5e-4, 1.0],
            Scalars::U8(vec![0; 65536]),
        );
        assert!(Sampler::new(&slice.unwrap(), None).is_ok());
    }

    /// Pseudo-random values below `m`, one per voxel of `n` voxels.
    fn noise(n: usize, m: usize) -> Vec<u16> {
        (0..n).map(|i| ((i * 7919) % m) as u16).collect()
    }

    fn ramp() -> Volume {
        // value = x + 10 y + 100 z on a 4x4x4 grid: trilinear reproduces it exactly.
        let mut d = Vec::new();
        for z in 0..4 {
            for y in 0..4 {
                for x in 0..4 {
                    d.push((x + 10 * y + 100 * z) as u16);
                }
            }
        }
        Volume::new([4, 4, 4], [1.0, 1.0, 2.0], Scalars::U16(d)).unwrap()
    }

    #[test]
    fn trilinear_is_exact_on_linear_field() {
        let v = ramp();
        let s = Sampler::new(&v, None).unwrap();
        assert!((s.value_at(Vec3::new(1.5, 2.25, 0.5)) - (1.5 + 22.5 + 50.0)).abs() < 1e-4);
        assert_eq!(s.value_at(Vec3::new(3.0, 3.0, 3.0)), 333.0);
        let g = s.gradient(Vec3::new(1.5, 1.5, 1.5));
        assert!((g - Vec3::new(1.0, 10.0, 50.0)).length() < 1e-3, "{g}");
    }

    #[test]
    fn gradient_inside_equals_six_lookups() {
        // Pseudo-random 9x8x7 volume: the shared-cell gradient agrees with six lookups, on the
        // border and inside.
        let (nx, ny, nz) = (9usize, 8usize, 7usize);
        let d = noise(nx * ny * nz, 1009);
        let v = Volume::new([nx, ny, nz], [1.0, 0.5, 2.0], Scalars::U16(d)).unwrap();
        let s = Sampler::new(&v, None).unwrap();
        let mut inside = 0;
        for k in 0..2000 {
            let t = |m: usize, n: usize| ((k * m) % 1000) as f32 / 1000.0 * n as f32 - 0.5;
            let p = Vec3::new(t(37, nx), t(61, ny), t(89, nz));
            let six = Vec3::new(
                s.value_at(p + Vec3::X) - s.value_at(p - Vec3::X),
                s.value_at(p + Vec3::Y) - s.value_at(p - Vec3::Y),
                s.value_at(p + Vec3::Z) - s.value_at(p - Vec3::Z),
            ) / (2.0 * s.spacing);
            let g = s.gradient(p);
            assert!(
                (g - six).length() <= 1e-3 * (1.0 + six.length()),
                "{p}: {g} vs {six}"
            );
            inside += (0..3).all(|a| p[a] >= 1.0 && p[a] + 2.0 <= s.hi[a]) as usize;
        }
        assert!(inside > 100, "{inside}");
    }

    #[test]
    fn spans_follow_the_lattice() {
        let v = ramp(); // extent 3 x 3 x 6
        let s = Sampler::new(&v, Some(1.0)).unwrap();
        let r = Ray {
            origin: Vec3::new(1.0, -2.5, 1.0),
            dir: Vec3::Y,
        };
        let sp = s.span(&r);
        assert_eq!(sp, Span { first: 3, count: 3 }); // t = 3, 4, 5 → y = 0.5, 1.5, 2.5
        let miss = Ray {
            origin: Vec3::new(10.0, -2.5, 1.0),
            dir: Vec3::Y,
        };
        assert_eq!(s.span(&miss).count, 0);
        let mut out = Vec::new();
        s.samples(&r, sp, &mut out);
        assert_eq!(out.len(), 3);
        assert!((out[0] - (1.0 + 5.0 + 50.0)).abs() < 1e-4);
    }

    /// Noisy volumes of every voxel type, `n` voxels a side but for `flat` (one voxel thick
    /// along z) and `thin` (along x).
    fn typed_volumes([nx, ny, nz]: [usize; 3]) -> Vec<(&'static str, Volume)> {
        let u = noise(nx * ny * nz, 4093);
        let v = |dims, sp, s| Volume::new(dims, sp, s).unwrap();
        vec![
            (
                "u16",
                v([nx, ny, nz], [1.0, 0.7, 1.9], Scalars::U16(u.clone())),
            ),
            (
                "u8",
                v(
                    [nx, ny, nz],
                    [1.0; 3],
                    Scalars::U8(u.iter().map(|&v| v as u8).collect()),
                ),
            ),
            (
                "i16",
                v(
                    [nx, ny, nz],
                    [0.8, 1.0, 1.3],
                    Scalars::I16(u.iter().map(|&v| v as i16 - 2000).collect()),
                ),
            ),
            (
                "f32",
                v(
                    [nx, ny, nz],
                    [1.0, 1.2, 1.0],
                    Scalars::F32(u.iter().map(|&v| v as f32 * 0.37).collect()),
                ),
            ),
            (
                "flat",
                v(
                    [nx, ny, 1],
                    [1.0; 3],
                    Scalars::F32(u[..nx * ny].iter().map(|&v| v as f32 * 0.37).collect()),
                ),
            ),
            // The cells' x corners are the same voxel.
            (
                "thin",
                v(
                    [1, ny, nz],
                    [1.0; 3],
                    Scalars::U8(u[..ny * nz].iter().map(|&v| v as u8).collect()),
                ),
            ),
        ]
    }

    /// 300 rays through the volume from all around it, with their spans.
    fn test_rays(s: &Sampler<'_>) -> impl Iterator<Item = (Ray, Span)> {
        let c = Vec3::from(s.volume().extent()) * 0.5;
        (0..300u32).map(move |k| {
            let a = k as f32 * 0.731;
            let b = k as f32 * 0.377;
            let dir = Vec3::new(a.cos() * b.cos(), a.sin() * b.cos(), b.sin()).normalize();
            let origin = c - dir * 20.0 + Vec3::new(a.sin(), b.cos(), 0.3) * 1.5;
            let ray = Ray { origin, dir };
            (ray, s.span(&ray))
        })
    }

    #[test]
    fn four_at_a_time_equals_one_at_a_time() {
        // Samples four at a time must be bit-identical to `value_at` at each sample's
        // position: every strategy and the direct ray caster rely on seeing the same samples.
        for (name, v) in typed_volumes([11, 9, 7]) {
            let s = Sampler::new(&v, Some(0.61)).unwrap();
            let mut n = 0;
            for (k, (ray, span)) in test_rays(&s).enumerate() {
                let mut out = Vec::new();
                s.samples(&ray, span, &mut out);
                assert_eq!(out.len(), span.count as usize);
                for (j, &got) in out.iter().enumerate() {
                    let p = s.position(&ray, span.first + j as i64);
                    let want = s.value_at(p);
                    let want = match v.scalars() {
                        Scalars::F32(_) => want * s.domain.scale as f32 + s.domain.offset as f32,
                        _ => want,
                    };
                    assert_eq!(got.to_bits(), want.to_bits(), "{name} ray {k} sample {j}");
                }
                // The direct ray caster's calls, four at a time.
                for j in (0..span.count as i64).step_by(4) {
                    let at = span.first + j;
                    let (ps, vs) = (s.positions4(&ray, at), s.values4(&ray, at).to_array());
                    for l in 0..4 {
                        let p = s.position(&ray, at + l as i64);
                        assert_eq!(
                            ps[l].to_array().map(f32::to_bits),
                            p.to_array().map(f32::to_bits)
                        );
                        assert_eq!(
                            vs[l].to_bits(),
                            s.value_at(p).to_bits(),
                            "{name} ray {k} sample {j}+{l}"
                        );
                    }
                }
                n += out.len();
            }
            assert!(n > 500, "{name}: {n}");
        }
    }

    #[test]
    fn gradients_four_at_a_time_equal_one_at_a_time() {
        // Shaded run images shade from `gradients`, the direct ray caster from `gradient`.
        for (name, v) in typed_volumes([12, 10, 9]) {
            let s = Sampler::new(&v, Some(0.43)).unwrap();
            let (mut n, mut wide) = (0, 0);
            for (k, (ray, span)) in test_rays(&s).enumerate() {
                let mut out = Vec::new();
                s.gradients(&ray, span.first, span.count as usize, &mut out);
                assert_eq!(out.len(), span.count as usize);
                for (j, &got) in out.iter().enumerate() {
                    let p = s.position(&ray, span.first + j as i64);
                    let want = s.gradient(p);
                    for a in 0..3 {
                        assert_eq!(
                            got[a].to_bits(),
                            want[a].to_bits(),
                            "{name} ray {k} sample {j}"
                        );
                    }
                    wide += usize::from((0..3).all(|a| p[a] >= 1.0 && p[a] + 2.0 <= s.hi[a]));
                }
                n += out.len();
            }
            // Flat and thin volumes have no inside: every gradient takes the scalar path.
            let flat = v.dims().contains(&1);
            assert!(n > 500 && (flat || wide > n / 4), "{name}: {n} {wide}");
        }
    }
}
