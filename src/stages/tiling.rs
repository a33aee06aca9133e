//! Stage 2 — selective tiling: which regions of the left image the far branch looks at, and how
//! much each is magnified.
//!
//! * `static`: a uniform grid (the paper splits 640×360 into four 320×180 tiles).
//! * depth-scaled far crops ([`Tiling::far_crops`]): an object of height `H` at depth `Z` is
//!   `fy·H/Z` pixels tall. The far field starts where the near branch stops being reliable and is
//!   cut into depth bands, each given the smallest magnification `m` that brings the object to
//!   the far detector's reliable height ([`Tiling::far_bands`]). In each band, the pixels whose
//!   depth lies in the band *and* whose height above the road (from the camera height and their
//!   row) fits a road user form a mask; its connected regions are grown by the expected object
//!   height at their depth (context, and the parts of an object its depth pixels missed), split
//!   with an overlap of the largest object extent so that every object is whole in one piece,
//!   bounded so that the magnified crop fits the far detector's canvas, merged where they
//!   overlap, and ordered farthest first (where the near branch misses most).
//! * crops placed by tracks ([`Tiling::tracked_crops`], a stream with tracks): around each tracked
//!   far object's predicted box, plus a rotating sweep — each frame one of `k` vertical slices of
//!   the frame, and the depth-scaled crops whose centre lies in it ([`sweep_slice`]) — so that the
//!   whole far field is looked at every `k` frames and new objects still become tracks.

use opencv::core::{self, Mat, MatTraitConst, Point, Rect, Size, CV_32S, CV_8U};
use opencv::imgproc;
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use crate::frame::region::{median, RoadBand};
use crate::frame::{BBox, Calibration, DepthMap, Tile};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TilingConfig {
    /// Static grid: columns × rows.
    pub static_cols: i32,
    pub static_rows: i32,
    /// Height of the object the far-field geometry is built for, metres. KITTI's mean car height
    /// is 1.53 m; cars are the shortest common road user (pedestrians 1.76 m, cyclists 1.74 m,
    /// vans and trucks taller), so a magnification that makes a car reliable makes them so too.
    pub object_height_m: f32,
    /// Magnifications the far branch may use (1 = the crop as it is), any order.
    pub magnifications: Vec<u32>,
    /// Where the far field starts, metres; 0 = where a car falls below the near detector's
    /// reliable height at the size the near branch feeds the frame (geometry).
    pub far_from_m: f32,
    /// At most this many far crops per frame (most object room kept); the learner may lower it.
    pub max_tiles: usize,
    /// Far-field regions with fewer pixels than this are ignored (depth noise).
    pub min_region_px: i32,
    /// Morphological closing (square kernel side, pixels) joining far pixels of one object —
    /// needed for sparse depth such as projected lidar.
    pub close_px: i32,
    /// Camera height above the road, metres (KITTI: 1.65).
    pub camera_height_m: f32,
    /// Tallest road user considered (a truck), metres; also the largest extent an object is
    /// given when crops are split (about a car's length, 3.9 m in KITTI).
    pub max_object_height_m: f32,
    /// Extra view above and below the road-user band (pitch, slopes), degrees: `fy·tan(margin)`
    /// rows, so that the band follows the camera's resolution (1.9° = 24 px at KITTI's fy 721).
    pub band_margin_deg: f32,
    /// The smallest object the far path goes after, frame pixels before magnification: the
    /// largest magnification's band reaches out to where a car (`object_height_m`) is this tall.
    /// 0 = to where the largest magnification brings a car to the far detector's reliable height.
    /// 6 px: NanoDet on ×2 bicubic crops finds 0.85 of the objects of the smallest height bin
    /// measured (5.4–11.7 px before magnification, docs/DETECTORS.md).
    pub min_object_px: f32,
}

impl Default for TilingConfig {
    fn default() -> Self {
        Self {
            static_cols: 2,
            static_rows: 2,
            object_height_m: 1.5,
            magnifications: vec![1, 2],
            far_from_m: 0.0,
            max_tiles: 8,
            min_region_px: 40,
            close_px: 7,
            camera_height_m: 1.65,
            max_object_height_m: 4.0,
            band_margin_deg: 1.9,
            min_object_px: 6.0,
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

/// One depth band of the far field and the magnification its crops get.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FarBand {
    /// Depths `[from_m, to_m)`, metres (`to_m` may be infinite).
    pub from_m: f32,
    pub to_m: f32,
    pub magnification: u32,
}

/// What [`Tiling::far_crops`] needs to know about one frame's far field.
#[derive(Debug, Clone, PartialEq)]
pub struct FarField {
    /// Nearest band first (from [`Tiling::far_bands`]).
    pub bands: Vec<FarBand>,
    /// The far detector's canvas, pixels: a magnified crop never exceeds it.
    pub canvas_width: i32,
    pub canvas_height: i32,
    /// At most this many crops.
    pub max_crops: usize,
    /// The tallest an object of the far field appears, frame pixels: anything taller is already
    /// reliable in the near branch (`h_near / s`, the near detector's reliable height through its
    /// feed scale `s`), so at depth `Z` the far field holds road users up to
    /// `min(max_object_height_m, Z·max_apparent_px/fy)` tall. `f32::INFINITY`: up to
    /// `max_object_height_m` at every depth.
    pub max_apparent_px: f32,
}

/// How tall an object of `height_m` at depth `z_m` appears, pixels: `fy·H/Z`.
pub fn apparent_height_px(fy: f32, height_m: f32, z_m: f32) -> f32 {
    fy * height_m / z_m
}

/// The depth up to which an object of `height_m`, fed to a detector at `scale` input pixels per
/// frame pixel, is at least `reliable_px` tall there: `Z = scale·fy·H / h`.
pub fn reach_m(fy: f32, scale: f32, height_m: f32, reliable_px: f32) -> f32 {
    scale * fy * height_m / reliable_px.max(1e-3)
}

/// A tracked object of the far field, as the far pass of its next frame sees it: where its track
/// predicts its box (frame pixels) and its filtered distance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FarTarget {
    pub bbox: BBox,
    pub distance_m: Option<f32>,
}

/// Which part of the far field a frame's sweep looks at: slice `frame_index mod frames` of the
/// frame's width cut into `frames` slices ([`sweep_slice`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sweep {
    pub frame_index: u64,
    /// `k`: the sweep covers the whole far field every this many frames (at least 1).
    pub frames: u32,
}

/// The columns `[x0, x1)` that frame `frame_index` of a sweep over `k` frames looks at: slice
/// `frame_index mod k` of `width` cut into `k` slices of equal width. Any `k` consecutive frames'
/// slices cover `[0, width)` once.
pub fn sweep_slice(frame_index: u64, k: u32, width: i32) -> (i32, i32) {
    let k = i64::from(k.max(1));
    let j = (frame_index % k as u64) as i64;
    let w = i64::from(width.max(0));
    ((w * j / k) as i32, (w * (j + 1) / k) as i32)
}

/// The crops of `tiles` that the sweep looks at in its frame: those whose centre column lies in
/// the frame's slice ([`sweep_slice`]). Over `k` consecutive frames of an unchanged far field every
/// crop is looked at exactly once.
pub fn sweep_crops(tiles: &[Tile], sweep: Sweep, width: i32) -> Vec<Tile> {
    let (x0, x1) = sweep_slice(sweep.frame_index, sweep.frames, width);
    tiles
        .iter()
        .filter(|t| {
            let c = i64::from(t.x) + i64::from(t.width) / 2;
            c >= i64::from(x0) && c < i64::from(x1)
        })
        .cloned()
        .collect()
}

/// The least side of a tracked object's crop, pixels once magnified: the far detector sees a
/// small far object with some road around it, as in a depth-scaled crop.
pub const MIN_TARGET_CROP_PX: i32 = 64;

impl FarField {
    /// The band of depth `z_m` (metres): the one holding it; nearer than the field, its first;
    /// beyond it, its last. `None` for an empty field or a depth that is not a positive number.
    pub fn band_at(&self, z_m: f32) -> Option<&FarBand> {
        if !(z_m.is_finite() && z_m > 0.0) {
            return None;
        }
        self.bands
            .iter()
            .find(|b| z_m >= b.from_m && z_m < b.to_m)
            .or_else(|| match self.bands.first() {
                Some(first) if z_m < first.from_m => Some(first),
                _ => self.bands.last(),
            })
    }
}

#[derive(Debug, Clone)]
pub struct Tiling {
    cfg: TilingConfig,
    magnifications: Vec<u32>,
}

impl Tiling {
    pub fn new(cfg: &TilingConfig) -> Result<Self, TilingError> {
        let err = |field: &'static str, detail: &str| TilingError::Config {
            field,
            detail: detail.into(),
        };
        if cfg.static_cols < 1 || cfg.static_rows < 1 || cfg.static_cols > 16 || cfg.static_rows > 16 {
            return Err(err("static_cols", "grid must be 1..=16 per side"));
        }
        if cfg.max_tiles == 0 {
            return Err(err("max_tiles", "must be >= 1"));
        }
        if !(cfg.object_height_m.is_finite() && cfg.object_height_m > 0.0) {
            return Err(err("object_height_m", "must be > 0"));
        }
        if !(cfg.far_from_m.is_finite() && cfg.far_from_m >= 0.0) {
            return Err(err("far_from_m", "must be >= 0 (0 = from the near detector's reliable height)"));
        }
        let mut mags = cfg.magnifications.clone();
        mags.sort_unstable();
        mags.dedup();
        if mags.is_empty() || mags.iter().any(|&m| !(1..=8).contains(&m)) {
            return Err(err("magnifications", "need at least one, each within 1..=8"));
        }
        if !(cfg.camera_height_m > 0.0 && cfg.max_object_height_m > 0.0) {
            return Err(err("camera_height_m", "camera and object heights must be > 0"));
        }
        if !(cfg.band_margin_deg.is_finite() && (0.0..30.0).contains(&cfg.band_margin_deg)) {
            return Err(err("band_margin_deg", "must be within 0..30 degrees"));
        }
        if !(cfg.min_object_px.is_finite() && cfg.min_object_px >= 0.0) {
            return Err(err("min_object_px", "must be >= 0 (0 = the largest magnification's reach)"));
        }
        Ok(Self {
            cfg: cfg.clone(),
            magnifications: mags,
        })
    }

    pub fn config(&self) -> &TilingConfig {
        &self.cfg
    }

    /// The magnifications offered, ascending.
    pub fn magnifications(&self) -> &[u32] {
        &self.magnifications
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
            margin_deg: self.cfg.band_margin_deg,
        }
    }

    /// The far field's depth bands from `from_m` outward: each depth gets the smallest offered
    /// magnification `m` with `m·feed_scale·fy·H/Z ≥ reliable_px` (the far detector's reliable
    /// height, fed at `feed_scale` input pixels per magnified pixel). The field ends where a car is
    /// `min_object_px` tall in the frame (the largest magnification's band is extended to it), or
    /// with `min_object_px = 0` at the reach of the largest magnification.
    /// Only magnifications in both `magnifications` and `available` (what the SR stage offers)
    /// are used.
    pub fn far_bands(&self, fy: f32, from_m: f32, feed_scale: f32, reliable_px: f32, available: &[u32]) -> Vec<FarBand> {
        let h = self.cfg.object_height_m;
        let mut out = Vec::new();
        let mut lo = from_m.max(0.0);
        for &m in self.magnifications.iter().filter(|m| available.contains(m)) {
            let hi = reach_m(fy, m as f32 * feed_scale, h, reliable_px);
            if hi > lo {
                out.push(FarBand {
                    from_m: lo,
                    to_m: hi,
                    magnification: m,
                });
                lo = hi;
            }
        }
        if self.cfg.min_object_px > 0.0 {
            let end = reach_m(fy, 1.0, h, self.cfg.min_object_px);
            match out.last_mut() {
                Some(last) if end > last.to_m => last.to_m = end,
                None if end > lo => {
                    if let Some(&m) = self.magnifications.iter().rev().find(|m| available.contains(m)) {
                        out.push(FarBand {
                            from_m: lo,
                            to_m: end,
                            magnification: m,
                        });
                    }
                }
                _ => {}
            }
        }
        out
    }

    /// Depth-scaled crops of the far field (see the module docs), farthest first, at most
    /// `field.max_crops`; each tile's `scale` is its magnification and `depth_m` the median depth
    /// of its far pixels. Farthest first because that is where a crop gains most per canvas
    /// pixel: every band brings its objects to between one and two reliable heights of the far
    /// detector (so a found object costs about the same canvas area in every band), while the
    /// near branch's recall falls with distance. A budget that cannot take every crop gives up
    /// the field's near start, where the near branch still finds most objects.
    pub fn far_crops(&self, depth: &DepthMap, calib: &Calibration, field: &FarField) -> Result<Vec<Tile>, TilingError> {
        let (w, h) = (depth.width(), depth.height());
        let data = depth.metres.data_typed::<f32>()?;
        let (fy, cy) = (calib.fy as f32, calib.cy as f32);
        let band = self.road_band();
        let obj_h = self.cfg.object_height_m;
        let mut ranked: Vec<((f32, usize), Tile)> = Vec::new();
        for b in &field.bands {
            let m = b.magnification.max(1) as i32;
            let (max_w, max_h) = (field.canvas_width / m, field.canvas_height / m);
            if max_w < 8 || max_h < 8 {
                continue;
            }
            let (top, bottom) = band.rows(calib, b.from_m.max(1e-3), h);
            if bottom - top < 2 {
                continue;
            }
            // Pixels of this band where a road user can be: depth in [from, to) and a height above
            // the road between 0 and the tallest object (± the band margin) at that depth. The
            // mask covers the band's rows only (row `top` is its row 0).
            let mut mask = Mat::zeros(bottom - top, w, CV_8U)?.to_mat()?;
            {
                let out = mask.data_typed_mut::<u8>()?;
                let (tallest_m, below_m) = (band.max_object_height_m, band.camera_height_m);
                let margin = band.margin_px(fy);
                for y in top..bottom {
                    let row = (y * w) as usize;
                    let yf = y as f32;
                    for x in 0..w as usize {
                        let d = data[row + x];
                        if !(d >= b.from_m && d < b.to_m && d.is_finite()) {
                            continue;
                        }
                        // The road contact row at this depth, and the top of the tallest road user
                        // the far field holds there.
                        let contact = cy + fy * below_m / d;
                        let tall = (fy * tallest_m / d).min(field.max_apparent_px);
                        let (y_top, y_bottom) = (contact - tall - margin, contact + margin);
                        if yf >= y_top && yf <= y_bottom {
                            out[((y - top) * w) as usize + x] = 255;
                        }
                    }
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
            let in_band = |d: f32| d >= b.from_m && d < b.to_m;
            let mut rects = Vec::new();
            for i in 1..n {
                if *stats.at_2d::<i32>(i, imgproc::CC_STAT_AREA)? < self.cfg.min_region_px {
                    continue;
                }
                let r = Rect::new(
                    *stats.at_2d::<i32>(i, imgproc::CC_STAT_LEFT)?,
                    *stats.at_2d::<i32>(i, imgproc::CC_STAT_TOP)? + top,
                    *stats.at_2d::<i32>(i, imgproc::CC_STAT_WIDTH)?,
                    *stats.at_2d::<i32>(i, imgproc::CC_STAT_HEIGHT)?,
                );
                let Some(z) = depth_stats(data, w, r, in_band).1 else {
                    continue;
                };
                // Context: one expected object height on every side; pieces overlap by the
                // largest object extent, so an object cut by one piece is whole in its neighbour.
                let margin = apparent_height_px(fy, obj_h, z).ceil() as i32;
                let overlap = apparent_height_px(fy, self.cfg.max_object_height_m, z).ceil() as i32;
                let grown = Rect::new(r.x - margin, r.y - margin, r.width + 2 * margin, r.height + 2 * margin) & Rect::new(0, 0, w, h);
                rects.extend(split_with_overlap(grown, max_w, max_h, overlap));
            }
            for r in merge_overlapping(rects, max_w, max_h, w, h) {
                if let (n, Some(median)) = depth_stats(data, w, r, in_band) {
                    ranked.push((
                        (median, n),
                        Tile {
                            x: r.x,
                            y: r.y,
                            width: r.width,
                            height: r.height,
                            scale: b.magnification,
                            depth_m: Some(median),
                        },
                    ));
                }
            }
        }
        // Farthest first; of equal depth, the one with more far pixels.
        ranked.sort_by(|a, b| b.0 .0.total_cmp(&a.0 .0).then(b.0 .1.cmp(&a.0 .1)));
        ranked.truncate(field.max_crops.max(1));
        Ok(ranked.into_iter().map(|(_, t)| t).collect())
    }

    /// Crops around tracked far objects: each target's predicted box grown by one object height
    /// on every side (the larger of the box's own and a car's at its depth: context, and room for
    /// the prediction's error), at least [`MIN_TARGET_CROP_PX`] once magnified, magnified by the
    /// band rule of the depth-scaled crops (the band of the track's distance; without one, of the
    /// depth at which a car is as tall as the box) and bounded so that the magnified crop fits
    /// the canvas. Targets farthest first, at most `4·field.max_crops` of them; crops of one
    /// magnification that overlap are merged while they fit. A box that is not a box or lies
    /// outside the frame gets no crop; one larger than the canvas allows is cut around its centre.
    pub fn target_crops(&self, targets: &[FarTarget], calib: &Calibration, field: &FarField, width: i32, height: i32) -> Vec<Tile> {
        let fy = calib.fy as f32;
        let obj_h = self.cfg.object_height_m;
        let (wf, hf) = (width as f32, height as f32);
        let mut placed: Vec<(f32, Tile)> = Vec::new();
        for t in targets {
            let b = t.bbox;
            if !(b.to_array().iter().all(|v| v.is_finite()) && b.x2 > b.x1 && b.y2 > b.y1) {
                continue;
            }
            // The part of the box inside the frame.
            let seen = BBox::new(b.x1.max(0.0), b.y1.max(0.0), b.x2.min(wf), b.y2.min(hf));
            if seen.width() < 1.0 || seen.height() < 1.0 {
                continue;
            }
            let hb = b.height();
            let z = t
                .distance_m
                .filter(|z| z.is_finite() && *z > 0.0)
                .unwrap_or_else(|| fy * obj_h / hb.max(1.0));
            let Some(band) = field.band_at(z) else { continue };
            let m = band.magnification.max(1) as i32;
            let (max_w, max_h) = (field.canvas_width / m, field.canvas_height / m);
            if max_w < 8 || max_h < 8 {
                continue;
            }
            let ctx = hb.max(apparent_height_px(fy, obj_h, z)).min(hf);
            let grown = BBox::new(
                (seen.x1 - ctx).max(0.0),
                (seen.y1 - ctx).max(0.0),
                (seen.x2 + ctx).min(wf),
                (seen.y2 + ctx).min(hf),
            );
            // Bounded by the canvas: cut around the visible box's centre, inside the frame.
            let side = |lo: f32, hi: f32, centre: f32, max: i32, len: i32| -> (i32, i32) {
                let (lo, hi) = (lo.floor() as i32, hi.ceil() as i32);
                let (lo, hi) = (lo.clamp(0, len), hi.clamp(0, len));
                if hi - lo <= max {
                    return (lo, hi - lo);
                }
                let start = (centre.round() as i32 - max / 2).clamp(0, (len - max).max(0));
                (start, max.min(len))
            };
            let (cx, cy) = ((seen.x1 + seen.x2) / 2.0, (seen.y1 + seen.y2) / 2.0);
            let (x, rw) = side(grown.x1, grown.x2, cx, max_w, width);
            let (y, rh) = side(grown.y1, grown.y2, cy, max_h, height);
            let min = (MIN_TARGET_CROP_PX / m).min(max_w).min(max_h);
            let r = fit(Rect::new(x, y, rw, rh), min, width, height);
            if r.width < 1 || r.height < 1 {
                continue;
            }
            placed.push((
                z,
                Tile {
                    x: r.x,
                    y: r.y,
                    width: r.width,
                    height: r.height,
                    scale: band.magnification,
                    depth_m: Some(z),
                },
            ));
        }
        placed.sort_by(|a, b| b.0.total_cmp(&a.0));
        placed.truncate(field.max_crops.max(1).saturating_mul(4));
        self.merge_crops(placed.into_iter().map(|(_, t)| t).collect(), field, width, height)
    }

    /// The far pass of a frame of a stream with tracks: the crops around its tracked far objects
    /// ([`Tiling::target_crops`], farthest first) first, then the sweep's share of the
    /// depth-scaled crops ([`Tiling::far_crops`], those in this frame's slice: [`sweep_crops`],
    /// farthest first); crops of one magnification that overlap are merged while they fit.
    pub fn tracked_crops(
        &self,
        depth: &DepthMap,
        calib: &Calibration,
        field: &FarField,
        targets: &[FarTarget],
        sweep: Sweep,
    ) -> Result<Vec<Tile>, TilingError> {
        let (w, h) = (depth.width(), depth.height());
        let mut tiles = self.target_crops(targets, calib, field, w, h);
        // The sweep's crops farthest first, after the tracked objects' (a budgeted far pass
        // takes them in this order).
        let mut swept = sweep_crops(&self.far_crops(depth, calib, field)?, sweep, w);
        swept.sort_by(|a, b| b.depth_m.unwrap_or(0.0).total_cmp(&a.depth_m.unwrap_or(0.0)));
        tiles.extend(swept);
        Ok(self.merge_crops(tiles, field, w, h))
    }

    /// `tiles` with the overlapping ones of each magnification merged while the magnified union
    /// fits the canvas (of two that cannot merge, one mostly inside the other is dropped); each
    /// merged crop takes the place of its first part, and the smallest depth of its parts.
    fn merge_crops(&self, tiles: Vec<Tile>, field: &FarField, width: i32, height: i32) -> Vec<Tile> {
        let mut mags: Vec<u32> = tiles.iter().map(|t| t.scale).collect();
        mags.sort_unstable();
        mags.dedup();
        let mut out: Vec<(usize, Tile)> = Vec::new();
        for m in mags {
            let (max_w, max_h) = (field.canvas_width / m.max(1) as i32, field.canvas_height / m.max(1) as i32);
            let own: Vec<(usize, &Tile)> = tiles.iter().enumerate().filter(|(_, t)| t.scale == m).collect();
            let merged = merge_overlapping(own.iter().map(|(_, t)| t.rect()).collect(), max_w, max_h, width, height);
            for r in merged {
                let parts: Vec<&(usize, &Tile)> = own.iter().filter(|(_, t)| (t.rect() & r).area() > 0).collect();
                let first = parts.iter().map(|p| p.0).min().unwrap_or(usize::MAX);
                let depth = parts.iter().filter_map(|p| p.1.depth_m).reduce(f32::min);
                out.push((
                    first,
                    Tile {
                        x: r.x,
                        y: r.y,
                        width: r.width,
                        height: r.height,
                        scale: m,
                        depth_m: depth,
                    },
                ));
            }
        }
        out.sort_by_key(|(i, _)| *i);
        out.into_iter().map(|(_, t)| t).collect()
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

/// Cuts `r` into pieces of at most `max_w`×`max_h` that overlap by `overlap` pixels (at most half
/// a piece).
fn split_with_overlap(r: Rect, max_w: i32, max_h: i32, overlap: i32) -> Vec<Rect> {
    let starts = |pos: i32, len: i32, max: i32| -> Vec<(i32, i32)> {
        if len <= max {
            return vec![(pos, len)];
        }
        let ov = overlap.clamp(0, max / 2);
        let n = ((len - ov) + (max - ov) - 1) / (max - ov);
        // Spread the pieces evenly: the first starts at `pos`, the last ends at `pos + len`.
        (0..n)
            .map(|i| {
                let s = if n == 1 { pos } else { pos + (len - max) * i / (n - 1) };
                (s, max)
            })
            .collect()
    };
    let mut out = Vec::new();
    for (y, hh) in starts(r.y, r.height, max_h) {
        for (x, ww) in starts(r.x, r.width, max_w) {
            out.push(Rect::new(x, y, ww, hh));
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

/// Merges overlapping rects while the union still fits within `max_w`×`max_h`; of two that
/// cannot merge, one mostly (≥ 80 %) inside the other is dropped.
fn merge_overlapping(mut rects: Vec<Rect>, max_w: i32, max_h: i32, w: i32, h: i32) -> Vec<Rect> {
    loop {
        let mut merged = false;
        'outer: for i in 0..rects.len() {
            for j in (i + 1)..rects.len() {
                let (a, b) = (rects[i], rects[j]);
                if (a & b).area() > 0 {
                    let u = a | b;
                    if u.width <= max_w && u.height <= max_h {
                        rects[i] = fit(u, 0, w, h);
                        rects.swap_remove(j);
                        merged = true;
                        break 'outer;
                    }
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

/// Over the pixels of `r` whose depth passes `keep`: their count and median depth.
fn depth_stats(data: &[f32], w: i32, r: Rect, keep: impl Fn(f32) -> bool) -> (usize, Option<f32>) {
    let mut v = Vec::new();
    for y in r.y.max(0)..r.y + r.height {
        let row = (y * w) as usize;
        for x in r.x.max(0)..(r.x + r.width).min(w) {
            let Some(&d) = data.get(row + x as usize) else { continue };
            if d > 0.0 && d.is_finite() && keep(d) {
                v.push(d);
            }
        }
    }
    (v.len(), median(&mut v))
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
            cx_right: None,
        }
    }

    fn field(t: &Tiling, from_m: f32) -> FarField {
        FarField {
            bands: t.far_bands(721.5, from_m, 1.0, 24.0, &[1, 2, 4]),
            canvas_width: 512,
            canvas_height: 512,
            max_crops: 8,
            max_apparent_px: f32::INFINITY,
        }
    }

    /// A depth map of zeros with `blobs` (x0, y0, x1, y1, metres) painted in.
    fn depth(blobs: &[(i32, i32, i32, i32, f32)]) -> DepthMap {
        let mut m = Mat::zeros(375, 1242, CV_32F).unwrap().to_mat().unwrap();
        for &(x0, y0, x1, y1, z) in blobs {
            for y in y0..y1 {
                for x in x0..x1 {
                    *m.at_2d_mut::<f32>(y, x).unwrap() = z;
                }
            }
        }
        DepthMap { metres: m }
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
    fn magnification_follows_depth() {
        let t = Tiling::new(&TilingConfig {
            magnifications: vec![1, 2, 3, 4],
            min_object_px: 0.0,
            ..Default::default()
        })
        .unwrap();
        // A 1.5 m car at Z is 721.5·1.5/Z px: 24 px (the far detector's reliable height here) at
        // 45.1 m, so ×1 reaches 45.1 m, ×2 90.2 m, ×4 everything beyond.
        let bands = t.far_bands(721.5, 20.0, 1.0, 24.0, &[1, 2, 4]);
        assert_eq!(bands.len(), 3, "{bands:?}");
        assert_eq!((bands[0].magnification, bands[1].magnification, bands[2].magnification), (1, 2, 4));
        assert_eq!(bands[0].from_m, 20.0);
        assert!(
            (bands[0].to_m - 45.09).abs() < 0.05 && (bands[1].to_m - 90.19).abs() < 0.05,
            "{bands:?}"
        );
        // The field ends where even x4 leaves a car below the reliable height (6 px: 180 m).
        assert!((bands[2].to_m - 180.38).abs() < 0.1, "{bands:?}");
        // The far field starting beyond ×1's reach: no ×1 band, ×2 from the start.
        let bands = t.far_bands(721.5, 60.0, 1.0, 24.0, &[1, 2, 4]);
        assert_eq!(bands.iter().map(|b| b.magnification).collect::<Vec<_>>(), vec![2, 4]);
        assert_eq!(bands[0].from_m, 60.0);
        // A detector fed at half size reaches half as far.
        let half = t.far_bands(721.5, 10.0, 0.5, 24.0, &[1, 2, 4]);
        // A magnification the SR stage does not offer is skipped.
        let no2 = t.far_bands(721.5, 20.0, 1.0, 24.0, &[1, 4]);
        assert_eq!(no2.iter().map(|b| b.magnification).collect::<Vec<_>>(), vec![1, 4]);
        assert!((no2[1].from_m - 45.09).abs() < 0.05);
        assert!((half[0].to_m - 22.55).abs() < 0.05, "{half:?}");
        // Only ×4 offered: one band from the start outward.
        let only4 = Tiling::new(&TilingConfig {
            magnifications: vec![4],
            min_object_px: 0.0,
            ..Default::default()
        })
        .unwrap()
        .far_bands(721.5, 40.0, 1.0, 24.0, &[1, 2, 4]);
        assert_eq!(only4.len(), 1);
        assert_eq!((only4[0].from_m, only4[0].magnification), (40.0, 4));
    }

    #[test]
    fn the_field_reaches_the_smallest_object_the_far_path_goes_after() {
        // The defaults: x1 and x2, and the last band out to where a car is 6 px tall
        // (721.5·1.5/6 = 180.4 m), not to x2's reach of the reliable height (90.2 m).
        let t = Tiling::new(&TilingConfig::default()).unwrap();
        let bands = t.far_bands(721.5, 20.0, 1.0, 24.0, &[1, 2, 4]);
        assert_eq!(bands.iter().map(|b| b.magnification).collect::<Vec<_>>(), vec![1, 2]);
        assert!((bands[1].from_m - 45.09).abs() < 0.05, "{bands:?}");
        assert!((bands[1].to_m - 180.38).abs() < 0.1, "{bands:?}");
        // Half the resolution: half as far (a car is 6 px at 90.2 m).
        let half = t.far_bands(360.75, 10.0, 1.0, 24.0, &[1, 2]);
        assert!((half.last().unwrap().to_m - 90.19).abs() < 0.1, "{half:?}");
        // A far field that starts beyond every magnification's reach still gets the largest.
        let beyond = t.far_bands(721.5, 100.0, 1.0, 24.0, &[1, 2]);
        assert_eq!(beyond.len(), 1, "{beyond:?}");
        assert_eq!((beyond[0].from_m, beyond[0].magnification), (100.0, 2));
        // Nothing beyond the smallest object's distance.
        assert!(t.far_bands(721.5, 200.0, 1.0, 24.0, &[1, 2]).is_empty());
        // A bad value is named.
        let e = Tiling::new(&TilingConfig {
            min_object_px: -1.0,
            ..Default::default()
        })
        .unwrap_err();
        assert!(e.to_string().contains("tiling.min_object_px"), "{e}");
    }

    #[test]
    fn crops_are_magnified_by_depth_and_cover_the_band_from_its_start() {
        let t = Tiling::new(&TilingConfig::default()).unwrap();
        // Cars standing on the road: bottom row at cy + fy·1.65/Z, top 1.5 m higher.
        let car = |x: i32, z: f32| {
            let bottom = (172.9 + 721.5 * 1.65 / z) as i32;
            let hpx = (721.5 * 1.5 / z) as i32;
            (x, bottom - hpx, x + (hpx as f32 * 1.6) as i32, bottom, z)
        };
        let d = depth(&[car(100, 25.0), car(500, 60.0), car(900, 120.0)]);
        let crops = t.far_crops(&d, &calib(), &field(&t, 20.0)).unwrap();
        assert_eq!(crops.len(), 3, "{crops:?}");
        let at = |x: i32| crops.iter().find(|c| c.x <= x && c.x + c.width > x).unwrap();
        assert_eq!(at(110).scale, 1);
        assert_eq!(at(510).scale, 2);
        // 120 m is beyond x2's reach of the reliable height (90 m) but nearer than a 6-px car.
        assert_eq!(at(905).scale, 2);
        for c in &crops {
            // Magnified crops fit the canvas; the car plus one car height of context is inside.
            assert!(c.width * c.scale as i32 <= 512 && c.height * c.scale as i32 <= 512, "{c:?}");
            let z = c.depth_m.unwrap();
            let (x0, y0, x1, y1, _) = car([100, 500, 900].into_iter().find(|&x| c.x <= x + 5 && c.x + c.width > x).unwrap(), z);
            let m = (721.5 * 1.5 / z) as i32;
            assert!(
                c.x <= x0 - m + 1 && c.y <= y0 - m + 1 && c.x + c.width >= x1 + m - 1 && c.y + c.height >= y1 + m - 1,
                "{c:?}"
            );
        }
        // The far field starting at 40 m: the 25 m car is left to the near branch.
        let crops = t.far_crops(&d, &calib(), &field(&t, 40.0)).unwrap();
        assert_eq!(crops.len(), 2, "{crops:?}");
        assert!(crops.iter().all(|c| c.depth_m.unwrap() > 40.0));
    }

    #[test]
    fn far_pixels_outside_the_road_user_band_get_no_crop() {
        let t = Tiling::new(&TilingConfig::default()).unwrap();
        // Far depth in the sky (rows 0..40: 10+ m above the road at 60 m) and on a facade 8 m up.
        let facade_row = (172.9 - 721.5 * (8.0 - 1.65) / 60.0) as i32;
        let d = depth(&[(100, 0, 300, 40, 200.0), (600, facade_row - 10, 700, facade_row, 60.0)]);
        assert!(t.far_crops(&d, &calib(), &field(&t, 20.0)).unwrap().is_empty());
    }

    #[test]
    fn wide_regions_are_split_with_overlap_and_capped() {
        let t = Tiling::new(&TilingConfig::default()).unwrap();
        // A wall of far depth across the road at 80 m (×2): 1000 px wide, crops at most 256 px.
        let d = depth(&[(100, 160, 1100, 190, 80.0)]);
        let mut f = field(&t, 20.0);
        let all = t.far_crops(&d, &calib(), &f).unwrap();
        assert!(all.len() >= 4 && all.len() <= 8, "{all:?}");
        assert!(all.iter().all(|c| c.scale == 2 && c.width <= 256 && c.height <= 256));
        // Neighbours overlap by at least the largest object extent at 80 m (4 m: 36 px).
        let mut xs: Vec<(i32, i32)> = all.iter().map(|c| (c.x, c.x + c.width)).collect();
        xs.sort();
        for p in xs.windows(2) {
            assert!(p[0].1 - p[1].0 >= 36, "{xs:?}");
        }
        f.max_crops = 2;
        assert_eq!(t.far_crops(&d, &calib(), &f).unwrap().len(), 2);
    }

    #[test]
    fn the_sweep_covers_the_whole_field_in_k_frames() {
        let t = Tiling::new(&TilingConfig::default()).unwrap();
        // A far field across the frame: walls of depth at 60 m (x2) and 30 m (x1), plus two cars.
        let d = depth(&[(0, 160, 1242, 185, 60.0), (0, 190, 1242, 200, 30.0), (300, 170, 340, 186, 120.0)]);
        let mut f = field(&t, 20.0);
        f.max_crops = 64;
        let all = t.far_crops(&d, &calib(), &f).unwrap();
        assert!(all.len() >= 6, "{all:?}");
        for k in 1..=7u32 {
            for start in [0u64, 3, 1_000_003] {
                let mut seen = vec![0usize; all.len()];
                let mut columns = vec![0u8; 1242];
                for i in start..start + u64::from(k) {
                    let sweep = Sweep { frame_index: i, frames: k };
                    let (x0, x1) = sweep_slice(i, k, 1242);
                    assert!(0 <= x0 && x0 <= x1 && x1 <= 1242);
                    for c in &mut columns[x0 as usize..x1 as usize] {
                        *c += 1;
                    }
                    for c in sweep_crops(&all, sweep, 1242) {
                        seen[all.iter().position(|a| *a == c).unwrap()] += 1;
                    }
                }
                // Every column in one slice, every crop looked at exactly once.
                assert!(columns.iter().all(|&c| c == 1), "k {k} from {start}");
                assert!(seen.iter().all(|&n| n == 1), "k {k} from {start}: {seen:?}");
            }
        }
        // k = 1: every crop every frame.
        assert_eq!(sweep_crops(&all, Sweep { frame_index: 9, frames: 1 }, 1242), all);
        // k = 0 is taken as 1; a frame of no width has no columns.
        assert_eq!(sweep_slice(5, 0, 1242), (0, 1242));
        assert_eq!(sweep_slice(5, 4, 0), (0, 0));
        // Through tracked_crops without targets: the slice's crops, merged.
        let slice = t.tracked_crops(&d, &calib(), &f, &[], Sweep { frame_index: 2, frames: 4 }).unwrap();
        let (x0, x1) = sweep_slice(2, 4, 1242);
        assert!(!slice.is_empty());
        assert!(slice.iter().all(|c| c.x + c.width > x0 && c.x < x1), "{slice:?}");
    }

    #[test]
    fn target_crops_are_magnified_by_the_band_rule_and_hold_the_object_with_context() {
        let t = Tiling::new(&TilingConfig::default()).unwrap();
        let f = field(&t, 20.0);
        let target = |x: f32, y: f32, w: f32, h: f32, z: Option<f32>| FarTarget {
            bbox: BBox::new(x, y, x + w, y + h),
            distance_m: z,
        };
        // A car at 60 m (x2 band) and one at 30 m (x1), apart.
        let crops = t.target_crops(
            &[
                target(300.0, 170.0, 27.0, 18.0, Some(60.0)),
                target(900.0, 160.0, 55.0, 36.0, Some(30.0)),
            ],
            &calib(),
            &f,
            1242,
            375,
        );
        assert_eq!(crops.len(), 2, "{crops:?}");
        // Farthest first.
        assert_eq!((crops[0].scale, crops[1].scale), (2, 1));
        let holds = |c: &Tile, x0: i32, y0: i32, x1: i32, y1: i32| c.x <= x0 && c.y <= y0 && c.x + c.width >= x1 && c.y + c.height >= y1;
        // One box height of context on every side.
        assert!(holds(&crops[0], 300 - 18, 170 - 18, 327 + 18, 188 + 18), "{:?}", crops[0]);
        assert!(holds(&crops[1], 900 - 36, 160 - 36, 955 + 36, 196 + 36), "{:?}", crops[1]);
        // Without a distance, the depth of a car as tall as the box: 8 px is 135 m (x2).
        let c = t.target_crops(&[target(600.0, 175.0, 12.0, 8.0, None)], &calib(), &f, 1242, 375);
        assert_eq!(c.len(), 1);
        assert_eq!(c[0].scale, 2);
        // Small objects still get MIN_TARGET_CROP_PX once magnified.
        assert!(
            c[0].width * 2 >= MIN_TARGET_CROP_PX && c[0].height * 2 >= MIN_TARGET_CROP_PX,
            "{c:?}"
        );
        // Two overlapping targets of one band: one crop.
        let c = t.target_crops(
            &[
                target(600.0, 175.0, 12.0, 8.0, Some(130.0)),
                target(610.0, 176.0, 12.0, 8.0, Some(140.0)),
            ],
            &calib(),
            &f,
            1242,
            375,
        );
        assert_eq!(c.len(), 1, "{c:?}");
    }

    #[test]
    fn targets_outside_the_frame_or_absurd_give_no_crop_or_clamped_crops() {
        let t = Tiling::new(&TilingConfig::default()).unwrap();
        let f = field(&t, 20.0);
        let target = |b: BBox, z: Option<f32>| FarTarget { bbox: b, distance_m: z };
        let none = [
            // Outside the frame on every side.
            target(BBox::new(-80.0, 170.0, -10.0, 190.0), Some(60.0)),
            target(BBox::new(1300.0, 170.0, 1340.0, 190.0), Some(60.0)),
            target(BBox::new(500.0, -90.0, 540.0, -2.0), Some(60.0)),
            target(BBox::new(500.0, 400.0, 540.0, 420.0), Some(60.0)),
            // Not boxes.
            target(BBox::new(f32::NAN, 170.0, 540.0, 190.0), Some(60.0)),
            target(BBox::new(500.0, 170.0, f32::INFINITY, 190.0), None),
            target(BBox::new(540.0, 170.0, 500.0, 190.0), Some(60.0)),
            target(BBox::new(500.0, 170.0, 500.0, 190.0), Some(60.0)),
            // Less than a pixel of box.
            target(BBox::new(500.0, 170.0, 500.001, 170.001), Some(0.0)),
        ];
        for n in &none {
            assert!(t.target_crops(std::slice::from_ref(n), &calib(), &f, 1242, 375).is_empty(), "{n:?}");
        }
        // Absurd but finite boxes and distances: clamped crops inside the frame that fit the canvas.
        let absurd = [
            target(BBox::new(-1e30, -1e30, 1e30, 1e30), Some(60.0)),
            target(BBox::new(-1e9, 170.0, 600.0, 1e9), None),
            target(BBox::new(1200.0, 360.0, 1e12, 1e12), Some(f32::NAN)),
            target(BBox::new(500.0, 170.0, 520.0, 180.0), Some(-5.0)),
            target(BBox::new(500.0, 170.0, 520.0, 180.0), Some(1e30)),
        ];
        for a in &absurd {
            let c = t.target_crops(std::slice::from_ref(a), &calib(), &f, 1242, 375);
            assert_eq!(c.len(), 1, "{a:?}: {c:?}");
            let c = &c[0];
            let m = c.scale as i32;
            assert!(
                c.x >= 0 && c.y >= 0 && c.x + c.width <= 1242 && c.y + c.height <= 375,
                "{a:?}: {c:?}"
            );
            assert!(
                c.width >= 1 && c.height >= 1 && c.width * m <= 512 && c.height * m <= 512,
                "{a:?}: {c:?}"
            );
        }
        // Thousands of targets stay bounded (4 per allowed crop before merging).
        let many: Vec<FarTarget> = (0..10_000)
            .map(|i| {
                target(
                    BBox::new((i % 1200) as f32, 170.0, (i % 1200) as f32 + 10.0, 178.0),
                    Some(100.0 + (i % 50) as f32),
                )
            })
            .collect();
        assert!(t.target_crops(&many, &calib(), &f, 1242, 375).len() <= 4 * f.max_crops);
        // An empty far field (nothing offered) gives no crop.
        let empty = FarField {
            bands: Vec::new(),
            ..f.clone()
        };
        assert!(t.target_crops(&absurd, &calib(), &empty, 1242, 375).is_empty());
    }

    #[test]
    fn bad_settings_name_the_field() {
        let e = Tiling::new(&TilingConfig {
            magnifications: vec![],
            ..Default::default()
        })
        .unwrap_err();
        assert!(e.to_string().contains("tiling.magnifications"), "{e}");
        let e = Tiling::new(&TilingConfig {
            far_from_m: -1.0,
            ..Default::default()
        })
        .unwrap_err();
        assert!(e.to_string().contains("tiling.far_from_m"), "{e}");
    }
}
