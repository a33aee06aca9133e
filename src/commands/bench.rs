//! `farsight bench`: per-stage medians for each mode on the same frames, in one run, and the
//! ratios the project tracks (SR time dynamic ÷ full-frame, stereo stage ÷ bare SGBM call); on a
//! sequence, also the far pass placed by tracks against `dynamic`'s ([`crate::eval::tracked`]).

use std::path::PathBuf;
use std::time::Instant;

use opencv::core::MatTraitConst;
use serde::Serialize;

use crate::commands::args::{self, ArgsError};
use crate::config::Config;
use crate::eval::kitti::{KittiError, KittiSource};
use crate::eval::replay::{self, ReplayError};
use crate::eval::tracked::{self, TrackedError};
use crate::frame::{BBox, Branch, Detection, Frame, FrameInput};
use crate::learner::LearnerConfig;
use crate::pipeline::{Mode, Pipeline, PipelineError, StageTimings};
use crate::stages::track::{FrameGeometry, TrackConfig, Tracker};

/// Medians of one mode's stage timings over the runs.
#[derive(Debug, Clone, Serialize)]
pub struct ModeBench {
    pub mode: String,
    pub runs: usize,
    pub median_ms: StageTimings,
    pub sr_pixels: i64,
    pub tiles: usize,
    pub detections: usize,
    /// Share of runs with SR on.
    pub sr_share: f64,
    /// Median of wall ÷ (slower branch + serial stages) per run, for the two-branch modes.
    pub overlap_ratio: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    /// The CPU, its flags and the load when the run began: timings are only comparable on one
    /// machine and within one run.
    pub cpu: Option<crate::cpu::CpuSummary>,
    pub frames: Vec<String>,
    pub modes: Vec<ModeBench>,
    /// Median SR time of `dynamic` ÷ that of `full-sr` (when both ran).
    pub sr_ratio_dynamic_vs_full: Option<f64>,
    /// Median total time of `dynamic` ÷ `sahi`.
    pub total_ratio_dynamic_vs_sahi: Option<f64>,
    /// Median total time of `adaptive` ÷ `sahi`.
    pub total_ratio_adaptive_vs_sahi: Option<f64>,
    /// Mean total time of `adaptive` ÷ `sahi` (throughput: adaptive mixes SR and non-SR frames).
    pub mean_ratio_adaptive_vs_sahi: Option<f64>,
    /// Median stereo stage (band-limited SGBM) ÷ a bare full-frame SGBM `compute` on the same
    /// pair (stereo frames only).
    pub stereo_ratio_vs_bare_sgbm: Option<f64>,
    pub bare_sgbm_ms: Option<f64>,
    /// The tracker's cost per frame at [`TRACK_BENCH_OBJECTS`] objects ([`track_bench`]).
    pub tracks: TrackBench,
    /// Rectifying an unrectified pair of the first stereo frame's size ([`remap_bench`]).
    pub remap: Option<RemapBench>,
    /// Each stage within the mode runs against its bare call alone, on the same frames.
    pub floors: Vec<StageFloor>,
}

/// One stage's time within the mode runs (where it runs beside the other lane) against its bare
/// call alone on the same input, both in this run: the near detector's session run on the frame's
/// input tensor, SGBM's own `compute` calls, the far detector's session run on canvases of the
/// same sizes (docs/PERFORMANCE.md, "Keeping up with the camera").
#[derive(Debug, Clone, Serialize)]
pub struct StageFloor {
    pub stage: String,
    /// The mode whose stage times these are.
    pub mode: String,
    /// Medians, milliseconds: the stage per frame (far: per call) and the bare call.
    pub stage_ms: f64,
    pub bare_ms: f64,
    /// `stage_ms / bare_ms`.
    pub ratio: f64,
    pub samples: usize,
}

/// The cost of rectifying one pair (`stages::rectify`: both images through `cv::remap` with
/// maps computed once), on the first stereo frame made raw: its camera with a plumb_bob
/// distortion and the two cameras turned ±0.5° about the vertical.
#[derive(Debug, Clone, Serialize)]
pub struct RemapBench {
    pub width: i32,
    pub height: i32,
    pub runs: usize,
    /// Wall time per pair (both images).
    pub median_ms: f64,
    pub max_ms: f64,
    /// Building the maps, once per camera and calibration.
    pub maps_ms: f64,
}

/// Times [`crate::stages::rectify::Rectifier::rectify`] on `frame`'s pair, `runs` times after
/// two untimed ones.
pub fn remap_bench(frame: &Frame, runs: usize) -> Result<Option<RemapBench>, crate::stages::rectify::RectifyError> {
    use crate::frame::camera::{CameraModel, StereoCameras};
    let FrameInput::Stereo { left, right } = &frame.input else {
        return Ok(None);
    };
    let c = &frame.calibration;
    let (w, h) = (left.cols() as u32, left.rows() as u32);
    let p = |tx: f64| [c.fx, 0.0, c.cx, tx, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0];
    let turned = |a: f64| [a.cos(), 0.0, a.sin(), 0.0, 1.0, 0.0, -a.sin(), 0.0, a.cos()];
    let camera = |tx: f64, a: f64| CameraModel {
        d: vec![-0.2, 0.05, 0.001, -0.0005, 0.0],
        r: turned(a),
        ..CameraModel::rectified(w, h, p(tx))
    };
    let cameras = StereoCameras {
        left: camera(0.0, 0.5f64.to_radians()),
        right: camera(-c.fx * c.baseline_m, -0.5f64.to_radians()),
    };
    let t = Instant::now();
    let r = crate::stages::rectify::Rectifier::new(&cameras)?;
    let maps_ms = t.elapsed().as_secs_f64() * 1000.0;
    let mut times = Vec::with_capacity(runs);
    for i in 0..runs + 2 {
        let t = Instant::now();
        r.rectify(left, right)?;
        if i >= 2 {
            times.push(t.elapsed().as_secs_f64() * 1000.0);
        }
    }
    let max_ms = times.iter().copied().fold(0.0, f64::max);
    Ok(Some(RemapBench {
        width: left.cols(),
        height: left.rows(),
        runs,
        median_ms: median(&mut times),
        max_ms,
        maps_ms,
    }))
}

/// Objects in the tracker bench's synthetic scene.
pub const TRACK_BENCH_OBJECTS: usize = 50;

/// The tracker's cost per frame (`Tracker::update`, association and filters) on a synthetic
/// scene: `objects` boxes moving and closing at their own speeds across a 1241×376 frame, each
/// detected with a pixel of jitter on 90 % of the frames, plus 3 one-frame clutter boxes.
#[derive(Debug, Clone, Serialize)]
pub struct TrackBench {
    pub objects: usize,
    pub frames: usize,
    /// Wall time per frame.
    pub median_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    /// The thread's CPU time per frame (what a loaded machine's preemption does not add to).
    pub cpu_median_ms: f64,
    pub cpu_max_ms: f64,
    /// Open tracks after the last frame.
    pub open_tracks: usize,
}

/// Times `frames` tracker updates on the synthetic scene of [`TrackBench`] (after 20 untimed ones).
pub fn track_bench(cfg: &TrackConfig, objects: usize, frames: usize) -> TrackBench {
    let mut rng = 0x2545_f491_4f6c_dd1du64;
    let mut next = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng >> 11) as f64 / (1u64 << 53) as f64
    };
    // Per object: position, size, velocity (px/frame), distance and closing (m/frame).
    let objs: Vec<[f64; 6]> = (0..objects)
        .map(|_| {
            let z = 10.0 + 90.0 * next();
            [
                40.0 + 1160.0 * next(),
                150.0 + 120.0 * next(),
                386.0 * 1.6 / z,
                4.0 * next() - 2.0,
                z,
                0.5 * next(),
            ]
        })
        .collect();
    let geometry = FrameGeometry {
        width: 1241,
        height: 376,
        focal_baseline: 386.0,
    };
    let mut tracker = Tracker::new(cfg);
    let mut times = Vec::with_capacity(frames);
    let mut cpu_times = Vec::with_capacity(frames);
    for f in 0..frames + 20 {
        let k = f as f64;
        let mut dets: Vec<Detection> = Vec::with_capacity(objects + 3);
        for (i, o) in objs.iter().enumerate() {
            if next() < 0.1 {
                continue;
            }
            let z = (o[4] - o[5] * k).max(3.0);
            let h = (o[2] * o[4] / z).min(200.0);
            let x = (o[0] + o[3] * k).rem_euclid(1200.0) + next() - 0.5;
            let y = o[1] + next() - 0.5;
            dets.push(det(
                BBox::new(x as f32, y as f32, (x + 1.3 * h) as f32, (y + h) as f32),
                i,
                Some(z as f32),
            ));
        }
        for i in 0..3 {
            let (x, y) = (1200.0 * next(), 150.0 + 150.0 * next());
            dets.push(det(
                BBox::new(x as f32, y as f32, x as f32 + 12.0, y as f32 + 9.0),
                objects + i,
                None,
            ));
        }
        let (t, c) = (Instant::now(), thread_cpu_ms());
        let r = tracker.update(&mut dets, Some(k * 0.1), geometry);
        let (ms, cpu) = (t.elapsed().as_secs_f64() * 1000.0, thread_cpu_ms() - c);
        if r.is_ok() && f >= 20 {
            times.push(ms);
            cpu_times.push(cpu);
        }
    }
    let mut sorted = times.clone();
    sorted.sort_by(f64::total_cmp);
    let p99 = sorted
        .get(((sorted.len() as f64 * 0.99) as usize).min(sorted.len().saturating_sub(1)))
        .copied()
        .unwrap_or(f64::NAN);
    TrackBench {
        objects,
        frames: times.len(),
        median_ms: median(&mut times),
        p99_ms: p99,
        max_ms: sorted.last().copied().unwrap_or(f64::NAN),
        cpu_max_ms: cpu_times.iter().copied().fold(f64::NAN, f64::max),
        cpu_median_ms: median(&mut cpu_times),
        open_tracks: tracker.len(),
    }
}

/// CPU time of the calling thread, milliseconds (`CLOCK_THREAD_CPUTIME_ID`; NaN where unavailable).
fn thread_cpu_ms() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec into the valid, exclusively borrowed `ts`.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return f64::NAN;
    }
    ts.tv_sec as f64 * 1000.0 + ts.tv_nsec as f64 / 1e6
}

fn det(bbox: BBox, i: usize, distance_m: Option<f32>) -> Detection {
    Detection {
        bbox,
        score: 0.3 + (i % 7) as f32 * 0.1,
        class_id: 2,
        class_name: "car".into(),
        distance_m,
        branch: Branch::Near,
        track: None,
    }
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

/// Runs every mode `repeat` times over `frames`, interleaved (frame by frame, every mode in
/// turn, so load on the machine falls on all modes alike), after one warm-up pass of every mode
/// over every frame (ONNX Runtime plans each new input shape once). `adaptive` runs with a fresh
/// learner (`learner`) fed by its own decisions, as in the sidecar.
pub fn run(
    pipeline: &Pipeline,
    learner: &LearnerConfig,
    frames: &[Frame],
    modes: &[Mode],
    repeat: usize,
) -> Result<BenchReport, PipelineError> {
    struct Acc {
        timings: Vec<StageTimings>,
        px: i64,
        tiles: usize,
        dets: usize,
        sr_on: usize,
        overlap: Vec<f64>,
        calls: Vec<crate::pipeline::FarCall>,
    }
    let cpu = crate::cpu::CpuSummary::now();
    let learners = crate::learner::Learners::new(learner, pipeline.config().tiling.max_tiles, Vec::new());
    let run_one = |mode: Mode, f: &Frame| -> Result<crate::pipeline::FrameResult, PipelineError> {
        if mode.is_adaptive() {
            Ok(learners.run_adaptive(pipeline, f, "bench", learner.policy_of(mode))?.0)
        } else {
            pipeline.run(f, mode)
        }
    };
    for f in frames {
        for &mode in modes {
            run_one(mode, f)?;
        }
    }
    let mut acc: Vec<Acc> = modes
        .iter()
        .map(|_| Acc {
            timings: Vec::new(),
            px: 0,
            tiles: 0,
            dets: 0,
            sr_on: 0,
            overlap: Vec::new(),
            calls: Vec::new(),
        })
        .collect();
    for _ in 0..repeat.max(1) {
        for f in frames {
            for (k, &mode) in modes.iter().enumerate() {
                let r = run_one(mode, f)?;
                let a = &mut acc[k];
                a.px += r.sr_pixels;
                a.tiles += r.tiles.len();
                a.dets += r.detections.len();
                a.sr_on += usize::from(!r.tiles.is_empty());
                a.calls.extend(r.far_calls.iter().copied());
                let t = &r.timings;
                if matches!(mode, Mode::Dynamic | Mode::Static | Mode::FullSr) {
                    let expected = t.near.max(t.stereo + t.far) + t.fusion;
                    if expected > 0.0 {
                        a.overlap.push(t.total / expected);
                    }
                }
                a.timings.push(r.timings);
            }
        }
    }
    let mut out = Vec::new();
    let mut mean_total = std::collections::HashMap::new();
    for (&mode, a) in modes.iter().zip(acc.iter_mut()) {
        let runs = a.timings.len().max(1);
        mean_total.insert(mode.as_str(), a.timings.iter().map(|t| t.total).sum::<f64>() / runs as f64);
        tracing::info!(mode = mode.as_str(), runs, "bench mode done");
        out.push(ModeBench {
            mode: mode.as_str().into(),
            runs: a.timings.len(),
            median_ms: median_timings(&a.timings),
            sr_pixels: a.px / runs as i64,
            tiles: a.tiles / runs,
            detections: a.dets / runs,
            sr_share: a.sr_on as f64 / runs as f64,
            overlap_ratio: (!a.overlap.is_empty()).then(|| median(&mut a.overlap)),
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
    let adaptive_mean_ratio = match (mean_total.get("adaptive"), mean_total.get("sahi")) {
        (Some(a), Some(s)) if *s > 0.0 => Some(a / s),
        _ => None,
    };
    let adaptive_ratio = match (find("adaptive"), find("sahi")) {
        (Some(a), Some(s)) if s.total > 0.0 => Some(a.total / s.total),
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
                pipeline.stereo().disparity(left, right, &f.calibration)?;
                b.push(t.elapsed().as_secs_f64() * 1000.0);
                let t = Instant::now();
                pipeline.depth(f)?;
                s.push(t.elapsed().as_secs_f64() * 1000.0);
            }
            bare = Some(median(&mut b));
            stage = Some(median(&mut s));
        }
    }
    let floors = stage_floors(
        pipeline,
        frames,
        modes,
        &acc.iter().map(|a| (a.timings.as_slice(), a.calls.as_slice())).collect::<Vec<_>>(),
    )?;
    Ok(BenchReport {
        floors,
        cpu,
        frames: frames.iter().map(|f| f.frame_id.clone()).collect(),
        modes: out,
        sr_ratio_dynamic_vs_full: sr_ratio,
        total_ratio_dynamic_vs_sahi: total_ratio,
        total_ratio_adaptive_vs_sahi: adaptive_ratio,
        mean_ratio_adaptive_vs_sahi: adaptive_mean_ratio,
        stereo_ratio_vs_bare_sgbm: match (stage, bare) {
            (Some(s), Some(b)) if b > 0.0 => Some(s / b),
            _ => None,
        },
        bare_sgbm_ms: bare,
        tracks: track_bench(&pipeline.config().track, TRACK_BENCH_OBJECTS, 200),
        remap: match frames.iter().find(|f| matches!(f.input, FrameInput::Stereo { .. })) {
            Some(f) => remap_bench(f, repeat.max(1) * 10).unwrap_or_else(|e| {
                tracing::warn!(error = %e, "the remap bench could not run");
                None
            }),
            None => None,
        },
    })
}

/// The stages of the first of adaptive, dynamic and near that ran, against their bare calls
/// alone on the same frames ([`StageFloor`]); `runs` holds each mode's stage timings and far calls.
fn stage_floors(
    pipeline: &Pipeline,
    frames: &[Frame],
    modes: &[Mode],
    runs: &[(&[StageTimings], &[crate::pipeline::FarCall])],
) -> Result<Vec<StageFloor>, PipelineError> {
    let Some(k) = [Mode::Adaptive, Mode::Dynamic, Mode::Near]
        .iter()
        .find_map(|m| modes.iter().position(|x| x == m))
    else {
        return Ok(Vec::new());
    };
    let (timings, calls) = runs[k];
    let mode = modes[k].as_str().to_string();
    let floor = |stage: &str, mut stage_v: Vec<f64>, mut bare_v: Vec<f64>| {
        let (s, b) = (median(&mut stage_v), median(&mut bare_v));
        StageFloor {
            stage: stage.into(),
            mode: mode.clone(),
            stage_ms: s,
            bare_ms: b,
            ratio: s / b,
            samples: stage_v.len(),
        }
    };
    let mut out = Vec::new();
    let near: Vec<f64> = timings.iter().map(|t| t.near).filter(|&v| v > 0.0).collect();
    if !near.is_empty() {
        let bare = frames
            .iter()
            .map(|f| Ok(pipeline.near_detector().bare_call_ms(None, f.left())?))
            .collect::<Result<Vec<f64>, PipelineError>>()?;
        out.push(floor("near", near, bare));
    }
    let stereo_frames: Vec<&Frame> = frames.iter().filter(|f| matches!(f.input, FrameInput::Stereo { .. })).collect();
    let stereo: Vec<f64> = timings.iter().map(|t| t.stereo).filter(|&v| v > 1.0).collect();
    if !stereo_frames.is_empty() && !stereo.is_empty() {
        let mut bare = Vec::new();
        for f in &stereo_frames {
            if let Some(o) = pipeline.stereo_run(f)? {
                bare.push(o.sgbm_ms);
            }
        }
        out.push(floor("stereo", stereo, bare));
    }
    if !calls.is_empty() {
        let mut bare = Vec::with_capacity(calls.len());
        for c in calls {
            let canvas =
                opencv::core::Mat::new_rows_cols_with_default(c.height, c.width, opencv::core::CV_8UC3, opencv::core::Scalar::all(114.0))?;
            bare.push(pipeline.far_detector().bare_call_ms(Some(0), &canvas)?);
        }
        out.push(floor("far call", calls.iter().map(|c| c.ms).collect(), bare));
    }
    Ok(out)
}

/// The report as a text table.
pub fn table(r: &BenchReport) -> String {
    let mut s = match &r.cpu {
        Some(c) => format!("cpu: {c}\n"),
        None => "cpu: unknown (/proc/cpuinfo unreadable)\n".to_string(),
    };
    s.push_str(&format!("frames: {}\n", r.frames.join(", ")));
    s.push_str(&format!(
        "{:<9} {:>5} {:>8} {:>8} {:>9} {:>8} {:>8} {:>8} {:>9} {:>10} {:>5} {:>6} {:>7}\n",
        "mode", "runs", "stereo", "tiling", "sr", "near", "far", "fusion", "total", "sr_px", "tiles", "sr_on", "overlap"
    ));
    for m in &r.modes {
        let t = &m.median_ms;
        s.push_str(&format!(
            "{:<9} {:>5} {:>8.1} {:>8.1} {:>9.1} {:>8.1} {:>8.1} {:>8.1} {:>9.1} {:>10} {:>5} {:>5.0}% {:>7}\n",
            m.mode,
            m.runs,
            t.stereo,
            t.tiling,
            t.sr,
            t.near,
            t.far,
            t.fusion,
            t.total,
            m.sr_pixels,
            m.tiles,
            m.sr_share * 100.0,
            m.overlap_ratio.map_or("-".to_string(), |v| format!("{v:.3}"))
        ));
    }
    let f = |v: Option<f64>| v.map_or("n/a".to_string(), |v| format!("{v:.3}"));
    s.push_str(&format!("SR time ratio dynamic / full-sr: {}\n", f(r.sr_ratio_dynamic_vs_full)));
    s.push_str(&format!(
        "frame time ratio dynamic / sahi (medians): {}\n",
        f(r.total_ratio_dynamic_vs_sahi)
    ));
    s.push_str(&format!(
        "frame time ratio adaptive / sahi: {} (medians), {} (means)\n",
        f(r.total_ratio_adaptive_vs_sahi),
        f(r.mean_ratio_adaptive_vs_sahi)
    ));
    s.push_str(&format!(
        "stereo stage (band-limited) / bare full-frame SGBM ({} ms): {}\n",
        f(r.bare_sgbm_ms),
        f(r.stereo_ratio_vs_bare_sgbm)
    ));
    for f in &r.floors {
        s.push_str(&format!(
            "stage {} ({}): {:.1} ms / bare call alone {:.1} ms = {:.3} (medians of {})\n",
            f.stage, f.mode, f.stage_ms, f.bare_ms, f.ratio, f.samples
        ));
    }
    let t = &r.tracks;
    s.push_str(&format!(
        "tracks ({} objects, {} frames): median {:.3} ms/frame, p99 {:.3}, max {:.3}; CPU median {:.3}, max {:.3} ({} open tracks; budget 2 ms)\n",
        t.objects, t.frames, t.median_ms, t.p99_ms, t.max_ms, t.cpu_median_ms, t.cpu_max_ms, t.open_tracks
    ));
    if let Some(m) = &r.remap {
        s.push_str(&format!(
            "rectify (remap of an unrectified {}x{} pair, {} runs): median {:.2} ms/pair, max {:.2}; maps built once in {:.1} ms (budget 5 ms/pair)\n",
            m.width, m.height, m.runs, m.median_ms, m.max_ms, m.maps_ms
        ));
    }
    s
}

/// The sidecar measured from outside: a real `farsight serve` child on loopback.
#[derive(Debug, Clone, Serialize)]
pub struct SidecarBench {
    pub mode: String,
    pub calls: usize,
    /// Median gRPC `Detect` round trip (client side), ms.
    pub grpc_p50_ms: f64,
    /// Median in-process decode + pipeline time on the same requests, ms.
    pub inprocess_p50_ms: f64,
    /// `grpc_p50_ms / inprocess_p50_ms`.
    pub grpc_ratio: f64,
    /// Frames per second with one `DetectStream`, and with two at once.
    pub one_stream_fps: f64,
    pub two_streams_fps: f64,
    pub throughput_ratio: f64,
    /// Peak resident memory of the sidecar (VmHWM), MiB.
    pub peak_rss_mib: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error("bench: {0}")]
    Sidecar(String),
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    #[error(transparent)]
    Args(#[from] ArgsError),
    #[error("--kitti: {0}")]
    KittiDir(#[source] KittiError),
    #[error(transparent)]
    Kitti(#[from] KittiError),
    #[error(transparent)]
    Replay(#[from] ReplayError),
    #[error(transparent)]
    Tracked(#[from] TrackedError),
    #[error("current executable: {0}")]
    Exe(#[source] std::io::Error),
}

fn peak_rss_mib(pid: u32) -> f64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse::<f64>().ok()))
        })
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

struct Child(std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `exe serve` on ephemeral loopback ports, then measures round trips, stream throughput
/// and peak RSS on `requests` (each sent `calls / requests.len()` times), against the in-process
/// pipeline on the same requests.
pub fn sidecar(
    exe: &std::path::Path,
    pipeline: &Pipeline,
    requests: &[crate::proto::v1::DetectRequest],
    mode: Mode,
    calls: usize,
) -> Result<SidecarBench, BenchError> {
    use std::io::BufRead;
    let err = |e: &dyn std::fmt::Display| BenchError::Sidecar(e.to_string());
    if requests.is_empty() {
        return Err(BenchError::Sidecar("no frames".into()));
    }
    let db = std::env::temp_dir().join(format!("farsight-bench-{}.db", std::process::id()));
    let mut child = std::process::Command::new(exe)
        .args(["serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--db"])
        .arg(&db)
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .map_err(|e| err(&e))?;
    let stdout = child.stdout.take().ok_or_else(|| BenchError::Sidecar("no stdout".into()))?;
    let pid = child.id();
    let child = Child(child);
    let mut line = String::new();
    std::io::BufReader::new(stdout).read_line(&mut line).map_err(|e| err(&e))?;
    let addr = line
        .split_whitespace()
        .find_map(|w| w.strip_prefix("grpc="))
        .ok_or_else(|| BenchError::Sidecar(format!("sidecar did not start: {line:?}")))?
        .to_string();
    let reqs: Vec<_> = requests
        .iter()
        .cloned()
        .map(|mut r| {
            r.options.get_or_insert_with(Default::default).mode = mode.as_str().into();
            r
        })
        .collect();
    let n = calls.max(2);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| err(&e))?;
    use crate::proto::v1::perception_client::PerceptionClient;
    let connect = || async {
        crate::serve::client::perception(&format!("http://{addr}"), &Default::default())
            .await
            .map_err(|e| err(&e))
    };
    let mut c = rt.block_on(connect())?;
    // In process: decode + pipeline, the same work the sidecar does per request. Both sides
    // first see every request once (ONNX Runtime plans each new tile shape once), then each
    // request goes to both, one right after the other, so load on the machine falls on both
    // alike; the ratio is of the two medians.
    let warm = reqs.len();
    let (mut local, mut rtts) = (Vec::new(), Vec::new());
    for i in 0..warm + n {
        let req = &reqs[i % reqs.len()];
        let input = crate::serve::api::grpc::input_from_proto(req.clone()).map_err(|e| err(&e))?;
        let t = Instant::now();
        let frame = crate::serve::service::build_frame(&input, pipeline.config().limits.max_dim as u32).map_err(|e| err(&e))?;
        pipeline.run(&frame, mode)?;
        let l = t.elapsed().as_secs_f64() * 1000.0;
        let t = Instant::now();
        rt.block_on(c.detect(req.clone())).map_err(|e| err(&e))?;
        let g = t.elapsed().as_secs_f64() * 1000.0;
        if i >= warm {
            local.push(l);
            rtts.push(g);
        }
    }
    let (one, two) = rt.block_on(async {
        let stream = |c: PerceptionClient<tonic::transport::Channel>, items: Vec<crate::proto::v1::DetectRequest>| async move {
            let mut c = c;
            let mut s = c.detect_stream(tokio_stream::iter(items)).await.map_err(|e| err(&e))?.into_inner();
            let mut k = 0usize;
            while let Some(_r) = s.message().await.map_err(|e| err(&e))? {
                k += 1;
            }
            Ok::<usize, BenchError>(k)
        };
        let items: Vec<_> = (0..n).map(|i| reqs[i % reqs.len()].clone()).collect();
        let t = Instant::now();
        let k = stream(c.clone(), items.clone()).await?;
        let one = k as f64 / t.elapsed().as_secs_f64();
        let c2 = connect().await?;
        let t = Instant::now();
        let (a, b) = tokio::join!(stream(c.clone(), items.clone()), stream(c2, items));
        let two = (a? + b?) as f64 / t.elapsed().as_secs_f64();
        Ok::<_, BenchError>((one, two))
    })?;
    let rss = peak_rss_mib(pid);
    drop(child);
    let _ = std::fs::remove_file(&db);
    let (g, l) = (median(&mut rtts.clone()), median(&mut local));
    Ok(SidecarBench {
        mode: mode.as_str().into(),
        calls: n,
        grpc_p50_ms: g,
        inprocess_p50_ms: l,
        grpc_ratio: g / l,
        one_stream_fps: one,
        two_streams_fps: two,
        throughput_ratio: two / one,
        peak_rss_mib: rss,
    })
}

/// The sidecar figures as text.
pub fn sidecar_table(s: &SidecarBench) -> String {
    format!(
        "sidecar ({} mode, {} calls): gRPC p50 {:.1} ms / in-process p50 {:.1} ms = {:.3}\n\
         throughput: 1 stream {:.2} fps, 2 streams {:.2} fps, ratio {:.2}\n\
         sidecar peak RSS: {:.0} MiB\n",
        s.mode,
        s.calls,
        s.grpc_p50_ms,
        s.inprocess_p50_ms,
        s.grpc_ratio,
        s.one_stream_fps,
        s.two_streams_fps,
        s.throughput_ratio,
        s.peak_rss_mib
    )
}

// ---- the `farsight bench` command --------------------------------------------------------------

#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// A KITTI folder: object layout, raw drive or odometry sequence.
    #[arg(long)]
    pub kitti: PathBuf,
    /// Frame ids (default: 000107; "all" = every frame of the folder).
    #[arg(long, value_delimiter = ',', default_value = "000107")]
    pub frames: Vec<String>,
    /// Comma-separated modes.
    #[arg(long, default_value = "baseline,sahi,full-sr,static,dynamic,adaptive", value_delimiter = ',')]
    pub modes: Vec<String>,
    /// Also start a real `farsight serve` child and measure gRPC round trip ÷ in-process time,
    /// 1 vs 2 stream throughput and the sidecar's peak RSS (this many calls, dynamic mode).
    #[arg(long, default_value_t = 0)]
    pub sidecar_calls: usize,
    /// Runs per frame and mode.
    #[arg(long, default_value_t = 3)]
    pub repeat: usize,
    /// Write the report as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// A lower-resolution camera: images shrunk by S (area filter), calibration scaled; 0 < S <= 1.
    #[arg(long, value_name = "S", default_value = "1")]
    pub resample: crate::eval::resample::Resample,
}

/// `farsight bench`: the frames of `--kitti`, every mode over them ([`run`]), the table, and with
/// `--sidecar-calls` the sidecar's figures ([`sidecar`]).
pub fn command(cfg: &Config, a: &BenchArgs) -> Result<(), BenchError> {
    let modes = args::parse_modes(&a.modes)?;
    let dir = KittiSource::open(&a.kitti).map_err(BenchError::KittiDir)?.with_resample(a.resample);
    let ids = if a.frames.len() == 1 && a.frames[0] == "all" {
        dir.frame_ids()?
    } else {
        a.frames.clone()
    };
    let frames = ids
        .iter()
        .map(|id| dir.frame(id, cfg.limits.max_dim as u32))
        .collect::<Result<Vec<_>, _>>()?;
    if !a.resample.is_identity() {
        eprintln!("bench: frames resampled x{} (--resample)", a.resample);
    }
    let pipeline = Pipeline::new(cfg)?;
    let report = run(&pipeline, &cfg.learner, &frames, &modes, a.repeat)?;
    print!("{}", table(&report));
    // A sequence: the far pass placed by tracks against dynamic's.
    let tracked = if dir.layout() != "object" {
        let times: Vec<Option<f64>> = ids.iter().map(|id| dir.time_s(id)).collect();
        let c = tracked::compare(&pipeline, &frames, &times, a.repeat.max(1) + 1)?;
        print!("{}", tracked::table(&c));
        Some(c)
    } else {
        None
    };
    let sidecar = if a.sidecar_calls > 0 {
        let source = KittiSource::open(&a.kitti).map_err(BenchError::KittiDir)?.with_resample(a.resample);
        let mut reqs = Vec::new();
        for id in &ids {
            reqs.push(replay::request(&source, id, "bench", Default::default(), cfg.limits.max_dim as u32)?.0);
        }
        let exe = std::env::current_exe().map_err(BenchError::Exe)?;
        let s = self::sidecar(&exe, &pipeline, &reqs, Mode::Dynamic, a.sidecar_calls)?;
        print!("{}", sidecar_table(&s));
        Some(s)
    } else {
        None
    };
    if let Some(p) = &a.json {
        let v = serde_json::json!({"pipeline": report, "sidecar": sidecar, "tracked": tracked, "resample": a.resample});
        args::write_json(p, &v)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_track_bench_tracks_its_objects() {
        let b = track_bench(&TrackConfig::default(), TRACK_BENCH_OBJECTS, 30);
        assert_eq!((b.objects, b.frames), (50, 30));
        assert!(b.median_ms.is_finite() && b.max_ms >= b.median_ms, "{b:?}");
        // Every object has its track; clutter ends within max_missed_frames.
        assert!((45..=50 + 3 * 6).contains(&b.open_tracks), "{b:?}");
    }
}
