//! `farsight replay` / `farsight eval`: the same frames over a real sidecar's DetectStream and in
//! process give identical detections; the KITTI raw layout on a synthetic drive; the report files;
//! `replay --realtime` over the real odometry sequence.

mod common;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::Command;
use std::sync::OnceLock;

use farsight::eval::kitti::KittiSource;
use farsight::eval::matching::Protocol;
use farsight::eval::replay::{self, RunOptions};
use farsight::eval::report::{self, DatasetInfo, ModeRun};
use farsight::frame::FrameInput;
use farsight::pipeline::Mode;

fn server() -> &'static common::TestServer {
    static S: OnceLock<common::TestServer> = OnceLock::new();
    S.get_or_init(|| common::TestServer::start(common::config()))
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap()
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("farsight-replay-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Both paths over the same frames and modes; returns (replayed, in process).
fn both(source: &KittiSource, ids: &[String], modes: &[Mode], opts: &RunOptions) -> (Vec<ModeRun>, Vec<ModeRun>) {
    let url = server().url();
    let replayed = rt().block_on(async {
        let mut client = farsight::serve::client::perception(&url, &Default::default()).await.unwrap();
        let mut runs = Vec::new();
        for &mode in modes {
            let frames = replay::replay_mode(&mut client, source, ids, mode, opts, |_| {}).await.unwrap();
            runs.push(ModeRun::new(mode, frames));
        }
        runs
    });
    let local = modes
        .iter()
        .map(|&mode| {
            ModeRun::new(
                mode,
                replay::run_in_process(common::pipeline(), &common::config().learner, source, ids, mode, opts, |_| {}).unwrap(),
            )
        })
        .collect();
    (replayed, local)
}

#[test]
fn replay_and_eval_give_identical_detections() {
    let Some(data) = common::require_shared("replay_and_eval_give_identical_detections") else {
        return;
    };
    let dir = data.join("kitti/object");
    let source = KittiSource::open(&dir).unwrap();
    // One stereo frame and one RGB-D frame (depth projected from the Velodyne scan).
    let ids = vec!["000107".to_string(), "000000".to_string()];
    assert!(source.has_stereo("000107") && !source.has_stereo("000000"));
    let modes = [Mode::Baseline, Mode::Dynamic, Mode::Adaptive];
    let opts = RunOptions {
        camera_id: "replay-test".into(),
        ..Default::default()
    };
    let (replayed, local) = both(&source, &ids, &modes, &opts);
    for (r, l) in replayed.iter().zip(&local) {
        assert_eq!(r.frames.len(), ids.len());
        for (fr, fl) in r.frames.iter().zip(&l.frames) {
            assert_eq!(fr.frame_id, fl.frame_id);
            assert_eq!((fr.width, fr.height, fr.stereo), (fl.width, fl.height, fl.stereo));
            assert!(!fr.detections.is_empty(), "{} {}: no detections", r.mode, fr.frame_id);
            assert_eq!(fr.detections, fl.detections, "{} {}", r.mode, fr.frame_id);
            // The learner's side (phase, threshold, activation ratio) comes back through the
            // response's decision as the in-process learner has it.
            assert_eq!(fr.learner, fl.learner, "{} {}", r.mode, fr.frame_id);
            assert_eq!(fr.learner.is_some(), r.mode == Mode::Adaptive);
            // The far pass's yield too (DetectResponse.decision.far_yield).
            if r.mode == Mode::Adaptive {
                assert_eq!(fr.far_yield, fl.far_yield, "{} {}", r.mode, fr.frame_id);
                let (dr, dl) = (fr.decision.as_ref().unwrap(), fl.decision.as_ref().unwrap());
                assert_eq!((dr.expected_yield, dr.features), (dl.expected_yield, dl.features));
            }
            assert_eq!(
                fr.tiles.iter().map(|t| (t.x, t.y, t.width, t.height, t.scale)).collect::<Vec<_>>(),
                fl.tiles.iter().map(|t| (t.x, t.y, t.width, t.height, t.scale)).collect::<Vec<_>>(),
                "{} {}",
                r.mode,
                fr.frame_id
            );
        }
    }
    // SR ran where it should: none for baseline, dynamic tiles on 000107's far field.
    assert!(replayed[0].frames.iter().all(|f| f.tiles.is_empty()));
    assert!(!replayed[1].frames[0].tiles.is_empty());

    // And so the reports agree on every figure but the timings.
    let mut labels = BTreeMap::new();
    for id in &ids {
        labels.insert(id.clone(), source.labels(id).unwrap().unwrap());
    }
    let info = DatasetInfo {
        path: dir.display().to_string(),
        layout: "object".into(),
        frames: 2,
        labelled_frames: 2,
        stereo_frames: 1,
        resample: 1.0,
    };
    let a = report::build("replay", info.clone(), &replayed, &labels, Protocol::Kitti, 0.5, None);
    let b = report::build("eval", info, &local, &labels, Protocol::Kitti, 0.5, None);
    for (ma, mb) in a.modes.iter().zip(&b.modes) {
        let (ea, eb) = (ma.eval.as_ref().unwrap(), mb.eval.as_ref().unwrap());
        assert_eq!(ea.iou, eb.iou);
        assert_eq!(ea.kitti_iou, eb.kitti_iou);
        assert_eq!(
            (ma.sr_activation_ratio, ma.sr_pixel_share),
            (mb.sr_activation_ratio, mb.sr_pixel_share)
        );
        eprintln!(
            "{}: true by bin {:?}, FP {}, AP40 {:?}; {:.0} ms/frame over gRPC",
            ma.mode,
            ea.iou.bins.iter().map(|s| s.tp).collect::<Vec<_>>(),
            ea.iou.all.fp,
            ea.iou.all.ap40,
            ma.latency_ms.iter().find(|l| l.stage == "client").unwrap().mean
        );
    }
    // Beyond 30 m the dynamic mode finds at least what the baseline finds on these frames (000107's
    // two far cars; the default large detector, fed natively, finds them too).
    let far = |m: &report::ModeReport| m.eval.as_ref().unwrap().iou.bins[1..].iter().map(|s| s.tp).sum::<usize>();
    assert!(far(&a.modes[1]) >= far(&a.modes[0]) && far(&a.modes[1]) >= 2);
}

#[test]
fn replay_cli_writes_the_report_for_every_mode() {
    let Some(data) = common::require_shared("replay_cli_writes_the_report_for_every_mode") else {
        return;
    };
    let dir = data.join("kitti/object");
    let out = tmpdir("cli");
    let status = Command::new(env!("CARGO_BIN_EXE_farsight"))
        .args(["replay", "--server", &server().url(), "--kitti", dir.to_str().unwrap()])
        .args([
            "--frames",
            "000107,000001",
            "--modes",
            "baseline,dynamic",
            "--overlays",
            "1",
            "--out",
        ])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    for f in [
        "report.json",
        "report.md",
        "gt_coco.json",
        "results_baseline.json",
        "results_dynamic.json",
        "tp_by_range.png",
        "latency_stages.png",
        "detections_per_frame.png",
        "overlay_dynamic_000107.png",
    ] {
        assert!(out.join(f).is_file(), "{f} missing in {}", out.display());
    }
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["dataset"]["frames"], 2);
    assert_eq!(report["protocol"], "kitti");
    let modes = report["modes"].as_array().unwrap();
    assert_eq!(
        modes.iter().map(|m| m["mode"].as_str().unwrap()).collect::<Vec<_>>(),
        ["baseline", "dynamic"]
    );
    for m in modes {
        let e = &m["eval"]["iou"];
        assert_eq!(e["bins"].as_array().unwrap().len(), 4);
        assert_eq!(e["difficulty"].as_array().unwrap().len(), 3);
        assert!(e["all"]["gt"].as_u64().unwrap() > 0);
        let stages: Vec<&str> = m["latency_ms"]
            .as_array()
            .unwrap()
            .iter()
            .map(|l| l["stage"].as_str().unwrap())
            .collect();
        assert_eq!(stages, ["stereo", "tiling", "sr", "near", "far", "fusion", "total", "client"]);
    }
    assert_eq!(modes[0]["sr_activation_ratio"], 0.0);
    assert!(modes[1]["sr_pixel_share"].as_f64().unwrap() > 0.0);
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("| *ground truth* |") && md.contains("## By KITTI difficulty"), "{md}");
    // COCO: results reference the ground truth's image ids.
    let gt: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("gt_coco.json")).unwrap()).unwrap();
    let ids: Vec<u64> = gt["images"].as_array().unwrap().iter().map(|i| i["id"].as_u64().unwrap()).collect();
    let res: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("results_dynamic.json")).unwrap()).unwrap();
    assert!(res
        .as_array()
        .unwrap()
        .iter()
        .all(|r| ids.contains(&r["image_id"].as_u64().unwrap())));
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn reference_protocol_reproduces_the_models_md_counts() {
    let Some(data) = common::require_shared("reference_protocol_reproduces_the_models_md_counts") else {
        return;
    };
    let source = KittiSource::open(&data.join("kitti/object")).unwrap();
    let ids = source.frame_ids().unwrap();
    assert_eq!(ids.len(), 17);
    let mut labels = BTreeMap::new();
    for id in &ids {
        labels.insert(id.clone(), source.labels(id).unwrap().unwrap());
    }
    let runs = [ModeRun {
        mode: Mode::Baseline,
        streamed: None,
        frames: replay::run_in_process(
            common::pipeline(),
            &common::config().learner,
            &source,
            &ids,
            Mode::Baseline,
            &RunOptions::default(),
            |_| {},
        )
        .unwrap(),
    }];
    let info = DatasetInfo {
        path: String::new(),
        layout: "object".into(),
        frames: 17,
        labelled_frames: 17,
        stereo_frames: 1,
        resample: 1.0,
    };
    let eval = |p: Protocol| {
        report::build("eval", info.clone(), &runs, &labels, p, 0.5, None).modes[0]
            .eval
            .clone()
            .unwrap()
            .iou
    };
    let (reference, kitti) = (eval(Protocol::Reference), eval(Protocol::Kitti));
    let col = |e: &farsight::eval::matching::EvalSummary, f: fn(&farsight::eval::matching::SliceStats) -> usize| {
        e.bins.iter().map(f).collect::<Vec<_>>()
    };
    // MODELS.md: ground truth 36 / 14 / 9 / 0 over the 17 frames (a fact of the labels).
    assert_eq!(col(&reference, |s| s.gt), [36, 14, 9, 0]);
    // What baseline finds, against MODELS.md's figure for its detector measured independently
    // (Python, onnxruntime): NanoDet at 384x1248 (what native feeding gives a 1242x375 frame),
    // score 0.3, counted by this protocol: 33 / 11 / 9 / 0. Margin: 3 a bin, MODELS.md's own spread
    // for one model when its feeding or threshold changes a little (NanoDet at score 0.4: 31 / 10
    // / 8; CenterNet at 384x1248: 28–31 / 9–10 / 8); baseline also fuses, which may drop a box.
    let (tp, gt) = (col(&reference, |s| s.tp), col(&reference, |s| s.gt));
    let independent = [33, 11, 9, 0];
    for (bin, ((&t, &g), &w)) in tp.iter().zip(&gt).zip(&independent).enumerate() {
        assert!(
            t <= g && t + 3 >= w && t <= w + 3,
            "bin {bin}: {t} true detections; MODELS.md's independent count is {w} (± 3), ground truth {g}: {tp:?}"
        );
    }
    // The default protocol drops Misc from the ground truth and ignores detections on DontCare.
    let (gk, gr) = (col(&kitti, |s| s.gt), col(&reference, |s| s.gt));
    assert!(
        gk.iter().zip(&gr).all(|(k, r)| k <= r) && gk.iter().sum::<usize>() < gr.iter().sum::<usize>(),
        "{gk:?}"
    );
    assert!(kitti.all.fp < reference.all.fp, "{} vs {}", kitti.all.fp, reference.all.fp);
    assert_eq!(
        kitti.all.fp + kitti.all.ignored,
        reference.all.fp + col(&reference, |s| s.tp).iter().sum::<usize>() - kitti.all.tp
    );
    eprintln!(
        "baseline, 17 frames: reference gt {gr:?} tp {:?} fp {}; kitti gt {gk:?} tp {:?} fp {} ignored {}",
        col(&reference, |s| s.tp),
        reference.all.fp,
        col(&kitti, |s| s.tp),
        kitti.all.fp,
        kitti.all.ignored
    );
}

/// A raw drive as the KITTI archives unpack: `<date>/calib_*.txt` and `<date>/<drive>/image_0x/data`.
/// Frame …0 has both views; frame …1 only the left view and a Velodyne scan of one point 30 m ahead.
fn synthetic_raw_drive() -> PathBuf {
    let date = tmpdir("raw").join("2011_09_26");
    let drive = date.join("2011_09_26_drive_0001_sync");
    for d in ["image_02/data", "image_03/data", "velodyne_points/data"] {
        std::fs::create_dir_all(drive.join(d)).unwrap();
    }
    std::fs::write(
        date.join("calib_cam_to_cam.txt"),
        "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n\
         R_rect_00: 1 0 0 0 1 0 0 0 1\n\
         P_rect_00: 360 0 320 0 0 360 96 0 0 0 1 0\n\
         P_rect_02: 360 0 320 0 0 360 96 0 0 0 1 0\n\
         P_rect_03: 360 0 320 -192 0 360 96 0 0 0 1 0\n",
    )
    .unwrap();
    std::fs::write(
        date.join("calib_velo_to_cam.txt"),
        "calib_time: 15-Mar-2012 11:37:16\nR: 0 -1 0 0 0 -1 1 0 0\nT: 0 0 0\ndelta_f: 0 0\ndelta_c: 0 0\n",
    )
    .unwrap();
    common::synthetic_png(&drive.join("image_02/data/0000000000.png"), 640, 192, 0);
    common::synthetic_png(&drive.join("image_03/data/0000000000.png"), 640, 192, 8);
    common::synthetic_png(&drive.join("image_02/data/0000000001.png"), 640, 192, 3);
    let point: Vec<u8> = [30.0f32, 0.0, 0.0, 0.5].iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(drive.join("velodyne_points/data/0000000001.bin"), point).unwrap();
    drive
}

#[test]
fn raw_layout_reads_stereo_and_velodyne_frames_without_labels() {
    let drive = synthetic_raw_drive();
    let source = KittiSource::open(&drive).unwrap();
    assert_eq!(source.layout(), "raw");
    let ids = source.frame_ids().unwrap();
    assert_eq!(ids, ["0000000000", "0000000001"]);
    assert!(source.labels(&ids[0]).unwrap().is_none());
    let c = source.frame_calibration(&ids[0]).unwrap();
    assert_eq!((c.fx, c.cx, c.cy), (360.0, 320.0, 96.0));
    assert!((c.baseline_m - 192.0 / 360.0).abs() < 1e-12);

    let stereo = source.frame(&ids[0], 4096).unwrap();
    assert!(matches!(stereo.input, FrameInput::Stereo { .. }));
    let rgbd = source.frame(&ids[1], 4096).unwrap();
    let FrameInput::Rgbd { depth, .. } = &rgbd.input else {
        panic!("frame 1 should be RGB-D")
    };
    // The lidar point 30 m straight ahead lands on the principal point, 30 m deep.
    assert_eq!(depth.at(320, 96), Some(30.0));
    assert!((depth.valid_share() - 1.0 / (640.0 * 192.0)).abs() < 1e-9);

    // Through the sidecar and in process alike: records for both frames, no ground truth.
    let opts = RunOptions::default();
    let (replayed, local) = both(&source, &ids, &[Mode::Baseline], &opts);
    assert_eq!(replayed[0].frames.len(), 2);
    assert_eq!(replayed[0].frames[0].detections, local[0].frames[0].detections);
    assert_eq!(replayed[0].frames[1].detections, local[0].frames[1].detections);
    assert_eq!((replayed[0].frames[0].stereo, replayed[0].frames[1].stereo), (true, false));

    // `farsight eval` on it: detection counts and latency only.
    let out = drive.join("report");
    let status = Command::new(env!("CARGO_BIN_EXE_farsight"))
        .args(["eval", "--kitti", drive.to_str().unwrap(), "--modes", "baseline,near", "--out"])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["dataset"]["layout"], "raw");
    assert_eq!(report["dataset"]["labelled_frames"], 0);
    assert_eq!(report["dataset"]["stereo_frames"], 1);
    assert!(report["modes"][0]["eval"].is_null());
    assert!(out.join("results_near.json").is_file() && out.join("latency_stages.png").is_file());
    assert!(!out.join("gt_coco.json").exists() && !out.join("tp_by_range.png").exists());
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("| mode | detections/frame |") && !md.contains("ground truth"), "{md}");
    let _ = std::fs::remove_dir_all(drive.parent().unwrap().parent().unwrap());
}

#[test]
fn replay_realtime_paces_the_odometry_sequence_and_writes_its_timeline() {
    let Some(data) = common::require_shared("replay_realtime_paces_the_odometry_sequence_and_writes_its_timeline") else {
        return;
    };
    let seq = data.join("kitti/odometry/sequences/00");
    let times: Vec<f64> = std::fs::read_to_string(seq.join("times.txt"))
        .unwrap()
        .lines()
        .map(|l| l.trim().parse().unwrap())
        .collect();
    let out = tmpdir("realtime");
    let frames = "000000,000001,000002";
    let run_with = |kitti: &std::path::Path, out: &std::path::Path, more: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_farsight"))
            .args(["replay", "--server", &server().url(), "--realtime", "--modes", "adaptive"])
            .args(["--frames", frames, "--camera-id", "realtime-test", "--kitti"])
            .arg(kitti)
            .arg("--out")
            .arg(out)
            .args(more)
            .output()
            .unwrap()
    };
    // The object layout has no time stamps: a clear error before any frame is sent.
    let bad = run_with(&data.join("kitti/object"), &out.join("bad"), &[]);
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(
        !bad.status.success() && stderr.contains("error: --realtime:") && stderr.contains("times.txt"),
        "{stderr}"
    );
    // A stream is judged whole: no shards of it.
    let bad = run_with(&seq, &out.join("bad"), &["--shard", "1/2"]);
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && stderr.contains("--realtime with --shard"), "{stderr}");

    let o = run_with(&seq, &out, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["dataset"]["layout"], "odometry");
    assert_eq!(report["dataset"]["labelled_frames"], 0);
    assert!(report["comparisons"].as_array().unwrap().is_empty() && report["reference"].is_null());
    let modes = report["modes"].as_array().unwrap();
    assert_eq!(modes.len(), 1);
    let num = |v: &serde_json::Value| v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"));
    for m in modes {
        let mode = m["mode"].as_str().unwrap();
        assert!(m["eval"].is_null());
        let tl = m["timeline"].as_array().unwrap();
        assert_eq!(tl.len(), 3, "{mode}");
        let rt = &m["realtime"];
        assert_eq!(rt["frames"], 3);
        let interval = num(&rt["interval_ms"]);
        assert!((interval - 103.6).abs() < 0.5, "{mode}: interval {interval}");
        let late: Vec<&str> = rt["late"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
        assert_eq!(rt["late_frames"].as_u64().unwrap() as usize, late.len());
        assert!((num(&rt["late_share"]) - late.len() as f64 / 3.0).abs() < 1e-12, "{rt}");
        // Each frame as the client saw it: due (sent) at its time stamp, judged by the latest
        // answer that had come by then; late when its own came after the next frame was due.
        let per = rt["per_frame"].as_array().unwrap();
        assert_eq!(per.len(), 3);
        for (k, f) in per.iter().enumerate() {
            let frame = f["frame"].as_str().unwrap();
            let (due, answered) = (num(&f["due_ms"]), num(&f["answered_ms"]));
            assert!((due - (times[k] - times[0]) * 1000.0).abs() < 1e-6, "{mode} {frame}: due {due}");
            assert!(answered > due && (num(&f["latency_ms"]) - (answered - due)).abs() < 1e-6, "{f}");
            let next_due = per.get(k + 1).map_or(due + interval, |n| num(&n["due_ms"]));
            assert_eq!(late.contains(&frame), !f["skipped"].is_null() || answered > next_due, "{mode} {f}");
            let before: Option<usize> = (0..k)
                .rev()
                .find(|&j| per[j]["skipped"].is_null() && num(&per[j]["answered_ms"]) <= due);
            assert_eq!(f["answer_of"].as_str(), before.map(|j| per[j]["frame"].as_str().unwrap()), "{f}");
            assert_eq!(f["lag_frames"].as_u64(), before.map(|j| (k - j) as u64), "{f}");
            let (offline, contained) = (f["offline_detections"].as_u64().unwrap(), f["contained"].as_u64().unwrap());
            assert!(contained <= offline, "{f}");
            if k == 0 {
                assert_eq!(contained, 0, "nothing was answered when the first frame was due");
            }
        }
        let lat = &rt["latency_ms"];
        let (p50, p95, max) = (num(&lat["p50"]), num(&lat["p95"]), num(&lat["max"]));
        assert!(0.0 < p50 && p50 <= p95 && p95 <= max, "{lat}");
        let stages: Vec<&str> = rt["stages_ms"]
            .as_array()
            .unwrap()
            .iter()
            .map(|l| l["stage"].as_str().unwrap())
            .collect();
        assert_eq!(stages, ["stereo", "tiling", "sr", "near", "far", "fusion", "total"]);
        let total = &rt["stages_ms"][6];
        assert!(num(&total["p50"]) > 0.0 && num(&total["p50"]) <= max, "{total}");
        // Agreement with the offline run of the same frames (no labels here).
        let a = &rt["agreement"];
        let share = num(&a["share"]);
        assert!((0.0..=1.0).contains(&share), "{a}");
        let (n, c) = (a["offline_detections"].as_u64().unwrap(), a["contained"].as_u64().unwrap());
        assert!(n > 0 && (share - c as f64 / n as f64).abs() < 1e-12, "{a}");
        assert!((0.0..=1.0).contains(&num(&a["one_frame_late_share"])), "{a}");
        assert!(rt["recall"].as_array().unwrap().is_empty());
        for (k, t) in tl.iter().enumerate() {
            assert_eq!(t["t_s"].as_f64().unwrap(), times[k], "{mode} {k}");
            let latency = t["latency_ms"].as_f64().unwrap();
            assert!(latency > 0.0, "{mode} {k}: {latency}");
            assert_eq!(t["sr_on"].as_bool().unwrap(), t["tiles"].as_u64().unwrap() > 0);
            // A frame skipped on a loaded machine (real time: newest wins) has no decision.
            if !t["skipped"].is_null() {
                continue;
            }
            // The stream keeps tracks over the sequence: each processed frame counts its tracked objects.
            assert!(t["tracks"].is_u64(), "{mode} {k}: {t}");
            // The learner's side, from each response's decision.
            assert_eq!(t["phase"], "init", "{mode} {k}: {t}");
            assert_eq!(t["threshold"].as_f64().unwrap(), 0.0);
            let a = t["activation_ratio"].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&a), "{a}");
        }
        assert!(
            tl.iter().any(|t| t["tracks"].as_u64().is_some_and(|n| n > 0)),
            "{mode}: no tracked object"
        );
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains("## Real time")
            && md.contains("| agreement |")
            && md.contains("stage times")
            && !md.contains("Recall")
            && !md.contains("ground truth"),
        "{md}"
    );
    assert!(out.join("timeline.png").is_file() && !out.join("pr_curves.png").exists());
    eprintln!("{}", md.split("## Real time").nth(1).unwrap_or(""));
    let _ = std::fs::remove_dir_all(&out);
}
