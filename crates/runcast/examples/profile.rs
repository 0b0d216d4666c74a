//! Times the phases of a TF change: `cargo run --release --example profile -- VOLUME [THRESHOLD]`.
use runcast::engine::{Engine, Strategy};
use runcast::runimage::{BuildOptions, RunImage, no_progress};
use runcast::transfer::{TransferFunction, Units};
use runcast::{Camera, Lut, LutContext};

fn main() -> runcast::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).map_or("phantom:shepp-logan", |s| s.as_str());
    let t: u32 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(5);
    let vol = runcast::io::open(name, &Default::default())?;
    let cam = Camera::default();
    let runs = RunImage::build(
        &vol,
        &cam,
        &BuildOptions {
            threshold: t,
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
    let tf = |f: f64| TransferFunction {
        name: String::new(),
        units: Units::Relative,
        opacity: vec![
            [0.0, 0.0],
            [0.08, 0.0],
            [0.3, 0.02 * f],
            [0.6, 0.06 * f],
            [1.0, 0.12 * f],
        ],
        color: vec![[0.0, 0.9, 0.4, 0.2], [1.0, 1.0, 1.0, 1.0]],
        shading: None,
    };
    for s in [Strategy::Decode, Strategy::Exact] {
        for i in 0..8 {
            let lut = Lut::new(&tf(0.8 + 0.05 * i as f64), &ctx);
            let (_, st) = e.render(&lut, s, None)?;
            println!(
                "{} {:.2} ms entries {} ({:.2} ms) pixels {}",
                s.name(),
                st.seconds * 1e3,
                st.entries_recomputed,
                st.entries_seconds * 1e3,
                st.pixels_recomposited
            );
        }
    }
    // Local edits: one control point moves a little (soft tissue, then bone range).
    for k in [2usize, 3] {
        for i in 0..6 {
            let mut t = tf(1.0);
            t.opacity[k][0] += 0.005 * (i as f64 - 2.5);
            let (_, st) = e.render(&Lut::new(&t, &ctx), Strategy::Exact, None)?;
            println!(
                "local edit of point {k}: {:.2} ms entries {} pixels {}",
                st.seconds * 1e3,
                st.entries_recomputed,
                st.pixels_recomposited
            );
        }
    }
    println!("distinct polys {:?}", e.distinct_polys());
    Ok(())
}
