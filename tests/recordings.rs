//! Recorded drives in and out (docs/RECORDINGS.md), on files made by third-party writers from the
//! real stereo pairs of KITTI odometry sequence 00 (tests/recordings/mcap_tool.py in the
//! set-up's venv: PyPI mcap + mcap-ros2-support, foxglove-sdk; Debian's ffmpeg/libx265), and
//! outputs read back with the Python mcap reader and foxglove-schemas-protobuf:
//!
//! * a ROS 2 stereo bag replayed through a real `farsight serve` with `--out-mcap`, while a
//!   WebSocket client on the server's `--foxglove-addr` receives the annotations of a frame it sent;
//! * the same bag in process (`farsight eval --mcap`, one run shared by the tests) gives the same
//!   detections, and so does a Foxglove-schema recording; an H.265 recording is compared with the
//!   PNG originals (6 pairs; `FARSIGHT_RECORDING_PAIRS=20` for the figure in docs/RECORDINGS.md);
//! * bad input: truncated, one camera, mismatched stamps, unknown encoding, missing calibration;
//!   RGB-D depth topics (32FC1, 16UC1).

mod common;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use std::sync::{Mutex, OnceLock};

use farsight::recordings::mcap_in::{McapOptions, Recording};
use farsight::recordings::{RecordedFrame, Second};

const SEQ: &str = "kitti/odometry/sequences/00";
const BASE_NS: u64 = 1_700_000_000 * 1_000_000_000;

/// Pairs of the sequence in the adaptive runs: 6 by default (the test budget);
/// `FARSIGHT_RECORDING_PAIRS=20` runs all 20 (docs/RECORDINGS.md quotes the H.265 figure of that run).
fn run_pairs() -> usize {
    std::env::var("FARSIGHT_RECORDING_PAIRS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(6usize)
        .clamp(4, 20)
}

fn python() -> PathBuf {
    let p = farsight::inference::cache_dir().join("venv-mcap/bin/python");
    assert!(p.is_file(), "{} missing — run deploy/setup.sh (deploy/mcap-tools.sh)", p.display());
    p
}

fn tool() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/recordings/mcap_tool.py")
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("farsight-rec-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs the Python tool; returns its stdout.
fn run_tool(args: &[&str]) -> String {
    let out = Command::new(python()).arg(tool()).args(args).output().unwrap();
    assert!(
        out.status.success(),
        "mcap_tool.py {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// Writes a recording of the sequence's first `frames` pairs.
fn make(kind: &str, seq: &Path, out: &Path, frames: usize, extra: &[&str]) {
    let n = frames.to_string();
    let mut args = vec![kind, seq.to_str().unwrap(), out.to_str().unwrap(), "--frames", &n];
    args.extend_from_slice(extra);
    run_tool(&args);
}

/// An annotated output as the Python reader sees it.
fn read_back(file: &Path) -> serde_json::Value {
    serde_json::from_str(&run_tool(&["read", file.to_str().unwrap()])).unwrap()
}

fn farsight(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_farsight")).args(args).output().unwrap()
}

fn ok(args: &[&str]) -> String {
    let out = farsight(args);
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "farsight {args:?} failed: {err}");
    err
}

/// A detection as the tests compare them: class, box, distance.
type Det = (String, [f64; 4], Option<f64>);

/// Per frame of an output: the detections' (class, box) lists.
fn detections(v: &serde_json::Value) -> Vec<(String, Vec<Det>)> {
    detections_of(v, None)
}

/// [`detections`] of one branch only (`near`, `far`) when given.
fn detections_of(v: &serde_json::Value, branch: Option<&str>) -> Vec<(String, Vec<Det>)> {
    v["detections"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            let dets = f["detections"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|d| branch.is_none_or(|b| d["branch"] == b))
                .map(|d| {
                    let b: Vec<f64> = d["box"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
                    (
                        d["class"].as_str().unwrap().to_string(),
                        [b[0], b[1], b[2], b[3]],
                        d["distance_m"].as_f64(),
                    )
                })
                .collect();
            (f["frame"].as_str().unwrap().to_string(), dets)
        })
        .collect()
}

/// The checks every annotated output of the sequence passes: one annotation per pair, log times
/// equal to the left image's, boxes and labels on frames with detections.
fn check_annotated(v: &serde_json::Value, left_topic: &str, pairs: usize, stamps: &[u64]) {
    let ch = &v["channels"];
    assert_eq!(ch["/farsight/annotations"]["schema"], "foxglove.ImageAnnotations", "{ch}");
    assert_eq!(ch["/farsight/annotations"]["count"], pairs as u64);
    assert_eq!(ch["/farsight/detections"]["count"], pairs as u64);
    assert_eq!(ch["/farsight/decision"]["count"], pairs as u64);
    assert_eq!(ch[left_topic]["count"], pairs as u64, "{ch}");
    let images: Vec<u64> = v["images"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| i["log_time"].as_u64().unwrap())
        .collect();
    let anns = v["annotations"].as_array().unwrap();
    let dets = v["detections"].as_array().unwrap();
    assert_eq!(anns.len(), pairs);
    let mut with_boxes = 0;
    for (i, (a, d)) in anns.iter().zip(dets).enumerate() {
        let t = a["log_time"].as_u64().unwrap();
        assert_eq!(t, images[i], "pair {i}: annotation log time != left image log time");
        assert_eq!(t, stamps[i], "pair {i}: log time != the recording's");
        assert_eq!(
            a["stamp_ns"].as_u64().unwrap(),
            stamps[i],
            "pair {i}: annotation stamp != left header stamp"
        );
        assert_eq!(d["log_time"].as_u64().unwrap(), t);
        assert_eq!(a["meta"]["frame_id"], d["frame"]);
        let n = d["detections"].as_array().unwrap().len();
        let tiles = d["tiles"].as_array().unwrap().len();
        assert_eq!(a["texts"].as_array().unwrap().len(), n, "pair {i}: one label per detection");
        assert_eq!(
            a["points"].as_u64().unwrap() as usize,
            n + tiles,
            "pair {i}: a box per detection and tile"
        );
        if n > 0 {
            with_boxes += 1;
            let label = a["texts"][0].as_str().unwrap();
            assert!(label.contains(" m"), "label {label:?} has class, score and distance");
            // A recording is a sequence: every detection is on a track, its id in the label.
            let track = &d["detections"][0]["track"];
            let id = track["id"]
                .as_u64()
                .unwrap_or_else(|| panic!("pair {i}: no track in {}", d["detections"][0]));
            assert!(label.contains(&format!(" #{id}")), "label {label:?} names track {id}");
        }
    }
    assert!(with_boxes >= pairs / 2, "only {with_boxes} of {pairs} frames have boxes");
}

/// Per frame of an output: the track id of each detection.
fn track_ids(v: &serde_json::Value) -> Vec<Vec<Option<u64>>> {
    v["detections"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            f["detections"]
                .as_array()
                .unwrap()
                .iter()
                .map(|d| d["track"]["id"].as_u64())
                .collect()
        })
        .collect()
}

/// The left header stamps the tool writes (times.txt on top of a fixed epoch).
fn stamps(seq: &Path, n: usize) -> Vec<u64> {
    std::fs::read_to_string(seq.join("times.txt"))
        .unwrap()
        .lines()
        .take(n)
        .map(|l| BASE_NS + (l.trim().parse::<f64>().unwrap() * 1e9).round() as u64)
        .collect()
}

/// The ROS 2 bag of the first `run_pairs()` pairs (PNG `CompressedImage`s): made once, shared by
/// the replay and the H.265 test.
struct PngBag {
    dir: PathBuf,
    bag: PathBuf,
    pairs: usize,
}

fn png_bag(seq: &Path) -> &'static PngBag {
    static BAG: OnceLock<PngBag> = OnceLock::new();
    BAG.get_or_init(|| {
        let pairs = run_pairs();
        let dir = tmpdir("png");
        let bag = dir.join("drive.mcap");
        make("ros2", seq, &bag, pairs, &[]);
        PngBag { dir, bag, pairs }
    })
}

/// The bag's in-process adaptive run (`farsight eval --mcap … --out-mcap`) as the Python reader
/// sees it: run once, compared against by both tests.
fn png_run(seq: &Path) -> &'static serde_json::Value {
    static RUN: OnceLock<serde_json::Value> = OnceLock::new();
    RUN.get_or_init(|| {
        let b = png_bag(seq);
        let local = b.dir.join("local.mcap");
        ok(&[
            "eval",
            "--mcap",
            b.bag.to_str().unwrap(),
            "--modes",
            "adaptive",
            "--camera-id",
            "mcap-replay",
            "--out-mcap",
            local.to_str().unwrap(),
        ]);
        let annotated = read_back(&local);
        check_annotated(&annotated, "/stereo/left/image_raw/compressed", b.pairs, &stamps(seq, b.pairs));
        annotated
    })
}

/// Called by each user of `png_bag` when done: the last one removes its folder.
fn png_bag_done(run: &PngBag) {
    static USERS: Mutex<usize> = Mutex::new(2);
    let mut left = USERS.lock().unwrap_or_else(|e| e.into_inner());
    *left -= 1;
    if *left == 0 {
        let _ = std::fs::remove_dir_all(&run.dir);
    }
}

/// A `farsight serve` child with the live view on; SIGKILLed on drop.
struct Served {
    child: std::process::Child,
    grpc: String,
    foxglove: String,
    _out: BufReader<std::process::ChildStdout>,
}

impl Served {
    fn start() -> Served {
        let db = common::temp_db();
        let mut child = Command::new(env!("CARGO_BIN_EXE_farsight"))
            .args([
                "serve",
                "--grpc-addr",
                "127.0.0.1:0",
                "--http-addr",
                "127.0.0.1:0",
                "--foxglove-addr",
                "127.0.0.1:0",
                "--db",
            ])
            .arg(&db)
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let mut out = BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        out.read_line(&mut line).unwrap();
        let field = |k: &str| line.split_whitespace().find_map(|w| w.strip_prefix(k)).map(str::to_string);
        let (Some(grpc), Some(foxglove)) = (field("grpc="), field("foxglove=")) else {
            let _ = child.kill();
            panic!("serve did not start: {line:?}");
        };
        Served {
            child,
            grpc: format!("http://{grpc}"),
            foxglove,
            _out: out,
        }
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A Foxglove WebSocket client (protocol `foxglove.sdk.v1`) subscribed to the annotations and
/// detections; collects `(topic, payload)` of the messages that arrive.
async fn live_client(addr: &str) -> (tokio::sync::mpsc::UnboundedReceiver<(String, Vec<u8>)>, tokio::task::JoinHandle<()>) {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    use tokio_tungstenite::tungstenite::Message;
    let mut req = format!("ws://{addr}").into_client_request().unwrap();
    req.headers_mut()
        .insert("sec-websocket-protocol", "foxglove.sdk.v1".parse().unwrap());
    let (mut ws, resp) = tokio_tungstenite::connect_async(req).await.unwrap();
    assert_eq!(resp.headers()["sec-websocket-protocol"], "foxglove.sdk.v1");
    // The advertisement of the channels, then subscriptions by id.
    let mut topics = std::collections::HashMap::new();
    while topics.len() < 2 {
        let Some(Ok(Message::Text(t))) = ws.next().await else { continue };
        let v: serde_json::Value = serde_json::from_str(&t).unwrap();
        if v["op"] == "advertise" {
            for c in v["channels"].as_array().unwrap() {
                let topic = c["topic"].as_str().unwrap().to_string();
                if topic == "/farsight/annotations" || topic == "/farsight/detections" {
                    topics.insert(topic, c["id"].as_u64().unwrap());
                }
            }
        }
    }
    let subs: Vec<(u32, String, u64)> = topics
        .iter()
        .enumerate()
        .map(|(i, (t, id))| (i as u32 + 1, t.clone(), *id))
        .collect();
    let msg = serde_json::json!({"op": "subscribe", "subscriptions": subs.iter().map(|(s, _, c)| serde_json::json!({"id": s, "channelId": c})).collect::<Vec<_>>()});
    ws.send(Message::Text(msg.to_string().into())).await.unwrap();
    let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
    let task = tokio::spawn(async move {
        while let Some(Ok(m)) = ws.next().await {
            if let Message::Binary(b) = m {
                // opcode 1 (message data), u32 subscription id, u64 log time, payload
                if b.len() >= 13 && b[0] == 1 {
                    let sub = u32::from_le_bytes([b[1], b[2], b[3], b[4]]);
                    if let Some((_, topic, _)) = subs.iter().find(|(s, _, _)| *s == sub) {
                        let _ = tx.send((topic.clone(), b[13..].to_vec()));
                    }
                }
            }
        }
    });
    (rx, task)
}

/// One frame of the sequence as a gRPC request.
fn probe_request(seq: &Path) -> farsight::proto::v1::DetectRequest {
    use farsight::proto::v1 as pb;
    let calib = farsight::eval::kitti::KittiCalib::parse("calib.txt", &std::fs::read_to_string(seq.join("calib.txt")).unwrap()).unwrap();
    let img = |dir: &str| pb::Image {
        data: Some(pb::image::Data::Encoded(std::fs::read(seq.join(dir).join("000000.png")).unwrap())),
    };
    pb::DetectRequest {
        camera_id: "live-probe".into(),
        frame_id: "probe-000000".into(),
        left: Some(img("image_2")),
        right: Some(img("image_3")),
        depth: None,
        calibration: Some(pb::Calibration::from(&calib.calibration())),
        options: Some(pb::DetectOptions {
            mode: "dynamic".into(),
            ..Default::default()
        }),
        capture_time_unix_ns: 0,
        ..Default::default()
    }
}

#[test]
fn ros2_bag_replays_through_the_sidecar_with_a_live_view_and_annotated_output() {
    let Some(data) = common::require_shared("ros2_bag_replays_through_the_sidecar_with_a_live_view_and_annotated_output") else {
        return;
    };
    let seq = data.join(SEQ);
    let dir = tmpdir("replay");
    let png = png_bag(&seq);
    let (bag, n) = (&png.bag, png.pairs);
    let server = Served::start();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();

    // The live view: a frame sent over gRPC comes back as annotations on the WebSocket.
    let (mut rx, task) = rt.block_on(live_client(&server.foxglove));
    let resp = rt.block_on(async {
        let mut c = farsight::serve::client::perception(&server.grpc, &Default::default())
            .await
            .unwrap();
        c.detect(probe_request(&seq)).await.unwrap().into_inner()
    });
    assert!(!resp.detections.is_empty(), "frame 000000 has cars");
    let (mut ann, mut det) = (None, None);
    rt.block_on(async {
        while ann.is_none() || det.is_none() {
            let (topic, payload) = tokio::time::timeout(std::time::Duration::from_secs(30), rx.recv())
                .await
                .unwrap()
                .unwrap();
            if topic == "/farsight/annotations" {
                ann = Some(<foxglove::messages::ImageAnnotations as prost::Message>::decode(payload.as_slice()).unwrap());
            } else {
                det = Some(serde_json::from_slice::<serde_json::Value>(&payload).unwrap());
            }
        }
    });
    let (ann, det) = (ann.unwrap(), det.unwrap());
    assert!(ann.metadata.iter().any(|kv| kv.key == "frame_id" && kv.value == "probe-000000"));
    assert_eq!(ann.texts.len(), resp.detections.len());
    assert_eq!(ann.points.len(), resp.detections.len() + resp.tiles.len());
    assert_eq!(det["frame"], "probe-000000");
    assert_eq!(det["detections"].as_array().unwrap().len(), resp.detections.len());

    // The bag through the sidecar's DetectStream, with the annotated MCAP written.
    let out = dir.join("report");
    let annotated = dir.join("annotated.mcap");
    let err = ok(&[
        "replay",
        "--mcap",
        bag.to_str().unwrap(),
        "--server",
        &server.grpc,
        "--modes",
        "adaptive",
        "--camera-id",
        "mcap-replay",
        "--out",
        out.to_str().unwrap(),
        "--out-mcap",
        annotated.to_str().unwrap(),
    ]);
    assert!(err.contains(&format!("mcap: {n} pairs processed, none skipped")), "{err}");
    assert!(
        err.contains("left /stereo/left/image_raw/compressed (/stereo/left/camera_info)"),
        "{err}"
    );
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["dataset"]["frames"], n);
    assert_eq!(report["dataset"]["layout"], "mcap (ros2)");
    let v = read_back(&annotated);
    check_annotated(&v, "/stereo/left/image_raw/compressed", n, &stamps(&seq, n));
    assert_eq!(
        v["channels"]["/stereo/left/image_raw/compressed"]["schema"],
        "sensor_msgs/msg/CompressedImage"
    );
    let decisions = v["decisions"].as_array().unwrap();
    assert!(decisions
        .iter()
        .all(|d| d["decision"]["phase"].is_string() && d["learner"]["threshold"].is_number()));

    // The live view saw the replayed frames too (n more annotations).
    let live = rt.block_on(async {
        let mut seen = 0;
        while let Ok(Some((topic, payload))) = tokio::time::timeout(std::time::Duration::from_secs(5), rx.recv()).await {
            if topic == "/farsight/annotations" {
                let a = <foxglove::messages::ImageAnnotations as prost::Message>::decode(payload.as_slice()).unwrap();
                seen += usize::from(a.metadata.iter().any(|kv| kv.key == "camera_id" && kv.value == "mcap-replay"));
            }
            if seen == n {
                break;
            }
        }
        seen
    });
    assert_eq!(live, n, "the live view publishes every replayed frame");
    task.abort();
    drop(server);

    // In process (the shared run): the same detections frame for frame.
    assert_eq!(
        detections(png_run(&seq)),
        detections(&v),
        "eval --mcap and replay --mcap give the same detections"
    );
    // … and the same tracks: the sidecar's DetectStream tracks with the recorded stamps.
    let ids = track_ids(&v);
    assert_eq!(track_ids(png_run(&seq)), ids, "eval --mcap and replay --mcap give the same tracks");
    let kept = ids.iter().skip(1).flatten().filter(|id| ids[0].contains(id)).count();
    assert!(kept >= 2, "tracks of the first pair go on: {ids:?}");
    png_bag_done(png);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Boxes of the same class overlapping by IoU ≥ 0.5, greedily.
fn matched(a: &[Det], b: &[Det]) -> Vec<(usize, usize)> {
    let iou = |p: &[f64; 4], q: &[f64; 4]| {
        let w = (p[2].min(q[2]) - p[0].max(q[0])).max(0.0);
        let h = (p[3].min(q[3]) - p[1].max(q[1])).max(0.0);
        let i = w * h;
        i / ((p[2] - p[0]) * (p[3] - p[1]) + (q[2] - q[0]) * (q[3] - q[1]) - i)
    };
    let mut used = vec![false; b.len()];
    let mut out = Vec::new();
    for (i, (ca, ba, _)) in a.iter().enumerate() {
        let best = b
            .iter()
            .enumerate()
            .filter(|(j, (cb, _, _))| !used[*j] && cb == ca)
            .map(|(j, (_, bb, _))| (j, iou(ba, bb)))
            .filter(|(_, v)| *v >= 0.5)
            .max_by(|x, y| x.1.total_cmp(&y.1));
        if let Some((j, _)) = best {
            used[j] = true;
            out.push((i, j));
        }
    }
    out
}

#[test]
fn foxglove_and_h265_recordings_run_in_process() {
    let Some(data) = common::require_shared("foxglove_and_h265_recordings_run_in_process") else {
        return;
    };
    let seq = data.join(SEQ);
    let dir = tmpdir("inprocess");
    // The PNG originals (the shared ROS 2 bag's run, started beside this test's own work) and the
    // same pairs as H.265 video at the encoder's defaults.
    let png_bag = png_bag(&seq);
    let n = png_bag.pairs;
    let png_eval = std::thread::spawn({
        let seq = seq.clone();
        move || {
            png_run(&seq);
        }
    });
    let video = dir.join("h265.mcap");
    let sizes: serde_json::Value = serde_json::from_str(&run_tool(&[
        "video",
        seq.to_str().unwrap(),
        video.to_str().unwrap(),
        "--frames",
        &n.to_string(),
        "--work",
        dir.join("work").to_str().unwrap(),
    ]))
    .unwrap();
    let out = dir.join("h265-out.mcap");
    ok(&[
        "eval",
        "--mcap",
        video.to_str().unwrap(),
        "--modes",
        "adaptive",
        "--camera-id",
        "mcap-replay",
        "--out-mcap",
        out.to_str().unwrap(),
    ]);
    let h265_run = read_back(&out);
    check_annotated(&h265_run, "/cam_left/video", n, &stamps(&seq, n));
    assert_eq!(h265_run["channels"]["/cam_left/video"]["schema"], "foxglove.CompressedVideo");

    // A Foxglove-schema recording (foxglove-sdk's writer) of the same pairs, fewer of them.
    let fox = dir.join("foxglove.mcap");
    make("foxglove", &seq, &fox, 2, &[]);
    let fox_out = dir.join("foxglove-out.mcap");
    let err = ok(&[
        "eval",
        "--mcap",
        fox.to_str().unwrap(),
        "--modes",
        "adaptive",
        "--camera-id",
        "mcap-replay",
        "--out-mcap",
        fox_out.to_str().unwrap(),
    ]);
    assert!(
        err.contains("left /cam_left/image (/cam_left/calibration), right /cam_right/image (/cam_right/calibration)"),
        "{err}"
    );

    // Against the PNG run.
    png_eval.join().expect("the PNG run");
    // The near branch's detections: it runs on every frame, while adaptive's gate may choose the
    // far pass differently in the two runs (its cost is measured time), which is not the codec.
    let (png, h265) = (detections_of(png_run(&seq), Some("near")), detections_of(&h265_run, Some("near")));
    let (mut n_png, mut n_h265, mut both, mut dz, mut nz) = (0, 0, 0, 0.0, 0);
    for ((_, a), (_, b)) in png.iter().zip(&h265) {
        n_png += a.len();
        n_h265 += b.len();
        for (i, j) in matched(a, b) {
            both += 1;
            if let (Some(x), Some(y)) = (a[i].2, b[j].2) {
                dz += (x - y).abs() / x;
                nz += 1;
            }
        }
    }
    let video_bytes = sizes["video_bytes"]["left"].as_u64().unwrap() + sizes["video_bytes"]["right"].as_u64().unwrap();
    eprintln!(
        "H.265 (libx265 defaults, CRF 28, {video_bytes} bytes vs {} PNG) vs PNG, adaptive's near branch, {n} pairs: {n_png} PNG detections, \
         {n_h265} H.265, {both} matched (IoU >= 0.5, same class): {:.0} % of PNG's kept, {} lost, {} new; \
         distance differs by {:.1} % on average over the matched",
        sizes["png_bytes"],
        100.0 * both as f64 / n_png.max(1) as f64,
        n_png - both,
        n_h265 - both,
        100.0 * dz / nz.max(1) as f64
    );
    assert!(n_png > n, "the PNG run finds the drive's cars: {n_png} in {n} pairs");
    assert!(both * 10 >= n_png * 6, "H.265 keeps most of the PNG detections: {both} of {n_png}");

    // The Foxglove recording's output.
    let v = read_back(&fox_out);
    check_annotated(&v, "/cam_left/image", 2, &stamps(&seq, 2));
    assert_eq!(
        detections_of(&v, Some("near")),
        png[..2].to_vec(),
        "the Foxglove recording gives the ROS bag's near-branch detections"
    );
    png_bag_done(png_bag);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Every pair of a recording, read without the pipeline.
fn pairs(file: &Path, o: McapOptions) -> (Vec<RecordedFrame>, farsight::recordings::mcap_in::PassSummary) {
    let rec = Recording::open(file, o).unwrap();
    let mut out = Vec::new();
    let s = rec
        .for_each(&mut |f| {
            out.push(f);
            true
        })
        .unwrap();
    (out, s)
}

#[test]
fn bad_recordings_are_reported_and_the_good_pairs_still_run() {
    let Some(data) = common::require_shared("bad_recordings_are_reported_and_the_good_pairs_still_run") else {
        return;
    };
    let seq = data.join(SEQ);
    let dir = tmpdir("bad");
    let file = |v: &str| dir.join(format!("{v}.mcap"));
    for v in [
        "normal",
        "mismatched",
        "unknown-encoding",
        "missing-calibration",
        "truncated",
        "one-camera",
    ] {
        make("ros2", &seq, &file(v), 4, &["--variant", v]);
    }
    make("ros2", &seq, &file("raw"), 2, &["--raw", "--variant", "unknown-encoding"]);
    let o = McapOptions::default;
    let line = |s: &farsight::recordings::mcap_in::PassSummary, reason: &str| {
        s.skips.lines().into_iter().find(|l| l.contains(reason)).unwrap_or_default()
    };

    // The stereo convention: fx, cx from P, baseline = -P_right[3] / P_right[0] ≈ 0.54 m.
    let (good, s) = pairs(&file("normal"), o());
    assert_eq!((good.len(), s.skips.total(), s.truncated.clone()), (4, 0, None));
    let c = good[0].calibration;
    assert!((c.fx - 718.856).abs() < 1e-6 && (c.cx - 607.1928).abs() < 1e-6, "{c:?}");
    assert!((c.baseline_m - (45.38225 + 337.2877) / 718.856).abs() < 1e-9, "{c:?}");
    assert!(good.iter().all(RecordedFrame::is_stereo));
    let frame = good[0].frame("t", 4096).unwrap();
    frame.validate(4096).unwrap();

    // Right stamps of pairs 2 and 3 are 40 ms late: 2 pairs, both sides of the others skipped.
    let (p, s) = pairs(&file("mismatched"), o());
    assert_eq!(p.len(), 2);
    assert_eq!(s.skips.counts["left image without a partner"], 2);
    assert_eq!(s.skips.counts["right image without a partner"], 2);
    assert!(line(&s, "left image without").contains("within 5 ms"), "{:?}", s.skips.lines());
    // A wider tolerance takes them.
    let (p, _) = pairs(
        &file("mismatched"),
        McapOptions {
            sync_tolerance_ms: 50.0,
            ..o()
        },
    );
    assert_eq!(p.len(), 4);

    // The right image of a skipped left has no partner left: counted too.
    let (p, s) = pairs(&file("unknown-encoding"), o());
    assert_eq!((p.len(), s.skips.counts["unknown image encoding"]), (3, 1));
    assert_eq!(s.skips.counts["right image without a partner"], 1);
    assert!(
        line(&s, "unknown image encoding").contains("format \"webp\""),
        "{:?}",
        s.skips.lines()
    );
    // sensor_msgs/msg/Image: bgr8 pairs run, the yuv422 one is skipped.
    let (p, s) = pairs(&file("raw"), o());
    assert_eq!((p.len(), s.skips.counts["unknown image encoding"]), (1, 1));
    assert!(
        line(&s, "unknown image encoding").contains("encoding \"yuv422\""),
        "{:?}",
        s.skips.lines()
    );
    p[0].frame("t", 4096).unwrap().validate(4096).unwrap();

    let (p, s) = pairs(&file("missing-calibration"), o());
    assert_eq!((p.len(), s.skips.counts["missing calibration"]), (2, 2));
    assert!(
        line(&s, "missing calibration").contains("no calibration on /stereo/left/camera_info before this frame"),
        "{:?}",
        s.skips.lines()
    );

    let (p, s) = pairs(&file("truncated"), o());
    assert!(!p.is_empty() && p.len() < 4, "{} pairs before the cut", p.len());
    assert!(s.truncated.as_deref().unwrap_or("").contains("truncated"), "{:?}", s.truncated);

    let e = Recording::open(&file("one-camera"), o()).unwrap_err().to_string();
    assert!(
        e.contains("only one camera: /stereo/left/image_raw/compressed has no right camera"),
        "{e}"
    );
    let e = Recording::open(
        &file("normal"),
        McapOptions {
            left_topic: Some("/nope".into()),
            ..o()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("--left-topic /nope: no such image or calibration topic"), "{e}");
    std::fs::write(file("garbage"), b"not an mcap file at all").unwrap();
    let e = Recording::open(&file("garbage"), o()).unwrap_err().to_string();
    assert!(e.contains("not an MCAP file"), "{e}");

    // Through the CLI: the messages, and the pairs that can run do (fast mode).
    let err = ok(&["eval", "--mcap", file("truncated").to_str().unwrap(), "--modes", "near"]);
    assert!(err.contains("warning: ") && err.contains("truncated"), "{err}");
    let err = ok(&["eval", "--mcap", file("mismatched").to_str().unwrap(), "--modes", "near"]);
    assert!(err.contains("mcap: 2 pairs processed, 4 messages skipped:"), "{err}");
    assert!(err.contains("skipped 2 × left image without a partner"), "{err}");
    let out = farsight(&["eval", "--mcap", file("one-camera").to_str().unwrap(), "--modes", "near"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.starts_with("error: --mcap ") && err.contains("only one camera"),
        "{err}"
    );
    let out = farsight(&["eval", "--mcap", file("normal").to_str().unwrap(), "--out-mcap", "/tmp/x.mcap"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--out-mcap: annotates one mode"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn depth_topics_give_rgbd_pairs() {
    let Some(data) = common::require_shared("depth_topics_give_rgbd_pairs") else {
        return;
    };
    let seq = data.join(SEQ);
    let dir = tmpdir("rgbd");
    for v in ["rgbd32", "rgbd16"] {
        let f = dir.join(format!("{v}.mcap"));
        make("ros2", &seq, &f, 2, &["--variant", v]);
        let e = Recording::open(&f, McapOptions::default()).unwrap_err().to_string();
        assert!(e.contains("needs --depth-baseline-m"), "{e}");
        let (p, s) = pairs(
            &f,
            McapOptions {
                depth_baseline_m: Some(0.05),
                ..McapOptions::default()
            },
        );
        assert_eq!((p.len(), s.skips.total()), (2, 0), "{v}: {:?}", s.skips);
        let Second::Depth(d) = &p[0].second else { panic!("{v}: not RGB-D") };
        assert!(d.metres.iter().all(|&z| (z - 30.0).abs() < 1e-4), "{v}: 30 m everywhere");
        assert_eq!(p[0].calibration.baseline_m, 0.05);
        p[0].frame("t", 4096).unwrap().validate(4096).unwrap();
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn calibrations_after_their_images_pair_every_frame() {
    let Some(data) = common::require_shared("calibrations_after_their_images_pair_every_frame") else {
        return;
    };
    let seq = data.join(SEQ);
    let dir = tmpdir("info-after");
    // Each image followed by its CameraInfo of the same stamp (as camera drivers publish them):
    // every pair takes the calibration of its own stamp, the first one too.
    let bag = dir.join("info-after.mcap");
    make("ros2", &seq, &bag, 20, &["--variant", "info-after"]);
    let (p, s) = pairs(&bag, McapOptions::default());
    assert_eq!((p.len(), s.skips.total()), (20, 0), "{:?}", s.skips.lines());
    let normal = dir.join("normal.mcap");
    make("ros2", &seq, &normal, 2, &[]);
    let (q, _) = pairs(&normal, McapOptions::default());
    assert_eq!(p[0].calibration, q[0].calibration);
    // 20 pairs in, 20 annotated frames out.
    let out = dir.join("annotated.mcap");
    let err = ok(&[
        "eval",
        "--mcap",
        bag.to_str().unwrap(),
        "--modes",
        "near",
        "--out-mcap",
        out.to_str().unwrap(),
    ]);
    assert!(err.contains("mcap: 20 pairs processed, none skipped"), "{err}");
    assert!(err.contains("wrote 20 annotated frames"), "{err}");
    let v = read_back(&out);
    assert_eq!(v["channels"]["/farsight/annotations"]["count"], 20);
    let _ = std::fs::remove_dir_all(&dir);
}
