//! Calibrations in YAML, XML or JSON, parsed by OpenCV's own `cv::FileStorage`:
//!
//! - ROS `camera_info` YAML (`camera_calibration_parsers`, one file per camera): `image_width`,
//!   `image_height`, `camera_matrix`, `distortion_model`, `distortion_coefficients`,
//!   `rectification_matrix`, `projection_matrix` (each matrix a map of `rows`, `cols`, `data`);
//! - OpenCV stereo calibrations as `stereoCalibrate`/`stereoRectify` users write them
//!   (`cv::FileStorage` matrices): `K1 D1 K2 D2` (also `M1`/`cameraMatrix1`, `distCoeffs1`) with
//!   `R T` (rectified here by OpenCV's `stereoRectify`) or with `R1 R2 P1 P2`; or, for a rectified
//!   pair, `P1 P2` or `Q` alone. The image size from `image_width`/`image_height`, `imageSize`
//!   (`[w, h]`) or `width`/`height`.
//!
//! YAML without OpenCV's `%YAML:1.0` directive (as ROS writes it) gets one before parsing.

use opencv::core::{FileNode, FileNodeTraitConst, FileStorage, FileStorageTraitConst, FileStorage_MEMORY, FileStorage_READ};

use crate::calibration::{rectify_error, CalibError};
use crate::frame::camera::{CameraModel, DistortionModel, StereoCameras};
use crate::frame::Calibration;
use crate::stages::rectify::{stereo_rectify, values_f64};

/// Keys of an OpenCV stereo calibration (any of them marks a header-less YAML file as one).
pub const STEREO_KEYS: &[&str] = &["K1", "M1", "cameraMatrix1", "D1", "distCoeffs1", "R1", "P1", "Q"];

const K1: &[&str] = &["K1", "M1", "cameraMatrix1", "camera_matrix_1"];
const K2: &[&str] = &["K2", "M2", "cameraMatrix2", "camera_matrix_2"];
const D1: &[&str] = &["D1", "distCoeffs1", "dist_coeffs_1"];
const D2: &[&str] = &["D2", "distCoeffs2", "dist_coeffs_2"];

/// An opened document.
pub struct Document {
    fs: FileStorage,
}

/// The ROS name of a camera field (`left.K` → `camera_matrix`), for messages.
pub fn ros_name(field: &str) -> Option<String> {
    let (_, f) = field.split_once('.')?;
    Some(
        match f {
            "K" => "camera_matrix",
            "D" => "distortion_coefficients",
            "R" => "rectification_matrix",
            "P" => "projection_matrix",
            "size" => "image_width/image_height",
            "distortion_model" => "distortion_model",
            _ => return None,
        }
        .to_string(),
    )
}

/// The OpenCV name of a camera field (`right.P` → `P2`).
fn opencv_name(field: &str) -> Option<String> {
    let (side, f) = field.split_once('.')?;
    let n = if side == "left" { 1 } else { 2 };
    Some(match f {
        "K" => format!("K{n}"),
        "D" => format!("D{n}"),
        "R" => format!("R{n}"),
        "P" => format!("P{n}"),
        "size" => "image size".to_string(),
        _ => return None,
    })
}

impl Document {
    /// Parses `text` (the file `path`).
    pub fn open(path: &str, text: &str) -> Result<Self, CalibError> {
        let t = text.trim_start_matches('\u{feff}').trim_start();
        let is_yaml = !(t.starts_with('<') || t.starts_with('{'));
        let owned;
        let content = if is_yaml && !t.starts_with("%YAML") {
            owned = format!("%YAML:1.0\n{t}");
            owned.as_str()
        } else {
            t
        };
        let fs = FileStorage::new(content, FileStorage_READ | FileStorage_MEMORY, "")
            .map_err(|e| CalibError::file(path, format!("not readable by cv::FileStorage: {}", e.message)))?;
        match fs.is_opened() {
            Ok(true) => Ok(Self { fs }),
            _ => Err(CalibError::file(path, "not readable by cv::FileStorage")),
        }
    }

    /// The first of `names` the document has.
    fn node(&self, names: &[&str]) -> Option<(String, FileNode)> {
        names.iter().find_map(|n| {
            let node = self.fs.get(n).ok()?;
            (!node.empty().unwrap_or(true) && !node.is_none().unwrap_or(true)).then(|| (n.to_string(), node))
        })
    }

    /// A ROS camera_info file has `camera_matrix` and `projection_matrix`.
    pub fn is_ros_camera_info(&self) -> bool {
        self.node(&["camera_matrix"]).is_some() && self.node(&["projection_matrix"]).is_some()
    }

    fn numbers(&self, path: &str, names: &[&str]) -> Result<Option<(String, Vec<f64>)>, CalibError> {
        match self.node(names) {
            None => Ok(None),
            Some((name, node)) => {
                let v = numbers(&node).map_err(|d| CalibError::file(path, format!("{name}: {d}")))?;
                Ok(Some((name, v)))
            }
        }
    }

    /// Exactly `n` numbers under one of `names`; `None` when absent.
    fn fixed<const N: usize>(&self, path: &str, names: &[&str], what: &str) -> Result<Option<[f64; N]>, CalibError> {
        let Some((name, v)) = self.numbers(path, names)? else {
            return Ok(None);
        };
        if v.len() != N {
            return Err(CalibError::file(path, format!("{name}: {} values, expected {N} ({what})", v.len())));
        }
        let mut a = [0.0; N];
        a.copy_from_slice(&v);
        Ok(Some(a))
    }

    fn required<const N: usize>(&self, path: &str, names: &[&str], what: &str) -> Result<[f64; N], CalibError> {
        self.fixed::<N>(path, names, what)?
            .ok_or_else(|| CalibError::file(path, format!("{}: missing ({what})", names[0])))
    }

    fn int(&self, path: &str, name: &str) -> Result<Option<u32>, CalibError> {
        let Some((_, node)) = self.node(&[name]) else {
            return Ok(None);
        };
        let v = node
            .real()
            .ok()
            .filter(|v| v.is_finite() && *v >= 1.0 && v.fract() == 0.0 && *v <= f64::from(u32::MAX));
        v.map(|v| Some(v as u32))
            .ok_or_else(|| CalibError::file(path, format!("{name}: is not an image size in pixels (a positive integer)")))
    }

    fn string(&self, name: &str) -> Option<String> {
        self.node(&[name]).and_then(|(_, n)| n.to_string().ok())
    }

    /// The image size: `image_width`/`image_height`, `width`/`height`, or `imageSize` `[w, h]`.
    fn size(&self, path: &str) -> Result<Option<(u32, u32)>, CalibError> {
        for (w, h) in [("image_width", "image_height"), ("width", "height")] {
            match (self.int(path, w)?, self.int(path, h)?) {
                (Some(w), Some(h)) => return Ok(Some((w, h))),
                (None, None) => {}
                (Some(_), None) => return Err(CalibError::file(path, format!("{h}: missing ({w} is given)"))),
                (None, Some(_)) => return Err(CalibError::file(path, format!("{w}: missing ({h} is given)"))),
            }
        }
        if let Some((name, v)) = self.numbers(path, &["imageSize", "image_size"])? {
            return match v.as_slice() {
                [w, h] if *w >= 1.0 && *h >= 1.0 && w.fract() == 0.0 && h.fract() == 0.0 => Ok(Some((*w as u32, *h as u32))),
                _ => Err(CalibError::file(path, format!("{name}: {v:?} is not [width, height]"))),
            };
        }
        Ok(None)
    }

    /// One camera of a ROS camera_info file (checked on its own; `side` names it).
    pub fn ros_camera(&self, path: &str, side: &str) -> Result<CameraModel, CalibError> {
        let (width, height) = match (self.int(path, "image_width")?, self.int(path, "image_height")?) {
            (Some(w), Some(h)) => (w, h),
            (None, _) => return Err(CalibError::file(path, "image_width: missing")),
            (_, None) => return Err(CalibError::file(path, "image_height: missing")),
        };
        let k = self.required::<9>(path, &["camera_matrix"], "3×3, row-major")?;
        let model = DistortionModel::parse("distortion_model", &self.string("distortion_model").unwrap_or_default())
            .map_err(|e| CalibError::file(path, e.to_string()))?;
        let d = self
            .numbers(path, &["distortion_coefficients"])?
            .map(|(_, v)| v)
            .unwrap_or_default();
        let r = self
            .fixed::<9>(path, &["rectification_matrix"], "3×3, row-major")?
            .unwrap_or([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        let p = self.required::<12>(path, &["projection_matrix"], "3×4, row-major")?;
        let camera = CameraModel {
            width,
            height,
            k,
            model,
            d,
            r,
            p,
        };
        camera.validate(side).map_err(|e| super::camera_error(path, e, &ros_name))?;
        Ok(camera)
    }

    /// An OpenCV stereo calibration: the rectified camera, the image size and the raw cameras
    /// (when K1 and K2 are given). `size_hint` (the images') serves where the file has none.
    #[allow(clippy::type_complexity)]
    pub fn opencv_stereo(
        &self,
        path: &str,
        size_hint: Option<(u32, u32)>,
    ) -> Result<(Calibration, Option<(u32, u32)>, Option<StereoCameras>), CalibError> {
        let size = self.size(path)?;
        let k1 = self.fixed::<9>(path, K1, "3×3 camera matrix")?;
        let k2 = self.fixed::<9>(path, K2, "3×3 camera matrix")?;
        let p1 = self.fixed::<12>(path, &["P1"], "3×4 rectified projection")?;
        let p2 = self.fixed::<12>(path, &["P2"], "3×4 rectified projection")?;
        let names = |f: &str| opencv_name(f);
        match (k1, k2) {
            (Some(k1), Some(k2)) => {
                let d1 = self.numbers(path, D1)?.map(|(_, v)| v).unwrap_or_default();
                let d2 = self.numbers(path, D2)?.map(|(_, v)| v).unwrap_or_default();
                let model = match self.string("distortion_model") {
                    Some(m) => DistortionModel::parse("distortion_model", &m).map_err(|e| CalibError::file(path, e.to_string()))?,
                    None => DistortionModel::of_count(d1.len().max(d2.len())).ok_or_else(|| {
                        CalibError::file(
                            path,
                            format!(
                                "D1/D2: {} and {} coefficients name no distortion model (4/5: plumb_bob, 8/12/14: rational_polynomial; fisheye: set distortion_model: equidistant)",
                                d1.len(),
                                d2.len()
                            ),
                        )
                    })?,
                };
                let (width, height) = size.or(size_hint).ok_or_else(|| {
                    CalibError::file(
                        path,
                        "image size: missing (image_width/image_height or imageSize); the raw cameras' maps need it",
                    )
                })?;
                let r1 = self.fixed::<9>(path, &["R1"], "3×3 rectifying rotation")?;
                let r2 = self.fixed::<9>(path, &["R2"], "3×3 rectifying rotation")?;
                let cameras = match (r1, r2, p1, p2) {
                    (Some(r1), Some(r2), Some(p1), Some(p2)) => {
                        let cam = |k, d: Vec<f64>, r, p| CameraModel {
                            width,
                            height,
                            k,
                            model,
                            d,
                            r,
                            p,
                        };
                        let c = StereoCameras {
                            left: cam(k1, d1, r1, p1),
                            right: cam(k2, d2, r2, p2),
                        };
                        c.validate().map_err(|e| super::camera_error(path, e, &names))?;
                        c
                    }
                    _ => {
                        let r = self.fixed::<9>(path, &["R"], "3×3 rotation of the right camera")?;
                        let t = self.fixed::<3>(path, &["T"], "translation of the right camera, metres")?;
                        let (Some(r), Some(t)) = (r, t) else {
                            return Err(CalibError::file(
                                path,
                                "R/T: missing: K1 and K2 need either R and T (stereoCalibrate's pose of the right camera) or R1, R2, P1 and P2 (stereoRectify's) to rectify with",
                            ));
                        };
                        stereo_rectify(width, height, model, k1, &d1, k2, &d2, r, t).map_err(|e| rectify_error(path, e, &names))?
                    }
                };
                Ok((cameras.rectified_calibration(), Some((width, height)), Some(cameras)))
            }
            (Some(_), None) => Err(CalibError::file(path, "K2: missing (K1 is given: the right camera's matrix)")),
            (None, Some(_)) => Err(CalibError::file(path, "K1: missing (K2 is given: the left camera's matrix)")),
            (None, None) => {
                if let (Some(p1), Some(p2)) = (p1, p2) {
                    // A rectified pair: the projections alone, checked as a pair of cameras.
                    let (w, h) = size.or(size_hint).unwrap_or((1, 1));
                    let c = StereoCameras {
                        left: CameraModel::rectified(w, h, p1),
                        right: CameraModel::rectified(w, h, p2),
                    };
                    c.validate().map_err(|e| super::camera_error(path, e, &names))?;
                    return Ok((c.rectified_calibration(), size, None));
                }
                if let Some(q) = self.fixed::<16>(path, &["Q"], "4×4 disparity-to-depth matrix")? {
                    return Ok((from_q(path, &q)?, size, None));
                }
                Err(CalibError::file(
                    path,
                    "K1/K2: missing: an OpenCV stereo calibration needs K1 D1 K2 D2 with R T or R1 R2 P1 P2, or P1 P2 (or Q) of a rectified pair",
                ))
            }
        }
    }
}

/// The rectified pair of OpenCV's `Q = [1 0 0 −cx; 0 1 0 −cy; 0 0 0 f; 0 0 −1/Tx (cx − cx')/Tx]`
/// (`Tx = −baseline`).
fn from_q(path: &str, q: &[f64; 16]) -> Result<Calibration, CalibError> {
    let f = q[11];
    let inv_tx = -q[14];
    if !(f > 0.0 && inv_tx.is_finite() && inv_tx != 0.0) {
        return Err(CalibError::file(
            path,
            format!("Q: f = Q[2,3] = {f} and −1/Tx = Q[3,2] = {} give no camera and baseline", q[14]),
        ));
    }
    let tx = 1.0 / inv_tx;
    let (cx, cy) = (-q[3], -q[7]);
    Ok(Calibration {
        fx: f,
        fy: f,
        cx,
        cy,
        baseline_m: -tx,
        cx_right: Calibration::right_cx(cx, cx - q[15] * tx),
    })
}

/// The numbers of a node: a matrix (`opencv-matrix`, or ROS's `rows`/`cols`/`data` map), a
/// sequence, or one number.
fn numbers(node: &FileNode) -> Result<Vec<f64>, String> {
    let e = |e: opencv::Error| e.message;
    if node.is_map().map_err(e)? {
        let dt = node.get("dt").map_err(e)?;
        if !dt.empty().map_err(e)? {
            let m = node.mat().map_err(e)?;
            return values_f64(&m).map_err(e);
        }
        let data = node.get("data").map_err(e)?;
        if data.empty().map_err(e)? {
            return Err("a map without data (expected rows, cols and data)".into());
        }
        let v = sequence(&data)?;
        let dims = |k: &str| -> Result<Option<usize>, String> {
            let n = node.get(k).map_err(e)?;
            if n.empty().map_err(e)? {
                return Ok(None);
            }
            Ok(Some(n.to_i32().map_err(e)?.max(0) as usize))
        };
        if let (Some(r), Some(c)) = (dims("rows")?, dims("cols")?) {
            if r * c != v.len() {
                return Err(format!("rows × cols = {r} × {c} but data has {} values", v.len()));
            }
        }
        return Ok(v);
    }
    sequence(node)
}

fn sequence(node: &FileNode) -> Result<Vec<f64>, String> {
    let e = |e: opencv::Error| e.message;
    if node.is_int().map_err(e)? || node.is_real().map_err(e)? {
        return Ok(vec![node.real().map_err(e)?]);
    }
    if !node.is_seq().map_err(e)? {
        return Err("is not a list of numbers".into());
    }
    let n = node.size().map_err(e)?;
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let item = node.at(i as i32).map_err(e)?;
        if !(item.is_int().map_err(e)? || item.is_real().map_err(e)?) {
            return Err(format!("item {i} is not a number"));
        }
        let v = item.real().map_err(e)?;
        if !v.is_finite() {
            return Err(format!("item {i} is not finite"));
        }
        out.push(v);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) const ROS_LEFT: &str = "image_width: 1241
image_height: 376
camera_name: stereo/left
camera_matrix:
  rows: 3
  cols: 3
  data: [700.0, 0.0, 620.0, 0.0, 700.0, 190.0, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.2, 0.05, 0.001, -0.0005, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [718.856, 0.0, 607.1928, 0.0, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0]
";

    #[test]
    fn a_ros_camera_info_file_is_read_by_file_storage() {
        let d = Document::open("l.yaml", ROS_LEFT).unwrap();
        assert!(d.is_ros_camera_info());
        let c = d.ros_camera("l.yaml", "left").unwrap();
        assert_eq!((c.width, c.height, c.model), (1241, 376, DistortionModel::PlumbBob));
        assert_eq!(c.k[2], 620.0);
        assert_eq!(c.d.len(), 5);
        assert_eq!(c.p[6], 185.2157);
        assert!(c.needs_remap());
        for (from, to, want) in [
            (
                "distortion_model: plumb_bob",
                "distortion_model: kannala8",
                "distortion_model: unknown distortion model \"kannala8\"",
            ),
            (
                "data: [700.0, 0.0, 620.0, 0.0, 700.0, 190.0, 0.0, 0.0, 1.0]",
                "data: [700.0, 0.0, 620.0]",
                "camera_matrix: rows × cols = 3 × 3 but data has 3",
            ),
            (
                "data: [700.0, 0.0, 620.0, 0.0, 700.0, 190.0, 0.0, 0.0, 1.0]",
                "data: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]",
                "left.K (camera_matrix): is singular",
            ),
            ("image_width: 1241\n", "", "image_width: missing"),
            (
                "  cols: 5\n  data: [-0.2, 0.05, 0.001, -0.0005, 0.0]",
                "  cols: 3\n  data: [-0.2, 0.05, 0.001]",
                "left.D (distortion_coefficients): 3 coefficients",
            ),
            (
                "  cols: 4\n  data: [718.856, 0.0, 607.1928, 0.0, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0]",
                "  cols: 4\n  data: [718.856, 0.0, 607.1928, 0.0, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 0.0, 0.0]",
                "left.P (projection_matrix): is not a rectified projection",
            ),
        ] {
            let text = ROS_LEFT.replace(from, to);
            assert_ne!(text, ROS_LEFT, "{from}");
            let e = Document::open("l.yaml", &text)
                .and_then(|d| d.ros_camera("l.yaml", "left"))
                .unwrap_err()
                .to_string();
            assert!(e.starts_with("calib l.yaml: ") && e.contains(want), "{want}: {e}");
        }
        let e = Document::open("x.yaml", "camera_matrix: [1, 2\n")
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.starts_with("calib x.yaml: not readable by cv::FileStorage"), "{e}");
    }

    #[test]
    fn q_gives_the_rectified_pair() {
        // cx 600, cy 180, f 700, baseline 0.5, cx' 620: Tx = −0.5.
        let q = [
            1.0,
            0.0,
            0.0,
            -600.0,
            0.0,
            1.0,
            0.0,
            -180.0,
            0.0,
            0.0,
            0.0,
            700.0,
            0.0,
            0.0,
            2.0,
            (600.0 - 620.0) / -0.5,
        ];
        let c = from_q("q.yml", &q).unwrap();
        assert_eq!((c.fx, c.cx, c.cy), (700.0, 600.0, 180.0));
        assert!(
            (c.baseline_m - 0.5).abs() < 1e-12 && (c.disparity_offset_px() - 20.0).abs() < 1e-9,
            "{c:?}"
        );
    }
}
