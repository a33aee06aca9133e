//! The adaptive SR decision: `S = 0.35(1−Sκ) + 0.35(1−Sρ) + 0.20·Sv + 0.10·Sh`; SR runs when
//! `S > θ`, every component clears its learned gate (`1−Sκ ≥ t_κ`, `1−Sρ ≥ t_ρ`, `Sv ≥ t_v`), and
//! the depth map holds enough far field (> far distance) where road users can be.

use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use crate::frame::DepthMap;
use crate::stages::scene::SceneScores;

/// Weights of the decision score.
pub const W_CURVATURE: f64 = 0.35;
pub const W_DENSITY: f64 = 0.35;
pub const W_VISIBILITY: f64 = 0.20;
pub const W_STABILITY: f64 = 0.10;

/// What the learner currently believes (per camera).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DecisionParams {
    /// θ: the score must exceed it.
    pub threshold: f64,
    /// Gate on `1 − Sκ`.
    pub curvature_threshold: f64,
    /// Gate on `1 − Sρ`.
    pub density_threshold: f64,
    /// Gate on `Sv`.
    pub visibility_threshold: f64,
    /// Far-field distance, metres.
    pub far_m: f32,
    /// Tile budget.
    pub max_tiles: usize,
    /// Least share of the band's known depth beyond `far_m`.
    pub min_far_share: f64,
    /// Learner phase, for the record.
    pub phase: String,
}

/// The decision record of one frame (returned to clients).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    pub score: f64,
    pub curvature: f64,
    pub density: f64,
    pub visibility: f64,
    pub stability: f64,
    pub threshold: f64,
    pub far_share: f64,
    pub sr_on: bool,
    pub reason: String,
    pub phase: String,
    pub far_distance_m: f64,
}

/// `S` from the four scores.
pub fn score(s: &SceneScores) -> f64 {
    W_CURVATURE * (1.0 - s.curvature) + W_DENSITY * (1.0 - s.density) + W_VISIBILITY * s.visibility + W_STABILITY * s.stability
}

/// Share of pixels with known depth inside rows `[top, bottom)` that lie beyond `far_m`.
pub fn far_share(depth: &DepthMap, far_m: f32, top: i32, bottom: i32) -> f64 {
    let w = depth.width() as usize;
    let Ok(data) = depth.metres.data_typed::<f32>() else { return 0.0 };
    let (mut known, mut far) = (0usize, 0usize);
    for y in top.max(0) as usize..(bottom.max(0) as usize).min(depth.height() as usize) {
        for &d in &data[y * w..(y + 1) * w] {
            if d > 0.0 {
                known += 1;
                if d > far_m {
                    far += 1;
                }
            }
        }
    }
    if known == 0 {
        0.0
    } else {
        far as f64 / known as f64
    }
}

/// Decides for one frame.
pub fn decide(s: &SceneScores, far_share: f64, p: &DecisionParams) -> Decision {
    let sc = score(s);
    let (on, reason) = if far_share < p.min_far_share {
        (
            false,
            format!(
                "far field {:.1} % < {:.1} %: nothing far to super-resolve",
                far_share * 100.0,
                p.min_far_share * 100.0
            ),
        )
    } else if s.visibility < p.visibility_threshold {
        (
            false,
            format!(
                "visibility {:.2} < {:.2}: SR cannot recover detail",
                s.visibility, p.visibility_threshold
            ),
        )
    } else if 1.0 - s.curvature < p.curvature_threshold {
        (false, format!("curvature {:.2}: road bends away from the far field", s.curvature))
    } else if 1.0 - s.density < p.density_threshold {
        (false, format!("density {:.2}: crowded scene, near objects first", s.density))
    } else if sc > p.threshold {
        (
            true,
            format!("S {sc:.3} > θ {:.3} with far field {:.1} %", p.threshold, far_share * 100.0),
        )
    } else {
        (false, format!("S {sc:.3} <= θ {:.3}", p.threshold))
    };
    Decision {
        score: sc,
        curvature: s.curvature,
        density: s.density,
        visibility: s.visibility,
        stability: s.stability,
        threshold: p.threshold,
        far_share,
        sr_on: on,
        reason,
        phase: p.phase.clone(),
        far_distance_m: f64::from(p.far_m),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scores(c: f64, d: f64, v: f64, h: f64) -> SceneScores {
        SceneScores {
            curvature: c,
            density: d,
            visibility: v,
            stability: h,
            lane_segments: 0,
            vp_spread: 0.0,
            lane_angle_change_deg: 0.0,
            contrast: 0.0,
            brightness: 0.0,
            haze: 0.0,
            valid_depth_share: 0.0,
        }
    }
    fn params() -> DecisionParams {
        DecisionParams {
            threshold: 0.3,
            curvature_threshold: 0.3,
            density_threshold: 0.3,
            visibility_threshold: 0.2,
            far_m: 40.0,
            max_tiles: 6,
            min_far_share: 0.05,
            phase: "init".into(),
        }
    }

    #[test]
    fn score_uses_the_paper_weights() {
        let s = scores(0.2, 0.4, 0.8, 0.5);
        assert!((score(&s) - (0.35 * 0.8 + 0.35 * 0.6 + 0.2 * 0.8 + 0.1 * 0.5)).abs() < 1e-12);
    }

    #[test]
    fn gates_and_threshold() {
        let p = params();
        assert!(decide(&scores(0.2, 0.2, 0.8, 0.5), 0.3, &p).sr_on);
        let d = decide(&scores(0.2, 0.2, 0.8, 0.5), 0.01, &p);
        assert!(!d.sr_on && d.reason.contains("far field"));
        let d = decide(&scores(0.2, 0.2, 0.1, 0.5), 0.3, &p);
        assert!(!d.sr_on && d.reason.contains("visibility"));
        let d = decide(&scores(0.2, 0.9, 0.8, 0.5), 0.3, &p);
        assert!(!d.sr_on && d.reason.contains("density"));
        let d = decide(&scores(0.2, 0.2, 0.8, 0.5), 0.3, &DecisionParams { threshold: 0.9, ..p });
        assert!(!d.sr_on && d.reason.contains("θ"));
    }
}
