//! Micro-benchmarks of the hot paths: the run codec and a TF change per strategy.
//! `cargo bench -p runcast`; `runcast bench` measures the paper's table on real data.

use runcast::codec::{Encoder, Width, decode, encode};
use runcast::engine::{Engine, Strategy};
use runcast::runimage::{BuildOptions, RunImage, no_progress};
use runcast::{Camera, Lut, LutContext};

fn main() {
    divan::main();
}

fn profile() -> Vec<i32> {
    (0..4096)
        .map(|i| (128.0 + 100.0 * (i as f64 / 40.0).sin() + ((i * 7919) % 5) as f64) as i32)
        .collect()
}

#[divan::bench(args = [0, 5])]
fn encode_greedy(t: u32) -> Vec<u8> {
    let d = profile();
    let mut out = Vec::new();
    encode(
        divan::black_box(&d),
        t,
        Width::U8,
        Encoder::Greedy,
        &mut out,
    );
    out
}

#[divan::bench(args = [0, 5])]
fn encode_knots(t: u32) -> Vec<u8> {
    let d = profile();
    let mut out = Vec::new();
    encode(divan::black_box(&d), t, Width::U8, Encoder::Knots, &mut out);
    out
}

#[divan::bench]
fn decode_stream(b: divan::Bencher) {
    let mut bytes = Vec::new();
    encode(&profile(), 5, Width::U8, Encoder::Greedy, &mut bytes);
    b.bench(|| decode(divan::black_box(&bytes), Width::U8, (0, 255), 1 << 20));
}

#[divan::bench(args = ["decode", "table", "exact"], sample_count = 20)]
fn tf_change(b: divan::Bencher, strategy: &str) {
    let vol = runcast::phantom::from_spec("shepp-logan:96", 1 << 24).unwrap();
    let cam = Camera {
        width: 192,
        height: 192,
        ..Default::default()
    };
    let runs = RunImage::build(
        &vol,
        &cam,
        &BuildOptions {
            threshold: 5,
            ..Default::default()
        },
        &no_progress,
    )
    .unwrap();
    let ctx = LutContext::new(&vol, runs.step_ratio);
    let mut e = Engine::new(runs);
    let s = Strategy::parse(strategy).unwrap();
    let mut tf = runcast::transfer::preset("grey").unwrap();
    let mut i = 0;
    b.bench_local(|| {
        // A new TF every frame, so no cached frame is reused.
        i += 1;
        tf.opacity[1][1] = 0.3 + 0.2 * ((i % 7) as f64 / 7.0);
        e.render(&Lut::new(&tf, &ctx), s, None).unwrap()
    });
}
