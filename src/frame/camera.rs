//! The two cameras of an unrectified stereo pair, each as ROS `sensor_msgs/CameraInfo` describes
//! it: the raw image's intrinsics `K`, its lens distortion `D` (by model), the rotation `R` into
//! the rectified frame and the rectified image's projection `P`. OpenCV's `stereoRectify` gives
//! the same four per camera (`R1`/`P1`, `R2`/`P2`), so every calibration with K/D/R/T ends here.
//!
//! [`StereoCameras::validate`] refuses what no rectification can use, naming the field; the
//! rectified pair's [`Calibration`] follows from the projections
//! ([`StereoCameras::rectified_calibration`]). The maps themselves are `stages::rectify`'s.

use serde::{Deserialize, Serialize};

use crate::frame::{Calibration, MAX_BASELINE_M, MAX_FOCAL_PX};

/// Why a camera model cannot be used; the message names the camera and the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {detail}")]
pub struct CameraError {
    /// `left.K`, `right.distortion_model`, … (or the reader's own name for it).
    pub field: String,
    pub detail: String,
}

impl CameraError {
    pub fn new(field: impl Into<String>, detail: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            detail: detail.into(),
        }
    }
}

/// A lens distortion model, by its ROS name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DistortionModel {
    /// Brown–Conrady: `k1 k2 p1 p2 [k3]` (OpenCV's default model).
    PlumbBob,
    /// OpenCV's rational model: `k1 k2 p1 p2 k3 k4 k5 k6` (+ thin prism `s1..s4`, + tilt `τx τy`).
    RationalPolynomial,
    /// Fisheye (OpenCV's `cv::fisheye`, Kannala–Brandt): `k1 k2 k3 k4`.
    Equidistant,
}

impl DistortionModel {
    /// The model `name` stands for: the ROS names, and the usual aliases (`radtan`, `fisheye`).
    /// An unknown name is refused naming it and the field it came from.
    pub fn parse(field: &str, name: &str) -> Result<Self, CameraError> {
        Ok(match name.trim().to_ascii_lowercase().as_str() {
            "" | "plumb_bob" | "radtan" | "radial-tangential" | "brown" => Self::PlumbBob,
            "rational_polynomial" | "rational" => Self::RationalPolynomial,
            "equidistant" | "fisheye" | "kannala_brandt" => Self::Equidistant,
            other => {
                return Err(CameraError::new(
                    field,
                    format!("unknown distortion model {other:?} (plumb_bob, rational_polynomial or equidistant)"),
                ))
            }
        })
    }

    pub fn as_str(&self) -> &'static str {
        match self {
            Self::PlumbBob => "plumb_bob",
            Self::RationalPolynomial => "rational_polynomial",
            Self::Equidistant => "equidistant",
        }
    }

    /// The coefficient counts the model takes (an empty `D` means no distortion with any model).
    pub fn counts(&self) -> &'static [usize] {
        match self {
            Self::PlumbBob => &[4, 5],
            Self::RationalPolynomial => &[8, 12, 14],
            Self::Equidistant => &[4],
        }
    }

    /// The model OpenCV's plain `distCoeffs` of `n` values stand for (4/5: plumb_bob, 8/12/14:
    /// rational); `None` for other counts.
    pub fn of_count(n: usize) -> Option<Self> {
        match n {
            0 | 4 | 5 => Some(Self::PlumbBob),
            8 | 12 | 14 => Some(Self::RationalPolynomial),
            _ => None,
        }
    }
}

/// One camera of a pair: raw intrinsics, distortion, rectifying rotation and rectified projection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraModel {
    /// The image size the model is for.
    pub width: u32,
    pub height: u32,
    /// 3×3 intrinsics of the raw image, row-major.
    pub k: [f64; 9],
    pub model: DistortionModel,
    /// Distortion coefficients in OpenCV's order (empty = none).
    pub d: Vec<f64>,
    /// 3×3 rotation from the camera into the rectified frame, row-major.
    pub r: [f64; 9],
    /// 3×4 projection of the rectified image, row-major.
    pub p: [f64; 12],
}

const IDENTITY: [f64; 9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

fn det3(m: &[f64; 9]) -> f64 {
    m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6]) + m[2] * (m[3] * m[7] - m[4] * m[6])
}

impl CameraModel {
    /// A camera whose images are already rectified: `K` the projection's left 3×3, no
    /// distortion, `R` the identity.
    pub fn rectified(width: u32, height: u32, p: [f64; 12]) -> Self {
        Self {
            width,
            height,
            k: [p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]],
            model: DistortionModel::PlumbBob,
            d: Vec::new(),
            r: IDENTITY,
            p,
        }
    }

    /// Checks one camera; `side` (`left`, `right`) prefixes the field names.
    pub fn validate(&self, side: &str) -> Result<(), CameraError> {
        let f = |name: &str| format!("{side}.{name}");
        if self.width == 0 || self.height == 0 {
            return Err(CameraError::new(
                f("size"),
                format!("{}x{} is not an image size", self.width, self.height),
            ));
        }
        let k = &self.k;
        if k.iter().any(|v| !v.is_finite()) {
            return Err(CameraError::new(f("K"), "has non-finite values"));
        }
        let det = det3(k);
        if det == 0.0 || k[0] == 0.0 || k[4] == 0.0 {
            return Err(CameraError::new(
                f("K"),
                format!(
                    "is singular (determinant {det:e}, fx = {}, fy = {}; an uncalibrated camera has K all zero)",
                    k[0], k[4]
                ),
            ));
        }
        if !(k[0] > 0.0 && k[4] > 0.0) {
            return Err(CameraError::new(f("K"), format!("fx = {} and fy = {} must be > 0", k[0], k[4])));
        }
        if k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || (k[8] - 1.0).abs() > 1e-9 {
            return Err(CameraError::new(
                f("K"),
                "is not a camera matrix (rows 2 and 3 must be [0 fy cy] and [0 0 1])",
            ));
        }
        if k[0] > MAX_FOCAL_PX || k[4] > MAX_FOCAL_PX {
            return Err(CameraError::new(
                f("K"),
                format!("focal length {:e} is not plausible (at most {MAX_FOCAL_PX:e})", k[0].max(k[4])),
            ));
        }
        if self.d.iter().any(|v| !v.is_finite()) {
            return Err(CameraError::new(f("D"), "has non-finite values"));
        }
        if !self.d.is_empty() && !self.model.counts().contains(&self.d.len()) {
            return Err(CameraError::new(
                f("D"),
                format!(
                    "{} coefficients; {} takes {:?}",
                    self.d.len(),
                    self.model.as_str(),
                    self.model.counts()
                ),
            ));
        }
        let r = &self.r;
        if r.iter().any(|v| !v.is_finite()) {
            return Err(CameraError::new(f("R"), "has non-finite values"));
        }
        // R·Rᵀ = I and det R = +1: a rotation.
        let mut off = 0.0f64;
        for i in 0..3 {
            for j in 0..3 {
                let dot: f64 = (0..3).map(|c| r[i * 3 + c] * r[j * 3 + c]).sum();
                off = off.max((dot - if i == j { 1.0 } else { 0.0 }).abs());
            }
        }
        if off > 1e-3 || (det3(r) - 1.0).abs() > 1e-3 {
            return Err(CameraError::new(
                f("R"),
                format!("is not a rotation (R·Rᵀ is off the identity by {off:.2e}, det {:.4})", det3(r)),
            ));
        }
        let p = &self.p;
        if p.iter().any(|v| !v.is_finite()) {
            return Err(CameraError::new(f("P"), "has non-finite values"));
        }
        if !(p[0] > 0.0 && p[5] > 0.0) {
            return Err(CameraError::new(
                f("P"),
                format!("fx' = {} and fy' = {} must be > 0 (an uncalibrated camera?)", p[0], p[5]),
            ));
        }
        if p[4] != 0.0 || p[8] != 0.0 || p[9] != 0.0 || (p[10] - 1.0).abs() > 1e-9 || p[11] != 0.0 {
            return Err(CameraError::new(
                f("P"),
                "is not a rectified projection (rows 2 and 3 must be [0 fy' cy' Ty] and [0 0 1 0])",
            ));
        }
        Ok(())
    }

    /// Whether the raw image differs from the rectified one: a distortion, a rotation, or
    /// intrinsics other than the projection's.
    pub fn needs_remap(&self) -> bool {
        let p3 = [
            self.p[0], self.p[1], self.p[2], self.p[4], self.p[5], self.p[6], self.p[8], self.p[9], self.p[10],
        ];
        let scale = self.k[0].abs().max(1.0);
        self.d.iter().any(|&v| v != 0.0)
            || self.r.iter().zip(IDENTITY).any(|(a, b)| (a - b).abs() > 1e-9)
            || self.k.iter().zip(p3).any(|(a, b)| (a - b).abs() > 1e-9 * scale)
    }
}

/// The two cameras of a pair.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StereoCameras {
    pub left: CameraModel,
    pub right: CameraModel,
}

impl StereoCameras {
    /// Checks both cameras and that they make one rectified pair: one image size, one focal
    /// length and one row of principal points in the rectified images, a positive baseline.
    pub fn validate(&self) -> Result<(), CameraError> {
        self.left.validate("left")?;
        self.right.validate("right")?;
        let (l, r) = (&self.left, &self.right);
        if (l.width, l.height) != (r.width, r.height) {
            return Err(CameraError::new(
                "right.size",
                format!("{}x{} differs from the left camera's {}x{}", r.width, r.height, l.width, l.height),
            ));
        }
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-6 * a.abs().max(b.abs()).max(1.0);
        for (name, i) in [("fx'", 0), ("fy'", 5), ("cy'", 6)] {
            if !close(l.p[i], r.p[i]) {
                return Err(CameraError::new(
                    "right.P",
                    format!(
                        "{name} = {} differs from the left's {} (the rectified images of a pair share the focal length and the rows)",
                        r.p[i], l.p[i]
                    ),
                ));
            }
        }
        let b = self.baseline_m();
        if !(b.is_finite() && b > 0.0) {
            return Err(CameraError::new(
                "right.P",
                format!(
                    "baseline −(P_right[0,3] − P_left[0,3]) / fx' = {b} m is not positive (the right camera's P[0,3] is −fx'·baseline)"
                ),
            ));
        }
        if b > MAX_BASELINE_M {
            return Err(CameraError::new(
                "right.P",
                format!("baseline {b:e} m is not plausible (at most {MAX_BASELINE_M:e})"),
            ));
        }
        Ok(())
    }

    /// `(P_left[0,3] − P_right[0,3]) / fx'`, metres.
    pub fn baseline_m(&self) -> f64 {
        (self.left.p[3] - self.right.p[3]) / self.right.p[0]
    }

    /// The rectified pair's calibration: the left projection's fx, fy, cx, cy, the baseline and
    /// the right projection's cx.
    pub fn rectified_calibration(&self) -> Calibration {
        let p = &self.left.p;
        Calibration {
            fx: p[0],
            fy: p[5],
            cx: p[2],
            cy: p[6],
            baseline_m: self.baseline_m(),
            cx_right: Calibration::right_cx(p[2], self.right.p[2]),
        }
    }

    /// Whether the images need remapping before stereo (either camera's
    /// [`CameraModel::needs_remap`]).
    pub fn needs_remap(&self) -> bool {
        self.left.needs_remap() || self.right.needs_remap()
    }

    /// The image size both cameras are for.
    pub fn size(&self) -> (u32, u32) {
        (self.left.width, self.left.height)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// KITTI odometry 00's rectified cameras, the left one distorted and turned a little.
    pub(crate) fn cameras() -> StereoCameras {
        let p = |tx: f64| [718.856, 0.0, 607.1928, tx, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0];
        let mut left = CameraModel::rectified(1241, 376, p(0.0));
        left.d = vec![-0.2, 0.05, 0.001, -0.0005, 0.0];
        let (c, s) = (0.01f64.cos(), 0.01f64.sin());
        left.r = [c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c];
        StereoCameras {
            left,
            right: CameraModel::rectified(1241, 376, p(-386.1448)),
        }
    }

    #[test]
    fn a_valid_pair_gives_its_rectified_calibration() {
        let c = cameras();
        c.validate().unwrap();
        assert!(c.needs_remap() && c.left.needs_remap() && !c.right.needs_remap());
        let r = c.rectified_calibration();
        assert!((r.baseline_m - 386.1448 / 718.856).abs() < 1e-12);
        assert_eq!((r.fx, r.cx, r.cy, r.cx_right), (718.856, 607.1928, 185.2157, None));
        assert_eq!(r.disparity_offset_px(), 0.0);
    }

    /// A change to valid cameras and the field it must be refused for.
    type Case = (Box<dyn Fn(&mut StereoCameras)>, &'static str);

    #[test]
    fn bad_cameras_are_refused_naming_the_field() {
        let cases: Vec<Case> = vec![
            (Box::new(|c| c.left.k[0] = 0.0), "left.K"),
            (Box::new(|c| c.left.k[4] = f64::NAN), "left.K"),
            (
                Box::new(|c| c.right.k = [700.0, 0.0, 600.0, 0.0, 700.0, 180.0, 0.0, 0.0, 0.0]),
                "right.K",
            ),
            // Singular: an uncalibrated camera's K is all zero.
            (Box::new(|c| c.left.k = [0.0; 9]), "left.K"),
            (Box::new(|c| c.left.d = vec![0.1, 0.0, 0.0]), "left.D"),
            (Box::new(|c| c.right.d = vec![f64::INFINITY; 5]), "right.D"),
            (Box::new(|c| c.left.r[0] = 2.0), "left.R"),
            (Box::new(|c| c.left.p[0] = -1.0), "left.P"),
            (Box::new(|c| c.right.width = 1242), "right.size"),
            (Box::new(|c| c.right.p[6] = 190.0), "right.P"),
            (Box::new(|c| c.right.p[3] = 0.0), "right.P"),
            (Box::new(|c| c.right.p[3] = 386.0), "right.P"),
            (Box::new(|c| c.right.p[3] = f64::NAN), "right.P"),
        ];
        for (change, field) in cases {
            let mut c = cameras();
            change(&mut c);
            let e = c.validate().unwrap_err();
            assert_eq!(e.field, field, "{e}");
        }
        let mut c = cameras();
        c.left.k = [0.0; 9];
        assert!(c.validate().unwrap_err().detail.starts_with("is singular"));
    }

    #[test]
    fn distortion_models_by_name_and_count() {
        assert_eq!(DistortionModel::parse("d", "plumb_bob").unwrap(), DistortionModel::PlumbBob);
        assert_eq!(DistortionModel::parse("d", "Fisheye").unwrap(), DistortionModel::Equidistant);
        let e = DistortionModel::parse("left.distortion_model", "kannala_brandt8").unwrap_err();
        assert_eq!(e.field, "left.distortion_model");
        assert!(e.detail.contains("\"kannala_brandt8\""), "{e}");
        assert_eq!(DistortionModel::of_count(5), Some(DistortionModel::PlumbBob));
        assert_eq!(DistortionModel::of_count(14), Some(DistortionModel::RationalPolynomial));
        assert_eq!(DistortionModel::of_count(6), None);
    }
}
