//! Stage 2 — selective tiling: which regions of the left image go through super-resolution.
//!
//! * `static`: a uniform grid (the paper splits 640×360 into four 320×180 tiles).
//! * `dynamic`: connected far-field regions of the depth mask inside the band of image rows where
//!   road users beyond `far_m` can stand (the sky and the near road are excluded by geometry),
//!   cropped with a margin to tiles of `min_tile_px..=max_tile_px`, overlapping crops merged,
//!   capped at `max_tiles`, farther and larger first.

use opencv::core::{self, Mat, MatTraitConst, Point, Rect, Size, CV_32S};
use opencv::imgproc;
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use crate::frame::region::{far_mask, median, RoadBand};
use crate::frame::{Calibration, DepthMap, Tile};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TilingConfig {
    /// Static grid: columns × rows.
    pub static_cols: i32,
    pub static_rows: i32,
    /// Margin added around each far-field region, pixels.
    pub margin_px: i32,
    /// Smallest and largest tile side, pixels (regions are grown or split to fit).
    pub min_tile_px: i32,
    pub max_tile_px: i32,
    /// At most this many dynamic tiles per frame (highest priority kept).
    pub max_tiles: usize,
    /// Far-field regions with fewer far pixels than this are ignored.
    pub min_region_px: i32,
    /// Morphological closing (square kernel side, pixels) joining far pixels of one object —
    /// needed for sparse depth such as projected lidar.
    pub close_px: i32,
    /// Camera height above the road, metres (KITTI: 1.65).
    pub camera_height_m: f32,
    /// Tallest road user considered (a truck), metres.
    pub max_object_height_m: f32,
    /// Extra rows above and below the road-user band (pitch, slopes), pixels.
    pub band_margin_px: i32,
}

impl Default for TilingConfig {
    fn default() -> Self {
        Self {
            static_cols: 2,
            static_rows: 2,
            margin_px: 24,
            min_tile_px: 64,
            max_tile_px: 160,
            max_tiles: 6,
            min_region_px: 40,
            close_px: 7,
            camera_height_m: 1.65,
            max_object_height_m: 4.0,
            band_margin_px: 24,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum TilingError {
    #[error("tiling.{field}: {detail}")]
    Config { field: &'static str, detail: String },
    #[error("tiling: opencv: {0}")]
    OpenCv(#[from] opencv::Error),
}

#[derive(Debug, Clone)]
pub struct Tiling {
    cfg: TilingConfig,
}

impl Tiling {
    pub fn new(cfg: &TilingConfig) -> Result<Self, TilingError> {
        if cfg.static_cols < 1 || cfg.static_rows < 1 || cfg.static_cols > 16 || cfg.static_rows > 16 {
            return Err(TilingError::Config {
                field: "static_cols",
                detail: "grid must be 1..=16 per side".into(),
            });
        }
        if cfg.min_tile_px < 8 || cfg.max_tile_px < cfg.min_tile_px {
            return Err(TilingError::Config {
                field: "max_tile_px",
                detail: "need 8 <= min_tile_px <= max_tile_px".into(),
            });
        }
        if cfg.max_tiles == 0 {
            return Err(TilingError::Config {
                field: "max_tiles",
                detail: "must be >= 1".into(),
            });
        }
        Ok(Self { cfg: cfg.clone() })
    }

    pub fn config(&self) -> &TilingConfig {
        &self.cfg
    }

    /// A uniform `static_cols`×`static_rows` grid covering the image.
    pub fn static_tiles(&self, width: i32, height: i32) -> Vec<Tile> {
        grid(width, height, self.cfg.static_cols, self.cfg.static_rows)
    }

    /// The road-user band's geometry from this section's camera height, object height and margin.
    pub fn road_band(&self) -> RoadBand {
        RoadBand {
            camera_height_m: self.cfg.camera_height_m,
            max_object_height_m: self.cfg.max_object_height_m,
            margin_px: self.cfg.band_margin_px,
        }
    }

    /// Depth-guided tiles around connected far-field regions, at most `max_tiles` (0 = the
    /// configured `max_tiles`).
    pub fn dynamic_tiles(&self, depth: &DepthMap, calib: &Calibration, far_m: f32, max_tiles: usize) -> Result<Vec<Tile>, TilingError> {
        let (w, h) = (depth.width(), depth.height());
        let (top, bottom) = self.road_band().rows(calib, far_m, h);
        if bottom - top < 2 {
            return Ok(Vec::new());
        }
        let mut mask = far_mask(depth, far_m)?;
        // Blank everything outside the band.
        {
            let data = mask.data_typed_mut::<u8>()?;
            for y in (0..top).chain(bottom..h) {
                data[(y * w) as usize..((y + 1) * w) as usize].fill(0);
            }
        }
        if self.cfg.close_px > 1 {
            let k = imgproc::get_structuring_element(
                imgproc::MORPH_RECT,
                Size::new(self.cfg.close_px, self.cfg.close_px),
                Point::new(-1, -1),
            )?;
            let mut closed = Mat::default();
            imgproc::morphology_ex(
                &mask,
                &mut closed,
                imgproc::MORPH_CLOSE,
                &k,
                Point::new(-1, -1),
                1,
                core::BORDER_CONSTANT,
                imgproc::morphology_default_border_value()?,
            )?;
            mask = closed;
        }
        let (mut labels, mut stats, mut centroids) = (Mat::default(), Mat::default(), Mat::default());
        let n = imgproc::connected_components_with_stats(&mask, &mut labels, &mut stats, &mut centroids, 8, CV_32S)?;
        let mut regions = Vec::new();
        for i in 1..n {
            let area = *stats.at_2d::<i32>(i, imgproc::CC_STAT_AREA)?;
            if area < self.cfg.min_region_px {
                continue;
            }
            let r = Rect::new(
                *stats.at_2d::<i32>(i, imgproc::CC_STAT_LEFT)?,
                *stats.at_2d::<i32>(i, imgproc::CC_STAT_TOP)?,
                *stats.at_2d::<i32>(i, imgproc::CC_STAT_WIDTH)?,
                *stats.at_2d::<i32>(i, imgproc::CC_STAT_HEIGHT)?,
            );
            regions.push(r);
        }
        let mut rects = Vec::new();
        for r in regions {
            let m = self.cfg.margin_px;
            let grown = Rect::new(r.x - m, r.y - m, r.width + 2 * m, r.height + 2 * m);
            rects.extend(split_to_fit(grown, self.cfg.min_tile_px, self.cfg.max_tile_px, w, h));
        }
        let rects = merge_overlapping(rects, self.cfg.max_tile_px, w, h);
        let mut tiles: Vec<(f64, Tile)> = rects
            .into_iter()
            .map(|r| {
                let (far_px, median) = far_stats(depth, r, far_m);
                let tile = Tile {
                    x: r.x,
                    y: r.y,
                    width: r.width,
                    height: r.height,
                    scale: 1,
                    depth_m: median,
                };
                (far_px as f64 * f64::from(median.unwrap_or(far_m)), tile)
            })
            .filter(|(p, _)| *p > 0.0)
            .collect();
        tiles.sort_by(|a, b| b.0.total_cmp(&a.0));
        tiles.truncate(if max_tiles == 0 {
            self.cfg.max_tiles
        } else {
            max_tiles.min(self.cfg.max_tiles)
        });
        Ok(tiles.into_iter().map(|(_, t)| t).collect())
    }
}

/// A uniform grid of `cols`×`rows` tiles covering `width`×`height`.
pub fn grid(width: i32, height: i32, cols: i32, rows: i32) -> Vec<Tile> {
    let mut out = Vec::new();
    for r in 0..rows {
        for c in 0..cols {
            let x0 = width * c / cols;
            let x1 = width * (c + 1) / cols;
            let y0 = height * r / rows;
            let y1 = height * (r + 1) / rows;
            out.push(Tile {
                x: x0,
                y: y0,
                width: x1 - x0,
                height: y1 - y0,
                scale: 1,
                depth_m: None,
            });
        }
    }
    out
}

/// Grows a rect to at least `min` per side (around its centre) or splits it into pieces of at most
/// `max`, then clamps each inside the image by shifting.
fn split_to_fit(r: Rect, min: i32, max: i32, w: i32, h: i32) -> Vec<Rect> {
    let nx = (r.width + max - 1) / max;
    let ny = (r.height + max - 1) / max;
    let mut out = Vec::new();
    for j in 0..ny {
        for i in 0..nx {
            let x0 = r.x + r.width * i / nx;
            let x1 = r.x + r.width * (i + 1) / nx;
            let y0 = r.y + r.height * j / ny;
            let y1 = r.y + r.height * (j + 1) / ny;
            out.push(fit(Rect::new(x0, y0, x1 - x0, y1 - y0), min, w, h));
        }
    }
    out
}

/// Grows to `min` around the centre and shifts inside `w`×`h` (shrinking only if the image is smaller).
fn fit(r: Rect, min: i32, w: i32, h: i32) -> Rect {
    let (mut x, mut y, mut rw, mut rh) = (r.x, r.y, r.width, r.height);
    if rw < min {
        x -= (min - rw) / 2;
        rw = min;
    }
    if rh < min {
        y -= (min - rh) / 2;
        rh = min;
    }
    rw = rw.min(w);
    rh = rh.min(h);
    x = x.clamp(0, w - rw);
    y = y.clamp(0, h - rh);
    Rect::new(x, y, rw, rh)
}

/// Merges overlapping rects while the union still fits within `max` per side.
fn merge_overlapping(mut rects: Vec<Rect>, max: i32, w: i32, h: i32) -> Vec<Rect> {
    loop {
        let mut merged = false;
        'outer: for i in 0..rects.len() {
            for j in (i + 1)..rects.len() {
                let (a, b) = (rects[i], rects[j]);
                if (a & b).area() > 0 {
                    let u = a | b;
                    if u.width <= max && u.height <= max {
                        rects[i] = fit(u, 0, w, h);
                        rects.swap_remove(j);
                        merged = true;
                        break 'outer;
                    }
                    // Too big to merge: drop one that is mostly inside the other.
                    let inter = (a & b).area() as f64;
                    if inter >= 0.8 * f64::from(a.area().min(b.area())) {
                        if a.area() >= b.area() {
                            rects.swap_remove(j);
                        } else {
                            rects.swap_remove(i);
                        }
                        merged = true;
                        break 'outer;
                    }
                }
            }
        }
        if !merged {
            return rects;
        }
    }
}

/// Count and median depth of far pixels inside a rect.
fn far_stats(depth: &DepthMap, r: Rect, far_m: f32) -> (usize, Option<f32>) {
    let mut v = Vec::new();
    for y in r.y..r.y + r.height {
        for x in r.x..r.x + r.width {
            if let Some(d) = depth.at(x, y) {
                if d > far_m {
                    v.push(d);
                }
            }
        }
    }
    let n = v.len();
    (n, median(&mut v))
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::CV_32F;

    fn calib() -> Calibration {
        Calibration {
            fx: 721.5,
            fy: 721.5,
            cx: 609.6,
            cy: 172.9,
            baseline_m: 0.533,
        }
    }

    #[test]
    fn static_grid_covers_the_frame() {
        let t = Tiling::new(&TilingConfig::default()).unwrap().static_tiles(640, 360);
        assert_eq!(t.len(), 4);
        assert!(t.iter().all(|t| t.width == 320 && t.height == 180));
        let area: i64 = t.iter().map(Tile::area).sum();
        assert_eq!(area, 640 * 360);
    }

    #[test]
    fn far_blob_in_the_band_gets_a_tile_sky_does_not() {
        let (w, h) = (1242, 375);
        let mut m = Mat::zeros(h, w, CV_32F).unwrap().to_mat().unwrap();
        // A car-sized far blob at 60 m near the horizon, and a far "sky" patch at the top.
        for y in 165..185 {
            for x in 800..830 {
                *m.at_2d_mut::<f32>(y, x).unwrap() = 60.0;
            }
        }
        for y in 0..40 {
            for x in 100..300 {
                *m.at_2d_mut::<f32>(y, x).unwrap() = 200.0;
            }
        }
        let depth = DepthMap { metres: m };
        let tiling = Tiling::new(&TilingConfig::default()).unwrap();
        let tiles = tiling.dynamic_tiles(&depth, &calib(), 40.0, 0).unwrap();
        assert_eq!(tiles.len(), 1, "{tiles:?}");
        let t = &tiles[0];
        assert!(t.x <= 800 && t.x + t.width >= 830 && t.y <= 165 && t.y + t.height >= 185, "{t:?}");
        assert!(t.width >= 64 && t.width <= 160 && t.height >= 64 && t.height <= 160, "{t:?}");
        assert_eq!(t.depth_m, Some(60.0));
    }

    #[test]
    fn wide_regions_are_split_and_capped() {
        let (w, h) = (1242, 375);
        let mut m = Mat::zeros(h, w, CV_32F).unwrap().to_mat().unwrap();
        for y in 160..190 {
            for x in 100..1100 {
                *m.at_2d_mut::<f32>(y, x).unwrap() = 80.0;
            }
        }
        let depth = DepthMap { metres: m };
        let cfg = TilingConfig {
            max_tiles: 4,
            ..Default::default()
        };
        let tiles = Tiling::new(&cfg).unwrap().dynamic_tiles(&depth, &calib(), 40.0, 0).unwrap();
        assert_eq!(tiles.len(), 4);
        assert!(tiles.iter().all(|t| t.width <= 160 && t.height <= 160));
    }
}
