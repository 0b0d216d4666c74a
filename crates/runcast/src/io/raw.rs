use super::elements::{Elem, ValueReader};
use crate::error::{Error, Result};
use crate::volume::{ScalarType, Scalars, Volume, check_voxels};
use std::path::Path;

/// Layout of a headerless raw file.
#[derive(Clone, Debug, PartialEq)]
pub struct RawSpec {
    pub dims: [u64; 3],
    pub scalar_type: ScalarType,
    pub spacing: [f32; 3],
    pub big_endian: bool,
    /// Bytes to skip at the start of the file.
    pub header_bytes: u64,
}

/// Parses the common `name_XxYxZ_type.raw` naming, e.g. `neghip_64x64x64_uint8.raw`.
pub fn parse_raw_name(path: &Path) -> Option<RawSpec> {
    let stem = path.file_stem()?.to_str()?;
    let mut parts = stem.rsplit('_');
    let ty = ScalarType::parse(parts.next()?)?;
    let dims: Vec<u64> = parts
        .next()?
        .split('x')
        .map(|d| d.parse().ok())
        .collect::<Option<_>>()?;
    let dims: [u64; 3] = dims.try_into().ok()?;
    Some(RawSpec {
        dims,
        scalar_type: ty,
        spacing: [1.0; 3],
        big_endian: false,
        header_bytes: 0,
    })
}

/// What keeps a name that looks like `NAME_XxYxZ_TYPE.raw` from giving a layout.
fn name_problem(path: &Path) -> Option<String> {
    let stem = path.file_stem()?.to_str()?;
    let mut parts = stem.rsplit('_');
    let (ty, dims) = (parts.next()?, parts.next()?);
    let three = |sep: char| {
        let d: Vec<&str> = dims.split(sep).collect();
        d.len() == 3
            && d.iter()
                .all(|x| !x.is_empty() && x.bytes().all(|b| b.is_ascii_digit()))
    };
    if three('x') && ScalarType::parse(ty).is_none() {
        return Some(format!(
            "the type '{ty}' in the name is not one of uint8, uint16, int16, float32: give \
             --dims and --type"
        ));
    }
    if three('X') {
        return Some(format!(
            "the dimensions '{dims}' in the name take a small x (NAME_64x64x64_uint8.raw)"
        ));
    }
    None
}

/// Reads a raw volume with the given layout, or the layout in its file name.
pub fn read_raw(path: &Path, spec: Option<&RawSpec>, max_voxels: u64) -> Result<Volume> {
    let spec = match spec {
        Some(s) => s.clone(),
        None => parse_raw_name(path).ok_or_else(|| {
            Error::format(format!(
                "{}: {}",
                path.display(),
                name_problem(path).unwrap_or_else(|| {
                    "a raw file needs --dims X,Y,Z and --type, or a name like \
                     NAME_64x64x64_uint8.raw"
                        .into()
                })
            ))
        })?,
    };
    // The size the layout needs against the file's first: a file of the wrong size is that,
    // whatever the voxel limit says of its dimensions.
    let need = (spec.dims.iter().map(|&d| d as u128).product::<u128>()
        * spec.scalar_type.size() as u128)
        .min(u64::MAX as u128) as u64;
    // Opened first, so that a named pipe is refused as one rather than as a file too short.
    let meta = super::open_file(path)
        .and_then(|f| f.metadata())
        .map_err(|e| Error::io(path, e))?;
    if !meta.is_file() {
        return Err(Error::format(format!(
            "{}: not a regular file ({}); a volume is read from a file",
            path.display(),
            if meta.is_dir() {
                "a folder"
            } else {
                "a device or a pipe"
            }
        )));
    }
    if spec.dims.contains(&0) {
        return Err(Error::format(format!(
            "{}: dimensions {}x{}x{} contain a zero",
            path.display(),
            spec.dims[0],
            spec.dims[1],
            spec.dims[2]
        )));
    }
    let len = meta.len();
    if need.checked_add(spec.header_bytes) != Some(len) {
        return Err(Error::format(format!(
            "{}: {}x{}x{} {} needs {} bytes{}, the file has {len}{}",
            path.display(),
            spec.dims[0],
            spec.dims[1],
            spec.dims[2],
            spec.scalar_type.name(),
            if need == u64::MAX {
                "more than 2^64".to_string()
            } else {
                need.to_string()
            },
            if spec.header_bytes > 0 {
                format!(" after {} header bytes", spec.header_bytes)
            } else {
                String::new()
            },
            match len.checked_sub(spec.header_bytes) {
                Some(after) if spec.header_bytes > 0 => format!(" ({after} after them)"),
                None => " (fewer than the header bytes)".to_string(),
                _ => String::new(),
            },
        )));
    }
    check_voxels(spec.dims, max_voxels).map_err(|e| prefix(path, e))?;
    let scalars = read_scalars(path, &spec, need)?;
    let dims = spec.dims.map(|d| d as usize);
    Volume::new(dims, spec.spacing, scalars).map_err(|e| prefix(path, e))
}

/// The voxels of a raw file, read in blocks straight into their values (see
/// [`ValueReader`]).
fn read_scalars(path: &Path, spec: &RawSpec, need: u64) -> Result<Scalars> {
    use std::io::Seek;
    let elem = Elem::of(spec.scalar_type);
    let n = usize::try_from(need / elem.size() as u64)
        .map_err(|_| Error::format(format!("{}: too large for this machine", path.display())))?;
    let mut f = super::open_file(path).map_err(|e| Error::io(path, e))?;
    f.seek(std::io::SeekFrom::Start(spec.header_bytes))
        .map_err(|e| Error::io(path, e))?;
    let what = format!("{}: the voxels", path.display());
    let mut values = ValueReader::new(elem, n, spec.big_endian, &what)?;
    let got = values.read(&mut f, n).map_err(|e| Error::io(path, e))?;
    if got < need {
        return Err(Error::format(format!(
            "{}: the file shrank while it was read",
            path.display()
        )));
    }
    values.finish(&what)
}

/// `e` naming the file it is about (several volumes may be read in one run).
pub(crate) fn prefix(path: &Path, e: Error) -> Error {
    let named = |m: &str| m.starts_with(&format!("{}:", path.display()));
    match e {
        Error::Format(m) if !named(&m) => Error::Format(format!("{}: {m}", path.display())),
        Error::Unsupported(m) if !named(&m) => {
            Error::Unsupported(format!("{}: {m}", path.display()))
        }
        other => other,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_names() {
        let s = parse_raw_name(Path::new("a/neghip_64x64x64_uint8.raw")).unwrap();
        assert_eq!(s.dims, [64, 64, 64]);
        assert_eq!(s.scalar_type, ScalarType::U8);
        let s = parse_raw_name(Path::new("CThead_256x256x113_uint16.raw")).unwrap();
        assert_eq!(s.dims, [256, 256, 113]);
        assert_eq!(s.scalar_type, ScalarType::U16);
        assert!(parse_raw_name(Path::new("head.raw")).is_none());
        assert!(parse_raw_name(Path::new("x_1x2_uint8.raw")).is_none());
    }
}
