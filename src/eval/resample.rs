//! A lower-resolution camera made from a recorded one (`--resample S`): every image shrunk by `S`
//! with OpenCV's area filter, the calibration and the label boxes scaled with it, the 3-D labels
//! (location, dimensions) and so every distance unchanged.
//!
//! One scale serves both axes exactly: the images go through `cv::resize` with `fx = fy = S` and no
//! destination size, so OpenCV maps pixel edges by exactly `S` (its destination is `S·W × S·H`
//! rounded), and a point at `(u, v)` lands at `(S·u, S·v)`. The projection matrices are scaled to
//! match: rows 0 and 1 of P2 and P3 (fx, fy, cx, cy and the `P[0,3]`, `P[1,3]` terms) times `S`,
//! row 2 as it was, so `P·X` gives the resampled pixel of every 3-D point, and the stereo baseline
//! `(P2[0,3] − P3[0,3]) / fx` is unchanged (both terms scale with fx). Depth of RGB-D frames is
//! projected from the lidar scan with the scaled matrices at the resampled size (a sparse depth map
//! must not be averaged by area; `KittiCalib::resampled`, `KittiLabel::resampled` and the KITTI
//! readers do this). KITTI difficulty (box height ≥ 40 / 25 px) is then computed from
//! the scaled boxes, as KITTI's own evaluator would on labels of such a camera.

use std::fmt;

use opencv::core::{Mat, Size};
use opencv::imgproc;
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use crate::frame::{BBox, Calibration};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ResampleError {
    #[error("{0} is not a scale in (0, 1] (1 = the recorded resolution, 0.5 = half its width and height)")]
    Scale(String),
    #[error("{width}x{height} resampled by {scale} has no pixels left")]
    Empty { width: i32, height: i32, scale: f64 },
}

/// The scale of the simulated camera against the recorded one: `0 < scale ≤ 1`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Resample(f64);

impl Default for Resample {
    fn default() -> Self {
        Self::NONE
    }
}

impl fmt::Display for Resample {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.0)
    }
}

impl std::str::FromStr for Resample {
    type Err = ResampleError;
    fn from_str(s: &str) -> Result<Self, ResampleError> {
        let v: f64 = s.trim().parse().map_err(|_| ResampleError::Scale(format!("{s:?}")))?;
        Self::new(v)
    }
}

impl Resample {
    /// The recorded resolution.
    pub const NONE: Self = Self(1.0);

    /// A scale in (0, 1]; anything else (0, negative, above 1, not finite) is refused.
    pub fn new(scale: f64) -> Result<Self, ResampleError> {
        if scale.is_finite() && scale > 0.0 && scale <= 1.0 {
            Ok(Self(scale))
        } else {
            Err(ResampleError::Scale(scale.to_string()))
        }
    }

    pub fn scale(&self) -> f64 {
        self.0
    }

    pub fn is_identity(&self) -> bool {
        self.0 == 1.0
    }

    /// The size of a `width`×`height` image after resampling (OpenCV's rounding).
    pub fn size(&self, width: i32, height: i32) -> (i32, i32) {
        let r = |v: i32| (f64::from(v) * self.0).round_ties_even() as i32;
        (r(width), r(height))
    }

    /// The image shrunk by the scale with the area filter (a copy-free clone at scale 1).
    pub fn image(&self, img: &Mat) -> Result<Mat, ResampleImageError> {
        if self.is_identity() {
            return Ok(img.clone());
        }
        let (w, h) = self.size(img.cols(), img.rows());
        if w < 1 || h < 1 {
            return Err(ResampleError::Empty {
                width: img.cols(),
                height: img.rows(),
                scale: self.0,
            }
            .into());
        }
        let mut out = Mat::default();
        // No destination size: OpenCV then scales by exactly fx, fy and rounds the size itself.
        imgproc::resize(img, &mut out, Size::new(0, 0), self.0, self.0, imgproc::INTER_AREA)?;
        Ok(out)
    }

    /// The pinhole calibration of the resampled camera: fx, fy, cx, cy scaled, the baseline kept.
    pub fn calibration(&self, c: &Calibration) -> Calibration {
        c.scaled(self.0)
    }

    pub fn bbox(&self, b: &BBox) -> BBox {
        let s = self.0 as f32;
        BBox::new(b.x1 * s, b.y1 * s, b.x2 * s, b.y2 * s)
    }
}

/// Why an image could not be resampled.
#[derive(Debug, thiserror::Error)]
pub enum ResampleImageError {
    #[error(transparent)]
    Resample(#[from] ResampleError),
    #[error("resample: opencv: {0}")]
    OpenCv(#[from] opencv::Error),
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::{Scalar, CV_8UC3};

    #[test]
    fn scales_outside_zero_to_one_are_refused() {
        for bad in ["0", "-0.5", "1.01", "nan", "inf", "half", ""] {
            assert!(bad.parse::<Resample>().is_err(), "{bad}");
        }
        assert_eq!("0.5".parse::<Resample>().unwrap().scale(), 0.5);
        assert!("1".parse::<Resample>().unwrap().is_identity());
        assert_eq!(
            Resample::new(0.0).unwrap_err().to_string(),
            "0 is not a scale in (0, 1] (1 = the recorded resolution, 0.5 = half its width and height)"
        );
    }

    #[test]
    fn images_shrink_by_area_to_the_rounded_size() {
        let mut img = Mat::new_rows_cols_with_default(375, 1242, CV_8UC3, Scalar::all(0.0)).unwrap();
        // Columns 0, 1 white: at 0.5 the first output column averages them (255), the next is black.
        for y in 0..375 {
            for x in 0..2 {
                *img.at_2d_mut::<opencv::core::Vec3b>(y, x).unwrap() = opencv::core::Vec3b::from([255, 255, 255]);
            }
        }
        let half = Resample::new(0.5).unwrap();
        assert_eq!(half.size(1242, 375), (621, 188));
        let out = half.image(&img).unwrap();
        assert_eq!((out.cols(), out.rows()), (621, 188));
        assert_eq!(out.at_2d::<opencv::core::Vec3b>(10, 0).unwrap()[0], 255);
        assert_eq!(out.at_2d::<opencv::core::Vec3b>(10, 1).unwrap()[0], 0);
        let out = Resample::new(0.35).unwrap().image(&img).unwrap();
        assert_eq!((out.cols(), out.rows()), (435, 131));
        let tiny = Mat::new_rows_cols_with_default(2, 2, CV_8UC3, Scalar::all(0.0)).unwrap();
        assert!(matches!(
            Resample::new(0.1).unwrap().image(&tiny),
            Err(ResampleImageError::Resample(ResampleError::Empty { .. }))
        ));
    }
}
