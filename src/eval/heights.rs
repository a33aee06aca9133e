//! Recall by apparent height: ground-truth objects binned by their box height in pixels of the
//! frame as evaluated (the resampled frame under `--resample`), `< 12`, `12–16`, `16–24`, `24–32`,
//! `32–48`, `≥ 48` px (closed on the left), and per bin how many a mode found at IoU 0.5 under the
//! report's protocol and matcher. Pooled over camera scales, it is each detector's reliability
//! curve (docs/DETECTORS.md, `examples/detectors.rs heights`).

use serde::{Deserialize, Serialize};

use crate::eval::matched::MatchedRun;
use crate::eval::matching::Group;

/// Lower edges of the height bins after the first, pixels.
pub const HEIGHT_EDGES: [f32; 5] = [12.0, 16.0, 24.0, 32.0, 48.0];
/// The bins' names, in order.
pub const HEIGHT_BINS: [&str; 6] = ["<12", "12-16", "16-24", "24-32", "32-48", "48+"];
/// The IoU of a true detection in the height tables.
pub const HEIGHT_IOU: f32 = 0.5;

/// The bin of a box `h` pixels tall.
pub fn height_bin(h: f32) -> usize {
    HEIGHT_EDGES.iter().take_while(|&&e| h >= e).count()
}

/// One height bin: ground-truth objects and how many were found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeightBin {
    pub bin: String,
    pub gt: usize,
    pub tp: usize,
    /// `tp / gt`; `None` without ground truth.
    pub recall: Option<f64>,
}

/// Counts per height bin, being accumulated.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct HeightCounts {
    pub gt: [usize; 6],
    pub tp: [usize; 6],
}

impl HeightCounts {
    /// One object `h` px tall, found or not.
    pub fn add(&mut self, h: f32, found: bool) {
        let b = height_bin(h);
        self.gt[b] += 1;
        self.tp[b] += usize::from(found);
    }

    pub fn merge(&mut self, o: &HeightCounts) {
        for b in 0..6 {
            self.gt[b] += o.gt[b];
            self.tp[b] += o.tp[b];
        }
    }

    pub fn bins(&self) -> Vec<HeightBin> {
        HEIGHT_BINS
            .iter()
            .enumerate()
            .map(|(b, name)| HeightBin {
                bin: (*name).into(),
                gt: self.gt[b],
                tp: self.tp[b],
                recall: (self.gt[b] > 0).then(|| self.tp[b] as f64 / self.gt[b] as f64),
            })
            .collect()
    }
}

/// A mode's recall by apparent height: all objects, per class group, and the occluded ones.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeightTable {
    pub iou: f32,
    pub all: Vec<HeightBin>,
    pub vehicle: Vec<HeightBin>,
    pub person: Vec<HeightBin>,
    /// The objects KITTI labels occluded (occlusion ≥ [`OCCLUDED_FROM`]: partly, largely or
    /// unknown), which look shorter than their distance says. Empty in reports written before it.
    #[serde(default)]
    pub occluded: Vec<HeightBin>,
}

/// The least KITTI occlusion level of the occluded split (1 = partly occluded).
pub const OCCLUDED_FROM: i32 = 1;

/// How many subsets a height table has ([`HeightTable::subsets`]).
pub const SUBSETS: usize = 4;

impl HeightTable {
    /// The subsets as the report shows them, in order: a title and the bins.
    pub fn subsets(&self) -> [(&'static str, &[HeightBin]); SUBSETS] {
        [
            ("All objects", &self.all),
            ("Occluded objects (KITTI occlusion ≥ 1)", &self.occluded),
            ("Vehicles", &self.vehicle),
            ("People", &self.person),
        ]
    }
}

/// The height table of one mode's labelled frames, matched at [`HEIGHT_IOU`]: each ground-truth
/// object of a mapped class counts in its bin, found when a detection matched it (and in the
/// occluded split too when its KITTI occlusion is at least [`OCCLUDED_FROM`]).
pub fn height_table(run: &MatchedRun<'_>) -> HeightTable {
    let (mut all, mut vehicle, mut person) = (HeightCounts::default(), HeightCounts::default(), HeightCounts::default());
    let mut occluded = HeightCounts::default();
    for f in &run.frames {
        for (g, &li) in f.matching.gt.iter().zip(&f.label_index) {
            let Some(label) = f.labels.get(li) else { continue };
            let (h, found) = (label.bbox.height(), g.matched_by.is_some());
            all.add(h, found);
            if label.occluded >= OCCLUDED_FROM {
                occluded.add(h, found);
            }
            match g.group {
                Group::Vehicle => vehicle.add(h, found),
                Group::Person => person.add(h, found),
            }
        }
    }
    HeightTable {
        iou: HEIGHT_IOU,
        all: all.bins(),
        vehicle: vehicle.bins(),
        person: person.bins(),
        occluded: occluded.bins(),
    }
}

/// `recall (found/objects)`, or `–` for an empty bin.
pub fn cell(b: &HeightBin) -> String {
    match b.recall {
        Some(r) => format!("{r:.2} ({}/{})", b.tp, b.gt),
        None => "–".into(),
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;
    use crate::eval::kitti::KittiLabel;
    use crate::eval::matching::{MatchConfig, Protocol};
    use crate::eval::record::{FrameRecord, ModeRun};
    use crate::frame::{BBox, Branch, Detection};
    use crate::pipeline::{Mode, StageTimings};

    #[test]
    fn bins_are_closed_on_the_left() {
        let bins: Vec<usize> = [0.0, 11.99, 12.0, 15.9, 16.0, 24.0, 31.9, 32.0, 47.99, 48.0, 400.0]
            .iter()
            .map(|&h| height_bin(h))
            .collect();
        assert_eq!(bins, [0, 0, 1, 1, 2, 3, 3, 4, 4, 5, 5]);
    }

    #[test]
    fn a_known_frame_gives_its_table() {
        let label = |class: &str, y1: f32, h: f32| KittiLabel {
            class: class.into(),
            truncated: 0.0,
            // Every object from the 30-px ones on is partly occluded, the 60-px van largely.
            occluded: i32::from(h >= 30.0) + i32::from(h >= 60.0),
            bbox: BBox::new(10.0 * y1, y1, 10.0 * y1 + 20.0, y1 + h),
            location: [0.0, 0.0, 30.0],
        };
        // Objects 10, 14, 20, 30 and 60 px tall, a DontCare region and a Misc (not ground truth
        // under `kitti`); the 14-px pedestrian, the 30-px car and the 60-px car are found, the
        // 20-px car only by a loose box (IoU 0.4), the 10-px car not at all.
        let labels = vec![
            label("Car", 1.0, 10.0),
            label("Pedestrian", 2.0, 14.0),
            label("DontCare", 3.0, 40.0),
            label("Car", 4.0, 20.0),
            label("Misc", 5.0, 30.0),
            label("Car", 6.0, 30.0),
            label("Van", 7.0, 60.0),
        ];
        let det = |class: &str, l: &KittiLabel, grow: f32| Detection {
            bbox: BBox::new(l.bbox.x1, l.bbox.y1, l.bbox.x2, l.bbox.y1 + grow * l.bbox.height()),
            score: 0.9,
            class_id: 0,
            class_name: class.into(),
            distance_m: Some(30.0),
            branch: Branch::Near,
            track: None,
        };
        let dets = vec![
            det("person", &labels[1], 1.0),
            det("car", &labels[3], 2.5),
            det("car", &labels[5], 1.0),
            det("truck", &labels[6], 1.0),
        ];
        let run = ModeRun::new(
            Mode::Near,
            vec![FrameRecord {
                frame_id: "f".into(),
                width: 100,
                height: 100,
                stereo: true,
                detections: dets,
                tiles: vec![],
                timings: StageTimings::default(),
                client_ms: 0.0,
                depth: None,
                decision: None,
                far_yield: None,
                t_s: None,
                learner: None,
                paced: None,
                skipped: None,
                forecast: false,
                tracks: None,
            }],
        );
        let mut all = BTreeMap::new();
        all.insert("f".to_string(), labels);
        let m = MatchedRun::new(&run, &all, &MatchConfig::new(Protocol::Kitti, HEIGHT_IOU));
        let t = height_table(&m);
        let row = |bins: &[HeightBin]| bins.iter().map(|b| (b.gt, b.tp)).collect::<Vec<_>>();
        assert_eq!(row(&t.all), [(1, 0), (1, 1), (1, 0), (1, 1), (0, 0), (1, 1)]);
        assert_eq!(row(&t.person), [(0, 0), (1, 1), (0, 0), (0, 0), (0, 0), (0, 0)]);
        assert_eq!(row(&t.vehicle), [(1, 0), (0, 0), (1, 0), (1, 1), (0, 0), (1, 1)]);
        // Occluded: the 30-px car (found) and the 60-px van (found); the Misc is no ground truth.
        assert_eq!(row(&t.occluded), [(0, 0), (0, 0), (0, 0), (1, 1), (0, 0), (1, 1)]);
        assert_eq!((t.all[4].recall, t.all[3].recall), (None, Some(1.0)));
        assert_eq!(cell(&t.all[2]), "0.00 (0/1)");
        // Under `reference` the Misc box (30 px) is a vehicle too, and missed.
        let m = MatchedRun::new(&run, &all, &MatchConfig::new(Protocol::Reference, HEIGHT_IOU));
        let t = height_table(&m);
        assert_eq!(row(&t.all)[3], (2, 1));
        // ... and occluded: the occluded split counts a missed object too.
        assert_eq!(row(&t.occluded)[3], (2, 1));
    }
}
