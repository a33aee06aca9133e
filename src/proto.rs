//! Generated protobuf and gRPC code for `proto/farsight/v1/perception.proto`.

#[allow(clippy::all, clippy::pedantic, missing_docs)]
pub mod v1 {
    tonic::include_proto!("farsight.v1");
}

use crate::frame::camera::{CameraError, CameraModel, DistortionModel, StereoCameras};

/// A calibration as its message (requests).
impl From<&crate::frame::Calibration> for v1::Calibration {
    fn from(c: &crate::frame::Calibration) -> Self {
        v1::Calibration {
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
            baseline_m: c.baseline_m,
            cx_right: c.cx_right,
            left_camera: None,
            right_camera: None,
        }
    }
}

/// A calibration message as the pipeline's calibration (checked later by the service; the raw
/// cameras are [`cameras`]').
impl From<v1::Calibration> for crate::frame::Calibration {
    fn from(c: v1::Calibration) -> Self {
        crate::frame::Calibration {
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
            baseline_m: c.baseline_m,
            cx_right: c.cx_right,
        }
    }
}

/// A raw camera as its message.
impl From<&CameraModel> for v1::CameraModel {
    fn from(c: &CameraModel) -> Self {
        v1::CameraModel {
            width: c.width,
            height: c.height,
            distortion_model: c.model.as_str().into(),
            d: c.d.clone(),
            k: c.k.to_vec(),
            r: c.r.to_vec(),
            p: c.p.to_vec(),
        }
    }
}

/// A calibration with the raw cameras of an unrectified pair (requests of `client`, `replay`).
pub fn calibration_with_cameras(c: &crate::frame::Calibration, cameras: Option<&StereoCameras>) -> v1::Calibration {
    v1::Calibration {
        left_camera: cameras.map(|s| v1::CameraModel::from(&s.left)),
        right_camera: cameras.map(|s| v1::CameraModel::from(&s.right)),
        ..v1::Calibration::from(c)
    }
}

fn camera(side: &str, m: &v1::CameraModel) -> Result<CameraModel, CameraError> {
    let field = |f: &str| format!("calibration.{side}_camera.{f}");
    fn arr<const N: usize>(name: String, v: &[f64]) -> Result<[f64; N], CameraError> {
        <[f64; N]>::try_from(v).map_err(|_| CameraError::new(name, format!("{} values, expected {N}", v.len())))
    }
    let c = CameraModel {
        width: m.width,
        height: m.height,
        k: arr::<9>(field("k"), &m.k)?,
        model: DistortionModel::parse(&field("distortion_model"), &m.distortion_model)?,
        d: m.d.clone(),
        r: if m.r.is_empty() {
            [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        } else {
            arr::<9>(field("r"), &m.r)?
        },
        p: arr::<12>(field("p"), &m.p)?,
    };
    Ok(c)
}

/// The raw cameras a calibration message gives (both or neither), checked as a pair; errors
/// name the field (`calibration.left_camera.k: …`). When given, the message's fx..cx_right must
/// be 0 or agree with the cameras' projections.
pub fn cameras(c: &v1::Calibration) -> Result<Option<StereoCameras>, CameraError> {
    let (l, r) = match (&c.left_camera, &c.right_camera) {
        (None, None) => return Ok(None),
        (Some(l), Some(r)) => (camera("left", l)?, camera("right", r)?),
        (Some(_), None) => {
            return Err(CameraError::new(
                "calibration.right_camera",
                "missing (left_camera is given: both or neither)",
            ))
        }
        (None, Some(_)) => {
            return Err(CameraError::new(
                "calibration.left_camera",
                "missing (right_camera is given: both or neither)",
            ))
        }
    };
    let pair = StereoCameras { left: l, right: r };
    pair.validate().map_err(|e| CameraError {
        field: format!("calibration.{}", e.field.replacen('.', "_camera.", 1)),
        ..e
    })?;
    let derived = pair.rectified_calibration();
    let given = [
        ("fx", c.fx, derived.fx),
        ("fy", c.fy, derived.fy),
        ("cx", c.cx, derived.cx),
        ("cy", c.cy, derived.cy),
        ("baseline_m", c.baseline_m, derived.baseline_m),
    ];
    let zero = given.iter().all(|(_, v, _)| *v == 0.0);
    if !zero {
        for (name, v, d) in given {
            if (v - d).abs() > 1e-6 * d.abs().max(1.0) {
                return Err(CameraError::new(
                    format!("calibration.{name}"),
                    format!("{v} disagrees with the cameras' projections ({d}); send 0 or the value of P"),
                ));
            }
        }
    }
    if let (Some(v), Some(d)) = (c.cx_right, derived.cx_right) {
        if (v - d).abs() > 1e-6 * d.abs().max(1.0) {
            return Err(CameraError::new(
                "calibration.cx_right",
                format!("{v} disagrees with right_camera.p[2] = {d}"),
            ));
        }
    }
    Ok(Some(pair))
}

/// A detection's track as its message (responses).
impl From<&crate::frame::TrackState> for v1::Track {
    fn from(t: &crate::frame::TrackState) -> Self {
        v1::Track {
            id: t.id,
            age: t.age,
            hits: t.hits,
            distance_m: t.distance_m,
            closing_speed_mps: t.closing_speed_mps,
            time_to_contact_s: t.time_to_contact_s,
            velocity: t
                .velocity_px_s
                .map(|[cx, cy, width, height]| v1::BoxVelocity { cx, cy, width, height }),
        }
    }
}

/// A track message as the pipeline's track state (replay).
impl From<v1::Track> for crate::frame::TrackState {
    fn from(t: v1::Track) -> Self {
        crate::frame::TrackState {
            id: t.id,
            age: t.age,
            hits: t.hits,
            distance_m: t.distance_m,
            closing_speed_mps: t.closing_speed_mps,
            time_to_contact_s: t.time_to_contact_s,
            velocity_px_s: t.velocity.map(|v| [v.cx, v.cy, v.width, v.height]),
        }
    }
}

/// The encoded file descriptor set, for server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/farsight_descriptor.bin"));
