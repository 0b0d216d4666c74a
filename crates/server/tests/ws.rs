//! The editor's server against a real WebSocket client on an ephemeral port.

mod common;

use common::{In, Ws, connect, connect_with, next};
use futures_util::{SinkExt, StreamExt};
use runcast_server::protocol::{
    FLAG_PREVIEW, FrameHeader, KIND_PNG, KIND_RGBA, KIND_RGBA_RECT, MAX_MESSAGE, ViewSettings,
};
use runcast_server::{Server, ServerConfig};
use serde_json::{Value, json};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_tungstenite::tungstenite::Message;

const SIDE: u32 = 128;

/// A server config for `volume` whose pages start at SIDE².
fn config(volume: &str) -> ServerConfig {
    let vol = runcast::io::open(volume, &Default::default()).unwrap();
    let mut c = ServerConfig::new(vol, volume);
    c.settings = ViewSettings {
        width: SIDE,
        height: SIDE,
        ..Default::default()
    };
    c
}

async fn server() -> Server {
    runcast_server::start(config("phantom:shepp-logan:64"))
        .await
        .unwrap()
}

async fn full_frame(ws: &mut Ws, version: u32) -> (FrameHeader, Vec<u8>, usize) {
    let mut frames = 0;
    loop {
        match next(ws).await {
            In::Frame(h, p) => {
                frames += 1;
                assert!(
                    h.version <= version,
                    "frame {} from the future (waiting for {version})",
                    h.version
                );
                if h.version == version && h.flags & FLAG_PREVIEW == 0 {
                    return (h, p, frames);
                }
            }
            In::Json(v) => assert_ne!(v["type"], "error", "unexpected error {v}"),
        }
    }
}

async fn next_error(ws: &mut Ws) -> Value {
    let t = std::time::Instant::now();
    loop {
        assert!(
            t.elapsed() < Duration::from_secs(120),
            "no error in two minutes"
        );
        if let In::Json(v) = next(ws).await
            && v["type"] == "error"
        {
            return v;
        }
    }
}

async fn send(ws: &mut Ws, v: Value) {
    ws.send(Message::Text(v.to_string().into())).await.unwrap();
}

/// A settings message of `version`.
fn settings(version: u32, st: &ViewSettings) -> Value {
    let mut m = serde_json::to_value(st).unwrap();
    m["type"] = "settings".into();
    m["version"] = version.into();
    m
}

fn tf(version: u32, peak: f64) -> Value {
    json!({"type": "tf", "version": version, "tf": {
        "name": "t", "units": "data",
        "opacity": [[0, 0], [60, 0], [120, peak], [255, peak]],
        "color": [[0, 1, 0.5, 0.2], [255, 1, 1, 1]]
    }})
}

async fn hello_and_first(ws: &mut Ws) -> Value {
    let In::Json(hello) = next(ws).await else {
        panic!("first message must be hello")
    };
    assert_eq!(hello["type"], "hello");
    let (h, p, _) = full_frame(ws, 0).await;
    assert_eq!((h.width, h.height, h.kind), (SIDE, SIDE, KIND_RGBA));
    assert_eq!(p.len(), (SIDE * SIDE * 4) as usize);
    hello
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_configured_camera_is_the_first_view() {
    let mut c = config("phantom:shepp-logan:32");
    c.camera.up = [0.0, 0.0, -1.0];
    c.camera.azimuth = 30.0;
    let s = runcast_server::start(c).await.unwrap();
    let mut ws = connect(&s).await;
    let hello = hello_and_first(&mut ws).await;
    assert_eq!(hello["camera"]["up"], json!([0.0, 0.0, -1.0]));
    assert_eq!(hello["camera"]["azimuth"], json!(30.0));
    // A camera that cannot make a view is refused up front.
    let vol = runcast::io::open("phantom:shepp-logan:8", &Default::default()).unwrap();
    let mut c = ServerConfig::new(vol, "p");
    c.camera.up = [0.0, 0.0, 0.0];
    let e = runcast_server::start(c)
        .await
        .err()
        .expect("a zero up vector is refused");
    assert!(format!("{e:#}").contains("initial camera"), "{e:#}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hello_first_frame_and_versions() {
    let s = server().await;
    let mut ws = connect(&s).await;
    let hello = hello_and_first(&mut ws).await;
    let counts = hello["histogram"]["counts"].as_array().unwrap();
    assert!(
        counts.len() > 16
            && counts.iter().map(|c| c.as_u64().unwrap()).sum::<u64>() == 64 * 64 * 64
    );
    assert!(
        hello["histogram"]["data_max"].as_f64().unwrap()
            > hello["histogram"]["data_min"].as_f64().unwrap()
    );
    assert!(hello["presets"].as_array().unwrap().len() >= 5);
    assert_eq!(hello["volume"]["dims"], json!([64, 64, 64]));

    let mut last = Vec::new();
    for v in 1..=3u32 {
        send(&mut ws, tf(v, 0.2 * v as f64)).await;
        let (h, p, _) = full_frame(&mut ws, v).await;
        assert_eq!(h.version, v);
        assert_ne!(p, last, "a different TF must change the image");
        last = p;
    }
    // A change sent again under a version already shown is still answered, with a frame of
    // the newest version.
    send(&mut ws, tf(2, 0.9)).await;
    let (h, p, _) = tokio::time::timeout(Duration::from_secs(20), full_frame(&mut ws, 3))
        .await
        .expect("no frame for a change under an old version");
    assert_eq!(h.version, 3);
    assert_ne!(p, last);
    send(&mut ws, tf(3, 0.6)).await;
    let (_, p3, _) = tokio::time::timeout(Duration::from_secs(20), full_frame(&mut ws, 3))
        .await
        .expect("no frame for a change under the same version");
    assert_eq!(p3, last, "back to the third TF");
    // PNG on request.
    let mut st = ViewSettings {
        width: SIDE,
        height: SIDE,
        png: true,
        ..Default::default()
    };
    send(&mut ws, settings(4, &st)).await;
    let (h, p, _) = full_frame(&mut ws, 4).await;
    assert_eq!(h.kind, KIND_PNG);
    assert_eq!(&p[1..4], b"PNG");
    // Shaded mode rebuilds and still answers.
    st.png = false;
    st.mode = runcast_server::protocol::Mode::Shaded;
    send(&mut ws, settings(5, &st)).await;
    let (_, p, _) = full_frame(&mut ws, 5).await;
    assert_ne!(p, last);
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rectangle_frames_rebuild_the_full_frames() {
    let s = server().await;
    let (mut a, mut b) = (connect(&s).await, connect(&s).await);
    hello_and_first(&mut a).await;
    hello_and_first(&mut b).await;
    let partial = ViewSettings {
        width: SIDE,
        height: SIDE,
        partial_frames: true,
        ..Default::default()
    };
    send(&mut a, settings(1, &partial)).await;
    let (h, mut canvas, _) = full_frame(&mut a, 1).await;
    assert_eq!(h.kind, KIND_RGBA, "the first frame is whole");
    let mut rects = 0;
    // Small and large edits, and one that changes nothing.
    for (v, peak) in [(2u32, 0.3), (3, 0.31), (4, 0.31), (5, 0.9), (6, 0.05)] {
        send(&mut a, tf(v, peak)).await;
        send(&mut b, tf(v, peak)).await;
        let (h, p, _) = full_frame(&mut a, v).await;
        let (_, want, _) = full_frame(&mut b, v).await;
        if h.kind == KIND_RGBA {
            canvas = p;
        } else {
            assert_eq!(h.kind, KIND_RGBA_RECT);
            rects += 1;
            let (x0, y0) = (
                u16::from_le_bytes([p[0], p[1]]) as usize,
                u16::from_le_bytes([p[2], p[3]]) as usize,
            );
            let (w, hh) = (h.width as usize, h.height as usize);
            assert_eq!(p.len(), 4 + w * hh * 4);
            assert!(x0 + w <= SIDE as usize && y0 + hh <= SIDE as usize);
            for r in 0..hh {
                let at = ((y0 + r) * SIDE as usize + x0) * 4;
                canvas[at..at + w * 4].copy_from_slice(&p[4 + r * w * 4..4 + (r + 1) * w * 4]);
            }
            if v == 4 {
                assert_eq!((w, hh), (0, 0), "an unchanged frame sends no pixels");
            }
        }
        assert_eq!(canvas, want, "version {v}");
    }
    assert!(rects >= 4, "{rects} rectangle frames");
    // Settings that change nothing the server sees (a size changed and changed back, which
    // cleared the page's canvas): the next frame is whole.
    send(&mut a, settings(7, &partial)).await;
    let (h, _, _) = full_frame(&mut a, 7).await;
    assert_eq!(h.kind, KIND_RGBA, "a frame after settings is whole");
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_mode_returns_a_frame() {
    let s = server().await;
    let mut ws = connect(&s).await;
    hello_and_first(&mut ws).await;
    send(&mut ws, tf(1, 0.5)).await;
    let (_, dvr, _) = full_frame(&mut ws, 1).await;
    // TF B: a different peak, so merge and intermix differ from DVR with TF A.
    let mut b = tf(2, 0.9);
    b["type"] = "tf2".into();
    b["tf"]["opacity"] = json!([[0, 0], [30, 0.3], [80, 0], [255, 0]]);
    send(&mut ws, b).await;
    full_frame(&mut ws, 2).await;
    let mut v = 2;
    for (mode, extra) in [
        ("mip", json!({})),
        ("mip", json!({"attenuated": true})),
        ("minip", json!({})),
        ("average", json!({"window": {"center": 100, "width": 200}})),
        ("xray", json!({})),
        ("merge", json!({})),
        ("merge", json!({"merge_weight": 0.5})),
        ("intermix", json!({})),
        (
            "two-level",
            json!({"levels": [{"min": 0, "max": 90, "mode": "xray"}, {"min": 91, "max": 255, "mode": "mip"}]}),
        ),
        ("shaded", json!({})),
        ("dvr", json!({})),
    ] {
        v += 1;
        let mut m = settings(
            v,
            &ViewSettings {
                width: SIDE,
                height: SIDE,
                ..Default::default()
            },
        );
        m["mode"] = mode.into();
        for (k, x) in extra.as_object().unwrap() {
            m[k] = x.clone();
        }
        send(&mut ws, m).await;
        let (h, p, _) = full_frame(&mut ws, v).await;
        assert_eq!((h.width, h.height), (SIDE, SIDE), "{mode}");
        assert_eq!(p.len(), (SIDE * SIDE * 4) as usize, "{mode}");
        if mode == "dvr" {
            assert_eq!(p, dvr, "back to DVR gives the first image");
        } else {
            assert_ne!(p, dvr, "{mode} {extra} looks like DVR");
            // MinIP finds the air around the phantom on most rays: it may well be black.
            assert!(
                mode == "minip" || p.chunks_exact(4).any(|px| px[..3] != [0, 0, 0]),
                "{mode}: black"
            );
        }
    }
    // Bad mode parameters get an error tagged with their version; the socket stays usable.
    for (k, bad) in [
        ("merge_weight", json!(2.0)),
        ("window", json!({"center": 0, "width": -1})),
        ("levels", json!([{"min": 9, "max": 1, "mode": "mip"}])),
        ("levels", json!([{"min": 0, "max": 1, "mode": "nope"}])),
        ("mode", json!("bogus")),
    ] {
        v += 1;
        let mut m = json!({"type": "settings", "version": v});
        m[k] = bad;
        send(&mut ws, m).await;
        let e = next_error(&mut ws).await;
        assert_eq!(e["version"], v, "{e}");
    }
    v += 1;
    send(&mut ws, tf(v, 0.5)).await;
    full_frame(&mut ws, v).await;
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn burst_is_coalesced_and_latest_wins() {
    let s = server().await;
    let mut ws = connect(&s).await;
    hello_and_first(&mut ws).await;
    const N: u32 = 500;
    for v in 1..N {
        send(&mut ws, tf(v, 0.05 + 0.9 * (v % 7) as f64 / 7.0)).await;
    }
    // The last TF is fully transparent: its frame is the background everywhere.
    send(&mut ws, tf(N, 0.0)).await;
    let (h, p, frames) = full_frame(&mut ws, N).await;
    assert_eq!(h.version, N);
    assert!(
        frames < 60,
        "{frames} frames for {N} changes: the queue grew"
    );
    assert!(
        p.chunks_exact(4).all(|px| px == [0, 0, 0, 255]),
        "last frame does not show the last TF"
    );
    // Nothing more comes for older versions.
    send(&mut ws, json!({"type": "ping", "id": 1})).await;
    loop {
        match next(&mut ws).await {
            In::Frame(h, _) => assert!(h.version >= N),
            In::Json(v) if v["type"] == "pong" => break,
            In::Json(_) => {}
        }
    }
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_messages_get_errors_and_the_socket_stays_usable() {
    let s = server().await;
    let mut ws = connect(&s).await;
    hello_and_first(&mut ws).await;
    let many: Vec<[f64; 2]> = (0..5000).map(|i| [i as f64, 0.5]).collect();
    let bad: Vec<String> = vec![
        "{".into(),
        "[1,2]".into(),
        "null".into(),
        r#"{"type":"frobnicate"}"#.into(),
        r#"{"version":1}"#.into(),
        r#"{"type":"tf","version":1}"#.into(),
        r#"{"type":"tf","version":1,"tf":{"opacity":[[0,0]]},"extra":true}"#.into(),
        r#"{"type":"tf","version":1,"tf":{"opacity":[[0,0]],"colour":[]}}"#.into(),
        r#"{"type":"tf","version":1,"tf":{"opacity":[[1e999,0]]}}"#.into(),
        r#"{"type":"tf","version":1,"tf":{"opacity":[[0,NaN]]}}"#.into(),
        r#"{"type":"tf","version":1,"tf":{"opacity":[[0,7]]}}"#.into(),
        json!({"type":"tf","version":1,"tf":{"opacity": many}}).to_string(),
        r#"{"type":"settings","version":1,"width":100000,"height":100000}"#.into(),
        r#"{"type":"settings","version":1,"width":0}"#.into(),
        r#"{"type":"settings","version":1,"ambient":-1}"#.into(),
        r#"{"type":"settings","version":1,"strategy":"magic"}"#.into(),
        r#"{"type":"camera","version":1,"camera":{"zoom":0}}"#.into(),
        r#"{"type":"camera","version":1,"camera":{"azimuth":"x"}}"#.into(),
        r#"{"type":"import","format":"slicer","text":"<VolumeProperty"}"#.into(),
        r#"{"type":"import","format":"exe","text":""}"#.into(),
    ];
    for b in &bad {
        ws.send(Message::Text(b.clone().into())).await.unwrap();
        let e = next_error(&mut ws).await;
        assert!(e["message"].as_str().is_some_and(|m| !m.is_empty()), "{e}");
    }
    // A valid TF but for its size (names have no length limit of their own): only the
    // message size limit refuses it.
    let huge = json!({"type": "tf", "version": 1, "tf": {
        "name": "x".repeat(1_500_000), "opacity": [[0, 0], [255, 1]]
    }})
    .to_string();
    ws.send(Message::Text(huge.into())).await.unwrap();
    let e = next_error(&mut ws).await;
    assert!(
        e["message"]
            .as_str()
            .is_some_and(|m| m.ends_with(&format!("exceeds the limit of {MAX_MESSAGE}"))),
        "{e}"
    );
    ws.send(Message::Binary(vec![1, 2, 3].into()))
        .await
        .unwrap();
    next_error(&mut ws).await;
    // Still usable.
    send(&mut ws, tf(2, 0.5)).await;
    let (h, _, _) = full_frame(&mut ws, 2).await;
    assert_eq!(h.version, 2);
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn camera_drag_previews_then_rebuilds() {
    let s = server().await;
    let mut ws = connect(&s).await;
    hello_and_first(&mut ws).await;
    send(&mut ws, json!({"type":"camera","version":1,"camera":{"azimuth":30,"elevation":10},"interactive":true})).await;
    let mut got_preview = false;
    while !got_preview {
        if let In::Frame(h, p) = next(&mut ws).await
            && h.version == 1
        {
            assert!(h.flags & FLAG_PREVIEW != 0);
            assert_eq!(p.len(), (h.width * h.height * 4) as usize);
            got_preview = true;
        }
    }
    send(&mut ws, json!({"type":"camera","version":2,"camera":{"azimuth":35,"elevation":10},"interactive":false})).await;
    let (mut progress, mut built) = (false, false);
    loop {
        match next(&mut ws).await {
            In::Json(v) if v["type"] == "progress" => progress = true,
            In::Json(v) if v["type"] == "built" => {
                built = true;
                assert!(v["stats"]["bytes"].as_u64().unwrap() > 0);
                assert!(v["stats"]["compression"].as_f64().unwrap() > 1.0);
            }
            In::Json(v) => assert_ne!(v["type"], "error", "{v}"),
            In::Frame(h, _) if h.version == 2 && h.flags & FLAG_PREVIEW == 0 => {
                assert_eq!((h.width, h.height), (SIDE, SIDE));
                break;
            }
            In::Frame(..) => {}
        }
    }
    assert!(progress && built);
    s.stop();
}

/// A page's preview is not held behind another page's frame: page A draws a 4096² frame
/// from the volume (seconds here), and page B's preview of a camera drag, asked for while
/// A's frame is drawn, is served in a fraction of A's drawing time (the server's own
/// timings of both, so the machine's speed cancels out). Its RGBA conversion was once queued
/// on the shared pool behind A's tiles, and was served 2.5 s late, once A's drawing ended.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_preview_does_not_wait_for_another_pages_frame() {
    let mut c = config("phantom:shepp-logan:128");
    c.source = runcast_server::direct_factory();
    c.limits.max_side = 4096;
    let s = runcast_server::start(c).await.unwrap();
    let mut a = connect(&s).await;
    hello_and_first(&mut a).await;
    let mut b = connect(&s).await;
    hello_and_first(&mut b).await;
    // PNG: a 4096² RGBA frame is past the client's message limit. Its encoding comes after
    // the drawing, which is all the shared pool is busy with.
    let large = ViewSettings {
        width: 4096,
        height: 4096,
        png: true,
        ..Default::default()
    };
    send(&mut a, settings(1, &large)).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    send(&mut b, json!({"type":"camera","version":1,"camera":{"azimuth":30,"elevation":10},"interactive":true})).await;
    // The stats that follow a frame of version 1 (the full one, for A; the preview, for B).
    async fn stats(ws: &mut Ws, preview: bool) -> Value {
        loop {
            if let In::Json(v) = next(ws).await
                && v["type"] == "frame"
                && v["version"] == 1
                && v["preview"] == preview
            {
                return v;
            }
        }
    }
    let b_stats = stats(&mut b, true).await;
    let a_stats = stats(&mut a, false).await;
    assert_eq!(a_stats["width"], 4096);
    let a_render = a_stats["render_ms"].as_f64().unwrap();
    let b_server = b_stats["server_ms"].as_f64().unwrap();
    assert!(
        b_server < a_render / 2.0,
        "page B's preview took {b_server:.0} ms to serve, beside page A's frame of \
         {a_render:.0} ms"
    );
    s.stop();
}

/// A build for a view the page has already left stops: the view the page went back to is
/// built once, and no build of the abandoned one is reported.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_build_the_page_has_left_stops() {
    let s = runcast_server::start(config("phantom:shepp-logan:128"))
        .await
        .unwrap();
    let mut ws = connect(&s).await;
    hello_and_first(&mut ws).await;
    let sized = |version: u32, side: u32| {
        let st = ViewSettings {
            width: side,
            height: side,
            error_threshold: 0,
            ..Default::default()
        };
        settings(version, &st)
    };
    // A large lossless view, long to build: once it is under way, back to the first size.
    send(&mut ws, sized(1, 2048)).await;
    loop {
        match next(&mut ws).await {
            In::Json(v) if v["type"] == "progress" && v["version"] == 1 => break,
            In::Json(v) => assert_ne!(v["type"], "error", "{v}"),
            In::Frame(..) => {}
        }
    }
    send(&mut ws, sized(2, SIDE)).await;
    let mut built = Vec::new();
    loop {
        match next(&mut ws).await {
            In::Json(v) if v["type"] == "built" => built.push(v["stats"]["samples"].clone()),
            In::Json(v) => assert_ne!(v["type"], "error", "{v}"),
            In::Frame(h, _) if h.version == 2 && h.flags & FLAG_PREVIEW == 0 => {
                assert_eq!((h.width, h.height), (SIDE, SIDE));
                break;
            }
            In::Frame(..) => {}
        }
    }
    assert_eq!(built.len(), 1, "builds reported: {built:?}");
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn imports_slicer_and_paraview() {
    let s = server().await;
    let mut ws = connect(&s).await;
    hello_and_first(&mut ws).await;
    let xml = r#"<VolumeProperties><VolumeProperty name="CT-Bone" scalarOpacity="4 -1000 0 1000 1" colorTransfer="4 0 1 1 1"/></VolumeProperties>"#;
    let pv = r#"[{"Name":"Jet","RGBPoints":[0,0,0,1, 1,1,0,0]}]"#;
    let mut names = Vec::new();
    for (format, text) in [("slicer", xml), ("paraview", pv)] {
        send(
            &mut ws,
            json!({"type":"import","format":format,"text":text}),
        )
        .await;
        loop {
            if let In::Json(v) = next(&mut ws).await {
                assert_ne!(v["type"], "error", "{v}");
                if v["type"] == "imported" {
                    names.push(v["tfs"][0]["name"].as_str().unwrap().to_string());
                    break;
                }
            }
        }
    }
    names.sort();
    assert_eq!(names, ["CT-Bone", "Jet"]);
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rejects_wrong_token_origin_and_host() {
    let s = server().await;
    let port = s.addr.port();
    let good = format!("http://127.0.0.1:{port}");
    assert_eq!(
        connect_with(&s, "nope", Some(&good), None).await.err(),
        Some(403)
    );
    assert_eq!(
        connect_with(&s, "", Some(&good), None).await.err(),
        Some(403)
    );
    assert_eq!(
        connect_with(&s, &s.token, Some("http://evil.example"), None)
            .await
            .err(),
        Some(403)
    );
    assert_eq!(
        connect_with(
            &s,
            &s.token,
            Some(&format!("http://127.0.0.1:{}", port + 1)),
            None
        )
        .await
        .err(),
        Some(403)
    );
    assert_eq!(
        connect_with(&s, &s.token, None, None).await.err(),
        Some(403)
    );
    let evil_host = format!("evil.example:{port}");
    assert_eq!(
        connect_with(
            &s,
            &s.token,
            Some(&format!("http://{evil_host}")),
            Some(&evil_host)
        )
        .await
        .err(),
        Some(403),
        "DNS rebinding"
    );
    // localhost is the same page.
    let lh = format!("localhost:{port}");
    assert!(
        connect_with(&s, &s.token, Some(&format!("http://{lh}")), Some(&lh))
            .await
            .is_ok()
    );
    s.stop();
}

async fn http_get(s: &Server, path: &str, host: &str) -> String {
    let mut c = tokio::net::TcpStream::connect(s.addr).await.unwrap();
    let req = format!("GET {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n");
    c.write_all(req.as_bytes()).await.unwrap();
    let mut out = Vec::new();
    tokio::time::timeout(Duration::from_secs(10), c.read_to_end(&mut out))
        .await
        .unwrap()
        .unwrap();
    String::from_utf8_lossy(&out).into_owned()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serves_only_embedded_assets() {
    let s = server().await;
    let host = format!("127.0.0.1:{}", s.addr.port());
    let index = http_get(&s, "/", &host).await;
    assert!(index.starts_with("HTTP/1.1 200"), "{index}");
    assert!(
        index
            .to_ascii_lowercase()
            .contains("content-security-policy")
    );
    assert!(index.contains("<html"));
    assert!(
        http_get(&s, "/main.js", &host)
            .await
            .starts_with("HTTP/1.1 200")
    );
    for p in [
        "/../Cargo.toml",
        "/%2e%2e/Cargo.toml",
        "/etc/passwd",
        "/Cargo.toml",
        "/src/lib.rs",
        "/assets/main.js",
    ] {
        let r = http_get(&s, p, &host).await;
        assert!(
            r.starts_with("HTTP/1.1 404") || r.starts_with("HTTP/1.1 400"),
            "{p}: {r}"
        );
    }
    assert!(
        http_get(&s, "/", "evil.example")
            .await
            .starts_with("HTTP/1.1 403")
    );
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refuses_remote_bind_without_the_flag() {
    let vol = runcast::io::open("phantom:shepp-logan:8", &Default::default()).unwrap();
    let mut c = ServerConfig::new(vol, "p");
    c.bind = "0.0.0.0".parse().unwrap();
    assert!(runcast_server::start(c).await.is_err());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cache_memory_is_capped_and_views_are_still_drawn() {
    let mut c = config("phantom:shepp-logan:64");
    c.limits.max_cache_bytes = 1000;
    let view = c.settings.clone();
    let s = runcast_server::start(c).await.unwrap();
    let mut ws = connect(&s).await;
    send(&mut ws, tf(1, 0.5)).await;
    // No run image fits: the edit's full frame is sampled from the volume, and says so; so
    // are the other modes' frames.
    let mut mip = settings(2, &view);
    mip["mode"] = "mip".into();
    for version in [1, 2] {
        loop {
            match next(&mut ws).await {
                In::Json(v)
                    if v["type"] == "frame"
                        && v["version"] == version
                        && v["strategy"] != "preview" =>
                {
                    let note = v["note"].as_str().unwrap_or("");
                    assert!(note.contains("sampling the volume"), "{v}");
                    break;
                }
                In::Json(v) => assert_ne!(v["type"], "error", "{v}"),
                In::Frame(..) => {}
            }
        }
        if version == 1 {
            send(&mut ws, mip.clone()).await;
        }
    }
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rate_limit_drops_excess_without_blocking() {
    let vol = runcast::io::open("phantom:shepp-logan:32", &Default::default()).unwrap();
    let mut c = ServerConfig::new(vol, "p");
    c.settings = ViewSettings {
        width: 32,
        height: 32,
        ..Default::default()
    };
    c.limits.rate_per_sec = 20.0;
    c.limits.burst = 20.0;
    let s = runcast_server::start(c).await.unwrap();
    let mut ws = connect(&s).await;
    for i in 0..200 {
        send(&mut ws, json!({"type": "ping", "id": i})).await;
    }
    let (mut pongs, mut limited) = (0, false);
    let deadline = tokio::time::Instant::now() + Duration::from_secs(3);
    while tokio::time::Instant::now() < deadline {
        let Ok(Some(Ok(m))) = tokio::time::timeout(Duration::from_millis(300), ws.next()).await
        else {
            break;
        };
        if let Message::Text(t) = m {
            let v: Value = serde_json::from_str(t.as_str()).unwrap();
            pongs += (v["type"] == "pong") as u32;
            limited |=
                v["type"] == "error" && v["message"].as_str().unwrap().contains("rate limit");
        }
    }
    assert!(limited, "no rate-limit notice");
    assert!(
        (1..60).contains(&pongs),
        "{pongs} pongs: the excess must be dropped"
    );
    // The bucket refills: the socket is usable again.
    tokio::time::sleep(Duration::from_millis(500)).await;
    send(&mut ws, json!({"type": "ping", "id": "again"})).await;
    loop {
        if let In::Json(v) = next(&mut ws).await
            && v["type"] == "pong"
            && v["id"] == "again"
        {
            break;
        }
    }
    s.stop();
}

/// WebSocket pings from the page (which browsers never send) are each answered with a pong
/// that waits in the server's write buffer while the page does not read: a flood of them is
/// closed after a few, and the server serves the next page.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_websocket_pings_is_closed() {
    let s = server().await;
    let mut ws = connect(&s).await;
    let mut refused = false;
    for _ in 0..5000 {
        if ws.send(Message::Ping(vec![7u8; 125].into())).await.is_err() {
            refused = true;
            break;
        }
    }
    // The server closes its end: reading ends (after what it sent before) within a while.
    let closed = tokio::time::timeout(Duration::from_secs(10), async {
        loop {
            match ws.next().await {
                None | Some(Err(_)) | Some(Ok(Message::Close(_))) => return true,
                Some(Ok(_)) => {}
            }
        }
    })
    .await
    .unwrap_or(false);
    assert!(refused || closed, "the flood went on unanswered by a close");
    let mut again = connect(&s).await;
    hello_and_first(&mut again).await;
    s.stop();
}

/// Sends a valid upgrade request and resets the connection at once: the handshake fails
/// inside the server, after the page's place was taken.
async fn aborted_handshake(s: &Server) {
    let port = s.addr.port();
    let tcp = tokio::net::TcpStream::connect(("127.0.0.1", port))
        .await
        .unwrap();
    // A reset on drop rather than an orderly close.
    #[allow(deprecated)]
    tcp.set_linger(Some(Duration::ZERO)).unwrap();
    let mut tcp = tcp;
    let req = format!(
        "GET /ws?token={} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nOrigin: http://127.0.0.1:{port}\r\n\
         Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\n\
         Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n",
        s.token
    );
    tcp.write_all(req.as_bytes()).await.unwrap();
    drop(tcp);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pages_that_go_during_the_handshake_give_their_place_back() {
    let mut c = config("phantom:shepp-logan:32");
    c.limits.max_sessions = 4;
    let s = runcast_server::start(c).await.unwrap();
    for _ in 0..12 {
        aborted_handshake(&s).await;
    }
    // Their pages (if their handshake got through) and builds end soon; then all four places
    // are free again, and only four: one place kept for good would leave three.
    let mut pages = Vec::new();
    for _ in 0..4 {
        let mut ws =
            connect_when_free(&s, "pages that went during the handshake kept their places").await;
        hello_and_first(&mut ws).await;
        pages.push(ws);
    }
    assert_refused(&s).await;
    s.stop();
}

/// A page connecting now is refused with 503: every place is taken.
async fn assert_refused(s: &Server) {
    let origin = format!("http://127.0.0.1:{}", s.addr.port());
    match connect_with(s, &s.token, Some(&origin), None).await {
        Ok(_) => panic!("a page past max_sessions was let in"),
        Err(code) => assert_eq!(code, 503),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_page_past_the_limit_is_refused_until_one_goes() {
    let mut c = config("phantom:shepp-logan:32");
    c.limits.max_sessions = 1;
    let s = runcast_server::start(c).await.unwrap();
    let mut first = connect(&s).await;
    hello_and_first(&mut first).await;
    assert_refused(&s).await;
    // Still refused a moment later: the place stays taken while its page is there.
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_refused(&s).await;
    first.close(None).await.unwrap();
    drop(first);
    let mut ws = connect_when_free(&s, "a closed page kept its place").await;
    hello_and_first(&mut ws).await;
    s.stop();
}

/// A server for one page at a time that gives up on a silent page after a second.
async fn impatient_server() -> Server {
    let mut c = config("phantom:shepp-logan:32");
    c.limits.max_sessions = 1;
    c.limits.ping_every = Duration::from_millis(100);
    c.limits.silent_after = Duration::from_secs(1);
    runcast_server::start(c).await.unwrap()
}

/// Connects until the server has a place, for at most 30 s.
async fn connect_when_free(s: &Server, why: &str) -> Ws {
    let origin = format!("http://127.0.0.1:{}", s.addr.port());
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    loop {
        match connect_with(s, &s.token, Some(&origin), None).await {
            Ok(ws) => return ws,
            Err(code) => {
                assert_eq!(code, 503);
                assert!(tokio::time::Instant::now() < deadline, "{why}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    }
}

/// A page let in after a deaf one (connected at `t`) was closed: within a few times the
/// impatient server's silence limit of 1 s, not whenever.
fn assert_admitted_in_time(t: tokio::time::Instant) {
    let waited = t.elapsed();
    assert!(
        waited < Duration::from_secs(5),
        "the deaf page's place came back after {waited:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_page_that_never_reads_is_closed() {
    let s = impatient_server().await;
    // Never polled, so it never answers the server's pings.
    let t = tokio::time::Instant::now();
    let _deaf = connect(&s).await;
    // It holds the one place until the server gives up on it.
    assert_refused(&s).await;
    let mut ws = connect_when_free(&s, "a page that never reads kept its place").await;
    assert_admitted_in_time(t);
    hello_and_first(&mut ws).await;
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_page_that_reads_stays_past_the_silence_limit() {
    let s = impatient_server().await;
    let mut ws = connect(&s).await;
    hello_and_first(&mut ws).await;
    // Reading answers the pings; nothing else is sent for three times the limit.
    let quiet = tokio::time::Instant::now() + Duration::from_secs(3);
    while let Ok(m) = tokio::time::timeout_at(quiet, ws.next()).await {
        assert!(matches!(m, Some(Ok(_))), "closed while reading: {m:?}");
    }
    send(&mut ws, tf(1, 0.4)).await;
    full_frame(&mut ws, 1).await;
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_page_that_sends_but_never_reads_is_closed() {
    let s = impatient_server().await;
    let t = tokio::time::Instant::now();
    let mut deaf = connect(&s).await;
    assert_refused(&s).await;
    // Edits keep it heard from; the frames they ask for pile up unread until the server's
    // writes stall.
    let sender = tokio::spawn(async move {
        for v in 1.. {
            let m = Message::Text(tf(v, 0.2 + (v % 50) as f64 * 0.01).to_string().into());
            if deaf.send(m).await.is_err() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
    });
    let mut ws = connect_when_free(&s, "a page that sends but never reads kept its place").await;
    assert_admitted_in_time(t);
    hello_and_first(&mut ws).await;
    sender.abort();
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_that_never_finish_a_request_are_closed() {
    let s = server().await;
    let mut half = tokio::net::TcpStream::connect(s.addr).await.unwrap();
    half.write_all(b"GET / HTTP/1.1\r\nHost: 127.0.0.1")
        .await
        .unwrap();
    let mut silent = tokio::net::TcpStream::connect(s.addr).await.unwrap();
    for c in [&mut half, &mut silent] {
        let mut b = [0u8; 256];
        // Closed (or answered with an error and closed) within the header timeout.
        let r = tokio::time::timeout(Duration::from_secs(30), async {
            loop {
                match c.read(&mut b).await {
                    Ok(0) | Err(_) => return,
                    Ok(_) => {}
                }
            }
        })
        .await;
        assert!(r.is_ok(), "an idle connection stayed open");
    }
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_samples_strategy_stays_within_the_cache_limit() {
    let mut c = config("phantom:shepp-logan:64");
    // Room for the run image (0.3 MiB at 256², lossless), not for its samples uncompressed
    // (5.3 MiB of values and 0.5 MiB of offsets); decode needs no more.
    c.limits.max_cache_bytes = 4 << 20;
    c.settings.strategy = runcast::engine::Strategy::Decode;
    let s = runcast_server::start(c).await.unwrap();
    let mut ws = connect(&s).await;
    hello_and_first(&mut ws).await;
    send(
        &mut ws,
        json!({"type": "settings", "version": 1, "width": 256, "height": 256,
               "error_threshold": 0, "strategy": "samples"}),
    )
    .await;
    let e = next_error(&mut ws).await;
    assert!(
        e["message"]
            .as_str()
            .unwrap()
            .contains("over the cache limit"),
        "{e}"
    );
    s.stop();
}

/// Reads until the peer closes; false if it is still open after `wait`.
async fn closed_within(c: &mut tokio::net::TcpStream, wait: Duration) -> bool {
    let mut b = [0u8; 256];
    tokio::time::timeout(wait, async {
        loop {
            match c.read(&mut b).await {
                Ok(0) | Err(_) => return,
                Ok(_) => {}
            }
        }
    })
    .await
    .is_ok()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_connections_make_room_for_pages() {
    let mut c = config("phantom:shepp-logan:32");
    c.limits.max_connections = 4;
    let s = runcast_server::start(c).await.unwrap();
    let mut idle = Vec::new();
    for _ in 0..4 {
        idle.push(tokio::net::TcpStream::connect(s.addr).await.unwrap());
        // Accepted in this order, so that the first is the one idle longest.
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // Every place is taken by a silent client: the page still loads and connects well
    // before the 10 s header timeout would have freed a place.
    let host = format!("127.0.0.1:{}", s.addr.port());
    let req = format!("GET / HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n");
    let mut page = tokio::net::TcpStream::connect(s.addr).await.unwrap();
    page.write_all(req.as_bytes()).await.unwrap();
    let mut out = Vec::new();
    tokio::time::timeout(Duration::from_secs(3), page.read_to_end(&mut out))
        .await
        .expect("the page waited for a place")
        .unwrap();
    assert!(String::from_utf8_lossy(&out).starts_with("HTTP/1.1 200"));
    assert!(
        closed_within(&mut idle[0], Duration::from_secs(3)).await,
        "the connection idle longest was not the one closed"
    );
    let mut ws = tokio::time::timeout(Duration::from_secs(3), connect(&s))
        .await
        .expect("the WebSocket waited for a place");
    hello_and_first(&mut ws).await;
    // A page's WebSocket holds no HTTP place: more silent clients do not close it.
    for _ in 0..6 {
        idle.push(tokio::net::TcpStream::connect(s.addr).await.unwrap());
    }
    send(&mut ws, tf(1, 0.5)).await;
    let (h, _, _) = full_frame(&mut ws, 1).await;
    assert_eq!(h.version, 1);
    s.stop();
}
