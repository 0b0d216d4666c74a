//! Times the phases of a TF change: `cargo run --release --example profile -- VOLUME [THRESHOLD]`.
//! `PROFILE_SHADED=0.1` shades (with that shade error), `PROFILE_BUDGET=N` sets the exact
//! strategy's dictionary budget, `PROFILE_EXACT_ONLY=1` skips `decode`, `PROFILE_TF=opaque`
//! uses the mostly opaque TF, `PROFILE_ENCODER=knots` the knots encoder and
//! `PROFILE_LAZY=1` lazy shading; `PROFILE_EACH=1` prints every frame's time,
//! `PROFILE_REPS=N` repeats each local edit N times, `PROFILE_FIRST_ONLY=1` stops after the
//! first frame, `PROFILE_SIZE=N` renders N×N pixels (512 by default), `PROFILE_BUILDS=N`
//! builds the exact cache N times (each with its first frame) and prints the median;
//! `PROFILE_ZERO=N` times N bursts of edits that each start with a new set of transparent
//! values (`PROFILE_DEFER=1`: with filtered streams deferred to idle time).
mod common;

use runcast::engine::{Engine, Strategy};
use runcast::runimage::{BuildOptions, RunImage, no_progress};
use runcast::transfer::TransferFunction;
use runcast::{Camera, Lut, LutContext};

fn main() -> runcast::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).map_or("phantom:shepp-logan", |s| s.as_str());
    let t: u32 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(5);
    let vol = runcast::io::open(name, &Default::default())?;
    let side: u32 = std::env::var("PROFILE_SIZE")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(512);
    let cam = Camera {
        width: side,
        height: side,
        ..Camera::default()
    };
    let shaded: Option<f32> = std::env::var("PROFILE_SHADED")
        .ok()
        .and_then(|s| s.parse().ok());
    let lighting = shaded.map(|_| runcast::Lighting::default());
    let coef = lighting.as_ref().map(|l| runcast::engine::Coefficients {
        ambient: l.ambient,
        diffuse: l.diffuse,
        specular: l.specular,
    });
    let runs = RunImage::build(
        &vol,
        &cam,
        &BuildOptions {
            threshold: t,
            encoder: if std::env::var("PROFILE_ENCODER").is_ok_and(|s| s == "knots") {
                runcast::codec::Encoder::Knots
            } else {
                runcast::codec::Encoder::Greedy
            },
            shade_threshold: shaded.unwrap_or(0.0),
            lazy_shading: std::env::var("PROFILE_LAZY").is_ok_and(|s| s == "1"),
            settings: runcast::RenderSettings {
                shading: lighting,
                ..Default::default()
            },
            ..Default::default()
        },
        &no_progress,
    )?;
    println!(
        "build {:.3} s, ratio {:.2}",
        runs.stats.build_seconds,
        runs.stats.ratio()
    );
    let ctx = LutContext::new(&vol, runs.step_ratio);
    let mut e = Engine::new(runs);
    e.attach_volume(std::sync::Arc::new(vol.clone()));
    if let Some(b) = std::env::var("PROFILE_BUDGET")
        .ok()
        .and_then(|s| s.parse().ok())
    {
        e.set_dictionary_budget(b);
    }
    // The bench's two TFs: semi-transparent (default) or mostly opaque (PROFILE_TF=opaque).
    let opaque = std::env::var("PROFILE_TF").is_ok_and(|s| s == "opaque");
    let tf = |f: f64| TransferFunction {
        opacity: if std::env::var("PROFILE_TF").is_ok_and(|s| s == "dense") {
            vec![
                [0.0, 0.0],
                [0.15, 0.0],
                [0.3, 0.97 * f.min(1.0)],
                [1.0, 0.97 * f.min(1.0)],
            ]
        } else if opaque {
            vec![
                [0.0, 0.0],
                [0.15, 0.0],
                [0.3, 0.7 * f],
                [0.6, (0.9 * f).min(1.0)],
                [1.0, 1.0],
            ]
        } else {
            return common::semi(f);
        },
        ..common::semi(f)
    };
    let med = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        (v[v.len() / 2], v[0])
    };
    if let Some(n) = std::env::var("PROFILE_BUILDS")
        .ok()
        .and_then(|s| s.parse::<usize>().ok())
    {
        let lut = Lut::new(&tf(1.0), &ctx);
        let mut t = Vec::new();
        for i in 0..n {
            // A new budget drops the cache, so every frame builds it again.
            e.set_dictionary_budget(4096 - i % 2);
            let (_, st) = e.render_frame(&lut, Strategy::Exact, coef)?;
            t.push(st.seconds * 1e3);
        }
        println!("builds: median {:.2} ms", med(t).0);
        return Ok(());
    }
    if let Some(n) = std::env::var("PROFILE_ZERO")
        .ok()
        .and_then(|s| s.parse::<usize>().ok())
    {
        // Edits in bursts of four: the first moves the TF's first visible value (a new set of
        // transparent values), the other three change opacity only. Deferred, `idle` runs
        // between bursts, as the editor does while no edit comes.
        let defer = std::env::var("PROFILE_DEFER").is_ok_and(|s| s == "1");
        e.set_deferred_filters(defer);
        let (mut frames, mut idle) = (Vec::new(), Vec::new());
        for i in 0..n {
            let mut t = tf(1.0);
            t.opacity[1][0] += 0.01 * (i % 5) as f64;
            for k in 0..4 {
                t.opacity[2][1] *= 1.0 + 0.01 * k as f64;
                let (_, st) = e.render_frame(&Lut::new(&t, &ctx), Strategy::Exact, coef)?;
                if i > 0 {
                    frames.push(st.seconds * 1e3);
                }
            }
            let s = std::time::Instant::now();
            e.idle(&|| false)?;
            idle.push(s.elapsed().as_secs_f64() * 1e3);
        }
        let max = frames.iter().copied().fold(0.0, f64::max);
        println!(
            "bursts (deferred {defer}): frames median {:.2} ms, max {max:.2} ms; idle median {:.2} ms",
            med(frames).0,
            med(idle).0
        );
        return Ok(());
    }
    let only_exact = std::env::var_os("PROFILE_EXACT_ONLY").is_some();
    for s in [Strategy::Decode, Strategy::Exact] {
        if only_exact && s != Strategy::Exact {
            continue;
        }
        let (mut total, mut entries) = (Vec::new(), Vec::new());
        let mut last = Default::default();
        for i in 0..21 {
            let lut = Lut::new(&tf(0.8 + 0.02 * i as f64), &ctx);
            let (_, st) = e.render_frame(&lut, s, coef)?;
            if i > 0 {
                if std::env::var_os("PROFILE_EACH").is_some() {
                    eprintln!("frame {:.3} ms", st.seconds * 1e3);
                }
                total.push(st.seconds * 1e3);
                entries.push(st.entries_seconds * 1e3);
            } else {
                println!("{}: first frame {:.1} ms", s.name(), st.seconds * 1e3);
                if std::env::var_os("PROFILE_FIRST_ONLY").is_some() {
                    return Ok(());
                }
            }
            last = st;
        }
        let ((tm, tmin), (em, _)) = (med(total), med(entries));
        println!(
            "{}: median {tm:.2} ms (min {tmin:.2}), entries {em:.2} ms; {} entries, {} pixels, {} pieces",
            s.name(),
            last.entries_recomputed,
            last.pixels_recomposited,
            last.pieces_composited
        );
    }
    // Local edits: one control point moves a little (soft tissue, then bone range).
    let reps: usize = std::env::var("PROFILE_REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(21);
    for k in [2usize, 3] {
        let mut total = Vec::new();
        let mut last = Default::default();
        for i in 0..reps {
            let mut t = tf(1.0);
            t.opacity[k][0] += 0.005 * ((i % 6) as f64 - 2.5);
            let (_, st) = e.render_frame(&Lut::new(&t, &ctx), Strategy::Exact, coef)?;
            if i > 0 {
                total.push(st.seconds * 1e3);
            }
            last = st;
        }
        let (tm, tmin) = med(total);
        println!(
            "local edit of point {k}: median {tm:.2} ms (min {tmin:.2}); {} entries, {} pixels, {} pieces",
            last.entries_recomputed, last.pixels_recomposited, last.pieces_composited
        );
    }
    println!(
        "dictionary {:?} entries and {:?} pairs, POLYs of {:?}+ samples, cache {:.1} MB, last \
         frame's stream {:?}",
        e.distinct_polys(),
        e.dictionary_pairs(),
        e.dictionary_min_len(),
        e.cache_bytes() as f64 / 1e6,
        e.exact_stream()
    );
    Ok(())
}
