//! Learned state that moves between vehicles: the versioned JSON document of `farsight learner
//! export` / `import` / `merge` and of the `ExportLearner` / `ImportLearner` RPCs.
//!
//! A document is `{"version": 1, "origin": "…", "cameras": [{…}, …]}`; each camera carries its
//! parameters, phase, counters and sliding window exactly as the learner holds them, so a camera
//! exported and imported (under another name) continues where it was. Reading is strict: unknown
//! fields, an unknown version, values out of range and repeated cameras are refused with a message
//! naming the field (`cameras[2].threshold: …`). The SQL stays in [`super::store`].
//!
//! [`merge`] combines cameras (of one vehicle or many) into one seed: each parameter is the
//! **median** over the cameras, taken on its own (for an even count the mean of the two middle
//! values; `max_tiles` that median rounded down), in phase `init` with no window and zero
//! counters, so a new camera fills its window from its own frames, starting from the fleet's
//! thresholds instead of the conservative `learner.init_*` values, and then learns on.

use std::collections::{HashMap, HashSet, VecDeque};

use serde::{Deserialize, Serialize};

use super::{CameraLearner, Observation, Phase, UpdateRecord};

/// The document version this build writes and reads.
pub const VERSION: u64 = 1;
/// Largest document accepted, bytes (a camera with a 60-frame window is about 10 KB).
pub const MAX_DOCUMENT_BYTES: usize = 16 << 20;
/// Longest window accepted per camera (the learner keeps `learner.window`, 60 by default, and
/// trims a longer one at its next frame).
pub const MAX_WINDOW: usize = 100_000;
/// Largest far distance accepted, metres.
pub const MAX_FAR_M: f32 = 1000.0;

#[derive(Debug, thiserror::Error)]
pub enum TransferError {
    /// The document is not JSON at all.
    #[error("{origin}: not a JSON document: {detail}")]
    Malformed { origin: String, detail: String },
    /// A field is missing, unknown, of the wrong type or out of range.
    #[error("{origin}: {field}: {detail}")]
    Field { origin: String, field: String, detail: String },
    /// The camera already has learned state where the document goes.
    #[error("{origin}: {field}: camera {camera:?} already has learned state in {target}; import with replace (--replace, ImportLearnerRequest.replace) to overwrite it")]
    Exists {
        origin: String,
        field: String,
        camera: String,
        target: String,
    },
}

/// One observation of a camera's window, as in the learner.
pub type ObservationDoc = Observation;

/// One camera in a document.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraDoc {
    pub camera_id: String,
    /// `init`, `learn` or `optimize`.
    pub phase: Phase,
    /// The decision threshold θ, 0..=1.
    pub threshold: f64,
    /// Gates on `1−Sκ`, `1−Sρ` and `Sv`, each 0..=1.
    pub curvature_threshold: f64,
    pub density_threshold: f64,
    pub visibility_threshold: f64,
    /// Where the far field begins, metres (0 < d ≤ 1000).
    pub far_distance_m: f32,
    /// Tile budget, 1..=`tiling.max_tiles` of the importing configuration.
    pub max_tiles: usize,
    pub frames_seen: u64,
    pub updates: u64,
    pub converged_streak: u32,
    /// The sliding window, oldest first.
    pub window: Vec<ObservationDoc>,
}

/// A learner document, version 1.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LearnerDocument {
    pub version: u64,
    /// Where it came from (free text, for people).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub origin: String,
    pub cameras: Vec<CameraDoc>,
}

impl From<&CameraLearner> for CameraDoc {
    fn from(l: &CameraLearner) -> Self {
        CameraDoc {
            camera_id: l.camera_id.clone(),
            phase: l.phase,
            threshold: l.threshold,
            curvature_threshold: l.curvature_threshold,
            density_threshold: l.density_threshold,
            visibility_threshold: l.visibility_threshold,
            far_distance_m: l.far_m,
            max_tiles: l.max_tiles,
            frames_seen: l.frames_seen,
            updates: l.updates,
            converged_streak: l.converged_streak,
            window: l.window.iter().cloned().collect(),
        }
    }
}

impl From<CameraDoc> for CameraLearner {
    fn from(c: CameraDoc) -> Self {
        CameraLearner {
            camera_id: c.camera_id,
            phase: c.phase,
            threshold: c.threshold,
            curvature_threshold: c.curvature_threshold,
            density_threshold: c.density_threshold,
            visibility_threshold: c.visibility_threshold,
            far_m: c.far_distance_m,
            max_tiles: c.max_tiles,
            frames_seen: c.frames_seen,
            updates: c.updates,
            converged_streak: c.converged_streak,
            window: VecDeque::from(c.window),
        }
    }
}

/// What the importing side allows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// `tiling.max_tiles`: the largest tile budget a camera may have.
    pub max_tiles: usize,
    /// `server.max_camera_id_len`, bytes.
    pub max_camera_id_len: usize,
}

/// How an import treats the document.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ImportOptions {
    /// Import the document's only camera under this id.
    pub rename: Option<String>,
    /// Start every imported camera in this phase (`learn` also clears its converged streak, so
    /// it must converge again on its own frames).
    pub phase: Option<Phase>,
    /// Overwrite cameras that already have state.
    pub replace: bool,
}

/// Every camera in `cameras` as a document (sorted by camera id).
pub fn export(cameras: &[CameraLearner], origin: &str) -> LearnerDocument {
    let mut cameras: Vec<CameraDoc> = cameras.iter().map(CameraDoc::from).collect();
    cameras.sort_by(|a, b| a.camera_id.cmp(&b.camera_id));
    LearnerDocument {
        version: VERSION,
        origin: origin.to_string(),
        cameras,
    }
}

impl LearnerDocument {
    /// Pretty JSON with a final newline.
    pub fn to_json(&self) -> String {
        // Plain data (strings, numbers, booleans, lists): serialising it cannot fail.
        serde_json::to_string_pretty(self).unwrap_or_default() + "\n"
    }
}

fn field(origin: &str, field: impl Into<String>, detail: impl Into<String>) -> TransferError {
    TransferError::Field {
        origin: origin.to_string(),
        field: field.into(),
        detail: detail.into(),
    }
}

/// Reads a document: JSON, then the version, then the structure (unknown fields refused), then
/// every value's range (see [`validate`]). `origin` names it in errors (a file, `request`).
pub fn parse(origin: &str, text: &str, limits: &Limits) -> Result<LearnerDocument, TransferError> {
    if text.len() > MAX_DOCUMENT_BYTES {
        return Err(TransferError::Malformed {
            origin: origin.into(),
            detail: format!("{} bytes, at most {MAX_DOCUMENT_BYTES}", text.len()),
        });
    }
    let value: serde_json::Value = serde_json::from_str(text).map_err(|e| TransferError::Malformed {
        origin: origin.into(),
        detail: e.to_string(),
    })?;
    let Some(obj) = value.as_object() else {
        return Err(field(origin, "(document)", "not a JSON object"));
    };
    match obj.get("version") {
        None => return Err(field(origin, "version", format!("missing (this farsight reads version {VERSION})"))),
        Some(v) if v.as_u64() == Some(VERSION) => {}
        Some(v) => {
            return Err(field(
                origin,
                "version",
                format!("{v} is not supported (this farsight reads version {VERSION})"),
            ))
        }
    }
    let doc: LearnerDocument = serde_path_to_error::deserialize(value).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner().to_string();
        field(origin, if path == "." { "(document)".into() } else { path }, inner)
    })?;
    validate(origin, &doc, limits)?;
    Ok(doc)
}

fn in_unit(origin: &str, name: String, v: f64) -> Result<(), TransferError> {
    if v.is_finite() && (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        Err(field(origin, name, format!("{v} is outside 0..=1")))
    }
}

/// Range checks of every camera; the first failure names its field.
pub fn validate(origin: &str, doc: &LearnerDocument, limits: &Limits) -> Result<(), TransferError> {
    let mut seen = HashSet::new();
    for (i, c) in doc.cameras.iter().enumerate() {
        let at = |name: &str| format!("cameras[{i}].{name}");
        check_camera_id(origin, &at("camera_id"), &c.camera_id, limits)?;
        if !seen.insert(c.camera_id.as_str()) {
            return Err(field(
                origin,
                at("camera_id"),
                format!("camera {:?} appears more than once in the document", c.camera_id),
            ));
        }
        for (name, v) in [
            ("threshold", c.threshold),
            ("curvature_threshold", c.curvature_threshold),
            ("density_threshold", c.density_threshold),
            ("visibility_threshold", c.visibility_threshold),
        ] {
            in_unit(origin, at(name), v)?;
        }
        if !(c.far_distance_m.is_finite() && c.far_distance_m > 0.0 && c.far_distance_m <= MAX_FAR_M) {
            return Err(field(
                origin,
                at("far_distance_m"),
                format!("{} is outside (0, {MAX_FAR_M}] metres", c.far_distance_m),
            ));
        }
        if c.max_tiles == 0 || c.max_tiles > limits.max_tiles {
            return Err(field(
                origin,
                at("max_tiles"),
                format!("{} is outside 1..={} (tiling.max_tiles here)", c.max_tiles, limits.max_tiles),
            ));
        }
        // SQLite stores the counters as signed 64-bit integers.
        if i64::try_from(c.frames_seen).is_err() {
            return Err(field(
                origin,
                at("frames_seen"),
                format!("{} is larger than {}", c.frames_seen, i64::MAX),
            ));
        }
        if c.updates > c.frames_seen {
            return Err(field(
                origin,
                at("updates"),
                format!(
                    "{} is more than frames_seen ({}): at most one update per frame",
                    c.updates, c.frames_seen
                ),
            ));
        }
        if c.window.len() > MAX_WINDOW {
            return Err(field(
                origin,
                at("window"),
                format!("{} observations, at most {MAX_WINDOW}", c.window.len()),
            ));
        }
        for (j, o) in c.window.iter().enumerate() {
            let at = |name: &str| format!("cameras[{i}].window[{j}].{name}");
            for (name, v) in [
                ("score", o.score),
                ("straightness", o.straightness),
                ("openness", o.openness),
                ("visibility", o.visibility),
                ("far_share", o.far_share),
            ] {
                in_unit(origin, at(name), v)?;
            }
            if !(o.sr_path_ms.is_finite() && o.sr_path_ms >= 0.0) {
                return Err(field(origin, at("sr_path_ms"), format!("{} is not a time ≥ 0", o.sr_path_ms)));
            }
        }
    }
    Ok(())
}

fn check_camera_id(origin: &str, name: &str, id: &str, limits: &Limits) -> Result<(), TransferError> {
    if id.is_empty() {
        return Err(field(origin, name, "empty"));
    }
    if id.len() > limits.max_camera_id_len {
        return Err(field(
            origin,
            name,
            format!(
                "{} bytes, at most {} (server.max_camera_id_len)",
                id.len(),
                limits.max_camera_id_len
            ),
        ));
    }
    if id.chars().any(char::is_control) {
        return Err(field(origin, name, "control characters are not allowed"));
    }
    Ok(())
}

/// The cameras to write for an import of `doc` (renamed, phase set) and their history rows,
/// refusing cameras that `existing` already holds unless `opts.replace`. `target` names the
/// destination in errors.
pub fn plan_import(
    origin: &str,
    doc: &LearnerDocument,
    opts: &ImportOptions,
    limits: &Limits,
    existing: &HashSet<String>,
    target: &str,
) -> Result<(Vec<CameraLearner>, Vec<UpdateRecord>), TransferError> {
    if doc.cameras.is_empty() {
        return Err(field(origin, "cameras", "empty: nothing to import"));
    }
    if let Some(name) = &opts.rename {
        if doc.cameras.len() != 1 {
            return Err(field(
                origin,
                "cameras",
                format!(
                    "{} cameras; a new camera id (--as, as_camera_id) renames exactly one",
                    doc.cameras.len()
                ),
            ));
        }
        check_camera_id(origin, "as_camera_id", name, limits)?;
    }
    let mut states = Vec::with_capacity(doc.cameras.len());
    let mut history = Vec::with_capacity(doc.cameras.len());
    for (i, c) in doc.cameras.iter().enumerate() {
        let mut l = CameraLearner::from(c.clone());
        if let Some(name) = &opts.rename {
            l.camera_id = name.clone();
        }
        if existing.contains(&l.camera_id) && !opts.replace {
            return Err(TransferError::Exists {
                origin: origin.into(),
                field: format!("cameras[{i}].camera_id"),
                camera: l.camera_id,
                target: target.into(),
            });
        }
        if let Some(p) = opts.phase {
            if p == Phase::Learn && l.phase != Phase::Learn {
                l.converged_streak = 0;
            }
            l.phase = p;
        }
        let from = if l.camera_id == c.camera_id {
            String::new()
        } else {
            format!(" from camera {:?}", c.camera_id)
        };
        let mut reason = format!("imported{from} ({origin})");
        if !doc.origin.is_empty() {
            reason.push_str(&format!("; document origin: {}", doc.origin));
        }
        history.push(l.record(reason));
        states.push(l);
    }
    Ok((states, history))
}

/// Median of `v` (not empty): the middle value, or the mean of the two middle values.
fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// One seed camera `name` from the cameras of `docs` (only those called `camera` when given):
/// the median of each parameter (see the module docs), phase `init`, no window, zero counters.
pub fn merge(docs: &[(String, LearnerDocument)], camera: Option<&str>, name: &str) -> Result<LearnerDocument, TransferError> {
    let picked: Vec<(&str, &CameraDoc)> = docs
        .iter()
        .flat_map(|(origin, d)| d.cameras.iter().map(move |c| (origin.as_str(), c)))
        .filter(|(_, c)| camera.is_none_or(|want| c.camera_id == want))
        .collect();
    if picked.is_empty() {
        let what = camera.map_or("no cameras".to_string(), |c| format!("no camera {c:?}"));
        return Err(field("learner merge", "cameras", format!("{what} in {} document(s)", docs.len())));
    }
    let med = |f: fn(&CameraDoc) -> f64| median(&mut picked.iter().map(|(_, c)| f(c)).collect::<Vec<_>>());
    let mut by_origin: Vec<(String, Vec<String>)> = Vec::new();
    let mut index: HashMap<&str, usize> = HashMap::new();
    for (o, c) in &picked {
        let k = *index.entry(o).or_insert_with(|| {
            by_origin.push((o.to_string(), Vec::new()));
            by_origin.len() - 1
        });
        by_origin[k].1.push(c.camera_id.clone());
    }
    let sources: Vec<String> = by_origin.iter().map(|(o, cs)| format!("{o}: {}", cs.join(", "))).collect();
    let seed = CameraDoc {
        camera_id: name.to_string(),
        phase: Phase::Init,
        threshold: med(|c| c.threshold),
        curvature_threshold: med(|c| c.curvature_threshold),
        density_threshold: med(|c| c.density_threshold),
        visibility_threshold: med(|c| c.visibility_threshold),
        far_distance_m: med(|c| f64::from(c.far_distance_m)) as f32,
        max_tiles: (med(|c| c.max_tiles as f64).floor() as usize).max(1),
        frames_seen: 0,
        updates: 0,
        converged_streak: 0,
        window: Vec::new(),
    };
    Ok(LearnerDocument {
        version: VERSION,
        origin: format!("learner merge: median of {} cameras ({})", picked.len(), sources.join("; ")),
        cameras: vec![seed],
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::LearnerConfig;

    const LIMITS: Limits = Limits {
        max_tiles: 6,
        max_camera_id_len: 128,
    };

    fn camera(id: &str, threshold: f64, tiles: usize) -> CameraLearner {
        let mut l = CameraLearner::new(id, &LearnerConfig::default(), tiles);
        l.threshold = threshold;
        l.phase = Phase::Optimize;
        l.frames_seen = 500;
        l.updates = 20;
        l.converged_streak = 3;
        l.window.push_back(Observation {
            score: 0.1 + threshold / 3.0,
            straightness: 0.8,
            openness: 0.7,
            visibility: 0.6,
            far_share: 0.25,
            sr_on: true,
            sr_path_ms: 123.456,
        });
        l
    }

    #[test]
    fn export_parse_round_trip_is_exact() {
        let cams = vec![camera("b", 0.123_456_789_012_345_67, 4), camera("a", 0.7, 6)];
        let doc = export(&cams, "test");
        assert_eq!(doc.cameras[0].camera_id, "a");
        let back = parse("t.json", &doc.to_json(), &LIMITS).unwrap();
        assert_eq!(back, doc);
        let l = CameraLearner::from(back.cameras[1].clone());
        assert_eq!(l, cams[0]);
    }

    fn err(text: &str) -> String {
        parse("doc.json", text, &LIMITS).unwrap_err().to_string()
    }

    #[test]
    fn bad_documents_name_the_field() {
        let good = export(&[camera("front", 0.5, 4)], "").to_json();
        assert!(err("{\"version\": 1,").contains("doc.json: not a JSON document"), "{}", err("{"));
        assert!(err("[]").contains("(document): not a JSON object"));
        assert!(err("{\"cameras\": []}").contains("version: missing"));
        assert!(err(&good.replace("\"version\": 1", "\"version\": 2")).contains("version: 2 is not supported"));
        assert!(err(&good.replace("\"version\": 1", "\"version\": \"1\"")).contains("version: \"1\" is not supported"));
        let e = err(&good.replace("\"threshold\": 0.5", "\"threshold\": 1.5"));
        assert!(e.contains("cameras[0].threshold: 1.5 is outside 0..=1"), "{e}");
        let e = err(&good.replace("\"phase\": \"optimize\"", "\"phase\": \"sleep\""));
        assert!(e.contains("cameras[0].phase: unknown variant `sleep`"), "{e}");
        let e = err(&good.replace("\"max_tiles\": 4", "\"max_tiles\": 9"));
        assert!(e.contains("cameras[0].max_tiles: 9 is outside 1..=6"), "{e}");
        let e = err(&good.replace("\"max_tiles\": 4", "\"max_tiles\": -1"));
        assert!(e.contains("cameras[0].max_tiles: invalid value"), "{e}");
        let e = err(&good.replace("\"sr_path_ms\": 123.456", "\"sr_path_ms\": -1"));
        assert!(e.contains("cameras[0].window[0].sr_path_ms: -1 is not a time"), "{e}");
        let e = err(&good.replace("\"updates\": 20", "\"updates\": 20, \"colour\": 3"));
        assert!(
            e.contains("cameras[0].colour: unknown field `colour`") || e.contains("cameras[0]: unknown field `colour`"),
            "{e}"
        );
        let e = err(&good.replace("\"updates\": 20,", ""));
        assert!(e.contains("missing field `updates`"), "{e}");
        let e = err(&good.replace("\"updates\": 20", "\"updates\": 501"));
        assert!(e.contains("cameras[0].updates: 501 is more than frames_seen"), "{e}");
        let e = err(&good.replace("\"camera_id\": \"front\"", "\"camera_id\": \"\""));
        assert!(e.contains("cameras[0].camera_id: empty"), "{e}");
        let two = export(&[camera("front", 0.5, 4), camera("front", 0.6, 4)], "").to_json();
        assert!(err(&two).contains("cameras[1].camera_id: camera \"front\" appears more than once"));
    }

    #[test]
    fn import_plan_renames_sets_phase_and_refuses_existing() {
        let doc = export(&[camera("front", 0.5, 4)], "car-7");
        let existing: HashSet<String> = ["seed".to_string()].into();
        let opts = ImportOptions {
            rename: Some("new".into()),
            phase: Some(Phase::Learn),
            replace: false,
        };
        let (s, h) = plan_import("f.json", &doc, &opts, &LIMITS, &existing, "x.db").unwrap();
        assert_eq!(
            (s[0].camera_id.as_str(), s[0].phase, s[0].converged_streak),
            ("new", Phase::Learn, 0)
        );
        assert_eq!(s[0].threshold, 0.5);
        assert!(
            h[0].reason
                .contains("imported from camera \"front\" (f.json); document origin: car-7"),
            "{}",
            h[0].reason
        );
        let opts = ImportOptions {
            rename: Some("seed".into()),
            ..Default::default()
        };
        let e = plan_import("f.json", &doc, &opts, &LIMITS, &existing, "x.db")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cameras[0].camera_id: camera \"seed\" already has learned state in x.db"),
            "{e}"
        );
        let opts = ImportOptions { replace: true, ..opts };
        assert!(plan_import("f.json", &doc, &opts, &LIMITS, &existing, "x.db").is_ok());
        let two = export(&[camera("a", 0.5, 4), camera("b", 0.5, 4)], "");
        let opts = ImportOptions {
            rename: Some("c".into()),
            ..Default::default()
        };
        let e = plan_import("f.json", &two, &opts, &LIMITS, &existing, "x.db")
            .unwrap_err()
            .to_string();
        assert!(e.contains("cameras: 2 cameras"), "{e}");
    }

    #[test]
    fn merge_takes_the_median_of_each_parameter() {
        let a = export(&[camera("front", 0.2, 2), camera("rear", 0.9, 6)], "");
        let b = export(&[camera("front", 0.4, 4), camera("front-2", 0.5, 5)], "");
        let docs = vec![("a.json".to_string(), a), ("b.json".to_string(), b)];
        let m = merge(&docs, None, "seed").unwrap();
        let c = &m.cameras[0];
        // θ: 0.2 0.4 0.5 0.9 → (0.4 + 0.5) / 2; tiles: 2 4 5 6 → 4.5 → 4.
        assert!((c.threshold - 0.45).abs() < 1e-12);
        assert_eq!((c.max_tiles, c.phase, c.frames_seen, c.window.len()), (4, Phase::Init, 0, 0));
        assert!(
            m.origin
                .contains("median of 4 cameras (a.json: front, rear; b.json: front, front-2)"),
            "{}",
            m.origin
        );
        let only_front = merge(&docs, Some("front"), "seed").unwrap();
        assert!((only_front.cameras[0].threshold - 0.3).abs() < 1e-12);
        assert!(merge(&docs, Some("side"), "seed")
            .unwrap_err()
            .to_string()
            .contains("no camera \"side\""));
        // A merged seed is itself a valid document.
        assert!(parse("m", &m.to_json(), &LIMITS).is_ok());
    }
}
