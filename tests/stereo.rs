//! SGBM accuracy against ground-truth disparity: both KITTI 2015 pairs and Middlebury Motorcycle.
//! Reports the share of valid ground-truth pixels off by more than 3 px (pixels the matcher left
//! without an estimate count as errors) and asserts a bound.

mod common;

use farsight::image_io;
use farsight::stages::stereo::{bad_pixel_rate, fill_invalid_kitti, Stereo, StereoConfig};
use opencv::core::{Mat, CV_16U, CV_32F};
use opencv::imgcodecs;
use opencv::prelude::*;

fn kitti_gt(path: &std::path::Path) -> Mat {
    let raw = imgcodecs::imread(path.to_str().unwrap(), imgcodecs::IMREAD_UNCHANGED).unwrap();
    assert_eq!(raw.typ(), CV_16U);
    let mut gt = Mat::default();
    raw.convert_to(&mut gt, CV_32F, 1.0 / 256.0, 0.0).unwrap();
    gt
}

/// Reads a little-endian "Pf" PFM (bottom row first); `inf` = unknown → 0.
fn read_pfm(path: &std::path::Path) -> Mat {
    let bytes = std::fs::read(path).unwrap();
    let mut lines = 0;
    let mut pos = 0;
    while lines < 3 {
        if bytes[pos] == b'\n' {
            lines += 1;
        }
        pos += 1;
    }
    let header = String::from_utf8_lossy(&bytes[..pos]).to_string();
    let mut it = header.split_whitespace();
    assert_eq!(it.next(), Some("Pf"));
    let w: i32 = it.next().unwrap().parse().unwrap();
    let h: i32 = it.next().unwrap().parse().unwrap();
    let scale: f32 = it.next().unwrap().parse().unwrap();
    assert!(scale < 0.0, "little-endian expected");
    let mut m = Mat::new_rows_cols_with_default(h, w, CV_32F, 0.into()).unwrap();
    let data = &bytes[pos..];
    for y in 0..h {
        for x in 0..w {
            let i = ((y * w + x) * 4) as usize;
            let v = f32::from_le_bytes([data[i], data[i + 1], data[i + 2], data[i + 3]]);
            *m.at_2d_mut::<f32>(h - 1 - y, x).unwrap() = if v.is_finite() { v } else { 0.0 };
        }
    }
    m
}

/// (raw share, share after the KITTI devkit's background fill of pixels without an estimate).
fn bad3(stereo: &Stereo, left: &std::path::Path, right: &std::path::Path, gt: &Mat) -> (f64, f64) {
    let l = image_io::read_image("left", left, 4096).unwrap();
    let r = image_io::read_image("right", right, 4096).unwrap();
    let calib = farsight::frame::Calibration {
        fx: 721.0,
        fy: 721.0,
        cx: 600.0,
        cy: 180.0,
        baseline_m: 0.54,
    };
    let out = stereo.run(&l, &r, &calib).unwrap();
    let (bad, valid) = bad_pixel_rate(&out.disparity, gt, 3.0).unwrap();
    assert!(valid > 10_000);
    let (filled, _) = bad_pixel_rate(&fill_invalid_kitti(&out.disparity).unwrap(), gt, 3.0).unwrap();
    (bad, filled)
}

#[test]
fn sgbm_on_kitti_2015_is_within_bound() {
    let Some(data) = common::require_shared("sgbm_on_kitti_2015_is_within_bound") else {
        return;
    };
    let stereo = Stereo::new(&StereoConfig::default()).unwrap();
    let dir = data.join("kitti/stereo2015");
    // 000046 is a daytime street; 000104 is a night tunnel whose images are nearly black
    // (mean grey ≈ 20/255): SGBM leaves most of its road without an estimate. The bound for the
    // tunnel guards against regressions only; visibility gating (Sv) is what handles such frames.
    for (id, bound_raw, bound_filled) in [("000046_10", 0.15, 0.06), ("000104_10", 0.92, 0.80)] {
        let gt = kitti_gt(&dir.join("disp_occ_0").join(format!("{id}.png")));
        let (bad, filled) = bad3(
            &stereo,
            &dir.join("image_2").join(format!("{id}.png")),
            &dir.join("image_3").join(format!("{id}.png")),
            &gt,
        );
        eprintln!(
            "KITTI 2015 {id}: {:.1} % of ground-truth pixels off by > 3 px ({:.1} % after the devkit's background fill)",
            bad * 100.0,
            filled * 100.0
        );
        assert!(bad <= bound_raw, "{id}: bad-3 share {bad}");
        assert!(filled <= bound_filled, "{id}: filled bad-3 share {filled}");
    }
}

#[test]
fn sgbm_on_middlebury_motorcycle_is_within_bound() {
    let Some(data) = common::require_shared("sgbm_on_middlebury_motorcycle_is_within_bound") else {
        return;
    };
    let dir = data.join("middlebury2014/trainingQ/Motorcycle");
    let gt = read_pfm(&dir.join("disp0GT.pfm"));
    let stereo = Stereo::new(&StereoConfig::default()).unwrap();
    let (bad, filled) = bad3(&stereo, &dir.join("im0.png"), &dir.join("im1.png"), &gt);
    eprintln!(
        "Middlebury Motorcycle (quarter): {:.1} % of ground-truth pixels off by > 3 px ({:.1} % filled)",
        bad * 100.0,
        filled * 100.0
    );
    assert!(bad <= 0.30, "bad-3 share {bad}");
}
