//! Scene scores on real frames and derived variants, the learned gate over a long replayed
//! stream of real frames, and the learner's persistence: restart, SIGKILL, corrupt databases.

mod common;

use std::io::BufRead;
use std::process::{Command, Stdio};
use std::time::Duration;

use farsight::eval::gate;
use farsight::eval::kitti::{KittiDir, KittiSource};
use farsight::eval::matching::{MatchConfig, Protocol};
use farsight::frame::{Frame, FrameInput};
use farsight::learner::store::Store;
use farsight::learner::{CameraLearner, LearnerConfig, Phase, Policy};
use farsight::proto::v1 as pb;
use farsight::stages::decision;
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

/// The learned gate over a long stream of real frames, as `examples/gate_long_run` runs it: the
/// shared KITTI frames looped ×10 through one camera's learner, the first loop through the
/// pipeline (mode adaptive), the later ones replayed from what it recorded (`eval::gate::Loops`).
/// The activation is an outcome, not a target: what is checked is the phases, the exploration,
/// what the learner learned from, and that optimize holds the far pass's yield.
#[test]
fn the_gate_learns_from_outcomes_over_a_long_replayed_stream() {
    let Some(data) = common::require_shared("the_gate_learns_from_outcomes_over_a_long_replayed_stream") else {
        return;
    };
    let source = KittiSource::open(&data.join("kitti/object")).unwrap();
    let ids = source.frame_ids().unwrap();
    let cfg = LearnerConfig::default();
    let loops = 10;
    let run = gate::run(
        common::pipeline(),
        &cfg,
        &source,
        &ids,
        gate::Loops { loops, real_loops: 1 },
        &MatchConfig::new(Protocol::Reference, 0.5),
        |_| {},
    )
    .unwrap();
    eprintln!("{}", gate::table(&run));
    assert_eq!(run.frames.len(), ids.len() * loops);
    // The replay is faithful: on every real frame whose far pass ran, adaptive answered exactly
    // dynamic's detections (the far pass is the same computation).
    assert_eq!(run.mismatches, 0, "adaptive with the far pass on differs from dynamic");
    // init, learn, optimize, in that order; init runs the far pass on every frame with far crops.
    let phases: Vec<&str> = run.phases.iter().map(|p| p.phase.as_str()).collect();
    assert_eq!(phases, ["init", "learn", "optimize"], "{}", gate::table(&run));
    let init = &run.frames[..cfg.init_frames as usize];
    assert!(init.iter().all(|f| f.phase == "init"));
    for f in init {
        let crops = f.features.map_or(0.0, |x| x.crops);
        assert_eq!(f.sr_on, crops > 0.0, "init, frame {}: {f:?}", f.frame_id);
    }
    let l = run.learner.as_ref().unwrap();
    assert_eq!((l.phase, l.frames_seen), (Phase::Optimize, run.frames.len() as u64));
    // It learned from every far pass (unrelated frames: no confirmation to wait for, but for the
    // last `confirm_frames` should the camera count as a sequence), and its cost is the far
    // path's measured time.
    let passes = run.total.far_passes as u64;
    assert!(
        l.labels <= passes && l.labels + cfg.confirm_frames >= passes,
        "{} labels for {passes} far passes",
        l.labels
    );
    assert!(l.weights.iter().any(|w| *w != 0.0) && l.cost_ms > 0.0, "{l:?}");
    let ran_ms: Vec<f64> = run.frames.iter().filter(|f| f.sr_on).map(|f| f.far_ms).collect();
    let (lo, hi) = ran_ms.iter().fold((f64::MAX, 0.0f64), |(a, b), &m| (a.min(m), b.max(m)));
    assert!(
        (lo..=hi).contains(&l.cost_ms),
        "cost {} outside the measured {lo}..{hi} ms",
        l.cost_ms
    );
    // Exploration: of the frames under the bar, exactly every explore_every-th ran.
    let under = run.frames.iter().filter(|f| f.under_bar).count();
    let explored = run.frames.iter().filter(|f| f.explore).count();
    assert!(run.frames.iter().all(|f| !f.explore || (f.under_bar && f.sr_on)));
    assert_eq!(
        explored,
        under / cfg.explore_every as usize,
        "{explored} explored of {under} under the bar"
    );
    // optimize holds the yield: it estimates the captured share from the window and holds it at
    // capture_target (0.9); of dynamic's far-pass yield on the same frames it keeps at least
    // capture_target − 0.1 (the estimate's noise on a 200-frame window), and as much of
    // dynamic's far true detections.
    let opt = &run.phases[2];
    let floor = cfg.capture_target - 0.1;
    assert!(
        opt.kept_yield_share() >= floor && opt.kept_far_td_share() >= floor,
        "optimize kept {}/{} of dynamic's yield, {}/{} of its far true detections",
        opt.kept_yield,
        opt.dynamic_yield,
        opt.kept_far_td,
        opt.dynamic_far_td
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
    c.get_learner_state(pb::LearnerStateRequest {
        camera_id: camera.into(),
        policy: String::new(),
    })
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
                assert!(d.score > 0.0 && !d.reason.is_empty() && d.threshold >= 0.0 && d.expected_yield > 0.0);
                assert_eq!(d.features.len(), farsight::stages::decision::N_FEATURES - 1, "{:?}", d.features);
                // A far pass reports its yield; a skipped one -1.
                assert_eq!(d.far_yield >= 0, d.sr_on, "{d:?}");
                assert_eq!(d.sr_on, !r.tiles.is_empty());
            }
            let unknown = c
                .get_learner_state(pb::LearnerStateRequest {
                    camera_id: "never-seen".into(),
                    policy: String::new(),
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
    // By age, with a one-day bound: of the three rows, two are made two days old and one half a
    // day old (their `at`, written by SQLite as the store writes it); the next run must remove
    // exactly the two and keep the other beside the rows it writes itself.
    let old = ids();
    assert_eq!(old.len(), 3, "{old:?}");
    rt.block_on(async {
        use sqlx::Connection;
        let mut c = sqlx::SqliteConnection::connect(&format!("sqlite://{}", db.display()))
            .await
            .unwrap();
        for (id, age) in [(old[0], "-2 days"), (old[1], "-2 days"), (old[2], "-12 hours")] {
            let done = sqlx::query("UPDATE learner_history SET at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now', ?1) WHERE id = ?2")
                .bind(age)
                .bind(id)
                .execute(&mut c)
                .await
                .unwrap();
            assert_eq!(done.rows_affected(), 1);
        }
        c.close().await.unwrap();
    });
    soak(
        40,
        &[
            ("FARSIGHT__LEARNER__HISTORY_MAX_ROWS", "0"),
            ("FARSIGHT__LEARNER__HISTORY_MAX_AGE_DAYS", "1"),
        ],
    );
    let s = ids();
    assert_eq!(
        s.first(),
        Some(&old[2]),
        "the half-day-old row must stay, the two-day-old ones go: {s:?} (old {old:?})"
    );
    assert!(
        s.len() >= 2 && s[1..].iter().all(|&id| id > old[2]),
        "after the half-day-old row, only the run's own rows: {s:?} (old {old:?})"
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

/// A database of the activation-ratio learner (the migrations before the yield gate, a camera
/// in optimize with its θ and gates) opens under this build: the camera starts over in init, its
/// history says so with the old values, and nothing else of the file is lost.
#[test]
fn a_v1_database_migrates_to_the_yield_gate() {
    use sqlx::Connection;
    let db = common::temp_db();
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        // The migrations as they were before the yield gate, run by sqlx as any database got them.
        let old = db.with_extension("v1-migrations");
        std::fs::create_dir_all(&old).unwrap();
        let mut names: Vec<_> = std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/migrations"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        names.sort();
        // Those dated before the yield gate's migration (20261220000001).
        let before_yield_gate = |p: &std::path::PathBuf| p.file_name().is_some_and(|n| n.to_string_lossy().as_ref() < "20261220000001");
        for p in names.iter().filter(|p| before_yield_gate(p)) {
            std::fs::copy(p, old.join(p.file_name().unwrap())).unwrap();
        }
        let mut c = sqlx::SqliteConnection::connect(&format!("sqlite://{}?mode=rwc", db.display()))
            .await
            .unwrap();
        sqlx::migrate::Migrator::new(old.as_path()).await.unwrap().run(&mut c).await.unwrap();
        sqlx::query(
            "INSERT INTO learner_state VALUES ('front', 'optimize', 0.4123, 0.31, 0.29, 0.22, 40.0, 5, 5120, 84, 3,
             '[{\"score\":0.52,\"straightness\":0.9,\"openness\":0.8,\"visibility\":0.7,\"far_share\":0.21,\"sr_on\":true,\"sr_path_ms\":310.5}]',
             0.5, '2026-12-01T00:00:00Z')",
        )
        .execute(&mut c)
        .await
        .unwrap();
        sqlx::query(
            "INSERT INTO learner_history (camera_id, seq, at, phase, threshold, curvature_threshold, density_threshold, visibility_threshold, far_distance_m, max_tiles, frames_seen, activation_ratio, reason)
             VALUES ('front', 1, '2026-12-01T00:00:00Z', 'optimize', 0.4123, 0.31, 0.29, 0.22, 40.0, 5, 5120, 0.5, 'v1 update')",
        )
        .execute(&mut c)
        .await
        .unwrap();
        c.close().await.unwrap();

        let store = Store::open(&db, false).await.unwrap();
        let states = store.load_all().await.unwrap();
        assert_eq!(states.len(), 1);
        let s = &states[0];
        assert_eq!((s.camera_id.as_str(), s.phase, s.frames_seen, s.window.len(), s.max_tiles), ("front", Phase::Init, 0, 0, 5));
        assert!(s.weights.iter().all(|w| *w == 0.0));
        assert_eq!(store.history_len("front").await.unwrap(), 2);
        let mut c = sqlx::SqliteConnection::connect(&format!("sqlite://{}", db.display())).await.unwrap();
        let reasons: Vec<String> = sqlx::query_scalar("SELECT reason FROM learner_history WHERE camera_id = 'front' ORDER BY seq")
            .fetch_all(&mut c)
            .await
            .unwrap();
        assert_eq!(reasons[0], "v1 update");
        assert!(
            reasons[1].contains("migrated to the yield gate")
                && reasons[1].contains("threshold 0.4123")
                && reasons[1].contains("0.310/0.290/0.220")
                && reasons[1].contains("optimize, 5120 frames"),
            "{reasons:?}"
        );
        c.close().await.unwrap();
        // The migrated camera learns and is written as any other.
        let cfg = LearnerConfig::default();
        let learners = farsight::learner::Learners::new(&cfg, 6, states);
        let mut cam = farsight::learner::soak::SyntheticCamera::new(3);
        for _ in 0..30 {
            let (p, recent) = learners.params("front", Policy::Yield);
            let f = cam.frame(&p, &recent);
            learners.observe("front", Policy::Yield, f.outcome());
        }
        let (states, history) = learners.take_pending();
        store.save(&states, &history).await.unwrap();
        let back = store.load_all().await.unwrap();
        assert_eq!(back, learners.all());
        assert_eq!(back[0].phase, Phase::Learn);
        store.close().await;
    });
}

/// A learner row this build cannot read is a start-up error naming the camera and the column
/// (one that breaks a constraint of the schema, SQLite's check at open names it); the file is
/// left as it was (nothing is lost), and `--reset-learner` moves it aside.
#[test]
fn unreadable_learner_rows_name_the_camera_and_column() {
    use sqlx::Connection;
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    for (column, value, want) in [
        (
            "weights_json",
            "'{\"bias\": 0.5, \"tracks\": 1.0}'",
            "weights_json: tracks: unknown feature",
        ),
        ("weights_json", "'{\"bias\": 99}'", "weights_json: bias: 99 is not a weight"),
        ("weights_json", "'not json'", "weights_json: expected"),
        ("window_json", "'[{\"score\": 0.5}]'", "window_json: missing field"),
        // The column is NOT NULL: a text where a number belongs, and an overflow to infinity.
        ("cost_ms", "'fast'", "cost_ms: "),
        ("ms_per_mpx", "9e999", "ms_per_mpx: inf is not a finite number"),
        // The phase column has a CHECK: SQLite's own check at open finds the row.
        ("phase", "'sleep'", "integrity check: CHECK constraint failed in learner_state"),
        ("labels", "-3", "labels: -3 is negative"),
    ] {
        let db = common::temp_db();
        rt.block_on(async {
            let store = Store::open(&db, false).await.unwrap();
            let mut l = CameraLearner::new("cam-7", &LearnerConfig::default(), 6);
            l.frames_seen = 12;
            store.save(&[l], &[]).await.unwrap();
            store.close().await;
            let mut c = sqlx::SqliteConnection::connect(&format!("sqlite://{}", db.display()))
                .await
                .unwrap();
            // Past the phase column's CHECK, as a foreign writer or a damaged page could.
            let sql = if column == "phase" {
                "PRAGMA ignore_check_constraints = ON; UPDATE learner_state SET phase = 'sleep'".to_string()
            } else {
                format!("UPDATE learner_state SET {column} = {value}")
            };
            sqlx::raw_sql(&sql).execute(&mut c).await.unwrap();
            c.close().await.unwrap();
            let before = std::fs::read(&db).unwrap();
            // A row that breaks a constraint fails the open; one SQLite accepts fails the load,
            // naming the camera.
            let e = match Store::open(&db, false).await {
                Ok(store) => {
                    let e = store.load_all().await.unwrap_err().to_string();
                    store.close().await;
                    assert!(e.contains("camera \"cam-7\""), "{column}: {e}");
                    e
                }
                Err(e) => e.to_string(),
            };
            assert!(
                e.contains(db.to_str().unwrap()) && e.contains(want) && e.contains("--reset-learner"),
                "{column}: {e}"
            );
            assert_eq!(std::fs::read(&db).unwrap(), before, "{column}: the file changed");
        });
    }
}

/// Both gate policies persist per camera in one database, side by side: a database written
/// under one `learner.policy` and opened under the other starts that camera's other gate fresh
/// and keeps every row it had; both round-trip through a learner document (export, import).
#[test]
fn both_gate_policies_persist_per_camera_and_round_trip() {
    use farsight::learner::{transfer, Learners};
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let db = common::temp_db();
    rt.block_on(async {
        let yield_cfg = LearnerConfig::default();
        let learners = Learners::new(&yield_cfg, 6, Vec::new());
        let mut cam = farsight::learner::soak::SyntheticCamera::new(5);
        for (camera, policy, n) in [
            ("front", Policy::Yield, 30),
            ("front", Policy::Paper, 70),
            ("rear", Policy::Yield, 20),
        ] {
            for _ in 0..n {
                let (p, recent) = learners.params(camera, policy);
                let f = cam.frame(&p, &recent);
                learners.observe(camera, policy, f.outcome());
            }
        }
        let paper = learners.get("front", Policy::Paper).unwrap();
        assert_eq!((paper.policy, paper.frames_seen), (Policy::Paper, 70));
        assert_ne!(paper.phase, Phase::Init);
        assert!(paper.theta > 0.0, "θ learned: {}", paper.theta);
        let store = Store::open(&db, false).await.unwrap();
        let (states, history) = learners.take_pending();
        store.save(&states, &history).await.unwrap();
        let stored = store.load_all().await.unwrap();
        let keys = |v: &[CameraLearner]| v.iter().map(|l| format!("{}/{}", l.camera_id, l.policy)).collect::<Vec<_>>();
        assert_eq!(keys(&stored), ["front/paper", "front/yield", "rear/yield"]);
        assert!(stored == learners.all(), "the stored states differ from the learners'");
        assert_eq!(stored.len(), 3);
        store.close().await;

        // Opened under policy paper: rear has no paper state and starts fresh; its yield row stays.
        let paper_cfg = LearnerConfig {
            policy: Policy::Paper,
            ..LearnerConfig::default()
        };
        let store = Store::open(&db, false).await.unwrap();
        let learners = Learners::new(&paper_cfg, 6, store.load_all().await.unwrap());
        let (p, _) = learners.params("rear", Policy::Paper);
        assert_eq!((p.policy, p.always), (Policy::Paper, true), "rear's paper gate starts in init");
        let (p, _) = learners.params("front", Policy::Paper);
        assert!(!p.always && (p.theta - paper.theta).abs() < 1e-12, "front's paper gate resumes");
        for _ in 0..5 {
            let (p, recent) = learners.params("rear", Policy::Paper);
            let f = cam.frame(&p, &recent);
            learners.observe("rear", Policy::Paper, f.outcome());
        }
        let (states, history) = learners.take_pending();
        store.save(&states, &history).await.unwrap();
        let after = store.load_all().await.unwrap();
        assert_eq!(after.len(), 4);
        for s in &stored {
            assert!(after.contains(s), "{} ({}) lost or changed", s.camera_id, s.policy);
        }
        let ids = store.camera_ids().await.unwrap();
        assert!(ids.contains(&("rear".to_string(), Policy::Paper)) && ids.contains(&("rear".to_string(), Policy::Yield)));
        store.close().await;

        // Export and import: every state comes back as it was, each under its policy.
        let limits = transfer::Limits {
            max_tiles: 6,
            max_camera_id_len: 128,
        };
        let doc = transfer::export(&after, "test");
        let back = transfer::parse("doc", &doc.to_json(), &limits).unwrap();
        let fresh = Learners::new(&yield_cfg, 6, Vec::new());
        fresh.import("doc", &back, &transfer::ImportOptions::default(), &limits).unwrap();
        assert_eq!(keys(&fresh.all()), keys(&after));
        assert!(fresh.all() == after, "an exported state came back changed");
    });
}

/// The paper's gate is reachable per request (mode `adaptive-paper`) beside the yield gate on one
/// camera: each keeps its own state, GetLearnerState picks one by policy (an unknown policy is
/// INVALID_ARGUMENT naming the allowed ones), and an export carries both.
#[test]
fn both_gates_run_side_by_side_through_the_sidecar() {
    let Some(data) = common::require_shared("both_gates_run_side_by_side_through_the_sidecar") else {
        return;
    };
    let kitti = data.join("kitti/object");
    let server = common::TestServer::start(learner_cfg());
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let mut c = pb::perception_client::PerceptionClient::connect(server.url())
            .await
            .unwrap()
            .max_decoding_message_size(64 << 20);
        let ids = ["000001", "000004", "000009", "000012"];
        for (mode, frames) in [("adaptive-paper", &ids[..]), ("adaptive", &ids[..2])] {
            for id in frames {
                let r = c
                    .detect(common::kitti_request(&kitti, id, "side", mode))
                    .await
                    .unwrap()
                    .into_inner();
                assert_eq!(r.mode, mode);
                let d = r.decision.expect("decision record");
                assert_eq!(d.sr_on, !r.tiles.is_empty(), "{d:?}");
            }
        }
        let get = |policy: &str| pb::LearnerStateRequest {
            camera_id: "side".into(),
            policy: policy.into(),
        };
        let paper = c.get_learner_state(get("paper")).await.unwrap().into_inner();
        assert_eq!((paper.policy.as_str(), paper.frames_seen), ("paper", 4));
        // learner_cfg's init is 3 frames: the paper gate has learned a θ on S (0..=1).
        assert_eq!(paper.phase, "learn");
        assert!((0.0..=1.0).contains(&paper.theta) && paper.threshold == paper.theta, "{paper:?}");
        let yield_gate = c.get_learner_state(get("")).await.unwrap().into_inner();
        assert_eq!((yield_gate.policy.as_str(), yield_gate.frames_seen), ("yield", 2));
        let bad = c.get_learner_state(get("oracle")).await.unwrap_err();
        assert_eq!(bad.code(), tonic::Code::InvalidArgument);
        assert!(
            bad.message().contains("policy") && bad.message().contains("yield, paper"),
            "{bad:?}"
        );
        let doc = c
            .export_learner(pb::ExportLearnerRequest { camera_id: "side".into() })
            .await
            .unwrap()
            .into_inner();
        let v: serde_json::Value = serde_json::from_str(&doc.json).unwrap();
        let policies: Vec<&str> = v["cameras"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["policy"].as_str().unwrap())
            .collect();
        assert_eq!(policies, ["paper", "yield"]);
    });
}
