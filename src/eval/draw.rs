//! `--draw`: the left image with SR tiles, boxes coloured by branch and their distances.

use opencv::core::{Mat, Point, Rect, Scalar, Vector};
use opencv::imgcodecs;
use opencv::imgproc;

use crate::frame::Branch;
use crate::output::FrameJson;

/// Draws tiles (yellow), near boxes (green) and far boxes (magenta) with class and distance.
pub fn overlay(left: &Mat, result: &FrameJson) -> opencv::Result<Mat> {
    let mut img = left.clone();
    for t in &result.tiles {
        let r = Rect::new(t.bbox[0], t.bbox[1], t.bbox[2] - t.bbox[0], t.bbox[3] - t.bbox[1]);
        imgproc::rectangle(&mut img, r, Scalar::new(0.0, 220.0, 255.0, 0.0), 1, imgproc::LINE_8, 0)?;
    }
    for d in &result.detections {
        let colour = match d.branch {
            Branch::Near => Scalar::new(0.0, 200.0, 0.0, 0.0),
            Branch::Far => Scalar::new(255.0, 0.0, 255.0, 0.0),
        };
        let [x1, y1, x2, y2] = d.bbox.map(|v| v.round() as i32);
        imgproc::rectangle(
            &mut img,
            Rect::new(x1, y1, (x2 - x1).max(1), (y2 - y1).max(1)),
            colour,
            2,
            imgproc::LINE_8,
            0,
        )?;
        let label = match d.distance_m {
            Some(z) => format!("{} {:.0}m", d.class, z),
            None => d.class.clone(),
        };
        imgproc::put_text(
            &mut img,
            &label,
            Point::new(x1, (y1 - 3).max(10)),
            imgproc::FONT_HERSHEY_SIMPLEX,
            0.4,
            colour,
            1,
            imgproc::LINE_AA,
            false,
        )?;
    }
    Ok(img)
}

/// Writes an image to a file (format from the extension).
pub fn write(path: &std::path::Path, img: &Mat) -> Result<(), String> {
    let p = path
        .to_str()
        .ok_or_else(|| format!("--draw: path {} is not UTF-8", path.display()))?;
    match imgcodecs::imwrite(p, img, &Vector::new()) {
        Ok(true) => Ok(()),
        Ok(false) => Err(format!("--draw: cannot write {p} (unknown image extension?)")),
        Err(e) => Err(format!("--draw: cannot write {p}: {e}")),
    }
}
