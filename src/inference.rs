//! ONNX Runtime: loading the shared library once, execution providers, threads, sessions, and
//! the image ↔ planar RGB tensor conversions both model stages (detect, SR) use.
//!
//! `ort` is built with `load-dynamic`: the library named by `runtime.ort_dylib` (or the
//! `ORT_DYLIB_PATH` environment variable, or the set-up script's cache) is opened at start-up.
//! A missing or incompatible library, or a missing or corrupt model, is a typed error here —
//! never a panic further down.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use opencv::core::{Mat, MatTraitConst, MatTraitConstManual, MatTraitManual, CV_8UC3};
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use serde::{Deserialize, Serialize};

/// Where ONNX Runtime comes from and how sessions use the CPU (or GPU).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuntimeConfig {
    /// Path of `libonnxruntime.so.*`; empty = `$ORT_DYLIB_PATH`, else the set-up cache
    /// (`$FARSIGHT_CACHE` or `${XDG_CACHE_HOME:-~/.cache}/farsight` + `/ort/libonnxruntime.so.1.22.1`).
    pub ort_dylib: String,
    /// `cpu`, `cuda` or `tensorrt` (the GPU providers need an ONNX Runtime build that has them;
    /// when they are missing, sessions fall back to CPU with a warning).
    pub provider: String,
    /// Threads inside one operator, per session. The near and far branches run at once, so on a
    /// 2-core machine one thread each keeps them from oversubscribing.
    pub intra_threads: usize,
    /// Threads for the SR model (it runs alone in the far branch before the far detector).
    pub sr_intra_threads: usize,
    /// Threads for the far detector (0 in `detect.far.intra_threads` takes this).
    pub far_intra_threads: usize,
    /// OpenCV's worker threads for its own parallel loops (SGBM, resizing, the median filter),
    /// process-wide; 0 = OpenCV's default (one per core). The frame path runs its stages on two
    /// threads at once (the near detector beside stereo and the far branch), so 1 keeps each
    /// OpenCV call on the thread that makes it: two stages on two cores instead of three or more
    /// threads fighting for them (docs/PERFORMANCE.md, "Keeping up with the camera").
    pub opencv_threads: usize,
    /// ONNX Runtime's CPU arena allocator for the detectors' sessions. Without it every run
    /// allocates its activations afresh: page faults, and the kernel's memory lock contended by
    /// the stage running beside it (the near detector cost 1.2x its time alone beside stereo
    /// without the arena, 1.0x with it). The detectors' inputs have a bounded size (the near
    /// input is fixed, far canvases at most the frame), so the arena is bounded too.
    pub cpu_arena: bool,
    /// The same for the SR models' sessions: off, since SR tiles change size every frame and an
    /// arena keeps every block it ever grew to.
    pub sr_cpu_arena: bool,
    /// ONNX Runtime's memory-pattern planning (helps fixed shapes; SR tiles change shape).
    pub memory_pattern: bool,
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        Self {
            ort_dylib: String::new(),
            provider: "cpu".into(),
            intra_threads: 1,
            sr_intra_threads: 2,
            far_intra_threads: 2,
            opencv_threads: 1,
            cpu_arena: true,
            sr_cpu_arena: false,
            memory_pattern: false,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum InferenceError {
    #[error("onnx runtime library {path}: not found (run deploy/setup.sh or set runtime.ort_dylib / ORT_DYLIB_PATH)")]
    RuntimeMissing { path: String },
    #[error("onnx runtime library {path}: {detail}")]
    RuntimeLoad { path: String, detail: String },
    #[error("model {path}: not found (run deploy/setup.sh or fix the model path in the config)")]
    ModelMissing { path: String },
    /// The set-up could not install this optional model on this machine (`crate::install`).
    #[error("model {path}: unavailable on this machine: {reason} (recorded by deploy/setup.sh; set-up log: {log})")]
    ModelUnavailable { path: String, reason: String, log: String },
    #[error("model {path}: cannot be loaded: {detail}")]
    ModelLoad { path: String, detail: String },
    #[error("runtime.provider: unknown execution provider {0:?} (cpu, cuda, tensorrt)")]
    Provider(String),
    #[error("{model}: inference failed: {detail}")]
    Run { model: String, detail: String },
    #[error("{model}: unexpected output: {detail}")]
    Output { model: String, detail: String },
}

/// The set-up script's cache root.
pub fn cache_dir() -> PathBuf {
    if let Some(p) = std::env::var_os("FARSIGHT_CACHE").filter(|p| !p.is_empty()) {
        return PathBuf::from(p);
    }
    let base = std::env::var_os("XDG_CACHE_HOME")
        .filter(|p| !p.is_empty())
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .unwrap_or_else(|| PathBuf::from(".cache"));
    base.join("farsight")
}

/// The library path this configuration resolves to.
pub fn dylib_path(cfg: &RuntimeConfig) -> PathBuf {
    if !cfg.ort_dylib.is_empty() {
        return PathBuf::from(&cfg.ort_dylib);
    }
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        return PathBuf::from(p);
    }
    cache_dir().join("ort").join("libonnxruntime.so.1.22.1")
}

static INIT: OnceLock<Result<(), String>> = OnceLock::new();

/// Opens ONNX Runtime once per process. Later calls return the first outcome.
pub fn init(cfg: &RuntimeConfig) -> Result<(), InferenceError> {
    let path = dylib_path(cfg);
    let display = path.display().to_string();
    if !path.is_file() && INIT.get().is_none() {
        return Err(InferenceError::RuntimeMissing { path: display });
    }
    let outcome = INIT.get_or_init(|| {
        // `ort` panics when the library cannot be opened or has the wrong version; turn that into an
        // error, without the default hook printing a panic message.
        let hook = std::panic::take_hook();
        std::panic::set_hook(Box::new(|_| {}));
        let p = display.clone();
        let r = std::panic::catch_unwind(move || ort::init_from(p).with_name("farsight").commit());
        std::panic::set_hook(hook);
        match r {
            Ok(Ok(_)) => Ok(()),
            Ok(Err(e)) => Err(e.to_string()),
            Err(panic) => Err(panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "failed to load".into())),
        }
    });
    outcome
        .clone()
        .map_err(|detail| InferenceError::RuntimeLoad { path: display, detail })
}

/// The ONNX Runtime library in use: `farsight doctor` prints it, `serve` logs it.
#[derive(Debug, Clone, Serialize)]
pub struct RuntimeInfo {
    pub library: PathBuf,
    /// `1.22.1` (from the build info, else the library's file name).
    pub version: String,
    /// ONNX Runtime's build info line (branch, commit, build type, flags).
    pub build: String,
    /// Execution providers the library was built with (available is not always usable: a GPU
    /// provider also needs its driver when a session registers it).
    pub providers: Vec<&'static str>,
}

/// Opens the library ([`init`]) and describes it.
pub fn runtime_info(cfg: &RuntimeConfig) -> Result<RuntimeInfo, InferenceError> {
    use ort::execution_providers::{self as ep, ExecutionProvider};
    init(cfg)?;
    let library = dylib_path(cfg);
    // `ort::info` panics on a build string that is not UTF-8.
    let build = std::panic::catch_unwind(|| ort::info().to_string()).unwrap_or_else(|_| "unknown".into());
    let version = build
        .split(',')
        .find_map(|p| p.trim().strip_prefix("git-branch=rel-"))
        .map(str::to_string)
        .or_else(|| {
            let name = library.file_name()?.to_string_lossy().to_string();
            name.split_once(".so.").map(|(_, v)| v.to_string())
        })
        .unwrap_or_else(|| "unknown".into());
    fn available(e: &dyn ExecutionProvider) -> Option<&'static str> {
        e.is_available().ok().filter(|a| *a).map(|_| e.name())
    }
    let all: [&dyn ExecutionProvider; 12] = [
        &ep::CPUExecutionProvider::default(),
        &ep::CUDAExecutionProvider::default(),
        &ep::TensorRTExecutionProvider::default(),
        &ep::OpenVINOExecutionProvider::default(),
        &ep::OneDNNExecutionProvider::default(),
        &ep::ROCmExecutionProvider::default(),
        &ep::MIGraphXExecutionProvider::default(),
        &ep::XNNPACKExecutionProvider::default(),
        &ep::ACLExecutionProvider::default(),
        &ep::ArmNNExecutionProvider::default(),
        &ep::QNNExecutionProvider::default(),
        &ep::CoreMLExecutionProvider::default(),
    ];
    Ok(RuntimeInfo {
        library,
        version,
        build,
        providers: all.into_iter().filter_map(available).collect(),
    })
}

/// Applies `runtime.opencv_threads` to OpenCV (process-wide; the last call wins).
pub fn set_opencv_threads(cfg: &RuntimeConfig) -> Result<(), opencv::Error> {
    // OpenCV takes a negative or zero count as "its default".
    let n = i32::try_from(cfg.opencv_threads).unwrap_or(i32::MAX);
    opencv::core::set_num_threads(if n == 0 { -1 } else { n })
}

/// Builds a session for `model` with `threads` intra-op threads on the configured provider.
pub fn session(cfg: &RuntimeConfig, model: &Path, threads: usize) -> Result<Session, InferenceError> {
    init(cfg)?;
    let path = model.display().to_string();
    if !model.is_file() {
        if let Ok(Some(r)) = crate::install::read(model) {
            if !r.available() {
                return Err(InferenceError::ModelUnavailable {
                    path,
                    reason: r.reason.unwrap_or_else(|| "no reason recorded".into()),
                    log: r.log.unwrap_or_else(|| "none".into()),
                });
            }
        }
        return Err(InferenceError::ModelMissing { path });
    }
    let load = |e: ort::Error| InferenceError::ModelLoad {
        path: path.clone(),
        detail: e.to_string(),
    };
    let mut b = Session::builder()
        .map_err(load)?
        .with_optimization_level(GraphOptimizationLevel::Level3)
        .map_err(load)?
        .with_intra_threads(threads.max(1))
        .map_err(load)?
        .with_inter_threads(1)
        .map_err(load)?
        .with_memory_pattern(cfg.memory_pattern)
        .map_err(load)?;
    match cfg.provider.as_str() {
        "cpu" => {
            b = b
                .with_execution_providers([ort::execution_providers::CPUExecutionProvider::default()
                    .with_arena_allocator(cfg.cpu_arena)
                    .build()])
                .map_err(load)?;
        }
        "cuda" => {
            b = b
                .with_execution_providers([ort::execution_providers::CUDAExecutionProvider::default().build()])
                .map_err(load)?;
        }
        "tensorrt" => {
            b = b
                .with_execution_providers([
                    ort::execution_providers::TensorRTExecutionProvider::default().build(),
                    ort::execution_providers::CUDAExecutionProvider::default().build(),
                ])
                .map_err(load)?;
        }
        other => return Err(InferenceError::Provider(other.into())),
    }
    // ONNX Runtime reads the file itself; guard against a panic inside `ort` on odd files too.
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| b.commit_from_file(model)));
    match r {
        Ok(Ok(s)) => Ok(s),
        Ok(Err(e)) => Err(load(e)),
        Err(_) => Err(InferenceError::ModelLoad {
            path,
            detail: "onnx runtime panicked while loading".into(),
        }),
    }
}

/// Resolves a model path: absolute paths as given, relative ones under `models_dir`
/// (empty = the set-up cache's `models/`).
pub fn model_path(models_dir: &str, file: &str) -> PathBuf {
    let p = Path::new(file);
    if p.is_absolute() {
        return p.to_path_buf();
    }
    let dir = if models_dir.is_empty() {
        cache_dir().join("models")
    } else {
        PathBuf::from(models_dir)
    };
    dir.join(p)
}

/// The `[models]` section.
#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct ModelsConfig {
    /// Directory of relative model paths; empty = the set-up cache's `models/`.
    pub dir: String,
}

/// Writes a BGR 8-bit image as planar RGB floats (`value · scale`) into `dst` (`3·H·W`).
pub fn bgr_to_planar_rgb(m: &Mat, dst: &mut [f32], scale: f32) -> opencv::Result<()> {
    let (w, h) = (m.cols() as usize, m.rows() as usize);
    let cont = if m.is_continuous() { m.clone() } else { m.try_clone()? };
    let src = cont.data_bytes()?;
    let plane = w * h;
    for i in 0..plane {
        let p = &src[i * 3..i * 3 + 3];
        dst[i] = f32::from(p[2]) * scale;
        dst[plane + i] = f32::from(p[1]) * scale;
        dst[2 * plane + i] = f32::from(p[0]) * scale;
    }
    Ok(())
}

/// Planar RGB floats (0..255, overshoot clamped and rounded) → BGR 8-bit image.
pub fn planar_rgb_to_bgr(src: &[f32], w: usize, h: usize) -> opencv::Result<Mat> {
    let mut m = Mat::new_rows_cols_with_default(h as i32, w as i32, CV_8UC3, 0.into())?;
    let dst = m.data_bytes_mut()?;
    let plane = w * h;
    let q = |v: f32| v.clamp(0.0, 255.0).round() as u8;
    for i in 0..plane {
        dst[i * 3] = q(src[2 * plane + i]);
        dst[i * 3 + 1] = q(src[plane + i]);
        dst[i * 3 + 2] = q(src[i]);
    }
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_models_resolve_under_the_dir() {
        assert_eq!(model_path("/m", "a.onnx"), PathBuf::from("/m/a.onnx"));
        assert_eq!(model_path("/m", "/abs/a.onnx"), PathBuf::from("/abs/a.onnx"));
    }

    #[test]
    fn planar_round_trip_clamps() {
        let mut m = Mat::new_rows_cols_with_default(2, 3, CV_8UC3, 0.into()).unwrap();
        m.data_bytes_mut()
            .unwrap()
            .copy_from_slice(&[1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18]);
        let mut planar = vec![0f32; 18];
        bgr_to_planar_rgb(&m, &mut planar, 1.0).unwrap();
        assert_eq!(planar[0], 3.0); // R of pixel 0
        planar[1] = 300.0; // overshoot
        let back = planar_rgb_to_bgr(&planar, 3, 2).unwrap();
        assert_eq!(back.data_bytes().unwrap()[5], 255);
        assert_eq!(back.data_bytes().unwrap()[0], 1);
    }
}
