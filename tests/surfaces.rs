//! What users run, run as they would, each with the real binary or a real server on small
//! inputs (one KITTI frame, `--repeat 1`, synthetic frames where the data is not the point):
//! the README's quick start exactly as written; `bench`'s success path and its JSON; `calibrate`
//! end to end; `client --timeout-ms`; `load --pid`; `eval --reference`; `/readyz`, gRPC health and
//! `Detect` before warm-up and during the drain; `server.shutdown_grace_s` with work in flight;
//! an unknown `runtime.provider`.

mod common;

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use farsight::proto::v1 as pb;
use pb::perception_client::PerceptionClient;
use serde_json::Value;

const REPO: &str = env!("CARGO_MANIFEST_DIR");
const BIN: &str = env!("CARGO_BIN_EXE_farsight");

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("farsight-surfaces-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn farsight(args: &[&str]) -> Command {
    let mut c = Command::new(BIN);
    c.args(args).env("RUST_LOG", "warn");
    c
}

/// Runs `cmd`; its stdout, after asserting that it succeeded.
fn stdout_of(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?} failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// The one line a failing command prints (asserting a non-zero exit, no panic, one line).
fn error_line(out: &Output) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "succeeded: {stderr}");
    assert!(!stderr.contains("panicked"), "panicked: {stderr}");
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected one line, got {stderr}");
    lines[0].to_string()
}

fn json_file(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
}

/// `farsight detect --kitti <object> --frame 000107 --mode <mode> --format json`, once per mode
/// and test binary: the documented contract that the other commands' figures are held to.
fn detect_json(kitti: &Path, mode: &str) -> Value {
    static CACHE: OnceLock<std::sync::Mutex<std::collections::HashMap<String, Value>>> = OnceLock::new();
    let cache = CACHE.get_or_init(Default::default);
    if let Some(v) = cache.lock().unwrap().get(mode) {
        return v.clone();
    }
    let out = stdout_of(&mut farsight(&[
        "detect",
        "--kitti",
        kitti.to_str().unwrap(),
        "--frame",
        "000107",
        "--mode",
        mode,
        "--format",
        "json",
    ]));
    let v: Value = serde_json::from_str(&out).unwrap();
    cache.lock().unwrap().insert(mode.to_string(), v.clone());
    v
}

/// A labelled object of a KITTI label file.
struct Label {
    class: String,
    /// 0 fully visible, 1 partly, 2 largely occluded, 3 unknown.
    occluded: u8,
    bbox: [f32; 4],
    /// Norm of its 3D location, metres.
    distance: f32,
}

fn kitti_labels(path: &Path) -> Vec<Label> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            let n = |i: usize| f[i].parse::<f32>().unwrap();
            let (x, y, z) = (n(11), n(12), n(13));
            Label {
                class: f[0].to_string(),
                occluded: f[2].parse().unwrap_or(3),
                bbox: [n(4), n(5), n(6), n(7)],
                distance: (x * x + y * y + z * z).sqrt(),
            }
        })
        .collect()
}

fn iou(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    let area = |r: &[f32; 4]| (r[2] - r[0]) * (r[3] - r[1]);
    inter / (area(a) + area(b) - inter)
}

// ---- the README's quick start ------------------------------------------------------------------

/// The README's quick-start command line (the one `cargo run --release -- detect` line).
fn readme_quick_start() -> String {
    let readme = std::fs::read_to_string(Path::new(REPO).join("README.md")).unwrap();
    let lines: Vec<&str> = readme.lines().filter(|l| l.contains("cargo run --release -- detect")).collect();
    assert_eq!(lines.len(), 1, "README.md: one quick-start detect line expected: {lines:?}");
    lines[0].trim().to_string()
}

/// One row of `detect --format table`: class, score, distance, branch, box.
#[derive(Debug, PartialEq)]
struct Row {
    class: String,
    score: String,
    dist: String,
    branch: String,
    bbox: [f32; 4],
}

fn table_rows(table: &str) -> (String, Vec<Row>) {
    let mut lines = table.lines();
    let header = lines.next().unwrap_or_default().to_string();
    let columns = lines.next().unwrap_or_default();
    assert_eq!(
        columns.split_whitespace().collect::<Vec<_>>(),
        ["class", "score", "dist_m", "branch", "box"]
    );
    let rows = lines
        .take_while(|l| !l.starts_with("timings ms:"))
        .map(|l| {
            let (head, b) = l.split_once('[').unwrap_or_else(|| panic!("row without a box: {l:?}"));
            let f: Vec<&str> = head.split_whitespace().collect();
            assert_eq!(f.len(), 4, "{l:?}");
            let v: Vec<f32> = b.trim_end_matches(']').split(',').map(|x| x.trim().parse().unwrap()).collect();
            Row {
                class: f[0].into(),
                score: f[1].into(),
                dist: f[2].into(),
                branch: f[3].into(),
                bbox: [v[0], v[1], v[2], v[3]],
            }
        })
        .collect();
    (header, rows)
}

/// Cost: the set-up's second run (seconds: every step finds its work done) and one dynamic frame,
/// plus the frame once more for its JSON.
#[test]
fn the_readme_quick_start_runs_as_written() {
    let Some(data) = common::require_shared("the_readme_quick_start_runs_as_written") else {
        return;
    };
    let line = readme_quick_start();
    let (setup, rest) = line.split_once(" && ").unwrap_or_else(|| panic!("README quick start: {line}"));
    assert_eq!(setup, "bash deploy/setup.sh", "README quick start: {line}");
    let args = rest
        .strip_prefix("cargo run --release -- ")
        .unwrap_or_else(|| panic!("README quick start: {line}"));
    // As written, from the repository root. Only cargo's build step is replaced: the binary this
    // run of the tests built stands in for `cargo run --release --` (the same code; a release
    // build would take minutes). The data path is the README's when ../shared/data is there.
    let readme_data = Path::new(REPO).join("../shared/data");
    let args = if readme_data.is_dir() {
        args.to_string()
    } else {
        args.replace("../shared/data", data.to_str().unwrap())
    };
    let out = Command::new("bash")
        .arg("-c")
        .arg(format!("{setup} && \"$FARSIGHT_QUICK_START_BIN\" {args}"))
        .env("FARSIGHT_QUICK_START_BIN", BIN)
        .current_dir(REPO)
        .output()
        .unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "the quick start failed:\n{stdout}\n{stderr}");
    eprintln!("{stdout}");
    assert!(args.contains("--format table") && args.contains("--mode dynamic") && args.contains("--frame 000107"));

    // The table is the JSON contract's answer, row for row.
    let (header, rows) = table_rows(&stdout);
    let kitti = data.join("kitti/object");
    let j = detect_json(&kitti, "dynamic");
    let dets = j["detections"].as_array().unwrap();
    assert_eq!(
        header.split_whitespace().take(8).collect::<Vec<_>>(),
        [
            "frame",
            "000107",
            "mode",
            "dynamic",
            &dets.len().to_string(),
            "detections",
            &j["tiles"].as_array().unwrap().len().to_string(),
            "tiles"
        ]
    );
    assert!(!j["tiles"].as_array().unwrap().is_empty(), "dynamic magnifies far crops on 000107");
    let want: Vec<Row> = dets
        .iter()
        .map(|d| {
            let b: Vec<f32> = d["box"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
            Row {
                class: d["class"].as_str().unwrap().into(),
                score: d["score"].as_f64().unwrap().to_string(),
                dist: d["distance_m"].as_f64().map_or("-".into(), |v| v.to_string()),
                branch: d["branch"].as_str().unwrap().into(),
                bbox: [b[0], b[1], b[2], b[3]],
            }
        })
        .collect();
    assert_eq!(rows.len(), want.len(), "{stdout}");
    // Numbers as printed: to their last decimal (an f32 printed from its own digits).
    let close = |printed: &str, exact: &str, half: f64| match (printed.parse::<f64>(), exact.parse::<f64>()) {
        (Ok(p), Ok(e)) => (p - e).abs() <= half + 1e-6,
        _ => printed == exact,
    };
    for (r, w) in rows.iter().zip(&want) {
        assert_eq!((&r.class, &r.branch), (&w.class, &w.branch), "{r:?} vs {w:?}");
        assert!(close(&r.score, &w.score, 0.0005) && close(&r.dist, &w.dist, 0.05), "{r:?} vs {w:?}");
        // One printed decimal of an f32 (704.55 may print as 704.5 or 704.6).
        assert!(r.bbox.iter().zip(&w.bbox).all(|(a, b)| (a - b).abs() <= 0.101), "{r:?} vs {w:?}");
    }

    // Against the frame's labels: the cars are found where they are, and the visible ones at
    // their distance. A label's distance is its 3D box's bottom centre; the camera sees the near
    // side, up to half a car's length (about 2 m) nearer, and stereo adds Z²·σd/(f·b) with σd =
    // 1 px (f·b = 384.6 on this calibration): the tolerance is 2.5 m + Z²/384.6. A largely
    // occluded car's box also holds the car in front of it, whose depth it may take.
    let cars: Vec<Label> = kitti_labels(&kitti.join("label_2/000107.txt"))
        .into_iter()
        .filter(|l| l.class == "Car")
        .collect();
    assert_eq!(cars.len(), 7);
    let (mut found, mut used) = (Vec::new(), vec![false; rows.len()]);
    for car in &cars {
        // One detection per car: the best free vehicle box at IoU >= 0.5.
        let best = (0..rows.len())
            .filter(|&i| !used[i] && matches!(rows[i].class.as_str(), "car" | "truck" | "bus"))
            .max_by(|&a, &c| iou(&rows[a].bbox, &car.bbox).total_cmp(&iou(&rows[c].bbox, &car.bbox)));
        let Some(i) = best.filter(|&i| iou(&rows[i].bbox, &car.bbox) >= 0.5) else {
            continue;
        };
        used[i] = true;
        let r = &rows[i];
        let d: f32 = r.dist.parse().unwrap_or_else(|_| panic!("{r:?}: no distance"));
        let (z, tol) = (car.distance, 2.5 + car.distance * car.distance / 384.6);
        eprintln!("car at {z:.1} m (occluded {}): found at {d} m, {r:?}", car.occluded);
        if car.occluded <= 1 {
            assert!((d - z).abs() <= tol, "car at {z:.1} m found at {d} m (tolerance {tol:.1} m): {r:?}");
        }
        found.push(z);
    }
    eprintln!(
        "labelled cars found (distance m): {found:?} of {:?}",
        cars.iter().map(|c| c.distance).collect::<Vec<_>>()
    );
    assert!(cars.iter().filter(|c| c.occluded <= 1).count() >= 3);
    // Every labelled car but one (all seven when this was written), the 43 m one included.
    assert!(found.len() >= 6, "found {found:?}");
    assert!(found.iter().any(|&z| z > 40.0), "the 43 m car: {found:?}");
}

// ---- bench ------------------------------------------------------------------------------------

/// Cost: baseline and dynamic on one frame (a warm-up and one timed run each), bare SGBM three
/// times, the 220-frame tracker bench, and a spawned sidecar for 2 calls and 3 streams of 2
/// frames (about 15 dynamic frames in all).
#[test]
fn bench_runs_and_its_json_holds_its_figures() {
    let Some(data) = common::require_shared("bench_runs_and_its_json_holds_its_figures") else {
        return;
    };
    let kitti = data.join("kitti/object");
    let dir = tmpdir("bench");
    let json = dir.join("bench.json");
    let stdout = stdout_of(&mut farsight(&[
        "bench",
        "--kitti",
        kitti.to_str().unwrap(),
        "--frames",
        "000107",
        "--modes",
        "baseline,dynamic",
        "--repeat",
        "1",
        "--sidecar-calls",
        "2",
        "--json",
        json.to_str().unwrap(),
    ]));
    eprintln!("{stdout}");
    let v = json_file(&json);
    let p = &v["pipeline"];
    assert_eq!(p["frames"], serde_json::json!(["000107"]));
    // The CPU is this machine's, as /proc/cpuinfo names it.
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap();
    let model = cpuinfo
        .lines()
        .find_map(|l| l.strip_prefix("model name").map(|m| m.trim_start_matches([' ', '\t', ':']).trim()))
        .unwrap();
    assert_eq!(p["cpu"]["model"].as_str(), Some(model));
    assert!(stdout.starts_with(&format!("cpu: {model}")), "{stdout}");
    let modes = p["modes"].as_array().unwrap();
    assert_eq!(
        modes.iter().map(|m| m["mode"].as_str().unwrap()).collect::<Vec<_>>(),
        ["baseline", "dynamic"]
    );
    for m in modes {
        let name = m["mode"].as_str().unwrap();
        assert_eq!(m["runs"], 1, "{m}");
        // Each stage lies within the frame's time.
        let t = &m["median_ms"];
        let total = t["total"].as_f64().unwrap();
        for s in ["stereo", "tiling", "sr", "near", "far", "fusion"] {
            let x = t[s].as_f64().unwrap();
            assert!(x >= 0.0 && x <= total + 1e-6, "{name}: {s} {x} ms of {total} ms");
        }
        assert!(total > 0.0);
        // What it ran is what `farsight detect` answers on the frame.
        let d = detect_json(&kitti, name);
        assert_eq!(
            m["detections"].as_u64().unwrap() as usize,
            d["detections"].as_array().unwrap().len(),
            "{name}"
        );
        let tiles = d["tiles"].as_array().unwrap().len();
        assert_eq!(m["tiles"].as_u64().unwrap() as usize, tiles, "{name}");
        assert_eq!(m["sr_share"].as_f64().unwrap(), if tiles > 0 { 1.0 } else { 0.0 }, "{name}");
        assert_eq!(m["overlap_ratio"].is_null(), name == "baseline", "{m}");
        let row = stdout
            .lines()
            .find(|l| l.split_whitespace().next() == Some(name))
            .unwrap_or_else(|| panic!("no {name} row: {stdout}"));
        assert_eq!(row.split_whitespace().nth(1), Some("1"), "{row}");
    }
    assert!(modes[0]["tiles"] == 0 && modes[1]["tiles"].as_u64().unwrap() > 0);
    // Ratios only between modes that ran; the stereo ratio on the stereo frame.
    for k in [
        "sr_ratio_dynamic_vs_full",
        "total_ratio_dynamic_vs_sahi",
        "total_ratio_adaptive_vs_sahi",
        "mean_ratio_adaptive_vs_sahi",
    ] {
        assert!(p[k].is_null(), "{k}: {}", p[k]);
    }
    assert!(p["bare_sgbm_ms"].as_f64().unwrap() > 0.0 && p["stereo_ratio_vs_bare_sgbm"].as_f64().unwrap() > 0.0);
    let tr = &p["tracks"];
    assert_eq!((tr["objects"].as_u64(), tr["frames"].as_u64()), (Some(50), Some(200)));
    assert!((45..=68).contains(&tr["open_tracks"].as_u64().unwrap()), "{tr}");
    // The sidecar: its figures and the ratios of them.
    let s = &v["sidecar"];
    assert_eq!((s["mode"].as_str(), s["calls"].as_u64()), (Some("dynamic"), Some(2)));
    let f = |k: &str| s[k].as_f64().unwrap_or_else(|| panic!("sidecar.{k}: {s}"));
    for k in ["grpc_p50_ms", "inprocess_p50_ms", "one_stream_fps", "two_streams_fps"] {
        assert!(f(k) > 0.0, "{k}: {s}");
    }
    assert!((f("grpc_ratio") - f("grpc_p50_ms") / f("inprocess_p50_ms")).abs() < 1e-9, "{s}");
    assert!(
        (f("throughput_ratio") - f("two_streams_fps") / f("one_stream_fps")).abs() < 1e-9,
        "{s}"
    );
    // Its models are loaded: tens of MiB at the least; under 4 GiB on a one-worker sidecar.
    assert!((20.0..4096.0).contains(&f("peak_rss_mib")), "{s}");
    assert!(stdout.contains("sidecar (dynamic mode, 2 calls): gRPC p50"), "{stdout}");
    assert!(v["tracked"].is_null() && v["resample"] == 1.0, "{v}");
}

// ---- calibrate --------------------------------------------------------------------------------

/// A KITTI object folder of the shared frames `ids` (symbolic links in a temporary folder; no
/// data is copied).
fn kitti_subset(data: &Path, ids: &[&str], name: &str) -> PathBuf {
    let src = data.join("kitti/object");
    let dst = tmpdir(name);
    for sub in ["image_2", "image_3", "calib", "label_2", "velodyne"] {
        for id in ids {
            for ext in ["png", "txt", "bin"] {
                let f = src.join(sub).join(format!("{id}.{ext}"));
                if f.is_file() {
                    std::fs::create_dir_all(dst.join(sub)).unwrap();
                    std::os::unix::fs::symlink(&f, dst.join(sub).join(format!("{id}.{ext}"))).unwrap();
                }
            }
        }
    }
    dst
}

/// Cost: the near branch and every far crop of three frames, then one detect.
#[test]
fn calibrate_fits_tables_that_the_config_takes() {
    let Some(data) = common::require_shared("calibrate_fits_tables_that_the_config_takes") else {
        return;
    };
    let kitti = kitti_subset(&data, &["000107", "000001", "000006"], "calibrate");
    let out = kitti.with_extension("toml");
    let stdout = stdout_of(&mut farsight(&[
        "calibrate",
        "--kitti",
        kitti.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]));
    eprintln!("{stdout}");
    assert_eq!(std::fs::read_to_string(&out).unwrap(), stdout, "--out holds what was printed");
    assert!(stdout.contains("(3 frames)"), "{stdout}");
    let t: toml::Table = stdout.parse().unwrap_or_else(|e| panic!("not TOML: {e}\n{stdout}"));
    // One table, keyed by the two detectors the configuration loads (the set-up's NanoDet for
    // both: the identity of its registry weights, from its set-up record).
    let table = &t["table"].as_array().unwrap()[0];
    let record =
        std::fs::read_to_string(farsight::install::record_path(&farsight::inference::model_path("", "nanodet.onnx")).unwrap()).unwrap();
    let weights = record.lines().find_map(|l| l.strip_prefix("weights_sha256=")).unwrap();
    assert_eq!(table["near_sha256"].as_str(), Some(weights), "{stdout}");
    assert_eq!(table["far_sha256"].as_str(), Some(weights), "{stdout}");
    assert_eq!(table["near_model"].as_str(), Some("nanodet.onnx"));
    let tables = table["points"].as_table().unwrap();
    // Per magnification the tiling may use: a table, or a comment saying why there is none.
    let magnifications = common::config().tiling.magnifications;
    for m in &magnifications {
        let key = format!("far_x{m}");
        match tables.get(&key) {
            Some(v) => {
                let pts: Vec<[f64; 2]> = v
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|p| {
                        // TOML numbers: 0 is written as an integer.
                        let n = |v: &toml::Value| v.as_float().or_else(|| v.as_integer().map(|i| i as f64)).unwrap();
                        let p = p.as_array().unwrap();
                        [n(&p[0]), n(&p[1])]
                    })
                    .collect();
                // Far scores past the detector's threshold, near scores (0 = unseen) in [0, 1],
                // both ascending: a monotone map.
                let conf = f64::from(common::config().detect.far.conf_threshold);
                assert!(pts.len() >= 2, "{key}: {pts:?}");
                assert!(
                    pts.iter()
                        .all(|p| p[0] >= conf - 1e-3 && p[0] <= 1.0 && (0.0..=1.0).contains(&p[1])),
                    "{key}: {pts:?}"
                );
                assert!(pts.windows(2).all(|w| w[1][0] > w[0][0] && w[1][1] >= w[0][1]), "{key}: {pts:?}");
                let comment = stdout
                    .lines()
                    .rev()
                    .skip_while(|l| !l.starts_with(&format!("{key} =")))
                    .nth(1)
                    .unwrap();
                let n: Vec<usize> = comment.split_whitespace().filter_map(|w| w.parse().ok()).take(2).collect();
                assert!(n.len() == 2 && n[0] >= 10 && n[1] <= n[0], "{key}: {comment}");
            }
            None => assert!(stdout.contains(&format!("# {key}: ")), "{key}: neither table nor reason: {stdout}"),
        }
    }
    assert!(!tables.is_empty(), "three frames give at least one table: {stdout}");
    // `fusion.score_table = FILE` takes it: detect runs with it, and its far scores differ from
    // those without any table.
    let object = data.join("kitti/object");
    let frame = [
        "--kitti",
        object.to_str().unwrap(),
        "--frame",
        "000107",
        "--mode",
        "dynamic",
        "--format",
        "json",
    ];
    let run = |table: &str| -> Output {
        let out = farsight(&["detect"])
            .args(frame)
            .env("FARSIGHT__FUSION__SCORE_TABLE", table)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        out
    };
    let far_scores = |out: &Output| -> Vec<f64> {
        let v: Value = serde_json::from_slice(&out.stdout).unwrap();
        v["detections"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|d| d["branch"] == "far")
            .map(|d| d["score"].as_f64().unwrap())
            .collect()
    };
    let with = far_scores(&run(out.to_str().unwrap()));
    let raw = far_scores(&run("none"));
    assert!(!raw.is_empty(), "dynamic has far boxes on 000107");
    assert_ne!(with, raw, "the fitted tables left every far score as it was");
    // The default is the shipped table for these models (its far scores are mapped too).
    let shipped = detect_json(&object, "dynamic");
    let shipped: Vec<f64> = shipped["detections"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|d| d["branch"] == "far")
        .map(|d| d["score"].as_f64().unwrap())
        .collect();
    assert_ne!(shipped, raw, "the shipped table is not in force by default");
    // A table fitted for another model is refused, naming both, and the default stays in force.
    let other = kitti.with_extension("other.toml");
    std::fs::write(&other, stdout.replace(weights, &"ab".repeat(32))).unwrap();
    let refused = run(other.to_str().unwrap());
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(
        stderr.contains("refused") && stderr.contains(&"ab".repeat(8)) && stderr.contains(&weights[..16]),
        "{stderr}"
    );
    assert_eq!(far_scores(&refused), shipped, "the default table stays in force");
    // A folder that is not there is named.
    let line = error_line(&farsight(&["calibrate", "--kitti", "/nonexistent/kitti"]).output().unwrap());
    assert!(line.contains("--kitti /nonexistent/kitti"), "{line}");
}

// ---- eval --reference ---------------------------------------------------------------------------

/// Cost: baseline and near on one frame, 10,000 bootstrap resamples of it.
#[test]
fn eval_reference_names_the_mode_the_others_are_compared_with() {
    let Some(data) = common::require_shared("eval_reference_names_the_mode_the_others_are_compared_with") else {
        return;
    };
    let kitti = data.join("kitti/object");
    let json = tmpdir("eval-ref").join("report.json");
    let k = kitti.to_str().unwrap();
    let args = ["eval", "--kitti", k, "--frames", "000107", "--modes", "baseline,near"];
    let stdout = stdout_of(farsight(&args).args(["--reference", "near", "--json", json.to_str().unwrap()]));
    let r = json_file(&json);
    // Without the flag the reference would be baseline (no sahi ran).
    assert_eq!(r["reference"], "near");
    assert!(stdout.contains("| mode − near |"), "{stdout}");
    let e = |mode: &str| {
        r["modes"]
            .as_array()
            .unwrap()
            .iter()
            .find(|m| m["mode"] == mode)
            .unwrap_or_else(|| panic!("{mode}"))["eval"]["iou"]
            .clone()
    };
    let (base, near) = (e("baseline"), e("near"));
    let comparisons = r["comparisons"].as_array().unwrap();
    assert_eq!(comparisons.len(), 10);
    let ranges = ["0-30", "30-50", "50-100", "100+", "all"];
    for c in comparisons {
        assert_eq!(
            (c["mode"].as_str(), c["reference"].as_str()),
            (Some("baseline"), Some("near")),
            "{c}"
        );
        let i = ranges.iter().position(|x| c["range"] == *x).unwrap();
        let slice = |v: &Value| if i == 4 { v["all"].clone() } else { v["bins"][i].clone() };
        let field = if c["metric"] == "true_detections" { "tp" } else { "fp" };
        let want = slice(&base)[field].as_f64().unwrap() - slice(&near)[field].as_f64().unwrap();
        assert_eq!(c["diff"].as_f64(), Some(want), "{c}");
    }
    // A reference that does not run, or is no mode, is named.
    for (bad, needle) in [("sahi", "--reference: mode sahi is not among --modes"), ("nope", "--reference")] {
        let line = error_line(&farsight(&args).args(["--reference", bad]).output().unwrap());
        assert!(line.contains(needle), "{line}");
    }
}

// ---- client --timeout-ms, load --pid, runtime.provider ---------------------------------------

/// A small synthetic stereo pair and its KITTI calib file (no shared data).
fn synthetic_pair(name: &str) -> (PathBuf, PathBuf, PathBuf) {
    let d = tmpdir(name);
    let (l, r, c) = (d.join("left.png"), d.join("right.png"), d.join("calib.txt"));
    common::synthetic_png(&l, 320, 96, 8);
    common::synthetic_png(&r, 320, 96, 0);
    std::fs::write(
        &c,
        "P2: 360 0 160 0 0 360 48 0 0 0 1 0\nP3: 360 0 160 -192 0 360 48 0 0 0 1 0\nR0_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_to_cam: 0 -1 0 0 0 0 -1 0 1 0 0 0\n",
    )
    .unwrap();
    (l, r, c)
}

/// Cost: three small frames against an in-process server.
#[test]
fn client_timeout_ms_is_the_calls_deadline() {
    let server = common::TestServer::start(common::config());
    let (l, r, c) = synthetic_pair("client");
    let args = |timeout: &str| {
        let mut cmd = farsight(&["client", "--server", &server.url(), "--mode", "dynamic", "--timeout-ms", timeout]);
        cmd.args([
            "--left",
            l.to_str().unwrap(),
            "--right",
            r.to_str().unwrap(),
            "--calib",
            c.to_str().unwrap(),
        ]);
        cmd
    };
    // 1 ms: no frame is decoded, matched and detected that fast; the call ends at its deadline.
    let t = Instant::now();
    let line = error_line(&args("1").output().unwrap());
    assert!(line.contains("DeadlineExceeded") || line.contains("Timeout expired"), "{line}");
    eprintln!("--timeout-ms 1: {line} ({:.2} s)", t.elapsed().as_secs_f64());
    // A generous deadline, and none: answered, the same detections.
    let answers: Vec<Value> = ["60000", "0"]
        .iter()
        .map(|t| serde_json::from_str(&stdout_of(&mut args(t))).unwrap())
        .collect();
    for a in &answers {
        assert_eq!((a["frame"].as_str(), a["mode"].as_str()), (Some("left"), Some("dynamic")), "{a}");
    }
    assert_eq!(answers[0]["detections"], answers[1]["detections"]);
}

/// Cost: a spawned sidecar, one second of unary calls on a 64x32 frame, twice.
#[test]
fn load_pid_reports_that_processs_memory() {
    let db = common::temp_db();
    let mut cmd = Command::new(BIN);
    cmd.args(["serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--db"])
        .arg(&db)
        .env("RUST_LOG", "warn");
    let served = common::Served::start(cmd, db.with_extension("load-pid.log"));
    let pid = served.child.id();
    let kib = |field: &str| farsight::commands::load::proc_status_kib(pid, field).unwrap();
    let rss_before = kib("VmRSS");
    let load = |pid: Option<u32>, json: &Path| {
        let mut c = farsight(&["load", "--server", &served.url(), "--streams", "1", "--seconds", "1"]);
        c.args(["--rpc", "unary", "--synthetic", "64x32", "--json", json.to_str().unwrap()]);
        if let Some(p) = pid {
            c.args(["--pid", &p.to_string()]);
        }
        stdout_of(&mut c);
        json_file(json)
    };
    let dir = tmpdir("load-pid");
    let with = load(Some(pid), &dir.join("with.json"));
    let hwm_after = kib("VmHWM");
    let without = load(None, &dir.join("without.json"));
    drop(served);
    eprintln!("load --pid {pid}: {with}");
    let get = |k: &str| with[k].as_u64().unwrap_or_else(|| panic!("{k}: {with}"));
    // The figures are that process's: within what /proc says of it before and after.
    let (start, max, peak) = (
        get("server_rss_start_kib"),
        get("server_rss_max_sampled_kib"),
        get("server_peak_rss_kib"),
    );
    // VmRSS and VmHWM come from per-CPU counters folded in with a lag (up to 64 events a CPU):
    // a sample may pass a later VmHWM by a few pages (one page seen in CI), so 512 KiB of slack.
    let slack = 512;
    assert!(
        start > 0 && start <= hwm_after + slack && max <= peak && peak <= hwm_after + slack,
        "{with}"
    );
    assert!(max >= start.min(rss_before) / 2, "{with}");
    assert_eq!(with["server_rss_timeline_mib"].as_array().map(Vec::len), Some(10), "{with}");
    assert!(with["codes"]["OK"].as_u64().unwrap() > 0, "{with}");
    // Without --pid there is nothing to say about the server's memory.
    for k in ["server_rss_start_kib", "server_rss_max_sampled_kib", "server_peak_rss_kib"] {
        assert!(without[k].is_null(), "{k}: {without}");
    }
    assert_eq!(without["server_rss_timeline_mib"], serde_json::json!([]));
}

/// Cost: two start-ups that fail before any model runs.
#[test]
fn an_unknown_runtime_provider_is_named() {
    let (l, r, c) = synthetic_pair("provider");
    let env = ("FARSIGHT__RUNTIME__PROVIDER", "rocm");
    let out = farsight(&[
        "detect",
        "--left",
        l.to_str().unwrap(),
        "--right",
        r.to_str().unwrap(),
        "--calib",
        c.to_str().unwrap(),
    ])
    .env(env.0, env.1)
    .output()
    .unwrap();
    let line = error_line(&out);
    assert!(
        line.contains("runtime.provider") && line.contains("\"rocm\"") && line.contains("cpu, cuda, tensorrt"),
        "{line}"
    );
    let db = common::temp_db();
    let out = farsight(&[
        "serve",
        "--grpc-addr",
        "127.0.0.1:0",
        "--http-addr",
        "127.0.0.1:0",
        "--db",
        db.to_str().unwrap(),
    ])
    .env(env.0, env.1)
    .stdout(Stdio::null())
    .output()
    .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    let errors: Vec<&str> = err.lines().filter(|l| l.starts_with("error:")).collect();
    assert!(
        errors.len() == 1 && errors[0].contains("runtime.provider") && errors[0].contains("\"rocm\""),
        "{err}"
    );
}

// ---- readiness, drain, grace ------------------------------------------------------------------

fn free_port() -> String {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().to_string()
}

/// `farsight serve` on the given addresses; the ready line arrives on the returned channel.
fn spawn_serve(grpc: &str, http: &str, env: &[(&str, &str)], log: &Path) -> (std::process::Child, std::sync::mpsc::Receiver<String>) {
    let mut child = farsight(&["serve", "--grpc-addr", grpc, "--http-addr", http, "--db"])
        .arg(common::temp_db())
        .env("RUST_LOG", "info")
        .envs(env.iter().copied())
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    (child, rx)
}

async fn health(url: &str) -> Option<i32> {
    let ch = tonic::transport::Channel::from_shared(url.to_string()).ok()?.connect().await.ok()?;
    let mut h = tonic_health::pb::health_client::HealthClient::new(ch);
    let r = h
        .check(tonic_health::pb::HealthCheckRequest {
            service: "farsight.v1.Perception".into(),
        })
        .await
        .ok()?;
    Some(r.into_inner().status)
}

const SERVING: i32 = tonic_health::pb::health_check_response::ServingStatus::Serving as i32;
const NOT_SERVING: i32 = tonic_health::pb::health_check_response::ServingStatus::NotServing as i32;

/// A camera-sized synthetic frame in baseline (the large detector on the whole frame, about
/// 0.7 s in this debug build on the AMD EPYC under load), so that work stays in flight while the
/// test looks at the server.
fn heavy(camera: &str) -> pb::DetectRequest {
    farsight::commands::load::synthetic_request(1242, 375, camera, "baseline").unwrap()
}

fn inflight(http: std::net::SocketAddr) -> f64 {
    let (_, body) = common::http_get(http, "/metrics").unwrap_or_default();
    body.lines()
        .find_map(|l| l.strip_prefix("farsight_inflight_requests "))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(0.0)
}

/// Polls until `f` holds (bounded: a hang fails).
fn wait_until(what: &str, limit: Duration, mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < limit, "{what}: not within {limit:?}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn exit_within(child: &mut std::process::Child, limit: Duration) -> (std::process::ExitStatus, Instant) {
    let t = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return (s, Instant::now());
        }
        assert!(t.elapsed() < limit, "no exit within {limit:?} of SIGTERM");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn sigterm(child: &std::process::Child) {
    assert!(Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap()
        .success());
}

/// Before its models are loaded the sidecar listens but is not ready: `/readyz` 503, gRPC health
/// NOT_SERVING, `Detect` UNAVAILABLE; then 200 and SERVING. On SIGTERM with work in flight (four
/// frames, `server.shutdown_grace_s` 10 s) it is no longer ready, refuses new work, answers the
/// work in flight and exits 0 after the last answer.
/// Cost: one start-up (polled every 10 ms) and four baseline frames.
#[test]
fn not_ready_before_warm_up_and_while_draining() {
    let (grpc, http) = (free_port(), free_port());
    let http_addr: std::net::SocketAddr = http.parse().unwrap();
    let url = format!("http://{grpc}");
    let log = common::temp_db().with_extension("ready.log");
    let (mut child, ready) = spawn_serve(&grpc, &http, &[], &log);
    let rt = common::rt();
    let t0 = Instant::now();
    let (mut readyz, mut grpc_health, mut detect) = (Vec::new(), Vec::new(), None);
    let line = loop {
        if let Ok(l) = ready.try_recv() {
            break l;
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "not ready within 120 s");
        assert!(
            child.try_wait().unwrap().is_none(),
            "serve exited: {}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        if let Some((code, _)) = common::http_get(http_addr, "/readyz") {
            readyz.push(code);
        }
        if let Some(s) = rt.block_on(health(&url)) {
            grpc_health.push(s);
            if detect.is_none() {
                // Once, while not ready.
                detect = rt.block_on(async {
                    let mut c = PerceptionClient::connect(url.clone()).await.ok()?;
                    Some(c.detect(heavy("warm-up")).await.map(|_| ()))
                });
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    eprintln!(
        "{line} after {:.2} s; before it: /readyz {:?}, gRPC health {:?}, Detect {detect:?}",
        t0.elapsed().as_secs_f64(),
        readyz.iter().fold(std::collections::BTreeMap::new(), |mut m, c| {
            *m.entry(c).or_insert(0) += 1;
            m
        }),
        grpc_health.iter().fold(std::collections::BTreeMap::new(), |mut m, c| {
            *m.entry(c).or_insert(0) += 1;
            m
        })
    );
    // Listening before ready (the models load after the listeners bind), and never ready before
    // the ready line but for the moment between the flag and the line.
    assert!(
        readyz.first() == Some(&503) && grpc_health.first() == Some(&NOT_SERVING),
        "{readyz:?} {grpc_health:?}"
    );
    let status = detect.expect("a Detect before ready").unwrap_err();
    assert_eq!(status.code(), tonic::Code::Unavailable, "{status:?}");
    assert!(status.message().contains("models are still loading"), "{status:?}");
    assert_eq!(common::http_get(http_addr, "/readyz").map(|r| r.0), Some(200));
    assert_eq!(rt.block_on(health(&url)), Some(SERVING));

    // Drain: four frames in flight (one worker, a queue of four), then SIGTERM. The probes below
    // take a few requests' time; the four frames, about ten times that (measured here: probed
    // within 0.2-1.3 s, two frames answered 0.7-6.8 s after SIGTERM, beside builds).
    let calls: Vec<_> = (0..4)
        .map(|i| {
            let url = url.clone();
            rt.spawn(async move {
                let mut c = PerceptionClient::connect(url).await.unwrap();
                let r = c.detect(heavy(&format!("drain-{i}"))).await;
                (r.map(|r| r.into_inner().frame_id), Instant::now())
            })
        })
        .collect();
    wait_until("four requests in flight", Duration::from_secs(60), || inflight(http_addr) >= 4.0);
    sigterm(&child);
    let drain = Instant::now();
    wait_until("/readyz 503 after SIGTERM", Duration::from_secs(10), || {
        common::http_get(http_addr, "/readyz").is_some_and(|r| r.0 == 503)
    });
    assert_eq!(rt.block_on(health(&url)), Some(NOT_SERVING), "gRPC health while draining");
    let refused = rt.block_on(async {
        let mut c = PerceptionClient::connect(url.clone()).await.unwrap();
        c.detect(heavy("late")).await.unwrap_err()
    });
    assert_eq!(refused.code(), tonic::Code::Unavailable, "{refused:?}");
    assert!(refused.message().contains("shutting down"), "{refused:?}");
    let probed = Instant::now();
    let answers: Vec<_> = calls.into_iter().map(|c| rt.block_on(c).unwrap()).collect();
    let (status, exited) = exit_within(&mut child, Duration::from_secs(30));
    let log = std::fs::read_to_string(&log).unwrap_or_default();
    for (r, _) in &answers {
        assert!(r.is_ok(), "in-flight work lost in the drain: {r:?}\n{log}");
    }
    let last = answers.iter().map(|a| a.1).max().unwrap();
    assert!(
        probed < last,
        "the probes came after the work in flight was done: they saw no drain"
    );
    eprintln!(
        "drain: probed within {:.2} s; last answer {:.2} s, exit {:.2} s after SIGTERM",
        (probed - drain).as_secs_f64(),
        (last - drain).as_secs_f64(),
        (exited - drain).as_secs_f64()
    );
    assert!(status.success(), "exit {status}\n{log}");
    assert!(exited >= last, "the process exited before answering its work in flight");
    assert!(!log.contains("grace period over"), "{log}");
}

/// `server.shutdown_grace_s` bounds the drain: with 0.2 s and four baseline frames in flight
/// (seconds of work), the sidecar exits 0 long before the work could be done, and the calls it
/// did not answer fail rather than hang.
/// Cost: one start-up and part of a baseline frame.
#[test]
fn shutdown_grace_bounds_the_drain() {
    let (grpc, http) = (free_port(), free_port());
    let http_addr: std::net::SocketAddr = http.parse().unwrap();
    let url = format!("http://{grpc}");
    let log = common::temp_db().with_extension("grace.log");
    let (mut child, ready) = spawn_serve(&grpc, &http, &[("FARSIGHT__SERVER__SHUTDOWN_GRACE_S", "0.2")], &log);
    ready.recv_timeout(Duration::from_secs(120)).expect("ready line");
    let rt = common::rt();
    let calls: Vec<_> = (0..4)
        .map(|i| {
            let url = url.clone();
            rt.spawn(async move {
                let mut c = PerceptionClient::connect(url).await.unwrap();
                c.detect(heavy(&format!("grace-{i}"))).await.map(|_| ())
            })
        })
        .collect();
    wait_until("four requests in flight", Duration::from_secs(60), || inflight(http_addr) >= 4.0);
    sigterm(&child);
    let (status, _) = exit_within(&mut child, Duration::from_secs(30));
    let answers: Vec<_> = calls.into_iter().map(|c| rt.block_on(c).unwrap()).collect();
    let log = std::fs::read_to_string(&log).unwrap_or_default();
    eprintln!("grace 0.2 s: answers {answers:?}");
    assert!(status.success(), "exit {status}\n{log}");
    assert!(log.contains("grace period over"), "{log}");
    // Ordering, not a clock: the process was gone while work it had taken was unanswered.
    assert!(
        answers.iter().any(|a| a.is_err()),
        "every call answered: the grace did not bound the drain\n{log}"
    );
}
