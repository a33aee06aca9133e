//! SGBM accuracy against ground-truth disparity: both KITTI 2015 pairs and Middlebury Motorcycle.
//! Reports the share of valid ground-truth pixels off by more than 3 px (pixels the matcher left
//! without an estimate count as errors) and asserts a bound. Band-limited SGBM (full resolution in
//! the road-user band, half elsewhere) inside and outside the band, the automatic disparity range at
//! twice the resolution, and bad settings (docs/STEREO.md).

mod common;

use farsight::config::Config;
use farsight::eval::kitti::KittiCalib;
use farsight::frame::region::median;
use farsight::frame::Calibration;
use farsight::image_io;
use farsight::stages::stereo::{agreement, bad_pixel_rate, bad_pixels_in_rows, fill_invalid_kitti, Stereo, StereoConfig};
use farsight::stages::tiling::{Tiling, TilingConfig};
use opencv::core::{Mat, Size, CV_16U, CV_32F};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc};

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

/// The calibration assumed for the KITTI 2015 pairs (their calib files are not shared).
const KITTI_2015: Calibration = Calibration {
    fx: 721.0,
    fy: 721.0,
    cx: 600.0,
    cy: 180.0,
    baseline_m: 0.54,
    cx_right: None,
};

/// The rows the pipeline passes to the stage: the road-user band for `stereo.far_m`.
fn road_band(calib: &Calibration, height: i32) -> (i32, i32) {
    let tiling = Tiling::new(&TilingConfig::default()).unwrap();
    tiling.road_band().rows(calib, StereoConfig::default().far_m, height)
}

/// (raw share, share after the KITTI devkit's background fill of pixels without an estimate).
fn bad3(stereo: &Stereo, left: &std::path::Path, right: &std::path::Path, gt: &Mat) -> (f64, f64) {
    let l = image_io::read_image("left", left, 4096).unwrap();
    let r = image_io::read_image("right", right, 4096).unwrap();
    let out = stereo.run(&l, &r, &KITTI_2015, None).unwrap();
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

/// Bad-3 pixels and ground-truth pixels in rows `[a, b)`.
fn bad3_rows(est: &Mat, gt: &Mat, a: i32, b: i32) -> (f64, usize) {
    let (bad, n) = bad_pixels_in_rows(est, gt, 3.0, (a, b)).unwrap();
    (bad as f64, n)
}

/// Bad-3 share inside rows `[a, b)` and outside them.
fn bad3_in_and_out(est: &Mat, gt: &Mat, (a, b): (i32, i32)) -> (f64, f64) {
    let (bi, ni) = bad3_rows(est, gt, a, b);
    let (ba, na) = bad3_rows(est, gt, 0, a);
    let (bb, nb) = bad3_rows(est, gt, b, est.rows());
    assert!(ni > 10_000 && na + nb > 10_000, "{ni} / {} ground-truth pixels", na + nb);
    (bi / ni as f64, (ba + bb) / (na + nb) as f64)
}

/// The left and right images of a KITTI pair (`image_2`, `image_3`).
fn read_pair(dir: &std::path::Path, name: &str) -> (Mat, Mat) {
    let read = |side: &str| image_io::read_image("image", &dir.join(side).join(name), 4096).unwrap();
    (read("image_2"), read("image_3"))
}

#[test]
fn band_limited_sgbm_on_kitti_2015_keeps_the_full_frame_error_inside_the_band() {
    let Some(data) = common::require_shared("band_limited_sgbm_on_kitti_2015_keeps_the_full_frame_error_inside_the_band") else {
        return;
    };
    let dir = data.join("kitti/stereo2015");
    let (l, r) = read_pair(&dir, "000046_10.png");
    let gt = kitti_gt(&dir.join("disp_occ_0/000046_10.png"));
    let band = road_band(&KITTI_2015, l.rows());
    let stereo = Stereo::new(&StereoConfig::default()).unwrap();
    let full = stereo.run(&l, &r, &KITTI_2015, None).unwrap().disparity;
    let limited = stereo.run(&l, &r, &KITTI_2015, Some(band)).unwrap().disparity;
    let (full_in, full_out) = bad3_in_and_out(&full, &gt, band);
    let (in_band, out_band) = bad3_in_and_out(&limited, &gt, band);
    let (filled_in, filled_out) = bad3_in_and_out(&fill_invalid_kitti(&limited).unwrap(), &gt, band);
    eprintln!(
        "KITTI 2015 000046, band rows {band:?}: bad-3 inside {:.1} % (full frame {:.1} %), outside {:.1} % (full frame {:.1} %); filled {:.1} % / {:.1} %",
        in_band * 100.0,
        full_in * 100.0,
        out_band * 100.0,
        full_out * 100.0,
        filled_in * 100.0,
        filled_out * 100.0
    );
    // Inside the band: today's full-frame bound, and no worse than full-frame SGBM there.
    assert!(in_band <= 0.15, "inside the band: bad-3 share {in_band}");
    assert!(in_band <= full_in, "inside the band: {in_band} against full frame {full_in}");
    // Outside, at half resolution: the documented looser bounds (docs/STEREO.md).
    assert!(out_band <= 0.13, "outside the band: bad-3 share {out_band}");
    assert!(filled_out <= 0.03, "outside the band, filled: bad-3 share {filled_out}");
    // The edges: the band's first and last 16 rows agree with the same rows computed inside a band
    // 64 rows taller on each side, where they are far from any edge (docs/STEREO.md: without
    // context rows 1.4 % of the top rows' pixels differ by > 1 px).
    let (top, bottom) = band;
    let raw_band = stereo.band_disparity(&l, &r, &KITTI_2015, Some(band)).unwrap();
    let wider = stereo.band_disparity(&l, &r, &KITTI_2015, Some((top - 64, bottom + 64))).unwrap();
    for (name, a) in [("top", top), ("bottom", bottom - 16)] {
        let edge = agreement(&raw_band, &wider, (a, a + 16)).unwrap();
        let (off, (coverage_band, coverage_wider)) = (edge.differ, edge.coverage);
        eprintln!(
            "band's {name} 16 rows: {:.2} % differ by > 1 px from a taller band; estimates for {:.1} % of the pixels ({:.1} %)",
            off * 100.0,
            coverage_band * 100.0,
            coverage_wider * 100.0
        );
        assert!(off <= 0.01, "{name} edge: {off}");
        assert!(
            (coverage_band - coverage_wider).abs() <= 0.03,
            "{name} edge: {coverage_band} against {coverage_wider}"
        );
    }
}

/// Median depth over the central half of a box (pixels with an estimate).
fn median_depth(depth: &farsight::frame::DepthMap, (x0, y0, x1, y1): (i32, i32, i32, i32)) -> Option<f32> {
    let (w, h) = (x1 - x0, y1 - y0);
    let mut v: Vec<f32> = (y0 + h / 4..y1 - h / 4)
        .flat_map(|y| (x0 + w / 4..x1 - w / 4).map(move |x| (x, y)))
        .filter_map(|(x, y)| depth.at(x, y))
        .collect();
    (v.len() > 100).then(|| median(&mut v)).flatten()
}

#[test]
fn automatic_disparities_at_twice_the_resolution_keep_a_near_cars_depth() {
    let Some(data) = common::require_shared("automatic_disparities_at_twice_the_resolution_keep_a_near_cars_depth") else {
        return;
    };
    let dir = data.join("kitti/object");
    let (l, r) = read_pair(&dir, "000107.png");
    let calib_path = dir.join("calib/000107.txt");
    let text = std::fs::read_to_string(&calib_path).unwrap();
    let calib = KittiCalib::parse("000107", &text).unwrap().calibration();
    // The nearest labelled car of 000107 (label z = 4.3 m, truncated at the right edge), its box
    // in the left image: 89 px of disparity at 1×, 178 px at 2×.
    let car = (813, 184, 1241, 374);
    let stereo = Stereo::new(&StereoConfig::default()).unwrap();
    let band = road_band(&calib, l.rows());
    let z1 = median_depth(&stereo.run(&l, &r, &calib, Some(band)).unwrap().depth, car).expect("1×: the car has depth");

    // The pair at twice the resolution, its calibration scaled to match.
    let size = Size::new(l.cols() * 2, l.rows() * 2);
    let (mut l2, mut r2) = (Mat::default(), Mat::default());
    imgproc::resize(&l, &mut l2, size, 0.0, 0.0, imgproc::INTER_CUBIC).unwrap();
    imgproc::resize(&r, &mut r2, size, 0.0, 0.0, imgproc::INTER_CUBIC).unwrap();
    let calib2 = Calibration {
        fx: calib.fx * 2.0,
        fy: calib.fy * 2.0,
        cx: calib.cx * 2.0,
        cy: calib.cy * 2.0,
        ..calib
    };
    let car2 = (car.0 * 2, car.1 * 2, car.2 * 2, car.3 * 2);
    let band2 = road_band(&calib2, l2.rows());
    let z2 = median_depth(&stereo.run(&l2, &r2, &calib2, Some(band2)).unwrap().depth, car2);
    // The range that used to be fixed stops at 6 m at this resolution.
    let fixed = Stereo::new(&StereoConfig {
        num_disparities: 128,
        ..Default::default()
    })
    .unwrap();
    let z2_fixed = median_depth(&fixed.run(&l2, &r2, &calib2, Some(band2)).unwrap().depth, car2);
    eprintln!(
        "000107 near car: 1× {z1:.2} m; 2× auto ({} disparities) {z2:?} m; 2× with 128 disparities {z2_fixed:?} m",
        stereo.num_disparities(&calib2, l2.cols(), 1).unwrap()
    );
    let z2 = z2.expect("2×: the car has depth");
    assert!((z2 - z1).abs() <= 0.10 * z1, "2× {z2} m against 1× {z1} m");
    assert!(
        z2_fixed.is_none_or(|z| (z - z1).abs() > 0.10 * z1),
        "128 disparities reached the car at 2×"
    );
}

#[test]
fn bad_stereo_settings_name_the_field() {
    for (key, value, field) in [
        ("MIN_DEPTH_M", "0.0", "stereo.min_depth_m"),
        ("MIN_DEPTH_M", "-2.5", "stereo.min_depth_m"),
        ("NUM_DISPARITIES", "8", "stereo.num_disparities"),
        ("NUM_DISPARITIES", "1024", "stereo.num_disparities"),
        ("OUTSIDE_BAND_DOWNSCALE", "0", "stereo.outside_band_downscale"),
        ("OUTSIDE_BAND_DOWNSCALE", "8", "stereo.outside_band_downscale"),
    ] {
        let env = vec![(format!("FARSIGHT__STEREO__{key}"), value.to_string())];
        let cfg = Config::load_with_env(None, env).unwrap();
        let e = Stereo::new(&cfg.stereo).unwrap_err().to_string();
        assert!(e.starts_with(field), "{key} = {value}: {e}");
    }
    let env = vec![("FARSIGHT__STEREO__MIN_DEPTH_M".to_string(), "\"near\"".to_string())];
    let e = Config::load_with_env(None, env).unwrap_err().to_string();
    assert!(e.contains("min_depth_m"), "{e}");
}
