//! The stable JSON shape of one frame's result, shared by `farsight detect` and `POST /v1/detect`:
//! `{"frame", "mode", "detections": [{"box", "score", "class", "class_id", "distance_m", "branch"}],
//! "tiles": [{"box", "scale"}], "timings_ms": {...}}`, boxes in original left-image pixels.

use serde::Serialize;

use crate::frame::{Branch, Detection, Tile};
use crate::pipeline::{FrameResult, StageTimings};

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct DetectionJson {
    #[serde(rename = "box")]
    pub bbox: [f32; 4],
    pub score: f32,
    pub class: String,
    pub class_id: u32,
    pub distance_m: Option<f32>,
    pub branch: Branch,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TileJson {
    #[serde(rename = "box")]
    pub bbox: [i32; 4],
    pub scale: u32,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct FrameJson {
    pub frame: String,
    pub mode: String,
    pub detections: Vec<DetectionJson>,
    pub tiles: Vec<TileJson>,
    pub timings_ms: StageTimings,
    /// The adaptive decision record (mode `adaptive` only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub decision: Option<crate::stages::decision::Decision>,
}

fn round2(v: f32) -> f32 {
    (v * 100.0).round() / 100.0
}

impl FrameJson {
    /// The JSON of one frame's detections and tiles (boxes to 0.01 px, scores to 1e-4).
    pub fn from_parts(
        frame: &str,
        mode: &str,
        detections: &[Detection],
        tiles: &[Tile],
        timings: &StageTimings,
        decision: Option<&crate::stages::decision::Decision>,
    ) -> Self {
        FrameJson {
            frame: frame.into(),
            mode: mode.into(),
            detections: detections
                .iter()
                .map(|d| DetectionJson {
                    bbox: d.bbox.to_array().map(round2),
                    score: (d.score * 10_000.0).round() / 10_000.0,
                    class: d.class_name.clone(),
                    class_id: d.class_id,
                    distance_m: d.distance_m.map(round2),
                    branch: d.branch,
                })
                .collect(),
            tiles: tiles
                .iter()
                .map(|t| TileJson {
                    bbox: [t.x, t.y, t.x + t.width, t.y + t.height],
                    scale: t.scale,
                })
                .collect(),
            timings_ms: timings.clone(),
            decision: decision.cloned(),
        }
    }
}

impl From<&FrameResult> for FrameJson {
    fn from(r: &FrameResult) -> Self {
        FrameJson::from_parts(
            &r.frame_id,
            r.mode.as_str(),
            &r.detections,
            &r.tiles,
            &r.timings,
            r.decision.as_ref(),
        )
    }
}

/// A fixed-width table of the detections, for `--format table`.
pub fn table(j: &FrameJson) -> String {
    let mut s = format!(
        "frame {}  mode {}  {} detections  {} tiles  total {:.1} ms\n",
        j.frame,
        j.mode,
        j.detections.len(),
        j.tiles.len(),
        j.timings_ms.total
    );
    s.push_str(&format!(
        "{:<12} {:>6} {:>8} {:>6}  {:>32}\n",
        "class", "score", "dist_m", "branch", "box"
    ));
    for d in &j.detections {
        let dist = d.distance_m.map_or("-".to_string(), |v| format!("{v:.1}"));
        s.push_str(&format!(
            "{:<12} {:>6.3} {:>8} {:>6}  [{:>7.1},{:>6.1},{:>7.1},{:>6.1}]\n",
            d.class,
            d.score,
            dist,
            d.branch.as_str(),
            d.bbox[0],
            d.bbox[1],
            d.bbox[2],
            d.bbox[3]
        ));
    }
    let t = &j.timings_ms;
    s.push_str(&format!(
        "timings ms: stereo {:.1}  tiling {:.1}  sr {:.1}  near {:.1}  far {:.1}  fusion {:.1}  total {:.1}\n",
        t.stereo, t.tiling, t.sr, t.near, t.far, t.fusion, t.total
    ));
    s
}
