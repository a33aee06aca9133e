//! What a run leaves behind: one [`FrameRecord`] per frame and mode, from the pipeline in process
//! (`farsight eval`) or from a `DetectResponse` (`farsight replay`). Every figure, table and chart
//! of the report is computed from these records (and the labels) alone, so reports of separate
//! runs over parts of a sequence can be built again from their records.

use serde::{Deserialize, Serialize};

use crate::frame::{DepthMap, Detection, Tile};
use crate::pipeline::{Mode, StageTimings};

/// Mode `adaptive`: the learner's side of one frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LearnerSample {
    /// `init`, `learn` or `optimize`: the phase the decision was taken in.
    pub phase: String,
    /// The learned threshold θ the decision score was compared with.
    pub threshold: f64,
    /// The learner's share of its recent frames with SR on, this frame included.
    pub activation_ratio: f64,
}

/// `replay --realtime`: when a frame was due (when it was sent, stamped as its capture time) and
/// when its answer came, in seconds after the first frame of the stream was due.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Paced {
    pub due_s: f64,
    pub answered_s: f64,
}

/// One frame's answer, from the pipeline or from a `DetectResponse`. A sharded run keeps its
/// records in `shard.json` (without depth maps) and `report merge` builds the report again from
/// them (`eval/merge.rs`): every field here travels through a sharded run.
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct FrameRecord {
    pub frame_id: String,
    pub width: i32,
    pub height: i32,
    pub stereo: bool,
    pub detections: Vec<Detection>,
    pub tiles: Vec<Tile>,
    pub timings: StageTimings,
    /// Time per frame as the caller saw it, milliseconds: the pipeline call (eval), or the time
    /// between consecutive answers on the stream, transport and decoding included (replay).
    pub client_ms: f64,
    /// The depth map, kept only for frames drawn as overlays (a shard writes it beside
    /// `shard.json` as a float TIFF).
    #[serde(skip)]
    pub depth: Option<DepthMap>,
    /// The frame's time stamp in its sequence (`times.txt`), seconds; `None` outside a sequence.
    pub t_s: Option<f64>,
    /// Mode `adaptive` only.
    pub learner: Option<LearnerSample>,
    /// `replay --realtime` only.
    pub paced: Option<Paced>,
    /// The sidecar answered without processing the frame: why (`arrived_stale`, `queue_wait`,
    /// `superseded`, `no_time`); no detections then, but for a forecast.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skipped: Option<String>,
    /// A skipped frame answered with its stream's tracks forecast to its time: the detections
    /// are forecast boxes (`DetectResponse.forecast`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub forecast: bool,
    /// Tracked objects in this frame's answer: its detections' distinct track ids
    /// ([`tracked_objects`]); `None` where none carries a track (no tracks on the run, separate
    /// scenes, a skipped frame). The timeline draws them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tracks: Option<usize>,
    /// The adaptive decision (mode `adaptive`), for the annotated MCAP output.
    pub decision: Option<crate::stages::decision::Decision>,
    /// The far pass's yield (far detections that are no near duplicates), when a depth-scaled far
    /// pass ran (`dynamic`, `adaptive`).
    #[serde(default)]
    pub far_yield: Option<u32>,
}

/// The distinct track ids among `detections`; `None` when none carries a track.
pub fn tracked_objects(detections: &[Detection]) -> Option<usize> {
    let mut ids: Vec<u64> = detections.iter().filter_map(|d| d.track.as_ref().map(|t| t.id)).collect();
    if ids.is_empty() {
        return None;
    }
    ids.sort_unstable();
    ids.dedup();
    Some(ids.len())
}

/// One track over a run's frames: what `report.md`'s track table shows.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrackRow {
    pub id: u64,
    /// The class of its latest detection.
    pub class_name: String,
    /// Frames it was detected in, the first and the last.
    pub frames: usize,
    pub first_frame: String,
    pub last_frame: String,
    /// Its filtered distance at its first and last detection, metres.
    pub first_distance_m: Option<f32>,
    pub last_distance_m: Option<f32>,
    /// The median of its closing speeds over its detections, m/s (negative: moving away).
    pub median_closing_mps: Option<f32>,
    /// Its least time to contact, seconds.
    pub min_time_to_contact_s: Option<f32>,
}

/// The tracks of a run (detections carrying a track; forecast answers not counted), longest
/// first, then by id.
pub fn track_rows(frames: &[FrameRecord]) -> Vec<TrackRow> {
    let mut by_id: std::collections::BTreeMap<u64, Vec<(&str, &Detection)>> = std::collections::BTreeMap::new();
    for f in frames.iter().filter(|f| !f.forecast) {
        for d in &f.detections {
            if let Some(t) = &d.track {
                by_id.entry(t.id).or_default().push((&f.frame_id, d));
            }
        }
    }
    let mut rows: Vec<TrackRow> = by_id
        .into_iter()
        .filter_map(|(id, seen)| {
            let (first, last) = (seen.first()?, seen.last()?);
            let track = |d: &Detection| d.track;
            let mut closing: Vec<f32> = seen.iter().filter_map(|(_, d)| track(d)?.closing_speed_mps).collect();
            closing.sort_by(f32::total_cmp);
            let median = (!closing.is_empty()).then(|| {
                let n = closing.len();
                if n % 2 == 1 {
                    closing[n / 2]
                } else {
                    (closing[n / 2 - 1] + closing[n / 2]) / 2.0
                }
            });
            Some(TrackRow {
                id,
                class_name: last.1.class_name.clone(),
                frames: seen.len(),
                first_frame: first.0.to_string(),
                last_frame: last.0.to_string(),
                first_distance_m: track(first.1).and_then(|t| t.distance_m),
                last_distance_m: track(last.1).and_then(|t| t.distance_m),
                median_closing_mps: median,
                min_time_to_contact_s: seen.iter().filter_map(|(_, d)| track(d)?.time_to_contact_s).reduce(f32::min),
            })
        })
        .collect();
    rows.sort_by(|a, b| b.frames.cmp(&a.frames).then(a.id.cmp(&b.id)));
    rows
}

impl FrameRecord {
    /// Pixels of the frame that went through SR (the full frame for `full-sr`).
    pub fn sr_pixels(&self) -> i64 {
        self.tiles.iter().map(Tile::area).sum()
    }
    /// SR ran on this frame (as `farsight_sr_activations_total` counts it: at least one tile).
    pub fn sr_on(&self) -> bool {
        !self.tiles.is_empty()
    }
}

/// One mode's records over the frames, in order.
#[derive(Debug, Serialize, Deserialize)]
pub struct ModeRun {
    pub mode: Mode,
    /// Every frame answered as fast as the sidecar or the pipeline goes (the offline run).
    pub frames: Vec<FrameRecord>,
    /// `replay --realtime`: the same frames sent at the pace of their time stamps (the streaming
    /// run, evaluated against `frames`: module `streaming`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub streamed: Option<Vec<FrameRecord>>,
}

impl ModeRun {
    /// An offline run.
    pub fn new(mode: Mode, frames: Vec<FrameRecord>) -> Self {
        ModeRun {
            mode,
            frames,
            streamed: None,
        }
    }
}
