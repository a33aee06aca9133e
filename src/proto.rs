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

/// The encoded file descriptor set, for server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/farsight_descriptor.bin"));
