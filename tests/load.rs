//! Overload on loopback with the real binary: `farsight load --spawn` starts `farsight serve`,
//! runs 8 mixed loops (4 DetectStream, 4 unary Detect) for 8 s against 2 workers and a
//! 4-frame queue (more loops than slots: unary calls get refused), and stops the server with
//! SIGTERM. Only OK and RESOURCE_EXHAUSTED may occur,
//! the server's memory stays bounded and it exits cleanly.

mod common;

use std::process::Command;

#[test]
fn overload_answers_only_ok_or_resource_exhausted() {
    let json = common::temp_db().with_extension("load.json");
    let out = Command::new(env!("CARGO_BIN_EXE_farsight"))
        .args([
            "load",
            "--spawn",
            "--db",
            common::temp_db().to_str().unwrap(),
            "--streams",
            "8",
            "--seconds",
            "8",
            "--rpc",
            "mixed",
            "--synthetic",
            "320x96",
            "--json",
            json.to_str().unwrap(),
        ])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    eprintln!("{stdout}");
    assert!(out.status.success(), "load failed:\n{stdout}\n{stderr}");
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let codes = r["codes"].as_object().unwrap();
    for (code, n) in codes {
        assert!(
            matches!(code.as_str(), "OK" | "RESOURCE_EXHAUSTED"),
            "{code}: {n} ({:?})",
            r["unexpected"]
        );
    }
    let ok = codes.get("OK").and_then(|v| v.as_u64()).unwrap_or(0);
    assert!(ok >= 4, "only {ok} frames answered in 8 s");
    let lat = &r["ok_latency_ms"];
    assert!(lat["p50"].as_f64().unwrap() > 0.0 && lat["p99"].as_f64().unwrap() >= lat["p50"].as_f64().unwrap());
    // Memory: the queue is bounded, so the server's peak stays far below what unbounded
    // buffering of ~100 frames/s would need.
    let peak = r["server_peak_rss_kib"].as_u64().expect("peak RSS of the spawned server");
    assert!(peak > 0 && peak < 3 * 1024 * 1024, "peak RSS {peak} KiB");
    assert!(stdout.contains("spawned server exited: exit status: 0"), "{stdout}");
}
