//! Operations on regions of a frame that several stages share: crops, the far-field mask, the
//! road-user band (where a road user beyond some distance can appear, from calibration and the
//! camera's height), and the median used for robust depth statistics.

use opencv::core::{Mat, MatTraitConst, Rect, CV_8U};
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use crate::frame::{Calibration, DepthMap};

/// Crops `rect` out of `img` as an owned, continuous matrix.
pub fn crop(img: &Mat, rect: Rect) -> opencv::Result<Mat> {
    let roi = Mat::roi(img, rect)?;
    let mut out = Mat::default();
    roi.copy_to(&mut out)?;
    Ok(out)
}

/// The far-field mask (`CV_8U`, 255 where `D > far_m`).
pub fn far_mask(depth: &DepthMap, far_m: f32) -> Result<Mat, opencv::Error> {
    let mut mask = Mat::zeros(depth.height(), depth.width(), CV_8U)?.to_mat()?;
    let src = depth.metres.data_typed::<f32>()?;
    let dst = mask.data_typed_mut::<u8>()?;
    for (o, &d) in dst.iter_mut().zip(src) {
        *o = if d > far_m { 255 } else { 0 };
    }
    Ok(mask)
}

/// Median of the values (sorted in place); `None` when empty.
pub fn median(v: &mut [f32]) -> Option<f32> {
    if v.is_empty() {
        return None;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f32::total_cmp);
    Some(*m)
}

/// Where road users stand relative to the camera: the geometry of the road-user band.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RoadBand {
    /// Camera height above the road, metres.
    pub camera_height_m: f32,
    /// Tallest road user considered, metres.
    pub max_object_height_m: f32,
    /// Angle added above and below the band (pitch, slopes), degrees: `fy·tan(margin)` rows, so
    /// that the band covers the same view at every camera resolution.
    pub margin_deg: f32,
}

impl RoadBand {
    /// The margin in rows of a camera of focal length `fy` px.
    pub fn margin_px(&self, fy: f32) -> f32 {
        fy * self.margin_deg.to_radians().tan()
    }

    /// Rows `[top, bottom)` where a road user farther than `far_m` can appear: between the top of
    /// the tallest object and the road contact point at `far_m`, plus a margin.
    pub fn rows(&self, calib: &Calibration, far_m: f32, height: i32) -> (i32, i32) {
        let (fy, cy) = (calib.fy as f32, calib.cy as f32);
        let above = fy * (self.max_object_height_m - self.camera_height_m).max(0.0) / far_m;
        let below = fy * self.camera_height_m / far_m;
        let margin = self.margin_px(fy);
        let top = (cy - above - margin) as i32;
        let bottom = (cy + below + margin) as i32;
        (top.clamp(0, height), bottom.clamp(0, height))
    }
}
