//! Typed inputs and outputs of the pipeline: frames, calibration, depth maps, boxes, tiles and
//! the coordinate transforms that carry boxes from a model's input back to the left image.

use opencv::core::{Mat, MatTraitConst, Size, CV_32F, CV_8UC3};
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

/// Pinhole calibration of the rectified left camera plus the stereo baseline.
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
    #[error("calibration.{field}: must be finite and > 0 (got {value})")]
    Calibration { field: &'static str, value: f64 },
    #[error("calibration.{field}: {value} lies outside the image (0..{limit})")]
    PrincipalPoint { field: &'static str, value: f64, limit: i32 },
    #[error("calibration.{field}: {value:e} is not a plausible value (at most {max:e})")]
    Implausible { field: &'static str, value: f64, max: f64 },
}

/// Largest accepted focal length, pixels (a 4096-px-wide image with a 0.4° field of view).
pub const MAX_FOCAL_PX: f64 = 1e6;
/// Largest accepted stereo baseline, metres.
pub const MAX_BASELINE_M: f64 = 100.0;

impl Calibration {
    /// Checks that every value is finite and positive, and that the principal point lies inside
    /// an image of `width`×`height`.
    pub fn validate(&self, width: i32, height: i32) -> Result<(), ValidationError> {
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
        Ok(())
    }

    /// `f·b`, the numerator of `D = f·b / disparity`, in pixel·metres.
    pub fn focal_baseline(&self) -> f64 {
        self.fx * self.baseline_m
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

/// An axis-aligned box in pixels, `x1 < x2`, `y1 < y2`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BBox {
    pub x1: f32,
    pub y1: f32,
    pub x2: f32,
    pub y2: f32,
}

impl BBox {
    pub fn new(x1: f32, y1: f32, x2: f32, y2: f32) -> Self {
        Self { x1, y1, x2, y2 }
    }
    pub fn width(&self) -> f32 {
        (self.x2 - self.x1).max(0.0)
    }
    pub fn height(&self) -> f32 {
        (self.y2 - self.y1).max(0.0)
    }
    pub fn area(&self) -> f32 {
        self.width() * self.height()
    }
    pub fn intersection(&self, o: &BBox) -> f32 {
        let w = (self.x2.min(o.x2) - self.x1.max(o.x1)).max(0.0);
        let h = (self.y2.min(o.y2) - self.y1.max(o.y1)).max(0.0);
        w * h
    }
    /// Intersection over union.
    pub fn iou(&self, o: &BBox) -> f32 {
        let inter = self.intersection(o);
        let union = self.area() + o.area() - inter;
        if union <= 0.0 {
            0.0
        } else {
            inter / union
        }
    }
    /// Intersection over the smaller box (SAHI's IOS).
    pub fn ios(&self, o: &BBox) -> f32 {
        let smaller = self.area().min(o.area());
        if smaller <= 0.0 {
            0.0
        } else {
            self.intersection(o) / smaller
        }
    }
    /// The smallest box holding both.
    pub fn union_box(&self, o: &BBox) -> BBox {
        BBox::new(self.x1.min(o.x1), self.y1.min(o.y1), self.x2.max(o.x2), self.y2.max(o.y2))
    }
    /// Clamped to `0..w`, `0..h`.
    pub fn clamp(&self, w: f32, h: f32) -> BBox {
        BBox::new(
            self.x1.clamp(0.0, w),
            self.y1.clamp(0.0, h),
            self.x2.clamp(0.0, w),
            self.y2.clamp(0.0, h),
        )
    }
    pub fn to_array(self) -> [f32; 4] {
        [self.x1, self.y1, self.x2, self.y2]
    }
}

/// An affine map `src = dst · 1/scale − pad + offset` per axis: how a point in some derived image
/// (a letterboxed model input, an SR tile) maps back to the left image.
///
/// The pre-process that made the derived image returns this; the post-process applies it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Transform {
    /// Derived pixels per source pixel, x.
    pub scale_x: f32,
    /// Derived pixels per source pixel, y.
    pub scale_y: f32,
    /// Padding added in the derived image before the content starts (x, y), derived pixels.
    pub pad_x: f32,
    pub pad_y: f32,
    /// Where the source region starts in the left image (x, y), source pixels.
    pub offset_x: f32,
    pub offset_y: f32,
}

impl Transform {
    pub const IDENTITY: Transform = Transform {
        scale_x: 1.0,
        scale_y: 1.0,
        pad_x: 0.0,
        pad_y: 0.0,
        offset_x: 0.0,
        offset_y: 0.0,
    };

    /// Maps a box in the derived image back to the source.
    pub fn to_source(&self, b: &BBox) -> BBox {
        BBox::new(
            (b.x1 - self.pad_x) / self.scale_x + self.offset_x,
            (b.y1 - self.pad_y) / self.scale_y + self.offset_y,
            (b.x2 - self.pad_x) / self.scale_x + self.offset_x,
            (b.y2 - self.pad_y) / self.scale_y + self.offset_y,
        )
    }

    /// `self` applied after `inner`: a box in `self`'s derived image, mapped through `self` into
    /// `inner`'s derived image, then through `inner` to the source.
    pub fn then(&self, inner: &Transform) -> Transform {
        // x_src = ((x - pad_o)/s_o + off_o - pad_i)/s_i + off_i
        Transform {
            scale_x: self.scale_x * inner.scale_x,
            scale_y: self.scale_y * inner.scale_y,
            pad_x: self.pad_x + (inner.pad_x - self.offset_x) * self.scale_x,
            pad_y: self.pad_y + (inner.pad_y - self.offset_y) * self.scale_y,
            offset_x: inner.offset_x,
            offset_y: inner.offset_y,
        }
    }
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
#[derive(Debug, Clone, PartialEq, Serialize)]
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
}

/// A region of the left image sent through super-resolution, with how it maps back.
#[derive(Debug, Clone, PartialEq, Serialize)]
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
    fn iou_and_ios() {
        let a = BBox::new(0.0, 0.0, 10.0, 10.0);
        let b = BBox::new(5.0, 0.0, 15.0, 10.0);
        assert!((a.iou(&b) - 50.0 / 150.0).abs() < 1e-6);
        let c = BBox::new(2.0, 2.0, 4.0, 4.0);
        assert!((a.ios(&c) - 1.0).abs() < 1e-6);
        assert_eq!(a.iou(&BBox::new(20.0, 20.0, 30.0, 30.0)), 0.0);
    }

    #[test]
    fn transform_chain_round_trips() {
        // A tile at (100, 50) upscaled x4, then letterboxed into a model input at 0.5 with 10 px pad.
        let tile = Transform {
            scale_x: 4.0,
            scale_y: 4.0,
            pad_x: 0.0,
            pad_y: 0.0,
            offset_x: 100.0,
            offset_y: 50.0,
        };
        let letterbox = Transform {
            scale_x: 0.5,
            scale_y: 0.5,
            pad_x: 0.0,
            pad_y: 10.0,
            offset_x: 0.0,
            offset_y: 0.0,
        };
        let chained = letterbox.then(&tile);
        // A point at (20, 30) in the model input: in the SR tile (40, 40), in the source (110, 60).
        let b = chained.to_source(&BBox::new(20.0, 30.0, 20.0, 30.0));
        assert!((b.x1 - 110.0).abs() < 1e-4, "{b:?}");
        assert!((b.y1 - 60.0).abs() < 1e-4, "{b:?}");
    }

    #[test]
    fn calibration_errors_name_the_field() {
        let mut c = Calibration {
            fx: 700.0,
            fy: 700.0,
            cx: 600.0,
            cy: 180.0,
            baseline_m: 0.54,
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
    }
}
