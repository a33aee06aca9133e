//! Faults around the requests: a learner database that gets locked, unwritable or full while
//! serving (logged, counted, serving goes on, nothing corrupts, writes resume); start-up with a
//! locked or unwritable database, a missing or corrupt model (clear errors, no hang); and a
//! panic inside one request's pipeline (INTERNAL for that request only).

mod common;

use common::Served;

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use farsight::learner::store::Store;
use farsight::proto::v1 as pb;
use pb::perception_client::PerceptionClient;
use tonic::Code;

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap()
}

/// Environment of every child: one worker, a write per frame, bicubic SR (fast), info logs.
fn base_env(cmd: &mut Command) {
    cmd.env("RUST_LOG", std::env::var("FARSIGHT_TEST_LOG").unwrap_or_else(|_| "info".into()))
        .env("FARSIGHT__SERVER__WORKERS", "1")
        .env("FARSIGHT__SR__X2__ENGINE", "\"bicubic\"")
        .env("FARSIGHT__SR__X4__ENGINE", "\"bicubic\"")
        .env("FARSIGHT__LEARNER__PERSIST_EVERY_FRAMES", "1")
        .env("FARSIGHT__LEARNER__PERSIST_EVERY_S", "0.2");
}

fn serve_cmd(db: &Path) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_farsight"));
    cmd.args(["serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--db"])
        .arg(db);
    base_env(&mut cmd);
    cmd
}

/// `farsight_learner_write_errors_total` of a served child.
fn write_errors(served: &Served) -> f64 {
    served
        .metrics()
        .lines()
        .find_map(|l| l.strip_prefix("farsight_learner_write_errors_total "))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(0.0)
}

fn frame(camera: &str, mode: &str) -> pb::DetectRequest {
    farsight::commands::load::synthetic_request(160, 64, camera, mode).unwrap()
}

/// Sends `n` adaptive frames; every one must be answered OK.
fn send(url: &str, camera: &str, n: usize) {
    rt().block_on(async {
        let mut c = PerceptionClient::connect(url.to_string()).await.unwrap();
        for i in 0..n {
            let r = c.detect(frame(camera, "")).await.unwrap_or_else(|e| panic!("frame {i}: {e:?}"));
            assert_eq!(r.into_inner().mode, "adaptive");
        }
    });
}

fn wait_for(what: &str, timeout: Duration, mut f: impl FnMut() -> bool) {
    let start = Instant::now();
    while !f() {
        assert!(start.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The committed state of `camera`, after checking the file's integrity.
fn committed(db: &Path, camera: &str) -> Option<u64> {
    rt().block_on(async {
        let store = Store::open(db, false).await.unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(store.integrity_check().await.unwrap(), "ok");
        let s = store.load_all().await.unwrap();
        store.close().await;
        s.iter().find(|s| s.camera_id == camera).map(|s| s.frames_seen)
    })
}

/// Holds SQLite's write lock on a database from another connection.
struct WriteLock {
    rt: tokio::runtime::Runtime,
    conn: Option<sqlx::SqliteConnection>,
}

impl WriteLock {
    fn take(db: &Path) -> WriteLock {
        use sqlx::Connection;
        let rt = rt();
        let conn = rt.block_on(async {
            let mut c = sqlx::SqliteConnection::connect(&format!("sqlite://{}", db.display()))
                .await
                .unwrap();
            sqlx::query("BEGIN EXCLUSIVE").execute(&mut c).await.unwrap();
            c
        });
        WriteLock { rt, conn: Some(conn) }
    }
}

impl Drop for WriteLock {
    fn drop(&mut self) {
        if let Some(mut c) = self.conn.take() {
            self.rt.block_on(async {
                let _ = sqlx::query("ROLLBACK").execute(&mut c).await;
                let _ = sqlx::Connection::close(c).await;
            });
        }
    }
}

/// The runtime fault pattern: frames flow, the fault starts, frames still flow and the failed
/// writes are logged and counted, the fault ends, writes resume; after SIGTERM the file is
/// sound and holds every frame.
fn survive(name: &str, start_fault: impl FnOnce(&Path) -> Box<dyn std::any::Any>) {
    let db = common::temp_db();
    let served = Served::start(serve_cmd(&db), db.with_extension(format!("{name}.log")));
    let camera = format!("{name}-cam");
    send(&served.url(), &camera, 3);
    wait_for("the first writes", Duration::from_secs(20), || {
        std::fs::metadata(db.with_extension("db-wal")).is_ok_and(|m| m.len() > 0)
    });
    let fault = start_fault(&db);
    send(&served.url(), &camera, 4);
    wait_for("a counted write error", Duration::from_secs(30), || write_errors(&served) >= 1.0);
    drop(fault);
    send(&served.url(), &camera, 1);
    let errors = write_errors(&served);
    let (status, log) = served.stop();
    assert!(status.success(), "{name}: exit {status:?}\n{log}");
    assert!(log.contains("learner state not written"), "{name}: no error in the log:\n{log}");
    // Everything learned was written once the fault was gone (failed writes are retried).
    assert_eq!(committed(&db, &camera), Some(8), "{name}");
    eprintln!("{name}: {errors} failed writes while the fault lasted; all 8 frames served and committed afterwards");
}

#[test]
fn a_database_locked_by_another_process_while_serving() {
    survive("locked", |db| Box::new(WriteLock::take(db)));
}

/// `chattr +i` (root on ext4/xfs): not even root can write the file; undone on drop.
struct Immutable(Vec<PathBuf>);

impl Immutable {
    fn set(paths: &[PathBuf]) -> Option<Immutable> {
        for p in paths {
            let ok = Command::new("chattr")
                .arg("+i")
                .arg(p)
                .stderr(Stdio::null())
                .status()
                .is_ok_and(|s| s.success());
            if !ok {
                drop(Immutable(paths.to_vec()));
                return None;
            }
        }
        Some(Immutable(paths.to_vec()))
    }
}

impl Drop for Immutable {
    fn drop(&mut self) {
        for p in &self.0 {
            let _ = Command::new("chattr").arg("-i").arg(p).stderr(Stdio::null()).status();
        }
    }
}

fn immutable_supported() -> bool {
    let p = common::temp_db().with_extension("probe");
    std::fs::write(&p, b"x").unwrap();
    let ok = Immutable::set(std::slice::from_ref(&p)).is_some() && std::fs::OpenOptions::new().append(true).open(&p).is_ok();
    let _ = std::fs::remove_file(&p);
    ok
}

#[test]
fn a_database_made_unwritable_while_serving() {
    if !immutable_supported() {
        common::skipped("SKIPPED a_database_made_unwritable_while_serving: needs chattr +i (root on ext4/xfs)");
        return;
    }
    survive("unwritable", |db| {
        let files = vec![db.to_path_buf(), db.with_extension("db-wal")];
        Box::new(Immutable::set(&files).expect("chattr +i"))
    });
}

#[test]
fn a_full_disk_while_serving() {
    // The server may not grow any file past 40 KiB (RLIMIT_FSIZE; SIGXFSZ ignored, so writes
    // fail with EFBIG as they would with ENOSPC on a full disk). The database starts at its
    // schema (32 KiB); each commit appends a 4 KiB page to the WAL, so about eight fit.
    let db = common::temp_db();
    rt().block_on(async { Store::open(&db, false).await.unwrap().close().await });
    let mut cmd = Command::new("bash");
    cmd.args([
        "-c",
        "trap '' XFSZ; ulimit -f 40; exec \"$@\"",
        "bash",
        env!("CARGO_BIN_EXE_farsight"),
    ])
    .args(["serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--db"])
    .arg(&db);
    base_env(&mut cmd);
    let served = Served::start(cmd, db.with_extension("full.log"));
    let camera = "full-cam";
    // Serving never stops, however many writes fail.
    for _ in 0..5 {
        send(&served.url(), camera, 3);
    }
    wait_for("a counted write error", Duration::from_secs(30), || write_errors(&served) >= 1.0);
    let errors = write_errors(&served);
    let (status, log) = served.stop();
    assert!(status.success(), "exit {status:?}\n{log}");
    assert!(log.contains("learner state not written"), "{log}");
    // Nothing is corrupt: the file opens, passes integrity_check and holds a committed state
    // (failed writes are retried on a fresh connection, whose checkpoint may free WAL space,
    // so it can hold every frame).
    let kept = committed(&db, camera).unwrap_or(0);
    assert!((1..=15).contains(&kept), "{kept} frames committed");
    // With space again, a restart resumes from that state and writes again.
    let served = Served::start(serve_cmd(&db), db.with_extension("full2.log"));
    let state = rt().block_on(async {
        let mut c = PerceptionClient::connect(served.url()).await.unwrap();
        c.get_learner_state(pb::LearnerStateRequest {
            camera_id: camera.into(),
            policy: String::new(),
        })
        .await
        .map(|r| r.into_inner().frames_seen)
    });
    assert_eq!(state.ok(), (kept > 0).then_some(kept));
    send(&served.url(), camera, 2);
    let (status, _) = served.stop();
    assert!(status.success());
    assert_eq!(committed(&db, camera), Some(kept + 2));
    eprintln!("full disk: {errors} failed writes, 15 frames served, {kept} committed before the limit; +2 after");
}

/// Runs `farsight serve` expecting a start-up failure; returns its stderr.
fn startup_error(mut cmd: Command) -> String {
    let start = Instant::now();
    let mut child = cmd.stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "start-up did not fail within 60 s (hang)"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut err = String::new();
    child.stderr.take().unwrap().read_to_string(&mut err).unwrap();
    assert!(!status.success(), "started: {err}");
    err.lines().filter(|l| l.starts_with("error:")).collect::<Vec<_>>().join("\n")
}

#[test]
fn unusable_databases_are_clear_startup_errors() {
    // Locked by another process.
    let db = common::temp_db();
    rt().block_on(async { Store::open(&db, false).await.unwrap().close().await });
    let lock = WriteLock::take(&db);
    let err = startup_error(serve_cmd(&db));
    assert!(
        err.contains(db.to_str().unwrap()) && err.contains("locked by another process"),
        "{err}"
    );
    drop(lock);
    // A directory where the file should be created is a file.
    let blocker = common::temp_db().with_extension("file");
    std::fs::write(&blocker, b"x").unwrap();
    let err = startup_error(serve_cmd(&blocker.join("learner.db")));
    assert!(err.contains("cannot create"), "{err}");
    // Unwritable (root on ext4/xfs only).
    if immutable_supported() {
        let db = common::temp_db();
        rt().block_on(async { Store::open(&db, false).await.unwrap().close().await });
        let guard = Immutable::set(std::slice::from_ref(&db)).unwrap();
        let err = startup_error(serve_cmd(&db));
        drop(guard);
        assert!(err.contains(db.to_str().unwrap()), "{err}");
        eprintln!("immutable database: {err}");
    } else {
        common::skipped("SKIPPED unusable_databases_are_clear_startup_errors (part: unwritable database at start-up): needs chattr +i");
    }
}

#[test]
fn missing_or_corrupt_models_are_clear_startup_errors() {
    let dir = common::temp_db().with_extension("models");
    std::fs::create_dir_all(&dir).unwrap();
    let corrupt = dir.join("corrupt.onnx");
    std::fs::write(&corrupt, vec![0x5Au8; 4096]).unwrap();
    for (key, value, want) in [
        (
            "FARSIGHT__DETECT__NEAR__MODEL",
            "/nonexistent/near.onnx".to_string(),
            "model /nonexistent/near.onnx: not found",
        ),
        ("FARSIGHT__DETECT__FAR__MODEL", corrupt.display().to_string(), "cannot be loaded"),
        ("FARSIGHT__SR__X4__MODEL", corrupt.display().to_string(), "cannot be loaded"),
    ] {
        let mut cmd = serve_cmd(&common::temp_db());
        cmd.env(key, &value).env("FARSIGHT__SR__X4__ENGINE", "\"onnx\"");
        let err = startup_error(cmd);
        assert!(err.contains(want) && err.contains(&value), "{key}: {err}");
        eprintln!("{key}: {err}");
    }
}

// ---- a panic inside one request's pipeline ----

/// Just enough of onnx.proto3 to write a model.
mod onnx {
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Model {
        #[prost(int64, tag = "1")]
        pub ir_version: i64,
        #[prost(message, optional, tag = "7")]
        pub graph: Option<Graph>,
        #[prost(message, repeated, tag = "8")]
        pub opset_import: Vec<OpSet>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct OpSet {
        #[prost(string, tag = "1")]
        pub domain: String,
        #[prost(int64, tag = "2")]
        pub version: i64,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Graph {
        #[prost(message, repeated, tag = "1")]
        pub node: Vec<Node>,
        #[prost(string, tag = "2")]
        pub name: String,
        #[prost(message, repeated, tag = "5")]
        pub initializer: Vec<Tensor>,
        #[prost(message, repeated, tag = "11")]
        pub input: Vec<ValueInfo>,
        #[prost(message, repeated, tag = "12")]
        pub output: Vec<ValueInfo>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Node {
        #[prost(string, repeated, tag = "1")]
        pub input: Vec<String>,
        #[prost(string, repeated, tag = "2")]
        pub output: Vec<String>,
        #[prost(string, tag = "3")]
        pub name: String,
        #[prost(string, tag = "4")]
        pub op_type: String,
        #[prost(message, repeated, tag = "5")]
        pub attribute: Vec<Attribute>,
    }
    /// An integer attribute (`type` 2 = INT).
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Attribute {
        #[prost(string, tag = "1")]
        pub name: String,
        #[prost(int64, tag = "3")]
        pub i: i64,
        #[prost(int32, tag = "20")]
        pub r#type: i32,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Tensor {
        #[prost(int64, repeated, tag = "1")]
        pub dims: Vec<i64>,
        #[prost(int32, tag = "2")]
        pub data_type: i32,
        #[prost(float, repeated, tag = "4")]
        pub float_data: Vec<f32>,
        #[prost(string, tag = "8")]
        pub name: String,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct ValueInfo {
        #[prost(string, tag = "1")]
        pub name: String,
        #[prost(message, optional, tag = "2")]
        pub r#type: Option<Type>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Type {
        #[prost(message, optional, tag = "1")]
        pub tensor_type: Option<TensorType>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorType {
        #[prost(int32, tag = "1")]
        pub elem_type: i32,
        #[prost(message, optional, tag = "2")]
        pub shape: Option<Shape>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Shape {
        #[prost(message, repeated, tag = "1")]
        pub dim: Vec<Dim>,
    }
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Dim {
        #[prost(int64, optional, tag = "1")]
        pub dim_value: Option<i64>,
        #[prost(string, optional, tag = "2")]
        pub dim_param: Option<String>,
    }
}

/// A detector fed natively (any input size) whose graph only works for inputs 64 px high: it
/// adds a `[1,3,64,1]` tensor to the image (a broadcast that fails for any other height) and
/// returns a constant `[1,2,6]` end-to-end tensor — one car — plus zero times that sum. Its
/// warm-up (a 64×64 probe) and a 160×64 frame work; a ×4 static tile of that frame (320×128)
/// makes ONNX Runtime fail inside the request: a broken model that the server must survive.
fn height_64_detector() -> Vec<u8> {
    use onnx::*;
    use prost::Message;
    let dim = |v: Option<i64>, p: Option<&str>| Dim {
        dim_value: v,
        dim_param: p.map(str::to_string),
    };
    let value = |name: &str, dims: Vec<Dim>| ValueInfo {
        name: name.into(),
        r#type: Some(Type {
            tensor_type: Some(TensorType {
                elem_type: 1,
                shape: Some(Shape { dim: dims }),
            }),
        }),
    };
    let node = |op: &str, inputs: &[&str], output: &str, attribute: Vec<Attribute>| Node {
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.into()],
        name: output.into(),
        op_type: op.into(),
        attribute,
    };
    let tensor = |name: &str, dims: Vec<i64>, float_data: Vec<f32>| Tensor {
        dims,
        data_type: 1,
        float_data,
        name: name.into(),
    };
    Model {
        ir_version: 8,
        opset_import: vec![OpSet {
            domain: String::new(),
            version: 13,
        }],
        graph: Some(Graph {
            name: "height_64".into(),
            node: vec![
                node("Add", &["images", "rows64"], "checked", Vec::new()),
                node(
                    "ReduceSum",
                    &["checked"],
                    "sum",
                    vec![Attribute {
                        name: "keepdims".into(),
                        i: 0,
                        r#type: 2,
                    }],
                ),
                node("Mul", &["sum", "zero"], "nothing", Vec::new()),
                node("Add", &["boxes", "nothing"], "detections", Vec::new()),
            ],
            initializer: vec![
                tensor(
                    "boxes",
                    vec![1, 2, 6],
                    vec![4.0, 4.0, 40.0, 30.0, 0.9, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                ),
                tensor("rows64", vec![1, 3, 64, 1], vec![0.0; 3 * 64]),
                tensor("zero", Vec::new(), vec![0.0]),
            ],
            input: vec![value(
                "images",
                vec![dim(None, Some("N")), dim(Some(3), None), dim(None, Some("H")), dim(None, Some("W"))],
            )],
            output: vec![value(
                "detections",
                vec![dim(Some(1), None), dim(Some(2), None), dim(Some(6), None)],
            )],
        }),
    }
    .encode_to_vec()
}

#[test]
fn a_failure_inside_one_request_is_internal_for_that_request_only() {
    let model = common::temp_db().with_extension("height-64.onnx");
    std::fs::write(&model, height_64_detector()).unwrap();
    let mut cfg = common::config();
    cfg.server.workers = 1;
    cfg.sr.x2.engine = "bicubic".into();
    cfg.sr.x4.engine = "bicubic".into();
    // Fed natively (scale 1, padded to the stride), as the default far detector is.
    cfg.detect.far = farsight::stages::detect::DetectorConfig {
        model: model.display().to_string(),
        preprocess: "custom".into(),
        resize: "native".into(),
        ..Default::default()
    };
    let server = common::TestServer::start(cfg);
    rt().block_on(async {
        let mut c = PerceptionClient::connect(server.url()).await.unwrap();
        // Full frame, batch of one: the model works.
        let r = c.detect(frame("iso-cam", "baseline")).await.expect("baseline").into_inner();
        assert_eq!(r.mode, "baseline");
        // Static SR tiles (x4, 320x128): the model fails inside ONNX Runtime. The request gets
        // INTERNAL (an error, or a panic that the worker's catch_unwind turns into one) and the
        // worker goes on.
        for round in 0..3 {
            let e = c.detect(frame("iso-cam", "static")).await.expect_err("static");
            assert_eq!(e.code(), Code::Internal, "round {round}: {e:?}");
            // The error names the model file and that its inference failed.
            assert!(
                e.message().contains("height-64.onnx") && e.message().contains("inference failed"),
                "{e:?}"
            );
            // The same (only) worker serves the next request.
            let ok = c.detect(frame("iso-cam", "near")).await.expect("near after a panic").into_inner();
            assert_eq!(ok.mode, "near");
        }
        // On a stream the panicking frame ends that stream with INTERNAL; a new stream works.
        let mut s = c
            .detect_stream(tokio_stream::iter(vec![frame("iso-cam", "static"), frame("iso-cam", "near")]))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(s.message().await.unwrap_err().code(), Code::Internal);
        let mut s = c
            .detect_stream(tokio_stream::iter(vec![frame("iso-cam", "near"), frame("iso-cam", "baseline")]))
            .await
            .unwrap()
            .into_inner();
        let mut n = 0;
        while s.message().await.unwrap().is_some() {
            n += 1;
        }
        assert_eq!(n, 2);
        let mut h = tonic_health::pb::health_client::HealthClient::new(
            tonic::transport::Channel::from_shared(server.url())
                .unwrap()
                .connect()
                .await
                .unwrap(),
        );
        let st = h
            .check(tonic_health::pb::HealthCheckRequest { service: String::new() })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(st.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
    });
}
