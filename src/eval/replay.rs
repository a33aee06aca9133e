//! Running a KITTI folder frame by frame, per mode: through a running sidecar's `DetectStream`
//! ([`replay_mode`], `farsight replay`) or through the pipeline in this process
//! ([`run_in_process`], `farsight eval`). Both give the same [`FrameRecord`]s, so one report
//! serves both, and on the same frames both give identical detections:
//!
//! * requests carry the image files' own bytes (decoded by the same OpenCV call as a local read),
//!   and frames without a right view carry the projected Velodyne depth as raw float32 metres, so
//!   no depth is quantised on the way;
//! * mode `adaptive` runs through [`Learners::run_adaptive`] in both: replay first resets the
//!   sidecar's learner for its camera, the local run starts a fresh in-memory learner.
//!
//! With [`RunOptions::realtime`] (`replay --realtime`, a sequence with time stamps) each frame is
//! sent when it is due by `times.txt`, counted from the first frame's sending, whatever the
//! answers do; each record keeps when it was due and when its answer came ([`Paced`]).

use std::collections::{BTreeMap, HashSet};
use std::time::Instant;

use opencv::prelude::*;
use tokio_stream::wrappers::ReceiverStream;

use crate::eval::kitti::{KittiError, KittiLabel, KittiSource};
use crate::eval::record::{FrameRecord, LearnerSample, Paced};
use crate::eval::report::DatasetInfo;
use crate::frame::{BBox, Branch, Calibration, Detection, FrameInput, Tile};
use crate::image_io::{self, ImageError};
use crate::learner::{LearnerConfig, Learners};
use crate::pipeline::{FrameResult, Mode, Pipeline, PipelineError, StageTimings};
use crate::proto::v1 as pb;

#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(transparent)]
    Kitti(#[from] KittiError),
    #[error(transparent)]
    Image(#[from] ImageError),
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    #[error("{path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("mode {mode}: {rpc}: {code:?}: {message}")]
    Rpc {
        mode: &'static str,
        rpc: &'static str,
        code: tonic::Code,
        message: String,
    },
    #[error("mode {mode}: {detail}")]
    Stream { mode: &'static str, detail: String },
    #[error("replay: opencv: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error("{path}: {source}")]
    ImageFile { path: String, source: ImageError },
    #[error("--realtime: {0}")]
    Realtime(String),
}

/// How frames are run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The camera id of every frame (the adaptive learner is per camera).
    pub camera_id: String,
    /// Largest accepted image side when reading frames.
    pub max_dim: u32,
    /// Frames whose depth map is kept in their record (for overlays).
    pub keep_depth: HashSet<String>,
    /// Send each frame when `times.txt` says it is due (replay over a sequence only).
    pub realtime: bool,
}

impl Default for RunOptions {
    fn default() -> Self {
        Self {
            camera_id: "kitti".into(),
            max_dim: 4096,
            keep_depth: HashSet::new(),
            realtime: false,
        }
    }
}

/// What a run over a KITTI folder covers: its frames, their labels, the modes, and which frames
/// of which mode are drawn as overlays.
#[derive(Debug)]
pub struct Plan {
    pub source: KittiSource,
    pub ids: Vec<String>,
    /// Ground truth of the frames that have a label file.
    pub labels: BTreeMap<String, Vec<KittiLabel>>,
    pub modes: Vec<Mode>,
    pub overlay_ids: Vec<String>,
    pub overlay_mode: Option<Mode>,
}

impl Plan {
    /// Opens `root` (either layout); `frames` empty = every frame; `overlays` frames to draw.
    pub fn open(root: &std::path::Path, frames: &[String], modes: &[Mode], overlays: usize) -> Result<Self, ReplayError> {
        let source = KittiSource::open(root)?;
        let ids = if frames.is_empty() { source.frame_ids()? } else { frames.to_vec() };
        if ids.is_empty() {
            return Err(KittiError::Frame {
                id: "*".into(),
                detail: format!("no frames in {}", root.display()),
            }
            .into());
        }
        let mut labels = BTreeMap::new();
        for id in &ids {
            if let Some(l) = source.labels(id)? {
                labels.insert(id.clone(), l);
            }
        }
        let overlay_ids = crate::eval::plots::overlay_frames(&ids, |id| source.has_stereo(id), &labels, overlays);
        Ok(Self {
            overlay_mode: crate::eval::plots::overlay_mode(modes),
            source,
            ids,
            labels,
            modes: modes.to_vec(),
            overlay_ids,
        })
    }

    /// The options for one mode: depth maps kept for the overlay frames of the overlay mode.
    pub fn options(&self, mode: Mode, camera_id: &str, max_dim: u32) -> RunOptions {
        RunOptions {
            camera_id: camera_id.into(),
            max_dim,
            keep_depth: if Some(mode) == self.overlay_mode {
                self.overlay_ids.iter().cloned().collect()
            } else {
                HashSet::new()
            },
            realtime: false,
        }
    }

    pub fn dataset(&self) -> DatasetInfo {
        DatasetInfo {
            path: self.source.root().display().to_string(),
            layout: self.source.layout().into(),
            frames: self.ids.len(),
            labelled_frames: self.labels.len(),
            stereo_frames: self.ids.iter().filter(|id| self.source.has_stereo(id)).count(),
        }
    }
}

/// `--shard I/N`: the frames at positions I−1, I−1+N, I−1+2N, … of the run's frame list (every
/// N-th frame starting at the I-th, 1-based), in that list's order — the sorted frame ids of the
/// folder, or `--frames` as given. The N shards of a list hold each of its frames exactly once.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Shard {
    /// 1..=count.
    pub index: usize,
    pub count: usize,
}

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("{s:?} is not I/N with 1 ≤ I ≤ N (e.g. 1/4)");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count): (usize, usize) = (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
        if index == 0 || count == 0 || index > count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl Shard {
    /// Whether the frame at 0-based `position` of the full list is this shard's.
    pub fn contains(&self, position: usize) -> bool {
        position % self.count == self.index - 1
    }
}

/// What a shard keeps of the full run: the positions of its frames in the full list.
#[derive(Debug, Clone, PartialEq)]
pub struct ShardInfo {
    pub shard: Shard,
    /// Frames of the full list.
    pub total_frames: usize,
    /// 0-based position in the full list of each of the shard's frames (in `Plan::ids` order).
    pub positions: Vec<usize>,
    /// The overlay frames chosen over the full list (a shard draws those it holds).
    pub overlay_ids: Vec<String>,
}

impl Plan {
    /// Keeps only `shard`'s frames (and their labels). The overlay frames stay those chosen over
    /// the full list, so the shards together draw what one run would.
    pub fn select_shard(&mut self, shard: Shard) -> ShardInfo {
        let total_frames = self.ids.len();
        let (positions, ids): (Vec<usize>, Vec<String>) = std::mem::take(&mut self.ids)
            .into_iter()
            .enumerate()
            .filter(|(p, _)| shard.contains(*p))
            .unzip();
        let kept: HashSet<&String> = ids.iter().collect();
        self.labels.retain(|id, _| kept.contains(id));
        self.ids = ids;
        ShardInfo {
            shard,
            total_frames,
            positions,
            overlay_ids: self.overlay_ids.clone(),
        }
    }
}

/// What the caller knows of a frame beside its answer.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameInfo {
    pub frame_id: String,
    pub width: i32,
    pub height: i32,
    pub stereo: bool,
    /// The frame's time stamp in its sequence, seconds.
    pub t_s: Option<f64>,
}

fn read(path: &std::path::Path) -> Result<Vec<u8>, ReplayError> {
    std::fs::read(path).map_err(|source| ReplayError::Read {
        path: path.display().to_string(),
        source,
    })
}

fn encoded(bytes: Vec<u8>) -> pb::Image {
    pb::Image {
        data: Some(pb::image::Data::Encoded(bytes)),
    }
}

/// A calibration as its request message.
pub fn calibration_message(c: &Calibration) -> pb::Calibration {
    pb::Calibration {
        fx: c.fx,
        fy: c.fy,
        cx: c.cx,
        cy: c.cy,
        baseline_m: c.baseline_m,
    }
}

/// The `DetectRequest` for one frame: the image files as they are; a frame without a right view
/// as RGB-D with its Velodyne depth as raw float32 metres.
pub fn request(
    source: &KittiSource,
    id: &str,
    camera_id: &str,
    options: pb::DetectOptions,
    max_dim: u32,
) -> Result<(pb::DetectRequest, FrameInfo), ReplayError> {
    // Headers are checked here, so a broken file is named before it is sent.
    let sniffed = |field: &'static str, path: std::path::PathBuf| -> Result<(Vec<u8>, (u32, u32)), ReplayError> {
        let bytes = read(&path)?;
        let size = image_io::sniff_size(field, &bytes).map_err(|source| ReplayError::ImageFile {
            path: path.display().to_string(),
            source,
        })?;
        Ok((bytes, size))
    };
    let (left, (width, height)) = sniffed("left", source.left_path(id))?;
    let stereo = source.has_stereo(id);
    let (right, depth, calibration) = if stereo {
        let calibration = source.frame_calibration(id)?;
        (Some(encoded(sniffed("right", source.right_path(id))?.0)), None, calibration)
    } else {
        let frame = source.frame(id, max_dim)?;
        let FrameInput::Rgbd { depth, .. } = &frame.input else {
            return Err(KittiError::Frame {
                id: id.into(),
                detail: "has no right view but was read as stereo".into(),
            }
            .into());
        };
        let values = depth.metres.data_typed::<f32>()?;
        let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        let raw = pb::RawDepth {
            width: depth.width() as u32,
            height: depth.height() as u32,
            data,
        };
        (
            None,
            Some(pb::Depth {
                data: Some(pb::depth::Data::RawF32(raw)),
            }),
            frame.calibration,
        )
    };
    let req = pb::DetectRequest {
        camera_id: camera_id.into(),
        frame_id: id.into(),
        left: Some(encoded(left)),
        right,
        depth,
        calibration: Some(calibration_message(&calibration)),
        options: Some(options),
        capture_time_unix_ns: 0,
    };
    let info = FrameInfo {
        frame_id: id.into(),
        width: width as i32,
        height: height as i32,
        stereo,
        t_s: source.time_s(id),
    };
    Ok((req, info))
}

/// A `DetectResponse` as a record: detections converted back to the pipeline's own type.
pub fn record_from_response(
    mode: Mode,
    r: pb::DetectResponse,
    info: &FrameInfo,
    client_ms: f64,
    max_dim: u32,
) -> Result<FrameRecord, ReplayError> {
    let missing = |what: &str| ReplayError::Stream {
        mode: mode.as_str(),
        detail: format!("frame {}: {what} without a box", info.frame_id),
    };
    let detections = r
        .detections
        .into_iter()
        .map(|d| {
            let b = d.r#box.ok_or_else(|| missing("detection"))?;
            Ok(Detection {
                bbox: BBox::new(b.x1, b.y1, b.x2, b.y2),
                score: d.score,
                class_id: d.class_id,
                class_name: d.class_name,
                distance_m: d.distance_m,
                branch: if d.branch == pb::Branch::Far as i32 {
                    Branch::Far
                } else {
                    Branch::Near
                },
            })
        })
        .collect::<Result<Vec<_>, ReplayError>>()?;
    let tiles = r
        .tiles
        .iter()
        .map(|t| {
            let b = t.r#box.ok_or_else(|| missing("tile"))?;
            Ok(Tile {
                x: b.x1 as i32,
                y: b.y1 as i32,
                width: (b.x2 - b.x1) as i32,
                height: (b.y2 - b.y1) as i32,
                scale: t.scale,
                depth_m: None,
            })
        })
        .collect::<Result<Vec<_>, ReplayError>>()?;
    let t = r.timings.unwrap_or_default();
    let learner = r.decision.map(|d| LearnerSample {
        phase: d.phase,
        threshold: d.threshold,
        activation_ratio: d.activation_ratio,
    });
    let depth = if r.depth_png.is_empty() {
        None
    } else {
        Some(image_io::decode_depth_png("depth_png", &r.depth_png, max_dim)?)
    };
    Ok(FrameRecord {
        frame_id: info.frame_id.clone(),
        width: info.width,
        height: info.height,
        stereo: info.stereo,
        detections,
        tiles,
        timings: StageTimings {
            stereo: t.stereo_ms,
            tiling: t.tiling_ms,
            sr: t.sr_ms,
            near: t.near_ms,
            far: t.far_ms,
            fusion: t.fusion_ms,
            total: t.total_ms,
        },
        client_ms,
        depth,
        t_s: info.t_s,
        learner,
        paced: None,
    })
}

/// A pipeline result as a record; `activation_ratio` is the learner's after an adaptive frame.
pub fn record_from_result(
    mut r: FrameResult,
    info: &FrameInfo,
    client_ms: f64,
    keep_depth: bool,
    activation_ratio: Option<f64>,
) -> FrameRecord {
    let learner = r.decision.as_ref().map(|d| LearnerSample {
        phase: d.phase.clone(),
        threshold: d.threshold,
        activation_ratio: activation_ratio.unwrap_or(f64::NAN),
    });
    FrameRecord {
        frame_id: info.frame_id.clone(),
        width: info.width,
        height: info.height,
        stereo: info.stereo,
        detections: std::mem::take(&mut r.detections),
        tiles: std::mem::take(&mut r.tiles),
        timings: r.timings.clone(),
        client_ms,
        depth: if keep_depth { r.depth.take() } else { None },
        t_s: info.t_s,
        learner,
        paced: None,
    }
}

/// Streams `ids` through the sidecar's `DetectStream` in `mode`, one answer per frame in order.
/// Requests are built on a blocking thread a frame or two ahead of the answers, so reading and
/// projecting never stall the stream; with `opts.realtime` that thread holds each request until
/// the frame is due. `on_frame` sees each record as it arrives.
pub async fn replay_mode(
    client: &mut pb::perception_client::PerceptionClient<tonic::transport::Channel>,
    source: &KittiSource,
    ids: &[String],
    mode: Mode,
    opts: &RunOptions,
    mut on_frame: impl FnMut(&FrameRecord),
) -> Result<Vec<FrameRecord>, ReplayError> {
    let name = mode.as_str();
    let rpc_err = |rpc: &'static str| {
        move |s: tonic::Status| ReplayError::Rpc {
            mode: name,
            rpc,
            code: s.code(),
            message: s.message().to_string(),
        }
    };
    if mode == Mode::Adaptive {
        client
            .reset_learner(pb::ResetLearnerRequest {
                camera_id: opts.camera_id.clone(),
            })
            .await
            .map_err(rpc_err("ResetLearner"))?;
    }
    let offsets = if opts.realtime { Some(due_offsets(source, ids)?) } else { None };
    let (req_tx, req_rx) = tokio::sync::mpsc::channel::<pb::DetectRequest>(2);
    // Each frame's facts, and (paced) the stream's start and the frame's due time.
    type Sent = (FrameInfo, Option<(Instant, Instant)>);
    let (info_tx, mut info_rx) = tokio::sync::mpsc::unbounded_channel::<Result<Sent, ReplayError>>();
    let producer = {
        let (source, ids, opts) = (source.clone(), ids.to_vec(), opts.clone());
        tokio::task::spawn_blocking(move || {
            let mut start = None;
            for (k, id) in ids.iter().enumerate() {
                let options = pb::DetectOptions {
                    mode: mode.as_str().into(),
                    return_depth: opts.keep_depth.contains(id),
                    ..Default::default()
                };
                match request(&source, id, &opts.camera_id, options, opts.max_dim) {
                    Ok((req, info)) => {
                        let paced = offsets.as_ref().map(|o| {
                            let s = *start.get_or_insert_with(Instant::now);
                            let due = s + std::time::Duration::try_from_secs_f64(o[k]).unwrap_or_default();
                            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                                std::thread::sleep(wait);
                            }
                            (s, due)
                        });
                        if info_tx.send(Ok((info, paced))).is_err() || req_tx.blocking_send(req).is_err() {
                            return;
                        }
                    }
                    Err(e) => {
                        let _ = info_tx.send(Err(e));
                        return;
                    }
                }
            }
        })
    };
    let mut inbound = client
        .detect_stream(ReceiverStream::new(req_rx))
        .await
        .map_err(rpc_err("DetectStream"))?
        .into_inner();
    let mut out = Vec::with_capacity(ids.len());
    let mut last = Instant::now();
    while let Some(sent) = info_rx.recv().await {
        let (info, paced) = sent?;
        let resp = inbound
            .message()
            .await
            .map_err(|s| ReplayError::Rpc {
                mode: name,
                rpc: "DetectStream",
                code: s.code(),
                message: format!("frame {}: {}", info.frame_id, s.message()),
            })?
            .ok_or_else(|| ReplayError::Stream {
                mode: name,
                detail: format!("the stream ended after {} of {} frames", out.len(), ids.len()),
            })?;
        let now = Instant::now();
        let client_ms = (now - last).as_secs_f64() * 1000.0;
        last = now;
        if resp.frame_id != info.frame_id {
            return Err(ReplayError::Stream {
                mode: name,
                detail: format!("answer for frame {:?} where {:?} was expected", resp.frame_id, info.frame_id),
            });
        }
        let mut rec = record_from_response(mode, resp, &info, client_ms, opts.max_dim)?;
        rec.paced = paced.map(|(start, due)| Paced {
            due_s: (due - start).as_secs_f64(),
            answered_s: (now - start).as_secs_f64(),
        });
        on_frame(&rec);
        out.push(rec);
    }
    drop(inbound);
    producer.await.map_err(|e| ReplayError::Stream {
        mode: name,
        detail: format!("request builder failed: {e}"),
    })?;
    Ok(out)
}

/// When each frame is due, seconds after the first: its time stamp minus the first frame's.
fn due_offsets(source: &KittiSource, ids: &[String]) -> Result<Vec<f64>, ReplayError> {
    let times = ids
        .iter()
        .map(|id| source.time_s(id))
        .collect::<Option<Vec<f64>>>()
        .ok_or_else(|| {
            ReplayError::Realtime(format!(
                "{} has no time stamps for its frames (a KITTI odometry sequence with times.txt has)",
                source.root().display()
            ))
        })?;
    let t0 = times.first().copied().unwrap_or(0.0);
    Ok(times.iter().map(|t| (t - t0).max(0.0)).collect())
}

/// Runs `ids` through `pipeline` in this process, as the sidecar would (adaptive: a fresh
/// in-memory learner with `learner`'s settings for `opts.camera_id`).
pub fn run_in_process(
    pipeline: &Pipeline,
    learner: &LearnerConfig,
    source: &KittiSource,
    ids: &[String],
    mode: Mode,
    opts: &RunOptions,
    mut on_frame: impl FnMut(&FrameRecord),
) -> Result<Vec<FrameRecord>, ReplayError> {
    let max_tiles = pipeline.config().tiling.max_tiles;
    let learners = (mode == Mode::Adaptive).then(|| Learners::new(learner, max_tiles, Vec::new()));
    let mut out = Vec::with_capacity(ids.len());
    for id in ids {
        let mut frame = source.frame(id, opts.max_dim)?;
        frame.camera_id = opts.camera_id.clone();
        let info = FrameInfo {
            frame_id: id.clone(),
            width: frame.left().cols(),
            height: frame.left().rows(),
            stereo: matches!(frame.input, FrameInput::Stereo { .. }),
            t_s: source.time_s(id),
        };
        let t = Instant::now();
        let r = match &learners {
            Some(l) => l.run_adaptive(pipeline, &frame, &opts.camera_id)?.0,
            None => pipeline.run(&frame, mode)?,
        };
        let client_ms = t.elapsed().as_secs_f64() * 1000.0;
        let activation = learners.as_ref().and_then(|l| l.get(&opts.camera_id)).map(|c| c.activation_ratio());
        let rec = record_from_result(r, &info, client_ms, opts.keep_depth.contains(id), activation);
        on_frame(&rec);
        out.push(rec);
    }
    Ok(out)
}
