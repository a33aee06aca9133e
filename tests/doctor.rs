//! `farsight doctor` on real files, through the real binary: a good installation, a missing
//! model, a corrupt model (a models folder with a bad file and a set-up record), an unwritable
//! learner database and a busy port, each with its named line and exit code; the summary `serve`
//! logs at start and `/healthz?verbose`; and the CPU rule of the library against the set-up's
//! (deploy/convert/cpu_int8.py) on recorded /proc/cpuinfo heads.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// `farsight doctor ARGS` with ephemeral listen ports and a fresh learner database unless the
/// test gives its own.
fn doctor(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_farsight"));
    cmd.arg("doctor").env("RUST_LOG", "warn").envs(env.iter().copied());
    if !args.contains(&"--grpc-addr") {
        cmd.args(["--grpc-addr", "127.0.0.1:0"]);
    }
    if !args.contains(&"--http-addr") {
        cmd.args(["--http-addr", "127.0.0.1:0"]);
    }
    if !args.contains(&"--db") {
        cmd.arg("--db").arg(common::temp_db());
    }
    cmd.args(args).output().expect("farsight doctor")
}

/// Asserts the exit code and a one-line stderr `error: …` holding every needle; returns stdout.
fn fails(out: &Output, code: i32, needles: &[&str]) -> String {
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(out.status.code(), Some(code), "stdout:\n{stdout}\nstderr:\n{stderr}");
    let lines: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error: ")).collect();
    assert_eq!(lines.len(), 1, "{stderr}");
    for n in needles {
        assert!(lines[0].contains(n), "{:?} lacks {n:?}", lines[0]);
    }
    stdout
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("farsight-doctor-{}-{name}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn a_good_installation_passes_and_says_what_it_is() {
    let out = doctor(&[], &[]);
    let table = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "{table}\n{}", String::from_utf8_lossy(&out.stderr));
    eprintln!("{table}");
    for needle in [
        "farsight",
        "commit",
        "int8 format",
        "onnx runtime  1.",
        "CPUExecutionProvider",
        "opencv",
        "ffmpeg",
        "config/default.toml (embedded)",
        "nanodet.onnx [detect.near.model, detect.far.model]",
        "learner db    ok",
        "serve would start",
    ] {
        assert!(table.contains(needle), "{needle:?} missing from\n{table}");
    }
    // The same as JSON, with the environment as a configuration source.
    let out = doctor(&["--format", "json"], &[("FARSIGHT__PIPELINE__MODE", "\"dynamic\"")]);
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("doctor --format json");
    assert!(v["blocker"].is_null(), "{v}");
    assert_eq!(v["farsight"]["version"], env!("CARGO_PKG_VERSION"));
    assert!(v["onnx_runtime"]["providers"]
        .as_array()
        .unwrap()
        .iter()
        .any(|p| p == "CPUExecutionProvider"));
    let sources = v["config"].as_array().unwrap();
    assert_eq!(sources[0]["kind"], "embedded");
    assert!(
        sources
            .iter()
            .any(|s| s["var"] == "FARSIGHT__PIPELINE__MODE" && s["key"] == "pipeline.mode"),
        "{sources:?}"
    );
    let models = v["models"].as_array().unwrap();
    let near = models.iter().find(|m| m["named_by"][0] == "detect.near.model").unwrap();
    assert_eq!(near["required"], true);
    assert_eq!(near["state"], "ok", "{near}");
    // Recomputed, and the set-up's record agrees.
    assert_eq!(near["sha256"], near["record"]["sha256"]);
    // The CPU line follows the set-up's rule for this CPU.
    let cpu = farsight::cpu::CpuInfo::this_machine().unwrap();
    assert_eq!(v["cpu"]["int8_format"], cpu.int8_format().format);
}

#[test]
fn a_missing_model_is_named_and_exits_2() {
    let out = doctor(&[], &[("FARSIGHT__DETECT__NEAR__MODEL", "/nonexistent/near.onnx")]);
    let table = fails(&out, 2, &["model /nonexistent/near.onnx (detect.near.model): missing"]);
    assert!(table.contains("serve would not start"), "{table}");
    // An optional model that is missing is listed but never fails it.
    let out = doctor(&[], &[("FARSIGHT__SR__X4__MODEL", "/nonexistent/x4.onnx")]);
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{table}");
    assert!(table.contains("missing     optional /nonexistent/x4.onnx [sr.x4.model]"), "{table}");
    // The same model as the engine the configuration loads fails it.
    let out = doctor(
        &[],
        &[
            ("FARSIGHT__SR__X4__MODEL", "/nonexistent/x4.onnx"),
            ("FARSIGHT__SR__X4__ENGINE", "\"onnx\""),
        ],
    );
    fails(&out, 2, &["/nonexistent/x4.onnx (sr.x4.model): missing"]);
    // Without ONNX Runtime nothing loads: named before the models (exit 3).
    let out = doctor(&[], &[("FARSIGHT__RUNTIME__ORT_DYLIB", "/nonexistent/libonnxruntime.so")]);
    fails(&out, 3, &["onnx runtime library /nonexistent/libonnxruntime.so: not found"]);
}

#[test]
fn a_corrupt_model_is_named_by_its_sha256_and_exits_2() {
    // A models folder of its own: a file whose bytes are not those the set-up recorded.
    let root = tmp("corrupt");
    std::fs::create_dir_all(root.join("models")).unwrap();
    std::fs::create_dir_all(root.join("status")).unwrap();
    std::fs::write(root.join("models/near.onnx"), b"not the model the set-up installed").unwrap();
    let good = "4bd8d86b2188c623c9530dd4208cd92318b727e867555386d7688e7b64f27304";
    std::fs::write(root.join("status/near.onnx"), format!("status=ok\nsha256={good}\ncheck=pinned\n")).unwrap();
    let near = root.join("models/near.onnx");
    let out = doctor(&[], &[("FARSIGHT__DETECT__NEAR__MODEL", near.to_str().unwrap())]);
    let actual = farsight::install::sha256_file(&near).unwrap();
    fails(
        &out,
        2,
        &[
            &format!("model {} (detect.near.model): corrupt", near.display()),
            &format!("sha256 {actual} differs from the set-up's record {good}"),
        ],
    );
    // An unavailable model the configuration loads: its record's reason and log.
    std::fs::remove_file(&near).unwrap();
    std::fs::write(
        root.join("status/near.onnx"),
        "status=unavailable\nreason=PSNR 26.78 dB < 44\nlog=/tmp/setup-near.log\n",
    )
    .unwrap();
    let out = doctor(&[], &[("FARSIGHT__DETECT__NEAR__MODEL", near.to_str().unwrap())]);
    fails(&out, 2, &["unavailable: PSNR 26.78 dB < 44 (set-up log: /tmp/setup-near.log)"]);
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn an_unwritable_learner_database_is_named_and_exits_4() {
    let root = tmp("db");
    // Its folder would have to be made inside a regular file.
    let file = root.join("a-file");
    std::fs::write(&file, b"x").unwrap();
    let db = file.join("learner.db");
    let out = doctor(&["--db", db.to_str().unwrap()], &[]);
    fails(
        &out,
        4,
        &[&format!(
            "learner database {}: cannot be created: {} is not a folder",
            db.display(),
            file.display()
        )],
    );
    // A file that is not a SQLite database.
    let junk = root.join("junk.db");
    std::fs::write(&junk, vec![7u8; 4096]).unwrap();
    let out = doctor(&["--db", junk.to_str().unwrap()], &[]);
    fails(&out, 4, &[&format!("learner database {}: does not open", junk.display())]);
    // Unchanged by the check.
    assert_eq!(std::fs::read(&junk).unwrap(), vec![7u8; 4096]);
    assert!(!Path::new(&format!("{}-wal", junk.display())).exists());
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn a_busy_port_is_named_and_exits_5() {
    let busy = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = busy.local_addr().unwrap().to_string();
    let out = doctor(&["--http-addr", &addr], &[]);
    fails(&out, 5, &[&format!("server.http_addr {addr}: in use")]);
    drop(busy);
}

/// The set-up's choice, from deploy/convert/cpu_int8.py.
fn setup_choice(cpuinfo: &Path) -> Vec<String> {
    let out = Command::new("python3")
        .arg(Path::new(ROOT).join("deploy/convert/cpu_int8.py"))
        .arg("--cpuinfo")
        .arg(cpuinfo)
        .output()
        .expect("python3");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout)
        .trim_end()
        .split('\t')
        .map(String::from)
        .collect()
}

#[test]
fn the_library_and_the_setup_choose_the_same_int8_format() {
    let dir = Path::new(ROOT).join("tests/fixtures/cpuinfo");
    for file in ["amd-epyc-avx2.txt", "intel-xeon-6975p-vnni.txt", "intel-xeon-e5-2670-no-avx2.txt"] {
        let setup = setup_choice(&dir.join(file));
        let cpu = farsight::cpu::CpuInfo::read(&dir.join(file)).unwrap();
        let ours = cpu.int8_format();
        assert_eq!(
            (ours.format, cpu.model.as_str(), cpu.flags_line(), ours.reason.as_str()),
            (setup[0].as_str(), setup[1].as_str(), setup[2].clone(), setup[3].as_str()),
            "{file}"
        );
    }
}

#[test]
fn serve_logs_the_summary_once_and_healthz_carries_the_model_checks() {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_farsight"));
    cmd.args(["serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--db"])
        .arg(common::temp_db())
        .env("RUST_LOG", "info")
        .env("FARSIGHT__LOG__FORMAT", "json");
    let served = common::Served::start(cmd, common::temp_db().with_extension("log"));
    let (code, body) = common::http_get(served.http, "/healthz").expect("/healthz");
    assert_eq!((code, body.trim()), (200, "ok"));
    let (code, body) = common::http_get(served.http, "/healthz?verbose").expect("/healthz?verbose");
    assert_eq!(code, 200, "{body}");
    let v: serde_json::Value = serde_json::from_str(&body).expect("JSON");
    assert_eq!(v["status"], "ok");
    assert_eq!(v["ready"], true);
    assert_eq!(v["version"], env!("CARGO_PKG_VERSION"));
    let models = v["models"].as_array().unwrap();
    let near = models
        .iter()
        .find(|m| m["named_by"].as_array().unwrap().iter().any(|k| k == "detect.near.model"))
        .expect("the near detector's check");
    assert_eq!(
        (near["required"].as_bool(), near["state"].as_str()),
        (Some(true), Some("ok")),
        "{near}"
    );
    let (status, log) = served.stop();
    assert!(status.success(), "{log}");
    let installation: Vec<&str> = log.lines().filter(|l| l.contains("\"installation\"")).collect();
    assert_eq!(installation.len(), 1, "{log}");
    for field in ["\"commit\"", "\"cpu\"", "\"int8_format\"", "\"onnx_runtime\"", "\"config\""] {
        assert!(installation[0].contains(field), "{field} missing: {}", installation[0]);
    }
    assert!(log.lines().any(|l| l.contains("\"model\"") && l.contains("nanodet.onnx")), "{log}");
}

/// Cost: three doctor runs (each hashes the near model once).
#[test]
fn the_score_table_in_force_is_named_and_a_detector_of_ones_own_is_told_to_calibrate() {
    // The set-up's detectors: the shipped table, by the identity of their weights.
    let out = doctor(&[], &[]);
    let table = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "{table}");
    assert!(table.contains("score table   shipped, fitted on"), "{table}");
    // A detector of one's own (the same network copied outside the set-up cache: no set-up
    // record, so its identity is the file's hash): no table, and how to fit one.
    let near = farsight::inference::model_path("", "nanodet.onnx");
    let d = tmp("own-detector");
    let mine = d.join("mine.onnx");
    std::fs::copy(&near, &mine).unwrap();
    let mine = mine.to_str().unwrap();
    let env = [("FARSIGHT__DETECT__NEAR__MODEL", mine), ("FARSIGHT__DETECT__FAR__MODEL", mine)];
    let out = doctor(&["--format", "json"], &env);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let source = v["score_table"]["source"].as_str().unwrap();
    assert!(
        source.starts_with("none: no shipped table") && source.contains("mine.onnx (file sha256") && source.contains("farsight calibrate"),
        "{source}"
    );
    assert_eq!(v["score_table"]["magnifications"], serde_json::json!([]));
    // A score-table file that cannot be read stops serve: exit 8, naming it.
    let out = doctor(&[], &[("FARSIGHT__FUSION__SCORE_TABLE", "/nonexistent/tables.toml")]);
    fails(&out, 8, &["fusion.score_table /nonexistent/tables.toml"]);
    std::fs::remove_dir_all(&d).ok();
}
