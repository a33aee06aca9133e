//! The per-camera learner behind the adaptive gate: it learns, from outcomes, where the far pass
//! pays for itself.
//!
//! On every frame where the far pass ran, the learner measures its **yield**: the far-branch
//! detections that survived fusion and are no near duplicates ([`FrameResult::far_yield`]). On a
//! stream whose consecutive frames look alike (a camera sequence, not a folder of unrelated
//! images: [`CameraLearner::coherence`]), each of them must also be **confirmed** by a detection
//! at its place in one of the next `confirm_frames` frames; one that a later far pass looked for
//! and did not find (a flicker) counts as nothing. The learner predicts, from what is known
//! before the far pass (the gate's features, `stages::decision::GateFeatures`), the expected
//! yield `E = exp(w·x)` with an online Poisson regression (features centred at 0.5, SGD on the
//! count's log-likelihood, fixed learning rate, clipped gradient, L2; weights as plain data), and
//! measures the far path's
//! cost per camera (running means of its milliseconds per far pass and per megapixel of magnified
//! crops, so a frame's cost is predicted from its crops). The gate runs the far pass where
//! `E / cost ≥ bar`, and the learner **explores**: of the
//! frames under the bar, every `explore_every`-th runs anyway, so the model keeps seeing what it
//! would skip (deterministic, from a counter kept with the state). Three phases:
//!
//! * **init** — the first `init_frames` frames run the far pass on every frame (with far
//!   crops); the model learns from each.
//! * **learn** — the gate decides, cautiously: it skips only frames whose expected yield is
//!   below `learn_skip_below`. Every `update_every` frames it checks the model's calibration over
//!   the window (mean expected against mean observed yield of the frames whose far pass ran);
//!   after `learn_min_frames` frames and `converge_updates` consecutive checks within
//!   `converge_eps`, optimize begins.
//! * **optimize** — cuts cost while holding yield. Every `optimize_every` frames it estimates,
//!   for every bar it could set, the share of the window's yield that bar would capture: each far
//!   pass of the window is weighted by the inverse of its chance to have run (explored frames are
//!   a 1-in-`explore_every` sample of the frames under the bar, so they stand for the skipped
//!   ones), and the frames whose value falls under the bar count as lost. It moves the bar to the
//!   highest one that still captures `capture_target`: up by at most `optimize_step` per
//!   adjustment, down at once. The bar never skips a frame expected to yield `max_skip_below` or
//!   more.
//!
//! The activation ratio is an outcome the learner reports, not a target. All state lives in
//! [`CameraLearner`] (plain data, serde), persisted by [`store`]; the labels still waiting for
//! their confirmation (at most `confirm_frames` frames) live beside it and are not persisted.

pub mod paper;
pub mod soak;
pub mod store;
pub mod transfer;

use std::collections::{HashMap, VecDeque};
use std::sync::Mutex;

use serde::{Deserialize, Serialize};

use crate::frame::{Detection, Frame};
use crate::pipeline::{Depth, FrameResult, Pipeline, PipelineError, StreamContext};
pub use crate::stages::decision::Policy;
use crate::stages::decision::{self, Decision, DecisionParams, N_FEATURES};

/// The `[learner]` section.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// SQLite file; "" = `${XDG_STATE_HOME:-~/.local/state}/farsight/learner.db`.
    pub db: String,
    /// The gate of mode `adaptive`: `yield` (the learned yield model) or `paper` (the paper's
    /// `S > θ`, [`paper`]). Mode `adaptive-paper` runs the paper gate whatever this says.
    pub policy: Policy,
    /// The paper gate's optimize phase holds the activation within this band (the paper's
    /// 40–60 %).
    pub paper_activation_min: f64,
    pub paper_activation_max: f64,
    /// Frames spent in init (far pass on every frame).
    pub init_frames: u64,
    /// Sliding window of recent frames (activation, yield, cost, optimize's capture estimate).
    pub window: usize,
    /// The model: SGD step, the gradient's bound (per frame, in yield) and the L2 penalty (not
    /// on the bias).
    pub learning_rate: f64,
    pub max_gradient: f64,
    pub l2: f64,
    /// Weight of the newest value in the running means of the far path's cost, of the
    /// recent-yield feature and of the coherence.
    pub ewma: f64,
    /// learn: skip a frame only when its expected yield is below this.
    pub learn_skip_below: f64,
    /// Of the frames under the bar, every this many runs the far pass anyway (0 = never).
    pub explore_every: u64,
    /// learn: frames between calibration checks.
    pub update_every: u64,
    /// learn: frames before optimize may start.
    pub learn_min_frames: u64,
    /// learn: a check whose |mean expected − mean observed yield| (over max(mean observed, 1)) is
    /// below this counts as converged.
    pub converge_eps: f64,
    /// learn: consecutive converged checks that start optimize.
    pub converge_updates: u32,
    /// optimize: frames between adjustments of the bar.
    pub optimize_every: u64,
    /// optimize: the share of the (estimated) yield the gate must capture.
    pub capture_target: f64,
    /// optimize: the bar rises by at most this share of itself per adjustment (1 = doubles).
    pub optimize_step: f64,
    /// optimize: the bar never skips a frame whose expected yield is at least this.
    pub max_skip_below: f64,
    /// A far detection counts when a detection of one of the next this many frames matches it
    /// (on streams whose frames follow each other; 0 = no confirmation).
    pub confirm_frames: u64,
    /// The share of a frame's detections found again in the next frame (running mean) from which
    /// a camera's frames count as a sequence and yields need confirmation.
    pub coherence_min: f64,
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
        let unit = [
            ("ewma", self.ewma),
            ("capture_target", self.capture_target),
            ("coherence_min", self.coherence_min),
            ("paper_activation_min", self.paper_activation_min),
            ("paper_activation_max", self.paper_activation_max),
        ];
        for (k, v) in unit {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(format!("learner.{k} must be within 0..=1, got {v}"));
            }
        }
        for (k, v) in [
            ("learning_rate", self.learning_rate),
            ("max_gradient", self.max_gradient),
            ("l2", self.l2),
            ("learn_skip_below", self.learn_skip_below),
            ("max_skip_below", self.max_skip_below),
            ("converge_eps", self.converge_eps),
            ("optimize_step", self.optimize_step),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("learner.{k} must be a number ≥ 0, got {v}"));
            }
        }
        if self.paper_activation_min > self.paper_activation_max {
            return Err(format!(
                "learner.paper_activation_min ({}) must not exceed learner.paper_activation_max ({})",
                self.paper_activation_min, self.paper_activation_max
            ));
        }
        if self.learn_skip_below > self.max_skip_below {
            return Err(format!(
                "learner.learn_skip_below ({}) must not exceed learner.max_skip_below ({})",
                self.learn_skip_below, self.max_skip_below
            ));
        }
        Ok(())
    }

    /// The gate policy of a mode: `adaptive-paper` is the paper's, `adaptive` the configured one.
    pub fn policy_of(&self, mode: crate::pipeline::Mode) -> Policy {
        if mode == crate::pipeline::Mode::AdaptivePaper {
            Policy::Paper
        } else {
            self.policy
        }
    }

    /// The decision parameters of a camera's first frame (init phase, `max_tiles` tiles).
    pub fn initial_params(&self, max_tiles: usize) -> DecisionParams {
        CameraLearner::new("", self, max_tiles).params(self)
    }
}

/// The default of `learner.history_max_rows`: at one update row per 20 frames (optimize, the
/// steady phase) and 10 frames/s, 555 hours of driving per camera (about 2.3 months of 8-hour
/// days) in about 280 MB of SQLite per camera (282 bytes a row, indexes included, measured; see
/// docs/CONFIG.md).
pub const HISTORY_MAX_ROWS: u64 = 1_000_000;

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            db: String::new(),
            policy: Policy::Yield,
            paper_activation_min: 0.4,
            paper_activation_max: 0.6,
            init_frames: 10,
            window: 200,
            learning_rate: 0.1,
            max_gradient: 3.0,
            l2: 0.001,
            ewma: 0.1,
            learn_skip_below: 0.1,
            explore_every: 5,
            update_every: 10,
            learn_min_frames: 40,
            converge_eps: 0.2,
            converge_updates: 2,
            optimize_every: 20,
            capture_target: 0.9,
            optimize_step: 1.0,
            max_skip_below: 1.0,
            confirm_frames: 2,
            coherence_min: 0.5,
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

/// What one frame tells the learner (an entry of its window).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Observation {
    /// The camera's frame number (`frames_seen` after it).
    pub frame: u64,
    /// The paper's `S` and the far-field share, for the record.
    pub score: f64,
    pub far_share: f64,
    /// `Sh`, the part of `S` that follows the camera's own recent decisions (the paper gate
    /// predicts `S` under another activation from it; 0.5 in windows written before it).
    #[serde(default = "half")]
    pub stability: f64,
    /// The model's expected yield before the frame.
    pub expected_yield: f64,
    /// The far pass ran.
    pub sr_on: bool,
    /// Expected yield per predicted millisecond of far path.
    pub value_per_ms: f64,
    /// The far crops' magnified pixels, millions.
    pub crop_mpx: f64,
    /// The frame was under the bar (skipped, or run only because it was explored).
    pub under_bar: bool,
    /// It ran only because it was explored.
    pub explored: bool,
    /// The far path's time, milliseconds (0 when it did not run).
    pub far_ms: f64,
    /// The far pass's yield (0 when it did not run): far detections that fusion kept and that are
    /// no near duplicates; on a sequence, once resolved, only the confirmed ones.
    pub far_yield: f64,
}

fn half() -> f64 {
    0.5
}

impl Observation {
    /// The observation of a decided frame, its far path's time and its yield (before confirmation).
    pub fn from_decision(frame: u64, d: &Decision, far_ms: f64, far_yield: usize) -> Self {
        Self {
            frame,
            score: d.score,
            far_share: d.far_share,
            stability: d.stability,
            expected_yield: d.expected_yield,
            sr_on: d.sr_on,
            value_per_ms: d.value_per_ms,
            crop_mpx: d.crop_mpx,
            under_bar: d.under_bar,
            explored: d.explore,
            far_ms: if d.sr_on { far_ms } else { 0.0 },
            far_yield: if d.sr_on { far_yield as f64 } else { 0.0 },
        }
    }
}

/// One camera's learner state (everything that is persisted).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraLearner {
    pub camera_id: String,
    /// The gate this state is of (a camera has one state per policy).
    #[serde(default)]
    pub policy: Policy,
    pub phase: Phase,
    /// The model's weights, in `stages::decision::FEATURES` order.
    pub weights: Vec<f64>,
    /// The bar: expected far detections per millisecond of far path (0 in init; in learn that of
    /// `learn_skip_below`; learned in optimize).
    pub bar_per_ms: f64,
    /// Running mean far-path time per far pass, milliseconds (0 = not measured yet).
    pub cost_ms: f64,
    /// Running mean far-path time per megapixel of magnified crops (0 = not measured yet).
    pub ms_per_mpx: f64,
    /// Running share of far passes that found something (a feature).
    pub recent_yield: f64,
    /// Running share of a frame's detections found again in the next frame.
    pub coherence: f64,
    /// Frames under the bar so far (which ones are explored follows from it).
    pub under_bar: u64,
    /// Labelled far passes the model learned from.
    pub labels: u64,
    /// Where the far field started on the last frame, metres.
    pub far_m: f32,
    pub max_tiles: usize,
    pub frames_seen: u64,
    pub updates: u64,
    pub converged_streak: u32,
    pub window: VecDeque<Observation>,
    /// The paper gate's threshold on `S` (0 for the yield gate).
    #[serde(default)]
    pub theta: f64,
}

/// A change of parameters, for the append-only history.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UpdateRecord {
    pub camera_id: String,
    pub policy: Policy,
    pub phase: Phase,
    /// The bar in expected far detections per frame (`bar_per_ms` times the far-path cost); the
    /// paper gate's θ on `S`.
    pub threshold: f64,
    pub bar_per_ms: f64,
    pub yield_per_ms: f64,
    pub cost_ms: f64,
    /// optimize's estimate of the captured yield share (`None`: no estimate).
    pub capture: Option<f64>,
    pub far_m: f32,
    pub max_tiles: usize,
    pub frames_seen: u64,
    pub activation_ratio: f64,
    pub reason: String,
}

/// The window's figures: activation, yield, cost, and the captured share of the yield.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct WindowStats {
    pub frames: usize,
    pub activation_ratio: f64,
    /// Far detections (yield) per millisecond of far path, over the window's far passes.
    pub yield_per_ms: f64,
    /// Mean far-path time of the window's far passes, milliseconds.
    pub far_ms: f64,
    /// Yield of the frames the gate ran, and of the explored ones.
    pub gate_yield: f64,
    pub explored_yield: f64,
    /// Frames under the bar, and those of them explored.
    pub under_bar: usize,
    pub explored: usize,
    /// The estimated share of the window's yield the current bar captures
    /// ([`CameraLearner::capture_at`]); `None` without a far pass in the window.
    pub capture: Option<f64>,
}

fn ewma(cur: f64, new: f64, a: f64) -> f64 {
    cur + a * (new - cur)
}

/// A running mean of times: the first sample sets it; later ones enter within a factor 3 of it,
/// so one stalled frame (another process took the CPU) moves it by at most `a`·2× instead of
/// pushing every frame under the bar.
fn robust_ewma(cur: f64, new: f64, a: f64) -> f64 {
    if cur <= 0.0 {
        new
    } else {
        ewma(cur, new.clamp(cur / 3.0, cur * 3.0), a)
    }
}

impl CameraLearner {
    /// A fresh learner of the configured policy (`learner.policy`).
    pub fn new(camera_id: &str, cfg: &LearnerConfig, max_tiles: usize) -> Self {
        Self::of_policy(camera_id, cfg.policy, max_tiles)
    }

    /// A fresh learner of `policy`, in init.
    pub fn of_policy(camera_id: &str, policy: Policy, max_tiles: usize) -> Self {
        Self {
            camera_id: camera_id.to_string(),
            policy,
            phase: Phase::Init,
            weights: vec![0.0; N_FEATURES],
            bar_per_ms: 0.0,
            cost_ms: 0.0,
            ms_per_mpx: 0.0,
            recent_yield: 0.0,
            coherence: 0.0,
            under_bar: 0,
            labels: 0,
            far_m: 0.0,
            max_tiles,
            frames_seen: 0,
            updates: 0,
            converged_streak: 0,
            window: VecDeque::new(),
            theta: 0.0,
        }
    }

    /// The bar in expected far detections per frame of a value-per-ms bar: `bar · cost`.
    fn yield_of_bar(&self, bar_per_ms: f64) -> f64 {
        bar_per_ms * self.cost_ms.max(1.0)
    }

    /// The value-per-ms bar of an expected yield `e` per frame.
    fn bar_of_yield(&self, e: f64) -> f64 {
        e / self.cost_ms.max(1.0)
    }

    /// The bar the next decision uses (0 in init: every frame runs).
    pub fn bar(&self) -> f64 {
        if self.phase == Phase::Init {
            0.0
        } else {
            self.bar_per_ms
        }
    }

    /// The bar in expected far detections per frame (what `threshold` reports; 0 in init); the
    /// paper gate's θ.
    pub fn threshold(&self) -> f64 {
        if self.phase == Phase::Init {
            0.0
        } else if self.policy == Policy::Paper {
            self.theta
        } else {
            self.yield_of_bar(self.bar_per_ms)
        }
    }

    /// Keeps the bar where the phase wants it as the cost and yield means move: in learn, the
    /// bar of `learn_skip_below`; in optimize, at most that of `max_skip_below`.
    fn hold_bar(&mut self, cfg: &LearnerConfig) {
        if self.policy == Policy::Paper {
            self.bar_per_ms = 0.0;
            return;
        }
        match self.phase {
            Phase::Init => self.bar_per_ms = 0.0,
            Phase::Learn => self.bar_per_ms = self.bar_of_yield(cfg.learn_skip_below),
            Phase::Optimize => self.bar_per_ms = self.bar_per_ms.min(self.bar_of_yield(cfg.max_skip_below)),
        }
    }

    /// The parameters the next decision uses.
    pub fn params(&self, cfg: &LearnerConfig) -> DecisionParams {
        let k = cfg.explore_every;
        // The paper gate explores while it learns θ; in optimize its rule alone decides.
        let explores = !(self.policy == Policy::Paper && self.phase == Phase::Optimize);
        DecisionParams {
            policy: self.policy,
            theta: self.theta,
            weights: self.weights.clone(),
            bar_per_ms: self.bar(),
            cost_ms: self.cost_ms,
            ms_per_mpx: self.ms_per_mpx,
            explore: explores && k > 0 && self.under_bar % k == k - 1,
            always: self.phase == Phase::Init,
            recent_yield: self.recent_yield,
            far_m: self.far_m,
            max_tiles: self.max_tiles,
            phase: self.phase.as_str().to_string(),
        }
    }

    /// Share of the window's frames with the far pass on.
    pub fn activation_ratio(&self) -> f64 {
        if self.window.is_empty() {
            return 0.0;
        }
        self.window.iter().filter(|o| o.sr_on).count() as f64 / self.window.len() as f64
    }

    /// The window's activation, yield, cost and capture figures.
    pub fn stats(&self) -> WindowStats {
        let mut s = WindowStats {
            frames: self.window.len(),
            activation_ratio: self.activation_ratio(),
            ..Default::default()
        };
        let (mut y, mut ms, mut runs) = (0.0, 0.0, 0usize);
        for o in &self.window {
            if o.sr_on {
                y += o.far_yield;
                ms += o.far_ms;
                runs += 1;
            }
            if o.under_bar {
                s.under_bar += 1;
            }
            if o.explored {
                s.explored += 1;
                s.explored_yield += o.far_yield;
            } else if o.sr_on {
                s.gate_yield += o.far_yield;
            }
        }
        s.yield_per_ms = if ms > 0.0 { y / ms } else { 0.0 };
        s.far_ms = if runs > 0 { ms / runs as f64 } else { 0.0 };
        s.capture = self.capture_at(self.bar());
        s
    }

    /// A window frame's value under today's cost model: its expected yield over the far path's
    /// predicted time for its crops now (so a stall of the machine in the past does not reorder
    /// the frames; see [`decision::predicted_cost_ms`]).
    fn value_now(&self, o: &Observation) -> f64 {
        let cost = if self.ms_per_mpx > 0.0 && o.crop_mpx > 0.0 {
            self.ms_per_mpx * o.crop_mpx
        } else {
            self.cost_ms
        };
        o.expected_yield / cost.max(1.0)
    }

    /// The share of the window's yield a bar of `bar_per_ms` would capture, estimated from the
    /// window's far passes, each weighted by the inverse of its chance to have run: 1 for a frame
    /// the gate (or init) ran, `under_bar / explored` for an explored one (it stands for the
    /// frames under the bar that were skipped). A frame whose value
    /// ([`CameraLearner::value_now`]) is under `bar_per_ms` is lost, but for the share of such frames that are explored; a bar that skips anything is
    /// charged one more explored detection than was seen. `None` without a far pass in the
    /// window; 1 when the far passes found nothing and nothing is skipped.
    pub fn capture_at(&self, bar_per_ms: f64) -> Option<f64> {
        let under = self.window.iter().filter(|o| o.under_bar).count();
        let explored = self.window.iter().filter(|o| o.explored).count();
        let q = if under > 0 { explored as f64 / under as f64 } else { 0.0 };
        let (mut total, mut lost, mut ran) = (0.0, 0.0, false);
        for o in self.window.iter().filter(|o| o.sr_on) {
            ran = true;
            let w = if o.explored && q > 0.0 { 1.0 / q } else { 1.0 };
            total += w * o.far_yield;
            if self.value_now(o) < bar_per_ms {
                lost += w * o.far_yield * (1.0 - q);
            }
        }
        if !ran {
            return None;
        }
        // A bar that skips anything is charged one more detection on an explored frame than the
        // window saw: a few explored frames that found little do not claim that little is lost.
        if q > 0.0 && self.window.iter().any(|o| self.value_now(o) < bar_per_ms) {
            total += 1.0 / q;
            lost += (1.0 - q) / q;
        }
        Some(if total > 0.0 { (total - lost) / total } else { 1.0 })
    }

    /// The last `n` decisions (oldest first), for `Sh`.
    pub fn recent_decisions(&self, n: usize) -> Vec<bool> {
        let skip = self.window.len().saturating_sub(n);
        self.window.iter().skip(skip).map(|o| o.sr_on).collect()
    }

    fn record(&self, reason: String) -> UpdateRecord {
        let st = self.stats();
        UpdateRecord {
            camera_id: self.camera_id.clone(),
            policy: self.policy,
            phase: self.phase,
            threshold: self.threshold(),
            bar_per_ms: self.bar(),
            yield_per_ms: st.yield_per_ms,
            cost_ms: self.cost_ms,
            capture: st.capture,
            far_m: self.far_m,
            max_tiles: self.max_tiles,
            frames_seen: self.frames_seen,
            activation_ratio: st.activation_ratio,
            reason,
        }
    }

    /// One SGD step of the model on a far pass with features `x` and yield `label` (the
    /// gradient of the Poisson log-likelihood, `(y − E)·x`, bounded by `max_gradient`), and the
    /// label written into the window entry of `frame`.
    pub fn learn(&mut self, x: &[f64; N_FEATURES], label: f64, frame: u64, cfg: &LearnerConfig) {
        self.weights.resize(N_FEATURES, 0.0);
        let e = decision::expected_yield(&self.weights, x);
        let g = (label - e).clamp(-cfg.max_gradient, cfg.max_gradient);
        for (i, (w, v)) in self.weights.iter_mut().zip(decision::inputs(x)).enumerate() {
            let decay = if i == 0 { 0.0 } else { cfg.l2 * *w };
            *w += cfg.learning_rate * (g * v - decay);
            // Plain data that stays in range whatever the stream does.
            *w = w.clamp(-transfer::MAX_WEIGHT, transfer::MAX_WEIGHT);
        }
        self.labels += 1;
        if let Some(o) = self.window.iter_mut().find(|o| o.frame == frame) {
            o.far_yield = label;
        }
    }

    /// Takes one frame into account (its yield as measured, before any confirmation); returns a
    /// history record when parameters or phase changed.
    pub fn observe(&mut self, obs: Observation, cfg: &LearnerConfig) -> Option<UpdateRecord> {
        self.frames_seen += 1;
        if obs.under_bar {
            self.under_bar += 1;
        }
        if obs.sr_on {
            let a = cfg.ewma;
            self.cost_ms = robust_ewma(self.cost_ms, obs.far_ms, a);
            if obs.crop_mpx > 0.0 && obs.far_ms > 0.0 {
                self.ms_per_mpx = robust_ewma(self.ms_per_mpx, obs.far_ms / obs.crop_mpx, a);
            }
            self.recent_yield = ewma(self.recent_yield, if obs.far_yield >= 1.0 { 1.0 } else { 0.0 }, a);
        }
        self.window.push_back(obs);
        while self.window.len() > cfg.window.max(2) {
            self.window.pop_front();
        }
        if self.policy == Policy::Paper {
            return self.observe_paper(cfg);
        }
        self.hold_bar(cfg);
        match self.phase {
            Phase::Init => {
                if self.frames_seen >= cfg.init_frames {
                    self.phase = Phase::Learn;
                    self.hold_bar(cfg);
                    return Some(self.record(format!("init done after {} frames", self.frames_seen)));
                }
                None
            }
            Phase::Learn => {
                if !self.frames_seen.is_multiple_of(cfg.update_every.max(1)) {
                    return None;
                }
                let err = self.calibration_error();
                self.updates += 1;
                self.converged_streak = match err {
                    Some(e) if e < cfg.converge_eps => self.converged_streak + 1,
                    _ => 0,
                };
                let cal = err.map_or("no far pass in the window".to_string(), |e| format!("{e:.3}"));
                if self.frames_seen >= cfg.init_frames + cfg.learn_min_frames && self.converged_streak >= cfg.converge_updates {
                    self.phase = Phase::Optimize;
                    self.bar_per_ms = self.bar_of_yield(cfg.learn_skip_below);
                    return Some(self.record(format!(
                        "converged: {} checks with calibration error < {} (last {cal}); bar {:.3e}/ms",
                        self.converged_streak, cfg.converge_eps, self.bar_per_ms
                    )));
                }
                Some(self.record(format!("learn: calibration error {cal}")))
            }
            Phase::Optimize => {
                if !self.frames_seen.is_multiple_of(cfg.optimize_every.max(1)) {
                    return None;
                }
                let reason = self.optimize_update(cfg);
                self.updates += 1;
                Some(self.record(reason))
            }
        }
    }

    /// |mean expected − mean observed yield| over the window's far passes, relative to the
    /// observed mean (at least 1): `None` without any far pass.
    fn calibration_error(&self) -> Option<f64> {
        let ran: Vec<&Observation> = self.window.iter().filter(|o| o.sr_on).collect();
        if ran.is_empty() {
            return None;
        }
        let n = ran.len() as f64;
        let e = ran.iter().map(|o| o.expected_yield).sum::<f64>() / n;
        let y = ran.iter().map(|o| o.far_yield).sum::<f64>() / n;
        Some((e - y).abs() / y.max(1.0))
    }

    /// The highest bar whose estimated capture ([`CameraLearner::capture_at`]) holds the target:
    /// the bar rises towards it by at most `optimize_step` (a share of the bar) per adjustment,
    /// and falls to it at once; at most the bar of `max_skip_below`.
    fn optimize_update(&mut self, cfg: &LearnerConfig) -> String {
        let cap = self.bar_of_yield(cfg.max_skip_below);
        let before = self.bar_per_ms;
        // Candidate bars: just above each far pass's value (skipping it and all below), and 0.
        let mut cands: Vec<f64> = self
            .window
            .iter()
            .filter(|o| o.sr_on)
            .map(|o| self.value_now(o) * (1.0 + 1e-9))
            .chain([0.0])
            .collect();
        cands.sort_by(f64::total_cmp);
        let holds = |b: f64| self.capture_at(b).is_none_or(|c| c >= cfg.capture_target);
        let best = cands.iter().copied().take_while(|&b| holds(b)).last().unwrap_or(0.0);
        let floor = self.bar_of_yield(cfg.learn_skip_below);
        self.bar_per_ms = if best > before {
            best.min(before.max(floor) * (1.0 + cfg.optimize_step))
        } else {
            best
        }
        .min(cap);
        let st = self.stats();
        // Short: a row per adjustment for as long as the camera streams (yield/ms and cost have
        // their own columns).
        format!(
            "bar {before:.3e} → {:.3e}/ms, capture {}, activation {:.0} %",
            self.bar_per_ms,
            st.capture.map_or("unknown".into(), |c| format!("{:.0} %", c * 100.0)),
            st.activation_ratio * 100.0,
        )
    }
}

/// Matches a detection of one frame with one of a later frame of the same camera: the centres
/// within three quarters of the taller box (plus 4 px) and heights within a factor 1.6. Far
/// objects move little between frames of a 10 Hz camera, and a match in any class counts (a far
/// box's class is the least sure thing about it).
pub fn same_object(a: &Detection, b: &Detection) -> bool {
    let (ha, hb) = (a.bbox.height().max(1.0), b.bbox.height().max(1.0));
    let ratio = ha.max(hb) / ha.min(hb);
    let (ax, ay) = ((a.bbox.x1 + a.bbox.x2) / 2.0, (a.bbox.y1 + a.bbox.y2) / 2.0);
    let (bx, by) = ((b.bbox.x1 + b.bbox.x2) / 2.0, (b.bbox.y1 + b.bbox.y2) / 2.0);
    let d = ((ax - bx).powi(2) + (ay - by).powi(2)).sqrt();
    ratio <= 1.6 && d <= 0.75 * ha.max(hb) + 4.0
}

/// A far pass's yield waiting for confirmation by the next frames.
#[derive(Debug, Clone)]
struct PendingYield {
    frame: u64,
    features: [f64; N_FEATURES],
    /// Each yielded detection: matched in a later frame, and whether a later far pass looked.
    boxes: Vec<(Detection, bool, bool)>,
    age: u64,
}

/// What a camera's learner keeps between frames without persisting it: the previous frame's
/// detections (for the coherence) and the yields waiting for their confirmation.
#[derive(Debug, Default)]
struct Transient {
    last: Option<Vec<Detection>>,
    pending: VecDeque<PendingYield>,
}

/// Every camera's learner, shared by the pipeline workers.
#[derive(Debug)]
pub struct Learners {
    cfg: LearnerConfig,
    tiles_cap: usize,
    inner: Mutex<LearnersInner>,
}

/// A learner's key: the camera and the gate policy (a camera has one state per policy).
type Key = (String, Policy);

#[derive(Debug, Default)]
struct LearnersInner {
    cameras: HashMap<Key, CameraLearner>,
    transient: HashMap<Key, Transient>,
    /// Cameras changed since the last flush, and history not yet written.
    dirty: HashMap<Key, u64>,
    history: Vec<UpdateRecord>,
    frames_since_flush: u64,
}

/// What the pipeline reported on one adaptive frame, for [`Learners::observe`].
#[derive(Debug, Clone, Copy)]
pub struct FrameOutcome<'a> {
    pub decision: &'a Decision,
    /// The far path's time, milliseconds.
    pub far_ms: f64,
    /// The far pass's yield (`None`: it did not run).
    pub far_yield: Option<&'a [Detection]>,
    /// Every detection of the frame (the confirmation and the coherence look at them).
    pub detections: &'a [Detection],
}

impl<'a> FrameOutcome<'a> {
    /// The outcome of an adaptive frame (`None` without a decision).
    pub fn of(r: &'a FrameResult) -> Option<Self> {
        r.decision.as_ref().map(|d| FrameOutcome {
            decision: d,
            far_ms: r.timings.far,
            far_yield: r.far_yield.as_deref(),
            detections: &r.detections,
        })
    }
}

impl Learners {
    pub fn new(cfg: &LearnerConfig, tiles_cap: usize, loaded: Vec<CameraLearner>) -> Self {
        let cameras = loaded.into_iter().map(|c| ((c.camera_id.clone(), c.policy), c)).collect();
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

    /// The key of `camera`'s `policy` learner: beyond `max_cameras` cameras, new ones share
    /// `other`.
    fn key(&self, inner: &LearnersInner, camera: &str, policy: Policy) -> Key {
        let key = (camera.to_string(), policy);
        // Every frame of a known learner takes the first test; only a new one walks the keys.
        if inner.cameras.contains_key(&key) || inner.cameras.keys().any(|(c, _)| c == camera) {
            return key;
        }
        let count = inner.cameras.keys().map(|(c, _)| c).collect::<std::collections::HashSet<_>>().len();
        if count < self.cfg.max_cameras.max(1) {
            key
        } else {
            ("other".to_string(), policy)
        }
    }

    /// The learner of `key`, created in init when it has none. A camera that has state of the
    /// other policy only (a database written under the other `learner.policy`) starts this one
    /// fresh and says so once; the other state stays as it is.
    fn entry<'a>(&self, cameras: &'a mut HashMap<Key, CameraLearner>, key: &Key) -> &'a mut CameraLearner {
        if !cameras.contains_key(key) {
            if let Some(other) = cameras.keys().find(|(c, p)| c == &key.0 && p != &key.1) {
                tracing::info!(
                    camera = %key.0,
                    policy = key.1.as_str(),
                    kept = other.1.as_str(),
                    "this camera's learned state is of the other gate policy: the {} gate starts fresh in init (the {} state is kept)",
                    key.1,
                    other.1
                );
            }
        }
        cameras
            .entry(key.clone())
            .or_insert_with(|| CameraLearner::of_policy(&key.0, key.1, self.tiles_cap))
    }

    /// The decision parameters and recent decisions for a camera's `policy` learner (creating it).
    pub fn params(&self, camera: &str, policy: Policy) -> (DecisionParams, Vec<bool>) {
        let mut inner = self.lock();
        let key = self.key(&inner, camera, policy);
        let l = self.entry(&mut inner.cameras, &key);
        (l.params(&self.cfg), l.recent_decisions(self.cfg.stability_window))
    }

    /// Records a frame's outcome: its observation, the model's lesson (at once, or once the
    /// next frames confirmed the yield), the coherence. Returns true when enough frames
    /// accumulated for a flush.
    pub fn observe(&self, camera: &str, policy: Policy, out: FrameOutcome<'_>) -> bool {
        let mut guard = self.lock();
        let inner = &mut *guard;
        let key = self.key(inner, camera, policy);
        let cfg = &self.cfg;
        let l = self.entry(&mut inner.cameras, &key);
        let t = inner.transient.entry(key.clone()).or_default();
        let d = out.decision;
        let ran = out.far_yield.is_some() && d.sr_on;
        // Coherence: how much of the previous frame is found again in this one.
        if let Some(last) = &t.last {
            if !last.is_empty() {
                let found = last.iter().filter(|a| out.detections.iter().any(|b| same_object(a, b))).count();
                l.coherence = ewma(l.coherence, found as f64 / last.len() as f64, cfg.ewma);
            }
        }
        t.last = Some(out.detections.to_vec());
        // Pending yields: this frame confirms what it holds; a far pass that finds nothing at a
        // place refutes it.
        for p in t.pending.iter_mut() {
            for (b, seen, looked) in p.boxes.iter_mut() {
                if !*seen && out.detections.iter().any(|o| same_object(b, o)) {
                    *seen = true;
                }
                *looked |= ran;
            }
            p.age += 1;
        }
        let mut resolved = Vec::new();
        while t.pending.front().is_some_and(|p| p.age >= cfg.confirm_frames) {
            if let Some(p) = t.pending.pop_front() {
                resolved.push(p);
            }
        }
        let frame = l.frames_seen + 1;
        let features = d.features.map(|f| f.values());
        let raw = out.far_yield.map_or(0, <[Detection]>::len);
        if let (true, Some(x)) = (ran, features) {
            let sequence = cfg.confirm_frames > 0 && l.coherence >= cfg.coherence_min;
            if sequence && raw > 0 {
                t.pending.push_back(PendingYield {
                    frame,
                    features: x,
                    boxes: out
                        .far_yield
                        .unwrap_or_default()
                        .iter()
                        .map(|b| (b.clone(), false, false))
                        .collect(),
                    age: 0,
                });
            } else {
                resolved.push(PendingYield {
                    frame,
                    features: x,
                    boxes: out.far_yield.unwrap_or_default().iter().map(|b| (b.clone(), true, true)).collect(),
                    age: 0,
                });
            }
        }
        let obs = Observation::from_decision(frame, d, out.far_ms, raw);
        let rec = l.observe(obs, cfg);
        l.far_m = d.far_distance_m as f32;
        for p in resolved {
            // Confirmed, or never looked for again by a far pass (unknown: counted).
            let label = p.boxes.iter().filter(|(_, seen, looked)| *seen || !*looked).count() as f64;
            l.learn(&p.features, label, p.frame, cfg);
        }
        if let Some(r) = rec {
            tracing::debug!(camera = %r.camera_id, phase = r.phase.as_str(), threshold = r.threshold, reason = %r.reason, "learner update");
            inner.history.push(r);
        }
        *inner.dirty.entry(key).or_insert(0) += 1;
        inner.frames_since_flush += 1;
        inner.frames_since_flush >= cfg.persist_every_frames.max(1)
    }

    /// One adaptive frame for `camera`: its current parameters and recent decisions, the
    /// pipeline, then the outcome. Returns the result and whether a flush is due. The sidecar,
    /// `farsight eval` and `farsight bench` all run adaptive frames through here, so one camera's
    /// sequence gives the same decisions in each.
    pub fn run_adaptive(
        &self,
        pipeline: &Pipeline,
        frame: &Frame,
        camera: &str,
        policy: Policy,
    ) -> Result<(FrameResult, bool), PipelineError> {
        self.run_adaptive_given(pipeline, frame, camera, policy, None)
    }

    /// [`Learners::run_adaptive`] with the frame's depth computed ahead when given (a pipelined
    /// stream's second step, [`Pipeline::run_given`]); the learner is asked only now, so frames
    /// of one camera still see each other's outcomes in order.
    pub fn run_adaptive_given(
        &self,
        pipeline: &Pipeline,
        frame: &Frame,
        camera: &str,
        policy: Policy,
        depth: Option<Depth>,
    ) -> Result<(FrameResult, bool), PipelineError> {
        let (params, recent) = self.params(camera, policy);
        let r = pipeline.run_adaptive_given(frame, &params, &recent, depth)?;
        let flush = match FrameOutcome::of(&r) {
            Some(o) => self.observe(camera, policy, o),
            None => false,
        };
        Ok((r, flush))
    }

    /// [`Learners::run_adaptive`] on a stream with tracks: the gate over the stream's far crops,
    /// a real-time frame's far pass within its budget ([`Pipeline::run_adaptive_on_stream`]).
    pub fn run_adaptive_on_stream(
        &self,
        pipeline: &Pipeline,
        frame: &Frame,
        camera: &str,
        policy: Policy,
        stream: StreamContext<'_>,
    ) -> Result<(FrameResult, bool), PipelineError> {
        let (params, recent) = self.params(camera, policy);
        let r = pipeline.run_adaptive_on_stream(frame, &params, &recent, stream, None)?;
        let flush = match FrameOutcome::of(&r) {
            Some(o) => self.observe(camera, policy, o),
            None => false,
        };
        Ok((r, flush))
    }

    /// A copy of one camera's state under `policy`.
    pub fn get(&self, camera: &str, policy: Policy) -> Option<CameraLearner> {
        self.lock().cameras.get(&(camera.to_string(), policy)).cloned()
    }

    /// All cameras' states (of every policy), by camera and policy.
    pub fn all(&self) -> Vec<CameraLearner> {
        let mut v: Vec<CameraLearner> = self.lock().cameras.values().cloned().collect();
        // The database's order: camera, then the policy's name.
        v.sort_by(|a, b| (&a.camera_id, a.policy.as_str()).cmp(&(&b.camera_id, b.policy.as_str())));
        v
    }

    /// Puts a camera back into init: its state under the configured policy, and under any other
    /// policy it has. Returns the configured policy's fresh state.
    pub fn reset(&self, camera: &str) -> CameraLearner {
        let mut inner = self.lock();
        let mut policies: Vec<Policy> = inner.cameras.keys().filter(|(c, _)| c == camera).map(|(_, p)| *p).collect();
        if !policies.contains(&self.cfg.policy) {
            policies.push(self.cfg.policy);
        }
        for p in policies {
            let key = (camera.to_string(), p);
            let fresh = CameraLearner::of_policy(camera, p, self.tiles_cap);
            inner.history.push(fresh.record("reset".into()));
            inner.cameras.insert(key.clone(), fresh);
            inner.transient.remove(&key);
            inner.dirty.insert(key, 1);
        }
        CameraLearner::of_policy(camera, self.cfg.policy, self.tiles_cap)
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
        let existing: std::collections::HashSet<Key> = inner.cameras.keys().cloned().collect();
        let (states, history) = transfer::plan_import(origin, doc, opts, limits, &existing, "this sidecar", &self.cfg)?;
        let cameras: std::collections::HashSet<&str> = existing.iter().map(|(c, _)| c.as_str()).collect();
        let added = states
            .iter()
            .map(|s| s.camera_id.as_str())
            .filter(|c| !cameras.contains(c))
            .collect::<std::collections::HashSet<_>>()
            .len();
        let max = self.cfg.max_cameras.max(1);
        if cameras.len() + added > max {
            return Err(transfer::TransferError::Field {
                origin: origin.into(),
                field: "cameras".into(),
                detail: format!(
                    "{added} new cameras would make {} here, learner.max_cameras is {max}",
                    cameras.len() + added
                ),
            });
        }
        for s in &states {
            let key = (s.camera_id.clone(), s.policy);
            inner.cameras.insert(key.clone(), s.clone());
            inner.transient.remove(&key);
            inner.dirty.insert(key, 1);
        }
        inner.history.extend(history);
        Ok(states)
    }

    /// Takes what must be written: changed cameras' states and new history.
    pub fn take_pending(&self) -> (Vec<CameraLearner>, Vec<UpdateRecord>) {
        let mut inner = self.lock();
        let dirty: Vec<Key> = inner.dirty.drain().map(|(k, _)| k).collect();
        let states = dirty.iter().filter_map(|k| inner.cameras.get(k).cloned()).collect();
        let history = std::mem::take(&mut inner.history);
        inner.frames_since_flush = 0;
        (states, history)
    }

    /// Puts back what a failed flush could not write (it is retried next time).
    pub fn restore_pending(&self, states: Vec<CameraLearner>, mut history: Vec<UpdateRecord>) {
        let mut inner = self.lock();
        for s in states {
            inner.dirty.entry((s.camera_id, s.policy)).or_insert(1);
        }
        history.append(&mut inner.history);
        inner.history = history;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{BBox, Branch};

    fn run(learners: &Learners, cam: &mut soak::SyntheticCamera, n: usize) -> Vec<soak::SyntheticFrame> {
        (0..n)
            .map(|_| {
                let (p, recent) = learners.params("c", Policy::Yield);
                let f = cam.frame(&p, &recent);
                learners.observe("c", Policy::Yield, f.outcome());
                f
            })
            .collect()
    }

    #[test]
    fn the_gate_learns_where_the_far_pass_finds_something() {
        let cfg = LearnerConfig::default();
        let learners = Learners::new(&cfg, 6, Vec::new());
        let mut cam = soak::SyntheticCamera::new(7);
        let init = run(&learners, &mut cam, cfg.init_frames as usize);
        assert!(init.iter().all(|f| f.decision.sr_on), "init runs the far pass on every frame");
        assert_eq!(learners.get("c", Policy::Yield).unwrap().phase, Phase::Learn);
        let frames = run(&learners, &mut cam, 1500);
        let l = learners.get("c", Policy::Yield).unwrap();
        assert_eq!(l.phase, Phase::Optimize, "{:?}", l.stats());
        // The last 500 frames: most frames without a far object are skipped, almost every
        // object is found.
        let tail = &frames[1000..];
        let objects = tail.iter().filter(|f| f.object).count();
        let found = tail.iter().filter(|f| f.object && f.decision.sr_on).count();
        let empty_runs = tail.iter().filter(|f| !f.object && f.decision.sr_on).count();
        let empty = tail.iter().filter(|f| !f.object).count();
        let capture = found as f64 / objects as f64;
        let activation = tail.iter().filter(|f| f.decision.sr_on).count() as f64 / tail.len() as f64;
        eprintln!(
            "capture {capture:.3}, far passes on empty frames {empty_runs}/{empty}, activation {activation:.2}, weights {:?}, {:?}",
            l.weights,
            l.stats()
        );
        // 5 % of the objects come without a small near box, so skipping every frame without one
        // keeps 95 %; the gate holds its *estimated* capture at 90 %, so the true one lands near
        // it (measured 0.91 with this seed; 0.88 leaves room for the estimate's noise).
        assert!(capture >= 0.88, "capture {capture}");
        assert!((empty_runs as f64) < 0.5 * empty as f64, "{empty_runs}/{empty}");
        // The small-near-box features carry the rule (near_small up, near_min_height down).
        assert!(l.weights[7] > 1.0 && l.weights[9] < -1.0, "{:?}", l.weights);
        // Explored frames are every explore_every-th frame under the bar.
        let under: Vec<&soak::SyntheticFrame> = frames.iter().filter(|f| f.decision.under_bar).collect();
        let explored = under.iter().filter(|f| f.decision.explore).count();
        assert_eq!(explored, under.len() / cfg.explore_every as usize, "{explored} of {}", under.len());
    }

    #[test]
    fn the_paper_gate_learns_theta_then_holds_the_activation_in_its_band() {
        let cfg = LearnerConfig::default();
        let learners = Learners::new(&cfg, 6, Vec::new());
        let mut cam = soak::SyntheticCamera::new(11);
        let mut tail = Vec::new();
        for i in 0..800 {
            let (p, recent) = learners.params("c", Policy::Paper);
            assert_eq!(p.policy, Policy::Paper);
            let f = cam.frame(&p, &recent);
            learners.observe("c", Policy::Paper, f.outcome());
            if i >= 600 {
                tail.push(f.decision.sr_on);
            }
        }
        let l = learners.get("c", Policy::Paper).unwrap();
        assert_eq!((l.policy, l.phase), (Policy::Paper, Phase::Optimize), "{:?}", l.stats());
        assert!(l.theta > 0.0 && l.theta < 1.0, "θ {}", l.theta);
        let activation = tail.iter().filter(|&&on| on).count() as f64 / tail.len() as f64;
        eprintln!("paper gate: activation {activation:.3} over the last 200 frames, θ {:.3}", l.theta);
        // θ aims at the band's middle half and holds the band against Sh's feedback (0.52
        // measured with this seed).
        assert!(
            (cfg.paper_activation_min..=cfg.paper_activation_max).contains(&activation),
            "activation {activation}, θ {}",
            l.theta
        );
        // The yield gate of the same camera is another state, untouched.
        assert!(learners.get("c", Policy::Yield).is_none());
        let (p, _) = learners.params("c", Policy::Yield);
        assert_eq!((p.policy, p.always), (Policy::Yield, true), "a fresh yield learner starts in init");
    }

    fn det(x: f32, h: f32, branch: Branch) -> Detection {
        Detection {
            bbox: BBox::new(x, 170.0, x + 1.5 * h, 170.0 + h),
            score: 0.6,
            class_id: 2,
            class_name: "car".into(),
            distance_m: None,
            branch,
            track: None,
        }
    }

    /// An always-on decision record with features.
    fn on() -> Decision {
        let s = crate::stages::scene::SceneScores {
            curvature: 0.2,
            density: 0.2,
            visibility: 0.8,
            stability: 0.5,
            lane_segments: 0,
            vp_spread: 0.0,
            lane_angle_change_deg: 0.0,
            contrast: 0.0,
            brightness: 0.0,
            haze: 0.0,
            valid_depth_share: 0.0,
        };
        let p = LearnerConfig::default().initial_params(6);
        let crops = decision::FarCrops {
            count: 2,
            mpx: 0.2,
            room_px: 1e6,
        };
        let f = decision::features(&s, 0.3, &decision::NearInFarBand::default(), &crops, 0.0);
        decision::decide(&s, &f, &crops, &p)
    }

    #[test]
    fn on_a_sequence_only_confirmed_yields_count() {
        let cfg = LearnerConfig::default();
        let learners = Learners::new(&cfg, 6, Vec::new());
        let d = on();
        let near = [det(100.0, 60.0, Branch::Near), det(400.0, 50.0, Branch::Near)];
        // Frames that follow each other: the same two near cars; coherence rises.
        for _ in 0..20 {
            learners.observe(
                "c",
                Policy::Yield,
                FrameOutcome {
                    decision: &d,
                    far_ms: 100.0,
                    far_yield: Some(&[]),
                    detections: &near,
                },
            );
        }
        let l = learners.get("c", Policy::Yield).unwrap();
        assert!(l.coherence > cfg.coherence_min, "{}", l.coherence);
        // A far car that persists, and one that flickers (a later far pass does not see it).
        let real = det(700.0, 20.0, Branch::Far);
        let flicker = det(900.0, 20.0, Branch::Far);
        let mut with = near.to_vec();
        with.extend([real.clone(), flicker.clone()]);
        let frame = l.frames_seen + 1;
        learners.observe(
            "c",
            Policy::Yield,
            FrameOutcome {
                decision: &d,
                far_ms: 100.0,
                far_yield: Some(&[real.clone(), flicker]),
                detections: &with,
            },
        );
        assert_eq!(
            learners.get("c", Policy::Yield).unwrap().window.back().unwrap().far_yield,
            2.0,
            "raw until confirmed"
        );
        let mut next = near.to_vec();
        next.push(real);
        learners.observe(
            "c",
            Policy::Yield,
            FrameOutcome {
                decision: &d,
                far_ms: 100.0,
                far_yield: Some(&[]),
                detections: &next,
            },
        );
        learners.observe(
            "c",
            Policy::Yield,
            FrameOutcome {
                decision: &d,
                far_ms: 100.0,
                far_yield: Some(&[]),
                detections: &near,
            },
        );
        let l = learners.get("c", Policy::Yield).unwrap();
        let o = l.window.iter().find(|o| o.frame == frame).unwrap();
        assert_eq!(o.far_yield, 1.0, "the flicker was refuted");
        // Unrelated frames (a folder of images): yields count at once.
        let learners = Learners::new(&cfg, 6, Vec::new());
        let y = [det(700.0, 20.0, Branch::Far), det(900.0, 20.0, Branch::Far)];
        learners.observe(
            "c",
            Policy::Yield,
            FrameOutcome {
                decision: &d,
                far_ms: 100.0,
                far_yield: Some(&y),
                detections: &y,
            },
        );
        let l = learners.get("c", Policy::Yield).unwrap();
        assert_eq!((l.labels, l.window[0].far_yield), (1, 2.0));
        // Zero weights expect one detection; two make the expected yield rise.
        assert!(l.weights[0] > 0.0, "{:?}", l.weights);
    }

    #[test]
    fn same_object_tolerates_small_motion_only() {
        let a = det(700.0, 20.0, Branch::Far);
        assert!(same_object(&a, &det(705.0, 21.0, Branch::Near)));
        assert!(!same_object(&a, &det(740.0, 20.0, Branch::Far)));
        assert!(!same_object(&a, &det(700.0, 40.0, Branch::Far)));
    }
}
