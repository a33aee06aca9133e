//! Evaluation against KITTI `label_2`: matching, recall/precision/AP40 by distance bin and by
//! KITTI difficulty.
//!
//! **Matching** (per frame): detections of mapped classes, highest score first, each take the
//! unmatched label of their group with the highest IoU, if that IoU reaches the group's threshold.
//! Groups: COCO car/motorcycle/bus/truck ↔ KITTI Car/Van/Truck/Tram (vehicles), COCO
//! person/bicycle ↔ Pedestrian/Person_sitting/Cyclist (persons). Detections of other classes are
//! not evaluated. Distance of a label = norm of its 3D location; bins 0–30 / 30–50 / 50–100 / 100+ m
//! (closed on the left).
//!
//! **Protocols.** [`Protocol::Kitti`] (the default): Misc labels are not ground truth, and an
//! unmatched detection lying mostly (≥ 50 % of its area) inside a DontCare region is ignored.
//! [`Protocol::Reference`] reproduces the reference figures of the shared `MODELS.md`: Misc counts
//! as a vehicle and detections on DontCare regions count as false.
//! [`Protocol::KittiOfficial`] groups as `kitti` here and adds KITTI's own per-class protocol
//! (module `official`) beside it.
//!
//! **Slices.** One matching, then sliced: a distance bin holds its labels, the true detections of
//! those labels and the false detections whose own estimated distance (`distance_m`) falls in the
//! bin (false detections without a distance count only in "all"). A KITTI difficulty (Easy /
//! Moderate / Hard: box height ≥ 40 / 25 / 25 px, occlusion ≤ 0 / 1 / 2, truncation ≤ 0.15 / 0.3 /
//! 0.5; each includes the easier ones) holds the labels that qualify; detections matched to a label
//! that does not qualify are ignored, and so are false detections lower than the minimum height.
//!
//! **AP40**: the mean over recall r = 1/40, 2/40, …, 1 of the best precision at recall ≥ r, over
//! the slice's detections ranked by score across all frames (KITTI's `R40`).

use serde::{Deserialize, Serialize};

use crate::eval::kitti::KittiLabel;
use crate::frame::{bin_of, BBox, Detection, BIN_EDGES, BIN_NAMES};

/// Which side of the COCO ↔ KITTI mapping a class is on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Group {
    Vehicle,
    Person,
}

impl Group {
    pub const ALL: [Group; 2] = [Group::Vehicle, Group::Person];

    pub fn as_str(&self) -> &'static str {
        match self {
            Group::Vehicle => "vehicle",
            Group::Person => "person",
        }
    }
}

/// The matching rules.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Protocol {
    /// Vehicles ↔ Car/Van/Truck/Tram; detections mostly inside DontCare are ignored.
    #[default]
    Kitti,
    /// `MODELS.md`'s reference counting: Misc is a vehicle; detections on DontCare are false.
    Reference,
    /// The grouped figures as [`Protocol::Kitti`], plus KITTI's own per-class protocol
    /// (module `official`).
    #[serde(rename = "kitti-official")]
    KittiOfficial,
}

impl Protocol {
    pub fn as_str(&self) -> &'static str {
        match self {
            Protocol::Kitti => "kitti",
            Protocol::Reference => "reference",
            Protocol::KittiOfficial => "kitti-official",
        }
    }
}

impl std::str::FromStr for Protocol {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "kitti" => Ok(Protocol::Kitti),
            "reference" => Ok(Protocol::Reference),
            "kitti-official" => Ok(Protocol::KittiOfficial),
            _ => Err(format!("unknown protocol {s:?} (kitti, reference, kitti-official)")),
        }
    }
}

/// The group of a KITTI label class under `protocol` (`None` for DontCare and unmapped classes).
pub fn kitti_group(class: &str, protocol: Protocol) -> Option<Group> {
    match class {
        "Car" | "Van" | "Truck" | "Tram" => Some(Group::Vehicle),
        "Misc" if protocol == Protocol::Reference => Some(Group::Vehicle),
        "Pedestrian" | "Person_sitting" | "Cyclist" => Some(Group::Person),
        _ => None,
    }
}

/// The group of a detector class name (`None` when it maps to no KITTI class).
pub fn detection_group(class: &str) -> Option<Group> {
    match class {
        "car" | "motorcycle" | "bus" | "truck" => Some(Group::Vehicle),
        "person" | "bicycle" => Some(Group::Person),
        _ => None,
    }
}

/// A KITTI difficulty level: labels qualify when all three limits hold.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Difficulty {
    pub name: &'static str,
    pub min_height_px: f32,
    pub max_occlusion: i32,
    pub max_truncation: f32,
}

/// Easy, Moderate, Hard (KITTI's object benchmark).
pub const DIFFICULTIES: [Difficulty; 3] = [
    Difficulty {
        name: "easy",
        min_height_px: 40.0,
        max_occlusion: 0,
        max_truncation: 0.15,
    },
    Difficulty {
        name: "moderate",
        min_height_px: 25.0,
        max_occlusion: 1,
        max_truncation: 0.30,
    },
    Difficulty {
        name: "hard",
        min_height_px: 25.0,
        max_occlusion: 2,
        max_truncation: 0.50,
    },
];

/// The easiest difficulty a label qualifies for (index into [`DIFFICULTIES`]); it then counts in
/// that one and every harder one. `None`: too small, occluded or truncated for all three.
pub fn difficulty_of(l: &KittiLabel) -> Option<usize> {
    DIFFICULTIES
        .iter()
        .position(|d| l.bbox.height() >= d.min_height_px && l.occluded <= d.max_occlusion && l.truncated <= d.max_truncation)
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MatchConfig {
    pub protocol: Protocol,
    /// IoU for a true vehicle detection.
    pub iou_vehicle: f32,
    /// IoU for a true person detection.
    pub iou_person: f32,
}

impl MatchConfig {
    /// One IoU threshold for both groups.
    pub fn new(protocol: Protocol, iou: f32) -> Self {
        Self {
            protocol,
            iou_vehicle: iou,
            iou_person: iou,
        }
    }
    /// KITTI's own thresholds: 0.7 for vehicles, 0.5 for persons.
    pub fn kitti_iou(protocol: Protocol) -> Self {
        Self {
            protocol,
            iou_vehicle: 0.7,
            iou_person: 0.5,
        }
    }
    pub fn iou(&self, g: Group) -> f32 {
        match g {
            Group::Vehicle => self.iou_vehicle,
            Group::Person => self.iou_person,
        }
    }
}

impl Default for MatchConfig {
    fn default() -> Self {
        Self::new(Protocol::Kitti, 0.5)
    }
}

/// One ground-truth label after matching.
#[derive(Debug, Clone, PartialEq)]
pub struct GtMatch {
    pub group: Group,
    pub distance_m: f32,
    pub bin: usize,
    /// See [`difficulty_of`].
    pub difficulty: Option<usize>,
    /// Index of the matched detection in the frame's detection list.
    pub matched_by: Option<usize>,
}

/// What became of one evaluated detection.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Matched the label with this index in [`FrameMatch::gt`].
    True(usize),
    False,
    /// Mostly inside a DontCare region (protocol `kitti`): neither true nor false.
    Ignored,
}

/// One evaluated detection (a mapped class) after matching.
#[derive(Debug, Clone, PartialEq)]
pub struct DetMatch {
    /// Index in the frame's detection list.
    pub index: usize,
    pub group: Group,
    pub score: f32,
    pub height_px: f32,
    /// Bin of the detection's own distance estimate (`None` without one).
    pub bin: Option<usize>,
    pub outcome: Outcome,
}

/// One frame's matching.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FrameMatch {
    pub gt: Vec<GtMatch>,
    /// Evaluated detections, highest score first.
    pub dets: Vec<DetMatch>,
}

/// Counts for one frame or summed over many.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct Counts {
    /// Ground-truth objects per bin.
    pub gt: [usize; 4],
    /// True detections per bin (by the matched label's distance).
    pub tp: [usize; 4],
    /// Detections matching no label.
    pub fp: usize,
    /// Detections ignored (mostly inside DontCare).
    pub ignored: usize,
    pub frames: usize,
}

impl Counts {
    pub fn add(&mut self, o: &Counts) {
        for i in 0..4 {
            self.gt[i] += o.gt[i];
            self.tp[i] += o.tp[i];
        }
        self.fp += o.fp;
        self.ignored += o.ignored;
        self.frames += o.frames;
    }
    /// True detections at or beyond `min_m` metres (by bin lower edge).
    pub fn tp_from(&self, min_m: f32) -> usize {
        (0..4).filter(|&i| BIN_EDGES[i] >= min_m).map(|i| self.tp[i]).sum()
    }
}

impl FrameMatch {
    pub fn counts(&self) -> Counts {
        let mut c = Counts {
            frames: 1,
            ..Default::default()
        };
        for g in &self.gt {
            c.gt[g.bin] += 1;
        }
        for d in &self.dets {
            match d.outcome {
                Outcome::True(i) => c.tp[self.gt[i].bin] += 1,
                Outcome::False => c.fp += 1,
                Outcome::Ignored => c.ignored += 1,
            }
        }
        c
    }
}

/// Matches one frame's detections against its labels.
pub fn match_detections(dets: &[Detection], labels: &[KittiLabel], cfg: &MatchConfig) -> FrameMatch {
    let gts: Vec<(&KittiLabel, Group)> = labels
        .iter()
        .filter_map(|l| kitti_group(&l.class, cfg.protocol).map(|g| (l, g)))
        .collect();
    let dontcare: Vec<BBox> = labels.iter().filter(|l| l.class == "DontCare").map(|l| l.bbox).collect();
    let mut gt: Vec<GtMatch> = gts
        .iter()
        .map(|(l, g)| GtMatch {
            group: *g,
            distance_m: l.distance_m(),
            bin: bin_of(l.distance_m()),
            difficulty: difficulty_of(l),
            matched_by: None,
        })
        .collect();
    let mut order: Vec<(usize, Group)> = dets
        .iter()
        .enumerate()
        .filter_map(|(i, d)| detection_group(&d.class_name).map(|g| (i, g)))
        .collect();
    order.sort_by(|a, b| dets[b.0].score.total_cmp(&dets[a.0].score));
    let mut out = Vec::with_capacity(order.len());
    for (index, group) in order {
        let d = &dets[index];
        let mut best: Option<(usize, f32)> = None;
        for (i, (l, lg)) in gts.iter().enumerate() {
            if gt[i].matched_by.is_some() || *lg != group {
                continue;
            }
            let iou = d.bbox.iou(&l.bbox);
            if iou >= cfg.iou(group) && best.is_none_or(|(_, b)| iou > b) {
                best = Some((i, iou));
            }
        }
        let outcome = match best {
            Some((i, _)) => {
                gt[i].matched_by = Some(index);
                Outcome::True(i)
            }
            None if cfg.protocol != Protocol::Reference && dontcare.iter().any(|dc| d.bbox.intersection(dc) >= 0.5 * d.bbox.area()) => {
                Outcome::Ignored
            }
            None => Outcome::False,
        };
        out.push(DetMatch {
            index,
            group,
            score: d.score,
            height_px: d.bbox.height(),
            bin: d.distance_m.map(bin_of),
            outcome,
        });
    }
    FrameMatch { gt, dets: out }
}

/// [`match_detections`], counted.
pub fn match_frame(dets: &[Detection], labels: &[KittiLabel], cfg: &MatchConfig) -> Counts {
    match_detections(dets, labels, cfg).counts()
}

/// AP with 40 recall points: the mean over r = 1/40 … 40/40 of the highest precision reached at
/// a recall ≥ r, detections ranked by score. `None` without ground truth.
pub fn ap40(scored: &[(f32, bool)], positives: usize) -> Option<f64> {
    if positives == 0 {
        return None;
    }
    let mut ranked = scored.to_vec();
    ranked.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut curve = Vec::with_capacity(ranked.len());
    let (mut tp, mut n) = (0usize, 0usize);
    for (_, t) in ranked {
        n += 1;
        tp += usize::from(t);
        curve.push((tp as f64 / positives as f64, tp as f64 / n as f64));
    }
    // Best precision at recall ≥ r, from the right.
    let mut best = 0.0f64;
    for p in curve.iter_mut().rev() {
        best = best.max(p.1);
        p.1 = best;
    }
    let sum: f64 = (1..=40)
        .map(|k| {
            let r = f64::from(k) / 40.0;
            curve.iter().find(|(rc, _)| *rc >= r - 1e-9).map_or(0.0, |p| p.1)
        })
        .sum();
    Some(sum / 40.0)
}

/// One slice of the evaluation being accumulated.
#[derive(Debug, Clone, Default)]
struct Slice {
    positives: usize,
    /// (score, true?) of the slice's counted detections.
    scored: Vec<(f32, bool)>,
    ignored: usize,
}

impl Slice {
    fn push(&mut self, score: f32, tp: bool) {
        self.scored.push((score, tp));
    }
    fn stats(&self, name: &str, frames: usize) -> SliceStats {
        let tp = self.scored.iter().filter(|s| s.1).count();
        let fp = self.scored.len() - tp;
        let ratio = |a: usize, b: usize| (b > 0).then(|| a as f64 / b as f64);
        SliceStats {
            name: name.to_string(),
            gt: self.positives,
            tp,
            fp,
            ignored: self.ignored,
            recall: ratio(tp, self.positives),
            precision: ratio(tp, tp + fp),
            fp_per_frame: fp as f64 / frames.max(1) as f64,
            ap40: ap40(&self.scored, self.positives),
        }
    }
}

/// The figures of one slice.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SliceStats {
    pub name: String,
    /// Ground-truth objects.
    pub gt: usize,
    /// True detections.
    pub tp: usize,
    /// False detections.
    pub fp: usize,
    /// Detections neither true nor false here (DontCare; other bin's or difficulty's labels).
    pub ignored: usize,
    pub recall: Option<f64>,
    pub precision: Option<f64>,
    pub fp_per_frame: f64,
    pub ap40: Option<f64>,
}

/// Everything one matching configuration gives over a run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalSummary {
    pub frames: usize,
    pub iou_vehicle: f32,
    pub iou_person: f32,
    /// One per distance bin, in [`BIN_NAMES`] order.
    pub bins: Vec<SliceStats>,
    pub all: SliceStats,
    /// Easy, moderate, hard.
    pub difficulty: Vec<SliceStats>,
    /// Per group (vehicle, person), all distances.
    pub groups: Vec<SliceStats>,
    /// False detections without a distance estimate (counted in `all` only).
    pub fp_without_distance: usize,
}

/// Accumulates frames' matchings into bins, difficulties and groups.
#[derive(Debug, Clone)]
pub struct Evaluator {
    cfg: MatchConfig,
    frames: usize,
    bins: [Slice; 4],
    all: Slice,
    difficulty: [Slice; 3],
    groups: [Slice; 2],
    fp_without_distance: usize,
}

impl Evaluator {
    pub fn new(cfg: MatchConfig) -> Self {
        Self {
            cfg,
            frames: 0,
            bins: Default::default(),
            all: Slice::default(),
            difficulty: Default::default(),
            groups: Default::default(),
            fp_without_distance: 0,
        }
    }

    pub fn config(&self) -> &MatchConfig {
        &self.cfg
    }

    /// Matches one frame and adds it; returns the matching.
    pub fn add_frame(&mut self, dets: &[Detection], labels: &[KittiLabel]) -> FrameMatch {
        let m = match_detections(dets, labels, &self.cfg);
        self.add(&m);
        m
    }

    /// Adds one frame's matching.
    pub fn add(&mut self, m: &FrameMatch) {
        self.frames += 1;
        let gidx = |g: Group| Group::ALL.iter().position(|x| *x == g).unwrap_or(0);
        for g in &m.gt {
            self.all.positives += 1;
            self.bins[g.bin].positives += 1;
            self.groups[gidx(g.group)].positives += 1;
            for (l, s) in self.difficulty.iter_mut().enumerate() {
                s.positives += usize::from(g.difficulty.is_some_and(|e| e <= l));
            }
        }
        for d in &m.dets {
            let group = &mut self.groups[gidx(d.group)];
            match d.outcome {
                Outcome::Ignored => {
                    self.all.ignored += 1;
                    group.ignored += 1;
                    if let Some(b) = d.bin {
                        self.bins[b].ignored += 1;
                    }
                    for s in &mut self.difficulty {
                        s.ignored += 1;
                    }
                }
                Outcome::True(i) => {
                    let g = &m.gt[i];
                    self.all.push(d.score, true);
                    group.push(d.score, true);
                    self.bins[g.bin].push(d.score, true);
                    for (l, s) in self.difficulty.iter_mut().enumerate() {
                        if g.difficulty.is_some_and(|e| e <= l) {
                            s.push(d.score, true);
                        } else {
                            s.ignored += 1;
                        }
                    }
                }
                Outcome::False => {
                    self.all.push(d.score, false);
                    group.push(d.score, false);
                    match d.bin {
                        Some(b) => self.bins[b].push(d.score, false),
                        None => self.fp_without_distance += 1,
                    }
                    for (s, diff) in self.difficulty.iter_mut().zip(DIFFICULTIES) {
                        if d.height_px >= diff.min_height_px {
                            s.push(d.score, false);
                        } else {
                            s.ignored += 1;
                        }
                    }
                }
            }
        }
    }

    pub fn summary(&self) -> EvalSummary {
        let f = self.frames;
        EvalSummary {
            frames: f,
            iou_vehicle: self.cfg.iou_vehicle,
            iou_person: self.cfg.iou_person,
            bins: self.bins.iter().zip(BIN_NAMES).map(|(s, n)| s.stats(n, f)).collect(),
            all: self.all.stats("all", f),
            difficulty: self.difficulty.iter().zip(DIFFICULTIES).map(|(s, d)| s.stats(d.name, f)).collect(),
            groups: self.groups.iter().zip(Group::ALL).map(|(s, g)| s.stats(g.as_str(), f)).collect(),
            fp_without_distance: self.fp_without_distance,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::Branch;

    fn label(class: &str, b: [f32; 4], z: f32) -> KittiLabel {
        KittiLabel {
            class: class.into(),
            truncated: 0.0,
            occluded: 0,
            bbox: BBox::new(b[0], b[1], b[2], b[3]),
            location: [0.0, 0.0, z],
        }
    }
    fn det(class: &str, b: [f32; 4], s: f32) -> Detection {
        Detection {
            bbox: BBox::new(b[0], b[1], b[2], b[3]),
            score: s,
            class_id: 0,
            class_name: class.into(),
            distance_m: None,
            branch: Branch::Near,
            track: None,
        }
    }
    fn at(mut d: Detection, z: f32) -> Detection {
        d.distance_m = Some(z);
        d
    }

    #[test]
    fn greedy_matching_by_bin() {
        let labels = vec![
            label("Car", [0., 0., 10., 10.], 20.0),
            label("Car", [100., 0., 110., 10.], 60.0),
            label("Pedestrian", [200., 0., 205., 15.], 35.0),
            label("DontCare", [300., 0., 340., 40.], 0.0),
        ];
        let dets = vec![
            det("car", [0., 0., 10., 10.], 0.9),
            det("truck", [0., 0., 10., 9.], 0.8),          // duplicate of the first: false
            det("car", [101., 0., 110., 10.], 0.7),        // 60 m car
            det("car", [200., 0., 205., 15.], 0.6),        // wrong group for a pedestrian: false
            det("car", [305., 5., 330., 30.], 0.5),        // inside DontCare
            det("traffic light", [0., 0., 10., 10.], 0.9), // unmapped class: not counted
        ];
        let reference = MatchConfig::new(Protocol::Reference, 0.5);
        let c = match_frame(&dets, &labels, &reference);
        assert_eq!(c.gt, [1, 1, 1, 0]);
        assert_eq!(c.tp, [1, 0, 1, 0]);
        assert_eq!((c.fp, c.ignored), (3, 0));
        assert_eq!(c.tp_from(30.0), 1);
        let c = match_frame(&dets, &labels, &MatchConfig::default());
        assert_eq!(c.tp, [1, 0, 1, 0]);
        assert_eq!((c.fp, c.ignored), (2, 1));
    }

    #[test]
    fn the_highest_score_takes_the_best_overlap_first() {
        // Two cars side by side; the 0.9 detection overlaps both but the second more.
        let labels = vec![label("Car", [0., 0., 10., 10.], 10.0), label("Car", [4., 0., 14., 10.], 10.0)];
        let dets = vec![det("car", [0., 0., 10., 10.], 0.5), det("car", [3., 0., 13., 10.], 0.9)];
        let m = match_detections(&dets, &labels, &MatchConfig::default());
        // 0.9: IoU 7/13 = 0.54 with the first, 9/11 = 0.82 with the second → the second.
        assert_eq!(m.dets[0].index, 1);
        assert_eq!(m.dets[0].outcome, Outcome::True(1));
        // 0.5: the first is still free, IoU 1.
        assert_eq!(m.dets[1].outcome, Outcome::True(0));
        assert_eq!(m.gt[0].matched_by, Some(0));
        assert_eq!(m.gt[1].matched_by, Some(1));
    }

    #[test]
    fn misc_and_iou_thresholds_follow_the_protocol() {
        let labels = vec![label("Misc", [0., 0., 10., 10.], 10.0), label("Car", [20., 0., 30., 10.], 40.0)];
        // IoU with the car: 8·10 / (10·10) = 0.8 → true at 0.5 and at 0.7; a 6-wide box: 0.6.
        let dets = vec![det("car", [0., 0., 10., 10.], 0.9), det("car", [21., 0., 29., 10.], 0.8)];
        let kitti = match_frame(&dets, &labels, &MatchConfig::default());
        assert_eq!((kitti.gt, kitti.tp, kitti.fp), ([0, 1, 0, 0], [0, 1, 0, 0], 1));
        let reference = match_frame(&dets, &labels, &MatchConfig::new(Protocol::Reference, 0.5));
        assert_eq!((reference.gt, reference.tp, reference.fp), ([1, 1, 0, 0], [1, 1, 0, 0], 0));
        let narrow = vec![det("car", [22., 0., 28., 10.], 0.8)];
        assert_eq!(match_frame(&narrow, &labels, &MatchConfig::default()).tp, [0, 1, 0, 0]);
        assert_eq!(
            match_frame(&narrow, &labels, &MatchConfig::kitti_iou(Protocol::Kitti)).tp,
            [0, 0, 0, 0]
        );
        // Persons keep 0.5 under KITTI's thresholds.
        let ped = vec![label("Pedestrian", [0., 0., 10., 20.], 12.0)];
        let p = vec![det("person", [0., 0., 6., 20.], 0.7)];
        assert_eq!(match_frame(&p, &ped, &MatchConfig::kitti_iou(Protocol::Kitti)).tp, [1, 0, 0, 0]);
    }

    #[test]
    fn ap40_on_a_hand_made_ranking() {
        // 4 positives; ranked T F T F T: (recall, precision) = (.25, 1) (.25, .5) (.5, .667) (.5, .5) (.75, .6).
        // Interpolated: r ≤ .25 → 1 (10 points), r ≤ .5 → 2/3 (10), r ≤ .75 → .6 (10), r > .75 → 0 (10).
        let s = [(0.9, true), (0.8, false), (0.7, true), (0.6, false), (0.5, true)];
        let ap = ap40(&s, 4).unwrap();
        assert!((ap - 17.0 / 30.0).abs() < 1e-12, "{ap}");
        // Order of the input does not matter; the ranking does.
        let mut r = s;
        r.reverse();
        assert_eq!(ap40(&r, 4), Some(ap));
        // Perfect detection: 1; nothing found: 0; no ground truth: undefined.
        assert_eq!(ap40(&[(0.5, true), (0.4, true)], 2), Some(1.0));
        assert_eq!(ap40(&[(0.5, false)], 3), Some(0.0));
        assert_eq!(ap40(&[(0.5, false)], 0), None);
        // 3 positives, one found first: recall 1/3 covers r = 1/40 … 13/40.
        let ap = ap40(&[(0.9, true), (0.1, false)], 3).unwrap();
        assert!((ap - 13.0 / 40.0).abs() < 1e-12, "{ap}");
    }

    #[test]
    fn difficulty_levels() {
        let mut l = label("Car", [0., 0., 10., 45.], 10.0);
        assert_eq!(difficulty_of(&l), Some(0));
        l.occluded = 1;
        assert_eq!(difficulty_of(&l), Some(1));
        l.truncated = 0.4;
        assert_eq!(difficulty_of(&l), Some(2));
        l.bbox = BBox::new(0., 0., 10., 24.);
        assert_eq!(difficulty_of(&l), None);
        let mut l = label("Car", [0., 0., 10., 30.], 10.0);
        assert_eq!(difficulty_of(&l), Some(1)); // 30 px: too short for easy
        l.occluded = 3;
        assert_eq!(difficulty_of(&l), None);
    }

    #[test]
    fn evaluator_slices_by_bin_difficulty_and_group() {
        let mut truncated = label("Car", [100., 0., 130., 30.], 60.0);
        truncated.truncated = 0.6; // no difficulty
        let labels = vec![
            label("Car", [0., 0., 50., 50.], 20.0),           // easy, 0-30
            label("Pedestrian", [200., 0., 210., 30.], 40.0), // moderate, 30-50
            truncated,                                        // 50-100
            label("DontCare", [400., 0., 500., 100.], 0.0),
        ];
        let dets = vec![
            at(det("car", [0., 0., 50., 50.], 0.9), 21.0),
            at(det("person", [200., 0., 210., 30.], 0.8), 39.0),
            at(det("car", [100., 0., 130., 30.], 0.7), 61.0),
            at(det("car", [300., 0., 330., 30.], 0.6), 45.0),  // false, 30 px tall, at 45 m
            det("car", [600., 0., 610., 10.], 0.5),            // false, 10 px, no distance
            at(det("car", [410., 10., 450., 50.], 0.4), 80.0), // DontCare: ignored
        ];
        let mut e = Evaluator::new(MatchConfig::default());
        let m = e.add_frame(&dets, &labels);
        assert_eq!(m.dets.iter().filter(|d| d.outcome == Outcome::False).count(), 2);
        e.add_frame(&[], &[]);
        let s = e.summary();
        assert_eq!(s.frames, 2);
        let row = |x: &SliceStats| (x.gt, x.tp, x.fp, x.ignored);
        assert_eq!(row(&s.all), (3, 3, 2, 1));
        assert_eq!(s.all.fp_per_frame, 1.0);
        assert_eq!(s.all.precision, Some(0.6));
        assert_eq!(s.all.recall, Some(1.0));
        // Ranked T T T F F with 3 positives: every recall point reached at precision 1.
        assert_eq!(s.all.ap40, Some(1.0));
        assert_eq!(row(&s.bins[0]), (1, 1, 0, 0));
        assert_eq!(row(&s.bins[1]), (1, 1, 1, 0)); // the 45 m false detection lands here
        assert_eq!(s.bins[1].ap40, Some(1.0));
        assert_eq!(s.bins[1].precision, Some(0.5));
        assert_eq!(row(&s.bins[2]), (1, 1, 0, 1)); // the DontCare one (80 m) is ignored here
        assert_eq!(row(&s.bins[3]), (0, 0, 0, 0));
        assert_eq!(s.bins[3].ap40, None);
        assert_eq!(s.fp_without_distance, 1);
        // Easy: the car; the person (moderate) and the truncated car are ignored, and the false
        // detections are under 40 px. Moderate and hard: car + person; the 10 px false one ignored.
        assert_eq!(row(&s.difficulty[0]), (1, 1, 0, 5));
        assert_eq!(row(&s.difficulty[1]), (2, 2, 1, 3));
        assert_eq!(row(&s.difficulty[2]), (2, 2, 1, 3));
        assert_eq!(row(&s.groups[0]), (2, 2, 2, 1));
        assert_eq!(row(&s.groups[1]), (1, 1, 0, 0));
    }

    #[test]
    fn bins() {
        assert_eq!(bin_of(0.0), 0);
        assert_eq!(bin_of(29.9), 0);
        assert_eq!(bin_of(30.0), 1);
        assert_eq!(bin_of(50.0), 2);
        assert_eq!(bin_of(150.0), 3);
    }
}
