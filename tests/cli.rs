//! `farsight detect` on bad input: a non-zero exit and one line naming the problem, never a panic.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use opencv::core::{Mat, Scalar, Vector, CV_8UC3};
use opencv::imgcodecs;

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("farsight-cli-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn png(path: &Path, w: i32, h: i32) {
    let m = Mat::new_rows_cols_with_default(h, w, CV_8UC3, Scalar::all(90.0)).unwrap();
    assert!(imgcodecs::imwrite(path.to_str().unwrap(), &m, &Vector::new()).unwrap());
}

fn calib(path: &Path, fx: &str, p3_tx: &str) {
    let text = format!(
        "P2: {fx} 0 600 44.8 0 {fx} 170 0.2 0 0 1 0.003\nP3: {fx} 0 600 {p3_tx} 0 {fx} 170 2.2 0 0 1 0.003\nR0_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_to_cam: 0 -1 0 0 0 0 -1 0 1 0 0 0\n"
    );
    std::fs::write(path, text).unwrap();
}

/// Runs the binary; asserts failure with exactly one stderr line containing every `needle`.
fn fails_with(args: &[&str], env: &[(&str, &str)], needles: &[&str]) {
    let out = Command::new(env!("CARGO_BIN_EXE_farsight"))
        .args(args)
        .envs(env.iter().copied())
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{args:?} succeeded: {stderr}");
    assert!(!stderr.contains("panicked"), "{args:?} panicked: {stderr}");
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "{args:?}: expected one line, got {stderr}");
    for n in needles {
        assert!(lines[0].contains(n), "{args:?}: {:?} lacks {n:?}", lines[0]);
    }
}

#[test]
fn bad_inputs_exit_nonzero_with_one_line() {
    let d = tmpdir("bad");
    let (l, r, small, c) = (d.join("l.png"), d.join("r.png"), d.join("small.png"), d.join("calib.txt"));
    png(&l, 640, 200);
    png(&r, 640, 200);
    png(&small, 320, 200);
    calib(&c, "721.5", "-339.5");
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let (ls, rs, cs) = (s(&l), s(&r), s(&c));

    // Missing file.
    fails_with(
        &["detect", "--left", "/nonexistent/l.png", "--right", &rs, "--calib", &cs],
        &[],
        &["left", "/nonexistent/l.png"],
    );
    // Undecodable and truncated images.
    let garbage = d.join("garbage.png");
    std::fs::write(&garbage, b"definitely not a png").unwrap();
    fails_with(
        &["detect", "--left", &s(&garbage), "--right", &rs, "--calib", &cs],
        &[],
        &["left", "not a PNG or JPEG"],
    );
    let full = std::fs::read(&l).unwrap();
    let trunc = d.join("trunc.png");
    std::fs::write(&trunc, &full[..full.len() / 3]).unwrap();
    fails_with(&["detect", "--left", &ls, "--right", &s(&trunc), "--calib", &cs], &[], &["right"]);
    // Left/right size mismatch.
    fails_with(
        &["detect", "--left", &ls, "--right", &s(&small), "--calib", &cs],
        &[],
        &["right", "differs from left"],
    );
    // Zero, NaN and negative calibration.
    let c0 = d.join("c0.txt");
    calib(&c0, "0", "-339.5");
    fails_with(
        &["detect", "--left", &ls, "--right", &rs, "--calib", &s(&c0)],
        &[],
        &["calibration.fx"],
    );
    let cn = d.join("cn.txt");
    calib(&cn, "nan", "-339.5");
    fails_with(
        &["detect", "--left", &ls, "--right", &rs, "--calib", &s(&cn)],
        &[],
        &["P2", "non-finite"],
    );
    let cb = d.join("cb.txt");
    calib(&cb, "721.5", "400");
    fails_with(
        &["detect", "--left", &ls, "--right", &rs, "--calib", &s(&cb)],
        &[],
        &["calibration.baseline_m"],
    );
    // Over the size limit (lowered by the environment override).
    fails_with(
        &["detect", "--left", &ls, "--right", &rs, "--calib", &cs],
        &[("FARSIGHT__LIMITS__MAX_DIM", "600")],
        &["left", "size limit"],
    );
    // Depth map of the wrong size (a 16-bit PNG).
    let depth = d.join("depth.png");
    let m = Mat::new_rows_cols_with_default(50, 60, opencv::core::CV_16U, Scalar::all(2560.0)).unwrap();
    assert!(imgcodecs::imwrite(depth.to_str().unwrap(), &m, &Vector::new()).unwrap());
    fails_with(
        &["detect", "--left", &ls, "--depth", &s(&depth), "--calib", &cs],
        &[],
        &["depth", "differs from left"],
    );
    // An 8-bit image given as depth.
    fails_with(
        &["detect", "--left", &ls, "--depth", &rs, "--calib", &cs],
        &[],
        &["depth", "16-bit"],
    );
    // Missing and corrupt models.
    fails_with(
        &["detect", "--left", &ls, "--right", &rs, "--calib", &cs],
        &[("FARSIGHT__DETECT__FAR__MODEL", "/nonexistent/yolo11x.onnx")],
        &["/nonexistent/yolo11x.onnx", "not found"],
    );
    let bad_model = d.join("bad.onnx");
    std::fs::write(&bad_model, b"garbage").unwrap();
    fails_with(
        &["detect", "--left", &ls, "--right", &rs, "--calib", &cs],
        &[
            ("FARSIGHT__SR__X4__ENGINE", "\"onnx\""),
            ("FARSIGHT__SR__X4__MODEL", &s(&bad_model)),
        ],
        &["bad.onnx", "cannot be loaded"],
    );
    // Unknown mode and a bad config value.
    fails_with(
        &["detect", "--left", &ls, "--right", &rs, "--calib", &cs, "--mode", "magic"],
        &[],
        &["unknown mode"],
    );
    fails_with(
        &["detect", "--left", &ls, "--right", &rs, "--calib", &cs],
        &[("FARSIGHT__STEREO__BLOCK_SIZE", "4")],
        &["stereo.block_size"],
    );
    // Missing ONNX Runtime.
    fails_with(
        &["detect", "--left", &ls, "--right", &rs, "--calib", &cs],
        &[("FARSIGHT__RUNTIME__ORT_DYLIB", "/nonexistent/libonnxruntime.so")],
        &["onnx runtime", "not found"],
    );
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn detect_json_is_the_documented_shape() {
    let Some(data) = common::require_shared("detect_json_is_the_documented_shape") else {
        return;
    };
    let out_png = tmpdir("draw").join("overlay.png");
    let out = Command::new(env!("CARGO_BIN_EXE_farsight"))
        .args([
            "detect",
            "--kitti",
            data.join("kitti/object").to_str().unwrap(),
            "--frame",
            "000107",
            "--mode",
            "dynamic",
            "--draw",
            out_png.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["frame"], "000107");
    assert_eq!(v["mode"], "dynamic");
    let dets = v["detections"].as_array().unwrap();
    assert!(!dets.is_empty());
    for d in dets {
        assert_eq!(d["box"].as_array().unwrap().len(), 4);
        assert!(d["score"].is_number() && d["class"].is_string() && d["class_id"].is_number());
        assert!(d["distance_m"].is_number());
        assert!(d["branch"] == "near" || d["branch"] == "far");
    }
    for t in v["tiles"].as_array().unwrap() {
        // Depth-scaled crops: each magnified by its depth band (1 = native, 2, 4).
        assert!([1, 2, 4].contains(&t["scale"].as_u64().unwrap()), "{t}");
        assert_eq!(t["box"].as_array().unwrap().len(), 4);
    }
    for k in ["stereo", "tiling", "sr", "near", "far", "fusion", "total"] {
        assert!(v["timings_ms"][k].is_number(), "timings_ms.{k}");
    }
    let drawn = imgcodecs::imread(out_png.to_str().unwrap(), imgcodecs::IMREAD_COLOR).unwrap();
    assert_eq!(
        (
            opencv::prelude::MatTraitConst::cols(&drawn),
            opencv::prelude::MatTraitConst::rows(&drawn)
        ),
        (1242, 375)
    );
}
