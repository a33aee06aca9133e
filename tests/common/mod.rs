//! Shared helpers for the integration tests: where the data and models are, and one pipeline per
//! test binary (loading the models takes a second).
#![allow(dead_code)]

use std::path::PathBuf;
use std::sync::OnceLock;

use farsight::config::Config;
use farsight::pipeline::Pipeline;

/// `../shared/data` beside the project (or `$FARSIGHT_SHARED_DATA`), if present.
pub fn shared_data() -> Option<PathBuf> {
    let p = std::env::var_os("FARSIGHT_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    p.is_dir().then_some(p)
}

/// The shared data folder, or `None` after saying plainly that the test is skipped.
pub fn require_shared(test: &str) -> Option<PathBuf> {
    let d = shared_data();
    if d.is_none() {
        skipped(&format!(
            "SKIPPED {test}: needs ../shared/data (KITTI/Middlebury samples), which is absent on this machine"
        ));
    }
    d
}

/// Says that a test (or part of one) is skipped: prints `line` (`SKIPPED <test>: <why>`) and,
/// where `$FARSIGHT_SKIP_LOG` names a file, appends it there. `cargo test` captures what a
/// passing test prints, so `.ci/run` sets the variable and fails a run in which any test skipped
/// while `../shared` was present. A file that cannot be written fails the test: a skip must
/// never go unrecorded.
pub fn skipped(line: &str) {
    assert!(line.starts_with("SKIPPED "), "a skip line starts with SKIPPED: {line}");
    eprintln!("{line}");
    if let Some(path) = std::env::var_os("FARSIGHT_SKIP_LOG").filter(|p| !p.is_empty()) {
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .unwrap_or_else(|e| panic!("FARSIGHT_SKIP_LOG {}: {e}", PathBuf::from(&path).display()));
        // One write per line (O_APPEND): lines from parallel tests never interleave.
        f.write_all(format!("{}\n", line.replace('\n', " ")).as_bytes())
            .unwrap_or_else(|e| panic!("FARSIGHT_SKIP_LOG {}: {e}", PathBuf::from(&path).display()));
    }
}

/// The default configuration (embedded default, no environment overrides), with the learner
/// database in a fresh temporary file so tests never share state.
pub fn config() -> Config {
    let mut cfg = Config::load_with_env(None, Vec::new()).expect("embedded default config");
    cfg.learner.db = temp_db().display().to_string();
    cfg
}

/// A fresh path for a learner database.
pub fn temp_db() -> PathBuf {
    use std::sync::atomic::{AtomicUsize, Ordering};
    static N: AtomicUsize = AtomicUsize::new(0);
    let dir = std::env::temp_dir().join(format!("farsight-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(format!("learner-{}.db", N.fetch_add(1, Ordering::SeqCst)))
}

/// One pipeline with the default models; the set-up script must have installed them.
pub fn pipeline() -> &'static Pipeline {
    static P: OnceLock<Pipeline> = OnceLock::new();
    P.get_or_init(|| Pipeline::new(&config()).unwrap_or_else(|e| panic!("default models missing or broken — run deploy/setup.sh: {e}")))
}

/// Whether the optional `models` (files of the set-up cache's `models/`) a test needs are
/// installed: `false` after printing `SKIPPED <test>: <model> unavailable on this machine:
/// <reason>` where the set-up recorded one as unavailable (`farsight::install`). A model that is
/// missing without such a record means the set-up has not run: that fails the test.
pub fn require_models(test: &str, models: &[&str]) -> bool {
    require_models_in(&farsight::inference::cache_dir().join("models"), test, models)
}

/// [`require_models`] for the models folder of another set-up cache.
pub fn require_models_in(dir: &std::path::Path, test: &str, models: &[&str]) -> bool {
    match skip_line(dir, test, models) {
        Some(line) => {
            skipped(&line);
            false
        }
        None => true,
    }
}

/// The `SKIPPED …` line of [`require_models_in`], or `None` when every model is installed.
pub fn skip_line(dir: &std::path::Path, test: &str, models: &[&str]) -> Option<String> {
    for m in models {
        let path = dir.join(m);
        match farsight::install::read(&path) {
            Ok(Some(r)) if !r.available() => {
                return Some(format!(
                    "SKIPPED {test}: {m} unavailable on this machine: {} (set-up log: {})",
                    r.reason.as_deref().unwrap_or("no reason recorded"),
                    r.log.as_deref().unwrap_or("none")
                ));
            }
            Err(e) => panic!("{test}: {e}"),
            _ => assert!(path.is_file(), "{test}: {} missing — run deploy/setup.sh", path.display()),
        }
    }
    None
}

/// A file in the set-up cache (`assets/bus.jpg`, `models/yolov8-fall.onnx`).
pub fn cached(rel: &str) -> PathBuf {
    let p = farsight::inference::cache_dir().join(rel);
    assert!(p.is_file(), "{} missing — run deploy/setup.sh", p.display());
    p
}

/// A real server on ephemeral loopback ports, in its own thread and runtime.
pub struct TestServer {
    pub grpc: std::net::SocketAddr,
    pub http: std::net::SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl TestServer {
    pub fn start(cfg: Config) -> TestServer {
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()
                .unwrap();
            rt.block_on(async move {
                let grpc = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
                let http = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
                let tx = ready_tx.clone();
                let r = farsight::serve::server::run(
                    cfg,
                    grpc,
                    http,
                    farsight::serve::server::RunOptions::default(),
                    async {
                        let _ = stop_rx.await;
                    },
                    move |g, h| {
                        let _ = tx.send(Ok((g, h)));
                    },
                )
                .await;
                if let Err(e) = r {
                    let _ = ready_tx.send(Err(e.to_string()));
                }
            });
        });
        let (grpc, http) = ready_rx
            .recv_timeout(std::time::Duration::from_secs(120))
            .expect("server start timed out")
            .expect("server failed to start");
        TestServer {
            grpc,
            http,
            stop: Some(stop_tx),
            thread: Some(thread),
        }
    }

    pub fn url(&self) -> String {
        format!("http://{}", self.grpc)
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// A `DetectRequest` for a KITTI frame (stereo when image_3 exists, else RGB-D from Velodyne).
pub fn kitti_request(dir: &std::path::Path, id: &str, camera: &str, mode: &str) -> farsight::proto::v1::DetectRequest {
    use farsight::proto::v1 as pb;
    let k = farsight::eval::kitti::KittiDir::new(dir);
    let c = k.calib(id).unwrap().calibration();
    let left = std::fs::read(dir.join("image_2").join(format!("{id}.png"))).unwrap();
    let (right, depth) = if k.has_stereo(id) {
        (
            Some(pb::Image {
                data: Some(pb::image::Data::Encoded(
                    std::fs::read(dir.join("image_3").join(format!("{id}.png"))).unwrap(),
                )),
            }),
            None,
        )
    } else {
        let f = k.frame(id, 4096).unwrap();
        let farsight::frame::FrameInput::Rgbd { depth, .. } = &f.input else {
            unreachable!()
        };
        (
            None,
            Some(pb::Depth {
                data: Some(pb::depth::Data::PngU16(farsight::image_io::encode_depth_png(depth).unwrap())),
            }),
        )
    };
    pb::DetectRequest {
        camera_id: camera.into(),
        frame_id: id.into(),
        left: Some(pb::Image {
            data: Some(pb::image::Data::Encoded(left)),
        }),
        right,
        depth,
        calibration: Some(pb::Calibration::from(&c)),
        options: Some(pb::DetectOptions {
            mode: mode.into(),
            ..Default::default()
        }),
        capture_time_unix_ns: 0,
        ..Default::default()
    }
}

/// GET over HTTP/1.0 (no chunked bodies); `None` if nothing listens or the answer is garbled.
pub fn http_get(addr: std::net::SocketAddr, path: &str) -> Option<(u16, String)> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect_timeout(&addr, std::time::Duration::from_secs(2)).ok()?;
    s.set_read_timeout(Some(std::time::Duration::from_secs(20))).ok()?;
    write!(s, "GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n").ok()?;
    let mut out = Vec::new();
    s.read_to_end(&mut out).ok()?;
    let text = String::from_utf8_lossy(&out).to_string();
    let code = text.split_whitespace().nth(1)?.parse().ok()?;
    let body = text.split_once("\r\n\r\n").map(|(_, b)| b.to_string())?;
    Some((code, body))
}

/// A two-thread tokio runtime for a test's clients.
pub fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

/// A textured synthetic image written as PNG (never KITTI data); `shift` moves the texture sideways.
pub fn synthetic_png(path: &std::path::Path, w: i32, h: i32, shift: i32) {
    use opencv::core::{Mat, Scalar, Vector, CV_8UC3};
    use opencv::prelude::*;
    let mut m = Mat::new_rows_cols_with_default(h, w, CV_8UC3, Scalar::all(0.0)).unwrap();
    let data = m.data_bytes_mut().unwrap();
    for y in 0..h {
        for x in 0..w {
            let v = (((x + shift) * 37 + y * 91) % 251) as u8;
            let i = (y * w + x) as usize * 3;
            data[i..i + 3].copy_from_slice(&[v, v / 2 + 40, 255 - v]);
        }
    }
    assert!(opencv::imgcodecs::imwrite(path.to_str().unwrap(), &m, &Vector::new()).unwrap());
}

/// `farsight serve` as a child on ephemeral ports, its log in a file.
pub struct Served {
    pub child: std::process::Child,
    pub grpc: String,
    pub http: std::net::SocketAddr,
    pub log: PathBuf,
}

impl Served {
    /// Starts `cmd` (a `farsight serve` command line) with stdout piped and stderr into `log`;
    /// returns once it printed its addresses.
    pub fn start(mut cmd: std::process::Command, log: PathBuf) -> Served {
        let mut child = cmd
            .stdout(std::process::Stdio::piped())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap();
        let mut line = String::new();
        std::io::BufRead::read_line(&mut std::io::BufReader::new(child.stdout.take().unwrap()), &mut line).unwrap();
        let addr = |k: &str| {
            line.split_whitespace()
                .find_map(|w| w.strip_prefix(k))
                .unwrap_or_else(|| panic!("no {k} in {line:?}; log: {}", std::fs::read_to_string(&log).unwrap_or_default()))
                .to_string()
        };
        let grpc = addr("grpc=");
        let http = addr("http=").parse().unwrap();
        Served { child, grpc, http, log }
    }

    pub fn url(&self) -> String {
        format!("http://{}", self.grpc)
    }

    /// The raw `/metrics` response.
    pub fn metrics(&self) -> String {
        use std::io::{Read, Write};
        let mut s = std::net::TcpStream::connect(self.http).unwrap();
        write!(s, "GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        out
    }

    /// SIGTERM; the exit status.
    pub fn stop(mut self) -> (std::process::ExitStatus, String) {
        let pid = self.child.id().to_string();
        assert!(std::process::Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
        let start = std::time::Instant::now();
        let status = loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                break s;
            }
            assert!(start.elapsed() < std::time::Duration::from_secs(60), "no exit after SIGTERM");
            std::thread::sleep(std::time::Duration::from_millis(50));
        };
        (status, std::fs::read_to_string(&self.log).unwrap_or_default())
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// This process's resident memory (`VmRSS`), KiB.
pub fn rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0)
}
