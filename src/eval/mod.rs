//! Evaluation: recorded drives through the pipeline (in process) or a sidecar (gRPC), scored
//! against ground truth.
//!
//! - [`kitti`] — the KITTI object, raw and odometry layouts: calibration, labels, time stamps,
//!   Velodyne → depth; [`resample`] — a lower-resolution camera made from a recorded one
//!   (`--resample`).
//! - [`replay`] — a drive per mode through `DetectStream` or the pipeline, as [`record`]s
//!   (optionally paced by the sequence's time stamps).
//! - [`matching`] — ground-truth matching, recall / precision / AP40 by distance and difficulty;
//!   [`matched`] — each run's frames matched once for what follows; [`official`] — KITTI's own
//!   protocol: per class and difficulty, AP_R40 at real recall steps; [`heights`] — recall by
//!   apparent (box) height.
//! - [`bootstrap`] — percentiles and the paired bootstrap; [`compare`] — every mode against a
//!   reference mode with 95 % intervals.
//! - [`objects`] — who found what, and far false positives; [`pr`] — precision–recall curves;
//!   [`timeline`] — per-frame latency, SR and learner state, late frames.
//! - [`report`] — the figures per mode from the records alone: `report.json`, `report.md`, COCO
//!   files; [`kitti_results`] — KITTI object result files.
//! - [`plots`] — charts and overlays (plotters); [`gallery`] — who-found-what crops; [`draw`] —
//!   boxes drawn on a frame.
//! - [`gate`] — the learned gate over a long (looped) run against `dynamic` and `near`, per
//!   learner phase.
//! - [`merge`] — what a `--shard` run leaves for `farsight report merge`, and the merge.
//! - [`tracked`] — the far pass placed by tracks against `dynamic`'s on a sequence (kept share,
//!   far-pass time and pixels; `farsight bench`).

pub mod bootstrap;
pub mod compare;
pub mod draw;
pub mod gallery;
pub mod gate;
pub mod heights;
pub mod kitti;
pub mod kitti_results;
pub mod matched;
pub mod matching;
pub mod merge;
pub mod objects;
pub mod official;
pub mod plots;
pub mod pr;
pub mod record;
pub mod replay;
pub mod report;
pub mod resample;
pub mod streaming;
pub mod timeline;
pub mod tracked;
