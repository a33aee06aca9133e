//! Real-time scheduling of camera frames: which frame runs, when, with how much of the frame
//! period for its far pass, and what a frame that is not processed is answered with. One module,
//! used alike by the sidecar (`serve::stream` reads a stream's frames, `serve::service`'s workers
//! start them) and by paced runs in process (`eval --realtime`, module `eval::replay`).
//!
//! A frame is **real-time** when it has a capture time (a live camera's, or a paced replay's):
//! it is due within one frame period of it. Frames without one (an offline replay) are run in
//! order, every one of them, with the stream itself as the backpressure.
//!
//! - **Placement** ([`placement`]): the frame path runs on two lanes, one core each — the
//!   whole-frame pass (the near detector) on one, stereo and then the far branch on the other,
//!   the first lane joining the far calls once its pass is done. Each stage keeps to its lane:
//!   one ONNX Runtime thread per detector session, OpenCV's own loops on the calling thread
//!   (`runtime.opencv_threads = 1`); more workers only where there are more cores.
//! - **Newest wins** ([`Waiting`]): at most `schedule.max_waiting` real-time frames of a stream
//!   wait while one is in detection; a newer frame supersedes the oldest waiting one, which is
//!   answered as skipped (`superseded`). Latency cannot grow: a stream holds one frame in work
//!   and at most `max_waiting` behind it.
//! - **Stage clocks and the far budget** ([`Scheduler`]): per camera and mode, running means of
//!   the stages' measured times (decoding, the whole-frame pass, stereo, the tail after the
//!   branches), of the far detector's milliseconds per megapixel of canvas, and of the frame
//!   period (from the capture times). When a worker starts a real-time frame, the far pass gets
//!   what the deadline (`deadline_periods` frame periods after capture, less `margin_ms`) leaves
//!   after the predicted stages ([`crate::pipeline::FarBudget`]); the pipeline sizes its far
//!   canvases to it, highest-ranked crops first, and starts no far call after it.
//! - **No time** ([`Start::Skip`]): a frame still waiting for a worker (behind other streams'
//!   frames) when a newer frame of its stream has arrived, and too late to finish within a
//!   period of its arrival, is skipped (`no_time`): running it would only delay the newer one.
//!   The newest frame of a stream always runs, late if need be: a camera that stopped, or a
//!   machine too slow for any frame to be on time, still gets answers. Time is counted from a
//!   frame's arrival: transit is beyond the server's reach, and a constant sender delay must not
//!   starve a stream.
//! - **Forecasts**: a skipped frame of a stream with tracks may be answered with its tracks
//!   predicted to the frame's time (`schedule.forecast`), marked as a forecast, never as fresh
//!   detections (`stages::track::Tracker::forecast`).

pub mod placement;

use std::collections::{HashMap, VecDeque};
use std::sync::Mutex;
use std::time::{Duration, Instant, SystemTime};

use serde::{Deserialize, Serialize};

use crate::pipeline::{FarBudget, FarCall, Mode, StageTimings};

/// The `[schedule]` section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScheduleConfig {
    /// Real-time frames of a stream that may wait while one is in detection (1..=64); a newer
    /// frame supersedes the oldest waiting one, which is answered as skipped (`superseded`).
    pub max_waiting: usize,
    /// A real-time frame is due answered this many frame periods after its capture (0 = no
    /// deadline: every frame's far pass runs in full, and no frame is skipped for lack of time).
    pub deadline_periods: f64,
    /// Kept free under the deadline, milliseconds: fusion, tracks and the answer's way back.
    pub margin_ms: f64,
    /// Answer a skipped frame of a stream with tracks with the tracks' forecast to its time.
    pub forecast: bool,
    /// The frame period until a camera's capture times give one, milliseconds.
    pub frame_period_ms: f64,
    /// Weight of the newest frame in the running means of the stage times and the period.
    pub ewma: f64,
    /// Cameras with their own stage clocks; frames of further cameras share one (`other`).
    pub max_cameras: usize,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        Self {
            max_waiting: 1,
            deadline_periods: 1.0,
            margin_ms: 10.0,
            forecast: true,
            frame_period_ms: 100.0,
            ewma: 0.2,
            max_cameras: 64,
        }
    }
}

impl ScheduleConfig {
    /// Each error names its key.
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=64).contains(&self.max_waiting) {
            return Err(format!("schedule.max_waiting: {} is not within 1..=64", self.max_waiting));
        }
        if !(self.deadline_periods.is_finite() && (0.0..=100.0).contains(&self.deadline_periods)) {
            return Err(format!(
                "schedule.deadline_periods: {} is not within 0..=100 (0 = no deadline)",
                self.deadline_periods
            ));
        }
        if !(self.margin_ms.is_finite() && (0.0..=10_000.0).contains(&self.margin_ms)) {
            return Err(format!("schedule.margin_ms: {} is not within 0..=10000", self.margin_ms));
        }
        if !(self.frame_period_ms.is_finite() && self.frame_period_ms > 0.0 && self.frame_period_ms <= 60_000.0) {
            return Err(format!(
                "schedule.frame_period_ms: {} is not within (0, 60000]",
                self.frame_period_ms
            ));
        }
        if !(self.ewma.is_finite() && self.ewma > 0.0 && self.ewma <= 1.0) {
            return Err(format!("schedule.ewma: {} is not within (0, 1]", self.ewma));
        }
        if !(1..=65_536).contains(&self.max_cameras) {
            return Err(format!("schedule.max_cameras: {} is not within 1..=65536", self.max_cameras));
        }
        Ok(())
    }

    /// The deadline is on.
    pub fn has_deadline(&self) -> bool {
        self.deadline_periods > 0.0
    }
}

/// Why a frame was answered without being processed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
pub enum SkipReason {
    /// Already older than `server.max_frame_age_ms` when it arrived (its capture time says so).
    ArrivedStale,
    /// Its age passed `server.max_frame_age_ms` while it waited for a worker.
    QueueWait,
    /// A newer frame of its stream arrived while it waited ([`Waiting`]).
    Superseded,
    /// When a worker could take it, it could not have been finished before the next frame
    /// arrived ([`Scheduler::start`]).
    NoTime,
}

impl SkipReason {
    pub const ALL: [SkipReason; 4] = [
        SkipReason::ArrivedStale,
        SkipReason::QueueWait,
        SkipReason::Superseded,
        SkipReason::NoTime,
    ];

    /// The name in the response's `skipped` field, reports and the metric's `reason` label.
    pub fn as_str(&self) -> &'static str {
        match self {
            SkipReason::ArrivedStale => "arrived_stale",
            SkipReason::QueueWait => "queue_wait",
            SkipReason::Superseded => "superseded",
            SkipReason::NoTime => "no_time",
        }
    }
}

/// A skipped frame: why, and how old it was when it was received.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Skip {
    pub reason: SkipReason,
    /// The frame's age on arrival (capture time to receive time; 0 without a capture time).
    pub age_on_arrival: Duration,
}

/// The age of a frame when it was received: `received − capture` on the wall clock; a capture
/// time ahead of the receiver's clock (the sender's clock runs fast) counts as captured on
/// arrival, never as a negative age. `capture_unix_ns` 0 (not given) is age 0.
pub fn age_on_arrival(capture_unix_ns: u64, received: SystemTime) -> Duration {
    if capture_unix_ns == 0 {
        return Duration::ZERO;
    }
    let captured = SystemTime::UNIX_EPOCH + Duration::from_nanos(capture_unix_ns);
    received.duration_since(captured).unwrap_or(Duration::ZERO)
}

/// The real-time frames of one stream that wait while one of its frames is in detection: at most
/// `max` ([`ScheduleConfig::max_waiting`]); a newer frame supersedes the oldest.
#[derive(Debug)]
pub struct Waiting<T> {
    max: usize,
    frames: VecDeque<T>,
}

impl<T> Waiting<T> {
    pub fn new(max: usize) -> Self {
        Self {
            max: max.max(1),
            frames: VecDeque::new(),
        }
    }

    /// Adds the newest frame; returns the frame it supersedes (the oldest waiting), if the list
    /// was full.
    #[must_use]
    pub fn push(&mut self, frame: T) -> Option<T> {
        let out = (self.frames.len() >= self.max).then(|| self.frames.pop_front()).flatten();
        self.frames.push_back(frame);
        out
    }

    /// The oldest waiting frame, to start now.
    pub fn take(&mut self) -> Option<T> {
        self.frames.pop_front()
    }

    /// Takes `frame` out (it was started, or answered otherwise).
    pub fn remove(&mut self, frame: &T)
    where
        T: PartialEq,
    {
        self.frames.retain(|f| f != frame);
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Every waiting frame, oldest first (a stream that ends).
    pub fn drain(&mut self) -> impl Iterator<Item = T> + '_ {
        self.frames.drain(..)
    }
}

/// A running mean (exponentially weighted); `None` until the first value.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Mean(Option<f64>);

impl Mean {
    fn add(&mut self, v: f64, weight: f64) {
        if !v.is_finite() || v < 0.0 {
            return;
        }
        self.0 = Some(match self.0 {
            None => v,
            Some(m) => m + weight * (v - m),
        });
    }

    pub fn get(&self) -> Option<f64> {
        self.0
    }

    fn or(&self, v: f64) -> f64 {
        self.0.unwrap_or(v)
    }
}

/// One camera's (and mode's) measured stage times, milliseconds, and its frame period.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct StageClock {
    /// Before the pipeline: decoding and checking the request.
    pub prepare_ms: Mean,
    /// The whole-frame pass (the near detector; the large detector in baseline and sahi).
    pub frame_pass_ms: Mean,
    /// Adaptive: the crops' tiling and the gate's decision, which the near detector's thread
    /// takes on before it joins the far calls.
    pub gate_ms: Mean,
    pub stereo_ms: Mean,
    /// After the branches: fusion, tracks, the answer.
    pub tail_ms: Mean,
    /// The far detector's milliseconds per megapixel of canvas.
    pub far_ms_per_mpx: Mean,
    /// Spacing of the camera's capture times.
    pub period_ms: Mean,
    /// Frames measured.
    pub frames: u64,
    #[serde(skip)]
    last_capture: Option<Instant>,
}

impl StageClock {
    /// The least time a frame takes, predicted: preparation, the longer of the whole-frame pass
    /// and stereo (they run at once), the tail. 0 before anything was measured.
    pub fn least_ms(&self) -> f64 {
        self.prepare_ms.or(0.0) + self.frame_pass_ms.or(0.0).max(self.stereo_ms.or(0.0)) + self.tail_ms.or(0.0)
    }
}

/// A real-time frame's mark that a newer frame of its stream has arrived (set by the stream, read
/// while the frame waits for a worker).
#[derive(Debug, Default)]
pub struct Newer {
    set: std::sync::atomic::AtomicBool,
    notify: tokio::sync::Notify,
}

impl Newer {
    /// A newer frame arrived.
    pub fn mark(&self) {
        self.set.store(true, std::sync::atomic::Ordering::SeqCst);
        self.notify.notify_waiters();
    }

    pub fn is_set(&self) -> bool {
        self.set.load(std::sync::atomic::Ordering::SeqCst)
    }

    /// Returns once a newer frame has arrived.
    pub async fn wait(&self) {
        loop {
            let notified = self.notify.notified();
            let mut notified = std::pin::pin!(notified);
            // Registered before the check, so a mark in between is not missed.
            notified.as_mut().enable();
            if self.is_set() {
                return;
            }
            notified.await;
        }
    }
}

/// What a worker does with a real-time frame it takes ([`Scheduler::start`]).
#[derive(Debug, Clone, PartialEq)]
pub enum Start {
    /// Run it; the far pass within `budget` (`None`: no deadline, the far pass in full).
    Run { budget: Option<FarBudget> },
    /// Answer it as skipped.
    Skip(SkipReason),
}

/// The shared name of cameras beyond `schedule.max_cameras`.
const OTHER: &str = "other";

/// The stage clocks of every camera, and the verdicts taken from them.
#[derive(Debug)]
pub struct Scheduler {
    cfg: ScheduleConfig,
    clocks: Mutex<HashMap<(String, Mode), StageClock>>,
    /// The far detector's milliseconds per megapixel measured when the workers loaded: a
    /// camera's first frames are budgeted with it (0 = not measured).
    prior_far_ms_per_mpx: Mutex<f64>,
}

/// The shortest capture spacing taken as a frame period, milliseconds (no camera runs at 1 kHz).
const MIN_PERIOD_MS: f64 = 1.0;

impl Scheduler {
    pub fn new(cfg: &ScheduleConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            clocks: Mutex::new(HashMap::new()),
            prior_far_ms_per_mpx: Mutex::new(0.0),
        }
    }

    /// The far detector's cost measured at load ([`crate::pipeline::Pipeline::far_cost_probe`]):
    /// what a camera's far pass is budgeted with before its own calls were timed.
    pub fn set_far_prior(&self, ms_per_mpx: f64) {
        if ms_per_mpx.is_finite() && ms_per_mpx > 0.0 {
            *self.prior_far_ms_per_mpx.lock().unwrap_or_else(|p| p.into_inner()) = ms_per_mpx;
        }
    }

    pub fn config(&self) -> &ScheduleConfig {
        &self.cfg
    }

    fn with_clock<R>(&self, camera: &str, mode: Mode, f: impl FnOnce(&mut StageClock, &ScheduleConfig) -> R) -> R {
        let mut clocks = self.clocks.lock().unwrap_or_else(|p| p.into_inner());
        let known = clocks.contains_key(&(camera.to_string(), mode));
        let cameras = || {
            clocks
                .keys()
                .map(|(c, _)| c.as_str())
                .collect::<std::collections::HashSet<_>>()
                .len()
        };
        let name = if known || cameras() < self.cfg.max_cameras { camera } else { OTHER };
        let clock = clocks.entry((name.to_string(), mode)).or_default();
        f(clock, &self.cfg)
    }

    /// A camera's clock (a copy), if it has one.
    pub fn clock(&self, camera: &str, mode: Mode) -> Option<StageClock> {
        let clocks = self.clocks.lock().unwrap_or_else(|p| p.into_inner());
        clocks.get(&(camera.to_string(), mode)).cloned()
    }

    /// A real-time frame of `camera` arrived, captured at `captured` (on this process's monotonic
    /// clock): learns the camera's frame period from the spacing of its captures.
    pub fn arrived(&self, camera: &str, mode: Mode, captured: Instant) {
        self.with_clock(camera, mode, |c, cfg| {
            if let Some(last) = c.last_capture {
                if let Some(gap) = captured.checked_duration_since(last) {
                    let ms = gap.as_secs_f64() * 1000.0;
                    // A stream that paused, frames out of order, or frames sent with one
                    // capture time (a burst: their capture instants differ only by the
                    // microseconds of their conversion from the sender's clock) say nothing of
                    // the period.
                    if ms >= MIN_PERIOD_MS && ms < 4.0 * c.period_ms.or(cfg.frame_period_ms) {
                        c.period_ms.add(ms, cfg.ewma);
                    }
                }
            }
            c.last_capture = Some(match c.last_capture {
                Some(l) if l > captured => l,
                _ => captured,
            });
        });
    }

    /// A camera's frame period, milliseconds: measured, else `schedule.frame_period_ms`.
    pub fn period_ms(&self, camera: &str, mode: Mode) -> f64 {
        self.with_clock(camera, mode, |c, cfg| c.period_ms.or(cfg.frame_period_ms))
    }

    /// The verdict on a real-time frame of `camera` that arrived at `arrived` and that a worker
    /// can start `now`: skip it (`no_time`) when a newer frame of its stream has arrived
    /// (`newer`) and this one could not finish its near pass and depth within a period of its
    /// arrival — running it would only delay the newer one; else run it, its far pass within
    /// what its deadline (`deadline_periods` periods after arrival, less the margin and the
    /// tail) leaves. Time is counted from arrival, not capture: what a frame spent in transit
    /// the server cannot make up, and a sender with a constant delay must still be served.
    pub fn start(&self, camera: &str, mode: Mode, arrived: Instant, now: Instant, newer: bool) -> Start {
        if !self.cfg.has_deadline() {
            return Start::Run { budget: None };
        }
        let prior = *self.prior_far_ms_per_mpx.lock().unwrap_or_else(|p| p.into_inner());
        self.with_clock(camera, mode, |c, cfg| {
            let period = c.period_ms.or(cfg.frame_period_ms);
            let waited = now.saturating_duration_since(arrived).as_secs_f64() * 1000.0;
            if newer && waited + c.least_ms() > period {
                return Start::Skip(SkipReason::NoTime);
            }
            let due_ms = cfg.deadline_periods * period - cfg.margin_ms - c.tail_ms.or(0.0);
            let deadline = arrived + Duration::from_secs_f64(due_ms.max(0.0) / 1000.0);
            Start::Run {
                budget: Some(FarBudget {
                    deadline,
                    ms_per_mpx: c.far_ms_per_mpx.or(prior),
                    frame_pass_ms: c.frame_pass_ms.or(0.0) + c.gate_ms.or(0.0),
                }),
            }
        })
    }

    /// A frame of `camera` was processed: its stage timings, its preparation time and its far
    /// calls update the camera's clock. `tail_ms` is the time after the pipeline (tracks, the
    /// answer), added to fusion.
    pub fn finished(&self, camera: &str, mode: Mode, prepare_ms: f64, timings: &StageTimings, far_calls: &[FarCall], tail_ms: f64) {
        self.with_clock(camera, mode, |c, cfg| {
            let w = cfg.ewma;
            c.prepare_ms.add(prepare_ms, w);
            let frame_pass = if matches!(mode, Mode::Baseline) {
                timings.far
            } else {
                timings.near
            };
            if frame_pass > 0.0 {
                c.frame_pass_ms.add(frame_pass, w);
            }
            c.stereo_ms.add(timings.stereo, w);
            if mode.is_adaptive() {
                c.gate_ms.add(timings.tiling, w);
            }
            c.tail_ms.add(timings.fusion + tail_ms, w);
            let (ms, px): (f64, i64) = far_calls.iter().fold((0.0, 0), |(m, p), k| (m + k.ms, p + k.px));
            if px > 0 && ms > 0.0 {
                c.far_ms_per_mpx.add(ms / (px as f64 / 1e6), w);
            }
            c.frames += 1;
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn timings(near: f64, stereo: f64) -> StageTimings {
        StageTimings {
            near,
            stereo,
            fusion: 1.0,
            ..Default::default()
        }
    }

    #[test]
    fn config_keys_are_checked_by_name() {
        let bad = |f: fn(&mut ScheduleConfig), key: &str| {
            let mut c = ScheduleConfig::default();
            f(&mut c);
            let e = c.validate().unwrap_err();
            assert!(e.starts_with(&format!("schedule.{key}:")), "{e}");
        };
        bad(|c| c.max_waiting = 0, "max_waiting");
        bad(|c| c.deadline_periods = f64::NAN, "deadline_periods");
        bad(|c| c.margin_ms = -1.0, "margin_ms");
        bad(|c| c.frame_period_ms = 0.0, "frame_period_ms");
        bad(|c| c.ewma = 0.0, "ewma");
        bad(|c| c.max_cameras = 0, "max_cameras");
        assert!(ScheduleConfig::default().validate().is_ok());
    }

    #[test]
    fn the_newest_frame_wins() {
        let mut w = Waiting::new(1);
        assert_eq!(w.push(1), None);
        assert_eq!(w.push(2), Some(1));
        assert_eq!(w.push(3), Some(2));
        assert_eq!(w.take(), Some(3));
        assert!(w.is_empty());
        let mut w = Waiting::new(2);
        assert_eq!((w.push(1), w.push(2), w.push(3)), (None, None, Some(1)));
        assert_eq!(w.drain().collect::<Vec<_>>(), vec![2, 3]);
    }

    #[test]
    fn the_far_budget_is_what_the_deadline_leaves() {
        let s = Scheduler::new(&ScheduleConfig::default());
        let t0 = Instant::now();
        // Before anything is measured: run, the deadline one period less the margin away.
        let Start::Run { budget: Some(b) } = s.start("cam", Mode::Dynamic, t0, t0, false) else {
            panic!("expected a run")
        };
        assert_eq!(b.deadline, t0 + Duration::from_millis(90));
        assert_eq!(b.ms_per_mpx, 0.0);
        let calls = [FarCall {
            width: 1000,
            height: 500,
            px: 500_000,
            ms: 40.0,
        }];
        s.finished("cam", Mode::Dynamic, 2.0, &timings(70.0, 45.0), &calls, 1.0);
        let Start::Run { budget: Some(b) } = s.start("cam", Mode::Dynamic, t0, t0, false) else {
            panic!("expected a run")
        };
        // 100 ms − 10 ms margin − (1 ms fusion + 1 ms after it).
        assert_eq!(b.deadline, t0 + Duration::from_millis(88));
        assert!((b.ms_per_mpx - 80.0).abs() < 1e-9 && (b.frame_pass_ms - 70.0).abs() < 1e-9, "{b:?}");
        // Another camera has a clock of its own; with no deadline there is no budget.
        assert_eq!(s.clock("other-cam", Mode::Dynamic), None);
        let off = Scheduler::new(&ScheduleConfig {
            deadline_periods: 0.0,
            ..Default::default()
        });
        assert_eq!(off.start("cam", Mode::Dynamic, t0, t0, true), Start::Run { budget: None });
    }

    #[test]
    fn a_frame_is_skipped_only_for_a_newer_one_it_would_delay() {
        let s = Scheduler::new(&ScheduleConfig::default());
        let t0 = Instant::now();
        s.finished("cam", Mode::Near, 2.0, &timings(60.0, 40.0), &[], 0.0);
        // Least time 2 + 60 + 1 = 63 ms. Taken at once: run; after 30 ms: 93 < 100, run; after
        // 50 ms it would end past a period after its arrival: skipped if a newer frame waits…
        assert!(matches!(s.start("cam", Mode::Near, t0, t0, true), Start::Run { .. }));
        assert!(matches!(
            s.start("cam", Mode::Near, t0, t0 + Duration::from_millis(30), true),
            Start::Run { .. }
        ));
        assert_eq!(
            s.start("cam", Mode::Near, t0, t0 + Duration::from_millis(50), true),
            Start::Skip(SkipReason::NoTime)
        );
        // …else run: it is the newest there is (the end of a burst, a camera that stopped).
        let Start::Run { budget: Some(b) } = s.start("cam", Mode::Near, t0, t0 + Duration::from_millis(500), false) else {
            panic!("the newest frame runs")
        };
        // Its deadline has passed: no far pass.
        assert!(b.deadline < t0 + Duration::from_millis(500));
    }

    #[test]
    fn the_period_is_learned_from_the_captures_and_cameras_are_bounded() {
        let s = Scheduler::new(&ScheduleConfig {
            max_cameras: 2,
            ..Default::default()
        });
        let t0 = Instant::now();
        for i in 0..10u64 {
            s.arrived("cam", Mode::Near, t0 + Duration::from_millis(50 * i));
        }
        assert!((s.period_ms("cam", Mode::Near) - 50.0).abs() < 1e-6);
        // A pause (a gap of many periods) is no period.
        s.arrived("cam", Mode::Near, t0 + Duration::from_secs(30));
        assert!((s.period_ms("cam", Mode::Near) - 50.0).abs() < 1e-6);
        // Frames with one capture time (their instants a few microseconds apart) neither.
        let t1 = t0 + Duration::from_secs(31);
        for i in 0..8u64 {
            s.arrived("cam", Mode::Near, t1 + Duration::from_micros(3 * i));
        }
        assert!((s.period_ms("cam", Mode::Near) - 50.0).abs() < 1e-6);
        assert_eq!(s.period_ms("b", Mode::Near), 100.0);
        // A third camera shares the `other` clock.
        s.finished("c", Mode::Near, 1.0, &timings(10.0, 10.0), &[], 0.0);
        assert!(s.clock("c", Mode::Near).is_none() && s.clock("other", Mode::Near).is_some());
    }

    #[test]
    fn ages_on_arrival_are_never_negative() {
        let now = SystemTime::now();
        let ns = |t: SystemTime| t.duration_since(SystemTime::UNIX_EPOCH).unwrap().as_nanos() as u64;
        assert_eq!(age_on_arrival(0, now), Duration::ZERO);
        assert_eq!(age_on_arrival(ns(now + Duration::from_secs(5)), now), Duration::ZERO);
        let age = age_on_arrival(ns(now - Duration::from_millis(250)), now);
        assert!(age >= Duration::from_millis(249) && age <= Duration::from_millis(251), "{age:?}");
    }
}
