//! `farsight eval`, `farsight replay` and `farsight report merge`: every mode over the frames of a
//! KITTI folder or a recording (in process, or streamed through a sidecar), evaluated against the
//! labels, printed as the headline table and written as the report, COCO files, charts, overlays
//! and (with `--out-mcap`) an annotated recording.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use clap::{Args, Subcommand};

use crate::commands::args::{self, ArgsError, CalibArgs, DriveArgs, TlsArgs};
use crate::config::Config;
use crate::eval::kitti::{KittiLabel, KittiSource};
use crate::eval::kitti_results::KittiResultsError;
use crate::eval::matching::{MatchConfig, Protocol};
use crate::eval::merge::MergeError;
use crate::eval::plots::PlotError;
use crate::eval::replay::{self, DriveFrames, FrameInfo, FrameSource, KittiFrames, Plan, RecordingFrames, ReplayError, RunOptions};
use crate::eval::report::{self, DatasetInfo, FrameRecord, ModeRun, Report, ReportError};
use crate::eval::resample::Resample;
use crate::pipeline::{Mode, Pipeline, PipelineError};
use crate::recordings::mcap_in::{McapOptions, Recording};
use crate::recordings::mcap_out::McapOutput;
use crate::recordings::RecordingError;
use crate::serve::client::ClientError;

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A missing or refused argument, or a combination of them; the message names the flag.
    #[error("{0}")]
    Usage(String),
    #[error(transparent)]
    Args(#[from] ArgsError),
    #[error("--kitti: {0}")]
    Plan(#[source] ReplayError),
    #[error(transparent)]
    Replay(#[from] ReplayError),
    #[error(transparent)]
    Recording(#[from] RecordingError),
    #[error("progress template: {0}")]
    Progress(#[source] indicatif::style::TemplateError),
    #[error(transparent)]
    Report(#[from] ReportError),
    #[error(transparent)]
    Plot(#[from] PlotError),
    #[error(transparent)]
    KittiResults(#[from] KittiResultsError),
    #[error(transparent)]
    Merge(#[from] MergeError),
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    #[error(transparent)]
    Connect(#[from] ClientError),
    /// A file of the output could not be written; the message names it.
    #[error("{0}")]
    Io(String),
}

fn usage(m: impl Into<String>) -> RunError {
    RunError::Usage(m.into())
}

#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// A KITTI folder: the object layout (image_2, image_3, calib, label_2, velodyne), a raw
    /// drive (image_02/data, image_03/data, velodyne_points/data, calib_*.txt; no labels) or an
    /// odometry sequence (sequences/NN: image_2, image_3, calib.txt, times.txt; no labels).
    #[arg(long, required_unless_present_any = ["mcap", "left"], conflicts_with_all = ["mcap", "left"])]
    pub kitti: Option<PathBuf>,
    #[command(flatten)]
    pub recording: McapArgs,
    /// A plain drive: the left camera's folder of images (PNG/JPEG, paired with --right's in
    /// name order; timed by --rate or --times) or its video file (timed by the container), with
    /// a calibration (--calib …; docs/CAMERAS.md).
    #[arg(long, requires = "right", conflicts_with = "mcap")]
    pub left: Option<PathBuf>,
    /// A plain drive: the right camera's folder of images or video file.
    #[arg(long, requires = "left")]
    pub right: Option<PathBuf>,
    /// The drive's calibration, and --rectify (drives and recordings).
    #[command(flatten)]
    pub calib: CalibArgs,
    #[command(flatten)]
    pub drive: DriveArgs,
    /// Comma-separated modes, or `all`.
    #[arg(long, default_value = "baseline,sahi,full-sr,static,dynamic,adaptive", value_delimiter = ',')]
    pub modes: Vec<String>,
    /// Only these frame ids (default: every frame of the folder or drive; a drive's ids are its
    /// left files' stems, a video's 000000, 000001, …).
    #[arg(long, value_delimiter = ',')]
    pub frames: Vec<String>,
    /// IoU for a true detection (KITTI's 0.7 for vehicles is reported beside it).
    #[arg(long, default_value_t = 0.5)]
    pub iou: f32,
    /// `kitti`: vehicles = Car/Van/Truck/Tram, detections on DontCare ignored; `reference`: the
    /// counting of MODELS.md's reference figures (Misc is a vehicle, detections on DontCare false);
    /// `kitti-official`: as `kitti`, plus KITTI's own per-class 2-D AP_R40 (docs/EVALUATION.md).
    #[arg(long, default_value = "kitti")]
    pub protocol: String,
    /// Write the report here: report.json, report.md, charts, overlays, COCO files.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Frames drawn as overlays into --out.
    #[arg(long, default_value_t = 3)]
    pub overlays: usize,
    /// Camera id of the frames (the adaptive learner is per camera).
    #[arg(long, default_value = "kitti")]
    pub camera_id: String,
    /// Only every N-th frame of the list, starting at the I-th (1-based); with --out, also
    /// writes shard.json for `farsight report merge` (docs/FLEET.md).
    #[arg(long, value_name = "I/N")]
    pub shard: Option<replay::Shard>,
    /// Print the frame ids the run would process (after --frames and --shard), one a line, and stop.
    #[arg(long, env = "FARSIGHT_LIST_FRAMES", value_parser = clap::builder::BoolishValueParser::new())]
    pub list_frames: bool,
    /// The mode every other mode is compared with (paired bootstrap, who found what; default:
    /// sahi when it runs, else baseline).
    #[arg(long)]
    pub reference: Option<String>,
    /// Also write every mode's detections as KITTI object result files, DIR/<mode>/<frame>.txt.
    #[arg(long, value_name = "DIR")]
    pub kitti_results: Option<PathBuf>,
    /// A lower-resolution camera: images shrunk by S (area filter), calibration and label boxes
    /// scaled, distances kept; 0 < S <= 1, 1 = as recorded (KITTI folders; docs/EVALUATION.md).
    #[arg(long, value_name = "S", default_value = "1")]
    pub resample: Resample,
}

/// A recorded drive (docs/RECORDINGS.md).
#[derive(Debug, Clone, Args)]
pub struct McapArgs {
    /// An MCAP recording: a ROS 2 bag or a Foxglove recording (stereo, or RGB-D with a depth topic).
    #[arg(long)]
    pub mcap: Option<PathBuf>,
    /// Left image topic (default: the image topic whose name holds "left").
    #[arg(long, requires = "mcap")]
    pub left_topic: Option<String>,
    /// Right image topic (default: the image topic whose name holds "right").
    #[arg(long, requires = "mcap")]
    pub right_topic: Option<String>,
    /// Left calibration topic (default: the CameraInfo/CameraCalibration topic beside the left images).
    #[arg(long, requires = "mcap")]
    pub left_info_topic: Option<String>,
    /// Right calibration topic (default: the one beside the right images).
    #[arg(long, requires = "mcap")]
    pub right_info_topic: Option<String>,
    /// A depth image topic (32FC1 metres, 16UC1 millimetres): RGB-D input with the left camera.
    #[arg(long, requires = "mcap", conflicts_with = "right_topic")]
    pub depth_topic: Option<String>,
    /// RGB-D: the depth sensor's baseline in metres (fusion's distance-error model needs f·b).
    #[arg(long, requires = "mcap")]
    pub depth_baseline_m: Option<f64>,
    /// Left and right (or depth) header stamps at most this far apart make a pair, milliseconds.
    #[arg(long, default_value_t = 5.0, requires = "mcap")]
    pub sync_tolerance_ms: f64,
    /// Write an annotated MCAP here: the left images, foxglove.ImageAnnotations, detections and
    /// decisions per pair (one mode).
    #[arg(long, requires = "mcap")]
    pub out_mcap: Option<PathBuf>,
}

#[derive(Debug, Clone, Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// Also run every mode's frames when their time stamps say they are due, in this process,
    /// scheduled as the sidecar schedules a real-time stream (`[schedule]`: the newest frame
    /// wins, a far budget per frame), and judge each frame by the answer that was ready when it
    /// was due (docs/EVALUATION.md).
    #[arg(long)]
    pub realtime: bool,
    /// Also write report.json's content here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Also run both gate policies (`yield`, adaptive's, and `paper`, the paper's `S > θ`) over
    /// the KITTI folder's frames looped N times through one camera's learner, side by side
    /// (docs/LEARNER.md): per phase the activation, far true detections, far detections per
    /// second of far path. The first loop runs through the pipeline, later loops replay its
    /// outcomes. The table goes to stdout, and to report.md and gate.md under --out.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub gate_loops: usize,
}

#[derive(Debug, Clone, Args)]
pub struct ReplayArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// The sidecar's gRPC address (https:// for TLS, with --tls-ca).
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub server: String,
    /// Also stream every mode's frames when the time stamps say they are due (times.txt of an
    /// odometry sequence, a recording's stamps), each stamped as captured then, and judge each
    /// frame by the answer the client had when it was due (docs/EVALUATION.md): late frames,
    /// latency, per-stage times, agreement with the offline run (recall with labels).
    #[arg(long)]
    pub realtime: bool,
    /// What a paced (--realtime) stream sends: `raw` = each frame's pixels, decoded before it is
    /// due, as a camera delivers them; `encoded` = the image files' own bytes (the sidecar then
    /// decodes them within each frame's latency). Unpaced runs always send the files.
    #[arg(long, value_enum, default_value = "raw", requires = "realtime")]
    pub pixels: replay::Pixels,
    #[command(flatten)]
    pub tls: TlsArgs,
}

#[derive(Debug, Clone, Subcommand)]
pub enum ReportCmd {
    /// Combine the --out folders of `eval|replay --shard I/N` (all N shards of one run) into the
    /// report, COCO files and charts one unsharded run gives.
    Merge(ReportMergeArgs),
}

#[derive(Debug, Clone, Args)]
pub struct ReportMergeArgs {
    /// The shards' --out folders (each holds shard.json).
    #[arg(required = true)]
    pub dirs: Vec<PathBuf>,
    /// Write the merged report here.
    #[arg(long)]
    pub out: PathBuf,
    /// Also write report.json's content here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// How one mode runs over the frames (in process or over gRPC), reporting each record.
pub type RunMode<'a> = dyn FnMut(Mode, Arc<dyn FrameSource>, &RunOptions, &mut dyn FnMut(&FrameInfo, &FrameRecord)) -> Result<Vec<FrameRecord>, ReplayError>
    + 'a;

/// Where the frames come from.
enum Input {
    Kitti(Plan),
    Recording(Arc<RecordingFrames>),
    Drive(Arc<DriveFrames>),
}

/// The plain drive of `a` (`--left`/`--right` folders or videos and a calibration), its
/// calibration printed to stderr.
pub fn open_drive(
    cfg: &Config,
    left: &Path,
    right: &Path,
    a: &CalibArgs,
    d: &DriveArgs,
    frames: &[String],
) -> Result<Arc<DriveFrames>, RunError> {
    let drive = args::open_drive(left, right, a, d, cfg.limits.max_dim as u32)?;
    let c = &drive.calibration;
    eprintln!(
        "drive {} + {} ({}{}): calibration {} ({}), {}",
        left.display(),
        right.display(),
        drive.layout(),
        drive.pairs().map_or(String::new(), |n| format!(", {n} pairs")),
        c.format.as_str(),
        c.source,
        if drive.cameras.is_some() {
            "rectified before stereo (boxes and depth in the rectified left image)"
        } else {
            "taken as rectified"
        }
    );
    Ok(Arc::new(DriveFrames {
        drive,
        ids: (!frames.is_empty()).then(|| frames.iter().cloned().collect()),
    }))
}

/// The recording of `a`, its topics chosen (printed to stderr).
pub fn open_recording(
    cfg: &Config,
    path: &Path,
    a: &McapArgs,
    rectify: crate::calibration::RectifyMode,
) -> Result<Arc<RecordingFrames>, RunError> {
    let options = McapOptions {
        left_topic: a.left_topic.clone(),
        right_topic: a.right_topic.clone(),
        left_info_topic: a.left_info_topic.clone(),
        right_info_topic: a.right_info_topic.clone(),
        depth_topic: a.depth_topic.clone(),
        sync_tolerance_ms: a.sync_tolerance_ms,
        depth_baseline_m: a.depth_baseline_m,
        max_dim: cfg.limits.max_dim as u32,
        rectify,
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
pub fn report_pass(source: &RecordingFrames) {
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
pub fn write_annotated(out: &mut McapOutput, camera_id: &str, mode: Mode, info: &FrameInfo, r: &FrameRecord) -> Result<(), RunError> {
    use crate::recordings::annotate::{learner_from_decision, Annotated, LeftImage};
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
        forecast: r.forecast,
    })?;
    Ok(())
}

/// Runs every mode over the frames with `run`, prints the headline table and writes the report.
pub fn evaluate(cfg: &Config, a: &RunArgs, how: &str, realtime: bool, run: &mut RunMode) -> Result<Report, RunError> {
    let modes = args::parse_modes(&a.modes)?;
    let protocol: Protocol = a.protocol.parse().map_err(|e| usage(format!("--protocol: {e}")))?;
    let reference = match &a.reference {
        Some(r) => {
            let m: Mode = r.parse().map_err(|e| usage(format!("--reference: {e}")))?;
            if !modes.contains(&m) {
                return Err(usage(format!("--reference: mode {r} is not among --modes")));
            }
            Some(m)
        }
        None => None,
    };
    let max_dim = cfg.limits.max_dim as u32;
    let overlays = if a.out.is_some() { a.overlays } else { 0 };
    let mut shard = None;
    if a.kitti.is_some() && (a.calib.given() || a.calib.rectify != Default::default()) {
        return Err(usage(
            "--calib/--fx/--rectify: a KITTI folder holds its own (rectified) calibration",
        ));
    }
    if a.recording.mcap.is_some() && a.calib.given() {
        return Err(usage(
            "--calib/--fx: a recording carries its calibration (CameraInfo); --rectify chooses whether raw pairs are rectified",
        ));
    }
    if a.left.is_none() && (a.drive.rate.is_some() || a.drive.times.is_some()) {
        return Err(usage("--rate/--times: time a drive of image folders (--left DIR --right DIR)"));
    }
    let input = match (&a.kitti, &a.recording.mcap) {
        (None, None) if a.left.is_some() => {
            let (Some(l), Some(r)) = (&a.left, &a.right) else {
                return Err(usage("--left and --right: give both (two folders or two videos)"));
            };
            if a.shard.is_some() {
                return Err(usage(
                    "--shard: shards select KITTI frames; a drive is replayed whole (or its --frames)",
                ));
            }
            if !a.resample.is_identity() {
                return Err(usage(
                    "--resample: resamples KITTI folders; a drive is replayed at its own resolution",
                ));
            }
            Input::Drive(open_drive(cfg, l, r, &a.calib, &a.drive, &a.frames)?)
        }
        (Some(dir), _) => {
            let mut plan = Plan::open_resampled(dir, &a.frames, &modes, overlays, a.resample).map_err(RunError::Plan)?;
            if realtime && plan.ids.iter().any(|id| plan.source.time_s(id).is_none()) {
                return Err(usage(format!(
                    "--realtime: {} has no time stamps for its frames (a KITTI odometry sequence with times.txt has)",
                    dir.display()
                )));
            }
            if realtime && a.shard.is_some() {
                return Err(usage(
                    "--realtime with --shard: a streaming run is judged over the whole sequence in one stream; run it unsharded",
                ));
            }
            shard = a.shard.map(|s| plan.select_shard(s));
            if shard.is_some() && modes.iter().any(Mode::is_adaptive) {
                eprintln!("note: --shard: the adaptive modes' learners see only this shard's frames, so their figures are not those of an unsharded run");
            }
            Input::Kitti(plan)
        }
        (None, Some(path)) => {
            if !a.frames.is_empty() {
                return Err(usage("--frames: frame ids select KITTI frames; a recording is replayed whole"));
            }
            if a.shard.is_some() {
                return Err(usage("--shard: shards select KITTI frames; a recording is replayed whole"));
            }
            if !a.resample.is_identity() {
                return Err(usage(
                    "--resample: resamples KITTI folders (images, calibration, labels); a recording is replayed at its own resolution",
                ));
            }
            Input::Recording(open_recording(cfg, path, &a.recording, a.calib.rectify)?)
        }
        (None, None) => return Err(usage("give --kitti DIR, --mcap FILE or --left/--right (a drive)")),
    };
    let mut out_mcap = match &a.recording.out_mcap {
        Some(_) if modes.len() != 1 => {
            return Err(usage(
                "--out-mcap: annotates one mode; give one with --modes (e.g. --modes adaptive)",
            ))
        }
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
        Input::Drive(d) => (
            d.clone() as Arc<dyn FrameSource>,
            BTreeMap::new(),
            d.drive.pairs().filter(|_| d.ids.is_none()),
        ),
    };
    let style = indicatif::ProgressStyle::with_template("{prefix:>9} [{bar:30}] {pos}/{len} frames  {msg}  {elapsed}")
        .map_err(RunError::Progress)?
        .progress_chars("=> ");
    let mut runs = Vec::new();
    for &mode in &modes {
        let len = known.or_else(|| match &input {
            Input::Recording(r) => r.summary().map(|s| s.frames),
            Input::Kitti(_) | Input::Drive(_) => None,
        });
        let bar = indicatif::ProgressBar::new(len.unwrap_or(0) as u64)
            .with_style(style.clone())
            .with_prefix(mode.as_str());
        let mut opts = match &input {
            Input::Kitti(plan) => plan.options(mode, &a.camera_id, max_dim),
            Input::Recording(_) | Input::Drive(_) => RunOptions {
                camera_id: a.camera_id.clone(),
                max_dim,
                keep_depth: Default::default(),
                realtime: false,
                pixels: Default::default(),
            },
        };
        // Under --realtime the frames run twice: first as fast as they go (the offline run, which
        // also warms the sidecar), then paced by their time stamps (the streaming run).
        opts.realtime = false;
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
            return Err(usage(format!(
                "mode {mode}: no frame could be processed (see the skipped messages above)"
            )));
        }
        let ms = frames.iter().map(|f| f.client_ms).sum::<f64>() / frames.len().max(1) as f64;
        tracing::info!(mode = mode.as_str(), frames = frames.len(), ms_per_frame = ms, "mode done");
        if let Some(f) = frames.iter().find(|f| realtime && f.t_s.is_none()) {
            return Err(usage(format!(
                "--realtime: frame {} has no time stamp to be paced by (a recording's log or header stamps, an odometry sequence's times.txt)",
                f.frame_id
            )));
        }
        let streamed = if realtime {
            let bar = indicatif::ProgressBar::new(frames.len() as u64)
                .with_style(style.clone())
                .with_prefix(format!("{mode} rt"));
            opts.realtime = true;
            let paced = run(mode, source.clone(), &opts, &mut |_, r| {
                bar.set_message(format!("{} {}", r.frame_id, r.skipped.as_deref().unwrap_or("")));
                bar.inc(1);
            })?;
            bar.finish_and_clear();
            let late = crate::eval::streaming::evaluate(&paced, Some(&frames), &labels, &Default::default()).map_or(0, |r| r.late_frames);
            tracing::info!(mode = mode.as_str(), frames = paced.len(), late, "mode streamed");
            Some(paced)
        } else {
            None
        };
        runs.push(ModeRun { mode, frames, streamed });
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
                resample: 1.0,
            }
        }
        Input::Drive(d) => {
            let frames = runs.first().map_or(0, |m| m.frames.len());
            DatasetInfo {
                path: format!("{} + {}", d.drive.left.display(), d.drive.right.display()),
                layout: format!("drive ({})", d.drive.layout()),
                frames,
                labelled_frames: 0,
                stereo_frames: frames,
                resample: 1.0,
            }
        }
    };
    let report = report::build(how, dataset, &runs, &labels, protocol, a.iou, reference);
    if let Some(dir) = &a.kitti_results {
        let folders = crate::eval::kitti_results::write(dir, &runs)?;
        eprintln!("wrote KITTI result files into {} folders under {}", folders.len(), dir.display());
    }
    if let Some(out) = out_mcap {
        let n = out.frames();
        let path = out.close()?;
        eprintln!("wrote {n} annotated frames into {}", path.display());
    }
    let (overlay_ids, kitti_source) = match &input {
        Input::Kitti(plan) => (plan.overlay_ids.as_slice(), Some(&plan.source)),
        Input::Recording(_) | Input::Drive(_) => (&[][..], None),
    };
    publish(cfg, &report, &runs, &labels, a.out.as_deref(), overlay_ids, kitti_source)?;
    if let (Some(info), Some(out), Input::Kitti(plan)) = (&shard, &a.out, &input) {
        let meta = crate::eval::merge::RunMeta {
            source: how.to_string(),
            dataset: report.dataset.clone(),
            protocol,
            iou: a.iou,
            camera_id: a.camera_id.clone(),
        };
        let files = crate::eval::merge::write(out, info, &meta, &plan.labels, &runs)?;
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
pub fn publish(
    cfg: &Config,
    report: &Report,
    runs: &[ModeRun],
    labels: &BTreeMap<String, Vec<KittiLabel>>,
    out: Option<&Path>,
    overlay_ids: &[String],
    source: Option<&KittiSource>,
) -> Result<(), RunError> {
    let max_dim = cfg.limits.max_dim as u32;
    print!("{}", report.headline_table());
    if !report.comparisons.is_empty() {
        print!("{}", report.comparison_table());
    }
    if let Some(out) = out {
        let mut files = report::write(out, report, runs, labels)?;
        let overlay_ids = if source.is_some() { overlay_ids } else { &[] };
        files.extend(crate::eval::plots::write(
            out,
            report,
            runs,
            overlay_ids,
            labels,
            cfg.stereo.far_m,
            |id| match source {
                Some(s) => s.frame(id, max_dim),
                None => Err(crate::eval::kitti::KittiError::Frame {
                    id: id.into(),
                    detail: "no dataset to draw from".into(),
                }),
            },
        )?);
        if let Some(src) = source {
            files.extend(crate::eval::gallery::write(out, report, labels, |id| src.left_image(id, max_dim))?);
        }
        eprintln!("wrote {} files into {}", files.len(), out.display());
    }
    Ok(())
}

/// `--list-frames`: the frame ids a run would process.
pub fn list_frames(a: &RunArgs) -> Result<(), RunError> {
    let modes = args::parse_modes(&a.modes)?;
    let Some(dir) = &a.kitti else {
        return Err(usage("--list-frames: lists the frames of a KITTI folder; give --kitti DIR"));
    };
    let mut plan = Plan::open(dir, &a.frames, &modes, 0).map_err(RunError::Plan)?;
    if let Some(s) = a.shard {
        plan.select_shard(s);
    }
    let mut text = plan.ids.join("\n");
    text.push('\n');
    Ok(args::write_or_print(None, &text)?)
}

/// `farsight report merge`.
pub fn report(cfg: &Config, cmd: &ReportCmd) -> Result<(), RunError> {
    let ReportCmd::Merge(a) = cmd;
    for d in &a.dirs {
        if d == &a.out
            || std::fs::canonicalize(d)
                .ok()
                .is_some_and(|c| std::fs::canonicalize(&a.out).ok() == Some(c))
        {
            return Err(usage(format!(
                "--out: {} is one of the shard folders; write the merged report elsewhere",
                a.out.display()
            )));
        }
    }
    let m = crate::eval::merge::merge(&a.dirs)?;
    let source = KittiSource::open(std::path::Path::new(&m.run.dataset.path))
        .ok()
        .zip(Resample::new(m.run.dataset.resample).ok())
        .map(|(s, r)| s.with_resample(r));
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
        args::write_json(p, &report)?;
    }
    Ok(())
}

/// `farsight eval`.
pub fn eval(cfg: &Config, a: &EvalArgs) -> Result<(), RunError> {
    if a.run.list_frames {
        return list_frames(&a.run);
    }
    if a.gate_loops > 0 && (a.run.kitti.is_none() || !a.run.resample.is_identity() || a.run.shard.is_some()) {
        return Err(usage(
            "--gate-loops: needs --kitti, at the frames' own scale (no --resample) and unsharded",
        ));
    }
    let pipeline = Pipeline::new(cfg)?;
    let how = if a.realtime {
        "eval (in process, paced by the time stamps)"
    } else {
        "eval (in process)"
    };
    let report = evaluate(cfg, &a.run, how, a.realtime, &mut |mode, source, opts, on_frame| {
        if opts.realtime {
            replay::run_source_realtime(&pipeline, &cfg.learner, &cfg.schedule, source.as_ref(), mode, opts, on_frame)
        } else {
            replay::run_source(&pipeline, &cfg.learner, source.as_ref(), mode, opts, on_frame)
        }
    })?;
    if let Some(p) = &a.json {
        args::write_json(p, &report)?;
    }
    if let (Some(dir), true) = (&a.run.kitti, a.gate_loops > 0) {
        gate_policies(cfg, &pipeline, &a.run, dir, a.gate_loops)?;
    }
    Ok(())
}

/// `eval --gate-loops N`: both gate policies over the folder's frames looped N times
/// ([`crate::eval::gate::compare_policies`]); the table to stdout, report.md and gate.md.
fn gate_policies(cfg: &Config, pipeline: &Pipeline, a: &RunArgs, dir: &Path, loops: usize) -> Result<(), RunError> {
    let source = KittiSource::open(dir).map_err(|e| RunError::Replay(e.into()))?;
    let ids = if a.frames.is_empty() {
        source.frame_ids().map_err(|e| RunError::Replay(e.into()))?
    } else {
        a.frames.clone()
    };
    let protocol: Protocol = a.protocol.parse().map_err(|e| usage(format!("--protocol: {e}")))?;
    let runs = crate::eval::gate::compare_policies(
        pipeline,
        &cfg.learner,
        &source,
        &ids,
        crate::eval::gate::Loops { loops, real_loops: 1 },
        &MatchConfig::new(protocol, a.iou),
    )?;
    let section = format!(
        "\n## Gate policies over {loops} loops\n\n{} frames looped {loops} times through one camera's learner per policy \
         (`yield`: mode adaptive's gate; `paper`: the paper's S > θ, mode adaptive-paper); far-path time is dynamic's \
         measured time on the frames each gate ran (docs/LEARNER.md).\n\n{}",
        ids.len(),
        crate::eval::gate::policy_table(&runs)
    );
    print!("{section}");
    if let Some(out) = &a.out {
        let write = |name: &str, text: &str, append: bool| -> Result<(), RunError> {
            let path = out.join(name);
            let r = if append {
                std::fs::OpenOptions::new()
                    .append(true)
                    .open(&path)
                    .and_then(|mut f| std::io::Write::write_all(&mut f, text.as_bytes()))
            } else {
                std::fs::write(&path, text)
            };
            r.map_err(|e| RunError::Io(format!("{}: {e}", path.display())))
        };
        write("report.md", &section, true)?;
        write("gate.md", section.trim_start(), false)?;
    }
    Ok(())
}

/// `farsight replay`.
pub fn replay(cfg: &Config, a: &ReplayArgs) -> Result<(), RunError> {
    if a.run.list_frames {
        return list_frames(&a.run);
    }
    let rt = args::runtime()?;
    let mut client = rt.block_on(crate::serve::client::perception(&a.server, &a.tls.client()))?;
    evaluate(
        cfg,
        &a.run,
        &format!(
            "replay over gRPC DetectStream ({}{})",
            a.server,
            if a.realtime { ", paced by the time stamps" } else { "" }
        ),
        a.realtime,
        &mut |mode, source, opts, on_frame| {
            let opts = RunOptions {
                pixels: a.pixels,
                ..opts.clone()
            };
            rt.block_on(replay::replay_source(&mut client, source, mode, &opts, on_frame))
        },
    )?;
    Ok(())
}
