//! How a piece id becomes colour and transmittance: entries for unshaded pieces, LUT samples
//! lit by stored or lazily computed shades for shaded ones.

use super::*;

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
    pub(super) fn fill(&self, pixel: usize, from: usize, slots: &[std::sync::atomic::AtomicU16]) {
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

/// How a piece is classified, in transmittance form: unshaded pieces are entries (the LUT
/// and the dictionary); shaded ones are LUT samples lit by their stored shade.
pub(super) trait Classify<T>: Sync {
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
pub(super) struct Plain16<'a>(pub(super) &'a [Vec4; 1 << 16]);

impl Classify<u16> for Plain16<'_> {
    #[inline(always)]
    fn get(&self, _k: usize, id: u16) -> Vec4 {
        self.0[id as usize]
    }
}

pub(super) struct Plain32<'a>(pub(super) &'a [Vec4]);

impl Classify<u32> for Plain32<'_> {
    #[inline(always)]
    fn get(&self, _k: usize, id: u32) -> Vec4 {
        self.0[id as usize]
    }
}

/// Shaded pieces: `rgb·(ka + kd·diffuse) + ks·specular·α`, clamped to α (as
/// [`crate::shading::shade`]), with the two shade factors looked up per byte.
pub(super) struct Lit<'a> {
    /// Per LUT entry, `[r, g, b, α − 1]` and `[α, α, α, 2]`: with the opacity lanes below, a
    /// piece is `min(e·D + a·S, a)`, the opacity lane coming out as `1 − α` (the 2 is above any
    /// transmittance, so the clamp leaves it). Four vector operations per piece, against six
    /// when `a` is splatted from the entry and `1 − α` added after: shaded frames 13–21%
    /// faster on the CT head and the bonsai with the semi-transparent TF, 5–8% with the
    /// opaque one.
    lut: Vec<[Vec4; 2]>,
    shades: &'a [[u8; 2]],
    /// Per diffuse byte: (ka + kd·d) in the colour lanes, −1 in the opacity lane.
    pub(super) diffuse: [Vec4; 256],
    /// Per specular byte: ks·s in the colour lanes, 0 in the opacity lane.
    pub(super) specular: [Vec4; 256],
}

impl<'a> Lit<'a> {
    pub(super) fn new(lut: &[[f32; 4]], shades: &'a [[u8; 2]], c: Coefficients) -> Self {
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
    pub(super) fn lit(&self, id: usize, d: u8, s: u8) -> Vec4 {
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
pub(super) struct LazyLit<'a> {
    pub(super) lit: Lit<'a>,
    pub(super) slots: &'a [std::sync::atomic::AtomicU16],
    pub(super) ctx: &'a LazyShading<'a>,
    /// Per chunk: all its samples are shaded.
    pub(super) done: &'a [std::sync::atomic::AtomicBool],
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
