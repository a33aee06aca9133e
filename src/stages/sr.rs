//! Stage 3 — super-resolution of the selected tiles.
//!
//! `onnx`: any model taking `[N,3,H,W]` RGB 0..255 and returning `[N,3,sH,sW]` (ESRGAN-slim ×4 by
//! default); output clamped to 0..255 and rounded; tiles of one size share one batched call when
//! the model's batch dimension is dynamic. `bicubic`: OpenCV `INTER_CUBIC`, the baseline engine.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Mutex;

use opencv::core::{Mat, MatTraitConst, Size, CV_8UC3};
use opencv::imgproc;
use ort::session::Session;
use ort::value::TensorRef;
use serde::{Deserialize, Serialize};

use crate::inference::{self, bgr_to_planar_rgb, planar_rgb_to_bgr, InferenceError, RuntimeConfig};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SrConfig {
    /// `onnx` or `bicubic`.
    pub engine: String,
    /// ONNX model file (relative paths resolve under `models.dir`).
    pub model: String,
    /// Upscaling factor; 0 = measure it from the model on load.
    pub scale: u32,
    /// Largest batch of equal-size tiles in one call.
    pub max_batch: usize,
}

impl Default for SrConfig {
    fn default() -> Self {
        Self {
            engine: "onnx".into(),
            model: "esrgan-slim-x4.onnx".into(),
            scale: 4,
            max_batch: 8,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SrError {
    #[error("sr.{field}: {detail}")]
    Config { field: &'static str, detail: String },
    #[error(transparent)]
    Inference(#[from] InferenceError),
    #[error("sr: opencv: {0}")]
    OpenCv(#[from] opencv::Error),
}

enum Engine {
    Onnx {
        session: Mutex<Session>,
        input: String,
        batch: bool,
        name: String,
    },
    Bicubic,
}

/// A loaded super-resolution engine.
pub struct SuperResolution {
    engine: Engine,
    scale: u32,
    max_batch: usize,
}

impl std::fmt::Debug for SuperResolution {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SuperResolution").field("scale", &self.scale).finish()
    }
}

impl SuperResolution {
    pub fn new(cfg: &SrConfig, runtime: &RuntimeConfig, models_dir: &str) -> Result<Self, SrError> {
        let max_batch = cfg.max_batch.max(1);
        match cfg.engine.as_str() {
            "bicubic" => {
                if cfg.scale < 1 {
                    return Err(SrError::Config {
                        field: "scale",
                        detail: "bicubic needs scale >= 1".into(),
                    });
                }
                Ok(Self {
                    engine: Engine::Bicubic,
                    scale: cfg.scale,
                    max_batch,
                })
            }
            "onnx" => {
                let path = inference::model_path(models_dir, &cfg.model);
                let session = inference::session(runtime, &path, runtime.sr_intra_threads)?;
                let (input, batch) = describe_input(&session, &path)?;
                let mut sr = Self {
                    engine: Engine::Onnx {
                        session: Mutex::new(session),
                        input,
                        batch,
                        name: cfg.model.clone(),
                    },
                    scale: cfg.scale,
                    max_batch,
                };
                // Measure the scale (and warm the session up) on a small image.
                let probe = Mat::new_rows_cols_with_default(16, 16, CV_8UC3, 128.into())?;
                let out = sr.run_batch(std::slice::from_ref(&probe))?;
                let measured = out.first().map(|m| (m.cols() / 16) as u32).unwrap_or(0);
                if measured < 1 {
                    return Err(SrError::Config {
                        field: "model",
                        detail: "model output is smaller than its input".into(),
                    });
                }
                if cfg.scale != 0 && cfg.scale != measured {
                    return Err(SrError::Config {
                        field: "scale",
                        detail: format!("configured {} but the model upscales by {measured}", cfg.scale),
                    });
                }
                sr.scale = measured;
                Ok(sr)
            }
            other => Err(SrError::Config {
                field: "engine",
                detail: format!("unknown engine {other:?} (onnx, bicubic)"),
            }),
        }
    }

    pub fn scale(&self) -> u32 {
        self.scale
    }

    /// Upscales each image; the output order matches the input order.
    pub fn upscale(&self, images: &[Mat]) -> Result<Vec<Mat>, SrError> {
        let mut out: Vec<Option<Mat>> = (0..images.len()).map(|_| None).collect();
        // Group equal sizes (BTreeMap keeps the order deterministic).
        let mut groups: BTreeMap<(i32, i32), Vec<usize>> = BTreeMap::new();
        for (i, m) in images.iter().enumerate() {
            groups.entry((m.cols(), m.rows())).or_default().push(i);
        }
        let batch_ok = matches!(self.engine, Engine::Onnx { batch: true, .. });
        for idx in groups.values() {
            let chunk = if batch_ok { self.max_batch } else { 1 };
            for part in idx.chunks(chunk) {
                let batch: Vec<Mat> = part.iter().map(|&i| images[i].clone()).collect();
                let res = self.run_batch(&batch)?;
                for (&i, m) in part.iter().zip(res) {
                    out[i] = Some(m);
                }
            }
        }
        Ok(out.into_iter().flatten().collect())
    }

    fn run_batch(&self, images: &[Mat]) -> Result<Vec<Mat>, SrError> {
        match &self.engine {
            Engine::Bicubic => images
                .iter()
                .map(|m| {
                    let mut o = Mat::default();
                    let s = self.scale as i32;
                    imgproc::resize(m, &mut o, Size::new(m.cols() * s, m.rows() * s), 0.0, 0.0, imgproc::INTER_CUBIC)?;
                    Ok(o)
                })
                .collect(),
            Engine::Onnx { session, input, name, .. } => {
                let (w, h) = (images[0].cols() as usize, images[0].rows() as usize);
                let n = images.len();
                let mut data = vec![0f32; n * 3 * h * w];
                for (b, m) in images.iter().enumerate() {
                    bgr_to_planar_rgb(m, &mut data[b * 3 * h * w..(b + 1) * 3 * h * w], 1.0)?;
                }
                let run_err = |e: ort::Error| InferenceError::Run {
                    model: name.clone(),
                    detail: e.to_string(),
                };
                let tensor = TensorRef::from_array_view(([n, 3, h, w], &data[..])).map_err(run_err)?;
                let mut guard = session.lock().unwrap_or_else(|p| p.into_inner());
                let outputs = guard.run(ort::inputs![input.as_str() => tensor]).map_err(run_err)?;
                let (shape, values) = outputs[0].try_extract_tensor::<f32>().map_err(run_err)?;
                if shape.len() != 4 || shape[0] as usize != n || shape[1] != 3 {
                    return Err(InferenceError::Output {
                        model: name.clone(),
                        detail: format!("shape {shape:?}, expected [{n},3,H,W]"),
                    }
                    .into());
                }
                let (oh, ow) = (shape[2] as usize, shape[3] as usize);
                let mut res = Vec::with_capacity(n);
                for b in 0..n {
                    res.push(planar_rgb_to_bgr(&values[b * 3 * oh * ow..(b + 1) * 3 * oh * ow], ow, oh)?);
                }
                Ok(res)
            }
        }
    }
}

fn describe_input(session: &Session, path: &Path) -> Result<(String, bool), SrError> {
    let input = session.inputs.first().ok_or_else(|| InferenceError::ModelLoad {
        path: path.display().to_string(),
        detail: "model has no input".into(),
    })?;
    let shape = input.input_type.tensor_shape().map(|s| s.to_vec()).unwrap_or_default();
    if shape.len() != 4 || (shape[1] != 3 && shape[1] != -1) {
        return Err(SrError::Config {
            field: "model",
            detail: format!("input {:?} has shape {shape:?}, expected [N,3,H,W]", input.name),
        });
    }
    Ok((input.name.clone(), shape[0] == -1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bicubic_engine_scales() {
        let cfg = SrConfig {
            engine: "bicubic".into(),
            scale: 3,
            ..Default::default()
        };
        let sr = SuperResolution::new(&cfg, &RuntimeConfig::default(), "").unwrap();
        let m = Mat::new_rows_cols_with_default(10, 20, CV_8UC3, 50.into()).unwrap();
        let out = sr.upscale(&[m.clone(), m]).unwrap();
        assert_eq!(out.len(), 2);
        assert_eq!((out[0].cols(), out[0].rows()), (60, 30));
    }
}
