//! Stage 1 — stereo depth: OpenCV StereoSGBM on the rectified pair, a median filter, then
//! `D = f·b / (d + Δcx)` and the far-field mask `D > far_m`.
//!
//! `d` is the disparity SGBM measures between the images and `Δcx = cx_right − cx` the offset of
//! the two principal points (0 for pairs rectified to zero disparity at infinity; Middlebury's
//! `doffs`): SGBM searches from `minDisparity = ⌊−Δcx⌋` (a point at infinity) and every disparity
//! the stage hands out is the zero-offset one `d + Δcx = f·b / Z`, so ranges, the band's merge
//! and depth all read alike whatever the offset.
//!
//! Band-limited: given the rows of the road-user band (where far road users can appear; the
//! caller computes them from calibration and camera height), SGBM runs on the whole frame at
//! `outside_band_downscale`, where near distances are forgiving, and at full resolution
//! (`downscale`) only in the band, with [`BAND_CONTEXT_PX`] rows of context around it, over the
//! disparities of depths beyond `band_min_depth_m`; the band's near pixels keep the coarse
//! disparity. The disparity range follows the calibration, the resolution and `min_depth_m` when
//! `num_disparities = 0`. docs/STEREO.md has the measurements.

use opencv::calib3d::{self, StereoSGBM};
use opencv::core::{self, Mat, MatTraitConst, Rect, Size, CV_32F};
use opencv::imgproc;
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use crate::frame::region::crop;
use crate::frame::{Calibration, DepthMap};

/// StereoSGBM parameters and the far-field threshold.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StereoConfig {
    /// Disparity search range in full-resolution pixels (rounded up to a multiple of 16);
    /// 0 = auto: `f·b / min_depth_m` rounded up to 16, capped by the image width and 512.
    pub num_disparities: i32,
    /// Nearest distance that keeps its depth when `num_disparities = 0`, metres.
    pub min_depth_m: f32,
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
    /// Outside the road-user band, SGBM runs on images shrunk by this factor (upsampled back,
    /// disparities × factor); a value ≤ `downscale` matches the whole frame at `downscale`.
    pub outside_band_downscale: i32,
    /// Inside the band, the full-resolution pass searches only the disparities of depths beyond
    /// this, metres (`f·b / band_min_depth_m` rounded up to 16, at most the full range); pixels the
    /// coarse pass puts nearer, or that the full-resolution pass leaves without an estimate, take
    /// the coarse disparity. 0 = the full range.
    pub band_min_depth_m: f32,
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
            num_disparities: 0,
            min_depth_m: 3.0,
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
            outside_band_downscale: 2,
            band_min_depth_m: 15.0,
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
    #[error("stereo: a pair {width} px wide is narrower than SGBM needs ({min} px for {range})")]
    TooNarrow { width: i32, min: i32, range: String },
}

/// The output of the stereo stage.
#[derive(Debug)]
pub struct StereoOutput {
    /// The zero-offset disparity `d + Δcx` in pixels (`CV_32F`, ≤ 0 = invalid), left image size.
    pub disparity: Mat,
    pub depth: DepthMap,
    /// Time inside SGBM's own `compute` calls, milliseconds: the stage's bare calls
    /// (`farsight bench` holds the stage to them).
    pub sgbm_ms: f64,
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
        if cfg.num_disparities != 0 && !(16..=MAX_DISPARITIES).contains(&cfg.num_disparities) {
            return Err(StereoError::Config {
                field: "num_disparities",
                detail: format!("must be 0 (auto from min_depth_m) or within 16..={MAX_DISPARITIES}"),
            });
        }
        if !(cfg.min_depth_m.is_finite() && cfg.min_depth_m > 0.0) {
            return Err(StereoError::Config {
                field: "min_depth_m",
                detail: format!("must be finite and > 0 (got {})", cfg.min_depth_m),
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
        if !(1..=4).contains(&cfg.outside_band_downscale) {
            return Err(StereoError::Config {
                field: "outside_band_downscale",
                detail: "must be 1..=4".into(),
            });
        }
        if !(cfg.band_min_depth_m.is_finite() && cfg.band_min_depth_m >= 0.0) {
            return Err(StereoError::Config {
                field: "band_min_depth_m",
                detail: format!("must be finite and >= 0 (got {})", cfg.band_min_depth_m),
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
    /// from a destructor and aborts the whole process). An automatic range shrinks to the width,
    /// down to 16 disparities; the coarse pass outside the band is skipped where it does not fit.
    pub fn min_width(&self) -> i32 {
        let s = self.cfg.downscale;
        if self.cfg.num_disparities == 0 {
            (16 + 1) * s
        } else {
            (round16(self.cfg.num_disparities / s) + 1) * s
        }
    }

    /// The setting that fixes the disparity range, for messages.
    pub fn range_setting(&self) -> String {
        if self.cfg.num_disparities == 0 {
            format!("stereo.min_depth_m = {} (stereo.num_disparities = 0, auto)", self.cfg.min_depth_m)
        } else {
            format!("stereo.num_disparities = {}", self.cfg.num_disparities)
        }
    }

    /// The factor SGBM shrinks the image by outside the band (≥ `downscale`).
    pub fn coarse_factor(&self) -> i32 {
        self.cfg.outside_band_downscale.max(self.cfg.downscale)
    }

    /// Disparities SGBM searches on a `width`-px-wide pair shrunk by `factor`: the configured range
    /// at that resolution, or, when automatic, `f·b / min_depth_m` rounded up to 16 at full
    /// resolution, divided by `factor` (rounded up to 16) and capped by the shrunk width (less the
    /// principal points' offset) and [`MAX_DISPARITIES`]. `None` when the shrunk pair is too narrow
    /// for the range.
    pub fn num_disparities(&self, calib: &Calibration, width: i32, factor: i32) -> Option<i32> {
        let cols = width / factor - min_disparity(calib, factor).abs();
        let n = if self.cfg.num_disparities > 0 {
            round16(self.cfg.num_disparities / factor)
        } else {
            let full = (calib.focal_baseline() / f64::from(self.cfg.min_depth_m)).ceil();
            let n = (full / f64::from(factor)).ceil().min(f64::from(MAX_DISPARITIES / factor)) as i32;
            round16(n).min(((cols - 1) / 16) * 16)
        };
        (n >= 16 && cols > n).then_some(n)
    }

    /// Disparities of the full-resolution pass inside the band on a `width`-px-wide pair: those of
    /// depths beyond `band_min_depth_m`, at most [`Stereo::num_disparities`] at `downscale`.
    pub fn band_disparities(&self, calib: &Calibration, width: i32) -> Option<i32> {
        let s = self.cfg.downscale;
        let full = self.num_disparities(calib, width, s)?;
        if self.cfg.band_min_depth_m <= 0.0 {
            return Some(full);
        }
        let n = (calib.focal_baseline() / f64::from(self.cfg.band_min_depth_m * s as f32)).ceil();
        Some(round16(n.min(f64::from(full)) as i32).min(full))
    }

    /// The nearest depth with an estimate at `factor`, metres: SGBM's largest disparity is
    /// `num_disparities − 1` at that resolution. `None` when the pair is too narrow.
    pub fn nearest_depth_m(&self, calib: &Calibration, width: i32, factor: i32) -> Option<f64> {
        let n = self.num_disparities(calib, width, factor)?;
        Some(calib.focal_baseline() / f64::from((n - 1) * factor))
    }

    /// A bare SGBM matcher with this configuration for images of `cn` channels and a disparity
    /// range of `num_disp` from `min_disp`.
    fn matcher(&self, cn: i32, min_disp: i32, num_disp: i32) -> Result<core::Ptr<StereoSGBM>, StereoError> {
        let b = self.cfg.block_size;
        let p1 = if self.cfg.p1 > 0 { self.cfg.p1 } else { 8 * cn * b * b };
        let p2 = if self.cfg.p2 > 0 { self.cfg.p2 } else { 32 * cn * b * b };
        Ok(StereoSGBM::create(
            min_disp,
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

    /// One SGBM pass over prepared images shrunk by `factor` with `num_disp` disparities from
    /// that of a point at infinity: the zero-offset disparity `d + Δcx` in full-resolution pixels
    /// (`CV_32F`, < 0 where SGBM has none), the input's size.
    fn pass(&self, l: &Mat, r: &Mat, calib: &Calibration, factor: i32, num_disp: i32) -> Result<Mat, StereoError> {
        let full = l.size()?;
        let (mut ls, mut rs) = (Mat::default(), Mat::default());
        let (l, r) = if factor > 1 {
            let small = Size::new((full.width / factor).max(1), (full.height / factor).max(1));
            imgproc::resize(l, &mut ls, small, 0.0, 0.0, imgproc::INTER_AREA)?;
            imgproc::resize(r, &mut rs, small, 0.0, 0.0, imgproc::INTER_AREA)?;
            (&ls, &rs)
        } else {
            (l, r)
        };
        let mut m = self.matcher(l.channels(), min_disparity(calib, factor), num_disp)?;
        let mut raw = Mat::default();
        let t = std::time::Instant::now();
        m.compute(l, r, &mut raw)?;
        SGBM_MS.with(|c| c.set(c.get() + t.elapsed().as_secs_f64() * 1000.0));
        let mut disp = Mat::default();
        // Fixed point ×16 → pixels, rescaled to full resolution, plus Δcx. SGBM's "none",
        // (minDisparity − 1)·16, lands below −factor: still negative.
        raw.convert_to(&mut disp, CV_32F, f64::from(factor) / 16.0, calib.disparity_offset_px())?;
        if factor > 1 {
            let mut up = Mat::default();
            imgproc::resize(&disp, &mut up, full, 0.0, 0.0, imgproc::INTER_NEAREST)?;
            disp = up;
        }
        Ok(disp)
    }

    fn too_narrow(&self, width: i32) -> StereoError {
        StereoError::TooNarrow {
            width,
            min: self.min_width(),
            range: self.range_setting(),
        }
    }

    /// Raw full-frame SGBM disparity in pixels (`CV_32F`) at `downscale` — the "bare OpenCV call"
    /// the benchmarks compare the stage against.
    pub fn disparity(&self, left: &Mat, right: &Mat, calib: &Calibration) -> Result<Mat, StereoError> {
        self.band_disparity(left, right, calib, None)
    }

    /// Raw SGBM disparity (`CV_32F`, full-resolution pixels): the whole frame at
    /// `outside_band_downscale`, and in rows `[top, bottom)` of `band` (clamped to the image) a
    /// full-resolution (`downscale`) pass over [`Stereo::band_disparities`] wherever the coarse
    /// pass does not find the pixel near; `None` = the whole frame at `downscale`, full range.
    pub fn band_disparity(&self, left: &Mat, right: &Mat, calib: &Calibration, band: Option<(i32, i32)>) -> Result<Mat, StereoError> {
        let width = left.cols().min(right.cols());
        let s = self.cfg.downscale;
        let full_disp = match self.num_disparities(calib, width, s) {
            Some(n) if width >= self.min_width() => n,
            _ => return Err(self.too_narrow(width)),
        };
        let (l, r) = (self.prepare(left)?, self.prepare(right)?);
        let h = l.rows();
        let k = self.coarse_factor();
        let coarse_disp = self.num_disparities(calib, width, k);
        let band = band.map(|(t, b)| {
            let t = t.clamp(0, h);
            (t, b.clamp(t, h))
        });
        let (top, bottom, coarse_disp) = match (band, coarse_disp) {
            (Some((t, b)), Some(n)) if k > s && (t > 0 || b < h) => (t, b, n),
            _ => return self.pass(&l, &r, calib, s, full_disp),
        };
        let mut disp = self.pass(&l, &r, calib, k, coarse_disp)?;
        if bottom > top {
            let fine_disp = self.band_disparities(calib, width).unwrap_or(full_disp);
            // Context rows for SGBM's block window and its vertical aggregation paths, aligned to
            // the shrink factor so both passes sample the same rows.
            let t0 = ((top - BAND_CONTEXT_PX).max(0) / s) * s;
            let b0 = (bottom + BAND_CONTEXT_PX).min(h);
            let rows = Rect::new(0, t0, l.cols(), b0 - t0);
            let fine = self.pass(&crop(&l, rows)?, &crop(&r, rows)?, calib, s, fine_disp)?;
            // Near pixels (the coarse disparity within 80 % of the fine range's largest) and pixels
            // the fine pass leaves without an estimate keep the coarse disparity.
            let near = NEAR_SHARE * ((fine_disp - 1) * s) as f32;
            let w = l.cols() as usize;
            let src = fine.data_typed::<f32>()?;
            let dst = disp.data_typed_mut::<f32>()?;
            let from = (top - t0) as usize * w;
            for (o, &f) in dst[top as usize * w..bottom as usize * w].iter_mut().zip(&src[from..]) {
                if *o < near && !no_estimate(f) {
                    *o = f;
                }
            }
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

    /// SGBM (band-limited where `band` gives the road-user band's rows `[top, bottom)`, see
    /// [`Stereo::band_disparity`]) → median filter → depth.
    pub fn run(&self, left: &Mat, right: &Mat, calib: &Calibration, band: Option<(i32, i32)>) -> Result<StereoOutput, StereoError> {
        SGBM_MS.with(|c| c.set(0.0));
        let mut disp = self.band_disparity(left, right, calib, band)?;
        let sgbm_ms = SGBM_MS.with(std::cell::Cell::get);
        if self.cfg.median_ksize > 1 {
            let mut f = Mat::default();
            imgproc::median_blur(&disp, &mut f, self.cfg.median_ksize)?;
            disp = f;
        }
        let depth = disparity_to_depth(&disp, calib.focal_baseline() as f32, self.cfg.max_depth_m)?;
        Ok(StereoOutput {
            disparity: disp,
            depth,
            sgbm_ms,
        })
    }
}

thread_local! {
    /// Time in SGBM's `compute` calls on this thread since the stage began ([`Stereo::run`]).
    static SGBM_MS: std::cell::Cell<f64> = const { std::cell::Cell::new(0.0) };
}

/// Largest disparity range, pixels at full resolution (an explicit value or the automatic one).
pub const MAX_DISPARITIES: i32 = 512;

/// Inside the band, a pixel whose coarse disparity reaches this share of the full-resolution
/// pass's largest disparity is near (beyond that pass's range, or close to it) and keeps the coarse
/// disparity.
const NEAR_SHARE: f32 = 0.8;

/// Rows of full-resolution context SGBM gets above and below the road-user band: its block
/// window and the vertical aggregation paths need them to settle (measured in docs/STEREO.md).
pub const BAND_CONTEXT_PX: i32 = 32;

fn round16(n: i32) -> i32 {
    ((n.max(16) + 15) / 16) * 16
}

/// SGBM's `minDisparity` on images shrunk by `factor`: the measured disparity of a point at
/// infinity, `−Δcx / factor`, rounded down.
fn min_disparity(calib: &Calibration, factor: i32) -> i32 {
    let m = (-calib.disparity_offset_px() / f64::from(factor)).floor();
    m.clamp(-f64::from(MAX_DISPARITIES * 8), f64::from(MAX_DISPARITIES * 8)) as i32
}

/// `D = f·b / d` for a zero-offset disparity `d = d_measured + Δcx > 0` (what
/// [`Stereo::band_disparity`] gives), else 0 (unknown); depths beyond `max_depth_m` are unknown too.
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
    let (bad, valid) = bad_pixels_in_rows(estimate, ground_truth, threshold, (0, estimate.rows()))?;
    Ok((if valid == 0 { 1.0 } else { bad as f64 / valid as f64 }, valid))
}

/// [`bad_pixel_rate`]'s counts in rows `[top, bottom)` (clamped): (bad pixels, valid GT pixels).
pub fn bad_pixels_in_rows(
    estimate: &Mat,
    ground_truth: &Mat,
    threshold: f32,
    (top, bottom): (i32, i32),
) -> Result<(usize, usize), opencv::Error> {
    let (est, gt) = (rows_of(estimate, top, bottom)?, rows_of(ground_truth, top, bottom)?);
    let (mut valid, mut bad) = (0usize, 0usize);
    for (&e, &g) in est.iter().zip(gt) {
        if g > 0.0 && g.is_finite() {
            valid += 1;
            if no_estimate(e) || (e - g).abs() > threshold {
                bad += 1;
            }
        }
    }
    Ok((bad, valid))
}

/// How two disparity maps of one size agree in a band of rows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Agreement {
    /// Share of the pixels with an estimate in both that differ by more than 1 px.
    pub differ: f64,
    /// Share of the pixels with an estimate in either that have one in only one of them.
    pub only_one: f64,
    /// Share of all pixels with an estimate in the first and in the second map.
    pub coverage: (f64, f64),
}

/// Compares two disparity maps in rows `[top, bottom)` (clamped).
pub fn agreement(a: &Mat, b: &Mat, (top, bottom): (i32, i32)) -> Result<Agreement, opencv::Error> {
    let (xs, ys) = (rows_of(a, top, bottom)?, rows_of(b, top, bottom)?);
    let n = xs.len().max(1) as f64;
    let (mut in_a, mut in_b, mut both, mut off) = (0usize, 0usize, 0usize, 0usize);
    for (&x, &y) in xs.iter().zip(ys) {
        let (p, q) = (!no_estimate(x), !no_estimate(y));
        in_a += usize::from(p);
        in_b += usize::from(q);
        if p && q {
            both += 1;
            off += usize::from((x - y).abs() > 1.0);
        }
    }
    let either = in_a + in_b - both;
    Ok(Agreement {
        differ: off as f64 / both.max(1) as f64,
        only_one: (either - both) as f64 / either.max(1) as f64,
        coverage: (in_a as f64 / n, in_b as f64 / n),
    })
}

/// Rows `[top, bottom)` (clamped) of a continuous `CV_32F` matrix.
fn rows_of(m: &Mat, top: i32, bottom: i32) -> Result<&[f32], opencv::Error> {
    let (w, h) = (m.cols() as usize, m.rows());
    let top = top.clamp(0, h) as usize;
    let bottom = (bottom.clamp(0, h) as usize).max(top);
    Ok(&m.data_typed::<f32>()?[top * w..bottom * w])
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
        for (cfg, field) in [
            (
                StereoConfig {
                    num_disparities: 8,
                    ..Default::default()
                },
                "stereo.num_disparities",
            ),
            (
                StereoConfig {
                    num_disparities: -16,
                    ..Default::default()
                },
                "stereo.num_disparities",
            ),
            (
                StereoConfig {
                    num_disparities: 528,
                    ..Default::default()
                },
                "stereo.num_disparities",
            ),
            (
                StereoConfig {
                    min_depth_m: 0.0,
                    ..Default::default()
                },
                "stereo.min_depth_m",
            ),
            (
                StereoConfig {
                    min_depth_m: f32::NAN,
                    ..Default::default()
                },
                "stereo.min_depth_m",
            ),
            (
                StereoConfig {
                    outside_band_downscale: 0,
                    ..Default::default()
                },
                "stereo.outside_band_downscale",
            ),
            (
                StereoConfig {
                    outside_band_downscale: 5,
                    ..Default::default()
                },
                "stereo.outside_band_downscale",
            ),
            (
                StereoConfig {
                    band_min_depth_m: -1.0,
                    ..Default::default()
                },
                "stereo.band_min_depth_m",
            ),
            (
                StereoConfig {
                    band_min_depth_m: f32::INFINITY,
                    ..Default::default()
                },
                "stereo.band_min_depth_m",
            ),
        ] {
            let e = Stereo::new(&cfg).unwrap_err().to_string();
            assert!(e.starts_with(field), "{field}: {e}");
        }
    }

    fn kitti() -> Calibration {
        Calibration {
            fx: 721.0,
            fy: 721.0,
            cx: 600.0,
            cy: 180.0,
            baseline_m: 0.54,
            cx_right: None,
        }
    }

    #[test]
    fn pairs_narrower_than_the_disparity_range_are_refused() {
        let explicit = StereoConfig {
            num_disparities: 128,
            ..Default::default()
        };
        let s = Stereo::new(&explicit).unwrap();
        assert_eq!(s.min_width(), 129);
        let half = Stereo::new(&StereoConfig {
            downscale: 2,
            ..explicit.clone()
        })
        .unwrap();
        assert_eq!(half.min_width(), 130);
        for w in [16, 64, 128] {
            let m = Mat::new_rows_cols_with_default(48, w, core::CV_8UC3, 80.into()).unwrap();
            let e = s.disparity(&m, &m, &kitti()).unwrap_err();
            assert!(matches!(e, StereoError::TooNarrow { min: 129, .. }), "{w}");
            assert!(e.to_string().contains("stereo.num_disparities = 128"), "{e}");
        }
        let m = Mat::new_rows_cols_with_default(16, 129, core::CV_8UC3, 80.into()).unwrap();
        assert!(s.disparity(&m, &m, &kitti()).is_ok());
        // The automatic range shrinks to the width: only a pair under 17 px is refused.
        let auto = Stereo::new(&StereoConfig::default()).unwrap();
        assert_eq!(auto.min_width(), 17);
        let m = Mat::new_rows_cols_with_default(48, 16, core::CV_8UC3, 80.into()).unwrap();
        let e = auto.run(&m, &m, &kitti(), Some((10, 30))).unwrap_err();
        assert!(e.to_string().contains("stereo.min_depth_m"), "{e}");
        for w in [17, 33, 64] {
            let m = Mat::new_rows_cols_with_default(48, w, core::CV_8UC3, 80.into()).unwrap();
            let out = auto.run(&m, &m, &kitti(), Some((10, 30))).unwrap();
            assert_eq!((out.disparity.cols(), out.disparity.rows()), (w, 48));
        }
    }

    #[test]
    fn automatic_range_follows_calibration_resolution_and_width() {
        let auto = Stereo::new(&StereoConfig::default()).unwrap();
        let c = kitti();
        // f·b = 389.3 → 129.8 px at 3 m → 144 at full resolution, 65 → 80 at half.
        assert_eq!(auto.num_disparities(&c, 1242, 1), Some(144));
        assert_eq!(auto.num_disparities(&c, 1242, 2), Some(80));
        assert!(auto.nearest_depth_m(&c, 1242, 1).unwrap() <= 3.0);
        assert!(auto.nearest_depth_m(&c, 1242, 2).unwrap() <= 3.0);
        // Twice the resolution: twice the disparities for the same nearest distance.
        let c2 = Calibration {
            fx: 1442.0,
            fy: 1442.0,
            ..c
        };
        assert_eq!(auto.num_disparities(&c2, 2484, 1), Some(272));
        assert!(auto.nearest_depth_m(&c2, 2484, 1).unwrap() <= 3.0);
        // Capped by the width and by MAX_DISPARITIES.
        assert_eq!(auto.num_disparities(&c, 100, 1), Some(96));
        assert_eq!(auto.num_disparities(&c, 100, 2), Some(48));
        assert_eq!(auto.num_disparities(&c, 33, 2), None);
        let c8 = Calibration { fx: 8000.0, ..c };
        assert_eq!(auto.num_disparities(&c8, 4000, 1), Some(MAX_DISPARITIES));
        // An explicit range stays as set.
        let fixed = Stereo::new(&StereoConfig {
            num_disparities: 128,
            ..Default::default()
        })
        .unwrap();
        assert_eq!(fixed.num_disparities(&c2, 2484, 1), Some(128));
        assert_eq!(fixed.num_disparities(&c2, 2484, 2), Some(64));
        assert!(fixed.nearest_depth_m(&c2, 2484, 1).unwrap() > 6.0);
        // Inside the band: the disparities of depths beyond band_min_depth_m (15 m).
        assert_eq!(auto.band_disparities(&c, 1242), Some(32));
        assert_eq!(auto.band_disparities(&c2, 2484), Some(64));
        assert_eq!(fixed.band_disparities(&c, 1242), Some(32));
        let whole = Stereo::new(&StereoConfig {
            band_min_depth_m: 0.0,
            ..Default::default()
        })
        .unwrap();
        assert_eq!(whole.band_disparities(&c, 1242), Some(144));
        let short = Stereo::new(&StereoConfig {
            band_min_depth_m: 1.0,
            ..Default::default()
        })
        .unwrap();
        assert_eq!(short.band_disparities(&c, 1242), Some(144));
    }

    /// A textured left image and its right view shifted by `shift` px (`right(x) = left(x + shift)`:
    /// a measured disparity of `shift` everywhere).
    fn shifted_pair(w: i32, h: i32, shift: i32) -> (Mat, Mat) {
        let mut left = Mat::new_rows_cols_with_default(h, w, core::CV_8UC1, 0.into()).unwrap();
        let mut x = 0x9e37_79b9u32;
        for v in left.data_bytes_mut().unwrap() {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            *v = (x >> 24) as u8;
        }
        let mut blurred = Mat::default();
        imgproc::gaussian_blur_def(&left, &mut blurred, Size::new(3, 3), 0.8).unwrap();
        let mut right = Mat::new_rows_cols_with_default(h, w, core::CV_8UC1, 0.into()).unwrap();
        let (src, dst) = (blurred.data_bytes().unwrap(), right.data_bytes_mut().unwrap());
        for y in 0..h as usize {
            for xr in 0..w as usize {
                let xl = xr as i32 + shift;
                if (0..w).contains(&xl) {
                    dst[y * w as usize + xr] = src[y * w as usize + xl as usize];
                }
            }
        }
        (blurred, right)
    }

    #[test]
    fn the_principal_points_offset_is_in_the_depth() {
        let s = Stereo::new(&StereoConfig::default()).unwrap();
        // A measured disparity d with Δcx gives Z = f·b / (d + Δcx), for either sign of Δcx and
        // for a measured disparity below zero (far points of a pair with Δcx > 0).
        for (shift, dcx) in [(12, 0.0), (10, 20.0), (50, -20.0), (-5, 25.0)] {
            let (l, r) = shifted_pair(360, 96, shift);
            let calib = Calibration {
                cx: 180.0,
                cy: 48.0,
                cx_right: Some(180.0 + dcx),
                ..kitti()
            };
            let out = s.run(&l, &r, &calib, None).unwrap();
            let want = calib.focal_baseline() as f32 / (shift as f32 + dcx as f32);
            let mut got: Vec<f32> = (180..330).filter_map(|x| out.depth.at(x, 48)).collect();
            assert!(got.len() > 120, "shift {shift}, Δcx {dcx}: {} depths", got.len());
            got.sort_by(f32::total_cmp);
            let median = got[got.len() / 2];
            assert!(
                (median - want).abs() < 0.02 * want,
                "shift {shift}, Δcx {dcx}: {median} m, want {want} m"
            );
        }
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
