//! Scene scores on real frames and derived variants, the adaptive decision over a long replayed
//! stream, and the learner's persistence: restart, SIGKILL, corrupt databases.

mod common;

use std::io::BufRead;
use std::process::{Command, Stdio};
use std::time::Duration;

use farsight::eval::kitti::KittiDir;
use farsight::frame::{Frame, FrameInput};
use farsight::learner::store::Store;
use farsight::learner::{CameraLearner, LearnerConfig, Observation, Phase};
use farsight::proto::v1 as pb;
use farsight::stages::decision::{self, DecisionParams};
use farsight::stages::scene::{self, variants, SceneScores};

/// Scene scores of a frame with the real near detector and depth.
fn scores_of(frame: &Frame, recent: &[bool]) -> (SceneScores, f64) {
    let p = common::pipeline();
    let near = p.near_detector().detect(frame.left()).unwrap();
    let dets: Vec<farsight::frame::Detection> = near
        .iter()
        .map(|b| farsight::frame::Detection {
            bbox: b.bbox,
            score: b.score,
            class_id: b.class_id,
            class_name: p.near_detector().class_name(b.class_id),
            distance_m: None,
            branch: farsight::frame::Branch::Near,
            track: None,
        })
        .collect();
    let depth = p.depth(frame).unwrap();
    let stereo = matches!(frame.input, FrameInput::Stereo { .. });
    let s = scene::characterise(frame.left(), &frame.calibration, &depth, stereo, &dets, recent).unwrap();
    let far = decision::far_share(&depth, 40.0, 100, 250);
    (s, far)
}

/// The same frame with its left image (and right, for stereo) transformed.
fn variant(frame: &Frame, f: impl Fn(&opencv::core::Mat) -> opencv::core::Mat) -> Frame {
    let input = match &frame.input {
        FrameInput::Stereo { left, right } => FrameInput::Stereo {
            left: f(left),
            right: f(right),
        },
        FrameInput::Rgbd { left, depth } => FrameInput::Rgbd {
            left: f(left),
            depth: farsight::frame::DepthMap {
                metres: depth.metres.clone(),
            },
        },
    };
    Frame {
        frame_id: frame.frame_id.clone(),
        camera_id: frame.camera_id.clone(),
        input,
        calibration: frame.calibration,
    }
}

#[test]
fn scene_scores_move_the_right_way_on_real_frames() {
    let Some(data) = common::require_shared("scene_scores_move_the_right_way_on_real_frames") else {
        return;
    };
    let dir = KittiDir::new(data.join("kitti/object"));
    for id in ["000107", "000008", "000001"] {
        let f = dir.frame(id, 4096).unwrap();
        let (base, _) = scores_of(&f, &[]);
        let (hazy, _) = scores_of(&variant(&f, |m| variants::haze(m, 0.6).unwrap()), &[]);
        let (dark, _) = scores_of(&variant(&f, |m| variants::darken(m, 0.15).unwrap()), &[]);
        let (mirrored, _) = scores_of(&variant(&f, |m| variants::mirror(m).unwrap()), &[]);
        eprintln!(
            "{id}: Sv {:.2} hazy {:.2} dark {:.2}; Sκ {:.2} mirrored {:.2}; Sρ {:.2}",
            base.visibility, hazy.visibility, dark.visibility, base.curvature, mirrored.curvature, base.density
        );
        assert!(hazy.visibility < base.visibility - 0.1, "{id}: haze {hazy:?} vs {base:?}");
        assert!(hazy.haze > base.haze, "{id}");
        assert!(dark.visibility < base.visibility - 0.1, "{id}: dark {dark:?} vs {base:?}");
        for s in [&base, &hazy, &dark, &mirrored] {
            for v in [s.curvature, s.density, s.visibility, s.stability] {
                assert!((0.0..=1.0).contains(&v), "{s:?}");
            }
        }
        // Mirroring swaps left and right lanes: the curvature score barely moves.
        assert!(
            (mirrored.curvature - base.curvature).abs() < 0.2,
            "{id}: {} vs {}",
            mirrored.curvature,
            base.curvature
        );
    }
    // More detections, higher density: 000010 (8 cars + a pedestrian) vs 000003 (one car).
    let (crowded, _) = scores_of(&dir.frame("000010", 4096).unwrap(), &[]);
    let (sparse, _) = scores_of(&dir.frame("000003", 4096).unwrap(), &[]);
    eprintln!("density 000010 {:.2} vs 000003 {:.2}", crowded.density, sparse.density);
    assert!(crowded.density > sparse.density, "{} vs {}", crowded.density, sparse.density);
    // A crop (the left half) is still scored within range.
    let f = dir.frame("000107", 4096).unwrap();
    let crop = |m: &opencv::core::Mat| farsight::frame::region::crop(m, opencv::core::Rect::new(0, 0, 620, 375)).unwrap();
    let (c, _) = scores_of(&variant(&f, crop), &[]);
    assert!((0.0..=1.0).contains(&c.curvature) && (0.0..=1.0).contains(&c.visibility));
}

#[test]
fn activation_ratio_settles_in_band_over_a_long_replayed_stream() {
    let Some(data) = common::require_shared("activation_ratio_settles_in_band_over_a_long_replayed_stream") else {
        return;
    };
    let dir = KittiDir::new(data.join("kitti/object"));
    // The real scores of every frame and three variants each: 68 distinct scenes.
    let mut scenes = Vec::new();
    for id in dir.frame_ids().unwrap() {
        let f = dir.frame(&id, 4096).unwrap();
        for v in 0..4 {
            let g = match v {
                0 => variant(&f, |m| m.clone()),
                1 => variant(&f, |m| variants::mirror(m).unwrap()),
                2 => variant(&f, |m| variants::darken(m, 0.5).unwrap()),
                _ => variant(&f, |m| variants::haze(m, 0.35).unwrap()),
            };
            scenes.push(scores_of(&g, &[]));
        }
    }
    let cfg = LearnerConfig::default();
    let mut learner = CameraLearner::new("replay", &cfg, 6);
    // Replayed as a stream: the 68 scenes in order, over and over (as a looping KITTI replay).
    let mut in_band_checks = 0;
    for i in 0..2000u64 {
        let (mut s, far) = scenes[i as usize % scenes.len()].clone();
        s.stability = scene::stability(&learner.recent_decisions(cfg.stability_window));
        let params: DecisionParams = learner.params(&cfg);
        let d = decision::decide(&s, far, &params);
        learner.observe(Observation::from_decision(&d, if d.sr_on { 300.0 } else { 0.0 }), &cfg, 6);
        if std::env::var("FARSIGHT_TRACE").is_ok() && i % 20 == 0 {
            eprintln!(
                "{i} {:?} θ {:.3} ratio {:.2} gates {:.2} {:.2} {:.2}",
                learner.phase,
                learner.threshold,
                learner.activation_ratio(),
                learner.curvature_threshold,
                learner.density_threshold,
                learner.visibility_threshold
            );
        }
        if i >= 800 && i % 20 == 0 && std::env::var("FARSIGHT_TRACE").is_err() {
            let r = learner.activation_ratio();
            assert!(
                (0.40..=0.60).contains(&r),
                "frame {i}: activation {r:.3} outside 40–60 % ({:?}, θ {:.3})",
                learner.phase,
                learner.threshold
            );
            in_band_checks += 1;
        }
    }
    assert_eq!(learner.phase, Phase::Optimize, "{learner:?}");
    assert!(in_band_checks >= 60);
    eprintln!(
        "final θ {:.3}, gates κ {:.2} ρ {:.2} v {:.2}, activation {:.2}",
        learner.threshold,
        learner.curvature_threshold,
        learner.density_threshold,
        learner.visibility_threshold,
        learner.activation_ratio()
    );
}

fn learner_cfg() -> farsight::config::Config {
    let mut cfg = common::config();
    cfg.server.workers = 1;
    cfg.learner.init_frames = 3;
    cfg.learner.update_every = 2;
    cfg.learner.persist_every_frames = 1;
    cfg
}

async fn state(url: String, camera: &str) -> pb::LearnerState {
    let mut c = pb::perception_client::PerceptionClient::connect(url).await.unwrap();
    c.get_learner_state(pb::LearnerStateRequest { camera_id: camera.into() })
        .await
        .unwrap()
        .into_inner()
}

#[test]
fn restart_mid_stream_is_invisible_and_decisions_are_reported() {
    let Some(data) = common::require_shared("restart_mid_stream_is_invisible_and_decisions_are_reported") else {
        return;
    };
    let kitti = data.join("kitti/object");
    let cfg = learner_cfg();
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let ids = ["000001", "000004", "000009", "000012", "000014", "000107", "000007"];
    let before = {
        let server = common::TestServer::start(cfg.clone());
        rt.block_on(async {
            let mut c = pb::perception_client::PerceptionClient::connect(server.url())
                .await
                .unwrap()
                .max_decoding_message_size(64 << 20);
            for id in ids {
                let r = c
                    .detect(common::kitti_request(&kitti, id, "restart-cam", ""))
                    .await
                    .unwrap()
                    .into_inner();
                // The default mode is adaptive: every response carries its decision record.
                assert_eq!(r.mode, "adaptive");
                let d = r.decision.expect("decision record");
                assert!(d.score > 0.0 && !d.reason.is_empty() && d.threshold > 0.0);
                assert_eq!(d.sr_on, !r.tiles.is_empty());
            }
            let unknown = c
                .get_learner_state(pb::LearnerStateRequest {
                    camera_id: "never-seen".into(),
                })
                .await
                .unwrap_err();
            assert_eq!(unknown.code(), tonic::Code::NotFound);
            state(server.url(), "restart-cam").await
        })
        // Dropping the server shuts it down gracefully (final flush).
    };
    assert_eq!(before.frames_seen, ids.len() as u64);
    assert_ne!(before.phase, "init");
    let server = common::TestServer::start(cfg.clone());
    let after = rt.block_on(state(server.url(), "restart-cam"));
    assert_eq!(before, after);
    // HTTP shows the same state.
    let body = {
        use std::io::{Read, Write};
        let mut s = std::net::TcpStream::connect(server.http).unwrap();
        write!(s, "GET /v1/learner/restart-cam HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        out
    };
    let json: serde_json::Value = serde_json::from_str(body.split_once("\r\n\r\n").unwrap().1).unwrap();
    assert_eq!(json["frames_seen"], after.frames_seen);
    assert_eq!(json["phase"], after.phase);
    // Reset puts it back into init, persistently.
    let reset = rt.block_on(async {
        let mut c = pb::perception_client::PerceptionClient::connect(server.url()).await.unwrap();
        c.reset_learner(pb::ResetLearnerRequest {
            camera_id: "restart-cam".into(),
        })
        .await
        .unwrap()
        .into_inner()
    });
    assert_eq!((reset.phase.as_str(), reset.frames_seen), ("init", 0));
    drop(server);
    let server = common::TestServer::start(cfg);
    assert_eq!(rt.block_on(state(server.url(), "restart-cam")).phase, "init");

    // `farsight detect --format json` carries the decision too.
    let out = Command::new(env!("CARGO_BIN_EXE_farsight"))
        .args([
            "detect",
            "--kitti",
            kitti.to_str().unwrap(),
            "--frame",
            "000009",
            "--mode",
            "adaptive",
        ])
        .output()
        .unwrap();
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for k in [
        "score",
        "curvature",
        "density",
        "visibility",
        "stability",
        "threshold",
        "far_share",
        "sr_on",
        "reason",
    ] {
        assert!(!v["decision"][k].is_null(), "decision.{k} missing: {}", v["decision"]);
    }
}

#[test]
fn sigkill_during_heavy_learning_never_loses_committed_state() {
    let db = common::temp_db();
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let mut last_reported = 0u64;
    for round in 0..20u64 {
        let mut child = Command::new(env!("CARGO_BIN_EXE_farsight"))
            .args(["soak-learner", "--db", db.to_str().unwrap()])
            .env("RUST_LOG", "off")
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mut lines = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
        // Let it commit a varying number of frames, then kill it mid-write.
        let wanted = 5 + (round * 37) % 60;
        let mut seen = 0;
        for line in lines.by_ref() {
            let line = line.unwrap();
            let n: u64 = line.split_whitespace().nth(2).unwrap().parse().unwrap();
            assert!(
                n > last_reported || last_reported == 0,
                "round {round}: frames went backwards: {n} after {last_reported}"
            );
            last_reported = n;
            seen += 1;
            if seen >= wanted {
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(round % 7));
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        let (integrity, states) = rt.block_on(async {
            let store = Store::open(&db, false).await.unwrap_or_else(|e| panic!("round {round}: {e}"));
            let r = (store.integrity_check().await.unwrap(), store.load_all().await.unwrap());
            store.close().await;
            r
        });
        assert_eq!(integrity, "ok", "round {round}");
        let s = states.iter().find(|s| s.camera_id == "soak").unwrap();
        // Everything reported as committed is there (a commit may land just after the last print).
        assert!(
            s.frames_seen >= last_reported,
            "round {round}: db {} < committed {last_reported}",
            s.frames_seen
        );
        assert!(s.window.len() <= LearnerConfig::default().window);
        last_reported = s.frames_seen;
    }
}

#[test]
fn corrupt_database_is_a_startup_error_unless_reset() {
    let db = common::temp_db();
    std::fs::write(&db, vec![0x42u8; 8192]).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_farsight"))
        .args([
            "serve",
            "--grpc-addr",
            "127.0.0.1:0",
            "--http-addr",
            "127.0.0.1:0",
            "--db",
            db.to_str().unwrap(),
        ])
        .env("RUST_LOG", "off")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains(db.to_str().unwrap()) && err.contains("--reset-learner"), "{err}");
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let store = Store::open(&db, true).await.unwrap();
        assert_eq!(store.integrity_check().await.unwrap(), "ok");
        assert!(store.load_all().await.unwrap().is_empty());
        store.close().await;
    });
    // The corrupt file was moved aside, not deleted.
    let aside = std::fs::read_dir(db.parent().unwrap())
        .unwrap()
        .filter_map(|e| e.ok())
        .any(|e| e.file_name().to_string_lossy().contains("corrupt"));
    assert!(aside);
}

/// `learner.history_max_rows` bounds a camera's history at every commit, across restarts of the
/// process; a bound lowered across a restart applies at open; `history_max_age_days` removes
/// rows by age. Real learner and SQLite through the `soak-learner` diagnostics command.
#[test]
fn history_retention_holds_across_restarts() {
    let db = common::temp_db();
    let soak = |frames: u64, env: &[(&str, &str)]| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_farsight"));
        cmd.args([
            "soak-learner",
            "--db",
            db.to_str().unwrap(),
            "--frames",
            &frames.to_string(),
            "--camera-id",
            "ret",
        ])
        .env("RUST_LOG", "off")
        .stdout(Stdio::null());
        for (k, v) in env {
            cmd.env(k, v);
        }
        assert!(cmd.status().unwrap().success());
    };
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let ids = || {
        rt.block_on(async {
            let store = Store::open(&db, false).await.unwrap();
            let s = store.history_ids("ret").await.unwrap();
            store.close().await;
            s
        })
    };
    let five = [("FARSIGHT__LEARNER__HISTORY_MAX_ROWS", "5")];
    let mut newest = 0;
    for run in 0..2 {
        // 250 frames: init, then an update row every 10 frames (learn) or 20 (optimize).
        soak(250, &five);
        let s = ids();
        assert_eq!(s.len(), 5, "run {run}: {s:?}");
        let last = *s.last().unwrap();
        assert!(
            last >= newest + 10,
            "run {run}: more than five rows written: {s:?} (after {newest})"
        );
        assert_eq!(s, ((last - 4)..=last).collect::<Vec<_>>(), "run {run}: the newest five, in order");
        newest = last;
    }
    // No bound: the history grows; a lower bound at the next start trims it at once.
    soak(100, &[("FARSIGHT__LEARNER__HISTORY_MAX_ROWS", "0")]);
    assert!(ids().len() > 5);
    soak(1, &[("FARSIGHT__LEARNER__HISTORY_MAX_ROWS", "3")]);
    assert_eq!(ids().len(), 3);
    // By age: every row written before this point is older than 0.2 s when the next run opens.
    let before = *ids().last().unwrap();
    std::thread::sleep(Duration::from_millis(400));
    soak(
        40,
        &[
            ("FARSIGHT__LEARNER__HISTORY_MAX_ROWS", "0"),
            ("FARSIGHT__LEARNER__HISTORY_MAX_AGE_DAYS", "0.0000023"),
        ],
    );
    let s = ids();
    assert!(
        s.iter().all(|&id| id > before),
        "rows older than the age bound remain: {s:?} (last old {before})"
    );
    // A bad age is a config error naming the key.
    let out = Command::new(env!("CARGO_BIN_EXE_farsight"))
        .args(["soak-learner", "--db", db.to_str().unwrap(), "--frames", "1"])
        .env("FARSIGHT__LEARNER__HISTORY_MAX_AGE_DAYS", "-1")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("learner.history_max_age_days"), "{err}");
}
