//! The deploy stack's Prometheus side, for real: `promtool` checks deploy/prometheus/, and a real
//! Prometheus server (Debian's `prometheus` package, installed by deploy/setup.sh) scrapes a real
//! farsight under replayed KITTI traffic; its HTTP API must then answer the SR activation ratio,
//! frame-latency quantiles, every query of the Grafana dashboard and the alert rules.
//!
//! Prometheus listens on a free 127.0.0.1 port (never :9090) with its TSDB in a temporary folder;
//! a guard kills it and removes the folder, also when the test fails.

mod common;

use std::net::{SocketAddr, TcpListener};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use farsight::proto::v1 as pb;
use pb::perception_client::PerceptionClient;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A binary on PATH (or `$FARSIGHT_PROMETHEUS_BIN_DIR/name`); missing is a clear failure, since
/// deploy/setup.sh installs it.
fn tool(name: &str) -> PathBuf {
    let dirs: Vec<PathBuf> = std::env::var_os("FARSIGHT_PROMETHEUS_BIN_DIR")
        .map(|d| vec![PathBuf::from(d)])
        .unwrap_or_else(|| std::env::split_paths(&std::env::var_os("PATH").unwrap_or_default()).collect());
    dirs.iter().map(|d| d.join(name)).find(|p| p.is_file()).unwrap_or_else(|| {
        panic!(
            "`{name}` not found on PATH — run deploy/setup.sh (it installs Debian's prometheus package, which has prometheus and promtool)"
        )
    })
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{cmd:?} failed:\n{text}");
    text
}

#[test]
fn promtool_accepts_config_rules_and_rule_tests() {
    let promtool = tool("promtool");
    let dir = repo().join("deploy/prometheus");
    let out = run_ok(Command::new(&promtool).args(["check", "config"]).arg(dir.join("prometheus.yml")));
    assert!(out.contains("SUCCESS"), "{out}");
    let out = run_ok(Command::new(&promtool).args(["check", "rules"]).arg(dir.join("alerts.yml")));
    assert!(out.contains("SUCCESS"), "{out}");
    let out = run_ok(Command::new(&promtool).args(["test", "rules"]).arg(dir.join("alerts.test.yml")));
    assert!(out.contains("SUCCESS"), "{out}");
    // The fleet view (docs/FLEET.md): its recording rules, their unit tests, the remote-write
    // example (with the rule files it loads).
    let out = run_ok(Command::new(&promtool).args(["check", "rules"]).arg(dir.join("fleet.yml")));
    assert!(out.contains("SUCCESS"), "{out}");
    let out = run_ok(Command::new(&promtool).args(["test", "rules"]).arg(dir.join("fleet.test.yml")));
    assert!(out.contains("SUCCESS"), "{out}");
    let out = run_ok(
        Command::new(&promtool)
            .args(["check", "config"])
            .arg(dir.join("remote-write.example.yml")),
    );
    assert!(
        out.contains("is valid prometheus config file syntax") && out.contains("fleet.yml"),
        "{out}"
    );
}

/// A temporary folder removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> TempDir {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .subsec_nanos();
        let p = std::env::temp_dir().join(format!("farsight-{tag}-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A running Prometheus; killed (and its log shown if the test is failing) on drop.
struct Prometheus {
    child: Child,
    addr: SocketAddr,
    log: PathBuf,
    _dir: TempDir,
}

impl Drop for Prometheus {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        if std::thread::panicking() {
            let log = std::fs::read_to_string(&self.log).unwrap_or_default();
            let tail: Vec<&str> = log.lines().rev().take(40).collect();
            eprintln!("--- prometheus log (last lines) ---");
            for l in tail.iter().rev() {
                eprintln!("{l}");
            }
        }
    }
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Rewrites the shipped config's two lines marked "test rewrites": 1 s scrapes of `target`.
fn test_config(shipped: &str, target: SocketAddr) -> String {
    let mut hits = 0;
    let out: Vec<String> = shipped
        .lines()
        .map(|l| {
            if !l.contains("# test rewrites") {
                return l.to_string();
            }
            hits += 1;
            let indent = &l[..l.len() - l.trim_start().len()];
            if l.trim_start().starts_with("scrape_interval:") {
                format!("{indent}scrape_interval: 1s")
            } else if l.trim_start().starts_with("- targets:") {
                format!("{indent}- targets: [\"{target}\"]")
            } else {
                panic!("deploy/prometheus/prometheus.yml: unexpected 'test rewrites' line: {l}")
            }
        })
        .collect();
    assert_eq!(
        hits, 2,
        "deploy/prometheus/prometheus.yml must mark its scrape_interval and target lines with '# test rewrites'"
    );
    out.join("\n") + "\n"
}

impl Prometheus {
    /// Starts Prometheus with deploy/prometheus/prometheus.yml (and its alerts.yml) scraping
    /// `target` every second, and waits until it is ready.
    fn start(target: SocketAddr) -> Prometheus {
        let bin = tool("prometheus");
        let shipped = repo().join("deploy/prometheus");
        let mut last_err = String::new();
        for _attempt in 0..3 {
            let dir = TempDir::new("prometheus-test");
            std::fs::write(
                dir.0.join("prometheus.yml"),
                test_config(&std::fs::read_to_string(shipped.join("prometheus.yml")).unwrap(), target),
            )
            .unwrap();
            for rules in ["alerts.yml", "fleet.yml"] {
                std::fs::copy(shipped.join(rules), dir.0.join(rules)).unwrap();
            }
            let port = free_port();
            let addr: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
            let log = dir.0.join("prometheus.log");
            let logf = std::fs::File::create(&log).unwrap();
            let child = Command::new(&bin)
                .arg(format!("--config.file={}", dir.0.join("prometheus.yml").display()))
                .arg(format!("--storage.tsdb.path={}", dir.0.join("tsdb").display()))
                .arg(format!("--web.listen-address={addr}"))
                .stdin(Stdio::null())
                .stdout(logf.try_clone().unwrap())
                .stderr(logf)
                .spawn()
                .unwrap_or_else(|e| panic!("cannot start {}: {e}", bin.display()));
            let mut p = Prometheus {
                child,
                addr,
                log,
                _dir: dir,
            };
            let t0 = Instant::now();
            while t0.elapsed() < Duration::from_secs(30) {
                if let Ok(Some(status)) = p.child.try_wait() {
                    last_err = format!(
                        "prometheus exited with {status}:\n{}",
                        std::fs::read_to_string(&p.log).unwrap_or_default()
                    );
                    break;
                }
                if common::http_get(addr, "/-/ready").is_some_and(|(c, _)| c == 200) {
                    eprintln!("prometheus ready on {addr} after {:.1} s", t0.elapsed().as_secs_f64());
                    return p;
                }
                std::thread::sleep(Duration::from_millis(200));
            }
            if last_err.is_empty() {
                panic!("prometheus on {addr} not ready within 30 s");
            }
            // Exited (e.g. the port was taken in between): try another port.
        }
        panic!("prometheus did not start: {last_err}");
    }

    /// An instant query; the `data.result` array (panics on an API error).
    fn query(&self, promql: &str) -> Vec<serde_json::Value> {
        let path = format!("/api/v1/query?query={}", urlencode(promql));
        let (code, body) = common::http_get(self.addr, &path).unwrap_or_else(|| panic!("prometheus {} did not answer {path}", self.addr));
        let v: serde_json::Value =
            serde_json::from_str(&body).unwrap_or_else(|e| panic!("query {promql:?}: HTTP {code}, not JSON ({e}): {body}"));
        assert_eq!((code, v["status"].as_str()), (200, Some("success")), "query {promql:?}: {body}");
        v["data"]["result"].as_array().cloned().unwrap_or_default()
    }

    /// Polls `promql` until `accept` takes its result, at most until `deadline`.
    fn poll<T>(&self, promql: &str, deadline: Instant, mut accept: impl FnMut(&[serde_json::Value]) -> Option<T>) -> T {
        loop {
            let r = self.query(promql);
            if let Some(v) = accept(&r) {
                return v;
            }
            if Instant::now() >= deadline {
                panic!("prometheus never gave an acceptable answer to {promql:?}; last: {r:?}");
            }
            std::thread::sleep(Duration::from_millis(500));
        }
    }
}

/// `farsight_frame_duration_seconds`' bucket bounds (docs/API.md), as the test expects them.
const LATENCY_BUCKETS: [f64; 14] = [0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.25, 0.4, 0.6, 1.0, 2.0, 4.0, 8.0];

/// `histogram_quantile(q, …)` of `values` observed into a histogram with `bounds` (and +Inf), by
/// Prometheus' rule: rank q·count; the first bucket whose cumulative count reaches the rank;
/// linear between its lower and upper bound (0 below the first); the highest finite bound when
/// the rank falls into +Inf.
fn bucket_quantile(q: f64, values: &[f64], bounds: &[f64]) -> f64 {
    let count = |le: f64| values.iter().filter(|&&v| v <= le).count() as f64;
    let rank = q * values.len() as f64;
    let mut lower = (0.0, 0.0);
    for &le in bounds {
        let c = count(le);
        if c >= rank {
            return lower.0 + (le - lower.0) * (rank - lower.1) / (c - lower.1);
        }
        lower = (le, c);
    }
    bounds[bounds.len() - 1]
}

/// The float of one instant-vector sample (`"value": [ts, "1.5"]`).
fn sample_value(s: &serde_json::Value) -> f64 {
    s["value"][1].as_str().and_then(|v| v.parse::<f64>().ok()).unwrap_or(f64::NAN)
}

fn urlencode(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => (b as char).to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}

/// Every PromQL expression of a provisioned Grafana dashboard (`uid`.json), with Grafana's
/// variables replaced the way Grafana would for "All" and a short range.
fn dashboard_queries(uid: &str) -> Vec<(String, String)> {
    let path = repo().join(format!("deploy/grafana/dashboards/{uid}.json"));
    let d: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).expect("dashboard JSON");
    assert_eq!(d["uid"], uid);
    let mut out = Vec::new();
    fn walk(panels: &serde_json::Value, out: &mut Vec<(String, String)>) {
        for p in panels.as_array().into_iter().flatten() {
            walk(&p["panels"], out);
            for t in p["targets"].as_array().into_iter().flatten() {
                if let Some(e) = t["expr"].as_str() {
                    out.push((p["title"].as_str().unwrap_or("?").to_string(), e.to_string()));
                }
            }
        }
    }
    walk(&d["panels"], &mut out);
    out.into_iter()
        .map(|(title, e)| {
            let e = e
                .replace("$__rate_interval", "1m")
                .replace("$__range", "5m")
                .replace("$job", ".*")
                .replace("$instance", ".*")
                .replace("$vehicle", ".*")
                .replace("$camera", ".*");
            assert!(!e.contains('$'), "{title}: unreplaced variable in {e}");
            (title, e)
        })
        .collect()
}

#[test]
fn prometheus_scrapes_farsight_under_replayed_traffic() {
    let Some(data) = common::require_shared("prometheus_scrapes_farsight_under_replayed_traffic") else {
        return;
    };
    let t0 = Instant::now();
    let kitti = data.join("kitti/object");
    let queries = dashboard_queries("farsight-sr");
    assert!(queries.len() >= 10, "dashboard has {} queries", queries.len());
    let fleet_queries = dashboard_queries("farsight-fleet");
    assert!(fleet_queries.len() >= 8, "fleet dashboard has {} queries", fleet_queries.len());

    // The sidecar names its vehicle (server.vehicle); that label wins over the scrape target's.
    let mut cfg = common::config();
    cfg.server.vehicle = "test-car".into();
    let server = common::TestServer::start(cfg);
    eprintln!("farsight ready after {:.1} s (http {})", t0.elapsed().as_secs_f64(), server.http);
    let prom = Prometheus::start(server.http);
    let deadline = Instant::now() + Duration::from_secs(30);

    // Prometheus sees the sidecar before any traffic (so rates have a starting point).
    prom.poll(r#"up{job="farsight"}"#, deadline, |r| {
        (r.len() == 1 && sample_value(&r[0]) == 1.0).then_some(())
    });

    // Replay: 16 KITTI frames through one DetectStream, in turn baseline (never SR), dynamic (SR
    // of the far-field tiles) and adaptive (the camera's learner: its init runs the far pass on
    // every frame with far crops), so the activation ratio is strictly between 0 and 1 and every
    // learner and far-pass series has data.
    let ids = farsight::eval::kitti::KittiDir::new(&kitti).frame_ids().unwrap();
    let reqs: Vec<pb::DetectRequest> = ids
        .iter()
        .take(16)
        .enumerate()
        .map(|(i, id)| {
            let mode = ["baseline", "dynamic", "adaptive"][i % 3];
            common::kitti_request(&kitti, id, "prom-cam", mode)
        })
        .collect();
    let unary = common::kitti_request(&kitti, &ids[0], "prom-cam-unary", "baseline");
    let n = reqs.len();
    assert!(n >= 10, "need at least 10 KITTI frames, found {n}");
    let t_traffic = Instant::now();
    let responses: (Vec<pb::DetectResponse>, Vec<pb::DetectResponse>) = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
        .block_on(async {
            let mut c = PerceptionClient::connect(server.url())
                .await
                .unwrap()
                .max_encoding_message_size(256 << 20)
                .max_decoding_message_size(256 << 20);
            // One unary call first: DetectStream counts in farsight_requests_total only when
            // the stream ends, and a rate needs the series in two scrapes.
            let first = c.detect(unary).await.unwrap().into_inner();
            let mut s = c.detect_stream(tokio_stream::iter(reqs)).await.unwrap().into_inner();
            let mut out = vec![first];
            while let Some(r) = s.message().await.unwrap() {
                out.push(r);
            }
            // A real-time burst (every frame captured now, sent at once) for the real-time
            // panels: the first runs within its budget, waiting ones are superseded by newer
            // ones and answered with the stream's tracks' forecast, the last runs.
            let now = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap()
                .as_nanos() as u64;
            let burst: Vec<pb::DetectRequest> = (0..8)
                .map(|i| {
                    let mut r = common::kitti_request(&kitti, &ids[0], "prom-rt", "dynamic");
                    r.frame_id = format!("rt-{i}");
                    r.capture_time_unix_ns = now;
                    r
                })
                .collect();
            let mut s = c.detect_stream(tokio_stream::iter(burst)).await.unwrap().into_inner();
            let mut burst = Vec::new();
            while let Some(r) = s.message().await.unwrap() {
                burst.push(r);
            }
            let skipped: Vec<&str> = burst.iter().map(|r| r.skipped.as_str()).collect();
            eprintln!("real-time burst: {skipped:?}");
            assert!(skipped.iter().any(|s| !s.is_empty()), "the burst skipped no frame");
            assert!(skipped.iter().any(|s| s.is_empty()), "the burst ran no frame");
            (out, burst)
        });
    let (responses, burst) = responses;
    // Each answer carries its own pipeline time (the burst's processed frames too): the
    // frame-latency oracle below.
    let frame_s: Vec<f64> = responses
        .iter()
        .chain(&burst)
        .filter(|r| r.skipped.is_empty())
        .map(|r| r.timings.unwrap_or_default().total_ms / 1000.0)
        .collect();
    let responses = responses[1..].to_vec();
    assert_eq!(responses.len(), n);
    let sr_frames = responses.iter().filter(|r| !r.tiles.is_empty()).count();
    let want_ratio = sr_frames as f64 / n as f64;
    eprintln!(
        "{n} frames in {:.1} s, {sr_frames} with SR: expected ratio {want_ratio:.4}",
        t_traffic.elapsed().as_secs_f64()
    );
    assert!(
        sr_frames > 0 && sr_frames < n,
        "baseline frames never use SR and dynamic ones should: {sr_frames}/{n}"
    );
    assert!(
        responses
            .iter()
            .any(|r| r.mode == "adaptive" && r.decision.as_ref().is_some_and(|d| d.sr_on && d.far_yield >= 0)),
        "no adaptive frame ran its far pass"
    );
    // From here on, each answer should come within a few scrapes/evaluations.
    let deadline = Instant::now() + Duration::from_secs(30);

    // Wait for a scrape after the last frame, then the SR activation ratio (from that same
    // scrape) must be the one the sidecar computed over all the frames.
    prom.poll(r#"sum(farsight_frames_total{job="farsight", camera="prom-cam"})"#, deadline, |r| {
        (r.first().map(sample_value) == Some(n as f64)).then_some(())
    });
    let got = prom.poll(
        r#"farsight_sr_activation_ratio{job="farsight", camera="prom-cam"}"#,
        deadline,
        |r| {
            let v = r.first().map(sample_value)?;
            ((v - want_ratio).abs() < 1e-9).then_some(v)
        },
    );
    eprintln!("prometheus: farsight_sr_activation_ratio{{camera=\"prom-cam\"}} = {got}");
    // The burst's frames share one capture time, which says nothing of the camera's period: the
    // budget stays the default period's (100 ms) less the margin and the measured tail, never 0.
    let budget = prom.poll(
        r#"farsight_frame_budget_seconds{job="farsight", camera="prom-rt"}"#,
        deadline,
        |r| r.first().map(sample_value),
    );
    assert!(budget > 0.0 && budget <= 0.1, "frame budget {budget} s");

    // Latency quantiles from the histogram buckets.
    let p95 = prom.poll(
        r#"histogram_quantile(0.95, sum by (le) (rate(farsight_frame_duration_seconds_bucket{job="farsight"}[1m])))"#,
        deadline,
        |r| {
            let v = r.first().map(sample_value)?;
            (v.is_finite() && v > 0.0).then_some(v)
        },
    );
    eprintln!("prometheus: p95 frame time (rate over 1m) = {p95:.3} s");
    // The quantile from the cumulative buckets once every frame is in them, against the one the
    // answers' own pipeline times give through Prometheus' interpolation rule, computed here.
    prom.poll(r#"sum(farsight_frame_duration_seconds_count{job="farsight"})"#, deadline, |r| {
        (r.first().map(sample_value) == Some(frame_s.len() as f64)).then_some(())
    });
    let all_p95 = prom.poll(
        r#"histogram_quantile(0.95, sum by (le) (farsight_frame_duration_seconds_bucket{job="farsight"}))"#,
        deadline,
        |r| r.first().map(sample_value).filter(|v| v.is_finite()),
    );
    let want = bucket_quantile(0.95, &frame_s, &LATENCY_BUCKETS);
    eprintln!(
        "prometheus: p95 frame time over all {} frames = {all_p95:.4} s; from the answers' timings {want:.4} s (slowest {:.3} s)",
        frame_s.len(),
        frame_s.iter().copied().fold(0.0, f64::max)
    );
    assert!(
        (all_p95 - want).abs() <= 1e-6 * want.max(1.0),
        "p95 {all_p95} s, but the answers' own times give {want} s"
    );
    let stages = prom.poll(
        r#"histogram_quantile(0.5, sum by (le, stage) (rate(farsight_stage_duration_seconds_bucket{job="farsight"}[1m])))"#,
        deadline,
        |r| {
            let mut s: Vec<String> = r
                .iter()
                .filter(|x| sample_value(x).is_finite())
                .filter_map(|x| x["metric"]["stage"].as_str().map(String::from))
                .collect();
            s.sort();
            (s.len() == 6).then_some(s)
        },
    );
    assert_eq!(stages, ["far", "fusion", "near", "sr", "stereo", "tiling"]);

    // Every dashboard query is valid PromQL for this Prometheus, and every panel has data (the
    // traffic holds every mode).
    for (title, q) in &queries {
        let r = prom.poll(q, deadline, |r| (!r.is_empty()).then_some(r.len()));
        eprintln!("panel {title:?}: {r} series");
    }

    // The fleet view: the recording rules of fleet.yml under the sidecar's vehicle label, and
    // every query of the fleet dashboard.
    let fleet_ratio = prom.poll(
        r#"vehicle_camera:farsight_sr_activation:ratio_rate5m{camera="prom-cam"}"#,
        deadline,
        |r| {
            let v = r.first().map(sample_value)?;
            // The rule's first evaluations may see a window with no SR frame yet: wait for one.
            (v.is_finite() && v > 0.0 && r.len() == 1).then(|| (v, r[0]["metric"]["vehicle"].clone()))
        },
    );
    eprintln!("prometheus: fleet SR activation {fleet_ratio:?}");
    assert_eq!(fleet_ratio.1, "test-car");
    // The rule is a ratio of rates, and rate() extrapolates each series to the window's edges;
    // farsight_frames_total has one series per mode, started at different times. Over a test's
    // few minutes the rule may pass the counters' own ratio by several %, even above 1 (1.08 seen
    // on a loaded 2-core machine), so it is held to the counters' ratio within 0.25 instead.
    let counted = prom.poll(
        r#"sum(farsight_sr_activations_total{camera="prom-cam"}) / sum(farsight_frames_total{camera="prom-cam"})"#,
        deadline,
        |r| r.first().map(sample_value).filter(|v| v.is_finite() && *v > 0.0 && *v <= 1.0),
    );
    assert!(
        fleet_ratio.0 > 0.0 && (fleet_ratio.0 - counted).abs() <= 0.25,
        "{fleet_ratio:?} against the counters' {counted}"
    );
    for (title, q) in &fleet_queries {
        let r = prom.poll(q, deadline, |r| r.iter().any(|x| sample_value(x).is_finite()).then_some(r.len()));
        eprintln!("fleet panel {title:?}: {r} series");
    }

    // The alert and recording rules loaded and evaluate without errors.
    let (code, body) = common::http_get(prom.addr, "/api/v1/rules").expect("rules API");
    assert_eq!(code, 200, "{body}");
    let rules: serde_json::Value = serde_json::from_str(&body).unwrap();
    let names: Vec<&str> = rules["data"]["groups"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|g| g["rules"].as_array().unwrap())
        .filter_map(|r| r["name"].as_str())
        .collect();
    for want in [
        "FarsightFarYieldCaptureLow",
        "FarsightFrameLatencyOverBudget",
        "FarsightErrorRateHigh",
        "farsight:frame_duration_seconds:p95_5m",
        "vehicle_camera:farsight_sr_activation:ratio_rate5m",
        "vehicle_camera:farsight_far_yield_per_far_path_second:ratio_rate5m",
        "fleet_phase:farsight_learner_cameras:count",
    ] {
        assert!(names.contains(&want), "{want} not loaded: {names:?}");
    }
    let unhealthy = |v: &serde_json::Value| -> Vec<String> {
        v["data"]["groups"]
            .as_array()
            .into_iter()
            .flatten()
            .flat_map(|g| g["rules"].as_array().cloned().unwrap_or_default())
            .filter(|r| r["health"] != "ok")
            .map(|r| format!("{} {} {}", r["name"], r["health"], r["lastError"]))
            .collect()
    };
    loop {
        let (_, body) = common::http_get(prom.addr, "/api/v1/rules").expect("rules API");
        let bad = unhealthy(&serde_json::from_str(&body).unwrap());
        if bad.is_empty() {
            break;
        }
        assert!(Instant::now() < deadline, "rules not healthy: {bad:?}");
        std::thread::sleep(Duration::from_millis(500));
    }
    eprintln!("done in {:.1} s", t0.elapsed().as_secs_f64());
    drop(prom);
    drop(server);
}
