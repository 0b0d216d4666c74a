//! NRRD (`.nrrd` attached, `.nhdr` detached): the header is a few `key: value` lines.

use super::elements::Elem;
use super::orient;
use super::raw::prefix;
use crate::error::{Error, Result};
use crate::volume::{Volume, check_voxels};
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
    let bytes = read_within(path, max_voxels).map_err(|e| prefix(path, e))?;
    read_nrrd_bytes(&bytes, path, max_voxels).map_err(|e| prefix(path, e))
}

/// Longest header read before its data (10,000 lines of 100 characters).
const HEADER_MAX: u64 = 1 << 20;

/// The file, read no further than its header says its attached data can reach: a huge file
/// behind a small header (padding, a long comment) fails at once instead of after it is read.
/// Within the voxel limit a volume needs at most four bytes a voxel; gzip data at most a
/// little more than its inflated size.
fn read_within(path: &Path, max_voxels: u64) -> Result<Vec<u8>> {
    let mut limit = max_voxels.saturating_mul(8).saturating_add(HEADER_MAX);
    let head = super::read_prefix(path, HEADER_MAX)?;
    let len = std::fs::metadata(path)
        .map_err(|e| Error::io(path, e))?
        .len();
    let (lines, end, ended) = header_lines(&head)?;
    if !ended && len > head.len() as u64 {
        return Err(Error::format(format!(
            "header is implausibly long: no empty line ends it in its first {HEADER_MAX} bytes"
        )));
    }
    if let Ok(h) = parse_header(lines.get(1..).unwrap_or(&[]))
        && let (Some(ty), &[a, b, c]) = (h.ty, &h.sizes[..])
    {
        let need = (a as u128 * b as u128 * c as u128 * ty.size() as u128).min(u64::MAX as u128);
        let attached = if h.data_file.is_some() {
            0
        } else {
            need as u64
        };
        let skip = h.byte_skip.max(0) as u64;
        // Skipped lines are text lines, each held to a header line's length.
        let lines = (h.line_skip as u64).saturating_mul(HEADER_MAX);
        let most = end
            .saturating_add(skip)
            .saturating_add(lines)
            .saturating_add(attached.saturating_add(attached / 8))
            .saturating_add(HEADER_MAX);
        let known = matches!(h.encoding.as_str(), "raw" | "gzip" | "gz");
        if known && h.byte_skip == -1 && h.encoding == "raw" && h.line_skip == 0 && attached > 0 {
            // The data is the file's last bytes, whatever comes between: only those are read.
            let mut bytes = head[..end as usize].to_vec();
            bytes.extend(super::read_tail(
                path,
                attached.min(len.saturating_sub(end)),
            )?);
            return Ok(bytes);
        }
        if known && h.byte_skip != -1 {
            limit = limit.min(most);
        }
        if len > limit {
            return Err(Error::format(format!(
                "data has {} bytes, the header describes {attached}",
                len.saturating_sub(end)
            )));
        }
    }
    super::read_file_limited(path, limit)
}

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

fn read_nrrd_bytes(bytes: &[u8], path: &Path, max_voxels: u64) -> Result<Volume> {
    // The header ends at the first empty line; attached data follows it.
    let (lines, pos, _) = header_lines(bytes)?;
    let pos = pos as usize;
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
    let need = n * ty.size();

    let detached;
    let mut data_file = None;
    // Set to 0 once the data read is the data alone.
    let mut byte_skip = h.byte_skip;
    let payload: &[u8] = match &h.data_file {
        Some(f) => {
            let f = f.trim();
            if f.starts_with("LIST") || f.contains(' ') && f.contains('%') {
                return Err(Error::Unsupported(
                    "NRRD multi-file data (LIST or pattern)".into(),
                ));
            }
            let dp = data_path(path, f);
            super::check_named_data_file(&dp)?;
            data_file = Some(dp.clone());
            let unreadable = |e: Error| match e {
                Error::Io { source, .. } => Error::format(format!(
                    "data file {} cannot be read: {source}",
                    dp.display()
                )),
                e => e,
            };
            detached = if h.encoding == "raw" && h.line_skip == 0 {
                // Only the data's own bytes are read, however many the byte skip passes over
                // (a header over a file with a long preamble of its own).
                let len = std::fs::metadata(&dp)
                    .map_err(|e| unreadable(Error::io(&dp, e)))?
                    .len();
                let need = need as u64;
                let part = if byte_skip == -1 {
                    if len < need {
                        return Err(truncated(len as usize, need as usize));
                    }
                    super::read_tail(&dp, need)
                } else {
                    let skip = byte_skip.max(0) as u64;
                    let have = len.checked_sub(skip).ok_or_else(|| {
                        Error::format(format!(
                            "data is truncated: {len} bytes, fewer than the {skip} the byte skip passes over"
                        ))
                    })?;
                    if have != need {
                        return Err(if have < need {
                            truncated(have as usize, need as usize)
                        } else {
                            Error::format(format!(
                                "data has {have} bytes, the header describes {need}"
                            ))
                        });
                    }
                    super::read_range(&dp, skip, need)
                };
                byte_skip = 0;
                part.map_err(unreadable)?
            } else {
                super::read_file_limited(
                    &dp,
                    (need as u64).saturating_mul(2).saturating_add(1 << 20),
                )
                .map_err(unreadable)?
            };
            &detached
        }
        None => &bytes[pos..],
    };
    let payload = skip_lines(payload, h.line_skip)?;
    let raw = match h.encoding.as_str() {
        "raw" => {
            let data = if byte_skip == -1 {
                // -1 means the data is the last bytes of the file.
                if payload.len() < need {
                    return Err(truncated(payload.len(), need));
                }
                &payload[payload.len() - need..]
            } else {
                let skip = byte_skip.max(0) as usize;
                if payload.len() < skip {
                    return Err(Error::format(format!(
                        "data is truncated: {} bytes, fewer than the {skip} the byte skip passes over",
                        payload.len()
                    )));
                }
                &payload[skip..]
            };
            if data.len() < need {
                return Err(truncated(data.len(), need));
            }
            if data.len() > need {
                return Err(Error::format(format!(
                    "data has {} bytes, the header describes {need}",
                    data.len()
                )));
            }
            data.to_vec()
        }
        "gzip" | "gz" => {
            let skip = byte_skip.max(0) as usize;
            let data = payload.get(skip..).ok_or_else(|| {
                Error::format(format!(
                    "gzip data is truncated: {} bytes, fewer than the {skip} the byte skip passes over",
                    payload.len()
                ))
            })?;
            super::inflate_exact(data, need, "gzip data")?
        }
        other => return Err(Error::Unsupported(format!("NRRD encoding '{other}'"))),
    };
    let scalars = ty.decode(&raw, h.big_endian)?;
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
    let mut vol = Volume::new(dims, spacing, scalars)?;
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

fn truncated(have: usize, need: usize) -> Error {
    Error::format(format!(
        "data is truncated: {have} bytes, the header describes {need}"
    ))
}

fn skip_lines(mut data: &[u8], n: usize) -> Result<&[u8]> {
    for _ in 0..n {
        let nl = data
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| Error::format("'line skip' runs past the data"))?;
        data = &data[nl + 1..];
    }
    Ok(data)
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
            return Err(Error::format(format!("header line '{line}' has no ':'")));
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
