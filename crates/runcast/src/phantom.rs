//! Built-in analytic volumes that need no file: the 3D Shepp-Logan head phantom and the
//! Marschner-Lobb test signal.

use crate::error::{Error, Result};
use crate::volume::{Scalars, Volume, check_voxels};
use rayon::prelude::*;

/// `shepp-logan[:N]` or `marschner-lobb[:N]`.
pub fn from_spec(spec: &str, max_voxels: u64) -> Result<Volume> {
    let (name, n) = match spec.split_once(':') {
        Some((name, n)) => (
            name,
            Some(
                n.parse::<usize>()
                    .map_err(|_| Error::Invalid(format!("phantom size '{n}' is not a number")))?,
            ),
        ),
        None => (spec, None),
    };
    let check = |n: usize| -> Result<usize> {
        if !(2..=4096).contains(&n) {
            return Err(Error::Invalid(format!(
                "phantom size {n} must be within 2..=4096"
            )));
        }
        check_voxels([n as u64; 3], max_voxels)?;
        Ok(n)
    };
    match name {
        "shepp-logan" => shepp_logan(check(n.unwrap_or(256))?),
        "marschner-lobb" | "ml" => marschner_lobb(check(n.unwrap_or(64))?),
        other => Err(Error::Invalid(format!(
            "unknown phantom '{other}' (known: shepp-logan, marschner-lobb)"
        ))),
    }
}

/// The modified 3D Shepp-Logan phantom (Toft's contrast-enhanced intensities): ten ellipsoids
/// `(A, a, b, c, x0, y0, z0, phi, theta, psi)` on [-1, 1]³, stored as u8 (intensity × 255).
const SHEPP_LOGAN: [[f64; 10]; 10] = [
    [1.0, 0.6900, 0.920, 0.810, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    [-0.8, 0.6624, 0.874, 0.780, 0.0, -0.0184, 0.0, 0.0, 0.0, 0.0],
    [-0.2, 0.1100, 0.310, 0.220, 0.22, 0.0, 0.0, -18.0, 0.0, 10.0],
    [-0.2, 0.1600, 0.410, 0.280, -0.22, 0.0, 0.0, 18.0, 0.0, 10.0],
    [0.1, 0.2100, 0.250, 0.410, 0.0, 0.35, -0.15, 0.0, 0.0, 0.0],
    [0.1, 0.0460, 0.046, 0.050, 0.0, 0.1, 0.25, 0.0, 0.0, 0.0],
    [0.1, 0.0460, 0.046, 0.050, 0.0, -0.1, 0.25, 0.0, 0.0, 0.0],
    [0.1, 0.0460, 0.023, 0.050, -0.08, -0.605, 0.0, 0.0, 0.0, 0.0],
    [0.1, 0.0230, 0.023, 0.020, 0.0, -0.606, 0.0, 0.0, 0.0, 0.0],
    [0.1, 0.0230, 0.046, 0.020, 0.06, -0.605, 0.0, 0.0, 0.0, 0.0],
];

pub fn shepp_logan(n: usize) -> Result<Volume> {
    // Precompute each ellipsoid's rotation (z-x-z Euler angles) scaled by its inverse axes.
    // Per ellipsoid: rotation scaled by inverse axes, centre, density, and edge ramp width.
    // And the half-extents, along the world axes, of where it is not zero.
    type Ellipsoid = ([[f64; 3]; 3], [f64; 3], f64, f64, [f64; 3]);
    let ells: Vec<Ellipsoid> = SHEPP_LOGAN
        .iter()
        .map(|e| {
            let (phi, theta, psi) = (e[7].to_radians(), e[8].to_radians(), e[9].to_radians());
            let (cp, sp, ct, st, cs, ss) = (
                phi.cos(),
                phi.sin(),
                theta.cos(),
                theta.sin(),
                psi.cos(),
                psi.sin(),
            );
            let r = [
                [cp * cs - ct * sp * ss, sp * cs + ct * cp * ss, ss * st],
                [-cp * ss - ct * sp * cs, -sp * ss + ct * cp * cs, cs * st],
                [st * sp, -st * cp, ct],
            ];
            let axes = [e[1], e[2], e[3]];
            let m = std::array::from_fn(|i| std::array::from_fn(|j| r[i][j] / axes[i]));
            let w = 2.0 / n as f64 / axes.iter().copied().fold(f64::INFINITY, f64::min);
            // Its cover is zero past 1 + w/2 of its normalised radius: a voxel further out
            // along any axis adds exactly nothing, so it is skipped (the same values, faster).
            let reach = 1.0 + 0.5 * w + 1e-9;
            let ext = std::array::from_fn(|k| {
                reach
                    * (0..3)
                        .map(|i| (r[i][k] * axes[i]).powi(2))
                        .sum::<f64>()
                        .sqrt()
            });
            (m, [e[4], e[5], e[6]], e[0], w, ext)
        })
        .collect();
    let coord = |i: usize| (2.0 * i as f64 + 1.0) / n as f64 - 1.0;
    let mut data = vec![0u8; n * n * n];
    data.par_chunks_mut(n * n)
        .enumerate()
        .for_each(|(z, slab)| {
            let pz = coord(z);
            let mut row = Vec::with_capacity(ells.len());
            for y in 0..n {
                let py = coord(y);
                row.clear();
                row.extend(
                    ells.iter()
                        .filter(|e| (pz - e.1[2]).abs() <= e.4[2] && (py - e.1[1]).abs() <= e.4[1]),
                );
                if row.is_empty() {
                    continue;
                }
                for x in 0..n {
                    let px = coord(x);
                    let mut v = 0.0;
                    for (m, c, a, w, ext) in row.iter().copied() {
                        if (px - c[0]).abs() > ext[0] {
                            continue;
                        }
                        let d = [px - c[0], py - c[1], pz - c[2]];
                        let s: f64 = (0..3)
                            .map(|i| {
                                let t = m[i][0] * d[0] + m[i][1] * d[1] + m[i][2] * d[2];
                                t * t
                            })
                            .sum();
                        // Edges ramp over about one voxel, so rays see no staircase.
                        let cover = ((1.0 - s.sqrt()) / w + 0.5).clamp(0.0, 1.0);
                        v += a * cover;
                    }
                    slab[y * n + x] = (v * 255.0).round().clamp(0.0, 255.0) as u8;
                }
            }
        });
    Ok(Volume::new([n; 3], [1.0; 3], Scalars::U8(data))?
        .with_metadata("phantom", format!("3D Shepp-Logan (modified), {n}^3")))
}

/// The Marschner-Lobb signal with f_M = 6, α = 0.25 on [-1, 1]³, stored as float32.
pub fn marschner_lobb(n: usize) -> Result<Volume> {
    use std::f64::consts::PI;
    const FM: f64 = 6.0;
    const ALPHA: f64 = 0.25;
    let coord = |i: usize| 2.0 * i as f64 / (n - 1) as f64 - 1.0;
    let mut data = vec![0f32; n * n * n];
    data.par_chunks_mut(n * n)
        .enumerate()
        .for_each(|(z, slab)| {
            let pz = coord(z);
            for y in 0..n {
                for x in 0..n {
                    let (px, py) = (coord(x), coord(y));
                    let r = (px * px + py * py).sqrt();
                    let rho_r = (2.0 * PI * FM * (PI * r / 2.0).cos()).cos();
                    let v = (1.0 - (PI * pz / 2.0).sin() + ALPHA * (1.0 + rho_r))
                        / (2.0 * (1.0 + ALPHA));
                    slab[y * n + x] = v as f32;
                }
            }
        });
    Ok(
        Volume::new([n; 3], [1.0; 3], Scalars::F32(data))?.with_metadata(
            "phantom",
            format!("Marschner-Lobb (fM = 6, alpha = 0.25), {n}^3"),
        ),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shepp_logan_has_skull_and_brain() {
        let v = from_spec("shepp-logan:64", 1 << 20).unwrap();
        let Scalars::U8(d) = v.scalars() else {
            panic!()
        };
        let at = |x: usize, y: usize, z: usize| d[(z * 64 + y) * 64 + x];
        assert_eq!(at(0, 0, 0), 0); // outside
        let skull = (0..16).map(|y| at(32, y, 32)).max().unwrap();
        assert!(skull > 120, "{skull}"); // skull (A = 1), anti-aliased over a thin shell
        assert_eq!(at(32, 32, 32), 51); // brain: 1 - 0.8 = 0.2
    }

    #[test]
    fn marschner_lobb_range() {
        let v = from_spec("marschner-lobb:16", 1 << 20).unwrap();
        let (lo, hi) = v.value_range();
        assert!(lo >= -1e-6 && hi <= 1.0 + 1e-6 && hi > 0.5);
        assert!(from_spec("marschner-lobb:1", 1 << 20).is_err());
        assert!(from_spec("cube", 1 << 20).is_err());
        assert!(from_spec("shepp-logan:abc", 1 << 20).is_err());
    }
}
