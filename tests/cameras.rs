//! Bring your own camera (docs/CAMERAS.md), on real pairs:
//!
//! * the Middlebury Motorcycle pair through `detect --calib calib.txt`: depth against
//!   `Z = f·b / (d_gt + doffs)` from `disp0GT.pfm` (its principal points differ by `doffs`);
//! * KITTI odometry pairs made raw here with OpenCV — each camera distorted and turned by a known
//!   K/D/R — with their calibration written as ROS camera_info YAML and as an OpenCV FileStorage
//!   YAML (K1 D1 K2 D2 R T, rectified by `stereoRectify`): rectified back, their disparity and
//!   detections against the undistorted pair's;
//! * the same raw pairs as an `image_raw` MCAP recording (written by the PyPI mcap writer, see
//!   tests/recordings.rs), in process and through a sidecar: the answers of the rectified pairs;
//! * plain drives of two image folders and of two videos (encoded by Debian's ffmpeg) through
//!   `eval` and `replay --realtime`, with tracks; `detect --kitti` on an odometry sequence;
//! * bad calibrations, folders and videos: one line naming the field or file, never a panic.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use farsight::commands::args::{self, CalibArgs, InputArgs};
use farsight::eval::kitti::{KittiCalib, KittiSource};
use farsight::eval::replay::{self, RecordingFrames, RunOptions};
use farsight::frame::camera::{CameraModel, DistortionModel, StereoCameras};
use farsight::frame::{Detection, FrameInput};
use farsight::pipeline::{FrameResult, Mode};
use farsight::recordings::mcap_in::{McapOptions, Recording};
use opencv::core::{self, FileStorageTrait, Mat, Point2f, Size, Vector, CV_32F};
use opencv::prelude::*;
use opencv::{calib3d, imgcodecs, imgproc};

const SEQ: &str = "kitti/odometry/sequences/00";
/// The odometry pairs made raw.
const FRAMES: [&str; 3] = ["000000", "000004", "000008"];

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("farsight-cameras-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn farsight(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_farsight"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap()
}

/// Runs the binary, asserts success; returns stdout.
fn ok(args: &[&str]) -> String {
    let out = farsight(args);
    assert!(
        out.status.success(),
        "farsight {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// Asserts failure with exactly one stderr line containing every needle, and no panic.
fn fails_with(args: &[&str], needles: &[&str]) {
    let out = farsight(args);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{args:?} succeeded: {stderr}");
    assert!(!stderr.contains("panicked"), "{args:?} panicked: {stderr}");
    let lines: Vec<&str> = stderr
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.contains(" INFO ") && !l.starts_with("drive "))
        .collect();
    assert_eq!(lines.len(), 1, "{args:?}: expected one line, got {stderr}");
    for n in needles {
        assert!(lines[0].contains(n), "{args:?}: {:?} lacks {n:?}", lines[0]);
    }
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn mat(rows: i32, cols: i32, v: &[f64]) -> Mat {
    farsight::stages::rectify::mat_f64(rows, cols, v).unwrap()
}

fn values(m: &Mat) -> Vec<f64> {
    farsight::stages::rectify::values_f64(m).unwrap()
}

fn rotation(v: [f64; 3]) -> [f64; 9] {
    let mut r = Mat::default();
    calib3d::rodrigues_def(&mat(3, 1, &v), &mut r).unwrap();
    values(&r).try_into().unwrap()
}

/// The raw image a camera would have taken of `rectified`: for every raw pixel, where OpenCV's
/// `undistortPoints` puts it in the rectified image (K, D, R, P), sampled bilinearly.
fn distort(rectified: &Mat, c: &CameraModel) -> Mat {
    let (w, h) = (c.width as i32, c.height as i32);
    let mut pts = Vector::<Point2f>::with_capacity((w * h) as usize);
    for y in 0..h {
        for x in 0..w {
            pts.push(Point2f::new(x as f32, y as f32));
        }
    }
    let mut out = Vector::<Point2f>::new();
    let criteria = core::TermCriteria::new(core::TermCriteria_COUNT + core::TermCriteria_EPS, 50, 1e-8).unwrap();
    let d = if c.d.is_empty() {
        Mat::default()
    } else {
        mat(c.d.len() as i32, 1, &c.d)
    };
    calib3d::undistort_points_iter(&pts, &mut out, &mat(3, 3, &c.k), &d, &mat(3, 3, &c.r), &mat(3, 4, &c.p), criteria).unwrap();
    let mut mx = Mat::new_rows_cols_with_default(h, w, CV_32F, 0.into()).unwrap();
    let mut my = Mat::new_rows_cols_with_default(h, w, CV_32F, 0.into()).unwrap();
    {
        let (xs, ys) = (mx.data_typed_mut::<f32>().unwrap(), my.data_typed_mut::<f32>().unwrap());
        for (i, p) in out.iter().enumerate() {
            xs[i] = p.x;
            ys[i] = p.y;
        }
    }
    let mut raw = Mat::default();
    imgproc::remap(
        rectified,
        &mut raw,
        &mx,
        &my,
        imgproc::INTER_LINEAR,
        core::BORDER_CONSTANT,
        0.into(),
    )
    .unwrap();
    raw
}

/// The sequence's rectified camera: fx, cx, cy, baseline (ROS projections of P2/P3).
fn kitti_projections(seq: &Path) -> ([f64; 12], [f64; 12]) {
    let c = KittiCalib::parse("calib.txt", &std::fs::read_to_string(seq.join("calib.txt")).unwrap())
        .unwrap()
        .calibration();
    let p = |tx: f64| [c.fx, 0.0, c.cx, tx, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0];
    (p(0.0), p(-c.fx * c.baseline_m))
}

/// Rig 1 (ROS camera_info): the rectified cameras are KITTI's P2/P3; each raw camera has its
/// own K, a plumb_bob distortion and a rotation of about half a degree.
fn ros_rig(seq: &Path) -> StereoCameras {
    let (pl, pr) = kitti_projections(seq);
    let camera = |k: [f64; 9], d: Vec<f64>, r: [f64; 9], p: [f64; 12]| CameraModel {
        width: 1241,
        height: 376,
        k,
        model: DistortionModel::PlumbBob,
        d,
        r,
        p,
    };
    StereoCameras {
        left: camera(
            [705.0, 0.0, 612.0, 0.0, 708.0, 190.0, 0.0, 0.0, 1.0],
            vec![-0.24, 0.07, 0.0008, -0.0006, 0.0],
            rotation([0.004, -0.008, 0.003]),
            pl,
        ),
        right: camera(
            [712.0, 0.0, 600.0, 0.0, 710.0, 182.0, 0.0, 0.0, 1.0],
            vec![-0.21, 0.05, -0.0005, 0.0007, 0.0],
            rotation([-0.003, 0.006, -0.002]),
            pr,
        ),
    }
}

/// What an OpenCV stereo calibration file holds, and the cameras `stereoRectify` makes of it.
struct OpenCvRig {
    k1: Vec<f64>,
    d1: Vec<f64>,
    k2: Vec<f64>,
    d2: Vec<f64>,
    r: [f64; 9],
    t: [f64; 3],
    cameras: StereoCameras,
}

/// Rig 2 (OpenCV K1 D1 K2 D2 R T): the raw cameras and their pose, and what OpenCV's
/// `stereoRectify` makes of them (computed here; fy equal to KITTI's f and |T| to its baseline,
/// so the rectified pair is KITTI's geometry up to the principal point).
fn opencv_rig(seq: &Path) -> OpenCvRig {
    let (pl, pr) = kitti_projections(seq);
    let (f, b) = (pl[0], -pr[3] / pl[0]);
    let k1 = vec![713.0, 0.0, 615.0, 0.0, f, 188.0, 0.0, 0.0, 1.0];
    let k2 = vec![709.0, 0.0, 603.0, 0.0, f, 183.0, 0.0, 0.0, 1.0];
    let d1 = vec![-0.23, 0.06, 0.0007, -0.0004, 0.0];
    let d2 = vec![-0.2, 0.045, -0.0006, 0.0005, 0.0];
    let r = rotation([0.003, -0.009, 0.004]);
    let dir: [f64; 3] = [-1.0, 0.012, 0.02];
    let n = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]).sqrt();
    let t = [b * dir[0] / n, b * dir[1] / n, b * dir[2] / n];
    let (mut r1, mut r2, mut p1, mut p2, mut q) = (Mat::default(), Mat::default(), Mat::default(), Mat::default(), Mat::default());
    let size = Size::new(1241, 376);
    calib3d::stereo_rectify(
        &mat(3, 3, &k1),
        &mat(5, 1, &d1),
        &mat(3, 3, &k2),
        &mat(5, 1, &d2),
        size,
        &mat(3, 3, &r),
        &mat(3, 1, &t),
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
    )
    .unwrap();
    let camera = |k: &[f64], d: &[f64], r: &Mat, p: &Mat| CameraModel {
        width: 1241,
        height: 376,
        k: k.try_into().unwrap(),
        model: DistortionModel::PlumbBob,
        d: d.to_vec(),
        r: values(r).try_into().unwrap(),
        p: values(p).try_into().unwrap(),
    };
    let cams = StereoCameras {
        left: camera(&k1, &d1, &r1, &p1),
        right: camera(&k2, &d2, &r2, &p2),
    };
    OpenCvRig {
        k1,
        d1,
        k2,
        d2,
        r,
        t,
        cameras: cams,
    }
}

/// A ROS camera_info YAML as camera_calibration_parsers writes it.
fn ros_yaml(name: &str, c: &CameraModel) -> String {
    let list = |v: &[f64]| v.iter().map(|x| format!("{x:.10}")).collect::<Vec<_>>().join(", ");
    format!(
        "image_width: {}\nimage_height: {}\ncamera_name: {name}\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [{}]\ndistortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: {}\n  data: [{}]\nrectification_matrix:\n  rows: 3\n  cols: 3\n  data: [{}]\nprojection_matrix:\n  rows: 3\n  cols: 4\n  data: [{}]\n",
        c.width,
        c.height,
        list(&c.k),
        c.d.len(),
        list(&c.d),
        list(&c.r),
        list(&c.p)
    )
}

/// The raw pairs of both rigs and their calibration files, made once.
struct Raw {
    dir: PathBuf,
    seq: PathBuf,
    ros: StereoCameras,
    /// Per rig: (calib, calib_right) files; raw pairs in `dir/<rig>/{left,right}/<id>.png`.
    ros_files: (PathBuf, PathBuf),
    opencv_file: PathBuf,
}

impl Raw {
    fn pair(&self, rig: &str, id: &str) -> (PathBuf, PathBuf) {
        (
            self.dir.join(rig).join("left").join(format!("{id}.png")),
            self.dir.join(rig).join("right").join(format!("{id}.png")),
        )
    }
}

fn raw(data: &Path) -> &'static Raw {
    static RAW: OnceLock<Raw> = OnceLock::new();
    RAW.get_or_init(|| {
        let seq = data.join(SEQ);
        let dir = tmpdir("raw");
        let ros = ros_rig(&seq);
        let OpenCvRig {
            k1,
            d1,
            k2,
            d2,
            r,
            t,
            cameras: cv,
        } = opencv_rig(&seq);
        for (rig, cams) in [("ros", &ros), ("opencv", &cv)] {
            for side in ["left", "right"] {
                std::fs::create_dir_all(dir.join(rig).join(side)).unwrap();
            }
            for id in FRAMES {
                for (side, folder, cam) in [("left", "image_2", &cams.left), ("right", "image_3", &cams.right)] {
                    let img = imgcodecs::imread(s(&seq.join(folder).join(format!("{id}.png"))), imgcodecs::IMREAD_COLOR).unwrap();
                    let out = dir.join(rig).join(side).join(format!("{id}.png"));
                    assert!(imgcodecs::imwrite(s(&out), &distort(&img, cam), &Vector::new()).unwrap());
                }
            }
        }
        let ros_files = (dir.join("left.yaml"), dir.join("right.yaml"));
        std::fs::write(&ros_files.0, ros_yaml("stereo/left", &ros.left)).unwrap();
        std::fs::write(&ros_files.1, ros_yaml("stereo/right", &ros.right)).unwrap();
        // OpenCV's own writer: what a stereoCalibrate user saves.
        let opencv_file = dir.join("stereo.yml");
        let mut fs = core::FileStorage::new(s(&opencv_file), core::FileStorage_WRITE, "").unwrap();
        fs.write_i32("image_width", 1241).unwrap();
        fs.write_i32("image_height", 376).unwrap();
        for (name, m) in [
            ("K1", mat(3, 3, &k1)),
            ("D1", mat(1, 5, &d1)),
            ("K2", mat(3, 3, &k2)),
            ("D2", mat(1, 5, &d2)),
            ("R", mat(3, 3, &r)),
            ("T", mat(3, 1, &t)),
        ] {
            fs.write_mat(name, &m).unwrap();
        }
        fs.release().unwrap();
        Raw {
            dir,
            seq,
            ros,
            ros_files,
            opencv_file,
        }
    })
}

/// The boxes as lines, for messages.
fn listing(d: &[Detection]) -> String {
    d.iter()
        .map(|x| {
            format!(
                "{} {:.2} {:?} {:?}",
                x.class_name,
                x.score,
                x.branch,
                x.bbox.to_array().map(|v| v.round())
            )
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// Share of `a`'s boxes with a box of the same class in `b` at IoU ≥ 0.8.
fn matched_share(a: &[Detection], b: &[Detection]) -> f64 {
    let hits = a
        .iter()
        .filter(|x| b.iter().any(|y| y.class_name == x.class_name && x.bbox.iou(&y.bbox) >= 0.8))
        .count();
    if a.is_empty() {
        1.0
    } else {
        hits as f64 / a.len() as f64
    }
}

/// Disparities `f·b / Z` of two results' depth maps: the median absolute difference over the
/// pixels where both have a depth, and how many those are.
fn disparity_error(a: &FrameResult, b: &FrameResult, fb_a: f64, fb_b: f64) -> (f64, usize) {
    let (da, db) = (a.depth.as_ref().unwrap(), b.depth.as_ref().unwrap());
    let (za, zb) = (da.metres.data_typed::<f32>().unwrap(), db.metres.data_typed::<f32>().unwrap());
    let mut diff: Vec<f64> = za
        .iter()
        .zip(zb)
        .filter(|(x, y)| **x > 0.0 && **y > 0.0)
        .map(|(x, y)| (fb_a / f64::from(*x) - fb_b / f64::from(*y)).abs())
        .collect();
    let n = diff.len();
    diff.sort_by(f64::total_cmp);
    (diff.get(n / 2).copied().unwrap_or(f64::INFINITY), n)
}

fn input(left: &Path, right: &Path, calib: &Path, calib_right: Option<&Path>) -> InputArgs {
    InputArgs {
        left: Some(left.into()),
        right: Some(right.into()),
        calib: CalibArgs {
            calib: Some(calib.into()),
            calib_right: calib_right.map(Into::into),
            ..Default::default()
        },
        ..Default::default()
    }
}

/// A grey PFM (Middlebury's ground truth: `Pf`, width height, a negative scale for little-endian
/// floats, rows bottom to top; `inf` = unknown) as rows top to bottom. The scale is only the byte
/// order here: the values are disparities in pixels.
fn pfm(path: &Path) -> (usize, usize, Vec<f32>) {
    let bytes = std::fs::read(path).unwrap();
    let mut lines = 0;
    let start = bytes
        .iter()
        .position(|&b| {
            lines += usize::from(b == b'\n');
            lines == 3
        })
        .unwrap()
        + 1;
    let header = String::from_utf8_lossy(&bytes[..start]).to_string();
    let mut words = header.split_whitespace();
    assert_eq!(words.next(), Some("Pf"), "{header}");
    let (w, h): (usize, usize) = (words.next().unwrap().parse().unwrap(), words.next().unwrap().parse().unwrap());
    let little = words.next().unwrap().parse::<f32>().unwrap() < 0.0;
    let v: Vec<f32> = bytes[start..]
        .chunks_exact(4)
        .map(|c| {
            let a = [c[0], c[1], c[2], c[3]];
            if little {
                f32::from_le_bytes(a)
            } else {
                f32::from_be_bytes(a)
            }
        })
        .collect();
    assert_eq!(v.len(), w * h);
    let rows: Vec<f32> = (0..h).rev().flat_map(|y| v[y * w..(y + 1) * w].to_vec()).collect();
    (w, h, rows)
}

#[test]
fn middlebury_depth_agrees_with_the_ground_truth() {
    let Some(data) = common::require_shared("middlebury_depth_agrees_with_the_ground_truth") else {
        return;
    };
    let m = data.join("middlebury2014/trainingQ/Motorcycle");
    let dir = tmpdir("middlebury");
    let depth = dir.join("depth.png");
    let json: serde_json::Value = serde_json::from_str(&ok(&[
        "detect",
        "--left",
        s(&m.join("im0.png")),
        "--right",
        s(&m.join("im1.png")),
        "--calib",
        s(&m.join("calib.txt")),
        "--depth-out",
        s(&depth),
    ]))
    .unwrap();
    assert!(json.get("rectified").is_none(), "a rectified pair is not remapped: {json}");
    let z = farsight::image_io::read_depth_png("depth", &depth, 4096).unwrap();
    let (w, h, g) = pfm(&m.join("disp0GT.pfm"));
    assert_eq!((w, h), (z.width() as usize, z.height() as usize));
    // Z = f·b / (d_gt + doffs), from the file's own numbers.
    let (f, b_m, doffs) = (999.421, 0.193001, 32.778);
    let est = z.metres.data_typed::<f32>().unwrap();
    let mut rel: Vec<f64> = g
        .iter()
        .zip(est)
        .filter(|(d, e)| d.is_finite() && **d > 0.0 && **e > 0.0)
        .map(|(d, e)| {
            let truth = f * b_m / (f64::from(*d) + doffs);
            (f64::from(*e) - truth).abs() / truth
        })
        .collect();
    let known = g.iter().filter(|d| d.is_finite() && **d > 0.0).count();
    assert!(
        rel.len() * 10 > known * 7,
        "{} of {known} ground-truth pixels have a depth",
        rel.len()
    );
    rel.sort_by(f64::total_cmp);
    let median = rel[rel.len() / 2];
    // Without doffs (f·b / d_gt) the depths would be 1.5 to 5.7 times the truth (d_gt 7–65 px).
    assert!(median <= 0.05, "median relative depth error {median:.4}");
    eprintln!(
        "middlebury Motorcycle: median relative depth error {median:.4} over {} pixels",
        rel.len()
    );
    // doctor says what it read.
    let doctor = ok(&[
        "doctor",
        "--calib",
        s(&m.join("calib.txt")),
        "--grpc-addr",
        "127.0.0.1:0",
        "--http-addr",
        "127.0.0.1:0",
    ]);
    assert!(
        doctor.contains("Δcx: 32.778 px") && doctor.contains("baseline: 0.1930 m"),
        "{doctor}"
    );
    assert!(
        doctor.contains("rectified: no: the calibration describes a rectified pair"),
        "{doctor}"
    );
}

#[test]
fn distorted_kitti_pairs_rectify_back_from_ros_and_opencv_calibrations() {
    let Some(data) = common::require_shared("distorted_kitti_pairs_rectify_back_from_ros_and_opencv_calibrations") else {
        return;
    };
    let raw = raw(&data);
    let p = common::pipeline();
    let source = KittiSource::open(&raw.seq).unwrap();
    let (l0, r0) = raw.pair("ros", FRAMES[0]);
    let mut counts = Vec::new();
    for (rig, files) in [
        ("ros", (raw.ros_files.0.as_path(), Some(raw.ros_files.1.as_path()))),
        ("opencv", (raw.opencv_file.as_path(), None)),
    ] {
        let (mut reference, mut rectified) = (Vec::new(), Vec::new());
        for id in FRAMES {
            let truth = source.frame(id, 4096).unwrap();
            let want = p.run(&truth, Mode::Near).unwrap();
            let (l, r) = raw.pair(rig, id);
            let (frame, was) = args::read_frame(&input(&l, &r, files.0, files.1), 4096).unwrap();
            assert!(was, "{rig}: the raw pair is rectified");
            let c = frame.calibration;
            assert!((c.fx - truth.calibration.fx).abs() < 1e-6, "{rig}: {c:?}");
            assert!((c.baseline_m - truth.calibration.baseline_m).abs() < 1e-6, "{rig}: {c:?}");
            let got = p.run(&frame, Mode::Near).unwrap();
            let (err, n) = disparity_error(&got, &want, c.focal_baseline(), truth.calibration.focal_baseline());
            assert!(n > 200_000, "{rig} {id}: {n} pixels with a depth in both");
            assert!(err <= 0.5, "{rig} {id}: median disparity error {err:.3} px");
            eprintln!("{rig} {id}: median disparity error {err:.3} px over {n} pixels");
            reference.extend(want.detections);
            rectified.extend(got.detections);
        }
        // The near branch's boxes (mode near: the full frame, every frame). The far branch's are
        // 6–15 px tall, scored near its threshold, and move with any resampling of the image (two
        // bilinear ones here), as with video compression (tests/recordings.rs): docs/CAMERAS.md.
        let (a, b) = (matched_share(&reference, &rectified), matched_share(&rectified, &reference));
        assert!(reference.len() >= 6, "{rig}: {} reference detections", reference.len());
        assert!(
            a >= 0.9 && b >= 0.9,
            "{rig}: {a:.2} of {} reference and {b:.2} of {} rectified boxes match at IoU 0.8\nreference:\n{}\nrectified:\n{}",
            reference.len(),
            rectified.len(),
            listing(&reference),
            listing(&rectified)
        );
        counts.push((rig, reference.len(), rectified.len(), a, b));
    }
    eprintln!("detections (reference, rectified, shares matched): {counts:?}");
    // The command line says the pair was rectified, and in which camera the boxes are.
    let json: serde_json::Value = serde_json::from_str(&ok(&[
        "detect",
        "--left",
        s(&l0),
        "--right",
        s(&r0),
        "--calib",
        s(&raw.ros_files.0),
        "--calib-right",
        s(&raw.ros_files.1),
        "--mode",
        "near",
    ]))
    .unwrap();
    let rect = &json["rectified"];
    assert!((rect["fx"].as_f64().unwrap() - raw.ros.left.p[0]).abs() < 1e-9, "{json}");
    assert!((rect["cx_right"].as_f64().unwrap() - raw.ros.right.p[2]).abs() < 1e-9, "{json}");
    // --rectify no takes the raw pair as it is: another answer.
    let (frame, was) = args::read_frame(
        &InputArgs {
            calib: CalibArgs {
                rectify: farsight::calibration::RectifyMode::No,
                ..input(&l0, &r0, &raw.ros_files.0, Some(&raw.ros_files.1)).calib
            },
            ..input(&l0, &r0, &raw.ros_files.0, Some(&raw.ros_files.1))
        },
        4096,
    )
    .unwrap();
    assert!(!was && matches!(frame.input, FrameInput::Stereo { .. }));
}

#[test]
fn an_image_raw_recording_gives_the_answers_of_its_rectified_pairs() {
    let Some(data) = common::require_shared("an_image_raw_recording_gives_the_answers_of_its_rectified_pairs") else {
        return;
    };
    let raw = raw(&data);
    let python = farsight::inference::cache_dir().join("venv-mcap/bin/python");
    assert!(
        python.is_file(),
        "{} missing — run deploy/setup.sh (deploy/mcap-tools.sh)",
        python.display()
    );
    let dir = tmpdir("mcap");
    let times: Vec<f64> = std::fs::read_to_string(raw.seq.join("times.txt"))
        .unwrap()
        .lines()
        .map(|l| l.trim().parse().unwrap())
        .collect();
    let stamps: Vec<u64> = FRAMES
        .iter()
        .map(|id| 1_700_000_000_000_000_000 + (times[id.parse::<usize>().unwrap()] * 1e9).round() as u64)
        .collect();
    let cam = |c: &CameraModel| {
        serde_json::json!({"width": c.width, "height": c.height, "distortion_model": "plumb_bob",
            "d": c.d, "k": c.k, "r": c.r, "p": c.p})
    };
    let cams = serde_json::json!({"stamps": stamps, "left": cam(&raw.ros.left), "right": cam(&raw.ros.right)});
    let pairs = raw.dir.join("ros");
    std::fs::write(pairs.join("cameras.json"), cams.to_string()).unwrap();
    let bag = dir.join("raw.mcap");
    let tool = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/recordings/mcap_tool.py");
    let o = Command::new(&python)
        .arg(&tool)
        .args(["ros2-raw", s(&pairs), s(&bag)])
        .output()
        .unwrap();
    assert!(o.status.success(), "mcap_tool.py ros2-raw: {}", String::from_utf8_lossy(&o.stderr));
    let _ = std::fs::remove_file(pairs.join("cameras.json"));

    let rec = RecordingFrames::new(Recording::open(&bag, McapOptions::default()).unwrap());
    assert!(rec.recording.rectifies_raw());
    let opts = RunOptions {
        camera_id: "raw-mcap".into(),
        ..Default::default()
    };
    let p = common::pipeline();
    let learner = common::config().learner;
    let from_mcap = replay::run_source(p, &learner, &rec, Mode::Near, &opts, |_, _| {}).unwrap();
    assert_eq!(from_mcap.len(), FRAMES.len(), "{:?}", rec.summary());
    // The rectified source: the same raw pairs rectified from the ROS YAML files, one by one, and
    // the undistorted KITTI pairs.
    let kitti = KittiSource::open(&raw.seq).unwrap();
    let (mut all_mcap, mut all_kitti) = (Vec::new(), Vec::new());
    for (rec_frame, id) in from_mcap.iter().zip(FRAMES) {
        let (l, r) = raw.pair("ros", id);
        let (frame, _) = args::read_frame(&input(&l, &r, &raw.ros_files.0, Some(&raw.ros_files.1)), 4096).unwrap();
        let want = p.run(&frame, Mode::Near).unwrap();
        let boxes = |d: &[Detection]| {
            d.iter()
                .map(|x| (x.class_name.clone(), x.bbox.to_array(), x.distance_m))
                .collect::<Vec<_>>()
        };
        assert_eq!(
            boxes(&rec_frame.detections),
            boxes(&want.detections),
            "frame {id}: the recording's answer is the rectified pair's"
        );
        all_mcap.extend(rec_frame.detections.iter().cloned());
        all_kitti.extend(p.run(&kitti.frame(id, 4096).unwrap(), Mode::Near).unwrap().detections);
    }
    // As the undistorted pairs' (as above).
    let (a, b) = (matched_share(&all_kitti, &all_mcap), matched_share(&all_mcap, &all_kitti));
    assert!(
        a >= 0.9 && b >= 0.9,
        "{a:.2} of the undistorted pairs' and {b:.2} of the recording's near boxes match\n{}\n--\n{}",
        listing(&all_kitti),
        listing(&all_mcap)
    );
    // Through a sidecar: the requests carry both cameras, the server rectifies alike.
    let server = common::TestServer::start(common::config());
    let replayed = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
        .block_on(async {
            let mut client = farsight::serve::client::perception(&server.url(), &Default::default())
                .await
                .unwrap();
            replay::replay_source(
                &mut client,
                std::sync::Arc::new(RecordingFrames::new(rec.recording.clone())),
                Mode::Near,
                &opts,
                |_, _| {},
            )
            .await
        })
        .unwrap();
    assert_eq!(replayed.len(), from_mcap.len());
    for (x, y) in replayed.iter().zip(&from_mcap) {
        let b = |r: &farsight::eval::report::FrameRecord| {
            r.detections
                .iter()
                .map(|d| (d.class_name.clone(), d.bbox.to_array()))
                .collect::<Vec<_>>()
        };
        assert_eq!(b(x), b(y), "frame {}: replay and eval agree", x.frame_id);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The first `n` pairs of the sequence as two folders of differently named files.
fn folders(seq: &Path, dir: &Path, n: usize) -> (PathBuf, PathBuf) {
    let (l, r) = (dir.join("cam_left"), dir.join("cam_right"));
    std::fs::create_dir_all(&l).unwrap();
    std::fs::create_dir_all(&r).unwrap();
    for i in 0..n {
        std::fs::copy(seq.join("image_2").join(format!("{i:06}.png")), l.join(format!("left_{i:04}.png"))).unwrap();
        std::fs::copy(seq.join("image_3").join(format!("{i:06}.png")), r.join(format!("right_{i:04}.png"))).unwrap();
    }
    (l, r)
}

/// A folder of PNGs as a video at 10 frames per second (H.264 4:4:4, B-frames on).
fn video(folder: &Path, prefix: &str, out: &Path) {
    let o = Command::new("ffmpeg")
        .args(["-loglevel", "error", "-y", "-framerate", "10", "-i"])
        .arg(folder.join(format!("{prefix}_%04d.png")))
        .args(["-c:v", "libx264", "-pix_fmt", "yuv444p", "-bf", "2"])
        .arg(out)
        .output()
        .unwrap();
    assert!(o.status.success(), "ffmpeg: {}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn folder_and_video_drives_replay_with_tracks_and_in_real_time() {
    let Some(data) = common::require_shared("folder_and_video_drives_replay_with_tracks_and_in_real_time") else {
        return;
    };
    let seq = data.join(SEQ);
    let dir = tmpdir("drives");
    let n = 4;
    let (l, r) = folders(&seq, &dir, n);
    let (lv, rv) = (dir.join("left.mp4"), dir.join("right.mp4"));
    video(&l, "left", &lv);
    video(&r, "right", &rv);
    let calib = seq.join("calib.txt");
    let server = common::TestServer::start(common::config());
    let url = server.url();
    for (name, left, right, timing) in [("folders", &l, &r, vec!["--rate", "10"]), ("videos", &lv, &rv, vec![])] {
        // `eval` or `replay …` over the drive in mode near; its report.
        let run = |command: &[&str], out: &Path| -> serde_json::Value {
            let mut a = command.to_vec();
            a.extend([
                "--left",
                s(left),
                "--right",
                s(right),
                "--calib",
                s(&calib),
                "--modes",
                "near",
                "--out",
                s(out),
            ]);
            a.extend(&timing);
            ok(&a);
            serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap()
        };
        let report = run(&["eval"], &dir.join(format!("eval-{name}")));
        assert_eq!(report["dataset"]["layout"], format!("drive ({name})"));
        let tl = report["modes"][0]["timeline"].as_array().unwrap();
        assert_eq!(tl.len(), n, "{name}");
        for (k, t) in tl.iter().enumerate() {
            assert!((t["t_s"].as_f64().unwrap() - k as f64 * 0.1).abs() < 1e-6, "{name} {k}: {t}");
        }
        // The cars of the sequence are followed: tracked objects on every frame.
        assert!(tl.iter().all(|t| t["tracks"].as_u64().unwrap_or(0) > 0), "{name}: {tl:?}");
        // Streamed through the sidecar when each frame is due.
        let report = run(&["replay", "--server", &url, "--realtime"], &dir.join(format!("replay-{name}")));
        let m = &report["modes"][0];
        assert_eq!(m["realtime"]["frames"], n as u64, "{name}: {}", m["realtime"]);
        let interval = m["realtime"]["interval_ms"].as_f64().unwrap();
        assert!((interval - 100.0).abs() < 1.0, "{name}: interval {interval}");
        assert!(
            m["timeline"]
                .as_array()
                .unwrap()
                .iter()
                .any(|t| t["tracks"].as_u64().unwrap_or(0) > 0),
            "{name}"
        );
    }
    // detect over a drive: one answer per frame, with tracks; --frames picks frames.
    let lines = ok(&[
        "detect",
        "--left",
        s(&l),
        "--right",
        s(&r),
        "--calib",
        s(&calib),
        "--rate",
        "10",
        "--mode",
        "near",
        "--frames",
        "left_0001,left_0002",
    ]);
    let answers: Vec<serde_json::Value> = lines.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(
        answers.iter().map(|a| a["frame"].as_str().unwrap()).collect::<Vec<_>>(),
        ["left_0001", "left_0002"]
    );
    assert!(
        answers[1]["detections"].as_array().unwrap().iter().any(|d| d["track"]["age"] == 2),
        "{lines}"
    );
    // An odometry sequence names its frames with --kitti (its calib.txt holds the cameras).
    let one: serde_json::Value = serde_json::from_str(&ok(&["detect", "--kitti", s(&seq), "--frame", "000000", "--mode", "near"])).unwrap();
    assert_eq!(one["frame"], "000000");
    assert!(!one["detections"].as_array().unwrap().is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_calibrations_drives_and_videos_are_refused_naming_the_field() {
    let dir = tmpdir("bad");
    let png = |p: &Path, w: i32, h: i32| {
        let m = Mat::new_rows_cols_with_default(h, w, core::CV_8UC3, core::Scalar::all(90.0)).unwrap();
        assert!(imgcodecs::imwrite(s(p), &m, &Vector::new()).unwrap());
    };
    let (l, r) = (dir.join("l.png"), dir.join("r.png"));
    png(&l, 640, 200);
    png(&r, 640, 200);
    let write = |name: &str, text: &str| {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let p = |tx: f64| [700.0, 0.0, 320.0, tx, 0.0, 700.0, 100.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    let cam = |tx: f64| CameraModel {
        d: vec![-0.1, 0.01, 0.0, 0.0, 0.0],
        ..CameraModel::rectified(640, 200, p(tx))
    };
    let good_l = ros_yaml("l", &cam(0.0));
    let good_r = ros_yaml("r", &cam(-350.0));
    let gl = write("good_l.yaml", &good_l);
    let gr = write("good_r.yaml", &good_r);
    let det = |calib: &[&str], needles: &[&str]| {
        let mut a = vec!["detect", "--left", s(&l), "--right", s(&r)];
        a.extend_from_slice(calib);
        fails_with(&a, needles);
    };
    // ROS camera_info pairs.
    det(&["--calib", s(&gl)], &["--calib-right"]);
    let bad = write(
        "model.yaml",
        &good_l.replace("distortion_model: plumb_bob", "distortion_model: kannala8"),
    );
    det(
        &["--calib", s(&bad), "--calib-right", s(&gr)],
        &["model.yaml", "distortion_model", "\"kannala8\""],
    );
    let bad = write("singular.yaml", &good_l.replace("data: [700.0000000000, 0.0000000000, 320.0000000000, 0.0000000000, 700.0000000000, 100.0000000000, 0.0000000000, 0.0000000000, 1.0000000000]", "data: [0, 0, 0, 0, 0, 0, 0, 0, 0]"));
    det(
        &["--calib", s(&bad), "--calib-right", s(&gr)],
        &["singular.yaml", "left.K (camera_matrix)", "singular"],
    );
    let bad = write("zero_b.yaml", &ros_yaml("r", &cam(0.0)));
    det(
        &["--calib", s(&gl), "--calib-right", s(&bad)],
        &["right.P (projection_matrix)", "baseline", "not positive"],
    );
    let bad = write("size_r.yaml", &good_r.replace("image_width: 640", "image_width: 1280"));
    det(
        &["--calib", s(&gl), "--calib-right", s(&bad)],
        &["right.size", "differs from the left camera's 640x200"],
    );
    let mut rows = cam(-350.0);
    rows.p[6] = 104.0;
    let bad = write("rows_r.yaml", &ros_yaml("r", &rows));
    det(
        &["--calib", s(&gl), "--calib-right", s(&bad)],
        &["right.P (projection_matrix)", "cy'"],
    );
    let big = write("big_l.yaml", &good_l.replace("image_width: 640", "image_width: 1280"));
    let big_r = write("big_r.yaml", &good_r.replace("image_width: 640", "image_width: 1280"));
    det(
        &["--calib", s(&big), "--calib-right", s(&big_r)],
        &["the calibration is for 1280x200 images, but left is 640x200"],
    );
    // Middlebury, OpenCV, plain numbers and the rest.
    let mb = "cam0=[700 0 320; 0 700 100; 0 0 1]\ncam1=[700 0 330; 0 700 100; 0 0 1]\ndoffs=10\nbaseline=120\nwidth=640\nheight=200\n";
    det(
        &["--calib", s(&write("mb0.txt", &mb.replace("baseline=120", "baseline=0")))],
        &["baseline: 0 mm must be > 0"],
    );
    det(
        &["--calib", s(&write("mbn.txt", &mb.replace("baseline=120", "baseline=-120")))],
        &["baseline: -120 mm"],
    );
    det(
        &["--calib", s(&write("mbs.txt", &mb.replace("width=640", "width=641")))],
        &["641x200", "left is 640x200"],
    );
    det(
        &["--calib", s(&write("mbd.txt", &mb.replace("doffs=10", "doffs=12")))],
        &["doffs: 12 disagrees"],
    );
    det(
        &[
            "--calib",
            s(&write(
                "mbr.txt",
                &mb.replace("cam1=[700 0 330; 0 700 100;", "cam1=[700 0 330; 0 690 100;"),
            )),
        ],
        &["cam1: fy = 690"],
    );
    det(&["--calib", s(&write("cv1.yml", "%YAML:1.0\n---\nK1: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 700., 0., 320., 0., 700., 100., 0., 0., 1. ]\n"))], &["K2: missing"]);
    det(
        &["--calib", s(&write("cvt.yml", "%YAML:1.0\n---\nimage_width: 640\nimage_height: 200\nK1: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 700., 0., 320., 0., 700., 100., 0., 0., 1. ]\nK2: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 700., 0., 320., 0., 700., 100., 0., 0., 1. ]\nR: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]\nT: !!opencv-matrix\n   rows: 3\n   cols: 1\n   dt: d\n   data: [ 0., 0., 0. ]\n"))],
        &["cvt.yml", "T: is zero"],
    );
    det(
        &["--calib", s(&write("junk.txt", "hello: world\n"))],
        &["not a calibration this reader knows"],
    );
    det(
        &["--fx", "700", "--fy", "700", "--cx", "320", "--cy", "100", "--baseline-m", "nan"],
        &["calibration.baseline_m"],
    );
    det(
        &["--fx", "700", "--fy", "700", "--cx", "320", "--cy", "100", "--baseline-m=-0.3"],
        &["calibration.baseline_m", "must be finite and > 0"],
    );
    det(
        &[
            "--fx",
            "700",
            "--fy",
            "700",
            "--cx",
            "320",
            "--cy",
            "100",
            "--baseline-m",
            "0.3",
            "--cx-right",
            "2000",
        ],
        &["calibration.cx_right"],
    );
    det(
        &["--calib", s(&write("mbok.txt", mb)), "--rectify", "yes"],
        &["--rectify yes:", "rectified pair"],
    );

    // Drives of folders.
    let folder = |name: &str, n: usize| {
        let d = dir.join(name);
        std::fs::create_dir_all(&d).unwrap();
        for i in 0..n {
            png(&d.join(format!("{i:03}.png")), 640, 200);
        }
        d
    };
    let (fl, fr, short, empty) = (folder("fl", 3), folder("fr", 3), folder("short", 2), folder("empty", 0));
    let calib = write("drive.txt", mb);
    let drive = |left: &Path, right: &Path, more: &[&str], needles: &[&str]| {
        let mut a = vec!["detect", "--left", s(left), "--right", s(right), "--calib", s(&calib)];
        a.extend_from_slice(more);
        fails_with(&a, needles);
    };
    drive(&fl, &short, &["--rate", "10"], &["holds 3 images but --right", "holds 2"]);
    drive(&fl, &empty, &["--rate", "10"], &["empty", "holds no PNG or JPEG images"]);
    drive(&fl, &fr, &[], &["--rate HZ or --times FILE"]);
    drive(&fl, &fr, &["--rate", "0"], &["--rate: 0 is not a frame rate"]);
    drive(&fl, &fr, &["--rate", "nan"], &["--rate: NaN is not a frame rate"]);
    drive(
        &fl,
        &fr,
        &["--times", s(&write("t2.txt", "0\n0.1\n"))],
        &["2 time stamps for 3 pairs"],
    );
    drive(
        &fl,
        &fr,
        &["--times", s(&write("tb.txt", "0\n0.2\n0.1\n"))],
        &["tb.txt", "line 3: time 0.1 goes back"],
    );
    drive(
        &fl,
        &fr,
        &["--times", s(&dir.join("none.txt"))],
        &["--times", "none.txt", "cannot read"],
    );
    drive(
        &fl,
        &fr,
        &["--rate", "10", "--frames", "nope", "--mode", "near"],
        &["--frames", "nope"],
    );
    let mixed = write("left.mp4", "not a video");
    drive(&fl, &mixed, &["--rate", "10"], &["give two folders of images or two video files"]);
    let big = dir.join("big");
    std::fs::create_dir_all(&big).unwrap();
    for i in 0..3 {
        png(&big.join(format!("{i:03}.png")), 641, 200);
    }
    drive(
        &fl,
        &big,
        &["--rate", "10"],
        &["frame 000", "right 641x200 differs from left 640x200"],
    );
    // A broken image in the middle of a drive stops it naming the file.
    let broken = folder("broken", 3);
    std::fs::write(broken.join("001.png"), b"not a png").unwrap();
    drive(&fl, &broken, &["--rate", "10", "--mode", "near"], &["001.png", "not a PNG or JPEG"]);
    // Videos.
    drive(
        &mixed,
        &write("right.mp4", "not a video either"),
        &[],
        &["left.mp4", "not a video file FFmpeg can read"],
    );
    let lv = dir.join("lv.mp4");
    video_of(&fl, &lv, 3);
    let sv = dir.join("sv.mp4");
    video_of(&fl, &sv, 2);
    drive(&lv, &dir.join("missing.mp4"), &[], &["missing.mp4", "no such file"]);
    drive(&lv, &lv, &["--rate", "10"], &["a video drive is timed by its container"]);
    drive(&lv, &sv, &["--mode", "near"], &["one video ends after 2 frames"]);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The first `n` images of a folder of `NNN.png` as an MP4.
fn video_of(folder: &Path, out: &Path, n: usize) {
    let o = Command::new("ffmpeg")
        .args(["-loglevel", "error", "-y", "-framerate", "10", "-i"])
        .arg(folder.join("%03d.png"))
        .args(["-frames:v", &n.to_string(), "-c:v", "libx264", "-pix_fmt", "yuv444p"])
        .arg(out)
        .output()
        .unwrap();
    assert!(o.status.success(), "ffmpeg: {}", String::from_utf8_lossy(&o.stderr));
}
