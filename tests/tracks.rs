//! Tracks across frames (`stages::track`, docs/ARCHITECTURE.md "Tracks") on real KITTI frames:
//!
//! * closing speed on odometry 00 (20 real stereo frames, 10 Hz, ego motion from poses/00.txt):
//!   the lead car in the ego lane drives with us, the oncoming car closes faster than we drive and
//!   its time to contact falls frame by frame (in process, mode `adaptive`, as `farsight eval` runs
//!   a sequence);
//! * track identity through a real sidecar's `DetectStream`: crops of a real frame that slide a
//!   known number of pixels per frame, one car hidden for two frames (it keeps its id) and one for
//!   longer than `track.max_missed_frames` (it comes back under a new id, never one used before);
//! * the far pass placed by tracks on odometry 00 against dynamic's: what it keeps at half the
//!   far pixels, and that with the sweep over every frame it loses nothing;
//! * unary `Detect` with and without a `stream_id`, and bad input: a camera size change mid-stream,
//!   time stamps going backwards, more cameras on one stream than allowed.

mod common;

use std::collections::{BTreeMap, HashSet};
use std::path::Path;

use farsight::eval::kitti::KittiSource;
use farsight::eval::record::FrameRecord;
use farsight::eval::replay::{self, KittiFrames, RunOptions};
use farsight::eval::tracked;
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
    // The default mode, adaptive: its near detector finds both cars on every frame they are in
    // (baseline does too: FARSIGHT_TRACK_MODE=baseline).
    let mode: Mode = std::env::var("FARSIGHT_TRACK_MODE")
        .unwrap_or_else(|_| "adaptive".into())
        .parse()
        .unwrap();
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

    // The results files carry every detection's track: results_<mode>.json (COCO results) and
    // the --kitti-results side files, line for line beside the result lines.
    let run = farsight::eval::record::ModeRun::new(mode, records);
    let coco = farsight::eval::report::coco_results(&run);
    let ids_in_json: Vec<u64> = coco.as_array().unwrap().iter().filter_map(|r| r["track"]["id"].as_u64()).collect();
    for (name, id, frames) in [("lead", lead, 15), ("oncoming", oncoming, 11)] {
        let n = ids_in_json.iter().filter(|&&i| i == id).count();
        assert!(n >= frames, "{name} car track {id} in results_{mode}.json on {n} detections");
    }
    let closing_in_json: Vec<f64> = coco
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["track"]["id"].as_u64() == Some(oncoming))
        .filter_map(|r| r["track"]["closing_speed_mps"].as_f64())
        .collect();
    assert!(
        median(closing_in_json.iter().map(|&c| c as f32).collect()) > ego,
        "oncoming car's closing speeds in results_{mode}.json: {closing_in_json:?}"
    );
    let dir = common::temp_db().with_extension("kitti-results");
    let written = farsight::eval::kitti_results::write(&dir, std::slice::from_ref(&run)).unwrap();
    assert_eq!(written.len(), 2, "{written:?}");
    for f in &run.frames {
        let results = std::fs::read_to_string(dir.join(mode.as_str()).join(format!("{}.txt", f.frame_id))).unwrap();
        let tracks = std::fs::read_to_string(dir.join(format!("{mode}.tracks")).join(format!("{}.txt", f.frame_id))).unwrap();
        assert_eq!(
            results.lines().count(),
            tracks.lines().count(),
            "frame {}: a track line per result line",
            f.frame_id
        );
    }
    let oncoming_lines = run
        .frames
        .iter()
        .map(|f| std::fs::read_to_string(dir.join(format!("{mode}.tracks")).join(format!("{}.txt", f.frame_id))).unwrap())
        .flat_map(|t| t.lines().map(str::to_string).collect::<Vec<_>>())
        .filter(|l| l.split(' ').next() == Some(oncoming.to_string().as_str()))
        .count();
    assert!(oncoming_lines >= 11, "the oncoming car's track on {oncoming_lines} side-file lines");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The far pass placed by tracks (`pipeline.track_crops`, docs/PERFORMANCE.md "Far crops placed
/// by tracks") on odometry 00, against `dynamic`'s far pass on every frame (IoU ≥ 0.5, within one
/// frame). Measured on this drive: with the sweep over every frame (`sweep_frames = 1`) the track
/// crops lose nothing of dynamic's (96 % kept, the rest are boxes that move by a few pixels between
/// crops); with the default sweep over 4 frames the far detector gets half the pixels and keeps
/// about 70 % — short of the ≥ 95 % asked for (most misses are 6–13 px boxes at 150–230 m that
/// flicker around the score threshold), which is why `track_crops` is off by default. Its time is
/// `farsight bench`'s to measure, not a test's.
#[test]
fn tracked_far_pass_against_dynamics_far_detections_on_odometry_00() {
    let Some(data) = common::require_shared("tracked_far_pass_against_dynamics_far_detections_on_odometry_00") else {
        return;
    };
    let source = KittiSource::open(&data.join(SEQ)).unwrap();
    let ids = source.frame_ids().unwrap();
    let frames: Vec<_> = ids.iter().map(|id| source.frame(id, 4096).unwrap()).collect();
    let times: Vec<_> = ids.iter().map(|id| source.time_s(id)).collect();
    // The default sweep (4 frames): half the far pixels, most of dynamic's far detections.
    let c = tracked::compare(common::pipeline(), &frames, &times, 1).unwrap();
    eprint!("{}", tracked::table(&c));
    assert_eq!((c.frames, c.passes, c.sweep_frames), (20, 1, 4));
    // dynamic finds far objects on this drive (109 far detections when this was written).
    assert!(c.reference >= 40, "{c:?}");
    assert!(c.kept_same_frame <= c.kept_within_one_frame && c.kept_within_one_frame <= c.reference);
    // Half the pixels: crops placed without knowing where the objects are would keep about their
    // pixel share of dynamic's far detections; placed by tracks they must keep more (0.70 of them
    // at 0.50 of the pixels when this was written).
    assert!(c.far_px_ratio <= 0.5, "{c:?}");
    assert!(
        c.kept_share > c.far_px_ratio,
        "kept {:.3} of dynamic's far detections with {:.3} of its pixels: no better than chance: {c:?}",
        c.kept_share,
        c.far_px_ratio
    );
    // The sweep over every frame: the track crops add to dynamic's crops and lose nothing.
    let mut cfg = common::config();
    cfg.pipeline.sweep_frames = 1;
    let every = farsight::pipeline::Pipeline::new(&cfg).unwrap();
    let all = tracked::compare(&every, &frames, &times, 1).unwrap();
    eprint!("{}", tracked::table(&all));
    assert_eq!(all.reference, c.reference, "dynamic's own run does not depend on the sweep");
    // Issue 21's requirement (>= 95 % of dynamic's far detections), on counts that do not depend
    // on the machine's timing (105 of 109 when this was written).
    assert!(all.kept_share >= 0.95, "{all:?}");
    assert!(
        all.kept_share > c.kept_share && all.far_px_ratio > c.far_px_ratio,
        "{all:?} vs {c:?}"
    );
}

/// Cameras one stream may track on the shared server (the default is 16).
const CAMERAS_PER_STREAM: usize = 3;

/// One real sidecar for the gRPC tests of this binary.
fn server() -> &'static common::TestServer {
    static S: std::sync::OnceLock<common::TestServer> = std::sync::OnceLock::new();
    S.get_or_init(|| {
        let mut cfg = common::config();
        cfg.server.max_cameras_per_stream = CAMERAS_PER_STREAM;
        common::TestServer::start(cfg)
    })
}

mod sliding {
    //! A synthetic sequence from a real frame: crops of odometry 00's frame 000000 that slide a
    //! known number of pixels per frame, cars hidden for a while.
    use farsight::proto::v1 as pb;
    use opencv::core::{Mat, Rect, Vector};
    use opencv::prelude::*;
    use std::path::Path;

    /// Crop width; the crop of frame `i` starts at `START + STEP·i` (objects move STEP px left per
    /// frame). Rows `TOP..TOP + HEIGHT`: a wide crop, so the near detector sees the cars larger.
    pub const WIDTH: i32 = 700;
    pub const TOP: i32 = 110;
    pub const HEIGHT: i32 = 190;
    pub const START: i32 = 300;
    pub const STEP: i32 = 8;
    pub const FRAMES: usize = 16;

    pub fn offset(i: usize) -> i32 {
        START + STEP * i as i32
    }

    pub struct Frame0 {
        left: Mat,
        right: Mat,
        calib: farsight::frame::Calibration,
    }

    pub fn load(seq: &Path) -> Frame0 {
        let read = |dir: &str| farsight::image_io::read_image("left", &seq.join(dir).join("000000.png"), 4096).unwrap();
        let text = std::fs::read_to_string(seq.join("calib.txt")).unwrap();
        let calib = farsight::eval::kitti::KittiCalib::parse("calib.txt", &text).unwrap().calibration();
        Frame0 {
            left: read("image_2"),
            right: read("image_3"),
            calib,
        }
    }

    /// Paints `b` (full-frame pixels; in the right view also `shift` px further left) with the
    /// mean colour of the road just below it.
    fn hide(img: &mut Mat, b: [i32; 4], shift: i32) {
        let below = Mat::roi(img, Rect::new(b[0], b[3] + 4, b[2] - b[0], 10))
            .unwrap()
            .try_clone()
            .unwrap();
        let colour = opencv::core::mean(&below, &opencv::core::no_array()).unwrap();
        let r = Rect::new(b[0] - shift, b[1], b[2] - b[0] + shift, b[3] - b[1]);
        opencv::imgproc::rectangle(img, r, colour, -1, opencv::imgproc::LINE_8, 0).unwrap();
    }

    fn png(m: &Mat) -> Vec<u8> {
        let mut buf = Vector::<u8>::new();
        opencv::imgcodecs::imencode(".png", m, &mut buf, &Vector::new()).unwrap();
        buf.to_vec()
    }

    /// Frame `i`: the crop at `offset(i)` of width `width`, the boxes `hidden` painted over (with
    /// their disparity `shift` in the right view), stamped `(i + 1) · 100 ms`.
    pub fn request(f: &Frame0, i: usize, width: i32, hidden: &[([i32; 4], i32)], camera: &str) -> pb::DetectRequest {
        let (mut left, mut right) = (f.left.try_clone().unwrap(), f.right.try_clone().unwrap());
        for &(b, shift) in hidden {
            hide(&mut left, b, 0);
            hide(&mut right, b, shift);
        }
        let crop = |m: &Mat| Mat::roi(m, Rect::new(offset(i), TOP, width, HEIGHT)).unwrap().try_clone().unwrap();
        let image = |m: &Mat| pb::Image {
            data: Some(pb::image::Data::Encoded(png(&crop(m)))),
        };
        let mut calib = f.calib;
        calib.cx -= f64::from(offset(i));
        calib.cy -= f64::from(TOP);
        pb::DetectRequest {
            camera_id: camera.into(),
            frame_id: format!("slide-{i:02}"),
            left: Some(image(&left)),
            right: Some(image(&right)),
            calibration: Some(pb::Calibration::from(&calib)),
            options: Some(pb::DetectOptions {
                mode: "near".into(),
                ..Default::default()
            }),
            sensor_time_ns: (i as u64 + 1) * 100_000_000,
            ..Default::default()
        }
    }
}

/// The lead car and the oncoming car in full-frame pixels, padded; their disparities (px).
const LEAD_HIDE: ([i32; 4], i32) = ([574, 172, 606, 200], 8);
const ONCOMING_HIDE: ([i32; 4], i32) = ([475, 176, 517, 209], 11);
/// Frames in which each is hidden: the lead car for 2 (it keeps its id), the oncoming one for 6,
/// longer than track.max_missed_frames = 5 (it comes back under a new id).
const LEAD_HIDDEN: [usize; 2] = [4, 5];
const ONCOMING_HIDDEN: std::ops::RangeInclusive<usize> = 7..=12;

#[test]
fn ids_follow_sliding_crops_of_a_real_frame_through_detect_stream() {
    use farsight::proto::v1 as pb;
    let Some(data) = common::require_shared("ids_follow_sliding_crops_of_a_real_frame_through_detect_stream") else {
        return;
    };
    let seq = data.join(SEQ);
    let f0 = sliding::load(&seq);
    let requests: Vec<pb::DetectRequest> = (0..sliding::FRAMES)
        .map(|i| {
            let mut hidden = Vec::new();
            if LEAD_HIDDEN.contains(&i) {
                hidden.push(LEAD_HIDE);
            }
            if ONCOMING_HIDDEN.contains(&i) {
                hidden.push(ONCOMING_HIDE);
            }
            sliding::request(&f0, i, sliding::WIDTH, &hidden, "slide")
        })
        .collect();
    let server = server();
    let rt = common::rt();
    let responses: Vec<pb::DetectResponse> = rt.block_on(async {
        let mut c = farsight::serve::client::perception(&server.url(), &Default::default())
            .await
            .unwrap();
        let mut s = c.detect_stream(tokio_stream::iter(requests)).await.unwrap().into_inner();
        let mut out = Vec::new();
        while let Some(r) = s.message().await.unwrap() {
            out.push(r);
        }
        out
    });
    assert_eq!(responses.len(), sliding::FRAMES);

    // Every tracked box, moved back by its crop's offset, in full-frame pixels.
    let mut by_id: BTreeMap<u64, Vec<(usize, BBox)>> = BTreeMap::new();
    for (i, r) in responses.iter().enumerate() {
        assert_eq!(r.tracks_reset, "", "frame {i}");
        for d in &r.detections {
            let t = d.track.unwrap_or_else(|| panic!("frame {i}: a detection without a track: {d:?}"));
            let b = d.r#box.unwrap();
            let dx = sliding::offset(i) as f32;
            let dy = sliding::TOP as f32;
            by_id
                .entry(t.id)
                .or_default()
                .push((i, BBox::new(b.x1 + dx, b.y1 + dy, b.x2 + dx, b.y2 + dy)));
            assert!(t.age as usize <= i + 1 && t.hits <= t.age, "frame {i}: {t:?}");
        }
    }
    let summary: Vec<String> = by_id
        .iter()
        .map(|(id, v)| format!("{id}: frames {:?} first {:?}", v.iter().map(|x| x.0).collect::<Vec<_>>(), v[0].1))
        .collect();
    eprintln!("tracks:\n{}", summary.join("\n"));
    // One object per id: every box of an id lies where its first one was (the scene is still):
    // its centre within one box size of the first box's.
    for (id, v) in &by_id {
        let c = |b: &BBox| ((b.x1 + b.x2) / 2.0, (b.y1 + b.y2) / 2.0);
        let (c0, size) = (c(&v[0].1), v[0].1.width().max(v[0].1.height()));
        for (i, b) in v {
            let ci = c(b);
            let off = ((ci.0 - c0.0).powi(2) + (ci.1 - c0.1).powi(2)).sqrt();
            assert!(
                off <= size,
                "track {id} jumps to another object in frame {i}: {b:?} vs {:?}",
                v[0].1
            );
        }
    }
    // Ids are handed out in order and never again: a larger id never began before a smaller one.
    let starts: Vec<usize> = by_id.values().map(|v| v[0].0).collect();
    assert!(starts.windows(2).all(|w| w[0] <= w[1]), "ids by first frame: {starts:?}");
    let ids_at = |b: [f32; 4]| -> Vec<(u64, Vec<usize>)> {
        by_id
            .iter()
            .filter(|(_, v)| v[0].1.iou(&bbox(b)) > 0.3)
            .map(|(id, v)| (*id, v.iter().map(|x| x.0).collect()))
            .collect()
    };
    // The lead car: one id over all frames, the two hidden ones bridged.
    let lead = ids_at(LEAD);
    assert_eq!(lead.len(), 1, "lead car tracks: {lead:?}");
    let seen: Vec<usize> = lead[0].1.clone();
    assert!(
        seen.iter().all(|i| !LEAD_HIDDEN.contains(i)),
        "the hidden lead car was detected: {seen:?}"
    );
    assert!(
        seen.contains(&3) && seen.iter().any(|&i| i > 5) && seen.len() >= 12,
        "lead car frames {seen:?}"
    );
    // The oncoming car: one id before it was hidden, a new one after, never one used before.
    let oncoming = ids_at(ONCOMING);
    assert_eq!(oncoming.len(), 2, "oncoming car tracks: {oncoming:?}");
    let (before, after) = (&oncoming[0], &oncoming[1]);
    assert!(before.1.iter().all(|&i| i < 7) && before.1.len() >= 6, "{before:?}");
    assert!(after.1.iter().all(|&i| i > 12) && after.1.len() >= 2, "{after:?}");
    let first_frame = |id: u64| by_id[&id][0].0;
    for (id, v) in &by_id {
        if *id != after.0 && v[0].0 < 13 {
            assert!(*id < after.0, "id {} was given before frame 13 (to track {id})", after.0);
        }
    }
    assert_eq!(first_frame(after.0), 13);
}

#[test]
fn unary_stream_ids_size_changes_time_going_back_and_too_many_cameras() {
    use farsight::proto::v1 as pb;
    let Some(data) = common::require_shared("unary_stream_ids_size_changes_time_going_back_and_too_many_cameras") else {
        return;
    };
    let f0 = sliding::load(&data.join(SEQ));
    let frame = |i: usize, width: i32, camera: &str| sliding::request(&f0, i, width, &[], camera);
    let rt = common::rt();
    let url = server().url();
    rt.block_on(async {
        let mut c = farsight::serve::client::perception(&url, &Default::default()).await.unwrap();
        // Unary without a stream_id: no tracks.
        let r = c.detect(frame(0, sliding::WIDTH, "unary")).await.unwrap().into_inner();
        assert!(
            !r.detections.is_empty() && r.detections.iter().all(|d| d.track.is_none()),
            "{:?}",
            r.detections
        );
        // Unary calls naming one stream share its tracks.
        let named = |i: usize| pb::DetectRequest {
            stream_id: "session-1".into(),
            ..frame(i, sliding::WIDTH, "unary")
        };
        let a = c.detect(named(0)).await.unwrap().into_inner();
        let b = c.detect(named(1)).await.unwrap().into_inner();
        let ids = |r: &pb::DetectResponse| r.detections.iter().filter_map(|d| d.track.map(|t| t.id)).collect::<HashSet<u64>>();
        assert!(
            a.detections.iter().all(|d| d.track.is_some_and(|t| t.age == 1)),
            "{:?}",
            a.detections
        );
        let kept: Vec<pb::Track> = b.detections.iter().filter_map(|d| d.track).filter(|t| t.age == 2).collect();
        assert!(
            kept.len() >= 2 && kept.iter().all(|t| ids(&a).contains(&t.id)),
            "{kept:?} vs {:?}",
            ids(&a)
        );
        let e = c
            .detect(pb::DetectRequest {
                stream_id: "x".repeat(200),
                ..frame(0, sliding::WIDTH, "unary")
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().starts_with("stream_id: 200 bytes, at most 128"), "{}", e.message());

        // One stream: a new image size, then a time stamp before the previous one: each resets
        // the camera's tracks (new ids, age 1), named in the answer; the stream goes on.
        let mut back = frame(4, 640, "cam");
        back.sensor_time_ns = 1;
        let reqs = vec![
            frame(0, sliding::WIDTH, "cam"),
            frame(1, sliding::WIDTH, "cam"),
            frame(2, 640, "cam"),
            frame(3, 640, "cam"),
            back,
        ];
        let mut s = c.detect_stream(tokio_stream::iter(reqs)).await.unwrap().into_inner();
        let mut out = Vec::new();
        while let Some(r) = s.message().await.unwrap() {
            out.push(r);
        }
        let resets: Vec<&str> = out.iter().map(|r| r.tracks_reset.as_str()).collect();
        assert_eq!(resets, ["", "", "image_size", "", "time_backwards"]);
        let mut before: HashSet<u64> = HashSet::new();
        for (i, r) in out.iter().enumerate() {
            let now = ids(r);
            if !r.tracks_reset.is_empty() {
                assert!(
                    now.iter().all(|id| !before.contains(id)),
                    "frame {i}: an id came back after a reset"
                );
                assert!(r.detections.iter().all(|d| d.track.is_some_and(|t| t.age == 1)), "frame {i}");
            }
            before.extend(now);
        }
        assert!(
            out[3].detections.iter().any(|d| d.track.is_some_and(|t| t.age == 2)),
            "tracks go on after the reset"
        );

        // More cameras on one stream than server.max_cameras_per_stream: RESOURCE_EXHAUSTED for
        // the first one too many, before any work on it.
        let reqs: Vec<pb::DetectRequest> = (0..=CAMERAS_PER_STREAM).map(|k| frame(0, 640, &format!("cam-{k}"))).collect();
        let mut s = c.detect_stream(tokio_stream::iter(reqs)).await.unwrap().into_inner();
        for k in 0..CAMERAS_PER_STREAM {
            assert!(s.message().await.unwrap().is_some(), "camera {k}");
        }
        let e = s.message().await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
        assert!(
            e.message()
                .starts_with("camera_id: this stream already tracks 3 cameras (server.max_cameras_per_stream)"),
            "{}",
            e.message()
        );
    });
}
