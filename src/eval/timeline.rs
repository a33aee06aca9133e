//! A run over a sequence, frame by frame: time stamp, latency, SR on or off, tiles and the
//! adaptive learner's state; and, for `replay --realtime`, how many answers came after the next
//! frame was due.
//!
//! Latency is the time from a frame being due to its answer under `--realtime`; otherwise the
//! time per frame the caller saw (`client_ms`). The last frame of a paced run is late when its
//! answer came more than one frame interval (the median of the due times' spacing) after it was due.

use serde::Serialize;

use crate::eval::bootstrap::percentile;
use crate::eval::record::FrameRecord;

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
}

/// How a paced (`--realtime`) run kept up.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Realtime {
    pub frames: usize,
    /// Median spacing of the frames' due times, milliseconds.
    pub interval_ms: f64,
    /// Frames answered after the next frame was due.
    pub late_frames: usize,
    pub late: Vec<String>,
}

fn latency_ms(f: &FrameRecord) -> f64 {
    f.paced.map_or(f.client_ms, |p| (p.answered_s - p.due_s) * 1000.0)
}

/// One entry per record, in order.
pub fn timeline(frames: &[FrameRecord]) -> Vec<TimelineEntry> {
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
        })
        .collect()
}

/// The late frames of a paced run; `None` unless every record was paced.
pub fn realtime(frames: &[FrameRecord]) -> Option<Realtime> {
    let paced: Vec<_> = frames.iter().map(|f| f.paced).collect::<Option<Vec<_>>>()?;
    if paced.is_empty() {
        return None;
    }
    let gaps: Vec<f64> = paced.windows(2).map(|w| w[1].due_s - w[0].due_s).collect();
    let interval = if gaps.is_empty() { f64::INFINITY } else { percentile(&gaps, 0.5) };
    let late: Vec<String> = frames
        .iter()
        .zip(&paced)
        .enumerate()
        .filter(|(i, (_, p))| {
            let next_due = paced.get(i + 1).map_or(p.due_s + interval, |n| n.due_s);
            p.answered_s > next_due
        })
        .map(|(_, (f, _))| f.frame_id.clone())
        .collect();
    Some(Realtime {
        frames: frames.len(),
        interval_ms: if gaps.is_empty() { 0.0 } else { interval * 1000.0 },
        late_frames: late.len(),
        late,
    })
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
            detections: vec![],
            tiles: vec![],
            timings: Default::default(),
            client_ms: 123.0,
            depth: None,
            t_s: Some(0.5),
            learner: learner.then(|| LearnerSample {
                phase: "init".into(),
                threshold: 0.55,
                activation_ratio: 0.25,
            }),
            paced,
            decision: None,
            far_yield: None,
        }
    }

    #[test]
    fn late_means_answered_after_the_next_frame_was_due() {
        let p = |due_s, answered_s| Some(Paced { due_s, answered_s });
        let frames = [
            rec("a", p(0.0, 0.05), true),
            rec("b", p(0.1, 0.25), true),  // after c was due (0.2)
            rec("c", p(0.2, 0.26), true),  // before d was due (0.3)
            rec("d", p(0.3, 0.45), false), // last: after 0.3 + one interval
        ];
        let r = realtime(&frames).unwrap();
        assert_eq!(
            (r.frames, r.late_frames, r.late.clone()),
            (4, 2, vec!["b".to_string(), "d".to_string()])
        );
        assert!((r.interval_ms - 100.0).abs() < 1e-9);
        let t = timeline(&frames);
        assert!((t[1].latency_ms - 150.0).abs() < 1e-9);
        assert_eq!(
            (t[0].phase.as_deref(), t[0].threshold, t[0].activation_ratio),
            (Some("init"), Some(0.55), Some(0.25))
        );
        assert_eq!((t[3].phase.as_deref(), t[3].t_s), (None, Some(0.5)));
        // Not paced: no summary, and latency is the caller's time per frame.
        let frames = [rec("a", None, false)];
        assert!(realtime(&frames).is_none());
        assert_eq!(timeline(&frames)[0].latency_ms, 123.0);
    }
}
