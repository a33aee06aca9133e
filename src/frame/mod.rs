//! Typed inputs and outputs of the pipeline: frames, calibration, depth maps, detections, tiles
//! and the distance bins every report and metric uses.
//!
//! Below them, shared by every stage without the stages using each other:
//! - [`boxes`] — boxes, scored boxes, NMS and the coordinate transforms that carry boxes from a
//!   model's input back to the left image;
//! - [`region`] — operations on image regions: crops, the far-field mask, the road-user band.

pub mod boxes;
pub mod camera;
pub mod region;

pub use boxes::{BBox, Scored, Transform};

use opencv::core::{Mat, MatTraitConst, Size, CV_32F, CV_8UC3};
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

/// Pinhole calibration of the rectified left camera plus the stereo baseline, and where the
/// right camera's principal point lies: depth is `Z = fx·b / (d + Δcx)` with `d` the disparity
/// measured between the images and `Δcx = cx_right − cx` (0 for pairs rectified to zero
/// disparity at infinity, as KITTI's; Middlebury's `doffs`; OpenCV's `stereoRectify` without
/// `CALIB_ZERO_DISPARITY`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// Focal length in pixels along x.
    pub fx: f64,
    /// Focal length in pixels along y.
    pub fy: f64,
    /// Principal point x in pixels.
    pub cx: f64,
    /// Principal point y in pixels.
    pub cy: f64,
    /// Stereo baseline in metres (distance between the two camera centres).
    pub baseline_m: f64,
    /// The rectified right camera's principal point x in pixels; `None` = `cx` (`Δcx = 0`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cx_right: Option<f64>,
}

/// Why a frame was refused before any work was done. Every variant names the offending field.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ValidationError {
    #[error("{field}: image is empty (0x0)")]
    Empty { field: &'static str },
    #[error("{field}: {width}x{height} exceeds the size limit {limit}x{limit}")]
    TooLarge {
        field: &'static str,
        width: i32,
        height: i32,
        limit: i32,
    },
    #[error("{field}: {width}x{height} is below the minimum {min}x{min}")]
    TooSmall {
        field: &'static str,
        width: i32,
        height: i32,
        min: i32,
    },
    #[error("right: size {rw}x{rh} differs from left {lw}x{lh}")]
    SizeMismatch { lw: i32, lh: i32, rw: i32, rh: i32 },
    #[error("depth: size {dw}x{dh} differs from left {lw}x{lh}")]
    DepthSizeMismatch { lw: i32, lh: i32, dw: i32, dh: i32 },
    #[error("calibration.{field}: must be finite{} (got {value})", if *field == "cx_right" { "" } else { " and > 0" })]
    Calibration { field: &'static str, value: f64 },
    #[error("calibration.{field}: {value} lies outside the image (0..{limit})")]
    PrincipalPoint { field: &'static str, value: f64, limit: i32 },
    #[error("calibration.{field}: {value:e} is not a plausible value (at most {max:e})")]
    Implausible { field: &'static str, value: f64, max: f64 },
    #[error("calibration.cx_right: {value} is not within the image width {width} of cx = {cx}")]
    RightPrincipalPoint { value: f64, cx: f64, width: i32 },
}

/// Largest accepted focal length, pixels (a 4096-px-wide image with a 0.4° field of view).
pub const MAX_FOCAL_PX: f64 = 1e6;
/// Largest accepted stereo baseline, metres.
pub const MAX_BASELINE_M: f64 = 100.0;

impl Calibration {
    /// Checks that every value is finite, positive and plausible (no image size needed).
    pub fn validate_values(&self) -> Result<(), ValidationError> {
        for (field, value) in [
            ("fx", self.fx),
            ("fy", self.fy),
            ("cx", self.cx),
            ("cy", self.cy),
            ("baseline_m", self.baseline_m),
        ] {
            if !value.is_finite() || value <= 0.0 {
                return Err(ValidationError::Calibration { field, value });
            }
        }
        // Absurd values would overflow f·b (computed in f32) into infinite depths.
        for (field, value, max) in [
            ("fx", self.fx, MAX_FOCAL_PX),
            ("fy", self.fy, MAX_FOCAL_PX),
            ("baseline_m", self.baseline_m, MAX_BASELINE_M),
        ] {
            if value > max {
                return Err(ValidationError::Implausible { field, value, max });
            }
        }
        if let Some(value) = self.cx_right.filter(|v| !v.is_finite()) {
            return Err(ValidationError::Calibration { field: "cx_right", value });
        }
        Ok(())
    }

    /// Checks that every value is finite and positive, and that the principal point lies inside
    /// an image of `width`×`height`.
    pub fn validate(&self, width: i32, height: i32) -> Result<(), ValidationError> {
        self.validate_values()?;
        if self.cx >= f64::from(width) {
            return Err(ValidationError::PrincipalPoint {
                field: "cx",
                value: self.cx,
                limit: width,
            });
        }
        if self.cy >= f64::from(height) {
            return Err(ValidationError::PrincipalPoint {
                field: "cy",
                value: self.cy,
                limit: height,
            });
        }
        if let Some(cx_right) = self.cx_right {
            // The right principal point may lie off the image, but not by more than its width
            // (a larger offset leaves no disparity SGBM could search).
            if !cx_right.is_finite() || (cx_right - self.cx).abs() >= f64::from(width) {
                return Err(ValidationError::RightPrincipalPoint {
                    value: cx_right,
                    cx: self.cx,
                    width,
                });
            }
        }
        Ok(())
    }

    /// `f·b`, the numerator of `D = f·b / (d + Δcx)`, in pixel·metres.
    pub fn focal_baseline(&self) -> f64 {
        self.fx * self.baseline_m
    }

    /// `Δcx = cx_right − cx`, pixels: what a disparity measured between the images lacks of the
    /// zero-offset disparity `f·b / Z` (0 when the right principal point is not given).
    pub fn disparity_offset_px(&self) -> f64 {
        self.cx_right.map_or(0.0, |r| r - self.cx)
    }

    /// The right principal point as a calibration keeps it: `None` where it equals the left's
    /// (zero disparity at infinity), so that a client that shifts or crops the images and moves
    /// `cx` alone still has a consistent pair.
    pub fn right_cx(cx: f64, cx_right: f64) -> Option<f64> {
        ((cx_right - cx).abs() > 1e-9).then_some(cx_right)
    }

    /// The calibration of the same cameras with both images scaled by `s` (principal points and
    /// focal lengths scaled, the baseline kept).
    pub fn scaled(&self, s: f64) -> Calibration {
        Calibration {
            fx: self.fx * s,
            fy: self.fy * s,
            cx: self.cx * s,
            cy: self.cy * s,
            baseline_m: self.baseline_m,
            cx_right: self.cx_right.map(|c| c * s),
        }
    }
}

/// A dense depth map in metres, the left image's size; `0` means unknown.
#[derive(Debug)]
pub struct DepthMap {
    /// `CV_32F` single channel, metres.
    pub metres: Mat,
}

impl DepthMap {
    pub fn width(&self) -> i32 {
        self.metres.cols()
    }
    pub fn height(&self) -> i32 {
        self.metres.rows()
    }
    /// Share of pixels with a known depth.
    pub fn valid_share(&self) -> f64 {
        let total = (self.width() * self.height()).max(1) as f64;
        let valid = opencv::core::count_non_zero(&self.metres).unwrap_or(0) as f64;
        valid / total
    }
    /// Depth at (x, y), or `None` when unknown or out of bounds.
    pub fn at(&self, x: i32, y: i32) -> Option<f32> {
        if x < 0 || y < 0 || x >= self.width() || y >= self.height() {
            return None;
        }
        match self.metres.at_2d::<f32>(y, x) {
            Ok(&d) if d > 0.0 && d.is_finite() => Some(d),
            _ => None,
        }
    }
    /// A map of zeros (all unknown).
    pub fn unknown(width: i32, height: i32) -> opencv::Result<Self> {
        let metres = Mat::zeros(height, width, CV_32F)?.to_mat()?;
        Ok(Self { metres })
    }
}

/// What the pipeline receives: either a rectified stereo pair, or an image with depth already
/// known (RGB-D: on-board depth, lidar, an upstream stereo engine).
#[derive(Debug)]
pub enum FrameInput {
    Stereo { left: Mat, right: Mat },
    Rgbd { left: Mat, depth: DepthMap },
}

/// One frame to process: the input, its calibration, and identifiers for logs and metrics.
#[derive(Debug)]
pub struct Frame {
    pub frame_id: String,
    pub camera_id: String,
    pub input: FrameInput,
    pub calibration: Calibration,
}

impl Frame {
    /// The left (reference) image, 8-bit BGR.
    pub fn left(&self) -> &Mat {
        match &self.input {
            FrameInput::Stereo { left, .. } | FrameInput::Rgbd { left, .. } => left,
        }
    }

    /// Validates sizes and calibration before any work; `max_dim` is the width/height limit.
    pub fn validate(&self, max_dim: i32) -> Result<(), ValidationError> {
        let left = self.left();
        check_dims("left", left, max_dim)?;
        match &self.input {
            FrameInput::Stereo { right, .. } => {
                check_dims("right", right, max_dim)?;
                if right.size().ok() != left.size().ok() {
                    return Err(ValidationError::SizeMismatch {
                        lw: left.cols(),
                        lh: left.rows(),
                        rw: right.cols(),
                        rh: right.rows(),
                    });
                }
            }
            FrameInput::Rgbd { depth, .. } => {
                if depth.width() != left.cols() || depth.height() != left.rows() {
                    return Err(ValidationError::DepthSizeMismatch {
                        lw: left.cols(),
                        lh: left.rows(),
                        dw: depth.width(),
                        dh: depth.height(),
                    });
                }
            }
        }
        self.calibration.validate(left.cols(), left.rows())
    }
}

/// The `[limits]` section: bounds on every accepted frame.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LimitsConfig {
    /// Largest accepted image width or height, pixels.
    pub max_dim: i32,
}

impl Default for LimitsConfig {
    fn default() -> Self {
        Self { max_dim: 4096 }
    }
}

/// The smallest image the pipeline accepts (SGBM's block and the median filter need room).
pub const MIN_DIM: i32 = 16;

fn check_dims(field: &'static str, m: &Mat, max_dim: i32) -> Result<(), ValidationError> {
    let (w, h) = (m.cols(), m.rows());
    if w == 0 || h == 0 {
        return Err(ValidationError::Empty { field });
    }
    if w > max_dim || h > max_dim {
        return Err(ValidationError::TooLarge {
            field,
            width: w,
            height: h,
            limit: max_dim,
        });
    }
    if w < MIN_DIM || h < MIN_DIM {
        return Err(ValidationError::TooSmall {
            field,
            width: w,
            height: h,
            min: MIN_DIM,
        });
    }
    Ok(())
}

/// Lower edges of the distance bins, metres.
pub const BIN_EDGES: [f32; 4] = [0.0, 30.0, 50.0, 100.0];
/// Bin labels.
pub const BIN_NAMES: [&str; 4] = ["0-30", "30-50", "50-100", "100+"];

/// Index of the distance bin holding `d` metres.
pub fn bin_of(d: f32) -> usize {
    BIN_EDGES.iter().rposition(|&e| d >= e).unwrap_or(0)
}

/// Which detector produced a detection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Branch {
    /// Small detector on the full frame.
    Near,
    /// Large detector on the full frame, slices or SR tiles.
    Far,
}

impl Branch {
    pub fn as_str(&self) -> &'static str {
        match self {
            Branch::Near => "near",
            Branch::Far => "far",
        }
    }
}

/// One detected object in left-image pixels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    #[serde(rename = "box")]
    pub bbox: BBox,
    pub score: f32,
    pub class_id: u32,
    #[serde(rename = "class")]
    pub class_name: String,
    /// Robust median of the depth inside the box; `None` when no depth is known there.
    pub distance_m: Option<f32>,
    pub branch: Branch,
    /// The track it belongs to, on a stream or a sequence (`stages::track`); `None` on a lone frame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub track: Option<TrackState>,
}

/// A detection's track: its id and what the track knows of the object over time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackState {
    /// Unique within the stream (camera) that gave it; never given twice there.
    pub id: u64,
    /// Frames since the track began, this one included (1 = a new track).
    pub age: u32,
    /// Frames it was detected in, this one included.
    pub hits: u32,
    /// The filtered distance, metres (`None` while no distance was measured).
    pub distance_m: Option<f32>,
    /// How fast the distance shrinks, m/s (negative: moving away); from the second distance on.
    pub closing_speed_mps: Option<f32>,
    /// Distance ÷ closing speed, seconds; `None` when not closing (`track.min_closing_speed_mps`).
    pub time_to_contact_s: Option<f32>,
    /// The filtered box's velocity, pixels per second: centre x, centre y, width, height. A
    /// client forecasts the box to a later time `t` as box + velocity · (t − the frame's time).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub velocity_px_s: Option<[f32; 4]>,
}

/// A region of the left image sent through super-resolution, with how it maps back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tile {
    /// Region in left-image pixels (integers).
    pub x: i32,
    pub y: i32,
    pub width: i32,
    pub height: i32,
    /// SR scale applied (1 = none).
    pub scale: u32,
    /// Median far-field depth inside the region (dynamic tiles), metres.
    pub depth_m: Option<f32>,
}

impl Tile {
    pub fn bbox(&self) -> BBox {
        BBox::new(
            self.x as f32,
            self.y as f32,
            (self.x + self.width) as f32,
            (self.y + self.height) as f32,
        )
    }
    pub fn rect(&self) -> opencv::core::Rect {
        opencv::core::Rect::new(self.x, self.y, self.width, self.height)
    }
    pub fn area(&self) -> i64 {
        i64::from(self.width) * i64::from(self.height)
    }
}

/// Makes an empty 8-bit BGR image (used by tests and drawing).
pub fn bgr_image(width: i32, height: i32) -> opencv::Result<Mat> {
    Mat::new_size_with_default(Size::new(width, height), CV_8UC3, opencv::core::Scalar::all(0.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn calibration_errors_name_the_field() {
        let mut c = Calibration {
            fx: 700.0,
            fy: 700.0,
            cx: 600.0,
            cy: 180.0,
            baseline_m: 0.54,
            cx_right: None,
        };
        assert!(c.validate(1242, 375).is_ok());
        c.baseline_m = f64::NAN;
        assert!(c.validate(1242, 375).unwrap_err().to_string().contains("baseline_m"));
        c.baseline_m = 0.5;
        c.fx = -1.0;
        assert!(c.validate(1242, 375).unwrap_err().to_string().contains("fx"));
        c.fx = 700.0;
        c.cx = 5000.0;
        assert!(c.validate(1242, 375).unwrap_err().to_string().contains("cx"));
        c.cx = 600.0;
        for bad in [f64::NAN, f64::INFINITY, 600.0 + 1242.0, 600.0 - 1300.0] {
            c.cx_right = Some(bad);
            assert!(
                c.validate(1242, 375).unwrap_err().to_string().starts_with("calibration.cx_right"),
                "{bad}"
            );
        }
        c.cx_right = Some(632.5);
        assert!(c.validate(1242, 375).is_ok());
        assert!((c.disparity_offset_px() - 32.5).abs() < 1e-12);
        assert_eq!(c.scaled(0.5).cx_right, Some(316.25));
        assert_eq!(c.scaled(0.5).baseline_m, c.baseline_m);
    }
}
