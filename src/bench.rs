//! `runcast bench`: the paper's Table 1, measured in one run on this machine.

use crate::cli::{CameraArgs, parse_size};
use anyhow::{Result, bail};
use clap::Args;
use runcast::codec::Encoder;
use runcast::engine::{Coefficients, Engine, Strategy};
use runcast::runimage::{BuildOptions, RunImage, Smoothing, no_progress};
use runcast::transfer::{TransferFunction, Units};
use runcast::{Camera, DirectRenderer, Lighting, Lut, LutContext, RenderSettings, Volume};
use serde::Serialize;
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Volumes to measure (files or phantom:NAME).
    #[arg(required = true)]
    pub volumes: Vec<String>,
    /// Image side (or WxH); 512, or the camera file's size, when not given.
    #[arg(long)]
    pub size: Option<String>,
    /// Camera JSON file (its size too, unless --size is given).
    #[arg(long)]
    pub camera: Option<PathBuf>,
    #[command(flatten)]
    pub read: crate::cli::ReadArgs,
    /// Use this TF (a preset name, a JSON file or JSON text) instead of the two generated ones.
    #[arg(long)]
    pub tf: Option<String>,
    /// TF changes timed per cell (the median is reported), 1 to 10000.
    #[arg(long, default_value_t = 21, value_parser = clap::builder::TypedValueParser::map(clap::value_parser!(u16).range(1..=10_000), usize::from))]
    pub reps: usize,
    /// Only the unshaded rows.
    #[arg(long)]
    pub unshaded_only: bool,
    /// Only these unshaded thresholds (comma separated).
    #[arg(long, value_delimiter = ',', value_parser = clap::value_parser!(u32).range(0..=65535))]
    pub thresholds: Option<Vec<u32>>,
    /// Write the numbers as JSON too.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Also time every compositing mode on a lossless run image (first frame, TF change).
    #[arg(long)]
    pub modes: bool,
}

#[derive(Serialize, Clone)]
struct ModeRow {
    dataset: String,
    tf: String,
    mode: String,
    first_ms: f64,
    change_ms: f64,
}

#[derive(Serialize, Default, Clone)]
struct Row {
    dataset: String,
    tf: String,
    shaded: bool,
    smoothed: bool,
    #[serde(serialize_with = "as_given")]
    threshold: f32,
    direct_ms: f64,
    samples_ms: f64,
    ratio_greedy: f64,
    ratio_knots: f64,
    decode_ms: f64,
    table_ms: Option<f64>,
    exact_ms: f64,
    exact_local_ms: f64,
    #[serde(serialize_with = "decibels")]
    psnr_db: f64,
    #[serde(serialize_with = "maybe_decibels")]
    table_psnr_db: Option<f64>,
    table_max_err: Option<f32>,
    exact_max_err: f32,
    build_s: f64,
    run_bytes: u64,
    raw_bytes: u64,
    distinct_polys: usize,
    /// Pair entries of the exact strategy.
    dictionary_pairs: usize,
    paper: Option<[f64; 4]>,
}

/// A threshold as it was given (0.3, not the f32's 0.30000001192092896).
fn as_given<S: serde::Serializer>(t: &f32, s: S) -> std::result::Result<S::Ok, S::Error> {
    s.serialize_f64(t.to_string().parse().unwrap_or(*t as f64))
}

/// PSNR in dB, `"inf"` for identical images (JSON has no infinity; `null` is "not measured").
fn decibels<S: serde::Serializer>(v: &f64, s: S) -> std::result::Result<S::Ok, S::Error> {
    if v.is_infinite() {
        s.serialize_str("inf")
    } else {
        s.serialize_f64(*v)
    }
}

fn maybe_decibels<S: serde::Serializer>(
    v: &Option<f64>,
    s: S,
) -> std::result::Result<S::Ok, S::Error> {
    match v {
        Some(v) => decibels(v, s),
        None => s.serialize_none(),
    }
}

/// The paper's Table 1: (no compr. ms, ratio, with compr. ms, w/tables ms), per row.
fn paper_reference(name: &str, shaded: bool, smoothed: bool, t: f32) -> Option<[f64; 4]> {
    let n = name.to_ascii_lowercase();
    let key = (shaded, smoothed, (t * 100.0).round() as i32);
    let v = if n.contains("neghip") {
        match key {
            (false, false, 800) => [15.0, 9.5, 15.0, 10.0],
            (false, false, 500) => [15.0, 7.5, 20.0, 10.0],
            (false, false, 100) => [15.0, 4.0, 20.0, 10.0],
            (false, false, 0) => [15.0, 2.0, 15.0, 10.0],
            (true, false, 30) => [30.0, 10.7, 30.0, f64::NAN],
            (true, false, 20) => [30.0, 6.8, 30.0, f64::NAN],
            (true, false, 10) => [30.0, 4.1, 45.0, f64::NAN],
            (true, false, 5) => [30.0, 2.6, 30.0, f64::NAN],
            _ => return None,
        }
    } else if n.contains("cthead") || n.contains("ct-head") {
        match key {
            (false, false, 800) => [80.0, 11.0, 140.0, 50.0],
            (false, false, 500) => [80.0, 8.0, 150.0, 50.0],
            (false, false, 100) => [90.0, 3.4, 170.0, 70.0],
            (false, false, 0) => [90.0, 1.5, 110.0, 110.0],
            (false, true, 800) => [80.0, 13.8, 125.0, 50.0],
            (false, true, 500) => [80.0, 10.0, 140.0, 50.0],
            (false, true, 100) => [80.0, 4.2, 170.0, 60.0],
            (false, true, 0) => [80.0, 1.9, 120.0, 100.0],
            (true, false, 30) => [250.0, 5.4, 300.0, f64::NAN],
            (true, false, 20) => [250.0, 3.6, 300.0, f64::NAN],
            (true, false, 10) => [250.0, 2.3, 350.0, f64::NAN],
            (true, false, 5) => [250.0, 1.8, 280.0, f64::NAN],
            (true, true, 30) => [250.0, 7.3, 300.0, f64::NAN],
            (true, true, 20) => [250.0, 4.6, 320.0, f64::NAN],
            (true, true, 10) => [250.0, 2.7, 350.0, f64::NAN],
            (true, true, 5) => [250.0, 2.1, 300.0, f64::NAN],
            _ => return None,
        }
    } else {
        return None;
    };
    Some(v)
}

/// The two TFs of every dataset, in relative units so they fit any value range: a
/// semi-transparent one under which few rays terminate early, and a mostly opaque one.
fn generated_tfs() -> Vec<TransferFunction> {
    let color = vec![
        [0.0, 0.9, 0.4, 0.2],
        [0.4, 0.95, 0.85, 0.6],
        [1.0, 1.0, 1.0, 1.0],
    ];
    vec![
        TransferFunction {
            name: "semi".into(),
            units: Units::Relative,
            opacity: vec![
                [0.0, 0.0],
                [0.08, 0.0],
                [0.3, 0.02],
                [0.6, 0.06],
                [1.0, 0.12],
            ],
            color: color.clone(),
            shading: None,
        },
        TransferFunction {
            name: "opaque".into(),
            units: Units::Relative,
            opacity: vec![[0.0, 0.0], [0.15, 0.0], [0.3, 0.7], [0.6, 0.9], [1.0, 1.0]],
            color,
            shading: None,
        },
    ]
}

/// The i-th TF change: every opacity point but the first moves a little, so the whole TF
/// changes (nothing can be served from a previous frame). A one-point TF scales its point.
fn global_change(tf: &TransferFunction, i: usize) -> TransferFunction {
    let mut t = tf.clone();
    let f = 0.8 + 0.4 * ((i * 7919) % 97) as f64 / 97.0;
    // The first point (air, as a rule) stays, unless the others are all transparent.
    let skip = usize::from(t.opacity.iter().skip(1).any(|p| p[1] > 0.0));
    for p in t.opacity.iter_mut().skip(skip) {
        p[1] = (p[1] * f).min(1.0);
    }
    t
}

/// The i-th local edit: one interior control point (the third, or the last interior one)
/// moves along x by a small amount and its opacity changes. TFs of one or two points have no
/// interior point; their most opaque point's opacity changes.
fn local_edit(tf: &TransferFunction, i: usize) -> TransferFunction {
    let mut t = tf.clone();
    let scale = |p: &mut [f64; 2]| p[1] = (p[1] * (1.0 + 0.05 * (i % 3) as f64)).min(1.0);
    let n = t.opacity.len();
    if n >= 3 {
        let k = 2.min(n - 2);
        let (lo, hi) = (t.opacity[k - 1][0], t.opacity[k + 1][0]);
        let w = (hi - lo) * 0.1;
        t.opacity[k][0] += w * (((i % 5) as f64) - 2.0) / 2.0;
        scale(&mut t.opacity[k]);
    } else if let Some(p) = t.opacity.iter_mut().max_by(|a, b| a[1].total_cmp(&b[1])) {
        scale(p);
        // Without an x move, the opacity alone must change from edit to edit.
        p[1] = (p[1] * (0.9 + 0.02 * (i % 5) as f64)).min(1.0);
    }
    t
}

/// Times of TF changes that change nothing would be of frames served from the cache: said,
/// as is a TF that hides the whole volume.
fn warn_about_edits(tf: &TransferFunction, vol: &Volume, ctx: &LutContext) {
    let name = if tf.name.is_empty() {
        "the TF"
    } else {
        &tf.name
    };
    if crate::cli::hides_everything(tf, vol) {
        note!(
            "warning: {name} is transparent over every value of this volume: its frames show \
             nothing and take no time"
        );
        return;
    }
    for (what, edit) in [
        (
            "TF changes",
            global_change as fn(&TransferFunction, usize) -> TransferFunction,
        ),
        ("local edits", local_edit),
    ] {
        let lut = |i| Lut::new(&edit(tf, i), ctx).entries;
        if (1..4).any(|i| lut(i) == lut(i + 1)) {
            note!(
                "warning: the bench's {what} leave {name} as it was (they scale opacities, and \
                 these are 0 where they act): those frames are served from the cache"
            );
        }
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn time_changes(reps: usize, mut f: impl FnMut(usize) -> Result<()>) -> Result<f64> {
    // One warm-up frame builds the strategy's caches; then every timed frame has a new TF.
    f(0)?;
    let mut t = Vec::with_capacity(reps);
    for i in 1..=reps.max(1) {
        let s = Instant::now();
        f(i)?;
        t.push(s.elapsed().as_secs_f64() * 1e3);
    }
    Ok(median(t))
}

/// Whether `p` holds a bench report (one this command wrote before), so that `--json` may
/// replace it.
fn is_report(p: &std::path::Path) -> bool {
    runcast::io::read_text(p, 256 << 20)
        .ok()
        .and_then(|s| serde_json::from_str::<serde_json::Value>(&s).ok())
        .is_some_and(|v| v.get("rows").is_some() && v.get("machine").is_some())
}

pub fn run(a: BenchArgs) -> Result<()> {
    if let Some(p) = &a.json {
        let mut inputs: Vec<Option<&str>> = a.volumes.iter().map(|v| Some(v.as_str())).collect();
        inputs.push(a.tf.as_deref());
        inputs.push(a.camera.as_ref().and_then(|c| c.to_str()));
        crate::cli::check_output(p, &inputs, "bench report", is_report)?;
    }
    if a.volumes.len() > 1 && a.read.names_one_volume() {
        bail!(
            "--dims, --type, --spacing, --endian, --header-bytes and --series describe one \
             volume: bench it on its own"
        );
    }
    if let Some(s) = &a.size {
        parse_size(s)?;
    }
    // A wrong path among several is found before the first volume's minutes of work, which
    // an error at the second would throw away.
    for name in a.volumes.iter().filter(|n| !n.starts_with("phantom:")) {
        std::fs::metadata(name).map_err(|e| crate::cli::doing("opening", name, e))?;
    }
    if let Some(t) = &a.thresholds
        && let Some(d) = t
            .iter()
            .enumerate()
            .find_map(|(i, x)| t[..i].contains(x).then_some(x))
    {
        bail!("--thresholds lists {d} twice");
    }
    let camera = CameraArgs {
        size: a.size.clone(),
        camera: a.camera.clone(),
        azimuth: None,
        elevation: None,
        zoom: None,
        perspective: None,
        up: None,
    }
    .camera()?;
    let (w, h) = (camera.width, camera.height);
    let tfs = match &a.tf {
        Some(t) => vec![runcast::transfer::load(t)?],
        None => generated_tfs(),
    };
    let machine = machine_line();
    let mut out = Out {
        keep_going: a.json.is_some(),
        closed: false,
    };
    // Printed once the first volume has opened: a wrong path prints no table header.
    let mut header = Some(format!(
        "runcast bench — {machine}; image {w}x{h}; median of {} TF change{} per cell\n",
        a.reps,
        if a.reps == 1 { "" } else { "s" }
    ));
    let mut all = Vec::new();
    let mut all_modes = Vec::new();
    let mut all_startup = Vec::new();
    for name in &a.volumes {
        let vol = a
            .read
            .load(name)
            .map_err(|e| crate::cli::doing("opening", name, e))?;
        if let Some(p) = &a.json {
            crate::cli::check_not_source(p, &vol, "bench report")?;
        }
        if let Some(h) = header.take() {
            out.print(&h)?;
        }
        crate::cli::warn_about(&vol);
        let short = std::path::Path::new(name)
            .file_stem()
            .map_or(name.clone(), |s| s.to_string_lossy().into_owned());
        for tf in &tfs {
            let rows = bench_dataset(&vol, &short, &camera, tf, &a)?;
            print_table(&mut out, &short, tf, &vol, &rows)?;
            all.extend(rows);
        }
        if a.modes {
            let rows = bench_modes(&vol, &short, &camera, &tfs, a.reps)?;
            print_modes(&mut out, &short, &rows)?;
            all_modes.extend(rows);
        }
        let rows = bench_startup(&mut out, &vol, &short, &camera, &tfs, !a.unshaded_only)?;
        all_startup.extend(rows);
    }
    if let Some(p) = &a.json {
        let doc = serde_json::json!({ "machine": machine, "width": w, "height": h, "reps": a.reps, "rows": all, "modes": all_modes, "start_up": all_startup });
        runcast::io::write_atomic(p, serde_json::to_string_pretty(&doc)?.as_bytes())?;
        note!("wrote {}", p.display());
    }
    Ok(())
}

#[derive(Serialize)]
struct StartupRow {
    dataset: String,
    tf: String,
    /// `none`, `eager` or `lazy`.
    shading: &'static str,
    build_s: f64,
    first_frame_ms: f64,
    second_frame_ms: f64,
}

/// Start-up after a camera change at density error 5: the run image's build, the first
/// `exact` frame (which builds the exact cache) and a second frame of another TF; unshaded,
/// and if `shaded`, with shade error 0.1 and with and without lazy shading (paper §3.2).
fn bench_startup(
    out: &mut Out,
    vol: &Volume,
    name: &str,
    camera: &Camera,
    tfs: &[TransferFunction],
    shaded: bool,
) -> Result<Vec<StartupRow>> {
    let vol_arc = std::sync::Arc::new(vol.clone());
    let modes: &[&'static str] = if shaded {
        &["none", "eager", "lazy"]
    } else {
        &["none"]
    };
    let mut rows = Vec::new();
    for tf in tfs {
        for &shading in modes {
            let opts = BuildOptions {
                threshold: 5,
                shade_threshold: 0.1,
                settings: RenderSettings {
                    shading: (shading != "none").then(Lighting::default),
                    ..Default::default()
                },
                lazy_shading: shading == "lazy",
                ..Default::default()
            };
            let runs = RunImage::build(vol, camera, &opts, &no_progress)?;
            let build_s = runs.stats.build_seconds;
            let ctx = LutContext::new(vol, runs.step_ratio);
            let mut e = Engine::new(runs);
            e.attach_volume(vol_arc.clone());
            // Decoding where the exact cache would not fit, as the editor does.
            let strategy = e.fitting(Strategy::Exact);
            if strategy != Strategy::Exact {
                note!(
                    "  {name} start-up ({shading}): the exact cache would not fit within the \
                     memory limit at this size: measured decoding"
                );
            }
            let first = e.render(&Lut::new(tf, &ctx), strategy, None)?.1.seconds * 1e3;
            let second = e
                .render(&Lut::new(&global_change(tf, 3), &ctx), strategy, None)?
                .1
                .seconds
                * 1e3;
            rows.push(StartupRow {
                dataset: name.into(),
                tf: tf.name.clone(),
                shading,
                build_s,
                first_frame_ms: first,
                second_frame_ms: second,
            });
        }
    }
    let mut o = String::new();
    writeln!(o)?;
    writeln!(
        o,
        "### {name}: start-up after a camera change (density error 5{})",
        if shaded {
            "; shaded: shade error 0.1, eager vs lazy shading"
        } else {
            ""
        }
    )?;
    writeln!(o)?;
    writeln!(
        o,
        "| TF | shading | build s | first frame ms | start-up s | next TF ms |"
    )?;
    writeln!(o, "|---|---|---|---|---|---|")?;
    for r in &rows {
        writeln!(
            o,
            "| {} | {} | {:.2} | {:.1} | {:.2} | {:.1} |",
            r.tf,
            r.shading,
            r.build_s,
            r.first_frame_ms,
            r.build_s + r.first_frame_ms / 1e3,
            r.second_frame_ms
        )?;
    }
    out.print(&o)?;
    Ok(rows)
}

fn bench_dataset(
    vol: &Volume,
    name: &str,
    camera: &Camera,
    tf: &TransferFunction,
    a: &BenchArgs,
) -> Result<Vec<Row>> {
    let mut rows = Vec::new();
    let unshaded: Vec<u32> = a.thresholds.clone().unwrap_or(vec![8, 5, 1, 0]);
    let shaded = if a.unshaded_only {
        vec![]
    } else {
        vec![0.3f32, 0.2, 0.1, 0.05]
    };
    for shading in [false, true] {
        if shading && shaded.is_empty() {
            continue;
        }
        let lighting = shading.then(Lighting::default);
        let settings = RenderSettings {
            shading: lighting.clone(),
            ..Default::default()
        };
        let coef = lighting.as_ref().map(|l| Coefficients {
            ambient: l.ambient,
            diffuse: l.diffuse,
            specular: l.specular,
        });
        // Reference: threshold 0, no smoothing. The largest run image of the rows, built
        // first: a view too large for it is refused before minutes of direct frames.
        let reference_runs = {
            let opts = BuildOptions {
                settings: settings.clone(),
                shade_threshold: 0.0,
                ..Default::default()
            };
            RunImage::build(vol, camera, &opts, &no_progress)?
        };
        // The direct ray caster: samples, classifies and composites from the volume each frame.
        let direct = DirectRenderer::new(vol, camera, &settings)?;
        let ctx = LutContext::new(vol, direct.sampler().step_ratio());
        let direct_ms = time_changes(a.reps, |i| {
            direct.render(&Lut::new(&global_change(tf, i), &ctx));
            Ok(())
        })?;
        let base_lut = Lut::new(tf, &ctx);
        let reference = {
            let mut e = Engine::new(reference_runs);
            e.render(&base_lut, Strategy::Decode, coef)?.0
        };
        if !shading {
            warn_about_edits(tf, vol, &ctx);
        }
        for smooth in [Smoothing::None, Smoothing::Median3] {
            let mut samples_ms = f64::NAN;
            let mut samples_tried = false;
            let thresholds: Vec<f32> = if shading {
                shaded.clone()
            } else {
                unshaded.iter().map(|&t| t as f32).collect()
            };
            for t in thresholds {
                let mut opts = BuildOptions {
                    settings: settings.clone(),
                    smooth,
                    ..Default::default()
                };
                if shading {
                    // Shaded rows keep the densities at error 5, the working threshold.
                    opts.threshold = 5;
                    opts.shade_threshold = t;
                } else {
                    opts.threshold = t as u32;
                }
                let runs = RunImage::build(vol, camera, &opts, &no_progress)?;
                let build_s = runs.stats.build_seconds;
                let knots = RunImage::build(
                    vol,
                    camera,
                    &BuildOptions {
                        encoder: Encoder::Knots,
                        ..opts.clone()
                    },
                    &no_progress,
                )?;
                let mut row = Row {
                    dataset: name.into(),
                    tf: tf.name.clone(),
                    shaded: shading,
                    smoothed: smooth != Smoothing::None,
                    threshold: t,
                    direct_ms,
                    ratio_greedy: runs.stats.ratio(),
                    ratio_knots: knots.stats.ratio(),
                    build_s,
                    run_bytes: runs.stats.density_bytes + runs.stats.shade_bytes,
                    raw_bytes: runs.stats.raw_bytes,
                    paper: paper_reference(name, shading, smooth != Smoothing::None, t),
                    ..Default::default()
                };
                drop(knots);
                let mut e = Engine::new(runs);
                // The samples kept uncompressed, within the memory limit a render keeps (else
                // the column says –).
                let limit = BuildOptions::default().max_bytes;
                let need = e.samples_bytes_needed(false) as u64;
                let fits = need.saturating_add(e.runs().stats.total_bytes()) <= limit;
                if !samples_tried && !fits {
                    note!(
                        "  {name}: samples skipped: this view's samples need {} MiB, past the \
                         memory limit of {} MiB",
                        need >> 20,
                        limit >> 20
                    );
                }
                if !samples_tried && fits {
                    e.attach_samples(vol)?;
                    samples_ms = time_changes(a.reps, |i| {
                        e.render_frame(
                            &Lut::new(&global_change(tf, i), &ctx),
                            Strategy::Samples,
                            coef,
                        )?;
                        Ok(())
                    })?;
                }
                samples_tried = true;
                row.samples_ms = samples_ms;
                let (decode_img, _) = e.render(&base_lut, Strategy::Decode, coef)?;
                row.psnr_db = decode_img.psnr(&reference);
                row.decode_ms = time_changes(a.reps, |i| {
                    e.render_frame(
                        &Lut::new(&global_change(tf, i), &ctx),
                        Strategy::Decode,
                        coef,
                    )?;
                    Ok(())
                })?;
                if !shading {
                    e.invalidate();
                    let (timg, _) = e.render(&base_lut, Strategy::Table, coef)?;
                    row.table_psnr_db = Some(timg.psnr(&decode_img));
                    row.table_max_err = Some(timg.max_diff(&decode_img));
                    row.table_ms = Some(time_changes(a.reps, |i| {
                        e.render_frame(
                            &Lut::new(&global_change(tf, i), &ctx),
                            Strategy::Table,
                            coef,
                        )?;
                        Ok(())
                    })?);
                }
                e.invalidate();
                if e.exact_fits() {
                    let (ximg, _) = e.render(&base_lut, Strategy::Exact, coef)?;
                    row.exact_max_err = ximg.max_diff(&decode_img);
                    row.exact_ms = time_changes(a.reps, |i| {
                        e.render_frame(
                            &Lut::new(&global_change(tf, i), &ctx),
                            Strategy::Exact,
                            coef,
                        )?;
                        Ok(())
                    })?;
                    // Local edits start from a rendered base TF so only the edit is new.
                    e.render(&base_lut, Strategy::Exact, coef)?;
                    row.exact_local_ms = time_changes(a.reps, |i| {
                        e.render_frame(&Lut::new(&local_edit(tf, i), &ctx), Strategy::Exact, coef)?;
                        Ok(())
                    })?;
                } else {
                    // Reported as – rather than ending the bench: the other columns stand.
                    note!(
                        "  {name} t={t}: exact skipped: its cache would not fit within the memory \
                         limit at this size"
                    );
                    row.exact_ms = f64::NAN;
                    row.exact_local_ms = f64::NAN;
                }
                row.distinct_polys = e.distinct_polys().unwrap_or(0);
                row.dictionary_pairs = e.dictionary_pairs().unwrap_or(0);
                note!(
                    "  {name} {} {}{} t={t}: exact {:.1} ms, decode {:.1} ms",
                    tf.name,
                    if shading { "shaded " } else { "" },
                    if smooth != Smoothing::None {
                        "median "
                    } else {
                        ""
                    },
                    row.exact_ms,
                    row.decode_ms
                );
                rows.push(row);
            }
        }
    }
    Ok(rows)
}

/// Every compositing mode on the lossless unshaded run image: the first frame (which builds
/// the mode's caches, e.g. the ray statistics) and the median global TF change after it.
fn bench_modes(
    vol: &Volume,
    name: &str,
    camera: &Camera,
    tfs: &[TransferFunction],
    reps: usize,
) -> Result<Vec<ModeRow>> {
    use runcast::modes::{Level, LocalMode, Mode, ModeRenderer};
    let runs = RunImage::build(vol, camera, &BuildOptions::default(), &no_progress)?;
    let ctx = LutContext::new(vol, runs.step_ratio);
    let (lo, hi) = vol.value_range();
    let at = |f: f64| lo + f * (hi - lo);
    let level = |a: f64, b: f64, mode| Level {
        min: at(a),
        max: at(b),
        mode,
    };
    let modes = [
        ("dvr", Mode::Dvr),
        ("mip", Mode::Mip { attenuated: false }),
        ("mip attenuated", Mode::Mip { attenuated: true }),
        ("minip", Mode::MinIp { attenuated: false }),
        ("average", Mode::Average { window: None }),
        ("xray", Mode::Xray),
        ("merge", Mode::Merge { weight: None }),
        ("intermix", Mode::Intermix),
        (
            "two-level",
            Mode::TwoLevel {
                levels: vec![
                    level(0.0, 0.3, LocalMode::Xray),
                    level(0.6, 1.0, LocalMode::Mip),
                ],
            },
        ),
    ];
    let mut rows = Vec::new();
    for tf in tfs {
        // TF B of merge and intermix: the other generated TF (or the same one, shifted).
        let tf2 = generated_tfs()
            .into_iter()
            .find(|t| t.name != tf.name)
            .unwrap_or_else(|| global_change(tf, 50));
        for (label, mode) in &modes {
            let mut r = ModeRenderer::new(runs.clone());
            let frame = |r: &mut ModeRenderer, i: usize| -> Result<()> {
                let b = mode
                    .needs_two()
                    .then(|| Lut::new(&global_change(&tf2, i), &ctx));
                r.render(mode, &Lut::new(&global_change(tf, i), &ctx), b.as_ref())?;
                Ok(())
            };
            let s = Instant::now();
            frame(&mut r, 0)?;
            let first_ms = s.elapsed().as_secs_f64() * 1e3;
            let change_ms = time_changes(reps, |i| frame(&mut r, i))?;
            note!(
                "  {name} {} {label}: first {first_ms:.1} ms, change {change_ms:.1} ms",
                tf.name
            );
            rows.push(ModeRow {
                dataset: name.into(),
                tf: tf.name.clone(),
                mode: label.to_string(),
                first_ms,
                change_ms,
            });
        }
    }
    Ok(rows)
}

fn print_modes(out: &mut Out, name: &str, rows: &[ModeRow]) -> Result<()> {
    let mut o = String::new();
    writeln!(o)?;
    writeln!(
        o,
        "## {name}: compositing modes (lossless run image, unshaded)"
    )?;
    writeln!(o)?;
    writeln!(o, "| TF | mode | first frame ms | TF change ms |")?;
    writeln!(o, "|---|---|---|---|")?;
    for r in rows {
        writeln!(
            o,
            "| {} | {} | {:.1} | {:.2} |",
            r.tf, r.mode, r.first_ms, r.change_ms
        )?;
    }
    out.print(&o)
}

fn print_table(
    out: &mut Out,
    name: &str,
    tf: &TransferFunction,
    vol: &Volume,
    rows: &[Row],
) -> Result<()> {
    let [x, y, z] = vol.dims();
    let mut o = String::new();
    writeln!(o)?;
    writeln!(
        o,
        "## {name} ({x}x{y}x{z} {}), TF '{}'",
        vol.scalar_type().name(),
        tf.name
    )?;
    writeln!(o)?;
    writeln!(
        o,
        "| mode | err | direct ms | samples ms | ratio greedy | ratio knots | decode ms | table ms | exact ms | exact local ms | PSNR dB | table PSNR dB | build s | MiB | paper: no compr. ms / ratio / with compr. ms / tables ms |"
    )?;
    writeln!(
        o,
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    )?;
    for r in rows {
        let mode = format!(
            "{}{}",
            if r.shaded { "shaded" } else { "unshaded" },
            if r.smoothed { " + median" } else { "" }
        );
        let opt = |v: Option<f64>, p: usize| v.map_or("–".to_string(), |v| format!("{v:.p$}"));
        let paper = r.paper.map_or("–".into(), |p| {
            format!(
                "{} / {} / {} / {}",
                p[0],
                p[1],
                p[2],
                if p[3].is_nan() {
                    "–".into()
                } else {
                    p[3].to_string()
                }
            )
        });
        writeln!(
            o,
            "| {mode} | {} | {:.1} | {} | {:.2} | {:.2} | {:.1} | {} | {} | {} | {} | {} | {:.2} | {:.1} | {paper} |",
            r.threshold,
            r.direct_ms,
            opt((!r.samples_ms.is_nan()).then_some(r.samples_ms), 1),
            r.ratio_greedy,
            r.ratio_knots,
            r.decode_ms,
            opt(r.table_ms, 1),
            opt((!r.exact_ms.is_nan()).then_some(r.exact_ms), 2),
            opt((!r.exact_local_ms.is_nan()).then_some(r.exact_local_ms), 2),
            if r.psnr_db.is_infinite() {
                "∞".into()
            } else {
                format!("{:.1}", r.psnr_db)
            },
            match r.table_psnr_db {
                Some(v) if v.is_infinite() => "∞".into(),
                v => opt(v, 1),
            },
            r.build_s,
            r.run_bytes as f64 / (1 << 20) as f64,
        )?;
    }
    out.print(&o)
}

/// Standard output for the tables. A reader that goes away (`runcast bench | head`) ends the
/// run, quietly (see `main`), unless the numbers also go to a JSON file: then the run goes on
/// to write it, and only the printing stops.
struct Out {
    keep_going: bool,
    closed: bool,
}

impl Out {
    fn print(&mut self, s: &str) -> Result<()> {
        if self.closed {
            return Ok(());
        }
        let mut o = std::io::stdout().lock();
        match o.write_all(s.as_bytes()).and_then(|()| o.flush()) {
            Ok(()) => Ok(()),
            Err(e) if self.keep_going => {
                self.closed = true;
                note!("runcast bench: standard output: {e}; the JSON file is still written");
                Ok(())
            }
            Err(e) => Err(anyhow::Error::new(e).context("writing the tables")),
        }
    }
}

fn machine_line() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    format!("{cpu}, {} threads", rayon::current_num_threads())
}
