use crate::shared_data;
use runcast::engine::{Engine, Strategy};
use runcast::runimage::{BuildOptions, RunImage, no_progress};
use runcast::{Camera, Lut, LutContext, ScalarType, TransferFunction};

fn open(p: &std::path::Path) -> runcast::Volume {
    runcast::io::open(p.to_str().unwrap(), &Default::default()).unwrap()
}

#[test]
fn nrrd_detached_cthead() {
    let Some(p) = shared_data("cthead.nhdr") else {
        return;
    };
    let v = open(&p);
    assert_eq!(v.dims(), [256, 256, 113]);
    assert_eq!(v.scalar_type(), ScalarType::U16);
    assert_eq!(v.spacing(), [1.0, 1.0, 2.0]);
    assert_eq!(v.value_range(), (0.0, 3272.0));
}

#[test]
fn nrrd_gzip_bonsai() {
    let Some(p) = shared_data("bonsai.nrrd") else {
        return;
    };
    let v = open(&p);
    assert_eq!(v.dims(), [256, 256, 256]);
    let h = v.histogram(256);
    let zeros = h.counts[0] as f64 / v.voxel_count() as f64;
    assert!((zeros - 0.80).abs() < 0.03, "{zeros}");
}

#[test]
fn raw_by_name_neghip() {
    let Some(p) = shared_data("neghip_64x64x64_uint8.raw") else {
        return;
    };
    let v = open(&p);
    assert_eq!(v.dims(), [64, 64, 64]);
    let runcast::Scalars::U8(d) = v.scalars() else {
        panic!("not u8")
    };
    let zeros = d.iter().filter(|&&x| x == 0).count() as f64 / d.len() as f64;
    let mean = d.iter().map(|&x| x as f64).sum::<f64>() / d.len() as f64;
    assert!(
        (zeros - 0.54).abs() < 0.01 && (mean - 18.4).abs() < 0.1,
        "{zeros} {mean}"
    );
}

/// `exact` equals `decode` within 1/255 on real data under random TFs, and keeps doing so
/// through a sequence of local edits with partial updates.
#[test]
fn exact_equals_decode_on_real_data() {
    for name in ["neghip_64x64x64_uint8.raw", "cthead.nhdr"] {
        let Some(p) = shared_data(name) else { return };
        let v = open(&p);
        let cam = Camera {
            width: 96,
            height: 96,
            azimuth: 40.0,
            elevation: 10.0,
            ..Default::default()
        };
        for threshold in [0, 5] {
            let runs = RunImage::build(
                &v,
                &cam,
                &BuildOptions {
                    threshold,
                    ..Default::default()
                },
                &no_progress,
            )
            .unwrap();
            let ctx = LutContext::new(&v, runs.step_ratio);
            let mut e = Engine::new(runs);
            let mut seed = 12345u64;
            let mut rnd = || {
                seed = seed
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (seed >> 33) as f64 / (1u64 << 31) as f64
            };
            let mut tf = TransferFunction {
                name: String::new(),
                units: runcast::transfer::Units::Relative,
                opacity: vec![],
                color: vec![[0.0, rnd(), rnd(), rnd()], [1.0, rnd(), rnd(), rnd()]],
                shading: None,
            };
            // Six random TFs, then twelve local edits of the last: one point moved within
            // its neighbours, as a drag does.
            for k in 0..18 {
                if k < 6 {
                    let mut pts: Vec<[f64; 2]> = (0..5).map(|_| [rnd(), rnd() * 0.5]).collect();
                    pts.sort_by(|a, b| a[0].total_cmp(&b[0]));
                    tf.opacity = pts;
                } else {
                    let i = 1 + k % 3;
                    let (lo, hi) = (tf.opacity[i - 1][0], tf.opacity[i + 1][0]);
                    tf.opacity[i] = [lo + (hi - lo) * rnd(), rnd() * 0.6];
                }
                let lut = Lut::new(&tf, &ctx);
                let (x, _) = e.render(&lut, Strategy::Exact, None).unwrap();
                let (d, _) = e.render(&lut, Strategy::Decode, None).unwrap();
                assert!(
                    x.max_diff(&d) <= 1.0 / 255.0,
                    "{name} t={threshold}, TF {k}: {}",
                    x.max_diff(&d)
                );
            }
        }
    }
}
