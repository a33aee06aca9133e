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
//! must not be averaged by area). KITTI difficulty (box height ≥ 40 / 25 px) is then computed from
//! the scaled boxes, as KITTI's own evaluator would on labels of such a camera.

use std::fmt;

use opencv::core::{Mat, Size};
use opencv::imgproc;
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use crate::eval::kitti::{KittiCalib, KittiLabel};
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

    /// The calibration matrices of the resampled camera: rows 0 and 1 of P2 and P3 scaled;
    /// the rectifying rotation and the lidar transform unchanged.
    pub fn calib(&self, c: &KittiCalib) -> KittiCalib {
        let s = self.0;
        let rows = |p: &[f64; 12]| {
            let mut q = *p;
            for v in &mut q[..8] {
                *v *= s;
            }
            q
        };
        KittiCalib {
            p2: rows(&c.p2),
            p3: rows(&c.p3),
            ..c.clone()
        }
    }

    /// The pinhole calibration of the resampled camera: fx, fy, cx, cy scaled, the baseline kept.
    pub fn calibration(&self, c: &Calibration) -> Calibration {
        let s = self.0;
        Calibration {
            fx: c.fx * s,
            fy: c.fy * s,
            cx: c.cx * s,
            cy: c.cy * s,
            baseline_m: c.baseline_m,
        }
    }

    pub fn bbox(&self, b: &BBox) -> BBox {
        let s = self.0 as f32;
        BBox::new(b.x1 * s, b.y1 * s, b.x2 * s, b.y2 * s)
    }

    /// A label of the resampled camera: its 2-D box scaled; class, truncation, occlusion and the
    /// 3-D location unchanged.
    pub fn label(&self, l: &KittiLabel) -> KittiLabel {
        KittiLabel {
            bbox: self.bbox(&l.bbox),
            ..l.clone()
        }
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
    fn calibration_and_boxes_scale_and_the_baseline_stays() {
        // KITTI 000107's P2 and P3 (fx 721.5377, cx 609.5593, cy 172.854, baseline 0.532 m).
        let p = |t: f64, ty: f64| [721.5377, 0.0, 609.5593, t, 0.0, 721.5377, 172.854, ty, 0.0, 0.0, 1.0, 2.7e-3];
        let c = KittiCalib {
            p2: p(44.85728, 0.2163791),
            p3: p(-339.5242, 2.199936),
            r0_rect: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            tr_velo_to_cam: [0.5; 12],
        };
        let r = Resample::new(0.5).unwrap();
        let s = r.calib(&c);
        assert_eq!(
            (s.p2[0], s.p2[2], s.p2[3], s.p2[5], s.p2[6], s.p2[7]),
            (360.76885, 304.77965, 22.42864, 360.76885, 86.427, 0.10818955)
        );
        assert_eq!(&s.p2[8..], &c.p2[8..]);
        assert_eq!((s.r0_rect, s.tr_velo_to_cam), (c.r0_rect, c.tr_velo_to_cam));
        let (full, half) = (c.calibration(), s.calibration());
        assert!((half.baseline_m - full.baseline_m).abs() < 1e-12);
        assert_eq!(
            (half.fx, half.fy, half.cx, half.cy),
            (full.fx / 2.0, full.fy / 2.0, full.cx / 2.0, full.cy / 2.0)
        );
        assert_eq!(r.calibration(&full), half);
        // A 3-D point projects to the resampled pixel of its full-resolution projection.
        let proj = |p: &[f64; 12], x: [f64; 3]| {
            let w = p[8] * x[0] + p[9] * x[1] + p[10] * x[2] + p[11];
            (
                (p[0] * x[0] + p[1] * x[1] + p[2] * x[2] + p[3]) / w,
                (p[4] * x[0] + p[5] * x[1] + p[6] * x[2] + p[7]) / w,
            )
        };
        let (u, v) = proj(&c.p2, [2.0, 1.0, 40.0]);
        let (u2, v2) = proj(&s.p2, [2.0, 1.0, 40.0]);
        assert!((u2 - u / 2.0).abs() < 1e-9 && (v2 - v / 2.0).abs() < 1e-9);
        // Labels: the 2-D box scaled, the 3-D location (the distance) as it was.
        let l = KittiLabel {
            class: "Car".into(),
            truncated: 0.1,
            occluded: 1,
            bbox: BBox::new(599.4, 156.4, 629.8, 189.2),
            location: [0.47, 1.49, 69.44],
        };
        let q = Resample::new(0.35).unwrap().label(&l);
        assert!((q.bbox.x1 - 209.79).abs() < 1e-3 && (q.bbox.height() - 0.35 * 32.8).abs() < 1e-3);
        assert_eq!(
            (q.location, q.distance_m(), &q.class, q.occluded),
            (l.location, l.distance_m(), &l.class, 1)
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
