//! The SR ablation of docs/SR.md: cost per engine and magnification at far-path tile sizes, and
//! how many real far objects the far detector finds after each engine.
//!
//!     cargo run --release --example sr_ablation -- [--kitti DIR] [--reps N] [--skip-cost] [--skip-detect]
//!
//! DIR defaults to ../shared/data/kitti/object. Every engine runs through
//! `farsight::stages::sr::SuperResolution` and the far detector through
//! `farsight::stages::detect::Detector` with the default configuration, as the pipeline runs them
//! (`runtime.sr_intra_threads` and `runtime.far_intra_threads` threads).
//!
//! **Cost**: real KITTI crops of each size, one image per call and a batch of four equal-size
//! images per call; every round times every engine once, in turn (so load on the machine hits
//! them alike); the median over rounds, in ms per low-resolution megapixel.
//!
//! **Detection**: every KITTI label of a mapped class (Car/Van/Truck/Tram, Pedestrian/
//! Person_sitting/Cyclist) at ≥ 30 m whose box is 12–45 px tall, cut from its frame with 24 px of
//! context on each side (at least 64×64, clamped to the frame); the cut is magnified by each
//! engine, then fed to the far detector (a) letterboxed into its 512×512 input (today's far path:
//! the letterbox scales the cut up to fill 512), and (b) pasted at 1:1 into a 512×512 canvas when
//! it fits (else letterboxed down). Found = a detection of the label's group with score ≥
//! `detect.far.conf_threshold` and IoU ≥ 0.5 with the label's box.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use opencv::core::{Mat, MatTraitConst, Rect, Scalar, CV_8UC3};
use opencv::imgcodecs;

use farsight::config::Config;
use farsight::eval::kitti::KittiDir;
use farsight::eval::matching::{detection_group, kitti_group, Protocol};
use farsight::frame::BBox;
use farsight::stages::detect::Detector;
use farsight::stages::sr::{SrConfig, SrEngineConfig, SuperResolution};

/// An engine under test: a label, the magnification and the `[sr.xN]` engine.
struct Variant {
    label: &'static str,
    scale: u32,
    engine: SrEngineConfig,
}

fn onnx(model: &str) -> SrEngineConfig {
    SrEngineConfig {
        engine: "onnx".into(),
        model: model.into(),
    }
}

fn variants() -> Vec<Variant> {
    let bicubic = SrEngineConfig {
        engine: "bicubic".into(),
        model: String::new(),
    };
    let v = |label, scale, engine| Variant { label, scale, engine };
    vec![
        v("×1 (no SR)", 1, bicubic.clone()),
        v("bicubic ×2", 2, bicubic.clone()),
        v("ESRGAN ×2 fp32", 2, onnx("esrgan-slim-x2.onnx")),
        v("ESRGAN ×2 fp32 d2s", 2, onnx("esrgan-slim-x2-d2s.onnx")),
        v("ESRGAN ×2 int8 d2s", 2, onnx("esrgan-slim-x2-d2s-int8.onnx")),
        v("bicubic ×4", 4, bicubic),
        v("ESRGAN ×4 fp32", 4, onnx("esrgan-slim-x4.onnx")),
        v("ESRGAN ×4 fp32 d2s", 4, onnx("esrgan-slim-x4-d2s.onnx")),
        v("ESRGAN ×4 int8 d2s", 4, onnx("esrgan-slim-x4-d2s-int8.onnx")),
    ]
}

/// One loaded engine per variant (only its own magnification is set up).
fn load(cfg: &Config, v: &Variant) -> Result<SuperResolution> {
    let off = SrEngineConfig {
        engine: "off".into(),
        model: String::new(),
    };
    let scale = if v.scale == 1 { 2 } else { v.scale };
    let mut sr = SrConfig {
        scale,
        x2: off.clone(),
        x4: off,
        ..cfg.sr.clone()
    };
    *(if scale == 2 { &mut sr.x2 } else { &mut sr.x4 }) = v.engine.clone();
    SuperResolution::new(&sr, &cfg.runtime, &cfg.models.dir).with_context(|| v.label)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1000.0
}

fn crop(img: &Mat, r: Rect) -> Result<Mat> {
    Ok(Mat::roi(img, r)?.try_clone()?)
}

fn cost(kitti: &KittiDir, engines: &[(Variant, SuperResolution)], reps: usize) -> Result<()> {
    let img = imgcodecs::imread(kitti.left_path("000107").to_str().unwrap_or_default(), imgcodecs::IMREAD_COLOR)?;
    let sizes = [(64, 64), (96, 64), (128, 128), (200, 120), (200, 200)];
    println!("\n## Cost: ms per low-resolution megapixel (median of {reps} rounds; n = images per call)\n");
    let mut head = String::from("| engine |");
    let mut rule = String::from("|---|");
    for (w, h) in sizes {
        head.push_str(&format!(" {w}×{h} n=1 | {w}×{h} n=4 |"));
        rule.push_str("---:|---:|");
    }
    head.push_str(" ÷ ESRGAN ×4 fp32 (median of the cases) |");
    rule.push_str("---:|");
    println!("{head}\n{rule}");
    // cases: (size, batch); crops at four places along the road-user band of 000107.
    let mut cases = Vec::new();
    for &(w, h) in &sizes {
        let batch: Vec<Mat> = (0..4)
            .map(|i| crop(&img, Rect::new(100 + i * 250, 140, w, h)))
            .collect::<Result<_>>()?;
        cases.push((w, h, batch));
    }
    let timed: Vec<&(Variant, SuperResolution)> = engines.iter().filter(|(v, _)| v.scale > 1).collect();
    // times[engine][case][batch?] = per-round ms
    let mut times = vec![vec![[Vec::new(), Vec::new()]; cases.len()]; timed.len()];
    for (v, sr) in &timed {
        sr.upscale_by(&cases[0].2[..1], v.scale)?; // warm up
    }
    for _ in 0..reps {
        for (c, (_, _, batch)) in cases.iter().enumerate() {
            for (e, (v, sr)) in timed.iter().enumerate() {
                for (b, n) in [1usize, 4].into_iter().enumerate() {
                    let t = Instant::now();
                    sr.upscale_by(&batch[..n], v.scale)?;
                    times[e][c][b].push(ms(t));
                }
            }
        }
    }
    let reference = timed.iter().position(|(v, _)| v.label == "ESRGAN ×4 fp32");
    for (e, (v, _)) in timed.iter().enumerate() {
        let mut row = format!("| {} |", v.label);
        let mut ratios = Vec::new();
        for (c, (w, h, _)) in cases.iter().enumerate() {
            for (b, n) in [1usize, 4].into_iter().enumerate() {
                let mp = (n * (*w as usize) * (*h as usize)) as f64 / 1e6;
                let t = median(times[e][c][b].clone());
                row.push_str(&format!(" {:.0} |", t / mp));
                if let Some(r) = reference {
                    ratios.push(t / median(times[r][c][b].clone()));
                }
            }
        }
        if ratios.is_empty() {
            row.push_str(" – |");
        } else {
            row.push_str(&format!(" {:.3} |", median(ratios)));
        }
        println!("{row}");
    }
    Ok(())
}

/// A far object and its cut with context.
struct FarObject {
    frame: String,
    cut: Mat,
    /// The label's box in the cut's pixels.
    bbox: BBox,
    group: farsight::eval::matching::Group,
    height_px: f32,
    distance_m: f32,
}

fn far_objects(kitti: &KittiDir) -> Result<Vec<FarObject>> {
    let mut out = Vec::new();
    for id in kitti.frame_ids()? {
        let img = imgcodecs::imread(kitti.left_path(&id).to_str().unwrap_or_default(), imgcodecs::IMREAD_COLOR)?;
        for l in kitti.labels(&id)? {
            let Some(group) = kitti_group(&l.class, Protocol::Kitti) else {
                continue;
            };
            let h = l.bbox.y2 - l.bbox.y1;
            if l.distance_m() < 30.0 || !(12.0..=45.0).contains(&h) {
                continue;
            }
            let margin = 24.0;
            let w = ((l.bbox.x2 - l.bbox.x1 + 2.0 * margin).round() as i32).max(64).min(img.cols());
            let hh = ((h + 2.0 * margin).round() as i32).max(64).min(img.rows());
            let cx = (l.bbox.x1 + l.bbox.x2) / 2.0;
            let cy = (l.bbox.y1 + l.bbox.y2) / 2.0;
            let x0 = ((cx - w as f32 / 2.0).round() as i32).clamp(0, img.cols() - w);
            let y0 = ((cy - hh as f32 / 2.0).round() as i32).clamp(0, img.rows() - hh);
            let (ox, oy) = (x0 as f32, y0 as f32);
            out.push(FarObject {
                frame: id.clone(),
                cut: crop(&img, Rect::new(x0, y0, w, hh))?,
                bbox: BBox::new(l.bbox.x1 - ox, l.bbox.y1 - oy, l.bbox.x2 - ox, l.bbox.y2 - oy),
                group,
                height_px: h,
                distance_m: l.distance_m(),
            });
        }
    }
    Ok(out)
}

/// `img` pasted top-left into a `w`×`h` canvas of zeros (None when it does not fit).
fn on_canvas(img: &Mat, w: i32, h: i32) -> Result<Option<Mat>> {
    if img.cols() > w || img.rows() > h {
        return Ok(None);
    }
    let mut canvas = Mat::new_rows_cols_with_default(h, w, CV_8UC3, Scalar::all(0.0))?;
    {
        let mut roi = Mat::roi_mut(&mut canvas, Rect::new(0, 0, img.cols(), img.rows()))?;
        img.copy_to(&mut roi)?;
    }
    Ok(Some(canvas))
}

fn detection(cfg: &Config, kitti: &KittiDir, engines: &[(Variant, SuperResolution)]) -> Result<()> {
    let mut far_cfg = cfg.detect.far.clone();
    if far_cfg.intra_threads == 0 {
        far_cfg.intra_threads = cfg.runtime.far_intra_threads.max(1);
    }
    let det = Detector::new("detect.far", &far_cfg, &cfg.runtime, &cfg.models.dir)?;
    let (pw, ph) = (det.preprocess().width, det.preprocess().height);
    let objects = far_objects(kitti)?;
    if objects.is_empty() {
        bail!("no far objects in {kitti:?}");
    }
    let cuts: Vec<Mat> = objects.iter().map(|o| o.cut.clone()).collect();
    println!(
        "\n## Detection: {} far objects (≥ 30 m, 12–45 px tall), far detector {} at {pw}×{ph}\n",
        objects.len(),
        far_cfg.model
    );
    for o in &objects {
        eprintln!(
            "  {} {:?} {:.0} px tall at {:.1} m, cut {}×{}",
            o.frame,
            o.group,
            o.height_px,
            o.distance_m,
            o.cut.cols(),
            o.cut.rows()
        );
    }
    println!("| engine | SR ms (all cuts) | found, letterbox 512 | detector ms | found, 1:1 on a 512 canvas | canvas fits | detector ms |");
    println!("|---|---:|---:|---:|---:|---:|---:|");
    let found = |o: &FarObject, s: f32, boxes: &[farsight::frame::Scored]| {
        let want = BBox::new(o.bbox.x1 * s, o.bbox.y1 * s, o.bbox.x2 * s, o.bbox.y2 * s);
        boxes.iter().any(|b| {
            detection_group(&det.class_name(b.class_id)) == Some(o.group) && b.score >= far_cfg.conf_threshold && b.bbox.iou(&want) >= 0.5
        })
    };
    for (v, sr) in engines {
        sr.upscale_by(&cuts[..1], v.scale)?; // warm
        let t = Instant::now();
        let big = sr.upscale_by(&cuts, v.scale)?;
        let sr_ms = ms(t);
        let s = v.scale as f32;
        let t = Instant::now();
        let lb = det.detect_many(&big)?;
        let lb_ms = ms(t);
        let lb_found = objects.iter().zip(&lb).filter(|(o, b)| found(o, s, b)).count();
        let mut fits = 0;
        let mut native_found = 0;
        let t = Instant::now();
        for (o, m) in objects.iter().zip(&big) {
            let boxes = match on_canvas(m, pw, ph)? {
                Some(c) => {
                    fits += 1;
                    det.detect(&c)?
                }
                None => det.detect(m)?,
            };
            native_found += usize::from(found(o, s, &boxes));
        }
        let nat_ms = ms(t);
        println!(
            "| {} | {sr_ms:.0} | {lb_found} | {lb_ms:.0} | {native_found} | {fits}/{} | {nat_ms:.0} |",
            v.label,
            objects.len()
        );
    }
    Ok(())
}

fn main() -> Result<()> {
    let mut kitti = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data/kitti/object"));
    let (mut reps, mut do_cost, mut do_detect) = (5usize, true, true);
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--kitti" => kitti = PathBuf::from(args.next().context("--kitti needs a folder")?),
            "--reps" => reps = args.next().context("--reps needs a number")?.parse().context("--reps")?,
            "--skip-cost" => do_cost = false,
            "--skip-detect" => do_detect = false,
            other => bail!("unknown argument {other:?} (--kitti DIR, --reps N, --skip-cost, --skip-detect)"),
        }
    }
    if !kitti.join("image_2").is_dir() {
        bail!("{}: no KITTI object folder (image_2/, label_2/)", kitti.display());
    }
    let kitti = KittiDir::new(kitti);
    let cfg = Config::load(None)?;
    let engines: Vec<(Variant, SuperResolution)> = variants()
        .into_iter()
        .map(|v| load(&cfg, &v).map(|sr| (v, sr)))
        .collect::<Result<_>>()?;
    println!(
        "SR threads {}, far detector threads {}",
        cfg.runtime.sr_intra_threads, cfg.runtime.far_intra_threads
    );
    if do_cost {
        cost(&kitti, &engines, reps.max(1))?;
    }
    if do_detect {
        detection(&cfg, &kitti, &engines)?;
    }
    Ok(())
}
