//! Element types of the container formats (MetaImage, VTK) and their mapping to [`Scalars`].
//!
//! The engine keeps four stored types. Wider or other types are mapped where that loses nothing a
//! renderer can see: 8-bit signed to int16, 32-bit integers to the narrowest type that holds
//! every value (float32 past 16 bits: exact up to 2^24), float64 to float32.

use crate::error::{Error, Result};
use crate::volume::Scalars;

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
        use crate::volume::ScalarType as T;
        if !bytes.len().is_multiple_of(self.size()) {
            return Err(Error::format(format!(
                "{} bytes is not a whole number of {}-byte values",
                bytes.len(),
                self.size()
            )));
        }
        fn four(c: &[u8], be: bool) -> [u8; 4] {
            let b = [c[0], c[1], c[2], c[3]];
            if be { [b[3], b[2], b[1], b[0]] } else { b }
        }
        Ok(match self {
            Elem::U8 => Scalars::from_bytes(T::U8, bytes, big_endian)?,
            Elem::U16 => Scalars::from_bytes(T::U16, bytes, big_endian)?,
            Elem::I16 => Scalars::from_bytes(T::I16, bytes, big_endian)?,
            Elem::F32 => Scalars::from_bytes(T::F32, bytes, big_endian)?,
            Elem::I8 => Scalars::I16(bytes.iter().map(|&b| b as i8 as i16).collect()),
            // Straight from the bytes, twice (their range, then the values): a buffer of i64
            // between took eight bytes a voxel beside the file's four.
            Elem::U32 => narrow_iter(|| {
                bytes
                    .chunks_exact(4)
                    .map(|c| u32::from_le_bytes(four(c, big_endian)) as i64)
            }),
            Elem::I32 => narrow_iter(|| {
                bytes
                    .chunks_exact(4)
                    .map(|c| i32::from_le_bytes(four(c, big_endian)) as i64)
            }),
            Elem::F64 => Scalars::F32(
                bytes
                    .chunks_exact(8)
                    .map(|c| {
                        let mut b = [c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]];
                        if big_endian {
                            b.reverse();
                        }
                        f64::from_le_bytes(b) as f32
                    })
                    .collect(),
            ),
        })
    }
}

/// The narrowest stored type that holds every value exactly (float32 beyond 16 bits).
pub(crate) fn narrow_ints(v: Vec<i64>) -> Scalars {
    narrow_iter(|| v.iter().copied())
}

/// As [`narrow_ints`], for values that `vals` yields afresh each time it is called.
fn narrow_iter<I: Iterator<Item = i64>>(vals: impl Fn() -> I) -> Scalars {
    let (lo, hi) = vals()
        .fold(None, |r: Option<(i64, i64)>, x| {
            Some(r.map_or((x, x), |(l, h)| (l.min(x), h.max(x))))
        })
        .unwrap_or((0, 0));
    if lo >= 0 && hi <= u8::MAX as i64 {
        Scalars::U8(vals().map(|x| x as u8).collect())
    } else if lo >= i16::MIN as i64 && hi <= i16::MAX as i64 {
        Scalars::I16(vals().map(|x| x as i16).collect())
    } else if lo >= 0 && hi <= u16::MAX as i64 {
        Scalars::U16(vals().map(|x| x as u16).collect())
    } else {
        Scalars::F32(vals().map(|x| x as f32).collect())
    }
}

/// Values of `f64` that are all integers are stored as the narrowest integer type, others as
/// float32. Used where rescaling (slope and intercept) produced the values.
pub(crate) fn narrow_floats(v: Vec<f64>) -> Scalars {
    let integral = v
        .iter()
        .all(|x| x.fract() == 0.0 && x.abs() < (1u64 << 53) as f64);
    if integral {
        narrow_ints(v.into_iter().map(|x| x as i64).collect())
    } else {
        Scalars::F32(v.into_iter().map(|x| x as f32).collect())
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
            Scalars::I16(_)
        ));
        assert!(matches!(narrow_floats(vec![0.5]), Scalars::F32(_)));
    }
}
