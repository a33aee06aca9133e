//! How large the far field is, frame by frame: what the far pass of `dynamic`/`adaptive` would
//! have to feed the far detector if no budget cut it (docs/PERFORMANCE.md, "The far path").
//!
//!     cargo run --release --example far_field -- [--kitti DIR] [--resample S]
//!
//! DIR defaults to ../shared/data/kitti/object (any layout `farsight eval` reads). Per frame: the
//! far field's start, then per magnification the crops, their frame pixels and their magnified
//! pixels, all crops uncapped (`max_crops` = 1000); and what the default plan feeds (within
//! `tiling.max_tiles` and `pipeline.max_canvases`): canvases and their pixels. `--resample S`
//! shrinks every frame (area filter) and scales its calibration, as a camera of lower resolution.

use std::path::PathBuf;

use anyhow::{Context, Result};
use opencv::core::MatTraitConst;

use farsight::config::Config;
use farsight::eval::kitti::KittiSource;
use farsight::pipeline::{Mode, Pipeline};

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let mut dir = PathBuf::from("../shared/data/kitti/object");
    let mut resample = farsight::eval::resample::Resample::NONE;
    let mut draw: Option<PathBuf> = None;
    while let Some(a) = args.next() {
        match a.as_str() {
            "--kitti" => dir = args.next().context("--kitti DIR")?.into(),
            "--resample" => resample = args.next().context("--resample S")?.parse()?,
            "--draw" => draw = Some(args.next().context("--draw DIR")?.into()),
            o => anyhow::bail!("unknown argument {o} (--kitti DIR, --resample S)"),
        }
    }
    let cfg = Config::load(None)?;
    let p = Pipeline::new(&cfg)?;
    let source = KittiSource::open(&dir)?.with_resample(resample);
    let mags = [1u32, 2, 4];
    println!(
        "| frame | size | far from m | crops ×1/×2/×4 | frame px ×1/×2/×4 | magnified px ×1/×2/×4 | magnified px | fed: crops | fed px |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    let (mut sum_mag, mut sum_fed, mut n) = (0i64, 0i64, 0usize);
    for id in source.frame_ids()? {
        let frame = source.frame(&id, 4096)?;
        let left = frame.left();
        let (w, h) = (left.cols(), left.rows());
        let depth = p.depth(&frame)?;
        let from = p.far_start_m(&frame.calibration, w, h);
        let all = p.far_crops(&depth, &frame.calibration, w, h, 1000)?;
        let per = |f: &dyn Fn(&farsight::frame::Tile) -> i64| {
            mags.iter()
                .take(3)
                .map(|&m| all.iter().filter(|t| t.scale == m).map(f).sum::<i64>().to_string())
                .collect::<Vec<_>>()
                .join("/")
        };
        let mag_px: i64 = all.iter().map(|t| t.area() * i64::from(t.scale * t.scale)).sum();
        let r = p.run(&frame, Mode::Dynamic)?;
        if let Some(d) = &draw {
            let mut img = left.try_clone()?;
            for t in &all {
                let c = match t.scale {
                    1 => opencv::core::Scalar::new(0.0, 255.0, 0.0, 0.0),
                    2 => opencv::core::Scalar::new(0.0, 200.0, 255.0, 0.0),
                    _ => opencv::core::Scalar::new(0.0, 0.0, 255.0, 0.0),
                };
                opencv::imgproc::rectangle(&mut img, t.rect(), c, 1 + (t.scale as i32) / 2, opencv::imgproc::LINE_8, 0)?;
            }
            std::fs::create_dir_all(d)?;
            opencv::imgcodecs::imwrite(
                d.join(format!("{id}.png")).display().to_string(),
                &img,
                &opencv::core::Vector::new(),
            )?;
        }
        let fed_px: i64 = r.tiles.iter().map(|t| t.area() * i64::from(t.scale * t.scale)).sum();
        println!(
            "| {id} | {w}×{h} | {from:.1} | {} | {} | {} | {mag_px} | {} | {fed_px} |",
            per(&|_| 1),
            per(&|t| t.area()),
            per(&|t| t.area() * i64::from(t.scale * t.scale)),
            r.tiles.len(),
        );
        sum_mag += mag_px;
        sum_fed += fed_px;
        n += 1;
    }
    println!(
        "\nmean magnified px per frame (uncapped): {:.0}; mean canvas px fed: {:.0} ({} frames)",
        sum_mag as f64 / n.max(1) as f64,
        sum_fed as f64 / n.max(1) as f64,
        n
    );
    Ok(())
}
