//! Evaluation: recorded drives through the pipeline (in process) or a sidecar (gRPC), scored
//! against ground truth.
//!
//! - [`kitti`] — the KITTI object and raw layouts: calibration, labels, Velodyne → depth.
//! - [`matching`] — ground-truth matching, recall / precision / AP40 by distance and difficulty.
//! - [`official`] — KITTI's own protocol: per class and difficulty, AP_R40 at real recall steps.
//! - [`replay`] — a drive per mode through `DetectStream` or the pipeline, as the same records.
//! - [`report`] — the figures per mode: `report.json`, `report.md`, COCO files.
//! - [`plots`] — charts and overlays (plotters); [`draw`] — boxes drawn on a frame.

pub mod draw;
pub mod kitti;
pub mod matching;
pub mod official;
pub mod plots;
pub mod replay;
pub mod report;
