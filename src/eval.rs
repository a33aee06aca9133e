//! Matching detections against KITTI `label_2` ground truth, by distance bin.
//!
//! Greedy by score; COCO person/bicycle ↔ Pedestrian/Person_sitting/Cyclist, COCO
//! car/motorcycle/bus/truck ↔ Car/Van/Truck/Tram/Misc; IoU ≥ `iou` (0.5 by default); distance =
//! norm of the label's 3D location; bins 0–30 / 30–50 / 50–100 / 100+ m (closed on the left).
//! DontCare labels are not ground truth; a detection mostly inside one is ignored when
//! `ignore_dontcare` is set, else it counts as false.

use serde::Serialize;

use crate::frame::{BBox, Detection};
use crate::kitti::KittiLabel;

/// Lower edges of the distance bins, metres.
pub const BIN_EDGES: [f32; 4] = [0.0, 30.0, 50.0, 100.0];
/// Bin labels.
pub const BIN_NAMES: [&str; 4] = ["0-30", "30-50", "50-100", "100+"];

/// Index of the bin holding `d` metres.
pub fn bin_of(d: f32) -> usize {
    BIN_EDGES.iter().rposition(|&e| d >= e).unwrap_or(0)
}

/// Which side of the COCO ↔ KITTI mapping a class is on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Group {
    Vehicle,
    Person,
}

/// The group of a KITTI label class (`None` for DontCare and unknown classes).
pub fn kitti_group(class: &str) -> Option<Group> {
    match class {
        "Car" | "Van" | "Truck" | "Tram" | "Misc" => Some(Group::Vehicle),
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

#[derive(Debug, Clone, Copy)]
pub struct MatchConfig {
    pub iou: f32,
    pub ignore_dontcare: bool,
}

impl Default for MatchConfig {
    fn default() -> Self {
        Self {
            iou: 0.5,
            ignore_dontcare: false,
        }
    }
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

/// Matches one frame's detections against its labels.
pub fn match_frame(dets: &[Detection], labels: &[KittiLabel], cfg: &MatchConfig) -> Counts {
    let gts: Vec<(&KittiLabel, Group)> = labels.iter().filter_map(|l| kitti_group(&l.class).map(|g| (l, g))).collect();
    let dontcare: Vec<BBox> = labels.iter().filter(|l| l.class == "DontCare").map(|l| l.bbox).collect();
    let mut c = Counts {
        frames: 1,
        ..Default::default()
    };
    for (l, _) in &gts {
        c.gt[bin_of(l.distance_m())] += 1;
    }
    let mut order: Vec<&Detection> = dets.iter().filter(|d| detection_group(&d.class_name).is_some()).collect();
    order.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut used = vec![false; gts.len()];
    for d in order {
        let g = detection_group(&d.class_name);
        let mut best: Option<(usize, f32)> = None;
        for (i, (l, lg)) in gts.iter().enumerate() {
            if used[i] || Some(*lg) != g {
                continue;
            }
            let iou = d.bbox.iou(&l.bbox);
            if iou >= cfg.iou && best.is_none_or(|(_, b)| iou > b) {
                best = Some((i, iou));
            }
        }
        match best {
            Some((i, _)) => {
                used[i] = true;
                c.tp[bin_of(gts[i].0.distance_m())] += 1;
            }
            None => {
                let in_dc = dontcare.iter().any(|dc| d.bbox.intersection(dc) >= 0.5 * d.bbox.area());
                if cfg.ignore_dontcare && in_dc {
                    c.ignored += 1;
                } else {
                    c.fp += 1;
                }
            }
        }
    }
    c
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
        }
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
        let c = match_frame(&dets, &labels, &MatchConfig::default());
        assert_eq!(c.gt, [1, 1, 1, 0]);
        assert_eq!(c.tp, [1, 0, 1, 0]);
        assert_eq!(c.fp, 3);
        assert_eq!(c.tp_from(30.0), 1);
        let c = match_frame(
            &dets,
            &labels,
            &MatchConfig {
                ignore_dontcare: true,
                ..Default::default()
            },
        );
        assert_eq!((c.fp, c.ignored), (2, 1));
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
