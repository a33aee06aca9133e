//! `farsight calibrate`: fits the far branch's score tables from co-detections on unlabelled
//! drives, so a magnified crop's score ranks against the near branch's. It writes a score-table
//! file keyed by the two detectors' identities (`[fusion] score_table`, module
//! `pipeline::score_tables`); the shipped `config/score_tables.toml` was made by it.
//!
//! The near branch's score is the reference scale. For every frame of the drives, the near
//! branch runs on the whole frame and the far branch on every depth-scaled crop of the frame's
//! far field (no canvas budget). Each far box (not cut by its crop) is paired with the score the
//! near branch gave the same object — its box of the same class group with IoU ≥ 0.5 — or 0 when
//! the near branch has no box there. Per magnification, the isotonic (monotone,
//! pool-adjacent-violators) regression of that near score on the far score is the table: a far
//! box's calibrated score is the near branch's expected score for it, counting its silence as 0.
//! A far box the near branch would also give a high score ranks with near boxes of that score;
//! one only the far branch sees ranks below them, still in the list. No labels, no tuned
//! constant; refit on any camera by running this command on its own drives.

use std::collections::BTreeMap;
use std::path::PathBuf;

use opencv::core::MatTraitConst;
use serde::Serialize;

use crate::commands::args::ArgsError;
use crate::config::Config;
use crate::eval::kitti::{KittiError, KittiSource};
use crate::frame::{Branch, Frame};
use crate::pipeline::score_tables::Identity;
use crate::pipeline::{Mode, Pipeline, PipelineError};
use crate::stages::fusion::{calibration_key, BranchBox};

/// Least pairs for a magnification's table; with fewer, its scores stay as they are.
pub const MIN_PAIRS: usize = 10;
/// Most points of a fitted table (adjacent pools merged beyond it).
pub const MAX_POINTS: usize = 8;
/// IoU at which a near and a far box are one object (the detection criterion of the evaluation).
pub const PAIR_IOU: f32 = 0.5;

/// One magnification's fit.
#[derive(Debug, Clone, Serialize)]
pub struct Fit {
    pub magnification: u32,
    pub pairs: usize,
    /// Far boxes the near branch also found.
    pub paired: usize,
    /// Median far score ÷ near score over those.
    pub median_ratio: f64,
    /// `[far, near]` points; empty when there were fewer than [`MIN_PAIRS`] pairs.
    pub points: Vec<[f32; 2]>,
}

/// Score pairs `(far, near)` per magnification.
pub type Pairs = BTreeMap<u32, Vec<(f32, f32)>>;

/// Collects `(far score, near score or 0)` per magnification over `frames` (see the module docs).
pub fn collect(pipeline: &Pipeline, frames: &[Frame], mut on_frame: impl FnMut(&str, usize, usize)) -> Result<Pairs, PipelineError> {
    let mut pairs: Pairs = BTreeMap::new();
    let groups = &pipeline.config().fusion.merge_classes;
    let same_kind = |a: &str, b: &str| a == b || groups.iter().any(|g| g.iter().any(|c| c == a) && g.iter().any(|c| c == b));
    for frame in frames {
        let left = frame.left();
        let (w, h) = (left.cols(), left.rows());
        let (boxes, depth) = pipeline.branch_boxes(frame, Mode::Near)?;
        let near: Vec<&BranchBox> = boxes.iter().filter(|b| b.branch == Branch::Near).collect();
        // Every far crop of the frame, whatever the canvas budget.
        let mut tiles = pipeline.far_crops(&depth, &frame.calibration, w, h, usize::MAX)?;
        let far = pipeline.far_boxes(left, &mut tiles)?;
        let (mut paired, mut alone) = (0, 0);
        for f in far.iter().filter(|f| !f.cut) {
            let class = pipeline.far_detector().class_name(f.scored.class_id);
            let near_score = near
                .iter()
                .filter(|nb| same_kind(&nb.class_name, &class) && nb.scored.bbox.iou(&f.scored.bbox) >= PAIR_IOU)
                .map(|nb| nb.scored.score)
                .fold(None, |m: Option<f32>, s| Some(m.map_or(s, |m| m.max(s))));
            match near_score {
                Some(_) => paired += 1,
                None => alone += 1,
            }
            pairs
                .entry(f.magnification)
                .or_default()
                .push((f.scored.score, near_score.unwrap_or(0.0)));
        }
        on_frame(&frame.frame_id, paired, alone);
    }
    Ok(pairs)
}

/// Fits one table per magnification.
pub fn fit(pairs: &Pairs) -> Vec<Fit> {
    pairs
        .iter()
        .map(|(&m, p)| {
            let mut ratios: Vec<f64> = p
                .iter()
                .filter(|&&(_, n)| n > 0.0)
                .map(|&(f, n)| f64::from(f) / f64::from(n))
                .collect();
            ratios.sort_by(f64::total_cmp);
            Fit {
                magnification: m,
                pairs: p.len(),
                paired: ratios.len(),
                median_ratio: ratios.get(ratios.len() / 2).copied().unwrap_or(f64::NAN),
                points: if p.len() >= MIN_PAIRS {
                    isotonic(p, MAX_POINTS)
                } else {
                    Vec::new()
                },
            }
        })
        .collect()
}

/// Isotonic regression of `y` on `x` (pool adjacent violators, equal weights), as at most
/// `max_points` `[x, y]` points (pool means; adjacent pools merged, weighted, beyond that).
pub fn isotonic(pairs: &[(f32, f32)], max_points: usize) -> Vec<[f32; 2]> {
    let mut p: Vec<(f64, f64)> = pairs.iter().map(|&(x, y)| (f64::from(x), f64::from(y))).collect();
    p.sort_by(|a, b| a.0.total_cmp(&b.0));
    // Pools: (sum x, sum y, count).
    let mut pools: Vec<(f64, f64, f64)> = Vec::new();
    for (x, y) in p {
        pools.push((x, y, 1.0));
        while pools.len() > 1 {
            let (b, a) = (pools[pools.len() - 1], pools[pools.len() - 2]);
            // Merge while the mean falls, or equal x would give two points at one x.
            if b.1 / b.2 <= a.1 / a.2 || (b.0 / b.2 - a.0 / a.2).abs() < 1e-9 {
                pools.pop();
                let last = pools.len() - 1;
                pools[last] = (a.0 + b.0, a.1 + b.1, a.2 + b.2);
            } else {
                break;
            }
        }
    }
    while pools.len() > max_points.max(2) {
        // Merge the adjacent pair with the smallest combined count (keeps detail where data is).
        let i = (0..pools.len() - 1)
            .min_by(|&i, &j| (pools[i].2 + pools[i + 1].2).total_cmp(&(pools[j].2 + pools[j + 1].2)))
            .unwrap_or(0);
        let b = pools.remove(i + 1);
        let a = pools[i];
        pools[i] = (a.0 + b.0, a.1 + b.1, a.2 + b.2);
    }
    let round = |v: f64| ((v * 1000.0).round() / 1000.0) as f32;
    let mut out: Vec<[f32; 2]> = Vec::new();
    for (sx, sy, n) in pools {
        let pt = [round(sx / n), round(sy / n)];
        match out.last() {
            Some(l) if pt[0] <= l[0] => {}
            Some(l) if pt[1] < l[1] => out.push([pt[0], l[1]]),
            _ => out.push(pt),
        }
    }
    out
}

/// The fitted tables as a score-table file (module `pipeline::score_tables`): one `[[table]]`
/// keyed by the two detectors' identities, with a comment per magnification.
pub fn table_file(fits: &[Fit], source: &str, near: &Identity, far: &Identity) -> String {
    let q = |v: &str| toml::Value::String(v.to_string()).to_string();
    let id = |i: &Identity| q(i.sha256.as_deref().unwrap_or(""));
    let name = |i: &Identity| {
        q(&std::path::Path::new(&i.path)
            .file_name()
            .map_or_else(|| i.path.clone(), |n| n.to_string_lossy().into_owned()))
    };
    let mut s = format!(
        "# Fitted by `farsight calibrate` on {source}.\n\
         # Use it with `[fusion] score_table = \"<this file>\"` (or FARSIGHT__FUSION__SCORE_TABLE); it\n\
         # holds for these two models only (near {}, far {}).\n\
         [[table]]\nnear_model = {}\nnear_sha256 = {}\nfar_model = {}\nfar_sha256 = {}\nfitted_on = {}\n\n[table.points]\n",
        near.of,
        far.of,
        name(near),
        id(near),
        name(far),
        id(far),
        q(source)
    );
    for f in fits {
        if f.points.is_empty() {
            s.push_str(&format!(
                "# {}: {} far boxes (< {MIN_PAIRS}): left as it is\n",
                calibration_key(f.magnification),
                f.pairs
            ));
            continue;
        }
        let pts: Vec<String> = f.points.iter().map(|p| format!("[{}, {}]", p[0], p[1])).collect();
        s.push_str(&format!(
            "# {} far boxes, {} also found by the near branch (median far/near score {:.2})\n{} = [{}]\n",
            f.pairs,
            f.paired,
            f.median_ratio,
            calibration_key(f.magnification),
            pts.join(", ")
        ));
    }
    s
}

// ---- the `farsight calibrate` command ----------------------------------------------------------

#[derive(Debug, Clone, clap::Args)]
pub struct CalibrateArgs {
    /// KITTI folders (object, raw or odometry layout) of drives from the camera to calibrate —
    /// never the frames you evaluate on.
    #[arg(long, required = true, value_delimiter = ',')]
    pub kitti: Vec<PathBuf>,
    /// Also write the section into this file.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    #[error("{0}")]
    Usage(String),
    #[error(transparent)]
    Args(#[from] ArgsError),
    #[error("--kitti {dir}: {source}")]
    KittiDir { dir: String, source: KittiError },
    #[error(transparent)]
    Kitti(#[from] KittiError),
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
}

/// `farsight calibrate`: every frame of the drives, [`collect`], [`fit`], the section printed
/// (and written into `--out`).
pub fn command(cfg: &Config, a: &CalibrateArgs) -> Result<(), CalibrateError> {
    let pipeline = Pipeline::new(cfg)?;
    let mut frames = Vec::new();
    for dir in &a.kitti {
        let source = KittiSource::open(dir).map_err(|source| CalibrateError::KittiDir {
            dir: dir.display().to_string(),
            source,
        })?;
        for id in source.frame_ids()? {
            frames.push(source.frame(&id, cfg.limits.max_dim as u32)?);
        }
    }
    if frames.is_empty() {
        return Err(CalibrateError::Usage("--kitti: no frames".into()));
    }
    let pairs = collect(&pipeline, &frames, |id, paired, alone| {
        tracing::info!(frame = id, paired, alone, "calibrate")
    })?;
    let fits = fit(&pairs);
    let names: Vec<String> = a.kitti.iter().map(|d| d.display().to_string()).collect();
    let table = pipeline.score_table();
    if table.near.sha256.is_none() || table.far.sha256.is_none() {
        return Err(CalibrateError::Usage(format!(
            "cannot hash the detectors' model files ({}, {})",
            table.near.path, table.far.path
        )));
    }
    let section = table_file(
        &fits,
        &format!("{} ({} frames)", names.join(", "), frames.len()),
        &table.near,
        &table.far,
    );
    print!("{section}");
    if let Some(p) = &a.out {
        std::fs::write(p, &section).map_err(|source| ArgsError::Write {
            what: format!("--out: cannot write {}", p.display()),
            source,
        })?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::score_tables::TableFile;

    #[test]
    fn isotonic_is_monotone_and_pools_violators() {
        let pts = isotonic(&[(0.3, 0.2), (0.4, 0.35), (0.5, 0.3), (0.6, 0.5), (0.9, 0.6)], 8);
        // 0.4→0.35 and 0.5→0.3 violate: pooled into one point at x 0.45, y 0.325.
        assert_eq!(pts, vec![[0.3, 0.2], [0.45, 0.325], [0.6, 0.5], [0.9, 0.6]]);
        assert!(pts.windows(2).all(|w| w[1][0] > w[0][0] && w[1][1] >= w[0][1]));
        // Capped to the most points asked for, still monotone.
        let many: Vec<(f32, f32)> = (0..100).map(|i| (0.3 + i as f32 * 0.007, 0.2 + i as f32 * 0.004)).collect();
        let pts = isotonic(&many, 8);
        assert!(pts.len() <= 8 && pts.len() >= 2, "{pts:?}");
        assert!(pts.windows(2).all(|w| w[1][0] > w[0][0] && w[1][1] >= w[0][1]));
        // The fitted table is accepted by the fusion.
        crate::stages::fusion::ScoreMap::new(&pts).unwrap();
    }

    #[test]
    fn too_few_pairs_leave_a_magnification_alone() {
        let mut p: Pairs = BTreeMap::new();
        p.insert(2, vec![(0.5, 0.4); 3]);
        p.insert(4, (0..20).map(|i| (0.3 + i as f32 * 0.03, 0.2 + i as f32 * 0.02)).collect());
        let fits = fit(&p);
        assert!(fits[0].points.is_empty() && !fits[1].points.is_empty());
        let id = |sha: &str| Identity {
            path: format!("/m/{sha}.onnx"),
            sha256: Some(sha.repeat(64)),
            of: "file",
        };
        let t = table_file(&fits, "test \"drive\"", &id("a"), &id("b"));
        assert!(t.contains("far_x2: 3 far boxes") && t.contains("far_x4 = [["), "{t}");
        // The file is what the pipeline reads, keyed by both models.
        let parsed = TableFile::parse(&t, "t").unwrap();
        let table = parsed.find(&"a".repeat(64), &"b".repeat(64)).unwrap();
        assert_eq!(table.near_model, "a.onnx");
        assert_eq!(table.fitted_on, "test \"drive\"");
        assert!(table.points.contains_key("far_x4") && !table.points.contains_key("far_x2"));
    }
}
