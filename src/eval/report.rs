//! The report of a replay (`farsight replay`, over gRPC) or an evaluation (`farsight eval`, in
//! process): per mode, what it found by distance and difficulty against `label_2`, and what it
//! cost (per-stage latency, SR activation, share of pixels through SR).
//!
//! Both commands turn each frame's answer into a [`FrameRecord`], so one evaluator serves both.
//! [`write`] puts into the output folder `report.json` (every figure), `report.md` (the tables),
//! `results_<mode>.json` (COCO detection results) and `gt_coco.json` (the labels as COCO
//! annotations, DontCare regions as `iscrowd` under protocol `kitti`), so pycocotools can check
//! the figures independently.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use crate::eval::bootstrap::percentile;
use crate::eval::bootstrap::{self, Interval};
use crate::eval::compare::{self, Comparison, Metric, RANGES};
use crate::eval::heights::{self, HeightTable, HEIGHT_BINS, HEIGHT_IOU};
use crate::eval::kitti::KittiLabel;
use crate::eval::matched::{self, MatchedRun};
use crate::eval::matching::{self, Difficulty, EvalSummary, Evaluator, Group, MatchConfig, Protocol, SliceStats, DIFFICULTIES};
use crate::eval::objects::{self, FalsePositive, ObjectRow};
use crate::eval::official::{OfficialEvaluator, OfficialSummary};
use crate::eval::pr::{self, PrCurve};
pub use crate::eval::record::{track_rows, FrameRecord, LearnerSample, ModeRun, Paced, TrackRow};
use crate::eval::streaming::{self, Realtime};
use crate::eval::timeline::{self, TimelineEntry};
pub use crate::eval::timeline::{latency, Latency, StageTime, STAGES};
use crate::frame::BIN_NAMES;
use crate::pipeline::Mode;

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("--out: cannot write {path}: {source}")]
    Write { path: String, source: std::io::Error },
    #[error("report: cannot serialise: {0}")]
    Json(#[from] serde_json::Error),
}

/// What was replayed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetInfo {
    pub path: String,
    /// `object` or `raw`.
    pub layout: String,
    pub frames: usize,
    /// Frames with a `label_2` file (the evaluation covers these).
    pub labelled_frames: usize,
    pub stereo_frames: usize,
    /// The camera's scale against the recorded one (`--resample`; 1 = as recorded): images,
    /// calibration and label boxes scaled by it, distances as recorded.
    #[serde(default = "recorded_scale")]
    pub resample: f64,
}

fn recorded_scale() -> f64 {
    1.0
}

/// The evaluation of one mode, at the chosen IoU and at KITTI's (0.7 vehicles, 0.5 persons).
#[derive(Debug, Clone, Serialize)]
pub struct ModeEval {
    pub iou: EvalSummary,
    pub kitti_iou: EvalSummary,
    /// Precision–recall per distance bin and over all, at the chosen IoU.
    pub pr_curves: Vec<PrCurve>,
    /// KITTI's own per-class protocol (`--protocol kitti-official` only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub official: Option<OfficialSummary>,
    /// Recall by the objects' box height in pixels of the (resampled) frame, at IoU 0.5.
    pub heights: HeightTable,
}

/// One frame's row in the report.
#[derive(Debug, Clone, Serialize)]
pub struct FrameRow {
    pub frame: String,
    pub detections: usize,
    pub tiles: usize,
    pub sr_pixels: i64,
    pub total_ms: f64,
    pub client_ms: f64,
    /// True and false detections at the chosen IoU (labelled frames only).
    pub tp: Option<usize>,
    pub fp: Option<usize>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ModeReport {
    pub mode: String,
    pub frames: usize,
    /// All detections returned, any class.
    pub detections_per_frame: f64,
    pub tiles_per_frame: f64,
    /// Share of frames with SR on.
    pub sr_activation_ratio: f64,
    /// Share of all frames' pixels that went through SR.
    pub sr_pixel_share: f64,
    /// stereo, tiling, sr, near, far, fusion, total (the pipeline's own timings) and client.
    pub latency_ms: Vec<Latency>,
    pub eval: Option<ModeEval>,
    pub per_frame: Vec<FrameRow>,
    /// One entry per frame: time stamp, latency, SR, tiles, the learner's state.
    pub timeline: Vec<TimelineEntry>,
    /// `replay --realtime` only: frames answered after the next was due.
    pub realtime: Option<Realtime>,
    /// False positives at 30 m or more by their own distance estimate (labelled frames only).
    pub far_false_positives: Vec<FalsePositive>,
    /// A sequence's tracks (the offline run's), longest first.
    pub tracks: Vec<TrackRow>,
}

/// How the comparisons' intervals were drawn.
#[derive(Debug, Clone, Serialize)]
pub struct BootstrapInfo {
    /// Frames resampled with replacement, the same frames for the mode and its reference.
    pub method: &'static str,
    pub resamples: usize,
    pub seed: u64,
    pub confidence: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// How the frames were run: `replay <server>` or `eval (in process)`.
    pub source: String,
    pub dataset: DatasetInfo,
    pub protocol: Protocol,
    pub iou: f32,
    pub bins: [&'static str; 4],
    pub difficulties: [Difficulty; 3],
    pub modes: Vec<ModeReport>,
    /// The mode every other mode is compared with (labelled frames only).
    pub reference: Option<String>,
    pub bootstrap: BootstrapInfo,
    /// Every mode minus the reference, per range and metric, with 95 % intervals.
    pub comparisons: Vec<Comparison>,
    /// Who found what: every ground-truth object and each mode's outcome on it.
    pub objects: Vec<ObjectRow>,
}

/// Builds the report from the records alone. `labels` holds the frames that have ground truth;
/// `reference` is the mode the others are compared with (`None`, or a mode that did not run:
/// [`compare::default_reference`]).
pub fn build(
    source: &str,
    dataset: DatasetInfo,
    runs: &[ModeRun],
    labels: &BTreeMap<String, Vec<KittiLabel>>,
    protocol: Protocol,
    iou: f32,
    reference: Option<Mode>,
) -> Report {
    let matched = matched::match_runs(runs, labels, &MatchConfig::new(protocol, iou));
    // The height tables are at IoU 0.5 whatever the report's IoU.
    let at_height_iou = (iou != HEIGHT_IOU).then(|| matched::match_runs(runs, labels, &MatchConfig::new(protocol, HEIGHT_IOU)));
    let modes = runs
        .iter()
        .enumerate()
        .map(|(k, run)| {
            let tall = at_height_iou.as_ref().map_or(&matched[k], |m| &m[k]);
            mode_report(run, &matched[k], tall, MatchConfig::new(protocol, iou), labels)
        })
        .collect();
    let ran: Vec<Mode> = runs.iter().map(|r| r.mode).collect();
    let reference = reference
        .filter(|r| ran.contains(r))
        .or_else(|| compare::default_reference(&ran))
        .filter(|_| !labels.is_empty());
    Report {
        source: source.into(),
        dataset,
        protocol,
        iou,
        bins: BIN_NAMES,
        difficulties: DIFFICULTIES,
        modes,
        reference: reference.map(|r| r.as_str().to_string()),
        bootstrap: BootstrapInfo {
            method: "paired: frames resampled with replacement, the same frames for both modes",
            resamples: bootstrap::RESAMPLES,
            seed: bootstrap::SEED,
            confidence: 0.95,
        },
        comparisons: reference.map(|r| compare::compare(&matched, r)).unwrap_or_default(),
        objects: if reference.is_some() {
            objects::who_found_what(&matched)
        } else {
            Vec::new()
        },
    }
}

/// One mode's figures; `matched` holds its labelled frames, matched at the chosen IoU, `at_05`
/// the same at [`HEIGHT_IOU`].
fn mode_report(
    run: &ModeRun,
    matched: &MatchedRun,
    at_05: &MatchedRun,
    cfg: MatchConfig,
    labels: &BTreeMap<String, Vec<KittiLabel>>,
) -> ModeReport {
    let labelled = !labels.is_empty();
    let n = run.frames.len().max(1) as f64;
    let mut at_iou = Evaluator::new(cfg);
    let mut at_kitti = Evaluator::new(MatchConfig::kitti_iou(cfg.protocol));
    let mut official = (cfg.protocol == Protocol::KittiOfficial).then(OfficialEvaluator::new);
    let mut per_frame = Vec::with_capacity(run.frames.len());
    for f in &run.frames {
        let (tp, fp) = match matched.frame(&f.frame_id) {
            Some(m) => {
                let c = m.matching.counts();
                at_iou.add(&m.matching);
                at_kitti.add_frame(&f.detections, m.labels);
                if let Some(o) = official.as_mut() {
                    o.add_frame(&f.detections, m.labels);
                }
                (Some(c.tp.iter().sum()), Some(c.fp))
            }
            None => (None, None),
        };
        per_frame.push(FrameRow {
            frame: f.frame_id.clone(),
            detections: f.detections.len(),
            tiles: f.tiles.len(),
            sr_pixels: f.sr_pixels(),
            total_ms: f.timings.total,
            client_ms: f.client_ms,
            tp,
            fp,
        });
    }
    let pixels: i64 = run.frames.iter().map(|f| i64::from(f.width) * i64::from(f.height)).sum();
    // The paced run: `replay --realtime`'s streamed frames (older records: the frames themselves).
    let paced: Option<&[FrameRecord]> = run
        .streamed
        .as_deref()
        .or_else(|| (!run.frames.is_empty() && run.frames.iter().all(|f| f.paced.is_some())).then_some(run.frames.as_slice()));
    let mut latency_ms = timeline::stage_latencies(&run.frames.iter().collect::<Vec<_>>());
    latency_ms.push(latency("client", &run.frames.iter().map(|f| f.client_ms).collect::<Vec<_>>()));
    ModeReport {
        mode: run.mode.as_str().into(),
        frames: run.frames.len(),
        detections_per_frame: run.frames.iter().map(|f| f.detections.len()).sum::<usize>() as f64 / n,
        tiles_per_frame: run.frames.iter().map(|f| f.tiles.len()).sum::<usize>() as f64 / n,
        sr_activation_ratio: run.frames.iter().filter(|f| f.sr_on()).count() as f64 / n,
        sr_pixel_share: run.frames.iter().map(FrameRecord::sr_pixels).sum::<i64>() as f64 / pixels.max(1) as f64,
        latency_ms,
        eval: labelled.then(|| ModeEval {
            iou: at_iou.summary(),
            kitti_iou: at_kitti.summary(),
            pr_curves: pr::pr_curves(matched),
            official: official.as_ref().map(OfficialEvaluator::summary),
            heights: heights::height_table(at_05),
        }),
        per_frame,
        timeline: timeline::timeline(paced.unwrap_or(&run.frames)),
        realtime: paced.and_then(|p| streaming::evaluate(p, run.streamed.as_ref().map(|_| run.frames.as_slice()), labels, &cfg)),
        far_false_positives: if labelled {
            objects::far_false_positives(matched)
        } else {
            Vec::new()
        },
        tracks: track_rows(&run.frames),
    }
}

/// The report's sentence on the camera: as recorded, or resampled by `--resample`.
pub fn camera_line(scale: f64) -> String {
    if scale == 1.0 {
        "Camera: as recorded (`--resample 1`).".into()
    } else {
        format!(
            "Camera: **resampled ×{scale}** (`--resample {scale}`): every image shrunk by the area filter, the calibration \
             (fx, fy, cx, cy, P[0,3], P[1,3]) and the label boxes scaled by {scale}, the 3-D labels and so the distances as \
             recorded; box heights, KITTI difficulty (≥ 40 / 25 px) and the height bins are in the resampled frame's pixels."
        )
    }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("–".into(), |x| format!("{x:.digits$}"))
}

fn bin_title(b: &str) -> String {
    format!("{} m", b.replace('-', "–"))
}

impl Report {
    pub fn mode(&self, mode: &str) -> Option<&ModeReport> {
        self.modes.iter().find(|m| m.mode == mode)
    }

    fn labelled(&self) -> Vec<(&ModeReport, &ModeEval)> {
        self.modes.iter().filter_map(|m| m.eval.as_ref().map(|e| (m, e))).collect()
    }

    fn stage(m: &ModeReport, stage: &str) -> f64 {
        m.latency_ms.iter().find(|l| l.stage == stage).map_or(f64::NAN, |l| l.mean)
    }

    /// The headline table: true detections by range, FP/frame, precision, AP40 and time per frame.
    pub fn headline_table(&self) -> String {
        let mut s = String::new();
        let bins: Vec<String> = BIN_NAMES.iter().map(|b| bin_title(b)).collect();
        let labelled = self.labelled();
        if labelled.is_empty() {
            let _ = writeln!(
                s,
                "| mode | detections/frame | SR frames | SR pixels | ms/frame (pipeline) | ms/frame (client) |"
            );
            let _ = writeln!(s, "|---|---|---|---|---|---|");
            for m in &self.modes {
                let _ = writeln!(
                    s,
                    "| {} | {:.1} | {:.0} % | {:.1} % | {:.0} | {:.0} |",
                    m.mode,
                    m.detections_per_frame,
                    100.0 * m.sr_activation_ratio,
                    100.0 * m.sr_pixel_share,
                    Self::stage(m, "total"),
                    Self::stage(m, "client")
                );
            }
            return s;
        }
        let _ = writeln!(
            s,
            "| mode | {} | FP/frame | precision | AP40 | AP40 (KITTI IoU) | ms/frame (pipeline) | ms/frame (client) |",
            bins.join(" | ")
        );
        let _ = writeln!(s, "|---|{}---|---|---|---|---|---|", "---|".repeat(4));
        if let Some((_, e)) = labelled.first() {
            let gt: Vec<String> = e.iou.bins.iter().map(|b| b.gt.to_string()).collect();
            let _ = writeln!(s, "| *ground truth* | {} | | | | | | |", gt.join(" | "));
        }
        for (m, e) in &labelled {
            let tp: Vec<String> = e.iou.bins.iter().map(|b| b.tp.to_string()).collect();
            let _ = writeln!(
                s,
                "| {} | {} | {:.2} | {} | {} | {} | {:.0} | {:.0} |",
                m.mode,
                tp.join(" | "),
                e.iou.all.fp_per_frame,
                opt(e.iou.all.precision, 2),
                opt(e.iou.all.ap40, 3),
                opt(e.kitti_iou.all.ap40, 3),
                Self::stage(m, "total"),
                Self::stage(m, "client")
            );
        }
        s
    }

    /// Recall by apparent height: per mode, recall (found/objects) per box-height bin.
    pub fn height_section(&self) -> String {
        let labelled = self.labelled();
        let mut s = String::new();
        if labelled.is_empty() {
            return s;
        }
        let px = if self.dataset.resample == 1.0 {
            "pixels of the frame".to_string()
        } else {
            format!("pixels of the frame resampled ×{}", self.dataset.resample)
        };
        let _ = writeln!(
            s,
            "\n## Recall by apparent height (IoU ≥ {HEIGHT_IOU}, protocol `{}`; box height in {px})\n",
            self.protocol.as_str()
        );
        let heads: Vec<String> = HEIGHT_BINS.iter().map(|b| format!("{} px", b.replace('-', "–"))).collect();
        for k in 0..heights::SUBSETS {
            let Some((_, first)) = labelled.first() else { break };
            let (title, bins) = first.heights.subsets()[k];
            let _ = writeln!(
                s,
                "{title}:\n\n| mode | {} |\n|---|{}",
                heads.join(" | "),
                "---|".repeat(heads.len())
            );
            let gt: Vec<String> = bins.iter().map(|b| b.gt.to_string()).collect();
            let _ = writeln!(s, "| *ground truth* | {} |", gt.join(" | "));
            for (m, e) in &labelled {
                let cells: Vec<String> = e.heights.subsets()[k].1.iter().map(heights::cell).collect();
                let _ = writeln!(s, "| {} | {} |", m.mode, cells.join(" | "));
            }
            s.push('\n');
        }
        s
    }

    /// All the tables, in Markdown.
    pub fn markdown(&self) -> String {
        let d = &self.dataset;
        let mut s = String::new();
        let _ = writeln!(s, "# farsight evaluation report\n");
        let stereo = if d.stereo_frames == d.frames {
            "all stereo".to_string()
        } else {
            format!("{} stereo, the rest RGB-D from Velodyne", d.stereo_frames)
        };
        let _ = writeln!(
            s,
            "{} frames of `{}` (KITTI {} layout; {stereo}; {} with labels), run by {}. \
             Protocol `{}`, IoU ≥ {} (KITTI IoU: 0.7 vehicles, 0.5 persons). Distance bins by the label's 3D distance; \
             false detections by their estimated distance.\n",
            d.frames,
            d.path,
            d.layout,
            d.labelled_frames,
            self.source,
            self.protocol.as_str(),
            self.iou
        );
        let _ = writeln!(s, "{}\n", camera_line(d.resample));
        let labelled = self.labelled();
        if labelled.is_empty() {
            let _ = writeln!(s, "## Detections (no labels)\n");
        } else {
            let _ = writeln!(s, "## True detections by range (IoU ≥ {})\n", self.iou);
        }
        s.push_str(&self.headline_table());
        s.push_str(&self.comparison_section());
        s.push_str(&self.who_found_what_section());
        if !labelled.is_empty() {
            let bins: Vec<String> = BIN_NAMES.iter().map(|b| bin_title(b)).collect();
            let per_bin = |title: &str, pick: &dyn Fn(&SliceStats) -> String, which: &dyn Fn(&ModeEval) -> &EvalSummary| {
                let mut t = format!(
                    "\n## {title}\n\n| mode | {} | all |\n|---|{}---|\n",
                    bins.join(" | "),
                    "---|".repeat(4)
                );
                for (m, e) in &labelled {
                    let e = which(e);
                    let cells: Vec<String> = e.bins.iter().chain(std::iter::once(&e.all)).map(pick).collect();
                    let _ = writeln!(t, "| {} | {} |", m.mode, cells.join(" | "));
                }
                t
            };
            fn at_iou(e: &ModeEval) -> &EvalSummary {
                &e.iou
            }
            fn at_kitti(e: &ModeEval) -> &EvalSummary {
                &e.kitti_iou
            }
            s.push_str(&per_bin(
                &format!("Recall by range (IoU ≥ {})", self.iou),
                &|x| opt(x.recall, 2),
                &at_iou,
            ));
            s.push_str(&per_bin(
                &format!("Precision by range (IoU ≥ {})", self.iou),
                &|x| opt(x.precision, 2),
                &at_iou,
            ));
            s.push_str(&per_bin(
                &format!("False positives per frame by range (IoU ≥ {})", self.iou),
                &|x| format!("{:.2}", x.fp_per_frame),
                &at_iou,
            ));
            s.push_str(&per_bin(
                &format!("AP40 by range (IoU ≥ {})", self.iou),
                &|x| opt(x.ap40, 3),
                &at_iou,
            ));
            s.push_str(&per_bin(
                "True detections by range, KITTI IoU (0.7 vehicles, 0.5 persons)",
                &|x| format!("{}/{}", x.tp, x.gt),
                &at_kitti,
            ));
            s.push_str(&per_bin("AP40 by range, KITTI IoU", &|x| opt(x.ap40, 3), &at_kitti));

            let _ = writeln!(
                s,
                "\n## By KITTI difficulty (true/ground truth, AP40 at IoU ≥ {}, AP40 at KITTI IoU)\n",
                self.iou
            );
            let names: Vec<String> = DIFFICULTIES
                .iter()
                .map(|d| {
                    format!(
                        "{} (≥ {} px, occl. ≤ {}, trunc. ≤ {})",
                        d.name, d.min_height_px, d.max_occlusion, d.max_truncation
                    )
                })
                .collect();
            let _ = writeln!(s, "| mode | {} |\n|---|---|---|---|", names.join(" | "));
            for (m, e) in &labelled {
                let cells: Vec<String> = e
                    .iou
                    .difficulty
                    .iter()
                    .zip(&e.kitti_iou.difficulty)
                    .map(|(a, k)| format!("{}/{} · {} · {}", a.tp, a.gt, opt(a.ap40, 3), opt(k.ap40, 3)))
                    .collect();
                let _ = writeln!(s, "| {} | {} |", m.mode, cells.join(" | "));
            }

            let _ = writeln!(s, "\n## By class group, all ranges (IoU ≥ {})\n", self.iou);
            let _ = writeln!(
                s,
                "| mode | vehicle: true/gt · FP · AP40 | person: true/gt · FP · AP40 |\n|---|---|---|"
            );
            for (m, e) in &labelled {
                let cells: Vec<String> = e
                    .iou
                    .groups
                    .iter()
                    .map(|g| format!("{}/{} · {} · {}", g.tp, g.gt, g.fp, opt(g.ap40, 3)))
                    .collect();
                let _ = writeln!(s, "| {} | {} |", m.mode, cells.join(" | "));
            }
            s.push_str(&self.height_section());
            s.push_str(&official_table(&labelled));
        }

        let _ = writeln!(s, "\n## Cost\n");
        let _ = writeln!(
            s,
            "Per-stage time in milliseconds, mean / p50 / p95 over the frames (`near` runs beside stereo and `far`; \
             `far` includes tiling and SR in the SR modes; `client` is the time per frame the caller saw).\n"
        );
        let stages: Vec<&str> = self
            .modes
            .first()
            .map(|m| m.latency_ms.iter().map(|l| l.stage.as_str()).collect())
            .unwrap_or_default();
        let _ = writeln!(
            s,
            "| mode | detections/frame | SR frames | SR pixels | tiles/frame | {} |\n|---|---|---|---|---|{}",
            stages.join(" | "),
            "---|".repeat(stages.len())
        );
        for m in &self.modes {
            let cells: Vec<String> = m
                .latency_ms
                .iter()
                .map(|l| format!("{:.0} / {:.0} / {:.0}", l.mean, l.p50, l.p95))
                .collect();
            let _ = writeln!(
                s,
                "| {} | {:.1} | {:.0} % | {:.1} % | {:.1} | {} |",
                m.mode,
                m.detections_per_frame,
                100.0 * m.sr_activation_ratio,
                100.0 * m.sr_pixel_share,
                m.tiles_per_frame,
                cells.join(" | ")
            );
        }
        s.push_str(&self.timeline_section());
        s.push_str(&self.tracks_section());
        s
    }

    /// The comparisons as a table: per mode and metric, the difference from the reference in each
    /// range with its 95 % interval, "within noise" where the interval holds 0.
    pub fn comparison_table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "| mode − {} | {} | all |\n|---|{}---|",
            self.reference.as_deref().unwrap_or("reference"),
            BIN_NAMES.iter().map(|b| bin_title(b)).collect::<Vec<_>>().join(" | "),
            "---|".repeat(4)
        );
        let mut modes: Vec<&str> = self.comparisons.iter().map(|c| c.mode.as_str()).collect();
        modes.dedup();
        for mode in modes {
            for metric in Metric::ALL {
                let cells: Vec<String> = RANGES
                    .iter()
                    .map(|r| {
                        self.comparisons
                            .iter()
                            .find(|c| c.mode == mode && c.metric == metric && c.range == *r)
                            .map_or("–".into(), |c| interval_cell(&c.interval()))
                    })
                    .collect();
                let _ = writeln!(s, "| {mode}: {} | {} |", metric.as_str().replace('_', " "), cells.join(" | "));
            }
        }
        s
    }

    fn comparison_section(&self) -> String {
        let (Some(reference), false) = (&self.reference, self.comparisons.is_empty()) else {
            return String::new();
        };
        format!(
            "\n## Differences from `{reference}` (paired bootstrap, 95 % interval)\n\n\
             Mode minus `{reference}`, summed over the {} labelled frames, with the 2.5th–97.5th percentile of {} \
             resamples of the frames (with replacement, the same frames for both modes; seed {:#x}). \
             *within noise*: the interval holds 0. True detections by the label's distance, false positives by \
             their own estimated distance.\n\n{}",
            self.dataset.labelled_frames,
            self.bootstrap.resamples,
            self.bootstrap.seed,
            self.comparison_table()
        )
    }

    /// Per mode against the reference: objects both found, only one found, neither found.
    fn who_found_what_section(&self) -> String {
        let Some(reference) = &self.reference else { return String::new() };
        if self.objects.is_empty() {
            return String::new();
        }
        let mut s = format!(
            "\n## Who found what (against `{reference}`)\n\n\
             Ground-truth objects by who found them (all ranges / at 30 m or more). `report.json` lists every object \
             with each mode's score; `missed_<mode>_vs_{reference}.png` shows the objects one found and the other \
             missed, `fp_far_<mode>.png` each mode's false positives at 30 m or more.\n\n\
             | mode | found by both | only `{reference}` | only the mode | by neither | false positives ≥ 30 m |\n\
             |---|---|---|---|---|---|\n"
        );
        for m in self.modes.iter().filter(|m| &m.mode != reference) {
            let count = |a: bool, b: bool| {
                let sel = |far: bool| {
                    self.objects
                        .iter()
                        .filter(|o| o.found(reference) == a && o.found(&m.mode) == b && (!far || o.distance_m >= objects::FAR_FP_M))
                        .count()
                };
                format!("{} / {}", sel(false), sel(true))
            };
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} |",
                m.mode,
                count(true, true),
                count(true, false),
                count(false, true),
                count(false, false),
                m.far_false_positives.len()
            );
        }
        s
    }

    /// The tracks of each mode's run over a sequence (those followed over at least
    /// [`TRACK_TABLE_MIN_FRAMES`] frames, at most [`TRACK_TABLE_ROWS`] a mode).
    fn tracks_section(&self) -> String {
        let mut s = String::new();
        let with: Vec<&ModeReport> = self.modes.iter().filter(|m| !m.tracks.is_empty()).collect();
        if with.is_empty() {
            return s;
        }
        let _ = writeln!(
            s,
            "\n## Tracks\n\nEach detection's track over the frames (the offline run): frames it was detected in, its \
             filtered distance at its first and last detection, the median of its closing speeds (negative: moving away) \
             and its least time to contact. Tracks followed over {TRACK_TABLE_MIN_FRAMES} frames or more, longest first \
             (at most {TRACK_TABLE_ROWS} a mode).\n\n\
             | mode | id | class | frames | first → last | distance first → last | median closing | least TTC |\n\
             |---|---|---|---|---|---|---|---|"
        );
        let m1 = |v: Option<f32>, unit: &str| v.map_or("–".to_string(), |v| format!("{v:.1} {unit}"));
        for m in with {
            let rows = m
                .tracks
                .iter()
                .filter(|t| t.frames >= TRACK_TABLE_MIN_FRAMES)
                .take(TRACK_TABLE_ROWS);
            for t in rows {
                let _ = writeln!(
                    s,
                    "| {} | {} | {} | {} | {} → {} | {} → {} | {} | {} |",
                    m.mode,
                    t.id,
                    t.class_name,
                    t.frames,
                    t.first_frame,
                    t.last_frame,
                    m1(t.first_distance_m, "m"),
                    m1(t.last_distance_m, "m"),
                    m1(t.median_closing_mps, "m/s"),
                    m1(t.min_time_to_contact_s, "s")
                );
            }
        }
        s
    }

    /// Paced runs (late frames) and the learner's course over the frames.
    fn timeline_section(&self) -> String {
        let mut s = String::new();
        let paced: Vec<(&ModeReport, &Realtime)> = self.modes.iter().filter_map(|m| m.realtime.as_ref().map(|r| (m, r))).collect();
        if !paced.is_empty() {
            let _ = writeln!(
                s,
                "\n## Real time (frames sent at the pace of their time stamps)\n\n\
                 Each frame was sent when due, stamped as captured then, after an offline run of the same frames. \
                 Latency: from the frame being due to its answer (frames the sidecar processed). Late: no answer of its \
                 own before the next frame was due (answered after it, or skipped). Processed: frames not skipped; \
                 forecast: skipped frames answered with their tracks' forecast. Agreement: the share of the offline \
                 run's detections contained (same class group, IoU ≥ 0.5) in the answer the client had when each frame \
                 was due (Li et al., ECCV 2020); with forecasts, that answer may be a forecast and its tracked boxes \
                 are carried to the due time by their velocity; beside them the offline answers one frame late, what a \
                 stream that is never late gets without forecasting. Own answers: each frame judged by its own answer \
                 whenever it came, what the real-time budget and the skipped frames cost apart from lateness.\n\n\
                 | mode | frames | frame interval | late | processed | skipped | forecast | latency p50 | latency p95 | latency max | agreement | with forecasts | one frame late | own answers |\n\
                 |---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
            );
            let pct = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{:.1} %", 100.0 * v));
            for (m, r) in &paced {
                let skipped: Vec<String> = r.skipped.iter().map(|(k, v)| format!("{v} {k}")).collect();
                let (agree, fc, floor, own) = r.agreement.as_ref().map_or(("–".into(), "–".into(), "–".into(), "–".into()), |a| {
                    (
                        format!("{} ({} of {})", pct(a.share), a.contained, a.offline_detections),
                        format!(
                            "{} ({} of {})",
                            pct(a.share_with_forecasts),
                            a.contained_with_forecasts,
                            a.offline_detections
                        ),
                        pct(a.one_frame_late_share),
                        pct(a.share_own),
                    )
                });
                let _ = writeln!(
                    s,
                    "| {} | {} | {:.0} ms | {} ({:.0} %) | {} ({:.0} %) | {} | {} | {:.0} ms | {:.0} ms | {:.0} ms | {agree} | {fc} | {floor} | {own} |",
                    m.mode,
                    r.frames,
                    r.interval_ms,
                    r.late_frames,
                    100.0 * r.late_share,
                    r.processed,
                    100.0 * r.processed_share,
                    if skipped.is_empty() { "0".to_string() } else { skipped.join(", ") },
                    r.forecast_frames,
                    r.latency_ms.p50,
                    r.latency_ms.p95,
                    r.latency_ms.max
                );
            }
            let stages: Vec<&str> = paced[0].1.stages_ms.iter().map(|l| l.stage.as_str()).collect();
            let _ = writeln!(
                s,
                "\nThe sidecar's stage times on the streamed frames it processed, p50 / p95 ms (near and far overlap):\n\n| mode | {} |\n|---|{}",
                stages.join(" | "),
                "---|".repeat(stages.len())
            );
            for (m, r) in &paced {
                let cells: Vec<String> = r.stages_ms.iter().map(|l| format!("{:.0} / {:.0}", l.p50, l.p95)).collect();
                let _ = writeln!(s, "| {} | {} |", m.mode, cells.join(" | "));
            }
            if paced.iter().any(|(_, r)| !r.recall.is_empty()) {
                let _ = writeln!(
                    s,
                    "\nRecall by range, offline / streaming (the answer at each frame's due time):\n\n| mode | {} |\n|---|{}",
                    paced
                        .iter()
                        .find(|(_, r)| !r.recall.is_empty())
                        .map(|(_, r)| {
                            r.recall
                                .iter()
                                .map(|x| if x.range == "all" { "all".to_string() } else { bin_title(&x.range) })
                                .collect::<Vec<_>>()
                                .join(" | ")
                        })
                        .unwrap_or_default(),
                    "---|".repeat(BIN_NAMES.len() + 1)
                );
                for (m, r) in paced.iter().filter(|(_, r)| !r.recall.is_empty()) {
                    let cells: Vec<String> = r
                        .recall
                        .iter()
                        .map(|x| format!("{} / {} of {}", x.offline_tp, x.streaming_tp, x.gt))
                        .collect();
                    let _ = writeln!(s, "| {} | {} |", m.mode, cells.join(" | "));
                }
            }
        }
        for m in &self.modes {
            let (Some(first), Some(last)) = (m.timeline.first(), m.timeline.last()) else {
                continue;
            };
            if let (Some(p0), Some(p1), Some(t0), Some(t1)) = (&first.phase, &last.phase, first.threshold, last.threshold) {
                let _ = writeln!(
                    s,
                    "\n`{}`'s learner: phase {p0} → {p1}, threshold {t0:.3} → {t1:.3}, activation ratio {:.2} at the end \
                     (timeline.png).",
                    m.mode,
                    last.activation_ratio.unwrap_or(f64::NAN)
                );
            }
        }
        s
    }
}

/// A signed count: `+3`, `-2`, `0`; halves where an interval end falls between two counts.
fn signed(x: f64) -> String {
    if x == 0.0 {
        "0".into()
    } else if (x - x.round()).abs() < 1e-9 {
        format!("{x:+.0}")
    } else {
        format!("{x:+.1}")
    }
}

/// `+3 [+1, +5]`, or `+1 [-1, +3] within noise`.
fn interval_cell(i: &Interval) -> String {
    let cell = format!("{} [{}, {}]", signed(i.diff), signed(i.ci95[0]), signed(i.ci95[1]));
    if i.within_noise() {
        format!("{cell} within noise")
    } else {
        format!("**{cell}**")
    }
}

/// The section of protocol `kitti-official` (empty under the grouped protocols).
fn official_table(labelled: &[(&ModeReport, &ModeEval)]) -> String {
    let rows: Vec<(&str, &OfficialSummary)> = labelled
        .iter()
        .filter_map(|(m, e)| e.official.as_ref().map(|o| (m.mode.as_str(), o)))
        .collect();
    let Some((_, first)) = rows.first() else {
        return String::new();
    };
    let mut s = String::from(
        "\n## KITTI official protocol (2-D boxes, AP_R40 at real recall steps)\n\n\
         Per class and difficulty, each matched on its own (IoU > 0.7 Car, > 0.5 Pedestrian/Cyclist; Van and \
         Person_sitting ignored; boxes up to the minimum height ignored; DontCare absorbs false detections it \
         covers by more than the IoU). Cells: AP_R40 · true/valid labels · false. On a set this small the \
         official code's own AP_R40 is deflated: do not quote it (docs/EVALUATION.md).\n\n",
    );
    let heads: Vec<String> = first.rows.iter().map(|r| format!("{} {}", r.class, r.difficulty)).collect();
    let _ = writeln!(s, "| mode | {} |\n|---|{}", heads.join(" | "), "---|".repeat(heads.len()));
    for (mode, o) in &rows {
        let cells: Vec<String> = o
            .rows
            .iter()
            .map(|r| format!("{} · {}/{} · {}", opt(r.ap_r40, 3), r.tp, r.gt, r.fp))
            .collect();
        let _ = writeln!(s, "| {mode} | {} |", cells.join(" | "));
    }
    s
}

/// Tracks shorter than this (frames detected) are left out of `report.md`'s track table.
pub const TRACK_TABLE_MIN_FRAMES: usize = 3;
/// Rows of the track table per mode.
pub const TRACK_TABLE_ROWS: usize = 20;

/// The COCO category of a group (1 vehicle, 2 person).
pub fn coco_category(g: Group) -> u32 {
    match g {
        Group::Vehicle => 1,
        Group::Person => 2,
    }
}

fn coco_box(b: &crate::frame::BBox) -> [f32; 4] {
    [b.x1, b.y1, b.width(), b.height()]
}

/// COCO image ids: 1, 2, … in frame order.
fn image_ids(frames: &[FrameRecord]) -> BTreeMap<&str, usize> {
    frames.iter().enumerate().map(|(i, f)| (f.frame_id.as_str(), i + 1)).collect()
}

/// The labels as a COCO ground-truth file: mapped classes as annotations (with their KITTI class,
/// distance and difficulty as extra fields), DontCare regions as `iscrowd` annotations of both
/// categories under protocol `kitti` (COCO then ignores detections inside them, as we do).
pub fn coco_ground_truth(frames: &[FrameRecord], labels: &BTreeMap<String, Vec<KittiLabel>>, protocol: Protocol) -> serde_json::Value {
    let ids = image_ids(frames);
    let mut images = Vec::new();
    let mut annotations = Vec::new();
    for f in frames {
        let Some(ls) = labels.get(&f.frame_id) else { continue };
        let image_id = ids.get(f.frame_id.as_str()).copied().unwrap_or(0);
        images.push(serde_json::json!({"id": image_id, "file_name": format!("{}.png", f.frame_id), "frame_id": f.frame_id, "width": f.width, "height": f.height}));
        for l in ls {
            let mut push = |category: u32, crowd: u8| {
                annotations.push(serde_json::json!({
                    "id": annotations.len() + 1, "image_id": image_id, "category_id": category, "bbox": coco_box(&l.bbox),
                    "area": l.bbox.area(), "iscrowd": crowd, "kitti_class": l.class, "distance_m": l.distance_m(),
                    "difficulty": matching::difficulty_of(l).map(|d| DIFFICULTIES[d].name),
                }));
            };
            match matching::kitti_group(&l.class, protocol) {
                Some(g) => push(coco_category(g), 0),
                None if l.class == "DontCare" && protocol != Protocol::Reference => {
                    for g in Group::ALL {
                        push(coco_category(g), 1);
                    }
                }
                None => {}
            }
        }
    }
    serde_json::json!({
        "info": {"description": "KITTI label_2 as COCO (farsight)", "protocol": protocol.as_str()},
        "images": images,
        "annotations": annotations,
        "categories": [{"id": 1, "name": "vehicle"}, {"id": 2, "name": "person"}],
    })
}

/// One mode's detections as COCO results (mapped classes only), with class, distance and branch as
/// extra fields, and on a sequence each detection's track (id, age, hits, distance, closing
/// speed, time to contact).
pub fn coco_results(run: &ModeRun) -> serde_json::Value {
    let ids = image_ids(&run.frames);
    let mut out = Vec::new();
    for f in &run.frames {
        let image_id = ids.get(f.frame_id.as_str()).copied().unwrap_or(0);
        for d in &f.detections {
            if let Some(g) = matching::detection_group(&d.class_name) {
                let mut r = serde_json::json!({
                    "image_id": image_id, "category_id": coco_category(g), "bbox": coco_box(&d.bbox), "score": d.score,
                    "class": d.class_name, "distance_m": d.distance_m, "branch": d.branch.as_str(),
                });
                if let Some(t) = &d.track {
                    r["track"] = serde_json::json!({
                        "id": t.id, "age": t.age, "hits": t.hits, "distance_m": t.distance_m,
                        "closing_speed_mps": t.closing_speed_mps, "time_to_contact_s": t.time_to_contact_s,
                    });
                }
                out.push(r);
            }
        }
    }
    serde_json::Value::Array(out)
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), ReportError> {
    std::fs::write(path, bytes).map_err(|source| ReportError::Write {
        path: path.display().to_string(),
        source,
    })
}

/// Writes `report.json`, `report.md`, `results_<mode>.json` and (with labels) `gt_coco.json`
/// into `out` (created). Returns the files written.
pub fn write(
    out: &Path,
    report: &Report,
    runs: &[ModeRun],
    labels: &BTreeMap<String, Vec<KittiLabel>>,
) -> Result<Vec<PathBuf>, ReportError> {
    std::fs::create_dir_all(out).map_err(|source| ReportError::Write {
        path: out.display().to_string(),
        source,
    })?;
    let mut files = Vec::new();
    let mut put = |name: String, bytes: Vec<u8>| -> Result<(), ReportError> {
        let p = out.join(name);
        write_file(&p, &bytes)?;
        files.push(p);
        Ok(())
    };
    put("report.json".into(), serde_json::to_vec_pretty(report)?)?;
    put("report.md".into(), report.markdown().into_bytes())?;
    for run in runs {
        put(
            format!("results_{}.json", run.mode.as_str()),
            serde_json::to_vec(&coco_results(run))?,
        )?;
    }
    if let (false, Some(run)) = (labels.is_empty(), runs.first()) {
        put(
            "gt_coco.json".into(),
            serde_json::to_vec(&coco_ground_truth(&run.frames, labels, report.protocol))?,
        )?;
    }
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{BBox, Branch, Detection, Tile};
    use crate::pipeline::StageTimings;

    fn record(id: &str, dets: Vec<Detection>, tiles: Vec<Tile>, total: f64) -> FrameRecord {
        FrameRecord {
            frame_id: id.into(),
            width: 100,
            height: 50,
            stereo: false,
            detections: dets,
            tiles,
            timings: StageTimings {
                total,
                ..Default::default()
            },
            client_ms: total + 1.0,
            depth: None,
            decision: None,
            far_yield: None,
            t_s: None,
            learner: None,
            paced: None,
            skipped: None,
            forecast: false,
            tracks: None,
        }
    }

    #[test]
    fn report_figures_and_coco_files() {
        let car = |b: [f32; 4], s: f32| Detection {
            bbox: BBox::new(b[0], b[1], b[2], b[3]),
            score: s,
            class_id: 2,
            class_name: "car".into(),
            distance_m: Some(20.0),
            branch: Branch::Far,
            track: None,
        };
        let label = |class: &str, b: [f32; 4]| KittiLabel {
            class: class.into(),
            truncated: 0.0,
            occluded: 0,
            bbox: BBox::new(b[0], b[1], b[2], b[3]),
            location: [0.0, 0.0, 20.0],
        };
        let tile = Tile {
            x: 0,
            y: 0,
            width: 10,
            height: 25,
            scale: 4,
            depth_m: None,
        };
        let run = ModeRun {
            mode: Mode::Dynamic,
            streamed: None,
            frames: vec![
                record(
                    "a",
                    vec![car([0., 0., 10., 10.], 0.9), car([50., 0., 60., 10.], 0.4)],
                    vec![tile.clone()],
                    10.0,
                ),
                record("b", vec![], vec![], 30.0),
            ],
        };
        let mut labels = BTreeMap::new();
        labels.insert(
            "a".to_string(),
            vec![label("Car", [0., 0., 10., 10.]), label("DontCare", [80., 0., 90., 10.])],
        );
        labels.insert("b".to_string(), vec![label("Pedestrian", [0., 0., 10., 30.])]);
        let info = DatasetInfo {
            path: "x".into(),
            layout: "object".into(),
            frames: 2,
            labelled_frames: 2,
            stereo_frames: 0,
            resample: 1.0,
        };
        let r = build("test", info, std::slice::from_ref(&run), &labels, Protocol::Kitti, 0.5, None);
        let m = &r.modes[0];
        assert_eq!(m.detections_per_frame, 1.0);
        assert_eq!(m.sr_activation_ratio, 0.5);
        assert_eq!(m.sr_pixel_share, 250.0 / 10_000.0);
        let total = m.latency_ms.iter().find(|l| l.stage == "total").unwrap();
        assert_eq!((total.mean, total.p50), (20.0, 20.0));
        let e = m.eval.as_ref().unwrap();
        assert_eq!((e.iou.all.gt, e.iou.all.tp, e.iou.all.fp), (2, 1, 1));
        assert_eq!(e.iou.all.fp_per_frame, 0.5);
        assert_eq!(e.iou.bins[0].recall, Some(0.5));
        assert_eq!((m.per_frame[0].tp, m.per_frame[0].fp), (Some(1), Some(1)));
        let md = r.markdown();
        assert!(md.contains("| dynamic | 1 | 0 | 0 | 0 | 0.50 | 0.50 |"), "{md}");

        let gt = coco_ground_truth(&run.frames, &labels, Protocol::Kitti);
        assert_eq!(gt["images"].as_array().unwrap().len(), 2);
        let anns = gt["annotations"].as_array().unwrap();
        // Car, DontCare twice (as crowd regions of both categories), Pedestrian.
        assert_eq!(anns.len(), 4);
        assert_eq!(anns[1]["iscrowd"], 1);
        assert_eq!(anns[3]["category_id"], 2);
        assert_eq!(anns[3]["bbox"], serde_json::json!([0.0, 0.0, 10.0, 30.0]));
        let res = coco_results(&run);
        assert_eq!(res.as_array().unwrap().len(), 2);
        assert_eq!(res[0]["image_id"], 1);
        assert_eq!(res[0]["bbox"], serde_json::json!([0.0, 0.0, 10.0, 10.0]));
        let reference = coco_ground_truth(&run.frames, &labels, Protocol::Reference);
        assert_eq!(reference["annotations"].as_array().unwrap().len(), 2);
    }

    #[test]
    fn comparisons_objects_and_curves_from_the_records() {
        let det = |class: &str, b: [f32; 4], s: f32, z: f32| Detection {
            bbox: BBox::new(b[0], b[1], b[2], b[3]),
            score: s,
            class_id: 0,
            class_name: class.into(),
            distance_m: Some(z),
            branch: Branch::Far,
            track: None,
        };
        let label = |b: [f32; 4], z: f32| KittiLabel {
            class: "Car".into(),
            truncated: 0.0,
            occluded: 0,
            bbox: BBox::new(b[0], b[1], b[2], b[3]),
            location: [0.0, 0.0, z],
        };
        // Six frames, each with a near car (both modes find it) and a far car at 60 m: `dynamic`
        // finds the far car on every frame, `sahi` on none but gets a loose box near it (IoU 0.33)
        // and, on frame 0, a false positive at 40 m.
        let ids: Vec<String> = (0..6).map(|i| format!("f{i}")).collect();
        let mut labels = BTreeMap::new();
        for id in &ids {
            labels.insert(
                id.clone(),
                vec![label([0., 0., 40., 40.], 12.0), label([200., 0., 210., 10.], 60.0)],
            );
        }
        let frames = |far: bool| -> Vec<FrameRecord> {
            ids.iter()
                .enumerate()
                .map(|(i, id)| {
                    let mut d = vec![det("car", [0., 0., 40., 40.], 0.9, 12.0)];
                    if far {
                        d.push(det("car", [200., 0., 210., 10.], 0.6, 58.0));
                    } else {
                        d.push(det("car", [200., 0., 230., 10.], 0.5, 58.0));
                        if i == 0 {
                            d.push(det("truck", [400., 0., 420., 10.], 0.3, 40.0));
                        }
                    }
                    record(id, d, vec![], 10.0)
                })
                .collect()
        };
        let runs = [
            ModeRun {
                mode: Mode::Dynamic,
                streamed: None,
                frames: frames(true),
            },
            ModeRun {
                mode: Mode::Sahi,
                streamed: None,
                frames: frames(false),
            },
        ];
        let info = DatasetInfo {
            path: "x".into(),
            layout: "object".into(),
            frames: 6,
            labelled_frames: 6,
            stereo_frames: 0,
            resample: 1.0,
        };
        let r = build("test", info.clone(), &runs, &labels, Protocol::Kitti, 0.5, None);
        assert_eq!(r.reference.as_deref(), Some("sahi"));
        assert_eq!(r.comparisons.len(), 10);
        let find = |range: &str, metric: Metric| r.comparisons.iter().find(|c| c.range == range && c.metric == metric).unwrap();
        // +1 far car on every frame: +6, and every resample says +6.
        let far = find("50-100", Metric::TrueDetections);
        assert_eq!((far.mode.as_str(), far.diff, far.ci95), ("dynamic", 6.0, [6.0, 6.0]));
        assert_eq!(find("0-30", Metric::TrueDetections).ci95, [0.0, 0.0]);
        // sahi's loose boxes are false at 58 m, its truck at 40 m: dynamic has 7 fewer in all.
        assert_eq!(find("all", Metric::FalsePositives).diff, -7.0);
        let fp40 = find("30-50", Metric::FalsePositives);
        assert_eq!(fp40.diff, -1.0);
        assert!(fp40.interval().within_noise());
        let json = serde_json::to_value(&r.comparisons[0]).unwrap();
        let keys: Vec<&str> = json.as_object().unwrap().keys().map(String::as_str).collect();
        assert_eq!(keys, ["ci95", "diff", "metric", "mode", "range", "reference"]);
        assert_eq!(json["metric"], "true_detections");
        let md = r.markdown();
        assert!(
            md.contains("| dynamic: true detections | 0 [0, 0] within noise | 0 [0, 0] within noise | **+6 [+6, +6]** |"),
            "{md}"
        );
        assert!(md.contains("| dynamic | 6 / 0 | 0 / 0 | 6 / 6 | 0 / 0 | 0 |"), "{md}");

        // Who found what: the far cars, found by dynamic only; sahi's near miss is on record.
        assert_eq!(r.objects.len(), 12);
        let o = r.objects.iter().find(|o| o.frame == "f2" && o.label_index == 1).unwrap();
        assert_eq!((o.bin, o.found_by.clone()), ("50-100", vec!["dynamic".to_string()]));
        let miss = o.outcome("sahi").unwrap();
        assert_eq!((miss.found, miss.score), (false, Some(0.5)));
        assert!((miss.iou.unwrap() - 1.0 / 3.0).abs() < 1e-6);
        // The far false positives: sahi's 7 (six at 58 m, the truck at 40 m), highest score first.
        let sahi = r.mode("sahi").unwrap();
        assert_eq!(sahi.far_false_positives.len(), 7);
        assert_eq!(sahi.far_false_positives[6].class, "truck");
        assert!(r.mode("dynamic").unwrap().far_false_positives.is_empty());

        // The curves end where the tables do, and their AP40 is the tables' AP40.
        for m in &r.modes {
            let e = m.eval.as_ref().unwrap();
            for (c, b) in e.pr_curves.iter().zip(e.iou.bins.iter().chain(std::iter::once(&e.iou.all))) {
                assert_eq!((c.gt, c.ap40), (b.gt, b.ap40), "{} {}", m.mode, c.range);
                if let Some(last) = c.points.last() {
                    assert_eq!(Some(last[0]), b.recall);
                    assert_eq!(Some(last[1]), b.precision);
                }
            }
        }
        // An explicit reference; one that did not run falls back to the default.
        let r = build("test", info.clone(), &runs, &labels, Protocol::Kitti, 0.5, Some(Mode::Dynamic));
        assert_eq!((r.reference.as_deref(), r.comparisons[0].mode.as_str()), (Some("dynamic"), "sahi"));
        let r = build("test", info, &runs, &BTreeMap::new(), Protocol::Kitti, 0.5, Some(Mode::Baseline));
        assert!(r.reference.is_none() && r.comparisons.is_empty() && r.objects.is_empty());
        assert_eq!(r.modes[0].timeline.len(), 6);
    }
}
