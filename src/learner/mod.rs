//! The per-camera learner behind the adaptive decision, in three phases:
//!
//! * **init** — the first `init_frames` frames use conservative thresholds (`1−Sκ ≥ 0.3`,
//!   `1−Sρ ≥ 0.3`, `Sv ≥ 0.2`, far distance 40 m, θ = 0.30) while the window fills.
//! * **learn** — every `update_every` frames the thresholds move towards percentile targets over the
//!   sliding window: θ towards the quantile of the eligible frames' scores that would switch SR on
//!   for half of all frames; each gate towards the 10th percentile of its component (clamped).
//!   The step is `clamp(step_max·var(S)/variance_ref, step_min, step_max)` — it shrinks as the
//!   window's variance falls. After `learn_min_frames` frames and `converge_updates` consecutive
//!   updates moving θ by less than `converge_eps`, the learner enters optimize.
//! * **optimize** — every `optimize_every` frames θ moves by `optimize_gain·(activation − 50 %)`
//!   (at most `optimize_step`): integral control that holds the activation ratio in the band
//!   without chasing single-frame noise; latency is cut through the tile budget, which shrinks
//!   while SR frames exceed `latency_budget_ms` and grows back when they are well under half of it.
//!
//! All state lives in [`CameraLearner`] (plain data, serde), persisted by [`store`].

pub mod store;
pub mod transfer;

use std::collections::{HashMap, VecDeque};
use std::sync::Mutex;

use serde::{Deserialize, Serialize};

use crate::frame::Frame;
use crate::pipeline::{Depth, FrameResult, Pipeline, PipelineError};
use crate::stages::decision::{Decision, DecisionParams};

/// The `[learner]` section.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// SQLite file; "" = `${XDG_STATE_HOME:-~/.local/state}/farsight/learner.db`.
    pub db: String,
    /// init: conservative starting values.
    pub init_threshold: f64,
    pub init_curvature_threshold: f64,
    pub init_density_threshold: f64,
    pub init_visibility_threshold: f64,
    pub init_far_m: f32,
    /// Least share of known depth in the road-user band beyond the far distance for SR.
    pub min_far_share: f64,
    /// Frames spent in init.
    pub init_frames: u64,
    /// Sliding window of recent frames.
    pub window: usize,
    /// learn: frames between updates.
    pub update_every: u64,
    /// learn: frames before optimize may start.
    pub learn_min_frames: u64,
    /// learn: an update moving θ by less than this counts as converged.
    pub converge_eps: f64,
    /// learn: consecutive converged updates that start optimize.
    pub converge_updates: u32,
    /// learn: step bounds and the variance at which the step is largest.
    pub step_max: f64,
    pub step_min: f64,
    pub variance_ref: f64,
    /// Gates are clamped to this range while learning.
    pub gate_min: f64,
    pub gate_max: f64,
    /// optimize: frames between adjustments, the activation band and θ's step.
    pub optimize_every: u64,
    pub target_low: f64,
    pub target_high: f64,
    /// optimize: θ moves by `optimize_gain·(activation − band middle)`, at most `optimize_step`.
    pub optimize_gain: f64,
    pub optimize_step: f64,
    /// optimize: SR-path time (tiling + SR + far detector) budget per SR frame, milliseconds.
    pub latency_budget_ms: f64,
    /// optimize: the tile budget stays within `min_tiles..=tiling.max_tiles`.
    pub min_tiles: usize,
    /// Decisions remembered for the stability score `Sh`.
    pub stability_window: usize,
    /// Persist at most every this many frames per camera…
    pub persist_every_frames: u64,
    /// …or this many seconds, and at shutdown.
    pub persist_every_s: f64,
    /// Cameras tracked at once (beyond: new cameras share the `other` learner).
    pub max_cameras: usize,
    /// Update history rows kept per camera (newest first; 0 = no limit). See docs/CONFIG.md
    /// for the disk this takes.
    pub history_max_rows: u64,
    /// History rows older than this many days are deleted (0 = no age limit).
    pub history_max_age_days: f64,
}

impl LearnerConfig {
    /// The database path: `learner.db`, else the default state path ([`store::default_path`]).
    pub fn db_path(&self) -> std::path::PathBuf {
        if self.db.is_empty() {
            store::default_path()
        } else {
            std::path::PathBuf::from(&self.db)
        }
    }

    /// Checks that need nothing else; the message names the key.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.history_max_age_days.is_finite() && self.history_max_age_days >= 0.0) {
            return Err(format!(
                "learner.history_max_age_days must be a number of days ≥ 0 (0 = no age limit), got {}",
                self.history_max_age_days
            ));
        }
        Ok(())
    }

    /// The decision parameters of a camera's first frame (init phase, `max_tiles` tiles).
    pub fn initial_params(&self, max_tiles: usize) -> DecisionParams {
        CameraLearner::new("", self, max_tiles).params(self)
    }
}

/// The default of `learner.history_max_rows`: at one update row per 20 frames (optimize, the
/// steady phase) and 10 frames/s, 555 hours of driving per camera (about 2.3 months of 8-hour
/// days) in about 240 MB of SQLite per camera (242 bytes a row, indexes included, measured; see
/// docs/CONFIG.md).
pub const HISTORY_MAX_ROWS: u64 = 1_000_000;

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            db: String::new(),
            init_threshold: 0.30,
            init_curvature_threshold: 0.3,
            init_density_threshold: 0.3,
            init_visibility_threshold: 0.2,
            init_far_m: 40.0,
            min_far_share: 0.05,
            init_frames: 30,
            window: 60,
            update_every: 10,
            learn_min_frames: 120,
            converge_eps: 0.01,
            converge_updates: 3,
            step_max: 0.5,
            step_min: 0.05,
            variance_ref: 0.005,
            gate_min: 0.05,
            gate_max: 0.4,
            optimize_every: 20,
            target_low: 0.40,
            target_high: 0.60,
            optimize_gain: 0.05,
            optimize_step: 0.01,
            latency_budget_ms: 400.0,
            min_tiles: 2,
            stability_window: 10,
            persist_every_frames: 20,
            persist_every_s: 5.0,
            max_cameras: 64,
            history_max_rows: HISTORY_MAX_ROWS,
            history_max_age_days: 90.0,
        }
    }
}

/// Learner phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    Init,
    Learn,
    Optimize,
}

impl Phase {
    pub fn as_str(&self) -> &'static str {
        match self {
            Phase::Init => "init",
            Phase::Learn => "learn",
            Phase::Optimize => "optimize",
        }
    }
    pub fn index(&self) -> i64 {
        match self {
            Phase::Init => 0,
            Phase::Learn => 1,
            Phase::Optimize => 2,
        }
    }
    pub fn parse(s: &str) -> Option<Phase> {
        match s {
            "init" => Some(Phase::Init),
            "learn" => Some(Phase::Learn),
            "optimize" => Some(Phase::Optimize),
            _ => None,
        }
    }
}

/// What one frame tells the learner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Observation {
    pub score: f64,
    /// `1 − Sκ`, `1 − Sρ`, `Sv`.
    pub straightness: f64,
    pub openness: f64,
    pub visibility: f64,
    pub far_share: f64,
    pub sr_on: bool,
    /// Tiling + SR + far detector, milliseconds (0 when SR was off).
    pub sr_path_ms: f64,
}

impl Observation {
    pub fn from_decision(d: &Decision, sr_path_ms: f64) -> Self {
        Self {
            score: d.score,
            straightness: 1.0 - d.curvature,
            openness: 1.0 - d.density,
            visibility: d.visibility,
            far_share: d.far_share,
            sr_on: d.sr_on,
            sr_path_ms,
        }
    }
}

/// One camera's learner state (everything that is persisted).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraLearner {
    pub camera_id: String,
    pub phase: Phase,
    pub threshold: f64,
    pub curvature_threshold: f64,
    pub density_threshold: f64,
    pub visibility_threshold: f64,
    pub far_m: f32,
    pub max_tiles: usize,
    pub frames_seen: u64,
    pub updates: u64,
    pub converged_streak: u32,
    pub window: VecDeque<Observation>,
}

/// A change of parameters, for the append-only history.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UpdateRecord {
    pub camera_id: String,
    pub phase: Phase,
    pub threshold: f64,
    pub curvature_threshold: f64,
    pub density_threshold: f64,
    pub visibility_threshold: f64,
    pub far_m: f32,
    pub max_tiles: usize,
    pub frames_seen: u64,
    pub activation_ratio: f64,
    pub reason: String,
}

fn quantile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (s.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    s[lo] + (s[hi] - s[lo]) * (pos - lo as f64)
}

fn variance(v: &[f64]) -> f64 {
    if v.len() < 2 {
        return 0.0;
    }
    let m = v.iter().sum::<f64>() / v.len() as f64;
    v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64
}

impl CameraLearner {
    pub fn new(camera_id: &str, cfg: &LearnerConfig, max_tiles: usize) -> Self {
        Self {
            camera_id: camera_id.to_string(),
            phase: Phase::Init,
            threshold: cfg.init_threshold,
            curvature_threshold: cfg.init_curvature_threshold,
            density_threshold: cfg.init_density_threshold,
            visibility_threshold: cfg.init_visibility_threshold,
            far_m: cfg.init_far_m,
            max_tiles,
            frames_seen: 0,
            updates: 0,
            converged_streak: 0,
            window: VecDeque::new(),
        }
    }

    /// The parameters the next decision uses.
    pub fn params(&self, cfg: &LearnerConfig) -> DecisionParams {
        DecisionParams {
            threshold: self.threshold,
            curvature_threshold: self.curvature_threshold,
            density_threshold: self.density_threshold,
            visibility_threshold: self.visibility_threshold,
            far_m: self.far_m,
            max_tiles: self.max_tiles,
            min_far_share: cfg.min_far_share,
            phase: self.phase.as_str().to_string(),
        }
    }

    /// Share of the window's frames with SR on.
    pub fn activation_ratio(&self) -> f64 {
        if self.window.is_empty() {
            return 0.0;
        }
        self.window.iter().filter(|o| o.sr_on).count() as f64 / self.window.len() as f64
    }

    /// The last `n` decisions (oldest first), for `Sh`.
    pub fn recent_decisions(&self, n: usize) -> Vec<bool> {
        let skip = self.window.len().saturating_sub(n);
        self.window.iter().skip(skip).map(|o| o.sr_on).collect()
    }

    fn record(&self, reason: String) -> UpdateRecord {
        UpdateRecord {
            camera_id: self.camera_id.clone(),
            phase: self.phase,
            threshold: self.threshold,
            curvature_threshold: self.curvature_threshold,
            density_threshold: self.density_threshold,
            visibility_threshold: self.visibility_threshold,
            far_m: self.far_m,
            max_tiles: self.max_tiles,
            frames_seen: self.frames_seen,
            activation_ratio: self.activation_ratio(),
            reason,
        }
    }

    /// Takes one frame into account; returns a history record when parameters or phase changed.
    pub fn observe(&mut self, obs: Observation, cfg: &LearnerConfig, tiles_cap: usize) -> Option<UpdateRecord> {
        self.frames_seen += 1;
        self.window.push_back(obs);
        while self.window.len() > cfg.window.max(2) {
            self.window.pop_front();
        }
        match self.phase {
            Phase::Init => {
                if self.frames_seen >= cfg.init_frames {
                    self.phase = Phase::Learn;
                    return Some(self.record(format!("init done after {} frames", self.frames_seen)));
                }
                None
            }
            Phase::Learn => {
                if !self.frames_seen.is_multiple_of(cfg.update_every.max(1)) {
                    return None;
                }
                let moved = self.learn_update(cfg, 0.5 * (cfg.target_low + cfg.target_high), None);
                self.updates += 1;
                self.converged_streak = if moved < cfg.converge_eps { self.converged_streak + 1 } else { 0 };
                if self.frames_seen >= cfg.init_frames + cfg.learn_min_frames && self.converged_streak >= cfg.converge_updates {
                    self.phase = Phase::Optimize;
                    return Some(self.record(format!(
                        "converged: {} updates moved θ by < {}",
                        self.converged_streak, cfg.converge_eps
                    )));
                }
                Some(self.record(format!("learn: θ moved {moved:.4}")))
            }
            Phase::Optimize => {
                if !self.frames_seen.is_multiple_of(cfg.optimize_every.max(1)) {
                    return None;
                }
                let reason = self.optimize_update(cfg, tiles_cap);
                self.updates += 1;
                Some(self.record(reason))
            }
        }
    }

    /// One percentile/variance-aware step towards `target_on` activation; returns |Δθ|. `step`
    /// overrides the variance-aware step.
    fn learn_update(&mut self, cfg: &LearnerConfig, target_on: f64, step: Option<f64>) -> f64 {
        let w: Vec<&Observation> = self.window.iter().collect();
        let scores: Vec<f64> = w.iter().map(|o| o.score).collect();
        let var = variance(&scores);
        let step = step.unwrap_or_else(|| (cfg.step_max * var / cfg.variance_ref.max(1e-9)).clamp(cfg.step_min, cfg.step_max));
        let toward = |cur: f64, target: f64| cur + step * (target - cur);
        // Gates towards the 10th percentile of their component, clamped.
        let p10 =
            |f: fn(&Observation) -> f64| quantile(&w.iter().map(|o| f(o)).collect::<Vec<_>>(), 0.10).clamp(cfg.gate_min, cfg.gate_max);
        self.curvature_threshold = toward(self.curvature_threshold, p10(|o| o.straightness));
        self.density_threshold = toward(self.density_threshold, p10(|o| o.openness));
        self.visibility_threshold = toward(self.visibility_threshold, p10(|o| o.visibility));
        // θ towards the score quantile that would switch SR on for half of all frames.
        let eligible: Vec<f64> = w
            .iter()
            .filter(|o| {
                o.far_share >= cfg.min_far_share
                    && o.straightness >= self.curvature_threshold
                    && o.openness >= self.density_threshold
                    && o.visibility >= self.visibility_threshold
            })
            .map(|o| o.score)
            .collect();
        let before = self.threshold;
        if !eligible.is_empty() {
            let share = eligible.len() as f64 / w.len() as f64;
            let q = (1.0 - target_on / share).max(0.0);
            let target = if q <= 0.0 {
                quantile(&eligible, 0.0) - 1e-3
            } else {
                quantile(&eligible, q)
            };
            self.threshold = toward(self.threshold, target).clamp(0.0, 1.0);
        }
        (self.threshold - before).abs()
    }

    fn optimize_update(&mut self, cfg: &LearnerConfig, tiles_cap: usize) -> String {
        let ratio = self.activation_ratio();
        let mid = 0.5 * (cfg.target_low + cfg.target_high);
        let sr: Vec<f64> = self.window.iter().filter(|o| o.sr_on).map(|o| o.sr_path_ms).collect();
        let mean_sr = if sr.is_empty() {
            0.0
        } else {
            sr.iter().sum::<f64>() / sr.len() as f64
        };
        let mut why = Vec::new();
        // Integral control around the band's middle: learning already put θ at the right
        // quantile; small proportional moves remove the remaining offset without chasing noise.
        let delta = (cfg.optimize_gain * (ratio - mid)).clamp(-cfg.optimize_step, cfg.optimize_step);
        self.threshold = (self.threshold + delta).clamp(0.0, 1.0);
        why.push(format!(
            "activation {:.0} % (band {:.0}–{:.0} %): θ {delta:+.4}",
            ratio * 100.0,
            cfg.target_low * 100.0,
            cfg.target_high * 100.0
        ));
        if !sr.is_empty() && mean_sr > cfg.latency_budget_ms && self.max_tiles > cfg.min_tiles {
            self.max_tiles -= 1;
            why.push(format!(
                "SR path {mean_sr:.0} ms > {:.0} ms: tile budget {}",
                cfg.latency_budget_ms, self.max_tiles
            ));
        } else if !sr.is_empty() && mean_sr < 0.5 * cfg.latency_budget_ms && self.max_tiles < tiles_cap {
            self.max_tiles += 1;
            why.push(format!("SR path {mean_sr:.0} ms well under budget: tile budget {}", self.max_tiles));
        }
        why.join("; ")
    }
}

/// Every camera's learner, shared by the pipeline workers.
#[derive(Debug)]
pub struct Learners {
    cfg: LearnerConfig,
    tiles_cap: usize,
    inner: Mutex<LearnersInner>,
}

#[derive(Debug, Default)]
struct LearnersInner {
    cameras: HashMap<String, CameraLearner>,
    /// Cameras changed since the last flush, and history not yet written.
    dirty: HashMap<String, u64>,
    history: Vec<UpdateRecord>,
    frames_since_flush: u64,
}

impl Learners {
    pub fn new(cfg: &LearnerConfig, tiles_cap: usize, loaded: Vec<CameraLearner>) -> Self {
        let cameras = loaded.into_iter().map(|c| (c.camera_id.clone(), c)).collect();
        Self {
            cfg: cfg.clone(),
            tiles_cap,
            inner: Mutex::new(LearnersInner {
                cameras,
                ..Default::default()
            }),
        }
    }

    pub fn config(&self) -> &LearnerConfig {
        &self.cfg
    }

    /// The largest tile budget (`tiling.max_tiles`).
    pub fn tiles_cap(&self) -> usize {
        self.tiles_cap
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, LearnersInner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn key(&self, inner: &LearnersInner, camera: &str) -> String {
        if inner.cameras.contains_key(camera) || inner.cameras.len() < self.cfg.max_cameras.max(1) {
            camera.to_string()
        } else {
            "other".to_string()
        }
    }

    /// The decision parameters and recent decisions for a camera (creating its learner).
    pub fn params(&self, camera: &str) -> (DecisionParams, Vec<bool>) {
        let mut inner = self.lock();
        let key = self.key(&inner, camera);
        let l = inner
            .cameras
            .entry(key.clone())
            .or_insert_with(|| CameraLearner::new(&key, &self.cfg, self.tiles_cap));
        (l.params(&self.cfg), l.recent_decisions(self.cfg.stability_window))
    }

    /// Records a frame's outcome. Returns true when enough frames accumulated for a flush.
    pub fn observe(&self, camera: &str, obs: Observation) -> bool {
        let mut inner = self.lock();
        let key = self.key(&inner, camera);
        let cfg = &self.cfg;
        let cap = self.tiles_cap;
        let l = inner
            .cameras
            .entry(key.clone())
            .or_insert_with(|| CameraLearner::new(&key, cfg, cap));
        let rec = l.observe(obs, cfg, cap);
        if let Some(r) = rec {
            tracing::debug!(camera = %r.camera_id, phase = r.phase.as_str(), threshold = r.threshold, reason = %r.reason, "learner update");
            inner.history.push(r);
        }
        *inner.dirty.entry(key).or_insert(0) += 1;
        inner.frames_since_flush += 1;
        inner.frames_since_flush >= cfg.persist_every_frames.max(1)
    }

    /// One adaptive frame for `camera`: its current parameters and recent decisions, the
    /// pipeline, then the observation (the SR path's time is the far branch when SR was on).
    /// Returns the result and whether a flush is due. The sidecar and `farsight eval` both run
    /// adaptive frames through here, so one camera's sequence gives the same decisions in both.
    pub fn run_adaptive(&self, pipeline: &Pipeline, frame: &Frame, camera: &str) -> Result<(FrameResult, bool), PipelineError> {
        self.run_adaptive_given(pipeline, frame, camera, None)
    }

    /// [`Learners::run_adaptive`] with the frame's depth computed ahead when given (a pipelined
    /// stream's second step, [`Pipeline::run_given`]); the learner is asked only now, so frames
    /// of one camera still see each other's outcomes in order.
    pub fn run_adaptive_given(
        &self,
        pipeline: &Pipeline,
        frame: &Frame,
        camera: &str,
        depth: Option<Depth>,
    ) -> Result<(FrameResult, bool), PipelineError> {
        let (params, recent) = self.params(camera);
        let r = pipeline.run_adaptive_given(frame, &params, &recent, depth)?;
        let flush = match &r.decision {
            Some(d) => self.observe(camera, Observation::from_decision(d, if d.sr_on { r.timings.far } else { 0.0 })),
            None => false,
        };
        Ok((r, flush))
    }

    /// A copy of one camera's state.
    pub fn get(&self, camera: &str) -> Option<CameraLearner> {
        self.lock().cameras.get(camera).cloned()
    }

    /// All cameras.
    pub fn all(&self) -> Vec<CameraLearner> {
        self.lock().cameras.values().cloned().collect()
    }

    /// Puts a camera back into init.
    pub fn reset(&self, camera: &str) -> CameraLearner {
        let mut inner = self.lock();
        let fresh = CameraLearner::new(camera, &self.cfg, self.tiles_cap);
        inner.cameras.insert(camera.to_string(), fresh.clone());
        inner.history.push(fresh.record("reset".into()));
        inner.dirty.insert(camera.to_string(), 1);
        fresh
    }

    /// Puts imported cameras in (all or none): refused when one already has state and not
    /// `replace`, or when they would make more than `learner.max_cameras` cameras. Persisted
    /// with the next write, as any change.
    pub fn import(
        &self,
        origin: &str,
        doc: &transfer::LearnerDocument,
        opts: &transfer::ImportOptions,
        limits: &transfer::Limits,
    ) -> Result<Vec<CameraLearner>, transfer::TransferError> {
        let mut inner = self.lock();
        let existing: std::collections::HashSet<String> = inner.cameras.keys().cloned().collect();
        let (states, history) = transfer::plan_import(origin, doc, opts, limits, &existing, "this sidecar")?;
        let added = states.iter().filter(|s| !existing.contains(&s.camera_id)).count();
        let max = self.cfg.max_cameras.max(1);
        if existing.len() + added > max {
            return Err(transfer::TransferError::Field {
                origin: origin.into(),
                field: "cameras".into(),
                detail: format!(
                    "{added} new cameras would make {} here, learner.max_cameras is {max}",
                    existing.len() + added
                ),
            });
        }
        for s in &states {
            inner.cameras.insert(s.camera_id.clone(), s.clone());
            inner.dirty.insert(s.camera_id.clone(), 1);
        }
        inner.history.extend(history);
        Ok(states)
    }

    /// Takes what must be written: changed cameras' states and new history.
    pub fn take_pending(&self) -> (Vec<CameraLearner>, Vec<UpdateRecord>) {
        let mut inner = self.lock();
        let dirty: Vec<String> = inner.dirty.drain().map(|(k, _)| k).collect();
        let states = dirty.iter().filter_map(|k| inner.cameras.get(k).cloned()).collect();
        let history = std::mem::take(&mut inner.history);
        inner.frames_since_flush = 0;
        (states, history)
    }

    /// Puts back what a failed flush could not write (it is retried next time).
    pub fn restore_pending(&self, states: Vec<CameraLearner>, mut history: Vec<UpdateRecord>) {
        let mut inner = self.lock();
        for s in states {
            inner.dirty.entry(s.camera_id).or_insert(1);
        }
        history.append(&mut inner.history);
        inner.history = history;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(score: f64, on: bool) -> Observation {
        Observation {
            score,
            straightness: 0.7,
            openness: 0.7,
            visibility: 0.7,
            far_share: 0.3,
            sr_on: on,
            sr_path_ms: 100.0,
        }
    }

    #[test]
    fn phases_advance_with_frames_and_convergence() {
        let cfg = LearnerConfig {
            init_frames: 5,
            learn_min_frames: 20,
            update_every: 5,
            ..Default::default()
        };
        let mut l = CameraLearner::new("c", &cfg, 6);
        for i in 0..5 {
            l.observe(obs(0.5, i % 2 == 0), &cfg, 6);
        }
        assert_eq!(l.phase, Phase::Learn);
        for i in 0..200 {
            l.observe(obs(0.5 + 0.01 * f64::from(i % 7), i % 2 == 0), &cfg, 6);
        }
        assert_eq!(l.phase, Phase::Optimize, "{l:?}");
        assert!(l.updates > 0);
    }

    #[test]
    fn quantiles() {
        assert_eq!(quantile(&[1.0, 2.0, 3.0, 4.0, 5.0], 0.5), 3.0);
        assert_eq!(quantile(&[1.0, 2.0], 0.0), 1.0);
        assert!((variance(&[1.0, 2.0, 3.0]) - 1.0).abs() < 1e-12);
    }
}
