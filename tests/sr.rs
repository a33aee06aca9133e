//! The SR engines per magnification: every installed ESRGAN-slim variant against the fp32 model as
//! converted, on real KITTI crops (the held-out crops of deploy/convert/sr_calibration.txt, never
//! used to calibrate the int8 models); the batch dimension; the bicubic engine; bad configs.

mod common;

use opencv::core::{self as cv, Mat, MatTraitConst, MatTraitConstManual, Rect, Size};
use opencv::{imgcodecs, imgproc};

use farsight::config::Config;
use farsight::inference::RuntimeConfig;
use farsight::stages::sr::{SrConfig, SrEngineConfig, SuperResolution};

/// The bound of deploy/models.sh's check (`ESRGAN_INT8_MIN_PSNR`), the same on every CPU; measured
/// 48.1 dB (×4) and 46.6 dB (×2) on these crops with U8S8 on an Intel Xeon with VNNI, 48.0 and
/// 46.3 dB with U8S8-reduce-range on an AVX2-only AMD EPYC (docs/SR.md).
const INT8_MIN_PSNR: f64 = 44.0;

fn onnx(model: &str) -> SrEngineConfig {
    SrEngineConfig {
        engine: "onnx".into(),
        model: model.into(),
    }
}

fn engines(x2: SrEngineConfig, x4: SrEngineConfig) -> SrConfig {
    SrConfig {
        x2,
        x4,
        ..SrConfig::default()
    }
}

fn load(x2: &str, x4: &str) -> SuperResolution {
    SuperResolution::new(&engines(onnx(x2), onnx(x4)), &RuntimeConfig::default(), "")
        .unwrap_or_else(|e| panic!("{x2}, {x4}: {e} — run deploy/setup.sh"))
}

/// The `heldout kitti` crops of the calibration list, read from the shared KITTI frames.
fn heldout_crops(kitti: &std::path::Path) -> Vec<Mat> {
    let list = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/deploy/convert/sr_calibration.txt")).unwrap();
    let mut out = Vec::new();
    for line in list.lines().map(|l| l.split('#').next().unwrap_or("")) {
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() != 7 || f[0] != "heldout" || f[1] != "kitti" {
            continue;
        }
        let n: Vec<i32> = f[3..].iter().map(|v| v.parse().unwrap()).collect();
        let img = imgcodecs::imread(kitti.join(f[2]).to_str().unwrap(), imgcodecs::IMREAD_COLOR).unwrap();
        out.push(Mat::roi(&img, Rect::new(n[0], n[1], n[2], n[3])).unwrap().try_clone().unwrap());
    }
    assert_eq!(out.len(), 14, "held-out KITTI crops in the list");
    out
}

/// Squared error and value count between two lists of equal-size 8-bit images, and the largest
/// absolute difference.
fn compare(a: &[Mat], b: &[Mat]) -> (f64, usize, u8) {
    assert_eq!(a.len(), b.len());
    let (mut se, mut n, mut max) = (0f64, 0usize, 0u8);
    for (x, y) in a.iter().zip(b) {
        assert_eq!((x.cols(), x.rows()), (y.cols(), y.rows()));
        for (p, q) in x.data_bytes().unwrap().iter().zip(y.data_bytes().unwrap()) {
            let d = p.abs_diff(*q);
            se += f64::from(d) * f64::from(d);
            max = max.max(d);
        }
        n += x.data_bytes().unwrap().len();
    }
    (se, n, max)
}

fn psnr(a: &[Mat], b: &[Mat]) -> f64 {
    let (se, n, _) = compare(a, b);
    10.0 * (255.0f64 * 255.0 / (se / n as f64).max(1e-12)).log10()
}

fn bicubic(imgs: &[Mat], s: i32) -> Vec<Mat> {
    imgs.iter()
        .map(|m| {
            let mut o = Mat::default();
            imgproc::resize(m, &mut o, Size::new(m.cols() * s, m.rows() * s), 0.0, 0.0, imgproc::INTER_CUBIC).unwrap();
            o
        })
        .collect()
}

#[test]
fn every_variant_matches_the_fp32_model_on_kitti_crops() {
    if !common::require_models(
        "every_variant_matches_the_fp32_model_on_kitti_crops",
        &[
            "esrgan-slim-x2.onnx",
            "esrgan-slim-x4.onnx",
            "esrgan-slim-x2-d2s.onnx",
            "esrgan-slim-x4-d2s.onnx",
            "esrgan-slim-x2-d2s-int8.onnx",
            "esrgan-slim-x4-d2s-int8.onnx",
        ],
    ) {
        return;
    }
    let Some(data) = common::require_shared("every_variant_matches_the_fp32_model_on_kitti_crops") else {
        return;
    };
    let crops = heldout_crops(&data.join("kitti/object"));
    let original = load("esrgan-slim-x2.onnx", "esrgan-slim-x4.onnx");
    let d2s = load("esrgan-slim-x2-d2s.onnx", "esrgan-slim-x4-d2s.onnx");
    let int8 = load("esrgan-slim-x2-d2s-int8.onnx", "esrgan-slim-x4-d2s-int8.onnx");
    // The int8 format the set-up chose for this CPU (deploy/convert/cpu_int8.py), from its record.
    let format = |s: u32| {
        let model = farsight::inference::model_path("", &format!("esrgan-slim-x{s}-d2s-int8.onnx"));
        let r = farsight::install::read(&model)
            .unwrap()
            .expect("the set-up's record of the int8 model");
        r.int8_format.expect("int8_format in the record")
    };
    for s in [2u32, 4] {
        let want = original.upscale_by(&crops, s).unwrap();
        assert_eq!(want.len(), crops.len());
        for (w, c) in want.iter().zip(&crops) {
            assert_eq!((w.cols(), w.rows()), (c.cols() * s as i32, c.rows() * s as i32), "×{s} shape");
        }
        // The DepthToSpace tail computes the same convolution: within 1 grey level.
        let (_, _, max) = compare(&want, &d2s.upscale_by(&crops, s).unwrap());
        assert!(max <= 1, "×{s} d2s differs from the original by {max} grey levels");
        // int8 against fp32.
        let q = int8.upscale_by(&crops, s).unwrap();
        let p = psnr(&want, &q);
        let f = format(s);
        eprintln!("×{s}: d2s max |diff| {max}; int8 ({f}) PSNR vs fp32 {p:.2} dB");
        assert!(p >= INT8_MIN_PSNR, "×{s} int8 ({f}) PSNR {p:.2} dB < {INT8_MIN_PSNR}");
        // Sanity: the model magnifies the same picture as bicubic (a channel swap, a shifted
        // phase or a wrong scale drops this far below), but it is not bicubic.
        let b = psnr(&want, &bicubic(&crops, s as i32));
        eprintln!("×{s}: fp32 PSNR vs bicubic {b:.2} dB");
        assert!((26.0..45.0).contains(&b), "×{s} ESRGAN vs bicubic {b:.2} dB");
    }
    // The batch dimension: one crop alone gives what it gave inside the batches above (the 14
    // crops went through as a batch of 8 and one of 6), also for a batch of two sizes.
    let solo = d2s.upscale_by(&crops[9..10], 4).unwrap();
    let mixed = [
        crops[9].clone(),
        Mat::roi(&crops[0], Rect::new(0, 0, 64, 48)).unwrap().try_clone().unwrap(),
    ];
    let both = d2s.upscale_by(&mixed, 4).unwrap();
    assert_eq!((both[1].cols(), both[1].rows()), (256, 192));
    let batched = d2s.upscale_by(&crops, 4).unwrap();
    let (_, _, max) = compare(&solo, &batched[9..10]);
    assert!(max <= 1, "batched vs alone: {max} grey levels");
    let (_, _, max) = compare(&solo, &both[..1]);
    assert!(max <= 1, "in a mixed-size call vs alone: {max} grey levels");
}

#[test]
fn bicubic_engine_is_opencv_inter_cubic_and_x1_is_the_crop() {
    let b = SrEngineConfig {
        engine: "bicubic".into(),
        model: String::new(),
    };
    let sr = SuperResolution::new(&engines(b.clone(), b), &RuntimeConfig::default(), "").unwrap();
    assert_eq!(sr.scales(), vec![1, 2, 3, 4], "x3 is bicubic by default");
    assert_eq!(sr.engine_name(4), "bicubic");
    let img = imgcodecs::imread(common::cached("assets/bus.jpg").to_str().unwrap(), imgcodecs::IMREAD_COLOR).unwrap();
    let crops = vec![
        Mat::roi(&img, Rect::new(100, 300, 96, 64)).unwrap().try_clone().unwrap(),
        Mat::roi(&img, Rect::new(400, 500, 64, 200)).unwrap().try_clone().unwrap(),
    ];
    for s in [2, 4] {
        let got = sr.upscale_by(&crops, s as u32).unwrap();
        let (_, _, max) = compare(&got, &bicubic(&crops, s));
        assert_eq!(max, 0, "×{s}");
    }
    let same = sr.upscale_by(&crops, 1).unwrap();
    assert_eq!(compare(&same, &crops).2, 0, "×1 is the crop");
}

#[test]
fn bad_sr_configs_name_the_field() {
    if !common::require_models(
        "bad_sr_configs_name_the_field",
        &["esrgan-slim-x2-d2s-int8.onnx", "esrgan-slim-x4-d2s.onnx", "yolov8-fall.onnx"],
    ) {
        return;
    }
    let rt = RuntimeConfig::default();
    let err = |cfg: SrConfig| SuperResolution::new(&cfg, &rt, "").expect_err("must fail").to_string();
    let bic = SrEngineConfig {
        engine: "bicubic".into(),
        model: String::new(),
    };
    // A missing model.
    let e = err(engines(bic.clone(), onnx("/nonexistent/sr-x4.onnx")));
    assert!(
        e.starts_with("sr.x4.model: ") && e.contains("/nonexistent/sr-x4.onnx") && e.contains("not found"),
        "{e}"
    );
    // A model whose scale differs from its key: the ×2 model under x4, and the ×4 under x2.
    let e = err(engines(bic.clone(), onnx("esrgan-slim-x2-d2s-int8.onnx")));
    assert!(
        e.starts_with("sr.x4.model: ") && e.contains("into 32x32") && e.contains("does not magnify by 4"),
        "{e}"
    );
    let e = err(engines(onnx("esrgan-slim-x4-d2s.onnx"), bic.clone()));
    assert!(e.starts_with("sr.x2.model: ") && e.contains("does not magnify by 2"), "{e}");
    // A file that is not a model.
    let junk = common::temp_db().with_extension("junk.onnx");
    std::fs::write(&junk, vec![0x5Au8; 2048]).unwrap();
    let e = err(engines(onnx(junk.to_str().unwrap()), bic.clone()));
    assert!(e.starts_with("sr.x2.model: ") && e.contains("cannot be loaded"), "{e}");
    // A detector is not an SR model (wrong input layout).
    let e = err(engines(bic.clone(), onnx("yolov8-fall.onnx")));
    assert!(e.starts_with("sr.x4.model: "), "{e}");
    // Unknown engine, empty model, an off scale that `sr.scale` needs.
    let e = err(engines(
        bic.clone(),
        SrEngineConfig {
            engine: "esrgan".into(),
            model: String::new(),
        },
    ));
    assert!(e.starts_with("sr.x4.engine: unknown engine \"esrgan\""), "{e}");
    let e = err(engines(onnx(""), bic.clone()));
    assert!(e.starts_with("sr.x2.model: empty"), "{e}");
    let off = SrEngineConfig {
        engine: "off".into(),
        model: String::new(),
    };
    let e = err(engines(bic.clone(), off.clone()));
    assert!(e.starts_with("sr.scale: 4 is not an offered magnification"), "{e}");
    // An off scale is refused at call time, naming what is offered.
    let sr = SuperResolution::new(
        &SrConfig {
            scale: 2,
            ..engines(bic, off)
        },
        &rt,
        "",
    )
    .unwrap();
    assert_eq!(sr.scales(), vec![1, 2, 3], "x3 is bicubic by default");
    let m = Mat::new_rows_cols_with_default(8, 8, cv::CV_8UC3, 0.into()).unwrap();
    let e = sr.upscale_by(&[m], 4).unwrap_err().to_string();
    assert!(e.contains("×4 is not offered (offered: ×1, ×2"), "{e}");
    // Through the config layers: an environment override and a file with the old flat keys.
    let cfg = Config::load_with_env(None, vec![("FARSIGHT__SR__X4__ENGINE".to_string(), "\"nearest\"".to_string())]).unwrap();
    let e = err(cfg.sr);
    assert!(e.starts_with("sr.x4.engine: unknown engine \"nearest\""), "{e}");
    let old = common::temp_db().with_extension("old.toml");
    std::fs::write(&old, "[sr]\nengine = \"bicubic\"\n").unwrap();
    let e = Config::load_with_env(Some(&old), Vec::new()).unwrap_err().to_string();
    assert!(e.contains("engine") && e.contains("unknown field"), "{e}");
}
