//! NIfTI-1 (`.nii`, `.nii.gz`) through the `nifti` crate.
//!
//! The 348-byte header is read and checked here first, so that the crate never allocates for a
//! size the voxel limit refuses; the crate then parses the header. The data, plain values in
//! the header's byte order, is read here in blocks straight into the volume's values (see
//! `elements::ValueReader`): the crate would hold its bytes and then a copy.

use super::elements::{Elem, ValueReader};
use super::orient;
use super::raw::prefix;
use crate::error::{Error, Result};
use crate::volume::{Scalars, Volume, check_voxels};
use ::nifti::{NiftiError, NiftiHeader, NiftiType};
use std::io::{BufRead, BufReader, Read};
use std::path::Path;

const HEADER_BYTES: usize = 348;
/// Extensions between the header and the data larger than this are refused.
const MAX_EXTENSION_BYTES: u64 = 1 << 30;

/// Reads a NIfTI-1 volume: uint8, int16, uint16 or float32, with `scl_slope`/`scl_inter`
/// applied, spacing from `pixdim`, and sform/qform orientation. Of a 4D series, the first volume.
pub fn read_nifti(path: &Path, max_voxels: u64) -> Result<Volume> {
    let file = super::open_file(path).map_err(|e| Error::io(path, e))?;
    let mut br = BufReader::new(file);
    let gz = br
        .fill_buf()
        .map_err(|e| Error::io(path, e))?
        .starts_with(&[0x1f, 0x8b]);
    let res = if gz {
        read_from(flate2::read::MultiGzDecoder::new(br), max_voxels, None)
    } else {
        let len = br
            .get_ref()
            .metadata()
            .map_err(|e| Error::io(path, e))?
            .len();
        read_from(br, max_voxels, Some(len))
    };
    res.map_err(|e| prefix(path, e))
}

/// The crate's error in parsing the header (the data is read here).
fn crate_error(e: NiftiError) -> Error {
    match e {
        NiftiError::Io(e) => Error::format(format!("cannot read the header: {e}")),
        e => Error::format(format!("NIfTI: {e}")),
    }
}

/// What is read past a gzipped file's first volume to reach the stream's end, whose checksum
/// and length are checked only there: a flipped bit in the data is otherwise read silently.
/// Past a single volume only a few bytes are left; the rest of a 4D series is read too, up to
/// this much (about a second; a series longer than that goes unchecked, and says so).
const GZIP_TAIL_BYTES: u64 = 512 << 20;

/// `file_len`: the length of an uncompressed file (`None`: `src` inflates gzip data).
fn read_from<R: Read>(mut src: R, max_voxels: u64, file_len: Option<u64>) -> Result<Volume> {
    let mut raw = [0u8; HEADER_BYTES];
    let got = super::elements::fill(&mut src, &mut raw)
        .map_err(|e| Error::format(format!("cannot read the header: {e}")))?;
    if got < HEADER_BYTES {
        return Err(Error::format(format!(
            "header is truncated: {got} bytes, a NIfTI-1 header has {HEADER_BYTES}"
        )));
    }
    let size_le = i32::from_le_bytes([raw[0], raw[1], raw[2], raw[3]]);
    let size_be = i32::from_be_bytes([raw[0], raw[1], raw[2], raw[3]]);
    if size_le == 540 || size_be == 540 {
        return Err(Error::Unsupported("NIfTI-2 (only NIfTI-1 is read)".into()));
    }
    if size_le != 348 && size_be != 348 {
        return Err(Error::format(format!(
            "not a NIfTI-1 file: the header size field is {size_le}, expected 348"
        )));
    }
    let h = NiftiHeader::from_reader(&raw[..]).map_err(crate_error)?;
    if &h.magic != b"n+1\0" {
        return Err(Error::Unsupported(
            "NIfTI header without data (a .hdr/.img pair); convert it to a single .nii".into(),
        ));
    }

    // The crate reads dim as u16; the format stores i16, so negative sizes come out large.
    let dim = h.dim.map(|d| d as i16);
    let rank = dim[0];
    if !(1..=7).contains(&rank) {
        // As stored, in the byte order the header size gives (the crate guesses the order
        // from dim[0] itself, and a bad one reads swapped).
        let stored = if size_le == 348 {
            i16::from_le_bytes([raw[40], raw[41]])
        } else {
            i16::from_be_bytes([raw[40], raw[41]])
        };
        return Err(Error::format(format!(
            "dim[0] = {stored}: the rank must be 1..7"
        )));
    }
    let rank = rank as usize;
    let size = |i: usize| -> Result<u64> {
        if i > rank {
            return Ok(1);
        }
        match dim[i] {
            d if d < 0 => Err(Error::format(format!("dim[{i}] = {d} is negative"))),
            d => Ok(d as u64),
        }
    };
    let dims = [size(1)?, size(2)?, size(3)?];
    let n = check_voxels(dims, max_voxels)?;
    let mut volumes = 1u64;
    for i in 4..=rank {
        let d = size(i)?;
        if d == 0 {
            return Err(Error::format(format!("dim[{i}] is zero")));
        }
        volumes = volumes.saturating_mul(d);
    }

    let ty = h
        .data_type()
        .map_err(|_| Error::Unsupported(format!("NIfTI datatype code {} (unknown)", h.datatype)))?;
    let size_of = match ty {
        NiftiType::Uint8 | NiftiType::Int8 => 1,
        NiftiType::Int16 | NiftiType::Uint16 => 2,
        NiftiType::Float32 | NiftiType::Int32 | NiftiType::Uint32 => 4,
        NiftiType::Float64 => 8,
        other => {
            return Err(Error::Unsupported(format!(
                "NIfTI datatype {other:?} (code {}); supported: uint8, int8, int16, uint16, \
                 int32, uint32, float32, float64",
                h.datatype
            )));
        }
    };
    if h.bitpix as i32 != size_of * 8 {
        return Err(Error::format(format!(
            "bitpix is {} but datatype {ty:?} has {} bits",
            h.bitpix,
            size_of * 8
        )));
    }

    // Skip the extensions (and the 4-byte extender) to the data.
    let vox_offset = h.vox_offset;
    if !vox_offset.is_finite() || vox_offset < 352.0 {
        return Err(Error::format(format!(
            "vox_offset {vox_offset} must be at least 352 in a .nii file"
        )));
    }
    if vox_offset.fract() != 0.0 {
        return Err(Error::format(format!(
            "vox_offset {vox_offset} is not a whole number of bytes"
        )));
    }
    if vox_offset as u64 > MAX_EXTENSION_BYTES {
        return Err(Error::format(format!(
            "vox_offset {} puts the data past {} MiB of header extensions",
            vox_offset as u64,
            MAX_EXTENSION_BYTES >> 20
        )));
    }
    let skip = vox_offset as u64 - HEADER_BYTES as u64;
    let skipped = std::io::copy(&mut (&mut src).take(skip), &mut std::io::sink())
        .map_err(|e| Error::format(format!("cannot read the header extensions: {e}")))?;
    if skipped < skip {
        return Err(Error::format(format!(
            "file ends at byte {} but the data starts at {vox_offset}",
            HEADER_BYTES as u64 + skipped
        )));
    }

    // Only the first 3D volume is read, straight into its values. Types the engine does not
    // keep become the narrowest that holds them, as in the other container formats.
    let elem = match ty {
        NiftiType::Uint8 => Elem::U8,
        NiftiType::Int8 => Elem::I8,
        NiftiType::Int16 => Elem::I16,
        NiftiType::Uint16 => Elem::U16,
        NiftiType::Int32 => Elem::I32,
        NiftiType::Uint32 => Elem::U32,
        NiftiType::Float64 => Elem::F64,
        _ => Elem::F32,
    };
    let n = n as usize;
    let big = h.endianness == ::nifti::Endianness::Big;
    let mut values = ValueReader::new(elem, n, big, "the voxels")?;
    let got = values
        .read(&mut src, n)
        .map_err(|e| Error::format(format!("cannot read the data: {e}")))?;
    let need = n as u64 * elem.size() as u64;
    if got < need {
        return Err(Error::format(format!(
            "data is truncated: {got} bytes, the header describes {need}"
        )));
    }
    // The rest of the series must be there too. A gzip stream is read on to its end, so that
    // its checksum is checked.
    let mut unchecked = false;
    let rest = match file_len {
        Some(len) => Some(len.saturating_sub(vox_offset as u64 + need)),
        None => {
            let corrupt = |e: std::io::Error| Error::format(format!("gzip data is corrupt: {e}"));
            let read = std::io::copy(
                &mut (&mut src).take(GZIP_TAIL_BYTES + 1),
                &mut std::io::sink(),
            )
            .map_err(corrupt)?;
            unchecked = read > GZIP_TAIL_BYTES;
            (!unchecked).then_some(read)
        }
    };
    let others = (volumes - 1).saturating_mul(need);
    let mut extra = 0;
    if let Some(rest) = rest {
        if rest < others {
            return Err(Error::format(format!(
                "the file holds {} of the {volumes} volumes its header declares",
                1 + rest / need.max(1)
            )));
        }
        extra = rest - others;
    }
    let scalars = values.finish("the voxels")?;
    debug_assert_eq!(scalars.len(), n);
    let rounded = super::elements::rounding_note(elem, &scalars);
    let (scalars, scaling) = rescale(scalars, h.scl_slope, h.scl_inter)?;

    let mut notes = Vec::new();
    let spacing: [f32; 3] = std::array::from_fn(|i| {
        let p = h.pixdim[i + 1].abs();
        if p.is_finite() && p > 0.0 { p } else { 1.0 }
    });
    if (1..=3).any(|i| {
        let p = h.pixdim[i].abs();
        !(p.is_finite() && p > 0.0)
    }) {
        notes.push((
            "warning".to_string(),
            format!(
                "pixdim {:?} has a zero or invalid spacing; 1 is used",
                &h.pixdim[1..4]
            ),
        ));
    }
    let mut dims = dims.map(|d| d as usize);
    let mut spacing = spacing;
    let mut scalars = scalars;
    // The sform's columns carry the voxel sizes too; where they disagree with pixdim, pixdim
    // is used (as ITK does), and said.
    if let Some((a, "sform", _)) = axes(&h) {
        let sizes = a.map(|v| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt());
        let off = (0..3).any(|i| {
            let p = spacing[i] as f64;
            (sizes[i] - p).abs() > 0.01 * p.max(sizes[i])
        });
        if off {
            notes.push((
                "warning".to_string(),
                format!(
                    "the sform's voxel sizes {:.4} {:.4} {:.4} differ from pixdim {:?}; pixdim \
                     is used",
                    sizes[0], sizes[1], sizes[2], spacing
                ),
            ));
        }
    }
    match axes(&h) {
        Some((axes, which, origin)) => {
            notes.push((
                "origin".into(),
                format!("{:.3} {:.3} {:.3} (RAS)", origin[0], origin[1], origin[2]),
            ));
            match orient::plan(orient::ras_to_lps(axes)) {
                Some(p) => {
                    let (d, s, v, text) = orient::apply(&p, dims, spacing, scalars)?;
                    (dims, spacing, scalars) = (d, s, v);
                    notes.push(("orientation".into(), format!("{text} (from the {which})")));
                }
                None => notes.push((
                    "orientation".into(),
                    format!("the {which} is degenerate; rendered in index order"),
                )),
            }
        }
        None => notes.push((
            "orientation".into(),
            "no qform or sform: orientation unknown, rendered in index order".into(),
        )),
    }
    let mut vol = Volume::new(dims, spacing, scalars)?;
    if let Some(w) = rounded {
        vol = vol.with_metadata("warning", w);
    }
    vol.real_world = true;
    vol = vol.with_metadata("datatype", format!("{ty:?}").to_lowercase());
    if let Some(s) = scaling {
        vol = vol.with_metadata("scaling", s);
    }
    if volumes > 1 {
        vol = vol.with_metadata(
            "volumes",
            format!("{volumes} in the file; the first is shown"),
        );
    }
    if extra > 0 {
        vol = vol.with_metadata(
            "warning",
            format!("{extra} bytes after the data, which the header does not describe"),
        );
    }
    if unchecked {
        vol = vol.with_metadata(
            "warning",
            format!(
                "gzip checksum not checked: the file runs on for over {} MiB past its \
                 first volume",
                GZIP_TAIL_BYTES >> 20
            ),
        );
    }
    vol.metadata.extend(notes);
    Ok(vol)
}

/// Applies `value * slope + inter` where the header asks for it (slope 0 or non-finite means no
/// scaling). Integer slope and intercept whose results fit int16 keep the data int16; anything
/// else becomes float32.
/// `s` scaled by `scl_slope` and `scl_inter`, in memory reserved first; integer scaling of
/// integers that stays within int16 stays int16, float data is scaled in place.
fn rescale(s: Scalars, slope: f32, inter: f32) -> Result<(Scalars, Option<String>)> {
    let (m, b) = (slope as f64, inter as f64);
    if m == 0.0 || !m.is_finite() || !b.is_finite() || (m == 1.0 && b == 0.0) {
        return Ok((s, None));
    }
    let note = format!("scl_slope {slope}, scl_inter {inter} applied");
    let what = "the scaled voxels";
    fn into<T, U>(v: &[T], f: impl Fn(&T) -> U) -> Result<Vec<U>> {
        let mut out = super::room_for(v.len(), "the scaled voxels")?;
        out.extend(v.iter().map(f));
        Ok(out)
    }
    fn map<T: Copy + Into<f64>>(v: &[T], m: f64, b: f64) -> Result<Scalars> {
        let integral = m.fract() == 0.0 && b.fract() == 0.0;
        if integral {
            let (lo, hi) = v.iter().fold((f64::MAX, f64::MIN), |(lo, hi), &x| {
                let y = x.into() * m + b;
                (lo.min(y), hi.max(y))
            });
            if lo >= i16::MIN as f64 && hi <= i16::MAX as f64 {
                return Ok(Scalars::I16(into(v, |&x| (x.into() * m + b) as i16)?));
            }
        }
        Ok(Scalars::F32(into(v, |&x| (x.into() * m + b) as f32)?))
    }
    let out = match s {
        Scalars::U8(v) => map(&v, m, b)?,
        Scalars::U16(v) => map(&v, m, b)?,
        Scalars::I16(v) => map(&v, m, b)?,
        Scalars::F32(mut v) => {
            for x in &mut v {
                *x = (*x as f64 * m + b) as f32;
            }
            Scalars::F32(v)
        }
    };
    // Finite values that scaling took past float32's range are the scaling's doing.
    if let Scalars::F32(v) = &out
        && let Some(i) = v.iter().position(|x| !x.is_finite())
    {
        return Err(Error::format(format!(
            "{what}: scl_slope {slope} and scl_inter {inter} take voxel {i} past float32's range"
        )));
    }
    Ok((out, Some(note)))
}

/// Index-axis directions (RAS), which transform they came from, and the origin.
type Axes = ([[f64; 3]; 3], &'static str, [f64; 3]);

fn axes(h: &NiftiHeader) -> Option<Axes> {
    if h.sform_code > 0 {
        let m = [h.srow_x, h.srow_y, h.srow_z].map(|r| r.map(f64::from));
        let axes = std::array::from_fn(|i| [m[0][i], m[1][i], m[2][i]]);
        return Some((axes, "sform", [m[0][3], m[1][3], m[2][3]]));
    }
    if h.qform_code > 0 {
        let (b, c, d) = (h.quatern_b as f64, h.quatern_c as f64, h.quatern_d as f64);
        let a = (1.0 - (b * b + c * c + d * d)).max(0.0).sqrt();
        let r = [
            [
                a * a + b * b - c * c - d * d,
                2.0 * (b * c - a * d),
                2.0 * (b * d + a * c),
            ],
            [
                2.0 * (b * c + a * d),
                a * a + c * c - b * b - d * d,
                2.0 * (c * d - a * b),
            ],
            [
                2.0 * (b * d - a * c),
                2.0 * (c * d + a * b),
                a * a + d * d - b * b - c * c,
            ],
        ];
        let qfac = if h.pixdim[0] < 0.0 { -1.0 } else { 1.0 };
        let axes = std::array::from_fn(|i| {
            let s = if i == 2 { qfac } else { 1.0 };
            [r[0][i] * s, r[1][i] * s, r[2][i] * s]
        });
        let o = [h.quatern_x, h.quatern_y, h.quatern_z].map(f64::from);
        return Some((axes, "qform", o));
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::ScalarType;

    struct Nii {
        dim: [i16; 8],
        datatype: i16,
        bitpix: i16,
        pixdim: [f32; 8],
        vox_offset: f32,
        slope: f32,
        inter: f32,
        sform: Option<[[f32; 4]; 3]>,
        qform: Option<[f32; 3]>,
        magic: [u8; 4],
    }

    impl Nii {
        fn new(dims: [i16; 3], datatype: i16, bitpix: i16) -> Self {
            Nii {
                dim: [3, dims[0], dims[1], dims[2], 1, 1, 1, 1],
                datatype,
                bitpix,
                pixdim: [1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0],
                vox_offset: 352.0,
                slope: 0.0,
                inter: 0.0,
                sform: None,
                qform: None,
                magic: *b"n+1\0",
            }
        }
        fn bytes(&self, data: &[u8]) -> Vec<u8> {
            let mut h = vec![0u8; 348];
            let put = |h: &mut Vec<u8>, at: usize, b: &[u8]| h[at..at + b.len()].copy_from_slice(b);
            put(&mut h, 0, &348i32.to_le_bytes());
            for (i, d) in self.dim.iter().enumerate() {
                put(&mut h, 40 + 2 * i, &d.to_le_bytes());
            }
            put(&mut h, 70, &self.datatype.to_le_bytes());
            put(&mut h, 72, &self.bitpix.to_le_bytes());
            for (i, p) in self.pixdim.iter().enumerate() {
                put(&mut h, 76 + 4 * i, &p.to_le_bytes());
            }
            put(&mut h, 108, &self.vox_offset.to_le_bytes());
            put(&mut h, 112, &self.slope.to_le_bytes());
            put(&mut h, 116, &self.inter.to_le_bytes());
            if let Some(q) = self.qform {
                put(&mut h, 252, &1i16.to_le_bytes());
                for (i, x) in q.iter().enumerate() {
                    put(&mut h, 256 + 4 * i, &x.to_le_bytes());
                }
            }
            if let Some(s) = self.sform {
                put(&mut h, 254, &1i16.to_le_bytes());
                for (r, row) in s.iter().enumerate() {
                    for (i, x) in row.iter().enumerate() {
                        put(&mut h, 280 + 16 * r + 4 * i, &x.to_le_bytes());
                    }
                }
            }
            put(&mut h, 344, &self.magic);
            h.extend([0u8; 4]);
            h.extend(data);
            h
        }
    }

    fn tmp(name: &str) -> crate::io::scratch::Scratch {
        crate::io::scratch::file(name)
    }

    fn read_bytes(name: &str, b: &[u8]) -> Result<Volume> {
        let p = tmp(name);
        std::fs::write(&p, b).unwrap();
        read_nifti(&p, 1000)
    }

    fn gz(b: &[u8]) -> Vec<u8> {
        use std::io::Write;
        let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
        e.write_all(b).unwrap();
        e.finish().unwrap()
    }

    /// A series must hold every volume its header declares, plain or gzip; bytes past them
    /// are warned of; vox_offset is a whole number; scaling past float32 is named as such.
    #[test]
    fn series_sizes_offsets_and_scaling_overflow() {
        let mut n = Nii::new([2, 2, 2], 2, 8);
        n.dim[0] = 4;
        n.dim[4] = 3;
        let one = [7u8; 8];
        for (name, b) in [("s.nii", n.bytes(&one)), ("s.nii.gz", gz(&n.bytes(&one)))] {
            let e = read_bytes(name, &b).unwrap_err().to_string();
            assert!(e.contains("holds 1 of the 3 volumes"), "{name}: {e}");
        }
        let all = [7u8; 24];
        for (name, b) in [("t.nii", n.bytes(&all)), ("t.nii.gz", gz(&n.bytes(&all)))] {
            let v = read_bytes(name, &b).unwrap();
            assert!(
                !v.metadata.iter().any(|(k, _)| k == "warning"),
                "{name}: {v:?}"
            );
            let more = [&all[..], &[0; 5]].concat();
            let b = if name.ends_with(".gz") {
                gz(&n.bytes(&more))
            } else {
                n.bytes(&more)
            };
            let v = read_bytes(name, &b).unwrap();
            assert!(
                v.metadata
                    .iter()
                    .any(|(k, t)| k == "warning" && t.starts_with("5 bytes after the data")),
                "{name}: {v:?}"
            );
        }
        let mut n = Nii::new([2, 2, 2], 2, 8);
        n.vox_offset = 352.5;
        let e = read_bytes("o.nii", &n.bytes(&one)).unwrap_err().to_string();
        assert!(e.contains("not a whole number"), "{e}");
        let mut n = Nii::new([2, 2, 2], 2, 8);
        n.slope = 3e38;
        let e = read_bytes("f.nii", &n.bytes(&one)).unwrap_err().to_string();
        assert!(e.contains("past float32's range"), "{e}");
    }

    #[test]
    fn types_spacing_and_gzip() {
        let mut n = Nii::new([2, 1, 1], 4, 16);
        n.pixdim[1..4].copy_from_slice(&[0.5, 0.75, 2.0]);
        let data = [0x00, 0xfc, 0x07, 0x00];
        let v = read_bytes("a.nii", &n.bytes(&data)).unwrap();
        assert_eq!(v.spacing(), [0.5, 0.75, 2.0]);
        let Scalars::I16(s) = v.scalars() else {
            panic!()
        };
        assert_eq!(s, &[-1024, 7]);
        assert!(
            v.metadata
                .iter()
                .any(|(k, t)| k == "orientation" && t.contains("unknown"))
        );
        let v = read_bytes("a.nii.gz", &gz(&n.bytes(&data))).unwrap();
        assert_eq!(v.scalar_type(), ScalarType::I16);
        let n = Nii::new([1, 1, 2], 512, 16);
        let v = read_bytes("u.nii", &n.bytes(&[1, 1, 2, 0])).unwrap();
        let Scalars::U16(s) = v.scalars() else {
            panic!()
        };
        assert_eq!(s, &[257, 2]);
        let n = Nii::new([2, 1, 1], 16, 32);
        let mut d = 0.25f32.to_le_bytes().to_vec();
        d.extend(4.0f32.to_le_bytes());
        let Scalars::F32(s) = read_bytes("f.nii", &n.bytes(&d)).unwrap().scalars().clone() else {
            panic!()
        };
        assert_eq!(s, [0.25, 4.0]);
        // A 4D file: the first volume.
        let mut n = Nii::new([2, 1, 1], 2, 8);
        n.dim[0] = 4;
        n.dim[4] = 3;
        let v = read_bytes("t.nii", &n.bytes(&[1, 2, 3, 4, 5, 6])).unwrap();
        let Scalars::U8(s) = v.scalars() else {
            panic!()
        };
        assert_eq!(s, &[1, 2]);
        assert!(
            v.metadata
                .iter()
                .any(|(k, t)| k == "volumes" && t.starts_with('3'))
        );
        // Gzipped, its checksum covers the whole series, which is read on to check it.
        let mut z = gz(&n.bytes(&[1, 2, 3, 4, 5, 6]));
        let v = read_bytes("t.nii.gz", &z).unwrap();
        assert!(!v.metadata.iter().any(|(k, _)| k == "warning"));
        let at = z.len() - 8;
        z[at] ^= 1;
        let e = read_bytes("t.nii.gz", &z).unwrap_err().to_string();
        assert!(e.contains("corrupt"), "{e}");
        // A series longer than the bound is read as far as it, and says it went unchecked.
        let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        use std::io::Write;
        e.write_all(&n.bytes(&[1, 2, 3, 4, 5, 6])).unwrap();
        let zeros = vec![0u8; 1 << 20];
        for _ in 0..(GZIP_TAIL_BYTES >> 20) + 1 {
            e.write_all(&zeros).unwrap();
        }
        let v = read_bytes("long.nii.gz", &e.finish().unwrap()).unwrap();
        assert!(
            v.metadata
                .iter()
                .any(|(k, t)| k == "warning" && t.contains("not checked")),
            "{:?}",
            v.metadata
        );
    }

    /// Types the engine does not keep are read as the other container formats read them;
    /// an sform whose voxel sizes disagree with pixdim is warned of; a bad rank is named as
    /// stored.
    #[test]
    fn wider_types_sform_sizes_and_rank() {
        let n = Nii::new([2, 1, 1], 256, 8); // int8
        let v = read_bytes("i8.nii", &n.bytes(&[0xff, 5])).unwrap();
        assert!(matches!(v.scalars(), Scalars::I16(d) if d == &[-1, 5]));
        let n = Nii::new([2, 1, 1], 8, 32); // int32
        let d: Vec<u8> = [70000i32, -3]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let v = read_bytes("i32.nii", &n.bytes(&d)).unwrap();
        assert!(matches!(v.scalars(), Scalars::F32(d) if d == &[70000.0, -3.0]));
        let n = Nii::new([2, 1, 1], 768, 32); // uint32, small values
        let d: Vec<u8> = [200u32, 3].iter().flat_map(|x| x.to_le_bytes()).collect();
        let v = read_bytes("u32.nii", &n.bytes(&d)).unwrap();
        assert!(matches!(v.scalars(), Scalars::U8(d) if d == &[200, 3]));
        let n = Nii::new([2, 1, 1], 64, 64); // float64
        let d: Vec<u8> = [0.5f64, 2.25]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let v = read_bytes("f64.nii", &n.bytes(&d)).unwrap();
        assert!(matches!(v.scalars(), Scalars::F32(d) if d == &[0.5, 2.25]));
        let mut n = Nii::new([2, 1, 1], 2, 8);
        n.sform = Some([
            [3.0, 0.0, 0.0, 0.0],
            [0.0, 3.0, 0.0, 0.0],
            [0.0, 0.0, 3.0, 0.0],
        ]);
        let v = read_bytes("sf.nii", &n.bytes(&[1, 2])).unwrap();
        assert_eq!(v.spacing(), [1.0; 3]);
        assert!(
            v.metadata
                .iter()
                .any(|(k, t)| k == "warning" && t.contains("differ from pixdim")),
            "{:?}",
            v.metadata
        );
        let mut n = Nii::new([2, 1, 1], 2, 8);
        n.dim[0] = 8;
        let e = read_bytes("r8.nii", &n.bytes(&[1, 2]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("dim[0] = 8"), "{e}");
    }

    #[test]
    fn scaling() {
        let mut n = Nii::new([2, 1, 1], 2, 8);
        n.slope = 1.0;
        n.inter = -1024.0;
        let Scalars::I16(s) = read_bytes("s1.nii", &n.bytes(&[0, 200]))
            .unwrap()
            .scalars()
            .clone()
        else {
            panic!()
        };
        assert_eq!(s, [-1024, -824]);
        n.slope = 0.5;
        n.inter = 0.0;
        let Scalars::F32(s) = read_bytes("s2.nii", &n.bytes(&[1, 200]))
            .unwrap()
            .scalars()
            .clone()
        else {
            panic!()
        };
        assert_eq!(s, [0.5, 100.0]);
        // Integer scaling that overflows int16 goes to float.
        let mut n = Nii::new([1, 1, 1], 512, 16);
        n.slope = 2.0;
        assert!(matches!(
            read_bytes("s3.nii", &n.bytes(&60000u16.to_le_bytes()))
                .unwrap()
                .scalars(),
            Scalars::F32(_)
        ));
    }

    #[test]
    fn flipped_header_flips_data() {
        // sform with negative x (LAS, the "radiological" storage) and identity y, z: in LPS
        // terms y points anterior and must flip; x points left already.
        let mut n = Nii::new([2, 2, 1], 2, 8);
        n.sform = Some([
            [-1.0, 0.0, 0.0, 90.0],
            [0.0, 1.0, 0.0, -126.0],
            [0.0, 0.0, 1.0, -72.0],
        ]);
        let v = read_bytes("las.nii", &n.bytes(&[0, 1, 2, 3])).unwrap();
        let Scalars::U8(s) = v.scalars() else {
            panic!()
        };
        assert_eq!(s, &[2, 3, 0, 1]);
        let o = &v
            .metadata
            .iter()
            .find(|(k, _)| k == "orientation")
            .unwrap()
            .1;
        assert!(
            o.contains("LAS") && o.contains("y flipped") && o.contains("sform"),
            "{o}"
        );
        // The usual RAS: x and y flip.
        n.sform = Some([
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
        ]);
        let v = read_bytes("ras.nii", &n.bytes(&[0, 1, 2, 3])).unwrap();
        let Scalars::U8(s) = v.scalars() else {
            panic!()
        };
        assert_eq!(s, &[3, 2, 1, 0]);
        // qform (identity rotation) with qfac -1: z points inferior and flips.
        let mut n = Nii::new([1, 1, 2], 2, 8);
        n.pixdim[0] = -1.0;
        n.qform = Some([0.0, 0.0, 0.0]);
        let v = read_bytes("q.nii", &n.bytes(&[5, 6])).unwrap();
        let Scalars::U8(s) = v.scalars() else {
            panic!()
        };
        assert_eq!(s, &[6, 5]);
    }

    #[test]
    fn malformed() {
        let check = |name: &str, b: &[u8], want: &str| {
            let e = read_bytes(name, b).unwrap_err();
            assert!(e.to_string().contains(want), "{name}: {e}");
            e
        };
        let n = Nii::new([2, 2, 2], 2, 8);
        check("m1.nii", &n.bytes(&[0; 7]), "truncated");
        check("m2.nii", &n.bytes(&[])[..200], "header is truncated");
        check("m3.nii.gz", &gz(&n.bytes(&[0; 5])), "truncated");
        check("m4.nii", &Nii::new([0, 2, 2], 2, 8).bytes(&[]), "zero");
        check("m5.nii", &Nii::new([-2, 2, 2], 2, 8).bytes(&[]), "negative");
        let e = check(
            "m6.nii",
            &Nii::new([30000, 30000, 30000], 2, 8).bytes(&[]),
            "too large",
        );
        assert!(matches!(e, Error::TooLarge { .. }));
        check(
            "m7.nii",
            &Nii::new([2, 2, 2], 32, 64).bytes(&[0; 64]),
            "Complex",
        );
        check(
            "m8.nii",
            &Nii::new([2, 2, 2], 2, 16).bytes(&[0; 8]),
            "bitpix",
        );
        check("m9.nii", &Nii::new([2, 2, 2], 999, 8).bytes(&[0; 8]), "999");
        let mut bad = Nii::new([2, 2, 2], 2, 8);
        bad.magic = *b"ni1\0";
        check("m10.nii", &bad.bytes(&[0; 8]), ".hdr/.img");
        bad.magic = *b"xyz\0";
        check("m11.nii", &bad.bytes(&[0; 8]), "NIfTI");
        let mut bad = Nii::new([2, 2, 2], 2, 8);
        bad.vox_offset = 100.0;
        check("m12.nii", &bad.bytes(&[0; 8]), "vox_offset");
        bad.vox_offset = 5000.0;
        check("m13.nii", &bad.bytes(&[0; 8]), "data starts at 5000");
        let mut bad = Nii::new([2, 2, 2], 2, 8);
        bad.dim[0] = 9;
        check("m14.nii", &bad.bytes(&[0; 8]), "rank");
        check(
            "m15.nii",
            b"not a nifti file at all, but long enough? no.",
            "header is truncated",
        );
        check("m16.nii", &vec![7u8; 400], "not a NIfTI-1 file");
    }

    #[test]
    fn shared_colin27() {
        let p = Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../../shared/data/colin27_t1.nii.gz"
        ));
        if !p.exists() {
            eprintln!("skipping: ../shared/data not found");
            return;
        }
        let v = read_nifti(p, crate::volume::DEFAULT_MAX_VOXELS).unwrap();
        assert_eq!(v.dims(), [181, 217, 181]);
        assert_eq!(v.scalar_type(), ScalarType::U8);
        assert_eq!(v.spacing(), [1.0, 1.0, 1.0]);
        let o = &v
            .metadata
            .iter()
            .find(|(k, _)| k == "orientation")
            .unwrap()
            .1;
        eprintln!("colin27 orientation: {o}");
    }
}
