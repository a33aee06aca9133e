//! Tracks across the frames of one camera: every detection gets the id of the track that follows
//! its object, the track's age, its filtered distance, its closing speed and its time to contact.
//!
//! SORT (Bewley et al., ICIP 2016) with the frames' time stamps:
//! - each track's box (centre x, centre y, width, height) is a constant-velocity Kalman filter per
//!   coordinate. SORT's covariances are diagonal, so its joint filter splits exactly into these
//!   2-state filters; here they run on seconds, not frame counts, with the continuous
//!   white-noise-acceleration model (`Q = q·[[dt³/3, dt²/2], [dt²/2, dt]]`);
//! - the tracks, predicted to the frame's time, are matched to its detections by IoU with an optimal
//!   assignment (Kuhn–Munkres, the `pathfinding` crate), solved per group of overlapping candidates so
//!   that a frame with many separate objects stays linear. Only boxes of one class group match, and
//!   not where the detection's distance disagrees with the track's by more than
//!   `distance_gate_sigma` standard deviations (and 30 %);
//! - the distance is one more constant-velocity filter on the stereo distance, with the stereo error
//!   `σ_Z = Z²·σ_d / (f·b)` as its measurement noise. Closing speed = `−dZ/dt` (positive when the
//!   object comes nearer); time to contact = `Z / closing speed` while it closes faster than
//!   `min_closing_speed_mps`.
//!
//! Bounded: at most `max_tracks` tracks (the highest-scoring detections of a frame get them first;
//! a full tracker gives room by dropping its longest-missed track), each dropped after
//! `max_missed_frames` frames without a match. Time stamps going backwards, a gap longer than
//! `max_gap_s` or a change of image size reset the tracker ([`Reset`]): its tracks end, and ids go
//! on counting, so no id is ever given twice by one tracker.
//!
//! The tracker also answers what the next frame needs before its detections exist:
//! [`Tracker::predict`] gives every track's box and distance at a time (the far pass can crop
//! around them), and [`Tracker::tracks`] the per-track state (features for the SR gate).

use pathfinding::prelude::{kuhn_munkres, Matrix};
use serde::{Deserialize, Serialize};

use crate::frame::{BBox, Branch, Detection, TrackState};

/// The `[track]` section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackConfig {
    /// Keep tracks on every stream (DetectStream, Detect with a stream_id, eval/replay over a
    /// sequence or a recording).
    pub enabled: bool,
    /// Open tracks per camera at most.
    pub max_tracks: usize,
    /// A track not matched for more than this many frames in a row ends.
    pub max_missed_frames: u32,
    /// A gap between consecutive frames longer than this (seconds) resets the tracks.
    pub max_gap_s: f64,
    /// Frames without a time stamp are taken to follow the previous one at this rate (Hz).
    pub frame_rate_hz: f64,
    /// Least IoU of a track's predicted box and a detection for a match.
    pub min_iou: f32,
    /// The detectors' boxes scored from this up to their `conf_threshold` are candidates: a
    /// track that no detection matched is matched to them in a second round (ByteTrack), so a
    /// small far object whose score dips keeps its track; they never start one (0 = off).
    pub candidate_score: f32,
    /// Classes that name one kind of object and may follow each other on one track; any other
    /// class only matches itself.
    pub class_groups: Vec<Vec<String>>,
    /// Measurement noise of a box coordinate, as a share of the box's width (x, width) or height
    /// (y, height); at least 1 px.
    pub box_noise: f64,
    /// Process noise of the box filters: a coordinate's acceleration, box sizes per s².
    pub box_accel: f64,
    /// Disparity noise of the stereo distances, pixels: `σ_Z = Z²·σ_d / (f·b)`.
    pub disparity_sigma_px: f64,
    /// Process noise of the distance filter: the acceleration of the distance, m/s².
    pub distance_accel_mps2: f64,
    /// A detection whose distance lies more than this many standard deviations (and more than 30 %)
    /// from the track's predicted distance does not match it.
    pub distance_gate_sigma: f64,
    /// Time to contact is given only while the track closes at least this fast, m/s.
    pub min_closing_speed_mps: f64,
    /// Closing speed (and time to contact) are given only once the filter's standard deviation of
    /// the speed is at most this, m/s: no speed is made up from a few noisy far distances.
    pub max_speed_sigma_mps: f64,
    /// Relative standard deviation of the distance of a box cut by the image's left or right edge
    /// (within 1 % of the width of it: it holds only part of the object, so its median depth is
    /// biased).
    pub edge_distance_noise: f64,
}

impl Default for TrackConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            max_tracks: 256,
            max_missed_frames: 5,
            max_gap_s: 1.0,
            frame_rate_hz: 10.0,
            min_iou: 0.1,
            candidate_score: 0.1,
            class_groups: vec![vec!["car".into(), "truck".into(), "bus".into()]],
            box_noise: 0.05,
            box_accel: 4.0,
            disparity_sigma_px: 0.5,
            distance_accel_mps2: 3.0,
            distance_gate_sigma: 5.0,
            min_closing_speed_mps: 0.5,
            max_speed_sigma_mps: 5.0,
            edge_distance_noise: 0.2,
        }
    }
}

/// Least IoU of an unmatched track's predicted box with a low-score candidate in the second
/// association round ([`Tracker::update_with`]): ByteTrack's second round's 0.5, stricter than
/// the first (`track.min_iou`), since a weak box beside a tracked object may be its neighbour.
pub const CANDIDATE_MIN_IOU: f32 = 0.5;

/// Most open tracks a configuration may ask for (the assignment is cubic in the group size).
pub const MAX_TRACKS_LIMIT: usize = 4096;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TrackError {
    #[error("track.{field}: {detail}")]
    Config { field: &'static str, detail: String },
    #[error("{field}: the frame's time stamp {value} s is not a finite number")]
    Time { field: &'static str, value: f64 },
}

impl TrackConfig {
    /// Checks every key; errors name it.
    pub fn validate(&self) -> Result<(), TrackError> {
        let bad = |field: &'static str, detail: String| Err(TrackError::Config { field, detail });
        if !(1..=MAX_TRACKS_LIMIT).contains(&self.max_tracks) {
            return bad("max_tracks", format!("{} is not within 1..={MAX_TRACKS_LIMIT}", self.max_tracks));
        }
        if self.max_missed_frames > 1000 {
            return bad("max_missed_frames", format!("{} is more than 1000", self.max_missed_frames));
        }
        for (field, v, max) in [
            ("max_gap_s", self.max_gap_s, 3600.0),
            ("frame_rate_hz", self.frame_rate_hz, 10_000.0),
            ("box_noise", self.box_noise, 10.0),
            ("box_accel", self.box_accel, 1e4),
            ("disparity_sigma_px", self.disparity_sigma_px, 100.0),
            ("distance_accel_mps2", self.distance_accel_mps2, 1e4),
            ("distance_gate_sigma", self.distance_gate_sigma, 1e3),
            ("max_speed_sigma_mps", self.max_speed_sigma_mps, 1e4),
            ("edge_distance_noise", self.edge_distance_noise, 10.0),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= max) {
                return bad(field, format!("{v} is not within (0, {max}]"));
            }
        }
        if !(self.min_iou.is_finite() && self.min_iou > 0.0 && self.min_iou <= 1.0) {
            return bad("min_iou", format!("{} is not within (0, 1]", self.min_iou));
        }
        if !(self.candidate_score.is_finite() && (0.0..=1.0).contains(&self.candidate_score)) {
            return bad(
                "candidate_score",
                format!("{} is not within [0, 1] (0 = off)", self.candidate_score),
            );
        }
        if !(self.min_closing_speed_mps.is_finite() && self.min_closing_speed_mps >= 0.0) {
            return bad(
                "min_closing_speed_mps",
                format!("{} is not a speed ≥ 0", self.min_closing_speed_mps),
            );
        }
        let mut seen = std::collections::HashSet::new();
        for name in self.class_groups.iter().flatten() {
            if !seen.insert(name.as_str()) {
                return bad("class_groups", format!("{name:?} is in more than one group"));
            }
        }
        Ok(())
    }

    /// The group a class belongs to: its index among `class_groups`, or `None` (the class only
    /// matches itself).
    fn group_of(&self, class: &str) -> Option<usize> {
        self.class_groups.iter().position(|g| g.iter().any(|c| c == class))
    }
}

/// A constant-velocity Kalman filter of one coordinate: position `x`, velocity `v` (per second)
/// and their covariance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cv {
    pub x: f64,
    pub v: f64,
    p00: f64,
    p01: f64,
    p11: f64,
}

impl Cv {
    /// A filter at `x` (variance `var_x`), its velocity unknown (variance `var_v`) around 0.
    pub fn new(x: f64, var_x: f64, var_v: f64) -> Self {
        Self {
            x,
            v: 0.0,
            p00: var_x,
            p01: 0.0,
            p11: var_v,
        }
    }

    /// Moves the state `dt` seconds on; `q` is the acceleration's spectral density (units²/s³).
    pub fn predict(&mut self, dt: f64, q: f64) {
        let dt = dt.max(0.0);
        self.x += self.v * dt;
        let (dt2, dt3) = (dt * dt, dt * dt * dt);
        let p00 = self.p00 + 2.0 * dt * self.p01 + dt2 * self.p11 + q * dt3 / 3.0;
        let p01 = self.p01 + dt * self.p11 + q * dt2 / 2.0;
        let p11 = self.p11 + q * dt;
        (self.p00, self.p01, self.p11) = (p00, p01, p11);
    }

    /// Takes in a measurement `z` of the position with variance `r`.
    pub fn update(&mut self, z: f64, r: f64) {
        let s = self.p00 + r;
        if !(s.is_finite() && s > 0.0 && z.is_finite()) {
            return;
        }
        let (k0, k1) = (self.p00 / s, self.p01 / s);
        let y = z - self.x;
        self.x += k0 * y;
        self.v += k1 * y;
        let (p00, p01, p11) = (self.p00, self.p01, self.p11);
        self.p00 = (1.0 - k0) * p00;
        self.p01 = (1.0 - k0) * p01;
        self.p11 = p11 - k1 * p01;
    }

    /// Variance of the position.
    pub fn var_x(&self) -> f64 {
        self.p00
    }
    /// Variance of the velocity.
    pub fn var_v(&self) -> f64 {
        self.p11
    }
}

/// Why the tracker started again before a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reset {
    /// The frame's time stamp lies before the previous frame's.
    TimeBackwards,
    /// More than `track.max_gap_s` since the previous frame.
    TimeGap,
    /// The image size changed.
    ImageSize,
}

impl Reset {
    /// The name in responses and logs.
    pub fn as_str(&self) -> &'static str {
        match self {
            Reset::TimeBackwards => "time_backwards",
            Reset::TimeGap => "time_gap",
            Reset::ImageSize => "image_size",
        }
    }
}

/// What the tracker needs to know of a frame beside its detections.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameGeometry {
    pub width: i32,
    pub height: i32,
    /// `f·b` of the stereo pair (pixel·metres), for the distance noise; 0 = unknown.
    pub focal_baseline: f64,
}

/// What one [`Tracker::update`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Update {
    /// The frame's time on the tracker's clock, seconds.
    pub t_s: f64,
    /// Set when the tracks were reset before this frame.
    pub reset: Option<Reset>,
    /// Detections left without a track (all `max_tracks` taken, or a box that is not a box).
    pub untracked: usize,
    /// Open tracks after the frame.
    pub tracks: usize,
}

/// A track's state as others may read it: the SR gate's features, the far pass's predictions.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackView {
    pub id: u64,
    pub class_name: String,
    pub class_id: u32,
    /// The branch of its latest detection.
    pub branch: Branch,
    /// The filtered box at [`TrackView::t_s`] (the prediction for a missed track).
    pub bbox: BBox,
    /// Velocity of the box centre, pixels per second.
    pub velocity_px_s: [f32; 2],
    /// Filtered distance, metres.
    pub distance_m: Option<f32>,
    pub closing_speed_mps: Option<f32>,
    pub time_to_contact_s: Option<f32>,
    /// Frames since the track began; frames it was detected in; frames since its last detection.
    pub age: u32,
    pub hits: u32,
    pub missed: u32,
    /// The time the state holds for, seconds on the tracker's clock.
    pub t_s: f64,
}

#[derive(Debug, Clone)]
struct Track {
    id: u64,
    class_name: String,
    class_id: u32,
    group: Option<usize>,
    branch: Branch,
    cx: Cv,
    cy: Cv,
    w: Cv,
    h: Cv,
    dist: Option<Cv>,
    dist_updates: u32,
    age: u32,
    hits: u32,
    missed: u32,
    /// The score of its latest detection.
    score: f32,
}

/// A box as `(cx, cy, w, h)`.
fn centre(b: &BBox) -> [f64; 4] {
    let (x1, y1, x2, y2) = (f64::from(b.x1), f64::from(b.y1), f64::from(b.x2), f64::from(b.y2));
    [(x1 + x2) / 2.0, (y1 + y2) / 2.0, x2 - x1, y2 - y1]
}

fn valid_box(b: &BBox) -> bool {
    b.to_array().iter().all(|v| v.is_finite()) && b.x2 > b.x1 && b.y2 > b.y1
}

impl Track {
    fn bbox(&self) -> BBox {
        self.bbox_after(0.0)
    }

    /// The box `dt` seconds after the filters' time.
    fn bbox_after(&self, dt: f64) -> BBox {
        let at = |c: &Cv| c.x + c.v * dt;
        let (cx, cy) = (at(&self.cx), at(&self.cy));
        let (w, h) = (at(&self.w).max(1.0), at(&self.h).max(1.0));
        BBox::new(
            (cx - w / 2.0) as f32,
            (cy - h / 2.0) as f32,
            (cx + w / 2.0) as f32,
            (cy + h / 2.0) as f32,
        )
    }

    /// The closing speed, once two distances were measured and the filter is sure enough of it.
    fn closing(&self, cfg: &TrackConfig) -> Option<f64> {
        let d = self.dist.filter(|_| self.dist_updates >= 2)?;
        (d.var_v().sqrt() <= cfg.max_speed_sigma_mps).then_some(-d.v)
    }

    fn state(&self, cfg: &TrackConfig) -> TrackState {
        let closing = self.closing(cfg);
        let distance = self.dist.map(|d| d.x.max(0.0));
        let ttc = match (distance, closing) {
            (Some(z), Some(c)) if c >= cfg.min_closing_speed_mps && c > 0.0 => Some(z / c),
            _ => None,
        };
        let v = [self.cx.v, self.cy.v, self.w.v, self.h.v].map(|v| v as f32);
        TrackState {
            id: self.id,
            age: self.age,
            hits: self.hits,
            distance_m: finite(distance),
            closing_speed_mps: finite(closing),
            time_to_contact_s: finite(ttc),
            velocity_px_s: v.iter().all(|x| x.is_finite()).then_some(v),
        }
    }
}

/// `v` as an `f32`, or `None` where it is not a finite one.
fn finite(v: Option<f64>) -> Option<f32> {
    v.map(|x| x as f32).filter(|x| x.is_finite())
}

/// Distances beyond this (metres) are taken as unknown: no stereo pair measures them.
pub const MAX_DISTANCE_M: f32 = 10_000.0;

/// A detection's distance when it is one: finite, positive, at most [`MAX_DISTANCE_M`].
fn distance_of(d: &Detection) -> Option<f64> {
    d.distance_m
        .filter(|z| z.is_finite() && *z > 0.0 && *z <= MAX_DISTANCE_M)
        .map(f64::from)
}

/// The tracks of one camera.
#[derive(Debug, Clone)]
pub struct Tracker {
    cfg: TrackConfig,
    tracks: Vec<Track>,
    next_id: u64,
    /// The latest tracked frame's time (the filters' time).
    last_t: Option<f64>,
    /// The latest frame's time, tracked or skipped ([`Tracker::skipped`]): what a gap is
    /// measured from.
    last_seen_t: Option<f64>,
    size: Option<(i32, i32)>,
    frames: u64,
}

/// Measurement variance of a box coordinate of extent `size` px.
fn box_var(cfg: &TrackConfig, size: f64) -> f64 {
    let s = (cfg.box_noise * size).max(1.0);
    s * s
}

/// A box within this share of the image width (and at least 2 px) of the image's left or right
/// edge is taken to be cut by it (detectors place a cut box's edge a few pixels inside the image).
const EDGE_SHARE: f32 = 0.01;

/// Measurement variance of a stereo distance `z` (metres) of a box: the stereo error, or for a box
/// cut by the image's left or right edge at least `edge_distance_noise · z`.
fn dist_var(cfg: &TrackConfig, z: f64, b: &BBox, g: &FrameGeometry) -> f64 {
    let fb = g.focal_baseline;
    let mut s = if fb.is_finite() && fb > 0.0 {
        z * z * cfg.disparity_sigma_px / fb
    } else {
        0.1 * z
    };
    let edge = (EDGE_SHARE * g.width as f32).max(2.0);
    if b.x1 <= edge || b.x2 >= g.width as f32 - edge {
        s = s.max(cfg.edge_distance_noise * z);
    }
    let s = s.max(0.05);
    s * s
}

/// Union-find root with path halving.
fn root(parent: &mut [usize], mut i: usize) -> usize {
    while parent[i] != i {
        parent[i] = parent[parent[i]];
        i = parent[i];
    }
    i
}

impl Tracker {
    /// A tracker with no tracks; `cfg` should have passed [`TrackConfig::validate`].
    pub fn new(cfg: &TrackConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            tracks: Vec::new(),
            next_id: 1,
            last_t: None,
            last_seen_t: None,
            size: None,
            frames: 0,
        }
    }

    pub fn config(&self) -> &TrackConfig {
        &self.cfg
    }

    /// Open tracks.
    pub fn len(&self) -> usize {
        self.tracks.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tracks.is_empty()
    }

    /// Frames tracked since the tracker began (resets do not restart the count): a frame's place
    /// in its stream.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// The time of the latest frame, seconds on the tracker's clock.
    pub fn last_time(&self) -> Option<f64> {
        self.last_t
    }

    /// When the next frame is expected: one frame interval (`1 / frame_rate_hz`) after the latest.
    pub fn next_time(&self) -> Option<f64> {
        self.last_t.map(|t| t + 1.0 / self.cfg.frame_rate_hz)
    }

    /// Ends every track; ids go on counting.
    pub fn reset(&mut self) {
        self.tracks.clear();
        self.last_t = None;
        self.last_seen_t = None;
        self.size = None;
    }

    /// The time a frame at `time_s` (`None`: one interval after the latest frame) is taken at, and
    /// whether it would reset the tracks (its time goes back, or leaves a gap over `max_gap_s`
    /// after the latest frame, tracked or skipped).
    fn frame_time(&self, time_s: Option<f64>) -> (f64, Option<Reset>) {
        let seen = self.last_seen_t.or(self.last_t);
        match (time_s, seen) {
            (Some(t), Some(last)) if t < last => (t, Some(Reset::TimeBackwards)),
            (Some(t), Some(last)) if t - last > self.cfg.max_gap_s => (t, Some(Reset::TimeGap)),
            (Some(t), _) => (t, None),
            (None, Some(last)) => (last + 1.0 / self.cfg.frame_rate_hz, None),
            (None, None) => (0.0, None),
        }
    }

    /// A frame of the stream that was not tracked (skipped: not processed): its time counts for
    /// the gap a later frame is measured from, so a stream that skips frames under load keeps
    /// its tracks; the tracks are neither predicted nor counted as missed for it. A time that
    /// would reset the tracks is ignored (the next tracked frame resets them).
    pub fn skipped(&mut self, time_s: Option<f64>) {
        if self.last_t.is_none() {
            return;
        }
        if let (t, None) = self.frame_time(time_s) {
            if t.is_finite() {
                self.last_seen_t = Some(t);
            }
        }
    }

    /// The tracks' forecast for a frame of the stream at `time_s` that is not processed: each
    /// confirmed track (detected in at least two frames) predicted to that time, as a detection
    /// with the track's class, branch, latest score and state; boxes that left the image are
    /// dropped. `None` where the frame would reset the tracks, or before any frame: no forecast
    /// is ever made across a reset.
    pub fn forecast(&self, time_s: Option<f64>) -> Option<Vec<Detection>> {
        let last = self.last_t?;
        let (w, h) = self.size?;
        let (t, reset) = self.frame_time(time_s);
        if reset.is_some() || !t.is_finite() {
            return None;
        }
        let dt = (t - last).max(0.0);
        let image = BBox::new(0.0, 0.0, w as f32, h as f32);
        Some(
            self.tracks
                .iter()
                .filter(|tr| tr.hits >= 2)
                .filter_map(|tr| {
                    let mut moved = tr.clone();
                    Self::predict_track(&self.cfg, &mut moved, dt);
                    let b = moved.bbox();
                    let inside = b.intersection(&image);
                    (valid_box(&b) && inside >= 0.5 * b.area()).then(|| Detection {
                        bbox: BBox::new(b.x1.max(0.0), b.y1.max(0.0), b.x2.min(w as f32), b.y2.min(h as f32)),
                        score: tr.score,
                        class_id: tr.class_id,
                        class_name: tr.class_name.clone(),
                        distance_m: moved.dist.map(|d| d.x.max(0.0) as f32).filter(|z| z.is_finite()),
                        branch: tr.branch,
                        track: Some(moved.state(&self.cfg)),
                    })
                })
                .collect(),
        )
    }

    fn new_track(&mut self, d: &Detection, g: &FrameGeometry) -> Track {
        let [cx, cy, w, h] = centre(&d.bbox);
        let cfg = &self.cfg;
        // Unknown velocity: a few box sizes per second either way.
        let vw = (2.0 * w).powi(2);
        let vh = (2.0 * h).powi(2);
        let dist = distance_of(d).map(|z| Cv::new(z, dist_var(cfg, z, &d.bbox, g), 30.0f64.powi(2)));
        let id = self.next_id;
        self.next_id += 1;
        Track {
            id,
            class_name: d.class_name.clone(),
            class_id: d.class_id,
            group: cfg.group_of(&d.class_name),
            branch: d.branch,
            cx: Cv::new(cx, box_var(cfg, w), vw),
            cy: Cv::new(cy, box_var(cfg, h), vh),
            w: Cv::new(w, box_var(cfg, w), vw),
            h: Cv::new(h, box_var(cfg, h), vh),
            dist_updates: u32::from(dist.is_some()),
            dist,
            age: 1,
            hits: 1,
            missed: 0,
            score: d.score,
        }
    }

    fn predict_track(cfg: &TrackConfig, t: &mut Track, dt: f64) {
        let (w, h) = (t.w.x.max(1.0), t.h.x.max(1.0));
        t.cx.predict(dt, (cfg.box_accel * w).powi(2));
        t.w.predict(dt, (cfg.box_accel * w).powi(2));
        t.cy.predict(dt, (cfg.box_accel * h).powi(2));
        t.h.predict(dt, (cfg.box_accel * h).powi(2));
        if let Some(d) = &mut t.dist {
            d.predict(dt, cfg.distance_accel_mps2.powi(2));
        }
    }

    fn correct(cfg: &TrackConfig, t: &mut Track, d: &Detection, g: &FrameGeometry) {
        let [cx, cy, w, h] = centre(&d.bbox);
        t.cx.update(cx, box_var(cfg, w));
        t.cy.update(cy, box_var(cfg, h));
        t.w.update(w, box_var(cfg, w));
        t.h.update(h, box_var(cfg, h));
        if let Some(z) = distance_of(d) {
            match &mut t.dist {
                Some(f) => {
                    f.update(z, dist_var(cfg, z, &d.bbox, g));
                    t.dist_updates += 1;
                }
                None => {
                    t.dist = Some(Cv::new(z, dist_var(cfg, z, &d.bbox, g), 30.0f64.powi(2)));
                    t.dist_updates = 1;
                }
            }
        }
        t.class_name.clone_from(&d.class_name);
        t.class_id = d.class_id;
        t.group = cfg.group_of(&d.class_name);
        t.branch = d.branch;
        t.hits = t.hits.saturating_add(1);
        t.missed = 0;
        t.score = d.score;
    }

    /// Whether a track and a detection may be one object: same class (group), distances that
    /// agree. Returns the IoU of the track's predicted box and the detection's when they may.
    fn affinity(&self, t: &Track, d: &Detection, group: Option<usize>, g: &FrameGeometry) -> Option<f32> {
        let same = match (t.group, group) {
            (Some(a), Some(b)) => a == b,
            (None, None) => t.class_name == d.class_name,
            _ => false,
        };
        if !same {
            return None;
        }
        let iou = t.bbox().iou(&d.bbox);
        if iou.is_nan() || iou < self.cfg.min_iou {
            return None;
        }
        if let (Some(f), Some(z)) = (&t.dist, distance_of(d)) {
            let s = (f.var_x() + dist_var(&self.cfg, z, &d.bbox, g)).sqrt();
            let off = (z - f.x).abs();
            if off > self.cfg.distance_gate_sigma * s && off > 0.3 * f.x.abs() {
                return None;
            }
        }
        Some(iou)
    }

    /// Tracks one frame's detections: each detection that gets a track has `track` set (the rest
    /// `None`). `time_s` is the frame's time stamp in seconds on any clock (`None`: one frame
    /// interval after the previous frame).
    pub fn update(&mut self, detections: &mut [Detection], time_s: Option<f64>, geometry: FrameGeometry) -> Result<Update, TrackError> {
        self.update_with(detections, Vec::new(), time_s, geometry).map(|(u, _)| u)
    }

    /// [`Tracker::update`] with a second association round (ByteTrack, Zhang et al. 2022): the
    /// confirmed tracks (two hits or more) that no detection matched are matched to
    /// `candidates` — the frame's boxes scored below the detectors' thresholds — by IoU ≥
    /// [`CANDIDATE_MIN_IOU`], and a matched candidate keeps its track going. Candidates never start a track. Returns the matched candidates,
    /// each with its track set: detections of the frame now (a small far object whose score
    /// dips keeps its track instead of flickering).
    pub fn update_with(
        &mut self,
        detections: &mut [Detection],
        candidates: Vec<Detection>,
        time_s: Option<f64>,
        geometry: FrameGeometry,
    ) -> Result<(Update, Vec<Detection>), TrackError> {
        if let Some(t) = time_s {
            if !t.is_finite() {
                return Err(TrackError::Time { field: "time", value: t });
            }
        }
        let mut reset = None;
        if self.size.is_some_and(|s| s != (geometry.width, geometry.height)) {
            reset = Some(Reset::ImageSize);
        }
        let (t, time_reset) = self.frame_time(time_s);
        reset = reset.or(time_reset);
        if reset.is_some() {
            self.reset();
        }
        let dt = self.last_t.map_or(0.0, |last| t - last);
        self.last_t = Some(t);
        self.last_seen_t = Some(t);
        self.frames = self.frames.saturating_add(1);
        self.size = Some((geometry.width, geometry.height));
        let g = &geometry;
        for tr in &mut self.tracks {
            Self::predict_track(&self.cfg, tr, dt);
            tr.age = tr.age.saturating_add(1);
        }
        for d in detections.iter_mut() {
            d.track = None;
        }

        // The candidates: valid boxes, highest score first, at most max_tracks.
        let mut order: Vec<usize> = (0..detections.len()).filter(|&i| valid_box(&detections[i].bbox)).collect();
        let mut untracked = detections.len() - order.len();
        order.sort_by(|&a, &b| detections[b].score.total_cmp(&detections[a].score));
        if order.len() > self.cfg.max_tracks {
            untracked += order.len() - self.cfg.max_tracks;
            order.truncate(self.cfg.max_tracks);
        }
        let all_tracks: Vec<usize> = (0..self.tracks.len()).collect();
        let matched_det = self.assign(
            &all_tracks,
            &order.iter().map(|&i| &detections[i]).collect::<Vec<_>>(),
            g,
            self.cfg.min_iou,
        );
        let mut matched_track = vec![false; self.tracks.len()];
        for (k, &di) in order.iter().enumerate() {
            if let Some(ti) = matched_det[k] {
                matched_track[ti] = true;
                Self::correct(&self.cfg, &mut self.tracks[ti], &detections[di], g);
                detections[di].track = Some(self.tracks[ti].state(&self.cfg));
            }
        }

        // Second round: the confirmed tracks (detected twice, so their motion is known) left
        // unmatched, against the low-score candidates.
        let mut kept = Vec::new();
        let open: Vec<usize> = (0..self.tracks.len())
            .filter(|&ti| !matched_track[ti] && self.tracks[ti].hits >= 2)
            .collect();
        let mut cands: Vec<Detection> = candidates.into_iter().filter(|c| valid_box(&c.bbox)).collect();
        cands.sort_by(|a, b| b.score.total_cmp(&a.score));
        if !open.is_empty() && !cands.is_empty() {
            let refs: Vec<&Detection> = cands.iter().collect();
            let matched = self.assign(&open, &refs, g, CANDIDATE_MIN_IOU.max(self.cfg.min_iou));
            for (k, m) in matched.into_iter().enumerate() {
                if let Some(ti) = m {
                    matched_track[ti] = true;
                    let mut c = cands[k].clone();
                    Self::correct(&self.cfg, &mut self.tracks[ti], &c, g);
                    c.track = Some(self.tracks[ti].state(&self.cfg));
                    kept.push(c);
                }
            }
        }

        for (ti, tr) in self.tracks.iter_mut().enumerate() {
            if !matched_track[ti] {
                tr.missed = tr.missed.saturating_add(1);
            }
        }
        let max_missed = self.cfg.max_missed_frames;
        self.tracks.retain(|t| t.missed <= max_missed);

        // New tracks for the rest, in score order; a full tracker gives up its longest-missed track.
        for (k, &di) in order.iter().enumerate() {
            if matched_det[k].is_some() {
                continue;
            }
            if self.tracks.len() >= self.cfg.max_tracks {
                let victim = self
                    .tracks
                    .iter()
                    .enumerate()
                    .filter(|(_, t)| t.missed > 0)
                    .max_by_key(|(_, t)| (t.missed, std::cmp::Reverse(t.hits)))
                    .map(|(i, _)| i);
                match victim {
                    Some(i) => {
                        self.tracks.swap_remove(i);
                    }
                    None => {
                        untracked += 1;
                        continue;
                    }
                }
            }
            let tr = self.new_track(&detections[di], g);
            detections[di].track = Some(tr.state(&self.cfg));
            self.tracks.push(tr);
        }
        Ok((
            Update {
                t_s: t,
                reset,
                untracked,
                tracks: self.tracks.len(),
            },
            kept,
        ))
    }

    /// The optimal assignment of `dets` (in score order) to the tracks `track_ids` (indices into
    /// the open tracks): per detection, its track's index, or `None`. Pairs must be of one class
    /// group, agree in distance and overlap by at least `min_iou`; each connected group of
    /// candidate pairs is solved on its own (Kuhn–Munkres on IoU).
    fn assign(&self, track_ids: &[usize], dets: &[&Detection], g: &FrameGeometry, min_iou: f32) -> Vec<Option<usize>> {
        let groups: Vec<Option<usize>> = dets.iter().map(|d| self.cfg.group_of(&d.class_name)).collect();
        let nt = track_ids.len();
        let mut pairs: Vec<(usize, usize, f32)> = Vec::new();
        for (a, &ti) in track_ids.iter().enumerate() {
            let tr = &self.tracks[ti];
            let tb = tr.bbox();
            for (k, d) in dets.iter().enumerate() {
                // Cheap reject before the full check.
                if tb.intersection(&d.bbox) <= 0.0 {
                    continue;
                }
                if let Some(iou) = self.affinity(tr, d, groups[k], g).filter(|&iou| iou >= min_iou) {
                    pairs.push((a, k, iou));
                }
            }
        }
        let mut parent: Vec<usize> = (0..nt + dets.len()).collect();
        for &(a, k, _) in &pairs {
            let (x, y) = (root(&mut parent, a), root(&mut parent, nt + k));
            if x != y {
                parent[x] = y;
            }
        }
        // The candidate pairs of each group, by the group's root.
        let mut components: std::collections::BTreeMap<usize, Vec<(usize, usize, f32)>> = std::collections::BTreeMap::new();
        for &(a, k, iou) in &pairs {
            let r = root(&mut parent, a);
            components.entry(r).or_default().push((a, k, iou));
        }
        let mut matched: Vec<Option<usize>> = vec![None; dets.len()];
        for edges in components.into_values() {
            let mut ts: Vec<usize> = edges.iter().map(|e| e.0).collect();
            let mut ds: Vec<usize> = edges.iter().map(|e| e.1).collect();
            ts.sort_unstable();
            ts.dedup();
            ds.sort_unstable();
            ds.dedup();
            if let ([a], [k]) = (ts.as_slice(), ds.as_slice()) {
                matched[*k] = Some(track_ids[*a]);
                continue;
            }
            // Kuhn–Munkres on the group, rows the smaller side; IoU in millionths, 0 = no pair.
            let transpose = ts.len() > ds.len();
            let (rows, cols) = if transpose { (ds.len(), ts.len()) } else { (ts.len(), ds.len()) };
            let mut m = Matrix::new(rows, cols, 0i64);
            for &(a, k, iou) in &edges {
                let (Ok(x), Ok(y)) = (ts.binary_search(&a), ds.binary_search(&k)) else {
                    continue;
                };
                let (r, c) = if transpose { (y, x) } else { (x, y) };
                m[(r, c)] = (f64::from(iou) * 1e6).round() as i64;
            }
            let (_, assignment) = kuhn_munkres(&m);
            for (r, &c) in assignment.iter().enumerate() {
                if m[(r, c)] <= 0 {
                    continue;
                }
                let (x, y) = if transpose { (c, r) } else { (r, c) };
                matched[ds[y]] = Some(track_ids[ts[x]]);
            }
        }
        matched
    }

    /// Every open track's state at the latest frame's time (missed tracks: their prediction).
    pub fn tracks(&self) -> Vec<TrackView> {
        let t = self.last_t.unwrap_or(0.0);
        self.tracks.iter().map(|tr| self.view(tr, 0.0, t)).collect()
    }

    /// What the tracks expect in the next frame, of `width`×`height` at `time_s` as
    /// [`Tracker::update`] will take it (`None`: one frame interval after the latest): every open
    /// track predicted to that time. Empty before the first frame and where that frame would
    /// reset the tracks (a time stamp that is not a number, goes back or leaves a gap over
    /// `max_gap_s`, another image size).
    pub fn expect(&self, time_s: Option<f64>, width: i32, height: i32) -> Vec<TrackView> {
        if self.last_t.is_none() || self.size != Some((width, height)) {
            return Vec::new();
        }
        match self.frame_time(time_s) {
            (t, None) if t.is_finite() => self.predict(t),
            _ => Vec::new(),
        }
    }

    /// Every open track predicted to `t_s` (seconds on the tracker's clock; e.g.
    /// [`Tracker::next_time`]): where to look for it in that frame. Empty before the first frame.
    pub fn predict(&self, t_s: f64) -> Vec<TrackView> {
        let Some(last) = self.last_t else { return Vec::new() };
        let dt = if t_s.is_finite() { (t_s - last).max(0.0) } else { 0.0 };
        self.tracks.iter().map(|tr| self.view(tr, dt, t_s)).collect()
    }

    fn view(&self, tr: &Track, dt: f64, t_s: f64) -> TrackView {
        let mut moved = tr.clone();
        if dt > 0.0 {
            Self::predict_track(&self.cfg, &mut moved, dt);
        }
        let s = moved.state(&self.cfg);
        TrackView {
            id: tr.id,
            class_name: tr.class_name.clone(),
            class_id: tr.class_id,
            branch: tr.branch,
            bbox: moved.bbox(),
            velocity_px_s: [moved.cx.v as f32, moved.cy.v as f32],
            distance_m: s.distance_m,
            closing_speed_mps: s.closing_speed_mps,
            time_to_contact_s: s.time_to_contact_s,
            age: tr.age,
            hits: tr.hits,
            missed: tr.missed,
            t_s,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn det(x: f32, y: f32, w: f32, h: f32, z: Option<f32>) -> Detection {
        Detection {
            bbox: BBox::new(x, y, x + w, y + h),
            score: 0.9,
            class_id: 2,
            class_name: "car".into(),
            distance_m: z,
            branch: Branch::Near,
            track: None,
        }
    }

    const GEOM: FrameGeometry = FrameGeometry {
        width: 1241,
        height: 376,
        focal_baseline: 386.0,
    };

    #[test]
    fn config_keys_are_checked_by_name() {
        assert!(TrackConfig::default().validate().is_ok());
        let bad = |f: fn(&mut TrackConfig)| {
            let mut c = TrackConfig::default();
            f(&mut c);
            c.validate().unwrap_err().to_string()
        };
        assert!(bad(|c| c.max_tracks = 0).starts_with("track.max_tracks:"));
        assert!(bad(|c| c.frame_rate_hz = f64::NAN).starts_with("track.frame_rate_hz:"));
        assert!(bad(|c| c.min_iou = 0.0).starts_with("track.min_iou:"));
        assert!(bad(|c| c.max_gap_s = -1.0).starts_with("track.max_gap_s:"));
        assert!(bad(|c| c.class_groups = vec![vec!["car".into()], vec!["car".into()]]).starts_with("track.class_groups:"));
    }

    #[test]
    fn the_filter_follows_a_constant_velocity() {
        let mut f = Cv::new(100.0, 1.0, 900.0);
        for i in 1..=30 {
            f.predict(0.1, 1.0);
            f.update(100.0 - 2.9 * i as f64, 0.25);
        }
        assert!((f.v + 29.0).abs() < 0.5, "{f:?}");
        assert!(f.var_v() > 0.0 && f.var_x() > 0.0);
        // dt = 0 and bad measurements change nothing that could turn into NaN.
        f.predict(0.0, 1.0);
        f.update(f64::NAN, 1.0);
        assert!(f.x.is_finite() && f.v.is_finite());
    }

    #[test]
    fn a_moving_box_keeps_its_id_and_its_closing_speed() {
        let mut tr = Tracker::new(&TrackConfig::default());
        let mut ids = Vec::new();
        for i in 0..20 {
            let z = 40.0 - 1.5 * i as f32; // 15 m/s closing at 10 Hz
            let h = 386.0 * 1.5 / z;
            let mut d = [det(300.0 - 3.0 * i as f32, 180.0, 1.3 * h, h, Some(z))];
            let u = tr.update(&mut d, Some(i as f64 * 0.1), GEOM).unwrap();
            assert_eq!((u.reset, u.untracked), (None, 0));
            let s = d[0].track.unwrap();
            ids.push(s.id);
            assert_eq!(s.age, i + 1);
            if i >= 5 {
                let c = s.closing_speed_mps.unwrap();
                assert!((c - 15.0).abs() < 2.0, "frame {i}: {c}");
                let ttc = s.time_to_contact_s.unwrap();
                assert!((ttc - z / 15.0).abs() < 0.3, "frame {i}: {ttc}");
            }
        }
        assert!(ids.iter().all(|&i| i == ids[0]), "{ids:?}");
        // The prediction one frame on leads the box by its velocity.
        let p = tr.predict(tr.next_time().unwrap());
        assert_eq!(p.len(), 1);
        assert!(p[0].bbox.x1 < 300.0 - 3.0 * 19.0, "{:?}", p[0].bbox);
    }

    #[test]
    fn time_going_backwards_or_a_size_change_resets_and_ids_are_not_reused() {
        let mut tr = Tracker::new(&TrackConfig::default());
        let mut d = [det(100.0, 100.0, 40.0, 30.0, Some(20.0))];
        tr.update(&mut d, Some(5.0), GEOM).unwrap();
        let first = d[0].track.unwrap().id;
        let u = tr.update(&mut d, Some(4.0), GEOM).unwrap();
        assert_eq!(u.reset, Some(Reset::TimeBackwards));
        let second = d[0].track.unwrap();
        assert!(second.id > first && second.age == 1 && second.closing_speed_mps.is_none());
        let u = tr.update(&mut d, Some(4.0), GEOM).unwrap(); // the same stamp again: dt = 0
        assert_eq!(u.reset, None);
        let s = d[0].track.unwrap();
        assert_eq!(s.id, second.id);
        // Two distances at one time say nothing of the speed: none is given (and never NaN).
        assert_eq!(s.closing_speed_mps, None);
        assert!(s.distance_m.is_some_and(f32::is_finite));
        let u = tr.update(&mut d, Some(10.0), GEOM).unwrap();
        assert_eq!(u.reset, Some(Reset::TimeGap));
        let small = FrameGeometry { width: 640, ..GEOM };
        let u = tr.update(&mut d, None, small).unwrap();
        assert_eq!(u.reset, Some(Reset::ImageSize));
        assert!(d[0].track.unwrap().id > s.id + 1);
        let e = tr.update(&mut d, Some(f64::INFINITY), small).unwrap_err();
        assert!(e.to_string().contains("not a finite number"), "{e}");
    }

    #[test]
    fn a_flood_of_boxes_stays_bounded() {
        let cfg = TrackConfig {
            max_tracks: 64,
            ..TrackConfig::default()
        };
        let mut tr = Tracker::new(&cfg);
        let mut seen = std::collections::HashSet::new();
        for f in 0..5 {
            let mut dets: Vec<Detection> = (0..10_000)
                .map(|i| {
                    det(
                        (i % 100) as f32 * 12.0 + f as f32 * 5000.0,
                        (i / 100) as f32 * 12.0,
                        10.0,
                        10.0,
                        None,
                    )
                })
                .collect();
            dets.push(det(f32::NAN, 0.0, 1.0, 1.0, None));
            let u = tr.update(&mut dets, None, GEOM).unwrap();
            assert!(u.tracks <= 64 && tr.len() <= 64);
            assert_eq!(u.untracked, 10_001 - 64);
            for d in &dets {
                if let Some(s) = d.track {
                    assert!(seen.insert(s.id), "id {} given twice", s.id);
                }
            }
        }
    }

    #[test]
    fn two_crossing_objects_of_different_classes_keep_their_ids() {
        let mut tr = Tracker::new(&TrackConfig::default());
        let mut a_id = None;
        let mut b_id = None;
        for i in 0..12 {
            let x = i as f32 * 10.0;
            let mut p = det(100.0 + x, 100.0, 30.0, 60.0, Some(20.0));
            p.class_name = "person".into();
            let mut d = [p, det(210.0 - x, 110.0, 40.0, 30.0, Some(20.0))];
            tr.update(&mut d, None, GEOM).unwrap();
            let (a, b) = (d[0].track.unwrap().id, d[1].track.unwrap().id);
            assert_eq!(*a_id.get_or_insert(a), a, "frame {i}");
            assert_eq!(*b_id.get_or_insert(b), b, "frame {i}");
        }
    }
}
