//! NRRD (`.nrrd` attached, `.nhdr` detached): the header is a few `key: value` lines.

use super::elements::{Elem, ValueReader};
use super::orient;
use super::raw::prefix;
use crate::error::{Error, Result};
use crate::volume::{Scalars, Volume, check_voxels};
use std::io::BufRead;
use std::path::{Path, PathBuf};

#[derive(Default)]
struct Header {
    ty: Option<Elem>,
    /// The `kinds` field, one per axis, lower case.
    kinds: Option<Vec<String>>,
    dimension: Option<usize>,
    sizes: Vec<u64>,
    spacings: Option<Vec<f32>>,
    directions: Option<Vec<Option<[f64; 3]>>>,
    /// The `space` field as written, lower case.
    space: Option<String>,
    origin: Option<String>,
    big_endian: bool,
    encoding: String,
    data_file: Option<String>,
    byte_skip: i64,
    line_skip: usize,
}

/// Reads an NRRD volume: types uint8/uint16/int16/float, encodings raw and gzip.
pub fn read_nrrd(path: &Path, max_voxels: u64) -> Result<Volume> {
    read(path, max_voxels).map_err(|e| prefix(path, e))
}

/// Longest header read before its data (10,000 lines of 100 characters).
const HEADER_MAX: u64 = 1 << 20;

/// The header's lines (the magic first), where they end, and whether an empty line ended
/// them (attached data follows it) rather than the end of `bytes`.
fn header_lines(bytes: &[u8]) -> Result<(Vec<String>, u64, bool)> {
    if !bytes.starts_with(b"NRRD000") {
        return Err(Error::format("not an NRRD file (no NRRD000x magic)"));
    }
    let mut pos = 0;
    let mut lines = Vec::new();
    loop {
        let Some(nl) = bytes[pos..].iter().position(|&b| b == b'\n') else {
            if lines.is_empty() {
                return Err(Error::format("header has no line end"));
            }
            return Ok((lines, bytes.len() as u64, false));
        };
        let line = &bytes[pos..pos + nl];
        pos += nl + 1;
        let line = std::str::from_utf8(line)
            .map_err(|_| Error::format("header is not text"))?
            .trim_end_matches('\r');
        if line.is_empty() {
            return Ok((lines, pos as u64, true));
        }
        lines.push(line.to_string());
        if lines.len() > 10_000 {
            return Err(Error::format("header is implausibly long"));
        }
    }
}

/// The header is read alone first; the data is then read from its file (this one or the
/// one it names) no further than the header says, straight into the volume's values.
fn read(path: &Path, max_voxels: u64) -> Result<Volume> {
    let head = super::read_prefix(path, HEADER_MAX)?;
    let (lines, end, ended) = header_lines(&head)?;
    let (len, head_len) = (
        std::fs::metadata(path)
            .map_err(|e| Error::io(path, e))?
            .len(),
        head.len() as u64,
    );
    drop(head);
    if !ended && len > head_len {
        return Err(Error::format(format!(
            "header is implausibly long: no empty line ends it in its first {HEADER_MAX} bytes"
        )));
    }
    let h = parse_header(&lines[1..])?;
    let ty =
        h.ty.ok_or_else(|| Error::format("header has no 'type' field"))?;
    if h.dimension != Some(3) {
        return Err(Error::Unsupported(format!(
            "NRRD dimension {} (only 3D volumes are rendered)",
            h.dimension.map_or("missing".into(), |d| d.to_string())
        )));
    }
    if h.sizes.len() != 3 {
        return Err(Error::format(format!(
            "'sizes' has {} entries, dimension is 3",
            h.sizes.len()
        )));
    }
    if let Some(d) = h.directions.as_ref().filter(|d| d.len() != 3) {
        return Err(Error::format(format!(
            "'space directions' has {} entries, dimension is 3",
            d.len()
        )));
    }
    let stacked = check_kinds(h.kinds.as_deref())?;
    let dims = [h.sizes[0], h.sizes[1], h.sizes[2]];
    let n = check_voxels(dims, max_voxels)?;
    if !matches!(h.encoding.as_str(), "raw" | "gzip" | "gz") {
        return Err(Error::Unsupported(format!(
            "NRRD encoding '{}'",
            h.encoding
        )));
    }

    if !ended && h.data_file.is_none() {
        return Err(Error::format(
            "no empty line ends the header, so no data follows it (attached data comes after \
             an empty line; or name a data file)",
        ));
    }
    let mut data_file = None;
    let scalars = match &h.data_file {
        Some(f) => {
            let f = f.trim();
            if f.is_empty() {
                return Err(Error::format("'data file' names no file"));
            }
            if f.starts_with("LIST") || f.contains(' ') && f.contains('%') {
                return Err(Error::Unsupported(
                    "NRRD multi-file data (LIST or pattern)".into(),
                ));
            }
            let dp = data_path(path, f);
            super::check_named_data_file(&dp)?;
            data_file = Some(dp.clone());
            read_data(&h, &dp, 0, ty, n).map_err(|e| match e {
                Error::Io { source, .. } => Error::format(format!(
                    "data file {} cannot be read: {source}",
                    dp.display()
                )),
                e => e,
            })?
        }
        None => read_data(&h, path, end, ty, n)?,
    };
    let spacing = spacing_of(&h)?;
    let (mut dims, mut spacing, mut scalars) = (dims.map(|d| d as usize), spacing, scalars);
    let orientation = match (&h.directions, lps_signs(h.space.as_deref())) {
        (None, _) => None,
        (Some(_), None) => Some(match &h.space {
            Some(space) => {
                format!("space '{space}' is not a patient frame; rendered in index order")
            }
            None => "space directions without a space; rendered in index order".into(),
        }),
        (Some(dirs), Some(sign)) => {
            let axes: Option<Vec<[f64; 3]>> = dirs
                .iter()
                .map(|d| d.map(|d| std::array::from_fn(|k| d[k] * sign[k])))
                .collect();
            match axes
                .as_deref()
                .and_then(|a| <[[f64; 3]; 3]>::try_from(a).ok())
            {
                Some(axes) => match orient::plan(axes) {
                    Some(p) => {
                        let (d, s, v, text) = orient::apply(&p, dims, spacing, scalars)?;
                        (dims, spacing, scalars) = (d, s, v);
                        Some(format!("{text} (from the space directions)"))
                    }
                    None => Some("space directions are degenerate; rendered in index order".into()),
                },
                None => Some("space directions are incomplete; rendered in index order".into()),
            }
        }
    };
    let rounded = super::elements::rounding_note(ty, &scalars);
    let mut vol = Volume::new(dims, spacing, scalars)?;
    if let Some(w) = rounded {
        vol = vol.with_metadata("warning", w);
    }
    if let Some(f) = data_file {
        vol = vol.with_source(f);
    }
    if let Some(o) = orientation {
        vol = vol.with_metadata("orientation", o);
    }
    if let Some(dirs) = &h.directions {
        vol = vol.with_metadata("space directions", format!("{dirs:?}"));
        if h.spacings.is_some() {
            // The format allows one or the other.
            vol = vol.with_metadata(
                "warning",
                "both 'spacings' and 'space directions' are given: the directions' lengths are \
                 the spacing",
            );
        }
    }
    if let Some(o) = &h.origin {
        vol = vol.with_metadata("origin", o.clone());
    }
    for (i, k) in &stacked {
        vol = vol.with_metadata(
            "warning",
            format!("axis {i} is of kind '{k}': its images are drawn as slices of a volume"),
        );
    }
    Ok(vol)
}

/// Refuses axes that are not spatial (colour channels, vector components): their samples are
/// not places in a volume. Returns the axes that stack images (`list`, `stack`, `time`),
/// which are drawn as a spatial axis with a warning.
fn check_kinds(kinds: Option<&[String]>) -> Result<Vec<(usize, String)>> {
    let Some(kinds) = kinds else {
        return Ok(Vec::new());
    };
    if kinds.len() != 3 {
        return Err(Error::format(format!(
            "'kinds' has {} entries, dimension is 3",
            kinds.len()
        )));
    }
    let mut stacked = Vec::new();
    for (i, k) in kinds.iter().enumerate() {
        match k.as_str() {
            "domain" | "space" | "???" | "none" => {}
            "list" | "stack" | "time" => stacked.push((i, k.clone())),
            other => {
                return Err(Error::Unsupported(format!(
                    "NRRD axis {i} of kind '{other}' (channels or components, not a place in \
                     space): runcast renders scalar volumes"
                )));
            }
        }
    }
    Ok(stacked)
}

fn truncated(have: u64, need: u64) -> Error {
    Error::format(format!(
        "data is truncated: {have} bytes, the header describes {need}"
    ))
}

/// The `n` values of the data in `file` from `start` on, past its skipped lines and bytes,
/// read as the encoding says; raw data must fill the file to its end exactly.
fn read_data(h: &Header, file: &Path, start: u64, ty: Elem, n: usize) -> Result<Scalars> {
    use std::io::{BufReader, Seek, SeekFrom};
    let io = |e| Error::io(file, e);
    let f = super::open_file(file).map_err(io)?;
    let len = f.metadata().map_err(io)?.len();
    let mut r = BufReader::with_capacity(1 << 16, f);
    r.seek(SeekFrom::Start(start)).map_err(io)?;
    let at = start + skip_lines(&mut r, h.line_skip).map_err(io)?;
    let avail = len.saturating_sub(at);
    let need = n as u64 * ty.size() as u64;
    let mut values = ValueReader::new(ty, n, h.big_endian, "the data")?;
    if h.encoding == "raw" {
        let from = if h.byte_skip == -1 {
            // -1 means the data is the last bytes of the file.
            if avail < need {
                return Err(truncated(avail, need));
            }
            len - need
        } else {
            let skip = h.byte_skip.max(0) as u64;
            let have = avail.checked_sub(skip).ok_or_else(|| {
                Error::format(format!(
                    "data is truncated: {avail} bytes, fewer than the {skip} the byte skip \
                     passes over"
                ))
            })?;
            if have != need {
                return Err(if have < need {
                    truncated(have, need)
                } else {
                    Error::format(format!(
                        "data has {have} bytes, the header describes {need}"
                    ))
                });
            }
            at + skip
        };
        r.seek(SeekFrom::Start(from)).map_err(io)?;
        let got = values.read(&mut r, n).map_err(io)?;
        if got < need {
            return Err(truncated(got, need));
        }
    } else {
        // As teem reads it: the byte skip passes over inflated bytes, and -1 (the data at the
        // file's end) is for raw data only.
        if h.byte_skip < 0 {
            return Err(Error::format(
                "byte skip -1 (the data is the file's last bytes) works only with raw encoding",
            ));
        }
        r.seek(SeekFrom::Start(at)).map_err(io)?;
        let skip = h.byte_skip as u64;
        super::inflate_values(r, &mut values, (skip, n), ty.size(), "gzip data")?;
    }
    values.finish("the data")
}

/// Passes over `n` lines; returns the bytes they took.
fn skip_lines(r: &mut impl BufRead, n: usize) -> std::io::Result<u64> {
    let mut used = 0u64;
    for _ in 0..n {
        loop {
            let buf = r.fill_buf()?;
            if buf.is_empty() {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::UnexpectedEof,
                    "'line skip' runs past the data",
                ));
            }
            let (k, done) = match buf.iter().position(|&b| b == b'\n') {
                Some(i) => (i + 1, true),
                None => (buf.len(), false),
            };
            r.consume(k);
            used += k as u64;
            if done {
                break;
            }
        }
    }
    Ok(used)
}

fn data_path(header: &Path, file: &str) -> PathBuf {
    let p = Path::new(file);
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        header.parent().unwrap_or(Path::new(".")).join(p)
    }
}

fn parse_header(lines: &[String]) -> Result<Header> {
    let mut h = Header {
        encoding: "raw".into(),
        ..Default::default()
    };
    let mut endian_given = false;
    for line in lines {
        if line.starts_with('#') {
            continue;
        }
        // Key/value pairs (`key:=value`) are free-form metadata.
        if line.contains(":=") && !line.contains(": ") {
            continue;
        }
        let Some((key, value)) = line.split_once(':') else {
            return Err(Error::format(format!(
                "header line '{}' has no ':'{}",
                super::clip(line),
                if line.contains('\0') {
                    " (data right after the header? an empty line must come between)"
                } else {
                    ""
                }
            )));
        };
        let key = key.trim().to_ascii_lowercase();
        let value = value.trim();
        match key.as_str() {
            "type" => {
                h.ty = Some(match value.to_ascii_lowercase().as_str() {
                    "uchar" | "unsigned char" | "uint8" | "uint8_t" => Elem::U8,
                    "signed char" | "int8" | "int8_t" => Elem::I8,
                    "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => {
                        Elem::U16
                    }
                    "short" | "short int" | "signed short" | "signed short int" | "int16"
                    | "int16_t" => Elem::I16,
                    "int" | "signed int" | "int32" | "int32_t" => Elem::I32,
                    "uint" | "unsigned int" | "uint32" | "uint32_t" => Elem::U32,
                    "float" => Elem::F32,
                    "double" => Elem::F64,
                    other => {
                        return Err(Error::Unsupported(format!(
                            "NRRD type '{other}' (read: 8-, 16- and 32-bit integers, float, \
                             double)"
                        )));
                    }
                })
            }
            "kinds" => {
                h.kinds = Some(
                    value
                        .split_whitespace()
                        .map(|k| k.to_ascii_lowercase())
                        .collect(),
                )
            }
            "dimension" => {
                h.dimension = Some(
                    value
                        .parse()
                        .map_err(|_| Error::format(format!("bad dimension '{value}'")))?,
                )
            }
            "sizes" => {
                h.sizes = value
                    .split_whitespace()
                    .map(|s| {
                        s.parse::<u64>()
                            .map_err(|_| Error::format(format!("bad size '{s}' in 'sizes'")))
                    })
                    .collect::<Result<_>>()?
            }
            "spacings" => {
                h.spacings = Some(
                    value
                        .split_whitespace()
                        .map(|s| {
                            s.parse::<f32>()
                                .map_err(|_| Error::format(format!("bad spacing '{s}'")))
                        })
                        .collect::<Result<_>>()?,
                )
            }
            "space directions" => h.directions = Some(parse_directions(value)?),
            "space" => h.space = Some(value.to_ascii_lowercase()),
            "space origin" => h.origin = Some(value.to_string()),
            "endian" => {
                endian_given = true;
                h.big_endian = match value {
                    "big" => true,
                    "little" => false,
                    other => return Err(Error::format(format!("unknown endian '{other}'"))),
                }
            }
            "encoding" => h.encoding = value.to_ascii_lowercase(),
            "data file" | "datafile" => {
                h.data_file = Some(value.to_string());
                // The header's lines after `data file: LIST` name the data files.
                if value.starts_with("LIST") {
                    break;
                }
            }
            "byte skip" | "byteskip" => {
                h.byte_skip = value
                    .parse()
                    .map_err(|_| Error::format(format!("bad byte skip '{value}'")))?;
                if h.byte_skip < -1 {
                    return Err(Error::format(format!("bad byte skip '{value}'")));
                }
            }
            "line skip" | "lineskip" => {
                h.line_skip = value
                    .parse()
                    .map_err(|_| Error::format(format!("bad line skip '{value}'")))?
            }
            _ => {}
        }
    }
    if !endian_given && h.ty.is_some_and(|t| t.size() > 1) {
        return Err(Error::format("multi-byte data needs an 'endian' field"));
    }
    Ok(h)
}

/// The signs that turn coordinates of an anatomical NRRD `space` into LPS; none for spaces
/// without a patient frame (scanner-xyz, 3D-right-handed, ...) and for time-varying ones.
fn lps_signs(space: Option<&str>) -> Option<[f64; 3]> {
    Some(match space? {
        "left-posterior-superior" | "lps" => [1.0, 1.0, 1.0],
        "right-anterior-superior" | "ras" => [-1.0, -1.0, 1.0],
        "left-anterior-superior" | "las" => [1.0, -1.0, 1.0],
        _ => return None,
    })
}

fn parse_directions(value: &str) -> Result<Vec<Option<[f64; 3]>>> {
    let mut out = Vec::new();
    for tok in value.split_whitespace() {
        if tok == "none" {
            out.push(None);
            continue;
        }
        let inner = tok
            .strip_prefix('(')
            .and_then(|t| t.strip_suffix(')'))
            .ok_or_else(|| Error::format(format!("bad space direction '{tok}'")))?;
        let v: Vec<f64> = inner
            .split(',')
            .map(|s| {
                s.trim()
                    .parse::<f64>()
                    .map_err(|_| Error::format(format!("bad space direction '{tok}'")))
            })
            .collect::<Result<_>>()?;
        let v: [f64; 3] = v
            .try_into()
            .map_err(|_| Error::Unsupported(format!("space direction '{tok}' is not 3D")))?;
        out.push(Some(v));
    }
    Ok(out)
}

fn spacing_of(h: &Header) -> Result<[f32; 3]> {
    if let Some(dirs) = &h.directions {
        let dirs: Vec<[f64; 3]> = dirs.iter().flatten().copied().collect();
        if dirs.len() == 3 {
            return Ok(std::array::from_fn(|i| {
                (dirs[i].iter().map(|x| x * x).sum::<f64>()).sqrt() as f32
            }));
        }
    }
    if let Some(s) = &h.spacings {
        if s.len() != 3 {
            return Err(Error::format(format!(
                "'spacings' has {} entries, dimension is 3",
                s.len()
            )));
        }
        return Ok([s[0], s[1], s[2]].map(|x| if x.is_nan() { 1.0 } else { x }));
    }
    Ok([1.0; 3])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::Scalars;

    /// `bytes` read as an NRRD file of their own.
    fn read_nrrd_bytes(bytes: &[u8], name: &Path, max_voxels: u64) -> Result<Volume> {
        let f = crate::io::scratch::file(&name.display().to_string());
        std::fs::write(&f, bytes).unwrap();
        read_nrrd(&f, max_voxels)
    }

    fn nrrd(header: &str, data: &[u8]) -> Vec<u8> {
        let mut v = header.as_bytes().to_vec();
        v.extend_from_slice(data);
        v
    }

    #[test]
    fn attached_raw_and_directions() {
        let h = "NRRD0004\ntype: short\ndimension: 3\nsizes: 2 1 1\nendian: big\n\
                 space directions: (0.5,0,0) (0,0.5,0) (0,0,2)\nencoding: raw\n\n";
        let v = read_nrrd_bytes(
            &nrrd(h, &[0xff, 0x00, 0x00, 0x07]),
            Path::new("x.nrrd"),
            1000,
        )
        .unwrap();
        assert_eq!(v.spacing(), [0.5, 0.5, 2.0]);
        let Scalars::I16(d) = v.scalars() else {
            panic!()
        };
        assert_eq!(d, &[-256, 7]);
    }

    #[test]
    fn anatomical_spaces_are_brought_to_lps() {
        let read = |space: &str, dirs: &str| {
            let h = format!(
                "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 1\n{space}\
                 space directions: {dirs}\nencoding: raw\n\n"
            );
            read_nrrd_bytes(&nrrd(&h, &[1, 2, 3, 4]), Path::new("x.nrrd"), 1000).unwrap()
        };
        let bytes = |v: &Volume| match v.scalars() {
            Scalars::U8(d) => d.clone(),
            _ => panic!("uint8 data"),
        };
        let orientation = |v: &Volume| {
            v.metadata
                .iter()
                .find(|(k, _)| k == "orientation")
                .map(|(_, t)| t.clone())
                .unwrap_or_default()
        };
        // RAS axes: x and y flip.
        let v = read(
            "space: right-anterior-superior\n",
            "(1,0,0) (0,1,0) (0,0,2)",
        );
        assert_eq!(bytes(&v), [4, 3, 2, 1]);
        assert_eq!(v.spacing(), [1.0, 1.0, 2.0]);
        assert!(orientation(&v).contains("file axes point RAS"), "{v:?}");
        // The same axes written in RAS as pointing left and back: as they are.
        let v = read("space: RAS\n", "(-1,0,0) (0,-1,0) (0,0,1)");
        assert_eq!(bytes(&v), [1, 2, 3, 4]);
        assert!(orientation(&v).contains("LPS, as rendered"), "{v:?}");
        // Slicer's usual LPS with a flipped y.
        let v = read(
            "space: left-posterior-superior\n",
            "(1,0,0) (0,-1,0) (0,0,1)",
        );
        assert_eq!(bytes(&v), [3, 4, 1, 2]);
        // No patient frame: index order, and said so.
        let v = read("space: scanner-xyz\n", "(-1,0,0) (0,-1,0) (0,0,1)");
        assert_eq!(bytes(&v), [1, 2, 3, 4]);
        assert!(orientation(&v).contains("not a patient frame"), "{v:?}");
        let v = read("", "(-1,0,0) (0,-1,0) (0,0,1)");
        assert!(orientation(&v).contains("index order"), "{v:?}");
    }

    /// Files are read no further than their header's data can reach: padding behind the data
    /// is refused before it is read, data at the file's end (byte skip -1) is read alone, and
    /// skipped lines still read.
    #[test]
    fn attached_data_is_read_as_far_as_the_header_says() {
        let dir = crate::io::scratch::dir();
        let h = "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: raw\n";
        let write = |name: &str, extra: &str, body: &[u8]| {
            let p = dir.join(name);
            std::fs::write(&p, nrrd(&format!("{h}{extra}\n"), body)).unwrap();
            p
        };
        let data = [1u8, 2, 3, 4, 5, 6, 7, 8];
        let padded = [&data[..], &vec![0u8; 3 << 20]].concat();
        let e = read_nrrd(&write("pad.nrrd", "", &padded), 1000).unwrap_err();
        assert!(e.to_string().contains("the header describes 8"), "{e}");
        let tail = [&vec![9u8; 3 << 20], &data[..]].concat();
        let v = read_nrrd(&write("tail.nrrd", "byte skip: -1\n", &tail), 1000).unwrap();
        assert!(matches!(v.scalars(), Scalars::U8(d) if d == &data));
        let lines = [&b"a comment line\n"[..], &data[..]].concat();
        let v = read_nrrd(&write("lines.nrrd", "line skip: 1\n", &lines), 1000).unwrap();
        assert!(matches!(v.scalars(), Scalars::U8(d) if d == &data));
    }

    /// A detached raw data file is read from where the byte skip points, however far into
    /// the file (past what a whole file of this volume could hold), and must then hold the
    /// data exactly.
    #[test]
    fn detached_data_is_read_from_its_byte_skip_on() {
        let dir = crate::io::scratch::dir();
        let data = [1u8, 2, 3, 4, 5, 6, 7, 8];
        let preamble = vec![0xeeu8; 3 << 20];
        std::fs::write(dir.join("far.raw"), [&preamble[..], &data[..]].concat()).unwrap();
        let header = |skip: &str| {
            let p = dir.join(format!("far{}.nhdr", skip.len()));
            let h = format!(
                "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: raw\n\
                 data file: far.raw\nbyte skip: {skip}\n"
            );
            std::fs::write(&p, h).unwrap();
            p
        };
        for skip in [format!("{}", 3 << 20), "-1".into()] {
            let v = read_nrrd(&header(&skip), 1000).unwrap();
            assert!(
                matches!(v.scalars(), Scalars::U8(d) if d == &data),
                "skip {skip}"
            );
        }
        let short = read_nrrd(&header(&format!("{}", (3 << 20) + 1)), 1000).unwrap_err();
        assert!(short.to_string().contains("truncated: 7 bytes"), "{short}");
        let long = read_nrrd(&header(&format!("{}", (3 << 20) - 1)), 1000).unwrap_err();
        assert!(long.to_string().contains("data has 9 bytes"), "{long}");
        let past = read_nrrd(&header(&format!("{}", 4 << 20)), 1000).unwrap_err();
        assert!(past.to_string().contains("fewer than the"), "{past}");
    }

    /// A header that names the shell's stdin, a device or a folder as its data is refused:
    /// `/dev/stdin` waited on the terminal (a review's find).
    #[cfg(unix)]
    #[test]
    fn a_data_file_must_be_a_regular_file() {
        let dir = crate::io::scratch::dir();
        for (name, file) in [("stdin", "/dev/stdin"), ("null", "/dev/null"), ("dir", ".")] {
            let p = dir.join(format!("named-{name}.nhdr"));
            let h = format!(
                "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: gzip\n\
                 data file: {file}\n"
            );
            std::fs::write(&p, h).unwrap();
            let e = read_nrrd(&p, 1000).unwrap_err().to_string();
            assert!(e.contains("not a regular file"), "{file}: {e}");
        }
    }

    #[test]
    fn attached_gzip() {
        use std::io::Write;
        let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
        e.write_all(&[1, 2, 3, 4, 5, 6, 7, 8]).unwrap();
        let gz = e.finish().unwrap();
        let h = "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 2\nspacings: 1 1 3\nencoding: gzip\n\n";
        let v = read_nrrd_bytes(&nrrd(h, &gz), Path::new("x.nrrd"), 1000).unwrap();
        assert_eq!(v.spacing(), [1.0, 1.0, 3.0]);
        // One byte short: a clear error.
        let h2 = h.replace("sizes: 2 2 2", "sizes: 3 2 2");
        let e = read_nrrd_bytes(&nrrd(&h2, &gz), Path::new("x.nrrd"), 1000).unwrap_err();
        assert!(e.to_string().contains("expected 12"), "{e}");
    }

    /// The byte skip of gzip data passes over inflated bytes, as teem reads it, and -1 is for
    /// raw data only; bytes after the compressed data are refused, as is attached data with
    /// no empty line before it.
    #[test]
    fn gzip_byte_skip_trailing_bytes_and_the_empty_line() {
        use std::io::Write;
        let data = [1u8, 2, 3, 4, 5, 6, 7, 8];
        let gz = |b: &[u8]| {
            let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
            e.write_all(b).unwrap();
            e.finish().unwrap()
        };
        let h = |extra: &str| {
            format!("NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: gzip\n{extra}\n")
        };
        let p = Path::new("x.nrrd");
        let v = read_nrrd_bytes(
            &nrrd(&h("byte skip: 5\n"), &gz(&[&b"XXXXX"[..], &data].concat())),
            p,
            1000,
        )
        .unwrap();
        assert!(matches!(v.scalars(), Scalars::U8(d) if d == &data));
        let e = read_nrrd_bytes(&nrrd(&h("byte skip: 9\n"), &gz(&data)), p, 1000).unwrap_err();
        assert!(e.to_string().contains("fewer than the 9"), "{e}");
        let e = read_nrrd_bytes(&nrrd(&h("byte skip: -1\n"), &gz(&data)), p, 1000).unwrap_err();
        assert!(e.to_string().contains("only with raw"), "{e}");
        for junk in [&b"GARBAGE"[..], &[0u8; 4]] {
            let z = [&gz(&data)[..], junk].concat();
            let e = read_nrrd_bytes(&nrrd(&h(""), &z), p, 1000).unwrap_err();
            assert!(e.to_string().contains("gzip data"), "{e}");
        }
        let mut zl = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
        zl.write_all(&data).unwrap();
        let z = [&zl.finish().unwrap()[..], b"GARBAGE"].concat();
        let e = read_nrrd_bytes(&nrrd(&h(""), &z), p, 1000).unwrap_err();
        assert!(e.to_string().contains("bytes follow the end"), "{e}");
        let raw = "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: raw\n";
        let e = read_nrrd_bytes(&nrrd(raw, &[b'A'; 8]), p, 1000).unwrap_err();
        assert!(
            e.to_string().contains("no empty line ends the header"),
            "{e}"
        );
        let e = read_nrrd_bytes(&nrrd(raw, &[0, 0, 0, b'\n', 0, 0, 0, 0]), p, 1000).unwrap_err();
        assert!(
            e.to_string().contains("an empty line must come between"),
            "{e}"
        );
    }

    /// Wider and other types are read as the container formats read them: double and 32-bit
    /// integers to the narrowest type that holds them, signed chars to int16. Axes of channels
    /// (colour, vectors) are refused; a list of images is drawn as slices, with a warning.
    #[test]
    fn other_types_and_kinds() {
        let p = Path::new("x.nrrd");
        let h =
            "NRRD0004\ntype: double\ndimension: 3\nsizes: 2 1 1\nendian: little\nencoding: raw\n\n";
        let data: Vec<u8> = [1.5f64, -2.0]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let v = read_nrrd_bytes(&nrrd(h, &data), p, 1000).unwrap();
        let Scalars::F32(d) = v.scalars() else {
            panic!("{:?}", v.scalar_type())
        };
        assert_eq!(d, &[1.5, -2.0]);
        let h = h.replace("double", "int");
        let data: Vec<u8> = [70000i32, 3].iter().flat_map(|x| x.to_le_bytes()).collect();
        let v = read_nrrd_bytes(&nrrd(&h, &data), p, 1000).unwrap();
        assert!(matches!(v.scalars(), Scalars::F32(d) if d == &[70000.0, 3.0]));
        let warned = |v: &Volume| {
            v.metadata
                .iter()
                .any(|(k, m)| k == "warning" && m.contains("24 bits"))
        };
        assert!(!warned(&v), "{v:?}");
        // Past 2^24 float32 rounds them, which is said.
        let data: Vec<u8> = [16_777_217i32, 3]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let v = read_nrrd_bytes(&nrrd(&h, &data), p, 1000).unwrap();
        assert!(warned(&v), "{v:?}");
        let h = "NRRD0004\ntype: signed char\ndimension: 3\nsizes: 2 1 1\nencoding: raw\n\n";
        let v = read_nrrd_bytes(&nrrd(h, &[0xff, 5]), p, 1000).unwrap();
        assert!(matches!(v.scalars(), Scalars::I16(d) if d == &[-1, 5]));
        let rgb = "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 3 2 1\nkinds: RGB-color domain domain\nencoding: raw\n\n";
        let e = read_nrrd_bytes(&nrrd(rgb, &[0; 6]), p, 1000).unwrap_err();
        assert!(
            matches!(e, Error::Unsupported(ref m) if m.contains("rgb-color")),
            "{e}"
        );
        let list = rgb.replace("RGB-color domain domain", "domain domain list");
        let v = read_nrrd_bytes(&nrrd(&list, &[0; 6]), p, 1000).unwrap();
        assert!(
            v.metadata
                .iter()
                .any(|(k, m)| k == "warning" && m.contains("'list'"))
        );
        let short = rgb.replace("RGB-color domain domain", "domain domain");
        assert!(read_nrrd_bytes(&nrrd(&short, &[0; 6]), p, 1000).is_err());
    }

    #[test]
    fn errors() {
        let base = "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: raw\n\n";
        let p = Path::new("x.nrrd");
        assert!(
            read_nrrd_bytes(&nrrd(base, &[0; 7]), p, 1000)
                .unwrap_err()
                .to_string()
                .contains("truncated")
        );
        assert!(read_nrrd_bytes(&nrrd(base, &[0; 9]), p, 1000).is_err());
        assert!(
            read_nrrd_bytes(&nrrd(&base.replace("uchar", "complex"), &[0; 8]), p, 1000).is_err()
        );
        assert!(read_nrrd_bytes(&nrrd(&base.replace("2 2 2", "0 2 2"), &[]), p, 1000).is_err());
        let huge = base.replace("2 2 2", "100000 100000 100000");
        assert!(matches!(
            read_nrrd_bytes(&nrrd(&huge, &[]), p, 1000),
            Err(Error::TooLarge { .. })
        ));
        assert!(
            read_nrrd_bytes(&nrrd(&base.replace("2 2 2", "2 -2 2"), &[0; 8]), p, 1000).is_err()
        );
        let short = base.replace("uchar", "ushort");
        assert!(
            read_nrrd_bytes(&nrrd(&short, &[0; 16]), p, 1000)
                .unwrap_err()
                .to_string()
                .contains("endian")
        );
        assert!(read_nrrd_bytes(b"NRRD0004", p, 1000).is_err());
        assert!(read_nrrd_bytes(b"P6 nope", p, 1000).is_err());
    }
}
