//! Configuration: the embedded `config/default.toml`, then an optional file, then environment
//! overrides `FARSIGHT__<SECTION>__<KEY>=value` (nested tables by more `__`; values parsed as TOML,
//! else taken as strings). Each subsystem owns its config struct next to its code; this module
//! only composes them, and hands each consumer its sections ([`PipelineSettings`] for the pipeline,
//! [`ServeSettings`] for the sidecar), so that no subsystem imports this module: only the
//! commands do.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::frame::LimitsConfig;
use crate::inference::{ModelsConfig, RuntimeConfig};
use crate::learner::LearnerConfig;
use crate::logging::LogConfig;
use crate::pipeline::{PipelineConfig, PipelineSettings, SahiConfig};
use crate::schedule::ScheduleConfig;
use crate::serve::server::ServeSettings;
use crate::serve::service::ServerConfig;
use crate::serve::tls::TlsConfig;
use crate::stages::detect::DetectConfig;
use crate::stages::fusion::FusionConfig;
use crate::stages::sr::SrConfig;
use crate::stages::stereo::StereoConfig;
use crate::stages::tiling::TilingConfig;
use crate::stages::track::TrackConfig;

/// The embedded default configuration (`config/default.toml`).
pub const DEFAULT_TOML: &str = include_str!("../config/default.toml");

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub models: ModelsConfig,
    pub runtime: RuntimeConfig,
    pub limits: LimitsConfig,
    pub pipeline: PipelineConfig,
    pub stereo: StereoConfig,
    pub tiling: TilingConfig,
    pub sr: SrConfig,
    pub detect: DetectConfig,
    pub fusion: FusionConfig,
    pub sahi: SahiConfig,
    pub track: TrackConfig,
    pub schedule: ScheduleConfig,
    pub log: LogConfig,
    pub server: ServerConfig,
    pub learner: LearnerConfig,
    pub tls: TlsConfig,
    /// Where the values came from, in the order they apply (not a key: set by [`Config::load`]).
    #[serde(skip)]
    pub sources: Vec<ConfigSource>,
}

/// One layer of the configuration.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum ConfigSource {
    /// `config/default.toml`, embedded in the binary.
    Embedded,
    /// `--config FILE` (or `FARSIGHT_CONFIG`).
    File { path: String },
    /// A `FARSIGHT__<SECTION>__<KEY>` variable and the key it sets.
    Env { var: String, key: String },
}

impl std::fmt::Display for ConfigSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ConfigSource::Embedded => write!(f, "config/default.toml (embedded)"),
            ConfigSource::File { path } => write!(f, "file {path}"),
            ConfigSource::Env { var, key } => write!(f, "{var} ({key})"),
        }
    }
}

impl From<&Config> for PipelineSettings {
    fn from(c: &Config) -> Self {
        PipelineSettings {
            models_dir: c.models.dir.clone(),
            runtime: c.runtime.clone(),
            limits: c.limits.clone(),
            pipeline: c.pipeline.clone(),
            stereo: c.stereo.clone(),
            tiling: c.tiling.clone(),
            sr: c.sr.clone(),
            detect: c.detect.clone(),
            fusion: c.fusion.clone(),
            sahi: c.sahi.clone(),
            track: c.track.clone(),
            initial_decision: c.learner.initial_params(c.tiling.max_tiles),
        }
    }
}

impl From<&Config> for ServeSettings {
    fn from(c: &Config) -> Self {
        ServeSettings {
            server: c.server.clone(),
            tls: c.tls.clone(),
            learner: c.learner.clone(),
            schedule: c.schedule.clone(),
            pipeline: PipelineSettings::from(c),
        }
    }
}

impl From<Config> for ServeSettings {
    fn from(c: Config) -> Self {
        ServeSettings::from(&c)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("config {path}: {detail}")]
    Read { path: String, detail: String },
    #[error("config {source_name}: {detail}")]
    Parse { source_name: String, detail: String },
    #[error("config: environment variable {var}: {detail}")]
    Env { var: String, detail: String },
    #[error("config: {0}")]
    Invalid(String),
}

impl Config {
    /// The embedded default plus environment overrides.
    pub fn load(file: Option<&Path>) -> Result<Self, ConfigError> {
        Self::load_with_env(file, std::env::vars())
    }

    /// As [`Config::load`], with the environment given explicitly (tests never touch the process env).
    pub fn load_with_env(file: Option<&Path>, env: impl IntoIterator<Item = (String, String)>) -> Result<Self, ConfigError> {
        let mut value: toml::Value = DEFAULT_TOML
            .parse::<toml::Table>()
            .map(toml::Value::Table)
            .map_err(|e| ConfigError::Parse {
                source_name: "config/default.toml (embedded)".into(),
                detail: e.to_string(),
            })?;
        let mut sources = vec![ConfigSource::Embedded];
        if let Some(path) = file {
            sources.push(ConfigSource::File {
                path: path.display().to_string(),
            });
            let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Read {
                path: path.display().to_string(),
                detail: e.to_string(),
            })?;
            let over = text.parse::<toml::Table>().map_err(|e| ConfigError::Parse {
                source_name: path.display().to_string(),
                detail: e.to_string(),
            })?;
            merge(&mut value, toml::Value::Table(over));
        }
        for (k, v) in env {
            let Some(rest) = k.strip_prefix("FARSIGHT__") else {
                continue;
            };
            let keys: Vec<String> = rest.split("__").map(|s| s.to_ascii_lowercase()).collect();
            if keys.iter().any(String::is_empty) {
                return Err(ConfigError::Env {
                    var: k.clone(),
                    detail: "empty key segment".into(),
                });
            }
            let parsed = format!("v = {v}")
                .parse::<toml::Table>()
                .ok()
                .and_then(|mut t| t.remove("v"))
                .unwrap_or(toml::Value::String(v.clone()));
            set_path(&mut value, &keys, parsed).map_err(|detail| ConfigError::Env { var: k.clone(), detail })?;
            sources.push(ConfigSource::Env {
                key: keys.join("."),
                var: k,
            });
        }
        let mut cfg: Config = value.try_into().map_err(|e: toml::de::Error| ConfigError::Parse {
            source_name: "merged configuration".into(),
            detail: e.to_string(),
        })?;
        cfg.validate()?;
        cfg.sources = sources;
        Ok(cfg)
    }

    /// Checks that do not need the models (the stages validate the rest when built).
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.limits.max_dim < crate::frame::MIN_DIM || self.limits.max_dim > 16384 {
            return Err(ConfigError::Invalid("limits.max_dim must be within 16..=16384".into()));
        }
        self.pipeline
            .mode
            .parse::<crate::pipeline::Mode>()
            .map_err(|e| ConfigError::Invalid(format!("pipeline.mode: {e}")))?;
        if !matches!(self.log.format.as_str(), "text" | "json") {
            return Err(ConfigError::Invalid("log.format must be text or json".into()));
        }
        self.tls.validate().map_err(|e| ConfigError::Invalid(e.to_string()))?;
        self.server.validate().map_err(ConfigError::Invalid)?;
        self.track.validate().map_err(|e| ConfigError::Invalid(e.to_string()))?;
        self.schedule.validate().map_err(ConfigError::Invalid)?;
        self.learner.validate().map_err(ConfigError::Invalid)?;
        Ok(())
    }
}

fn merge(base: &mut toml::Value, over: toml::Value) {
    match (base, over) {
        (toml::Value::Table(b), toml::Value::Table(o)) => {
            for (k, v) in o {
                match b.get_mut(&k) {
                    Some(existing) if existing.is_table() && v.is_table() => merge(existing, v),
                    _ => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (b, o) => *b = o,
    }
}

fn set_path(root: &mut toml::Value, keys: &[String], v: toml::Value) -> Result<(), String> {
    let mut cur = root;
    for (i, k) in keys.iter().enumerate() {
        let toml::Value::Table(t) = cur else {
            return Err(format!("{} is not a table", keys[..i].join(".")));
        };
        if i + 1 == keys.len() {
            // Keep the type of an existing string key: `FARSIGHT__MODELS__DIR=123` stays a string.
            let v = match (t.get(k), v) {
                (Some(toml::Value::String(_)), other) if !other.is_str() => {
                    toml::Value::String(other.to_string().trim_matches('"').to_string())
                }
                (_, v) => v,
            };
            t.insert(k.clone(), v);
            return Ok(());
        }
        cur = t.entry(k.clone()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The code's defaults, every section by name: a section added to [`Config`] does not
    /// compile here until it is added, so the drift test below cannot leave one out.
    fn code_defaults() -> Config {
        Config {
            models: ModelsConfig::default(),
            runtime: RuntimeConfig::default(),
            limits: LimitsConfig::default(),
            pipeline: PipelineConfig::default(),
            stereo: StereoConfig::default(),
            tiling: TilingConfig::default(),
            sr: SrConfig::default(),
            detect: DetectConfig::default(),
            fusion: FusionConfig::default(),
            sahi: SahiConfig::default(),
            track: TrackConfig::default(),
            log: crate::logging::LogConfig::default(),
            server: ServerConfig::default(),
            learner: LearnerConfig::default(),
            tls: TlsConfig::default(),
            schedule: ScheduleConfig::default(),
            sources: Vec::new(),
        }
    }

    /// Dotted paths of every key under `v` (arrays are values).
    fn key_paths(v: &toml::Value, prefix: &str, out: &mut Vec<String>) {
        if let toml::Value::Table(t) = v {
            for (k, v) in t {
                let path = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                key_paths(v, &path, out);
                out.push(path);
            }
        }
    }

    #[test]
    fn embedded_default_loads_and_matches_code_defaults() {
        let cfg = Config::load_with_env(None, Vec::new()).unwrap();
        let loaded = toml::Value::try_from(&cfg).unwrap();
        let code = toml::Value::try_from(code_defaults()).unwrap();
        // Every documented default equals the code's default, section by section, so the file
        // cannot drift.
        let sections = code.as_table().unwrap();
        assert_eq!(sections.len(), 16, "{:?}", sections.keys().collect::<Vec<_>>());
        for (name, want) in sections {
            assert_eq!(
                loaded.get(name),
                Some(want),
                "[{name}] of config/default.toml differs from the code's defaults"
            );
        }
        assert_eq!(loaded, code);
        // And the file names every key itself (serde's defaults would fill in a missing one).
        let file = toml::Value::Table(DEFAULT_TOML.parse::<toml::Table>().unwrap());
        let (mut in_file, mut in_code) = (Vec::new(), Vec::new());
        key_paths(&file, "", &mut in_file);
        key_paths(&code, "", &mut in_code);
        in_file.sort();
        in_code.sort();
        let missing: Vec<&String> = in_code.iter().filter(|k| !in_file.contains(k)).collect();
        let extra: Vec<&String> = in_file.iter().filter(|k| !in_code.contains(k)).collect();
        assert!(
            missing.is_empty() && extra.is_empty(),
            "config/default.toml lacks {missing:?} and has {extra:?} beyond the code's keys"
        );
    }

    #[test]
    fn tls_settings_are_checked_by_name() {
        let env = vec![("FARSIGHT__TLS__ENABLED".to_string(), "true".to_string())];
        let e = Config::load_with_env(None, env).unwrap_err().to_string();
        assert_eq!(e, "config: tls.cert: required when tls.enabled = true");
        let env = vec![
            ("FARSIGHT__TLS__ENABLED".to_string(), "true".to_string()),
            ("FARSIGHT__TLS__CERT".to_string(), "/etc/farsight/cert.pem".to_string()),
        ];
        let e = Config::load_with_env(None, env).unwrap_err().to_string();
        assert_eq!(e, "config: tls.key: required when tls.enabled = true");
    }

    #[test]
    fn env_overrides_and_unknown_keys() {
        let env = vec![
            ("FARSIGHT__STEREO__NUM_DISPARITIES".to_string(), "64".to_string()),
            ("FARSIGHT__DETECT__FAR__MODEL".to_string(), "/x/yolo11x.onnx".to_string()),
            ("FARSIGHT__MODELS__DIR".to_string(), "123".to_string()),
            ("OTHER".to_string(), "1".to_string()),
        ];
        let cfg = Config::load_with_env(None, env).unwrap();
        assert_eq!(
            cfg.sources,
            vec![
                ConfigSource::Embedded,
                ConfigSource::Env {
                    var: "FARSIGHT__STEREO__NUM_DISPARITIES".into(),
                    key: "stereo.num_disparities".into()
                },
                ConfigSource::Env {
                    var: "FARSIGHT__DETECT__FAR__MODEL".into(),
                    key: "detect.far.model".into()
                },
                ConfigSource::Env {
                    var: "FARSIGHT__MODELS__DIR".into(),
                    key: "models.dir".into()
                },
            ]
        );
        assert_eq!(cfg.stereo.num_disparities, 64);
        assert_eq!(cfg.detect.far.model, "/x/yolo11x.onnx");
        assert_eq!(cfg.models.dir, "123");
        let bad = Config::load_with_env(None, vec![("FARSIGHT__STEREO__NO_SUCH".to_string(), "1".to_string())]);
        assert!(bad.unwrap_err().to_string().contains("no_such"));
    }

    #[test]
    fn track_settings_are_checked_by_name() {
        let env = vec![("FARSIGHT__TRACK__MAX_TRACKS".to_string(), "0".to_string())];
        let e = Config::load_with_env(None, env).unwrap_err().to_string();
        assert!(e.contains("track.max_tracks: 0 is not within 1..=4096"), "{e}");
        let env = vec![("FARSIGHT__SERVER__MAX_TRACK_SESSIONS".to_string(), "0".to_string())];
        let e = Config::load_with_env(None, env).unwrap_err().to_string();
        assert!(e.contains("server.max_track_sessions: 0"), "{e}");
    }

    #[test]
    fn the_gate_policy_is_checked_by_name() {
        let env = vec![("FARSIGHT__LEARNER__POLICY".to_string(), "paper".to_string())];
        assert_eq!(
            Config::load_with_env(None, env).unwrap().learner.policy,
            crate::learner::Policy::Paper
        );
        let env = vec![("FARSIGHT__LEARNER__POLICY".to_string(), "oracle".to_string())];
        let e = Config::load_with_env(None, env).unwrap_err().to_string();
        assert!(e.contains("learner.policy") || e.contains("policy"), "{e}");
        assert!(e.contains("unknown variant `oracle`, expected `yield` or `paper`"), "{e}");
        let env = vec![
            ("FARSIGHT__LEARNER__PAPER_ACTIVATION_MIN".to_string(), "0.7".to_string()),
            ("FARSIGHT__LEARNER__PAPER_ACTIVATION_MAX".to_string(), "0.6".to_string()),
        ];
        let e = Config::load_with_env(None, env).unwrap_err().to_string();
        assert!(
            e.contains("learner.paper_activation_min (0.7) must not exceed learner.paper_activation_max (0.6)"),
            "{e}"
        );
    }

    #[test]
    fn vehicle_comes_from_the_environment_and_is_checked() {
        let env = |v: &str| vec![("FARSIGHT__SERVER__VEHICLE".to_string(), v.to_string())];
        assert_eq!(Config::load_with_env(None, env("car-7")).unwrap().server.vehicle, "car-7");
        let e = Config::load_with_env(None, env("car 7")).unwrap_err().to_string();
        assert!(e.contains("server.vehicle: ' ' is not allowed"), "{e}");
        let e = Config::load_with_env(None, env(&"x".repeat(65))).unwrap_err().to_string();
        assert!(e.contains("server.vehicle: 65 bytes"), "{e}");
    }

    #[test]
    fn file_overrides_merge() {
        let dir = std::env::temp_dir().join(format!("farsight-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("c.toml");
        std::fs::write(&p, "[tiling]\nmax_tiles = 3\n[pipeline]\nmode = \"static\"\n").unwrap();
        let cfg = Config::load_with_env(Some(&p), Vec::new()).unwrap();
        assert_eq!(cfg.tiling.max_tiles, 3);
        assert_eq!(cfg.tiling.min_region_px, TilingConfig::default().min_region_px);
        std::fs::write(&p, "[pipeline]\nmode = \"magic\"\n").unwrap();
        assert!(Config::load_with_env(Some(&p), Vec::new())
            .unwrap_err()
            .to_string()
            .contains("pipeline.mode"));
        std::fs::remove_dir_all(&dir).ok();
    }
}
