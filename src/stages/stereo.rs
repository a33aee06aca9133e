//! Stage 1 — stereo depth: OpenCV StereoSGBM on the rectified pair, a median filter, then
//! `D = f·b / disparity` and the far-field mask `D > far_m`.

use opencv::calib3d::{self, StereoSGBM};
use opencv::core::{self, Mat, MatTraitConst, Size, CV_32F};
use opencv::imgproc;
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use crate::frame::{Calibration, DepthMap};

/// StereoSGBM parameters and the far-field threshold.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StereoConfig {
    /// Disparity search range in pixels (rounded up to a multiple of 16).
    pub num_disparities: i32,
    /// Matched block size (odd, 1..=11).
    pub block_size: i32,
    /// Smoothness penalty for ±1 disparity changes; 0 = `8·cn·block_size²`.
    pub p1: i32,
    /// Smoothness penalty for larger disparity changes; 0 = `32·cn·block_size²`.
    pub p2: i32,
    /// `sgbm`, `hh`, `sgbm_3way` or `hh4`.
    pub mode: String,
    /// Margin in percent by which the best cost must win.
    pub uniqueness_ratio: i32,
    /// Largest speckle region (pixels) removed as noise; 0 disables.
    pub speckle_window_size: i32,
    /// Largest disparity change inside one speckle region.
    pub speckle_range: i32,
    /// Left–right consistency tolerance in pixels; negative disables.
    pub disp12_max_diff: i32,
    /// Truncation of the pre-filtered image gradient.
    pub pre_filter_cap: i32,
    /// Match colour (3 channels) instead of grey; colour costs about 3× more.
    pub use_color: bool,
    /// Contrast normalisation of the grey images before matching: `none`, `equalize` (global
    /// histogram) or `clahe` (local; keeps dark scenes such as tunnels and night matchable).
    pub normalize: String,
    /// Run SGBM on images shrunk by this integer factor (1 = full resolution).
    pub downscale: i32,
    /// Median filter aperture applied to the disparity (0 or 1 disables; 3 or 5).
    pub median_ksize: i32,
    /// Far-field threshold in metres: pixels with `D > far_m` form the far mask (any depth source).
    pub far_m: f32,
    /// Depths beyond this are treated as unknown (sub-pixel disparities are noise), metres.
    pub max_depth_m: f32,
}

impl Default for StereoConfig {
    fn default() -> Self {
        Self {
            num_disparities: 128,
            block_size: 5,
            p1: 0,
            p2: 0,
            mode: "sgbm_3way".into(),
            uniqueness_ratio: 10,
            speckle_window_size: 100,
            speckle_range: 2,
            disp12_max_diff: 1,
            pre_filter_cap: 63,
            use_color: false,
            normalize: "none".into(),
            downscale: 1,
            median_ksize: 5,
            far_m: 40.0,
            max_depth_m: 250.0,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum StereoError {
    #[error("stereo.{field}: {detail}")]
    Config { field: &'static str, detail: String },
    #[error("stereo: opencv: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error("stereo: a pair {width} px wide is narrower than SGBM needs ({min} px for stereo.num_disparities and stereo.downscale)")]
    TooNarrow { width: i32, min: i32 },
}

/// The output of the stereo stage.
#[derive(Debug)]
pub struct StereoOutput {
    /// Disparity in pixels (`CV_32F`, ≤ 0 = invalid), left image size.
    pub disparity: Mat,
    pub depth: DepthMap,
}

/// A validated SGBM configuration.
#[derive(Debug, Clone)]
pub struct Stereo {
    cfg: StereoConfig,
    mode: i32,
}

impl Stereo {
    pub fn new(cfg: &StereoConfig) -> Result<Self, StereoError> {
        let mode = match cfg.mode.as_str() {
            "sgbm" => calib3d::StereoSGBM_MODE_SGBM,
            "hh" => calib3d::StereoSGBM_MODE_HH,
            "sgbm_3way" => calib3d::StereoSGBM_MODE_SGBM_3WAY,
            "hh4" => calib3d::StereoSGBM_MODE_HH4,
            other => {
                return Err(StereoError::Config {
                    field: "mode",
                    detail: format!("unknown mode {other:?}"),
                })
            }
        };
        if cfg.num_disparities < 16 || cfg.num_disparities > 512 {
            return Err(StereoError::Config {
                field: "num_disparities",
                detail: "must be within 16..=512".into(),
            });
        }
        if cfg.block_size < 1 || cfg.block_size > 11 || cfg.block_size % 2 == 0 {
            return Err(StereoError::Config {
                field: "block_size",
                detail: "must be odd, 1..=11".into(),
            });
        }
        if !matches!(cfg.normalize.as_str(), "none" | "equalize" | "clahe") {
            return Err(StereoError::Config {
                field: "normalize",
                detail: format!("unknown {:?} (none, equalize, clahe)", cfg.normalize),
            });
        }
        if cfg.use_color && cfg.normalize != "none" {
            return Err(StereoError::Config {
                field: "normalize",
                detail: "needs use_color = false (grey matching)".into(),
            });
        }
        if !(1..=4).contains(&cfg.downscale) {
            return Err(StereoError::Config {
                field: "downscale",
                detail: "must be 1..=4".into(),
            });
        }
        if ![0, 1, 3, 5].contains(&cfg.median_ksize) {
            return Err(StereoError::Config {
                field: "median_ksize",
                detail: "must be 0, 1, 3 or 5".into(),
            });
        }
        if !(cfg.far_m.is_finite() && cfg.far_m > 0.0) {
            return Err(StereoError::Config {
                field: "far_m",
                detail: "must be > 0".into(),
            });
        }
        Ok(Self { cfg: cfg.clone(), mode })
    }

    pub fn config(&self) -> &StereoConfig {
        &self.cfg
    }

    /// The narrowest pair SGBM can match with this configuration, full-resolution pixels: the
    /// matcher needs more columns than its disparity range (on narrower images OpenCV 4.6 throws
    /// from a destructor and aborts the whole process).
    pub fn min_width(&self) -> i32 {
        let s = self.cfg.downscale.max(1);
        (round16(self.cfg.num_disparities / s) + 1) * s
    }

    /// A bare SGBM matcher with this configuration for images of `cn` channels and a disparity
    /// range of `num_disp`.
    fn matcher(&self, cn: i32, num_disp: i32) -> Result<core::Ptr<StereoSGBM>, StereoError> {
        let b = self.cfg.block_size;
        let p1 = if self.cfg.p1 > 0 { self.cfg.p1 } else { 8 * cn * b * b };
        let p2 = if self.cfg.p2 > 0 { self.cfg.p2 } else { 32 * cn * b * b };
        Ok(StereoSGBM::create(
            0,
            num_disp,
            b,
            p1,
            p2.max(p1 + 1),
            self.cfg.disp12_max_diff,
            self.cfg.pre_filter_cap,
            self.cfg.uniqueness_ratio,
            self.cfg.speckle_window_size,
            self.cfg.speckle_range,
            self.mode,
        )?)
    }

    /// Raw SGBM disparity in pixels (`CV_32F`) of a pair already converted for matching — the
    /// "bare OpenCV call" the benchmarks compare the stage against.
    pub fn disparity(&self, left: &Mat, right: &Mat) -> Result<Mat, StereoError> {
        let min = self.min_width();
        if left.cols() < min || right.cols() < min {
            return Err(StereoError::TooNarrow {
                width: left.cols().min(right.cols()),
                min,
            });
        }
        let (l, r) = (self.prepare(left)?, self.prepare(right)?);
        let s = self.cfg.downscale;
        let full = left.size()?;
        let (l, r, num_disp) = if s > 1 {
            let small = Size::new((full.width / s).max(1), (full.height / s).max(1));
            let (mut ls, mut rs) = (Mat::default(), Mat::default());
            imgproc::resize(&l, &mut ls, small, 0.0, 0.0, imgproc::INTER_AREA)?;
            imgproc::resize(&r, &mut rs, small, 0.0, 0.0, imgproc::INTER_AREA)?;
            (ls, rs, round16(self.cfg.num_disparities / s))
        } else {
            (l, r, round16(self.cfg.num_disparities))
        };
        let mut m = self.matcher(l.channels(), num_disp)?;
        let mut raw = Mat::default();
        m.compute(&l, &r, &mut raw)?;
        let mut disp = Mat::default();
        // Fixed point ×16 → pixels, rescaled to full resolution.
        raw.convert_to(&mut disp, CV_32F, f64::from(s) / 16.0, 0.0)?;
        if s > 1 {
            let mut up = Mat::default();
            imgproc::resize(&disp, &mut up, full, 0.0, 0.0, imgproc::INTER_NEAREST)?;
            disp = up;
        }
        Ok(disp)
    }

    fn prepare(&self, img: &Mat) -> Result<Mat, StereoError> {
        if self.cfg.use_color {
            return Ok(img.clone());
        }
        let g = if img.channels() == 1 {
            img.clone()
        } else {
            let mut g = Mat::default();
            imgproc::cvt_color_def(img, &mut g, imgproc::COLOR_BGR2GRAY)?;
            g
        };
        match self.cfg.normalize.as_str() {
            "equalize" => {
                let mut e = Mat::default();
                imgproc::equalize_hist(&g, &mut e)?;
                Ok(e)
            }
            "clahe" => {
                let mut clahe = imgproc::create_clahe(2.0, Size::new(8, 8))?;
                let mut e = Mat::default();
                clahe.apply(&g, &mut e)?;
                Ok(e)
            }
            _ => Ok(g),
        }
    }

    /// SGBM → median filter → depth.
    pub fn run(&self, left: &Mat, right: &Mat, calib: &Calibration) -> Result<StereoOutput, StereoError> {
        let mut disp = self.disparity(left, right)?;
        if self.cfg.median_ksize > 1 {
            let mut f = Mat::default();
            imgproc::median_blur(&disp, &mut f, self.cfg.median_ksize)?;
            disp = f;
        }
        let depth = disparity_to_depth(&disp, calib.focal_baseline() as f32, self.cfg.max_depth_m)?;
        Ok(StereoOutput { disparity: disp, depth })
    }
}

fn round16(n: i32) -> i32 {
    ((n.max(16) + 15) / 16) * 16
}

/// `D = f·b / d` for `d > 0`, else 0 (unknown); depths beyond `max_depth_m` are unknown too.
pub fn disparity_to_depth(disp: &Mat, focal_baseline: f32, max_depth_m: f32) -> Result<DepthMap, StereoError> {
    let mut metres = Mat::zeros(disp.rows(), disp.cols(), CV_32F)?.to_mat()?;
    let src = disp.data_typed::<f32>()?;
    let dst = metres.data_typed_mut::<f32>()?;
    let min_disp = focal_baseline / max_depth_m.max(1.0);
    for (o, &d) in dst.iter_mut().zip(src) {
        *o = if d >= min_disp && d.is_finite() { focal_baseline / d } else { 0.0 };
    }
    Ok(DepthMap { metres })
}

/// A disparity without an estimate (invalid marker, zero or NaN).
fn no_estimate(d: f32) -> bool {
    d.is_nan() || d <= 0.0
}

/// Fills pixels without an estimate as the KITTI stereo devkit does before scoring: along each row,
/// a gap between two estimates takes the smaller (background) disparity of the two; gaps at the
/// row ends take the nearest estimate. Returns a new `CV_32F` matrix.
pub fn fill_invalid_kitti(disp: &Mat) -> Result<Mat, opencv::Error> {
    let mut out = disp.try_clone()?;
    let (w, h) = (disp.cols() as usize, disp.rows() as usize);
    let data = out.data_typed_mut::<f32>()?;
    for y in 0..h {
        let row = &mut data[y * w..(y + 1) * w];
        let mut last: Option<usize> = None;
        let mut x = 0;
        while x < w {
            if row[x] > 0.0 {
                last = Some(x);
                x += 1;
                continue;
            }
            let start = x;
            while x < w && no_estimate(row[x]) {
                x += 1;
            }
            let fill = match (last.map(|l| row[l]), (x < w).then(|| row[x])) {
                (Some(a), Some(b)) => a.min(b),
                (Some(a), None) => a,
                (None, Some(b)) => b,
                (None, None) => 0.0,
            };
            row[start..x].fill(fill);
        }
    }
    Ok(out)
}

/// Share of ground-truth pixels (`gt > 0`, finite) whose estimate is off by more than
/// `threshold` pixels; pixels without an estimate count as errors. Returns (bad share, valid GT count).
pub fn bad_pixel_rate(estimate: &Mat, ground_truth: &Mat, threshold: f32) -> Result<(f64, usize), opencv::Error> {
    let est = estimate.data_typed::<f32>()?;
    let gt = ground_truth.data_typed::<f32>()?;
    let (mut valid, mut bad) = (0usize, 0usize);
    for (&e, &g) in est.iter().zip(gt) {
        if g > 0.0 && g.is_finite() {
            valid += 1;
            if no_estimate(e) || (e - g).abs() > threshold {
                bad += 1;
            }
        }
    }
    Ok((if valid == 0 { 1.0 } else { bad as f64 / valid as f64 }, valid))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::region::far_mask;

    #[test]
    fn bad_config_names_the_field() {
        let cfg = StereoConfig {
            block_size: 4,
            ..Default::default()
        };
        assert!(Stereo::new(&cfg).unwrap_err().to_string().contains("block_size"));
        let cfg = StereoConfig {
            mode: "magic".into(),
            ..Default::default()
        };
        assert!(Stereo::new(&cfg).unwrap_err().to_string().contains("mode"));
    }

    #[test]
    fn pairs_narrower_than_the_disparity_range_are_refused() {
        let s = Stereo::new(&StereoConfig::default()).unwrap();
        assert_eq!(s.min_width(), 129);
        let half = Stereo::new(&StereoConfig {
            downscale: 2,
            ..Default::default()
        })
        .unwrap();
        assert_eq!(half.min_width(), 130);
        for w in [16, 64, 128] {
            let m = Mat::new_rows_cols_with_default(48, w, core::CV_8UC3, 80.into()).unwrap();
            assert!(matches!(s.disparity(&m, &m), Err(StereoError::TooNarrow { min: 129, .. })), "{w}");
        }
        let m = Mat::new_rows_cols_with_default(16, 129, core::CV_8UC3, 80.into()).unwrap();
        assert!(s.disparity(&m, &m).is_ok());
    }

    #[test]
    fn depth_from_disparity() {
        let mut d = Mat::zeros(1, 3, CV_32F).unwrap().to_mat().unwrap();
        d.data_typed_mut::<f32>().unwrap().copy_from_slice(&[10.0, -1.0, 0.5]);
        let depth = disparity_to_depth(&d, 384.0, 250.0).unwrap();
        assert_eq!(depth.at(0, 0), Some(38.4));
        assert_eq!(depth.at(1, 0), None);
        // 0.5 px → 768 m, beyond max_depth_m: unknown.
        assert_eq!(depth.at(2, 0), None);
        let mask = far_mask(&depth, 30.0).unwrap();
        assert_eq!(*mask.at_2d::<u8>(0, 0).unwrap(), 255);
    }
}
