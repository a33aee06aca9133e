//! The `farsight` binary: a thin CLI over the library.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};

use farsight::config::Config;
use farsight::eval::kitti::{KittiCalib, KittiDir, KittiSource};
use farsight::eval::matching::Protocol;
use farsight::eval::replay::{self, FrameInfo, FrameSource, KittiFrames, Plan, RecordingFrames, RunOptions};
use farsight::eval::report::{self, DatasetInfo, FrameRecord, ModeRun, Report};
use farsight::frame::{Calibration, Frame, FrameInput};
use farsight::image_io;
use farsight::output::{self, FrameJson};
use farsight::pipeline::{Mode, Pipeline};
use farsight::recordings::mcap_in::{McapOptions, Recording};
use farsight::recordings::mcap_out::McapOutput;

#[derive(Parser)]
#[command(name = "farsight", version, about = "Stereo-guided selective super-resolution perception")]
struct Cli {
    /// Configuration file layered over the embedded default.
    #[arg(long, global = true, env = "FARSIGHT_CONFIG")]
    config: Option<PathBuf>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Detect objects in one frame and print them with distances.
    Detect(DetectArgs),
    /// Run modes over a KITTI folder in process and evaluate them against label_2 by distance.
    Eval(EvalArgs),
    /// Stream a KITTI folder through a running sidecar's DetectStream, per mode, and evaluate it.
    Replay(ReplayArgs),
    /// Per-stage timings of each mode on the same frames, and the tracked ratios.
    Bench(BenchArgs),
    /// Fit the far branch's score tables ([fusion] score_calibration) from near/far
    /// co-detections on unlabelled drives; prints the config section.
    Calibrate(CalibrateArgs),
    /// Run the sidecar: gRPC + HTTP (health, readiness, metrics, detect).
    Serve(ServeArgs),
    /// Call a running sidecar's Detect over gRPC and print the same JSON as `detect`.
    Client(ClientArgs),
    /// Bounded load on a sidecar (or one it starts): N concurrent DetectStream/Detect loops for S
    /// seconds; prints answers per status code, latency p50/p99 and the server's peak RSS.
    Load(LoadArgs),
    /// Learned state between vehicles: export, import and merge learner documents (docs/FLEET.md).
    #[command(subcommand)]
    Learner(LearnerCmd),
    /// Reports of runs: `report merge` puts the reports of sharded runs together.
    #[command(subcommand)]
    Report(ReportCmd),
    /// Diagnostics: hammer the learner database with synthetic frames, one transaction per frame,
    /// printing `committed <camera> <frames_seen> <threshold>` after each commit (crash tests).
    #[command(hide = true)]
    SoakLearner(SoakArgs),
}

#[derive(Subcommand)]
enum ReportCmd {
    /// Combine the --out folders of `eval|replay --shard I/N` (all N shards of one run) into the
    /// report, COCO files and charts one unsharded run gives.
    Merge(ReportMergeArgs),
}

#[derive(Args)]
struct ReportMergeArgs {
    /// The shards' --out folders (each holds shard.json).
    #[arg(required = true)]
    dirs: Vec<PathBuf>,
    /// Write the merged report here.
    #[arg(long)]
    out: PathBuf,
    /// Also write report.json's content here.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Subcommand)]
enum LearnerCmd {
    /// Print the learned state of every camera (or of --camera) as a versioned JSON document.
    Export(LearnerExportArgs),
    /// Write a document's cameras into a database (used by nothing else) or a running sidecar
    /// (started with --allow-import), all in one transaction.
    Import(LearnerImportArgs),
    /// Combine cameras of several documents into one seed camera: the median of each parameter.
    Merge(LearnerMergeArgs),
}

/// A learner database, or a running sidecar.
#[derive(Args)]
struct LearnerTargetArgs {
    /// Learner SQLite database (default: learner.db, else ~/.local/state/farsight/learner.db).
    #[arg(long, conflicts_with = "server")]
    db: Option<PathBuf>,
    /// A running sidecar's gRPC address instead of a database (https:// for TLS, with --tls-ca).
    #[arg(long)]
    server: Option<String>,
    #[command(flatten)]
    tls: TlsArgs,
}

impl LearnerTargetArgs {
    fn target(&self, cfg: &Config) -> farsight::commands::learner::Target {
        use farsight::commands::learner::Target;
        match (&self.server, &self.db) {
            (Some(url), _) => Target::Server {
                url: url.clone(),
                tls: self.tls.client(),
            },
            (None, Some(db)) => Target::Db(db.clone()),
            (None, None) => Target::Db(farsight::serve::server::learner_db_path(cfg)),
        }
    }
}

#[derive(Args)]
struct LearnerExportArgs {
    #[command(flatten)]
    target: LearnerTargetArgs,
    /// Only this camera.
    #[arg(long)]
    camera: Option<String>,
    /// Write the document here instead of standard output.
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Clone, Copy, ValueEnum)]
enum ImportPhase {
    Learn,
    Optimize,
}

#[derive(Args)]
struct LearnerImportArgs {
    #[command(flatten)]
    target: LearnerTargetArgs,
    /// The document (`-` = standard input).
    file: PathBuf,
    /// Import the document's only camera under this camera id.
    #[arg(long = "as", value_name = "CAMERA")]
    as_camera: Option<String>,
    /// Start the imported cameras in this phase (default: the document's).
    #[arg(long, value_enum)]
    phase: Option<ImportPhase>,
    /// Overwrite cameras that already have learned state.
    #[arg(long)]
    replace: bool,
}

#[derive(Args)]
struct LearnerMergeArgs {
    /// Learner documents (`-` = standard input).
    #[arg(required = true)]
    files: Vec<PathBuf>,
    /// Only cameras with this id.
    #[arg(long)]
    camera: Option<String>,
    /// Camera id of the seed.
    #[arg(long = "as", value_name = "CAMERA", default_value = "fleet-seed")]
    as_camera: String,
    /// Write the seed here instead of standard output.
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Args)]
struct SoakArgs {
    #[arg(long)]
    db: PathBuf,
    /// Frames to write (0 = until killed).
    #[arg(long, default_value_t = 0)]
    frames: u64,
    #[arg(long, default_value = "soak")]
    camera_id: String,
}

#[derive(Args)]
struct ServeArgs {
    /// gRPC listen address (default: server.grpc_addr).
    #[arg(long)]
    grpc_addr: Option<String>,
    /// HTTP listen address (default: server.http_addr).
    #[arg(long)]
    http_addr: Option<String>,
    /// Learner SQLite database (default: learner.db, else ~/.local/state/farsight/learner.db).
    #[arg(long)]
    db: Option<PathBuf>,
    /// Move an unusable learner database aside and start anew.
    #[arg(long)]
    reset_learner: bool,
    /// Accept ImportLearner (it overwrites learned state; off by default).
    #[arg(long)]
    allow_import: bool,
    /// Publish every answered frame over the Foxglove WebSocket protocol here (a live view in
    /// Foxglove); without a value 127.0.0.1:8765. Off by default.
    #[arg(long, num_args = 0..=1, default_missing_value = "127.0.0.1:8765")]
    foxglove_addr: Option<std::net::SocketAddr>,
}

#[derive(Args)]
struct ClientArgs {
    /// The sidecar's gRPC address (https:// for TLS, with --tls-ca).
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    server: String,
    #[command(flatten)]
    tls: TlsArgs,
    #[command(flatten)]
    input: InputArgs,
    /// Mode override ("" = the server's default).
    #[arg(long, default_value = "")]
    mode: String,
    #[arg(long, default_value = "cli")]
    camera_id: String,
    /// gRPC deadline, milliseconds (0 = none).
    #[arg(long, default_value_t = 0)]
    timeout_ms: u64,
}

/// TLS for an `https://` server (`farsight client`, `load`, `replay`).
#[derive(Args)]
struct TlsArgs {
    /// PEM CA certificate(s) the server's certificate must be signed by (required with https://).
    #[arg(long, value_name = "FILE")]
    tls_ca: Option<PathBuf>,
    /// PEM client certificate, for a server with mutual TLS (with --tls-key).
    #[arg(long, value_name = "FILE", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, value_name = "FILE", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
}

impl TlsArgs {
    fn client(&self) -> farsight::serve::client::ClientTls {
        farsight::serve::client::ClientTls {
            ca: self.tls_ca.clone(),
            cert: self.tls_cert.clone(),
            key: self.tls_key.clone(),
        }
    }
}

#[derive(Args)]
struct LoadArgs {
    /// The sidecar's gRPC address (not with --spawn; https:// for TLS, with --tls-ca).
    #[arg(long, default_value = "http://127.0.0.1:50051", conflicts_with = "spawn")]
    server: String,
    #[command(flatten)]
    tls: TlsArgs,
    /// Start `farsight serve` on ephemeral loopback ports as a child, load it, then stop it with SIGTERM.
    #[arg(long)]
    spawn: bool,
    /// Learner database of the spawned server (default: a fresh file in the temporary directory).
    #[arg(long, requires = "spawn")]
    db: Option<PathBuf>,
    /// Process id of the server, for its memory (/proc/PID/status); the child with --spawn.
    #[arg(long, conflicts_with = "spawn")]
    pid: Option<u32>,
    /// Concurrent loops, each on its own connection with one frame in flight.
    #[arg(long, default_value_t = 8)]
    streams: usize,
    /// How long to send, seconds.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// stream (DetectStream: waits for a worker slot), unary (Detect: refused when the queue is full), mixed (half each).
    #[arg(long, default_value = "mixed")]
    rpc: String,
    /// Without --kitti/--left: a synthetic random-texture stereo pair of this size (--kitti DIR without --frame sends every frame of DIR in turn).
    #[arg(long, default_value = "640x192")]
    synthetic: String,
    #[command(flatten)]
    input: InputArgs,
    /// Mode ("" = the server's default).
    #[arg(long, default_value = "")]
    mode: String,
    /// Camera id prefix (each loop appends its index).
    #[arg(long, default_value = "load")]
    camera_id: String,
    /// A frame unanswered for this long counts as HUNG, milliseconds.
    #[arg(long, default_value_t = 60_000)]
    frame_timeout_ms: u64,
    /// Pause after a RESOURCE_EXHAUSTED answer, milliseconds.
    #[arg(long, default_value_t = 20)]
    backoff_ms: u64,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Clone, Copy, ValueEnum)]
enum Format {
    Json,
    Table,
}

#[derive(Args)]
struct InputArgs {
    /// Left image (PNG/JPEG).
    #[arg(long, conflicts_with = "kitti")]
    left: Option<PathBuf>,
    /// Right image (PNG/JPEG): stereo input.
    #[arg(long, conflicts_with_all = ["depth", "kitti"])]
    right: Option<PathBuf>,
    /// Depth map (uint16 PNG, metres = value/256): RGB-D input.
    #[arg(long, conflicts_with = "kitti")]
    depth: Option<PathBuf>,
    /// Calibration: a KITTI calib file (P2/P3).
    #[arg(long, conflicts_with = "kitti")]
    calib: Option<PathBuf>,
    /// A KITTI object folder (image_2, image_3, calib, velodyne).
    #[arg(long)]
    kitti: Option<PathBuf>,
    /// Frame id in the KITTI folder.
    #[arg(long, requires = "kitti")]
    frame: Option<String>,
}

#[derive(Args)]
struct DetectArgs {
    #[command(flatten)]
    input: InputArgs,
    /// baseline, near, sahi, full-sr, static, dynamic or adaptive (default: pipeline.mode).
    #[arg(long)]
    mode: Option<String>,
    #[arg(long, value_enum, default_value = "json")]
    format: Format,
    /// Write the left image with boxes, tiles and distances.
    #[arg(long)]
    draw: Option<PathBuf>,
}

/// What `eval` and `replay` share: the frames, the modes, the evaluation and the outputs.
#[derive(Args)]
struct RunArgs {
    /// A KITTI folder: the object layout (image_2, image_3, calib, label_2, velodyne), a raw
    /// drive (image_02/data, image_03/data, velodyne_points/data, calib_*.txt; no labels) or an
    /// odometry sequence (sequences/NN: image_2, image_3, calib.txt, times.txt; no labels).
    #[arg(long, required_unless_present = "mcap", conflicts_with = "mcap")]
    kitti: Option<PathBuf>,
    #[command(flatten)]
    recording: McapArgs,
    /// Comma-separated modes, or `all`.
    #[arg(long, default_value = "baseline,sahi,full-sr,static,dynamic,adaptive", value_delimiter = ',')]
    modes: Vec<String>,
    /// Only these frame ids (default: every frame of the folder).
    #[arg(long, value_delimiter = ',')]
    frames: Vec<String>,
    /// IoU for a true detection (KITTI's 0.7 for vehicles is reported beside it).
    #[arg(long, default_value_t = 0.5)]
    iou: f32,
    /// `kitti`: vehicles = Car/Van/Truck/Tram, detections on DontCare ignored; `reference`: the
    /// counting of MODELS.md's reference figures (Misc is a vehicle, detections on DontCare false);
    /// `kitti-official`: as `kitti`, plus KITTI's own per-class 2-D AP_R40 (docs/EVALUATION.md).
    #[arg(long, default_value = "kitti")]
    protocol: String,
    /// Write the report here: report.json, report.md, charts, overlays, COCO files.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Frames drawn as overlays into --out.
    #[arg(long, default_value_t = 3)]
    overlays: usize,
    /// Camera id of the frames (the adaptive learner is per camera).
    #[arg(long, default_value = "kitti")]
    camera_id: String,
    /// Only every N-th frame of the list, starting at the I-th (1-based); with --out, also
    /// writes shard.json for `farsight report merge` (docs/FLEET.md).
    #[arg(long, value_name = "I/N")]
    shard: Option<replay::Shard>,
    /// Print the frame ids the run would process (after --frames and --shard), one a line, and stop.
    #[arg(long, env = "FARSIGHT_LIST_FRAMES", value_parser = clap::builder::BoolishValueParser::new())]
    list_frames: bool,
    /// The mode every other mode is compared with (paired bootstrap, who found what; default:
    /// sahi when it runs, else baseline).
    #[arg(long)]
    reference: Option<String>,
    /// Also write every mode's detections as KITTI object result files, DIR/<mode>/<frame>.txt.
    #[arg(long, value_name = "DIR")]
    kitti_results: Option<PathBuf>,
}

/// A recorded drive (docs/RECORDINGS.md).
#[derive(Args)]
struct McapArgs {
    /// An MCAP recording: a ROS 2 bag or a Foxglove recording (stereo, or RGB-D with a depth topic).
    #[arg(long)]
    mcap: Option<PathBuf>,
    /// Left image topic (default: the image topic whose name holds "left").
    #[arg(long, requires = "mcap")]
    left_topic: Option<String>,
    /// Right image topic (default: the image topic whose name holds "right").
    #[arg(long, requires = "mcap")]
    right_topic: Option<String>,
    /// Left calibration topic (default: the CameraInfo/CameraCalibration topic beside the left images).
    #[arg(long, requires = "mcap")]
    left_info_topic: Option<String>,
    /// Right calibration topic (default: the one beside the right images).
    #[arg(long, requires = "mcap")]
    right_info_topic: Option<String>,
    /// A depth image topic (32FC1 metres, 16UC1 millimetres): RGB-D input with the left camera.
    #[arg(long, requires = "mcap", conflicts_with = "right_topic")]
    depth_topic: Option<String>,
    /// RGB-D: the depth sensor's baseline in metres (fusion's distance-error model needs f·b).
    #[arg(long, requires = "mcap")]
    depth_baseline_m: Option<f64>,
    /// Left and right (or depth) header stamps at most this far apart make a pair, milliseconds.
    #[arg(long, default_value_t = 5.0, requires = "mcap")]
    sync_tolerance_ms: f64,
    /// Write an annotated MCAP here: the left images, foxglove.ImageAnnotations, detections and
    /// decisions per pair (one mode).
    #[arg(long, requires = "mcap")]
    out_mcap: Option<PathBuf>,
}

#[derive(Args)]
struct EvalArgs {
    #[command(flatten)]
    run: RunArgs,
    /// Also write report.json's content here.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Args)]
struct ReplayArgs {
    #[command(flatten)]
    run: RunArgs,
    /// The sidecar's gRPC address (https:// for TLS, with --tls-ca).
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    server: String,
    /// Send each frame when the sequence's times.txt says it is due (an odometry sequence), and
    /// count the frames answered after the next one was due.
    #[arg(long)]
    realtime: bool,
    #[command(flatten)]
    tls: TlsArgs,
}

#[derive(Args)]
struct BenchArgs {
    /// A KITTI folder: object layout, raw drive or odometry sequence.
    #[arg(long)]
    kitti: PathBuf,
    /// Frame ids (default: 000107; "all" = every frame of the folder).
    #[arg(long, value_delimiter = ',', default_value = "000107")]
    frames: Vec<String>,
    /// Comma-separated modes.
    #[arg(long, default_value = "baseline,sahi,full-sr,static,dynamic,adaptive", value_delimiter = ',')]
    modes: Vec<String>,
    /// Also start a real `farsight serve` child and measure gRPC round trip ÷ in-process time,
    /// 1 vs 2 stream throughput and the sidecar's peak RSS (this many calls, dynamic mode).
    #[arg(long, default_value_t = 0)]
    sidecar_calls: usize,
    /// Runs per frame and mode.
    #[arg(long, default_value_t = 3)]
    repeat: usize,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Args)]
struct CalibrateArgs {
    /// KITTI folders (object, raw or odometry layout) of drives from the camera to calibrate —
    /// never the frames you evaluate on.
    #[arg(long, required = true, value_delimiter = ',')]
    kitti: Vec<PathBuf>,
    /// Also write the section into this file.
    #[arg(long)]
    out: Option<PathBuf>,
}

fn parse_modes(v: &[String]) -> Result<Vec<Mode>> {
    if v.len() == 1 && v[0] == "all" {
        return Ok(Mode::ALL.to_vec());
    }
    v.iter().map(|m| m.parse::<Mode>().map_err(anyhow::Error::msg)).collect()
}

fn read_frame(a: &InputArgs, max_dim: u32) -> Result<Frame> {
    if let Some(dir) = &a.kitti {
        let id = a.frame.as_deref().context("--frame is required with --kitti")?;
        return Ok(KittiDir::new(dir).frame(id, max_dim)?);
    }
    let left_path = a
        .left
        .as_deref()
        .context("give --left with --right or --depth, or --kitti DIR --frame ID")?;
    let calib_path = a.calib.as_deref().context("--calib is required with --left")?;
    let calibration = read_calib(calib_path)?;
    let left = image_io::read_image("left", left_path, max_dim)?;
    let input = match (&a.right, &a.depth) {
        (Some(r), None) => FrameInput::Stereo {
            left,
            right: image_io::read_image("right", r, max_dim)?,
        },
        (None, Some(d)) => FrameInput::Rgbd {
            left,
            depth: image_io::read_depth_png("depth", d, max_dim)?,
        },
        _ => bail!("give exactly one of --right (stereo) or --depth (RGB-D)"),
    };
    let id = left_path.file_stem().and_then(|s| s.to_str()).unwrap_or("frame").to_string();
    Ok(Frame {
        frame_id: id,
        camera_id: "cli".into(),
        input,
        calibration,
    })
}

fn read_calib(path: &Path) -> Result<Calibration> {
    let text = std::fs::read_to_string(path).with_context(|| format!("calib: cannot read {}", path.display()))?;
    Ok(KittiCalib::parse(&path.display().to_string(), &text)?.calibration())
}

fn detect(cfg: &Config, a: &DetectArgs) -> Result<()> {
    let mode: Mode = a
        .mode
        .as_deref()
        .unwrap_or(&cfg.pipeline.mode)
        .parse()
        .map_err(anyhow::Error::msg)?;
    let frame = read_frame(&a.input, cfg.limits.max_dim as u32)?;
    frame.validate(cfg.limits.max_dim)?;
    let pipeline = Pipeline::new(cfg)?;
    let result = pipeline.run(&frame, mode)?;
    let json = FrameJson::from(&result);
    if let Some(p) = &a.draw {
        let img = farsight::eval::draw::overlay(frame.left(), &json)?;
        farsight::eval::draw::write(p, &img).map_err(anyhow::Error::msg)?;
    }
    match a.format {
        Format::Json => println!("{}", serde_json::to_string(&json)?),
        Format::Table => print!("{}", output::table(&json)),
    }
    Ok(())
}

/// How one mode runs over the frames (in process or over gRPC), reporting each record.
type RunMode<'a> =
    dyn FnMut(Mode, Arc<dyn FrameSource>, &RunOptions, &mut dyn FnMut(&FrameInfo, &FrameRecord)) -> Result<Vec<FrameRecord>> + 'a;

/// Where the frames come from.
enum Input {
    Kitti(Plan),
    Recording(Arc<RecordingFrames>),
}

/// The recording of `a`, its topics chosen (printed to stderr).
fn open_recording(cfg: &Config, path: &Path, a: &McapArgs) -> Result<Arc<RecordingFrames>> {
    let options = McapOptions {
        left_topic: a.left_topic.clone(),
        right_topic: a.right_topic.clone(),
        left_info_topic: a.left_info_topic.clone(),
        right_info_topic: a.right_info_topic.clone(),
        depth_topic: a.depth_topic.clone(),
        sync_tolerance_ms: a.sync_tolerance_ms,
        depth_baseline_m: a.depth_baseline_m,
        max_dim: cfg.limits.max_dim as u32,
    };
    let rec = Recording::open(path, options)?;
    let t = &rec.topics;
    eprintln!(
        "mcap {}: left {} ({}), {} {}, sync tolerance {} ms",
        path.display(),
        t.left,
        t.left_info,
        if t.right.is_some() { "right" } else { "depth" },
        match (&t.right, &t.depth, &t.right_info) {
            (Some(r), _, Some(ri)) => format!("{r} ({ri})"),
            (_, Some(d), _) => d.clone(),
            _ => String::new(),
        },
        rec.options.sync_tolerance_ms
    );
    Ok(Arc::new(RecordingFrames::new(rec)))
}

/// Says what a pass over a recording skipped, and whether it ended early.
fn report_pass(source: &RecordingFrames) {
    let Some(s) = source.summary() else { return };
    if let Some(t) = &s.truncated {
        eprintln!("warning: {t}");
    }
    if s.skips.total() > 0 {
        eprintln!("mcap: {} pairs processed, {} messages skipped:", s.frames, s.skips.total());
        for l in s.skips.lines() {
            eprintln!("  skipped {l}");
        }
    } else {
        eprintln!("mcap: {} pairs processed, none skipped", s.frames);
    }
}

/// The annotated-MCAP messages of one answered frame.
fn write_annotated(out: &mut McapOutput, camera_id: &str, mode: Mode, info: &FrameInfo, r: &FrameRecord) -> Result<()> {
    use farsight::recordings::annotate::{learner_from_decision, Annotated, LeftImage};
    let origin = info.origin.as_deref();
    let learner = r.decision.as_ref().map(learner_from_decision);
    out.write(&Annotated {
        camera_id,
        frame_id: &r.frame_id,
        mode: mode.as_str(),
        stamp_ns: origin.map_or(0, |o| o.stamp_ns.max(0) as u64),
        log_time_ns: origin.map_or(0, |o| o.log_time_ns),
        left: origin.and_then(|o| o.left.as_deref()).map_or(LeftImage::None, LeftImage::Original),
        detections: &r.detections,
        tiles: &r.tiles,
        timings: &r.timings,
        decision: r.decision.as_ref(),
        learner: learner.as_ref(),
    })?;
    Ok(())
}

/// Runs every mode over the frames with `run`, prints the headline table and writes the report.
fn evaluate(cfg: &Config, a: &RunArgs, how: &str, realtime: bool, run: &mut RunMode) -> Result<Report> {
    let modes = parse_modes(&a.modes)?;
    let protocol: Protocol = a.protocol.parse().map_err(anyhow::Error::msg).context("--protocol")?;
    let reference = match &a.reference {
        Some(r) => {
            let m: Mode = r.parse().map_err(anyhow::Error::msg).context("--reference")?;
            if !modes.contains(&m) {
                bail!("--reference: mode {r} is not among --modes");
            }
            Some(m)
        }
        None => None,
    };
    let max_dim = cfg.limits.max_dim as u32;
    let overlays = if a.out.is_some() { a.overlays } else { 0 };
    let mut shard = None;
    let input = match (&a.kitti, &a.recording.mcap) {
        (Some(dir), _) => {
            let mut plan = Plan::open(dir, &a.frames, &modes, overlays).context("--kitti")?;
            if realtime && plan.ids.iter().any(|id| plan.source.time_s(id).is_none()) {
                bail!(
                    "--realtime: {} has no time stamps for its frames (a KITTI odometry sequence with times.txt has)",
                    dir.display()
                );
            }
            shard = a.shard.map(|s| plan.select_shard(s));
            if shard.is_some() && modes.contains(&Mode::Adaptive) {
                eprintln!("note: --shard: mode adaptive's learner sees only this shard's frames, so its figures are not those of an unsharded run");
            }
            Input::Kitti(plan)
        }
        (None, Some(path)) => {
            if !a.frames.is_empty() {
                bail!("--frames: frame ids select KITTI frames; a recording is replayed whole");
            }
            if a.shard.is_some() {
                bail!("--shard: shards select KITTI frames; a recording is replayed whole");
            }
            Input::Recording(open_recording(cfg, path, &a.recording)?)
        }
        (None, None) => bail!("give --kitti DIR or --mcap FILE"),
    };
    let mut out_mcap = match &a.recording.out_mcap {
        Some(_) if modes.len() != 1 => bail!("--out-mcap: annotates one mode; give one with --modes (e.g. --modes adaptive)"),
        Some(p) => Some(McapOutput::create(p)?),
        None => None,
    };
    let (source, labels, known) = match &input {
        Input::Kitti(plan) => (
            Arc::new(KittiFrames {
                source: plan.source.clone(),
                ids: plan.ids.clone(),
            }) as Arc<dyn FrameSource>,
            plan.labels.clone(),
            Some(plan.ids.len()),
        ),
        Input::Recording(r) => (r.clone() as Arc<dyn FrameSource>, BTreeMap::new(), None),
    };
    let style = indicatif::ProgressStyle::with_template("{prefix:>9} [{bar:30}] {pos}/{len} frames  {msg}  {elapsed}")
        .context("progress template")?
        .progress_chars("=> ");
    let mut runs = Vec::new();
    for &mode in &modes {
        let len = known.or_else(|| match &input {
            Input::Recording(r) => r.summary().map(|s| s.frames),
            Input::Kitti(_) => None,
        });
        let bar = indicatif::ProgressBar::new(len.unwrap_or(0) as u64)
            .with_style(style.clone())
            .with_prefix(mode.as_str());
        let mut opts = match &input {
            Input::Kitti(plan) => plan.options(mode, &a.camera_id, max_dim),
            Input::Recording(_) => RunOptions {
                camera_id: a.camera_id.clone(),
                max_dim,
                keep_depth: Default::default(),
                realtime: false,
            },
        };
        opts.realtime = realtime;
        let mut write_failed = None;
        let frames = run(mode, source.clone(), &opts, &mut |info, r| {
            bar.set_message(format!("{} {:.0} ms", r.frame_id, r.client_ms));
            bar.inc(1);
            if let (Some(out), None) = (out_mcap.as_mut(), &write_failed) {
                write_failed = write_annotated(out, &a.camera_id, mode, info, r).err();
            }
        })?;
        bar.finish_and_clear();
        if let Some(e) = write_failed {
            return Err(e);
        }
        if let (Input::Recording(r), true) = (&input, runs.is_empty()) {
            report_pass(r);
        }
        if frames.is_empty() {
            bail!("mode {mode}: no frame could be processed (see the skipped messages above)");
        }
        let ms = frames.iter().map(|f| f.client_ms).sum::<f64>() / frames.len().max(1) as f64;
        tracing::info!(mode = mode.as_str(), frames = frames.len(), ms_per_frame = ms, "mode done");
        runs.push(ModeRun { mode, frames });
    }
    let dataset = match &input {
        Input::Kitti(plan) => plan.dataset(),
        Input::Recording(r) => {
            let frames = runs.first().map_or(0, |m| m.frames.len());
            DatasetInfo {
                path: r.recording.path.display().to_string(),
                layout: format!("mcap ({})", r.recording.family()),
                frames,
                labelled_frames: 0,
                stereo_frames: if r.recording.is_stereo() { frames } else { 0 },
            }
        }
    };
    let report = report::build(how, dataset, &runs, &labels, protocol, a.iou, reference);
    if let Some(dir) = &a.kitti_results {
        let folders = farsight::eval::kitti_results::write(dir, &runs)?;
        eprintln!("wrote KITTI result files into {} folders under {}", folders.len(), dir.display());
    }
    if let Some(out) = out_mcap {
        let n = out.frames();
        let path = out.close()?;
        eprintln!("wrote {n} annotated frames into {}", path.display());
    }
    let (overlay_ids, kitti_source) = match &input {
        Input::Kitti(plan) => (plan.overlay_ids.as_slice(), Some(&plan.source)),
        Input::Recording(_) => (&[][..], None),
    };
    publish(cfg, &report, &runs, &labels, a.out.as_deref(), overlay_ids, kitti_source)?;
    if let (Some(info), Some(out), Input::Kitti(plan)) = (&shard, &a.out, &input) {
        let meta = farsight::eval::merge::RunMeta {
            source: how.to_string(),
            dataset: report.dataset.clone(),
            protocol,
            iou: a.iou,
            camera_id: a.camera_id.clone(),
        };
        let files = farsight::eval::merge::write(out, info, &meta, &plan.labels, &runs)?;
        eprintln!(
            "shard {}: {} of {} frames; wrote {} more files into {} for `farsight report merge`",
            info.shard,
            info.positions.len(),
            info.total_frames,
            files.len(),
            out.display()
        );
    }
    Ok(report)
}

/// Prints the headline table and writes the report, COCO files, charts and overlays into `out`:
/// the same for `eval`, `replay` and `report merge`. `source` reads frames for the overlays.
fn publish(
    cfg: &Config,
    report: &Report,
    runs: &[ModeRun],
    labels: &std::collections::BTreeMap<String, Vec<farsight::eval::kitti::KittiLabel>>,
    out: Option<&Path>,
    overlay_ids: &[String],
    source: Option<&KittiSource>,
) -> Result<()> {
    let max_dim = cfg.limits.max_dim as u32;
    print!("{}", report.headline_table());
    if !report.comparisons.is_empty() {
        print!("{}", report.comparison_table());
    }
    if let Some(out) = out {
        let mut files = report::write(out, report, runs, labels)?;
        let overlay_ids = if source.is_some() { overlay_ids } else { &[] };
        files.extend(farsight::eval::plots::write(
            out,
            report,
            runs,
            overlay_ids,
            labels,
            cfg.stereo.far_m,
            |id| match source {
                Some(s) => s.frame(id, max_dim),
                None => Err(farsight::eval::kitti::KittiError::Frame {
                    id: id.into(),
                    detail: "no dataset to draw from".into(),
                }),
            },
        )?);
        if let Some(src) = source {
            files.extend(farsight::eval::gallery::write(out, report, labels, |id| {
                image_io::read_image("left", &src.left_path(id), max_dim)
            })?);
        }
        eprintln!("wrote {} files into {}", files.len(), out.display());
    }
    Ok(())
}

/// `--list-frames`: the frame ids a run would process.
fn list_frames(a: &RunArgs) -> Result<()> {
    let modes = parse_modes(&a.modes)?;
    let Some(dir) = &a.kitti else {
        bail!("--list-frames: lists the frames of a KITTI folder; give --kitti DIR");
    };
    let mut plan = Plan::open(dir, &a.frames, &modes, 0).context("--kitti")?;
    if let Some(s) = a.shard {
        plan.select_shard(s);
    }
    let mut text = plan.ids.join("\n");
    text.push('\n');
    write_or_print(None, &text)
}

fn report_cmd(cfg: &Config, cmd: &ReportCmd) -> Result<()> {
    let ReportCmd::Merge(a) = cmd;
    for d in &a.dirs {
        if d == &a.out
            || std::fs::canonicalize(d)
                .ok()
                .is_some_and(|c| std::fs::canonicalize(&a.out).ok() == Some(c))
        {
            bail!(
                "--out: {} is one of the shard folders; write the merged report elsewhere",
                a.out.display()
            );
        }
    }
    let m = farsight::eval::merge::merge(&a.dirs)?;
    let source = KittiSource::open(std::path::Path::new(&m.run.dataset.path)).ok();
    if source.is_none() && !m.overlay_ids.is_empty() {
        eprintln!(
            "note: {} is not readable here: the merged report has no overlays (the charts and figures are complete)",
            m.run.dataset.path
        );
    }
    let how = format!("{}, {} shards merged", m.run.source, m.shards);
    let report = report::build(&how, m.run.dataset.clone(), &m.runs, &m.labels, m.run.protocol, m.run.iou, None);
    publish(cfg, &report, &m.runs, &m.labels, Some(&a.out), &m.overlay_ids, source.as_ref())?;
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&report)?).with_context(|| format!("--json: cannot write {}", p.display()))?;
    }
    Ok(())
}

fn eval_cmd(cfg: &Config, a: &EvalArgs) -> Result<()> {
    if a.run.list_frames {
        return list_frames(&a.run);
    }
    let pipeline = Pipeline::new(cfg)?;
    let report = evaluate(cfg, &a.run, "eval (in process)", false, &mut |mode, source, opts, on_frame| {
        Ok(replay::run_source(&pipeline, &cfg.learner, source.as_ref(), mode, opts, on_frame)?)
    })?;
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&report)?).with_context(|| format!("--json: cannot write {}", p.display()))?;
    }
    Ok(())
}

fn replay_cmd(cfg: &Config, a: &ReplayArgs) -> Result<()> {
    if a.run.list_frames {
        return list_frames(&a.run);
    }
    let rt = runtime()?;
    let mut client = rt.block_on(farsight::serve::client::perception(&a.server, &a.tls.client()))?;
    evaluate(
        cfg,
        &a.run,
        &format!(
            "replay over gRPC DetectStream ({}{})",
            a.server,
            if a.realtime { ", paced by the time stamps" } else { "" }
        ),
        a.realtime,
        &mut |mode, source, opts, on_frame| Ok(rt.block_on(replay::replay_source(&mut client, source, mode, opts, on_frame))?),
    )?;
    Ok(())
}

fn bench_cmd(cfg: &Config, a: &BenchArgs) -> Result<()> {
    let modes = parse_modes(&a.modes)?;
    let dir = KittiSource::open(&a.kitti).context("--kitti")?;
    let ids = if a.frames.len() == 1 && a.frames[0] == "all" {
        dir.frame_ids()?
    } else {
        a.frames.clone()
    };
    let frames = ids
        .iter()
        .map(|id| dir.frame(id, cfg.limits.max_dim as u32))
        .collect::<Result<Vec<_>, _>>()?;
    let pipeline = Pipeline::new(cfg)?;
    let report = farsight::commands::bench::run(&pipeline, &cfg.learner, &frames, &modes, a.repeat)?;
    print!("{}", farsight::commands::bench::table(&report));
    let sidecar = if a.sidecar_calls > 0 {
        let source = KittiSource::open(&a.kitti).context("--kitti")?;
        let mut reqs = Vec::new();
        for id in &ids {
            reqs.push(replay::request(&source, id, "bench", Default::default(), cfg.limits.max_dim as u32)?.0);
        }
        let exe = std::env::current_exe().context("current executable")?;
        let s = farsight::commands::bench::sidecar(&exe, &pipeline, &reqs, Mode::Dynamic, a.sidecar_calls)?;
        print!("{}", farsight::commands::bench::sidecar_table(&s));
        Some(s)
    } else {
        None
    };
    if let Some(p) = &a.json {
        let v = serde_json::json!({"pipeline": report, "sidecar": sidecar});
        std::fs::write(p, serde_json::to_string_pretty(&v)?).with_context(|| format!("--json: cannot write {}", p.display()))?;
    }
    Ok(())
}

fn calibrate_cmd(cfg: &Config, a: &CalibrateArgs) -> Result<()> {
    use farsight::commands::calibrate;
    let pipeline = Pipeline::new(cfg)?;
    let mut frames = Vec::new();
    for dir in &a.kitti {
        let source = KittiSource::open(dir).with_context(|| format!("--kitti {}", dir.display()))?;
        for id in source.frame_ids()? {
            frames.push(source.frame(&id, cfg.limits.max_dim as u32)?);
        }
    }
    if frames.is_empty() {
        bail!("--kitti: no frames");
    }
    let pairs = calibrate::collect(&pipeline, &frames, |id, paired, alone| {
        tracing::info!(frame = id, paired, alone, "calibrate")
    })?;
    let fits = calibrate::fit(&pairs);
    let names: Vec<String> = a.kitti.iter().map(|d| d.display().to_string()).collect();
    let section = calibrate::toml_section(&fits, &format!("{} ({} frames)", names.join(", "), frames.len()));
    print!("{section}");
    if let Some(p) = &a.out {
        std::fs::write(p, &section).with_context(|| format!("--out: cannot write {}", p.display()))?;
    }
    Ok(())
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("tokio runtime")
}

fn serve_cmd(mut cfg: Config, a: &ServeArgs) -> Result<()> {
    if let Some(g) = &a.grpc_addr {
        cfg.server.grpc_addr = g.clone();
    }
    if let Some(h) = &a.http_addr {
        cfg.server.http_addr = h.clone();
    }
    if let Some(db) = &a.db {
        cfg.learner.db = db.display().to_string();
    }
    let (reset_learner, allow_import) = (a.reset_learner, a.allow_import);
    let foxglove_addr = a.foxglove_addr;
    runtime()?.block_on(async move {
        let live = match foxglove_addr {
            Some(addr) => Some(farsight::serve::foxglove::LiveView::start(addr).await?),
            None => None,
        };
        let opts = farsight::serve::server::RunOptions {
            reset_learner,
            allow_import,
            observer: live.clone().map(|l| l as Arc<dyn farsight::serve::service::FrameObserver>),
        };
        let foxglove = live.as_ref().map(|l| format!(" foxglove={}", l.addr())).unwrap_or_default();
        let grpc = tokio::net::TcpListener::bind(&cfg.server.grpc_addr)
            .await
            .with_context(|| format!("server.grpc_addr: cannot bind {}", cfg.server.grpc_addr))?;
        let http = tokio::net::TcpListener::bind(&cfg.server.http_addr)
            .await
            .with_context(|| format!("server.http_addr: cannot bind {}", cfg.server.http_addr))?;
        farsight::serve::server::run(cfg, grpc, http, opts, farsight::serve::server::shutdown_signal(), |g, h| {
            use std::io::Write;
            println!("farsight serving grpc={g} http={h}{foxglove}");
            let _ = std::io::stdout().flush();
        })
        .await?;
        if let Some(l) = live {
            l.stop().await;
        }
        Ok(())
    })
}

fn client_cmd(cfg: &Config, a: &ClientArgs) -> Result<()> {
    use farsight::proto::v1 as pb;
    let max_dim = cfg.limits.max_dim as u32;
    let options = pb::DetectOptions {
        mode: a.mode.clone(),
        ..Default::default()
    };
    let req = match &a.input.kitti {
        Some(dir) => {
            let id = a.input.frame.as_deref().context("--frame is required with --kitti")?;
            replay::request(&KittiSource::open(dir).context("--kitti")?, id, &a.camera_id, options, max_dim)?.0
        }
        None => file_request(&a.input, &a.camera_id, options)?,
    };
    let (server, tls) = (a.server.clone(), a.tls.client());
    let timeout = a.timeout_ms;
    let resp = runtime()?.block_on(async move {
        let mut client = farsight::serve::client::perception(&server, &tls).await?;
        let mut request = tonic::Request::new(req);
        if timeout > 0 {
            request.set_timeout(std::time::Duration::from_millis(timeout));
        }
        let r = client
            .detect(request)
            .await
            .map_err(|s| anyhow::anyhow!("{:?}: {}", s.code(), s.message()))?;
        anyhow::Ok(r.into_inner())
    })?;
    println!("{}", serde_json::to_string(&response_json(&resp))?);
    Ok(())
}

/// The `detect` JSON from a gRPC response.
fn response_json(r: &farsight::proto::v1::DetectResponse) -> serde_json::Value {
    let dets: Vec<serde_json::Value> = r
        .detections
        .iter()
        .map(|d| {
            let b = d.r#box.unwrap_or_default();
            serde_json::json!({
                "box": [b.x1, b.y1, b.x2, b.y2], "score": d.score, "class": d.class_name, "class_id": d.class_id,
                "distance_m": d.distance_m, "branch": if d.branch == 2 { "far" } else { "near" },
            })
        })
        .collect();
    let tiles: Vec<serde_json::Value> = r
        .tiles
        .iter()
        .map(|t| {
            let b = t.r#box.unwrap_or_default();
            serde_json::json!({"box": [b.x1 as i32, b.y1 as i32, b.x2 as i32, b.y2 as i32], "scale": t.scale})
        })
        .collect();
    let t = r.timings.unwrap_or_default();
    serde_json::json!({
        "frame": r.frame_id, "mode": r.mode, "detections": dets, "tiles": tiles, "decision": r.decision.as_ref().map(|d| serde_json::json!({"score": d.score, "curvature": d.curvature, "density": d.density, "visibility": d.visibility, "stability": d.stability, "threshold": d.threshold, "far_share": d.far_share, "sr_on": d.sr_on, "reason": d.reason, "phase": d.phase, "far_distance_m": d.far_distance_m})),
        "timings_ms": {"stereo": t.stereo_ms, "tiling": t.tiling_ms, "sr": t.sr_ms, "near": t.near_ms, "far": t.far_ms, "fusion": t.fusion_ms, "total": t.total_ms},
    })
}

/// A request from files as they are (`--left` with `--right` or `--depth`, `--calib`).
fn file_request(a: &InputArgs, camera_id: &str, options: farsight::proto::v1::DetectOptions) -> Result<farsight::proto::v1::DetectRequest> {
    use farsight::proto::v1 as pb;
    let read = |p: &Path| std::fs::read(p).with_context(|| format!("cannot read {}", p.display()));
    let encoded = |bytes: Vec<u8>| pb::Image {
        data: Some(pb::image::Data::Encoded(bytes)),
    };
    let left_path = a
        .left
        .as_deref()
        .context("give --left with --right or --depth, or --kitti DIR --frame ID")?;
    let calibration = farsight::proto::v1::Calibration::from(&read_calib(a.calib.as_deref().context("--calib is required with --left")?)?);
    Ok(pb::DetectRequest {
        camera_id: camera_id.into(),
        frame_id: left_path.file_stem().and_then(|s| s.to_str()).unwrap_or("frame").to_string(),
        left: Some(encoded(read(left_path)?)),
        right: a.right.as_deref().map(read).transpose()?.map(encoded),
        depth: a.depth.as_deref().map(read).transpose()?.map(|d| pb::Depth {
            data: Some(pb::depth::Data::PngU16(d)),
        }),
        calibration: Some(calibration),
        options: Some(options),
        capture_time_unix_ns: 0,
    })
}

/// A `farsight serve` child on ephemeral loopback ports; SIGKILLed if dropped before [`Spawned::stop`].
struct Spawned {
    child: std::process::Child,
    grpc: String,
    /// Kept open: the server must never write into a closed pipe.
    _stdout: std::io::BufReader<std::process::ChildStdout>,
}

impl Spawned {
    fn start(config: Option<&Path>, db: &Path) -> Result<Spawned> {
        use std::io::BufRead;
        let exe = std::env::current_exe().context("--spawn: cannot find this executable")?;
        let mut cmd = std::process::Command::new(exe);
        if let Some(c) = config {
            cmd.arg("--config").arg(c);
        }
        cmd.args(["serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--db"])
            .arg(db)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped());
        let mut child = cmd.spawn().context("--spawn: cannot start farsight serve")?;
        let mut line = String::new();
        let out = child.stdout.take().context("--spawn: no stdout")?;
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
                bail!("--spawn: farsight serve did not start ({status:?}; see its log above)")
            }
        }
    }

    /// SIGTERM, then up to 30 s for a clean exit.
    fn stop(mut self) -> Result<std::process::ExitStatus> {
        let pid = libc::pid_t::try_from(self.child.id()).context("pid")?;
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
                bail!("--spawn: the server did not exit within 30 s of SIGTERM");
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

fn load_cmd(cli_config: Option<&Path>, cfg: &Config, a: &LoadArgs) -> Result<()> {
    let rpc: farsight::commands::load::Rpc = a.rpc.parse().map_err(anyhow::Error::msg)?;
    let request = |input: &InputArgs| -> Result<farsight::proto::v1::DetectRequest> {
        let options = farsight::proto::v1::DetectOptions {
            mode: a.mode.clone(),
            ..Default::default()
        };
        match (&input.kitti, &input.frame) {
            (Some(dir), Some(id)) => Ok(replay::request(
                &KittiSource::open(dir).context("--kitti")?,
                id,
                &a.camera_id,
                options,
                cfg.limits.max_dim as u32,
            )?
            .0),
            _ => file_request(input, &a.camera_id, options),
        }
    };
    let requests = match (&a.input.kitti, &a.input.frame) {
        // --kitti without --frame: every frame of the folder, in turn.
        (Some(dir), None) => KittiDir::new(dir)
            .frame_ids()?
            .into_iter()
            .map(|id| {
                request(&InputArgs {
                    left: None,
                    right: None,
                    depth: None,
                    calib: None,
                    kitti: Some(dir.clone()),
                    frame: Some(id),
                })
            })
            .collect::<Result<Vec<_>>>()?,
        _ if a.input.kitti.is_some() || a.input.left.is_some() => vec![request(&a.input)?],
        _ => {
            let (w, h) = a
                .synthetic
                .split_once('x')
                .and_then(|(w, h)| Some((w.parse().ok()?, h.parse().ok()?)))
                .with_context(|| format!("--synthetic: {:?} is not WIDTHxHEIGHT", a.synthetic))?;
            vec![farsight::commands::load::synthetic_request(w, h, &a.camera_id, &a.mode)?]
        }
    };
    if a.spawn && a.tls.client() != Default::default() {
        bail!("--tls-ca/--tls-cert/--tls-key: not with --spawn (the spawned server is plaintext on loopback)");
    }
    let spawned = if a.spawn {
        let db =
            a.db.clone()
                .unwrap_or_else(|| std::env::temp_dir().join(format!("farsight-load-{}.db", std::process::id())));
        Some(Spawned::start(cli_config, &db)?)
    } else {
        None
    };
    let opts = farsight::commands::load::LoadOptions {
        server: spawned.as_ref().map_or(a.server.clone(), |s| format!("http://{}", s.grpc)),
        tls: a.tls.client(),
        streams: a.streams,
        duration: std::time::Duration::try_from_secs_f64(a.seconds)
            .map_err(|_| anyhow::anyhow!("--seconds: {} is not a duration", a.seconds))?,
        rpc,
        requests,
        frame_timeout: std::time::Duration::from_millis(a.frame_timeout_ms.max(1)),
        backoff: std::time::Duration::from_millis(a.backoff_ms),
        pid: spawned.as_ref().map(|s| s.child.id()).or(a.pid),
    };
    let report = runtime()?.block_on(farsight::commands::load::run(&opts))?;
    let exit = spawned.map(Spawned::stop).transpose()?;
    print!("{}", report.table());
    if let Some(s) = exit {
        println!("  spawned server exited: {s}");
    }
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&report)?).with_context(|| format!("--json: cannot write {}", p.display()))?;
    }
    let bad = report.unexpected_codes();
    if !bad.is_empty() {
        bail!(
            "answers other than OK/SKIPPED/RESOURCE_EXHAUSTED: {bad:?}; first messages: {:?}",
            report.unexpected
        );
    }
    if exit.is_some_and(|s| !s.success()) {
        bail!("the spawned server exited with {exit:?}");
    }
    Ok(())
}

fn write_or_print(out: Option<&Path>, text: &str) -> Result<()> {
    match out {
        Some(p) => std::fs::write(p, text).with_context(|| format!("--out: cannot write {}", p.display())),
        None => {
            use std::io::Write;
            let mut so = std::io::stdout().lock();
            so.write_all(text.as_bytes()).and_then(|()| so.flush()).context("standard output")
        }
    }
}

fn learner_cmd(cfg: &Config, cmd: &LearnerCmd) -> Result<()> {
    use farsight::commands::learner as lc;
    let limits = farsight::learner::transfer::Limits {
        max_tiles: cfg.tiling.max_tiles,
        max_camera_id_len: cfg.server.max_camera_id_len,
    };
    match cmd {
        LearnerCmd::Export(a) => {
            let target = a.target.target(cfg);
            let doc = runtime()?.block_on(lc::export(&target, a.camera.as_deref()))?;
            write_or_print(a.out.as_deref(), &doc.to_json())
        }
        LearnerCmd::Import(a) => {
            let target = a.target.target(cfg);
            let text = lc::read_document(&a.file)?;
            let opts = farsight::learner::transfer::ImportOptions {
                rename: a.as_camera.clone(),
                phase: a.phase.map(|p| match p {
                    ImportPhase::Learn => farsight::learner::Phase::Learn,
                    ImportPhase::Optimize => farsight::learner::Phase::Optimize,
                }),
                replace: a.replace,
            };
            let origin = a.file.display().to_string();
            let done = runtime()?.block_on(lc::import(&target, &origin, &text, &opts, &cfg.learner, &limits))?;
            for c in &done.cameras {
                println!(
                    "imported {} into {}: phase {}, threshold {:.4}, {} frames seen",
                    c.camera_id, done.target, c.phase, c.threshold, c.frames_seen
                );
            }
            Ok(())
        }
        LearnerCmd::Merge(a) => {
            let doc = lc::merge(&a.files, a.camera.as_deref(), &a.as_camera, &limits)?;
            write_or_print(a.out.as_deref(), &doc.to_json())
        }
    }
}

fn soak_cmd(cfg: &Config, a: &SoakArgs) -> Result<()> {
    use farsight::learner::{
        soak::SyntheticCamera,
        store::{Retention, Store},
        Learners,
    };
    use std::io::Write;
    let cfg = cfg.clone();
    runtime()?.block_on(async move {
        let store = Store::open(&a.db, false).await?.with_retention(Retention::of(&cfg.learner)).await?;
        let learners = Learners::new(&cfg.learner, cfg.tiling.max_tiles, store.load_all().await?);
        // Synthetic frames whose far pass finds something by a known rule (learner::soak).
        let mut camera = SyntheticCamera::new(0x9E37_79B9_7F4A_7C15 ^ u64::from(std::process::id()));
        let mut n = 0u64;
        while a.frames == 0 || n < a.frames {
            let (params, recent) = learners.params(&a.camera_id);
            let frame = camera.frame(&params, &recent);
            learners.observe(&a.camera_id, frame.outcome());
            let (states, history) = learners.take_pending();
            store.save(&states, &history).await?;
            if let Some(s) = states.iter().find(|s| s.camera_id == a.camera_id) {
                println!("committed {} {} {}", s.camera_id, s.frames_seen, s.threshold());
                let _ = std::io::stdout().flush();
            }
            n += 1;
        }
        if let Some(s) = learners.get(&a.camera_id) {
            let st = s.stats();
            eprintln!(
                "{}: {} frames, phase {}, activation {:.2}, {:.2e} yield/ms, capture {}",
                s.camera_id,
                s.frames_seen,
                s.phase.as_str(),
                st.activation_ratio,
                st.yield_per_ms,
                st.capture.map_or("unknown".into(), |c| format!("{:.2}", c))
            );
        }
        store.close().await;
        anyhow::Ok(())
    })
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let run = || -> Result<()> {
        let cfg = Config::load(cli.config.as_deref())?;
        farsight::logging::init(&cfg.log);
        match &cli.cmd {
            Cmd::Detect(a) => detect(&cfg, a),
            Cmd::Eval(a) => eval_cmd(&cfg, a),
            Cmd::Replay(a) => replay_cmd(&cfg, a),
            Cmd::Bench(a) => bench_cmd(&cfg, a),
            Cmd::Calibrate(a) => calibrate_cmd(&cfg, a),
            Cmd::Serve(a) => serve_cmd(cfg, a),
            Cmd::Client(a) => client_cmd(&cfg, a),
            Cmd::Load(a) => load_cmd(cli.config.as_deref(), &cfg, a),
            Cmd::Learner(a) => learner_cmd(&cfg, a),
            Cmd::Report(a) => report_cmd(&cfg, a),
            Cmd::SoakLearner(a) => soak_cmd(&cfg, a),
        }
    };
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // Each cause once: errors that already show their source in their message (`sr.x4.model:
            // model …: …`) are not followed by it again.
            let mut msg: Vec<String> = Vec::new();
            for c in e.chain().map(|c| c.to_string()) {
                if !msg.last().is_some_and(|prev| prev.ends_with(&c)) {
                    msg.push(c);
                }
            }
            eprintln!("error: {}", msg.join(": "));
            ExitCode::FAILURE
        }
    }
}
