//! Overload on loopback with the real binary: `farsight load --spawn` starts `farsight serve`,
//! runs 8 mixed loops (4 DetectStream, 4 unary Detect) for 8 s against 2 workers and a
//! 4-frame queue (more loops than slots: unary calls get refused), and stops the server with
//! SIGTERM. Only OK, RESOURCE_EXHAUSTED and (the stream loops' real-time frames) frames skipped
//! for lack of time may occur, the server's memory stays bounded and it exits cleanly. An
//! overloaded stream keeps its tracks across the frames it skips.
//!
//! Real-time streams: with `server.max_frame_age_ms = 500`, 8 DetectStream loops against one
//! worker are served within 500 ms plus one frame's time, the rest answered as skipped, in
//! order, and counted by the server exactly as the client counted them.

mod common;

use std::process::Command;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use farsight::commands::load::{self, LoadOptions, Rpc};
use farsight::proto::v1 as pb;
use pb::perception_client::PerceptionClient;

#[test]
fn overload_answers_only_ok_or_resource_exhausted() {
    let json = common::temp_db().with_extension("load.json");
    let out = Command::new(env!("CARGO_BIN_EXE_farsight"))
        .args([
            "load",
            "--spawn",
            "--db",
            common::temp_db().to_str().unwrap(),
            "--streams",
            "8",
            "--seconds",
            "8",
            "--rpc",
            "mixed",
            "--synthetic",
            "320x96",
            "--json",
            json.to_str().unwrap(),
        ])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    eprintln!("{stdout}");
    assert!(out.status.success(), "load failed:\n{stdout}\n{stderr}");
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let codes = r["codes"].as_object().unwrap();
    for (code, n) in codes {
        assert!(
            matches!(code.as_str(), "OK" | "RESOURCE_EXHAUSTED" | "SKIPPED"),
            "{code}: {n} ({:?})",
            r["unexpected"]
        );
    }
    // The stream loops' frames carry their capture times (real-time): one waiting behind the
    // other loops longer than it can make up for is skipped, never kept (no max_frame_age_ms).
    for (reason, n) in r["skipped"].as_object().unwrap() {
        assert!(matches!(reason.as_str(), "no_time" | "superseded"), "skipped {reason}: {n}");
    }
    let ok = codes.get("OK").and_then(|v| v.as_u64()).unwrap_or(0);
    assert!(ok >= 4, "only {ok} frames answered in 8 s");
    let lat = &r["ok_latency_ms"];
    assert!(lat["p50"].as_f64().unwrap() > 0.0 && lat["p99"].as_f64().unwrap() >= lat["p50"].as_f64().unwrap());
    // Memory: the queue is bounded, so the server's peak stays far below what unbounded
    // buffering of ~100 frames/s would need.
    let peak = r["server_peak_rss_kib"].as_u64().expect("peak RSS of the spawned server");
    assert!(peak > 0 && peak < 3 * 1024 * 1024, "peak RSS {peak} KiB");
    assert!(stdout.contains("spawned server exited: exit status: 0"), "{stdout}");
}

fn unix_ns(t: SystemTime) -> u64 {
    t.duration_since(UNIX_EPOCH).unwrap().as_nanos() as u64
}

/// Sum of `farsight_frames_skipped_total` over the cameras whose label starts with `camera`.
fn skipped_in_metrics(http: std::net::SocketAddr, camera: &str, reason: &str) -> u64 {
    let (code, body) = common::http_get(http, "/metrics").expect("/metrics");
    assert_eq!(code, 200);
    body.lines()
        .filter(|l| {
            l.starts_with("farsight_frames_skipped_total{")
                && l.contains(&format!("camera=\"{camera}"))
                && l.contains(&format!("reason=\"{reason}\""))
        })
        .map(|l| l.rsplit(' ').next().unwrap().parse::<u64>().unwrap())
        .sum()
}

#[test]
fn stale_stream_frames_are_skipped_in_order() {
    let mut cfg = common::config();
    cfg.server.max_frame_age_ms = 500;
    let server = common::TestServer::start(cfg);
    let rt = common::rt();
    rt.block_on(async {
        // How the age is measured: by the capture time when given (one hour old: skipped at
        // once; one hour ahead, a fast sender clock: counts as captured on arrival), else from
        // the server's receive time. The stream goes on after a skip, answers stay in order.
        let hour = Duration::from_secs(3600);
        let frame = |id: &str, capture: u64| {
            let mut r = load::synthetic_request(320, 96, "age-cam", "near").unwrap();
            r.frame_id = id.into();
            r.capture_time_unix_ns = capture;
            r
        };
        // Connected first, so that "fresh" is stamped just before it is sent (on a loaded machine
        // connecting can take a good part of the 500 ms).
        let mut c = PerceptionClient::connect(server.url()).await.unwrap();
        let now = SystemTime::now();
        let reqs = vec![
            frame("old", unix_ns(now - hour)),
            frame("fresh", unix_ns(now)),
            frame("ahead", unix_ns(now + hour)),
            frame("unstamped", 0),
        ];
        let t = Instant::now();
        // One at a time, each after the answer before it: real-time frames sent at once would
        // wait for each other, and the scheduler may skip one that waited (`no_time`).
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        let mut s = c
            .detect_stream(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        let mut reqs = reqs.into_iter();
        tx.send(reqs.next().unwrap()).await.unwrap();
        let old = s.message().await.unwrap().expect("answer to old");
        let old_ms = t.elapsed().as_millis();
        let mut rest = Vec::new();
        for r in reqs {
            tx.send(r).await.unwrap();
            rest.push(s.message().await.unwrap().expect("an answer"));
        }
        drop(tx);
        assert!(s.message().await.unwrap().is_none());
        assert_eq!((old.frame_id.as_str(), old.skipped.as_str()), ("old", "arrived_stale"));
        assert!(old.detections.is_empty() && old.timings.unwrap_or_default().total_ms == 0.0 && old.camera_id == "age-cam");
        assert!(old_ms < 2000, "a stale frame is answered at once, not after {old_ms} ms");
        let got: Vec<(&str, &str)> = rest.iter().map(|r| (r.frame_id.as_str(), r.skipped.as_str())).collect();
        assert_eq!(got, [("fresh", ""), ("ahead", ""), ("unstamped", "")]);
        assert!(rest
            .iter()
            .all(|r| r.mode == "near" && r.timings.unwrap_or_default().total_ms > 0.0));
        // Unary calls never skip: the caller's deadline bounds them instead.
        let unary = c.detect(frame("unary-old", unix_ns(now - hour))).await.unwrap().into_inner();
        assert_eq!((unary.frame_id.as_str(), unary.skipped.as_str()), ("unary-old", ""));
        assert_eq!(skipped_in_metrics(server.http, "age-cam", "arrived_stale"), 1);

        // Overload: 8 loops, one worker, a 4-frame queue; every frame carries its capture time.
        // Camera-sized frames (1242x375, adaptive: 100-200 ms each on 2 cores), so a frame waits
        // behind the other loops' for longer than the 500 ms age limit.
        let opts = LoadOptions {
            server: server.url(),
            streams: 8,
            duration: Duration::from_secs(8),
            rpc: Rpc::Stream,
            requests: vec![load::synthetic_request(1242, 375, "rt", "").unwrap()],
            frame_timeout: Duration::from_secs(60),
            backoff: Duration::from_millis(20),
            pid: None,
            tls: Default::default(),
            fps: 0.0,
        };
        let r = load::run(&opts).await.unwrap();
        eprintln!("{}", r.table());
        assert!(r.unexpected_codes().is_empty(), "{:?} {:?}", r.codes, r.unexpected);
        let served = r.codes.get("OK").copied().unwrap_or(0);
        let skipped = r.codes.get("SKIPPED").copied().unwrap_or(0);
        // The one worker kept serving (busy for at least 30 % of the 8 s: its frames' own time),
        // and the loops it could not keep up with were skipped. A count of served frames would
        // be a clock: 20 here on a quiet machine, 3 beside a build.
        let busy_ms = served as f64 * r.ok_pipeline_ms.mean;
        assert!(
            served >= 1 && busy_ms >= 0.3 * 8000.0 && skipped >= 8,
            "served {served} ({busy_ms:.0} ms of work), skipped {skipped}: 8 loops on one worker must skip"
        );
        assert_eq!(r.skipped.values().sum::<u64>(), skipped);
        // Timing windows in frames' time, which slows down with the machine as the rest does.
        // Measured on this machine (AMD EPYC, 2 cores) at nice 19 beside builds (load 5-7), 3
        // runs: served p99 at most 319 ms past "500 ms + the slowest frame" (frames up to 10.6 s),
        // skips answered in p99 up to 1369 ms; idle, frames take about 150 ms. The slack is one
        // more frame's time (decoding and transport of camera-sized frames), at least 300 ms.
        let (lat, frame_ms) = (&r.ok_latency_ms, r.ok_pipeline_ms.max);
        let slack = frame_ms.max(300.0);
        // Served: waited under 500 ms, then its own work.
        assert!(
            lat.p99 <= 500.0 + frame_ms + slack,
            "served p99 {} ms, frame time up to {frame_ms} ms",
            lat.p99
        );
        // Skipped: a frame that waited is answered by the time its age passed (queue_wait),
        // or as soon as a worker took it and found no time for it (no_time): never after a
        // frame's work more.
        let k = &r.skipped_latency_ms;
        assert!(
            k.p99 <= 500.0 + frame_ms + slack.max(400.0),
            "skips answered in p50 {} p99 {} ms, frame time up to {frame_ms} ms",
            k.p50,
            k.p99
        );
        let in_metrics: u64 = ["queue_wait", "arrived_stale", "no_time", "superseded"]
            .iter()
            .map(|reason| skipped_in_metrics(server.http, "rt-", reason))
            .sum();
        assert_eq!(in_metrics, skipped, "the server counts every skip the client saw");
    });
}

#[test]
fn an_overloaded_stream_keeps_its_tracks_across_the_frames_it_skips() {
    // 8 DetectStream loops, each a 10 Hz camera of camera-sized real-time frames in adaptive mode,
    // on one worker: each loop's frames are mostly skipped (superseded, no time), its processed
    // frames often more than track.max_gap_s apart. The skipped frames' times keep the tracks from a gap reset, and a
    // reset that does happen is logged once per stream, not once per frame.
    let json = common::temp_db().with_extension("load-tracks.json");
    let out = Command::new(env!("CARGO_BIN_EXE_farsight"))
        .args([
            "load",
            "--spawn",
            "--db",
            common::temp_db().to_str().unwrap(),
            "--streams",
            "8",
            "--seconds",
            "6",
            "--rpc",
            "stream",
            "--synthetic",
            "1242x375",
            "--mode",
            "adaptive",
            "--fps",
            "10",
            "--json",
            json.to_str().unwrap(),
        ])
        .env("RUST_LOG", "warn")
        .env("FARSIGHT__SERVER__WORKERS", "1")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    eprintln!("{stdout}");
    assert!(out.status.success(), "load failed:\n{stdout}\n{stderr}");
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let served = r["codes"]["OK"].as_u64().unwrap_or(0);
    let skipped = r["codes"]["SKIPPED"].as_u64().unwrap_or(0);
    assert!(
        served >= 8 && skipped > 0,
        "served {served}, skipped {skipped}: 8 loops on one worker must skip"
    );
    assert_eq!(r["tracks_reset"], serde_json::json!({}), "served frames had their tracks reset");
    let warned = stderr.matches("tracks were reset").count();
    assert!(warned <= 8, "{warned} warnings of reset tracks for 8 streams:\n{stderr}");
}
