//! # farsight — stereo-guided selective super-resolution
//!
//! Far objects are a few pixels tall and detectors miss them. farsight measures depth with stereo
//! (or takes it from RGB-D input), super-resolves only the far-field regions of the frame, runs a
//! large detector on those tiles and a small one on the full frame, and fuses both into one list
//! with a distance per box.
//!
//! # Layout
//! One module per pipeline stage, plain functions and structs over images and numbers:
//! - [`stereo`] — OpenCV StereoSGBM, median filter, `D = f·b/d`, far mask.
//! - [`scene`] — curvature, density, visibility and stability scores.
//! - [`decision`] — `S = 0.35(1−Sκ) + 0.35(1−Sρ) + 0.20·Sv + 0.10·Sh` against the learned θ.
//! - [`learner`] — init / learn / optimize per camera, persisted in SQLite.
//! - [`tiling`] — static grid or depth-guided dynamic tiles.
//! - [`sr`] — ONNX super-resolution (ESRGAN-slim ×4) or bicubic.
//! - [`detect`] — ONNX detectors: raw YOLO head and end-to-end layouts.
//! - [`fusion`] — distances, depth-consistency filter, NMS / GREEDYNMM across branches.
//! - [`pipeline`] — composes the stages per [`pipeline::Mode`], timing each.
//!
//! Around them: [`frame`] (typed inputs/outputs and coordinate transforms), [`image_io`]
//! (decoding with size checks before allocation), [`kitti`] (dataset reader), [`eval`]
//! (ground-truth matching, AP40 by distance and difficulty), [`config`] (layered configuration),
//! [`inference`] (ONNX Runtime), [`output`] (the stable JSON), [`draw`] (overlays), [`bench`] (the
//! benchmark command).
//!
//! Evaluation: [`replay`] (a KITTI folder through a sidecar's `DetectStream`, or through the
//! pipeline in process — the same records either way), [`report`] (the figures per mode,
//! `report.json`/`report.md`, COCO files), [`plots`] (charts and overlays).
//!
//! The sidecar: [`service`] (worker pool, admission, deadlines), [`api`] (thin gRPC and HTTP
//! layers), [`server`] (listeners, readiness, graceful shutdown), [`metrics`] (Prometheus),
//! [`tls`] (optional TLS / mutual TLS for both listeners), [`load`] (the bounded load generator).

pub mod api;
pub mod bench;
pub mod config;
pub mod decision;
pub mod detect;
pub mod draw;
pub mod eval;
pub mod frame;
pub mod fusion;
pub mod image_io;
pub mod inference;
pub mod kitti;
pub mod learner;
pub mod load;
pub mod metrics;
pub mod output;
pub mod pipeline;
pub mod plots;
pub mod proto;
pub mod replay;
pub mod report;
pub mod scene;
pub mod server;
pub mod service;
pub mod sr;
pub mod stereo;
pub mod tiling;
pub mod tls;
