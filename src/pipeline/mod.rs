//! The pipeline: composes the stages for one frame in a chosen [`Mode`].
//!
//! ```text
//!            ┌──────────── near branch: the near detector on the full frame ─────────────┐
//! frame ──┬──┤                                                                            ├── fusion ── detections
//!         │  └─ stereo (SGBM → depth) ─ far crops by depth ─ ×m ─ canvases ─ far detector ┘     (+ distances)
//!         └─ validation first; every stage timed
//! ```
//! Every mode is a [`plan::Plan`] — which detector sees the whole frame, which crops at which
//! magnification, how they reach the far detector, which fusion — and one executor runs any
//! plan: the whole-frame pass on its own thread while depth and the far branch run on the
//! caller's, then fusion. `adaptive` is `dynamic`'s plan with the decision as a gate: after the
//! near branch and depth, the scene scores may turn the far crops off.
//!
//! The far field's geometry ([`Pipeline::far_field`]): a car of height `H` at depth `Z` is
//! `fy·H/Z` px tall; the near branch, fed the frame at scale `s`, is reliable down to its
//! detector's reliable height `h_near`, so the far branch covers every depth beyond
//! `Z_near = s·fy·H/h_near`, each depth magnified by the smallest `m` with `m·fy·H/Z ≥ h_far`.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::str::FromStr;
use std::sync::{Mutex, OnceLock};
use std::time::Instant;

use opencv::core::{Mat, MatTraitConst};
use serde::{Deserialize, Serialize};

pub mod plan;
pub mod score_tables;
pub mod work;

use crate::frame::region::crop;
use crate::frame::{Branch, Calibration, DepthMap, Detection, Frame, FrameInput, LimitsConfig, Scored, Tile, ValidationError};
use crate::inference::RuntimeConfig;
use crate::stages::decision::{self, Decision, DecisionParams};
use crate::stages::detect::{DetectConfig, DetectError, Detector, Placement, Resize};
use crate::stages::fusion::{BranchBox, Fusion, FusionConfig, FusionError};
use crate::stages::scene::{self, SceneScores};
use crate::stages::sr::{SrConfig, SrError, SuperResolution};
use crate::stages::stereo::{Stereo, StereoConfig, StereoError};
use crate::stages::tiling::{self, FarField, FarTarget, Sweep, Tiling, TilingConfig, TilingError};
use crate::stages::track::{TrackConfig, TrackView};
use plan::{CropBox, Crops, Feed, FramePass, FusionKind, Gate, Plan};
use work::{FarJobs, JobError, Published};

/// What the pipeline does with a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Mode {
    /// The large detector on the full frame, no SR (the paper's "YOLO11x alone").
    #[serde(rename = "baseline")]
    Baseline,
    /// The small detector on the full frame only.
    #[serde(rename = "near")]
    Near,
    /// SAHI-style: the large detector on the full frame plus uniform overlapping slices.
    #[serde(rename = "sahi")]
    Sahi,
    /// SR on the whole frame, then the large detector on the 2×2 grid of the SR frame; plus the near branch.
    #[serde(rename = "full-sr")]
    FullSr,
    /// SR on the static 2×2 tiles, the large detector on each; plus the near branch.
    #[serde(rename = "static")]
    Static,
    /// Depth-scaled crops of the far field (magnified by depth, packed into canvases for the
    /// large detector); plus the near branch.
    #[serde(rename = "dynamic")]
    Dynamic,
    /// `dynamic`, gated per frame by the adaptive decision (scene scores vs the learned threshold).
    #[serde(rename = "adaptive")]
    Adaptive,
    /// `dynamic`, gated by the paper's rule (`S > θ`, θ learned per camera): the baseline of
    /// the learned gate (`learner.policy = "paper"` makes `adaptive` this rule too).
    #[serde(rename = "adaptive-paper")]
    AdaptivePaper,
}

impl Mode {
    pub const ALL: [Mode; 8] = [
        Mode::Baseline,
        Mode::Near,
        Mode::Sahi,
        Mode::FullSr,
        Mode::Static,
        Mode::Dynamic,
        Mode::Adaptive,
        Mode::AdaptivePaper,
    ];

    /// The modes whose far pass a per-camera gate decides (`adaptive`, `adaptive-paper`).
    pub fn is_adaptive(&self) -> bool {
        matches!(self, Mode::Adaptive | Mode::AdaptivePaper)
    }

    pub fn as_str(&self) -> &'static str {
        match self {
            Mode::Baseline => "baseline",
            Mode::Near => "near",
            Mode::Sahi => "sahi",
            Mode::FullSr => "full-sr",
            Mode::Static => "static",
            Mode::Dynamic => "dynamic",
            Mode::Adaptive => "adaptive",
            Mode::AdaptivePaper => "adaptive-paper",
        }
    }
}

impl FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Mode::ALL
            .iter()
            .copied()
            .find(|m| m.as_str() == s)
            .ok_or_else(|| format!("unknown mode {s:?} (baseline, near, sahi, full-sr, static, dynamic, adaptive, adaptive-paper)"))
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The `[pipeline]` section.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineConfig {
    /// Default mode: baseline, near, sahi, full-sr, static, dynamic, adaptive or adaptive-paper.
    pub mode: String,
    /// The far pass's pixels per frame, in frames: magnified crops (farthest first) go to the
    /// far detector while their pixels fit `far_budget` times the far detector's whole-frame
    /// input (1 = the pixels of one native call on the frame), on canvases sized to them.
    pub far_budget: f32,
    /// `adaptive`: start the far pass before the gate has decided (it needs the near boxes), on
    /// the core the near pass leaves free; a frame the gate turns off stops the far calls and
    /// keeps no far box. Off: the far pass waits for the decision.
    pub speculative_far: bool,
    /// Padding between crops on a canvas, pixels.
    pub mosaic_gap_px: i32,
    /// `dynamic` and `adaptive` on a stream with tracks (`track.enabled`; DetectStream, Detect
    /// with a stream_id, eval/replay over a sequence): the far pass crops around the tracked far
    /// objects' predicted boxes plus a rotating sweep of the far field, farthest first
    /// ([`Pipeline::run_on_stream`]), instead of every depth-scaled crop. Off: every frame's far
    /// pass is the lone frame's.
    pub track_crops: bool,
    /// The sweep of `track_crops`: each frame looks at the depth-scaled crops of one of this many
    /// vertical slices of the frame, so the whole far field is looked at every `sweep_frames`
    /// frames (docs/PERFORMANCE.md, "Far crops placed by tracks").
    pub sweep_frames: u32,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            mode: "adaptive".into(),
            far_budget: 1.0,
            speculative_far: true,
            mosaic_gap_px: 16,
            track_crops: true,
            sweep_frames: 4,
        }
    }
}

/// Everything a pipeline is built from: the sections of the configuration its stages own, plus
/// the decision parameters an `adaptive` frame uses when no learner supplies them (those of a
/// camera's first frame). `config::Config` assembles it (`impl From<&Config>`).
#[derive(Debug, Clone)]
pub struct PipelineSettings {
    /// Directory of relative model paths (`[models] dir`).
    pub models_dir: String,
    pub runtime: RuntimeConfig,
    pub limits: LimitsConfig,
    pub pipeline: PipelineConfig,
    pub stereo: StereoConfig,
    pub tiling: TilingConfig,
    pub sr: SrConfig,
    pub detect: DetectConfig,
    pub fusion: FusionConfig,
    pub sahi: SahiConfig,
    /// Tracks across frames (`stages::track`): kept by the callers that see a stream of frames.
    pub track: TrackConfig,
    /// Parameters of [`Pipeline::run`] in `adaptive` mode.
    pub initial_decision: DecisionParams,
}

/// SAHI-style slicing for the `sahi` mode.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SahiConfig {
    /// Slice width and height, pixels of the original frame.
    pub slice_width: i32,
    pub slice_height: i32,
    /// Overlap between neighbouring slices, as a share of the slice side.
    pub overlap: f32,
    /// Also run the detector on the whole frame (SAHI's `perform_standard_pred`).
    pub full_frame: bool,
    /// `greedy_nmm` (SAHI's default) or `nms`.
    pub merge: String,
    /// `ios` (SAHI's default) or `iou`.
    pub match_metric: String,
    pub match_threshold: f32,
}

impl Default for SahiConfig {
    fn default() -> Self {
        Self {
            slice_width: 512,
            slice_height: 512,
            overlap: 0.2,
            full_frame: true,
            merge: "greedy_nmm".into(),
            match_metric: "ios".into(),
            match_threshold: 0.5,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Validation(#[from] ValidationError),
    #[error(transparent)]
    Stereo(#[from] StereoError),
    #[error(transparent)]
    Tiling(#[from] TilingError),
    #[error(transparent)]
    Sr(#[from] SrError),
    #[error(transparent)]
    Detect(#[from] DetectError),
    #[error(transparent)]
    Fusion(#[from] FusionError),
    #[error("sahi.{field}: {detail}")]
    Sahi { field: &'static str, detail: String },
    #[error("pipeline.{field}: {detail}")]
    Config { field: &'static str, detail: String },
    #[error("pipeline: opencv: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error(transparent)]
    Scene(#[from] crate::stages::scene::SceneError),
    #[error(transparent)]
    ScoreTable(#[from] score_tables::ScoreTableError),
    #[error("pipeline: the near branch stopped unexpectedly")]
    BranchPanicked,
}

/// Milliseconds spent per stage on one frame. `near` (the whole-frame pass of the near detector)
/// and `far` (the far branch after depth: tiling, SR and the far detector; in `baseline` and
/// `sahi` the large detector's whole work) overlap in time. With depth computed ahead
/// ([`Pipeline::depth_step`], a pipelined stream) `stereo` is that step's time and `total` that
/// time plus the second step's ([`Pipeline::run_given`]), without the wait between them.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct StageTimings {
    pub stereo: f64,
    pub tiling: f64,
    pub sr: f64,
    pub near: f64,
    pub far: f64,
    pub fusion: f64,
    pub total: f64,
}

/// Everything the pipeline learned about one frame.
#[derive(Debug)]
pub struct FrameResult {
    pub frame_id: String,
    pub mode: Mode,
    pub detections: Vec<Detection>,
    pub tiles: Vec<Tile>,
    pub timings: StageTimings,
    /// Pixels of the original frame that went through SR.
    pub sr_pixels: i64,
    pub depth: Option<DepthMap>,
    /// The adaptive decision (mode `adaptive` only).
    pub decision: Option<Decision>,
    pub scene: Option<SceneScores>,
    /// The far pass's yield when it ran (depth-scaled crops, default fusion): the far-branch
    /// detections of `detections` that are no near duplicates ([`Fusion::far_yield`]), before
    /// any client filter. `None` when no far pass ran (or an adaptive frame's gate turned it off).
    pub far_yield: Option<Vec<Detection>>,
    /// The far detector's calls on this frame (canvas pixels and time), for the scheduler's
    /// cost model; calls a budget left out are not here.
    pub far_calls: Vec<FarCall>,
    /// Far crops left out by a real-time frame's budget (the pass stopped there).
    pub far_crops_dropped: usize,
    /// Boxes scored below the detectors' thresholds (down to `track.candidate_score`), fused as
    /// the detections are and no duplicates of them: candidates for the tracker's second round.
    pub candidates: Vec<Detection>,
}

/// A frame's depth from the first of the frame path's two steps ([`Pipeline::depth_step`]): a
/// pipelined stream computes it for frame t+1 while frame t is in detection, then hands it to
/// [`Pipeline::run_given`].
#[derive(Debug)]
pub struct Depth {
    pub map: DepthMap,
    /// Time of the step, milliseconds (the frame's `stereo` timing).
    pub ms: f64,
}

/// The loaded stages.
pub struct Pipeline {
    cfg: PipelineSettings,
    stereo: Stereo,
    tiling: Tiling,
    sr: SuperResolution,
    near: Detector,
    far: Detector,
    fusion: Fusion,
    sahi_fusion: Fusion,
    score_table: score_tables::Resolved,
}

impl std::fmt::Debug for Pipeline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pipeline")
            .field("near", &self.near)
            .field("far", &self.far)
            .field("sr", &self.sr)
            .finish()
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1000.0
}

/// Most frames a sweep may take to cover the far field (`pipeline.sweep_frames`).
pub const MAX_SWEEP_FRAMES: u32 = 64;

/// What a stream with tracks knows before one of its frames: its tracks predicted to the frame's
/// time (`Tracker::expect`), the frame's place in the stream (the sweep's phase), and for a
/// real-time frame the time its far pass may take (the scheduler's start, in module `schedule`).
#[derive(Debug, Clone, Copy)]
pub struct StreamContext<'a> {
    pub predicted: &'a [TrackView],
    pub frame_index: u64,
    pub budget: Option<FarBudget>,
}

/// The time a real-time frame's far pass may take: its canvases are sized to end by `deadline`
/// (at `ms_per_mpx`, on the caller's thread from when its crops are ready and on the frame
/// pass's once that is done, `frame_pass_ms` after the frame began), the highest-ranked crops
/// first, and no far-detector call starts after `deadline`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FarBudget {
    pub deadline: Instant,
    /// The far detector's measured milliseconds per megapixel of canvas; 0 = not measured yet
    /// (only the deadline bounds the pass).
    pub ms_per_mpx: f64,
    /// When the whole-frame pass's thread is expected to be free for far calls, milliseconds
    /// after the frame began (its pass, and in adaptive the gate's decision; 0 = unknown).
    pub frame_pass_ms: f64,
}

/// One far-detector call of a frame: its canvas (size, pixels) and its time, milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FarCall {
    pub width: i32,
    pub height: i32,
    pub px: i64,
    pub ms: f64,
}

/// How many far-detector calls run at once: the caller's thread and the frame pass's (module
/// [`work`]).
const FAR_CALLS_AT_ONCE: usize = 2;

/// The adaptive decision, the scene scores it came from and its time, ms.
type Decided = (Decision, SceneScores, f64);

/// Canvas sizes and where each crop sits on them ([`Pipeline::pack_crops`]).
type Packed = (Vec<(i32, i32)>, Vec<Placement>);

/// What the two threads of one frame share (module [`work`]): the near boxes and the far crops
/// (the gate's inputs, with depth), the adaptive decision once taken (with its time, ms), and
/// the far calls.
#[derive(Default)]
struct Shared {
    near: Published<Vec<Scored>>,
    depth: OnceLock<DepthMap>,
    crops: OnceLock<decision::FarCrops>,
    decision: Mutex<Option<Result<Decided, scene::SceneError>>>,
    jobs: FarJobs,
}

/// The far detector's calls for a frame's crops: the images, and (canvases) where each crop
/// sits on them; without placements, call `i` is crop `i` alone.
#[derive(Default)]
struct FarCalls {
    images: Vec<Mat>,
    placements: Option<Vec<Placement>>,
}

impl FarCalls {
    /// Keeps the tiles whose call `keep` says so (all of them without placements: one call each).
    fn keep_tiles_of(&self, tiles: &mut Vec<Tile>, keep: impl Fn(usize) -> bool) {
        let mut i = 0;
        tiles.retain(|_| {
            let c = self.placements.as_ref().map_or(i, |p| p.get(i).map_or(usize::MAX, |p| p.canvas));
            i += 1;
            keep(c)
        });
    }

    /// The boxes `found` on each call, mapped back to the frame (`w`×`h`) through `tiles`.
    fn boxes(&self, found: &[Vec<Scored>], tiles: &[Tile], w: i32, h: i32) -> Vec<CropBox> {
        match &self.placements {
            Some(placements) => found
                .iter()
                .enumerate()
                .flat_map(|(c, boxes)| {
                    let on: Vec<(Placement, &Tile)> = (0..tiles.len())
                        .filter(|&i| placements[i].canvas == c)
                        .map(|i| (placements[i], &tiles[i]))
                        .collect();
                    plan::canvas_boxes_to_frame(boxes, &on, w, h)
                })
                .collect(),
            None => tiles
                .iter()
                .zip(found)
                .flat_map(|(t, boxes)| {
                    boxes
                        .iter()
                        .filter_map(|b| plan::crop_box_to_frame(b, (0, 0), t, w, h))
                        .collect::<Vec<_>>()
                })
                .collect(),
        }
    }
}

/// The far branch's part of a frame's outcome (depth is shared).
struct FarPart {
    tiles: Vec<Tile>,
    boxes: Vec<CropBox>,
    decision: Option<Decision>,
    scene: Option<SceneScores>,
    /// The far branch looked at the frame's crops (the plan has crops and no gate turned them off).
    ran: bool,
    calls: Vec<FarCall>,
    /// Crops a real-time frame's budget left out.
    dropped: usize,
}

/// What the far branch produced for one frame.
struct FarOutcome {
    depth: DepthMap,
    tiles: Vec<Tile>,
    boxes: Vec<CropBox>,
    decision: Option<Decision>,
    scene: Option<SceneScores>,
    ran: bool,
    calls: Vec<FarCall>,
    dropped: usize,
}

impl Pipeline {
    /// Validates the configuration and loads every model (with a warm-up run each).
    pub fn new(settings: impl Into<PipelineSettings>) -> Result<Self, PipelineError> {
        let cfg = &settings.into();
        let dir = cfg.models_dir.as_str();
        crate::inference::set_opencv_threads(&cfg.runtime)?;
        let stereo = Stereo::new(&cfg.stereo)?;
        let tiling = Tiling::new(&cfg.tiling)?;
        let sr = SuperResolution::new(&cfg.sr, &cfg.runtime, dir)?;
        // On streams with tracks, the detectors' low-score boxes are the tracker's candidates.
        let floor = if cfg.track.enabled { cfg.track.candidate_score } else { 0.0 };
        let near = Detector::new("detect.near", &cfg.detect.near, &cfg.runtime, dir)?.with_candidates(floor);
        // The far detector runs after the near branch has finished in most frames: let it use
        // more threads.
        let mut far_cfg = cfg.detect.far.clone();
        if far_cfg.intra_threads == 0 {
            far_cfg.intra_threads = cfg.runtime.far_intra_threads.max(1);
        }
        // Two far calls at once (module `work`), one thread each.
        let far = Detector::new("detect.far", &far_cfg, &cfg.runtime, dir)?
            .with_workers(FAR_CALLS_AT_ONCE, cfg.runtime.intra_threads, &cfg.runtime)?
            .with_candidates(floor);
        // Far scores on the near branch's scale: the table fitted for these two detectors.
        let score_table = score_tables::resolve(cfg)?;
        if let Some(why) = &score_table.refused {
            tracing::error!("{why}");
        }
        let fusion_cfg = FusionConfig {
            score_calibration: score_table.points.clone(),
            ..cfg.fusion.clone()
        };
        let fusion = Fusion::new(&fusion_cfg)?.with_road(tiling.road_band());
        if !(cfg.pipeline.far_budget.is_finite() && cfg.pipeline.far_budget > 0.0 && cfg.pipeline.far_budget <= 16.0) {
            return Err(PipelineError::Config {
                field: "far_budget",
                detail: format!(
                    "{}: must be within (0, 16] (frames of far-detector pixels)",
                    cfg.pipeline.far_budget
                ),
            });
        }
        if !(1..=MAX_SWEEP_FRAMES).contains(&cfg.pipeline.sweep_frames) {
            return Err(PipelineError::Config {
                field: "sweep_frames",
                detail: format!("{}: must be within 1..={MAX_SWEEP_FRAMES}", cfg.pipeline.sweep_frames),
            });
        }
        if cfg.pipeline.mosaic_gap_px < 0 {
            return Err(PipelineError::Config {
                field: "mosaic_gap_px",
                detail: "must be >= 0".into(),
            });
        }
        let s = &cfg.sahi;
        if s.slice_width < 32 || s.slice_height < 32 {
            return Err(PipelineError::Sahi {
                field: "slice_width",
                detail: "slices must be at least 32 px".into(),
            });
        }
        if !(0.0..0.9).contains(&s.overlap) {
            return Err(PipelineError::Sahi {
                field: "overlap",
                detail: "must be within 0..0.9".into(),
            });
        }
        let sahi_fusion = Fusion::new(&FusionConfig::sahi(&cfg.fusion, &s.merge, &s.match_metric, s.match_threshold))?;
        Ok(Self {
            cfg: cfg.clone(),
            stereo,
            tiling,
            sr,
            near,
            far,
            fusion,
            sahi_fusion,
            score_table,
        })
    }

    pub fn config(&self) -> &PipelineSettings {
        &self.cfg
    }

    /// The far score table in force and where it came from.
    pub fn score_table(&self) -> &score_tables::Resolved {
        &self.score_table
    }

    /// The far detector's cost, milliseconds per megapixel: one call on a mid-grey 640×256
    /// canvas (a typical far canvas), timed after a first untimed one. A real-time stream's first
    /// frames are budgeted with it, before their own calls are timed.
    pub fn far_cost_probe(&self) -> Result<f64, PipelineError> {
        let canvas = Mat::new_rows_cols_with_default(256, 640, opencv::core::CV_8UC3, opencv::core::Scalar::all(114.0))?;
        self.far.detect_on(Some(0), &canvas)?;
        let t = Instant::now();
        self.far.detect_on(Some(0), &canvas)?;
        Ok(ms(t) / (640.0 * 256.0 / 1e6))
    }
    pub fn stereo(&self) -> &Stereo {
        &self.stereo
    }
    pub fn sr(&self) -> &SuperResolution {
        &self.sr
    }
    pub fn far_detector(&self) -> &Detector {
        &self.far
    }
    pub fn near_detector(&self) -> &Detector {
        &self.near
    }

    /// Runs one frame in `mode`; `adaptive` uses [`PipelineSettings::initial_decision`] and no history.
    pub fn run(&self, frame: &Frame, mode: Mode) -> Result<FrameResult, PipelineError> {
        self.run_given(frame, mode, None)
    }

    /// [`Pipeline::run`] with the frame's depth from [`Pipeline::depth_step`] when given (the
    /// second step of a pipelined stream: detection and fusion); the same result either way.
    pub fn run_given(&self, frame: &Frame, mode: Mode, depth: Option<Depth>) -> Result<FrameResult, PipelineError> {
        if mode.is_adaptive() {
            let params = self.initial_decision(mode);
            return self.run_adaptive_given(frame, &params, &[], depth);
        }
        let left = frame.left();
        self.execute(frame, mode, self.plan(mode, left.cols(), left.rows()), depth)
    }

    /// Runs one frame of a stream with tracks in `mode` (not `adaptive`: that is
    /// [`Pipeline::run_adaptive_on_stream`]): with `pipeline.track_crops`, `dynamic` is
    /// [`Pipeline::run_tracked`]; a real-time frame's far pass keeps to `stream.budget`. `depth`
    /// as for [`Pipeline::run_given`].
    pub fn run_on_stream(
        &self,
        frame: &Frame,
        mode: Mode,
        stream: StreamContext<'_>,
        depth: Option<Depth>,
    ) -> Result<FrameResult, PipelineError> {
        if self.cfg.pipeline.track_crops && mode == Mode::Dynamic {
            return self.run_tracked(frame, stream, depth);
        }
        if mode.is_adaptive() {
            let params = self.initial_decision(mode);
            return self.run_adaptive_on_stream(frame, &params, &[], stream, depth);
        }
        let left = frame.left();
        let mut plan = self.plan(mode, left.cols(), left.rows());
        plan.budget = stream.budget;
        self.execute(frame, mode, plan, depth)
    }

    /// `dynamic` with the far pass placed by the stream's tracks: crops around the tracked far
    /// objects ([`Pipeline::far_targets`]) plus the sweep's slice of the depth-scaled crops
    /// (`pipeline.sweep_frames`), within `dynamic`'s pixel budget and the stream's time budget.
    /// `depth` as for [`Pipeline::run_given`].
    pub fn run_tracked(&self, frame: &Frame, stream: StreamContext<'_>, depth: Option<Depth>) -> Result<FrameResult, PipelineError> {
        let mode = Mode::Dynamic;
        let left = frame.left();
        let mut plan = self.plan(mode, left.cols(), left.rows());
        plan.crops = self.placed_by_tracks(frame, &stream, self.cfg.tiling.max_tiles);
        plan.budget = stream.budget;
        self.execute(frame, mode, plan, depth)
    }

    /// The far crops of a stream's frame: placed by its tracks with `pipeline.track_crops`
    /// ([`Pipeline::placed_by_tracks`]), else every depth-scaled crop.
    fn tracked_crops(&self, frame: &Frame, stream: &StreamContext<'_>, max_crops: usize) -> Crops {
        if self.cfg.pipeline.track_crops {
            self.placed_by_tracks(frame, stream, max_crops)
        } else {
            Crops::DepthScaled { max_crops }
        }
    }

    /// Crops around the stream's tracked far objects plus the sweep's slice of the depth-scaled
    /// crops, at most `max_crops` of the field.
    fn placed_by_tracks(&self, frame: &Frame, stream: &StreamContext<'_>, max_crops: usize) -> Crops {
        let left = frame.left();
        let (w, h) = (left.cols(), left.rows());
        let field = self.far_field(&frame.calibration, w, h, max_crops);
        Crops::Tracked {
            targets: self.far_targets(stream.predicted, &field),
            field,
            sweep: Sweep {
                frame_index: stream.frame_index,
                frames: self.cfg.pipeline.sweep_frames,
            },
        }
    }

    /// The tracks the far pass of `field` follows: those of the far field — last found by the far
    /// branch, or at a distance within the field, or with a box below the near branch's reliable
    /// height — as the tiling stage's targets.
    pub fn far_targets(&self, predicted: &[TrackView], field: &FarField) -> Vec<FarTarget> {
        let from = field.bands.first().map_or(f32::INFINITY, |b| b.from_m);
        predicted
            .iter()
            .filter(|t| t.branch == Branch::Far || t.distance_m.is_some_and(|z| z >= from) || t.bbox.height() < field.max_apparent_px)
            .map(|t| FarTarget {
                bbox: t.bbox,
                distance_m: t.distance_m,
            })
            .collect()
    }

    /// Adaptive mode: `dynamic`'s plan with the decision as its gate — near branch and depth at
    /// once, then the scene scores and the decision; the far crops (at most `params.max_tiles`)
    /// only when it says so. `recent` are the camera's last decisions (for `Sh`).
    pub fn run_adaptive(&self, frame: &Frame, params: &DecisionParams, recent: &[bool]) -> Result<FrameResult, PipelineError> {
        self.run_adaptive_given(frame, params, recent, None)
    }

    /// [`Pipeline::run_adaptive`] with the frame's depth when given (see [`Pipeline::run_given`]).
    pub fn run_adaptive_given(
        &self,
        frame: &Frame,
        params: &DecisionParams,
        recent: &[bool],
        depth: Option<Depth>,
    ) -> Result<FrameResult, PipelineError> {
        let left = frame.left();
        let mut plan = self.plan(Mode::Dynamic, left.cols(), left.rows());
        plan.crops = Crops::DepthScaled {
            max_crops: params.max_tiles.clamp(1, self.cfg.tiling.max_tiles),
        };
        plan.gate = Some(Gate { params, recent });
        self.execute(frame, adaptive_mode(params), plan, depth)
    }

    /// Adaptive mode on a stream with tracks: the gate over the stream's far crops (placed by
    /// its tracks with `pipeline.track_crops`, [`Pipeline::run_tracked`]), a real-time frame's
    /// far pass within `stream.budget`.
    pub fn run_adaptive_on_stream(
        &self,
        frame: &Frame,
        params: &DecisionParams,
        recent: &[bool],
        stream: StreamContext<'_>,
        depth: Option<Depth>,
    ) -> Result<FrameResult, PipelineError> {
        let left = frame.left();
        let mut plan = self.plan(Mode::Dynamic, left.cols(), left.rows());
        plan.crops = self.tracked_crops(frame, &stream, params.max_tiles.clamp(1, self.cfg.tiling.max_tiles));
        plan.gate = Some(Gate { params, recent });
        plan.budget = stream.budget;
        self.execute(frame, adaptive_mode(params), plan, depth)
    }

    /// A learner-less adaptive frame's parameters ([`PipelineSettings::initial_decision`]) under
    /// the mode's gate.
    fn initial_decision(&self, mode: Mode) -> DecisionParams {
        let mut p = self.cfg.initial_decision.clone();
        if mode == Mode::AdaptivePaper {
            p.policy = crate::stages::decision::Policy::Paper;
        }
        p
    }

    /// The first of the frame path's two steps: validation, then depth (SGBM for stereo input,
    /// as given for RGB-D). It needs no detector and no per-camera state, so a pipelined stream
    /// runs it for the next frame while this one is in detection ([`Pipeline::run_given`]).
    pub fn depth_step(&self, frame: &Frame) -> Result<Depth, PipelineError> {
        frame.validate(self.cfg.limits.max_dim)?;
        let t = Instant::now();
        let map = self.depth(frame)?;
        Ok(Depth { map, ms: ms(t) })
    }

    /// The plan of `mode` for a `width`×`height` frame (`adaptive`: `dynamic`'s, without its gate).
    pub fn plan(&self, mode: Mode, width: i32, height: i32) -> Plan<'static> {
        let (cw, ch) = self.far_canvas(width, height);
        let canvases = Feed::Canvases {
            budget_px: (f64::from(self.cfg.pipeline.far_budget) * f64::from(cw) * f64::from(ch)) as i64,
        };
        let sr_scale = self.sr.scale();
        let magnified = |tiles: Vec<Tile>| tiles.into_iter().map(|t| Tile { scale: sr_scale, ..t }).collect::<Vec<_>>();
        match mode {
            Mode::Baseline => Plan::frame_only(FramePass::Large),
            Mode::Near => Plan::frame_only(FramePass::Near),
            Mode::Sahi => {
                let s = &self.cfg.sahi;
                let slices = slice_rects(width, height, s.slice_width, s.slice_height, s.overlap)
                    .into_iter()
                    .map(|r| Tile {
                        x: r.x,
                        y: r.y,
                        width: r.width,
                        height: r.height,
                        scale: 1,
                        depth_m: None,
                    })
                    .collect();
                Plan {
                    frame_pass: if s.full_frame { FramePass::Large } else { FramePass::None },
                    crops: Crops::Fixed(slices),
                    feed: Feed::EachResized,
                    sr_whole_frame: false,
                    fusion: FusionKind::Sahi,
                    gate: None,
                    budget: None,
                }
            }
            Mode::FullSr | Mode::Static => Plan {
                frame_pass: FramePass::Near,
                crops: Crops::Fixed(magnified(self.tiling.static_tiles(width, height))),
                // Every quarter of the frame is larger than a canvas: each is resized on its own.
                feed: Feed::EachResized,
                sr_whole_frame: mode == Mode::FullSr,
                fusion: FusionKind::Default,
                gate: None,
                budget: None,
            },
            Mode::Dynamic | Mode::Adaptive | Mode::AdaptivePaper => Plan {
                frame_pass: FramePass::Near,
                crops: Crops::DepthScaled {
                    max_crops: self.cfg.tiling.max_tiles,
                },
                feed: canvases,
                sr_whole_frame: false,
                fusion: FusionKind::Default,
                gate: None,
                budget: None,
            },
        }
    }

    /// The far detector's canvas for a `width`×`height` frame: the input size the far detector
    /// feeds a whole frame at (its fixed or letterbox size; the frame's own size, stride-aligned,
    /// when it runs natively). A canvas of that size goes in without resampling, so crops
    /// magnified onto it reach the detector at their magnification.
    pub fn far_canvas(&self, width: i32, height: i32) -> (i32, i32) {
        self.far.input_size_for(width, height)
    }

    /// Where the far field starts for this calibration and frame size, metres: where a car
    /// (`tiling.object_height_m`) falls below the near detector's reliable height at the scale
    /// the near branch feeds the frame, `Z_near = s·fy·H/h_near` — or `tiling.far_from_m` when set.
    pub fn far_start_m(&self, calib: &Calibration, width: i32, height: i32) -> f32 {
        if self.cfg.tiling.far_from_m > 0.0 {
            return self.cfg.tiling.far_from_m;
        }
        let s = fed_scale(&self.near, width, height);
        tiling::reach_m(calib.fy as f32, s, self.cfg.tiling.object_height_m, self.near.reliable_height_px())
    }

    /// The far field of a frame: its depth bands with their magnifications, the canvas, and the
    /// crop budget.
    pub fn far_field(&self, calib: &Calibration, width: i32, height: i32, max_crops: usize) -> FarField {
        let (cw, ch) = self.far_canvas(width, height);
        let from = self.far_start_m(calib, width, height);
        // A canvas of the far detector's input size goes in at scale 1.
        let bands = self
            .tiling
            .far_bands(calib.fy as f32, from, 1.0, self.far.reliable_height_px(), &self.sr.scales());
        let s = fed_scale(&self.near, width, height).max(1e-3);
        FarField {
            bands,
            canvas_width: cw,
            canvas_height: ch,
            max_crops,
            max_apparent_px: self.near.reliable_height_px() / s,
        }
    }

    /// Runs `plan` on one frame: validation; the whole-frame pass on its own thread while depth
    /// (unless `depth` is given) and the far branch run on this one (with a gate, the near boxes
    /// are awaited first: the decision needs them); fusion; timings.
    fn execute(&self, frame: &Frame, mode: Mode, plan: Plan<'_>, depth: Option<Depth>) -> Result<FrameResult, PipelineError> {
        let t0 = Instant::now();
        let ahead_ms = depth.as_ref().map_or(0.0, |d| d.ms);
        let (boxes, far, mut timings) = self.gather(frame, &plan, depth)?;
        let t = Instant::now();
        let fusion = match plan.fusion {
            FusionKind::Default => &self.fusion,
            FusionKind::Sahi => &self.sahi_fusion,
        };
        // Depth-scaled crops cover the far field only: their boxes stop at its start.
        let far_from = matches!(plan.crops, Crops::DepthScaled { .. } | Crops::Tracked { .. }).then(|| {
            let left = frame.left();
            self.far_start_m(&frame.calibration, left.cols(), left.rows())
        });
        // The far pass's yield is measured after fusion, against the near boxes as they were
        // before it.
        let far_ran =
            matches!(plan.crops, Crops::DepthScaled { .. } | Crops::Tracked { .. }) && plan.fusion == FusionKind::Default && far.ran;
        let near_boxes: Vec<BranchBox> = if far_ran {
            boxes.iter().filter(|b| b.branch == Branch::Near).cloned().collect()
        } else {
            Vec::new()
        };
        let (boxes, candidates): (Vec<BranchBox>, Vec<BranchBox>) = boxes.into_iter().partition(|b| {
            let det = if b.branch == Branch::Near { &self.near } else { &self.far };
            b.scored.score >= det.conf_threshold()
        });
        let detections = fusion.fuse_far_from(boxes, Some(&far.depth), &frame.calibration, far_from);
        let candidates = fusion.candidates(candidates, &detections, Some(&far.depth), &frame.calibration, far_from);
        let far_yield = far_ran.then(|| fusion.far_yield(&detections, &near_boxes));
        timings.fusion = ms(t);
        timings.total = ms(t0) + ahead_ms;
        let left = frame.left();
        let sr_pixels = if plan.sr_whole_frame && !far.tiles.is_empty() {
            i64::from(left.cols()) * i64::from(left.rows())
        } else {
            far.tiles.iter().filter(|t| t.scale > 1).map(Tile::area).sum()
        };
        Ok(FrameResult {
            frame_id: frame.frame_id.clone(),
            mode,
            detections,
            tiles: far.tiles,
            timings,
            sr_pixels,
            depth: Some(far.depth),
            decision: far.decision,
            scene: far.scene,
            far_yield,
            far_calls: far.calls,
            far_crops_dropped: far.dropped,
            candidates,
        })
    }

    /// Every branch's boxes of `mode` (not `adaptive`) before fusion — scores as the detectors
    /// gave them — and the depth map: what `farsight calibrate` pairs.
    pub fn branch_boxes(&self, frame: &Frame, mode: Mode) -> Result<(Vec<BranchBox>, DepthMap), PipelineError> {
        let left = frame.left();
        let (boxes, far, _) = self.gather(frame, &self.plan(mode, left.cols(), left.rows()), None)?;
        Ok((boxes, far.depth))
    }

    /// The depth-scaled crops of a frame's far field, at most `max_crops` (before any canvas budget).
    pub fn far_crops(
        &self,
        depth: &DepthMap,
        calib: &Calibration,
        width: i32,
        height: i32,
        max_crops: usize,
    ) -> Result<Vec<Tile>, PipelineError> {
        let field = self.far_field(calib, width, height, max_crops);
        Ok(self.tiling.far_crops(depth, calib, &field)?)
    }

    /// The far detector on `tiles` of the left image, each magnified by its scale, packed into
    /// canvases sized to them (no budget); boxes in frame pixels.
    pub fn far_boxes(&self, left: &Mat, tiles: &mut Vec<Tile>) -> Result<Vec<CropBox>, PipelineError> {
        let feed = Feed::Canvases { budget_px: i64::MAX };
        let calls = self.prepare_crops(left, feed, false, tiles, &mut StageTimings::default())?;
        let found = calls.images.iter().map(|m| self.far.detect(m)).collect::<Result<Vec<_>, _>>()?;
        Ok(calls.boxes(&found, tiles, left.cols(), left.rows()))
    }

    /// The whole-frame pass on its own thread beside depth and the far branch, both threads then
    /// sharing the far detector's calls (module [`work`]); both branches' boxes, the far outcome,
    /// and the timings of everything but fusion.
    fn gather(
        &self,
        frame: &Frame,
        plan: &Plan<'_>,
        depth: Option<Depth>,
    ) -> Result<(Vec<BranchBox>, FarOutcome, StageTimings), PipelineError> {
        frame.validate(self.cfg.limits.max_dim)?;
        let left = frame.left();
        let mut timings = StageTimings::default();
        let has_crops = plan.crops != Crops::None;
        // With crops to share, the large detector's frame pass runs on a worker session (one
        // call each at once); alone (baseline) on its own, with all its threads.
        let (whole_det, whole_branch, whole_worker) = match plan.frame_pass {
            FramePass::Large => (Some(&self.far), Branch::Far, has_crops.then_some(1)),
            FramePass::Near => (Some(&self.near), Branch::Near, None),
            FramePass::None => (None, Branch::Near, None),
        };
        let shared = Shared::default();
        let t_wall = Instant::now();
        let ahead = depth.is_some();
        let (whole, far) = std::thread::scope(|s| {
            let shared = &shared;
            let handle = s.spawn(move || {
                let t = Instant::now();
                let r = whole_det.map(|det| catch_unwind(AssertUnwindSafe(|| det.detect_on(whole_worker, left))));
                let took = ms(t);
                let r: Result<Vec<Scored>, PipelineError> = match r {
                    None => Ok(Vec::new()),
                    Some(Ok(r)) => r.map_err(PipelineError::from),
                    Some(Err(_)) => Err(PipelineError::BranchPanicked),
                };
                // The gate's input (a failed pass is reported by the caller: no boxes here).
                shared.near.publish(r.as_ref().map(Vec::clone).unwrap_or_default());
                if has_crops {
                    if let Some(gate) = &plan.gate {
                        self.try_decide(frame, gate, shared);
                    }
                    shared.jobs.work(&self.far, Some(1), || {});
                }
                (r, took)
            });
            let far = self.far_branch(frame, plan, depth, &mut timings, shared, t_wall);
            let whole = match handle.join() {
                Ok((r, t)) => r.map(|b| (b, t)),
                Err(_) => Err(PipelineError::BranchPanicked),
            };
            (whole, far)
        });
        let (whole_boxes, whole_ms) = whole?;
        let far = far?;
        let depth = shared.depth.into_inner().ok_or(PipelineError::BranchPanicked)?;
        match plan.frame_pass {
            // The large detector's whole work: its frame pass and its crops overlap in time; the
            // far branch is the wall time after depth (none when it was computed ahead).
            FramePass::Large if timings.far > 0.0 => timings.far = ms(t_wall) - if ahead { 0.0 } else { timings.stereo },
            FramePass::Large => timings.far = whole_ms,
            _ => timings.near = whole_ms,
        }
        let mut far = FarOutcome {
            depth,
            tiles: far.tiles,
            boxes: far.boxes,
            decision: far.decision,
            scene: far.scene,
            ran: far.ran,
            calls: far.calls,
            dropped: far.dropped,
        };
        let mut boxes: Vec<BranchBox> = whole_boxes
            .into_iter()
            .map(|b| BranchBox {
                class_name: whole_det.map_or_else(String::new, |d| d.class_name(b.class_id)),
                scored: b,
                branch: whole_branch,
                magnification: 0,
                cut: false,
            })
            .collect();
        boxes.extend(std::mem::take(&mut far.boxes).into_iter().map(|b| BranchBox {
            class_name: self.far.class_name(b.scored.class_id),
            scored: b.scored,
            branch: Branch::Far,
            magnification: b.magnification,
            cut: b.cut,
        }));
        Ok((boxes, far, timings))
    }

    /// The adaptive decision, once its inputs are there (the near boxes, depth and the far
    /// crops) and only once per frame; a decision to skip the far pass cancels the far calls not
    /// yet started. Either thread may call it: the first that has every input decides.
    fn try_decide(&self, frame: &Frame, gate: &Gate<'_>, shared: &Shared) {
        let mut slot = shared.decision.lock().unwrap_or_else(|p| p.into_inner());
        if slot.is_some() {
            return;
        }
        let (Some(near), Some(depth), Some(crops)) = (shared.near.get(), shared.depth.get(), shared.crops.get()) else {
            return;
        };
        let t = Instant::now();
        let left = frame.left();
        let (w, h) = (left.cols(), left.rows());
        let near_dets: Vec<Detection> = near
            .iter()
            .map(|b| Detection {
                bbox: b.bbox,
                score: b.score,
                class_id: b.class_id,
                class_name: self.near.class_name(b.class_id),
                distance_m: None,
                branch: Branch::Near,
                track: None,
            })
            .collect();
        let stereo_input = matches!(frame.input, FrameInput::Stereo { .. });
        let decided = scene::characterise(left, &frame.calibration, depth, stereo_input, &near_dets, gate.recent).map(|scores| {
            let from = self.far_start_m(&frame.calibration, w, h);
            let (top, bottom) = self.tiling.road_band().rows(&frame.calibration, from, h);
            let far_share = decision::far_share(depth, from, top, bottom);
            // The near pass's own boxes where far road users stand, against its reliable height
            // in frame pixels (what the far field is cut from: `max_apparent_px`).
            let reliable_px = self.near.reliable_height_px() / fed_scale(&self.near, w, h).max(1e-3);
            let near_far = decision::near_in_far_band(&near_dets, top, bottom, reliable_px);
            let features = decision::features(&scores, far_share, &near_far, crops, gate.params.recent_yield);
            let mut dec = decision::decide(&scores, &features, crops, gate.params);
            dec.far_distance_m = f64::from(from);
            (dec, scores, ms(t))
        });
        if !decided.as_ref().is_ok_and(|(d, _, _)| d.sr_on) {
            shared.jobs.cancel();
        }
        *slot = Some(decided);
    }

    /// Depth (unless `given`: computed ahead by [`Pipeline::depth_step`]), then the crops: cut, fitted to the pixel budget, magnified, packed, fed to the far
    /// detector (this thread and, once its frame pass is done, the other), boxes mapped back to
    /// the frame. With a gate, the crops that fit the budget are its input: the decision is
    /// taken as soon as they and the near boxes are there — before the magnification when the
    /// near boxes already are (or `pipeline.speculative_far` is off), else while the far calls
    /// run, which it then stops; a frame it turns off keeps no far box.
    fn far_branch(
        &self,
        frame: &Frame,
        plan: &Plan<'_>,
        given: Option<Depth>,
        timings: &mut StageTimings,
        shared: &Shared,
        started: Instant,
    ) -> Result<FarPart, PipelineError> {
        let _close = shared.jobs.closer();
        let left = frame.left();
        let (w, h) = (left.cols(), left.rows());
        let depth = match given {
            Some(d) => {
                timings.stereo = d.ms;
                d.map
            }
            None => {
                let t = Instant::now();
                let d = self.depth(frame)?;
                timings.stereo = ms(t);
                d
            }
        };
        let depth = shared.depth.get_or_init(|| depth);
        let t_far = Instant::now();
        let decide = || {
            if let Some(gate) = &plan.gate {
                self.try_decide(frame, gate, shared);
            }
        };
        // The crops first: the gate weighs what they hold.
        let has_crops = plan.crops != Crops::None;
        let mut tiles = match &plan.crops {
            Crops::None => Vec::new(),
            Crops::Fixed(t) => t.clone(),
            Crops::DepthScaled { max_crops } => {
                let t = Instant::now();
                let field = self.far_field(&frame.calibration, w, h, *max_crops);
                let tiles = self.tiling.far_crops(depth, &frame.calibration, &field)?;
                timings.tiling += ms(t);
                tiles
            }
            Crops::Tracked { field, targets, sweep } => {
                let t = Instant::now();
                let tiles = self.tiling.tracked_crops(depth, &frame.calibration, field, targets, *sweep)?;
                timings.tiling += ms(t);
                tiles
            }
        };
        // A real-time frame: canvases sized to the time left on each thread, the highest-ranked
        // crops first; no call starts after the deadline.
        let split = plan
            .budget
            .and_then(|b| self.budget_split(&b, started, shared.near.get().is_some()));
        let before = tiles.len();
        let packed = self.pack_budgeted(w, h, plan.feed, &mut tiles, split);
        let mut dropped = before - tiles.len();
        shared.jobs.set_deadline(plan.budget.map(|b| b.deadline));
        if let Some(gate) = &plan.gate {
            let room = match plan.feed {
                Feed::Canvases { budget_px } => budget_px as f64,
                Feed::EachResized => 0.0,
            };
            // Set once per frame, here: a second set cannot happen.
            let _ = shared.crops.set(decision::FarCrops::of(&tiles, room));
            if !self.cfg.pipeline.speculative_far {
                shared.near.wait();
            }
            self.try_decide(frame, gate, shared);
            if shared.jobs.cancelled() {
                tiles.clear();
            }
        }
        let calls = if tiles.is_empty() {
            FarCalls::default()
        } else {
            self.crop_calls(left, packed, plan.sr_whole_frame, &tiles, timings)?
        };
        let images = calls.images.clone();
        shared.jobs.push_all(images);
        shared.jobs.work(&self.far, Some(0), decide);
        let finished = shared.jobs.finish();
        if plan.gate.is_some() && shared.decision.lock().unwrap_or_else(|p| p.into_inner()).is_none() {
            // The far calls ended before the near pass: decide now.
            shared.near.wait();
            decide();
        }
        let decision = shared.decision.lock().unwrap_or_else(|p| p.into_inner()).take();
        let (decision, scene, far_on) = match decision {
            None => (None, None, true),
            Some(Err(e)) => return Err(e.into()),
            Some(Ok((d, s, took))) => {
                timings.tiling += took;
                let on = d.sr_on;
                (Some(d), Some(s), on)
            }
        };
        let boxes = if far_on {
            // A call the deadline left out (`None`) found nothing; its crops were not looked at.
            let mut late_calls = Vec::new();
            let found = finished
                .results
                .into_iter()
                .enumerate()
                .map(|(c, r)| match r {
                    Some(Ok(b)) => Ok(b),
                    Some(Err(JobError::Detect(e))) => Err(PipelineError::from(e)),
                    Some(Err(JobError::Panicked)) => Err(PipelineError::BranchPanicked),
                    None if finished.late > 0 => {
                        late_calls.push(c);
                        Ok(Vec::new())
                    }
                    None => Err(PipelineError::BranchPanicked),
                })
                .collect::<Result<Vec<_>, _>>()?;
            let boxes = calls.boxes(&found, &tiles, w, h);
            if !late_calls.is_empty() {
                let before = tiles.len();
                calls.keep_tiles_of(&mut tiles, |c| !late_calls.contains(&c));
                dropped += before - tiles.len();
            }
            boxes
        } else {
            tiles.clear();
            Vec::new()
        };
        // The far branch's time after depth, also when a late decision stopped it (what the
        // speculative start cost); the learner counts it only on frames whose far pass ran.
        if has_crops && (far_on || !calls.images.is_empty()) {
            timings.far = ms(t_far);
        }
        if let Some(b) = &plan.budget {
            tracing::debug!(
                split = ?split,
                ms_per_mpx = b.ms_per_mpx,
                left_at_end_ms = b.deadline.saturating_duration_since(Instant::now()).as_secs_f64() * 1000.0,
                over_ms = Instant::now().saturating_duration_since(b.deadline).as_secs_f64() * 1000.0,
                calls = ?finished.calls,
                dropped,
                "far pass within its budget"
            );
        }
        Ok(FarPart {
            tiles,
            boxes,
            decision,
            scene,
            ran: has_crops && far_on,
            calls: finished.calls,
            dropped,
        })
    }

    /// A real-time frame's far pixels from the time each thread has left before the budget's
    /// deadline, at its measured cost: all of them, and the first call's share (this thread's,
    /// from now; the other's from when its frame pass is expected done). `None` before the cost
    /// is measured.
    fn budget_split(&self, b: &FarBudget, started: Instant, frame_pass_done: bool) -> Option<(i64, i64)> {
        if !(b.ms_per_mpx.is_finite() && b.ms_per_mpx > 0.0) {
            return None;
        }
        let now = Instant::now();
        let left_ms = |from: Instant| b.deadline.saturating_duration_since(from).as_secs_f64() * 1000.0;
        let other_free = if frame_pass_done {
            now
        } else {
            (started + std::time::Duration::from_secs_f64(b.frame_pass_ms.max(0.0) / 1000.0)).max(now)
        };
        let px = |ms: f64| (ms / b.ms_per_mpx * 1e6) as i64;
        let mine = left_ms(now);
        Some((px(mine + left_ms(other_free)), px(mine)))
    }

    /// [`Pipeline::pack_crops`] within a real-time frame's `split` (all pixels, the first
    /// call's): the crops in their rank order into the first call's room, then the other's, each
    /// crop into the first that still has room for it. The canvases' own pixels (gaps, stride)
    /// count, so a group's room for crops shrinks until its canvases fit.
    fn pack_budgeted(&self, w: i32, h: i32, feed: Feed, tiles: &mut Vec<Tile>, split: Option<(i64, i64)>) -> Option<Packed> {
        let (Some((all, first)), Feed::Canvases { budget_px }) = (split, feed) else {
            return self.pack_crops(w, h, feed, tiles);
        };
        let all_tiles = tiles.clone();
        let rest = (all - first).max(0);
        // Room for crops in each group: at most the plan's own pixel budget.
        let mut room = [first.min(budget_px), rest.min((budget_px - first).max(0))];
        let mut packed = None;
        for _ in 0..8 {
            *tiles = all_tiles.clone();
            let (p, group_px) = self.pack_groups(w, h, tiles, room);
            packed = p;
            let over: Vec<bool> = [first, rest].iter().zip(&group_px).map(|(cap, px)| px > cap).collect();
            if !over.contains(&true) {
                return packed;
            }
            for g in 0..2 {
                if over[g] {
                    let cap = [first, rest][g];
                    room[g] = (room[g] as f64 * cap as f64 / group_px[g].max(1) as f64 * 0.95) as i64;
                }
            }
        }
        packed
    }

    /// Packs `tiles` ranked into two groups with `room` crop pixels each (see
    /// [`Pipeline::pack_budgeted`]); the packing and each group's canvas pixels.
    fn pack_groups(&self, w: i32, h: i32, tiles: &mut Vec<Tile>, room: [i64; 2]) -> (Option<Packed>, Vec<i64>) {
        let (packed, group_px) = self.pack_split(w, h, tiles, room[0] + room[1], plan::Split::Ranked { first_px: room[0] });
        (Some(packed), group_px)
    }

    /// Cuts the crops out of the frame (or out of the super-resolved frame), magnifies them and
    /// lays them out as the far detector's calls: canvases sized to their content within the
    /// plan's pixel budget (crops over it are removed from `tiles`), or each crop on its own.
    fn prepare_crops(
        &self,
        left: &Mat,
        feed: Feed,
        sr_whole_frame: bool,
        tiles: &mut Vec<Tile>,
        timings: &mut StageTimings,
    ) -> Result<FarCalls, PipelineError> {
        let packed = self.pack_crops(left.cols(), left.rows(), feed, tiles);
        self.crop_calls(left, packed, sr_whole_frame, tiles, timings)
    }

    /// Where the crops of a `w`×`h` frame sit on canvases sized to their content within the
    /// plan's pixel budget (crops over it are removed from `tiles`): the canvas sizes and one
    /// placement per kept crop. `None` for a feed of each crop on its own.
    fn pack_crops(&self, w: i32, h: i32, feed: Feed, tiles: &mut Vec<Tile>) -> Option<Packed> {
        let Feed::Canvases { budget_px } = feed else {
            return None;
        };
        Some(self.pack_split(w, h, tiles, budget_px, plan::Split::Balanced).0)
    }

    /// `tiles` magnified, packed on canvases of the far detector's size within `budget_px`
    /// ([`plan::pack_to_content`]; crops left out are removed from `tiles`): the canvases and
    /// placements, and each group's canvas pixels.
    fn pack_split(&self, w: i32, h: i32, tiles: &mut Vec<Tile>, budget_px: i64, split: plan::Split) -> (Packed, Vec<i64>) {
        let (cw, ch) = self.far_canvas(w, h);
        let sizes: Vec<(i32, i32)> = tiles.iter().map(magnified_size).collect();
        // Two far calls can run at once (module `work`); a part below a quarter of the canvas is
        // not worth a call of its own.
        let min_part = i64::from(cw) * i64::from(ch) / 4;
        let packing = plan::pack_to_content(
            &sizes,
            cw,
            ch,
            self.far.stride(),
            self.cfg.pipeline.mosaic_gap_px,
            budget_px,
            FAR_CALLS_AT_ONCE,
            min_part,
            self.far.preprocess().resize == Resize::Native,
            split,
        );
        let mut kept = Vec::new();
        let mut placements = Vec::new();
        for (t, p) in tiles.iter().zip(&packing.placed) {
            if let Some(p) = p {
                kept.push(t.clone());
                placements.push(*p);
            }
        }
        *tiles = kept;
        ((packing.canvases, placements), packing.group_px)
    }

    /// The far detector's calls of `tiles`: each magnified, on the canvases of `packed`
    /// ([`Pipeline::pack_crops`]), or each on its own.
    fn crop_calls(
        &self,
        left: &Mat,
        packed: Option<Packed>,
        sr_whole_frame: bool,
        tiles: &[Tile],
        timings: &mut StageTimings,
    ) -> Result<FarCalls, PipelineError> {
        let t = Instant::now();
        let magnified = self.magnify_crops(left, tiles, sr_whole_frame)?;
        timings.sr = ms(t);
        let Some((canvases, placements)) = packed else {
            return Ok(FarCalls {
                images: magnified,
                placements: None,
            });
        };
        let pad = opencv::core::Scalar::all(self.far.preprocess().pad_value);
        let mut images = Vec::with_capacity(canvases.len());
        for (c, &(cw, ch)) in canvases.iter().enumerate() {
            let own: Vec<usize> = (0..tiles.len()).filter(|&i| placements[i].canvas == c).collect();
            if let [only] = own[..] {
                if (cw, ch) == (magnified[only].cols(), magnified[only].rows()) {
                    images.push(magnified[only].clone());
                    continue;
                }
            }
            let mut canvas = Mat::new_rows_cols_with_default(ch, cw, opencv::core::CV_8UC3, pad)?;
            for &i in &own {
                let p = placements[i];
                let mut roi = Mat::roi_mut(&mut canvas, opencv::core::Rect::new(p.x, p.y, p.width, p.height))?;
                magnified[i].copy_to(&mut roi)?;
            }
            images.push(canvas);
        }
        Ok(FarCalls {
            images,
            placements: Some(placements),
        })
    }

    /// The crops of `tiles`, each magnified by its scale through that scale's SR engine (×1: as
    /// cut). With `whole_frame`, the frame is super-resolved once and the crops cut out of it.
    fn magnify_crops(&self, left: &Mat, tiles: &[Tile], whole_frame: bool) -> Result<Vec<Mat>, PipelineError> {
        if whole_frame {
            let m = tiles.first().map_or(self.sr.scale(), |t| t.scale.max(1));
            let big = self.sr.upscale_by(std::slice::from_ref(left), m)?.pop().unwrap_or_default();
            let m = m as i32;
            return tiles
                .iter()
                .map(|t| {
                    let r = opencv::core::Rect::new(t.x * m, t.y * m, t.width * m, t.height * m)
                        & opencv::core::Rect::new(0, 0, big.cols(), big.rows());
                    crop(&big, r).map_err(PipelineError::from)
                })
                .collect();
        }
        let crops = tiles.iter().map(|t| crop(left, t.rect())).collect::<Result<Vec<Mat>, _>>()?;
        let mut out: Vec<Option<Mat>> = (0..crops.len()).map(|_| None).collect();
        let mut scales: Vec<u32> = tiles.iter().map(|t| t.scale.max(1)).collect();
        scales.sort_unstable();
        scales.dedup();
        for m in scales {
            let idx: Vec<usize> = (0..tiles.len()).filter(|&i| tiles[i].scale.max(1) == m).collect();
            let group: Vec<Mat> = idx.iter().map(|&i| crops[i].clone()).collect();
            let done = self.sr.upscale_by(&group, m)?;
            for (i, mat) in idx.into_iter().zip(done) {
                out[i] = Some(mat);
            }
        }
        Ok(out.into_iter().flatten().collect())
    }

    /// Depth for the frame: SGBM for stereo input, as given for RGB-D.
    pub fn depth(&self, frame: &Frame) -> Result<DepthMap, PipelineError> {
        Ok(match (&frame.input, self.stereo_run(frame)?) {
            (_, Some(out)) => out.depth,
            (FrameInput::Rgbd { depth, .. }, None) => DepthMap {
                metres: depth.metres.clone(),
            },
            (FrameInput::Stereo { .. }, None) => return Err(PipelineError::BranchPanicked),
        })
    }

    /// The stereo stage on a stereo frame (`None` for RGB-D): full-resolution SGBM only in the
    /// rows where a road user of the far field can appear.
    pub fn stereo_run(&self, frame: &Frame) -> Result<Option<crate::stages::stereo::StereoOutput>, PipelineError> {
        let FrameInput::Stereo { left, right } = &frame.input else {
            return Ok(None);
        };
        let from = self.far_start_m(&frame.calibration, left.cols(), left.rows());
        let band = self.tiling.road_band().rows(&frame.calibration, from, left.rows());
        Ok(Some(self.stereo.run(left, right, &frame.calibration, Some(band))?))
    }
}

/// A tile's size once magnified.
fn magnified_size(t: &Tile) -> (i32, i32) {
    let m = t.scale.max(1) as i32;
    (t.width * m, t.height * m)
}

/// Input pixels per frame pixel (vertically: heights are what the reliable height measures) at
/// which `det` is fed a `width`×`height` image.
fn fed_scale(det: &Detector, width: i32, height: i32) -> f32 {
    det.feed(width, height).transform.scale_y
}

/// SAHI's slice grid: slices of `sw`×`sh` stepping by `(1−overlap)·side`, the last slice of a row
/// or column shifted back to end at the border.
pub fn slice_rects(w: i32, h: i32, sw: i32, sh: i32, overlap: f32) -> Vec<opencv::core::Rect> {
    let (sw, sh) = (sw.min(w), sh.min(h));
    let step = |side: i32| ((side as f32 * (1.0 - overlap)).round() as i32).max(1);
    let starts = |len: i32, side: i32| {
        let mut v = Vec::new();
        let mut p = 0;
        loop {
            if p + side >= len {
                v.push((len - side).max(0));
                break;
            }
            v.push(p);
            p += step(side);
        }
        v.dedup();
        v
    };
    let mut out = Vec::new();
    for y in starts(h, sh) {
        for x in starts(w, sw) {
            out.push(opencv::core::Rect::new(x, y, sw, sh));
        }
    }
    out
}

/// The mode an adaptive frame reports: that of its gate's policy.
fn adaptive_mode(params: &DecisionParams) -> Mode {
    match params.policy {
        crate::stages::decision::Policy::Paper => Mode::AdaptivePaper,
        crate::stages::decision::Policy::Yield => Mode::Adaptive,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn modes_parse() {
        for m in Mode::ALL {
            assert_eq!(m.as_str().parse::<Mode>().unwrap(), m);
        }
        assert!("magic".parse::<Mode>().unwrap_err().contains("unknown mode"));
    }

    #[test]
    fn slices_cover_the_frame() {
        let r = slice_rects(1242, 375, 512, 512, 0.2);
        // Height 375 < 512: one row of 375-tall slices; width: 0, 410, 730 (last shifted back).
        assert_eq!(r.len(), 3);
        assert_eq!(r.last().unwrap().x + r.last().unwrap().width, 1242);
        let r = slice_rects(1242, 375, 256, 256, 0.2);
        assert!(r.iter().all(|r| r.x + r.width <= 1242 && r.y + r.height <= 375));
        assert_eq!(r.iter().map(|r| r.y).max().unwrap() + 256, 375);
    }
}
