//! Blinn-Phong with light and eye at infinity, split so that the TF-independent part (diffuse
//! and specular factors) can be computed once per sample and cached.

use crate::camera::View;
use glam::Vec3;

/// Shading coefficients. `light` is a direction in camera space (x right, y up, z towards the
/// viewer); `None` is a headlight.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Lighting {
    pub ambient: f32,
    pub diffuse: f32,
    pub specular: f32,
    pub shininess: f32,
    pub light: Option<[f32; 3]>,
}

impl Default for Lighting {
    fn default() -> Self {
        Lighting {
            ambient: 0.25,
            diffuse: 0.7,
            specular: 0.35,
            shininess: 24.0,
            light: None,
        }
    }
}

impl Lighting {
    pub fn validate(&self) -> crate::Result<()> {
        let ok = |x: f32, hi: f32| x.is_finite() && (0.0..=hi).contains(&x);
        if !(ok(self.ambient, 4.0)
            && ok(self.diffuse, 4.0)
            && ok(self.specular, 4.0)
            && ok(self.shininess, 1000.0))
        {
            return Err(crate::Error::Invalid(
                "shading coefficients must be within 0..4 (shininess 0..1000)".into(),
            ));
        }
        if self
            .light
            .is_some_and(|l| crate::camera::direction(l).is_none())
        {
            return Err(crate::Error::Invalid(
                "light direction must be a finite, non-zero vector".into(),
            ));
        }
        Ok(())
    }
}

/// Lighting set up for one view: world-space light and half vectors.
#[derive(Clone, Copy, Debug)]
pub struct Shader {
    light: Vec3,
    half: Vec3,
    to_eye: Vec3,
    shininess: f32,
    /// The shininess when it is a whole number: `powi` (repeated squaring) is several times
    /// cheaper than `powf`, and within 2e-5 of it up to shininess 1000, far below the 8-bit
    /// resolution the factors are stored at.
    whole: Option<i32>,
    /// Gradients (per world unit) times this are per step of the finest spacing, where
    /// their length can neither overflow nor underflow (see [`Self::for_volume`]).
    scale: f32,
    /// Gradients, so scaled, no longer than this are taken for none.
    flat: f32,
}

impl Shader {
    pub fn new(lighting: &Lighting, view: &View) -> Self {
        let to_eye = view.to_eye();
        let light = match lighting.light {
            None => to_eye,
            Some(l) => {
                crate::camera::direction(l).map_or(to_eye, |l| view.camera_to_world(l).normalize())
            }
        };
        Shader {
            light,
            half: (light + to_eye).normalize(),
            to_eye,
            shininess: lighting.shininess,
            whole: (lighting.shininess.fract() == 0.0 && lighting.shininess <= 1000.0)
                .then_some(lighting.shininess as i32),
            scale: 1.0,
            flat: 0.0,
        }
    }

    /// A shader for samples of `vol`. Trilinear interpolation of equal values is exact only
    /// to a few units in the last place of those values, so in a region of constant value the
    /// central differences are rounding noise (about 1e-5 on 8-bit data), whose directions
    /// are random. Gradients below 16 units in the last place of the data's largest
    /// magnitude a voxel are taken for none: rounding, not data (a unit of 8-bit data over
    /// two voxels is 0.5 a voxel, against 0.00024). Gradients come per world unit, and are
    /// measured per finest voxel instead: in world units, a fixed bound flattened every
    /// surface of a volume with a spacing of 1e6, and lengths overflowed at 1e-18.
    pub fn for_volume(lighting: &Lighting, view: &View, vol: &crate::Volume) -> Self {
        let (lo, hi) = vol.value_range();
        let big = lo.abs().max(hi.abs()) as f32;
        let finest = vol.spacing().into_iter().fold(f32::INFINITY, f32::min);
        let mut s = Self::new(lighting, view);
        if finest.is_finite() && finest > 0.0 {
            s.scale = finest;
        }
        if big.is_finite() {
            s.flat = 8.0 * f32::EPSILON * big;
        }
        s
    }

    /// Diffuse and specular factors in 0..1 for a density gradient. Surfaces are lit two-sided
    /// (the normal is turned towards the viewer); where the gradient vanishes the sample is
    /// treated as unshaded (diffuse 1, specular 0).
    #[inline]
    pub fn factors(&self, gradient: Vec3) -> (f32, f32) {
        let gradient = gradient * self.scale;
        let len = gradient.length();
        // Negated so that a NaN gradient is unlit too.
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(len > self.flat) {
            return (1.0, 0.0);
        }
        let mut n = -gradient / len;
        if n.dot(self.to_eye) < 0.0 {
            n = -n;
        }
        let d = n.dot(self.light).max(0.0);
        let s = if d > 0.0 {
            let c = n.dot(self.half).max(0.0);
            match self.whole {
                Some(k) => c.powi(k),
                None => c.powf(self.shininess),
            }
        } else {
            0.0
        };
        (d, s)
    }
}

/// Shaded premultiplied colour of a sample: `rgb·(ka + kd·diffuse) + ks·specular`, times α.
#[inline(always)]
pub fn shade(premul: [f32; 4], ka: f32, kd: f32, ks: f32, diffuse: f32, specular: f32) -> [f32; 4] {
    let m = ka + kd * diffuse;
    let s = ks * specular * premul[3];
    [
        (premul[0] * m + s).min(premul[3]),
        (premul[1] * m + s).min(premul[3]),
        (premul[2] * m + s).min(premul[3]),
        premul[3],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Camera;

    /// Blinn-Phong from the geometry alone, in the default view (looking along +y, +z up,
    /// +x right): a surface facing the eye is fully lit under the headlight, one seen edge on
    /// is dark, one turned by 60° takes cos 60° diffuse and cos⁶⁰ of its half-vector angle
    /// specular; faces away from the eye are lit as their other side; a light given in camera
    /// space (x right, y up) lights the surfaces facing world +x and +z.
    #[test]
    fn factors_follow_the_geometry() {
        let view = Camera::default().view([10.0, 10.0, 10.0]).unwrap();
        let close = |(d, s): (f32, f32), (wd, ws): (f32, f32), what: &str| {
            assert!(
                (d - wd).abs() < 1e-5 && (s - ws).abs() < 1e-5,
                "{what}: ({d}, {s}) against ({wd}, {ws})"
            );
        };
        let head = Shader::new(
            &Lighting {
                shininess: 8.0,
                ..Default::default()
            },
            &view,
        );
        // Density grows away from the eye: the surface's normal faces it.
        close(head.factors(Vec3::Y), (1.0, 1.0), "facing the headlight");
        close(
            head.factors(-Vec3::Y),
            (1.0, 1.0),
            "the other side, two-sided",
        );
        close(head.factors(Vec3::X), (0.0, 0.0), "edge on");
        let t = 60f32.to_radians();
        close(
            head.factors(Vec3::new(-t.sin(), t.cos(), 0.0)),
            (0.5, 0.5f32.powi(8)),
            "turned by 60°",
        );
        close(
            head.factors(Vec3::ZERO),
            (1.0, 0.0),
            "no gradient: unshaded",
        );
        let right = Shader::new(
            &Lighting {
                shininess: 8.0,
                light: Some([1.0, 0.0, 0.0]),
                ..Default::default()
            },
            &view,
        );
        // Normal +x: the light's full diffuse; the half vector between +x and the eye (−y) is
        // 45° off the normal.
        close(
            right.factors(-Vec3::X),
            (1.0, std::f32::consts::FRAC_1_SQRT_2.powi(8)),
            "lit from the right",
        );
        close(
            right.factors(Vec3::Y),
            (0.0, 0.0),
            "facing the eye, lit edge on",
        );
        let up = Shader::new(
            &Lighting {
                light: Some([0.0, 1.0, 0.0]),
                ..Default::default()
            },
            &view,
        );
        assert!(
            (up.factors(-Vec3::Z).0 - 1.0).abs() < 1e-5,
            "lit from above"
        );
    }

    #[test]
    fn whole_shininess_agrees_with_powf() {
        let view = Camera {
            azimuth: 30.0,
            elevation: 20.0,
            ..Default::default()
        }
        .view([10.0, 10.0, 10.0])
        .unwrap();
        for shininess in [1.0, 7.0, 24.0, 100.0, 1000.0, 24.5] {
            let l = Lighting {
                shininess,
                light: Some([0.3, 0.5, 1.0]),
                ..Default::default()
            };
            let sh = Shader::new(&l, &view);
            assert_eq!(sh.whole.is_some(), shininess.fract() == 0.0);
            for k in 0..500 {
                let t = k as f32 * 0.37;
                let g = Vec3::new(t.sin(), (1.3 * t).cos(), (0.7 * t).sin() + 0.2);
                let (d, s) = sh.factors(g);
                let n = {
                    let n = -g / g.length();
                    if n.dot(sh.to_eye) < 0.0 { -n } else { n }
                };
                let want = if d > 0.0 {
                    n.dot(sh.half).max(0.0).powf(shininess)
                } else {
                    0.0
                };
                assert!((s - want).abs() <= 2e-5, "{shininess} {g}: {s} vs {want}");
            }
        }
    }
}
