//! Compositing pieces in transmittance form: a chunk as four chains, and the walk to the
//! sample where a ray ends.

use super::*;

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
pub(super) const ENTRY_FLOOR: Vec4 = Vec4::new(TINY, TINY, TINY, 1.0 / 4096.0);
/// 2^-30.
const TINY: f32 = 1.0 / 1_073_741_824.0;

/// `e` with its lanes below `floor` set to zero (all lanes are non-negative).
#[inline(always)]
pub(super) fn flush(e: Vec4, floor: Vec4) -> Vec4 {
    Vec4::select(e.cmpge(floor), e, Vec4::ZERO)
}

/// An entry: `e` in transmittance form, flushed.
#[inline(always)]
pub(super) fn entry(e: [f32; 4]) -> Vec4 {
    flush(transmittance_form(e), ENTRY_FLOOR)
}

/// Front-to-back compositing of pieces in transmittance form. The transmittance is kept in
/// every lane, so one vector multiply gives both the colour to add and, in its last lane, the
/// next transmittance: the loop carries one multiply and one shuffle. The accumulated colour's
/// last lane is unused.
#[derive(Clone, Copy)]
pub(super) struct TAccum {
    c: Vec4,
    t: Vec4,
}

impl TAccum {
    #[inline(always)]
    pub(super) fn new() -> Self {
        TAccum {
            c: Vec4::ZERO,
            t: Vec4::ONE,
        }
    }
    #[inline(always)]
    pub(super) fn add(&mut self, e: Vec4) {
        let p = self.t * e;
        self.c += p;
        self.t = Vec4::splat(p.w);
    }
    #[inline(always)]
    pub(super) fn then(&mut self, b: &TAccum) {
        self.c += self.t * b.c;
        self.t *= b.t;
    }
    /// Accumulated opacity.
    #[inline(always)]
    pub(super) fn alpha(&self) -> f32 {
        1.0 - self.t.w
    }
    /// The opacity after a piece (in transmittance form) would be added.
    #[inline(always)]
    pub(super) fn alpha_with(&self, e: Vec4) -> f32 {
        1.0 - self.t.w * e.w
    }
    /// Everything accumulated as one piece in transmittance form.
    #[inline(always)]
    pub(super) fn piece(&self) -> Vec4 {
        self.c.truncate().extend(self.t.w)
    }
    /// Premultiplied colour and opacity.
    #[inline(always)]
    pub(super) fn rgba(&self) -> [f32; 4] {
        [self.c.x, self.c.y, self.c.z, 1.0 - self.t.w]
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
pub(super) fn chunk_composite<T: PieceId>(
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
pub(super) struct Parts {
    acc: [TAccum; 4],
    len: usize,
}

/// The composite of `ids` (starting at index `base`) in one multiply chain.
#[inline(always)]
pub(super) fn chain<T: PieceId>(cls: &impl Classify<T>, base: usize, ids: &[T]) -> TAccum {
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
pub(super) fn finish_chunk<T: PieceId>(
    p: &Pieces,
    cls: &impl Classify<T>,
    (base, ids, parts): (usize, &[T], Option<Parts>),
    ert: f32,
    acc: &mut TAccum,
) -> Option<usize> {
    // A local copy stays in registers; `acc` itself would live in memory, and the piece by
    // piece loop below would wait on a store and a reload for every piece.
    let mut a = *acc;
    let mut ended = None;
    // The parts as the chunk was composited; a cached chunk is split the same way.
    let part_len = parts.map_or(ids.len().div_ceil(4), |p| p.len).max(1);
    for (j, part) in ids.chunks(part_len).enumerate() {
        let at = base + j * part_len;
        // The quarters' composites when the chunk was just composited, else anew.
        let q = parts
            .and_then(|q| q.acc.get(j).copied())
            .unwrap_or_else(|| chain(cls, at, part));
        if 1.0 - a.t.w * q.t.w < ert {
            a.then(&q);
            continue;
        }
        if let Some(k) = walk(p, cls, (at, part), ert, &mut a) {
            ended = Some(j * part_len + k);
            break;
        }
        // Rounding left the ray just short: on with the next part.
    }
    *acc = a;
    ended
}

/// Adds `ids` (starting at index `at`) to `acc` piece by piece, up to the sample that ends the
/// ray; returns the index of the piece that holds it, if one does.
#[inline(always)]
pub(super) fn walk<T: PieceId>(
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
