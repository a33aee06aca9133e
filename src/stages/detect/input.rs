//! How an image becomes a detector's input tensor: the size it is fed at (fixed, letterboxed,
//! stretched or native), the padding, and the value transform (scale, channel order, mean/std).

use opencv::core::{Mat, MatTraitConst, Rect, Scalar, Size, CV_8UC3};
use opencv::imgproc;
use opencv::prelude::*;

use crate::frame::Transform;

/// How the image is brought to the model's input size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resize {
    /// Keep the aspect ratio, scale to fit `width`×`height`, pad the rest.
    Letterbox,
    /// Scale each axis to `width`×`height`.
    Stretch,
    /// Scale 1: the image as it is, padded right and bottom to multiples of the stride.
    Native,
    /// The input follows the image: scaled down (aspect kept) when it is larger than
    /// `width`×`height`, never magnified, then padded right and bottom to multiples of the
    /// stride. A small frame goes in natively; a large one as the `width`×`height` letterbox
    /// without its empty rows.
    Fit,
}

impl Resize {
    pub fn parse(s: &str) -> Option<Resize> {
        match s {
            "letterbox" => Some(Resize::Letterbox),
            "stretch" => Some(Resize::Stretch),
            "native" => Some(Resize::Native),
            "fit" => Some(Resize::Fit),
            _ => None,
        }
    }
}

/// Where an image of a given size goes in the model input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Feed {
    /// The input tensor's width and height.
    pub width: i32,
    pub height: i32,
    /// Model-input pixels → image pixels.
    pub transform: Transform,
    /// Where the (resized) image sits in the input.
    pub content: Rect,
}

/// How a source image becomes the model input.
#[derive(Debug, Clone, PartialEq)]
pub struct Preprocess {
    pub resize: Resize,
    /// Input size for `Letterbox`/`Stretch`; for `Native`, the canvas size of
    /// [`super::Detector::detect_mosaic`] (0 = as large as the largest image).
    pub width: i32,
    pub height: i32,
    /// Input sizes are multiples of this (the model's largest downsampling).
    pub stride: i32,
    /// Letterbox: centre the image (else top-left).
    pub center: bool,
    /// Padding value, 0..255, before the value transform.
    pub pad_value: f64,
    /// Channel values are `(pixel · value_scale − mean[c]) / std[c]`, channels in the fed order.
    pub value_scale: f32,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    /// Channels fed as B, G, R (else R, G, B).
    pub bgr: bool,
    pub nchw: bool,
}

impl Preprocess {
    /// Where an image of `w`×`h` goes: input size, content rectangle and transform back.
    pub fn feed(&self, w: i32, h: i32) -> Feed {
        let (w, h) = (w.max(1), h.max(1));
        let (fw, fh) = (w as f32, h as f32);
        match self.resize {
            Resize::Native => {
                let s = self.stride.max(1);
                Feed {
                    width: (w + s - 1) / s * s,
                    height: (h + s - 1) / s * s,
                    transform: Transform::IDENTITY,
                    content: Rect::new(0, 0, w, h),
                }
            }
            Resize::Fit => {
                let st = self.stride.max(1);
                let r = (self.width as f32 / fw).min(self.height as f32 / fh).min(1.0);
                let nw = ((fw * r).round() as i32).max(1);
                let nh = ((fh * r).round() as i32).max(1);
                Feed {
                    width: (nw + st - 1) / st * st,
                    height: (nh + st - 1) / st * st,
                    transform: Transform {
                        scale_x: r,
                        scale_y: r,
                        ..Transform::IDENTITY
                    },
                    content: Rect::new(0, 0, nw, nh),
                }
            }
            Resize::Stretch => Feed {
                width: self.width,
                height: self.height,
                transform: Transform {
                    scale_x: self.width as f32 / fw,
                    scale_y: self.height as f32 / fh,
                    ..Transform::IDENTITY
                },
                content: Rect::new(0, 0, self.width, self.height),
            },
            Resize::Letterbox => {
                let (iw, ih) = (self.width as f32, self.height as f32);
                let r = (iw / fw).min(ih / fh);
                let nw = ((fw * r).round() as i32).clamp(1, self.width);
                let nh = ((fh * r).round() as i32).clamp(1, self.height);
                let (px, py) = if self.center {
                    // Ultralytics: round(dw/2 − 0.1) on the left/top.
                    let dw = (self.width - nw) as f32 / 2.0;
                    let dh = (self.height - nh) as f32 / 2.0;
                    ((dw - 0.1).round().max(0.0) as i32, (dh - 0.1).round().max(0.0) as i32)
                } else {
                    (0, 0)
                };
                Feed {
                    width: self.width,
                    height: self.height,
                    transform: Transform {
                        scale_x: r,
                        scale_y: r,
                        pad_x: px as f32,
                        pad_y: py as f32,
                        offset_x: 0.0,
                        offset_y: 0.0,
                    },
                    content: Rect::new(px, py, nw, nh),
                }
            }
        }
    }

    /// The model-input image (resized and padded) and the transform from its pixels back to `img`.
    pub fn apply(&self, img: &Mat) -> Result<(Mat, Transform), opencv::Error> {
        let f = self.feed(img.cols(), img.rows());
        let c = f.content;
        let mut resized = Mat::default();
        let content = if (c.width, c.height) == (img.cols(), img.rows()) {
            img
        } else {
            imgproc::resize(img, &mut resized, Size::new(c.width, c.height), 0.0, 0.0, imgproc::INTER_LINEAR)?;
            &resized
        };
        if c == Rect::new(0, 0, f.width, f.height) {
            return Ok((content.try_clone()?, f.transform));
        }
        let mut canvas = Mat::new_rows_cols_with_default(f.height, f.width, CV_8UC3, Scalar::all(self.pad_value))?;
        {
            let mut roi = Mat::roi_mut(&mut canvas, c)?;
            content.copy_to(&mut roi)?;
        }
        Ok((canvas, f.transform))
    }

    /// Writes the model-input image (BGR, 8-bit) as floats in the model's layout into `dst`.
    pub fn write_tensor(&self, img: &Mat, dst: &mut [f32]) -> opencv::Result<()> {
        let cont = if img.is_continuous() { img.clone() } else { img.try_clone()? };
        let src = cont.data_bytes()?;
        let plane = src.len() / 3;
        if dst.len() != src.len() {
            return Err(opencv::Error::new(
                opencv::core::StsBadSize,
                format!("tensor of {} values for an image of {} values", dst.len(), src.len()),
            ));
        }
        // Source index (B, G, R = 0, 1, 2) of each fed channel, and v = p·a + b per channel.
        let order = if self.bgr { [0, 1, 2] } else { [2, 1, 0] };
        let a: [f32; 3] = std::array::from_fn(|k| self.value_scale / self.std[k]);
        let b: [f32; 3] = std::array::from_fn(|k| -self.mean[k] / self.std[k]);
        if self.nchw {
            for (i, p) in src.chunks_exact(3).enumerate() {
                for k in 0..3 {
                    dst[k * plane + i] = f32::from(p[order[k]]) * a[k] + b[k];
                }
            }
        } else {
            for (i, p) in src.chunks_exact(3).enumerate() {
                for k in 0..3 {
                    dst[i * 3 + k] = f32::from(p[order[k]]) * a[k] + b[k];
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::BBox;

    fn pre(resize: Resize, width: i32, height: i32) -> Preprocess {
        Preprocess {
            resize,
            width,
            height,
            stride: 32,
            center: false,
            pad_value: 0.0,
            value_scale: 1.0,
            mean: [0.0; 3],
            std: [1.0; 3],
            bgr: false,
            nchw: true,
        }
    }

    #[test]
    fn letterbox_non_square_maps_back() {
        // A 1242x375 frame into 640x640, Ultralytics style: scale 640/1242, vertical padding centred.
        let p = Preprocess {
            center: true,
            pad_value: 114.0,
            value_scale: 1.0 / 255.0,
            ..pre(Resize::Letterbox, 640, 640)
        };
        let img = Mat::new_rows_cols_with_default(375, 1242, CV_8UC3, Scalar::all(0.0)).unwrap();
        let (m, t) = p.apply(&img).unwrap();
        assert_eq!((m.cols(), m.rows()), (640, 640));
        let r = 640.0 / 1242.0;
        assert!((t.scale_x - r).abs() < 1e-6 && t.pad_x == 0.0);
        let nh = (375.0 * r).round();
        assert_eq!(t.pad_y, ((640.0 - nh) / 2.0 - 0.1f32).round());
        // The padding rows are 114, the content rows are the image (0).
        assert_eq!(
            *m.at_2d::<opencv::core::Vec3b>(0, 0).unwrap(),
            opencv::core::Vec3b::from([114, 114, 114])
        );
        assert_eq!(
            *m.at_2d::<opencv::core::Vec3b>(320, 320).unwrap(),
            opencv::core::Vec3b::from([0, 0, 0])
        );
        // The image's bottom-right corner maps back to (1242, 375).
        let b = t.to_source(&BBox::new(0.0, t.pad_y, 640.0, t.pad_y + nh));
        assert!(
            (b.x2 - 1242.0).abs() < 0.5 && (b.y2 - 375.0).abs() < 1.0 && b.y1.abs() < 1e-3,
            "{b:?}"
        );
    }

    #[test]
    fn native_pads_to_the_stride_and_wide_letterbox_fills_the_width() {
        let native = pre(Resize::Native, 0, 0);
        let f = native.feed(1242, 375);
        assert_eq!((f.width, f.height), (1248, 384));
        assert_eq!(f.transform, Transform::IDENTITY);
        let f = native.feed(1224, 370);
        assert_eq!((f.width, f.height), (1248, 384));
        assert_eq!((native.feed(64, 64).width, native.feed(64, 64).height), (64, 64));
        let img = Mat::new_rows_cols_with_default(375, 1242, CV_8UC3, Scalar::all(7.0)).unwrap();
        let (m, _) = Preprocess {
            pad_value: 1.0,
            ..native.clone()
        }
        .apply(&img)
        .unwrap();
        assert_eq!((m.cols(), m.rows()), (1248, 384));
        assert_eq!(m.at_2d::<opencv::core::Vec3b>(374, 1241).unwrap()[0], 7);
        assert_eq!(m.at_2d::<opencv::core::Vec3b>(375, 0).unwrap()[0], 1);
        assert_eq!(m.at_2d::<opencv::core::Vec3b>(0, 1242).unwrap()[0], 1);
        // 1242x375 into a wide 832x256 letterbox: the width binds (scale 832/1242 = 0.67).
        let wide = pre(Resize::Letterbox, 832, 256);
        let f = wide.feed(1242, 375);
        assert_eq!((f.content.width, f.content.height), (832, 251));
        let back = f.transform.to_source(&BBox::new(416.0, 100.0, 832.0, 251.0));
        assert!((back.x1 - 621.0).abs() < 0.01 && (back.x2 - 1242.0).abs() < 0.01, "{back:?}");
        assert!((back.y2 - 375.0).abs() < 0.5, "{back:?}");
        // Stretch: each axis on its own.
        let f = pre(Resize::Stretch, 512, 160).feed(1242, 375);
        let back = f.transform.to_source(&BBox::new(0.0, 0.0, 512.0, 160.0));
        assert!((back.x2 - 1242.0).abs() < 1e-3 && (back.y2 - 375.0).abs() < 1e-3);
    }

    #[test]
    fn tensor_values_follow_channel_order_mean_and_std() {
        let mut img = Mat::new_rows_cols_with_default(1, 2, CV_8UC3, Scalar::all(0.0)).unwrap();
        img.data_bytes_mut().unwrap().copy_from_slice(&[10, 20, 30, 40, 50, 60]); // B, G, R
        let nano = Preprocess {
            bgr: true,
            mean: [103.53, 116.28, 123.675],
            std: [57.375, 57.12, 58.395],
            ..pre(Resize::Native, 0, 0)
        };
        let mut t = vec![0f32; 6];
        nano.write_tensor(&img, &mut t).unwrap();
        let want = [
            (10.0 - 103.53) / 57.375,
            (40.0 - 103.53) / 57.375,
            (20.0 - 116.28) / 57.12,
            (50.0 - 116.28) / 57.12,
            (30.0 - 123.675) / 58.395,
            (60.0 - 123.675) / 58.395,
        ];
        for (g, w) in t.iter().zip(want) {
            assert!((g - w).abs() < 1e-5, "{t:?}");
        }
        // RGB 0..255 NHWC (CenterNet): exact.
        let cn = Preprocess {
            nchw: false,
            ..pre(Resize::Native, 0, 0)
        };
        cn.write_tensor(&img, &mut t).unwrap();
        assert_eq!(t, [30.0, 20.0, 10.0, 60.0, 50.0, 40.0]);
        assert!(cn.write_tensor(&img, &mut [0f32; 5]).is_err());
    }
}
