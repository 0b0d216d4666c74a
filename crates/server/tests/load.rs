//! Load: 20 WebSocket clients on loopback send 1000 TF changes a second between them for 10 s,
//! then one last TF each. Every client's last frame must carry its last version (and show its
//! last TF), the server must keep answering pings and new connections during the storm, and
//! the process's peak memory is reported (the server runs in this process).

mod common;

use common::{In, Ws, connect, next};
use futures_util::{SinkExt, StreamExt};
use runcast_server::ServerConfig;
use runcast_server::protocol::{FLAG_PREVIEW, FrameHeader, ViewSettings};
use serde_json::json;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::Message;

const SIDE: u32 = 128;
const CLIENTS: u32 = 20;
/// TF changes per client: 20 clients x 500 over 10 s = 1000 a second.
const CHANGES: u32 = 500;
const STORM: Duration = Duration::from_secs(10);
/// Upper bounds: a ping answered, and a new page's first frame.
const MAX_PING: Duration = Duration::from_secs(2);
const MAX_FIRST_FRAME: Duration = Duration::from_secs(10);
/// Upper bound of the peak memory's growth during the storm, in KiB: under 3x the measured.
const MAX_GROWTH_KIB: u64 = 300 << 10;

/// What each client has sent and received so far, and what the probe is doing, so that a
/// test that runs out of time says what it was waiting for.
static SENT: [AtomicU32; CLIENTS as usize] = [const { AtomicU32::new(0) }; CLIENTS as usize];
static SEEN: [AtomicU32; CLIENTS as usize] = [const { AtomicU32::new(0) }; CLIENTS as usize];
static PONGED: [AtomicU32; CLIENTS as usize] = [const { AtomicU32::new(0) }; CLIENTS as usize];
static PROBE: AtomicU32 = AtomicU32::new(0);
const PROBE_STAGES: [&str; 5] = [
    "connecting the clients",
    "waiting for a pong",
    "waiting for a fresh page's first frame",
    "waiting for the clients to finish",
    "waiting for the first frame after the storm",
];

fn progress() -> String {
    let mut s = format!(
        "probe: {}\n",
        PROBE_STAGES[PROBE.load(Ordering::Relaxed) as usize]
    );
    for i in 0..CLIENTS as usize {
        s += &format!(
            "client {i}: sent {}, last full frame {}, end pong {}\n",
            SENT[i].load(Ordering::Relaxed),
            SEEN[i].load(Ordering::Relaxed),
            PONGED[i].load(Ordering::Relaxed) == 1
        );
    }
    s
}

fn tf(version: u32, peak: f64) -> Message {
    let v = json!({"type": "tf", "version": version, "tf": {
        "name": "t", "units": "data",
        "opacity": [[0, 0], [60, 0], [120, peak], [255, peak]],
        "color": [[0, 1, 0.5, 0.2], [255, 1, 1, 1]]
    }});
    Message::Text(v.to_string().into())
}

/// Waits for the hello and the first full frame; returns how long that took.
async fn first_frame(ws: &mut Ws) -> Duration {
    let t = Instant::now();
    loop {
        if let In::Frame(h, _) = next(ws).await
            && h.flags & FLAG_PREVIEW == 0
        {
            return t.elapsed();
        }
    }
}

fn status_kib(key: &str) -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with(key))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0)
}

#[derive(Debug, Default)]
struct Report {
    frames: usize,
    previews: usize,
    last_version: u32,
}

/// One client: a sender paced at `CHANGES` over `STORM`, a reader counting frames; then the
/// final TF (fully transparent, so its frame is the background everywhere) and checks.
async fn client(mut ws: Ws, id: u32) -> Report {
    first_frame(&mut ws).await;
    let (mut tx, mut rx) = ws.split();
    let last = CHANGES + 1;
    let sender = async move {
        let mut tick = tokio::time::interval(STORM / CHANGES);
        for v in 1..=CHANGES {
            tick.tick().await;
            let peak = 0.05 + 0.9 * ((v + id) % 7) as f64 / 7.0;
            tx.send(tf(v, peak)).await.unwrap();
            SENT[id as usize].store(v, Ordering::Relaxed);
        }
        tx.send(tf(last, 0.0)).await.unwrap();
        SENT[id as usize].store(last, Ordering::Relaxed);
        tx.send(Message::Text(
            json!({"type": "ping", "id": "end"}).to_string().into(),
        ))
        .await
        .unwrap();
        tx
    };
    let reader = async {
        let mut r = Report::default();
        let mut last_frame: Option<(FrameHeader, Vec<u8>)> = None;
        let mut pong = false;
        // Until the last version's full frame has come and the ping sent after it is answered.
        while !(pong && last_frame.as_ref().is_some_and(|(h, _)| h.version == last)) {
            match next(&mut rx).await {
                In::Frame(h, p) => {
                    assert!(h.version <= last, "client {id}: frame from the future");
                    if h.flags & FLAG_PREVIEW != 0 {
                        r.previews += 1;
                    } else {
                        r.frames += 1;
                        assert!(
                            last_frame
                                .as_ref()
                                .is_none_or(|(l, _)| h.version >= l.version),
                            "client {id}: frame {} after {}",
                            h.version,
                            last_frame.as_ref().unwrap().0.version
                        );
                        SEEN[id as usize].store(h.version, Ordering::Relaxed);
                        last_frame = Some((h, p));
                    }
                }
                In::Json(v) if v["type"] == "pong" && v["id"] == "end" => {
                    PONGED[id as usize].store(1, Ordering::Relaxed);
                    pong = true
                }
                In::Json(v) => assert_ne!(v["type"], "error", "client {id}: error {v}"),
            }
        }
        let (h, p) = last_frame.unwrap();
        r.last_version = h.version;
        assert!(
            p.chunks_exact(4).all(|px| px == [0, 0, 0, 255]),
            "client {id}: the last frame does not show the last TF"
        );
        r
    };
    let (_tx, r) = tokio::join!(sender, reader);
    r
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn twenty_clients_thousand_changes_a_second() {
    if tokio::time::timeout(Duration::from_secs(60), storm())
        .await
        .is_err()
    {
        panic!(
            "the load test took more than 60 s; where it was:\n{}",
            progress()
        );
    }
}

async fn storm() {
    let vol = runcast::io::open("phantom:shepp-logan:64", &Default::default()).unwrap();
    let mut c = ServerConfig::new(vol, "phantom:shepp-logan:64");
    c.settings = ViewSettings {
        width: SIDE,
        height: SIDE,
        ..Default::default()
    };
    let s = runcast_server::start(c).await.unwrap();
    assert!(s.addr.ip().is_loopback());
    // The baseline: the volume and the server started, no page yet.
    let base_hwm = status_kib("VmHWM:");

    let mut clients = Vec::new();
    for _ in 0..CLIENTS {
        clients.push(connect(&s).await);
    }
    let start = Instant::now();
    let tasks: Vec<_> = clients
        .into_iter()
        .enumerate()
        .map(|(i, ws)| tokio::spawn(client(ws, i as u32)))
        .collect();

    // During the storm: a ping every 250 ms on a page of its own, and a fresh page every 2 s.
    let mut probe = connect(&s).await;
    first_frame(&mut probe).await;
    let (mut max_ping, mut pings) = (Duration::ZERO, 0);
    let (mut max_first, mut fresh) = (Duration::ZERO, 0);
    while start.elapsed() < STORM {
        tokio::time::sleep(Duration::from_millis(250)).await;
        PROBE.store(1, Ordering::Relaxed);
        let t = Instant::now();
        let id = pings;
        probe
            .send(Message::Text(
                json!({"type": "ping", "id": id}).to_string().into(),
            ))
            .await
            .unwrap();
        loop {
            if let In::Json(v) = next(&mut probe).await
                && v["type"] == "pong"
                && v["id"] == id
            {
                break;
            }
        }
        max_ping = max_ping.max(t.elapsed());
        pings += 1;
        if pings % 8 == 0 {
            PROBE.store(2, Ordering::Relaxed);
            let t = Instant::now();
            let mut ws = connect(&s).await;
            first_frame(&mut ws).await;
            max_first = max_first.max(t.elapsed());
            fresh += 1;
            let _ = ws.close(None).await;
        }
    }

    PROBE.store(3, Ordering::Relaxed);
    let mut reports = Vec::new();
    for t in tasks {
        reports.push(t.await.expect("client task"));
    }
    let elapsed = start.elapsed();
    let hwm = status_kib("VmHWM:");
    let rss = status_kib("VmRSS:");

    let frames: Vec<usize> = reports.iter().map(|r| r.frames).collect();
    let previews: usize = reports.iter().map(|r| r.previews).sum();
    eprintln!(
        "load: {CLIENTS} clients x {CHANGES} TF changes ({} total) in {:.1} s ({:.0}/s)",
        CLIENTS * CHANGES,
        elapsed.as_secs_f64(),
        (CLIENTS * CHANGES) as f64 / elapsed.as_secs_f64()
    );
    eprintln!(
        "load: full frames per client: min {} / median {} / max {} (total {}); previews {previews}",
        frames.iter().min().unwrap(),
        {
            let mut f = frames.clone();
            f.sort();
            f[f.len() / 2]
        },
        frames.iter().max().unwrap(),
        frames.iter().sum::<usize>()
    );
    eprintln!("load: frames per client: {frames:?}");
    eprintln!(
        "load: every client's last frame is its last version ({}): {}",
        CHANGES + 1,
        reports.iter().all(|r| r.last_version == CHANGES + 1)
    );
    eprintln!(
        "load: ping round trip max {:.1} ms over {pings} pings; new page's first frame max \
         {:.1} ms over {fresh} connections",
        max_ping.as_secs_f64() * 1e3,
        max_first.as_secs_f64() * 1e3
    );
    eprintln!(
        "load: peak memory (VmHWM) {:.1} MiB (after start {:.1} MiB), VmRSS at end {:.1} MiB",
        hwm as f64 / 1024.0,
        base_hwm as f64 / 1024.0,
        rss as f64 / 1024.0
    );

    for (i, r) in reports.iter().enumerate() {
        assert_eq!(
            r.last_version,
            CHANGES + 1,
            "client {i}: last frame's version"
        );
        assert!(r.frames >= 1, "client {i}: no frames");
    }
    assert!(pings > 0 && fresh > 0, "probes did not run");
    assert!(max_ping < MAX_PING, "ping took {max_ping:?}");
    assert!(max_first < MAX_FIRST_FRAME, "new page took {max_first:?}");
    // 20 pages of 128x128 over a 64^3 phantom grow the peak by about 110 MiB over the
    // server's own at start (measured); a per-page or per-frame buffer kept past its use would
    // exceed this within the storm's 10000 changes.
    let growth = hwm.saturating_sub(base_hwm);
    assert!(
        growth < MAX_GROWTH_KIB,
        "peak memory grew by {growth} KiB over the {base_hwm} KiB after start"
    );

    // After the storm the server still serves a new page promptly.
    PROBE.store(4, Ordering::Relaxed);
    let mut ws = connect(&s).await;
    let t = first_frame(&mut ws).await;
    eprintln!(
        "load: first frame after the storm in {:.1} ms",
        t.as_secs_f64() * 1e3
    );
    assert!(t < MAX_FIRST_FRAME);
    s.stop();
}
