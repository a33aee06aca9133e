//! Scene characterisation: four scores in 0..1 that tell whether SR on the far field pays.
//!
//! * **Curvature `Sκ`** — lane-marking edges in the lower part of the left image (Canny →
//!   probabilistic Hough), split into left- and right-leaning segments; the spread of their
//!   pairwise vanishing points and the change of lane angle between a near and a far band. Straight
//!   roads give one tight vanishing point and constant angles (low `Sκ`); bends and intersections
//!   scatter them (high `Sκ`). With too few lane segments to judge, `Sκ` is a neutral 0.35.
//! * **Density `Sρ`** — how crowded the scene is, from the near branch's detections: mostly their
//!   count (`0.7·(1 − e^{−n/8})`), partly the share of the image their boxes cover
//!   (`0.3·min(1, share/0.4)`; one big near car is not a crowd).
//! * **Visibility `Sv`** — grey-level contrast (std/55), brightness (penalised below 60 and above
//!   200), haze from the dark channel prior (He et al.: haze lifts the per-pixel minimum over colour
//!   channels), and, for stereo input, the share of pixels with a valid disparity.
//! * **Temporal stability `Sh`** — the share of the recent decisions with SR on, so that the
//!   decision has hysteresis instead of flickering.

use opencv::core::{self, Mat, MatTraitConst, Point, Rect, Size, Vec4i, Vector};
use opencv::imgproc;
use serde::Serialize;

use crate::frame::{Calibration, DepthMap, Detection};

/// The four scores and the measurements behind them.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SceneScores {
    pub curvature: f64,
    pub density: f64,
    pub visibility: f64,
    pub stability: f64,
    /// Lane-like segments found.
    pub lane_segments: usize,
    /// Spread of the vanishing points (share of the image width).
    pub vp_spread: f64,
    /// Change of the lane angle between the near and the far band, degrees.
    pub lane_angle_change_deg: f64,
    pub contrast: f64,
    pub brightness: f64,
    pub haze: f64,
    pub valid_depth_share: f64,
}

#[derive(Debug, thiserror::Error)]
#[error("scene: opencv: {0}")]
pub struct SceneError(#[from] opencv::Error);

fn grey(img: &Mat) -> Result<Mat, opencv::Error> {
    if img.channels() == 1 {
        return Ok(img.clone());
    }
    let mut g = Mat::default();
    imgproc::cvt_color_def(img, &mut g, imgproc::COLOR_BGR2GRAY)?;
    Ok(g)
}

/// Curvature score and its measurements: (Sκ, segments, vp spread, angle change °).
pub fn curvature(left: &Mat, calib: &Calibration) -> Result<(f64, usize, f64, f64), SceneError> {
    let g = grey(left)?;
    let (w, h) = (g.cols(), g.rows());
    let y0 = ((calib.cy as i32).max(h / 2)).min(h - 8).max(0);
    let roi = Mat::roi(&g, Rect::new(0, y0, w, h - y0))?;
    let mut blurred = Mat::default();
    imgproc::gaussian_blur_def(&roi, &mut blurred, Size::new(5, 5), 1.2)?;
    let mut edges = Mat::default();
    imgproc::canny(&blurred, &mut edges, 60.0, 160.0, 3, false)?;
    let mut lines = Vector::<Vec4i>::new();
    imgproc::hough_lines_p(&edges, &mut lines, 1.0, std::f64::consts::PI / 180.0, 30, 25.0, 8.0)?;
    // (x1, y1, x2, y2) in frame coordinates, angle from horizontal in degrees, signed slope.
    let mut left_segs = Vec::new();
    let mut right_segs = Vec::new();
    for l in lines.iter() {
        let (x1, y1, x2, y2) = (f64::from(l[0]), f64::from(l[1] + y0), f64::from(l[2]), f64::from(l[3] + y0));
        let (dx, dy) = (x2 - x1, y2 - y1);
        let angle = dy.atan2(dx).to_degrees();
        let a = angle.abs().min(180.0 - angle.abs());
        if !(20.0..=75.0).contains(&a) {
            continue;
        }
        let len = (dx * dx + dy * dy).sqrt();
        // Image y grows downwards: a left lane line rises to the right (dy/dx < 0).
        if dx * dy < 0.0 {
            left_segs.push((x1, y1, x2, y2, a, len));
        } else {
            right_segs.push((x1, y1, x2, y2, a, len));
        }
    }
    let n = left_segs.len() + right_segs.len();
    if left_segs.is_empty() || right_segs.is_empty() || n < 3 {
        return Ok((0.35, n, 0.0, 0.0));
    }
    let by_len = |v: &mut Vec<(f64, f64, f64, f64, f64, f64)>| {
        v.sort_by(|a, b| b.5.total_cmp(&a.5));
        v.truncate(12);
    };
    by_len(&mut left_segs);
    by_len(&mut right_segs);
    // Pairwise vanishing points.
    let mut vps = Vec::new();
    for l in &left_segs {
        for r in &right_segs {
            if let Some((x, y)) = intersect(l, r) {
                if y < f64::from(y0) + 10.0 && y > -f64::from(h) && x > -f64::from(w) && x < 2.0 * f64::from(w) {
                    vps.push((x, y));
                }
            }
        }
    }
    let spread = if vps.len() >= 2 {
        let mx = vps.iter().map(|p| p.0).sum::<f64>() / vps.len() as f64;
        let my = vps.iter().map(|p| p.1).sum::<f64>() / vps.len() as f64;
        let var = vps.iter().map(|p| (p.0 - mx).powi(2) + (p.1 - my).powi(2)).sum::<f64>() / vps.len() as f64;
        var.sqrt() / f64::from(w)
    } else {
        0.25
    };
    // Angle change between the near (lower) and far (upper) half of the region.
    let mid = f64::from(y0 + (h - y0) / 2);
    let band_change = |segs: &[(f64, f64, f64, f64, f64, f64)]| {
        let near: Vec<f64> = segs.iter().filter(|s| (s.1 + s.3) / 2.0 >= mid).map(|s| s.4).collect();
        let far: Vec<f64> = segs.iter().filter(|s| (s.1 + s.3) / 2.0 < mid).map(|s| s.4).collect();
        if near.is_empty() || far.is_empty() {
            return None;
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        Some((mean(&near) - mean(&far)).abs())
    };
    let changes: Vec<f64> = [band_change(&left_segs), band_change(&right_segs)].into_iter().flatten().collect();
    let change = if changes.is_empty() {
        0.0
    } else {
        changes.iter().sum::<f64>() / changes.len() as f64
    };
    let s = 0.6 * (spread / 0.15).min(1.0) + 0.4 * (change / 20.0).min(1.0);
    Ok((s.clamp(0.0, 1.0), n, spread, change))
}

fn intersect(a: &(f64, f64, f64, f64, f64, f64), b: &(f64, f64, f64, f64, f64, f64)) -> Option<(f64, f64)> {
    let (x1, y1, x2, y2) = (a.0, a.1, a.2, a.3);
    let (x3, y3, x4, y4) = (b.0, b.1, b.2, b.3);
    let d = (x1 - x2) * (y3 - y4) - (y1 - y2) * (x3 - x4);
    if d.abs() < 1e-9 {
        return None;
    }
    let t = ((x1 - x3) * (y3 - y4) - (y1 - y3) * (x3 - x4)) / d;
    Some((x1 + t * (x2 - x1), y1 + t * (y2 - y1)))
}

/// Density score from the near branch's detections.
pub fn density(dets: &[Detection], width: i32, height: i32) -> f64 {
    let n = dets.len() as f64;
    let area: f64 = dets.iter().map(|d| f64::from(d.bbox.area())).sum();
    let share = area / (f64::from(width) * f64::from(height)).max(1.0);
    (0.7 * (1.0 - (-n / 8.0).exp()) + 0.3 * (share / 0.4).min(1.0)).clamp(0.0, 1.0)
}

/// Visibility score and its measurements: (Sv, contrast, brightness, haze).
pub fn visibility(left: &Mat, valid_depth_share: Option<f64>) -> Result<(f64, f64, f64, f64), SceneError> {
    let g = grey(left)?;
    let (mut mean, mut std) = (Vector::<f64>::new(), Vector::<f64>::new());
    core::mean_std_dev(&g, &mut mean, &mut std, &core::no_array())?;
    let (m, s) = (mean.get(0)?, std.get(0)?);
    let contrast = (s / 55.0).min(1.0);
    let brightness = if m < 60.0 {
        m / 60.0
    } else if m > 200.0 {
        ((255.0 - m) / 55.0).max(0.0)
    } else {
        1.0
    };
    // Dark channel: per-pixel minimum over colour channels, then a 15×15 minimum filter.
    let haze = if left.channels() == 3 {
        let mut ch = Vector::<Mat>::new();
        core::split(left, &mut ch)?;
        let mut dark = Mat::default();
        core::min(&ch.get(0)?, &ch.get(1)?, &mut dark)?;
        let mut dark2 = Mat::default();
        core::min(&dark, &ch.get(2)?, &mut dark2)?;
        let k = imgproc::get_structuring_element(imgproc::MORPH_RECT, Size::new(15, 15), Point::new(-1, -1))?;
        let mut eroded = Mat::default();
        imgproc::erode(
            &dark2,
            &mut eroded,
            &k,
            Point::new(-1, -1),
            1,
            core::BORDER_REPLICATE,
            imgproc::morphology_default_border_value()?,
        )?;
        let dm = core::mean(&eroded, &core::no_array())?[0] / 255.0;
        ((dm - 0.25) / 0.5).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let valid = valid_depth_share.map_or(1.0, |v| (v / 0.5).min(1.0));
    let sv = 0.35 * contrast + 0.25 * brightness + 0.25 * (1.0 - haze) + 0.15 * valid;
    Ok((sv.clamp(0.0, 1.0), contrast, brightness, haze))
}

/// Temporal stability: share of the recent decisions with SR on (0.5 with no history).
pub fn stability(recent: &[bool]) -> f64 {
    if recent.is_empty() {
        return 0.5;
    }
    recent.iter().filter(|&&b| b).count() as f64 / recent.len() as f64
}

/// All four scores for a frame. `stereo` says whether the depth came from SGBM (its valid share
/// then measures how matchable the images are); `recent` are the camera's last decisions.
pub fn characterise(
    left: &Mat,
    calib: &Calibration,
    depth: &DepthMap,
    stereo: bool,
    near: &[Detection],
    recent: &[bool],
) -> Result<SceneScores, SceneError> {
    let (curv, segs, spread, change) = curvature(left, calib)?;
    let valid = depth.valid_share();
    let (vis, contrast, brightness, haze) = visibility(left, stereo.then_some(valid))?;
    Ok(SceneScores {
        curvature: curv,
        density: density(near, left.cols(), left.rows()),
        visibility: vis,
        stability: stability(recent),
        lane_segments: segs,
        vp_spread: spread,
        lane_angle_change_deg: change,
        contrast,
        brightness,
        haze,
        valid_depth_share: valid,
    })
}

/// Variants of a frame for tests and calibration: darkened, hazed, mirrored.
pub mod variants {
    use super::*;

    /// Multiplies every pixel by `factor` (< 1 darkens).
    pub fn darken(img: &Mat, factor: f64) -> Result<Mat, opencv::Error> {
        let mut out = Mat::default();
        img.convert_to(&mut out, img.typ(), factor, 0.0)?;
        Ok(out)
    }

    /// Blends towards a bright airlight: `I·(1−t) + 230·t`, the atmospheric scattering model.
    pub fn haze(img: &Mat, t: f64) -> Result<Mat, opencv::Error> {
        let mut out = Mat::default();
        img.convert_to(&mut out, img.typ(), 1.0 - t, 230.0 * t)?;
        Ok(out)
    }

    /// Left–right mirror.
    pub fn mirror(img: &Mat) -> Result<Mat, opencv::Error> {
        let mut out = Mat::default();
        core::flip(img, &mut out, 1)?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{BBox, Branch};

    #[test]
    fn density_grows_with_detections() {
        let d = |x: f32| Detection {
            bbox: BBox::new(x, 0.0, x + 50.0, 40.0),
            score: 0.5,
            class_id: 2,
            class_name: "car".into(),
            distance_m: None,
            branch: Branch::Near,
            track: None,
        };
        let few = density(&[d(0.0)], 1242, 375);
        let many = density(&(0..10).map(|i| d(i as f32 * 60.0)).collect::<Vec<_>>(), 1242, 375);
        assert!(density(&[], 1242, 375) == 0.0 && few > 0.0 && many > few, "{few} {many}");
    }

    #[test]
    fn stability_is_the_recent_on_share() {
        assert_eq!(stability(&[]), 0.5);
        assert_eq!(stability(&[true, true, false, true]), 0.75);
    }
}
