//! Times a compositing mode's TF changes on one volume:
//! `cargo run --release --example modes_profile -- VOLUME [MODE_JSON] [THRESHOLD]`.
//! The default mode is the bench's two-level (X-ray below 0.3 of the value range, MIP above
//! 0.6); `PROFILE_REPS=N` sets the frames timed, `PROFILE_SIZE=N` the image side (512). Merge
//! and intermix take A with its opacity doubled as TF B (`PROFILE_B=opaque`: the bench's opaque
//! TF, whose transparent values differ from A's). `PROFILE_SWITCH=1` renders DVR and the mode
//! in turn under the same TF, as a page whose user switches modes, and times both.
mod common;

use runcast::modes::{Level, LocalMode, Mode, ModeRenderer};
use runcast::runimage::{BuildOptions, RunImage, no_progress};
use runcast::{Camera, Lut, LutContext};

fn main() -> runcast::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).map_or("phantom:shepp-logan", |s| s.as_str());
    let vol = runcast::io::open(name, &Default::default())?;
    let (lo, hi) = vol.value_range();
    let at = |f: f64| lo + f * (hi - lo);
    let mode = match args.get(2) {
        Some(s) if !s.is_empty() => Mode::from_json(s)?,
        _ => Mode::TwoLevel {
            levels: vec![
                Level {
                    min: at(0.0),
                    max: at(0.3),
                    mode: LocalMode::Xray,
                },
                Level {
                    min: at(0.6),
                    max: at(1.0),
                    mode: LocalMode::Mip,
                },
            ],
        },
    };
    let threshold: u32 = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(0);
    let env = |k: &str, d: usize| {
        std::env::var(k)
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(d)
    };
    let side = env("PROFILE_SIZE", 512) as u32;
    let cam = Camera {
        width: side,
        height: side,
        ..Camera::default()
    };
    let opts = BuildOptions {
        threshold,
        ..Default::default()
    };
    let runs = RunImage::build(&vol, &cam, &opts, &no_progress)?;
    let ctx = LutContext::new(&vol, runs.step_ratio);
    let tf = common::semi;
    let mut r = ModeRenderer::new(runs);
    let reps = env("PROFILE_REPS", 21);
    if env("PROFILE_SWITCH", 0) == 1 {
        let lut = Lut::new(&tf(1.0), &ctx);
        let b = mode.needs_two().then(|| Lut::new(&tf(2.0), &ctx));
        let (mut dvr, mut other) = (Vec::new(), Vec::new());
        for i in 0..=2 * reps {
            let m = if i % 2 == 0 { &Mode::Dvr } else { &mode };
            let s = std::time::Instant::now();
            r.render(m, &lut, b.as_ref())?;
            let ms = s.elapsed().as_secs_f64() * 1e3;
            // The first of each is the first frame, not a switch.
            if i > 1 {
                if i % 2 == 0 { &mut dvr } else { &mut other }.push(ms);
            }
        }
        for (name, t) in [("dvr", &mut dvr), (mode.name(), &mut other)] {
            t.sort_by(f64::total_cmp);
            println!(
                "switch to {name}: median {:.2} ms (min {:.2}) over {} switches",
                t[t.len() / 2],
                t[0],
                t.len()
            );
        }
        return Ok(());
    }
    let mut t = Vec::with_capacity(reps);
    for i in 0..=reps {
        let f = 0.8 + 0.4 * (i % 7) as f64 / 7.0;
        let lut = Lut::new(&tf(f), &ctx);
        // Merge and intermix: TF B is A with its opacity doubled.
        let b = mode.needs_two().then(|| {
            let mut t = tf(2.0 * f);
            if std::env::var("PROFILE_B").is_ok_and(|s| s == "opaque") {
                t.opacity = vec![[0.0, 0.0], [0.15, 0.0], [0.3, 0.7], [0.6, 0.9], [1.0, 1.0]];
            }
            Lut::new(&t, &ctx)
        });
        let s = std::time::Instant::now();
        r.render(&mode, &lut, b.as_ref())?;
        if i > 0 {
            t.push(s.elapsed().as_secs_f64() * 1e3);
        }
    }
    t.sort_by(f64::total_cmp);
    println!(
        "{}: median {:.2} ms (min {:.2}) over {reps} TF changes; caches {:.1} MB beside the \
         run image's {:.1} MB",
        mode.name(),
        t[t.len() / 2],
        t[0],
        (r.cache_bytes() + r.engine().cache_bytes()) as f64 / 1e6,
        r.runs().stats.total_bytes() as f64 / 1e6
    );
    Ok(())
}
