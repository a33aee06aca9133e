//! A run over a sequence, frame by frame: time stamp, latency, SR on or off, tiles, the adaptive
//! learner's state and (where the answers carry them) tracked objects; and the per-stage latency
//! figures of a run's frames.
//!
//! Latency is the time from a frame being due to its answer under `--realtime` (the streaming
//! run, module `streaming`); otherwise the time per frame the caller saw (`client_ms`).

use serde::Serialize;

use crate::eval::bootstrap::percentile;
use crate::eval::record::FrameRecord;
use crate::pipeline::StageTimings;

/// One frame of the timeline.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TimelineEntry {
    pub frame: String,
    /// Time stamp in the sequence (`times.txt`), seconds.
    pub t_s: Option<f64>,
    pub latency_ms: f64,
    /// SR ran (at least one tile).
    pub sr_on: bool,
    pub tiles: usize,
    /// The learner's phase, threshold and activation ratio (mode `adaptive` only).
    pub phase: Option<String>,
    pub threshold: Option<f64>,
    pub activation_ratio: Option<f64>,
    /// Answered without processing (`arrived_stale`, `queue_wait`).
    pub skipped: Option<String>,
    /// Tracked objects in the frame's answer (distinct track ids), on a run whose answers carry
    /// tracks (0 for a processed frame without any then); `None` otherwise and for skipped frames.
    pub tracks: Option<usize>,
}

fn latency_ms(f: &FrameRecord) -> f64 {
    f.paced.map_or(f.client_ms, |p| (p.answered_s - p.due_s) * 1000.0)
}

/// One entry per record, in order.
pub fn timeline(frames: &[FrameRecord]) -> Vec<TimelineEntry> {
    let tracked = frames.iter().any(|f| f.tracks.is_some());
    frames
        .iter()
        .map(|f| TimelineEntry {
            frame: f.frame_id.clone(),
            t_s: f.t_s,
            latency_ms: latency_ms(f),
            sr_on: f.sr_on(),
            tiles: f.tiles.len(),
            phase: f.learner.as_ref().map(|l| l.phase.clone()),
            threshold: f.learner.as_ref().map(|l| l.threshold),
            activation_ratio: f.learner.as_ref().map(|l| l.activation_ratio),
            skipped: f.skipped.clone(),
            tracks: f.tracks.or((tracked && f.skipped.is_none()).then_some(0)),
        })
        .collect()
}

/// Mean, median and 95th percentile of one stage, milliseconds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Latency {
    pub stage: String,
    pub mean: f64,
    pub p50: f64,
    pub p95: f64,
}

/// [`Latency`] of `values` (NaN when empty).
pub fn latency(stage: &str, values: &[f64]) -> Latency {
    let mean = if values.is_empty() {
        f64::NAN
    } else {
        values.iter().sum::<f64>() / values.len() as f64
    };
    Latency {
        stage: stage.into(),
        mean,
        p50: percentile(values, 0.5),
        p95: percentile(values, 0.95),
    }
}

/// Reads one stage's time from the pipeline's timings.
pub type StageTime = fn(&StageTimings) -> f64;

/// The stages reported, with how to read each.
pub const STAGES: [(&str, StageTime); 7] = [
    ("stereo", |t| t.stereo),
    ("tiling", |t| t.tiling),
    ("sr", |t| t.sr),
    ("near", |t| t.near),
    ("far", |t| t.far),
    ("fusion", |t| t.fusion),
    ("total", |t| t.total),
];

/// Every stage's [`Latency`] over `frames`.
pub fn stage_latencies(frames: &[&FrameRecord]) -> Vec<Latency> {
    STAGES
        .iter()
        .map(|(name, get)| latency(name, &frames.iter().map(|f| get(&f.timings)).collect::<Vec<_>>()))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::record::{LearnerSample, Paced};

    fn rec(id: &str, paced: Option<Paced>, learner: bool) -> FrameRecord {
        FrameRecord {
            frame_id: id.into(),
            width: 10,
            height: 10,
            stereo: true,
            client_ms: 123.0,
            t_s: Some(0.5),
            learner: learner.then(|| LearnerSample {
                phase: "init".into(),
                threshold: 0.55,
                activation_ratio: 0.25,
            }),
            paced,
            ..Default::default()
        }
    }

    #[test]
    fn latency_runs_from_due_to_answer_when_paced() {
        let p = |due_s, answered_s| Some(Paced { due_s, answered_s });
        let mut skipped = rec("c", p(0.2, 0.26), true);
        skipped.skipped = Some("queue_wait".into());
        let frames = [
            rec("a", p(0.0, 0.05), true),
            rec("b", p(0.1, 0.25), true),
            skipped,
            rec("d", p(0.3, 0.45), false),
        ];
        let t = timeline(&frames);
        assert!((t[1].latency_ms - 150.0).abs() < 1e-9);
        assert_eq!(
            (t[0].phase.as_deref(), t[0].threshold, t[0].activation_ratio),
            (Some("init"), Some(0.55), Some(0.25))
        );
        assert_eq!((t[2].skipped.as_deref(), t[2].tracks), (Some("queue_wait"), None));
        assert_eq!((t[3].phase.as_deref(), t[3].t_s), (None, Some(0.5)));
        // Not paced: latency is the caller's time per frame.
        assert_eq!(timeline(&[rec("a", None, false)])[0].latency_ms, 123.0);
        let l = latency("x", &[1.0, 2.0, 3.0]);
        assert_eq!((l.mean, l.p50), (2.0, 2.0));
        assert!(latency("x", &[]).mean.is_nan());
    }

    #[test]
    fn tracked_objects_come_from_the_answers_track_ids() {
        use crate::eval::record::tracked_objects;
        use crate::frame::{BBox, Branch, Detection, TrackState};
        let det = |id: Option<u64>| Detection {
            bbox: BBox::new(0.0, 0.0, 10.0, 10.0),
            score: 0.9,
            class_id: 2,
            class_name: "car".into(),
            distance_m: None,
            branch: Branch::Near,
            track: id.map(|id| TrackState {
                id,
                age: 1,
                hits: 1,
                distance_m: None,
                closing_speed_mps: None,
                time_to_contact_s: None,
                velocity_px_s: None,
            }),
        };
        // Distinct ids; a detection without a track (max_tracks taken) is not one.
        assert_eq!(tracked_objects(&[det(Some(3)), det(Some(7)), det(None), det(Some(3))]), Some(2));
        assert_eq!(tracked_objects(&[det(None)]), None);
        assert_eq!(tracked_objects(&[]), None);
        // On a tracked run a processed frame without tracked objects counts 0; a skipped one none.
        let mut a = rec("a", None, false);
        a.tracks = Some(2);
        let b = rec("b", None, false);
        let mut c = rec("c", None, false);
        c.skipped = Some("arrived_stale".into());
        let t = timeline(&[a, b, c]);
        assert_eq!(t.iter().map(|e| e.tracks).collect::<Vec<_>>(), [Some(2), Some(0), None]);
        // An untracked run has none.
        assert!(timeline(&[rec("a", None, false)])[0].tracks.is_none());
    }
}
