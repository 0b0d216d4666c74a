//! A corpus of malformed volumes, written here into a temp dir, each opened with `runcast info`:
//! every one must fail with a one-line `runcast: error: ...` (naming the reason where it
//! matters, see [`EXPECTED`]) and a non-zero exit, never a panic, within a time bound and
//! under an address-space cap (so an allocation for an unchecked declared size aborts the
//! process and fails the test).

use crate::tmp;
use flate2::Compression;
use flate2::write::{GzEncoder, ZlibEncoder};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const TIMEOUT: Duration = Duration::from_secs(20);
/// Address-space cap of the child in KiB (`ulimit -v`): room for the binary, its threads and a
/// volume within the limit the test passes, below what a declared 4 GB size or the 4 GiB the
/// compression bombs inflate to would need.
const VMEM_KIB: u64 = 3 << 20;
/// What the compression bombs inflate to: more than the cap, so a reader that inflated
/// everything before comparing it with the declared size would be killed.
const BOMB_BYTES: u64 = 4 << 30;
/// The voxel limit passed to every run (8 Mi voxels).
const MAX_VOXELS: &str = "8388608";

struct Case {
    name: &'static str,
    /// File (or folder) to open, relative to the corpus dir.
    path: PathBuf,
    /// Extra arguments after the path (`--max-voxels` here replaces the test's).
    args: Vec<&'static str>,
}

/// Part of the error of the cases whose reason matters (limits, bombs): failing for another
/// reason, such as a check made earlier, leaves the check they are about untested.
const EXPECTED: &[(&str, &str)] = &[
    (
        "raw of the wrong size, over the voxel limit",
        "needs 10000000000000 bytes, the file has 16",
    ),
    (
        "raw of the right size, over the voxel limit",
        "8 voxels exceeds the limit of 4",
    ),
    ("nrrd sizes over the limit", "exceeds the limit of 8388608"),
    ("mha dims over the limit", "exceeds the limit of 8388608"),
    ("nii absurd dims", "exceeds the limit of 8388608"),
    ("vti extent over the limit", "exceeds the limit of 8388608"),
    // A reader that inflated all 4 GiB before comparing would be killed under the cap or
    // fail "out of memory" (std's read_to_end); "more than 8" alone is said however many
    // bytes were inflated.
    (
        "nrrd gzip bomb (4 GiB of zeros claiming 2x2x2)",
        "compressed data holds more than 8 bytes, expected 8",
    ),
    // MetaImage refuses more compressed bytes than the declared size could need before it
    // inflates anything, so a bomb past the cap never reaches the inflater; one small enough
    // to pass that check does (inflated whole, its 32 MiB would fit under the cap: only the
    // message tells here).
    (
        "mha zlib bomb (4 GiB claiming 2x2x2)",
        "compressed bytes, far more than 8 bytes of data can need",
    ),
    (
        "mha zlib bomb within the compressed size bound (32 MiB claiming 2x2x2)",
        "compressed data holds more than 8 bytes, expected 8",
    ),
];

fn gz(data: &[u8]) -> Vec<u8> {
    let mut e = GzEncoder::new(Vec::new(), Compression::default());
    e.write_all(data).unwrap();
    e.finish().unwrap()
}

fn zlib(data: &[u8]) -> Vec<u8> {
    let mut e = ZlibEncoder::new(Vec::new(), Compression::default());
    e.write_all(data).unwrap();
    e.finish().unwrap()
}

/// A raw deflate stream of [`BOMB_BYTES`] zeros, made in a fraction of the time compressing
/// them would take: 64 MiB of zeros are compressed once with a full flush (which ends byte
/// aligned and refers to nothing before it), repeated, and ended by an empty final block.
fn deflate_bomb() -> Vec<u8> {
    let zeros = vec![0u8; 64 << 20];
    // Best compression: 4 MB of file, where fast compression takes 20.
    let mut c = flate2::Compress::new(Compression::best(), false);
    let mut chunk = Vec::with_capacity(1 << 20);
    c.compress_vec(&zeros, &mut chunk, flate2::FlushCompress::Full)
        .unwrap();
    assert_eq!(c.total_in(), zeros.len() as u64, "output room too small");
    let mut out = chunk.repeat((BOMB_BYTES / zeros.len() as u64) as usize);
    // BFINAL = 1, fixed Huffman codes, end of block.
    out.extend([0x03, 0x00]);
    out
}

/// [`BOMB_BYTES`] zeros as one gzip member, its checksum and length right.
fn gz_bomb() -> Vec<u8> {
    let mut crc = flate2::Crc::new();
    let zeros = vec![0u8; 64 << 20];
    for _ in 0..BOMB_BYTES / zeros.len() as u64 {
        crc.update(&zeros);
    }
    let mut out = vec![0x1f, 0x8b, 8, 0, 0, 0, 0, 0, 0, 0xff];
    out.extend(deflate_bomb());
    out.extend(crc.sum().to_le_bytes());
    out.extend((BOMB_BYTES as u32).to_le_bytes());
    out
}

/// [`BOMB_BYTES`] zeros as a zlib stream, its checksum right.
fn zlib_bomb() -> Vec<u8> {
    let mut out = vec![0x78, 0x01];
    out.extend(deflate_bomb());
    // Adler-32 of zeros: A stays 1, B gains 1 a byte.
    let adler = ((BOMB_BYTES % 65521) << 16 | 1) as u32;
    out.extend(adler.to_be_bytes());
    out
}

fn nrrd(head: &str, data: &[u8]) -> Vec<u8> {
    [format!("NRRD0004\n{head}\n").as_bytes(), data].concat()
}

fn mha(head: &str, data: &[u8]) -> Vec<u8> {
    [head.as_bytes(), b"ElementDataFile = LOCAL\n", data].concat()
}

/// A NIfTI-1 single-file header with `dims` (dim[0] = 3), `datatype`, `bitpix`, and `data`.
fn nii(dims: [i16; 3], datatype: i16, bitpix: i16, data: &[u8]) -> Vec<u8> {
    let mut h = vec![0u8; 352];
    h[0..4].copy_from_slice(&348i32.to_le_bytes());
    for (i, d) in [3, dims[0], dims[1], dims[2], 1, 1, 1, 1]
        .iter()
        .enumerate()
    {
        h[40 + 2 * i..42 + 2 * i].copy_from_slice(&d.to_le_bytes());
    }
    h[70..72].copy_from_slice(&datatype.to_le_bytes());
    h[72..74].copy_from_slice(&bitpix.to_le_bytes());
    for i in 0..4 {
        h[76 + 4 * i..80 + 4 * i].copy_from_slice(&1f32.to_le_bytes());
    }
    h[108..112].copy_from_slice(&352f32.to_le_bytes());
    h[344..348].copy_from_slice(b"n+1\0");
    h.extend(data);
    h
}

fn vti(extent: &str, array: &str) -> Vec<u8> {
    format!(
        "<?xml version=\"1.0\"?>\n<VTKFile type=\"ImageData\" version=\"1.0\" \
         byte_order=\"LittleEndian\" header_type=\"UInt32\">\n\
         <ImageData WholeExtent=\"{extent}\" Origin=\"0 0 0\" Spacing=\"1 1 1\">\
         <Piece Extent=\"{extent}\"><PointData>{array}</PointData></Piece></ImageData></VTKFile>\n"
    )
    .into_bytes()
}

fn b64(data: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::new();
    for c in data.chunks(3) {
        let n = (c[0] as u32) << 16
            | (*c.get(1).unwrap_or(&0) as u32) << 8
            | *c.get(2).unwrap_or(&0) as u32;
        for i in 0..4 {
            if i <= c.len() {
                s.push(A[(n >> (18 - 6 * i) & 63) as usize] as char);
            } else {
                s.push('=');
            }
        }
    }
    s
}

// ---- hand-written DICOM (explicit VR little endian) ----

fn el(g: u16, e: u16, vr: &[u8; 2], value: &[u8]) -> Vec<u8> {
    let mut v = value.to_vec();
    if v.len() % 2 == 1 {
        v.push(if vr == b"UI" || vr == b"OB" { 0 } else { b' ' });
    }
    let mut b = [g.to_le_bytes(), e.to_le_bytes()].concat();
    b.extend(vr);
    if [b"OB", b"OW", b"SQ", b"UN", b"UT"].contains(&vr) {
        b.extend([0, 0]);
        b.extend((v.len() as u32).to_le_bytes());
    } else {
        b.extend((v.len() as u16).to_le_bytes());
    }
    b.extend(v);
    b
}

/// One single-frame CT slice of `cols` x `rows` int16, in series `series`, at height `z`.
fn dicom_slice(series: &str, number: u32, z: f64, cols: u16, rows: u16) -> Vec<u8> {
    let sop = format!("1.2.3.{number}.{}", (z * 10.0) as i64);
    let ct = b"1.2.840.10008.5.1.4.1.1.2";
    let meta_body = [
        el(2, 0x0001, b"OB", &[0, 1]),
        el(2, 0x0002, b"UI", ct),
        el(2, 0x0003, b"UI", sop.as_bytes()),
        el(2, 0x0010, b"UI", b"1.2.840.10008.1.2.1"),
        el(2, 0x0012, b"UI", b"1.2.3.4"),
    ]
    .concat();
    let pixels: Vec<u8> = (0..cols as usize * rows as usize)
        .flat_map(|i| (i as i16).to_le_bytes())
        .collect();
    let u16v = |v: u16| v.to_le_bytes();
    let data = [
        el(0x0008, 0x0016, b"UI", ct),
        el(0x0008, 0x0018, b"UI", sop.as_bytes()),
        el(0x0008, 0x0060, b"CS", b"CT"),
        el(0x0020, 0x000E, b"UI", series.as_bytes()),
        el(0x0020, 0x0011, b"IS", number.to_string().as_bytes()),
        el(0x0020, 0x0013, b"IS", b"1"),
        el(0x0020, 0x0032, b"DS", format!("0\\0\\{z}").as_bytes()),
        el(0x0020, 0x0037, b"DS", b"1\\0\\0\\0\\1\\0"),
        el(0x0028, 0x0002, b"US", &u16v(1)),
        el(0x0028, 0x0004, b"CS", b"MONOCHROME2"),
        el(0x0028, 0x0010, b"US", &u16v(rows)),
        el(0x0028, 0x0011, b"US", &u16v(cols)),
        el(0x0028, 0x0030, b"DS", b"1\\1"),
        el(0x0028, 0x0100, b"US", &u16v(16)),
        el(0x0028, 0x0101, b"US", &u16v(16)),
        el(0x0028, 0x0102, b"US", &u16v(15)),
        el(0x0028, 0x0103, b"US", &u16v(1)),
        el(0x7FE0, 0x0010, b"OW", &pixels),
    ]
    .concat();
    let mut f = vec![0u8; 128];
    f.extend(b"DICM");
    f.extend(el(2, 0, b"UL", &(meta_body.len() as u32).to_le_bytes()));
    f.extend(meta_body);
    f.extend(data);
    f
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    if let Some(parent) = p.parent() {
        std::fs::create_dir_all(parent).unwrap();
    }
    std::fs::write(&p, bytes).unwrap();
    p
}

/// Writes the corpus; returns the cases.
fn corpus(dir: &Path) -> Vec<Case> {
    let mut cases = Vec::new();
    let mut add = |name: &'static str, file: &str, bytes: &[u8]| {
        write(dir, file, bytes);
        cases.push(Case {
            name,
            path: dir.join(file),
            args: vec![],
        });
    };
    let nan = f32::NAN.to_le_bytes();
    let inf = f32::INFINITY.to_le_bytes();
    let floats = |bad: [u8; 4]| -> Vec<u8> {
        [
            1f32.to_le_bytes(),
            bad,
            2f32.to_le_bytes(),
            3f32.to_le_bytes(),
        ]
        .concat()
    };
    let garbage: Vec<u8> = (0..4096u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();

    add(
        "nrrd with four space directions",
        "dirs4.nrrd",
        &nrrd(
            "type: uchar\ndimension: 3\nsizes: 2 2 2\n\
             space directions: (1,0,0) (0,1,0) (0,0,1) (1,0,0)\nencoding: raw\n",
            &[1, 2, 3, 4, 5, 6, 7, 8],
        ),
    );
    // Found by review: sizes that overflow when added or multiplied.
    add(
        "mha file pattern over the whole i64 range",
        "pattern_min.mhd",
        b"NDims = 3\nDimSize = 2 2 2\nElementType = MET_UCHAR\n\
          ElementDataFile = s%d.raw 0 -9223372036854775808 -1\n",
    );
    let appended = |header: &str, ty: &str, extent: &str, words: &[u8]| -> Vec<u8> {
        [
            format!(
                "<?xml version=\"1.0\"?><VTKFile type=\"ImageData\" version=\"1.0\" \
                 byte_order=\"LittleEndian\" header_type=\"{header}\" \
                 compressor=\"vtkZLibDataCompressor\"><ImageData WholeExtent=\"{extent}\" \
                 Origin=\"0 0 0\" Spacing=\"1 1 1\"><Piece Extent=\"{extent}\"><PointData>\
                 <DataArray type=\"{ty}\" Name=\"v\" format=\"appended\" offset=\"0\"/>\
                 </PointData></Piece></ImageData><AppendedData encoding=\"raw\">_"
            )
            .as_bytes(),
            words,
            b"xxxx</AppendedData></VTKFile>",
        ]
        .concat()
    };
    let u64s = |w: &[u64]| w.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let u32s = |w: &[u32]| w.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    add(
        "vti block sizes whose sum overflows",
        "wrap.vti",
        &appended(
            "UInt64",
            "UInt8",
            "0 2 0 0 0 0",
            &u64s(&[3, 1, 1, 1 << 63, 1 << 63, 1]),
        ),
    );
    add(
        "vti 2^29 blocks of one byte in a short header",
        "blocks.vti",
        &appended(
            "UInt32",
            "UInt8",
            "0 1023 0 1023 0 511",
            &[u32s(&[1 << 29, 1, 1]), vec![0; 16]].concat(),
        ),
    );
    let mut nii_gz = gz(&nii([2, 2, 2], 2, 8, &[7u8; 8]));
    let n = nii_gz.len();
    // The stored CRC and length: the data decompresses, the trailer does not match it.
    nii_gz[n - 8] ^= 1;
    add("nii.gz with a wrong checksum", "crc.nii.gz", &nii_gz);
    add("nii.gz without its trailer", "cut.nii.gz", &nii_gz[..n - 8]);
    // raw
    add("raw truncated", "short_4x4x4_uint8.raw", &[0u8; 63]);
    add("raw too long", "long_4x4x4_uint8.raw", &[0u8; 65]);
    add("raw empty", "empty_2x2x2_uint8.raw", &[]);
    add("raw zero dim", "zero_0x4x4_uint8.raw", &[0u8; 16]);
    add(
        "raw overflowing dims",
        "big_4294967296x4294967296x4294967296_uint16.raw",
        &[0u8; 16],
    );
    add(
        "raw of the wrong size, over the voxel limit",
        "huge_100000x100000x1000_uint8.raw",
        &[0u8; 16],
    );
    add("raw unknown type", "odd_2x2x1_complex64.raw", &[0u8; 32]);
    add("raw NaN float", "nan_2x2x1_float32.raw", &floats(nan));
    add("raw garbage, no dims in name", "garbage.raw", &garbage);

    // NRRD
    let h3 = |ty: &str, sizes: &str, enc: &str| {
        format!("type: {ty}\ndimension: 3\nsizes: {sizes}\nendian: little\nencoding: {enc}\n")
    };
    add(
        "nrrd truncated",
        "trunc.nrrd",
        &nrrd(&h3("uint8", "4 4 4", "raw"), &[0; 10]),
    );
    add(
        "nrrd negative size",
        "neg.nrrd",
        &nrrd(&h3("uint8", "-2 2 2", "raw"), &[0; 8]),
    );
    add(
        "nrrd zero size",
        "zero.nrrd",
        &nrrd(&h3("uint8", "0 2 2", "raw"), &[]),
    );
    add(
        "nrrd overflowing sizes",
        "overflow.nrrd",
        &nrrd(&h3("uint8", "99999999999999999999 2 2", "raw"), &[0; 8]),
    );
    add(
        "nrrd sizes over the limit",
        "toolarge.nrrd",
        &nrrd(&h3("int16", "65536 65536 65536", "raw"), &[0; 8]),
    );
    add(
        "nrrd unknown type",
        "type.nrrd",
        &nrrd(&h3("complex", "2 2 2", "raw"), &[0; 64]),
    );
    add(
        "nrrd sizes/dimension mismatch",
        "dims.nrrd",
        &nrrd(&h3("uint8", "2 2", "raw"), &[0; 8]),
    );
    add(
        "nrrd gzip bomb (4 GiB of zeros claiming 2x2x2)",
        "bomb.nrrd",
        &nrrd(&h3("uint8", "2 2 2", "gzip"), &gz_bomb()),
    );
    add(
        "nrrd gzip short",
        "gzshort.nrrd",
        &nrrd(&h3("uint8", "4 4 4", "gzip"), &gz(&[7; 8])),
    );
    let mut cut = gz(&[7; 64]);
    cut.truncate(cut.len() / 2);
    add(
        "nrrd gzip truncated stream",
        "gzcut.nrrd",
        &nrrd(&h3("uint8", "4 4 4", "gzip"), &cut),
    );
    add(
        "nrrd gzip garbage",
        "gzgarbage.nrrd",
        &nrrd(&h3("uint8", "4 4 4", "gzip"), &garbage[..200]),
    );
    add(
        "nrrd NaN float",
        "nan.nrrd",
        &nrrd(&h3("float", "2 2 1", "raw"), &floats(nan)),
    );
    add(
        "nrrd Inf float",
        "inf.nrrd",
        &nrrd(&h3("float", "2 2 1", "raw"), &floats(inf)),
    );
    add(
        "nrrd missing detached data file",
        "detached.nhdr",
        format!(
            "NRRD0004\n{}data file: does-not-exist.raw\n",
            h3("uint8", "2 2 2", "raw")
        )
        .as_bytes(),
    );
    add("nrrd empty", "empty.nrrd", &[]);
    add("nrrd garbage", "garbage.nrrd", &garbage);

    // MetaImage
    let mh = |ty: &str, dims: &str| {
        format!("ObjectType = Image\nNDims = 3\nDimSize = {dims}\nElementType = {ty}\n")
    };
    add(
        "mha truncated",
        "trunc.mha",
        &mha(&mh("MET_SHORT", "4 4 4"), &[0; 100]),
    );
    add(
        "mha negative dims",
        "neg.mha",
        &mha(&mh("MET_UCHAR", "2 -2 2"), &[0; 8]),
    );
    add(
        "mha zero dims",
        "zero.mha",
        &mha(&mh("MET_UCHAR", "2 0 2"), &[]),
    );
    add(
        "mha dims over the limit",
        "big.mha",
        &mha(
            &mh("MET_DOUBLE", "4000000000 4000000000 4000000000"),
            &[0; 8],
        ),
    );
    add(
        "mha unknown type",
        "type.mha",
        &mha(&mh("MET_COMPLEX", "2 2 2"), &[0; 64]),
    );
    add(
        "mha NaN float",
        "nan.mha",
        &mha(&mh("MET_FLOAT", "2 2 1"), &floats(nan)),
    );
    add(
        "mha Inf float",
        "inf.mha",
        &mha(&mh("MET_FLOAT", "2 2 1"), &floats(inf)),
    );
    let packed = zlib(&[1u8; 8]);
    add(
        "mha wrong CompressedDataSize",
        "csize.mha",
        &mha(
            &format!(
                "{}CompressedData = True\nCompressedDataSize = {}\n",
                mh("MET_UCHAR", "2 2 2"),
                packed.len() + 1000
            ),
            &packed,
        ),
    );
    add(
        "mha zlib bomb (4 GiB claiming 2x2x2)",
        "bomb.mha",
        // zlib, not gzip: MetaImage compresses with zlib.
        &mha(
            &format!("{}CompressedData = True\n", mh("MET_UCHAR", "2 2 2")),
            &zlib_bomb(),
        ),
    );
    add(
        "mha zlib bomb within the compressed size bound (32 MiB claiming 2x2x2)",
        "smallbomb.mha",
        &mha(
            &format!("{}CompressedData = True\n", mh("MET_UCHAR", "2 2 2")),
            &zlib(&vec![0u8; 32 << 20]),
        ),
    );
    add(
        "mhd missing data file",
        "missing.mhd",
        format!(
            "{}ElementDataFile = nowhere.raw\n",
            mh("MET_UCHAR", "2 2 2")
        )
        .as_bytes(),
    );
    add(
        "mha absurd NDims",
        "ndims.mha",
        &mha(
            "ObjectType = Image\nNDims = 100000\nDimSize = 2\nElementType = MET_UCHAR\n",
            &[0; 2],
        ),
    );
    add("mha garbage", "garbage.mha", &garbage);
    add("mha empty", "empty.mha", &[]);

    // NIfTI
    add(
        "nii absurd dims",
        "absurd.nii",
        &nii([32767, 32767, 32767], 16, 32, &[0; 64]),
    );
    add(
        "nii negative dims",
        "neg.nii",
        &nii([-4, 2, 2], 2, 8, &[0; 16]),
    );
    add("nii zero dims", "zero.nii", &nii([0, 2, 2], 2, 8, &[]));
    add(
        "nii truncated data",
        "trunc.nii",
        &nii([4, 4, 4], 4, 16, &[0; 20]),
    );
    add(
        "nii truncated header",
        "head.nii",
        &nii([2, 2, 2], 2, 8, &[])[..200],
    );
    add(
        "nii unknown datatype",
        "type.nii",
        &nii([2, 2, 2], 1234, 8, &[0; 8]),
    );
    add(
        "nii NaN float",
        "nan.nii",
        &nii([2, 2, 1], 16, 32, &floats(nan)),
    );
    let mut cut = gz(&nii([2, 2, 2], 2, 8, &[1; 8]));
    cut.truncate(cut.len() - 12);
    add("nii.gz truncated", "cut.nii.gz", &cut);
    add(
        "nii.gz garbage",
        "garbage.nii.gz",
        &[&[0x1f, 0x8b][..], &garbage[..500]].concat(),
    );
    add("nii garbage", "garbage.nii", &garbage);
    add("nii empty", "empty.nii", &[]);

    // VTI
    let arr = |ty: &str, fmt: &str, body: &str| {
        format!("<DataArray type=\"{ty}\" Name=\"v\" format=\"{fmt}\">{body}</DataArray>")
    };
    // base64 binary: a UInt32 byte count, then the bytes.
    let short = b64(&[&64u32.to_le_bytes()[..], &[1u8; 8]].concat());
    add(
        "vti base64 shorter than its header",
        "b64short.vti",
        &vti("0 3 0 3 0 3", &arr("UInt8", "binary", &short)),
    );
    let lie = b64(&[&(u32::MAX).to_le_bytes()[..], &[1u8; 8]].concat());
    add(
        "vti base64 header claims 4 GiB",
        "b64huge.vti",
        &vti("0 1 0 1 0 1", &arr("UInt8", "binary", &lie)),
    );
    add(
        "vti base64 not base64",
        "b64bad.vti",
        &vti("0 1 0 1 0 1", &arr("UInt8", "binary", "!!!@@@###")),
    );
    add(
        "vti ascii too few values",
        "ascii.vti",
        &vti("0 2 0 0 0 0", &arr("UInt8", "ascii", "1 2")),
    );
    add(
        "vti type with a line break, echoed on one line",
        "typebreak.vti",
        &vti("0 1 0 0 0 0", &arr("Int\n16", "ascii", "1 2")),
    );
    add(
        "vti ascii NaN",
        "nan.vti",
        &vti("0 2 0 0 0 0", &arr("Float32", "ascii", "1 nan 2")),
    );
    add(
        "vti negative extent",
        "extent.vti",
        &vti("0 -5 0 1 0 1", &arr("UInt8", "ascii", "1 2")),
    );
    add(
        "vti extent over the limit",
        "bigextent.vti",
        &vti(
            "0 2000000000 0 2000000000 0 2000000000",
            &arr("UInt8", "ascii", "1"),
        ),
    );
    add(
        "vti unknown type",
        "type.vti",
        &vti("0 1 0 0 0 0", &arr("Complex", "ascii", "1 2")),
    );
    // zlib blocks: header says 1 block of 8 bytes with a compressed size larger than the data.
    let z = zlib(&[1u8; 8]);
    let zh = [1u32, 8, 8, z.len() as u32 + 500]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect::<Vec<u8>>();
    let zdoc = String::from_utf8(vti(
        "0 1 0 1 0 1",
        &arr("UInt8", "binary", &format!("{}{}", b64(&zh), b64(&z))),
    ))
    .unwrap()
    .replace(
        "header_type=\"UInt32\"",
        "header_type=\"UInt32\" compressor=\"vtkZLibDataCompressor\"",
    );
    add(
        "vti zlib wrong compressed size",
        "zlib.vti",
        zdoc.as_bytes(),
    );
    add("vti garbage", "garbage.vti", &garbage);
    add("vti empty", "empty.vti", &[]);

    add("dcm empty file", "dcm-empty/empty.dcm", &[]);

    // DICOM folders
    let d = dir.join("dicom-mixed");
    write(&d, "a1.dcm", &dicom_slice("1.2.3.1", 1, 0.0, 4, 4));
    write(&d, "a2.dcm", &dicom_slice("1.2.3.1", 1, 1.0, 4, 4));
    write(&d, "b1.dcm", &dicom_slice("1.2.3.2", 2, 0.0, 4, 4));
    cases.push(Case {
        name: "dicom folder of mixed series",
        path: d,
        args: vec![],
    });
    let d = dir.join("dicom-sizes");
    write(&d, "1.dcm", &dicom_slice("1.2.3.1", 1, 0.0, 4, 4));
    write(&d, "2.dcm", &dicom_slice("1.2.3.1", 1, 1.0, 4, 5));
    cases.push(Case {
        name: "dicom slices of different sizes",
        path: d,
        args: vec![],
    });
    let d = dir.join("dicom-truncated");
    let s = dicom_slice("1.2.3.1", 1, 0.0, 16, 16);
    write(&d, "1.dcm", &s[..s.len() - 100]);
    cases.push(Case {
        name: "dicom truncated pixel data",
        path: d,
        args: vec![],
    });
    let d = dir.join("dicom-oom");
    write(
        &d,
        "x.dcm",
        include_bytes!("../../fuzz/regressions/dicom/oom-huge-element-length.dcm"),
    );
    cases.push(Case {
        name: "dicom element declaring 4 GB",
        path: d,
        args: vec![],
    });
    let d = dir.join("dicom-garbage");
    write(
        &d,
        "x.dcm",
        &[&[0u8; 128][..], b"DICM", &garbage[..1000]].concat(),
    );
    write(&d, "notes.txt", b"hello");
    cases.push(Case {
        name: "dicom folder of garbage",
        path: d,
        args: vec![],
    });
    let d = dir.join("raw-voxels");
    write(&d, "x_2x2x2_uint8.raw", &[0u8; 8]);
    cases.push(Case {
        name: "raw of the right size, over the voxel limit",
        path: d.join("x_2x2x2_uint8.raw"),
        args: vec!["--max-voxels", "4"],
    });
    let d = dir.join("raw-header-bytes");
    write(&d, "t.raw", &[0u8; 100]);
    cases.push(Case {
        name: "raw header bytes that overflow with the data",
        path: d.join("t.raw"),
        args: vec![
            "--dims",
            "4,4,4",
            "--type",
            "uint8",
            "--header-bytes",
            "18446744073709551600",
        ],
    });
    let d = dir.join("dicom-empty");
    std::fs::create_dir_all(&d).unwrap();
    cases.push(Case {
        name: "dicom empty folder",
        path: d,
        args: vec![],
    });
    cases
}

/// Runs `runcast info` on a case under the time and memory bounds; returns (exit ok, stderr).
fn run_bounded(c: &Case) -> Result<(bool, String, Duration), String> {
    let mut cmd = Command::new("sh");
    cmd.arg("-c")
        .arg(format!("ulimit -v {VMEM_KIB} && exec \"$0\" \"$@\""))
        .arg(env!("CARGO_BIN_EXE_runcast"))
        .args(["info", c.path.to_str().unwrap()])
        .args(&c.args);
    if !c.args.contains(&"--max-voxels") {
        cmd.args(["--max-voxels", MAX_VOXELS]);
    }
    cmd.stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    let start = Instant::now();
    let mut child = cmd.spawn().map_err(|e| format!("spawn: {e}"))?;
    let mut stderr = child.stderr.take().unwrap();
    // Read stderr on a thread so a chatty child cannot block on a full pipe.
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = std::io::Read::read_to_string(&mut stderr, &mut s);
        s
    });
    loop {
        if let Some(status) = child.try_wait().map_err(|e| e.to_string())? {
            let err = reader.join().unwrap_or_default();
            return Ok((status.success(), err, start.elapsed()));
        }
        if start.elapsed() > TIMEOUT {
            let _ = child.kill();
            let _ = child.wait();
            return Err(format!("no answer within {TIMEOUT:?} (killed)"));
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn malformed_files_fail_cleanly() {
    let dir = tmp("malformed");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let cases = corpus(&dir);
    assert!(cases.len() >= 30, "only {} cases", cases.len());
    for (name, _) in EXPECTED {
        assert!(
            cases.iter().any(|c| c.name == *name),
            "EXPECTED names no case {name:?}"
        );
    }
    // Two at a time: the machines running this have few cores.
    let mut failures = Vec::new();
    for pair in cases.chunks(2) {
        let results: Vec<_> = std::thread::scope(|s| {
            let hs: Vec<_> = pair.iter().map(|c| s.spawn(|| run_bounded(c))).collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for (c, r) in pair.iter().zip(results) {
            let problem = match r {
                Err(e) => Some(e),
                Ok((true, err, _)) => Some(format!("exited 0 (stderr: {err:?})")),
                Ok((false, err, t)) => {
                    let lines: Vec<&str> = err.trim().lines().collect();
                    eprintln!("{:<48} {:>5} ms  {}", c.name, t.as_millis(), err.trim());
                    if err.contains("panicked") {
                        Some(format!("panicked: {err}"))
                    } else if lines.len() != 1 || !lines[0].starts_with("runcast: error: ") {
                        Some(format!("not a one-line `runcast: error:`: {err:?}"))
                    } else {
                        EXPECTED
                            .iter()
                            .find(|(name, want)| *name == c.name && !err.contains(want))
                            .map(|(_, want)| format!("expected {want:?} in {err:?}"))
                    }
                }
            };
            if let Some(p) = problem {
                failures.push(format!("{} ({}): {p}", c.name, c.path.display()));
            }
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} malformed files misbehaved:\n{}",
        failures.len(),
        cases.len(),
        failures.join("\n")
    );
}
