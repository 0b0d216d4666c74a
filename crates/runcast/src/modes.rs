//! Compositing modes on the cached runs: MIP, MinIP, average and X-ray, two transfer
//! functions, two-level rendering.
//!
//! Every mode works from the [`RunImage`] of the current view; nothing is re-sampled. A view
//! without one (a one-off render, or a run image past its memory limit) samples the volume
//! instead ([`DirectModes`]): every mode but DVR is a function of each ray's samples in order,
//! so on a lossless run image the two give the same image.
//!
//! - **DVR**: the engine's exact strategy.
//! - **MIP / MinIP**: the largest / smallest value along the ray through the TF. The extrema do
//!   not depend on the TF, so they are found once per RunImage ([`RayStats`]) and a TF change
//!   costs one lookup per pixel. Plain: the TF colour at the extremum, opaque wherever the TF
//!   gives that value any opacity. Attenuated: that colour weighted by the TF's opacity (per
//!   reference step, i.e. the Lut's step correction undone), as in "attenuated MIP".
//! - **Average**: the mean value along the ray through a grey window (centre and width in data
//!   units); opaque grey on every ray that meets the volume. Also served from [`RayStats`].
//! - **X-ray**: `I = 1 − exp(−Σ τ(d)·step)`, with `τ = −ln(1 − α)` per reference step from the
//!   TF's opacity α. The Lut's opacity is already corrected for the step,
//!   `α_s = 1 − (1 − α)^step`, so `τ(d)·step = −ln(1 − α_s(d))` exactly. The pixel is white at
//!   opacity `I`, a radiograph over a black background. That is DVR of white samples at the
//!   Lut's opacity without early termination ([`xray_lut`]), so it is rendered with the exact
//!   strategy and its cache where the cache fits, and by walking the runs where not.
//! - **Merge**: two images (TF A, TF B) rendered with the exact strategy, then added with clamp
//!   or blended. The engine keeps each TF's composites apart over one set of cached pieces, so
//!   alternating frames recompute neither.
//! - **Intermix**: both TFs classify each sample, `α = 1 − (1 − α₁)(1 − α₂)` and
//!   `c = (α₁c₁ + α₂c₂)/(α₁ + α₂)`. That is a function of the value only, so it is a new Lut
//!   ([`intermix`]) rendered with the exact strategy and its cache. The α's are the Lut's
//!   step-corrected ones; `1 − (1 − α₁ₛ)(1 − α₂ₛ)` is then exactly the step correction of the
//!   combined opacity.
//! - **Two-level** (Hauser et al.): value ranges each with a local mode. A stretch is a maximal
//!   run of consecutive samples inside one range (the first listed range that contains the
//!   value); samples outside every range form DVR stretches. Each stretch is composited
//!   locally, and the stretches front to back with the over operator, stopping at the
//!   RunImage's early-termination opacity. Local DVR composites straight into the ray (over is
//!   associative), so a two-level image without ranges is the DVR image. The stretches do not
//!   depend on the TF: once two frames in a row have the same ranges (or, deferred, in idle
//!   time after one), every ray is cut into them once (the `stretches` module), and TF
//!   changes composite those.
//!
//! Shading, when the RunImage has it, is used by DVR, merge and intermix (through the engine)
//! and ignored by the other modes.

use crate::codec::{POLY, PolyIter, Run, Runs, Width, poly_value};
use crate::compositor::{Accum, per_pixel};
use crate::engine::{Coefficients, Engine, Strategy};
use crate::error::{Error, Result};
use crate::image::Image;
use crate::runimage::RunImage;
use crate::transfer::Lut;
use rayon::prelude::*;

mod direct;
mod stretches;
pub use direct::DirectModes;
use stretches::{Found, Stretches};

/// A grey window in data units: `center − width/2` is black, `center + width/2` white.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Window {
    pub center: f64,
    pub width: f64,
}

/// How a stretch of a two-level ray is composited.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LocalMode {
    /// Front to back with the TF.
    #[default]
    Dvr,
    /// The TF entry of the stretch's largest value.
    Mip,
    /// Opacity `1 − exp(−Σ τ)`, colour the τ-weighted mean of the TF colours (so a stretch
    /// of one colour gives the same as DVR).
    Xray,
    /// The TF entry of the stretch's mean value (rounded to the nearest domain value).
    Average,
}

/// One value range of a two-level rendering, inclusive, in data units.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Level {
    pub min: f64,
    pub max: f64,
    pub mode: LocalMode,
}

/// Most ranges a two-level rendering may have (ids are bytes).
pub const MAX_LEVELS: usize = 64;

/// A compositing mode and its parameters. JSON: `{"mode": "mip", "attenuated": true}`,
/// `{"mode": "two-level", "levels": [{"min": 0, "max": 80, "mode": "xray"}]}`.
#[derive(Clone, Debug, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(tag = "mode", rename_all = "lowercase", deny_unknown_fields)]
pub enum Mode {
    #[default]
    Dvr,
    Mip {
        #[serde(default)]
        attenuated: bool,
    },
    MinIp {
        #[serde(default)]
        attenuated: bool,
    },
    Average {
        /// `None`: the whole domain, black to white.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        window: Option<Window>,
    },
    Xray,
    /// Two rendered images: `None` adds them with clamp, `Some(w)` blends `(1 − w)·A + w·B`.
    Merge {
        #[serde(default, skip_serializing_if = "Option::is_none")]
        weight: Option<f32>,
    },
    Intermix,
    #[serde(rename = "two-level")]
    TwoLevel {
        #[serde(default)]
        levels: Vec<Level>,
    },
}

impl Mode {
    pub const NAMES: [&'static str; 8] = [
        "dvr",
        "mip",
        "minip",
        "average",
        "xray",
        "merge",
        "intermix",
        "two-level",
    ];

    /// Mode parameters from JSON, refusing fields the mode does not have (a misspelt
    /// parameter must not be ignored). Serde's own check does not cover the modes without
    /// parameters, which would take any field.
    pub fn from_json(s: &str) -> Result<Self> {
        let bad = Error::Invalid;
        let v: serde_json::Value = crate::io::json_object(s, "mode parameters").map_err(bad)?;
        let m = <Mode as serde::Deserialize>::deserialize(&v).map_err(|e| bad(e.to_string()))?;
        if matches!(m, Mode::Dvr | Mode::Xray | Mode::Intermix)
            && let Some(k) = v
                .as_object()
                .and_then(|o| o.keys().find(|k| k.as_str() != "mode"))
        {
            return Err(bad(format!(
                "unknown field `{k}`: this mode has no parameters"
            )));
        }
        Ok(m)
    }

    /// A mode by name with default parameters.
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "dvr" => Mode::Dvr,
            "mip" => Mode::Mip { attenuated: false },
            "minip" => Mode::MinIp { attenuated: false },
            "average" => Mode::Average { window: None },
            "xray" => Mode::Xray,
            "merge" => Mode::Merge { weight: None },
            "intermix" => Mode::Intermix,
            "two-level" => Mode::TwoLevel { levels: Vec::new() },
            _ => return None,
        })
    }

    pub fn name(&self) -> &'static str {
        match self {
            Mode::Dvr => "dvr",
            Mode::Mip { .. } => "mip",
            Mode::MinIp { .. } => "minip",
            Mode::Average { .. } => "average",
            Mode::Xray => "xray",
            Mode::Merge { .. } => "merge",
            Mode::Intermix => "intermix",
            Mode::TwoLevel { .. } => "two-level",
        }
    }

    /// Does the mode light samples when the run image is shaded? The others ignore shading.
    pub fn uses_shading(&self) -> bool {
        matches!(self, Mode::Dvr | Mode::Merge { .. } | Mode::Intermix)
    }

    /// Does the mode need a second transfer function?
    pub fn needs_two(&self) -> bool {
        matches!(self, Mode::Merge { .. } | Mode::Intermix)
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Invalid(m));
        match self {
            Mode::Average { window: Some(w) }
                if !(w.center.is_finite() && w.width.is_finite() && w.width > 0.0) =>
            {
                bad(format!(
                    "average window (centre {}, width {}) needs a finite centre and a positive \
                     width",
                    w.center, w.width
                ))
            }
            Mode::Merge { weight: Some(w) } if !(0.0..=1.0).contains(w) => {
                bad(format!("merge weight {w} must be within 0..1"))
            }
            Mode::TwoLevel { levels } => {
                if levels.len() > MAX_LEVELS {
                    return bad(format!("at most {MAX_LEVELS} two-level ranges"));
                }
                for l in levels {
                    if !(l.min.is_finite() && l.max.is_finite() && l.min <= l.max) {
                        return bad(format!(
                            "two-level range {}..{} needs finite ends, min <= max",
                            l.min, l.max
                        ));
                    }
                }
                Ok(())
            }
            _ => Ok(()),
        }
    }
}

/// Per-pixel extrema, sums and counts of the samples: everything MIP, MinIP and average need,
/// independent of the TF.
#[derive(Clone, Debug)]
pub struct RayStats {
    pub width: u32,
    pub height: u32,
    /// Domain units; 0 on rays without samples.
    pub min: Vec<i32>,
    pub max: Vec<i32>,
    pub sum: Vec<i64>,
    pub count: Vec<u32>,
}

impl RayStats {
    /// Walks every ray's runs once (validating them): a POLY contributes its end points to the
    /// extrema (it is monotone, and its start is the previous sample) and Σ poly_value to the sum.
    pub fn build(runs: &RunImage) -> Result<Self> {
        let per: Vec<(i32, i32, i64, u32)> = (0..runs.pixel_count())
            .into_par_iter()
            .map(|i| {
                let range = (runs.domain.min, runs.domain.max);
                let (first, mut it) = Runs::new(runs.density.get(i), runs.value_width, range)?;
                let Some(f) = first else {
                    return Ok((0, 0, 0, 0));
                };
                let (mut lo, mut hi, mut sum, mut n) = (f, f, f as i64, 1u64);
                while let Some(r) = it.next_run()? {
                    match r {
                        Run::Poly { start, end, len } => {
                            lo = lo.min(end);
                            hi = hi.max(end);
                            let l = len as i32;
                            sum += (1..=l)
                                .map(|k| poly_value(start, end, k, l) as i64)
                                .sum::<i64>();
                            n += len as u64;
                        }
                        Run::List { bytes, len } => {
                            for v in runs.value_width.values(bytes) {
                                lo = lo.min(v);
                                hi = hi.max(v);
                                sum += v as i64;
                            }
                            n += len as u64;
                        }
                    }
                }
                if n != runs.segments[i].count as u64 {
                    return Err(Error::Codec(format!(
                        "ray {i} has {n} samples, expected {}",
                        runs.segments[i].count
                    )));
                }
                Ok((lo, hi, sum, n as u32))
            })
            .collect::<Result<_>>()?;
        Ok(Self::gather(runs.width, runs.height, per))
    }

    /// Per-pixel (min, max, sum, count) as columns.
    fn gather(width: u32, height: u32, per: Vec<(i32, i32, i64, u32)>) -> Self {
        let mut s = RayStats {
            width,
            height,
            min: Vec::with_capacity(per.len()),
            max: Vec::with_capacity(per.len()),
            sum: Vec::with_capacity(per.len()),
            count: Vec::with_capacity(per.len()),
        };
        for (lo, hi, sum, n) in per {
            s.min.push(lo);
            s.max.push(hi);
            s.sum.push(sum);
            s.count.push(n);
        }
        s
    }

    /// The statistics of any rays, sample by sample.
    pub(crate) fn of(rays: &impl Rays) -> Self {
        let (width, height) = rays.size();
        let per: Vec<(i32, i32, i64, u32)> = (0..width as usize * height as usize)
            .into_par_iter()
            .map(|i| ray_stats(rays, i))
            .collect();
        Self::gather(width, height, per)
    }

    pub fn bytes(&self) -> usize {
        self.min.len() * Self::PER_PIXEL as usize
    }

    /// Bytes a pixel's statistics take.
    pub const PER_PIXEL: u64 = 4 + 4 + 8 + 4;
}

/// The TF entry of an extremum: opaque TF colour, or (attenuated) the colour at the TF's
/// per-reference-step opacity. `inv_ratio` undoes the Lut's opacity correction.
#[inline(always)]
fn extremum_colour(e: [f32; 4], attenuated: bool, inv_ratio: f32) -> [f32; 4] {
    let a = e[3];
    if a <= 0.0 {
        return [0.0; 4];
    }
    let a0 = if !attenuated {
        1.0
    } else if inv_ratio == 1.0 {
        a
    } else {
        1.0 - (1.0 - a).max(0.0).powf(inv_ratio)
    };
    let k = a0 / a;
    [
        (e[0] * k).min(a0),
        (e[1] * k).min(a0),
        (e[2] * k).min(a0),
        a0,
    ]
}

/// MIP, MinIP and average from precomputed [`RayStats`]: one lookup per pixel.
/// `step_ratio` is the RunImage's (the Lut's opacity correction).
pub fn render_stats(stats: &RayStats, lut: &Lut, mode: &Mode, step_ratio: f32) -> Result<Image> {
    let look = StatsLook::new(lut, mode, step_ratio)?;
    let n = stats.width as usize * stats.height as usize;
    if [
        stats.min.len(),
        stats.max.len(),
        stats.sum.len(),
        stats.count.len(),
    ]
    .iter()
    .any(|&l| l != n)
    {
        return Err(Error::Invalid(
            "ray statistics do not match their image size".into(),
        ));
    }
    Ok(per_pixel(stats.width, stats.height, |i| {
        look.colour(stats.min[i], stats.max[i], stats.sum[i], stats.count[i])
    }))
}

/// A ray's statistics found and looked up at once, pixel by pixel, keeping none: for views
/// whose statistics would not fit their memory limit.
pub(crate) fn stats_of_each(
    rays: &impl Rays,
    lut: &Lut,
    mode: &Mode,
    step_ratio: f32,
) -> Result<Image> {
    let look = StatsLook::new(lut, mode, step_ratio)?;
    let (w, h) = rays.size();
    Ok(per_pixel(w, h, |i| {
        let (lo, hi, sum, n) = ray_stats(rays, i);
        look.colour(lo, hi, sum, n)
    }))
}

/// Ray `i`'s (min, max, sum, count) of its samples; zeros on a ray without samples.
fn ray_stats(rays: &impl Rays, i: usize) -> (i32, i32, i64, u32) {
    let (mut lo, mut hi, mut sum, mut n) = (i32::MAX, i32::MIN, 0i64, 0u32);
    rays.each(i, |v| {
        lo = lo.min(v);
        hi = hi.max(v);
        sum += v as i64;
        n = n.saturating_add(1);
        true
    });
    if n == 0 {
        (0, 0, 0, 0)
    } else {
        (lo, hi, sum, n)
    }
}

/// How MIP, MinIP and average turn a ray's statistics into its pixel under one Lut.
struct StatsLook<'a> {
    lut: &'a Lut,
    mode: &'a Mode,
    /// Undoes the Lut's opacity correction (attenuated extrema).
    inv: f32,
    /// Average: the grey window in domain units, and one over its width.
    lo: f64,
    scale: f64,
}

impl<'a> StatsLook<'a> {
    fn new(lut: &'a Lut, mode: &'a Mode, step_ratio: f32) -> Result<Self> {
        mode.validate()?;
        if !matches!(
            mode,
            Mode::Mip { .. } | Mode::MinIp { .. } | Mode::Average { .. }
        ) {
            return Err(Error::Invalid(format!(
                "mode {} is not served from ray statistics",
                mode.name()
            )));
        }
        let d = lut.domain;
        let inv = if step_ratio > 0.0 && step_ratio.is_finite() {
            1.0 / step_ratio
        } else {
            1.0
        };
        let (lo, hi) = match mode {
            Mode::Average { window: Some(w) } => {
                let (a, b) = (
                    d.from_data(w.center - w.width / 2.0),
                    d.from_data(w.center + w.width / 2.0),
                );
                (a.min(b), a.max(b))
            }
            _ => (d.min as f64, d.max as f64),
        };
        Ok(StatsLook {
            lut,
            mode,
            inv,
            lo,
            scale: 1.0 / (hi - lo).max(1e-9),
        })
    }

    #[inline(always)]
    fn colour(&self, min: i32, max: i32, sum: i64, n: u32) -> [f32; 4] {
        if n == 0 {
            return [0.0; 4];
        }
        match self.mode {
            Mode::Mip { attenuated } => {
                extremum_colour(entry(self.lut, max), *attenuated, self.inv)
            }
            Mode::MinIp { attenuated } => {
                extremum_colour(entry(self.lut, min), *attenuated, self.inv)
            }
            _ => {
                let g = ((sum as f64 / n as f64 - self.lo) * self.scale).clamp(0.0, 1.0) as f32;
                [g, g, g, 1.0]
            }
        }
    }
}

/// `−ln(1 − α)` of a step-corrected opacity, finite for α = 1 (there `1 − exp(−τ)` is 1 in f32).
#[inline(always)]
fn tau(a: f32) -> f32 {
    -(1.0 - a).max(1e-7).ln()
}

/// Above this optical depth `1 − exp(−τ)` is 1 in f32, so a ray can stop.
const OPAQUE_DEPTH: f32 = 17.0;

/// Calls `f` for every sample of a ray's stream, front to back, until it returns false.
/// Streams are validated when built; a short stream just ends, and values are clamped into the
/// domain so table lookups stay in bounds.
#[inline(always)]
fn walk(b: &[u8], w: Width, lo: i32, hi: i32, mut f: impl FnMut(i32) -> bool) {
    let wb = w.bytes();
    if b.len() < wb {
        return;
    }
    let mut prev = w.get(b, 0).clamp(lo, hi);
    if !f(prev) {
        return;
    }
    let mut pos = wb;
    while pos < b.len() {
        let h = b[pos];
        pos += 1;
        let len = (h & 0x7f) as i32 + 1;
        if h & POLY != 0 {
            if pos + wb > b.len() {
                return;
            }
            let e = w.get(b, pos).clamp(lo, hi);
            pos += wb;
            // Stepped, not divided per sample: a 64-bit division per sample was most of an
            // X-ray or two-level frame.
            for v in PolyIter::new(prev, e, len) {
                if !f(v) {
                    return;
                }
            }
            prev = e;
        } else {
            for _ in 0..len {
                if pos + wb > b.len() {
                    return;
                }
                prev = w.get(b, pos).clamp(lo, hi);
                pos += wb;
                if !f(prev) {
                    return;
                }
            }
        }
    }
}

fn check_domain(runs: &RunImage, lut: &Lut) -> Result<()> {
    check_lut(runs.domain, lut)
}

/// `lut` was rasterised over `domain`.
fn check_lut(domain: crate::volume::Domain, lut: &Lut) -> Result<()> {
    if lut.domain != domain || lut.entries.len() != domain.len() {
        return Err(Error::Invalid(
            "transfer function was rasterised for another volume".into(),
        ));
    }
    Ok(())
}

/// `lut`'s entry for value `v`, clamped into its domain (transparent for an empty Lut).
#[inline(always)]
fn entry(lut: &Lut, v: i32) -> [f32; 4] {
    let d = lut.domain;
    lut.entries
        .get((v.clamp(d.min, d.max) - d.min) as usize)
        .copied()
        .unwrap_or([0.0; 4])
}

/// Where a mode's rays take their samples from: a run image's runs, or the volume itself
/// (the `direct` module). Every mode but DVR is a function of each ray's samples in order, so
/// the two give the same image wherever they hold the same samples (a lossless run image).
pub(crate) trait Rays: Sync {
    fn size(&self) -> (u32, u32);
    /// Early ray termination opacity.
    fn ert(&self) -> f32;
    /// Calls `f` for every sample of ray `i`, front to back, in domain units within the
    /// domain, until it returns false.
    fn each(&self, i: usize, f: impl FnMut(i32) -> bool);
}

/// A run image's rays, walked run by run.
struct RunRays<'a>(&'a RunImage);

impl Rays for RunRays<'_> {
    fn size(&self) -> (u32, u32) {
        (self.0.width, self.0.height)
    }
    fn ert(&self) -> f32 {
        self.0.options.settings.ert
    }
    #[inline(always)]
    fn each(&self, i: usize, f: impl FnMut(i32) -> bool) {
        let r = self.0;
        walk(
            r.density.get(i),
            r.value_width,
            r.domain.min,
            r.domain.max,
            f,
        );
    }
}

/// X-ray: white at opacity `1 − exp(−Σ τ)`, walking every sample.
pub fn render_xray(runs: &RunImage, lut: &Lut) -> Result<Image> {
    check_domain(runs, lut)?;
    Ok(xray_of(&RunRays(runs), lut))
}

/// [`render_xray`] of any rays whose values are in `lut`'s domain.
pub(crate) fn xray_of(rays: &impl Rays, lut: &Lut) -> Image {
    let d = lut.domain;
    let taus: Vec<f32> = lut.entries.iter().map(|e| tau(e[3])).collect();
    let (w, h) = rays.size();
    per_pixel(w, h, |i| {
        let mut t = 0.0f32;
        rays.each(i, |v| {
            t += taus[(v - d.min) as usize];
            t < OPAQUE_DEPTH
        });
        let a = 1.0 - (-t).exp();
        [a, a, a, a]
    })
}

/// X-ray as DVR: white samples at the Lut's opacity, composited front to back without early
/// termination. The transmittance left is `Π(1 − α_s) = exp(−Σ τ·step)`, so the composite
/// is white at opacity `1 − exp(−Σ τ·step)`, the X-ray image, and the exact cache's chunk
/// composites and partial updates serve it as they serve DVR.
pub fn xray_lut(lut: &Lut) -> Lut {
    Lut {
        domain: lut.domain,
        entries: lut
            .entries
            .iter()
            .map(|e| {
                let a = e[3].clamp(0.0, 1.0);
                [a, a, a, a]
            })
            .collect(),
    }
}

/// The per-sample intermixing of two TFs as one Lut (premultiplied, like its inputs).
pub fn intermix(a: &Lut, b: &Lut) -> Result<Lut> {
    if a.domain != b.domain || a.entries.len() != b.entries.len() {
        return Err(Error::Invalid(
            "the two transfer functions were rasterised for different volumes".into(),
        ));
    }
    let entries = a
        .entries
        .iter()
        .zip(&b.entries)
        .map(|(p, q)| {
            let s = p[3] + q[3];
            if s <= 0.0 {
                return [0.0; 4];
            }
            let al = 1.0 - (1.0 - p[3]) * (1.0 - q[3]);
            // Premultiplied inputs: α₁c₁ + α₂c₂ = p + q, so c·α = (p + q)·α / (α₁ + α₂).
            let k = al / s;
            [(p[0] + q[0]) * k, (p[1] + q[1]) * k, (p[2] + q[2]) * k, al]
        })
        .collect();
    Ok(Lut {
        domain: a.domain,
        entries,
    })
}

/// Merges two rendered images: add with clamp (`None`) or `(1 − w)·a + w·b`.
pub fn merge(a: &Image, b: &Image, weight: Option<f32>) -> Result<Image> {
    let mut out = a.clone();
    merge_into(&mut out, b, weight)?;
    Ok(out)
}

/// [`merge`] into `a`.
pub fn merge_into(a: &mut Image, b: &Image, weight: Option<f32>) -> Result<()> {
    if a.width != b.width || a.height != b.height || a.pixels.len() != b.pixels.len() {
        return Err(Error::Invalid("merged images differ in size".into()));
    }
    a.pixels
        .par_chunks_mut(4096)
        .zip(b.pixels.par_chunks(4096))
        .for_each(|(ps, qs)| {
            for (p, q) in ps.iter_mut().zip(qs) {
                *p = match weight {
                    None => std::array::from_fn(|c| (p[c] + q[c]).min(1.0)),
                    Some(w) => std::array::from_fn(|c| p[c] + w * (q[c] - p[c])),
                };
            }
        });
    Ok(())
}

/// Stretch id of samples outside every two-level range.
const OUTSIDE: u8 = u8::MAX;

/// Per domain value: the id of the first range containing it, or [`OUTSIDE`].
fn level_ids(d: crate::volume::Domain, levels: &[Level]) -> Vec<u8> {
    (d.min..=d.max)
        .map(|q| {
            let x = d.to_data(q as f64);
            levels
                .iter()
                .position(|l| l.min <= x && x <= l.max)
                .map_or(OUTSIDE, |p| p as u8)
        })
        .collect()
}

/// Two-level rendering (see the module docs), rows in parallel.
pub fn render_two_level(runs: &RunImage, lut: &Lut, levels: &[Level]) -> Result<Image> {
    check_domain(runs, lut)?;
    two_level_of(&RunRays(runs), lut, levels)
}

/// [`render_two_level`] of any rays whose values are in `lut`'s domain.
pub(crate) fn two_level_of(rays: &impl Rays, lut: &Lut, levels: &[Level]) -> Result<Image> {
    Mode::TwoLevel {
        levels: levels.to_vec(),
    }
    .validate()?;
    let d = lut.domain;
    let ids = level_ids(lut.domain, levels);
    let mode_of = |id: u8| levels.get(id as usize).map_or(LocalMode::Dvr, |l| l.mode);
    let xray = xray_terms(lut);
    let ert = rays.ert();
    let ids = &ids[..];
    let xray = &xray[..];
    let (w, h) = rays.size();
    Ok(per_pixel(w, h, |i| {
        let mut acc = Accum::default();
        let mut st = Stretch {
            id: OUTSIDE,
            mode: LocalMode::Dvr,
            max: i32::MIN,
            sum: 0,
            n: 0,
            x: [0.0; 4],
        };
        rays.each(i, |v| {
            let k = (v - d.min) as usize;
            let id = ids[k];
            if id != st.id {
                st.flush(&mut acc, lut);
                if acc.alpha() >= ert {
                    return false;
                }
                st.id = id;
                st.mode = mode_of(id);
            }
            match st.mode {
                LocalMode::Dvr => {
                    let e = lut.entries[k];
                    if e[3] > 0.0 {
                        acc.add(e);
                        return acc.alpha() < ert;
                    }
                }
                LocalMode::Mip => st.max = st.max.max(v),
                LocalMode::Average => {
                    st.sum += v as i64;
                    st.n += 1;
                }
                LocalMode::Xray => {
                    for (s, x) in st.x.iter_mut().zip(xray[k]) {
                        *s += x;
                    }
                }
            }
            true
        });
        if acc.alpha() < ert {
            st.flush(&mut acc, lut);
        }
        acc.rgba()
    }))
}

/// What an X-ray stretch sums per sample: `[τ·r, τ·g, τ·b, τ]` of each value (colour =
/// premultiplied / α).
fn xray_terms(lut: &Lut) -> Vec<[f32; 4]> {
    lut.entries
        .iter()
        .map(|e| {
            if e[3] <= 0.0 {
                return [0.0; 4];
            }
            let t = tau(e[3]);
            let k = t / e[3];
            [e[0] * k, e[1] * k, e[2] * k, t]
        })
        .collect()
}

/// An X-ray stretch's composite from its sums (see [`xray_terms`]): opacity `1 − exp(−Σ τ)`,
/// colour the τ-weighted mean; `None` for a stretch with nothing to show.
#[inline(always)]
fn xray_stretch(x: [f32; 4]) -> Option<[f32; 4]> {
    let t = x[3];
    (t > 0.0).then(|| {
        let a = 1.0 - (-t).exp();
        let k = a / t;
        [x[0] * k, x[1] * k, x[2] * k, a]
    })
}

/// The open stretch of a two-level ray.
struct Stretch {
    id: u8,
    mode: LocalMode,
    max: i32,
    sum: i64,
    n: u32,
    /// X-ray: Σ τ·colour and Σ τ.
    x: [f32; 4],
}

impl Stretch {
    /// Composites the stretch behind `acc` and empties it (DVR stretches are already in).
    #[inline(always)]
    fn flush(&mut self, acc: &mut Accum, lut: &Lut) {
        match self.mode {
            LocalMode::Dvr => {}
            LocalMode::Mip => {
                if self.max != i32::MIN {
                    acc.add(entry(lut, self.max));
                }
            }
            LocalMode::Average => {
                if self.n > 0 {
                    acc.add(entry(lut, (self.sum as f64 / self.n as f64).round() as i32));
                }
            }
            LocalMode::Xray => {
                if let Some(e) = xray_stretch(self.x) {
                    acc.add(e);
                }
            }
        }
        self.max = i32::MIN;
        self.sum = 0;
        self.n = 0;
        self.x = [0.0; 4];
    }
}

/// A view's engine plus what the modes keep between TF changes: the ray statistics (MIP,
/// MinIP, average) and two-level stretches, each let go when a mode that does not use it is
/// rendered, as the engine's caches are sized without them. (The engine keeps the
/// composites of a merge's two TFs apart itself, and X-ray's beside DVR's pieces.)
pub struct ModeRenderer {
    engine: Engine,
    stats: Option<RayStats>,
    /// Two-level stretches for the ranges of the frames before.
    stretches: Option<Stretches>,
    /// The ranges of the last frame, if it was a two-level one.
    last_levels: Option<Vec<Level>>,
    /// Whether the last frame was an X-ray one.
    last_xray: bool,
    /// See [`ModeRenderer::over_limit`].
    over_limit: bool,
    /// Ranges whose stretches did not fit the memory limit.
    no_room: Option<Vec<Level>>,
    /// See [`ModeRenderer::set_deferred`].
    deferred: bool,
    /// Frames in a row that walked, deferred, where stretches or the exact cache would have
    /// served them (see [`EAGER_AFTER`]).
    walks: u32,
}

/// Deferred frames that walk in a row before one builds what idle time has not: edits that
/// keep coming interrupt every idle build (each starts afresh), and a drag would walk to its
/// end. On the CT head at 512² a walk takes about 100 ms, the build a few hundred once.
const EAGER_AFTER: u32 = 4;

impl ModeRenderer {
    pub fn new(runs: RunImage) -> Self {
        Self::from_engine(Engine::new(runs))
    }
    pub fn from_engine(engine: Engine) -> Self {
        ModeRenderer {
            engine,
            stats: None,
            stretches: None,
            last_levels: None,
            last_xray: false,
            over_limit: false,
            no_room: None,
            deferred: false,
            walks: 0,
        }
    }
    pub fn engine(&self) -> &Engine {
        &self.engine
    }
    pub fn engine_mut(&mut self) -> &mut Engine {
        &mut self.engine
    }
    pub fn runs(&self) -> &RunImage {
        self.engine.runs()
    }
    /// The ray statistics, built on first use, within what the run image's memory limit
    /// leaves beside the engine's caches, and the room the memory shared with other caches
    /// leaves ([`Engine::share_memory`]).
    pub fn stats(&mut self) -> Result<&RayStats> {
        if self.stats.is_none() {
            let need = self.engine.runs().pixel_count() as u64 * RayStats::PER_PIXEL;
            let room = self.room();
            if need > room {
                return Err(Error::MemoryLimit(format!(
                    "the ray statistics of MIP, MinIP and average need {} MiB, over the {} MiB \
                     the memory limit leaves",
                    need >> 20,
                    room >> 20
                )));
            }
            if let Some(shared) = self.engine.shared_room()
                && !shared(self.held().saturating_add(need))
            {
                shared(self.held());
                return Err(Error::MemoryLimit(format!(
                    "the ray statistics of MIP, MinIP and average need {} MiB, more than the \
                     other caches sharing the memory leave",
                    need >> 20
                )));
            }
            self.stats = Some(RayStats::build(self.engine.runs())?);
            self.sync_beside();
        }
        self.stats
            .as_ref()
            .ok_or_else(|| Error::Invalid("no ray statistics".into()))
    }
    /// What the run image's memory limit leaves beside the run image and every cache.
    fn room(&self) -> u64 {
        self.engine
            .runs()
            .options
            .max_bytes
            .saturating_sub(self.held())
    }

    /// Bytes of the run image and every cache built over it.
    pub fn held(&self) -> u64 {
        self.engine.runs().stats.total_bytes()
            + (self.engine.cache_bytes() + self.cache_bytes()) as u64
    }

    /// Frames that would find two-level stretches or an X-ray page's exact cache leave them
    /// to [`ModeRenderer::idle`] instead (as `runcast view` does: finding them takes about as
    /// long as two frames walking the runs), unless [`EAGER_AFTER`] frames in a row have
    /// walked.
    pub fn set_deferred(&mut self, on: bool) {
        self.deferred = on;
    }

    /// The engine, for DVR frames drawn with it directly: the modes' own caches go first, as
    /// the engine's are sized without them.
    pub fn engine_for_dvr(&mut self) -> &mut Engine {
        self.leave(&Mode::Dvr);
        self.sync_beside();
        &mut self.engine
    }

    /// Lets go of what the modes before `mode` kept and `mode` does not use.
    fn leave(&mut self, mode: &Mode) {
        let stats = matches!(
            mode,
            Mode::Mip { .. } | Mode::MinIp { .. } | Mode::Average { .. }
        );
        if !stats {
            self.stats = None;
        }
        if !matches!(mode, Mode::TwoLevel { .. }) {
            self.stretches = None;
            self.last_levels = None;
            self.no_room = None;
        }
        if *mode != Mode::Xray {
            self.last_xray = false;
        }
    }

    /// Bytes kept on top of the engine's own caches.
    pub fn cache_bytes(&self) -> usize {
        self.stats.as_ref().map_or(0, |s| s.bytes())
            + self.stretches.as_ref().map_or(0, |s| s.bytes())
    }

    /// Tells the engine what the modes' caches hold, for its asks of the shared memory.
    fn sync_beside(&mut self) {
        let b = self.cache_bytes() as u64;
        self.engine.hold_beside(b);
    }

    /// Two-level from the rays' stretches where they are found and fit, else walking the runs.
    /// The stretches are found when a frame has the same ranges as the frame before, so that
    /// dragging a range's end (new ranges every frame) walks, as a single frame would, instead
    /// of finding them for every frame.
    fn two_level(&mut self, lut: &Lut, levels: &[Level]) -> Result<Image> {
        if let Some(s) = self.stretches.as_ref().filter(|s| s.levels == levels) {
            return s.render(self.engine.runs(), lut);
        }
        let settled = self.last_levels.as_deref() == Some(levels);
        self.last_levels = Some(levels.to_vec());
        if !settled {
            self.walks = 0;
        }
        if settled
            && (!self.deferred || self.walks >= EAGER_AFTER)
            && self.find_stretches(&|| false)?
            && let Some(s) = &self.stretches
        {
            self.walks = 0;
            return s.render(self.engine.runs(), lut);
        }
        self.over_limit = self.no_room.as_deref() == Some(levels);
        if settled && !self.over_limit {
            self.walks += 1;
        }
        render_two_level(self.engine.runs(), lut, levels)
    }

    /// Finds the stretches of the last frame's ranges, unless they did not fit before;
    /// returns whether they are there. The old ones go first: both at once could exceed the
    /// memory limit.
    fn find_stretches(&mut self, stop: &dyn Fn() -> bool) -> Result<bool> {
        let Some(levels) = self.last_levels.as_deref() else {
            return Ok(false);
        };
        if self.stretches.as_ref().is_some_and(|s| s.levels == levels) {
            return Ok(true);
        }
        if self.no_room.as_deref() == Some(levels) {
            return Ok(false);
        }
        self.stretches = None;
        let room = self.room();
        let levels = levels.to_vec();
        let held = self.held();
        let shared = |more: u64| {
            self.engine
                .shared_room()
                .is_none_or(|r| r(held.saturating_add(more)))
        };
        let found = Stretches::build(self.engine.runs(), &levels, room, &shared, stop)?;
        if !matches!(found, Found::Built(_)) {
            // What the shared memory was told the stretches held is given back.
            shared(0);
        }
        match found {
            Found::Built(s) => {
                self.stretches = Some(s);
                self.sync_beside();
            }
            Found::NoRoom => self.no_room = Some(levels),
            // Other pages may free memory: idle time tries again, frames after another
            // EAGER_AFTER walks.
            Found::NoSharedRoom => self.walks = 0,
            Found::Stopped => {}
        }
        Ok(self.stretches.is_some())
    }

    /// Work for while the page is quiet, giving up when `stop` says an edit came: the
    /// engine's (see [`Engine::idle`]), the exact cache of an X-ray page, then the stretches
    /// of the ranges of the last frame, if it was a two-level one. Returns whether work is
    /// left.
    pub fn idle(&mut self, stop: &(dyn Fn() -> bool + Sync)) -> Result<bool> {
        self.sync_beside();
        if self.engine.idle(stop)? {
            return Ok(true);
        }
        // An X-ray page's exact cache (see `xray`), given up row by row for an edit.
        if self.last_xray
            && !self.engine.has_exact_cache()
            && self.engine.runs().lazy.is_none()
            && self.dvr_strategy() == Strategy::Exact
            && !self.engine.prepare_exact_until(stop)?
        {
            return Ok(true);
        }
        Ok(!self.find_stretches(stop)? && stop())
    }

    /// X-ray from the exact cache where it fits (see [`xray_lut`]), else walking the runs.
    ///
    /// The exact cache takes longer to build than a walk takes: a first X-ray frame without
    /// one walks (a one-off render needs no more), and the cache is built by idle time or by
    /// the next X-ray frame. Lazily shaded run images walk: their exact cache would shade
    /// every piece it reaches for nothing.
    fn xray(&mut self, lut: &Lut, again: bool) -> Result<Image> {
        let fits = self.dvr_strategy() == Strategy::Exact;
        self.over_limit = !fits;
        let eager = !self.deferred || self.walks >= EAGER_AFTER;
        if !fits
            || self.engine.runs().lazy.is_some()
            || !((again && eager) || self.engine.has_exact_cache())
        {
            if fits && self.engine.runs().lazy.is_none() {
                self.walks = if again { self.walks + 1 } else { 0 };
            }
            return render_xray(self.engine.runs(), lut);
        }
        self.walks = 0;
        // A shaded run image's exact cache lights its pieces: these coefficients leave the
        // colour as it is, to the bit (X-ray ignores shading).
        let unlit = Coefficients {
            ambient: 1.0,
            diffuse: 0.0,
            specular: 0.0,
        };
        let white = xray_lut(lut);
        // In the second TF state, so that DVR's survives a look at the X-ray and back (or
        // the composites made afresh on each switch cost a frame of every ray). Where a second
        // state does not fit, X-ray takes DVR's.
        let clone = |img: &Image| img.clone();
        match self
            .engine
            .render_second_ert_with(&white, Strategy::Exact, Some(unlit), 1.0, clone)
        {
            Err(Error::MemoryLimit(_)) => Ok(self
                .engine
                .render_frame_ert(&white, Strategy::Exact, Some(unlit), 1.0)?
                .0
                .clone()),
            r => r,
        }
    }

    /// Whether the last frame was drawn without the exact cache because the cache would pass
    /// the run image's memory limit (DVR, X-ray, merge and intermix walk the runs instead).
    pub fn over_limit(&self) -> bool {
        self.over_limit
    }

    /// How DVR images (of DVR, X-ray, merge and intermix) are made: exact where its cache
    /// fits.
    pub fn dvr_strategy(&self) -> Strategy {
        self.engine.fitting(Strategy::Exact)
    }

    /// Renders the view in `mode`. `second` is the second TF of merge and intermix.
    pub fn render(&mut self, mode: &Mode, lut: &Lut, second: Option<&Lut>) -> Result<Image> {
        mode.validate()?;
        let again = self.last_xray && *mode == Mode::Xray;
        // The engine's caches are sized without the modes' own: those go with their modes.
        self.leave(mode);
        self.sync_beside();
        self.last_xray = *mode == Mode::Xray;
        self.over_limit = false;
        check_domain(self.engine.runs(), lut)?;
        if let Some(b) = second {
            check_domain(self.engine.runs(), b)?;
        }
        let need_second = || {
            second.ok_or_else(|| {
                Error::Invalid(format!(
                    "mode {} needs a second transfer function",
                    mode.name()
                ))
            })
        };
        let dvr = self.dvr_strategy();
        if matches!(mode, Mode::Dvr | Mode::Merge { .. } | Mode::Intermix) {
            self.over_limit = dvr != Strategy::Exact;
        }
        match mode {
            Mode::Dvr => Ok(self.engine.render(lut, dvr, None)?.0),
            Mode::Mip { .. } | Mode::MinIp { .. } | Mode::Average { .. } => {
                let ratio = self.engine.runs().step_ratio;
                render_stats(self.stats()?, lut, mode, ratio)
            }
            Mode::Xray => self.xray(lut, again),
            Mode::Merge { weight } => {
                let b = need_second()?;
                // Merged into A's copy: images allocated afresh every frame cost more in page
                // faults than their compositing (three per frame took 10 ms of neghip's 13).
                let mut out = self.engine.render_frame(lut, dvr, None)?.0.clone();
                let into = |img: &Image| merge_into(&mut out, img, *weight);
                // The second TF's composites may not fit beside the first's: then B decodes.
                match self.engine.render_second_with(b, dvr, None, into) {
                    Err(Error::MemoryLimit(_)) if dvr == Strategy::Exact => {
                        self.over_limit = true;
                        let into = |img: &Image| merge_into(&mut out, img, *weight);
                        self.engine
                            .render_second_with(b, Strategy::Decode, None, into)??;
                    }
                    r => r??,
                }
                Ok(out)
            }
            Mode::Intermix => {
                let combined = intermix(lut, need_second()?)?;
                Ok(self.engine.render(&combined, dvr, None)?.0)
            }
            Mode::TwoLevel { levels } => self.two_level(lut, levels),
        }
    }
}

/// Renders `mode` from the renderer's RunImage; `second` is the second TF of merge/intermix.
pub fn render_mode(
    r: &mut ModeRenderer,
    lut: &Lut,
    second: Option<&Lut>,
    params: &Mode,
) -> Result<Image> {
    r.render(params, lut, second)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Camera;
    use crate::runimage::{BuildOptions, no_progress};
    use crate::transfer::{LutContext, TransferFunction, Units};
    use crate::volume::Volume;

    #[test]
    fn mode_parameters_with_unknown_fields_are_refused() {
        for bad in [
            r#"{"mode":"mip","attenuatd":true}"#,
            r#"{"mode":"xray","extra":1}"#,
            r#"{"mode":"dvr","x":0}"#,
        ] {
            assert!(Mode::from_json(bad).is_err(), "{bad}");
        }
        let ok = Mode::from_json(r#"{"mode":"mip","attenuated":true}"#).unwrap();
        assert_eq!(ok, Mode::Mip { attenuated: true });
        assert_eq!(Mode::from_json(r#"{"mode":"xray"}"#).unwrap(), Mode::Xray);
    }

    const TOL: f32 = 1.0 / 255.0;

    fn vol() -> Volume {
        crate::phantom::from_spec("shepp-logan:32", 1 << 24).unwrap()
    }
    fn runs(v: &Volume, threshold: u32, step: Option<f32>) -> RunImage {
        let cam = Camera {
            width: 24,
            height: 24,
            azimuth: 30.0,
            elevation: 20.0,
            ..Default::default()
        };
        let mut opts = BuildOptions {
            threshold,
            ..Default::default()
        };
        opts.settings.step = step;
        RunImage::build(v, &cam, &opts, &no_progress).unwrap()
    }
    fn tf(points: &[(f64, f64)], hue: f64) -> TransferFunction {
        TransferFunction {
            name: String::new(),
            units: Units::Data,
            opacity: points.iter().map(|&(x, a)| [x, a]).collect(),
            color: vec![
                [0.0, 1.0, 0.2, hue],
                [100.0, 0.2, 1.0, 0.3],
                [255.0, hue, 0.4, 1.0],
            ],
            shading: None,
        }
    }
    fn runs_with(v: &Volume, cam: &Camera) -> RunImage {
        RunImage::build(v, cam, &BuildOptions::default(), &no_progress).unwrap()
    }
    fn luts(v: &Volume, r: &RunImage) -> (Lut, Lut) {
        let ctx = LutContext::new(v, r.step_ratio);
        (
            Lut::new(
                &tf(&[(0.0, 0.0), (20.0, 0.0), (60.0, 0.15), (255.0, 0.9)], 0.1),
                &ctx,
            ),
            Lut::new(
                &tf(&[(0.0, 0.0), (80.0, 0.0), (120.0, 0.5), (200.0, 0.0)], 0.8),
                &ctx,
            ),
        )
    }
    fn rays(r: &RunImage) -> Vec<Vec<i32>> {
        (0..r.pixel_count())
            .map(|i| r.decode_ray(i).unwrap())
            .collect()
    }
    fn reference(r: &RunImage, f: impl Fn(&[i32]) -> [f32; 4]) -> Image {
        Image {
            width: r.width,
            height: r.height,
            pixels: rays(r).iter().map(|s| f(s)).collect(),
        }
    }
    /// Two images combined channel by channel.
    fn zip_images(a: &Image, b: &Image, f: impl Fn(f32, f32) -> f32) -> Image {
        Image {
            width: a.width,
            height: a.height,
            pixels: a
                .pixels
                .iter()
                .zip(&b.pixels)
                .map(|(p, q)| std::array::from_fn(|c| f(p[c], q[c])))
                .collect(),
        }
    }
    fn close(a: &Image, b: &Image, what: &str) {
        assert!(
            b.pixels.iter().any(|p| p[3] > 0.05),
            "{what}: the reference is empty"
        );
        let d = a.max_diff(b);
        assert!(d <= TOL, "{what}: max diff {d}");
    }
    /// Plain front-to-back over a list of entries, with early termination.
    fn dvr(entries: impl Iterator<Item = [f32; 4]>, ert: f32) -> [f32; 4] {
        let mut acc = Accum::default();
        for e in entries {
            acc.add(e);
            if acc.alpha() >= ert {
                break;
            }
        }
        acc.rgba()
    }

    #[test]
    fn stats_modes_match_brute_force() {
        let v = vol();
        // A step of half a voxel: the attenuated variant must undo the Lut's correction.
        for (t, step) in [(0, None), (3, Some(0.5))] {
            let r = runs(&v, t, step);
            let (a, b) = luts(&v, &r);
            let ratio = r.step_ratio;
            let mut mr = ModeRenderer::new(r.clone());
            // MinIP mostly finds the air around the head: this TF makes it visible.
            let c = Lut::new(
                &tf(&[(0.0, 0.3), (255.0, 0.8)], 0.5),
                &LutContext::new(&v, ratio),
            );
            for lut in [&a, &b, &c] {
                for att in [false, true] {
                    let colour = |q: i32| {
                        // Straight from the definition: unit-step opacity, colour = premult / α.
                        let e = lut.get(q);
                        if e[3] <= 0.0 {
                            return [0.0; 4];
                        }
                        let a0 = if att {
                            1.0 - (1.0 - e[3] as f64).powf(1.0 / ratio as f64)
                        } else {
                            1.0
                        } as f32;
                        [e[0] / e[3] * a0, e[1] / e[3] * a0, e[2] / e[3] * a0, a0]
                    };
                    let mip = mr
                        .render(&Mode::Mip { attenuated: att }, lut, None)
                        .unwrap();
                    let want = reference(&r, |s| s.iter().max().map_or([0.0; 4], |&m| colour(m)));
                    close(&mip, &want, "mip");
                    let min = mr
                        .render(&Mode::MinIp { attenuated: att }, lut, None)
                        .unwrap();
                    let want = reference(&r, |s| s.iter().min().map_or([0.0; 4], |&m| colour(m)));
                    if std::ptr::eq(lut, &c) {
                        close(&min, &want, "minip");
                    } else {
                        assert!(min.max_diff(&want) <= TOL, "minip: {}", min.max_diff(&want));
                    }
                }
            }
            for window in [
                None,
                Some(Window {
                    center: 40.0,
                    width: 60.0,
                }),
            ] {
                let img = mr.render(&Mode::Average { window }, &a, None).unwrap();
                let d = a.domain;
                let (lo, w) = window.map_or((d.min as f64, (d.max - d.min) as f64), |w| {
                    (w.center - w.width / 2.0, w.width)
                });
                let want = reference(&r, |s| {
                    if s.is_empty() {
                        return [0.0; 4];
                    }
                    let m = s.iter().map(|&x| x as f64).sum::<f64>() / s.len() as f64;
                    let g = ((m - lo) / w).clamp(0.0, 1.0) as f32;
                    [g, g, g, 1.0]
                });
                close(&img, &want, "average");
            }
            let st = mr.stats().unwrap();
            assert!(st.count.contains(&0) && st.count.iter().any(|&n| n > 10));
        }
    }

    #[test]
    fn xray_matches_brute_force() {
        let v = vol();
        for (t, step) in [(0, None), (4, Some(0.7))] {
            let r = runs(&v, t, step);
            let (a, b) = luts(&v, &r);
            let mut mr = ModeRenderer::new(r.clone());
            // DVR frames in between: X-ray shares the exact cache and its own ert.
            for lut in [&a, &b, &a, &b] {
                let img = mr.render(&Mode::Xray, lut, None).unwrap();
                mr.render(&Mode::Dvr, lut, None).unwrap();
                let walked = render_xray(&r, lut).unwrap();
                // Unit-step τ from the unit-step opacity, times the step: same as −ln(1 − α_s).
                let ratio = r.step_ratio as f64;
                let want = reference(&r, |s| {
                    let depth: f64 = s
                        .iter()
                        .map(|&q| {
                            let a_s = lut.get(q)[3] as f64;
                            let a_unit = 1.0 - (1.0 - a_s).powf(1.0 / ratio);
                            -(1.0 - a_unit).max(1e-12).ln() * ratio
                        })
                        .sum();
                    let i = (1.0 - (-depth).exp()) as f32;
                    [i, i, i, i]
                });
                close(&img, &want, "xray");
                close(&walked, &want, "xray walked");
            }
            assert!(
                mr.engine().exact_stream().is_some(),
                "X-ray used the exact cache"
            );
        }
    }

    #[test]
    fn xray_after_dvr_under_a_white_tf_goes_past_the_dvr_stops() {
        // White samples: the X-ray Lut is the DVR Lut, so only the early-termination opacity
        // tells the two frames apart.
        let v = vol();
        let r = runs(&v, 0, None);
        let ctx = LutContext::new(&v, r.step_ratio);
        let mut white = tf(&[(0.0, 0.0), (20.0, 0.0), (60.0, 0.6), (255.0, 0.9)], 0.0);
        white.color = vec![[0.0, 1.0, 1.0, 1.0], [255.0, 1.0, 1.0, 1.0]];
        let lut = Lut::new(&white, &ctx);
        // With room for X-ray's own composites, and with room for one TF's only, where X-ray
        // takes DVR's.
        let (need, _) =
            crate::exact::ExactCache::need_and_free(&r, crate::exact::DICTIONARY_BUDGET);
        let mut tight = r.clone();
        tight.options.max_bytes = r.stats.total_bytes() + need + 16;
        for (runs, room) in [(&r, true), (&tight, false)] {
            let mut mr = ModeRenderer::new(runs.clone());
            let dvr = mr.render(&Mode::Dvr, &lut, None).unwrap();
            let want = render_xray(&r, &lut).unwrap();
            assert!(
                dvr.max_diff(&want) > 2.0 / 255.0,
                "the rays stop early in DVR"
            );
            close(&mr.render(&Mode::Xray, &lut, None).unwrap(), &want, "xray");
            let [_, second] = mr.engine().exact_states_bytes();
            assert_eq!(second > 0, room, "room {room}: second state {second}");
            // DVR's composites outlive the X-ray frame where there is room for both.
            let (again, st) = mr
                .engine_for_dvr()
                .render_frame(&lut, Strategy::Exact, None)
                .unwrap();
            close(again, &dvr, "dvr again");
            assert_eq!(st.pixels_recomposited == 0, room, "room {room}");
        }
    }

    #[test]
    fn a_first_xray_frame_walks_and_the_cache_comes_after() {
        let v = vol();
        let r = runs(&v, 0, None);
        let (a, b) = luts(&v, &r);
        let want = |l: &Lut| render_xray(&r, l).unwrap();
        // A one-off frame builds no cache; the next X-ray frame does.
        let mut mr = ModeRenderer::new(r.clone());
        close(
            &mr.render(&Mode::Xray, &a, None).unwrap(),
            &want(&a),
            "first",
        );
        assert!(!mr.engine().has_exact_cache());
        close(
            &mr.render(&Mode::Xray, &b, None).unwrap(),
            &want(&b),
            "second",
        );
        assert!(mr.engine().has_exact_cache());
        // Or idle time does, giving up row by row when an edit comes.
        let mut mi = ModeRenderer::new(r.clone());
        mi.render(&Mode::Xray, &a, None).unwrap();
        let asked = std::sync::atomic::AtomicUsize::new(0);
        let edit_after_rows = || asked.fetch_add(1, std::sync::atomic::Ordering::Relaxed) >= 3;
        assert!(mi.idle(&edit_after_rows).unwrap(), "stopped: work is left");
        assert!(!mi.engine().has_exact_cache());
        assert!(!mi.idle(&|| false).unwrap());
        assert!(mi.engine().has_exact_cache());
        close(
            &mi.render(&Mode::Xray, &b, None).unwrap(),
            &want(&b),
            "after idle",
        );
        assert!(!mi.over_limit());
        // Deferred to idle time, X-ray frames walk until EAGER_AFTER of them have.
        let mut md = ModeRenderer::new(r.clone());
        md.set_deferred(true);
        for k in 0..EAGER_AFTER + 2 {
            let l = if k % 2 == 0 { &a } else { &b };
            close(&md.render(&Mode::Xray, l, None).unwrap(), &want(l), "eager");
            assert_eq!(
                md.engine().has_exact_cache(),
                k == EAGER_AFTER + 1,
                "frame {k}"
            );
        }
        // Past the memory limit, X-ray walks and says so.
        let mut tight = r.clone();
        tight.options.max_bytes = tight.stats.total_bytes() + 1024;
        let mut mt = ModeRenderer::new(tight);
        for l in [&a, &b] {
            close(&mt.render(&Mode::Xray, l, None).unwrap(), &want(l), "tight");
            assert!(mt.over_limit());
        }
        assert!(!mt.idle(&|| false).unwrap());
        assert!(!mt.engine().has_exact_cache());
    }

    #[test]
    fn merge_decodes_the_second_tf_where_its_composites_do_not_fit() {
        let v = vol();
        let mut r = runs(&v, 0, None);
        let ert = r.options.settings.ert;
        // Room for the exact cache and one TF's composites, not a second's.
        let (need, _) =
            crate::exact::ExactCache::need_and_free(&r, crate::exact::DICTIONARY_BUDGET);
        r.options.max_bytes = r.stats.total_bytes() + need + 16;
        let (a, b) = luts(&v, &r);
        let mut mr = ModeRenderer::new(r.clone());
        let img = mr
            .render(&Mode::Merge { weight: None }, &a, Some(&b))
            .unwrap();
        assert!(mr.engine().has_exact_cache() && mr.over_limit());
        let one = |l: &Lut| reference(&r, |s| dvr(s.iter().map(|&q| l.get(q)), ert));
        close(&img, &merge(&one(&a), &one(&b), None).unwrap(), "merge");
    }

    #[test]
    fn xray_of_shaded_run_images_ignores_the_shading() {
        let v = vol();
        let cam = Camera {
            width: 24,
            height: 24,
            azimuth: 30.0,
            ..Default::default()
        };
        for lazy in [false, true] {
            let mut opts = BuildOptions {
                shade_threshold: 0.1,
                lazy_shading: lazy,
                ..Default::default()
            };
            opts.settings.shading = Some(crate::Lighting::default());
            let r = RunImage::build(&v, &cam, &opts, &no_progress).unwrap();
            let plain = runs_with(&v, &cam);
            let (a, b) = luts(&v, &r);
            let mut mr = ModeRenderer::new(r.clone());
            mr.engine_mut()
                .attach_volume(std::sync::Arc::new(v.clone()));
            for lut in [&a, &b, &a] {
                let img = mr.render(&Mode::Xray, lut, None).unwrap();
                close(&img, &render_xray(&plain, lut).unwrap(), "shaded xray");
                mr.render(&Mode::Dvr, lut, None).unwrap();
            }
        }
    }

    #[test]
    fn dvr_merge_and_intermix_match_brute_force() {
        let v = vol();
        let r = runs(&v, 0, None);
        let ert = r.options.settings.ert;
        let (a, b) = luts(&v, &r);
        let mut mr = ModeRenderer::new(r.clone());
        let img_a = mr.render(&Mode::Dvr, &a, None).unwrap();
        close(
            &img_a,
            &reference(&r, |s| dvr(s.iter().map(|&q| a.get(q)), ert)),
            "dvr",
        );
        let img_b = reference(&r, |s| dvr(s.iter().map(|&q| b.get(q)), ert));
        // Alternate frames: each TF keeps its own composites.
        for _ in 0..2 {
            let add = mr
                .render(&Mode::Merge { weight: None }, &a, Some(&b))
                .unwrap();
            let want = zip_images(&img_a, &img_b, |p, q| (p + q).min(1.0));
            close(&add, &want, "merge add");
            let bl = mr
                .render(&Mode::Merge { weight: Some(0.25) }, &a, Some(&b))
                .unwrap();
            let want = zip_images(&img_a, &img_b, |p, q| 0.75 * p + 0.25 * q);
            close(&bl, &want, "merge blend");
        }
        let mixed = mr.render(&Mode::Intermix, &a, Some(&b)).unwrap();
        let want = reference(&r, |s| {
            dvr(
                s.iter().map(|&q| {
                    // Classify with both TFs, then combine un-premultiplied colours.
                    let (p, o) = (a.get(q), b.get(q));
                    let (a1, a2) = (p[3], o[3]);
                    if a1 + a2 <= 0.0 {
                        return [0.0; 4];
                    }
                    let c = |k: usize| {
                        let c1 = if a1 > 0.0 { p[k] / a1 } else { 0.0 };
                        let c2 = if a2 > 0.0 { o[k] / a2 } else { 0.0 };
                        (a1 * c1 + a2 * c2) / (a1 + a2)
                    };
                    let al = 1.0 - (1.0 - a1) * (1.0 - a2);
                    [c(0) * al, c(1) * al, c(2) * al, al]
                }),
                ert,
            )
        });
        close(&mixed, &want, "intermix");
        assert!(mr.render(&Mode::Intermix, &a, None).is_err());
        assert!(
            mr.render(&Mode::Merge { weight: Some(2.0) }, &a, Some(&b))
                .is_err()
        );
    }

    /// Two-level from the definition: split into stretches, composite each, then over.
    fn two_level_ref(s: &[i32], lut: &Lut, levels: &[Level], ert: f32) -> [f32; 4] {
        let d = lut.domain;
        let id = |q: i32| {
            let x = d.to_data(q as f64);
            levels.iter().position(|l| l.min <= x && x <= l.max)
        };
        let mut acc = Accum::default();
        let mut k = 0;
        while k < s.len() && acc.alpha() < ert {
            let cur = id(s[k]);
            let end = (k..s.len()).find(|&j| id(s[j]) != cur).unwrap_or(s.len());
            let st = &s[k..end];
            match cur.map_or(LocalMode::Dvr, |i| levels[i].mode) {
                LocalMode::Dvr => {
                    for &q in st {
                        acc.add(lut.get(q));
                        if acc.alpha() >= ert {
                            break;
                        }
                    }
                }
                LocalMode::Mip => acc.add(lut.get(*st.iter().max().unwrap())),
                LocalMode::Average => {
                    let m = st.iter().map(|&q| q as f64).sum::<f64>() / st.len() as f64;
                    acc.add(lut.get(m.round() as i32));
                }
                LocalMode::Xray => {
                    let taus: Vec<f64> = st
                        .iter()
                        .map(|&q| -(1.0 - lut.get(q)[3] as f64).max(1e-7).ln())
                        .collect();
                    let t: f64 = taus.iter().sum();
                    if t > 0.0 {
                        let a = 1.0 - (-t).exp();
                        let c = |ch: usize| {
                            st.iter()
                                .zip(&taus)
                                .map(|(&q, &tq)| {
                                    let e = lut.get(q);
                                    if e[3] > 0.0 {
                                        tq * (e[ch] / e[3]) as f64
                                    } else {
                                        0.0
                                    }
                                })
                                .sum::<f64>()
                                / t
                        };
                        acc.add([
                            (c(0) * a) as f32,
                            (c(1) * a) as f32,
                            (c(2) * a) as f32,
                            a as f32,
                        ]);
                    }
                }
            }
            k = end;
        }
        acc.rgba()
    }

    #[test]
    fn two_level_matches_brute_force() {
        let v = vol();
        for t in [0, 3] {
            let r = runs(&v, t, None);
            let ert = r.options.settings.ert;
            let (a, b) = luts(&v, &r);
            let mut mr = ModeRenderer::new(r.clone());
            // Without ranges it is DVR.
            let plain = mr
                .render(&Mode::TwoLevel { levels: vec![] }, &a, None)
                .unwrap();
            close(
                &plain,
                &mr.render(&Mode::Dvr, &a, None).unwrap(),
                "two-level without ranges vs dvr",
            );
            let sets = [
                vec![
                    Level {
                        min: 0.0,
                        max: 40.0,
                        mode: LocalMode::Xray,
                    },
                    Level {
                        min: 41.0,
                        max: 90.0,
                        mode: LocalMode::Dvr,
                    },
                    Level {
                        min: 91.0,
                        max: 255.0,
                        mode: LocalMode::Mip,
                    },
                ],
                vec![
                    Level {
                        min: 10.0,
                        max: 70.0,
                        mode: LocalMode::Average,
                    },
                    Level {
                        min: 50.0,
                        max: 200.0,
                        mode: LocalMode::Xray,
                    },
                ],
                vec![Level {
                    min: 0.0,
                    max: 255.0,
                    mode: LocalMode::Mip,
                }],
            ];
            for levels in &sets {
                // The first frame of new ranges walks the runs, the second finds the rays'
                // stretches, the others use them: all give the walk's image to the bit.
                for (k, lut) in [&a, &b, &a, &b].into_iter().enumerate() {
                    let mode = Mode::TwoLevel {
                        levels: levels.clone(),
                    };
                    let img = mr.render(&mode, lut, None).unwrap();
                    let want = reference(&r, |s| two_level_ref(s, lut, levels, ert));
                    close(&img, &want, "two-level");
                    let walked = render_two_level(&r, lut, levels).unwrap();
                    assert_eq!(
                        img.pixels, walked.pixels,
                        "frame {k}: stretches against walk"
                    );
                    let found = mr.stretches.as_ref().is_some_and(|s| &s.levels == levels);
                    assert_eq!(found, k > 0, "frame {k}");
                }
            }
            // Idle time finds them after the first frame of new ranges, and gives up when told.
            let mut mi = ModeRenderer::new(r.clone());
            let mode = Mode::TwoLevel {
                levels: sets[1].clone(),
            };
            mi.render(&mode, &a, None).unwrap();
            assert!(mi.idle(&|| true).unwrap(), "stopped: work is left");
            assert!(mi.stretches.is_none());
            assert!(!mi.idle(&|| false).unwrap(), "no work left");
            assert!(mi.stretches.is_some());
            let img = mi.render(&mode, &b, None).unwrap();
            assert_eq!(
                img.pixels,
                render_two_level(&r, &b, &sets[1]).unwrap().pixels
            );
            // Another mode lets them go, and its idle time finds none; so do DVR frames drawn
            // with the engine itself.
            mi.render(&Mode::Dvr, &b, None).unwrap();
            assert!(mi.stretches.is_none());
            assert!(!mi.idle(&|| false).unwrap());
            assert!(mi.stretches.is_none());
            mi.render(&mode, &a, None).unwrap();
            mi.idle(&|| false).unwrap();
            assert!(mi.stretches.is_some() && mi.cache_bytes() > 0);
            mi.engine_for_dvr();
            assert!(mi.stretches.is_none() && mi.cache_bytes() == 0);
            // Deferred, frames walk until idle time finds the stretches.
            let mut md = ModeRenderer::new(r.clone());
            md.set_deferred(true);
            for lut in [&a, &b, &a] {
                let img = md.render(&mode, lut, None).unwrap();
                assert_eq!(
                    img.pixels,
                    render_two_level(&r, lut, &sets[1]).unwrap().pixels
                );
                assert!(md.stretches.is_none());
            }
            assert!(!md.idle(&|| false).unwrap());
            assert!(md.stretches.is_some());
            // Edits that leave no idle time: the frame after EAGER_AFTER walks finds them.
            let mut me = ModeRenderer::new(r.clone());
            me.set_deferred(true);
            for k in 0..EAGER_AFTER + 2 {
                let lut = if k % 2 == 0 { &a } else { &b };
                let img = me.render(&mode, lut, None).unwrap();
                assert_eq!(
                    img.pixels,
                    render_two_level(&r, lut, &sets[1]).unwrap().pixels
                );
                assert_eq!(me.stretches.is_some(), k == EAGER_AFTER + 1, "frame {k}");
            }
            // Too little memory for the stretches: frames walk.
            let mut tight = r.clone();
            tight.options.max_bytes = tight.stats.total_bytes() + 1024;
            let mut mt = ModeRenderer::new(tight);
            let mode = Mode::TwoLevel {
                levels: sets[0].clone(),
            };
            for lut in [&a, &b, &a] {
                let img = mt.render(&mode, lut, None).unwrap();
                assert_eq!(
                    img.pixels,
                    render_two_level(&r, lut, &sets[0]).unwrap().pixels
                );
            }
            assert!(mt.stretches.is_none() && mt.over_limit());
            // Memory shared with other caches is told what the stretches hold as they grow,
            // a block of rows at a time; where it has no room they stop, frames walk, and
            // what was asked is given back.
            for cap in [u64::MAX, 0] {
                let mut ms = ModeRenderer::new(r.clone());
                let asked = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
                let log = asked.clone();
                let base = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(u64::MAX));
                let at = base.clone();
                let room = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(cap));
                let left = room.clone();
                ms.engine_mut()
                    .share_memory(Some(std::sync::Arc::new(move |b| {
                        log.lock().unwrap().push(b);
                        b <= at
                            .load(std::sync::atomic::Ordering::Relaxed)
                            .saturating_add(left.load(std::sync::atomic::Ordering::Relaxed))
                    })));
                ms.render(&mode, &a, None).unwrap();
                base.store(ms.held(), std::sync::atomic::Ordering::Relaxed);
                asked.lock().unwrap().clear();
                let img = ms.render(&mode, &b, None).unwrap();
                assert_eq!(
                    img.pixels,
                    render_two_level(&r, &b, &sets[0]).unwrap().pixels
                );
                let a = asked.lock().unwrap();
                let held = base.load(std::sync::atomic::Ordering::Relaxed);
                if cap == 0 {
                    // Not past the page's own limit: once other caches leave room, idle time
                    // finds them.
                    assert!(ms.stretches.is_none() && !ms.over_limit(), "{a:?}");
                    assert_eq!(a.last(), Some(&held), "given back: {a:?}");
                    drop(a);
                    room.store(u64::MAX, std::sync::atomic::Ordering::Relaxed);
                    ms.idle(&|| false).unwrap();
                    assert!(ms.stretches.is_some());
                } else {
                    // (The exact cache's fit is asked too, with its own larger need.)
                    let grew: Vec<u64> = a.iter().copied().filter(|&b| b > held).collect();
                    let last = *a.last().unwrap();
                    assert!(ms.stretches.is_some(), "{a:?}");
                    assert!(grew.len() > 2 && last > held && last <= ms.held(), "{a:?}");
                    assert!(a.windows(2).rev().take(2).all(|w| w[0] < w[1]), "{a:?}");
                }
            }
            // The engine's own asks count what the modes hold beside it: the exact cache's
            // fit asked while the ray statistics are held asks for them too.
            {
                let ask = |mr: &mut ModeRenderer| {
                    let asked = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
                    let log = asked.clone();
                    mr.engine_mut()
                        .share_memory(Some(std::sync::Arc::new(move |b| {
                            log.lock().unwrap().push(b);
                            true
                        })));
                    mr.sync_beside();
                    assert!(mr.engine().exact_fits());
                    *asked.lock().unwrap().last().unwrap()
                };
                let mut held = ModeRenderer::new(r.clone());
                held.render(&Mode::Mip { attenuated: false }, &a, None)
                    .unwrap();
                let stats = held.cache_bytes() as u64;
                assert!(stats > 0);
                let with = ask(&mut held);
                let without = ask(&mut ModeRenderer::new(r.clone()));
                assert_eq!(with - without, stats, "{with} against {without}");
            }
            // Nor the ray statistics: MIP says why it cannot draw.
            let err = mt.render(&Mode::Mip { attenuated: false }, &a, None);
            assert!(matches!(err, Err(Error::MemoryLimit(_))), "{err:?}");
            let bad = Mode::TwoLevel {
                levels: vec![Level {
                    min: 5.0,
                    max: 1.0,
                    mode: LocalMode::Mip,
                }],
            };
            assert!(mr.render(&bad, &a, None).is_err());
        }
    }

    #[test]
    fn modes_round_trip_through_json_and_names() {
        let modes = [
            Mode::Dvr,
            Mode::Mip { attenuated: true },
            Mode::MinIp { attenuated: false },
            Mode::Average {
                window: Some(Window {
                    center: 100.0,
                    width: 50.0,
                }),
            },
            Mode::Xray,
            Mode::Merge { weight: Some(0.5) },
            Mode::Intermix,
            Mode::TwoLevel {
                levels: vec![Level {
                    min: 0.0,
                    max: 10.0,
                    mode: LocalMode::Xray,
                }],
            },
        ];
        for m in &modes {
            let s = serde_json::to_string(m).unwrap();
            assert_eq!(&serde_json::from_str::<Mode>(&s).unwrap(), m, "{s}");
            assert_eq!(Mode::parse(m.name()).map(|p| p.name()), Some(m.name()));
        }
        assert_eq!(
            serde_json::from_str::<Mode>(r#"{"mode":"mip"}"#).unwrap(),
            Mode::Mip { attenuated: false }
        );
        assert_eq!(
            serde_json::from_str::<Mode>(r#"{"mode":"two-level"}"#).unwrap(),
            Mode::TwoLevel { levels: vec![] }
        );
        assert!(serde_json::from_str::<Mode>(r#"{"mode":"nope"}"#).is_err());
        assert!(Mode::parse("nope").is_none());
        assert_eq!(Mode::NAMES.iter().filter_map(|n| Mode::parse(n)).count(), 8);
    }
}
