//! One function per fuzz target, each taking the raw fuzzer input. Errors from the library are
//! fine; a panic, a hang or a large allocation is a bug.
//!
//! This file uses only `std` and the public APIs of `runcast` and `runcast-server`, because the
//! main workspace's
//! `tests/integration/fuzz_regressions.rs` includes it with `#[path]` to replay saved inputs
//! through exactly the same code as the fuzzer.

use runcast::codec::{self, Encoder, Run, Runs, Width};
use runcast::io::ReadOptions;
use runcast::{Domain, Lut, LutContext, TransferFunction};
use std::path::{Path, PathBuf};

/// The voxel limit every reader target passes (1 Mi voxels: at most 4 MiB of f32).
pub const MAX_VOXELS: u64 = 1 << 20;
/// The sample limit of the decoder target.
pub const MAX_SAMPLES: usize = 100_000;

/// A fuzz target: its name and its entry point.
pub type Target = (&'static str, fn(&[u8]));

/// Every target by name, as used for `fuzz/regressions/TARGET/` and `fuzz/corpus-seeds/TARGET/`.
pub const TARGETS: &[Target] = &[
    ("run_decoder", run_decoder),
    ("tf_json", tf_json),
    ("slicer_presets", slicer_presets),
    ("paraview_json", paraview_json),
    ("nrrd", nrrd),
    ("metaimage", metaimage),
    ("nifti", nifti),
    ("vti", vti),
    ("raw", raw),
    ("dicom", dicom),
    ("ws_message", ws_message),
];

// ---------------------------------------------------------------------------------------------
// Run codec

fn full_range(w: Width) -> (i32, i32) {
    match w {
        Width::U8 => (0, 255),
        Width::U16 => (0, 65535),
        Width::I16 => (-32768, 32767),
    }
}

/// Input layout: byte 0 selects the width (`% 3`: U8, U16, I16), the range (bits 2–3: the full
/// range of the width or a narrower one), the encoder (bit 4) and the threshold (bits 5–7) of the
/// round trip; the rest is the stream to decode, and also the seed of the round-trip samples.
pub fn run_decoder(data: &[u8]) {
    let Some((&sel, rest)) = data.split_first() else {
        return;
    };
    let width = [Width::U8, Width::U16, Width::I16][(sel % 3) as usize];
    let full = full_range(width);
    let range = match (sel >> 2) & 3 {
        0 => full,
        1 => (full.0.max(0), 99),
        2 => (full.0.max(-1024).max(full.0), full.1.min(3071)),
        _ => (full.0 + 1, full.1 - 1),
    };

    // 1. Decoding arbitrary bytes.
    let decoded = codec::decode(rest, width, range, MAX_SAMPLES);
    if let Ok(d) = &decoded {
        assert!(
            d.len() <= MAX_SAMPLES,
            "decode returned {} samples",
            d.len()
        );
        assert!(
            d.iter().all(|v| (range.0..=range.1).contains(v)),
            "decoded value outside {range:?}"
        );
    }

    // 2. Walking the same stream run by run: it must agree with `decode`.
    if let Ok((first, mut runs)) = Runs::new(rest, width, range) {
        let mut total = first.is_some() as usize;
        let mut ok = true;
        // Every run consumes at least one byte, so this ends.
        loop {
            match runs.next_run() {
                Ok(Some(run)) => {
                    let len = match run {
                        Run::Poly { start, end, len } => {
                            assert!(
                                (range.0..=range.1).contains(&start)
                                    && (range.0..=range.1).contains(&end)
                            );
                            len
                        }
                        Run::List { bytes, len } => {
                            assert_eq!(bytes.len(), len as usize * width.bytes());
                            len
                        }
                    };
                    assert!((1..=codec::MAX_RUN as u32).contains(&len));
                    total += len as usize;
                }
                Ok(None) => break,
                Err(_) => {
                    ok = false;
                    break;
                }
            }
        }
        match &decoded {
            Ok(d) => assert!(
                ok && d.len() == total,
                "decode gave {} samples, Runs {total} (ok {ok})",
                d.len()
            ),
            Err(_) => assert!(
                !ok || total > MAX_SAMPLES,
                "Runs accepted what decode refused"
            ),
        }
    } else {
        assert!(decoded.is_err(), "decode accepted what Runs::new refused");
    }

    // 3. Round trip: encode samples derived from the bytes (a start value, then small deltas so
    //    that POLY runs happen), decode, and check every sample is within the threshold.
    let threshold = (sel >> 5) as u32;
    let encoder = if sel & 0x10 != 0 {
        Encoder::Knots
    } else {
        Encoder::Greedy
    };
    let scale = if width == Width::U8 {
        1
    } else {
        1 + (sel as i32 >> 5) * 37
    };
    let mut samples = Vec::with_capacity(rest.len());
    let mut cur = match rest.first() {
        Some(&b) => (b as i32 * (full.1 - full.0) / 255 + full.0).clamp(full.0, full.1),
        None => return,
    };
    samples.push(cur);
    for &b in &rest[1..] {
        cur = (cur + (b as i8) as i32 * scale).clamp(full.0, full.1);
        samples.push(cur);
    }
    let mut enc = Vec::new();
    codec::encode(&samples, threshold, width, encoder, &mut enc);
    let back = codec::decode(&enc, width, full, samples.len())
        .unwrap_or_else(|e| panic!("round trip: decode of the encoder's output failed: {e}"));
    assert_eq!(back.len(), samples.len(), "round trip: sample count");
    for (i, (a, b)) in samples.iter().zip(&back).enumerate() {
        assert!(
            (a - b).unsigned_abs() <= threshold,
            "round trip ({width:?}, {encoder:?}, t={threshold}): sample {i} was {a}, decoded {b}"
        );
    }
}

// ---------------------------------------------------------------------------------------------
// Transfer functions

/// Small LUT contexts a transfer function is rasterised over: a u8 domain, a CT-like i16 domain
/// and a quantised float domain, each with and without opacity correction.
fn lut_contexts() -> [LutContext; 4] {
    [
        LutContext {
            domain: Domain::identity(0, 255),
            value_range: (0.0, 255.0),
            hu_offset: 0.0,
            step_ratio: 1.0,
        },
        LutContext {
            domain: Domain::identity(-1024, 3071),
            value_range: (-1024.0, 3071.0),
            hu_offset: 0.0,
            step_ratio: 0.5,
        },
        LutContext {
            domain: Domain {
                min: 0,
                max: 4095,
                scale: 4095.0 / 2.0,
                offset: 2047.5,
            },
            value_range: (-1.0, 1.0),
            hu_offset: 1024.0,
            step_ratio: 2.0,
        },
        LutContext {
            domain: Domain::identity(7, 7),
            value_range: (7.0, 7.0),
            hu_offset: 0.0,
            step_ratio: 0.0,
        },
    ]
}

/// Everything a parsed transfer function must survive.
fn exercise_tf(tf: &TransferFunction) {
    tf.validate()
        .unwrap_or_else(|e| panic!("a parsed transfer function does not validate: {e}"));
    for ctx in &lut_contexts() {
        let lut = Lut::new(tf, ctx);
        assert_eq!(lut.entries.len(), ctx.domain.len());
        let _ = lut.visible_prefix();
        let _ = lut.get(ctx.domain.min);
        let _ = lut.get(ctx.domain.max);
    }
    let _ = tf.eval(0.0);
    let _ = tf.eval(f64::NAN);
    // What we write we must read back.
    let json = tf.to_json();
    let back = TransferFunction::from_json(&json)
        .unwrap_or_else(|e| panic!("to_json output does not parse back: {e}\n{json}"));
    assert!(
        same_tf(&back, tf),
        "to_json/from_json round trip changed the transfer function:\n{tf:?}\n{back:?}"
    );
}

/// How far (relative) a number may move through `to_json`/`from_json`: not at all. serde_json
/// without its `float_roundtrip` feature parses some shortest-form f64s a few ULPs off (found by
/// `slicer_presets` and `paraview_json`: 4.888888888888089e46 came back as ...088e46); the
/// workspace enables that feature, so the round trip is exact.
pub const ROUNDTRIP_REL_TOL: f64 = 0.0;

fn close(a: f64, b: f64) -> bool {
    a == b || (a - b).abs() <= ROUNDTRIP_REL_TOL * a.abs().max(b.abs())
}

fn same_tf(a: &TransferFunction, b: &TransferFunction) -> bool {
    let pts =
        |x: &[f64], y: &[f64]| x.len() == y.len() && x.iter().zip(y).all(|(p, q)| close(*p, *q));
    a.name == b.name
        && a.units == b.units
        && a.shading == b.shading
        && pts(a.opacity.as_flattened(), b.opacity.as_flattened())
        && pts(a.color.as_flattened(), b.color.as_flattened())
}

pub fn tf_json(data: &[u8]) {
    let Ok(s) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(tf) = TransferFunction::from_json(s) {
        exercise_tf(&tf);
    }
}

pub fn slicer_presets(data: &[u8]) {
    let Ok(s) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(tfs) = runcast::tfimport::from_slicer_presets(s) {
        assert!(tfs.len() <= runcast::tfimport::MAX_PRESETS);
        tfs.iter().for_each(exercise_tf);
    }
}

pub fn paraview_json(data: &[u8]) {
    let Ok(s) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(tfs) = runcast::tfimport::from_paraview_json(s) {
        assert!(tfs.len() <= runcast::tfimport::MAX_PRESETS);
        tfs.iter().for_each(exercise_tf);
    }
}

// ---------------------------------------------------------------------------------------------
// Volume readers

/// A scratch directory for this thread (tests replay inputs on several threads), created
/// once and reused for every input. It is removed when its thread ends: a test's thread does;
/// a fuzzing process exits without, and leaves its one directory.
fn scratch() -> PathBuf {
    thread_local! {
        static DIR: tempfile::TempDir = tempfile::Builder::new()
            .prefix("runcast-fuzz-")
            .tempdir()
            .expect("creating the fuzz scratch directory");
    }
    DIR.with(|d| d.path().to_path_buf())
}

/// Opens `path` the way the CLI does, with the fuzzing voxel limit, and checks what comes back.
fn open_and_check(path: &Path) {
    let opts = ReadOptions {
        max_voxels: MAX_VOXELS,
        ..Default::default()
    };
    let Ok(vol) = runcast::io::open(path.to_str().expect("scratch paths are UTF-8"), &opts) else {
        return;
    };
    let n = vol.voxel_count();
    assert!(
        n as u64 <= MAX_VOXELS,
        "reader returned {n} voxels, over the limit of {MAX_VOXELS}"
    );
    assert_eq!(n, vol.dims().iter().product::<usize>());
    assert_eq!(vol.scalars().len(), n);
    let (lo, hi) = vol.value_range();
    // Negated so that a NaN bound fails too.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    let ordered = !(lo > hi);
    assert!(ordered, "value range {lo}..{hi}");
    let d = vol.domain();
    assert!(d.min <= d.max);
    // A LUT over the domain: bounded in size (at most 65536 entries) and must not panic.
    assert!(d.len() <= 1 << 17, "domain of {} values", d.len());
    let tf = TransferFunction {
        name: String::new(),
        units: runcast::transfer::Units::Relative,
        opacity: vec![[0.0, 0.0], [1.0, 1.0]],
        color: vec![],
        shading: None,
    };
    let _ = Lut::new(&tf, &LutContext::new(&vol, 1.0));
    let _ = vol.histogram(16);
}

/// Writes the input to `name` in the scratch directory (the same path every time) and opens it.
fn open_as(name: &str, data: &[u8]) {
    let p = scratch().join(name);
    std::fs::write(&p, data).expect("writing the fuzz input");
    open_and_check(&p);
}

pub fn nrrd(data: &[u8]) {
    open_as("in.nrrd", data);
}

pub fn metaimage(data: &[u8]) {
    open_as("in.mha", data);
}

/// `.nii.gz` when the input is gzip, `.nii` otherwise.
pub fn nifti(data: &[u8]) {
    open_as(
        if data.starts_with(&[0x1f, 0x8b]) {
            "in.nii.gz"
        } else {
            "in.nii"
        },
        data,
    );
}

pub fn vti(data: &[u8]) {
    open_as("in.vti", data);
}

/// Input layout: byte 0 picks the type named in the file name, bytes 1..=6 three u16 (LE) dims
/// (so 4x4x4 and such are easy to hit, and so are zero and oversize ones), the rest is the file.
/// The file is `vol_XxYxZ_TYPE.raw`; the previous input's file is removed first.
pub fn raw(data: &[u8]) {
    if data.len() < 7 {
        return;
    }
    const TYPES: &[&str] = &[
        "uint8", "uint16", "int16", "float32", "uchar", "short", "float64", "u8",
    ];
    let ty = TYPES[data[0] as usize % TYPES.len()];
    let dim = |i: usize| u16::from_le_bytes([data[1 + 2 * i], data[2 + 2 * i]]) as u64;
    // The top bit of byte 0 multiplies the dims by 2^16, for overflowing products.
    let big = if data[0] & 0x80 != 0 { 1u64 << 16 } else { 1 };
    let name = format!("vol_{}x{}x{}_{ty}.raw", dim(0) * big, dim(1) * big, dim(2));
    let dir = scratch().join("raw");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("creating the raw scratch directory");
    let p = dir.join(name);
    std::fs::write(&p, &data[7..]).expect("writing the fuzz input");
    open_and_check(&p);
}

/// A folder holding one `.dcm` file, opened as a folder.
pub fn dicom(data: &[u8]) {
    let dir = scratch().join("dicom");
    std::fs::create_dir_all(&dir).expect("creating the DICOM scratch directory");
    std::fs::write(dir.join("slice.dcm"), data).expect("writing the fuzz input");
    open_and_check(&dir);
}

// ---------------------------------------------------------------------------------------------
// The editor's WebSocket

/// The largest image side the target's server allows.
const WS_MAX_SIDE: u32 = 2048;

/// `protocol::parse` of the bytes as one text message (a hostile page's). A message that parses
/// is one the worker can act on: its settings validate again and give build and frame settings,
/// its camera a view of a unit volume, its TF a LUT.
pub fn ws_message(data: &[u8]) {
    use runcast_server::protocol::{ClientMsg, parse};
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(msg) = parse(text, WS_MAX_SIDE) else {
        return;
    };
    match msg {
        ClientMsg::Tf { tf, .. } | ClientMsg::Tf2 { tf, .. } => exercise_tf(&tf),
        ClientMsg::Settings { settings, .. } => {
            settings
                .validate(WS_MAX_SIDE)
                .expect("parsed settings validate again");
            let _ = settings.build(1 << 30);
            let _ = settings.frame(None);
        }
        ClientMsg::Camera { camera, .. } => {
            camera.validate().expect("a parsed camera validates again");
            let _ = camera.view([1.0; 3]);
        }
        _ => {}
    }
}
