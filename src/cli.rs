use anyhow::{Context, Result, bail};
use clap::{Args as ClapArgs, Parser, Subcommand};
use runcast::engine::Strategy;
use runcast::io::{RawSpec, ReadOptions};
use runcast::{
    Camera, DirectRenderer, Lighting, Lut, LutContext, Projection, RenderSettings, ScalarType,
    Volume,
};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser, Debug)]
#[command(
    name = "runcast",
    version,
    about = "Interactive transfer-function design for CPU volume rendering"
)]
pub struct Args {
    #[command(subcommand)]
    pub command: Command,
}

// Parsed once per run: the size of the largest variant does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand, Debug)]
pub enum Command {
    /// Print a volume's dimensions, type, spacing, value range and histogram.
    Info(InfoArgs),
    /// Render a volume to a PNG.
    Render(RenderArgs),
    /// Measure the engine the way the paper's Table 1 does.
    Bench(crate::bench::BenchArgs),
    /// Serve the live transfer-function editor to a browser on this machine (prints its URL;
    /// --open opens it).
    View(ViewArgs),
}

/// A volume and how to read it.
#[derive(ClapArgs, Debug, Clone)]
pub struct VolumeArgs {
    /// A volume file (.nrrd, .nhdr, NAME_XxYxZ_TYPE.raw, ...) or phantom:shepp-logan[:N],
    /// phantom:marschner-lobb[:N].
    pub volume: String,
    #[command(flatten)]
    pub read: ReadArgs,
}

impl VolumeArgs {
    pub fn load(&self) -> Result<Volume> {
        self.read.load(&self.volume)
    }
}

/// How to read a volume: raw layouts, limits, DICOM series.
#[derive(ClapArgs, Debug, Clone)]
pub struct ReadArgs {
    /// Raw files: dimensions X,Y,Z.
    #[arg(long, value_delimiter = ',')]
    pub dims: Option<Vec<u64>>,
    /// Raw files: uint8, uint16, int16 or float32.
    #[arg(long = "type")]
    pub scalar_type: Option<String>,
    /// Voxel spacing X,Y,Z (of a raw file, or replacing the file's own).
    #[arg(value_parser = finite_f32, long, value_delimiter = ',', allow_hyphen_values = true)]
    pub spacing: Option<Vec<f32>>,
    /// Raw files: byte order.
    #[arg(long, value_enum, default_value_t = EndianArg::Little)]
    pub endian: EndianArg,
    /// Raw files: bytes to skip before the data.
    #[arg(long, default_value_t = 0)]
    pub header_bytes: u64,
    /// Refuse volumes with more voxels than this.
    #[arg(long, default_value_t = runcast::volume::DEFAULT_MAX_VOXELS)]
    pub max_voxels: u64,
    /// DICOM folders with several series: which one, from 1 (such a folder read without it
    /// lists them; `runcast info` says which was read as "series: K of N").
    #[arg(long)]
    pub series: Option<usize>,
}

impl ReadArgs {
    /// These options as command-line arguments, those left at their defaults left out.
    pub fn flags(&self) -> Vec<String> {
        let list = |v: &[String]| v.join(",");
        let mut a = Vec::new();
        if let Some(d) = &self.dims {
            a.extend([
                "--dims".into(),
                list(&d.iter().map(u64::to_string).collect::<Vec<_>>()),
            ]);
        }
        if let Some(t) = &self.scalar_type {
            a.extend(["--type".into(), t.clone()]);
        }
        if let Some(sp) = &self.spacing {
            a.extend([
                "--spacing".into(),
                list(&sp.iter().map(f32::to_string).collect::<Vec<_>>()),
            ]);
        }
        if self.endian == EndianArg::Big {
            a.extend(["--endian".into(), "big".into()]);
        }
        if self.header_bytes != 0 {
            a.extend(["--header-bytes".into(), self.header_bytes.to_string()]);
        }
        if self.max_voxels != runcast::volume::DEFAULT_MAX_VOXELS {
            a.extend(["--max-voxels".into(), self.max_voxels.to_string()]);
        }
        if let Some(k) = self.series {
            a.extend(["--series".into(), k.to_string()]);
        }
        a
    }

    /// Whether any option is about one particular volume rather than all of them.
    pub fn names_one_volume(&self) -> bool {
        self.dims.is_some()
            || self.scalar_type.is_some()
            || self.spacing.is_some()
            || self.series.is_some()
            || self.header_bytes != 0
            || self.endian != EndianArg::Little
    }

    pub fn load(&self, name: &str) -> Result<Volume> {
        three("--dims", self.dims.as_deref())?;
        three("--spacing", self.spacing.as_deref())?;
        let raw = match (&self.dims, &self.scalar_type) {
            (Some(d), Some(t)) => {
                let ty = ScalarType::parse(t).with_context(|| {
                    format!("unknown --type '{t}' (uint8, uint16, int16, float32)")
                })?;
                let big_endian = self.endian == EndianArg::Big;
                let spacing = match &self.spacing {
                    Some(s) => [s[0], s[1], s[2]],
                    None => [1.0; 3],
                };
                Some(RawSpec {
                    dims: [d[0], d[1], d[2]],
                    scalar_type: ty,
                    spacing,
                    big_endian,
                    header_bytes: self.header_bytes,
                })
            }
            (None, None) => {
                if self.endian != EndianArg::Little || self.header_bytes != 0 {
                    bail!(
                        "--endian and --header-bytes describe a raw layout: give --dims and --type too"
                    );
                }
                None
            }
            _ => bail!("raw files need both --dims and --type"),
        };
        let start = Instant::now();
        let mut vol = runcast::io::open(
            name,
            &ReadOptions {
                raw,
                max_voxels: self.max_voxels,
                dicom_series: self.series,
            },
        )?;
        if let (Some(s), None) = (&self.spacing, &self.dims) {
            vol = vol.with_spacing([s[0], s[1], s[2]])?;
        }
        log_slow(start, &format!("read {name}"));
        Ok(vol)
    }
}

/// The camera, from flags or a JSON file.
#[derive(ClapArgs, Debug, Clone)]
pub struct CameraArgs {
    /// Image size WxH (or one number for a square), 1..8192 per side; 512x512, or the camera
    /// file's size, when not given.
    #[arg(long)]
    pub size: Option<String>,
    /// Camera JSON file; the camera flags below that are given replace its fields.
    #[arg(long)]
    pub camera: Option<PathBuf>,
    /// Degrees around the up axis (default 0).
    #[arg(value_parser = finite_f32, long, allow_negative_numbers = true)]
    pub azimuth: Option<f32>,
    /// Degrees above the horizontal plane, -89..89 (clamped; default 0).
    #[arg(value_parser = finite_f32, long, allow_negative_numbers = true)]
    pub elevation: Option<f32>,
    /// Magnification, 0.001..1000 (default 1, which fits the volume's bounding sphere).
    #[arg(value_parser = finite_f32, long, allow_negative_numbers = true)]
    pub zoom: Option<f32>,
    /// Perspective projection with this field of view across the image's shorter side,
    /// 0.5..170 degrees.
    #[arg(value_parser = finite_f32, long, allow_negative_numbers = true)]
    pub perspective: Option<f32>,
    /// Up vector X,Y,Z (default 0,0,1; give 0,0,-1 for volumes whose first slice is the top).
    #[arg(value_parser = finite_f32, long, value_delimiter = ',', allow_hyphen_values = true)]
    pub up: Option<Vec<f32>>,
}

/// A number option's value: finite and within f32's range, so that a value too large for it
/// is refused as written instead of becoming infinity in a later message.
pub fn finite_f32(s: &str) -> std::result::Result<f32, String> {
    let wide: f64 = s.trim().parse().map_err(|e| format!("{e}"))?;
    let v = wide as f32;
    if !v.is_finite() {
        Err(format!("{s} is not a finite number within ±3.4e38"))
    } else if v == 0.0 && wide != 0.0 {
        // It would be 0 in every later message and check.
        Err(format!(
            "{s} is too small for single precision, whose smallest is 1.4e-45"
        ))
    } else {
        Ok(v)
    }
}

/// Checks that a comma-separated flag has exactly three values.
pub fn three<T>(flag: &str, v: Option<&[T]>) -> Result<()> {
    match v {
        Some(v) if v.len() != 3 => {
            let twice = if v.len() > 3 && v.len() % 3 == 0 {
                " (was it given more than once?)"
            } else {
                ""
            };
            bail!(
                "{flag} takes three comma-separated values, got {}{twice}",
                v.len()
            )
        }
        _ => Ok(()),
    }
}

pub fn parse_size(s: &str) -> Result<(u32, u32)> {
    let (w, h) = match s.split_once(['x', 'X']) {
        Some((w, h)) => (w, h),
        None => (s, s),
    };
    let w: u32 = w
        .trim()
        .parse()
        .with_context(|| format!("bad image size '{s}' (use WxH)"))?;
    let h: u32 = h
        .trim()
        .parse()
        .with_context(|| format!("bad image size '{s}' (use WxH)"))?;
    Ok((w, h))
}

/// Refuses to write `out` over one of `inputs`, or over an existing file that `ours` does not
/// recognise as what this command writes: a slip in `-o` must not destroy a volume, a TF or
/// the data file a header points to. A missing file, or a path that is not a file, is left to
/// the write to accept or report.
pub fn check_output(
    out: &std::path::Path,
    inputs: &[Option<&str>],
    kind: &str,
    ours: impl Fn(&std::path::Path) -> bool,
) -> Result<()> {
    let Ok(meta) = std::fs::metadata(out) else {
        return Ok(());
    };
    if meta.is_dir() {
        bail!("{} is a folder; give the {kind} a file name", out.display());
    }
    if !meta.is_file() {
        return Ok(());
    }
    let inputs: Vec<&std::path::Path> = inputs.iter().flatten().map(std::path::Path::new).collect();
    check_not_input(out, &inputs, kind)?;
    if meta.len() > 0 && !ours(out) {
        bail!(
            "{} exists and is not a {kind}; not overwriting it (remove it first)",
            out.display()
        );
    }
    Ok(())
}

/// Refuses `out` when it is one of `inputs` (followed through links). Volumes are checked
/// again once read, against the data files and slices their headers name
/// ([`Volume::sources`]).
pub fn check_not_input(
    out: &std::path::Path,
    inputs: &[&std::path::Path],
    kind: &str,
) -> Result<()> {
    let Ok(o) = std::fs::canonicalize(out) else {
        return Ok(());
    };
    for i in inputs {
        if std::fs::canonicalize(i).is_ok_and(|p| p == o) {
            bail!(
                "{} is also an input ({}); write the {kind} to another file",
                out.display(),
                i.display()
            );
        }
    }
    Ok(())
}

/// [`check_not_input`] against the files `vol` was read from.
pub fn check_not_source(out: &std::path::Path, vol: &Volume, kind: &str) -> Result<()> {
    let sources: Vec<&std::path::Path> = vol.sources().iter().map(|p| p.as_path()).collect();
    check_not_input(out, &sources, kind)
}

/// Prints what a reader warned of (a slice left out, a guessed spacing): an image rendered
/// from such a volume may be wrong, and `info` is not the only place to learn why.
pub fn warn_about(vol: &Volume) {
    for (k, v) in &vol.metadata {
        if k == "warning" {
            note!("warning: {v}");
        }
    }
}

/// An error of `what` on the file `name`, named once: the library's own messages begin
/// with the path already.
pub fn doing(what: &str, name: &str, e: impl std::fmt::Display) -> anyhow::Error {
    let m = e.to_string();
    let m = m.strip_prefix(&format!("{name}: ")).unwrap_or(&m);
    let name = if name.is_empty() { "''" } else { name };
    anyhow::anyhow!("{what} {name}: {m}")
}

/// Whether `tf` is transparent over every value of `vol`: its image would show only the
/// background, which is said, not left to look like a failed render.
pub fn hides_everything(tf: &runcast::TransferFunction, vol: &Volume) -> bool {
    Lut::new(tf, &LutContext::new(vol, 1.0))
        .entries
        .iter()
        .all(|e| e[3] <= 0.0)
}

/// Whether `p` starts with the PNG signature.
pub fn is_png(p: &std::path::Path) -> bool {
    use std::io::Read;
    let mut head = [0u8; 8];
    std::fs::File::open(p).is_ok_and(|mut f| f.read_exact(&mut head).is_ok())
        && head == *b"\x89PNG\r\n\x1a\n"
}

/// The largest camera or mode-parameter file read.
const SMALL_FILE: u64 = 1 << 20;

impl CameraArgs {
    pub fn camera(&self) -> Result<Camera> {
        let size = self.size.as_deref().map(parse_size).transpose()?;
        let (width, height) = size.unwrap_or((512, 512));
        three("--up", self.up.as_deref())?;
        let mut cam = match &self.camera {
            Some(p) => {
                let s = runcast::io::read_text(p, SMALL_FILE)
                    .map_err(|e| doing("reading camera", &p.display().to_string(), e))?;
                runcast::io::json_object(&s, "a camera")
                    .map_err(|e| anyhow::anyhow!("camera {}: {e}", p.display()))?
            }
            None => Camera {
                width,
                height,
                ..Camera::default()
            },
        };
        // The flags given, over the file's fields or the defaults.
        if let Some((w, h)) = size {
            (cam.width, cam.height) = (w, h);
        }
        if let Some(fov) = self.perspective {
            (cam.projection, cam.fov) = (Projection::Perspective, fov);
        }
        cam.azimuth = self.azimuth.unwrap_or(cam.azimuth);
        cam.elevation = self.elevation.unwrap_or(cam.elevation);
        if cam.elevation.abs() > 89.0 {
            note!(
                "note: elevation {} is held at {}°: straight along the up axis a view has no \
                 up; to look along that axis, give another --up (the view looks across it)",
                cam.elevation,
                89f32.copysign(cam.elevation)
            );
        }
        cam.zoom = self.zoom.unwrap_or(cam.zoom);
        if let Some(u) = &self.up {
            cam.up = [u[0], u[1], u[2]];
        }
        cam.validate()?;
        Ok(cam)
    }
}

/// Sampling and shading flags.
#[derive(ClapArgs, Debug, Clone)]
pub struct ShadeArgs {
    /// Blinn-Phong shading (headlight unless --light is given). A TF's own shading block sets
    /// the coefficients below, but does not turn shading on.
    #[arg(long)]
    pub shade: bool,
    /// Ambient coefficient, 0..4, with --shade (default: the TF's, else 0.25).
    #[arg(value_parser = finite_f32, long, allow_negative_numbers = true)]
    pub ambient: Option<f32>,
    /// Diffuse coefficient, 0..4, with --shade (default: the TF's, else 0.7).
    #[arg(value_parser = finite_f32, long, allow_negative_numbers = true)]
    pub diffuse: Option<f32>,
    /// Specular coefficient, 0..4, with --shade (default: the TF's, else 0.35).
    #[arg(value_parser = finite_f32, long, allow_negative_numbers = true)]
    pub specular: Option<f32>,
    /// Specular exponent, 0..1000, with --shade (default: the TF's, else 24).
    #[arg(value_parser = finite_f32, long, allow_negative_numbers = true)]
    pub shininess: Option<f32>,
    /// Direction towards the light X,Y,Z in camera space (x right, y up, z towards the
    /// viewer: 0,0,1 is the headlight; 0,0,-1 lights the far side), with --shade.
    #[arg(value_parser = finite_f32, long, value_delimiter = ',', allow_hyphen_values = true)]
    pub light: Option<Vec<f32>>,
    /// Sampling step in world units, 0.05..64 times the smallest spacing (default: one voxel
    /// of the smallest spacing).
    #[arg(value_parser = finite_f32, long, allow_negative_numbers = true)]
    pub step: Option<f32>,
    /// Early ray termination opacity, in (0, 1] (default 0.99). For dvr, merge, intermix and
    /// two-level: the other modes look at every sample.
    #[arg(value_parser = finite_f32, long, allow_negative_numbers = true)]
    pub ert: Option<f32>,
}

impl ShadeArgs {
    pub fn settings(&self, preset: Option<&Lighting>) -> Result<RenderSettings> {
        three("--light", self.light.as_deref())?;
        let given = first_given([
            ("--ambient", self.ambient.is_some()),
            ("--diffuse", self.diffuse.is_some()),
            ("--specular", self.specular.is_some()),
            ("--shininess", self.shininess.is_some()),
            ("--light", self.light.is_some()),
        ]);
        if let Some(flag) = given.filter(|_| !self.shade) {
            bail!("{flag} sets shading, which is off: add --shade (dvr, merge and intermix)");
        }
        let shading = self.shade.then(|| {
            let mut l = preset.cloned().unwrap_or_default();
            if let Some(x) = self.ambient {
                l.ambient = x
            }
            if let Some(x) = self.diffuse {
                l.diffuse = x
            }
            if let Some(x) = self.specular {
                l.specular = x
            }
            if let Some(x) = self.shininess {
                l.shininess = x
            }
            if let Some(v) = &self.light {
                l.light = Some([v[0], v[1], v[2]])
            }
            l
        });
        Ok(RenderSettings {
            step: self.step,
            ert: self.ert.unwrap_or(runcast::compositor::DEFAULT_ERT),
            shading,
        })
    }
}

#[derive(ClapArgs, Debug)]
pub struct InfoArgs {
    #[command(flatten)]
    pub vol: VolumeArgs,
    /// Histogram bins to print, 1..65536: at most this many, each of as many whole values
    /// as it takes for integer data (so fewer where the range does not divide evenly).
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u32).range(1..=65536))]
    pub bins: u32,
}

#[derive(ClapArgs, Debug)]
pub struct RenderArgs {
    #[command(flatten)]
    pub vol: VolumeArgs,
    /// Transfer function: a preset name, grey-ramp, a JSON file, or the JSON itself ('{...}'). Default:
    /// the one `runcast view` starts with for this volume (a preset made for it, skin and bone
    /// on a CT, the MR preset on an MR, else a grey ramp over the values above the
    /// background; `runcast info` names it).
    #[arg(long)]
    pub tf: Option<String>,
    #[command(flatten)]
    pub cam: CameraArgs,
    #[command(flatten)]
    pub shade: ShadeArgs,
    /// Background colour R,G,B in 0..1.
    #[arg(
        value_parser = finite_f32,
        long,
        value_delimiter = ',',
        default_value = "0,0,0",
        allow_hyphen_values = true
    )]
    pub background: Vec<f32>,
    /// A PNG whose alpha is the image's opacity, with no background: where rays pass
    /// through, it lets through what it is laid over.
    #[arg(long, conflicts_with = "background")]
    pub transparent: bool,
    /// Output PNG (`-` writes it to standard output).
    #[arg(short, long)]
    pub output: PathBuf,
    /// How dvr renders: direct (sample the volume; the default here, as one image needs no
    /// run cache), or from a run image of the view: exact (the run strategies' default, which
    /// `view` and `bench` use), table, decode, samples. The other modes take direct or exact.
    #[arg(long, value_enum, default_value_t = StrategyArg::Direct)]
    pub strategy: StrategyArg,
    /// With --strategy table: POLY runs longer than this many times the average length of
    /// their (start, end) pair are split and composited from several entries (the paper's
    /// eq. 12), at least 1 (default 3).
    #[arg(long, value_parser = finite_f32, allow_negative_numbers = true)]
    pub table_ratio: Option<f32>,
    /// Compositing mode: dvr, mip, minip, average, xray, merge, intermix or two-level.
    /// Every mode samples the volume with --strategy direct, or renders from a run image of
    /// the view with --strategy exact. Default dvr.
    #[arg(long)]
    pub mode: Option<String>,
    /// Mode parameters as JSON, inline or a file path, e.g. '{"mode":"mip","attenuated":true}' or
    /// '{"mode":"two-level","levels":[{"min":0,"max":80,"mode":"xray"}]}'; --mode, if given,
    /// must name the same mode.
    #[arg(long)]
    pub mode_params: Option<String>,
    /// Second transfer function for merge and intermix (a preset, a JSON file or JSON text).
    #[arg(long)]
    pub tf2: Option<String>,
    #[command(flatten)]
    pub runs: RunArgs,
}

/// `--endian`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum EndianArg {
    Little,
    Big,
}

/// `--strategy`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum StrategyArg {
    Direct,
    Exact,
    Table,
    Decode,
    Samples,
}

impl StrategyArg {
    /// The engine's strategy; none for the direct ray caster.
    fn cached(self) -> Option<Strategy> {
        match self {
            StrategyArg::Direct => None,
            StrategyArg::Exact => Some(Strategy::Exact),
            StrategyArg::Table => Some(Strategy::Table),
            StrategyArg::Decode => Some(Strategy::Decode),
            StrategyArg::Samples => Some(Strategy::Samples),
        }
    }
}

/// `--encoder`, checked by the argument parser whatever the strategy.
#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum EncoderArg {
    Greedy,
    Knots,
}

/// `--smooth`.
#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum SmoothArg {
    None,
    Median3,
    Box3,
}

/// The run codec's options, in `render` and `view`.
#[derive(ClapArgs, Debug, Clone)]
pub struct CodecArgs {
    /// Density error threshold of the run codec, in TF-domain units, 0..=65535 (0 = lossless).
    /// Default: 0 in render, which needs a run image for it (a --strategy other than direct);
    /// 5 in view, or 0 where lossless runs of its first view cost little more.
    #[arg(long, value_parser = clap::value_parser!(u32).range(0..=65535), allow_negative_numbers = true)]
    pub threshold: Option<u32>,
    /// Run encoder: greedy (the paper's; default) or knots.
    #[arg(long, value_enum)]
    pub encoder: Option<EncoderArg>,
    /// Smoothing of the samples before they are encoded (default none).
    #[arg(long, value_enum)]
    pub smooth: Option<SmoothArg>,
}

impl CodecArgs {
    fn encoder(&self) -> Option<runcast::codec::Encoder> {
        self.encoder.map(|e| match e {
            EncoderArg::Greedy => runcast::codec::Encoder::Greedy,
            EncoderArg::Knots => runcast::codec::Encoder::Knots,
        })
    }
    fn smoothing(&self) -> Option<runcast::runimage::Smoothing> {
        use runcast::runimage::Smoothing;
        self.smooth.map(|m| match m {
            SmoothArg::None => Smoothing::None,
            SmoothArg::Median3 => Smoothing::Median3,
            SmoothArg::Box3 => Smoothing::Box3,
        })
    }
}

/// How a run image is built.
#[derive(ClapArgs, Debug, Clone)]
pub struct RunArgs {
    #[command(flatten)]
    pub codec: CodecArgs,
    /// Error threshold of the pre-shaded factors, 0..1, with --shade (default 0.1).
    #[arg(value_parser = finite_f32, long, allow_negative_numbers = true)]
    pub shade_threshold: Option<f32>,
    /// Shade samples when rays first reach them, instead of all of them up front (with
    /// --shade; the shades are exact, so --shade-threshold does not apply).
    #[arg(long)]
    pub lazy_shading: bool,
}

impl RunArgs {
    pub fn options(&self, settings: RenderSettings) -> Result<runcast::runimage::BuildOptions> {
        let encoder = self.codec.encoder().unwrap_or_default();
        let smooth = self.codec.smoothing().unwrap_or_default();
        if settings.shading.is_none() {
            if self.shade_threshold.is_some() {
                bail!("--shade-threshold is for shaded run images: add --shade");
            }
            if self.lazy_shading {
                bail!("--lazy-shading is for shaded run images: add --shade");
            }
        }
        if self.lazy_shading && self.shade_threshold.is_some() {
            bail!(
                "--shade-threshold is for shades kept in runs: --lazy-shading computes each \
                 sample's shade exactly when a ray first reaches it"
            );
        }
        Ok(runcast::runimage::BuildOptions {
            threshold: self.codec.threshold.unwrap_or(0),
            encoder,
            smooth,
            settings,
            shade_threshold: self.shade_threshold.unwrap_or(0.1),
            lazy_shading: self.lazy_shading,
            ..Default::default()
        })
    }

    /// Each run option: its flag, whether it was given, and whether the samples strategy uses
    /// it (it keeps every sample as sampled and smoothed, with exact shades).
    fn flags(&self) -> [(&'static str, bool, bool); 5] {
        [
            ("--threshold", self.codec.threshold.is_some(), false),
            ("--encoder", self.codec.encoder.is_some(), false),
            ("--smooth", self.codec.smooth.is_some(), true),
            ("--shade-threshold", self.shade_threshold.is_some(), false),
            ("--lazy-shading", self.lazy_shading, true),
        ]
    }

    /// The first option given that the samples strategy does not use.
    fn unused_by_samples(&self) -> Option<&'static str> {
        // Threshold 0 is lossless: what the samples strategy keeps anyway.
        let lossless = self.codec.threshold == Some(0);
        first_given(
            self.flags()
                .iter()
                .filter(|f| !(f.2 || (lossless && f.0 == "--threshold")))
                .map(|f| (f.0, f.1)),
        )
    }

    /// The first run option given, for a render that builds no run image.
    fn given(&self) -> Option<&'static str> {
        first_given(self.flags().iter().map(|f| (f.0, f.1)))
    }
}

/// The first of `flags` (name, given) that was given.
fn first_given(flags: impl IntoIterator<Item = (&'static str, bool)>) -> Option<&'static str> {
    flags.into_iter().find_map(|(f, g)| g.then_some(f))
}

/// Builds a run image with a progress bar on stderr when it takes more than a moment.
pub fn build_runs(
    vol: &Volume,
    cam: &Camera,
    opts: &runcast::runimage::BuildOptions,
) -> Result<runcast::runimage::RunImage> {
    let bar = indicatif::ProgressBar::new(cam.height as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "building run image {bar:40} {pos}/{len} rows {elapsed}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    let start = Instant::now();
    let shown = std::sync::atomic::AtomicBool::new(false);
    let progress = |done: usize, _total: usize| {
        if start.elapsed().as_secs_f64() > 1.0
            && !shown.swap(true, std::sync::atomic::Ordering::Relaxed)
        {
            bar.set_draw_target(indicatif::ProgressDrawTarget::stderr());
        }
        bar.set_position(done as u64);
    };
    let runs = runcast::runimage::RunImage::build(vol, cam, opts, &progress)?;
    bar.finish_and_clear();
    let s = &runs.stats;
    // Noise compresses to more than its samples: said the right way round.
    let (ratio, than) = if s.ratio() >= 1.0 {
        (s.ratio(), "smaller")
    } else {
        (1.0 / s.ratio(), "larger")
    };
    note!(
        "run image: {:.2} s, {} samples, {:.1} MiB runs ({ratio:.2}x {than} than {:.1} MiB of samples)",
        s.build_seconds,
        s.samples,
        (s.density_bytes + s.shade_bytes) as f64 / 1048576.0,
        s.raw_bytes as f64 / 1048576.0
    );
    Ok(runs)
}

#[derive(ClapArgs, Debug)]
pub struct ViewArgs {
    /// Volume to open (default: the built-in Shepp-Logan phantom at 256^3).
    pub volume: Option<String>,
    /// Port to listen on (default: the first free one of 8765..=8774, else any free one; the
    /// page keeps its TF, settings and view in the browser per port, so the same port finds
    /// them again after a restart). 0: any free port.
    #[arg(long)]
    pub port: Option<u16>,
    /// Open the URL in the default browser (xdg-open).
    #[arg(long)]
    pub open: bool,
    /// Listen on this address instead of 127.0.0.1. Anything but loopback exposes the editor to
    /// the network (token-protected, unencrypted) and prints a warning.
    #[arg(long)]
    pub bind: Option<std::net::IpAddr>,
    /// Transfer function to start with: a preset name, grey-ramp (made from the volume), a JSON
    /// file or JSON text (default: the one `runcast info` names).
    #[arg(long)]
    pub tf: Option<String>,
    /// Largest image side a page may ask for, 16..=8192; pages start at 512 or this, if less.
    #[arg(long, default_value_t = 2048, value_parser = clap::value_parser!(u32).range(16..=8192))]
    pub max_size: u32,
    /// Most memory one page's run cache may use, in MiB. All pages' caches together use at
    /// most 4096 MiB, or this if it is more; a page whose cache finds no room left is drawn
    /// from the volume (its run image) or by decoding (its exact cache).
    #[arg(long, default_value_t = 2048)]
    pub max_cache_mib: usize,
    /// Render every frame directly instead of from the run cache (the reference).
    #[arg(long)]
    pub direct: bool,
    #[command(flatten)]
    pub read: ReadArgs,
    /// Degrees around the up axis the view starts at (the page orbits from there).
    #[arg(value_parser = finite_f32, long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub azimuth: f32,
    /// Degrees above the horizontal plane the view starts at, -89..89 (clamped).
    #[arg(value_parser = finite_f32, long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub elevation: f32,
    /// Up vector X,Y,Z the view starts with (default 0,0,1; give 0,0,-1 for volumes whose
    /// first slice is the top, such as the UNC CT head). The page's up menu and Flip button
    /// change it.
    #[arg(value_parser = finite_f32, long, value_delimiter = ',', allow_hyphen_values = true)]
    pub up: Option<Vec<f32>>,
    /// Magnification the view starts at, 0.1..50 (default 1, which fits the volume).
    #[arg(value_parser = finite_f32, long, default_value_t = 1.0, allow_negative_numbers = true)]
    pub zoom: f32,
    /// Start in perspective with this field of view across the image's shorter side,
    /// 0.5..170 degrees (the page's perspective setting changes it).
    #[arg(value_parser = finite_f32, long, allow_negative_numbers = true)]
    pub perspective: Option<f32>,
    /// Mode the page starts in (default dvr; shaded is dvr with Blinn-Phong shading, its
    /// coefficients the TF's). The page's mode menu changes it.
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(runcast_server::protocol::Mode::NAMES))]
    pub mode: Option<String>,
    /// TF B of merge and intermix to start with: a preset name, a JSON file or JSON text
    /// (default: ct-bone on CT data, else a warm ramp over the upper half).
    #[arg(long)]
    pub tf2: Option<String>,
    /// Image side the page starts at, 16..=--max-size (default 512, or --max-size if less).
    #[arg(long, value_parser = clap::value_parser!(u32).range(16..=8192))]
    pub size: Option<u32>,
    /// The run cache the page starts with.
    #[command(flatten)]
    pub codec: CodecArgs,
    /// Background colour R,G,B in 0..1 (default 0,0,0).
    #[arg(value_parser = finite_f32, long, value_delimiter = ',', allow_hyphen_values = true)]
    pub background: Option<Vec<f32>>,
}

pub fn info(a: InfoArgs) -> Result<()> {
    use std::fmt::Write as _;
    // Written at once, ignoring a closed pipe (`runcast info X | head` is not an error).
    let mut o = String::new();
    let v = a.vol.load()?;
    let [x, y, z] = v.dims();
    let s = v.spacing();
    let (lo, hi) = v.value_range();
    let _ = writeln!(o, "volume:   {}", a.vol.volume);
    let _ = writeln!(o, "dims:     {x} x {y} x {z} ({} voxels)", v.voxel_count());
    let _ = writeln!(o, "type:     {}", v.scalar_type().name());
    let _ = writeln!(o, "spacing:  {} {} {}", s[0], s[1], s[2]);
    let _ = writeln!(o, "extent:   {:?}", v.extent());
    let _ = writeln!(o, "range:    {} .. {}", short(lo), short(hi));
    let d = v.domain();
    let _ = writeln!(
        o,
        "TF domain: {} .. {} ({} values{})",
        d.min,
        d.max,
        d.len(),
        if d.scale != 1.0 {
            ", float data scaled"
        } else {
            ""
        }
    );
    if v.hounsfield {
        let _ = writeln!(o, "units:    Hounsfield");
    } else if v.scalar_type() == runcast::ScalarType::U8 {
        // Eight bits hold no CT numbers: a note on HU TFs would be noise here.
    } else if v.hu_offset() != 0.0 && !v.is_mr() {
        let _ = writeln!(
            o,
            "units:    data; TFs in HU (the CT presets) are applied with +{}, as to unsigned CT numbers",
            v.hu_offset()
        );
    } else if v.hu_offset() != 0.0 {
        let _ = writeln!(
            o,
            "units:    data (MR, not HU); a TF in HU (the CT presets) is applied with +{}, as to unsigned CT numbers, which means little here",
            v.hu_offset()
        );
    }
    for (k, val) in &v.metadata {
        let _ = writeln!(o, "{k}: {val}");
    }
    if !v.metadata.iter().any(|(k, _)| k == "orientation") {
        let _ = writeln!(
            o,
            "orientation: none in the file; drawn in index order (+z up, seen along +y at \
             azimuth 0): --up and --azimuth turn the view"
        );
    }
    let _ = writeln!(
        o,
        "default TF: {} (what render and view use without --tf)",
        runcast::transfer::default_for(&v, &a.vol.volume).name
    );
    let h = v.histogram(a.bins as usize);
    let total: u64 = h.counts.iter().sum();
    let max = h.counts.iter().copied().max().unwrap_or(1).max(1);
    let w = (h.data_max - h.data_min) / h.counts.len() as f64;
    // The values' range, not the last bin's end, which may reach past the largest.
    let integer = v.scalar_type() != runcast::ScalarType::F32 && d.scale == 1.0;
    let _ = writeln!(
        o,
        "histogram ({} bins{} over {} .. {}, each labelled with its first value):",
        h.counts.len(),
        if integer {
            format!(" of {} values", short(w))
        } else {
            String::new()
        },
        short(lo),
        short(hi)
    );
    // As many decimals as tell neighbouring bins apart (none for integer data's bins).
    let decimals = if w > 0.0 && w.is_finite() {
        (-w.log10()).ceil().clamp(0.0, 12.0) as usize
    } else {
        1
    };
    for (i, c) in h.counts.iter().enumerate() {
        let bar = ((*c as f64 / max as f64) * 40.0).round() as usize;
        let _ = writeln!(
            o,
            "  {:>10.decimals$} {:>6.2}% {}",
            h.data_min + i as f64 * w,
            100.0 * *c as f64 / total as f64,
            "#".repeat(bar)
        );
    }
    // A reader that went away ends the run quietly (see `main`); a full disk is an error.
    let mut out = std::io::stdout().lock();
    std::io::Write::write_all(&mut out, o.as_bytes())
        .and_then(|()| std::io::Write::flush(&mut out))
        .context("writing the volume's description")
}

/// A value for people: integers as they are, others to seven significant digits (an f32's).
fn short(x: f64) -> String {
    if x.fract() == 0.0 && x.abs() < 1e15 {
        format!("{x}")
    } else {
        format!("{}", format!("{x:.6e}").parse::<f64>().unwrap_or(x))
    }
}

pub fn render(mut a: RenderArgs) -> Result<()> {
    if a.output.as_os_str() == "-" {
        a.output = PathBuf::from("/dev/stdout");
    }
    // A name of another image format would get a PNG under it.
    if let Some(ext) = a.output.extension().and_then(|e| e.to_str())
        && [
            "jpg", "jpeg", "gif", "bmp", "tif", "tiff", "webp", "ppm", "exr", "avif",
        ]
        .contains(&ext.to_ascii_lowercase().as_str())
    {
        bail!(
            "{}: runcast writes PNG images only; give the output a .png name",
            a.output.display()
        );
    }
    if a.table_ratio.is_some() && a.strategy != StrategyArg::Table {
        bail!("--table-ratio is for --strategy table");
    }
    // Checked before the run image is built, not after.
    if let Some(r) = a.table_ratio.filter(|r| *r < 1.0) {
        bail!("--table-ratio {r} must be at least 1");
    }
    let camera = a.cam.camera.as_ref().and_then(|p| p.to_str());
    let inputs = [
        Some(a.vol.volume.as_str()),
        a.tf.as_deref(),
        a.tf2.as_deref(),
        camera,
        a.mode_params.as_deref(),
    ];
    check_output(&a.output, &inputs, "PNG image", is_png)?;
    let vol = a.vol.load()?;
    check_not_source(&a.output, &vol, "PNG image")?;
    let dlen = vol.domain().len();
    warn_about(&vol);
    let tf = match a.tf.as_deref() {
        Some(t) => runcast::transfer::load_for(t, &vol)?,
        None => runcast::transfer::default_for(&vol, &a.vol.volume),
    };

    let cam = a.cam.camera()?;
    let settings = a.shade.settings(tf.shading.as_ref())?;
    let bg = background(&a.background)?;
    use runcast::modes::{Mode, ModeRenderer, render_mode};
    let mode = match &a.mode_params {
        Some(p) => {
            // Inline JSON (an array too: refused below as not an object), else a file.
            let s = if p.trim_start().starts_with(['{', '[']) {
                p.clone()
            } else {
                runcast::io::read_text(std::path::Path::new(p), SMALL_FILE)
                    .map_err(|e| doing("reading mode parameters", p, e))?
            };
            let m = Mode::from_json(&s).with_context(|| format!("mode parameters {p}"))?;
            if let Some(named) = &a.mode {
                let n = Mode::parse(named).with_context(|| {
                    format!("unknown --mode '{named}' ({})", Mode::NAMES.join(", "))
                })?;
                if n.name() != m.name() {
                    bail!(
                        "--mode {named} and --mode-params' mode {} disagree: give one of them",
                        m.name()
                    );
                }
            }
            m
        }
        None => {
            let named = a.mode.as_deref().unwrap_or("dvr");
            Mode::parse(named)
                .with_context(|| format!("unknown --mode '{named}' ({})", Mode::NAMES.join(", ")))?
        }
    };
    mode.validate()?;
    if let Mode::TwoLevel { levels } = &mode
        && levels.is_empty()
    {
        bail!(
            "--mode two-level needs its levels (without them it is dvr): \
             --mode-params '{{\"mode\":\"two-level\",\"levels\":[{{\"min\":0,\"max\":80,\"mode\":\"xray\"}}]}}'"
        );
    }
    if mode.needs_two() && a.tf2.is_none() {
        bail!("--mode {} needs --tf2", mode.name());
    }
    if !mode.needs_two() && a.tf2.is_some() {
        bail!(
            "--tf2 is for merge and intermix: --mode {} takes one TF",
            mode.name()
        );
    }
    if mode != Mode::Dvr && !matches!(a.strategy, StrategyArg::Direct | StrategyArg::Exact) {
        bail!(
            "--strategy table, decode and samples are for dvr: --mode {} samples the volume \
             (--strategy direct) or renders from a run image of the view (--strategy exact)",
            mode.name()
        );
    }
    if a.strategy == StrategyArg::Table && dlen > 256 && !a.shade.shade {
        let per = dlen.div_ceil((runcast::engine::TABLE_BINS_WIDE as usize).min(dlen));
        note!(
            "note: --strategy table composites POLY runs of this volume's {dlen} values in bins \
             of {per}: a TF that changes within a bin is approximated (--strategy exact is not)"
        );
    }
    if let Some(flag) = a.runs.given().filter(|_| a.strategy == StrategyArg::Direct) {
        bail!(
            "{flag} is a run image option, and --strategy direct samples the volume: choose \
             --strategy exact{}",
            if mode == Mode::Dvr {
                ", table or decode"
            } else {
                ""
            }
        );
    }
    if let (Mode::Average { .. }, Some(_)) = (&mode, &a.tf) {
        bail!(
            "--mode average shows each ray's mean value through its window \
             (--mode-params '{{\"mode\": \"average\", \"window\": {{\"center\": C, \"width\": W}}}}'), \
             not through a TF: leave out --tf"
        );
    }
    if a.shade.ert.is_some()
        && matches!(
            mode,
            Mode::Mip { .. } | Mode::MinIp { .. } | Mode::Average { .. } | Mode::Xray
        )
    {
        bail!(
            "--ert is for dvr, merge, intermix and two-level: --mode {} looks at every sample",
            mode.name()
        );
    }
    if settings.shading.is_some() && !mode.uses_shading() {
        bail!(
            "--shade is for dvr, merge and intermix: --mode {} ignores shading",
            mode.name()
        );
    }
    // Average draws a grey window, not the TF: a note on the TF's units would be noise.
    let tf_used = !matches!(mode, Mode::Average { .. });
    if tf_used {
        if tf.units == runcast::transfer::Units::Hu && vol.is_mr() {
            note!(
                "note: the TF is in HU, which an MR volume's values are not; its points are applied \
                 +{} higher, as to unsigned CT numbers (see `runcast info`)",
                vol.hu_offset()
            );
        } else if tf.units == runcast::transfer::Units::Hu
            && vol.scalar_type() == runcast::ScalarType::U8
        {
            note!(
                "note: the TF is in HU, which 8-bit data does not hold: its points are applied +{} \
                 higher, as to unsigned CT numbers, past most of these values",
                vol.hu_offset()
            );
        } else if tf.units == runcast::transfer::Units::Hu && vol.hu_offset() != 0.0 {
            note!(
                "note: the TF's HU are applied +{} higher, to values taken for unsigned CT \
                 numbers (see `runcast info`)",
                vol.hu_offset()
            );
        }
    }
    if tf_used && hides_everything(&tf, &vol) {
        note!(
            "warning: the TF is transparent over every value of this volume, so the image shows \
             only the background (`runcast info` gives the volume's range)"
        );
    }
    let start = Instant::now();
    let img = if mode != Mode::Dvr && a.strategy == StrategyArg::Direct {
        let r = DirectRenderer::new(&vol, &cam, &settings)?;
        let ctx = LutContext::new(&vol, r.sampler().step_ratio());
        let lut2 = match &a.tf2 {
            Some(t) => Some(Lut::new(&runcast::transfer::load_for(t, &vol)?, &ctx)),
            None => None,
        };
        let mut modes = runcast::modes::DirectModes::new(0);
        modes.render(&r, &mode, &Lut::new(&tf, &ctx), lut2.as_ref())?
    } else if mode != Mode::Dvr {
        let runs = build_runs(&vol, &cam, &a.runs.options(settings.clone())?)?;
        let ctx = LutContext::new(&vol, runs.step_ratio);
        let lut = Lut::new(&tf, &ctx);
        let lut2 = match &a.tf2 {
            Some(t) => Some(Lut::new(&runcast::transfer::load_for(t, &vol)?, &ctx)),
            None => None,
        };
        let mut r = ModeRenderer::new(runs);
        if r.runs().lazy.is_some() {
            r.engine_mut()
                .attach_volume(std::sync::Arc::new(vol.clone()));
        }
        render_mode(&mut r, &lut, lut2.as_ref(), &mode)?
    } else if let Some(strategy) = a.strategy.cached() {
        if let Some(flag) = a
            .runs
            .unused_by_samples()
            .filter(|_| strategy == Strategy::Samples)
        {
            bail!(
                "{flag} shapes the runs, and --strategy samples keeps every sample as sampled: \
                 choose --strategy exact, table or decode"
            );
        }
        let runs = build_runs(&vol, &cam, &a.runs.options(settings.clone())?)?;
        let lut = Lut::new(&tf, &LutContext::new(&vol, runs.step_ratio));
        let mut engine = runcast::engine::Engine::new(runs);
        if let Some(r) = a.table_ratio {
            engine.set_table_ratio(r)?;
        }
        // One frame: a copy of the exact cache without its transparent pieces, which serves
        // the frames after the one that makes it, would only cost this one time.
        engine.set_deferred_filters(true);
        if engine.runs().lazy.is_some() {
            engine.attach_volume(std::sync::Arc::new(vol.clone()));
        }
        if strategy == Strategy::Samples {
            // Within the memory limit the run image was built under, with the run image.
            let limit = runcast::runimage::BuildOptions::default().max_bytes;
            let need = engine.samples_bytes_needed(false) as u64;
            let have = engine.runs().stats.total_bytes();
            if need.saturating_add(have) > limit {
                bail!(
                    "the samples strategy would need {} MiB for this view's {} samples, besides \
                     the run image's {} MiB: over a render's memory limit of {} MiB \
                     (--strategy decode gives the same image from the runs)",
                    need >> 20,
                    engine.runs().stats.samples,
                    have >> 20,
                    limit >> 20
                );
            }
            engine.attach_samples(&vol)?;
        }
        // An exact cache past the memory limit: decoding every sample gives the same image
        // (within 1/255) without it.
        let strategy = match engine.fitting(strategy) {
            s if s != strategy => {
                note!(
                    "the exact cache of this view would pass the memory limit: decoding every \
                     sample instead"
                );
                s
            }
            s => s,
        };
        // Shaded frames have no 2D table: they walk the runs, as decode does.
        let shaded = engine.runs().shade.is_some() || engine.runs().lazy.is_some();
        let name = if shaded && strategy == Strategy::Table {
            "table (shaded: the runs walked, no table)"
        } else {
            strategy.name()
        };
        let (img, stats) = engine.render(&lut, strategy, None)?;
        note!("{name} first frame: {:.1} ms", stats.seconds * 1e3);
        img
    } else {
        let r = DirectRenderer::new(&vol, &cam, &settings)?;
        let lut = Lut::new(&tf, &LutContext::new(&vol, r.sampler().step_ratio()));
        r.render(&lut)
    };
    log_slow(start, "render");
    if a.transparent {
        img.save_png_transparent(&a.output)
    } else {
        img.save_png(&a.output, bg)
    }
    .map_err(|e| doing("writing", &a.output.display().to_string(), e))?;
    note!(
        "wrote {} ({}x{}, {:.0} ms{})",
        a.output.display(),
        cam.width,
        cam.height,
        start.elapsed().as_secs_f64() * 1e3,
        if a.tf.is_none() && !matches!(mode, Mode::Average { .. }) {
            format!(
                "; TF {}, the default for this volume: --tf chooses another",
                tf.name
            )
        } else {
            String::new()
        }
    );
    Ok(())
}

pub fn view(a: ViewArgs) -> Result<()> {
    if a.volume.is_none() && a.read.names_one_volume() {
        bail!("volume options were given without a volume");
    }
    let name = a
        .volume
        .clone()
        .unwrap_or_else(|| "phantom:shepp-logan:256".to_string());
    let vol = a.read.load(&name)?;
    let mut config = runcast_server::ServerConfig::new(vol, &name);
    // The page's render command runs from anywhere: a file's path in full.
    let path = std::fs::canonicalize(&name)
        .ok()
        .and_then(|p| p.to_str().map(str::to_string))
        .unwrap_or_else(|| name.clone());
    config.volume_args = std::iter::once(path).chain(a.read.flags()).collect();
    if let Some(ip) = a.bind {
        config.bind = ip;
        config.allow_remote = true;
    }
    config.port = a.port.unwrap_or(0);
    if a.port.is_none() {
        config.preferred_ports = (8765..=8774).collect();
    }
    config.open_browser = a.open;
    let load = |t: &str| runcast::transfer::load_for(t, &config.volume);
    config.initial_tf = a.tf.as_deref().map(load).transpose()?;
    config.limits.max_side = a.max_size.clamp(16, runcast::camera::MAX_IMAGE_SIDE);
    // A page's first view must be one it may ask for.
    config.settings.width = config.settings.width.min(config.limits.max_side);
    config.settings.height = config.settings.height.min(config.limits.max_side);
    if let Some(side) = a.size {
        if side > config.limits.max_side {
            bail!(
                "--size {side} is above the largest image a page may ask for ({}): raise \
                 --max-size",
                config.limits.max_side
            );
        }
        config.settings.width = side;
        config.settings.height = side;
    }
    view_settings(&a, &mut config.settings)?;
    config.initial_tf2 = a
        .tf2
        .as_deref()
        .map(|t| runcast::transfer::load_for(t, &config.volume))
        .transpose()?;
    config.limits.max_cache_bytes = a.max_cache_mib.saturating_mul(1 << 20);
    config.limits.max_total_cache_bytes = config
        .limits
        .max_total_cache_bytes
        .max(config.limits.max_cache_bytes);
    if a.direct {
        config.source = runcast_server::direct_factory();
    }
    three("--up", a.up.as_deref())?;
    config.camera = Camera {
        azimuth: a.azimuth,
        elevation: a.elevation,
        up: a
            .up
            .as_ref()
            .map_or([0.0, 0.0, 1.0], |u| [u[0], u[1], u[2]]),
        zoom: a.zoom,
        projection: if a.perspective.is_some() {
            Projection::Perspective
        } else {
            Projection::Orthographic
        },
        fov: a.perspective.unwrap_or(Camera::default().fov),
        ..Camera::default()
    };
    // The page's own limit (its wheel keeps the zoom within it).
    if !(0.1..=50.0).contains(&a.zoom) {
        bail!("--zoom {} must be within 0.1..50", a.zoom);
    }
    config.camera.validate()?;
    // Where lossless runs cost about what lossy ones do (piecewise-constant data, such as the
    // phantom), the page starts lossless: the error would buy nothing but artefacts.
    if a.codec.threshold.is_none() && !a.direct && config.settings.error_threshold > 0 {
        let mut cam = config.camera.clone();
        cam.width = config.settings.width;
        cam.height = config.settings.height;
        let opts = runcast::runimage::BuildOptions {
            threshold: config.settings.error_threshold,
            encoder: config.settings.encoder,
            smooth: config.settings.smoothing,
            ..Default::default()
        };
        if runcast::runimage::RunImage::lossless_costs_little(&config.volume, &cam, &opts)
            .unwrap_or(false)
        {
            note!(
                "lossless runs of this view take little more memory than at error {}: the page \
                 starts at error threshold 0 (--threshold sets another)",
                config.settings.error_threshold
            );
            config.settings.error_threshold = 0;
        }
    }
    Ok(runcast_server::serve(config)?)
}

/// `--background`: three values in 0..1.
fn background(b: &[f32]) -> Result<[f32; 3]> {
    three("--background", Some(b))?;
    if b.iter().any(|c| !(0.0..=1.0).contains(c)) {
        bail!("--background takes three values in 0..1, got {b:?}");
    }
    Ok([b[0], b[1], b[2]])
}

/// The page's starting mode and run options from `view`'s flags.
fn view_settings(a: &ViewArgs, s: &mut runcast_server::protocol::ViewSettings) -> Result<()> {
    if let Some(m) = &a.mode {
        s.mode = runcast_server::protocol::Mode::parse(m)
            .with_context(|| format!("unknown --mode '{m}'"))?;
    }
    if let Some(t) = a.codec.threshold {
        s.error_threshold = t;
    }
    if let Some(e) = a.codec.encoder() {
        s.encoder = e;
    }
    if let Some(m) = a.codec.smoothing() {
        s.smoothing = m;
    }
    if let Some(b) = &a.background {
        s.background = background(b)?;
    }
    let c = &a.codec;
    if a.direct && (c.threshold.is_some() || c.encoder.is_some() || c.smooth.is_some()) {
        bail!("--threshold, --encoder and --smooth set the run cache, which --direct does not use");
    }
    Ok(())
}

fn log_slow(start: Instant, what: &str) {
    let t = start.elapsed().as_secs_f64();
    if t > 1.0 {
        note!("{what}: {t:.1} s");
    }
}
