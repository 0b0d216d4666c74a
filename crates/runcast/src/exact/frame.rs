//! A frame's loop over the pixels: which rays to recomposite, their chunks, and the prefetches
//! that keep the walk fed.

use super::*;

/// Value bins of a frame: where the TF changed since the last frame, and where it is not
/// transparent.
#[derive(Clone, Copy)]
pub(super) struct Bins {
    pub(super) changed: u64,
    pub(super) visible: u64,
}

/// Recomposites every pixel whose ray meets the changed bins, rows in parallel; returns how
/// many, and how many pieces were composited.
#[allow(clippy::too_many_arguments)]
pub(super) fn composite_rows<T: PieceId>(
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
            let (x0, x1) = s
                .spans
                .get(y)
                .map_or((0, 0), |&(a, b)| (a as usize, b as usize));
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
pub(super) fn prefetch<T>(ids: &[T]) {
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
