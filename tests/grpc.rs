//! The sidecar over real sockets: a real server on ephemeral loopback ports, a real tonic client.

mod common;

use std::io::{Read, Write};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::Duration;

use farsight::proto::v1 as pb;
use pb::perception_client::PerceptionClient;
use tonic::Code;

fn server() -> &'static common::TestServer {
    static S: OnceLock<common::TestServer> = OnceLock::new();
    S.get_or_init(|| common::TestServer::start(common::config()))
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap()
}

async fn client(url: String) -> PerceptionClient<tonic::transport::Channel> {
    PerceptionClient::connect(url)
        .await
        .unwrap()
        .max_encoding_message_size(256 << 20)
        .max_decoding_message_size(256 << 20)
}

/// A tiny HTTP/1.1 client (requests close the connection).
fn http(addr: std::net::SocketAddr, method: &str, path: &str, content_type: Option<&str>, body: &[u8]) -> (u16, String) {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    let mut head = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    if let Some(ct) = content_type {
        head.push_str(&format!("Content-Type: {ct}\r\n"));
    }
    head.push_str("\r\n");
    s.write_all(head.as_bytes()).unwrap();
    s.write_all(body).unwrap();
    let mut out = Vec::new();
    s.read_to_end(&mut out).unwrap();
    let text = String::from_utf8_lossy(&out).to_string();
    let code = text.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
    let body = text.split_once("\r\n\r\n").map(|(_, b)| b.to_string()).unwrap_or_default();
    (code, body)
}

/// Prometheus text: the value of the first sample whose name and labels contain `needle`.
fn metric(text: &str, name: &str, labels: &[&str]) -> f64 {
    text.lines()
        .filter(|l| !l.starts_with('#') && l.starts_with(name))
        .filter(|l| labels.iter().all(|lb| l.contains(lb)))
        .filter_map(|l| l.rsplit_once(' ').and_then(|(_, v)| v.parse::<f64>().ok()))
        .next()
        .unwrap_or(0.0)
}

#[test]
fn detect_returns_what_farsight_detect_prints() {
    let Some(data) = common::require_shared("detect_returns_what_farsight_detect_prints") else {
        return;
    };
    let kitti = data.join("kitti/object");
    let req = common::kitti_request(&kitti, "000107", "test-cam", "dynamic");
    let resp = rt().block_on(async { client(server().url()).await.detect(req).await.unwrap().into_inner() });
    let out = Command::new(env!("CARGO_BIN_EXE_farsight"))
        .args([
            "detect",
            "--kitti",
            kitti.to_str().unwrap(),
            "--frame",
            "000107",
            "--mode",
            "dynamic",
        ])
        .output()
        .unwrap();
    assert!(out.status.success());
    let cli: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let cli_dets = cli["detections"].as_array().unwrap();
    assert_eq!(resp.frame_id, "000107");
    assert_eq!(resp.mode, "dynamic");
    assert_eq!(
        resp.detections.len(),
        cli_dets.len(),
        "grpc {:?}\ncli {cli_dets:?}",
        resp.detections
    );
    for (g, c) in resp.detections.iter().zip(cli_dets) {
        let b = g.r#box.unwrap();
        let cb: Vec<f64> = c["box"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        for (x, y) in [b.x1, b.y1, b.x2, b.y2].iter().zip(&cb) {
            assert!((f64::from(*x) - y).abs() < 0.02, "{b:?} vs {cb:?}");
        }
        assert_eq!(g.class_name, c["class"].as_str().unwrap());
        assert!((f64::from(g.score) - c["score"].as_f64().unwrap()).abs() < 1e-3);
        assert!((f64::from(g.distance_m.unwrap()) - c["distance_m"].as_f64().unwrap()).abs() < 0.02);
        assert_eq!(
            if g.branch == pb::Branch::Far as i32 { "far" } else { "near" },
            c["branch"].as_str().unwrap()
        );
    }
    assert_eq!(resp.tiles.len(), cli["tiles"].as_array().unwrap().len());
    assert!(resp.timings.unwrap().total_ms > 0.0);
}

#[test]
fn detect_stream_answers_every_frame_in_order() {
    let Some(data) = common::require_shared("detect_stream_answers_every_frame_in_order") else {
        return;
    };
    let kitti = data.join("kitti/object");
    let ids = ["000003", "000107", "000005", "000001", "000013"];
    let reqs: Vec<pb::DetectRequest> = ids
        .iter()
        .map(|id| common::kitti_request(&kitti, id, "stream-cam", "baseline"))
        .collect();
    let got: Vec<String> = rt().block_on(async {
        let mut c = client(server().url()).await;
        let mut s = c.detect_stream(tokio_stream::iter(reqs)).await.unwrap().into_inner();
        let mut out = Vec::new();
        while let Some(r) = s.message().await.unwrap() {
            out.push(r.frame_id);
        }
        out
    });
    assert_eq!(got, ids);
}

#[test]
fn health_and_reflection_answer() {
    let s = server();
    rt().block_on(async {
        let ch = tonic::transport::Channel::from_shared(s.url()).unwrap().connect().await.unwrap();
        let mut h = tonic_health::pb::health_client::HealthClient::new(ch.clone());
        for svc in ["farsight.v1.Perception", ""] {
            let r = h
                .check(tonic_health::pb::HealthCheckRequest { service: svc.into() })
                .await
                .unwrap()
                .into_inner();
            assert_eq!(
                r.status,
                tonic_health::pb::health_check_response::ServingStatus::Serving as i32,
                "{svc:?}"
            );
        }
        use tonic_reflection::pb::v1::{
            server_reflection_client::ServerReflectionClient, server_reflection_request::MessageRequest,
            server_reflection_response::MessageResponse, ServerReflectionRequest,
        };
        let mut refl = ServerReflectionClient::new(ch);
        let req = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut resp = refl
            .server_reflection_info(tokio_stream::iter(vec![req]))
            .await
            .unwrap()
            .into_inner();
        let msg = resp.message().await.unwrap().unwrap();
        let Some(MessageResponse::ListServicesResponse(list)) = msg.message_response else {
            panic!("{msg:?}")
        };
        let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
        assert!(names.contains(&"farsight.v1.Perception".to_string()), "{names:?}");
        assert!(names.contains(&"grpc.health.v1.Health".to_string()), "{names:?}");
    });
    let (code, body) = http(s.http, "GET", "/healthz", None, b"");
    assert_eq!((code, body.trim()), (200, "ok"));
    assert_eq!(http(s.http, "GET", "/readyz", None, b"").0, 200);
}

#[test]
fn metrics_parse_and_move_with_traffic() {
    let Some(data) = common::require_shared("metrics_parse_and_move_with_traffic") else {
        return;
    };
    let s = server();
    let (code, before) = http(s.http, "GET", "/metrics", None, b"");
    assert_eq!(code, 200);
    let req = common::kitti_request(&data.join("kitti/object"), "000107", "metrics-cam", "dynamic");
    rt().block_on(async { client(s.url()).await.detect(req).await.unwrap() });
    let (_, after) = http(s.http, "GET", "/metrics", None, b"");
    // Every sample line parses as `name{labels} value`.
    for l in after.lines().filter(|l| !l.starts_with('#') && !l.trim().is_empty()) {
        let (_, v) = l.rsplit_once(' ').unwrap_or_else(|| panic!("bad line {l}"));
        v.parse::<f64>().unwrap_or_else(|_| panic!("bad value in {l}"));
    }
    let cam = "camera=\"metrics-cam\"";
    assert_eq!(metric(&before, "farsight_frames_total", &[cam]), 0.0);
    assert_eq!(metric(&after, "farsight_frames_total", &[cam, "mode=\"dynamic\""]), 1.0);
    assert_eq!(metric(&after, "farsight_sr_activations_total", &[cam]), 1.0);
    assert_eq!(metric(&after, "farsight_sr_activation_ratio", &[cam]), 1.0);
    assert!(
        metric(&after, "farsight_requests_total", &["rpc=\"Detect\"", "code=\"OK\""])
            > metric(&before, "farsight_requests_total", &["rpc=\"Detect\"", "code=\"OK\""])
    );
    assert!(metric(&after, "farsight_frame_duration_seconds_count", &[]) >= 1.0);
    assert!(metric(&after, "farsight_stage_duration_seconds_count", &["stage=\"sr\""]) >= 1.0);
    assert!(metric(&after, "farsight_detections_total", &["branch=\"far\""]) >= 1.0);
    for name in ["farsight_sr_tiles_count", "farsight_inflight_requests", "farsight_queue_depth"] {
        assert!(after.contains(name), "{name} missing");
    }
}

fn png_bytes(w: i32, h: i32) -> Vec<u8> {
    use opencv::core::{Mat, Scalar, Vector, VectorToVec, CV_8UC3};
    let m = Mat::new_rows_cols_with_default(h, w, CV_8UC3, Scalar::all(80.0)).unwrap();
    let mut buf = Vector::<u8>::new();
    opencv::imgcodecs::imencode(".png", &m, &mut buf, &Vector::new()).unwrap();
    buf.to_vec()
}

fn valid_request() -> pb::DetectRequest {
    pb::DetectRequest {
        camera_id: "invalid-cam".into(),
        frame_id: "f".into(),
        left: Some(pb::Image {
            data: Some(pb::image::Data::Encoded(png_bytes(64, 48))),
        }),
        right: Some(pb::Image {
            data: Some(pb::image::Data::Encoded(png_bytes(64, 48))),
        }),
        depth: None,
        calibration: Some(pb::Calibration {
            fx: 700.0,
            fy: 700.0,
            cx: 32.0,
            cy: 24.0,
            baseline_m: 0.5,
            ..Default::default()
        }),
        options: Some(pb::DetectOptions {
            mode: "baseline".into(),
            ..Default::default()
        }),
        capture_time_unix_ns: 0,
        ..Default::default()
    }
}

#[test]
fn each_invalid_field_gets_invalid_argument() {
    let s = server();
    let mut cases: Vec<(&str, pb::DetectRequest)> = Vec::new();
    let mut r = valid_request();
    r.left = None;
    cases.push(("left", r));
    let mut r = valid_request();
    r.right = None;
    cases.push(("right/depth", r));
    let mut r = valid_request();
    r.depth = Some(pb::Depth {
        data: Some(pb::depth::Data::PngU16(vec![1, 2, 3])),
    });
    cases.push(("right/depth", r));
    let mut r = valid_request();
    r.left = Some(pb::Image {
        data: Some(pb::image::Data::Encoded(b"not an image".to_vec())),
    });
    cases.push(("left", r));
    let mut r = valid_request();
    r.right = Some(pb::Image {
        data: Some(pb::image::Data::Encoded(png_bytes(32, 48))),
    });
    cases.push(("right", r));
    for (field, v) in [("fx", 0.0), ("fy", -1.0), ("baseline_m", f64::NAN), ("fx", f64::INFINITY)] {
        let mut r = valid_request();
        let c = r.calibration.as_mut().unwrap();
        match field {
            "fx" => c.fx = v,
            "fy" => c.fy = v,
            _ => c.baseline_m = v,
        }
        cases.push((
            if field == "fx" {
                "calibration.fx"
            } else if field == "fy" {
                "calibration.fy"
            } else {
                "calibration.baseline_m"
            },
            r,
        ));
    }
    let mut r = valid_request();
    r.calibration = None;
    cases.push(("calibration", r));
    let mut r = valid_request();
    r.calibration.as_mut().unwrap().cx = 500.0;
    cases.push(("calibration.cx", r));
    let mut r = valid_request();
    r.options.as_mut().unwrap().mode = "magic".into();
    cases.push(("options.mode", r));
    let mut r = valid_request();
    r.options.as_mut().unwrap().classes = vec!["unicorn".into()];
    cases.push(("options.classes", r));
    let mut r = valid_request();
    r.options.as_mut().unwrap().min_score = -0.5;
    cases.push(("options.min_score", r));
    let mut r = valid_request();
    r.camera_id = "c".repeat(500);
    cases.push(("camera_id", r));
    let mut r = valid_request();
    r.left = Some(pb::Image {
        data: Some(pb::image::Data::Raw(pb::RawImage {
            width: 64,
            height: 48,
            stride: 0,
            format: pb::PixelFormat::Bgr8 as i32,
            data: vec![0; 100],
        })),
    });
    cases.push(("left", r));
    let mut r = valid_request();
    r.right = None;
    r.depth = Some(pb::Depth {
        data: Some(pb::depth::Data::RawF32(pb::RawDepth {
            width: 10,
            height: 10,
            data: vec![0; 400],
        })),
    });
    cases.push(("depth", r));
    rt().block_on(async {
        let mut c = client(s.url()).await;
        for (field, req) in cases {
            let err = c.detect(req).await.expect_err(field);
            assert_eq!(err.code(), Code::InvalidArgument, "{field}: {err:?}");
            assert!(err.message().contains(field), "{field}: message {:?}", err.message());
        }
    });
}

#[test]
fn http_detect_answers_the_cli_json_and_rejects_bad_forms() {
    let Some(data) = common::require_shared("http_detect_answers_the_cli_json_and_rejects_bad_forms") else {
        return;
    };
    let s = server();
    let dir = data.join("kitti/object");
    let c = farsight::eval::kitti::KittiDir::new(&dir).calib("000107").unwrap().calibration();
    let boundary = "farsightboundary42";
    let mut body = Vec::new();
    let mut part = |name: &str, file: bool, data: &[u8]| {
        body.extend_from_slice(format!("--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"").as_bytes());
        if file {
            body.extend_from_slice(format!("; filename=\"{name}.png\"\r\nContent-Type: image/png").as_bytes());
        }
        body.extend_from_slice(b"\r\n\r\n");
        body.extend_from_slice(data);
        body.extend_from_slice(b"\r\n");
    };
    part("left", true, &std::fs::read(dir.join("image_2/000107.png")).unwrap());
    part("right", true, &std::fs::read(dir.join("image_3/000107.png")).unwrap());
    for (k, v) in [("fx", c.fx), ("fy", c.fy), ("cx", c.cx), ("cy", c.cy), ("baseline_m", c.baseline_m)] {
        part(k, false, v.to_string().as_bytes());
    }
    part("mode", false, b"dynamic");
    part("frame_id", false, b"000107");
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    let ct = format!("multipart/form-data; boundary={boundary}");
    let (code, text) = http(s.http, "POST", "/v1/detect", Some(&ct), &body);
    assert_eq!(code, 200, "{text}");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["frame"], "000107");
    assert_eq!(v["mode"], "dynamic");
    assert!(!v["detections"].as_array().unwrap().is_empty());
    assert!(v["timings_ms"]["total"].is_number());

    // Missing parts, wrong content type.
    let only_left =
        format!("--{boundary}\r\nContent-Disposition: form-data; name=\"left\"; filename=\"l.png\"\r\n\r\nxx\r\n--{boundary}--\r\n");
    let (code, text) = http(s.http, "POST", "/v1/detect", Some(&ct), only_left.as_bytes());
    assert_eq!(code, 400, "{text}");
    assert!(text.contains("right/depth"), "{text}");
    let (code, text) = http(s.http, "POST", "/v1/detect", Some("application/json"), b"{}");
    assert_eq!(code, 400, "{text}");
    assert!(text.contains("multipart"), "{text}");
}

/// A second server with one worker, a one-slot queue and a 3 MiB message limit.
fn small_server() -> common::TestServer {
    let mut cfg = common::config();
    cfg.server.workers = 1;
    cfg.server.queue_depth = 1;
    cfg.server.max_message_bytes = 3 << 20;
    common::TestServer::start(cfg)
}

#[test]
fn oversized_messages_full_queues_and_expired_deadlines() {
    let Some(data) = common::require_shared("oversized_messages_full_queues_and_expired_deadlines") else {
        return;
    };
    let s = small_server();
    let kitti = data.join("kitti/object");
    rt().block_on(async {
        let mut c = client(s.url()).await;
        // Oversized: 4 MiB of left image against a 3 MiB limit.
        let mut r = valid_request();
        r.left = Some(pb::Image {
            data: Some(pb::image::Data::Encoded(vec![7u8; 4 << 20])),
        });
        let err = c.detect(r).await.unwrap_err();
        assert_eq!(err.code(), Code::ResourceExhausted, "{err:?}");

        // Expired deadline: 50 ms for a dynamic-mode frame (150-250 ms of work on 2 cores). A tonic `Channel` starts its own
        // timer from the `grpc-timeout` header and would race the server to answer CANCELLED locally, so this call
        // goes through a plain HTTP/2 client: what comes back is the server's answer.
        let h2 = hyper_util::client::legacy::Client::builder(hyper_util::rt::TokioExecutor::new())
            .http2_only(true)
            .build_http::<tonic::body::Body>();
        let mut raw = PerceptionClient::with_origin(h2, s.url().parse().unwrap()).max_decoding_message_size(256 << 20);
        let mut req = tonic::Request::new(common::kitti_request(&kitti, "000107", "deadline-cam", "dynamic"));
        req.metadata_mut().insert("grpc-timeout", "50m".parse().unwrap());
        let err = raw.detect(req).await.unwrap_err();
        assert_eq!(err.code(), Code::DeadlineExceeded, "{err:?}");

        // Full queue: one worker, one slot, six concurrent frames.
        let req = common::kitti_request(&kitti, "000107", "queue-cam", "dynamic");
        let mut set = tokio::task::JoinSet::new();
        for _ in 0..6 {
            let mut c = c.clone();
            let r = req.clone();
            set.spawn(async move { c.detect(r).await });
        }
        let results = set.join_all().await;
        let exhausted = results
            .iter()
            .filter(|r| matches!(r, Err(e) if e.code() == Code::ResourceExhausted))
            .count();
        let ok = results.iter().filter(|r| r.is_ok()).count();
        assert!(exhausted >= 1 && ok >= 1, "ok {ok}, exhausted {exhausted}: {results:?}");
        assert_eq!(ok + exhausted, 6, "{results:?}");
    });
}

#[test]
fn sigterm_during_a_stream_finishes_cleanly() {
    let Some(data) = common::require_shared("sigterm_during_a_stream_finishes_cleanly") else {
        return;
    };
    let kitti = data.join("kitti/object");
    let mut child = Command::new(env!("CARGO_BIN_EXE_farsight"))
        .args([
            "serve",
            "--grpc-addr",
            "127.0.0.1:0",
            "--http-addr",
            "127.0.0.1:0",
            "--db",
            common::temp_db().to_str().unwrap(),
        ])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
    std::io::BufRead::read_line(&mut out, &mut line).unwrap();
    let grpc = line
        .split_whitespace()
        .find_map(|w| w.strip_prefix("grpc="))
        .unwrap_or_else(|| panic!("no address in {line:?}"))
        .to_string();
    let pid = child.id().to_string();
    let (answered, end) = rt().block_on(async {
        let mut c = client(format!("http://{grpc}")).await;
        let (tx, rx) = tokio::sync::mpsc::channel(8);
        let mut s = c
            .detect_stream(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        tx.send(common::kitti_request(&kitti, "000107", "term-cam", "dynamic"))
            .await
            .unwrap();
        let first = s.message().await.unwrap().unwrap();
        assert_eq!(first.frame_id, "000107");
        // SIGTERM while the stream is open and a second frame is in flight.
        tx.send(common::kitti_request(&kitti, "000003", "term-cam", "dynamic"))
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert!(Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
        let mut answered = vec![first.frame_id];
        let end = loop {
            match s.message().await {
                Ok(Some(r)) => answered.push(r.frame_id),
                Ok(None) => break Code::Ok,
                Err(e) => break e.code(),
            }
        };
        drop(tx);
        (answered, end)
    });
    // The in-flight frame is answered or the stream ends with UNAVAILABLE — never a broken response.
    assert!(answered.len() <= 2 && answered[0] == "000107", "{answered:?}");
    assert!(matches!(end, Code::Ok | Code::Unavailable), "{end:?}");
    let start = std::time::Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        assert!(start.elapsed() < Duration::from_secs(30), "server did not exit after SIGTERM");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "exit {status:?}");
}
