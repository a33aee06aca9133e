//! Band-limited against full-frame SGBM, the figures of docs/STEREO.md: stage time on KITTI 000107,
//! on the 20-frame odometry sequence and on 000107 upscaled ×2; the bad-3 error inside and outside
//! the road-user band on both KITTI 2015 pairs; the band's edges against the context rows; the
//! nearest depth per setting.
//!
//! `cargo run --release --example stereo_band [SHARED_DATA]` (default `../shared/data`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use farsight::eval::kitti::KittiCalib;
use farsight::frame::region::crop;
use farsight::frame::Calibration;
use farsight::image_io::{read_depth_png, read_image};
use farsight::stages::stereo::{agreement, bad_pixels_in_rows, fill_invalid_kitti, Stereo, StereoConfig, BAND_CONTEXT_PX};
use farsight::stages::tiling::{Tiling, TilingConfig};
use opencv::core::{Mat, Rect, Size, CV_32F};
use opencv::imgproc;
use opencv::prelude::*;

/// One stereo setting: a configuration and whether the pipeline's band is passed.
struct Setting {
    name: &'static str,
    stereo: Stereo,
    band: bool,
}

fn settings() -> Result<Vec<Setting>> {
    let before = StereoConfig {
        num_disparities: 128,
        ..Default::default()
    };
    let full_range = StereoConfig {
        band_min_depth_m: 0.0,
        ..Default::default()
    };
    Ok(vec![
        Setting {
            name: "full frame, 128 disparities (before)",
            stereo: Stereo::new(&before)?,
            band: false,
        },
        Setting {
            name: "full frame, auto disparities",
            stereo: Stereo::new(&StereoConfig::default())?,
            band: false,
        },
        Setting {
            name: "band-limited, full range in the band",
            stereo: Stereo::new(&full_range)?,
            band: true,
        },
        Setting {
            name: "band-limited, depths > 15 m in the band (default)",
            stereo: Stereo::new(&StereoConfig::default())?,
            band: true,
        },
    ])
}

struct Pair {
    left: Mat,
    right: Mat,
    calib: Calibration,
}

/// The rows the pipeline passes: the road-user band for `stereo.far_m` with `[tiling]`'s geometry.
fn band(calib: &Calibration, height: i32) -> (i32, i32) {
    let tiling = Tiling::new(&TilingConfig::default()).expect("default tiling");
    tiling.road_band().rows(calib, StereoConfig::default().far_m, height)
}

fn run(s: &Setting, p: &Pair) -> Result<Mat> {
    let b = s.band.then(|| band(&p.calib, p.left.rows()));
    Ok(s.stereo.run(&p.left, &p.right, &p.calib, b)?.disparity)
}

fn ms_of(s: &Setting, p: &Pair) -> Result<f64> {
    let t = Instant::now();
    run(s, p)?;
    Ok(t.elapsed().as_secs_f64() * 1000.0)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn kitti_pair(dir: &Path, name: &str, calib: Calibration) -> Result<Pair> {
    Ok(Pair {
        left: read_image("left", &dir.join("image_2").join(name), 4096)?,
        right: read_image("right", &dir.join("image_3").join(name), 4096)?,
        calib,
    })
}

fn calib_file(path: &Path) -> Result<Calibration> {
    let text = std::fs::read_to_string(path).with_context(|| path.display().to_string())?;
    Ok(KittiCalib::parse(&path.display().to_string(), &text)?.calibration())
}

/// The pair resized by `f` with the calibration scaled to match (baseline unchanged).
fn upscaled(p: &Pair, f: f64) -> Result<Pair> {
    let size = Size::new(
        (f64::from(p.left.cols()) * f).round() as i32,
        (f64::from(p.left.rows()) * f).round() as i32,
    );
    let (mut l, mut r) = (Mat::default(), Mat::default());
    imgproc::resize(&p.left, &mut l, size, 0.0, 0.0, imgproc::INTER_CUBIC)?;
    imgproc::resize(&p.right, &mut r, size, 0.0, 0.0, imgproc::INTER_CUBIC)?;
    let c = p.calib;
    Ok(Pair {
        left: l,
        right: r,
        calib: Calibration {
            fx: c.fx * f,
            fy: c.fy * f,
            cx: c.cx * f,
            cy: c.cy * f,
            baseline_m: c.baseline_m,
            cx_right: None,
        },
    })
}

/// Median stage time per frame and setting, the settings interleaved per repeat.
fn time_table(title: &str, pairs: &[Pair], repeats: usize, set: &[Setting]) -> Result<()> {
    let mut per = vec![Vec::new(); set.len()];
    for p in pairs {
        let mut t = vec![Vec::new(); set.len()];
        run(&set[0], p)?; // warm-up
        for _ in 0..repeats {
            for (i, s) in set.iter().enumerate() {
                t[i].push(ms_of(s, p)?);
            }
        }
        for (i, v) in t.iter_mut().enumerate() {
            per[i].push(median(v));
        }
    }
    let mean: Vec<f64> = per.iter().map(|v| v.iter().sum::<f64>() / v.len() as f64).collect();
    let p = &pairs[0];
    let (top, bottom) = band(&p.calib, p.left.rows());
    println!(
        "\n### {title}: {}×{}, band rows {top}–{bottom}, {} frame(s) × {repeats} runs\n",
        p.left.cols(),
        p.left.rows(),
        pairs.len()
    );
    println!("| setting | SGBM stage ms/frame | ÷ before | ÷ full frame, auto |");
    println!("|---|---|---|---|");
    for (i, s) in set.iter().enumerate() {
        println!(
            "| {} | {:.1} | {:.2} | {:.2} |",
            s.name,
            mean[i],
            mean[i] / mean[0],
            mean[i] / mean[1]
        );
    }
    Ok(())
}

/// Bad-3 share inside the band and outside it.
fn bad_split(est: &Mat, gt: &Mat, top: i32, bottom: i32) -> Result<(f64, f64)> {
    let (bi, ni) = bad_pixels_in_rows(est, gt, 3.0, (top, bottom))?;
    let (ba, na) = bad_pixels_in_rows(est, gt, 3.0, (0, top))?;
    let (bb, nb) = bad_pixels_in_rows(est, gt, 3.0, (bottom, est.rows()))?;
    Ok((bi as f64 / ni.max(1) as f64, (ba + bb) as f64 / (na + nb).max(1) as f64))
}

fn main() -> Result<()> {
    let data = std::env::args()
        .nth(1)
        .map_or_else(|| PathBuf::from("../shared/data"), PathBuf::from);
    let set = settings()?;
    let kitti_calib = Calibration {
        fx: 721.0,
        fy: 721.0,
        cx: 600.0,
        cy: 180.0,
        baseline_m: 0.54,
        cx_right: None,
    };
    let sdir = data.join("kitti/stereo2015");
    let pairs2015: Vec<(&str, Pair, Mat)> = ["000046_10", "000104_10"]
        .iter()
        .map(|id| -> Result<_> {
            let name = format!("{id}.png");
            // KITTI's disparity PNGs use the depth PNG encoding: uint16, value / 256, 0 = unknown.
            let gt = read_depth_png("disp_occ_0", &sdir.join("disp_occ_0").join(&name), 4096)?.metres;
            Ok((*id, kitti_pair(&sdir, &name, kitti_calib)?, gt))
        })
        .collect::<Result<_>>()?;

    // The band's edges: the full-resolution pass alone on the band plus `ctx` context rows,
    // against the full frame, in the 16 rows inside each edge (raw disparity, no median).
    // The band's edges: the full-resolution pass alone on the band plus `ctx` context rows,
    // against the full frame (raw disparity, no median filter).
    println!("### Band edges against context rows (KITTI 2015, the band's range, raw SGBM)\n");
    println!("Each cell: share of pixels with an estimate in both that differ by > 1 px / share with an estimate in only one.\n");
    println!("| pair | context rows | top 16 rows | bottom 16 rows | whole band |");
    println!("|---|---|---|---|---|");
    for (id, p, _) in &pairs2015 {
        let h = p.left.rows();
        let (top, bottom) = band(&p.calib, h);
        // The band's full-resolution pass: its disparity range, on the whole frame for reference.
        let n = set[3].stereo.band_disparities(&p.calib, p.left.cols()).context("band range")?;
        let auto = Stereo::new(&StereoConfig {
            num_disparities: n,
            ..Default::default()
        })?;
        let full = auto.disparity(&p.left, &p.right, &p.calib)?;
        for ctx in [0, 4, 8, 16, 24, 32, 48, 64] {
            let (a, b) = ((top - ctx).max(0), (bottom + ctx).min(h));
            let rows = Rect::new(0, a, p.left.cols(), b - a);
            let part = auto.disparity(&crop(&p.left, rows)?, &crop(&p.right, rows)?, &p.calib)?;
            // Back into frame rows: zeros outside the crop.
            let mut e = Mat::zeros(h, p.left.cols(), CV_32F)?.to_mat()?;
            {
                let w = p.left.cols() as usize;
                let dst = e.data_typed_mut::<f32>()?;
                dst[a as usize * w..b as usize * w].copy_from_slice(part.data_typed::<f32>()?);
            }
            let cell = |a: i32, b: i32| -> Result<String> {
                let g = agreement(&e, &full, (a, b))?;
                Ok(format!("{:.2} % / {:.1} %", g.differ * 100.0, g.only_one * 100.0))
            };
            println!(
                "| {id} | {ctx}{} | {} | {} | {} |",
                if ctx == BAND_CONTEXT_PX { " (kept)" } else { "" },
                cell(top, top + 16)?,
                cell(bottom - 16, bottom)?,
                cell(top, bottom)?
            );
        }
    }
    println!("\n### Bad-3 error on KITTI 2015 (share of ground-truth pixels off by > 3 px, unestimated = error; after the devkit's background fill in brackets)\n");
    println!("| pair | band rows | setting | inside the band | outside the band |");
    println!("|---|---|---|---|---|");
    for (id, p, gt) in &pairs2015 {
        let (top, bottom) = band(&p.calib, p.left.rows());
        for s in &set {
            let d = run(s, p)?;
            let (i, o) = bad_split(&d, gt, top, bottom)?;
            let (fi, fo) = bad_split(&fill_invalid_kitti(&d)?, gt, top, bottom)?;
            println!(
                "| {id} | {top}–{bottom} | {} | {:.1} % ({:.1} %) | {:.1} % ({:.1} %) |",
                s.name,
                i * 100.0,
                fi * 100.0,
                o * 100.0,
                fo * 100.0
            );
        }
    }

    let odir = data.join("kitti/object");
    let p107 = kitti_pair(&odir, "000107.png", calib_file(&odir.join("calib/000107.txt"))?)?;
    let p107x2 = upscaled(&p107, 2.0)?;

    println!("\n### Nearest depth with an estimate (disparities in brackets)\n");
    println!("| input | f·b | setting | in the band | outside the band |");
    println!("|---|---|---|---|---|");
    for (name, p) in [("000107", &p107), ("000107 ×2", &p107x2)] {
        let w = p.left.cols();
        for s in &set {
            let st = &s.stereo;
            let fine = st.config().downscale;
            let show = |f: i32| match (st.nearest_depth_m(&p.calib, w, f), st.num_disparities(&p.calib, w, f)) {
                (Some(z), Some(n)) => format!("{z:.2} m ({n} at 1/{f})"),
                _ => "too narrow".into(),
            };
            let (inside, outside) = if s.band {
                let n = st.band_disparities(&p.calib, w).context("band range")?;
                let z = p.calib.focal_baseline() / f64::from((n - 1) * fine);
                (
                    format!("{z:.1} m ({n} at 1/{fine}); nearer: {}", show(st.coarse_factor())),
                    show(st.coarse_factor()),
                )
            } else {
                (show(fine), show(fine))
            };
            println!("| {name} | {:.0} | {} | {inside} | {outside} |", p.calib.focal_baseline(), s.name);
        }
    }

    // Where the stage's time goes on 000107: SGBM alone against the whole stage.
    let auto = &set[3].stereo;
    let b107 = band(&p107.calib, p107.left.rows());
    let (mut sg_full, mut sg_band, mut st_full, mut st_band) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..7 {
        let t = Instant::now();
        auto.band_disparity(&p107.left, &p107.right, &p107.calib, None)?;
        sg_full.push(t.elapsed().as_secs_f64() * 1000.0);
        let t = Instant::now();
        auto.band_disparity(&p107.left, &p107.right, &p107.calib, Some(b107))?;
        sg_band.push(t.elapsed().as_secs_f64() * 1000.0);
        let t = Instant::now();
        auto.run(&p107.left, &p107.right, &p107.calib, None)?;
        st_full.push(t.elapsed().as_secs_f64() * 1000.0);
        let t = Instant::now();
        auto.run(&p107.left, &p107.right, &p107.calib, Some(b107))?;
        st_band.push(t.elapsed().as_secs_f64() * 1000.0);
    }
    let (a, b, c, d) = (
        median(&mut sg_full),
        median(&mut sg_band),
        median(&mut st_full),
        median(&mut st_band),
    );
    println!("\n### Where the time goes on 000107 (auto disparities, median of 7)\n");
    println!("| | full frame ms | band-limited ms | ratio |");
    println!("|---|---|---|---|");
    println!("| SGBM (grey conversion, passes, merge) | {a:.1} | {b:.1} | {:.2} |", b / a);
    println!("| whole stage (+ median filter, depth) | {c:.1} | {d:.1} | {:.2} |", d / c);

    time_table("KITTI object 000107", std::slice::from_ref(&p107), 7, &set)?;
    let seq = data.join("kitti/odometry/sequences/00");
    let seq_calib = calib_file(&seq.join("calib.txt"))?;
    let mut names: Vec<String> = std::fs::read_dir(seq.join("image_2"))?
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .filter(|n| n.ends_with(".png"))
        .collect();
    names.sort();
    let seq_pairs: Vec<Pair> = names.iter().map(|n| kitti_pair(&seq, n, seq_calib)).collect::<Result<_>>()?;
    time_table("KITTI odometry 00", &seq_pairs, 3, &set)?;
    time_table(
        "KITTI object 000107 upscaled ×2 (calibration ×2)",
        std::slice::from_ref(&p107x2),
        5,
        &set,
    )?;
    Ok(())
}
