//! Detector measurements behind docs/DETECTORS.md, on the labelled KITTI frames of
//! `../shared/data/kitti/object` (or `--kitti DIR`):
//!
//! * `calls`: milliseconds per `detect()` call of each candidate (model × input size), all
//!   candidates loaded at once and called in turn on every frame, so they share the same load;
//!   true detections and false positives come from `farsight eval` (docs/DETECTORS.md has the
//!   commands).
//! * `heights`: each model's reliable object height. Every labelled car, van, truck, tram,
//!   pedestrian and cyclist of KITTI's Hard difficulty (≥ 25 px tall, occlusion ≤ 2,
//!   truncation ≤ 0.5) is cut out with half its height of context on every side, rescaled so
//!   the object is h px tall (area interpolation when shrinking, bicubic when enlarging, at
//!   most ×4 like the far path's SR), packed into 1248×384 canvases fed natively, and counted
//!   found when a detection of its group has IoU ≥ 0.5 with the rescaled label.
//!
//! * `curves`: each detector's reliability curve by camera scale. The frames are read as cameras
//!   of 1, 0.75, 0.5 and 0.35 times the recorded resolution (`--resample`: area filter, scaled
//!   calibration and label boxes), and pooled over the scales: (1) each detector fed the whole
//!   frame as the modes feed it — NanoDet and CenterNet natively (baseline's and sahi's input,
//!   scale 1) and letterboxed into 832×256 (the near branch's input, scale min(832/W, 256/H)) —
//!   every ground-truth object binned by its height in the detector's input pixels (its height in
//!   the resampled frame × that scale) and found when the report's matcher (protocol `kitti` or
//!   `--protocol`, IoU 0.5) matched it; (2) the far path's case: every object (occlusion ≤ 2,
//!   truncation ≤ 0.5) cut from the resampled frame with its height of context on every side
//!   (the least a far-path crop has), magnified ×1, ×2 and ×4 bicubic (×2, ×4: objects up to
//!   192 px tall after it), packed into native 1248×384 canvases, and binned by its height after
//!   magnification; found when a detection of its group has IoU ≥ 0.5 with the magnified label.
//!   Cells: recall (found/objects).
//!
//! ```text
//! cargo run --release --example detectors -- calls [--kitti DIR] [--rounds 2]
//! cargo run --release --example detectors -- heights [--kitti DIR]
//! cargo run --release --example detectors -- curves [--kitti DIR] [--scales 1,0.75,0.5,0.35] [--protocol kitti] [--chart PNG]
//! ```

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use farsight::config::Config;
use farsight::eval::heights::{HeightCounts, HEIGHT_BINS, HEIGHT_IOU};
use farsight::eval::kitti::{KittiDir, KittiLabel};
use farsight::eval::matching::{self, detection_group, kitti_group, Group, MatchConfig, Protocol, DIFFICULTIES};
use farsight::eval::plots;
use farsight::eval::resample::Resample;
use farsight::frame::{BBox, Branch, Detection};
use farsight::image_io;
use farsight::stages::detect::{Detector, DetectorConfig};
use opencv::core::{Mat, Rect, Size};
use opencv::imgproc;
use opencv::prelude::*;

/// A detector to measure: a name for the tables and its settings.
struct Candidate {
    name: &'static str,
    cfg: DetectorConfig,
}

fn centernet(resize: &str, w: i32, h: i32) -> DetectorConfig {
    DetectorConfig {
        model: "centernet-heads.onnx".into(),
        resize: resize.into(),
        input_width: w,
        input_height: h,
        intra_threads: 1,
        ..Default::default()
    }
}

fn nanodet(resize: &str, w: i32, h: i32) -> DetectorConfig {
    DetectorConfig {
        resize: resize.into(),
        input_width: w,
        input_height: h,
        intra_threads: 1,
        ..DetectorConfig::nanodet()
    }
}

/// Sizes from the frame geometry (1242×375): ×0.41 (the 512 letterbox's scale), ×2/3, native.
fn candidates() -> Vec<Candidate> {
    vec![
        Candidate {
            name: "CenterNet full model, letterbox 512x512",
            cfg: DetectorConfig {
                intra_threads: 1,
                ..Default::default()
            },
        },
        Candidate {
            name: "CenterNet heads, letterbox 512x512",
            cfg: centernet("letterbox", 512, 512),
        },
        Candidate {
            name: "CenterNet heads, 512x160",
            cfg: centernet("letterbox", 512, 160),
        },
        Candidate {
            name: "CenterNet heads, 832x256",
            cfg: centernet("letterbox", 832, 256),
        },
        Candidate {
            name: "CenterNet heads, native (1248x384)",
            cfg: centernet("native", 0, 0),
        },
        Candidate {
            name: "NanoDet, letterbox 416x416",
            cfg: nanodet("letterbox", 416, 416),
        },
        Candidate {
            name: "NanoDet, 832x256",
            cfg: nanodet("letterbox", 832, 256),
        },
        Candidate {
            name: "NanoDet, native (1248x384)",
            cfg: nanodet("native", 0, 0),
        },
    ]
}

fn load(cfg: &DetectorConfig, runtime: &farsight::inference::RuntimeConfig) -> Result<Detector> {
    Detector::new("detect.far", cfg, runtime, "").with_context(|| cfg.model.clone())
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let flag = |name: &str| args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned();
    let kitti = flag("--kitti")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/kitti/object"));
    let dir = KittiDir::new(&kitti);
    let ids = dir.frame_ids().with_context(|| format!("--kitti {}", kitti.display()))?;
    let runtime = Config::load_with_env(None, Vec::new())?.runtime;
    match args.first().map(String::as_str) {
        Some("calls") => {
            let rounds: usize = flag("--rounds").map(|r| r.parse()).transpose()?.unwrap_or(2);
            calls(&dir, &ids, &runtime, rounds)
        }
        Some("heights") => heights(&dir, &ids, &runtime),
        Some("curves") => {
            let scales = flag("--scales").unwrap_or_else(|| "1,0.75,0.5,0.35".into());
            let scales: Vec<Resample> = scales
                .split(',')
                .map(|s| s.parse::<Resample>().with_context(|| format!("--scales {s}")))
                .collect::<Result<_>>()?;
            let protocol: Protocol = flag("--protocol")
                .unwrap_or_else(|| "kitti".into())
                .parse()
                .map_err(anyhow::Error::msg)
                .context("--protocol")?;
            curves(&dir, &ids, &runtime, &scales, protocol, flag("--chart").map(PathBuf::from))
        }
        _ => bail!("usage: detectors calls|heights|curves [--kitti DIR] [--rounds N] [--scales S,…] [--protocol P]"),
    }
}

fn calls(dir: &KittiDir, ids: &[String], runtime: &farsight::inference::RuntimeConfig, rounds: usize) -> Result<()> {
    let cands = candidates();
    let dets: Vec<Detector> = cands.iter().map(|c| load(&c.cfg, runtime)).collect::<Result<_>>()?;
    let frames: Vec<Mat> = ids
        .iter()
        .map(|id| image_io::read_image("left", &dir.left_path(id), 4096).map_err(anyhow::Error::from))
        .collect::<Result<_>>()?;
    let mut ms = vec![Vec::new(); dets.len()];
    for _ in 0..rounds {
        for f in &frames {
            // Each frame through every candidate in turn: they share whatever else the machine does.
            for (d, m) in dets.iter().zip(ms.iter_mut()) {
                let t = Instant::now();
                d.detect(f)?;
                m.push(t.elapsed().as_secs_f64() * 1000.0);
            }
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let base = median(&mut ms[0].clone());
    println!("| candidate | input for 1242x375 | ms per call (median) | mean | ÷ CenterNet 512 |");
    println!("|---|---|---|---|---|");
    for ((c, d), m) in cands.iter().zip(&dets).zip(ms.iter_mut()) {
        let mean = m.iter().sum::<f64>() / m.len() as f64;
        let med = median(m);
        let (w, h) = d.input_size_for(1242, 375);
        println!("| {} | {w}x{h} | {med:.1} | {mean:.1} | {:.2} |", c.name, med / base);
    }
    println!("\n{} frames x {rounds} rounds, 1 intra-op thread each.", frames.len());
    Ok(())
}

/// Object heights (px) the harness rescales every object to.
const LADDER: [f32; 12] = [8.0, 12.0, 16.0, 24.0, 32.0, 48.0, 64.0, 96.0, 128.0, 192.0, 256.0, 384.0];
/// Largest magnification (the far path's SR goes up to ×4).
const MAX_MAGNIFICATION: f32 = 4.0;

struct Object {
    crop: Mat,
    /// The label in crop pixels.
    bbox: BBox,
    group: Group,
}

fn objects(dir: &KittiDir, ids: &[String]) -> Result<Vec<Object>> {
    let hard = DIFFICULTIES[2];
    let mut out = Vec::new();
    for id in ids {
        let img = image_io::read_image("left", &dir.left_path(id), 4096)?;
        let (iw, ih) = (img.cols() as f32, img.rows() as f32);
        let labels: Vec<KittiLabel> = dir.labels(id)?;
        for l in &labels {
            let Some(group) = kitti_group(&l.class, Protocol::Kitti) else {
                continue;
            };
            let b = l.bbox;
            if b.height() < hard.min_height_px || l.occluded > hard.max_occlusion || l.truncated > hard.max_truncation {
                continue;
            }
            let m = 0.5 * b.height();
            let (x0, y0) = ((b.x1 - m).max(0.0).floor() as i32, (b.y1 - m).max(0.0).floor() as i32);
            let (x1, y1) = ((b.x2 + m).min(iw).ceil() as i32, (b.y2 + m).min(ih).ceil() as i32);
            let r = Rect::new(x0, y0, x1 - x0, y1 - y0);
            out.push(Object {
                crop: Mat::roi(&img, r)?.try_clone()?,
                bbox: BBox::new(b.x1 - x0 as f32, b.y1 - y0 as f32, b.x2 - x0 as f32, b.y2 - y0 as f32),
                group,
            });
        }
    }
    Ok(out)
}

fn heights(dir: &KittiDir, ids: &[String], runtime: &farsight::inference::RuntimeConfig) -> Result<()> {
    let objs = objects(dir, ids)?;
    let models: Vec<(&str, DetectorConfig)> = vec![
        ("CenterNet", centernet("native", 1248, 384)),
        ("NanoDet", nanodet("native", 1248, 384)),
        (
            "NanoDet",
            DetectorConfig {
                conf_threshold: 0.4,
                ..nanodet("native", 1248, 384)
            },
        ),
    ];
    let groups = [("vehicles", Some(Group::Vehicle)), ("people", Some(Group::Person)), ("all", None)];
    println!(
        "{} objects ({} vehicles, {} people) from {} frames\n",
        objs.len(),
        objs.iter().filter(|o| o.group == Group::Vehicle).count(),
        objs.iter().filter(|o| o.group == Group::Person).count(),
        ids.len()
    );
    let mut bands = Vec::new();
    for (name, cfg) in models {
        let conf = cfg.conf_threshold;
        let det = load(
            &DetectorConfig {
                max_detections: 1000,
                ..cfg
            },
            runtime,
        )?;
        // found[rung][object] = Some(hit) where the object was measured at that height.
        let mut found: Vec<Vec<Option<bool>>> = Vec::new();
        for &h in &LADDER {
            let mut crops = Vec::new();
            let mut which = Vec::new();
            for (i, o) in objs.iter().enumerate() {
                let s = h / o.bbox.height();
                if s > MAX_MAGNIFICATION {
                    continue;
                }
                let size = Size::new(
                    ((o.crop.cols() as f32 * s).round() as i32).max(1),
                    ((o.crop.rows() as f32 * s).round() as i32).max(1),
                );
                let interp = if s < 1.0 { imgproc::INTER_AREA } else { imgproc::INTER_CUBIC };
                let mut m = Mat::default();
                imgproc::resize(&o.crop, &mut m, size, 0.0, 0.0, interp)?;
                crops.push(m);
                which.push(i);
            }
            let mut row = vec![None; objs.len()];
            for (boxes, &i) in det.detect_mosaic(&crops, 16)?.iter().zip(&which) {
                let o = &objs[i];
                let s = h / o.bbox.height();
                let want = BBox::new(o.bbox.x1 * s, o.bbox.y1 * s, o.bbox.x2 * s, o.bbox.y2 * s);
                let hit = boxes
                    .iter()
                    .any(|b| detection_group(&det.class_name(b.class_id)) == Some(o.group) && b.bbox.iou(&want) >= 0.5);
                row[i] = Some(hit);
            }
            found.push(row);
        }
        println!("### {name} (native, score >= {conf})\n");
        print!("| group |");
        for h in LADDER {
            print!(" {h} |");
        }
        println!("\n|---|{}", "---|".repeat(LADDER.len()));
        for (gname, g) in groups {
            print!("| {gname} |");
            let mut cells = Vec::new();
            for row in &found {
                let (n, k) = row
                    .iter()
                    .zip(&objs)
                    .filter(|(r, o)| r.is_some() && g.is_none_or(|g| o.group == g))
                    .fold((0, 0), |(n, k), (r, _)| (n + 1, k + r.unwrap_or(false) as usize));
                let rec = if n > 0 { k as f64 / n as f64 } else { f64::NAN };
                cells.push((k, n));
                print!(" {rec:.2} ({n}) |");
            }
            println!();
            let show = |b: Option<(f32, f32)>| b.map_or("none".to_string(), |(lo, hi)| format!("{lo}–{hi} px"));
            bands.push(format!(
                "| {name} (score >= {conf}) | {gname} | {} | {} | {} |",
                show(reliable_band(&cells, 0.8, 0)),
                show(reliable_band(&cells, 0.8, 1)),
                show(reliable_band(&cells, 0.5, 0)),
            ));
        }
        println!();
    }
    println!("Cells: recall (objects measured at that height; magnification capped at x{MAX_MAGNIFICATION}).\n");
    println!("| model | group | recall >= 0.8 | >= 0.8 but for one object | recall >= 0.5 |");
    println!("|---|---|---|---|---|");
    for b in bands {
        println!("{b}");
    }
    println!("\nBands: the longest run of heights (rungs of >= 10 objects) meeting the level.");
    Ok(())
}

/// The longest run of ladder rungs over which recall stays ≥ `level`, allowing `slack` objects
/// short of it (rungs with fewer than 10 objects are skipped): its first and last height.
fn reliable_band(cells: &[(usize, usize)], level: f64, slack: usize) -> Option<(f32, f32)> {
    let mut best: Option<(usize, usize)> = None;
    let mut run: Option<(usize, usize)> = None;
    for (i, &(k, n)) in cells.iter().enumerate() {
        if n < 10 {
            continue;
        }
        if (k + slack) as f64 >= level * n as f64 {
            let (a, _) = run.unwrap_or((i, i));
            run = Some((a, i));
            if best.is_none_or(|(x, y)| i - a > y - x) {
                best = Some((a, i));
            }
        } else {
            run = None;
        }
    }
    best.map(|(a, b)| (LADDER[a], LADDER[b]))
}

// ---- curves: reliability by camera scale ------------------------------------------------------

/// Magnifications of the far path's crops (1 = the crop as it is).
const MAGNIFICATIONS: [f32; 3] = [1.0, 2.0, 4.0];
/// The tallest object magnified (×2, ×4), pixels after magnification: beyond the far detector's
/// largest height (128 px) nothing is magnified, and every such object is in the top bin.
const MAX_MAGNIFIED_PX: f32 = 192.0;
/// Context around each cut object, in object heights on every side: the far path grows its
/// far-field regions by one expected object height on every side (`Tiling::far_crops`), so its
/// crops hold at least this much.
const CROP_CONTEXT: f32 = 1.0;

/// One object of a resampled frame, cut out for the magnified-crop measurement.
struct Cut {
    crop: Mat,
    /// The label in crop pixels.
    bbox: BBox,
    group: Group,
}

/// Counts per group: vehicles, people, all.
#[derive(Default, Clone, Copy)]
struct ByGroup {
    vehicle: HeightCounts,
    person: HeightCounts,
    all: HeightCounts,
}

impl ByGroup {
    fn add(&mut self, g: Group, h: f32, found: bool) {
        self.all.add(h, found);
        match g {
            Group::Vehicle => self.vehicle.add(h, found),
            Group::Person => self.person.add(h, found),
        }
    }
    fn rows(&self) -> [(&'static str, &HeightCounts); 3] {
        [("vehicles", &self.vehicle), ("people", &self.person), ("all", &self.all)]
    }
}

fn detections(det: &Detector, boxes: Vec<farsight::frame::Scored>) -> Vec<Detection> {
    boxes
        .into_iter()
        .map(|b| Detection {
            bbox: b.bbox,
            score: b.score,
            class_id: b.class_id,
            class_name: det.class_name(b.class_id),
            distance_m: None,
            branch: Branch::Near,
            track: None,
        })
        .collect()
}

fn cells(c: &HeightCounts) -> String {
    c.bins()
        .iter()
        .map(|b| match b.recall {
            Some(r) => format!(" {r:.2} ({}) |", b.gt),
            None => " – (0) |".into(),
        })
        .collect()
}

/// The smallest height bin from which recall stays ≥ `level` in every later bin (bins of fewer
/// than `min_n` objects are skipped; `slack` objects short of the level are allowed per bin).
fn reliable_from(c: &HeightCounts, level: f64, slack: usize, min_n: usize) -> Option<&'static str> {
    let ok = |b: usize| c.gt[b] < min_n || (c.tp[b] + slack) as f64 >= level * c.gt[b] as f64;
    (0..HEIGHT_BINS.len())
        .find(|&b| c.gt[b] >= min_n && (b..HEIGHT_BINS.len()).all(ok))
        .map(|b| HEIGHT_BINS[b])
}

fn header() -> String {
    let heads: Vec<String> = HEIGHT_BINS.iter().map(|b| format!("{} px", b.replace('-', "–"))).collect();
    format!(
        "| detector, input | group | {} |\n|---|---|{}",
        heads.join(" | "),
        "---|".repeat(heads.len())
    )
}

fn curves(
    dir: &KittiDir,
    ids: &[String],
    runtime: &farsight::inference::RuntimeConfig,
    scales: &[Resample],
    protocol: Protocol,
    chart: Option<PathBuf>,
) -> Result<()> {
    let whole: Vec<(&str, DetectorConfig)> = vec![
        ("NanoDet, native", nanodet("native", 0, 0)),
        ("NanoDet, letterbox 832x256", nanodet("letterbox", 832, 256)),
        ("CenterNet, native", centernet("native", 0, 0)),
        ("CenterNet, letterbox 832x256", centernet("letterbox", 832, 256)),
    ];
    let far: Vec<(&str, DetectorConfig)> = vec![
        ("NanoDet", nanodet("native", 1248, 384)),
        ("CenterNet", centernet("native", 1248, 384)),
    ];
    let whole_dets: Vec<Detector> = whole.iter().map(|(_, c)| load(c, runtime)).collect::<Result<_>>()?;
    let far_dets: Vec<Detector> = far
        .iter()
        .map(|(_, c)| {
            load(
                &DetectorConfig {
                    max_detections: 1000,
                    ..c.clone()
                },
                runtime,
            )
        })
        .collect::<Result<_>>()?;
    let cfg = MatchConfig::new(protocol, HEIGHT_IOU);
    let hard = DIFFICULTIES[2];
    // [candidate] pooled; per scale: the objects and frame size.
    let mut pooled = vec![ByGroup::default(); whole.len()];
    // [detector][magnification] pooled; [magnification] found by either.
    let mut magnified = vec![vec![ByGroup::default(); MAGNIFICATIONS.len()]; far.len()];
    let mut either = vec![ByGroup::default(); MAGNIFICATIONS.len()];
    // The same, binned by the object's height in the resampled frame (before magnification).
    let mut before = vec![vec![ByGroup::default(); MAGNIFICATIONS.len()]; far.len()];
    let mut per_scale = Vec::new();
    // [scale][candidate]: (found, objects, feed scale of the last frame); [scale][detector][magnification]: (found, objects).
    let mut whole_by_scale: Vec<Vec<(usize, usize, f32)>> = Vec::new();
    let mut far_by_scale: Vec<Vec<Vec<(usize, usize)>>> = Vec::new();
    for &r in scales {
        let mut here = vec![(0usize, 0usize, 0f32); whole.len()];
        let mut far_here = vec![vec![(0usize, 0usize); MAGNIFICATIONS.len()]; far.len()];
        let d = dir.clone().with_resample(r);
        let mut cuts = Vec::new();
        let (mut objects, mut size) = (0usize, (0, 0));
        for id in ids {
            let img = r.image(&image_io::read_image("left", &d.left_path(id), 4096)?)?;
            size = (img.cols(), img.rows());
            let labels = d.labels(id)?;
            // (1) the whole frame through each candidate, matched as the report matches.
            for ((det, counts), tally) in whole_dets.iter().zip(pooled.iter_mut()).zip(here.iter_mut()) {
                let feed = det.feed(img.cols(), img.rows()).transform.scale_y;
                let m = matching::match_detections(&detections(det, det.detect(&img)?), &labels, &cfg);
                let mapped = labels.iter().filter(|l| kitti_group(&l.class, protocol).is_some());
                for (g, l) in m.gt.iter().zip(mapped) {
                    counts.add(g.group, l.bbox.height() * feed, g.matched_by.is_some());
                    tally.0 += usize::from(g.matched_by.is_some());
                    tally.1 += 1;
                }
                tally.2 = feed;
            }
            // (2) the objects cut out for the far path's magnifications.
            let (iw, ih) = (img.cols() as f32, img.rows() as f32);
            for l in &labels {
                let Some(group) = kitti_group(&l.class, protocol) else { continue };
                objects += 1;
                let b = l.bbox;
                if b.height() < 1.0 || l.occluded > hard.max_occlusion || l.truncated > hard.max_truncation {
                    continue;
                }
                let m = CROP_CONTEXT * b.height();
                let (x0, y0) = ((b.x1 - m).max(0.0).floor() as i32, (b.y1 - m).max(0.0).floor() as i32);
                let (x1, y1) = ((b.x2 + m).min(iw).ceil() as i32, (b.y2 + m).min(ih).ceil() as i32);
                if x1 - x0 < 2 || y1 - y0 < 2 {
                    continue;
                }
                cuts.push(Cut {
                    crop: Mat::roi(&img, Rect::new(x0, y0, x1 - x0, y1 - y0))?.try_clone()?,
                    bbox: BBox::new(b.x1 - x0 as f32, b.y1 - y0 as f32, b.x2 - x0 as f32, b.y2 - y0 as f32),
                    group,
                });
            }
        }
        let n_cuts = cuts.len();
        for (k, &mag) in MAGNIFICATIONS.iter().enumerate() {
            // Magnified crops only of objects the far path could magnify: at most MAX_MAGNIFIED_PX
            // tall after magnification (they all land in the top bin anyway).
            let cuts: Vec<&Cut> = cuts
                .iter()
                .filter(|c| mag == 1.0 || c.bbox.height() * mag <= MAX_MAGNIFIED_PX)
                .collect();
            let crops: Vec<Mat> = cuts
                .iter()
                .map(|c| {
                    if mag == 1.0 {
                        return Ok(c.crop.clone());
                    }
                    let mut m = Mat::default();
                    let size = Size::new(
                        (c.crop.cols() as f32 * mag).round() as i32,
                        (c.crop.rows() as f32 * mag).round() as i32,
                    );
                    imgproc::resize(&c.crop, &mut m, size, 0.0, 0.0, imgproc::INTER_CUBIC)?;
                    Ok(m)
                })
                .collect::<Result<_>>()?;
            let mut hit_any = vec![false; cuts.len()];
            for (j, det) in far_dets.iter().enumerate() {
                for (i, (boxes, c)) in det.detect_mosaic(&crops, 16)?.iter().zip(&cuts).enumerate() {
                    let want = BBox::new(c.bbox.x1 * mag, c.bbox.y1 * mag, c.bbox.x2 * mag, c.bbox.y2 * mag);
                    let hit = boxes
                        .iter()
                        .any(|b| detection_group(&det.class_name(b.class_id)) == Some(c.group) && b.bbox.iou(&want) >= HEIGHT_IOU);
                    magnified[j][k].add(c.group, want.height(), hit);
                    before[j][k].add(c.group, c.bbox.height(), hit);
                    far_here[j][k].0 += usize::from(hit);
                    far_here[j][k].1 += 1;
                    hit_any[i] |= hit;
                }
            }
            for (c, hit) in cuts.iter().zip(hit_any) {
                either[k].add(c.group, c.bbox.height() * mag, hit);
            }
        }
        per_scale.push((r, size, objects, n_cuts));
        whole_by_scale.push(here);
        far_by_scale.push(far_here);
    }

    println!("Scales (frames of the last id's size): ");
    for (r, (w, h), objects, cuts) in &per_scale {
        println!("- x{r}: {w}x{h}, {objects} objects, {cuts} cut out (occlusion <= 2, truncation <= 0.5)");
    }
    println!(
        "\nProtocol `{}`, IoU >= {HEIGHT_IOU}, {} frames; cells: recall (objects).\n",
        protocol.as_str(),
        ids.len()
    );
    println!("### Whole frame, height in the detector's input pixels\n\n{}", header());
    for ((name, _), c) in whole.iter().zip(&pooled) {
        for (g, counts) in c.rows() {
            println!("| {name} | {g} |{}", cells(counts));
        }
    }
    println!(
        "\n### Magnified crops (bicubic), height after magnification, native 1248x384 canvases\n\n{}",
        header()
    );
    for (k, &mag) in MAGNIFICATIONS.iter().enumerate() {
        for ((name, _), per) in far.iter().zip(&magnified) {
            for (g, counts) in per[k].rows() {
                println!("| {name}, x{mag} | {g} |{}", cells(counts));
            }
        }
        for (g, counts) in either[k].rows() {
            println!("| either, x{mag} | {g} |{}", cells(counts));
        }
    }
    println!(
        "\n### Magnified crops by the object's height before magnification (resampled-frame pixels), all groups\n\n{}",
        header()
    );
    for (k, &mag) in MAGNIFICATIONS.iter().enumerate() {
        for ((name, _), per) in far.iter().zip(&before) {
            println!("| {name}, x{mag} | all |{}", cells(&per[k].all));
        }
    }
    println!("\n### Reliable from (recall >= 0.8 in that bin and every taller one; bins of >= 10 objects)\n");
    println!("| detector, input | group | >= 0.8 | >= 0.8 but for one object | >= 0.5 |\n|---|---|---|---|---|");
    let show = |b: Option<&str>| b.map_or("never".to_string(), |b| format!("{} px", b.replace('-', "–")));
    let band = |name: String, c: &ByGroup| {
        for (g, counts) in c.rows() {
            println!(
                "| {name} | {g} | {} | {} | {} |",
                show(reliable_from(counts, 0.8, 0, 10)),
                show(reliable_from(counts, 0.8, 1, 10)),
                show(reliable_from(counts, 0.5, 0, 10))
            );
        }
    };
    for ((name, _), c) in whole.iter().zip(&pooled) {
        band(name.to_string(), c);
    }
    for (k, &mag) in MAGNIFICATIONS.iter().enumerate() {
        for ((name, _), per) in far.iter().zip(&magnified) {
            band(format!("{name}, x{mag}"), &per[k]);
        }
        band(format!("either, x{mag}"), &either[k]);
    }
    println!("\n### Per camera scale: found/objects (all heights; whole frame: the detector's feed scale)\n");
    let names: Vec<String> = whole
        .iter()
        .map(|(n, _)| n.to_string())
        .chain(
            MAGNIFICATIONS
                .iter()
                .flat_map(|m| far.iter().map(move |(n, _)| format!("{n}, crops x{m}"))),
        )
        .collect();
    println!("| camera | {} |\n|---|{}", names.join(" | "), "---|".repeat(names.len()));
    for (((r, (w, h), _, _), wh), fh) in per_scale.iter().zip(&whole_by_scale).zip(&far_by_scale) {
        let mut row: Vec<String> = wh.iter().map(|(f, n, s)| format!("{f}/{n} (x{s:.2})")).collect();
        for k in 0..MAGNIFICATIONS.len() {
            for per in fh {
                row.push(format!("{}/{}", per[k].0, per[k].1));
            }
        }
        println!("| x{r} ({w}x{h}) | {} |", row.join(" | "));
    }
    println!("\n### Found per magnification (all groups, all heights)\n");
    println!("| magnification | NanoDet | CenterNet | either |\n|---|---|---|---|");
    for (k, &mag) in MAGNIFICATIONS.iter().enumerate() {
        let f = |c: &HeightCounts| format!("{}/{}", c.tp.iter().sum::<usize>(), c.gt.iter().sum::<usize>());
        println!(
            "| x{mag} | {} | {} | {} |",
            f(&magnified[0][k].all),
            f(&magnified[1][k].all),
            f(&either[k].all)
        );
    }
    if let Some(path) = chart {
        let bins: Vec<String> = HEIGHT_BINS.iter().map(|b| format!("{} px", b.replace('-', "–"))).collect();
        let recall = |c: &HeightCounts| c.bins().iter().map(|b| b.recall).collect::<Vec<_>>();
        let mags = |table: &[Vec<ByGroup>]| {
            MAGNIFICATIONS
                .iter()
                .enumerate()
                .flat_map(|(k, m)| {
                    far.iter()
                        .zip(table)
                        .map(move |((n, _), per)| (format!("{n} x{m}"), recall(&per[k].all)))
                })
                .collect::<Vec<_>>()
        };
        let scales: Vec<String> = scales.iter().map(|r| r.to_string()).collect();
        let panels = [
            plots::RecallPanel {
                title: format!("Whole frame, height in detector-input px (cameras x{})", scales.join(", x")),
                bins: bins.clone(),
                series: whole
                    .iter()
                    .zip(&pooled)
                    .map(|((n, _), c)| (n.to_string(), recall(&c.all)))
                    .collect(),
            },
            plots::RecallPanel {
                title: "Crops magnified (bicubic), height after magnification".into(),
                bins: bins.clone(),
                series: mags(&magnified),
            },
            plots::RecallPanel {
                title: "Crops magnified, height before magnification".into(),
                bins,
                series: mags(&before),
            },
        ];
        plots::recall_panels(&path, (1950, 600), &panels)?;
        println!("\nwrote {}", path.display());
    }
    Ok(())
}
