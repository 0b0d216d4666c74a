//! The run codec of the paper (§3.1), bit-exact.
//!
//! A ray's samples are stored as the first value, then runs. Each run starts with a header
//! byte: the top bit is the type — **1 = POLY, 0 = LIST** — and the low 7 bits are the run
//! length minus one (1..=128).
//!
//! - POLY: header, end value. It yields `L` samples after its start `d_s` (the previous decoded
//!   sample): `d_k = round(d_s + (d_e − d_s)·k/L)` for k = 1..=L, rounding halves up, in exact
//!   integer arithmetic: `d_s + floor((2(d_e − d_s)k + L) / 2L)`.
//! - LIST: header, then L literal values.
//!
//! Values are 1 byte for domains within 0..=255 and 2 bytes little-endian otherwise; int16
//! values are stored as their two's-complement bit pattern ([`Width`]).

use crate::error::{Error, Result};

/// Header bit that marks a POLY run.
pub const POLY: u8 = 0x80;
/// Longest run one header can describe.
pub const MAX_RUN: usize = 128;

/// How values are stored in a stream.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Width {
    /// One byte, 0..=255.
    U8,
    /// Two bytes little-endian, 0..=65535.
    U16,
    /// Two bytes little-endian, two's complement, −32768..=32767.
    I16,
}

impl Width {
    pub fn for_range(min: i32, max: i32) -> Self {
        if min >= 0 && max <= 255 {
            Width::U8
        } else if min >= 0 {
            Width::U16
        } else {
            Width::I16
        }
    }
    #[inline(always)]
    pub fn bytes(self) -> usize {
        if self == Width::U8 { 1 } else { 2 }
    }
    #[inline(always)]
    fn put(self, out: &mut Vec<u8>, v: i32) {
        match self {
            Width::U8 => out.push(v as u8),
            Width::U16 | Width::I16 => out.extend_from_slice(&(v as u16).to_le_bytes()),
        }
    }
    /// Reads a value at `at`; the caller has checked that the bytes are there.
    #[inline(always)]
    pub fn get(self, b: &[u8], at: usize) -> i32 {
        match self {
            Width::U8 => b[at] as i32,
            Width::U16 => u16::from_le_bytes([b[at], b[at + 1]]) as i32,
            Width::I16 => i16::from_le_bytes([b[at], b[at + 1]]) as i32,
        }
    }
    /// The least and greatest of the values in `b` (`(i32::MAX, i32::MIN)` for none).
    #[inline]
    fn extremes(self, b: &[u8]) -> (i32, i32) {
        fn fold<T: Copy + Ord + Into<i32>>(
            it: impl Iterator<Item = T>,
            none: (T, T),
        ) -> (i32, i32) {
            let (lo, hi) = it.fold(none, |(lo, hi), v| (lo.min(v), hi.max(v)));
            if lo > hi {
                (i32::MAX, i32::MIN)
            } else {
                (lo.into(), hi.into())
            }
        }
        let pairs = || b.chunks_exact(2).map(|c| [c[0], c[1]]);
        match self {
            Width::U8 => fold(b.iter().copied(), (u8::MAX, u8::MIN)),
            Width::U16 => fold(pairs().map(u16::from_le_bytes), (u16::MAX, u16::MIN)),
            Width::I16 => fold(pairs().map(i16::from_le_bytes), (i16::MAX, i16::MIN)),
        }
    }
    /// The values held in `b` (a LIST's bytes), in order.
    #[inline(always)]
    pub fn values(self, b: &[u8]) -> impl Iterator<Item = i32> + '_ {
        b.chunks_exact(self.bytes()).map(move |c| self.get(c, 0))
    }
    /// Appends the values held in `b` (a LIST's bytes), each less `base`, to `out`: one loop
    /// per width, with no test of the width or bounds check per value.
    #[inline]
    pub fn extend_offsets(self, b: &[u8], base: i32, out: &mut Vec<u32>) {
        let pairs = || b.chunks_exact(2).map(|c| [c[0], c[1]]);
        match self {
            Width::U8 => out.extend(b.iter().map(|&v| (v as i32 - base) as u32)),
            Width::U16 => out.extend(pairs().map(|c| (u16::from_le_bytes(c) as i32 - base) as u32)),
            Width::I16 => out.extend(pairs().map(|c| (i16::from_le_bytes(c) as i32 - base) as u32)),
        }
    }
}

/// Which fit the encoder makes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Encoder {
    /// The paper's: POLYs interpolate the samples at both ends.
    #[default]
    Greedy,
    /// Ours: the POLY end value is any integer that keeps every decoded sample within the
    /// threshold, and runs are as long as the feasible-slope cone allows.
    Knots,
}

/// The value of sample k of a POLY run from `s` to `e` of length `len`.
#[inline(always)]
pub fn poly_value(s: i32, e: i32, k: i32, len: i32) -> i32 {
    let num = 2 * (e as i64 - s as i64) * k as i64 + len as i64;
    s + num.div_euclid(2 * len as i64) as i32
}

/// Samples 1..=len of a POLY from `s` to `e`: the values of [`poly_value`], stepped exactly
/// with one division per run instead of one per sample (this is the hot loop of decoding).
#[derive(Clone, Copy, Debug)]
pub struct PolyIter {
    q: i32,
    r: i32,
    a: i32,
    b: i32,
    d: i32,
    left: i32,
}

impl PolyIter {
    #[inline(always)]
    pub fn new(s: i32, e: i32, len: i32) -> Self {
        // value_k = s + floor((2(e − s)k + len) / 2len): keep quotient and remainder of the
        // numerator, which grows by 2(e − s) = a·2len + b per sample.
        let d = 2 * len;
        let step = 2 * (e - s);
        PolyIter {
            q: s,
            r: len,
            a: step.div_euclid(d),
            b: step.rem_euclid(d),
            d,
            left: len,
        }
    }
}

impl Iterator for PolyIter {
    type Item = i32;
    #[inline(always)]
    fn next(&mut self) -> Option<i32> {
        if self.left == 0 {
            return None;
        }
        self.left -= 1;
        self.q += self.a;
        self.r += self.b;
        if self.r >= self.d {
            self.r -= self.d;
            self.q += 1;
        }
        Some(self.q)
    }
}

/// A rational bound num/den with den > 0.
#[derive(Clone, Copy)]
struct Frac {
    num: i64,
    den: i64,
}

impl Frac {
    #[inline(always)]
    fn lt(self, o: Frac) -> bool {
        self.num * o.den < o.num * self.den
    }
}

/// The cone of slopes (per sample) that keep the decoded run within `t` of every sample so far:
/// `lo <= slope < hi`. `round(x) = floor(x + ½)` lies in `[d − t, d + t]` exactly when
/// `x ∈ [d − t − ½, d + t + ½)`.
#[derive(Clone, Copy)]
struct Cone {
    lo: Option<Frac>,
    hi: Option<Frac>,
}

impl Cone {
    fn new() -> Self {
        Cone { lo: None, hi: None }
    }
    /// Adds the constraint of the sample `d` at distance `k` from a start value `s`.
    #[inline(always)]
    fn add(&mut self, s: i32, d: i32, k: i64, t: i64) {
        let diff = (d - s) as i64;
        let lo = Frac {
            num: 2 * (diff - t) - 1,
            den: 2 * k,
        };
        let hi = Frac {
            num: 2 * (diff + t) + 1,
            den: 2 * k,
        };
        if self.lo.is_none_or(|l| l.lt(lo)) {
            self.lo = Some(lo);
        }
        if self.hi.is_none_or(|h| hi.lt(h)) {
            self.hi = Some(hi);
        }
    }
    /// Is slope `num / den` inside?
    #[inline(always)]
    fn contains(&self, num: i64, den: i64) -> bool {
        let s = Frac { num, den };
        self.lo.is_none_or(|l| !s.lt(l)) && self.hi.is_none_or(|h| s.lt(h))
    }
    fn is_empty(&self) -> bool {
        matches!((self.lo, self.hi), (Some(l), Some(h)) if !l.lt(h))
    }
    /// The integer end values `e` of a run of length `len` from `s` whose slope is inside,
    /// as an inclusive range.
    fn end_values(&self, s: i32, len: i64) -> Option<(i64, i64)> {
        let (l, h) = (self.lo?, self.hi?);
        // e - s >= len * l.num / l.den  and  e - s < len * h.num / h.den
        let lo = (len * l.num).div_euclid(l.den) + ((len * l.num).rem_euclid(l.den) != 0) as i64;
        let hi_excl_num = len * h.num;
        let hi = if hi_excl_num.rem_euclid(h.den) == 0 {
            hi_excl_num.div_euclid(h.den) - 1
        } else {
            hi_excl_num.div_euclid(h.den)
        };
        (lo <= hi).then_some((s as i64 + lo, s as i64 + hi))
    }
}

/// Appends the encoding of `samples` to `out`. `threshold` is the largest allowed difference
/// between a decoded and an original sample (0 = lossless). Values must fit `width`.
pub fn encode(samples: &[i32], threshold: u32, width: Width, encoder: Encoder, out: &mut Vec<u8>) {
    let Some(&first) = samples.first() else {
        return;
    };
    width.put(out, first);
    let t = threshold as i64;
    let n = samples.len();
    // Knots stay within the samples' own range: then every decoded value is inside the
    // volume's domain, which decoders check.
    let (vmin, vmax) = samples
        .iter()
        .fold((i32::MAX, i32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    let (vmin, vmax) = (vmin as i64, vmax as i64);
    let mut list_start = usize::MAX; // position of the open LIST header in `out`
    let mut list_len = 0usize;
    let mut i = 0usize; // index of the last decoded sample
    let mut cur = first; // its decoded value
    while i + 1 < n {
        let max_len = (n - 1 - i).min(MAX_RUN);
        let mut cone = Cone::new();
        let (mut best, mut best_end) = (0usize, 0i32);
        for len in 1..=max_len {
            let d = samples[i + len];
            match encoder {
                Encoder::Greedy => {
                    // The end is the sample itself; interior samples 1..len must fit.
                    if len >= 2 {
                        if !cone.contains((d - cur) as i64, len as i64) {
                            break;
                        }
                        best = len;
                        best_end = d;
                    }
                    cone.add(cur, d, len as i64, t);
                }
                Encoder::Knots => {
                    cone.add(cur, d, len as i64, t);
                    if cone.is_empty() {
                        break;
                    }
                    if len >= 2
                        && let Some((lo, hi)) = cone.end_values(cur, len as i64)
                    {
                        let (lo, hi) = (lo.max(vmin), hi.min(vmax));
                        if lo <= hi {
                            best = len;
                            best_end = (d as i64).clamp(lo, hi) as i32;
                        }
                    }
                }
            }
        }
        if best >= 2 {
            list_len = 0;
            out.push(POLY | (best - 1) as u8);
            width.put(out, best_end);
            i += best;
            cur = best_end;
        } else {
            let d = samples[i + 1];
            if list_len == 0 || list_len == MAX_RUN {
                list_start = out.len();
                out.push(0);
                list_len = 0;
            }
            list_len += 1;
            out[list_start] = (list_len - 1) as u8;
            width.put(out, d);
            i += 1;
            cur = d;
        }
    }
}

/// One element of a decoded stream.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Run<'a> {
    /// A POLY from `start` (already decoded) to `end`, yielding `len` new samples.
    Poly { start: i32, end: i32, len: u32 },
    /// Literal values, `len` of them, at `bytes`.
    List { bytes: &'a [u8], len: u32 },
}

/// Walks a stream run by run, validating as it goes: a truncated stream, or one that holds
/// values outside `min..=max`, is an error. (A cap on the samples a stream decodes to is the
/// caller's: see [`decode`].)
pub struct Runs<'a> {
    bytes: &'a [u8],
    pos: usize,
    width: Width,
    prev: i32,
    range: (i32, i32),
}

impl<'a> Runs<'a> {
    /// Starts reading; returns the first sample too (`None` for an empty stream).
    pub fn new(bytes: &'a [u8], width: Width, range: (i32, i32)) -> Result<(Option<i32>, Self)> {
        let mut r = Runs {
            bytes,
            pos: 0,
            width,
            prev: 0,
            range,
        };
        if bytes.is_empty() {
            return Ok((None, r));
        }
        let first = r.value()?;
        r.prev = first;
        Ok((Some(first), r))
    }

    #[inline(always)]
    fn value(&mut self) -> Result<i32> {
        let w = self.width.bytes();
        if self.pos + w > self.bytes.len() {
            return Err(past_end(self.pos, self.bytes.len()));
        }
        let v = self.width.get(self.bytes, self.pos);
        self.pos += w;
        if v < self.range.0 || v > self.range.1 {
            return Err(out_of_range(v, self.range));
        }
        Ok(v)
    }

    /// The next run, or `None` at the end. Always inlined, with its errors made out of line:
    /// every build of the exact cache walks every run twice, and as a call it cost more than
    /// the work: `#[inline]` left it a call in the second walk, and inlining it there made the
    /// CT head's cache build about 15% faster on one thread.
    #[inline(always)]
    pub fn next_run(&mut self) -> Result<Option<Run<'a>>> {
        let Some(&h) = self.bytes.get(self.pos) else {
            return Ok(None);
        };
        self.pos += 1;
        let len = (h & 0x7f) as u32 + 1;
        if h & POLY != 0 {
            let start = self.prev;
            let end = self.value()?;
            self.prev = end;
            Ok(Some(Run::Poly { start, end, len }))
        } else {
            let w = self.width.bytes();
            let n = len as usize * w;
            if self.pos + n > self.bytes.len() {
                return Err(list_past_end(len, self.pos - 1));
            }
            let at = self.pos;
            let bytes = &self.bytes[at..at + n];
            self.pos += n;
            // The values' extremes first, in a loop the compiler vectorizes (decoding every
            // ray validates every LIST), then the message from the first value out of range.
            let (lo, hi) = self.width.extremes(bytes);
            if lo < self.range.0 || hi > self.range.1 {
                let v = self
                    .width
                    .values(bytes)
                    .find(|&v| v < self.range.0 || v > self.range.1)
                    .unwrap_or(lo);
                return Err(out_of_range(v, self.range));
            }
            self.prev = self.width.get(self.bytes, self.pos - w);
            Ok(Some(Run::List { bytes, len }))
        }
    }
}

#[cold]
#[inline(never)]
fn past_end(pos: usize, len: usize) -> Error {
    Error::Codec(format!(
        "value at byte {pos} runs past the end ({len} bytes)"
    ))
}

#[cold]
#[inline(never)]
fn list_past_end(len: u32, pos: usize) -> Error {
    Error::Codec(format!("LIST of {len} at byte {pos} runs past the end"))
}

#[cold]
#[inline(never)]
fn out_of_range(v: i32, (lo, hi): (i32, i32)) -> Error {
    Error::Codec(format!("value {v} outside {lo}..={hi}"))
}

/// Decodes a whole stream into samples, validating it.
pub fn decode(
    bytes: &[u8],
    width: Width,
    range: (i32, i32),
    max_samples: usize,
) -> Result<Vec<i32>> {
    let mut out = Vec::new();
    let (first, mut runs) = Runs::new(bytes, width, range)?;
    let Some(first) = first else { return Ok(out) };
    out.push(first);
    while let Some(run) = runs.next_run()? {
        let len = match run {
            Run::Poly { len, .. } | Run::List { len, .. } => len as usize,
        };
        if out.len() + len > max_samples {
            return Err(Error::Codec(format!(
                "stream decodes to more than {max_samples} samples"
            )));
        }
        match run {
            Run::Poly { start, end, len } => {
                out.extend(PolyIter::new(start, end, len as i32));
            }
            Run::List { bytes, .. } => out.extend(width.values(bytes)),
        }
    }
    Ok(out)
}

/// Median of three along the ray (ends kept): removes single-sample spikes so runs get longer.
pub fn median3(s: &mut [i32]) {
    if s.len() < 3 {
        return;
    }
    let mut prev = s[0];
    for i in 1..s.len() - 1 {
        let (a, b, c) = (prev, s[i], s[i + 1]);
        prev = b;
        s[i] = a.max(b).min(a.min(b).max(c));
    }
}

/// Box filter of three along the ray (ends kept), rounded.
pub fn box3(s: &mut [i32]) {
    if s.len() < 3 {
        return;
    }
    let mut prev = s[0];
    for i in 1..s.len() - 1 {
        let b = s[i];
        s[i] = (prev + b + s[i + 1] + 1).div_euclid(3);
        prev = b;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn paper_figure_2() {
        // d0 {POLY3, d3} {POLY4, d7} {LIST2, d8, d9}: 8 bytes instead of 10.
        let d = [10, 12, 14, 16, 15, 14, 13, 12, 20, 5];
        let mut out = Vec::new();
        encode(&d, 0, Width::U8, Encoder::Greedy, &mut out);
        assert_eq!(out, vec![10, POLY | 2, 16, POLY | 3, 12, 1, 20, 5]);
        assert_eq!(decode(&out, Width::U8, (0, 255), 100).unwrap(), d);
    }

    /// §3.1: the line from the current end point grows only until its first failure. Here
    /// the fit to sample 2 fails (0, 1 would put 1 at sample 1), so sample 1 goes to a LIST
    /// and the search restarts from it, although the line to sample 3 would fit every sample
    /// (a search for the longest fit anywhere would make one POLY of three).
    #[test]
    fn greedy_stops_at_the_first_failure() {
        let d = [0, 0, 1, 1];
        let mut out = Vec::new();
        encode(&d, 0, Width::U8, Encoder::Greedy, &mut out);
        assert_eq!(out, vec![0, 0, 0, POLY | 1, 1]);
        assert_eq!(decode(&out, Width::U8, (0, 255), 100).unwrap(), d);
    }

    #[test]
    fn poly_rounding() {
        assert_eq!(
            (1..=2).map(|k| poly_value(10, 5, k, 2)).collect::<Vec<_>>(),
            vec![8, 5]
        ); // 7.5 → 8
        assert_eq!(poly_value(-3, -4, 1, 2), -3); // -3.5 → -3
        assert_eq!(poly_value(0, 1, 1, 2), 1); // 0.5 → 1
    }

    #[test]
    fn poly_iter_matches_poly_value() {
        for (s, e) in [
            (0, 0),
            (10, 5),
            (-3, -4),
            (0, 1),
            (-32768, 32767),
            (32767, -32768),
            (100, 37),
        ] {
            for len in 1..=128 {
                let want: Vec<i32> = (1..=len).map(|k| poly_value(s, e, k, len)).collect();
                assert_eq!(
                    PolyIter::new(s, e, len).collect::<Vec<_>>(),
                    want,
                    "{s} {e} {len}"
                );
            }
        }
    }

    #[test]
    fn long_runs_split_at_128() {
        let d = vec![7; 300];
        let mut out = Vec::new();
        encode(&d, 0, Width::U8, Encoder::Greedy, &mut out);
        assert_eq!(out, vec![7, POLY | 127, 7, POLY | 127, 7, POLY | 42, 7]);
        let d: Vec<i32> = (0..200).map(|i| if i % 2 == 0 { 0 } else { 100 }).collect();
        let mut out = Vec::new();
        encode(&d, 0, Width::U8, Encoder::Greedy, &mut out);
        // 199 literals: LIST128 then LIST71.
        assert_eq!(out.len(), 1 + 1 + 128 + 1 + 71);
        assert_eq!(out[1], 127);
        assert_eq!(out[130], 70);
    }

    /// The knots encoder splits runs past 128 as greedy does, and the filters do what they
    /// say: median of three removes a single spike, box of three averages, both keep the ends.
    #[test]
    fn knots_split_and_the_smoothing_filters() {
        let d = vec![7; 300];
        let mut out = Vec::new();
        encode(&d, 0, Width::U8, Encoder::Knots, &mut out);
        assert_eq!(out, vec![7, POLY | 127, 7, POLY | 127, 7, POLY | 42, 7]);
        let mut s = vec![1, 9, 1, 1, 5];
        median3(&mut s);
        assert_eq!(s, [1, 1, 1, 1, 5]);
        let mut s = vec![3, 0, 6, 9, 9, 0];
        box3(&mut s);
        // (3+0+6+1)/3 = 3, (0+6+9+1)/3 = 5, (6+9+9+1)/3 = 8, (9+9+0+1)/3 = 6; ends kept.
        assert_eq!(s, [3, 3, 5, 8, 6, 0]);
        let mut s = vec![4, -8];
        median3(&mut s);
        box3(&mut s);
        assert_eq!(s, [4, -8]);
    }

    #[test]
    fn wide_values() {
        let d = [-1024, -1000, -976, -952, 3000, 2999];
        let w = Width::I16;
        let mut out = Vec::new();
        encode(&d, 0, w, Encoder::Greedy, &mut out);
        assert_eq!(decode(&out, w, (-1024, 3071), 100).unwrap(), d);
        assert_eq!(&out[..2], &(-1024i16).to_le_bytes());
    }

    #[test]
    fn corrupt_streams_are_errors() {
        assert!(decode(&[5, POLY | 3], Width::U8, (0, 255), 100).is_err());
        assert!(decode(&[5, 4, 1, 2], Width::U8, (0, 255), 100).is_err());
        assert!(decode(&[5, POLY | 3, 200], Width::U8, (0, 100), 100).is_err());
        assert!(decode(&[5, POLY | 127, 1], Width::U8, (0, 255), 10).is_err());
        assert!(decode(&[1], Width::U16, (0, 255), 10).is_err());
        // A LIST value out of range is named, in every width, wherever it is in the LIST.
        let e = decode(&[5, 2, 9, 250, 7], Width::U8, (0, 100), 100).unwrap_err();
        assert!(e.to_string().contains("value 250 outside 0..=100"), "{e}");
        let mut b = 5i16.to_le_bytes().to_vec();
        b.push(2);
        for v in [7i16, 9, -2000] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        let e = decode(&b, Width::I16, (-1000, 1000), 100).unwrap_err();
        assert!(
            e.to_string().contains("value -2000 outside -1000..=1000"),
            "{e}"
        );
        assert!(decode(&b, Width::I16, (-2000, 1000), 100).is_ok());
        let e = decode(&b, Width::U16, (0, 8), 100).unwrap_err();
        assert!(e.to_string().contains("value 9 outside 0..=8"), "{e}");
    }

    #[test]
    fn knots_beat_greedy_on_noise() {
        let d: Vec<i32> = (0..1000)
            .map(|i| 100 + ((i * 7919) % 11) - 5 + i / 10)
            .collect();
        let (mut g, mut k) = (Vec::new(), Vec::new());
        encode(&d, 5, Width::U8, Encoder::Greedy, &mut g);
        encode(&d, 5, Width::U8, Encoder::Knots, &mut k);
        assert!(k.len() < g.len(), "knots {} greedy {}", k.len(), g.len());
    }

    fn check_round_trip(
        d: &[i32],
        t: u32,
        w: Width,
        enc: Encoder,
    ) -> std::result::Result<(), TestCaseError> {
        let mut out = Vec::new();
        encode(d, t, w, enc, &mut out);
        // Decoded values must stay within the input's own range (the volume's domain is
        // at least that), which the decoder checks.
        let range = match (d.iter().min(), d.iter().max()) {
            (Some(&a), Some(&b)) => (a, b),
            _ => (0, 0),
        };
        let back =
            decode(&out, w, range, d.len()).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(back.len(), d.len());
        for (a, b) in back.iter().zip(d) {
            prop_assert!(
                (a - b).abs() <= t as i32,
                "{} vs {} at threshold {}",
                a,
                b,
                t
            );
        }
        Ok(())
    }

    fn walk() -> impl Strategy<Value = Vec<i32>> {
        // Random walks look like ray profiles: long smooth stretches and jumps.
        proptest::collection::vec((-6i32..=6, 0u8..20), 0..600).prop_map(|steps| {
            let mut v = 128;
            steps
                .into_iter()
                .map(|(d, jump)| {
                    v = if jump == 0 {
                        (v + d * 20).clamp(0, 255)
                    } else {
                        (v + d).clamp(0, 255)
                    };
                    v
                })
                .collect()
        })
    }

    /// Profiles with long stretches: constant or linear ones of up to 400 samples (POLYs past
    /// 128, which must be split) beside noise of up to 300 (LISTs past 128), in `lo..=hi`.
    fn stretches(lo: i32, hi: i32) -> impl Strategy<Value = Vec<i32>> {
        let stretch = (any::<bool>(), 1usize..400, lo..=hi, -3i32..=3);
        proptest::collection::vec(stretch, 0..6).prop_map(move |parts| {
            let mut x = 0x9e37u32;
            let mut out = Vec::new();
            for (noise, len, start, slope) in parts {
                for k in 0..len {
                    let v = if noise {
                        x ^= x << 13;
                        x ^= x >> 17;
                        x ^= x << 5;
                        lo + (x % (hi - lo + 1) as u32) as i32
                    } else {
                        start + slope * k as i32
                    };
                    out.push(v.clamp(lo, hi));
                }
            }
            out
        })
    }

    /// The headers of `out`: the first value, then POLY = header and end value, LIST = header
    /// and L values, with lengths that add up to `n` samples.
    fn check_format(out: &[u8], w: Width, n: usize) -> std::result::Result<(), TestCaseError> {
        if n == 0 {
            prop_assert!(out.is_empty());
            return Ok(());
        }
        let v = w.bytes();
        let (mut pos, mut samples) = (v, 1usize);
        while pos < out.len() {
            let h = out[pos];
            let len = (h & 0x7f) as usize + 1;
            samples += len;
            pos += if h & POLY != 0 {
                prop_assert!(len >= 2);
                1 + v
            } else {
                1 + len * v
            };
        }
        prop_assert_eq!(pos, out.len());
        prop_assert_eq!(samples, n);
        Ok(())
    }

    proptest! {
        #[test]
        fn long_stretches_round_trip_and_follow_the_format(
            d in stretches(0, 255), wide in stretches(-1024, 3071), t in 0u32..6, knots in any::<bool>(),
        ) {
            let enc = if knots { Encoder::Knots } else { Encoder::Greedy };
            for (d, w) in [(&d, Width::U8), (&wide, Width::I16)] {
                check_round_trip(d, t, w, enc)?;
                let mut out = Vec::new();
                encode(d, t, w, enc, &mut out);
                check_format(&out, w, d.len())?;
            }
        }

        #[test]
        fn round_trips_u8(d in walk(), t in 0u32..10, knots in any::<bool>()) {
            check_round_trip(&d, t, Width::U8, if knots { Encoder::Knots } else { Encoder::Greedy })?;
        }

        #[test]
        fn round_trips_wide(d in proptest::collection::vec(-32768i32..=32767, 0..300), t in 0u32..3000, knots in any::<bool>()) {
            check_round_trip(&d, t, Width::I16, if knots { Encoder::Knots } else { Encoder::Greedy })?;
        }

        #[test]
        fn lossless_at_zero(d in walk()) {
            let mut out = Vec::new();
            encode(&d, 0, Width::U8, Encoder::Greedy, &mut out);
            prop_assert_eq!(decode(&out, Width::U8, (0, 255), d.len()).unwrap(), d);
        }

        #[test]
        fn greedy_byte_count_follows_format(d in walk(), t in 0u32..8) {
            let mut out = Vec::new();
            encode(&d, t, Width::U8, Encoder::Greedy, &mut out);
            check_format(&out, Width::U8, d.len())?;
        }

        #[test]
        fn arbitrary_bytes_never_panic(b in proptest::collection::vec(any::<u8>(), 0..400)) {
            let _ = decode(&b, Width::U8, (0, 200), 10_000);
            let _ = decode(&b, Width::I16, (-1000, 1000), 10_000);
        }
    }

    #[test]
    fn offsets_of_list_values_as_the_values_less_the_base() {
        let cases: [(Width, Vec<i32>); 3] = [
            (Width::U8, vec![0, 7, 255, 128]),
            (Width::U16, vec![0, 65535, 300, 1]),
            (Width::I16, vec![-1024, 3071, -32768, 32767, 0]),
        ];
        for (w, vals) in cases {
            let mut bytes = Vec::new();
            for &v in &vals {
                w.put(&mut bytes, v);
            }
            let base = *vals.iter().min().unwrap();
            let mut got = vec![9];
            w.extend_offsets(&bytes, base, &mut got);
            let want: Vec<u32> = std::iter::once(9)
                .chain(vals.iter().map(|&v| (v - base) as u32))
                .collect();
            assert_eq!(got, want, "{w:?}");
        }
    }
}
