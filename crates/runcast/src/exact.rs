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

mod pairs;
use pairs::{Lookup, Pairs};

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

/// A piece id as stored: 16 bits when the LUT and dictionary fit, else 32.
trait PieceId: Copy + Send + Sync + 'static {
    fn from_u32(v: u32) -> Self;
    fn idx(self) -> usize;
    fn wrap(ids: Vec<Self>) -> Ids;
}

impl PieceId for u16 {
    #[inline(always)]
    fn from_u32(v: u32) -> Self {
        v as u16
    }
    #[inline(always)]
    fn idx(self) -> usize {
        self as usize
    }
    fn wrap(ids: Vec<Self>) -> Ids {
        Ids::U16(ids)
    }
}

impl PieceId for u32 {
    #[inline(always)]
    fn from_u32(v: u32) -> Self {
        v
    }
    #[inline(always)]
    fn idx(self) -> usize {
        self as usize
    }
    fn wrap(ids: Vec<Self>) -> Ids {
        Ids::U32(ids)
    }
}

enum Ids {
    U16(Vec<u16>),
    U32(Vec<u32>),
}

/// One distinct POLY of the dictionary.
#[derive(Clone, Copy)]
struct Poly {
    start: i32,
    end: i32,
    len: u8,
}

/// Every ray's pieces in one id array, grouped in chunks with the value bins they touch: a
/// cache's full stream, or a copy of it without the pieces that are transparent under the TF
/// (see [`Filtered`]).
struct Stream {
    ids: Ids,
    /// Shaded run images: each piece's (diffuse, specular) shade, all pieces being samples.
    shades: Option<Vec<[u8; 2]>>,
    /// Pixel i's pieces are `offsets[i]..offsets[i + 1]`.
    offsets: Vec<u64>,
    /// Per pixel: which of 64 value bins its samples touch.
    masks: Vec<u64>,
    /// Pixel i's chunks are `chunk_off[i]..chunk_off[i + 1]`, each with the bins its pieces
    /// touch.
    chunk_off: Vec<u64>,
    chunk_masks: Vec<u64>,
    /// Per pixel: the pieces in its last chunk before the pad (0 for a ray without pieces).
    tails: Vec<u8>,
}

impl Stream {
    fn bytes(&self) -> usize {
        let ids = match &self.ids {
            Ids::U16(v) => v.len() * 2,
            Ids::U32(v) => v.len() * 4,
        };
        ids + self.shades.as_ref().map_or(0, |s| s.len() * 2)
            + (self.offsets.len() + self.masks.len() + self.chunk_off.len()) * 8
            + self.chunk_masks.len() * 8
            + self.tails.len()
    }

    fn chunk_count(&self) -> usize {
        self.chunk_masks.len()
    }

    fn len(&self) -> usize {
        match &self.ids {
            Ids::U16(v) => v.len(),
            Ids::U32(v) => v.len(),
        }
    }

    /// How many chunks meet the bins `visible`: what a frame composites at most.
    fn visible_chunks(&self, visible: u64) -> u64 {
        self.chunk_masks
            .par_chunks(1 << 16)
            .map(|c| c.iter().filter(|&&m| m & visible != 0).count() as u64)
            .sum()
    }
}

/// Flattened runs: each ray a list of piece ids, grouped in chunks.
pub(crate) struct Pieces {
    stream: Stream,
    /// The bins each piece id's values touch.
    id_masks: Vec<u64>,
    polys: Vec<Poly>,
    /// The LUT index of every sample of every dictionary POLY, POLY after POLY (dictionary
    /// entries are recomputed from these, with no division per POLY).
    poly_values: Vec<u32>,
    dmin: i32,
    dlen: u32,
    /// Shortest POLY with a dictionary entry; shorter ones are expanded into samples.
    min_len: u32,
    /// Lazily shaded: every piece is a sample whose shade is in the run image's lazy slots.
    lazy: bool,
    /// Unshaded caches pad every ray's last chunk to [`CHUNK`] pieces with this id, whose
    /// entry stays transparent: every chunk is then one aligned cache line, and the chains of
    /// a last chunk need no bounds checks. Shaded pieces are samples at fixed places in their
    /// shade arrays, so shaded caches are not padded.
    pad: Option<u32>,
    /// Frequent adjacent pieces merged into one (unshaded 16-bit caches): ids after the pad.
    pairs: Pairs,
}

/// One row of rays after the first pass: its POLYs, in stream order. The dictionary is
/// chosen from every row's, and the second pass decodes the runs again, numbering each row's
/// POLYs in the same order: keeping every sample between the passes would take four bytes
/// per sample and cost more time than decoding twice.
struct RowPolys {
    /// Samples in the row's rays: a bound on its pieces.
    samples: usize,
    /// Samples in the row's longest ray: the size of a ray's scratch buffers.
    longest: usize,
    polys: Vec<(i32, i32, u8)>,
}

/// One row of rays in its final form.
struct RowPieces<T> {
    ids: Vec<T>,
    shades: Vec<[u8; 2]>,
    lens: Vec<u64>,
    masks: Vec<u64>,
    chunks: Vec<u64>,
    chunk_masks: Vec<u64>,
    tails: Vec<u8>,
}

impl<T: PieceId> RowPieces<T> {
    /// Room for `pieces` pieces (and their shades if `shaded`) in `w` rays, pads included.
    fn with_capacity(pieces: usize, shaded: bool, w: usize) -> Self {
        RowPieces {
            ids: Vec::with_capacity(pieces),
            shades: Vec::with_capacity(if shaded { pieces } else { 0 }),
            lens: Vec::with_capacity(w),
            masks: Vec::with_capacity(w),
            chunks: Vec::with_capacity(w),
            chunk_masks: Vec::new(),
            tails: Vec::with_capacity(w),
        }
    }

    /// Appends a ray of `ids` (and, shaded, their `shades`) in chunks, with the bins
    /// `id_masks` gives each id; the last chunk is filled up with `pad`, if there is one.
    fn push_ray(&mut self, ids: &[u32], shades: &[[u8; 2]], id_masks: &[u64], pad: Option<u32>) {
        let (before, chunks_before) = (self.ids.len(), self.chunk_masks.len());
        let mut mask = 0u64;
        // Each chunk's mask in one pass and its ids copied in another: pushed one by one
        // with their masks, the filtered copy took 15% longer (CT head, in turn).
        for part in ids.chunks(CHUNK) {
            let cmask = part.iter().fold(0u64, |m, &id| {
                m | id_masks.get(id as usize).copied().unwrap_or(u64::MAX)
            });
            self.ids.extend(part.iter().map(|&id| T::from_u32(id)));
            if let (Some(pad), true) = (pad, part.len() < CHUNK) {
                self.ids
                    .extend(std::iter::repeat_n(T::from_u32(pad), CHUNK - part.len()));
            }
            self.chunk_masks.push(cmask);
            mask |= cmask;
        }
        self.shades.extend_from_slice(shades);
        self.lens.push((self.ids.len() - before) as u64);
        self.masks.push(mask);
        self.chunks
            .push((self.chunk_masks.len() - chunks_before) as u64);
        self.tails
            .push(ids.len().checked_sub(1).map_or(0, |l| l % CHUNK + 1) as u8);
    }
}

/// Joins rows of rays into one stream. Padded rays start on a cache line, so every chunk is
/// on its own line; the buffer is never reallocated, so the alignment holds.
fn concat<T: PieceId>(parts: Vec<RowPieces<T>>, pad: Option<u32>, shaded: bool) -> Stream {
    let n: usize = parts.iter().map(|p| p.lens.len()).sum();
    let total: usize = parts.iter().map(|p| p.ids.len()).sum();
    // Zeroed, the buffer comes as fresh pages that nothing has touched, and the rows are
    // copied in in parallel, first touches (page faults) and all: the serial join was 8% of
    // the CT head's cache build on two cores.
    let mut ids: Vec<T> = vec![T::from_u32(0); total + 64];
    let lead = match pad {
        Some(pad) => {
            let lead = ids.as_ptr().align_offset(64).min(63);
            ids[..lead].fill(T::from_u32(pad));
            lead
        }
        None => 0,
    };
    ids.truncate(lead + total);
    let mut rows = Vec::with_capacity(parts.len());
    let mut rest = &mut ids[lead..];
    for p in &parts {
        let (row, tail) = rest.split_at_mut(p.ids.len());
        rows.push(row);
        rest = tail;
    }
    rows.into_par_iter()
        .zip(parts.par_iter())
        .for_each(|(row, p)| row.copy_from_slice(&p.ids));
    let mut offsets = Vec::with_capacity(n + 1);
    let mut chunk_off = Vec::with_capacity(n + 1);
    let mut masks = Vec::with_capacity(n);
    let mut chunk_masks = Vec::with_capacity(parts.iter().map(|p| p.chunk_masks.len()).sum());
    let mut shades = Vec::with_capacity(parts.iter().map(|p| p.shades.len()).sum());
    let mut tails = Vec::with_capacity(n);
    // Shaded rays are not padded (see `Pieces::pad`), so their ids start at 0 like their shades.
    shades.resize(if shaded { lead } else { 0 }, [0, 0]);
    offsets.push(lead as u64);
    chunk_off.push(0u64);
    for p in parts {
        for (&l, &c) in p.lens.iter().zip(&p.chunks) {
            offsets.push(offsets[offsets.len() - 1] + l);
            chunk_off.push(chunk_off[chunk_off.len() - 1] + c);
        }
        masks.extend_from_slice(&p.masks);
        chunk_masks.extend_from_slice(&p.chunk_masks);
        shades.extend_from_slice(&p.shades);
        tails.extend_from_slice(&p.tails);
    }
    Stream {
        ids: T::wrap(ids),
        shades: shaded.then_some(shades),
        offsets,
        masks,
        chunk_off,
        chunk_masks,
        tails,
    }
}

impl Pieces {
    /// Flattens `runs`. Shaded run images keep every sample as its own piece, with its shade:
    /// a POLY's shade varies along it, so it has no single composite.
    pub(crate) fn build(runs: &RunImage, budget: usize) -> Result<Self> {
        let budget = if runs.shade.is_some() || runs.lazy.is_some() {
            0
        } else {
            budget
        };
        let dmin = runs.domain.min;
        let dlen = runs.domain.len() as u32;
        let w = runs.width as usize;
        let range = (runs.domain.min, runs.domain.max);
        // Pass 1: rows in parallel, each row's POLYs in stream order. With no dictionary
        // there is nothing to find: the second pass validates the streams as it decodes them.
        let rows: Vec<RowPolys> = (0..runs.height as usize)
            .into_par_iter()
            .map(|y| -> Result<RowPolys> {
                let counts = runs.segments[y * w..(y + 1) * w]
                    .iter()
                    .map(|s| s.count as usize);
                let mut row = RowPolys {
                    samples: counts.clone().sum(),
                    longest: counts.max().unwrap_or(0),
                    polys: Vec::new(),
                };
                if budget == 0 {
                    return Ok(row);
                }
                for i in y * w..(y + 1) * w {
                    let (_, mut it) = Runs::new(runs.density.get(i), runs.value_width, range)?;
                    while let Some(r) = it.next_run()? {
                        if let Run::Poly { start, end, len } = r {
                            row.polys.push((start, end, len as u8));
                        }
                    }
                }
                // Kept until the pieces are assembled, and counted at its length in
                // `ExactCache::bound`.
                row.polys.shrink_to_fit();
                Ok(row)
            })
            .collect::<Result<_>>()?;
        let (polys, remaps) = dictionary(&rows, budget);
        let poly_values: Vec<u32> = polys
            .iter()
            .flat_map(|p| PolyIter::new(p.start, p.end, p.len as i32).map(|v| (v - dmin) as u32))
            .collect();
        let min_len = polys.iter().map(|p| p.len as u32).min().unwrap_or(129);
        let total = dlen as u64 + polys.len() as u64;
        if total > u32::MAX as u64 {
            return Err(Error::Invalid(
                "too many distinct runs for the exact cache".into(),
            ));
        }
        // Each piece's bin mask, from a table rather than a division per piece; sized for the
        // pad and the pairs, so it is never reallocated.
        let mut value_masks: Vec<u64> = Vec::with_capacity(total as usize + 1 + pairs::MAX_PAIRS);
        value_masks.extend(
            (0..dlen as i32)
                .map(|k| bin_mask(dmin, dlen, dmin + k, dmin + k))
                .chain(
                    polys
                        .iter()
                        .map(|p| bin_mask(dmin, dlen, p.start.min(p.end), p.start.max(p.end))),
                ),
        );
        let shaded = runs.shade.is_some() || runs.lazy.is_some();
        let pad = (!shaded).then_some(total as u32);
        let mut slots = total + pad.map_or(0, |_| 1);
        let mut env = Assemble {
            masks: &[],
            dmin,
            dlen,
            runs,
            pad,
            lookup: None,
        };
        // Pairs take the 16-bit ids left after the LUT, the dictionary and the pad.
        let (pairs, lookup) =
            if pairs_possible(shaded, budget, runs.domain.len() as u64) && slots < 1 << 16 {
                let (pairs, lookup) = env.pairs(&rows, &remaps, &polys, slots as u32)?;
                (pairs, Some(lookup))
            } else {
                (Pairs::default(), None)
            };
        if !pairs.children.is_empty() {
            value_masks.push(0);
            for c in &pairs.children {
                let m = value_masks[c[0] as usize] | value_masks[c[1] as usize];
                value_masks.push(m);
            }
            slots += pairs.len() as u64;
        }
        env.masks = &value_masks;
        env.lookup = lookup.as_ref();
        let stream = if slots <= 1 << 16 {
            env.run::<u16>(&rows, &remaps)?
        } else {
            env.run::<u32>(&rows, &remaps)?
        };
        Ok(Pieces {
            stream,
            id_masks: value_masks,
            polys,
            poly_values,
            dmin,
            dlen,
            min_len,
            lazy: runs.lazy.is_some(),
            pad,
            pairs,
        })
    }

    pub(crate) fn bytes(&self) -> usize {
        self.stream.bytes()
            + self.id_masks.len() * 8
            + self.polys.len() * std::mem::size_of::<Poly>()
            + self.poly_values.len() * 4
            + self.pairs.bytes()
    }

    pub(crate) fn dictionary_len(&self) -> usize {
        self.polys.len()
    }

    /// Pair entries (see the `pairs` module).
    pub(crate) fn pair_count(&self) -> usize {
        self.pairs.len()
    }

    /// Shortest POLY with a dictionary entry.
    pub(crate) fn min_len(&self) -> u32 {
        self.min_len
    }

    /// Per id, whether all its values are in `zero`: samples by their value, POLYs by all
    /// their samples, pairs by both children. The pad is always left out: filtered rays are
    /// padded anew.
    fn transparent_ids(&self, zero: &[u64]) -> Vec<bool> {
        let z = |v: u32| {
            zero.get(v as usize / 64)
                .is_some_and(|w| w >> (v % 64) & 1 == 1)
        };
        let mut t: Vec<bool> = (0..self.dlen).map(z).collect();
        let mut at = 0usize;
        for q in &self.polys {
            let vals = self.poly_values.get(at..at + q.len as usize).unwrap_or(&[]);
            at += q.len as usize;
            t.push(!vals.is_empty() && vals.iter().all(|&v| z(v)));
        }
        if self.pad.is_some() {
            t.push(true);
        }
        // Pairs take the ids from `first` on, right after the pad; were it otherwise, they
        // would have no flags and none would be left out.
        if !self.pairs.children.is_empty() && t.len() <= self.pairs.first as usize {
            t.resize(self.pairs.first as usize, false);
            for c in &self.pairs.children {
                let both = [c[0], c[1]].map(|c| t.get(c as usize).copied().unwrap_or(false));
                t.push(both[0] && both[1]);
            }
        }
        t
    }

    /// The full stream without the pieces `drop` marks, in rows of `w` rays. A lazily shaded
    /// cache's copy takes the shades of its pieces with it, shading those not shaded yet: it
    /// is walked as an eagerly shaded one.
    /// Rows are made in blocks; `stop` is asked between them, and `None` returned if it says
    /// to give up.
    fn filter(
        &self,
        drop: &[bool],
        w: usize,
        lazy: Option<&LazyShading<'_>>,
        stop: &dyn Fn() -> bool,
    ) -> Option<Stream> {
        match &self.stream.ids {
            Ids::U16(ids) => self.filter_ids(ids, drop, w, lazy, stop),
            Ids::U32(ids) => self.filter_ids(ids, drop, w, lazy, stop),
        }
    }

    fn filter_ids<T: PieceId>(
        &self,
        ids: &[T],
        drop: &[bool],
        w: usize,
        lazy: Option<&LazyShading<'_>>,
        stop: &dyn Fn() -> bool,
    ) -> Option<Stream> {
        let s = &self.stream;
        let w = w.max(1);
        let pixels = s.offsets.len().saturating_sub(1);
        let lazy = lazy.filter(|_| self.lazy && s.shades.is_none());
        let slots = lazy
            .and_then(|l| l.runs.lazy.as_ref())
            .map(|l| &l.slots[..]);
        let shaded = s.shades.is_some() || slots.is_some();
        let row = |y: usize| {
            let rays = y * w..((y + 1) * w).min(pixels);
            let span = (s.offsets[rays.end] - s.offsets[rays.start]) as usize;
            let mut out = RowPieces::with_capacity(span, shaded, rays.len());
            let (mut ray, mut shades) = (Vec::new(), Vec::new());
            for i in rays {
                let (a, b) = (s.offsets[i] as usize, s.offsets[i + 1] as usize);
                ray.clear();
                shades.clear();
                let mut run = None;
                for (k, &id) in ids[a..b].iter().enumerate() {
                    let keep = !drop.get(id.idx()).copied().unwrap_or(false);
                    if keep {
                        ray.push(id.idx() as u32);
                        if let Some(sh) = &s.shades {
                            shades.push(sh[a + k]);
                        }
                    }
                    // Lazily shaded: each stretch of kept samples shaded as a whole.
                    if let (Some(l), Some(slots)) = (lazy, slots) {
                        match (keep, run) {
                            (true, None) => run = Some(k),
                            (false, Some(k0)) => {
                                lazy_shades(l, i, (a, k0, k), slots, &mut shades);
                                run = None;
                            }
                            _ => {}
                        }
                    }
                }
                if let (Some(l), Some(slots), Some(k0)) = (lazy, slots, run) {
                    lazy_shades(l, i, (a, k0, b - a), slots, &mut shades);
                }
                out.push_ray(&ray, &shades, &self.id_masks, self.pad);
            }
            out
        };
        // A sixty-fourth of the rows at a time: about a millisecond on the CT head.
        let n = pixels.div_ceil(w);
        let block = n.div_ceil(FILTER_BLOCKS).max(1);
        let mut rows: Vec<RowPieces<T>> = Vec::with_capacity(n);
        for start in (0..n).step_by(block) {
            if stop() {
                return None;
            }
            let end = (start + block).min(n);
            rows.par_extend((start..end).into_par_iter().map(row));
        }
        Some(concat(rows, self.pad, shaded))
    }
}

/// The POLY dictionary: the longest distinct POLYs of all rows, whole lengths at a time from
/// 128 down, while they fit `budget`; and each row's map from its own POLYs to dictionary ids
/// (`u32::MAX`: not in the dictionary, to be expanded). Rows are merged a length at a time so
/// the POLYs left out, most of them short, are never hashed globally.
fn dictionary(rows: &[RowPolys], budget: usize) -> (Vec<Poly>, Vec<Vec<u32>>) {
    // Each row's POLYs, longest first (a counting sort: lengths are at most 128), and its remap,
    // made in parallel too: it is a write to every fresh page of a few MB.
    let (orders, mut remaps): (Vec<Vec<u32>>, Vec<Vec<u32>>) = rows
        .par_iter()
        .map(|r| {
            // Bucket 128 − length; bucket b starts at `starts[b]`.
            let mut starts = [0u32; 130];
            for p in &r.polys {
                starts[129 - p.2.min(128) as usize] += 1;
            }
            for b in 1..starts.len() {
                starts[b] += starts[b - 1];
            }
            let mut o = vec![0u32; r.polys.len()];
            for (k, p) in r.polys.iter().enumerate() {
                let s = &mut starts[128 - p.2.min(128) as usize];
                o[*s as usize] = k as u32;
                *s += 1;
            }
            (o, vec![u32::MAX; r.polys.len()])
        })
        .unzip();
    let mut at = vec![0usize; rows.len()];
    let mut map: FxHashMap<(i32, i32, u8), u32> = FxHashMap::default();
    let mut polys: Vec<Poly> = Vec::new();
    'levels: for l in (2..=128u8).rev() {
        let before = polys.len();
        // Where each row's POLYs of this length start in its order, to undo the level.
        let level = at.clone();
        for (r, row) in rows.iter().enumerate() {
            let order = &orders[r];
            while let Some(&k) = order.get(at[r]) {
                let key = row.polys[k as usize];
                if key.2 != l {
                    break;
                }
                let next = polys.len() as u32;
                let id = *map.entry(key).or_insert_with(|| {
                    polys.push(Poly {
                        start: key.0,
                        end: key.1,
                        len: key.2,
                    });
                    next
                });
                if polys.len() > budget {
                    // This length does not fit: none of it goes in.
                    polys.truncate(before);
                    for (r, (&from, &to)) in level.iter().zip(&at).enumerate() {
                        for &k in &orders[r][from..to] {
                            remaps[r][k as usize] = u32::MAX;
                        }
                    }
                    break 'levels;
                }
                remaps[r][k as usize] = id;
                at[r] += 1;
            }
        }
    }
    (polys, remaps)
}

/// Pass 2 of [`Pieces::build`]: final ids, expanding POLYs without a dictionary entry.
struct Assemble<'a> {
    /// Bin mask of each piece id.
    masks: &'a [u64],
    dmin: i32,
    dlen: u32,
    runs: &'a RunImage,
    pad: Option<u32>,
    /// The pairs, if any, to replace in each ray.
    lookup: Option<&'a Lookup>,
}

impl Assemble<'_> {
    /// Pixel `i`'s ids before pairing: samples, and POLYs by dictionary id or expanded.
    /// `next` numbers the POLYs within the row (see [`RowPolys`]), `remap` maps that number to
    /// a dictionary id.
    fn ray_ids(&self, i: usize, remap: &[u32], next: &mut usize, out: &mut Vec<u32>) -> Result<()> {
        let (dmin, dlen, runs) = (self.dmin, self.dlen, self.runs);
        let vw = runs.value_width;
        let (first, mut it) =
            Runs::new(runs.density.get(i), vw, (runs.domain.min, runs.domain.max))?;
        if let Some(f) = first {
            out.push((f - dmin) as u32);
        }
        while let Some(r) = it.next_run()? {
            match r {
                Run::Poly { start, end, len } => {
                    match remap.get(*next) {
                        Some(&k) if k != u32::MAX => out.push(dlen + k),
                        _ => out.extend(
                            PolyIter::new(start, end, len as i32).map(|v| (v - dmin) as u32),
                        ),
                    }
                    *next += 1;
                }
                // The stream was validated as it was walked: the values are in range.
                Run::List { bytes, .. } => {
                    vw.extend_offsets(bytes, dmin, out);
                }
            }
        }
        Ok(())
    }

    /// Finds pairs on a sample of the rows, with ids from `first`.
    fn pairs(
        &self,
        rows: &[RowPolys],
        remaps: &[Vec<u32>],
        polys: &[Poly],
        first: u32,
    ) -> Result<(Pairs, Lookup)> {
        let w = self.runs.width as usize;
        let sampled: Vec<(Vec<u32>, Vec<u32>)> = pairs::sampled_rows(rows.len())
            .collect::<Vec<_>>()
            .into_par_iter()
            .map(|y| {
                let mut ids = Vec::with_capacity(rows[y].samples);
                let mut lens = Vec::with_capacity(w);
                let mut next = 0;
                for i in y * w..(y + 1) * w {
                    let before = ids.len();
                    self.ray_ids(i, &remaps[y], &mut next, &mut ids)?;
                    lens.push((ids.len() - before) as u32);
                }
                debug_assert!(remaps[y].is_empty() || next == remaps[y].len());
                Ok((ids, lens))
            })
            .collect::<Result<_>>()?;
        // Value intervals of the ids below the pairs; the pad has none.
        let (dmin, dlen) = (self.dmin, self.dlen as i32);
        let spans: Vec<(i32, i32)> = (0..dlen)
            .map(|k| (dmin + k, dmin + k))
            .chain(
                polys
                    .iter()
                    .map(|p| (p.start.min(p.end), p.start.max(p.end))),
            )
            .chain([(i32::MAX, i32::MIN)])
            .collect();
        Ok(pairs::find(sampled, first, &spans))
    }

    fn run<T: PieceId>(&self, rows: &[RowPolys], remaps: &[Vec<u32>]) -> Result<Stream> {
        let parts: Vec<RowPieces<T>> = rows
            .par_iter()
            .zip(remaps)
            .enumerate()
            .map(|(y, (row, remap))| self.row(y, row, remap))
            .collect::<Result<_>>()?;
        Ok(concat(parts, self.pad, self.runs.shade.is_some()))
    }

    fn row<T: PieceId>(&self, y: usize, row: &RowPolys, remap: &[u32]) -> Result<RowPieces<T>> {
        let shade = self.runs.shade.as_ref();
        let w = self.runs.width as usize;
        let pads = self.pad.map_or(0, |_| (CHUNK - 1) * w);
        let mut out = RowPieces::with_capacity(row.samples + pads, shade.is_some(), w);
        let mut next = 0;
        // One ray's ids and shade factors, in buffers reused along the row and sized for its
        // longest ray (see `ExactCache::bound`).
        let longest = row.longest;
        let shading = if shade.is_some() { longest } else { 0 };
        let (mut diffuse, mut specular) =
            (Vec::with_capacity(shading), Vec::with_capacity(shading));
        let mut shades = Vec::with_capacity(shading);
        let mut ray = Vec::with_capacity(longest);
        for i in y * w..(y + 1) * w {
            ray.clear();
            self.ray_ids(i, remap, &mut next, &mut ray)?;
            let n = match self.lookup {
                Some(l) => l.replace(&mut ray),
                None => ray.len(),
            };
            shades.clear();
            if let Some(sh) = shade {
                decode_shades(sh.diffuse.get(i), &mut diffuse)?;
                decode_shades(sh.specular.get(i), &mut specular)?;
                if diffuse.len() != n || specular.len() != n {
                    return Err(Error::Invalid(
                        "shade runs do not match the density runs".into(),
                    ));
                }
                shades.extend(diffuse.iter().zip(&specular).map(|(&a, &b)| [a, b]));
            }
            out.push_ray(&ray[..n], &shades, self.masks, self.pad);
        }
        // Every POLY of the row was numbered as in the first pass.
        debug_assert!(remap.is_empty() || next == remap.len());
        Ok(out)
    }
}

/// Appends the shades of pixel `i`'s samples `k0..k1` (its pieces from `a`) to `out`, shading
/// those not shaded yet into their slots.
fn lazy_shades(
    l: &LazyShading<'_>,
    i: usize,
    (a, k0, k1): (usize, usize, usize),
    slots: &[std::sync::atomic::AtomicU16],
    out: &mut Vec<[u8; 2]>,
) {
    let Some(slots) = slots.get(a + k0..a + k1) else {
        return;
    };
    l.fill(i, k0, slots);
    out.extend(slots.iter().map(|s| {
        let v = s.load(std::sync::atomic::Ordering::Relaxed);
        [(v >> 8) as u8, v as u8]
    }));
}

/// Decodes one ray's stream of 8-bit shade factors into `out`.
fn decode_shades(bytes: &[u8], out: &mut Vec<u8>) -> Result<()> {
    out.clear();
    let (first, mut it) = Runs::new(bytes, crate::codec::Width::U8, (0, 255))?;
    out.extend(first.map(|f| f as u8));
    while let Some(r) = it.next_run()? {
        match r {
            Run::Poly { start, end, len } => {
                out.extend(PolyIter::new(start, end, len as i32).map(|v| v as u8))
            }
            Run::List { bytes, .. } => out.extend_from_slice(bytes),
        }
    }
    Ok(())
}

/// Whether a cache may have pair entries: unshaded, with a dictionary, and with 16-bit ids
/// left after the LUT.
fn pairs_possible(shaded: bool, budget: usize, domain: u64) -> bool {
    !shaded && budget > 0 && domain + 1 < 1 << 16
}

/// Entries a cache needs: with 16-bit ids, all 65536 (see [`State::entries`]).
fn entry_slots(p: &Pieces) -> usize {
    match p.stream.ids {
        Ids::U16(_) => 1 << 16,
        Ids::U32(_) => p.dlen as usize + p.polys.len() + p.pad.map_or(0, |_| 1),
    }
}

/// `[r, g, b, α]` as `[r, g, b, 1 − α]`.
#[inline(always)]
fn transmittance_form(e: [f32; 4]) -> Vec4 {
    Vec4::new(e[0], e[1], e[2], 1.0 - e[3])
}

// Subnormal floats cost a microcode assist per operation that makes or reads one. A TF that
// makes a value nearly opaque gives its entry a transmittance like 1e-6, and a few of them
// in a chunk multiply to a subnormal: the bonsai's opaque TF ran 20% slower for it. So an
// entry's transmittance below 2^-12 is flushed to zero, and its colour lanes below 2^-30: a
// product of zeros is fast, and a chunk's quarter of eight entries stays normal. Joining
// quarters can still underflow in the chunk where a ray ends, but raising every quarter to a
// floor cost semi-transparent frames 5% for no measured gain. A flushed transmittance moves
// a pixel by less than 2^-12, far below 1/255: a piece that lets less than 2^-12 through ends
// the ray under any early termination threshold below 1 − 2^-12, and with none, what is
// behind it is weighted by less than 2^-12. A flushed colour lane loses less than 2^-30 per
// piece, which stays below 1/255 for rays of up to 4 million pieces.
const ENTRY_FLOOR: Vec4 = Vec4::new(TINY, TINY, TINY, 1.0 / 4096.0);
/// 2^-30.
const TINY: f32 = 1.0 / 1_073_741_824.0;

/// `e` with its lanes below `floor` set to zero (all lanes are non-negative).
#[inline(always)]
fn flush(e: Vec4, floor: Vec4) -> Vec4 {
    Vec4::select(e.cmpge(floor), e, Vec4::ZERO)
}

/// An entry: `e` in transmittance form, flushed.
#[inline(always)]
fn entry(e: [f32; 4]) -> Vec4 {
    flush(transmittance_form(e), ENTRY_FLOOR)
}

/// Front-to-back compositing of pieces in transmittance form. The transmittance is kept in
/// every lane, so one vector multiply gives both the colour to add and, in its last lane, the
/// next transmittance: the loop carries one multiply and one shuffle. The accumulated colour's
/// last lane is unused.
#[derive(Clone, Copy)]
struct TAccum {
    c: Vec4,
    t: Vec4,
}

impl TAccum {
    #[inline(always)]
    fn new() -> Self {
        TAccum {
            c: Vec4::ZERO,
            t: Vec4::ONE,
        }
    }
    #[inline(always)]
    fn add(&mut self, e: Vec4) {
        let p = self.t * e;
        self.c += p;
        self.t = Vec4::splat(p.w);
    }
    #[inline(always)]
    fn then(&mut self, b: &TAccum) {
        self.c += self.t * b.c;
        self.t *= b.t;
    }
    /// Accumulated opacity.
    #[inline(always)]
    fn alpha(&self) -> f32 {
        1.0 - self.t.w
    }
    /// The opacity after a piece (in transmittance form) would be added.
    #[inline(always)]
    fn alpha_with(&self, e: Vec4) -> f32 {
        1.0 - self.t.w * e.w
    }
    /// Everything accumulated as one piece in transmittance form.
    #[inline(always)]
    fn piece(&self) -> Vec4 {
        self.c.truncate().extend(self.t.w)
    }
    /// Premultiplied colour and opacity.
    #[inline(always)]
    fn rgba(&self) -> [f32; 4] {
        [self.c.x, self.c.y, self.c.z, 1.0 - self.t.w]
    }
}

/// What lazily shaded run images need to shade a sample when a ray first reaches it.
pub(crate) struct LazyShading<'a> {
    pub sampler: &'a crate::sampler::Sampler<'a>,
    pub view: &'a crate::camera::View,
    pub shader: &'a crate::shading::Shader,
    pub runs: &'a RunImage,
}

impl LazyShading<'_> {
    /// Fills the empty slots of pixel `pixel`'s samples `from..from + slots.len()` (counted
    /// from the ray's first sample) with their shades.
    fn fill(&self, pixel: usize, from: usize, slots: &[std::sync::atomic::AtomicU16]) {
        use crate::runimage::{LazyShades, unit_to_u8};
        use std::sync::atomic::Ordering::Relaxed;
        let w = self.runs.width.max(1);
        let Some(seg) = self.runs.segments.get(pixel) else {
            return;
        };
        let mut ray = None;
        let mut grads = Vec::new();
        let mut j = 0;
        while j < slots.len() {
            if slots[j].load(Relaxed) != LazyShades::EMPTY {
                j += 1;
                continue;
            }
            // A run of empty slots, shaded four samples at a time.
            let end = slots[j..]
                .iter()
                .position(|s| s.load(Relaxed) != LazyShades::EMPTY)
                .map_or(slots.len(), |n| j + n);
            let ray = ray.get_or_insert_with(|| self.view.ray(pixel as u32 % w, pixel as u32 / w));
            grads.clear();
            self.sampler
                .gradients(ray, seg.first + (from + j) as i64, end - j, &mut grads);
            for (slot, &g) in slots[j..end].iter().zip(&grads) {
                let (d, s) = self.shader.factors(g);
                slot.store(
                    ((unit_to_u8(d) as u16) << 8) | unit_to_u8(s) as u16,
                    Relaxed,
                );
            }
            j = end;
        }
    }
}

/// What the cache keeps between frames.
struct State {
    lut: Lut,
    coefficients: Option<Coefficients>,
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
    /// The last zero set a filtered stream was considered for and not made.
    rejected: Option<Vec<u64>>,
    /// Filtered streams made so far: the next one's key.
    filters_made: u32,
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
    pub(crate) fn build(runs: &RunImage, budget: usize) -> Result<Self> {
        // The cache, like the run image, stays within the build's memory limit.
        let (need, free) = (
            Self::bound(runs, budget),
            runs.options
                .max_bytes
                .saturating_sub(runs.stats.total_bytes()),
        );
        if need > free {
            return Err(Error::Invalid(format!(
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
            pieces: Pieces::build(runs, budget)?,
            state: None,
            spare: None,
            lazy_done: None,
            room: free - need - if filterable { filter } else { 0 },
            filtered: None,
            filterable,
            rejected: None,
            filters_made: 0,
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
            // Per pixel: offsets, masks and chunk offsets, and its last chunk's length.
            bytes: pieces * id + samples * shade + chunks * 8 + pixels * 25,
            polys,
            dictionary,
            slots,
            shade,
            chunks,
        }
    }

    /// An upper bound of the bytes filtered streams add: one kept while the next is made, in
    /// rows and then joined; each id's flag; the zero sets.
    fn filter_bound(runs: &RunImage, budget: usize) -> u64 {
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
        if self.rejected.as_deref() == Some(&target[..]) || target.iter().all(|&z| z == 0) {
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
            self.rejected = Some(target.clone());
            return Some(keep);
        }
        self.filters_made += 1;
        self.rejected = None;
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
        // New coefficients change every shaded composite: start afresh.
        if self.state.as_ref().is_some_and(|s| s.coefficients != coef) {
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
                return Err(Error::Invalid(format!(
                    "a second transfer function's composites need {} MiB, over the {} MiB \
                     the memory limit leaves",
                    need >> 20,
                    self.room >> 20
                )));
            }
        }
        let mut state = self.state.take().unwrap_or_else(|| State {
            coefficients: coef,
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

/// Value bins of a frame: where the TF changed since the last frame, and where it is not
/// transparent.
#[derive(Clone, Copy)]
struct Bins {
    changed: u64,
    visible: u64,
}

/// Recomposites every pixel whose ray meets the changed bins, rows in parallel; returns how
/// many, and how many pieces were composited.
#[allow(clippy::too_many_arguments)]
fn composite_rows<T: PieceId>(
    p: &Pieces,
    s: &Stream,
    ids: &[T],
    state: &mut State,
    cls: &impl Classify<T>,
    ert: f32,
    bins: Bins,
) -> (usize, usize) {
    let wu = state.image.width as usize;
    let h = state.image.height as usize;
    // Each row's chunk cache as its own slice, so rows can run in parallel.
    let mut chunk_rows = Vec::with_capacity(h);
    let mut rest = &mut state.chunks[..];
    for y in 0..h {
        let len = (s.chunk_off[(y + 1) * wu] - s.chunk_off[y * wu]) as usize;
        let (row, tail) = rest.split_at_mut(len);
        chunk_rows.push(row);
        rest = tail;
    }
    // Padded streams: where ids start (see `ids_at`).
    let lead = p.pad.and(s.offsets.first()).map(|&l| l as usize);
    let count = std::sync::atomic::AtomicUsize::new(0);
    let walked = std::sync::atomic::AtomicUsize::new(0);
    state
        .image
        .pixels
        .par_chunks_mut(wu)
        .zip(state.reach.par_chunks_mut(wu))
        .zip(chunk_rows.into_par_iter())
        .enumerate()
        .for_each(|(y, ((row, rrow), crow))| {
            let (mut n, mut pieces) = (0, 0);
            let base = s.chunk_off[y * wu] as usize;
            // Only the pixels from the row's first ray with chunks to its last.
            let (x0, x1) = occupied(&s.chunk_off[y * wu..=(y + 1) * wu]);
            for (x, px) in row.iter_mut().enumerate().take(x1).skip(x0) {
                let i = y * wu + x;
                prefetch_ray(s, ids, cls, (i + AHEAD, rrow.get(x + AHEAD)), (lead, bins));
                let Some(reach) = rrow.get_mut(x) else {
                    break;
                };
                if s.masks[i] & bins.changed == 0 {
                    continue;
                }
                n += 1;
                let (c0, c1) = (s.chunk_off[i] as usize, s.chunk_off[i + 1] as usize);
                let (Some(first), Some(end)) = (ids_at(s, lead, i), ids_at(s, lead, i + 1)) else {
                    continue;
                };
                let ray = &ids[first..end];
                let masks = &s.chunk_masks[c0..c1];
                let chunks = &mut crow[c0 - base..c1 - base];
                let ray = Ray {
                    ids: ray,
                    all: ids,
                    first,
                    pixel: i,
                    chunk0: c0,
                    tail: s.tails.get(i).map_or(CHUNK, |&t| t as usize),
                };
                *px = exact_pixel(p, ray, (masks, chunks, reach), cls, ert, bins, &mut pieces);
            }
            count.fetch_add(n, std::sync::atomic::Ordering::Relaxed);
            walked.fetch_add(pieces, std::sync::atomic::Ordering::Relaxed);
        });
    (count.into_inner(), walked.into_inner())
}

/// The pixels `x0..x1` of a row from its first ray with chunks to its last, from the row's
/// chunk offsets (one per pixel and one past the last). The pixels around them hold rays
/// that miss the volume or whose every piece is left out of a filtered stream; not even
/// looking at their masks made frames 2–15% faster (most on neghip, whose 64³ volume fills
/// a fraction of the 512² image).
fn occupied(offsets: &[u64]) -> (usize, usize) {
    let (Some(&start), Some(&end)) = (offsets.first(), offsets.last()) else {
        return (0, 0);
    };
    let w = offsets.len() - 1;
    // Pixel x has chunks when offsets[x + 1] > offsets[x].
    let x0 = offsets[1..].partition_point(|&o| o <= start);
    let x1 = offsets[..w].partition_point(|&o| o < end);
    (x0, x1.max(x0))
}

/// How a piece is classified, in transmittance form: unshaded pieces are entries (the LUT
/// and the dictionary); shaded ones are LUT samples lit by their stored shade.
trait Classify<T>: Sync {
    /// Colour and transmittance of the piece at index `k` of the id array, whose id is `id`.
    fn get(&self, k: usize, id: T) -> Vec4;
    /// Asks for the shade of the piece at index `k`, which a ray reaches soon. Shades are a
    /// second stream beside the ids, read with the same gaps: prefetched like the ids, shaded
    /// frames were 2-9% faster with the semi-transparent TF on the CT head and the bonsai and
    /// 25-37% with the opaque one (in one process on one thread, eager and lazy shades).
    #[inline(always)]
    fn prefetch(&self, _k: usize) {}
    /// Makes chunk `chunk`, pieces `base..base + len` of pixel `pixel` (whose pieces start
    /// at `first`), ready to be classified: lazily shaded samples are shaded here.
    #[inline(always)]
    fn ensure(&self, _chunk: usize, _pixel: usize, _first: usize, _base: usize, _len: usize) {}
}

/// Entries for 16-bit ids: every id is in range, so no bounds check.
struct Plain16<'a>(&'a [Vec4; 1 << 16]);

impl Classify<u16> for Plain16<'_> {
    #[inline(always)]
    fn get(&self, _k: usize, id: u16) -> Vec4 {
        self.0[id as usize]
    }
}

struct Plain32<'a>(&'a [Vec4]);

impl Classify<u32> for Plain32<'_> {
    #[inline(always)]
    fn get(&self, _k: usize, id: u32) -> Vec4 {
        self.0[id as usize]
    }
}

/// Shaded pieces: `rgb·(ka + kd·diffuse) + ks·specular·α`, clamped to α (as
/// [`crate::shading::shade`]), with the two shade factors looked up per byte.
struct Lit<'a> {
    /// Per LUT entry, `[r, g, b, α − 1]` and `[α, α, α, 2]`: with the opacity lanes below, a
    /// piece is `min(e·D + a·S, a)`, the opacity lane coming out as `1 − α` (the 2 is above any
    /// transmittance, so the clamp leaves it). Four vector operations per piece, against six
    /// when `a` is splatted from the entry and `1 − α` added after: shaded frames 13–21%
    /// faster on the CT head and the bonsai with the semi-transparent TF, 5–8% with the
    /// opaque one.
    lut: Vec<[Vec4; 2]>,
    shades: &'a [[u8; 2]],
    /// Per diffuse byte: (ka + kd·d) in the colour lanes, −1 in the opacity lane.
    diffuse: [Vec4; 256],
    /// Per specular byte: ks·s in the colour lanes, 0 in the opacity lane.
    specular: [Vec4; 256],
}

impl<'a> Lit<'a> {
    fn new(lut: &[[f32; 4]], shades: &'a [[u8; 2]], c: Coefficients) -> Self {
        let f = |k: usize| k as f32 / 255.0;
        Lit {
            // `α − 1` is `−(1 − α)` exactly, so the opacity lane is as before.
            lut: lut
                .iter()
                .map(|&[r, g, b, a]| [Vec4::new(r, g, b, a - 1.0), Vec4::new(a, a, a, 2.0)])
                .collect(),
            shades,
            diffuse: std::array::from_fn(|k| {
                let m = c.ambient + c.diffuse * f(k);
                Vec4::new(m, m, m, -1.0)
            }),
            specular: std::array::from_fn(|k| {
                let s = c.specular * f(k);
                Vec4::new(s, s, s, 0.0)
            }),
        }
    }
}

impl Lit<'_> {
    #[inline(always)]
    fn lit(&self, id: usize, d: u8, s: u8) -> Vec4 {
        let Some(&[e, a]) = self.lut.get(id) else {
            return Vec4::W;
        };
        (e * self.diffuse[d as usize] + a * self.specular[s as usize]).min(a)
    }
}

impl<T: PieceId> Classify<T> for Lit<'_> {
    #[inline(always)]
    fn get(&self, k: usize, id: T) -> Vec4 {
        let [d, s] = self.shades[k];
        self.lit(id.idx(), d, s)
    }
    #[inline(always)]
    fn prefetch(&self, k: usize) {
        prefetch(self.shades.get(k..).unwrap_or(&[]));
    }
}

/// Lazily shaded samples: the shade of a sample is computed from the volume the first time
/// a chunk holding it is composited, and kept in the run image's slots. Whole chunks are
/// shaded at once, so one flag per chunk says they are done; chunks that stay transparent
/// are never shaded.
struct LazyLit<'a> {
    lit: Lit<'a>,
    slots: &'a [std::sync::atomic::AtomicU16],
    ctx: &'a LazyShading<'a>,
    /// Per chunk: all its samples are shaded.
    done: &'a [std::sync::atomic::AtomicBool],
}

impl<T: PieceId> Classify<T> for LazyLit<'_> {
    #[inline(always)]
    fn get(&self, k: usize, id: T) -> Vec4 {
        let f = self
            .slots
            .get(k)
            .map_or(0, |s| s.load(std::sync::atomic::Ordering::Relaxed));
        self.lit.lit(id.idx(), (f >> 8) as u8, f as u8)
    }

    #[inline(always)]
    fn prefetch(&self, k: usize) {
        prefetch(self.slots.get(k..).unwrap_or(&[]));
    }

    fn ensure(&self, chunk: usize, pixel: usize, first: usize, base: usize, len: usize) {
        use std::sync::atomic::Ordering::Relaxed;
        let Some(done) = self.done.get(chunk) else {
            return;
        };
        if done.load(Relaxed) {
            return;
        }
        done.store(true, Relaxed);
        if let Some(slots) = self.slots.get(base..base + len) {
            self.ctx.fill(pixel, base - first, slots);
        }
    }
}

/// One ray's piece ids and where they start in the whole id array.
#[derive(Clone, Copy)]
struct Ray<'a, T> {
    ids: &'a [T],
    /// Every ray's ids, to prefetch from.
    all: &'a [T],
    first: usize,
    pixel: usize,
    /// Index of the ray's first chunk among all chunks.
    chunk0: usize,
    /// Pieces in the ray's last chunk before the pad.
    tail: usize,
}

/// One ray from cached pieces, combining cached chunk composites.
///
/// A chunk's cached composite is valid while the TF keeps its values on the chunk's bins:
/// chunks meeting the changed bins are recomputed when the ray reaches them. Chunks behind
/// where the ray ended are left as they are, and its [`Reach`] keeps the bins changed since.
/// A chunk outside the visible bins is transparent and is skipped without a look at its
/// cache. It cannot become visible again without a change of its bins, and in that frame it
/// is either reached (and recomputed, as stale) or behind the stop (and in the pending bins),
/// so its cached value is never used stale.
#[inline]
#[allow(clippy::too_many_arguments)]
fn exact_pixel<T: PieceId>(
    p: &Pieces,
    ray: Ray<'_, T>,
    (masks, chunks, reach): (&[u64], &mut [Vec4], &mut Reach),
    cls: &impl Classify<T>,
    ert: f32,
    bins: Bins,
    pieces: &mut usize,
) -> [f32; 4] {
    let mut acc = TAccum::new();
    let from = reach.from as usize;
    let behind = bins.changed | reach.pending;
    let mut end = None;
    let mut first = None;
    let last = chunks.len().wrapping_sub(1);
    for (k, ((c, &m), piece)) in chunks
        .iter_mut()
        .zip(masks)
        .zip(ray.ids.chunks(CHUNK))
        .enumerate()
    {
        if m & bins.visible == 0 {
            continue;
        }
        first.get_or_insert(k);
        let stale = m & if k < from { bins.changed } else { behind } != 0;
        // Pieces of the chunk before the pad: all but in a ray's last chunk.
        let len = if k == last { ray.tail } else { CHUNK };
        let base = ray.first + k * CHUNK;
        prefetch(ray.all.get(base + PREFETCH * CHUNK..).unwrap_or(&[]));
        cls.prefetch(base + PREFETCH * CHUNK);
        // The composite stays in a register: reading it back from the cache right after
        // storing it would stall on store forwarding.
        let (v, parts) = if stale || c.w.is_nan() {
            cls.ensure(ray.chunk0 + k, ray.pixel, ray.first, base, piece.len());
            *pieces += len.min(piece.len());
            if k + 1 == from && (reach.at as usize) < WALK {
                // The ray ended early in this chunk last time and likely does again: walking
                // its pieces up to the end costs less than compositing all of them and then
                // walking to the end anyway. The chunk's composite stays to be computed.
                c.w = f32::NAN;
                let mut a = acc;
                let ended = walk(p, cls, (base, piece), ert, &mut a);
                acc = a;
                if let Some(at) = ended {
                    end = Some((k + 1, at));
                    break;
                }
                continue;
            }
            let (v, parts) = chunk_composite(cls, base, piece, len);
            *c = v;
            (v, Some(parts))
        } else {
            (*c, None)
        };
        if v.w >= 1.0 {
            continue;
        }
        if acc.alpha_with(v) >= ert {
            // Rounding may leave the ray just short; then it goes on with the next chunk.
            let piece = &piece[..len.min(piece.len())];
            if let Some(at) = finish_chunk(p, cls, (base, piece, parts), ert, &mut acc) {
                end = Some((k + 1, at));
                break;
            }
            continue;
        }
        acc.add(v);
    }
    let mut next = match end {
        Some(end) => reach.stopped(end, bins.changed, (chunks, masks)),
        None => Reach::WHOLE,
    };
    next.first = first.map_or(0, |k| k.min(255) as u8);
    *reach = next;
    acc.rgba()
}

/// A ray that ended before this piece of its last chunk in the frame before walks that chunk
/// piece by piece instead of compositing it first.
const WALK: usize = 16;

/// How many chunks ahead of the one being composited its ids are prefetched.
const PREFETCH: usize = 16;

/// How many pixels ahead of the one being composited the start of its ray is prefetched.
const AHEAD: usize = 2;

/// Asks for the ids of pixel `i`'s ray from chunk `first`, where it started in the last frame
/// that composited it: a ray's first chunks are far from where the last ray stopped reading
/// when rays end early or skip transparent chunks, and the chunk-ahead prefetch of the ray
/// before cannot know where they are. Remembering the chunk costs less than looking for it
/// among the ray's chunk masks: 2–8% faster frames than that search on the CT head, the
/// bonsai and neghip, both TFs. (The first [`AHEAD`] pixels a row walks go without.) The
/// pixel's reach is read only once its mask says its ray is recomposited: most pixels'
/// rays are not, and their reaches would take memory traffic of their own.
#[inline(always)]
fn prefetch_ray<T: PieceId>(
    s: &Stream,
    ids: &[T],
    cls: &impl Classify<T>,
    (i, reach): (usize, Option<&Reach>),
    (lead, bins): (Option<usize>, Bins),
) {
    if s.masks.get(i).is_none_or(|&m| m & bins.changed == 0) {
        return;
    }
    if let (Some(start), Some(r)) = (ids_at(s, lead, i), reach) {
        let at = start + r.first as usize * CHUNK;
        prefetch(ids.get(at..).unwrap_or(&[]));
        prefetch(ids.get(at + CHUNK..).unwrap_or(&[]));
        cls.prefetch(at);
        cls.prefetch(at + CHUNK);
    }
}

/// Where pixel `i`'s ids start in the stream `s` (`i` one past the last pixel: where they
/// end). Padded rays are whole chunks back to back from `lead`, found from the chunk
/// offsets the frame reads anyway; unpadded ones (`lead` none) from the id offsets.
#[inline(always)]
fn ids_at(s: &Stream, lead: Option<usize>, i: usize) -> Option<usize> {
    match lead {
        Some(l) => s.chunk_off.get(i).map(|&c| l + c as usize * CHUNK),
        None => s.offsets.get(i).map(|&o| o as usize),
    }
}

/// Asks for the cache line at the start of `ids`, which a ray reaches soon: rays skip their
/// transparent chunks, and the gaps defeat the hardware's stream prefetcher.
#[inline(always)]
fn prefetch<T>(ids: &[T]) {
    #[cfg(target_arch = "x86_64")]
    if !ids.is_empty() {
        // SAFETY: a prefetch is only a hint; it never faults, and the address is in bounds.
        unsafe {
            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
                ids.as_ptr().cast(),
            )
        };
    }
}

/// The composite of one chunk of pieces starting at index `base` in transmittance form, and
/// the accumulators of its parts. The parts are four independent multiply chains, joined at
/// the end; a ray that ends in the chunk starts from them. Only the first `len` pieces count:
/// a ray's last chunk runs four chains of a quarter of its pieces each, not of its pad (or,
/// unpadded, with up to three transparent slots). On the filtered streams, where rays are a
/// few chunks long, the pad was a third of the pieces composited on the CT head and nearly
/// half on the bonsai; stopping at it made frames 3–11% faster on the bonsai and 10–26%
/// faster shaded (A/B in one process).
#[inline(always)]
fn chunk_composite<T: PieceId>(
    cls: &impl Classify<T>,
    base: usize,
    piece: &[T],
    len: usize,
) -> (Vec4, Parts) {
    const Q: usize = CHUNK / 4;
    let mut a = [TAccum::new(); 4];
    let len = len.min(piece.len());
    let q = len.div_ceil(4);
    match <&[T; CHUNK]>::try_from(piece) {
        Ok(p) if q == Q => {
            for k in 0..Q {
                for (j, aj) in a.iter_mut().enumerate() {
                    let at = j * Q + k;
                    aj.add(cls.get(base + at, p[at]));
                }
            }
        }
        // Padded: the pad is transparent and in the chunk, so the chains may run into it.
        Ok(p) => {
            for k in 0..q {
                for (j, aj) in a.iter_mut().enumerate() {
                    let at = (j * q + k) & (CHUNK - 1);
                    aj.add(cls.get(base + at, p[at]));
                }
            }
        }
        Err(_) => {
            let last = len.saturating_sub(1);
            for k in 0..q {
                for (j, aj) in a.iter_mut().enumerate() {
                    let at = j * q + k;
                    let i = at.min(last);
                    let e = cls.get(base + i, piece[i]);
                    aj.add(if at <= last { e } else { Vec4::W });
                }
            }
        }
    }
    let parts = Parts { acc: a, len: q };
    // Joined as a tree: two levels of the chain instead of three. The parts are returned as
    // accumulators: only a ray that ends in the chunk uses them, and converting them to
    // pieces for every chunk would cost more than the join.
    let [mut a0, a1, mut a2, a3] = a;
    a0.then(&a1);
    a2.then(&a3);
    a0.then(&a2);
    (a0.piece(), parts)
}

/// The accumulators of a chunk's four parts, each of `len` pieces (the last may be shorter).
#[derive(Clone, Copy)]
struct Parts {
    acc: [TAccum; 4],
    len: usize,
}

/// The composite of `ids` (starting at index `base`) in one multiply chain.
#[inline(always)]
fn chain<T: PieceId>(cls: &impl Classify<T>, base: usize, ids: &[T]) -> TAccum {
    let mut a = TAccum::new();
    for (k, &id) in ids.iter().enumerate() {
        a.add(cls.get(base + k, id));
    }
    a
}

/// Composites a chunk in which the ray becomes opaque: whole parts of it while they leave the
/// ray short of `ert`, then the part that ends it piece by piece. The piece that ends the ray
/// is expanded so the ray stops at the same sample as when every sample is decoded.
#[inline]
fn finish_chunk<T: PieceId>(
    p: &Pieces,
    cls: &impl Classify<T>,
    (base, ids, parts): (usize, &[T], Option<Parts>),
    ert: f32,
    acc: &mut TAccum,
) -> Option<usize> {
    // A local copy stays in registers; `acc` itself would live in memory, and the piece by
    // piece loop below would wait on a store and a reload for every piece.
    let mut a = *acc;
    let ended = finish_parts(p, cls, (base, ids, parts), ert, &mut a);
    *acc = a;
    ended
}

#[inline(always)]
fn finish_parts<T: PieceId>(
    p: &Pieces,
    cls: &impl Classify<T>,
    (base, ids, parts): (usize, &[T], Option<Parts>),
    ert: f32,
    acc: &mut TAccum,
) -> Option<usize> {
    // The parts as the chunk was composited; a cached chunk is split the same way.
    let part_len = parts.map_or(ids.len().div_ceil(4), |p| p.len).max(1);
    for (j, part) in ids.chunks(part_len).enumerate() {
        let at = base + j * part_len;
        // The quarters' composites when the chunk was just composited, else anew.
        let q = parts
            .and_then(|q| q.acc.get(j).copied())
            .unwrap_or_else(|| chain(cls, at, part));
        if 1.0 - acc.t.w * q.t.w < ert {
            acc.then(&q);
            continue;
        }
        if let Some(k) = walk(p, cls, (at, part), ert, acc) {
            return Some(j * part_len + k);
        }
        // Rounding left the ray just short: on with the next part.
    }
    None
}

/// Adds `ids` (starting at index `at`) to `acc` piece by piece, up to the sample that ends the
/// ray; returns the index of the piece that holds it, if one does.
#[inline(always)]
fn walk<T: PieceId>(
    p: &Pieces,
    cls: &impl Classify<T>,
    (at, ids): (usize, &[T]),
    ert: f32,
    acc: &mut TAccum,
) -> Option<usize> {
    for (k, &id) in ids.iter().enumerate() {
        // A transparent piece is added like any other: skipping it would be a branch that
        // mispredicts wherever transparent and visible values mix.
        let t = cls.get(at + k, id);
        if acc.alpha_with(t) >= ert {
            // A single sample (most pieces of noisy data) goes in here; only POLYs and pairs
            // need `expand`.
            let ended = if id.idx() < p.dlen as usize {
                acc.add(t);
                acc.alpha() >= ert
            } else {
                expand(p, cls, id.idx(), ert, acc)
            };
            if ended {
                return Some(k);
            }
            // Rounding left the ray just short: the piece is in, on with the next.
            continue;
        }
        acc.add(t);
    }
    None
}

/// Adds the piece `id` (whose composite would end the ray) to `acc` sample by sample up to
/// the sample that ends it: a pair through its children, a POLY through its samples.
/// Returns whether the ray ended (composited part by part, rounding can leave it just short,
/// and then the whole piece is in).
///
/// Rays that end early end in a pair or a POLY in every frame. Walked by recursion, with the
/// accumulator passed and returned by value (through memory), this was a fifth of the
/// bonsai's opaque frames; with a stack and the accumulator in registers those frames are
/// 7–14% faster and the CT head's 4–6% (A/B in one process, one thread).
fn expand<T: PieceId>(
    p: &Pieces,
    cls: &impl Classify<T>,
    id: usize,
    ert: f32,
    acc: &mut TAccum,
) -> bool {
    // A local copy stays in registers (see `finish_chunk`).
    let mut a = *acc;
    // The pieces of `id`'s pair tree depth first, leftmost first, each added whole while it
    // leaves the ray short of `ert`. Pairs nest at most a few deep (one level per round of
    // pairing), so a small stack holds what is left to visit. Only unshaded caches have pairs
    // and dictionary POLYs, and their classification does not depend on the piece's place.
    let mut stack = [0u32; 16];
    stack[0] = id as u32;
    let mut n = 1;
    let mut ended = false;
    'tree: while n > 0 {
        n -= 1;
        let id = stack[n] as usize;
        let e = cls.get(0, T::from_u32(id as u32));
        if a.alpha_with(e) < ert {
            a.add(e);
            continue;
        }
        if let Some([x, y]) = p.pairs.children_of(id) {
            if n + 2 <= stack.len() {
                stack[n] = y;
                stack[n + 1] = x;
                n += 2;
                continue;
            }
            // Deeper than pairing nests: cannot happen; the pair goes in whole.
            a.add(e);
            ended = a.alpha() >= ert;
            break;
        }
        if let Some(q) = id.checked_sub(p.dlen as usize).and_then(|k| p.polys.get(k)) {
            for v in PolyIter::new(q.start, q.end, q.len as i32) {
                a.add(cls.get(0, T::from_u32((v - p.dmin) as u32)));
                if a.alpha() >= ert {
                    ended = true;
                    break 'tree;
                }
            }
            continue;
        }
        a.add(e);
        if a.alpha() >= ert {
            ended = true;
            break;
        }
    }
    *acc = a;
    ended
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
        let mut cache = ExactCache::build(&runs, DICTIONARY_BUDGET).unwrap();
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
        assert_eq!(occupied(&[5, 5, 7, 7, 9, 9, 9]), (1, 4));
        assert_eq!(occupied(&[0, 1, 1, 2]), (0, 3));
        assert_eq!(occupied(&[3, 3, 3]), (2, 2));
        assert_eq!(occupied(&[4]), (0, 0));
        assert_eq!(occupied(&[]), (0, 0));
    }

    #[test]
    fn bin_masks_cover_their_interval() {
        assert_eq!(bin_mask(0, 256, 0, 0), 1);
        assert_eq!(bin_mask(0, 256, 0, 255), u64::MAX);
        assert_eq!(bin_mask(0, 256, 8, 15), 0b1100);
        assert_eq!(bin_mask(-1024, 4096, -1024, -961), 1);
    }
}
