//! Pair entries: frequent adjacent pieces merged into one, so a frame composites fewer.
//!
//! Noisy data (a 16-bit CT at a small error threshold) leaves most of a ray as single
//! samples, each its own piece. Compositing is associative, so a pair of adjacent pieces
//! that recurs across the image can have its own entry, the composite of its two children,
//! recomputed with the dictionary on a TF change. The pairs are found as in Re-Pair: count
//! every adjacent pair, give the most frequent ones ids, replace them left to right, and
//! repeat on the result for a few rounds, so later rounds merge pairs of pairs. Counting uses
//! a sample of the rows; replacing, all of them in one pass per ray (see [`Lookup::replace`]). Pairs take the 16-bit ids the LUT and
//! the POLY dictionary leave free, so the id stream stays 16 bits wide.

use crate::error::{Error, Result};
use rayon::prelude::*;

/// Rounds of pairing: each round may pair the last one's pairs.
const ROUNDS: usize = 3;

/// Rows counted: the frequent pairs show in a sample of rows.
const SAMPLE_ROWS: usize = 32;

/// Pairs kept at most. A frame reads the entries of its most frequent pieces from a core's L1
/// cache; many more pairs would composite fewer pieces, each read from L2, for no gain.
pub(super) const MAX_PAIRS: usize = 2048;

/// A pair must recur this often in the sample to take an id.
const MIN_USES: u32 = 2;

/// The pair entries of an exact cache. A pair's children have lower ids than it, so entries
/// computed in id order find their children's up to date.
#[derive(Default)]
pub(super) struct Pairs {
    /// Pair `k` has id `first + k`.
    pub first: u32,
    /// Each pair's two pieces, in compositing order.
    pub children: Vec<[u32; 2]>,
    /// The value interval each pair's samples span.
    pub spans: Vec<(i32, i32)>,
}

impl Pairs {
    pub fn len(&self) -> usize {
        self.children.len()
    }

    /// The children of `id` if it is a pair.
    #[inline]
    pub fn children_of(&self, id: usize) -> Option<[u32; 2]> {
        id.checked_sub(self.first as usize)
            .and_then(|k| self.children.get(k))
            .copied()
    }

    pub fn bytes(&self) -> usize {
        self.children.len() * 8 + self.spans.len() * 8
    }
}

/// Every pair by its children, to replace them in rays: a one-hash Bloom filter in front of
/// an open-addressed table of the pairs. Most ids pair with nothing, and one read of the
/// filter, in a core's L1 cache, says so; the rest find their partner in one or two reads.
pub(super) struct Lookup {
    filter: Vec<u64>,
    /// Each slot a pair's children as one key (`a << 16 | b`) in its high 32 bits and its id
    /// in the low ones, or [`EMPTY`]; probed linearly, at most a quarter full.
    slots: Vec<u64>,
    mask: usize,
}

/// An empty slot: no key is `u32::MAX`, as no id is 65535 and a pair's child at once.
const EMPTY: u64 = u64::MAX;

impl Lookup {
    fn new(children: &[[u32; 2]], first: u32) -> Self {
        let mut filter = vec![0u64; FILTER_BITS / 64];
        let len = (children.len() * 4).next_power_of_two().max(16);
        let mut slots = vec![EMPTY; len];
        let mask = len - 1;
        for (k, c) in children.iter().enumerate() {
            let h = filter_bit(c[0], c[1]);
            filter[h / 64] |= 1 << (h % 64);
            let key = (c[0] << 16) | c[1];
            let mut at = slot_of(key) & mask;
            while slots[at] != EMPTY {
                at = (at + 1) & mask;
            }
            slots[at] = (key as u64) << 32 | (first + k as u32) as u64;
        }
        Lookup {
            filter,
            slots,
            mask,
        }
    }

    #[inline]
    fn find(&self, a: u32, b: u32) -> Option<u32> {
        let h = filter_bit(a, b);
        if self.filter.get(h / 64)? & (1 << (h % 64)) == 0 {
            return None;
        }
        let key = (a << 16) | b;
        let mut at = slot_of(key) & self.mask;
        // At most a quarter full: the probe ends at an empty slot within a few.
        loop {
            let s = *self.slots.get(at)?;
            if s == EMPTY {
                return None;
            }
            if (s >> 32) as u32 == key {
                return Some(s as u32);
            }
            at = (at + 1) & self.mask;
        }
    }

    /// Replaces pairs in one ray, in place, in one pass: each id is pushed on the ray so far,
    /// and merged with the id before it while the two are a pair, so pairs of pairs form as
    /// their parts do. Returns the ray's new length.
    pub fn replace(&self, ids: &mut [u32]) -> usize {
        let mut w = 0usize;
        // The id on top of the ray so far, kept in a register: read back from `ids`, every
        // look-up waits for the store of the id before it (a small gain: builds 0–8% faster).
        let mut top = None;
        for r in 0..ids.len() {
            // w <= r: the read comes before any write that could reach it.
            let mut x = ids[r];
            while let Some(id) = top.and_then(|t| self.find(t, x)) {
                w -= 1;
                x = id;
                top = w.checked_sub(1).and_then(|t| ids.get(t).copied());
            }
            ids[w] = x;
            w += 1;
            top = Some(x);
        }
        w
    }

    /// Replaces pairs in every ray of a row (`lens` the rays' lengths).
    fn replace_row(&self, ids: &mut Vec<u32>, lens: &mut [u32]) {
        let (mut w, mut at) = (0, 0);
        for l in lens.iter_mut() {
            let n = self.replace(&mut ids[at..at + *l as usize]);
            ids.copy_within(at..at + n, w);
            at += *l as usize;
            w += n;
            *l = n as u32;
        }
        ids.truncate(w);
    }
}

/// Bits of [`Lookup`]'s filter: 8 KiB, with few false hits for [`MAX_PAIRS`].
const FILTER_BITS: usize = 1 << 16;

#[inline(always)]
fn slot_of(key: u32) -> usize {
    (key.wrapping_mul(0x85eb_ca6b) >> 12) as usize
}

#[inline(always)]
fn filter_bit(a: u32, b: u32) -> usize {
    (((a << 16) | b).wrapping_mul(0x9e37_79b1) >> 16) as usize
}

/// Sorts `keys` in two passes of 16 bits.
fn radix_sort(keys: &mut Vec<u32>) {
    let mut tmp = vec![0u32; keys.len()];
    for shift in [0, 16] {
        let mut at = vec![0usize; 1 << 16];
        for &k in keys.iter() {
            at[((k >> shift) & 0xffff) as usize] += 1;
        }
        let mut sum = 0;
        for a in at.iter_mut() {
            (*a, sum) = (sum, sum + *a);
        }
        for &k in keys.iter() {
            let b = &mut at[((k >> shift) & 0xffff) as usize];
            tmp[*b] = k;
            *b += 1;
        }
        std::mem::swap(keys, &mut tmp);
    }
}

/// Which rows are counted, of `h`.
pub(super) fn sampled_rows(h: usize) -> impl Iterator<Item = usize> {
    (0..h).step_by(h.div_ceil(SAMPLE_ROWS).max(1))
}

/// An upper bound of the bytes [`find`] and its lookup take, beyond its inputs (the sampled
/// rows' ids and the value intervals).
pub(super) fn bound(sampled_pieces: u64) -> u64 {
    let space = 1u64 << 16;
    // Pairs and their spans; the lookup; the keys, their sort and the counts.
    let pairs = MAX_PAIRS as u64;
    pairs * 24 + pairs * 4 * 8 + FILTER_BITS as u64 / 8 + sampled_pieces * 16 + space * 8
}

/// Finds pairs in `sampled` (per sampled row: its rays' ids, flat, and their lengths), giving
/// them ids from `first` while they fit in 16 bits. `spans` holds the value interval of every
/// id below `first`. Returns the pairs and the lookup that replaces them, or
/// [`Error::Cancelled`] if `stop()` says to give up before a round.
pub(super) fn find(
    mut sampled: Vec<(Vec<u32>, Vec<u32>)>,
    first: u32,
    spans: &[(i32, i32)],
    stop: &(dyn Fn() -> bool + Sync),
) -> Result<(Pairs, Lookup)> {
    let space = 1usize << 16;
    let mut pairs = Pairs {
        first,
        ..Default::default()
    };
    let span = |pairs: &Pairs, id: u32| match id.checked_sub(first) {
        Some(k) => pairs.spans[k as usize],
        None => spans[id as usize],
    };
    for round in 0..ROUNDS {
        if stop() {
            return Err(Error::Cancelled);
        }
        let left = space
            .saturating_sub(first as usize + pairs.len())
            .min(MAX_PAIRS - pairs.len());
        if left == 0 {
            break;
        }
        // Every adjacent pair in a ray, as one key; ids are below 2^16.
        let mut keys: Vec<u32> = sampled
            .par_iter()
            .flat_map_iter(|(ids, lens)| {
                let mut keys = Vec::with_capacity(ids.len());
                let mut at = 0;
                for &l in lens {
                    let ray = &ids[at..at + l as usize];
                    at += l as usize;
                    keys.extend(ray.windows(2).map(|w| (w[0] << 16) | w[1]));
                }
                keys
            })
            .collect();
        radix_sort(&mut keys);
        let mut counted: Vec<(u32, u32)> = Vec::new();
        for run in keys.chunk_by(|a, b| a == b) {
            if run.len() as u32 >= MIN_USES {
                counted.push((run.len() as u32, run[0]));
            }
        }
        drop(keys);
        let take = if round + 1 == ROUNDS { left } else { left / 2 }.max(1);
        // The most frequent first, ties by key: only the ones taken are sorted.
        let order = |&(n, key): &(u32, u32)| (std::cmp::Reverse(n), key);
        if counted.len() > take {
            counted.select_nth_unstable_by_key(take, order);
            counted.truncate(take);
        }
        counted.sort_unstable_by_key(order);
        if counted.is_empty() {
            break;
        }
        for &(_, key) in &counted {
            let c = [key >> 16, key & 0xffff];
            let (a, b) = (span(&pairs, c[0]), span(&pairs, c[1]));
            pairs.children.push(c);
            pairs.spans.push((a.0.min(b.0), a.1.max(b.1)));
        }
        if round + 1 < ROUNDS {
            let lookup = Lookup::new(&pairs.children, first);
            sampled
                .par_iter_mut()
                .for_each(|(ids, lens)| lookup.replace_row(ids, lens));
        }
    }
    let lookup = Lookup::new(&pairs.children, first);
    Ok((pairs, lookup))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn expand(p: &Pairs, id: u32, out: &mut Vec<u32>) {
        match p.children_of(id as usize) {
            Some([a, b]) => {
                expand(p, a, out);
                expand(p, b, out);
            }
            None => out.push(id),
        }
    }

    proptest! {
        /// Replacing pairs in any ray, with pairs found on any rays, gives a ray that expands
        /// back to the original, and pairs' spans cover their samples.
        #[test]
        fn replaced_rays_expand_back(
            rays in proptest::collection::vec(proptest::collection::vec(0u32..6, 0..40), 1..12),
            probe in proptest::collection::vec(0u32..6, 0..60),
        ) {
            let spans: Vec<(i32, i32)> = (0..6).map(|v| (v, v)).collect();
            let lens = rays.iter().map(|r| r.len() as u32).collect();
            let sampled = vec![(rays.concat(), lens)];
            let (pairs, lookup) = find(sampled, 6, &spans, &|| false).unwrap();
            prop_assert!(pairs.len() <= MAX_PAIRS);
            for ray in rays.iter().chain([&probe]) {
                let mut ids = ray.clone();
                let n = lookup.replace(&mut ids);
                let mut back = Vec::new();
                for &id in &ids[..n] {
                    let before = back.len();
                    expand(&pairs, id, &mut back);
                    let (lo, hi) = match id.checked_sub(6) {
                        Some(k) => pairs.spans[k as usize],
                        None => spans[id as usize],
                    };
                    prop_assert!(back[before..].iter().all(|&v| lo <= v as i32 && v as i32 <= hi));
                }
                prop_assert_eq!(&back, ray);
            }
        }
    }

    #[test]
    fn frequent_pairs_get_ids_and_pairs_of_pairs_follow() {
        // Ids 0..4 are samples of values 0..4; the ray repeats 1 2 1 2.
        let spans: Vec<(i32, i32)> = (0..4).map(|v| (v, v)).collect();
        let ray = vec![1u32, 2, 1, 2, 1, 2, 1, 2, 3];
        let sampled = vec![(ray.clone(), vec![ray.len() as u32])];
        let (pairs, lookup) = find(sampled, 4, &spans, &|| false).unwrap();
        // (1, 2) is pair 4, then (4, 4) pairs it with itself.
        assert_eq!(pairs.children[0], [1, 2]);
        assert_eq!(pairs.spans[0], (1, 2));
        assert_eq!(pairs.children_of(4), Some([1, 2]));
        assert_eq!(pairs.children_of(3), None);
        let mut ids = ray;
        let n = lookup.replace(&mut ids);
        assert_eq!(pairs.children[2], [4, 4]);
        assert!(n <= 3, "{:?}", &ids[..n]);
        // Expanding the replaced ray gives the ray back.
        let mut back = Vec::new();
        for &id in &ids[..n] {
            expand(&pairs, id, &mut back);
        }
        assert_eq!(back, vec![1, 2, 1, 2, 1, 2, 1, 2, 3]);
    }

    #[test]
    fn lookup_finds_every_pair_and_nothing_else() {
        // As many pairs as are ever kept, over few first children, so that keys collide in
        // the filter and in the table's slots.
        let first = 60_000u32;
        let mut seen = std::collections::HashSet::new();
        let mut children = Vec::new();
        let mut x = 12345u64;
        while children.len() < MAX_PAIRS {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let c = [(x % 97) as u32, ((x >> 20) % first as u64) as u32];
            if seen.insert(c) {
                children.push(c);
            }
        }
        let lookup = Lookup::new(&children, first);
        for (k, c) in children.iter().enumerate() {
            assert_eq!(lookup.find(c[0], c[1]), Some(first + k as u32), "{c:?}");
        }
        let mut misses = 0;
        for a in 0..97 {
            for b in (0..first).step_by(37) {
                if !seen.contains(&[a, b]) {
                    assert_eq!(lookup.find(a, b), None, "{a} {b}");
                    misses += 1;
                }
            }
        }
        assert!(misses > 100_000);
    }

    #[test]
    fn pairs_never_cross_rays_and_stay_in_16_bits() {
        let spans: Vec<(i32, i32)> = (0..65534).map(|v| (v, v)).collect();
        // Four rays: (5, 6) occurs only across their boundaries.
        let sampled = vec![(vec![1, 5, 6, 2, 1, 5, 6, 2], vec![2, 2, 2, 2])];
        let (pairs, _) = find(sampled, 65534, &spans, &|| false).unwrap();
        assert!(pairs.children.iter().all(|c| *c != [5, 6]));
        assert!(pairs.first as usize + pairs.len() <= 1 << 16);
    }
}
