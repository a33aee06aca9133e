//! The stable JSON shape of one frame's result, shared by `farsight detect` and `POST /v1/detect`:
//! `{"frame", "mode", "detections": [{"box", "score", "class", "class_id", "distance_m", "branch",
//! "track"?}], "tiles": [{"box", "scale"}], "timings_ms": {...}, "decision"?, "tracks_reset"?,
//! "rectified"?}`, boxes in original left-image pixels — or, where the pair was rectified first
//! (`rectified`: the rectified left camera), in the rectified left image's. `track` (`{"id",
//! "age", "hits", "distance_m", "closing_speed_mps", "time_to_contact_s", "velocity_px_s"}`) is
//! there only for detections on a stream; `tracks_reset` only when a
//! stream's tracks were reset before the frame.

use serde::Serialize;

use crate::frame::{Branch, Detection, Tile, TrackState};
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
    /// The detection's track (streams and sequences only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub track: Option<TrackJson>,
}

/// A detection's track: id, age and hits (frames), filtered distance, closing speed (m/s,
/// positive = nearing), time to contact (s, only while closing).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TrackJson {
    pub id: u64,
    pub age: u32,
    pub hits: u32,
    pub distance_m: Option<f32>,
    pub closing_speed_mps: Option<f32>,
    pub time_to_contact_s: Option<f32>,
    /// The box's velocity, px/s: centre x, centre y, width, height.
    pub velocity_px_s: Option<[f32; 4]>,
}

impl From<&TrackState> for TrackJson {
    fn from(t: &TrackState) -> Self {
        TrackJson {
            id: t.id,
            age: t.age,
            hits: t.hits,
            distance_m: t.distance_m.map(round2),
            closing_speed_mps: t.closing_speed_mps.map(round2),
            time_to_contact_s: t.time_to_contact_s.map(round2),
            velocity_px_s: t.velocity_px_s.map(|v| v.map(round2)),
        }
    }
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
    /// Why the stream's tracks were reset before this frame (`time_backwards`, `time_gap`,
    /// `image_size`); absent when they went on.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tracks_reset: Option<String>,
    /// Present when the pair was rectified before stereo: boxes, tiles and depth are in the
    /// rectified left image, whose camera this is.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rectified: Option<RectifiedJson>,
}

/// The rectified left camera of a rectified pair (pixels, metres).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct RectifiedJson {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub baseline_m: f64,
    pub cx_right: f64,
}

impl From<&crate::frame::Calibration> for RectifiedJson {
    fn from(c: &crate::frame::Calibration) -> Self {
        RectifiedJson {
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
            baseline_m: c.baseline_m,
            cx_right: c.cx_right.unwrap_or(c.cx),
        }
    }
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
                    track: d.track.as_ref().map(TrackJson::from),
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
            tracks_reset: None,
            rectified: None,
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
