//! Stage 5 — fusion of the near and far branches into one list with distances.
//!
//! Far-branch boxes arrive already mapped to frame coordinates, each with the magnification of
//! its crop and whether it touches an edge of its crop that the frame goes on beyond (`cut`).
//! In order:
//!
//! 1. **Scores on one scale.** A far box's score is mapped through the monotone table fitted for
//!    its magnification (`score_calibration`, `far_x<m>`: far score → the near branch's score for
//!    the same object, fitted on unlabelled drives by `farsight calibrate`), so a magnified crop's
//!    confidence ranks against the near branch's. The pipeline picks the table for the loaded
//!    detectors (module `pipeline::score_tables`; shipped for the set-up's models).
//! 2. **Distances.** Every box gets `distance_m`, a robust median of the depth inside its core.
//!    Far boxes whose pixel height cannot match their class's height at that distance
//!    (`h_px ≈ fy·H/Z`, a tolerance growing with Z because stereo depth error grows with Z²) are
//!    dropped, and so are far boxes that cannot stand on the road (`ground_contact`: a box `h` px
//!    tall of class height `H` ends `hc·h/H` px below the horizon, `hc` the camera height).
//! 3. **One object, one box.** Two boxes are the same object when their classes are in one
//!    `merge_classes` group (car, truck and bus: one vehicle) or equal, and their distances agree
//!    within the depth tolerance (when both are known). A far box mostly inside a near box of the
//!    same object is a part of it and adds nothing (`far_inside_near`); a cut box mostly inside a
//!    whole box of the same object is that object's part (`demote_cut`).
//! 4. **Merge.** Class-group-aware NMS (or SAHI's GREEDYNMM with IOS) in order of score — cut
//!    boxes after every whole one, so a cut-off box never wins over a whole one.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::frame::region::{median, RoadBand};
use crate::frame::Scored;
use crate::frame::{BBox, Branch, Calibration, DepthMap, Detection};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FusionConfig {
    /// `nms` (class-aware non-maximum suppression) or `greedy_nmm` (SAHI's greedy non-maximum merging).
    pub merge: String,
    /// `iou` or `ios` (intersection over the smaller box), the overlap measure of the merge.
    pub match_metric: String,
    /// Overlap above which two boxes of one object are the same detection; also what "mostly
    /// inside" means for parts (intersection over the part's area).
    pub match_threshold: f32,
    /// Side fraction of the central region whose depth gives a box's distance (0.5 = the middle half).
    pub depth_core: f32,
    /// Drop far-branch boxes whose height disagrees with their distance.
    pub depth_consistency: bool,
    /// Apply `depth_consistency` and `ground_contact` to the near branch's boxes too, but for
    /// boxes touching the frame's top or bottom (objects cut there are shorter than their class).
    pub check_near_boxes: bool,
    /// Drop far-branch boxes that cannot stand on the road: a road user of class height `H`
    /// whose box is `h` px tall has its bottom `hc·h/H` px below the horizon (camera height
    /// `hc`), within the road band's margin for pitch and slopes — no depth needed.
    pub ground_contact: bool,
    /// Base relative tolerance of the height check (and of "distances agree").
    pub height_tolerance: f32,
    /// Disparity noise assumed for the tolerance's growth with distance, pixels
    /// (relative depth error = Z·σ_d/(f·b)).
    pub disparity_sigma_px: f32,
    /// Physical height range per class, metres: `class = [min, max]`.
    pub class_heights: BTreeMap<String, [f32; 2]>,
    /// Classes that name one kind of object, merged as one (the detector's car/truck/bus for one
    /// vehicle); the kept box has the class of the best-ranked.
    pub merge_classes: Vec<Vec<String>>,
    /// A far box mostly inside a near box of the same object adds no detection.
    pub far_inside_near: bool,
    /// Boxes touching an inner crop edge rank after every whole box, and are dropped when mostly
    /// inside a whole box of the same object.
    pub demote_cut: bool,
    /// Per far-branch magnification (`far_x1`, `far_x2`, `far_x4`): a monotone table of
    /// `[far score, near score]` points, linear between them and flat beyond; a missing key
    /// leaves that magnification's scores as they are. Set inline, it applies whatever the
    /// models; empty, the pipeline fills it from `score_table`.
    pub score_calibration: BTreeMap<String, Vec<[f32; 2]>>,
    /// Where the tables come from when `score_calibration` is empty: `""` = the shipped tables
    /// for the loaded detectors (keyed by their models' hashes, `config/score_tables.toml`),
    /// `"none"` = no table, or a file written by `farsight calibrate --out` (module
    /// `pipeline::score_tables`).
    pub score_table: String,
}

impl Default for FusionConfig {
    fn default() -> Self {
        let class_heights = [
            ("person", [1.0, 2.1]),
            ("bicycle", [0.9, 2.1]),
            ("car", [1.2, 2.1]),
            ("motorcycle", [1.0, 1.9]),
            ("bus", [2.5, 4.2]),
            ("truck", [1.8, 4.5]),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        Self {
            merge: "nms".into(),
            match_metric: "iou".into(),
            match_threshold: 0.5,
            depth_core: 0.5,
            depth_consistency: true,
            check_near_boxes: true,
            ground_contact: true,
            height_tolerance: 0.4,
            disparity_sigma_px: 0.5,
            class_heights,
            merge_classes: vec![vec!["car".into(), "truck".into(), "bus".into()]],
            far_inside_near: true,
            demote_cut: true,
            score_calibration: BTreeMap::new(),
            score_table: String::new(),
        }
    }
}

impl FusionConfig {
    /// SAHI's own postprocess: `merge` with `metric` at `threshold`, class-aware, nothing else
    /// (no score tables, no class groups, no height check, no cut or part rules).
    pub fn sahi(base: &FusionConfig, merge: &str, metric: &str, threshold: f32) -> FusionConfig {
        FusionConfig {
            merge: merge.into(),
            match_metric: metric.into(),
            match_threshold: threshold,
            depth_consistency: false,
            ground_contact: false,
            merge_classes: Vec::new(),
            far_inside_near: false,
            demote_cut: false,
            score_calibration: BTreeMap::new(),
            ..base.clone()
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum FusionError {
    #[error("fusion.{field}: {detail}")]
    Config { field: &'static str, detail: String },
}

/// How overlapping boxes are merged.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Merge {
    Nms,
    GreedyNmm,
}

/// Overlap measure.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Metric {
    Iou,
    Ios,
}

impl Metric {
    fn of(&self, a: &BBox, b: &BBox) -> f32 {
        match self {
            Metric::Iou => a.iou(b),
            Metric::Ios => a.ios(b),
        }
    }
}

/// A box from one branch with its class name, before fusion.
#[derive(Debug, Clone)]
pub struct BranchBox {
    pub scored: Scored,
    pub class_name: String,
    pub branch: Branch,
    /// Magnification of the crop it was found in; 0 = a whole-frame pass.
    pub magnification: u32,
    /// It touches an edge of its crop that is not an edge of the frame.
    pub cut: bool,
}

/// A monotone piecewise-linear score map.
#[derive(Debug, Clone, PartialEq)]
pub struct ScoreMap {
    points: Vec<[f32; 2]>,
}

impl ScoreMap {
    /// Checks the points: x strictly increasing, y non-decreasing, both within 0..=1.
    pub fn new(points: &[[f32; 2]]) -> Result<Self, String> {
        if points.is_empty() {
            return Err("needs at least one [far, near] point".into());
        }
        for p in points {
            if !(0.0..=1.0).contains(&p[0]) || !(0.0..=1.0).contains(&p[1]) {
                return Err(format!("point {p:?} lies outside 0..=1"));
            }
        }
        for w in points.windows(2) {
            if w[1][0] <= w[0][0] || w[1][1] < w[0][1] {
                return Err(format!(
                    "points {:?} → {:?} are not monotone (x increasing, y not decreasing)",
                    w[0], w[1]
                ));
            }
        }
        Ok(Self { points: points.to_vec() })
    }

    /// The mapped score: linear between points, flat beyond the ends.
    pub fn apply(&self, x: f32) -> f32 {
        let p = &self.points;
        let (first, last) = (p[0], p[p.len() - 1]);
        if x <= first[0] {
            return first[1];
        }
        if x >= last[0] {
            return last[1];
        }
        let i = p.partition_point(|q| q[0] <= x);
        let (a, b) = (p[i - 1], p[i]);
        a[1] + (b[1] - a[1]) * (x - a[0]) / (b[0] - a[0])
    }
}

/// The `score_calibration` key of far boxes at magnification `m`.
pub fn calibration_key(m: u32) -> String {
    format!("far_x{m}")
}

#[derive(Debug, Clone)]
pub struct Fusion {
    cfg: FusionConfig,
    merge: Merge,
    metric: Metric,
    maps: BTreeMap<u32, ScoreMap>,
    groups: BTreeMap<String, usize>,
    road: Option<RoadBand>,
}

/// A detection during fusion, with what the rules need.
#[derive(Debug, Clone)]
struct Candidate {
    det: Detection,
    cut: bool,
    /// Class group (classes of one `merge_classes` list share one).
    group: Group,
}

#[derive(Debug, Clone, PartialEq, Eq)]
enum Group {
    Listed(usize),
    Class(u32),
}

impl Fusion {
    pub fn new(cfg: &FusionConfig) -> Result<Self, FusionError> {
        let err = |field: &'static str, detail: String| FusionError::Config { field, detail };
        let merge = match cfg.merge.as_str() {
            "nms" => Merge::Nms,
            "greedy_nmm" => Merge::GreedyNmm,
            o => return Err(err("merge", format!("unknown {o:?} (nms, greedy_nmm)"))),
        };
        let metric = match cfg.match_metric.as_str() {
            "iou" => Metric::Iou,
            "ios" => Metric::Ios,
            o => return Err(err("match_metric", format!("unknown {o:?} (iou, ios)"))),
        };
        if !(0.0..=1.0).contains(&cfg.match_threshold) {
            return Err(err("match_threshold", "must be within 0..=1".into()));
        }
        if !(cfg.depth_core > 0.0 && cfg.depth_core <= 1.0) {
            return Err(err("depth_core", "must be within (0, 1]".into()));
        }
        for (k, [lo, hi]) in &cfg.class_heights {
            if !(*lo > 0.0 && hi >= lo) {
                return Err(err("class_heights", format!("{k}: need 0 < min <= max")));
            }
        }
        let mut maps = BTreeMap::new();
        for (k, points) in &cfg.score_calibration {
            let m = k
                .strip_prefix("far_x")
                .and_then(|m| m.parse::<u32>().ok())
                .filter(|m| *m >= 1)
                .ok_or_else(|| {
                    err(
                        "score_calibration",
                        format!("key {k:?}: expected far_x<magnification>, e.g. far_x2"),
                    )
                })?;
            let map = ScoreMap::new(points).map_err(|e| err("score_calibration", format!("{k}: {e}")))?;
            maps.insert(m, map);
        }
        let mut groups = BTreeMap::new();
        for (i, g) in cfg.merge_classes.iter().enumerate() {
            for c in g {
                if groups.insert(c.clone(), i).is_some() {
                    return Err(err("merge_classes", format!("class {c:?} is in two groups")));
                }
            }
        }
        Ok(Self {
            cfg: cfg.clone(),
            merge,
            metric,
            maps,
            groups,
            road: None,
        })
    }

    /// The road's geometry for `ground_contact` (without it the check is skipped).
    pub fn with_road(mut self, road: RoadBand) -> Self {
        self.road = Some(road);
        self
    }

    pub fn config(&self) -> &FusionConfig {
        &self.cfg
    }

    /// A far box's score on the near branch's scale (magnification `m`; 0 = a whole-frame pass).
    pub fn calibrated(&self, branch: Branch, m: u32, score: f32) -> f32 {
        match (branch, self.maps.get(&m)) {
            (Branch::Far, Some(map)) if m > 0 => map.apply(score),
            _ => score,
        }
    }

    /// Fuses branch boxes into the final list (sorted by score).
    pub fn fuse(&self, boxes: Vec<BranchBox>, depth: Option<&DepthMap>, calib: &Calibration) -> Vec<Detection> {
        self.fuse_far_from(boxes, depth, calib, None)
    }

    /// [`Fusion::fuse`] for a frame whose far field starts at `far_from_m`: a far box measured
    /// nearer than that (beyond twice the stereo depth error there) is in the near branch's
    /// reliable range, where the near branch saw the object whole and did not find it — it is
    /// dropped.
    pub fn fuse_far_from(
        &self,
        boxes: Vec<BranchBox>,
        depth: Option<&DepthMap>,
        calib: &Calibration,
        far_from_m: Option<f32>,
    ) -> Vec<Detection> {
        let mut cands: Vec<Candidate> = boxes
            .into_iter()
            .map(|b| Candidate {
                group: self.group_of(&b.class_name, b.scored.class_id),
                cut: b.cut && self.cfg.demote_cut,
                det: Detection {
                    bbox: b.scored.bbox,
                    score: self.calibrated(b.branch, b.magnification, b.scored.score),
                    class_id: b.scored.class_id,
                    class_name: b.class_name,
                    distance_m: depth.and_then(|d| box_distance(d, &b.scored.bbox, self.cfg.depth_core)),
                    branch: b.branch,
                    track: None,
                },
            })
            .collect();
        // Which boxes the physical checks apply to: every far box; near boxes too with
        // `check_near_boxes`, but for those touching the frame's top or bottom (an object cut
        // there is shorter than its class; one cut at the left or right keeps its height).
        let frame_h = depth.map(|d| d.height() as f32);
        let checked = |c: &Candidate| {
            c.det.branch == Branch::Far
                || (self.cfg.check_near_boxes && frame_h.is_some_and(|h| c.det.bbox.y1 > 1.0 && c.det.bbox.y2 < h - 1.0))
        };
        if self.cfg.depth_consistency {
            cands.retain(|c| !checked(c) || self.height_consistent(&c.det, calib));
            if let Some(from) = far_from_m {
                let nearest = from * (1.0 - 2.0 * from * self.cfg.disparity_sigma_px / calib.focal_baseline() as f32).max(0.0);
                cands.retain(|c| c.det.branch != Branch::Far || c.det.distance_m.is_none_or(|z| z >= nearest));
            }
        }
        if self.cfg.ground_contact {
            cands.retain(|c| !checked(c) || self.on_the_road(&c.det, calib));
        }
        // Parts: far boxes mostly inside a near box of the same object, cut boxes mostly inside a
        // whole box of the same object.
        let thr = self.cfg.match_threshold;
        // A part is smaller than its whole: a box at least as large as the other is an object of
        // its own, however much of it the other covers (a van behind a car).
        let part_of = |part: &Candidate, whole: &Candidate| {
            part.group == whole.group
                && part.det.bbox.area() < whole.det.bbox.area()
                && part.det.bbox.intersection(&whole.det.bbox) > thr * part.det.bbox.area()
                && self.same_distance(&part.det, &whole.det, calib)
        };
        // A far box of an object the near branch has (overlapping its box by the match
        // threshold) adds nothing either: the near box stays, with its score.
        let duplicate = |far: &Candidate, near: &Candidate| {
            far.group == near.group && self.metric.of(&far.det.bbox, &near.det.bbox) > thr && self.same_distance(&far.det, &near.det, calib)
        };
        let drop: Vec<bool> = cands
            .iter()
            .enumerate()
            .map(|(i, c)| {
                cands.iter().enumerate().any(|(j, o)| {
                    i != j
                        && ((self.cfg.far_inside_near
                            && c.det.branch == Branch::Far
                            && o.det.branch == Branch::Near
                            && (part_of(c, o) || duplicate(c, o)))
                            || (c.cut && !o.cut && part_of(c, o)))
                })
            })
            .collect();
        let cands: Vec<Candidate> = cands.into_iter().zip(drop).filter(|(_, d)| !d).map(|(c, _)| c).collect();
        let merged = merge_ranked(cands, self.merge, self.metric, thr);
        // Distances of merged boxes are re-measured on the merged extent.
        merged
            .into_iter()
            .map(|mut d| {
                if self.merge == Merge::GreedyNmm {
                    d.distance_m = depth.and_then(|m| box_distance(m, &d.bbox, self.cfg.depth_core));
                }
                d
            })
            .collect()
    }

    /// The low-score boxes of a frame as the tracker's candidates: fused among themselves as
    /// [`Fusion::fuse_far_from`] fuses detections (distances, physical checks, parts, merging),
    /// then without those that overlap a fused detection of the same object (`detections`) by
    /// more than [`CANDIDATE_OVERLAP`]: a candidate is a box nothing else found.
    pub fn candidates(
        &self,
        boxes: Vec<BranchBox>,
        detections: &[Detection],
        depth: Option<&DepthMap>,
        calib: &Calibration,
        far_from_m: Option<f32>,
    ) -> Vec<Detection> {
        if boxes.is_empty() {
            return Vec::new();
        }
        self.fuse_far_from(boxes, depth, calib, far_from_m)
            .into_iter()
            .filter(|c| {
                let g = self.group_of(&c.class_name, c.class_id);
                !detections.iter().any(|d| {
                    self.group_of(&d.class_name, d.class_id) == g
                        && (c.bbox.iou(&d.bbox) > CANDIDATE_OVERLAP || c.bbox.intersection(&d.bbox) > 0.5 * c.bbox.area())
                })
            })
            .collect()
    }

    /// The far pass's yield: the far-branch detections of a fused list `fused` that are no
    /// near duplicates — no near box of `near` (the near branch's boxes before fusion) of the same
    /// object overlaps one by more than the match threshold (`match_metric`) or holds it mostly
    /// inside. Fusion already drops far parts of near boxes (`far_inside_near`) and cut boxes
    /// (`demote_cut`); this also leaves out a far box that won the merge over a near box of the
    /// same object (it finds nothing the near pass had not found).
    pub fn far_yield(&self, fused: &[Detection], near: &[BranchBox]) -> Vec<Detection> {
        let thr = self.cfg.match_threshold;
        fused
            .iter()
            .filter(|d| d.branch == Branch::Far)
            .filter(|d| {
                let g = self.group_of(&d.class_name, d.class_id);
                !near.iter().any(|n| {
                    n.branch == Branch::Near
                        && self.group_of(&n.class_name, n.scored.class_id) == g
                        && (self.metric.of(&d.bbox, &n.scored.bbox) > thr || d.bbox.intersection(&n.scored.bbox) > thr * d.bbox.area())
                })
            })
            .cloned()
            .collect()
    }

    fn group_of(&self, class_name: &str, class_id: u32) -> Group {
        self.groups.get(class_name).map_or(Group::Class(class_id), |&g| Group::Listed(g))
    }

    /// Both distances unknown, or within the relative depth tolerance of each other.
    fn same_distance(&self, a: &Detection, b: &Detection, calib: &Calibration) -> bool {
        let (Some(za), Some(zb)) = (a.distance_m, b.distance_m) else {
            return true;
        };
        let z = za.max(zb);
        (za - zb).abs() <= z * self.depth_tolerance(z, calib)
    }

    /// Relative tolerance of depth comparisons at `z`: the base tolerance plus twice the stereo
    /// depth error `Z·σ_d/(f·b)`.
    fn depth_tolerance(&self, z: f32, calib: &Calibration) -> f32 {
        self.cfg.height_tolerance + 2.0 * z * self.cfg.disparity_sigma_px / calib.focal_baseline() as f32
    }

    /// True when the box can be a road user of its class standing on the road (or when its class
    /// height or the road is unknown).
    pub fn on_the_road(&self, d: &Detection, calib: &Calibration) -> bool {
        let (Some(road), Some([lo, hi])) = (self.road, self.cfg.class_heights.get(&d.class_name)) else {
            return true;
        };
        let (h, below) = (d.bbox.height(), d.bbox.y2 - calib.cy as f32);
        let m = road.margin_px(calib.fy as f32);
        below >= road.camera_height_m * h / hi - m && below <= road.camera_height_m * h / lo + m
    }

    /// True when the box's pixel height can match its class's height at its distance (or when
    /// either is unknown).
    pub fn height_consistent(&self, d: &Detection, calib: &Calibration) -> bool {
        let (Some(z), Some([lo, hi])) = (d.distance_m, self.cfg.class_heights.get(&d.class_name)) else {
            return true;
        };
        let fy = calib.fy as f32;
        let tol = self.depth_tolerance(z, calib);
        let h = d.bbox.height();
        let min_px = fy * lo / z * (1.0 - tol).max(0.2);
        let max_px = fy * hi / z * (1.0 + tol);
        h >= min_px && h <= max_px
    }
}

/// A candidate overlapping a detection of the same object by more than this IoU (or lying
/// mostly inside it) is a second box of that object, not a candidate.
pub const CANDIDATE_OVERLAP: f32 = 0.3;

/// Robust distance of a box: the median of the known depth in its central `core` fraction, or in
/// the whole box when the core holds fewer than 3 samples (sparse depth such as lidar).
pub fn box_distance(depth: &DepthMap, b: &BBox, core: f32) -> Option<f32> {
    let collect = |bx: &BBox| {
        let mut v = Vec::new();
        let (x0, y0) = (bx.x1.floor().max(0.0) as i32, bx.y1.floor().max(0.0) as i32);
        let (x1, y1) = (bx.x2.ceil() as i32, bx.y2.ceil() as i32);
        let (x1, y1) = (x1.min(depth.width()), y1.min(depth.height()));
        for y in y0..y1 {
            for x in x0..x1 {
                if let Some(d) = depth.at(x, y) {
                    v.push(d);
                }
            }
        }
        v
    };
    let (cw, ch) = (b.width() * (1.0 - core) / 2.0, b.height() * (1.0 - core) / 2.0);
    let inner = BBox::new(b.x1 + cw, b.y1 + ch, b.x2 - cw, b.y2 - ch);
    let mut v = collect(&inner);
    if v.len() < 3 {
        v = collect(b);
    }
    median(&mut v)
}

/// Class-aware merge of detections: NMS keeps the best box of each group; GREEDYNMM (SAHI) grows the
/// best box to the union of the boxes it absorbs, keeping the best score.
pub fn merge_detections(dets: Vec<Detection>, merge: Merge, metric: Metric, thr: f32) -> Vec<Detection> {
    let cands = dets
        .into_iter()
        .map(|det| Candidate {
            group: Group::Class(det.class_id),
            cut: false,
            det,
        })
        .collect();
    merge_ranked(cands, merge, metric, thr)
}

/// Group-aware merge in rank order (whole boxes first, then by score); the result sorted by score.
fn merge_ranked(mut c: Vec<Candidate>, merge: Merge, metric: Metric, thr: f32) -> Vec<Detection> {
    c.sort_by(|a, b| a.cut.cmp(&b.cut).then(b.det.score.total_cmp(&a.det.score)));
    let mut used = vec![false; c.len()];
    let mut out = Vec::new();
    for i in 0..c.len() {
        if used[i] {
            continue;
        }
        used[i] = true;
        let mut keep = c[i].det.clone();
        for j in (i + 1)..c.len() {
            if used[j] || c[j].group != c[i].group {
                continue;
            }
            if metric.of(&c[i].det.bbox, &c[j].det.bbox) > thr {
                used[j] = true;
                if merge == Merge::GreedyNmm {
                    keep.bbox = keep.bbox.union_box(&c[j].det.bbox);
                }
            }
        }
        out.push(keep);
    }
    out.sort_by(|a, b| b.score.total_cmp(&a.score));
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::boxes::nms;
    use opencv::core::{Mat, CV_32F};
    use opencv::prelude::*;

    fn s(x1: f32, y1: f32, x2: f32, y2: f32, score: f32, c: u32) -> Scored {
        Scored {
            bbox: BBox::new(x1, y1, x2, y2),
            score,
            class_id: c,
        }
    }

    #[test]
    fn nms_is_class_aware() {
        let out = nms(
            vec![
                s(0., 0., 10., 10., 0.9, 0),
                s(1., 1., 10., 10., 0.8, 0),
                s(1., 1., 10., 10., 0.7, 1),
            ],
            0.5,
            true,
        );
        assert_eq!(out.len(), 2);
        assert_eq!(out[0].score, 0.9);
        assert_eq!(out[1].class_id, 1);
        assert_eq!(
            nms(vec![s(0., 0., 10., 10., 0.9, 0), s(1., 1., 10., 10., 0.7, 1)], 0.5, false).len(),
            1
        );
    }

    fn calib() -> Calibration {
        Calibration {
            fx: 721.5,
            fy: 721.5,
            cx: 609.6,
            cy: 172.9,
            baseline_m: 0.533,
            cx_right: None,
        }
    }

    fn det(h: f32, z: f32, branch: Branch) -> Detection {
        Detection {
            bbox: BBox::new(100.0, 100.0, 100.0 + h * 1.5, 100.0 + h),
            score: 0.5,
            class_id: 2,
            class_name: "car".into(),
            distance_m: Some(z),
            branch,
            track: None,
        }
    }

    #[test]
    fn height_check_keeps_plausible_cars_and_drops_implausible() {
        let f = Fusion::new(&FusionConfig::default()).unwrap();
        // A 1.5 m car at 60 m is ~18 px tall.
        assert!(f.height_consistent(&det(18.0, 60.0, Branch::Far), &calib()));
        // 80 px at 60 m would be a 6.7 m tall car.
        assert!(!f.height_consistent(&det(80.0, 60.0, Branch::Far), &calib()));
        // A near car (8 m) seen as a 20 px fragment in a tile is implausible.
        assert!(!f.height_consistent(&det(20.0, 8.0, Branch::Far), &calib()));
        // Fusion only filters the far branch.
        let out = f.fuse(
            vec![bb(s(0., 0., 120., 80., 0.9, 2), "car", Branch::Near, 0, false)],
            None,
            &calib(),
        );
        assert_eq!(out.len(), 1);
    }

    #[test]
    fn far_yield_leaves_out_near_duplicates() {
        // Without the part rule, a far box on a near one goes to the merge, and may win it.
        let f = Fusion::new(&FusionConfig {
            far_inside_near: false,
            ..Default::default()
        })
        .unwrap();
        let near = vec![
            bb(s(0., 0., 120., 80., 0.4, 2), "car", Branch::Near, 0, false),
            bb(s(400., 150., 430., 170., 0.5, 0), "person", Branch::Near, 0, false),
        ];
        let far = vec![
            // The same car as the near box, scored higher: it wins the merge, yet adds nothing.
            bb(s(2., 1., 121., 80., 0.9, 2), "car", Branch::Far, 2, false),
            // A truck on the near car: the same object (car/truck/bus are one vehicle).
            bb(s(1., 0., 119., 79., 0.95, 7), "truck", Branch::Far, 2, false),
            // A far car nobody else found.
            bb(s(600., 170., 624., 186., 0.6, 2), "car", Branch::Far, 2, false),
            // A car where the near pass saw a person: another object.
            bb(s(401., 150., 431., 171., 0.6, 2), "car", Branch::Far, 2, false),
        ];
        let mut all = near.clone();
        all.extend(far);
        let fused = f.fuse(all, None, &calib());
        assert!(fused.iter().any(|d| d.branch == Branch::Far && d.bbox.x1 < 10.0), "{fused:?}");
        let y = f.far_yield(&fused, &near);
        let xs: Vec<f32> = y.iter().map(|d| d.bbox.x1).collect();
        assert_eq!(xs.len(), 2, "{y:?}");
        assert!(xs.contains(&600.0) && xs.contains(&401.0), "{y:?}");
    }

    #[test]
    fn box_distance_is_the_core_median() {
        let mut m = Mat::zeros(50, 50, CV_32F).unwrap().to_mat().unwrap();
        for y in 0..50 {
            for x in 0..50 {
                *m.at_2d_mut::<f32>(y, x).unwrap() = if (15..35).contains(&x) && (15..35).contains(&y) {
                    20.0
                } else {
                    90.0
                };
            }
        }
        let d = DepthMap { metres: m };
        assert_eq!(box_distance(&d, &BBox::new(10.0, 10.0, 40.0, 40.0), 0.5), Some(20.0));
    }

    #[test]
    fn greedy_nmm_with_ios_grows_the_box() {
        let mk = |b: BBox, sc: f32| Detection {
            bbox: b,
            score: sc,
            class_id: 0,
            class_name: "person".into(),
            distance_m: None,
            branch: Branch::Far,
            track: None,
        };
        let out = merge_detections(
            vec![
                mk(BBox::new(0., 0., 10., 20.), 0.9),
                mk(BBox::new(0., 10., 10., 30.), 0.6),
                mk(BBox::new(0., 0., 10., 15.), 0.5),
            ],
            Merge::GreedyNmm,
            Metric::Ios,
            0.5,
        );
        assert_eq!(out.len(), 2);
        assert_eq!(out[0].bbox, BBox::new(0., 0., 10., 20.));
    }

    fn bb(scored: Scored, class: &str, branch: Branch, magnification: u32, cut: bool) -> BranchBox {
        BranchBox {
            scored,
            class_name: class.into(),
            branch,
            magnification,
            cut,
        }
    }

    /// Depth of `z` metres everywhere.
    fn flat_depth(z: f32) -> DepthMap {
        let m = Mat::new_rows_cols_with_default(375, 1242, CV_32F, f64::from(z).into()).unwrap();
        DepthMap { metres: m }
    }

    #[test]
    fn a_cut_box_never_wins_over_a_whole_one() {
        let f = Fusion::new(&FusionConfig::default()).unwrap();
        // A far box stopping at a crop edge (x 564-591) scores above the near box of the whole
        // car (565-616): the whole one stays, the part goes.
        let out = f.fuse(
            vec![
                bb(s(565., 180., 616., 210., 0.45, 2), "car", Branch::Near, 0, false),
                bb(s(564., 180., 591., 210., 0.9, 2), "car", Branch::Far, 2, true),
            ],
            Some(&flat_depth(25.0)),
            &calib(),
        );
        assert_eq!(out.len(), 1, "{out:?}");
        assert_eq!((out[0].bbox.x2, out[0].branch), (616.0, Branch::Near));
        // Two far boxes of one car, whole in one crop and cut in its neighbour: the whole one,
        // although it scores lower.
        let out = f.fuse(
            vec![
                bb(s(600., 180., 640., 205., 0.5, 2), "car", Branch::Far, 2, false),
                bb(s(600., 180., 628., 205., 0.8, 2), "car", Branch::Far, 2, true),
            ],
            Some(&flat_depth(25.0)),
            &calib(),
        );
        assert_eq!(out.len(), 1, "{out:?}");
        assert_eq!(out[0].bbox.x2, 640.0);
        // A cut box alone is kept (nothing whole covers it), and ranks after whole boxes.
        let out = f.fuse(
            vec![
                bb(s(100., 180., 140., 205., 0.4, 2), "car", Branch::Near, 0, false),
                bb(s(600., 180., 628., 205., 0.8, 2), "car", Branch::Far, 2, true),
            ],
            Some(&flat_depth(25.0)),
            &calib(),
        );
        assert_eq!(out.len(), 2, "{out:?}");
    }

    #[test]
    fn far_boxes_must_stand_on_the_road() {
        let road = RoadBand {
            camera_height_m: 1.65,
            max_object_height_m: 4.0,
            margin_deg: 1.9,
        };
        let f = Fusion::new(&FusionConfig::default()).unwrap().with_road(road);
        let c = calib();
        // A 20 px car (1.2–2.1 m): its bottom 15.7–27.5 px below the horizon (cy 172.9), ± 24 px.
        let car = |y2: f32, branch| Detection {
            bbox: BBox::new(600.0, y2 - 20.0, 630.0, y2),
            branch,
            track: None,
            ..det(20.0, 60.0, Branch::Far)
        };
        assert!(f.on_the_road(&car(172.9 + 20.0, Branch::Far), &c));
        // On the road surface 60 px below the horizon (a marking), or on a facade above it.
        assert!(!f.on_the_road(&car(172.9 + 60.0, Branch::Far), &c));
        assert!(!f.on_the_road(&car(172.9 - 15.0, Branch::Far), &c));
        let out = f.fuse(
            vec![
                bb(s(600., 212.9, 630., 232.9, 0.5, 2), "car", Branch::Far, 4, false),
                bb(s(600., 212.9, 630., 232.9, 0.5, 2), "car", Branch::Near, 0, false),
            ],
            None,
            &c,
        );
        // Only the far box is checked.
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].branch, Branch::Near);
    }

    #[test]
    fn vehicle_classes_are_one_object() {
        let f = Fusion::new(&FusionConfig::default()).unwrap();
        // A car box and a truck box on one vehicle: one box, the better one's class.
        let out = f.fuse(
            vec![
                bb(s(100., 150., 200., 220., 0.6, 2), "car", Branch::Near, 0, false),
                bb(s(102., 148., 205., 222., 0.5, 7), "truck", Branch::Near, 0, false),
            ],
            Some(&flat_depth(10.0)),
            &calib(),
        );
        assert_eq!(out.len(), 1, "{out:?}");
        assert_eq!(out[0].class_name, "car");
        // A person on a car box is not merged with it; with no groups, car and truck both stay.
        let out = f.fuse(
            vec![
                bb(s(100., 150., 200., 220., 0.6, 2), "car", Branch::Near, 0, false),
                bb(s(100., 150., 200., 220., 0.5, 0), "person", Branch::Near, 0, false),
            ],
            None,
            &calib(),
        );
        assert_eq!(out.len(), 2);
        let plain = Fusion::new(&FusionConfig {
            merge_classes: Vec::new(),
            ..Default::default()
        })
        .unwrap();
        let out = plain.fuse(
            vec![
                bb(s(100., 150., 200., 220., 0.6, 2), "car", Branch::Near, 0, false),
                bb(s(102., 148., 205., 222., 0.5, 7), "truck", Branch::Near, 0, false),
            ],
            None,
            &calib(),
        );
        assert_eq!(out.len(), 2);
    }

    #[test]
    fn a_far_box_inside_a_near_box_of_the_same_object_adds_nothing() {
        let f = Fusion::new(&FusionConfig::default()).unwrap();
        // The far branch boxed the rear half of a car at 30 m the near branch saw whole (IoU 0.5
        // or less, so NMS alone would keep both).
        let near = bb(s(400., 170., 480., 215., 0.5, 2), "car", Branch::Near, 0, false);
        let part = bb(s(440., 172., 480., 215., 0.7, 2), "car", Branch::Far, 2, false);
        assert!(near.scored.bbox.iou(&part.scored.bbox) <= 0.5);
        let out = f.fuse(vec![near.clone(), part.clone()], Some(&flat_depth(30.0)), &calib());
        assert_eq!(out.len(), 1, "{out:?}");
        assert_eq!(out[0].branch, Branch::Near);
        // A far car seen inside a near box but 50 m behind it is another object: kept.
        let mut m = Mat::new_rows_cols_with_default(375, 1242, CV_32F, 10.0.into()).unwrap();
        for y in 172..215 {
            for x in 440..480 {
                *m.at_2d_mut::<f32>(y, x).unwrap() = 60.0;
            }
        }
        let behind = bb(s(440., 175., 460., 190., 0.7, 2), "car", Branch::Far, 4, false);
        let near_big = bb(s(380., 120., 520., 230., 0.5, 2), "car", Branch::Near, 0, false);
        let out = f.fuse(vec![near_big, behind], Some(&DepthMap { metres: m }), &calib());
        assert_eq!(out.len(), 2, "{out:?}");
        // Switched off, both stay.
        let off = Fusion::new(&FusionConfig {
            far_inside_near: false,
            ..Default::default()
        })
        .unwrap();
        assert_eq!(off.fuse(vec![near, part], Some(&flat_depth(30.0)), &calib()).len(), 2);
    }

    #[test]
    fn far_scores_are_mapped_by_their_magnification() {
        let mut cfg = FusionConfig::default();
        cfg.score_calibration
            .insert("far_x2".into(), vec![[0.3, 0.2], [0.6, 0.3], [0.9, 0.6]]);
        let f = Fusion::new(&cfg).unwrap();
        assert!((f.calibrated(Branch::Far, 2, 0.45) - 0.25).abs() < 1e-6);
        assert_eq!(f.calibrated(Branch::Far, 2, 0.1), 0.2);
        assert_eq!(f.calibrated(Branch::Far, 2, 0.95), 0.6);
        // Other magnifications, whole-frame passes and the near branch are left as they are.
        assert_eq!(f.calibrated(Branch::Far, 4, 0.45), 0.45);
        assert_eq!(f.calibrated(Branch::Far, 0, 0.45), 0.45);
        assert_eq!(f.calibrated(Branch::Near, 2, 0.45), 0.45);
        // The fused list ranks by the mapped score: a far 0.9 (→ 0.6) below a near 0.65.
        let out = f.fuse(
            vec![
                bb(s(100., 180., 118., 192., 0.9, 2), "car", Branch::Far, 2, false),
                bb(s(600., 150., 700., 220., 0.65, 2), "car", Branch::Near, 0, false),
            ],
            None,
            &calib(),
        );
        assert_eq!(out[0].branch, Branch::Near);
        assert!((out[1].score - 0.6).abs() < 1e-6);
    }

    #[test]
    fn bad_fusion_settings_name_the_field() {
        for (cfg, field) in [
            (
                FusionConfig {
                    score_calibration: [("far_x2".to_string(), vec![[0.5, 0.6], [0.4, 0.7]])].into_iter().collect(),
                    ..Default::default()
                },
                "fusion.score_calibration",
            ),
            (
                FusionConfig {
                    score_calibration: [("near".to_string(), vec![[0.5, 0.6]])].into_iter().collect(),
                    ..Default::default()
                },
                "fusion.score_calibration",
            ),
            (
                FusionConfig {
                    merge_classes: vec![vec!["car".into()], vec!["car".into(), "bus".into()]],
                    ..Default::default()
                },
                "fusion.merge_classes",
            ),
        ] {
            let e = Fusion::new(&cfg).unwrap_err().to_string();
            assert!(e.contains(field), "{e}");
        }
    }

    #[test]
    fn median_of_values() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&mut []), None);
    }
}
