//! ROS 2 message bodies (CDR, `message_encoding = "cdr"`) as serde types, decoded with the `cdr`
//! crate (the same one the Foxglove SDK decodes ROS 2 images with): `sensor_msgs/msg/CompressedImage`,
//! `sensor_msgs/msg/Image` and `sensor_msgs/msg/CameraInfo`, field for field as their `.msg` files.

use serde::Deserialize;

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// Nanoseconds since the epoch (negative before it).
    pub fn nanos(&self) -> i64 {
        i64::from(self.sec) * 1_000_000_000 + i64::from(self.nanosec)
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `sensor_msgs/msg/CompressedImage`.
#[derive(Debug, Clone, Deserialize)]
pub struct CompressedImage {
    pub header: Header,
    /// `png`, `jpeg`, or image_transport's `rgb8; png compressed bgr8` style.
    pub format: String,
    pub data: Vec<u8>,
}

/// `sensor_msgs/msg/Image`.
#[derive(Debug, Clone, Deserialize)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    pub data: Vec<u8>,
}

/// `sensor_msgs/msg/RegionOfInterest`.
#[derive(Debug, Clone, Deserialize)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

/// `sensor_msgs/msg/CameraInfo`.
#[derive(Debug, Clone, Deserialize)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    /// 3×4 projection matrix, row-major: `[fx' 0 cx' Tx; 0 fy' cy' Ty; 0 0 1 0]`, `Tx = −fx'·B`
    /// for the right camera of a stereo pair.
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: RegionOfInterest,
}

/// Decodes one CDR message body (with its 4-byte encapsulation header).
pub fn decode<T: serde::de::DeserializeOwned>(data: &[u8]) -> Result<T, String> {
    cdr::deserialize::<T>(data).map_err(|e| format!("malformed CDR: {e}"))
}
