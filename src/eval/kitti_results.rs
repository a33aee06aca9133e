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

/// Writes `dir/<mode>/<frame>.txt` for every frame of every run; returns the mode folders.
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
    }
}
