//! A synthetic camera for `farsight soak-learner` (the learner database under a long stream of
//! frames) and for the learner's tests: frames whose far pass finds something by a known rule,
//! so what the learner should learn is known.
//!
//! Each frame holds a far object with probability [`SyntheticCamera::object_share`]. With one,
//! the near pass sees a small box in the far band (feature `near_small`) with probability 0.95;
//! without one, with probability 0.1. Every frame has 1–3 far crops of 0.1–0.4 magnified
//! megapixels; the far pass, when it runs, finds the object (a yield of 1) and costs 400 ms per
//! megapixel. Every other feature is noise. A learner that skips the frames without
//! a small near box loses about 5 % of the yield and saves most far passes.

use crate::frame::{BBox, Branch, Detection};
use crate::stages::decision::{self, Decision, DecisionParams, FarCrops, NearInFarBand};
use crate::stages::scene::{self, SceneScores};

/// A deterministic synthetic camera (xorshift64 from a seed).
#[derive(Debug, Clone)]
pub struct SyntheticCamera {
    state: u64,
    /// Share of frames with a far object.
    pub object_share: f64,
}

/// One synthetic frame: its decision and what the pipeline would report.
#[derive(Debug, Clone)]
pub struct SyntheticFrame {
    pub decision: Decision,
    pub far_ms: f64,
    /// `Some` when the far pass ran.
    pub far_yield: Option<Vec<Detection>>,
    pub detections: Vec<Detection>,
    /// The frame held a far object (whether or not the far pass ran).
    pub object: bool,
}

impl SyntheticFrame {
    /// As the learner takes it.
    pub fn outcome(&self) -> super::FrameOutcome<'_> {
        super::FrameOutcome {
            decision: &self.decision,
            far_ms: self.far_ms,
            far_yield: self.far_yield.as_deref(),
            detections: &self.detections,
        }
    }
}

impl SyntheticCamera {
    pub fn new(seed: u64) -> Self {
        Self {
            state: seed | 1,
            object_share: 0.3,
        }
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        let mut x = self.state;
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        self.state = x;
        (x >> 11) as f64 / (1u64 << 53) as f64
    }

    /// The next frame, decided with `params` and the camera's `recent` decisions.
    pub fn frame(&mut self, params: &DecisionParams, recent: &[bool]) -> SyntheticFrame {
        let object = self.uniform() < self.object_share;
        let small = self.uniform() < if object { 0.95 } else { 0.1 };
        let s = SceneScores {
            curvature: 0.5 * self.uniform(),
            density: 0.5 * self.uniform(),
            visibility: 0.5 + 0.5 * self.uniform(),
            stability: scene::stability(recent),
            lane_segments: 0,
            vp_spread: 0.0,
            lane_angle_change_deg: 0.0,
            contrast: 0.0,
            brightness: 0.0,
            haze: 0.0,
            valid_depth_share: 0.0,
        };
        let far_share = 0.1 + 0.5 * self.uniform();
        let near = NearInFarBand {
            small: usize::from(small),
            low_score: usize::from(self.uniform() < 0.3),
            min_height_px: small.then_some(20.0),
            reliable_px: 32.0,
        };
        let crops = FarCrops {
            count: 1 + (3.0 * self.uniform()) as usize,
            mpx: 0.1 + 0.3 * self.uniform(),
            room_px: 2.0 * 1248.0 * 384.0,
        };
        let features = decision::features(&s, far_share, &near, &crops, params.recent_yield);
        let d = decision::decide(&s, &features, &crops, params);
        let far_ms = if d.sr_on { 400.0 * crops.mpx } else { 0.0 };
        // A far car 20 px tall somewhere along the horizon: frames are unrelated (no sequence).
        let x = (100.0 + 1000.0 * self.uniform()) as f32;
        let far_box = Detection {
            bbox: BBox::new(x, 170.0, x + 30.0, 190.0),
            score: 0.6,
            class_id: 2,
            class_name: "car".into(),
            distance_m: Some(60.0),
            branch: Branch::Far,
            track: None,
        };
        let far_yield = d.sr_on.then(|| if object { vec![far_box.clone()] } else { Vec::new() });
        let detections = far_yield.clone().unwrap_or_default();
        SyntheticFrame {
            decision: d,
            far_ms,
            far_yield,
            detections,
            object,
        }
    }
}
