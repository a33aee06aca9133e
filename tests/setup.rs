//! The set-up on any x86-64 it meets (deploy/models.sh): the int8 format chosen from recorded
//! `/proc/cpuinfo` heads, the non-VNNI format's PSNR bound checked on this machine whatever its
//! CPU, and an optional model that cannot be installed never failing the set-up (a copy of the
//! cache, the registries unreachable): the default configuration still detects, the engine that
//! names the model fails at start-up naming it and the set-up log, and its tests skip.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn cpu_int8(cpuinfo: &Path) -> Vec<String> {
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
fn the_int8_format_follows_the_cpu_flags() {
    let fixtures = Path::new(ROOT).join("tests/fixtures/cpuinfo");
    for (file, model, format) in [
        ("amd-epyc-avx2.txt", "AMD EPYC", "U8S8-reduce-range"),
        ("intel-xeon-6975p-vnni.txt", "Intel(R) Xeon(R) 6975P-C", "U8S8"),
        ("intel-xeon-e5-2670-no-avx2.txt", "Intel(R) Xeon(R) CPU E5-2670 0 @ 2.60GHz", "U8U8"),
    ] {
        let got = cpu_int8(&fixtures.join(file));
        eprintln!("{file}: {got:?}");
        assert_eq!(got[0], format, "{file}");
        assert_eq!(got[1], model, "{file}");
    }
    // A file without a flags line is refused by name.
    let junk = common::temp_db().with_extension("cpuinfo");
    std::fs::write(&junk, "processor : 0\n").unwrap();
    let out = Command::new("python3")
        .arg(Path::new(ROOT).join("deploy/convert/cpu_int8.py"))
        .arg("--cpuinfo")
        .arg(&junk)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no 'flags' line"));
}

/// The cache's tools venv (onnxruntime's quantiser).
fn tools_python() -> PathBuf {
    farsight::inference::cache_dir().join("venv-tools/bin/python")
}

#[test]
fn the_formats_for_cpus_without_vnni_hold_the_bound_here() {
    // U8S8-reduce-range (AVX2 without VNNI) and U8U8 (no AVX2) quantised on this machine, whatever
    // its CPU, checked against fp32 by the set-up's own check and bound (44 dB).
    let py = tools_python();
    assert!(py.is_file(), "{} missing — run deploy/setup.sh", py.display());
    let cache = farsight::inference::cache_dir();
    let fp32 = cache.join("models/esrgan-slim-x4-d2s.onnx");
    if !common::require_models(
        "the_formats_for_cpus_without_vnni_hold_the_bound_here",
        &["esrgan-slim-x4-d2s.onnx"],
    ) {
        return;
    }
    for format in ["U8S8-reduce-range", "U8U8"] {
        let out_model = common::temp_db().with_extension(format!("{format}.onnx"));
        let mut cmd = Command::new(&py);
        cmd.arg(Path::new(ROOT).join("deploy/convert/esrgan_quantize.py"))
            .arg(&fp32)
            .arg(&out_model)
            .args(["--crops", &format!("{ROOT}/deploy/convert/sr_calibration.txt")])
            .arg("--cache")
            .arg(&cache)
            .args(["--min-psnr", "44", "--format", format]);
        if let Some(d) = common::shared_data() {
            cmd.arg("--kitti").arg(d.join("kitti/object"));
        }
        let out = cmd.output().unwrap();
        let log = String::from_utf8_lossy(&out.stderr);
        let line = log.lines().find(|l| l.contains("PSNR")).unwrap_or("").to_string();
        eprintln!("{format}: {line}");
        assert!(out.status.success(), "{format}: {log}");
        assert!(out_model.is_file());
        let db: f64 = line
            .split(" dB")
            .next()
            .and_then(|l| l.rsplit(' ').next())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no PSNR in {line:?}"));
        assert!(db >= 44.0, "{format}: {db} dB");
        std::fs::remove_file(out_model).ok();
    }
}

/// A copy of the set-up cache for a run of deploy/models.sh that must not touch the real one:
/// files the run rewrites in place (stamps, records, logs) are copied, the rest hard-linked (the
/// script replaces files by rename, which leaves the originals alone), the venvs linked.
fn copy_cache(to: &Path) {
    let from = farsight::inference::cache_dir();
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(&from).unwrap() {
        let entry = entry.unwrap();
        let name = entry.file_name().to_string_lossy().to_string();
        let dst = to.join(&name);
        let status = if name.starts_with("venv-") {
            std::os::unix::fs::symlink(entry.path(), &dst).unwrap();
            continue;
        } else if ["stamps", "status", "logs", "env.sh"].contains(&name.as_str()) {
            Command::new("cp").arg("-r").arg(entry.path()).arg(&dst).status()
        } else {
            Command::new("cp").arg("-al").arg(entry.path()).arg(&dst).status()
        };
        assert!(status.unwrap().success(), "copying {name}");
    }
}

#[test]
fn an_optional_model_that_cannot_be_installed_never_breaks_the_setup() {
    let Some(data) = common::require_shared("an_optional_model_that_cannot_be_installed_never_breaks_the_setup") else {
        return;
    };
    if !common::require_models(
        "an_optional_model_that_cannot_be_installed_never_breaks_the_setup",
        &["esrgan-slim-x4-d2s-int8.onnx"],
    ) {
        return;
    }
    let copy = common::temp_db().with_extension("cache");
    copy_cache(&copy);
    // The ×4 ESRGAN models and everything they are made from are gone, and the registries are
    // unreachable: the set-up cannot make them again.
    for rel in [
        "models/esrgan-slim-x4.onnx",
        "models/esrgan-slim-x4-d2s.onnx",
        "models/esrgan-slim-x4-d2s-int8.onnx",
        "downloads/upscalerjs-esrgan-slim-1.0.0.tgz",
    ] {
        std::fs::remove_file(copy.join(rel)).ok();
    }
    for rel in ["src/esrgan-slim-1.0.0/x4", "downloads/npm-cache"] {
        std::fs::remove_dir_all(copy.join(rel)).ok();
    }
    let out = Command::new("bash")
        .arg(Path::new(ROOT).join("deploy/models.sh"))
        .env("FARSIGHT_CACHE", &copy)
        .env("npm_config_registry", "http://127.0.0.1:9/")
        .env("npm_config_fetch_retries", "0")
        .env("PIP_INDEX_URL", "http://127.0.0.1:9/simple")
        .env("PIP_RETRIES", "0")
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "the set-up failed:\n{log}");
    for m in ["esrgan-slim-x4.onnx", "esrgan-slim-x4-d2s.onnx", "esrgan-slim-x4-d2s-int8.onnx"] {
        let lines: Vec<&str> = log
            .lines()
            .filter(|l| l.contains(&format!("optional model {m} unavailable on this machine: ")))
            .collect();
        assert_eq!(lines.len(), 1, "one line for {m}:\n{log}");
        eprintln!("{}", lines[0]);
        let r = farsight::install::read(&copy.join("models").join(m)).unwrap().unwrap();
        assert!(!r.available() && r.reason.is_some() && r.log.as_deref().is_some_and(|l| Path::new(l).is_file()));
    }
    // The ×2 models and the detectors are still there and recorded as such.
    for m in ["esrgan-slim-x2-d2s-int8.onnx", "nanodet.onnx"] {
        assert!(
            farsight::install::read(&copy.join("models").join(m)).unwrap().unwrap().available(),
            "{m}"
        );
    }

    let farsight_cmd = || {
        let mut c = Command::new(env!("CARGO_BIN_EXE_farsight"));
        c.env("FARSIGHT_CACHE", &copy)
            .env_remove("ORT_DYLIB_PATH")
            .env_remove("FARSIGHT_MODELS_DIR")
            .env("FARSIGHT__LEARNER__DB", format!("\"{}\"", common::temp_db().display()))
            .args(["detect", "--kitti"])
            .arg(data.join("kitti/object"))
            .args(["--frame", "000107", "--mode", "dynamic"]);
        c
    };
    // The default configuration detects with the copy.
    let out = farsight_cmd().output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(!v["detections"].as_array().unwrap().is_empty());
    // The engine that names the missing model fails at start-up, naming it and the set-up log.
    let out = farsight_cmd()
        .env("FARSIGHT__SR__X4__ENGINE", "\"onnx\"")
        .env("FARSIGHT__SR__X4__MODEL", "\"esrgan-slim-x4-d2s-int8.onnx\"")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    eprintln!("{}", err.trim());
    assert!(
        err.contains("sr.x4.model: ")
            && err.contains("esrgan-slim-x4-d2s-int8.onnx: unavailable on this machine: ")
            && err.contains("set-up log: ")
            && err.contains("setup-esrgan-slim-x4-d2s-int8.onnx.log"),
        "{err}"
    );
    // The tests that need it skip, saying why (tests/sr.rs's guard against this cache).
    let line = common::skip_line(
        &copy.join("models"),
        "every_variant_matches_the_fp32_model_on_kitti_crops",
        &["esrgan-slim-x2.onnx", "esrgan-slim-x4.onnx"],
    )
    .expect("a SKIPPED line");
    eprintln!("{line}");
    assert!(
        line.starts_with("SKIPPED every_variant_matches_the_fp32_model_on_kitti_crops: esrgan-slim-x4.onnx unavailable on this machine: ")
    );
    std::fs::remove_dir_all(&copy).ok();
}
