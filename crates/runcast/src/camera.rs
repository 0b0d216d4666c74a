//! Orbit cameras: one ray per pixel through its centre, in world coordinates (index × spacing).

use crate::error::{Error, Result};
use glam::Vec3;

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Projection {
    #[default]
    Orthographic,
    Perspective,
}

/// A camera orbiting the volume centre. At azimuth 0 and elevation 0 it looks along +y with +z
/// up and +x to the right, which shows a head upright and facing the viewer when its index axes
/// run to the patient's left, back and top (LPS, as the readers orient it).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Camera {
    pub projection: Projection,
    /// Degrees around the up axis.
    pub azimuth: f32,
    /// Degrees above the horizontal plane, within ±89.
    pub elevation: f32,
    /// 1 fits the volume's bounding sphere in the image; larger magnifies.
    pub zoom: f32,
    /// Field of view across the image's shorter side, in degrees (perspective only).
    pub fov: f32,
    pub up: [f32; 3],
    pub width: u32,
    pub height: u32,
}

impl Default for Camera {
    fn default() -> Self {
        Camera {
            projection: Projection::Orthographic,
            azimuth: 0.0,
            elevation: 0.0,
            zoom: 1.0,
            fov: 30.0,
            up: [0.0, 0.0, 1.0],
            width: 512,
            height: 512,
        }
    }
}

/// Images larger than this on a side are refused: the run cache grows with the pixel count.
pub const MAX_IMAGE_SIDE: u32 = 8192;

#[derive(Clone, Copy, Debug)]
pub struct Ray {
    pub origin: Vec3,
    /// Unit length.
    pub dir: Vec3,
}

/// A camera set up for one volume extent: pixel → ray in O(1).
#[derive(Clone, Debug)]
pub struct View {
    pub width: u32,
    pub height: u32,
    projection: Projection,
    eye: Vec3,
    forward: Vec3,
    right: Vec3,
    up: Vec3,
    half_w: f32,
    half_h: f32,
}

/// The unit vector along `v`, if it has a direction: finite, not zero. Scaled by its largest
/// component first, as the squared length of a vector like (1e20, 1e20, 1e20) overflows f32
/// and `normalize` would return zeros.
pub(crate) fn direction(v: [f32; 3]) -> Option<Vec3> {
    let v = Vec3::from(v);
    let m = v.abs().max_element();
    if !(m.is_finite() && m > 0.0) {
        return None;
    }
    Some((v / m).normalize()).filter(|u| u.is_finite())
}

impl Camera {
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Camera(m));
        if self.width == 0
            || self.height == 0
            || self.width > MAX_IMAGE_SIDE
            || self.height > MAX_IMAGE_SIDE
        {
            return bad(format!(
                "image size {}x{} must be within 1..={MAX_IMAGE_SIDE}",
                self.width, self.height
            ));
        }
        if !(self.zoom.is_finite() && (1e-3..=1e3).contains(&self.zoom)) {
            return bad(format!("zoom {} must be within 0.001..1000", self.zoom));
        }
        // Orthographic views have no field of view: theirs is not looked at.
        if self.projection == Projection::Perspective
            && !(self.fov.is_finite() && (0.5..=170.0).contains(&self.fov))
        {
            return bad(format!(
                "field of view {} must be within 0.5..170 degrees",
                self.fov
            ));
        }
        if !self.azimuth.is_finite() || !self.elevation.is_finite() {
            return bad("azimuth and elevation must be finite".into());
        }
        if direction(self.up).is_none() {
            return bad(format!(
                "up vector {:?} must be finite and non-zero",
                self.up
            ));
        }
        Ok(())
    }

    /// Sets the camera up for a volume of the given physical extent (centred at extent / 2).
    pub fn view(&self, extent: [f32; 3]) -> Result<View> {
        self.validate()?;
        let ext = Vec3::from(extent);
        let centre = ext * 0.5;
        // The bounding sphere, in f64 so that a huge spacing does not overflow its square,
        // and only kept off zero: a volume a micrometre across fills the image as one a metre
        // across does.
        let radius = (extent
            .iter()
            .map(|&e| e as f64 * e as f64)
            .sum::<f64>()
            .sqrt()
            * 0.5)
            .clamp(f32::MIN_POSITIVE as f64, f32::MAX as f64) as f32;
        let u = direction(self.up).unwrap_or(Vec3::Z);
        // Front reference: -y made perpendicular to up (or -x if up is along y).
        let mut f0 = Vec3::NEG_Y - u * u.dot(Vec3::NEG_Y);
        if f0.length() < 1e-3 {
            f0 = Vec3::NEG_X - u * u.dot(Vec3::NEG_X);
        }
        let f0 = f0.normalize();
        let r0 = u.cross(f0);
        let (az, el) = (
            self.azimuth.to_radians(),
            self.elevation.clamp(-89.0, 89.0).to_radians(),
        );
        let to_eye = (el.cos() * (az.sin() * r0 + az.cos() * f0) + el.sin() * u).normalize();
        let forward = -to_eye;
        let right = forward.cross(u).normalize();
        let up = right.cross(forward);
        let aspect = self.width as f32 / self.height as f32;
        // `half` is the image's shorter half-side: at zoom 1 the sphere fits it, in a portrait
        // image as in a landscape one (the field of view is the shorter side's).
        // `reach`: how far from the eye, in world units, a ray travels sideways and ahead
        // to cross the volume.
        let (eye, half, reach) = match self.projection {
            Projection::Orthographic => {
                let half = radius / self.zoom;
                (
                    centre + to_eye * (radius * 2.0),
                    half,
                    2.0 * half + 4.0 * radius,
                )
            }
            Projection::Perspective => {
                let t = (self.fov.to_radians() * 0.5).tan();
                let dist = radius / (self.fov.to_radians() * 0.5).sin();
                let half = t / self.zoom;
                (
                    centre + to_eye * dist,
                    half,
                    (dist + radius) * (2.0 + 2.0 * half),
                )
            }
        };
        let (half_w, half_h) = if aspect >= 1.0 {
            (half * aspect, half)
        } else {
            (half, half / aspect)
        };
        // A volume near f32's limits, seen from far off or zoomed far out, puts the eye or the
        // image plane's corners past them: every ray would miss.
        let far = eye.abs().max_element() + reach * aspect.max(1.0 / aspect);
        if !(eye.is_finite() && far.is_finite() && half_w.is_finite() && half_h.is_finite()) {
            return Err(Error::Invalid(format!(
                "this camera places the eye or the image's corners beyond single precision for \
                 a volume {:e} across: a smaller spacing (or more zoom, a wider field of view) \
                 keeps them finite",
                2.0 * radius
            )));
        }
        Ok(View {
            width: self.width,
            height: self.height,
            projection: self.projection,
            eye,
            forward,
            right,
            up,
            half_w,
            half_h,
        })
    }
}

impl View {
    /// The ray through the centre of pixel (x, y), y = 0 at the top.
    #[inline]
    pub fn ray(&self, x: u32, y: u32) -> Ray {
        let sx = ((x as f32 + 0.5) / self.width as f32 * 2.0 - 1.0) * self.half_w;
        let sy = (1.0 - (y as f32 + 0.5) / self.height as f32 * 2.0) * self.half_h;
        match self.projection {
            Projection::Orthographic => Ray {
                origin: self.eye + self.right * sx + self.up * sy,
                dir: self.forward,
            },
            Projection::Perspective => Ray {
                origin: self.eye,
                dir: (self.forward + self.right * sx + self.up * sy).normalize(),
            },
        }
    }
    /// Unit vector from the scene towards the viewer (for a headlight and the half vector).
    pub fn to_eye(&self) -> Vec3 {
        -self.forward
    }
    /// Camera-space direction (x right, y up, z towards the viewer) in world space.
    pub fn camera_to_world(&self, v: Vec3) -> Vec3 {
        self.right * v.x + self.up * v.y - self.forward * v.z
    }
    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// At zoom 1 the bounding sphere fits the image's shorter side, portrait or landscape,
    /// orthographic or perspective, and volumes of any size fill the image alike.
    /// A camera whose eye or far rays would pass f32's range is refused, not left to draw an
    /// empty image: a huge volume seen through a narrow lens, or zoomed far out.
    #[test]
    fn cameras_beyond_single_precision_are_refused() {
        let huge = [6.3e36; 3];
        let narrow = Camera {
            projection: Projection::Perspective,
            fov: 0.5,
            ..Default::default()
        };
        let far_out = Camera {
            zoom: 0.001,
            ..Default::default()
        };
        for c in [narrow, far_out] {
            let e = c.view(huge).unwrap_err().to_string();
            assert!(e.contains("beyond single precision"), "{e}");
            assert!(c.view([64.0; 3]).is_ok());
        }
        assert!(Camera::default().view(huge).is_ok());
    }

    #[test]
    fn the_volume_fits_the_shorter_side() {
        let extent = [3.0, 4.0, 12.0];
        let radius = 6.5;
        for projection in [Projection::Orthographic, Projection::Perspective] {
            for (w, h) in [(400, 100), (100, 400), (200, 200)] {
                let cam = Camera {
                    width: w,
                    height: h,
                    projection,
                    ..Default::default()
                };
                let v = cam.view(extent).unwrap();
                let short = v.half_w.min(v.half_h);
                assert!((v.half_w / v.half_h - w as f32 / h as f32).abs() < 1e-5);
                match projection {
                    Projection::Orthographic => assert!((short - radius).abs() < 1e-4),
                    Projection::Perspective => {
                        let dist = (v.eye - Vec3::from(extent) * 0.5).length();
                        // The sphere's tangent from the eye at the shorter side's edge.
                        assert!(
                            (short - (radius / (dist * dist - radius * radius).sqrt())).abs()
                                < 1e-4
                        );
                    }
                }
                // The same volume a millionth the size: the same view, scaled.
                let tiny = cam.view(extent.map(|e| e * 1e-6)).unwrap();
                assert!(((tiny.eye - v.eye * 1e-6).length()) < 1e-9);
                let scale = match projection {
                    Projection::Orthographic => 1e-6,
                    Projection::Perspective => 1.0,
                };
                assert!((tiny.half_w / (v.half_w * scale) - 1.0).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn directions_of_any_finite_size() {
        let u = direction([1e20, 1e20, 1e20]).unwrap();
        assert!((u - Vec3::splat(1.0 / 3f32.sqrt())).length() < 1e-6);
        assert_eq!(direction([3e38, 0.0, 0.0]), Some(Vec3::X));
        assert_eq!(direction([0.0, -1e-30, 0.0]), Some(Vec3::NEG_Y));
        for bad in [[0.0; 3], [f32::NAN, 1.0, 0.0], [f32::INFINITY, 0.0, 0.0]] {
            assert_eq!(direction(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn default_looks_along_y() {
        let v = Camera {
            width: 4,
            height: 4,
            ..Default::default()
        }
        .view([10.0, 10.0, 10.0])
        .unwrap();
        let r = v.ray(2, 2);
        assert!((r.dir - Vec3::Y).length() < 1e-6);
        // Right of the image is +x, top is +z.
        assert!(v.ray(3, 0).origin.x > v.ray(0, 0).origin.x);
        assert!(v.ray(0, 0).origin.z > v.ray(0, 3).origin.z);
    }

    #[test]
    fn json_round_trip_and_validation() {
        let c = Camera {
            azimuth: 30.0,
            projection: Projection::Perspective,
            ..Default::default()
        };
        let s = serde_json::to_string(&c).unwrap();
        assert_eq!(serde_json::from_str::<Camera>(&s).unwrap(), c);
        assert!(
            Camera {
                width: 0,
                ..Default::default()
            }
            .validate()
            .is_err()
        );
        assert!(
            Camera {
                zoom: f32::NAN,
                ..Default::default()
            }
            .validate()
            .is_err()
        );
        assert!(serde_json::from_str::<Camera>(r#"{"zooom": 2}"#).is_err());
    }
}
