//! What the set-up recorded about each model it installs (`deploy/models.sh`): one file per model,
//! `<cache>/status/<model file>`, of `key=value` lines:
//!
//! ```text
//! status=ok                      status=unavailable
//! sha256=<hex>                   reason=<the failed check, one line>
//! check=pinned|functional        log=<the set-up's log of that model>
//! weights_sha256=<hex>           (converted detectors: the identity of the registry weights)
//! int8_format=U8S8-reduce-range  (int8 models: the format chosen for this CPU, its PSNR, the CPU)
//! int8_psnr=47.96 dB (worst crop 46.87 dB)
//! int8_cpu=AMD EPYC (avx2)
//! ```
//!
//! A model the default configuration does not need may be unavailable on a machine (its check
//! failed there): loading it then fails naming the reason and the log
//! (`InferenceError::ModelUnavailable` of the `inference` module, which reads these records),
//! `farsight doctor` lists it, and its tests skip. The record sits beside the cache's `models/`
//! folder, so it is found for every model path inside a set-up cache, wherever that cache lives.

use std::path::{Path, PathBuf};

/// A model's record.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct ModelRecord {
    /// The record's path.
    pub path: PathBuf,
    /// `ok` or `unavailable`.
    pub status: String,
    /// SHA-256 of the file the set-up accepted.
    pub sha256: Option<String>,
    /// `pinned` (SHA-256 in deploy/models.sha256) or `functional` (checked by its outputs).
    pub check: Option<String>,
    /// For a converted detector: the SHA-256 of the pins of the registry weights it was made
    /// from, the same on every machine (its own bytes are not: tf2onnx is not deterministic).
    pub weights_sha256: Option<String>,
    pub int8_format: Option<String>,
    pub int8_psnr: Option<String>,
    pub int8_cpu: Option<String>,
    /// Why the model is unavailable.
    pub reason: Option<String>,
    /// The set-up's log of the failed install.
    pub log: Option<String>,
}

impl ModelRecord {
    pub fn available(&self) -> bool {
        self.status == "ok"
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("set-up record {path}: {detail}")]
    Read { path: String, detail: String },
}

/// Where the set-up keeps the record of `model` (`<dir>/../status/<file>`), if the path has a
/// parent folder and a file name.
pub fn record_path(model: &Path) -> Option<PathBuf> {
    let name = model.file_name()?;
    let models = model.parent()?;
    Some(models.parent().unwrap_or_else(|| Path::new("")).join("status").join(name))
}

/// The record of `model`; `None` where the set-up wrote none (a model outside its cache, or a
/// cache from before records).
pub fn read(model: &Path) -> Result<Option<ModelRecord>, RecordError> {
    let Some(path) = record_path(model) else { return Ok(None) };
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => {
            return Err(RecordError::Read {
                path: path.display().to_string(),
                detail: e.to_string(),
            })
        }
    };
    parse(&text, path).map(Some)
}

fn parse(text: &str, path: PathBuf) -> Result<ModelRecord, RecordError> {
    let mut r = ModelRecord {
        path,
        ..ModelRecord::default()
    };
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let Some((key, value)) = line.split_once('=') else {
            return Err(RecordError::Read {
                path: r.path.display().to_string(),
                detail: format!("line {line:?} is not key=value"),
            });
        };
        let value = value.trim().to_string();
        match key.trim() {
            "status" => r.status = value,
            "sha256" => r.sha256 = Some(value),
            "check" => r.check = Some(value),
            "weights_sha256" => r.weights_sha256 = Some(value),
            "int8_format" => r.int8_format = Some(value),
            "int8_psnr" => r.int8_psnr = Some(value),
            "int8_cpu" => r.int8_cpu = Some(value),
            "reason" => r.reason = Some(value),
            "log" => r.log = Some(value),
            _ => {}
        }
    }
    if r.status != "ok" && r.status != "unavailable" {
        return Err(RecordError::Read {
            path: r.path.display().to_string(),
            detail: format!("status {:?} is neither ok nor unavailable", r.status),
        });
    }
    Ok(r)
}

/// What is known of one model file: as `farsight doctor` lists it, `farsight serve` logs it at
/// start and `/healthz?verbose` reports it.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct ModelCheck {
    pub path: PathBuf,
    /// The configuration keys that name it (`detect.near.model`); empty = only in the set-up cache.
    pub named_by: Vec<String>,
    /// Loaded by this configuration: `serve` does not start without it.
    pub required: bool,
    pub state: ModelState,
    /// SHA-256 of the file as it is now.
    pub sha256: Option<String>,
    /// The set-up's record, when it wrote one.
    pub record: Option<ModelRecord>,
    /// One line: `ok`, `missing`, `corrupt: …`, `unavailable: <reason> (set-up log: <log>)`.
    pub detail: String,
}

/// A model's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelState {
    /// Present, and its SHA-256 is the one the set-up recorded.
    Ok,
    /// Present, with no set-up record (a model of your own): checked when it loads.
    Unrecorded,
    /// Not there.
    Missing,
    /// Its SHA-256 differs from the set-up's record.
    Corrupt,
    /// The set-up could not install it on this machine (its record says why).
    Unavailable,
}

impl ModelState {
    pub fn as_str(&self) -> &'static str {
        match self {
            ModelState::Ok => "ok",
            ModelState::Unrecorded => "unrecorded",
            ModelState::Missing => "missing",
            ModelState::Corrupt => "corrupt",
            ModelState::Unavailable => "unavailable",
        }
    }

    /// Whether `serve` could load a model in this state.
    pub fn usable(&self) -> bool {
        matches!(self, ModelState::Ok | ModelState::Unrecorded)
    }
}

/// SHA-256 of a file, in lowercase hex.
pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    use sha2::Digest;
    use std::io::Read;
    let mut f = std::fs::File::open(path)?;
    let mut h = sha2::Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Checks `path` against the set-up's record: the file is hashed, never loaded.
pub fn check_model(path: &Path, named_by: Vec<String>, required: bool) -> ModelCheck {
    let record = read(path);
    let (record, record_error) = match record {
        Ok(r) => (r, None),
        Err(e) => (None, Some(e.to_string())),
    };
    let mut c = ModelCheck {
        path: path.to_path_buf(),
        named_by,
        required,
        state: ModelState::Missing,
        sha256: None,
        record: record.clone(),
        detail: String::new(),
    };
    if !path.is_file() {
        match record.as_ref().filter(|r| !r.available()) {
            Some(r) => {
                c.state = ModelState::Unavailable;
                c.detail = format!(
                    "unavailable: {} (set-up log: {})",
                    r.reason.as_deref().unwrap_or("no reason recorded"),
                    r.log.as_deref().unwrap_or("none")
                );
            }
            None => c.detail = "missing (run deploy/setup.sh or fix the model path in the config)".into(),
        }
        return c;
    }
    let sha = match sha256_file(path) {
        Ok(s) => s,
        Err(e) => {
            c.state = ModelState::Corrupt;
            c.detail = format!("corrupt: cannot be read: {e}");
            return c;
        }
    };
    c.sha256 = Some(sha.clone());
    match (record.as_ref().and_then(|r| r.sha256.as_deref()), record_error) {
        (_, Some(e)) => {
            c.state = ModelState::Corrupt;
            c.detail = format!("corrupt: {e}");
        }
        (Some(want), None) if want != sha => {
            c.state = ModelState::Corrupt;
            c.detail = format!("corrupt: sha256 {sha} differs from the set-up's record {want} (run deploy/setup.sh again)");
        }
        (Some(_), None) => {
            c.state = ModelState::Ok;
            let check = record.as_ref().and_then(|r| r.check.as_deref()).unwrap_or("recorded");
            c.detail = format!("ok (sha256 as recorded, {check} check)");
        }
        (None, None) => {
            c.state = ModelState::Unrecorded;
            c.detail = "no set-up record (checked when it loads)".into();
        }
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_sit_beside_the_models_folder() {
        assert_eq!(
            record_path(Path::new("/c/models/a.onnx")).unwrap(),
            PathBuf::from("/c/status/a.onnx")
        );
    }

    #[test]
    fn parses_both_kinds_and_refuses_garbage() {
        let ok = parse("status=ok\nsha256=ab\ncheck=functional\nint8_format=U8U8\n", "p".into()).unwrap();
        assert!(ok.available());
        assert_eq!(ok.int8_format.as_deref(), Some("U8U8"));
        let no = parse("status=unavailable\nreason=PSNR 26.78 dB < 44\nlog=/l\n", "p".into()).unwrap();
        assert!(!no.available());
        assert_eq!(no.reason.as_deref(), Some("PSNR 26.78 dB < 44"));
        assert!(parse("status=maybe\n", "p".into()).is_err());
        assert!(parse("nonsense\n", "p".into()).unwrap_err().to_string().contains("not key=value"));
    }
}
