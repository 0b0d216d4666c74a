use runcast::transfer::Units;
use runcast::{
    Camera, DirectRenderer, Image, Lut, LutContext, RenderSettings, Scalars, TransferFunction,
    Volume,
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

fn golden_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/golden/phantom-128.png")
}

fn render_phantom() -> Image {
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
        shading: Some(Default::default()),
        ..Default::default()
    };
    let r = DirectRenderer::new(&v, &cam, &settings).unwrap();
    r.render(&Lut::new(
        &tf,
        &LutContext::new(&v, r.sampler().step_ratio()),
    ))
}

fn read_png(p: &std::path::Path) -> Image {
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(p).unwrap()));
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    let mut img = Image::new(info.width, info.height);
    for (px, c) in img.pixels.iter_mut().zip(buf.chunks_exact(4)) {
        *px = [
            c[0] as f32 / 255.0,
            c[1] as f32 / 255.0,
            c[2] as f32 / 255.0,
            1.0,
        ];
    }
    img
}

/// The phantom against a stored golden image (set RUNCAST_BLESS=1 to rewrite it), and against
/// itself across runs: threads must not change a pixel.
#[test]
fn phantom_golden_image() {
    let a = render_phantom();
    let b = render_phantom();
    assert!(a.psnr(&b) >= 50.0, "nondeterministic: {} dB", a.psnr(&b));
    let p = golden_path();
    if std::env::var_os("RUNCAST_BLESS").is_some() {
        a.save_png(&p, [0.0; 3]).unwrap();
    }
    let golden = read_png(&p);
    let mut opaque = a.clone();
    let rgba = a.to_rgba8([0.0; 3]);
    for (px, c) in opaque.pixels.iter_mut().zip(rgba.chunks_exact(4)) {
        *px = [
            c[0] as f32 / 255.0,
            c[1] as f32 / 255.0,
            c[2] as f32 / 255.0,
            1.0,
        ];
    }
    let psnr = opaque.psnr(&golden);
    assert!(
        psnr >= 50.0,
        "golden image differs: {psnr} dB (RUNCAST_BLESS=1 rewrites it)"
    );
}
