//! Memory peaks, with every allocation counted by a replaced allocator: a test binary of its
//! own, as it replaces the process's allocator and needs no other test running.
//!
//! - The exact cache checks its size against the build's memory limit before it is built:
//!   the smallest limit the check accepts bounds the peak while the cache is built and
//!   renders.
//! - The readers read a volume's data straight into its values, never holding the file's
//!   bytes beside them: a volume takes little more than its values at its peak.

use runcast::engine::{Engine, Strategy};
use runcast::runimage::{BuildOptions, RunImage, no_progress};
use runcast::transfer::{TransferFunction, Units};
use runcast::volume::{Scalars, Volume};
use runcast::{Camera, Lut, LutContext, RenderSettings};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering::SeqCst};

struct Counting;

static CURRENT: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call is forwarded to the system allocator unchanged; only sizes are counted.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let now = CURRENT.fetch_add(l.size(), SeqCst) + l.size();
        PEAK.fetch_max(now, SeqCst);
        // SAFETY: the caller's layout is passed on as it is.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        CURRENT.fetch_sub(l.size(), SeqCst);
        // SAFETY: `p` came from `System.alloc` with this layout.
        unsafe { System.dealloc(p, l) }
    }
    /// Counted as if the block were copied (the old and new sizes at once), but left to the
    /// system allocator, which moves large blocks without copying them: resident memory is
    /// then what a program outside this test would take.
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new_size: usize) -> *mut u8 {
        let now = CURRENT.fetch_add(new_size, SeqCst) + new_size;
        PEAK.fetch_max(now, SeqCst);
        CURRENT.fetch_sub(l.size(), SeqCst);
        // SAFETY: `p` came from `System.alloc` with layout `l`, and the caller keeps
        // `realloc`'s contract.
        unsafe { System.realloc(p, l, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// Both tests measure the whole process's memory: one runs at a time.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Noise of `values` distinct values, 8-bit while they fit.
fn noise(dims: [usize; 3], values: u64) -> Volume {
    let mut x = 12345u64;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x % values
    };
    let n = dims.iter().product::<usize>();
    let data = if values <= 256 {
        Scalars::U8((0..n).map(|_| next() as u8).collect())
    } else {
        Scalars::U16((0..n).map(|_| next() as u16).collect())
    };
    Volume::new(dims, [1.0; 3], data).unwrap()
}

fn engine(runs: &RunImage, limit: u64) -> Engine {
    let mut r = runs.clone();
    r.options.max_bytes = limit;
    Engine::new(r)
}

/// Peak bytes allocated by building the exact cache under the smallest limit it accepts and
/// rendering one frame, and that limit's room for the cache. With `filtered`, the TF leaves
/// half the values transparent, and the limit is the smallest under which the frame walks a
/// stream without them (which that frame makes).
fn peak_at_the_limit(
    vol: &Volume,
    side: u32,
    zoom: f32,
    shading: Shading,
    filtered: bool,
) -> (u64, u64) {
    let cam = Camera {
        width: side,
        height: side,
        zoom,
        azimuth: 20.0,
        elevation: 10.0,
        ..Default::default()
    };
    let opts = BuildOptions {
        settings: RenderSettings {
            shading: (shading != Shading::None).then(Default::default),
            ..Default::default()
        },
        shade_threshold: 0.1,
        lazy_shading: shading == Shading::Lazy,
        ..Default::default()
    };
    let runs = RunImage::build(vol, &cam, &opts, &no_progress).unwrap();
    let total = runs.stats.total_bytes();
    let tf = TransferFunction {
        name: String::new(),
        units: Units::Relative,
        opacity: if filtered {
            vec![[0.0, 0.0], [0.5, 0.0], [0.55, 0.05], [1.0, 0.6]]
        } else {
            vec![[0.0, 0.0], [0.2, 0.05], [1.0, 0.6]]
        },
        color: vec![[0.0, 1.0, 0.6, 0.3], [1.0, 1.0, 1.0, 1.0]],
        shading: None,
    };
    let lut = Lut::new(&tf, &LutContext::new(vol, runs.step_ratio));
    let coef = (shading != Shading::None).then(|| {
        let l = runcast::Lighting::default();
        runcast::engine::Coefficients {
            ambient: l.ambient,
            diffuse: l.diffuse,
            specular: l.specular,
        }
    });
    let accepts = |limit: u64| {
        if !filtered {
            return match engine(&runs, limit).prepare(Strategy::Exact) {
                Ok(()) => true,
                Err(e) => {
                    assert!(e.to_string().contains("memory limit"), "{e}");
                    false
                }
            };
        }
        let mut e = engine(&runs, limit);
        e.attach_volume(std::sync::Arc::new(vol.clone()));
        e.render_frame(&lut, Strategy::Exact, coef).is_ok()
            && e.exact_stream().is_some_and(|s| s.filtered)
    };
    // The smallest limit under which the cache may be built (and filtered).
    let (mut lo, mut hi) = (total, total + (8 << 30));
    assert!(accepts(hi), "never accepted");
    while lo + 1 < hi {
        let mid = lo + (hi - lo) / 2;
        if accepts(mid) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    let mut e = engine(&runs, hi);
    e.attach_volume(std::sync::Arc::new(vol.clone()));
    let base = CURRENT.load(SeqCst);
    PEAK.store(base, SeqCst);
    e.render_frame(&lut, Strategy::Exact, coef).unwrap();
    assert_eq!(e.exact_stream().unwrap().filtered, filtered);
    (PEAK.load(SeqCst).saturating_sub(base) as u64, hi - total)
}

#[derive(Clone, Copy, PartialEq)]
enum Shading {
    None,
    Eager,
    Lazy,
}

#[test]
fn exact_cache_peak_stays_within_its_limit() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let phantom = runcast::phantom::from_spec("shepp-logan:96", 1 << 24).unwrap();
    // 16-bit values that grow along x: long POLYs and pairs of them.
    let n = 48usize;
    let ramp = (0..n * n * n)
        .map(|i| ((i % n) * 600 + (i / n) % 7) as u16)
        .collect();
    let phantom16 = Volume::new([n; 3], [1.0; 3], Scalars::U16(ramp)).unwrap();
    let cases = [
        ("smooth phantom", &phantom, 256, 1.0, Shading::None),
        ("shaded phantom", &phantom, 160, 1.0, Shading::Eager),
        ("lazily shaded phantom", &phantom, 160, 1.0, Shading::Lazy),
        (
            "noise, long rays",
            &noise([96, 96, 96], 251),
            256,
            1.2,
            Shading::None,
        ),
        (
            "noise, short rays",
            &noise([256, 3, 256], 251),
            384,
            1.4,
            Shading::None,
        ),
        // A small image of a wide domain: the TF's LUT outweighs the pieces.
        (
            "16-bit noise, small image",
            &noise([32, 32, 32], 60000),
            8,
            1.0,
            Shading::None,
        ),
        ("16-bit smooth phantom", &phantom16, 48, 1.0, Shading::None),
    ];
    let noise_rays = noise([96, 96, 96], 251);
    let filtered = [
        (
            "noise, long rays, filtered",
            &noise_rays,
            256,
            1.2,
            Shading::None,
        ),
        (
            "shaded phantom, filtered",
            &phantom,
            160,
            1.0,
            Shading::Eager,
        ),
        (
            "lazily shaded phantom, filtered",
            &phantom,
            160,
            1.0,
            Shading::Lazy,
        ),
    ];
    let cases = cases.map(|c| (c, false));
    let filtered = filtered.map(|c| (c, true));
    for ((name, vol, side, zoom, shading), filter) in cases.into_iter().chain(filtered) {
        let (peak, room) = peak_at_the_limit(vol, side, zoom, shading, filter);
        eprintln!("{name}: peak {peak} B, limit leaves {room} B");
        assert!(
            peak <= room,
            "{name}: peak {peak} over the {room} bytes allowed"
        );
    }
}

/// Resident kilobytes of this process: now (`VmRSS`) and at its peak (`VmHWM`).
#[cfg(target_os = "linux")]
fn resident_kib() -> (u64, u64) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let field = |name: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
            .unwrap()
    };
    (field("VmRSS:"), field("VmHWM:"))
}

/// A run image is encoded row by row in parallel and its streams end up in one buffer: the
/// build must not hold the rows and that buffer at once, so the memory it takes at its peak is
/// the run image's own and little more. Measured as resident memory (allocated capacity that
/// was never written takes none), whose peak the kernel resets on request.
#[cfg(target_os = "linux")]
#[test]
fn run_image_build_takes_little_more_than_the_run_image() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    if std::fs::write("/proc/self/clear_refs", "5").is_err() {
        eprintln!(
            "SKIP: this kernel does not reset the peak resident size (/proc/self/clear_refs)"
        );
        return;
    }
    let vol = noise([160, 160, 160], 251);
    let cam = |side| Camera {
        width: side,
        height: side,
        azimuth: 20.0,
        elevation: 10.0,
        ..Default::default()
    };
    for shading in [Shading::None, Shading::Eager, Shading::Lazy] {
        let opts = BuildOptions {
            settings: RenderSettings {
                shading: (shading != Shading::None).then(Default::default),
                ..Default::default()
            },
            lazy_shading: shading == Shading::Lazy,
            ..Default::default()
        };
        // Threads and their stacks first, so that they are not counted.
        drop(RunImage::build(&vol, &cam(16), &opts, &no_progress).unwrap());
        std::fs::write("/proc/self/clear_refs", "5").unwrap();
        let (before, _) = resident_kib();
        let runs = RunImage::build(&vol, &cam(768), &opts, &no_progress).unwrap();
        let (_, peak) = resident_kib();
        let grew = (peak.saturating_sub(before)) << 10;
        let size = runs.stats.total_bytes();
        eprintln!(
            "{:?} shading: run image {size} B, the build's peak {grew} B ({:.2}x)",
            shading as u8,
            grew as f64 / size as f64
        );
        // Holding the rows and the buffer at once would be twice the run image. A block of
        // rows (a sixteenth of the image) is held before it is appended, and the allocator's
        // per-thread arenas keep freed row buffers of their own: on a loaded machine, where
        // the rows spread over the threads differently, the eagerly shaded build peaked at
        // 1.17 times (0.95 times when the machine was idle).
        assert!(
            grew <= size + size / 4 + (4 << 20),
            "the build took {grew} B at its peak for a run image of {size} B"
        );
    }
}

/// A float volume of `N`³ voxels in each format that can hold it, raw and compressed: each is
/// read with a peak of little more than its values (the readers once held the file's bytes,
/// and a copy of them, beside the values: 2-3 times as much).
#[test]
fn readers_peak_at_little_more_than_the_values() {
    use std::io::Write;
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    const N: usize = 128;
    let n = N * N * N;
    let floats: Vec<u8> = (0..n)
        .flat_map(|i| ((i % 977) as f32 * 0.25).to_le_bytes())
        .collect();
    let zipped = |gzip: bool| {
        let mut out = Vec::new();
        if gzip {
            let mut e = flate2::write::GzEncoder::new(&mut out, flate2::Compression::fast());
            e.write_all(&floats).unwrap();
            e.finish().unwrap();
        } else {
            let mut e = flate2::write::ZlibEncoder::new(&mut out, flate2::Compression::fast());
            e.write_all(&floats).unwrap();
            e.finish().unwrap();
        }
        out
    };
    let nrrd = |encoding: &str| {
        format!(
            "NRRD0004\ntype: float\ndimension: 3\nsizes: {N} {N} {N}\nendian: little\n\
             encoding: {encoding}\n\n"
        )
        .into_bytes()
    };
    let mha = |compressed: bool| {
        format!(
            "ObjectType = Image\nNDims = 3\nDimSize = {N} {N} {N}\nElementType = MET_FLOAT\n\
             CompressedData = {}\nElementDataFile = LOCAL\n",
            if compressed { "True" } else { "False" }
        )
        .into_bytes()
    };
    let nii = {
        let mut h = vec![0u8; 352];
        let put = |h: &mut Vec<u8>, at: usize, b: &[u8]| h[at..at + b.len()].copy_from_slice(b);
        put(&mut h, 0, &348i32.to_le_bytes());
        for (i, d) in [3i16, N as i16, N as i16, N as i16, 1, 1, 1, 1]
            .iter()
            .enumerate()
        {
            put(&mut h, 40 + 2 * i, &d.to_le_bytes());
        }
        put(&mut h, 70, &16i16.to_le_bytes());
        put(&mut h, 72, &32i16.to_le_bytes());
        for i in 0..8 {
            put(&mut h, 76 + 4 * i, &1f32.to_le_bytes());
        }
        put(&mut h, 108, &352f32.to_le_bytes());
        put(&mut h, 344, b"n+1\0");
        h
    };
    let dir = tempfile::tempdir().unwrap();
    let files = [
        (
            format!("v_{N}x{N}x{N}_float32.raw"),
            Vec::new(),
            floats.clone(),
        ),
        ("v.nrrd".to_string(), nrrd("raw"), floats.clone()),
        ("vz.nrrd".to_string(), nrrd("gzip"), zipped(true)),
        // RAS axes: flipped in x and y, in place.
        (
            "vras.nrrd".to_string(),
            String::from_utf8(nrrd("raw"))
                .unwrap()
                .replace(
                    "encoding",
                    "space: RAS\nspace directions: (1,0,0) (0,1,0) (0,0,1)\nencoding",
                )
                .into_bytes(),
            floats.clone(),
        ),
        // 32-bit integers, narrowed to int16 (with the 32-bit values beside them a moment).
        (
            "vint.nrrd".to_string(),
            String::from_utf8(nrrd("raw"))
                .unwrap()
                .replace("type: float", "type: int")
                .into_bytes(),
            (0..n)
                .flat_map(|i| ((i % 977) as i32).to_le_bytes())
                .collect(),
        ),
        ("v.mha".to_string(), mha(false), floats.clone()),
        ("vz.mha".to_string(), mha(true), zipped(false)),
        ("v.nii".to_string(), nii.clone(), floats.clone()),
        ("vz.nii.gz".to_string(), Vec::new(), {
            let mut out = Vec::new();
            let mut e = flate2::write::GzEncoder::new(&mut out, flate2::Compression::fast());
            e.write_all(&nii).unwrap();
            e.write_all(&floats).unwrap();
            e.finish().unwrap();
            out
        }),
    ];
    drop(nii);
    let vti = format!(
        "<?xml version=\"1.0\"?>\n<VTKFile type=\"ImageData\" version=\"1.0\" \
         byte_order=\"LittleEndian\" header_type=\"UInt64\">\n<ImageData WholeExtent=\"0 {m} 0 \
         {m} 0 {m}\" Origin=\"0 0 0\" Spacing=\"1 1 1\">\n<Piece Extent=\"0 {m} 0 {m} 0 {m}\">\n\
         <PointData Scalars=\"v\"><DataArray type=\"Float32\" Name=\"v\" format=\"appended\" \
         offset=\"0\"/></PointData>\n</Piece>\n</ImageData>\n<AppendedData encoding=\"raw\">_",
        m = N - 1
    );
    let vti = [
        vti.as_bytes(),
        &(n as u64 * 4).to_le_bytes()[..],
        &floats[..],
    ]
    .concat();
    let values = (n * 4) as u64;
    // VTK XML is read whole, as its XML parser needs, and then decoded from the file's bytes:
    // twice the values (it was three times, with a copy of the array between).
    let vti_path = dir.path().join("v.vti");
    std::fs::write(
        &vti_path,
        [&vti[..], b"\n</AppendedData>\n</VTKFile>\n"].concat(),
    )
    .unwrap();
    drop(vti);
    let base = CURRENT.load(SeqCst);
    PEAK.store(base, SeqCst);
    let vol = runcast::io::open(vti_path.to_str().unwrap(), &Default::default()).unwrap();
    let peak = PEAK.load(SeqCst).saturating_sub(base) as u64;
    assert_eq!(vol.scalars().len(), n);
    assert!(
        peak <= 2 * values + values / 50 + (2 << 20),
        "vti: a peak of {:.1} MiB for {:.1} MiB of values",
        peak as f64 / 1048576.0,
        values as f64 / 1048576.0
    );
    drop(vol);
    for (name, head, body) in &files {
        let path = dir.path().join(name);
        std::fs::write(&path, [&head[..], &body[..]].concat()).unwrap();
        let base = CURRENT.load(SeqCst);
        PEAK.store(base, SeqCst);
        let vol = runcast::io::open(path.to_str().unwrap(), &Default::default()).unwrap();
        let peak = PEAK.load(SeqCst).saturating_sub(base) as u64;
        // Voxel 1000 is (104, 7, 0); flipped in x and y it was (23, 120, 0) in the file.
        let at = if name.contains("ras") {
            23 + 120 * N
        } else {
            1000
        };
        match vol.scalars() {
            Scalars::F32(v) => {
                assert_eq!(v.len(), n, "{name}");
                assert_eq!(v[1000], (at % 977) as f32 * 0.25, "{name}");
            }
            Scalars::I16(v) if name.contains("int") => {
                assert_eq!(v.len(), n, "{name}");
                assert_eq!(v[1000], (at % 977) as i16, "{name}");
            }
            _ => panic!("{name}: read as {:?}", vol.scalar_type()),
        }
        // The values, a block of the file and a decompressor's state; 32-bit integers their
        // narrowed copy too.
        let narrowed = if name.contains("int") {
            n as u64 * 2
        } else {
            0
        };
        assert!(
            peak <= values + narrowed + values / 50 + (2 << 20),
            "{name}: a peak of {:.1} MiB for {:.1} MiB of values",
            peak as f64 / 1048576.0,
            values as f64 / 1048576.0
        );
        drop(vol);
    }
}
