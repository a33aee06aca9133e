//! The `farsight` binary: a thin CLI over the library.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};

use farsight::config::Config;
use farsight::eval::{self, Counts, MatchConfig, BIN_NAMES};
use farsight::frame::{Calibration, Frame, FrameInput};
use farsight::image_io;
use farsight::kitti::{KittiCalib, KittiDir};
use farsight::output::{self, FrameJson};
use farsight::pipeline::{Mode, Pipeline};

#[derive(Parser)]
#[command(
    name = "farsight",
    version,
    about = "Stereo-guided selective super-resolution perception"
)]
struct Cli {
    /// Configuration file layered over the embedded default.
    #[arg(long, global = true, env = "FARSIGHT_CONFIG")]
    config: Option<PathBuf>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Detect objects in one frame and print them with distances.
    Detect(DetectArgs),
    /// Run modes over a KITTI folder and count true detections by distance against label_2.
    Eval(EvalArgs),
    /// Per-stage timings of each mode on the same frames, and the tracked ratios.
    Bench(BenchArgs),
}

#[derive(Clone, Copy, ValueEnum)]
enum Format {
    Json,
    Table,
}

#[derive(Args)]
struct InputArgs {
    /// Left image (PNG/JPEG).
    #[arg(long, conflicts_with = "kitti")]
    left: Option<PathBuf>,
    /// Right image (PNG/JPEG): stereo input.
    #[arg(long, conflicts_with_all = ["depth", "kitti"])]
    right: Option<PathBuf>,
    /// Depth map (uint16 PNG, metres = value/256): RGB-D input.
    #[arg(long, conflicts_with = "kitti")]
    depth: Option<PathBuf>,
    /// Calibration: a KITTI calib file (P2/P3).
    #[arg(long, conflicts_with = "kitti")]
    calib: Option<PathBuf>,
    /// A KITTI object folder (image_2, image_3, calib, velodyne).
    #[arg(long)]
    kitti: Option<PathBuf>,
    /// Frame id in the KITTI folder.
    #[arg(long, requires = "kitti")]
    frame: Option<String>,
}

#[derive(Args)]
struct DetectArgs {
    #[command(flatten)]
    input: InputArgs,
    /// baseline, near, sahi, full-sr, static or dynamic (default: pipeline.mode).
    #[arg(long)]
    mode: Option<String>,
    #[arg(long, value_enum, default_value = "json")]
    format: Format,
    /// Write the left image with boxes, tiles and distances.
    #[arg(long)]
    draw: Option<PathBuf>,
}

#[derive(Args)]
struct EvalArgs {
    /// A KITTI object folder with label_2.
    #[arg(long)]
    kitti: PathBuf,
    /// Comma-separated modes.
    #[arg(
        long,
        default_value = "baseline,sahi,full-sr,static,dynamic",
        value_delimiter = ','
    )]
    modes: Vec<String>,
    /// Only these frame ids (default: all of image_2).
    #[arg(long, value_delimiter = ',')]
    frames: Vec<String>,
    /// IoU for a true detection.
    #[arg(long, default_value_t = 0.5)]
    iou: f32,
    /// Write the counts as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Args)]
struct BenchArgs {
    /// A KITTI object folder.
    #[arg(long)]
    kitti: PathBuf,
    /// Frame ids (default: 000107).
    #[arg(long, value_delimiter = ',', default_value = "000107")]
    frames: Vec<String>,
    /// Comma-separated modes.
    #[arg(
        long,
        default_value = "baseline,sahi,full-sr,static,dynamic",
        value_delimiter = ','
    )]
    modes: Vec<String>,
    /// Runs per frame and mode.
    #[arg(long, default_value_t = 3)]
    repeat: usize,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

fn init_tracing(cfg: &Config) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(&cfg.log.level));
    let b = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = if cfg.log.format == "json" {
        b.json().try_init()
    } else {
        b.try_init()
    };
}

fn parse_modes(v: &[String]) -> Result<Vec<Mode>> {
    v.iter()
        .map(|m| m.parse::<Mode>().map_err(anyhow::Error::msg))
        .collect()
}

fn read_frame(a: &InputArgs, max_dim: u32) -> Result<Frame> {
    if let Some(dir) = &a.kitti {
        let id = a
            .frame
            .as_deref()
            .context("--frame is required with --kitti")?;
        return Ok(KittiDir::new(dir).frame(id, max_dim)?);
    }
    let left_path = a
        .left
        .as_deref()
        .context("give --left with --right or --depth, or --kitti DIR --frame ID")?;
    let calib_path = a
        .calib
        .as_deref()
        .context("--calib is required with --left")?;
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
        _ => bail!("give exactly one of --right (stereo) or --depth (RGB-D)"),
    };
    let id = left_path
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("frame")
        .to_string();
    Ok(Frame {
        frame_id: id,
        camera_id: "cli".into(),
        input,
        calibration,
    })
}

fn read_calib(path: &Path) -> Result<Calibration> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("calib: cannot read {}", path.display()))?;
    Ok(KittiCalib::parse(&path.display().to_string(), &text)?.calibration())
}

fn detect(cfg: &Config, a: &DetectArgs) -> Result<()> {
    let mode: Mode = a
        .mode
        .as_deref()
        .unwrap_or(&cfg.pipeline.mode)
        .parse()
        .map_err(anyhow::Error::msg)?;
    let frame = read_frame(&a.input, cfg.limits.max_dim as u32)?;
    frame.validate(cfg.limits.max_dim)?;
    let pipeline = Pipeline::new(cfg)?;
    let result = pipeline.run(&frame, mode)?;
    let json = FrameJson::from(&result);
    if let Some(p) = &a.draw {
        let img = farsight::draw::overlay(frame.left(), &json)?;
        farsight::draw::write(p, &img).map_err(anyhow::Error::msg)?;
    }
    match a.format {
        Format::Json => println!("{}", serde_json::to_string(&json)?),
        Format::Table => print!("{}", output::table(&json)),
    }
    Ok(())
}

fn eval_cmd(cfg: &Config, a: &EvalArgs) -> Result<()> {
    let modes = parse_modes(&a.modes)?;
    let dir = KittiDir::new(&a.kitti);
    let ids = if a.frames.is_empty() {
        dir.frame_ids()?
    } else {
        a.frames.clone()
    };
    let pipeline = Pipeline::new(cfg)?;
    let mcfg = MatchConfig {
        iou: a.iou,
        ..Default::default()
    };
    let mut rows = Vec::new();
    for mode in &modes {
        let mut total = Counts::default();
        let mut ms = 0.0;
        for id in &ids {
            let frame = dir.frame(id, cfg.limits.max_dim as u32)?;
            let labels = dir.labels(id)?;
            let r = pipeline.run(&frame, *mode)?;
            ms += r.timings.total;
            total.add(&eval::match_frame(&r.detections, &labels, &mcfg));
        }
        let per_frame = ms / ids.len().max(1) as f64;
        tracing::info!(
            mode = mode.as_str(),
            ms_per_frame = per_frame,
            "eval mode done"
        );
        rows.push((mode.as_str().to_string(), total, per_frame));
    }
    println!(
        "{:<9} {}  {:>5} {:>8}",
        "mode",
        BIN_NAMES.map(|b| format!("{b:>9}")).join(" "),
        "FP",
        "ms/frame"
    );
    if let Some((_, c, _)) = rows.first() {
        println!(
            "{:<9} {}",
            "(gt)",
            c.gt.map(|g| format!("{g:>9}")).join(" ")
        );
    }
    for (m, c, t) in &rows {
        println!(
            "{:<9} {}  {:>5} {:>8.0}",
            m,
            c.tp.map(|v| format!("{v:>9}")).join(" "),
            c.fp,
            t
        );
    }
    if let Some(p) = &a.json {
        let v: Vec<_> = rows
            .iter()
            .map(|(m, c, t)| serde_json::json!({"mode": m, "counts": c, "ms_per_frame": t}))
            .collect();
        std::fs::write(p, serde_json::to_string_pretty(&v)?)
            .with_context(|| format!("--json: cannot write {}", p.display()))?;
    }
    Ok(())
}

fn bench_cmd(cfg: &Config, a: &BenchArgs) -> Result<()> {
    let modes = parse_modes(&a.modes)?;
    let dir = KittiDir::new(&a.kitti);
    let frames = a
        .frames
        .iter()
        .map(|id| dir.frame(id, cfg.limits.max_dim as u32))
        .collect::<Result<Vec<_>, _>>()?;
    let pipeline = Pipeline::new(cfg)?;
    let report = farsight::bench::run(&pipeline, &frames, &modes, a.repeat)?;
    print!("{}", farsight::bench::table(&report));
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("--json: cannot write {}", p.display()))?;
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let run = || -> Result<()> {
        let cfg = Config::load(cli.config.as_deref())?;
        init_tracing(&cfg);
        match &cli.cmd {
            Cmd::Detect(a) => detect(&cfg, a),
            Cmd::Eval(a) => eval_cmd(&cfg, a),
            Cmd::Bench(a) => bench_cmd(&cfg, a),
        }
    };
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let msg: Vec<String> = e.chain().map(|c| c.to_string()).collect();
            eprintln!("error: {}", msg.join(": "));
            ExitCode::FAILURE
        }
    }
}
