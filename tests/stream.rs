//! Pipelined `DetectStream` (`server.pipeline_streams`, the default) over real sockets, one server
//! for the binary (one worker, a 4-frame queue, `max_frame_age_ms = 400`):
//!
//! - on the 20 real stereo frames of odometry 00 the stream gives, in order, the detections,
//!   tiles and learner states of the unpipelined path in process, and the frames' depth ran ahead
//!   (`farsight_depth_ahead_total`);
//! - a flood of streams stays bounded: every frame answered once, in order (stale ones skipped),
//!   never more than two frames of a stream in the server, memory flat;
//! - bad input on the new path (a frame that fails its depth step while the frame before it is
//!   in detection) ends the stream with a clear status after the answers before it, and a client
//!   that leaves mid-stream leaves nothing in flight.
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
        assert!(cfg.server.pipeline_streams, "pipelined streams are the default");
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

#[test]
fn pipelined_stream_answers_as_the_unpipelined_path_in_order() {
    let _one = one_at_a_time();
    let Some(data) = common::require_shared("pipelined_stream_answers_as_the_unpipelined_path_in_order") else {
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
    let ahead_before = metric("farsight_depth_ahead_total");
    // Adaptive: the learner is asked at each frame's detection, so its decisions depend on the
    // frames before; the stream sends ahead of the answers (two requests buffered).
    let streamed = common::rt().block_on(async {
        let mut client = farsight::serve::client::perception(&server().url(), &Default::default())
            .await
            .unwrap();
        replay::replay_mode(&mut client, &source, &ids, Mode::Adaptive, &opts, |_| {})
            .await
            .unwrap()
    });
    let ahead = metric("farsight_depth_ahead_total") - ahead_before;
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
    let mut far_frames = 0;
    let mut same_decision = 0;
    for ((s, l), id) in streamed.iter().zip(&local).zip(&ids) {
        assert_eq!((&s.frame_id, &l.frame_id), (id, id), "answers in order");
        // The gate weighs the far pass's measured time, which differs between two runs by a
        // little: the same phase, a threshold within 10 %, and where both made the same
        // decision, the same answer.
        let (sl, ll) = (s.learner.as_ref().unwrap(), l.learner.as_ref().unwrap());
        assert_eq!(sl.phase, ll.phase, "frame {id}");
        assert!(
            (sl.threshold - ll.threshold).abs() <= 0.1 * ll.threshold.abs().max(1e-3),
            "frame {id}: {sl:?} vs {ll:?}"
        );
        let on = |r: &farsight::eval::record::FrameRecord| r.decision.as_ref().map(|d| d.sr_on);
        if on(s) == on(l) {
            same_decision += 1;
            assert_eq!(s.detections, l.detections, "frame {id}");
            assert_eq!(
                s.tiles.iter().map(|t| (t.x, t.y, t.width, t.height, t.scale)).collect::<Vec<_>>(),
                l.tiles.iter().map(|t| (t.x, t.y, t.width, t.height, t.scale)).collect::<Vec<_>>(),
                "frame {id}"
            );
        }
        assert!(
            s.timings.stereo > 0.0 && s.timings.total >= s.timings.stereo,
            "frame {id}: {:?}",
            s.timings
        );
        far_frames += usize::from(!s.tiles.is_empty());
    }
    assert!(same_decision >= 18, "the gate decided alike on only {same_decision} of 20 frames");
    assert!(local.iter().any(|f| !f.detections.is_empty()));
    eprintln!("{far_frames} of 20 frames with far crops; {ahead} frames with depth computed ahead");
    // Every frame but the first arrives while the one before it is in detection.
    assert!(ahead >= 10.0, "only {ahead} of 20 frames had their depth computed ahead");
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
    // waited in the transport behind its stream's frames in the server).
    let template = load::synthetic_request(1242, 375, "flood", "near").unwrap();
    let raw = |img: &Option<pb::Image>| {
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
                width: 1242,
                height: 375,
                stride: 0,
                format: pb::PixelFormat::Bgr8 as i32,
                data: bytes,
            })),
        }
    };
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
    let (mut served, mut stale, mut waited) = (0, 0, 0);
    for got in &answers {
        let ids: Vec<String> = got.iter().map(|(id, _)| id.clone()).collect();
        let want: Vec<String> = (0..FRAMES).map(|i| format!("{i:03}")).collect();
        assert_eq!(ids, want, "every frame answered once, in order");
        for (i, (_, skipped)) in got.iter().enumerate() {
            match skipped.as_str() {
                "" => served += 1,
                "arrived_stale" => stale += 1,
                "queue_wait" => waited += 1,
                other => panic!("frame {i}: skipped {other:?}"),
            }
            if i % 4 != 0 {
                assert_eq!(skipped, "arrived_stale", "frame {i} is an hour old");
            }
        }
    }
    eprintln!(
        "flood: {served} served, {stale} arrived_stale, {waited} queue_wait; peaks: {inflight} in flight, queue {queue}, \
         RSS {rss_before:.0} -> {rss_peak:.0} MiB"
    );
    assert!(stale >= STREAMS * FRAMES * 3 / 4);
    assert!(served >= STREAMS, "the worker served only {served} frames");
    // At most two frames of each stream in the server, the queue within server.queue_depth.
    assert!(inflight <= (2 * STREAMS) as f64, "{inflight} requests in flight");
    assert!(queue <= 4.0, "queue depth {queue}");
    assert!(rss_peak - rss_before < 400.0, "memory grew by {:.0} MiB", rss_peak - rss_before);
    assert_eq!(metric("farsight_inflight_requests"), 0.0);
}

#[test]
fn bad_frames_on_the_pipelined_path_end_the_stream_after_the_answers_before_them() {
    let _one = one_at_a_time();
    let server = server();
    let rt = common::rt();
    let good = |id: &str| {
        let mut r = load::synthetic_request(320, 96, "stream-bad", "near").unwrap();
        r.frame_id = id.into();
        r
    };
    // Each bad frame arrives while the good one before it is in detection: its depth step (on
    // the depth thread) refuses it, and the stream ends with that status after the good answer.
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
        for (bad, field) in [(corrupt, "left"), (narrow, "left"), (unequal, "right"), (bad_raw, "right")] {
            let name = bad.frame_id.clone();
            let reqs = vec![good("a"), good("b"), bad, good("never")];
            let mut s = c.detect_stream(tokio_stream::iter(reqs)).await.unwrap().into_inner();
            let mut ok = Vec::new();
            let status = loop {
                match s.message().await {
                    Ok(Some(r)) => ok.push(r.frame_id),
                    Ok(None) => panic!("{name}: the stream ended without an error"),
                    Err(st) => break st,
                }
            };
            assert_eq!(ok, ["a", "b"], "{name}: the answers before the bad frame, in order");
            assert_eq!(status.code(), tonic::Code::InvalidArgument, "{name}: {status:?}");
            assert!(status.message().starts_with(field), "{name}: {:?}", status.message());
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
