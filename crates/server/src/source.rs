//! What the server renders frames with: the [`FrameSource`] trait, its direct-ray-casting
//! stand-in, and the reduced-resolution preview used while the camera moves.
//!
//! The server owns one source per page. It calls [`FrameSource::rebuild`] when the camera is
//! released or a build setting changes (on a thread of its own, so TF edits still get previews
//! meanwhile), and [`FrameSource::render`] for every TF or frame-setting change after that.
//! Previews do not go through the source: they must run while a rebuild holds it.

use crate::error::{Error, Result};
use runcast::engine::Coefficients;
use runcast::modes::{DirectModes, Mode, ModeRenderer};
use runcast::runimage::{BuildOptions, MemoryRoom, RunImage};
use runcast::{
    Camera, DirectRenderer, Image, Lighting, Lut, LutContext, RenderSettings, Stop,
    TransferFunction, Volume,
};
use serde::Serialize;
use std::sync::Arc;
use std::time::Instant;

pub use runcast::codec::Encoder;
pub use runcast::engine::Strategy;
pub use runcast::runimage::Smoothing;

/// Everything a cache build depends on besides the camera. A change of any of these means a
/// rebuild; everything else is a re-render.
#[derive(Clone, Debug, PartialEq)]
pub struct BuildSettings {
    /// Cache shading factors (shaded mode) or densities only (DVR).
    pub shaded: bool,
    /// Light direction in camera space (x right, y up, z towards the viewer); `None` = headlight.
    pub light: Option<[f32; 3]>,
    /// Specular exponent; baked into the cached specular factors.
    pub shininess: f32,
    /// Largest density error a linear run may have, in domain units (paper eq. 10).
    pub error_threshold: u32,
    pub encoder: Encoder,
    pub smoothing: Smoothing,
    /// Memory the cache may use; a build that would exceed it must fail with an error.
    pub max_bytes: usize,
}

/// What a re-render depends on besides the TF.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameSettings {
    /// Shading coefficients (ambient, diffuse, specular applied at frame time), or `None` for DVR.
    /// `light` and `shininess` here equal the build's and may be ignored by a cache that baked them.
    pub shading: Option<Lighting>,
    /// The strategy of DVR frames (the other modes have their own evaluation).
    pub strategy: Strategy,
    /// The compositing mode; [`runcast::modes::Mode::Dvr`] for DVR and shaded.
    pub mode: Mode,
    /// TF B of merge and intermix (`None` for the other modes).
    pub tf2: Option<TransferFunction>,
}

/// Reported to the page after a build.
#[derive(Clone, Debug, Default, Serialize)]
pub struct BuildStats {
    pub build_ms: f64,
    /// Bytes the cache holds.
    pub bytes: usize,
    /// Uncompressed sample bytes over cache bytes (1 when nothing is compressed).
    pub compression: f64,
    /// Ray samples cached.
    pub samples: u64,
}

/// Why a view is decoded rather than drawn from the exact cache.
const OVER_LIMIT: &str = "the exact cache of this view would pass the memory this page may use \
                          (its share of the server's cache memory among the pages open): \
                          decoding every sample instead (slower; a smaller image or zoom, or \
                          fewer pages open, brings it back)";

/// Why a view is sampled from the volume every frame.
const RUNS_OVER_LIMIT: &str = "the run image of this view would pass the memory this page may \
                               use (its share of the server's cache memory among the pages \
                               open, at most runcast view --max-cache-mib): sampling the volume \
                               for every frame instead (slow; a smaller image or zoom, or fewer \
                               pages open, brings it back)";

/// Why a two-level view walks the runs every frame.
const STRETCHES_OVER_LIMIT: &str = "the stretches of this view's rays would pass the page's \
                                    memory limit: walking every sample instead (slower; a \
                                    smaller image or zoom brings them back)";

/// Reported to the page after each frame.
#[derive(Clone, Debug, Default, Serialize)]
pub struct FrameStats {
    pub render_ms: f64,
    /// Drawn by sampling the volume (a direct source, or a view over its memory limit), not
    /// from a run image.
    #[serde(skip)]
    pub direct: bool,
    /// The strategy actually used (a source may fall back).
    pub strategy: Option<Strategy>,
    /// Cache or table entries recomputed for this TF (engine only).
    pub entries_recomputed: Option<usize>,
    /// Pixels composited again; the rest kept their colour (engine only).
    pub pixels_recomposited: Option<usize>,
    /// Bytes held by the cache and the strategy's structures.
    pub cache_bytes: Option<usize>,
    /// A remark for the status line, e.g. that a setting is ignored.
    pub note: Option<String>,
}

/// Everything a page's renderer holds: its run image, the engine's caches and the modes'.
fn held(mr: &ModeRenderer) -> usize {
    usize::try_from(mr.held()).unwrap_or(usize::MAX)
}

/// Room for whatever a build asks: memory shared with no other page.
pub fn unshared() -> MemoryRoom {
    Arc::new(|_| true)
}

/// A per-page renderer with a per-view cache.
///
/// Contract: `rebuild` is always called once before the first `render`, and again whenever the
/// camera or a [`BuildSettings`] field changes; `render` is then called with the latest TF. Both
/// run on blocking threads, never on the async executor, and should not panic on valid inputs (the
/// server validates cameras, TFs and settings before calling). `progress` takes 0..=1 and may be
/// called as often as the source likes; the server throttles what it sends.
pub trait FrameSource: Send {
    /// Builds the cache for `cam`; stops early with an error once `cancel()` says so (the
    /// page has gone). `room(bytes)` tells the server's other pages what the build holds as
    /// it grows, and says whether they leave it that much (within `opts.max_bytes`); a build
    /// refused treats it as its memory limit.
    fn rebuild(
        &mut self,
        cam: &Camera,
        opts: &BuildSettings,
        progress: &(dyn Fn(f32) + Sync),
        cancel: &(dyn Fn() -> bool + Sync),
        room: &MemoryRoom,
    ) -> Result<BuildStats>;
    fn render(
        &mut self,
        tf: &TransferFunction,
        settings: &FrameSettings,
    ) -> Result<(&Image, FrameStats)>;
    /// Builds, right after `rebuild` and on the same thread, what frames with `settings` need
    /// before the first one, so that the page keeps its previews meanwhile instead of waiting
    /// on the first frame; `tf` is the TF when the build started. A failure is left for that
    /// frame to report. It gives up between its steps once `gone()` says the page has left.
    fn prepare(
        &mut self,
        _tf: &TransferFunction,
        _settings: &FrameSettings,
        _gone: &(dyn Fn() -> bool + Sync),
    ) {
    }
    /// Does work frames left for when the page waits for nothing (the engine's filtered
    /// streams, an X-ray page's exact cache, a two-level page's stretches), asking `stop`
    /// every few milliseconds whether an edit has come; returns whether work is left. Called
    /// on the page's worker thread between frames.
    fn idle(&mut self, _stop: &(dyn Fn() -> bool + Sync)) -> bool {
        false
    }
    /// Bytes the source's caches hold now, where it keeps count (reported after idle work,
    /// which may have grown them).
    fn cache_bytes(&self) -> Option<usize> {
        None
    }
    /// Frames that take long may ask `stop` as they go whether they are still wanted, and
    /// end with [`runcast::Error::Cancelled`] once it says no. Called once, before the first
    /// frame.
    fn stop_frames_when(&mut self, _stop: Stop) {}
    /// The frame just rendered has been sent: a source that draws each frame anew frees it
    /// (an 8192² image is 1 GiB) rather than hold it until the next.
    fn release_frame(&mut self) {}
}

/// Makes a page's source for the server's volume.
pub type SourceFactory = Arc<dyn Fn(Arc<Volume>) -> Box<dyn FrameSource> + Send + Sync>;

/// The default factory: [`EngineSource`], the paper's run cache.
pub fn engine_factory() -> SourceFactory {
    Arc::new(|vol| Box::new(EngineSource::new(vol)))
}

/// Every frame sampled from the volume: [`DirectSource`].
pub fn direct_factory() -> SourceFactory {
    Arc::new(|vol| Box::new(DirectSource::new(vol)))
}

/// The run engine: [`RunImage`] per view, [`runcast::engine::Engine`] strategies per TF change for DVR, the
/// [`ModeRenderer`] (which wraps the same engine) for the other compositing modes.
pub struct EngineSource {
    vol: Arc<Volume>,
    engine: Option<ModeRenderer>,
    /// A view whose run image would pass the memory limit: sampled from the volume.
    fallback: Option<DirectSource>,
    max_bytes: usize,
    /// The memory shared with the server's other pages, as the last build was given it.
    room: MemoryRoom,
    /// The last frame of a mode other than DVR.
    frame: Option<Image>,
    /// Handed to the fallback's frames, which take long (the engine's take milliseconds).
    stop: Option<Stop>,
}

impl EngineSource {
    pub fn new(vol: Arc<Volume>) -> Self {
        EngineSource {
            room: unshared(),
            vol,
            engine: None,
            fallback: None,
            max_bytes: usize::MAX,
            frame: None,
            stop: None,
        }
    }
}

impl FrameSource for EngineSource {
    fn stop_frames_when(&mut self, stop: Stop) {
        if let Some(d) = self.fallback.as_mut() {
            d.stop = Some(stop.clone());
        }
        self.stop = Some(stop);
    }

    fn release_frame(&mut self) {
        // The engine's image is its cache (the next frame edits it); the fallback's is not.
        if let Some(d) = self.fallback.as_mut() {
            d.release_frame();
        }
    }

    fn prepare(
        &mut self,
        tf: &TransferFunction,
        settings: &FrameSettings,
        gone: &(dyn Fn() -> bool + Sync),
    ) {
        // A DVR frame under `tf` builds what the strategy needs (the exact cache takes about as
        // long as the run image); under the exact strategy, the idle work then makes the
        // stream without the pieces `tf` makes transparent, and a second frame every chunk's
        // composite from it: the first frame after the build is then an edit of this one. The
        // other modes keep their own summaries, built on their first frame; X-ray is DVR of
        // white samples and uses the exact cache the same way. A view sampled from the volume
        // has nothing to prepare: each frame would be a full one, thrown away.
        if self.fallback.is_none() && matches!(settings.mode, Mode::Dvr | Mode::Xray) {
            let _ = self.render(tf, settings);
            if gone() {
                return;
            }
            self.idle(gone);
            if gone() {
                return;
            }
            let _ = self.render(tf, settings);
        }
    }

    fn idle(&mut self, stop: &(dyn Fn() -> bool + Sync)) -> bool {
        // An error here would be the next frame's to report.
        self.engine
            .as_mut()
            .is_some_and(|mr| mr.idle(stop).unwrap_or(false))
    }

    fn cache_bytes(&self) -> Option<usize> {
        self.engine.as_ref().map(held)
    }

    fn rebuild(
        &mut self,
        cam: &Camera,
        opts: &BuildSettings,
        progress: &(dyn Fn(f32) + Sync),
        cancel: &(dyn Fn() -> bool + Sync),
        room: &MemoryRoom,
    ) -> Result<BuildStats> {
        // Free the old cache first: two at once could double the memory.
        self.engine = None;
        self.fallback = None;
        let shading = opts.shaded.then(|| Lighting {
            light: opts.light,
            shininess: opts.shininess,
            ..Lighting::default()
        });
        let bo = BuildOptions {
            threshold: opts.error_threshold,
            encoder: opts.encoder,
            smooth: opts.smoothing,
            settings: RenderSettings {
                shading,
                ..Default::default()
            },
            max_bytes: opts.max_bytes as u64,
            // Shades are computed as rays first reach them: the rebuild after an orbit skips
            // the gradients of everything the TF hides, and the exact cache keeps them.
            lazy_shading: true,
            ..Default::default()
        };
        let t = Instant::now();
        let report = |d: usize, total: usize| {
            progress(if total == 0 {
                1.0
            } else {
                d as f32 / total as f32
            })
        };
        let runs = match RunImage::build_sharing(&self.vol, cam, &bo, &report, cancel, &**room) {
            Ok(runs) => runs,
            // The view is still drawn, sampled from the volume every frame (see `render`).
            Err(runcast::Error::MemoryLimit(_)) if !cancel() => {
                let mut direct = DirectSource::new(self.vol.clone());
                direct.stop = self.stop.clone();
                let stats = direct.rebuild(cam, opts, progress, cancel, room)?;
                self.fallback = Some(direct);
                return Ok(stats);
            }
            Err(e) => return Err(e.into()),
        };
        progress(1.0);
        let stats = BuildStats {
            build_ms: t.elapsed().as_secs_f64() * 1e3,
            bytes: runs.stats.total_bytes() as usize,
            compression: runs.stats.ratio(),
            samples: runs.stats.samples,
        };
        self.max_bytes = opts.max_bytes;
        self.room = room.clone();
        let mut mr = ModeRenderer::new(runs);
        mr.engine_mut().attach_volume(self.vol.clone());
        // Its exact cache asks the other pages for room too, before it is built.
        mr.engine_mut().share_memory(Some(room.clone()));
        // A filtered stream takes tens of milliseconds to make: between edits, not in a frame.
        mr.engine_mut().set_deferred_filters(true);
        // Likewise two-level stretches and an X-ray page's exact cache.
        mr.set_deferred(true);
        self.engine = Some(mr);
        Ok(stats)
    }

    fn render(
        &mut self,
        tf: &TransferFunction,
        settings: &FrameSettings,
    ) -> Result<(&Image, FrameStats)> {
        if let Some(direct) = self.fallback.as_mut() {
            let (img, mut stats) = direct.render(tf, settings)?;
            stats.note = Some(match stats.note {
                Some(n) => format!("{RUNS_OVER_LIMIT}; {n}"),
                None => RUNS_OVER_LIMIT.to_string(),
            });
            return Ok((img, stats));
        }
        let Some(mr) = self.engine.as_mut() else {
            return Err(Error::Invalid("render before rebuild".into()));
        };
        let t = Instant::now();
        let ctx = LutContext::new(&self.vol, mr.runs().step_ratio);
        let lut = Lut::new(tf, &ctx);
        if settings.mode != Mode::Dvr {
            let lut2 = settings.tf2.as_ref().map(|b| Lut::new(b, &ctx));
            let img = mr.render(&settings.mode, &lut, lut2.as_ref())?;
            let img = &*self.frame.insert(img);
            let cache = held(mr);
            let decoded = mr.over_limit();
            let note = if decoded {
                Some(match settings.mode {
                    Mode::TwoLevel { .. } => format!("two-level: {STRETCHES_OVER_LIMIT}"),
                    _ => format!("{}: {OVER_LIMIT}", settings.mode.name()),
                })
            } else {
                (settings.strategy != Strategy::Exact)
                    .then(|| format!("{}: the strategy applies to DVR only", settings.mode.name()))
            };
            return Ok((
                img,
                FrameStats {
                    render_ms: t.elapsed().as_secs_f64() * 1e3,
                    strategy: None,
                    cache_bytes: Some(cache),
                    note,
                    ..Default::default()
                },
            ));
        }
        // DVR frames go to the engine itself; the other modes' caches go first.
        let engine = mr.engine_for_dvr();
        let runs = engine.runs();
        if settings.strategy == Strategy::Samples && !engine.has_samples() {
            // Checked against the cap before anything is allocated, lossless runs or not.
            let lossy = runs.options.threshold != 0 || runs.shade.is_some();
            // Lossless runs are expanded where there is no volume to sample again.
            let need = engine.samples_bytes_needed(!lossy && !engine.has_volume());
            let total = (runs.stats.total_bytes() as usize)
                .saturating_add(engine.cache_bytes())
                .saturating_add(need);
            if total > self.max_bytes {
                return Err(runcast::Error::MemoryLimit(format!(
                    "the samples strategy would need {} MiB, over the cache limit",
                    need >> 20
                ))
                .into());
            }
            if !(self.room)(total as u64) {
                return Err(runcast::Error::MemoryLimit(format!(
                    "the samples strategy would need {} MiB, more than the server's other pages \
                     leave of the cache memory they share",
                    need >> 20
                ))
                .into());
            }
            if lossy {
                engine.attach_samples(&self.vol)?;
            }
        }
        let coef = settings.shading.as_ref().map(|l| Coefficients {
            ambient: l.ambient,
            diffuse: l.diffuse,
            specular: l.specular,
        });
        // A view whose exact cache would pass the page's memory limit (a close zoom, a large
        // image) is still drawn, by decoding every sample, and the page is told why.
        let strategy = engine.fitting(settings.strategy);
        let note = (strategy != settings.strategy).then(|| OVER_LIMIT.to_string());
        let cache = engine.runs().stats.total_bytes() as usize;
        let (img, st) = engine.render_frame(&lut, strategy, coef)?;
        Ok((
            img,
            FrameStats {
                render_ms: t.elapsed().as_secs_f64() * 1e3,
                strategy: Some(strategy),
                entries_recomputed: Some(st.entries_recomputed),
                pixels_recomposited: Some(st.pixels_recomposited),
                cache_bytes: Some(cache + st.cache_bytes),
                note,
                direct: false,
            },
        ))
    }
}

/// Reference and fallback: every frame is sampled from the volume, so it is correct but not
/// fast. Every mode is drawn (MIP, MinIP and average keep the rays' statistics from frame to
/// frame where they fit the memory limit). Ignores the codec settings and the strategy.
pub struct DirectSource {
    vol: Arc<Volume>,
    cam: Option<Camera>,
    build: Option<BuildSettings>,
    modes: DirectModes,
    frame: Option<Image>,
    stop: Option<Stop>,
}

impl DirectSource {
    pub fn new(vol: Arc<Volume>) -> Self {
        DirectSource {
            vol,
            cam: None,
            build: None,
            modes: DirectModes::default(),
            frame: None,
            stop: None,
        }
    }
}

impl FrameSource for DirectSource {
    fn stop_frames_when(&mut self, stop: Stop) {
        self.stop = Some(stop);
    }

    fn release_frame(&mut self) {
        self.frame = None;
    }

    fn rebuild(
        &mut self,
        cam: &Camera,
        opts: &BuildSettings,
        progress: &(dyn Fn(f32) + Sync),
        _cancel: &(dyn Fn() -> bool + Sync),
        _room: &MemoryRoom,
    ) -> Result<BuildStats> {
        cam.validate()?;
        progress(1.0);
        self.cam = Some(cam.clone());
        self.build = Some(opts.clone());
        // The statistics are the last view's.
        self.modes = DirectModes::new(opts.max_bytes as u64);
        Ok(BuildStats {
            build_ms: 0.0,
            bytes: 0,
            compression: 1.0,
            samples: 0,
        })
    }

    fn render(
        &mut self,
        tf: &TransferFunction,
        settings: &FrameSettings,
    ) -> Result<(&Image, FrameStats)> {
        let (Some(cam), Some(_)) = (&self.cam, &self.build) else {
            return Err(Error::Invalid("render before rebuild".into()));
        };
        let t = Instant::now();
        let rs = RenderSettings {
            shading: settings.shading.clone(),
            ..Default::default()
        };
        let mut r = DirectRenderer::new(&self.vol, cam, &rs)?;
        if let Some(stop) = &self.stop {
            r = r.stop_when(stop.clone());
        }
        let ctx = LutContext::new(&self.vol, r.sampler().step_ratio());
        let lut = Lut::new(tf, &ctx);
        let lut2 = settings.tf2.as_ref().map(|b| Lut::new(b, &ctx));
        let img = self.modes.render(&r, &settings.mode, &lut, lut2.as_ref())?;
        let img = &*self.frame.insert(img);
        let note = (settings.strategy != Strategy::Exact)
            .then(|| "direct renderer: strategy ignored".to_string());
        Ok((
            img,
            FrameStats {
                render_ms: t.elapsed().as_secs_f64() * 1e3,
                // Sampled from the volume: no strategy of the engine's.
                strategy: None,
                direct: true,
                cache_bytes: Some(self.modes.bytes()),
                note,
                ..Default::default()
            },
        ))
    }
}

/// A frame sampled from the volume at reduced resolution (longest side at most `max_side`,
/// never above the camera's own), in the frame's mode, for camera drags and for TF edits
/// while a rebuild runs.
pub fn preview(
    vol: &Volume,
    cam: &Camera,
    tf: &TransferFunction,
    settings: &FrameSettings,
    max_side: u32,
) -> Result<Image> {
    let side = cam.width.max(cam.height);
    let scale = (max_side.max(16) as f32 / side as f32).min(1.0);
    let mut c = cam.clone();
    c.width = ((cam.width as f32 * scale).round() as u32).max(1);
    c.height = ((cam.height as f32 * scale).round() as u32).max(1);
    let rs = RenderSettings {
        shading: settings.shading.clone(),
        ..Default::default()
    };
    let r = DirectRenderer::new(vol, &c, &rs)?;
    let ctx = LutContext::new(vol, r.sampler().step_ratio());
    let lut2 = settings.tf2.as_ref().map(|b| Lut::new(b, &ctx));
    Ok(DirectModes::new(0).render(&r, &settings.mode, &Lut::new(tf, &ctx), lut2.as_ref())?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn source() -> EngineSource {
        source_within(1 << 30)
    }

    fn source_within(max_bytes: usize) -> EngineSource {
        let vol = runcast::io::open("phantom:shepp-logan:32", &Default::default())
            .expect("phantom volume");
        let mut src = EngineSource::new(Arc::new(vol));
        let cam = Camera {
            width: 48,
            height: 40,
            ..Default::default()
        };
        let opts = BuildSettings {
            shaded: false,
            light: None,
            shininess: 20.0,
            error_threshold: 2,
            encoder: Encoder::Greedy,
            smoothing: Smoothing::None,
            max_bytes,
        };
        src.rebuild(&cam, &opts, &|_| {}, &|| false, &unshared())
            .expect("rebuild");
        src
    }

    #[test]
    fn a_view_whose_exact_cache_does_not_fit_is_decoded() {
        let tf = runcast::transfer::preset("grey").expect("preset");
        let mut roomy = source();
        let (want, stats) = roomy.render(&tf, &settings(Mode::Dvr)).expect("frame");
        let want = want.clone();
        assert!(stats.note.is_none());
        // Room for the run image, not for its exact cache.
        let runs = roomy
            .engine
            .as_ref()
            .map_or(0, |mr| mr.runs().stats.total_bytes());
        let mut tight = source_within(runs as usize + 1);
        let (got, stats) = tight.render(&tf, &settings(Mode::Dvr)).expect("frame");
        assert_eq!(stats.strategy, Some(Strategy::Decode));
        assert!(
            stats
                .note
                .is_some_and(|n| n.contains("memory this page may use"))
        );
        assert!(got.max_diff(&want) <= 1.0 / 255.0);
        // Merge and intermix draw their DVR images the same way.
        let mut merge = settings(Mode::Merge { weight: Some(0.5) });
        merge.tf2 = Some(tf.clone());
        let (got, stats) = tight.render(&tf, &merge).expect("merge frame");
        assert!(
            stats
                .note
                .is_some_and(|n| n.contains("memory this page may use"))
        );
        assert!(got.max_diff(&want) <= 1.0 / 255.0);
    }

    #[test]
    fn a_view_whose_run_image_does_not_fit_is_ray_cast() {
        let tf = runcast::transfer::preset("grey").expect("preset");
        let mut roomy = source();
        let want = roomy
            .render(&tf, &settings(Mode::Dvr))
            .expect("frame")
            .0
            .clone();
        let mut tight = source_within(4096);
        assert!(tight.engine.is_none() && tight.fallback.is_some());
        // Nothing to prepare: a frame would be a full one, thrown away.
        tight.prepare(&tf, &settings(Mode::Dvr), &|| false);
        assert!(tight.fallback.as_ref().is_some_and(|d| d.frame.is_none()));
        let (got, stats) = tight.render(&tf, &settings(Mode::Dvr)).expect("frame");
        assert_eq!(stats.strategy, None, "no engine strategy made it");
        assert!(
            stats
                .note
                .is_some_and(|n| n.contains("sampling the volume"))
        );
        // The direct ray caster samples as the run image does; the run image's error of 2
        // is all that tells them apart.
        assert!(got.psnr(&want) > 35.0, "{} dB", got.psnr(&want));
        // The other modes are drawn from the volume too.
        let mip = settings(Mode::Mip { attenuated: false });
        let want = roomy.render(&tf, &mip).expect("frame").0.clone();
        let (got, stats) = tight.render(&tf, &mip).expect("MIP frame");
        assert!(
            stats
                .note
                .is_some_and(|n| n.contains("sampling the volume"))
        );
        assert!(got.psnr(&want) > 35.0, "{} dB", got.psnr(&want));
    }

    /// A preview is drawn in the frame's mode (it was always DVR), at its reduced size.
    #[test]
    fn previews_follow_the_mode() {
        let vol = runcast::io::open("phantom:shepp-logan:32", &Default::default()).unwrap();
        let cam = Camera {
            width: 96,
            height: 80,
            ..Default::default()
        };
        let tf = runcast::transfer::preset("grey").unwrap();
        let mip = Mode::parse("mip").unwrap();
        let dvr = preview(&vol, &cam, &tf, &settings(Mode::Dvr), 48).unwrap();
        let got = preview(&vol, &cam, &tf, &settings(mip.clone()), 48).unwrap();
        assert_eq!((got.width, got.height), (48, 40));
        let small = Camera {
            width: 48,
            height: 40,
            ..cam
        };
        let r = DirectRenderer::new(&vol, &small, &RenderSettings::default()).unwrap();
        let ctx = LutContext::new(&vol, r.sampler().step_ratio());
        let want = DirectModes::new(0)
            .render(&r, &mip, &Lut::new(&tf, &ctx), None)
            .unwrap();
        assert!(
            got.pixels == want.pixels,
            "the preview is not the mode's image"
        );
        assert!(got.pixels != dvr.pixels, "MIP and DVR previews alike");
    }

    fn settings(mode: Mode) -> FrameSettings {
        FrameSettings {
            shading: None,
            strategy: Strategy::Exact,
            mode,
            tf2: None,
        }
    }

    fn cache_bytes(src: &EngineSource) -> usize {
        src.engine
            .as_ref()
            .map_or(0, |mr| mr.engine().cache_bytes())
    }

    #[test]
    fn prepare_builds_the_exact_cache_before_the_first_dvr_frame() {
        let mut src = source();
        assert_eq!(
            cache_bytes(&src),
            0,
            "a rebuild alone builds no exact cache"
        );
        let tf = runcast::transfer::preset("grey").expect("preset");
        src.prepare(&tf, &settings(Mode::Dvr), &|| false);
        let prepared = cache_bytes(&src);
        assert!(prepared > 0, "prepare builds the exact cache");
        let (_, stats) = src.render(&tf, &settings(Mode::Dvr)).expect("frame");
        assert_eq!(stats.strategy, Some(Strategy::Exact));
        assert_eq!(
            stats.pixels_recomposited,
            Some(0),
            "the first frame under the same TF is the prepared one"
        );
        assert_eq!(
            cache_bytes(&src),
            prepared,
            "the first frame uses the prepared cache"
        );
    }

    /// Frames leave filtered streams to idle time; prepare does that work, and idle gives up
    /// when told to.
    #[test]
    fn frames_leave_filtered_streams_to_idle_time() {
        let mut src = source();
        let tf = |lo: f64| TransferFunction {
            name: String::new(),
            units: runcast::transfer::Units::Relative,
            opacity: vec![[0.0, 0.0], [lo, 0.0], [1.0, 0.5]],
            color: vec![[0.0, 1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0]],
            shading: None,
        };
        let idle_work = |s: &EngineSource| {
            s.engine
                .as_ref()
                .is_some_and(|mr| mr.engine().has_idle_work())
        };
        // A page that has left stops prepare after its first frame: the idle work is left.
        src.prepare(&tf(0.3), &settings(Mode::Dvr), &|| true);
        assert!(cache_bytes(&src) > 0, "the first frame was drawn");
        assert!(
            idle_work(&src),
            "a page that has gone gets no idle work done"
        );
        let mut src = source();
        src.prepare(&tf(0.3), &settings(Mode::Dvr), &|| false);
        assert!(!idle_work(&src), "prepare does the idle work");
        src.render(&tf(0.5), &settings(Mode::Dvr)).expect("frame");
        assert!(
            idle_work(&src),
            "a new set of transparent values is left for idle time"
        );
        assert!(src.idle(&|| true), "stopped at once: the work is left");
        assert!(idle_work(&src));
        assert!(!src.idle(&|| false), "idle finishes");
        assert!(!idle_work(&src));
    }

    #[test]
    fn prepare_leaves_other_modes_alone() {
        let mut src = source();
        let tf = runcast::transfer::preset("grey").expect("preset");
        src.prepare(&tf, &settings(Mode::Mip { attenuated: false }), &|| false);
        assert_eq!(cache_bytes(&src), 0);
    }
}
