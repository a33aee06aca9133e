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
//!
//! Curvature and visibility read the frame shrunk by a whole factor to at most [`WORK_WIDTH`]
//! pixels wide, their pixel settings in proportion to the width: the same measurement at any
//! camera resolution, at a fraction of the full frame's cost (the gate decides on the near
//! detector's thread, between its pass and the far calls).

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

/// The scene scores read the frame shrunk by a whole factor to at most this many pixels wide (a
/// KITTI frame, 1242 px, at half its size): lane edges and image statistics survive.
pub const WORK_WIDTH: i32 = 640;

/// The width the Hough settings and the dark channel's window are given at (KITTI's).
const REFERENCE_WIDTH: f64 = 1242.0;

/// The frame as the scene scores read it: shrunk by `factor` (area filter), in colour and grey.
struct Working {
    image: Mat,
    grey: Mat,
    factor: i32,
}

impl Working {
    fn of(left: &Mat) -> Result<Working, opencv::Error> {
        let factor = ((left.cols() + WORK_WIDTH - 1) / WORK_WIDTH).max(1);
        let image = if factor > 1 {
            let mut small = Mat::default();
            let f = 1.0 / f64::from(factor);
            imgproc::resize(left, &mut small, Size::new(0, 0), f, f, imgproc::INTER_AREA)?;
            small
        } else {
            left.clone()
        };
        let grey = grey(&image)?;
        Ok(Working { image, grey, factor })
    }

    /// The working image's width over [`REFERENCE_WIDTH`]: what pixel settings given at the
    /// reference width scale by.
    fn relative_width(&self) -> f64 {
        f64::from(self.grey.cols()) / REFERENCE_WIDTH
    }

    /// A working-image pixel's centre in frame pixels.
    fn to_frame(&self, v: i32) -> f64 {
        (f64::from(v) + 0.5) * f64::from(self.factor) - 0.5
    }
}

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
    curvature_of(&Working::of(left)?, left.cols(), left.rows(), calib)
}

/// [`curvature`] on the working image of a `w`×`h` frame: lane segments below the horizon (the
/// principal point's row, at least the lower half), with Hough settings of 30 votes, 25 px long
/// and gaps up to 8 px at [`REFERENCE_WIDTH`], in proportion at the working width.
fn curvature_of(work: &Working, w: i32, h: i32, calib: &Calibration) -> Result<(f64, usize, f64, f64), SceneError> {
    let g = &work.grey;
    let y0 = ((calib.cy as i32).max(h / 2)).min(h - 8).max(0);
    let top = (y0 / work.factor).min(g.rows() - 1).max(0);
    let roi = Mat::roi(g, Rect::new(0, top, g.cols(), g.rows() - top))?;
    let mut blurred = Mat::default();
    imgproc::gaussian_blur_def(&roi, &mut blurred, Size::new(5, 5), 1.2)?;
    let mut edges = Mat::default();
    imgproc::canny(&blurred, &mut edges, 60.0, 160.0, 3, false)?;
    let r = work.relative_width();
    let mut lines = Vector::<Vec4i>::new();
    imgproc::hough_lines_p(
        &edges,
        &mut lines,
        1.0,
        std::f64::consts::PI / 180.0,
        (30.0 * r).round().max(2.0) as i32,
        25.0 * r,
        8.0 * r,
    )?;
    // (x1, y1, x2, y2) in frame coordinates, angle from horizontal in degrees, signed slope.
    let mut left_segs = Vec::new();
    let mut right_segs = Vec::new();
    for l in lines.iter() {
        let (x1, y1, x2, y2) = (
            work.to_frame(l[0]),
            work.to_frame(l[1] + top),
            work.to_frame(l[2]),
            work.to_frame(l[3] + top),
        );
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
    visibility_of(&Working::of(left)?, valid_depth_share)
}

/// [`visibility`] on the working image.
fn visibility_of(work: &Working, valid_depth_share: Option<f64>) -> Result<(f64, f64, f64, f64), SceneError> {
    let (mut mean, mut std) = (Vector::<f64>::new(), Vector::<f64>::new());
    core::mean_std_dev(&work.grey, &mut mean, &mut std, &core::no_array())?;
    let (m, s) = (mean.get(0)?, std.get(0)?);
    let contrast = (s / 55.0).min(1.0);
    let brightness = if m < 60.0 {
        m / 60.0
    } else if m > 200.0 {
        ((255.0 - m) / 55.0).max(0.0)
    } else {
        1.0
    };
    // Dark channel: per-pixel minimum over colour channels, then a minimum filter of 15×15 px at
    // the reference width (an odd side in proportion at the working width).
    let img = &work.image;
    let haze = if img.channels() == 3 {
        let mut ch = Vector::<Mat>::new();
        core::split(img, &mut ch)?;
        let mut dark = Mat::default();
        core::min(&ch.get(0)?, &ch.get(1)?, &mut dark)?;
        let mut dark2 = Mat::default();
        core::min(&dark, &ch.get(2)?, &mut dark2)?;
        let side = 2 * (7.5 * work.relative_width()).round().max(1.0) as i32 + 1;
        let k = imgproc::get_structuring_element(imgproc::MORPH_RECT, Size::new(side, side), Point::new(-1, -1))?;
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
    let work = Working::of(left)?;
    let (curv, segs, spread, change) = curvature_of(&work, left.cols(), left.rows(), calib)?;
    let valid = depth.valid_share();
    let (vis, contrast, brightness, haze) = visibility_of(&work, stereo.then_some(valid))?;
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

    /// A synthetic road at `w`×`h` (KITTI's geometry scaled): a grey image with lane markings
    /// that converge to (w/2, 0.47 h), bent sideways by `bend` (share of the width at the top).
    fn road(w: i32, h: i32, bend: f64) -> Mat {
        let mut img = Mat::new_rows_cols_with_default(h, w, core::CV_8UC3, core::Scalar::all(90.0)).unwrap();
        let (vx, vy) = (f64::from(w) / 2.0, 0.47 * f64::from(h));
        for bottom in [0.05, 0.3, 0.7, 0.95] {
            let x0 = bottom * f64::from(w);
            let pts: Vector<Point> = (0..=20)
                .map(|i| {
                    let t = f64::from(i) / 20.0 * 0.9;
                    let x = x0 + (vx - x0) * t + bend * f64::from(w) * t * t;
                    let y = f64::from(h) + (vy - f64::from(h)) * t;
                    Point::new(x.round() as i32, y.round() as i32)
                })
                .collect();
            let thick = (f64::from(w) / 250.0).round().max(1.0) as i32;
            imgproc::polylines(&mut img, &pts, false, core::Scalar::all(250.0), thick, imgproc::LINE_AA, 0).unwrap();
        }
        img
    }

    /// At any camera resolution (KITTI's size, half of it, a 1920-px camera) a straight road
    /// scores low and a bend clearly higher.
    #[test]
    fn curvature_is_low_on_a_straight_road_and_rises_on_a_bend_at_any_resolution() {
        for (w, h) in [(1242, 375), (621, 188), (1920, 580)] {
            let calib = Calibration {
                fx: 721.5 * f64::from(w) / 1242.0,
                fy: 721.5 * f64::from(w) / 1242.0,
                cx: f64::from(w) / 2.0,
                cy: 0.47 * f64::from(h),
                baseline_m: 0.54,
                cx_right: None,
            };
            let (straight, segs, _, _) = curvature(&road(w, h, 0.0), &calib).unwrap();
            let (bent, bent_segs, _, change) = curvature(&road(w, h, 0.25), &calib).unwrap();
            eprintln!("{w}x{h}: straight Sκ {straight:.3} ({segs} segments), bent {bent:.3} ({bent_segs}, angle change {change:.1}°)");
            assert!(segs >= 3 && bent_segs >= 3, "{w}x{h}: segments {segs} / {bent_segs}");
            // The neutral score (too few lanes to judge) is 0.35: a straight road is clearly below.
            assert!(straight < 0.3, "{w}x{h}: straight road {straight}");
            assert!(
                bent > straight + 0.2 && change > 5.0,
                "{w}x{h}: bend {bent} (angle change {change}°) vs {straight}"
            );
        }
    }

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
