//! The adaptive gate: whether the far pass runs on a frame, decided from what is known before it.
//!
//! The paper's score `S = 0.35(1−Sκ) + 0.35(1−Sρ) + 0.20·Sv + 0.10·Sh` stays in the record, but
//! it no longer decides alone: it is one of the gate's [`GateFeatures`], beside its components,
//! the far-field share of the road-user band, the near pass's own small and low-score boxes in
//! the far band, the far crops the tiling stage cut (how many, how many pixels once magnified),
//! and how often the far pass found something lately. A per-camera model learned
//! from outcomes (`learner`, plain weights in [`DecisionParams::weights`]) turns them into the
//! **expected yield** `E = exp(w·x)` (a Poisson regression): the far detections the far pass is
//! expected to add that fusion keeps and that are no near duplicates. The far pass runs when
//!
//! ```text
//! value = E / (the far path's predicted ms on this frame)  ≥  bar
//! ```
//!
//! (the cost predicted from the crops' magnified pixels and the camera's measured ms per
//! megapixel), or when the frame is one the learner explores (see `learner`), or in phase `init`
//! (every frame). A frame without far crops has nothing far to look at and is skipped in every
//! phase, as `dynamic` would find nothing there either.
//!
//! The paper's own rule stays as a baseline ([`Policy::Paper`], mode `adaptive-paper`): the far
//! pass runs when `S > θ` (θ learned per camera, see `learner::paper`) and the frame has far
//! crops ([`decide`] with that policy).

use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use crate::frame::{DepthMap, Detection};
use crate::stages::scene::SceneScores;

/// Weights of the decision score.
pub const W_CURVATURE: f64 = 0.35;
pub const W_DENSITY: f64 = 0.35;
pub const W_VISIBILITY: f64 = 0.20;
pub const W_STABILITY: f64 = 0.10;

/// A near box below this score is a "low-score" box of the near pass (a feature).
pub const LOW_SCORE: f32 = 0.5;

/// The gate's features, in the order of a model's weights. A learned model names its weights by
/// these names (learner documents, the database), so a feature added at the end leaves older
/// models valid: its weight starts at 0.
pub const FEATURES: [&str; 13] = [
    "bias",
    "score",
    "straightness",
    "openness",
    "visibility",
    "stability",
    "far_share",
    "near_small",
    "near_low",
    "near_min_height",
    "recent_yield",
    "crops",
    "crop_area",
];

/// Number of gate features.
pub const N_FEATURES: usize = FEATURES.len();

/// What is known about a frame before its far pass, each in 0..=1.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GateFeatures {
    /// The paper's `S`.
    pub score: f64,
    /// `1 − Sκ`, `1 − Sρ`, `Sv`, `Sh`.
    pub straightness: f64,
    pub openness: f64,
    pub visibility: f64,
    pub stability: f64,
    /// Share of the road-user band's known depth beyond the far distance.
    pub far_share: f64,
    /// Near boxes in the far band below the near detector's reliable height: `1 − e^{−n/2}`.
    pub near_small: f64,
    /// Near boxes in the far band scored below [`LOW_SCORE`]: `1 − e^{−n/2}`.
    pub near_low: f64,
    /// The smallest near box in the far band, as a share of twice the reliable height (1: none).
    pub near_min_height: f64,
    /// The camera's recent far passes that found something (the learner's running share).
    pub recent_yield: f64,
    /// The far crops: `1 − e^{−n/3}` of their number.
    #[serde(default)]
    pub crops: f64,
    /// Their magnified pixels over what the far detector's canvases hold (at most 1).
    #[serde(default)]
    pub crop_area: f64,
}

impl GateFeatures {
    /// The values in [`FEATURES`] order (the bias first).
    pub fn values(&self) -> [f64; N_FEATURES] {
        [
            1.0,
            self.score,
            self.straightness,
            self.openness,
            self.visibility,
            self.stability,
            self.far_share,
            self.near_small,
            self.near_low,
            self.near_min_height,
            self.recent_yield,
            self.crops,
            self.crop_area,
        ]
    }
}

impl GateFeatures {
    /// The features of values in [`FEATURES`] order (the bias, first, is ignored).
    pub fn from_values(v: &[f64; N_FEATURES]) -> GateFeatures {
        GateFeatures {
            score: v[1],
            straightness: v[2],
            openness: v[3],
            visibility: v[4],
            stability: v[5],
            far_share: v[6],
            near_small: v[7],
            near_low: v[8],
            near_min_height: v[9],
            recent_yield: v[10],
            crops: v[11],
            crop_area: v[12],
        }
    }

    /// The features of a map by name (the gRPC record); `None` when it is empty. Names this build
    /// does not know are ignored, missing ones are 0.
    pub fn from_map(m: &std::collections::HashMap<String, f64>) -> Option<GateFeatures> {
        if m.is_empty() {
            return None;
        }
        let mut v = [0.0; N_FEATURES];
        for (i, name) in FEATURES.iter().enumerate().skip(1) {
            v[i] = m.get(*name).copied().unwrap_or(0.0);
        }
        Some(GateFeatures::from_values(&v))
    }
}

/// The near pass's boxes in the far band, for [`GateFeatures`].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct NearInFarBand {
    /// Boxes below the near detector's reliable height.
    pub small: usize,
    /// Boxes scored below [`LOW_SCORE`].
    pub low_score: usize,
    /// The smallest box's height, pixels.
    pub min_height_px: Option<f32>,
    /// The near detector's reliable height in frame pixels.
    pub reliable_px: f32,
}

/// The near boxes whose bottom edge lies in rows `[top, bottom)` — road users standing beyond
/// the far distance — counted: small (below `reliable_px`, the near detector's reliable height in
/// frame pixels), low-score, and the smallest height.
pub fn near_in_far_band(near: &[Detection], top: i32, bottom: i32, reliable_px: f32) -> NearInFarBand {
    let mut out = NearInFarBand {
        reliable_px,
        ..Default::default()
    };
    for d in near {
        let y2 = d.bbox.y2;
        if y2 < top as f32 || y2 >= bottom as f32 {
            continue;
        }
        let h = d.bbox.height();
        if h < reliable_px {
            out.small += 1;
        }
        if d.score < LOW_SCORE {
            out.low_score += 1;
        }
        out.min_height_px = Some(out.min_height_px.map_or(h, |m| m.min(h)));
    }
    out
}

/// The far crops of a frame, as the gate sees them.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FarCrops {
    pub count: usize,
    /// Their pixels once magnified, millions.
    pub mpx: f64,
    /// What the far detector may be fed on the frame, pixels (`pipeline.far_budget` frames of its input).
    pub room_px: f64,
}

impl FarCrops {
    /// The crops of `tiles` against `room_px` pixels of canvas.
    pub fn of(tiles: &[crate::frame::Tile], room_px: f64) -> FarCrops {
        let px: f64 = tiles
            .iter()
            .map(|t| {
                let m = f64::from(t.scale.max(1));
                f64::from(t.width) * m * f64::from(t.height) * m
            })
            .sum();
        FarCrops {
            count: tiles.len(),
            mpx: px / 1e6,
            room_px,
        }
    }
}

/// The gate's features of a frame.
pub fn features(s: &SceneScores, far_share: f64, near: &NearInFarBand, crops: &FarCrops, recent_yield: f64) -> GateFeatures {
    let count = |n: usize| 1.0 - (-(n as f64) / 2.0).exp();
    let min_h = near.min_height_px.map_or(1.0, |h| {
        (f64::from(h) / (2.0 * f64::from(near.reliable_px.max(1.0)))).clamp(0.0, 1.0)
    });
    GateFeatures {
        score: score(s),
        straightness: 1.0 - s.curvature,
        openness: 1.0 - s.density,
        visibility: s.visibility,
        stability: s.stability,
        far_share: far_share.clamp(0.0, 1.0),
        near_small: count(near.small),
        near_low: count(near.low_score),
        near_min_height: min_h,
        recent_yield: recent_yield.clamp(0.0, 1.0),
        crops: 1.0 - (-(crops.count as f64) / 3.0).exp(),
        crop_area: if crops.room_px > 0.0 {
            (crops.mpx * 1e6 / crops.room_px).clamp(0.0, 1.0)
        } else {
            0.0
        },
    }
}

/// The model's log-rate `w·x` is kept within this (an expected yield of at most e⁶ ≈ 403).
pub const MAX_LOG_RATE: f64 = 6.0;

/// The model's inputs of feature values (in [`FEATURES`] order): the bias 1, every feature
/// centred (`x − 0.5`), so the bias weight is the log expected yield of a middling frame and the
/// steps of its learning are not all along one direction.
pub fn inputs(values: &[f64; N_FEATURES]) -> [f64; N_FEATURES] {
    let mut x = *values;
    x[0] = 1.0;
    for v in x.iter_mut().skip(1) {
        *v -= 0.5;
    }
    x
}

/// The expected yield `exp(w·x)` of a model with `weights` (in [`FEATURES`] order; missing ones
/// count 0) on the feature values `values` ([`inputs`] of them).
pub fn expected_yield(weights: &[f64], values: &[f64; N_FEATURES]) -> f64 {
    let z: f64 = weights.iter().zip(inputs(values)).map(|(w, v)| w * v).sum();
    z.clamp(-30.0, MAX_LOG_RATE).exp()
}

/// Which rule gates the far pass: the learned yield model (the default) or the paper's
/// fixed-weight score `S` against a learned threshold θ.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Policy {
    #[default]
    Yield,
    Paper,
}

impl Policy {
    pub const ALL: [Policy; 2] = [Policy::Yield, Policy::Paper];

    pub fn as_str(&self) -> &'static str {
        match self {
            Policy::Yield => "yield",
            Policy::Paper => "paper",
        }
    }

    /// The policy of a name; the error names the allowed ones.
    pub fn parse(s: &str) -> Result<Policy, String> {
        Policy::ALL
            .into_iter()
            .find(|p| p.as_str() == s)
            .ok_or_else(|| format!("unknown gate policy {s:?} (allowed: yield, paper)"))
    }
}

impl std::fmt::Display for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What the camera's learner currently believes (per camera).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DecisionParams {
    /// The rule that decides ([`Policy::Yield`]: the fields below; [`Policy::Paper`]: `theta`,
    /// `explore` and `always`).
    pub policy: Policy,
    /// The paper gate's threshold on `S` (unused by the yield gate).
    pub theta: f64,
    /// The model's weights, in [`FEATURES`] order.
    pub weights: Vec<f64>,
    /// The far pass runs when its expected yield per millisecond reaches this (0: always).
    pub bar_per_ms: f64,
    /// The far path's measured time per far pass, milliseconds (0: not measured yet).
    pub cost_ms: f64,
    /// Its measured time per megapixel of magnified crops (0: not measured yet; then `cost_ms`).
    pub ms_per_mpx: f64,
    /// Run the far pass even when the value is under the bar (an explored frame).
    pub explore: bool,
    /// Run the far pass on every frame with a far field (phase `init`).
    pub always: bool,
    /// The learner's share of recent far passes that found something (a feature).
    pub recent_yield: f64,
    /// Far-field distance, metres (for the record; the pipeline puts in where its far field starts).
    pub far_m: f32,
    /// Tile budget.
    pub max_tiles: usize,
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
    /// The gate's bar in expected far detections on this frame: a frame whose expected yield is
    /// below it is skipped (unless explored); `bar_per_ms · cost_ms`, 0 in init.
    pub threshold: f64,
    pub far_share: f64,
    pub sr_on: bool,
    pub reason: String,
    pub phase: String,
    pub far_distance_m: f64,
    /// The model's expected yield: the far detections the far pass is expected to add.
    #[serde(default)]
    pub expected_yield: f64,
    /// `1 − e^{−expected_yield}`: the chance of at least one (a Poisson count).
    #[serde(default)]
    pub p_yield: f64,
    /// The far path's predicted time on this frame the value was computed with, milliseconds.
    #[serde(default)]
    pub cost_ms: f64,
    /// The far crops' magnified pixels, millions.
    #[serde(default)]
    pub crop_mpx: f64,
    /// `expected_yield / cost_ms`.
    #[serde(default)]
    pub value_per_ms: f64,
    /// The bar the value was compared with.
    #[serde(default)]
    pub bar_per_ms: f64,
    /// The value was under the bar (the frame was skipped, or explored).
    #[serde(default)]
    pub under_bar: bool,
    /// The far pass ran only because the learner explores this frame.
    #[serde(default)]
    pub explore: bool,
    /// The features the model saw (absent in records of older versions).
    #[serde(default)]
    pub features: Option<GateFeatures>,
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

/// The far path's predicted time on a frame with `crops`: the camera's ms per magnified
/// megapixel times theirs, or its mean time per far pass before that is measured (at least 1 ms).
pub fn predicted_cost_ms(crops: &FarCrops, params: &DecisionParams) -> f64 {
    if params.ms_per_mpx > 0.0 && crops.mpx > 0.0 {
        (params.ms_per_mpx * crops.mpx).max(1.0)
    } else {
        params.cost_ms.max(1.0)
    }
}

/// Decides for one frame with its far `crops`, by the rule of `p.policy`.
pub fn decide(s: &SceneScores, f: &GateFeatures, crops: &FarCrops, p: &DecisionParams) -> Decision {
    let d = decide_yield(s, f, crops, p);
    match p.policy {
        Policy::Yield => d,
        Policy::Paper => decide_paper(d, crops, p),
    }
}

/// The yield gate's decision (the learned model against the bar).
fn decide_yield(s: &SceneScores, f: &GateFeatures, crops: &FarCrops, p: &DecisionParams) -> Decision {
    let sc = score(s);
    let expected = expected_yield(&p.weights, &f.values());
    let prob = 1.0 - (-expected).exp();
    let cost = predicted_cost_ms(crops, p);
    let value = expected / cost;
    let bar_e = p.bar_per_ms * cost;
    let far_share = f.far_share;
    let (on, reason) = if crops.count == 0 {
        (false, "no far crops: nothing far to look at".to_string())
    } else if p.always {
        (true, format!("{}: far pass on every frame (expected yield {expected:.2})", p.phase))
    } else if value >= p.bar_per_ms {
        (
            true,
            format!(
                "expected yield {expected:.2} / {cost:.0} ms = {value:.2e}/ms ≥ bar {:.2e}/ms",
                p.bar_per_ms
            ),
        )
    } else if p.explore {
        (
            true,
            format!(
                "explored: {value:.2e}/ms < bar {:.2e}/ms (expected yield {expected:.2} < {bar_e:.2})",
                p.bar_per_ms
            ),
        )
    } else {
        (
            false,
            format!(
                "{value:.2e}/ms < bar {:.2e}/ms (expected yield {expected:.2} < {bar_e:.2})",
                p.bar_per_ms
            ),
        )
    };
    let under_bar = crops.count > 0 && !p.always && value < p.bar_per_ms;
    let explore = on && under_bar;
    Decision {
        score: sc,
        curvature: s.curvature,
        density: s.density,
        visibility: s.visibility,
        stability: s.stability,
        threshold: if p.always { 0.0 } else { bar_e },
        far_share,
        sr_on: on,
        reason,
        phase: p.phase.clone(),
        far_distance_m: f64::from(p.far_m),
        expected_yield: expected,
        p_yield: prob,
        cost_ms: cost,
        crop_mpx: crops.mpx,
        value_per_ms: value,
        bar_per_ms: p.bar_per_ms,
        under_bar,
        explore,
        features: Some(*f),
    }
}

/// The paper's rule: the far pass runs when `S > θ` and the frame has far crops (every frame
/// with crops in `init`; one under θ that the learner explores runs too). The record keeps the
/// yield model's expectation and cost (`yield_gate`'s) beside it, and `threshold` is θ.
fn decide_paper(yield_gate: Decision, crops: &FarCrops, p: &DecisionParams) -> Decision {
    let (sc, theta) = (yield_gate.score, p.theta);
    let (on, reason) = if crops.count == 0 {
        (false, "no far crops: nothing far to look at".to_string())
    } else if p.always {
        (true, format!("{}: far pass on every frame (S {sc:.3})", p.phase))
    } else if sc > theta {
        (true, format!("S {sc:.3} > θ {theta:.3}"))
    } else if p.explore {
        (true, format!("explored: S {sc:.3} ≤ θ {theta:.3}"))
    } else {
        (false, format!("S {sc:.3} ≤ θ {theta:.3}"))
    };
    let under_bar = crops.count > 0 && !p.always && sc <= theta;
    Decision {
        threshold: if p.always { 0.0 } else { theta },
        sr_on: on,
        reason,
        bar_per_ms: 0.0,
        under_bar,
        explore: on && under_bar,
        ..yield_gate
    }
}

/// The features by name (the `features` map of the gRPC decision record).
pub fn feature_map(f: &GateFeatures) -> std::collections::HashMap<String, f64> {
    FEATURES.iter().zip(f.values()).skip(1).map(|(k, v)| (k.to_string(), v)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{BBox, Branch};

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
    fn params(bias: f64) -> DecisionParams {
        let mut weights = vec![0.0; N_FEATURES];
        weights[0] = bias;
        DecisionParams {
            policy: Policy::Yield,
            theta: 0.0,
            weights,
            bar_per_ms: 0.002,
            cost_ms: 100.0,
            ms_per_mpx: 0.0,
            explore: false,
            always: false,
            recent_yield: 0.0,
            far_m: 40.0,
            max_tiles: 6,
            phase: "learn".into(),
        }
    }
    fn f_ones() -> [f64; N_FEATURES] {
        [1.0; N_FEATURES]
    }
    fn feats(s: &SceneScores, far: f64) -> GateFeatures {
        features(s, far, &NearInFarBand::default(), &CROPS, 0.0)
    }
    const CROPS: FarCrops = FarCrops {
        count: 2,
        mpx: 0.2,
        room_px: 1e6,
    };
    const NONE: FarCrops = FarCrops {
        count: 0,
        mpx: 0.0,
        room_px: 1e6,
    };

    #[test]
    fn score_uses_the_paper_weights() {
        let s = scores(0.2, 0.4, 0.8, 0.5);
        assert!((score(&s) - (0.35 * 0.8 + 0.35 * 0.6 + 0.2 * 0.8 + 0.1 * 0.5)).abs() < 1e-12);
        let f = feats(&s, 0.3);
        assert_eq!(f.values()[0], 1.0);
        assert!((f.score - score(&s)).abs() < 1e-12 && (f.straightness - 0.8).abs() < 1e-12);
    }

    #[test]
    fn the_far_pass_runs_where_its_value_reaches_the_bar() {
        let s = scores(0.2, 0.2, 0.8, 0.5);
        // bias ln 2: 2 expected far detections, 2/100 ms ≥ 0.002.
        let d = decide(&s, &feats(&s, 0.3), &CROPS, &params(2f64.ln()));
        assert!(d.sr_on && d.reason.contains("≥ bar"), "{d:?}");
        assert!((d.expected_yield - 2.0).abs() < 1e-12 && (d.p_yield - (1.0 - (-2f64).exp())).abs() < 1e-12);
        assert!((d.threshold - 0.2).abs() < 1e-12, "bar in expected detections: {}", d.threshold);
        // bias −3: 0.05 expected < 0.2: skipped, unless explored, or in init.
        let d = decide(&s, &feats(&s, 0.3), &CROPS, &params(-3.0));
        assert!(!d.sr_on && !d.explore && d.under_bar && d.reason.contains("< bar"), "{d:?}");
        let d = decide(
            &s,
            &feats(&s, 0.3),
            &CROPS,
            &DecisionParams {
                explore: true,
                ..params(-3.0)
            },
        );
        assert!(d.sr_on && d.explore && d.reason.starts_with("explored"), "{d:?}");
        let d = decide(
            &s,
            &feats(&s, 0.3),
            &CROPS,
            &DecisionParams {
                always: true,
                ..params(-3.0)
            },
        );
        assert!(d.sr_on && !d.explore, "{d:?}");
        // No far crops: skipped in every phase.
        let d = decide(
            &s,
            &feats(&s, 0.01),
            &NONE,
            &DecisionParams {
                always: true,
                ..params(2.0)
            },
        );
        // The log-rate is bounded; features enter centred.
        assert!((expected_yield(&[100.0], &f_ones()) - MAX_LOG_RATE.exp()).abs() < 1e-9);
        let mut w = vec![0.0; N_FEATURES];
        w[1] = 2.0;
        assert!((expected_yield(&w, &f_ones()) - 1f64.exp()).abs() < 1e-12);
        assert!(!d.sr_on && !d.under_bar && d.reason.contains("no far crops"), "{d:?}");
        // With a measured ms per megapixel the cost follows the crops: 0.2 Mpx at 100 ms/Mpx is
        // 20 ms, and 0.05 expected detections clear 0.002/ms.
        let d = decide(
            &s,
            &feats(&s, 0.3),
            &CROPS,
            &DecisionParams {
                ms_per_mpx: 100.0,
                ..params(-3.0)
            },
        );
        assert!(
            d.sr_on && (d.cost_ms - 20.0).abs() < 1e-9 && (d.crop_mpx - 0.2).abs() < 1e-12,
            "{d:?}"
        );
        // A cheaper far path clears the same bar with a lower expected yield.
        let d = decide(
            &s,
            &feats(&s, 0.3),
            &CROPS,
            &DecisionParams {
                cost_ms: 10.0,
                ..params(-3.0)
            },
        );
        assert!(d.sr_on, "{d:?}");
    }

    #[test]
    fn the_paper_gate_runs_the_far_pass_where_s_exceeds_theta() {
        let s = scores(0.2, 0.2, 0.8, 0.5);
        let sc = score(&s);
        let paper = |theta: f64| DecisionParams {
            policy: Policy::Paper,
            theta,
            ..params(-3.0)
        };
        // The yield model expects 0.05 detections (it would skip); the paper's rule looks at S only.
        let d = decide(&s, &feats(&s, 0.3), &CROPS, &paper(sc - 0.01));
        assert!(d.sr_on && !d.under_bar && (d.threshold - (sc - 0.01)).abs() < 1e-12, "{d:?}");
        let d = decide(&s, &feats(&s, 0.3), &CROPS, &paper(sc));
        assert!(!d.sr_on && d.under_bar && d.reason.contains("≤ θ"), "{d:?}");
        let d = decide(
            &s,
            &feats(&s, 0.3),
            &CROPS,
            &DecisionParams {
                explore: true,
                ..paper(sc)
            },
        );
        assert!(d.sr_on && d.explore, "{d:?}");
        // Far objects must exist: no far crops, no far pass, whatever S.
        let d = decide(&s, &feats(&s, 0.3), &NONE, &paper(0.0));
        assert!(!d.sr_on && !d.under_bar, "{d:?}");
        assert_eq!(Policy::parse("paper"), Ok(Policy::Paper));
        let e = Policy::parse("papr").unwrap_err();
        assert!(e.contains("\"papr\"") && e.contains("yield, paper"), "{e}");
    }

    #[test]
    fn near_boxes_in_the_far_band_are_counted() {
        let b = |y2: f32, h: f32, score: f32| Detection {
            bbox: BBox::new(100.0, y2 - h, 100.0 + h, y2),
            score,
            class_id: 2,
            class_name: "car".into(),
            distance_m: None,
            branch: Branch::Near,
            track: None,
        };
        // Band rows 150..200, reliable height 32 px.
        let n = near_in_far_band(&[b(180.0, 20.0, 0.9), b(190.0, 40.0, 0.3), b(300.0, 10.0, 0.2)], 150, 200, 32.0);
        assert_eq!((n.small, n.low_score, n.min_height_px), (1, 1, Some(20.0)));
        let f = features(&scores(0.2, 0.2, 0.8, 0.5), 0.3, &n, &CROPS, 0.5);
        assert!((f.near_min_height - 20.0 / 64.0).abs() < 1e-9 && f.near_small > 0.0 && f.recent_yield == 0.5);
        assert!((f.crop_area - 0.2).abs() < 1e-12 && (f.crops - (1.0 - (-2f64 / 3.0).exp())).abs() < 1e-12);
        assert_eq!(
            features(&scores(0.2, 0.2, 0.8, 0.5), 0.3, &NearInFarBand::default(), &CROPS, 0.0).near_min_height,
            1.0
        );
        let tiles = [crate::frame::Tile {
            x: 0,
            y: 0,
            width: 100,
            height: 50,
            scale: 2,
            depth_m: None,
        }];
        assert!((FarCrops::of(&tiles, 1e6).mpx - 0.02).abs() < 1e-12);
    }
}
