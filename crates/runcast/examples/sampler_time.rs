//! Times the sampler alone over every ray of the default 512² view, on one thread:
//! `cargo run --release --example sampler_time -- VOLUME [REPS]`.
use runcast::Camera;
use runcast::sampler::Sampler;

fn main() -> runcast::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).map_or("phantom:shepp-logan", |s| s.as_str());
    let reps: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(5);
    let vol = runcast::io::open(name, &Default::default())?;
    let cam = Camera {
        width: 512,
        height: 512,
        ..Camera::default()
    };
    let view = cam.view(vol.extent())?;
    let s = Sampler::new(&vol, None)?;
    let mut best = f64::INFINITY;
    let mut sum = 0f64;
    let mut n = 0u64;
    let mut out = Vec::new();
    for _ in 0..reps {
        let t = std::time::Instant::now();
        n = 0;
        for y in 0..512 {
            for x in 0..512 {
                let ray = view.ray(x, y);
                let span = s.span(&ray);
                out.clear();
                s.samples(&ray, span, &mut out);
                n += out.len() as u64;
                sum += out.iter().map(|&v| v as f64).sum::<f64>();
            }
        }
        best = best.min(t.elapsed().as_secs_f64());
    }
    println!(
        "{n} samples, best {:.1} ms, {:.2} ns/sample (checksum {sum:.6e})",
        best * 1e3,
        best * 1e9 / n as f64
    );
    Ok(())
}
