//! MetaImage (ITK): `.mha` with the data after the header (`ElementDataFile = LOCAL`), `.mhd`
//! with the data in other files (one file, a `LIST` of slice files, or a `%d` pattern).
//!
//! The header is `Key = Value` lines ending with `ElementDataFile`. Only the header is read
//! before the declared size is checked against the voxel limit.

use super::clip;
use super::elements::{Elem, ValueReader};
use super::orient;
use super::raw::prefix;
use crate::error::{Error, Result};
use crate::volume::{Volume, check_voxels};
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

const MAX_HEADER_BYTES: u64 = 1 << 20;
const MAX_LINES: usize = 100_000;

#[derive(Default)]
struct Header {
    object_type: Option<String>,
    ndims: Option<usize>,
    dims: Vec<u64>,
    element_type: Option<String>,
    spacing: Option<Vec<f64>>,
    element_size: Option<Vec<f64>>,
    big_endian: bool,
    binary: bool,
    compressed: bool,
    compressed_size: Option<u64>,
    header_size: i64,
    channels: u64,
    transform: Option<Vec<f64>>,
    offset: Option<String>,
    anatomical: Option<String>,
    modality: Option<String>,
    data_file: String,
    list: Vec<String>,
}

/// Where the element data is.
enum Source {
    /// After the header in the same file, from this byte offset.
    Local(u64),
    File(PathBuf),
    /// One file per slice.
    Slices(Vec<PathBuf>),
}

/// Reads a MetaImage volume: MET_UCHAR, MET_CHAR (as int16), MET_USHORT, MET_SHORT,
/// MET_UINT/MET_INT (narrowest type that holds the values), MET_FLOAT, MET_DOUBLE (as float32);
/// raw or zlib (`CompressedData = True`).
pub fn read_metaimage(path: &Path, max_voxels: u64) -> Result<Volume> {
    read(path, max_voxels).map_err(|e| prefix(path, e))
}

fn read(path: &Path, max_voxels: u64) -> Result<Volume> {
    let file = super::open_file(path).map_err(|e| Error::io(path, e))?;
    let file_len = file.metadata().map_err(|e| Error::io(path, e))?.len();
    let mut r = BufReader::new(file);
    let (h, header_len) = parse_header(&mut r)?;
    drop(r);

    if let Some(t) = &h.object_type
        && !t.eq_ignore_ascii_case("image")
    {
        return Err(Error::Unsupported(format!(
            "MetaImage ObjectType '{t}' (only Image)"
        )));
    }
    // A key missing may have been written after ElementDataFile, where the header ends.
    const LAST: &str = "(a MetaImage header ends at its ElementDataFile line: keys after it \
                        are not read)";
    let ndims = h
        .ndims
        .ok_or_else(|| Error::format(format!("header has no NDims {LAST}")))?;
    if !(2..=3).contains(&ndims) {
        return Err(Error::Unsupported(format!(
            "MetaImage NDims = {ndims} (2 or 3 only)"
        )));
    }
    if h.dims.len() != ndims {
        return Err(Error::format(format!(
            "DimSize has {} values, NDims is {ndims}{}",
            h.dims.len(),
            if h.dims.is_empty() {
                format!(" {LAST}")
            } else {
                String::new()
            }
        )));
    }
    let dims = [h.dims[0], h.dims[1], if ndims == 3 { h.dims[2] } else { 1 }];
    let n = check_voxels(dims, max_voxels)?;
    let type_name = h
        .element_type
        .as_deref()
        .ok_or_else(|| Error::format("header has no ElementType"))?;
    let elem = parse_element_type(type_name)?;
    if h.channels > 1 {
        return Err(Error::Unsupported(format!(
            "{} channels per voxel (ElementNumberOfChannels); only scalar volumes are rendered",
            h.channels
        )));
    }
    if !h.binary {
        return Err(Error::Unsupported(
            "MetaImage text data (BinaryData = False)".into(),
        ));
    }

    let source = source_of(path, &h, header_len)?;
    let data_files = match &source {
        Source::File(f) => vec![f.clone()],
        Source::Slices(files) => files.clone(),
        Source::Local(_) => Vec::new(),
    };
    for f in &data_files {
        super::check_named_data_file(f)?;
    }
    let mut values = ValueReader::new(elem, n, h.big_endian, "the voxels")?;
    match source {
        Source::Local(start) => read_stream(
            path,
            start,
            file_len,
            &mut values,
            n as u64,
            &h,
            "the data after the header",
        )?,
        Source::File(f) => {
            let len = std::fs::metadata(&f)
                .map_err(|e| data_file_error(&f, e))?
                .len();
            read_stream(
                &f,
                0,
                len,
                &mut values,
                n as u64,
                &h,
                &format!("data file {}", f.display()),
            )?
        }
        Source::Slices(files) => {
            if files.len() as u64 != dims[2] {
                return Err(Error::format(format!(
                    "ElementDataFile lists {} files for {} slices",
                    files.len(),
                    dims[2]
                )));
            }
            for f in &files {
                let len = std::fs::metadata(f)
                    .map_err(|e| data_file_error(f, e))?
                    .len();
                read_stream(
                    f,
                    0,
                    len,
                    &mut values,
                    dims[0] * dims[1],
                    &h,
                    &format!("slice file {}", f.display()),
                )?;
            }
        }
    }
    let scalars = values.finish("the voxels")?;

    let spacing = spacing_of(&h, ndims)?;
    let mut dims = dims.map(|d| d as usize);
    let mut spacing = spacing;
    let mut scalars = scalars;
    let mut orientation = None;
    if let Some(m) = &h.transform {
        let axes = axes_of(m, ndims)?;
        match orient::plan(axes) {
            Some(p) => {
                let (d, s, v, text) = orient::apply(&p, dims, spacing, scalars)?;
                (dims, spacing, scalars) = (d, s, v);
                orientation = Some(text);
            }
            None => {
                orientation = Some("TransformMatrix is degenerate; rendered in index order".into())
            }
        }
    }
    let rounded = super::elements::rounding_note(elem, &scalars);
    let mut vol = Volume::new(dims, spacing, scalars)?;
    if let Some(w) = rounded {
        vol = vol.with_metadata("warning", w);
    }
    for f in data_files {
        vol = vol.with_source(f);
    }
    vol.hounsfield = looks_like_hu(elem, h.modality.as_deref(), vol.value_range().0);
    if let Some(o) = orientation {
        vol = vol.with_metadata("orientation", o);
    }
    if let Some(o) = &h.offset {
        vol = vol.with_metadata("origin", o.clone());
    }
    if let Some(a) = &h.anatomical {
        vol = vol.with_metadata("anatomical orientation", a.clone());
    }
    if let Some(m) = &h.modality {
        vol = vol.with_metadata("modality", m.clone());
    }
    vol = vol.with_metadata("element type", type_name.to_string());
    if h.compressed {
        vol = vol.with_metadata("compression", "zlib");
    }
    Ok(vol)
}

/// A signed-short MetaImage is taken to be CT in Hounsfield units when the header says CT, or
/// when it says nothing and the data goes below zero: CT exported from DICOM by ITK keeps HU
/// (air at -1024, padding lower still), while MR magnitudes and unsigned CT numbers are never
/// negative.
fn looks_like_hu(elem: Elem, modality: Option<&str>, min: f64) -> bool {
    if elem != Elem::I16 {
        return false;
    }
    match modality.map(|m| m.trim().to_ascii_uppercase()) {
        Some(m) if m == "MET_MOD_CT" || m == "CT" => true,
        Some(m) if m != "MET_MOD_UNKNOWN" => false,
        _ => min < 0.0,
    }
}

fn parse_element_type(t: &str) -> Result<Elem> {
    Ok(match t.trim().to_ascii_uppercase().as_str() {
        "MET_UCHAR" => Elem::U8,
        "MET_CHAR" => Elem::I8,
        "MET_USHORT" => Elem::U16,
        "MET_SHORT" => Elem::I16,
        "MET_UINT" => Elem::U32,
        "MET_INT" => Elem::I32,
        "MET_FLOAT" => Elem::F32,
        "MET_DOUBLE" => Elem::F64,
        _ => {
            return Err(Error::Unsupported(format!(
                "MetaImage ElementType '{t}' (known: MET_UCHAR, MET_CHAR, MET_USHORT, MET_SHORT, \
                 MET_UINT, MET_INT, MET_FLOAT, MET_DOUBLE)"
            )));
        }
    })
}

fn data_file_error(f: &Path, e: std::io::Error) -> Error {
    Error::format(format!("data file {} cannot be read: {e}", f.display()))
}

/// Reads `count` values of element data (after inflating, if compressed) onto `values`, from
/// `path` starting at `start`, honouring HeaderSize; every size disagreement is an error
/// naming both numbers.
fn read_stream(
    path: &Path,
    start: u64,
    file_len: u64,
    values: &mut ValueReader,
    count: u64,
    h: &Header,
    what: &str,
) -> Result<()> {
    let elem_size = values.elem_size();
    let need = count * elem_size as u64;
    let count = count as usize;
    let avail = file_len.saturating_sub(start);
    let file = super::open_file(path).map_err(|e| data_file_error(path, e))?;
    let mut f = BufReader::with_capacity(1 << 16, file);
    let seek = |f: &mut BufReader<std::fs::File>, offset: u64| {
        f.seek(SeekFrom::Start(offset))
            .map(drop)
            .map_err(|e| Error::io(path, e))
    };
    if h.compressed {
        if h.header_size == -1 {
            return Err(Error::format(
                "HeaderSize = -1 cannot be used with compressed data",
            ));
        }
        let skip = h.header_size.max(0) as u64;
        let have = avail.saturating_sub(skip);
        let csize = match h.compressed_size {
            Some(c) if c > have => {
                return Err(Error::format(format!(
                    "CompressedDataSize is {c} bytes but {what} has only {have}"
                )));
            }
            Some(c) => c,
            None => have,
        };
        // zlib never grows data by more than a few bytes per 16 KiB block.
        let bound = need + need / 64 + (1 << 16);
        if csize > bound {
            return Err(Error::format(format!(
                "{what} has {csize} compressed bytes, far more than {need} bytes of data can need"
            )));
        }
        seek(&mut f, start + skip)?;
        return super::inflate_values(
            BufReader::new(f.take(csize)),
            values,
            (0, count),
            elem_size,
            what,
        );
    }
    let from = if h.header_size == -1 {
        // -1: the data is the last `need` bytes, after a header of unknown size.
        if avail < need {
            return Err(Error::format(format!(
                "{what} is truncated: {avail} bytes, expected {need}"
            )));
        }
        file_len - need
    } else {
        let skip = h.header_size as u64;
        if skip > avail {
            return Err(Error::format(format!(
                "HeaderSize {skip} passes the end of {what}, which has {avail} bytes"
            )));
        }
        let expect = skip + need;
        let after = |skip: u64| {
            if skip > 0 {
                format!(" after {skip} header bytes")
            } else {
                String::new()
            }
        };
        if avail < expect {
            return Err(Error::format(format!(
                "{what} is truncated: {avail} bytes, the header describes {need}{}",
                after(skip)
            )));
        }
        if avail > expect {
            return Err(Error::format(format!(
                "{what} has {avail} bytes but the header describes {need}{} (header/data size \
                 mismatch; HeaderSize = -1 reads the last {need} bytes)",
                after(skip)
            )));
        }
        start + skip
    };
    seek(&mut f, from)?;
    let got = values.read(&mut f, count).map_err(|e| Error::io(path, e))?;
    if got < need {
        return Err(Error::format(format!(
            "{what} is truncated: {got} bytes, expected {need}"
        )));
    }
    Ok(())
}

fn parse_header<R: BufRead>(r: &mut R) -> Result<(Header, u64)> {
    let mut h = Header {
        binary: true,
        ..Default::default()
    };
    let mut limited = r.take(MAX_HEADER_BYTES);
    let mut consumed = 0u64;
    let mut line = Vec::new();
    let mut lines = 0usize;
    loop {
        line.clear();
        let n = limited
            .read_until(b'\n', &mut line)
            .map_err(|e| Error::format(format!("cannot read header: {e}")))?;
        if n == 0 {
            return Err(Error::format(if consumed >= MAX_HEADER_BYTES {
                "header is longer than 1 MiB without an ElementDataFile line".to_string()
            } else {
                "header ends without an ElementDataFile line".to_string()
            }));
        }
        consumed += n as u64;
        lines += 1;
        if lines > MAX_LINES {
            return Err(Error::format("header is implausibly long"));
        }
        let text = std::str::from_utf8(&line).map_err(|_| {
            Error::format(format!(
                "header line {lines} is not text (is this a MetaImage file?)"
            ))
        })?;
        let text = text.trim();
        if text.is_empty() || text.starts_with('#') {
            continue;
        }
        let Some((key, value)) = text.split_once('=') else {
            return Err(Error::format(format!(
                "header line {lines} '{}' has no '='",
                clip(text)
            )));
        };
        let key = key.trim().to_ascii_lowercase();
        let value = value.trim();
        let bad = |what: &str| Error::format(format!("bad {what} '{}'", clip(value)));
        match key.as_str() {
            "objecttype" => h.object_type = Some(value.to_string()),
            "ndims" => h.ndims = Some(value.parse().map_err(|_| bad("NDims"))?),
            "dimsize" => h.dims = numbers(value).map_err(|_| bad("DimSize"))?,
            "elementtype" => h.element_type = Some(value.to_string()),
            "elementspacing" => {
                h.spacing = Some(numbers(value).map_err(|_| bad("ElementSpacing"))?)
            }
            "elementsize" => h.element_size = Some(numbers(value).map_err(|_| bad("ElementSize"))?),
            "binarydatabyteordermsb" | "elementbyteordermsb" => {
                h.big_endian = boolean(value).ok_or_else(|| bad("byte order"))?
            }
            "binarydata" => h.binary = boolean(value).ok_or_else(|| bad("BinaryData"))?,
            "compresseddata" => {
                h.compressed = boolean(value).ok_or_else(|| bad("CompressedData"))?
            }
            "compresseddatasize" => {
                h.compressed_size = Some(value.parse().map_err(|_| bad("CompressedDataSize"))?)
            }
            "headersize" => {
                h.header_size = value.parse().map_err(|_| bad("HeaderSize"))?;
                if h.header_size < -1 {
                    return Err(bad("HeaderSize"));
                }
            }
            "elementnumberofchannels" => {
                h.channels = value.parse().map_err(|_| bad("ElementNumberOfChannels"))?
            }
            "transformmatrix" | "rotation" | "orientation" => {
                h.transform = Some(numbers(value).map_err(|_| bad("TransformMatrix"))?)
            }
            "offset" | "position" | "origin" => h.offset = Some(value.to_string()),
            "anatomicalorientation" => h.anatomical = Some(value.to_string()),
            "modality" => h.modality = Some(value.to_string()),
            "elementdatafile" => {
                h.data_file = value.to_string();
                break;
            }
            _ => {}
        }
    }
    // A LIST's file names follow, one a line, to the end of the header file.
    if h.data_file.to_ascii_uppercase().starts_with("LIST") {
        loop {
            line.clear();
            let n = limited
                .read_until(b'\n', &mut line)
                .map_err(|e| Error::format(format!("cannot read file list: {e}")))?;
            if n == 0 {
                break;
            }
            consumed += n as u64;
            let name = std::str::from_utf8(&line)
                .map_err(|_| Error::format("file list is not text"))?
                .trim();
            if !name.is_empty() {
                h.list.push(name.to_string());
                if h.list.len() > MAX_LINES {
                    return Err(Error::format("file list is implausibly long"));
                }
            }
        }
    }
    Ok((h, consumed))
}

fn numbers<T: std::str::FromStr>(v: &str) -> std::result::Result<Vec<T>, T::Err> {
    v.split_whitespace().map(str::parse).collect()
}

fn boolean(v: &str) -> Option<bool> {
    match v.to_ascii_lowercase().as_str() {
        "true" | "1" | "yes" => Some(true),
        "false" | "0" | "no" => Some(false),
        _ => None,
    }
}

fn source_of(header: &Path, h: &Header, header_len: u64) -> Result<Source> {
    let v = h.data_file.trim();
    if v.is_empty() {
        return Err(Error::format("ElementDataFile is empty"));
    }
    if v.eq_ignore_ascii_case("local") {
        return Ok(Source::Local(header_len));
    }
    let dir = header.parent().unwrap_or(Path::new("."));
    let join = |f: &str| {
        let p = Path::new(f);
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            dir.join(p)
        }
    };
    if v.to_ascii_uppercase().starts_with("LIST") {
        let kind = v[4..].trim();
        if !kind.is_empty() && !kind.eq_ignore_ascii_case("2d") {
            return Err(Error::Unsupported(format!(
                "MetaImage 'ElementDataFile = {v}' (only LIST or LIST 2D)"
            )));
        }
        if h.list.is_empty() {
            return Err(Error::format(
                "ElementDataFile = LIST is followed by no file names",
            ));
        }
        return Ok(Source::Slices(h.list.iter().map(|f| join(f)).collect()));
    }
    // A pattern: `name%03d.raw first last [step]`.
    let toks: Vec<&str> = v.split_whitespace().collect();
    if v.contains('%') && toks.len() >= 3 {
        let nums: Vec<i64> = toks[1..]
            .iter()
            .map(|t| t.parse())
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| {
                Error::format(format!(
                    "ElementDataFile pattern '{v}' needs: PATTERN FIRST LAST [STEP]"
                ))
            })?;
        let (first, last, step) = match nums[..] {
            [a, b] => (a, b, 1),
            [a, b, s] => (a, b, s),
            _ => {
                return Err(Error::format(format!(
                    "ElementDataFile pattern '{v}' needs: PATTERN FIRST LAST [STEP]"
                )));
            }
        };
        // In i128: the difference of two i64s, and MIN / -1, overflow i64.
        let (span, step128) = (last as i128 - first as i128, step as i128);
        if step == 0 || span.signum() * step128.signum() < 0 {
            return Err(Error::format(format!(
                "ElementDataFile pattern '{v}' has an empty or endless range"
            )));
        }
        let count = span / step128 + 1;
        if count > MAX_LINES as i128 {
            return Err(Error::format(format!(
                "ElementDataFile pattern '{v}' names too many files"
            )));
        }
        let mut files = Vec::new();
        for k in 0..count {
            // Within first..=last, so it fits an i64.
            let i = (first as i128 + k * step128) as i64;
            files.push(join(&format_pattern(toks[0], i)?));
        }
        return Ok(Source::Slices(files));
    }
    Ok(Source::File(join(v)))
}

/// printf-style `%d`, `%3d`, `%03d` (the one conversion MetaImage patterns use).
fn format_pattern(pat: &str, i: i64) -> Result<String> {
    let bad = || {
        Error::format(format!(
            "ElementDataFile pattern '{pat}' must hold one %d, %Nd or %0Nd"
        ))
    };
    let pos = pat.find('%').ok_or_else(bad)?;
    let rest = &pat[pos + 1..];
    let digits = rest.find(|c: char| !c.is_ascii_digit()).ok_or_else(bad)?;
    if rest.as_bytes().get(digits) != Some(&b'd') {
        return Err(bad());
    }
    let spec = &rest[..digits];
    let width: usize = if spec.is_empty() {
        0
    } else {
        spec.parse().map_err(|_| bad())?
    };
    if width > 20 {
        return Err(bad());
    }
    let tail = &rest[digits + 1..];
    if tail.contains('%') {
        return Err(bad());
    }
    let num = if spec.starts_with('0') {
        format!("{i:0width$}")
    } else {
        format!("{i:width$}")
    };
    Ok(format!("{}{num}{tail}", &pat[..pos]))
}

fn spacing_of(h: &Header, ndims: usize) -> Result<[f32; 3]> {
    let s = h.spacing.as_ref().or(h.element_size.as_ref());
    let Some(s) = s else { return Ok([1.0; 3]) };
    if s.len() < ndims {
        return Err(Error::format(format!(
            "ElementSpacing has {} values, NDims is {ndims}",
            s.len()
        )));
    }
    Ok([
        s[0] as f32,
        s[1] as f32,
        if ndims == 3 { s[2] as f32 } else { 1.0 },
    ])
}

/// TransformMatrix rows are the directions of the index axes in ITK's LPS frame.
fn axes_of(m: &[f64], ndims: usize) -> Result<[[f64; 3]; 3]> {
    if m.len() != ndims * ndims {
        return Err(Error::format(format!(
            "TransformMatrix has {} values, expected {}",
            m.len(),
            ndims * ndims
        )));
    }
    Ok(if ndims == 3 {
        [[m[0], m[1], m[2]], [m[3], m[4], m[5]], [m[6], m[7], m[8]]]
    } else {
        [[m[0], m[1], 0.0], [m[2], m[3], 0.0], [0.0, 0.0, 1.0]]
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::{ScalarType, Scalars};
    use std::io::Write;

    fn tmp(_name: &str) -> crate::io::scratch::Scratch {
        crate::io::scratch::dir()
    }

    fn write(p: &Path, bytes: &[u8]) {
        std::fs::write(p, bytes).unwrap();
    }

    fn mha(header: &str, data: &[u8]) -> Vec<u8> {
        let mut v = header.as_bytes().to_vec();
        v.extend_from_slice(data);
        v
    }

    /// The 8-bit voxels `p` reads as.
    fn bytes_of(p: &Path) -> Vec<u8> {
        match read_metaimage(p, 1000).unwrap().scalars() {
            Scalars::U8(s) => s.clone(),
            other => panic!("not 8-bit: {other:?}"),
        }
    }
    /// The error reading `p` gives.
    fn error_of(p: &Path) -> String {
        read_metaimage(p, 1000).unwrap_err().to_string()
    }
    fn zlib(data: &[u8]) -> Vec<u8> {
        let mut e = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
        e.write_all(data).unwrap();
        e.finish().unwrap()
    }

    const BASE: &str = "ObjectType = Image\nNDims = 3\nDimSize = 2 2 2\nElementType = MET_UCHAR\n";

    #[test]
    fn local_raw_types_and_byte_order() {
        let d = tmp("types");
        let p = d.join("a.mha");
        let h = "ObjectType = Image\nNDims = 3\nDimSize = 2 1 1\nElementType = MET_SHORT\n\
                 BinaryDataByteOrderMSB = True\nElementSpacing = 0.5 0.5 2\nElementDataFile = LOCAL\n";
        write(&p, &mha(h, &[0xfc, 0x00, 0x00, 0x07]));
        let v = read_metaimage(&p, 1000).unwrap();
        assert_eq!(v.spacing(), [0.5, 0.5, 2.0]);
        let Scalars::I16(s) = v.scalars() else {
            panic!()
        };
        assert_eq!(s, &[-1024, 7]);
        assert!(v.hounsfield, "negative signed shorts read as HU");

        let h = "NDims = 3\nDimSize = 2 1 1\nElementType = MET_CHAR\nElementSize = 1 1 3\nElementDataFile = LOCAL\n";
        write(&p, &mha(h, &[0xff, 0x05]));
        let v = read_metaimage(&p, 1000).unwrap();
        assert_eq!(v.scalar_type(), ScalarType::I16);
        assert_eq!(v.spacing(), [1.0, 1.0, 3.0]);
        assert!(!v.hounsfield);
        let Scalars::I16(s) = v.scalars() else {
            panic!()
        };
        assert_eq!(s, &[-1, 5]);

        let h = "NDims = 3\nDimSize = 1 1 2\nElementType = MET_FLOAT\nElementByteOrderMSB = False\nElementDataFile = LOCAL\n";
        let mut data = 1.5f32.to_le_bytes().to_vec();
        data.extend(2.5f32.to_le_bytes());
        write(&p, &mha(h, &data));
        let Scalars::F32(s) = read_metaimage(&p, 1000).unwrap().scalars().clone() else {
            panic!()
        };
        assert_eq!(s, [1.5, 2.5]);

        let h = "NDims = 3\nDimSize = 2 1 1\nElementType = MET_USHORT\nModality = MET_MOD_MR\nElementDataFile = LOCAL\n";
        write(&p, &mha(h, &[0x01, 0x01, 0x02, 0x00]));
        let v = read_metaimage(&p, 1000).unwrap();
        let Scalars::U16(s) = v.scalars() else {
            panic!()
        };
        assert_eq!(s, &[257, 2]);
        assert!(
            v.metadata
                .iter()
                .any(|(k, v)| k == "modality" && v == "MET_MOD_MR")
        );
    }

    #[test]
    fn local_zlib_and_size_errors() {
        let d = tmp("zlib");
        let p = d.join("z.mha");
        let data: Vec<u8> = (0..8).collect();
        let z = zlib(&data);
        let h = format!(
            "{BASE}CompressedData = True\nCompressedDataSize = {}\nElementDataFile = LOCAL\n",
            z.len()
        );
        write(&p, &mha(&h, &z));
        let v = read_metaimage(&p, 1000).unwrap();
        let Scalars::U8(s) = v.scalars() else {
            panic!()
        };
        assert_eq!(s, &data);
        // Declared compressed size larger than what follows.
        let h2 = h.replace(
            &format!("= {}\n", z.len()),
            &format!("= {}\n", z.len() + 10),
        );
        write(&p, &mha(&h2, &z));
        let e = error_of(&p);
        assert!(e.contains("CompressedDataSize"), "{e}");
        // Declared size too small: the zlib stream is cut.
        let h3 = h.replace(&format!("= {}\n", z.len()), "= 5\n");
        write(&p, &mha(&h3, &z));
        let e = error_of(&p);
        assert!(e.contains("compressed data"), "{e}");
        // Stream holds fewer bytes than the dimensions need.
        let h4 = format!(
            "{}CompressedData = True\nElementDataFile = LOCAL\n",
            BASE.replace("2 2 2", "3 2 2")
        );
        write(&p, &mha(&h4, &z));
        let e = error_of(&p);
        assert!(e.contains("expected 12"), "{e}");
        // Not zlib at all.
        let h5 = format!("{BASE}CompressedData = True\nElementDataFile = LOCAL\n");
        write(&p, &mha(&h5, &[1, 2, 3, 4, 5, 6, 7, 8]));
        assert!(read_metaimage(&p, 1000).is_err());
        // Bytes after the zlib stream, without a compressed size and within a declared one
        // that is too large for the stream: the decoder alone stops at its end.
        let junk = [&z[..], b"GARBAGE"].concat();
        write(&p, &mha(&h5, &junk));
        let e = error_of(&p);
        assert!(
            e.contains("bytes follow the end of the compressed data"),
            "{e}"
        );
        let h6 = h.replace(&format!("= {}\n", z.len()), &format!("= {}\n", junk.len()));
        write(&p, &mha(&h6, &junk));
        let e = error_of(&p);
        assert!(
            e.contains("bytes follow the end of the compressed data"),
            "{e}"
        );
    }

    #[test]
    fn malformed_headers() {
        let d = tmp("bad");
        let p = d.join("b.mha");
        let check = |h: &str, data: &[u8], want: &str| {
            write(&p, &mha(h, data));
            let e = read_metaimage(&p, 1000).unwrap_err();
            assert!(e.to_string().contains(want), "{h:?}: {e}");
            e
        };
        let local = |extra: &str| format!("{BASE}{extra}ElementDataFile = LOCAL\n");
        check(&local(""), &[0; 7], "truncated");
        check(&local(""), &[0; 9], "size mismatch");
        check(
            &local("").replace("MET_UCHAR", "MET_COMPLEX"),
            &[0; 8],
            "ElementType 'MET_COMPLEX'",
        );
        check(&local("").replace("2 2 2", "0 2 2"), &[], "zero");
        check(
            &local("").replace("2 2 2", "2 2"),
            &[],
            "DimSize has 2 values",
        );
        check(&local("").replace("2 2 2", "2 -2 2"), &[], "bad DimSize");
        let e = check(
            &local("").replace("2 2 2", "100000 100000 100000"),
            &[],
            "too large",
        );
        assert!(matches!(e, Error::TooLarge { .. }));
        check(
            &local("ElementNumberOfChannels = 3\n"),
            &[0; 24],
            "channels",
        );
        check(
            &local("BinaryData = False\n"),
            b"1 2 3 4 5 6 7 8",
            "text data",
        );
        check(
            &local("TransformMatrix = 1 0 0\n"),
            &[0; 8],
            "TransformMatrix has 3",
        );
        check(&local("ElementSpacing = 1 0 1\n"), &[0; 8], "spacing");
        check(BASE, &[], "without an ElementDataFile");
        check(
            &local("").replace("NDims = 3", "NDims = 4"),
            &[],
            "NDims = 4",
        );
        check(
            "ObjectType = Image\nthis line is wrong\n",
            &[],
            "has no '='",
        );
        check(
            &local("HeaderSize = -1\nCompressedData = True\n"),
            &[0; 8],
            "HeaderSize = -1",
        );
        write(&p, b"\x89PNG\r\n\x1a\n\0\0\0binary");
        assert!(read_metaimage(&p, 1000).is_err());
    }

    #[test]
    fn detached_file_header_size_list_and_pattern() {
        let d = tmp("detached");
        let data: Vec<u8> = (0..8).collect();
        // One file with a 3-byte header.
        let mut raw = vec![9, 9, 9];
        raw.extend(&data);
        write(&d.join("a.raw"), &raw);
        let hp = d.join("a.mhd");
        write(
            &hp,
            format!("{BASE}HeaderSize = 3\nElementDataFile = a.raw\n").as_bytes(),
        );
        assert_eq!(bytes_of(&hp), data);
        write(
            &hp,
            format!("{BASE}HeaderSize = -1\nElementDataFile = a.raw\n").as_bytes(),
        );
        assert_eq!(bytes_of(&hp), data);
        write(&hp, format!("{BASE}ElementDataFile = a.raw\n").as_bytes());
        let e = error_of(&hp);
        assert!(e.contains("11 bytes") && e.contains("describes 8"), "{e}");
        write(
            &hp,
            format!("{BASE}ElementDataFile = missing.raw\n").as_bytes(),
        );
        let e = error_of(&hp);
        assert!(e.contains("missing.raw"), "{e}");

        // LIST: one file per slice.
        write(&d.join("s0.raw"), &data[..4]);
        write(&d.join("s1.raw"), &data[4..]);
        write(
            &hp,
            format!("{BASE}ElementDataFile = LIST\ns0.raw\ns1.raw\n").as_bytes(),
        );
        assert_eq!(bytes_of(&hp), data);
        write(
            &hp,
            format!("{BASE}ElementDataFile = LIST 2D\ns0.raw\n").as_bytes(),
        );
        let e = error_of(&hp);
        assert!(e.contains("lists 1 files for 2 slices"), "{e}");

        // Pattern, zlib per slice.
        write(&d.join("img001.z"), &zlib(&data[..4]));
        write(&d.join("img002.z"), &zlib(&data[4..]));
        write(
            &hp,
            format!("{BASE}CompressedData = True\nElementDataFile = img%03d.z 1 2 1\n").as_bytes(),
        );
        assert_eq!(bytes_of(&hp), data);
        write(
            &hp,
            format!("{BASE}ElementDataFile = img%03s.z 1 2\n").as_bytes(),
        );
        assert!(
            read_metaimage(&hp, 1000)
                .unwrap_err()
                .to_string()
                .contains("%0Nd")
        );
        assert_eq!(format_pattern("x%d.raw", 7).unwrap(), "x7.raw");
        assert_eq!(format_pattern("x%4d", 7).unwrap(), "x   7");
    }

    #[test]
    fn transform_matrix_flips_data() {
        let d = tmp("flip");
        let p = d.join("f.mha");
        let data: Vec<u8> = (0..8).collect();
        // z runs inferior (a stack written top-down): flipped so the head stays upright.
        let h = format!(
            "{BASE}TransformMatrix = 1 0 0 0 1 0 0 0 -1\nOffset = 0 0 10\nElementDataFile = LOCAL\n"
        );
        write(&p, &mha(&h, &data));
        let v = read_metaimage(&p, 1000).unwrap();
        let Scalars::U8(s) = v.scalars() else {
            panic!()
        };
        assert_eq!(s, &[4, 5, 6, 7, 0, 1, 2, 3]);
        let o = &v
            .metadata
            .iter()
            .find(|(k, _)| k == "orientation")
            .unwrap()
            .1;
        assert!(o.contains("LPI") && o.contains("z flipped"), "{o}");
        // Oblique: said so.
        let h = format!(
            "{BASE}TransformMatrix = 0.9 0.43589 0 -0.43589 0.9 0 0 0 1\nElementDataFile = LOCAL\n"
        );
        write(&p, &mha(&h, &data));
        let v = read_metaimage(&p, 1000).unwrap();
        let o = &v
            .metadata
            .iter()
            .find(|(k, _)| k == "orientation")
            .unwrap()
            .1;
        assert!(o.contains("not axis-aligned"), "{o}");
    }

    fn shared(name: &str) -> Option<PathBuf> {
        let p = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/data")).join(name);
        if p.exists() {
            Some(p)
        } else {
            eprintln!("skipping: ../shared/data not found");
            None
        }
    }

    #[test]
    fn shared_cranium_ct() {
        let Some(p) = shared("cranium_ct.mha") else {
            return;
        };
        let v = read_metaimage(&p, crate::volume::DEFAULT_MAX_VOXELS).unwrap();
        assert_eq!(v.dims(), [256, 256, 108]);
        assert_eq!(v.scalar_type(), ScalarType::I16);
        let s = v.spacing();
        assert!(
            (s[0] - 0.957).abs() < 1e-4 && (s[2] - 1.5).abs() < 1e-6,
            "{s:?}"
        );
        assert!(v.hounsfield);
        let (lo, hi) = v.value_range();
        assert_eq!((lo, hi), (-1024.0, 2986.0));
        let Scalars::I16(d) = v.scalars() else {
            panic!()
        };
        let air = d.iter().filter(|&&x| x < -500).count() as f64 / d.len() as f64;
        assert!((air - 0.66).abs() < 0.02, "air fraction {air}");
    }

    #[test]
    fn shared_lobster() {
        let Some(p) = shared("lobster.mhd") else {
            return;
        };
        let v = read_metaimage(&p, crate::volume::DEFAULT_MAX_VOXELS).unwrap();
        assert_eq!(v.dims(), [301, 324, 56]);
        assert_eq!(v.spacing(), [1.0, 1.0, 1.4]);
        let Scalars::U8(d) = v.scalars() else {
            panic!()
        };
        let zeros = d.iter().filter(|&&x| x == 0).count() as f64 / d.len() as f64;
        assert!((zeros - 0.30).abs() < 0.02, "zero fraction {zeros}");
        assert!(!v.hounsfield);
    }
}
