//! The tools people already run, against a real `farsight serve` child: the stock grpcurl 1.8.6
//! binary (installed by deploy/python-client.sh) lists and describes the service through
//! reflection and calls Detect from JSON; Python's grpcio-reflection lists it over v1alpha; and
//! the server's log, written to a file, is plain text (no escape codes) or, with
//! `log.format = "json"`, one JSON object per line whose frame lines carry the frame's ids.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use base64::Engine as _;
use common::Served;

fn serve(db: &Path, env: &[(&str, &str)]) -> Served {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_farsight"));
    cmd.args(["serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--db"])
        .arg(db)
        .env_remove("RUST_LOG")
        .env_remove("NO_COLOR")
        .env("FARSIGHT__SERVER__WORKERS", "1")
        .stdin(Stdio::null());
    for (k, v) in env {
        cmd.env(k, v);
    }
    Served::start(cmd, db.with_extension("log"))
}

/// The grpcurl binary from the set-up's cache.
fn grpcurl() -> PathBuf {
    common::cached("tools/grpcurl-1.8.6/grpcurl")
}

fn run(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{cmd:?}: {}\nstdout: {}\nstderr: {}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// A small real stereo pair: the same 640×256 window of KITTI 000107's left and right views
/// (JPEG), and the calibration moved by the window's offset.
fn small_pair(data: &Path) -> (Vec<u8>, Vec<u8>, farsight::frame::Calibration) {
    use opencv::core::{Rect, Vector, VectorToVec};
    use opencv::imgcodecs;
    let dir = data.join("kitti/object");
    let (x0, y0) = (300, 100);
    let crop = |view: &str| {
        let path = dir.join(view).join("000107.png");
        let m = imgcodecs::imread(path.to_str().unwrap(), imgcodecs::IMREAD_COLOR).unwrap();
        let roi = opencv::core::Mat::roi(&m, Rect::new(x0, y0, 640, 256)).unwrap();
        let mut buf = Vector::<u8>::new();
        imgcodecs::imencode(".jpg", &roi, &mut buf, &Vector::from_slice(&[imgcodecs::IMWRITE_JPEG_QUALITY, 92])).unwrap();
        buf.to_vec()
    };
    let mut c = farsight::eval::kitti::KittiDir::new(&dir).calib("000107").unwrap().calibration();
    c.cx -= x0 as f64;
    c.cy -= y0 as f64;
    (crop("image_2"), crop("image_3"), c)
}

/// grpcurl list / describe / Detect from JSON and Python's v1alpha reflection share one server,
/// which logs JSON at debug level for farsight: its log is checked afterwards.
#[test]
fn grpcurl_and_python_reflection_and_json_logs() {
    let db = common::temp_db();
    let server = serve(
        &db,
        &[("FARSIGHT__LOG__FORMAT", "json"), ("FARSIGHT__LOG__LEVEL", "info,farsight=debug")],
    );
    let g = grpcurl();
    let addr = server.grpc.clone();

    // list: every service, through reflection (grpcurl 1.8.6 speaks v1alpha only).
    let list = stdout(&run(Command::new(&g).args(["-plaintext", &addr, "list"])));
    let services: Vec<&str> = list.lines().collect();
    for s in [
        "farsight.v1.Perception",
        "grpc.health.v1.Health",
        "grpc.reflection.v1.ServerReflection",
        "grpc.reflection.v1alpha.ServerReflection",
    ] {
        assert!(services.contains(&s), "grpcurl list: {list}");
    }
    // describe: the service with its methods and comments.
    let d = stdout(&run(Command::new(&g).args([
        "-plaintext",
        &addr,
        "describe",
        "farsight.v1.Perception",
    ])));
    assert!(d.contains("farsight.v1.Perception is a service"), "{d}");
    for m in [
        "rpc Detect (",
        "rpc DetectStream ( stream",
        "rpc GetLearnerState (",
        "rpc ResetLearner (",
    ] {
        assert!(d.contains(m), "describe lacks {m:?}: {d}");
    }
    let msg = stdout(&run(Command::new(&g).args([
        "-plaintext",
        &addr,
        "describe",
        "farsight.v1.DetectRequest",
    ])));
    assert!(msg.contains("string camera_id = 1;"), "{msg}");

    // Python grpcio-reflection, v1alpha: the service list and Perception's methods.
    let py = common::cached("venv-client/bin/python");
    let script = r#"
import sys, grpc
from google.protobuf.descriptor_pool import DescriptorPool
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase
ch = grpc.insecure_channel(sys.argv[1])
stub = reflection_pb2_grpc.ServerReflectionStub(ch)
for r in stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=20):
    for s in r.list_services_response.service:
        print("service", s.name)
svc = DescriptorPool(ProtoReflectionDescriptorDatabase(ch)).FindServiceByName("farsight.v1.Perception")
for m in svc.methods:
    print("method", m.name, m.input_type.full_name)
"#;
    let out = stdout(&run(Command::new(&py)
        .args(["-c", script, &addr])
        .env("PYTHONDONTWRITEBYTECODE", "1")));
    assert!(out.contains("service farsight.v1.Perception\n"), "python v1alpha: {out}");
    assert!(out.contains("service grpc.health.v1.Health\n"), "python v1alpha: {out}");
    assert!(out.contains("method Detect farsight.v1.DetectRequest\n"), "python v1alpha: {out}");

    // Detect from JSON: a real stereo pair as base64, near mode (the small detector).
    let frame_id = match common::require_shared("grpcurl Detect from JSON") {
        Some(data) => {
            let (left, right, c) = small_pair(&data);
            let b64 = |b: &[u8]| base64::engine::general_purpose::STANDARD.encode(b);
            let req = serde_json::json!({
                "cameraId": "grpcurl-cam",
                "frameId": "000107-window",
                "left": {"encoded": b64(&left)},
                "right": {"encoded": b64(&right)},
                "calibration": {"fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy, "baselineM": c.baseline_m},
                "options": {"mode": "near"},
            });
            let json = db.with_extension("request.json");
            std::fs::write(&json, serde_json::to_vec(&req).unwrap()).unwrap();
            let out = run(Command::new(&g)
                .args(["-plaintext", "-max-time", "60", "-d", "@", &addr, "farsight.v1.Perception/Detect"])
                .stdin(std::fs::File::open(&json).unwrap()));
            let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
            assert_eq!(v["frameId"], "000107-window", "{v}");
            assert_eq!(v["mode"], "near", "{v}");
            let dets = v["detections"].as_array().map_or(0, Vec::len);
            eprintln!("grpcurl Detect: {dets} detections on the 640x256 window");
            assert!(dets > 0, "no detections on KITTI 000107's cars: {v}");
            Some("000107-window")
        }
        None => None,
    };

    // The log: one JSON object per line; a frame's lines carry its ids in the frame span.
    let (status, log) = server.stop();
    assert!(status.success(), "{status}: {log}");
    assert!(!log.contains('\u{1b}'), "escape codes in a JSON log");
    let lines: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l:?}")))
        .collect();
    assert!(lines
        .iter()
        .all(|v| v.is_object() && v["level"].is_string() && v["fields"].is_object()));
    assert!(lines.iter().any(|v| v["fields"]["message"] == "serving"), "{log}");
    if let Some(id) = frame_id {
        let frame: Vec<&serde_json::Value> = lines.iter().filter(|v| v["span"]["name"] == "frame").collect();
        let done = frame
            .iter()
            .find(|v| v["fields"]["message"] == "frame done")
            .unwrap_or_else(|| panic!("no 'frame done' line in a frame span: {log}"));
        assert_eq!(done["span"]["camera_id"], "grpcurl-cam", "{done}");
        assert_eq!(done["span"]["frame_id"], id, "{done}");
        assert_eq!(done["span"]["mode"], "near", "{done}");
        assert!(done["spans"].as_array().is_some_and(|s| !s.is_empty()), "{done}");
    }
}

/// The default text log written to a file has no ANSI escapes (colour is for terminals).
#[test]
fn text_log_to_a_file_has_no_escape_codes() {
    let db = common::temp_db();
    let server = serve(&db, &[]);
    let (status, log) = server.stop();
    assert!(status.success(), "{status}: {log}");
    assert!(log.contains(" INFO ") && log.contains("serving"), "{log}");
    assert!(!log.contains('\u{1b}'), "escape codes in a log written to a file: {log:?}");
}

/// On a terminal (a pty from util-linux `script`) the text log is coloured, unless `NO_COLOR`
/// is set. The server stops at once on a missing model, after its first log lines.
#[test]
fn colour_only_on_a_terminal_and_never_with_no_color() {
    let db = common::temp_db();
    let on_tty = |no_color: Option<&str>| {
        let line = format!(
            "{} serve --grpc-addr 127.0.0.1:0 --http-addr 127.0.0.1:0 --db {}",
            env!("CARGO_BIN_EXE_farsight"),
            db.display()
        );
        let mut cmd = Command::new("script");
        cmd.args(["-q", "-c", &line, "/dev/null"])
            .env_remove("RUST_LOG")
            .env_remove("NO_COLOR")
            .env("FARSIGHT__DETECT__NEAR__MODEL", "/nonexistent/model.onnx")
            .stdin(Stdio::null());
        if let Some(v) = no_color {
            cmd.env("NO_COLOR", v);
        }
        let out = cmd.output().unwrap();
        let text = String::from_utf8_lossy(&out.stdout).into_owned();
        assert!(text.contains("learner database open"), "{text}");
        text
    };
    assert!(on_tty(None).contains("\u{1b}["), "no colour on a terminal");
    assert!(!on_tty(Some("1")).contains('\u{1b}'), "colour despite NO_COLOR=1");
}
