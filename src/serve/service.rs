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
use crate::pipeline::{Depth, FrameResult, Mode, Pipeline, PipelineError, PipelineSettings, StreamContext};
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
    /// `DetectStream`: while a frame is in detection, decode the stream's next frame and compute
    /// its depth on a depth thread beside each worker (answers stay in order, at most two frames
    /// of a stream in the server); false: one frame of a stream at a time, as unary calls.
    pub pipeline_streams: bool,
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
            pipeline_streams: true,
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

/// Why a frame was answered without being processed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SkipReason {
    /// Already older than `server.max_frame_age_ms` when it arrived (its capture time says so).
    ArrivedStale,
    /// Its age passed `server.max_frame_age_ms` while it waited for a worker.
    QueueWait,
}

impl SkipReason {
    /// The name in the response's `skipped` field and the metric's `reason` label.
    pub fn as_str(&self) -> &'static str {
        match self {
            SkipReason::ArrivedStale => "arrived_stale",
            SkipReason::QueueWait => "queue_wait",
        }
    }
}

/// A skipped frame: why, and how old it was when the server received it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Skip {
    pub reason: SkipReason,
    /// The frame's age on arrival (capture time to receive time; 0 without a capture time).
    pub age_on_arrival: Duration,
}

/// The age of a frame when the server received it: `received − capture` on the wall clock; a
/// capture time ahead of the server's clock (the sender's clock runs fast) counts as captured on
/// arrival, never as a negative age. `capture_unix_ns` 0 (not given) is age 0.
pub fn age_on_arrival(capture_unix_ns: u64, received: SystemTime) -> Duration {
    if capture_unix_ns == 0 {
        return Duration::ZERO;
    }
    let captured = SystemTime::UNIX_EPOCH + Duration::from_nanos(capture_unix_ns);
    received.duration_since(captured).unwrap_or(Duration::ZERO)
}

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
    /// A pipelined stream's frame whose depth was computed ahead (decoded, validated).
    prepared: Option<(Frame, Depth)>,
    mode: Mode,
    deadline: Option<Instant>,
    reply: oneshot::Sender<Result<DetectOutput, ServeError>>,
    /// QUEUED → TAKEN (a worker starts it) or QUEUED → ABANDONED (its age limit passed first):
    /// whichever side swaps first decides, so a frame is never both skipped and processed.
    state: Arc<AtomicU8>,
    /// Stream frames with `server.max_frame_age_ms`: the instant the frame becomes too old.
    too_old_at: Option<Instant>,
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
    /// Streams with `server.max_frame_age_ms`: the instant the frame becomes too old.
    too_old_at: Option<Instant>,
    arrival_age: Duration,
}

/// The outcome of admission: answered at once (skipped on arrival; boxed, as it is rare and
/// large), or to be run.
pub(crate) enum Admitted {
    Answered(Box<DetectOutput>),
    Go(Ticket),
}

/// A stream frame for a depth thread: decode, validate, depth ([`Pipeline::depth_step`]).
struct DepthJob {
    input: DetectInput,
    ticket: Ticket,
    reply: oneshot::Sender<DepthReply>,
}

/// What a depth thread made of a stream frame.
pub(crate) enum DepthReply {
    /// Decoded and validated, with its depth: ready for detection ([`Service::run_ticket`]).
    Ready {
        input: DetectInput,
        ticket: Ticket,
        frame: Frame,
        depth: Depth,
    },
    /// Too old by the time a depth thread took it (`queue_wait`).
    Skipped(DetectOutput),
    /// Refused (a bad image) or failed.
    Failed(ServeError),
}

/// The running core: workers, queue, readiness, metrics.
pub struct Service {
    cfg: ServerConfig,
    jobs: mpsc::Sender<Job>,
    /// Pipelined streams' next frames for the depth threads (`server.pipeline_streams`).
    depth_jobs: Option<mpsc::Sender<DepthJob>>,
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
        pipeline: &PipelineSettings,
        metrics: Arc<Metrics>,
        learners: Arc<Learners>,
    ) -> Result<(Arc<Service>, Loading), ServeError> {
        let default_mode: Mode = pipeline.pipeline.mode.parse().map_err(ServeError::Invalid)?;
        let workers = cfg.workers.max(1);
        let (tx, rx) = mpsc::channel::<Job>(cfg.queue_depth.max(1));
        let rx = Arc::new(Mutex::new(rx));
        // Pipelined streams: one depth thread beside each worker, sharing its pipeline.
        let (depth_tx, depth_rx) = if cfg.pipeline_streams {
            let (tx, rx) = mpsc::channel::<DepthJob>(cfg.queue_depth.max(1));
            (Some(tx), Some(Arc::new(Mutex::new(rx))))
        } else {
            (None, None)
        };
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
        });
        for i in 0..workers {
            let (rx, load_tx, settings, shared) = (rx.clone(), load_tx.clone(), pipeline.clone(), shared.clone());
            let depth_rx = depth_rx.clone();
            std::thread::Builder::new()
                .name(format!("farsight-worker-{i}"))
                .spawn(move || worker(i, settings, rx, depth_rx, load_tx, shared))
                .map_err(|e| ServeError::Internal(format!("cannot start worker: {e}")))?;
        }
        let svc = Arc::new(Service {
            cfg: cfg.clone(),
            jobs: tx,
            depth_jobs: depth_tx,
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

    /// The learner state of a camera that has sent frames.
    pub fn learner_state(&self, camera: &str) -> Result<crate::learner::CameraLearner, ServeError> {
        self.check_camera(camera)?;
        self.learners
            .get(camera)
            .ok_or_else(|| ServeError::NotFound(format!("camera_id: no learner state for {camera:?} (no adaptive frames yet)")))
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
            vec![self.learner_state(camera)?]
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
        self.run_ticket(input, ticket, deadline, None).await
    }

    /// Whether stream frames may run ahead (`server.pipeline_streams`).
    pub(crate) fn pipelines_streams(&self) -> bool {
        self.depth_jobs.is_some()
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
                Some(received.at + (max - arrival_age))
            }
            _ => None,
        };
        Ok(Admitted::Go(Ticket {
            mode,
            admission,
            too_old_at,
            arrival_age,
        }))
    }

    /// Queues an admitted request for a worker and waits for its answer. A stream frame whose age
    /// limit passes before a worker takes it is answered as skipped (`queue_wait`); one whose
    /// depth was computed ahead (`prepared`, [`Service::depth_ahead`]) has been started and is
    /// always finished.
    pub(crate) async fn run_ticket(
        &self,
        input: DetectInput,
        ticket: Ticket,
        deadline: Option<Instant>,
        prepared: Option<(Frame, Depth)>,
    ) -> Result<DetectOutput, ServeError> {
        let Ticket {
            mode,
            admission,
            too_old_at,
            arrival_age,
        } = ticket;
        let too_old_at = too_old_at.filter(|_| prepared.is_none());
        let ids = (input.camera_id.clone(), input.frame_id.clone());
        let queue_wait = || skip(&self.metrics, &ids.0, &ids.1, mode, SkipReason::QueueWait, arrival_age);
        let (reply, rx) = oneshot::channel();
        let state = Arc::new(AtomicU8::new(QUEUED));
        let job = Job {
            input,
            prepared,
            mode,
            deadline,
            reply,
            state: state.clone(),
            too_old_at,
            arrival_age,
        };
        let unavailable = || ServeError::Unavailable("workers stopped".into());
        match (admission, too_old_at) {
            (Admission::TryNow, _) => self.jobs.try_send(job).map_err(|e| match e {
                mpsc::error::TrySendError::Full(_) => ServeError::Overloaded(self.cfg.queue_depth),
                mpsc::error::TrySendError::Closed(_) => unavailable(),
            })?,
            // Waiting for a queue slot counts towards the age too; a skipped frame never enters.
            (Admission::Wait, Some(limit)) => match tokio::time::timeout_at(limit.into(), self.jobs.send(job)).await {
                Err(_) => return Ok(queue_wait()),
                Ok(sent) => sent.map_err(|_| unavailable())?,
            },
            (Admission::Wait, None) => self.jobs.send(job).await.map_err(|_| unavailable())?,
        }
        self.metrics.queue_depth.inc();
        let mut rx = std::pin::pin!(async {
            rx.await
                .map_err(|_| ServeError::Internal("the worker dropped the request".into()))?
        });
        if let Some(limit) = too_old_at {
            tokio::select! {
                r = &mut rx => return r,
                _ = tokio::time::sleep_until(limit.into()) => {
                    // Too old now, unless a worker has already started it (then it is answered)
                    // or found it too old itself (then the worker's answer is the skip).
                    if state.compare_exchange(QUEUED, ABANDONED, Ordering::SeqCst, Ordering::SeqCst).is_ok() {
                        return Ok(queue_wait());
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

    /// The first step of an admitted stream frame on a depth thread: decoding, validation and
    /// depth, while the stream's previous frame is in detection. Too old (by its ticket) before
    /// a depth thread takes it: skipped (`queue_wait`). Without depth threads
    /// (`server.pipeline_streams` off): refused as internal (the caller checks first).
    pub(crate) async fn depth_ahead(&self, input: DetectInput, ticket: Ticket) -> DepthReply {
        let Some(jobs) = &self.depth_jobs else {
            return DepthReply::Failed(ServeError::Internal("no depth threads (server.pipeline_streams is off)".into()));
        };
        let (mode, arrival_age, too_old_at) = (ticket.mode, ticket.arrival_age, ticket.too_old_at);
        let ids = (input.camera_id.clone(), input.frame_id.clone());
        let (reply, rx) = oneshot::channel();
        let job = DepthJob { input, ticket, reply };
        let sent = match too_old_at {
            Some(limit) => match tokio::time::timeout_at(limit.into(), jobs.send(job)).await {
                Err(_) => {
                    return DepthReply::Skipped(skip(&self.metrics, &ids.0, &ids.1, mode, SkipReason::QueueWait, arrival_age));
                }
                Ok(sent) => sent,
            },
            None => jobs.send(job).await,
        };
        if sent.is_err() {
            return DepthReply::Failed(ServeError::Unavailable("depth threads stopped".into()));
        }
        rx.await
            .unwrap_or_else(|_| DepthReply::Failed(ServeError::Internal("the depth thread dropped the request".into())))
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
        },
        depth_png: None,
        skipped: Some(Skip { reason, age_on_arrival }),
        activation_ratio: None,
        tracks_reset: None,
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
    depth_rx: Option<Arc<Mutex<mpsc::Receiver<DepthJob>>>>,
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
    if let Some(depth_rx) = depth_rx {
        // The depth step needs no ONNX session: the depth thread shares this worker's pipeline.
        let (p, m) = (pipeline.clone(), shared.metrics.clone());
        if let Err(e) = std::thread::Builder::new()
            .name(format!("farsight-depth-{index}"))
            .spawn(move || depth_thread(index, &p, &depth_rx, &m, max_dim))
        {
            let _ = load_tx.send(Err(format!("cannot start depth thread: {e}")));
            return;
        }
    }
    tracing::info!(worker = index, "pipeline loaded");
    let _ = load_tx.send(Ok(()));
    loop {
        let job = {
            let mut guard = rx.lock().unwrap_or_else(|p| p.into_inner());
            guard.blocking_recv()
        };
        let Some(mut job) = job else { return };
        metrics.queue_depth.dec();
        if job.reply.is_closed() {
            continue; // the caller left (deadline or disconnect): drop the work
        }
        // server.max_frame_age_ms: never start a frame that is too old (the caller's timer may
        // be late on a busy machine); whoever swaps the state first answers.
        if job.too_old_at.is_some_and(|t| Instant::now() >= t) {
            if job
                .state
                .compare_exchange(QUEUED, ABANDONED, Ordering::SeqCst, Ordering::SeqCst)
                .is_ok()
            {
                let input = &job.input;
                let out = skip(
                    metrics,
                    &input.camera_id,
                    &input.frame_id,
                    job.mode,
                    SkipReason::QueueWait,
                    job.arrival_age,
                );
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
        // Every line logged while this frame is worked on carries its ids (`log.format = "json"`: span fields).
        let _frame = frame_span(index, &job).entered();
        let prepared = job.prepared.take();
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            let out = run_job(&pipeline, &job, prepared, max_dim, &shared)?;
            let observer = shared.observer.read().unwrap_or_else(|p| p.into_inner()).clone();
            if let Some(o) = observer {
                let learner = (job.mode == Mode::Adaptive)
                    .then(|| shared.learners.get(&job.input.camera_id))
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

/// A depth thread (`server.pipeline_streams`): the first step of pipelined stream frames
/// (decoding, validation, depth) beside its worker, which meanwhile runs the detection of the
/// streams' previous frames. A frame too old when taken is answered as skipped.
fn depth_thread(index: usize, pipeline: &Pipeline, rx: &Mutex<mpsc::Receiver<DepthJob>>, metrics: &Metrics, max_dim: u32) {
    loop {
        let job = {
            let mut guard = rx.lock().unwrap_or_else(|p| p.into_inner());
            guard.blocking_recv()
        };
        let Some(job) = job else { return };
        if job.reply.is_closed() {
            continue; // the stream is gone
        }
        let DepthJob { input, ticket, reply } = job;
        if ticket.too_old_at.is_some_and(|t| Instant::now() >= t) {
            let out = skip(
                metrics,
                &input.camera_id,
                &input.frame_id,
                ticket.mode,
                SkipReason::QueueWait,
                ticket.arrival_age,
            );
            let _ = reply.send(DepthReply::Skipped(out));
            continue;
        }
        let span = tracing::info_span!("depth", camera_id = %input.camera_id, frame_id = %input.frame_id, worker = index);
        let _span = span.entered();
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            let frame = prepare_for(pipeline, &input, max_dim)?;
            let depth = pipeline.depth_step(&frame)?;
            Ok::<_, ServeError>((frame, depth))
        }));
        let answer = match outcome {
            Ok(Ok((frame, depth))) => DepthReply::Ready {
                input,
                ticket,
                frame,
                depth,
            },
            Ok(Err(e)) => {
                tracing::debug!(error = %e, "frame refused before detection");
                DepthReply::Failed(e)
            }
            Err(p) => {
                let msg = panic_message(p.as_ref());
                tracing::error!(worker = index, panic = %msg, "depth step panicked on a request");
                DepthReply::Failed(ServeError::Internal("the pipeline failed on this request".into()))
            }
        };
        let _ = reply.send(answer);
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
    let left = decode_image(
        "left",
        input.left.as_ref().ok_or_else(|| ServeError::Invalid("left: missing".into()))?,
        max_dim,
    )?;
    let frame_input = match (&input.right, &input.depth) {
        (Some(r), None) => {
            let right = decode_image("right", r, max_dim)?;
            FrameInput::Stereo { left, right }
        }
        (None, Some(d)) => {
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
    Ok(Frame {
        frame_id: input.frame_id.clone(),
        camera_id: input.camera_id.clone(),
        input: frame_input,
        calibration,
    })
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

/// A worker's part of a request: the frame (decoded here, or `prepared` with its depth by a
/// depth thread), the pipeline, the class filter, metrics, the optional depth map.
fn run_job(
    pipeline: &Pipeline,
    job: &Job,
    prepared: Option<(Frame, Depth)>,
    max_dim: u32,
    shared: &Shared,
) -> Result<DetectOutput, ServeError> {
    let metrics = &shared.metrics;
    let ahead = prepared.is_some();
    let (frame, depth) = match prepared {
        Some((frame, depth)) => (frame, Some(depth)),
        None => (prepare_for(pipeline, &job.input, max_dim)?, None),
    };
    let input = &job.input;
    let mut activation_ratio = None;
    let mut result = if job.mode == Mode::Adaptive {
        let (r, flush) = shared.learners.run_adaptive_given(pipeline, &frame, &input.camera_id, depth)?;
        if flush {
            shared.flush.notify_one();
        }
        if r.decision.is_some() {
            let learner = shared.learners.get(&input.camera_id);
            activation_ratio = learner.as_ref().map(|l| l.activation_ratio());
            metrics.observe_decision(&input.camera_id, &r, learner.as_ref());
        }
        r
    } else if let Some(tracks) = &input.tracks {
        // A stream: the far pass may follow its tracks (`pipeline.track_crops`).
        let left = frame.left();
        let (predicted, frame_index) = tracks.expect(&input.camera_id, input.track_time_s(), left.cols(), left.rows());
        let state = StreamContext {
            predicted: &predicted,
            frame_index,
        };
        pipeline.run_on_stream(&frame, job.mode, state, depth)?
    } else {
        pipeline.run_given(&frame, job.mode, depth)?
    };
    // Every detection joins the tracks (a stream's frames come here one after the other, in
    // order: `serve::stream`), then the request's filters choose what it sees.
    let tracks_reset = match &input.tracks {
        Some(tracks) => {
            let left = frame.left();
            let geometry = FrameGeometry {
                width: left.cols(),
                height: left.rows(),
                focal_baseline: frame.calibration.focal_baseline(),
            };
            let update = tracks
                .update(&input.camera_id, &mut result.detections, input.track_time_s(), geometry)
                .map_err(|e| match e {
                    TracksError::Cameras(_) => ServeError::Limit(e.to_string()),
                    TracksError::Track(t) => ServeError::Invalid(t.to_string()),
                })?;
            if let Some(r) = update.reset {
                tracing::warn!(reason = r.as_str(), "the camera's tracks were reset before this frame");
            }
            update.reset
        }
        None => None,
    };
    if ahead {
        metrics.depth_ahead_total.inc();
    }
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
    Ok(DetectOutput {
        camera_id: input.camera_id.clone(),
        result,
        depth_png,
        skipped: None,
        activation_ratio,
        tracks_reset,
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
