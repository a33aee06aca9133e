//! Precision–recall curves per distance bin (and over all distances) of one mode, from the same
//! slices as the report's AP40: true detections in their label's bin, false ones in the bin of
//! their own estimated distance (without one: `all` only), DontCare-ignored ones nowhere.

use serde::Serialize;

use crate::eval::compare::RANGES;
use crate::eval::matched::MatchedRun;
use crate::eval::matching::{self, Outcome};

/// One slice's curve.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PrCurve {
    /// `0-30`, `30-50`, `50-100`, `100+` or `all`.
    pub range: &'static str,
    /// Ground-truth objects in the slice.
    pub gt: usize,
    /// As in the report's tables (`None` without ground truth).
    pub ap40: Option<f64>,
    /// `[recall, precision]` after each detection, highest score first (empty without ground truth).
    pub points: Vec<[f64; 2]>,
}

/// `[recall, precision]` after each detection of a ranking; empty without positives.
pub fn curve(scored: &[(f32, bool)], positives: usize) -> Vec<[f64; 2]> {
    if positives == 0 {
        return Vec::new();
    }
    let mut ranked = scored.to_vec();
    ranked.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (mut tp, mut n) = (0usize, 0usize);
    ranked
        .iter()
        .map(|&(_, t)| {
            n += 1;
            tp += usize::from(t);
            [tp as f64 / positives as f64, tp as f64 / n as f64]
        })
        .collect()
}

/// The five curves of one run (bins in order, then all).
pub fn pr_curves(run: &MatchedRun) -> Vec<PrCurve> {
    let mut scored: [Vec<(f32, bool)>; 5] = Default::default();
    let mut gt = [0usize; 5];
    for f in &run.frames {
        let m = &f.matching;
        for g in &m.gt {
            gt[g.bin] += 1;
            gt[4] += 1;
        }
        for d in &m.dets {
            let (bin, tp) = match d.outcome {
                Outcome::True(i) => (m.gt.get(i).map(|g| g.bin), true),
                Outcome::False => (d.bin, false),
                Outcome::Ignored => continue,
            };
            if let Some(b) = bin {
                scored[b].push((d.score, tp));
            }
            scored[4].push((d.score, tp));
        }
    }
    RANGES
        .iter()
        .zip(scored.iter().zip(gt))
        .map(|(range, (s, positives))| PrCurve {
            range,
            gt: positives,
            ap40: matching::ap40(s, positives),
            points: curve(s, positives),
        })
        .collect()
}
