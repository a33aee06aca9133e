//! Argument groups several commands share (the input frame, TLS to a sidecar, the output format)
//! and what reads them: frames and requests from files or a KITTI folder, the mode list, the
//! output file or standard output, and the commands' tokio runtime.

use std::path::{Path, PathBuf};

use clap::{Args, ValueEnum};
use opencv::core::MatTraitConst;

use crate::calibration::{self, CalibError, RectifyMode, StereoCalibration};
use crate::eval::kitti::{KittiError, KittiSource};
use crate::frame::{Frame, FrameInput};
use crate::image_io::{self, ImageError};
use crate::pipeline::Mode;
use crate::proto::v1 as pb;
use crate::recordings::drive::{Drive, DriveError, DriveOptions};

#[derive(Debug, thiserror::Error)]
pub enum ArgsError {
    /// A missing or refused argument, or a combination of them; the message names the flag.
    #[error("{0}")]
    Usage(String),
    #[error(transparent)]
    Kitti(#[from] KittiError),
    #[error(transparent)]
    Image(#[from] ImageError),
    #[error(transparent)]
    Calib(#[from] CalibError),
    #[error(transparent)]
    Drive(#[from] DriveError),
    #[error("rectify: {0}")]
    Rectify(#[from] crate::stages::rectify::RectifyError),
    #[error("cannot read {path}: {source}")]
    Read { path: String, source: std::io::Error },
    /// `what` names the flag and file (`--out: cannot write FILE`) or `standard output`.
    #[error("{what}: {source}")]
    Write { what: String, source: std::io::Error },
    #[error("tokio runtime: {0}")]
    Runtime(std::io::Error),
    #[error(transparent)]
    Json(#[from] serde_json::Error),
}

/// TLS for an `https://` server (`farsight client`, `load`, `replay`).
#[derive(Debug, Clone, Args)]
pub struct TlsArgs {
    /// PEM CA certificate(s) the server's certificate must be signed by (required with https://).
    #[arg(long, value_name = "FILE")]
    pub tls_ca: Option<PathBuf>,
    /// PEM client certificate, for a server with mutual TLS (with --tls-key).
    #[arg(long, value_name = "FILE", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, value_name = "FILE", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
}

impl TlsArgs {
    pub fn client(&self) -> crate::serve::client::ClientTls {
        crate::serve::client::ClientTls {
            ca: self.tls_ca.clone(),
            cert: self.tls_cert.clone(),
            key: self.tls_key.clone(),
        }
    }
}

/// How a command prints its answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    Json,
    Table,
}

/// A stereo calibration: a file read by its content, or plain numbers (docs/CAMERAS.md).
#[derive(Debug, Clone, Default, Args)]
pub struct CalibArgs {
    /// Calibration file, read by its content: KITTI (P2/P3), Middlebury calib.txt, an OpenCV
    /// FileStorage stereo calibration (YAML/XML/JSON: K1 D1 K2 D2 with R T or R1 R2 P1 P2), or
    /// the left camera's ROS camera_info YAML (with --calib-right).
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// The right camera's ROS camera_info YAML (with --calib LEFT.yaml).
    #[arg(long, requires = "calib")]
    pub calib_right: Option<PathBuf>,
    /// Plain calibration of a rectified pair: the left camera's focal length x, pixels (with
    /// --fy --cx --cy --baseline-m).
    #[arg(long, conflicts_with = "calib", requires_all = ["fy", "cx", "cy", "baseline_m"])]
    pub fx: Option<f64>,
    /// Plain calibration: focal length y, pixels.
    #[arg(long, requires = "fx")]
    pub fy: Option<f64>,
    /// Plain calibration: principal point x of the left camera, pixels.
    #[arg(long, requires = "fx")]
    pub cx: Option<f64>,
    /// Plain calibration: principal point y, pixels.
    #[arg(long, requires = "fx")]
    pub cy: Option<f64>,
    /// Plain calibration: the baseline, metres.
    #[arg(long, requires = "fx")]
    pub baseline_m: Option<f64>,
    /// Plain calibration: principal point x of the right camera (default: --cx); depth is
    /// f·b / (d + cx_right − cx).
    #[arg(long, requires = "fx")]
    pub cx_right: Option<f64>,
    /// Rectify the pair before stereo: auto (when the calibration's raw cameras have a
    /// distortion, a rotation or intrinsics other than their projection's), yes, or no (the
    /// images are rectified already).
    #[arg(long, default_value = "auto")]
    pub rectify: RectifyMode,
}

impl CalibArgs {
    /// Whether a calibration is given.
    pub fn given(&self) -> bool {
        self.calib.is_some() || self.fx.is_some()
    }

    /// The calibration given; `size_hint` is the images' size (for an OpenCV file without one).
    pub fn read(&self, size_hint: Option<(u32, u32)>) -> Result<StereoCalibration, CalibError> {
        match (&self.calib, self.fx) {
            (Some(p), _) => calibration::read(p, self.calib_right.as_deref(), size_hint),
            (None, Some(fx)) => {
                let need = |v: Option<f64>, flag: &str| v.ok_or_else(|| CalibError::Usage(format!("{flag} is required with --fx")));
                calibration::plain(
                    fx,
                    need(self.fy, "--fy")?,
                    need(self.cx, "--cx")?,
                    need(self.cy, "--cy")?,
                    need(self.baseline_m, "--baseline-m")?,
                    self.cx_right,
                )
            }
            (None, None) => Err(CalibError::Usage(
                "--calib FILE (or --fx --fy --cx --cy --baseline-m) is required with --left".into(),
            )),
        }
    }
}

/// How a drive of image folders is timed.
#[derive(Debug, Clone, Default, Args)]
pub struct DriveArgs {
    /// A drive of two image folders: frames per second (the n-th pair at n / HZ s).
    #[arg(long, value_name = "HZ", conflicts_with = "times")]
    pub rate: Option<f64>,
    /// A drive of two image folders: a file of one time stamp in seconds per line, the n-th for
    /// the n-th pair (KITTI's times.txt).
    #[arg(long, value_name = "FILE")]
    pub times: Option<PathBuf>,
}

/// Whether `path` names a drive — a folder, or a file that is no PNG/JPEG image by its content
/// or its name (a video) — rather than one image.
pub fn is_drive(path: &Path) -> bool {
    let image_name = path
        .extension()
        .and_then(|x| x.to_str())
        .is_some_and(|x| ["png", "jpg", "jpeg"].contains(&x.to_ascii_lowercase().as_str()));
    path.is_dir() || (path.is_file() && !image_name && !image_io::is_image_file(path))
}

/// The drive of `--left`/`--right` folders or videos with its calibration.
pub fn open_drive(left: &Path, right: &Path, calib: &CalibArgs, d: &DriveArgs, max_dim: u32) -> Result<Drive, ArgsError> {
    let options = DriveOptions {
        rate_hz: d.rate,
        times: d.times.clone(),
        max_dim,
        rectify: calib.rectify,
    };
    Ok(Drive::open(left, right, |hint| calib.read(hint), &options)?)
}

/// One frame from files or a KITTI folder.
#[derive(Debug, Clone, Default, Args)]
pub struct InputArgs {
    /// Left image (PNG/JPEG); with `detect`, also a folder of left images or a left video (a
    /// drive; docs/CAMERAS.md).
    #[arg(long, conflicts_with = "kitti")]
    pub left: Option<PathBuf>,
    /// Right image (PNG/JPEG): stereo input (with `detect`, the right folder or video of a drive).
    #[arg(long, conflicts_with_all = ["depth", "kitti"])]
    pub right: Option<PathBuf>,
    /// Depth map (uint16 PNG, metres = value/256): RGB-D input.
    #[arg(long, conflicts_with = "kitti")]
    pub depth: Option<PathBuf>,
    #[command(flatten)]
    pub calib: CalibArgs,
    /// A KITTI folder: the object layout (image_2, image_3, calib, velodyne), an odometry
    /// sequence (image_2, image_3, calib.txt, times.txt) or a raw drive.
    #[arg(long)]
    pub kitti: Option<PathBuf>,
    /// Frame id in the KITTI folder.
    #[arg(long, requires = "kitti")]
    pub frame: Option<String>,
}

fn usage(m: &str) -> ArgsError {
    ArgsError::Usage(m.to_string())
}

/// Modes from a comma-separated list, or `all`.
pub fn parse_modes(v: &[String]) -> Result<Vec<Mode>, ArgsError> {
    if v.len() == 1 && v[0] == "all" {
        return Ok(Mode::ALL.to_vec());
    }
    v.iter().map(|m| m.parse::<Mode>().map_err(ArgsError::Usage)).collect()
}

/// The frame `a` names, its images decoded with `max_dim` checked before allocation, and
/// rectified when the calibration's cameras need it (`--rectify`); the second value says whether
/// it was.
pub fn read_frame(a: &InputArgs, max_dim: u32) -> Result<(Frame, bool), ArgsError> {
    if let Some(dir) = &a.kitti {
        let id = a.frame.as_deref().ok_or_else(|| usage("--frame is required with --kitti"))?;
        if a.calib.given() || a.calib.rectify != RectifyMode::Auto {
            return Err(usage(
                "--kitti: the folder holds its (rectified) calibration; give --calib (or --fx …) and --rectify with --left instead",
            ));
        }
        return Ok((KittiSource::open(dir)?.frame(id, max_dim)?, false));
    }
    let left_path = a
        .left
        .as_deref()
        .ok_or_else(|| usage("give --left with --right or --depth, or --kitti DIR --frame ID"))?;
    let left = image_io::read_image("left", left_path, max_dim)?;
    let (w, h) = (left.cols() as u32, left.rows() as u32);
    let cal = a.calib.read(Some((w, h)))?;
    cal.check_size("left", w, h)?;
    let input = match (&a.right, &a.depth) {
        (Some(r), None) => FrameInput::Stereo {
            left,
            right: image_io::read_image("right", r, max_dim)?,
        },
        (None, Some(d)) => FrameInput::Rgbd {
            left,
            depth: image_io::read_depth_png("depth", d, max_dim)?,
        },
        _ => return Err(usage("give exactly one of --right (stereo) or --depth (RGB-D)")),
    };
    let id = left_path.file_stem().and_then(|s| s.to_str()).unwrap_or("frame").to_string();
    let frame = Frame {
        frame_id: id,
        camera_id: "cli".into(),
        input,
        calibration: cal.calibration,
    };
    match cal.rectifier(a.calib.rectify)? {
        Some(r) => Ok((r.rectify_frame(frame)?, true)),
        None => Ok((frame, false)),
    }
}

/// A request from files as they are (`--left` with `--right` or `--depth`, a calibration): an
/// unrectified pair carries its raw cameras, and the sidecar rectifies it.
pub fn file_request(a: &InputArgs, camera_id: &str, options: pb::DetectOptions) -> Result<pb::DetectRequest, ArgsError> {
    let read = |p: &Path| {
        std::fs::read(p).map_err(|source| ArgsError::Read {
            path: p.display().to_string(),
            source,
        })
    };
    let encoded = |bytes: Vec<u8>| pb::Image {
        data: Some(pb::image::Data::Encoded(bytes)),
    };
    let left_path = a
        .left
        .as_deref()
        .ok_or_else(|| usage("give --left with --right or --depth, or --kitti DIR --frame ID"))?;
    let left = read(left_path)?;
    let size = image_io::sniff_size("left", &left)?;
    let cal = a.calib.read(Some(size))?;
    cal.check_size("left", size.0, size.1)?;
    let cameras = cal.rectification(a.calib.rectify)?;
    Ok(pb::DetectRequest {
        camera_id: camera_id.into(),
        frame_id: left_path.file_stem().and_then(|s| s.to_str()).unwrap_or("frame").to_string(),
        left: Some(encoded(left)),
        right: a.right.as_deref().map(read).transpose()?.map(encoded),
        depth: a.depth.as_deref().map(read).transpose()?.map(|d| pb::Depth {
            data: Some(pb::depth::Data::PngU16(d)),
        }),
        calibration: Some(crate::proto::calibration_with_cameras(&cal.calibration, cameras)),
        options: Some(options),
        capture_time_unix_ns: 0,
        ..Default::default()
    })
}

/// Writes `text` into `out` (`--out`), or to standard output.
pub fn write_or_print(out: Option<&Path>, text: &str) -> Result<(), ArgsError> {
    match out {
        Some(p) => std::fs::write(p, text).map_err(|source| ArgsError::Write {
            what: format!("--out: cannot write {}", p.display()),
            source,
        }),
        None => {
            use std::io::Write;
            let mut so = std::io::stdout().lock();
            so.write_all(text.as_bytes())
                .and_then(|()| so.flush())
                .map_err(|source| ArgsError::Write {
                    what: "standard output".into(),
                    source,
                })
        }
    }
}

/// Writes `value` as pretty JSON into the file of `--json`.
pub fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<(), ArgsError> {
    let text = serde_json::to_string_pretty(value)?;
    std::fs::write(path, text).map_err(|source| ArgsError::Write {
        what: format!("--json: cannot write {}", path.display()),
        source,
    })
}

/// The commands' runtime: two workers.
pub fn runtime() -> Result<tokio::runtime::Runtime, ArgsError> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(ArgsError::Runtime)
}
