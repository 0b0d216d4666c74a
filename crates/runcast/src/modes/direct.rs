//! Every compositing mode sampled from the volume, for views without a run image: a one-off
//! render, or a view whose run image would pass its memory limit.
//!
//! DVR, merge and intermix are images of the [`DirectRenderer`] (lit when its settings shade);
//! X-ray and two-level walk each ray's samples as they walk a run image's, so a lossless run
//! image gives the same image to the bit. MIP, MinIP and average keep the rays' statistics
//! from the first frame on, as the run image's modes do, where they fit the memory limit.

use super::*;
use crate::compositor::DirectRenderer;
use std::cell::RefCell;

/// The modes of one view from its [`DirectRenderer`]: make one per view (camera and sampling
/// settings), as it keeps the rays' statistics between frames.
#[derive(Debug, Default)]
pub struct DirectModes {
    stats: Option<RayStats>,
    max_bytes: u64,
}

impl DirectModes {
    /// The statistics of MIP, MinIP and average are kept only within `max_bytes`; past it,
    /// every such frame finds each ray's and looks it up at once, keeping none.
    pub fn new(max_bytes: u64) -> Self {
        DirectModes {
            stats: None,
            max_bytes,
        }
    }

    /// Bytes kept between frames.
    pub fn bytes(&self) -> usize {
        self.stats.as_ref().map_or(0, |s| s.bytes())
    }

    /// Renders `mode` with `r`, which must be this view's; `second` is the second TF of merge
    /// and intermix.
    pub fn render(
        &mut self,
        r: &DirectRenderer,
        mode: &Mode,
        lut: &Lut,
        second: Option<&Lut>,
    ) -> Result<Image> {
        mode.validate()?;
        for l in std::iter::once(lut).chain(second) {
            check_lut(r.sampler().domain(), l)?;
        }
        let need_second = || {
            second.ok_or_else(|| {
                Error::Invalid(format!(
                    "mode {} needs a second transfer function",
                    mode.name()
                ))
            })
        };
        let rays = VolumeRays(r);
        if !matches!(
            mode,
            Mode::Mip { .. } | Mode::MinIp { .. } | Mode::Average { .. }
        ) {
            self.stats = None;
        }
        let img = match mode {
            Mode::Dvr => Ok(r.render(lut)),
            Mode::Mip { .. } | Mode::MinIp { .. } | Mode::Average { .. } => {
                let ratio = r.sampler().step_ratio();
                let (w, h) = rays.size();
                let need = w as u64 * h as u64 * RayStats::PER_PIXEL;
                match &self.stats {
                    Some(s) if (s.width, s.height) == (w, h) => render_stats(s, lut, mode, ratio),
                    _ if need > self.max_bytes => stats_of_each(&rays, lut, mode, ratio),
                    _ => {
                        let s = RayStats::of(&rays);
                        // Statistics of a frame given up are not all there: not kept.
                        if r.stopped() {
                            return Err(Error::Cancelled);
                        }
                        let img = render_stats(&s, lut, mode, ratio);
                        self.stats = Some(s);
                        img
                    }
                }
            }
            Mode::Xray => Ok(xray_of(&rays, lut)),
            Mode::Merge { weight } => {
                let b = need_second()?;
                let mut out = r.render(lut);
                merge_into(&mut out, &r.render(b), *weight)?;
                Ok(out)
            }
            Mode::Intermix => Ok(r.render(&intermix(lut, need_second()?)?)),
            Mode::TwoLevel { levels } => two_level_of(&rays, lut, levels),
        };
        if r.stopped() {
            return Err(Error::Cancelled);
        }
        img
    }
}

/// A view's rays sampled from the volume, as a run image is built (without smoothing).
struct VolumeRays<'r, 'a>(&'r DirectRenderer<'a>);

thread_local! {
    /// A ray's samples, and the same quantised: reused from ray to ray.
    static RAY: RefCell<(Vec<f32>, Vec<i32>)> = const { RefCell::new((Vec::new(), Vec::new())) };
}

impl Rays for VolumeRays<'_, '_> {
    fn size(&self) -> (u32, u32) {
        let v = self.0.view();
        (v.width, v.height)
    }
    fn ert(&self) -> f32 {
        self.0.settings().ert
    }
    fn each(&self, i: usize, mut f: impl FnMut(i32) -> bool) {
        // A frame given up walks no more rays (its image is not used).
        if self.0.stopped() {
            return;
        }
        let (s, v) = (self.0.sampler(), self.0.view());
        let w = v.width.max(1) as usize;
        let ray = v.ray((i % w) as u32, (i / w) as u32);
        let span = s.span(&ray);
        let dom = s.domain();
        RAY.with_borrow_mut(|(raw, q)| {
            raw.clear();
            q.clear();
            s.samples(&ray, span, raw);
            q.extend(raw.iter().map(|&x| dom.quantise(x)));
            for &x in q.iter() {
                if !f(x) {
                    break;
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Camera;
    use crate::compositor::RenderSettings;
    use crate::runimage::{BuildOptions, no_progress};
    use crate::transfer::{LutContext, TransferFunction, Units};

    fn tf(points: &[(f64, f64)], hue: f64) -> TransferFunction {
        TransferFunction {
            name: String::new(),
            units: Units::Data,
            opacity: points.iter().map(|&(x, a)| [x, a]).collect(),
            color: vec![[0.0, 1.0, 0.2, hue], [255.0, hue, 0.4, 1.0]],
            shading: None,
        }
    }

    /// Every mode sampled from the volume is the mode from a lossless run image of the
    /// same view: the same samples, composited the same way.
    #[test]
    fn every_mode_from_the_volume_is_the_mode_from_a_lossless_run_image() {
        let vol = crate::phantom::from_spec("shepp-logan:32", 1 << 24).unwrap();
        let cam = Camera {
            width: 28,
            height: 20,
            azimuth: 35.0,
            elevation: 15.0,
            ..Default::default()
        };
        let settings = RenderSettings::default();
        let runs = RunImage::build(&vol, &cam, &BuildOptions::default(), &no_progress).unwrap();
        let ctx = LutContext::new(&vol, runs.step_ratio);
        let a = Lut::new(
            &tf(&[(0.0, 0.0), (20.0, 0.0), (60.0, 0.2), (255.0, 0.9)], 0.1),
            &ctx,
        );
        let b = Lut::new(
            &tf(&[(0.0, 0.0), (80.0, 0.0), (120.0, 0.6), (200.0, 0.0)], 0.8),
            &ctx,
        );
        let levels = vec![
            Level {
                min: 10.0,
                max: 60.0,
                mode: LocalMode::Mip,
            },
            Level {
                min: 61.0,
                max: 140.0,
                mode: LocalMode::Xray,
            },
        ];
        let modes = [
            Mode::Dvr,
            Mode::Mip { attenuated: false },
            Mode::Mip { attenuated: true },
            Mode::MinIp { attenuated: false },
            Mode::Average { window: None },
            Mode::Xray,
            Mode::Merge { weight: None },
            Mode::Merge { weight: Some(0.3) },
            Mode::Intermix,
            Mode::TwoLevel { levels },
        ];
        let r = DirectRenderer::new(&vol, &cam, &settings).unwrap();
        let mut direct = DirectModes::new(u64::MAX);
        let mut from_runs = ModeRenderer::new(runs);
        for round in 0..2 {
            for m in &modes {
                let want = from_runs.render(m, &a, Some(&b)).unwrap();
                let got = direct.render(&r, m, &a, Some(&b)).unwrap();
                // The phantom's minima are its air, which both TFs hide.
                assert!(
                    matches!(m, Mode::MinIp { .. }) || want.pixels.iter().any(|p| p[3] > 0.05),
                    "{m:?}: the image is empty"
                );
                // DVR images (X-ray's too) from the exact cache are within 1/255 of decoding;
                // the statistics and the stretches are exact.
                let d = got.max_diff(&want);
                let exact = !(m.needs_two() || matches!(m, Mode::Dvr | Mode::Xray));
                let tol = if exact { 0.0 } else { 1.0 / 255.0 };
                assert!(d <= tol, "{m:?}, round {round}: differs by {d}");
            }
        }
        // MinIP under a TF that shows the air too, so that the images are not empty.
        let low = Lut::new(&tf(&[(0.0, 0.5), (255.0, 0.9)], 0.8), &ctx);
        for attenuated in [false, true] {
            let m = Mode::MinIp { attenuated };
            let want = from_runs.render(&m, &low, None).unwrap();
            assert!(want.pixels.iter().any(|p| p[3] > 0.05), "{m:?}: empty");
            let got = direct.render(&r, &m, &low, None).unwrap();
            assert_eq!(got.max_diff(&want), 0.0, "{m:?}");
        }
        // Walking the runs is walking the same samples.
        let walked = render_xray(from_runs.runs(), &a).unwrap();
        assert_eq!(
            walked.pixels,
            direct.render(&r, &Mode::Xray, &a, None).unwrap().pixels
        );
        // Kept statistics are let go by the other modes, and not kept past the limit.
        direct.render(&r, &modes[1], &a, None).unwrap();
        assert!(direct.bytes() > 0);
        direct.render(&r, &Mode::Xray, &a, None).unwrap();
        assert_eq!(direct.bytes(), 0);
        let mut tight = DirectModes::new(100);
        let img = tight.render(&r, &modes[1], &a, None).unwrap();
        assert_eq!(tight.bytes(), 0);
        assert_eq!(
            img.pixels,
            direct.render(&r, &modes[1], &a, None).unwrap().pixels
        );
        // Wrong inputs are errors.
        assert!(direct.render(&r, &Mode::Intermix, &a, None).is_err());
        let mut short = a.clone();
        short.entries.pop();
        assert!(direct.render(&r, &Mode::Xray, &short, None).is_err());
    }

    /// A frame given up part way is an error in every mode, keeps no statistics, and leaves
    /// the next frame as it would have been.
    #[test]
    fn a_frame_given_up_is_cancelled_and_keeps_nothing() {
        use std::sync::Arc;
        use std::sync::atomic::{AtomicUsize, Ordering};
        let vol = crate::phantom::from_spec("shepp-logan:32", 1 << 24).unwrap();
        let cam = Camera {
            width: 40,
            height: 36,
            ..Default::default()
        };
        let ctx = LutContext::new(&vol, 1.0);
        let a = Lut::new(&tf(&[(0.0, 0.0), (20.0, 0.0), (255.0, 0.5)], 0.3), &ctx);
        let settings = RenderSettings::default();
        let whole = DirectRenderer::new(&vol, &cam, &settings).unwrap();
        for m in [
            Mode::Dvr,
            Mode::Mip { attenuated: false },
            Mode::Xray,
            Mode::Merge { weight: None },
        ] {
            // Answers "go on" a few times, then "stop": the frame is given up part way.
            let asked = Arc::new(AtomicUsize::new(0));
            let n = asked.clone();
            let r = DirectRenderer::new(&vol, &cam, &settings)
                .unwrap()
                .stop_when(Arc::new(move || n.fetch_add(1, Ordering::Relaxed) >= 3));
            let mut modes = DirectModes::new(u64::MAX);
            let got = modes.render(&r, &m, &a, Some(&a));
            assert!(matches!(got, Err(Error::Cancelled)), "{m:?}: {got:?}");
            assert!(
                asked.load(Ordering::Relaxed) > 3,
                "{m:?}: stop was not asked"
            );
            assert_eq!(
                modes.bytes(),
                0,
                "{m:?}: kept statistics of a frame given up"
            );
            let want = DirectModes::new(u64::MAX)
                .render(&whole, &m, &a, Some(&a))
                .unwrap();
            let again = modes.render(&whole, &m, &a, Some(&a)).unwrap();
            assert_eq!(again.pixels, want.pixels, "{m:?}");
        }
        assert!(whole.try_render(&a).is_ok());
    }
}
