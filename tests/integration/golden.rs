use runcast::engine::{Coefficients, Engine, Strategy};
use runcast::runimage::{BuildOptions, RunImage, no_progress};
use runcast::transfer::Units;
use runcast::{
    Camera, DirectRenderer, Image, Lighting, Lut, LutContext, RenderSettings, Scalars,
    TransferFunction, Volume,
};
use std::path::PathBuf;

/// An axis-aligned orthographic view of a volume whose value depends on z only: every ray along
/// y meets the same constant value, so the pixel is the closed form c·(1 − (1 − α)^n) with n the
/// number of samples.
#[test]
fn closed_form_compositing() {
    let n = 21;
    let mut d = Vec::with_capacity(n * n * n);
    for z in 0..n {
        for _y in 0..n {
            for _x in 0..n {
                d.push(if z < n / 2 { 50u8 } else { 200 });
            }
        }
    }
    let v = Volume::new([n, n, n], [1.0; 3], Scalars::U8(d)).unwrap();
    let tf = TransferFunction {
        name: String::new(),
        units: Units::Data,
        opacity: vec![[0.0, 0.05], [255.0, 0.05]],
        color: vec![
            [0.0, 1.0, 0.0, 0.0],
            [100.0, 1.0, 0.0, 0.0],
            [150.0, 0.0, 0.0, 1.0],
            [255.0, 0.0, 0.0, 1.0],
        ],
        shading: None,
    };
    let cam = Camera {
        width: 64,
        height: 64,
        zoom: 1.8,
        ..Default::default()
    };
    let r = DirectRenderer::new(
        &v,
        &cam,
        &RenderSettings {
            ert: 1.0,
            ..Default::default()
        },
    )
    .unwrap();
    let lut = Lut::new(&tf, &LutContext::new(&v, 1.0));
    let img = r.render(&lut);
    let view = cam.view(v.extent()).unwrap();
    let mut checked = 0;
    for y in 0..64 {
        for x in 0..64 {
            let ray = view.ray(x, y);
            let span = r.sampler().span(&ray);
            let z = ray.origin.z;
            // Stay away from the step at z = 9.5 where trilinear blends the two values.
            if span.count == 0 || (z - 9.5).abs() < 1.5 || !(0.0..=20.0).contains(&z) {
                continue;
            }
            let a = 1.0 - 0.95f32.powi(span.count as i32);
            let p = img.pixels[(y * 64 + x) as usize];
            let want = if z < 9.5 {
                [a, 0.0, 0.0, a]
            } else {
                [0.0, 0.0, a, a]
            };
            for c in 0..4 {
                assert!(
                    (p[c] - want[c]).abs() < 1e-4,
                    "pixel {x},{y}: {p:?} vs {want:?}"
                );
            }
            checked += 1;
        }
    }
    assert!(checked > 500, "{checked}");
}

fn golden_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("tests/golden/{name}.png"))
}

/// The Shepp-Logan phantom at 128², by the direct ray caster, or from a run image (density
/// error 5, shade error 0.1) by one of the engine's strategies; shaded or not.
fn render_phantom(strategy: Option<Strategy>, shaded: bool) -> Image {
    let v = runcast::io::open("phantom:shepp-logan:96", &Default::default()).unwrap();
    let tf = runcast::transfer::preset("grey").unwrap();
    let cam = Camera {
        width: 128,
        height: 128,
        azimuth: 30.0,
        elevation: 20.0,
        ..Default::default()
    };
    let settings = RenderSettings {
        shading: shaded.then(Default::default),
        ..Default::default()
    };
    let Some(strategy) = strategy else {
        let r = DirectRenderer::new(&v, &cam, &settings).unwrap();
        return r.render(&Lut::new(
            &tf,
            &LutContext::new(&v, r.sampler().step_ratio()),
        ));
    };
    let opts = BuildOptions {
        threshold: 5,
        shade_threshold: 0.1,
        settings: settings.clone(),
        ..Default::default()
    };
    let runs = RunImage::build(&v, &cam, &opts, &no_progress).unwrap();
    let lut = Lut::new(&tf, &LutContext::new(&v, runs.step_ratio));
    let l = Lighting::default();
    let coef = Coefficients {
        ambient: l.ambient,
        diffuse: l.diffuse,
        specular: l.specular,
    };
    let mut e = Engine::new(runs);
    e.render(&lut, strategy, shaded.then_some(coef)).unwrap().0
}

/// A PNG's size and 8-bit RGBA pixels.
fn read_png(p: &std::path::Path) -> (u32, u32, Vec<u8>) {
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(p).unwrap()));
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgba, "{}", p.display());
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

/// Each renderer's phantom against its stored golden image (set RUNCAST_BLESS=1 to rewrite
/// them), and on one thread against several: threads must not change a pixel. The engine's
/// images come from a lossy run image, so a change to the codec, the shading or a strategy's
/// compositing shows here too.
/// Channels of a 128² image (of its 49152 colour channels) that may differ from its golden
/// image at all.
const MAX_OFF_CHANNELS: usize = 64;

#[test]
fn phantom_golden_images() {
    let pool = |n| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap()
    };
    // Four threads whatever the machine has, so the tiles are shared out even on one core.
    let (one, many) = (pool(1), pool(4));
    // Most levels a channel may be off by. Measured: 0 but for the exact strategy's, 2 in
    // 12 channels since its image was blessed.
    for (name, strategy, shaded, max_level) in [
        ("phantom-128", None, true, 1),
        ("phantom-128-exact", Some(Strategy::Exact), true, 3),
        ("phantom-128-table", Some(Strategy::Table), false, 1),
    ] {
        let a = many.install(|| render_phantom(strategy, shaded));
        let b = one.install(|| render_phantom(strategy, shaded));
        assert_eq!(a.max_diff(&b), 0.0, "{name}: one thread and four differ");
        let p = golden_path(name);
        if std::env::var_os("RUNCAST_BLESS").is_some() {
            a.save_png(&p, [0.0; 3]).unwrap();
        }
        let (w, h, golden) = read_png(&p);
        assert_eq!((w, h), (a.width, a.height), "{name}: golden image's size");
        let rgba = a.to_rgba8([0.0; 3]);
        let diffs: Vec<u8> = rgba
            .iter()
            .zip(&golden)
            .map(|(x, y)| x.abs_diff(*y))
            .collect();
        let worst = diffs.iter().max().copied().unwrap_or(0);
        let off = diffs.iter().filter(|&&d| d > 0).count();
        // Rounding lands a few channels a level or two off; a change to the picture moves
        // thousands of them (RUNCAST_BLESS=1 rewrites the image if the change was meant).
        assert!(
            worst <= max_level && off <= MAX_OFF_CHANNELS,
            "{name}: golden image differs by up to {worst}/255 in {off} channels \
             (at most {max_level}/255 in {MAX_OFF_CHANNELS})"
        );
    }
}
