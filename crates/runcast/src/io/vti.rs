//! VTK XML ImageData (`.vti`), as ParaView saves it: point-data scalars written as ascii, base64
//! inline ("binary") or appended (raw or base64), optionally zlib-compressed in blocks.
//!
//! Types: UInt8, Int8 (as int16), UInt16, Int16, Float32, Float64 (as float32); Int32 and UInt32
//! become the narrowest type that holds every value (float32 past 16 bits, exact to 2^24).
//! 64-bit integers are refused.

use super::elements::Elem;
use super::orient;
use super::raw::prefix;
use crate::error::{Error, Result};
use crate::volume::{Scalars, Volume, check_voxels};
use base64::Engine;
use quick_xml::events::{BytesStart, Event};
use std::io::Read;
use std::path::Path;

/// The XML up to `WholeExtent` must fit in this many bytes (it is the second element).
const PREFIX_BYTES: u64 = 1 << 20;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Fmt {
    Ascii,
    Binary,
    Appended,
}

#[derive(Debug)]
struct Array {
    ty: String,
    name: Option<String>,
    components: usize,
    format: Fmt,
    offset: u64,
    text: String,
}

#[derive(Default)]
struct Doc {
    file_type: Option<String>,
    big_endian: bool,
    header_64: bool,
    compressed: bool,
    whole_extent: Option<[i64; 6]>,
    origin: Option<[f64; 3]>,
    spacing: Option<[f64; 3]>,
    direction: Option<[f64; 9]>,
    pieces: Vec<Option<[i64; 6]>>,
    active: Option<String>,
    point_arrays: Vec<Array>,
    cell_arrays: usize,
}

/// Reads the point-data scalars of a `.vti` file.
pub fn read_vti(path: &Path, max_voxels: u64) -> Result<Volume> {
    read(path, max_voxels).map_err(|e| prefix(path, e))
}

fn read(path: &Path, max_voxels: u64) -> Result<Volume> {
    let f = super::open_file(path).map_err(|e| Error::io(path, e))?;
    let len = f.metadata().map_err(|e| Error::io(path, e))?.len();
    // The size is checked from the head of the file before the whole of it is read.
    let mut head = Vec::new();
    f.take(PREFIX_BYTES)
        .read_to_end(&mut head)
        .map_err(|e| Error::io(path, e))?;
    let extent = find_attr(&head, "WholeExtent").ok_or_else(|| {
        Error::format("no ImageData WholeExtent near the start (is this a .vti file?)")
    })?;
    let dims = dims_of(&parse_extent(&extent)?)?;
    let n = check_voxels(dims, max_voxels)?;
    // Ascii needs the most room: about 25 characters for a float64.
    let bound = (n as u64).saturating_mul(32).saturating_add(PREFIX_BYTES);
    if len > bound {
        return Err(Error::format(format!(
            "file is {len} bytes, more than {bound} that {n} voxels can need"
        )));
    }
    let bytes = if len <= head.len() as u64 {
        head
    } else {
        drop(head);
        super::read_file_limited(path, bound)?
    };
    parse(&bytes, max_voxels)
}

fn parse(bytes: &[u8], max_voxels: u64) -> Result<Volume> {
    // Raw appended data is not XML: parse the text before it, and index into it by offset.
    let appended_at = find(bytes, b"<AppendedData");
    let xml = &bytes[..appended_at.unwrap_or(bytes.len())];
    let xml =
        std::str::from_utf8(xml).map_err(|_| Error::format("the XML part is not UTF-8 text"))?;
    let doc = parse_xml(xml)?;

    if doc.file_type.as_deref() != Some("ImageData") {
        return Err(Error::Unsupported(format!(
            "VTK file type '{}' (only ImageData, .vti)",
            doc.file_type.as_deref().unwrap_or("none")
        )));
    }
    let whole = doc
        .whole_extent
        .ok_or_else(|| Error::format("ImageData has no WholeExtent"))?;
    let dims = dims_of(&whole)?;
    let n = check_voxels(dims, max_voxels)?;
    match doc.pieces.as_slice() {
        [] => return Err(Error::format("ImageData has no Piece")),
        [p] => {
            if let Some(e) = p
                && *e != whole
            {
                return Err(Error::Unsupported(format!(
                    "a piece with extent {e:?} inside WholeExtent {whole:?} (only whole pieces)"
                )));
            }
        }
        more => {
            return Err(Error::Unsupported(format!(
                "{} pieces (only single-piece .vti files)",
                more.len()
            )));
        }
    }
    let array = match &doc.active {
        Some(name) => doc
            .point_arrays
            .iter()
            .find(|a| a.name.as_deref() == Some(name.as_str())),
        None => None,
    }
    .or(doc.point_arrays.first());
    let Some(array) = array else {
        return Err(if doc.cell_arrays > 0 {
            Error::Unsupported(
                "only cell data in this file; point-data scalars are rendered".into(),
            )
        } else {
            Error::format("no point-data DataArray")
        });
    };
    if array.components != 1 {
        return Err(Error::Unsupported(format!(
            "array '{}' has {} components; only scalars are rendered",
            array.name.as_deref().unwrap_or(""),
            array.components
        )));
    }
    let elem = match array.ty.as_str() {
        "UInt8" => Elem::U8,
        "Int8" => Elem::I8,
        "UInt16" => Elem::U16,
        "Int16" => Elem::I16,
        "UInt32" => Elem::U32,
        "Int32" => Elem::I32,
        "Float32" => Elem::F32,
        "Float64" => Elem::F64,
        other => {
            return Err(Error::Unsupported(format!(
                "DataArray type '{other}' (known: UInt8, Int8, UInt16, Int16, UInt32, Int32, \
                 Float32, Float64)"
            )));
        }
    };
    let need = n * elem.size();
    let scalars = match array.format {
        Fmt::Ascii => ascii(&array.text, elem, n)?,
        Fmt::Binary => {
            let text: Vec<u8> = array
                .text
                .bytes()
                .filter(|b| !b.is_ascii_whitespace())
                .collect();
            let data = from_base64(&doc, &text, need)?;
            elem.decode(&data, doc.big_endian)?
        }
        Fmt::Appended => {
            let start = appended_at.ok_or_else(|| {
                Error::format("a DataArray is 'appended' but the file has no AppendedData")
            })?;
            let (raw, data) = appended_payload(&bytes[start..])?;
            let from = usize::try_from(array.offset)
                .ok()
                .filter(|&o| o <= data.len())
                .ok_or_else(|| {
                    Error::format(format!(
                        "appended offset {} is past the {} bytes of appended data",
                        array.offset,
                        data.len()
                    ))
                })?;
            let data = &data[from..];
            let bytes = if raw {
                from_raw(&doc, data, need)?
            } else {
                let text: Vec<u8> = data
                    .iter()
                    .copied()
                    .take_while(|&b| b != b'<')
                    .filter(|b| !b.is_ascii_whitespace())
                    .collect();
                from_base64(&doc, &text, need)?.into()
            };
            elem.decode(&bytes, doc.big_endian)?
        }
    };

    // Negative spacing (older VTK's way to flip an axis) is a flipped direction.
    let sp = doc.spacing.unwrap_or([1.0; 3]);
    let spacing = sp.map(|s| s.abs() as f32);
    let mut axes: [[f64; 3]; 3] = match doc.direction {
        Some(m) => std::array::from_fn(|i| [m[i], m[3 + i], m[6 + i]]),
        None => [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    };
    for (a, s) in axes.iter_mut().zip(sp) {
        if s < 0.0 {
            *a = a.map(|x| -x);
        }
    }
    let mut dims = dims.map(|d| d as usize);
    let mut spacing = spacing;
    let mut scalars = scalars;
    let mut orientation = None;
    match orient::plan(axes) {
        Some(p) if !p.is_identity() || p.oblique_deg > 0.5 => {
            let (d, s, v, text) = orient::apply(&p, dims, spacing, scalars)?;
            (dims, spacing, scalars) = (d, s, v);
            orientation = Some(text);
        }
        Some(_) => {}
        None => orientation = Some("Direction is degenerate; rendered in index order".to_string()),
    }
    let rounded = super::elements::rounding_note(elem, &scalars);
    let mut vol = Volume::new(dims, spacing, scalars)?;
    if let Some(w) = rounded {
        vol = vol.with_metadata("warning", w);
    }
    if let Some(name) = &array.name {
        vol = vol.with_metadata("array", name.clone());
    }
    vol = vol.with_metadata("element type", array.ty.clone());
    if let Some(o) = doc.origin {
        vol = vol.with_metadata("origin", format!("{} {} {}", o[0], o[1], o[2]));
    }
    if let Some(o) = orientation {
        vol = vol.with_metadata("orientation", o);
    }
    if doc.compressed {
        vol = vol.with_metadata("compression", "zlib");
    }
    Ok(vol)
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// The value of `name="..."` anywhere in `bytes` (for the size check before parsing).
fn find_attr(bytes: &[u8], name: &str) -> Option<String> {
    let at = find(bytes, format!("{name}=").as_bytes())? + name.len() + 1;
    let quote = *bytes.get(at)?;
    if quote != b'"' && quote != b'\'' {
        return None;
    }
    let rest = bytes.get(at + 1..)?;
    let end = rest.iter().position(|&b| b == quote)?;
    Some(String::from_utf8_lossy(&rest[..end]).into_owned())
}

fn numbers<T: std::str::FromStr, const N: usize>(v: &str, what: &str) -> Result<[T; N]> {
    let vals: Vec<T> = v
        .split_whitespace()
        .map(|t| {
            t.parse()
                .map_err(|_| Error::format(format!("bad {what} '{v}'")))
        })
        .collect::<Result<_>>()?;
    vals.try_into()
        .map_err(|_| Error::format(format!("{what} '{v}' needs {N} numbers")))
}

fn parse_extent(v: &str) -> Result<[i64; 6]> {
    numbers(v, "extent")
}

fn dims_of(e: &[i64; 6]) -> Result<[u64; 3]> {
    let mut d = [0u64; 3];
    for i in 0..3 {
        let (a, b) = (e[2 * i], e[2 * i + 1]);
        if b < a {
            return Err(Error::format(format!(
                "extent {e:?} is empty along axis {i} (zero voxels)"
            )));
        }
        d[i] = (b as i128 - a as i128 + 1)
            .try_into()
            .map_err(|_| Error::format(format!("extent {e:?} is absurd")))?;
    }
    Ok(d)
}

fn attrs(e: &BytesStart) -> Result<Vec<(String, String)>> {
    e.attributes()
        .map(|a| {
            let a = a.map_err(|err| Error::format(format!("bad XML attribute: {err}")))?;
            Ok((a.key.as_ref().to_string(), a.value.into_owned()))
        })
        .collect()
}

fn parse_xml(xml: &str) -> Result<Doc> {
    let mut doc = Doc::default();
    let mut reader = quick_xml::Reader::from_str(xml);
    let mut stack: Vec<String> = Vec::new();
    let mut current: Option<Array> = None;
    loop {
        let ev = match reader.read_event() {
            Ok(ev) => ev,
            // The text is cut before AppendedData: unclosed elements there are expected.
            Err(e) if appended_cut(&e) => break,
            Err(e) => {
                return Err(Error::format(format!(
                    "bad XML at byte {}: {e}",
                    reader.error_position()
                )));
            }
        };
        let (e, empty) = match ev {
            Event::Start(e) => (e, false),
            Event::Empty(e) => (e, true),
            Event::Text(t) => {
                if let Some(a) = current.as_mut() {
                    a.text.push_str(&t);
                }
                continue;
            }
            Event::CData(t) => {
                if let Some(a) = current.as_mut() {
                    a.text.push_str(&t);
                }
                continue;
            }
            Event::End(e) => {
                if e.local_name().as_ref() == "DataArray"
                    && let Some(a) = current.take()
                {
                    doc.point_arrays.push(a);
                }
                stack.pop();
                continue;
            }
            Event::Eof => break,
            _ => continue,
        };
        {
            {
                let name = e.local_name().as_ref().to_string();
                let a = attrs(&e)?;
                let get = |k: &str| a.iter().find(|(key, _)| key == k).map(|(_, v)| v.as_str());
                let parent = stack.last().map(String::as_str);
                match name.as_str() {
                    "VTKFile" => {
                        doc.file_type = get("type").map(str::to_string);
                        doc.big_endian = match get("byte_order") {
                            None | Some("LittleEndian") => false,
                            Some("BigEndian") => true,
                            Some(o) => {
                                return Err(Error::format(format!("unknown byte_order '{o}'")));
                            }
                        };
                        doc.header_64 = match get("header_type") {
                            None | Some("UInt32") => false,
                            Some("UInt64") => true,
                            Some(t) => {
                                return Err(Error::Unsupported(format!("header_type '{t}'")));
                            }
                        };
                        doc.compressed = match get("compressor") {
                            None | Some("") => false,
                            Some("vtkZLibDataCompressor") => true,
                            Some(c) => {
                                return Err(Error::Unsupported(format!(
                                    "compressor '{c}' (only vtkZLibDataCompressor)"
                                )));
                            }
                        };
                    }
                    "ImageData" => {
                        if let Some(v) = get("WholeExtent") {
                            doc.whole_extent = Some(parse_extent(v)?);
                        }
                        if let Some(v) = get("Origin") {
                            doc.origin = Some(numbers(v, "Origin")?);
                        }
                        if let Some(v) = get("Spacing") {
                            doc.spacing = Some(numbers(v, "Spacing")?);
                        }
                        if let Some(v) = get("Direction") {
                            doc.direction = Some(numbers(v, "Direction")?);
                        }
                    }
                    "Piece" => doc
                        .pieces
                        .push(get("Extent").map(parse_extent).transpose()?),
                    "PointData" => doc.active = get("Scalars").map(str::to_string),
                    "DataArray" if parent == Some("PointData") => {
                        let format = match get("format") {
                            Some("ascii") => Fmt::Ascii,
                            Some("binary") => Fmt::Binary,
                            Some("appended") => Fmt::Appended,
                            f => {
                                return Err(Error::format(format!(
                                    "DataArray format '{}' (ascii, binary or appended)",
                                    f.unwrap_or("missing")
                                )));
                            }
                        };
                        let offset = match get("offset") {
                            Some(o) => o
                                .trim()
                                .parse()
                                .map_err(|_| Error::format(format!("bad offset '{o}'")))?,
                            None => 0,
                        };
                        let components = match get("NumberOfComponents") {
                            Some(c) => c.trim().parse().map_err(|_| {
                                Error::format(format!("bad NumberOfComponents '{c}'"))
                            })?,
                            None => 1,
                        };
                        let arr = Array {
                            ty: get("type").unwrap_or("").to_string(),
                            name: get("Name").map(str::to_string),
                            components,
                            format,
                            offset,
                            text: String::new(),
                        };
                        if empty {
                            doc.point_arrays.push(arr);
                        } else {
                            current = Some(arr);
                        }
                    }
                    "DataArray" if parent == Some("CellData") => doc.cell_arrays += 1,
                    _ => {}
                }
                if !empty {
                    stack.push(name);
                }
            }
        }
    }
    // A file cut inside a DataArray: keep what was read, so the error says "truncated".
    if let Some(a) = current.take() {
        doc.point_arrays.push(a);
    }
    Ok(doc)
}

/// quick-xml reports elements still open at the end of input; the XML is cut before
/// AppendedData on purpose, so that is not an error here.
fn appended_cut(e: &quick_xml::Error) -> bool {
    matches!(
        e,
        quick_xml::Error::IllFormed(quick_xml::errors::IllFormedError::MissingEndTag(_))
    )
}

/// The bytes after `_` in `<AppendedData encoding="raw">_...`, and whether they are raw.
fn appended_payload(from: &[u8]) -> Result<(bool, &[u8])> {
    let close = from
        .iter()
        .position(|&b| b == b'>')
        .ok_or_else(|| Error::format("AppendedData tag is not closed"))?;
    let tag = String::from_utf8_lossy(&from[..close]);
    let raw = if tag.contains("encoding=\"base64\"") || tag.contains("encoding='base64'") {
        false
    } else if tag.contains("encoding=\"raw\"") || tag.contains("encoding='raw'") {
        true
    } else {
        return Err(Error::format("AppendedData encoding must be raw or base64"));
    };
    let rest = &from[close + 1..];
    let us = rest
        .iter()
        .position(|&b| b == b'_')
        .ok_or_else(|| Error::format("AppendedData has no '_' marker"))?;
    if rest[..us].iter().any(|b| !b.is_ascii_whitespace()) {
        return Err(Error::format("AppendedData has data before its '_' marker"));
    }
    Ok((raw, before_closing(&rest[us + 1..])))
}

/// Appended data up to its closing tag, where the file has one (the last `</AppendedData>`,
/// with only `</VTKFile>` and white space after it), so that data shorter than its header
/// says is found truncated instead of taking the closing tags in as voxels. The white space
/// VTK writes before the tag stays: binary data may end in bytes that look like it.
fn before_closing(data: &[u8]) -> &[u8] {
    const TAG: &[u8] = b"</AppendedData>";
    // The tags close the file: only its last few KiB are searched.
    let from = data.len().saturating_sub(4096);
    let Some(at) = data[from..]
        .windows(TAG.len())
        .rposition(|w| w == TAG)
        .map(|k| from + k)
    else {
        return data;
    };
    let tail = String::from_utf8_lossy(&data[at + TAG.len()..]);
    let tail = tail.trim();
    if tail.is_empty() || tail == "</VTKFile>" {
        &data[..at]
    } else {
        data
    }
}

fn word_size(doc: &Doc) -> usize {
    if doc.header_64 { 8 } else { 4 }
}

fn read_word(doc: &Doc, b: &[u8]) -> u64 {
    let mut w = [0u8; 8];
    let n = word_size(doc);
    w[..n].copy_from_slice(&b[..n]);
    if doc.big_endian {
        w[..n].reverse();
    }
    u64::from_le_bytes(w)
}

/// The block layout of a compressed array: uncompressed size of each block and compressed
/// sizes, checked against `need` before anything is inflated.
struct Blocks {
    raw_sizes: Vec<usize>,
    sizes: Vec<usize>,
}

impl Blocks {
    fn header_len(doc: &Doc, count: u64) -> u64 {
        count
            .saturating_add(3)
            .saturating_mul(word_size(doc) as u64)
    }

    /// Parses the header (`count, block size, last block size, compressed sizes...`).
    fn parse(doc: &Doc, h: &[u8], need: usize) -> Result<Blocks> {
        let ws = word_size(doc);
        let count = read_word(doc, h);
        let bs = read_word(doc, &h[ws..]);
        let last = read_word(doc, &h[2 * ws..]);
        // Every block but the last is full: the count follows from the size.
        let expect = if bs == 0 {
            0
        } else {
            (need as u64).div_ceil(bs)
        };
        if count != expect || (count > 0 && last > bs) {
            return Err(Error::format(format!(
                "compressed header describes {count} blocks of {bs} bytes (last {last}), \
                 which does not hold the {need} bytes the extent needs"
            )));
        }
        // The header must hold every block's size before a table of them is made: its count
        // comes from the file, and a block size of 1 would ask for one entry per byte.
        let want = Self::header_len(doc, count) as usize;
        if h.len() < want {
            return Err(Error::format(format!(
                "compressed header is truncated: {} bytes, {want} needed",
                h.len()
            )));
        }
        let mut raw_sizes = vec![bs as usize; count as usize];
        if let Some(l) = raw_sizes.last_mut()
            && last != 0
        {
            *l = last as usize;
        }
        let total: usize = raw_sizes.iter().sum();
        if total != need {
            return Err(Error::format(format!(
                "compressed blocks hold {total} bytes, the extent needs {need} (header/data size mismatch)"
            )));
        }
        let sizes: Vec<usize> = (0..count as usize)
            .map(|i| read_word(doc, &h[(3 + i) * ws..]) as usize)
            .collect();
        // Their sum is what the data must hold; a hostile header makes it overflow.
        if sizes
            .iter()
            .try_fold(0usize, |a, &c| a.checked_add(c))
            .is_none_or(|t| t > isize::MAX as usize)
        {
            return Err(Error::format(
                "compressed block sizes add up to more than any file holds",
            ));
        }
        Ok(Blocks { raw_sizes, sizes })
    }

    /// The blocks' compressed bytes (their sum was checked by [`Blocks::parse`]).
    fn compressed_len(&self) -> usize {
        self.sizes.iter().sum()
    }

    fn inflate(&self, data: &[u8]) -> Result<Vec<u8>> {
        let len = self.compressed_len();
        if data.len() < len {
            return Err(Error::format(format!(
                "compressed data is truncated: {} bytes, the block header says {len}",
                data.len(),
            )));
        }
        // Deflate expands at most about 1032-fold: a header that declares far more than its
        // data could hold gets no reservation of that size (see `inflate_exact`).
        let declared: usize = self.raw_sizes.iter().sum();
        let mut out = super::room_for(declared.min(len.saturating_mul(1032)), "compressed data")?;
        let mut at = 0;
        for (i, (&c, &r)) in self.sizes.iter().zip(&self.raw_sizes).enumerate() {
            out.extend(super::inflate_exact(
                &data[at..at + c],
                r,
                &format!("block {i}"),
            )?);
            at += c;
        }
        Ok(out)
    }
}

/// Raw appended data at its offset: a size header, then the bytes (or the compressed blocks).
/// The array's bytes: inflated, or where it is not compressed, the file's own.
fn from_raw<'a>(doc: &Doc, data: &'a [u8], need: usize) -> Result<std::borrow::Cow<'a, [u8]>> {
    let ws = word_size(doc);
    let short = || {
        Error::format(format!(
            "appended data is truncated: {} bytes left at the offset",
            data.len()
        ))
    };
    if doc.compressed {
        if data.len() < 3 * ws {
            return Err(short());
        }
        let b = Blocks::parse(doc, data, need)?;
        let hl = Blocks::header_len(doc, b.sizes.len() as u64) as usize;
        return b.inflate(&data[hl..]).map(Into::into);
    }
    if data.len() < ws {
        return Err(short());
    }
    let size = read_word(doc, data);
    if size != need as u64 {
        return Err(Error::format(format!(
            "array header says {size} bytes, the extent needs {need} (header/data size mismatch)"
        )));
    }
    let body = &data[ws..];
    if body.len() < need {
        return Err(Error::format(format!(
            "appended data is truncated: {} bytes, {need} needed",
            body.len()
        )));
    }
    Ok(body[..need].into())
}

fn b64(text: &[u8]) -> Result<Vec<u8>> {
    base64::engine::general_purpose::STANDARD
        .decode(text)
        .map_err(|e| Error::format(format!("base64 data is corrupt: {e}")))
}

fn chars_for(bytes: u64) -> usize {
    usize::try_from(bytes.div_ceil(3).saturating_mul(4)).unwrap_or(usize::MAX)
}

/// Base64 data: VTK encodes the header and the data as two separate base64 runs; some writers
/// encode both as one. The separate form is tried first, then the joint one.
fn from_base64(doc: &Doc, text: &[u8], need: usize) -> Result<Vec<u8>> {
    let separate = base64_parts(doc, text, need, true);
    match separate {
        Ok(v) => Ok(v),
        Err(first) => base64_parts(doc, text, need, false).map_err(|_| first),
    }
}

fn base64_parts(doc: &Doc, text: &[u8], need: usize, separate: bool) -> Result<Vec<u8>> {
    let ws = word_size(doc);
    let take = |n: usize| -> Result<&[u8]> {
        text.get(..n).ok_or_else(|| {
            Error::format(format!(
                "base64 data is truncated: {} characters, {n} needed",
                text.len()
            ))
        })
    };
    // The first word(s) of the header come from a prefix of whole base64 quanta, which holds
    // no padding in either layout: one word uncompressed, three (count, sizes) compressed.
    let words = if doc.compressed { 3 } else { 1 };
    let first = b64(take(chars_for((words * ws) as u64))?)?;
    if first.len() < words * ws {
        return Err(Error::format("base64 data is too short for its header"));
    }
    if doc.compressed {
        // The block count gives the header's length.
        let nblocks = read_word(doc, &first);
        if nblocks > need as u64 + 1 {
            return Err(Error::format(format!(
                "compressed header claims {nblocks} blocks for {need} bytes"
            )));
        }
        let hl = Blocks::header_len(doc, nblocks);
        if separate {
            let hc = chars_for(hl);
            let header = b64(take(hc)?)?;
            let blocks = Blocks::parse(doc, &header, need)?;
            let dc = chars_for(blocks.compressed_len() as u64);
            let data = b64(text.get(hc..hc.saturating_add(dc)).ok_or_else(|| {
                Error::format(format!(
                    "base64 data is truncated: {} characters, {} needed",
                    text.len(),
                    hc.saturating_add(dc)
                ))
            })?)?;
            blocks.inflate(&data)
        } else {
            let header = b64(take(chars_for(hl).min(text.len()))?)?;
            let blocks = Blocks::parse(doc, &header, need)?;
            let all = b64(take(chars_for(
                hl.saturating_add(blocks.compressed_len() as u64),
            ))?)?;
            blocks.inflate(&all[hl as usize..])
        }
    } else {
        let size = read_word(doc, &first);
        if size != need as u64 {
            return Err(Error::format(format!(
                "array header says {size} bytes, the extent needs {need} (header/data size mismatch)"
            )));
        }
        let data = if separate {
            let hc = chars_for(ws as u64);
            let dc = chars_for(need as u64);
            b64(text.get(hc..hc + dc).ok_or_else(|| {
                Error::format(format!(
                    "base64 data is truncated: {} characters, {} needed",
                    text.len(),
                    hc.saturating_add(dc)
                ))
            })?)?
        } else {
            let all = b64(take(chars_for((ws + need) as u64))?)?;
            all[ws..].to_vec()
        };
        if data.len() != need {
            return Err(Error::format(format!(
                "base64 data holds {} bytes, {need} needed",
                data.len()
            )));
        }
        Ok(data)
    }
}

fn ascii(text: &str, elem: Elem, n: usize) -> Result<Scalars> {
    // Each value takes a character and a separator: no more room than the text can fill.
    let mut vals = super::room_for(n.min(text.len() / 2 + 1), "ascii data")?;
    for tok in text.split_whitespace() {
        if vals.len() == n {
            return Err(Error::format(format!(
                "ascii data has more than the {n} values the extent needs"
            )));
        }
        let v: f64 = tok
            .parse()
            .map_err(|_| Error::format(format!("bad ascii value '{tok}'")))?;
        vals.push(v);
    }
    if vals.len() < n {
        return Err(Error::format(format!(
            "ascii data is truncated: {} values, {n} needed",
            vals.len()
        )));
    }
    let range = |lo: f64, hi: f64| -> Result<()> {
        match vals.iter().find(|&&v| v.fract() != 0.0 || v < lo || v > hi) {
            Some(v) => Err(Error::format(format!(
                "ascii value {v} is not a valid {elem:?}"
            ))),
            None => Ok(()),
        }
    };
    Ok(match elem {
        Elem::U8 => {
            range(0.0, 255.0)?;
            Scalars::U8(vals.into_iter().map(|v| v as u8).collect())
        }
        Elem::I8 => {
            range(-128.0, 127.0)?;
            Scalars::I16(vals.into_iter().map(|v| v as i16).collect())
        }
        Elem::U16 => {
            range(0.0, 65535.0)?;
            Scalars::U16(vals.into_iter().map(|v| v as u16).collect())
        }
        Elem::I16 => {
            range(-32768.0, 32767.0)?;
            Scalars::I16(vals.into_iter().map(|v| v as i16).collect())
        }
        Elem::U32 => {
            range(0.0, u32::MAX as f64)?;
            super::elements::narrow_floats(vals)?
        }
        Elem::I32 => {
            range(i32::MIN as f64, i32::MAX as f64)?;
            super::elements::narrow_floats(vals)?
        }
        Elem::F32 | Elem::F64 => Scalars::F32(vals.into_iter().map(|v| v as f32).collect()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::ScalarType;
    use std::io::Write;

    #[derive(Clone, Copy, PartialEq, Debug)]
    enum Var {
        Ascii,
        Inline,
        InlineJoint,
        Appended,
        AppendedB64,
    }

    struct Spec {
        var: Var,
        zlib: bool,
        h64: bool,
        big: bool,
        ty: &'static str,
        data: Vec<u8>,
        ascii: String,
        extent: String,
        extra_image: String,
    }

    fn spec(var: Var, zlib: bool, h64: bool) -> Spec {
        let vals: Vec<i16> = vec![-5, 0, 1, 2, 3, 4, 300, 7];
        Spec {
            var,
            zlib,
            h64,
            big: false,
            ty: "Int16",
            data: vals.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ascii: "-5 0 1 2\n 3 4 300 7".into(),
            extent: "0 1 0 1 0 1".into(),
            extra_image: String::new(),
        }
    }

    fn word(s: &Spec, v: usize) -> Vec<u8> {
        match (s.h64, s.big) {
            (true, false) => (v as u64).to_le_bytes().to_vec(),
            (true, true) => (v as u64).to_be_bytes().to_vec(),
            (false, false) => (v as u32).to_le_bytes().to_vec(),
            (false, true) => (v as u32).to_be_bytes().to_vec(),
        }
    }

    /// (header, body) as VTK writes them.
    fn encode(s: &Spec) -> (Vec<u8>, Vec<u8>) {
        if !s.zlib {
            return (word(s, s.data.len()), s.data.clone());
        }
        let bs = 6;
        let blocks: Vec<Vec<u8>> = s
            .data
            .chunks(bs)
            .map(|c| {
                let mut e =
                    flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
                e.write_all(c).unwrap();
                e.finish().unwrap()
            })
            .collect();
        let mut h = word(s, blocks.len());
        h.extend(word(s, bs));
        h.extend(word(s, s.data.len() % bs));
        for b in &blocks {
            h.extend(word(s, b.len()));
        }
        (h, blocks.concat())
    }

    fn b64s(b: &[u8]) -> String {
        base64::engine::general_purpose::STANDARD.encode(b)
    }

    fn build(s: &Spec) -> Vec<u8> {
        let (h, body) = encode(s);
        let (format, inline, appended) = match s.var {
            Var::Ascii => ("ascii", s.ascii.clone(), None),
            Var::Inline => ("binary", format!("{}{}", b64s(&h), b64s(&body)), None),
            Var::InlineJoint => ("binary", b64s(&[h.clone(), body.clone()].concat()), None),
            Var::Appended => (
                "appended",
                String::new(),
                Some(("raw", [h.clone(), body.clone()].concat())),
            ),
            Var::AppendedB64 => (
                "appended",
                String::new(),
                Some((
                    "base64",
                    format!("{}{}", b64s(&h), b64s(&body)).into_bytes(),
                )),
            ),
        };
        let mut out = format!(
            "<?xml version=\"1.0\"?>\n<VTKFile type=\"ImageData\" version=\"1.0\" byte_order=\"{}\" header_type=\"{}\"{}>\n\
             <ImageData WholeExtent=\"{e}\" Origin=\"1 2 3\" Spacing=\"0.5 1 2\"{}>\n<Piece Extent=\"{e}\">\n\
             <PointData Scalars=\"density\">\n<DataArray type=\"Float32\" Name=\"other\" format=\"ascii\">1 2 3 4 5 6 7 8</DataArray>\n\
             <DataArray type=\"{}\" Name=\"density\" format=\"{format}\"{}>{inline}</DataArray>\n</PointData>\n<CellData/>\n</Piece>\n</ImageData>\n",
            if s.big { "BigEndian" } else { "LittleEndian" },
            if s.h64 { "UInt64" } else { "UInt32" },
            if s.zlib { " compressor=\"vtkZLibDataCompressor\"" } else { "" },
            s.extra_image,
            s.ty,
            if appended.is_some() { " offset=\"0\"" } else { "" },
            e = s.extent,
        )
        .into_bytes();
        if let Some((enc, bytes)) = appended {
            out.extend(format!("<AppendedData encoding=\"{enc}\">\n   _").as_bytes());
            out.extend(bytes);
            out.extend(b"\n</AppendedData>\n");
        }
        out.extend(b"</VTKFile>\n");
        out
    }

    fn tmp(name: &str) -> crate::io::scratch::Scratch {
        crate::io::scratch::file(name)
    }

    fn read_spec(name: &str, s: &Spec) -> Result<Volume> {
        let p = tmp(name);
        std::fs::write(&p, build(s)).unwrap();
        read_vti(&p, 1000)
    }

    #[test]
    fn every_encoding_and_header_type() {
        let vars = [
            Var::Ascii,
            Var::Inline,
            Var::InlineJoint,
            Var::Appended,
            Var::AppendedB64,
        ];
        for var in vars {
            for zlib in [false, true] {
                for h64 in [false, true] {
                    if var == Var::Ascii && (zlib || h64) {
                        continue;
                    }
                    let s = spec(var, zlib, h64);
                    let name = format!("{var:?}-{zlib}-{h64}.vti");
                    let v = read_spec(&name, &s).unwrap_or_else(|e| panic!("{name}: {e}"));
                    assert_eq!(v.dims(), [2, 2, 2], "{name}");
                    assert_eq!(v.spacing(), [0.5, 1.0, 2.0], "{name}");
                    let Scalars::I16(d) = v.scalars() else {
                        panic!("{name}")
                    };
                    assert_eq!(d, &[-5, 0, 1, 2, 3, 4, 300, 7], "{name}");
                    assert!(
                        v.metadata
                            .iter()
                            .any(|(k, t)| k == "origin" && t == "1 2 3")
                    );
                    assert!(
                        v.metadata
                            .iter()
                            .any(|(k, t)| k == "array" && t == "density")
                    );
                }
            }
        }
    }

    /// Raw appended data shorter than its header says is truncated: the closing tags after
    /// it are not voxels.
    #[test]
    fn short_raw_appended_data_is_truncated() {
        let mut s = spec(Var::Appended, false, false);
        s.ty = "UInt8";
        s.data = (0..8).collect();
        let full = build(&s);
        let at = full.windows(4).position(|w| w == b"   _").unwrap() + 4;
        // The size word (8), then three of the eight bytes.
        let mut b = full[..at + 4 + 3].to_vec();
        b.extend(b"\n</AppendedData>\n</VTKFile>\n");
        let p = tmp("short-appended.vti");
        std::fs::write(&p, &b).unwrap();
        let e = read_vti(&p, 1000).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
        // Whole, it reads.
        let p = tmp("whole-appended.vti");
        std::fs::write(&p, &full).unwrap();
        assert!(read_vti(&p, 1000).is_ok());
    }

    #[test]
    fn scalar_types_and_byte_order() {
        let mut s = spec(Var::Appended, true, false);
        s.ty = "UInt8";
        s.data = (0..8).collect();
        let Scalars::U8(d) = read_spec("u8.vti", &s).unwrap().scalars().clone() else {
            panic!()
        };
        assert_eq!(d, (0..8).collect::<Vec<u8>>());
        s.ty = "Int8";
        s.data = vec![0xff; 8];
        let v = read_spec("i8.vti", &s).unwrap();
        assert_eq!(v.scalar_type(), ScalarType::I16);
        assert_eq!(v.value_range(), (-1.0, -1.0));
        let mut s = spec(Var::Inline, false, true);
        s.big = true;
        s.ty = "UInt16";
        s.data = (0..8u16).flat_map(|v| (v * 1000).to_be_bytes()).collect();
        let Scalars::U16(d) = read_spec("u16be.vti", &s).unwrap().scalars().clone() else {
            panic!()
        };
        assert_eq!(d[7], 7000);
        let mut s = spec(Var::Appended, false, false);
        s.ty = "Float64";
        s.data = (0..8)
            .flat_map(|v| (v as f64 * 0.5).to_le_bytes())
            .collect();
        let Scalars::F32(d) = read_spec("f64.vti", &s).unwrap().scalars().clone() else {
            panic!()
        };
        assert_eq!(d[3], 1.5);
        s.ty = "Float32";
        s.data = (0..8)
            .flat_map(|v| (v as f32 * 0.25).to_le_bytes())
            .collect();
        let Scalars::F32(d) = read_spec("f32.vti", &s).unwrap().scalars().clone() else {
            panic!()
        };
        assert_eq!(d[4], 1.0);
        s.ty = "Int32";
        s.data = (0..8)
            .flat_map(|v| (v * 100_000i32).to_le_bytes())
            .collect();
        let Scalars::F32(d) = read_spec("i32.vti", &s).unwrap().scalars().clone() else {
            panic!()
        };
        assert_eq!(d[2], 200_000.0);
        s.ty = "UInt32";
        s.data = (0..8).flat_map(|v| (v * 2u32).to_le_bytes()).collect();
        assert_eq!(
            read_spec("u32.vti", &s).unwrap().scalar_type(),
            ScalarType::U8
        );
    }

    #[test]
    fn direction_and_negative_spacing_flip() {
        let mut s = spec(Var::Ascii, false, false);
        s.extent = "0 1 0 0 0 1".into();
        s.ascii = "1 2 3 4".into();
        s.extra_image = " Direction=\"1 0 0 0 1 0 0 0 -1\"".into();
        let v = read_spec("dir.vti", &s).unwrap();
        let Scalars::I16(d) = v.scalars() else {
            panic!()
        };
        assert_eq!(d, &[3, 4, 1, 2]);
        assert!(
            v.metadata
                .iter()
                .any(|(k, t)| k == "orientation" && t.contains("z flipped"))
        );
        let text = String::from_utf8(build(&s))
            .unwrap()
            .replace(" Direction=\"1 0 0 0 1 0 0 0 -1\"", "");
        let text = text.replace("Spacing=\"0.5 1 2\"", "Spacing=\"-0.5 1 2\"");
        let p = tmp("negspacing.vti");
        std::fs::write(&p, text).unwrap();
        let v = read_vti(&p, 1000).unwrap();
        assert_eq!(v.spacing()[0], 0.5);
        let Scalars::I16(d) = v.scalars() else {
            panic!()
        };
        assert_eq!(d, &[2, 1, 4, 3]);
    }

    #[test]
    fn malformed() {
        let err = |name: &str, bytes: &[u8]| -> Error {
            let p = tmp(name);
            std::fs::write(&p, bytes).unwrap();
            read_vti(&p, 1000).unwrap_err()
        };
        let check = |name: &str, bytes: &[u8], want: &str| {
            let e = err(name, bytes);
            assert!(e.to_string().contains(want), "{name}: {e}");
            e
        };
        let good = build(&spec(Var::Appended, false, false));
        let text = |s: &Spec| String::from_utf8_lossy(&build(s)).into_owned();

        // Truncated raw appended data: cut the file inside the data.
        let cut = find(&good, b"   _").unwrap() + 14;
        check("trunc.vti", &good[..cut], "truncated");
        // Truncated compressed data.
        let z = build(&spec(Var::Appended, true, false));
        let cut = find(&z, b"   _").unwrap() + 34;
        check("ztrunc.vti", &z[..cut], "truncated");
        // Compressed sizes wrong: the block header's first compressed size is off by one.
        let s = spec(Var::Appended, true, false);
        let (mut h, body) = encode(&s);
        h[12] += 1;
        let mut bad = build(&s);
        let at = find(&bad, b"   _").unwrap() + 4;
        bad.splice(at..at + h.len() + body.len(), [h, body].concat());
        check("zsize.vti", &bad, "compressed");
        // Header/data size mismatch.
        let mut s = spec(Var::Inline, false, false);
        s.data.truncate(14);
        check("mismatch.vti", &build(&s), "size mismatch");
        let mut s = spec(Var::Inline, true, false);
        s.data.truncate(14);
        check("zmismatch.vti", &build(&s), "size mismatch");
        s.data.truncate(6);
        check("zmismatch2.vti", &build(&s), "does not hold");
        // Unknown element type.
        let mut s = spec(Var::Ascii, false, false);
        s.ty = "Complex";
        check("type.vti", &build(&s), "DataArray type 'Complex'");
        s.ty = "Int64";
        check("i64.vti", &build(&s), "Int64");
        // Zero and absurd dimensions.
        let mut s = spec(Var::Ascii, false, false);
        s.extent = "0 1 0 -1 0 1".into();
        check("zero.vti", &build(&s), "zero voxels");
        s.extent = "0 99999 0 99999 0 99999".into();
        assert!(matches!(
            err("huge.vti", &build(&s)),
            Error::TooLarge { .. }
        ));
        s.extent = "0 1 0 1".into();
        check("ext4.vti", &build(&s), "needs 6 numbers");
        // Ascii with the wrong count.
        let mut s = spec(Var::Ascii, false, false);
        s.ascii = "1 2 3".into();
        check("few.vti", &build(&s), "truncated: 3 values");
        s.ascii = "1 2 3 4 5 6 7 8 9".into();
        check("many.vti", &build(&s), "more than the 8");
        s.ascii = "1 2 3 4 5 6 7 x".into();
        check("word.vti", &build(&s), "bad ascii value 'x'");
        s.ascii = "1 2 3 4 5 6 7 40000".into();
        check("range.vti", &build(&s), "not a valid");
        // Corrupt base64.
        let s = spec(Var::Inline, false, false);
        let t = text(&s).replace("format=\"binary\">", "format=\"binary\">!!!!");
        check("b64.vti", t.as_bytes(), "base64");
        // Other structural problems.
        check(
            "poly.vti",
            text(&s)
                .replace("type=\"ImageData\"", "type=\"PolyData\"")
                .as_bytes(),
            "PolyData",
        );
        check(
            "comp.vti",
            text(&s)
                .replace(
                    "Name=\"density\"",
                    "Name=\"density\" NumberOfComponents=\"3\"",
                )
                .as_bytes(),
            "3 components",
        );
        check(
            "lz4.vti",
            text(&s)
                .replace(
                    "header_type",
                    "compressor=\"vtkLZ4DataCompressor\" header_type",
                )
                .as_bytes(),
            "LZ4",
        );
        let t = text(&s);
        let cells = t
            .replace("<PointData Scalars=\"density\">", "<CellData>")
            .replace("</PointData>\n<CellData/>", "</CellData>");
        check("cells.vti", cells.as_bytes(), "cell data");
        check(
            "noext.vti",
            b"<VTKFile type=\"ImageData\"><ImageData>",
            "WholeExtent",
        );
        let off =
            text(&spec(Var::Appended, false, false)).replace("offset=\"0\"", "offset=\"9999\"");
        check("offset.vti", off.as_bytes(), "offset 9999");
        check(
            "xml.vti",
            b"<VTKFile type=\"ImageData\"><ImageData WholeExtent=\"0 1 0 1 0 1\"><Piece <<<",
            "XML",
        );
    }
}
