//! Element types of the container formats (MetaImage, VTK) and their mapping to [`Scalars`].
//!
//! The engine keeps four stored types. Wider or other types are mapped where that loses nothing a
//! renderer can see: 8-bit signed to int16, 32-bit integers to the narrowest type that holds
//! every value (float32 past 16 bits: exact up to 2^24), float64 to float32.

use crate::error::{Error, Result};
use crate::volume::Scalars;
use std::io::Read;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Elem {
    U8,
    I8,
    U16,
    I16,
    U32,
    I32,
    F32,
    F64,
}

impl Elem {
    /// The element that is stored as `ty`.
    pub(crate) fn of(ty: crate::volume::ScalarType) -> Elem {
        use crate::volume::ScalarType as T;
        match ty {
            T::U8 => Elem::U8,
            T::U16 => Elem::U16,
            T::I16 => Elem::I16,
            T::F32 => Elem::F32,
        }
    }

    pub(crate) fn size(self) -> usize {
        match self {
            Elem::U8 | Elem::I8 => 1,
            Elem::U16 | Elem::I16 => 2,
            Elem::U32 | Elem::I32 | Elem::F32 => 4,
            Elem::F64 => 8,
        }
    }

    /// Decodes `bytes` (a whole number of elements; callers check the count against the header).
    pub(crate) fn decode(self, bytes: &[u8], big_endian: bool) -> Result<Scalars> {
        if !bytes.len().is_multiple_of(self.size()) {
            return Err(Error::format(format!(
                "{} bytes is not a whole number of {}-byte values",
                bytes.len(),
                self.size()
            )));
        }
        let n = bytes.len() / self.size();
        let four = |c: &[u8]| {
            let b = [c[0], c[1], c[2], c[3]];
            if big_endian {
                [b[3], b[2], b[1], b[0]]
            } else {
                b
            }
        };
        // 32-bit integers straight from the bytes, twice (their range, then the values),
        // with no copy of them between.
        match self {
            Elem::U32 => narrow_iter(
                n,
                || {
                    bytes
                        .chunks_exact(4)
                        .map(|c| u32::from_le_bytes(four(c)) as i64)
                },
                "32-bit values",
            ),
            Elem::I32 => narrow_iter(
                n,
                || {
                    bytes
                        .chunks_exact(4)
                        .map(|c| i32::from_le_bytes(four(c)) as i64)
                },
                "32-bit values",
            ),
            _ => {
                let mut values = ValueReader::new(self, n, big_endian, "the values")?;
                values.push(bytes);
                values.finish("the values")
            }
        }
    }
}

/// Values of one element type read from a stream in blocks into memory reserved up front:
/// a file's bytes are never held whole beside its values (a float volume would take twice
/// its size at its peak), and memory the machine cannot give is an error, not an abort.
/// Sources in several parts (slice files) are read one after another into the same values.
pub(crate) struct ValueReader {
    elem: Elem,
    big_endian: bool,
    out: Values,
    block: Vec<u8>,
}

/// What a [`ValueReader`] holds: the stored types, and 32-bit integers as read, narrowed once
/// their range is known.
enum Values {
    U8(Vec<u8>),
    U16(Vec<u16>),
    I16(Vec<i16>),
    F32(Vec<f32>),
    U32(Vec<u32>),
    I32(Vec<i32>),
}

/// Bytes a [`ValueReader`] reads at a time.
const BLOCK_BYTES: usize = 1 << 20;

impl ValueReader {
    /// Room for `n` values of `elem`; `what` names them in the error where there is none.
    pub(crate) fn new(elem: Elem, n: usize, big_endian: bool, what: &str) -> Result<Self> {
        let out = match elem {
            Elem::U8 => Values::U8(super::room_for(n, what)?),
            Elem::U16 => Values::U16(super::room_for(n, what)?),
            Elem::I8 | Elem::I16 => Values::I16(super::room_for(n, what)?),
            Elem::F32 | Elem::F64 => Values::F32(super::room_for(n, what)?),
            Elem::U32 => Values::U32(super::room_for(n, what)?),
            Elem::I32 => Values::I32(super::room_for(n, what)?),
        };
        Ok(ValueReader {
            elem,
            big_endian,
            out,
            // Made on the first read: values decoded from memory need none.
            block: Vec::new(),
        })
    }

    /// Bytes a value takes in the source.
    pub(crate) fn elem_size(&self) -> usize {
        self.elem.size()
    }

    /// Reads up to `count` values from `r`, fewer where it ends first, and returns the bytes
    /// it read: less than `count` values' worth means the source was short.
    pub(crate) fn read(&mut self, r: &mut dyn Read, count: usize) -> std::io::Result<u64> {
        let size = self.elem.size();
        let mut block = std::mem::take(&mut self.block);
        if block.is_empty() {
            block = vec![0; BLOCK_BYTES / size * size];
        }
        let mut left = count;
        let mut total = 0u64;
        while left > 0 {
            let want = (left * size).min(block.len());
            let got = fill(r, &mut block[..want])?;
            total += got as u64;
            self.push(&block[..got / size * size]);
            if got < want {
                break;
            }
            left -= got / size;
        }
        self.block = block;
        Ok(total)
    }

    /// Decodes `bytes`, a whole number of values, onto the values.
    pub(crate) fn push(&mut self, bytes: &[u8]) {
        let be = self.big_endian;
        macro_rules! words {
            ($n:literal, $t:ty) => {
                bytes.chunks_exact($n).map(|c| {
                    let b: [u8; $n] = c.try_into().expect("chunks of $n");
                    if be {
                        <$t>::from_be_bytes(b)
                    } else {
                        <$t>::from_le_bytes(b)
                    }
                })
            };
        }
        match &mut self.out {
            Values::U8(v) => v.extend_from_slice(bytes),
            Values::U16(v) => v.extend(words!(2, u16)),
            Values::I16(v) if self.elem == Elem::I8 => {
                v.extend(bytes.iter().map(|&b| i16::from(b as i8)))
            }
            Values::I16(v) => v.extend(words!(2, i16)),
            Values::F32(v) if self.elem == Elem::F64 => v.extend(words!(8, f64).map(|x| x as f32)),
            Values::F32(v) => v.extend(words!(4, f32)),
            Values::U32(v) => v.extend(words!(4, u32)),
            Values::I32(v) => v.extend(words!(4, i32)),
        }
    }

    /// The values read, 32-bit integers in the narrowest stored type that holds them.
    pub(crate) fn finish(self, what: &str) -> Result<Scalars> {
        Ok(match self.out {
            Values::U8(v) => Scalars::U8(v),
            Values::U16(v) => Scalars::U16(v),
            Values::I16(v) => Scalars::I16(v),
            Values::F32(v) => Scalars::F32(v),
            // Beside their narrowed copy while it is made: a 32-bit volume takes its file's
            // size and its values' at its peak.
            Values::U32(v) => narrow_iter(v.len(), || v.iter().map(|&x| i64::from(x)), what)?,
            Values::I32(v) => narrow_iter(v.len(), || v.iter().map(|&x| i64::from(x)), what)?,
        })
    }
}

/// Fills `buf` from `r` as far as it goes; fewer bytes than asked means the end.
pub(crate) fn fill(r: &mut dyn Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..]) {
            Ok(0) => break,
            Ok(k) => got += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(got)
}

/// The `n` integers `vals` yields (afresh each time it is called) in the narrowest stored type
/// that holds every one exactly (float32 beyond 16 bits), in memory reserved first.
fn narrow_iter<I: Iterator<Item = i64>>(
    n: usize,
    vals: impl Fn() -> I,
    what: &str,
) -> Result<Scalars> {
    fn into<T>(n: usize, it: impl Iterator<Item = T>, what: &str) -> Result<Vec<T>> {
        let mut v = super::room_for(n, what)?;
        v.extend(it);
        Ok(v)
    }
    let (lo, hi) = range_of(vals());
    Ok(if lo >= 0 && hi <= u8::MAX as i64 {
        Scalars::U8(into(n, vals().map(|x| x as u8), what)?)
    } else if lo >= i16::MIN as i64 && hi <= i16::MAX as i64 {
        Scalars::I16(into(n, vals().map(|x| x as i16), what)?)
    } else if lo >= 0 && hi <= u16::MAX as i64 {
        Scalars::U16(into(n, vals().map(|x| x as u16), what)?)
    } else {
        Scalars::F32(into(n, vals().map(|x| x as f32), what)?)
    })
}

/// The warning for 32-bit integers past float32's 24 bits of precision, which `s` (read from
/// `elem`) holds rounded.
pub(crate) fn rounding_note(elem: Elem, s: &Scalars) -> Option<String> {
    const EXACT: f32 = (1 << 24) as f32;
    match (elem, s) {
        // A rounded value lands on 2^24 or past it, where float32 holds only even integers.
        (Elem::U32 | Elem::I32, Scalars::F32(v)) if v.iter().any(|x| x.abs() >= EXACT) => Some(
            "32-bit integers from 16777216 on are kept as float32, whose 24 bits of precision \
             may round them"
                .into(),
        ),
        _ => None,
    }
}

fn range_of(vals: impl Iterator<Item = i64>) -> (i64, i64) {
    vals.fold(None, |r: Option<(i64, i64)>, x| {
        Some(r.map_or((x, x), |(l, h)| (l.min(x), h.max(x))))
    })
    .unwrap_or((0, 0))
}

/// Values of `f64` that are all integers are stored as the narrowest integer type, others as
/// float32. Used where rescaling (slope and intercept) produced the values.
pub(crate) fn narrow_floats(v: Vec<f64>) -> Result<Scalars> {
    let integral = v
        .iter()
        .all(|x| x.fract() == 0.0 && x.abs() < (1u64 << 53) as f64);
    if integral {
        narrow_iter(v.len(), || v.iter().map(|&x| x as i64), "the values")
    } else {
        Ok(Scalars::F32(v.into_iter().map(|x| x as f32).collect()))
    }
}

/// Like [`narrow_floats`] for values already in float32 (DICOM modality values: 16-bit stored
/// values with integer rescaling are exact in f32).
pub(crate) fn narrow_f32(v: Vec<f32>) -> Scalars {
    let integral = v
        .iter()
        .all(|x| x.fract() == 0.0 && x.abs() <= (1 << 24) as f32);
    if !integral {
        return Scalars::F32(v);
    }
    let lo = v.iter().copied().fold(f32::MAX, f32::min);
    let hi = v.iter().copied().fold(f32::MIN, f32::max);
    if lo >= 0.0 && hi <= u8::MAX as f32 {
        Scalars::U8(v.into_iter().map(|x| x as u8).collect())
    } else if lo >= i16::MIN as f32 && hi <= i16::MAX as f32 {
        Scalars::I16(v.into_iter().map(|x| x as i16).collect())
    } else if lo >= 0.0 && hi <= u16::MAX as f32 {
        Scalars::U16(v.into_iter().map(|x| x as u16).collect())
    } else {
        Scalars::F32(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wide_integers_narrow_to_the_smallest_type_that_holds_them() {
        let le = |v: &[u32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let ty = |v: &[u32]| Elem::U32.decode(&le(v), false).unwrap().scalar_type();
        use crate::volume::ScalarType as T;
        assert_eq!(ty(&[1, 200]), T::U8);
        assert_eq!(ty(&[1, 300]), T::I16);
        assert_eq!(ty(&[1, 40_000]), T::U16);
        assert_eq!(ty(&[1, 70_000]), T::F32);
        assert_eq!(ty(&[]), T::U8);
        let neg = (-5i32)
            .to_le_bytes()
            .into_iter()
            .chain(300i32.to_le_bytes())
            .collect::<Vec<u8>>();
        let Scalars::I16(v) = Elem::I32.decode(&neg, false).unwrap() else {
            panic!("not int16")
        };
        assert_eq!(v, [-5, 300]);
    }

    #[test]
    fn decodes_and_narrows() {
        let Scalars::I16(v) = Elem::I8.decode(&[0xff, 5], false).unwrap() else {
            panic!()
        };
        assert_eq!(v, [-1, 5]);
        let Scalars::U8(v) = Elem::I32.decode(&[0, 0, 0, 7], true).unwrap() else {
            panic!()
        };
        assert_eq!(v, [7]);
        let Scalars::U16(v) = Elem::U32.decode(&60000u32.to_le_bytes(), false).unwrap() else {
            panic!()
        };
        assert_eq!(v, [60000]);
        let Scalars::F32(v) = Elem::F64.decode(&2.5f64.to_be_bytes(), true).unwrap() else {
            panic!()
        };
        assert_eq!(v, [2.5]);
        assert!(Elem::U16.decode(&[1, 2, 3], false).is_err());
        assert!(matches!(
            narrow_floats(vec![-1024.0, 3000.0]),
            Ok(Scalars::I16(_))
        ));
        assert!(matches!(narrow_floats(vec![0.5]), Ok(Scalars::F32(_))));
    }
}
