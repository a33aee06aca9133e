//! `farsight detect`: one frame through the pipeline in this process, printed as JSON or a table
//! and optionally drawn.

use std::path::PathBuf;

use clap::Args;

use crate::commands::args::{self, ArgsError, Format, InputArgs};
use crate::config::Config;
use crate::frame::ValidationError;
use crate::output::{self, FrameJson};
use crate::pipeline::{Mode, Pipeline, PipelineError};

#[derive(Debug, Clone, Args)]
pub struct DetectArgs {
    #[command(flatten)]
    pub input: InputArgs,
    /// baseline, near, sahi, full-sr, static, dynamic or adaptive (default: pipeline.mode).
    #[arg(long)]
    pub mode: Option<String>,
    #[arg(long, value_enum, default_value = "json")]
    pub format: Format,
    /// Write the left image with boxes, tiles and distances.
    #[arg(long)]
    pub draw: Option<PathBuf>,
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
    Draw(#[from] opencv::Error),
    /// The drawing could not be written (the message names the file).
    #[error("{0}")]
    DrawWrite(String),
    #[error(transparent)]
    Json(#[from] serde_json::Error),
}

pub fn command(cfg: &Config, a: &DetectArgs) -> Result<(), DetectError> {
    let mode: Mode = a
        .mode
        .as_deref()
        .unwrap_or(&cfg.pipeline.mode)
        .parse()
        .map_err(DetectError::Usage)?;
    let frame = args::read_frame(&a.input, cfg.limits.max_dim as u32)?;
    frame.validate(cfg.limits.max_dim)?;
    let pipeline = Pipeline::new(cfg)?;
    let result = pipeline.run(&frame, mode)?;
    let json = FrameJson::from(&result);
    if let Some(p) = &a.draw {
        let img = crate::eval::draw::overlay(frame.left(), &json)?;
        crate::eval::draw::write(p, &img).map_err(DetectError::DrawWrite)?;
    }
    match a.format {
        Format::Json => println!("{}", serde_json::to_string(&json)?),
        Format::Table => print!("{}", output::table(&json)),
    }
    Ok(())
}
