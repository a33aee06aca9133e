//! Tracks across frames (`stages::track`, docs/ARCHITECTURE.md "Tracks") on real KITTI frames:
//!
//! * closing speed on odometry 00 (20 real stereo frames, 10 Hz, ego motion from poses/00.txt):
//!   the lead car in the ego lane drives with us, the oncoming car closes faster than we drive and
//!   its time to contact falls frame by frame (in process, mode `baseline`, as `farsight eval` runs
//!   a sequence);
//! * track identity through a real sidecar's `DetectStream`: crops of a real frame that slide a
//!   known number of pixels per frame, one car hidden for two frames (it keeps its id) and one for
//!   longer than `track.max_missed_frames` (it comes back under a new id, never one used before);
//! * unary `Detect` with and without a `stream_id`, and bad input: a camera size change mid-stream,
//!   time stamps going backwards, more cameras on one stream than allowed.

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use farsight::eval::kitti::KittiSource;
use farsight::eval::record::FrameRecord;
use farsight::eval::replay::{self, KittiFrames, RunOptions};
use farsight::frame::{BBox, Detection};
use farsight::pipeline::Mode;

const SEQ: &str = "kitti/odometry/sequences/00";

/// Frame 000000's boxes of the two cars (issue 21), full-frame pixels.
const LEAD: [f32; 4] = [579.0, 178.0, 601.0, 196.0];
const ONCOMING: [f32; 4] = [480.0, 181.0, 512.0, 205.0];

fn bbox(b: [f32; 4]) -> BBox {
    BBox::new(b[0], b[1], b[2], b[3])
}

fn median(mut v: Vec<f32>) -> f32 {
    v.sort_by(f32::total_cmp);
    if v.is_empty() {
        return f32::NAN;
    }
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// The ego speed from KITTI's poses (translation between frames ÷ time between them), m/s.
fn ego_speed(seq: &Path, poses: &Path) -> f32 {
    let text = std::fs::read_to_string(poses).unwrap();
    let t: Vec<[f64; 3]> = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            [v[3], v[7], v[11]]
        })
        .collect();
    let times: Vec<f64> = std::fs::read_to_string(seq.join("times.txt"))
        .unwrap()
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| l.trim().parse().unwrap())
        .collect();
    let speeds: Vec<f32> = (1..t.len())
        .map(|i| {
            let d = ((t[i][0] - t[i - 1][0]).powi(2) + (t[i][1] - t[i - 1][1]).powi(2) + (t[i][2] - t[i - 1][2]).powi(2)).sqrt();
            (d / (times[i] - times[i - 1])) as f32
        })
        .collect();
    median(speeds)
}

/// One track's frames: (frame index, detection).
type TrackFrames = Vec<(usize, Detection)>;

fn tracks_of(records: &[FrameRecord]) -> BTreeMap<u64, TrackFrames> {
    let mut out: BTreeMap<u64, TrackFrames> = BTreeMap::new();
    for (i, r) in records.iter().enumerate() {
        for d in &r.detections {
            if let Some(t) = &d.track {
                out.entry(t.id).or_default().push((i, d.clone()));
            }
        }
    }
    out
}

/// The id of the track whose frame-0 box overlaps `b` best.
fn track_at(records: &[FrameRecord], b: [f32; 4]) -> u64 {
    let b = bbox(b);
    let best = records[0]
        .detections
        .iter()
        .filter(|d| d.track.is_some())
        .max_by(|x, y| x.bbox.iou(&b).total_cmp(&y.bbox.iou(&b)))
        .unwrap_or_else(|| panic!("no tracked detection in frame 0: {:?}", records[0].detections));
    assert!(
        best.bbox.iou(&b) > 0.5,
        "no detection at {b:?} in frame 0: {:?}",
        records[0].detections
    );
    best.track.unwrap().id
}

/// A table row per track of at least 3 frames: frames, id, class, distances, median closing
/// speed, time to contact first → last.
fn table(tracks: &BTreeMap<u64, TrackFrames>) -> String {
    let mut s = String::from("| track | class | frames | distance first → last (m) | median closing speed (m/s) | TTC first → last (s) |\n|---|---|---|---|---|---|\n");
    for (id, f) in tracks.iter().filter(|(_, f)| f.len() >= 3) {
        let st = |d: &Detection| d.track.unwrap();
        let z = |d: &Detection| st(d).distance_m.map_or("-".into(), |z| format!("{z:.1}"));
        let closing: Vec<f32> = f.iter().filter_map(|(_, d)| st(d).closing_speed_mps).collect();
        let ttc: Vec<f32> = f.iter().filter_map(|(_, d)| st(d).time_to_contact_s).collect();
        s.push_str(&format!(
            "| {id} | {} | {}–{} ({}) | {} → {} | {} | {} |\n",
            f[0].1.class_name,
            f[0].0,
            f[f.len() - 1].0,
            f.len(),
            z(&f[0].1),
            z(&f[f.len() - 1].1),
            if closing.is_empty() {
                "-".into()
            } else {
                format!("{:.1} ({} frames)", median(closing.clone()), closing.len())
            },
            match (ttc.first(), ttc.last()) {
                (Some(a), Some(b)) => format!("{a:.2} → {b:.2} ({} frames)", ttc.len()),
                _ => "-".into(),
            }
        ));
    }
    s
}

#[test]
fn closing_speeds_on_odometry_00() {
    let Some(data) = common::require_shared("closing_speeds_on_odometry_00") else {
        return;
    };
    let seq = data.join(SEQ);
    let ego = ego_speed(&seq, &data.join("kitti/odometry/poses/00.txt"));
    assert!((8.0..8.8).contains(&ego), "ego speed from the poses: {ego} m/s");
    let pipeline = common::pipeline();
    let source = KittiSource::open(&seq).unwrap();
    let frames = KittiFrames {
        ids: source.frame_ids().unwrap(),
        source,
    };
    assert_eq!(frames.ids.len(), 20);
    // baseline: the large detector on the full frame finds both cars on every frame they are in.
    let mode: Mode = std::env::var("FARSIGHT_TRACK_MODE").unwrap_or("baseline".into()).parse().unwrap();
    let records = replay::run_source(
        pipeline,
        &farsight::config::Config::load_with_env(None, Vec::new()).unwrap().learner,
        &frames,
        mode,
        &RunOptions::default(),
        |_, _| {},
    )
    .unwrap();
    let tracks = tracks_of(&records);
    eprintln!("ego speed {ego:.2} m/s; mode {mode}\n{}", table(&tracks));
    for (id, f) in &tracks {
        let rows: Vec<String> = f
            .iter()
            .map(|(i, d)| {
                let t = d.track.unwrap();
                format!(
                    "{i}:[{:.0},{:.0},{:.0},{:.0}] z={:?} zf={:?} c={:?} ttc={:?}",
                    d.bbox.x1, d.bbox.y1, d.bbox.x2, d.bbox.y2, d.distance_m, t.distance_m, t.closing_speed_mps, t.time_to_contact_s
                )
            })
            .collect();
        eprintln!("track {id} {}: {}", f[0].1.class_name, rows.join(" "));
    }

    // The lead car: one id over at least 15 frames, with us (|closing speed| small).
    let lead = track_at(&records, LEAD);
    let f = &tracks[&lead];
    assert!(f.len() >= 15, "lead car track {lead}: {} frames", f.len());
    let closing: Vec<f32> = f.iter().filter_map(|(_, d)| d.track.unwrap().closing_speed_mps).collect();
    let m = median(closing.iter().map(|c| c.abs()).collect());
    assert!(m <= 3.0, "lead car: median |closing speed| {m} m/s ({closing:?})");

    // The oncoming car: one id until it leaves the frame, closing faster than we drive, its time
    // to contact falling frame by frame.
    let oncoming = track_at(&records, ONCOMING);
    let f = &tracks[&oncoming];
    let last = f.last().unwrap().0;
    let later: Vec<&Detection> = records[last + 1..]
        .iter()
        .flat_map(|r| r.detections.iter())
        .filter(|d| d.bbox.x1 < 400.0 && d.bbox.height() > 40.0)
        .collect();
    assert!(
        later.is_empty(),
        "the oncoming car (track {oncoming}, frames 0–{last}) is seen again later: {later:?}"
    );
    let frames: Vec<usize> = f.iter().map(|(i, _)| *i).collect();
    assert_eq!(
        frames,
        (0..=last).collect::<Vec<_>>(),
        "oncoming car track {oncoming}: frames {frames:?}"
    );
    assert!(last >= 10, "oncoming car track {oncoming} ends at frame {last}");
    let closing: Vec<f32> = f.iter().filter_map(|(_, d)| d.track.unwrap().closing_speed_mps).collect();
    let m = median(closing.clone());
    assert!(m > ego, "oncoming car: median closing speed {m} m/s, ego {ego} m/s ({closing:?})");
    let ttc: Vec<f32> = f.iter().filter_map(|(_, d)| d.track.unwrap().time_to_contact_s).collect();
    assert!(ttc.len() >= 8, "oncoming car: time to contact on {} frames", ttc.len());
    assert!(
        ttc.windows(2).all(|w| w[1] < w[0]),
        "oncoming car: time to contact does not fall: {ttc:?}"
    );
}
