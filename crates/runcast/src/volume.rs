//! Volumes as read, and the integer transfer-function domain their samples are quantised to.

use crate::error::{Error, Result};

/// Default cap on the number of voxels a reader will allocate (about 2 GiB of f32).
pub const DEFAULT_MAX_VOXELS: u64 = 1 << 29;

/// The scalar type a volume was stored with. Samples keep it: a CT in HU stays in HU.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ScalarType {
    U8,
    U16,
    I16,
    F32,
}

impl ScalarType {
    pub fn size(self) -> usize {
        match self {
            ScalarType::U8 => 1,
            ScalarType::U16 | ScalarType::I16 => 2,
            ScalarType::F32 => 4,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            ScalarType::U8 => "uint8",
            ScalarType::U16 => "uint16",
            ScalarType::I16 => "int16",
            ScalarType::F32 => "float32",
        }
    }
    /// Parses the names used by raw file names, NRRD, MetaImage and the CLI.
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s.trim().to_ascii_lowercase().as_str() {
            "uint8" | "u8" | "uchar" | "unsigned char" | "uint8_t" | "met_uchar" => ScalarType::U8,
            "uint16" | "u16" | "ushort" | "unsigned short" | "uint16_t" | "unsigned short int"
            | "met_ushort" => ScalarType::U16,
            "int16" | "i16" | "short" | "signed short" | "int16_t" | "short int"
            | "signed short int" | "met_short" => ScalarType::I16,
            "float32" | "f32" | "float" | "met_float" => ScalarType::F32,
            _ => return None,
        })
    }
}

/// Voxel values in their stored type, x fastest, then y, then z.
#[derive(Clone, Debug)]
pub enum Scalars {
    U8(Vec<u8>),
    U16(Vec<u16>),
    I16(Vec<i16>),
    F32(Vec<f32>),
}

impl Scalars {
    pub fn len(&self) -> usize {
        match self {
            Scalars::U8(v) => v.len(),
            Scalars::U16(v) => v.len(),
            Scalars::I16(v) => v.len(),
            Scalars::F32(v) => v.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn scalar_type(&self) -> ScalarType {
        match self {
            Scalars::U8(_) => ScalarType::U8,
            Scalars::U16(_) => ScalarType::U16,
            Scalars::I16(_) => ScalarType::I16,
            Scalars::F32(_) => ScalarType::F32,
        }
    }

    /// Decodes little- or big-endian bytes of the given type. `bytes` must hold exactly `n`
    /// values; callers check sizes first so that the message can name the file.
    pub fn from_bytes(ty: ScalarType, bytes: &[u8], big_endian: bool) -> Result<Self> {
        if !bytes.len().is_multiple_of(ty.size()) {
            return Err(Error::format(format!(
                "{} bytes is not a whole number of {} values",
                bytes.len(),
                ty.name()
            )));
        }
        Ok(match ty {
            ScalarType::U8 => Scalars::U8(bytes.to_vec()),
            ScalarType::U16 => Scalars::U16(
                bytes
                    .chunks_exact(2)
                    .map(|c| {
                        let b = [c[0], c[1]];
                        if big_endian {
                            u16::from_be_bytes(b)
                        } else {
                            u16::from_le_bytes(b)
                        }
                    })
                    .collect(),
            ),
            ScalarType::I16 => Scalars::I16(
                bytes
                    .chunks_exact(2)
                    .map(|c| {
                        let b = [c[0], c[1]];
                        if big_endian {
                            i16::from_be_bytes(b)
                        } else {
                            i16::from_le_bytes(b)
                        }
                    })
                    .collect(),
            ),
            ScalarType::F32 => Scalars::F32(
                bytes
                    .chunks_exact(4)
                    .map(|c| {
                        let b = [c[0], c[1], c[2], c[3]];
                        if big_endian {
                            f32::from_be_bytes(b)
                        } else {
                            f32::from_le_bytes(b)
                        }
                    })
                    .collect(),
            ),
        })
    }
}

/// Maps data values to the integer transfer-function domain `min..=max`.
///
/// Integer data maps to itself (u8 0..255, u16/i16 native values), float data to 0..4095 over
/// its value range. A transfer function written in data units is rasterised over this domain.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Domain {
    pub min: i32,
    pub max: i32,
    /// domain = data * scale + offset
    pub scale: f64,
    pub offset: f64,
}

impl Domain {
    pub const FLOAT_LEVELS: i32 = 4096;

    pub fn identity(min: i32, max: i32) -> Self {
        Domain {
            min,
            max: max.max(min),
            scale: 1.0,
            offset: 0.0,
        }
    }
    /// Number of distinct integer values.
    pub fn len(&self) -> usize {
        (self.max - self.min) as usize + 1
    }
    pub fn is_empty(&self) -> bool {
        false
    }
    pub fn to_data(&self, q: f64) -> f64 {
        if self.scale == 0.0 {
            -self.offset
        } else {
            (q - self.offset) / self.scale
        }
    }
    pub fn from_data(&self, v: f64) -> f64 {
        v * self.scale + self.offset
    }
    /// Quantises an interpolated domain-space value to the nearest domain integer.
    #[inline(always)]
    pub fn quantise(&self, v: f32) -> i32 {
        // floor(v + 0.5) by a truncating cast: without SSE4.1, `f32::floor` is a libm call
        // per sample. The cast saturates (NaN gives 0) as `floor() as i32` does.
        let t = v + 0.5;
        let i = t as i32;
        let q = if (i as f32) > t {
            i.saturating_sub(1)
        } else {
            i
        };
        q.clamp(self.min, self.max)
    }
    /// Values are 16-bit in the run codec when the domain does not fit in 0..=255.
    pub fn is_wide(&self) -> bool {
        self.min < 0 || self.max > 255
    }
}

/// A regular 3D grid of scalars with voxel spacing; world coordinates are index × spacing.
#[derive(Clone, Debug)]
pub struct Volume {
    dims: [usize; 3],
    spacing: [f32; 3],
    scalars: Scalars,
    range: (f64, f64),
    domain: Domain,
    /// Free-form facts a reader found (origin, orientation, modality, ...), for `runcast info`.
    pub metadata: Vec<(String, String)>,
    /// True where the reader knows the values are Hounsfield units.
    pub hounsfield: bool,
    /// True where the format stores scaled real-world values (NIfTI): a CT there is in HU,
    /// never in unsigned CT numbers, whatever its range.
    pub real_world: bool,
    /// The files it was read from: the file or folder named, and the data files or slices
    /// that names. An output must not be written over any of them.
    sources: Vec<std::path::PathBuf>,
    /// Value range per block, built on first use (empty-space skipping).
    blocks: std::sync::OnceLock<Blocks>,
}

/// Domain-value range of every block of `Blocks::SIZE`³ cells: block (i, j, k) covers voxels
/// `SIZE·i ..= SIZE·(i + 1)` on each axis, every voxel a trilinear sample inside it can touch.
#[derive(Clone, Debug)]
pub struct Blocks {
    pub counts: [usize; 3],
    /// (min, max) in domain units, x fastest.
    pub ranges: Vec<(i32, i32)>,
}

impl Blocks {
    pub const SIZE: usize = 8;

    fn build(vol: &Volume) -> Self {
        use rayon::prelude::*;
        let d = vol.dims;
        let counts: [usize; 3] =
            std::array::from_fn(|a| d[a].saturating_sub(1).div_ceil(Self::SIZE).max(1));
        let dom = vol.domain;
        let ranges = (0..counts[0] * counts[1] * counts[2])
            .into_par_iter()
            .map(|b| {
                let bi = [
                    b % counts[0],
                    (b / counts[0]) % counts[1],
                    b / (counts[0] * counts[1]),
                ];
                let lo: [usize; 3] = std::array::from_fn(|a| bi[a] * Self::SIZE);
                let hi: [usize; 3] = std::array::from_fn(|a| (lo[a] + Self::SIZE).min(d[a] - 1));
                let (mut mn, mut mx) = (f64::INFINITY, f64::NEG_INFINITY);
                for z in lo[2]..=hi[2] {
                    for y in lo[1]..=hi[1] {
                        let row = (z * d[1] + y) * d[0];
                        for x in lo[0]..=hi[0] {
                            let v = match &vol.scalars {
                                Scalars::U8(v) => v[row + x] as f64,
                                Scalars::U16(v) => v[row + x] as f64,
                                Scalars::I16(v) => v[row + x] as f64,
                                Scalars::F32(v) => dom.from_data(v[row + x] as f64),
                            };
                            mn = mn.min(v);
                            mx = mx.max(v);
                        }
                    }
                }
                // Quantisation rounds; widen by one so no sample can fall outside.
                (
                    (mn.floor() as i32 - 1).max(dom.min),
                    (mx.ceil() as i32 + 1).min(dom.max),
                )
            })
            .collect();
        Blocks { counts, ranges }
    }

    /// Block index of an index-space position (clamped into the grid).
    #[inline(always)]
    pub fn index(&self, p: [f32; 3]) -> usize {
        let c = |a: usize| ((p[a].max(0.0) as usize) / Self::SIZE).min(self.counts[a] - 1);
        c(0) + self.counts[0] * (c(1) + self.counts[1] * c(2))
    }
}

impl Volume {
    /// Builds a volume, checking that the dimensions, spacing and data agree. Float data must be
    /// finite: NaN or infinity would poison every ray that meets it.
    pub fn new(dims: [usize; 3], spacing: [f32; 3], scalars: Scalars) -> Result<Self> {
        if dims.contains(&0) {
            return Err(Error::format(format!(
                "dimensions {}x{}x{} contain a zero",
                dims[0], dims[1], dims[2]
            )));
        }
        let n = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        if n != Some(scalars.len()) {
            return Err(Error::format(format!(
                "dimensions {}x{}x{} need {} voxels but the data has {}",
                dims[0],
                dims[1],
                dims[2],
                dims.iter().map(|&d| d as u128).product::<u128>(),
                scalars.len()
            )));
        }
        check_spacing(dims, spacing)?;
        let range = value_range(&scalars)?;
        let domain = match scalars {
            Scalars::F32(_) => {
                let (lo, hi) = range;
                // A constant volume keeps its value at domain 0 (and to_data gives it back).
                let scale = if hi > lo {
                    (Domain::FLOAT_LEVELS - 1) as f64 / (hi - lo)
                } else {
                    1.0
                };
                Domain {
                    min: 0,
                    max: Domain::FLOAT_LEVELS - 1,
                    scale,
                    offset: -lo * scale,
                }
            }
            _ => Domain::identity(range.0 as i32, range.1 as i32),
        };
        Ok(Volume {
            dims,
            spacing,
            scalars,
            range,
            domain,
            metadata: Vec::new(),
            hounsfield: false,
            real_world: false,
            sources: Vec::new(),
            blocks: std::sync::OnceLock::new(),
        })
    }

    /// Per-block value ranges, computed once per volume.
    pub fn blocks(&self) -> &Blocks {
        if let Some(b) = self.blocks.get() {
            return b;
        }
        // Built outside the lock: the build runs on rayon, and a pool thread waiting in it
        // steals other jobs, which may ask for the blocks too and would wait on a lock held
        // by their own thread (twenty pages opening at once deadlocked so). Two threads that
        // race build them twice; one result is kept.
        let built = Blocks::build(self);
        self.blocks.get_or_init(|| built)
    }

    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }
    pub fn spacing(&self) -> [f32; 3] {
        self.spacing
    }
    pub fn scalars(&self) -> &Scalars {
        &self.scalars
    }
    pub fn scalar_type(&self) -> ScalarType {
        self.scalars.scalar_type()
    }
    pub fn voxel_count(&self) -> usize {
        self.scalars.len()
    }
    /// Smallest and largest stored value, in data units.
    pub fn value_range(&self) -> (f64, f64) {
        self.range
    }
    pub fn domain(&self) -> Domain {
        self.domain
    }
    /// Physical extent, (dims − 1) × spacing: the box samples are taken in.
    pub fn extent(&self) -> [f32; 3] {
        std::array::from_fn(|i| (self.dims[i].max(2) - 1) as f32 * self.spacing[i])
    }
    /// The same volume with another voxel spacing (no copy of the data); what the reader
    /// found stays.
    pub fn with_spacing(mut self, spacing: [f32; 3]) -> Result<Self> {
        check_spacing(self.dims, spacing)?;
        self.spacing = spacing;
        // Block ranges are in voxels and do not depend on the spacing.
        Ok(self)
    }

    /// The files the volume was read from (none for a phantom).
    pub fn sources(&self) -> &[std::path::PathBuf] {
        &self.sources
    }

    /// Records that the volume was read from `path` too.
    pub fn with_source(mut self, path: impl Into<std::path::PathBuf>) -> Self {
        self.sources.push(path.into());
        self
    }

    pub fn with_metadata(mut self, key: &str, value: impl Into<String>) -> Self {
        self.metadata.push((key.to_string(), value.into()));
        self
    }

    /// In HU, or values spanning more than 8 bits and not marked as MR: unsigned CT numbers,
    /// or HU with air in them where the format stores real-world values or floats (an MRI in
    /// NIfTI has no modality to tell it apart, nor a simulation, and neither has values far
    /// below zero).
    pub fn looks_like_ct(&self) -> bool {
        let real = self.real_world || self.scalar_type() == ScalarType::F32;
        self.hounsfield
            || (!self.is_mr()
                && self.scalar_type() != ScalarType::U8
                && self.range.1 > 1500.0
                && (!real || self.range.0 < -500.0))
    }

    /// Whether the reader found the volume marked as MR (DICOM's or MetaImage's modality).
    pub fn is_mr(&self) -> bool {
        self.metadata
            .iter()
            .any(|(k, v)| k == "modality" && matches!(v.as_str(), "MR" | "MET_MOD_MR"))
    }

    /// Offset to add to Hounsfield units to get this volume's values: 0 for volumes in HU,
    /// 1024 for unsigned CT numbers (the usual stored form, as in the UNC/Stanford head).
    pub fn hu_offset(&self) -> f64 {
        if self.hounsfield
            || self.real_world
            || self.range.0 < 0.0
            || self.scalar_type() == ScalarType::F32
        {
            0.0
        } else {
            1024.0
        }
    }

    /// Histogram of the domain values over `domain.min..=domain.max` in at most `bins` bins,
    /// each holding the same whole number of domain values (bins of unequal counts of values
    /// would show as a comb); the last bin may reach past the maximum.
    pub fn histogram(&self, bins: usize) -> Histogram {
        let d = self.domain;
        let per = (d.len() as u64)
            .div_ceil(bins.clamp(1, 1 << 16) as u64)
            .max(1);
        let bins = (d.len() as u64).div_ceil(per) as usize;
        let width = per as f64;
        let mut counts = vec![0u64; bins];
        let mut add = |q: f64| {
            let b = ((q - d.min as f64) / width) as usize;
            counts[b.min(bins - 1)] += 1;
        };
        match &self.scalars {
            Scalars::U8(v) => {
                // Counting per value first keeps this linear and branch-free on the big loop.
                let mut c = [0u64; 256];
                v.iter().for_each(|&x| c[x as usize] += 1);
                for (x, &n) in c.iter().enumerate() {
                    if n > 0 {
                        let b = (((x as f64) - d.min as f64) / width) as usize;
                        counts[b.min(bins - 1)] += n;
                    }
                }
            }
            Scalars::U16(v) => v.iter().for_each(|&x| add(x as f64)),
            Scalars::I16(v) => v.iter().for_each(|&x| add(x as f64)),
            Scalars::F32(v) => v.iter().for_each(|&x| add(d.from_data(x as f64))),
        }
        Histogram {
            data_min: d.to_data(d.min as f64),
            data_max: d.to_data(d.min as f64 + (bins as u64 * per) as f64),
            counts,
        }
    }
}

/// Counts of voxels per value bin, with the data-unit range the bins cover.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Histogram {
    pub data_min: f64,
    pub data_max: f64,
    pub counts: Vec<u64>,
}

fn check_spacing(dims: [usize; 3], spacing: [f32; 3]) -> Result<()> {
    // Subnormal spacings have no finite inverse, and the camera's distances (a few times the
    // box's diagonal) must stay finite in f32.
    if spacing
        .iter()
        .any(|s| !s.is_finite() || *s < f32::MIN_POSITIVE)
    {
        return Err(Error::format(format!(
            "spacing {spacing:?} must be positive and finite (at least {:e})",
            f32::MIN_POSITIVE
        )));
    }
    let diagonal = (0..3)
        .map(|i| ((dims[i].max(2) - 1) as f64 * spacing[i] as f64).powi(2))
        .sum::<f64>()
        .sqrt();
    if diagonal * 16.0 > f32::MAX as f64 {
        return Err(Error::format(format!(
            "spacing {spacing:?} makes the volume {diagonal:e} across, too large to place a \
             camera around in single precision"
        )));
    }
    Ok(())
}

fn value_range(s: &Scalars) -> Result<(f64, f64)> {
    fn mm<T: Copy + PartialOrd + Into<f64>>(v: &[T]) -> (f64, f64) {
        let mut lo = v[0];
        let mut hi = v[0];
        for &x in v {
            if x < lo {
                lo = x;
            }
            if x > hi {
                hi = x;
            }
        }
        (lo.into(), hi.into())
    }
    if s.is_empty() {
        return Err(Error::format("volume has no voxels"));
    }
    Ok(match s {
        Scalars::U8(v) => mm(v),
        Scalars::U16(v) => mm(v),
        Scalars::I16(v) => mm(v),
        Scalars::F32(v) => {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(Error::format(format!(
                    "float data has a non-finite value ({}) at voxel {}",
                    v[i], i
                )));
            }
            mm(v)
        }
    })
}

/// Checks a voxel count against a limit before anything is allocated.
pub fn check_voxels(dims: [u64; 3], limit: u64) -> Result<usize> {
    if dims.contains(&0) {
        return Err(Error::format(format!(
            "dimensions {}x{}x{} contain a zero",
            dims[0], dims[1], dims[2]
        )));
    }
    // Three u64s overflow even a u128: saturate, which is over any limit.
    let n = dims
        .iter()
        .try_fold(1u128, |a, &d| a.checked_mul(d as u128))
        .unwrap_or(u128::MAX);
    if n > limit as u128 {
        return Err(Error::TooLarge { voxels: n, limit });
    }
    Ok(n as usize)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pages each ask a shared pool of two threads for a fresh volume's blocks at once, as a
    /// server's pages do. With the blocks built inside the cell's lock, the thread building
    /// them took another page's job while it waited for its own part of the build and blocked
    /// on the lock it held.
    #[test]
    fn blocks_asked_for_by_many_threads_on_one_pool_do_not_deadlock() {
        use std::sync::{Arc, Barrier};
        let pool = Arc::new(
            rayon::ThreadPoolBuilder::new()
                .num_threads(2)
                .build()
                .unwrap(),
        );
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for round in 0..20 {
                let n = 96;
                let data = (0..n * n * n).map(|i| ((i + round) % 251) as u8).collect();
                let vol = Arc::new(Volume::new([n; 3], [1.0; 3], Scalars::U8(data)).unwrap());
                let go = Arc::new(Barrier::new(8));
                let pages: Vec<_> = (0..8)
                    .map(|_| {
                        let (pool, vol, go) = (pool.clone(), vol.clone(), go.clone());
                        std::thread::spawn(move || {
                            go.wait();
                            pool.install(|| vol.blocks().ranges.len())
                        })
                    })
                    .collect();
                for p in pages {
                    assert_eq!(p.join().unwrap(), 12 * 12 * 12);
                }
            }
            let _ = tx.send(());
        });
        rx.recv_timeout(std::time::Duration::from_secs(60))
            .expect("asking for blocks from many threads on one pool deadlocked");
    }

    #[test]
    fn voxel_counts_that_overflow_are_over_any_limit() {
        let d = 1u64 << 63;
        assert!(matches!(
            check_voxels([d, d, 4], u64::MAX),
            Err(Error::TooLarge { .. })
        ));
        assert_eq!(check_voxels([2, 3, 4], 24).unwrap(), 24);
    }

    #[test]
    fn quantise_rounds_like_floor() {
        let d = Domain::identity(i32::MIN, i32::MAX);
        let mut vals = vec![
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            3e9,
            -3e9,
            -0.5,
            0.5,
        ];
        vals.extend((-4000..4000).map(|k| k as f32 * 0.25 + 0.001 * (k % 7) as f32));
        for v in vals {
            assert_eq!(d.quantise(v), ((v + 0.5).floor() as i32), "{v}");
        }
    }

    #[test]
    fn domain_of_types() {
        let v = Volume::new([2, 1, 1], [1.0; 3], Scalars::U8(vec![3, 200])).unwrap();
        assert_eq!((v.domain().min, v.domain().max), (3, 200));
        let v = Volume::new([2, 1, 1], [1.0; 3], Scalars::I16(vec![-1024, 3000])).unwrap();
        assert_eq!((v.domain().min, v.domain().max), (-1024, 3000));
        assert_eq!(v.hu_offset(), 0.0);
        let v = Volume::new([2, 1, 1], [1.0; 3], Scalars::F32(vec![1.5, 1.5])).unwrap();
        assert_eq!(v.domain().from_data(1.5), 0.0);
        assert_eq!(
            (v.domain().to_data(0.0), v.histogram(16).data_min),
            (1.5, 1.5)
        );
        let v = Volume::new([2, 1, 1], [1.0; 3], Scalars::F32(vec![-1.0, 1.0])).unwrap();
        assert_eq!((v.domain().min, v.domain().max), (0, 4095));
        assert!((v.domain().from_data(1.0) - 4095.0).abs() < 1e-9);
        assert!((v.domain().to_data(0.0) + 1.0).abs() < 1e-9);
    }

    #[test]
    fn rejects_bad_shapes() {
        assert!(Volume::new([2, 2, 1], [1.0; 3], Scalars::U8(vec![0; 3])).is_err());
        assert!(Volume::new([0, 2, 1], [1.0; 3], Scalars::U8(vec![])).is_err());
        assert!(Volume::new([1, 1, 1], [0.0, 1.0, 1.0], Scalars::U8(vec![0])).is_err());
        assert!(Volume::new([1, 1, 1], [1.0; 3], Scalars::F32(vec![f32::NAN])).is_err());
        assert!(check_voxels([1 << 20, 1 << 20, 1 << 20], DEFAULT_MAX_VOXELS).is_err());
        // Spacings whose inverse or whose camera distances are not finite in f32 (they drew
        // empty images).
        let v = |s: f32| Volume::new([16, 16, 16], [s; 3], Scalars::U8(vec![0; 4096]));
        let e = v(1e-44).unwrap_err().to_string();
        assert!(e.contains("at least"), "{e}");
        let e = v(2e37).unwrap_err().to_string();
        assert!(e.contains("too large"), "{e}");
        assert!(v(1e-30).is_ok() && v(1e30).is_ok());
        assert!(v(1.0).unwrap().with_spacing([3e37; 3]).is_err());
    }

    #[test]
    fn a_new_spacing_keeps_what_the_reader_found() {
        let mut v = Volume::new([2, 1, 1], [1.0; 3], Scalars::I16(vec![-1024, 40]))
            .unwrap()
            .with_metadata("modality", "CT");
        v.hounsfield = true;
        let v = v.with_spacing([0.5, 0.5, 2.0]).unwrap();
        assert_eq!(v.spacing(), [0.5, 0.5, 2.0]);
        assert!(v.hounsfield && v.metadata[0].1 == "CT");
        assert!(v.with_spacing([1.0, f32::NAN, 1.0]).is_err());
    }

    #[test]
    fn histogram_counts_everything() {
        let v = Volume::new([4, 1, 1], [1.0; 3], Scalars::U16(vec![0, 10, 10, 1000])).unwrap();
        let h = v.histogram(10);
        assert_eq!(h.counts.iter().sum::<u64>(), 4);
        assert_eq!(h.counts[0], 3);
        assert_eq!(h.counts[9], 1);
        // 101 values a bin: the last bin reaches 1010.
        assert_eq!((h.data_min, h.data_max), (0.0, 1010.0));
        let v = Volume::new([2, 1, 1], [1.0; 3], Scalars::U8(vec![3, 200])).unwrap();
        let h = v.histogram(1024);
        assert_eq!((h.counts.len(), h.data_max), (198, 201.0));
    }
}
