//! Stage 3 — super-resolution of the selected tiles, one engine per magnification.
//!
//! `[sr.x2]`, `[sr.x3]` and `[sr.x4]` each choose an engine: `onnx` — any model taking `[N,3,H,W]` RGB 0..255
//! and returning `[N,3,sH,sW]` (the set-up installs ESRGAN-slim ×2 and ×4, as converted, with the
//! DepthToSpace tail, and int8; see docs/SR.md); `bicubic` — OpenCV `INTER_CUBIC`; or `off` (that
//! magnification is not offered). ×1 is always offered and returns the crops unchanged. ONNX output
//! is clamped to 0..255 and rounded; images of one size share one batched call when the model's
//! batch dimension is dynamic. On load each ONNX model is run once on a small probe, which warms
//! it up and measures its scale: a model whose scale differs from its key is a config error.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Mutex;

use opencv::core::{Mat, MatTraitConst, Size, CV_8UC3};
use opencv::imgproc;
use ort::session::Session;
use ort::value::TensorRef;
use serde::{Deserialize, Serialize};

use crate::inference::{self, bgr_to_planar_rgb, planar_rgb_to_bgr, InferenceError, RuntimeConfig};

/// The `[sr]` section.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SrConfig {
    /// Magnification of the tile path of the `static`, `dynamic` and `full-sr` modes
    /// ([`SuperResolution::upscale`]): 2 or 4.
    pub scale: u32,
    /// Largest batch of equal-size images in one ONNX call.
    pub max_batch: usize,
    /// Engine for ×2.
    pub x2: SrEngineConfig,
    /// Engine for ×3 (no ONNX model ships for it: bicubic or off).
    pub x3: SrEngineConfig,
    /// Engine for ×4.
    pub x4: SrEngineConfig,
}

/// One magnification's engine (`[sr.x2]`, `[sr.x4]`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SrEngineConfig {
    /// `onnx`, `bicubic` or `off`.
    pub engine: String,
    /// ONNX model file for `onnx` (relative paths resolve under `models.dir`); its measured scale
    /// must equal the key's.
    pub model: String,
}

impl SrEngineConfig {
    /// Bicubic, with `model` as the ONNX model to use when `engine` is switched to `onnx`.
    fn bicubic(model: &str) -> Self {
        Self {
            engine: "bicubic".into(),
            model: model.into(),
        }
    }
}

impl Default for SrEngineConfig {
    fn default() -> Self {
        Self::bicubic("")
    }
}

impl Default for SrConfig {
    fn default() -> Self {
        Self {
            scale: 4,
            max_batch: 8,
            // Bicubic at both scales: as many far objects found as ESRGAN at ×2, more at ×4, for
            // under 1 % of its cost (docs/SR.md); the int8 models are the ONNX choice.
            x2: SrEngineConfig::bicubic("esrgan-slim-x2-d2s-int8.onnx"),
            x3: SrEngineConfig::bicubic(""),
            x4: SrEngineConfig::bicubic("esrgan-slim-x4-d2s-int8.onnx"),
        }
    }
}

impl SrConfig {
    /// The configurable magnifications with their config key and engine.
    fn engines(&self) -> [(u32, &'static Fields, &SrEngineConfig); 3] {
        [(2, &X2, &self.x2), (3, &X3, &self.x3), (4, &X4, &self.x4)]
    }
}

/// Config field names of one magnification, for errors.
struct Fields {
    engine: &'static str,
    model: &'static str,
}
const X2: Fields = Fields {
    engine: "x2.engine",
    model: "x2.model",
};
const X3: Fields = Fields {
    engine: "x3.engine",
    model: "x3.model",
};
const X4: Fields = Fields {
    engine: "x4.engine",
    model: "x4.model",
};

#[derive(Debug, thiserror::Error)]
pub enum SrError {
    #[error("sr.{field}: {detail}")]
    Config { field: &'static str, detail: String },
    /// A model that cannot be loaded, named by its config field.
    #[error("sr.{field}: {source}")]
    Model {
        field: &'static str,
        #[source]
        source: InferenceError,
    },
    #[error("sr: magnification ×{scale} is not offered (offered: {offered}; configure it in [sr.x{scale}])")]
    Scale { scale: u32, offered: String },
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

/// The loaded super-resolution engines, one per offered magnification.
pub struct SuperResolution {
    engines: BTreeMap<u32, Engine>,
    scale: u32,
    max_batch: usize,
}

impl std::fmt::Debug for SuperResolution {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let engines: Vec<String> = self.scales().into_iter().map(|s| format!("×{s} {}", self.engine_name(s))).collect();
        f.debug_struct("SuperResolution")
            .field("scale", &self.scale)
            .field("engines", &engines)
            .finish()
    }
}

/// Side of the probe image each ONNX model runs on at load.
const PROBE: i32 = 16;

impl SuperResolution {
    pub fn new(cfg: &SrConfig, runtime: &RuntimeConfig, models_dir: &str) -> Result<Self, SrError> {
        let mut engines = BTreeMap::new();
        for (scale, fields, ec) in cfg.engines() {
            let engine = match ec.engine.as_str() {
                "off" => continue,
                "bicubic" => Engine::Bicubic,
                "onnx" => load_onnx(ec, fields, scale, runtime, models_dir)?,
                other => {
                    return Err(SrError::Config {
                        field: fields.engine,
                        detail: format!("unknown engine {other:?} (onnx, bicubic, off)"),
                    })
                }
            };
            engines.insert(scale, engine);
        }
        let sr = Self {
            engines,
            scale: cfg.scale,
            max_batch: cfg.max_batch.max(1),
        };
        if sr.scale == 1 || !sr.engines.contains_key(&sr.scale) {
            return Err(SrError::Config {
                field: "scale",
                detail: format!(
                    "{} is not an offered magnification (offered: {})",
                    cfg.scale,
                    sr.offered_above_one()
                ),
            });
        }
        Ok(sr)
    }

    /// The tile path's magnification (`sr.scale`), used by [`Self::upscale`].
    pub fn scale(&self) -> u32 {
        self.scale
    }

    /// Offered magnifications, ascending; always starts with 1 (the crop as it is).
    pub fn scales(&self) -> Vec<u32> {
        std::iter::once(1).chain(self.engines.keys().copied()).collect()
    }

    /// What magnifies by `scale`: `bicubic`, `onnx <model>`, `none` for ×1, `off` when not offered.
    pub fn engine_name(&self, scale: u32) -> String {
        match self.engines.get(&scale) {
            Some(Engine::Bicubic) => "bicubic".into(),
            Some(Engine::Onnx { name, .. }) => format!("onnx {name}"),
            None if scale == 1 => "none".into(),
            None => "off".into(),
        }
    }

    /// Upscales each image by [`Self::scale`]; the output order matches the input order.
    pub fn upscale(&self, images: &[Mat]) -> Result<Vec<Mat>, SrError> {
        self.upscale_by(images, self.scale)
    }

    /// Magnifies each image by `scale` (1 = unchanged copies) with that scale's engine; images of
    /// one size go through ONNX in batches of up to `sr.max_batch`. Output order = input order.
    pub fn upscale_by(&self, images: &[Mat], scale: u32) -> Result<Vec<Mat>, SrError> {
        if scale == 1 {
            return Ok(images.to_vec());
        }
        let engine = self.engines.get(&scale).ok_or_else(|| SrError::Scale {
            scale,
            offered: self.scales().iter().map(|s| format!("×{s}")).collect::<Vec<_>>().join(", "),
        })?;
        let mut out: Vec<Option<Mat>> = (0..images.len()).map(|_| None).collect();
        // Group equal sizes (BTreeMap keeps the order deterministic).
        let mut groups: BTreeMap<(i32, i32), Vec<usize>> = BTreeMap::new();
        for (i, m) in images.iter().enumerate() {
            groups.entry((m.cols(), m.rows())).or_default().push(i);
        }
        let chunk = match engine {
            Engine::Onnx { batch: true, .. } => self.max_batch,
            _ => 1,
        };
        for idx in groups.values() {
            for part in idx.chunks(chunk) {
                let batch: Vec<&Mat> = part.iter().map(|&i| &images[i]).collect();
                let res = run_batch(engine, scale, &batch)?;
                for (&i, m) in part.iter().zip(res) {
                    out[i] = Some(m);
                }
            }
        }
        Ok(out.into_iter().flatten().collect())
    }

    fn offered_above_one(&self) -> String {
        let s: Vec<String> = self.engines.keys().map(|s| s.to_string()).collect();
        if s.is_empty() {
            "none: every engine is off".into()
        } else {
            s.join(", ")
        }
    }
}

/// Loads one ONNX engine and checks, on a probe image, that it magnifies by `scale`.
fn load_onnx(ec: &SrEngineConfig, fields: &Fields, scale: u32, runtime: &RuntimeConfig, models_dir: &str) -> Result<Engine, SrError> {
    let field = fields.model;
    if ec.model.trim().is_empty() {
        return Err(SrError::Config {
            field,
            detail: "empty (engine \"onnx\" needs a model file)".into(),
        });
    }
    let path = inference::model_path(models_dir, &ec.model);
    let sr_runtime = RuntimeConfig {
        cpu_arena: runtime.sr_cpu_arena,
        ..runtime.clone()
    };
    let session = inference::session(&sr_runtime, &path, runtime.sr_intra_threads).map_err(|source| SrError::Model { field, source })?;
    let (input, batch) = describe_input(&session, &path).map_err(|detail| SrError::Config { field, detail })?;
    let engine = Engine::Onnx {
        session: Mutex::new(session),
        input,
        batch,
        name: ec.model.clone(),
    };
    let probe = Mat::new_rows_cols_with_default(PROBE, PROBE, CV_8UC3, 128.into())?;
    let out = run_batch(&engine, scale, &[&probe]).map_err(|e| match e {
        SrError::Inference(source) => SrError::Model { field, source },
        other => other,
    })?;
    let (w, h) = out.first().map(|m| (m.cols(), m.rows())).unwrap_or((0, 0));
    if w % PROBE != 0 || h != w || w / PROBE != scale as i32 {
        return Err(SrError::Config {
            field,
            detail: format!(
                "{} turns a {PROBE}x{PROBE} image into {w}x{h}: it does not magnify by {scale}",
                path.display()
            ),
        });
    }
    Ok(engine)
}

fn run_batch(engine: &Engine, scale: u32, images: &[&Mat]) -> Result<Vec<Mat>, SrError> {
    match engine {
        Engine::Bicubic => images
            .iter()
            .map(|m| {
                let mut o = Mat::default();
                let s = scale as i32;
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

/// The model's input name and whether its batch dimension is dynamic; `Err` names what is wrong.
fn describe_input(session: &Session, path: &Path) -> Result<(String, bool), String> {
    let input = session
        .inputs
        .first()
        .ok_or_else(|| format!("{}: model has no input", path.display()))?;
    let shape = input.input_type.tensor_shape().map(|s| s.to_vec()).unwrap_or_default();
    if shape.len() != 4 || (shape[1] != 3 && shape[1] != -1) {
        return Err(format!(
            "{}: input {:?} has shape {shape:?}, expected [N,3,H,W]",
            path.display(),
            input.name
        ));
    }
    Ok((input.name.clone(), shape[0] == -1))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bicubic_only(scale: u32) -> SrConfig {
        let b = SrEngineConfig {
            engine: "bicubic".into(),
            model: String::new(),
        };
        SrConfig {
            scale,
            x2: b.clone(),
            x3: SrEngineConfig {
                engine: "off".into(),
                model: String::new(),
            },
            x4: b,
            ..Default::default()
        }
    }

    #[test]
    fn bicubic_engines_scale_by_their_key() {
        let sr = SuperResolution::new(&bicubic_only(4), &RuntimeConfig::default(), "").unwrap();
        assert_eq!(sr.scales(), vec![1, 2, 4]);
        let m = Mat::new_rows_cols_with_default(10, 20, CV_8UC3, 50.into()).unwrap();
        let out = sr.upscale(&[m.clone(), m.clone()]).unwrap();
        assert_eq!(out.len(), 2);
        assert_eq!((out[0].cols(), out[0].rows()), (80, 40));
        let out = sr.upscale_by(std::slice::from_ref(&m), 2).unwrap();
        assert_eq!((out[0].cols(), out[0].rows()), (40, 20));
        let out = sr.upscale_by(std::slice::from_ref(&m), 1).unwrap();
        assert_eq!((out[0].cols(), out[0].rows()), (20, 10));
        let e = sr.upscale_by(std::slice::from_ref(&m), 3).unwrap_err().to_string();
        assert!(e.contains("×3 is not offered") && e.contains("×1, ×2, ×4"), "{e}");
    }

    #[test]
    fn engine_and_scale_errors_name_the_field() {
        let rt = RuntimeConfig::default();
        let mut cfg = bicubic_only(4);
        cfg.x2.engine = "lanczos".into();
        let e = SuperResolution::new(&cfg, &rt, "").unwrap_err().to_string();
        assert!(e.starts_with("sr.x2.engine: unknown engine \"lanczos\""), "{e}");
        let mut cfg = bicubic_only(4);
        cfg.x4.engine = "off".into();
        let e = SuperResolution::new(&cfg, &rt, "").unwrap_err().to_string();
        assert!(e.starts_with("sr.scale: 4 is not an offered magnification (offered: 2)"), "{e}");
        let e = SuperResolution::new(&bicubic_only(3), &rt, "").unwrap_err().to_string();
        assert!(e.starts_with("sr.scale: 3 is not"), "{e}");
        let mut cfg = bicubic_only(2);
        cfg.x4 = SrEngineConfig {
            engine: "onnx".into(),
            model: " ".into(),
        };
        let e = SuperResolution::new(&cfg, &rt, "").unwrap_err().to_string();
        assert!(e.starts_with("sr.x4.model: empty"), "{e}");
    }
}
