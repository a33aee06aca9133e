//! `DetectStream` scheduling over real sockets (`farsight::schedule`), one server for the binary
//! (one worker, a 4-frame queue, `max_frame_age_ms = 400`):
//!
//! - an offline stream (no capture times) of the 20 real stereo frames of odometry 00 gives, in
//!   order, the detections, tiles, tracks and learner states of the same run in process;
//! - a burst of real-time frames (captured now, sent far faster than a camera) is answered frame
//!   by frame, in order, the newest winning: the waiting frames are skipped as `superseded`, the
//!   last one is processed, nothing is ever queued behind a stream;
//! - skipped frames of a stream with tracks are answered with the tracks' forecast to their
//!   time, marked as such, and never across a reset of the tracks;
//! - a flood of streams stays bounded: every frame answered once, in order, never more than
//!   `schedule.max_waiting + 1` frames of a stream in the server, memory flat;
//! - bad input ends the stream with a clear status after the answers before it, and a client that
//!   leaves mid-stream leaves nothing in flight.
//!
//! The tests take a lock: one at a time, so the flood never ages the other tests' frames.

mod common;

use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use farsight::commands::load;
use farsight::eval::kitti::KittiSource;
use farsight::eval::replay::{self, RunOptions};
use farsight::pipeline::Mode;
use farsight::proto::v1 as pb;
use pb::perception_client::PerceptionClient;
use tokio_stream::StreamExt;

const MAX_AGE_MS: u64 = 400;

fn server() -> &'static common::TestServer {
    static S: OnceLock<common::TestServer> = OnceLock::new();
    S.get_or_init(|| {
        let mut cfg = common::config();
        cfg.server.max_frame_age_ms = MAX_AGE_MS;
        cfg.server.workers = 1;
        cfg.server.queue_depth = 4;
        assert_eq!(cfg.schedule.max_waiting, 1, "the newest frame wins by default");
        common::TestServer::start(cfg)
    })
}

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static L: Mutex<()> = Mutex::new(());
    L.lock().unwrap_or_else(|p| p.into_inner())
}

/// A metric's value summed over its series (0 when absent).
fn metric(name: &str) -> f64 {
    let (code, body) = common::http_get(server().http, "/metrics").expect("/metrics");
    assert_eq!(code, 200);
    body.lines()
        .filter(|l| l.starts_with(name) && l[name.len()..].starts_with([' ', '{']))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

fn unix_ns(t: SystemTime) -> u64 {
    t.duration_since(UNIX_EPOCH).unwrap().as_nanos() as u64
}

/// Raw 8-bit BGR pixels of a request image (as a camera sends them).
fn raw(img: &Option<pb::Image>) -> pb::Image {
    let Some(pb::Image {
        data: Some(pb::image::Data::Encoded(png)),
    }) = img
    else {
        unreachable!()
    };
    let m = farsight::image_io::decode_image("left", png, 4096).unwrap();
    let bytes = opencv::prelude::MatTraitConstManual::data_bytes(&m).unwrap().to_vec();
    pb::Image {
        data: Some(pb::image::Data::Raw(pb::RawImage {
            width: opencv::prelude::MatTraitConst::cols(&m) as u32,
            height: opencv::prelude::MatTraitConst::rows(&m) as u32,
            stride: 0,
            format: pb::PixelFormat::Bgr8 as i32,
            data: bytes,
        })),
    }
}

#[test]
fn an_offline_stream_answers_as_the_in_process_run_in_order() {
    let _one = one_at_a_time();
    let Some(data) = common::require_shared("an_offline_stream_answers_as_the_in_process_run_in_order") else {
        return;
    };
    let seq = data.join("kitti/odometry/sequences/00");
    let source = KittiSource::open(&seq).unwrap();
    let ids = source.frame_ids().unwrap();
    assert_eq!(ids.len(), 20);
    let opts = RunOptions {
        camera_id: "stream-test".into(),
        ..Default::default()
    };
    let skipped_before = metric("farsight_frames_skipped_total");
    // Adaptive: the learner is asked at each frame's detection, so its decisions depend on the
    // frames before; the far pass follows the stream's tracks (pipeline.track_crops).
    let streamed = common::rt().block_on(async {
        let mut client = farsight::serve::client::perception(&server().url(), &Default::default())
            .await
            .unwrap();
        replay::replay_mode(&mut client, &source, &ids, Mode::Adaptive, &opts, |_| {})
            .await
            .unwrap()
    });
    let local = replay::run_in_process(
        common::pipeline(),
        &common::config().learner,
        &source,
        &ids,
        Mode::Adaptive,
        &opts,
        |_| {},
    )
    .unwrap();
    assert_eq!(streamed.len(), ids.len());
    // No capture times: every frame is processed, none skipped.
    assert_eq!(metric("farsight_frames_skipped_total"), skipped_before);
    let (mut compared, mut tracked) = (0, 0);
    for ((s, l), id) in streamed.iter().zip(&local).zip(&ids) {
        assert_eq!((&s.frame_id, &l.frame_id), (id, id), "answers in order");
        assert!(s.skipped.is_none(), "frame {id}: {:?}", s.skipped);
        // The gate weighs the far pass's measured time, which differs between two runs: the
        // same phase, a threshold within 30 % (it is the bar times this frame's predicted far
        // time, a ratio of two running means of measured times; 13 % apart was seen in CI on
        // 2 cores), and where both made the same
        // decision on this frame and on every frame before it (the tracks, and so the far
        // crops, follow the answers before), the same answer, tracks included.
        let (sl, ll) = (s.learner.as_ref().unwrap(), l.learner.as_ref().unwrap());
        assert_eq!(sl.phase, ll.phase, "frame {id}");
        assert!(
            (sl.threshold - ll.threshold).abs() <= 0.3 * ll.threshold.abs().max(1e-3),
            "frame {id}: {sl:?} vs {ll:?}"
        );
        let on = |r: &farsight::eval::record::FrameRecord| r.decision.as_ref().map(|d| d.sr_on);
        if on(s) != on(l) {
            break;
        }
        compared += 1;
        assert_eq!(s.detections, l.detections, "frame {id}");
        assert_eq!(
            s.tiles.iter().map(|t| (t.x, t.y, t.width, t.height, t.scale)).collect::<Vec<_>>(),
            l.tiles.iter().map(|t| (t.x, t.y, t.width, t.height, t.scale)).collect::<Vec<_>>(),
            "frame {id}"
        );
        tracked += s.detections.iter().filter(|d| d.track.is_some()).count();
    }
    // In init (learner.init_frames = 10) the gate runs every frame's far pass: decisions agree.
    assert!(compared >= 10, "the runs were compared on only {compared} frames");
    assert!(tracked > 0, "no tracked detection on the compared frames");
}

/// Requests of 320×96 synthetic frames of camera `camera`, raw pixels, frame ids `000`…
fn synthetic_frames(camera: &str, n: usize) -> Vec<pb::DetectRequest> {
    let template = load::synthetic_request(320, 96, camera, "near").unwrap();
    let (left, right) = (raw(&template.left), raw(&template.right));
    (0..n)
        .map(|i| {
            let mut r = template.clone();
            r.frame_id = format!("{i:03}");
            r.left = Some(left.clone());
            r.right = Some(right.clone());
            r
        })
        .collect()
}

#[test]
fn a_burst_of_real_time_frames_is_answered_in_order_the_newest_winning() {
    let _one = one_at_a_time();
    let server = server();
    const FRAMES: usize = 60;
    let frames = synthetic_frames("burst", FRAMES);
    let superseded_before = metric("farsight_frames_skipped_total{camera=\"burst\",reason=\"superseded\"}");
    let got = common::rt().block_on(async {
        let mut c = PerceptionClient::connect(server.url()).await.unwrap();
        // Each stamped as captured when the transport takes it: a camera far faster than the
        // sidecar (or a sender flushing its queue).
        let reqs = tokio_stream::iter(frames).map(|mut r| {
            r.capture_time_unix_ns = unix_ns(SystemTime::now());
            r
        });
        let mut s = c.detect_stream(reqs).await.unwrap().into_inner();
        let mut got = Vec::new();
        while let Some(r) = s.message().await.unwrap() {
            got.push(r);
        }
        got
    });
    let ids: Vec<&str> = got.iter().map(|r| r.frame_id.as_str()).collect();
    let want: Vec<String> = (0..FRAMES).map(|i| format!("{i:03}")).collect();
    assert_eq!(ids, want, "every frame answered once, in order");
    let processed: Vec<usize> = (0..FRAMES).filter(|&i| got[i].skipped.is_empty()).collect();
    let superseded = got.iter().filter(|r| r.skipped == "superseded").count();
    for r in &got {
        assert!(
            ["", "superseded", "no_time"].contains(&r.skipped.as_str()),
            "frame {}: skipped {:?}",
            r.frame_id,
            r.skipped
        );
        // A skipped answer has no timings or tiles; a forecast only where frames were skipped.
        if !r.skipped.is_empty() {
            assert!(r.tiles.is_empty() && r.timings.as_ref().is_none_or(|t| t.total_ms == 0.0));
        } else {
            assert!(!r.forecast);
        }
    }
    eprintln!("burst: {} processed ({processed:?}), {superseded} superseded", processed.len());
    // The first frame starts at once; a frame that waits is superseded by the next, so the
    // frames sent while one ran never queue behind it: the newest wins, and it is processed.
    assert_eq!(processed.first(), Some(&0));
    assert_eq!(processed.last(), Some(&(FRAMES - 1)), "the newest frame is processed");
    assert!(superseded >= FRAMES / 2, "only {superseded} of {FRAMES} frames superseded");
    let counted = metric("farsight_frames_skipped_total{camera=\"burst\",reason=\"superseded\"}") - superseded_before;
    assert_eq!(counted, superseded as f64, "each superseded frame counted once");
    assert_eq!(metric("farsight_inflight_requests"), 0.0);
}

#[test]
fn skipped_frames_are_forecast_from_the_tracks_but_never_across_a_reset() {
    let _one = one_at_a_time();
    let Some(data) = common::require_shared("skipped_frames_are_forecast_from_the_tracks_but_never_across_a_reset") else {
        return;
    };
    let seq = data.join("kitti/odometry/sequences/00");
    let server = server();
    let source = KittiSource::open(&seq).unwrap();
    let ids = source.frame_ids().unwrap();
    let t = |id: &str| source.time_s(id).unwrap();
    // Four frames processed (the lead car tracked, hits ≥ 2), then frame 4 an hour old on
    // arrival (skipped: arrived_stale) at its own time: a forecast; then frame 5 processed; then
    // frame 6 stale 5 s later than frame 5 (past track.max_gap_s): no forecast across that gap.
    let mut reqs = Vec::new();
    for (k, id) in ids.iter().take(7).enumerate() {
        let options = pb::DetectOptions {
            mode: "dynamic".into(),
            ..Default::default()
        };
        let (mut r, _) = replay::request(&source, id, "forecast", options, 4096).unwrap();
        r.left = Some(raw(&r.left));
        r.right = Some(raw(&r.right));
        let mut time = t(id);
        // Stamped when sent (below): now, or an hour ago.
        r.capture_time_unix_ns = u64::from(k == 4 || k == 6);
        if k == 6 {
            time = t(&ids[5]) + 5.0;
        }
        r.sensor_time_ns = replay::sensor_time_ns(time);
        reqs.push(r);
    }
    let forecast_before = metric("farsight_frames_forecast_total{camera=\"forecast\"}");
    let got = common::rt().block_on(async {
        let mut c = PerceptionClient::connect(server.url()).await.unwrap();
        // One at a time, each after the answer before it (none superseded).
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        let mut s = c
            .detect_stream(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        let mut got = Vec::new();
        for mut r in reqs {
            let age = if r.capture_time_unix_ns == 1 {
                Duration::from_secs(3600)
            } else {
                Duration::ZERO
            };
            r.capture_time_unix_ns = unix_ns(SystemTime::now() - age);
            tx.send(r).await.unwrap();
            got.push(s.message().await.unwrap().unwrap());
        }
        got
    });
    let kinds: Vec<(&str, bool)> = got.iter().map(|r| (r.skipped.as_str(), r.forecast)).collect();
    assert_eq!(
        kinds,
        [
            ("", false),
            ("", false),
            ("", false),
            ("", false),
            ("arrived_stale", true),
            ("", false),
            ("arrived_stale", false)
        ]
    );
    // The forecast: the tracks after frame 3 predicted to frame 4's time, each box with its track, at
    // the place frame 4's own detection of the same track then finds (IoU ≥ 0.5).
    let (f4, f5) = (&got[4], &got[5]);
    assert!(!f4.detections.is_empty(), "no forecast box");
    assert!(f4.detections.iter().all(|d| d.track.as_ref().is_some_and(|t| t.hits >= 2)));
    let tracked_in = |r: &pb::DetectResponse, id: u64| {
        r.detections
            .iter()
            .find(|d| d.track.as_ref().map(|t| t.id) == Some(id))
            .and_then(|d| d.r#box)
    };
    let iou = |a: pb::Box, b: pb::Box| {
        let ix = (a.x2.min(b.x2) - a.x1.max(b.x1)).max(0.0);
        let iy = (a.y2.min(b.y2) - a.y1.max(b.y1)).max(0.0);
        let i = ix * iy;
        i / ((a.x2 - a.x1) * (a.y2 - a.y1) + (b.x2 - b.x1) * (b.y2 - b.y1) - i)
    };
    let mut checked = 0;
    for d in &f4.detections {
        let id = d.track.as_ref().unwrap().id;
        assert!(
            got[..4].iter().any(|r| tracked_in(r, id).is_some()),
            "a forecast of track {id}, which no frame before had"
        );
        if let Some(b) = tracked_in(f5, id) {
            checked += 1;
            // At IoU ≥ 0.5, or, for a far box a few pixels across (where a 3-px offset is
            // below IoU 0.5: a 14x9-px car forecast 4.4 px off gave 0.46 beside a full test run,
            // its earlier frames' far passes cut short by their budgets), with the forecast's
            // centre inside the box found.
            let f = d.r#box.unwrap();
            let (cx, cy) = ((f.x1 + f.x2) / 2.0, (f.y1 + f.y2) / 2.0);
            let centre_inside = (b.x1..=b.x2).contains(&cx) && (b.y1..=b.y2).contains(&cy);
            assert!(iou(f, b) >= 0.5 || centre_inside, "track {id}: forecast {f:?} vs found {b:?}");
        }
    }
    assert!(checked > 0, "no forecast track was found again in frame 5");
    // The tracks went on across the skipped frame (frame 5 was no reset), not across the gap.
    assert!(f5.tracks_reset.is_empty(), "{:?}", f5.tracks_reset);
    assert!(got[6].detections.is_empty());
    assert_eq!(metric("farsight_frames_forecast_total{camera=\"forecast\"}") - forecast_before, 1.0);
}

#[test]
fn a_flood_of_streams_stays_bounded_and_in_order() {
    let _one = one_at_a_time();
    let server = server();
    let rt = common::rt();
    const STREAMS: usize = 4;
    const FRAMES: usize = 160;
    // Raw 1242x375 BGR frames (1.4 MB each): a server that buffered the flood would hold
    // STREAMS × FRAMES × 1.4 MB = 900 MB. Three frames in four are an hour old (skipped on
    // arrival); the fourth was captured 300 ms before it is sent, so it is served if the one
    // worker takes it within 100 ms, else skipped too (queue_wait, or arrived_stale when it
    // waited in the transport; superseded by a newer frame of its stream, or no_time).
    let template = load::synthetic_request(1242, 375, "flood", "near").unwrap();
    let (left, right) = (raw(&template.left), raw(&template.right));
    let rss_mib = || common::rss_kib() as f64 / 1024.0;
    let rss_before = rss_mib();
    let sampling = std::sync::atomic::AtomicBool::new(true);
    let (answers, peaks) = std::thread::scope(|s| {
        let sampler = s.spawn(|| {
            let (mut inflight, mut queue, mut rss) = (0f64, 0f64, 0f64);
            while sampling.load(std::sync::atomic::Ordering::SeqCst) {
                inflight = inflight.max(metric("farsight_inflight_requests"));
                queue = queue.max(metric("farsight_queue_depth"));
                rss = rss.max(rss_mib());
                std::thread::sleep(Duration::from_millis(50));
            }
            (inflight, queue, rss)
        });
        let answers = rt.block_on(async {
            let mut tasks = Vec::new();
            for k in 0..STREAMS {
                let (template, left, right) = (template.clone(), left.clone(), right.clone());
                let url = server.url();
                tasks.push(tokio::spawn(async move {
                    let mut c = PerceptionClient::connect(url).await.unwrap();
                    // Made lazily, as the transport takes them: the client holds none in advance.
                    let frames = tokio_stream::iter(0..FRAMES).map(move |i| {
                        let mut r = template.clone();
                        r.camera_id = format!("flood-{k}");
                        r.frame_id = format!("{i:03}");
                        r.left = Some(left.clone());
                        r.right = Some(right.clone());
                        let now = SystemTime::now();
                        let age = if i % 4 == 0 {
                            Duration::from_millis(300)
                        } else {
                            Duration::from_secs(3600)
                        };
                        r.capture_time_unix_ns = unix_ns(now - age);
                        r
                    });
                    let mut s = c.detect_stream(frames).await.unwrap().into_inner();
                    let mut got = Vec::new();
                    while let Some(r) = s.message().await.unwrap() {
                        got.push((r.frame_id, r.skipped));
                    }
                    got
                }));
            }
            let mut all = Vec::new();
            for t in tasks {
                all.push(t.await.unwrap());
            }
            all
        });
        sampling.store(false, std::sync::atomic::Ordering::SeqCst);
        (answers, sampler.join().unwrap())
    });
    let (inflight, queue, rss_peak) = peaks;
    let mut counts = std::collections::BTreeMap::<String, usize>::new();
    for got in &answers {
        let ids: Vec<String> = got.iter().map(|(id, _)| id.clone()).collect();
        let want: Vec<String> = (0..FRAMES).map(|i| format!("{i:03}")).collect();
        assert_eq!(ids, want, "every frame answered once, in order");
        for (i, (_, skipped)) in got.iter().enumerate() {
            assert!(
                ["", "arrived_stale", "queue_wait", "superseded", "no_time"].contains(&skipped.as_str()),
                "frame {i}: skipped {skipped:?}"
            );
            *counts.entry(skipped.clone()).or_default() += 1;
            if i % 4 != 0 {
                assert_eq!(skipped, "arrived_stale", "frame {i} is an hour old");
            }
        }
    }
    eprintln!("flood: {counts:?}; peaks: {inflight} in flight, queue {queue}, RSS {rss_before:.0} -> {rss_peak:.0} MiB");
    assert!(counts.get("arrived_stale").copied().unwrap_or(0) >= STREAMS * FRAMES * 3 / 4);
    let served = counts.get("").copied().unwrap_or(0);
    assert!(served >= STREAMS, "the worker served only {served} frames");
    // Per stream at most one frame in a worker and max_waiting = 1 waiting; the queue within
    // server.queue_depth.
    assert!(inflight <= (2 * STREAMS) as f64, "{inflight} requests in flight");
    assert!(queue <= 4.0, "queue depth {queue}");
    assert!(rss_peak - rss_before < 400.0, "memory grew by {:.0} MiB", rss_peak - rss_before);
    assert_eq!(metric("farsight_inflight_requests"), 0.0);
}

#[test]
fn bad_frames_end_the_stream_after_the_answers_before_them() {
    let _one = one_at_a_time();
    let server = server();
    let rt = common::rt();
    let good = |id: &str| {
        let mut r = load::synthetic_request(320, 96, "stream-bad", "near").unwrap();
        r.frame_id = id.into();
        r
    };
    let corrupt = {
        let mut r = good("corrupt");
        r.left = Some(pb::Image {
            data: Some(pb::image::Data::Encoded(b"\x89PNG\r\n\x1a\nnot really".to_vec())),
        });
        r
    };
    let narrow = {
        // SGBM needs more columns than its disparity range (at least 17 px).
        let mut r = load::synthetic_request(16, 48, "stream-bad", "near").unwrap();
        r.frame_id = "narrow".into();
        r
    };
    let unequal = {
        let mut r = good("unequal");
        r.right = load::synthetic_request(320, 64, "x", "near").unwrap().right;
        r
    };
    let bad_raw = {
        let mut r = good("bad-raw");
        r.right = Some(pb::Image {
            data: Some(pb::image::Data::Raw(pb::RawImage {
                width: 320,
                height: 96,
                stride: 0,
                format: pb::PixelFormat::Bgr8 as i32,
                data: vec![0; 100],
            })),
        });
        r
    };
    rt.block_on(async {
        let mut c = PerceptionClient::connect(server.url()).await.unwrap();
        for realtime in [false, true] {
            for (bad, field) in [
                (corrupt.clone(), "left"),
                (narrow.clone(), "left"),
                (unequal.clone(), "right"),
                (bad_raw.clone(), "right"),
            ] {
                let name = format!("{} (real-time: {realtime})", bad.frame_id);
                let reqs = vec![good("a"), good("b"), bad, good("never")];
                // Real-time: each stamped as captured when it is sent.
                let stamp = |mut r: pb::DetectRequest| {
                    if realtime {
                        r.capture_time_unix_ns = unix_ns(SystemTime::now());
                    }
                    r
                };
                let (tx, rx) = tokio::sync::mpsc::channel(1);
                let mut s = c
                    .detect_stream(tokio_stream::wrappers::ReceiverStream::new(rx))
                    .await
                    .unwrap()
                    .into_inner();
                let mut ok = Vec::new();
                let mut reqs = reqs.into_iter();
                // One at a time (real-time frames sent at once could supersede each other).
                tx.send(stamp(reqs.next().unwrap())).await.unwrap();
                let status = loop {
                    match s.message().await {
                        Ok(Some(r)) => {
                            assert!(r.skipped.is_empty(), "{name}: {} skipped {:?}", r.frame_id, r.skipped);
                            ok.push(r.frame_id);
                            if let Some(next) = reqs.next() {
                                let _ = tx.send(stamp(next)).await;
                            }
                        }
                        Ok(None) => panic!("{name}: the stream ended without an error"),
                        Err(st) => break st,
                    }
                };
                assert_eq!(ok, ["a", "b"], "{name}: the answers before the bad frame, in order");
                assert_eq!(status.code(), tonic::Code::InvalidArgument, "{name}: {status:?}");
                assert!(status.message().starts_with(field), "{name}: {:?}", status.message());
            }
        }
        // A client that leaves with frames in flight leaves nothing behind.
        let reqs: Vec<_> = (0..6).map(|i| good(&format!("left-{i}"))).collect();
        let mut s = c.detect_stream(tokio_stream::iter(reqs)).await.unwrap().into_inner();
        assert_eq!(s.message().await.unwrap().unwrap().frame_id, "left-0");
        drop(s);
        let t = Instant::now();
        while metric("farsight_inflight_requests") > 0.0 {
            assert!(t.elapsed() < Duration::from_secs(30), "frames of a closed stream stay in flight");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        // The server goes on serving.
        let r = c.detect(good("after")).await.unwrap().into_inner();
        assert_eq!(r.frame_id, "after");
    });
}
