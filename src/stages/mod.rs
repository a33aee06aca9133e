//! The paper's stages, one file each, in the order a frame meets them. Each is `XConfig` (serde)
//! → `X::new(&cfg)` (validated once) → `run(...)` on typed data from [`crate::frame`], with its
//! own `thiserror` error. Stages never use each other; [`crate::pipeline`] composes them.
//!
//! 0. [`rectify`] — an unrectified pair remapped (OpenCV's stereoRectify, initUndistortRectifyMap, remap).
//! 1. [`stereo`] — SGBM on the rectified pair, median filter, `D = f·b / (d + Δcx)`.
//! 2. [`scene`] — curvature, density, visibility and temporal-stability scores.
//! 3. [`decision`] — `S = 0.35(1−Sκ) + 0.35(1−Sρ) + 0.20·Sv + 0.10·Sh` against the learned θ.
//! 4. [`tiling`] — the static grid or depth-guided far-field tiles.
//! 5. [`sr`] — super-resolution of the tiles (ESRGAN-slim in ONNX Runtime, or bicubic).
//! 6. [`detect`] — ONNX detectors (raw YOLO head and end-to-end layouts), boxes in frame pixels.
//! 7. [`fusion`] — distances, depth consistency, NMS / GREEDYNMM across the branches.
//!
//! Across frames: [`track`] — per-camera tracks (SORT with time stamps): ids, filtered distance,
//! closing speed, time to contact; predictions for the next frame.

pub mod decision;
pub mod detect;
pub mod fusion;
pub mod rectify;
pub mod scene;
pub mod sr;
pub mod stereo;
pub mod tiling;
pub mod track;
