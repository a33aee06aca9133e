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

use serde::Serialize;

use crate::eval::kitti::KittiLabel;
use crate::eval::matching::{self, Difficulty, EvalSummary, Evaluator, Group, MatchConfig, Protocol, SliceStats, DIFFICULTIES};
use crate::eval::official::{OfficialEvaluator, OfficialSummary};
use crate::frame::BIN_NAMES;
use crate::frame::{DepthMap, Detection, Tile};
use crate::pipeline::{Mode, StageTimings};

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("--out: cannot write {path}: {source}")]
    Write { path: String, source: std::io::Error },
    #[error("report: cannot serialise: {0}")]
    Json(#[from] serde_json::Error),
}

/// One frame's answer, from the pipeline or from a `DetectResponse`.
#[derive(Debug)]
pub struct FrameRecord {
    pub frame_id: String,
    pub width: i32,
    pub height: i32,
    pub stereo: bool,
    pub detections: Vec<Detection>,
    pub tiles: Vec<Tile>,
    pub timings: StageTimings,
    /// Time per frame as the caller saw it, milliseconds: the pipeline call (eval), or the time
    /// between consecutive answers on the stream, transport and decoding included (replay).
    pub client_ms: f64,
    /// The depth map, kept only for frames drawn as overlays.
    pub depth: Option<DepthMap>,
}

impl FrameRecord {
    /// Pixels of the frame that went through SR (the full frame for `full-sr`).
    pub fn sr_pixels(&self) -> i64 {
        self.tiles.iter().map(Tile::area).sum()
    }
    /// SR ran on this frame (as `farsight_sr_activations_total` counts it: at least one tile).
    pub fn sr_on(&self) -> bool {
        !self.tiles.is_empty()
    }
}

/// One mode's records over the frames, in order.
#[derive(Debug)]
pub struct ModeRun {
    pub mode: Mode,
    pub frames: Vec<FrameRecord>,
}

/// What was replayed.
#[derive(Debug, Clone, Serialize)]
pub struct DatasetInfo {
    pub path: String,
    /// `object` or `raw`.
    pub layout: String,
    pub frames: usize,
    /// Frames with a `label_2` file (the evaluation covers these).
    pub labelled_frames: usize,
    pub stereo_frames: usize,
}

/// Mean, median and 95th percentile of one stage, milliseconds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Latency {
    pub stage: String,
    pub mean: f64,
    pub p50: f64,
    pub p95: f64,
}

/// The evaluation of one mode, at the chosen IoU and at KITTI's (0.7 vehicles, 0.5 persons).
#[derive(Debug, Clone, Serialize)]
pub struct ModeEval {
    pub iou: EvalSummary,
    pub kitti_iou: EvalSummary,
    /// KITTI's own per-class protocol (`--protocol kitti-official` only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub official: Option<OfficialSummary>,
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
}

/// Linear-interpolated percentile (`q` in 0..=1) of unsorted values; NaN when empty.
pub fn percentile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
}

fn latency(stage: &str, values: &[f64]) -> Latency {
    let mean = if values.is_empty() {
        f64::NAN
    } else {
        values.iter().sum::<f64>() / values.len() as f64
    };
    Latency {
        stage: stage.into(),
        mean,
        p50: percentile(values, 0.5),
        p95: percentile(values, 0.95),
    }
}

/// Reads one stage's time from the pipeline's timings.
pub type StageTime = fn(&StageTimings) -> f64;

/// The stages reported, with how to read each.
pub const STAGES: [(&str, StageTime); 7] = [
    ("stereo", |t| t.stereo),
    ("tiling", |t| t.tiling),
    ("sr", |t| t.sr),
    ("near", |t| t.near),
    ("far", |t| t.far),
    ("fusion", |t| t.fusion),
    ("total", |t| t.total),
];

/// Builds the report. `labels` holds the frames that have ground truth.
pub fn build(
    source: &str,
    dataset: DatasetInfo,
    runs: &[ModeRun],
    labels: &BTreeMap<String, Vec<KittiLabel>>,
    protocol: Protocol,
    iou: f32,
) -> Report {
    let modes = runs
        .iter()
        .map(|run| {
            let n = run.frames.len().max(1) as f64;
            let mut at_iou = Evaluator::new(MatchConfig::new(protocol, iou));
            let mut at_kitti = Evaluator::new(MatchConfig::kitti_iou(protocol));
            let mut official = (protocol == Protocol::KittiOfficial).then(OfficialEvaluator::new);
            let mut per_frame = Vec::with_capacity(run.frames.len());
            for f in &run.frames {
                let (tp, fp) = match labels.get(&f.frame_id) {
                    Some(l) => {
                        let c = at_iou.add_frame(&f.detections, l).counts();
                        at_kitti.add_frame(&f.detections, l);
                        if let Some(o) = official.as_mut() {
                            o.add_frame(&f.detections, l);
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
            let mut latency_ms: Vec<Latency> = STAGES
                .iter()
                .map(|(name, get)| latency(name, &run.frames.iter().map(|f| get(&f.timings)).collect::<Vec<_>>()))
                .collect();
            latency_ms.push(latency("client", &run.frames.iter().map(|f| f.client_ms).collect::<Vec<_>>()));
            ModeReport {
                mode: run.mode.as_str().into(),
                frames: run.frames.len(),
                detections_per_frame: run.frames.iter().map(|f| f.detections.len()).sum::<usize>() as f64 / n,
                tiles_per_frame: run.frames.iter().map(|f| f.tiles.len()).sum::<usize>() as f64 / n,
                sr_activation_ratio: run.frames.iter().filter(|f| f.sr_on()).count() as f64 / n,
                sr_pixel_share: run.frames.iter().map(FrameRecord::sr_pixels).sum::<i64>() as f64 / pixels.max(1) as f64,
                latency_ms,
                eval: (!labels.is_empty()).then(|| ModeEval {
                    iou: at_iou.summary(),
                    kitti_iou: at_kitti.summary(),
                    official: official.as_ref().map(OfficialEvaluator::summary),
                }),
                per_frame,
            }
        })
        .collect();
    Report {
        source: source.into(),
        dataset,
        protocol,
        iou,
        bins: BIN_NAMES,
        difficulties: DIFFICULTIES,
        modes,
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

    /// All the tables, in Markdown.
    pub fn markdown(&self) -> String {
        let d = &self.dataset;
        let mut s = String::new();
        let _ = writeln!(s, "# farsight evaluation report\n");
        let _ = writeln!(
            s,
            "{} frames of `{}` (KITTI {} layout; {} stereo, the rest RGB-D from Velodyne; {} with labels), run by {}. \
             Protocol `{}`, IoU ≥ {} (KITTI IoU: 0.7 vehicles, 0.5 persons). Distance bins by the label's 3D distance; \
             false detections by their estimated distance.\n",
            d.frames,
            d.path,
            d.layout,
            d.stereo_frames,
            d.labelled_frames,
            self.source,
            self.protocol.as_str(),
            self.iou
        );
        let _ = writeln!(s, "## True detections by range (IoU ≥ {})\n", self.iou);
        s.push_str(&self.headline_table());
        let labelled = self.labelled();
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
        s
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

/// One mode's detections as COCO results (mapped classes only), with class, distance and branch as extra fields.
pub fn coco_results(run: &ModeRun) -> serde_json::Value {
    let ids = image_ids(&run.frames);
    let mut out = Vec::new();
    for f in &run.frames {
        let image_id = ids.get(f.frame_id.as_str()).copied().unwrap_or(0);
        for d in &f.detections {
            if let Some(g) = matching::detection_group(&d.class_name) {
                out.push(serde_json::json!({
                    "image_id": image_id, "category_id": coco_category(g), "bbox": coco_box(&d.bbox), "score": d.score,
                    "class": d.class_name, "distance_m": d.distance_m, "branch": d.branch.as_str(),
                }));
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
    use crate::frame::{BBox, Branch};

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
        }
    }

    #[test]
    fn percentiles_interpolate() {
        let v = [4.0, 1.0, 3.0, 2.0];
        assert_eq!(percentile(&v, 0.5), 2.5);
        assert_eq!(percentile(&v, 0.0), 1.0);
        assert_eq!(percentile(&v, 1.0), 4.0);
        assert!((percentile(&v, 0.95) - 3.85).abs() < 1e-12);
        assert!(percentile(&[], 0.5).is_nan());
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
        };
        let r = build("test", info, std::slice::from_ref(&run), &labels, Protocol::Kitti, 0.5);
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
}
