//! The fleet features, for real (docs/FLEET.md): learned state exported from one sidecar's SQLite
//! database and imported as another camera into a fresh sidecar over gRPC, bad learner documents
//! refused naming the field, a KITTI evaluation split into shards and merged back into the
//! unsharded run's figures, and the Kubernetes manifests of deploy/k8s validated against the
//! Kubernetes schemas (PyPI kubernetes-validate, venv made by deploy/k8s-tools.sh) and run, shard
//! by shard, with the shell commands they hold.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::Served;
use farsight::proto::v1 as pb;
use pb::perception_client::PerceptionClient;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_farsight")
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap()
}

fn farsight(args: &[&str]) -> Command {
    let mut c = Command::new(bin());
    c.args(args).env("RUST_LOG", "warn");
    c
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

fn ok(cmd: &mut Command) -> String {
    let o = cmd.output().unwrap();
    assert!(o.status.success(), "{cmd:?} failed:\n{}", text(&o));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Runs `cmd`, which must fail with a one-line `error: …` naming `needle`.
fn refused(cmd: &mut Command, needle: &str) {
    let o = cmd.output().unwrap();
    let t = text(&o);
    assert!(!o.status.success(), "{cmd:?} should have failed:\n{t}");
    assert_eq!(o.status.code(), Some(1), "{cmd:?}: an error exit, not a crash:\n{t}");
    assert!(!t.contains("panicked"), "{cmd:?} panicked:\n{t}");
    assert!(
        t.contains("error:") && t.contains(needle),
        "{cmd:?}: expected an error naming {needle:?}, got:\n{t}"
    );
}

fn serve(db: &Path, allow_import: bool, tag: &str) -> Served {
    let mut cmd = Command::new(bin());
    cmd.args(["serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--db"])
        .arg(db)
        .env("RUST_LOG", "info")
        .env("FARSIGHT__SERVER__WORKERS", "1")
        .env("FARSIGHT__SR__X2__ENGINE", "\"bicubic\"")
        .env("FARSIGHT__SR__X4__ENGINE", "\"bicubic\"");
    if allow_import {
        cmd.arg("--allow-import");
    }
    Served::start(cmd, db.with_extension(format!("{tag}.log")))
}

async fn state(url: &str, camera: &str) -> pb::LearnerState {
    let mut c = PerceptionClient::connect(url.to_string()).await.unwrap();
    c.get_learner_state(pb::LearnerStateRequest {
        camera_id: camera.into(),
        policy: String::new(),
    })
    .await
    .unwrap()
    .into_inner()
}

/// `ImportLearner` on the sidecar at `url`.
async fn import_rpc(url: &str, json: &str, as_camera: &str, phase: &str) -> Result<pb::ImportLearnerResponse, tonic::Status> {
    let mut c = PerceptionClient::connect(url.to_string()).await.unwrap();
    let req = pb::ImportLearnerRequest {
        json: json.into(),
        as_camera_id: as_camera.into(),
        phase: phase.into(),
        replace: false,
    };
    c.import_learner(req).await.map(|r| r.into_inner())
}

/// A database with real learned state: the learner run over synthetic observations by the
/// `soak-learner` diagnostics command, then exported by `farsight learner export`.
fn learned_db(camera: &str, frames: u32) -> PathBuf {
    let db = common::temp_db();
    ok(farsight(&["soak-learner", "--frames", &frames.to_string(), "--camera-id", camera, "--db"]).arg(&db));
    db
}

#[test]
fn learned_state_moves_between_sidecars_as_another_camera() {
    let db_a = learned_db("front", 300);
    let doc_path = db_a.with_extension("front.json");
    ok(farsight(&["learner", "export", "--camera", "front", "--out"])
        .arg(&doc_path)
        .arg("--db")
        .arg(&db_a));
    let doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&doc_path).unwrap()).unwrap();
    assert_eq!(doc["version"], 3);
    assert_eq!(doc["cameras"][0]["policy"], "yield");
    assert_eq!(doc["cameras"].as_array().unwrap().len(), 1);
    let phase = doc["cameras"][0]["phase"].as_str().unwrap().to_string();
    assert_ne!(phase, "init", "300 frames should leave init: {doc}");

    let rt = rt();
    // Sidecar A serves the learned camera; ExportLearner gives the CLI's document; without
    // --allow-import, ImportLearner is refused and nothing changes.
    let a = serve(&db_a, false, "a");
    let (before, exported) = rt.block_on(async {
        let before = state(&a.url(), "front").await;
        let url = a.url();
        let mut c = PerceptionClient::connect(a.url()).await.unwrap();
        let exported = c
            .export_learner(pb::ExportLearnerRequest { camera_id: "front".into() })
            .await
            .unwrap()
            .into_inner();
        let denied = import_rpc(&url, &exported.json, "other", "").await.unwrap_err();
        assert_eq!(denied.code(), tonic::Code::PermissionDenied, "{denied:?}");
        assert!(denied.message().contains("--allow-import"), "{denied:?}");
        (before, exported)
    });
    assert_eq!(exported.cameras, 1);
    let via_rpc: serde_json::Value = serde_json::from_str(&exported.json).unwrap();
    assert_eq!(via_rpc["cameras"], doc["cameras"], "ExportLearner and `learner export --db` differ");
    assert_eq!(before.phase, phase);
    assert_eq!(before.frames_seen, 300);
    // The database is in use: a direct import into it is refused.
    refused(
        farsight(&["learner", "import", "--as", "x", "--db"]).arg(&db_a).arg(&doc_path),
        "in use by another process",
    );
    a.stop();

    // Sidecar B on a fresh database, import allowed: the camera arrives as "rear".
    let db_b = common::temp_db();
    let b = serve(&db_b, true, "b");
    rt.block_on(async {
        let url = b.url();
        let resp = import_rpc(&url, &exported.json, "rear", "").await.unwrap();
        assert_eq!(resp.cameras.len(), 1);
        let after = state(&b.url(), "rear").await;
        assert_eq!(resp.cameras[0], after);
        assert_eq!(
            after,
            pb::LearnerState {
                camera_id: "rear".into(),
                ..before.clone()
            }
        );
        // Again without replace: ALREADY_EXISTS; a bad document: INVALID_ARGUMENT naming the
        // field; neither touches the imported state.
        let again = import_rpc(&url, &exported.json, "rear", "").await.unwrap_err();
        assert_eq!(again.code(), tonic::Code::AlreadyExists, "{again:?}");
        assert!(again.message().contains("rear"), "{again:?}");
        let bad = import_rpc(&url, &exported.json.replacen("\"version\": 3", "\"version\": 7", 1), "", "")
            .await
            .unwrap_err();
        assert_eq!(bad.code(), tonic::Code::InvalidArgument, "{bad:?}");
        assert!(bad.message().contains("version: 7 is not supported"), "{bad:?}");
        let bad = import_rpc(&url, &exported.json, "", "sleep").await.unwrap_err();
        assert_eq!(bad.code(), tonic::Code::InvalidArgument, "{bad:?}");
        assert!(bad.message().contains("phase"), "{bad:?}");
        assert_eq!(state(&b.url(), "rear").await, after);
    });
    let (status, log) = b.stop();
    assert!(status.success(), "{log}");

    // It was persisted: B's database now exports the same camera under its new name.
    let out = ok(farsight(&["learner", "export", "--db"]).arg(&db_b));
    let back: serde_json::Value = serde_json::from_str(&out).unwrap();
    let mut want = doc["cameras"].clone();
    want[0]["camera_id"] = "rear".into();
    assert_eq!(back["cameras"], want);
}

#[test]
fn bad_learner_documents_are_refused_naming_the_field() {
    let db = learned_db("front", 80);
    let good = ok(farsight(&["learner", "export", "--db"]).arg(&db));
    let dir = db.with_extension("docs");
    std::fs::create_dir_all(&dir).unwrap();
    let target = common::temp_db();
    let import = |name: &str, body: &str, extra: &[&str]| {
        let p = dir.join(name);
        std::fs::write(&p, body).unwrap();
        let mut c = farsight(&["learner", "import"]);
        c.args(extra).arg("--db").arg(&target).arg(&p);
        c
    };
    let exported = || ok(farsight(&["learner", "export", "--db"]).arg(&target));
    refused(
        &mut import("v4.json", &good.replacen("\"version\": 3", "\"version\": 4", 1), &[]),
        "version: 4 is not supported",
    );
    // A gate policy this farsight does not know is refused, naming the allowed ones.
    refused(
        &mut import(
            "policy.json",
            &good.replacen("\"policy\": \"yield\"", "\"policy\": \"oracle\"", 1),
            &[],
        ),
        "cameras[0].policy: unknown variant `oracle`, expected `yield` or `paper`",
    );
    // A document of the activation-ratio learner (version 1) is refused, saying why.
    refused(
        &mut import("v1.json", &good.replacen("\"version\": 3", "\"version\": 1", 1), &[]),
        "version: 1 is a document of the activation-ratio learner",
    );
    refused(
        &mut import("trunc.json", &good[..good.len() / 2], &[]),
        "trunc.json: not a JSON document",
    );
    // Weights: out of range, unknown feature, not a number (JSON has no NaN: not a document).
    let g: serde_json::Value = serde_json::from_str(&good).unwrap();
    let bias = g["cameras"][0]["weights"]["bias"].to_string();
    let with_bias = |v: &str| good.replacen(&format!("\"bias\": {bias}"), &format!("\"bias\": {v}"), 1);
    refused(
        &mut import("w-big.json", &with_bias("1e6"), &[]),
        "cameras[0].weights.bias: 1000000 is not a weight within ±50",
    );
    refused(&mut import("w-nan.json", &with_bias("NaN"), &[]), "w-nan.json: not a JSON document");
    refused(
        &mut import("w-name.json", &good.replacen("\"bias\":", "\"tracks\":", 1), &[]),
        "cameras[0].weights.tracks: unknown feature",
    );
    let cost = g["cameras"][0]["cost_ms"].to_string();
    refused(
        &mut import(
            "cost.json",
            &good.replacen(&format!("\"cost_ms\": {cost}"), "\"cost_ms\": -5", 1),
            &[],
        ),
        "cameras[0].cost_ms: -5 is not a time in ms",
    );
    let mut twice: serde_json::Value = serde_json::from_str(&good).unwrap();
    let cam = twice["cameras"][0].clone();
    twice["cameras"].as_array_mut().unwrap().push(cam);
    refused(
        &mut import("twice.json", &twice.to_string(), &[]),
        "cameras[1].camera_id: camera \"front\" appears more than once",
    );
    let mut two = twice.clone();
    two["cameras"][1]["camera_id"] = "front-2".into();
    refused(
        &mut import("two-as.json", &two.to_string(), &["--as", "x"]),
        "cameras: 2 cameras; a new camera id (--as, as_camera_id) renames exactly one",
    );
    // Nothing above wrote anything: the target is still empty (or absent).
    if target.exists() {
        assert_eq!(
            serde_json::from_str::<serde_json::Value>(&exported()).unwrap()["cameras"],
            serde_json::json!([])
        );
    }
    // The good document goes in; a second time only with --replace.
    ok(&mut import("good.json", &good, &[]));
    let first = exported();
    refused(&mut import("good.json", &good, &[]), "already has learned state");
    assert_eq!(exported(), first, "a refused import changed the database");
    ok(&mut import("good.json", &good, &["--replace", "--phase", "learn"]));
    let v: serde_json::Value = serde_json::from_str(&exported()).unwrap();
    assert_eq!(v["cameras"][0]["phase"], "learn");

    // merge: the median seed of two databases' cameras, itself a valid document.
    let db2 = learned_db("side", 150);
    let other = db2.with_extension("side.json");
    ok(farsight(&["learner", "export", "--out"]).arg(&other).arg("--db").arg(&db2));
    let seed = ok(farsight(&["learner", "merge", "--as", "seed"])
        .arg(dir.join("good.json"))
        .arg(&other));
    let s: serde_json::Value = serde_json::from_str(&seed).unwrap();
    assert_eq!(s["cameras"][0]["camera_id"], "seed");
    assert_eq!(s["cameras"][0]["phase"], "init");
    let a: serde_json::Value = serde_json::from_str(&good).unwrap();
    let b: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&other).unwrap()).unwrap();
    for k in ["bias", "near_small", "crop_area"] {
        let w = |d: &serde_json::Value| d["cameras"][0]["weights"][k].as_f64().unwrap();
        let mid = (w(&a) + w(&b)) / 2.0;
        assert!((w(&s) - mid).abs() < 1e-12, "{k}: {s}");
    }
    let mid = (a["cameras"][0]["bar_per_ms"].as_f64().unwrap() + b["cameras"][0]["bar_per_ms"].as_f64().unwrap()) / 2.0;
    assert!((s["cameras"][0]["bar_per_ms"].as_f64().unwrap() - mid).abs() < 1e-15, "{s}");
    ok(&mut import("seed.json", &seed, &[]));
    refused(
        farsight(&["learner", "merge", "--as", "seed"]).arg(dir.join("twice.json")),
        "appears more than once",
    );
}

// ---- sharded evaluation and deploy/k8s ----

/// The documents of a YAML file, as JSON, read with PyYAML from the kubernetes-validate venv.
fn yaml_docs(venv: &Path, file: &Path) -> Vec<serde_json::Value> {
    let out = ok(Command::new(venv.join("bin/python"))
        .args([
            "-c",
            "import json, sys, yaml; print(json.dumps([d for d in yaml.safe_load_all(open(sys.argv[1])) if d]))",
        ])
        .arg(file));
    serde_json::from_str(&out).unwrap()
}

fn k8s_venv() -> PathBuf {
    let v = farsight::inference::cache_dir().join("venv-k8s");
    assert!(
        v.join("bin/kubernetes-validate").is_file(),
        "{} missing — run deploy/setup.sh (deploy/k8s-tools.sh makes it)",
        v.display()
    );
    v
}

/// The one container of a Job's pod template: its shell script and environment.
fn job_script(job: &serde_json::Value) -> (String, BTreeMap<String, String>) {
    let c = &job["spec"]["template"]["spec"]["containers"][0];
    assert_eq!(c["command"], serde_json::json!(["/bin/sh", "-c"]), "{c}");
    let script = c["args"][0].as_str().unwrap().to_string();
    let env = c["env"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| (e["name"].as_str().unwrap().to_string(), e["value"].as_str().unwrap().to_string()))
        .collect();
    (script, env)
}

/// Runs a Job's script as its pod would: `sh -c`, its env with `over` on top, our farsight first
/// on PATH.
fn run_script(script: &str, env: &BTreeMap<String, String>, over: &[(&str, String)]) -> Output {
    let bindir = Path::new(bin()).parent().unwrap();
    let path = format!("{}:{}", bindir.display(), std::env::var("PATH").unwrap_or_default());
    let mut c = Command::new("/bin/sh");
    c.args(["-c", script]).envs(env).env("PATH", path).env("RUST_LOG", "warn");
    for (k, v) in over {
        c.env(k, v);
    }
    c.env_remove("FARSIGHT__LOG__FORMAT");
    c.output().unwrap()
}

struct K8s {
    shards: serde_json::Value,
    merge: serde_json::Value,
}

fn k8s_manifests() -> K8s {
    let venv = k8s_venv();
    let dir = repo().join("deploy/k8s");
    let files: Vec<PathBuf> = ["volumes.yaml", "eval-shards.yaml", "eval-merge.yaml"]
        .iter()
        .map(|f| dir.join(f))
        .collect();
    let o = Command::new(venv.join("bin/kubernetes-validate"))
        .args(["--strict", "--kubernetes-version", "1.29"])
        .args(&files)
        .output()
        .unwrap();
    assert!(o.status.success(), "kubernetes-validate refused deploy/k8s:\n{}", text(&o));
    let shards = yaml_docs(&venv, &files[1]).remove(0);
    let merge = yaml_docs(&venv, &files[2]).remove(0);
    let (_, se) = job_script(&shards);
    let (_, me) = job_script(&merge);
    assert_eq!(shards["spec"]["completionMode"], "Indexed");
    assert_eq!(
        se["SHARDS"],
        shards["spec"]["completions"].to_string(),
        "eval-shards.yaml: SHARDS must equal spec.completions"
    );
    assert_eq!(me["SHARDS"], se["SHARDS"], "eval-merge.yaml's SHARDS is not eval-shards.yaml's");
    assert_eq!(me["RUN"], se["RUN"], "eval-merge.yaml's RUN is not eval-shards.yaml's");
    // Every claim the pods mount exists in volumes.yaml.
    let claims: Vec<String> = yaml_docs(&venv, &files[0])
        .iter()
        .map(|d| d["metadata"]["name"].as_str().unwrap().to_string())
        .collect();
    for job in [&shards, &merge] {
        for v in job["spec"]["template"]["spec"]["volumes"].as_array().unwrap() {
            if let Some(c) = v["persistentVolumeClaim"]["claimName"].as_str() {
                assert!(claims.iter().any(|n| n == c), "claim {c} not in volumes.yaml");
            }
        }
    }
    K8s { shards, merge }
}

#[test]
fn k8s_manifests_validate_and_their_indices_cover_every_frame_once() {
    let Some(data) = common::require_shared("k8s index wiring") else {
        return;
    };
    let kitti = data.join("kitti/object");
    let k = k8s_manifests();
    let (script, env) = job_script(&k.shards);
    let n: usize = env["SHARDS"].parse().unwrap();
    let all: Vec<String> = ok(farsight(&["eval", "--list-frames", "--kitti"]).arg(&kitti))
        .lines()
        .map(String::from)
        .collect();
    assert!(all.len() > n, "{} frames", all.len());
    let mut seen: BTreeMap<String, usize> = BTreeMap::new();
    for index in 0..n {
        let o = run_script(
            &script,
            &env,
            &[
                ("JOB_COMPLETION_INDEX", index.to_string()),
                ("KITTI", kitti.display().to_string()),
                ("RESULTS", std::env::temp_dir().display().to_string()),
                ("FARSIGHT_LIST_FRAMES", "1".into()),
            ],
        );
        assert!(o.status.success(), "index {index}:\n{}", text(&o));
        let frames: Vec<String> = String::from_utf8_lossy(&o.stdout).lines().map(String::from).collect();
        // Stable order: every N-th frame of the full list, from the (index+1)-th.
        let want: Vec<String> = all.iter().skip(index).step_by(n).cloned().collect();
        assert_eq!(frames, want, "index {index}");
        for f in frames {
            *seen.entry(f).or_default() += 1;
        }
    }
    assert_eq!(seen.len(), all.len(), "some frames in no shard");
    assert!(seen.values().all(|&c| c == 1), "frames in two shards: {seen:?}");
    // A --shard that is not I/N with 1 ≤ I ≤ N is a usage error naming the option.
    for bad in ["0/2", "3/2", "1/0", "a/b", "2", "1/2/3"] {
        let o = farsight(&["eval", "--list-frames", "--shard", bad, "--kitti"])
            .arg(&kitti)
            .output()
            .unwrap();
        let t = text(&o);
        assert!(!o.status.success() && !t.contains("panicked"), "--shard {bad}: {t}");
        assert!(t.contains("--shard") && t.contains("is not I/N"), "--shard {bad}: {t}");
    }
}

fn report(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// `eval --shard 1/2` and `2/2`, run through the Indexed Job's own script, merged through the
/// merge Job's script (`farsight report merge`), equal the unsharded run.
#[test]
fn two_shards_merged_equal_the_unsharded_eval() {
    let Some(data) = common::require_shared("sharded eval") else {
        return;
    };
    let kitti = data.join("kitti/object");
    let k = k8s_manifests();
    let results = common::temp_db().with_extension("results");
    let whole = results.join("whole");
    ok(farsight(&["eval", "--modes", "baseline", "--overlays", "1", "--kitti"])
        .arg(&kitti)
        .arg("--out")
        .arg(&whole));

    let (script, env) = job_script(&k.shards);
    let common_env = |i: usize| {
        vec![
            ("JOB_COMPLETION_INDEX", i.to_string()),
            ("SHARDS", "2".to_string()),
            ("MODES", "baseline".to_string()),
            ("KITTI", kitti.display().to_string()),
            ("RESULTS", results.display().to_string()),
            ("RUN", "t".to_string()),
        ]
    };
    // --overlays is the CLI default's 3 in the Job; the whole run above draws 1, so add it.
    let script = script.replace("--modes \"$MODES\"", "--modes \"$MODES\" --overlays 1");
    for i in 0..2 {
        let o = run_script(&script, &env, &common_env(i));
        assert!(o.status.success(), "shard {}:\n{}", i + 1, text(&o));
    }
    let (mscript, menv) = job_script(&k.merge);
    let o = run_script(
        &mscript,
        &menv,
        &[
            ("SHARDS", "2".into()),
            ("RESULTS", results.display().to_string()),
            ("RUN", "t".into()),
        ],
    );
    assert!(o.status.success(), "merge:\n{}", text(&o));
    let merged_dir = results.join("t/merged");
    let merged = report(&merged_dir.join("report.json"));
    let whole_r = report(&whole.join("report.json"));
    let s1 = report(&results.join("t/shard-1/report.json"));
    let s2 = report(&results.join("t/shard-2/report.json"));
    let frames = whole_r["dataset"]["frames"].as_u64().unwrap();
    assert_eq!(
        s1["dataset"]["frames"].as_u64().unwrap() + s2["dataset"]["frames"].as_u64().unwrap(),
        frames
    );
    assert_eq!(merged["dataset"], whole_r["dataset"]);
    let (m, w) = (&merged["modes"][0], &whole_r["modes"][0]);
    assert_eq!(m["mode"], "baseline");
    assert_eq!(m["frames"], w["frames"]);
    for key in ["iou", "kitti_iou"] {
        let (me, we) = (&m["eval"][key], &w["eval"][key]);
        for (mb, wb) in me["bins"].as_array().unwrap().iter().zip(we["bins"].as_array().unwrap()) {
            for f in ["name", "gt", "tp", "fp", "ignored", "ap40"] {
                assert_eq!(mb[f], wb[f], "{key} bin {}: {f}", wb["name"]);
            }
        }
        assert_eq!(me["all"], we["all"], "{key}: all");
        assert_eq!(me["difficulty"], we["difficulty"], "{key}: difficulty");
        assert_eq!(me["groups"], we["groups"], "{key}: groups");
    }
    // The shards alone do not add up to AP: the merge is not a sum of the shards' figures.
    let gt = |r: &serde_json::Value| r["modes"][0]["eval"]["iou"]["all"]["gt"].as_u64().unwrap();
    assert_eq!(gt(&s1) + gt(&s2), gt(&whole_r));
    // Per-frame rows: the same frames in the same order with the same counts.
    let rows = |r: &serde_json::Value| -> Vec<(String, u64, u64, u64)> {
        r["modes"][0]["per_frame"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| {
                (
                    f["frame"].as_str().unwrap().to_string(),
                    f["detections"].as_u64().unwrap(),
                    f["tp"].as_u64().unwrap_or(u64::MAX),
                    f["fp"].as_u64().unwrap_or(u64::MAX),
                )
            })
            .collect()
    };
    assert_eq!(rows(&merged), rows(&whole_r));
    // The same files: COCO, charts, overlays.
    let names = |d: &Path| -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| !n.starts_with("shard") && !n.starts_with("depth_"))
            .collect();
        v.sort();
        v
    };
    assert_eq!(names(&merged_dir), names(&whole));
    for f in ["gt_coco.json", "results_baseline.json"] {
        assert_eq!(report(&merged_dir.join(f)), report(&whole.join(f)), "{f}");
    }
    // Shards of two different runs, or one shard twice, are refused.
    let o = farsight(&["report", "merge", "--out"])
        .arg(results.join("x"))
        .arg(results.join("t/shard-1"))
        .arg(results.join("t/shard-1"))
        .output()
        .unwrap();
    assert!(!o.status.success() && text(&o).contains("error:"), "{}", text(&o));
    // A shard missing, a folder that is no shard, a damaged shard.json: refused naming it.
    let merge = |dirs: &[PathBuf]| {
        let mut c = farsight(&["report", "merge", "--out"]);
        c.arg(results.join("x")).args(dirs);
        c
    };
    refused(&mut merge(&[results.join("t/shard-1")]), "report merge");
    refused(&mut merge(&[results.join("t/shard-1"), whole.clone()]), "shard.json");
    let broken = results.join("t/broken");
    std::fs::create_dir_all(&broken).unwrap();
    let s2 = std::fs::read_to_string(results.join("t/shard-2/shard.json")).unwrap();
    std::fs::write(broken.join("shard.json"), &s2[..s2.len() / 2]).unwrap();
    refused(&mut merge(&[results.join("t/shard-1"), broken.clone()]), "broken/shard.json");
    let _ = std::fs::remove_dir_all(&results);
}
