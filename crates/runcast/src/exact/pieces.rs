//! Rays flattened into pieces: the dictionary of POLYs, the id streams with their chunk
//! masks, and the filtered copies without transparent pieces.

use super::*;

/// A piece id as stored: 16 bits when the LUT and dictionary fit, else 32.
pub(super) trait PieceId: Copy + Send + Sync + 'static {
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

pub(super) enum Ids {
    U16(Vec<u16>),
    U32(Vec<u32>),
}

/// One distinct POLY of the dictionary.
#[derive(Clone, Copy)]
pub(super) struct Poly {
    pub(super) start: i32,
    pub(super) end: i32,
    pub(super) len: u8,
}

/// Every ray's pieces in one id array, grouped in chunks with the value bins they touch: a
/// cache's full stream, or a copy of it without the pieces that are transparent under the TF
/// (see [`Filtered`]).
pub(super) struct Stream {
    pub(super) ids: Ids,
    /// Shaded run images: each piece's (diffuse, specular) shade, all pieces being samples.
    pub(super) shades: Option<Vec<[u8; 2]>>,
    /// Pixel i's pieces are `offsets[i]..offsets[i + 1]`.
    pub(super) offsets: Vec<u64>,
    /// Per pixel: which of 64 value bins its samples touch.
    pub(super) masks: Vec<u64>,
    /// Pixel i's chunks are `chunk_off[i]..chunk_off[i + 1]`, each with the bins its pieces
    /// touch.
    pub(super) chunk_off: Vec<u64>,
    pub(super) chunk_masks: Vec<u64>,
    /// Per pixel: the pieces in its last chunk before the pad (0 for a ray without pieces).
    pub(super) tails: Vec<u8>,
    /// Per row: the pixels from its first ray with chunks to its last (see [`occupied`]).
    pub(super) spans: Vec<(u32, u32)>,
}

impl Stream {
    pub(super) fn bytes(&self) -> usize {
        let ids = match &self.ids {
            Ids::U16(v) => v.len() * 2,
            Ids::U32(v) => v.len() * 4,
        };
        ids + self.shades.as_ref().map_or(0, |s| s.len() * 2)
            + (self.offsets.len() + self.masks.len() + self.chunk_off.len()) * 8
            + self.chunk_masks.len() * 8
            + self.tails.len()
            + self.spans.len() * 8
    }

    pub(super) fn chunk_count(&self) -> usize {
        self.chunk_masks.len()
    }

    pub(super) fn len(&self) -> usize {
        match &self.ids {
            Ids::U16(v) => v.len(),
            Ids::U32(v) => v.len(),
        }
    }

    /// How many chunks meet the bins `visible`: what a frame composites at most.
    pub(super) fn visible_chunks(&self, visible: u64) -> u64 {
        self.chunk_masks
            .par_chunks(1 << 16)
            .map(|c| c.iter().filter(|&&m| m & visible != 0).count() as u64)
            .sum()
    }
}

/// Flattened runs: each ray a list of piece ids, grouped in chunks.
pub(crate) struct Pieces {
    pub(super) stream: Stream,
    /// The bins each piece id's values touch.
    id_masks: Vec<u64>,
    pub(super) polys: Vec<Poly>,
    /// The LUT index of every sample of every dictionary POLY, POLY after POLY (dictionary
    /// entries are recomputed from these, with no division per POLY).
    pub(super) poly_values: Vec<u32>,
    pub(super) dmin: i32,
    pub(super) dlen: u32,
    /// Shortest POLY with a dictionary entry; shorter ones are expanded into samples.
    min_len: u32,
    /// Lazily shaded: every piece is a sample whose shade is in the run image's lazy slots.
    pub(super) lazy: bool,
    /// Unshaded caches pad every ray's last chunk to [`CHUNK`] pieces with this id, whose
    /// entry stays transparent: every chunk is then one aligned cache line, and the chains of
    /// a last chunk need no bounds checks. Shaded pieces are samples at fixed places in their
    /// shade arrays, so shaded caches are not padded.
    pub(super) pad: Option<u32>,
    /// Frequent adjacent pieces merged into one (unshaded 16-bit caches): ids after the pad.
    pub(super) pairs: Pairs,
}

/// One row of rays after the first pass: its POLYs, in stream order. The dictionary is
/// chosen from every row's, and the second pass decodes the runs again, numbering each row's
/// POLYs in the same order: keeping every sample between the passes would take four bytes
/// per sample and cost more time than decoding twice.
pub(super) struct RowPolys {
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
    pub(super) fn with_capacity(pieces: usize, shaded: bool, w: usize) -> Self {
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
    let mut spans = Vec::with_capacity(parts.len());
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
        spans.push(occupied(&p.chunks));
    }
    Stream {
        ids: T::wrap(ids),
        shades: shaded.then_some(shades),
        offsets,
        masks,
        chunk_off,
        chunk_masks,
        tails,
        spans,
    }
}

/// The pixels `x0..x1` of a row from its first ray with chunks to its last, from its rays'
/// chunk counts. The pixels around them hold rays that miss the volume or whose every piece
/// is left out of a filtered stream; not even looking at their masks made frames 2–15%
/// faster (most on neghip, whose 64³ volume fills a fraction of the 512² image). Found once
/// per stream: found per frame, by binary searches in the chunk offsets, they were 4% of a
/// CT head frame, a cache miss per step.
pub(super) fn occupied(chunks: &[u64]) -> (u32, u32) {
    let x0 = chunks.iter().position(|&c| c > 0).unwrap_or(chunks.len());
    let x1 = chunks.iter().rposition(|&c| c > 0).map_or(x0, |x| x + 1);
    (x0 as u32, x1 as u32)
}

impl Pieces {
    /// Flattens `runs`. Shaded run images keep every sample as its own piece, with its shade:
    /// a POLY's shade varies along it, so it has no single composite.
    /// Flattens the rays; stops with [`Error::Cancelled`] at the next row once `stop()` says
    /// so.
    pub(crate) fn build(
        runs: &RunImage,
        budget: usize,
        stop: &(dyn Fn() -> bool + Sync),
    ) -> Result<Self> {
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
                if stop() {
                    return Err(Error::Cancelled);
                }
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
        // Between the passes too: each takes tens of milliseconds on the CT head at 512².
        let gave_up = || {
            if stop() {
                Err(Error::Cancelled)
            } else {
                Ok(())
            }
        };
        gave_up()?;
        let (polys, remaps) = dictionary(&rows, budget);
        gave_up()?;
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
            stop,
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
        gave_up()?;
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
    pub(super) fn transparent_ids(&self, zero: &[u64]) -> Vec<bool> {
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
    pub(super) fn filter(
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
pub(super) fn dictionary(rows: &[RowPolys], budget: usize) -> (Vec<Poly>, Vec<Vec<u32>>) {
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
    /// Asked row by row whether to give up.
    stop: &'a (dyn Fn() -> bool + Sync + 'a),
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
    pub(super) fn pairs(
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
                if (self.stop)() {
                    return Err(Error::Cancelled);
                }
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
        pairs::find(sampled, first, &spans, self.stop)
    }

    pub(super) fn run<T: PieceId>(&self, rows: &[RowPolys], remaps: &[Vec<u32>]) -> Result<Stream> {
        let parts: Vec<RowPieces<T>> = rows
            .par_iter()
            .zip(remaps)
            .enumerate()
            .map(|(y, (row, remap))| {
                if (self.stop)() {
                    return Err(Error::Cancelled);
                }
                self.row(y, row, remap)
            })
            .collect::<Result<_>>()?;
        Ok(concat(parts, self.pad, self.runs.shade.is_some()))
    }

    pub(super) fn row<T: PieceId>(
        &self,
        y: usize,
        row: &RowPolys,
        remap: &[u32],
    ) -> Result<RowPieces<T>> {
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
pub(super) fn pairs_possible(shaded: bool, budget: usize, domain: u64) -> bool {
    !shaded && budget > 0 && domain + 1 < 1 << 16
}

/// Entries a cache needs: with 16-bit ids, all 65536 (see [`State::entries`]).
pub(super) fn entry_slots(p: &Pieces) -> usize {
    match p.stream.ids {
        Ids::U16(_) => 1 << 16,
        Ids::U32(_) => p.dlen as usize + p.polys.len() + p.pad.map_or(0, |_| 1),
    }
}
