//! `farsight load`: a bounded load generator for a running sidecar. N concurrent loops, each on
//! its own connection with at most one frame in flight — `DetectStream` streams (which wait for
//! a worker slot) and/or unary `Detect` loops (refused with RESOURCE_EXHAUSTED when the queue is
//! full, then retried after a short back-off, as a well-behaved client does) — for S seconds.
//! Every frame carries its capture time (now, when it is sent). It counts answers per status
//! code, counts the frames the server answered as skipped (`server.max_frame_age_ms`) by reason,
//! measures client-side latency of the served frames apart from the skipped ones, and samples the
//! server's memory from `/proc/<pid>/status` when it knows the server's pid.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::Serialize;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

use crate::commands::args::{self, ArgsError, InputArgs, TlsArgs};
use crate::config::Config;
use crate::eval::kitti::{KittiDir, KittiError, KittiSource};
use crate::eval::replay::{self, ReplayError};
use crate::proto::v1 as pb;
use pb::perception_client::PerceptionClient;

/// Which RPC the loops use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rpc {
    /// `DetectStream`: one stream per loop, one frame in flight.
    Stream,
    /// `Detect` in a loop.
    Unary,
    /// Half the loops stream, half call `Detect`.
    Mixed,
}

impl std::str::FromStr for Rpc {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "stream" => Ok(Rpc::Stream),
            "unary" => Ok(Rpc::Unary),
            "mixed" => Ok(Rpc::Mixed),
            other => Err(format!("--rpc: unknown value {other:?} (stream, unary, mixed)")),
        }
    }
}

impl Rpc {
    pub fn as_str(&self) -> &'static str {
        match self {
            Rpc::Stream => "stream",
            Rpc::Unary => "unary",
            Rpc::Mixed => "mixed",
        }
    }
}

/// Most loops and seconds one run may ask for (the generator itself stays bounded).
pub const MAX_STREAMS: usize = 256;
pub const MAX_SECONDS: f64 = 3600.0;

/// What to run.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// gRPC address, `http://HOST:PORT` or `https://HOST:PORT`.
    pub server: String,
    /// TLS files for an `https://` server.
    pub tls: crate::serve::client::ClientTls,
    /// Concurrent loops (connections).
    pub streams: usize,
    pub duration: Duration,
    pub rpc: Rpc,
    /// The frames every loop sends in turn (their camera id gets the loop's index appended).
    pub requests: Vec<pb::DetectRequest>,
    /// A frame unanswered for this long is counted as `HUNG` and its loop starts over.
    pub frame_timeout: Duration,
    /// Pause after a RESOURCE_EXHAUSTED answer before the loop sends again.
    pub backoff: Duration,
    /// The server's process id, for its memory figures.
    pub pid: Option<u32>,
    /// Stream loops: 0 = each frame sent once the one before it is answered (closed loop);
    /// otherwise each loop sends this many frames per second like a camera, whatever the
    /// answers do (open loop; a frame the transport cannot take at once is dropped, as a
    /// camera driver drops it), and reads the answers as they come.
    pub fps: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Connect(#[from] crate::serve::client::ClientError),
    #[error("synthetic frame: {0}")]
    Synthetic(String),
    #[error(transparent)]
    Args(#[from] ArgsError),
    #[error("--kitti: {0}")]
    KittiDir(#[source] KittiError),
    #[error(transparent)]
    Kitti(#[from] KittiError),
    #[error(transparent)]
    Replay(#[from] ReplayError),
    /// Starting or stopping the `--spawn` server (`what` says which step).
    #[error("{what}: {source}")]
    Spawn { what: &'static str, source: std::io::Error },
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// The `--spawn` server misbehaved, or the run got answers it must not get.
    #[error("{0}")]
    Failed(String),
}

/// Latency percentiles, milliseconds.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct Latency {
    pub count: usize,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
    pub mean: f64,
}

impl Latency {
    /// Nearest-rank percentiles of `v` (milliseconds).
    pub fn of(v: &[f64]) -> Latency {
        if v.is_empty() {
            return Latency::default();
        }
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        let q = |p: f64| s[((p * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1];
        Latency {
            count: s.len(),
            p50: q(0.50),
            p90: q(0.90),
            p99: q(0.99),
            max: s[s.len() - 1],
            mean: s.iter().sum::<f64>() / s.len() as f64,
        }
    }
}

/// What a run measured.
#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    pub server: String,
    pub streams: usize,
    pub rpc: String,
    pub seconds: f64,
    /// Answers per status code name (`OK` for a served frame, `RESOURCE_EXHAUSTED`, …;
    /// `SKIPPED` for a frame answered without processing, `HUNG` for a frame never answered
    /// within the frame timeout, `STREAM_ENDED` for a stream the server closed early).
    pub codes: BTreeMap<String, u64>,
    pub requests: u64,
    pub ok_frames_per_s: f64,
    /// Latency of the served (OK, not skipped) frames, client side, queueing included.
    pub ok_latency_ms: Latency,
    /// The server's pipeline time of the served frames (`timings.total_ms`: one frame's time).
    pub ok_pipeline_ms: Latency,
    /// Frames answered as skipped, by reason (`arrived_stale`, `queue_wait`, `superseded`,
    /// `no_time`).
    pub skipped: BTreeMap<String, u64>,
    /// Skipped frames answered with their tracks' forecast.
    pub forecast: u64,
    /// Served frames whose camera's tracks were reset before them, by reason (`time_gap`, …): a
    /// stream that skips frames under load keeps its tracks, so this stays 0.
    pub tracks_reset: BTreeMap<String, u64>,
    /// How long a skipped frame took to be answered (about `server.max_frame_age_ms`).
    pub skipped_latency_ms: Latency,
    /// Latency of the RESOURCE_EXHAUSTED answers (how fast a refusal comes).
    pub rejected_latency_ms: Latency,
    /// Server resident memory at the start, the largest sample during the run (every 250 ms),
    /// and the kernel's high-water mark (VmHWM, the process's peak since it started), KiB.
    pub server_rss_start_kib: Option<u64>,
    pub server_rss_max_sampled_kib: Option<u64>,
    pub server_peak_rss_kib: Option<u64>,
    /// Resident memory at ten even points of the run, MiB (a plateau means bounded).
    pub server_rss_timeline_mib: Vec<u64>,
    /// The first few messages of answers that were neither OK nor RESOURCE_EXHAUSTED.
    pub unexpected: Vec<String>,
}

impl LoadReport {
    /// Codes other than OK, SKIPPED and RESOURCE_EXHAUSTED (the only ones the design allows
    /// under load).
    pub fn unexpected_codes(&self) -> Vec<(&str, u64)> {
        self.codes
            .iter()
            .filter(|(c, _)| !matches!(c.as_str(), "OK" | "SKIPPED" | "RESOURCE_EXHAUSTED"))
            .map(|(c, n)| (c.as_str(), *n))
            .collect()
    }

    /// A plain-text summary.
    pub fn table(&self) -> String {
        let mut out = format!(
            "load: {} {} loops for {:.1} s against {}\n",
            self.streams, self.rpc, self.seconds, self.server
        );
        for (code, n) in &self.codes {
            out.push_str(&format!("  {code:<20} {n:>8}\n"));
        }
        let l = &self.ok_latency_ms;
        out.push_str(&format!(
            "  served frames/s {:.2}; latency ms p50 {:.0} p90 {:.0} p99 {:.0} max {:.0} (n = {}; pipeline p50 {:.0} max {:.0})\n",
            self.ok_frames_per_s, l.p50, l.p90, l.p99, l.max, l.count, self.ok_pipeline_ms.p50, self.ok_pipeline_ms.max
        ));
        if !self.skipped.is_empty() {
            let why: Vec<String> = self.skipped.iter().map(|(r, n)| format!("{r} {n}")).collect();
            let k = &self.skipped_latency_ms;
            out.push_str(&format!(
                "  skipped {} ({}), answered in ms p50 {:.0} p99 {:.0}\n",
                k.count,
                why.join(", "),
                k.p50,
                k.p99
            ));
        }
        if self.forecast > 0 {
            out.push_str(&format!(
                "  skipped frames answered with their tracks' forecast: {}\n",
                self.forecast
            ));
        }
        if !self.tracks_reset.is_empty() {
            let why: Vec<String> = self.tracks_reset.iter().map(|(r, n)| format!("{r} {n}")).collect();
            out.push_str(&format!("  served frames whose tracks were reset: {}\n", why.join(", ")));
        }
        if self.rejected_latency_ms.count > 0 {
            let r = &self.rejected_latency_ms;
            out.push_str(&format!("  refusals answered in ms p50 {:.1} p99 {:.1}\n", r.p50, r.p99));
        }
        let kib = |v: Option<u64>| v.map_or("?".to_string(), |k| format!("{:.0} MiB", k as f64 / 1024.0));
        out.push_str(&format!(
            "  server RSS start {}, max sampled {}, peak (VmHWM) {}\n",
            kib(self.server_rss_start_kib),
            kib(self.server_rss_max_sampled_kib),
            kib(self.server_peak_rss_kib)
        ));
        if !self.server_rss_timeline_mib.is_empty() {
            let t: Vec<String> = self.server_rss_timeline_mib.iter().map(u64::to_string).collect();
            out.push_str(&format!("  server RSS over the run, MiB: {}\n", t.join(" ")));
        }
        out
    }
}

/// A `/proc/<pid>/status` field in KiB (`VmRSS`, `VmHWM`).
pub fn proc_status_kib(pid: u32, field: &str) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    text.lines()
        .find_map(|l| l.strip_prefix(field)?.strip_prefix(':'))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
}

fn code_name(c: tonic::Code) -> String {
    format!("{c:?}")
        .chars()
        .enumerate()
        .flat_map(|(i, ch)| {
            let sep = (i > 0 && ch.is_uppercase()).then_some('_');
            sep.into_iter().chain(std::iter::once(ch.to_ascii_uppercase()))
        })
        .collect()
}

/// One answer: status code name (`SKIPPED` with its reason) and latency; the server's pipeline
/// time of a served frame.
struct Sample {
    code: String,
    ms: f64,
    skipped: Option<String>,
    pipeline_ms: Option<f64>,
    forecast: bool,
    tracks_reset: Option<String>,
}

impl Sample {
    fn code(code: impl Into<String>, ms: f64) -> Sample {
        Sample {
            code: code.into(),
            ms,
            skipped: None,
            pipeline_ms: None,
            forecast: false,
            tracks_reset: None,
        }
    }

    fn answer(r: &pb::DetectResponse, ms: f64) -> Sample {
        if r.skipped.is_empty() {
            Sample {
                pipeline_ms: r.timings.map(|t| t.total_ms),
                tracks_reset: (!r.tracks_reset.is_empty()).then(|| r.tracks_reset.clone()),
                ..Sample::code("OK", ms)
            }
        } else {
            Sample {
                skipped: Some(r.skipped.clone()),
                forecast: r.forecast,
                ..Sample::code("SKIPPED", ms)
            }
        }
    }
}

/// Now on the wall clock, nanoseconds since the Unix epoch (a frame's capture time).
fn unix_ns_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

struct Loop {
    index: usize,
    stream: bool,
    opts: LoadOptions,
    until: Instant,
}

impl Loop {
    fn request(&self, n: u64) -> pb::DetectRequest {
        let all = &self.opts.requests;
        let mut r = all[(n as usize + self.index) % all.len()].clone();
        r.camera_id = format!("{}-{}", r.camera_id, self.index);
        r.frame_id = format!("load-{}-{n}", self.index);
        r.capture_time_unix_ns = unix_ns_now();
        r
    }

    /// One camera-paced stream (`fps` > 0): frames sent at the rate until the end, answers read
    /// as they come, each timed from its own sending.
    async fn run_paced(
        &self,
        client: &mut PerceptionClient<tonic::transport::Channel>,
        samples: &mut Vec<Sample>,
        unexpected: &mut Vec<String>,
    ) {
        let (tx, rx) = mpsc::channel::<pb::DetectRequest>(1);
        let mut inbound = match client.detect_stream(ReceiverStream::new(rx)).await {
            Ok(r) => r.into_inner(),
            Err(s) => {
                unexpected.push(format!("{:?}: {}", s.code(), s.message()));
                samples.push(Sample::code(code_name(s.code()), 0.0));
                tokio::time::sleep(self.opts.backoff).await;
                return;
            }
        };
        let sent: Arc<Mutex<HashMap<String, Instant>>> = Arc::default();
        let sender = {
            let (sent, until) = (sent.clone(), self.until);
            let period = Duration::from_secs_f64(1.0 / self.opts.fps);
            let frames: Vec<pb::DetectRequest> = (0..self.opts.requests.len().max(1) as u64).map(|n| self.request(n)).collect();
            let index = self.index;
            tokio::spawn(async move {
                let mut tick = tokio::time::interval(period);
                tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
                let mut n = 0u64;
                while Instant::now() < until {
                    tick.tick().await;
                    n += 1;
                    let mut r = frames[(n as usize) % frames.len()].clone();
                    r.frame_id = format!("load-{index}-{n}");
                    r.capture_time_unix_ns = unix_ns_now();
                    let id = r.frame_id.clone();
                    sent.lock().unwrap_or_else(|p| p.into_inner()).insert(id.clone(), Instant::now());
                    match tx.try_send(r) {
                        Ok(()) => {}
                        Err(mpsc::error::TrySendError::Full(_)) => {
                            sent.lock().unwrap_or_else(|p| p.into_inner()).remove(&id);
                        }
                        Err(mpsc::error::TrySendError::Closed(_)) => break,
                    }
                }
            })
        };
        loop {
            match tokio::time::timeout(self.opts.frame_timeout, inbound.message()).await {
                Ok(Ok(Some(r))) => {
                    let t = sent.lock().unwrap_or_else(|p| p.into_inner()).remove(&r.frame_id);
                    samples.push(Sample::answer(&r, t.map_or(0.0, ms)));
                }
                Ok(Ok(None)) => break,
                Ok(Err(s)) => {
                    if !matches!(s.code(), tonic::Code::ResourceExhausted) && unexpected.len() < 8 {
                        unexpected.push(format!("{:?}: {}", s.code(), s.message()));
                    }
                    samples.push(Sample::code(code_name(s.code()), 0.0));
                    break;
                }
                Err(_) => {
                    samples.push(Sample::code("HUNG", 0.0));
                    break;
                }
            }
        }
        sender.abort();
    }

    async fn run(self, mut client: PerceptionClient<tonic::transport::Channel>) -> (Vec<Sample>, Vec<String>) {
        let mut samples = Vec::new();
        let mut unexpected = Vec::new();
        let note = |s: &tonic::Status, unexpected: &mut Vec<String>| {
            if !matches!(s.code(), tonic::Code::ResourceExhausted) && unexpected.len() < 8 {
                unexpected.push(format!("{:?}: {}", s.code(), s.message()));
            }
        };
        let mut n = 0u64;
        while Instant::now() < self.until {
            if self.stream && self.opts.fps > 0.0 {
                self.run_paced(&mut client, &mut samples, &mut unexpected).await;
            } else if self.stream {
                let (tx, rx) = mpsc::channel(1);
                let mut inbound = match client.detect_stream(ReceiverStream::new(rx)).await {
                    Ok(r) => r.into_inner(),
                    Err(s) => {
                        note(&s, &mut unexpected);
                        samples.push(Sample::code(code_name(s.code()), 0.0));
                        tokio::time::sleep(self.opts.backoff).await;
                        continue;
                    }
                };
                while Instant::now() < self.until {
                    n += 1;
                    let t = Instant::now();
                    if tx.send(self.request(n)).await.is_err() {
                        break;
                    }
                    match tokio::time::timeout(self.opts.frame_timeout, inbound.message()).await {
                        Ok(Ok(Some(r))) => samples.push(Sample::answer(&r, ms(t))),
                        Ok(Ok(None)) => {
                            samples.push(Sample::code("STREAM_ENDED", ms(t)));
                            break;
                        }
                        Ok(Err(s)) => {
                            note(&s, &mut unexpected);
                            samples.push(Sample::code(code_name(s.code()), ms(t)));
                            if s.code() == tonic::Code::ResourceExhausted {
                                tokio::time::sleep(self.opts.backoff).await;
                            }
                            break;
                        }
                        Err(_) => {
                            samples.push(Sample::code("HUNG", ms(t)));
                            break;
                        }
                    }
                }
                drop(tx);
            } else {
                n += 1;
                let t = Instant::now();
                match tokio::time::timeout(self.opts.frame_timeout, client.detect(self.request(n))).await {
                    Ok(Ok(r)) => samples.push(Sample::answer(r.get_ref(), ms(t))),
                    Ok(Err(s)) => {
                        note(&s, &mut unexpected);
                        samples.push(Sample::code(code_name(s.code()), ms(t)));
                        if s.code() == tonic::Code::ResourceExhausted {
                            tokio::time::sleep(self.opts.backoff).await;
                        }
                    }
                    Err(_) => samples.push(Sample::code("HUNG", ms(t))),
                }
            }
        }
        (samples, unexpected)
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1000.0
}

/// Runs the load and reports. Every loop opens its own connection first; a server that cannot
/// be reached is an error before any load is sent.
pub async fn run(opts: &LoadOptions) -> Result<LoadReport, LoadError> {
    if opts.streams == 0 || opts.streams > MAX_STREAMS {
        return Err(LoadError::Invalid(format!(
            "--streams: {} is not within 1..={MAX_STREAMS}",
            opts.streams
        )));
    }
    if opts.requests.is_empty() {
        return Err(LoadError::Invalid("no frames to send".into()));
    }
    let secs = opts.duration.as_secs_f64();
    if !(secs > 0.0 && secs <= MAX_SECONDS) {
        return Err(LoadError::Invalid(format!("--seconds: {secs} is not within (0, {MAX_SECONDS}]")));
    }
    let mut clients = Vec::with_capacity(opts.streams);
    for _ in 0..opts.streams {
        clients.push(crate::serve::client::perception(&opts.server, &opts.tls).await?);
    }
    let rss_start = opts.pid.and_then(|p| proc_status_kib(p, "VmRSS"));
    let (stop_tx, mut stop_rx) = tokio::sync::watch::channel(false);
    let sampler = opts.pid.map(|pid| {
        tokio::spawn(async move {
            let mut samples = Vec::new();
            loop {
                if let Some(k) = proc_status_kib(pid, "VmRSS") {
                    samples.push(k);
                }
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_millis(250)) => {}
                    _ = stop_rx.wait_for(|s| *s) => return samples,
                }
            }
        })
    });
    let start = Instant::now();
    let until = start + opts.duration;
    let mut set = tokio::task::JoinSet::new();
    for (index, client) in clients.into_iter().enumerate() {
        let stream = match opts.rpc {
            Rpc::Stream => true,
            Rpc::Unary => false,
            Rpc::Mixed => index % 2 == 0,
        };
        let l = Loop {
            index,
            stream,
            opts: opts.clone(),
            until,
        };
        set.spawn(l.run(client));
    }
    let mut samples: Vec<Sample> = Vec::new();
    let mut unexpected = Vec::new();
    while let Some(r) = set.join_next().await {
        match r {
            Ok((s, u)) => {
                samples.extend(s);
                unexpected.extend(u);
            }
            Err(e) => unexpected.push(format!("load loop failed: {e}")),
        }
    }
    let elapsed = start.elapsed().as_secs_f64();
    let _ = stop_tx.send(true);
    let rss = match sampler {
        Some(h) => h.await.unwrap_or_default(),
        None => Vec::new(),
    };
    let timeline = if rss.is_empty() {
        Vec::new()
    } else {
        (1..=10).map(|i| rss[(i * rss.len() / 10).clamp(1, rss.len()) - 1] / 1024).collect()
    };
    let mut codes = BTreeMap::new();
    let mut skipped = BTreeMap::new();
    let mut tracks_reset = BTreeMap::new();
    for s in &samples {
        *codes.entry(s.code.clone()).or_insert(0u64) += 1;
        if let Some(r) = &s.skipped {
            *skipped.entry(r.clone()).or_insert(0u64) += 1;
        }
        if let Some(r) = &s.tracks_reset {
            *tracks_reset.entry(r.clone()).or_insert(0u64) += 1;
        }
    }
    let forecast = samples.iter().filter(|s| s.forecast).count() as u64;
    let lat = |code: &str| samples.iter().filter(|s| s.code == code).map(|s| s.ms).collect::<Vec<_>>();
    let ok = lat("OK");
    let pipeline: Vec<f64> = samples.iter().filter_map(|s| s.pipeline_ms).collect();
    unexpected.truncate(16);
    Ok(LoadReport {
        server: opts.server.clone(),
        streams: opts.streams,
        rpc: opts.rpc.as_str().to_string(),
        seconds: elapsed,
        requests: samples.len() as u64,
        ok_frames_per_s: ok.len() as f64 / elapsed.max(1e-9),
        ok_latency_ms: Latency::of(&ok),
        ok_pipeline_ms: Latency::of(&pipeline),
        skipped,
        forecast,
        tracks_reset,
        skipped_latency_ms: Latency::of(&lat("SKIPPED")),
        rejected_latency_ms: Latency::of(&lat("RESOURCE_EXHAUSTED")),
        codes,
        server_rss_start_kib: rss_start,
        server_rss_max_sampled_kib: rss.iter().copied().max(),
        server_rss_timeline_mib: timeline,
        // The kernel's RSS counters are per CPU and folded in lazily: a VmRSS sample may pass
        // the VmHWM read after it by a page (seen in CI). The peak is at least what was seen.
        server_peak_rss_kib: opts
            .pid
            .and_then(|p| proc_status_kib(p, "VmHWM"))
            .map(|hwm| rss.iter().copied().fold(hwm, u64::max)),
        unexpected,
    })
}

/// A synthetic stereo frame: a random texture and the same texture shifted by 8 pixels (so SGBM
/// finds a disparity), as PNGs, with a plausible calibration.
pub fn synthetic_request(width: u32, height: u32, camera_id: &str, mode: &str) -> Result<pb::DetectRequest, LoadError> {
    use opencv::core::{Vector, VectorToVec};
    use opencv::imgcodecs;
    let bad = |e: opencv::Error| LoadError::Synthetic(e.to_string());
    if !(crate::frame::MIN_DIM as u32..=4096).contains(&width) || !(crate::frame::MIN_DIM as u32..=4096).contains(&height) {
        return Err(LoadError::Synthetic(format!(
            "--synthetic: {width}x{height} is not within 16..=4096"
        )));
    }
    let (w, h) = (width as usize, height as usize);
    let mut seed = 0x2545_F491_4F6C_DD1Du64;
    let mut texture = vec![0u8; (w + 8) * h];
    for v in texture.iter_mut() {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        *v = (seed >> 56) as u8;
    }
    let view = |shift: usize| -> Vec<u8> {
        let mut out = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            for x in 0..w {
                let g = texture[y * (w + 8) + x + shift];
                out.extend_from_slice(&[g, g, g]);
            }
        }
        out
    };
    let png = |data: Vec<u8>| -> Result<Vec<u8>, LoadError> {
        let m = crate::image_io::raw_image("left", &data, width, height, 0, crate::image_io::PixelFormat::Bgr8, 4096)
            .map_err(|e| LoadError::Synthetic(e.to_string()))?;
        let mut buf = Vector::<u8>::new();
        imgcodecs::imencode(".png", &m, &mut buf, &Vector::new()).map_err(bad)?;
        Ok(buf.to_vec())
    };
    let image = |b: Vec<u8>| pb::Image {
        data: Some(pb::image::Data::Encoded(b)),
    };
    Ok(pb::DetectRequest {
        camera_id: camera_id.to_string(),
        frame_id: String::new(),
        left: Some(image(png(view(8))?)),
        right: Some(image(png(view(0))?)),
        depth: None,
        calibration: Some(pb::Calibration {
            fx: f64::from(width),
            fy: f64::from(width),
            cx: f64::from(width) / 2.0,
            cy: f64::from(height) / 2.0,
            baseline_m: 0.54,
            ..Default::default()
        }),
        options: Some(pb::DetectOptions {
            mode: mode.to_string(),
            ..Default::default()
        }),
        capture_time_unix_ns: 0,
        ..Default::default()
    })
}

// ---- the `farsight load` command ---------------------------------------------------------------

#[derive(Debug, Clone, clap::Args)]
pub struct LoadArgs {
    /// The sidecar's gRPC address (not with --spawn; https:// for TLS, with --tls-ca).
    #[arg(long, default_value = "http://127.0.0.1:50051", conflicts_with = "spawn")]
    pub server: String,
    #[command(flatten)]
    pub tls: TlsArgs,
    /// Start `farsight serve` on ephemeral loopback ports as a child, load it, then stop it with SIGTERM.
    #[arg(long)]
    pub spawn: bool,
    /// Learner database of the spawned server (default: a fresh file in the temporary directory).
    #[arg(long, requires = "spawn")]
    pub db: Option<PathBuf>,
    /// Process id of the server, for its memory (/proc/PID/status); the child with --spawn.
    #[arg(long, conflicts_with = "spawn")]
    pub pid: Option<u32>,
    /// Concurrent loops, each on its own connection with one frame in flight.
    #[arg(long, default_value_t = 8)]
    pub streams: usize,
    /// How long to send, seconds.
    #[arg(long, default_value_t = 60.0)]
    pub seconds: f64,
    /// stream (DetectStream: waits for a worker slot), unary (Detect: refused when the queue is full), mixed (half each).
    #[arg(long, default_value = "mixed")]
    pub rpc: String,
    /// Stream loops send this many frames per second each, like cameras, whatever the answers do
    /// (0 = each frame once the one before it is answered).
    #[arg(long, default_value_t = 0.0)]
    pub fps: f64,
    /// Without --kitti/--left: a synthetic random-texture stereo pair of this size (--kitti DIR without --frame sends every frame of DIR in turn).
    #[arg(long, default_value = "640x192")]
    pub synthetic: String,
    #[command(flatten)]
    pub input: InputArgs,
    /// Mode ("" = the server's default).
    #[arg(long, default_value = "")]
    pub mode: String,
    /// Camera id prefix (each loop appends its index).
    #[arg(long, default_value = "load")]
    pub camera_id: String,
    /// A frame unanswered for this long counts as HUNG, milliseconds.
    #[arg(long, default_value_t = 60_000)]
    pub frame_timeout_ms: u64,
    /// Pause after a RESOURCE_EXHAUSTED answer, milliseconds.
    #[arg(long, default_value_t = 20)]
    pub backoff_ms: u64,
    /// Write the report as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}
/// A `farsight serve` child on ephemeral loopback ports; SIGKILLed if dropped before [`Spawned::stop`].
struct Spawned {
    child: std::process::Child,
    grpc: String,
    /// Kept open: the server must never write into a closed pipe.
    _stdout: std::io::BufReader<std::process::ChildStdout>,
}

impl Spawned {
    fn start(config: Option<&std::path::Path>, db: &std::path::Path) -> Result<Spawned, LoadError> {
        use std::io::BufRead;
        let exe = std::env::current_exe().map_err(|source| LoadError::Spawn {
            what: "--spawn: cannot find this executable",
            source,
        })?;
        let mut cmd = std::process::Command::new(exe);
        if let Some(c) = config {
            cmd.arg("--config").arg(c);
        }
        cmd.args(["serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--db"])
            .arg(db)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped());
        let mut child = cmd.spawn().map_err(|source| LoadError::Spawn {
            what: "--spawn: cannot start farsight serve",
            source,
        })?;
        let mut line = String::new();
        let out = child.stdout.take().ok_or_else(|| LoadError::Failed("--spawn: no stdout".into()))?;
        let mut reader = std::io::BufReader::new(out);
        let read = reader.read_line(&mut line);
        let grpc = line.split_whitespace().find_map(|w| w.strip_prefix("grpc=")).map(str::to_string);
        match (read, grpc) {
            (Ok(_), Some(grpc)) => Ok(Spawned {
                child,
                grpc,
                _stdout: reader,
            }),
            _ => {
                let _ = child.kill();
                let status = child.wait().ok();
                Err(LoadError::Failed(format!(
                    "--spawn: farsight serve did not start ({status:?}; see its log above)"
                )))
            }
        }
    }

    /// SIGTERM, then up to 30 s for a clean exit.
    fn stop(mut self) -> Result<std::process::ExitStatus, LoadError> {
        let pid = libc::pid_t::try_from(self.child.id()).map_err(|e| LoadError::Failed(format!("pid: {e}")))?;
        // SAFETY: kill(2) on our own child's pid; no memory is involved.
        unsafe {
            libc::kill(pid, libc::SIGTERM);
        }
        let start = std::time::Instant::now();
        loop {
            if let Some(s) = self.child.try_wait()? {
                return Ok(s);
            }
            if start.elapsed() > std::time::Duration::from_secs(30) {
                return Err(LoadError::Failed("--spawn: the server did not exit within 30 s of SIGTERM".into()));
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
    }
}

impl Drop for Spawned {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// `farsight load`: the frames of `a` (or a synthetic pair), the server (or a spawned one with
/// `cli_config`, the `--config` file), the run, its report, and an error for answers other than
/// OK/SKIPPED/RESOURCE_EXHAUSTED.
pub fn command(cli_config: Option<&std::path::Path>, cfg: &Config, a: &LoadArgs) -> Result<(), LoadError> {
    let rpc: Rpc = a.rpc.parse().map_err(LoadError::Invalid)?;
    let request = |input: &InputArgs| -> Result<pb::DetectRequest, LoadError> {
        let options = pb::DetectOptions {
            mode: a.mode.clone(),
            ..Default::default()
        };
        match (&input.kitti, &input.frame) {
            (Some(dir), Some(id)) => Ok(replay::request(
                &KittiSource::open(dir).map_err(LoadError::KittiDir)?,
                id,
                &a.camera_id,
                options,
                cfg.limits.max_dim as u32,
            )?
            .0),
            _ => Ok(args::file_request(input, &a.camera_id, options)?),
        }
    };
    let requests = match (&a.input.kitti, &a.input.frame) {
        // --kitti without --frame: every frame of the folder, in turn.
        (Some(dir), None) => KittiDir::new(dir)
            .frame_ids()?
            .into_iter()
            .map(|id| {
                request(&InputArgs {
                    kitti: Some(dir.clone()),
                    frame: Some(id),
                    ..InputArgs::default()
                })
            })
            .collect::<Result<Vec<_>, _>>()?,
        _ if a.input.kitti.is_some() || a.input.left.is_some() => vec![request(&a.input)?],
        _ => {
            let (w, h) = a
                .synthetic
                .split_once('x')
                .and_then(|(w, h)| Some((w.parse().ok()?, h.parse().ok()?)))
                .ok_or_else(|| LoadError::Invalid(format!("--synthetic: {:?} is not WIDTHxHEIGHT", a.synthetic)))?;
            vec![synthetic_request(w, h, &a.camera_id, &a.mode)?]
        }
    };
    if a.spawn && a.tls.client() != Default::default() {
        return Err(LoadError::Invalid(
            "--tls-ca/--tls-cert/--tls-key: not with --spawn (the spawned server is plaintext on loopback)".into(),
        ));
    }
    let spawned = if a.spawn {
        let db =
            a.db.clone()
                .unwrap_or_else(|| std::env::temp_dir().join(format!("farsight-load-{}.db", std::process::id())));
        Some(Spawned::start(cli_config, &db)?)
    } else {
        None
    };
    if !(a.fps.is_finite() && (0.0..=1000.0).contains(&a.fps)) {
        return Err(LoadError::Invalid(format!(
            "--fps: {} is not within 0..=1000 (0 = closed loop)",
            a.fps
        )));
    }
    let opts = LoadOptions {
        server: spawned.as_ref().map_or(a.server.clone(), |s| format!("http://{}", s.grpc)),
        tls: a.tls.client(),
        streams: a.streams,
        duration: Duration::try_from_secs_f64(a.seconds)
            .map_err(|_| LoadError::Invalid(format!("--seconds: {} is not a duration", a.seconds)))?,
        rpc,
        requests,
        frame_timeout: Duration::from_millis(a.frame_timeout_ms.max(1)),
        backoff: Duration::from_millis(a.backoff_ms),
        pid: spawned.as_ref().map(|s| s.child.id()).or(a.pid),
        fps: a.fps,
    };
    let report = args::runtime()?.block_on(run(&opts))?;
    let exit = spawned.map(Spawned::stop).transpose()?;
    print!("{}", report.table());
    if let Some(s) = exit {
        println!("  spawned server exited: {s}");
    }
    if let Some(p) = &a.json {
        args::write_json(p, &report)?;
    }
    let bad = report.unexpected_codes();
    if !bad.is_empty() {
        return Err(LoadError::Failed(format!(
            "answers other than OK/SKIPPED/RESOURCE_EXHAUSTED: {bad:?}; first messages: {:?}",
            report.unexpected
        )));
    }
    if exit.is_some_and(|s| !s.success()) {
        return Err(LoadError::Failed(format!("the spawned server exited with {exit:?}")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        let l = Latency::of(&v);
        assert_eq!((l.p50, l.p90, l.p99, l.max, l.count), (50.0, 90.0, 99.0, 100.0, 100));
        assert_eq!(Latency::of(&[]), Latency::default());
        assert_eq!(Latency::of(&[7.0]).p99, 7.0);
    }

    #[test]
    fn code_names_are_grpc_names() {
        assert_eq!(code_name(tonic::Code::ResourceExhausted), "RESOURCE_EXHAUSTED");
        assert_eq!(code_name(tonic::Code::Ok), "OK");
        assert_eq!(code_name(tonic::Code::InvalidArgument), "INVALID_ARGUMENT");
    }

    #[test]
    fn proc_status_reads_this_process() {
        let pid = std::process::id();
        assert!(proc_status_kib(pid, "VmRSS").is_some_and(|k| k > 0));
        assert!(proc_status_kib(pid, "VmHWM").is_some_and(|k| k > 0));
        assert!(proc_status_kib(pid, "NoSuchField").is_none());
    }
}
