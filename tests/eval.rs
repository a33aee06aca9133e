//! `farsight eval` on the shared KITTI frames: paired comparisons, who found what, galleries,
//! precision–recall curves and KITTI result files (read back against the COCO results); the
//! KITTI odometry layout, on the real sequence and on broken copies of a synthetic one.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use farsight::eval::kitti::{self, KittiSource};
use farsight::frame::FrameInput;

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("farsight-eval-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
}

/// Runs the binary with `args` (a path is an argument like any other).
fn farsight(args: &[&dyn AsRef<std::ffi::OsStr>]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_farsight"))
        .args(args.iter().map(|a| a.as_ref()))
        .output()
        .unwrap()
}

#[test]
fn eval_writes_comparisons_galleries_curves_and_kitti_files() {
    let Some(data) = common::require_shared("eval_writes_comparisons_galleries_curves_and_kitti_files") else {
        return;
    };
    let dir = tmpdir("object");
    let (out, results) = (dir.join("out"), dir.join("kitti"));
    let kitti = data.join("kitti/object");
    let o = farsight(&[
        &"eval",
        &"--modes",
        &"baseline,sahi",
        &"--overlays",
        &"0",
        &"--frames",
        &"000107,000001,000006",
        &"--kitti",
        &kitti,
        &"--out",
        &out,
        &"--kitti-results",
        &results,
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("| mode − sahi |") && stdout.contains("baseline: true detections"),
        "{stdout}"
    );
    let report = json(&out.join("report.json"));
    assert_eq!(report["reference"], "sahi");
    assert!(report["bootstrap"]["resamples"].as_u64().unwrap() >= 2000);
    let (base, sahi) = (&report["modes"][0]["eval"]["iou"], &report["modes"][1]["eval"]["iou"]);
    let comparisons = report["comparisons"].as_array().unwrap();
    assert_eq!(comparisons.len(), 10);
    let ranges = ["0-30", "30-50", "50-100", "100+", "all"];
    for c in comparisons {
        let keys: Vec<&str> = c.as_object().unwrap().keys().map(String::as_str).collect();
        assert_eq!(keys, ["ci95", "diff", "metric", "mode", "range", "reference"]);
        assert_eq!((c["mode"].as_str(), c["reference"].as_str()), (Some("baseline"), Some("sahi")));
        let r = c["range"].as_str().unwrap();
        let k = ranges.iter().position(|x| *x == r).unwrap();
        let slice = |e: &serde_json::Value| if k == 4 { e["all"].clone() } else { e["bins"][k].clone() };
        let field = match c["metric"].as_str().unwrap() {
            "true_detections" => "tp",
            "false_positives" => "fp",
            m => panic!("metric {m}"),
        };
        // The difference is the tables' difference; the interval is ordered.
        let diff = slice(base)[field].as_f64().unwrap() - slice(sahi)[field].as_f64().unwrap();
        assert_eq!(c["diff"].as_f64().unwrap(), diff, "{c}");
        let (lo, hi) = (c["ci95"][0].as_f64().unwrap(), c["ci95"][1].as_f64().unwrap());
        assert!(lo <= hi, "{c}");
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("## Differences from `sahi`") && md.contains("within noise"), "{md}");
    assert!(md.contains("## Who found what"), "{md}");

    // Who found what: every ground-truth object once; found_by agrees with the true detections.
    let objects = report["objects"].as_array().unwrap();
    assert_eq!(objects.len() as u64, base["all"]["gt"].as_u64().unwrap());
    for (mode, e) in [("baseline", base), ("sahi", sahi)] {
        let found = objects
            .iter()
            .filter(|o| o["found_by"].as_array().unwrap().iter().any(|m| m == mode))
            .count();
        assert_eq!(found as u64, e["all"]["tp"].as_u64().unwrap(), "{mode}");
    }
    // The galleries and the charts: real PNGs, wide enough to read.
    for f in [
        "missed_baseline_vs_sahi.png",
        "fp_far_baseline.png",
        "fp_far_sahi.png",
        "pr_curves.png",
        "timeline.png",
    ] {
        let img = opencv::imgcodecs::imread(out.join(f).to_str().unwrap(), opencv::imgcodecs::IMREAD_COLOR).unwrap();
        use opencv::prelude::MatTraitConst;
        assert!(img.cols() >= 1000 && img.rows() >= 300, "{f}: {}x{}", img.cols(), img.rows());
    }
    let curves = report["modes"][1]["eval"]["pr_curves"].as_array().unwrap();
    assert_eq!(curves.len(), 5);
    assert_eq!(curves[4]["ap40"], sahi["all"]["ap40"]);

    // KITTI result files: one per frame and mode, 16 fields a line, read back equal to the COCO
    // results of the same run (mapped classes).
    let per_frame: Vec<String> = report["modes"][0]["per_frame"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["frame"].as_str().unwrap().to_string())
        .collect();
    let types: BTreeMap<&str, &str> = [
        ("car", "Car"),
        ("truck", "Truck"),
        ("bus", "Van"),
        ("person", "Pedestrian"),
        ("bicycle", "Cyclist"),
    ]
    .into();
    for mode in ["baseline", "sahi"] {
        let coco = json(&out.join(format!("results_{mode}.json")));
        let mut total = 0;
        for (i, frame) in per_frame.iter().enumerate() {
            let path = results.join(mode).join(format!("{frame}.txt"));
            let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            for line in text.lines() {
                let f: Vec<&str> = line.split(' ').collect();
                assert_eq!(f.len(), 16, "{line}");
                assert_eq!(&f[1..4], ["-1", "-1", "-10"], "{line}");
                assert_eq!(&f[8..15], ["-1", "-1", "-1", "-1000", "-1000", "-1000", "-10"], "{line}");
            }
            let read = kitti::parse_labels(&path.display().to_string(), &text).unwrap();
            let scores: Vec<f64> = text.lines().map(|l| l.split(' ').nth(15).unwrap().parse().unwrap()).collect();
            let expected: Vec<&serde_json::Value> = coco
                .as_array()
                .unwrap()
                .iter()
                .filter(|r| r["image_id"] == i + 1 && types.contains_key(r["class"].as_str().unwrap()))
                .collect();
            assert_eq!(read.len(), expected.len(), "{mode} {frame}");
            for ((l, s), r) in read.iter().zip(&scores).zip(&expected) {
                assert_eq!(l.class, types[r["class"].as_str().unwrap()]);
                let b: Vec<f64> = r["bbox"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
                let back = [l.bbox.x1, l.bbox.y1, l.bbox.x2, l.bbox.y2].map(f64::from);
                // Exact: both files write each f32 as its shortest decimal (COCO's w, h are differences).
                assert_eq!((l.bbox.x1, l.bbox.y1), (b[0] as f32, b[1] as f32), "{mode} {frame}");
                for (got, want) in back[2..].iter().zip([b[0] + b[2], b[1] + b[3]]) {
                    assert!((got - want).abs() < 1e-3, "{mode} {frame}: {back:?} vs {b:?}");
                }
                assert_eq!(*s as f32, r["score"].as_f64().unwrap() as f32);
            }
            total += read.len();
        }
        assert!(total > 0, "{mode}: no detections written");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_odometry_sequence_reads_and_evaluates_without_labels() {
    let Some(data) = common::require_shared("the_odometry_sequence_reads_and_evaluates_without_labels") else {
        return;
    };
    let seq = data.join("kitti/odometry/sequences/00");
    let source = KittiSource::open(&seq).unwrap();
    assert_eq!(source.layout(), "odometry");
    let ids = source.frame_ids().unwrap();
    assert_eq!(ids.len(), 20);
    assert_eq!((source.time_s("000000"), source.time_s("000019")), (Some(0.0), Some(1.969964)));
    assert!(source.labels("000000").unwrap().is_none());
    let c = source.frame_calibration("000003").unwrap();
    assert!((c.fx - 718.856).abs() < 1e-9 && (c.baseline_m - (45.38225 + 337.2877) / 718.856).abs() < 1e-9);
    let f = source.frame("000003", 4096).unwrap();
    let FrameInput::Stereo { left, right } = &f.input else {
        panic!("not stereo")
    };
    use opencv::prelude::MatTraitConst;
    assert_eq!((left.cols(), left.rows(), right.cols()), (1241, 376, 1241));
    // The sequence as a half-resolution camera: both views shrunk, the calibration scaled, the
    // baseline kept.
    let half = source.clone().with_resample("0.5".parse().unwrap());
    let f = half.frame("000003", 4096).unwrap();
    let FrameInput::Stereo { left, right } = &f.input else {
        panic!("not stereo")
    };
    assert_eq!((left.cols(), left.rows(), right.cols(), right.rows()), (620, 188, 620, 188));
    let h = half.frame_calibration("000003").unwrap();
    assert_eq!((h.fx, h.cx, h.baseline_m), (c.fx / 2.0, c.cx / 2.0, c.baseline_m));
    assert_eq!(f.calibration, h);

    let out = tmpdir("odometry");
    let (k, r) = (out.join("k"), out.join("r"));
    let o = farsight(&[
        &"eval",
        &"--modes",
        &"baseline",
        &"--frames",
        &"000000,000001",
        &"--kitti-results",
        &k,
        &"--out",
        &r,
        &"--kitti",
        &seq,
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = json(&out.join("r/report.json"));
    assert_eq!(
        (report["dataset"]["layout"].as_str(), report["dataset"]["stereo_frames"].as_u64()),
        (Some("odometry"), Some(2))
    );
    let m = &report["modes"][0];
    assert!(m["eval"].is_null() && m["realtime"].is_null());
    let t: Vec<f64> = m["timeline"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["t_s"].as_f64().unwrap())
        .collect();
    assert_eq!(t, [0.0, 0.1036117]);
    // Not adaptive: no learner fields; no SR in baseline.
    let first = &m["timeline"][0];
    assert!(first["phase"].is_null() && first["threshold"].is_null() && first["activation_ratio"].is_null());
    assert_eq!((first["sr_on"].as_bool(), first["tiles"].as_u64()), (Some(false), Some(0)));
    let md = std::fs::read_to_string(out.join("r/report.md")).unwrap();
    assert!(
        md.contains("all stereo; 0 with labels")
            && md.contains("## Detections (no labels)")
            && md.contains("| mode | detections/frame |")
            && !md.contains("True detections")
            && !md.contains("Recall")
            && !md.contains("Differences from"),
        "{md}"
    );
    assert!(out.join("r/timeline.png").is_file() && !out.join("r/missed_baseline_vs_sahi.png").exists());
    assert!(out.join("k/baseline/000001.txt").is_file());
    let _ = std::fs::remove_dir_all(&out);
}

/// A synthetic odometry sequence (never KITTI data): `n` stereo frames, calib.txt and times.txt.
fn synthetic_sequence(name: &str, n: usize) -> PathBuf {
    let root = tmpdir(name).join("sequences/07");
    for d in ["image_2", "image_3"] {
        std::fs::create_dir_all(root.join(d)).unwrap();
    }
    let p = |tx: f64| format!("360 0 320 {tx} 0 360 96 0 0 0 1 0");
    std::fs::write(
        root.join("calib.txt"),
        format!("P0: {}\nP1: {}\nP2: {}\nP3: {}\n", p(0.0), p(-192.0), p(0.0), p(-192.0)),
    )
    .unwrap();
    let times: String = (0..n).map(|i| format!("{:e}\n", i as f64 * 0.1)).collect();
    std::fs::write(root.join("times.txt"), times).unwrap();
    for i in 0..n {
        common::synthetic_png(&root.join(format!("image_2/{i:06}.png")), 320, 96, i as i32);
        common::synthetic_png(&root.join(format!("image_3/{i:06}.png")), 320, 96, i as i32 + 6);
    }
    root
}

fn open_err(root: &Path) -> String {
    match KittiSource::open(root) {
        Ok(_) => panic!("{} opened", root.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn broken_odometry_sequences_fail_naming_the_file() {
    let root = synthetic_sequence("broken", 3);
    let s = KittiSource::open(&root).unwrap();
    assert_eq!(
        (s.layout(), s.frame_ids().unwrap().len(), s.time_s("000002")),
        ("odometry", 3, Some(0.2))
    );
    assert!((s.frame_calibration("000000").unwrap().baseline_m - 192.0 / 360.0).abs() < 1e-12);
    let copy = |name: &str| {
        let to = tmpdir(name).join("07");
        std::fs::create_dir_all(to.join("image_2")).unwrap();
        std::fs::create_dir_all(to.join("image_3")).unwrap();
        for f in [
            "calib.txt",
            "times.txt",
            "image_2/000000.png",
            "image_2/000001.png",
            "image_3/000000.png",
            "image_3/000001.png",
        ] {
            std::fs::copy(root.join(f), to.join(f)).unwrap();
        }
        to
    };

    let d = copy("no-calib");
    std::fs::remove_file(d.join("calib.txt")).unwrap();
    let e = open_err(&d);
    assert!(e.contains(&d.join("calib.txt").display().to_string()), "{e}");

    let d = copy("bad-p2");
    let calib = std::fs::read_to_string(d.join("calib.txt")).unwrap();
    let calib: String = calib
        .lines()
        .map(|l| {
            if l.starts_with("P2:") {
                "P2: 360 0 320\n".to_string()
            } else {
                format!("{l}\n")
            }
        })
        .collect();
    std::fs::write(d.join("calib.txt"), calib).unwrap();
    let e = open_err(&d);
    assert!(e.contains("calib.txt") && e.contains("P2 has 3 values, expected 12"), "{e}");
    std::fs::write(d.join("calib.txt"), "P2: 360 0 320 x 0 360 96 0 0 0 1 0\nP3: 1 2\n").unwrap();
    let e = open_err(&d);
    assert!(e.contains("calib.txt") && e.contains("P2:"), "{e}");

    let d = copy("short-times");
    std::fs::write(d.join("times.txt"), "0.0\n").unwrap();
    let e = open_err(&d);
    assert!(
        e.contains(&d.join("times.txt").display().to_string()) && e.contains("1 time stamps for 2 images"),
        "{e}"
    );
    std::fs::write(d.join("times.txt"), "0.0\nsoon\n").unwrap();
    let e = open_err(&d);
    assert!(e.contains("times.txt") && e.contains("line 2"), "{e}");
    std::fs::remove_file(d.join("times.txt")).unwrap();
    assert!(open_err(&d).contains("times.txt"));

    let d = copy("one-sided");
    std::fs::remove_file(d.join("image_3/000001.png")).unwrap();
    let e = open_err(&d);
    assert!(
        e.contains("image_2") && e.contains("image_3") && e.contains("000001 is only in"),
        "{e}"
    );

    // A broken image is found when its frame is read, and named.
    let d = copy("bad-image");
    std::fs::write(d.join("image_2/000001.png"), b"\x89PNG\r\n\x1a\n not really").unwrap();
    let s = KittiSource::open(&d).unwrap();
    assert!(s.frame("000000", 4096).is_ok());
    let e = s.frame("000001", 4096).unwrap_err().to_string();
    assert!(e.contains(&d.join("image_2/000001.png").display().to_string()), "{e}");

    // And the command line says so in one line.
    let d = copy("cli");
    std::fs::remove_file(d.join("calib.txt")).unwrap();
    let o = farsight(&[&"eval", &"--modes", &"baseline", &"--kitti", &d]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && stderr.contains("error: --kitti: calib ") && stderr.contains("calib.txt"),
        "{stderr}"
    );
    let _ = std::fs::remove_dir_all(root.parent().unwrap().parent().unwrap());
}

#[test]
fn eval_resample_scales_frames_boxes_and_heights_and_states_it() {
    let Some(data) = common::require_shared("eval_resample_scales_frames_boxes_and_heights_and_states_it") else {
        return;
    };
    let kitti = data.join("kitti/object");
    let dir = tmpdir("resample");
    let (out, results) = (dir.join("out"), dir.join("kitti"));
    // 000107 is a stereo pair, 000001 RGB-D from its Velodyne scan.
    let o = farsight(&[
        &"eval",
        &"--modes",
        &"baseline",
        &"--overlays",
        &"0",
        &"--frames",
        &"000107,000001",
        &"--resample",
        &"0.5",
        &"--kitti",
        &kitti,
        &"--out",
        &out,
        &"--kitti-results",
        &results,
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = json(&out.join("report.json"));
    assert_eq!(report["dataset"]["resample"], 0.5);
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains("Camera: **resampled ×0.5**") && md.contains("## Recall by apparent height"),
        "{md}"
    );
    // The occluded objects' split, in the tables and in report.json (one bin list per mode).
    assert!(md.contains("Occluded objects (KITTI occlusion ≥ 1):"), "{md}");
    for m in report["modes"].as_array().unwrap() {
        assert_eq!(m["eval"]["heights"]["occluded"].as_array().map(Vec::len), Some(6), "{m}");
    }
    // Every ground-truth object: its box and height half the label's, its distance the label's.
    let source = KittiSource::open(&kitti).unwrap();
    let objects = report["objects"].as_array().unwrap();
    assert!(objects.len() >= 8, "{}", objects.len());
    for o in objects {
        let labels = source.labels(o["frame"].as_str().unwrap()).unwrap().unwrap();
        let l = &labels[o["label_index"].as_u64().unwrap() as usize];
        let b: Vec<f64> = o["box"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        let want = [l.bbox.x1, l.bbox.y1, l.bbox.x2, l.bbox.y2].map(|v| f64::from(v) * 0.5);
        assert!(b.iter().zip(want).all(|(x, y)| (x - y).abs() < 1e-3), "{b:?} vs {want:?}");
        assert!((o["height_px"].as_f64().unwrap() - 0.5 * f64::from(l.bbox.height())).abs() < 1e-3);
        assert!((o["distance_m"].as_f64().unwrap() - f64::from(l.distance_m())).abs() < 1e-3);
    }
    // The height table counts the same objects; detections lie in the 621x188 frame.
    let e = &report["modes"][0]["eval"];
    let gt: u64 = e["heights"]["all"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b["gt"].as_u64().unwrap())
        .sum();
    assert_eq!(gt, e["iou"]["all"]["gt"].as_u64().unwrap());
    let dets = json(&out.join("results_baseline.json"));
    assert!(!dets.as_array().unwrap().is_empty());
    for d in dets.as_array().unwrap() {
        let b: Vec<f64> = d["bbox"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert!(b[0] + b[2] <= 621.5 && b[1] + b[3] <= 188.5, "{d}");
    }
    assert!(out.join("recall_by_height.png").is_file());
    let _ = std::fs::remove_dir_all(&dir);

    // Bad scales and a recording: refused, naming the flag.
    for bad in ["0", "-1", "1.5", "half"] {
        let o = farsight(&[&"eval", &"--kitti", &kitti, &format!("--resample={bad}")]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains("--resample") && err.contains("(0, 1]"),
            "{bad}: {err}"
        );
    }
    let o = farsight(&[&"bench", &"--kitti", &kitti, &"--resample", &"0"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--resample"));
    let o = farsight(&[&"eval", &"--mcap", &"drive.mcap", &"--resample", &"0.5"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("--resample: resamples KITTI folders"), "{err}");
}

/// `eval --gate-loops N` runs both gate policies side by side and puts their table into the
/// report; it refuses input it cannot loop, naming the flag.
#[test]
fn eval_gate_loops_compares_both_gate_policies() {
    let Some(data) = common::require_shared("eval_gate_loops_compares_both_gate_policies") else {
        return;
    };
    let dir = tmpdir("gate-loops");
    let out = dir.join("out");
    let kitti = data.join("kitti/object");
    let o = farsight(&[
        &"eval",
        &"--kitti",
        &kitti,
        &"--frames",
        &"000001,000004,000107",
        &"--modes",
        &"near",
        &"--gate-loops",
        &"4",
        &"--out",
        &out,
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    let gate = std::fs::read_to_string(out.join("gate.md")).unwrap();
    assert!(
        report.contains("## Gate policies over 4 loops") && report.contains(gate.trim()),
        "{report}"
    );
    // 3 frames × 4 loops through each gate: init (10 frames) then learn, both policies' rows.
    for policy in ["yield", "paper"] {
        let rows: Vec<&str> = gate.lines().filter(|l| l.starts_with(&format!("| {policy} |"))).collect();
        let all = rows
            .iter()
            .find(|l| l.contains("| all |"))
            .unwrap_or_else(|| panic!("{policy}: {gate}"));
        assert!(all.contains("| 12 |"), "{policy}: 12 frames in all: {all}");
        assert!(rows.iter().any(|l| l.contains("| init | 10 |")), "{policy}: {gate}");
    }
    let o = farsight(&[&"eval", &"--kitti", &kitti, &"--resample", &"0.5", &"--gate-loops", &"2"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("--gate-loops: needs --kitti, at the frames' own scale"),
        "{err}"
    );
}
