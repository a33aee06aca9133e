//! The pipeline: composes the stages for one frame in a chosen [`Mode`].
//!
//! ```text
//!            ┌──────────────── near branch: small detector on the full frame ───────────────┐
//! frame ──┬──┤                                                                              ├── fusion ── detections
//!         │  └─ stereo (SGBM → depth) ─ tiling (far field) ─ SR ×4 ─ large detector on tiles ┘     (+ distances)
//!         └─ validation first; every stage timed
//! ```
//! The near branch runs on its own thread while the far branch (stereo → tiling → SR → far
//! detector) runs on the caller's.

use std::str::FromStr;
use std::time::Instant;

use opencv::core::{Mat, MatTraitConst};
use serde::{Deserialize, Serialize};

use crate::frame::region::crop;
use crate::frame::LimitsConfig;
use crate::frame::Scored;
use crate::frame::{Branch, DepthMap, Detection, Frame, FrameInput, Tile, ValidationError};
use crate::inference::RuntimeConfig;
use crate::stages::decision::{self, Decision, DecisionParams};
use crate::stages::detect::{DetectConfig, DetectError, Detector};
use crate::stages::fusion::{self, BranchBox, Fusion, FusionConfig, FusionError};
use crate::stages::scene::{self, SceneScores};
use crate::stages::sr::{SrConfig, SrError, SuperResolution};
use crate::stages::stereo::{Stereo, StereoConfig, StereoError};
use crate::stages::tiling::{self, Tiling, TilingConfig, TilingError};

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
    /// SR on depth-guided far-field tiles, the large detector on each; plus the near branch.
    #[serde(rename = "dynamic")]
    Dynamic,
    /// `dynamic`, gated per frame by the adaptive decision (scene scores vs the learned threshold).
    #[serde(rename = "adaptive")]
    Adaptive,
}

impl Mode {
    pub const ALL: [Mode; 7] = [
        Mode::Baseline,
        Mode::Near,
        Mode::Sahi,
        Mode::FullSr,
        Mode::Static,
        Mode::Dynamic,
        Mode::Adaptive,
    ];

    pub fn as_str(&self) -> &'static str {
        match self {
            Mode::Baseline => "baseline",
            Mode::Near => "near",
            Mode::Sahi => "sahi",
            Mode::FullSr => "full-sr",
            Mode::Static => "static",
            Mode::Dynamic => "dynamic",
            Mode::Adaptive => "adaptive",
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
            .ok_or_else(|| format!("unknown mode {s:?} (baseline, near, sahi, full-sr, static, dynamic, adaptive)"))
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
    /// Default mode: baseline, near, sahi, full-sr, static, dynamic or adaptive.
    pub mode: String,
    /// Pack the SR tiles into detector-sized mosaics (one far-detector call per canvas instead of
    /// one per tile).
    pub far_mosaic: bool,
    /// Padding between tiles in a mosaic, pixels.
    pub mosaic_gap_px: i32,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            mode: "adaptive".into(),
            far_mosaic: true,
            mosaic_gap_px: 16,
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
    #[error("pipeline: opencv: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error(transparent)]
    Scene(#[from] crate::stages::scene::SceneError),
    #[error("pipeline: the near branch stopped unexpectedly")]
    BranchPanicked,
}

/// Milliseconds spent per stage on one frame. `near` and `far` overlap in time.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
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

impl Pipeline {
    /// Validates the configuration and loads every model (with a warm-up run each).
    pub fn new(settings: impl Into<PipelineSettings>) -> Result<Self, PipelineError> {
        let cfg = &settings.into();
        let dir = cfg.models_dir.as_str();
        let stereo = Stereo::new(&cfg.stereo)?;
        let tiling = Tiling::new(&cfg.tiling)?;
        let sr = SuperResolution::new(&cfg.sr, &cfg.runtime, dir)?;
        let near = Detector::new("detect.near", &cfg.detect.near, &cfg.runtime, dir)?;
        // The far detector runs after the near branch has finished in most frames: let it use
        // more threads.
        let mut far_cfg = cfg.detect.far.clone();
        if far_cfg.intra_threads == 0 {
            far_cfg.intra_threads = cfg.runtime.far_intra_threads.max(1);
        }
        let far = Detector::new("detect.far", &far_cfg, &cfg.runtime, dir)?;
        let fusion = Fusion::new(&cfg.fusion)?;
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
        let sahi_fusion = Fusion::new(&fusion::FusionConfig {
            merge: s.merge.clone(),
            match_metric: s.match_metric.clone(),
            match_threshold: s.match_threshold,
            depth_consistency: false,
            ..cfg.fusion.clone()
        })?;
        Ok(Self {
            cfg: cfg.clone(),
            stereo,
            tiling,
            sr,
            near,
            far,
            fusion,
            sahi_fusion,
        })
    }

    pub fn config(&self) -> &PipelineSettings {
        &self.cfg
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
        if mode == Mode::Adaptive {
            return self.run_adaptive(frame, &self.cfg.initial_decision, &[]);
        }
        self.run_mode(frame, mode)
    }

    /// Adaptive mode: near branch and depth at once, then the scene scores and the decision; SR
    /// on depth-guided tiles only when the decision says so. `recent` are the camera's last
    /// decisions (for `Sh`).
    pub fn run_adaptive(&self, frame: &Frame, params: &DecisionParams, recent: &[bool]) -> Result<FrameResult, PipelineError> {
        let t0 = Instant::now();
        frame.validate(self.cfg.limits.max_dim)?;
        let left = frame.left();
        let mut timings = StageTimings::default();
        let (near, depth) = std::thread::scope(|s| {
            let h = s.spawn(|| {
                let t = Instant::now();
                (self.near.detect(left), ms(t))
            });
            let t = Instant::now();
            let depth = self.depth(frame);
            timings.stereo = ms(t);
            (h.join().map_err(|_| PipelineError::BranchPanicked), depth)
        });
        let (near, near_ms) = near?;
        let near = near?;
        let depth = depth?;
        timings.near = near_ms;

        let t = Instant::now();
        let near_dets: Vec<Detection> = near
            .iter()
            .map(|b| Detection {
                bbox: b.bbox,
                score: b.score,
                class_id: b.class_id,
                class_name: self.near.class_name(b.class_id),
                distance_m: None,
                branch: Branch::Near,
            })
            .collect();
        let stereo_input = matches!(frame.input, FrameInput::Stereo { .. });
        let scores =
            scene::characterise(left, &frame.calibration, &depth, stereo_input, &near_dets, recent).map_err(PipelineError::Scene)?;
        let (top, bottom) = self.tiling.road_band().rows(&frame.calibration, params.far_m, left.rows());
        let far_share = decision::far_share(&depth, params.far_m, top, bottom);
        let dec = decision::decide(&scores, far_share, params);
        let decide_ms = ms(t);

        let mut boxes: Vec<BranchBox> = near
            .into_iter()
            .map(|b| BranchBox {
                class_name: self.near.class_name(b.class_id),
                scored: b,
                branch: Branch::Near,
            })
            .collect();
        let mut tiles = Vec::new();
        if dec.sr_on {
            let t_far = Instant::now();
            let t = Instant::now();
            tiles = self
                .tiling
                .dynamic_tiles(&depth, &frame.calibration, params.far_m, params.max_tiles)?;
            timings.tiling = ms(t) + decide_ms;
            let far = self.super_resolve_and_detect(left, &mut tiles, &mut timings)?;
            timings.far = ms(t_far);
            boxes.extend(far.into_iter().map(|b| BranchBox {
                class_name: self.far.class_name(b.class_id),
                scored: b,
                branch: Branch::Far,
            }));
        } else {
            timings.tiling = decide_ms;
        }
        let t = Instant::now();
        let detections = self.fusion.fuse(boxes, Some(&depth), &frame.calibration);
        timings.fusion = ms(t);
        timings.total = ms(t0);
        let sr_pixels = tiles.iter().map(Tile::area).sum();
        Ok(FrameResult {
            frame_id: frame.frame_id.clone(),
            mode: Mode::Adaptive,
            detections,
            tiles,
            timings,
            sr_pixels,
            depth: Some(depth),
            decision: Some(dec),
            scene: Some(scores),
        })
    }

    fn run_mode(&self, frame: &Frame, mode: Mode) -> Result<FrameResult, PipelineError> {
        let t0 = Instant::now();
        frame.validate(self.cfg.limits.max_dim)?;
        let left = frame.left();
        let mut timings = StageTimings::default();

        // The "near" side of the frame: the small detector for SR modes and `near`, the large
        // detector for `baseline` and `sahi` (their only branch).
        let (side_detector, side_branch) = match mode {
            Mode::Baseline | Mode::Sahi => (&self.far, Branch::Far),
            _ => (&self.near, Branch::Near),
        };
        let (side, far_side) = std::thread::scope(|s| {
            let handle = s.spawn(|| {
                let t = Instant::now();
                let r = match mode {
                    Mode::Sahi => self.sahi_boxes(left),
                    _ => side_detector.detect(left).map_err(PipelineError::from),
                };
                (r, ms(t))
            });
            let far_side = self.far_branch(frame, mode, &mut timings);
            let side = handle.join().map_err(|_| PipelineError::BranchPanicked);
            (side, far_side)
        });
        let (side_boxes, side_ms) = side?;
        let side_boxes = side_boxes?;
        let (depth, tiles, far_boxes, far_ms) = far_side?;
        match mode {
            Mode::Baseline | Mode::Sahi => timings.far = side_ms,
            _ => {
                timings.near = side_ms;
                timings.far = far_ms;
            }
        }

        let t = Instant::now();
        let mut boxes: Vec<BranchBox> = side_boxes
            .into_iter()
            .map(|b| BranchBox {
                class_name: side_detector.class_name(b.class_id),
                scored: b,
                branch: side_branch,
            })
            .collect();
        boxes.extend(far_boxes.into_iter().map(|b| BranchBox {
            class_name: self.far.class_name(b.class_id),
            scored: b,
            branch: Branch::Far,
        }));
        let fusion = if mode == Mode::Sahi { &self.sahi_fusion } else { &self.fusion };
        let detections = fusion.fuse(boxes, Some(&depth), &frame.calibration);
        timings.fusion = ms(t);
        timings.total = ms(t0);
        let sr_pixels = match mode {
            Mode::FullSr => i64::from(left.cols()) * i64::from(left.rows()),
            _ => tiles.iter().map(Tile::area).sum(),
        };
        Ok(FrameResult {
            frame_id: frame.frame_id.clone(),
            mode,
            detections,
            tiles,
            timings,
            sr_pixels,
            depth: Some(depth),
            decision: None,
            scene: None,
        })
    }

    /// Depth for the frame: SGBM for stereo input, as given for RGB-D.
    pub fn depth(&self, frame: &Frame) -> Result<DepthMap, PipelineError> {
        Ok(match &frame.input {
            FrameInput::Stereo { left, right } => {
                // Full-resolution SGBM only in the rows where a road user beyond far_m can appear.
                let band = self.tiling.road_band().rows(&frame.calibration, self.cfg.stereo.far_m, left.rows());
                self.stereo.run(left, right, &frame.calibration, Some(band))?.depth
            }
            FrameInput::Rgbd { depth, .. } => DepthMap {
                metres: depth.metres.clone(),
            },
        })
    }

    /// Stereo → tiling → SR → far detector; returns the depth, the tiles and far boxes in frame pixels.
    #[allow(clippy::type_complexity)]
    fn far_branch(
        &self,
        frame: &Frame,
        mode: Mode,
        timings: &mut StageTimings,
    ) -> Result<(DepthMap, Vec<Tile>, Vec<Scored>, f64), PipelineError> {
        let t = Instant::now();
        let depth = self.depth(frame)?;
        timings.stereo = ms(t);
        let left = frame.left();
        let t_far = Instant::now();
        let scale = self.sr.scale();
        let (tiles, boxes) = match mode {
            Mode::Baseline | Mode::Near | Mode::Sahi | Mode::Adaptive => (Vec::new(), Vec::new()),
            Mode::Static | Mode::Dynamic => {
                let t = Instant::now();
                let mut tiles = if mode == Mode::Static {
                    self.tiling.static_tiles(left.cols(), left.rows())
                } else {
                    self.tiling.dynamic_tiles(&depth, &frame.calibration, self.cfg.stereo.far_m, 0)?
                };
                timings.tiling = ms(t);
                let boxes = self.super_resolve_and_detect(left, &mut tiles, timings)?;
                (tiles, boxes)
            }
            Mode::FullSr => {
                let t = Instant::now();
                let big = self.sr.upscale(std::slice::from_ref(left))?.pop().unwrap_or_default();
                timings.sr = ms(t);
                let grid = tiling::grid(big.cols(), big.rows(), self.cfg.tiling.static_cols, self.cfg.tiling.static_rows);
                let crops = grid.iter().map(|tl| crop(&big, tl.rect())).collect::<Result<Vec<Mat>, _>>()?;
                let dets = self.far.detect_many(&crops)?;
                let s = scale as f32;
                let boxes = grid
                    .iter()
                    .zip(dets)
                    .flat_map(|(tl, ds)| {
                        ds.into_iter().map(move |d| {
                            let b = d.bbox;
                            let bbox = crate::frame::BBox::new(
                                (b.x1 + tl.x as f32) / s,
                                (b.y1 + tl.y as f32) / s,
                                (b.x2 + tl.x as f32) / s,
                                (b.y2 + tl.y as f32) / s,
                            );
                            Scored { bbox, ..d }
                        })
                    })
                    .collect();
                let tile = Tile {
                    x: 0,
                    y: 0,
                    width: left.cols(),
                    height: left.rows(),
                    scale,
                    depth_m: None,
                };
                (vec![tile], boxes)
            }
        };
        let far_ms = if matches!(mode, Mode::Baseline | Mode::Near | Mode::Sahi) {
            0.0
        } else {
            ms(t_far)
        };
        Ok((depth, tiles, boxes, far_ms))
    }

    /// Crops the tiles, super-resolves them (timed as `sr`, the tiles' scale set) and runs the far
    /// detector on them; boxes in frame pixels.
    fn super_resolve_and_detect(&self, left: &Mat, tiles: &mut [Tile], timings: &mut StageTimings) -> Result<Vec<Scored>, PipelineError> {
        let crops = tiles.iter().map(|tl| crop(left, tl.rect())).collect::<Result<Vec<Mat>, _>>()?;
        let t = Instant::now();
        let upscaled = self.sr.upscale(&crops)?;
        timings.sr = ms(t);
        let scale = self.sr.scale();
        for tl in tiles.iter_mut() {
            tl.scale = scale;
        }
        self.detect_tiles(tiles, &upscaled, scale as f32)
    }

    /// The far detector on SR tiles; boxes mapped back to frame pixels.
    fn detect_tiles(&self, tiles: &[Tile], upscaled: &[Mat], scale: f32) -> Result<Vec<Scored>, PipelineError> {
        let dets = if self.cfg.pipeline.far_mosaic {
            self.far.detect_mosaic(upscaled, self.cfg.pipeline.mosaic_gap_px.max(0))?
        } else {
            self.far.detect_many(upscaled)?
        };
        let mut out = Vec::new();
        for (tl, ds) in tiles.iter().zip(dets) {
            let t = crate::frame::Transform {
                scale_x: scale,
                scale_y: scale,
                pad_x: 0.0,
                pad_y: 0.0,
                offset_x: tl.x as f32,
                offset_y: tl.y as f32,
            };
            out.extend(ds.into_iter().map(|d| Scored {
                bbox: t.to_source(&d.bbox),
                ..d
            }));
        }
        Ok(out)
    }

    /// SAHI: the far detector on the full frame (optional) and on overlapping slices.
    fn sahi_boxes(&self, left: &Mat) -> Result<Vec<Scored>, PipelineError> {
        let s = &self.cfg.sahi;
        let rects = slice_rects(left.cols(), left.rows(), s.slice_width, s.slice_height, s.overlap);
        let crops = rects.iter().map(|r| crop(left, *r)).collect::<Result<Vec<Mat>, _>>()?;
        let mut out = Vec::new();
        for (r, ds) in rects.iter().zip(self.far.detect_many(&crops)?) {
            out.extend(ds.into_iter().map(|d| {
                let b = d.bbox;
                let (x, y) = (r.x as f32, r.y as f32);
                Scored {
                    bbox: crate::frame::BBox::new(b.x1 + x, b.y1 + y, b.x2 + x, b.y2 + y),
                    ..d
                }
            }));
        }
        if s.full_frame {
            out.extend(self.far.detect(left)?);
        }
        Ok(out)
    }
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
