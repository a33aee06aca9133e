//! Boxes in pixels and what every stage does with them: overlap measures, scored boxes before
//! fusion, NMS, and the [`Transform`] from a derived image (letterbox, tile, SR) back to the left
//! image. Detectors produce [`Scored`] boxes; fusion merges them; neither needs the other.

use serde::{Deserialize, Serialize};

/// An axis-aligned box in pixels, `x1 < x2`, `y1 < y2`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BBox {
    pub x1: f32,
    pub y1: f32,
    pub x2: f32,
    pub y2: f32,
}

impl BBox {
    pub fn new(x1: f32, y1: f32, x2: f32, y2: f32) -> Self {
        Self { x1, y1, x2, y2 }
    }
    pub fn width(&self) -> f32 {
        (self.x2 - self.x1).max(0.0)
    }
    pub fn height(&self) -> f32 {
        (self.y2 - self.y1).max(0.0)
    }
    pub fn area(&self) -> f32 {
        self.width() * self.height()
    }
    pub fn intersection(&self, o: &BBox) -> f32 {
        let w = (self.x2.min(o.x2) - self.x1.max(o.x1)).max(0.0);
        let h = (self.y2.min(o.y2) - self.y1.max(o.y1)).max(0.0);
        w * h
    }
    /// Intersection over union.
    pub fn iou(&self, o: &BBox) -> f32 {
        let inter = self.intersection(o);
        let union = self.area() + o.area() - inter;
        if union <= 0.0 {
            0.0
        } else {
            inter / union
        }
    }
    /// Intersection over the smaller box (SAHI's IOS).
    pub fn ios(&self, o: &BBox) -> f32 {
        let smaller = self.area().min(o.area());
        if smaller <= 0.0 {
            0.0
        } else {
            self.intersection(o) / smaller
        }
    }
    /// The smallest box holding both.
    pub fn union_box(&self, o: &BBox) -> BBox {
        BBox::new(self.x1.min(o.x1), self.y1.min(o.y1), self.x2.max(o.x2), self.y2.max(o.y2))
    }
    /// Clamped to `0..w`, `0..h`.
    pub fn clamp(&self, w: f32, h: f32) -> BBox {
        BBox::new(
            self.x1.clamp(0.0, w),
            self.y1.clamp(0.0, h),
            self.x2.clamp(0.0, w),
            self.y2.clamp(0.0, h),
        )
    }
    pub fn to_array(self) -> [f32; 4] {
        [self.x1, self.y1, self.x2, self.y2]
    }
}

/// An affine map `src = dst · 1/scale − pad + offset` per axis: how a point in some derived image
/// (a letterboxed model input, an SR tile) maps back to the left image.
///
/// The pre-process that made the derived image returns this; the post-process applies it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Transform {
    /// Derived pixels per source pixel, x.
    pub scale_x: f32,
    /// Derived pixels per source pixel, y.
    pub scale_y: f32,
    /// Padding added in the derived image before the content starts (x, y), derived pixels.
    pub pad_x: f32,
    pub pad_y: f32,
    /// Where the source region starts in the left image (x, y), source pixels.
    pub offset_x: f32,
    pub offset_y: f32,
}

impl Transform {
    pub const IDENTITY: Transform = Transform {
        scale_x: 1.0,
        scale_y: 1.0,
        pad_x: 0.0,
        pad_y: 0.0,
        offset_x: 0.0,
        offset_y: 0.0,
    };

    /// Maps a box in the derived image back to the source.
    pub fn to_source(&self, b: &BBox) -> BBox {
        BBox::new(
            (b.x1 - self.pad_x) / self.scale_x + self.offset_x,
            (b.y1 - self.pad_y) / self.scale_y + self.offset_y,
            (b.x2 - self.pad_x) / self.scale_x + self.offset_x,
            (b.y2 - self.pad_y) / self.scale_y + self.offset_y,
        )
    }

    /// `self` applied after `inner`: a box in `self`'s derived image, mapped through `self` into
    /// `inner`'s derived image, then through `inner` to the source.
    pub fn then(&self, inner: &Transform) -> Transform {
        // x_src = ((x - pad_o)/s_o + off_o - pad_i)/s_i + off_i
        Transform {
            scale_x: self.scale_x * inner.scale_x,
            scale_y: self.scale_y * inner.scale_y,
            pad_x: self.pad_x + (inner.pad_x - self.offset_x) * self.scale_x,
            pad_y: self.pad_y + (inner.pad_y - self.offset_y) * self.scale_y,
            offset_x: inner.offset_x,
            offset_y: inner.offset_y,
        }
    }
}

/// A detection before fusion: a box in source-image pixels, a score and a class.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scored {
    pub bbox: BBox,
    pub score: f32,
    pub class_id: u32,
}

/// Greedy class-aware (or agnostic) NMS over scored boxes.
pub fn nms(mut boxes: Vec<Scored>, iou: f32, class_aware: bool) -> Vec<Scored> {
    boxes.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut keep: Vec<Scored> = Vec::with_capacity(boxes.len());
    for b in boxes {
        if keep
            .iter()
            .all(|k| (class_aware && k.class_id != b.class_id) || k.bbox.iou(&b.bbox) <= iou)
        {
            keep.push(b);
        }
    }
    keep
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iou_and_ios() {
        let a = BBox::new(0.0, 0.0, 10.0, 10.0);
        let b = BBox::new(5.0, 0.0, 15.0, 10.0);
        assert!((a.iou(&b) - 50.0 / 150.0).abs() < 1e-6);
        let c = BBox::new(2.0, 2.0, 4.0, 4.0);
        assert!((a.ios(&c) - 1.0).abs() < 1e-6);
        assert_eq!(a.iou(&BBox::new(20.0, 20.0, 30.0, 30.0)), 0.0);
    }

    #[test]
    fn transform_chain_round_trips() {
        // A tile at (100, 50) upscaled x4, then letterboxed into a model input at 0.5 with 10 px pad.
        let tile = Transform {
            scale_x: 4.0,
            scale_y: 4.0,
            pad_x: 0.0,
            pad_y: 0.0,
            offset_x: 100.0,
            offset_y: 50.0,
        };
        let letterbox = Transform {
            scale_x: 0.5,
            scale_y: 0.5,
            pad_x: 0.0,
            pad_y: 10.0,
            offset_x: 0.0,
            offset_y: 0.0,
        };
        let chained = letterbox.then(&tile);
        // A point at (20, 30) in the model input: in the SR tile (40, 40), in the source (110, 60).
        let b = chained.to_source(&BBox::new(20.0, 30.0, 20.0, 30.0));
        assert!((b.x1 - 110.0).abs() < 1e-4, "{b:?}");
        assert!((b.y1 - 60.0).abs() < 1e-4, "{b:?}");
    }
}
