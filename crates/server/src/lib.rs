//! # runcast-server — the live transfer-function editor behind `runcast view`
//!
//! A small axum server on loopback that serves an embedded page (plain HTML/CSS/JS modules, no
//! build step) and one WebSocket per page. The page sends TF, settings and camera changes; a
//! worker per page renders the latest state with a [`FrameSource`] and sends frames back tagged
//! with the version they show (see [`protocol`]).
//!
//! Security (any page in the user's browser can try to reach a loopback port): the server binds
//! 127.0.0.1 unless told otherwise; the WebSocket needs the random per-run token printed in the
//! URL and an `Origin` equal to the page's own; `Host` is checked against the loopback names to
//! defeat DNS rebinding; only embedded assets are served; messages are size- and rate-limited and
//! validated, and image size, sessions and cache memory are capped. A page's place counts
//! until its last build has ended, even after the page has gone; open connections are
//! capped (past the cap a new one closes the one idle longest), and one that does not send a
//! whole request head within a few seconds is closed.

mod error;
pub mod protocol;
pub mod session;
pub mod source;

pub use source::{
    BuildSettings, BuildStats, DirectSource, Encoder, EngineSource, FrameSettings, FrameSource,
    FrameStats, Smoothing, SourceFactory, Strategy, direct_factory, engine_factory,
};

pub use error::{Error, Result};

use axum::Router;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Path, RawQuery, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use futures_util::{SinkExt, StreamExt};
use protocol::{ClientMsg, ImportFormat, MAX_MESSAGE, ViewSettings};
use runcast::{Camera, TransferFunction, Volume};
use serde_json::json;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

/// Caps on what one server will do for its clients.
#[derive(Clone, Debug)]
pub struct Limits {
    /// Largest image side a page may ask for.
    pub max_side: u32,
    /// Pages at once; more are refused with 503. A page counts until its worker and its last
    /// build have ended.
    pub max_sessions: usize,
    /// Memory one page's cache may use ([`BuildSettings::max_bytes`]).
    pub max_cache_bytes: usize,
    /// Memory all pages' caches may use together: a page's build gets at most this over the
    /// number of pages connected, and no more than the other pages' caches leave of it (see
    /// `page_cache_limit`).
    pub max_total_cache_bytes: usize,
    /// Client messages per second per page, with bursts up to `burst`; excess is dropped.
    pub rate_per_sec: f64,
    pub burst: f64,
    /// How often the server pings a page. Browsers answer pings themselves, even in
    /// background tabs; a client that stops reading its socket cannot.
    pub ping_every: Duration,
    /// A page is closed when a ping has gone unanswered this long after it went out, or when
    /// one message has not gone out in this long: otherwise a client that never reads holds
    /// one of the [`max_sessions`](Self::max_sessions) places for good. A ping waits behind
    /// the frames queued before it, so a page on a slow link keeps its socket while its frames
    /// go out, as long as each takes less than this (a 16 MiB frame, 2048² RGBA, needs about
    /// 140 KB/s at the default).
    pub silent_after: Duration,
    /// Memory the full frames being drawn may take together, all pages' (their images, tiles
    /// and bytes for the socket: [`session::FrameMemory`]); a frame waits for its turn.
    pub max_total_frame_bytes: usize,
    /// HTTP connections open at once (pages' WebSockets are counted as pages). Past it, a new
    /// connection closes the one idle longest. Far above what the pages of one browser open,
    /// far below the process's file limit.
    pub max_connections: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_side: 2048,
            max_sessions: 32,
            // The exact cache is checked against an upper bound of what it may need: a close
            // zoom on the CT head has a bound over 1 GiB and a peak of 0.6 GB, and at a 1 GiB
            // limit it fell back to decoding.
            max_cache_bytes: 2 << 30,
            max_total_cache_bytes: 4 << 30,
            rate_per_sec: 2000.0,
            burst: 2000.0,
            ping_every: Duration::from_secs(15),
            silent_after: Duration::from_secs(120),
            max_connections: 512,
            // One 8192² frame at a time (2.7 GB); two dozen 2048² ones.
            max_total_frame_bytes: 4 << 30,
        }
    }
}

pub struct ServerConfig {
    pub volume: Arc<Volume>,
    /// Shown in the page.
    pub volume_name: String,
    /// The arguments of `runcast render` that read the same volume (its path and the options
    /// it was read with), for the command the page offers; empty: `volume_name` alone.
    pub volume_args: Vec<String>,
    /// Address to listen on; anything but loopback needs `allow_remote`.
    pub bind: IpAddr,
    /// 0 picks a free port: the first of `preferred_ports` that is free, else any.
    pub port: u16,
    /// Ports tried in turn when `port` is 0. A page keeps its work in the browser's storage,
    /// which is per origin, so the same port from run to run finds it again.
    pub preferred_ports: Vec<u16>,
    pub allow_remote: bool,
    /// The TF a new page starts with (default: a preset that suits the volume).
    pub initial_tf: Option<TransferFunction>,
    /// TF B of merge and intermix a new page starts with (default: one that suits the volume).
    pub initial_tf2: Option<TransferFunction>,
    pub limits: Limits,
    pub source: SourceFactory,
    /// Run `xdg-open` on the URL once listening (ignoring failure).
    pub open_browser: bool,
    /// Settings a new page starts with (the page may change them at once).
    pub settings: ViewSettings,
    /// The view a new page starts with (its image size comes from `settings`).
    pub camera: Camera,
}

impl ServerConfig {
    pub fn new(volume: Volume, volume_name: impl Into<String>) -> Self {
        ServerConfig {
            volume: Arc::new(volume),
            volume_name: volume_name.into(),
            volume_args: Vec::new(),
            bind: IpAddr::V4(Ipv4Addr::LOCALHOST),
            port: 0,
            preferred_ports: Vec::new(),
            allow_remote: false,
            initial_tf: None,
            initial_tf2: None,
            limits: Limits::default(),
            source: engine_factory(),
            open_browser: false,
            settings: ViewSettings::default(),
            camera: Camera::default(),
        }
    }
}

/// A running server.
pub struct Server {
    pub addr: SocketAddr,
    pub token: String,
    task: tokio::task::JoinHandle<()>,
}

impl Server {
    /// The URL to open, token included.
    pub fn url(&self) -> String {
        let host = match self.addr.ip() {
            ip if ip.is_unspecified() => "127.0.0.1".to_string(),
            IpAddr::V6(ip) => format!("[{ip}]"),
            ip => ip.to_string(),
        };
        format!("http://{host}:{}/?token={}", self.addr.port(), self.token)
    }
    /// Runs until the process ends.
    pub async fn wait(self) -> Result<()> {
        self.task
            .await
            .map_err(|e| Error::io("server task", std::io::Error::other(e)))
    }
    pub fn stop(&self) {
        self.task.abort();
    }
}

/// Blocking entry point for the CLI: listens, prints the URL, serves until killed.
pub fn serve(config: ServerConfig) -> Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| Error::io("starting the async runtime", e))?;
    rt.block_on(async move {
        let open = config.open_browser;
        let server = start(config).await?;
        let url = server.url();
        // A closed standard output only loses the line: the server runs on.
        use std::io::Write;
        let mut o = std::io::stdout();
        let _ = writeln!(o, "runcast view: {url}").and_then(|()| o.flush());
        if open {
            // Best effort: a missing xdg-open or display is not an error.
            let _ = std::process::Command::new("xdg-open")
                .arg(&url)
                .stdout(std::process::Stdio::null())
                .stderr(std::process::Stdio::null())
                .spawn();
        }
        server.wait().await
    })
}

struct App {
    vol: Arc<Volume>,
    token: String,
    port: u16,
    loopback: bool,
    limits: Limits,
    source: SourceFactory,
    hello: serde_json::Value,
    initial_tf: TransferFunction,
    initial_tf2: TransferFunction,
    settings: ViewSettings,
    camera: Camera,
    sessions: AtomicUsize,
    /// Every page's cache bytes now, as its worker last reported them.
    cache_use: std::sync::Mutex<Vec<std::sync::Weak<AtomicUsize>>>,
    /// The frames being drawn, all pages together.
    frame_memory: Arc<session::FrameMemory>,
}

/// The cache memory a page's next build may use: its own limit, its share of the total among
/// the pages connected, and no more than the other pages' caches leave of the total. (The
/// share alone let pages that joined one after another each take the share of their time:
/// six deep zooms held 6 GiB against a 4 GiB total.) The other caches count as their
/// workers last reported them: a run image being built as it grows (its build asks for room
/// as each row begins, and stops, as if at its own limit, once the other pages' caches leave
/// it none), an exact cache at the most it may need from just before it is built (where that
/// finds no room, the page decodes), and the rest after each frame.
fn page_cache_limit(limits: &Limits, pages: usize, others: usize) -> usize {
    limits
        .max_cache_bytes
        .min(limits.max_total_cache_bytes / pages.max(1))
        .min(limits.max_total_cache_bytes.saturating_sub(others))
}

/// The cache bytes of every page but `mine`, as their workers last reported them (a build
/// reports as it grows).
fn others_cache_use(app: &App, mine: &Arc<AtomicUsize>) -> usize {
    app.cache_use.lock().map_or(0, |v| {
        v.iter()
            .filter_map(std::sync::Weak::upgrade)
            .filter(|u| !Arc::ptr_eq(u, mine))
            .map(|u| u.load(Ordering::SeqCst))
            .sum()
    })
}

/// Listens and serves in the current tokio runtime; returns once the port is bound.
pub async fn start(mut config: ServerConfig) -> Result<Server> {
    let loopback = config.bind.is_loopback();
    if !loopback && !config.allow_remote {
        return Err(Error::Invalid(format!(
            "refusing to listen on {} without the explicit remote flag (--bind)",
            config.bind
        )));
    }
    if !loopback {
        warn(&format!(
            "runcast view: WARNING: listening on {} — anyone who can reach it and has the token can use the \
             editor; the connection is unencrypted",
            config.bind
        ));
    }
    let mut listener = None;
    if config.port == 0 {
        for &p in &config.preferred_ports {
            if let Ok(l) = tokio::net::TcpListener::bind((config.bind, p)).await {
                listener = Some(l);
                break;
            }
        }
    }
    if listener.is_none()
        && let (Some(a), Some(b)) = (
            config.preferred_ports.first(),
            config.preferred_ports.last(),
        )
    {
        warn(&format!(
            "runcast view: ports {a}..{b} are taken, so this run takes another: the pages of \
             earlier runs keep their stored work under those ports"
        ));
    }
    let listener = match listener {
        Some(l) => l,
        None => tokio::net::TcpListener::bind((config.bind, config.port))
            .await
            .map_err(|e| Error::io(format!("listening on {}:{}", config.bind, config.port), e))?,
    };
    let addr = listener
        .local_addr()
        .map_err(|e| Error::io("the listening address", e))?;
    let token = random_token()?;
    let initial_tf = match config.initial_tf.take() {
        Some(tf) => tf,
        None => runcast::transfer::default_for(&config.volume, &config.volume_name),
    };
    config
        .settings
        .validate(config.limits.max_side)
        .map_err(|e| Error::Invalid(format!("initial settings: {e}")))?;
    config
        .camera
        .validate()
        .map_err(|e| Error::Invalid(format!("initial camera: {e}")))?;
    let initial_tf2 = match config.initial_tf2.take() {
        Some(tf) => tf,
        None => default_tf2(&config.volume),
    };
    // Block ranges, which every page's previews and direct frames skip empty space by, are
    // built here once: built lazily, twenty pages opening at once each built them again.
    let vol = config.volume.clone();
    let _ = tokio::task::spawn_blocking(move || {
        vol.blocks();
    })
    .await;
    let hello = hello(&config, &initial_tf, &initial_tf2);
    let max_connections = config.limits.max_connections;
    let frame_memory = Arc::new(session::FrameMemory::new(
        config.limits.max_total_frame_bytes,
    ));
    let app = Arc::new(App {
        vol: config.volume,
        token: token.clone(),
        port: addr.port(),
        loopback,
        limits: config.limits,
        source: config.source,
        hello,
        initial_tf,
        initial_tf2,
        settings: config.settings,
        camera: config.camera,
        sessions: AtomicUsize::new(0),
        cache_use: std::sync::Mutex::new(Vec::new()),
        frame_memory,
    });
    let router = Router::new()
        .route("/", get(index))
        .route("/ws", get(ws_handler))
        .route("/{file}", get(asset))
        .with_state(app);
    let task = tokio::spawn(accept_loop(listener, router, max_connections));
    Ok(Server { addr, token, task })
}

/// A client that has not sent a whole request head by then is dropped, and so is a kept-alive
/// connection idle that long: a page's requests come at once, and its socket is a WebSocket.
const HEADER_TIMEOUT: Duration = Duration::from_secs(10);

/// The HTTP connections open (WebSockets, once upgraded, are pages and counted as those), and
/// when each last began a request: when all [`Limits::max_connections`] places are taken, a
/// new connection closes the one idle longest. Without that, a local client holding every
/// place with idle connections kept pages out until the header timeout, and again as soon
/// as it opened the next ones; now a page's requests, the newest, are the last to go.
#[derive(Default)]
struct Conns {
    open: std::sync::Mutex<Vec<Arc<Conn>>>,
    next: std::sync::atomic::AtomicU64,
}

struct Conn {
    id: u64,
    /// Milliseconds from the accept loop's start to the connection's last request (or to its
    /// accept, before its first).
    last: std::sync::atomic::AtomicU64,
    close: tokio::sync::Notify,
}

/// A connection's place: its entry in the list and its permit, given up together (the entry
/// first, in `drop`, then the permit with the fields).
struct Place {
    conns: Arc<Conns>,
    conn: Arc<Conn>,
    _permit: tokio::sync::OwnedSemaphorePermit,
}

impl Drop for Place {
    fn drop(&mut self) {
        self.conns.remove(&self.conn);
    }
}

impl Conns {
    fn add(&self, now: u64) -> Arc<Conn> {
        let c = Arc::new(Conn {
            id: self.next.fetch_add(1, Ordering::Relaxed),
            last: now.into(),
            close: tokio::sync::Notify::new(),
        });
        if let Ok(mut v) = self.open.lock() {
            v.push(c.clone());
        }
        c
    }
    fn remove(&self, c: &Conn) {
        if let Ok(mut v) = self.open.lock()
            && let Some(k) = v.iter().position(|o| o.id == c.id)
        {
            v.swap_remove(k);
        }
    }
    /// Tells the connection idle longest to close; false if there is none.
    fn close_idlest(&self) -> bool {
        let Ok(v) = self.open.lock() else {
            return false;
        };
        match v.iter().min_by_key(|c| c.last.load(Ordering::Relaxed)) {
            Some(c) => {
                // Stored if the connection's task is not waiting yet.
                c.close.notify_one();
                true
            }
            None => false,
        }
    }
}

/// Accepts connections until the task is aborted. axum's `serve` would do, but it sets no
/// header timeout, so connections that never finish a request stayed open until the process
/// ran out of files and stopped answering, and it does not bound how many are open.
async fn accept_loop(listener: tokio::net::TcpListener, router: Router, max: usize) {
    use tower::ServiceExt;
    let open = Arc::new(tokio::sync::Semaphore::new(max.max(1)));
    let conns = Arc::new(Conns::default());
    let start = Instant::now();
    let ms = move || start.elapsed().as_millis() as u64;
    loop {
        let tcp = match listener.accept().await {
            Ok((tcp, _)) => tcp,
            Err(e) => {
                // Out of files or a reset before accept: wait a little, then go on.
                warn(&format!("runcast view: accept: {e}"));
                tokio::time::sleep(Duration::from_millis(50)).await;
                continue;
            }
        };
        let permit = match open.clone().try_acquire_owned() {
            Ok(p) => p,
            Err(tokio::sync::TryAcquireError::Closed) => return,
            Err(tokio::sync::TryAcquireError::NoPermits) => {
                // Make room; the closed connection's task gives its place back at once.
                conns.close_idlest();
                match open.clone().acquire_owned().await {
                    Ok(p) => p,
                    Err(_) => return,
                }
            }
        };
        // Frames are written as soon as they are ready: no Nagle delay behind the last segment.
        let _ = tcp.set_nodelay(true);
        let me = conns.add(ms());
        let (seen, done) = (me.clone(), me.clone());
        // A connection is busy from a request's head to its response.
        let svc = hyper_util::service::TowerToHyperService::new(
            router
                .clone()
                .map_request(move |r: axum::http::Request<hyper::body::Incoming>| {
                    seen.last.store(ms(), Ordering::Relaxed);
                    r.map(axum::body::Body::new)
                })
                .map_response(move |r| {
                    done.last.store(ms(), Ordering::Relaxed);
                    r
                }),
        );
        // Leaves the list however the task ends, before its place is given back.
        let place = Place {
            conns: conns.clone(),
            conn: me.clone(),
            _permit: permit,
        };
        tokio::spawn(async move {
            let mut b = hyper::server::conn::http1::Builder::new();
            b.timer(hyper_util::rt::TokioTimer::new())
                .header_read_timeout(HEADER_TIMEOUT);
            let conn = b.serve_connection(hyper_util::rt::TokioIo::new(tcp), svc);
            // Done once closed, or upgraded to a WebSocket: its page runs on in its own task.
            tokio::select! {
                _ = conn.with_upgrades() => {}
                _ = me.close.notified() => {}
            }
            drop(place);
        });
    }
}

fn random_token() -> Result<String> {
    let mut b = [0u8; 16];
    getrandom::fill(&mut b)
        .map_err(|e| Error::io("no randomness for the token", std::io::Error::other(e)))?;
    Ok(b.iter().map(|x| format!("{x:02x}")).collect())
}

/// TF B of the two-TF modes: bone for CT-like volumes, else a warm ramp over the upper half.
fn default_tf2(vol: &Volume) -> TransferFunction {
    if vol.looks_like_ct()
        && let Ok(tf) = runcast::transfer::preset("ct-bone")
    {
        return tf;
    }
    TransferFunction {
        name: "upper-half".into(),
        units: runcast::transfer::Units::Relative,
        opacity: vec![[0.0, 0.0], [0.5, 0.0], [1.0, 0.6]],
        color: vec![[0.5, 1.0, 0.4, 0.1], [1.0, 1.0, 0.9, 0.5]],
        shading: None,
    }
}

/// Messages longer than this are parsed on a blocking thread.
const LONG_MESSAGE: usize = 64 << 10;

/// The first message to every page: the volume, its histogram, the presets, the starting TFs,
/// settings and view, and the server's limits.
fn hello(
    config: &ServerConfig,
    tf: &TransferFunction,
    tf2: &TransferFunction,
) -> serde_json::Value {
    let (vol, name) = (&*config.volume, &config.volume_name);
    let (settings, camera, limits) = (&config.settings, &config.camera, &config.limits);
    // How `runcast render` reads the same volume, for the page's command.
    let args = if config.volume_args.is_empty() {
        std::slice::from_ref(name)
    } else {
        &config.volume_args[..]
    };
    let d = vol.domain();
    let hist = vol.histogram(d.len().clamp(1, 1024));
    let presets: Vec<TransferFunction> = runcast::transfer::PRESETS
        .iter()
        .filter_map(|p| runcast::transfer::preset(p).ok())
        .collect();
    json!({
        "type": "hello",
        "server": env!("CARGO_PKG_VERSION"),
        "volume": {
            "name": name,
            "args": args,
            "dims": vol.dims(),
            "spacing": vol.spacing(),
            "scalar_type": vol.scalar_type().name(),
            "value_range": [vol.value_range().0, vol.value_range().1],
            "domain": d,
            "hu_offset": vol.hu_offset(),
            "hounsfield": vol.hounsfield,
            // Whether values mean anything in HU: the page shows HU only then.
            "ct": vol.looks_like_ct(),
            // A file without orientation is drawn in index order, which may be upside down.
            "oriented": vol.metadata.iter().any(|(k, _)| k == "orientation"),
        },
        "histogram": hist,
        "presets": presets,
        "tf": tf,
        "tf2": tf2,
        "modes": protocol::Mode::NAMES,
        "settings": settings,
        "camera": camera,
        "limits": {
            "max_side": limits.max_side,
            "max_points": runcast::transfer::MAX_POINTS,
            "max_message": MAX_MESSAGE,
            "preview_side": session::PREVIEW_SIDE,
            "max_levels": protocol::MAX_LEVELS,
        },
    })
}

/// The embedded page: nothing is ever read from disk.
const ASSETS: &[(&str, &str, &str)] = &[
    (
        "index.html",
        "text/html; charset=utf-8",
        include_str!("../assets/index.html"),
    ),
    (
        "style.css",
        "text/css; charset=utf-8",
        include_str!("../assets/style.css"),
    ),
    (
        "main.js",
        "text/javascript; charset=utf-8",
        include_str!("../assets/main.js"),
    ),
    (
        "tfeditor.js",
        "text/javascript; charset=utf-8",
        include_str!("../assets/tfeditor.js"),
    ),
    (
        "tfmodel.js",
        "text/javascript; charset=utf-8",
        include_str!("../assets/tfmodel.js"),
    ),
    (
        "favicon.svg",
        "image/svg+xml",
        include_str!("../assets/favicon.svg"),
    ),
];

fn host_ok(app: &App, headers: &HeaderMap) -> bool {
    let Some(host) = headers.get(header::HOST).and_then(|h| h.to_str().ok()) else {
        return false;
    };
    if !app.loopback {
        return true;
    }
    let p = app.port;
    [
        format!("127.0.0.1:{p}"),
        format!("localhost:{p}"),
        format!("[::1]:{p}"),
    ]
    .iter()
    .any(|h| h == host)
}

fn forbidden(why: &'static str) -> Response {
    (StatusCode::FORBIDDEN, why).into_response()
}

async fn index(State(app): State<Arc<App>>, headers: HeaderMap) -> Response {
    serve_asset(&app, &headers, "index.html")
}

async fn asset(
    State(app): State<Arc<App>>,
    headers: HeaderMap,
    Path(file): Path<String>,
) -> Response {
    serve_asset(&app, &headers, &file)
}

fn serve_asset(app: &App, headers: &HeaderMap, file: &str) -> Response {
    if !host_ok(app, headers) {
        return forbidden("unexpected Host header");
    }
    let Some((_, ty, body)) = ASSETS.iter().find(|(n, _, _)| *n == file) else {
        return (StatusCode::NOT_FOUND, "not found").into_response();
    };
    let mut r = (*body).into_response();
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(ty));
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    // The token is in the URL: never send it on as a referrer.
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(
            "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; \
             connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'",
        ),
    );
    r
}

fn ct_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

async fn ws_handler(
    State(app): State<Arc<App>>,
    headers: HeaderMap,
    RawQuery(query): RawQuery,
    ws: std::result::Result<
        WebSocketUpgrade,
        axum::extract::ws::rejection::WebSocketUpgradeRejection,
    >,
) -> Response {
    let token = query
        .as_deref()
        .unwrap_or("")
        .split('&')
        .find_map(|kv| kv.strip_prefix("token="))
        .unwrap_or("");
    if !ct_eq(token.as_bytes(), app.token.as_bytes()) {
        return forbidden("missing or wrong token");
    }
    if !host_ok(&app, &headers) {
        return forbidden("unexpected Host header");
    }
    // Only the page this server served may connect: its origin is http://<Host>.
    let host = headers
        .get(header::HOST)
        .and_then(|h| h.to_str().ok())
        .unwrap_or("");
    let origin = headers
        .get(header::ORIGIN)
        .and_then(|h| h.to_str().ok())
        .unwrap_or("");
    if origin != format!("http://{host}") {
        return forbidden("foreign Origin");
    }
    let ws = match ws {
        Ok(ws) => ws,
        Err(e) => return e.into_response(),
    };
    // Given back when the last holder goes: the page, its worker, its last build, or, if the
    // handshake fails, the upgrade callback that never runs.
    let n = app.sessions.fetch_add(1, Ordering::SeqCst);
    let slot = Arc::new(Slot(app.clone()));
    if n >= app.limits.max_sessions {
        return (StatusCode::SERVICE_UNAVAILABLE, "too many pages connected").into_response();
    }
    // Frames above the app limit are still read (up to 2x) so that they get an error reply
    // instead of a dropped connection.
    ws.max_message_size(2 * MAX_MESSAGE)
        .max_frame_size(2 * MAX_MESSAGE)
        .on_upgrade(move |socket| page(app, socket, slot))
}

/// One of the server's page places (see [`Limits::max_sessions`]), given back on drop.
struct Slot(Arc<App>);

impl Drop for Slot {
    fn drop(&mut self) {
        self.0.sessions.fetch_sub(1, Ordering::SeqCst);
    }
}

/// A token bucket: never waits, only says whether a message may pass.
struct Bucket {
    tokens: f64,
    last: Instant,
    rate: f64,
    burst: f64,
    dropped: u64,
    last_warned: Option<Instant>,
}

impl Bucket {
    fn take(&mut self) -> bool {
        let now = Instant::now();
        self.tokens =
            (self.tokens + now.duration_since(self.last).as_secs_f64() * self.rate).min(self.burst);
        self.last = now;
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            self.dropped += 1;
            false
        }
    }
}

fn text(v: serde_json::Value) -> Message {
    Message::Text(v.to_string().into())
}

/// No ping waits for its answer (see `page`).
const NO_PING: u64 = u64::MAX;

fn error_msg(message: impl Into<String>, version: Option<u32>) -> Message {
    text(json!({"type": "error", "message": message.into(), "version": version}))
}

async fn page(app: Arc<App>, socket: WebSocket, slot: Arc<Slot>) {
    let (mut sink, mut stream) = socket.split();
    // Bounded: the worker waits for a slow page (its mailbox coalesces meanwhile); the reader
    // only ever try_sends, so input handling never blocks.
    let (tx, mut rx) = mpsc::channel::<Message>(16);
    let silent_after = app.limits.silent_after;
    let opened = Instant::now();
    // When the oldest ping not yet answered went out, in ms since `opened` (NO_PING: none).
    // Its clock starts once it is sent, not queued: on a slow link a ping waits behind the
    // frames before it, and the page is alive while they go out.
    let ping_out = Arc::new(std::sync::atomic::AtomicU64::new(NO_PING));
    let ping_w = ping_out.clone();
    // Ends when the page goes, or when one message has not gone out in `silent_after`: the
    // page stopped reading, and the reader below closes it.
    let outbox = Arc::new(session::Outbox::default());
    let out_w = outbox.clone();
    let mut writer = tokio::spawn(async move {
        while let Some(m) = rx.recv().await {
            let ping = matches!(m, Message::Ping(_));
            let frame = match &m {
                Message::Binary(b) => b.len(),
                _ => 0,
            };
            let sent = tokio::time::timeout(silent_after, sink.send(m)).await;
            if frame > 0 {
                out_w.written(frame);
            }
            match sent {
                Ok(Ok(())) if ping => {
                    let ms = opened.elapsed().as_millis().min(NO_PING as u128 - 1) as u64;
                    let _ =
                        ping_w.compare_exchange(NO_PING, ms, Ordering::Relaxed, Ordering::Relaxed);
                }
                Ok(Ok(())) => {}
                _ => return,
            }
        }
        let _ = tokio::time::timeout(silent_after, sink.close()).await;
    });
    let _ = tx.send(text(app.hello.clone())).await;
    let cache_use = Arc::new(AtomicUsize::new(0));
    let shown_use = Arc::new(AtomicUsize::new(0));
    if let Ok(mut v) = app.cache_use.lock() {
        v.retain(|u| u.strong_count() > 0);
        v.push(Arc::downgrade(&cache_use));
    }
    let init = session::SessionInit {
        vol: app.vol.clone(),
        source: (app.source)(app.vol.clone()),
        tf: app.initial_tf.clone(),
        tf2: app.initial_tf2.clone(),
        settings: app.settings.clone(),
        camera: app.camera.clone(),
        max_cache_bytes: {
            let app = app.clone();
            let mine = cache_use.clone();
            Arc::new(move || {
                let pages = app.sessions.load(Ordering::SeqCst);
                page_cache_limit(&app.limits, pages, others_cache_use(&app, &mine))
            })
        },
        cache_room: {
            let app = app.clone();
            let mine = cache_use.clone();
            let shown = shown_use.clone();
            Arc::new(move |bytes: u64| {
                // With the copy of the last frame the page keeps beside its caches.
                let bytes = usize::try_from(bytes)
                    .unwrap_or(usize::MAX)
                    .saturating_add(shown.load(Ordering::SeqCst));
                // Stored before the others are read, as theirs are: of two pages asking at
                // once, one sees the other's bytes. Refused, the page holds what it held.
                let before = mine.swap(bytes, Ordering::SeqCst);
                let fits = others_cache_use(&app, &mine).saturating_add(bytes)
                    <= app.limits.max_total_cache_bytes;
                if !fits {
                    mine.store(before, Ordering::SeqCst);
                }
                fits
            })
        },
        cache_use,
        shown_use,
        out: tx.clone(),
        hold: slot,
        outbox,
        frame_memory: app.frame_memory.clone(),
    };
    let mb = match session::start(init) {
        Ok(mb) => mb,
        Err(e) => {
            let _ = tx
                .send(error_msg(format!("could not start a renderer: {e}"), None))
                .await;
            drop(tx);
            let _ = writer.await;
            return;
        }
    };
    let _end = PageEnd(mb.clone(), writer.abort_handle());
    let mut bucket = Bucket {
        tokens: app.limits.burst,
        last: Instant::now(),
        rate: app.limits.rate_per_sec,
        burst: app.limits.burst,
        dropped: 0,
        last_warned: None,
    };
    // WebSocket pings from the page: the protocol answers each with a pong, which waits in the
    // socket's write buffer while the page does not read, so a flood of them would grow it
    // without bound. Pages never send them (browsers give scripts no way to); a few are let
    // through, more close the socket.
    let mut their_pings = Bucket {
        tokens: 10.0,
        last: Instant::now(),
        rate: 2.0,
        burst: 10.0,
        dropped: 0,
        last_warned: None,
    };
    let importing = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut pings = tokio::time::interval(app.limits.ping_every.max(Duration::from_millis(10)));
    pings.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        let msg = tokio::select! {
            msg = stream.next() => msg,
            _ = pings.tick() => {
                match ping_out.load(Ordering::Relaxed) {
                    NO_PING => {
                        let _ = tx.try_send(Message::Ping(Default::default()));
                    }
                    // Unanswered that long: the page does not read what it is sent.
                    at if opened.elapsed() >= Duration::from_millis(at) + silent_after => break,
                    _ => {}
                }
                continue;
            }
            _ = &mut writer => break,
        };
        let msg = match msg {
            Some(Ok(m)) => m,
            // Gone, or a protocol error or oversized frame: the socket is unusable.
            None | Some(Err(_)) => break,
        };
        let t = match msg {
            Message::Text(t) => t,
            Message::Binary(_) => {
                let _ = tx.try_send(error_msg("binary messages are not accepted", None));
                continue;
            }
            Message::Close(_) => break,
            Message::Pong(_) => {
                ping_out.store(NO_PING, Ordering::Relaxed);
                continue;
            }
            Message::Ping(_) if !their_pings.take() => break,
            _ => continue,
        };
        if !bucket.take() {
            if bucket
                .last_warned
                .is_none_or(|w| w.elapsed().as_secs_f64() >= 1.0)
            {
                bucket.last_warned = Some(Instant::now());
                let m = format!("rate limit: {} messages dropped so far", bucket.dropped);
                // At most one notice a second, delivered even when the queue is full right
                // now, without making the reader wait for it.
                let tx = tx.clone();
                tokio::spawn(async move { tx.send(error_msg(m, None)).await });
            }
            continue;
        }
        // A long message (a TF of thousands of points, up to a MiB) is parsed off the async
        // workers, which serve every page's socket: four pages sending them held a fifth's
        // pings for most of a second.
        let parsed = if t.len() > LONG_MESSAGE {
            let max_side = app.limits.max_side;
            match tokio::task::spawn_blocking(move || protocol::parse(t.as_str(), max_side)).await {
                Ok(p) => p,
                Err(_) => break,
            }
        } else {
            protocol::parse(t.as_str(), app.limits.max_side)
        };
        match parsed {
            Err(e) => {
                let _ = tx.try_send(error_msg(e.message, e.version));
            }
            Ok(ClientMsg::Tf { version, tf }) => mb.tf(version, tf),
            Ok(ClientMsg::Tf2 { version, tf }) => mb.tf2(version, tf),
            Ok(ClientMsg::Settings { version, settings }) => mb.settings(version, settings),
            Ok(ClientMsg::Camera {
                version,
                camera,
                interactive,
            }) => mb.camera(version, camera, interactive),
            Ok(ClientMsg::Ping { id }) => {
                let _ = tx.try_send(text(json!({"type": "pong", "id": id})));
            }
            Ok(ClientMsg::Import { format, text: body }) => {
                if importing.swap(true, Ordering::SeqCst) {
                    let _ = tx.try_send(error_msg("an import is already running", None));
                    continue;
                }
                let (tx, importing) = (tx.clone(), importing.clone());
                tokio::spawn(async move {
                    let res = tokio::task::spawn_blocking(move || import(format, &body)).await;
                    let reply = match res {
                        Ok(Ok(tfs)) => text(json!({"type": "imported", "tfs": tfs})),
                        Ok(Err(e)) => error_msg(format!("import: {e:#}"), None),
                        Err(_) => error_msg("import failed", None),
                    };
                    // Only once the reply is queued may another import start: a page that
                    // does not read would otherwise pile up replies without bound.
                    let _ = tx.send(reply).await;
                    importing.store(false, Ordering::SeqCst);
                });
            }
        }
    }
    mb.close();
    drop(tx);
    // The worker's sender keeps the writer alive until it exits; don't wait on a dead peer.
    writer.abort();
}

/// Closes a page's mailbox and stops its writer however [`page`] ends, a panic or the task
/// dropped at shutdown included: the worker would otherwise wait on its mailbox for good,
/// holding the page's slot and memory.
struct PageEnd(session::Mailbox, tokio::task::AbortHandle);

impl Drop for PageEnd {
    fn drop(&mut self) {
        self.0.close();
        self.1.abort();
    }
}

fn import(format: ImportFormat, text: &str) -> Result<Vec<TransferFunction>> {
    Ok(match format {
        ImportFormat::Slicer => runcast::tfimport::from_slicer_presets(text)?,
        ImportFormat::Paraview => runcast::tfimport::from_paraview_json(text)?,
        ImportFormat::Runcast => vec![TransferFunction::from_json(text)?],
    })
}

/// A line on standard error; a closed one (`2>&-`) only loses it.
fn warn(line: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "{line}");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_page_gets_what_the_other_caches_leave() {
        let gib = 1usize << 30;
        let limits = Limits {
            max_cache_bytes: 2 * gib,
            max_total_cache_bytes: 4 * gib,
            ..Limits::default()
        };
        // Alone: its own limit. Among four: a quarter of the total.
        assert_eq!(page_cache_limit(&limits, 1, 0), 2 * gib);
        assert_eq!(page_cache_limit(&limits, 4, 0), gib);
        // Pages that joined earlier hold 3.5 GiB: half a GiB is left, whatever the share.
        assert_eq!(page_cache_limit(&limits, 2, 3 * gib + gib / 2), gib / 2);
        assert_eq!(page_cache_limit(&limits, 3, 5 * gib), 0);
    }
}
