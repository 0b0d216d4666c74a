//! Volume readers. [`open`] picks a reader by name prefix, extension and magic bytes.

mod dicom;
mod elements;
mod metaimage;
mod nifti;
mod nrrd;
mod orient;
mod raw;
#[cfg(test)]
mod scratch;
mod vti;
mod write;

pub use self::nifti::read_nifti;
pub use self::write::write_atomic;
pub use dicom::read_dicom;
pub use metaimage::read_metaimage;
pub use nrrd::read_nrrd;
pub use raw::{RawSpec, parse_raw_name, read_raw};
pub use vti::read_vti;

use crate::error::{Error, Result};
use crate::phantom;
use crate::volume::{DEFAULT_MAX_VOXELS, Volume};
use std::io::{BufRead, Read};
use std::path::Path;

/// Options every reader honours.
#[derive(Clone, Debug)]
pub struct ReadOptions {
    /// Layout for headerless raw files; otherwise parsed from the file name.
    pub raw: Option<RawSpec>,
    /// Refuse volumes with more voxels than this, before allocating.
    pub max_voxels: u64,
    /// Which series to read from a DICOM folder that holds several: 1-based, in the order the
    /// error message lists them.
    pub dicom_series: Option<usize>,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions {
            raw: None,
            max_voxels: DEFAULT_MAX_VOXELS,
            dicom_series: None,
        }
    }
}

/// Opens a volume by name: `phantom:NAME[:N]`, or a file (or, for DICOM, a folder) whose format
/// is known from its extension or first bytes.
pub fn open(name: &str, opts: &ReadOptions) -> Result<Volume> {
    let Some(format) = format_of(name, opts)? else {
        return Err(unknown_format(name));
    };
    // Options for another kind of source are refused rather than ignored.
    let kind = match format {
        Format::Dicom => None,
        Format::Phantom if opts.raw.is_some() => {
            return Err(Error::Invalid(format!(
                "{name}: a raw layout was given, but this is a phantom"
            )));
        }
        Format::Phantom => Some("a phantom"),
        Format::Raw => Some("raw"),
        Format::Nrrd => Some("NRRD"),
        Format::MetaImage => Some("MetaImage"),
        Format::Nifti => Some("NIfTI"),
        Format::Vti => Some("VTK ImageData"),
    };
    if let (Some(kind), Some(_)) = (kind, opts.dicom_series) {
        return Err(Error::Invalid(format!(
            "{name}: a DICOM series was chosen, but this is {kind}"
        )));
    }
    let (path, max) = (Path::new(name), opts.max_voxels);
    // A missing file is that, not a raw file that lacks its layout.
    if format != Format::Phantom {
        std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    }
    let vol = match format {
        Format::Phantom => phantom::from_spec(name.strip_prefix("phantom:").unwrap_or(name), max),
        Format::Raw => read_raw(path, opts.raw.as_ref(), max),
        Format::Nrrd => read_nrrd(path, max),
        Format::MetaImage => read_metaimage(path, max),
        Format::Nifti => read_nifti(path, max),
        Format::Vti => read_vti(path, max),
        Format::Dicom => read_dicom(path, opts.dicom_series, max),
    }?;
    Ok(match format {
        Format::Phantom => vol,
        _ => vol.with_source(path),
    })
}

/// What `name` holds: a phantom, a raw layout given, then by extension, then (a folder is
/// DICOM) by the file's first bytes; none when nothing says.
fn format_of(name: &str, opts: &ReadOptions) -> Result<Option<Format>> {
    if name.starts_with("phantom:") {
        return Ok(Some(Format::Phantom));
    }
    if let Some(raw) = &opts.raw {
        // A header read as voxels is a mistake, unless its bytes are skipped on purpose.
        if raw.header_bytes == 0
            && let Some(kind) = content_of(Path::new(name))
                .ok()
                .flatten()
                .and_then(|f| f.header_name())
        {
            return Err(Error::Invalid(format!(
                "{name} is a {kind} file, which gives its own dimensions and type: --dims, \
                 --type, --endian and --header-bytes are for raw files (--spacing replaces \
                 its spacing)"
            )));
        }
        return Ok(Some(Format::Raw));
    }
    let lower = name.to_ascii_lowercase();
    let ext = |e: &[&str]| e.iter().any(|e| lower.ends_with(e));
    for (exts, f) in [
        (&[".nrrd", ".nhdr"][..], Format::Nrrd),
        (&[".mha", ".mhd"], Format::MetaImage),
        (&[".nii", ".nii.gz"], Format::Nifti),
        (&[".vti"], Format::Vti),
        (&[".dcm"], Format::Dicom),
        (&[".raw", ".bin", ".dat"], Format::Raw),
    ] {
        if ext(exts) {
            return Ok(Some(f));
        }
    }
    content_of(Path::new(name))
}

/// What a file's first bytes say it is; a folder is DICOM.
fn content_of(path: &Path) -> Result<Option<Format>> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if meta.is_dir() {
        return Ok(Some(Format::Dicom));
    }
    if !meta.is_file() {
        return Ok(None);
    }
    let mut head = Vec::with_capacity(512);
    std::fs::File::open(path)
        .and_then(|f| f.take(512).read_to_end(&mut head))
        .map_err(|e| Error::io(path, e))?;
    Ok(sniff(&head))
}

fn unknown_format(name: &str) -> Error {
    Error::Unsupported(format!(
        "{name}: unknown volume format (known: .nrrd, .nhdr, .mha, .mhd, .nii, .nii.gz, \
         .vti, a DICOM folder or .dcm file, \
         NAME_XxYxZ_TYPE.raw (or .bin, .dat), raw with --dims/--type, phantom:shepp-logan, \
         phantom:marschner-lobb)"
    ))
}

impl Format {
    /// The name of a format whose files describe their own layout.
    fn header_name(&self) -> Option<&'static str> {
        match self {
            Format::Nrrd => Some("NRRD"),
            Format::MetaImage => Some("MetaImage"),
            Format::Nifti => Some("NIfTI"),
            Format::Vti => Some("VTK ImageData"),
            Format::Dicom => Some("DICOM"),
            Format::Phantom | Format::Raw => None,
        }
    }
}

#[derive(Debug, PartialEq)]
enum Format {
    Phantom,
    Raw,
    Nrrd,
    MetaImage,
    Nifti,
    Dicom,
    Vti,
}

/// Recognises a format from the first bytes of a file.
fn sniff(head: &[u8]) -> Option<Format> {
    if head.starts_with(b"NRRD") {
        return Some(Format::Nrrd);
    }
    if head.get(128..132) == Some(b"DICM".as_slice()) {
        return Some(Format::Dicom);
    }
    if head
        .get(344..348)
        .is_some_and(|m| m == b"n+1\0" || m == b"ni1\0")
    {
        return Some(Format::Nifti);
    }
    if head.starts_with(&[0x1f, 0x8b])
        && gunzipped_head(head)
            .get(344..348)
            .is_some_and(|m| m == b"n+1\0")
    {
        return Some(Format::Nifti);
    }
    let text = String::from_utf8_lossy(head);
    if text.trim_start().starts_with('<') && text.contains("<VTKFile") {
        return Some(Format::Vti);
    }
    // MetaImage has no magic; its headers start with one of these keys.
    let first = text
        .trim_start()
        .split(['=', '\n'])
        .next()
        .unwrap_or("")
        .trim();
    if ["ObjectType", "NDims"]
        .iter()
        .any(|k| first.eq_ignore_ascii_case(k))
    {
        return Some(Format::MetaImage);
    }
    None
}

/// The first bytes a gzip stream holds (as many as `head` yields), for sniffing.
fn gunzipped_head(head: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    let _ = flate2::read::GzDecoder::new(head)
        .take(512)
        .read_to_end(&mut out);
    out
}

/// Whether `path` is one of the system's, under `/dev` or `/proc` (`/dev/stdin`,
/// `/dev/stdout`, a process substitution's `/dev/fd/N`): the shell's pipes and redirections,
/// read and written as they are.
pub(crate) fn shell_path(path: &Path) -> bool {
    path.starts_with("/dev") || path.starts_with("/proc")
}

/// A data file a header names must be a regular file: the shell's paths that a file given
/// on the command line may be (`/dev/stdin`) would wait on a terminal, and a device or a
/// folder holds no volume.
pub(crate) fn check_named_data_file(path: &Path) -> Result<()> {
    match std::fs::metadata(path) {
        Ok(m) if !m.is_file() => Err(Error::format(format!(
            "data file {} that the header names is not a regular file (a {})",
            path.display(),
            if m.is_dir() {
                "folder"
            } else {
                "device, pipe or socket"
            }
        ))),
        // A missing file is reported where it is read, with what the reader knows.
        _ => Ok(()),
    }
}

/// Opens `path` to read, refusing a named pipe or a socket: opening a pipe waits until
/// something writes to it, which may be never. (The pipes under `/dev` and `/proc` are the
/// shell's, `/dev/stdin` and a process substitution's `/dev/fd/N`, and have their writers.)
pub(crate) fn open_file(path: &Path) -> std::io::Result<std::fs::File> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        let t = std::fs::metadata(path)?.file_type();
        if (t.is_fifo() || t.is_socket()) && !shell_path(path) {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "a named pipe or socket, not a file",
            ));
        }
    }
    std::fs::File::open(path)
}

fn read_bounded(path: &Path, max_bytes: u64) -> Result<Option<Vec<u8>>> {
    let f = open_file(path).map_err(|e| Error::io(path, e))?;
    let len = f.metadata().map_err(|e| Error::io(path, e))?.len();
    if len > max_bytes {
        return Ok(None);
    }
    // A file within the limit may still be more than the machine can give: an error, not an
    // abort.
    let mut buf = room_for(len as usize, &path.display().to_string())?;
    f.take(max_bytes.saturating_add(1))
        .read_to_end(&mut buf)
        .map_err(|e| Error::io(path, e))?;
    Ok((buf.len() as u64 <= max_bytes).then_some(buf))
}

/// The first `max_bytes` of a file (all of it if shorter).
pub(crate) fn read_prefix(path: &Path, max_bytes: u64) -> Result<Vec<u8>> {
    let f = open_file(path).map_err(|e| Error::io(path, e))?;
    let mut buf = Vec::new();
    f.take(max_bytes)
        .read_to_end(&mut buf)
        .map_err(|e| Error::io(path, e))?;
    Ok(buf)
}

/// Reads a whole file, refusing files far larger than `max_bytes` so a wrong path to a huge
/// file fails fast instead of filling memory.
pub(crate) fn read_file_limited(path: &Path, max_bytes: u64) -> Result<Vec<u8>> {
    read_bounded(path, max_bytes)?.ok_or_else(|| {
        Error::format(format!(
            "{}: file is more than the {max_bytes} bytes a volume within the voxel limit can \
             need (raise it with --max-voxels)",
            path.display()
        ))
    })
}

/// Parses a small JSON document (a TF, a camera, mode parameters) that must be an object:
/// serde would take a struct's fields as an array too, which is a mistake, not a format. A
/// byte order mark is skipped, and the common non-JSON numbers are named in the error.
pub fn json_object<T: serde::de::DeserializeOwned>(
    text: &str,
    what: &str,
) -> std::result::Result<T, String> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    match text.trim_start().chars().next() {
        Some('{') => {}
        None => {
            return Err(format!(
                "{what} must be a JSON object {{...}}: the text is empty"
            ));
        }
        Some(_) => {
            return Err(format!(
                "{what} must be a JSON object {{...}} (see docs/formats.md), not {}",
                match serde_json::from_str::<serde_json::Value>(text) {
                    Ok(serde_json::Value::Array(_)) => "an array",
                    Ok(_) => "a single value",
                    Err(_) => "other text",
                }
            ));
        }
    }
    serde_json::from_str(text).map_err(|e| {
        let hint = ["NaN", "Infinity"]
            .iter()
            .find(|w| text.contains(*w))
            .map_or(String::new(), |w| {
                format!(" (JSON has no {w}: numbers must be finite)")
            });
        format!("{e}{hint}")
    })
}

/// Reads a small text file (a TF, a camera, mode parameters) of at most `max_bytes`.
pub fn read_text(path: &Path, max_bytes: u64) -> Result<String> {
    let buf = read_bounded(path, max_bytes)?.ok_or_else(|| {
        Error::format(format!(
            "{}: more than {max_bytes} bytes; not a text file of this kind",
            path.display()
        ))
    })?;
    String::from_utf8(buf).map_err(|_| Error::format(format!("{}: not UTF-8 text", path.display())))
}

/// Inflates gzip or zlib data to exactly `expected` bytes; more or less is an error, as are
/// bytes after the compressed stream, and no more than `expected + 1` bytes are ever produced
/// (a compression bomb stops there).
pub(crate) fn inflate_exact(data: &[u8], expected: usize, what: &str) -> Result<Vec<u8>> {
    // Deflate expands at most about 1032-fold: a header that declares far more than its data
    // could hold gets no reservation of that size (it would fail where memory is capped).
    let mut out = room_for(expected.min(data.len().saturating_mul(1032)), what)?;
    let mut z = Inflater::new(data).map_err(|e| corrupt(what, e))?;
    (&mut z)
        .take(expected as u64 + 1)
        .read_to_end(&mut out)
        .map_err(|e| corrupt(what, e))?;
    if out.len() != expected {
        return Err(inflated_wrong(what, out.len() as u64, expected as u64));
    }
    z.check_end(what)?;
    Ok(out)
}

/// Inflates gzip or zlib data from `r` straight into `values`: `skip` inflated bytes are
/// passed over first, then `n` values must follow, and nothing after them, in the inflated
/// data or after the compressed stream. No more than one byte past them is inflated.
pub(crate) fn inflate_values(
    r: impl BufRead,
    values: &mut elements::ValueReader,
    (skip, n): (u64, usize),
    elem_size: usize,
    what: &str,
) -> Result<()> {
    let mut z = Inflater::new(r).map_err(|e| corrupt(what, e))?;
    let skipped = std::io::copy(&mut (&mut z).take(skip), &mut std::io::sink())
        .map_err(|e| corrupt(what, e))?;
    if skipped < skip {
        return Err(Error::format(format!(
            "{what}: compressed data holds {skipped} bytes, fewer than the {skip} the byte \
             skip passes over"
        )));
    }
    let need = n as u64 * elem_size as u64;
    let got = values.read(&mut z, n).map_err(|e| corrupt(what, e))?;
    let mut more = [0u8; 1];
    let extra = if got == need {
        z.read(&mut more).map_err(|e| corrupt(what, e))? as u64
    } else {
        0
    };
    if got + extra != need {
        return Err(inflated_wrong(what, skip + got + extra, skip + need));
    }
    z.check_end(what)
}

/// The inflated bytes of gzip (one member or several) or zlib data, told apart by their first
/// bytes.
enum Inflater<R: BufRead> {
    Gzip(flate2::bufread::MultiGzDecoder<R>),
    Zlib(flate2::bufread::ZlibDecoder<R>),
    /// Neither: read as gzip, whose header check then says what is wrong.
    Other(flate2::bufread::GzDecoder<R>),
}

impl<R: BufRead> Inflater<R> {
    fn new(mut r: R) -> std::io::Result<Self> {
        use flate2::bufread::{GzDecoder, MultiGzDecoder, ZlibDecoder};
        let head = r.fill_buf()?;
        Ok(if head.starts_with(&[0x1f, 0x8b]) {
            Inflater::Gzip(MultiGzDecoder::new(r))
        } else if head.len() >= 2 && (u16::from(head[0]) << 8 | u16::from(head[1])) % 31 == 0 {
            Inflater::Zlib(ZlibDecoder::new(r))
        } else {
            Inflater::Other(GzDecoder::new(r))
        })
    }

    /// Once the inflated data has ended: an error if input is left after the compressed
    /// stream (the decoders stop at its end and would leave it unread).
    fn check_end(mut self, what: &str) -> Result<()> {
        let inner = match &mut self {
            Inflater::Gzip(d) => d.get_mut(),
            Inflater::Zlib(d) => d.get_mut(),
            Inflater::Other(d) => d.get_mut(),
        };
        if inner.fill_buf().map_err(|e| corrupt(what, e))?.is_empty() {
            Ok(())
        } else {
            Err(Error::format(format!(
                "{what}: bytes follow the end of the compressed data"
            )))
        }
    }
}

impl<R: BufRead> Read for Inflater<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        match self {
            Inflater::Gzip(d) => d.read(buf),
            Inflater::Zlib(d) => d.read(buf),
            Inflater::Other(d) => d.read(buf),
        }
    }
}

fn corrupt(what: &str, e: std::io::Error) -> Error {
    Error::format(format!("{what}: compressed data is corrupt: {e}"))
}

fn inflated_wrong(what: &str, got: u64, expected: u64) -> Error {
    Error::format(format!(
        "{what}: compressed data holds {} bytes, expected {expected}",
        if got > expected {
            format!("more than {expected}")
        } else {
            got.to_string()
        }
    ))
}

/// A header's text as an error shows it: at most 60 characters (a binary file taken for a
/// header would fill the terminal).
pub(crate) fn clip(s: &str) -> String {
    if s.chars().count() > 60 {
        format!("{}…", s.chars().take(60).collect::<String>())
    } else {
        s.to_string()
    }
}

/// An empty vector with room for the `n` items a header declares, or a clear error where
/// the machine cannot give that much: an allocation that fails aborts the process.
pub(crate) fn room_for<T>(n: usize, what: &str) -> Result<Vec<T>> {
    let mut v = Vec::new();
    v.try_reserve_exact(n).map_err(|_| {
        Error::format(format!(
            "{what}: {} MiB declared, more than this machine can allocate",
            (n as u128 * std::mem::size_of::<T>() as u128) >> 20
        ))
    })?;
    Ok(v)
}

/// Panics [`quietly`] kept off stderr.
#[cfg(test)]
pub(crate) static QUIETED: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// Runs third-party parsing code fed untrusted bytes, taking a panic in it as an error of its
/// input: `Err` instead of a crash, and without the panic's message and backtrace on stderr,
/// which would bury the one-line error the caller makes of it. Panics elsewhere, on other
/// threads included, are reported as usual.
pub(crate) fn quietly<R>(f: impl FnOnce() -> R + std::panic::UnwindSafe) -> std::thread::Result<R> {
    use std::cell::Cell;
    thread_local! {
        static QUIET: Cell<bool> = const { Cell::new(false) };
    }
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let report = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !QUIET.with(Cell::get) {
                report(info);
            } else {
                #[cfg(test)]
                QUIETED.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
        }));
    });
    let was = QUIET.with(|q| q.replace(true));
    let r = std::panic::catch_unwind(f);
    QUIET.with(|q| q.set(was));
    r
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::Scalars;

    fn tmp(name: &str) -> scratch::Scratch {
        scratch::file(name)
    }

    #[cfg(unix)]
    #[test]
    fn a_named_pipe_is_refused_not_waited_on() {
        let p = tmp("pipe.nrrd");
        let raw = tmp("pipe_2x2x2_uint8.raw");
        if !std::process::Command::new("mkfifo")
            .arg(&*p)
            .arg(&*raw)
            .status()
            .is_ok_and(|s| s.success())
        {
            eprintln!("skipping: mkfifo is not available");
            return;
        }
        // Nothing ever writes to the pipe: opening it to read would wait for good, so the
        // reads run on a thread and the test fails on a timeout instead of hanging.
        let (tx, rx) = std::sync::mpsc::channel();
        let (path, raw_path) = (p.to_path_buf(), raw.to_path_buf());
        std::thread::spawn(move || {
            let a = open(path.to_str().unwrap(), &ReadOptions::default()).map(|_| ());
            let b = read_text(&path, 100).map(|_| ());
            let c = open(raw_path.to_str().unwrap(), &ReadOptions::default()).map(|_| ());
            let _ = tx.send([a, b, c].map(|r| r.unwrap_err().to_string()));
        });
        let msgs = rx
            .recv_timeout(std::time::Duration::from_secs(20))
            .expect("reading a named pipe waited");
        for m in msgs {
            assert!(m.contains("named pipe"), "{m}");
        }
    }

    fn open_bytes(name: &str, bytes: &[u8]) -> Result<Volume> {
        let p = tmp(name);
        std::fs::write(&p, bytes).unwrap();
        open(p.to_str().unwrap(), &ReadOptions::default())
    }

    fn nifti_bytes() -> Vec<u8> {
        let mut h = vec![0u8; 352];
        h[0..4].copy_from_slice(&348i32.to_le_bytes());
        for (i, d) in [3i16, 2, 1, 1, 1, 1, 1, 1].iter().enumerate() {
            h[40 + 2 * i..42 + 2 * i].copy_from_slice(&d.to_le_bytes());
        }
        h[70..72].copy_from_slice(&2i16.to_le_bytes());
        h[72..74].copy_from_slice(&8i16.to_le_bytes());
        for i in 0..4 {
            h[76 + 4 * i..80 + 4 * i].copy_from_slice(&1f32.to_le_bytes());
        }
        h[108..112].copy_from_slice(&352f32.to_le_bytes());
        h[344..348].copy_from_slice(b"n+1\0");
        h.extend([4, 5]);
        h
    }

    #[test]
    fn detects_by_extension_and_magic() {
        let mha = b"ObjectType = Image\nNDims = 3\nDimSize = 2 1 1\nElementType = MET_UCHAR\nElementDataFile = LOCAL\n\x01\x02";
        assert_eq!(open_bytes("a.mha", mha).unwrap().dims(), [2, 1, 1]);
        assert_eq!(open_bytes("a-metaimage", mha).unwrap().dims(), [2, 1, 1]);
        assert_eq!(sniff(b"NDims = 3\n"), Some(Format::MetaImage));

        let nii = nifti_bytes();
        assert_eq!(open_bytes("b.nii", &nii).unwrap().dims(), [2, 1, 1]);
        assert_eq!(open_bytes("b-nifti", &nii).unwrap().dims(), [2, 1, 1]);
        let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
        std::io::Write::write_all(&mut gz, &nii).unwrap();
        let gz = gz.finish().unwrap();
        let v = open_bytes("b.nii.gz", &gz).unwrap();
        let Scalars::U8(d) = v.scalars() else {
            panic!()
        };
        assert_eq!(d, &[4, 5]);
        assert_eq!(open_bytes("b-gz", &gz).unwrap().dims(), [2, 1, 1]);

        let vti = b"<?xml version=\"1.0\"?>\n<VTKFile type=\"ImageData\" version=\"1.0\">\n\
            <ImageData WholeExtent=\"0 2 0 0 0 0\" Origin=\"0 0 0\" Spacing=\"1 1 1\"><Piece Extent=\"0 2 0 0 0 0\">\
            <PointData><DataArray type=\"UInt8\" Name=\"v\" format=\"ascii\">1 2 3</DataArray></PointData>\
            </Piece></ImageData></VTKFile>";
        assert_eq!(open_bytes("c.vti", vti).unwrap().dims(), [3, 1, 1]);
        assert_eq!(open_bytes("c-vtk.xml", vti).unwrap().dims(), [3, 1, 1]);

        // DICOM: a folder, one of its files by extension, and one without.
        let dir = tmp("dicom-folder");
        std::fs::create_dir_all(&dir).unwrap();
        dicom::tests::write_slice(&dir.join("x.dcm"), &dicom::tests::spec("1.2.3", 0.0, 1, 0));
        dicom::tests::write_slice(&dir.join("IM0002"), &dicom::tests::spec("1.2.3", 1.0, 2, 0));
        let o = ReadOptions::default();
        assert_eq!(open(dir.to_str().unwrap(), &o).unwrap().dims(), [3, 2, 2]);
        assert_eq!(
            open(dir.join("x.dcm").to_str().unwrap(), &o)
                .unwrap()
                .dims(),
            [3, 2, 2]
        );
        assert_eq!(
            open(dir.join("IM0002").to_str().unwrap(), &o)
                .unwrap()
                .dims(),
            [3, 2, 2]
        );

        let e = open_bytes("d.unknown", b"hello").unwrap_err().to_string();
        assert!(
            e.contains(".mha")
                && e.contains(".nii.gz")
                && e.contains(".vti")
                && e.contains("DICOM"),
            "{e}"
        );
    }

    #[test]
    fn shared_files_open_by_name() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/data");
        if !Path::new(dir).exists() {
            eprintln!("skipping: ../shared/data not found");
            return;
        }
        let o = ReadOptions::default();
        for (name, dims) in [
            ("cranium_ct.mha", [256, 256, 108]),
            ("lobster.mhd", [301, 324, 56]),
            ("colin27_t1.nii.gz", [181, 217, 181]),
            ("dicom_mr_brain", [256, 256, 20]),
        ] {
            let v = open(&format!("{dir}/{name}"), &o).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(v.dims(), dims, "{name}");
        }
    }
}
