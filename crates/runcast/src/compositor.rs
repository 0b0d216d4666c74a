//! Front-to-back compositing with early ray termination, and the direct ray caster that
//! samples, classifies and composites every frame (the reference and the baseline).

use crate::camera::{Camera, View};
use crate::error::Result;
use crate::image::Image;
use crate::sampler::Sampler;
use crate::shading::{Lighting, Shader, shade};
use crate::transfer::Lut;
use crate::volume::Volume;
use glam::Vec3;
use rayon::prelude::*;

/// Default opacity at which a ray stops.
pub const DEFAULT_ERT: f32 = 0.99;

/// Premultiplied colour and opacity accumulated front to back.
///
/// The transmittance is kept on its own: the loop-carried dependency of compositing is then
/// one multiply per sample (`t *= 1 - a`) instead of a subtract, multiply and add, which
/// makes long semi-transparent rays about three times faster. The colour lanes (and the sum
/// form of the opacity in the fourth lane) are summed with `t` weights off that chain.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Accum {
    c: glam::Vec4,
    t: f32,
}

impl Default for Accum {
    #[inline(always)]
    fn default() -> Self {
        Accum {
            c: glam::Vec4::ZERO,
            t: 1.0,
        }
    }
}

impl Accum {
    /// Composites `s` (premultiplied colour, opacity) behind what has been accumulated.
    #[inline(always)]
    pub fn add(&mut self, s: [f32; 4]) {
        let v = glam::Vec4::from_array(s);
        self.c += self.t * v;
        self.t *= 1.0 - s[3];
    }
    /// Accumulated opacity.
    #[inline(always)]
    pub fn alpha(&self) -> f32 {
        1.0 - self.t
    }
    /// The opacity after `s` would be added.
    #[inline(always)]
    pub fn alpha_with(&self, s: [f32; 4]) -> f32 {
        1.0 - self.t * (1.0 - s[3])
    }
    /// Composites everything `b` accumulated behind `self` (the over operator is
    /// associative, so independent stretches can be accumulated apart and joined).
    #[inline(always)]
    pub fn then(&mut self, b: &Accum) {
        self.c += self.t * b.c;
        self.t *= b.t;
    }
    /// Premultiplied colour and opacity.
    #[inline(always)]
    pub fn rgba(&self) -> [f32; 4] {
        self.c.to_array()
    }
}

/// Settings shared by every renderer.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RenderSettings {
    /// Sampling step in world units; `None` = one voxel of the smallest spacing.
    pub step: Option<f32>,
    /// Early ray termination opacity.
    pub ert: f32,
    /// Blinn-Phong shading, or unshaded when `None`.
    pub shading: Option<Lighting>,
}

impl Default for RenderSettings {
    fn default() -> Self {
        RenderSettings {
            step: None,
            ert: DEFAULT_ERT,
            shading: None,
        }
    }
}

impl RenderSettings {
    pub fn validate(&self) -> Result<()> {
        if !(self.ert.is_finite() && self.ert > 0.0 && self.ert <= 1.0) {
            return Err(crate::Error::Invalid(format!(
                "early termination opacity {} must be in (0, 1]",
                self.ert
            )));
        }
        if let Some(l) = &self.shading {
            l.validate()?;
        }
        Ok(())
    }
}

/// Side of the square tiles the image is split into for threads.
pub const TILE: u32 = 16;

/// Calls `f(x, y)` for every pixel in parallel over tiles and gathers the results in an image.
pub fn render_tiles(width: u32, height: u32, f: impl Fn(u32, u32) -> [f32; 4] + Sync) -> Image {
    render_tiles_until(width, height, &|| false, f)
}

/// [`render_tiles`], leaving the tiles that start after `stop()` says so transparent.
pub fn render_tiles_until(
    width: u32,
    height: u32,
    stop: &(dyn Fn() -> bool + Sync),
    f: impl Fn(u32, u32) -> [f32; 4] + Sync,
) -> Image {
    let tx = width.div_ceil(TILE);
    let ty = height.div_ceil(TILE);
    let tiles: Vec<(u32, u32, Vec<[f32; 4]>)> = (0..tx * ty)
        .into_par_iter()
        .map(|t| {
            let (x0, y0) = ((t % tx) * TILE, (t / tx) * TILE);
            let (x1, y1) = ((x0 + TILE).min(width), (y0 + TILE).min(height));
            let n = ((x1 - x0) * (y1 - y0)) as usize;
            if stop() {
                return (x0, y0, vec![[0.0; 4]; n]);
            }
            let mut buf = Vec::with_capacity(n);
            for y in y0..y1 {
                for x in x0..x1 {
                    buf.push(f(x, y));
                }
            }
            (x0, y0, buf)
        })
        .collect();
    let mut img = Image::new(width, height);
    for (x0, y0, buf) in tiles {
        let w = (x0 + TILE).min(width) - x0;
        for (i, row) in buf.chunks(w as usize).enumerate() {
            let start = ((y0 as usize + i) * width as usize) + x0 as usize;
            img.pixels[start..start + row.len()].copy_from_slice(row);
        }
    }
    img
}

/// Calls `f(pixel index)` for every pixel, rows in parallel.
pub(crate) fn per_pixel(w: u32, h: u32, f: impl Fn(usize) -> [f32; 4] + Sync) -> Image {
    let mut img = Image::new(w, h);
    let wu = (w as usize).max(1);
    img.pixels
        .par_chunks_mut(wu)
        .enumerate()
        .for_each(|(y, row)| {
            for (x, px) in row.iter_mut().enumerate() {
                *px = f(y * wu + x);
            }
        });
    img
}

/// Asked while a long frame runs whether to give it up: the caller wants the frame no more.
pub type Stop = std::sync::Arc<dyn Fn() -> bool + Send + Sync>;

/// Samples, classifies and composites from the volume for every frame.
pub struct DirectRenderer<'a> {
    sampler: Sampler<'a>,
    view: View,
    settings: RenderSettings,
    shader: Option<Shader>,
    stop: Option<Stop>,
}

impl<'a> DirectRenderer<'a> {
    pub fn new(vol: &'a Volume, camera: &Camera, settings: &RenderSettings) -> Result<Self> {
        settings.validate()?;
        let sampler = Sampler::new(vol, settings.step)?;
        let view = camera.view(vol.extent())?;
        let shader = settings
            .shading
            .as_ref()
            .map(|l| Shader::for_volume(l, &view, vol));
        Ok(DirectRenderer {
            sampler,
            view,
            settings: settings.clone(),
            shader,
            stop: None,
        })
    }

    /// Gives frames up once `stop()` says so, which it is asked before each tile of the image
    /// (and each ray of the other modes): a frame of a large image takes seconds, and a server
    /// has no use for it once its page has gone or sent a newer state. A frame given up is
    /// not all drawn; [`DirectRenderer::stopped`] tells it apart.
    pub fn stop_when(mut self, stop: Stop) -> Self {
        self.stop = Some(stop);
        self
    }

    /// Whether frames are being given up (see [`DirectRenderer::stop_when`]).
    pub fn stopped(&self) -> bool {
        self.stop.as_ref().is_some_and(|s| s())
    }

    pub fn sampler(&self) -> &Sampler<'a> {
        &self.sampler
    }

    pub fn view(&self) -> &View {
        &self.view
    }

    pub fn settings(&self) -> &RenderSettings {
        &self.settings
    }

    pub fn render(&self, lut: &Lut) -> Image {
        let empty = self.empty_blocks(lut);
        let stop = || self.stopped();
        render_tiles_until(self.view.width, self.view.height, &stop, |x, y| {
            self.pixel(lut, &empty, x, y)
        })
    }

    /// [`DirectRenderer::render`], or [`Error::Cancelled`] if the frame was given up.
    pub fn try_render(&self, lut: &Lut) -> Result<Image> {
        let img = self.render(lut);
        if self.stopped() {
            return Err(crate::Error::Cancelled);
        }
        Ok(img)
    }

    /// Which blocks of the volume are fully transparent under `lut`: their samples need no
    /// interpolation (empty-space skipping; the image is unchanged).
    pub fn empty_blocks(&self, lut: &Lut) -> Vec<bool> {
        let vis = lut.visible_prefix();
        let dmin = lut.domain.min;
        self.sampler
            .volume()
            .blocks()
            .ranges
            .iter()
            .map(|&(lo, hi)| vis[(hi - dmin) as usize + 1] == vis[(lo - dmin) as usize])
            .collect()
    }

    /// One ray, as every strategy sees it: same span, same samples, same quantisation.
    /// `empty` comes from [`DirectRenderer::empty_blocks`] for the same `lut`.
    pub fn pixel(&self, lut: &Lut, empty: &[bool], x: u32, y: u32) -> [f32; 4] {
        let blocks = self.sampler.volume().blocks();
        let s = &self.sampler;
        let ray = self.view.ray(x, y);
        let span = s.span(&ray);
        let dom = s.domain();
        let (scale, offset) = (dom.scale as f32, dom.offset as f32);
        let mut acc = Accum::default();
        let ert = self.settings.ert;
        let l = self.settings.shading.as_ref();
        // Adds the sample at `p` of value `v` (data units); true once the ray is opaque.
        let add = |acc: &mut Accum, p: Vec3, v: f32| -> bool {
            let q = dom.quantise(v * scale + offset);
            let mut e = lut.get(q);
            if e[3] <= 0.0 {
                return false;
            }
            if let (Some(sh), Some(l)) = (&self.shader, l) {
                let (d, sp) = sh.factors(s.gradient(p));
                e = shade(
                    e,
                    l.ambient,
                    l.diffuse,
                    l.specular,
                    quantise_unit(d),
                    quantise_unit(sp),
                );
            }
            acc.add(e);
            acc.alpha() >= ert
        };
        let n = span.count as i64;
        let mut k = 0;
        // Four samples at a time, as a run image is built; samples in empty blocks are
        // interpolated only when a sample beside them is not.
        while s.wide() && k + 4 <= n {
            let at = span.first + k;
            k += 4;
            let ps = s.positions4(&ray, at);
            let skip = ps.map(|p| empty[blocks.index(p.into())]);
            if skip == [true; 4] {
                continue;
            }
            let vs = s.values4(&ray, at).to_array();
            for ((&p, &v), skip) in ps.iter().zip(&vs).zip(skip) {
                if !skip && add(&mut acc, p, v) {
                    return acc.rgba();
                }
            }
        }
        for k in k..n {
            let p = s.position(&ray, span.first + k);
            if !empty[blocks.index(p.into())] && add(&mut acc, p, s.value_at(p)) {
                break;
            }
        }
        acc.rgba()
    }
}

/// Shading factors are kept as 8-bit values in the run cache; the direct renderer rounds them
/// the same way so that both produce the same image.
#[inline(always)]
pub fn quantise_unit(x: f32) -> f32 {
    (x.clamp(0.0, 1.0) * 255.0 + 0.5).floor() / 255.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transfer::{LutContext, TransferFunction, Units};
    use crate::volume::Scalars;

    #[test]
    fn accum_is_front_to_back_over() {
        let mut a = Accum::default();
        a.add([0.5, 0.0, 0.0, 0.5]);
        a.add([0.0, 1.0, 0.0, 1.0]);
        assert_eq!(a.rgba(), [0.5, 0.5, 0.0, 1.0]);
        assert_eq!(a.alpha(), 1.0);
    }

    /// Scaling the spacing uniformly moves nothing in the image, shaded too: gradients are
    /// per world unit, and a fixed bound on their length flattened every surface of a volume
    /// 1e6 apart (a review's find).
    #[test]
    fn shading_does_not_depend_on_the_units_of_the_spacing() {
        let vol = crate::phantom::shepp_logan(32).unwrap();
        let tf = crate::transfer::preset("shepp-logan").unwrap();
        let cam = Camera {
            width: 40,
            height: 40,
            azimuth: 30.0,
            elevation: 20.0,
            ..Default::default()
        };
        let settings = RenderSettings {
            shading: Some(Default::default()),
            ..Default::default()
        };
        let image = |s: f32| {
            let v = vol.clone().with_spacing([s; 3]).unwrap();
            let r = DirectRenderer::new(&v, &cam, &settings).unwrap();
            let lut =
                crate::transfer::Lut::new(&tf, &LutContext::new(&v, r.sampler().step_ratio()));
            r.render(&lut)
        };
        let one = image(1.0);
        for s in [1e-20, 1e-6, 1e3, 1e6, 1e9, 1e25] {
            let other = image(s);
            let d: Vec<f32> = one
                .pixels
                .iter()
                .zip(&other.pixels)
                .flat_map(|(a, b)| (0..4).map(move |c| (a[c] - b[c]).abs()))
                .collect();
            // Rounding moves a sample across a one-voxel edge here and there: a few levels
            // in an odd pixel, nothing on average.
            let worst = d.iter().copied().fold(0.0f32, f32::max);
            let mean = d.iter().sum::<f32>() / d.len() as f32;
            assert!(
                worst <= 8.0 / 255.0 && mean <= 0.1 / 255.0,
                "spacing {s}: worst {worst}, mean {mean}"
            );
        }
    }

    #[test]
    fn tiles_cover_odd_sizes() {
        let img = render_tiles(37, 19, |x, y| [x as f32, y as f32, 0.0, 1.0]);
        for y in 0..19 {
            for x in 0..37 {
                assert_eq!(
                    img.pixels[(y * 37 + x) as usize],
                    [x as f32, y as f32, 0.0, 1.0]
                );
            }
        }
    }

    #[test]
    fn direct_matches_closed_form_on_slab() {
        // A constant volume of value 100 with 10 samples through it along y:
        // colour = c (1 - (1 - a)^n).
        let n = 11;
        let v = Volume::new([n, n, n], [1.0; 3], Scalars::U8(vec![100; n * n * n])).unwrap();
        let tf = TransferFunction {
            name: String::new(),
            units: Units::Data,
            opacity: vec![[0.0, 0.1]],
            color: vec![[0.0, 1.0, 0.5, 0.25]],
            shading: None,
        };
        let cam = Camera {
            width: 8,
            height: 8,
            zoom: 2.0,
            ..Default::default()
        };
        let r = DirectRenderer::new(
            &v,
            &cam,
            &RenderSettings {
                ert: 1.0,
                ..Default::default()
            },
        )
        .unwrap();
        let lut = Lut::new(&tf, &LutContext::new(&v, r.sampler().step_ratio()));
        let img = r.render(&lut);
        let cnt = r
            .sampler()
            .span(&cam.view(v.extent()).unwrap().ray(4, 4))
            .count;
        assert!(cnt == 10 || cnt == 11, "{cnt}");
        let a = 1.0 - 0.9f32.powi(cnt as i32);
        let p = img.pixels[4 * 8 + 4];
        assert!(
            (p[3] - a).abs() < 1e-5 && (p[1] - 0.5 * a).abs() < 1e-5,
            "{p:?} vs {a}"
        );
    }
}
