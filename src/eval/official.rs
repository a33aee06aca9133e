//! KITTI's own 2-D object protocol (`--protocol kitti-official`), as the official devkit and
//! OpenPCDet's `kitti_object_eval_python` count it, with AP_R40 taken at real recall steps.
//!
//! The grouped protocols of [`crate::eval::matching`] stay the far-range view (vehicles and persons
//! by distance bin); this one gives the figures a KITTI leaderboard reader expects:
//!
//! - **Per class** Car / Pedestrian / Cyclist, each on its own, IoU strictly above 0.7 / 0.5 / 0.5.
//!   Detector classes are written as KITTI types by [`kitti_type`]; a detection counts for a
//!   class only when its type is that class.
//! - **Per difficulty, matched on its own** (Easy / Moderate / Hard). A label is *valid* when it is
//!   of the class, its box is taller than the difficulty's minimum height (strictly: 40 / 25 /
//!   25 px), its occlusion ≤ 0 / 1 / 2 and truncation ≤ 0.15 / 0.3 / 0.5. A label of the class
//!   that fails a limit, and a label of the **neighbouring class** (Van for Car, Person_sitting
//!   for Pedestrian), is *ignored*: a detection matched to it is neither true nor false. Other
//!   classes (Truck, Tram, Misc, …) are not there for this class.
//! - **Detection height.** A detection (of any written type) lower than the difficulty's minimum
//!   height is *ignored*: it may still take a label, and then that label is ignored too.
//! - **Matching** at a score threshold: only detections scoring ≥ the threshold take part; each
//!   label in file order takes, among the free detections overlapping it by more than the
//!   class's IoU, the valid one with the highest IoU (an ignored one only when no valid one
//!   overlaps). Unmatched valid labels are missed; unmatched valid detections are false, unless
//!   more than the class's IoU (0.7 Car, 0.5 Pedestrian/Cyclist) of their own area lies inside a
//!   DontCare region.
//! - **AP_R40**: at every score threshold that some detection sets, recall = true / (true +
//!   missed) and precision = true / (true + false); AP_R40 is the mean over r = 1/40, 2/40, …, 1
//!   of the best precision at a recall ≥ r. The official code samples its 41 points among the
//!   scores of true detections by rank instead (`get_thresholds`), which deflates AP whenever a
//!   class has fewer than 40 valid labels; see docs/EVALUATION.md and `tests/kitti_official.rs`.
//!
//! Numbers: boxes and scores are compared in `f64` as the official reader parses them from text
//! (each `f32` through its shortest decimal, see [`as_read`]), with the official formulas (no +1
//! on widths), so a threshold tie falls the same way on both sides.

use serde::Serialize;

use crate::eval::kitti::KittiLabel;
use crate::eval::matching::{Difficulty, DIFFICULTIES};
use crate::frame::{BBox, Detection};

/// A class KITTI ranks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum KittiClass {
    Car,
    Pedestrian,
    Cyclist,
}

impl KittiClass {
    pub const ALL: [KittiClass; 3] = [KittiClass::Car, KittiClass::Pedestrian, KittiClass::Cyclist];

    /// The KITTI type name.
    pub fn name(self) -> &'static str {
        match self {
            KittiClass::Car => "Car",
            KittiClass::Pedestrian => "Pedestrian",
            KittiClass::Cyclist => "Cyclist",
        }
    }

    /// The IoU a true detection must exceed.
    pub fn min_overlap(self) -> f64 {
        match self {
            KittiClass::Car => 0.7,
            KittiClass::Pedestrian | KittiClass::Cyclist => 0.5,
        }
    }

    /// The neighbouring label class, ignored rather than missed.
    pub fn neighbour(self) -> Option<&'static str> {
        match self {
            KittiClass::Car => Some("Van"),
            KittiClass::Pedestrian => Some("Person_sitting"),
            KittiClass::Cyclist => None,
        }
    }
}

/// The KITTI type a detector class is written as: car → Car, truck → Truck, bus → Van, person →
/// Pedestrian, bicycle → Cyclist. Other classes (motorcycle included: KITTI has no such type)
/// are not written and not evaluated.
pub fn kitti_type(class: &str) -> Option<&'static str> {
    match class {
        "car" => Some("Car"),
        "truck" => Some("Truck"),
        "bus" => Some("Van"),
        "person" => Some("Pedestrian"),
        "bicycle" => Some("Cyclist"),
        _ => None,
    }
}

/// An `f32` as the official evaluator reads it back from a text file holding its shortest
/// decimal (how label files and KITTI result files write numbers): `188.53f32` → `188.53f64`.
pub fn as_read(x: f32) -> f64 {
    x.to_string().parse().unwrap_or(f64::from(x))
}

/// A box in `f64`, as read.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Box64 {
    x1: f64,
    y1: f64,
    x2: f64,
    y2: f64,
}

impl Box64 {
    fn of(b: &BBox) -> Self {
        Self {
            x1: as_read(b.x1),
            y1: as_read(b.y1),
            x2: as_read(b.x2),
            y2: as_read(b.y2),
        }
    }

    fn area(&self) -> f64 {
        (self.x2 - self.x1) * (self.y2 - self.y1)
    }

    /// The overlap of `self` (a detection) with `q`: intersection over the union (`by_own_area`
    /// false) or over `self`'s area (true, for DontCare). Zero unless both sides overlap.
    fn overlap(&self, q: &Box64, by_own_area: bool) -> f64 {
        let iw = self.x2.min(q.x2) - self.x1.max(q.x1);
        if iw <= 0.0 {
            return 0.0;
        }
        let ih = self.y2.min(q.y2) - self.y1.max(q.y1);
        if ih <= 0.0 {
            return 0.0;
        }
        let ua = if by_own_area {
            self.area()
        } else {
            self.area() + q.area() - iw * ih
        };
        iw * ih / ua
    }
}

/// One frame, read once: labels, written detections, DontCare regions and their overlaps.
#[derive(Debug, Clone)]
struct FrameData {
    /// (class, occluded, truncated, height) per label, in file order.
    gts: Vec<(String, i32, f64, f64)>,
    /// (type, score, height) per written detection.
    dets: Vec<(&'static str, f64, f64)>,
    /// IoU, `[det][gt]`.
    iou: Vec<Vec<f64>>,
    /// Share of the detection's area inside each DontCare region, `[det][dontcare]`.
    dontcare: Vec<Vec<f64>>,
}

/// What a label or detection is for one class and difficulty (the official 0 / 1 / −1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    Valid,
    Ignored,
    Absent,
}

/// True, false and missed at one score threshold.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct Tally {
    tp: usize,
    fp: usize,
    missed: usize,
}

impl FrameData {
    fn new(dets: &[Detection], labels: &[KittiLabel]) -> Self {
        let gt_boxes: Vec<Box64> = labels.iter().map(|l| Box64::of(&l.bbox)).collect();
        let dc_boxes: Vec<Box64> = labels
            .iter()
            .zip(&gt_boxes)
            .filter(|(l, _)| l.class == "DontCare")
            .map(|(_, b)| *b)
            .collect();
        let written: Vec<(&'static str, &Detection)> = dets.iter().filter_map(|d| kitti_type(&d.class_name).map(|t| (t, d))).collect();
        let det_boxes: Vec<Box64> = written.iter().map(|(_, d)| Box64::of(&d.bbox)).collect();
        Self {
            gts: labels
                .iter()
                .zip(&gt_boxes)
                .map(|(l, b)| (l.class.clone(), l.occluded, as_read(l.truncated), b.y2 - b.y1))
                .collect(),
            dets: written
                .iter()
                .zip(&det_boxes)
                .map(|((t, d), b)| (*t, as_read(d.score), (b.y2 - b.y1).abs()))
                .collect(),
            iou: det_boxes
                .iter()
                .map(|d| gt_boxes.iter().map(|g| d.overlap(g, false)).collect())
                .collect(),
            dontcare: det_boxes
                .iter()
                .map(|d| dc_boxes.iter().map(|c| d.overlap(c, true)).collect())
                .collect(),
        }
    }

    /// The roles of the labels and detections for `class` at `diff`, and the valid labels' count.
    fn roles(&self, class: KittiClass, diff: &Difficulty) -> (Vec<Role>, Vec<Role>, usize) {
        let (min_h, max_trunc) = (as_read(diff.min_height_px), as_read(diff.max_truncation));
        let gt: Vec<Role> = self
            .gts
            .iter()
            .map(|(name, occluded, truncated, height)| {
                let of_class = name.eq_ignore_ascii_case(class.name());
                let neighbour = class.neighbour().is_some_and(|n| name.eq_ignore_ascii_case(n));
                let fails = *occluded > diff.max_occlusion || *truncated > max_trunc || *height <= min_h;
                match (of_class, neighbour) {
                    (true, _) if !fails => Role::Valid,
                    (true, _) | (_, true) => Role::Ignored,
                    _ => Role::Absent,
                }
            })
            .collect();
        let det = self
            .dets
            .iter()
            .map(|(kind, _, height)| {
                if *height < min_h {
                    Role::Ignored
                } else if kind.eq_ignore_ascii_case(class.name()) {
                    Role::Valid
                } else {
                    Role::Absent
                }
            })
            .collect();
        let valid = gt.iter().filter(|r| **r == Role::Valid).count();
        (gt, det, valid)
    }

    /// The scores of the true detections when every detection takes part and each label takes
    /// the highest-scoring free detection overlapping it (the official threshold candidates).
    fn true_scores(&self, gt: &[Role], det: &[Role], min_overlap: f64, out: &mut Vec<f64>) {
        let mut taken = vec![false; det.len()];
        for (i, g) in gt.iter().enumerate() {
            if *g == Role::Absent {
                continue;
            }
            let best = (0..det.len())
                .filter(|&j| det[j] != Role::Absent && !taken[j] && self.iou[j][i] > min_overlap)
                .fold(None, |best: Option<usize>, j| match best {
                    Some(b) if self.dets[b].1 >= self.dets[j].1 => Some(b),
                    _ => Some(j),
                });
            if let Some(j) = best {
                taken[j] = true;
                if *g == Role::Valid && det[j] == Role::Valid {
                    out.push(self.dets[j].1);
                }
            }
        }
    }

    /// True, false and missed among the detections scoring ≥ `threshold`.
    fn tally(&self, gt: &[Role], det: &[Role], min_overlap: f64, threshold: f64) -> Tally {
        let live = |j: usize| det[j] != Role::Absent && self.dets[j].1 >= threshold;
        let mut taken = vec![false; det.len()];
        let mut t = Tally::default();
        for (i, g) in gt.iter().enumerate() {
            if *g == Role::Absent {
                continue;
            }
            // The valid detection with the highest IoU, else the first ignored one.
            let (mut valid, mut ignored, mut best) = (None, None, 0.0);
            for j in (0..det.len()).filter(|&j| live(j) && !taken[j]) {
                let o = self.iou[j][i];
                if o <= min_overlap {
                    continue;
                }
                if det[j] == Role::Valid && (valid.is_none() || o > best) {
                    (valid, best) = (Some(j), o);
                } else if det[j] == Role::Ignored && ignored.is_none() {
                    ignored = Some(j);
                }
            }
            match valid.or(ignored) {
                None if *g == Role::Valid => t.missed += 1,
                None => {}
                Some(j) => {
                    taken[j] = true;
                    t.tp += usize::from(*g == Role::Valid && det[j] == Role::Valid);
                }
            }
        }
        for j in (0..det.len()).filter(|&j| live(j) && det[j] == Role::Valid && !taken[j]) {
            // DontCare absorbs what it covers by more than the class's overlap.
            if !self.dontcare[j].iter().any(|&o| o > min_overlap) {
                t.fp += 1;
            }
        }
        t
    }
}

/// One operating point: the detections scoring ≥ `score`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PrPoint {
    pub score: f64,
    pub tp: usize,
    pub fp: usize,
    pub missed: usize,
    pub recall: f64,
    pub precision: f64,
}

/// One class at one difficulty.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OfficialStats {
    pub class: &'static str,
    pub difficulty: &'static str,
    /// The IoU a true detection exceeds.
    pub min_overlap: f64,
    /// Valid labels.
    pub gt: usize,
    /// True, false and missed with every detection taking part.
    pub tp: usize,
    pub fp: usize,
    pub missed: usize,
    /// AP_R40 with real recall steps (0–1); `None` without valid labels.
    pub ap_r40: Option<f64>,
    /// Every operating point, highest score first.
    pub curve: Vec<PrPoint>,
    /// The scores of the true detections when all take part, each label taking the
    /// highest-scoring free detection: the candidates the official code samples its recall
    /// points from (kept to model it in tests, not written).
    #[serde(skip)]
    pub true_scores: Vec<f64>,
}

/// The official protocol's figures over a run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OfficialSummary {
    pub frames: usize,
    /// Car easy, moderate, hard, then Pedestrian, then Cyclist.
    pub rows: Vec<OfficialStats>,
}

impl OfficialSummary {
    pub fn get(&self, class: KittiClass, difficulty: &str) -> Option<&OfficialStats> {
        self.rows.iter().find(|r| r.class == class.name() && r.difficulty == difficulty)
    }
}

/// AP_R40 from operating points: the mean over r = k/40 of the best precision at a recall
/// (true / `valid` labels) ≥ r.
fn ap_r40(curve: &[PrPoint], valid: usize) -> f64 {
    let sum: f64 = (1..=40usize)
        .map(|k| {
            curve
                .iter()
                .filter(|p| 40 * p.tp >= k * valid)
                .map(|p| p.precision)
                .fold(0.0, f64::max)
        })
        .sum();
    sum / 40.0
}

/// Accumulates frames for the official protocol.
#[derive(Debug, Clone, Default)]
pub struct OfficialEvaluator {
    frames: Vec<FrameData>,
}

impl OfficialEvaluator {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one labelled frame.
    pub fn add_frame(&mut self, dets: &[Detection], labels: &[KittiLabel]) {
        self.frames.push(FrameData::new(dets, labels));
    }

    fn stats(&self, class: KittiClass, diff: &Difficulty) -> OfficialStats {
        let min_overlap = class.min_overlap();
        let roles: Vec<(Vec<Role>, Vec<Role>, usize)> = self.frames.iter().map(|f| f.roles(class, diff)).collect();
        let gt: usize = roles.iter().map(|r| r.2).sum();
        let mut true_scores = Vec::new();
        for (f, (g, d, _)) in self.frames.iter().zip(&roles) {
            f.true_scores(g, d, min_overlap, &mut true_scores);
        }
        let mut thresholds: Vec<f64> = self
            .frames
            .iter()
            .zip(&roles)
            .flat_map(|(f, (_, d, _))| f.dets.iter().zip(d).filter(|(_, r)| **r != Role::Absent).map(|(x, _)| x.1))
            .collect();
        thresholds.sort_by(|a, b| b.total_cmp(a));
        thresholds.dedup();
        let tally_at = |threshold: f64| {
            self.frames.iter().zip(&roles).fold(Tally::default(), |mut acc, (f, (g, d, _))| {
                let t = f.tally(g, d, min_overlap, threshold);
                acc.tp += t.tp;
                acc.fp += t.fp;
                acc.missed += t.missed;
                acc
            })
        };
        let ratio = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
        let curve: Vec<PrPoint> = thresholds
            .iter()
            .map(|&score| {
                let t = tally_at(score);
                PrPoint {
                    score,
                    tp: t.tp,
                    fp: t.fp,
                    missed: t.missed,
                    recall: ratio(t.tp, gt),
                    precision: ratio(t.tp, t.tp + t.fp),
                }
            })
            .collect();
        let all = tally_at(f64::NEG_INFINITY);
        OfficialStats {
            class: class.name(),
            difficulty: diff.name,
            min_overlap,
            gt,
            tp: all.tp,
            fp: all.fp,
            missed: all.missed,
            ap_r40: (gt > 0).then(|| ap_r40(&curve, gt)),
            curve,
            true_scores,
        }
    }

    pub fn summary(&self) -> OfficialSummary {
        OfficialSummary {
            frames: self.frames.len(),
            rows: KittiClass::ALL
                .iter()
                .flat_map(|&c| DIFFICULTIES.iter().map(move |d| (c, d)))
                .map(|(c, d)| self.stats(c, d))
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::Branch;

    fn label(class: &str, b: [f32; 4], occluded: i32) -> KittiLabel {
        KittiLabel {
            class: class.into(),
            truncated: 0.0,
            occluded,
            bbox: BBox::new(b[0], b[1], b[2], b[3]),
            location: [0.0, 0.0, 20.0],
        }
    }
    fn det(class: &str, b: [f32; 4], score: f32) -> Detection {
        Detection {
            bbox: BBox::new(b[0], b[1], b[2], b[3]),
            score,
            class_id: 0,
            class_name: class.into(),
            distance_m: None,
            branch: Branch::Near,
            track: None,
        }
    }
    fn eval(dets: &[Detection], labels: &[KittiLabel]) -> OfficialSummary {
        let mut e = OfficialEvaluator::new();
        e.add_frame(dets, labels);
        e.summary()
    }
    /// (valid labels, true, false, missed) of one row.
    fn row(s: &OfficialSummary, c: KittiClass, d: &str) -> (usize, usize, usize, usize) {
        let r = s.get(c, d).unwrap();
        (r.gt, r.tp, r.fp, r.missed)
    }

    #[test]
    fn types_and_numbers_as_read() {
        assert_eq!(kitti_type("car"), Some("Car"));
        assert_eq!(kitti_type("bus"), Some("Van"));
        assert_eq!(kitti_type("bicycle"), Some("Cyclist"));
        assert_eq!(kitti_type("motorcycle"), None);
        assert_eq!(as_read(188.53), 188.53f64);
        assert_ne!(f64::from(188.53f32), 188.53f64);
        assert_eq!(as_read(40.0), 40.0);
    }

    #[test]
    fn neighbour_classes_are_ignored_other_classes_absent() {
        let labels = [label("Van", [0., 0., 100., 50.], 0), label("Truck", [200., 0., 300., 50.], 0)];
        let dets = [det("car", [0., 0., 100., 50.], 0.9), det("car", [200., 0., 300., 50.], 0.8)];
        let s = eval(&dets, &labels);
        // The car on the Van is neither true nor false; the one on the Truck is false.
        assert_eq!(row(&s, KittiClass::Car, "easy"), (0, 0, 1, 0));
        assert_eq!(s.get(KittiClass::Car, "easy").unwrap().ap_r40, None);
        let labels = [
            label("Person_sitting", [0., 0., 30., 60.], 0),
            label("Pedestrian", [100., 0., 130., 60.], 0),
        ];
        let dets = [det("person", [0., 0., 30., 60.], 0.9), det("person", [100., 0., 130., 60.], 0.8)];
        let s = eval(&dets, &labels);
        assert_eq!(row(&s, KittiClass::Pedestrian, "easy"), (1, 1, 0, 0));
        assert_eq!(s.get(KittiClass::Pedestrian, "easy").unwrap().ap_r40, Some(1.0));
        // A person detection is nothing for Cyclist: no valid label, no false detection there.
        assert_eq!(row(&s, KittiClass::Cyclist, "easy"), (0, 0, 0, 0));
    }

    #[test]
    fn heights_iou_and_dontcare_follow_the_official_limits() {
        // Exactly 40 px is not taller than Easy's minimum: ignored there, valid in Moderate.
        let labels = [label("Car", [0., 0., 100., 40.], 0)];
        let s = eval(&[det("car", [0., 0., 100., 40.], 0.9)], &labels);
        assert_eq!(row(&s, KittiClass::Car, "easy"), (0, 0, 0, 0));
        assert_eq!(row(&s, KittiClass::Car, "moderate"), (1, 1, 0, 0));
        // A 39-px detection on a valid 45-px Easy label: both ignored in Easy (not true, not
        // missed); in Moderate the detection is tall enough and true.
        let labels = [label("Car", [0., 0., 100., 45.], 0)];
        let s = eval(&[det("car", [0., 3., 100., 42.], 0.9)], &labels);
        assert_eq!(row(&s, KittiClass::Car, "easy"), (1, 0, 0, 0));
        assert_eq!(row(&s, KittiClass::Car, "moderate"), (1, 1, 0, 0));
        // IoU must exceed the class's threshold: exactly 0.5 is not a pedestrian match.
        let labels = [label("Pedestrian", [0., 0., 30., 100.], 0)];
        let s = eval(&[det("person", [0., 0., 30., 50.], 0.9)], &labels);
        assert_eq!(row(&s, KittiClass::Pedestrian, "moderate"), (1, 0, 1, 1));
        // DontCare absorbs what it covers by more than the class's IoU of the detection's area:
        // 60 % inside is false for Car (0.7) and absorbed for Pedestrian (0.5).
        let labels = [label("DontCare", [0., 0., 60., 100.], -1)];
        let dets = [det("car", [0., 0., 100., 100.], 0.9), det("person", [0., 0., 100., 100.], 0.8)];
        let s = eval(&dets, &labels);
        assert_eq!(row(&s, KittiClass::Car, "hard"), (0, 0, 1, 0));
        assert_eq!(row(&s, KittiClass::Pedestrian, "hard"), (0, 0, 0, 0));
    }

    #[test]
    fn each_difficulty_matches_on_its_own_labels_in_file_order() {
        // An occluded (2) pedestrian first in the file, a visible one beside it; the detection
        // is the visible one's box (IoU 1) and overlaps the occluded one by 0.67.
        let labels = [
            label("Pedestrian", [0., 0., 40., 100.], 2),
            label("Pedestrian", [8., 0., 48., 100.], 0),
        ];
        let dets = [det("person", [8., 0., 48., 100.], 0.9)];
        let s = eval(&dets, &labels);
        // Labels take detections in file order: in Moderate the occluded label is ignored but
        // still takes the detection first, so the visible one is missed. In Hard the occluded
        // one is valid and true, the visible one missed.
        assert_eq!(row(&s, KittiClass::Pedestrian, "moderate"), (1, 0, 0, 1));
        assert_eq!(row(&s, KittiClass::Pedestrian, "hard"), (2, 1, 0, 1));
        // Each label takes the valid detection with the highest IoU, not the highest score.
        let labels = [label("Car", [0., 0., 100., 50.], 0)];
        let dets = [det("car", [0., 0., 90., 50.], 0.9), det("car", [0., 0., 100., 50.], 0.5)];
        let s = eval(&dets, &labels);
        let r = s.get(KittiClass::Car, "easy").unwrap();
        assert_eq!((r.tp, r.fp), (1, 1));
        // At threshold 0.9 only the first takes part and is true: precision 1 at recall 1.
        assert_eq!((r.curve[0].score, r.curve[0].tp, r.curve[0].fp), (as_read(0.9), 1, 0));
        assert_eq!(r.ap_r40, Some(1.0));
        // The official threshold candidates: each label takes the highest score.
        assert_eq!(r.true_scores, vec![as_read(0.9)]);
    }

    #[test]
    fn ap_r40_at_real_recall_steps() {
        // 4 valid cars, found ranked T F T F T: (recall, precision) = (.25, 1) (.25, .5) (.5, .667)
        // (.5, .5) (.75, .6) → 10 steps at 1, 10 at 2/3, 10 at .6, 10 at 0.
        let labels: Vec<KittiLabel> = (0..4)
            .map(|i| label("Car", [i as f32 * 200., 0., i as f32 * 200. + 100., 50.], 0))
            .collect();
        let dets = [
            det("car", [0., 0., 100., 50.], 0.9),
            det("car", [900., 0., 1000., 50.], 0.8),
            det("car", [200., 0., 300., 50.], 0.7),
            det("car", [1100., 0., 1200., 50.], 0.6),
            det("car", [400., 0., 500., 50.], 0.5),
        ];
        let s = eval(&dets, &labels);
        let r = s.get(KittiClass::Car, "moderate").unwrap();
        assert!((r.ap_r40.unwrap() - 17.0 / 30.0).abs() < 1e-12, "{:?}", r.ap_r40);
        assert_eq!(r.curve.len(), 5);
        assert_eq!((r.tp, r.fp, r.missed), (3, 2, 1));
        assert_eq!(r.curve[4].recall, 0.75);
    }
}
