//! The report's pictures: charts drawn with plotters into an RGB buffer (PNG-encoded by OpenCV,
//! text in DejaVu Sans or `$FARSIGHT_FONT`), and overlays of a few frames — boxes by branch, SR
//! tiles and labels over the left image, above the depth map with the far field highlighted.
//!
//! Charts carry no imagery; overlays do, so they are written only to the output folder. The
//! charts: true detections by range, time per stage, detections per frame, precision–recall
//! per range ([`pr_curves`]), recall by box height ([`recall_by_height`]) and the sequence
//! timeline ([`timeline`]).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use opencv::core::{Mat, Point, Rect, Scalar, Vector, CV_8UC1};
use opencv::imgcodecs;
use opencv::imgproc;
use opencv::prelude::*;
use plotters::prelude::*;

use crate::eval::heights::{HeightBin, HEIGHT_IOU};
use crate::eval::kitti::KittiLabel;
use crate::eval::matching;
use crate::eval::report::{FrameRecord, ModeRun, Report};
use crate::frame::BIN_NAMES;
use crate::frame::{DepthMap, Frame};
use crate::image_io::{self, PixelFormat};
use crate::output::FrameJson;
use crate::pipeline::Mode;

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("plots: no usable font ({0}); install fonts-dejavu-core or set FARSIGHT_FONT to a TTF file")]
    Font(String),
    #[error("plots: {0}")]
    Draw(String),
    #[error("plots: cannot write {0}")]
    Write(String),
    #[error("plots: opencv: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error(transparent)]
    Image(#[from] image_io::ImageError),
    #[error(transparent)]
    Kitti(#[from] crate::eval::kitti::KittiError),
}

fn draw_err<E: std::fmt::Display>(e: E) -> PlotError {
    PlotError::Draw(e.to_string())
}

const FONT: &str = "sans-serif";
const FONT_PATHS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// Registers the chart font once per process.
fn ensure_font() -> Result<(), PlotError> {
    static DONE: OnceLock<Result<(), String>> = OnceLock::new();
    DONE.get_or_init(|| {
        let candidates: Vec<PathBuf> = std::env::var_os("FARSIGHT_FONT")
            .map(PathBuf::from)
            .into_iter()
            .chain(FONT_PATHS.iter().map(PathBuf::from))
            .collect();
        let path = candidates
            .iter()
            .find(|p| p.is_file())
            .ok_or_else(|| format!("none of {}", FONT_PATHS.join(", ")))?;
        let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
        // plotters keeps fonts for the life of the process.
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font(FONT, FontStyle::Normal, bytes).map_err(|_| format!("{}: not a TrueType font", path.display()))
    })
    .clone()
    .map_err(PlotError::Font)
}

/// Colours per mode, the same in every chart.
fn mode_colour(mode: &str) -> RGBColor {
    match mode {
        "baseline" => RGBColor(31, 119, 180),
        "near" => RGBColor(127, 127, 127),
        "sahi" => RGBColor(255, 127, 14),
        "full-sr" => RGBColor(214, 39, 40),
        "static" => RGBColor(148, 103, 189),
        "dynamic" => RGBColor(44, 160, 44),
        "adaptive" => RGBColor(23, 190, 207),
        _ => RGBColor(0, 0, 0),
    }
}

/// Draws into a `w`×`h` RGB buffer and writes it as PNG.
fn chart_png(
    path: &Path,
    (w, h): (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend, plotters::coord::Shift>) -> Result<(), PlotError>,
) -> Result<(), PlotError> {
    ensure_font()?;
    let mut buf = vec![255u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        draw(&root)?;
        root.present().map_err(draw_err)?;
    }
    let img = image_io::raw_image("chart", &buf, w, h, 0, PixelFormat::Rgb8, w.max(h))?;
    write_png(path, &img)
}

fn write_png(path: &Path, img: &Mat) -> Result<(), PlotError> {
    let p = path
        .to_str()
        .ok_or_else(|| PlotError::Write(format!("{} (not UTF-8)", path.display())))?;
    match imgcodecs::imwrite(p, img, &Vector::new()) {
        Ok(true) => Ok(()),
        Ok(false) => Err(PlotError::Write(p.into())),
        Err(e) => Err(PlotError::Write(format!("{p}: {e}"))),
    }
}

/// The series legend, boxed on white.
/// One mode's values as a line with a dot at each point, and its legend entry.
fn dotted_line<'a, 'b: 'a, CT: plotters::coord::CoordTranslate<From = (f64, f64)>>(
    chart: &mut ChartContext<'a, BitMapBackend<'b>, CT>,
    pts: &[(f64, f64)],
    c: RGBColor,
    label: &str,
    dot: u32,
) -> Result<(), PlotError> {
    chart
        .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
        .map_err(draw_err)?
        .label(label)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2)));
    chart
        .draw_series(pts.iter().map(|&p| Circle::new(p, dot, c.filled())))
        .map_err(draw_err)?;
    Ok(())
}

/// A timeline panel over `xs` with a linear y axis from 0 to `ymax`, its mesh drawn: the frames'
/// axis as the other panels have it, y labels with `y_decimals` decimals.
#[allow(clippy::too_many_arguments)]
fn timeline_panel<'a, 'b>(
    area: &'a DrawingArea<BitMapBackend<'b>, plotters::coord::Shift>,
    caption: &str,
    (xmin, xmax): (f64, f64),
    ymax: f64,
    x_desc: &str,
    timed: bool,
    y_decimals: usize,
) -> Result<
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>>,
    PlotError,
> {
    let mut chart = ChartBuilder::on(area)
        .caption(caption, (FONT, 18))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(64)
        .build_cartesian_2d(xmin..xmax, 0f64..ymax)
        .map_err(draw_err)?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .light_line_style(WHITE.mix(0.0))
        .label_style((FONT, 13))
        .y_label_formatter(&|y| format!("{y:.y_decimals$}"))
        .x_label_formatter(&|x| if timed { format!("{x:.1}") } else { format!("{x:.0}") })
        .draw()
        .map_err(draw_err)?;
    Ok(chart)
}

fn legend<'a, 'b: 'a, CT: plotters::coord::CoordTranslate>(
    chart: &mut ChartContext<'a, BitMapBackend<'b>, CT>,
    position: SeriesLabelPosition,
    size: u32,
) -> Result<(), PlotError> {
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .label_font((FONT, size))
        .draw()
        .map_err(draw_err)
}

/// Axis label of categories placed at `i + centre`: the name of category `i` there, else nothing.
fn category_label(x: f64, names: &[String], centre: f64) -> String {
    let i = (x - centre).round();
    if (x - centre - i).abs() < 1e-6 && i >= 0.0 {
        names.get(i as usize).cloned().unwrap_or_default()
    } else {
        String::new()
    }
}

/// Grouped bars: true detections per distance bin and mode, ground truth as an outline.
pub fn tp_by_range(report: &Report, path: &Path) -> Result<bool, PlotError> {
    let rows: Vec<(&str, Vec<usize>, Vec<usize>)> = report
        .modes
        .iter()
        .filter_map(|m| {
            let e = &m.eval.as_ref()?.iou;
            Some((
                m.mode.as_str(),
                e.bins.iter().map(|b| b.tp).collect(),
                e.bins.iter().map(|b| b.gt).collect(),
            ))
        })
        .collect();
    let Some(gt) = rows.first().map(|r| r.2.clone()) else {
        return Ok(false);
    };
    let ymax = rows.iter().flat_map(|r| r.1.iter().chain(&r.2)).copied().max().unwrap_or(1).max(1) as f64 * 1.15;
    let n = rows.len() as f64;
    let bins: Vec<String> = BIN_NAMES.iter().map(|b| format!("{b} m")).collect();
    chart_png(path, (1000, 520), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(
                format!("True detections by range (IoU ≥ {}; outline: ground truth)", report.iou),
                (FONT, 20),
            )
            .margin(14)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0f64..4f64, 0f64..ymax)
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(9)
            .x_label_formatter(&|x| category_label(*x, &bins, 0.5))
            .y_desc("true detections")
            .y_label_formatter(&|y| format!("{y:.0}"))
            .label_style((FONT, 14))
            .draw()
            .map_err(draw_err)?;
        chart
            .draw_series((0..4).map(|b| Rectangle::new([(b as f64 + 0.04, 0.0), (b as f64 + 0.96, gt[b] as f64)], BLACK.stroke_width(1))))
            .map_err(draw_err)?;
        let w = 0.84 / n;
        for (j, (mode, tp, _)) in rows.iter().enumerate() {
            let c = mode_colour(mode);
            let x0 = |b: usize| b as f64 + 0.08 + j as f64 * w;
            chart
                .draw_series((0..4).map(|b| Rectangle::new([(x0(b), 0.0), (x0(b) + w * 0.88, tp[b] as f64)], c.filled())))
                .map_err(draw_err)?
                .label(*mode)
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], c.filled()));
            chart
                .draw_series((0..4).map(|b| {
                    Text::new(
                        tp[b].to_string(),
                        (x0(b) + w * 0.2, tp[b] as f64 + ymax * 0.035),
                        (FONT, 12).into_font(),
                    )
                }))
                .map_err(draw_err)?;
        }
        legend(&mut chart, SeriesLabelPosition::UpperRight, 14)
    })?;
    Ok(true)
}

/// Recall per box-height bin, one line per mode, the objects per bin under the axis. `false`
/// without labels.
pub fn recall_by_height(report: &Report, path: &Path) -> Result<bool, PlotError> {
    let rows: Vec<(&str, &[HeightBin])> = report
        .modes
        .iter()
        .filter_map(|m| Some((m.mode.as_str(), m.eval.as_ref()?.heights.all.as_slice())))
        .collect();
    let Some(first) = rows.first().map(|r| r.1) else {
        return Ok(false);
    };
    let bins: Vec<String> = first.iter().map(|b| format!("{} px ({})", b.bin.replace('-', "–"), b.gt)).collect();
    let scale = if report.dataset.resample == 1.0 {
        String::new()
    } else {
        format!(", frames resampled ×{}", report.dataset.resample)
    };
    let panel = RecallPanel {
        title: format!("Recall by box height (IoU ≥ {HEIGHT_IOU}{scale}; objects per bin in brackets)"),
        bins,
        series: rows
            .iter()
            .map(|(mode, b)| (mode.to_string(), b.iter().map(|x| x.recall).collect()))
            .collect(),
    };
    recall_panels(path, (1000, 520), std::slice::from_ref(&panel))?;
    Ok(true)
}

/// One chart of [`recall_panels`]: a title, the bins' names and named series of recall per bin
/// (`None`: an empty bin, no point).
#[derive(Debug, Clone)]
pub struct RecallPanel {
    pub title: String,
    pub bins: Vec<String>,
    pub series: Vec<(String, Vec<Option<f64>>)>,
}

/// Recall curves over categorical bins, panels side by side in one `size` PNG: a mode's series
/// in the mode's colour, other series in a fixed palette by position.
pub fn recall_panels(path: &Path, size: (u32, u32), panels: &[RecallPanel]) -> Result<(), PlotError> {
    const PALETTE: [RGBColor; 8] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
    ];
    chart_png(path, size, |root| {
        let areas = root.split_evenly((1, panels.len().max(1)));
        for (panel, area) in panels.iter().zip(&areas) {
            let n = panel.bins.len();
            let mut chart = ChartBuilder::on(area)
                .caption(&panel.title, (FONT, 18))
                .margin(14)
                .x_label_area_size(40)
                .y_label_area_size(50)
                .build_cartesian_2d(-0.3f64..(n as f64 - 0.7), 0f64..1.05f64)
                .map_err(draw_err)?;
            chart
                .configure_mesh()
                .disable_x_mesh()
                .x_labels(2 * n + 1)
                .x_label_formatter(&|x| category_label(*x, &panel.bins, 0.0))
                .y_desc("recall")
                .y_label_formatter(&|y| format!("{y:.1}"))
                .label_style((FONT, 14))
                .draw()
                .map_err(draw_err)?;
            for (i, (name, values)) in panel.series.iter().enumerate() {
                let c = match mode_colour(name) {
                    RGBColor(0, 0, 0) => PALETTE[i % PALETTE.len()],
                    c => c,
                };
                let pts: Vec<(f64, f64)> = values.iter().enumerate().filter_map(|(i, r)| r.map(|r| (i as f64, r))).collect();
                dotted_line(&mut chart, &pts, c, name, 4)?;
            }
            legend(&mut chart, SeriesLabelPosition::LowerRight, 14)?;
        }
        Ok(())
    })
}

/// Per mode, the mean time of each stage: the serial path (stereo, tiling, SR, large detector on
/// the SR tiles, fusion) stacked, the full-frame detector (which runs beside it) as a bar of its
/// own, and the mean total as a black tick.
pub fn latency_stacked(report: &Report, path: &Path) -> Result<(), PlotError> {
    let mean = |m: &crate::eval::report::ModeReport, s: &str| m.latency_ms.iter().find(|l| l.stage == s).map_or(0.0, |l| l.mean);
    // The full-frame detector runs on its own thread beside stereo and the tile branch: the small
    // one for the SR modes and `near`, the large one (`far`) for `baseline` and `sahi`.
    let rows: Vec<(&str, [f64; 5], f64, f64)> = report
        .modes
        .iter()
        .map(|m| {
            let full_frame_large = matches!(m.mode.as_str(), "baseline" | "sahi");
            let (tiling, sr) = (mean(m, "tiling"), mean(m, "sr"));
            let tiles_det = if full_frame_large {
                0.0
            } else {
                (mean(m, "far") - tiling - sr).max(0.0)
            };
            let beside = if full_frame_large { mean(m, "far") } else { mean(m, "near") };
            (
                m.mode.as_str(),
                [mean(m, "stereo"), tiling, sr, tiles_det, mean(m, "fusion")],
                beside,
                mean(m, "total"),
            )
        })
        .collect();
    let ymax = rows.iter().map(|r| r.1.iter().sum::<f64>().max(r.2).max(r.3)).fold(1.0, f64::max) * 1.12;
    let stages = [
        ("stereo", RGBColor(120, 120, 120)),
        ("tiling", RGBColor(188, 189, 34)),
        ("SR", RGBColor(214, 39, 40)),
        ("large detector on SR tiles", RGBColor(31, 119, 180)),
        ("fusion", RGBColor(23, 190, 207)),
    ];
    let near_colour = RGBColor(44, 160, 44);
    let n = rows.len().max(1);
    chart_png(path, (1000, 520), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(
                "Mean time per frame by stage (left: serial path; right: full-frame detector beside it; tick: total)",
                (FONT, 20),
            )
            .margin(14)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..n as f64, 0f64..ymax)
            .map_err(draw_err)?;
        let names: Vec<String> = rows.iter().map(|r| r.0.to_string()).collect();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(2 * n + 1)
            .x_label_formatter(&|x| category_label(*x, &names, 0.5))
            .y_desc("milliseconds")
            .y_label_formatter(&|y| format!("{y:.0}"))
            .label_style((FONT, 14))
            .draw()
            .map_err(draw_err)?;
        for (k, (stage, c)) in stages.iter().enumerate() {
            let c = *c;
            chart
                .draw_series(rows.iter().enumerate().map(|(i, r)| {
                    let below: f64 = r.1[..k].iter().sum();
                    Rectangle::new([(i as f64 + 0.15, below), (i as f64 + 0.6, below + r.1[k])], c.filled())
                }))
                .map_err(draw_err)?
                .label(*stage)
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], c.filled()));
        }
        chart
            .draw_series(
                rows.iter()
                    .enumerate()
                    .map(|(i, r)| Rectangle::new([(i as f64 + 0.64, 0.0), (i as f64 + 0.85, r.2)], near_colour.filled())),
            )
            .map_err(draw_err)?
            .label("full-frame detector, in parallel (large for baseline/sahi)")
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], near_colour.filled()));
        chart
            .draw_series(
                rows.iter()
                    .enumerate()
                    .map(|(i, r)| PathElement::new(vec![(i as f64 + 0.1, r.3), (i as f64 + 0.9, r.3)], BLACK.stroke_width(2))),
            )
            .map_err(draw_err)?;
        chart
            .draw_series(rows.iter().enumerate().map(|(i, r)| {
                Text::new(
                    format!("{:.0} ms", r.3),
                    (i as f64 + 0.15, r.3 + ymax * 0.04),
                    (FONT, 12).into_font(),
                )
            }))
            .map_err(draw_err)?;
        legend(&mut chart, SeriesLabelPosition::UpperLeft, 14)
    })
}

/// Detections per frame across the sequence, one line per mode.
pub fn detections_per_frame(report: &Report, path: &Path) -> Result<(), PlotError> {
    let frames: Vec<String> = report
        .modes
        .first()
        .map(|m| m.per_frame.iter().map(|f| f.frame.clone()).collect())
        .unwrap_or_default();
    let n = frames.len().max(2);
    let ymax = report
        .modes
        .iter()
        .flat_map(|m| m.per_frame.iter().map(|f| f.detections))
        .max()
        .unwrap_or(1)
        .max(1) as f64
        * 1.15;
    chart_png(path, (1000, 480), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption("Detections per frame across the sequence", (FONT, 20))
            .margin(14)
            .x_label_area_size(50)
            .y_label_area_size(50)
            .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), 0f64..ymax)
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .x_labels(n.min(30))
            .x_label_formatter(&|x| category_label(*x, &frames, 0.0))
            .x_desc("frame")
            .y_desc("detections")
            .y_label_formatter(&|y| format!("{y:.0}"))
            .label_style((FONT, 12))
            .draw()
            .map_err(draw_err)?;
        for m in &report.modes {
            let c = mode_colour(&m.mode);
            let pts: Vec<(f64, f64)> = m
                .per_frame
                .iter()
                .enumerate()
                .map(|(i, f)| (i as f64, f.detections as f64))
                .collect();
            dotted_line(&mut chart, &pts, c, &m.mode, 3)?;
        }
        legend(&mut chart, SeriesLabelPosition::UpperRight, 13)
    })
}

/// Up to `n` frames worth drawing: stereo frames first, then those with the most labelled
/// objects at 30 m or more; in sequence order.
pub fn overlay_frames(
    ids: &[String],
    stereo: impl Fn(&str) -> bool,
    labels: &std::collections::BTreeMap<String, Vec<KittiLabel>>,
    n: usize,
) -> Vec<String> {
    let far = |id: &str| {
        labels.get(id).map_or(0, |ls| {
            ls.iter()
                .filter(|l| matching::kitti_group(&l.class, matching::Protocol::Kitti).is_some() && l.distance_m() >= 30.0)
                .count()
        })
    };
    let mut ranked: Vec<(usize, &String)> = ids.iter().enumerate().collect();
    ranked.sort_by_key(|(i, id)| (std::cmp::Reverse((stereo(id), far(id))), *i));
    let mut picked: Vec<(usize, &String)> = ranked.into_iter().take(n).collect();
    picked.sort();
    picked.into_iter().map(|(_, id)| id.clone()).collect()
}

/// The mode whose frames are drawn: the first SR mode run, preferring `dynamic`.
pub fn overlay_mode(modes: &[Mode]) -> Option<Mode> {
    [Mode::Dynamic, Mode::Adaptive, Mode::Static, Mode::FullSr]
        .into_iter()
        .find(|m| modes.contains(m))
        .or_else(|| modes.first().copied())
}

fn caption(img: &mut Mat, text: &str) -> opencv::Result<()> {
    let w = img.cols();
    imgproc::rectangle(img, Rect::new(0, 0, w, 20), Scalar::all(0.0), imgproc::FILLED, imgproc::LINE_8, 0)?;
    imgproc::put_text(
        img,
        text,
        Point::new(6, 14),
        imgproc::FONT_HERSHEY_SIMPLEX,
        0.45,
        Scalar::all(255.0),
        1,
        imgproc::LINE_AA,
        false,
    )
}

/// The depth map with the far field highlighted: nearer than `far_m` in grey (bright near, dark
/// towards `far_m`), the far field in colour (yellow at `far_m` → red at 2·`far_m` and beyond)
/// with its outline in white, unknown black. A sparse (lidar) map is thickened, keeping the
/// nearest point of each neighbourhood.
pub fn depth_panel(depth: &DepthMap, far_m: f32) -> Result<Mat, PlotError> {
    let (w, h) = (depth.width(), depth.height());
    let metres = depth.metres.try_clone()?;
    // Work on inverse depth (0 = unknown), so a dilation keeps the nearest point.
    let mut inv = Mat::new_rows_cols_with_default(h, w, opencv::core::CV_32F, Scalar::all(0.0))?;
    for (d, &v) in inv.data_typed_mut::<f32>()?.iter_mut().zip(metres.data_typed::<f32>()?) {
        *d = if v > 0.0 && v.is_finite() { 1.0 / v } else { 0.0 };
    }
    if depth.valid_share() < 0.3 {
        let mut thick = Mat::default();
        let kernel = imgproc::get_structuring_element(imgproc::MORPH_RECT, opencv::core::Size::new(5, 5), Point::new(-1, -1))?;
        imgproc::dilate(
            &inv,
            &mut thick,
            &kernel,
            Point::new(-1, -1),
            1,
            opencv::core::BORDER_CONSTANT,
            Scalar::all(0.0),
        )?;
        inv = thick;
    }
    let dist: Vec<f32> = inv
        .data_typed::<f32>()?
        .iter()
        .map(|&iv| if iv > 0.0 { 1.0 / iv } else { 0.0 })
        .collect();
    let mut level = Mat::new_rows_cols_with_default(h, w, CV_8UC1, Scalar::all(0.0))?;
    let mut far = Mat::new_rows_cols_with_default(h, w, CV_8UC1, Scalar::all(0.0))?;
    for ((l, f), &d) in level.data_bytes_mut()?.iter_mut().zip(far.data_bytes_mut()?.iter_mut()).zip(&dist) {
        let t = ((d - far_m) / far_m.max(1.0)).clamp(0.0, 1.0);
        *l = (150.0 + 95.0 * t).round() as u8;
        *f = if d > far_m { 255 } else { 0 };
    }
    let mut colour = Mat::default();
    imgproc::apply_color_map(&level, &mut colour, imgproc::COLORMAP_TURBO)?;
    for (px, &d) in colour.data_bytes_mut()?.chunks_exact_mut(3).zip(&dist) {
        if d <= 0.0 {
            px.fill(0);
        } else if d <= far_m {
            px.fill((60.0 + 170.0 * (1.0 - d / far_m)).round() as u8);
        }
    }
    let mut contours = Vector::<Vector<Point>>::new();
    imgproc::find_contours(
        &far,
        &mut contours,
        imgproc::RETR_EXTERNAL,
        imgproc::CHAIN_APPROX_SIMPLE,
        Point::new(0, 0),
    )?;
    imgproc::draw_contours(
        &mut colour,
        &contours,
        -1,
        Scalar::all(255.0),
        1,
        imgproc::LINE_8,
        &opencv::core::no_array(),
        i32::MAX,
        Point::new(0, 0),
    )?;
    caption(
        &mut colour,
        &format!(
            "depth: grey nearer than {far_m:.0} m (bright = near); far field in colour, yellow {far_m:.0} m -> red {:.0}+ m; unknown black",
            2.0 * far_m
        ),
    )?;
    Ok(colour)
}

/// One frame drawn: the left image with labels (white), SR tiles (yellow), near (green) and far
/// (magenta) boxes with distances; below it the depth panel when the record kept its depth.
pub fn overlay(frame: &Frame, mode: Mode, rec: &FrameRecord, labels: Option<&[KittiLabel]>, far_m: f32) -> Result<Mat, PlotError> {
    let mut left = frame.left().try_clone()?;
    for l in labels.unwrap_or_default().iter().filter(|l| l.class != "DontCare") {
        let b = l.bbox;
        let r = Rect::new(b.x1 as i32, b.y1 as i32, (b.width() as i32).max(1), (b.height() as i32).max(1));
        imgproc::rectangle(&mut left, r, Scalar::all(255.0), 1, imgproc::LINE_8, 0)?;
    }
    let json = FrameJson::from_parts(&rec.frame_id, mode.as_str(), &rec.detections, &rec.tiles, &rec.timings, None);
    let mut top = crate::eval::draw::overlay(&left, &json)?;
    caption(
        &mut top,
        &format!(
            "{} {}: labels white, SR tiles yellow, near green, far magenta ({} detections, {} tiles)",
            rec.frame_id,
            mode.as_str(),
            rec.detections.len(),
            rec.tiles.len()
        ),
    )?;
    let Some(depth) = &rec.depth else { return Ok(top) };
    let bottom = depth_panel(depth, far_m)?;
    let mut out = Mat::default();
    opencv::core::vconcat2(&top, &bottom, &mut out)?;
    Ok(out)
}

/// Writes the three charts and the overlays of `overlay_ids` (their records of `overlay_mode`);
/// `frame` reads a frame again for drawing. Returns the files written.
#[allow(clippy::too_many_arguments)]
pub fn write(
    out: &Path,
    report: &Report,
    runs: &[ModeRun],
    overlay_ids: &[String],
    labels: &std::collections::BTreeMap<String, Vec<KittiLabel>>,
    far_m: f32,
    mut frame: impl FnMut(&str) -> Result<Frame, crate::eval::kitti::KittiError>,
) -> Result<Vec<PathBuf>, PlotError> {
    let mut files = Vec::new();
    let p = out.join("tp_by_range.png");
    if tp_by_range(report, &p)? {
        files.push(p);
    }
    let p = out.join("latency_stages.png");
    latency_stacked(report, &p)?;
    files.push(p);
    let p = out.join("detections_per_frame.png");
    detections_per_frame(report, &p)?;
    files.push(p);
    let p = out.join("pr_curves.png");
    if pr_curves(report, &p)? {
        files.push(p);
    }
    let p = out.join("recall_by_height.png");
    if recall_by_height(report, &p)? {
        files.push(p);
    }
    let p = out.join("timeline.png");
    if timeline(report, &p)? {
        files.push(p);
    }
    let modes: Vec<Mode> = runs.iter().map(|r| r.mode).collect();
    if let Some(run) = overlay_mode(&modes).and_then(|m| runs.iter().find(|r| r.mode == m)) {
        for id in overlay_ids {
            let Some(rec) = run.frames.iter().find(|r| &r.frame_id == id) else {
                continue;
            };
            let img = overlay(&frame(id)?, run.mode, rec, labels.get(id).map(Vec::as_slice), far_m)?;
            let p = out.join(format!("overlay_{}_{id}.png", run.mode.as_str()));
            write_png(&p, &img)?;
            files.push(p);
        }
    }
    Ok(files)
}

/// Text drawn over an image by [`write_annotated`]: top-left corner in pixels, size, RGB colour.
#[derive(Debug, Clone)]
pub struct Caption {
    pub text: String,
    pub x: i32,
    pub y: i32,
    pub size: u32,
    pub rgb: (u8, u8, u8),
}

/// Writes a BGR image as PNG with `captions` drawn over it in the charts' font.
pub fn write_annotated(path: &Path, bgr: &Mat, captions: &[Caption]) -> Result<(), PlotError> {
    ensure_font()?;
    let (w, h) = (bgr.cols() as u32, bgr.rows() as u32);
    let mut rgb = Mat::default();
    imgproc::cvt_color_def(bgr, &mut rgb, imgproc::COLOR_BGR2RGB)?;
    let mut buf = rgb.data_bytes()?.to_vec();
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        for c in captions {
            let style = (FONT, c.size).into_font().color(&RGBColor(c.rgb.0, c.rgb.1, c.rgb.2));
            root.draw(&Text::new(c.text.as_str(), (c.x, c.y), style)).map_err(draw_err)?;
        }
        root.present().map_err(draw_err)?;
    }
    let img = image_io::raw_image("annotated", &buf, w, h, 0, PixelFormat::Rgb8, w.max(h))?;
    write_png(path, &img)
}

/// Precision–recall per distance bin and over all ranges, one panel each, a line per mode: the
/// best precision at recall ≥ r (what AP40 averages) in full, the raw curve faint; AP40 in the
/// legend. `false` (nothing written) without labels.
pub fn pr_curves(report: &Report, path: &Path) -> Result<bool, PlotError> {
    let runs: Vec<(&str, &[crate::eval::pr::PrCurve])> = report
        .modes
        .iter()
        .filter_map(|m| Some((m.mode.as_str(), m.eval.as_ref()?.pr_curves.as_slice())))
        .collect();
    if runs.is_empty() {
        return Ok(false);
    }
    chart_png(path, (1500, 920), |root| {
        let (title, body) = root.split_vertically(44);
        title
            .draw(&Text::new(
                format!(
                    "Precision–recall by range (IoU ≥ {}; bold: best precision at recall ≥ r, as AP40 averages it; faint: raw)",
                    report.iou
                ),
                (14, 12),
                (FONT, 20),
            ))
            .map_err(draw_err)?;
        let panels = body.split_evenly((2, 3));
        for (k, panel) in panels.iter().enumerate() {
            let Some(range) = crate::eval::compare::RANGES.get(k) else {
                // The sixth panel: how to read the chart.
                let lines = [
                    "Each point: recall and precision after",
                    "the next detection by score.",
                    "True detections are binned by the",
                    "label's distance, false ones by their",
                    "own estimated distance.",
                    "AP40: mean of the bold curve at",
                    "recall 1/40, 2/40, …, 1.",
                ];
                for (i, l) in lines.iter().enumerate() {
                    panel.draw(&Text::new(*l, (30, 40 + 26 * i as i32), (FONT, 17))).map_err(draw_err)?;
                }
                continue;
            };
            let gt = runs.first().and_then(|r| r.1.get(k)).map_or(0, |c| c.gt);
            let name = if *range == "all" {
                "all ranges".to_string()
            } else {
                format!("{} m", range.replace('-', "–"))
            };
            let mut chart = ChartBuilder::on(panel)
                .caption(format!("{name} ({gt} objects)"), (FONT, 18))
                .margin(10)
                .x_label_area_size(36)
                .y_label_area_size(48)
                .build_cartesian_2d(0f64..1.0f64, 0f64..1.05f64)
                .map_err(draw_err)?;
            chart
                .configure_mesh()
                .light_line_style(WHITE.mix(0.0))
                .x_desc("recall")
                .y_desc("precision")
                .x_labels(6)
                .y_labels(6)
                .label_style((FONT, 13))
                .x_label_formatter(&|x| format!("{x:.1}"))
                .y_label_formatter(&|y| format!("{y:.1}"))
                .draw()
                .map_err(draw_err)?;
            if gt == 0 {
                chart
                    .draw_series(std::iter::once(Text::new("no ground truth here", (0.3, 0.55), (FONT, 17))))
                    .map_err(draw_err)?;
                continue;
            }
            for (mode, curves) in &runs {
                let Some(c) = curves.get(k) else { continue };
                let colour = mode_colour(mode);
                let raw: Vec<(f64, f64)> = c.points.iter().map(|p| (p[0], p[1])).collect();
                chart
                    .draw_series(LineSeries::new(raw.clone(), colour.mix(0.3).stroke_width(1)))
                    .map_err(draw_err)?;
                // Best precision at recall ≥ r, drawn as steps from recall 0.
                let mut env = raw.clone();
                let mut best = 0.0f64;
                for p in env.iter_mut().rev() {
                    best = best.max(p.1);
                    p.1 = best;
                }
                let mut steps = vec![(0.0, env.first().map_or(0.0, |p| p.1))];
                for (i, p) in env.iter().enumerate() {
                    steps.push(*p);
                    if let Some(next) = env.get(i + 1) {
                        steps.push((p.0, next.1));
                    }
                }
                let ap = c.ap40.map_or("–".into(), |a| format!("{a:.3}"));
                chart
                    .draw_series(LineSeries::new(steps, colour.stroke_width(3)))
                    .map_err(draw_err)?
                    .label(format!("{mode}  AP40 {ap}"))
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], colour.stroke_width(3)));
            }
            legend(&mut chart, SeriesLabelPosition::LowerLeft, 14)?;
        }
        Ok(())
    })?;
    Ok(true)
}

/// Over the sequence (time stamps, else frame numbers): each mode's latency on a log scale with
/// the frame interval dashed, late frames crossed and skipped ones boxed; SR on or off per mode;
/// the adaptive learner's threshold and activation ratio with its phase; and, when the records
/// carry them (an optional series), the tracked objects per frame (distinct track ids in the
/// answer). `false` without frames.
pub fn timeline(report: &Report, path: &Path) -> Result<bool, PlotError> {
    let Some(first) = report.modes.iter().find(|m| !m.timeline.is_empty()) else {
        return Ok(false);
    };
    let timed = report.modes.iter().all(|m| m.timeline.iter().all(|t| t.t_s.is_some()));
    let xs = |m: &crate::eval::report::ModeReport| -> Vec<f64> {
        m.timeline
            .iter()
            .enumerate()
            .map(|(i, t)| if timed { t.t_s.unwrap_or(0.0) } else { i as f64 })
            .collect()
    };
    let x0 = xs(first);
    let gaps: Vec<f64> = x0.windows(2).map(|w| w[1] - w[0]).collect();
    let step = if gaps.is_empty() {
        1.0
    } else {
        crate::eval::report::percentile(&gaps, 0.5).max(1e-6)
    };
    let (xmin, xmax) = (
        x0.first().copied().unwrap_or(0.0) - step / 2.0,
        x0.last().copied().unwrap_or(0.0) + step / 2.0,
    );
    let interval_ms = report
        .modes
        .iter()
        .find_map(|m| m.realtime.as_ref().map(|r| r.interval_ms))
        .or_else(|| timed.then_some(step * 1000.0));
    let lat: Vec<f64> = report.modes.iter().flat_map(|m| m.timeline.iter().map(|t| t.latency_ms)).collect();
    let lo = lat
        .iter()
        .chain(interval_ms.iter())
        .copied()
        .filter(|v| *v > 0.0)
        .fold(f64::INFINITY, f64::min);
    let hi = lat.iter().chain(interval_ms.iter()).copied().fold(1.0, f64::max);
    let (lo, hi) = (if lo.is_finite() { lo / 1.6 } else { 1.0 }, hi * 1.6);
    let x_desc = if timed { "time in the sequence (s, times.txt)" } else { "frame" };
    let learners: Vec<&crate::eval::report::ModeReport> = report
        .modes
        .iter()
        .filter(|m| m.timeline.iter().any(|t| t.threshold.is_some()))
        .collect();
    let tracked: Vec<&crate::eval::report::ModeReport> = report
        .modes
        .iter()
        .filter(|m| m.timeline.iter().any(|t| t.tracks.is_some()))
        .collect();
    let height = if tracked.is_empty() { 980 } else { 1250 };
    chart_png(path, (1300, height), |root| {
        let (top, rest) = root.split_vertically(430);
        let (mid, rest) = rest.split_vertically(190);
        let (bottom, tracks_area) = rest.split_vertically(360);
        let caption = match interval_ms {
            Some(i) => format!(
                "Latency per frame (log scale; dashed: the frame interval, {i:.0} ms; ×: late, no answer of its own before the next frame was due; □: skipped)"
            ),
            None => "Latency per frame (log scale)".to_string(),
        };
        let mut chart = ChartBuilder::on(&top)
            .caption(caption, (FONT, 18))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(64)
            .build_cartesian_2d(xmin..xmax, (lo..hi).log_scale())
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc("ms")
            .y_labels(8)
            .light_line_style(WHITE.mix(0.0))
            .label_style((FONT, 13))
            .y_label_formatter(&|y| format!("{y:.0}"))
            .x_label_formatter(&|x| if timed { format!("{x:.1}") } else { format!("{x:.0}") })
            .draw()
            .map_err(draw_err)?;
        if let Some(i) = interval_ms {
            chart
                .draw_series(DashedLineSeries::new(vec![(xmin, i), (xmax, i)], 8, 6, BLACK.stroke_width(2)))
                .map_err(draw_err)?
                .label("frame interval")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLACK.stroke_width(2)));
        }
        for m in &report.modes {
            let c = mode_colour(&m.mode);
            let pts: Vec<(f64, f64)> = xs(m).into_iter().zip(m.timeline.iter().map(|t| t.latency_ms.max(lo))).collect();
            dotted_line(&mut chart, &pts, c, &m.mode, 3)?;
            let late = m.realtime.as_ref().map(|r| r.late.clone()).unwrap_or_default();
            chart
                .draw_series(
                    m.timeline
                        .iter()
                        .zip(&pts)
                        .filter(|(t, _)| late.contains(&t.frame))
                        .map(|(_, p)| Cross::new(*p, 7, RGBColor(200, 0, 0).stroke_width(2))),
                )
                .map_err(draw_err)?;
            let grey = RGBColor(110, 110, 110);
            chart
                .draw_series(
                    m.timeline
                        .iter()
                        .zip(&pts)
                        .filter(|(t, _)| t.skipped.is_some())
                        .map(|(_, p)| EmptyElement::at(*p) + Rectangle::new([(-6, -6), (6, 6)], grey.stroke_width(2))),
                )
                .map_err(draw_err)?;
        }
        legend(&mut chart, SeriesLabelPosition::UpperLeft, 13)?;

        // SR on/off, one row per mode.
        let n = report.modes.len();
        let mut chart = ChartBuilder::on(&mid)
            .caption(
                "SR per frame (filled: on, with its tile count; hollow: off; none: skipped)",
                (FONT, 18),
            )
            .margin(12)
            .x_label_area_size(10)
            .y_label_area_size(64)
            .build_cartesian_2d(xmin..xmax, -0.5f64..(n as f64 - 0.5))
            .map_err(draw_err)?;
        let names: Vec<String> = report.modes.iter().map(|m| m.mode.clone()).collect();
        chart
            .configure_mesh()
            .disable_mesh()
            .y_labels(2 * n + 1)
            .y_label_formatter(&|y| category_label(*y, &names, 0.0))
            .x_label_formatter(&|_| String::new())
            .label_style((FONT, 13))
            .draw()
            .map_err(draw_err)?;
        for (j, m) in report.modes.iter().enumerate() {
            let c = mode_colour(&m.mode);
            let y = j as f64;
            chart
                // Skipped frames were not processed: neither on nor off.
                .draw_series(
                    xs(m)
                        .into_iter()
                        .zip(&m.timeline)
                        .filter(|(_, t)| t.skipped.is_none())
                        .map(|(x, t)| {
                            let style = if t.sr_on { c.filled() } else { c.stroke_width(1) };
                            Circle::new((x, y), if t.sr_on { 7 } else { 4 }, style)
                        }),
                )
                .map_err(draw_err)?;
            chart
                .draw_series(
                    xs(m)
                        .into_iter()
                        .zip(&m.timeline)
                        .filter(|(_, t)| t.sr_on)
                        .map(|(x, t)| Text::new(t.tiles.to_string(), (x + step * 0.12, y + 0.12), (FONT, 12))),
                )
                .map_err(draw_err)?;
        }

        // The learner.
        let caption = if learners.is_empty() {
            "Learner: no adaptive mode in this run"
        } else {
            "Learner (adaptive): threshold θ and activation ratio over the frames; phase changes marked"
        };
        let mut chart = timeline_panel(&bottom, caption, (xmin, xmax), 1.15, x_desc, timed, 1)?;
        for m in &learners {
            let c = mode_colour(&m.mode);
            let x = xs(m);
            let series = |f: fn(&crate::eval::timeline::TimelineEntry) -> Option<f64>| -> Vec<(f64, f64)> {
                x.iter()
                    .zip(&m.timeline)
                    .filter_map(|(x, t)| f(t).filter(|v| v.is_finite()).map(|v| (*x, v)))
                    .collect()
            };
            chart
                .draw_series(LineSeries::new(series(|t| t.threshold), c.stroke_width(3)))
                .map_err(draw_err)?
                .label(format!("{} threshold θ", m.mode))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(3)));
            let grey = RGBColor(90, 90, 90);
            chart
                .draw_series(DashedLineSeries::new(series(|t| t.activation_ratio), 6, 4, grey.stroke_width(2)))
                .map_err(draw_err)?
                .label(format!("{} activation ratio", m.mode))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], grey.stroke_width(2)));
            let mut last: Option<&str> = None;
            // Skipped frames carry no decision: they change no phase.
            for (xv, t) in x.iter().zip(&m.timeline).filter(|(_, t)| t.skipped.is_none()) {
                let phase = t.phase.as_deref().unwrap_or("");
                if last != Some(phase) {
                    chart
                        .draw_series(std::iter::once(PathElement::new(vec![(*xv, 0.0), (*xv, 1.15)], BLACK.mix(0.4))))
                        .map_err(draw_err)?;
                    chart
                        .draw_series(std::iter::once(Text::new(
                            format!("phase: {phase}"),
                            (*xv + step * 0.1, 1.13),
                            (FONT, 14),
                        )))
                        .map_err(draw_err)?;
                    last = Some(phase);
                }
            }
        }
        if !learners.is_empty() {
            legend(&mut chart, SeriesLabelPosition::LowerRight, 13)?;
        }

        // Tracked objects per frame (distinct track ids in the answer), where the answers carry them.
        if !tracked.is_empty() {
            let most = tracked
                .iter()
                .flat_map(|m| m.timeline.iter().filter_map(|t| t.tracks))
                .max()
                .unwrap_or(0)
                .max(1) as f64;
            let caption = "Tracked objects per frame (distinct track ids in the answer)";
            let mut chart = timeline_panel(&tracks_area, caption, (xmin, xmax), most * 1.2, x_desc, timed, 0)?;
            for m in &tracked {
                let c = mode_colour(&m.mode);
                let pts: Vec<(f64, f64)> = xs(m)
                    .into_iter()
                    .zip(&m.timeline)
                    .filter_map(|(x, t)| t.tracks.map(|n| (x, n as f64)))
                    .collect();
                dotted_line(&mut chart, &pts, c, &m.mode, 3)?;
            }
            legend(&mut chart, SeriesLabelPosition::UpperLeft, 13)?;
        }
        Ok(())
    })?;
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overlay_frames_prefer_stereo_then_far_labels() {
        let ids: Vec<String> = ["a", "b", "c", "d"].iter().map(|s| s.to_string()).collect();
        let far_car = KittiLabel {
            class: "Car".into(),
            truncated: 0.0,
            occluded: 0,
            bbox: crate::frame::BBox::new(0.0, 0.0, 10.0, 10.0),
            location: [0.0, 0.0, 60.0],
        };
        let mut labels = std::collections::BTreeMap::new();
        labels.insert("b".to_string(), vec![far_car.clone()]);
        labels.insert("c".to_string(), vec![far_car.clone(), far_car]);
        assert_eq!(overlay_frames(&ids, |id| id == "d", &labels, 2), vec!["c", "d"]);
        assert_eq!(overlay_frames(&ids, |_| false, &labels, 3), vec!["a", "b", "c"]);
        assert_eq!(overlay_mode(&[Mode::Baseline, Mode::Static, Mode::Adaptive]), Some(Mode::Adaptive));
        assert_eq!(overlay_mode(&[Mode::Sahi]), Some(Mode::Sahi));
    }
}
