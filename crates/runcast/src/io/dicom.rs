//! DICOM series: a folder of single-frame slices, through dicom-rs.
//!
//! Headers are read first (up to the pixel data) to group the files by SeriesInstanceUID, order
//! them along the slice normal and check the voxel limit; only then is pixel data decoded.
//! Slices are ordered by ImagePositionPatient projected on the normal (row × column direction),
//! never by file name or InstanceNumber, which scanners and anonymisers do not keep in order.

use super::orient;
use crate::error::{Error, Result};
use crate::volume::{Volume, check_voxels};
use dicom_dictionary_std::tags;
use dicom_object::mem::InMemElement;
use dicom_object::{DefaultDicomObject, FileMetaTable, OpenFileOptions, Tag};
use dicom_pixeldata::PixelDecoder;
use std::io::Read;
use std::path::{Path, PathBuf};

/// Folders with more entries than this are refused rather than scanned.
const MAX_FILES: usize = 100_000;

#[derive(Clone, Debug)]
struct Slice {
    path: PathBuf,
    series_uid: String,
    series_description: Option<String>,
    series_number: Option<i64>,
    modality: Option<String>,
    rows: u32,
    cols: u32,
    frames: u32,
    samples: u16,
    bits_allocated: Option<i64>,
    pixel_spacing: Option<[f64; 2]>,
    position: Option<[f64; 3]>,
    orientation: Option<[f64; 6]>,
    thickness: Option<f64>,
    spacing_between: Option<f64>,
    instance: Option<i64>,
    photometric: Option<String>,
}

/// Reads the DICOM series in `path` (a folder, or one file of the series). Where the folder holds
/// several series, `series` (1-based, in the order the error message lists them) picks one.
pub fn read_dicom(path: &Path, series: Option<usize>, max_voxels: u64) -> Result<Volume> {
    // A file named that is no DICOM image is said so, not taken for its folder's series.
    if !path.is_dir() {
        let why = if has_dicom_magic(path) {
            read_header(path, max_voxels).err()
        } else {
            Some(
                "no DICM magic at byte 128: not a DICOM Part 10 file (data sets without its \
                 preamble and file meta group, such as ACR-NEMA files, are not read)"
                    .to_string(),
            )
        };
        if let Some(why) = why {
            return Err(Error::format(format!("{}: {why}", path.display())));
        }
    }
    let (dir, only) = if path.is_dir() {
        (path.to_path_buf(), None)
    } else {
        (
            path.parent()
                .filter(|p| !p.as_os_str().is_empty())
                .map_or_else(|| PathBuf::from("."), Path::to_path_buf),
            Some(path),
        )
    };
    read_series(&dir, only, series, max_voxels).map_err(|e| match e {
        Error::Format(m) => Error::Format(format!("{}: {m}", dir.display())),
        e => e,
    })
}

fn read_series(
    dir: &Path,
    only: Option<&Path>,
    choice: Option<usize>,
    max_voxels: u64,
) -> Result<Volume> {
    let mut names = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        // Regular files, links followed: a link to a named pipe would be waited on for good.
        if std::fs::metadata(entry.path()).is_ok_and(|m| m.is_file()) {
            names.push(entry.path());
            if names.len() > MAX_FILES {
                return Err(Error::format(format!(
                    "folder has more than {MAX_FILES} files"
                )));
            }
        }
    }
    names.sort();

    let (mut not_dicom, mut no_image, mut broken) = (0usize, 0usize, 0usize);
    // Why the first DICOM file that could not be read was refused, for the error message.
    let mut first_problem: Option<String> = None;
    let mut slices = Vec::new();
    for p in &names {
        if !has_dicom_magic(p) {
            not_dicom += 1;
            continue;
        }
        match read_header(p, max_voxels) {
            Ok(s) if s.rows > 0 && s.cols > 0 => slices.push(s),
            Ok(_) => no_image += 1,
            Err(e) => {
                // DICOM by its magic, yet unreadable: a truncated or corrupt image, likely
                // of the series, whose absence the volume's warning must tell.
                not_dicom += 1;
                broken += 1;
                first_problem.get_or_insert_with(|| format!("{}: {e}", name(p)));
            }
        }
    }
    if slices.is_empty() {
        return Err(Error::format(format!(
            "no DICOM images in the folder ({} files: {not_dicom} not DICOM or unreadable, \
             {no_image} DICOM without an image){}",
            names.len(),
            first_problem.map_or_else(String::new, |e| format!("; {e}"))
        )));
    }

    // Group by series, in series-number order.
    let mut groups: Vec<Vec<Slice>> = Vec::new();
    for s in slices {
        match groups.iter_mut().find(|g| g[0].series_uid == s.series_uid) {
            Some(g) => g.push(s),
            None => groups.push(vec![s]),
        }
    }
    groups.sort_by(|a, b| {
        (a[0].series_number.unwrap_or(i64::MAX), &a[0].path)
            .cmp(&(b[0].series_number.unwrap_or(i64::MAX), &b[0].path))
    });
    let group = if let Some(file) = only.filter(|_| choice.is_none()) {
        groups
            .iter()
            .position(|g| g.iter().any(|s| s.path == file))
            .ok_or_else(|| {
                // Why it was refused, when it was read and refused.
                let why = first_problem
                    .as_deref()
                    .filter(|p| p.starts_with(&format!("{}: ", name(file))))
                    .map_or_else(String::new, |p| format!(" ({p})"));
                Error::format(format!(
                    "{} is not a readable DICOM image{why}",
                    file.display()
                ))
            })?
    } else {
        match (groups.len(), choice) {
            (1, None | Some(1)) => 0,
            (n, Some(k)) if (1..=n).contains(&k) => k - 1,
            (n, c) => {
                let list: Vec<String> = groups
                    .iter()
                    .enumerate()
                    .map(|(i, g)| format!("{}: {}", i + 1, describe_series(g)))
                    .collect();
                let ask = match c {
                    Some(k) => format!(
                        "--series {k} is not one of them; give the place in this list, 1..={n} \
                         (not the series number)"
                    ),
                    None => "choose one with the series option (--series N)".to_string(),
                };
                // One line, like every other error: "1: ...; 2: ...".
                return Err(Error::Invalid(format!(
                    "{} holds {n} DICOM series; {ask}: {}",
                    dir.display(),
                    list.join("; ")
                )));
            }
        }
    };
    let skipped = not_dicom
        + no_image
        + groups
            .iter()
            .enumerate()
            .filter(|&(i, _)| i != group)
            .map(|(_, g)| g.len())
            .sum::<usize>();
    let n = groups.len();
    let slices = groups.swap_remove(group);
    let broken = first_problem.filter(|_| broken > 0).map(|first| {
        format!("{broken} DICOM file(s) could not be read and were left out (first: {first})")
    });
    // The number the series option takes, which is not the file's own series number.
    Ok(build(slices, skipped, broken, max_voxels)?
        .with_metadata("series", format!("{} of {n} in the folder", group + 1)))
}

fn describe_series(g: &[Slice]) -> String {
    let s = &g[0];
    format!(
        "series {} {} '{}', {} images of {}x{}",
        s.series_number.map_or("?".to_string(), |n| n.to_string()),
        s.modality.as_deref().unwrap_or("?"),
        s.series_description.as_deref().unwrap_or(""),
        g.len(),
        s.cols,
        s.rows
    )
}

fn has_dicom_magic(p: &Path) -> bool {
    let mut head = [0u8; 132];
    std::fs::File::open(p)
        .and_then(|mut f| f.read_exact(&mut head))
        .is_ok()
        && &head[128..132] == b"DICM"
}

/// Checks a file's size and element lengths before dicom-rs parses it.
fn precheck(p: &Path, max_voxels: u64) -> std::result::Result<(), String> {
    let f = std::fs::File::open(p).map_err(|e| e.to_string())?;
    let len = f.metadata().map_err(|e| e.to_string())?.len();
    let max = max_file_bytes(max_voxels);
    if len > max {
        return Err(format!(
            "file is {len} bytes, more than the {max} a slice within the voxel limit can need"
        ));
    }
    check_element_lengths(std::io::BufReader::new(f), len)
}

/// The header of a DICOM file, or why it cannot be read. The parser is third-party code fed
/// untrusted bytes, so a panic in it is caught and taken as "not readable".
fn read_header(p: &Path, max_voxels: u64) -> std::result::Result<Slice, String> {
    precheck(p, max_voxels)?;
    let obj = super::quietly(|| {
        OpenFileOptions::new()
            .read_until(tags::PIXEL_DATA)
            .open_file(p)
    })
    .map_err(|_| "the DICOM parser failed".to_string())?
    .map_err(|e| e.to_string())?;
    let text = |t: Tag| -> Option<String> {
        let s = obj.get(t)?.to_str().ok()?;
        let s = s.trim_matches(|c: char| c.is_whitespace() || c == '\0');
        (!s.is_empty()).then(|| s.to_string())
    };
    let floats = |t: Tag| -> Option<Vec<f64>> {
        obj.get(t)?
            .to_multi_float64()
            .ok()
            .filter(|v| v.iter().all(|x| x.is_finite()))
    };
    let int = |t: Tag| -> Option<i64> { obj.get(t)?.to_int::<i64>().ok() };
    Ok(Slice {
        path: p.to_path_buf(),
        series_uid: text(tags::SERIES_INSTANCE_UID).unwrap_or_default(),
        series_description: text(tags::SERIES_DESCRIPTION),
        series_number: int(tags::SERIES_NUMBER),
        modality: text(tags::MODALITY),
        rows: int(tags::ROWS)
            .and_then(|v| u32::try_from(v).ok())
            .unwrap_or(0),
        cols: int(tags::COLUMNS)
            .and_then(|v| u32::try_from(v).ok())
            .unwrap_or(0),
        frames: int(tags::NUMBER_OF_FRAMES)
            .and_then(|v| u32::try_from(v).ok())
            .unwrap_or(1),
        bits_allocated: int(tags::BITS_ALLOCATED),
        samples: int(tags::SAMPLES_PER_PIXEL)
            .and_then(|v| u16::try_from(v).ok())
            .unwrap_or(1),
        pixel_spacing: floats(tags::PIXEL_SPACING)
            .or_else(|| floats(tags::IMAGER_PIXEL_SPACING))
            .and_then(|v| (v.len() == 2 && v[0] > 0.0 && v[1] > 0.0).then(|| [v[0], v[1]])),
        position: floats(tags::IMAGE_POSITION_PATIENT).and_then(|v| v.try_into().ok()),
        orientation: floats(tags::IMAGE_ORIENTATION_PATIENT).and_then(|v| v.try_into().ok()),
        thickness: floats(tags::SLICE_THICKNESS)
            .and_then(|v| v.first().copied())
            .filter(|&t| t > 0.0),
        spacing_between: floats(tags::SPACING_BETWEEN_SLICES)
            .and_then(|v| v.first().copied())
            .filter(|&t| t > 0.0),
        instance: int(tags::INSTANCE_NUMBER),
        photometric: text(tags::PHOTOMETRIC_INTERPRETATION),
    })
}

/// Deepest nesting of sequences and items accepted. dicom-rs builds nested objects recursively,
/// so a file of thousands of nested sequences could overflow the stack; real files nest a few
/// levels.
const MAX_DEPTH: usize = 64;
/// The largest element before the pixel data (vendors' private blocks run to a few MiB).
const MAX_ELEMENT_BYTES: u64 = 128 << 20;

/// The largest single DICOM file read for a series within `max_voxels`: one slice of 8-byte
/// samples plus generous room for headers, private tags and icons.
fn max_file_bytes(max_voxels: u64) -> u64 {
    max_voxels.saturating_mul(8).saturating_add(64 << 20)
}

/// Walks the element headers of a DICOM file (preamble, `DICM`, the file meta group, then the
/// data set in the transfer syntax the meta group names) up to the top-level Pixel Data and its
/// fragments, and refuses any defined length larger than the bytes left in the file.
///
/// dicom-rs allocates a buffer of the declared length before reading a value, so a 500-byte
/// file declaring a 4 GB element would otherwise exhaust memory. With every length bounded by
/// the file, dicom-rs never allocates more than the file size.
fn check_element_lengths<R: Read + std::io::Seek>(
    r: R,
    file_len: u64,
) -> std::result::Result<(), String> {
    let mut s = Scan {
        r,
        pos: 0,
        len: file_len,
    };
    s.skip(128)?;
    if s.bytes::<4>() != Some(*b"DICM") {
        return Err(
            "no DICM magic at byte 128: not a DICOM Part 10 file (data sets without \
                    its preamble and file meta group, such as ACR-NEMA files, are not read)"
                .into(),
        );
    }

    // File meta group: always explicit VR little endian. dicom-rs reads it as (0002,0000), the
    // group length, then whole elements (whatever their group) until that many bytes are read,
    // so the data set starts where that loop stops, not at the first non-0002 group.
    let g = s.need::<2>()?;
    let h = s.header(Encoding::EXPLICIT_LE, u16::from_le_bytes(g))?;
    if h.tag != (0x0002, 0x0000) || h.len != Some(4) {
        return Err(format!(
            "the file meta group starts with {}, not its group length (0002,0000)",
            h.tag_str()
        ));
    }
    let group_len = u64::from(u32::from_le_bytes(s.need()?));
    let meta_start = s.pos;
    let mut ts = String::new();
    while s.pos - meta_start < group_len {
        let Some(g) = s.bytes::<2>() else {
            break; // only a meta group: the data set is empty
        };
        let h = s.header(Encoding::EXPLICIT_LE, u16::from_le_bytes(g))?;
        let Some(len) = h.len else {
            return Err(format!(
                "{} in the file meta group has no length",
                h.tag_str()
            ));
        };
        s.fits(&h, len)?;
        if h.tag == (0x0002, 0x0010) && len <= 256 {
            let mut v = vec![0u8; len as usize];
            s.read_exact(&mut v)?;
            ts = String::from_utf8_lossy(&v)
                .trim_matches(|c: char| c == '\0' || c.is_whitespace())
                .to_string();
        } else {
            s.skip(len)?;
        }
    }
    let enc = match ts.as_str() {
        "1.2.840.10008.1.2" => Encoding::IMPLICIT_LE,
        "1.2.840.10008.1.2.2" => Encoding::EXPLICIT_BE,
        // Inflated lengths cannot be checked against the file size: refused outright.
        "1.2.840.10008.1.2.1.99" => {
            return Err(
                "deflated transfer syntax (1.2.840.10008.1.2.1.99) is not supported".into(),
            );
        }
        // Every other syntax (including the compressed pixel ones) is explicit VR LE.
        _ => Encoding::EXPLICIT_LE,
    };

    let mut stack: Vec<Frame> = Vec::new();
    loop {
        // Leave the defined-length containers that end here.
        while stack
            .last()
            .is_some_and(|f| f.end.is_some_and(|e| s.pos >= e))
        {
            stack.pop();
        }
        // dicom-rs takes the end of the file at a tag as the end of the data set.
        let Some(g) = s.bytes::<2>() else {
            return Ok(());
        };
        let group = enc.u16(g);
        if stack.last().is_some_and(|f| f.kind == Kind::Fragments) {
            let h = s.item_header(enc, group)?;
            match (h.tag, h.len) {
                ((0xFFFE, 0xE000), Some(len)) => {
                    s.fits(&h, len)?;
                    s.skip(len)?;
                }
                ((0xFFFE, 0xE0DD), _) => {
                    stack.pop();
                    if stack.is_empty() {
                        return Ok(()); // the end of the top-level Pixel Data
                    }
                }
                _ => return Err(format!("{} inside encapsulated pixel data", h.tag_str())),
            }
            continue;
        }
        if group == 0xFFFE {
            let h = s.item_header(enc, group)?;
            match h.tag.1 {
                0xE000 => {
                    if let Some(len) = h.len {
                        s.fits(&h, len)?;
                    }
                    push(&mut stack, Kind::Item, h.len.map(|l| s.pos + l))?;
                }
                0xE00D => {
                    if stack.last().is_some_and(|f| f.kind == Kind::Item) {
                        stack.pop();
                    }
                }
                0xE0DD => {
                    while let Some(f) = stack.pop() {
                        if f.kind == Kind::Sequence {
                            break;
                        }
                    }
                }
                _ => {
                    if let Some(len) = h.len {
                        s.fits(&h, len)?;
                        s.skip(len)?;
                    }
                }
            }
            continue;
        }
        let h = s.header(enc, group)?;
        let pixel_data = h.tag == (0x7FE0, 0x0010);
        match h.len {
            // Encapsulated pixel data: a sequence of fragments.
            None if pixel_data => push(&mut stack, Kind::Fragments, None)?,
            // dicom-rs reads any other undefined length as a sequence.
            None => push(&mut stack, Kind::Sequence, None)?,
            Some(len) => {
                s.fits(&h, len)?;
                if h.sequence {
                    push(&mut stack, Kind::Sequence, Some(s.pos + len))?;
                } else if pixel_data && stack.is_empty() {
                    return Ok(());
                } else if len > MAX_ELEMENT_BYTES {
                    // dicom-rs keeps every value before the pixels in memory, twice over
                    // while it reads: a private tag of gigabytes would cost twice that.
                    return Err(format!(
                        "{} has {len} bytes, more than the {} MiB of any element before the \
                         pixel data that runcast reads",
                        h.tag_str(),
                        MAX_ELEMENT_BYTES >> 20
                    ));
                } else {
                    s.skip(len)?;
                }
            }
        }
    }
}

#[derive(Clone, Copy, PartialEq, Debug)]
enum Kind {
    Sequence,
    Item,
    Fragments,
}

struct Frame {
    kind: Kind,
    end: Option<u64>,
}

fn push(stack: &mut Vec<Frame>, kind: Kind, end: Option<u64>) -> std::result::Result<(), String> {
    if stack.len() >= MAX_DEPTH {
        return Err(format!("sequences nested more than {MAX_DEPTH} deep"));
    }
    stack.push(Frame { kind, end });
    Ok(())
}

#[derive(Clone, Copy)]
struct Encoding {
    explicit: bool,
    big: bool,
}

impl Encoding {
    const EXPLICIT_LE: Encoding = Encoding {
        explicit: true,
        big: false,
    };
    const IMPLICIT_LE: Encoding = Encoding {
        explicit: false,
        big: false,
    };
    const EXPLICIT_BE: Encoding = Encoding {
        explicit: true,
        big: true,
    };
    fn u16(self, b: [u8; 2]) -> u16 {
        if self.big {
            u16::from_be_bytes(b)
        } else {
            u16::from_le_bytes(b)
        }
    }
    fn u32(self, b: [u8; 4]) -> u32 {
        if self.big {
            u32::from_be_bytes(b)
        } else {
            u32::from_le_bytes(b)
        }
    }
}

struct Header {
    tag: (u16, u16),
    /// `None` for the undefined length 0xFFFFFFFF.
    len: Option<u64>,
    sequence: bool,
    /// Bytes per value of a binary numeric VR (US, UL, FD, OW, ...), else 1.
    unit: u64,
}

impl Header {
    fn tag_str(&self) -> String {
        format!("element ({:04X},{:04X})", self.tag.0, self.tag.1)
    }
}

/// Bytes per value of the binary numeric VRs, whose lengths must be multiples of it.
fn value_unit(vr: &[u8; 2]) -> u64 {
    match vr {
        b"US" | b"SS" | b"OW" => 2,
        b"UL" | b"SL" | b"OL" | b"FL" | b"OF" | b"AT" => 4,
        b"FD" | b"OD" | b"SV" | b"UV" | b"OV" => 8,
        _ => 1,
    }
}

struct Scan<R> {
    r: R,
    pos: u64,
    len: u64,
}

impl<R: Read + std::io::Seek> Scan<R> {
    fn bytes<const N: usize>(&mut self) -> Option<[u8; N]> {
        let mut b = [0u8; N];
        self.r.read_exact(&mut b).ok()?;
        self.pos += N as u64;
        Some(b)
    }

    fn need<const N: usize>(&mut self) -> std::result::Result<[u8; N], String> {
        self.bytes().ok_or_else(|| {
            format!(
                "the file ends inside an element header at byte {}",
                self.pos
            )
        })
    }

    fn read_exact(&mut self, buf: &mut [u8]) -> std::result::Result<(), String> {
        self.r.read_exact(buf).map_err(|e| e.to_string())?;
        self.pos += buf.len() as u64;
        Ok(())
    }

    fn seek(&mut self, to: u64) -> std::result::Result<(), String> {
        self.r
            .seek(std::io::SeekFrom::Start(to))
            .map_err(|e| e.to_string())?;
        self.pos = to;
        Ok(())
    }

    fn skip(&mut self, n: u64) -> std::result::Result<(), String> {
        if n > self.len.saturating_sub(self.pos) {
            return Err("the file is too short".into());
        }
        self.seek(self.pos + n)
    }

    /// Refuses a value longer than what is left of the file after its header, or a binary
    /// numeric value whose length is not a whole number of values.
    fn fits(&self, h: &Header, len: u64) -> std::result::Result<(), String> {
        // dicom-rs reads only the whole values of such an element and carries on from there,
        // out of step with the headers: the fuzzer turned that into 1.5 GB "lengths".
        if !len.is_multiple_of(h.unit) {
            return Err(format!(
                "{} has {len} bytes, not a multiple of its {}-byte values",
                h.tag_str(),
                h.unit
            ));
        }
        let left = self.len.saturating_sub(self.pos);
        if len > left {
            return Err(format!(
                "{} declares {len} bytes at byte {}, but only {left} are left in the file",
                h.tag_str(),
                self.pos
            ));
        }
        Ok(())
    }

    fn length(&mut self, enc: Encoding) -> std::result::Result<Option<u64>, String> {
        let l = enc.u32(self.need()?);
        Ok((l != u32::MAX).then_some(u64::from(l)))
    }

    /// An item or delimiter header (group FFFE): tag and a 4-byte length, no VR.
    fn item_header(&mut self, enc: Encoding, group: u16) -> std::result::Result<Header, String> {
        let element = enc.u16(self.need()?);
        Ok(Header {
            tag: (group, element),
            len: self.length(enc)?,
            sequence: false,
            unit: 1,
        })
    }

    /// An element header after its group number, as dicom-rs decodes it.
    fn header(&mut self, enc: Encoding, group: u16) -> std::result::Result<Header, String> {
        use dicom_core::dictionary::{DataDictionary, DataDictionaryEntry};
        let element = enc.u16(self.need()?);
        let tag = (group, element);
        if !enc.explicit {
            let len = self.length(enc)?;
            // Implicit VR: the dictionary says which tags are sequences (Pixel Data and
            // overlays are OW whatever it says).
            let vr = if tag == (0x7FE0, 0x0010) || (group >> 8 == 0x60 && element == 0x3000) {
                *b"OW"
            } else {
                dicom_dictionary_std::StandardDataDictionary
                    .by_tag(Tag(group, element))
                    .map_or(*b"UN", |e| e.vr().relaxed().to_bytes())
            };
            return Ok(Header {
                tag,
                len,
                sequence: &vr == b"SQ",
                unit: value_unit(&vr),
            });
        }
        let vr: [u8; 2] = self.need()?;
        // The VRs with a 2-byte length (PS3.5 7.1.2); anything else, unknown VRs included (read
        // as UN), has 2 reserved bytes and a 4-byte length.
        const SHORT: &[&[u8; 2]] = &[
            b"AE", b"AS", b"AT", b"CS", b"DA", b"DS", b"DT", b"FL", b"FD", b"IS", b"LO", b"LT",
            b"PN", b"SH", b"SL", b"SS", b"ST", b"TM", b"UI", b"UL", b"US",
        ];
        let len = if SHORT.contains(&&vr) {
            Some(u64::from(enc.u16(self.need()?)))
        } else {
            let _reserved: [u8; 2] = self.need()?;
            self.length(enc)?
        };
        Ok(Header {
            tag,
            len,
            sequence: &vr == b"SQ",
            unit: value_unit(&vr),
        })
    }
}

/// Gives the images of an oriented series that lack a usable ImagePositionPatient (a
/// damaged tag) a position along the slice normal, fitted to the InstanceNumbers of the
/// images that have one, so that one bad tag does not cost the whole series its geometry.
/// Says what it did; does nothing where the fit has too little to go on.
fn place_unpositioned(slices: &mut [Slice]) -> Option<String> {
    let missing = slices.iter().filter(|s| s.position.is_none()).count();
    let iop = slices.iter().find_map(|s| s.orientation)?;
    if missing == 0
        || slices.iter().any(|s| s.instance.is_none())
        || slices.iter().any(|s| {
            s.orientation
                .is_some_and(|o| o.iter().zip(&iop).any(|(a, b)| (a - b).abs() > 1e-3))
        })
    {
        return None;
    }
    let normal = cross([iop[0], iop[1], iop[2]], [iop[3], iop[4], iop[5]]);
    let len = dot(normal, normal).sqrt();
    if len.is_nan() || len <= 0.5 {
        return None;
    }
    let normal = normal.map(|x| x / len);
    // Least squares of the distance along the normal against the instance number.
    let known: Vec<(f64, f64)> = slices
        .iter()
        .filter_map(|s| Some((s.instance? as f64, dot(s.position?, normal))))
        .collect();
    let n = known.len() as f64;
    let (mx, my) = known
        .iter()
        .fold((0.0, 0.0), |(a, b), &(x, y)| (a + x / n, b + y / n));
    let sxx: f64 = known.iter().map(|&(x, _)| (x - mx) * (x - mx)).sum();
    let sxy: f64 = known.iter().map(|&(x, y)| (x - mx) * (y - my)).sum();
    if known.len() < 2 || sxx.is_nan() || sxx <= 0.0 {
        return None;
    }
    let slope = sxy / sxx;
    let anchor = slices.iter().find_map(|s| s.position)?;
    let base = dot(anchor, normal);
    for s in slices.iter_mut().filter(|s| s.position.is_none()) {
        let along = my + slope * (s.instance? as f64 - mx);
        s.position = Some(std::array::from_fn(|k| {
            anchor[k] + normal[k] * (along - base)
        }));
        s.orientation = Some(iop);
    }
    Some(format!(
        "{missing} of {} images have no usable ImagePositionPatient: placed along the slice \
         normal by their InstanceNumber, fitted to the others' positions",
        slices.len()
    ))
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn build(
    mut slices: Vec<Slice>,
    skipped: usize,
    broken: Option<String>,
    max_voxels: u64,
) -> Result<Volume> {
    let first = slices[0].clone();
    if let Some(s) = slices
        .iter()
        .find(|s| s.rows != first.rows || s.cols != first.cols)
    {
        return Err(Error::format(format!(
            "images differ in size: {} is {}x{}, {} is {}x{}",
            name(&first.path),
            first.cols,
            first.rows,
            name(&s.path),
            s.cols,
            s.rows
        )));
    }
    // The pixel decoders size their output from BitsAllocated: an absurd value (RLE with
    // 1024 bits a sample) would make them allocate gigabytes for a small image. The decoder
    // reads 8 and 16 bits a sample (it refuses 32 in words of its own).
    if let Some(s) = slices
        .iter()
        .find(|s| !matches!(s.bits_allocated, Some(8 | 16)))
    {
        return Err(Error::Unsupported(format!(
            "DICOM BitsAllocated {} in {} (8 and 16 bits a sample are read)",
            s.bits_allocated
                .map_or("missing".to_string(), |b| b.to_string()),
            name(&s.path)
        )));
    }
    if slices.iter().any(|s| s.samples != 1) {
        return Err(Error::Unsupported(
            "colour DICOM images (SamplesPerPixel > 1)".into(),
        ));
    }
    if let Some(s) = slices.iter().find(|s| s.frames != 1) {
        return Err(if s.frames == 0 {
            Error::format(format!("{}: NumberOfFrames is 0", name(&s.path)))
        } else {
            Error::Unsupported(format!(
                "multi-frame DICOM ({} has {} frames); only series of single-frame slices are \
                 read",
                name(&s.path),
                s.frames
            ))
        });
    }
    let dims = [first.cols as u64, first.rows as u64, slices.len() as u64];
    check_voxels(dims, max_voxels)?;

    let mut warnings: Vec<String> = broken.into_iter().collect();
    let mut notes: Vec<(String, String)> = Vec::new();
    if let Some(w) = place_unpositioned(&mut slices) {
        warnings.push(w);
    }
    // Directions of the index axes (LPS), when the series has them.
    let mut axes = None;
    let geometry = first.orientation.filter(|_| {
        slices
            .iter()
            .all(|s| s.position.is_some() && s.orientation.is_some())
    });
    let z_spacing;
    if let Some(iop) = geometry {
        if let Some(s) = slices.iter().find(|s| {
            s.orientation
                .is_some_and(|o| o.iter().zip(&iop).any(|(a, b)| (a - b).abs() > 1e-3))
        }) {
            return Err(Error::format(format!(
                "images of the series have different orientations ({} and {}); \
                 is a localizer mixed in?",
                name(&first.path),
                name(&s.path)
            )));
        }
        let row = [iop[0], iop[1], iop[2]];
        let col = [iop[3], iop[4], iop[5]];
        let normal = cross(row, col);
        let len = dot(normal, normal).sqrt();
        if len.is_nan() || len <= 0.5 {
            return Err(Error::format(format!(
                "ImageOrientationPatient {iop:?} is degenerate"
            )));
        }
        let normal = normal.map(|x| x / len);
        let at = |s: &Slice| s.position.map_or(0.0, |p| dot(p, normal));
        slices.sort_by(|a, b| at(a).total_cmp(&at(b)));
        let d: Vec<f64> = slices.iter().map(at).collect();
        let gaps: Vec<f64> = d.windows(2).map(|w| w[1] - w[0]).collect();
        if let Some(i) = gaps.iter().position(|&g| g.abs() < 1e-3) {
            return Err(Error::format(format!(
                "{} and {} are at the same position ({:.3} mm along the normal): the series holds \
                 several volumes (echoes or time points), which is not supported",
                name(&slices[i].path),
                name(&slices[i + 1].path),
                d[i]
            )));
        }
        z_spacing = if gaps.is_empty() {
            first.spacing_between.or(first.thickness).unwrap_or(1.0)
        } else {
            let mut sorted = gaps.clone();
            sorted.sort_by(f64::total_cmp);
            let median = sorted[sorted.len() / 2];
            if let Some(w) = gap_warning(&gaps, &d, median) {
                warnings.push(w);
            }
            let lo = gaps.iter().copied().fold(f64::MAX, f64::min);
            let hi = gaps.iter().copied().fold(f64::MIN, f64::max);
            notes.push((
                "slice gaps".into(),
                format!("{} to {} mm, median {} mm", mm(lo), mm(hi), mm(median)),
            ));
            median
        };
        axes = Some([row, col, normal]);
        // Positions that slide within the image plane from slice to slice (a CT gantry tilt)
        // make a sheared stack, which the index grid draws unsheared.
        if let (Some(p0), Some(p1)) = (slices[0].position, slices[slices.len() - 1].position) {
            let delta = [p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]];
            let along = dot(delta, normal);
            let slide = [0, 1, 2].map(|k| delta[k] - along * normal[k]);
            let slide = dot(slide, slide).sqrt();
            let pixel = first.pixel_spacing.map_or(1.0, |[r, c]| r.min(c));
            if slices.len() > 1 && slide > 0.5 * pixel {
                warnings.push(format!(
                    "the slices slide {:.3} mm a slice within their planes ({:.1}° off the \
                     normal, as from a gantry tilt): drawn on the index grid, the volume is \
                     sheared by {slide:.1} mm from first slice to last",
                    slide / (slices.len() - 1) as f64,
                    slide.atan2(along.abs()).to_degrees()
                ));
            }
        }
        if let (Some(p0), Some(p1)) = (slices[0].position, slices[slices.len() - 1].position) {
            notes.push((
                "origin".into(),
                format!("{:.3} {:.3} {:.3} (LPS)", p0[0], p0[1], p0[2]),
            ));
            notes.push((
                "slice positions".into(),
                format!("{:.3} to {:.3} mm along the normal; first slice at {:.1} {:.1} {:.1}, last at {:.1} {:.1} {:.1}",
                    d[0], d[d.len() - 1], p0[0], p0[1], p0[2], p1[0], p1[1], p1[2]),
            ));
        }
    } else {
        slices.sort_by(|a, b| (a.instance, &a.path).cmp(&(b.instance, &b.path)));
        z_spacing = first.spacing_between.or(first.thickness).unwrap_or(1.0);
        warnings.push(format!(
            "no ImagePositionPatient/ImageOrientationPatient on every image: slices ordered by \
             InstanceNumber, {z_spacing} mm apart (from {})",
            if first.spacing_between.is_some() {
                "SpacingBetweenSlices"
            } else if first.thickness.is_some() {
                "SliceThickness"
            } else {
                "nothing: a guess"
            }
        ));
    }
    let [row_spacing, col_spacing] = first.pixel_spacing.unwrap_or_else(|| {
        warnings.push("no PixelSpacing: 1 mm assumed".into());
        [1.0, 1.0]
    });
    // Images of one series have one spacing; one that differs is drawn at the first's.
    let odd = slices.iter().filter(|s| {
        s.pixel_spacing.is_some_and(|[r, c]| {
            (r - row_spacing).abs() > 1e-4 * row_spacing
                || (c - col_spacing).abs() > 1e-4 * col_spacing
        })
    });
    if let Some(s) = odd.clone().next() {
        let [r, c] = s.pixel_spacing.unwrap_or_default();
        warnings.push(format!(
            "PixelSpacing differs in {} of {} images (first {}: {r}\\{c} against {}'s \
             {row_spacing}\\{col_spacing}): all are drawn at the latter",
            odd.count(),
            slices.len(),
            name(&s.path),
            name(&first.path)
        ));
    }
    // PixelSpacing is (between rows, between columns): y first.
    let spacing = [col_spacing as f32, row_spacing as f32, z_spacing as f32];

    let per_slice = first.rows as usize * first.cols as usize;
    let mut values: Vec<f32> =
        super::room_for(per_slice.saturating_mul(slices.len()), "the series' voxels")?;
    let mut rescaled = false;
    let mut zero_slopes = 0;
    for s in &slices {
        let (v, r, zero) = read_pixels(s, per_slice)?;
        rescaled |= r;
        zero_slopes += usize::from(zero);
        values.extend(v);
    }
    if zero_slopes > 0 {
        warnings.push(format!(
            "RescaleSlope is 0 in {zero_slopes} of {} images (every value would be the \
             intercept): taken as 1",
            slices.len()
        ));
    }
    let scalars = super::elements::narrow_f32(values);

    let mut dims = dims.map(|d| d as usize);
    let mut spacing = spacing;
    let mut scalars = scalars;
    match axes.and_then(|a| orient::plan(a).map(|p| (a, p))) {
        Some((_, p)) => {
            let (d, s, v, text) = orient::apply(&p, dims, spacing, scalars)?;
            (dims, spacing, scalars) = (d, s, v);
            notes.push(("orientation".into(), text));
        }
        None => notes.push((
            "orientation".into(),
            "unknown or degenerate: rendered in index order".into(),
        )),
    }
    let mut vol = Volume::new(dims, spacing, scalars)?;
    for s in &slices {
        vol = vol.with_source(&s.path);
    }
    let modality = first.modality.clone().unwrap_or_default();
    vol.hounsfield = modality.eq_ignore_ascii_case("CT");
    if !modality.is_empty() {
        vol = vol.with_metadata("modality", modality);
    }
    if let Some(d) = &first.series_description {
        vol = vol.with_metadata("series description", d.clone());
    }
    if let Some(n) = first.series_number {
        vol = vol.with_metadata("DICOM series number", n.to_string());
    }
    vol = vol.with_metadata("images", slices.len().to_string());
    if first
        .photometric
        .as_deref()
        .is_some_and(|p| p.eq_ignore_ascii_case("MONOCHROME1"))
    {
        vol = vol.with_metadata(
            "photometric",
            "MONOCHROME1: values kept as stored, so higher values are darker in a DICOM viewer \
             and brighter under a grey TF",
        );
    }
    if rescaled {
        vol = vol.with_metadata("rescale", "RescaleSlope/RescaleIntercept applied");
    }
    if skipped > 0 {
        vol = vol.with_metadata("skipped files", skipped.to_string());
    }
    vol.metadata.extend(notes);
    if !warnings.is_empty() {
        vol = vol.with_metadata("warning", warnings.join("; "));
    }
    Ok(vol)
}

fn name(p: &Path) -> String {
    p.file_name().map_or_else(
        || p.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

/// Millimetres to three places, and in exponent form where that would run to many digits (a
/// position of 1e300 in a damaged file).
fn mm(x: f64) -> String {
    if x.abs() < 1e7 {
        format!("{x:.3}")
    } else {
        format!("{x:.3e}")
    }
}

/// Describes uneven gaps and likely missing slices, with the numbers, or `None` if even.
fn gap_warning(gaps: &[f64], d: &[f64], median: f64) -> Option<String> {
    // Scanners round positions (DS strings) to 0.1 mm or so: jitter below this is not reported.
    let tol = 0.05 * median.abs() + 0.05;
    if gaps.iter().all(|g| (g - median).abs() <= tol) {
        return None;
    }
    let lo = gaps.iter().copied().fold(f64::MAX, f64::min);
    let hi = gaps.iter().copied().fold(f64::MIN, f64::max);
    let mut msg = format!(
        "uneven slice gaps: {} to {} mm (median {} mm, used as the spacing)",
        mm(lo),
        mm(hi),
        mm(median)
    );
    let mut missing = 0i64;
    let mut first_hole = None;
    for (i, &g) in gaps.iter().enumerate() {
        let k = (g / median).round() as i64;
        if k >= 2 && (g - k as f64 * median).abs() <= tol * k as f64 {
            missing += k - 1;
            first_hole.get_or_insert((d[i], d[i + 1]));
        }
    }
    if let Some((a, b)) = first_hole {
        msg.push_str(&format!(
            "; about {missing} slice{} missing (first gap between {} and {} mm)",
            if missing == 1 { "" } else { "s" },
            mm(a),
            mm(b)
        ));
    }
    Some(msg)
}

/// Decodes one slice to modality values (RescaleSlope/Intercept applied), whether they were
/// rescaled, and whether a slope of 0 (which the standard forbids) was taken as 1.
fn read_pixels(s: &Slice, per_slice: usize) -> Result<(Vec<f32>, bool, bool)> {
    let bad = |e: String| Error::format(format!("{}: pixel data: {e}", name(&s.path)));
    // The parser is third-party code fed untrusted bytes: a panic in it becomes an error.
    super::quietly(|| {
        let mut obj: DefaultDicomObject = OpenFileOptions::new()
            .read_until(tags::PIXEL_DATA)
            .open_file(&s.path)
            .map_err(|e| bad(e.to_string()))?;
        obj.put(pixel_element(&s.path, s.rows as usize * s.cols as usize).map_err(bad)?);
        let px = obj.decode_pixel_data().map_err(|e| bad(e.to_string()))?;
        if px.rows() != s.rows || px.columns() != s.cols {
            return Err(bad(format!(
                "{}x{} where the header says {}x{}",
                px.columns(),
                px.rows(),
                s.cols,
                s.rows
            )));
        }
        let bytes = per_slice * px.bits_allocated().div_ceil(8) as usize;
        if px.data().len() < bytes {
            return Err(bad(format!(
                "truncated: {} bytes, {bytes} needed",
                px.data().len()
            )));
        }
        // More than the frames need (one byte pads an odd length): BitsAllocated or the size
        // is wrong, and the values would be garbage.
        let frames = (px.number_of_frames() as usize).max(1);
        if px.data().len() > bytes.saturating_mul(frames) + 1 {
            return Err(bad(format!(
                "{} bytes, more than the {} that {frames} frame(s) of {}x{} at {} bits need",
                px.data().len(),
                bytes * frames,
                s.cols,
                s.rows,
                px.bits_allocated()
            )));
        }
        let rescale = px.rescale().ok().and_then(|r| r.first().copied());
        let rescaled = rescale.is_some_and(|r| r.slope != 1.0 || r.intercept != 0.0);
        let zero_slope = rescale.is_some_and(|r| r.slope == 0.0);
        let v: Vec<f32> = match rescale.filter(|_| zero_slope) {
            Some(r) => {
                let opts = dicom_pixeldata::ConvertOptions::new().with_modality_lut(
                    dicom_pixeldata::ModalityLutOption::Override(dicom_pixeldata::Rescale::new(
                        1.0,
                        r.intercept,
                    )),
                );
                px.to_vec_frame_with_options(0, &opts)
            }
            None => px.to_vec_frame(0),
        }
        .map_err(|e| bad(e.to_string()))?;
        if v.len() != per_slice {
            return Err(bad(format!("{} values, {per_slice} expected", v.len())));
        }
        Ok((v, rescaled, zero_slope))
    })
    .map_err(|_| bad("the DICOM decoder failed".into()))?
}

const RLE_LOSSLESS: &str = "1.2.840.10008.1.2.5";

/// An RLE frame's header (PS3.5 G.5) before the decoder sees it: it sizes a table by the
/// segment count without a check (17 GB from a 574-byte file, an abort rather than an
/// error), and expands a segment in full before taking the image's bytes of it (a PackBits
/// run turns 2 bytes into 128). So: 1 to 15 segments, offsets in order within the fragment,
/// and no segment longer than twice the image's bytes and a pad (encoders write each row on
/// its own and two equal bytes as a run, so noisy rows take a few per cent more than the
/// bytes; no valid PackBits takes more than twice).
fn check_rle_fragment(f: &[u8], pixels: usize) -> std::result::Result<(), String> {
    let word = |i: usize| {
        f.get(4 * i..4 * i + 4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
    };
    let n = word(0).ok_or("shorter than its 64-byte header")?;
    if !(1..=15).contains(&n) || f.len() < 64 {
        return Err(format!(
            "{n} segments in {} bytes (an RLE frame has 1 to 15, after a 64-byte header)",
            f.len()
        ));
    }
    let most = pixels.saturating_mul(2).saturating_add(2);
    for i in 1..=n {
        let start = word(i).unwrap_or(0);
        let end = if i < n {
            word(i + 1).unwrap_or(0)
        } else {
            f.len()
        };
        if start < 64 || start > end || end > f.len() {
            return Err(format!(
                "segment {i} runs from byte {start} to {end} of {}",
                f.len()
            ));
        }
        if end - start > most {
            return Err(format!(
                "segment {i} has {} bytes, more than the {most} an image of {pixels} pixels \
                 can take",
                end - start
            ));
        }
    }
    Ok(())
}

/// The top-level Pixel Data element alone. Reading stops right after it, because some files
/// carry bytes after the data set (the shared GE series pads with 2.4 MB of zeros) that a
/// whole-file parse rejects. RLE fragments are checked first (see [`check_rle_fragment`]).
fn pixel_element(path: &Path, pixels: usize) -> std::result::Result<InMemElement, String> {
    use dicom_core::value::{PixelFragmentSequence, Value};
    use dicom_core::{DataElement, VR};
    use dicom_parser::dataset::{DataSetReader, DataToken};
    use dicom_transfer_syntax_registry::{TransferSyntaxIndex, TransferSyntaxRegistry};

    let mut r = std::io::BufReader::new(std::fs::File::open(path).map_err(|e| e.to_string())?);
    let mut preamble = [0u8; 128];
    r.read_exact(&mut preamble).map_err(|e| e.to_string())?;
    let meta = FileMetaTable::from_reader(&mut r).map_err(|e| e.to_string())?;
    let ts = TransferSyntaxRegistry
        .get(meta.transfer_syntax())
        .ok_or_else(|| format!("unknown transfer syntax {}", meta.transfer_syntax()))?;
    if !ts.can_decode_dataset() {
        return Err(format!(
            "transfer syntax {} ({}) is not supported",
            ts.uid(),
            ts.name()
        ));
    }
    let mut tokens = DataSetReader::new_with_ts(r, ts).map_err(|e| e.to_string())?;
    let mut depth = 0i64;
    while let Some(tok) = tokens.next() {
        match tok.map_err(|e| e.to_string())? {
            DataToken::ElementHeader(h) if depth == 0 && h.tag == tags::PIXEL_DATA => {
                return match tokens.next() {
                    Some(Ok(DataToken::PrimitiveValue(v))) => Ok(DataElement::new(
                        tags::PIXEL_DATA,
                        h.vr,
                        Value::Primitive(v),
                    )),
                    Some(Err(e)) => Err(e.to_string()),
                    _ => Err("Pixel Data has no value".into()),
                };
            }
            DataToken::PixelSequenceStart if depth == 0 => {
                let (mut table, mut fragments) = (Vec::new(), Vec::new());
                loop {
                    match tokens.next() {
                        Some(Ok(DataToken::OffsetTable(t))) => table = t,
                        Some(Ok(DataToken::ItemValue(b))) => fragments.push(b),
                        Some(Ok(DataToken::ItemStart { .. } | DataToken::ItemEnd)) => {}
                        Some(Ok(DataToken::SequenceEnd)) => break,
                        Some(Err(e)) => return Err(e.to_string()),
                        _ => return Err("encapsulated pixel data ends early".into()),
                    }
                }
                if meta.transfer_syntax().trim_end_matches('\0') == RLE_LOSSLESS {
                    for (k, f) in fragments.iter().enumerate() {
                        check_rle_fragment(f, pixels)
                            .map_err(|e| format!("RLE fragment {}: {e}", k + 1))?;
                    }
                }
                let seq = PixelFragmentSequence::new(table, fragments);
                return Ok(DataElement::new(
                    tags::PIXEL_DATA,
                    VR::OB,
                    Value::PixelSequence(seq),
                ));
            }
            DataToken::SequenceStart { .. }
            | DataToken::ItemStart { .. }
            | DataToken::PixelSequenceStart => depth += 1,
            DataToken::SequenceEnd | DataToken::ItemEnd => depth -= 1,
            _ => {}
        }
    }
    Err("the file has no Pixel Data (Float and Double Float Pixel Data are not read)".into())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::volume::{ScalarType, Scalars};
    use dicom_core::{DataElement, PrimitiveValue, VR, dicom_value};
    use dicom_object::{FileMetaTableBuilder, InMemDicomObject};

    pub(crate) struct Spec<'a> {
        series: &'a str,
        number: i32,
        pos: Option<[f64; 3]>,
        iop: [f64; 6],
        instance: i32,
        modality: &'a str,
        slope: f64,
        intercept: f64,
        pixels: Vec<i16>,
        size: (u16, u16),
        pixel_spacing: &'a str,
    }

    pub(crate) fn spec(series: &str, z: f64, instance: i32, fill: i16) -> Spec<'_> {
        Spec {
            series,
            number: 1,
            pos: Some([-10.0, -20.0, z]),
            iop: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0],
            instance,
            modality: "CT",
            slope: 1.0,
            intercept: -1024.0,
            pixels: (0..6).map(|i| fill + i).collect(),
            size: (3, 2),
            pixel_spacing: "0.5\\0.25",
        }
    }

    pub(crate) fn write_slice(p: &Path, s: &Spec) {
        let ds = |v: &[f64]| {
            v.iter()
                .map(|x| format!("{x}"))
                .collect::<Vec<_>>()
                .join("\\")
        };
        let mut obj = InMemDicomObject::new_empty();
        let sop = format!("1.2.3.{}.{}", s.number, s.instance);
        let put = |obj: &mut InMemDicomObject, t, vr, v: PrimitiveValue| {
            obj.put(DataElement::new(t, vr, v))
        };
        put(
            &mut obj,
            tags::SOP_CLASS_UID,
            VR::UI,
            PrimitiveValue::from("1.2.840.10008.5.1.4.1.1.2"),
        );
        put(
            &mut obj,
            tags::SOP_INSTANCE_UID,
            VR::UI,
            PrimitiveValue::from(sop.as_str()),
        );
        put(
            &mut obj,
            tags::MODALITY,
            VR::CS,
            PrimitiveValue::from(s.modality),
        );
        put(
            &mut obj,
            tags::SERIES_DESCRIPTION,
            VR::LO,
            PrimitiveValue::from("test series"),
        );
        put(
            &mut obj,
            tags::PATIENT_NAME,
            VR::PN,
            PrimitiveValue::from("Doe^Jane"),
        );
        put(
            &mut obj,
            tags::SERIES_INSTANCE_UID,
            VR::UI,
            PrimitiveValue::from(s.series),
        );
        put(
            &mut obj,
            tags::SERIES_NUMBER,
            VR::IS,
            PrimitiveValue::from(s.number.to_string()),
        );
        put(
            &mut obj,
            tags::INSTANCE_NUMBER,
            VR::IS,
            PrimitiveValue::from(s.instance.to_string()),
        );
        if let Some(p) = s.pos {
            put(
                &mut obj,
                tags::IMAGE_POSITION_PATIENT,
                VR::DS,
                PrimitiveValue::from(ds(&p)),
            );
        }
        put(
            &mut obj,
            tags::IMAGE_ORIENTATION_PATIENT,
            VR::DS,
            PrimitiveValue::from(ds(&s.iop)),
        );
        put(
            &mut obj,
            tags::SAMPLES_PER_PIXEL,
            VR::US,
            dicom_value!(U16, [1]),
        );
        put(
            &mut obj,
            tags::PHOTOMETRIC_INTERPRETATION,
            VR::CS,
            PrimitiveValue::from("MONOCHROME2"),
        );
        put(&mut obj, tags::ROWS, VR::US, dicom_value!(U16, [s.size.1]));
        put(
            &mut obj,
            tags::COLUMNS,
            VR::US,
            dicom_value!(U16, [s.size.0]),
        );
        put(
            &mut obj,
            tags::PIXEL_SPACING,
            VR::DS,
            PrimitiveValue::from(s.pixel_spacing),
        );
        put(
            &mut obj,
            tags::BITS_ALLOCATED,
            VR::US,
            dicom_value!(U16, [16]),
        );
        put(&mut obj, tags::BITS_STORED, VR::US, dicom_value!(U16, [16]));
        put(&mut obj, tags::HIGH_BIT, VR::US, dicom_value!(U16, [15]));
        put(
            &mut obj,
            tags::PIXEL_REPRESENTATION,
            VR::US,
            dicom_value!(U16, [1]),
        );
        put(
            &mut obj,
            tags::RESCALE_INTERCEPT,
            VR::DS,
            PrimitiveValue::from(format!("{}", s.intercept)),
        );
        put(
            &mut obj,
            tags::RESCALE_SLOPE,
            VR::DS,
            PrimitiveValue::from(format!("{}", s.slope)),
        );
        let bytes: Vec<u8> = s.pixels.iter().flat_map(|v| v.to_le_bytes()).collect();
        put(
            &mut obj,
            tags::PIXEL_DATA,
            VR::OW,
            PrimitiveValue::from(bytes),
        );
        let file = obj
            .with_meta(
                FileMetaTableBuilder::new()
                    .media_storage_sop_class_uid("1.2.840.10008.5.1.4.1.1.2")
                    .media_storage_sop_instance_uid(sop.as_str())
                    .transfer_syntax("1.2.840.10008.1.2.1"),
            )
            .unwrap();
        file.write_to_file(p).unwrap();
    }

    fn dir(_name: &str) -> crate::io::scratch::Scratch {
        crate::io::scratch::dir()
    }

    fn meta<'a>(v: &'a Volume, k: &str) -> Option<&'a str> {
        v.metadata
            .iter()
            .find(|(key, _)| key == k)
            .map(|(_, v)| v.as_str())
    }

    #[test]
    fn sorts_by_position_rescales_and_skips_other_files() {
        let d = dir("sort");
        // File names and instance numbers disagree with the positions on purpose.
        write_slice(&d.join("a.dcm"), &spec("1.9.1", 4.0, 1, 300));
        write_slice(&d.join("b.dcm"), &spec("1.9.1", 0.0, 3, 100));
        write_slice(&d.join("c.dcm"), &spec("1.9.1", 2.0, 2, 200));
        std::fs::write(d.join("README.txt"), "not dicom").unwrap();
        std::fs::write(d.join("DICM"), [0u8; 10]).unwrap();
        let v = read_dicom(&d, None, 1000).unwrap();
        assert_eq!(v.dims(), [3, 2, 3]);
        assert_eq!(v.spacing(), [0.25, 0.5, 2.0]);
        assert_eq!(v.scalar_type(), ScalarType::I16);
        assert!(v.hounsfield);
        let Scalars::I16(s) = v.scalars() else {
            panic!()
        };
        assert_eq!(&s[..2], &[100 - 1024, 101 - 1024]);
        assert_eq!(s[6], 200 - 1024);
        assert_eq!(s[12], 300 - 1024);
        assert_eq!(meta(&v, "modality"), Some("CT"));
        assert_eq!(meta(&v, "series description"), Some("test series"));
        assert_eq!(meta(&v, "skipped files"), Some("2"));
        assert!(meta(&v, "warning").is_none());
        assert!(
            !v.metadata.iter().any(|(_, t)| t.contains("Doe")),
            "no patient data"
        );
        // A file of the series opens the whole series.
        let v = read_dicom(&d.join("c.dcm"), None, 1000).unwrap();
        assert_eq!(v.dims(), [3, 2, 3]);
        // The voxel limit is checked from the headers.
        assert!(matches!(
            read_dicom(&d, None, 10),
            Err(Error::TooLarge { .. })
        ));
    }

    /// A RescaleSlope of 0 (which the standard forbids) would make every voxel the intercept:
    /// it is taken as 1, with a warning. Positions that slide within the image plane from
    /// slice to slice (a gantry tilt) are warned of as a shear.
    #[test]
    fn a_zero_slope_is_one_and_a_tilted_stack_is_called_sheared() {
        let d = dir("slope");
        for (i, z) in [0.0, 2.0, 4.0].into_iter().enumerate() {
            let mut sp = spec("1.9.5", z, i as i32 + 1, 100 * (i as i16 + 1));
            sp.slope = 0.0;
            write_slice(&d.join(format!("s{i}.dcm")), &sp);
        }
        let v = read_dicom(&d, None, 1000).unwrap();
        let Scalars::I16(s) = v.scalars() else {
            panic!("{:?}", v.scalar_type())
        };
        assert_eq!(&s[..2], &[100 - 1024, 101 - 1024]);
        assert!(
            meta(&v, "warning").is_some_and(|w| w.contains("RescaleSlope is 0 in 3 of 3")),
            "{:?}",
            meta(&v, "warning")
        );
        assert!(!meta(&v, "warning").unwrap().contains("shear"));
        // Slices 2 mm apart along z that move 0.5 mm in y each: a shear of 1 mm.
        let d = dir("tilt");
        for (i, z) in [0.0, 2.0, 4.0].into_iter().enumerate() {
            let mut sp = spec("1.9.6", z, i as i32 + 1, 100);
            sp.pos = Some([-10.0, -20.0 + 0.5 * i as f64, z]);
            write_slice(&d.join(format!("t{i}.dcm")), &sp);
        }
        let v = read_dicom(&d, None, 1000).unwrap();
        let w = meta(&v, "warning").unwrap_or_default();
        assert!(
            w.contains("slide 0.500 mm a slice") && w.contains("sheared by 1.0 mm"),
            "{w}"
        );
    }

    /// A file named that is no DICOM image is said so by name, not taken for its folder's
    /// series (whose other files would then be counted in the error).
    #[test]
    fn a_file_that_is_not_dicom_is_named() {
        let d = dir("not-dicom");
        write_slice(&d.join("1.dcm"), &spec("1.9.1", 0.0, 1, 0));
        std::fs::write(d.join("x.dcm"), [7u8; 300]).unwrap();
        let e = read_dicom(&d.join("x.dcm"), None, 1000)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("x.dcm: no DICM magic") && e.contains("Part 10"),
            "{e}"
        );
        assert!(!e.contains("in the folder"), "{e}");
        // A DICOM file of the folder still opens its series.
        assert_eq!(
            read_dicom(&d.join("1.dcm"), None, 1000).unwrap().dims(),
            [3, 2, 1]
        );
    }

    #[test]
    fn several_series_ask_for_a_choice() {
        let d = dir("series");
        write_slice(&d.join("1.dcm"), &spec("1.9.1", 0.0, 1, 0));
        write_slice(&d.join("2.dcm"), &spec("1.9.1", 1.0, 2, 0));
        let mut s = spec("1.9.2", 0.0, 1, 50);
        s.number = 7;
        s.modality = "MR";
        s.slope = 1.0;
        s.intercept = 0.0;
        write_slice(&d.join("3.dcm"), &s);
        let e = read_dicom(&d, None, 1000).unwrap_err().to_string();
        assert!(
            e.contains("2 DICOM series")
                && e.contains("1: series 1 CT")
                && e.contains("2: series 7 MR"),
            "{e}"
        );
        assert!(e.contains("--series"), "{e}");
        let v = read_dicom(&d, Some(2), 1000).unwrap();
        assert_eq!(v.dims(), [3, 2, 1]);
        assert!(!v.hounsfield);
        // `info` says which to pass to the series option, beside the file's own number.
        let meta = |k: &str| {
            v.metadata
                .iter()
                .find(|(m, _)| m == k)
                .map(|(_, x)| x.clone())
        };
        assert_eq!(meta("series").as_deref(), Some("2 of 2 in the folder"));
        assert_eq!(meta("DICOM series number").as_deref(), Some("7"));
        let v = read_dicom(&d, Some(1), 1000).unwrap();
        assert_eq!(v.dims(), [3, 2, 2]);
        let e = read_dicom(&d, Some(3), 1000).unwrap_err().to_string();
        assert!(e.contains("--series 3 is not one of them"), "{e}");
        // Opening one file picks its series.
        let v = read_dicom(&d.join("3.dcm"), None, 1000).unwrap();
        assert_eq!(v.dims(), [3, 2, 1]);
    }

    #[test]
    fn gaps_missing_slices_and_flips() {
        let d = dir("gaps");
        for (i, z) in [0.0, 2.0, 4.0, 8.0, 10.0].iter().enumerate() {
            write_slice(&d.join(format!("{i}.dcm")), &spec("1.9.1", *z, i as i32, 0));
        }
        let v = read_dicom(&d, None, 1000).unwrap();
        let w = meta(&v, "warning").unwrap();
        assert!(
            w.contains("uneven slice gaps: 2.000 to 4.000 mm")
                && w.contains("about 1 slice missing"),
            "{w}"
        );
        assert_eq!(v.spacing()[2], 2.0);

        // Rows running right-to-left (row direction -x): x is flipped to show the head facing us.
        let d = dir("flip");
        for (i, z) in [0.0, 1.0].iter().enumerate() {
            let mut s = spec("1.9.1", *z, i as i32, 10 * i as i16);
            s.iop = [-1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
            write_slice(&d.join(format!("{i}.dcm")), &s);
        }
        let v = read_dicom(&d, None, 1000).unwrap();
        let Scalars::I16(s) = v.scalars() else {
            panic!()
        };
        // Row direction -x makes the normal -z: slices sort by position along -z (z = 1 first),
        // then z flips back to superior; x flips so the first value is the row's last.
        assert_eq!(&s[..3], &[2 - 1024, 1 - 1024, -1024]);
        let o = meta(&v, "orientation").unwrap();
        assert!(o.contains("RPI") && o.contains("x and z flipped"), "{o}");
    }

    #[test]
    fn malformed_series() {
        let d = dir("empty");
        std::fs::write(d.join("notes.txt"), "hello").unwrap();
        let e = read_dicom(&d, None, 1000).unwrap_err().to_string();
        assert!(
            e.contains("no DICOM images") && e.contains("1 files"),
            "{e}"
        );
        let d = dir("nothing");
        assert!(
            read_dicom(&d, None, 1000)
                .unwrap_err()
                .to_string()
                .contains("no DICOM images")
        );

        // A DICM magic on garbage.
        let d = dir("garbage");
        let mut b = vec![0u8; 128];
        b.extend(b"DICM");
        b.extend([0xffu8; 64]);
        std::fs::write(d.join("x.dcm"), &b).unwrap();
        assert!(
            read_dicom(&d, None, 1000)
                .unwrap_err()
                .to_string()
                .contains("no DICOM images")
        );

        // Two slices at one position.
        let d = dir("dup");
        write_slice(&d.join("1.dcm"), &spec("1.9.1", 0.0, 1, 0));
        write_slice(&d.join("2.dcm"), &spec("1.9.1", 0.0, 2, 0));
        let e = read_dicom(&d, None, 1000).unwrap_err().to_string();
        assert!(e.contains("same position"), "{e}");

        // Sizes differ.
        let d = dir("size");
        write_slice(&d.join("1.dcm"), &spec("1.9.1", 0.0, 1, 0));
        let mut s = spec("1.9.1", 1.0, 2, 0);
        s.size = (2, 3);
        write_slice(&d.join("2.dcm"), &s);
        let e = read_dicom(&d, None, 1000).unwrap_err().to_string();
        assert!(e.contains("differ in size"), "{e}");

        // Pixel data shorter than rows × columns.
        let d = dir("short");
        let mut s = spec("1.9.1", 0.0, 1, 0);
        s.pixels.truncate(4);
        write_slice(&d.join("1.dcm"), &s);
        let e = read_dicom(&d, None, 1000).unwrap_err().to_string();
        assert!(e.contains("truncated") || e.contains("pixel data"), "{e}");

        // One image of four without a position: placed by its instance number among the
        // others, whose gaps (7 mm) give the spacing.
        let d = dir("onepos");
        for i in 0..4 {
            let mut s = spec("1.9.1", 7.0 * i as f64, i + 1, 10 * i as i16);
            if i == 2 {
                s.pos = None;
            }
            write_slice(&d.join(format!("{}.dcm", 3 - i)), &s);
        }
        let v = read_dicom(&d, None, 1000).unwrap();
        assert!(
            meta(&v, "warning").unwrap().contains("1 of 4 images"),
            "{v:?}"
        );
        assert!((v.spacing()[2] - 7.0).abs() < 1e-4, "{v:?}");
        let Scalars::I16(s) = v.scalars() else {
            panic!()
        };
        assert_eq!(
            [s[0], s[6], s[12], s[18]],
            [-1024, 10 - 1024, 20 - 1024, 30 - 1024]
        );

        // No positions: instance order, with a warning.
        let d = dir("nopos");
        for i in 0..2 {
            let mut s = spec("1.9.1", 0.0, 2 - i, 10 * i as i16);
            s.pos = None;
            write_slice(&d.join(format!("{i}.dcm")), &s);
        }
        let v = read_dicom(&d, None, 1000).unwrap();
        assert!(meta(&v, "warning").unwrap().contains("InstanceNumber"));
        let Scalars::I16(s) = v.scalars() else {
            panic!()
        };
        assert_eq!(s[0], 10 - 1024);
    }

    // ---- the element-length scanner, on handcrafted files ----

    fn tag_le(g: u16, e: u16) -> Vec<u8> {
        [g.to_le_bytes(), e.to_le_bytes()].concat()
    }

    /// An explicit VR LE element: 2-byte length for short VRs, else reserved + 4-byte length.
    fn ex(g: u16, e: u16, vr: &[u8; 2], len: u32, value: &[u8]) -> Vec<u8> {
        let mut b = tag_le(g, e);
        b.extend(vr);
        if [b"UI", b"US", b"CS", b"DS", b"IS", b"UL", b"PN"].contains(&vr) {
            b.extend((len as u16).to_le_bytes());
        } else {
            b.extend([0, 0]);
            b.extend(len.to_le_bytes());
        }
        b.extend(value);
        b
    }

    /// An implicit VR LE element (also items and delimiters, which look the same in any VR).
    fn im(g: u16, e: u16, len: u32, value: &[u8]) -> Vec<u8> {
        let mut b = tag_le(g, e);
        b.extend(len.to_le_bytes());
        b.extend(value);
        b
    }

    fn dcm(ts: &str, body: &[u8]) -> Vec<u8> {
        let mut uid = ts.as_bytes().to_vec();
        if uid.len() % 2 == 1 {
            uid.push(0);
        }
        let meta = [
            ex(2, 0x0001, b"OB", 2, &[0, 1]),
            ex(2, 0x0010, b"UI", uid.len() as u32, &uid),
        ]
        .concat();
        let mut b = vec![0u8; 128];
        b.extend(b"DICM");
        b.extend(ex(2, 0x0000, b"UL", 4, &(meta.len() as u32).to_le_bytes()));
        b.extend(meta);
        b.extend(body);
        b
    }

    fn scan(b: &[u8]) -> std::result::Result<(), String> {
        check_element_lengths(std::io::Cursor::new(b), b.len() as u64)
    }

    const EX_LE: &str = "1.2.840.10008.1.2.1";
    const IM_LE: &str = "1.2.840.10008.1.2";
    const UNDEF: u32 = u32::MAX;

    #[test]
    fn scanner_accepts_well_formed_headers() {
        let body = [
            ex(0x0008, 0x0060, b"CS", 2, b"CT"),
            ex(0x0028, 0x0010, b"US", 2, &[2, 0]),
            ex(0x7FE0, 0x0010, b"OW", 4, &[1, 2, 3, 4]),
            // Bytes after the top-level Pixel Data are not looked at.
            vec![0xff; 20],
        ]
        .concat();
        assert_eq!(scan(&dcm(EX_LE, &body)), Ok(()));
        // The end of the file at a tag ends the data set, as in dicom-rs.
        assert_eq!(scan(&dcm(EX_LE, &body[..10])), Ok(()));
        // Files written by dicom-rs pass.
        let d = dir("scan-ok");
        write_slice(&d.join("a.dcm"), &spec("1.9.1", 0.0, 1, 0));
        let f = std::fs::read(d.join("a.dcm")).unwrap();
        assert_eq!(scan(&f), Ok(()));
    }

    #[test]
    fn scanner_refuses_lengths_past_the_end() {
        let huge = ex(0x0009, 0x1010, b"UN", 0xFFFF_FFF0, &[0; 16]);
        let e = scan(&dcm(EX_LE, &huge)).unwrap_err();
        assert!(e.contains("(0009,1010) declares 4294967280 bytes"), "{e}");
        // A 2-byte length one past the end.
        let e = scan(&dcm(EX_LE, &ex(0x0008, 0x0060, b"CS", 4, b"CT"))).unwrap_err();
        assert!(e.contains("only 2 are left"), "{e}");
        // A UL of 2 bytes: dicom-rs would read no value and lose step with the headers.
        let e = scan(&dcm(EX_LE, &ex(0x0028, 0x0011, b"UL", 2, &[2, 0]))).unwrap_err();
        assert!(e.contains("not a multiple of its 4-byte"), "{e}");
        let e = scan(&dcm(IM_LE, &im(0x0028, 0x0010, 3, &[2, 0, 0]))).unwrap_err();
        assert!(e.contains("(0028,0010) has 3 bytes"), "{e}");
        // A private block of 200 MiB in a file that holds it (as a sparse file would).
        let big = dcm(EX_LE, &ex(0x0009, 0x1010, b"OB", 200 << 20, &[0; 8]));
        let e = check_element_lengths(std::io::Cursor::new(&big), 1 << 31).unwrap_err();
        assert!(e.contains("more than the 128 MiB"), "{e}");
        // Top-level Pixel Data is checked too.
        let e = scan(&dcm(EX_LE, &ex(0x7FE0, 0x0010, b"OW", 1 << 30, &[0; 8]))).unwrap_err();
        assert!(e.contains("(7FE0,0010)"), "{e}");
        // In the file meta group.
        let mut b = vec![0u8; 128];
        b.extend(b"DICM");
        b.extend(ex(2, 0x0000, b"UL", 4, &14u32.to_le_bytes()));
        b.extend(ex(2, 0x0001, b"OB", 1 << 31, &[0, 1]));
        assert!(scan(&b).unwrap_err().contains("(0002,0001)"));
        // Not DICOM, deflated.
        assert!(scan(&[0u8; 200]).unwrap_err().contains("DICM"));
        assert!(
            scan(&dcm("1.2.840.10008.1.2.1.99", &[]))
                .unwrap_err()
                .contains("deflated")
        );
    }

    #[test]
    fn scanner_walks_into_undefined_length_sequences() {
        // Explicit VR: SQ (undefined) > item (undefined) > huge element.
        let inner = |len: u32| {
            [
                ex(0x0008, 0x1140, b"SQ", UNDEF, &[]),
                im(0xFFFE, 0xE000, UNDEF, &[]),
                ex(0x0008, 0x1155, b"UI", 4, b"1.2\0"),
                ex(0x0009, 0x0010, b"OB", len, &[0; 4]),
                im(0xFFFE, 0xE00D, 0, &[]),
                im(0xFFFE, 0xE0DD, 0, &[]),
                ex(0x0020, 0x000D, b"UI", 4, b"1.2\0"),
            ]
            .concat()
        };
        assert_eq!(scan(&dcm(EX_LE, &inner(4))), Ok(()));
        assert!(scan(&dcm(EX_LE, &inner(0x7000_0000))).is_err());
        // After the sequence ends, elements are read again: a bad one there is found.
        let after = [inner(4), ex(0x0010, 0x0010, b"PN", 0xFFFF, &[])].concat();
        assert!(
            scan(&dcm(EX_LE, &after))
                .unwrap_err()
                .contains("(0010,0010)")
        );
        // A defined-length item whose declared length is past the end.
        let item = [
            ex(0x0008, 0x1140, b"SQ", UNDEF, &[]),
            im(0xFFFE, 0xE000, 1 << 20, &[]),
        ]
        .concat();
        assert!(
            scan(&dcm(EX_LE, &item))
                .unwrap_err()
                .contains("(FFFE,E000)")
        );
    }

    #[test]
    fn scanner_implicit_vr_uses_the_dictionary_for_sequences() {
        // Referenced Image Sequence (0008,1140) with a defined length: its items are walked.
        let item = [
            im(0x0008, 0x1155, 4, b"1.2\0"),
            im(0x0009, 0x1001, 0x1000_0000, &[]),
        ]
        .concat();
        let seq = |item: &[u8]| {
            let it = [im(0xFFFE, 0xE000, item.len() as u32, &[]), item.to_vec()].concat();
            [im(0x0008, 0x1140, it.len() as u32, &[]), it].concat()
        };
        let e = scan(&dcm(IM_LE, &seq(&item))).unwrap_err();
        assert!(e.contains("(0009,1001)"), "{e}");
        let good = im(0x0008, 0x1155, 4, b"1.2\0");
        let body = [seq(&good), im(0x7FE0, 0x0010, 2, &[0, 0])].concat();
        assert_eq!(scan(&dcm(IM_LE, &body)), Ok(()));
        // An undefined-length non-sequence element is read as a sequence, like dicom-rs does.
        let body = [
            im(0x0009, 0x1002, UNDEF, &[]),
            im(0xFFFE, 0xE000, UNDEF, &[]),
            im(0x0009, 0x1003, 0x2000_0000, &[]),
        ]
        .concat();
        assert!(scan(&dcm(IM_LE, &body)).is_err());
    }

    #[test]
    fn scanner_big_endian_lengths() {
        let be = |len: u32| {
            let mut b = Vec::new();
            b.extend(0x0009u16.to_be_bytes());
            b.extend(0x1010u16.to_be_bytes());
            b.extend(b"OB\0\0");
            b.extend(len.to_be_bytes());
            b.extend([0u8; 16]);
            b
        };
        // 16 big-endian is 0x10000000 little-endian: fine only when read big-endian.
        assert_eq!(scan(&dcm("1.2.840.10008.1.2.2", &be(16))), Ok(()));
        assert!(scan(&dcm("1.2.840.10008.1.2.2", &be(1 << 28))).is_err());
    }

    #[test]
    fn scanner_encapsulated_pixel_data_and_nesting() {
        let px = |frag: u32| {
            [
                ex(0x7FE0, 0x0010, b"OB", UNDEF, &[]),
                im(0xFFFE, 0xE000, 0, &[]),
                im(0xFFFE, 0xE000, frag, &[7; 8]),
                im(0xFFFE, 0xE0DD, 0, &[]),
                vec![0xAB; 30], // trailing bytes: not read
            ]
            .concat()
        };
        assert_eq!(scan(&dcm("1.2.840.10008.1.2.5", &px(8))), Ok(()));
        let e = scan(&dcm("1.2.840.10008.1.2.5", &px(0x8000_0000))).unwrap_err();
        assert!(e.contains("(FFFE,E000)"), "{e}");
        // Fragments are bytes, not elements: a fragment that looks like a huge header is fine.
        let fake = ex(0x0009, 0x1010, b"OB", 0xFFFF_0000, &[]);
        let body = [
            ex(0x7FE0, 0x0010, b"OB", UNDEF, &[]),
            im(0xFFFE, 0xE000, fake.len() as u32, &fake),
            im(0xFFFE, 0xE0DD, 0, &[]),
        ]
        .concat();
        assert_eq!(scan(&dcm("1.2.840.10008.1.2.5", &body)), Ok(()));

        let deep: Vec<u8> = (0..100)
            .flat_map(|_| {
                [
                    ex(0x0008, 0x1140, b"SQ", UNDEF, &[]),
                    im(0xFFFE, 0xE000, UNDEF, &[]),
                ]
                .concat()
            })
            .collect();
        assert!(scan(&dcm(EX_LE, &deep)).unwrap_err().contains("nested"));
    }

    #[test]
    fn oom_regression_is_refused_with_a_message() {
        let d = dir("oom");
        std::fs::write(
            d.join("x.dcm"),
            include_bytes!("../../../../fuzz/regressions/dicom/oom-huge-element-length.dcm"),
        )
        .unwrap();
        let e = read_dicom(&d, None, 1 << 20).unwrap_err().to_string();
        assert!(e.contains("x.dcm") && e.contains("declares"), "{e}");
        // The data set starts where the meta group length says (dicom-rs reads it so), not at
        // the first non-0002 group: found by the fuzzer as a 3 GB allocation.
        let b = include_bytes!("../../../../fuzz/regressions/dicom/oom-implicit-vr.dcm");
        assert!(scan(b).is_err());
        // Files above the size a slice can need are refused before parsing.
        assert!(max_file_bytes(1 << 20) < 100 << 20);
    }

    /// An image whose PixelSpacing is not the others' is drawn at theirs, and said so.
    #[test]
    fn a_spacing_that_differs_is_said() {
        let d = dir("mixed-spacing");
        for k in 0..3 {
            let mut sp = spec("1.9.9", k as f64, k + 1, 0);
            if k == 2 {
                sp.pixel_spacing = "5\\5";
            }
            write_slice(&d.join(format!("{k}.dcm")), &sp);
        }
        let v = read_dicom(&d, None, 1000).unwrap();
        let w = meta(&v, "warning").unwrap_or_default();
        assert!(w.contains("PixelSpacing differs in 1 of 3 images"), "{w}");
        assert_eq!(v.spacing()[0], 0.25);
    }

    /// Pixel data longer than its rows, columns and bits need: a wrong header, garbage
    /// values.
    #[test]
    fn pixel_data_longer_than_the_image_is_an_error() {
        let d = dir("long");
        let mut sp = spec("1.9.8", 0.0, 1, 0);
        sp.pixels = (0..8).collect();
        write_slice(&d.join("a.dcm"), &sp);
        let e = read_dicom(&d, None, 1000).unwrap_err().to_string();
        assert!(e.contains("16 bytes, more than the 12"), "{e}");
    }

    /// RLE pixel data whose segments are far shorter than the image: the decoder panics
    /// (found by a review), and that must be an error of the file, quietly.
    #[test]
    fn short_rle_segments_are_an_error() {
        let d = dir("rle");
        let mut sp = spec("1.9.7", 0.0, 1, 0);
        sp.size = (64, 64);
        sp.pixels = vec![0; 64 * 64];
        for (k, z) in [0.0, 1.0].into_iter().enumerate() {
            let p = d.join(format!("{k}.dcm"));
            sp.pos = Some([0.0, 0.0, z]);
            sp.instance = k as i32 + 1;
            write_slice(&p, &sp);
            let mut b = std::fs::read(&p).unwrap();
            // The transfer syntax, explicit VR little endian, becomes RLE lossless (as long).
            let (from, to) = (b"1.2.840.10008.1.2.1", b"1.2.840.10008.1.2.5");
            let at = b.windows(from.len()).position(|w| w == from).unwrap();
            b[at..at + to.len()].copy_from_slice(to);
            // The native pixel data becomes one fragment of two ten-byte segments.
            let px = [0xe0, 0x7f, 0x10, 0x00];
            let at = b.windows(4).rposition(|w| w == px).unwrap();
            b.truncate(at);
            let mut frag = Vec::new();
            frag.extend(2u32.to_le_bytes());
            frag.extend(64u32.to_le_bytes());
            frag.extend(74u32.to_le_bytes());
            frag.resize(64, 0);
            frag.extend([0x81, 0, 0x81, 0, 0x81, 0, 0x81, 0, 0x81, 0]);
            frag.extend([0x81, 0, 0x81, 0, 0x81, 0, 0x81, 0, 0x81, 0]);
            b.extend(px);
            b.extend(b"OB\0\0");
            b.extend(u32::MAX.to_le_bytes());
            for (tag, len) in [
                ([0xfe, 0xff, 0x00, 0xe0], 0u32),
                ([0xfe, 0xff, 0x00, 0xe0], 84),
            ] {
                b.extend(tag);
                b.extend(len.to_le_bytes());
            }
            b.extend(&frag);
            b.extend([0xfe, 0xff, 0xdd, 0xe0, 0, 0, 0, 0]);
            std::fs::write(&p, b).unwrap();
        }
        let quieted = || crate::io::QUIETED.load(std::sync::atomic::Ordering::Relaxed);
        let before = quieted();
        let e = read_dicom(&d, None, 1 << 20).unwrap_err().to_string();
        assert!(e.contains("0.dcm") || e.contains("1.dcm"), "{e}");
        assert!(
            quieted() > before,
            "the decoder's panic was not kept off stderr"
        );
    }

    #[test]
    fn rle_headers_are_checked_before_decoding() {
        let frame = |n: u32, offsets: &[u32], body: usize| {
            let mut f = Vec::new();
            f.extend(n.to_le_bytes());
            offsets.iter().for_each(|o| f.extend(o.to_le_bytes()));
            f.resize(64 + body, 0);
            f
        };
        assert!(check_rle_fragment(&frame(1, &[64], 100), 4096).is_ok());
        assert!(check_rle_fragment(&frame(2, &[64, 100], 100), 4096).is_ok());
        // Noisy 64-column rows, each a run of its own (a review's pydicom files): 4160 bytes.
        assert!(check_rle_fragment(&frame(1, &[64], 4234), 4096).is_ok());
        // The review's 574-byte file: a segment count of 2^32 - 1.
        let e = check_rle_fragment(&frame(u32::MAX, &[64], 400), 4096).unwrap_err();
        assert!(e.contains("1 to 15"), "{e}");
        assert!(check_rle_fragment(&frame(0, &[], 10), 4096).is_err());
        assert!(check_rle_fragment(&[1, 0, 0], 4096).is_err());
        // Offsets out of order or past the end.
        assert!(check_rle_fragment(&frame(2, &[64, 40], 100), 4096).is_err());
        assert!(check_rle_fragment(&frame(2, &[64, 900], 100), 4096).is_err());
        // A 50 MB segment for a 64x64 image (64 times that once expanded).
        let e = check_rle_fragment(&frame(1, &[64], 50_000), 4096).unwrap_err();
        assert!(e.contains("more than the"), "{e}");
    }

    #[test]
    fn shared_mr_brain() {
        let p = Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../../shared/data/dicom_mr_brain"
        ));
        if !p.exists() {
            eprintln!("skipping: ../shared/data not found");
            return;
        }
        let v = read_dicom(p, None, crate::volume::DEFAULT_MAX_VOXELS).unwrap();
        for (k, t) in &v.metadata {
            eprintln!("{k}: {t}");
        }
        assert_eq!(v.dims(), [256, 256, 20]);
        assert_eq!(v.scalar_type(), ScalarType::I16);
        let s = v.spacing();
        assert!(
            (s[0] - 0.859).abs() < 0.01 && (s[1] - 0.859).abs() < 0.01,
            "{s:?}"
        );
        assert!((s[2] - 7.0).abs() < 0.6, "{s:?}");
        assert_eq!(meta(&v, "modality"), Some("MR"));
        assert!(!v.hounsfield);
    }
}
