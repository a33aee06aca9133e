//! `farsight doctor`: what this installation is and whether `farsight serve` would start on it —
//! the build, the CPU (and the int8 format the set-up chooses for it), ONNX Runtime and its
//! execution providers, every model of the set-up cache and of the configuration (SHA-256
//! recomputed against the set-up's record), OpenCV and FFmpeg, the configuration's sources, the
//! learner database and the listen addresses. A table, or `--format json`.
//!
//! It exits non-zero naming the first thing that would stop `serve`, in the order `serve` meets
//! them: a busy listen address (exit 5), the TLS files (6), the learner database (4), ONNX Runtime
//! (3), a model the configuration loads that is missing, corrupt or unavailable (2), a
//! `fusion.score_table` file that cannot be read (8). Models the configuration does not load are
//! listed and never fail it. It says which far score table fusion will use: the shipped one for
//! the set-up's detectors, a calibrated file, or none (a user's own detector: how to fit one). `serve` logs the same summary
//! (without the listeners and the database, which it opens itself) once at start.
//!
//! With a calibration (`--calib FILE [--calib-right FILE]`, or `--fx … --baseline-m`), it also
//! prints what it read: the format, the rectified camera, the baseline, Δcx, the image size, and
//! whether the pair will be rectified (`--rectify`); a calibration it refuses exits 7 naming the
//! field (after any of the above).

use std::net::SocketAddr;
use std::path::PathBuf;

use clap::Args;
use serde::Serialize;

use crate::commands::args::{self, ArgsError, CalibArgs, Format};
use crate::config::{Config, ConfigSource};
use crate::cpu::CpuInfo;
use crate::install::{self, ModelCheck};
use crate::learner::store::{self, DbCheck};
use crate::pipeline::{score_tables, PipelineSettings};

#[derive(Debug, Clone, Args)]
pub struct DoctorArgs {
    #[arg(long, value_enum, default_value = "table")]
    pub format: Format,
    /// gRPC listen address to check (default: server.grpc_addr), as `serve --grpc-addr`.
    #[arg(long)]
    pub grpc_addr: Option<String>,
    /// HTTP listen address to check (default: server.http_addr), as `serve --http-addr`.
    #[arg(long)]
    pub http_addr: Option<String>,
    /// Learner database to check (default: learner.db, else ~/.local/state/farsight/learner.db).
    #[arg(long)]
    pub db: Option<PathBuf>,
    /// The Foxglove address `serve --foxglove-addr` would listen on; without a value 127.0.0.1:8765.
    #[arg(long, num_args = 0..=1, default_missing_value = "127.0.0.1:8765")]
    pub foxglove_addr: Option<SocketAddr>,
    /// A camera's calibration to read and print (docs/CAMERAS.md).
    #[command(flatten)]
    pub calib: CalibArgs,
}

/// A calibration as `doctor` read it.
#[derive(Debug, Clone, Serialize)]
pub struct CalibrationReport {
    /// `format`, `source`, `camera`, `baseline`, `Δcx`, `size`, `rectified`: each a line of the table.
    pub facts: Vec<(String, String)>,
    pub fx: Option<f64>,
    pub baseline_m: Option<f64>,
    pub delta_cx_px: Option<f64>,
    /// The pair is remapped before stereo.
    pub rectified: Option<bool>,
    /// Why the calibration was refused.
    pub error: Option<String>,
}

/// Reads the calibration `a` gives.
pub fn calibration(a: &CalibArgs) -> CalibrationReport {
    match a.read(None) {
        Ok(c) => CalibrationReport {
            facts: c.describe(a.rectify),
            fx: Some(c.calibration.fx),
            baseline_m: Some(c.calibration.baseline_m),
            delta_cx_px: Some(c.calibration.disparity_offset_px()),
            rectified: c.rectification(a.rectify).ok().map(|r| r.is_some()),
            error: None,
        },
        Err(e) => CalibrationReport {
            facts: Vec::new(),
            fx: None,
            baseline_m: None,
            delta_cx_px: None,
            rectified: None,
            error: Some(e.to_string()),
        },
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DoctorError {
    #[error(transparent)]
    Args(#[from] ArgsError),
    #[error(transparent)]
    Json(#[from] serde_json::Error),
}

/// This build.
#[derive(Debug, Clone, Serialize)]
pub struct Build {
    pub version: &'static str,
    /// The git commit it was built from (`unknown` outside a git checkout).
    pub commit: &'static str,
}

#[derive(Debug, Clone, Serialize)]
pub struct CpuReport {
    /// `unknown` when /proc/cpuinfo could not be read (`error` says why).
    pub model: String,
    /// Of AVX2, AVX-512F, AVX512-VNNI, AVX-VNNI and AMX-INT8, the ones it has.
    pub flags: Vec<&'static str>,
    /// The int8 format the set-up quantises in on this CPU, and why.
    pub int8_format: &'static str,
    pub int8_reason: String,
    pub error: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct RuntimeReport {
    pub library: PathBuf,
    pub version: Option<String>,
    pub build: Option<String>,
    /// Execution providers the library was built with.
    pub providers: Vec<&'static str>,
    /// Why it cannot be used.
    pub error: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct TlsReport {
    pub enabled: bool,
    /// Why the certificate files cannot be used.
    pub error: Option<String>,
}

/// One listen address.
#[derive(Debug, Clone, Serialize)]
pub struct ListenCheck {
    /// `server.grpc_addr`, `server.http_addr` or `--foxglove-addr`.
    pub key: &'static str,
    pub addr: String,
    pub free: bool,
    pub detail: String,
}

/// The first thing that would stop `serve`.
#[derive(Debug, Clone, Serialize)]
pub struct Blocker {
    /// `listen`, `tls`, `learner_db`, `onnx_runtime` or `model`.
    pub kind: &'static str,
    pub message: String,
    pub exit_code: u8,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub farsight: Build,
    pub cpu: CpuReport,
    pub onnx_runtime: RuntimeReport,
    pub opencv: String,
    pub ffmpeg: String,
    /// The configuration's layers, in the order they apply.
    pub config: Vec<ConfigSource>,
    pub models: Vec<ModelCheck>,
    pub tls: TlsReport,
    /// Absent in the summary `serve` logs (it opens the database itself).
    pub learner_db: Option<DbCheck>,
    pub listen: Vec<ListenCheck>,
    pub blocker: Option<Blocker>,
    /// The far score table fusion will use (module `pipeline::score_tables`).
    pub score_table: ScoreTableReport,
    /// With `--calib` (or `--fx …`): the calibration as read.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub calibration: Option<CalibrationReport>,
}

/// The far score table a pipeline of this configuration would use.
#[derive(Debug, Clone, Serialize)]
pub struct ScoreTableReport {
    /// `shipped, fitted on …`, `FILE, fitted on …`, `[fusion.score_calibration] (inline)` or
    /// `none: <why>` (a user's own detector: how to calibrate it).
    pub source: String,
    /// Magnifications with a table.
    pub magnifications: Vec<String>,
    /// A `fusion.score_table` file refused (fitted for other models; both named).
    pub refused: Option<String>,
    /// A `fusion.score_table` file that cannot be read or parsed.
    pub error: Option<String>,
}

/// Which far score table fusion will use, and why.
pub fn score_table(cfg: &Config) -> ScoreTableReport {
    match score_tables::resolve(&PipelineSettings::from(cfg)) {
        Ok(r) => ScoreTableReport {
            source: r.source.to_string(),
            magnifications: r.points.keys().cloned().collect(),
            refused: r.refused,
            error: None,
        },
        Err(e) => ScoreTableReport {
            source: "none".into(),
            magnifications: Vec::new(),
            refused: None,
            error: Some(e.to_string()),
        },
    }
}

/// This build's version and commit.
pub fn build() -> Build {
    Build {
        version: env!("CARGO_PKG_VERSION"),
        commit: crate::GIT_COMMIT,
    }
}

/// The CPU line (also in `farsight bench`'s header).
pub fn cpu() -> CpuReport {
    match CpuInfo::this_machine() {
        Ok(c) => cpu_report(&c),
        Err(e) => CpuReport {
            model: "unknown".into(),
            flags: Vec::new(),
            int8_format: "unknown",
            int8_reason: String::new(),
            error: Some(e.to_string()),
        },
    }
}

pub fn cpu_report(c: &CpuInfo) -> CpuReport {
    let int8 = c.int8_format();
    CpuReport {
        model: c.model.clone(),
        flags: c.shown_flags(),
        int8_format: int8.format,
        int8_reason: int8.reason,
        error: None,
    }
}

fn runtime(cfg: &Config) -> RuntimeReport {
    match crate::inference::runtime_info(&cfg.runtime) {
        Ok(i) => RuntimeReport {
            library: i.library,
            version: Some(i.version),
            build: Some(i.build),
            providers: i.providers,
            error: None,
        },
        Err(e) => RuntimeReport {
            library: crate::inference::dylib_path(&cfg.runtime),
            version: None,
            build: None,
            providers: Vec::new(),
            error: Some(e.to_string()),
        },
    }
}

fn opencv_version() -> String {
    opencv::core::get_version_string().unwrap_or_else(|e| format!("unknown ({e})"))
}

fn ffmpeg_version() -> String {
    let v = |n: u32| format!("{}.{}.{}", n >> 16, (n >> 8) & 0xff, n & 0xff);
    // SAFETY: av_version_info returns a pointer to a static NUL-terminated string (or null).
    let release = unsafe {
        let p = ffmpeg_next::ffi::av_version_info();
        if p.is_null() {
            "unknown".to_string()
        } else {
            std::ffi::CStr::from_ptr(p).to_string_lossy().into_owned()
        }
    };
    format!(
        "{release} (libavcodec {}, libavformat {}, libavutil {})",
        v(ffmpeg_next::codec::version()),
        v(ffmpeg_next::format::version()),
        v(ffmpeg_next::util::version())
    )
}

/// Every model the configuration names (required when `serve` loads it: both detectors, and an
/// SR magnification's model when its engine is `onnx`), then every other model of the set-up
/// cache (`<cache>/models/` and the records in `<cache>/status/`), each checked against its record.
pub fn model_checks(cfg: &Config) -> Vec<ModelCheck> {
    let dir = &cfg.models.dir;
    let mut named: Vec<(PathBuf, Vec<String>, bool)> = Vec::new();
    let mut add = |path: PathBuf, key: Option<String>, required: bool| match named.iter_mut().find(|n| n.0 == path) {
        Some(n) => {
            n.1.extend(key);
            n.2 |= required;
        }
        None => named.push((path, key.into_iter().collect(), required)),
    };
    let model = |file: &str| crate::inference::model_path(dir, file);
    add(model(&cfg.detect.near.model), Some("detect.near.model".into()), true);
    add(model(&cfg.detect.far.model), Some("detect.far.model".into()), true);
    for (key, ec) in [("sr.x2", &cfg.sr.x2), ("sr.x4", &cfg.sr.x4)] {
        if !ec.model.trim().is_empty() {
            add(model(&ec.model), Some(format!("{key}.model")), ec.engine == "onnx");
        }
    }
    let cache = crate::inference::cache_dir();
    let mut files: Vec<String> = Vec::new();
    for sub in ["models", "status"] {
        if let Ok(rd) = std::fs::read_dir(cache.join(sub)) {
            for e in rd.flatten() {
                let name = e.file_name().to_string_lossy().to_string();
                if e.path().is_file() && name.ends_with(".onnx") && !files.contains(&name) {
                    files.push(name);
                }
            }
        }
    }
    files.sort();
    for f in files {
        add(cache.join("models").join(f), None, false);
    }
    named
        .into_iter()
        .map(|(path, keys, required)| install::check_model(&path, keys, required))
        .collect()
}

fn tls(cfg: &Config) -> TlsReport {
    TlsReport {
        enabled: cfg.tls.enabled,
        error: crate::serve::tls::TlsMaterial::load(&cfg.tls).err().map(|e| e.to_string()),
    }
}

fn listen(key: &'static str, addr: &str) -> ListenCheck {
    let (free, detail) = match std::net::TcpListener::bind(addr) {
        Ok(l) => {
            drop(l);
            let any = addr.ends_with(":0");
            (
                true,
                if any {
                    "free (port 0: any free port)".to_string()
                } else {
                    "free".to_string()
                },
            )
        }
        Err(e) if e.kind() == std::io::ErrorKind::AddrInUse => (false, format!("in use ({e})")),
        Err(e) => (false, format!("cannot listen: {e}")),
    };
    ListenCheck {
        key,
        addr: addr.to_string(),
        free,
        detail,
    }
}

/// What to check besides the summary.
#[derive(Debug, Clone, Default)]
pub struct Checks {
    /// Listen addresses (configuration key, address).
    pub listen: Vec<(&'static str, String)>,
    /// The learner database.
    pub db: Option<PathBuf>,
}

/// The report; `checks` adds the listeners and the database.
pub fn inspect(cfg: &Config, checks: &Checks) -> Report {
    let learner_db = checks.db.as_deref().map(|p| match args::runtime() {
        Ok(rt) => rt.block_on(store::check(p)),
        Err(e) => DbCheck::failed(p, e.to_string()),
    });
    let mut r = Report {
        farsight: build(),
        cpu: cpu(),
        onnx_runtime: runtime(cfg),
        opencv: opencv_version(),
        ffmpeg: ffmpeg_version(),
        config: cfg.sources.clone(),
        models: model_checks(cfg),
        tls: tls(cfg),
        learner_db,
        listen: checks.listen.iter().map(|(k, a)| listen(k, a)).collect(),
        blocker: None,
        score_table: score_table(cfg),
        calibration: None,
    };
    r.blocker = blocker(&r);
    r
}

/// The first thing that stops `serve`, in the order it meets them.
fn blocker(r: &Report) -> Option<Blocker> {
    let b = |kind, message: String, exit_code| Some(Blocker { kind, message, exit_code });
    if let Some(l) = r.listen.iter().find(|l| !l.free) {
        return b("listen", format!("{} {}: {}", l.key, l.addr, l.detail), 5);
    }
    if let Some(e) = &r.tls.error {
        return b("tls", e.clone(), 6);
    }
    if let Some(db) = r.learner_db.as_ref().filter(|d| !d.ok) {
        return b("learner_db", format!("learner database {}: {}", db.path.display(), db.detail), 4);
    }
    if let Some(e) = &r.onnx_runtime.error {
        return b("onnx_runtime", e.clone(), 3);
    }
    if let Some(m) = r.models.iter().find(|m| m.required && !m.state.usable()) {
        return b(
            "model",
            format!("model {} ({}): {}", m.path.display(), m.named_by.join(", "), m.detail),
            2,
        );
    }
    if let Some(e) = &r.score_table.error {
        return b("score_table", e.clone(), 8);
    }
    None
}

fn model_line(m: &ModelCheck, cpu: Option<&CpuReport>) -> String {
    let mut s = format!(
        "{:<11} {:<8} {}",
        m.state.as_str(),
        if m.required { "required" } else { "optional" },
        m.path.display()
    );
    if !m.named_by.is_empty() {
        s += &format!(" [{}]", m.named_by.join(", "));
    }
    if m.state.usable() {
        if let Some(sha) = &m.sha256 {
            s += &format!(" sha256 {}", &sha[..sha.len().min(16)]);
        }
        if let Some(r) = &m.record {
            if let Some(c) = &r.check {
                s += &format!(", {c} check");
            }
            if let Some(f) = &r.int8_format {
                s += &format!(", int8 {f}");
                if let Some(p) = &r.int8_psnr {
                    s += &format!(" {p}");
                }
                if let (Some(cpu), Some(built)) = (cpu, &r.int8_cpu) {
                    if cpu.int8_format != f.as_str() {
                        s += &format!(
                            " (quantised on {built}; this CPU takes {}: run deploy/setup.sh again)",
                            cpu.int8_format
                        );
                    }
                }
            }
        }
        if m.record.is_none() {
            s += ", no set-up record";
        }
    } else {
        s += &format!(": {}", m.detail);
    }
    s
}

/// `AMD EPYC; avx2; int8 format U8S8-reduce-range (…)`.
pub fn cpu_line(c: &CpuReport) -> String {
    if let Some(e) = &c.error {
        return format!("unknown: {e}");
    }
    format!(
        "{}; {}; int8 format {} ({})",
        c.model,
        if c.flags.is_empty() {
            "none of avx2/avx512f/vnni/amx".to_string()
        } else {
            c.flags.join(",")
        },
        c.int8_format,
        c.int8_reason
    )
}

/// The report as a table: one `what  detail` line per item.
pub fn table(r: &Report) -> String {
    let mut out = String::new();
    let mut line = |what: &str, detail: &str| out.push_str(&format!("{what:<13} {detail}\n"));
    line("farsight", &format!("{}, commit {}", r.farsight.version, r.farsight.commit));
    line("cpu", &cpu_line(&r.cpu));
    let o = &r.onnx_runtime;
    match &o.error {
        None => line(
            "onnx runtime",
            &format!(
                "{} ({}); providers: {}",
                o.version.as_deref().unwrap_or("?"),
                o.library.display(),
                o.providers.join(", ")
            ),
        ),
        Some(e) => line("onnx runtime", &format!("unusable: {e}")),
    }
    line("opencv", &r.opencv);
    line("ffmpeg", &r.ffmpeg);
    line(
        "config",
        &r.config.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", then "),
    );
    for m in &r.models {
        line("model", &model_line(m, r.cpu.error.is_none().then_some(&r.cpu)));
    }
    line(
        "tls",
        &match (&r.tls.error, r.tls.enabled) {
            (Some(e), _) => e.clone(),
            (None, true) => "on".into(),
            (None, false) => "off".into(),
        },
    );
    if let Some(db) = &r.learner_db {
        line(
            "learner db",
            &format!("{} {}: {}", if db.ok { "ok" } else { "FAIL" }, db.path.display(), db.detail),
        );
    }
    for l in &r.listen {
        line(
            "listen",
            &format!("{} {} {}: {}", if l.free { "ok" } else { "FAIL" }, l.key, l.addr, l.detail),
        );
    }
    let st = &r.score_table;
    match (&st.error, &st.refused) {
        (Some(e), _) => line("score table", &format!("FAIL {e}")),
        (None, refused) => {
            let m = if st.magnifications.is_empty() {
                String::new()
            } else {
                format!(" [{}]", st.magnifications.join(", "))
            };
            line("score table", &format!("{}{m}", st.source));
            if let Some(why) = refused {
                line("score table", &format!("REFUSED {why}"));
            }
        }
    }
    match &r.blocker {
        None => line("verdict", "serve would start"),
        Some(b) => line("verdict", &format!("serve would not start: {}", b.message)),
    }
    if let Some(c) = &r.calibration {
        match &c.error {
            Some(e) => line("calibration", &format!("FAIL {e}")),
            None => {
                for (k, v) in &c.facts {
                    line("calibration", &format!("{k}: {v}"));
                }
            }
        }
    }
    out
}

/// The summary `serve` logs once at start: one record for the installation, one per model.
pub fn log(r: &Report) {
    let cpu = cpu_line(&r.cpu);
    let int8 = r.cpu.int8_format;
    tracing::info!(
        version = r.farsight.version,
        commit = r.farsight.commit,
        cpu = cpu.as_str(),
        int8_format = int8,
        onnx_runtime = r.onnx_runtime.version.as_deref().unwrap_or("unusable"),
        providers = r.onnx_runtime.providers.join(",").as_str(),
        opencv = r.opencv.as_str(),
        ffmpeg = r.ffmpeg.as_str(),
        config = r.config.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", then ").as_str(),
        score_table = r.score_table.source.as_str(),
        "installation"
    );
    for m in &r.models {
        let path = m.path.display().to_string();
        let named_by = m.named_by.join(",");
        if m.state.usable() {
            tracing::info!(
                model = path.as_str(),
                named_by = named_by.as_str(),
                required = m.required,
                state = m.state.as_str(),
                detail = m.detail.as_str(),
                "model"
            );
        } else {
            tracing::warn!(
                model = path.as_str(),
                named_by = named_by.as_str(),
                required = m.required,
                state = m.state.as_str(),
                detail = m.detail.as_str(),
                "model"
            );
        }
    }
}

/// `farsight doctor`: prints the report and returns the exit code (0, or the first blocker's).
pub fn command(cfg: &Config, a: &DoctorArgs) -> Result<u8, DoctorError> {
    let grpc = a.grpc_addr.clone().unwrap_or_else(|| cfg.server.grpc_addr.clone());
    let http = a.http_addr.clone().unwrap_or_else(|| cfg.server.http_addr.clone());
    let mut listen = vec![("server.grpc_addr", grpc), ("server.http_addr", http)];
    if let Some(f) = a.foxglove_addr {
        listen.insert(0, ("--foxglove-addr", f.to_string()));
    }
    let db = a.db.clone().unwrap_or_else(|| cfg.learner.db_path());
    let mut report = inspect(cfg, &Checks { listen, db: Some(db) });
    if a.calib.given() {
        report.calibration = Some(calibration(&a.calib));
    }
    match a.format {
        Format::Json => println!("{}", serde_json::to_string_pretty(&report)?),
        Format::Table => print!("{}", table(&report)),
    }
    Ok(
        match (&report.blocker, report.calibration.as_ref().and_then(|c| c.error.as_ref())) {
            (Some(b), _) => {
                eprintln!("error: {}", b.message);
                b.exit_code
            }
            (None, Some(e)) => {
                eprintln!("error: {e}");
                7
            }
            (None, None) => 0,
        },
    )
}
