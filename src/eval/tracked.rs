//! The far pass placed by tracks against `dynamic`'s own, on a sequence (issue 21, item 2).
//!
//! Both run on every frame, interleaved (frame by frame, `dynamic` then the tracked pass), so
//! load on the machine falls on both alike: `dynamic` as [`Pipeline::run`] does it, the tracked
//! pass as [`Pipeline::run_tracked`] (what a stream runs with `pipeline.track_crops`) with a
//! tracker over the frames, as a stream keeps it. The reference is `dynamic`'s far-branch detections (after
//! fusion) on every frame; one is kept when the tracked run has a far-branch detection of IoU ≥
//! [`KEPT_IOU`] with it in the same frame or one frame before or after. Beside the kept share: the
//! far pass's time (`StageTimings::far`: crops, magnification, far-detector calls) and its
//! magnified crop pixels, tracked ÷ dynamic.

use opencv::core::MatTraitConst;
use serde::Serialize;

use crate::eval::bootstrap::percentile;
use crate::frame::{BBox, Branch, Frame};
use crate::pipeline::{FrameResult, Mode, Pipeline, PipelineError, StreamContext};
use crate::stages::track::{FrameGeometry, TrackError, Tracker};

/// Least IoU of a tracked-run box with a reference box for it to be kept.
pub const KEPT_IOU: f32 = 0.5;

#[derive(Debug, thiserror::Error)]
pub enum TrackedError {
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    #[error(transparent)]
    Track(#[from] TrackError),
    #[error("{0}")]
    Input(String),
}

/// The tracked far pass against `dynamic`'s on one sequence.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TrackedComparison {
    pub frames: usize,
    /// Timed passes over the frames (after the first, a warm-up, when there are several).
    pub passes: usize,
    /// `pipeline.sweep_frames` of the tracked run.
    pub sweep_frames: u32,
    /// `dynamic`'s far-branch detections over the frames (the reference).
    pub reference: usize,
    /// Of them, those the tracked run has (IoU ≥ 0.5, far branch) in the same frame, and within
    /// one frame (the frame before, the same or the next).
    pub kept_same_frame: usize,
    pub kept_within_one_frame: usize,
    /// `kept_within_one_frame / reference` (1 when there is no reference).
    pub kept_share: f64,
    /// The same, matched against the tracked run's detections of either branch.
    pub kept_share_any_branch: f64,
    /// Far-branch detections of the tracked run.
    pub tracked_far_detections: usize,
    /// Median far-pass time per frame, ms, and tracked ÷ dynamic.
    pub dynamic_far_ms: f64,
    pub tracked_far_ms: f64,
    pub far_time_ratio: f64,
    /// Mean far-pass time per frame, tracked ÷ dynamic.
    pub far_time_ratio_means: f64,
    /// Mean magnified crop pixels per frame fed to the far detector, and tracked ÷ dynamic.
    pub dynamic_far_px: f64,
    pub tracked_far_px: f64,
    pub far_px_ratio: f64,
    /// Mean crops per frame.
    pub dynamic_crops: f64,
    pub tracked_crops: f64,
}

/// Magnified crop pixels a frame fed to the far detector.
pub fn far_pixels(r: &FrameResult) -> i64 {
    r.tiles.iter().map(|t| t.area() * i64::from(t.scale.max(1)).pow(2)).sum()
}

fn far_boxes(r: &FrameResult, far_only: bool) -> Vec<BBox> {
    r.detections
        .iter()
        .filter(|d| !far_only || d.branch == Branch::Far)
        .map(|d| d.bbox)
        .collect()
}

/// How many of `reference`'s boxes (per frame) `candidates` has within `window` frames at IoU ≥
/// [`KEPT_IOU`].
pub fn kept(reference: &[Vec<BBox>], candidates: &[Vec<BBox>], window: usize) -> usize {
    reference
        .iter()
        .enumerate()
        .map(|(t, boxes)| {
            let near = t.saturating_sub(window)..(t + window + 1).min(candidates.len());
            boxes
                .iter()
                .filter(|b| near.clone().any(|u| candidates[u].iter().any(|c| c.iou(b) >= KEPT_IOU)))
                .count()
        })
        .sum()
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// Runs `dynamic` and the tracked far pass over `frames` (a sequence, in order; `times` their
/// time stamps in seconds, `None` = one `track.frame_rate_hz` interval after the previous)
/// `passes` times, each pass with a fresh tracker. The first pass warms up when there are
/// several (ONNX Runtime plans each new input shape once); kept shares come from the last.
pub fn compare(pipeline: &Pipeline, frames: &[Frame], times: &[Option<f64>], passes: usize) -> Result<TrackedComparison, TrackedError> {
    let cfg = pipeline.config();
    if times.len() != frames.len() {
        return Err(TrackedError::Input(format!(
            "{} frames but {} time stamps",
            frames.len(),
            times.len()
        )));
    }
    let passes = passes.max(1);
    let (mut dyn_ms, mut trk_ms, mut dyn_px, mut trk_px, mut dyn_crops, mut trk_crops) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut reference, mut far_found, mut any_found) = (Vec::new(), Vec::new(), Vec::new());
    for pass in 0..passes {
        let timed = passes == 1 || pass > 0;
        let mut tracker = Tracker::new(&cfg.track);
        reference.clear();
        far_found.clear();
        any_found.clear();
        for (frame, &time_s) in frames.iter().zip(times) {
            let d = pipeline.run(frame, Mode::Dynamic)?;
            let left = frame.left();
            let (w, h) = (left.cols(), left.rows());
            let predicted = tracker.expect(time_s, w, h);
            let stream = StreamContext {
                predicted: &predicted,
                frame_index: tracker.frames(),
                budget: None,
            };
            let mut t = pipeline.run_tracked(frame, stream, None)?;
            let geometry = FrameGeometry {
                width: w,
                height: h,
                focal_baseline: frame.calibration.focal_baseline(),
            };
            // As a stream does: a tracked object's low-score candidates keep its track.
            let candidates = std::mem::take(&mut t.candidates);
            let (_, kept_candidates) = tracker.update_with(&mut t.detections, candidates, time_s, geometry)?;
            t.detections.extend(kept_candidates);
            if timed {
                dyn_ms.push(d.timings.far);
                trk_ms.push(t.timings.far);
                dyn_px.push(far_pixels(&d) as f64);
                trk_px.push(far_pixels(&t) as f64);
                dyn_crops.push(d.tiles.len() as f64);
                trk_crops.push(t.tiles.len() as f64);
            }
            reference.push(far_boxes(&d, true));
            far_found.push(far_boxes(&t, true));
            any_found.push(far_boxes(&t, false));
        }
    }
    let n_ref: usize = reference.iter().map(Vec::len).sum();
    let share = |k: usize| if n_ref == 0 { 1.0 } else { k as f64 / n_ref as f64 };
    let within = kept(&reference, &far_found, 1);
    let (dm, tm) = (percentile(&dyn_ms, 0.5), percentile(&trk_ms, 0.5));
    let (dp, tp) = (mean(&dyn_px), mean(&trk_px));
    Ok(TrackedComparison {
        frames: frames.len(),
        passes: if passes == 1 { 1 } else { passes - 1 },
        sweep_frames: cfg.pipeline.sweep_frames,
        reference: n_ref,
        kept_same_frame: kept(&reference, &far_found, 0),
        kept_within_one_frame: within,
        kept_share: share(within),
        kept_share_any_branch: share(kept(&reference, &any_found, 1)),
        tracked_far_detections: far_found.iter().map(Vec::len).sum(),
        dynamic_far_ms: dm,
        tracked_far_ms: tm,
        far_time_ratio: tm / dm,
        far_time_ratio_means: mean(&trk_ms) / mean(&dyn_ms),
        dynamic_far_px: dp,
        tracked_far_px: tp,
        far_px_ratio: tp / dp,
        dynamic_crops: mean(&dyn_crops),
        tracked_crops: mean(&trk_crops),
    })
}

/// The comparison as the lines `farsight bench` prints.
pub fn table(c: &TrackedComparison) -> String {
    format!(
        "tracked far pass vs dynamic ({} frames, {} timed passes, sweep over {} frames): kept {:.1} % of dynamic's {} far detections \
         (IoU >= 0.5, within one frame; {} in the same frame; {:.1} % against either branch)\n\
         far-pass time tracked / dynamic: {:.3} (medians {:.1} / {:.1} ms), {:.3} (means); \
         far pixels tracked / dynamic: {:.3} ({:.0} / {:.0} magnified px per frame, crops {:.1} / {:.1})\n",
        c.frames,
        c.passes,
        c.sweep_frames,
        c.kept_share * 100.0,
        c.reference,
        c.kept_same_frame,
        c.kept_share_any_branch * 100.0,
        c.far_time_ratio,
        c.tracked_far_ms,
        c.dynamic_far_ms,
        c.far_time_ratio_means,
        c.far_px_ratio,
        c.tracked_far_px,
        c.dynamic_far_px,
        c.tracked_crops,
        c.dynamic_crops,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn b(x: f32) -> BBox {
        BBox::new(x, 100.0, x + 20.0, 110.0)
    }

    #[test]
    fn kept_counts_matches_within_the_window() {
        let reference = vec![vec![b(0.0), b(100.0)], vec![b(200.0)], vec![b(300.0)]];
        // b(0) found in frame 0; b(100) nowhere; b(200) one frame late; b(300) two frames early.
        let found = vec![vec![b(1.0), b(300.0)], vec![], vec![b(202.0)]];
        assert_eq!(kept(&reference, &found, 0), 1);
        assert_eq!(kept(&reference, &found, 1), 2);
        assert_eq!(kept(&reference, &found, 2), 3);
        // A box shifted by more than half its width is not the same.
        assert_eq!(kept(&[vec![b(0.0)]], &[vec![b(8.0)]], 0), 0);
        assert_eq!(kept(&[], &[], 1), 0);
    }
}
