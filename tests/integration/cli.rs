use crate::tmp;
use std::process::Command;

fn runcast(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_runcast"))
        .args(args)
        .output()
        .expect("run runcast");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A PNG's size and 8-bit pixels (RGBA for the images `render` writes).
fn decode_png(bytes: &[u8]) -> (u32, u32, Vec<u8>) {
    let dec = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgba);
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

/// Bad input: a clear one-line error and a non-zero exit, never a panic.
fn fails_cleanly(args: &[&str], needle: &str) {
    let (ok, _, err) = runcast(args);
    assert!(!ok, "{args:?} should fail");
    assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
    assert!(
        err.contains(needle),
        "{args:?}: expected '{needle}' in: {err}"
    );
    assert_eq!(
        err.trim().lines().count(),
        1,
        "{args:?}: error is not one line: {err}"
    );
}

/// Lazy shading in the two-TF modes: the same image as shades kept exactly in runs.
#[test]
fn merge_and_intermix_take_lazy_shading() {
    for mode in ["merge", "intermix"] {
        let (lazy, kept) = (
            tmp(&format!("{mode}-lazy.png")),
            tmp(&format!("{mode}-kept.png")),
        );
        for (flag, out) in [
            (["--lazy-shading", "--shade"], &lazy),
            (["--shade-threshold=0", "--shade"], &kept),
        ] {
            let (ok, _, err) = runcast(&[
                "render",
                "phantom:shepp-logan:24",
                "--size",
                "24",
                "--mode",
                mode,
                "--tf2",
                "grey",
                "--strategy",
                "exact",
                flag[0],
                flag[1],
                "-o",
                out.to_str().unwrap(),
            ]);
            assert!(ok, "{mode} {}: {err}", flag[0]);
        }
        let pixels = |p: &std::path::Path| {
            let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(p).unwrap()));
            let mut r = dec.read_info().unwrap();
            let mut buf = vec![0; r.output_buffer_size().unwrap()];
            r.next_frame(&mut buf).unwrap();
            buf
        };
        let (a, b) = (pixels(&lazy), pixels(&kept));
        assert!(a.iter().any(|&x| x > 0), "{mode}: a black image");
        let worst = a.iter().zip(&b).map(|(x, y)| x.abs_diff(*y)).max();
        assert!(
            worst <= Some(1),
            "{mode}: lazy and kept shades differ by {worst:?}"
        );
    }
}

/// `--transparent`: the PNG's alpha is the image's opacity, clear around the volume.
#[test]
fn renders_with_a_transparent_background() {
    let out = tmp("transparent.png");
    let (ok, _, err) = runcast(&[
        "render",
        "phantom:shepp-logan:32",
        "--size",
        "24",
        "--tf",
        "grey",
        "--transparent",
        "-o",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&out).unwrap()));
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    r.next_frame(&mut buf).unwrap();
    let alpha: Vec<u8> = buf.chunks_exact(4).map(|c| c[3]).collect();
    assert_eq!(alpha[0], 0, "the corner is not clear");
    assert!(
        alpha[12 * 24 + 12] > 100,
        "the centre is clear: {}",
        alpha[12 * 24 + 12]
    );
}

#[test]
fn renders_the_phantom() {
    let out = tmp("phantom.png");
    let (ok, _, err) = runcast(&[
        "render",
        "phantom:shepp-logan:64",
        "--size",
        "96x80",
        "--tf",
        "grey",
        "--shade",
        "-o",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let (w, h, px) = decode_png(&std::fs::read(&out).unwrap());
    assert_eq!((w, h), (96, 80));
    // The phantom fills the middle of the view (984 of its 7680 pixels measured lit past
    // 16/255); the corners are the black background.
    let lit = px
        .chunks_exact(4)
        .filter(|p| p[..3].iter().any(|&c| c > 16))
        .count();
    assert!(
        (600..=2000).contains(&lit),
        "{lit} of {} pixels are lit",
        w * h
    );
    assert_eq!(px[..4], [0, 0, 0, 255], "the corner is not the background");
}

/// Camera flags given beside a camera file replace its fields: the file's zoom with the
/// flag's azimuth is the image of both as flags.
#[test]
fn camera_flags_replace_the_camera_files_fields() {
    let cam = tmp("cam.json");
    std::fs::write(&cam, r#"{"azimuth": 30, "zoom": 2}"#).unwrap();
    let png = |extra: &[&str]| {
        let out = tmp("cam.png");
        let mut args = vec!["render", "phantom:shepp-logan:32", "--size", "40x24"];
        args.extend(extra);
        args.extend(["-o", out.to_str().unwrap()]);
        let (ok, _, err) = runcast(&args);
        assert!(ok, "{err}");
        std::fs::read(&out).unwrap()
    };
    let file = png(&["--camera", cam.to_str().unwrap(), "--azimuth", "90"]);
    assert_eq!(file, png(&["--zoom", "2", "--azimuth", "90"]));
    assert_ne!(file, png(&["--camera", cam.to_str().unwrap()]));
}

/// Every mode samples the volume by default, or renders from a lossless run image with
/// `--strategy exact`: the same samples, so the same picture.
#[test]
fn modes_render_from_the_volume_or_a_run_image_alike() {
    for mode in runcast::modes::Mode::NAMES
        .into_iter()
        .filter(|&m| m != "dvr")
    {
        let png = |strategy: &str| {
            let out = tmp(&format!("mode-{mode}-{strategy}.png"));
            let mut args = vec![
                "render",
                "phantom:shepp-logan:32",
                "--size",
                "24x20",
                "--mode",
                mode,
                "--strategy",
                strategy,
                "-o",
                out.to_str().unwrap(),
            ];
            if matches!(mode, "merge" | "intermix") {
                args.extend(["--tf2", "ct-bone"]);
            }
            // Two-level without its levels is refused (it would be dvr).
            if mode == "two-level" {
                args.extend([
                    "--mode-params",
                    r#"{"mode":"two-level","levels":[{"min":0,"max":40,"mode":"mip"}]}"#,
                ]);
            }
            // Average shows the mean through its window, and refuses a TF.
            if mode != "average" {
                args.extend(["--tf", "grey"]);
            }
            let (ok, _, err) = runcast(&args);
            assert!(ok, "{mode} {strategy}: {err}");
            std::fs::read(&out).unwrap()
        };
        let (direct, exact) = (png("direct"), png("exact"));
        // Merge and intermix composite TF A and B from the exact cache: within 1/255 of
        // the walk, which a PNG level may show.
        if !matches!(mode, "merge" | "intermix") {
            assert_eq!(direct, exact, "{mode}");
        }
        let ((dw, dh, d), (ew, eh, e)) = (decode_png(&direct), decode_png(&exact));
        assert_eq!((dw, dh, ew, eh), (24, 20, 24, 20), "{mode}");
        assert!(
            d.chunks_exact(4).any(|p| p[..3] != [0; 3]),
            "{mode}: a black image"
        );
        let worst = d.iter().zip(&e).map(|(x, y)| x.abs_diff(*y)).max();
        assert!(
            worst <= Some(1),
            "{mode}: the volume's and the run image's differ by {worst:?}"
        );
    }
}

#[test]
fn info_prints_the_volume() {
    let (ok, out, err) = runcast(&["info", "phantom:marschner-lobb:16"]);
    assert!(ok, "{err}");
    assert!(
        out.contains("16 x 16 x 16") && out.contains("float32"),
        "{out}"
    );
}

#[test]
fn bad_inputs_are_clear_errors() {
    let dir = tmp("bad");
    std::fs::create_dir_all(&dir).unwrap();
    let p = |n: &str| dir.join(n).to_string_lossy().into_owned();
    std::fs::write(p("short_4x4x4_uint8.raw"), [0u8; 63]).unwrap();
    fails_cleanly(&["info", &p("short_4x4x4_uint8.raw")], "needs 64 bytes");
    std::fs::write(p("noname.raw"), [0u8; 8]).unwrap();
    fails_cleanly(&["info", &p("noname.raw")], "--dims");
    fails_cleanly(
        &[
            "info",
            &p("noname.raw"),
            "--dims",
            "2,2,2",
            "--type",
            "complex",
        ],
        "unknown --type",
    );
    fails_cleanly(
        &[
            "info",
            &p("noname.raw"),
            "--dims",
            "100000,100000,100000",
            "--type",
            "uint8",
        ],
        // The file's size is what is wrong first, whatever the voxel limit says.
        "needs 1000000000000000 bytes, the file has 8",
    );
    fails_cleanly(&["info", &p("missing.nrrd")], "missing.nrrd");
    std::fs::write(
        p("t.nrrd"),
        b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 4 4\nencoding: raw\n\n1234",
    )
    .unwrap();
    fails_cleanly(&["info", &p("t.nrrd")], "truncated");
    std::fs::write(
        p("u.nrrd"),
        b"NRRD0004\ntype: complex\ndimension: 3\nsizes: 1 1 1\nencoding: raw\n\n1",
    )
    .unwrap();
    fails_cleanly(&["info", &p("u.nrrd")], "complex");
    std::fs::write(
        p("z.nrrd"),
        b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 0 4 4\nencoding: raw\n\n",
    )
    .unwrap();
    fails_cleanly(&["info", &p("z.nrrd")], "zero");
    std::fs::write(
        p("o.nrrd"),
        b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 18446744073709551615 2 2\nencoding: raw\n\n",
    )
    .unwrap();
    fails_cleanly(&["info", &p("o.nrrd")], "too large");
    fails_cleanly(&["view", "phantom:shepp-logan:8", "--up", "0,0"], "three");
    fails_cleanly(&["view", "phantom:shepp-logan:8", "--up", "0,0,0"], "up");
    std::fs::write(
        p("hdr.nrrd"),
        b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: raw\n\n01234567",
    )
    .unwrap();
    fails_cleanly(
        &["info", &p("hdr.nrrd"), "--dims", "2,2,2", "--type", "uint8"],
        "gives its own dimensions",
    );
    fails_cleanly(
        &[
            "render",
            "phantom:shepp-logan:8",
            "--mode",
            "two-level",
            "-o",
            &p("tl.png"),
        ],
        "needs its levels",
    );
    fails_cleanly(
        &["view", "phantom:shepp-logan:8", "--size", "4096"],
        "--max-size",
    );
    fails_cleanly(
        &[
            "view",
            "phantom:shepp-logan:8",
            "--direct",
            "--threshold",
            "2",
        ],
        "--direct",
    );
    fails_cleanly(
        &["view", "phantom:shepp-logan:8", "--background", "2,0,0"],
        "0..1",
    );
    fails_cleanly(
        &["view", "phantom:shepp-logan:8", "--tf2", "nonesuch"],
        "nonesuch",
    );
    std::fs::write(p("bad.json"), b"{\"opacity\": [[0, 7]]}").unwrap();
    fails_cleanly(
        &[
            "render",
            "phantom:shepp-logan:8",
            "--tf",
            &p("bad.json"),
            "-o",
            &p("x.png"),
        ],
        "opacity",
    );
    fails_cleanly(
        &[
            "render",
            "phantom:shepp-logan:8",
            "--tf",
            "nope",
            "-o",
            &p("x.png"),
        ],
        "preset",
    );
    fails_cleanly(
        &[
            "render",
            "phantom:shepp-logan:8",
            "--size",
            "0x10",
            "-o",
            &p("x.png"),
        ],
        "image size",
    );
    fails_cleanly(
        &["render", "phantom:shepp-logan:100000", "-o", &p("x.png")],
        "phantom size",
    );
}

/// `runcast bench | head`: a reader of the tables that goes away ends the run quietly (exit
/// 0, no panic); with `--json` the run goes on and writes the file.
#[test]
fn bench_stops_quietly_when_its_reader_goes_away() {
    use std::process::Stdio;
    let json = tmp("bench-closed-stdout.json");
    let _ = std::fs::remove_file(&json);
    let base = [
        "bench",
        "phantom:marschner-lobb:16",
        "--size",
        "24",
        "--reps",
        "1",
        "--unshaded-only",
        "--thresholds",
        "5",
    ];
    for with_json in [false, true] {
        let mut args: Vec<&str> = base.to_vec();
        if with_json {
            args.extend(["--json", json.to_str().unwrap()]);
        }
        let mut child = Command::new(env!("CARGO_BIN_EXE_runcast"))
            .args(&args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("run runcast");
        // Closed before the first line is written, so that write fails, every time.
        drop(child.stdout.take());
        let out = child.wait_with_output().expect("wait for runcast");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
        assert!(out.status.success(), "{args:?}: {:?} {err}", out.status);
        assert_eq!(json.exists(), with_json, "{args:?}: {err}");
    }
    // A full disk is an error, not the end of a reader.
    fails_on_a_full_disk(&base, "writing the tables");
}

#[test]
fn info_to_a_full_disk_is_an_error() {
    fails_on_a_full_disk(&["info", "phantom:marschner-lobb:16"], "writing the volume");
}

/// `args` with standard output on a full disk: a clear error and a non-zero exit, no panic.
fn fails_on_a_full_disk(args: &[&str], needle: &str) {
    let Ok(full) = std::fs::OpenOptions::new().write(true).open("/dev/full") else {
        eprintln!("skipping: no /dev/full");
        return;
    };
    let out = Command::new(env!("CARGO_BIN_EXE_runcast"))
        .args(args)
        .stdout(full)
        .output()
        .expect("run runcast");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains(needle),
        "{args:?}: {err}"
    );
    assert!(!err.contains("panicked"), "{args:?}: {err}");
}

#[test]
fn outputs_never_overwrite_inputs_or_foreign_files() {
    let vol = tmp("keep_8x8x8_uint8.raw");
    std::fs::write(&vol, [9u8; 512]).unwrap();
    let tf = tmp("keep-tf.json");
    std::fs::write(&tf, r#"{"opacity":[[0,0],[255,1]]}"#).unwrap();
    let (v, t) = (vol.to_str().unwrap(), tf.to_str().unwrap());
    fails_cleanly(&["render", v, "--size", "8", "-o", v], "is also an input");
    fails_cleanly(
        &[
            "render",
            "phantom:shepp-logan:8",
            "--size",
            "8",
            "--tf",
            t,
            "-o",
            t,
        ],
        "is also an input",
    );
    let args = ["bench", "phantom:shepp-logan:8", "--size", "8", "--tf", t];
    let bench = |json: &str| {
        let mut a = args.to_vec();
        a.extend([
            "--unshaded-only",
            "--thresholds",
            "0",
            "--reps",
            "1",
            "--json",
            json,
        ]);
        a.iter().map(|s| s.to_string()).collect::<Vec<_>>()
    };
    let a = bench(t);
    fails_cleanly(
        &a.iter().map(|s| s.as_str()).collect::<Vec<_>>(),
        "is also an input",
    );
    // A file of another kind (a data file a header points to, say) is not replaced either.
    fails_cleanly(
        &["render", "phantom:shepp-logan:8", "--size", "8", "-o", v],
        "is not a PNG image",
    );
    assert_eq!(std::fs::read(&vol).unwrap(), [9u8; 512]);
    assert_eq!(
        std::fs::read_to_string(&tf).unwrap(),
        r#"{"opacity":[[0,0],[255,1]]}"#
    );
    // A data file a header points to, even one that happens to start like a PNG image.
    let data = tmp("pngish.raw");
    let mut bytes = b"\x89PNG\r\n\x1a\n".to_vec();
    bytes.resize(512, 7);
    std::fs::write(&data, &bytes).unwrap();
    let header = data.with_file_name("detached.nhdr");
    std::fs::write(
        &header,
        "NRRD0004\ntype: uint8\ndimension: 3\nsizes: 8 8 8\nencoding: raw\ndata file: pngish.raw\n\n",
    )
    .unwrap();
    let (h, d) = (header.to_str().unwrap(), data.to_str().unwrap());
    fails_cleanly(&["render", h, "--size", "8", "-o", d], "is also an input");
    assert_eq!(std::fs::read(&data).unwrap(), bytes);
    // A folder is not a file name.
    let dir = data.parent().unwrap().to_str().unwrap();
    fails_cleanly(
        &["render", "phantom:shepp-logan:8", "-o", dir],
        "is a folder",
    );
    // What the command wrote before is replaced.
    let png = tmp("again.png");
    let p = png.to_str().unwrap();
    for _ in 0..2 {
        let (ok, _, err) = runcast(&["render", "phantom:shepp-logan:8", "--size", "8", "-o", p]);
        assert!(ok, "{err}");
    }
    let json = tmp("again.json");
    let a = bench(json.to_str().unwrap());
    for _ in 0..2 {
        let (ok, _, err) = runcast(&a.iter().map(|s| s.as_str()).collect::<Vec<_>>());
        assert!(ok, "{err}");
    }
}

#[test]
fn bench_takes_a_one_point_tf_and_a_camera_file_keeps_its_size() {
    let tf = tmp("one-point.json");
    std::fs::write(&tf, r#"{"opacity":[[100,0.5]]}"#).unwrap();
    let (ok, _, err) = runcast(&[
        "bench",
        "phantom:shepp-logan:16",
        "--size",
        "16",
        "--tf",
        tf.to_str().unwrap(),
        "--unshaded-only",
        "--thresholds",
        "0",
        "--reps",
        "1",
    ]);
    assert!(ok && !err.contains("panicked"), "{err}");
    let cam = tmp("cam-size.json");
    std::fs::write(&cam, r#"{"width":24,"height":10}"#).unwrap();
    let png = tmp("cam-size.png");
    let (ok, _, err) = runcast(&[
        "render",
        "phantom:shepp-logan:16",
        "--camera",
        cam.to_str().unwrap(),
        "-o",
        png.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let bytes = std::fs::read(&png).unwrap();
    // The IHDR's width and height.
    assert_eq!(&bytes[16..24], &[0, 0, 0, 24, 0, 0, 0, 10]);
    // bench too.
    let (ok, out, err) = runcast(&[
        "bench",
        "phantom:shepp-logan:16",
        "--camera",
        cam.to_str().unwrap(),
        "--unshaded-only",
        "--thresholds",
        "0",
        "--reps",
        "1",
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("image 24x10"), "{out}");
}

#[test]
fn options_that_do_not_apply_are_refused() {
    let png = tmp("strategy.png");
    let png = png.to_str().unwrap();
    fails_cleanly(
        &[
            "render",
            "phantom:shepp-logan:16",
            "--mode",
            "mip",
            "--strategy",
            "decode",
            "-o",
            png,
        ],
        "are for dvr",
    );
    fails_cleanly(
        &[
            "bench",
            "phantom:shepp-logan:16",
            "phantom:shepp-logan:8",
            "--dims",
            "2,2,2",
        ],
        "describe one volume",
    );
    fails_cleanly(
        &["view", "--dims", "2,2,2", "--type", "uint8"],
        "without a volume",
    );
    fails_cleanly(
        &[
            "info",
            "phantom:shepp-logan:8",
            "--dims",
            "2,2,2",
            "--type",
            "uint8",
        ],
        "raw layout was given",
    );
    fails_cleanly(
        &["info", "phantom:shepp-logan:8", "--series", "1"],
        "DICOM series was chosen",
    );
    let named = tmp("named_2x2x2_uint8.raw");
    std::fs::write(&named, [0u8; 8]).unwrap();
    fails_cleanly(
        &["info", named.to_str().unwrap(), "--header-bytes", "4"],
        "raw layout",
    );
    // Options that would do nothing here.
    let r = |extra: &[&str], needle: &str| {
        let mut a = vec!["render", "phantom:shepp-logan:8", "--size", "8", "-o", png];
        a.extend(extra);
        fails_cleanly(&a, needle);
    };
    r(&["--threshold", "5"], "run image option");
    r(&["--smooth", "median3"], "run image option");
    r(&["--ambient", "0.5"], "add --shade");
    r(&["--light", "1,0,0"], "add --shade");
    r(&["--strategy", "exact", "--lazy-shading"], "add --shade");
    r(
        &["--strategy", "exact", "--shade-threshold", "0.2"],
        "add --shade",
    );
    r(
        &["--strategy", "samples", "--threshold", "5"],
        "keeps every sample",
    );
    r(&["--mode", "mip", "--shade"], "ignores shading");
    r(&["--mode", "xray", "--threshold", "5"], "run image option");
    r(&["--mode", "mip", "--tf2", "grey"], "takes one TF");
    r(&["--mode", "xray", "--ert", "0.5"], "looks at every sample");
    // The volume options are the same in every command.
    let raw = tmp("view-raw.bin");
    std::fs::write(&raw, [0u8; 7]).unwrap();
    let raw = raw.to_str().unwrap();
    for cmd in ["info", "view", "bench"] {
        fails_cleanly(
            &[cmd, raw, "--dims", "2,2,2", "--type", "uint8"],
            "needs 8 bytes",
        );
    }
}

#[test]
fn values_out_of_range_are_clear_errors() {
    let out = tmp("never.png");
    let o = out.to_str().unwrap();
    let r = |extra: &[&str], needle: &str| {
        let mut a = vec!["render", "phantom:shepp-logan:8", "--size", "8", "-o", o];
        a.extend(extra);
        fails_cleanly(&a, needle);
    };
    r(&["--background", "nan,0,0"], "--background");
    r(&["--tf", "ct_bone"], "did you mean the preset ct-bone");
    r(
        &["--mode", "mip", "--mode-params", r#"{"mode":"minip"}"#],
        "disagree",
    );
    r(&["--spacing", "1e-44,1,1"], "at least");
    // A wrong second volume is found before the first one's work: no table is printed.
    let bench = [
        "bench",
        "phantom:shepp-logan:8",
        "/no/such/volume.nrrd",
        "--size",
        "8",
    ];
    fails_cleanly(&bench, "opening /no/such/volume.nrrd");
    let (_, table, _) = runcast(&bench);
    assert!(
        table.is_empty(),
        "the first volume was benched first: {table}"
    );
    r(&["--zoom", "1e300"], "1e300 is not a finite number");
    r(&["--mode", "average", "--tf", "grey"], "leave out --tf");
    r(
        &["--mode-params", r#"{"mode":"mip","attenuatd":true}"#],
        "attenuatd",
    );
    r(
        &["--mode-params", r#"{"mode":"xray","extra":1}"#],
        "no parameters",
    );
    r(&["--up=3e38,3e38,0", "--azimuth", "nan"], "azimuth");
    // Negative numbers reach the range checks.
    r(&["--background", "-1,0,0"], "--background");
    r(&["--spacing", "-1,1,1"], "spacing");
    r(&["--zoom", "-1"], "zoom -1");
    r(&["--ert", "-1"], "early termination");
    r(&["--step", "-1"], "step -1");
    r(&["--shade", "--ambient", "-1"], "shading coefficients");
    r(
        &[
            "--strategy",
            "exact",
            "--shade",
            "--shade-threshold",
            "-0.1",
        ],
        "shade threshold",
    );
    let tf = tmp("far-points.json");
    std::fs::write(&tf, r#"{"opacity":[[1e308,0.5],[-1e308,1]]}"#).unwrap();
    r(&["--tf", tf.to_str().unwrap()], "beyond");
    #[cfg(unix)]
    r(&["--tf", "/dev/zero"], "more than");
    assert!(!out.exists());
}

#[test]
fn a_direction_of_huge_components_is_still_a_direction() {
    let (a, b) = (tmp("up-big.png"), tmp("up-one.png"));
    for (up, o) in [("--up=1e20,1e20,1e20", &a), ("--up=1,1,1", &b)] {
        let (ok, _, err) = runcast(&[
            "render",
            "phantom:shepp-logan:16",
            "--size",
            "16",
            up,
            "-o",
            o.to_str().unwrap(),
        ]);
        assert!(ok, "{err}");
    }
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
}

/// The `hello` and the first full frame's size from the server at `url` (as `runcast view`
/// prints it), by a WebSocket handshake and frame reading of its own: this test binary has no
/// WebSocket client, and the server's frames are small, unmasked and unfragmented.
fn hello_and_first_frame(url: &str) -> (serde_json::Value, (u32, u32)) {
    use std::io::{Read, Write};
    let (host, query) = url
        .trim()
        .strip_prefix("http://")
        .and_then(|u| u.split_once("/?"))
        .unwrap_or_else(|| panic!("not a page URL: {url}"));
    let mut s = std::net::TcpStream::connect(host).unwrap();
    s.set_read_timeout(Some(std::time::Duration::from_secs(60)))
        .unwrap();
    write!(
        s,
        "GET /ws?{query} HTTP/1.1\r\nHost: {host}\r\nOrigin: http://{host}\r\n\
         Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\n\
         Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n"
    )
    .unwrap();
    let mut head = Vec::new();
    while !head.ends_with(b"\r\n\r\n") {
        let mut b = [0u8];
        s.read_exact(&mut b).unwrap();
        head.push(b[0]);
    }
    let head = String::from_utf8_lossy(&head);
    assert!(head.starts_with("HTTP/1.1 101"), "{head}");
    let mut hello = None;
    loop {
        let mut h = [0u8; 2];
        s.read_exact(&mut h).unwrap();
        assert!(
            h[0] & 0x80 != 0 && h[1] & 0x80 == 0,
            "a fragmented or masked frame"
        );
        let len = match h[1] & 0x7f {
            126 => {
                let mut b = [0u8; 2];
                s.read_exact(&mut b).unwrap();
                u16::from_be_bytes(b) as usize
            }
            127 => {
                let mut b = [0u8; 8];
                s.read_exact(&mut b).unwrap();
                u64::from_be_bytes(b) as usize
            }
            n => n as usize,
        };
        let mut payload = vec![0; len];
        s.read_exact(&mut payload).unwrap();
        match h[0] & 0x0f {
            1 => hello = hello.or(Some(serde_json::from_slice(&payload).unwrap())),
            // A frame's header: version, width and height (u32 LE), kind, flags (1: preview).
            2 if payload[13] & 1 == 0 => {
                let u = |i: usize| u32::from_le_bytes(payload[i..i + 4].try_into().unwrap());
                return (hello.expect("a frame before the hello"), (u(4), u(8)));
            }
            _ => {}
        }
    }
}

#[test]
fn view_starts_under_a_small_size_limit() {
    use std::io::BufRead;
    /// Ends the server however the test ends.
    struct Child(std::process::Child);
    impl Drop for Child {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut child = Child(
        Command::new(env!("CARGO_BIN_EXE_runcast"))
            .args(["view", "phantom:shepp-logan:8", "--max-size", "64"])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("run runcast"),
    );
    let out = child.0.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(out).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let line = rx
        .recv_timeout(std::time::Duration::from_secs(60))
        .expect("runcast view printed nothing");
    let url = line.split_whitespace().find(|w| w.starts_with("http://"));
    let (hello, size) = hello_and_first_frame(url.unwrap_or_else(|| panic!("no URL in {line}")));
    // The first view (512² by default) is brought within --max-size instead of refused.
    let s = &hello["settings"];
    assert_eq!((&s["width"], &s["height"]), (&64.into(), &64.into()), "{s}");
    assert_eq!(hello["limits"]["max_side"], 64);
    assert_eq!(size, (64, 64));
}
