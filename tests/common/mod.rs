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
        eprintln!("SKIPPED {test}: needs ../shared/data (KITTI/Middlebury samples), which is absent on this machine");
    }
    d
}

/// The default configuration (embedded default, no environment overrides).
pub fn config() -> Config {
    Config::load_with_env(None, Vec::new()).expect("embedded default config")
}

/// One pipeline with the default models; the set-up script must have installed them.
pub fn pipeline() -> &'static Pipeline {
    static P: OnceLock<Pipeline> = OnceLock::new();
    P.get_or_init(|| {
        Pipeline::new(&config()).unwrap_or_else(|e| {
            panic!("default models missing or broken — run deploy/setup.sh: {e}")
        })
    })
}

/// A file in the set-up cache (`assets/bus.jpg`, `models/yolov8-fall.onnx`).
pub fn cached(rel: &str) -> PathBuf {
    let p = farsight::inference::cache_dir().join(rel);
    assert!(p.is_file(), "{} missing — run deploy/setup.sh", p.display());
    p
}
