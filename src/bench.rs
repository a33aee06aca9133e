//! `farsight bench`: per-stage medians for each mode on the same frames, in one run, and the
//! ratios the project tracks (SR time dynamic ÷ full-frame, stereo stage ÷ bare SGBM call).

use std::time::Instant;

use serde::Serialize;

use crate::frame::{Frame, FrameInput};
use crate::pipeline::{Mode, Pipeline, PipelineError, StageTimings};

/// Medians of one mode's stage timings over the runs.
#[derive(Debug, Clone, Serialize)]
pub struct ModeBench {
    pub mode: String,
    pub runs: usize,
    pub median_ms: StageTimings,
    pub sr_pixels: i64,
    pub tiles: usize,
    pub detections: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub frames: Vec<String>,
    pub modes: Vec<ModeBench>,
    /// Median SR time of `dynamic` ÷ that of `full-sr` (when both ran).
    pub sr_ratio_dynamic_vs_full: Option<f64>,
    /// Median total time of `dynamic` ÷ `sahi`.
    pub total_ratio_dynamic_vs_sahi: Option<f64>,
    /// Median stereo stage ÷ a bare SGBM `compute` on the same pair (stereo frames only).
    pub stereo_ratio_vs_bare_sgbm: Option<f64>,
    pub bare_sgbm_ms: Option<f64>,
}

pub fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

fn median_timings(all: &[StageTimings]) -> StageTimings {
    let pick = |f: fn(&StageTimings) -> f64| median(&mut all.iter().map(f).collect::<Vec<_>>());
    StageTimings {
        stereo: pick(|t| t.stereo),
        tiling: pick(|t| t.tiling),
        sr: pick(|t| t.sr),
        near: pick(|t| t.near),
        far: pick(|t| t.far),
        fusion: pick(|t| t.fusion),
        total: pick(|t| t.total),
    }
}

/// Runs every mode `repeat` times over `frames` (after one warm-up frame per mode).
pub fn run(pipeline: &Pipeline, frames: &[Frame], modes: &[Mode], repeat: usize) -> Result<BenchReport, PipelineError> {
    let mut out = Vec::new();
    for &mode in modes {
        if let Some(f) = frames.first() {
            pipeline.run(f, mode)?;
        }
        let mut timings = Vec::new();
        let (mut px, mut tiles, mut dets) = (0, 0, 0);
        for _ in 0..repeat.max(1) {
            for f in frames {
                let r = pipeline.run(f, mode)?;
                px = r.sr_pixels;
                tiles = r.tiles.len();
                dets = r.detections.len();
                timings.push(r.timings);
            }
        }
        tracing::info!(mode = mode.as_str(), runs = timings.len(), "bench mode done");
        out.push(ModeBench {
            mode: mode.as_str().into(),
            runs: timings.len(),
            median_ms: median_timings(&timings),
            sr_pixels: px,
            tiles,
            detections: dets,
        });
    }
    let find = |m: &str| out.iter().find(|b| b.mode == m).map(|b| b.median_ms.clone());
    let sr_ratio = match (find("dynamic"), find("full-sr")) {
        (Some(d), Some(f)) if f.sr > 0.0 => Some(d.sr / f.sr),
        _ => None,
    };
    let total_ratio = match (find("dynamic"), find("sahi")) {
        (Some(d), Some(s)) if s.total > 0.0 => Some(d.total / s.total),
        _ => None,
    };
    // Bare SGBM on the first stereo frame, against the stage's own time on the same pair.
    let mut bare = None;
    let mut stage = None;
    if let Some(f) = frames.iter().find(|f| matches!(f.input, FrameInput::Stereo { .. })) {
        if let FrameInput::Stereo { left, right } = &f.input {
            let (mut b, mut s) = (Vec::new(), Vec::new());
            for _ in 0..repeat.max(3) {
                let t = Instant::now();
                pipeline.stereo().disparity(left, right)?;
                b.push(t.elapsed().as_secs_f64() * 1000.0);
                let t = Instant::now();
                pipeline.depth(f)?;
                s.push(t.elapsed().as_secs_f64() * 1000.0);
            }
            bare = Some(median(&mut b));
            stage = Some(median(&mut s));
        }
    }
    Ok(BenchReport {
        frames: frames.iter().map(|f| f.frame_id.clone()).collect(),
        modes: out,
        sr_ratio_dynamic_vs_full: sr_ratio,
        total_ratio_dynamic_vs_sahi: total_ratio,
        stereo_ratio_vs_bare_sgbm: match (stage, bare) {
            (Some(s), Some(b)) if b > 0.0 => Some(s / b),
            _ => None,
        },
        bare_sgbm_ms: bare,
    })
}

/// The report as a text table.
pub fn table(r: &BenchReport) -> String {
    let mut s = format!("frames: {}\n", r.frames.join(", "));
    s.push_str(&format!(
        "{:<9} {:>5} {:>8} {:>8} {:>9} {:>8} {:>8} {:>8} {:>9} {:>10} {:>5}\n",
        "mode", "runs", "stereo", "tiling", "sr", "near", "far", "fusion", "total", "sr_px", "tiles"
    ));
    for m in &r.modes {
        let t = &m.median_ms;
        s.push_str(&format!(
            "{:<9} {:>5} {:>8.1} {:>8.1} {:>9.1} {:>8.1} {:>8.1} {:>8.1} {:>9.1} {:>10} {:>5}\n",
            m.mode, m.runs, t.stereo, t.tiling, t.sr, t.near, t.far, t.fusion, t.total, m.sr_pixels, m.tiles
        ));
    }
    let f = |v: Option<f64>| v.map_or("n/a".to_string(), |v| format!("{v:.3}"));
    s.push_str(&format!("SR time ratio dynamic / full-sr: {}\n", f(r.sr_ratio_dynamic_vs_full)));
    s.push_str(&format!("frame time ratio dynamic / sahi: {}\n", f(r.total_ratio_dynamic_vs_sahi)));
    s.push_str(&format!(
        "stereo stage / bare SGBM ({} ms): {}\n",
        f(r.bare_sgbm_ms),
        f(r.stereo_ratio_vs_bare_sgbm)
    ));
    s
}
