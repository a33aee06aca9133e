//! A plan: what the pipeline does with one frame, as data. Every mode is a plan, and one function
//! ([`super::Pipeline`]'s executor) runs any plan:
//!
//! - which detector sees the whole frame ([`FramePass`]: the near branch, or the large detector
//!   at its standard input size for `baseline` and SAHI's standard prediction);
//! - which crops the far branch looks at ([`Crops`]: none, fixed rectangles, depth-scaled crops
//!   of the far field that the tiling stage cuts once depth is known, or on a stream with tracks
//!   crops around its tracked far objects plus a rotating sweep of the far field), each with its
//!   magnification (a [`Tile`]'s `scale`: 1 = the crop as it is, 2, 4);
//! - how the crops reach the far detector ([`Feed`]: packed into canvases sized for it, or each
//!   resized to its input as SAHI does);
//! - which fusion merges the boxes, and (adaptive) the gate that may turn the crops off.
//!
//! Below the plan types: packing magnified crops into canvases and mapping a box found on a
//! canvas back to the frame through [`Transform`]s.

use super::FarBudget;
use crate::frame::{BBox, Scored, Tile, Transform};
use crate::stages::decision::DecisionParams;
use crate::stages::detect::{pack_mosaic, Placement};
use crate::stages::tiling::{FarField, FarTarget, Sweep};

/// Which detector sees the whole frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FramePass {
    /// Nothing on the whole frame.
    None,
    /// The near (small) detector: the near branch.
    Near,
    /// The large detector at its standard input size (`baseline`, SAHI's standard prediction).
    Large,
}

/// Where the far branch's crops come from.
#[derive(Debug, Clone, PartialEq)]
pub enum Crops {
    /// No far branch.
    None,
    /// Known before depth (the static grid, SAHI's slices, full-frame SR's grid), in frame pixels,
    /// each tile's `scale` its magnification.
    Fixed(Vec<Tile>),
    /// Depth-scaled crops of the far field, at most this many (the tile budget).
    DepthScaled { max_crops: usize },
    /// A stream with tracks: crops around its tracked far objects plus the sweep's slice of the
    /// depth-scaled crops of `field` (the frame's far field, its `max_crops` the tile budget),
    /// cut once depth is known ([`crate::stages::tiling::Tiling::tracked_crops`]).
    Tracked {
        field: FarField,
        targets: Vec<FarTarget>,
        sweep: Sweep,
    },
}

/// How crops reach the far detector.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Feed {
    /// Magnified crops packed into canvases sized to them (stride-aligned, at most the far
    /// detector's whole-frame input each), fed as they are; crops are kept in order while their
    /// pixels fit `budget_px` ([`pack_to_content`]).
    Canvases { budget_px: i64 },
    /// Each crop on its own, resized to the detector's input (SAHI's slices).
    EachResized,
}

/// Which fusion merges the boxes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FusionKind {
    /// `[fusion]`.
    Default,
    /// SAHI's postprocess (`[sahi]` merge, metric and threshold; nothing else).
    Sahi,
}

/// The adaptive gate: after the near branch and depth, the decision over the scene scores may
/// turn the far crops off.
#[derive(Debug, Clone, Copy)]
pub struct Gate<'a> {
    pub params: &'a DecisionParams,
    /// The camera's last decisions (for `Sh`).
    pub recent: &'a [bool],
}

/// What the pipeline does with one frame.
#[derive(Debug, Clone)]
pub struct Plan<'a> {
    pub frame_pass: FramePass,
    pub crops: Crops,
    pub feed: Feed,
    /// Super-resolve the whole frame once and cut the crops out of it (`full-sr`), instead of
    /// magnifying each crop.
    pub sr_whole_frame: bool,
    pub fusion: FusionKind,
    pub gate: Option<Gate<'a>>,
    /// A real-time frame's far budget: canvases sized to it, no far call after its deadline.
    pub budget: Option<FarBudget>,
}

impl Plan<'_> {
    /// The plan with only a whole-frame pass.
    pub fn frame_only(frame_pass: FramePass) -> Plan<'static> {
        Plan {
            frame_pass,
            crops: Crops::None,
            feed: Feed::EachResized,
            sr_whole_frame: false,
            fusion: FusionKind::Default,
            gate: None,
            budget: None,
        }
    }
}

/// Magnified crops laid out on canvases.
#[derive(Debug, Clone, PartialEq)]
pub struct Packing {
    /// Canvas sizes (width, height), largest first ([`Split::Ranked`]: the first group's first).
    pub canvases: Vec<(i32, i32)>,
    /// Per crop, where it sits (`None`: left out, over the budget).
    pub placed: Vec<Option<Placement>>,
    /// [`Split::Ranked`]: the canvas pixels of each group (the first, the rest).
    pub group_px: Vec<i64>,
}

impl Packing {
    /// Pixels of all canvases.
    pub fn pixels(&self) -> i64 {
        self.canvases.iter().map(|&(w, h)| i64::from(w) * i64::from(h)).sum()
    }
}

/// A packing's cost (pixels), its canvases' sizes and where each crop sits.
type Candidate = (i64, Vec<(i32, i32)>, Vec<Placement>);

/// Packs magnified crops of `sizes` (in priority order) into canvases sized to their content.
///
/// - Crops are kept in order while their pixels fit `budget_px` (a later, smaller crop still
///   takes the room left).
/// - The kept crops are split into `parts` groups of about equal pixels (largest first into the
///   lightest group), so that as many far-detector calls of about equal cost can run at once; a
///   group of fewer than `min_part_px` pixels is not split off.
/// - Each group is shelf-packed (tallest first, `gap` pixels apart) into canvases at most
///   `max_w`×`max_h`, at the canvas width that gives the fewest pixels once every canvas is
///   trimmed to its content and rounded up to `stride`. A crop larger than `max_w`×`max_h` gets a
///   canvas of its own, of its own size rounded up to `stride`.
/// - Without `trim` (a detector that resizes what it is given to a fixed input), every canvas is
///   `max_w`×`max_h`, so that crops reach the detector at their magnification.
/// - With `split` ([`Split::Ranked`], a real-time frame's budget), the crops are taken in their
///   order into two groups of fixed room instead — each crop into the first group that still has
///   room for it, else left out — and the first group's canvases come first (the first call is
///   the one sure to run); `budget_px` is then the two groups' room together.
#[allow(clippy::too_many_arguments)]
pub fn pack_to_content(
    sizes: &[(i32, i32)],
    max_w: i32,
    max_h: i32,
    stride: i32,
    gap: i32,
    budget_px: i64,
    parts: usize,
    min_part_px: i64,
    trim: bool,
    split: Split,
) -> Packing {
    let st = stride.max(1);
    let up = |v: i32| (v.max(1) + st - 1) / st * st;
    let area = |&(w, h): &(i32, i32)| i64::from(w) * i64::from(h);
    let mut kept = Vec::new();
    let mut used = 0i64;
    for (i, s) in sizes.iter().enumerate() {
        if used + area(s) <= budget_px {
            used += area(s);
            kept.push(i);
        }
    }
    let groups: Vec<(i64, Vec<usize>)> = match split {
        Split::Balanced => {
            // Groups of about equal pixels (longest-processing-time first).
            let parts = parts.max(1).min(kept.len().max(1)).min((used / min_part_px.max(1)).max(1) as usize);
            let mut order = kept.clone();
            order.sort_by_key(|&i| std::cmp::Reverse(area(&sizes[i])));
            let mut groups: Vec<(i64, Vec<usize>)> = vec![(0, Vec::new()); parts];
            for i in order {
                if let Some(g) = groups.iter_mut().min_by_key(|g| g.0) {
                    g.0 += area(&sizes[i]);
                    g.1.push(i);
                }
            }
            groups
        }
        Split::Ranked { first_px } => {
            let room = [first_px.max(0), (budget_px - first_px).max(0)];
            let mut groups: Vec<(i64, Vec<usize>)> = vec![(0, Vec::new()), (0, Vec::new())];
            for (i, s) in sizes.iter().enumerate() {
                let a = area(s);
                if let Some(g) = (0..2).find(|&g| groups[g].0 + a <= room[g]) {
                    groups[g].0 += a;
                    groups[g].1.push(i);
                }
            }
            groups
        }
    };
    let mut canvases: Vec<(i32, i32)> = Vec::new();
    let mut placed: Vec<Option<Placement>> = vec![None; sizes.len()];
    let mut group_px = Vec::new();
    for (_, group) in groups.iter() {
        let before = canvases.len();
        if group.is_empty() {
            group_px.push(0);
            continue;
        }
        let gs: Vec<(i32, i32)> = group.iter().map(|&i| sizes[i]).collect();
        let widest = gs.iter().map(|s| s.0).filter(|&w| w <= max_w).max().unwrap_or(max_w);
        let mut best: Option<Candidate> = None;
        let mut cw = if trim { up(widest).min(max_w.max(st)) } else { max_w };
        loop {
            let (cs, ps) = pack_mosaic(&gs, cw, max_h, gap);
            // Each canvas trimmed to what it holds, rounded up to the stride.
            let trimmed: Vec<(i32, i32)> = (0..cs.len())
                .map(|c| {
                    if !trim && cs[c] == (max_w, max_h) {
                        return cs[c];
                    }
                    let on = ps.iter().filter(|p| p.canvas == c);
                    let (w, h) = on.fold((1, 1), |(w, h), p| (w.max(p.x + p.width), h.max(p.y + p.height)));
                    (up(w), up(h))
                })
                .collect();
            let px: i64 = trimmed.iter().map(area).sum();
            if best.as_ref().is_none_or(|b| px < b.0) {
                best = Some((px, trimmed, ps));
            }
            if cw >= max_w {
                break;
            }
            cw = (cw + st).min(max_w);
        }
        if let Some((_, trimmed, ps)) = best {
            let base = canvases.len();
            canvases.extend(trimmed);
            for (&i, p) in group.iter().zip(ps) {
                placed[i] = Some(Placement {
                    canvas: base + p.canvas,
                    ..p
                });
            }
        }
        group_px.push(canvases[before..].iter().map(area).sum());
    }
    // Largest canvas first: the first call is the longest (ranked: the first group's first).
    let mut by_size: Vec<usize> = (0..canvases.len()).collect();
    if split == Split::Balanced {
        by_size.sort_by_key(|&c| std::cmp::Reverse(area(&canvases[c])));
    }
    let mut renumber = vec![0; canvases.len()];
    for (new, &old) in by_size.iter().enumerate() {
        renumber[old] = new;
    }
    let canvases = by_size.iter().map(|&c| canvases[c]).collect();
    for p in placed.iter_mut().flatten() {
        p.canvas = renumber[p.canvas];
    }
    Packing {
        canvases,
        placed,
        group_px,
    }
}

/// How [`pack_to_content`] groups the kept crops into calls.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split {
    /// Groups of about equal pixels, so that the calls that run at once take about as long.
    Balanced,
    /// In the crops' order: the first group up to `first_px` pixels (at least one crop), the
    /// second the rest.
    Ranked { first_px: i64 },
}

/// A far-branch box in frame pixels and what the fusion needs to know about where it came from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CropBox {
    pub scored: Scored,
    /// The crop's magnification.
    pub magnification: u32,
    /// The box touches an edge of its crop that is not an edge of the frame: the object may go on
    /// beyond it.
    pub cut: bool,
}

/// Maps a box found at (`x`, `y`) of a magnified crop — a canvas region at `offset` holding `tile`
/// magnified by its scale — back to the frame (`frame_w`×`frame_h`). The box is clipped to the
/// crop; a box mostly outside it (straddling a gap between crops) is dropped.
pub fn crop_box_to_frame(b: &Scored, offset: (i32, i32), tile: &Tile, frame_w: i32, frame_h: i32) -> Option<CropBox> {
    let m = tile.scale.max(1);
    let (ox, oy) = (offset.0 as f32, offset.1 as f32);
    let (cw, ch) = ((tile.width * m as i32) as f32, (tile.height * m as i32) as f32);
    let region = BBox::new(ox, oy, ox + cw, oy + ch);
    let clipped = BBox::new(
        b.bbox.x1.max(region.x1),
        b.bbox.y1.max(region.y1),
        b.bbox.x2.min(region.x2),
        b.bbox.y2.min(region.y2),
    );
    if clipped.width() < 1.0 || clipped.height() < 1.0 || clipped.area() < 0.5 * b.bbox.area() {
        return None;
    }
    let t = Transform {
        scale_x: m as f32,
        scale_y: m as f32,
        pad_x: ox,
        pad_y: oy,
        offset_x: tile.x as f32,
        offset_y: tile.y as f32,
    };
    // Within one frame pixel of a crop edge that the frame goes on beyond.
    let tol = m as f32;
    let cut = (clipped.x1 - region.x1 <= tol && tile.x > 0)
        || (clipped.y1 - region.y1 <= tol && tile.y > 0)
        || (region.x2 - clipped.x2 <= tol && tile.x + tile.width < frame_w)
        || (region.y2 - clipped.y2 <= tol && tile.y + tile.height < frame_h);
    Some(CropBox {
        scored: Scored {
            bbox: t.to_source(&clipped),
            ..*b
        },
        magnification: m,
        cut,
    })
}

/// Maps the boxes found on one canvas back to the frame: each belongs to the crop holding its
/// centre. `on_canvas` pairs each crop placed on this canvas with its tile.
pub fn canvas_boxes_to_frame(boxes: &[Scored], on_canvas: &[(Placement, &Tile)], frame_w: i32, frame_h: i32) -> Vec<CropBox> {
    boxes
        .iter()
        .filter_map(|b| {
            let (cx, cy) = ((b.bbox.x1 + b.bbox.x2) / 2.0, (b.bbox.y1 + b.bbox.y2) / 2.0);
            let (p, tile) = on_canvas
                .iter()
                .find(|(p, _)| cx >= p.x as f32 && cx < (p.x + p.width) as f32 && cy >= p.y as f32 && cy < (p.y + p.height) as f32)?;
            crop_box_to_frame(b, (p.x, p.y), tile, frame_w, frame_h)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tile(x: i32, y: i32, w: i32, h: i32, m: u32) -> Tile {
        Tile {
            x,
            y,
            width: w,
            height: h,
            scale: m,
            depth_m: None,
        }
    }

    fn scored(x1: f32, y1: f32, x2: f32, y2: f32) -> Scored {
        Scored {
            bbox: BBox::new(x1, y1, x2, y2),
            score: 0.5,
            class_id: 2,
        }
    }

    #[test]
    fn packing_keeps_priority_order_within_the_budget_and_sizes_canvases_to_content() {
        let pack = |sizes: &[(i32, i32)], budget: i64, parts: usize| {
            pack_to_content(sizes, 1248, 384, 32, 16, budget, parts, 1, true, Split::Balanced)
        };
        // Three 300x300 crops with room for two: the third is left out; a smaller later one
        // still takes the room left.
        let p = pack(&[(300, 300), (300, 300), (300, 300)], 200_000, 1);
        assert!(p.placed[0].is_some() && p.placed[1].is_some() && p.placed[2].is_none());
        let p = pack(&[(300, 300), (300, 300), (300, 300), (150, 100)], 200_000, 1);
        assert!(p.placed[2].is_none() && p.placed[3].is_some());
        // One small crop: a canvas of its size rounded up to the stride, not the frame's.
        let p = pack(&[(100, 60)], i64::MAX, 2);
        assert_eq!(p.canvases, vec![(128, 64)]);
        // Two parts of about equal pixels; every canvas a multiple of the stride, no larger than
        // the bound, placements inside their canvas and apart.
        let sizes = [(200, 100), (240, 120), (100, 80), (256, 256), (60, 60), (600, 200), (500, 180)];
        let p = pack(&sizes, i64::MAX, 2);
        assert!(p.canvases.len() >= 2, "{p:?}");
        let px: Vec<i64> = p.canvases.iter().map(|&(w, h)| i64::from(w) * i64::from(h)).collect();
        assert!(px.windows(2).all(|w| w[0] >= w[1]), "largest first: {px:?}");
        let content: i64 = sizes.iter().map(|&(w, h)| i64::from(w) * i64::from(h)).sum();
        assert!(p.pixels() < content * 3 / 2, "{} px for {content} px of crops", p.pixels());
        let placed: Vec<Placement> = p.placed.iter().flatten().copied().collect();
        assert_eq!(placed.len(), sizes.len());
        for (i, a) in placed.iter().enumerate() {
            let (cw, ch) = p.canvases[a.canvas];
            assert!(cw % 32 == 0 && ch % 32 == 0 && cw <= 1248 && ch <= 384, "{cw}x{ch}");
            assert!(a.x >= 0 && a.y >= 0 && a.x + a.width <= cw && a.y + a.height <= ch, "{a:?}");
            for b in placed.iter().skip(i + 1) {
                let apart =
                    a.canvas != b.canvas || a.x + a.width <= b.x || b.x + b.width <= a.x || a.y + a.height <= b.y || b.y + b.height <= a.y;
                assert!(apart, "{a:?} {b:?}");
            }
        }
        // Without trimming (a detector of fixed input), canvases are the bound.
        let p = pack_to_content(&[(100, 60)], 512, 512, 32, 16, i64::MAX, 2, 1, false, Split::Balanced);
        assert_eq!(p.canvases, vec![(512, 512)]);
    }

    #[test]
    fn canvas_boxes_map_back_exactly() {
        // A 100x60 crop at (400, 150) magnified x2 sits at (216, 32) of a canvas; a 50x40 crop
        // at (10, 200) x4 at (0, 300).
        let a = tile(400, 150, 100, 60, 2);
        let b = tile(10, 200, 50, 40, 4);
        let pa = Placement {
            canvas: 0,
            x: 216,
            y: 32,
            width: 200,
            height: 120,
        };
        let pb = Placement {
            canvas: 0,
            x: 0,
            y: 300,
            width: 200,
            height: 160,
        };
        let found = [scored(236.0, 52.0, 276.0, 92.0), scored(40.0, 340.0, 120.0, 400.0)];
        let out = canvas_boxes_to_frame(&found, &[(pa, &a), (pb, &b)], 1242, 375);
        assert_eq!(out.len(), 2);
        // (236 - 216)/2 + 400 = 410 ... (92 - 32)/2 + 150 = 180.
        assert_eq!(out[0].scored.bbox, BBox::new(410.0, 160.0, 430.0, 180.0));
        assert_eq!(out[0].magnification, 2);
        assert!(!out[0].cut);
        assert_eq!(out[1].scored.bbox, BBox::new(20.0, 210.0, 40.0, 225.0));
        assert_eq!(out[1].magnification, 4);
    }

    #[test]
    fn boxes_at_inner_crop_edges_are_cut_frame_edges_are_not() {
        // A crop at the frame's left edge: a box touching its left edge is whole (the frame ends
        // there), one touching its right edge is cut; a box straddling into the gap is dropped.
        let t = tile(0, 100, 100, 50, 2);
        let left = crop_box_to_frame(&scored(0.0, 10.0, 40.0, 60.0), (0, 0), &t, 1242, 375).unwrap();
        assert!(!left.cut, "{left:?}");
        let right = crop_box_to_frame(&scored(150.0, 10.0, 205.0, 60.0), (0, 0), &t, 1242, 375).unwrap();
        assert!(right.cut, "{right:?}");
        assert_eq!(right.scored.bbox.x2, 100.0);
        assert!(crop_box_to_frame(&scored(190.0, 10.0, 260.0, 60.0), (0, 0), &t, 1242, 375).is_none());
    }
}
