//! Which far score table fusion uses, by default: the one fitted for the exact pair of detectors
//! the pipeline loads.
//!
//! Fusion ranks far boxes with the near branch's: a far box's score goes through the monotone
//! table of its magnification (`[fusion] score_calibration`, module `stages::fusion`), fitted by
//! `farsight calibrate` on unlabelled drives. A table holds for one near and one far model, so
//! each is keyed by the two models' identities:
//!
//! - a model the set-up installed is identified by the SHA-256 of the registry weights it was
//!   converted from (`weights_sha256` in its set-up record, module `install`): tf2onnx's output
//!   differs byte-wise between conversions of the same weights, which compute the same scores;
//! - any other model file (a user's own detector) by the SHA-256 of the file.
//!
//! The table in force, in order:
//! 1. `[fusion.score_calibration]` set inline: applies as it is, whatever the models;
//! 2. `[fusion] score_table = FILE` (written by `farsight calibrate --out`): when its identities are
//!    the loaded models'. A file fitted for other models is refused, naming both, and 3 stays in force;
//! 3. the shipped tables (`config/score_tables.toml`, embedded) for the loaded models, if any;
//!    `score_table = "none"` turns them off. A user's own detector has none until it is
//!    calibrated, and `farsight doctor` says so.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::inference::model_path;
use crate::install::{check_model, ModelCheck};
use crate::pipeline::PipelineSettings;

/// The shipped tables (`config/score_tables.toml`).
pub const SHIPPED_TOML: &str = include_str!("../../config/score_tables.toml");

/// One fitted table: for which models, fitted on what, and its points per magnification.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScoreTable {
    /// The near detector's model file (its name, for people) and identity (see the module docs).
    pub near_model: String,
    pub near_sha256: String,
    pub far_model: String,
    pub far_sha256: String,
    /// The drives it was fitted on.
    pub fitted_on: String,
    /// `far_x<m>` → `[far score, near score]` points (the `[fusion.score_calibration]` format).
    pub points: BTreeMap<String, Vec<[f32; 2]>>,
}

/// A file of tables: `[[table]]` entries.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TableFile {
    #[serde(default)]
    pub table: Vec<ScoreTable>,
}

impl TableFile {
    pub fn parse(text: &str, name: &str) -> Result<Self, ScoreTableError> {
        toml::from_str(text).map_err(|e| ScoreTableError::Parse {
            file: name.to_string(),
            detail: e.to_string(),
        })
    }

    /// The table for the near and far identities.
    pub fn find(&self, near: &str, far: &str) -> Option<&ScoreTable> {
        self.table.iter().find(|t| t.near_sha256 == near && t.far_sha256 == far)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_default()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ScoreTableError {
    #[error("fusion.score_table {file}: {detail}")]
    Parse { file: String, detail: String },
    #[error("fusion.score_table {file}: cannot be read: {source}")]
    Read { file: String, source: std::io::Error },
}

/// A model's identity for the tables.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Identity {
    /// The model file.
    pub path: String,
    /// Its identity: the weights' SHA-256 (set-up models) or the file's; `None` when the file
    /// cannot be read (the pipeline fails to load it anyway).
    pub sha256: Option<String>,
    /// `weights` (from the set-up record) or `file`.
    pub of: &'static str,
}

impl Identity {
    /// The identity of a checked model file.
    pub fn of_check(c: &ModelCheck) -> Self {
        let weights = c
            .record
            .as_ref()
            .filter(|_| c.state.usable() && c.record.as_ref().and_then(|r| r.sha256.as_ref()) == c.sha256.as_ref())
            .and_then(|r| r.weights_sha256.clone());
        let (sha256, of) = match weights {
            Some(w) => (Some(w), "weights"),
            None => (c.sha256.clone(), "file"),
        };
        Self {
            path: c.path.display().to_string(),
            sha256,
            of,
        }
    }

    fn of_path(path: &Path) -> Self {
        Self::of_check(&check_model(path, Vec::new(), true))
    }

    fn short(&self) -> String {
        match &self.sha256 {
            Some(s) => format!("{} ({} sha256 {})", self.path, self.of, &s[..s.len().min(16)]),
            None => format!("{} (unreadable)", self.path),
        }
    }
}

/// Where the table in force came from.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum TableSource {
    /// `[fusion.score_calibration]` set inline.
    Inline,
    /// The shipped table for these models.
    Shipped { fitted_on: String },
    /// `fusion.score_table = FILE`.
    File { path: String, fitted_on: String },
    /// No table: far scores stay as the far detector gives them.
    None { why: String },
}

impl std::fmt::Display for TableSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TableSource::Inline => write!(f, "[fusion.score_calibration] (inline)"),
            TableSource::Shipped { fitted_on } => write!(f, "shipped, fitted on {fitted_on}"),
            TableSource::File { path, fitted_on } => write!(f, "{path}, fitted on {fitted_on}"),
            TableSource::None { why } => write!(f, "none: {why}"),
        }
    }
}

/// The far score table a pipeline of these settings uses.
#[derive(Debug, Clone, Serialize)]
pub struct Resolved {
    pub points: BTreeMap<String, Vec<[f32; 2]>>,
    pub source: TableSource,
    /// A `score_table` file refused because it was fitted for other models (the message names
    /// both); the table in force is the default.
    pub refused: Option<String>,
    pub near: Identity,
    pub far: Identity,
}

/// The tables in force for `settings` (see the module docs). A `score_table` file that cannot be
/// read or parsed is an error; one for other models is refused (in [`Resolved::refused`]).
pub fn resolve(settings: &PipelineSettings) -> Result<Resolved, ScoreTableError> {
    let dir = settings.models_dir.as_str();
    let near_path = model_path(dir, &settings.detect.near.model);
    let far_path = model_path(dir, &settings.detect.far.model);
    let near = Identity::of_path(&near_path);
    let far = if far_path == near_path {
        near.clone()
    } else {
        Identity::of_path(&far_path)
    };
    resolve_for(settings, near, far)
}

/// [`resolve`] for models of known identities.
pub fn resolve_for(settings: &PipelineSettings, near: Identity, far: Identity) -> Result<Resolved, ScoreTableError> {
    let fusion = &settings.fusion;
    let mut out = Resolved {
        points: BTreeMap::new(),
        source: TableSource::None { why: String::new() },
        refused: None,
        near,
        far,
    };
    if !fusion.score_calibration.is_empty() {
        out.points = fusion.score_calibration.clone();
        out.source = TableSource::Inline;
        return Ok(out);
    }
    let (Some(n), Some(f)) = (out.near.sha256.clone(), out.far.sha256.clone()) else {
        out.source = TableSource::None {
            why: "a model file cannot be read".into(),
        };
        return Ok(out);
    };
    let choice = fusion.score_table.trim();
    if choice == "none" {
        out.source = TableSource::None {
            why: "fusion.score_table = \"none\"".into(),
        };
        return Ok(out);
    }
    if !choice.is_empty() {
        let text = std::fs::read_to_string(choice).map_err(|source| ScoreTableError::Read {
            file: choice.to_string(),
            source,
        })?;
        let file = TableFile::parse(&text, choice)?;
        if let Some(t) = file.find(&n, &f) {
            out.points = t.points.clone();
            out.source = TableSource::File {
                path: choice.to_string(),
                fitted_on: t.fitted_on.clone(),
            };
            return Ok(out);
        }
        let fitted: Vec<String> = file
            .table
            .iter()
            .map(|t| {
                // The file's own text: cut at a character, never inside one.
                let head = |h: &str| h.chars().take(16).collect::<String>();
                format!(
                    "near {} sha256 {} / far {} sha256 {}",
                    t.near_model,
                    head(&t.near_sha256),
                    t.far_model,
                    head(&t.far_sha256)
                )
            })
            .collect();
        out.refused =
            Some(format!(
            "fusion.score_table {choice}: fitted for {}, but the loaded models are near {} / far {}: refused, the default stays in force",
            if fitted.is_empty() { "no models (no [[table]])".to_string() } else { fitted.join("; ") },
            out.near.short(),
            out.far.short()
        ));
    }
    let shipped = TableFile::parse(SHIPPED_TOML, "config/score_tables.toml (embedded)")?;
    match shipped.find(&n, &f) {
        Some(t) => {
            out.points = t.points.clone();
            out.source = TableSource::Shipped {
                fitted_on: t.fitted_on.clone(),
            };
        }
        None => {
            out.source = TableSource::None {
                why: format!(
                    "no shipped table for near {} / far {}: fit one with `farsight calibrate --kitti <your drives> --out FILE` and set fusion.score_table = FILE",
                    out.near.short(),
                    out.far.short()
                ),
            };
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn id(sha: &str) -> Identity {
        Identity {
            path: format!("{sha}.onnx"),
            sha256: Some(sha.repeat(8)),
            of: "file",
        }
    }

    fn settings() -> PipelineSettings {
        PipelineSettings::from(&crate::config::Config::load_with_env(None, Vec::new()).unwrap())
    }

    #[test]
    fn the_shipped_tables_parse_and_each_is_accepted_by_fusion() {
        let f = TableFile::parse(SHIPPED_TOML, "shipped").unwrap();
        assert!(!f.table.is_empty());
        for t in &f.table {
            let cfg = crate::stages::fusion::FusionConfig {
                score_calibration: t.points.clone(),
                ..Default::default()
            };
            crate::stages::fusion::Fusion::new(&cfg).unwrap();
            assert_eq!(t.near_sha256.len(), 64);
            assert_eq!(t.far_sha256.len(), 64);
        }
    }

    #[test]
    fn a_table_for_other_models_is_refused_naming_both_and_the_default_stays() {
        let shipped = TableFile::parse(SHIPPED_TOML, "shipped").unwrap();
        let t = &shipped.table[0];
        let near = Identity {
            path: "n.onnx".into(),
            sha256: Some(t.near_sha256.clone()),
            of: "weights",
        };
        let far = Identity {
            path: "f.onnx".into(),
            sha256: Some(t.far_sha256.clone()),
            of: "weights",
        };
        let dir = std::env::temp_dir().join(format!("farsight-score-table-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let other = dir.join("other.toml");
        let mut wrong = t.clone();
        wrong.near_sha256 = "ab".repeat(32);
        wrong.near_model = "mine.onnx".into();
        wrong.points = [("far_x2".to_string(), vec![[0.1, 0.9], [0.2, 0.95]])].into_iter().collect();
        std::fs::write(&other, TableFile { table: vec![wrong] }.to_toml()).unwrap();
        let mut s = settings();
        s.fusion.score_table = other.display().to_string();
        let r = resolve_for(&s, near.clone(), far.clone()).unwrap();
        let why = r.refused.clone().unwrap();
        assert!(why.contains(&"ab".repeat(8)) && why.contains(&t.near_sha256[..16]), "{why}");
        assert!(why.contains("mine.onnx") && why.contains("n.onnx"), "{why}");
        assert_eq!(r.points, t.points, "the shipped table stays in force");
        assert!(matches!(r.source, TableSource::Shipped { .. }));
        // The same file for these models is taken.
        let mine = dir.join("mine.toml");
        let mut right = t.clone();
        right.fitted_on = "my drives".into();
        right.points = [("far_x2".to_string(), vec![[0.1, 0.9], [0.2, 0.95]])].into_iter().collect();
        std::fs::write(
            &mine,
            TableFile {
                table: vec![right.clone()],
            }
            .to_toml(),
        )
        .unwrap();
        s.fusion.score_table = mine.display().to_string();
        let r = resolve_for(&s, near.clone(), far.clone()).unwrap();
        assert!(r.refused.is_none());
        assert_eq!(r.points, right.points);
        // A hash that is not hex (multi-byte characters) is named as written, without a panic.
        let mut odd = t.clone();
        odd.near_sha256 = format!("a{}", "é".repeat(20)); // byte 16 falls inside a character
        std::fs::write(&other, TableFile { table: vec![odd] }.to_toml()).unwrap();
        s.fusion.score_table = other.display().to_string();
        let why = resolve_for(&s, near.clone(), far.clone()).unwrap().refused.unwrap();
        assert!(why.contains(&format!("a{} ", "é".repeat(15))), "{why}");
        // An unreadable or malformed file is an error naming it.
        s.fusion.score_table = dir.join("missing.toml").display().to_string();
        let e = resolve_for(&s, near.clone(), far.clone()).unwrap_err().to_string();
        assert!(e.contains("missing.toml"), "{e}");
        std::fs::write(&other, "[[table]]\nnear_model = 1\n").unwrap();
        s.fusion.score_table = other.display().to_string();
        let e = resolve_for(&s, near, far).unwrap_err().to_string();
        assert!(e.contains("other.toml"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_users_model_has_no_table_until_calibrated_and_inline_tables_apply_as_they_are() {
        let mut s = settings();
        let r = resolve_for(&s, id("1"), id("2")).unwrap();
        assert!(r.points.is_empty());
        match &r.source {
            TableSource::None { why } => assert!(why.contains("farsight calibrate") && why.contains("1.onnx"), "{why}"),
            o => panic!("{o:?}"),
        }
        s.fusion.score_table = "none".into();
        assert!(resolve_for(&s, id("1"), id("2")).unwrap().points.is_empty());
        s.fusion.score_calibration = [("far_x1".to_string(), vec![[0.3, 0.2], [0.9, 0.8]])].into_iter().collect();
        let r = resolve_for(&s, id("1"), id("2")).unwrap();
        assert_eq!(r.source, TableSource::Inline);
        assert_eq!(r.points.len(), 1);
    }
}
