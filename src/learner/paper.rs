//! The paper's gate, kept as a baseline (policy `paper`, mode `adaptive-paper`): the far pass
//! runs when the fixed-weight score `S = 0.35(1−Sκ) + 0.35(1−Sρ) + 0.20·Sv + 0.10·Sh` exceeds a
//! threshold θ learned per camera and the frame has far crops (`stages::decision`). Its phases,
//! on the same settings as the yield gate where they mean the same:
//!
//! * **init** — `init_frames` frames with the far pass on every frame that has far crops.
//! * **learn** — every `update_every` frames, θ moves to the value of `S` that best separates
//!   the window's far passes that found something (yield ≥ 1) from those that found nothing
//!   (the largest true-positive rate minus false-positive rate, Youden's J); frames under θ are
//!   explored one in `explore_every`, so θ keeps seeing both sides. After `learn_min_frames`
//!   frames and `converge_updates` checks in a row that moved θ by less than [`THETA_EPS`],
//!   optimize begins.
//! * **optimize** — starts at the θ whose activation over the window lies within
//!   `[paper_activation_min, paper_activation_max]` (the paper's 40–60 %; its middle half where
//!   a θ reaches it) and whose far passes found the most per millisecond of far path there:
//!   latency falls while the activation stays in the band. `S` holds `0.10·Sh`, and `Sh` is the
//!   share of the camera's own recent decisions with the far pass on, so a θ changes the `S` of
//!   the frames after it: each frame's `S` is predicted at the activation the θ gives
//!   (`S − 0.10·Sh + 0.10·a`, a fixed point of the rule). That feedback is positive (more far
//!   passes, higher `S`, more far passes), and frames of a drive come in runs, so from then on θ
//!   steps by [`HOLD_STEP`] on every frame whose last `optimize_every` decisions left the band's
//!   middle half, back towards it; every `optimize_every` frames the history records θ and the
//!   activation. Where no θ reaches the band (too few frames with far crops), the nearest
//!   activation is taken. No frame is explored.
//!
//! θ is plain data beside the yield gate's state ([`CameraLearner::theta`]); the yield model
//! still learns from the paper gate's far passes, for the record.

use super::{CameraLearner, LearnerConfig, Observation, Phase, UpdateRecord};
use crate::stages::decision::W_STABILITY;

/// learn: a check that moves θ by less than this (on `S`, within 0..=1) counts as converged.
pub const THETA_EPS: f64 = 0.01;
/// optimize: θ's step (on `S`) on a frame whose recent decisions left the activation band.
pub const HOLD_STEP: f64 = 0.005;

/// A frame's `S` without its `Sh` term: what stays when the camera's decisions change.
fn base(o: &Observation) -> f64 {
    o.score - W_STABILITY * o.stability
}

/// θ candidates of a window: just under each distinct `S` of a frame with far crops (so that
/// frame runs), and the largest `S` (nothing runs).
fn candidates(window: &[&Observation]) -> Vec<f64> {
    cuts(window, |o| o.score)
}

/// Cut points on `value` of the frames with far crops: just under each distinct value, and the
/// largest (nothing above it).
fn cuts(window: &[&Observation], value: impl Fn(&Observation) -> f64) -> Vec<f64> {
    let mut s: Vec<f64> = window.iter().filter(|o| o.crop_mpx > 0.0).map(|o| value(o)).collect();
    s.sort_by(f64::total_cmp);
    s.dedup();
    let mut c: Vec<f64> = s.iter().map(|v| v - 1e-9).collect();
    if let Some(top) = s.last() {
        c.push(*top);
    }
    c
}

/// The θ that best separates far passes that found something from those that did not (Youden's
/// J over the window's far passes); `None` without both kinds.
pub fn separating_theta(window: &[&Observation]) -> Option<f64> {
    let ran: Vec<&&Observation> = window.iter().filter(|o| o.sr_on).collect();
    let pos = ran.iter().filter(|o| o.far_yield >= 1.0).count();
    let neg = ran.len() - pos;
    if ran.is_empty() {
        return None;
    }
    if neg == 0 {
        // Every far pass found something: run every frame with crops.
        return candidates(window).first().copied();
    }
    if pos == 0 {
        return candidates(window).last().copied();
    }
    let mut best: Option<(f64, f64)> = None;
    for t in candidates(window) {
        let tp = ran.iter().filter(|o| o.far_yield >= 1.0 && o.score > t).count() as f64 / pos as f64;
        let fp = ran.iter().filter(|o| o.far_yield < 1.0 && o.score > t).count() as f64 / neg as f64;
        let j = tp - fp;
        if best.is_none_or(|(bj, _)| j > bj + 1e-12) {
            best = Some((j, t));
        }
    }
    best.map(|(_, t)| t)
}

/// The window's activation with a cut `t` on the base score: frames with far crops above it.
fn activation_at(window: &[&Observation], t: f64) -> f64 {
    if window.is_empty() {
        return 0.0;
    }
    window.iter().filter(|o| o.crop_mpx > 0.0 && base(o) > t).count() as f64 / window.len() as f64
}

/// Far-pass yield per millisecond over the window's far passes above the cut `t` (0 without any).
fn yield_per_ms_at(window: &[&Observation], t: f64) -> f64 {
    let (mut y, mut ms) = (0.0, 0.0);
    for o in window.iter().filter(|o| o.sr_on && base(o) > t) {
        y += o.far_yield;
        ms += o.far_ms;
    }
    if ms > 0.0 {
        y / ms
    } else {
        0.0
    }
}

/// optimize's θ and the activation it gives: a cut on the base score within the activation
/// band (its middle half first: the next frames scatter around the window's activation), the
/// one whose far passes found the most per ms (ties: the lower activation); without one in the
/// band, the nearest activation. θ is the cut plus `Sh`'s term at that activation (the rule's
/// fixed point: with activation `a`, `Sh ≈ a`).
pub fn band_theta(window: &[&Observation], lo: f64, hi: f64) -> Option<(f64, f64)> {
    let c = cuts(window, base);
    let quarter = (hi - lo) / 4.0;
    let within = |a: f64, b: f64| -> Vec<f64> { c.iter().copied().filter(|&t| (a..=b).contains(&activation_at(window, t))).collect() };
    let mut in_band = within(lo + quarter, hi - quarter);
    if in_band.is_empty() {
        in_band = within(lo, hi);
    }
    let cut = if in_band.is_empty() {
        let gap = |t: f64| {
            let a = activation_at(window, t);
            if a < lo {
                lo - a
            } else {
                a - hi
            }
        };
        c.iter().copied().min_by(|a, b| gap(*a).total_cmp(&gap(*b)))?
    } else {
        let mut best: Option<(f64, f64, f64)> = None;
        for t in in_band {
            let (v, a) = (yield_per_ms_at(window, t), activation_at(window, t));
            if best.is_none_or(|(bv, ba, _)| v > bv + 1e-12 || ((v - bv).abs() <= 1e-12 && a < ba)) {
                best = Some((v, a, t));
            }
        }
        best?.2
    };
    let a = activation_at(window, cut);
    Some((cut + W_STABILITY * a, a))
}

impl CameraLearner {
    /// The paper gate's step after a frame entered the window: its phases (module docs).
    pub(super) fn observe_paper(&mut self, cfg: &LearnerConfig) -> Option<UpdateRecord> {
        self.bar_per_ms = 0.0;
        let window: Vec<&Observation> = self.window.iter().collect();
        match self.phase {
            Phase::Init => {
                if self.frames_seen < cfg.init_frames {
                    return None;
                }
                self.phase = Phase::Learn;
                self.theta = separating_theta(&window).unwrap_or(0.0);
                Some(self.record(format!("init done after {} frames; θ {:.3}", self.frames_seen, self.theta)))
            }
            Phase::Learn => {
                if !self.frames_seen.is_multiple_of(cfg.update_every.max(1)) {
                    return None;
                }
                let before = self.theta;
                self.theta = separating_theta(&window).unwrap_or(before);
                self.updates += 1;
                self.converged_streak = if (self.theta - before).abs() < THETA_EPS {
                    self.converged_streak + 1
                } else {
                    0
                };
                if self.frames_seen >= cfg.init_frames + cfg.learn_min_frames && self.converged_streak >= cfg.converge_updates {
                    self.phase = Phase::Optimize;
                    let learned = self.theta;
                    let (lo, hi) = (cfg.paper_activation_min, cfg.paper_activation_max);
                    let predicted = band_theta(&window, lo, hi).map(|(t, a)| {
                        self.theta = t.clamp(0.0, 1.0);
                        a
                    });
                    return Some(self.record(format!(
                        "θ settled at {learned:.3} ({} checks within {THETA_EPS}); optimize starts at θ {:.3} (activation {} predicted, band {:.0}–{:.0} %)",
                        self.converged_streak,
                        self.theta,
                        predicted.map_or("unknown".into(), |a| format!("{:.0} %", a * 100.0)),
                        lo * 100.0,
                        hi * 100.0
                    )));
                }
                Some(self.record(format!("learn: θ {before:.3} → {:.3}", self.theta)))
            }
            Phase::Optimize => {
                // Every frame: the realized activation of the last optimize_every frames is held
                // in the band's middle half against Sh's feedback.
                let (lo, hi) = (cfg.paper_activation_min, cfg.paper_activation_max);
                let quarter = (hi - lo) / 4.0;
                let n = cfg.optimize_every.max(1) as usize;
                let recent = self.recent_decisions(n);
                let a = recent.iter().filter(|&&on| on).count() as f64 / recent.len().max(1) as f64;
                if recent.len() >= n {
                    if a > hi - quarter {
                        self.theta = (self.theta + HOLD_STEP).min(1.0);
                    } else if a < lo + quarter {
                        self.theta = (self.theta - HOLD_STEP).max(0.0);
                    }
                }
                if !self.frames_seen.is_multiple_of(cfg.optimize_every.max(1)) {
                    return None;
                }
                self.updates += 1;
                Some(self.record(format!(
                    "θ {:.3}: activation {:.0} % over the last {n} frames (band {:.0}–{:.0} %)",
                    self.theta,
                    a * 100.0,
                    lo * 100.0,
                    hi * 100.0
                )))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(score: f64, sr_on: bool, far_yield: f64, far_ms: f64) -> Observation {
        Observation {
            frame: 0,
            score,
            far_share: 0.2,
            stability: 0.5,
            expected_yield: 1.0,
            sr_on,
            value_per_ms: 0.0,
            crop_mpx: 0.1,
            under_bar: false,
            explored: false,
            far_ms,
            far_yield,
        }
    }

    #[test]
    fn theta_separates_the_far_passes_that_found_something() {
        // Frames with S ≥ 0.6 find something, those below do not.
        let w: Vec<Observation> = (0..10)
            .map(|i| {
                let s = 0.4 + 0.04 * i as f64;
                obs(s, true, if s >= 0.6 { 2.0 } else { 0.0 }, 50.0)
            })
            .collect();
        let r: Vec<&Observation> = w.iter().collect();
        let t = separating_theta(&r).unwrap();
        assert!(t > 0.56 && t < 0.6, "{t}");
        // Every far pass found something: every frame with crops runs.
        let all: Vec<Observation> = (0..5).map(|i| obs(0.5 + 0.01 * i as f64, true, 1.0, 50.0)).collect();
        let r: Vec<&Observation> = all.iter().collect();
        assert!(separating_theta(&r).unwrap() < 0.5);
        assert_eq!(separating_theta(&[]), None);
    }

    #[test]
    fn optimize_holds_the_activation_in_the_band() {
        // Ten distinct S; yield per ms best at the top of S.
        let w: Vec<Observation> = (0..10).map(|i| obs(0.3 + 0.05 * i as f64, true, i as f64, 50.0)).collect();
        let r: Vec<&Observation> = w.iter().collect();
        let (theta, a) = band_theta(&r, 0.4, 0.6).unwrap();
        assert!((0.4..=0.6).contains(&a), "activation {a} at θ {theta}");
        // The best yield per ms in the band's middle half is at its lower end (the top 5 frames).
        assert!((a - 0.5).abs() < 1e-9, "{a}");
        // θ is the cut on S − 0.1·Sh (recorded Sh 0.5) plus 0.1·a: here that is the recorded S
        // scale again, between the 5th and 6th frame's S.
        assert!(theta > 0.5 - 1e-6 && theta < 0.55, "θ {theta}");
        // Frames recorded while every decision was on (Sh 1) predict lower S at activation 0.5.
        let mut hot = w.clone();
        for o in hot.iter_mut() {
            o.stability = 1.0;
            o.score += 0.05;
        }
        let r: Vec<&Observation> = hot.iter().collect();
        let (t2, a2) = band_theta(&r, 0.4, 0.6).unwrap();
        assert!((a2 - 0.5).abs() < 1e-9 && (t2 - theta).abs() < 1e-6, "θ {t2} vs {theta}");
        // Only 3 of 10 frames with crops: the band is out of reach; the nearest activation is 0.3.
        let mut w2 = w.clone();
        for o in w2.iter_mut().take(7) {
            o.crop_mpx = 0.0;
        }
        let r2: Vec<&Observation> = w2.iter().collect();
        let (_, a3) = band_theta(&r2, 0.4, 0.6).unwrap();
        assert!((a3 - 0.3).abs() < 1e-9, "the nearest activation: all 3 with crops run");
    }
}
