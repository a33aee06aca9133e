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
//! answers do, and carries its due time as its capture time (`capture_time_unix_ns`), so a
//! sidecar that falls behind answers the frames that waited too long as skipped
//! (`server.max_frame_age_ms`) and serves the newest; each record keeps when it was due and when
//! its answer came ([`Paced`]).

use std::collections::{BTreeMap, HashSet};
use std::sync::Arc;
use std::time::{Instant, SystemTime};

use opencv::prelude::*;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};

use crate::eval::kitti::{KittiError, KittiLabel, KittiSource};
use crate::eval::record::{tracked_objects, FrameRecord, LearnerSample, Paced};
use crate::eval::report::DatasetInfo;
use crate::eval::resample::Resample;
use crate::frame::{BBox, Branch, Detection, Frame, FrameInput, Tile, TrackState};
use crate::image_io::{self, ImageError};
use crate::learner::{LearnerConfig, Learners};
use crate::pipeline::{FrameResult, Mode, Pipeline, PipelineError, StageTimings, StreamContext};
use crate::proto::v1 as pb;
use crate::recordings::drive::{Drive, DriveError};
use crate::recordings::mcap_in::{PassSummary, Recording};
use crate::recordings::{RecordedFrame, RecordingError, SourceMessage};
use crate::schedule::{ScheduleConfig, Scheduler, Start, Waiting};
use crate::stages::decision::{Decision, GateFeatures};
use crate::stages::track::{FrameGeometry, TrackError, Tracker};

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
    #[error(transparent)]
    Recording(#[from] RecordingError),
    #[error("{path}: {source}")]
    ImageFile { path: String, source: ImageError },
    #[error("--realtime: {0}")]
    Realtime(String),
    #[error(transparent)]
    Track(#[from] TrackError),
    #[error(transparent)]
    Drive(#[from] DriveError),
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
    /// What a paced stream sends ([`Pixels`]).
    pub pixels: Pixels,
}

/// What a paced replay sends of each image.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum Pixels {
    /// The pixels, decoded (by the same OpenCV call the sidecar would make) before the frame is
    /// due: what a camera delivers at capture time.
    #[default]
    Raw,
    /// The image files' own bytes, decoded by the sidecar within the frame's latency.
    Encoded,
}

impl Default for RunOptions {
    fn default() -> Self {
        Self {
            camera_id: "kitti".into(),
            max_dim: 4096,
            keep_depth: HashSet::new(),
            realtime: false,
            pixels: Pixels::Raw,
        }
    }
}

/// Frames a paced replay reads (and decodes) before its first frame is sent: 64 raw stereo pairs
/// of KITTI's size are 180 MB; a longer run reads the rest while it streams.
pub const PREPARED_AHEAD: usize = 64;

/// `req` with its encoded images as raw BGR pixels ([`Pixels::Raw`]), decoded by the same
/// OpenCV call the sidecar would make, so it sees the same pixels.
pub fn with_raw_pixels(mut req: pb::DetectRequest, max_dim: u32) -> Result<pb::DetectRequest, ReplayError> {
    fn raw(field: &'static str, img: &mut Option<pb::Image>, max_dim: u32) -> Result<(), ReplayError> {
        let Some(pb::Image {
            data: Some(pb::image::Data::Encoded(bytes)),
        }) = img.as_ref()
        else {
            return Ok(());
        };
        let m = image_io::decode_image(field, bytes, max_dim).map_err(|source| ReplayError::ImageFile {
            path: field.to_string(),
            source,
        })?;
        let m = if m.is_continuous() { m } else { m.try_clone()? };
        *img = Some(pb::Image {
            data: Some(pb::image::Data::Raw(pb::RawImage {
                width: m.cols() as u32,
                height: m.rows() as u32,
                stride: 0,
                format: pb::PixelFormat::Bgr8 as i32,
                data: m.data_bytes()?.to_vec(),
            })),
        });
        Ok(())
    }
    raw("left", &mut req.left, max_dim)?;
    raw("right", &mut req.right, max_dim)?;
    Ok(req)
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
        Self::open_resampled(root, frames, modes, overlays, Resample::NONE)
    }

    /// [`Plan::open`] for a camera of `resample`'s resolution: frames, calibrations and label
    /// boxes scaled (module `resample`).
    pub fn open_resampled(
        root: &std::path::Path,
        frames: &[String],
        modes: &[Mode],
        overlays: usize,
        resample: Resample,
    ) -> Result<Self, ReplayError> {
        let source = KittiSource::open(root)?.with_resample(resample);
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
            pixels: Pixels::Raw,
        }
    }

    pub fn dataset(&self) -> DatasetInfo {
        DatasetInfo {
            path: self.source.root().display().to_string(),
            layout: self.source.layout().into(),
            frames: self.ids.len(),
            labelled_frames: self.labels.len(),
            stereo_frames: self.ids.iter().filter(|id| self.source.has_stereo(id)).count(),
            resample: self.source.resample().scale(),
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
    /// Where a recorded frame came from (stamps, the left message); `None` for KITTI folders.
    pub origin: Option<Arc<Origin>>,
}

/// A recorded frame's stamps and left message, for the annotated output.
#[derive(Debug, PartialEq)]
pub struct Origin {
    /// The left image's header stamp and MCAP log time, nanoseconds.
    pub stamp_ns: i64,
    pub log_time_ns: u64,
    pub left: Option<Arc<SourceMessage>>,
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

/// A decoded image as lossless PNG bytes (a resampled frame has no file of its own).
fn png(field: &'static str, img: &opencv::core::Mat) -> Result<pb::Image, ReplayError> {
    let mut buf = opencv::core::Vector::<u8>::new();
    if !opencv::imgcodecs::imencode(".png", img, &mut buf, &opencv::core::Vector::new())? {
        return Err(ReplayError::Stream {
            mode: "-",
            detail: format!("{field}: PNG encoding failed"),
        });
    }
    Ok(encoded(buf.to_vec()))
}

/// The `DetectRequest` for one frame: the image files as they are; a frame without a right view
/// as RGB-D with its Velodyne depth as raw float32 metres. A resampled source sends its
/// resampled images as PNG (lossless, so the sidecar decodes the pixels `eval` runs on).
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
    let stereo = source.has_stereo(id);
    let resampled = !source.resample().is_identity();
    let (left, (width, height)) = if resampled {
        let img = source.left_image(id, max_dim)?;
        (png("left", &img)?, (img.cols() as u32, img.rows() as u32))
    } else {
        let (bytes, size) = sniffed("left", source.left_path(id))?;
        (encoded(bytes), size)
    };
    let (right, depth, calibration) = if stereo && resampled {
        let frame = source.frame(id, max_dim)?;
        let FrameInput::Stereo { right, .. } = &frame.input else {
            return Err(KittiError::Frame {
                id: id.into(),
                detail: "has a right view but was read as RGB-D".into(),
            }
            .into());
        };
        (Some(png("right", right)?), None, frame.calibration)
    } else if stereo {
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
        left: Some(left),
        right,
        depth,
        calibration: Some(pb::Calibration::from(&calibration)),
        options: Some(options),
        capture_time_unix_ns: 0,
        stream_id: String::new(),
        sensor_time_ns: source.time_s(id).map_or(0, sensor_time_ns),
    };
    let info = FrameInfo {
        frame_id: id.into(),
        width: width as i32,
        height: height as i32,
        stereo,
        t_s: source.time_s(id),
        origin: None,
    };
    Ok((req, info))
}

/// A sequence's time stamp (seconds from its start) as a request's `sensor_time_ns`; the first
/// frame's 0 s becomes 1 ns, since 0 means "not given".
pub fn sensor_time_ns(t_s: f64) -> u64 {
    (t_s * 1e9).round().max(1.0) as u64
}

/// The time a frame's tracks run on, seconds: what its request carries as `sensor_time_ns` (a
/// recording's stamp, a sequence's time stamp), so that in process and through the sidecar the
/// tracker sees the very same numbers.
pub fn track_time_s(info: &FrameInfo) -> Option<f64> {
    let ns = match &info.origin {
        Some(o) => u64::try_from(o.stamp_ns).ok().filter(|&n| n > 0),
        None => info.t_s.map(sensor_time_ns),
    };
    ns.map(|ns| ns as f64 / 1e9)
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
                track: d.track.map(TrackState::from),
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
    let far_yield = r.decision.as_ref().and_then(|d| u32::try_from(d.far_yield).ok());
    let learner = r.decision.as_ref().map(|d| LearnerSample {
        phase: d.phase.clone(),
        threshold: d.threshold,
        activation_ratio: d.activation_ratio,
    });
    let depth = if r.depth_png.is_empty() {
        None
    } else {
        Some(image_io::decode_depth_png("depth_png", &r.depth_png, max_dim)?)
    };
    let tracks = tracked_objects(&detections);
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
        decision: r.decision.map(|d| Decision {
            score: d.score,
            curvature: d.curvature,
            density: d.density,
            visibility: d.visibility,
            stability: d.stability,
            threshold: d.threshold,
            far_share: d.far_share,
            sr_on: d.sr_on,
            reason: d.reason,
            phase: d.phase,
            far_distance_m: d.far_distance_m,
            p_yield: d.p_yield,
            expected_yield: d.expected_yield,
            cost_ms: d.cost_ms,
            crop_mpx: d.crop_mpx,
            value_per_ms: d.value_per_ms,
            bar_per_ms: d.bar_per_ms,
            under_bar: d.under_bar,
            explore: d.explore,
            features: GateFeatures::from_map(&d.features),
        }),
        far_yield,
        t_s: info.t_s,
        learner,
        paced: None,
        skipped: (!r.skipped.is_empty()).then_some(r.skipped),
        forecast: r.forecast,
        tracks,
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
        tracks: tracked_objects(&r.detections),
        detections: std::mem::take(&mut r.detections),
        tiles: std::mem::take(&mut r.tiles),
        timings: r.timings.clone(),
        client_ms,
        depth: if keep_depth { r.depth.take() } else { None },
        decision: r.decision.take(),
        far_yield: r.far_yield.as_ref().map(|y| u32::try_from(y.len()).unwrap_or(u32::MAX)),
        t_s: info.t_s,
        learner,
        paced: None,
        skipped: None,
        forecast: false,
    }
}

/// A request and what the caller knows of its frame, or why it could not be built.
pub type RequestItem = Result<(pb::DetectRequest, FrameInfo), ReplayError>;
/// A decoded frame and what the caller knows of it.
pub type FrameItem = Result<(Frame, FrameInfo), ReplayError>;

/// Frames to run, in order: what KITTI folders ([`KittiFrames`]), recordings ([`Recording`]) and
/// plain drives ([`DriveFrames`]) all give. Each call is one pass; `each` returns false to stop early.
pub trait FrameSource: Send + Sync {
    /// The requests of one pass (replay), for `mode` with `opts`.
    fn for_each_request(&self, mode: Mode, opts: &RunOptions, each: &mut dyn FnMut(RequestItem) -> bool) -> Result<(), ReplayError>;
    /// The decoded frames of one pass (in process).
    fn for_each_frame(&self, opts: &RunOptions, each: &mut dyn FnMut(FrameItem) -> bool) -> Result<(), ReplayError>;
    /// Whether its frames follow each other in time (a drive: tracks are kept over them), rather
    /// than being separate scenes (the KITTI object layout).
    fn is_sequence(&self) -> bool;
}

fn options_for(mode: Mode, opts: &RunOptions, id: &str) -> pb::DetectOptions {
    pb::DetectOptions {
        mode: mode.as_str().into(),
        return_depth: opts.keep_depth.contains(id),
        ..Default::default()
    }
}

/// Frames `ids` of a KITTI folder.
#[derive(Debug, Clone)]
pub struct KittiFrames {
    pub source: KittiSource,
    pub ids: Vec<String>,
}

impl FrameSource for KittiFrames {
    fn is_sequence(&self) -> bool {
        !matches!(self.source, KittiSource::Object(_))
    }

    fn for_each_request(&self, mode: Mode, opts: &RunOptions, each: &mut dyn FnMut(RequestItem) -> bool) -> Result<(), ReplayError> {
        for id in &self.ids {
            let item = request(&self.source, id, &opts.camera_id, options_for(mode, opts, id), opts.max_dim);
            let failed = item.is_err();
            if !each(item) || failed {
                break;
            }
        }
        Ok(())
    }

    fn for_each_frame(&self, opts: &RunOptions, each: &mut dyn FnMut(FrameItem) -> bool) -> Result<(), ReplayError> {
        for id in &self.ids {
            let item = self.source.frame(id, opts.max_dim).map_err(ReplayError::from).map(|frame| {
                let info = FrameInfo {
                    frame_id: id.clone(),
                    width: frame.left().cols(),
                    height: frame.left().rows(),
                    stereo: matches!(frame.input, FrameInput::Stereo { .. }),
                    t_s: self.source.time_s(id),
                    origin: None,
                };
                (frame, info)
            });
            let failed = item.is_err();
            if !each(item) || failed {
                break;
            }
        }
        Ok(())
    }
}

/// What the caller knows of a recorded frame; its time counts from `first`, the pass's first
/// left stamp (set by the first call).
pub fn recorded_info(f: &RecordedFrame, first: &mut Option<i64>) -> FrameInfo {
    let t0 = *first.get_or_insert(f.stamp_ns);
    let (w, h) = f.left.size();
    FrameInfo {
        frame_id: f.frame_id.clone(),
        width: w as i32,
        height: h as i32,
        stereo: f.is_stereo(),
        t_s: Some((f.stamp_ns - t0) as f64 / 1e9),
        origin: Some(Arc::new(Origin {
            stamp_ns: f.stamp_ns,
            log_time_ns: f.log_time_ns,
            left: f.left_message.clone(),
        })),
    }
}

/// A recording as a frame source; the summary of its latest pass (skips, truncation) is kept.
#[derive(Debug)]
pub struct RecordingFrames {
    pub recording: Recording,
    pub last_pass: std::sync::Mutex<Option<PassSummary>>,
}

impl RecordingFrames {
    pub fn new(recording: Recording) -> Self {
        Self {
            recording,
            last_pass: std::sync::Mutex::new(None),
        }
    }

    /// What the latest pass read and skipped.
    pub fn summary(&self) -> Option<PassSummary> {
        self.last_pass.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    fn pass(&self, each: &mut dyn FnMut(RecordedFrame) -> bool) -> Result<(), ReplayError> {
        let summary = self.recording.for_each(each)?;
        *self.last_pass.lock().unwrap_or_else(|p| p.into_inner()) = Some(summary);
        Ok(())
    }
}

/// A recorded pair as it comes out of a pass, or why the pass stops.
type RecordedItem = Result<RecordedFrame, ReplayError>;

/// A pass over recorded pairs: hands each to the callback until it returns false.
type RecordedPass<'a> = &'a dyn Fn(&mut dyn FnMut(RecordedItem) -> bool) -> Result<(), ReplayError>;

/// The requests of a pass over recorded pairs (recordings and plain drives alike).
fn recorded_requests(
    pass: RecordedPass<'_>,
    mode: Mode,
    opts: &RunOptions,
    each: &mut dyn FnMut(RequestItem) -> bool,
) -> Result<(), ReplayError> {
    let mut first = None;
    pass(&mut |f| match f {
        Ok(f) => {
            let req = f.request(&opts.camera_id, options_for(mode, opts, &f.frame_id));
            each(Ok((req, recorded_info(&f, &mut first))))
        }
        Err(e) => {
            each(Err(e));
            false
        }
    })
}

/// The decoded (and, where raw, rectified) frames of a pass over recorded pairs.
fn recorded_frames(pass: RecordedPass<'_>, opts: &RunOptions, each: &mut dyn FnMut(FrameItem) -> bool) -> Result<(), ReplayError> {
    let mut first = None;
    pass(&mut |f| {
        let item = f.and_then(|f| {
            let frame = f.frame(&opts.camera_id, opts.max_dim)?;
            Ok((frame, recorded_info(&f, &mut first)))
        });
        let failed = item.is_err();
        each(item) && !failed
    })
}

impl FrameSource for RecordingFrames {
    fn is_sequence(&self) -> bool {
        true
    }

    fn for_each_request(&self, mode: Mode, opts: &RunOptions, each: &mut dyn FnMut(RequestItem) -> bool) -> Result<(), ReplayError> {
        recorded_requests(&|e| self.pass(&mut |f| e(Ok(f))), mode, opts, each)
    }

    fn for_each_frame(&self, opts: &RunOptions, each: &mut dyn FnMut(FrameItem) -> bool) -> Result<(), ReplayError> {
        recorded_frames(&|e| self.pass(&mut |f| e(Ok(f))), opts, each)
    }
}

/// A plain drive (two image folders or two videos, `recordings::drive`) as a frame source;
/// `ids` keeps only those frames (`None`: all).
#[derive(Debug)]
pub struct DriveFrames {
    pub drive: Drive,
    pub ids: Option<HashSet<String>>,
}

impl DriveFrames {
    fn pass(&self, each: &mut dyn FnMut(RecordedItem) -> bool) -> Result<(), ReplayError> {
        self.drive.for_each(&mut |f| match f {
            Ok(f) if self.ids.as_ref().is_some_and(|ids| !ids.contains(&f.frame_id)) => true,
            Ok(f) => each(Ok(f)),
            Err(e) => {
                each(Err(e.into()));
                false
            }
        })?;
        Ok(())
    }
}

impl FrameSource for DriveFrames {
    fn is_sequence(&self) -> bool {
        true
    }

    fn for_each_request(&self, mode: Mode, opts: &RunOptions, each: &mut dyn FnMut(RequestItem) -> bool) -> Result<(), ReplayError> {
        recorded_requests(&|e| self.pass(e), mode, opts, each)
    }

    fn for_each_frame(&self, opts: &RunOptions, each: &mut dyn FnMut(FrameItem) -> bool) -> Result<(), ReplayError> {
        recorded_frames(&|e| self.pass(e), opts, each)
    }
}

/// Streams `ids` through the sidecar's `DetectStream` in `mode` (see [`replay_source`]).
pub async fn replay_mode(
    client: &mut pb::perception_client::PerceptionClient<tonic::transport::Channel>,
    source: &KittiSource,
    ids: &[String],
    mode: Mode,
    opts: &RunOptions,
    mut on_frame: impl FnMut(&FrameRecord),
) -> Result<Vec<FrameRecord>, ReplayError> {
    let frames: Arc<dyn FrameSource> = Arc::new(KittiFrames {
        source: source.clone(),
        ids: ids.to_vec(),
    });
    replay_source(client, frames, mode, opts, |_, r| on_frame(r)).await
}

/// Sends a source's frames through the sidecar in `mode` (a sequence over one `DetectStream`,
/// separate scenes as unary `Detect`s), one answer per frame in order. Requests are built on a blocking thread a frame or two ahead of the answers, so
/// reading and decoding never stall the stream. `on_frame` sees each record as it arrives.
pub async fn replay_source(
    client: &mut pb::perception_client::PerceptionClient<tonic::transport::Channel>,
    source: Arc<dyn FrameSource>,
    mode: Mode,
    opts: &RunOptions,
    mut on_frame: impl FnMut(&FrameInfo, &FrameRecord),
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
    if mode.is_adaptive() {
        client
            .reset_learner(pb::ResetLearnerRequest {
                camera_id: opts.camera_id.clone(),
            })
            .await
            .map_err(rpc_err("ResetLearner"))?;
    }
    let source_is_sequence = source.is_sequence();
    let (req_tx, req_rx) = tokio::sync::mpsc::channel::<pb::DetectRequest>(2);
    // Each frame's facts, and (paced) the stream's start and the frame's due time.
    type Sent = (FrameInfo, Option<(Instant, Instant)>);
    let (info_tx, mut info_rx) = tokio::sync::mpsc::unbounded_channel::<Result<Sent, ReplayError>>();
    let producer = {
        let opts = opts.clone();
        tokio::task::spawn_blocking(move || {
            if !opts.realtime {
                let r = source.for_each_request(mode, &opts, &mut |item| match item {
                    Ok((req, info)) => info_tx.send(Ok((info, None))).is_ok() && req_tx.blocking_send(req).is_ok(),
                    Err(e) => {
                        let _ = info_tx.send(Err(e));
                        false
                    }
                });
                if let Err(e) = r {
                    let _ = info_tx.send(Err(e));
                }
                return;
            }
            // Paced: the frames are read (and decoded, `Pixels::Raw`) ahead, up to
            // PREPARED_AHEAD of them before the first is sent, so that the client's own work does
            // not run beside the sidecar's while the stream is timed; each request then waits
            // until its time stamp is due, counted from the first frame's sending.
            let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel::<Result<(pb::DetectRequest, FrameInfo), ReplayError>>(PREPARED_AHEAD);
            let (filled_tx, filled_rx) = std::sync::mpsc::channel::<()>();
            let preparer = {
                let (source, opts) = (source.clone(), opts.clone());
                std::thread::spawn(move || {
                    let mut n = 0usize;
                    let r = source.for_each_request(mode, &opts, &mut |item| {
                        let item = item.and_then(|(req, info)| match opts.pixels {
                            Pixels::Raw => with_raw_pixels(req, opts.max_dim).map(|r| (r, info)),
                            Pixels::Encoded => Ok((req, info)),
                        });
                        n += 1;
                        if n == PREPARED_AHEAD {
                            let _ = filled_tx.send(());
                        }
                        let failed = item.is_err();
                        ready_tx.send(item).is_ok() && !failed
                    });
                    if let Err(e) = r {
                        let _ = ready_tx.send(Err(e));
                    }
                    // Fewer frames than PREPARED_AHEAD: the channel's end says they are all ready.
                    drop(filled_tx);
                })
            };
            let _ = filled_rx.recv();
            let (mut start, mut t0) = (None, None);
            for item in ready_rx {
                let (mut req, info) = match item {
                    Ok(x) => x,
                    Err(e) => {
                        let _ = info_tx.send(Err(e));
                        break;
                    }
                };
                let Some(t) = info.t_s else {
                    let _ = info_tx.send(Err(ReplayError::Realtime(format!("frame {} has no time stamp", info.frame_id))));
                    break;
                };
                let (s, wall) = *start.get_or_insert_with(|| (Instant::now(), SystemTime::now()));
                let first = *t0.get_or_insert(t);
                let offset = std::time::Duration::try_from_secs_f64((t - first).max(0.0)).unwrap_or_default();
                let due = s + offset;
                if let Some(wait) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(wait);
                }
                // Captured when due: a frame sent late (the stream is behind) says so.
                req.capture_time_unix_ns = (wall + offset)
                    .duration_since(SystemTime::UNIX_EPOCH)
                    .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(0));
                if info_tx.send(Ok((info, Some((s, due))))).is_err() || req_tx.blocking_send(req).is_err() {
                    break;
                }
            }
            let _ = preparer.join();
        })
    };
    // A sequence goes through one DetectStream (its tracks follow the drive, and the far pass
    // may follow them). Separate scenes (the object layout) have no tracks to keep, in process
    // either: each is its own unary Detect, one at a time and in order, so that no stream's
    // tracks place its far crops.
    let sequence = source_is_sequence;
    let rpc: &'static str = if sequence { "DetectStream" } else { "Detect" };
    let mut answers: std::pin::Pin<Box<dyn Stream<Item = Result<pb::DetectResponse, tonic::Status>> + Send>> = if sequence {
        Box::pin(
            client
                .detect_stream(ReceiverStream::new(req_rx))
                .await
                .map_err(rpc_err("DetectStream"))?
                .into_inner(),
        )
    } else {
        let unary = client.clone();
        Box::pin(ReceiverStream::new(req_rx).then(move |req| {
            let mut c = unary.clone();
            async move { c.detect(req).await.map(tonic::Response::into_inner) }
        }))
    };
    let mut out = Vec::new();
    let mut last = Instant::now();
    while let Some(sent) = info_rx.recv().await {
        let (info, paced) = sent?;
        let resp = answers
            .next()
            .await
            .transpose()
            .map_err(|s| ReplayError::Rpc {
                mode: name,
                rpc,
                code: s.code(),
                message: format!("frame {}: {}", info.frame_id, s.message()),
            })?
            .ok_or_else(|| ReplayError::Stream {
                mode: name,
                detail: format!("the stream ended after {} frames, before {}", out.len(), info.frame_id),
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
        on_frame(&info, &rec);
        out.push(rec);
    }
    drop(answers);
    producer.await.map_err(|e| ReplayError::Stream {
        mode: name,
        detail: format!("request builder failed: {e}"),
    })?;
    Ok(out)
}

/// One frame through the pipeline as the sidecar runs it: adaptive through the camera's learner;
/// on a sequence (`tracker`) with the tracks' predictions (the far pass may follow them,
/// `pipeline.track_crops`) and a real-time frame's `budget`.
#[allow(clippy::too_many_arguments)]
fn run_frame(
    pipeline: &Pipeline,
    learners: Option<&Learners>,
    tracker: Option<&Tracker>,
    frame: &Frame,
    info: &FrameInfo,
    mode: Mode,
    opts: &RunOptions,
    budget: Option<crate::pipeline::FarBudget>,
) -> Result<FrameResult, ReplayError> {
    let predicted = tracker.map(|t| (t.expect(track_time_s(info), info.width, info.height), t.frames()));
    let stream = predicted.as_ref().map(|(p, frame_index)| StreamContext {
        predicted: p,
        frame_index: *frame_index,
        budget,
    });
    Ok(match (learners, stream) {
        (Some(l), Some(s)) => {
            l.run_adaptive_on_stream(pipeline, frame, &opts.camera_id, l.config().policy_of(mode), s)?
                .0
        }
        (Some(l), None) => l.run_adaptive(pipeline, frame, &opts.camera_id, l.config().policy_of(mode))?.0,
        (None, Some(s)) => pipeline.run_on_stream(frame, mode, s, None)?,
        (None, None) => pipeline.run(frame, mode)?,
    })
}

/// Tracks one processed frame as a stream does: its detections, and the low-score candidates
/// that keep a track (added to its detections).
fn track_frame(t: &mut Tracker, r: &mut FrameResult, frame: &Frame, info: &FrameInfo) -> Result<(), ReplayError> {
    let geometry = FrameGeometry {
        width: info.width,
        height: info.height,
        focal_baseline: frame.calibration.focal_baseline(),
    };
    let candidates = std::mem::take(&mut r.candidates);
    let (u, kept) = t.update_with(&mut r.detections, candidates, track_time_s(info), geometry)?;
    r.detections.extend(kept);
    if let Some(reset) = u.reset {
        tracing::warn!(frame = %info.frame_id, reason = reset.as_str(), "tracks reset before this frame");
    }
    Ok(())
}

/// A paced run in this process (`eval --realtime`), scheduled as the sidecar schedules a
/// real-time stream ([`crate::schedule`]): each frame is read (decoded) ahead and handed over when
/// its time stamp is due; one frame is in the pipeline and at most `schedule.max_waiting` wait,
/// the newest winning (an older waiting frame is recorded as skipped, `superseded`, and answered
/// with the tracks' forecast after the frame before it, as the sidecar does); the scheduler gives
/// each frame its far budget from this camera's measured stages, or skips it (`no_time`). Each
/// record keeps when it was due and when its answer was ready ([`Paced`]).
pub fn run_source_realtime(
    pipeline: &Pipeline,
    learner: &LearnerConfig,
    schedule: &ScheduleConfig,
    source: &dyn FrameSource,
    mode: Mode,
    opts: &RunOptions,
    mut on_frame: impl FnMut(&FrameInfo, &FrameRecord),
) -> Result<Vec<FrameRecord>, ReplayError> {
    use std::sync::{Condvar, Mutex};
    struct Pending {
        index: usize,
        frame: Frame,
        info: FrameInfo,
        arrived: Instant,
        due: Instant,
    }
    #[derive(Default)]
    struct Shared {
        waiting: Option<Waiting<Pending>>,
        superseded: Vec<Pending>,
        done: bool,
        stopped: bool,
        failed: Option<ReplayError>,
    }
    let max_tiles = pipeline.config().tiling.max_tiles;
    let learners = mode.is_adaptive().then(|| Learners::new(learner, max_tiles, Vec::new()));
    let track_cfg = &pipeline.config().track;
    let mut tracker = (track_cfg.enabled && source.is_sequence()).then(|| Tracker::new(track_cfg));
    let scheduler = Scheduler::new(schedule);
    if let Ok(ms_per_mpx) = pipeline.far_cost_probe() {
        scheduler.set_far_prior(ms_per_mpx);
    }
    let shared = (
        Mutex::new(Shared {
            waiting: Some(Waiting::new(schedule.max_waiting)),
            ..Default::default()
        }),
        Condvar::new(),
    );
    fn lock(s: &(Mutex<Shared>, Condvar)) -> std::sync::MutexGuard<'_, Shared> {
        s.0.lock().unwrap_or_else(|p| p.into_inner())
    }
    let mut records: Vec<(usize, FrameRecord)> = Vec::new();
    let mut start: Option<Instant> = None;
    std::thread::scope(|scope| -> Result<(), ReplayError> {
        let shared = &shared;
        let scheduler = &scheduler;
        // The camera: frames read (decoded) ahead, PREPARED_AHEAD before the first is handed
        // over, then each when it is due (counted from the first).
        let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel::<FrameItem>(PREPARED_AHEAD);
        let (filled_tx, filled_rx) = std::sync::mpsc::channel::<()>();
        scope.spawn(move || {
            let mut n = 0usize;
            let r = source.for_each_frame(opts, &mut |item| {
                n += 1;
                if n == PREPARED_AHEAD {
                    let _ = filled_tx.send(());
                }
                let failed = item.is_err();
                ready_tx.send(item).is_ok() && !failed && !lock(shared).stopped
            });
            if let Err(e) = r {
                let _ = ready_tx.send(Err(e));
            }
            drop(filled_tx);
        });
        scope.spawn(move || {
            let _ = filled_rx.recv();
            let (mut t0, mut first) = (None, None);
            for (index, item) in ready_rx.into_iter().enumerate() {
                let (frame, info) = match item {
                    Ok(x) => x,
                    Err(e) => {
                        lock(shared).failed = Some(e);
                        break;
                    }
                };
                let Some(t) = info.t_s else {
                    lock(shared).failed = Some(ReplayError::Realtime(format!("frame {} has no time stamp", info.frame_id)));
                    break;
                };
                let t0 = *t0.get_or_insert_with(Instant::now);
                let first = *first.get_or_insert(t);
                let due = t0 + std::time::Duration::try_from_secs_f64((t - first).max(0.0)).unwrap_or_default();
                if let Some(wait) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(wait);
                }
                let arrived = Instant::now();
                let mut g = lock(shared);
                if g.stopped {
                    break;
                }
                scheduler.arrived(&opts.camera_id, mode, due);
                let p = Pending {
                    index,
                    frame,
                    info,
                    arrived,
                    due,
                };
                if let Some(old) = g.waiting.as_mut().and_then(|w| w.push(p)) {
                    g.superseded.push(old);
                }
                drop(g);
                shared.1.notify_all();
            }
            lock(shared).done = true;
            shared.1.notify_all();
        });
        let mut worker = || -> Result<(), ReplayError> {
            // The worker: the oldest waiting frame when it is free.
            loop {
                let next = {
                    let mut g = lock(shared);
                    loop {
                        if let Some(e) = g.failed.take() {
                            return Err(e);
                        }
                        if let Some(p) = g.waiting.as_mut().and_then(Waiting::take) {
                            break Some(p);
                        }
                        if g.done {
                            break None;
                        }
                        g = shared.1.wait(g).unwrap_or_else(|p| p.into_inner());
                    }
                };
                // The frames superseded while the one before ran: answered now, in order.
                let superseded = std::mem::take(&mut lock(shared).superseded);
                for p in superseded {
                    let s0 = *start.get_or_insert(p.due);
                    records.push((
                        p.index,
                        skipped_record(&p.info, "superseded", tracker.as_mut(), schedule.forecast, s0, p.due),
                    ));
                }
                let Some(p) = next else { break };
                let s0 = *start.get_or_insert(p.due);
                let now = Instant::now();
                let newer = lock(shared).waiting.as_ref().is_some_and(|w| !w.is_empty());
                let budget = match scheduler.start(&opts.camera_id, mode, p.arrived, now, newer) {
                    Start::Skip(reason) => {
                        records.push((
                            p.index,
                            skipped_record(&p.info, reason.as_str(), tracker.as_mut(), schedule.forecast, s0, p.due),
                        ));
                        continue;
                    }
                    Start::Run { budget } => budget,
                };
                let Pending {
                    index,
                    mut frame,
                    info,
                    due,
                    ..
                } = p;
                frame.camera_id = opts.camera_id.clone();
                let mut r = run_frame(pipeline, learners.as_ref(), tracker.as_ref(), &frame, &info, mode, opts, budget)?;
                let t_tail = Instant::now();
                if let Some(t) = &mut tracker {
                    track_frame(t, &mut r, &frame, &info)?;
                }
                scheduler.finished(
                    &opts.camera_id,
                    mode,
                    0.0,
                    &r.timings,
                    &r.far_calls,
                    t_tail.elapsed().as_secs_f64() * 1000.0,
                );
                let activation = learners
                    .as_ref()
                    .and_then(|l| l.get(&opts.camera_id, l.config().policy_of(mode)))
                    .map(|c| c.activation_ratio());
                let keep = opts.keep_depth.contains(&info.frame_id);
                let mut rec = record_from_result(r, &info, now.elapsed().as_secs_f64() * 1000.0, keep, activation);
                rec.paced = Some(Paced {
                    due_s: (due - s0).as_secs_f64(),
                    answered_s: (Instant::now() - s0).as_secs_f64(),
                });
                records.push((index, rec));
            }
            Ok(())
        };
        let r = worker();
        // Tell the camera to stop (a failed frame), and let it end.
        lock(shared).stopped = true;
        shared.1.notify_all();
        r
    })?;
    records.sort_by_key(|(i, _)| *i);
    let source_frames: Vec<FrameRecord> = records.into_iter().map(|(_, r)| r).collect();
    Ok(source_frames
        .into_iter()
        .inspect(|r| {
            let info = FrameInfo {
                frame_id: r.frame_id.clone(),
                width: r.width,
                height: r.height,
                stereo: r.stereo,
                t_s: r.t_s,
                origin: None,
            };
            on_frame(&info, r);
        })
        .collect())
}

/// The record of a paced frame answered without processing (`reason`): with `forecast` and
/// tracks, their forecast to its time; its time keeps the tracks from a gap reset.
fn skipped_record(
    info: &FrameInfo,
    reason: &str,
    tracker: Option<&mut Tracker>,
    forecast: bool,
    start: Instant,
    due: Instant,
) -> FrameRecord {
    let t = track_time_s(info);
    let (detections, forecast) = match tracker {
        Some(tr) => {
            let f = forecast.then(|| tr.forecast(t)).flatten();
            tr.skipped(t);
            (f.clone().unwrap_or_default(), f.is_some())
        }
        None => (Vec::new(), false),
    };
    FrameRecord {
        frame_id: info.frame_id.clone(),
        width: info.width,
        height: info.height,
        stereo: info.stereo,
        tracks: tracked_objects(&detections),
        detections,
        t_s: info.t_s,
        skipped: Some(reason.to_string()),
        forecast,
        paced: Some(Paced {
            due_s: (due - start).as_secs_f64(),
            answered_s: (Instant::now() - start).as_secs_f64(),
        }),
        ..Default::default()
    }
}

/// Runs `ids` through `pipeline` in this process (see [`run_source`]).
pub fn run_in_process(
    pipeline: &Pipeline,
    learner: &LearnerConfig,
    source: &KittiSource,
    ids: &[String],
    mode: Mode,
    opts: &RunOptions,
    mut on_frame: impl FnMut(&FrameRecord),
) -> Result<Vec<FrameRecord>, ReplayError> {
    let frames = KittiFrames {
        source: source.clone(),
        ids: ids.to_vec(),
    };
    run_source(pipeline, learner, &frames, mode, opts, |_, r| on_frame(r))
}

/// Runs a source's frames through `pipeline` in this process, as the sidecar would (adaptive: a
/// fresh in-memory learner with `learner`'s settings for `opts.camera_id`; a sequence: a fresh
/// tracker with the pipeline's `[track]` settings, timed by the frames' time stamps).
pub fn run_source(
    pipeline: &Pipeline,
    learner: &LearnerConfig,
    source: &dyn FrameSource,
    mode: Mode,
    opts: &RunOptions,
    mut on_frame: impl FnMut(&FrameInfo, &FrameRecord),
) -> Result<Vec<FrameRecord>, ReplayError> {
    let max_tiles = pipeline.config().tiling.max_tiles;
    let learners = mode.is_adaptive().then(|| Learners::new(learner, max_tiles, Vec::new()));
    let track_cfg = &pipeline.config().track;
    let mut tracker = (track_cfg.enabled && source.is_sequence()).then(|| Tracker::new(track_cfg));
    let mut out = Vec::new();
    let mut failure = None;
    source.for_each_frame(opts, &mut |item| {
        let step = || -> Result<(), ReplayError> {
            let (mut frame, info) = item?;
            frame.camera_id = opts.camera_id.clone();
            let t = Instant::now();
            let mut r = run_frame(pipeline, learners.as_ref(), tracker.as_ref(), &frame, &info, mode, opts, None)?;
            if let Some(t) = &mut tracker {
                track_frame(t, &mut r, &frame, &info)?;
            }
            let client_ms = t.elapsed().as_secs_f64() * 1000.0;
            let keep = opts.keep_depth.contains(&info.frame_id);
            let activation = learners
                .as_ref()
                .and_then(|l| l.get(&opts.camera_id, l.config().policy_of(mode)))
                .map(|c| c.activation_ratio());
            let rec = record_from_result(r, &info, client_ms, keep, activation);
            on_frame(&info, &rec);
            out.push(rec);
            Ok(())
        };
        match step() {
            Ok(()) => true,
            Err(e) => {
                failure = Some(e);
                false
            }
        }
    })?;
    match failure {
        Some(e) => Err(e),
        None => Ok(out),
    }
}
