//! The `exact` strategy's cache: every ray flattened into pieces whose composites are
//! looked up, and per-ray chunk composites that survive TF edits that miss them.
//!
//! A piece is either one sample (its id is the value's LUT index) or a POLY from the
//! dictionary of distinct (start, end, length) runs (ids from the domain length on). The
//! dictionary's composites are recomputed for each TF; the LUT is the TF itself.
//!
//! What makes this fast is memory, not arithmetic: a piece whose entry is not in a core's L1
//! cache costs more than compositing a few samples whose entries are, and every entry is also
//! recomputed, sample by sample, when the TF changes over its values. So only POLYs of at
//! least [`Pieces::min_len`] samples get a dictionary entry, the shortest length for which the
//! distinct runs fit the small [`DICTIONARY_BUDGET`]; shorter POLYs are expanded into their
//! samples when the cache is built. With a small dictionary the ids fit in 16 bits, which
//! halves the stream a frame reads.
//!
//! Noisy data leaves most of a ray as single samples. Adjacent pieces that recur across the
//! image become pairs (the `pairs` module), composited from their two children when the
//! entries are recomputed, so a frame walks fewer pieces: on the CT head about 8% fewer, on
//! the bonsai about 20%. Only a few thousand are kept, so the entries a frame reads most stay
//! in a core's L1 cache.
//!
//! Each ray's pieces are grouped in chunks of [`CHUNK`], each with a 64-bin mask of the values
//! its pieces cover. A TF edit recomputes only the chunks whose masks meet the changed value
//! range, chunks outside the TF's visible bins are skipped unread, and pixels whose whole ray
//! misses the change keep their colour. Pieces are composited in transmittance form
//! (`[r, g, b, 1 − α]`), so the loop-carried work per piece is one multiply and a shuffle,
//! and a chunk runs as four independent chains; a ray's last chunk runs them over its own
//! pieces only. Unshaded rays are padded to whole chunks with a transparent piece and start
//! on cache lines, so every chunk reads one line, which is prefetched well ahead of the chunk
//! being composited, and the last chunk's chains may run into the pad unchecked. Shaded
//! pieces' shade bytes are a second stream, prefetched the same way.
//!
//! Pieces whose values are all exactly transparent under the TF still fill visible chunks:
//! air and values just under the TF's first visible one, mixed with visible ones, and in
//! shaded caches every such sample is a piece of its own. Once a frame's set of transparent
//! values is the same as the frame before's, the cache makes a second stream without those
//! pieces ([`Filtered`]) and walks it while they stay transparent: on the CT head 30% fewer
//! pieces a frame, on the shaded bonsai 60% fewer.
//!
//! A second TF rendered in turn with the first (the merge mode) keeps its own entries and
//! chunk composites over the same pieces.
//!
//! Shaded run images keep every sample as a piece (a POLY's shade varies along it), lit from
//! its stored (diffuse, specular) bytes; lazily shaded ones shade a chunk's samples from the
//! volume the first time the chunk is composited. The chunk cache then works as unshaded.
//!
//! The modules follow a frame's data: `pieces` builds the flattened rays (the dictionary,
//! the id streams with their chunk masks, the filtered copies), `pairs` the recurring pairs;
//! this module keeps the per-TF state ([`ExactCache`]: entries, chunk composites, each ray's
//! reach) and recomputes the entries; `frame` walks the pixels and their chunks, `classify`
//! turns a piece id into colour and transmittance (entries, or lit samples when shaded) and
//! `composite` composites the pieces of a chunk and finds where a ray ends.

use crate::codec::{PolyIter, Run, Runs};
use crate::compositor::Accum;
use crate::engine::{Coefficients, FrameStats};
use crate::error::{Error, Result};
use crate::image::Image;
use crate::runimage::RunImage;
use crate::transfer::Lut;
use glam::Vec4;
use rayon::prelude::*;
use rustc_hash::FxHashMap;

mod classify;
mod composite;
mod frame;
mod pairs;
mod pieces;

pub(crate) use classify::LazyShading;
use classify::*;
use composite::*;
use frame::*;
use pairs::{Lookup, Pairs};
use pieces::*;

/// Blocks of rows a filtered stream is made in, so that making it can stop between them.
const FILTER_BLOCKS: usize = 64;

/// Pieces per cached chunk of a ray.
pub const CHUNK: usize = 32;

/// Dictionary entries kept by default. Measured on the CT head, the bonsai and neghip, any
/// budget from 1024 to 8192 renders TF changes 10–25% faster than 32768: the few thousand
/// longest POLYs save most of the pieces, and the entries stay near the LUT in a core's
/// caches and are cheap to recompute. With a domain of up to 61439 values the ids (the LUT,
/// the dictionary and the pad) fit in 16 bits; pairs take what is left of them, if any.
pub const DICTIONARY_BUDGET: usize = 4096;

const BINS: u32 = 64;

/// The value bins `lo..=hi` touches, as a mask.
#[inline(always)]
fn bin_mask(dmin: i32, dlen: u32, lo: i32, hi: i32) -> u64 {
    let b = |v: i32| (((v - dmin) as u64 * BINS as u64) / dlen as u64).min(BINS as u64 - 1);
    let (a, z) = (b(lo), b(hi));
    let upto = if z == 63 {
        u64::MAX
    } else {
        (1u64 << (z + 1)) - 1
    };
    upto & !((1u64 << a) - 1)
}

/// The bins holding a value with some opacity under `lut`: a chunk whose mask misses them is
/// transparent and need not even be looked at.
fn visible_bins(lut: &Lut, dmin: i32, dlen: u32) -> u64 {
    let mut m = 0u64;
    for (k, e) in lut.entries.iter().enumerate() {
        if e[3] > 0.0 {
            let v = dmin + k as i32;
            m |= bin_mask(dmin, dlen, v, v);
        }
    }
    m
}

/// What the cache keeps between frames.
struct State {
    lut: Lut,
    coefficients: Option<Coefficients>,
    /// The early-termination opacity the reaches were found with: a ray that stopped at one
    /// may need to go on under a higher one, which its chunk masks cannot tell.
    ert: f32,
    /// The LUT, then the composite of each dictionary POLY under it, as premultiplied
    /// colour and transmittance (`1 − α`), so compositing a piece needs no subtraction. With
    /// 16-bit ids it is 65536 long, and indexing it by an id needs no bounds check.
    entries: Vec<Vec4>,
    /// Composite of each ray chunk under `lut` in transmittance form; NaN transmittance =
    /// to be computed.
    chunks: Vec<Vec4>,
    /// Per pixel: how far its chunk composites were kept up to date.
    reach: Vec<Reach>,
    image: Image,
    /// The stream the chunks and reaches are of: 0 the full one, else a filtered one's key.
    stream: u32,
    /// The values transparent under `lut` (see [`zero_values`]).
    zero: Vec<u64>,
}

/// A copy of the stream without the pieces whose values are all transparent under the TFs
/// since it was made: noisy data leaves single samples of air and of values just under the
/// TF's first visible one in chunks that are visible, and shaded caches have nothing but
/// single samples. Leaving them out changes no pixel by more than rounding (a transparent
/// piece composites as the identity) and is valid while they stay transparent.
///
/// A filtered stream is made when a frame's zero set is the same as the frame before's (so
/// that dragging the TF's first visible point makes none), and kept when it has at least a
/// tenth fewer chunks meeting the frame's visible bins than the stream it would replace
/// ([`FILTER_GAIN`]). It is walked while its values stay transparent, and made again when the
/// zero set settles on more values. In the merge mode (two TFs in turn), a new one leaves out
/// only values transparent under both.
/// A lazily shaded cache's copy carries the shades of its pieces, shading those not shaded
/// yet when it is made, and is walked as an eagerly shaded one: its lazy shades are found by
/// a piece's place in the full stream.
struct Filtered {
    /// The values left out.
    zero: Vec<u64>,
    stream: Stream,
    key: u32,
}

/// The fraction of a frame's visible chunks a new filtered stream must save.
const FILTER_GAIN: f64 = 0.1;

/// Bit `v` set for each LUT index whose entry is exactly transparent (every lane zero).
fn zero_values(lut: &Lut) -> Vec<u64> {
    let mut z = vec![0u64; lut.entries.len().div_ceil(64)];
    for (v, e) in lut.entries.iter().enumerate() {
        if e.iter().all(|&x| x == 0.0) {
            z[v / 64] |= 1 << (v % 64);
        }
    }
    z
}

/// Whether every value of `a` is in `b`.
fn subset(a: &[u64], b: &[u64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x & !y == 0)
}

/// How far a ray's cached chunk composites are current. A ray that ended early left the
/// chunks behind the one that ended it as they were; rather than walk them to mark the
/// changed ones stale, the ray remembers where it stopped and which bins have changed since
/// for the chunks from there on. Only a later frame in which the ray reaches them looks.
#[derive(Clone, Copy)]
struct Reach {
    /// Bins that may have made chunks from `from` on stale, besides a frame's own change.
    pending: u64,
    /// One past the chunk where the ray last ended: chunks before it are stale only where a
    /// frame's change meets them.
    from: u32,
    /// Where in that chunk the ray ended (the piece), at most [`CHUNK`].
    at: u8,
    /// The ray's first visible chunk (at most 255) in the last frame that composited it:
    /// where it likely starts in the next, which is prefetched.
    first: u8,
}

impl Reach {
    /// Nothing behind: the whole ray is current.
    const WHOLE: Reach = Reach {
        pending: 0,
        from: u32::MAX,
        at: 0,
        first: 0,
    };

    /// The reach of a ray that ended at chunk `end - 1` in a frame that changed `changed`.
    /// Chunks from `end` on were not reached and carry the change. When the stop moved back,
    /// the chunks behind the old stop that meet the old `pending` are marked stale instead of
    /// carrying it, so that `pending` does not grow with every move of the stop and recompute
    /// chunks that have not changed since.
    fn stopped(
        self,
        (end, at): (usize, usize),
        changed: u64,
        (chunks, masks): (&mut [Vec4], &[u64]),
    ) -> Reach {
        let from = self.from as usize;
        let pending = if end < from && self.pending != 0 {
            let at = from.min(chunks.len());
            for (c, &m) in chunks[at..].iter_mut().zip(&masks[at..]) {
                if m & self.pending != 0 {
                    c.w = f32::NAN;
                }
            }
            changed
        } else {
            changed | self.pending
        };
        Reach {
            pending,
            from: end as u32,
            at: at.min(CHUNK) as u8,
            first: self.first,
        }
    }
}

/// The stream the exact strategy's last frame walked.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StreamInfo {
    /// Its pieces, pads included.
    pub pieces: usize,
    /// Whether it leaves out the pieces whose values are all transparent under the TF.
    pub filtered: bool,
    /// How many such streams the cache has made.
    pub filters_made: u32,
    /// How many it has made and then dropped for leaving out too little.
    pub filters_rejected: u32,
}

/// Bounds of one stream's sizes, from a run image's counts.
struct StreamBound {
    /// Ids, shades, chunk masks and per-pixel arrays.
    bytes: u64,
    polys: u64,
    dictionary: u64,
    /// Piece ids before pairs.
    slots: u64,
    /// Bytes of a piece's shade.
    shade: u64,
    chunks: u64,
}

/// The exact strategy's cache for one run image.
pub(crate) struct ExactCache {
    pieces: Pieces,
    state: Option<State>,
    /// A second TF's composites, kept while the first's are in use (see
    /// [`ExactCache::swap_states`]).
    spare: Option<State>,
    /// Lazily shaded caches: per chunk, whether its samples' shades are in the slots.
    lazy_done: Option<Vec<std::sync::atomic::AtomicBool>>,
    /// Bytes the memory limit leaves once the cache is built: a second TF's state must fit.
    room: u64,
    filtered: Option<Filtered>,
    /// Whether filtered streams fit the memory limit.
    filterable: bool,
    /// The last zero sets a filtered stream was considered for and not made: two, for the
    /// merge mode's two TFs, which would otherwise each find the other's in turn and make
    /// (and reject) a stream every frame.
    rejected: Vec<Vec<u64>>,
    /// Filtered streams made so far: the next one's key.
    filters_made: u32,
    filters_rejected: u32,
    /// Filtered streams are made by [`ExactCache::idle`], not inside frames.
    pub(crate) defer: bool,
    /// Deferred: the filtered stream the last frame would have made.
    wanted: Option<Wanted>,
}

/// A filtered stream a frame would have made (see [`ExactCache::idle`]).
struct Wanted {
    target: Vec<u64>,
    visible: u64,
    w: usize,
    /// The filtered stream that served the frame, if one did.
    keep: u32,
}

impl ExactCache {
    /// What the cache could need for `runs`, and what their memory limit leaves for it.
    pub(crate) fn need_and_free(runs: &RunImage, budget: usize) -> (u64, u64) {
        (
            Self::bound(runs, budget),
            runs.options
                .max_bytes
                .saturating_sub(runs.stats.total_bytes()),
        )
    }

    /// Builds the cache; [`Error::Cancelled`] if `stop()` says to give up first.
    pub(crate) fn build(
        runs: &RunImage,
        budget: usize,
        stop: &(dyn Fn() -> bool + Sync),
    ) -> Result<Self> {
        // The cache, like the run image, stays within the build's memory limit.
        let (need, free) = Self::need_and_free(runs, budget);
        if need > free {
            return Err(Error::MemoryLimit(format!(
                "the exact cache could need {} MiB, over the {} MiB left by the memory limit \
                 (the decode strategy needs none)",
                need >> 20,
                free >> 20
            )));
        }
        // Filtered streams only if they fit beside everything else.
        let filter = Self::filter_bound(runs, budget);
        let filterable = need + filter <= free;
        Ok(ExactCache {
            pieces: Pieces::build(runs, budget, stop)?,
            state: None,
            spare: None,
            lazy_done: None,
            room: free - need - if filterable { filter } else { 0 },
            filtered: None,
            filterable,
            rejected: Vec::new(),
            filters_made: 0,
            filters_rejected: 0,
            defer: false,
            wanted: None,
        })
    }

    /// Bounds of a stream's sizes (see [`ExactCache::bound`]).
    fn stream_bound(runs: &RunImage, budget: usize) -> StreamBound {
        let samples = runs.stats.samples;
        let pixels = runs.pixel_count() as u64;
        let polys = samples.min(runs.stats.density_bytes) / 2;
        let shaded = runs.shade.is_some() || runs.lazy.is_some();
        // Shaded caches have no dictionary (as in `Pieces::build`).
        let budget = if shaded { 0 } else { budget };
        let dictionary = (budget as u64).min(polys);
        let slots = runs.domain.len() as u64 + dictionary + u64::from(!shaded);
        let id = if slots <= 1 << 16 { 2 } else { 4 };
        let shade = if runs.shade.is_some() { 2 } else { 0 };
        // Unshaded rays pad their last chunk; the ids start on a cache line.
        let pieces = samples
            + if shaded {
                0
            } else {
                pixels * (CHUNK as u64 - 1) + 64
            };
        let chunks = pieces / CHUNK as u64 + pixels;
        StreamBound {
            // Per pixel: offsets, masks and chunk offsets, and its last chunk's length; per
            // row, its span.
            bytes: pieces * id
                + samples * shade
                + chunks * 8
                + pixels * 25
                + runs.height as u64 * 8,
            polys,
            dictionary,
            slots,
            shade,
            chunks,
        }
    }

    /// An upper bound of the bytes filtered streams add: one kept while the next is made, in
    /// rows and then joined; each id's flag; the zero sets.
    pub(crate) fn filter_bound(runs: &RunImage, budget: usize) -> u64 {
        let b = Self::stream_bound(runs, budget);
        // A lazily shaded cache's filtered copy has its own shades.
        let lazy = if runs.lazy.is_some() {
            runs.stats.samples * 2
        } else {
            0
        };
        3 * (b.bytes + lazy)
            + b.slots
            + pairs::MAX_PAIRS as u64
            + 3 * (runs.domain.len() as u64 / 8 + 8)
    }

    /// An upper bound of the bytes the cache takes while it is built and after, with one
    /// TF's state. Both encoders' POLYs hold at least two samples and take at least two bytes
    /// of the stream, and a ray has no more pieces than samples.
    fn bound(runs: &RunImage, budget: usize) -> u64 {
        let samples = runs.stats.samples;
        let pixels = runs.pixel_count() as u64;
        let shaded = runs.shade.is_some() || runs.lazy.is_some();
        let budget = if shaded { 0 } else { budget };
        let StreamBound {
            bytes: pieces_bytes,
            polys,
            dictionary,
            slots,
            shade,
            chunks,
        } = Self::stream_bound(runs, budget);
        // First pass, kept until the pieces are assembled: each POLY's key (see
        // `Pieces::build`).
        let keys = if budget == 0 { 0 } else { polys * 12 };
        // The dictionary's merge: each POLY's place in its row's order and its remap, and
        // the distinct POLYs, hashed.
        let merge = polys * 8 + dictionary * 48;
        // What is kept: ids, shades, chunk masks, per-pixel offsets and masks; the
        // dictionary and its samples; one TF's state; lazily shaded chunks' flags; a shaded
        // frame's lit LUT.
        let kept = pieces_bytes
            + dictionary * 12
            + samples.min(dictionary * 128) * 4
            + Self::state_bytes(runs.domain.len() as u64, slots, chunks, pixels)
            + chunks
            + if shaded {
                runs.domain.len() as u64 * 32
            } else {
                0
            };
        // Assembly holds the remaps and every row's copy of the pieces beside the final ones.
        let assembly = polys * 4 + pieces_bytes;
        // Assembly: each piece id's mask (with room for the pad and the pairs); each thread's
        // copy of the ray it assembles and of its shades.
        let longest = runs
            .segments
            .iter()
            .map(|s| s.count as u64)
            .max()
            .unwrap_or(0);
        let threads = rayon::current_num_threads() as u64;
        let scratch = (slots + 1 + pairs::MAX_PAIRS as u64) * 8 + longest * (4 + shade) * threads;
        // Pairing: the sampled rows' ids and their rays' lengths, the ids' value intervals, the
        // counted pairs and the lookup.
        let pairing = if pairs_possible(shaded, budget, runs.domain.len() as u64) {
            let w = runs.width as usize;
            let rows = pairs::sampled_rows(runs.height as usize);
            let sampled: u64 = rows
                .map(|y| {
                    runs.segments[y * w..(y + 1) * w]
                        .iter()
                        .map(|s| s.count as u64 + 1)
                        .sum::<u64>()
                })
                .sum();
            sampled * 4 + slots * 8 + pairs::bound(sampled)
        } else {
            0
        };
        keys + merge.max(assembly) + kept + scratch + pairing
    }

    /// Bytes of one TF's state: its LUT, entries, chunk composites, image and reaches.
    fn state_bytes(domain: u64, slots: u64, chunks: u64, pixels: u64) -> u64 {
        (domain + slots.max(1 << 16) + chunks + pixels) * 16
            + pixels * std::mem::size_of::<Reach>() as u64
    }

    pub(crate) fn pieces(&self) -> &Pieces {
        &self.pieces
    }

    /// What the last frame walked.
    pub(crate) fn stream_info(&self) -> StreamInfo {
        let (pieces, filtered) = match (&self.state, &self.filtered) {
            (Some(s), Some(f)) if s.stream == f.key => (f.stream.len(), true),
            _ => (self.pieces.stream.len(), false),
        };
        StreamInfo {
            pieces,
            filtered,
            filters_made: self.filters_made,
            filters_rejected: self.filters_rejected,
        }
    }

    /// The key of the stream a frame whose zero set is `zero` walks (0 for the full one),
    /// made first when it is time (see [`Filtered`]). `visible` are the frame's visible bins;
    /// the rays are rows of `w`.
    fn choose_stream(
        &mut self,
        zero: &[u64],
        visible: u64,
        w: usize,
        lazy: Option<&LazyShading<'_>>,
    ) -> u32 {
        if !self.filterable {
            return 0;
        }
        // Deferred, the stream is made when frames pause, by when the set has settled.
        let settled = self.defer || self.state.as_ref().is_none_or(|s| s.zero == zero);
        let merge = self.spare.is_some();
        let current = self
            .filtered
            .as_ref()
            .filter(|f| subset(&f.zero, zero))
            .map(|f| (f.key, f.zero == zero));
        self.wanted = None;
        let target = match (current, &self.filtered) {
            (Some((key, same)), _) if merge || !settled || same => return key,
            _ if !settled => return 0,
            (None, Some(f)) if merge => f.zero.iter().zip(zero).map(|(a, b)| a & b).collect(),
            _ => zero.to_vec(),
        };
        let keep = current.map_or(0, |c| c.0);
        if self.rejected.contains(&target) || target.iter().all(|&z| z == 0) {
            return keep;
        }
        // A filtered stream that no longer holds cannot serve this frame: its memory goes
        // before the next is made.
        if current.is_none() {
            self.filtered = None;
        }
        let want = Wanted {
            target,
            visible,
            w,
            keep,
        };
        if self.defer {
            self.wanted = Some(want);
            return keep;
        }
        self.make_filter(&want, lazy, &|| false).unwrap_or(keep)
    }

    /// Makes the filtered stream `want` asks for, unless `stop` says to give up (checked
    /// between blocks of rows); returns the key of the stream to walk, `None` if stopped.
    fn make_filter(
        &mut self,
        want: &Wanted,
        lazy: Option<&LazyShading<'_>>,
        stop: &dyn Fn() -> bool,
    ) -> Option<u32> {
        let &Wanted {
            ref target,
            visible,
            w,
            keep,
        } = want;
        // A lazily shaded copy shades as it goes: not without the volume.
        if self.pieces.lazy && lazy.is_none() {
            return Some(keep);
        }
        // The chunks a frame would composite from the stream that serves it now.
        let now = match &self.filtered {
            Some(f) if keep != 0 => f.stream.visible_chunks(visible),
            _ => self.pieces.stream.visible_chunks(visible),
        };
        let drop = self.pieces.transparent_ids(target);
        let stream = self.pieces.filter(&drop, w, lazy, stop)?;
        if (stream.visible_chunks(visible) as f64) > (1.0 - FILTER_GAIN) * now as f64 || now == 0 {
            self.filters_rejected += 1;
            if self.rejected.len() >= 2 {
                self.rejected.remove(0);
            }
            self.rejected.push(target.clone());
            return Some(keep);
        }
        self.filters_made += 1;
        self.rejected.clear();
        self.filtered = Some(Filtered {
            zero: target.clone(),
            stream,
            key: self.filters_made,
        });
        Some(self.filters_made)
    }

    /// Whether [`ExactCache::idle`] has work: deferred, the last frame asked for a filtered
    /// stream.
    pub(crate) fn has_idle_work(&self) -> bool {
        self.wanted.is_some()
    }

    /// Makes the filtered stream the last frame asked for (deferred), unless `stop` says to
    /// give up; the next frame walks it. Returns whether work is left.
    pub(crate) fn idle(&mut self, lazy: Option<&LazyShading<'_>>, stop: &dyn Fn() -> bool) -> bool {
        let Some(want) = self.wanted.take() else {
            return false;
        };
        let stopped = self.make_filter(&want, lazy, stop).is_none();
        if stopped {
            self.wanted = Some(want);
        }
        stopped
    }

    /// The last frame rendered.
    pub(crate) fn image(&self) -> Option<&Image> {
        self.state.as_ref().map(|s| &s.image)
    }

    /// Forgets the cached frames and composites.
    pub(crate) fn invalidate(&mut self) {
        self.state = None;
        self.spare = None;
    }

    /// Puts the composites of the other of two TFs in use: two TFs rendered in turn (the merge
    /// mode) each keep their own composites over the one set of pieces.
    pub(crate) fn swap_states(&mut self) {
        std::mem::swap(&mut self.state, &mut self.spare);
    }

    pub(crate) fn bytes(&self) -> usize {
        let [a, b] = self.states_bytes();
        self.pieces.bytes() + a + b + self.filtered_bytes()
    }

    /// Bytes of the TF state in use and of the spare one.
    pub(crate) fn states_bytes(&self) -> [usize; 2] {
        [&self.state, &self.spare].map(|s| {
            s.as_ref().map_or(0, |s| {
                (s.entries.len() + s.chunks.len()) * 16
                    + s.image.pixels.len() * 16
                    + s.reach.len() * std::mem::size_of::<Reach>()
                    + s.zero.len() * 8
            })
        })
    }

    /// Bytes of the filtered stream, if there is one.
    pub(crate) fn filtered_bytes(&self) -> usize {
        self.filtered
            .as_ref()
            .map_or(0, |f| f.stream.bytes() + f.zero.len() * 8)
    }

    /// Renders under `lut`; shaded caches need the shading coefficients, lazily shaded ones
    /// also `lazy`. The image is the cache's own, updated in place.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn render(
        &mut self,
        lut: &Lut,
        coefficients: Option<Coefficients>,
        lazy: Option<&LazyShading<'_>>,
        (w, h): (u32, u32),
        ert: f32,
        stats: &mut FrameStats,
    ) -> Result<&Image> {
        let p = &self.pieces;
        let start = std::time::Instant::now();
        let dlen = p.dlen as usize;
        if lut.entries.len() != dlen || w as usize * h as usize + 1 != p.stream.offsets.len() {
            return Err(Error::Invalid(
                "transfer function or image size does not match the exact cache".into(),
            ));
        }
        let shaded = p.stream.shades.is_some() || p.lazy;
        let coef = match (shaded, coefficients) {
            (true, None) => {
                return Err(Error::Invalid(
                    "a shaded run image needs shading coefficients".into(),
                ));
            }
            (true, Some(c)) => Some(c),
            (false, _) => None,
        };
        let lazy = match (p.lazy, lazy) {
            (true, None) => {
                return Err(Error::Invalid(
                    "lazy shading needs the volume (attach_volume)".into(),
                ));
            }
            // The slots must be laid out as the pieces: checked in full on a state's first
            // frame, by length after that (a 2 MB comparison per frame at 512²).
            (true, Some(l)) => match &l.runs.lazy {
                Some(slots)
                    if slots.offsets.len() == p.stream.offsets.len()
                        && (self.state.is_some() || slots.offsets == p.stream.offsets) =>
                {
                    Some((l, slots))
                }
                _ => {
                    return Err(Error::Invalid(
                        "lazy shades do not match the exact cache".into(),
                    ));
                }
            },
            (false, _) => None,
        };
        // New coefficients change every shaded composite, a new ert where rays stop: start
        // afresh.
        if self
            .state
            .as_ref()
            .is_some_and(|s| s.coefficients != coef || s.ert != ert)
        {
            self.state = None;
        }
        let zero = zero_values(lut);
        let visible = visible_bins(lut, p.dmin, p.dlen);
        let key = self.choose_stream(&zero, visible, w as usize, lazy.map(|l| l.0));
        // Chunk composites and reaches belong to one stream.
        if self.state.as_ref().is_some_and(|s| s.stream != key) {
            self.state = None;
        }
        let p = &self.pieces;
        let st = match &self.filtered {
            Some(f) if f.key == key => &f.stream,
            _ => &p.stream,
        };
        if self.state.is_none() && self.spare.is_some() {
            // A second TF's state (the merge mode) must fit in what the limit left.
            let need = Self::state_bytes(
                p.dlen as u64,
                entry_slots(p) as u64,
                st.chunk_count() as u64,
                (w * h) as u64,
            );
            if need > self.room {
                return Err(Error::MemoryLimit(format!(
                    "a second transfer function's composites need {} MiB, over the {} MiB \
                     the memory limit leaves",
                    need >> 20,
                    self.room >> 20
                )));
            }
        }
        let mut state = self.state.take().unwrap_or_else(|| State {
            coefficients: coef,
            ert,
            lut: Lut {
                domain: lut.domain,
                entries: vec![[f32::NAN; 4]; dlen],
            },
            entries: vec![Vec4::W; entry_slots(p)],
            chunks: vec![Vec4::splat(f32::NAN); st.chunk_count()],
            reach: vec![Reach::WHOLE; w as usize * h as usize],
            image: Image::new(w, h),
            stream: key,
            zero: Vec::new(),
        });
        // In place: the zero set is compared with the next frame's.
        state.zero.clone_from(&zero);
        let fresh = state.lut.entries.first().is_some_and(|e| e[0].is_nan());
        let Some((lo, hi)) = state.lut.changed_range(lut) else {
            return Ok(&self.state.insert(state).image);
        };
        let (lo, hi) = if fresh {
            (lut.domain.min, lut.domain.max)
        } else {
            (lo, hi)
        };
        // Entries: single samples are the LUT; POLYs whose value interval meets the change.
        for (o, e) in state.entries.iter_mut().zip(&lut.entries) {
            *o = entry(*e);
        }
        let recomputed = std::sync::atomic::AtomicUsize::new(0);
        // Blocks of the dictionary in parallel, each with where its samples start.
        const BLOCK: usize = 1024;
        let mut starts = Vec::with_capacity(p.polys.len() / BLOCK + 1);
        let mut at = 0usize;
        for b in p.polys.chunks(BLOCK) {
            starts.push(at);
            at += b.iter().map(|q| q.len as usize).sum::<usize>();
        }
        state.entries[dlen..]
            .par_chunks_mut(BLOCK)
            .zip(p.polys.par_chunks(BLOCK))
            .zip(starts.into_par_iter())
            .for_each(|((out, polys), mut at)| {
                let mut n = 0;
                for (o, q) in out.iter_mut().zip(polys) {
                    let vals = p.poly_values.get(at..at + q.len as usize).unwrap_or(&[]);
                    at += q.len as usize;
                    if q.start.min(q.end) <= hi && q.start.max(q.end) >= lo {
                        let mut a = Accum::default();
                        for &v in vals {
                            a.add(lut.entries[v as usize]);
                            // 1 − t rounds to 1: t ≤ 2^-25, and what is left of the
                            // POLY changes its composite by less than that.
                            if a.alpha() >= 1.0 {
                                break;
                            }
                        }
                        *o = entry(a.rgba());
                        n += 1;
                    }
                }
                recomputed.fetch_add(n, std::sync::atomic::Ordering::Relaxed);
            });
        // Pairs in id order, after their children: a few thousand, too few to share out.
        let pairs = &p.pairs;
        let mut n = recomputed.into_inner();
        for (k, (c, &(a, b))) in pairs.children.iter().zip(&pairs.spans).enumerate() {
            if a <= hi && b >= lo {
                let (x, y) = (c[0] as usize, c[1] as usize);
                if let (Some(&e0), Some(&e1)) = (state.entries.get(x), state.entries.get(y)) {
                    let mut t = TAccum::new();
                    t.add(e0);
                    t.add(e1);
                    if let Some(o) = state.entries.get_mut(pairs.first as usize + k) {
                        *o = flush(t.piece(), ENTRY_FLOOR);
                    }
                    n += 1;
                }
            }
        }
        stats.entries_recomputed = n;
        stats.entries_seconds = start.elapsed().as_secs_f64();
        let changed = if fresh {
            u64::MAX
        } else {
            bin_mask(p.dmin, p.dlen, lo, hi)
        };
        let bins = Bins { changed, visible };
        let entries = std::mem::take(&mut state.entries);
        let count = match (&st.ids, &st.shades, coef) {
            (ids, None, Some(c)) if lazy.is_some() => {
                let Some((l, slots)) = lazy else {
                    return Err(Error::Invalid("no lazy shades".into()));
                };
                let done = self.lazy_done.get_or_insert_with(|| {
                    (0..p.stream.chunk_count())
                        .map(|_| std::sync::atomic::AtomicBool::new(false))
                        .collect()
                });
                let lit = LazyLit {
                    lit: Lit::new(&lut.entries, &[], c),
                    slots: &slots.slots,
                    ctx: l,
                    done,
                };
                match ids {
                    Ids::U16(ids) => composite_rows(p, st, ids, &mut state, &lit, ert, bins),
                    Ids::U32(ids) => composite_rows(p, st, ids, &mut state, &lit, ert, bins),
                }
            }
            (Ids::U16(ids), None, _) => {
                let Ok(table) = <&[Vec4; 1 << 16]>::try_from(&entries[..]) else {
                    return Err(Error::Invalid(
                        "exact cache entries are misallocated".into(),
                    ));
                };
                composite_rows(p, st, ids, &mut state, &Plain16(table), ert, bins)
            }
            (Ids::U32(ids), None, _) => {
                composite_rows(p, st, ids, &mut state, &Plain32(&entries), ert, bins)
            }
            (ids, Some(shades), Some(c)) => {
                let lit = Lit::new(&lut.entries, shades, c);
                match ids {
                    Ids::U16(ids) => composite_rows(p, st, ids, &mut state, &lit, ert, bins),
                    Ids::U32(ids) => composite_rows(p, st, ids, &mut state, &lit, ert, bins),
                }
            }
            (_, Some(_), None) => (0, 0),
        };
        state.entries = entries;
        (stats.pixels_recomposited, stats.pieces_composited) = count;
        // In place: a clone would hold two LUTs for a moment.
        state.lut.domain = lut.domain;
        state.lut.entries.clone_from(&lut.entries);
        Ok(&self.state.insert(state).image)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Camera;
    use crate::codec::Encoder;
    use crate::engine::{Engine, Strategy};
    use crate::runimage::{BuildOptions, no_progress};
    use crate::transfer::{LutContext, TransferFunction, Units};
    use crate::volume::{Scalars, Volume};
    use proptest::prelude::*;

    fn tf(opacity: Vec<[f64; 2]>) -> TransferFunction {
        TransferFunction {
            name: String::new(),
            units: Units::Relative,
            opacity,
            color: vec![[0.0, 1.0, 0.3, 0.1], [1.0, 0.2, 0.5, 1.0]],
            shading: None,
        }
    }

    /// A xorshift generator: test volumes' noise, the same on every run.
    fn xorshift(mut x: u64) -> impl FnMut() -> u64 {
        move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        }
    }

    /// An `n`³ volume of uniform 8-bit noise from `seed`.
    fn noise_volume(n: usize, seed: u64) -> Volume {
        let mut next = xorshift(seed);
        let data: Vec<u8> = (0..n * n * n).map(|_| (next() % 256) as u8).collect();
        Volume::new([n, n, n], [1.0; 3], Scalars::U8(data)).unwrap()
    }

    /// An engine over the run image of `vol` seen by `cam`, and the LUT context of its TFs.
    fn engine_of(vol: &Volume, cam: &Camera, opts: &BuildOptions) -> (Engine, LutContext) {
        let runs = RunImage::build(vol, cam, opts, &no_progress).unwrap();
        let ctx = LutContext::new(vol, runs.step_ratio);
        (Engine::new(runs), ctx)
    }

    /// How far `exact` is from decoding every sample under `lut`.
    fn exact_error(e: &mut Engine, lut: &Lut) -> f32 {
        let (got, _) = e.render(lut, Strategy::Exact, None).unwrap();
        let (want, _) = e.render(lut, Strategy::Decode, None).unwrap();
        got.max_diff(&want)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        /// Random 16-bit volumes, unsigned and signed (as CT in HU), codec settings,
        /// dictionary budgets and TF sequences: `exact` stays within 1/255 of decoding every
        /// sample.
        #[test]
        fn exact_matches_decode_on_random_volumes(
            seed in any::<u64>(),
            signed in any::<bool>(),
            range in 1u16..4096,
            smooth_field in any::<bool>(),
            threshold in 0u32..12,
            knots in any::<bool>(),
            budget in prop_oneof![Just(0usize), Just(3), Just(64), Just(usize::MAX)],
            tfs in proptest::collection::vec(proptest::collection::vec((0.0f64..1.0, 0.0f64..1.0), 2..5), 1..5),
        ) {
            let n = 10usize;
            let mut next = xorshift(seed | 1);
            let data: Vec<u16> = (0..n * n * n)
                .map(|i| {
                    let noise = (next() % (range as u64 + 1)) as u16;
                    // A smooth field plus noise gives long POLYs as well as LISTs.
                    if smooth_field { ((i % n) as u16 * range / n as u16).saturating_add(noise / 8) } else { noise }
                })
                .collect();
            let scalars = if signed {
                Scalars::I16(data.iter().map(|&v| v as i16 - 1024).collect())
            } else {
                Scalars::U16(data)
            };
            let vol = Volume::new([n, n, n], [1.0; 3], scalars).unwrap();
            let cam = Camera { width: 14, height: 12, azimuth: 30.0, elevation: 20.0, ..Default::default() };
            let opts = BuildOptions {
                threshold,
                encoder: if knots { Encoder::Knots } else { Encoder::Greedy },
                ..Default::default()
            };
            let (mut e, ctx) = engine_of(&vol, &cam, &opts);
            e.set_dictionary_budget(budget);
            for pts in tfs {
                let mut opacity: Vec<[f64; 2]> = pts.iter().map(|&(x, a)| [x, a]).collect();
                opacity.sort_by(|a, b| a[0].total_cmp(&b[0]));
                let d = exact_error(&mut e, &Lut::new(&tf(opacity), &ctx));
                prop_assert!(d <= 1.0 / 255.0, "{}", d);
            }
        }
    }

    #[test]
    fn exact_matches_decode_with_32_bit_ids() {
        // A domain of all 65536 values leaves no 16-bit ids for the dictionary and the pad, so
        // the ids are 32 bits wide and there are no pairs.
        let n = 12usize;
        let mut next = xorshift(77);
        let mut data: Vec<u16> = (0..n * n * n)
            .map(|i| ((i % n) as u64 * 5000 + next() % 3000).min(65535) as u16)
            .collect();
        data[0] = 0;
        data[1] = 65535;
        let vol = Volume::new([n, n, n], [1.0; 3], Scalars::U16(data)).unwrap();
        let cam = Camera {
            width: 16,
            height: 12,
            azimuth: 25.0,
            elevation: 10.0,
            ..Default::default()
        };
        let opts = BuildOptions {
            threshold: 40,
            ..Default::default()
        };
        let (mut e, ctx) = engine_of(&vol, &cam, &opts);
        assert_eq!(e.runs().domain.len(), 1 << 16);
        let tfs = [
            vec![[0.0, 0.0], [0.3, 0.05], [1.0, 0.4]],
            vec![[0.0, 0.0], [0.5, 0.9], [1.0, 1.0]],
            vec![[0.0, 0.0], [0.2, 0.0], [0.6, 0.3], [1.0, 0.1]],
        ];
        for opacity in tfs {
            let d = exact_error(&mut e, &Lut::new(&tf(opacity), &ctx));
            assert!(d <= 1.0 / 255.0, "{d}");
        }
        assert!(e.distinct_polys().unwrap() > 0);
        assert_eq!(e.dictionary_pairs(), Some(0));
    }

    /// A volume whose rays repeat a few values: pairs form, and rays end inside them.
    #[test]
    fn pairs_composite_as_their_samples() {
        let n = 24usize;
        let pattern = [40u8, 200, 90, 160, 40, 120];
        let data: Vec<u8> = (0..n * n * n)
            .map(|i| pattern[(i % n + i / (n * n)) % pattern.len()])
            .collect();
        let vol = Volume::new([n, n, n], [1.0; 3], Scalars::U8(data)).unwrap();
        let cam = Camera {
            width: 40,
            height: 32,
            azimuth: 0.0,
            elevation: 0.0,
            ..Default::default()
        };
        let (mut e, ctx) = engine_of(&vol, &cam, &BuildOptions::default());
        let tfs = [
            tf(vec![[0.0, 0.0], [0.3, 0.02], [1.0, 0.1]]),
            // Opaque above 0.7: rays end at their first bright sample, inside a pair.
            tf(vec![[0.0, 0.05], [0.7, 0.05], [0.75, 1.0], [1.0, 1.0]]),
            tf(vec![[0.0, 0.05], [0.5, 0.3], [1.0, 0.6]]),
            tf(vec![[0.0, 0.0], [0.3, 0.02], [1.0, 0.1]]),
        ];
        for t in &tfs {
            let d = exact_error(&mut e, &Lut::new(t, &ctx));
            assert!(d <= 1.0 / 255.0, "{d}");
        }
        assert!(e.dictionary_pairs().unwrap() > 0, "no pairs formed");
    }

    /// The lit LUT's four operations give the same bits as splatting α from the entry and
    /// adding `1 − α` after, on premultiplied entries and every pair of shade bytes.
    #[test]
    fn lit_pieces_equal_the_splatted_formula() {
        let mut rng = xorshift(0x5eed);
        let mut unit = move || (rng() >> 40) as f32 / (1u64 << 24) as f32;
        let mut lut: Vec<[f32; 4]> = (0..64)
            .map(|_| {
                let a = unit();
                [unit() * a, unit() * a, unit() * a, a]
            })
            .collect();
        lut.extend([
            [0.0; 4],
            [1.0; 4],
            [0.5, 0.0, 0.25, 0.5],
            [1e-7, 0.0, 0.0, 1e-7],
        ]);
        let c = Coefficients {
            ambient: 0.3,
            diffuse: 0.8,
            specular: 0.6,
        };
        let lit = Lit::new(&lut, &[], c);
        for (id, e) in lut.iter().enumerate() {
            let e = Vec4::from_array(*e);
            let a = Vec4::splat(e.w);
            for d in 0..=255u8 {
                for s in (0..=255u8).step_by(5) {
                    let want = (e * lit.diffuse[d as usize] + a * lit.specular[s as usize]).min(a)
                        + Vec4::W;
                    let got = lit.lit(id, d, s);
                    assert_eq!(
                        got.to_array().map(f32::to_bits),
                        want.to_array().map(f32::to_bits),
                        "entry {id}, shades {d} {s}"
                    );
                }
            }
        }
    }

    /// Nearly opaque values get entries flushed to opaque; with and without early ray
    /// termination the image stays within 1/255 of decoding every sample.
    #[test]
    fn nearly_opaque_entries_stay_exact() {
        let n = 20usize;
        let vol = noise_volume(n, 7);
        let cam = Camera {
            width: 24,
            height: 20,
            ..Default::default()
        };
        for ert in [0.99, 1.0] {
            let opts = BuildOptions {
                settings: crate::RenderSettings {
                    ert,
                    ..Default::default()
                },
                ..Default::default()
            };
            let (mut e, ctx) = engine_of(&vol, &cam, &opts);
            for a in [0.9999, 0.999_999, 1.0, 0.5] {
                let t = tf(vec![[0.0, 0.0], [0.5, 0.002], [0.6, a], [1.0, a]]);
                let d = exact_error(&mut e, &Lut::new(&t, &ctx));
                assert!(d <= 1.0 / 255.0, "ert {ert}, α {a}: {d}");
            }
        }
    }

    /// Rays that end early leave the chunks behind their stop unread; an edit of the values
    /// only those chunks hold must still reach them once the rays get that far. Three slabs of
    /// noisy values along x, low, middle and high, each two chunks deep, seen from both
    /// sides (at azimuths 90 and 270 the camera looks along x). The high values change colour
    /// while hidden behind the middle ones, then only the front changes, then the stop moves
    /// to the front slab, and last the front clears: the high values must show their colour.
    #[test]
    fn rays_that_ended_early_catch_up_on_edits_behind_them() {
        let n = 192usize;
        let mut next = xorshift(99);
        let data: Vec<u8> = (0..n * n * n)
            .map(|i| {
                let noise = (next() % 40) as u8;
                [20, 100, 180][(i % n) * 3 / n] + noise
            })
            .collect();
        let vol = Volume::new([n, n, n], [1.0; 3], Scalars::U8(data)).unwrap();
        // Relative to the values' range, about 20..219: the slabs meet near 0.3 and 0.7.
        let tf = |low: f64, mid: f64, high_red: f64| TransferFunction {
            name: String::new(),
            units: Units::Relative,
            opacity: vec![
                [0.0, low],
                [0.29, low],
                [0.31, mid],
                [0.69, mid],
                [0.71, 0.05],
                [1.0, 0.05],
            ],
            color: vec![
                [0.0, 0.2, 0.2, 0.2],
                [0.69, 0.2, 0.2, 0.2],
                [0.71, high_red, 0.5, 0.1],
                [1.0, high_red, 0.5, 0.1],
            ],
            shading: None,
        };
        for azimuth in [90.0, 270.0] {
            let cam = Camera {
                width: 20,
                height: 16,
                azimuth,
                ..Default::default()
            };
            let opts = BuildOptions {
                threshold: 0,
                ..Default::default()
            };
            let (mut e, ctx) = engine_of(&vol, &cam, &opts);
            // Every sample its own piece, so each slab fills chunks of its own.
            e.set_dictionary_budget(0);
            for (step, (low, mid, red)) in [
                (0.02, 0.02, 1.0),
                // The rays stop in the middle slab; the high values change colour there.
                (0.02, 1.0, 0.0),
                // Only the front changes while the stop stays.
                (0.01, 1.0, 0.0),
                // The stop moves to the front slab.
                (1.0, 1.0, 0.0),
                // The front clears: the rays reach the high values again.
                (0.02, 0.02, 0.0),
                (1.0, 0.02, 0.6),
                (0.9, 0.02, 0.6),
                (0.02, 1.0, 0.6),
                (0.0, 0.0, 0.9),
            ]
            .into_iter()
            .enumerate()
            {
                let d = exact_error(&mut e, &Lut::new(&tf(low, mid, red), &ctx));
                assert!(d <= 1.0 / 255.0, "azimuth {azimuth}, step {step}: {d}");
            }
        }
    }

    /// Values transparent under the TF are left out of a filtered stream once the zero set
    /// settles: the stream is not used in the frame that shows some of them, is made again
    /// for the smaller set once that settles, and again when the set settles on more values.
    /// Every frame, unshaded, shaded and lazily shaded, stays within 1/255 of decoding every
    /// sample.
    /// Transparent below `lo`; `top` changes only visible values.
    fn banded_tf(lo: f64, top: f64) -> TransferFunction {
        TransferFunction {
            name: String::new(),
            units: Units::Relative,
            opacity: vec![[0.0, 0.0], [lo, 0.0], [lo + 0.05, 0.08], [1.0, top]],
            color: vec![[0.0, 1.0, 0.3, 0.1], [1.0, 0.2, 0.5, 1.0]],
            shading: None,
        }
    }

    /// Random noise seen with rays of several chunks (leaving pieces out of one-chunk rays
    /// saves no chunks), `kind` one of "unshaded", "shaded", "lazily shaded".
    fn noise_scene(kind: &str) -> (Volume, Camera, BuildOptions) {
        let cam = Camera {
            width: 32,
            height: 24,
            azimuth: 20.0,
            elevation: 15.0,
            ..Default::default()
        };
        let mut opts = BuildOptions {
            threshold: 2,
            lazy_shading: kind == "lazily shaded",
            ..Default::default()
        };
        if kind != "unshaded" {
            opts.settings.shading = Some(Default::default());
        }
        (noise_volume(64, 4242), cam, opts)
    }

    /// An engine over [`noise_scene`].
    fn noise_engine(kind: &str) -> (Engine, LutContext, Option<crate::engine::Coefficients>) {
        let (vol, cam, opts) = noise_scene(kind);
        let shaded = kind != "unshaded";
        let (mut e, ctx) = engine_of(&vol, &cam, &opts);
        let coef = shaded.then_some(crate::engine::Coefficients {
            ambient: 0.3,
            diffuse: 0.7,
            specular: 0.3,
        });
        e.attach_volume(std::sync::Arc::new(vol.clone()));
        (e, ctx, coef)
    }

    /// Renders `lut` with `exact`, checks it against decoding and returns the stream it
    /// walked.
    fn exact_frame(
        e: &mut Engine,
        lut: &Lut,
        coef: Option<crate::engine::Coefficients>,
        what: &str,
    ) -> StreamInfo {
        let (got, _) = e.render(lut, Strategy::Exact, coef).unwrap();
        let info = e.exact_stream().unwrap();
        let (want, _) = e.render(lut, Strategy::Decode, coef).unwrap();
        let d = got.max_diff(&want);
        assert!(d <= 1.0 / 255.0, "{what}: {d}");
        info
    }

    #[test]
    fn merged_tfs_do_not_remake_a_rejected_filter_every_frame() {
        // Noise over the whole range: leaving out a few low values saves too little, so each
        // TF's filtered stream is made once and rejected.
        let (mut e, ctx, coef) = noise_engine("unshaded");
        let (a, b) = (banded_tf(0.02, 0.5), banded_tf(0.04, 0.7));
        for i in 0..6 {
            let f = 1.0 + 0.05 * i as f64;
            let mut ta = a.clone();
            ta.opacity[3][1] *= f;
            let mut tb = b.clone();
            tb.opacity[3][1] /= f;
            e.render(&Lut::new(&ta, &ctx), Strategy::Exact, coef)
                .unwrap();
            e.render_second(&Lut::new(&tb, &ctx), Strategy::Exact, coef)
                .unwrap();
        }
        let info = e.exact_stream().unwrap();
        assert_eq!(info.filters_made, 0, "{info:?}");
        assert!(
            (1..=2).contains(&info.filters_rejected),
            "a filter made and rejected each frame: {info:?}"
        );
    }

    #[test]
    fn transparent_pieces_are_left_out_while_they_stay_transparent() {
        // (zero below, top opacity, whether the frame walks a filtered stream, filters made).
        let frames = [
            (0.7, 0.3, true, 1),
            (0.7, 0.5, true, 1),
            // Values 0.6..0.7 show: the full stream, until the zero set settles.
            (0.6, 0.5, false, 1),
            (0.6, 0.4, true, 2),
            // More values transparent: the stream in use still holds...
            (0.9, 0.4, true, 2),
            // ...and is made again for them once the set settles.
            (0.9, 0.3, true, 3),
            (0.9, 0.2, true, 3),
            // Everything transparent; then visible again.
            (1.1, 0.0, true, 3),
            (0.0, 0.2, false, 3),
        ];
        for kind in ["unshaded", "shaded", "lazily shaded"] {
            let (mut e, ctx, coef) = noise_engine(kind);
            for (k, &(lo, top, filtered, made)) in frames.iter().enumerate() {
                let lut = Lut::new(&banded_tf(lo, top), &ctx);
                let info = exact_frame(&mut e, &lut, coef, &format!("{kind}, frame {k}"));
                assert_eq!(
                    (info.filtered, info.filters_made),
                    (filtered, made),
                    "{kind}, frame {k}"
                );
            }
        }
    }

    /// Deferred, frames never make a filtered stream; `idle` makes the one the last frame
    /// wanted, gives up when told to, and the frames after it walk the copy.
    #[test]
    fn deferred_filters_are_made_when_idle() {
        for kind in ["unshaded", "shaded", "lazily shaded"] {
            let (mut e, ctx, coef) = noise_engine(kind);
            e.set_deferred_filters(true);
            let frame = |e: &mut Engine, lo: f64, top: f64, what: &str| {
                let lut = Lut::new(&banded_tf(lo, top), &ctx);
                let info = exact_frame(e, &lut, coef, &format!("{kind}, {what}"));
                (info.filtered, info.filters_made)
            };
            assert!(!e.has_idle_work(), "{kind}: no frame yet");
            assert_eq!(frame(&mut e, 0.7, 0.3, "first"), (false, 0), "{kind}");
            assert!(e.has_idle_work(), "{kind}: first frame wants a copy");
            assert!(e.idle(&|| true).unwrap(), "{kind}: stopped, work is left");
            assert_eq!(
                frame(&mut e, 0.7, 0.4, "after the stopped idle"),
                (false, 0)
            );
            assert!(!e.idle(&|| false).unwrap(), "{kind}: idle finishes");
            assert!(!e.has_idle_work(), "{kind}");
            assert_eq!(frame(&mut e, 0.7, 0.5, "after idle"), (true, 1), "{kind}");
            // A new zero set, twice: the full stream, no copy made inside either frame.
            assert_eq!(
                frame(&mut e, 0.6, 0.5, "new zero set"),
                (false, 1),
                "{kind}"
            );
            assert_eq!(frame(&mut e, 0.6, 0.4, "settled"), (false, 1), "{kind}");
            assert!(!e.idle(&|| false).unwrap(), "{kind}");
            assert_eq!(frame(&mut e, 0.6, 0.3, "after idle"), (true, 2), "{kind}");
        }
    }

    /// Idle work asks the memory it shares for the most its filtered copy may take before it
    /// starts, so that other caches count it while it runs; refused, it makes none, gives
    /// back what it asked, and the work waits for a later idle time.
    #[test]
    fn idle_filters_ask_the_memory_they_share() {
        let (mut e, ctx, coef) = noise_engine("unshaded");
        e.set_deferred_filters(true);
        let asked = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let yes = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (log, ok) = (asked.clone(), yes.clone());
        e.share_memory(Some(std::sync::Arc::new(move |b| {
            log.lock().unwrap().push(b);
            ok.load(std::sync::atomic::Ordering::Relaxed)
        })));
        let lut = Lut::new(&banded_tf(0.7, 0.3), &ctx);
        yes.store(true, std::sync::atomic::Ordering::Relaxed);
        exact_frame(&mut e, &lut, coef, "first");
        yes.store(false, std::sync::atomic::Ordering::Relaxed);
        let held = e.runs().stats.total_bytes() + e.cache_bytes() as u64;
        asked.lock().unwrap().clear();
        assert!(!e.idle(&|| false).unwrap(), "refused: nothing to do now");
        assert!(e.has_idle_work(), "the copy is still wanted");
        assert_eq!(e.cache_bytes() as u64 + e.runs().stats.total_bytes(), held);
        {
            let a = asked.lock().unwrap();
            assert_eq!(a.len(), 2, "{a:?}");
            assert!(a[0] > held, "asked for more than is held: {a:?}");
            assert_eq!(a[1], held, "gives back what it asked");
        }
        yes.store(true, std::sync::atomic::Ordering::Relaxed);
        asked.lock().unwrap().clear();
        assert!(!e.idle(&|| false).unwrap());
        assert!(!e.has_idle_work());
        let grown = e.runs().stats.total_bytes() + e.cache_bytes() as u64;
        let a = asked.lock().unwrap();
        assert!(
            grown > held && a.first().is_some_and(|&b| b >= grown),
            "{a:?}, {grown}"
        );
        drop(a);
        let info = exact_frame(&mut e, &Lut::new(&banded_tf(0.7, 0.4), &ctx), coef, "after");
        assert!(info.filtered);
    }

    /// Rays through bands of values that end at many places, under random edits of one or two
    /// bands at a time (invisible, faint, opaque, colour only), in two TF states rendered in
    /// turn (the merge mode), with invalidations and changes of the shading coefficients, for
    /// several early termination thresholds and every kind of cache (unshaded without and
    /// with a dictionary, shaded, lazily shaded): every frame of either state stays within
    /// 1/255 of decoding. It fails if a ray's reach forgets the bins changed behind its stop,
    /// ignores the stop, or counts the chunk where the ray ended as behind it.
    #[test]
    fn edits_behind_moving_stops_stay_exact() {
        let n = 80usize;
        let mut next = xorshift(12345);
        // Four bands of values; band boundaries vary across rays so rays end at many places.
        let centres = [20u8, 80, 140, 210];
        let data: Vec<u8> = (0..n * n * n)
            .map(|i| {
                let (x, y, z) = (i % n, (i / n) % n, i / (n * n));
                let band = ((x + y / 3 + z / 5) / 11 + (y * z) % 3) % 4;
                centres[band] - 12 + (next() % 25) as u8
            })
            .collect();
        let vol = Volume::new([n, n, n], [1.0; 3], Scalars::U8(data)).unwrap();
        let (vmin, vmax) = (8.0f64, 222.0f64);
        let rel = |v: f64| ((v - vmin) / (vmax - vmin)).clamp(0.0, 1.0);
        // Each band: (opacity, red).
        let make_tf = |bands: &[(f64, f64); 4]| {
            let mut opacity = vec![[0.0, 0.0]];
            let mut color = vec![[0.0, 0.5, 0.5, 0.5]];
            for (k, &(o, r)) in bands.iter().enumerate() {
                let c = centres[k] as f64;
                let (lo, hi) = (rel(c - 13.0), rel(c + 13.0));
                opacity.push([lo, o]);
                opacity.push([hi, o]);
                color.push([lo, r, 0.4, 1.0 - r]);
                color.push([hi, r, 0.4, 1.0 - r]);
            }
            opacity.push([1.0, 0.0]);
            color.push([1.0, 0.5, 0.5, 0.5]);
            TransferFunction {
                name: String::new(),
                units: Units::Relative,
                opacity,
                color,
                shading: None,
            }
        };
        let opacities = [0.0, 0.0, 0.003, 0.05, 0.3, 1.0, 1.0];
        let reds = [0.0, 0.3, 0.7, 1.0];
        let mut failures = Vec::new();
        for (kind, ert, azimuth) in [
            (0, 0.99f32, 0.0),
            (0, 0.9, 90.0),
            (0, 1.0, 180.0),
            (1, 0.99, 270.0),
            (1, 0.5, 0.0),
            (2, 0.99, 0.0),
            (2, 0.95, 90.0),
            (3, 0.99, 180.0),
            (3, 0.9, 270.0),
        ] {
            let cam = Camera {
                width: 20,
                height: 16,
                azimuth,
                elevation: 10.0,
                ..Default::default()
            };
            let mut opts = BuildOptions {
                threshold: 0,
                shade_threshold: 0.0,
                ..Default::default()
            };
            opts.settings.ert = ert;
            if kind >= 2 {
                opts.settings.shading = Some(Default::default());
            }
            opts.lazy_shading = kind == 3;
            let (mut e, ctx) = engine_of(&vol, &cam, &opts);
            if kind == 3 {
                e.attach_volume(std::sync::Arc::new(vol.clone()));
            }
            if kind == 0 {
                e.set_dictionary_budget(0);
            }
            let mut states = [[(1.0, 0.5); 4], [(0.0, 0.5); 4]];
            let mut coef = [None, None];
            for step in 0..300 {
                let r = next();
                let which = usize::from((r >> 3).is_multiple_of(3));
                let st = &mut states[which];
                // One or two band edits: opacity or colour.
                for _ in 0..1 + (r >> 5) % 2 {
                    let r = next();
                    let b = (r % 4) as usize;
                    if (r >> 2).is_multiple_of(2) {
                        st[b].0 = opacities[((r >> 3) % opacities.len() as u64) as usize];
                    } else {
                        st[b].1 = reds[((r >> 3) % reds.len() as u64) as usize];
                    }
                }
                if (r >> 9).is_multiple_of(97) {
                    e.invalidate();
                }
                if kind >= 2 && (r >> 17).is_multiple_of(23) {
                    coef[which] = Some(crate::engine::Coefficients {
                        ambient: 0.2 + ((r >> 20) % 3) as f32 * 0.1,
                        diffuse: 0.7,
                        specular: 0.2,
                    });
                }
                let lut = Lut::new(&make_tf(st), &ctx);
                let c = coef[which];
                let (got, want) = if which == 0 {
                    (
                        e.render(&lut, Strategy::Exact, c).unwrap().0,
                        e.render(&lut, Strategy::Decode, c).unwrap().0,
                    )
                } else {
                    (
                        e.render_second(&lut, Strategy::Exact, c).unwrap().0,
                        e.render_second(&lut, Strategy::Decode, c).unwrap().0,
                    )
                };
                let d = got.max_diff(&want);
                if d > 1.0 / 255.0 {
                    failures.push(format!(
                        "kind {kind} ert {ert} az {azimuth} step {step} state {which}: {d}"
                    ));
                    break;
                }
            }
        }
        assert!(failures.is_empty(), "{failures:#?}");
    }

    /// Frames find a padded ray's ids from its chunks (see [`composite_rows`]): every ray of
    /// an unshaded stream, full or filtered, must be whole chunks, back to back.
    #[test]
    fn padded_rays_are_whole_chunks_back_to_back() {
        // Most of the noise transparent: the first frame makes a filtered stream.
        let (vol, cam, opts) = noise_scene("unshaded");
        let runs = RunImage::build(&vol, &cam, &opts, &no_progress).unwrap();
        let ctx = LutContext::new(&vol, runs.step_ratio);
        let mut cache = ExactCache::build(&runs, DICTIONARY_BUDGET, &|| false).unwrap();
        let mut stats = FrameStats::default();
        for top in [0.2, 0.3] {
            let lut = Lut::new(&tf(vec![[0.0, 0.0], [0.7, 0.0], [1.0, top]]), &ctx);
            cache
                .render(&lut, None, None, (32, 24), 0.99, &mut stats)
                .unwrap();
        }
        assert!(cache.filtered.is_some());
        let streams = [
            Some(&cache.pieces.stream),
            cache.filtered.as_ref().map(|f| &f.stream),
        ];
        for st in streams.into_iter().flatten() {
            let lead = st.offsets[0];
            for (&o, &c) in st.offsets.iter().zip(&st.chunk_off) {
                assert_eq!(o, lead + c * CHUNK as u64);
            }
        }
    }

    #[test]
    fn occupied_pixels_span_the_rays_with_chunks() {
        // Chunks per pixel.
        assert_eq!(pieces::occupied(&[0, 2, 0, 2, 0, 0]), (1, 4));
        assert_eq!(pieces::occupied(&[1, 0, 1]), (0, 3));
        assert_eq!(pieces::occupied(&[0, 0]), (2, 2));
        assert_eq!(pieces::occupied(&[]), (0, 0));
    }

    #[test]
    fn bin_masks_cover_their_interval() {
        assert_eq!(bin_mask(0, 256, 0, 0), 1);
        assert_eq!(bin_mask(0, 256, 0, 255), u64::MAX);
        assert_eq!(bin_mask(0, 256, 8, 15), 0b1100);
        assert_eq!(bin_mask(-1024, 4096, -1024, -961), 1);
    }
}
