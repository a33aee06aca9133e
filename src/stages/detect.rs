//! Stage 4 — object detection with ONNX detectors, at any input size the model allows.
//!
//! Output layouts ([`OutputLayout`], `layout` in the config; `auto` tells them apart by the
//! outputs' shapes):
//!
//! * `yolo`: the raw Ultralytics YOLOv8/YOLO11 head `[1, 4+nc, N]`, letterboxed input (pad 114,
//!   centred, RGB/255, NCHW); class names, input size and stride from the ONNX metadata
//!   (`names`, `imgsz`, `stride`); confidence filter, then NMS.
//! * `end2end`: `[1, N, 6]` = x1, y1, x2, y2, score, class in input pixels — the full CenterNet
//!   model (built-in top-100, fixed to 512×512), Ultralytics end-to-end / `nms=True` exports.
//! * `centernet`: CenterNet's two heads (`centernet-heads.onnx`, any H, W multiple of 32):
//!   3×3 heatmap peaks, threshold, top-`max_detections`, boxes from the size head.
//! * `nanodet`: NanoDet's GFL head (`nanodet.onnx`, any H, W multiple of 32): per level, scores
//!   and 4 × bins box distributions; softmax expectation from the cell centres.
//!
//! Input size (`resize`, `input_width`, `input_height`):
//!
//! * `letterbox` (default) into `input_width`×`input_height` (0 = the model's declared size),
//!   `stretch` to it, or `native`: the image at scale 1, padded right/bottom to multiples of
//!   [`Detector::stride`]. Models with a symbolic input size take any size that is a multiple of
//!   the stride (wide ones too, such as 832×256 for a 1242×375 frame); a model with a fixed size
//!   takes only that size, and a size it cannot take is refused by name at load.
//! * The value transform (`custom` pre-process): `(pixel · value_scale − mean[c]) / std[c]`, in
//!   `channel_order` (`rgb` or `bgr`), NCHW or NHWC.
//!
//! # API for callers that build their own canvases
//!
//! * [`Detector::detect`] returns boxes in the pixels of the image it was given, whatever the
//!   resize mode: the pre-process returns the [`Transform`](crate::frame::Transform) it applied and the post-process maps
//!   boxes back with it (then clips them to the image).
//! * [`Detector::stride`] is the multiple every input side must be; [`Detector::feed`] (and
//!   [`Detector::input_size_for`]) say at which size, and through which transform, an image of a
//!   given size would go in. With `resize = "native"` a canvas whose sides are multiples of the
//!   stride goes in exactly as it is (no resampling, no padding).
//! * [`Detector::reliable_height_px`] / [`Detector::max_height_px`]: the object heights (in
//!   model-input pixels) between which this detector finds objects reliably (config; measured
//!   per model in docs/DETECTORS.md).
//! * [`Detector::detect_many`] runs several images (batched where the model's batch axis is
//!   symbolic and the input sizes agree); [`Detector::detect_mosaic`] packs small images into
//!   shared canvases.

mod decode;
mod input;

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::Instant;

use opencv::core::{Mat, MatTraitConst, Rect, Scalar, CV_8UC3};
use ort::session::Session;
use ort::value::TensorRef;
use serde::{Deserialize, Serialize};

use crate::frame::boxes::nms;
use crate::frame::{BBox, Scored, Transform};
use crate::inference::{self, InferenceError, RuntimeConfig};

pub use decode::{find_layout, Filter, GflLevel, OutputInfo, OutputLayout, View};
pub use input::{Feed, Preprocess, Resize};

/// The 80 COCO class names in the order COCO-trained detectors use.
pub const COCO_CLASSES: [&str; 80] = [
    "person",
    "bicycle",
    "car",
    "motorcycle",
    "airplane",
    "bus",
    "train",
    "truck",
    "boat",
    "traffic light",
    "fire hydrant",
    "stop sign",
    "parking meter",
    "bench",
    "bird",
    "cat",
    "dog",
    "horse",
    "sheep",
    "cow",
    "elephant",
    "bear",
    "zebra",
    "giraffe",
    "backpack",
    "umbrella",
    "handbag",
    "tie",
    "suitcase",
    "frisbee",
    "skis",
    "snowboard",
    "sports ball",
    "kite",
    "baseball bat",
    "baseball glove",
    "skateboard",
    "surfboard",
    "tennis racket",
    "bottle",
    "wine glass",
    "cup",
    "fork",
    "knife",
    "spoon",
    "bowl",
    "banana",
    "apple",
    "sandwich",
    "orange",
    "broccoli",
    "carrot",
    "hot dog",
    "pizza",
    "donut",
    "cake",
    "chair",
    "couch",
    "potted plant",
    "bed",
    "dining table",
    "toilet",
    "tv",
    "laptop",
    "mouse",
    "remote",
    "keyboard",
    "cell phone",
    "microwave",
    "oven",
    "toaster",
    "sink",
    "refrigerator",
    "book",
    "clock",
    "vase",
    "scissors",
    "teddy bear",
    "hair drier",
    "toothbrush",
];

/// One detector's model and decoding settings.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectorConfig {
    /// ONNX model file (relative paths resolve under `models.dir`).
    pub model: String,
    /// Output layout: `auto` (from the output shapes), `yolo` (`[1,4+nc,N]`), `end2end`
    /// (`[1,N,6]`), `centernet` (heatmap + size heads) or `nanodet` (GFL levels).
    pub layout: String,
    /// Input pre-processing: `auto` (Ultralytics conventions for Ultralytics exports — ONNX
    /// metadata with `names`/`imgsz`, or the raw YOLO layout — else the `custom` fields below),
    /// `ultralytics` (pad 114, letterbox centred, RGB/255, NCHW) or `custom`.
    pub preprocess: String,
    /// `custom`: `nchw`, `nhwc` or `auto` (from the model's input shape).
    pub input_layout: String,
    /// Input width and height for `letterbox`/`stretch`; 0 = the model's declared size (or its
    /// metadata). With `native`: the canvas size of mosaics (0 = as large as the largest image).
    /// Where the model's input size is symbolic, multiples of its stride.
    pub input_width: i32,
    pub input_height: i32,
    /// `custom`: pixel values fed as `(value · value_scale − mean[c]) / std[c]`
    /// (value_scale 1.0 = 0..255, 1/255 = 0..1).
    pub value_scale: f32,
    /// `custom`: per-channel mean and standard deviation, in `channel_order`.
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    /// `custom`: `rgb` or `bgr`, the channel order the model expects.
    pub channel_order: String,
    /// `letterbox` (keep aspect, pad), `stretch`, or `native` (scale 1, padded right/bottom to
    /// the stride; needs a model with a symbolic input size).
    pub resize: String,
    /// `custom`: centre the letterboxed image (else top-left).
    pub letterbox_center: bool,
    /// `custom`: padding value (0..255).
    pub pad_value: f64,
    /// Minimum score kept.
    pub conf_threshold: f32,
    /// IoU above which a lower-scored box of the same class is suppressed.
    pub iou_threshold: f32,
    /// Class names kept (empty = all); each must be a class of the model.
    pub classes: Vec<String>,
    /// Class names to use instead of the model's own (empty = metadata, else COCO for 80 classes).
    pub class_names: Vec<String>,
    /// At most this many detections per image after NMS (CenterNet heads: also the top-K).
    pub max_detections: usize,
    /// ONNX Runtime intra-op threads for this detector; 0 = `runtime.intra_threads` (near) or
    /// `runtime.far_intra_threads` (far).
    pub intra_threads: usize,
    /// Object height, in model-input pixels, from which this detector finds objects reliably
    /// (recall ≥ 0.8 on real KITTI objects fed natively; docs/DETECTORS.md). Read by the
    /// pipeline to choose magnifications; the default is the measurement for the default model.
    pub reliable_height_px: f32,
    /// Object height, in model-input pixels, above which recall drops again (objects too large
    /// for the model); same measurement.
    pub max_height_px: f32,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        Self {
            model: "centernet.onnx".into(),
            layout: "auto".into(),
            preprocess: "auto".into(),
            input_layout: "auto".into(),
            input_width: 0,
            input_height: 0,
            value_scale: 1.0,
            mean: vec![0.0; 3],
            std: vec![1.0; 3],
            channel_order: "rgb".into(),
            resize: "letterbox".into(),
            letterbox_center: false,
            pad_value: 0.0,
            conf_threshold: 0.3,
            iou_threshold: 0.5,
            classes: ["person", "bicycle", "car", "motorcycle", "bus", "truck"]
                .iter()
                .map(|s| s.to_string())
                .collect(),
            class_names: Vec::new(),
            max_detections: 100,
            intra_threads: 0,
            reliable_height_px: DEFAULT_RELIABLE_HEIGHT_PX,
            max_height_px: DEFAULT_MAX_HEIGHT_PX,
        }
    }
}

impl DetectorConfig {
    /// The bundled NanoDet (`nanodet.onnx`) with the original repository's pre-processing (BGR,
    /// per-channel mean/std, NCHW) and its measured reliable heights; letterbox at the model's
    /// input size is not defined (its size is symbolic), so set `resize`/`input_width`/`input_height`.
    pub fn nanodet() -> Self {
        Self {
            model: "nanodet.onnx".into(),
            preprocess: "custom".into(),
            channel_order: "bgr".into(),
            mean: vec![103.53, 116.28, 123.675],
            std: vec![57.375, 57.12, 58.395],
            reliable_height_px: NANODET_RELIABLE_HEIGHT_PX,
            max_height_px: 0.0,
            ..Self::default()
        }
    }
}

/// NanoDet's reliable object height, model-input pixels: recall ≥ 0.8 in the bin and every taller
/// one from 24 px, fed the camera's own pixels (the "NanoDet, native" and "NanoDet, crops ×1" rows
/// of docs/DETECTORS.md, "What the curves give": the 17 shared frames at camera scales 1.0, 0.75,
/// 0.5 and 0.35 pooled); no largest height measured.
pub const NANODET_RELIABLE_HEIGHT_PX: f32 = 24.0;

/// The near branch's reliable height, input pixels, with `resize = "fit"`: its input is the frame
/// shrunk (×0.67 at KITTI's full resolution) or, for a camera no larger than 832×256, the frame
/// itself. The curves bound it: 12 px of input letterboxed into 832×256 (shrunk at full
/// resolution), 24 px native (docs/DETECTORS.md, "What the curves give"). 20 px lies between;
/// at 24 px the far field starts at 30 m instead of 36 m at full resolution, with 38 % more far
/// pixels and 16 more far false positives for one more far true detection on the shared frames
/// (docs/EVALUATION.md).
pub const NEAR_RELIABLE_HEIGHT_PX: f32 = 20.0;

/// CenterNet-MobileNetV3's measured reliable and largest object heights, fed natively: recall
/// ≥ 0.8 (but for one object) over 48–128 px on 41 real KITTI objects (`cargo run --release
/// --example detectors -- heights`; docs/DETECTORS.md). NanoDet: 32–128 px.
const DEFAULT_RELIABLE_HEIGHT_PX: f32 = 48.0;
const DEFAULT_MAX_HEIGHT_PX: f32 = 128.0;

/// The `[detect]` section: both branches' detectors.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetectConfig {
    /// The small detector, full frame (near/mid range).
    pub near: DetectorConfig,
    /// The large detector, on SR tiles (far range), and alone in `baseline`/`sahi`.
    pub far: DetectorConfig,
}

impl Default for DetectConfig {
    /// docs/DETECTORS.md's recommendation: NanoDet on the full frame, shrunk to fit 832×256 and
    /// never magnified (the most true detections below 100 m per time), NanoDet fed natively on
    /// the far crops (reliable from 24 px where CenterNet needs 32–48).
    fn default() -> Self {
        Self {
            near: DetectorConfig {
                resize: "fit".into(),
                input_width: 832,
                input_height: 256,
                reliable_height_px: NEAR_RELIABLE_HEIGHT_PX,
                ..DetectorConfig::nanodet()
            },
            far: DetectorConfig {
                resize: "native".into(),
                ..DetectorConfig::nanodet()
            },
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DetectError {
    #[error("{section}.{field}: {detail}")]
    Config {
        section: String,
        field: &'static str,
        detail: String,
    },
    #[error(transparent)]
    Inference(#[from] InferenceError),
    #[error("detect: opencv: {0}")]
    OpenCv(#[from] opencv::Error),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum InputLayout {
    Nchw,
    Nhwc,
}

/// Largest input side accepted.
const MAX_SIDE: i64 = 4096;
/// Images per batched call where the model's batch axis is symbolic.
const MAX_BATCH: usize = 8;

/// One detector call's time, milliseconds: pre-processing (resize, pad, tensor), the session's
/// run, post-processing (decode, boxes back to the image, NMS).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct CallTimes {
    pub pre_ms: f64,
    pub infer_ms: f64,
    pub post_ms: f64,
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1000.0
}

/// A loaded detector.
pub struct Detector {
    session: Mutex<Session>,
    /// Further sessions of the same model ([`Detector::with_workers`]), so that several threads
    /// can each run a call at once ([`Detector::detect_on`]).
    workers: Vec<Mutex<Session>>,
    /// The model file, for [`Detector::with_workers`].
    path: std::path::PathBuf,
    name: String,
    input: String,
    layout: OutputLayout,
    pre: Preprocess,
    batch: bool,
    names: Vec<String>,
    keep: Option<Vec<bool>>,
    conf: f32,
    /// Boxes between this and `conf` come out of [`Detector::detect_on`] too: candidates for the
    /// tracker's second association (`conf` = none).
    floor: f32,
    iou: f32,
    max_det: usize,
    reliable_height_px: f32,
    max_height_px: f32,
}

impl std::fmt::Debug for Detector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Detector")
            .field("model", &self.name)
            .field("layout", &self.layout)
            .field("pre", &self.pre)
            .finish()
    }
}

impl Detector {
    /// Loads and validates a detector; `section` names the config table in errors (`detect.far`).
    pub fn new(section: &str, cfg: &DetectorConfig, runtime: &RuntimeConfig, models_dir: &str) -> Result<Self, DetectError> {
        let err = |field: &'static str, detail: String| DetectError::Config {
            section: section.into(),
            field,
            detail,
        };
        if !(0.0..=1.0).contains(&cfg.conf_threshold) {
            return Err(err("conf_threshold", "must be within 0..=1".into()));
        }
        if !(0.0..=1.0).contains(&cfg.iou_threshold) {
            return Err(err("iou_threshold", "must be within 0..=1".into()));
        }
        let resize = Resize::parse(&cfg.resize).ok_or_else(|| {
            err(
                "resize",
                format!("unknown value {:?} (letterbox, stretch, native, fit)", cfg.resize),
            )
        })?;
        let bgr = match cfg.channel_order.as_str() {
            "rgb" => false,
            "bgr" => true,
            other => return Err(err("channel_order", format!("unknown value {other:?} (rgb, bgr)"))),
        };
        let triple = |field: &'static str, v: &[f32]| -> Result<[f32; 3], DetectError> {
            match v {
                [a, b, c] if v.iter().all(|x| x.is_finite()) => Ok([*a, *b, *c]),
                _ => Err(err(field, format!("{v:?}: expected three finite values, one per channel"))),
            }
        };
        let mean = triple("mean", &cfg.mean)?;
        let std = triple("std", &cfg.std)?;
        if std.iter().any(|s| *s <= 0.0) {
            return Err(err("std", format!("{std:?}: every value must be > 0")));
        }
        if !(cfg.value_scale.is_finite() && cfg.value_scale > 0.0) {
            return Err(err("value_scale", format!("{}: must be > 0", cfg.value_scale)));
        }
        for (field, v) in [("reliable_height_px", cfg.reliable_height_px), ("max_height_px", cfg.max_height_px)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(err(field, format!("{v}: must be ≥ 0")));
            }
        }
        if cfg.max_height_px > 0.0 && cfg.max_height_px < cfg.reliable_height_px {
            return Err(err(
                "max_height_px",
                format!("{} is below reliable_height_px {}", cfg.max_height_px, cfg.reliable_height_px),
            ));
        }
        for (field, v) in [("input_width", cfg.input_width), ("input_height", cfg.input_height)] {
            if v < 0 || i64::from(v) > MAX_SIDE {
                return Err(err(field, format!("{v}: must be within 0..={MAX_SIDE} (0 = from the model)")));
            }
        }

        let path = inference::model_path(models_dir, &cfg.model);
        let threads = if cfg.intra_threads > 0 {
            cfg.intra_threads
        } else {
            runtime.intra_threads
        };
        let session = inference::session(runtime, &path, threads)?;
        let load_err = |detail: String| InferenceError::ModelLoad {
            path: path.display().to_string(),
            detail,
        };
        let input = session.inputs.first().ok_or_else(|| load_err("model has no input".into()))?;
        let in_shape = input.input_type.tensor_shape().map(|s| s.to_vec()).unwrap_or_default();
        if in_shape.len() != 4 {
            return Err(load_err(format!("input {:?} has shape {in_shape:?}, expected 4 dimensions", input.name)).into());
        }
        let outputs: Vec<OutputInfo> = session
            .outputs
            .iter()
            .map(|o| {
                let s = o.output_type.tensor_shape().map(|s| s.to_vec()).unwrap_or_default();
                (o.name.clone(), s)
            })
            .collect();

        let (meta_names, meta_imgsz, meta_stride) = {
            let meta = session.metadata().ok();
            let get = |k: &str| meta.as_ref().and_then(|m| m.custom(k).ok().flatten());
            (
                get("names").map(|s| parse_names(&s)).unwrap_or_default(),
                get("imgsz").and_then(|s| parse_imgsz(&s)),
                get("stride")
                    .and_then(|s| s.trim().parse::<i32>().ok())
                    .filter(|s| (1..=512).contains(s)),
            )
        };
        let is_ultralytics = !meta_names.is_empty() || meta_imgsz.is_some();
        let class_hint = if !cfg.class_names.is_empty() {
            cfg.class_names.len()
        } else if !meta_names.is_empty() {
            meta_names.len()
        } else {
            COCO_CLASSES.len()
        };
        let layout = find_layout(&cfg.layout, &outputs, class_hint).map_err(|d| err("layout", d))?;

        let ultralytics = match cfg.preprocess.as_str() {
            "auto" => is_ultralytics || matches!(layout, OutputLayout::YoloRaw { .. }),
            "ultralytics" => true,
            "custom" => false,
            other => return Err(err("preprocess", format!("unknown value {other:?} (auto, ultralytics, custom)"))),
        };
        let input_layout = if ultralytics {
            InputLayout::Nchw
        } else {
            match cfg.input_layout.as_str() {
                "nchw" => InputLayout::Nchw,
                "nhwc" => InputLayout::Nhwc,
                "auto" if in_shape[1] == 3 => InputLayout::Nchw,
                "auto" if in_shape[3] == 3 => InputLayout::Nhwc,
                "auto" => return Err(err("input_layout", format!("cannot tell from input shape {in_shape:?}"))),
                other => return Err(err("input_layout", format!("unknown value {other:?} (auto, nchw, nhwc)"))),
            }
        };
        let (sh, sw) = match input_layout {
            InputLayout::Nchw => (in_shape[2], in_shape[3]),
            InputLayout::Nhwc => (in_shape[1], in_shape[2]),
        };
        // Input sides are multiples of the largest downsampling: the model's `stride` metadata,
        // else 32 (CenterNet-MobileNetV3, NanoDet and YOLOv8/11 all downsample 32×).
        let stride = meta_stride.unwrap_or(32);
        let model = cfg.model.as_str();
        let side = |field: &'static str, configured: i32, declared: i64, meta: Option<i64>| -> Result<i32, DetectError> {
            let v = i64::from(configured);
            if declared > 0 {
                if v > 0 && v != declared {
                    return Err(err(
                        field,
                        format!("{v}, but the input size of {model} is fixed at {sw}x{sh} (width x height)"),
                    ));
                }
                return Ok(declared as i32);
            }
            let v = if v > 0 { v } else { meta.unwrap_or(0) };
            if v <= 0 {
                return Err(err(
                    field,
                    format!(
                        "the input size of {model} is symbolic: set input_width and input_height (multiples of {stride}), \
                         or resize = \"native\""
                    ),
                ));
            }
            check_multiple(v, stride).map_err(|d| err(field, d))
        };
        let (width, height) = match resize {
            Resize::Native => {
                if sw > 0 || sh > 0 {
                    return Err(err(
                        "resize",
                        format!("\"native\" needs a model whose input size is symbolic; {model} is fixed at {sw}x{sh} (width x height)"),
                    ));
                }
                let w = if cfg.input_width > 0 {
                    check_multiple(i64::from(cfg.input_width), stride).map_err(|d| err("input_width", d))?
                } else {
                    0
                };
                let h = if cfg.input_height > 0 {
                    check_multiple(i64::from(cfg.input_height), stride).map_err(|d| err("input_height", d))?
                } else {
                    0
                };
                (w, h)
            }
            Resize::Fit => {
                if sw > 0 || sh > 0 {
                    return Err(err(
                        "resize",
                        format!("\"fit\" needs a model whose input size is symbolic; {model} is fixed at {sw}x{sh} (width x height)"),
                    ));
                }
                (
                    side("input_width", cfg.input_width, sw, None)?,
                    side("input_height", cfg.input_height, sh, None)?,
                )
            }
            Resize::Letterbox | Resize::Stretch => (
                side("input_width", cfg.input_width, sw, meta_imgsz.map(|(_, w)| w))?,
                side("input_height", cfg.input_height, sh, meta_imgsz.map(|(h, _)| h))?,
            ),
        };
        let pre = if ultralytics {
            Preprocess {
                resize,
                width,
                height,
                stride,
                center: true,
                pad_value: 114.0,
                value_scale: 1.0 / 255.0,
                mean: [0.0; 3],
                std: [1.0; 3],
                bgr: false,
                nchw: true,
            }
        } else {
            Preprocess {
                resize,
                width,
                height,
                stride,
                center: cfg.letterbox_center,
                pad_value: cfg.pad_value,
                value_scale: cfg.value_scale,
                mean,
                std,
                bgr,
                nchw: input_layout == InputLayout::Nchw,
            }
        };

        let n_classes = layout.num_classes();
        let names: Vec<String> = if !cfg.class_names.is_empty() {
            cfg.class_names.clone()
        } else if !meta_names.is_empty() {
            meta_names
        } else if n_classes.is_none_or(|n| n == 80) {
            COCO_CLASSES.iter().map(|s| s.to_string()).collect()
        } else {
            (0..n_classes.unwrap_or(0)).map(|i| format!("class_{i}")).collect()
        };
        if let Some(n) = n_classes {
            if names.len() < n {
                return Err(err("class_names", format!("{} names for a model of {n} classes", names.len())));
            }
        }
        let keep = if cfg.classes.is_empty() {
            None
        } else {
            let mut keep = vec![false; names.len()];
            for c in &cfg.classes {
                let i = names.iter().position(|n| n == c).ok_or_else(|| {
                    err(
                        "classes",
                        format!(
                            "unknown class {c:?}; the model has {}",
                            names.iter().take(12).cloned().collect::<Vec<_>>().join(", ")
                        ),
                    )
                })?;
                keep[i] = true;
            }
            Some(keep)
        };
        let batch = in_shape[0] == -1;
        let input_name = input.name.clone();
        let det = Self {
            session: Mutex::new(session),
            workers: Vec::new(),
            path: path.clone(),
            name: cfg.model.clone(),
            input: input_name,
            layout,
            pre,
            batch,
            names,
            keep,
            conf: cfg.conf_threshold,
            floor: cfg.conf_threshold,
            iou: cfg.iou_threshold,
            max_det: cfg.max_detections.max(1),
            reliable_height_px: cfg.reliable_height_px,
            max_height_px: cfg.max_height_px,
        };
        // Warm-up: the first run allocates and optimises; do it before serving.
        let probe = Mat::new_rows_cols_with_default(64, 64, CV_8UC3, Scalar::all(114.0))?;
        det.detect(&probe)?;
        Ok(det)
    }

    /// The detector with `n` more sessions of its model, `threads` intra-op threads each, for
    /// calls that run at once on different threads ([`Detector::detect_on`]); each is warmed up.
    pub fn with_workers(mut self, n: usize, threads: usize, runtime: &RuntimeConfig) -> Result<Self, DetectError> {
        for _ in 0..n {
            self.workers
                .push(Mutex::new(inference::session(runtime, &self.path, threads.max(1))?));
        }
        let probe = Mat::new_rows_cols_with_default(64, 64, CV_8UC3, Scalar::all(114.0))?;
        for w in 0..n {
            self.detect_on(Some(w), &probe)?;
        }
        Ok(self)
    }

    /// How many worker sessions [`Detector::with_workers`] added.
    pub fn workers(&self) -> usize {
        self.workers.len()
    }

    pub fn layout(&self) -> &OutputLayout {
        &self.layout
    }
    pub fn preprocess(&self) -> &Preprocess {
        &self.pre
    }
    pub fn class_names(&self) -> &[String] {
        &self.names
    }
    /// The class name of `id` (`class_<id>` when the model names none).
    pub fn class_name(&self, id: u32) -> String {
        self.names.get(id as usize).cloned().unwrap_or_else(|| format!("class_{id}"))
    }
    /// Every input side is a multiple of this.
    pub fn stride(&self) -> i32 {
        self.pre.stride
    }
    /// How an image of `width`×`height` goes in: input size, where the image sits, and the
    /// transform from input pixels back to the image.
    pub fn feed(&self, width: i32, height: i32) -> Feed {
        self.pre.feed(width, height)
    }
    /// The input size (width, height) an image of `width`×`height` is fed at.
    pub fn input_size_for(&self, width: i32, height: i32) -> (i32, i32) {
        let f = self.pre.feed(width, height);
        (f.width, f.height)
    }
    /// See [`DetectorConfig::reliable_height_px`].
    pub fn reliable_height_px(&self) -> f32 {
        self.reliable_height_px
    }
    /// See [`DetectorConfig::max_height_px`].
    pub fn max_height_px(&self) -> f32 {
        self.max_height_px
    }

    /// Detects objects in one BGR image; boxes in that image's pixels.
    pub fn detect(&self, img: &Mat) -> Result<Vec<Scored>, DetectError> {
        Ok(self.detect_many(std::slice::from_ref(img))?.pop().unwrap_or_default())
    }

    /// [`Detector::detect`] on worker session `worker` (`None` or a worker this detector does not
    /// have: its own session).
    /// With candidates ([`Detector::with_candidates`]) its boxes include those scored from the
    /// candidates' floor up to the threshold.
    pub fn detect_on(&self, worker: Option<usize>, img: &Mat) -> Result<Vec<Scored>, DetectError> {
        let session = worker.and_then(|w| self.workers.get(w)).unwrap_or(&self.session);
        let size = self.input_size_for(img.cols(), img.rows());
        Ok(self
            .run_batch_timed(session, std::slice::from_ref(img), size, self.floor)?
            .0
            .pop()
            .unwrap_or_default())
    }

    /// Detects objects in several images: consecutive images fed at the same size go in one
    /// batched call when the model's batch axis is symbolic.
    pub fn detect_many(&self, imgs: &[Mat]) -> Result<Vec<Vec<Scored>>, DetectError> {
        let mut out = Vec::with_capacity(imgs.len());
        let max_batch = if self.batch { MAX_BATCH } else { 1 };
        let mut i = 0;
        while i < imgs.len() {
            let size = self.input_size_for(imgs[i].cols(), imgs[i].rows());
            let mut j = i + 1;
            while j < imgs.len() && j - i < max_batch && self.input_size_for(imgs[j].cols(), imgs[j].rows()) == size {
                j += 1;
            }
            out.extend(self.run_batch(&imgs[i..j], size)?);
            i = j;
        }
        Ok(out)
    }

    /// One inference over images that all go in at `(w, h)`.
    fn run_batch(&self, part: &[Mat], size: (i32, i32)) -> Result<Vec<Vec<Scored>>, DetectError> {
        self.run_batch_on(&self.session, part, size)
    }

    /// [`Detector::run_batch`] on `session`.
    fn run_batch_on(&self, session: &Mutex<Session>, part: &[Mat], size: (i32, i32)) -> Result<Vec<Vec<Scored>>, DetectError> {
        Ok(self.run_batch_timed(session, part, size, self.conf)?.0)
    }

    /// Also return boxes scored from `floor` up to the detector's threshold from
    /// [`Detector::detect_on`] (the tracker's candidates; `floor` ≥ the threshold: none).
    pub fn with_candidates(mut self, floor: f32) -> Self {
        self.floor = if floor.is_finite() && floor > 0.0 {
            floor.min(self.conf)
        } else {
            self.conf
        };
        self
    }

    /// The score a box needs to be a detection (`conf_threshold`).
    pub fn conf_threshold(&self) -> f32 {
        self.conf
    }

    /// The model's input tensor for `part` fed at `(w, h)` (pre-processing: resize, pad, layout,
    /// normalisation) and each image's transform back from input pixels.
    fn tensor(&self, part: &[Mat], (w, h): (i32, i32)) -> Result<(Vec<f32>, Vec<Transform>), DetectError> {
        let per = (3 * w * h) as usize;
        let mut data = vec![0f32; per * part.len()];
        let mut transforms = Vec::with_capacity(part.len());
        for (b, img) in part.iter().enumerate() {
            let (m, t) = self.pre.apply(img)?;
            self.pre.write_tensor(&m, &mut data[b * per..(b + 1) * per])?;
            transforms.push(t);
        }
        Ok((data, transforms))
    }

    /// [`Detector::run_batch_on`], timed: pre-processing, the session's run, post-processing.
    fn run_batch_timed(
        &self,
        session: &Mutex<Session>,
        part: &[Mat],
        (w, h): (i32, i32),
        floor: f32,
    ) -> Result<(Vec<Vec<Scored>>, CallTimes), DetectError> {
        let t = Instant::now();
        let (data, transforms) = self.tensor(part, (w, h))?;
        let pre_ms = ms_since(t);
        let (wu, hu, n) = (w as usize, h as usize, part.len());
        let shape = if self.pre.nchw { [n, 3, hu, wu] } else { [n, hu, wu, 3] };
        let run_err = |e: ort::Error| InferenceError::Run {
            model: self.name.clone(),
            detail: e.to_string(),
        };
        let bad = |detail: String| {
            DetectError::Inference(InferenceError::Output {
                model: self.name.clone(),
                detail,
            })
        };
        let tensor = TensorRef::from_array_view((shape, &data[..])).map_err(run_err)?;
        let mut session = session.lock().unwrap_or_else(|p| p.into_inner());
        let t = Instant::now();
        let outputs = session.run(ort::inputs![self.input.as_str() => tensor]).map_err(run_err)?;
        let infer_ms = ms_since(t);
        let t = Instant::now();
        // Each output this layout reads, as (per-image shape, values).
        let mut tensors: Vec<(Vec<usize>, &[f32])> = Vec::new();
        for name in self.layout.outputs() {
            let value = outputs.get(name).ok_or_else(|| bad(format!("no output {name:?}")))?;
            let (oshape, values) = value.try_extract_tensor::<f32>().map_err(run_err)?;
            let dims: Vec<usize> = oshape.iter().map(|&d| d.max(0) as usize).collect();
            if dims.first() != Some(&n) || dims.iter().product::<usize>() != values.len() {
                return Err(bad(format!(
                    "output {name:?} of shape {:?} holds no image {} of a batch of {n} (the model's batch size is fixed?)",
                    oshape.to_vec(),
                    n - 1
                )));
            }
            tensors.push((dims[1..].to_vec(), values));
        }
        let filter = Filter {
            conf: floor,
            keep: self.keep.as_deref(),
        };
        let mut out = Vec::with_capacity(n);
        for (b, t) in transforms.iter().enumerate() {
            let views: Vec<View> = tensors
                .iter()
                .map(|(s, v)| {
                    let per: usize = s.iter().product();
                    View {
                        shape: s,
                        data: &v[b * per..(b + 1) * per],
                    }
                })
                .collect();
            let raw = self.decode(&views, wu, hu, filter).map_err(bad)?;
            let (iw, ih) = (part[b].cols() as f32, part[b].rows() as f32);
            let mapped: Vec<Scored> = raw
                .into_iter()
                .map(|s| Scored {
                    bbox: t.to_source(&s.bbox).clamp(iw, ih),
                    ..s
                })
                .filter(|s| s.bbox.width() >= 1.0 && s.bbox.height() >= 1.0)
                .collect();
            let mut kept = nms(mapped, self.iou, true);
            kept.truncate(self.max_det);
            out.push(kept);
        }
        let post_ms = ms_since(t);
        Ok((out, CallTimes { pre_ms, infer_ms, post_ms }))
    }

    /// [`Detector::detect_on`], with the call's time split into pre-processing, the session's
    /// run and post-processing (`farsight bench`).
    pub fn detect_timed(&self, worker: Option<usize>, img: &Mat) -> Result<(Vec<Scored>, CallTimes), DetectError> {
        let session = worker.and_then(|w| self.workers.get(w)).unwrap_or(&self.session);
        let size = self.input_size_for(img.cols(), img.rows());
        let (mut boxes, times) = self.run_batch_timed(session, std::slice::from_ref(img), size, self.conf)?;
        Ok((boxes.pop().unwrap_or_default(), times))
    }

    /// The bare call: session `worker`'s run alone on `img`'s input tensor (made beforehand,
    /// not timed), no post-processing; milliseconds. What `farsight bench` holds the stage to.
    pub fn bare_call_ms(&self, worker: Option<usize>, img: &Mat) -> Result<f64, DetectError> {
        let session = worker.and_then(|w| self.workers.get(w)).unwrap_or(&self.session);
        let (w, h) = self.input_size_for(img.cols(), img.rows());
        let (data, _) = self.tensor(std::slice::from_ref(img), (w, h))?;
        let (wu, hu) = (w as usize, h as usize);
        let shape = if self.pre.nchw { [1, 3, hu, wu] } else { [1, hu, wu, 3] };
        let run_err = |e: ort::Error| InferenceError::Run {
            model: self.name.clone(),
            detail: e.to_string(),
        };
        let tensor = TensorRef::from_array_view((shape, &data[..])).map_err(run_err)?;
        let mut session = session.lock().unwrap_or_else(|p| p.into_inner());
        let t = Instant::now();
        let outputs = session.run(ort::inputs![self.input.as_str() => tensor]).map_err(run_err)?;
        let took = ms_since(t);
        drop(outputs);
        Ok(took)
    }

    /// One image's outputs (in [`OutputLayout::outputs`] order) → boxes in input pixels.
    fn decode(&self, v: &[View], w: usize, h: usize, f: Filter) -> Result<Vec<Scored>, String> {
        match &self.layout {
            OutputLayout::YoloRaw { num_classes, .. } => decode::decode_yolo(v[0], *num_classes, f),
            OutputLayout::EndToEnd { .. } => decode::decode_end2end(v[0], f),
            OutputLayout::CenterNet { .. } => decode::decode_centernet(v[0], v[1], h, f, self.max_det),
            OutputLayout::Gfl { bins, .. } => {
                let levels: Vec<(View, View)> = v.chunks_exact(2).map(|p| (p[0], p[1])).collect();
                decode::decode_gfl(&levels, w, h, *bins, f)
            }
        }
    }

    /// Detects objects in several images packed into as few detector-sized canvases as fit
    /// (`gap` pixels of padding between them): one inference per canvas instead of one per image.
    /// Canvases are the input size (`letterbox`/`stretch`), or with `native` the configured
    /// canvas size, else the largest image's size rounded up to the stride.
    /// A box belongs to the image holding its centre and is clipped to it; boxes mostly outside
    /// their image (straddling the gap) are dropped. Boxes are in each image's pixels.
    pub fn detect_mosaic(&self, imgs: &[Mat], gap: i32) -> Result<Vec<Vec<Scored>>, DetectError> {
        let sizes: Vec<(i32, i32)> = imgs.iter().map(|m| (m.cols(), m.rows())).collect();
        let (cw, ch) = if self.pre.resize == Resize::Native && (self.pre.width == 0 || self.pre.height == 0) {
            let s = self.pre.stride.max(1);
            let up = |v: i32| (v.max(1) + s - 1) / s * s;
            (
                if self.pre.width > 0 {
                    self.pre.width
                } else {
                    up(sizes.iter().map(|z| z.0).max().unwrap_or(1))
                },
                if self.pre.height > 0 {
                    self.pre.height
                } else {
                    up(sizes.iter().map(|z| z.1).max().unwrap_or(1))
                },
            )
        } else {
            (self.pre.width, self.pre.height)
        };
        let (canvases, placed) = pack_mosaic(&sizes, cw, ch, gap);
        let mut mats = Vec::with_capacity(canvases.len());
        for (c, &(w, h)) in canvases.iter().enumerate() {
            let own: Vec<usize> = (0..imgs.len()).filter(|&i| placed[i].canvas == c).collect();
            if own.len() == 1 && (w, h) == sizes[own[0]] {
                mats.push(imgs[own[0]].clone());
                continue;
            }
            let mut canvas = Mat::new_rows_cols_with_default(h, w, CV_8UC3, Scalar::all(self.pre.pad_value))?;
            for &i in &own {
                let p = placed[i];
                let mut roi = Mat::roi_mut(&mut canvas, Rect::new(p.x, p.y, p.width, p.height))?;
                imgs[i].copy_to(&mut roi)?;
            }
            mats.push(canvas);
        }
        let per_canvas = self.detect_many(&mats)?;
        let mut out: Vec<Vec<Scored>> = vec![Vec::new(); imgs.len()];
        for (c, boxes) in per_canvas.into_iter().enumerate() {
            for b in boxes {
                let (cx, cy) = ((b.bbox.x1 + b.bbox.x2) / 2.0, (b.bbox.y1 + b.bbox.y2) / 2.0);
                let Some(i) = (0..imgs.len()).find(|&i| {
                    let p = placed[i];
                    p.canvas == c && cx >= p.x as f32 && cx < (p.x + p.width) as f32 && cy >= p.y as f32 && cy < (p.y + p.height) as f32
                }) else {
                    continue;
                };
                let p = placed[i];
                let r = BBox::new(p.x as f32, p.y as f32, (p.x + p.width) as f32, (p.y + p.height) as f32);
                let clipped = BBox::new(b.bbox.x1.max(r.x1), b.bbox.y1.max(r.y1), b.bbox.x2.min(r.x2), b.bbox.y2.min(r.y2));
                if clipped.area() < 0.5 * b.bbox.area() {
                    continue;
                }
                let (ox, oy) = (p.x as f32, p.y as f32);
                out[i].push(Scored {
                    bbox: BBox::new(clipped.x1 - ox, clipped.y1 - oy, clipped.x2 - ox, clipped.y2 - oy),
                    ..b
                });
            }
        }
        Ok(out)
    }
}

/// `v` if it is a multiple of `stride`, else why not.
fn check_multiple(v: i64, stride: i32) -> Result<i32, String> {
    if v % i64::from(stride) != 0 {
        return Err(format!("{v} is not a multiple of the model's stride {stride}"));
    }
    Ok(v as i32)
}

/// Where one image sits in a mosaic canvas.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Placement {
    pub canvas: usize,
    pub x: i32,
    pub y: i32,
    pub width: i32,
    pub height: i32,
}

/// Shelf-packs images of `sizes` (width, height) into canvases of `cw`×`ch`, `gap` pixels apart,
/// tallest first. An image larger than a canvas gets a canvas of its own, of its own size (the
/// detector then letterboxes it). Returns the canvas sizes and one placement per image.
pub fn pack_mosaic(sizes: &[(i32, i32)], cw: i32, ch: i32, gap: i32) -> (Vec<(i32, i32)>, Vec<Placement>) {
    struct Shelf {
        y: i32,
        height: i32,
        x: i32,
    }
    let mut order: Vec<usize> = (0..sizes.len()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(sizes[i].1));
    let mut canvases: Vec<(i32, i32)> = Vec::new();
    let mut shelves: Vec<Vec<Shelf>> = Vec::new();
    let mut placed = vec![
        Placement {
            canvas: 0,
            x: 0,
            y: 0,
            width: 0,
            height: 0
        };
        sizes.len()
    ];
    for i in order {
        let (w, h) = sizes[i];
        if w > cw || h > ch {
            canvases.push((w, h));
            shelves.push(Vec::new());
            placed[i] = Placement {
                canvas: canvases.len() - 1,
                x: 0,
                y: 0,
                width: w,
                height: h,
            };
            continue;
        }
        let mut spot = None;
        'find: for (c, sh) in shelves.iter_mut().enumerate() {
            if canvases[c] != (cw, ch) {
                continue;
            }
            for s in sh.iter_mut() {
                if h <= s.height && s.x + w <= cw {
                    spot = Some((c, s.x, s.y));
                    s.x += w + gap;
                    break 'find;
                }
            }
            let next_y = sh.last().map_or(0, |s| s.y + s.height + gap);
            if next_y + h <= ch {
                sh.push(Shelf {
                    y: next_y,
                    height: h,
                    x: w + gap,
                });
                spot = Some((c, 0, next_y));
                break 'find;
            }
        }
        let (c, x, y) = spot.unwrap_or_else(|| {
            canvases.push((cw, ch));
            shelves.push(vec![Shelf {
                y: 0,
                height: h,
                x: w + gap,
            }]);
            (canvases.len() - 1, 0, 0)
        });
        placed[i] = Placement {
            canvas: c,
            x,
            y,
            width: w,
            height: h,
        };
    }
    (canvases, placed)
}

/// Parses Ultralytics' `names` metadata: `{0: 'person', 1: 'bicycle'}`.
pub fn parse_names(s: &str) -> Vec<String> {
    let body = s.trim().trim_start_matches('{').trim_end_matches('}');
    let mut pairs: Vec<(usize, String)> = Vec::new();
    // Split on commas that precede "<digits>:".
    let mut rest = body;
    while !rest.trim().is_empty() {
        let Some((k, after)) = rest.split_once(':') else {
            break;
        };
        let Ok(idx) = k.trim().trim_start_matches(',').trim().parse::<usize>() else {
            break;
        };
        let after = after.trim_start();
        let Some(quote) = after.chars().next() else { break };
        if quote != '\'' && quote != '"' {
            break;
        }
        let Some(end) = after[1..].find(quote) else {
            break;
        };
        pairs.push((idx, after[1..1 + end].to_string()));
        rest = &after[end + 2..];
    }
    pairs.sort_by_key(|p| p.0);
    let mut map: HashMap<usize, String> = pairs.into_iter().collect();
    let n = map.keys().max().map_or(0, |m| m + 1);
    (0..n).map(|i| map.remove(&i).unwrap_or_else(|| format!("class_{i}"))).collect()
}

/// Parses Ultralytics' `imgsz` metadata `[640, 640]` as (height, width).
pub fn parse_imgsz(s: &str) -> Option<(i64, i64)> {
    let v: Vec<i64> = s
        .trim()
        .trim_start_matches('[')
        .trim_end_matches(']')
        .split(',')
        .filter_map(|x| x.trim().parse().ok())
        .collect();
    match v.as_slice() {
        [h, w] => Some((*h, *w)),
        [s] => Some((*s, *s)),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_imgsz_metadata() {
        assert_eq!(parse_names("{0: 'Normal', 1: 'Fall'}"), vec!["Normal", "Fall"]);
        assert_eq!(
            parse_names("{0: 'person', 1: 'traffic light', 2: \"it's\"}"),
            vec!["person", "traffic light", "it's"]
        );
        assert_eq!(parse_names("{0:"), Vec::<String>::new());
        assert_eq!(parse_names("{0: 'a', 1:"), vec!["a"]);
        assert_eq!(parse_imgsz("[640, 640]"), Some((640, 640)));
        assert_eq!(parse_imgsz("[384, 640]"), Some((384, 640)));
    }

    #[test]
    fn mosaic_packs_small_tiles_together() {
        // Four 240x100 SR tiles fit one 512x512 canvas (2 per shelf); a 600-wide one gets its own.
        let (canvases, placed) = pack_mosaic(&[(240, 100), (240, 100), (240, 100), (240, 100), (600, 200)], 512, 512, 8);
        assert_eq!(canvases.len(), 2, "{canvases:?}");
        assert_eq!(canvases.iter().filter(|c| **c == (512, 512)).count(), 1);
        let small: Vec<_> = placed[..4].iter().collect();
        assert!(small
            .iter()
            .all(|p| p.canvas == small[0].canvas && p.x + p.width <= 512 && p.y + p.height <= 512));
        for (a, pa) in small.iter().enumerate() {
            for pb in small.iter().skip(a + 1) {
                let overlap_x = pa.x < pb.x + pb.width && pb.x < pa.x + pa.width;
                let overlap_y = pa.y < pb.y + pb.height && pb.y < pa.y + pa.height;
                assert!(!(overlap_x && overlap_y), "{pa:?} {pb:?}");
            }
        }
        assert_eq!((placed[4].width, placed[4].height), (600, 200));
    }
}
