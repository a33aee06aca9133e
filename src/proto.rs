//! Generated protobuf and gRPC code for `proto/farsight/v1/perception.proto`.

#[allow(clippy::all, clippy::pedantic, missing_docs)]
pub mod v1 {
    tonic::include_proto!("farsight.v1");
}

/// A calibration as its message (requests).
impl From<&crate::frame::Calibration> for v1::Calibration {
    fn from(c: &crate::frame::Calibration) -> Self {
        v1::Calibration {
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
            baseline_m: c.baseline_m,
        }
    }
}

/// A calibration message as the pipeline's calibration (checked later by the service).
impl From<v1::Calibration> for crate::frame::Calibration {
    fn from(c: v1::Calibration) -> Self {
        crate::frame::Calibration {
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
            baseline_m: c.baseline_m,
        }
    }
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
        }
    }
}

/// The encoded file descriptor set, for server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/farsight_descriptor.bin"));
