//! Streaming evaluation of a paced run (`replay --realtime`), after Li, Wang & Ramanan, "Towards
//! Streaming Perception" (ECCV 2020): each frame is judged by the answer the client had when the
//! frame was due — the latest answer that had come by then, whatever frame it was for — not by
//! its own answer whenever that came.
//!
//! - **Late frames**: those without an answer of their own before the next frame was due —
//!   answered after it, or answered as skipped (`server.max_frame_age_ms`: no detections).
//! - **Latency**: from a frame being due (sent, stamped as captured) to its answer, over the
//!   frames the sidecar processed; **per-stage times**: the sidecar's own timings of those frames.
//! - **Agreement** (no labels needed): the share of the offline run's detections that the
//!   streaming answers at the frames' due times contain (same class group, IoU ≥ 0.5, one to one).
//!   Beside it the same share for the offline answers one frame late: what a stream that is never
//!   late still gets under this protocol, since at a frame's due time the latest answer is at best
//!   the previous frame's (the scene moves in between).
//! - **Recall by range** (labelled frames): of the streaming answers at the due times, beside the
//!   offline run's.
//!
//! Skipped answers carry no detections and replace nothing: the client keeps its latest real one.
//!
//! **With forecasts** (Li et al.'s forecasting, done by the client): the latest answer at a due
//! time may also be a skipped frame's forecast answer (`DetectResponse.forecast`), and every
//! tracked box of it is carried forward to the due time by its track's velocity
//! (`box + velocity · (due − the answered frame's due)`), as a client that knows the time of its
//! query does. Agreement is given both ways.

use std::collections::{BTreeMap, HashMap};

use serde::Serialize;

use crate::eval::bootstrap::percentile;
use crate::eval::kitti::KittiLabel;
use crate::eval::matching::{detection_group, match_frame, Counts, MatchConfig};
use crate::eval::record::{FrameRecord, Paced};
use crate::eval::timeline::{stage_latencies, Latency};
use crate::frame::{Detection, BIN_NAMES};
use crate::pipeline::StageTimings;

/// IoU at which a streaming detection contains an offline one.
pub const AGREEMENT_IOU: f32 = 0.5;

/// How a paced run kept up, and what its answers were worth when they were needed.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Realtime {
    pub frames: usize,
    /// Median spacing of the frames' due times, milliseconds.
    pub interval_ms: f64,
    /// Frames without an answer of their own before the next frame was due (answered after it,
    /// or skipped); the last frame's next due time is one interval after it.
    pub late_frames: usize,
    pub late: Vec<String>,
    /// `late_frames / frames`.
    pub late_share: f64,
    /// Frames the sidecar processed (not skipped), and their share.
    pub processed: usize,
    pub processed_share: f64,
    /// Skipped frames answered with their tracks' forecast.
    pub forecast_frames: usize,
    /// Frames the sidecar answered as skipped, by reason (`arrived_stale`, `queue_wait`).
    pub skipped: BTreeMap<String, usize>,
    /// From due to answer over the processed (not skipped) frames, milliseconds.
    pub latency_ms: LatencySummary,
    /// The sidecar's stage timings (stereo … total) of the processed frames.
    pub stages_ms: Vec<Latency>,
    /// Against the offline run of the same frames (`None` without one).
    pub agreement: Option<Agreement>,
    /// Labelled frames only: recall of the streaming answers beside the offline run's, per
    /// distance bin and over all ranges.
    pub recall: Vec<RangeRecall>,
    pub per_frame: Vec<StreamFrame>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LatencySummary {
    pub frames: usize,
    pub p50: f64,
    pub p95: f64,
    pub max: f64,
}

/// The offline run's detections found again in the streaming answers.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Agreement {
    pub iou: f32,
    pub offline_detections: usize,
    pub contained: usize,
    pub share: Option<f64>,
    /// With forecasts (see the module docs): contained detections and their share.
    pub contained_with_forecasts: usize,
    pub share_with_forecasts: Option<f64>,
    /// Each frame judged by its own answer, whenever it came (a skipped frame by nothing, or its
    /// forecast): what the real-time budget and skipping cost, apart from the answers' lateness.
    pub contained_own: usize,
    pub share_own: Option<f64>,
    /// The same share for the offline answers one frame late (the previous frame's answer at
    /// every due time; nothing at the first): the protocol's own floor for a stream that is never late.
    pub one_frame_late_share: Option<f64>,
}

/// Recall in one range: the offline run's and the streaming answers'.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RangeRecall {
    pub range: String,
    pub gt: usize,
    pub offline_tp: usize,
    pub streaming_tp: usize,
    pub offline: Option<f64>,
    pub streaming: Option<f64>,
}

/// One frame of a paced run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StreamFrame {
    pub frame: String,
    /// When it was due and when its answer came, ms after the first frame was due.
    pub due_ms: f64,
    pub answered_ms: f64,
    pub latency_ms: f64,
    pub skipped: Option<String>,
    pub late: bool,
    /// The frame whose answer was the latest at this frame's due time (`None`: no answer yet),
    /// and how many frames before this one it is (1: the previous frame's).
    pub answer_of: Option<String>,
    pub lag_frames: Option<usize>,
    /// Offline detections of this frame, and how many of them the streaming answer contains.
    pub offline_detections: Option<usize>,
    pub contained: Option<usize>,
    /// The sidecar's stage timings (processed frames).
    pub timings: Option<StageTimings>,
}

/// How many of `offline` the answer `streamed` contains: one to one, highest offline score
/// first, each taking the unmatched streaming box of its class group with the highest IoU ≥ `iou`.
pub fn contained(offline: &[Detection], streamed: &[Detection], iou: f32) -> usize {
    let group = |d: &Detection| detection_group(&d.class_name).map_or_else(|| d.class_name.clone(), |g| g.as_str().to_string());
    let mut order: Vec<&Detection> = offline.iter().collect();
    order.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut used = vec![false; streamed.len()];
    let mut n = 0;
    for o in order {
        let g = group(o);
        let best = streamed
            .iter()
            .enumerate()
            .filter(|(j, s)| !used[*j] && group(s) == g)
            .map(|(j, s)| (j, o.bbox.iou(&s.bbox)))
            .filter(|(_, v)| *v >= iou)
            .max_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((j, _)) = best {
            used[j] = true;
            n += 1;
        }
    }
    n
}

/// `d` carried `dt_s` seconds forward by its track's box velocity (unchanged without one).
pub fn forecast_to(d: &Detection, dt_s: f64) -> Detection {
    let Some(v) = d
        .track
        .as_ref()
        .and_then(|t| t.velocity_px_s)
        .filter(|_| dt_s.is_finite() && dt_s > 0.0)
    else {
        return d.clone();
    };
    let dt = dt_s as f32;
    let b = d.bbox;
    let (cx, cy) = ((b.x1 + b.x2) / 2.0 + v[0] * dt, (b.y1 + b.y2) / 2.0 + v[1] * dt);
    let (w, h) = ((b.width() + v[2] * dt).max(1.0), (b.height() + v[3] * dt).max(1.0));
    Detection {
        bbox: crate::frame::BBox::new(cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0),
        ..d.clone()
    }
}

/// The streaming evaluation of `paced` (every record paced, in order; else `None`) against
/// `offline` (the same frames run offline) and the labels of labelled frames.
pub fn evaluate(
    paced: &[FrameRecord],
    offline: Option<&[FrameRecord]>,
    labels: &BTreeMap<String, Vec<KittiLabel>>,
    cfg: &MatchConfig,
) -> Option<Realtime> {
    let times: Vec<Paced> = paced.iter().map(|f| f.paced).collect::<Option<Vec<_>>>()?;
    if times.is_empty() {
        return None;
    }
    let gaps: Vec<f64> = times.windows(2).map(|w| w[1].due_s - w[0].due_s).collect();
    let interval = if gaps.is_empty() { f64::INFINITY } else { percentile(&gaps, 0.5) };
    let offline: HashMap<&str, &FrameRecord> = offline.unwrap_or_default().iter().map(|f| (f.frame_id.as_str(), f)).collect();
    let has_offline = !offline.is_empty();
    // The latest processed answer at each due time (answers come in order), and the latest
    // answer with forecasts.
    let mut latest: Option<usize> = None;
    let mut latest_any: Option<usize> = None;
    let mut total_contained_fc = 0usize;
    let mut total_contained_own = 0usize;
    let mut next = 0;
    let mut per_frame = Vec::with_capacity(paced.len());
    let mut skipped: BTreeMap<String, usize> = BTreeMap::new();
    let (mut total_offline, mut total_contained) = (0usize, 0usize);
    let (mut offline_counts, mut streaming_counts) = (Counts::default(), Counts::default());
    for (i, (f, p)) in paced.iter().zip(&times).enumerate() {
        while next < paced.len() && times[next].answered_s <= p.due_s {
            if paced[next].skipped.is_none() {
                latest = Some(next);
            }
            if paced[next].skipped.is_none() || paced[next].forecast {
                latest_any = Some(next);
            }
            next += 1;
        }
        let next_due = times.get(i + 1).map_or(p.due_s + interval, |n| n.due_s);
        let late = f.skipped.is_some() || p.answered_s > next_due;
        if let Some(r) = &f.skipped {
            *skipped.entry(r.clone()).or_default() += 1;
        }
        let answer: &[Detection] = latest.map_or(&[], |j| &paced[j].detections);
        let forecast: Vec<Detection> = latest_any.map_or_else(Vec::new, |j| {
            let dt = p.due_s - times[j].due_s;
            paced[j].detections.iter().map(|d| forecast_to(d, dt)).collect()
        });
        let off = offline.get(f.frame_id.as_str());
        let c = off.map(|o| contained(&o.detections, answer, AGREEMENT_IOU));
        if let (Some(o), Some(c)) = (off, c) {
            total_offline += o.detections.len();
            total_contained += c;
            total_contained_fc += contained(&o.detections, &forecast, AGREEMENT_IOU);
            total_contained_own += contained(&o.detections, &f.detections, AGREEMENT_IOU);
        }
        if let Some(l) = labels.get(&f.frame_id) {
            streaming_counts.add(&match_frame(answer, l, cfg));
            if let Some(o) = off {
                offline_counts.add(&match_frame(&o.detections, l, cfg));
            }
        }
        per_frame.push(StreamFrame {
            frame: f.frame_id.clone(),
            due_ms: p.due_s * 1000.0,
            answered_ms: p.answered_s * 1000.0,
            latency_ms: (p.answered_s - p.due_s) * 1000.0,
            skipped: f.skipped.clone(),
            late,
            answer_of: latest.map(|j| paced[j].frame_id.clone()),
            lag_frames: latest.map(|j| i - j),
            offline_detections: off.map(|o| o.detections.len()),
            contained: c,
            timings: f.skipped.is_none().then(|| f.timings.clone()),
        });
    }
    let served: Vec<&FrameRecord> = paced.iter().filter(|f| f.skipped.is_none()).collect();
    let lat: Vec<f64> = per_frame.iter().filter(|f| f.skipped.is_none()).map(|f| f.latency_ms).collect();
    let late: Vec<String> = per_frame.iter().filter(|f| f.late).map(|f| f.frame.clone()).collect();
    let agreement = has_offline.then(|| {
        // The floor: each frame judged by the offline answer of the frame before it.
        let (mut n, mut c) = (0usize, 0usize);
        for (i, f) in paced.iter().enumerate() {
            let Some(o) = offline.get(f.frame_id.as_str()) else { continue };
            n += o.detections.len();
            if let Some(prev) = i.checked_sub(1).and_then(|k| offline.get(paced[k].frame_id.as_str())) {
                c += contained(&o.detections, &prev.detections, AGREEMENT_IOU);
            }
        }
        Agreement {
            iou: AGREEMENT_IOU,
            offline_detections: total_offline,
            contained: total_contained,
            share: (total_offline > 0).then(|| total_contained as f64 / total_offline as f64),
            contained_with_forecasts: total_contained_fc,
            share_with_forecasts: (total_offline > 0).then(|| total_contained_fc as f64 / total_offline as f64),
            contained_own: total_contained_own,
            share_own: (total_offline > 0).then(|| total_contained_own as f64 / total_offline as f64),
            one_frame_late_share: (n > 0).then(|| c as f64 / n as f64),
        }
    });
    let recall = if labels.is_empty() || streaming_counts.frames == 0 {
        Vec::new()
    } else {
        let share = |tp: usize, gt: usize| (gt > 0).then(|| tp as f64 / gt as f64);
        let mut rows: Vec<RangeRecall> = BIN_NAMES
            .iter()
            .enumerate()
            .map(|(b, name)| RangeRecall {
                range: name.to_string(),
                gt: streaming_counts.gt[b],
                offline_tp: offline_counts.tp[b],
                streaming_tp: streaming_counts.tp[b],
                offline: share(offline_counts.tp[b], streaming_counts.gt[b]).filter(|_| has_offline),
                streaming: share(streaming_counts.tp[b], streaming_counts.gt[b]),
            })
            .collect();
        let (gt, otp, stp): (usize, usize, usize) = (
            streaming_counts.gt.iter().sum(),
            offline_counts.tp.iter().sum(),
            streaming_counts.tp.iter().sum(),
        );
        rows.push(RangeRecall {
            range: "all".into(),
            gt,
            offline_tp: otp,
            streaming_tp: stp,
            offline: share(otp, gt).filter(|_| has_offline),
            streaming: share(stp, gt),
        });
        rows
    };
    Some(Realtime {
        frames: paced.len(),
        interval_ms: if gaps.is_empty() { 0.0 } else { interval * 1000.0 },
        late_frames: late.len(),
        late_share: late.len() as f64 / paced.len() as f64,
        processed: served.len(),
        processed_share: served.len() as f64 / paced.len() as f64,
        forecast_frames: paced.iter().filter(|f| f.forecast).count(),
        late,
        skipped,
        latency_ms: LatencySummary {
            frames: lat.len(),
            p50: percentile(&lat, 0.5),
            p95: percentile(&lat, 0.95),
            max: lat.iter().copied().fold(f64::NAN, f64::max),
        },
        stages_ms: stage_latencies(&served),
        agreement,
        recall,
        per_frame,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{BBox, Branch};

    fn car(x: f32, score: f32) -> Detection {
        Detection {
            bbox: BBox::new(x, 100.0, x + 20.0, 120.0),
            score,
            class_id: 2,
            class_name: "car".into(),
            distance_m: Some(40.0),
            branch: Branch::Near,
            track: None,
        }
    }

    fn rec(id: &str, dets: Vec<Detection>, paced: Option<(f64, f64)>, skipped: Option<&str>) -> FrameRecord {
        FrameRecord {
            frame_id: id.into(),
            width: 640,
            height: 200,
            stereo: true,
            detections: dets,
            timings: StageTimings {
                stereo: 10.0,
                total: 50.0,
                ..Default::default()
            },
            paced: paced.map(|(due_s, answered_s)| Paced { due_s, answered_s }),
            skipped: skipped.map(str::to_string),
            ..Default::default()
        }
    }

    #[test]
    fn containment_is_one_to_one_within_a_class_group() {
        let person = Detection {
            class_name: "person".into(),
            ..car(0.0, 0.9)
        };
        // Two offline cars, one streaming car between them: only one is contained.
        assert_eq!(contained(&[car(0.0, 0.9), car(2.0, 0.8)], &[car(1.0, 0.5)], 0.5), 1);
        // A person box on the car is not the car; a truck is (one vehicle group).
        assert_eq!(contained(&[car(0.0, 0.9)], &[person], 0.5), 0);
        let truck = Detection {
            class_name: "truck".into(),
            ..car(0.0, 0.4)
        };
        assert_eq!(contained(&[car(0.0, 0.9)], &[truck], 0.5), 1);
        // IoU 1/3 (shifted by 10 of 20 px) is not enough.
        assert_eq!(contained(&[car(0.0, 0.9)], &[car(10.0, 0.9)], 0.5), 0);
    }

    #[test]
    fn each_frame_is_judged_by_the_latest_answer_at_its_due_time() {
        // Offline: the car moves 5 px a frame. Streamed: a answered in time, b late (after c was
        // due), c skipped, d in time; the last one late by more than an interval.
        let offline: Vec<FrameRecord> = ["a", "b", "c", "d", "e"]
            .iter()
            .enumerate()
            .map(|(i, id)| rec(id, vec![car(5.0 * i as f32, 0.9)], None, None))
            .collect();
        let streamed = vec![
            rec("a", vec![car(0.0, 0.9)], Some((0.0, 0.05)), None),
            rec("b", vec![car(5.0, 0.9)], Some((0.1, 0.25)), None),
            rec("c", vec![], Some((0.2, 0.26)), Some("queue_wait")),
            rec("d", vec![car(15.0, 0.9)], Some((0.3, 0.35)), None),
            rec("e", vec![car(20.0, 0.9)], Some((0.4, 0.55)), None),
        ];
        let r = evaluate(&streamed, Some(&offline), &BTreeMap::new(), &MatchConfig::default()).unwrap();
        assert_eq!((r.frames, r.late.clone()), (5, vec!["b".to_string(), "c".into(), "e".into()]));
        assert!((r.late_share - 0.6).abs() < 1e-12 && (r.interval_ms - 100.0).abs() < 1e-9);
        assert_eq!(r.skipped.get("queue_wait"), Some(&1));
        let of: Vec<(Option<&str>, Option<usize>)> = r.per_frame.iter().map(|f| (f.answer_of.as_deref(), f.lag_frames)).collect();
        // At 0.0 nothing; at 0.1 a's answer; at 0.2 still a's (b came at 0.25); at 0.3 b's (c was
        // skipped: no answer); at 0.4 d's.
        assert_eq!(
            of,
            [
                (None, None),
                (Some("a"), Some(1)),
                (Some("a"), Some(2)),
                (Some("b"), Some(2)),
                (Some("d"), Some(1))
            ]
        );
        // Contained: b by a's car (5 px of 20: IoU 0.6), c not (a's car 10 px away), d not
        // (b's car 10 px away), e by d's: 2 of 5. One frame late offline: b, c, d, e: 4 of 5.
        let a = r.agreement.unwrap();
        assert_eq!((a.offline_detections, a.contained), (5, 2));
        assert_eq!((a.share, a.one_frame_late_share), (Some(0.4), Some(0.8)));
        // Latency over the four processed frames; stage times from them.
        assert_eq!(r.latency_ms.frames, 4);
        assert!((r.latency_ms.max - 150.0).abs() < 1e-9);
        assert_eq!(r.stages_ms.iter().find(|l| l.stage == "stereo").map(|l| l.p50), Some(10.0));
        // Not paced: nothing to say.
        assert!(evaluate(&offline, None, &BTreeMap::new(), &MatchConfig::default()).is_none());
    }

    #[test]
    fn with_forecasts_tracked_boxes_move_to_the_due_time_and_forecast_answers_count() {
        use crate::frame::TrackState;
        // A car moving 100 px/s (10 px a frame): its box one frame late is 10 of 20 px off (IoU
        // 1/3, not contained); carried by its velocity to the due time it is on the car again.
        let tracked = |x: f32| Detection {
            track: Some(TrackState {
                id: 1,
                age: 2,
                hits: 2,
                distance_m: Some(40.0),
                closing_speed_mps: None,
                time_to_contact_s: None,
                velocity_px_s: Some([100.0, 0.0, 0.0, 0.0]),
            }),
            ..car(x, 0.9)
        };
        let moved = forecast_to(&tracked(0.0), 0.1);
        assert!((moved.bbox.x1 - 10.0).abs() < 1e-4 && (moved.bbox.width() - 20.0).abs() < 1e-4);
        assert_eq!(forecast_to(&car(0.0, 0.9), 0.1).bbox, car(0.0, 0.9).bbox, "no track: as it is");
        let offline: Vec<FrameRecord> = ["a", "b", "c", "d"]
            .iter()
            .enumerate()
            .map(|(i, id)| rec(id, vec![car(10.0 * i as f32, 0.9)], None, None))
            .collect();
        let mut c = rec("c", vec![tracked(20.0)], Some((0.2, 0.25)), Some("superseded"));
        c.forecast = true;
        let streamed = vec![
            rec("a", vec![tracked(0.0)], Some((0.0, 0.05)), None),
            rec("b", vec![tracked(10.0)], Some((0.1, 0.15)), None),
            c,
            rec("d", vec![tracked(30.0)], Some((0.3, 0.35)), None),
        ];
        let r = evaluate(&streamed, Some(&offline), &BTreeMap::new(), &MatchConfig::default()).unwrap();
        assert_eq!((r.processed, r.forecast_frames), (3, 1));
        let a = r.agreement.unwrap();
        // Without forecasts: at b's, c's and d's due times a's or b's boxes, 10 or 20 px off:
        // nothing. With them: b (a's moved), c (b's moved), d (c's forecast moved): 3 of 4.
        assert_eq!((a.contained, a.contained_with_forecasts), (0, 3));
        // Their own answers: a, b and d processed at the car, c's forecast at it too.
        assert_eq!(a.contained_own, 4);
    }

    #[test]
    fn one_frame_or_only_skipped_answers_give_figures_not_panics() {
        // One frame: no spacing to judge by, so late only if skipped; no offline run: no agreement.
        let one = [rec("a", vec![car(0.0, 0.9)], Some((0.0, 3.0)), None)];
        let r = evaluate(&one, None, &BTreeMap::new(), &MatchConfig::default()).unwrap();
        assert_eq!((r.late_frames, r.interval_ms, r.latency_ms.frames), (0, 0.0, 1));
        assert!(r.agreement.is_none() && r.recall.is_empty());
        // Every answer skipped: all late, the client never held an answer, no latency figures.
        let offline = [rec("a", vec![car(0.0, 0.9)], None, None), rec("b", vec![car(0.0, 0.9)], None, None)];
        let skipped = [
            rec("a", vec![], Some((0.0, 0.01)), Some("arrived_stale")),
            rec("b", vec![], Some((0.1, 0.11)), Some("arrived_stale")),
        ];
        let r = evaluate(&skipped, Some(&offline), &BTreeMap::new(), &MatchConfig::default()).unwrap();
        assert_eq!((r.late_frames, r.late_share, r.latency_ms.frames), (2, 1.0, 0));
        assert!(r.latency_ms.p50.is_nan() && r.per_frame.iter().all(|f| f.answer_of.is_none()));
        assert_eq!(r.agreement.map(|a| (a.contained, a.share)), Some((0, Some(0.0))));
        assert_eq!(r.skipped.get("arrived_stale"), Some(&2));
    }

    #[test]
    fn with_labels_streaming_recall_stands_beside_the_offline_one() {
        let label = |x: f32| KittiLabel {
            class: "Car".into(),
            truncated: 0.0,
            occluded: 0,
            bbox: BBox::new(x, 100.0, x + 20.0, 120.0),
            location: [0.0, 0.0, 40.0],
        };
        let mut labels = BTreeMap::new();
        labels.insert("a".to_string(), vec![label(0.0)]);
        labels.insert("b".to_string(), vec![label(10.0)]);
        let offline = vec![
            rec("a", vec![car(0.0, 0.9)], None, None),
            rec("b", vec![car(10.0, 0.9)], None, None),
        ];
        let streamed = vec![
            rec("a", vec![car(0.0, 0.9)], Some((0.0, 0.05)), None),
            rec("b", vec![car(10.0, 0.9)], Some((0.1, 0.15)), None),
        ];
        let r = evaluate(&streamed, Some(&offline), &labels, &MatchConfig::default()).unwrap();
        // Offline finds both; at a's due time nothing was there, at b's a's box (10 px off): none.
        let all = r.recall.iter().find(|x| x.range == "all").unwrap();
        assert_eq!((all.gt, all.offline_tp, all.streaming_tp), (2, 2, 0));
        let bin = r.recall.iter().find(|x| x.range == BIN_NAMES[1]).unwrap();
        assert_eq!((bin.offline, bin.streaming), (Some(1.0), Some(0.0)));
    }
}
