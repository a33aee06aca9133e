//! Stage 0 — rectification of an unrectified pair: lens distortion and the cameras' relative
//! rotation taken out before stereo, with OpenCV's own calls — `stereoRectify` (R1/R2/P1/P2 from
//! a calibration's R and T), `initUndistortRectifyMap` (the `cv::fisheye` ones for the
//! equidistant model) and `remap`.
//!
//! A [`Rectifier`] holds one pair's maps, computed once from its [`StereoCameras`]; [`Rectifiers`]
//! keeps one per camera id and builds it again when that camera's calibration changes. Boxes and
//! depth of a rectified frame are in the rectified left image, whose camera is
//! [`Rectifier::calibration`].

use std::sync::{Arc, Mutex, OnceLock};

use opencv::calib3d;
use opencv::core::{self, Mat, MatTraitConst, Size, CV_16SC2, CV_64F};
use opencv::imgproc;
use opencv::prelude::*;

use crate::frame::camera::{CameraError, CameraModel, DistortionModel, StereoCameras};
use crate::frame::{Calibration, Frame, FrameInput};

#[derive(Debug, thiserror::Error)]
pub enum RectifyError {
    #[error(transparent)]
    Camera(#[from] CameraError),
    #[error("{field}: image {width}x{height} differs from the calibration's {cal_width}x{cal_height}")]
    Size {
        field: &'static str,
        width: i32,
        height: i32,
        cal_width: u32,
        cal_height: u32,
    },
    #[error("rectify: a depth map (RGB-D input) cannot be rectified with the image; give a stereo pair or rectified input")]
    Depth,
    #[error("rectify: opencv: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error("rectify: the right image's remap stopped unexpectedly")]
    Panicked,
}

/// A `rows`×`cols` `CV_64F` matrix holding `values` row-major.
pub fn mat_f64(rows: i32, cols: i32, values: &[f64]) -> opencv::Result<Mat> {
    let mut m = Mat::new_rows_cols_with_default(rows, cols, CV_64F, core::Scalar::all(0.0))?;
    let dst = m.data_typed_mut::<f64>()?;
    let n = dst.len().min(values.len());
    dst[..n].copy_from_slice(&values[..n]);
    Ok(m)
}

/// The values of a matrix as `f64`, row-major (any depth, one channel).
pub fn values_f64(m: &Mat) -> opencv::Result<Vec<f64>> {
    let mut d = Mat::default();
    m.convert_to(&mut d, CV_64F, 1.0, 0.0)?;
    let d = if d.is_continuous() { d } else { d.try_clone()? };
    Ok(d.data_typed::<f64>()?.to_vec())
}

fn distortion(c: &CameraModel) -> opencv::Result<Mat> {
    match (c.model, c.d.is_empty()) {
        // cv::fisheye wants exactly four coefficients.
        (DistortionModel::Equidistant, true) => mat_f64(4, 1, &[0.0; 4]),
        (_, true) => Ok(Mat::default()),
        (_, false) => mat_f64(c.d.len() as i32, 1, &c.d),
    }
}

/// One camera's undistort-rectify maps (`CV_16SC2` + `CV_16UC1`: remap's fast fixed-point form).
fn maps(c: &CameraModel) -> opencv::Result<(Mat, Mat)> {
    let (k, d, r, p) = (mat_f64(3, 3, &c.k)?, distortion(c)?, mat_f64(3, 3, &c.r)?, mat_f64(3, 4, &c.p)?);
    let size = Size::new(c.width as i32, c.height as i32);
    let (mut m1, mut m2) = (Mat::default(), Mat::default());
    match c.model {
        DistortionModel::Equidistant => calib3d::fisheye_init_undistort_rectify_map(&k, &d, &r, &p, size, CV_16SC2, &mut m1, &mut m2)?,
        _ => calib3d::init_undistort_rectify_map(&k, &d, &r, &p, size, CV_16SC2, &mut m1, &mut m2)?,
    }
    Ok((m1, m2))
}

/// The cameras of a pair calibrated as OpenCV's `stereoCalibrate` gives it — each camera's `K`
/// and `D`, and the right camera's pose `R`, `T` relative to the left — with the rectifying
/// rotations and projections OpenCV's `stereoRectify` computes for a `width`×`height` image
/// (`CALIB_ZERO_DISPARITY`, its default: `Δcx = 0`; no scaling, `alpha = −1`). The equidistant
/// model goes through `cv::fisheye::stereoRectify` (balance 0).
#[allow(clippy::too_many_arguments)]
pub fn stereo_rectify(
    width: u32,
    height: u32,
    model: DistortionModel,
    k1: [f64; 9],
    d1: &[f64],
    k2: [f64; 9],
    d2: &[f64],
    r: [f64; 9],
    t: [f64; 3],
) -> Result<StereoCameras, RectifyError> {
    let camera = |k: [f64; 9], d: &[f64]| CameraModel {
        width,
        height,
        k,
        model,
        d: d.to_vec(),
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, 0.0, 0.0, 1.0, 0.0],
    };
    let (mut left, mut right) = (camera(k1, d1), camera(k2, d2));
    // The raw cameras on their own (their R and P are placeholders until stereoRectify's).
    left.validate("left")?;
    right.validate("right")?;
    if r.iter().chain(&t).any(|v| !v.is_finite()) {
        return Err(CameraError::new("R/T", "have non-finite values").into());
    }
    let tn = (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt();
    // R and T are finite here, so is |T|.
    if tn <= 0.0 {
        return Err(CameraError::new("T", "is zero: the two cameras are at one place (no baseline)").into());
    }
    let size = Size::new(width as i32, height as i32);
    let (km1, dm1, km2, dm2) = (mat_f64(3, 3, &k1)?, distortion(&left)?, mat_f64(3, 3, &k2)?, distortion(&right)?);
    let (rm, tm) = (mat_f64(3, 3, &r)?, mat_f64(3, 1, &t)?);
    let (mut r1, mut r2, mut p1, mut p2, mut q) = (Mat::default(), Mat::default(), Mat::default(), Mat::default(), Mat::default());
    match model {
        DistortionModel::Equidistant => calib3d::fisheye_stereo_rectify(
            &km1,
            &dm1,
            &km2,
            &dm2,
            size,
            &rm,
            &tm,
            &mut r1,
            &mut r2,
            &mut p1,
            &mut p2,
            &mut q,
            calib3d::CALIB_ZERO_DISPARITY,
            size,
            0.0,
            1.0,
        )?,
        _ => calib3d::stereo_rectify(
            &km1,
            &dm1,
            &km2,
            &dm2,
            size,
            &rm,
            &tm,
            &mut r1,
            &mut r2,
            &mut p1,
            &mut p2,
            &mut q,
            calib3d::CALIB_ZERO_DISPARITY,
            -1.0,
            size,
            None,
            None,
        )?,
    }
    let arr = |m: &Mat, n: usize| -> Result<Vec<f64>, RectifyError> {
        let v = values_f64(m)?;
        if v.len() != n {
            return Err(CameraError::new("R/T", format!("stereoRectify gave {} values where {n} were due", v.len())).into());
        }
        Ok(v)
    };
    left.r.copy_from_slice(&arr(&r1, 9)?);
    right.r.copy_from_slice(&arr(&r2, 9)?);
    left.p.copy_from_slice(&arr(&p1, 12)?);
    right.p.copy_from_slice(&arr(&p2, 12)?);
    let cameras = StereoCameras { left, right };
    // A vertical pair (|T_y| > |T_x|) rectifies to images stacked in columns: not a stereo pair
    // this pipeline matches (its disparity runs along rows).
    if t[1].abs() > t[0].abs() {
        return Err(CameraError::new(
            "T",
            format!(
                "[{} {} {}] puts the right camera above or below the left: the pair must be side by side",
                t[0], t[1], t[2]
            ),
        )
        .into());
    }
    cameras.validate()?;
    Ok(cameras)
}

/// One pair's undistort-rectify maps.
pub struct Rectifier {
    cameras: StereoCameras,
    calibration: Calibration,
    maps: [(Mat, Mat); 2],
}

impl std::fmt::Debug for Rectifier {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Rectifier")
            .field("size", &self.cameras.size())
            .field("calibration", &self.calibration)
            .finish()
    }
}

impl Rectifier {
    /// Checks the cameras and computes both maps.
    pub fn new(cameras: &StereoCameras) -> Result<Self, RectifyError> {
        cameras.validate()?;
        Ok(Self {
            maps: [maps(&cameras.left)?, maps(&cameras.right)?],
            calibration: cameras.rectified_calibration(),
            cameras: cameras.clone(),
        })
    }

    /// The rectified left camera (and the pair's baseline and right principal point).
    pub fn calibration(&self) -> Calibration {
        self.calibration
    }

    pub fn cameras(&self) -> &StereoCameras {
        &self.cameras
    }

    fn check(&self, field: &'static str, img: &Mat) -> Result<(), RectifyError> {
        let (w, h) = self.cameras.size();
        if img.cols() != w as i32 || img.rows() != h as i32 {
            return Err(RectifyError::Size {
                field,
                width: img.cols(),
                height: img.rows(),
                cal_width: w,
                cal_height: h,
            });
        }
        Ok(())
    }

    /// Both images remapped (bilinear; pixels that map outside the raw image are black), the
    /// right one on a second thread: OpenCV's own loops run on the calling thread
    /// (`runtime.opencv_threads = 1`), and nothing else of the frame runs before its pair is
    /// rectified, so the two remaps take one core each (6.2 → 3.2 ms per 1242×375 pair on the
    /// 2-core AMD EPYC, `farsight bench`'s rectify line).
    pub fn rectify(&self, left: &Mat, right: &Mat) -> Result<(Mat, Mat), RectifyError> {
        self.check("left", left)?;
        self.check("right", right)?;
        let remap = |img: &Mat, (m1, m2): &(Mat, Mat)| -> opencv::Result<Mat> {
            let mut out = Mat::default();
            imgproc::remap(
                img,
                &mut out,
                m1,
                m2,
                imgproc::INTER_LINEAR,
                core::BORDER_CONSTANT,
                core::Scalar::all(0.0),
            )?;
            Ok(out)
        };
        let (l, r) = std::thread::scope(|s| {
            let right = s.spawn(|| remap(right, &self.maps[1]));
            let l = remap(left, &self.maps[0]);
            (l, right.join())
        });
        let r = r.map_err(|_| RectifyError::Panicked)?;
        Ok((l?, r?))
    }

    /// The frame with its pair rectified and the rectified calibration.
    pub fn rectify_frame(&self, frame: Frame) -> Result<Frame, RectifyError> {
        let FrameInput::Stereo { left, right } = &frame.input else {
            return Err(RectifyError::Depth);
        };
        let (left, right) = self.rectify(left, right)?;
        Ok(Frame {
            input: FrameInput::Stereo { left, right },
            calibration: self.calibration,
            ..frame
        })
    }
}

/// Cameras whose maps [`Rectifiers::global`] keeps (each pair's maps take 12 bytes per pixel:
/// 5.6 MB at 1242×375); beyond, the least recently used is dropped and built again when it
/// comes back.
pub const MAX_CACHED_CAMERAS: usize = 16;

struct Entry {
    camera: String,
    rectifier: Arc<Rectifier>,
    used: u64,
}

/// The maps of every camera id that sent unrectified pairs, built once per calibration.
pub struct Rectifiers {
    cap: usize,
    inner: Mutex<(u64, Vec<Entry>)>,
}

impl std::fmt::Debug for Rectifiers {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Rectifiers").field("cameras", &self.len()).finish()
    }
}

impl Rectifiers {
    /// A cache of at most `cap` cameras (at least one).
    pub fn new(cap: usize) -> Self {
        Self {
            cap: cap.max(1),
            inner: Mutex::new((0, Vec::new())),
        }
    }

    /// The process's cache (the sidecar's workers share it), of [`MAX_CACHED_CAMERAS`].
    pub fn global() -> &'static Rectifiers {
        static GLOBAL: OnceLock<Rectifiers> = OnceLock::new();
        GLOBAL.get_or_init(|| Rectifiers::new(MAX_CACHED_CAMERAS))
    }

    /// Cameras held.
    pub fn len(&self) -> usize {
        self.inner.lock().unwrap_or_else(|p| p.into_inner()).1.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The rectifier of `camera` for `cameras`: the one kept when its calibration is the same,
    /// else built (outside the lock) and kept in place of the camera's old one.
    pub fn get(&self, camera: &str, cameras: &StereoCameras) -> Result<Arc<Rectifier>, RectifyError> {
        {
            let mut g = self.inner.lock().unwrap_or_else(|p| p.into_inner());
            let (clock, entries) = &mut *g;
            *clock += 1;
            if let Some(e) = entries.iter_mut().find(|e| e.camera == camera && e.rectifier.cameras == *cameras) {
                e.used = *clock;
                return Ok(e.rectifier.clone());
            }
        }
        let rectifier = Arc::new(Rectifier::new(cameras)?);
        let mut g = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        let (clock, entries) = &mut *g;
        entries.retain(|e| e.camera != camera);
        if entries.len() >= self.cap {
            if let Some(oldest) = entries.iter().enumerate().min_by_key(|(_, e)| e.used).map(|(i, _)| i) {
                entries.swap_remove(oldest);
            }
        }
        entries.push(Entry {
            camera: camera.to_string(),
            rectifier: rectifier.clone(),
            used: *clock,
        });
        Ok(rectifier)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::CV_8UC3;

    /// KITTI-like cameras: the left one distorted and turned, the right one rectified.
    fn cameras() -> StereoCameras {
        let p = |tx: f64| [700.0, 0.0, 320.0, tx, 0.0, 700.0, 120.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        let mut left = CameraModel::rectified(640, 240, p(0.0));
        left.d = vec![-0.2, 0.05, 0.001, -0.0005, 0.0];
        let (c, s) = (0.02f64.cos(), 0.02f64.sin());
        left.r = [c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c];
        StereoCameras {
            left,
            right: CameraModel::rectified(640, 240, p(-0.5 * 700.0)),
        }
    }

    fn image(w: i32, h: i32) -> Mat {
        let mut m = Mat::new_rows_cols_with_default(h, w, CV_8UC3, core::Scalar::all(0.0)).unwrap();
        for (i, b) in m.data_bytes_mut().unwrap().iter_mut().enumerate() {
            *b = (i % 251) as u8;
        }
        m
    }

    #[test]
    fn maps_remap_the_pair_and_keep_the_size() {
        let r = Rectifier::new(&cameras()).unwrap();
        let (l, rr) = r.rectify(&image(640, 240), &image(640, 240)).unwrap();
        assert_eq!((l.cols(), l.rows(), rr.cols(), rr.rows()), (640, 240, 640, 240));
        // The right camera is rectified already: its image comes back as it was.
        let src = image(640, 240);
        let diff = core::norm2(&rr, &src, core::NORM_INF, &core::no_array()).unwrap();
        assert!(diff <= 1.0, "{diff}");
        // The left one moved.
        assert!(core::norm2(&l, &src, core::NORM_INF, &core::no_array()).unwrap() > 10.0);
        assert!((r.calibration().baseline_m - 0.5).abs() < 1e-12);
        let e = r.rectify(&image(640, 241), &image(640, 240)).unwrap_err().to_string();
        assert!(e.starts_with("left: image 640x241 differs from the calibration's 640x240"), "{e}");
        let e = r.rectify(&image(640, 240), &image(320, 240)).unwrap_err().to_string();
        assert!(e.starts_with("right:"), "{e}");
    }

    #[test]
    fn the_cache_keeps_one_rectifier_per_camera_and_calibration() {
        let cache = Rectifiers::new(2);
        let c = cameras();
        let a = cache.get("cam0", &c).unwrap();
        assert!(Arc::ptr_eq(&a, &cache.get("cam0", &c).unwrap()));
        // A new calibration of the same camera: built again, the old one dropped.
        let mut c2 = c.clone();
        c2.left.d[0] = -0.1;
        let b = cache.get("cam0", &c2).unwrap();
        assert!(!Arc::ptr_eq(&a, &b));
        assert_eq!(cache.len(), 1);
        cache.get("cam1", &c).unwrap();
        cache.get("cam0", &c2).unwrap();
        // Full: the least recently used (cam1) goes.
        cache.get("cam2", &c).unwrap();
        assert_eq!(cache.len(), 2);
        assert!(Arc::ptr_eq(&b, &cache.get("cam0", &c2).unwrap()));
        let mut bad = c.clone();
        bad.right.k = [0.0; 9];
        assert!(cache.get("cam3", &bad).unwrap_err().to_string().starts_with("right.K"));
    }

    #[test]
    fn stereo_rectify_gives_a_pair_with_the_baseline_of_t() {
        let k = [700.0, 0.0, 320.0, 0.0, 700.0, 120.0, 0.0, 0.0, 1.0];
        let (c, s) = (0.01f64.cos(), 0.01f64.sin());
        let r = [c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c];
        let d = [-0.1, 0.01, 0.0, 0.0, 0.0];
        let cams = stereo_rectify(640, 240, DistortionModel::PlumbBob, k, &d, k, &d, r, [-0.3, 0.001, 0.002]).unwrap();
        let cal = cams.rectified_calibration();
        assert!((cal.baseline_m - (0.09f64 + 1e-6 + 4e-6).sqrt()).abs() < 1e-6, "{cal:?}");
        assert!((cal.fx - 700.0).abs() < 1e-9, "{cal:?}");
        assert!(cal.disparity_offset_px().abs() < 1e-9, "{cal:?}");
        assert!(cams.needs_remap());
        let e = stereo_rectify(640, 240, DistortionModel::PlumbBob, k, &d, k, &d, r, [0.0; 3]).unwrap_err();
        assert!(e.to_string().starts_with("T: is zero"), "{e}");
        let e = stereo_rectify(640, 240, DistortionModel::PlumbBob, k, &d, k, &d, r, [0.0, -0.3, 0.0]).unwrap_err();
        assert!(e.to_string().starts_with("T: "), "{e}");
        let e = stereo_rectify(640, 240, DistortionModel::PlumbBob, [0.0; 9], &d, k, &d, r, [-0.3, 0.0, 0.0]).unwrap_err();
        assert!(e.to_string().starts_with("left.K: is singular"), "{e}");
    }
}
