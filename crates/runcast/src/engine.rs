//! Re-rendering a fixed view from its [`RunImage`] on every transfer-function change.
//!
//! Four strategies produce the same kind of image:
//! - [`Strategy::Samples`]: the uncompressed cached samples (the paper's "no compr.").
//! - [`Strategy::Decode`]: walk the runs, expand every sample, classify, composite.
//! - [`Strategy::Table`]: the paper's 2D table of POLY composites indexed by end values at the
//!   average run length of each pair, scaled by L/L_avg (eq. 11) and split when the ratio is
//!   large (eq. 12). An approximation.
//! - [`Strategy::Exact`]: ours. The composite of every distinct POLY (start, end, length) is
//!   cached for the current TF and pieces are combined with the over operator, which is
//!   associative, so the image equals `decode`. A run that would cross the early-termination
//!   opacity is expanded sample by sample so rays stop at the same sample as in `decode`.
//!   After a TF change only entries whose value interval meets the changed range are
//!   recomputed, and pixels whose rays have no sample in it keep their colour.
//!   [`Engine::render_second`] renders a second TF beside the first (the merge mode), each
//!   keeping its own composites over the one set of pieces.

use crate::codec::{POLY, PolyIter, Width, poly_value};
use crate::compositor::{Accum, per_pixel};
use crate::error::{Error, Result};
use crate::image::Image;
use crate::runimage::{RunImage, Streams};
use crate::shading::shade;
use crate::transfer::Lut;
use rayon::prelude::*;

use crate::exact::ExactCache;
pub use crate::exact::{CHUNK, DICTIONARY_BUDGET, StreamInfo};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Strategy {
    Samples,
    Decode,
    Table,
    #[default]
    Exact,
}

impl Strategy {
    pub const ALL: [Strategy; 4] = [
        Strategy::Samples,
        Strategy::Decode,
        Strategy::Table,
        Strategy::Exact,
    ];
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "samples" => Strategy::Samples,
            "decode" => Strategy::Decode,
            "table" => Strategy::Table,
            "exact" => Strategy::Exact,
            _ => return None,
        })
    }
    pub fn name(self) -> &'static str {
        match self {
            Strategy::Samples => "samples",
            Strategy::Decode => "decode",
            Strategy::Table => "table",
            Strategy::Exact => "exact",
        }
    }
}

/// Shading coefficients applied at composite time (the light is baked into the runs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Coefficients {
    pub ambient: f32,
    pub diffuse: f32,
    pub specular: f32,
}

/// What one frame cost.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct FrameStats {
    pub seconds: f64,
    /// Cache or table entries recomputed for this TF.
    pub entries_recomputed: usize,
    /// Pixels composited again (the rest kept their colour).
    pub pixels_recomposited: usize,
    /// Pieces (samples or cached POLY composites, and the transparent pieces that pad rays to
    /// whole chunks) composited again by `exact`.
    pub pieces_composited: usize,
    /// Bytes of the engine's caches after the frame ([`Engine::cache_bytes`]).
    pub cache_bytes: usize,
    /// Time spent recomputing cache or table entries.
    pub entries_seconds: f64,
}

/// Density values of all rays, uncompressed: each sample's TF-domain value as it is
/// looked up, and its two shade bytes when shaded.
pub struct SampleImage {
    pub values: Vec<i32>,
    pub offsets: Vec<u64>,
    pub shades: Option<(Vec<u8>, Vec<u8>)>,
}

impl SampleImage {
    /// The memory it holds.
    pub fn bytes(&self) -> usize {
        self.values.len() * std::mem::size_of::<i32>()
            + self.offsets.len() * std::mem::size_of::<u64>()
            + self.shades.as_ref().map_or(0, |(d, s)| d.len() + s.len())
    }

    /// Samples the view exactly as [`RunImage::build`] does (same rays, step, quantisation and
    /// smoothing) and keeps the samples uncompressed.
    pub fn build(vol: &crate::volume::Volume, runs: &RunImage) -> Result<Self> {
        let opts = &runs.options;
        // Shaded run images, eager or lazy, get every sample's shades: the samples strategy
        // composites from these alone.
        let settings = opts.settings.clone();
        let shaded = settings.shading.is_some();
        type Row = (Vec<i32>, Vec<u8>, Vec<u8>);
        let (mut values, mut d, mut sp) = (Vec::new(), Vec::new(), Vec::new());
        let (segments, _, _) = crate::runimage::sample_rows(
            vol,
            &runs.camera,
            &settings,
            opts.smooth,
            &crate::runimage::no_progress,
            |row: &mut Row, _span, q, shades| {
                row.0.extend_from_slice(q);
                if let Some((d, s)) = shades {
                    row.1.extend(d.iter().map(|&x| x as u8));
                    row.2.extend(s.iter().map(|&x| x as u8));
                }
            },
            Row::default,
            &|| false,
            |r| {
                values.extend(r.0);
                d.extend(r.1);
                sp.extend(r.2);
            },
        )?;
        if segments != runs.segments {
            return Err(Error::Invalid("volume does not match the run image".into()));
        }
        let offsets = crate::runimage::sample_offsets(&segments);
        let shades = shaded.then_some((d, sp));
        Ok(SampleImage {
            values,
            offsets,
            shades,
        })
    }

    /// Expands a RunImage: the original samples when it is lossless.
    pub fn from_runs(runs: &RunImage) -> Result<Self> {
        let n = runs.pixel_count();
        let offsets = crate::runimage::sample_offsets(&runs.segments);
        let per: Vec<Vec<i32>> = (0..n)
            .into_par_iter()
            .map(|i| runs.decode_ray(i))
            .collect::<Result<_>>()?;
        let values = per.concat();
        let shades = match &runs.shade {
            Some(sh) => {
                let dec = |s: &Streams| -> Result<Vec<u8>> {
                    let v: Vec<Vec<i32>> = (0..n)
                        .into_par_iter()
                        .map(|i| {
                            crate::codec::decode(
                                s.get(i),
                                Width::U8,
                                (0, 255),
                                runs.segments[i].count as usize,
                            )
                        })
                        .collect::<Result<_>>()?;
                    Ok(v.concat().into_iter().map(|x| x as u8).collect())
                };
                Some((dec(&sh.diffuse)?, dec(&sh.specular)?))
            }
            None => None,
        };
        Ok(SampleImage {
            values,
            offsets,
            shades,
        })
    }
}

/// Reads a stream sample by sample. Streams are validated when built, so a short stream yields
/// its last value rather than reading out of bounds.
struct Cursor<'a> {
    b: &'a [u8],
    pos: usize,
    w: Width,
    started: bool,
    /// Value of the last decoded sample.
    prev: i32,
    /// Current POLY: (start, end, len, next k).
    poly: (i32, i32, i32, i32),
    list_left: u32,
}

impl<'a> Cursor<'a> {
    #[inline(always)]
    fn new(b: &'a [u8], w: Width) -> Self {
        Cursor {
            b,
            pos: 0,
            w,
            started: false,
            prev: 0,
            poly: (0, 0, 0, 1),
            list_left: 0,
        }
    }

    /// Advances past `n` samples, jumping whole runs where it can.
    #[inline]
    fn skip(&mut self, mut n: u32) {
        if n == 0 {
            return;
        }
        if !self.started {
            self.next();
            n -= 1;
        }
        let wb = self.w.bytes();
        while n > 0 {
            let (s, e, l, k) = self.poly;
            if k <= l {
                let left = (l - k + 1) as u32;
                if left > n {
                    let k2 = k + n as i32;
                    self.poly.3 = k2;
                    self.prev = poly_value(s, e, k2 - 1, l);
                    return;
                }
                self.poly.3 = l + 1;
                self.prev = e;
                n -= left;
                continue;
            }
            if self.list_left > 0 {
                let r = self.list_left.min(n);
                self.list_left -= r;
                n -= r;
                let end = (self.pos + r as usize * wb).min(self.b.len());
                self.pos = end;
                if end >= wb {
                    self.prev = self.w.get(self.b, end - wb);
                }
                continue;
            }
            if !self.open_run() {
                return;
            }
        }
    }

    /// Reads the next run header; false at the end of the stream.
    #[inline(always)]
    fn open_run(&mut self) -> bool {
        let wb = self.w.bytes();
        let Some(&h) = self.b.get(self.pos) else {
            return false;
        };
        self.pos += 1;
        let len = (h & 0x7f) as i32 + 1;
        if h & POLY != 0 {
            if self.pos + wb > self.b.len() {
                return false;
            }
            let e = self.w.get(self.b, self.pos);
            self.pos += wb;
            self.poly = (self.prev, e, len, 1);
        } else {
            self.list_left = len as u32;
        }
        true
    }

    #[inline(always)]
    fn next(&mut self) -> i32 {
        let wb = self.w.bytes();
        if !self.started {
            self.started = true;
            if self.b.len() >= wb {
                self.prev = self.w.get(self.b, 0);
                self.pos = wb;
            }
            return self.prev;
        }
        loop {
            let (s, e, l, k) = self.poly;
            if k <= l {
                self.poly.3 = k + 1;
                self.prev = poly_value(s, e, k, l);
                return self.prev;
            }
            if self.list_left > 0 {
                self.list_left -= 1;
                if self.pos + wb <= self.b.len() {
                    self.prev = self.w.get(self.b, self.pos);
                    self.pos += wb;
                }
                return self.prev;
            }
            if !self.open_run() {
                return self.prev;
            }
        }
    }
}

#[inline(always)]
fn composite_poly(lut: &Lut, s: i32, e: i32, len: i32) -> [f32; 4] {
    let mut a = Accum::default();
    for v in PolyIter::new(s, e, len) {
        a.add(lut.get(v));
    }
    a.rgba()
}

/// The paper's 2D table.
struct Table {
    /// Bin of a domain value (identity for 8-bit domains).
    bins: u32,
    shift_div: u32,
    /// Average POLY length of each (start bin, end bin) pair; 0 = never seen.
    lavg: Vec<f32>,
    entries: Vec<[f32; 4]>,
    /// Runs longer than this many times their pair's average length are split (eq. 12).
    ratio: f32,
}

/// Table side for wide domains.
pub const TABLE_BINS_WIDE: u32 = 1024;
/// Runs longer than this many times the table length are split (eq. 12), by default
/// ([`Engine::set_table_ratio`]).
pub const TABLE_SPLIT_RATIO: f32 = 3.0;

impl Table {
    fn build(runs: &RunImage, ratio: f32) -> Result<Self> {
        let dlen = runs.domain.len() as u32;
        let div = if dlen <= 256 {
            1
        } else {
            dlen.div_ceil(TABLE_BINS_WIDE.min(dlen))
        };
        let bins = dlen.div_ceil(div);
        let nb = (bins * bins) as usize;
        let dmin = runs.domain.min;
        // Each part of the fold has tables of its own (12 MiB on wide domains): two parts a
        // thread, not one for every split rayon makes.
        let parts = 2 * rayon::current_num_threads().max(1);
        let sums = (0..runs.pixel_count())
            .into_par_iter()
            .with_min_len(runs.pixel_count().div_ceil(parts).max(1))
            .try_fold(
                || (vec![0u64; nb], vec![0u32; nb]),
                |(mut sum, mut cnt), i| -> Result<_> {
                    let (_, mut it) = crate::codec::Runs::new(
                        runs.density.get(i),
                        runs.value_width,
                        (runs.domain.min, runs.domain.max),
                    )?;
                    while let Some(r) = it.next_run()? {
                        if let crate::codec::Run::Poly { start, end, len } = r {
                            let k = (((start - dmin) as u32 / div) * bins
                                + (end - dmin) as u32 / div)
                                as usize;
                            sum[k] += len as u64;
                            cnt[k] += 1;
                        }
                    }
                    Ok((sum, cnt))
                },
            )
            .try_reduce(
                || (vec![0u64; nb], vec![0u32; nb]),
                |(mut s, mut c), (s2, c2)| {
                    s.iter_mut().zip(&s2).for_each(|(a, b)| *a += b);
                    c.iter_mut().zip(&c2).for_each(|(a, b)| *a += b);
                    Ok((s, c))
                },
            )?;
        let lavg = sums
            .0
            .iter()
            .zip(&sums.1)
            .map(|(&s, &c)| if c == 0 { 0.0 } else { s as f32 / c as f32 })
            .collect();
        Ok(Table {
            bins,
            shift_div: div,
            lavg,
            entries: vec![[0.0; 4]; nb],
            ratio,
        })
    }

    /// Representative domain value of a bin (its centre).
    #[inline(always)]
    fn value(&self, dmin: i32, b: u32, dmax: i32) -> i32 {
        (dmin + (b * self.shift_div + self.shift_div / 2) as i32).min(dmax)
    }

    #[inline(always)]
    fn key(&self, dmin: i32, v: i32) -> u32 {
        (v - dmin) as u32 / self.shift_div
    }

    fn update(&mut self, lut: &Lut, changed: (i32, i32)) -> usize {
        let (dmin, dmax) = (lut.domain.min, lut.domain.max);
        let bins = self.bins;
        let (kl, kh) = (self.key(dmin, changed.0), self.key(dmin, changed.1));
        let lavg = &self.lavg;
        let this = &*self;
        let updated: Vec<(usize, [f32; 4])> = (0..bins)
            .into_par_iter()
            .flat_map_iter(|bs| {
                (0..bins).filter_map(move |be| {
                    let k = (bs * bins + be) as usize;
                    let l = lavg[k];
                    if l == 0.0 || bs.max(be) < kl || bs.min(be) > kh {
                        return None;
                    }
                    let (s, e) = (this.value(dmin, bs, dmax), this.value(dmin, be, dmax));
                    Some((k, composite_poly(lut, s, e, (l.round() as i32).max(1))))
                })
            })
            .collect();
        let n = updated.len();
        for (k, v) in updated {
            self.entries[k] = v;
        }
        n
    }

    /// Composite of a POLY through the table (eq. 11, 12), or directly where the table has
    /// nothing for the pair or the run is short.
    #[inline]
    fn poly(&self, lut: &Lut, acc: &mut Accum, s: i32, e: i32, len: i32, depth: u32) {
        let dmin = lut.domain.min;
        let k = (self.key(dmin, s) * self.bins + self.key(dmin, e)) as usize;
        let l = self.lavg[k];
        if l == 0.0 || len <= 2 {
            for v in PolyIter::new(s, e, len) {
                acc.add(lut.get(v));
            }
            return;
        }
        let ratio = len as f32 / l.round().max(1.0);
        if ratio > self.ratio && depth < 6 {
            let h = len / 2;
            let mid = poly_value(s, e, h, len);
            self.poly(lut, acc, s, mid, h, depth + 1);
            self.poly(lut, acc, mid, e, len - h, depth + 1);
            return;
        }
        let t = self.entries[k];
        let a = (t[3] * ratio).min(1.0);
        let c = |x: f32| (x * ratio).min(a);
        acc.add([c(t[0]), c(t[1]), c(t[2]), a]);
    }
}

/// A view's run cache plus whatever each strategy keeps between TF changes.
pub struct Engine {
    runs: RunImage,
    samples: Option<SampleImage>,
    exact: Option<ExactCache>,
    dictionary_budget: usize,
    table_ratio: f32,
    /// The last frame of a strategy that renders afresh each time.
    frame: Option<Image>,
    table: Option<(Table, Lut)>,
    volume: Option<std::sync::Arc<crate::volume::Volume>>,
    defer_filters: bool,
    /// Memory shared with other caches, asked before the exact cache is built.
    room: Option<crate::runimage::MemoryRoom>,
    /// What the owner holds beside the engine's caches ([`Engine::hold_beside`]).
    beside: u64,
}

impl Engine {
    pub fn new(runs: RunImage) -> Self {
        Engine {
            runs,
            samples: None,
            exact: None,
            dictionary_budget: DICTIONARY_BUDGET,
            table_ratio: TABLE_SPLIT_RATIO,
            frame: None,
            table: None,
            volume: None,
            defer_filters: false,
            room: None,
            beside: 0,
        }
    }
    /// Shares the memory limit with other caches: before the exact cache is built, `room` is
    /// asked for the run image, the caches built so far and the most the exact cache may
    /// need together. Where it says no, the exact strategy does not fit ([`Engine::fitting`]
    /// renders by decoding), as past the run image's own limit.
    pub fn share_memory(&mut self, room: Option<crate::runimage::MemoryRoom>) {
        self.room = room;
    }

    /// Bytes an owner holds in caches of its own over the same run image (the modes' ray
    /// statistics and stretches), which the engine's asks of the shared memory count too.
    pub fn hold_beside(&mut self, bytes: u64) {
        self.beside = bytes;
    }

    /// The run image, the engine's caches and what its owner holds beside them.
    fn held_all(&self) -> u64 {
        (self.runs.stats.total_bytes() + self.cache_bytes() as u64).saturating_add(self.beside)
    }

    /// The memory shared with other caches, if it is ([`Engine::share_memory`]).
    pub(crate) fn shared_room(&self) -> Option<&crate::runimage::MemoryRoom> {
        self.room.as_ref()
    }

    /// Whether the memory shared with other caches leaves room for the exact cache (always,
    /// without [`Engine::share_memory`]).
    fn room_for_exact(&self) -> bool {
        self.room.as_ref().is_none_or(|room| {
            let (need, _) = ExactCache::need_and_free(&self.runs, self.dictionary_budget);
            room(self.held_all().saturating_add(need))
        })
    }

    /// Builds the exact cache, within the run image's limit and the room shared with others.
    fn build_exact(&self, stop: &(dyn Fn() -> bool + Sync)) -> Result<ExactCache> {
        if !self.room_for_exact() {
            return Err(Error::MemoryLimit(
                "the exact cache does not fit beside the other caches sharing its memory (the \
                 decode strategy needs none)"
                    .into(),
            ));
        }
        let mut e = ExactCache::build(&self.runs, self.dictionary_budget, stop)?;
        e.defer = self.defer_filters;
        Ok(e)
    }
    /// Leaves making the exact strategy's filtered streams (a copy of the pieces without
    /// those transparent under the TF, made once its transparent values settle) to
    /// [`Engine::idle`], instead of the frame that finds them settled: an interactive caller
    /// calls it while no edit waits, so that no edit waits for the tens of milliseconds a
    /// copy takes. Frames are the same either way; until the copy is made they walk the full
    /// stream.
    pub fn set_deferred_filters(&mut self, on: bool) {
        self.defer_filters = on;
        if let Some(e) = &mut self.exact {
            e.defer = on;
        }
    }
    /// Whether [`Engine::idle`] has work to do.
    pub fn has_idle_work(&self) -> bool {
        self.exact.as_ref().is_some_and(|e| e.has_idle_work())
    }
    /// Does the work deferred frames left (see [`Engine::set_deferred_filters`]), asking
    /// `stop` every few milliseconds whether to give up (a new edit came). Returns whether
    /// work is left that can be done now: none where the memory shared with other caches
    /// ([`Engine::share_memory`]) leaves no room for it; the next frame asks again.
    pub fn idle(&mut self, stop: &dyn Fn() -> bool) -> Result<bool> {
        let held = self.held_all();
        let Some(e) = &mut self.exact else {
            return Ok(false);
        };
        if !e.has_idle_work() {
            return Ok(false);
        }
        // The room is asked for the most the work may add before it starts, so that other
        // caches sharing the memory count it while it runs; where there is none, what was
        // asked is given back.
        if let Some(room) = &self.room
            && !room(
                held.saturating_add(ExactCache::filter_bound(&self.runs, self.dictionary_budget)),
            )
        {
            room(held);
            return Ok(false);
        }
        let r = &self.runs;
        if r.lazy.is_some() {
            return with_lazy_shading(self.volume.as_deref(), r, |l| e.idle(Some(l), stop));
        }
        Ok(e.idle(None, stop))
    }
    /// The volume the run image was built from: lazily shaded run images shade from it.
    pub fn attach_volume(&mut self, vol: std::sync::Arc<crate::volume::Volume>) {
        self.volume = Some(vol);
    }
    /// Whether a volume is attached (lazily shaded run images need it to shade).
    pub fn has_volume(&self) -> bool {
        self.volume.is_some()
    }
    pub fn runs(&self) -> &RunImage {
        &self.runs
    }
    /// Bytes of the acceleration structures built so far (on top of the run image).
    pub fn cache_bytes(&self) -> usize {
        self.exact.as_ref().map_or(0, |e| e.bytes())
            + self.table.as_ref().map_or(0, |t| t.0.entries.len() * 20)
            + self.samples.as_ref().map_or(0, SampleImage::bytes)
    }
    /// Entries of the exact strategy's POLY dictionary (after it has run once).
    pub fn distinct_polys(&self) -> Option<usize> {
        self.exact.as_ref().map(|e| e.pieces().dictionary_len())
    }
    /// Pair entries of the exact strategy (frequent adjacent pieces composited as one), after
    /// it has run once.
    pub fn dictionary_pairs(&self) -> Option<usize> {
        self.exact.as_ref().map(|e| e.pieces().pair_count())
    }
    /// Bytes of the exact cache's TF state in use and of its second one (merge's TF B,
    /// X-ray's), zero without the cache.
    pub fn exact_states_bytes(&self) -> [usize; 2] {
        self.exact.as_ref().map_or([0, 0], |e| e.states_bytes())
    }
    /// Whether the exact strategy's cache of pieces is built.
    pub fn has_exact_cache(&self) -> bool {
        self.exact.is_some()
    }
    /// The pieces the exact strategy's last frame walked, and whether it left out those
    /// transparent under the TF.
    pub fn exact_stream(&self) -> Option<StreamInfo> {
        self.exact.as_ref().map(|e| e.stream_info())
    }
    /// Shortest POLY with an entry in the exact strategy's dictionary (shorter ones are
    /// composited sample by sample), after it has run once.
    pub fn dictionary_min_len(&self) -> Option<u32> {
        self.exact.as_ref().map(|e| e.pieces().min_len())
    }
    /// How many POLY composites the exact strategy may cache ([`DICTIONARY_BUDGET`] by
    /// default); takes effect when its cache is next built.
    pub fn set_dictionary_budget(&mut self, entries: usize) {
        if entries != self.dictionary_budget {
            self.dictionary_budget = entries;
            self.exact = None;
        }
    }
    /// The ratio of a POLY's length to its pair's average length above which the table
    /// strategy splits it (eq. 12; [`TABLE_SPLIT_RATIO`] by default), at least 1; takes effect
    /// when the table is next built.
    pub fn set_table_ratio(&mut self, ratio: f32) -> Result<()> {
        if !(ratio.is_finite() && ratio >= 1.0) {
            return Err(Error::Invalid(format!(
                "table split ratio {ratio} must be at least 1"
            )));
        }
        if ratio != self.table_ratio {
            self.table_ratio = ratio;
            self.table = None;
        }
        Ok(())
    }
    /// Forgets cached frames, so the next render starts from scratch.
    pub fn invalidate(&mut self) {
        if let Some(e) = &mut self.exact {
            e.invalidate();
        }
        self.table = None;
    }

    /// Whether the uncompressed samples are in memory (see [`Engine::attach_samples`]).
    pub fn has_samples(&self) -> bool {
        self.samples.is_some()
    }

    /// Bytes the samples strategy's uncompressed samples would take: a 32-bit value each
    /// (twice that while lossless runs are `expanded`, rather than the volume sampled again
    /// by [`Engine::attach_samples`]), two shade bytes each when shaded, and an offset per
    /// pixel. Known before anything is allocated, to check against a memory limit.
    pub fn samples_bytes_needed(&self, expanded: bool) -> usize {
        let runs = &self.runs;
        let shaded = runs.shade.is_some() || runs.lazy.is_some();
        let per_sample = if expanded { 8 } else { 4 } + if shaded { 2 } else { 0 };
        (runs.stats.samples as u128 * per_sample + (runs.pixel_count() as u128 + 1) * 8)
            .min(usize::MAX as u128) as usize
    }

    /// Keeps the view's samples uncompressed, for [`Strategy::Samples`], sampled from `vol`.
    pub fn attach_samples(&mut self, vol: &crate::volume::Volume) -> Result<()> {
        self.samples = Some(SampleImage::build(vol, &self.runs)?);
        Ok(())
    }

    /// Builds what a strategy needs before its first frame. Without [`Engine::attach_samples`]
    /// the sample cache is expanded from lossless runs; lossy runs need the volume.
    pub fn prepare(&mut self, strategy: Strategy) -> Result<()> {
        match strategy {
            Strategy::Samples if self.samples.is_none() => {
                let o = &self.runs.options;
                if let Some(v) = self.volume.clone() {
                    self.samples = Some(SampleImage::build(&v, &self.runs)?);
                } else if o.threshold != 0
                    || (self.runs.shade.is_some() && o.shade_threshold * 255.0 >= 1.0)
                    || self.runs.lazy.is_some()
                {
                    // Lazily shaded runs hold no shades to expand.
                    return Err(Error::Invalid(
                        "the samples strategy on lossy or lazily shaded runs needs the volume \
                         (attach_samples)"
                            .into(),
                    ));
                } else {
                    self.samples = Some(SampleImage::from_runs(&self.runs)?)
                }
            }
            Strategy::Exact if self.exact.is_none() => {
                self.exact = Some(self.build_exact(&|| false)?)
            }
            Strategy::Table if self.table.is_none() => {
                let t = Table::build(&self.runs, self.table_ratio)?;
                let lut = Lut {
                    domain: self.runs.domain,
                    entries: vec![[f32::NAN; 4]; self.runs.domain.len()],
                };
                self.table = Some((t, lut));
            }
            _ => {}
        }
        Ok(())
    }

    /// Builds the exact strategy's cache as [`Engine::prepare`] does, unless `stop()` says to
    /// give up first (asked row by row); returns whether the cache is there.
    pub fn prepare_exact_until(&mut self, stop: &(dyn Fn() -> bool + Sync)) -> Result<bool> {
        if self.exact.is_none() {
            match self.build_exact(stop) {
                Ok(e) => self.exact = Some(e),
                Err(Error::Cancelled) => return Ok(false),
                Err(e) => return Err(e),
            }
        }
        Ok(true)
    }

    /// Renders the view under `lut`. `coefficients` are required for shaded run images.
    pub fn render(
        &mut self,
        lut: &Lut,
        strategy: Strategy,
        coefficients: Option<Coefficients>,
    ) -> Result<(Image, FrameStats)> {
        let (img, stats) = self.render_frame(lut, strategy, coefficients)?;
        Ok((img.clone(), stats))
    }

    /// As [`Engine::render`], for a second TF rendered in turn with the first (the merge
    /// mode): the exact strategy keeps each TF's composites apart, over one set of pieces, so
    /// neither TF recomputes what the other changed.
    pub fn render_second(
        &mut self,
        lut: &Lut,
        strategy: Strategy,
        coefficients: Option<Coefficients>,
    ) -> Result<(Image, FrameStats)> {
        if let Some(e) = &mut self.exact {
            e.swap_states();
        }
        let r = self.render(lut, strategy, coefficients);
        if let Some(e) = &mut self.exact {
            e.swap_states();
        }
        r
    }

    /// As [`Engine::render_second`], handing the frame to `f` instead of copying it.
    pub fn render_second_with<R>(
        &mut self,
        lut: &Lut,
        strategy: Strategy,
        coefficients: Option<Coefficients>,
        f: impl FnOnce(&Image) -> R,
    ) -> Result<R> {
        let ert = self.runs.options.settings.ert;
        self.render_second_ert_with(lut, strategy, coefficients, ert, f)
    }

    /// As [`Engine::render_second_with`], with rays stopping at opacity `ert` (see
    /// [`Engine::render_frame_ert`]): X-ray frames keep their composites apart from DVR's.
    pub fn render_second_ert_with<R>(
        &mut self,
        lut: &Lut,
        strategy: Strategy,
        coefficients: Option<Coefficients>,
        ert: f32,
        f: impl FnOnce(&Image) -> R,
    ) -> Result<R> {
        if let Some(e) = &mut self.exact {
            e.swap_states();
        }
        let r = self
            .render_frame_ert(lut, strategy, coefficients, ert)
            .map(|(img, _)| f(img));
        if let Some(e) = &mut self.exact {
            e.swap_states();
        }
        r
    }

    /// The exact cache's frame, with the time since `start` and the cache size.
    fn exact_frame(
        &self,
        start: std::time::Instant,
        mut stats: FrameStats,
    ) -> Result<(&Image, FrameStats)> {
        stats.seconds = start.elapsed().as_secs_f64();
        stats.cache_bytes = self.cache_bytes();
        let img = self.exact.as_ref().and_then(|e| e.image());
        Ok((img.ok_or_else(|| Error::Invalid("no frame".into()))?, stats))
    }

    /// Whether the exact strategy can render these runs: its cache is built, or fits within
    /// the run image's memory limit
    /// ([`BuildOptions::max_bytes`](crate::runimage::BuildOptions::max_bytes)) and the room
    /// other caches leave ([`Engine::share_memory`]).
    pub fn exact_fits(&self) -> bool {
        self.exact.is_some() || {
            let (need, free) = ExactCache::need_and_free(&self.runs, self.dictionary_budget);
            need <= free && self.room_for_exact()
        }
    }

    /// `strategy`, or decode where it is exact and its cache would not fit: the same image
    /// within 1/255, without the cache.
    pub fn fitting(&self, strategy: Strategy) -> Strategy {
        if strategy == Strategy::Exact && !self.exact_fits() {
            Strategy::Decode
        } else {
            strategy
        }
    }

    /// As [`Engine::render`], but the image is borrowed: `exact` updates its image in place,
    /// and a caller that only reads the frame (to encode or compare it) need not copy it.
    pub fn render_frame(
        &mut self,
        lut: &Lut,
        strategy: Strategy,
        coefficients: Option<Coefficients>,
    ) -> Result<(&Image, FrameStats)> {
        let ert = self.runs.options.settings.ert;
        self.render_frame_ert(lut, strategy, coefficients, ert)
    }

    /// As [`Engine::render_frame`], with rays stopping at opacity `ert` instead of the run
    /// image's early-termination opacity: at 1, every ray goes on until nothing behind can
    /// show (the X-ray mode). The exact cache starts afresh when `ert` changes.
    pub fn render_frame_ert(
        &mut self,
        lut: &Lut,
        strategy: Strategy,
        coefficients: Option<Coefficients>,
        ert: f32,
    ) -> Result<(&Image, FrameStats)> {
        if !(ert > 0.0 && ert <= 1.0) {
            return Err(Error::Invalid(format!(
                "early-termination opacity {ert} must be within (0, 1]"
            )));
        }
        let start = std::time::Instant::now();
        if lut.domain != self.runs.domain {
            return Err(Error::Invalid(
                "transfer function was rasterised for another volume".into(),
            ));
        }
        let shaded = self.runs.shade.is_some() || self.runs.lazy.is_some();
        let coef = match (shaded, coefficients) {
            (true, Some(c)) => Some(c),
            (true, None) => {
                let l = self
                    .runs
                    .options
                    .settings
                    .shading
                    .clone()
                    .unwrap_or_default();
                Some(Coefficients {
                    ambient: l.ambient,
                    diffuse: l.diffuse,
                    specular: l.specular,
                })
            }
            (false, _) => None,
        };
        // Eagerly shaded run images have an exact cache of lit samples; other shaded frames
        // walk the runs (see below) and only the samples strategy needs a cache.
        let eager_shades = self.runs.shade.is_some() && self.runs.lazy.is_none();
        if coef.is_none()
            || strategy == Strategy::Samples
            || (strategy == Strategy::Exact && eager_shades)
        {
            self.prepare(strategy)?;
        }
        let (w, h) = (self.runs.width, self.runs.height);
        let mut stats = FrameStats::default();
        let image = match (strategy, coef) {
            (Strategy::Samples, c) => {
                let s = self
                    .samples
                    .as_ref()
                    .ok_or_else(|| Error::Invalid("no sample cache".into()))?;
                stats.pixels_recomposited = (w * h) as usize;
                per_pixel(w, h, |i| samples_pixel(s, lut, i, ert, c))
            }
            (Strategy::Decode, None) => {
                stats.pixels_recomposited = (w * h) as usize;
                let r = &self.runs;
                per_pixel(w, h, |i| {
                    walk(r.density.get(i), r.value_width, ert, &mut Decode(lut))
                })
            }
            (Strategy::Exact, Some(c)) if eager_shades => {
                self.exact
                    .as_mut()
                    .ok_or_else(|| Error::Invalid("no exact cache".into()))?
                    .render(lut, Some(c), None, (w, h), ert, &mut stats)?;
                return self.exact_frame(start, stats);
            }
            (Strategy::Exact, Some(c)) if self.runs.lazy.is_some() => {
                if self.exact.is_none() {
                    self.exact = Some(self.build_exact(&|| false)?);
                }
                let r = &self.runs;
                let exact = self
                    .exact
                    .as_mut()
                    .ok_or_else(|| Error::Invalid("no exact cache".into()))?;
                with_lazy_shading(self.volume.as_deref(), r, |lazy| {
                    exact.render(lut, Some(c), Some(lazy), (w, h), ert, &mut stats)
                })??;
                return self.exact_frame(start, stats);
            }
            (Strategy::Decode | Strategy::Exact | Strategy::Table, Some(c)) => {
                // Two unsynchronised run streams make cached composites ambiguous (paper §4);
                // shaded frames walk the streams in step, skipping transparent POLYs whole.
                stats.pixels_recomposited = (w * h) as usize;
                let skip = strategy != Strategy::Decode;
                let vis = lut.visible_prefix();
                let r = &self.runs;
                match &r.lazy {
                    None => per_pixel(w, h, |i| shaded_pixel(r, i, lut, &vis, ert, c, skip)),
                    Some(lazy) => {
                        let (sampler, view, shader) = lazy_shader(self.volume.as_deref(), r)?;
                        per_pixel(w, h, |i| {
                            let ray = view.ray(i as u32 % w, i as u32 / w);
                            let off = lazy.offsets[i] as usize..lazy.offsets[i + 1] as usize;
                            let mut v = LazyShaded {
                                lut,
                                vis: &vis,
                                c,
                                skip,
                                sampler: &sampler,
                                shader: &shader,
                                ray,
                                first: r.segments[i].first,
                                slots: &lazy.slots[off],
                                idx: 0,
                            };
                            walk(r.density.get(i), r.value_width, ert, &mut v)
                        })
                    }
                }
            }
            (Strategy::Table, None) => {
                let (table, prev) = self
                    .table
                    .as_mut()
                    .ok_or_else(|| Error::Invalid("no table".into()))?;
                if let Some(ch) = prev.changed_range(lut) {
                    stats.entries_recomputed = table.update(lut, ch);
                    *prev = lut.clone();
                }
                let table = &*table;
                let r = &self.runs;
                stats.pixels_recomposited = (w * h) as usize;
                per_pixel(w, h, |i| {
                    walk(
                        r.density.get(i),
                        r.value_width,
                        ert,
                        &mut Tabled(lut, table, ert),
                    )
                })
            }
            (Strategy::Exact, None) => {
                self.exact
                    .as_mut()
                    .ok_or_else(|| Error::Invalid("no exact cache".into()))?
                    .render(lut, None, None, (w, h), ert, &mut stats)?;
                return self.exact_frame(start, stats);
            }
        };
        stats.seconds = start.elapsed().as_secs_f64();
        stats.cache_bytes = self.cache_bytes();
        Ok((&*self.frame.insert(image), stats))
    }
}

/// Runs `f` with what shades samples of `runs` lazily, from `vol`.
fn with_lazy_shading<R>(
    vol: Option<&crate::volume::Volume>,
    runs: &RunImage,
    f: impl FnOnce(&crate::exact::LazyShading<'_>) -> R,
) -> Result<R> {
    let (sampler, view, shader) = lazy_shader(vol, runs)?;
    Ok(f(&crate::exact::LazyShading {
        sampler: &sampler,
        view: &view,
        shader: &shader,
        runs,
    }))
}

/// The sampler, view and shader that shade samples of `runs` lazily, from `vol`.
fn lazy_shader<'v>(
    vol: Option<&'v crate::volume::Volume>,
    runs: &RunImage,
) -> Result<(
    crate::sampler::Sampler<'v>,
    crate::camera::View,
    crate::shading::Shader,
)> {
    let vol =
        vol.ok_or_else(|| Error::Invalid("lazy shading needs the volume (attach_volume)".into()))?;
    let sampler = crate::sampler::Sampler::new(vol, runs.options.settings.step)?;
    let view = runs.camera.view(vol.extent())?;
    let lighting = runs.options.settings.shading.clone().unwrap_or_default();
    let shader = crate::shading::Shader::for_volume(&lighting, &view, vol);
    Ok((sampler, view, shader))
}

/// What a walk over one ray's density runs does with them.
trait RunVisitor {
    /// Composites one sample.
    fn sample(&mut self, acc: &mut Accum, v: i32);
    /// May composite a whole POLY at once and return true; otherwise its samples go through
    /// [`RunVisitor::sample`].
    #[inline(always)]
    fn poly(&mut self, _acc: &mut Accum, _s: i32, _e: i32, _len: i32) -> bool {
        false
    }
}

/// Walks a density stream front to back until the ray is opaque. Streams are validated when
/// built; a short one just ends the ray.
#[inline(always)]
fn walk(b: &[u8], w: Width, ert: f32, v: &mut impl RunVisitor) -> [f32; 4] {
    let mut acc = Accum::default();
    let wb = w.bytes();
    if b.len() < wb {
        return acc.rgba();
    }
    let mut prev = w.get(b, 0);
    v.sample(&mut acc, prev);
    let mut pos = wb;
    while pos < b.len() && acc.alpha() < ert {
        let h = b[pos];
        pos += 1;
        let len = (h & 0x7f) as i32 + 1;
        if h & POLY != 0 {
            if pos + wb > b.len() {
                break;
            }
            let e = w.get(b, pos);
            pos += wb;
            if !v.poly(&mut acc, prev, e, len) {
                for x in PolyIter::new(prev, e, len) {
                    v.sample(&mut acc, x);
                    if acc.alpha() >= ert {
                        break;
                    }
                }
            }
            prev = e;
        } else {
            for _ in 0..len {
                if pos + wb > b.len() {
                    break;
                }
                prev = w.get(b, pos);
                pos += wb;
                v.sample(&mut acc, prev);
                if acc.alpha() >= ert {
                    break;
                }
            }
        }
    }
    acc.rgba()
}

/// Every sample classified through the LUT.
struct Decode<'a>(&'a Lut);

impl RunVisitor for Decode<'_> {
    #[inline(always)]
    fn sample(&mut self, acc: &mut Accum, v: i32) {
        acc.add(self.0.get(v));
    }
}

/// POLYs through the paper's table, at the early-termination opacity given.
struct Tabled<'a>(&'a Lut, &'a Table, f32);

impl RunVisitor for Tabled<'_> {
    #[inline(always)]
    fn sample(&mut self, acc: &mut Accum, v: i32) {
        acc.add(self.0.get(v));
    }
    #[inline(always)]
    fn poly(&mut self, acc: &mut Accum, s: i32, e: i32, len: i32) -> bool {
        // A run in which the ray becomes opaque goes sample by sample, so that the ray stops
        // where decoding stops it: its entry would add the samples behind that too (with a
        // low --ert, most of a run).
        let mut a = *acc;
        self.1.poly(self.0, &mut a, s, e, len, 0);
        if a.alpha() >= self.2 {
            return false;
        }
        *acc = a;
        true
    }
}

#[inline]
fn samples_pixel(
    s: &SampleImage,
    lut: &Lut,
    i: usize,
    ert: f32,
    c: Option<Coefficients>,
) -> [f32; 4] {
    let mut acc = Accum::default();
    let (a, b) = (s.offsets[i] as usize, s.offsets[i + 1] as usize);
    for (k, &v) in s.values[a..b].iter().enumerate() {
        let mut e = lut.get(v);
        if e[3] <= 0.0 {
            continue;
        }
        if let (Some(c), Some((d, sp))) = (c, &s.shades) {
            e = shade(
                e,
                c.ambient,
                c.diffuse,
                c.specular,
                d[a + k] as f32 / 255.0,
                sp[a + k] as f32 / 255.0,
            );
        }
        acc.add(e);
        if acc.alpha() >= ert {
            break;
        }
    }
    acc.rgba()
}

/// Whether every value of a POLY from `s` to `e` is transparent under `lut`, from its
/// visible-value prefix counts `vis` ([`Lut::visible_prefix`]).
#[inline(always)]
fn transparent_poly(lut: &Lut, vis: &[u32], s: i32, e: i32) -> bool {
    let dmin = lut.domain.min;
    let (lo, hi) = ((s.min(e) - dmin) as usize, (s.max(e) - dmin) as usize);
    vis[hi + 1] == vis[lo]
}

/// Shaded samples: the shade streams are walked in step with the densities. Transparent
/// samples only advance them, in bulk when the next visible sample comes (`pending`), and with
/// `skip` a POLY whose whole value interval is transparent is passed over at once.
struct Shaded<'a> {
    lut: &'a Lut,
    vis: &'a [u32],
    c: Coefficients,
    skip: bool,
    diffuse: Cursor<'a>,
    specular: Cursor<'a>,
    pending: u32,
}

impl RunVisitor for Shaded<'_> {
    #[inline(always)]
    fn sample(&mut self, acc: &mut Accum, v: i32) {
        let e = self.lut.get(v);
        if e[3] > 0.0 {
            self.diffuse.skip(self.pending);
            self.specular.skip(self.pending);
            self.pending = 0;
            let (d, s) = (self.diffuse.next(), self.specular.next());
            let c = self.c;
            acc.add(shade(
                e,
                c.ambient,
                c.diffuse,
                c.specular,
                d as f32 / 255.0,
                s as f32 / 255.0,
            ));
        } else {
            self.pending += 1;
        }
    }
    #[inline(always)]
    fn poly(&mut self, _acc: &mut Accum, s: i32, e: i32, len: i32) -> bool {
        let transparent = self.skip && transparent_poly(self.lut, self.vis, s, e);
        if transparent {
            self.pending += len as u32;
        }
        transparent
    }
}

/// Shaded samples whose factors are computed the first time a ray reaches them visibly, then
/// kept in the run image's slots.
struct LazyShaded<'a> {
    lut: &'a Lut,
    vis: &'a [u32],
    c: Coefficients,
    skip: bool,
    sampler: &'a crate::sampler::Sampler<'a>,
    shader: &'a crate::shading::Shader,
    ray: crate::camera::Ray,
    first: i64,
    slots: &'a [std::sync::atomic::AtomicU16],
    idx: usize,
}

impl RunVisitor for LazyShaded<'_> {
    #[inline(always)]
    fn sample(&mut self, acc: &mut Accum, v: i32) {
        use std::sync::atomic::Ordering::Relaxed;
        let e = self.lut.get(v);
        let k = self.idx;
        self.idx += 1;
        if e[3] <= 0.0 {
            return;
        }
        let Some(slot) = self.slots.get(k) else {
            return;
        };
        let mut f = slot.load(Relaxed);
        if f == crate::runimage::LazyShades::EMPTY {
            let p = self.sampler.position(&self.ray, self.first + k as i64);
            let (d, s) = self.shader.factors(self.sampler.gradient(p));
            let (d, s) = (
                crate::runimage::unit_to_u8(d),
                crate::runimage::unit_to_u8(s),
            );
            f = ((d as u16) << 8) | s as u16;
            slot.store(f, Relaxed);
        }
        let c = self.c;
        acc.add(shade(
            e,
            c.ambient,
            c.diffuse,
            c.specular,
            (f >> 8) as f32 / 255.0,
            (f & 0xff) as f32 / 255.0,
        ));
    }
    #[inline(always)]
    fn poly(&mut self, _acc: &mut Accum, s: i32, e: i32, len: i32) -> bool {
        let transparent = self.skip && transparent_poly(self.lut, self.vis, s, e);
        if transparent {
            self.idx += len as usize;
        }
        transparent
    }
}

#[inline]
fn shaded_pixel(
    r: &RunImage,
    i: usize,
    lut: &Lut,
    vis: &[u32],
    ert: f32,
    c: Coefficients,
    skip: bool,
) -> [f32; 4] {
    let Some(sh) = &r.shade else { return [0.0; 4] };
    let mut v = Shaded {
        lut,
        vis,
        c,
        skip,
        diffuse: Cursor::new(sh.diffuse.get(i), Width::U8),
        specular: Cursor::new(sh.specular.get(i), Width::U8),
        pending: 0,
    };
    walk(r.density.get(i), r.value_width, ert, &mut v)
}

#[cfg(test)]
mod tests {
    use super::Strategy;
    use super::*;
    use crate::camera::Camera;
    use crate::codec::Encoder;
    use crate::compositor::{DirectRenderer, RenderSettings};
    use crate::runimage::{BuildOptions, Smoothing, no_progress};
    use crate::transfer::{LutContext, TransferFunction, Units};
    use crate::volume::Volume;
    use proptest::prelude::{ProptestConfig, prop_assert, proptest};

    fn vol() -> Volume {
        crate::phantom::from_spec("shepp-logan:48", 1 << 24).unwrap()
    }
    fn cam() -> Camera {
        Camera {
            width: 40,
            height: 36,
            azimuth: 25.0,
            elevation: 15.0,
            ..Default::default()
        }
    }
    fn tf(points: &[(f64, f64)]) -> TransferFunction {
        TransferFunction {
            name: String::new(),
            units: Units::Data,
            opacity: points.iter().map(|&(x, a)| [x, a]).collect(),
            color: vec![
                [0.0, 1.0, 0.2, 0.1],
                [128.0, 0.2, 1.0, 0.3],
                [255.0, 0.3, 0.4, 1.0],
            ],
            shading: None,
        }
    }
    fn engine(v: &Volume, threshold: u32, shading: bool) -> Engine {
        let mut settings = RenderSettings::default();
        if shading {
            settings.shading = Some(Default::default());
        }
        let opts = BuildOptions {
            threshold,
            settings,
            shade_threshold: if threshold == 0 { 0.0 } else { 0.1 },
            ..Default::default()
        };
        Engine::new(RunImage::build(v, &cam(), &opts, &no_progress).unwrap())
    }

    /// An engine sharing memory asks before building its exact cache, with everything it
    /// would then hold, and decodes where the others leave no room.
    #[test]
    fn the_exact_cache_asks_the_memory_it_shares() {
        let v = vol();
        let mut e = engine(&v, 3, false);
        let ctx = LutContext::new(&v, e.runs().step_ratio);
        let lut = Lut::new(&tf(&[(0.0, 0.0), (60.0, 0.2), (255.0, 0.9)]), &ctx);
        let runs = e.runs().stats.total_bytes();
        let asked = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let log = asked.clone();
        e.share_memory(Some(std::sync::Arc::new(move |b| {
            log.lock().unwrap().push(b);
            false
        })));
        assert_eq!(e.fitting(Strategy::Exact), Strategy::Decode);
        let err = e.prepare(Strategy::Exact).unwrap_err();
        assert!(matches!(err, Error::MemoryLimit(_)), "{err}");
        assert!(!e.has_exact_cache());
        assert!(asked.lock().unwrap().iter().all(|&b| b > runs), "{asked:?}");
        // Room given: built as alone, and no longer asked once built.
        let (want, _) = e.render(&lut, Strategy::Decode, None).unwrap();
        e.share_memory(Some(std::sync::Arc::new(|_| true)));
        let (got, _) = e.render(&lut, Strategy::Exact, None).unwrap();
        assert!(e.has_exact_cache());
        assert!(got.max_diff(&want) <= 1.0 / 255.0);
        e.share_memory(Some(std::sync::Arc::new(|_| false)));
        assert_eq!(e.fitting(Strategy::Exact), Strategy::Exact);
    }

    #[test]
    fn strategies_agree() {
        let v = vol();
        for shading in [false, true] {
            let mut e0 = engine(&v, 0, shading);
            let ctx = LutContext::new(&v, e0.runs().step_ratio);
            let lut = Lut::new(
                &tf(&[(0.0, 0.0), (40.0, 0.0), (60.0, 0.2), (255.0, 0.9)]),
                &ctx,
            );
            let (dec, _) = e0.render(&lut, Strategy::Decode, None).unwrap();
            e0.attach_samples(&v).unwrap();
            let (smp, _) = e0.render(&lut, Strategy::Samples, None).unwrap();
            // The cache counts the samples as they are held: four bytes each, and shades.
            let samples = e0.runs().stats.samples as usize;
            let held = samples * (4 + if shading { 2 } else { 0 });
            assert!(e0.cache_bytes() >= held, "{} < {held}", e0.cache_bytes());
            let (ex, _) = e0.render(&lut, Strategy::Exact, None).unwrap();
            assert!(
                dec.max_diff(&smp) < 1e-6,
                "samples vs decode {}",
                dec.max_diff(&smp)
            );
            assert!(
                dec.max_diff(&ex) <= 1.0 / 255.0,
                "exact vs decode {}",
                dec.max_diff(&ex)
            );
            let settings = e0.runs().options.settings.clone();
            let direct = DirectRenderer::new(&v, &cam(), &settings)
                .unwrap()
                .render(&lut);
            assert!(
                direct.max_diff(&smp) < 1e-5,
                "direct vs samples {} (shaded {shading})",
                direct.max_diff(&smp)
            );
            let (tab, _) = e0.render(&lut, Strategy::Table, None).unwrap();
            if shading {
                // Shaded runs have no table: the strategy only passes over POLYs that are
                // wholly transparent, which must change nothing.
                assert!(
                    tab.max_diff(&dec) < 1e-6,
                    "shaded table vs decode {}",
                    tab.max_diff(&dec)
                );
            } else {
                assert!(tab.psnr(&dec) > 35.0, "table psnr {}", tab.psnr(&dec));
            }
        }
    }

    #[test]
    fn cursor_skip_matches_next() {
        let d: Vec<i32> = (0..300).map(|i| (i * 37) % 17 + i / 3).collect();
        let mut bytes = Vec::new();
        crate::codec::encode(&d, 2, Width::U8, Encoder::Greedy, &mut bytes);
        let dec = crate::codec::decode(&bytes, Width::U8, (0, 255), 300).unwrap();
        for step in [1u32, 2, 3, 7, 50, 129] {
            let mut c = Cursor::new(&bytes, Width::U8);
            let mut at = 0usize;
            while at + (step as usize) < dec.len() {
                c.skip(step);
                at += step as usize;
                assert_eq!(c.next(), dec[at], "step {step} at {at}");
                at += 1;
            }
        }
    }

    #[test]
    fn lazy_shading_matches_eager() {
        let v = vol();
        let settings = RenderSettings {
            shading: Some(Default::default()),
            ..Default::default()
        };
        let eager = BuildOptions {
            threshold: 2,
            settings: settings.clone(),
            shade_threshold: 0.0,
            ..Default::default()
        };
        let lazy = BuildOptions {
            lazy_shading: true,
            ..eager.clone()
        };
        let mut a = Engine::new(RunImage::build(&v, &cam(), &eager, &no_progress).unwrap());
        a.attach_volume(std::sync::Arc::new(v.clone()));
        let runs = RunImage::build(&v, &cam(), &lazy, &no_progress).unwrap();
        assert!(runs.shade.is_none() && runs.lazy.is_some());
        let mut b = Engine::new(runs);
        let ctx = LutContext::new(&v, a.runs().step_ratio);
        for pts in [
            [(0.0, 0.0), (40.0, 0.0), (60.0, 0.2), (255.0, 0.9)],
            [(0.0, 0.0), (100.0, 0.0), (200.0, 0.5), (255.0, 0.5)],
        ] {
            let lut = Lut::new(&tf(&pts), &ctx);
            let (x, _) = a.render(&lut, Strategy::Exact, None).unwrap();
            assert!(
                b.render(&lut, Strategy::Exact, None).is_err(),
                "needs the volume"
            );
            b.attach_volume(std::sync::Arc::new(v.clone()));
            for _ in 0..2 {
                let (y, _) = b.render(&lut, Strategy::Exact, None).unwrap();
                assert!(x.max_diff(&y) < 1e-6, "{}", x.max_diff(&y));
            }
            // Every strategy shades: the same image from lazily shaded runs as from eager
            // ones (the table's within its own error).
            // (As the CLI keeps them: from the volume.)
            b.attach_samples(&v).unwrap();
            for s in [Strategy::Samples, Strategy::Decode, Strategy::Table] {
                let (want, _) = a.render(&lut, s, None).unwrap();
                let (got, _) = b.render(&lut, s, None).unwrap();
                assert!(want.max_diff(&got) < 1e-6, "{s:?}: {}", want.max_diff(&got));
                let (unlit, _) = a
                    .render(
                        &lut,
                        s,
                        Some(Coefficients {
                            ambient: 1.0,
                            diffuse: 0.0,
                            specular: 0.0,
                        }),
                    )
                    .unwrap();
                assert!(
                    unlit.max_diff(&got) > 0.05,
                    "{s:?}: the image is not shaded"
                );
            }
            b = Engine::new(b.runs().clone());
        }
    }

    #[test]
    fn every_dictionary_budget_matches_decode() {
        let v = vol();
        let mut e = engine(&v, 3, false);
        let ctx = LutContext::new(&v, e.runs().step_ratio);
        let tfs = [
            tf(&[(0.0, 0.0), (40.0, 0.0), (60.0, 0.2), (255.0, 0.9)]),
            tf(&[(0.0, 0.0), (30.0, 0.01), (90.0, 0.05), (255.0, 0.2)]),
            tf(&[(0.0, 0.0), (30.0, 0.01), (100.0, 0.5), (255.0, 1.0)]),
        ];
        let mut lens = Vec::new();
        for budget in [0, 1, 16, 256, usize::MAX] {
            e.set_dictionary_budget(budget);
            for t in &tfs {
                let lut = Lut::new(t, &ctx);
                let (want, _) = e.render(&lut, Strategy::Decode, None).unwrap();
                let (got, _) = e.render(&lut, Strategy::Exact, None).unwrap();
                assert!(got.max_diff(&want) <= 1.0 / 255.0, "budget {budget}");
            }
            assert!(e.distinct_polys().unwrap() <= budget);
            lens.push(e.dictionary_min_len().unwrap());
        }
        // A larger budget admits shorter POLYs; an unlimited one every POLY.
        assert!(lens.windows(2).all(|w| w[0] >= w[1]), "{lens:?}");
        assert_eq!(lens[0], 129);
        assert_eq!(*lens.last().unwrap(), 2);
    }

    /// An opaque TF and a semi-transparent one, as a merge's A and B.
    fn two_luts(ctx: &LutContext) -> (Lut, Lut) {
        (
            Lut::new(
                &tf(&[(0.0, 0.0), (40.0, 0.0), (60.0, 0.2), (255.0, 0.9)]),
                ctx,
            ),
            Lut::new(
                &tf(&[(0.0, 0.0), (30.0, 0.01), (90.0, 0.05), (255.0, 0.2)]),
                ctx,
            ),
        )
    }

    #[test]
    fn a_second_tf_keeps_its_own_composites() {
        let v = vol();
        let mut e = engine(&v, 3, false);
        let ctx = LutContext::new(&v, e.runs().step_ratio);
        let (a, b) = two_luts(&ctx);
        let (want_a, _) = e.render(&a, Strategy::Decode, None).unwrap();
        let (want_b, _) = e.render(&b, Strategy::Decode, None).unwrap();
        let bytes = |e: &Engine| e.cache_bytes();
        e.render(&a, Strategy::Exact, None).unwrap();
        let one = bytes(&e);
        assert!(one > 0);
        for round in 0..4 {
            let (ga, sa) = e.render(&a, Strategy::Exact, None).unwrap();
            let (gb, sb) = e.render_second(&b, Strategy::Exact, None).unwrap();
            assert!(ga.max_diff(&want_a) <= 1.0 / 255.0);
            assert!(gb.max_diff(&want_b) <= 1.0 / 255.0);
            // Neither TF changed since its own last frame: nothing is recomposited, once the
            // two have settled on one stream without the values transparent under both (the
            // first TF's own filtered stream leaves out values the second shows).
            if round > 1 {
                assert_eq!((sa.pixels_recomposited, sb.pixels_recomposited), (0, 0));
            }
        }
        assert!(e.exact_stream().unwrap().filters_made <= 2);
        // The second TF adds its composites, not a second copy of the pieces.
        let two = bytes(&e);
        let cache = e.exact.as_ref().unwrap();
        let [sa, sb] = cache.states_bytes();
        assert!(sa > 0 && sa == sb, "{sa} {sb}");
        assert_eq!(
            two,
            cache.pieces().bytes() + cache.filtered_bytes() + sa + sb
        );
    }

    #[test]
    fn a_second_tf_needs_room_under_the_memory_limit() {
        let v = vol();
        let runs = RunImage::build(&v, &cam(), &BuildOptions::default(), &no_progress).unwrap();
        let ctx = LutContext::new(&v, runs.step_ratio);
        let (a, b) = two_luts(&ctx);
        let engine = |limit: u64| {
            let mut r = runs.clone();
            r.options.max_bytes = limit;
            Engine::new(r)
        };
        // The smallest limit the exact cache accepts leaves no room for a second state.
        let (mut lo, mut hi) = (0u64, 1 << 40);
        while lo + 1 < hi {
            let mid = lo + (hi - lo) / 2;
            if engine(mid).prepare(Strategy::Exact).is_ok() {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        let mut e = engine(hi);
        e.render(&a, Strategy::Exact, None).unwrap();
        let err = e.render_second(&b, Strategy::Exact, None).unwrap_err();
        assert!(err.to_string().contains("memory limit"), "{err}");
        // The first TF's frames go on.
        e.render(&b, Strategy::Exact, None).unwrap();
        // With room for it, the second TF renders.
        let mut e = engine(hi + (8 << 20));
        e.render(&a, Strategy::Exact, None).unwrap();
        e.render_second(&b, Strategy::Exact, None).unwrap();
    }

    #[test]
    fn lossy_runs_stay_close() {
        let v = vol();
        let mut e0 = engine(&v, 0, false);
        let mut e5 = engine(&v, 5, false);
        assert!(e5.runs().stats.density_bytes < e0.runs().stats.density_bytes);
        let ctx = LutContext::new(&v, e0.runs().step_ratio);
        let lut = Lut::new(
            &tf(&[(0.0, 0.0), (40.0, 0.0), (60.0, 0.2), (255.0, 0.9)]),
            &ctx,
        );
        let (a, _) = e0.render(&lut, Strategy::Exact, None).unwrap();
        let (b, _) = e5.render(&lut, Strategy::Exact, None).unwrap();
        assert!(a.psnr(&b) > 25.0, "{}", a.psnr(&b));
        let (c, _) = e5.render(&lut, Strategy::Decode, None).unwrap();
        assert!(b.max_diff(&c) <= 1.0 / 255.0);
    }

    #[test]
    fn knots_and_smoothing_build() {
        let v = vol();
        for (enc, sm) in [
            (Encoder::Knots, Smoothing::None),
            (Encoder::Greedy, Smoothing::Median3),
            (Encoder::Knots, Smoothing::Box3),
        ] {
            let opts = BuildOptions {
                threshold: 3,
                encoder: enc,
                smooth: sm,
                ..Default::default()
            };
            let r = RunImage::build(&v, &cam(), &opts, &no_progress).unwrap();
            r.validate().unwrap();
        }
    }

    #[test]
    fn exact_cache_respects_the_memory_limit() {
        let v = vol();
        let mut runs = RunImage::build(&v, &cam(), &BuildOptions::default(), &no_progress).unwrap();
        runs.options.max_bytes = runs.stats.total_bytes() + 1000;
        let ctx = LutContext::new(&v, runs.step_ratio);
        let lut = Lut::new(&tf(&[(0.0, 0.0), (60.0, 0.2), (255.0, 0.9)]), &ctx);
        let mut e = Engine::new(runs);
        let err = e
            .render(&lut, Strategy::Exact, None)
            .unwrap_err()
            .to_string();
        assert!(err.contains("memory limit"), "{err}");
        assert!(e.render(&lut, Strategy::Decode, None).is_ok());
    }

    #[test]
    fn shaded_exact_follows_edits_and_coefficients() {
        let v = vol();
        for lazy in [false, true] {
            let mut live = engine(&v, 2, true);
            if lazy {
                let opts = BuildOptions {
                    lazy_shading: true,
                    ..live.runs().options.clone()
                };
                live = Engine::new(RunImage::build(&v, &cam(), &opts, &no_progress).unwrap());
                live.attach_volume(std::sync::Arc::new(v.clone()));
            }
            shaded_edits(&v, &mut live);
        }
    }

    fn shaded_edits(v: &Volume, live: &mut Engine) {
        let ctx = LutContext::new(v, live.runs().step_ratio);
        let mut rng = 7u64;
        let mut next = move || {
            rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (rng >> 33) as f64 / (1u64 << 31) as f64
        };
        let mut pts = vec![(0.0, 0.0), (50.0, 0.05), (120.0, 0.3), (255.0, 0.8)];
        for step in 0..24 {
            let i = (next() * 4.0) as usize % 4;
            let lo = if i == 0 { 0.0 } else { pts[i - 1].0 };
            let hi = if i == 3 { 255.0 } else { pts[i + 1].0 };
            pts[i] = (
                lo + (hi - lo) * next(),
                if step % 5 == 0 { 0.0 } else { next() },
            );
            let c = Coefficients {
                ambient: 0.2 + 0.2 * (step / 8) as f32,
                diffuse: 0.7,
                specular: 0.3,
            };
            let lut = Lut::new(&tf(&pts), &ctx);
            let (got, _) = live.render(&lut, Strategy::Exact, Some(c)).unwrap();
            let (want, _) = live.render(&lut, Strategy::Decode, Some(c)).unwrap();
            assert!(
                got.max_diff(&want) <= 1.0 / 255.0,
                "step {step}: {}",
                got.max_diff(&want)
            );
        }
    }

    /// A 16-bit volume of smooth values over 0..3000, for the table's value bins.
    fn vol16() -> Volume {
        let n = 32usize;
        let mut d = Vec::with_capacity(n * n * n);
        for z in 0..n {
            for y in 0..n {
                for x in 0..n {
                    let r = ((x as f64 - 16.0).powi(2) + (y as f64 - 16.0).powi(2)).sqrt();
                    let v = 1500.0 + 1400.0 * (r * 0.4 + z as f64 * 0.15).sin();
                    d.push(v.round() as u16);
                }
            }
        }
        Volume::new([n, n, n], [1.0; 3], crate::volume::Scalars::U16(d)).unwrap()
    }

    /// The table through its two equations, on a hand-made table: a run as long as its
    /// pair's average takes the entry as it is; one twice as long scales it by 2 (eq. 11);
    /// one past the split ratio is split in two halves (eq. 12), each evaluated on its own
    /// (here directly, as their pairs have no entry); a run of two samples is evaluated
    /// directly.
    /// The table stops a ray where decoding does, also inside a run: with a low early
    /// termination opacity and fine steps (long POLYs) its entries would add what lies behind.
    #[test]
    fn the_table_stops_rays_inside_runs() {
        let v = vol();
        let opts = BuildOptions {
            threshold: 8,
            settings: RenderSettings {
                ert: 0.2,
                step: Some(0.25),
                ..Default::default()
            },
            ..Default::default()
        };
        let mut e = Engine::new(RunImage::build(&v, &cam(), &opts, &no_progress).unwrap());
        let ctx = LutContext::new(&v, e.runs().step_ratio);
        let lut = Lut::new(
            &tf(&[(0.0, 0.0), (20.0, 0.0), (60.0, 0.3), (255.0, 0.6)]),
            &ctx,
        );
        let (dec, _) = e.render(&lut, Strategy::Decode, None).unwrap();
        let (tab, _) = e.render(&lut, Strategy::Table, None).unwrap();
        assert!(dec.pixels.iter().filter(|p| p[3] > 0.1).count() > 100);
        // Every ray stops at the same opacity, give or take the table's approximation of
        // the runs before the last.
        assert!(tab.psnr(&dec) > 40.0, "table psnr {}", tab.psnr(&dec));
    }

    #[test]
    fn table_runs_follow_equations_11_and_12() {
        let v = vol();
        let lut = Lut::new(
            &tf(&[(0.0, 0.0), (60.0, 0.05), (255.0, 0.3)]),
            &LutContext::new(&v, 1.0),
        );
        let (s, e) = (40, 200);
        let k = (s * 256 + e) as usize;
        let mut t = Table {
            bins: 256,
            shift_div: 1,
            lavg: vec![0.0; 256 * 256],
            entries: vec![[0.0; 4]; 256 * 256],
            ratio: 3.0,
        };
        t.lavg[k] = 4.0;
        let entry = composite_poly(&lut, s, e, 4);
        t.entries[k] = entry;
        let run = |t: &Table, len: i32| {
            let mut a = Accum::default();
            t.poly(&lut, &mut a, s, e, len, 0);
            a.rgba()
        };
        let close = |a: [f32; 4], b: [f32; 4], what: &str| {
            for c in 0..4 {
                assert!((a[c] - b[c]).abs() < 1e-6, "{what}: {a:?} vs {b:?}");
            }
        };
        close(run(&t, 4), entry, "L = L_avg");
        let a2 = (entry[3] * 2.0).min(1.0);
        let scaled = [0, 1, 2].map(|c| (entry[c] * 2.0).min(a2));
        close(
            run(&t, 8),
            [scaled[0], scaled[1], scaled[2], a2],
            "eq. 11 at L = 2 L_avg",
        );
        let mid = poly_value(s, e, 8, 16);
        let mut want = Accum::default();
        want.add(composite_poly(&lut, s, mid, 8));
        want.add(composite_poly(&lut, mid, e, 8));
        close(run(&t, 16), want.rgba(), "eq. 12 at L = 4 L_avg");
        close(run(&t, 2), composite_poly(&lut, s, e, 2), "a short run");
        // A ratio of 5 keeps L = 4 L_avg in one piece, scaled.
        t.ratio = 5.0;
        let a4 = (entry[3] * 4.0).min(1.0);
        let scaled = [0, 1, 2].map(|c| (entry[c] * 4.0).min(a4));
        close(
            run(&t, 16),
            [scaled[0], scaled[1], scaled[2], a4],
            "no split under ratio 5",
        );
    }

    /// The table's partial updates: after any sequence of local edits, a table engine that
    /// recomputed only the entries the edits reached gives, to the bit, the image of a table
    /// built afresh for the last TF; on 8-bit data and on 16-bit data in value bins. And a
    /// narrow edit recomputes fewer entries than a global change.
    #[test]
    fn table_partial_updates_match_a_fresh_table() {
        for (v, top) in [(vol(), 255.0), (vol16(), 3000.0)] {
            let mut live = engine(&v, 3, false);
            let ctx = LutContext::new(&v, live.runs().step_ratio);
            let mut pts = vec![(0.0, 0.0), (0.3 * top, 0.05), (0.6 * top, 0.4), (top, 0.8)];
            let (_, first) = live
                .render(&Lut::new(&tf(&pts), &ctx), Strategy::Table, None)
                .unwrap();
            let mut rng = 12345u64;
            let mut next = || {
                rng = rng
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (rng >> 33) as f64 / (1u64 << 31) as f64
            };
            for k in 0..10 {
                let i = 1 + (k % 2);
                let (lo, hi) = (pts[i - 1].0, pts[i + 1].0);
                pts[i] = (lo + (hi - lo) * (0.2 + 0.6 * next()), next());
                let lut = Lut::new(&tf(&pts), &ctx);
                let (img, st) = live.render(&lut, Strategy::Table, None).unwrap();
                let mut fresh = engine(&v, 3, false);
                let (want, _) = fresh.render(&lut, Strategy::Table, None).unwrap();
                assert_eq!(img.max_diff(&want), 0.0, "edit {k}, top {top}");
                assert!(
                    st.entries_recomputed < first.entries_recomputed,
                    "edit {k}: {} of {} entries",
                    st.entries_recomputed,
                    first.entries_recomputed
                );
            }
        }
    }

    /// The exact strategy's partial updates do less work than a change of the whole TF: a
    /// narrow edit recomputes a part of the entries and recomposites a part of the pixels.
    #[test]
    fn a_narrow_edit_recomputes_part_of_the_exact_cache() {
        let v = vol();
        let mut e = engine(&v, 2, false);
        let ctx = LutContext::new(&v, e.runs().step_ratio);
        let pts = [
            (0.0, 0.0),
            (50.0, 0.05),
            (120.0, 0.3),
            (200.0, 0.35),
            (255.0, 0.8),
        ];
        e.render(&Lut::new(&tf(&pts), &ctx), Strategy::Exact, None)
            .unwrap();
        let mut global = pts;
        for p in &mut global {
            p.1 *= 0.9;
        }
        let (_, all) = e
            .render(&Lut::new(&tf(&global), &ctx), Strategy::Exact, None)
            .unwrap();
        let mut narrow = global;
        narrow[3].1 = 0.5;
        let (img, part) = e
            .render(&Lut::new(&tf(&narrow), &ctx), Strategy::Exact, None)
            .unwrap();
        let pixels = e.runs().pixel_count();
        assert!(all.entries_recomputed > 0 && all.pixels_recomposited > 0);
        assert!(
            part.entries_recomputed < all.entries_recomputed,
            "{} of {} entries",
            part.entries_recomputed,
            all.entries_recomputed
        );
        assert!(
            part.pixels_recomposited < all.pixels_recomposited.min(pixels),
            "{} of {} pixels",
            part.pixels_recomposited,
            all.pixels_recomposited
        );
        let (want, _) = e
            .render(&Lut::new(&tf(&narrow), &ctx), Strategy::Decode, None)
            .unwrap();
        assert!(img.max_diff(&want) <= 1.0 / 255.0);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(12))]
        #[test]
        fn partial_updates_match_scratch(edits in proptest::collection::vec((0usize..4, 0.0f64..255.0, 0.0f64..1.0), 1..8)) {
            let v = vol();
            let mut live = engine(&v, 2, false);
            let ctx = LutContext::new(&v, live.runs().step_ratio);
            let mut pts = vec![(0.0, 0.0), (50.0, 0.05), (120.0, 0.3), (255.0, 0.8)];
            live.render(&Lut::new(&tf(&pts), &ctx), Strategy::Exact, None).unwrap();
            for (i, x, a) in edits {
                // Move one control point within its neighbours: a local edit.
                let lo = if i == 0 { 0.0 } else { pts[i - 1].0 };
                let hi = if i == 3 { 255.0 } else { pts[i + 1].0 };
                pts[i] = (lo + (hi - lo) * x / 255.0, a);
                let lut = Lut::new(&tf(&pts), &ctx);
                let (img, _) = live.render(&lut, Strategy::Exact, None).unwrap();
                let mut scratch = engine(&v, 2, false);
                let (want, _) = scratch.render(&lut, Strategy::Decode, None).unwrap();
                prop_assert!(img.max_diff(&want) <= 1.0 / 255.0, "diff {}", img.max_diff(&want));
            }
        }
    }
}
