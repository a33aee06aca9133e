//! Sharded runs put back together. A run with `--shard I/N` (see [`Shard`]) leaves in its
//! output folder, beside its own report, `shard.json`: its frames' positions in the full frame
//! list, every mode's [`FrameRecord`]s, the labels of its frames and how the run was made; and
//! the depth maps of its overlay frames as float32 TIFF files (`depth_<mode>_<frame>.tiff`,
//! written and read by OpenCV). [`merge`] checks that the folders are the N shards of one run,
//! each once, and puts the records back in the full list's order; `farsight report merge` then
//! builds the report from them with the same code as an unsharded run, so counts, AP, per-frame
//! rows, COCO files and charts are those of one unsharded run (latency percentiles are over
//! all frames: pooled). Only mode `adaptive` differs: its learner saw every N-th frame.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

use opencv::core::Vector;
use opencv::imgcodecs;
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use crate::eval::kitti::KittiLabel;
use crate::eval::matching::Protocol;
use crate::eval::replay::{Shard, ShardInfo};
use crate::eval::report::{DatasetInfo, FrameRecord, ModeRun};
use crate::frame::DepthMap;

/// The file a shard leaves in its output folder.
pub const SHARD_FILE: &str = "shard.json";
/// Its format version.
pub const VERSION: u64 = 1;

#[derive(Debug, thiserror::Error)]
pub enum MergeError {
    /// One shard's files are missing or unreadable.
    #[error("{path}: {detail}")]
    Shard { path: String, detail: String },
    /// The folders are not the shards of one run, or not all of them.
    #[error("report merge: {0}")]
    Mismatch(String),
    #[error("--out: cannot write {path}: {detail}")]
    Write { path: String, detail: String },
}

/// How the run was made (the same in every shard of it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunMeta {
    /// `eval (in process)` or `replay over gRPC …` (merged: each shard's, once).
    pub source: String,
    /// The shard's own frames (`path` and `layout` are the dataset's).
    pub dataset: DatasetInfo,
    pub protocol: Protocol,
    pub iou: f32,
    pub camera_id: String,
}

/// `shard.json`: written borrowed (`&BTreeMap`, `&[ModeRun]`), read owned.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ShardFile<L, R> {
    version: u64,
    shard: Shard,
    total_frames: usize,
    /// 0-based positions in the full list of the shard's frames, in record order.
    positions: Vec<usize>,
    /// The overlay frames of the full run.
    overlay_ids: Vec<String>,
    run: RunMeta,
    labels: L,
    runs: R,
}

fn depth_file(dir: &Path, mode: &str, frame: &str) -> PathBuf {
    dir.join(format!("depth_{mode}_{frame}.tiff"))
}

/// Writes `shard.json` and the overlay frames' depth maps into `out` (created). Returns the
/// files written.
pub fn write(
    out: &Path,
    info: &ShardInfo,
    run: &RunMeta,
    labels: &BTreeMap<String, Vec<KittiLabel>>,
    runs: &[ModeRun],
) -> Result<Vec<PathBuf>, MergeError> {
    let werr = |p: &Path, detail: String| MergeError::Write {
        path: p.display().to_string(),
        detail,
    };
    std::fs::create_dir_all(out).map_err(|e| werr(out, e.to_string()))?;
    let mut files = Vec::new();
    for r in runs {
        for f in &r.frames {
            let Some(d) = &f.depth else { continue };
            let p = depth_file(out, r.mode.as_str(), &f.frame_id);
            let name = p.to_str().ok_or_else(|| werr(&p, "not UTF-8".into()))?;
            match imgcodecs::imwrite(name, &d.metres, &Vector::new()) {
                Ok(true) => files.push(p),
                Ok(false) => return Err(werr(&p, "OpenCV wrote nothing".into())),
                Err(e) => return Err(werr(&p, e.to_string())),
            }
        }
    }
    let doc = ShardFile {
        version: VERSION,
        shard: info.shard,
        total_frames: info.total_frames,
        positions: info.positions.clone(),
        overlay_ids: info.overlay_ids.clone(),
        run: run.clone(),
        labels,
        runs,
    };
    // Written last and renamed into place: a shard.json that exists is complete (the merge Job
    // of deploy/k8s waits for them).
    let p = out.join(SHARD_FILE);
    let tmp = out.join(format!(".{SHARD_FILE}.{}", std::process::id()));
    let bytes = serde_json::to_vec(&doc).map_err(|e| werr(&p, e.to_string()))?;
    std::fs::write(&tmp, bytes).map_err(|e| werr(&tmp, e.to_string()))?;
    std::fs::rename(&tmp, &p).map_err(|e| werr(&p, e.to_string()))?;
    files.push(p);
    Ok(files)
}

type Loaded = ShardFile<BTreeMap<String, Vec<KittiLabel>>, Vec<ModeRun>>;

fn read(dir: &Path) -> Result<Loaded, MergeError> {
    let p = dir.join(SHARD_FILE);
    let bad = |detail: String| MergeError::Shard {
        path: p.display().to_string(),
        detail,
    };
    let text = std::fs::read_to_string(&p).map_err(|e| {
        bad(format!(
            "cannot read ({e}); is {} the --out folder of a run with --shard?",
            dir.display()
        ))
    })?;
    #[derive(Deserialize)]
    struct Head {
        version: Option<u64>,
    }
    let head: Head = serde_json::from_str(&text).map_err(|e| bad(format!("not a shard file: {e}")))?;
    if head.version != Some(VERSION) {
        return Err(bad(format!(
            "version: {:?} is not supported (this farsight reads version {VERSION})",
            head.version
        )));
    }
    let mut de = serde_json::Deserializer::from_str(&text);
    let mut doc: Loaded = serde_path_to_error::deserialize(&mut de).map_err(|e| bad(format!("{}: {}", e.path(), e.inner())))?;
    for r in &mut doc.runs {
        for f in &mut r.frames {
            let dp = depth_file(dir, r.mode.as_str(), &f.frame_id);
            if !dp.is_file() {
                continue;
            }
            let name = dp.to_str().ok_or_else(|| bad(format!("{}: not UTF-8", dp.display())))?;
            let m = imgcodecs::imread(name, imgcodecs::IMREAD_UNCHANGED).map_err(|e| bad(format!("{}: {e}", dp.display())))?;
            if m.empty() || m.typ() != opencv::core::CV_32FC1 || m.cols() != f.width || m.rows() != f.height {
                return Err(bad(format!("{}: not a {}×{} float32 depth map", dp.display(), f.width, f.height)));
            }
            f.depth = Some(DepthMap { metres: m });
        }
    }
    Ok(doc)
}

/// The shards of one run put back together.
#[derive(Debug)]
pub struct Merged {
    pub run: RunMeta,
    pub shards: usize,
    /// Every mode's records over the full list, in its order.
    pub runs: Vec<ModeRun>,
    pub labels: BTreeMap<String, Vec<KittiLabel>>,
    pub overlay_ids: Vec<String>,
}

/// Reads the shard folders and checks they are the N shards of one run, each once, with
/// consistent records; then puts every mode's records back in the full list's order.
pub fn merge(dirs: &[PathBuf]) -> Result<Merged, MergeError> {
    let Some(first_dir) = dirs.first() else {
        return Err(MergeError::Mismatch("no shard folders given".into()));
    };
    let mut shards: Vec<(PathBuf, Loaded)> = Vec::with_capacity(dirs.len());
    for d in dirs {
        shards.push((d.clone(), read(d)?));
    }
    let (_, first) = &shards[0];
    let n = first.shard.count;
    let modes: Vec<_> = first.runs.iter().map(|r| r.mode).collect();
    let mut by_index: BTreeMap<usize, &Path> = BTreeMap::new();
    for (dir, s) in &shards {
        let differs = |what: &str, a: String, b: String| {
            MergeError::Mismatch(format!(
                "{} and {} are not shards of one run: {what} {a} vs {b}",
                first_dir.display(),
                dir.display()
            ))
        };
        let (a, b) = (&first.run, &s.run);
        if s.shard.count != n {
            return Err(differs("shard count", n.to_string(), s.shard.count.to_string()));
        }
        if s.total_frames != first.total_frames {
            return Err(differs(
                "frames in the full list",
                first.total_frames.to_string(),
                s.total_frames.to_string(),
            ));
        }
        for (what, x, y) in [
            ("dataset", &a.dataset.path, &b.dataset.path),
            ("layout", &a.dataset.layout, &b.dataset.layout),
            ("camera id", &a.camera_id, &b.camera_id),
        ] {
            if x != y {
                return Err(differs(what, format!("{x:?}"), format!("{y:?}")));
            }
        }
        if a.dataset.resample != b.dataset.resample {
            return Err(differs(
                "--resample",
                a.dataset.resample.to_string(),
                b.dataset.resample.to_string(),
            ));
        }
        if a.protocol != b.protocol || a.iou != b.iou {
            return Err(differs(
                "protocol/IoU",
                format!("{} {}", a.protocol.as_str(), a.iou),
                format!("{} {}", b.protocol.as_str(), b.iou),
            ));
        }
        let m: Vec<_> = s.runs.iter().map(|r| r.mode).collect();
        if m != modes {
            return Err(differs("modes", format!("{modes:?}"), format!("{m:?}")));
        }
        if s.overlay_ids != first.overlay_ids {
            return Err(differs(
                "overlay frames",
                format!("{:?}", first.overlay_ids),
                format!("{:?}", s.overlay_ids),
            ));
        }
        if let Some(other) = by_index.insert(s.shard.index, dir) {
            return Err(MergeError::Mismatch(format!(
                "shard {} is given twice: {} and {}",
                s.shard,
                other.display(),
                dir.display()
            )));
        }
        // The shard's records: one per position, the same frames in every mode.
        let bad = |detail: String| MergeError::Shard {
            path: dir.join(SHARD_FILE).display().to_string(),
            detail,
        };
        if let Some(p) = s.positions.iter().find(|&&p| !s.shard.contains(p) || p >= s.total_frames) {
            return Err(bad(format!("position {p} is not a frame of shard {}", s.shard)));
        }
        for r in &s.runs {
            if r.frames.len() != s.positions.len() {
                return Err(bad(format!(
                    "mode {}: {} records for {} frames",
                    r.mode,
                    r.frames.len(),
                    s.positions.len()
                )));
            }
            if let Some((x, y)) = r.frames.iter().zip(&s.runs[0].frames).find(|(x, y)| x.frame_id != y.frame_id) {
                return Err(bad(format!(
                    "mode {}: frame {:?} where mode {} has {:?}",
                    r.mode, x.frame_id, s.runs[0].mode, y.frame_id
                )));
            }
        }
    }
    let missing: Vec<String> = (1..=n).filter(|i| !by_index.contains_key(i)).map(|i| format!("{i}/{n}")).collect();
    if !missing.is_empty() {
        return Err(MergeError::Mismatch(format!(
            "shard {} missing ({} of {n} folders given)",
            missing.join(", "),
            by_index.len()
        )));
    }

    // Shards may have run differently (in process, against different sidecars): say each way once.
    let mut sources: Vec<String> = Vec::new();
    for (_, s) in &shards {
        if !sources.contains(&s.run.source) {
            sources.push(s.run.source.clone());
        }
    }
    let run_meta = RunMeta {
        source: sources.join(" + "),
        ..first.run.clone()
    };
    let overlay_ids = first.overlay_ids.clone();
    let total = first.total_frames;
    let mut stereo = 0;
    let mut labels = BTreeMap::new();
    let mut placed: Vec<Vec<Option<FrameRecord>>> = modes.iter().map(|_| (0..total).map(|_| None).collect()).collect();
    let mut ids: Vec<Option<String>> = vec![None; total];
    for (dir, s) in shards {
        stereo += s.run.dataset.stereo_frames;
        labels.extend(s.labels);
        for (k, r) in s.runs.into_iter().enumerate() {
            for (f, &p) in r.frames.into_iter().zip(&s.positions) {
                if k == 0 {
                    if ids[p].is_some() {
                        return Err(MergeError::Shard {
                            path: dir.join(SHARD_FILE).display().to_string(),
                            detail: format!("position {p} appears twice"),
                        });
                    }
                    ids[p] = Some(f.frame_id.clone());
                }
                placed[k][p] = Some(f);
            }
        }
    }
    if let Some(p) = ids.iter().position(Option::is_none) {
        return Err(MergeError::Mismatch(format!("no shard holds frame position {p} of {total}")));
    }
    let unique: HashSet<&String> = ids.iter().flatten().collect();
    if unique.len() != total {
        return Err(MergeError::Mismatch("a frame id appears at two positions".into()));
    }
    let runs = modes
        .iter()
        .zip(placed)
        .map(|(&mode, frames)| ModeRun::new(mode, frames.into_iter().flatten().collect()))
        .collect();
    let dataset = DatasetInfo {
        frames: total,
        labelled_frames: labels.len(),
        stereo_frames: stereo,
        ..run_meta.dataset.clone()
    };
    Ok(Merged {
        run: RunMeta { dataset, ..run_meta },
        shards: n,
        runs,
        labels,
        overlay_ids,
    })
}
