//! The per-view cache: every ray's samples, quantised and stored as compressed runs.
//!
//! For a fixed camera a [`RunImage`] holds, per pixel, a [`RaySegment`]: where the ray's
//! samples start on its lattice and how many there are; the ray's run stream is its range of
//! one contiguous buffer, found by the [`Streams`] offsets. A segment has its own start and
//! end, so a brick of a larger volume can later cache its own stretch of every ray and
//! composite partial rays.
//!
//! In shaded mode the pre-shaded diffuse and specular factors (8-bit, 0..1) are kept in their
//! own run streams with their own threshold, traversed in step with the densities.

use crate::camera::{Camera, View};
use crate::codec::{self, Encoder, Width};
use crate::compositor::RenderSettings;
use crate::error::{Error, Result};
use crate::sampler::{Sampler, Span};
use crate::shading::Shader;
use crate::volume::{Domain, Volume};
use rayon::prelude::*;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Memory shared with other caches (a server's pages): asked with the bytes a cache would
/// hold, it records them for the others and says whether they leave that much.
pub type MemoryRoom = std::sync::Arc<dyn Fn(u64) -> bool + Send + Sync>;

/// Smoothing of each ray's samples before encoding (paper, end of §3.2).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Smoothing {
    #[default]
    None,
    Median3,
    Box3,
}

impl Smoothing {
    pub fn apply(self, s: &mut [i32]) {
        match self {
            Smoothing::None => {}
            Smoothing::Median3 => codec::median3(s),
            Smoothing::Box3 => codec::box3(s),
        }
    }
}

/// Everything that decides what a RunImage holds; changing any of it means a rebuild.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BuildOptions {
    /// Largest error of a decoded density, in domain units (0 = lossless).
    pub threshold: u32,
    pub encoder: Encoder,
    pub smooth: Smoothing,
    /// Step and early termination; with `shading` set, the samples are pre-shaded.
    pub settings: RenderSettings,
    /// Largest error of a decoded shading factor, on the 0..1 scale.
    pub shade_threshold: f32,
    /// Most bytes the run buffers may take.
    pub max_bytes: u64,
    /// Shade a sample only when a ray first reaches it under some TF (paper §3.2), caching the
    /// factors uncompressed; the build then does no gradient work. Needs the volume at render
    /// time ([`crate::engine::Engine::attach_volume`]).
    pub lazy_shading: bool,
}

impl Default for BuildOptions {
    fn default() -> Self {
        BuildOptions {
            threshold: 0,
            encoder: Encoder::Greedy,
            smooth: Smoothing::None,
            settings: RenderSettings::default(),
            shade_threshold: 0.1,
            max_bytes: 4 << 30,
            lazy_shading: false,
        }
    }
}

/// One ray's stretch of samples and where its runs are.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RaySegment {
    /// Lattice index of the first sample (t = first · step).
    pub first: i64,
    /// Number of samples.
    pub count: u32,
}

/// Per-pixel byte ranges into one contiguous buffer.
#[derive(Clone, Debug, Default)]
pub struct Streams {
    pub bytes: Vec<u8>,
    /// `offsets[i]..offsets[i + 1]` is pixel i's stream.
    pub offsets: Vec<u64>,
}

impl Streams {
    #[inline(always)]
    pub fn get(&self, i: usize) -> &[u8] {
        &self.bytes[self.offsets[i] as usize..self.offsets[i + 1] as usize]
    }
    /// Empty streams for `n` pixels whose bytes are expected to take at most `room` bytes:
    /// that much is reserved where it can be, as capacity never written takes no memory, so
    /// that appending rows seldom moves what is already there.
    /// The offsets are needed in full: where there is no memory for them, an error, not an
    /// abort.
    fn with_room(n: usize, room: u64) -> Result<Self> {
        let mut bytes = Vec::new();
        let _ = bytes.try_reserve_exact(usize::try_from(room).unwrap_or(usize::MAX));
        let mut offsets = Vec::new();
        offsets
            .try_reserve_exact(n.saturating_add(1))
            .map_err(|_| {
                Error::MemoryLimit(format!(
                    "no memory for the stream offsets of {n} rays ({} MiB)",
                    (n as u64 * 8) >> 20
                ))
            })?;
        offsets.push(0);
        Ok(Streams { bytes, offsets })
    }

    /// Appends a row's streams: their bytes, and each ray's length in them.
    fn push_row(&mut self, (bytes, lens): (Vec<u8>, Vec<u32>)) {
        let mut at = self.bytes.len() as u64;
        for l in lens {
            at += l as u64;
            self.offsets.push(at);
        }
        self.bytes.extend_from_slice(&bytes);
    }

    /// Gives back the capacity reserved and not used.
    fn finish(mut self) -> Self {
        self.bytes.shrink_to_fit();
        self
    }
}

/// Pre-shaded factors, each in its own streams of 8-bit values.
#[derive(Clone, Debug)]
pub struct ShadeRuns {
    pub diffuse: Streams,
    pub specular: Streams,
}

/// Shading factors filled in on first use: `diffuse << 8 | specular` per sample, `u16::MAX`
/// while not yet computed. Each pixel's slots are written only by the thread rendering it.
#[derive(Debug)]
pub struct LazyShades {
    /// `offsets[i]` is pixel i's first slot.
    pub offsets: Vec<u64>,
    pub slots: Vec<std::sync::atomic::AtomicU16>,
}

impl LazyShades {
    pub const EMPTY: u16 = u16::MAX;
}

impl Clone for LazyShades {
    fn clone(&self) -> Self {
        LazyShades {
            offsets: self.offsets.clone(),
            slots: self
                .slots
                .iter()
                .map(|s| std::sync::atomic::AtomicU16::new(s.load(Ordering::Relaxed)))
                .collect(),
        }
    }
}

/// Sizes and times of a build.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct RunStats {
    pub samples: u64,
    /// Bytes the samples take uncompressed (1 or 2 per sample; 3 or 4 with shades).
    pub raw_bytes: u64,
    /// Bytes of the density run streams.
    pub density_bytes: u64,
    /// Bytes of the shading run streams.
    pub shade_bytes: u64,
    /// Bytes of the per-pixel tables (segments and offsets).
    pub index_bytes: u64,
    pub build_seconds: f64,
}

impl RunStats {
    /// Raw sample bytes over compressed run bytes (the paper's compression ratio).
    pub fn ratio(&self) -> f64 {
        self.raw_bytes as f64 / (self.density_bytes + self.shade_bytes).max(1) as f64
    }
    pub fn total_bytes(&self) -> u64 {
        self.density_bytes + self.shade_bytes + self.index_bytes
    }
}

/// The per-view run cache.
#[derive(Clone, Debug)]
pub struct RunImage {
    pub width: u32,
    pub height: u32,
    pub domain: Domain,
    pub value_width: Width,
    pub segments: Vec<RaySegment>,
    pub density: Streams,
    pub shade: Option<ShadeRuns>,
    /// Lazily computed shades (instead of `shade`) with [`BuildOptions::lazy_shading`].
    pub lazy: Option<LazyShades>,
    pub options: BuildOptions,
    pub camera: Camera,
    /// Opacity-correction exponent of the step.
    pub step_ratio: f32,
    pub stats: RunStats,
}

/// Calls `f(row, span, samples, shades)` for every ray, rows in parallel, and hands each
/// finished row to `take`, in order. Shared by the RunImage build and the uncompressed sample
/// cache, so that every strategy sees the same samples. Rows not begun when `stop()` says so
/// are skipped, and so are the rows after them.
///
/// Rows are sampled a block at a time: `take` can append them to one buffer while no more
/// than a block of rows is held apart from it, so a build takes little more memory than what
/// it builds.
#[allow(clippy::too_many_arguments)]
pub(crate) fn sample_rows<R: Send>(
    vol: &Volume,
    camera: &Camera,
    settings: &RenderSettings,
    smooth: Smoothing,
    progress: &(dyn Fn(usize, usize) + Sync),
    f: impl Fn(&mut R, Span, &[i32], Option<(&[i32], &[i32])>) + Sync,
    new_row: impl Fn() -> R + Sync,
    stop: &(dyn Fn() -> bool + Sync),
    mut take: impl FnMut(R),
) -> Result<(Vec<RaySegment>, View, f32)> {
    settings.validate()?;
    let sampler = Sampler::new(vol, settings.step)?;
    let view = camera.view(vol.extent())?;
    let shader = settings
        .shading
        .as_ref()
        .map(|l| Shader::for_volume(l, &view, vol));
    let h = view.height as usize;
    let done = AtomicUsize::new(0);
    let sample_row = |y: u32| {
        let mut row = new_row();
        // The caller needs no more rows (its memory limit is passed, or the work was
        // cancelled): the rows left are skipped.
        if stop() {
            return (row, Vec::new());
        }
        let mut segs = Vec::with_capacity(view.width as usize);
        let mut vals = Vec::new();
        let mut q = Vec::new();
        let (mut dif, mut spec) = (Vec::new(), Vec::new());
        let mut grads = Vec::new();
        let dom = sampler.domain();
        for x in 0..view.width {
            let ray = view.ray(x, y);
            let span = sampler.span(&ray);
            vals.clear();
            q.clear();
            sampler.samples(&ray, span, &mut vals);
            q.extend(vals.iter().map(|&v| dom.quantise(v)));
            smooth.apply(&mut q);
            let shades = shader.as_ref().map(|sh| {
                dif.clear();
                spec.clear();
                grads.clear();
                sampler.gradients(&ray, span.first, span.count as usize, &mut grads);
                for &g in &grads {
                    let (d, s) = sh.factors(g);
                    dif.push(unit_to_u8(d));
                    spec.push(unit_to_u8(s));
                }
                smooth.apply(&mut dif);
                smooth.apply(&mut spec);
                (&dif[..], &spec[..])
            });
            f(&mut row, span, &q, shades);
            segs.push(RaySegment {
                first: span.first,
                count: span.count,
            });
        }
        let d = done.fetch_add(1, Ordering::Relaxed) + 1;
        progress(d, h);
        (row, segs)
    };
    // A sixteenth of the image a block, and enough rows that no thread waits long for the
    // others at a block's end.
    let block = h.div_ceil(16).max(4 * rayon::current_num_threads()) as u32;
    let mut segments = Vec::with_capacity(view.pixel_count());
    let mut y = 0;
    while y < view.height && !stop() {
        let end = y.saturating_add(block).min(view.height);
        let rows: Vec<(R, Vec<RaySegment>)> = (y..end).into_par_iter().map(sample_row).collect();
        for (r, s) in rows {
            segments.extend(s);
            take(r);
        }
        y = end;
    }
    Ok((segments, view, sampler.step_ratio()))
}

#[inline(always)]
pub(crate) fn unit_to_u8(x: f32) -> i32 {
    (x.clamp(0.0, 1.0) * 255.0 + 0.5) as i32
}

#[derive(Default)]
struct RowStreams {
    density: (Vec<u8>, Vec<u32>),
    diffuse: (Vec<u8>, Vec<u32>),
    specular: (Vec<u8>, Vec<u32>),
}

/// Encodes one ray's `samples` onto a row's stream; returns the bytes it took.
fn push_stream(
    s: &mut (Vec<u8>, Vec<u32>),
    samples: &[i32],
    t: u32,
    w: Width,
    enc: Encoder,
) -> usize {
    let before = s.0.len();
    codec::encode(samples, t, w, enc, &mut s.0);
    let n = s.0.len() - before;
    s.1.push(n as u32);
    n
}

/// How many samples the rays of `camera` take through `vol`, from their spans alone.
fn view_samples(vol: &Volume, camera: &Camera, settings: &RenderSettings) -> Result<u64> {
    let sampler = Sampler::new(vol, settings.step)?;
    let view = camera.view(vol.extent())?;
    Ok((0..view.height)
        .into_par_iter()
        .map(|y| {
            (0..view.width)
                .map(|x| sampler.span(&view.ray(x, y)).count as u64)
                .sum::<u64>()
        })
        .sum())
}

impl RunImage {
    /// Samples every ray of the camera and encodes it. `progress(done, total)` is called as
    /// rows finish.
    pub fn build(
        vol: &Volume,
        camera: &Camera,
        opts: &BuildOptions,
        progress: &(dyn Fn(usize, usize) + Sync),
    ) -> Result<Self> {
        Self::build_cancellable(vol, camera, opts, progress, &|| false)
    }

    /// As [`RunImage::build`], but rows not begun once `cancel()` says so are skipped and the
    /// build ends with [`Error::Cancelled`]: a server stops building for a page that has gone.
    /// Whether lossless runs of this view would take little more memory than runs at
    /// `opts.threshold` (at most a quarter more, as on piecewise-constant data such as a
    /// phantom): then the lossy error buys nothing. Judged from run images of every eighth
    /// ray each way, 1/64 of a build's work.
    pub fn lossless_costs_little(
        vol: &Volume,
        camera: &Camera,
        opts: &BuildOptions,
    ) -> Result<bool> {
        if opts.threshold == 0 {
            return Ok(true);
        }
        let mut small = camera.clone();
        small.width = camera.width.div_ceil(8);
        small.height = camera.height.div_ceil(8);
        let bytes = |threshold: u32| -> Result<u64> {
            let o = BuildOptions {
                threshold,
                ..opts.clone()
            };
            let r = RunImage::build(vol, &small, &o, &|_, _| {})?;
            Ok(r.stats.density_bytes)
        };
        let (lossy, lossless) = (bytes(opts.threshold)?, bytes(0)?);
        Ok(lossless <= lossy.saturating_add(lossy / 4))
    }

    pub fn build_cancellable(
        vol: &Volume,
        camera: &Camera,
        opts: &BuildOptions,
        progress: &(dyn Fn(usize, usize) + Sync),
        cancel: &(dyn Fn() -> bool + Sync),
    ) -> Result<Self> {
        Self::build_sharing(vol, camera, opts, progress, cancel, &|_| true)
    }

    /// As [`RunImage::build_cancellable`], for a build that shares memory with others (a
    /// server's pages): `room(bytes)` is asked as rows begin whether the build may hold
    /// `bytes`, the most it holds so far, and may tell others as much. Once it says no, the
    /// build ends with [`Error::MemoryLimit`], as it does past `opts.max_bytes`.
    pub fn build_sharing(
        vol: &Volume,
        camera: &Camera,
        opts: &BuildOptions,
        progress: &(dyn Fn(usize, usize) + Sync),
        cancel: &(dyn Fn() -> bool + Sync),
        room: &(dyn Fn(u64) -> bool + Sync),
    ) -> Result<Self> {
        let start = std::time::Instant::now();
        if !(opts.shade_threshold.is_finite() && (0.0..=1.0).contains(&opts.shade_threshold)) {
            return Err(Error::Invalid(format!(
                "shade threshold {} must be within 0..1",
                opts.shade_threshold
            )));
        }
        let domain = vol.domain();
        let w = Width::for_range(domain.min, domain.max);
        let st = (opts.shade_threshold * 255.0 + 1e-4).floor() as u32;
        let lazy = opts.lazy_shading && opts.settings.shading.is_some();
        // The view's samples, counted before any is taken (a ray's span is a box
        // intersection): images whose raw samples could not fit even compressed four times
        // are refused at once, and so are those whose lazy shade slots and per-ray index alone
        // pass the limit.
        let est = view_samples(vol, camera, &opts.settings)?;
        let over = |bytes: u64| {
            Error::MemoryLimit(format!(
                "a {}x{} run image of this view takes at least {:.1} MiB, over the memory limit of \
                 {:.1} MiB (a smaller image or zoom, or a larger step, takes less)",
                camera.width,
                camera.height,
                bytes as f64 / 1048576.0,
                opts.max_bytes as f64 / 1048576.0
            ))
        };
        let pixels = camera.width as u64 * camera.height as u64;
        // Eagerly shaded: the shade factors are runs of their own.
        let shaded = opts.settings.shading.is_some() && !lazy;
        // Each ray's segment and stream offsets (three streams shaded), and a lazily shaded
        // image's offsets of its shade slots.
        let per_ray = std::mem::size_of::<RaySegment>() as u64
            + if shaded { 24 } else { 8 }
            + if lazy { 8 } else { 0 };
        let index = pixels * per_ray;
        let fixed = index + if lazy { est * 2 } else { 0 };
        if est.saturating_mul(w.bytes() as u64) > opts.max_bytes.saturating_mul(4) {
            return Err(over(est.saturating_mul(w.bytes() as u64) / 4));
        }
        if fixed > opts.max_bytes {
            return Err(over(fixed));
        }
        let shared_out = |bytes: u64| {
            Error::MemoryLimit(format!(
                "a {}x{} run image of this view reached {:.1} MiB, more than the other caches \
                 sharing its memory leave it",
                camera.width,
                camera.height,
                bytes as f64 / 1048576.0
            ))
        };
        if !room(fixed) {
            return Err(shared_out(fixed));
        }
        // A view whose samples would not fit uncompressed may not fit compressed either, which
        // the build would find only at the limit (a minute and gigabytes in at 8192², or at
        // 1023² with long rays). A run image of every eighth ray each way, 1/64 of the work,
        // says first; of every fourth or every other one on smaller images, so that it still
        // holds thousands of rays.
        let raw = est.saturating_mul(w.bytes() as u64 + if shaded { 2 } else { 0 });
        if raw.saturating_add(fixed) > opts.max_bytes && pixels >= 64 {
            let every = if pixels >= 1 << 18 {
                8
            } else if pixels >= 1 << 14 {
                4
            } else {
                2
            };
            let mut small = camera.clone();
            small.width = camera.width.div_ceil(every);
            small.height = camera.height.div_ceil(every);
            let probe = RunImage::build_cancellable(vol, &small, opts, &|_, _| {}, cancel)?;
            let streams = probe
                .stats
                .total_bytes()
                .saturating_sub(probe.stats.index_bytes);
            let expect = streams
                .saturating_mul(pixels)
                .checked_div(small.width as u64 * small.height as u64)
                .unwrap_or(0)
                .saturating_add(fixed);
            // A margin for what a sample of rays can miss (their bytes a ray are within 1-2%
            // of the whole image's here): only a clear excess is refused.
            if expect > opts.max_bytes.saturating_add(opts.max_bytes / 20) {
                return Err(Error::MemoryLimit(format!(
                    "a {}x{} run image of this view would take about {:.0} MiB (from a run image \
                     of every {} ray each way), over the memory limit of {:.1} MiB (a smaller \
                     image or zoom, or a larger step, takes less)",
                    camera.width,
                    camera.height,
                    expect as f64 / 1048576.0,
                    ["", "", "other", "", "fourth", "", "", "", "eighth"][every as usize],
                    opts.max_bytes as f64 / 1048576.0
                )));
            }
        }
        // The encoded bytes so far: the build stops once they pass the limit, instead of
        // finishing a run image it must then refuse.
        let used = std::sync::atomic::AtomicU64::new(fixed);
        let add = |bytes: usize| {
            used.fetch_add(bytes as u64, std::sync::atomic::Ordering::Relaxed);
        };
        let over_limit = || used.load(std::sync::atomic::Ordering::Relaxed) > opts.max_bytes;
        // Once refused, the build stops: it asks no more.
        let refused = std::sync::atomic::AtomicBool::new(false);
        let out_of_room = || {
            refused.load(std::sync::atomic::Ordering::Relaxed)
                || !room(used.load(std::sync::atomic::Ordering::Relaxed)) && {
                    refused.store(true, std::sync::atomic::Ordering::Relaxed);
                    true
                }
        };
        let stop = || over_limit() || cancel() || out_of_room();
        let mut sample_settings = opts.settings.clone();
        if lazy {
            sample_settings.shading = None;
        }
        let n = camera.width as usize * camera.height as usize;
        // Every sample takes at most its value and a run header's byte (a LIST of one between
        // POLYs), and the run image no more than its limit.
        let expected = |per_sample: u64| {
            est.saturating_mul(per_sample)
                .min(opts.max_bytes.saturating_sub(fixed))
        };
        let mut density = Streams::with_room(n, expected(w.bytes() as u64 + 1))?;
        let mut shade = match shaded {
            true => Some(ShadeRuns {
                diffuse: Streams::with_room(n, expected(2))?,
                specular: Streams::with_room(n, expected(2))?,
            }),
            false => None,
        };
        let (segments, _view, step_ratio) = sample_rows(
            vol,
            camera,
            &sample_settings,
            opts.smooth,
            progress,
            |row: &mut RowStreams, _span, q, shades| {
                add(push_stream(
                    &mut row.density,
                    q,
                    opts.threshold,
                    w,
                    opts.encoder,
                ));
                if let Some((d, s)) = shades {
                    add(push_stream(
                        &mut row.diffuse,
                        d,
                        st,
                        Width::U8,
                        opts.encoder,
                    ));
                    add(push_stream(
                        &mut row.specular,
                        s,
                        st,
                        Width::U8,
                        opts.encoder,
                    ));
                }
            },
            RowStreams::default,
            &stop,
            |row| {
                density.push_row(row.density);
                if let Some(sh) = shade.as_mut() {
                    sh.diffuse.push_row(row.diffuse);
                    sh.specular.push_row(row.specular);
                }
            },
        )?;
        if over_limit() {
            return Err(over(used.into_inner()));
        }
        if cancel() {
            return Err(Error::Cancelled);
        }
        if refused.into_inner() {
            return Err(shared_out(used.into_inner()));
        }
        let n = segments.len();
        // A `cancel` that said yes for a while and then no again skipped rows.
        if n != camera.width as usize * camera.height as usize {
            return Err(Error::Cancelled);
        }
        let density = density.finish();
        let shade = shade.map(|s| ShadeRuns {
            diffuse: s.diffuse.finish(),
            specular: s.specular.finish(),
        });
        let samples: u64 = segments.iter().map(|s| s.count as u64).sum();
        let lazy = lazy.then(|| {
            let offsets = sample_offsets(&segments);
            let slots = (0..samples)
                .map(|_| std::sync::atomic::AtomicU16::new(LazyShades::EMPTY))
                .collect();
            LazyShades { offsets, slots }
        });
        let shade_bytes = shade.as_ref().map_or(0, |s| {
            (s.diffuse.bytes.len() + s.specular.bytes.len()) as u64
        }) + if lazy.is_some() { samples * 2 } else { 0 };
        let stats = RunStats {
            samples,
            raw_bytes: samples * (w.bytes() as u64 + if shaded || lazy.is_some() { 2 } else { 0 }),
            density_bytes: density.bytes.len() as u64,
            shade_bytes,
            index_bytes: n as u64 * per_ray,
            build_seconds: start.elapsed().as_secs_f64(),
        };
        if stats.total_bytes() > opts.max_bytes {
            return Err(over(stats.total_bytes()));
        }
        if !room(stats.total_bytes()) {
            return Err(shared_out(stats.total_bytes()));
        }
        Ok(RunImage {
            width: camera.width,
            height: camera.height,
            domain,
            value_width: w,
            segments,
            density,
            shade,
            lazy,
            options: opts.clone(),
            camera: camera.clone(),
            step_ratio,
            stats,
        })
    }

    pub fn pixel_count(&self) -> usize {
        self.segments.len()
    }

    /// Decodes one ray's densities (validating the stream).
    pub fn decode_ray(&self, i: usize) -> Result<Vec<i32>> {
        let seg = self.segments[i];
        let v = codec::decode(
            self.density.get(i),
            self.value_width,
            (self.domain.min, self.domain.max),
            seg.count as usize,
        )?;
        if v.len() != seg.count as usize {
            return Err(Error::Codec(format!(
                "ray {i} decodes to {} samples, expected {}",
                v.len(),
                seg.count
            )));
        }
        Ok(v)
    }

    /// Checks every stream once, so renderers can trust lengths and value ranges.
    pub fn validate(&self) -> Result<()> {
        (0..self.pixel_count()).into_par_iter().try_for_each(|i| {
            self.decode_ray(i)?;
            if let Some(sh) = &self.shade {
                for s in [&sh.diffuse, &sh.specular] {
                    let v = codec::decode(
                        s.get(i),
                        Width::U8,
                        (0, 255),
                        self.segments[i].count as usize,
                    )?;
                    if v.len() != self.segments[i].count as usize {
                        return Err(Error::Codec(format!(
                            "ray {i}: shade stream has {} samples",
                            v.len()
                        )));
                    }
                }
            }
            Ok(())
        })
    }
}

/// No progress reporting.
pub fn no_progress(_: usize, _: usize) {}

/// Where each ray's samples start among all rays' samples, one past the last at the end.
pub(crate) fn sample_offsets(segments: &[RaySegment]) -> Vec<u64> {
    let mut offsets = Vec::with_capacity(segments.len() + 1);
    let mut at = 0u64;
    offsets.push(0);
    for s in segments {
        at += s.count as u64;
        offsets.push(at);
    }
    offsets
}

#[cfg(test)]
mod tests {
    use super::*;

    fn phantom() -> Volume {
        crate::phantom::from_spec("shepp-logan:64", 1 << 20).unwrap()
    }

    /// An 8-bit noise volume `side` voxels a side (a linear congruential sequence from
    /// `seed`): its lossless runs are about as large as its samples.
    fn noise(side: usize, seed: u32) -> Volume {
        let mut x = seed;
        let data = (0..side * side * side)
            .map(|_| {
                x = x.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (x >> 24) as u8
            })
            .collect();
        Volume::new([side; 3], [1.0; 3], crate::volume::Scalars::U8(data)).unwrap()
    }

    /// A large view whose runs clearly pass the limit is refused from a run image of every
    /// eighth ray, before the build: noise, whose runs are as large as its samples.
    #[test]
    fn a_view_far_over_the_limit_is_refused_before_it_is_built() {
        let vol = noise(64, 12345);
        let cam = Camera {
            width: 1024,
            height: 1024,
            ..Default::default()
        };
        let opts = BuildOptions {
            max_bytes: 40 << 20,
            ..Default::default()
        };
        let rows = std::sync::atomic::AtomicUsize::new(0);
        let progress = |_: usize, _: usize| {
            rows.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        };
        let e = RunImage::build(&vol, &cam, &opts, &progress)
            .unwrap_err()
            .to_string();
        assert!(e.contains("from a run image of every eighth ray"), "{e}");
        assert_eq!(rows.into_inner(), 0, "the build began");
    }

    /// Runs `f` on two threads: rows are checked as they start, and on a machine with as many
    /// threads as rows every row would start before any had finished.
    fn two_threads<T: Send>(f: impl FnOnce() -> T + Send) -> T {
        rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap()
            .install(f)
    }

    fn cam(side: u32) -> Camera {
        Camera {
            width: side,
            height: side,
            ..Camera::default()
        }
    }

    #[test]
    fn a_build_past_its_memory_limit_stops_early() {
        // Noise: lossless runs are about as large as the samples, so the bound before
        // sampling lets the view through and the running count must stop it (on an image too
        // small to probe first), or the probe refuses it before a row is sampled.
        let vol = noise(32, 1);
        let lossless = BuildOptions {
            threshold: 0,
            ..Default::default()
        };
        for side in [7, 64] {
            let fits = RunImage::build(&vol, &cam(side), &lossless, &no_progress).unwrap();
            let rows = AtomicUsize::new(0);
            let count = |_: usize, _: usize| {
                rows.fetch_add(1, Ordering::Relaxed);
            };
            let opts = BuildOptions {
                max_bytes: fits.stats.index_bytes + fits.stats.density_bytes / 2,
                ..lossless.clone()
            };
            let e = two_threads(|| RunImage::build(&vol, &cam(side), &opts, &count))
                .unwrap_err()
                .to_string();
            assert!(e.contains("over the"), "{e}");
            let n = rows.load(Ordering::Relaxed);
            if side == 7 {
                // Sampling started; rows already started finish, the others are skipped.
                assert!(
                    n > 0 && n < 7,
                    "{n} rows: {e} (whole: {} bytes)",
                    fits.stats.total_bytes()
                );
            } else {
                assert_eq!(n, 0, "the probe let it start: {e}");
                assert!(e.contains("from a run image of every"), "{e}");
            }
        }
    }

    /// A build sharing its memory stops once the room it is given runs out, having told
    /// the room how much it held as it went; room for the whole builds it as it would alone.
    #[test]
    fn a_build_that_shares_memory_stops_where_the_others_leave_no_room() {
        let vol = phantom();
        let opts = BuildOptions::default();
        let alone = RunImage::build(&vol, &cam(64), &opts, &no_progress).unwrap();
        let size = alone.stats.total_bytes();
        let half_way = alone.stats.index_bytes + alone.stats.density_bytes / 2;
        let asked = std::sync::Mutex::new(Vec::new());
        let half = |bytes: u64| {
            asked.lock().unwrap().push(bytes);
            bytes <= half_way
        };
        let e = two_threads(|| {
            RunImage::build_sharing(&vol, &cam(64), &opts, &no_progress, &|| false, &half)
        })
        .unwrap_err();
        assert!(matches!(e, Error::MemoryLimit(_)), "{e}");
        assert!(e.to_string().contains("other caches"), "{e}");
        let asked = asked.into_inner().unwrap();
        // Asked as rows began, with what the build held, which grew past the room.
        assert!(asked.len() > 2, "{asked:?}");
        assert!(asked.iter().any(|&b| b > half_way), "{asked:?}");
        let whole = |bytes: u64| bytes <= size;
        let shared = two_threads(|| {
            RunImage::build_sharing(&vol, &cam(64), &opts, &no_progress, &|| false, &whole)
        })
        .unwrap();
        assert_eq!(shared.density.bytes, alone.density.bytes);
        assert_eq!(shared.density.offsets, alone.density.offsets);
    }

    #[test]
    fn a_cancelled_build_stops() {
        let vol = phantom();
        let rows = AtomicUsize::new(0);
        let count = |_: usize, _: usize| {
            rows.fetch_add(1, Ordering::Relaxed);
        };
        let cancel = || rows.load(Ordering::Relaxed) >= 2;
        let r = two_threads(|| {
            RunImage::build_cancellable(&vol, &cam(64), &BuildOptions::default(), &count, &cancel)
        });
        assert!(matches!(r, Err(Error::Cancelled)));
        assert!(rows.load(Ordering::Relaxed) < 64);
    }

    /// A cancel that says yes for a few asks and then no again: rows were skipped, so the
    /// build is cancelled, not a run image with rays missing.
    #[test]
    fn a_build_cancelled_for_a_moment_is_cancelled() {
        let vol = phantom();
        let asks = AtomicUsize::new(0);
        let cancel = || (3..6).contains(&asks.fetch_add(1, Ordering::Relaxed));
        let r = two_threads(|| {
            RunImage::build_cancellable(
                &vol,
                &cam(64),
                &BuildOptions::default(),
                &no_progress,
                &cancel,
            )
        });
        assert!(
            matches!(r, Err(Error::Cancelled)),
            "{:?}",
            r.map(|r| r.pixel_count())
        );
        assert!(asks.load(Ordering::Relaxed) > 6);
    }

    #[test]
    fn lazy_shade_slots_past_the_limit_are_refused_before_sampling() {
        let vol = phantom();
        let sampled = AtomicUsize::new(0);
        let count = |_: usize, _: usize| {
            sampled.fetch_add(1, Ordering::Relaxed);
        };
        let opts = BuildOptions {
            lazy_shading: true,
            settings: RenderSettings {
                shading: Some(crate::Lighting::default()),
                ..Default::default()
            },
            max_bytes: 64 * 64 * 40,
            ..Default::default()
        };
        let e = RunImage::build(&vol, &cam(64), &opts, &count)
            .unwrap_err()
            .to_string();
        assert!(e.contains("over the"), "{e}");
        assert_eq!(sampled.load(Ordering::Relaxed), 0);
    }
}
