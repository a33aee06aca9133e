//! # farsight — stereo-guided selective super-resolution
//!
//! Far objects are a few pixels tall and detectors miss them. farsight measures depth with stereo
//! (or takes it from RGB-D input), super-resolves only the far-field regions of the frame, runs a
//! large detector on those tiles and a small one on the full frame, and fuses both into one list
//! with a distance per box.
//!
//! # Layout
//! Folders by layer; dependencies point one way, down this list
//! (commands → config → transports → service → schedule → learner → pipeline → stages → frame):
//! - [`commands`] — the binary's commands, one module each (options and body): detect,
//!   eval/replay/report merge, bench, calibrate, serve, client, load, learner; `src/main.rs`
//!   parses and dispatches; `farsight doctor` says what the installation is.
//! - [`config`] — composes every subsystem's own config section and hands each consumer its
//!   settings (the pipeline's, the sidecar's); only the commands import it.
//! - [`serve`] — the sidecar: service core, gRPC/HTTP transports, server, metrics, TLS, and
//!   the connections of the project's own clients, each stream's tracks.
//! - [`eval`] — replays and evaluation: KITTI readers (object, raw, odometry), matching, KITTI's official
//!   protocol, replay (optionally paced), paired comparisons, who found what, report, plots, galleries.
//! - [`recordings`] — recorded drives in and out (MCAP: ROS 2 and Foxglove, H.264/H.265 video;
//!   plain drives of two image folders or two video files) and the annotated channels of the MCAP
//!   output and the live Foxglove view; used by `eval` and `serve`.
//! - [`calibration`] — stereo calibration files read by content (KITTI, Middlebury, ROS
//!   camera_info, OpenCV FileStorage, plain numbers) and whether a pair needs rectifying.
//! - [`schedule`] — real-time frames: the two lanes a worker runs on, newest-wins waiting, each
//!   camera's stage clocks and the far budget they leave, skip reasons; used by `serve` and
//!   `eval` alike.
//! - [`learner`] — per-camera init / learn / optimize of the decision parameters, in SQLite.
//! - [`pipeline`] — composes the stages for one frame per [`pipeline::Mode`], timing each;
//!   [`output`] is its stable JSON.
//! - [`stages`] — the paper's stages, one file each: stereo, scene, decision, tiling, sr, detect,
//!   fusion; before them rectify (unrectified pairs remapped); and across frames, track
//!   (per-camera tracks: ids, distance, closing speed). They never use each other.
//! - [`frame`] — typed inputs and outputs, boxes and NMS ([`frame::boxes`]), crops, far mask and
//!   road-user band ([`frame::region`]), the cameras of an unrectified pair ([`frame::camera`]).
//!
//! At the bottom, beside [`frame`]: [`cpu`] (the CPU's model, flags and int8 format),
//! [`image_io`] (decoding with size checks before allocation),
//! [`inference`] (ONNX Runtime and image ↔ tensor), [`install`] (what the set-up recorded about
//! each model), [`proto`] (the generated gRPC types), [`logging`].

pub mod calibration;
pub mod commands;
pub mod config;
pub mod cpu;
pub mod eval;
pub mod frame;
pub mod image_io;
pub mod inference;
pub mod install;
pub mod learner;
pub mod logging;
pub mod output;
pub mod pipeline;
pub mod proto;
pub mod recordings;
pub mod schedule;
pub mod serve;
pub mod stages;

/// The git commit this binary was built from (`unknown` outside a git checkout; build.rs).
pub const GIT_COMMIT: &str = env!("FARSIGHT_GIT_COMMIT");
