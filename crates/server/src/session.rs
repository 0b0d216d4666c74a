//! One page's rendering: a single-slot mailbox the WebSocket reader writes into, and a worker
//! thread that renders the latest state and, while the page sends nothing, does the work its
//! source defers to idle time. Newer changes overwrite older ones in the mailbox, so
//! the work queued per page is bounded by one TF, one settings and one camera whatever the
//! client sends, and frames are only ever made for the newest state.

use crate::protocol::{
    FLAG_PREVIEW, FrameHeader, HEADER_LEN, KIND_PNG, KIND_RGBA, KIND_RGBA_RECT, ViewSettings,
};
use crate::source::{BuildSettings, BuildStats, FrameSource, preview};
use axum::extract::ws::Message;
use runcast::{Camera, Image, TransferFunction, Volume};
use serde_json::json;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

/// Longest side of a preview frame.
pub const PREVIEW_SIDE: u32 = 256;

/// How long the page must send nothing before the source does its deferred work: longer than
/// the gaps between the edits of a drag.
const IDLE_AFTER: Duration = Duration::from_millis(50);
/// The threads previews are drawn on, apart from the pool full frames and builds share.
fn preview_pool() -> Option<&'static rayon::ThreadPool> {
    static POOL: std::sync::OnceLock<Option<rayon::ThreadPool>> = std::sync::OnceLock::new();
    POOL.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(rayon::current_num_threads().clamp(1, 4))
            .thread_name(|i| format!("runcast-preview-{i}"))
            .build()
            .ok()
    })
    .as_ref()
}

/// How long a new page's worker waits for the page's own state before it builds the defaults.
const FIRST_WORD: Duration = Duration::from_millis(500);

#[derive(Default)]
struct Inbox {
    tf: Option<(u32, TransferFunction)>,
    tf2: Option<(u32, TransferFunction)>,
    settings: Option<(u32, ViewSettings)>,
    camera: Option<(u32, Camera, bool)>,
    build_done: Option<(Box<dyn FrameSource>, crate::Result<BuildStats>)>,
    closed: bool,
}

impl Inbox {
    fn is_empty(&self) -> bool {
        self.tf.is_none()
            && self.tf2.is_none()
            && self.settings.is_none()
            && self.camera.is_none()
            && self.build_done.is_none()
    }
}

/// The reader's handle on a page's worker.
#[derive(Clone)]
pub struct Mailbox(Arc<(Mutex<Inbox>, Condvar, FrameStop)>);

/// Whether the frame being drawn is still wanted, asked by sources whose frames take long
/// (the direct renderer at large sizes takes seconds): not once the page has gone, nor once
/// it has sent something newer and the frame has run for [`FrameStop::AFTER`]. Shorter
/// frames end, so that a page dragging a control still sees whole frames of the states it
/// passes through; a longer one is given up, and the newest state gets a preview at once and
/// its own frame next. Atomics, as sources ask for every tile.
#[derive(Default)]
struct FrameStop {
    /// Something came that the worker has not taken yet.
    news: AtomicBool,
    closed: AtomicBool,
    /// When the frame being drawn started, in nanoseconds after `base`.
    started: AtomicU64,
    base: std::sync::OnceLock<Instant>,
}

impl FrameStop {
    const AFTER: Duration = Duration::from_millis(250);

    fn now(&self) -> u64 {
        let base = self.base.get_or_init(Instant::now);
        u64::try_from(base.elapsed().as_nanos()).unwrap_or(u64::MAX)
    }
    fn start_frame(&self) {
        self.started.store(self.now(), Ordering::Relaxed);
    }
    fn stop(&self) -> bool {
        self.closed.load(Ordering::Relaxed)
            || (self.news.load(Ordering::Relaxed)
                && self
                    .now()
                    .saturating_sub(self.started.load(Ordering::Relaxed))
                    >= Self::AFTER.as_nanos() as u64)
    }
}

impl Mailbox {
    fn with(&self, f: impl FnOnce(&mut Inbox)) {
        // A poisoned lock means the worker panicked; the page then gets no more frames, which
        // is all that can be done, and the reader must not panic too.
        if let Ok(mut g) = self.0.0.lock() {
            f(&mut g);
            self.0.1.notify_one();
        }
    }
    /// As [`Mailbox::with`], for what the page sent: a frame of an older state may stop. The
    /// flag is raised under the lock, so that the worker, which takes the inbox and lowers it
    /// under the same lock, never sees it raised for changes it has already taken.
    fn news(&self, f: impl FnOnce(&mut Inbox)) {
        self.with(|i| {
            f(i);
            self.0.2.news.store(true, Ordering::Relaxed);
        });
    }
    pub fn tf(&self, version: u32, tf: TransferFunction) {
        self.news(|i| i.tf = Some((version, tf)));
    }
    pub fn tf2(&self, version: u32, tf: TransferFunction) {
        self.news(|i| i.tf2 = Some((version, tf)));
    }
    pub fn settings(&self, version: u32, s: ViewSettings) {
        self.news(|i| i.settings = Some((version, s)));
    }
    pub fn camera(&self, version: u32, c: Camera, interactive: bool) {
        self.news(|i| i.camera = Some((version, c, interactive)));
    }
    pub fn close(&self) {
        self.with(|i| i.closed = true);
        self.0.2.closed.store(true, Ordering::Relaxed);
    }
}

pub struct SessionInit {
    pub vol: Arc<Volume>,
    pub source: Box<dyn FrameSource>,
    pub tf: TransferFunction,
    /// TF B of merge and intermix.
    pub tf2: TransferFunction,
    pub settings: ViewSettings,
    pub camera: Camera,
    /// Cache memory this page's next build may use (shrinks as other pages connect and
    /// fill their caches).
    pub max_cache_bytes: Arc<dyn Fn() -> usize + Send + Sync>,
    /// Where the worker keeps the bytes its cache holds, for other pages' limits.
    pub cache_use: Arc<std::sync::atomic::AtomicUsize>,
    /// Asked as a build grows: records the bytes it holds in `cache_use` and says whether the
    /// other pages' caches leave it that much of the memory all pages share. It adds
    /// `shown_use` to what it is asked.
    pub cache_room: runcast::runimage::MemoryRoom,
    /// Bytes of the copy of the last frame the worker keeps (to send the next as a changed
    /// rectangle), which count with its caches in `cache_use`.
    pub shown_use: Arc<std::sync::atomic::AtomicUsize>,
    pub out: mpsc::Sender<Message>,
    /// The page's place among the server's pages, held until the page's worker and its last
    /// build have ended: a build goes on after its page closes, and it counts against the
    /// page limit and the memory shared out until it does.
    pub hold: Arc<dyn std::any::Any + Send + Sync>,
    /// The bytes of frames queued for the page's socket.
    pub outbox: Arc<Outbox>,
    /// What the frames all pages are drawing at once may take, shared by the server's pages.
    pub frame_memory: Arc<FrameMemory>,
}

/// The memory of the frames being drawn, shared by all pages: a full frame takes its image,
/// its tiles, its bytes for the socket and the copy the page keeps, about
/// [`FrameMemory::PER_PIXEL`] bytes a pixel, and waits until that fits. (Twelve pages drawing
/// 8192² frames at once took 13 GB and ended the server.) A frame larger than the whole
/// budget is drawn alone.
pub struct FrameMemory {
    max: usize,
    used: Mutex<usize>,
    freed: Condvar,
}

impl FrameMemory {
    pub const PER_PIXEL: usize = 40;

    pub fn new(max: usize) -> Self {
        FrameMemory {
            max,
            used: Mutex::new(0),
            freed: Condvar::new(),
        }
    }

    /// Waits until `n` bytes fit (or no other frame is being drawn); `None` once `gone()`
    /// says the frame is no longer wanted. The bytes are given back when the ticket drops.
    pub fn take(self: &Arc<Self>, n: usize, gone: impl Fn() -> bool) -> Option<FrameTicket> {
        let mut u = self.used.lock().unwrap_or_else(|e| e.into_inner());
        while *u > 0 && u.saturating_add(n) > self.max {
            if gone() {
                return None;
            }
            u = self
                .freed
                .wait_timeout(u, Duration::from_millis(20))
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
        *u += n;
        Some(FrameTicket(self.clone(), n))
    }

    /// Bytes taken now.
    pub fn used(&self) -> usize {
        *self.used.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// Bytes of [`FrameMemory`] held while a frame is drawn.
pub struct FrameTicket(Arc<FrameMemory>, usize);

impl Drop for FrameTicket {
    fn drop(&mut self) {
        let mut u = self.0.used.lock().unwrap_or_else(|e| e.into_inner());
        *u = u.saturating_sub(self.1);
        self.0.freed.notify_all();
    }
}

/// The bytes of frames queued for a page's socket and not yet written. The queue holds a
/// number of messages; frames of a large image are megabytes each, so the worker also waits
/// while their bytes pass [`Outbox::BUDGET`]: a page that reads slowly holds a couple of
/// frames, not sixteen messages of them.
#[derive(Default)]
pub struct Outbox {
    bytes: Mutex<usize>,
    drained: Condvar,
}

impl Outbox {
    /// Two frames of a 2048² image (RGBA) and some; a larger frame (`--max-size` up to 8192)
    /// goes alone, once the queue is empty.
    pub const BUDGET: usize = 40 << 20;

    /// Waits until `n` more bytes fit, or nothing is queued (a frame larger than the budget
    /// goes alone); false if `gone()` says the socket closed meanwhile.
    pub fn reserve(&self, n: usize, gone: impl Fn() -> bool) -> bool {
        let mut b = self.bytes.lock().unwrap_or_else(|e| e.into_inner());
        while *b > 0 && b.saturating_add(n) > Self::BUDGET {
            if gone() {
                return false;
            }
            b = self
                .drained
                .wait_timeout(b, Duration::from_millis(50))
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
        *b += n;
        true
    }

    /// `n` bytes have left the queue (written, or dropped with the socket).
    pub fn written(&self, n: usize) {
        let mut b = self.bytes.lock().unwrap_or_else(|e| e.into_inner());
        *b = b.saturating_sub(n);
        self.drained.notify_all();
    }

    /// Bytes queued now.
    pub fn queued(&self) -> usize {
        *self.bytes.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// Starts a page's worker thread; it ends when the mailbox is closed or the page goes away.
pub fn start(init: SessionInit) -> std::io::Result<Mailbox> {
    let mb = Mailbox(Arc::new((
        Mutex::new(Inbox::default()),
        Condvar::new(),
        FrameStop::default(),
    )));
    let worker_mb = mb.clone();
    std::thread::Builder::new()
        .name("runcast-view".into())
        .spawn(move || {
            let mut w = Worker::new(init, worker_mb);
            if let Some(src) = w.source.as_mut() {
                let mb = w.mb.clone();
                src.stop_frames_when(Arc::new(move || mb.0.2.stop()));
            }
            w.run();
            drop(w);
            give_back_memory();
        })?;
    Ok(mb)
}

/// Memory freed by a page that is gone, handed back to the system. glibc's allocator keeps
/// what its arenas free for later use, so a server that drew a flood of large frames would
/// otherwise hold a gigabyte of it after the pages closed.
fn give_back_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim takes no pointers and only releases memory the allocator holds free.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// What the cache was built for.
#[derive(Clone, PartialEq)]
struct BuildKey {
    camera: Camera,
    build: BuildSettings,
}

struct Worker {
    vol: Arc<Volume>,
    mb: Mailbox,
    out: mpsc::Sender<Message>,
    max_cache_bytes: Arc<dyn Fn() -> usize + Send + Sync>,
    cache_use: Arc<std::sync::atomic::AtomicUsize>,
    cache_room: runcast::runimage::MemoryRoom,
    shown_use: Arc<std::sync::atomic::AtomicUsize>,
    hold: Arc<dyn std::any::Any + Send + Sync>,
    outbox: Arc<Outbox>,
    frame_memory: Arc<FrameMemory>,
    /// Set when the page has left the view being built, which stops that build.
    build_stale: Arc<std::sync::atomic::AtomicBool>,
    tf: TransferFunction,
    tf2: TransferFunction,
    settings: ViewSettings,
    camera: Camera,
    interactive: bool,
    version: u32,
    /// `None` while a build thread holds it.
    source: Option<Box<dyn FrameSource>>,
    built: Option<BuildKey>,
    building: Option<BuildKey>,
    /// The version of the last frame sent and whether it was a full frame.
    shown: Option<(u32, bool)>,
    /// A build failed for this key; don't retry until something changes.
    failed: Option<BuildKey>,
    /// When the worker took the changes the next frame answers.
    taken_at: Instant,
    /// The last full-resolution raw frame the page shows (width, height, RGBA), which a
    /// rectangle frame updates; `None` after a preview or a PNG.
    shown_rgba: Option<(u32, u32, Vec<u8>)>,
    /// A frame was rendered since the source last said it had no deferred work.
    idle_work: bool,
    /// The last frame was given up for a newer state, which is previewed before its own.
    gave_up: bool,
}

impl Worker {
    fn new(i: SessionInit, mb: Mailbox) -> Self {
        Worker {
            vol: i.vol,
            mb,
            out: i.out,
            max_cache_bytes: i.max_cache_bytes,
            cache_use: i.cache_use,
            cache_room: i.cache_room,
            shown_use: i.shown_use,
            hold: i.hold,
            outbox: i.outbox,
            frame_memory: i.frame_memory,
            build_stale: Default::default(),
            tf: i.tf,
            tf2: i.tf2,
            settings: i.settings,
            camera: i.camera,
            interactive: false,
            version: 0,
            source: Some(i.source),
            built: None,
            building: None,
            shown: None,
            failed: None,
            taken_at: Instant::now(),
            shown_rgba: None,
            idle_work: false,
            gave_up: false,
        }
    }

    fn key(&self) -> BuildKey {
        let mut camera = self.camera.clone();
        camera.width = self.settings.width;
        camera.height = self.settings.height;
        // The memory cap is not part of what was built: it is filled in when a build starts.
        BuildKey {
            camera,
            build: self.settings.build(0),
        }
    }

    fn run(&mut self) {
        // A page answers the hello with the TF, settings and view it shows (stored ones after
        // a reload), at once: building the server's defaults before they come would often be
        // a build thrown away. A client that sends nothing gets its frame after the wait.
        let first = {
            let Ok(g) = self.mb.0.0.lock() else { return };
            let Ok((mut g, _)) = self
                .mb
                .0
                .1
                .wait_timeout_while(g, FIRST_WORD, |i| i.is_empty() && !i.closed)
            else {
                return;
            };
            if g.closed {
                return;
            }
            self.mb.0.2.news.store(false, Ordering::Relaxed);
            std::mem::take(&mut *g)
        };
        let mut first = Some(first);
        loop {
            let taken = match first.take() {
                Some(t) => t,
                None => match self.wait() {
                    Some(t) => t,
                    None => return,
                },
            };
            self.taken_at = Instant::now();
            let had_change = taken.tf.is_some()
                || taken.tf2.is_some()
                || taken.settings.is_some()
                || taken.camera.is_some();
            // A change whose version is not above the frame shown (a page that sent one twice,
            // or went back) is still a change: it gets a frame, tagged with the newest version
            // seen.
            let shown_version = self.shown.map(|(v, _)| v);
            let stale = [
                taken.tf.as_ref().map(|t| t.0),
                taken.tf2.as_ref().map(|t| t.0),
                taken.settings.as_ref().map(|t| t.0),
                taken.camera.as_ref().map(|t| t.0),
            ]
            .into_iter()
            .flatten()
            .any(|v| shown_version.is_some_and(|s| v <= s));
            if stale {
                self.shown = None;
            }
            if let Some((v, tf)) = taken.tf {
                self.tf = tf;
                self.version = self.version.max(v);
            }
            if let Some((v, tf)) = taken.tf2 {
                // Every version gets a frame, even where TF B does not show.
                self.tf2 = tf;
                self.version = self.version.max(v);
            }
            if let Some((v, s)) = taken.settings {
                self.settings = s;
                self.version = self.version.max(v);
                // The page may have cleared its canvas (a size changed and changed back
                // between two frames): the next frame is whole, not a rectangle over it.
                self.keep_shown(None);
            }
            if let Some((v, c, interactive)) = taken.camera {
                self.camera = c;
                self.interactive = interactive;
                self.version = self.version.max(v);
            }
            if had_change {
                // The page may send its next edit now: it waits here, not behind this frame.
                let msg = json!({"type": "taken", "version": self.version});
                let _ = self.out.try_send(Message::Text(msg.to_string().into()));
            }
            if let Some((src, res)) = taken.build_done {
                self.source = Some(src);
                let key = self.building.take();
                let stale = self.build_stale.load(std::sync::atomic::Ordering::Relaxed);
                // What the source holds now: the run image and the exact cache its first
                // frame needs once built, nothing once a build failed or stopped (it frees
                // its old cache first). What the build told the shared memory it held goes.
                let held = self.source.as_ref().and_then(|s| s.cache_bytes());
                match &res {
                    Ok(stats) => self.use_cache(held.unwrap_or(stats.bytes)),
                    Err(_) => self.use_cache(held.unwrap_or(0)),
                }
                match res {
                    // Stopped for a view the page has left: the one it wants is built next.
                    Err(_) if stale => self.built = None,
                    Ok(stats) => {
                        self.built = key;
                        self.send_json(json!({"type": "built", "stats": stats}));
                    }
                    Err(e) => {
                        self.built = None;
                        self.failed = key;
                        // Past the page's memory limit, say which option raises it.
                        let hint = match &e {
                            crate::Error::Runcast(runcast::Error::MemoryLimit(_)) => {
                                "; runcast view --max-cache-mib raises the limit"
                            }
                            _ => "",
                        };
                        self.send_json(json!({
                            "type": "error",
                            "message": format!("build failed: {e:#}{hint}")
                        }));
                    }
                }
            }
            if self.step().is_err() {
                return; // the page has gone
            }
        }
    }

    /// Waits for the next changes; `None` once the page has gone. When the source has work
    /// left for idle time and nothing comes for [`IDLE_AFTER`], it does that work meanwhile,
    /// giving up as soon as something comes.
    fn wait(&mut self) -> Option<Inbox> {
        loop {
            let idle = self.idle_work && self.source.is_some();
            {
                let g = self.mb.0.0.lock().ok()?;
                let waiting = |i: &mut Inbox| i.is_empty() && !i.closed;
                let mut g = if idle {
                    self.mb
                        .0
                        .1
                        .wait_timeout_while(g, IDLE_AFTER, waiting)
                        .ok()?
                        .0
                } else {
                    self.mb.0.1.wait_while(g, waiting).ok()?
                };
                if g.closed {
                    return None;
                }
                if !g.is_empty() {
                    // Under the lock: what comes after this is news again.
                    self.mb.0.2.news.store(false, Ordering::Relaxed);
                    return Some(std::mem::take(&mut *g));
                }
            }
            let mb = self.mb.clone();
            let stop = move || mb.0.0.lock().map_or(true, |g| !g.is_empty() || g.closed);
            self.idle_work = match self.source.as_mut() {
                Some(src) => {
                    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| src.idle(&stop)))
                        .unwrap_or(false)
                }
                None => false,
            };
            // Idle work grows caches (filtered copies, X-ray states, stretches): the other
            // pages see them now, not after the next frame.
            if let Some(b) = self.source.as_ref().and_then(|s| s.cache_bytes()) {
                self.use_cache(b);
            }
        }
    }

    /// Renders whatever the current state calls for. Errs when the page has gone.
    fn step(&mut self) -> Result<(), ()> {
        let key = self.key();
        // A build for a view the page has left is of no use: it stops, and the view wanted
        // is built once it has.
        if self.building.as_ref().is_some_and(|b| *b != key) {
            self.build_stale
                .store(true, std::sync::atomic::Ordering::Relaxed);
        }
        if self.interactive {
            return self.send_preview();
        }
        if self.built.as_ref() == Some(&key) {
            if self.shown == Some((self.version, true)) {
                return Ok(());
            }
            if std::mem::take(&mut self.gave_up) {
                self.send_preview()?;
            }
            return self.send_full();
        }
        if self.building.is_none()
            && self.failed.as_ref() != Some(&key)
            && let Some(src) = self.source.take()
        {
            self.spawn_build(src, key);
        }
        // Until the cache matches, TF edits are answered by previews.
        if self.shown.map(|(v, _)| v) != Some(self.version) {
            self.send_preview()?;
        }
        Ok(())
    }

    /// Records the bytes this page's cache holds, with the copy of the frame shown that the
    /// next frame is told apart from (a quarter of a GiB at 8192²).
    fn use_cache(&self, bytes: usize) {
        let shown = self.shown_use.load(std::sync::atomic::Ordering::SeqCst);
        self.cache_use.store(
            bytes.saturating_add(shown),
            std::sync::atomic::Ordering::SeqCst,
        );
    }

    /// Keeps `keep` as the copy of the frame shown, and moves the page's count by what it
    /// takes more or less than the one before.
    fn keep_shown(&mut self, keep: Option<(u32, u32, Vec<u8>)>) {
        use std::sync::atomic::Ordering::SeqCst;
        let new = keep.as_ref().map_or(0, |s| s.2.capacity());
        self.shown_rgba = keep;
        let old = self.shown_use.swap(new, SeqCst);
        let _ = self.cache_use.fetch_update(SeqCst, SeqCst, |c| {
            Some(c.saturating_sub(old).saturating_add(new))
        });
    }

    fn spawn_build(&mut self, src: Box<dyn FrameSource>, key: BuildKey) {
        self.building = Some(key.clone());
        let stale = Arc::new(std::sync::atomic::AtomicBool::new(false));
        self.build_stale = stale.clone();
        // The build frees the old cache before it makes the new one.
        self.use_cache(0);
        // The source's cache is being replaced: nothing is built until this build reports.
        self.built = None;
        self.failed = None;
        let mb = self.mb.clone();
        let out = self.out.clone();
        let version = self.version;
        let mut opts = key.build.clone();
        opts.max_bytes = (self.max_cache_bytes)();
        let frame = self.settings.frame(Some(&self.tf2));
        let tf = self.tf.clone();
        let last = Mutex::new(Instant::now() - Duration::from_secs(1));
        let hold = self.hold.clone();
        let room = self.cache_room.clone();
        // Handed over through a slot, so that the page keeps its source if no thread starts.
        let slot = Arc::new(Mutex::new(Some(src)));
        let handed = slot.clone();
        let wanted = key.clone();
        let spawned = std::thread::Builder::new()
            .name("runcast-build".into())
            .spawn(move || {
                let _hold = hold;
                let Some(mut src) = handed.lock().ok().and_then(|mut s| s.take()) else {
                    return;
                };
                let progress = |f: f32| {
                    // At most ~20 progress messages a second; dropped when the page is behind.
                    if let Ok(mut l) = last.lock()
                        && (l.elapsed() >= Duration::from_millis(50) || f >= 1.0)
                    {
                        *l = Instant::now();
                        let f = if f.is_finite() {
                            f.clamp(0.0, 1.0)
                        } else {
                            0.0
                        };
                        let msg = json!({"type": "progress", "fraction": f, "version": version});
                        let _ = out.try_send(Message::Text(msg.to_string().into()));
                    }
                };
                let t = Instant::now();
                // A page that has gone sees nothing of its build: it stops, freeing the page's
                // place and the cores for pages that are still there.
                let gone = {
                    let mb = mb.clone();
                    move || {
                        stale.load(std::sync::atomic::Ordering::Relaxed)
                            || mb.0.0.lock().map_or(true, |g| g.closed)
                    }
                };
                let res = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    let stats = src.rebuild(&key.camera, &opts, &progress, &gone, &room)?;
                    if !gone() {
                        src.prepare(&tf, &frame, &gone);
                    }
                    Ok(stats)
                }));
                let res = match res {
                    Ok(Ok(mut s)) => {
                        // Until the view is ready: the run image and what its first frame
                        // needs (the exact cache), as the page waits for both.
                        s.build_ms = t.elapsed().as_secs_f64() * 1e3;
                        Ok(s)
                    }
                    Ok(Err(e)) => Err(e),
                    Err(_) => Err(crate::Error::Panicked("building")),
                };
                mb.with(|i| i.build_done = Some((src, res)));
            });
        if spawned.is_err() {
            self.building = None;
            self.source = slot.lock().ok().and_then(|mut s| s.take());
            // The source still holds its old cache; the view is not retried until it changes.
            self.use_cache(
                self.source
                    .as_ref()
                    .and_then(|s| s.cache_bytes())
                    .unwrap_or(0),
            );
            self.failed = Some(wanted);
            self.send_json(json!({"type": "error", "message": "could not start a build thread"}));
        }
    }

    fn send_preview(&mut self) -> Result<(), ()> {
        let mut cam = self.camera.clone();
        cam.width = self.settings.width;
        cam.height = self.settings.height;
        let t = Instant::now();
        let fs = self.settings.frame(Some(&self.tf2));
        // On threads of their own: in the shared pool, behind other pages' 8192² frames, a
        // 256² preview waited 25-30 s; beside them, the system shares the cores.
        let drawn = match preview_pool() {
            Some(pool) => pool.install(|| preview(&self.vol, &cam, &self.tf, &fs, PREVIEW_SIDE)),
            None => preview(&self.vol, &cam, &self.tf, &fs, PREVIEW_SIDE),
        };
        match drawn {
            Ok(img) => {
                let ms = t.elapsed().as_secs_f64() * 1e3;
                self.send_frame(&img, true, json!({"render_ms": ms, "strategy": "preview"}))
            }
            Err(e) => {
                self.shown = Some((self.version, false));
                self.send_json(json!({"type": "error", "message": format!("preview: {e:#}"), "version": self.version}));
                Ok(())
            }
        }
    }

    fn send_full(&mut self) -> Result<(), ()> {
        // The source is taken out while it renders so its frame can be encoded straight from
        // its own buffer, without a copy.
        let pixels = self.settings.width as usize * self.settings.height as usize;
        self.mb.0.2.start_frame();
        // Other pages' frames may hold the memory a frame takes: this one waits its turn,
        // unless the page moves on meanwhile.
        let mb = self.mb.clone();
        let Some(ticket) = self
            .frame_memory
            .take(pixels.saturating_mul(FrameMemory::PER_PIXEL), || {
                mb.0.2.stop()
            })
        else {
            self.gave_up = true;
            return Ok(());
        };
        let Some(mut src) = self.source.take() else {
            return Ok(());
        };
        let fs = self.settings.frame(Some(&self.tf2));
        let res = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            src.render(&self.tf, &fs)
                .map(|(img, stats)| (self.encode_frame(img, false), stats))
        }));
        // A frame drawn anew each time is not kept between frames: the page keeps its copy.
        src.release_frame();
        self.source = Some(src);
        drop(ticket);
        self.idle_work = true;
        match res {
            Ok(Ok((encoded, stats))) => {
                if let Some(b) = stats.cache_bytes {
                    self.use_cache(b);
                }
                let mut extra = serde_json::to_value(&stats).unwrap_or_default();
                // How `runcast render` draws this frame (the page offers it as a command).
                let key = self.key();
                extra["command"] = json!(self.settings.render_args(&key.camera, stats.direct));
                self.send_encoded(encoded, false, extra)
            }
            // Given up for a newer state, which the next step draws, or for a page gone.
            Ok(Err(crate::Error::Runcast(runcast::Error::Cancelled))) => {
                self.gave_up = true;
                Ok(())
            }
            Ok(Err(e)) => {
                self.shown = Some((self.version, true));
                self.send_json(json!({"type": "error", "message": format!("render: {e:#}"), "version": self.version}));
                Ok(())
            }
            Err(_) => {
                // A panicking source may be inconsistent: drop its cache and fall back to
                // previews.
                self.shown = Some((self.version, true));
                self.built = None;
                self.failed = Some(self.key());
                self.send_json(json!({"type": "error", "message": "the renderer panicked", "version": self.version}));
                Ok(())
            }
        }
    }

    /// The frame message for `img`: header and RGBA or PNG bytes, or only the rectangle that
    /// changed since the frame the page shows, when it takes those.
    fn encode_frame(&self, img: &Image, is_preview: bool) -> Encoded {
        let t = Instant::now();
        let bg = self.settings.background;
        let mut header = FrameHeader {
            version: self.version,
            width: img.width,
            height: img.height,
            kind: KIND_RGBA,
            flags: if is_preview { FLAG_PREVIEW } else { 0 },
        };
        let png = if self.settings.png {
            img.encode_png(bg, true).ok()
        } else {
            None
        };
        let (bytes, keep) = match png {
            Some(p) => {
                header.kind = KIND_PNG;
                (header.encode(&p), None)
            }
            None if is_preview || !self.settings.partial_frames => {
                // Raw RGBA straight behind the header: one buffer, converted in parallel.
                (rgba_frame(&header, img, bg), None)
            }
            None => {
                let mut rgba = vec![0; img.pixels.len() * 4];
                rgba_into(&mut rgba, img, bg);
                let fits = img.width <= u16::MAX as u32 && img.height <= u16::MAX as u32;
                let bytes = match &self.shown_rgba {
                    Some((w, h, old)) if (*w, *h) == (img.width, img.height) && fits => {
                        rect_frame(header, old, &rgba)
                    }
                    _ => header.encode(&rgba),
                };
                (bytes, Some((img.width, img.height, rgba)))
            }
        };
        Encoded {
            bytes,
            size: (img.width, img.height),
            encode_ms: t.elapsed().as_secs_f64() * 1e3,
            keep,
        }
    }

    fn send_frame(
        &mut self,
        img: &Image,
        is_preview: bool,
        stats: serde_json::Value,
    ) -> Result<(), ()> {
        let e = self.encode_frame(img, is_preview);
        self.send_encoded(e, is_preview, stats)
    }

    fn send_encoded(
        &mut self,
        e: Encoded,
        is_preview: bool,
        mut stats: serde_json::Value,
    ) -> Result<(), ()> {
        let n_bytes = e.bytes.len();
        self.shown = Some((self.version, !is_preview));
        self.keep_shown(e.keep);
        if !self.outbox.reserve(n_bytes, || self.out.is_closed()) {
            return Err(());
        }
        if self
            .out
            .blocking_send(Message::Binary(e.bytes.into()))
            .is_err()
        {
            self.outbox.written(n_bytes);
            return Err(());
        }
        let server_ms = self.taken_at.elapsed().as_secs_f64() * 1e3;
        if let Some(o) = stats.as_object_mut() {
            o.insert("type".into(), "frame".into());
            o.insert("version".into(), self.version.into());
            o.insert("preview".into(), is_preview.into());
            o.insert("width".into(), e.size.0.into());
            o.insert("height".into(), e.size.1.into());
            o.insert("encode_ms".into(), e.encode_ms.into());
            // From taking the change out of the mailbox to the frame queued for the socket.
            o.insert("server_ms".into(), server_ms.into());
            o.insert("bytes".into(), n_bytes.into());
        }
        self.out
            .blocking_send(Message::Text(stats.to_string().into()))
            .map_err(|_| ())
    }

    fn send_json(&self, v: serde_json::Value) {
        let _ = self.out.blocking_send(Message::Text(v.to_string().into()));
    }
}

/// An encoded frame message.
struct Encoded {
    bytes: Vec<u8>,
    size: (u32, u32),
    encode_ms: f64,
    /// The full RGBA frame the page shows once this message is applied.
    keep: Option<(u32, u32, Vec<u8>)>,
}

/// A [`KIND_RGBA_RECT`] message: the smallest rectangle of `new` that differs from `old`
/// (both full RGBA frames of `header`'s size), empty when nothing changed.
fn rect_frame(mut header: FrameHeader, old: &[u8], new: &[u8]) -> Vec<u8> {
    let (w, h) = (header.width as usize, header.height as usize);
    let row = w * 4;
    let differs = |y: usize| old[y * row..(y + 1) * row] != new[y * row..(y + 1) * row];
    let (mut y0, mut y1) = (0, h);
    while y0 < h && !differs(y0) {
        y0 += 1;
    }
    while y1 > y0 && !differs(y1 - 1) {
        y1 -= 1;
    }
    let (mut x0, mut x1) = (w, 0);
    for y in y0..y1 {
        let (a, b) = (&old[y * row..(y + 1) * row], &new[y * row..(y + 1) * row]);
        let px = |x: usize| a[x * 4..x * 4 + 4] != b[x * 4..x * 4 + 4];
        if let Some(first) = (0..x0.min(w)).find(|&x| px(x)) {
            x0 = first;
        }
        if let Some(last) = (x1..w).rev().find(|&x| px(x)) {
            x1 = last + 1;
        }
    }
    if y0 >= y1 || x0 >= x1 {
        (x0, x1, y0, y1) = (0, 0, 0, 0);
    }
    header.kind = KIND_RGBA_RECT;
    header.width = (x1 - x0) as u32;
    header.height = (y1 - y0) as u32;
    let mut payload = Vec::with_capacity(4 + (x1 - x0) * (y1 - y0) * 4);
    payload.extend_from_slice(&(x0 as u16).to_le_bytes());
    payload.extend_from_slice(&(y0 as u16).to_le_bytes());
    for y in y0..y1 {
        payload.extend_from_slice(&new[y * row + x0 * 4..y * row + x1 * 4]);
    }
    header.encode(&payload)
}

/// The header, then the image as 8-bit RGBA over `bg` (the same bytes as
/// [`Image::to_rgba8`]) in the same allocation, so the frame is never copied. Rows are
/// converted in parallel: the render has just finished, so the pool is free.
fn rgba_frame(header: &FrameHeader, img: &Image, bg: [f32; 3]) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER_LEN + img.pixels.len() * 4);
    out.extend_from_slice(&header.encode(&[]));
    let at = out.len();
    out.resize(at + img.pixels.len() * 4, 0);
    rgba_into(&mut out[at..], img, bg);
    out
}

/// `img` as 8-bit RGBA over `bg` into `out`: a preview's pixels on the worker's own thread,
/// larger images' rows in parallel.
fn rgba_into(out: &mut [u8], img: &Image, bg: [f32; 3]) {
    use rayon::prelude::*;
    let u = runcast::image::to_u8;
    let convert = |row: &mut [u8], px: &[[f32; 4]]| {
        for (o, p) in row.chunks_exact_mut(4).zip(px) {
            let t = 1.0 - p[3];
            o.copy_from_slice(&[
                u(p[0] + t * bg[0]),
                u(p[1] + t * bg[1]),
                u(p[2] + t * bg[2]),
                255,
            ]);
        }
    };
    // A job queued on the shared pool from outside waits behind the tiles of other pages'
    // frames (a preview's 0.1 ms of work waited seconds behind a large frame), which a
    // preview is there to get ahead of.
    if img.pixels.len() <= (PREVIEW_SIDE * PREVIEW_SIDE) as usize {
        convert(out, &img.pixels);
        return;
    }
    let w = img.width.max(1) as usize;
    out.par_chunks_mut(w * 4)
        .zip(img.pixels.par_chunks(w))
        .for_each(|(row, px)| convert(row, px));
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::source::{FrameSettings, FrameStats};
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// The build of a test source that has nothing to build.
    macro_rules! builds_nothing {
        () => {
            fn rebuild(
                &mut self,
                _cam: &Camera,
                _opts: &BuildSettings,
                _progress: &(dyn Fn(f32) + Sync),
                _cancel: &(dyn Fn() -> bool + Sync),
                _room: &runcast::runimage::MemoryRoom,
            ) -> crate::Result<BuildStats> {
                Ok(BuildStats::default())
            }
        };
    }

    /// A source whose idle work lasts until `stop` says an edit came, counting its calls and
    /// how many of them were stopped.
    struct Idler {
        image: Image,
        calls: Arc<AtomicUsize>,
        stopped: Arc<AtomicUsize>,
    }

    impl FrameSource for Idler {
        builds_nothing!();
        fn render(
            &mut self,
            _tf: &TransferFunction,
            _settings: &FrameSettings,
        ) -> crate::Result<(&Image, FrameStats)> {
            Ok((&self.image, FrameStats::default()))
        }
        fn idle(&mut self, stop: &(dyn Fn() -> bool + Sync)) -> bool {
            self.calls.fetch_add(1, Ordering::SeqCst);
            let t = Instant::now();
            while t.elapsed() < Duration::from_secs(5) {
                if stop() {
                    self.stopped.fetch_add(1, Ordering::SeqCst);
                    return true;
                }
                std::thread::sleep(Duration::from_millis(2));
            }
            false
        }
        fn cache_bytes(&self) -> Option<usize> {
            Some(777)
        }
    }

    /// A page of the 16³ phantom with `source`, `settings` and the grey preset, its frames
    /// sent to `out`, unlimited in memory.
    fn init(
        source: impl FrameSource + 'static,
        settings: ViewSettings,
        out: mpsc::Sender<Message>,
    ) -> SessionInit {
        let vol = runcast::io::open("phantom:shepp-logan:16", &Default::default()).expect("volume");
        let tf = runcast::transfer::preset("grey").expect("preset");
        SessionInit {
            vol: Arc::new(vol),
            source: Box::new(source),
            tf: tf.clone(),
            tf2: tf,
            settings,
            camera: Camera::default(),
            max_cache_bytes: Arc::new(|| 1 << 30),
            cache_use: Default::default(),
            cache_room: crate::source::unshared(),
            shown_use: Default::default(),
            outbox: Default::default(),
            out,
            hold: Arc::new(()),
            frame_memory: Arc::new(FrameMemory::new(usize::MAX)),
        }
    }

    #[test]
    fn frames_wait_for_the_memory_other_frames_hold() {
        let m = Arc::new(FrameMemory::new(100));
        let a = m.take(60, || false).expect("the first fits");
        // A second that does not fit waits, and gives up once it is not wanted.
        assert!(m.take(60, || true).is_none());
        let (m2, t) = (m.clone(), Instant::now());
        let waiter = std::thread::spawn(move || m2.take(60, || false).map(|_| t.elapsed()));
        std::thread::sleep(Duration::from_millis(100));
        assert_eq!(m.used(), 60, "the second frame went ahead");
        drop(a);
        let waited = waiter
            .join()
            .unwrap()
            .expect("it fits once the first is done");
        assert!(waited >= Duration::from_millis(100));
        assert_eq!(m.used(), 0, "a ticket gives its bytes back");
        // A frame larger than the whole budget is drawn alone.
        let big = m.take(500, || false).expect("alone, it goes");
        assert!(m.take(1, || true).is_none());
        drop(big);
    }

    fn until(what: &str, f: impl Fn() -> bool) {
        let t = Instant::now();
        while !f() {
            assert!(
                t.elapsed() < Duration::from_secs(10),
                "timed out waiting: {what}"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Once a frame is out and the page sends nothing, the worker does the source's idle work;
    /// an edit stops it, is answered, and the work is taken up again after that frame.
    #[test]
    fn idle_work_runs_while_the_page_is_quiet_and_gives_way_to_edits() {
        let (calls, stopped) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
        let settings = ViewSettings::default();
        let source = Idler {
            image: Image::new(settings.width, settings.height),
            calls: calls.clone(),
            stopped: stopped.clone(),
        };
        let (out, mut rx) = mpsc::channel(64);
        let tf = runcast::transfer::preset("grey").expect("preset");
        let cache_use = Arc::new(AtomicUsize::new(0));
        let mb = start(SessionInit {
            cache_use: cache_use.clone(),
            ..init(source, settings, out)
        })
        .expect("worker");
        until("idle work after the first frame", || {
            calls.load(Ordering::SeqCst) == 1
        });
        assert_eq!(stopped.load(Ordering::SeqCst), 0);
        mb.tf(1, tf.clone());
        until("the edit stops the idle work", || {
            stopped.load(Ordering::SeqCst) == 1
        });
        // What the idle work left in the caches is reported at once.
        until("the caches reported after idle work", || {
            cache_use.load(Ordering::SeqCst) == 777
        });
        until("idle work again after the edit's frame", || {
            calls.load(Ordering::SeqCst) == 2
        });
        // The edit was answered with a frame in between.
        let mut frames = 0;
        while let Ok(m) = rx.try_recv() {
            frames += matches!(m, Message::Binary(_)) as usize;
        }
        assert!(frames >= 2, "{frames} frames");
        mb.close();
    }

    /// A source whose frames of a TF named "slow" last until `stop` says they are not wanted
    /// (at most 10 s), counting those given up.
    struct Slow {
        image: Image,
        stop: Option<runcast::Stop>,
        given_up: Arc<AtomicUsize>,
    }

    impl FrameSource for Slow {
        builds_nothing!();
        fn render(
            &mut self,
            tf: &TransferFunction,
            _settings: &FrameSettings,
        ) -> crate::Result<(&Image, FrameStats)> {
            let t = Instant::now();
            while tf.name == "slow" && t.elapsed() < Duration::from_secs(10) {
                if self.stop.as_ref().is_some_and(|s| s()) {
                    self.given_up.fetch_add(1, Ordering::SeqCst);
                    return Err(runcast::Error::Cancelled.into());
                }
                std::thread::sleep(Duration::from_millis(2));
            }
            Ok((&self.image, FrameStats::default()))
        }
        fn stop_frames_when(&mut self, stop: runcast::Stop) {
            self.stop = Some(stop);
        }
    }

    /// A long frame is given up once a newer state has come (after a while) or the page has
    /// gone: the newer state gets a preview and then its own frame, never the old one's.
    #[test]
    fn a_long_frame_gives_way_to_a_newer_state_and_to_a_page_gone() {
        let settings = ViewSettings {
            width: 32,
            height: 32,
            png: false,
            partial_frames: false,
            ..Default::default()
        };
        let given_up = Arc::new(AtomicUsize::new(0));
        let source = Slow {
            image: Image::new(settings.width, settings.height),
            stop: None,
            given_up: given_up.clone(),
        };
        let (out, mut rx) = mpsc::channel(64);
        let tf = runcast::transfer::preset("grey").expect("preset");
        let slow = TransferFunction {
            name: "slow".into(),
            ..tf.clone()
        };
        let mb = start(init(source, settings, out)).expect("worker");
        // Frames as (version, preview) in the order sent.
        let frames = Arc::new(Mutex::new(Vec::new()));
        let seen = frames.clone();
        let reader = std::thread::spawn(move || {
            while let Some(m) = rx.blocking_recv() {
                if let Message::Binary(b) = m
                    && let Some(h) = FrameHeader::decode(&b)
                {
                    seen.lock()
                        .unwrap()
                        .push((h.version, h.flags & FLAG_PREVIEW != 0));
                }
            }
        });
        let has = |f: (u32, bool)| frames.lock().unwrap().contains(&f);
        until("the first frame", || has((0, false)));
        mb.tf(1, slow.clone());
        // The slow frame is under way, then a newer TF comes.
        std::thread::sleep(Duration::from_millis(50));
        mb.tf(2, tf.clone());
        until("the newer TF's frame", || has((2, false)));
        assert_eq!(given_up.load(Ordering::SeqCst), 1);
        let v = frames.lock().unwrap().clone();
        assert!(
            !v.contains(&(1, false)),
            "the old state's frame went out: {v:?}"
        );
        let at = |f| v.iter().position(|&x| x == f);
        let preview = at((2, true)).unwrap_or_else(|| panic!("no preview: {v:?}"));
        assert!(
            preview < at((2, false)).expect("the frame waited for"),
            "no preview first: {v:?}"
        );
        // A slow frame for a page that goes stops at once.
        mb.tf(3, slow);
        std::thread::sleep(Duration::from_millis(50));
        let t = Instant::now();
        mb.close();
        until("the frame of a page gone given up", || {
            given_up.load(Ordering::SeqCst) == 2
        });
        assert!(t.elapsed() < Duration::from_secs(5));
        reader.join().unwrap();
    }

    /// A source whose build asks the shared memory for `asks` bytes, then fails or holds
    /// `holds` bytes (its run image and the exact cache its first frame needed).
    struct Builder {
        image: Image,
        asks: u64,
        fails: bool,
        holds: Option<usize>,
    }

    impl FrameSource for Builder {
        fn rebuild(
            &mut self,
            _cam: &Camera,
            _opts: &BuildSettings,
            _progress: &(dyn Fn(f32) + Sync),
            _cancel: &(dyn Fn() -> bool + Sync),
            room: &runcast::runimage::MemoryRoom,
        ) -> crate::Result<BuildStats> {
            assert!(room(self.asks));
            if self.fails {
                self.holds = None;
                return Err(crate::Error::Invalid("a build that fails".into()));
            }
            Ok(BuildStats {
                bytes: 100,
                ..Default::default()
            })
        }
        fn render(
            &mut self,
            _tf: &TransferFunction,
            _settings: &FrameSettings,
        ) -> crate::Result<(&Image, FrameStats)> {
            Ok((&self.image, FrameStats::default()))
        }
        fn cache_bytes(&self) -> Option<usize> {
            self.holds
        }
    }

    /// After a build the page counts what its source holds: all of it once built (not only
    /// the run image the build reports), nothing once the build failed, whatever the build
    /// had asked the shared memory for meanwhile.
    #[test]
    fn a_page_counts_what_its_source_holds_after_a_build() {
        for fails in [false, true] {
            // A small image: the copy of a frame (1 KiB) tells apart none of the counts below.
            let settings = ViewSettings {
                partial_frames: true,
                png: false,
                width: 16,
                height: 16,
                ..ViewSettings::default()
            };
            let (settings_w, settings_h) = (settings.width, settings.height);
            let source = Builder {
                image: Image::new(settings.width, settings.height),
                asks: 5000,
                fails,
                holds: Some(900),
            };
            let (out, mut rx) = mpsc::channel(64);
            let cache_use = Arc::new(AtomicUsize::new(0));
            let mine = cache_use.clone();
            let mb = start(SessionInit {
                cache_use: cache_use.clone(),
                cache_room: Arc::new(move |b| {
                    mine.store(b as usize, Ordering::SeqCst);
                    true
                }),
                ..init(source, settings, out)
            })
            .expect("worker");
            let want = if fails { "error" } else { "built" };
            let t = Instant::now();
            'wait: loop {
                while let Ok(m) = rx.try_recv() {
                    if let Message::Text(t) = m
                        && t.contains(&format!("\"type\":\"{want}\""))
                    {
                        break 'wait;
                    }
                }
                assert!(t.elapsed() < Duration::from_secs(10), "no {want} message");
                std::thread::sleep(Duration::from_millis(5));
            }
            let have = cache_use.load(Ordering::SeqCst);
            let want = if fails { 0 } else { 900 };
            let frame = (settings_w * settings_h * 4) as usize;
            // With the copy of a preview or frame shown, if one went out already.
            assert!(
                (want..=want + 2 * frame).contains(&have),
                "fails {fails}: counted {have}"
            );
            if !fails {
                // The first whole frame: its copy (for the next frame's changed rectangle)
                // counts with the caches.
                let t = Instant::now();
                while cache_use.load(Ordering::SeqCst) < 900 + frame {
                    assert!(
                        t.elapsed() < Duration::from_secs(10),
                        "the frame's copy is not counted: {}",
                        cache_use.load(Ordering::SeqCst)
                    );
                    std::thread::sleep(Duration::from_millis(5));
                }
                assert!(cache_use.load(Ordering::SeqCst) <= 900 + 2 * frame);
            }
            mb.close();
        }
    }

    /// Frames past the outbox's budget wait for the socket to take the ones before them; a
    /// frame larger than the budget goes alone; a socket that closes ends the wait.
    #[test]
    fn the_outbox_holds_frames_within_its_budget() {
        let ob = Arc::new(Outbox::default());
        let big = Outbox::BUDGET / 2 + 1;
        assert!(ob.reserve(big, || false));
        let (ob2, done) = (ob.clone(), Arc::new(AtomicUsize::new(0)));
        let d2 = done.clone();
        let second = std::thread::spawn(move || {
            let ok = ob2.reserve(big, || false);
            d2.store(1, Ordering::SeqCst);
            ok
        });
        std::thread::sleep(Duration::from_millis(100));
        assert_eq!(
            done.load(Ordering::SeqCst),
            0,
            "the second frame did not wait"
        );
        ob.written(big);
        assert!(second.join().unwrap());
        assert_eq!(ob.queued(), big);
        ob.written(big);
        assert!(
            ob.reserve(Outbox::BUDGET * 3, || false),
            "a huge frame goes alone"
        );
        assert!(!ob.reserve(1, || true), "a closed socket ends the wait");
    }

    #[test]
    fn rect_frames_carry_the_changed_rectangle() {
        let (w, h) = (20u32, 10u32);
        let old: Vec<u8> = (0..w * h * 4).map(|i| (i % 251) as u8).collect();
        let mut new = old.clone();
        for (x, y) in [(3usize, 2usize), (15, 6), (7, 4)] {
            new[(y * w as usize + x) * 4 + 1] ^= 0xff;
        }
        let header = FrameHeader {
            version: 9,
            width: w,
            height: h,
            kind: KIND_RGBA,
            flags: 0,
        };
        let m = rect_frame(header, &old, &new);
        let get = |at: usize| u32::from_le_bytes(m[at..at + 4].try_into().unwrap());
        assert_eq!((get(0), get(4), get(8), m[12]), (9, 13, 5, KIND_RGBA_RECT));
        let (x0, y0) = (
            u16::from_le_bytes([m[16], m[17]]) as usize,
            u16::from_le_bytes([m[18], m[19]]) as usize,
        );
        assert_eq!((x0, y0), (3, 2));
        // Applying the rectangle to the old frame gives the new one.
        let mut applied = old.clone();
        let rw = 13 * 4;
        for (r, row) in m[20..].chunks(rw).enumerate() {
            let at = ((y0 + r) * w as usize + x0) * 4;
            applied[at..at + rw].copy_from_slice(row);
        }
        assert_eq!(applied, new);
        // Nothing changed: an empty rectangle.
        let e = rect_frame(header, &old, &old);
        assert_eq!((e.len(), e[4..12].to_vec()), (20, vec![0; 8]));
    }

    /// A preview's size, converted on the worker's thread, and a larger one, in parallel.
    #[test]
    fn rgba_frame_matches_to_rgba8() {
        for (width, height) in [(37, 300), (301, 300)] {
            let mut img = Image::new(width, height);
            for (i, p) in img.pixels.iter_mut().enumerate() {
                let a = (i % 7) as f32 / 6.0;
                *p = [a * 0.3, a * 0.9, a * (i % 3) as f32 / 2.0, a];
            }
            let h = FrameHeader {
                version: 3,
                width,
                height,
                kind: KIND_RGBA,
                flags: 0,
            };
            let bg = [0.1, 0.5, 1.0];
            assert_eq!(rgba_frame(&h, &img, bg), h.encode(&img.to_rgba8(bg)));
        }
    }
}
