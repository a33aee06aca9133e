//! Argument groups several commands share (the input frame, TLS to a sidecar, the output format)
//! and what reads them: frames and requests from files or a KITTI folder, the mode list, the
//! output file or standard output, and the commands' tokio runtime.

use std::path::{Path, PathBuf};

use clap::{Args, ValueEnum};

use crate::eval::kitti::{KittiCalib, KittiDir, KittiError};
use crate::frame::{Calibration, Frame, FrameInput};
use crate::image_io::{self, ImageError};
use crate::pipeline::Mode;
use crate::proto::v1 as pb;

#[derive(Debug, thiserror::Error)]
pub enum ArgsError {
    /// A missing or refused argument, or a combination of them; the message names the flag.
    #[error("{0}")]
    Usage(String),
    #[error(transparent)]
    Kitti(#[from] KittiError),
    #[error(transparent)]
    Image(#[from] ImageError),
    #[error("calib: cannot read {path}: {source}")]
    CalibRead { path: String, source: std::io::Error },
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

/// One frame from files or a KITTI folder.
#[derive(Debug, Clone, Default, Args)]
pub struct InputArgs {
    /// Left image (PNG/JPEG).
    #[arg(long, conflicts_with = "kitti")]
    pub left: Option<PathBuf>,
    /// Right image (PNG/JPEG): stereo input.
    #[arg(long, conflicts_with_all = ["depth", "kitti"])]
    pub right: Option<PathBuf>,
    /// Depth map (uint16 PNG, metres = value/256): RGB-D input.
    #[arg(long, conflicts_with = "kitti")]
    pub depth: Option<PathBuf>,
    /// Calibration: a KITTI calib file (P2/P3).
    #[arg(long, conflicts_with = "kitti")]
    pub calib: Option<PathBuf>,
    /// A KITTI object folder (image_2, image_3, calib, velodyne).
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

/// The frame `a` names, its images decoded with `max_dim` checked before allocation.
pub fn read_frame(a: &InputArgs, max_dim: u32) -> Result<Frame, ArgsError> {
    if let Some(dir) = &a.kitti {
        let id = a.frame.as_deref().ok_or_else(|| usage("--frame is required with --kitti"))?;
        return Ok(KittiDir::new(dir).frame(id, max_dim)?);
    }
    let left_path = a
        .left
        .as_deref()
        .ok_or_else(|| usage("give --left with --right or --depth, or --kitti DIR --frame ID"))?;
    let calib_path = a.calib.as_deref().ok_or_else(|| usage("--calib is required with --left"))?;
    let calibration = read_calib(calib_path)?;
    let left = image_io::read_image("left", left_path, max_dim)?;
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
    Ok(Frame {
        frame_id: id,
        camera_id: "cli".into(),
        input,
        calibration,
    })
}

/// A KITTI calib file (P2/P3).
pub fn read_calib(path: &Path) -> Result<Calibration, ArgsError> {
    let text = std::fs::read_to_string(path).map_err(|source| ArgsError::CalibRead {
        path: path.display().to_string(),
        source,
    })?;
    Ok(KittiCalib::parse(&path.display().to_string(), &text)?.calibration())
}

/// A request from files as they are (`--left` with `--right` or `--depth`, `--calib`).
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
    let calibration = pb::Calibration::from(&read_calib(
        a.calib.as_deref().ok_or_else(|| usage("--calib is required with --left"))?,
    )?);
    Ok(pb::DetectRequest {
        camera_id: camera_id.into(),
        frame_id: left_path.file_stem().and_then(|s| s.to_str()).unwrap_or("frame").to_string(),
        left: Some(encoded(read(left_path)?)),
        right: a.right.as_deref().map(read).transpose()?.map(encoded),
        depth: a.depth.as_deref().map(read).transpose()?.map(|d| pb::Depth {
            data: Some(pb::depth::Data::PngU16(d)),
        }),
        calibration: Some(calibration),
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
