//! KITTI readers: the object layout (`calib/`, `image_2/`, `image_3/`, `label_2/`, `velodyne/`) and
//! the raw layout (a drive folder with `image_02/data/`, `image_03/data/`, `velodyne_points/data/`
//! and `calib_cam_to_cam.txt` + `calib_velo_to_cam.txt` beside it or one level up; no labels).
//!
//! A frame with a right view (`image_3/<id>.png`, `image_03/data/<id>.png`) is read as a stereo
//! pair; one without is read as RGB-D with the depth projected from its Velodyne scan through
//! `P2 · R0_rect · Tr_velo_to_cam`. The odometry layout (`sequences/NN/` with `image_2/`,
//! `image_3/`, `calib.txt` and `times.txt`; no labels) is read as a timed stereo sequence.
//! [`KittiSource`] opens any of the three.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use opencv::core::{Mat, MatTraitConst, CV_32F};
use opencv::prelude::*;

use crate::eval::resample::{Resample, ResampleImageError};
use crate::frame::{BBox, Calibration, DepthMap, Frame, FrameInput};
use crate::image_io::{self, ImageError};

#[derive(Debug, thiserror::Error)]
pub enum KittiError {
    #[error("calib {path}: {detail}")]
    Calib { path: String, detail: String },
    #[error("label {path}:{line}: {detail}")]
    Label { path: String, line: usize, detail: String },
    #[error("velodyne {path}: {detail}")]
    Velodyne { path: String, detail: String },
    #[error("frame {id}: {detail}")]
    Frame { id: String, detail: String },
    #[error("times {path}: {detail}")]
    Times { path: String, detail: String },
    #[error("{path}: {source}")]
    ImageFile { path: String, source: ImageError },
    #[error(transparent)]
    Image(#[from] ImageError),
    #[error("opencv: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error("--resample: {0}")]
    Resample(#[from] ResampleImageError),
    #[error(transparent)]
    Calibration(#[from] crate::calibration::CalibError),
}

pub use crate::calibration::kitti::KittiCalib;

impl KittiCalib {
    /// The calibration of the camera resampled by `r` (module `resample`): rows 0 and 1 of P2
    /// and P3 scaled; the rectifying rotation and the lidar transform unchanged.
    pub fn resampled(&self, r: Resample) -> Self {
        let s = r.scale();
        let rows = |p: &[f64; 12]| {
            let mut q = *p;
            for v in &mut q[..8] {
                *v *= s;
            }
            q
        };
        Self {
            p2: rows(&self.p2),
            p3: rows(&self.p3),
            ..self.clone()
        }
    }

    /// Projects lidar points (x, y, z, reflectance) into a `width`×`height` depth map in metres,
    /// keeping the nearest point per pixel. Depth is the camera-frame z.
    pub fn project_velodyne(&self, points: &[[f32; 4]], width: i32, height: i32) -> Result<DepthMap, KittiError> {
        let mut depth = DepthMap::unknown(width, height)?;
        let data = depth.metres.data_typed_mut::<f32>()?;
        let (t, r, p) = (&self.tr_velo_to_cam, &self.r0_rect, &self.p2);
        for pt in points {
            // A corrupt scan may hold NaN/∞ (NaN passes every `<=` test below and lands on pixel 0,0).
            if !(pt[0].is_finite() && pt[1].is_finite() && pt[2].is_finite()) {
                continue;
            }
            let (x, y, z) = (f64::from(pt[0]), f64::from(pt[1]), f64::from(pt[2]));
            // camera (unrectified) = Tr · [x y z 1]
            let c0 = t[0] * x + t[1] * y + t[2] * z + t[3];
            let c1 = t[4] * x + t[5] * y + t[6] * z + t[7];
            let c2 = t[8] * x + t[9] * y + t[10] * z + t[11];
            // rectified = R0 · c
            let r0 = r[0] * c0 + r[1] * c1 + r[2] * c2;
            let r1 = r[3] * c0 + r[4] * c1 + r[5] * c2;
            let r2 = r[6] * c0 + r[7] * c1 + r[8] * c2;
            if !(r2 > 0.5 && r2.is_finite()) {
                continue;
            }
            // image = P2 · [r 1]
            let u = p[0] * r0 + p[1] * r1 + p[2] * r2 + p[3];
            let v = p[4] * r0 + p[5] * r1 + p[6] * r2 + p[7];
            let w = p[8] * r0 + p[9] * r1 + p[10] * r2 + p[11];
            // Finite but huge calibration values overflow to ∞ and NaN here.
            if !(w > 0.0 && w.is_finite() && (w as f32).is_finite() && (u / w).is_finite() && (v / w).is_finite()) {
                continue;
            }
            let (px, py) = ((u / w).round() as i64, (v / w).round() as i64);
            if px < 0 || py < 0 || px >= i64::from(width) || py >= i64::from(height) {
                continue;
            }
            let idx = py as usize * width as usize + px as usize;
            let d = w as f32;
            if data[idx] == 0.0 || d < data[idx] {
                data[idx] = d;
            }
        }
        Ok(depth)
    }
}

/// Reads a `velodyne/*.bin` scan: little-endian float32 quadruples.
pub fn read_velodyne(path: &Path) -> Result<Vec<[f32; 4]>, KittiError> {
    let bytes = std::fs::read(path).map_err(|e| KittiError::Velodyne {
        path: path.display().to_string(),
        detail: e.to_string(),
    })?;
    if bytes.len() % 16 != 0 {
        return Err(KittiError::Velodyne {
            path: path.display().to_string(),
            detail: format!("size {} is not a multiple of 16 bytes", bytes.len()),
        });
    }
    Ok(bytes
        .chunks_exact(16)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]);
            [f(0), f(4), f(8), f(12)]
        })
        .collect())
}

/// One line of a KITTI `label_2` file.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct KittiLabel {
    /// Car, Van, Truck, Pedestrian, Person_sitting, Cyclist, Tram, Misc or DontCare.
    pub class: String,
    pub truncated: f32,
    pub occluded: i32,
    pub bbox: BBox,
    /// 3D location (x, y, z) in rectified camera coordinates, metres.
    pub location: [f32; 3],
}

impl KittiLabel {
    /// The label as the camera resampled by `r` sees it: its 2-D box scaled; class, truncation,
    /// occlusion and the 3-D location (so the distance) unchanged.
    pub fn resampled(&self, r: Resample) -> Self {
        Self {
            bbox: r.bbox(&self.bbox),
            ..self.clone()
        }
    }

    /// Distance = the Euclidean norm of the 3D location.
    pub fn distance_m(&self) -> f32 {
        let [x, y, z] = self.location;
        (x * x + y * y + z * z).sqrt()
    }
}

/// Parses a `label_2` file.
pub fn parse_labels(path: &str, text: &str) -> Result<Vec<KittiLabel>, KittiError> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.is_empty() {
            continue;
        }
        if f.len() < 15 {
            return Err(KittiError::Label {
                path: path.into(),
                line: i + 1,
                detail: format!("{} fields, expected 15", f.len()),
            });
        }
        let num = |j: usize| -> Result<f32, KittiError> {
            f[j].parse::<f32>().ok().filter(|v| v.is_finite()).ok_or_else(|| KittiError::Label {
                path: path.into(),
                line: i + 1,
                detail: format!("field {} is not a number: {}", j + 1, f[j]),
            })
        };
        out.push(KittiLabel {
            class: f[0].to_string(),
            truncated: num(1)?,
            occluded: num(2)? as i32,
            bbox: BBox::new(num(4)?, num(5)?, num(6)?, num(7)?),
            location: [num(11)?, num(12)?, num(13)?],
        });
    }
    Ok(out)
}

/// A KITTI object-layout directory.
#[derive(Debug, Clone)]
pub struct KittiDir {
    pub root: PathBuf,
    /// The camera the frames, calibrations and label boxes are read as (module `resample`).
    pub resample: Resample,
}

impl KittiDir {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self {
            root: root.into(),
            resample: Resample::NONE,
        }
    }

    /// The same folder read as a camera of `resample`'s resolution.
    pub fn with_resample(self, resample: Resample) -> Self {
        Self { resample, ..self }
    }

    /// Frame ids present in `image_2/`, sorted.
    pub fn frame_ids(&self) -> Result<Vec<String>, KittiError> {
        png_stems(&self.root.join("image_2"))
    }

    /// The frame's calibration (scaled to the resampled camera).
    pub fn calib(&self, id: &str) -> Result<KittiCalib, KittiError> {
        let path = self.root.join("calib").join(format!("{id}.txt"));
        let text = std::fs::read_to_string(&path).map_err(|e| KittiError::Calib {
            path: path.display().to_string(),
            detail: e.to_string(),
        })?;
        Ok(KittiCalib::parse(&path.display().to_string(), &text)?.resampled(self.resample))
    }

    pub fn labels(&self, id: &str) -> Result<Vec<KittiLabel>, KittiError> {
        let path = self.root.join("label_2").join(format!("{id}.txt"));
        let text = std::fs::read_to_string(&path).map_err(|e| KittiError::Label {
            path: path.display().to_string(),
            line: 0,
            detail: e.to_string(),
        })?;
        let labels = parse_labels(&path.display().to_string(), &text)?;
        Ok(if self.resample.is_identity() {
            labels
        } else {
            labels.iter().map(|l| l.resampled(self.resample)).collect()
        })
    }

    /// True when the frame has a right view.
    pub fn has_stereo(&self, id: &str) -> bool {
        self.right_path(id).is_file()
    }

    pub fn left_path(&self, id: &str) -> PathBuf {
        self.root.join("image_2").join(format!("{id}.png"))
    }

    pub fn right_path(&self, id: &str) -> PathBuf {
        self.root.join("image_3").join(format!("{id}.png"))
    }

    /// Reads a frame: stereo when `image_3` exists, else RGB-D from the Velodyne scan.
    pub fn frame(&self, id: &str, max_dim: u32) -> Result<Frame, KittiError> {
        let calib = self.calib(id)?;
        let velo = self.root.join("velodyne").join(format!("{id}.bin"));
        load_frame(id, &calib, &self.left_path(id), &self.right_path(id), &velo, max_dim, self.resample)
    }
}

/// An image file read and resampled.
fn read_resampled(field: &'static str, path: &Path, max_dim: u32, resample: Resample) -> Result<Mat, KittiError> {
    let img = image_io::read_image(field, path, max_dim)?;
    Ok(resample.image(&img)?)
}

/// A frame from its files: stereo when `right` exists, else RGB-D from the `velodyne` scan.
/// `calib` is already the resampled camera's: the images are resampled to match, and the scan is
/// projected with it at the resampled size.
fn load_frame(
    id: &str,
    calib: &KittiCalib,
    left: &Path,
    right: &Path,
    velodyne: &Path,
    max_dim: u32,
    resample: Resample,
) -> Result<Frame, KittiError> {
    let left = read_resampled("left", left, max_dim, resample)?;
    let input = if right.is_file() {
        let right = read_resampled("right", right, max_dim, resample)?;
        FrameInput::Stereo { left, right }
    } else {
        if !velodyne.is_file() {
            return Err(KittiError::Frame {
                id: id.into(),
                detail: format!(
                    "has neither a right view ({}) nor a Velodyne scan ({})",
                    right.display(),
                    velodyne.display()
                ),
            });
        }
        let points = read_velodyne(velodyne)?;
        let depth = calib.project_velodyne(&points, left.cols(), left.rows())?;
        FrameInput::Rgbd { left, depth }
    };
    Ok(Frame {
        frame_id: id.to_string(),
        camera_id: "kitti".into(),
        input,
        calibration: calib.calibration(),
    })
}

/// Sorted stems of the `*.png` files in `dir`.
fn png_stems(dir: &Path) -> Result<Vec<String>, KittiError> {
    let rd = std::fs::read_dir(dir).map_err(|e| KittiError::Frame {
        id: "*".into(),
        detail: format!("cannot list {}: {e}", dir.display()),
    })?;
    let mut ids: Vec<String> = rd
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let p = e.path();
            (p.extension().and_then(|x| x.to_str()) == Some("png"))
                .then(|| p.file_stem().and_then(|s| s.to_str()).map(String::from))
                .flatten()
        })
        .collect();
    ids.sort();
    Ok(ids)
}

/// A KITTI raw drive folder (`…_drive_0001_sync/`): `image_02/data/<id>.png`, optionally
/// `image_03/data/<id>.png` and `velodyne_points/data/<id>.bin`; the calibration files in the
/// folder itself or in its parent (the date folder, as the raw archives unpack).
#[derive(Debug, Clone)]
pub struct KittiRawDir {
    pub root: PathBuf,
    /// As recorded; [`KittiRawDir::scaled_calib`] is the resampled camera's.
    pub calib: KittiCalib,
    pub resample: Resample,
}

impl KittiRawDir {
    /// Opens a drive folder and reads its calibration.
    pub fn open(root: impl Into<PathBuf>) -> Result<Self, KittiError> {
        let root = root.into();
        let find = |name: &str| {
            [root.join(name), root.parent().map(|p| p.join(name)).unwrap_or_default()]
                .into_iter()
                .find(|p| p.is_file())
        };
        let read = |p: &Path| {
            std::fs::read_to_string(p).map_err(|e| KittiError::Calib {
                path: p.display().to_string(),
                detail: e.to_string(),
            })
        };
        let cam = find("calib_cam_to_cam.txt").ok_or_else(|| KittiError::Calib {
            path: root.join("calib_cam_to_cam.txt").display().to_string(),
            detail: "not found in the drive folder or its parent".into(),
        })?;
        let cam_text = read(&cam)?;
        let velo = find("calib_velo_to_cam.txt").map(|p| read(&p).map(|t| (p, t))).transpose()?;
        let cam_path = cam.display().to_string();
        let velo_path = velo.as_ref().map(|(p, _)| p.display().to_string());
        let calib = KittiCalib::parse_raw(
            &cam_path,
            &cam_text,
            velo.as_ref().zip(velo_path.as_deref()).map(|((_, t), p)| (p, t.as_str())),
        )?;
        Ok(Self {
            root,
            calib,
            resample: Resample::NONE,
        })
    }

    /// The calibration of the resampled camera.
    pub fn scaled_calib(&self) -> KittiCalib {
        self.calib.resampled(self.resample)
    }

    /// Frame ids present in `image_02/data/`, sorted.
    pub fn frame_ids(&self) -> Result<Vec<String>, KittiError> {
        png_stems(&self.root.join("image_02").join("data"))
    }

    pub fn left_path(&self, id: &str) -> PathBuf {
        self.root.join("image_02").join("data").join(format!("{id}.png"))
    }

    pub fn right_path(&self, id: &str) -> PathBuf {
        self.root.join("image_03").join("data").join(format!("{id}.png"))
    }

    /// Reads a frame: stereo when `image_03` has it, else RGB-D from `velodyne_points`.
    pub fn frame(&self, id: &str, max_dim: u32) -> Result<Frame, KittiError> {
        let velo = self.root.join("velodyne_points").join("data").join(format!("{id}.bin"));
        if !self.right_path(id).is_file() && self.calib.tr_velo_to_cam.iter().all(|&v| v == 0.0) && velo.is_file() {
            return Err(KittiError::Frame {
                id: id.into(),
                detail: "has no right view, and calib_velo_to_cam.txt is missing for its Velodyne scan".into(),
            });
        }
        load_frame(
            id,
            &self.scaled_calib(),
            &self.left_path(id),
            &self.right_path(id),
            &velo,
            max_dim,
            self.resample,
        )
    }
}

/// A KITTI odometry sequence folder (`sequences/NN/`): `image_2/<id>.png` and `image_3/<id>.png`
/// (rectified left and right views, the same ids in both), `calib.txt` (`P0:` … `P3:`, maybe
/// `Tr:`) and `times.txt` (one time stamp in seconds per line, the n-th for the n-th image). No
/// labels. Everything but the images is checked when it is opened.
#[derive(Debug, Clone)]
pub struct KittiOdometryDir {
    pub root: PathBuf,
    /// As recorded; [`KittiOdometryDir::scaled_calib`] is the resampled camera's.
    pub calib: KittiCalib,
    pub resample: Resample,
    ids: Vec<String>,
    times: HashMap<String, f64>,
}

impl KittiOdometryDir {
    /// Opens a sequence folder: reads `calib.txt` and `times.txt` and checks that both views hold
    /// the same frames and that every frame has a time stamp.
    pub fn open(root: impl Into<PathBuf>) -> Result<Self, KittiError> {
        let root = root.into();
        let calib_path = root.join("calib.txt");
        let text = std::fs::read_to_string(&calib_path).map_err(|e| KittiError::Calib {
            path: calib_path.display().to_string(),
            detail: format!("{e} (an odometry sequence has P0–P3 in calib.txt; an object folder has calib/)"),
        })?;
        let calib = KittiCalib::parse(&calib_path.display().to_string(), &text)?;
        let (left_dir, right_dir) = (root.join("image_2"), root.join("image_3"));
        let ids = png_stems(&left_dir)?;
        let right = png_stems(&right_dir)?;
        if ids != right {
            let only = |a: &[String], b: &[String], dir: &Path| {
                a.iter()
                    .find(|id| !b.contains(id))
                    .map(|id| format!("{} is only in {}", id, dir.display()))
            };
            let which = only(&ids, &right, &left_dir)
                .or_else(|| only(&right, &ids, &right_dir))
                .unwrap_or_default();
            return Err(KittiError::Frame {
                id: "*".into(),
                detail: format!(
                    "{} holds {} images but {} holds {}: left and right views must pair up ({which})",
                    left_dir.display(),
                    ids.len(),
                    right_dir.display(),
                    right.len()
                ),
            });
        }
        let times_path = root.join("times.txt");
        let times_err = |detail: String| KittiError::Times {
            path: times_path.display().to_string(),
            detail,
        };
        let text = std::fs::read_to_string(&times_path).map_err(|e| times_err(e.to_string()))?;
        let times = crate::recordings::drive::parse_times(&text).map_err(times_err)?;
        if times.len() < ids.len() {
            return Err(times_err(format!(
                "{} time stamps for {} images in {}",
                times.len(),
                ids.len(),
                left_dir.display()
            )));
        }
        let times = ids.iter().cloned().zip(times).collect();
        Ok(Self {
            root,
            calib,
            resample: Resample::NONE,
            ids,
            times,
        })
    }

    /// The calibration of the resampled camera.
    pub fn scaled_calib(&self) -> KittiCalib {
        self.calib.resampled(self.resample)
    }

    /// Frame ids (the images' stems), sorted.
    pub fn frame_ids(&self) -> Vec<String> {
        self.ids.clone()
    }

    /// The frame's time stamp, seconds (`None` for an id not in the sequence).
    pub fn time_s(&self, id: &str) -> Option<f64> {
        self.times.get(id).copied()
    }

    pub fn left_path(&self, id: &str) -> PathBuf {
        self.root.join("image_2").join(format!("{id}.png"))
    }

    pub fn right_path(&self, id: &str) -> PathBuf {
        self.root.join("image_3").join(format!("{id}.png"))
    }

    /// Reads a frame as a stereo pair; an unreadable image is named in the error.
    pub fn frame(&self, id: &str, max_dim: u32) -> Result<Frame, KittiError> {
        let read = |field: &'static str, path: PathBuf| {
            let img = image_io::read_image(field, &path, max_dim).map_err(|source| KittiError::ImageFile {
                path: path.display().to_string(),
                source,
            })?;
            Ok::<_, KittiError>(self.resample.image(&img)?)
        };
        let left = read("left", self.left_path(id))?;
        let right = read("right", self.right_path(id))?;
        Ok(Frame {
            frame_id: id.to_string(),
            camera_id: "kitti".into(),
            input: FrameInput::Stereo { left, right },
            calibration: self.scaled_calib().calibration(),
        })
    }
}

/// Any KITTI layout, chosen by what the folder holds.
#[derive(Debug, Clone)]
pub enum KittiSource {
    /// `image_2/` and `calib/` (+ `label_2/`, …): the object-detection layout.
    Object(KittiDir),
    /// `image_02/data/`: a raw drive, without labels.
    Raw(Box<KittiRawDir>),
    /// `image_2/` without `calib/`: an odometry sequence (`calib.txt`, `times.txt`), without labels.
    Odometry(Box<KittiOdometryDir>),
}

impl KittiSource {
    /// Opens `root`: the object layout when it has `image_2/` and `calib/` or `label_2/`, the
    /// odometry layout when it has `image_2/` without them, the raw layout when it has `image_02/data/`.
    pub fn open(root: &Path) -> Result<Self, KittiError> {
        if root.join("image_2").is_dir() {
            if root.join("calib").is_dir() || root.join("label_2").is_dir() {
                Ok(Self::Object(KittiDir::new(root)))
            } else {
                Ok(Self::Odometry(Box::new(KittiOdometryDir::open(root)?)))
            }
        } else if root.join("image_02").join("data").is_dir() {
            Ok(Self::Raw(Box::new(KittiRawDir::open(root)?)))
        } else {
            Err(KittiError::Frame {
                id: "*".into(),
                detail: format!(
                    "{} is neither a KITTI object folder or odometry sequence (image_2/) nor a raw drive folder (image_02/data/)",
                    root.display()
                ),
            })
        }
    }

    /// The same folder read as a camera of `resample`'s resolution: frames, calibrations and
    /// label boxes all scaled (module `resample`).
    pub fn with_resample(self, resample: Resample) -> Self {
        match self {
            Self::Object(d) => Self::Object(d.with_resample(resample)),
            Self::Raw(mut d) => {
                d.resample = resample;
                Self::Raw(d)
            }
            Self::Odometry(mut d) => {
                d.resample = resample;
                Self::Odometry(d)
            }
        }
    }

    /// The resolution the folder is read at.
    pub fn resample(&self) -> Resample {
        match self {
            Self::Object(d) => d.resample,
            Self::Raw(d) => d.resample,
            Self::Odometry(d) => d.resample,
        }
    }

    /// The left image as the frames have it (resampled).
    pub fn left_image(&self, id: &str, max_dim: u32) -> Result<Mat, KittiError> {
        read_resampled("left", &self.left_path(id), max_dim, self.resample())
    }

    /// `object`, `raw` or `odometry`.
    pub fn layout(&self) -> &'static str {
        match self {
            Self::Object(_) => "object",
            Self::Raw(_) => "raw",
            Self::Odometry(_) => "odometry",
        }
    }

    pub fn root(&self) -> &Path {
        match self {
            Self::Object(d) => &d.root,
            Self::Raw(d) => &d.root,
            Self::Odometry(d) => &d.root,
        }
    }

    pub fn frame_ids(&self) -> Result<Vec<String>, KittiError> {
        match self {
            Self::Object(d) => d.frame_ids(),
            Self::Raw(d) => d.frame_ids(),
            Self::Odometry(d) => Ok(d.frame_ids()),
        }
    }

    pub fn frame(&self, id: &str, max_dim: u32) -> Result<Frame, KittiError> {
        match self {
            Self::Object(d) => d.frame(id, max_dim),
            Self::Raw(d) => d.frame(id, max_dim),
            Self::Odometry(d) => d.frame(id, max_dim),
        }
    }

    /// The calibration of a frame (without reading its images).
    pub fn frame_calibration(&self, id: &str) -> Result<Calibration, KittiError> {
        match self {
            Self::Object(d) => Ok(d.calib(id)?.calibration()),
            Self::Raw(d) => Ok(d.scaled_calib().calibration()),
            Self::Odometry(d) => Ok(d.scaled_calib().calibration()),
        }
    }

    /// The left image file.
    pub fn left_path(&self, id: &str) -> PathBuf {
        match self {
            Self::Object(d) => d.left_path(id),
            Self::Raw(d) => d.left_path(id),
            Self::Odometry(d) => d.left_path(id),
        }
    }

    /// The right image file (it may not exist).
    pub fn right_path(&self, id: &str) -> PathBuf {
        match self {
            Self::Object(d) => d.right_path(id),
            Self::Raw(d) => d.right_path(id),
            Self::Odometry(d) => d.right_path(id),
        }
    }

    /// The frame's time stamp in its sequence, seconds (odometry sequences only).
    pub fn time_s(&self, id: &str) -> Option<f64> {
        match self {
            Self::Odometry(d) => d.time_s(id),
            _ => None,
        }
    }

    pub fn has_stereo(&self, id: &str) -> bool {
        self.right_path(id).is_file()
    }

    /// The frame's `label_2` objects; `None` where there is no label file (raw drives, test splits).
    pub fn labels(&self, id: &str) -> Result<Option<Vec<KittiLabel>>, KittiError> {
        match self {
            Self::Object(d) if d.root.join("label_2").join(format!("{id}.txt")).is_file() => d.labels(id).map(Some),
            _ => Ok(None),
        }
    }
}

/// Converts a depth map to a `CV_32F` copy (helper for callers holding other depth types).
pub fn depth_from_mat(m: &Mat) -> Result<DepthMap, KittiError> {
    let mut metres = Mat::default();
    m.convert_to(&mut metres, CV_32F, 1.0, 0.0)?;
    Ok(DepthMap { metres })
}

#[cfg(test)]
mod tests {
    use super::*;

    const CALIB: &str = "P0: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
P1: 7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
P2: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
P3: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
R0_rect: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01
Tr_velo_to_cam: 7.533745e-03 -9.999714e-01 -6.166020e-04 -4.069766e-03 1.480249e-02 7.280733e-04 -9.998902e-01 -7.631618e-02 9.998621e-01 7.523790e-03 1.480755e-02 -2.717806e-01
Tr_imu_to_velo: 9.999976e-01 7.553071e-04 -2.035826e-03 -8.086759e-01 -7.854027e-04 9.998898e-01 -1.482298e-02 3.195559e-01 2.024406e-03 1.482454e-02 9.998881e-01 -7.997231e-01
";

    #[test]
    fn calib_gives_fx_cy_and_baseline() {
        let c = KittiCalib::parse("t", CALIB).unwrap().calibration();
        assert!((c.fx - 721.5377).abs() < 1e-9);
        assert!((c.cy - 172.854).abs() < 1e-9);
        assert!((c.baseline_m - (44.85728 + 339.5242) / 721.5377).abs() < 1e-9);
        assert!((c.baseline_m - 0.5327).abs() < 1e-3);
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
        let s = c.resampled(r);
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
        let q = l.resampled(Resample::new(0.35).unwrap());
        assert!((q.bbox.x1 - 209.79).abs() < 1e-3 && (q.bbox.height() - 0.35 * 32.8).abs() < 1e-3);
        assert_eq!(
            (q.location, q.distance_m(), &q.class, q.occluded),
            (l.location, l.distance_m(), &l.class, 1)
        );
    }

    #[test]
    fn calib_errors_are_typed() {
        assert!(KittiCalib::parse("t", "P2: 1 2 3").is_err());
        assert!(KittiCalib::parse("t", "P2: a b").is_err());
        assert!(KittiCalib::parse("t", "").is_err());
    }

    #[test]
    fn labels_parse_and_distance() {
        let l = parse_labels(
            "t",
            "Car 0.00 0 -1.57 599.41 156.40 629.75 189.25 2.85 2.63 12.34 0.47 1.49 69.44 -1.56\n",
        )
        .unwrap();
        assert_eq!(l[0].class, "Car");
        assert!((l[0].distance_m() - (0.47f32 * 0.47 + 1.49 * 1.49 + 69.44 * 69.44).sqrt()).abs() < 1e-4);
        assert!(parse_labels("t", "Car 0 0\n").is_err());
        assert!(parse_labels(
            "t",
            "Car 0.00 0 -1.57 x 156.40 629.75 189.25 2.85 2.63 12.34 0.47 1.49 69.44 -1.56\n"
        )
        .is_err());
    }

    #[test]
    fn corrupt_lidar_points_are_skipped() {
        let c = KittiCalib::parse("t", CALIB).unwrap();
        let d = c
            .project_velodyne(
                &[[f32::NAN, 0.0, 0.0, 0.0], [f32::INFINITY, 1.0, 0.0, 0.0], [1e30, 1e30, 1e30, 0.0]],
                64,
                32,
            )
            .unwrap();
        assert_eq!(d.valid_share(), 0.0);
    }

    #[test]
    fn a_point_ahead_projects_near_the_principal_point() {
        let c = KittiCalib::parse("t", CALIB).unwrap();
        // 30 m straight ahead of the lidar, at the camera's height.
        let d = c.project_velodyne(&[[30.0, 0.0, -0.08, 0.5]], 1242, 375).unwrap();
        let mut found = None;
        for y in 0..375 {
            for x in 0..1242 {
                if let Some(z) = d.at(x, y) {
                    found = Some((x, y, z));
                }
            }
        }
        let (x, y, z) = found.expect("projected");
        assert!((x - 610).abs() < 15 && (y - 173).abs() < 15, "{x},{y}");
        assert!((z - 29.7).abs() < 0.5, "{z}");
    }
}
