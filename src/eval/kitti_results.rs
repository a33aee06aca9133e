//! `--kitti-results DIR`: every mode's detections as KITTI object result files,
//! `DIR/<mode>/<frame>.txt`, one per frame run (empty when nothing was detected), so the official
//! devkit or `kitti-object-eval-python` can score them.
//!
//! One line per detection, 16 fields separated by spaces: type, truncated `-1`, occluded `-1`,
//! alpha `-10`, the 2-D box `x1 y1 x2 y2` (pixels), dimensions `-1 -1 -1`, location
//! `-1000 -1000 -1000`, rotation_y `-10`, score (higher is surer). Numbers are written as the
//! shortest decimal that reads back as the same `f32`, so an evaluator reading the files sees
//! exactly the boxes and scores the report scored (see [`crate::eval::official::as_read`]).
//!
//! On a sequence with tracks, `DIR/<mode>.tracks/<frame>.txt` beside them (a folder of its own, so
//! that tools reading every `.txt` of a mode's folder see only results) holds one line per result
//! line, in the same order: the detection's track `id age hits distance_m closing_speed_mps
//! time_to_contact_s`, `-` for a value the track does not have yet, and `-1` alone for a
//! detection without a track.
//!
//! Types ([`kitti_type`], shared with the official protocol): car → Car, truck → Truck, bus → Van (KITTI has no bus type; Van is the
//! type its minibuses carry, and the official Car evaluation ignores Vans rather than counting
//! them false), person → Pedestrian, bicycle → Cyclist. Detections of other classes (motorcycle
//! included: KITTI has no motorbike type) are not written.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

pub use crate::eval::official::kitti_type;
use crate::eval::record::{FrameRecord, ModeRun};
use crate::frame::Detection;

#[derive(Debug, thiserror::Error)]
pub enum KittiResultsError {
    #[error("--kitti-results: cannot write {path}: {source}")]
    Write { path: String, source: std::io::Error },
}

/// One detection as a result line (no newline); `None` for classes not written.
pub fn line(d: &Detection) -> Option<String> {
    let t = kitti_type(&d.class_name)?;
    let b = &d.bbox;
    Some(format!(
        "{t} -1 -1 -10 {} {} {} {} -1 -1 -1 -1000 -1000 -1000 -10 {}",
        b.x1, b.y1, b.x2, b.y2, d.score
    ))
}

/// One detection's track as a side-file line (no newline), for the detections [`line`] writes.
pub fn track_line(d: &Detection) -> Option<String> {
    kitti_type(&d.class_name)?;
    let Some(t) = &d.track else {
        return Some("-1".into());
    };
    let v = |x: Option<f32>| x.map_or("-".to_string(), |x| x.to_string());
    Some(format!(
        "{} {} {} {} {} {}",
        t.id,
        t.age,
        t.hits,
        v(t.distance_m),
        v(t.closing_speed_mps),
        v(t.time_to_contact_s)
    ))
}

/// A frame's track side-file content.
pub fn track_file(f: &FrameRecord) -> String {
    let mut s = String::new();
    for l in f.detections.iter().filter_map(track_line) {
        let _ = writeln!(s, "{l}");
    }
    s
}

/// A frame's result file content.
pub fn frame_file(f: &FrameRecord) -> String {
    let mut s = String::new();
    for l in f.detections.iter().filter_map(line) {
        let _ = writeln!(s, "{l}");
    }
    s
}

fn write_err(path: &Path) -> impl FnOnce(std::io::Error) -> KittiResultsError + '_ {
    move |source| KittiResultsError::Write {
        path: path.display().to_string(),
        source,
    }
}

/// Writes `dir/<mode>/<frame>.txt` for every frame of every run, and `dir/<mode>.tracks/` for
/// the runs whose detections carry tracks; returns the folders.
pub fn write(dir: &Path, runs: &[ModeRun]) -> Result<Vec<PathBuf>, KittiResultsError> {
    let mut folders = Vec::new();
    for run in runs {
        let folder = dir.join(run.mode.as_str());
        std::fs::create_dir_all(&folder).map_err(write_err(&folder))?;
        for f in &run.frames {
            let p = folder.join(format!("{}.txt", f.frame_id));
            std::fs::write(&p, frame_file(f)).map_err(write_err(&p))?;
        }
        folders.push(folder);
        if run.frames.iter().any(|f| f.detections.iter().any(|d| d.track.is_some())) {
            let tracks = dir.join(format!("{}.tracks", run.mode.as_str()));
            std::fs::create_dir_all(&tracks).map_err(write_err(&tracks))?;
            for f in &run.frames {
                let p = tracks.join(format!("{}.txt", f.frame_id));
                std::fs::write(&p, track_file(f)).map_err(write_err(&p))?;
            }
            folders.push(tracks);
        }
    }
    Ok(folders)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{BBox, Branch};

    #[test]
    fn sixteen_fields_and_the_class_map() {
        let d = |class: &str| Detection {
            bbox: BBox::new(10.0, 20.5, 30.25, 40.0),
            score: 0.876_54,
            class_id: 0,
            class_name: class.into(),
            distance_m: Some(42.0),
            branch: Branch::Far,
            track: None,
        };
        let l = line(&d("bus")).unwrap();
        assert_eq!(l, "Van -1 -1 -10 10 20.5 30.25 40 -1 -1 -1 -1000 -1000 -1000 -10 0.87654");
        assert_eq!(l.split(' ').count(), 16);
        for (c, t) in [("car", "Car"), ("truck", "Truck"), ("person", "Pedestrian"), ("bicycle", "Cyclist")] {
            assert!(line(&d(c)).unwrap().starts_with(&format!("{t} ")));
        }
        assert_eq!(line(&d("motorcycle")), None);
        assert_eq!(line(&d("traffic light")), None);
        // The track side line: one per result line, `-1` without a track, `-` for what a
        // track does not know yet.
        assert_eq!(track_line(&d("car")).as_deref(), Some("-1"));
        assert_eq!(track_line(&d("motorcycle")), None);
        let tracked = Detection {
            track: Some(crate::frame::TrackState {
                id: 7,
                age: 3,
                hits: 2,
                distance_m: Some(42.5),
                closing_speed_mps: None,
                time_to_contact_s: None,
                velocity_px_s: None,
            }),
            ..d("car")
        };
        assert_eq!(track_line(&tracked).as_deref(), Some("7 3 2 42.5 - -"));
    }
}
