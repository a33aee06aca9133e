//! `farsight detect`: one frame through the pipeline in this process, printed as JSON or a table
//! and optionally drawn; or a drive (`--left`/`--right` two image folders or two videos), one
//! answer per frame with tracks across them.

use std::path::{Path, PathBuf};

use clap::Args;

use crate::commands::args::{self, ArgsError, DriveArgs, Format, InputArgs};
use crate::config::Config;
use crate::eval::replay::{self, DriveFrames, ReplayError, RunOptions};
use crate::frame::ValidationError;
use crate::output::{self, FrameJson, RectifiedJson};
use crate::pipeline::{Mode, Pipeline, PipelineError};

#[derive(Debug, Clone, Args)]
pub struct DetectArgs {
    #[command(flatten)]
    pub input: InputArgs,
    #[command(flatten)]
    pub drive: DriveArgs,
    /// A drive: only these frame ids (its left files' stems; a video's 000000, 000001, …).
    #[arg(long, value_delimiter = ',')]
    pub frames: Vec<String>,
    /// baseline, near, sahi, full-sr, static, dynamic, adaptive or adaptive-paper (default: pipeline.mode).
    #[arg(long)]
    pub mode: Option<String>,
    #[arg(long, value_enum, default_value = "json")]
    pub format: Format,
    /// Write the left image with boxes, tiles and distances.
    #[arg(long)]
    pub draw: Option<PathBuf>,
    /// Write the depth map as a uint16 PNG (metres = value / 256, 0 = unknown), the size of the
    /// (rectified) left image.
    #[arg(long, value_name = "FILE")]
    pub depth_out: Option<PathBuf>,
}

#[derive(Debug, thiserror::Error)]
pub enum DetectError {
    #[error("{0}")]
    Usage(String),
    #[error(transparent)]
    Args(#[from] ArgsError),
    #[error(transparent)]
    Frame(#[from] ValidationError),
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    #[error(transparent)]
    Replay(#[from] ReplayError),
    #[error(transparent)]
    Draw(#[from] opencv::Error),
    /// The drawing or the depth map could not be written (the message names the file).
    #[error("{0}")]
    DrawWrite(String),
    #[error(transparent)]
    Json(#[from] serde_json::Error),
}

fn print(format: Format, json: &FrameJson) -> Result<(), DetectError> {
    match format {
        Format::Json => println!("{}", serde_json::to_string(json)?),
        Format::Table => print!("{}", output::table(json)),
    }
    Ok(())
}

pub fn command(cfg: &Config, a: &DetectArgs) -> Result<(), DetectError> {
    let mode: Mode = a
        .mode
        .as_deref()
        .unwrap_or(&cfg.pipeline.mode)
        .parse()
        .map_err(DetectError::Usage)?;
    if let (Some(l), Some(r)) = (&a.input.left, &a.input.right) {
        if args::is_drive(l) {
            return drive(cfg, a, mode, l, r);
        }
    }
    if !a.frames.is_empty() || a.drive.rate.is_some() || a.drive.times.is_some() {
        return Err(DetectError::Usage(
            "--frames/--rate/--times: select and time the frames of a drive (--left DIR --right DIR, or two videos)".into(),
        ));
    }
    let (frame, rectified) = args::read_frame(&a.input, cfg.limits.max_dim as u32)?;
    frame.validate(cfg.limits.max_dim)?;
    let pipeline = Pipeline::new(cfg)?;
    let result = pipeline.run(&frame, mode)?;
    let mut json = FrameJson::from(&result);
    json.rectified = rectified.then(|| RectifiedJson::from(&frame.calibration));
    if let Some(p) = &a.draw {
        let img = crate::eval::draw::overlay(frame.left(), &json)?;
        crate::eval::draw::write(p, &img).map_err(DetectError::DrawWrite)?;
    }
    if let Some(p) = &a.depth_out {
        let depth = result
            .depth
            .as_ref()
            .ok_or_else(|| DetectError::DrawWrite(format!("--depth-out {}: the run kept no depth map", p.display())))?;
        let png = crate::image_io::encode_depth_png(depth)?;
        std::fs::write(p, png).map_err(|e| DetectError::DrawWrite(format!("--depth-out: cannot write {}: {e}", p.display())))?;
    }
    print(a.format, &json)
}

/// A drive through the pipeline, one answer per frame (tracks kept over the drive's times).
fn drive(cfg: &Config, a: &DetectArgs, mode: Mode, left: &Path, right: &Path) -> Result<(), DetectError> {
    if a.draw.is_some() || a.depth_out.is_some() {
        return Err(DetectError::Usage(
            "--draw/--depth-out: draw one frame; a drive prints one answer per frame".into(),
        ));
    }
    let max_dim = cfg.limits.max_dim as u32;
    let drive = args::open_drive(left, right, &a.input.calib, &a.drive, max_dim)?;
    let rectified = drive.cameras.is_some().then(|| RectifiedJson::from(&drive.calibration.calibration));
    let source = DriveFrames {
        drive,
        ids: (!a.frames.is_empty()).then(|| a.frames.iter().cloned().collect()),
    };
    let pipeline = Pipeline::new(cfg)?;
    let opts = RunOptions {
        camera_id: "cli".into(),
        max_dim,
        ..Default::default()
    };
    let mut failed = None;
    let records = replay::run_source(&pipeline, &cfg.learner, &source, mode, &opts, |_, r| {
        let mut json = FrameJson::from_parts(&r.frame_id, mode.as_str(), &r.detections, &r.tiles, &r.timings, r.decision.as_ref());
        json.rectified = rectified.clone();
        if failed.is_none() {
            failed = print(a.format, &json).err();
        }
    })?;
    if records.is_empty() {
        return Err(DetectError::Usage(format!(
            "--frames {}: none of them is a frame of the drive (its left files' stems; a video's 000000, 000001, …)",
            a.frames.join(",")
        )));
    }
    failed.map_or(Ok(()), Err)
}
