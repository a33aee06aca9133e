//! Stage 5 — fusion of the near and far branches into one list with distances.
//!
//! Far-branch boxes arrive already mapped to frame coordinates. Every box gets `distance_m`, a
//! robust median of the depth inside its central region; far-branch boxes whose pixel height
//! cannot match their class's physical height at that distance (`h_px ≈ fy·H/Z`, with a tolerance
//! that grows with Z because stereo depth error grows with Z²) are dropped; then class-aware NMS
//! (or SAHI's GREEDYNMM with IOS) merges both branches.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::frame::region::median;
use crate::frame::Scored;
use crate::frame::{BBox, Branch, Calibration, DepthMap, Detection};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FusionConfig {
    /// `nms` (class-aware non-maximum suppression) or `greedy_nmm` (SAHI's greedy non-maximum merging).
    pub merge: String,
    /// `iou` or `ios` (intersection over the smaller box), the overlap measure of the merge.
    pub match_metric: String,
    /// Overlap above which two boxes of one class are the same object.
    pub match_threshold: f32,
    /// Side fraction of the central region whose depth gives a box's distance (0.5 = the middle half).
    pub depth_core: f32,
    /// Drop far-branch boxes whose height disagrees with their distance.
    pub depth_consistency: bool,
    /// Base relative tolerance of the height check.
    pub height_tolerance: f32,
    /// Disparity noise assumed for the tolerance's growth with distance, pixels
    /// (relative depth error = Z·σ_d/(f·b)).
    pub disparity_sigma_px: f32,
    /// Physical height range per class, metres: `class = [min, max]`.
    pub class_heights: BTreeMap<String, [f32; 2]>,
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
            height_tolerance: 0.4,
            disparity_sigma_px: 0.5,
            class_heights,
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
}

#[derive(Debug, Clone)]
pub struct Fusion {
    cfg: FusionConfig,
    merge: Merge,
    metric: Metric,
}

impl Fusion {
    pub fn new(cfg: &FusionConfig) -> Result<Self, FusionError> {
        let merge = match cfg.merge.as_str() {
            "nms" => Merge::Nms,
            "greedy_nmm" => Merge::GreedyNmm,
            o => {
                return Err(FusionError::Config {
                    field: "merge",
                    detail: format!("unknown {o:?} (nms, greedy_nmm)"),
                })
            }
        };
        let metric = match cfg.match_metric.as_str() {
            "iou" => Metric::Iou,
            "ios" => Metric::Ios,
            o => {
                return Err(FusionError::Config {
                    field: "match_metric",
                    detail: format!("unknown {o:?} (iou, ios)"),
                })
            }
        };
        if !(0.0..=1.0).contains(&cfg.match_threshold) {
            return Err(FusionError::Config {
                field: "match_threshold",
                detail: "must be within 0..=1".into(),
            });
        }
        if !(cfg.depth_core > 0.0 && cfg.depth_core <= 1.0) {
            return Err(FusionError::Config {
                field: "depth_core",
                detail: "must be within (0, 1]".into(),
            });
        }
        for (k, [lo, hi]) in &cfg.class_heights {
            if !(*lo > 0.0 && hi >= lo) {
                return Err(FusionError::Config {
                    field: "class_heights",
                    detail: format!("{k}: need 0 < min <= max"),
                });
            }
        }
        Ok(Self {
            cfg: cfg.clone(),
            merge,
            metric,
        })
    }

    pub fn config(&self) -> &FusionConfig {
        &self.cfg
    }

    /// Fuses branch boxes into the final list (sorted by score).
    pub fn fuse(&self, boxes: Vec<BranchBox>, depth: Option<&DepthMap>, calib: &Calibration) -> Vec<Detection> {
        let mut dets: Vec<Detection> = boxes
            .into_iter()
            .map(|b| Detection {
                bbox: b.scored.bbox,
                score: b.scored.score,
                class_id: b.scored.class_id,
                class_name: b.class_name,
                distance_m: depth.and_then(|d| box_distance(d, &b.scored.bbox, self.cfg.depth_core)),
                branch: b.branch,
            })
            .collect();
        if self.cfg.depth_consistency {
            dets.retain(|d| d.branch != Branch::Far || self.height_consistent(d, calib));
        }
        let merged = merge_detections(dets, self.merge, self.metric, self.cfg.match_threshold);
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

    /// True when the box's pixel height can match its class's height at its distance (or when
    /// either is unknown).
    pub fn height_consistent(&self, d: &Detection, calib: &Calibration) -> bool {
        let (Some(z), Some([lo, hi])) = (d.distance_m, self.cfg.class_heights.get(&d.class_name)) else {
            return true;
        };
        let fy = calib.fy as f32;
        let rel_err = z * self.cfg.disparity_sigma_px / calib.focal_baseline() as f32;
        let tol = self.cfg.height_tolerance + 2.0 * rel_err;
        let h = d.bbox.height();
        let min_px = fy * lo / z * (1.0 - tol).max(0.2);
        let max_px = fy * hi / z * (1.0 + tol);
        h >= min_px && h <= max_px
    }
}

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
pub fn merge_detections(mut dets: Vec<Detection>, merge: Merge, metric: Metric, thr: f32) -> Vec<Detection> {
    dets.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut used = vec![false; dets.len()];
    let mut out = Vec::new();
    for i in 0..dets.len() {
        if used[i] {
            continue;
        }
        used[i] = true;
        let mut keep = dets[i].clone();
        for j in (i + 1)..dets.len() {
            if used[j] || dets[j].class_id != keep.class_id {
                continue;
            }
            if metric.of(&dets[i].bbox, &dets[j].bbox) > thr {
                used[j] = true;
                if merge == Merge::GreedyNmm {
                    keep.bbox = keep.bbox.union_box(&dets[j].bbox);
                }
            }
        }
        out.push(keep);
    }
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
            vec![BranchBox {
                scored: s(0., 0., 120., 80., 0.9, 2),
                class_name: "car".into(),
                branch: Branch::Near,
            }],
            None,
            &calib(),
        );
        assert_eq!(out.len(), 1);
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

    #[test]
    fn median_of_values() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&mut []), None);
    }
}
