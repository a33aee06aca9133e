//! The learned gate over a long run: a KITTI folder looped `loops` times through one camera's
//! learner (mode `adaptive`, as the sidecar runs it), against `dynamic` (the far pass on every
//! frame) and `near` (never) on the same frames, per learner phase.
//!
//! Per phase: the activation (share of frames whose far pass ran), the far-path time adaptive
//! spent against dynamic's, the yield per millisecond of far path, and what adaptive kept of
//! dynamic's far results: of dynamic's far true detections (matched labels at ≥ 30 m, the
//! `--protocol` matcher at IoU 0.5), and of those only the far pass found (dynamic found them,
//! `near` did not), how many adaptive found too; on unlabelled frames, of dynamic's far-pass
//! yield (its far detections that are no near duplicates), how many adaptive's detections match
//! (IoU ≥ 0.5). `dynamic` and `near` are deterministic, so they run once per distinct frame;
//! loops after the first real ones may be replayed from them ([`Loops`]).
//! `examples/gate_long_run.rs` prints the table; tests/learner.rs asserts on it.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::eval::kitti::KittiSource;
use crate::eval::matching::{match_detections, MatchConfig};
use crate::eval::replay::ReplayError;
use crate::frame::{Detection, BIN_EDGES};
use crate::learner::{CameraLearner, FrameOutcome, LearnerConfig, Learners, Policy};
use crate::pipeline::{Mode, Pipeline};
use crate::stages::decision::{self, FarCrops, GateFeatures};
use crate::stages::scene::{self, SceneScores};

/// Far true detections start at this distance (the 30–50 m and 50–100 m bins and beyond).
pub const FAR_M: f32 = 30.0;

/// One phase's figures (or the whole run's).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PhaseRow {
    pub phase: String,
    pub frames: usize,
    /// Frames whose far pass ran, and of them those run only to explore.
    pub far_passes: usize,
    pub explored: usize,
    /// Far-path time, milliseconds: adaptive's as measured over the phase's frames; dynamic's on
    /// the same frames; and dynamic's on the frames adaptive ran (the far pass is the same
    /// computation in both modes, so this is adaptive's cost without the machine's load drift).
    pub far_ms: f64,
    pub dynamic_far_ms: f64,
    pub ran_dynamic_far_ms: f64,
    /// Adaptive's far-pass yield (far detections that are no near duplicates).
    pub far_yield: usize,
    /// Dynamic's far true detections (labels ≥ 30 m it matched) and those adaptive matched too.
    pub dynamic_far_td: usize,
    pub kept_far_td: usize,
    /// Of those, the ones `near` missed (only the far pass found them), and those adaptive kept.
    pub far_only_td: usize,
    pub kept_far_only_td: usize,
    /// Dynamic's far-pass yield, and how much of it adaptive's detections hold (IoU ≥ 0.5).
    pub dynamic_yield: usize,
    /// Of dynamic's yield, the detections that match a label (at any distance).
    pub dynamic_yield_true: usize,
    pub kept_yield: usize,
}

impl PhaseRow {
    pub fn activation(&self) -> f64 {
        ratio(self.far_passes, self.frames)
    }
    /// Adaptive's far-path cost over dynamic's on the same frames (both timed by dynamic's own
    /// far passes: see [`PhaseRow::ran_dynamic_far_ms`]).
    pub fn cost_share(&self) -> f64 {
        if self.dynamic_far_ms > 0.0 {
            self.ran_dynamic_far_ms / self.dynamic_far_ms
        } else {
            0.0
        }
    }
    pub fn yield_per_ms(&self) -> f64 {
        if self.far_ms > 0.0 {
            self.far_yield as f64 / self.far_ms
        } else {
            0.0
        }
    }
    pub fn mean_far_ms(&self) -> f64 {
        if self.far_passes > 0 {
            self.far_ms / self.far_passes as f64
        } else {
            0.0
        }
    }
    pub fn kept_far_td_share(&self) -> f64 {
        share(self.kept_far_td, self.dynamic_far_td)
    }
    pub fn kept_far_only_share(&self) -> f64 {
        share(self.kept_far_only_td, self.far_only_td)
    }
    pub fn kept_yield_share(&self) -> f64 {
        share(self.kept_yield, self.dynamic_yield)
    }

    fn add(&mut self, o: &PhaseRow) {
        self.frames += o.frames;
        self.far_passes += o.far_passes;
        self.explored += o.explored;
        self.far_ms += o.far_ms;
        self.dynamic_far_ms += o.dynamic_far_ms;
        self.ran_dynamic_far_ms += o.ran_dynamic_far_ms;
        self.far_yield += o.far_yield;
        self.dynamic_far_td += o.dynamic_far_td;
        self.kept_far_td += o.kept_far_td;
        self.far_only_td += o.far_only_td;
        self.kept_far_only_td += o.kept_far_only_td;
        self.dynamic_yield += o.dynamic_yield;
        self.dynamic_yield_true += o.dynamic_yield_true;
        self.kept_yield += o.kept_yield;
    }
}

fn ratio(a: usize, b: usize) -> f64 {
    if b == 0 {
        0.0
    } else {
        a as f64 / b as f64
    }
}

/// A share that is 1 when there was nothing to keep.
fn share(a: usize, b: usize) -> f64 {
    if b == 0 {
        1.0
    } else {
        a as f64 / b as f64
    }
}

/// One adaptive frame of the run.
#[derive(Debug, Clone, Serialize)]
pub struct GateFrame {
    pub loop_index: usize,
    /// Run through the pipeline (else replayed).
    pub real: bool,
    pub frame_id: String,
    pub phase: String,
    pub sr_on: bool,
    /// The frame's value was under the bar (skipped, or run only to explore).
    pub under_bar: bool,
    pub explore: bool,
    pub expected_yield: f64,
    pub threshold: f64,
    pub far_ms: f64,
    pub far_yield: usize,
    pub dynamic_yield: usize,
    pub dynamic_yield_true: usize,
    pub dynamic_yield_scores: Vec<(f32, String, f32, String)>,
    pub kept_far_td: usize,
    pub dynamic_far_td: usize,
    /// The gate's features on this frame.
    pub features: Option<crate::stages::decision::GateFeatures>,
}

/// A whole run: per phase, in the order the phases came, every frame, and the learner at the end.
#[derive(Debug, Clone, Serialize)]
pub struct GateRun {
    pub phases: Vec<PhaseRow>,
    pub total: PhaseRow,
    /// The last loop alone (the learner has seen every frame `loops − 1` times before).
    pub last_loop: PhaseRow,
    pub frames: Vec<GateFrame>,
    pub learner: Option<CameraLearner>,
    pub labelled: bool,
    /// Real adaptive frames with the far pass on whose detections differ from dynamic's (0 when
    /// the replay is faithful).
    pub mismatches: usize,
}

/// What dynamic and near give on one frame.
struct Reference {
    far_ms: f64,
    far_yield: Vec<Detection>,
    /// Of dynamic's yield, the detections that match a label (at any distance).
    yield_true: usize,
    yield_scores: Vec<(f32, String, f32, String)>,
    /// Indices (in the frame's labels' matching) of far labels dynamic found, and of those near missed.
    far_td: Vec<usize>,
    far_only: Vec<usize>,
}

/// Indices of far labels (≥ [`FAR_M`]) that `dets` matched.
fn far_found(dets: &[Detection], labels: &[crate::eval::kitti::KittiLabel], cfg: &MatchConfig) -> Vec<usize> {
    let m = match_detections(dets, labels, cfg);
    m.gt.iter()
        .enumerate()
        .filter(|(_, g)| g.matched_by.is_some() && BIN_EDGES[g.bin] >= FAR_M)
        .map(|(i, _)| i)
        .collect()
}

/// How many of `yielded` (a subset of `dets`) are true detections of `labels`.
fn true_yield(
    dets: &[Detection],
    yielded: &[Detection],
    labels: &[crate::eval::kitti::KittiLabel],
    cfg: &MatchConfig,
) -> Vec<(f32, String, f32, String)> {
    let m = match_detections(dets, labels, cfg);
    m.dets
        .iter()
        .filter(|d| yielded.iter().any(|y| y.bbox == dets[d.index].bbox))
        .map(|d| {
            (
                d.score,
                format!("{:?}", d.outcome),
                dets[d.index].bbox.height(),
                dets[d.index].class_name.clone(),
            )
        })
        .collect()
}

/// What adaptive's first real pass over a frame recorded for the replayed loops: the scene
/// scores, the gate's features and crops, and what the far pass gives there (dynamic's output:
/// adaptive with the far pass on is dynamic's plan) or not (near's).
struct Recorded {
    scene: SceneScores,
    features: GateFeatures,
    crops: FarCrops,
    far_distance_m: f64,
    near: Vec<Detection>,
    dynamic: Vec<Detection>,
}

/// How a run goes: `loops` passes over the frames, the first `real_loops` of them through the
/// pipeline (mode adaptive, as the sidecar runs it), the rest replayed.
///
/// A replayed frame is decided by the same learner and `decision::decide` on the features its
/// real pass recorded (the stability score and the recent-yield feature as they are now), and
/// gets what the pipeline gives that frame: with the far pass on, dynamic's detections, yield
/// and far-path time (the far pass is the same computation in adaptive and dynamic, so this is
/// what the pipeline would answer); off, near's. The real passes check that: every frame adaptive
/// ran the far pass on must have dynamic's detections ([`GateRun::mismatches`] counts those that
/// do not).
#[derive(Debug, Clone, Copy)]
pub struct Loops {
    pub loops: usize,
    pub real_loops: usize,
}

/// What dynamic and near give on each distinct frame of a run, and the frames' labels: computed
/// once, so runs of several gates on the same frames ([`compare_policies`]) are charged the same
/// far-path times.
pub struct References {
    refs: BTreeMap<String, Reference>,
    labels: BTreeMap<String, Vec<crate::eval::kitti::KittiLabel>>,
    dynamic_dets: BTreeMap<String, (Vec<Detection>, Vec<Detection>)>,
    labelled: bool,
}

/// Runs dynamic and near once on every distinct frame of `ids` (after one untimed run each).
pub fn references(pipeline: &Pipeline, source: &KittiSource, ids: &[String], matcher: &MatchConfig) -> Result<References, ReplayError> {
    let mut refs: BTreeMap<String, Reference> = BTreeMap::new();
    let mut labels = BTreeMap::new();
    let mut dynamic_dets: BTreeMap<String, (Vec<Detection>, Vec<Detection>)> = BTreeMap::new();
    let mut labelled = false;
    for id in ids {
        if refs.contains_key(id) {
            continue;
        }
        let frame = source.frame(id, 4096)?;
        // Once untimed: ONNX Runtime plans each new input shape on its first run.
        pipeline.run(&frame, Mode::Dynamic)?;
        let dynamic = pipeline.run(&frame, Mode::Dynamic)?;
        let near = pipeline.run(&frame, Mode::Near)?;
        let l = source.labels(id)?.unwrap_or_default();
        labelled |= !l.is_empty();
        let far_td = far_found(&dynamic.detections, &l, matcher);
        let near_td = far_found(&near.detections, &l, matcher);
        let far_only = far_td.iter().copied().filter(|i| !near_td.contains(i)).collect();
        let yield_scores = true_yield(&dynamic.detections, dynamic.far_yield.as_deref().unwrap_or_default(), &l, matcher);
        let yield_true = yield_scores.iter().filter(|y| y.1.starts_with("True")).count();
        refs.insert(
            id.clone(),
            Reference {
                far_ms: dynamic.timings.far,
                far_yield: dynamic.far_yield.clone().unwrap_or_default(),
                yield_true,
                yield_scores,
                far_td,
                far_only,
            },
        );
        dynamic_dets.insert(id.clone(), (dynamic.detections, near.detections));
        labels.insert(id.clone(), l);
    }
    Ok(References {
        refs,
        labels,
        dynamic_dets,
        labelled,
    })
}

/// Runs `ids` of `source` as `loops` says through a fresh learner with `learner`'s settings,
/// against dynamic and near once per distinct frame. `on_frame` sees each adaptive frame.
pub fn run(
    pipeline: &Pipeline,
    learner: &LearnerConfig,
    source: &KittiSource,
    ids: &[String],
    loops: Loops,
    matcher: &MatchConfig,
    on_frame: impl FnMut(&GateFrame),
) -> Result<GateRun, ReplayError> {
    let r = references(pipeline, source, ids, matcher)?;
    run_with(pipeline, learner, source, ids, loops, matcher, &r, on_frame)
}

/// [`run`] on references computed before.
#[allow(clippy::too_many_arguments)]
pub fn run_with(
    pipeline: &Pipeline,
    learner: &LearnerConfig,
    source: &KittiSource,
    ids: &[String],
    loops: Loops,
    matcher: &MatchConfig,
    references: &References,
    mut on_frame: impl FnMut(&GateFrame),
) -> Result<GateRun, ReplayError> {
    let learners = Learners::new(learner, pipeline.config().tiling.max_tiles, Vec::new());
    let camera = "gate-run";
    let References {
        refs,
        labels,
        dynamic_dets,
        labelled,
    } = references;
    let labelled = *labelled;
    let mut phases: Vec<PhaseRow> = Vec::new();
    let mut last_loop = PhaseRow {
        phase: "last loop".into(),
        ..Default::default()
    };
    let mut frames = Vec::new();
    let mut recorded: BTreeMap<String, Recorded> = BTreeMap::new();
    let mut mismatches = 0usize;
    let n_loops = loops.loops.max(1);
    for k in 0..n_loops {
        for id in ids {
            let reference = &refs[id];
            let (d, detections, far_ms, far_yield) = if k < loops.real_loops || !recorded.contains_key(id) {
                let frame = source.frame(id, 4096)?;
                let (r, _) = learners.run_adaptive(pipeline, &frame, camera, learner.policy)?;
                let Some(d) = r.decision.clone() else { continue };
                let (dyn_dets, near_dets) = &dynamic_dets[id];
                if d.sr_on && &r.detections != dyn_dets {
                    mismatches += 1;
                }
                if let (Some(scene), Some(features)) = (r.scene.clone(), d.features) {
                    recorded.entry(id.clone()).or_insert_with(|| Recorded {
                        scene,
                        features,
                        crops: FarCrops {
                            count: crop_count(features.crops),
                            mpx: d.crop_mpx,
                            room_px: 0.0,
                        },
                        far_distance_m: d.far_distance_m,
                        near: near_dets.clone(),
                        dynamic: dyn_dets.clone(),
                    });
                }
                let far_ms = if d.sr_on { r.timings.far } else { 0.0 };
                let far_yield = r.far_yield.as_ref().map_or(0, Vec::len);
                (d, r.detections, far_ms, far_yield)
            } else {
                let rec = &recorded[id];
                let (params, recent) = learners.params(camera, learner.policy);
                let mut s = rec.scene.clone();
                s.stability = scene::stability(&recent);
                let f = GateFeatures {
                    score: decision::score(&s),
                    stability: s.stability,
                    recent_yield: params.recent_yield.clamp(0.0, 1.0),
                    ..rec.features
                };
                let mut d = decision::decide(&s, &f, &rec.crops, &params);
                d.far_distance_m = rec.far_distance_m;
                let (detections, far_yield, far_ms) = if d.sr_on {
                    (rec.dynamic.clone(), Some(reference.far_yield.as_slice()), reference.far_ms)
                } else {
                    (rec.near.clone(), None, 0.0)
                };
                learners.observe(
                    camera,
                    learner.policy,
                    FrameOutcome {
                        decision: &d,
                        far_ms,
                        far_yield,
                        detections: &detections,
                    },
                );
                let n = far_yield.map_or(0, <[Detection]>::len);
                (d, detections, far_ms, n)
            };
            let l = &labels[id];
            let found = far_found(&detections, l, matcher);
            let ran = d.sr_on;
            let kept_yield = reference
                .far_yield
                .iter()
                .filter(|y| detections.iter().any(|a| a.bbox.iou(&y.bbox) >= 0.5))
                .count();
            let row = PhaseRow {
                phase: d.phase.clone(),
                frames: 1,
                far_passes: usize::from(ran),
                explored: usize::from(d.explore),
                far_ms,
                dynamic_far_ms: reference.far_ms,
                ran_dynamic_far_ms: if ran { reference.far_ms } else { 0.0 },
                far_yield,
                dynamic_far_td: reference.far_td.len(),
                kept_far_td: reference.far_td.iter().filter(|i| found.contains(i)).count(),
                far_only_td: reference.far_only.len(),
                kept_far_only_td: reference.far_only.iter().filter(|i| found.contains(i)).count(),
                dynamic_yield: reference.far_yield.len(),
                dynamic_yield_true: reference.yield_true,
                kept_yield,
            };
            match phases.last_mut() {
                Some(p) if p.phase == d.phase => p.add(&row),
                _ => phases.push(row.clone()),
            }
            if k + 1 == n_loops {
                last_loop.add(&row);
            }
            let f = GateFrame {
                loop_index: k,
                real: k < loops.real_loops,
                frame_id: id.clone(),
                phase: d.phase.clone(),
                sr_on: ran,
                under_bar: d.under_bar,
                explore: d.explore,
                expected_yield: d.expected_yield,
                threshold: d.threshold,
                far_ms,
                far_yield,
                dynamic_yield: reference.far_yield.len(),
                dynamic_yield_true: reference.yield_true,
                dynamic_yield_scores: reference.yield_scores.clone(),
                kept_far_td: row.kept_far_td,
                dynamic_far_td: row.dynamic_far_td,
                features: d.features,
            };
            on_frame(&f);
            frames.push(f);
        }
    }
    let mut total = PhaseRow {
        phase: "all".into(),
        ..Default::default()
    };
    for p in &phases {
        total.add(p);
    }
    Ok(GateRun {
        phases,
        total,
        last_loop,
        frames,
        learner: learners.get(camera, learner.policy),
        labelled,
        mismatches,
    })
}

/// The crop count behind the `crops` feature (`1 − e^{−n/3}`).
fn crop_count(feature: f64) -> usize {
    if feature <= 0.0 {
        0
    } else {
        (-3.0 * (1.0 - feature.min(1.0 - 1e-12)).ln()).round() as usize
    }
}

/// Both gate policies on the same frames: `run` once with `learner.policy = yield`, once with
/// `paper` (every other setting as given).
pub fn compare_policies(
    pipeline: &Pipeline,
    learner: &LearnerConfig,
    source: &KittiSource,
    ids: &[String],
    loops: Loops,
    matcher: &MatchConfig,
) -> Result<Vec<(Policy, GateRun)>, ReplayError> {
    let r = references(pipeline, source, ids, matcher)?;
    Policy::ALL
        .into_iter()
        .map(|policy| {
            let cfg = LearnerConfig { policy, ..learner.clone() };
            Ok((policy, run_with(pipeline, &cfg, source, ids, loops, matcher, &r, |_| {})?))
        })
        .collect()
}

/// The two gates side by side as a Markdown table: per policy and phase (then the last loop and
/// the whole run) the activation, the far true detections found (labelled frames; and of them
/// those only the far pass finds, `near` misses them, per second of far path), the far-pass
/// yield per second of far path, and the far path's time per frame. Far-path time is
/// dynamic's measured time on the frames a gate ran (the same computation), so both gates are
/// charged alike whatever the machine's load did between them.
pub fn policy_table(runs: &[(Policy, GateRun)]) -> String {
    let mut s = String::from(
        "| gate | phase | frames | activation | far TD found (of dynamic's) | of them only the far pass finds | far-pass-only TD per s of far path | far-pass yield | yield per s of far path | far-path ms per frame |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for (policy, run) in runs {
        for p in run.phases.iter().chain([&run.last_loop, &run.total]) {
            let far_s = p.ran_dynamic_far_ms / 1000.0;
            let per_s = |n: usize| {
                if far_s > 0.0 {
                    format!("{:.2}", n as f64 / far_s)
                } else {
                    "–".into()
                }
            };
            let (td, only, only_s) = if run.labelled {
                (
                    format!("{}/{}", p.kept_far_td, p.dynamic_far_td),
                    format!("{}/{}", p.kept_far_only_td, p.far_only_td),
                    per_s(p.kept_far_only_td),
                )
            } else {
                ("–".into(), "–".into(), "–".into())
            };
            s.push_str(&format!(
                "| {policy} | {} | {} | {:.0} % | {td} | {only} | {only_s} | {} | {} | {:.0} |\n",
                p.phase,
                p.frames,
                p.activation() * 100.0,
                p.far_yield,
                per_s(p.far_yield),
                ratio_f(p.ran_dynamic_far_ms, p.frames),
            ));
        }
    }
    s
}

fn ratio_f(a: f64, b: usize) -> f64 {
    if b == 0 {
        0.0
    } else {
        a / b as f64
    }
}

/// The run as a Markdown table (one row per phase, then the last loop and the whole run).
pub fn table(run: &GateRun) -> String {
    let mut s = String::from(
        "| phase | frames | activation | explored | far ms/pass (measured) | far cost vs dynamic | yield/ms | far TD kept | far-pass-only TD kept | dynamic's yield kept (true) |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let frac = |a: usize, b: usize| format!("{a}/{b}");
    for p in run.phases.iter().chain([&run.last_loop, &run.total]) {
        s.push_str(&format!(
            "| {} | {} | {:.0} % | {} | {:.0} | {:.0} % | {:.2e} | {} | {} | {} ({}) |\n",
            p.phase,
            p.frames,
            p.activation() * 100.0,
            p.explored,
            p.mean_far_ms(),
            p.cost_share() * 100.0,
            p.yield_per_ms(),
            frac(p.kept_far_td, p.dynamic_far_td),
            frac(p.kept_far_only_td, p.far_only_td),
            frac(p.kept_yield, p.dynamic_yield),
            p.dynamic_yield_true,
        ));
    }
    s
}
