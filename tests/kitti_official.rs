//! `--protocol kitti-official` against the third-party evaluator (OpenPCDet's
//! `kitti_object_eval_python`), on the shared frames' labels and farsight's committed detections
//! (`tests/fixtures/kitti_official/`, provenance and regeneration in its README).
//!
//! Two checks per mode, class and difficulty:
//! 1. **Exact.** The official code picks its 41 thresholds among the true detections' scores by
//!    rank (`get_thresholds`) and sums `prec[1..41] / 40`. Modelled here on our own operating
//!    points, for the frames given once and given `repeat` times, it gives the fixture's numbers
//!    to 1e-9: our per-threshold true/false/missed counts are the official ones.
//! 2. **Parity.** Our AP_R40 at real recall steps against the official figure with every frame
//!    repeated (where its sampling lands on real recall steps), within what the remaining
//!    sampling artefact explains, and the modes rank the same.

mod common;

use std::collections::BTreeMap;
use std::path::PathBuf;

use farsight::eval::kitti::{KittiDir, KittiLabel};
use farsight::eval::matching::Protocol;
use farsight::eval::official::{KittiClass, OfficialEvaluator, OfficialStats, OfficialSummary};
use farsight::eval::report::{self, DatasetInfo, FrameRecord, ModeRun};
use farsight::frame::{BBox, Branch, Detection};
use farsight::pipeline::{Mode, StageTimings};
use serde_json::Value;

const DIFFICULTIES: [&str; 3] = ["easy", "moderate", "hard"];
const MODES: [&str; 3] = ["baseline", "sahi", "adaptive"];

fn fixture(name: &str) -> Value {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/kitti_official")
        .join(name);
    serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap()
}

/// The committed detections of one mode, per frame.
fn detections(all: &Value, mode: &str) -> BTreeMap<String, Vec<Detection>> {
    all["modes"][mode]
        .as_object()
        .unwrap()
        .iter()
        .map(|(frame, ds)| {
            let ds = ds
                .as_array()
                .unwrap()
                .iter()
                .map(|d| {
                    let b: Vec<f32> = d["bbox"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
                    Detection {
                        bbox: BBox::new(b[0], b[1], b[2], b[3]),
                        score: d["score"].as_f64().unwrap() as f32,
                        class_id: 0,
                        class_name: d["class"].as_str().unwrap().to_string(),
                        distance_m: None,
                        branch: Branch::Near,
                        track: None,
                    }
                })
                .collect();
            (frame.clone(), ds)
        })
        .collect()
}

fn evaluate(dets: &BTreeMap<String, Vec<Detection>>, labels: &BTreeMap<String, Vec<KittiLabel>>) -> OfficialSummary {
    let mut e = OfficialEvaluator::new();
    for (frame, l) in labels {
        e.add_frame(dets.get(frame).map_or(&[][..], Vec::as_slice), l);
    }
    e.summary()
}

/// The official AP_R40 (percent) of these figures with every frame given `repeat` times: its
/// `get_thresholds` over the true detections' scores (each `repeat` times) and `repeat` × the
/// valid labels, the precision at each chosen threshold (the counts scale by `repeat`, their
/// ratio does not), interpolated to the right, `sum(prec[1:41]) / 40 * 100`.
fn official_sampling(s: &OfficialStats, repeat: usize) -> f64 {
    let n = s.gt * repeat;
    let mut scores: Vec<f64> = s.true_scores.iter().flat_map(|&x| std::iter::repeat_n(x, repeat)).collect();
    scores.sort_by(|a, b| b.total_cmp(a));
    let mut thresholds = Vec::new();
    let mut current = 0.0f64;
    for (i, &score) in scores.iter().enumerate() {
        let last = i + 1 == scores.len();
        let l = (i + 1) as f64 / n as f64;
        let r = if last { l } else { (i + 2) as f64 / n as f64 };
        if (r - current) < (current - l) && !last {
            continue;
        }
        thresholds.push(score);
        current += 1.0 / (41.0 - 1.0);
    }
    assert!(
        thresholds.len() <= 41,
        "{} {}: {} thresholds",
        s.class,
        s.difficulty,
        thresholds.len()
    );
    let mut prec = [0.0f64; 41];
    for (i, t) in thresholds.iter().enumerate() {
        let p = s
            .curve
            .iter()
            .find(|p| p.score == *t)
            .expect("every true score is an operating point");
        prec[i] = p.tp as f64 / (p.tp + p.fp) as f64;
    }
    for i in (0..thresholds.len()).rev() {
        if i + 1 < thresholds.len() {
            prec[i] = prec[i].max(prec[i + 1]);
        }
    }
    let mut sum = 0.0;
    for p in &prec[1..41] {
        sum += p;
    }
    sum / 40.0 * 100.0
}

/// What the official figure on repeated frames still adds to real recall steps: it always keeps
/// the lowest true score as one more threshold, an extra recall point worth the precision there
/// ÷ 40, unless the last true detection's recall falls exactly on a k/40 step.
fn extra_point(s: &OfficialStats) -> f64 {
    let (m, n) = (s.true_scores.len(), s.gt);
    if m == 0 || (40 * m) % n == 0 {
        return 0.0;
    }
    let lowest = s.true_scores.iter().copied().fold(f64::INFINITY, f64::min);
    let p = s.curve.iter().find(|p| p.score == lowest).unwrap();
    100.0 * p.tp as f64 / (p.tp + p.fp) as f64 / 40.0
}

#[test]
fn kitti_official_matches_the_third_party_evaluator() {
    let Some(data) = common::require_shared("kitti_official_matches_the_third_party_evaluator") else {
        return;
    };
    let dir = KittiDir::new(data.join("kitti/object"));
    let official = fixture("official_r40.json");
    let dets = fixture("detections.json");
    let repeat = official["repeat"].as_u64().unwrap() as usize;
    let frames: Vec<String> = dets["modes"]["baseline"].as_object().unwrap().keys().cloned().collect();
    assert_eq!(frames.len(), official["frames"].as_u64().unwrap() as usize);
    let labels: BTreeMap<String, Vec<KittiLabel>> = frames.iter().map(|f| (f.clone(), dir.labels(f).unwrap())).collect();

    let mut ours: BTreeMap<(&str, &str, &str), f64> = BTreeMap::new();
    let mut theirs: BTreeMap<(&str, &str, &str), f64> = BTreeMap::new();
    eprintln!("| mode | class | difficulty | valid | true/valid · false | ours AP_R40 | official ×{repeat} | forced point | official ×1 (deflated) |");
    eprintln!("|---|---|---|---|---|---|---|---|---|");
    for mode in MODES {
        let s = evaluate(&detections(&dets, mode), &labels);
        assert_eq!(s.frames, 17);
        for class in KittiClass::ALL {
            for diff in DIFFICULTIES {
                let row = s.get(class, diff).unwrap();
                let want = |r: usize| official["ap_r40"][r.to_string()][mode][class.name()][diff].as_f64().unwrap();
                // 1. Exact: the official sampling on our operating points, once and repeated.
                for r in [1, repeat] {
                    let got = official_sampling(row, r);
                    assert!(
                        (got - want(r)).abs() < 1e-9,
                        "{mode} {} {diff} ×{r}: modelled {got} vs official {}",
                        class.name(),
                        want(r)
                    );
                }
                // 2. Parity: real recall steps against the repeated official figure, which adds
                // only its one forced recall point (at most 100/40 = 2.5 points).
                let real = 100.0 * row.ap_r40.unwrap_or(0.0);
                let extra = extra_point(row);
                assert!(extra <= 2.5);
                assert!(
                    (want(repeat) - (real + extra)).abs() < 1e-9,
                    "{mode} {} {diff}: ours {real:.3} + forced point {extra:.3} vs official ×{repeat} {:.3}",
                    class.name(),
                    want(repeat)
                );
                eprintln!(
                    "| {mode} | {} | {diff} | {} | {}/{} · {} | {real:.2} | {:.2} | {extra:.2} | {:.2} |",
                    class.name(),
                    row.gt,
                    row.tp,
                    row.gt,
                    row.fp,
                    want(repeat),
                    want(1)
                );
                ours.insert((class.name(), diff, mode), real);
                theirs.insert((class.name(), diff, mode), want(repeat));
            }
        }
    }
    // The modes rank the same by our figure and the official one (repeated frames), for every
    // class and difficulty with a difference between modes.
    for class in KittiClass::ALL {
        for diff in DIFFICULTIES {
            let rank = |m: &BTreeMap<(&str, &str, &str), f64>| {
                let mut v: Vec<(&str, f64)> = MODES.iter().map(|&mode| (mode, m[&(class.name(), diff, mode)])).collect();
                v.sort_by(|a, b| b.1.total_cmp(&a.1));
                v.into_iter().map(|x| x.0).collect::<Vec<_>>()
            };
            let distinct = MODES
                .iter()
                .map(|&mode| (theirs[&(class.name(), diff, mode)] * 1e6).round() as i64)
                .collect::<std::collections::BTreeSet<_>>()
                .len();
            if distinct == MODES.len() {
                assert_eq!(rank(&ours), rank(&theirs), "{} {diff}", class.name());
            }
        }
    }
}

#[test]
fn the_report_gains_the_official_section_only_under_kitti_official() {
    let Some(data) = common::require_shared("the_report_gains_the_official_section_only_under_kitti_official") else {
        return;
    };
    let dir = KittiDir::new(data.join("kitti/object"));
    let dets = detections(&fixture("detections.json"), "sahi");
    let labels: BTreeMap<String, Vec<KittiLabel>> = dets.keys().map(|f| (f.clone(), dir.labels(f).unwrap())).collect();
    let runs = [ModeRun {
        mode: Mode::Sahi,
        streamed: None,
        frames: dets
            .iter()
            .map(|(frame, d)| FrameRecord {
                frame_id: frame.clone(),
                width: 1242,
                height: 375,
                stereo: false,
                detections: d.clone(),
                tiles: Vec::new(),
                timings: StageTimings::default(),
                client_ms: 0.0,
                ..Default::default()
            })
            .collect(),
    }];
    let info = DatasetInfo {
        path: String::new(),
        layout: "object".into(),
        frames: 17,
        labelled_frames: 17,
        stereo_frames: 1,
        resample: 1.0,
    };
    let build = |p: Protocol| report::build("test", info.clone(), &runs, &labels, p, 0.5, None);
    let (grouped, official) = (build(Protocol::Kitti), build(Protocol::KittiOfficial));
    let (gj, oj) = (serde_json::to_value(&grouped).unwrap(), serde_json::to_value(&official).unwrap());
    // The grouped figures stay those of `kitti`; the official ones come only with `kitti-official`.
    assert_eq!(gj["modes"][0]["eval"]["iou"], oj["modes"][0]["eval"]["iou"]);
    assert_eq!(gj["modes"][0]["eval"]["kitti_iou"], oj["modes"][0]["eval"]["kitti_iou"]);
    assert!(gj["modes"][0]["eval"].get("official").is_none());
    assert_eq!(oj["protocol"], "kitti-official");
    let rows = oj["modes"][0]["eval"]["official"]["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 9);
    let car = rows.iter().find(|r| r["class"] == "Car" && r["difficulty"] == "moderate").unwrap();
    assert_eq!(
        (car["gt"].as_u64(), car["tp"].as_u64(), car["fp"].as_u64()),
        (Some(21), Some(18), Some(13))
    );
    assert!((car["ap_r40"].as_f64().unwrap() - 0.75908).abs() < 1e-5, "{}", car["ap_r40"]);
    let heading = "## KITTI official protocol";
    let md = official.markdown();
    assert!(
        md.contains(heading) && md.contains("| sahi | 0.729 · 10/12 · 6 | 0.759 · 18/21 · 13 |"),
        "{md}"
    );
    assert!(!grouped.markdown().contains(heading));
    assert!("kitti-official".parse::<Protocol>().is_ok());
    let err = "kitti_official".parse::<Protocol>().unwrap_err();
    assert!(err.contains("kitti_official") && err.contains("kitti-official"), "{err}");
}
