//! Who found what: for every ground-truth object, which modes found it and with what score; and
//! each mode's false positives beyond 30 m. The galleries draw these lists.
//!
//! For a mode that missed an object, `score` and `iou` are those of its detection of the same
//! class group that overlaps the object most (IoU ≥ [`NEAR_MISS_IOU`]): a box too loose for the
//! IoU threshold, or one already taken by another object, shows up there. None: nothing near it.

use serde::Serialize;

use crate::eval::matched::{MatchedFrame, MatchedRun};
use crate::eval::matching::{self, Group, Outcome, DIFFICULTIES};
use crate::frame::{Detection, BIN_NAMES};

/// The least overlap of a detection that counts as a near miss of an object it did not match.
pub const NEAR_MISS_IOU: f32 = 0.1;

/// False positives at or beyond this estimated distance go into the far false-positive list.
pub const FAR_FP_M: f32 = 30.0;

/// What a near miss was counted as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum NearMiss {
    /// It matched another object better.
    MatchedOther,
    /// It matched nothing: a false positive.
    False,
    /// Mostly inside a DontCare region.
    Ignored,
}

impl NearMiss {
    pub fn as_str(&self) -> &'static str {
        match self {
            NearMiss::MatchedOther => "took another object",
            NearMiss::False => "counted false",
            NearMiss::Ignored => "on DontCare",
        }
    }
}

/// One mode's outcome on one object.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ObjectMode {
    pub mode: String,
    pub found: bool,
    /// The matched detection's score; for a miss, the near miss's score.
    pub score: Option<f32>,
    pub iou: Option<f32>,
    /// That detection's box, `[x1, y1, x2, y2]`.
    #[serde(rename = "box")]
    pub bbox: Option<[f32; 4]>,
    /// For a miss: what its near miss was counted as.
    pub near_miss: Option<NearMiss>,
}

/// One ground-truth object (a label of a mapped class) and every mode's outcome on it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ObjectRow {
    pub frame: String,
    /// Index of the object in its `label_2` file (0 = first line).
    pub label_index: usize,
    pub class: String,
    pub group: Group,
    pub distance_m: f32,
    pub bin: &'static str,
    pub height_px: f32,
    /// Easiest KITTI difficulty the label qualifies for, if any.
    pub difficulty: Option<&'static str>,
    /// `[x1, y1, x2, y2]`, pixels.
    #[serde(rename = "box")]
    pub bbox: [f32; 4],
    /// The modes that found it, in run order.
    pub found_by: Vec<String>,
    pub modes: Vec<ObjectMode>,
}

impl ObjectRow {
    pub fn outcome(&self, mode: &str) -> Option<&ObjectMode> {
        self.modes.iter().find(|m| m.mode == mode)
    }
    pub fn found(&self, mode: &str) -> bool {
        self.outcome(mode).is_some_and(|m| m.found)
    }
}

/// A false detection, with its own distance estimate.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FalsePositive {
    pub frame: String,
    pub class: String,
    pub score: f32,
    pub distance_m: Option<f32>,
    pub height_px: f32,
    #[serde(rename = "box")]
    pub bbox: [f32; 4],
    /// The label it overlaps most (IoU ≥ [`NEAR_MISS_IOU`]), if any: its class, the IoU, and
    /// whether another detection found that label.
    pub nearest_label: Option<NearestLabel>,
}

/// The label nearest a false positive.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NearestLabel {
    pub class: String,
    pub iou: f32,
    pub found_by_another: bool,
}

/// The outcome of `frame`'s run on its `gt`-th object.
fn outcome(mode: &str, frame: Option<&MatchedFrame>, gt: usize) -> ObjectMode {
    let mut o = ObjectMode {
        mode: mode.into(),
        found: false,
        score: None,
        iou: None,
        bbox: None,
        near_miss: None,
    };
    let Some(f) = frame else { return o };
    let (Some(g), Some(l)) = (f.matching.gt.get(gt), f.label_index.get(gt).and_then(|&i| f.labels.get(i))) else {
        return o;
    };
    let dets: &[Detection] = &f.record.detections;
    if let Some(d) = g.matched_by.and_then(|i| dets.get(i)) {
        o.found = true;
        o.score = Some(d.score);
        o.iou = Some(d.bbox.iou(&l.bbox));
        o.bbox = Some(d.bbox.to_array());
        return o;
    }
    let near = dets
        .iter()
        .enumerate()
        .filter(|(_, d)| matching::detection_group(&d.class_name) == Some(g.group))
        .map(|(i, d)| (i, d, d.bbox.iou(&l.bbox)))
        .filter(|(_, _, iou)| *iou >= NEAR_MISS_IOU)
        .max_by(|a, b| a.2.total_cmp(&b.2));
    if let Some((i, d, iou)) = near {
        o.score = Some(d.score);
        o.iou = Some(iou);
        o.bbox = Some(d.bbox.to_array());
        o.near_miss = f.matching.dets.iter().find(|m| m.index == i).map(|m| match m.outcome {
            Outcome::True(_) => NearMiss::MatchedOther,
            Outcome::False => NearMiss::False,
            Outcome::Ignored => NearMiss::Ignored,
        });
    }
    o
}

/// The mapped label of `f` that `b` overlaps most, if by IoU ≥ [`NEAR_MISS_IOU`].
fn nearest_label(f: &MatchedFrame, b: &crate::frame::BBox) -> Option<NearestLabel> {
    f.matching
        .gt
        .iter()
        .zip(&f.label_index)
        .filter_map(|(g, &li)| f.labels.get(li).map(|l| (g, l, b.iou(&l.bbox))))
        .filter(|(_, _, iou)| *iou >= NEAR_MISS_IOU)
        .max_by(|a, b| a.2.total_cmp(&b.2))
        .map(|(g, l, iou)| NearestLabel {
            class: l.class.clone(),
            iou,
            found_by_another: g.matched_by.is_some(),
        })
}

/// Every object of the labelled frames (those of the first run) with every mode's outcome.
pub fn who_found_what(matched: &[MatchedRun]) -> Vec<ObjectRow> {
    let Some(first) = matched.first() else { return Vec::new() };
    let mut rows = Vec::new();
    for f in &first.frames {
        let id = f.record.frame_id.as_str();
        for (gt, (g, &li)) in f.matching.gt.iter().zip(&f.label_index).enumerate() {
            let Some(l) = f.labels.get(li) else { continue };
            let modes: Vec<ObjectMode> = matched.iter().map(|r| outcome(r.mode.as_str(), r.frame(id), gt)).collect();
            rows.push(ObjectRow {
                frame: id.into(),
                label_index: li,
                class: l.class.clone(),
                group: g.group,
                distance_m: g.distance_m,
                bin: BIN_NAMES[g.bin],
                height_px: l.bbox.height(),
                difficulty: g.difficulty.map(|d| DIFFICULTIES[d].name),
                bbox: l.bbox.to_array(),
                found_by: modes.iter().filter(|m| m.found).map(|m| m.mode.clone()).collect(),
                modes,
            });
        }
    }
    rows
}

/// A run's false positives at [`FAR_FP_M`] or beyond (by their own distance estimate), highest
/// score first.
pub fn far_false_positives(run: &MatchedRun) -> Vec<FalsePositive> {
    let mut out: Vec<FalsePositive> = run
        .frames
        .iter()
        .flat_map(|f| {
            f.matching.dets.iter().filter_map(move |d| {
                let det = f.record.detections.get(d.index)?;
                let far = det.distance_m.is_some_and(|z| z >= FAR_FP_M);
                (d.outcome == Outcome::False && far).then(|| FalsePositive {
                    frame: f.record.frame_id.clone(),
                    class: det.class_name.clone(),
                    score: det.score,
                    distance_m: det.distance_m,
                    height_px: det.bbox.height(),
                    bbox: det.bbox.to_array(),
                    nearest_label: nearest_label(f, &det.bbox),
                })
            })
        })
        .collect();
    out.sort_by(|a, b| b.score.total_cmp(&a.score));
    out
}
