//! The sidecar's core, independent of transport: a bounded pool of pipeline workers, request
//! admission (full queue → `Overloaded` at once, or waiting for a slot for streams), deadlines,
//! panic isolation, and metrics. `api::grpc` and `api::http` are thin layers over [`Service`].

use std::collections::HashSet;
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use opencv::core::MatTraitConst;
use serde::{Deserialize, Serialize};
use tokio::sync::{mpsc, oneshot, Notify};

use crate::frame::{Calibration, Frame, FrameInput};
use crate::image_io::{self, ImageError, PixelFormat};
use crate::learner::Learners;
use crate::pipeline::{FarBudget, FrameResult, Mode, Pipeline, PipelineError, PipelineSettings, StreamContext};
use crate::schedule::placement::Placement;
use crate::schedule::{Newer, ScheduleConfig, Scheduler, Start};
use crate::serve::metrics::Metrics;
use crate::serve::tracks::{Sessions, StreamTracks, TracksError};
use crate::stages::track::{FrameGeometry, Reset, TrackConfig};

/// The `[server]` section.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServerConfig {
    /// gRPC listen address (a sidecar: loopback by default).
    pub grpc_addr: String,
    /// HTTP listen address (health, readiness, metrics, `POST /v1/detect`).
    pub http_addr: String,
    /// Pipeline workers, each with its own ONNX sessions.
    pub workers: usize,
    /// Frames that may wait for a worker; beyond, unary calls get RESOURCE_EXHAUSTED (HTTP 429).
    pub queue_depth: usize,
    /// Largest request message (gRPC) or body (HTTP), bytes.
    pub max_message_bytes: usize,
    /// Bound on finishing in-flight requests after SIGTERM/SIGINT, seconds.
    pub shutdown_grace_s: f64,
    /// Longest accepted `camera_id`, bytes.
    pub max_camera_id_len: usize,
    /// Frames in `farsight_sr_activation_ratio`'s window.
    pub activation_window: usize,
    /// Distinct camera label values in metrics before the rest are reported as `other`.
    pub max_cameras: usize,
    /// A `DetectStream` frame older than this (milliseconds, from its capture time when given,
    /// else from its arrival) before a worker takes it is answered at once as skipped; 0 = off.
    pub max_frame_age_ms: u64,
    /// HTTP/1: a request's headers (and a new connection's first bytes) must arrive within this, seconds.
    pub header_read_timeout_s: f64,
    /// A new connection's handshake (TLS; on gRPC also the HTTP/2 client preface) must finish within this, seconds.
    pub handshake_timeout_s: f64,
    /// HTTP/2, both listeners: ping a connection after this long without a frame from it, seconds.
    pub keepalive_interval_s: f64,
    /// HTTP/2: close the connection when the ping is not answered within this, seconds.
    pub keepalive_timeout_s: f64,
    /// Open connections per listener; more wait in the kernel's backlog until one closes.
    pub max_connections: usize,
    /// Concurrent HTTP/2 streams per connection (SETTINGS_MAX_CONCURRENT_STREAMS).
    pub max_streams_per_connection: u32,
    /// This sidecar's vehicle: the `vehicle` label on every metric ("" = no label; the fleet
    /// view, docs/FLEET.md). One value per process, so it adds no series.
    pub vehicle: String,
    /// Cameras one stream (a DetectStream, or a unary stream_id) keeps tracks for; a frame of one
    /// more camera gets RESOURCE_EXHAUSTED.
    pub max_cameras_per_stream: usize,
    /// Unary streams (`DetectRequest.stream_id`) with tracks at once; a new one beyond ends the
    /// least recently used.
    pub max_track_sessions: usize,
    /// A unary stream's tracks end after this long without a frame, seconds.
    pub track_session_idle_s: f64,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            grpc_addr: "127.0.0.1:50051".into(),
            http_addr: "127.0.0.1:8080".into(),
            workers: 1,
            queue_depth: 4,
            max_message_bytes: 32 * 1024 * 1024,
            shutdown_grace_s: 10.0,
            max_camera_id_len: 128,
            activation_window: 100,
            max_cameras: 64,
            max_frame_age_ms: 0,
            header_read_timeout_s: 10.0,
            handshake_timeout_s: 10.0,
            keepalive_interval_s: 30.0,
            keepalive_timeout_s: 10.0,
            max_connections: 256,
            max_streams_per_connection: 100,
            vehicle: String::new(),
            max_cameras_per_stream: 16,
            max_track_sessions: 64,
            track_session_idle_s: 60.0,
        }
    }
}

/// Longest `server.vehicle`, bytes.
pub const MAX_VEHICLE_LEN: usize = 64;

impl ServerConfig {
    /// The connection settings are usable, and `server.vehicle` is at most [`MAX_VEHICLE_LEN`]
    /// bytes of `A-Z a-z 0-9 . _ -` (each error names its key).
    pub fn validate(&self) -> Result<(), String> {
        for (key, v) in [
            ("header_read_timeout_s", self.header_read_timeout_s),
            ("handshake_timeout_s", self.handshake_timeout_s),
            ("keepalive_interval_s", self.keepalive_interval_s),
            ("keepalive_timeout_s", self.keepalive_timeout_s),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 86_400.0) {
                return Err(format!("server.{key}: {v} is not within (0, 86400] seconds"));
            }
        }
        if !(1..=1 << 20).contains(&self.max_connections) {
            return Err(format!(
                "server.max_connections: {} is not within 1..=1048576",
                self.max_connections
            ));
        }
        if self.max_streams_per_connection == 0 {
            return Err("server.max_streams_per_connection: must be at least 1".into());
        }
        if !(1..=1024).contains(&self.max_cameras_per_stream) {
            return Err(format!(
                "server.max_cameras_per_stream: {} is not within 1..=1024",
                self.max_cameras_per_stream
            ));
        }
        if !(1..=65_536).contains(&self.max_track_sessions) {
            return Err(format!(
                "server.max_track_sessions: {} is not within 1..=65536",
                self.max_track_sessions
            ));
        }
        let idle = self.track_session_idle_s;
        if !(idle.is_finite() && idle > 0.0 && idle <= 86_400.0) {
            return Err(format!("server.track_session_idle_s: {idle} is not within (0, 86400] seconds"));
        }
        if self.max_frame_age_ms > 3_600_000 {
            return Err(format!(
                "server.max_frame_age_ms: {} is more than an hour (0 = off)",
                self.max_frame_age_ms
            ));
        }
        let v = &self.vehicle;
        if v.len() > MAX_VEHICLE_LEN {
            return Err(format!("server.vehicle: {} bytes, at most {MAX_VEHICLE_LEN}", v.len()));
        }
        if let Some(c) = v.chars().find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))) {
            return Err(format!("server.vehicle: {c:?} is not allowed (only A-Z, a-z, 0-9, '.', '_', '-')"));
        }
        Ok(())
    }

    /// `max_frame_age_ms` as a duration; `None` when off.
    pub fn max_frame_age(&self) -> Option<Duration> {
        (self.max_frame_age_ms > 0).then(|| Duration::from_millis(self.max_frame_age_ms))
    }
}

/// Why a request failed; the transports map each kind to a status code.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// A field of the request is wrong (`INVALID_ARGUMENT`, HTTP 400). The message names it.
    #[error("{0}")]
    Invalid(String),
    /// The worker queue is full (`RESOURCE_EXHAUSTED`, HTTP 429).
    #[error("server busy: {0} frames already queued; retry later")]
    Overloaded(usize),
    /// A per-stream limit was reached (`RESOURCE_EXHAUSTED`, HTTP 429). The message names it.
    #[error("{0}")]
    Limit(String),
    /// The deadline passed before the work finished (`DEADLINE_EXCEEDED`, HTTP 504).
    #[error("deadline exceeded before the frame was processed")]
    Deadline,
    /// Models still loading, or shutting down (`UNAVAILABLE`, HTTP 503).
    #[error("{0}")]
    Unavailable(String),
    /// Nothing known under that name (`NOT_FOUND`, HTTP 404).
    #[error("{0}")]
    NotFound(String),
    /// It exists already and the request did not ask to replace it (`ALREADY_EXISTS`, HTTP 409).
    #[error("{0}")]
    AlreadyExists(String),
    /// Switched off on this server (`PERMISSION_DENIED`, HTTP 403).
    #[error("{0}")]
    PermissionDenied(String),
    /// A bug or an inference failure (`INTERNAL`, HTTP 500).
    #[error("internal error: {0}")]
    Internal(String),
}

impl From<ImageError> for ServeError {
    fn from(e: ImageError) -> Self {
        ServeError::Invalid(e.to_string())
    }
}

impl From<PipelineError> for ServeError {
    fn from(e: PipelineError) -> Self {
        match e {
            PipelineError::Validation(v) => ServeError::Invalid(v.to_string()),
            other => ServeError::Internal(other.to_string()),
        }
    }
}

/// An image as it arrives.
#[derive(Debug, Clone)]
pub enum ImageInput {
    Encoded(Vec<u8>),
    Raw {
        width: u32,
        height: u32,
        stride: u32,
        format: Option<PixelFormat>,
        data: Vec<u8>,
    },
}

/// A depth map as it arrives.
#[derive(Debug, Clone)]
pub enum DepthInput {
    PngU16(Vec<u8>),
    RawF32 { width: u32, height: u32, data: Vec<u8> },
}

/// A transport-neutral detection request.
#[derive(Debug, Clone, Default)]
pub struct DetectInput {
    pub camera_id: String,
    pub frame_id: String,
    pub left: Option<ImageInput>,
    pub right: Option<ImageInput>,
    pub depth: Option<DepthInput>,
    pub calibration: Option<Calibration>,
    /// The raw cameras of an unrectified pair (`calibration.left_camera/right_camera`): the pair
    /// is rectified before the pipeline and `calibration` is then the rectified one.
    pub cameras: Option<Arc<crate::frame::camera::StereoCameras>>,
    pub mode: String,
    pub classes: Vec<String>,
    pub min_score: f32,
    pub return_depth: bool,
    /// When the frame was captured, nanoseconds since the Unix epoch on the sender's clock; 0 = not given.
    pub capture_time_unix_ns: u64,
    /// When the server had read the request (`None`: when [`Service::detect`] is called).
    pub received: Option<Received>,
    /// Unary calls: the stream whose tracks this frame joins ("" = none).
    pub stream_id: String,
    /// When the frame was taken on the sensor's clock, nanoseconds in any epoch; 0 = not given.
    pub sensor_time_ns: u64,
    /// The tracks the frame joins: its DetectStream's, or (set by [`Service::detect`]) its
    /// `stream_id`'s; `None` = no tracks.
    pub tracks: Option<Arc<StreamTracks>>,
}

impl DetectInput {
    /// The frame's time for its tracks, seconds: the sensor time, else the capture time, else
    /// `None` (one frame interval after the previous frame).
    pub fn track_time_s(&self) -> Option<f64> {
        [self.sensor_time_ns, self.capture_time_unix_ns]
            .into_iter()
            .find(|&ns| ns > 0)
            .map(|ns| ns as f64 / 1e9)
    }
}

/// When a request had been read, on both clocks: the monotonic one measures waiting, the wall
/// clock is compared once with a sender's capture time.
#[derive(Debug, Clone, Copy)]
pub struct Received {
    pub at: Instant,
    pub wall: SystemTime,
}

impl Received {
    pub fn now() -> Received {
        Received {
            at: Instant::now(),
            wall: SystemTime::now(),
        }
    }
}

pub use crate::schedule::{age_on_arrival, Skip, SkipReason};

/// What a request gets back.
#[derive(Debug)]
pub struct DetectOutput {
    pub camera_id: String,
    pub result: FrameResult,
    pub depth_png: Option<Vec<u8>>,
    /// Set when the frame was answered without being processed (`result` is then empty).
    pub skipped: Option<Skip>,
    /// Mode `adaptive`: the camera's learner activation ratio after this frame.
    pub activation_ratio: Option<f64>,
    /// Set when the camera's tracks were reset before this frame.
    pub tracks_reset: Option<Reset>,
    /// A skipped frame answered with its stream's tracks predicted to its time: `result`'s
    /// detections are that forecast, not fresh detections.
    pub forecast: bool,
    /// The rectified left camera, when the pair was rectified (boxes and depth are in its image).
    pub rectified: Option<Calibration>,
}

/// Sees every answered frame beside the transports (the live Foxglove view, `serve::foxglove`),
/// on the worker's thread after the pipeline; the pipeline knows nothing of it.
pub trait FrameObserver: Send + Sync {
    fn observe(&self, input: &DetectInput, output: &DetectOutput, learner: Option<&crate::learner::CameraLearner>);
}

type ObserverSlot = Arc<std::sync::RwLock<Option<Arc<dyn FrameObserver>>>>;

/// How a request waits for a worker.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admission {
    /// Refuse at once when the queue is full (unary calls).
    TryNow,
    /// Wait for a queue slot (streams: the stream itself is the backpressure); a frame older
    /// than `server.max_frame_age_ms` before a worker takes it is answered as skipped.
    Wait,
}

/// A job's [`Job::state`]: waiting in the queue, taken by a worker, or given up by its caller.
const QUEUED: u8 = 0;
const TAKEN: u8 = 1;
const ABANDONED: u8 = 2;

struct Job {
    input: DetectInput,
    /// A real-time stream frame (`crate::schedule`: the worker's verdict and its far budget).
    realtime: Option<Realtime>,
    mode: Mode,
    deadline: Option<Instant>,
    reply: oneshot::Sender<Result<DetectOutput, ServeError>>,
    /// QUEUED → TAKEN (a worker starts it) or QUEUED → ABANDONED (its age limit passed first):
    /// whichever side swaps first decides, so a frame is never both skipped and processed.
    state: Arc<AtomicU8>,
    /// When a frame still waiting for a worker is answered as skipped, and why: its age passed
    /// `server.max_frame_age_ms` (`queue_wait`), or a real-time frame's period passed (`no_time`).
    expires: Option<(Instant, SkipReason)>,
    /// The frame's age when it arrived (for a skip's answer).
    arrival_age: Duration,
}

/// The request-independent checks, done before queueing.
struct Checked {
    mode: Mode,
}

/// A request that passed admission ([`Service::admit`]): its mode and age limit.
#[derive(Debug)]
pub(crate) struct Ticket {
    pub(crate) mode: Mode,
    admission: Admission,
    /// When a frame still waiting is skipped, and why (see [`Job`]).
    expires: Option<(Instant, SkipReason)>,
    arrival_age: Duration,
    /// A real-time stream frame (it has a capture time).
    pub(crate) realtime: Option<Realtime>,
}

/// A real-time stream frame's scheduling facts (`crate::schedule`).
#[derive(Debug, Clone)]
pub(crate) struct Realtime {
    /// When the server had read it (its deadline counts from here).
    pub(crate) arrived: Instant,
    /// Set once a newer frame of its stream has arrived.
    pub(crate) newer: Arc<Newer>,
}

impl Ticket {
    /// The frame is real-time (`crate::schedule`).
    pub(crate) fn is_realtime(&self) -> bool {
        self.realtime.is_some()
    }

    /// The frame's age when it arrived.
    pub(crate) fn arrival_age(&self) -> Duration {
        self.arrival_age
    }
}

/// The outcome of admission: answered at once (skipped on arrival; boxed, as it is rare and
/// large), or to be run.
pub(crate) enum Admitted {
    Answered(Box<DetectOutput>),
    Go(Ticket),
}

/// The running core: workers, queue, readiness, metrics.
pub struct Service {
    cfg: ServerConfig,
    jobs: mpsc::Sender<Job>,
    /// Real-time frames: stage clocks, verdicts, far budgets.
    scheduler: Arc<Scheduler>,
    metrics: Arc<Metrics>,
    ready: Arc<AtomicBool>,
    shutting_down: AtomicBool,
    default_mode: Mode,
    class_names: Arc<Mutex<HashSet<String>>>,
    inflight: AtomicUsize,
    learners: Arc<Learners>,
    flush: Arc<Notify>,
    /// `farsight serve --allow-import`: ImportLearner is allowed.
    allow_import: AtomicBool,
    observer: ObserverSlot,
    /// What `farsight serve` found of its models at start (`/healthz?verbose`).
    model_checks: std::sync::RwLock<Vec<crate::install::ModelCheck>>,
    /// `[track]`, or `None` when `track.enabled` is off.
    tracks: Option<TrackConfig>,
    sessions: Sessions,
}

/// What the workers share.
struct Shared {
    metrics: Arc<Metrics>,
    names: Arc<Mutex<HashSet<String>>>,
    learners: Arc<Learners>,
    /// Woken when enough learner frames accumulated for a database write.
    flush: Arc<Notify>,
    observer: ObserverSlot,
    scheduler: Arc<Scheduler>,
}

impl std::fmt::Debug for Service {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Service").field("ready", &self.is_ready()).finish()
    }
}

/// Handle to wait for the workers' model loading.
pub struct Loading {
    rx: std::sync::mpsc::Receiver<Result<(), String>>,
    workers: usize,
}

impl Loading {
    /// Blocks until every worker has loaded its models, or the first failure.
    pub fn wait(self) -> Result<(), String> {
        for _ in 0..self.workers {
            match self.rx.recv() {
                Ok(Ok(())) => {}
                Ok(Err(e)) => return Err(e),
                Err(_) => return Err("a pipeline worker stopped while loading".into()),
            }
        }
        Ok(())
    }
}

impl Service {
    /// Starts the workers (each loads its own pipeline in the background). The service is ready
    /// once [`Loading::wait`] has returned `Ok` and [`Service::set_ready`] was called.
    pub fn start(
        cfg: &ServerConfig,
        schedule: &ScheduleConfig,
        pipeline: &PipelineSettings,
        metrics: Arc<Metrics>,
        learners: Arc<Learners>,
    ) -> Result<(Arc<Service>, Loading), ServeError> {
        let default_mode: Mode = pipeline.pipeline.mode.parse().map_err(ServeError::Invalid)?;
        let workers = cfg.workers.max(1);
        let (tx, rx) = mpsc::channel::<Job>(cfg.queue_depth.max(1));
        let rx = Arc::new(Mutex::new(rx));
        let placement = Placement::of(&pipeline.runtime, workers, Placement::available_cores());
        match placement.oversubscribed() {
            Some(why) => tracing::warn!(%placement, "{why}"),
            None => tracing::info!(%placement, "core placement"),
        }
        let scheduler = Arc::new(Scheduler::new(schedule));
        let (load_tx, load_rx) = std::sync::mpsc::channel();
        let class_names = Arc::new(Mutex::new(HashSet::new()));
        let flush = Arc::new(Notify::new());
        let observer: ObserverSlot = Arc::default();
        let shared = Arc::new(Shared {
            metrics: metrics.clone(),
            names: class_names.clone(),
            learners: learners.clone(),
            flush: flush.clone(),
            observer: observer.clone(),
            scheduler: scheduler.clone(),
        });
        for i in 0..workers {
            let (rx, load_tx, settings, shared) = (rx.clone(), load_tx.clone(), pipeline.clone(), shared.clone());
            std::thread::Builder::new()
                .name(format!("farsight-worker-{i}"))
                .spawn(move || worker(i, settings, rx, load_tx, shared))
                .map_err(|e| ServeError::Internal(format!("cannot start worker: {e}")))?;
        }
        let svc = Arc::new(Service {
            cfg: cfg.clone(),
            jobs: tx,
            scheduler,
            metrics,
            ready: Arc::new(AtomicBool::new(false)),
            shutting_down: AtomicBool::new(false),
            default_mode,
            class_names,
            inflight: AtomicUsize::new(0),
            learners,
            flush,
            allow_import: AtomicBool::new(false),
            observer,
            model_checks: std::sync::RwLock::default(),
            tracks: pipeline.track.enabled.then(|| pipeline.track.clone()),
            sessions: Sessions::new(
                &pipeline.track,
                cfg.max_cameras_per_stream,
                cfg.max_track_sessions,
                Duration::from_secs_f64(cfg.track_session_idle_s),
            ),
        });
        Ok((svc, Loading { rx: load_rx, workers }))
    }

    pub fn metrics(&self) -> &Arc<Metrics> {
        &self.metrics
    }
    pub fn learners(&self) -> &Arc<Learners> {
        &self.learners
    }
    /// Woken when the learner has enough new frames for a database write.
    pub fn flush_signal(&self) -> &Arc<Notify> {
        &self.flush
    }
    /// The `[server]` section it runs with.
    pub fn config(&self) -> &ServerConfig {
        &self.cfg
    }
    pub fn is_ready(&self) -> bool {
        self.ready.load(Ordering::SeqCst) && !self.shutting_down.load(Ordering::SeqCst)
    }
    pub fn set_ready(&self) {
        self.ready.store(true, Ordering::SeqCst);
    }
    /// Stops admitting new work; in-flight requests finish.
    pub fn begin_shutdown(&self) {
        self.shutting_down.store(true, Ordering::SeqCst);
    }
    pub fn is_shutting_down(&self) -> bool {
        self.shutting_down.load(Ordering::SeqCst)
    }
    pub fn inflight(&self) -> usize {
        self.inflight.load(Ordering::SeqCst)
    }
    /// The tracks of a new stream (a `DetectStream` holds them while it lasts); `None` when
    /// `track.enabled` is off.
    pub fn stream_tracks(&self) -> Option<Arc<StreamTracks>> {
        self.tracks
            .as_ref()
            .map(|cfg| Arc::new(StreamTracks::new(cfg, self.cfg.max_cameras_per_stream)))
    }

    /// Unary streams (`stream_id`) with tracks now.
    pub fn track_sessions(&self) -> usize {
        self.sessions.len()
    }

    /// Lets `observer` see every answered frame from now on.
    pub fn set_observer(&self, observer: Arc<dyn FrameObserver>) {
        *self.observer.write().unwrap_or_else(|p| p.into_inner()) = Some(observer);
    }

    /// Keeps the model checks made at start, for the health detail.
    pub fn set_model_checks(&self, checks: Vec<crate::install::ModelCheck>) {
        *self.model_checks.write().unwrap_or_else(|p| p.into_inner()) = checks;
    }

    pub fn model_checks(&self) -> Vec<crate::install::ModelCheck> {
        self.model_checks.read().unwrap_or_else(|p| p.into_inner()).clone()
    }

    fn check_camera(&self, camera: &str) -> Result<(), ServeError> {
        let max = self.cfg.max_camera_id_len;
        if camera.is_empty() {
            return Err(ServeError::Invalid("camera_id: missing".into()));
        }
        if camera.len() > max {
            return Err(ServeError::Invalid(format!("camera_id: {} bytes, at most {max}", camera.len())));
        }
        Ok(())
    }

    /// The learner state of a camera that has sent frames, under `policy` ("" = `learner.policy`).
    pub fn learner_state(&self, camera: &str, policy: &str) -> Result<crate::learner::CameraLearner, ServeError> {
        self.check_camera(camera)?;
        let policy = if policy.is_empty() {
            self.learners.config().policy
        } else {
            crate::learner::Policy::parse(policy).map_err(|e| ServeError::Invalid(format!("policy: {e}")))?
        };
        self.learners.get(camera, policy).ok_or_else(|| {
            ServeError::NotFound(format!(
                "camera_id: no learner state for {camera:?} under the {policy} gate (no {} frames yet)",
                if policy == crate::learner::Policy::Paper {
                    "adaptive-paper"
                } else {
                    "adaptive"
                }
            ))
        })
    }

    /// Puts a camera's learner back into init (persisted at the next write).
    pub fn reset_learner(&self, camera: &str) -> Result<crate::learner::CameraLearner, ServeError> {
        self.check_camera(camera)?;
        let l = self.learners.reset(camera);
        self.flush.notify_one();
        Ok(l)
    }

    /// Allows (or forbids, the default) [`Service::import_learner`].
    pub fn set_allow_import(&self, allow: bool) {
        self.allow_import.store(allow, Ordering::SeqCst);
    }

    fn transfer_limits(&self) -> crate::learner::transfer::Limits {
        crate::learner::transfer::Limits {
            max_tiles: self.learners.tiles_cap(),
            max_camera_id_len: self.cfg.max_camera_id_len,
        }
    }

    /// Every camera's learned state (`camera` "" ) or one camera's, as a learner document.
    pub fn export_learner(&self, camera: &str) -> Result<crate::learner::transfer::LearnerDocument, ServeError> {
        let cameras = if camera.is_empty() {
            self.learners.all()
        } else {
            self.check_camera(camera)?;
            let of_camera: Vec<_> = self.learners.all().into_iter().filter(|l| l.camera_id == camera).collect();
            if of_camera.is_empty() {
                return Err(ServeError::NotFound(format!(
                    "camera_id: no learner state for {camera:?} (no adaptive frames yet)"
                )));
            }
            of_camera
        };
        Ok(crate::learner::transfer::export(&cameras, "ExportLearner"))
    }

    /// Imports a learner document (see [`Learners::import`]); persisted at the next write, which
    /// is asked for at once.
    pub fn import_learner(
        &self,
        json: &str,
        opts: &crate::learner::transfer::ImportOptions,
    ) -> Result<Vec<crate::learner::CameraLearner>, ServeError> {
        use crate::learner::transfer::{self, TransferError};
        if !self.allow_import.load(Ordering::SeqCst) {
            return Err(ServeError::PermissionDenied(
                "ImportLearner is off on this sidecar (start it with farsight serve --allow-import)".into(),
            ));
        }
        let limits = self.transfer_limits();
        let to_serve = |e: TransferError| match e {
            TransferError::Exists { .. } => ServeError::AlreadyExists(e.to_string()),
            other => ServeError::Invalid(other.to_string()),
        };
        let doc = transfer::parse("json", json, &limits).map_err(to_serve)?;
        let states = self.learners.import("json", &doc, opts, &limits).map_err(to_serve)?;
        self.flush.notify_one();
        Ok(states)
    }

    /// Cheap checks before any decoding (see [`check_request`]).
    fn check(&self, input: &mut DetectInput) -> Result<Checked, ServeError> {
        let names = self.class_names.lock().unwrap_or_else(|p| p.into_inner());
        let mode = check_request(input, &self.cfg, self.default_mode, &names)?;
        Ok(Checked { mode })
    }

    /// Runs one request through a worker.
    pub async fn detect(
        &self,
        mut input: DetectInput,
        admission: Admission,
        deadline: Option<Instant>,
    ) -> Result<DetectOutput, ServeError> {
        let ticket = match self.admit(&mut input, admission, deadline)? {
            Admitted::Answered(out) => return Ok(*out),
            Admitted::Go(t) => t,
        };
        let _guard = self.inflight_guard();
        self.run_ticket(input, ticket, deadline).await
    }

    /// The real-time scheduler (`[schedule]`).
    pub fn scheduler(&self) -> &Arc<Scheduler> {
        &self.scheduler
    }

    /// The answer of a frame skipped for `skip`'s reason, counted in the metrics.
    pub(crate) fn skipped(&self, camera: &str, frame_id: &str, mode: Mode, skip: Skip) -> DetectOutput {
        self::skip(&self.metrics, camera, frame_id, mode, skip.reason, skip.age_on_arrival)
    }

    /// Counts a request as in flight (`farsight_inflight_requests`; shutdown waits for these)
    /// until the guard is dropped.
    fn inflight_guard(&self) -> InflightGuard<'_> {
        self.inflight_enter();
        InflightGuard(self)
    }

    /// [`Service::inflight_guard`] that owns its handle on the service (a stream's frame, from
    /// its admission to its answer).
    pub(crate) fn inflight_owned(self: &Arc<Self>) -> OwnedInflight {
        self.inflight_enter();
        OwnedInflight(self.clone())
    }

    fn inflight_enter(&self) {
        self.inflight.fetch_add(1, Ordering::SeqCst);
        self.metrics.inflight_requests.inc();
    }

    fn inflight_leave(&self) {
        self.inflight.fetch_sub(1, Ordering::SeqCst);
        self.metrics.inflight_requests.dec();
    }

    /// Admission, before any decoding: readiness, the cheap request checks, the deadline, and
    /// (streams with `server.max_frame_age_ms`) the frame's age: one already too old on arrival
    /// is answered at once as skipped.
    pub(crate) fn admit(&self, input: &mut DetectInput, admission: Admission, deadline: Option<Instant>) -> Result<Admitted, ServeError> {
        if self.is_shutting_down() {
            return Err(ServeError::Unavailable("server is shutting down".into()));
        }
        if !self.ready.load(Ordering::SeqCst) {
            return Err(ServeError::Unavailable("models are still loading".into()));
        }
        let checked = self.check(input)?;
        if deadline.is_some_and(|d| d <= Instant::now()) {
            return Err(ServeError::Deadline);
        }
        if input.tracks.is_none() && !input.stream_id.is_empty() && self.tracks.is_some() {
            input.tracks = Some(self.sessions.get(&input.stream_id, Instant::now()));
        }
        if let Some(t) = &input.tracks {
            t.admit(&input.camera_id).map_err(|e| ServeError::Limit(e.to_string()))?;
        }
        // Streams only: the instant the frame becomes too old to be worth processing.
        let received = input.received.unwrap_or_else(Received::now);
        let arrival_age = age_on_arrival(input.capture_time_unix_ns, received.wall);
        tracing::debug!(frame = %input.frame_id, arrival_ms = arrival_age.as_secs_f64() * 1000.0, "admitted");
        let mode = checked.mode;
        let too_old_at = match (admission, self.cfg.max_frame_age()) {
            (Admission::Wait, Some(max)) => {
                if arrival_age >= max {
                    return Ok(Admitted::Answered(Box::new(skip(
                        &self.metrics,
                        &input.camera_id,
                        &input.frame_id,
                        mode,
                        SkipReason::ArrivedStale,
                        arrival_age,
                    ))));
                }
                Some((received.at + (max - arrival_age), SkipReason::QueueWait))
            }
            _ => None,
        };
        // A stream frame with a capture time is real-time: due a frame period after it arrived
        // (`crate::schedule`); its capture times give the camera's period.
        let realtime = (admission == Admission::Wait && input.capture_time_unix_ns > 0).then(|| {
            let captured = received.at.checked_sub(arrival_age).unwrap_or(received.at);
            self.scheduler.arrived(&input.camera_id, mode, captured);
            Realtime {
                arrived: received.at,
                newer: Arc::default(),
            }
        });
        Ok(Admitted::Go(Ticket {
            mode,
            admission,
            expires: too_old_at,
            arrival_age,
            realtime,
        }))
    }

    /// Queues an admitted request for a worker and waits for its answer. A stream frame whose age
    /// limit passes before a worker takes it is answered as skipped (`queue_wait`); a real-time
    /// frame gets the scheduler's verdict when a worker takes it (`no_time`, or its far budget).
    pub(crate) async fn run_ticket(
        &self,
        input: DetectInput,
        ticket: Ticket,
        deadline: Option<Instant>,
    ) -> Result<DetectOutput, ServeError> {
        let Ticket {
            mode,
            admission,
            expires,
            arrival_age,
            realtime,
        } = ticket;
        let ids = (input.camera_id.clone(), input.frame_id.clone());
        let expired = |reason: SkipReason| skip(&self.metrics, &ids.0, &ids.1, mode, reason, arrival_age);
        // While it waits for a worker, a stream frame expires: its age passes
        // `server.max_frame_age_ms` (queue_wait), or (real-time) a newer frame of its stream has
        // arrived and a period has passed since this one did (no_time).
        let period = Duration::from_secs_f64(self.scheduler.period_ms(&ids.0, mode) / 1000.0);
        let has_deadline = self.scheduler.config().has_deadline();
        let rt = realtime.clone();
        let expiry = async move {
            let aged = async {
                match expires {
                    Some((t, reason)) => {
                        tokio::time::sleep_until(t.into()).await;
                        reason
                    }
                    None => std::future::pending().await,
                }
            };
            let late = async {
                match rt.filter(|_| has_deadline) {
                    Some(rt) => {
                        tokio::time::sleep_until((rt.arrived + period).into()).await;
                        rt.newer.wait().await;
                        SkipReason::NoTime
                    }
                    None => std::future::pending().await,
                }
            };
            tokio::select! {
                r = aged => r,
                r = late => r,
            }
        };
        let mut expiry = std::pin::pin!(expiry);
        let (reply, rx) = oneshot::channel();
        let state = Arc::new(AtomicU8::new(QUEUED));
        let job = Job {
            input,
            realtime,
            mode,
            deadline,
            reply,
            state: state.clone(),
            expires,
            arrival_age,
        };
        let unavailable = || ServeError::Unavailable("workers stopped".into());
        match admission {
            Admission::TryNow => self.jobs.try_send(job).map_err(|e| match e {
                mpsc::error::TrySendError::Full(_) => ServeError::Overloaded(self.cfg.queue_depth),
                mpsc::error::TrySendError::Closed(_) => unavailable(),
            })?,
            // Waiting for a queue slot counts too; a skipped frame never enters.
            Admission::Wait => tokio::select! {
                sent = self.jobs.send(job) => sent.map_err(|_| unavailable())?,
                reason = &mut expiry => return Ok(expired(reason)),
            },
        }
        self.metrics.queue_depth.inc();
        let mut rx = std::pin::pin!(async {
            rx.await
                .map_err(|_| ServeError::Internal("the worker dropped the request".into()))?
        });
        if admission == Admission::Wait {
            tokio::select! {
                r = &mut rx => return r,
                reason = &mut expiry => {
                    // Expired, unless a worker has already started it (then it is answered) or
                    // found it expired itself (then the worker's answer is the skip).
                    if state.compare_exchange(QUEUED, ABANDONED, Ordering::SeqCst, Ordering::SeqCst).is_ok() {
                        return Ok(expired(reason));
                    }
                }
            }
        }
        match deadline {
            Some(d) => {
                let left = d.saturating_duration_since(Instant::now());
                tokio::time::timeout(left, rx).await.map_err(|_| ServeError::Deadline)?
            }
            None => rx.await,
        }
    }
}

/// The answer for a frame that is not processed, counted in `farsight_frames_skipped_total`.
fn skip(metrics: &Metrics, camera: &str, frame_id: &str, mode: Mode, reason: SkipReason, age_on_arrival: Duration) -> DetectOutput {
    metrics.observe_skip(camera, reason.as_str());
    DetectOutput {
        camera_id: camera.to_string(),
        result: FrameResult {
            frame_id: frame_id.to_string(),
            mode,
            detections: Vec::new(),
            tiles: Vec::new(),
            timings: Default::default(),
            sr_pixels: 0,
            depth: None,
            decision: None,
            scene: None,
            far_yield: None,
            far_calls: Vec::new(),
            far_crops_dropped: 0,
            candidates: Vec::new(),
        },
        depth_png: None,
        skipped: Some(Skip { reason, age_on_arrival }),
        activation_ratio: None,
        tracks_reset: None,
        forecast: false,
        rectified: None,
    }
}

/// At most this much of a client's value is quoted back in an error message (a long value must
/// not turn into a huge `grpc-message` header).
const ECHO_MAX: usize = 64;

/// `value` quoted for an error message, cut at [`ECHO_MAX`] bytes.
fn echo(value: &str) -> String {
    if value.len() <= ECHO_MAX {
        return format!("{value:?}");
    }
    let mut cut = ECHO_MAX;
    while !value.is_char_boundary(cut) {
        cut -= 1;
    }
    format!("{:?}… ({} bytes)", &value[..cut], value.len())
}

/// The request checks done before queueing, without decoding anything: identifiers, options and
/// the presence of inputs. An empty `camera_id` becomes `default`. `known_classes` empty means
/// the detectors are not loaded yet (classes are then not checked). Returns the mode to run.
pub fn check_request(
    input: &mut DetectInput,
    server: &ServerConfig,
    default_mode: Mode,
    known_classes: &HashSet<String>,
) -> Result<Mode, ServeError> {
    if input.camera_id.is_empty() {
        input.camera_id = "default".into();
    }
    let max = server.max_camera_id_len;
    if input.camera_id.len() > max {
        return Err(ServeError::Invalid(format!(
            "camera_id: {} bytes, at most {max}",
            input.camera_id.len()
        )));
    }
    if input.camera_id.chars().any(char::is_control) {
        return Err(ServeError::Invalid("camera_id: control characters are not allowed".into()));
    }
    if input.frame_id.len() > 256 {
        return Err(ServeError::Invalid("frame_id: at most 256 bytes".into()));
    }
    if input.stream_id.len() > MAX_STREAM_ID_LEN {
        return Err(ServeError::Invalid(format!(
            "stream_id: {} bytes, at most {MAX_STREAM_ID_LEN}",
            input.stream_id.len()
        )));
    }
    if input.stream_id.chars().any(char::is_control) {
        return Err(ServeError::Invalid("stream_id: control characters are not allowed".into()));
    }
    let mode = if input.mode.is_empty() {
        default_mode
    } else {
        input
            .mode
            .parse()
            .map_err(|_: String| ServeError::Invalid(format!("options.mode: unknown mode {} ({MODES})", echo(&input.mode))))?
    };
    if !(input.min_score.is_finite() && (0.0..=1.0).contains(&input.min_score)) {
        return Err(ServeError::Invalid(format!(
            "options.min_score: {} is not within 0..=1",
            input.min_score
        )));
    }
    if input.classes.len() > MAX_CLASSES {
        return Err(ServeError::Invalid(format!(
            "options.classes: {} names, at most {MAX_CLASSES}",
            input.classes.len()
        )));
    }
    for c in &input.classes {
        if !known_classes.is_empty() && !known_classes.contains(c) {
            return Err(ServeError::Invalid(format!("options.classes: unknown class {}", echo(c))));
        }
    }
    if input.left.is_none() {
        return Err(ServeError::Invalid("left: missing".into()));
    }
    match (&input.right, &input.depth) {
        (Some(_), Some(_)) => {
            return Err(ServeError::Invalid(
                "right/depth: give exactly one (stereo or RGB-D), not both".into(),
            ))
        }
        (None, None) => {
            return Err(ServeError::Invalid(
                "right/depth: missing (stereo needs right, RGB-D needs depth)".into(),
            ))
        }
        _ => {}
    }
    if input.calibration.is_none() {
        return Err(ServeError::Invalid("calibration: missing".into()));
    }
    Ok(mode)
}

/// Longest accepted `stream_id`, bytes.
pub const MAX_STREAM_ID_LEN: usize = 128;

const MODES: &str = "baseline, near, sahi, full-sr, static, dynamic, adaptive";
/// Class names in one request's filter (more than any detector has).
const MAX_CLASSES: usize = 1024;

struct InflightGuard<'a>(&'a Service);

impl Drop for InflightGuard<'_> {
    fn drop(&mut self) {
        self.0.inflight_leave();
    }
}

/// A request in flight until dropped ([`Service::inflight_owned`]).
pub(crate) struct OwnedInflight(Arc<Service>);

impl Drop for OwnedInflight {
    fn drop(&mut self) {
        self.0.inflight_leave();
    }
}

/// A message for the log from a caught panic.
fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<String>()
        .cloned()
        .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_default()
}

fn worker(
    index: usize,
    cfg: PipelineSettings,
    rx: Arc<Mutex<mpsc::Receiver<Job>>>,
    load_tx: std::sync::mpsc::Sender<Result<(), String>>,
    shared: Arc<Shared>,
) {
    let metrics = &shared.metrics;
    let pipeline = match Pipeline::new(cfg.clone()) {
        Ok(p) => Arc::new(p),
        Err(e) => {
            let _ = load_tx.send(Err(e.to_string()));
            return;
        }
    };
    {
        let mut n = shared.names.lock().unwrap_or_else(|p| p.into_inner());
        n.extend(pipeline.near_detector().class_names().iter().cloned());
        n.extend(pipeline.far_detector().class_names().iter().cloned());
    }
    let max_dim = cfg.limits.max_dim.max(1) as u32;
    match pipeline.far_cost_probe() {
        Ok(ms_per_mpx) => shared.scheduler.set_far_prior(ms_per_mpx),
        Err(e) => tracing::warn!(worker = index, error = %e, "the far detector's cost could not be measured at load"),
    }
    tracing::info!(worker = index, "pipeline loaded");
    let _ = load_tx.send(Ok(()));
    loop {
        let job = {
            let mut guard = rx.lock().unwrap_or_else(|p| p.into_inner());
            guard.blocking_recv()
        };
        let Some(job) = job else { return };
        metrics.queue_depth.dec();
        if job.reply.is_closed() {
            continue; // the caller left (deadline or disconnect): drop the work
        }
        // server.max_frame_age_ms, a real-time frame's period: never start a frame that expired
        // (the caller's timer may be late on a busy machine); whoever swaps the state first answers.
        if let Some((_, reason)) = job.expires.filter(|(t, _)| Instant::now() >= *t) {
            if job
                .state
                .compare_exchange(QUEUED, ABANDONED, Ordering::SeqCst, Ordering::SeqCst)
                .is_ok()
            {
                let input = &job.input;
                let out = skip(metrics, &input.camera_id, &input.frame_id, job.mode, reason, job.arrival_age);
                let _ = job.reply.send(Ok(out));
            }
            continue;
        }
        if job
            .state
            .compare_exchange(QUEUED, TAKEN, Ordering::SeqCst, Ordering::SeqCst)
            .is_err()
        {
            continue; // answered as skipped meanwhile
        }
        if job.deadline.is_some_and(|d| Instant::now() >= d) {
            let _ = job.reply.send(Err(ServeError::Deadline));
            continue;
        }
        // A real-time frame: run it within what its deadline leaves, or skip it (`crate::schedule`).
        let started = Instant::now();
        if let Some(rt) = &job.realtime {
            tracing::debug!(frame = %job.input.frame_id, since_arrival_ms = started.saturating_duration_since(rt.arrived).as_secs_f64() * 1000.0, "worker takes a real-time frame");
        }
        let verdict = job.realtime.as_ref().map(|rt| {
            shared
                .scheduler
                .start(&job.input.camera_id, job.mode, rt.arrived, started, rt.newer.is_set())
        });
        let budget = match verdict {
            Some(Start::Skip(reason)) => {
                let input = &job.input;
                let out = skip(metrics, &input.camera_id, &input.frame_id, job.mode, reason, job.arrival_age);
                let _ = job.reply.send(Ok(out));
                continue;
            }
            Some(Start::Run { budget }) => budget,
            None => None,
        };
        // Every line logged while this frame is worked on carries its ids (`log.format = "json"`: span fields).
        let _frame = frame_span(index, &job).entered();
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            let out = run_job(&pipeline, &job, budget, started, max_dim, &shared)?;
            let observer = shared.observer.read().unwrap_or_else(|p| p.into_inner()).clone();
            if let Some(o) = observer {
                let policy = shared.learners.config().policy_of(job.mode);
                let learner = job
                    .mode
                    .is_adaptive()
                    .then(|| shared.learners.get(&job.input.camera_id, policy))
                    .flatten();
                o.observe(&job.input, &out, learner.as_ref());
            }
            Ok(out)
        }));
        let outcome = outcome.unwrap_or_else(|p| {
            let msg = panic_message(p.as_ref());
            tracing::error!(worker = index, panic = %msg, "pipeline panicked on a request");
            Err(ServeError::Internal("the pipeline failed on this request".into()))
        });
        log_outcome(&outcome);
        let _ = job.reply.send(outcome);
    }
}

/// The span of one frame's work on a worker.
fn frame_span(worker: usize, job: &Job) -> tracing::Span {
    tracing::info_span!("frame", camera_id = %job.input.camera_id, frame_id = %job.input.frame_id, mode = job.mode.as_str(), worker)
}

/// One debug line per frame, inside its span.
fn log_outcome(outcome: &Result<DetectOutput, ServeError>) {
    match outcome {
        Ok(o) => tracing::debug!(
            detections = o.result.detections.len(),
            total_ms = o.result.timings.total,
            "frame done"
        ),
        Err(e) => tracing::debug!(error = %e, "frame failed"),
    }
}

fn decode_image(field: &'static str, img: &ImageInput, max_dim: u32) -> Result<opencv::core::Mat, ServeError> {
    Ok(match img {
        ImageInput::Encoded(b) => image_io::decode_image(field, b, max_dim)?,
        ImageInput::Raw {
            width,
            height,
            stride,
            format,
            data,
        } => {
            let format = format.ok_or_else(|| ServeError::Invalid(format!("{field}.raw.format: unspecified (BGR8, RGB8 or GRAY8)")))?;
            image_io::raw_image(field, data, *width, *height, *stride, format, max_dim)?
        }
    })
}

/// Decodes the inputs into a frame (the worker does this, off the async reactor).
pub fn build_frame(input: &DetectInput, max_dim: u32) -> Result<Frame, ServeError> {
    let left_in = input.left.as_ref().ok_or_else(|| ServeError::Invalid("left: missing".into()))?;
    let frame_input = match (&input.right, &input.depth) {
        (Some(r), None) => {
            // Two encoded images: decoded at once, one core each (a PNG pair costs ~17 ms on one).
            let (left, right) = if matches!((left_in, r), (ImageInput::Encoded(_), ImageInput::Encoded(_))) {
                std::thread::scope(|s| {
                    let right = s.spawn(|| decode_image("right", r, max_dim));
                    let left = decode_image("left", left_in, max_dim);
                    let right = right
                        .join()
                        .unwrap_or_else(|_| Err(ServeError::Internal("the right image's decoder stopped".into())));
                    (left, right)
                })
            } else {
                (decode_image("left", left_in, max_dim), decode_image("right", r, max_dim))
            };
            FrameInput::Stereo {
                left: left?,
                right: right?,
            }
        }
        (None, Some(d)) => {
            let left = decode_image("left", left_in, max_dim)?;
            let depth = match d {
                DepthInput::PngU16(b) => image_io::decode_depth_png("depth", b, max_dim)?,
                DepthInput::RawF32 { width, height, data } => image_io::raw_depth_f32("depth", data, *width, *height, max_dim)?,
            };
            FrameInput::Rgbd { left, depth }
        }
        _ => return Err(ServeError::Invalid("right/depth: give exactly one".into())),
    };
    let calibration = input
        .calibration
        .ok_or_else(|| ServeError::Invalid("calibration: missing".into()))?;
    let frame = Frame {
        frame_id: input.frame_id.clone(),
        camera_id: input.camera_id.clone(),
        input: frame_input,
        calibration,
    };
    match input.cameras.as_deref() {
        None => Ok(frame),
        Some(c) if !c.needs_remap() => Ok(Frame {
            calibration: c.rectified_calibration(),
            ..frame
        }),
        // An unrectified pair: remapped with the camera's maps (built once per calibration), the
        // rectified calibration in place of the given one.
        Some(c) => crate::stages::rectify::Rectifiers::global()
            .get(&input.camera_id, c)
            .and_then(|r| r.rectify_frame(frame))
            .map_err(|e| ServeError::Invalid(format!("calibration: {e}"))),
    }
}

/// Everything a worker does to a request before the pipeline: decoding ([`build_frame`]) and
/// validating sizes, calibration and formats. No file system, no models.
pub fn prepare_frame(input: &DetectInput, max_dim: u32) -> Result<Frame, ServeError> {
    // A grey left with a colour right (raw inputs) is almost surely a client bug.
    if let (Some(ImageInput::Raw { format: Some(a), .. }), Some(ImageInput::Raw { format: Some(b), .. })) = (&input.left, &input.right) {
        if (*a == PixelFormat::Gray8) != (*b == PixelFormat::Gray8) {
            return Err(ServeError::Invalid(
                "right.raw.format: grey and colour images cannot be matched; send both in one format".into(),
            ));
        }
    }
    let frame = build_frame(input, max_dim)?;
    frame.validate(max_dim as i32).map_err(|e| ServeError::Invalid(e.to_string()))?;
    Ok(frame)
}

/// [`prepare_frame`], and the checks that need the pipeline's settings (a stereo pair wide
/// enough for SGBM).
fn prepare_for(pipeline: &Pipeline, input: &DetectInput, max_dim: u32) -> Result<Frame, ServeError> {
    let frame = prepare_frame(input, max_dim)?;
    if let FrameInput::Stereo { left, .. } = &frame.input {
        // SGBM cannot match a pair narrower than its disparity range (OpenCV would abort).
        let min = pipeline.stereo().min_width();
        if left.cols() < min {
            return Err(ServeError::Invalid(format!(
                "left: a stereo pair must be at least {min} px wide for {}; got {}x{} (send a wider pair, or depth instead of right)",
                pipeline.stereo().range_setting(),
                left.cols(),
                left.rows()
            )));
        }
    }
    Ok(frame)
}

/// A worker's part of a request: the frame (decoded here), the pipeline (a real-time frame's far
/// pass within `budget`), the tracks, the class filter, metrics, the optional depth map; a
/// real-time frame's times go to the scheduler's clocks.
fn run_job(
    pipeline: &Pipeline,
    job: &Job,
    budget: Option<FarBudget>,
    started: Instant,
    max_dim: u32,
    shared: &Shared,
) -> Result<DetectOutput, ServeError> {
    let metrics = &shared.metrics;
    let frame = prepare_for(pipeline, &job.input, max_dim)?;
    let prepare_ms = started.elapsed().as_secs_f64() * 1000.0;
    let input = &job.input;
    let mut activation_ratio = None;
    // A stream: the far pass may follow its tracks (`pipeline.track_crops`), within the budget.
    let left = frame.left();
    let expected = input
        .tracks
        .as_ref()
        .map(|t| t.expect(&input.camera_id, input.track_time_s(), left.cols(), left.rows()));
    let stream = expected.as_ref().map(|(predicted, frame_index)| StreamContext {
        predicted,
        frame_index: *frame_index,
        budget,
    });
    let mut result = if job.mode.is_adaptive() {
        let policy = shared.learners.config().policy_of(job.mode);
        let (r, flush) = match stream {
            Some(s) => shared
                .learners
                .run_adaptive_on_stream(pipeline, &frame, &input.camera_id, policy, s)?,
            None => shared.learners.run_adaptive(pipeline, &frame, &input.camera_id, policy)?,
        };
        if flush {
            shared.flush.notify_one();
        }
        if r.decision.is_some() {
            let learner = shared.learners.get(&input.camera_id, policy);
            activation_ratio = learner.as_ref().map(|l| l.activation_ratio());
            metrics.observe_decision(&input.camera_id, &r, learner.as_ref());
        }
        r
    } else {
        match stream {
            Some(s) => pipeline.run_on_stream(&frame, job.mode, s, None)?,
            None => pipeline.run(&frame, job.mode)?,
        }
    };
    let t_tail = Instant::now();
    // Every detection joins the tracks (a stream's frames come here one after the other, in
    // order: `serve::stream`), and a tracked object's low-score candidates keep its track; then
    // the request's filters choose what it sees.
    let tracks_reset = match &input.tracks {
        Some(tracks) => {
            let geometry = FrameGeometry {
                width: left.cols(),
                height: left.rows(),
                focal_baseline: frame.calibration.focal_baseline(),
            };
            let candidates = std::mem::take(&mut result.candidates);
            let (update, kept) = tracks
                .update_with(&input.camera_id, &mut result.detections, candidates, input.track_time_s(), geometry)
                .map_err(|e| match e {
                    TracksError::Cameras(_) => ServeError::Limit(e.to_string()),
                    TracksError::Track(t) => ServeError::Invalid(t.to_string()),
                })?;
            result.detections.extend(kept);
            update.reset
        }
        None => None,
    };
    if !input.classes.is_empty() || input.min_score > 0.0 {
        result
            .detections
            .retain(|d| d.score >= input.min_score && (input.classes.is_empty() || input.classes.contains(&d.class_name)));
    }
    metrics.observe_frame(&input.camera_id, &result);
    let depth_png = if input.return_depth {
        result
            .depth
            .as_ref()
            .map(image_io::encode_depth_png)
            .transpose()
            .map_err(|e| ServeError::Internal(e.to_string()))?
    } else {
        None
    };
    result.depth = None;
    // Every processed frame's stage times feed its camera's clock (an offline pass warms it for
    // the real-time one); a real-time frame's are also held against its budget.
    let tail_ms = t_tail.elapsed().as_secs_f64() * 1000.0;
    shared
        .scheduler
        .finished(&input.camera_id, job.mode, prepare_ms, &result.timings, &result.far_calls, tail_ms);
    if let (Some(b), Some(rt)) = (budget, &job.realtime) {
        metrics.observe_budget(&input.camera_id, &b, rt.arrived, &result);
    }
    Ok(DetectOutput {
        camera_id: input.camera_id.clone(),
        result,
        depth_png,
        skipped: None,
        activation_ratio,
        tracks_reset,
        forecast: false,
        rectified: input.cameras.as_deref().filter(|c| c.needs_remap()).map(|_| frame.calibration),
    })
}

/// Parses a gRPC `grpc-timeout` header value (`<digits><H|M|S|m|u|n>`).
pub fn parse_grpc_timeout(v: &str) -> Option<Duration> {
    if v.len() < 2 || v.len() > 9 {
        return None;
    }
    let (num, unit) = v.split_at(v.len() - 1);
    let n: u64 = num.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.checked_mul(3600)?),
        "M" => Duration::from_secs(n.checked_mul(60)?),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn echoed_values_are_bounded() {
        assert_eq!(echo("car"), "\"car\"");
        let long = "é".repeat(100);
        let e = echo(&long);
        assert!(e.len() < 100 && e.ends_with("(200 bytes)"), "{e}");
    }

    #[test]
    fn frame_age_is_measured_against_the_server_clock() {
        let now = SystemTime::now();
        let ns = |t: SystemTime| t.duration_since(SystemTime::UNIX_EPOCH).unwrap().as_nanos() as u64;
        assert_eq!(age_on_arrival(0, now), Duration::ZERO, "no capture time: aged from arrival");
        let age = age_on_arrival(ns(now - Duration::from_millis(300)), now);
        assert!(age.abs_diff(Duration::from_millis(300)) < Duration::from_micros(1), "{age:?}");
        // A sender clock ahead of the server's never makes a negative age.
        assert_eq!(age_on_arrival(ns(now + Duration::from_secs(5)), now), Duration::ZERO);
        // Another epoch (nanoseconds since boot, say) is just very old.
        assert!(age_on_arrival(5_000_000_000, now) > Duration::from_secs(3600 * 24 * 365 * 50));
        assert_eq!(age_on_arrival(u64::MAX, now), Duration::ZERO);
    }

    #[test]
    fn connection_settings_are_checked_by_name() {
        assert!(ServerConfig::default().validate().is_ok());
        assert_eq!(ServerConfig::default().max_frame_age(), None);
        let bad = |f: fn(&mut ServerConfig)| {
            let mut c = ServerConfig::default();
            f(&mut c);
            c.validate().unwrap_err()
        };
        assert!(bad(|c| c.header_read_timeout_s = 0.0).starts_with("server.header_read_timeout_s: 0 "));
        assert!(bad(|c| c.handshake_timeout_s = f64::NAN).starts_with("server.handshake_timeout_s: NaN "));
        assert!(bad(|c| c.keepalive_interval_s = -1.0).starts_with("server.keepalive_interval_s:"));
        assert!(bad(|c| c.keepalive_timeout_s = f64::INFINITY).starts_with("server.keepalive_timeout_s:"));
        assert!(bad(|c| c.max_connections = 0).starts_with("server.max_connections: 0 "));
        assert!(bad(|c| c.max_streams_per_connection = 0).starts_with("server.max_streams_per_connection:"));
        assert!(bad(|c| c.max_frame_age_ms = 3_600_001).starts_with("server.max_frame_age_ms:"));
        let c = ServerConfig {
            max_frame_age_ms: 500,
            ..Default::default()
        };
        assert_eq!(c.max_frame_age(), Some(Duration::from_millis(500)));
    }

    #[test]
    fn grpc_timeouts_parse() {
        assert_eq!(parse_grpc_timeout("100m"), Some(Duration::from_millis(100)));
        assert_eq!(parse_grpc_timeout("2S"), Some(Duration::from_secs(2)));
        assert_eq!(parse_grpc_timeout("1H"), Some(Duration::from_secs(3600)));
        assert_eq!(parse_grpc_timeout("x"), None);
        assert_eq!(parse_grpc_timeout("10q"), None);
    }
}
