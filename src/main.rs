//! The `farsight` binary: the command line (clap), the configuration, dispatch into
//! [`farsight::commands`] (each command's options and body live there), and the one-line error.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::{Parser, Subcommand};

use farsight::commands::{bench, calibrate, client, detect, doctor, learner, load, run, serve, soak};
use farsight::config::Config;

#[derive(Parser)]
#[command(name = "farsight", version, about = "Stereo-guided selective super-resolution perception")]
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
    Detect(detect::DetectArgs),
    /// Run modes over a KITTI folder in process and evaluate them against label_2 by distance.
    Eval(run::EvalArgs),
    /// Stream a KITTI folder through a running sidecar's DetectStream, per mode, and evaluate it.
    Replay(run::ReplayArgs),
    /// Per-stage timings of each mode on the same frames, and the tracked ratios.
    Bench(bench::BenchArgs),
    /// Fit the far branch's score tables ([fusion] score_calibration) from near/far
    /// co-detections on unlabelled drives; prints the config section.
    Calibrate(calibrate::CalibrateArgs),
    /// Run the sidecar: gRPC + HTTP (health, readiness, metrics, detect).
    Serve(serve::ServeArgs),
    /// Call a running sidecar's Detect over gRPC and print the same JSON as `detect`.
    Client(client::ClientArgs),
    /// Bounded load on a sidecar (or one it starts): N concurrent DetectStream/Detect loops for S
    /// seconds; prints answers per status code, latency p50/p99 and the server's peak RSS.
    Load(load::LoadArgs),
    /// What this installation is (build, CPU, ONNX Runtime, models, OpenCV, FFmpeg, configuration,
    /// learner database, ports) and whether `serve` would start; exits non-zero naming what stops it.
    Doctor(doctor::DoctorArgs),
    /// Learned state between vehicles: export, import and merge learner documents (docs/FLEET.md).
    #[command(subcommand)]
    Learner(learner::LearnerCmd),
    /// Reports of runs: `report merge` puts the reports of sharded runs together.
    #[command(subcommand)]
    Report(run::ReportCmd),
    /// Diagnostics: hammer the learner database with synthetic frames, one transaction per frame,
    /// printing `committed <camera> <frames_seen> <threshold>` after each commit (crash tests).
    #[command(hide = true)]
    SoakLearner(soak::SoakArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let serving = matches!(cli.cmd, Cmd::Serve(_));
    let result = || -> Result<u8> {
        let cfg = Config::load(cli.config.as_deref())?;
        farsight::logging::init(&cfg.log);
        match &cli.cmd {
            Cmd::Detect(a) => detect::command(&cfg, a)?,
            Cmd::Eval(a) => run::eval(&cfg, a)?,
            Cmd::Replay(a) => run::replay(&cfg, a)?,
            Cmd::Bench(a) => bench::command(&cfg, a)?,
            Cmd::Calibrate(a) => calibrate::command(&cfg, a)?,
            Cmd::Serve(a) => serve::command(cfg, a)?,
            Cmd::Client(a) => client::command(&cfg, a)?,
            Cmd::Load(a) => load::command(cli.config.as_deref(), &cfg, a)?,
            Cmd::Learner(a) => learner::command(&cfg, a)?,
            Cmd::Report(a) => run::report(&cfg, a)?,
            Cmd::SoakLearner(a) => soak::command(&cfg, a)?,
            Cmd::Doctor(a) => return Ok(doctor::command(&cfg, a)?),
        }
        Ok(0)
    };
    let code = match result() {
        Ok(code) => code,
        Err(e) => {
            // Each cause once: errors that already show their source in their message (`sr.x4.model:
            // model …: …`) are not followed by it again.
            let mut msg: Vec<String> = Vec::new();
            for c in e.chain().map(|c| c.to_string()) {
                if !msg.last().is_some_and(|prev| prev.ends_with(&c)) {
                    msg.push(c);
                }
            }
            eprintln!("error: {}", msg.join(": "));
            1
        }
    };
    if serving {
        exit_now(code);
    }
    ExitCode::from(code)
}

/// Ends the process with `code` at once, without the C and C++ libraries' exit-time destructors.
/// `serve` ends so: once `server.shutdown_grace_s` has run out, a pipeline worker may still be
/// inside ONNX Runtime, and ONNX Runtime's and OpenCV's static destructors would free its memory
/// under it (SIGSEGV at exit). Everything of farsight's own is closed by then (`server::run`
/// writes and closes the learner database and stops both servers); stdout and stderr are flushed
/// here.
fn exit_now(code: u8) -> ! {
    use std::io::Write;
    let _ = std::io::stdout().flush();
    let _ = std::io::stderr().flush();
    // SAFETY: _exit(2) ends the process; nothing runs after it.
    unsafe { libc::_exit(i32::from(code)) }
}
