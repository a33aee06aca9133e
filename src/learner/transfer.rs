//! Learned state that moves between vehicles: the versioned JSON document of `farsight learner
//! export` / `import` / `merge` and of the `ExportLearner` / `ImportLearner` RPCs.
//!
//! A document is `{"version": 3, "origin": "…", "cameras": [{…}, …]}`; each camera carries its
//! gate policy (`yield` or `paper`, with the paper gate's θ), model (weights by feature name),
//! bar, running means, phase, counters and sliding window exactly as the learner holds them, so a camera exported and imported (under another name) continues
//! where it was. Reading is strict: unknown fields, an unknown version, values out of range,
//! weights that are not finite, unknown features and repeated cameras are refused with a message
//! naming the field (`cameras[2].weights.score: …`). A weight this document does not name (a
//! feature added after it was written) starts at 0. Version 2 (before the paper gate) is read
//! as yield-gate cameras. Version 1 (the activation-ratio learner's θ and gates) is refused:
//! nothing in it carries over to the yield gate. A camera appears at most once per policy; an
//! import puts each state under its own policy (a camera's paper state never replaces its yield
//! state), and [`merge`] refuses cameras of different policies. The SQL stays in
//! [`super::store`].
//!
//! [`merge`] combines cameras (of one vehicle or many) into one seed: each weight, the bar, the
//! running mean of the far path's cost, the coherence and the tile budget are the **median** over the cameras, taken
//! on their own (for an even count the mean of the two middle values; `max_tiles` that median
//! rounded down), in phase `init` with no window and zero counters, so a new camera fills its
//! window from its own frames, starting from the fleet's model instead of zero weights, and then
//! learns on.

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};

use serde::{Deserialize, Serialize};

use super::{CameraLearner, LearnerConfig, Observation, Phase, Policy, UpdateRecord};
use crate::stages::decision::{FEATURES, N_FEATURES};

/// The document version this build writes and reads.
pub const VERSION: u64 = 3;
/// The version before the paper gate, still read (its cameras are of the yield gate).
pub const VERSION_YIELD_ONLY: u64 = 2;
/// Largest document accepted, bytes (a camera with a 100-frame window is about 20 KB; the default window is 200).
pub const MAX_DOCUMENT_BYTES: usize = 16 << 20;
/// Longest window accepted per camera (the learner keeps `learner.window`, 200 by default, and
/// trims a longer one at its next frame).
pub const MAX_WINDOW: usize = 100_000;
/// Largest far distance accepted, metres.
pub const MAX_FAR_M: f32 = 1000.0;
/// Largest weight magnitude (features are within 0..=1: a weight of 50 already makes P 0 or 1).
pub const MAX_WEIGHT: f64 = 50.0;
/// Largest far-path time accepted, milliseconds.
pub const MAX_COST_MS: f64 = 600_000.0;
/// Largest yield accepted (detections of one far pass).
pub const MAX_YIELD: f64 = 10_000.0;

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
    /// The gate: `yield` or `paper` (absent in version 2: `yield`).
    #[serde(default)]
    pub policy: Policy,
    /// The paper gate's threshold on `S`, 0..=1 (0 for the yield gate).
    #[serde(default)]
    pub theta: f64,
    /// `init`, `learn` or `optimize`.
    pub phase: Phase,
    /// The model's weights by feature name (`stages::decision::FEATURES`), each finite, at most
    /// [`MAX_WEIGHT`] in magnitude; a feature left out weighs 0.
    pub weights: BTreeMap<String, f64>,
    /// The bar, expected far detections per millisecond of far path, ≥ 0.
    pub bar_per_ms: f64,
    /// Running mean far-path time, milliseconds (0..=[`MAX_COST_MS`]; 0 = not measured).
    pub cost_ms: f64,
    /// Running mean far-path time per megapixel of magnified crops (0..=[`MAX_COST_MS`]).
    pub ms_per_mpx: f64,
    /// Running share of far passes that found something, 0..=1.
    pub recent_yield: f64,
    /// Running share of a frame's detections found again in the next, 0..=1.
    pub coherence: f64,
    /// Frames under the bar so far (≤ `frames_seen`).
    pub under_bar: u64,
    /// Labelled far passes learned from (≤ `frames_seen`).
    pub labels: u64,
    /// Where the far field started on the last frame, metres (0 ≤ d ≤ 1000; 0 = no frame yet).
    pub far_distance_m: f32,
    /// Tile budget, 1..=`tiling.max_tiles` of the importing configuration.
    pub max_tiles: usize,
    pub frames_seen: u64,
    pub updates: u64,
    pub converged_streak: u32,
    /// The sliding window, oldest first.
    pub window: Vec<ObservationDoc>,
}

/// A learner document, version 3 (or 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LearnerDocument {
    pub version: u64,
    /// Where it came from (free text, for people).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub origin: String,
    pub cameras: Vec<CameraDoc>,
}

/// The weights by feature name.
pub fn weights_map(w: &[f64]) -> BTreeMap<String, f64> {
    FEATURES
        .iter()
        .zip(w.iter().chain(std::iter::repeat(&0.0)))
        .map(|(k, v)| (k.to_string(), *v))
        .collect()
}

/// The weights in feature order from a map by name: unknown names, values that are not finite
/// or beyond [`MAX_WEIGHT`] are refused (the message names the feature); missing ones are 0.
pub fn weights_from_map(m: &BTreeMap<String, f64>) -> Result<Vec<f64>, (String, String)> {
    let mut w = vec![0.0; N_FEATURES];
    for (k, v) in m {
        let Some(i) = FEATURES.iter().position(|f| f == k) else {
            return Err((k.clone(), format!("unknown feature (this farsight knows {})", FEATURES.join(", "))));
        };
        if !(v.is_finite() && v.abs() <= MAX_WEIGHT) {
            return Err((k.clone(), format!("{v} is not a weight within ±{MAX_WEIGHT}")));
        }
        w[i] = *v;
    }
    Ok(w)
}

/// The weights as the database keeps them (a JSON object by feature name).
pub fn weights_to_json(w: &[f64]) -> String {
    serde_json::to_string(&weights_map(w)).unwrap_or_else(|_| "{}".into())
}

/// The weights from the database's JSON object (see [`weights_from_map`]).
pub fn weights_from_json(text: &str) -> Result<Vec<f64>, String> {
    let m: BTreeMap<String, f64> = serde_json::from_str(text).map_err(|e| e.to_string())?;
    weights_from_map(&m).map_err(|(k, d)| format!("{k}: {d}"))
}

impl From<&CameraLearner> for CameraDoc {
    fn from(l: &CameraLearner) -> Self {
        CameraDoc {
            camera_id: l.camera_id.clone(),
            policy: l.policy,
            theta: l.theta,
            phase: l.phase,
            weights: weights_map(&l.weights),
            bar_per_ms: l.bar_per_ms,
            cost_ms: l.cost_ms,
            ms_per_mpx: l.ms_per_mpx,
            recent_yield: l.recent_yield,
            coherence: l.coherence,
            under_bar: l.under_bar,
            labels: l.labels,
            far_distance_m: l.far_m,
            max_tiles: l.max_tiles,
            frames_seen: l.frames_seen,
            updates: l.updates,
            converged_streak: l.converged_streak,
            window: l.window.iter().cloned().collect(),
        }
    }
}

impl CameraDoc {
    /// The learner of a validated camera (weights checked by [`validate`]).
    fn learner(&self) -> CameraLearner {
        CameraLearner {
            camera_id: self.camera_id.clone(),
            policy: self.policy,
            theta: self.theta,
            phase: self.phase,
            weights: weights_from_map(&self.weights).unwrap_or_else(|_| vec![0.0; N_FEATURES]),
            bar_per_ms: self.bar_per_ms,
            cost_ms: self.cost_ms,
            ms_per_mpx: self.ms_per_mpx,
            recent_yield: self.recent_yield,
            coherence: self.coherence,
            under_bar: self.under_bar,
            labels: self.labels,
            far_m: self.far_distance_m,
            max_tiles: self.max_tiles,
            frames_seen: self.frames_seen,
            updates: self.updates,
            converged_streak: self.converged_streak,
            window: VecDeque::from(self.window.clone()),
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
    cameras.sort_by(|a, b| (&a.camera_id, a.policy.as_str()).cmp(&(&b.camera_id, b.policy.as_str())));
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
        Some(v) if v.as_u64() == Some(VERSION) || v.as_u64() == Some(VERSION_YIELD_ONLY) => {}
        Some(v) if v.as_u64() == Some(1) => {
            return Err(field(
                origin,
                "version",
                format!(
                    "1 is a document of the activation-ratio learner (θ and gates on the scene scores), which this farsight \
                     no longer has: none of it carries over to the yield gate (version {VERSION}). Export the camera again \
                     from a farsight of this version, or let it learn anew from init"
                ),
            ))
        }
        Some(v) => {
            return Err(field(
                origin,
                "version",
                format!("{v} is not supported (this farsight reads versions {VERSION_YIELD_ONLY} and {VERSION})"),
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

fn in_range(origin: &str, name: String, v: f64, max: f64, what: &str) -> Result<(), TransferError> {
    if v.is_finite() && (0.0..=max).contains(&v) {
        Ok(())
    } else {
        Err(field(origin, name, format!("{v} is not {what} within 0..={max}")))
    }
}

/// Range checks of every camera; the first failure names its field.
pub fn validate(origin: &str, doc: &LearnerDocument, limits: &Limits) -> Result<(), TransferError> {
    let mut seen = HashSet::new();
    for (i, c) in doc.cameras.iter().enumerate() {
        let at = |name: &str| format!("cameras[{i}].{name}");
        check_camera_id(origin, &at("camera_id"), &c.camera_id, limits)?;
        if !seen.insert((c.camera_id.as_str(), c.policy)) {
            return Err(field(
                origin,
                at("camera_id"),
                format!(
                    "camera {:?} appears more than once in the document under policy {}",
                    c.camera_id, c.policy
                ),
            ));
        }
        in_unit(origin, at("theta"), c.theta)?;
        weights_from_map(&c.weights).map_err(|(k, d)| field(origin, at(&format!("weights.{k}")), d))?;
        in_range(origin, at("bar_per_ms"), c.bar_per_ms, 1000.0, "detections per ms")?;
        in_range(origin, at("cost_ms"), c.cost_ms, MAX_COST_MS, "a time in ms")?;
        in_range(origin, at("ms_per_mpx"), c.ms_per_mpx, MAX_COST_MS, "a time in ms per megapixel")?;
        in_unit(origin, at("recent_yield"), c.recent_yield)?;
        in_unit(origin, at("coherence"), c.coherence)?;
        if !(c.far_distance_m.is_finite() && c.far_distance_m >= 0.0 && c.far_distance_m <= MAX_FAR_M) {
            return Err(field(
                origin,
                at("far_distance_m"),
                format!("{} is outside [0, {MAX_FAR_M}] metres", c.far_distance_m),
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
        for (name, v, what) in [
            ("updates", c.updates, "at most one update per frame"),
            ("under_bar", c.under_bar, "at most every frame"),
            ("labels", c.labels, "at most one label per frame"),
        ] {
            if v > c.frames_seen {
                return Err(field(
                    origin,
                    at(name),
                    format!("{v} is more than frames_seen ({}): {what}", c.frames_seen),
                ));
            }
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
            for (name, v) in [("score", o.score), ("far_share", o.far_share), ("stability", o.stability)] {
                in_unit(origin, at(name), v)?;
            }
            in_range(origin, at("expected_yield"), o.expected_yield, MAX_YIELD, "a yield")?;
            in_range(origin, at("value_per_ms"), o.value_per_ms, MAX_YIELD, "a yield per ms")?;
            in_range(origin, at("crop_mpx"), o.crop_mpx, 1e4, "megapixels")?;
            in_range(origin, at("far_ms"), o.far_ms, MAX_COST_MS, "a time in ms")?;
            in_range(origin, at("far_yield"), o.far_yield, MAX_YIELD, "a yield")?;
            if o.frame > c.frames_seen {
                return Err(field(
                    origin,
                    at("frame"),
                    format!("{} is after frames_seen ({})", o.frame, c.frames_seen),
                ));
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
/// destination in errors; `cfg` is the importing side's learner configuration (the bar of an
/// imported camera follows its phase there).
pub fn plan_import(
    origin: &str,
    doc: &LearnerDocument,
    opts: &ImportOptions,
    limits: &Limits,
    existing: &HashSet<(String, Policy)>,
    target: &str,
    cfg: &LearnerConfig,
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
        let mut l = c.learner();
        if let Some(name) = &opts.rename {
            l.camera_id = name.clone();
        }
        if existing.contains(&(l.camera_id.clone(), l.policy)) && !opts.replace {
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
            if p == Phase::Optimize && l.phase != Phase::Optimize && l.bar_per_ms <= 0.0 {
                l.bar_per_ms = l.bar_of_yield(cfg.learn_skip_below);
            }
            l.phase = p;
        }
        l.hold_bar(cfg);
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
    // A seed is of one gate: the paper gate's θ and the yield gate's bar do not mix.
    let policy = picked[0].1.policy;
    if let Some((o, c)) = picked.iter().find(|(_, c)| c.policy != policy) {
        return Err(field(
            o,
            format!("camera {:?}: policy", c.camera_id),
            format!(
                "{} while camera {:?} is {policy}: merge cameras of one gate policy (give --camera, or split the documents)",
                c.policy, picked[0].1.camera_id
            ),
        ));
    }
    let med = |f: &dyn Fn(&CameraDoc) -> f64| median(&mut picked.iter().map(|(_, c)| f(c)).collect::<Vec<_>>());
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
    let weights: BTreeMap<String, f64> = FEATURES
        .iter()
        .map(|f| (f.to_string(), med(&|c: &CameraDoc| c.weights.get(*f).copied().unwrap_or(0.0))))
        .collect();
    let seed = CameraDoc {
        camera_id: name.to_string(),
        policy,
        theta: med(&|c| c.theta),
        phase: Phase::Init,
        weights,
        bar_per_ms: med(&|c| c.bar_per_ms),
        cost_ms: med(&|c| c.cost_ms),
        ms_per_mpx: med(&|c| c.ms_per_mpx),
        recent_yield: 0.0,
        coherence: med(&|c| c.coherence),
        under_bar: 0,
        labels: 0,
        far_distance_m: med(&|c| f64::from(c.far_distance_m)) as f32,
        max_tiles: (med(&|c| c.max_tiles as f64).floor() as usize).max(1),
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

    fn camera(id: &str, score_weight: f64, tiles: usize) -> CameraLearner {
        let mut l = CameraLearner::new(id, &LearnerConfig::default(), tiles);
        l.weights[0] = -1.25;
        l.weights[1] = score_weight;
        l.bar_per_ms = 0.001_234_567_890_123;
        l.cost_ms = 131.5;
        l.ms_per_mpx = 512.25;
        l.recent_yield = 0.3;
        l.coherence = 0.8;
        l.far_m = 33.5;
        l.phase = Phase::Optimize;
        l.frames_seen = 500;
        l.updates = 20;
        l.under_bar = 120;
        l.labels = 400;
        l.converged_streak = 3;
        l.window.push_back(Observation {
            frame: 500,
            score: 0.1 + score_weight.abs() / 30.0,
            far_share: 0.25,
            stability: 0.5,
            expected_yield: 0.4,
            sr_on: true,
            value_per_ms: 0.003,
            crop_mpx: 0.25,
            under_bar: false,
            explored: false,
            far_ms: 123.456,
            far_yield: 2.0,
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
        let l = back.cameras[1].learner();
        assert_eq!(l, cams[0]);
    }

    fn err(text: &str) -> String {
        parse("doc.json", text, &LIMITS).unwrap_err().to_string()
    }

    #[test]
    fn bad_documents_name_the_field() {
        let good = export(&[camera("front", 0.5, 4)], "").to_json();
        assert!(err("{\"version\": 3,").contains("doc.json: not a JSON document"), "{}", err("{"));
        assert!(err("[]").contains("(document): not a JSON object"));
        assert!(err("{\"cameras\": []}").contains("version: missing"));
        assert!(err(&good.replace("\"version\": 3", "\"version\": 4")).contains("version: 4 is not supported"));
        let e = err(&good.replace("\"version\": 3", "\"version\": 1"));
        assert!(e.contains("version: 1 is a document of the activation-ratio learner"), "{e}");
        assert!(err(&good.replace("\"version\": 3", "\"version\": \"3\"")).contains("version: \"3\" is not supported"));
        // Version 2 (before the paper gate): its cameras are of the yield gate.
        let v2 = good
            .replace("\"version\": 3", "\"version\": 2")
            .replace("\"policy\": \"yield\",\n", "")
            .replace("\"theta\": 0.0,\n", "");
        assert!(!v2.contains("policy") && !v2.contains("theta"), "{v2}");
        assert_eq!(parse("v2", &v2, &LIMITS).unwrap().cameras[0].policy, Policy::Yield);
        let e = err(&good.replace("\"policy\": \"yield\"", "\"policy\": \"oracle\""));
        assert!(
            e.contains("cameras[0].policy: unknown variant `oracle`, expected `yield` or `paper`"),
            "{e}"
        );
        let e = err(&good.replace("\"theta\": 0.0", "\"theta\": 1.5"));
        assert!(e.contains("cameras[0].theta: 1.5 is outside 0..=1"), "{e}");
        // JSON has no NaN or infinity: such a weight is no JSON document at all.
        let e = err(&good.replace("\"score\": 0.5", "\"score\": NaN"));
        assert!(e.contains("doc.json: not a JSON document"), "{e}");
        let e = err(&good.replace("\"score\": 0.5", "\"score\": 1e400"));
        assert!(e.contains("doc.json: not a JSON document: number out of range"), "{e}");
        let e = err(&good.replace("\"score\": 0.5", "\"score\": 51.0"));
        assert!(e.contains("cameras[0].weights.score: 51 is not a weight within ±50"), "{e}");
        let e = err(&good.replace("\"score\": 0.5", "\"colour\": 0.5"));
        assert!(e.contains("cameras[0].weights.colour: unknown feature"), "{e}");
        let e = err(&good.replace("\"score\": 0.5", "\"score\": null"));
        assert!(e.contains("cameras[0].weights.score"), "{e}");
        let e = err(&good.replace("\"coherence\": 0.8", "\"coherence\": 1.5"));
        assert!(e.contains("cameras[0].coherence: 1.5 is outside 0..=1"), "{e}");
        let e = err(&good.replace("\"cost_ms\": 131.5", "\"cost_ms\": -3"));
        assert!(e.contains("cameras[0].cost_ms: -3 is not a time in ms"), "{e}");
        let e = err(&good.replace("\"phase\": \"optimize\"", "\"phase\": \"sleep\""));
        assert!(e.contains("cameras[0].phase: unknown variant `sleep`"), "{e}");
        let e = err(&good.replace("\"max_tiles\": 4", "\"max_tiles\": 9"));
        assert!(e.contains("cameras[0].max_tiles: 9 is outside 1..=6"), "{e}");
        let e = err(&good.replace("\"max_tiles\": 4", "\"max_tiles\": -1"));
        assert!(e.contains("cameras[0].max_tiles: invalid value"), "{e}");
        let e = err(&good.replace("\"far_ms\": 123.456", "\"far_ms\": -1"));
        assert!(e.contains("cameras[0].window[0].far_ms: -1 is not a time"), "{e}");
        let e = err(&good.replace("\"expected_yield\": 0.4", "\"expected_yield\": -2"));
        assert!(e.contains("cameras[0].window[0].expected_yield: -2 is not a yield"), "{e}");
        let e = err(&good.replace("\"updates\": 20", "\"updates\": 20, \"colour\": 3"));
        assert!(
            e.contains("cameras[0].colour: unknown field `colour`") || e.contains("cameras[0]: unknown field `colour`"),
            "{e}"
        );
        let e = err(&good.replace("\"updates\": 20,", ""));
        assert!(e.contains("missing field `updates`"), "{e}");
        let e = err(&good.replace("\"updates\": 20", "\"updates\": 501"));
        assert!(e.contains("cameras[0].updates: 501 is more than frames_seen"), "{e}");
        let e = err(&good.replace("\"labels\": 400", "\"labels\": 501"));
        assert!(e.contains("cameras[0].labels: 501 is more than frames_seen"), "{e}");
        let e = err(&good.replace("\"camera_id\": \"front\"", "\"camera_id\": \"\""));
        assert!(e.contains("cameras[0].camera_id: empty"), "{e}");
        let two = export(&[camera("front", 0.5, 4), camera("front", 0.6, 4)], "").to_json();
        assert!(err(&two).contains("cameras[1].camera_id: camera \"front\" appears more than once"));
        // One camera under both policies is two states, not a repeat.
        let mut paper = camera("front", 0.6, 4);
        paper.policy = Policy::Paper;
        paper.theta = 0.42;
        let both = export(&[camera("front", 0.5, 4), paper], "");
        assert_eq!(parse("both", &both.to_json(), &LIMITS).unwrap(), both);
        // A feature this document leaves out weighs 0 (a model from before it was added).
        let fewer = good.replace("\"recent_yield\": 0.0,\n", "");
        assert_ne!(fewer, good);
        let doc = parse("d", &fewer, &LIMITS).unwrap();
        assert_eq!(doc.cameras[0].learner().weights[N_FEATURES - 1], 0.0);
    }

    #[test]
    fn import_plan_renames_sets_phase_and_refuses_existing() {
        let cfg = LearnerConfig::default();
        let doc = export(&[camera("front", 0.5, 4)], "car-7");
        let existing: HashSet<(String, Policy)> = [("seed".to_string(), Policy::Yield)].into();
        let opts = ImportOptions {
            rename: Some("new".into()),
            phase: Some(Phase::Learn),
            replace: false,
        };
        let (s, h) = plan_import("f.json", &doc, &opts, &LIMITS, &existing, "x.db", &cfg).unwrap();
        assert_eq!(
            (s[0].camera_id.as_str(), s[0].phase, s[0].converged_streak),
            ("new", Phase::Learn, 0)
        );
        assert_eq!(s[0].weights[1], 0.5);
        // In learn the bar is that of learn_skip_below at the camera's cost and yield.
        assert!((s[0].threshold() - cfg.learn_skip_below).abs() < 1e-12, "{}", s[0].threshold());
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
        let e = plan_import("f.json", &doc, &opts, &LIMITS, &existing, "x.db", &cfg)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cameras[0].camera_id: camera \"seed\" already has learned state in x.db"),
            "{e}"
        );
        let opts = ImportOptions { replace: true, ..opts };
        assert!(plan_import("f.json", &doc, &opts, &LIMITS, &existing, "x.db", &cfg).is_ok());
        let two = export(&[camera("a", 0.5, 4), camera("b", 0.5, 4)], "");
        let opts = ImportOptions {
            rename: Some("c".into()),
            ..Default::default()
        };
        let e = plan_import("f.json", &two, &opts, &LIMITS, &existing, "x.db", &cfg)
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
        // score weight: 0.2 0.4 0.5 0.9 → (0.4 + 0.5) / 2; tiles: 2 4 5 6 → 4.5 → 4.
        assert!((c.weights["score"] - 0.45).abs() < 1e-12);
        assert_eq!(c.weights["bias"], -1.25);
        assert_eq!((c.max_tiles, c.phase, c.frames_seen, c.window.len()), (4, Phase::Init, 0, 0));
        assert!(
            m.origin
                .contains("median of 4 cameras (a.json: front, rear; b.json: front, front-2)"),
            "{}",
            m.origin
        );
        let only_front = merge(&docs, Some("front"), "seed").unwrap();
        assert!((only_front.cameras[0].weights["score"] - 0.3).abs() < 1e-12);
        assert!(merge(&docs, Some("side"), "seed")
            .unwrap_err()
            .to_string()
            .contains("no camera \"side\""));
        // A merged seed is itself a valid document.
        assert!(parse("m", &m.to_json(), &LIMITS).is_ok());
        // Cameras of different gate policies do not merge; the error names the camera and policy.
        let mut paper = camera("side", 0.5, 4);
        paper.policy = Policy::Paper;
        paper.theta = 0.5;
        let mixed = vec![
            ("a.json".to_string(), export(&[camera("front", 0.2, 2)], "")),
            ("p.json".to_string(), export(&[paper.clone()], "")),
        ];
        let e = merge(&mixed, None, "seed").unwrap_err().to_string();
        assert!(
            e.contains("p.json: camera \"side\": policy: paper while camera \"front\" is yield"),
            "{e}"
        );
        // Paper cameras merge into a paper seed with the median θ.
        let mut p2 = paper.clone();
        p2.theta = 0.3;
        let papers = vec![("p.json".to_string(), export(&[paper, p2], ""))];
        let m = merge(&papers, None, "seed").unwrap();
        assert_eq!(m.cameras[0].policy, Policy::Paper);
        assert!((m.cameras[0].theta - 0.4).abs() < 1e-12);
    }

    #[test]
    fn an_import_puts_each_state_under_its_own_policy() {
        let cfg = LearnerConfig::default();
        let mut paper = camera("front", 0.5, 4);
        paper.policy = Policy::Paper;
        paper.theta = 0.45;
        let doc = export(&[paper], "");
        // The camera has yield state here: the paper state goes beside it, no replace needed.
        let existing: HashSet<(String, Policy)> = [("front".to_string(), Policy::Yield)].into();
        let (s, _) = plan_import("f.json", &doc, &ImportOptions::default(), &LIMITS, &existing, "x.db", &cfg).unwrap();
        assert_eq!((s[0].policy, s[0].theta), (Policy::Paper, 0.45));
        assert_eq!(s[0].bar_per_ms, 0.0, "the paper gate has no yield bar");
        // Its paper state exists: refused without replace.
        let existing: HashSet<(String, Policy)> = [("front".to_string(), Policy::Paper)].into();
        let e = plan_import("f.json", &doc, &ImportOptions::default(), &LIMITS, &existing, "x.db", &cfg)
            .unwrap_err()
            .to_string();
        assert!(e.contains("already has learned state"), "{e}");
    }
}
