//! Every Prometheus metric, registered once at start-up. Names are a contract (documented in
//! docs/API.md, "Metrics"): `farsight_<what>_<unit>[_total]`, bounded labels — camera ids beyond
//! `max_cameras` distinct values are reported as `other`.

use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::Mutex;

use prometheus::{CounterVec, GaugeVec, IntCounter};
use prometheus::{Encoder, Histogram, HistogramOpts, HistogramVec, IntCounterVec, IntGauge, Opts, Registry, TextEncoder};

use std::time::Instant;

use crate::pipeline::{FarBudget, FrameResult};

/// Typed handles to the metrics.
pub struct Metrics {
    registry: Registry,
    pub frames_total: IntCounterVec,
    pub frame_duration: Histogram,
    pub stage_duration: HistogramVec,
    pub sr_activations_total: IntCounterVec,
    pub sr_activation_ratio: GaugeVec,
    pub sr_tiles: Histogram,
    pub detections_total: IntCounterVec,
    pub requests_total: IntCounterVec,
    pub inflight_requests: IntGauge,
    pub queue_depth: IntGauge,
    pub learner_threshold: GaugeVec,
    pub learner_phase: GaugeVec,
    pub far_passes_total: IntCounterVec,
    pub far_yield_total: IntCounterVec,
    pub far_path_seconds_total: CounterVec,
    pub learner_yield_per_ms: GaugeVec,
    pub learner_far_cost_ms: GaugeVec,
    pub learner_capture_ratio: GaugeVec,
    pub decision_score: Histogram,
    pub learner_write_errors_total: IntCounter,
    pub frames_skipped_total: IntCounterVec,
    pub frames_forecast_total: IntCounterVec,
    pub frame_budget_seconds: GaugeVec,
    pub stage_budget_ratio: HistogramVec,
    pub far_crops_dropped_total: IntCounterVec,
    pub frames_late_total: IntCounterVec,
    cameras: Mutex<CameraLabels>,
    window: usize,
    recent: Mutex<HashMap<String, VecDeque<bool>>>,
}

struct CameraLabels {
    known: HashSet<String>,
    max: usize,
}

impl std::fmt::Debug for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Metrics")
    }
}

const LATENCY_BUCKETS: [f64; 14] = [0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.25, 0.4, 0.6, 1.0, 2.0, 4.0, 8.0];

impl Metrics {
    /// `window`: frames in the SR activation ratio; `max_cameras`: distinct camera labels kept.
    pub fn new(window: usize, max_cameras: usize) -> Result<Self, prometheus::Error> {
        Self::for_vehicle(window, max_cameras, "")
    }

    /// As [`Metrics::new`], every metric labelled `vehicle="<vehicle>"` unless it is empty
    /// (`server.vehicle`; docs/FLEET.md).
    pub fn for_vehicle(window: usize, max_cameras: usize, vehicle: &str) -> Result<Self, prometheus::Error> {
        let labels = (!vehicle.is_empty()).then(|| HashMap::from([("vehicle".to_string(), vehicle.to_string())]));
        let registry = Registry::new_custom(None, labels)?;
        let frames_total = IntCounterVec::new(
            Opts::new("farsight_frames_total", "Frames processed, by mode and camera"),
            &["mode", "camera"],
        )?;
        let frame_duration = Histogram::with_opts(
            HistogramOpts::new("farsight_frame_duration_seconds", "Pipeline time per frame").buckets(LATENCY_BUCKETS.to_vec()),
        )?;
        let stage_duration = HistogramVec::new(
            HistogramOpts::new("farsight_stage_duration_seconds", "Time per pipeline stage (near and far overlap)")
                .buckets(LATENCY_BUCKETS.to_vec()),
            &["stage"],
        )?;
        let sr_activations_total = IntCounterVec::new(
            Opts::new("farsight_sr_activations_total", "Frames with SR on, by camera"),
            &["camera"],
        )?;
        let sr_activation_ratio = GaugeVec::new(
            Opts::new("farsight_sr_activation_ratio", "Share of the camera's last N frames with SR on"),
            &["camera"],
        )?;
        let sr_tiles = Histogram::with_opts(
            HistogramOpts::new("farsight_sr_tiles", "SR tiles per frame").buckets(vec![0.0, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0]),
        )?;
        let detections_total = IntCounterVec::new(
            Opts::new(
                "farsight_detections_total",
                "Detections returned, by branch, class and distance range",
            ),
            &["branch", "class", "range"],
        )?;
        let requests_total = IntCounterVec::new(
            Opts::new("farsight_requests_total", "Requests by RPC (or HTTP route) and status code"),
            &["rpc", "code"],
        )?;
        let inflight_requests = IntGauge::new("farsight_inflight_requests", "Requests being served")?;
        let queue_depth = IntGauge::new("farsight_queue_depth", "Frames waiting for a pipeline worker")?;
        let learner_threshold = GaugeVec::new(
            Opts::new(
                "farsight_learner_threshold",
                "The gate's learned bar in expected far detections per frame (0 in init), by camera",
            ),
            &["camera"],
        )?;
        let learner_phase = GaugeVec::new(
            Opts::new("farsight_learner_phase", "Learner phase by camera: 0 init, 1 learn, 2 optimize"),
            &["camera"],
        )?;
        let decision_score = Histogram::with_opts(
            HistogramOpts::new("farsight_decision_score", "Adaptive decision score S")
                .buckets((0..=20).map(|i| f64::from(i) / 20.0).collect()),
        )?;
        let learner_write_errors_total = IntCounter::new("farsight_learner_write_errors_total", "Failed learner database writes")?;
        let far_passes_total = IntCounterVec::new(
            Opts::new(
                "farsight_far_passes_total",
                "Adaptive frames whose far pass ran, by camera and why: init (every frame), gate (its expected yield per ms reached the bar), explore (under the bar, run to keep learning)",
            ),
            &["camera", "why"],
        )?;
        let far_yield_total = IntCounterVec::new(
            Opts::new(
                "farsight_far_yield_total",
                "Adaptive far passes' yield: far detections kept by fusion that are no near duplicates, by camera",
            ),
            &["camera"],
        )?;
        let far_path_seconds_total = CounterVec::new(
            Opts::new(
                "farsight_far_path_seconds_total",
                "Time of the adaptive far passes (tiling, SR, far detector), seconds, by camera",
            ),
            &["camera"],
        )?;
        let learner_yield_per_ms = GaugeVec::new(
            Opts::new(
                "farsight_learner_yield_per_ms",
                "Far detections (yield) per millisecond of far path over the camera's learner window",
            ),
            &["camera"],
        )?;
        let learner_far_cost_ms = GaugeVec::new(
            Opts::new(
                "farsight_learner_far_cost_ms",
                "The learner's running mean far-path time per far pass, milliseconds, by camera",
            ),
            &["camera"],
        )?;
        let learner_capture_ratio = GaugeVec::new(
            Opts::new(
                "farsight_learner_capture_ratio",
                "Estimated share of the far pass's yield the gate captures (explored frames stand for the skipped ones), by camera",
            ),
            &["camera"],
        )?;
        registry.register(Box::new(frames_total.clone()))?;
        registry.register(Box::new(frame_duration.clone()))?;
        registry.register(Box::new(stage_duration.clone()))?;
        registry.register(Box::new(sr_activations_total.clone()))?;
        registry.register(Box::new(sr_activation_ratio.clone()))?;
        registry.register(Box::new(sr_tiles.clone()))?;
        registry.register(Box::new(detections_total.clone()))?;
        registry.register(Box::new(requests_total.clone()))?;
        registry.register(Box::new(inflight_requests.clone()))?;
        registry.register(Box::new(queue_depth.clone()))?;
        registry.register(Box::new(learner_threshold.clone()))?;
        registry.register(Box::new(learner_phase.clone()))?;
        registry.register(Box::new(decision_score.clone()))?;
        registry.register(Box::new(learner_write_errors_total.clone()))?;
        registry.register(Box::new(far_passes_total.clone()))?;
        registry.register(Box::new(far_yield_total.clone()))?;
        registry.register(Box::new(far_path_seconds_total.clone()))?;
        registry.register(Box::new(learner_yield_per_ms.clone()))?;
        registry.register(Box::new(learner_far_cost_ms.clone()))?;
        registry.register(Box::new(learner_capture_ratio.clone()))?;
        let frames_skipped_total = IntCounterVec::new(
            Opts::new(
                "farsight_frames_skipped_total",
                "Stream frames answered without processing, by camera and reason (arrived_stale, queue_wait, superseded, no_time)",
            ),
            &["camera", "reason"],
        )?;
        registry.register(Box::new(frames_skipped_total.clone()))?;
        let frames_forecast_total = IntCounterVec::new(
            Opts::new(
                "farsight_frames_forecast_total",
                "Skipped stream frames answered with their tracks' forecast to the frame's time, by camera",
            ),
            &["camera"],
        )?;
        registry.register(Box::new(frames_forecast_total.clone()))?;
        let frame_budget_seconds = GaugeVec::new(
            Opts::new(
                "farsight_frame_budget_seconds",
                "A real-time frame's time from capture to its deadline (schedule.deadline_periods frame periods less schedule.margin_ms), latest frame, by camera",
            ),
            &["camera"],
        )?;
        registry.register(Box::new(frame_budget_seconds.clone()))?;
        let stage_budget_ratio = HistogramVec::new(
            HistogramOpts::new(
                "farsight_stage_budget_ratio",
                "Real-time frames: each stage's time as a share of the frame's budget (capture to deadline); total = the frame's answer time",
            )
            .buckets(vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.25, 1.5, 2.0, 4.0]),
            &["stage"],
        )?;
        registry.register(Box::new(stage_budget_ratio.clone()))?;
        let far_crops_dropped_total = IntCounterVec::new(
            Opts::new(
                "farsight_far_crops_dropped_total",
                "Far crops a real-time frame's budget left out (lowest ranked first), by camera",
            ),
            &["camera"],
        )?;
        registry.register(Box::new(far_crops_dropped_total.clone()))?;
        let frames_late_total = IntCounterVec::new(
            Opts::new(
                "farsight_frames_late_total",
                "Real-time frames whose processing ended after their deadline, by camera",
            ),
            &["camera"],
        )?;
        registry.register(Box::new(frames_late_total.clone()))?;
        Ok(Self {
            registry,
            frames_total,
            frame_duration,
            stage_duration,
            sr_activations_total,
            sr_activation_ratio,
            sr_tiles,
            detections_total,
            requests_total,
            inflight_requests,
            queue_depth,
            learner_threshold,
            learner_phase,
            far_passes_total,
            far_yield_total,
            far_path_seconds_total,
            learner_yield_per_ms,
            learner_far_cost_ms,
            learner_capture_ratio,
            decision_score,
            learner_write_errors_total,
            frames_skipped_total,
            frames_forecast_total,
            frame_budget_seconds,
            stage_budget_ratio,
            far_crops_dropped_total,
            frames_late_total,
            cameras: Mutex::new(CameraLabels {
                known: HashSet::new(),
                max: max_cameras.max(1),
            }),
            window: window.max(1),
            recent: Mutex::new(HashMap::new()),
        })
    }

    /// The label value for a camera id: itself while fewer than `max_cameras` are known, else `other`.
    pub fn camera_label(&self, camera: &str) -> String {
        let mut c = self.cameras.lock().unwrap_or_else(|p| p.into_inner());
        if c.known.contains(camera) {
            return camera.to_string();
        }
        if c.known.len() < c.max {
            c.known.insert(camera.to_string());
            return camera.to_string();
        }
        "other".into()
    }

    /// Records one processed frame.
    pub fn observe_frame(&self, camera: &str, r: &FrameResult) {
        let cam = self.camera_label(camera);
        self.frames_total.with_label_values(&[r.mode.as_str(), &cam]).inc();
        let t = &r.timings;
        self.frame_duration.observe(t.total / 1000.0);
        for (stage, ms) in [
            ("stereo", t.stereo),
            ("tiling", t.tiling),
            ("sr", t.sr),
            ("near", t.near),
            ("far", t.far),
            ("fusion", t.fusion),
        ] {
            self.stage_duration.with_label_values(&[stage]).observe(ms / 1000.0);
        }
        let sr_on = !r.tiles.is_empty();
        if sr_on {
            self.sr_activations_total.with_label_values(&[&cam]).inc();
        }
        self.sr_tiles.observe(r.tiles.len() as f64);
        {
            let mut recent = self.recent.lock().unwrap_or_else(|p| p.into_inner());
            let q = recent.entry(cam.clone()).or_default();
            q.push_back(sr_on);
            while q.len() > self.window {
                q.pop_front();
            }
            let ratio = q.iter().filter(|&&b| b).count() as f64 / q.len() as f64;
            self.sr_activation_ratio.with_label_values(&[&cam]).set(ratio);
        }
        for d in &r.detections {
            let range = d.distance_m.map_or("unknown", |z| crate::frame::BIN_NAMES[crate::frame::bin_of(z)]);
            self.detections_total
                .with_label_values(&[d.branch.as_str(), &d.class_name, range])
                .inc();
        }
    }

    /// Records an adaptive frame: its decision, its far pass (why it ran, its yield and time)
    /// and the camera's learner state.
    pub fn observe_decision(&self, camera: &str, r: &FrameResult, learner: Option<&crate::learner::CameraLearner>) {
        let Some(d) = &r.decision else { return };
        self.decision_score.observe(d.score);
        let cam = self.camera_label(camera);
        if let (true, Some(y)) = (d.sr_on, &r.far_yield) {
            let why = if d.phase == "init" {
                "init"
            } else if d.explore {
                "explore"
            } else {
                "gate"
            };
            self.far_passes_total.with_label_values(&[&cam, why]).inc();
            self.far_yield_total.with_label_values(&[&cam]).inc_by(y.len() as u64);
            self.far_path_seconds_total
                .with_label_values(&[&cam])
                .inc_by(r.timings.far.max(0.0) / 1000.0);
        }
        if let Some(l) = learner {
            let st = l.stats();
            self.learner_threshold.with_label_values(&[&cam]).set(l.threshold());
            self.learner_phase.with_label_values(&[&cam]).set(l.phase.index() as f64);
            self.learner_yield_per_ms.with_label_values(&[&cam]).set(st.yield_per_ms);
            self.learner_far_cost_ms.with_label_values(&[&cam]).set(l.cost_ms);
            if let Some(c) = st.capture {
                self.learner_capture_ratio.with_label_values(&[&cam]).set(c);
            }
        }
    }

    /// Counts a frame answered as skipped (`reason`: a [`crate::schedule::SkipReason`]).
    pub fn observe_skip(&self, camera: &str, reason: &str) {
        let cam = self.camera_label(camera);
        self.frames_skipped_total.with_label_values(&[&cam, reason]).inc();
    }

    /// Counts a skipped frame answered with its tracks' forecast.
    pub fn observe_forecast(&self, camera: &str) {
        let cam = self.camera_label(camera);
        self.frames_forecast_total.with_label_values(&[&cam]).inc();
    }

    /// A processed real-time frame against its budget: the frame's budget (capture to
    /// `budget.deadline`, less the tail it was given), each stage's share of it, the far crops
    /// left out, and whether it ended late. `started`: when its worker took it.
    pub fn observe_budget(&self, camera: &str, budget: &FarBudget, captured: Instant, result: &FrameResult) {
        let cam = self.camera_label(camera);
        let total_s = budget.deadline.saturating_duration_since(captured).as_secs_f64();
        self.frame_budget_seconds.with_label_values(&[&cam]).set(total_s);
        if total_s > 0.0 {
            let t = &result.timings;
            let answered = captured.elapsed().as_secs_f64();
            for (stage, ms) in [("stereo", t.stereo), ("near", t.near), ("far", t.far), ("fusion", t.fusion)] {
                self.stage_budget_ratio.with_label_values(&[stage]).observe(ms / 1000.0 / total_s);
            }
            self.stage_budget_ratio.with_label_values(&["total"]).observe(answered / total_s);
        }
        if result.far_crops_dropped > 0 {
            self.far_crops_dropped_total
                .with_label_values(&[&cam])
                .inc_by(result.far_crops_dropped as u64);
        }
        if Instant::now() > budget.deadline {
            self.frames_late_total.with_label_values(&[&cam]).inc();
        }
    }

    /// Counts a finished request.
    pub fn observe_request(&self, rpc: &str, code: &str) {
        self.requests_total.with_label_values(&[rpc, code]).inc();
    }

    /// The Prometheus text exposition.
    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        let enc = TextEncoder::new();
        if enc.encode(&self.registry.gather(), &mut buf).is_err() {
            return String::new();
        }
        String::from_utf8(buf).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_labels_are_bounded() {
        let m = Metrics::new(10, 2).unwrap();
        assert_eq!(m.camera_label("a"), "a");
        assert_eq!(m.camera_label("b"), "b");
        assert_eq!(m.camera_label("c"), "other");
        assert_eq!(m.camera_label("a"), "a");
        m.observe_request("Detect", "OK");
        assert!(m.render().contains("farsight_requests_total{code=\"OK\",rpc=\"Detect\"} 1"));
    }

    #[test]
    fn vehicle_labels_every_metric() {
        let m = Metrics::for_vehicle(10, 2, "car-7").unwrap();
        m.observe_request("Detect", "OK");
        m.learner_write_errors_total.inc();
        let text = m.render();
        assert!(
            text.contains("farsight_requests_total{code=\"OK\",rpc=\"Detect\",vehicle=\"car-7\"} 1"),
            "{text}"
        );
        assert!(text.contains("farsight_learner_write_errors_total{vehicle=\"car-7\"} 1"), "{text}");
        for l in text.lines().filter(|l| !l.starts_with('#')) {
            assert!(l.contains("vehicle=\"car-7\""), "{l}");
        }
    }
}
