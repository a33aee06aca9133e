//! Stereo calibrations as people have them, each read by what the file holds (not by its name):
//!
//! - KITTI (`P2:`/`P3:` lines; a raw drive's `P_rect_02:`/`P_rect_03:`) — [`kitti`];
//! - Middlebury `calib.txt` (`cam0=[…]`, `cam1=[…]`, `baseline` in mm, `doffs`) — [`middlebury`];
//! - ROS `camera_info` YAML, one file per camera (`camera_matrix`, `distortion_model`,
//!   `distortion_coefficients`, `rectification_matrix`, `projection_matrix`) — [`storage`];
//! - OpenCV `FileStorage` YAML/XML/JSON of a stereo calibration (`K1 D1 K2 D2` with `R T` or with
//!   `R1 R2 P1 P2`; or only `P1 P2`/`Q` of a rectified pair) — [`storage`], read with OpenCV's own
//!   `cv::FileStorage`;
//! - plain numbers (`--fx --fy --cx --cy --baseline-m [--cx-right]`) — [`plain`].
//!
//! Each gives a [`StereoCalibration`]: the rectified left camera the pipeline sees (with the right
//! camera's principal point: depth is `f·b / (d + cx_right − cx)`), the image size where the
//! file says, and for ROS and OpenCV files the raw cameras ([`StereoCameras`]) whose maps
//! rectify an unrectified pair ([`StereoCalibration::rectifier`]). Every error names the file and
//! the missing or inconsistent field.

pub mod kitti;
pub mod middlebury;
pub mod storage;

use std::path::Path;

use crate::frame::camera::{CameraError, StereoCameras};
use crate::frame::Calibration;
use crate::stages::rectify::{Rectifier, RectifyError};

#[derive(Debug, thiserror::Error)]
pub enum CalibError {
    /// `path` is the file (or `file + file` for a pair); `detail` names the field.
    #[error("calib {path}: {detail}")]
    File { path: String, detail: String },
    /// A refused combination of options; the message names the flag.
    #[error("{0}")]
    Usage(String),
}

impl CalibError {
    pub fn file(path: impl Into<String>, detail: impl Into<String>) -> Self {
        CalibError::File {
            path: path.into(),
            detail: detail.into(),
        }
    }
}

/// The formats [`read`] tells apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CalibFormat {
    Kitti,
    Middlebury,
    RosCameraInfo,
    OpenCv,
    Plain,
}

impl CalibFormat {
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Kitti => "KITTI",
            Self::Middlebury => "Middlebury calib.txt",
            Self::RosCameraInfo => "ROS camera_info YAML",
            Self::OpenCv => "OpenCV FileStorage",
            Self::Plain => "plain numbers",
        }
    }

    /// How the format gives the baseline (for messages).
    fn baseline_source(&self) -> &'static str {
        match self {
            Self::Kitti => "(P2[0,3] − P3[0,3]) / P2[0,0]",
            Self::Middlebury => "baseline / 1000 (mm)",
            Self::RosCameraInfo => "−P_right[0,3] / P_right[0,0]",
            Self::OpenCv => "(P1[0,3] − P2[0,3]) / P2[0,0]",
            Self::Plain => "--baseline-m",
        }
    }
}

/// Whether an unrectified pair is remapped (`--rectify`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RectifyMode {
    /// When the calibration describes raw cameras that differ from their rectified images (a
    /// distortion, a rotation, or intrinsics other than the projection's).
    #[default]
    Auto,
    /// Always (the calibration must give the raw cameras).
    Yes,
    /// Never: the images are rectified already; only the projections are used.
    No,
}

impl std::str::FromStr for RectifyMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Self::Auto),
            "yes" => Ok(Self::Yes),
            "no" => Ok(Self::No),
            other => Err(format!("{other:?}: auto, yes or no")),
        }
    }
}

/// A stereo calibration as read.
#[derive(Debug, Clone, PartialEq)]
pub struct StereoCalibration {
    pub format: CalibFormat,
    /// The file(s) it came from (`--fx …` for plain numbers).
    pub source: String,
    /// The rectified left camera, the baseline and the right principal point.
    pub calibration: Calibration,
    /// The image size the calibration is for, where it says.
    pub size: Option<(u32, u32)>,
    /// The raw cameras (ROS and OpenCV files with K and D).
    pub cameras: Option<StereoCameras>,
}

impl StereoCalibration {
    /// `calibration` checked (every value finite, > 0 and plausible), as read from `source`.
    fn checked(
        format: CalibFormat,
        source: &str,
        calibration: Calibration,
        size: Option<(u32, u32)>,
        cameras: Option<StereoCameras>,
    ) -> Result<Self, CalibError> {
        calibration.validate_values().map_err(|e| {
            let hint = if e.to_string().starts_with("calibration.baseline_m") {
                format!(" (baseline = {})", format.baseline_source())
            } else {
                String::new()
            };
            CalibError::file(source, format!("{e}{hint}"))
        })?;
        if let Some((w, h)) = size {
            if w == 0 || h == 0 {
                return Err(CalibError::file(source, format!("image size {w}x{h} is not an image size")));
            }
            calibration
                .validate(w as i32, h as i32)
                .map_err(|e| CalibError::file(source, e.to_string()))?;
        }
        Ok(Self {
            format,
            source: source.to_string(),
            calibration,
            size,
            cameras,
        })
    }

    /// The raw cameras whose maps rectify the pair under `mode`, or `None` when the images are
    /// taken as rectified.
    pub fn rectification(&self, mode: RectifyMode) -> Result<Option<&StereoCameras>, CalibError> {
        match (mode, &self.cameras) {
            (RectifyMode::No, _) => Ok(None),
            (RectifyMode::Auto, c) => Ok(c.as_ref().filter(|c| c.needs_remap())),
            (RectifyMode::Yes, Some(c)) => Ok(Some(c)),
            (RectifyMode::Yes, None) => Err(CalibError::Usage(format!(
                "--rectify yes: {} ({}) gives no raw cameras (K, D, R) to rectify with; it describes a rectified pair",
                self.source,
                self.format.as_str()
            ))),
        }
    }

    /// The rectifier of the pair under `mode` (its maps computed here, once), or `None`.
    pub fn rectifier(&self, mode: RectifyMode) -> Result<Option<Rectifier>, CalibError> {
        self.rectification(mode)?
            .map(|c| Rectifier::new(c).map_err(|e| CalibError::file(&self.source, e.to_string())))
            .transpose()
    }

    /// Refuses images of another size than the calibration's (`what` names them).
    pub fn check_size(&self, what: &str, width: u32, height: u32) -> Result<(), CalibError> {
        match self.size {
            Some((w, h)) if (w, h) != (width, height) => Err(CalibError::file(
                &self.source,
                format!("the calibration is for {w}x{h} images, but {what} is {width}x{height}"),
            )),
            _ => Ok(()),
        }
    }

    /// One line per fact, for `doctor` and logs: the format, the rectified camera, the baseline,
    /// Δcx and whether (and why) the pair is rectified under `mode`.
    pub fn describe(&self, mode: RectifyMode) -> Vec<(String, String)> {
        let c = &self.calibration;
        let mut out = vec![
            ("format".to_string(), self.format.as_str().to_string()),
            ("source".to_string(), self.source.clone()),
            (
                "camera".to_string(),
                format!("fx {:.3} fy {:.3} cx {:.3} cy {:.3} px", c.fx, c.fy, c.cx, c.cy),
            ),
            (
                "baseline".to_string(),
                format!("{:.4} m (f·b = {:.1} px·m)", c.baseline_m, c.focal_baseline()),
            ),
            (
                "Δcx".to_string(),
                format!(
                    "{:.3} px (cx_right {}; depth = f·b / (d + Δcx))",
                    c.disparity_offset_px(),
                    c.cx_right.map_or("= cx".to_string(), |r| format!("{r:.3}"))
                ),
            ),
            (
                "size".to_string(),
                self.size.map_or("not given (any)".to_string(), |(w, h)| format!("{w}x{h}")),
            ),
        ];
        let rect = match self.rectification(mode) {
            Ok(Some(cams)) => {
                let why: Vec<String> = [("left", &cams.left), ("right", &cams.right)]
                    .iter()
                    .filter(|(_, m)| m.needs_remap() || mode == RectifyMode::Yes)
                    .map(|(s, m)| {
                        let d = m.d.iter().any(|&v| v != 0.0);
                        format!("{s}: {}{}", m.model.as_str(), if d { " distortion" } else { " (no distortion)" })
                    })
                    .collect();
                format!(
                    "yes: remapped before stereo ({}); boxes and depth in the rectified left image",
                    why.join(", ")
                )
            }
            Ok(None) if self.cameras.is_some() && mode == RectifyMode::No => {
                "no (--rectify no: the images are taken as rectified)".to_string()
            }
            Ok(None) if self.cameras.is_some() => "no: the raw cameras equal their rectified ones (no distortion, no rotation)".to_string(),
            Ok(None) => "no: the calibration describes a rectified pair".to_string(),
            Err(e) => format!("error: {e}"),
        };
        out.push(("rectified".to_string(), rect));
        out
    }
}

/// A [`CameraError`] as the error of the file(s) it came from, with the format's name for the
/// field beside the generic one.
fn camera_error(source: &str, e: CameraError, names: &dyn Fn(&str) -> Option<String>) -> CalibError {
    let field = match names(&e.field) {
        Some(n) => format!("{} ({n})", e.field),
        None => e.field.clone(),
    };
    CalibError::file(source, format!("{field}: {}", e.detail))
}

/// A [`RectifyError`] of the file(s) `source`.
fn rectify_error(source: &str, e: RectifyError, names: &dyn Fn(&str) -> Option<String>) -> CalibError {
    match e {
        RectifyError::Camera(c) => camera_error(source, c, names),
        other => CalibError::file(source, other.to_string()),
    }
}

/// What a file holds, by its first lines.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Sniffed {
    Kitti,
    Middlebury,
    /// YAML/XML/JSON for `cv::FileStorage` (ROS camera_info or an OpenCV stereo calibration).
    Storage,
}

fn sniff(text: &str) -> Option<Sniffed> {
    let t = text.trim_start_matches('\u{feff}').trim_start();
    if t.starts_with("<?xml") || t.starts_with("<opencv_storage") || t.starts_with('{') || t.starts_with("%YAML") {
        return Some(Sniffed::Storage);
    }
    let keys: Vec<&str> = t
        .lines()
        .map(str::trim_start)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(|l| l.split([':', '=']).next().unwrap_or("").trim())
        .collect();
    let has = |k: &[&str]| keys.iter().any(|x| k.contains(x));
    let starts = |p: &str| t.lines().any(|l| l.trim_start().starts_with(p));
    if t.lines().any(|l| l.trim_start().starts_with("cam0") && l.contains('=')) {
        Some(Sniffed::Middlebury)
    } else if starts("P2:") || starts("P_rect_02:") {
        Some(Sniffed::Kitti)
    } else if has(&["camera_matrix", "projection_matrix", "image_width"]) || has(storage::STEREO_KEYS) {
        Some(Sniffed::Storage)
    } else {
        None
    }
}

fn read_text(path: &Path) -> Result<String, CalibError> {
    std::fs::read_to_string(path).map_err(|e| CalibError::file(path.display().to_string(), format!("cannot read: {e}")))
}

/// Reads the calibration in `path` (with `right`, the right camera's ROS camera_info file), by
/// its content. `size_hint`, the images' size, serves an OpenCV calibration with R and T whose
/// file gives no image size (stereoRectify needs one).
pub fn read(path: &Path, right: Option<&Path>, size_hint: Option<(u32, u32)>) -> Result<StereoCalibration, CalibError> {
    let text = read_text(path)?;
    let name = path.display().to_string();
    let kind = sniff(&text).ok_or_else(|| {
        CalibError::file(
            &name,
            "not a calibration this reader knows (KITTI P2/P3 lines, Middlebury cam0=/cam1=, ROS camera_info YAML, OpenCV FileStorage YAML/XML/JSON with K1 D1 K2 D2 and R T or R1 R2 P1 P2; docs/CAMERAS.md)",
        )
    })?;
    let one_file = |format: &str| match right {
        Some(r) => Err(CalibError::Usage(format!(
            "--calib-right {}: {name} is a {format} calibration, which holds both cameras; give it alone",
            r.display()
        ))),
        None => Ok(()),
    };
    match kind {
        Sniffed::Kitti => {
            one_file("KITTI")?;
            let k = kitti::KittiCalib::parse_any(&name, &text)?;
            StereoCalibration::checked(CalibFormat::Kitti, &name, k.calibration(), None, None)
        }
        Sniffed::Middlebury => {
            one_file("Middlebury")?;
            let (calibration, size) = middlebury::parse(&name, &text)?;
            StereoCalibration::checked(CalibFormat::Middlebury, &name, calibration, size, None)
        }
        Sniffed::Storage => {
            let doc = storage::Document::open(&name, &text)?;
            if doc.is_ros_camera_info() {
                let Some(rpath) = right else {
                    return Err(CalibError::Usage(format!(
                        "--calib {name}: a ROS camera_info file describes one camera; give the right camera's with --calib-right"
                    )));
                };
                let rname = rpath.display().to_string();
                let rdoc = storage::Document::open(&rname, &read_text(rpath)?)?;
                if !rdoc.is_ros_camera_info() {
                    return Err(CalibError::file(
                        &rname,
                        "--calib-right: not a ROS camera_info file (camera_matrix, projection_matrix, …)",
                    ));
                }
                let left = doc.ros_camera(&name, "left")?;
                let right = rdoc.ros_camera(&rname, "right")?;
                let cameras = StereoCameras { left, right };
                let source = format!("{name} + {rname}");
                cameras.validate().map_err(|e| camera_error(&source, e, &storage::ros_name))?;
                let size = cameras.size();
                StereoCalibration::checked(
                    CalibFormat::RosCameraInfo,
                    &source,
                    cameras.rectified_calibration(),
                    Some(size),
                    Some(cameras),
                )
            } else {
                one_file("OpenCV stereo")?;
                let (calibration, size, cameras) = doc.opencv_stereo(&name, size_hint)?;
                StereoCalibration::checked(CalibFormat::OpenCv, &name, calibration, size, cameras)
            }
        }
    }
}

/// A calibration from plain numbers (`--fx --fy --cx --cy --baseline-m [--cx-right]`), checked.
pub fn plain(fx: f64, fy: f64, cx: f64, cy: f64, baseline_m: f64, cx_right: Option<f64>) -> Result<StereoCalibration, CalibError> {
    let calibration = Calibration {
        fx,
        fy,
        cx,
        cy,
        baseline_m,
        cx_right,
    };
    StereoCalibration::checked(CalibFormat::Plain, "--fx/--fy/--cx/--cy/--baseline-m", calibration, None, None)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(name: &str, text: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("farsight-calib-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    const KITTI: &str = "P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03
P3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.915215000000e-03
";

    pub(crate) const MIDDLEBURY: &str = "cam0=[999.421 0 294.182; 0 999.421 252.932; 0 0 1]
cam1=[999.421 0 326.96; 0 999.421 252.932; 0 0 1]
doffs=32.778
baseline=193.001
width=741
height=497
ndisp=70
isint=0
vmin=7
vmax=65
dyavg=0.23
dymax=0.379
";

    #[test]
    fn formats_are_told_apart_by_content() {
        let k = read(&write("a.cfg", KITTI), None, None).unwrap();
        assert_eq!(k.format, CalibFormat::Kitti);
        assert!((k.calibration.baseline_m - (45.38225 + 337.2877) / 718.856).abs() < 1e-9);
        assert_eq!(k.calibration.disparity_offset_px(), 0.0);
        let m = read(&write("b.txt", MIDDLEBURY), None, None).unwrap();
        assert_eq!(m.format, CalibFormat::Middlebury);
        assert!((m.calibration.disparity_offset_px() - 32.778).abs() < 1e-9);
        assert!((m.calibration.baseline_m - 0.193001).abs() < 1e-12);
        assert_eq!(m.size, Some((741, 497)));
        assert!(m.rectifier(RectifyMode::Auto).unwrap().is_none());
        let e = m.rectification(RectifyMode::Yes).unwrap_err().to_string();
        assert!(e.starts_with("--rectify yes:"), "{e}");
        let e = m.check_size("left", 740, 497).unwrap_err().to_string();
        assert!(e.contains("741x497") && e.contains("740x497"), "{e}");
        let e = read(&write("c.txt", "hello: world\n"), None, None).unwrap_err().to_string();
        assert!(e.contains("c.txt: not a calibration this reader knows"), "{e}");
        let e = read(Path::new("/nonexistent/calib.txt"), None, None).unwrap_err().to_string();
        assert!(e.starts_with("calib /nonexistent/calib.txt: cannot read"), "{e}");
        let e = read(&write("d.txt", KITTI), Some(Path::new("r.yaml")), None)
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("--calib-right r.yaml:"), "{e}");
    }

    #[test]
    fn baselines_that_are_not_positive_are_refused_naming_the_field() {
        let neg = KITTI.replace(
            "P3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02",
            "P3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 3.372877000000e+02",
        );
        let e = read(&write("neg.txt", &neg), None, None).unwrap_err().to_string();
        assert!(
            e.contains("calibration.baseline_m: must be finite and > 0") && e.contains("P2[0,3]"),
            "{e}"
        );
        for (v, _) in [("0", 0.0), ("-5", -5.0), ("nan", f64::NAN)] {
            let e = plain(700.0, 700.0, 600.0, 180.0, v.parse().unwrap(), None).unwrap_err().to_string();
            assert!(e.contains("calibration.baseline_m") && e.contains("--baseline-m"), "{e}");
        }
        assert!(plain(700.0, 700.0, 600.0, 180.0, 0.5, Some(f64::NAN))
            .unwrap_err()
            .to_string()
            .contains("calibration.cx_right"));
        let p = plain(700.0, 700.0, 600.0, 180.0, 0.5, Some(620.0)).unwrap();
        assert_eq!(p.calibration.disparity_offset_px(), 20.0);
    }
}
