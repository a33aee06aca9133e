//! Every mode against a reference mode, frame by frame: the difference in true detections per
//! distance bin and in false positives, each with its paired-bootstrap 95 % interval
//! ([`bootstrap::paired_sums`]). An interval that holds 0 means the difference is within the
//! noise of the frames run.
//!
//! True detections are binned by their label's distance, false positives by their own estimated
//! distance (those without one count in `all` only), as in the report's tables. Only frames that
//! both modes ran and that have labels are compared.

use serde::Serialize;

use crate::eval::bootstrap::{self, Interval};
use crate::eval::matched::MatchedRun;
use crate::eval::matching::{FrameMatch, Outcome};
use crate::frame::BIN_NAMES;
use crate::pipeline::Mode;

/// The ranges of a comparison: the four distance bins and `all`.
pub const RANGES: [&str; 5] = [BIN_NAMES[0], BIN_NAMES[1], BIN_NAMES[2], BIN_NAMES[3], "all"];

/// What is compared.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Metric {
    TrueDetections,
    FalsePositives,
}

impl Metric {
    pub const ALL: [Metric; 2] = [Metric::TrueDetections, Metric::FalsePositives];

    pub fn as_str(&self) -> &'static str {
        match self {
            Metric::TrueDetections => "true_detections",
            Metric::FalsePositives => "false_positives",
        }
    }
}

/// One row of `comparisons` in report.json: `mode` minus `reference`, summed over the frames.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Comparison {
    pub mode: String,
    pub reference: String,
    /// `0-30`, `30-50`, `50-100`, `100+` or `all`.
    pub range: &'static str,
    pub metric: Metric,
    pub diff: f64,
    pub ci95: [f64; 2],
}

impl Comparison {
    pub fn interval(&self) -> Interval {
        Interval {
            diff: self.diff,
            ci95: self.ci95,
        }
    }
}

/// The reference when none is asked for: `sahi` when it ran, else `baseline`, else the first mode.
pub fn default_reference(modes: &[Mode]) -> Option<Mode> {
    [Mode::Sahi, Mode::Baseline]
        .into_iter()
        .find(|m| modes.contains(m))
        .or_else(|| modes.first().copied())
}

/// Per range (bins, then all): true detections and false positives of one frame.
fn frame_counts(m: &FrameMatch) -> [[f64; 5]; 2] {
    let mut c = [[0.0; 5]; 2];
    for d in &m.dets {
        match d.outcome {
            Outcome::True(i) => {
                if let Some(g) = m.gt.get(i) {
                    c[0][g.bin] += 1.0;
                }
                c[0][4] += 1.0;
            }
            Outcome::False => {
                if let Some(b) = d.bin {
                    c[1][b] += 1.0;
                }
                c[1][4] += 1.0;
            }
            Outcome::Ignored => {}
        }
    }
    c
}

/// Every mode but the reference against the reference (none when the reference has no labelled
/// frames). Rows per mode: true detections for each range, then false positives for each.
pub fn compare(matched: &[MatchedRun], reference: Mode) -> Vec<Comparison> {
    let Some(reference_run) = matched.iter().find(|r| r.mode == reference) else {
        return Vec::new();
    };
    let mut out = Vec::new();
    for run in matched.iter().filter(|r| r.mode != reference) {
        // series[metric * 5 + range][frame] = mode − reference on that frame.
        let mut series = vec![Vec::new(); 10];
        for f in &run.frames {
            let Some(r) = reference_run.frame(&f.record.frame_id) else {
                continue;
            };
            let (a, b) = (frame_counts(&f.matching), frame_counts(&r.matching));
            for (k, s) in series.iter_mut().enumerate() {
                s.push(a[k / 5][k % 5] - b[k / 5][k % 5]);
            }
        }
        let intervals = bootstrap::paired_sums(&series, bootstrap::RESAMPLES, bootstrap::SEED);
        for (k, i) in intervals.into_iter().enumerate() {
            out.push(Comparison {
                mode: run.mode.as_str().into(),
                reference: reference.as_str().into(),
                range: RANGES[k % 5],
                metric: Metric::ALL[k / 5],
                diff: i.diff,
                ci95: i.ci95,
            });
        }
    }
    out
}
