//! The who-found-what galleries, the pictures to read when improving the far branch:
//!
//! - `missed_<mode>_vs_<reference>.png`: the objects `<reference>` found and `<mode>` missed, then
//!   those `<mode>` found and `<reference>` missed, each section titled with its direction and count,
//!   farthest first;
//! - `fp_far_<mode>.png`: the mode's false positives at 30 m or more (by its own distance
//!   estimate), highest score first.
//!
//! Each crop is the object with context around it (a window twice its size, at least
//! [`MIN_WINDOW_PX`] tall), drawn with the label in white, the box that found it in green and the
//! nearest box of the mode that missed it (IoU ≥ 0.1) in red. Every crop is scaled to fill its
//! cell: enlarged with nearest-neighbour sampling from 2× on (source pixels show as blocks,
//! nothing is invented), bicubic below 2×, shrunk by area averaging. Below each crop: distance,
//! pixel height and class; each mode's score (and what a near miss was counted as); the frame
//! and the scale. The files hold KITTI imagery: keep them out of the repository.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use opencv::core::{Mat, Rect, Scalar, Size, CV_8UC3};
use opencv::imgproc;
use opencv::prelude::*;

use crate::eval::kitti::KittiLabel;
use crate::eval::objects::{ObjectMode, ObjectRow, NEAR_MISS_IOU};
use crate::eval::plots::{self, Caption, PlotError};
use crate::eval::report::Report;
use crate::frame::BBox;

/// The image area of a cell, pixels.
pub const CROP_W: i32 = 240;
pub const CROP_H: i32 = 160;
/// The least height of the context window around an object, source pixels.
pub const MIN_WINDOW_PX: f32 = 32.0;
/// Crops per section at most (the count in the title says how many there were).
pub const MAX_CROPS: usize = 48;

const COLS: i32 = 6;
const GAP: i32 = 12;
const MARGIN: i32 = 16;
const LINE_H: i32 = 18;
/// Lines of text under a crop: up to four from the cell, then the frame and the scale.
const LINES: usize = 5;
const TEXT_H: i32 = LINES as i32 * LINE_H + 4;
const TITLE_H: i32 = 40;
const INK: (u8, u8, u8) = (20, 20, 20);
const GREY: (u8, u8, u8) = (105, 105, 105);

/// Colours of the boxes drawn (BGR).
fn label_colour() -> Scalar {
    Scalar::new(255.0, 255.0, 255.0, 0.0)
}
fn found_colour() -> Scalar {
    Scalar::new(60.0, 200.0, 40.0, 0.0)
}
fn missed_colour() -> Scalar {
    Scalar::new(40.0, 40.0, 230.0, 0.0)
}

/// One crop: where in which frame, the boxes on it and three lines of text.
#[derive(Debug, Clone)]
pub struct Cell {
    pub frame: String,
    /// The box the crop centres on.
    pub focus: BBox,
    pub boxes: Vec<(BBox, Scalar)>,
    /// Under the crop (up to four); a last line gives the frame and the scale.
    pub lines: Vec<String>,
}

/// A titled group of crops.
#[derive(Debug, Clone)]
pub struct Section {
    pub title: String,
    pub cells: Vec<Cell>,
    /// Cells there were before [`MAX_CROPS`] cut them.
    pub total: usize,
}

/// The context window of a box: twice its size with the crop's aspect, at least
/// [`MIN_WINDOW_PX`] tall, inside the image (`None` when the image is empty).
pub fn window(b: &BBox, img_w: i32, img_h: i32) -> Option<Rect> {
    if img_w <= 0 || img_h <= 0 {
        return None;
    }
    let aspect = CROP_W as f32 / CROP_H as f32;
    let h = (2.0 * b.height()).max(2.0 * b.width() / aspect).max(MIN_WINDOW_PX);
    let (w, h) = ((h * aspect).min(img_w as f32), h.min(img_h as f32));
    let (cx, cy) = ((b.x1 + b.x2) / 2.0, (b.y1 + b.y2) / 2.0);
    let x = (cx - w / 2.0).clamp(0.0, img_w as f32 - w);
    let y = (cy - h / 2.0).clamp(0.0, img_h as f32 - h);
    let (x, y) = (x.floor() as i32, y.floor() as i32);
    let (w, h) = (
        (w.round() as i32).clamp(1, (img_w - x).max(1)),
        (h.round() as i32).clamp(1, (img_h - y).max(1)),
    );
    Some(Rect::new(x, y, w, h))
}

/// How a window is brought to the crop size (filling it): nearest neighbour from 2× on, bicubic
/// below, area averaging when shrinking. Returns the scale and OpenCV's interpolation flag.
pub fn scaling(win: Rect) -> (f64, i32) {
    let s = (f64::from(CROP_W) / f64::from(win.width)).min(f64::from(CROP_H) / f64::from(win.height));
    let interp = if s >= 2.0 {
        imgproc::INTER_NEAREST
    } else if s > 1.0 {
        imgproc::INTER_CUBIC
    } else {
        imgproc::INTER_AREA
    };
    (s, interp)
}

fn scaling_name(s: f64) -> String {
    match s {
        s if s >= 2.0 => format!("×{s:.1} nearest"),
        s if s > 1.0 => format!("×{s:.1} bicubic"),
        s => format!("×{s:.2} area"),
    }
}

/// One crop rendered at its scale, with its boxes; returns it and the factor used.
fn render_crop(img: &Mat, cell: &Cell) -> Result<(Mat, f64), PlotError> {
    let Some(win) = window(&cell.focus, img.cols(), img.rows()) else {
        return Err(PlotError::Draw(format!("frame {}: empty image", cell.frame)));
    };
    let (s, interp) = scaling(win);
    let crop = crate::frame::region::crop(img, win)?;
    let size = Size::new(
        ((f64::from(win.width) * s).round() as i32).max(1),
        ((f64::from(win.height) * s).round() as i32).max(1),
    );
    let mut out = Mat::default();
    imgproc::resize(&crop, &mut out, size, 0.0, 0.0, interp)?;
    for (b, colour) in &cell.boxes {
        let x1 = ((f64::from(b.x1) - f64::from(win.x)) * s).round() as i32;
        let y1 = ((f64::from(b.y1) - f64::from(win.y)) * s).round() as i32;
        let x2 = ((f64::from(b.x2) - f64::from(win.x)) * s).round() as i32;
        let y2 = ((f64::from(b.y2) - f64::from(win.y)) * s).round() as i32;
        imgproc::rectangle(
            &mut out,
            Rect::new(x1, y1, (x2 - x1).max(1), (y2 - y1).max(1)),
            *colour,
            2,
            imgproc::LINE_8,
            0,
        )?;
    }
    Ok((out, s))
}

/// Draws the sections into one picture and writes it. `left` reads a frame's left image.
pub fn draw<E: Into<PlotError>>(
    path: &Path,
    heading: &[String],
    sections: &[Section],
    left: &mut impl FnMut(&str) -> Result<Mat, E>,
) -> Result<(), PlotError> {
    let cell_w = CROP_W + GAP;
    let cell_h = CROP_H + TEXT_H + GAP;
    let rows = |n: usize| (n as i32 + COLS - 1) / COLS;
    let width = 2 * MARGIN + COLS * cell_w - GAP;
    let mut height = MARGIN + heading.len() as i32 * 24 + 8;
    for s in sections {
        height += TITLE_H + rows(s.cells.len()).max(1) * cell_h;
    }
    let mut canvas = Mat::new_rows_cols_with_default(height, width, CV_8UC3, Scalar::all(255.0))?;
    let mut captions = Vec::new();
    let mut y = MARGIN;
    for (i, h) in heading.iter().enumerate() {
        captions.push(Caption {
            text: h.clone(),
            x: MARGIN,
            y,
            size: if i == 0 { 24 } else { 16 },
            rgb: INK,
        });
        y += 24;
    }
    y += 8;
    let mut images: HashMap<String, Mat> = HashMap::new();
    for s in sections {
        let more = if s.total > s.cells.len() {
            format!(" (the first {} shown)", s.cells.len())
        } else {
            String::new()
        };
        captions.push(Caption {
            text: format!("{}: {}{more}", s.title, s.total),
            x: MARGIN,
            y: y + 8,
            size: 22,
            rgb: INK,
        });
        y += TITLE_H;
        if s.cells.is_empty() {
            captions.push(Caption {
                text: "none".into(),
                x: MARGIN,
                y: y + 4,
                size: 17,
                rgb: GREY,
            });
        }
        for (k, cell) in s.cells.iter().enumerate() {
            let (cx, cy) = (MARGIN + (k as i32 % COLS) * cell_w, y + (k as i32 / COLS) * cell_h);
            imgproc::rectangle(
                &mut canvas,
                Rect::new(cx, cy, CROP_W, CROP_H),
                Scalar::all(45.0),
                imgproc::FILLED,
                imgproc::LINE_8,
                0,
            )?;
            if !images.contains_key(&cell.frame) {
                images.insert(cell.frame.clone(), left(&cell.frame).map_err(Into::into)?);
            }
            let Some(img) = images.get(&cell.frame) else { continue };
            let (crop, scale) = render_crop(img, cell)?;
            let (w, h) = (crop.cols().min(CROP_W), crop.rows().min(CROP_H));
            let (ox, oy) = (cx + (CROP_W - w) / 2, cy + (CROP_H - h) / 2);
            let src = crate::frame::region::crop(&crop, Rect::new(0, 0, w, h))?;
            let mut dst = Mat::roi_mut(&mut canvas, Rect::new(ox, oy, w, h))?;
            src.copy_to(&mut dst)?;
            let foot = format!("frame {} · {}", cell.frame, scaling_name(scale));
            let foot_at = cell.lines.len().min(LINES - 1);
            let lines = cell.lines.iter().take(foot_at).chain(std::iter::once(&foot));
            for (j, line) in lines.enumerate() {
                captions.push(Caption {
                    text: line.clone(),
                    x: cx,
                    y: cy + CROP_H + 3 + j as i32 * LINE_H,
                    size: if j == 0 { 16 } else { 14 },
                    rgb: if j == foot_at { GREY } else { INK },
                });
            }
        }
        y += rows(s.cells.len()).max(1) * cell_h;
    }
    plots::write_annotated(path, &canvas, &captions)
}

/// One mode's outcome in one or two short lines.
fn score_lines(o: Option<&ObjectMode>) -> Vec<String> {
    let Some(o) = o else { return vec!["–".into()] };
    match (o.found, o.score, o.iou) {
        (true, Some(s), _) => vec![format!("{} found it: {s:.2}", o.mode)],
        (false, Some(s), Some(iou)) => vec![
            format!("{} missed: {s:.2} @ IoU {iou:.2}", o.mode),
            o.near_miss.map_or(String::new(), |n| format!("  (that box {})", n.as_str())),
        ],
        _ => vec![format!("{} missed: no box near", o.mode)],
    }
}

fn to_box(b: [f32; 4]) -> BBox {
    BBox::new(b[0], b[1], b[2], b[3])
}

/// The crops of `objects` that `found` found and `missed` missed, farthest first.
pub fn missed_cells(objects: &[ObjectRow], found: &str, missed: &str) -> (Vec<Cell>, usize) {
    let mut rows: Vec<&ObjectRow> = objects.iter().filter(|o| o.found(found) && !o.found(missed)).collect();
    rows.sort_by(|a, b| b.distance_m.total_cmp(&a.distance_m));
    let total = rows.len();
    let cells = rows
        .into_iter()
        .take(MAX_CROPS)
        .map(|o| {
            let (f, m) = (o.outcome(found), o.outcome(missed));
            let mut boxes = vec![(to_box(o.bbox), label_colour())];
            boxes.extend(f.and_then(|x| x.bbox).map(|b| (to_box(b), found_colour())));
            boxes.extend(m.and_then(|x| x.bbox).map(|b| (to_box(b), missed_colour())));
            Cell {
                frame: o.frame.clone(),
                focus: to_box(o.bbox),
                boxes,
                lines: std::iter::once(format!("{:.0} m · {:.0} px · {}", o.distance_m, o.height_px, o.class))
                    .chain(score_lines(f))
                    .chain(score_lines(m))
                    .collect(),
            }
        })
        .collect();
    (cells, total)
}

fn heading(report: &Report, what: String, boxes: &str) -> Vec<String> {
    vec![
        what,
        format!(
            "{} labelled frames of {} · protocol {} · IoU ≥ {} · {boxes}",
            report.dataset.labelled_frames,
            report.dataset.path,
            report.protocol.as_str(),
            report.iou
        ),
        "Each crop: the object with context, scaled to the cell: nearest neighbour from ×2 (source pixels as blocks), bicubic below ×2, area averaging when shrunk.".into(),
    ]
}

/// Writes `missed_<mode>_vs_<reference>.png` for every mode but the reference and
/// `fp_far_<mode>.png` for every mode; returns the files. Nothing without labels.
pub fn write<E: Into<PlotError>>(
    out: &Path,
    report: &Report,
    labels: &BTreeMap<String, Vec<KittiLabel>>,
    mut left: impl FnMut(&str) -> Result<Mat, E>,
) -> Result<Vec<PathBuf>, PlotError> {
    let Some(reference) = report.reference.clone() else {
        return Ok(Vec::new());
    };
    let mut files = Vec::new();
    for m in report.modes.iter().filter(|m| m.mode != reference) {
        let (a, na) = missed_cells(&report.objects, &reference, &m.mode);
        let (b, nb) = missed_cells(&report.objects, &m.mode, &reference);
        let sections = [
            Section {
                title: format!("Found by {reference}, missed by {}", m.mode),
                cells: a,
                total: na,
            },
            Section {
                title: format!("Found by {}, missed by {reference}", m.mode),
                cells: b,
                total: nb,
            },
        ];
        let p = out.join(format!("missed_{}_vs_{reference}.png", m.mode));
        let what = format!("Who found what: {} vs {reference} (farthest first)", m.mode);
        let boxes =
            format!("white: label · green: the box that found it · red: nearest box of the mode that missed it (IoU ≥ {NEAR_MISS_IOU})");
        draw(&p, &heading(report, what, &boxes), &sections, &mut left)?;
        files.push(p);
    }
    for m in &report.modes {
        let total = m.far_false_positives.len();
        let cells = m
            .far_false_positives
            .iter()
            .take(MAX_CROPS)
            .map(|fp| {
                let b = to_box(fp.bbox);
                let mut boxes: Vec<(BBox, Scalar)> = labels
                    .get(&fp.frame)
                    .into_iter()
                    .flatten()
                    .filter(|l| l.class != "DontCare" && l.bbox.iou(&b) > 0.0)
                    .map(|l| (l.bbox, label_colour()))
                    .collect();
                boxes.push((b, missed_colour()));
                Cell {
                    frame: fp.frame.clone(),
                    focus: b,
                    boxes,
                    lines: vec![
                        format!(
                            "est. {} · {:.0} px · {}",
                            fp.distance_m.map_or("–".into(), |d| format!("{d:.0} m")),
                            fp.height_px,
                            fp.class
                        ),
                        format!("score {:.2}", fp.score),
                        match &fp.nearest_label {
                            Some(n) => format!("nearest label: {} @ IoU {:.2}", n.class, n.iou),
                            None => "no label near (IoU < 0.1)".into(),
                        },
                        match &fp.nearest_label {
                            Some(n) if n.found_by_another => "  (found by another box)".into(),
                            Some(_) => "  (box too loose for it)".into(),
                            None => String::new(),
                        },
                    ],
                }
            })
            .collect();
        let sections = [Section {
            title: format!("False positives of {} at 30 m or more (estimated), highest score first", m.mode),
            cells,
            total,
        }];
        let p = out.join(format!("fp_far_{}.png", m.mode));
        let what = format!("False positives at 30 m or more: {}", m.mode);
        draw(
            &p,
            &heading(report, what, "red: the false box · white: labels it overlaps"),
            &sections,
            &mut left,
        )?;
        files.push(p);
    }
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_keep_context_and_stay_inside() {
        // A 10 px tall far car: a 32 px tall window (the minimum), ×5 with nearest neighbour.
        let w = window(&BBox::new(600.0, 170.0, 616.0, 180.0), 1242, 375).unwrap();
        assert_eq!(w.height, 32);
        assert!(w.x <= 600 && w.x + w.width >= 616 && w.y <= 170 && w.y + w.height >= 180, "{w:?}");
        let (s, interp) = scaling(w);
        assert!(
            (s - f64::from(CROP_H) / 32.0).abs() < 0.1 && interp == imgproc::INTER_NEAREST,
            "{s}"
        );
        // A 50 px car: ×1.5, bicubic.
        let w = window(&BBox::new(600.0, 150.0, 650.0, 200.0), 1242, 375).unwrap();
        assert_eq!(scaling(w).1, imgproc::INTER_CUBIC);
        // A near car at the image edge: shifted inside, shrunk by area averaging.
        let w = window(&BBox::new(0.0, 200.0, 300.0, 370.0), 1242, 375).unwrap();
        assert!(w.x == 0 && w.y + w.height <= 375 && w.height <= 375, "{w:?}");
        assert_eq!(scaling(w).1, imgproc::INTER_AREA);
        assert!(window(&BBox::new(0.0, 0.0, 1.0, 1.0), 0, 0).is_none());
    }
}
