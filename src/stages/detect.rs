//! Stage 4 — object detection with ONNX detectors of two output layouts:
//!
//! * `yolo`: the raw Ultralytics YOLOv8/YOLO11 head `[1, 4+nc, N]` (cx, cy, w, h, then one score
//!   per class, no objectness), letterboxed input (pad 114, centred, RGB/255, NCHW); class names and
//!   input size come from the ONNX metadata (`names`, `imgsz`); confidence filter, then NMS.
//! * `end2end`: `[1, N, 6]` = x1, y1, x2, y2, score, class in input pixels — CenterNet, and
//!   Ultralytics end-to-end / `nms=True` exports. The input layout (NHWC/NCHW), size, value range
//!   and resize are configurable.
//!
//! The pre-process returns the [`Transform`] it applied; the post-process maps boxes back to the
//! source image with it.

use std::collections::HashMap;
use std::sync::Mutex;

use opencv::core::{Mat, MatTraitConst, Rect, Scalar, Size, CV_8UC3};
use opencv::imgproc;
use opencv::prelude::*;
use ort::session::Session;
use ort::value::TensorRef;
use serde::{Deserialize, Serialize};

use crate::frame::boxes::nms;
use crate::frame::{BBox, Scored, Transform};
use crate::inference::{self, InferenceError, RuntimeConfig};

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
    /// Output layout: `auto` (from the output shape), `yolo` (`[1,4+nc,N]`) or `end2end` (`[1,N,6]`).
    pub layout: String,
    /// Input pre-processing: `auto` (Ultralytics conventions for Ultralytics exports — ONNX
    /// metadata with `names`/`imgsz`, or the raw YOLO layout — else the `custom` fields below),
    /// `ultralytics` (letterbox pad 114 centred, RGB/255, NCHW) or `custom`.
    pub preprocess: String,
    /// `custom`: `nchw`, `nhwc` or `auto` (from the model's input shape).
    pub input_layout: String,
    /// Input width and height; 0 = from the model's input shape or metadata.
    pub input_width: i32,
    pub input_height: i32,
    /// `custom`: pixel values fed as `value · value_scale` (1.0 = 0..255, 1/255 = 0..1).
    pub value_scale: f32,
    /// `custom`: `letterbox` (keep aspect, pad) or `stretch`.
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
    /// At most this many detections per image after NMS.
    pub max_detections: usize,
    /// ONNX Runtime intra-op threads for this detector; 0 = `runtime.intra_threads` (near) or
    /// `runtime.far_intra_threads` (far).
    pub intra_threads: usize,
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
        }
    }
}

/// The `[detect]` section: both branches' detectors.
#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct DetectConfig {
    /// The small detector, full frame (near/mid range).
    pub near: DetectorConfig,
    /// The large detector, on SR tiles (far range), and alone in `baseline`/`sahi`.
    pub far: DetectorConfig,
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

/// Raw output layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputLayout {
    /// `[1, 4+nc, N]`: rows cx, cy, w, h, then class scores; anchors along the last axis.
    YoloRaw { num_classes: usize },
    /// `[1, N, 6]`: x1, y1, x2, y2, score, class.
    EndToEnd,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum InputLayout {
    Nchw,
    Nhwc,
}

/// How a source image becomes the model input.
#[derive(Debug, Clone, PartialEq)]
pub struct Preprocess {
    pub width: i32,
    pub height: i32,
    pub letterbox: bool,
    pub center: bool,
    pub pad_value: f64,
    pub value_scale: f32,
    nchw: bool,
}

impl Preprocess {
    /// Resizes (letterbox or stretch) into the model's input size; returns the image and the
    /// transform from model-input pixels back to `img`.
    pub fn apply(&self, img: &Mat) -> Result<(Mat, Transform), opencv::Error> {
        let (w, h) = (img.cols() as f32, img.rows() as f32);
        let (iw, ih) = (self.width as f32, self.height as f32);
        if !self.letterbox {
            let mut out = Mat::default();
            imgproc::resize(img, &mut out, Size::new(self.width, self.height), 0.0, 0.0, imgproc::INTER_LINEAR)?;
            let t = Transform {
                scale_x: iw / w,
                scale_y: ih / h,
                ..Transform::IDENTITY
            };
            return Ok((out, t));
        }
        let r = (iw / w).min(ih / h);
        let nw = ((w * r).round() as i32).clamp(1, self.width);
        let nh = ((h * r).round() as i32).clamp(1, self.height);
        let mut resized = Mat::default();
        if nw == img.cols() && nh == img.rows() {
            resized = img.clone();
        } else {
            imgproc::resize(img, &mut resized, Size::new(nw, nh), 0.0, 0.0, imgproc::INTER_LINEAR)?;
        }
        let (px, py) = if self.center {
            // Ultralytics: round(dw/2 − 0.1) on the left/top.
            let dw = (self.width - nw) as f32 / 2.0;
            let dh = (self.height - nh) as f32 / 2.0;
            ((dw - 0.1).round().max(0.0) as i32, (dh - 0.1).round().max(0.0) as i32)
        } else {
            (0, 0)
        };
        let mut canvas = Mat::new_rows_cols_with_default(self.height, self.width, CV_8UC3, Scalar::all(self.pad_value))?;
        {
            let mut roi = Mat::roi_mut(&mut canvas, Rect::new(px, py, nw, nh))?;
            resized.copy_to(&mut roi)?;
        }
        let t = Transform {
            scale_x: r,
            scale_y: r,
            pad_x: px as f32,
            pad_y: py as f32,
            offset_x: 0.0,
            offset_y: 0.0,
        };
        Ok((canvas, t))
    }

    /// Writes the model-input image as floats in the model's layout into `dst`.
    fn write_tensor(&self, img: &Mat, dst: &mut [f32]) -> opencv::Result<()> {
        if self.nchw {
            return crate::inference::bgr_to_planar_rgb(img, dst, self.value_scale);
        }
        let src = img.data_bytes()?;
        for (i, p) in src.chunks_exact(3).enumerate() {
            dst[i * 3] = f32::from(p[2]) * self.value_scale;
            dst[i * 3 + 1] = f32::from(p[1]) * self.value_scale;
            dst[i * 3 + 2] = f32::from(p[0]) * self.value_scale;
        }
        Ok(())
    }
}

/// A loaded detector.
pub struct Detector {
    session: Mutex<Session>,
    name: String,
    input: String,
    output: String,
    layout: OutputLayout,
    pre: Preprocess,
    batch: bool,
    names: Vec<String>,
    keep: Option<Vec<bool>>,
    conf: f32,
    iou: f32,
    max_det: usize,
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
        let output = session.outputs.iter().find(|o| {
            let s = o.output_type.tensor_shape().map(|s| s.to_vec()).unwrap_or_default();
            s.len() == 3
        });
        let output = output.ok_or_else(|| load_err("no 3-dimensional output ([1,4+nc,N] or [1,N,6])".into()))?;
        let out_shape = output.output_type.tensor_shape().map(|s| s.to_vec()).unwrap_or_default();

        let (meta_names, meta_imgsz) = {
            let meta = session.metadata().ok();
            let get = |k: &str| meta.as_ref().and_then(|m| m.custom(k).ok().flatten());
            (
                get("names").map(|s| parse_names(&s)).unwrap_or_default(),
                get("imgsz").and_then(|s| parse_imgsz(&s)),
            )
        };
        let is_ultralytics = !meta_names.is_empty() || meta_imgsz.is_some();

        let layout = match cfg.layout.as_str() {
            "auto" => guess_layout(&out_shape).ok_or_else(|| {
                err(
                    "layout",
                    format!("cannot tell the layout of output shape {out_shape:?}; set yolo or end2end"),
                )
            })?,
            "yolo" => {
                let c = out_shape.get(1).copied().unwrap_or(-1);
                if c < 5 {
                    return Err(err("layout", format!("output shape {out_shape:?} is not [1,4+nc,N]")));
                }
                OutputLayout::YoloRaw {
                    num_classes: (c - 4) as usize,
                }
            }
            "end2end" => OutputLayout::EndToEnd,
            other => return Err(err("layout", format!("unknown layout {other:?} (auto, yolo, end2end)"))),
        };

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
        let width = if cfg.input_width > 0 {
            cfg.input_width as i64
        } else if sw > 0 {
            sw
        } else {
            meta_imgsz.map_or(-1, |(_, w)| w)
        };
        let height = if cfg.input_height > 0 {
            cfg.input_height as i64
        } else if sh > 0 {
            sh
        } else {
            meta_imgsz.map_or(-1, |(h, _)| h)
        };
        if width <= 0 || height <= 0 || width > 4096 || height > 4096 {
            return Err(err(
                "input_width",
                format!("input size unknown or invalid ({width}x{height}); set input_width/input_height"),
            ));
        }
        let pre = if ultralytics {
            Preprocess {
                width: width as i32,
                height: height as i32,
                letterbox: true,
                center: true,
                pad_value: 114.0,
                value_scale: 1.0 / 255.0,
                nchw: true,
            }
        } else {
            let letterbox = match cfg.resize.as_str() {
                "letterbox" => true,
                "stretch" => false,
                other => return Err(err("resize", format!("unknown value {other:?} (letterbox, stretch)"))),
            };
            Preprocess {
                width: width as i32,
                height: height as i32,
                letterbox,
                center: cfg.letterbox_center,
                pad_value: cfg.pad_value,
                value_scale: cfg.value_scale,
                nchw: input_layout == InputLayout::Nchw,
            }
        };

        let n_classes = match layout {
            OutputLayout::YoloRaw { num_classes } => Some(num_classes),
            OutputLayout::EndToEnd => None,
        };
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
        let output_name = output.name.clone();
        let det = Self {
            session: Mutex::new(session),
            name: cfg.model.clone(),
            input: input_name,
            output: output_name,
            layout,
            pre,
            batch,
            names,
            keep,
            conf: cfg.conf_threshold,
            iou: cfg.iou_threshold,
            max_det: cfg.max_detections.max(1),
        };
        // Warm-up: the first run allocates and optimises; do it before serving.
        let probe = Mat::new_rows_cols_with_default(64, 64, CV_8UC3, Scalar::all(114.0))?;
        det.detect(&probe)?;
        Ok(det)
    }

    pub fn layout(&self) -> OutputLayout {
        self.layout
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

    /// Detects objects in one BGR image; boxes in that image's pixels.
    pub fn detect(&self, img: &Mat) -> Result<Vec<Scored>, DetectError> {
        Ok(self.detect_many(std::slice::from_ref(img))?.pop().unwrap_or_default())
    }

    /// Detects objects in several images (one batched call when the model allows it).
    pub fn detect_many(&self, imgs: &[Mat]) -> Result<Vec<Vec<Scored>>, DetectError> {
        let mut out = Vec::with_capacity(imgs.len());
        let chunk = if self.batch { 8 } else { 1 };
        for part in imgs.chunks(chunk) {
            let mut transforms = Vec::with_capacity(part.len());
            let per = (3 * self.pre.width * self.pre.height) as usize;
            let mut data = vec![0f32; per * part.len()];
            for (b, img) in part.iter().enumerate() {
                let (m, t) = self.pre.apply(img)?;
                self.pre.write_tensor(&m, &mut data[b * per..(b + 1) * per])?;
                transforms.push(t);
            }
            let (w, h, n) = (self.pre.width as usize, self.pre.height as usize, part.len());
            let shape = if self.pre.nchw { [n, 3, h, w] } else { [n, h, w, 3] };
            let run_err = |e: ort::Error| InferenceError::Run {
                model: self.name.clone(),
                detail: e.to_string(),
            };
            let tensor = TensorRef::from_array_view((shape, &data[..])).map_err(run_err)?;
            let mut session = self.session.lock().unwrap_or_else(|p| p.into_inner());
            let outputs = session.run(ort::inputs![self.input.as_str() => tensor]).map_err(run_err)?;
            let value = outputs.get(&self.output).ok_or_else(|| InferenceError::Output {
                model: self.name.clone(),
                detail: format!("no output {:?}", self.output),
            })?;
            let (oshape, values) = value.try_extract_tensor::<f32>().map_err(run_err)?;
            let oshape = oshape.to_vec();
            for (b, t) in transforms.iter().enumerate() {
                let raw = self.decode(&oshape, values, b)?;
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
        }
        Ok(out)
    }

    /// Decodes image `b` of a batch output into boxes in model-input pixels (before NMS).
    fn decode(&self, shape: &[i64], v: &[f32], b: usize) -> Result<Vec<Scored>, DetectError> {
        let bad = |d: String| {
            DetectError::Inference(InferenceError::Output {
                model: self.name.clone(),
                detail: d,
            })
        };
        if shape.len() != 3 {
            return Err(bad(format!("output shape {shape:?}")));
        }
        let (d1, d2) = (shape[1] as usize, shape[2] as usize);
        let Some(img) = v.get(b * d1 * d2..(b + 1) * d1 * d2) else {
            return Err(bad(format!(
                "output shape {shape:?} holds no image {b} of the batch (the model's batch size is fixed?)"
            )));
        };
        let mut out = Vec::new();
        match self.layout {
            OutputLayout::YoloRaw { num_classes } => {
                if d1 != 4 + num_classes {
                    return Err(bad(format!("output shape {shape:?}, expected [N,{},A]", 4 + num_classes)));
                }
                let n = d2;
                for j in 0..n {
                    let (mut best, mut cls) = (f32::MIN, 0usize);
                    for c in 0..num_classes {
                        let s = img[(4 + c) * n + j];
                        if s > best {
                            best = s;
                            cls = c;
                        }
                    }
                    if best < self.conf || !self.kept(cls) {
                        continue;
                    }
                    let (cx, cy, w, h) = (img[j], img[n + j], img[2 * n + j], img[3 * n + j]);
                    out.push(Scored {
                        bbox: BBox::new(cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0),
                        score: best,
                        class_id: cls as u32,
                    });
                }
            }
            OutputLayout::EndToEnd => {
                if d2 != 6 {
                    return Err(bad(format!("output shape {shape:?}, expected [N,K,6]")));
                }
                for row in img.chunks_exact(6) {
                    let (score, cls) = (row[4], row[5]);
                    if !score.is_finite() || score < self.conf || cls < 0.0 || !cls.is_finite() {
                        continue;
                    }
                    let cls = cls.round() as usize;
                    if !self.kept(cls) {
                        continue;
                    }
                    out.push(Scored {
                        bbox: BBox::new(row[0], row[1], row[2], row[3]),
                        score,
                        class_id: cls as u32,
                    });
                }
            }
        }
        Ok(out)
    }

    /// Detects objects in several images packed into as few detector-sized canvases as fit
    /// (`gap` pixels of padding between them): one inference per canvas instead of one per image.
    /// A box belongs to the image holding its centre and is clipped to it; boxes mostly outside
    /// their image (straddling the gap) are dropped. Boxes are in each image's pixels.
    pub fn detect_mosaic(&self, imgs: &[Mat], gap: i32) -> Result<Vec<Vec<Scored>>, DetectError> {
        let sizes: Vec<(i32, i32)> = imgs.iter().map(|m| (m.cols(), m.rows())).collect();
        let (canvases, placed) = pack_mosaic(&sizes, self.pre.width, self.pre.height, gap);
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

    fn kept(&self, cls: usize) -> bool {
        match &self.keep {
            None => true,
            Some(k) => k.get(cls).copied().unwrap_or(false),
        }
    }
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

/// Layout from an output shape: `[1, 4+nc, N]` with `N > 4+nc` is raw YOLO; `[1, N, 6]` is end-to-end.
pub fn guess_layout(shape: &[i64]) -> Option<OutputLayout> {
    if shape.len() != 3 {
        return None;
    }
    let (a, b) = (shape[1], shape[2]);
    if b == 6 && a > 0 && a != 6 {
        return Some(OutputLayout::EndToEnd);
    }
    if a >= 5 && (b > a || b == -1) {
        return Some(OutputLayout::YoloRaw {
            num_classes: (a - 4) as usize,
        });
    }
    None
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

    #[test]
    fn layouts_from_shapes() {
        assert_eq!(guess_layout(&[1, 6, 8400]), Some(OutputLayout::YoloRaw { num_classes: 2 }));
        assert_eq!(guess_layout(&[1, 84, 8400]), Some(OutputLayout::YoloRaw { num_classes: 80 }));
        assert_eq!(guess_layout(&[1, 100, 6]), Some(OutputLayout::EndToEnd));
        assert_eq!(guess_layout(&[1, 300, 6]), Some(OutputLayout::EndToEnd));
        assert_eq!(guess_layout(&[1, 2]), None);
    }

    #[test]
    fn letterbox_non_square_maps_back() {
        // A 1242x375 frame into 640x640, Ultralytics style: scale 640/1242, vertical padding centred.
        let pre = Preprocess {
            width: 640,
            height: 640,
            letterbox: true,
            center: true,
            pad_value: 114.0,
            value_scale: 1.0 / 255.0,
            nchw: true,
        };
        let img = Mat::new_rows_cols_with_default(375, 1242, CV_8UC3, Scalar::all(0.0)).unwrap();
        let (m, t) = pre.apply(&img).unwrap();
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
}
