//! Every mode's labelled frames matched against their labels once, at the report's IoU: the
//! counts, the paired comparisons, the who-found-what table and the precision–recall curves all
//! read these matchings.

use std::collections::{BTreeMap, HashMap};

use crate::eval::kitti::KittiLabel;
use crate::eval::matching::{self, FrameMatch, MatchConfig};
use crate::eval::record::{FrameRecord, ModeRun};
use crate::pipeline::Mode;

/// One labelled frame of a run, matched.
#[derive(Debug)]
pub struct MatchedFrame<'a> {
    pub record: &'a FrameRecord,
    /// The frame's `label_2` objects, DontCare included, in file order.
    pub labels: &'a [KittiLabel],
    pub matching: FrameMatch,
    /// For each entry of `matching.gt`, its index in `labels`.
    pub label_index: Vec<usize>,
}

/// One mode's labelled frames, matched, in run order.
#[derive(Debug)]
pub struct MatchedRun<'a> {
    pub mode: Mode,
    pub frames: Vec<MatchedFrame<'a>>,
    by_id: HashMap<&'a str, usize>,
}

impl<'a> MatchedRun<'a> {
    /// Matches the frames of `run` that have labels.
    pub fn new(run: &'a ModeRun, labels: &'a BTreeMap<String, Vec<KittiLabel>>, cfg: &MatchConfig) -> Self {
        let frames: Vec<MatchedFrame<'a>> = run
            .frames
            .iter()
            .filter_map(|record| {
                let labels = labels.get(&record.frame_id)?.as_slice();
                Some(MatchedFrame {
                    record,
                    labels,
                    matching: matching::match_detections(&record.detections, labels, cfg),
                    // The matching keeps the labels of a mapped class, in file order.
                    label_index: labels
                        .iter()
                        .enumerate()
                        .filter(|(_, l)| matching::kitti_group(&l.class, cfg.protocol).is_some())
                        .map(|(i, _)| i)
                        .collect(),
                })
            })
            .collect();
        let by_id = frames.iter().enumerate().map(|(i, f)| (f.record.frame_id.as_str(), i)).collect();
        Self {
            mode: run.mode,
            frames,
            by_id,
        }
    }

    pub fn frame(&self, id: &str) -> Option<&MatchedFrame<'a>> {
        self.by_id.get(id).map(|&i| &self.frames[i])
    }
}

/// [`MatchedRun::new`] for every run.
pub fn match_runs<'a>(runs: &'a [ModeRun], labels: &'a BTreeMap<String, Vec<KittiLabel>>, cfg: &MatchConfig) -> Vec<MatchedRun<'a>> {
    runs.iter().map(|r| MatchedRun::new(r, labels, cfg)).collect()
}
