//! Recorded drives in and out, for replays and the live view: MCAP input (ROS 2 bags and
//! Foxglove recordings, [`mcap_in`]; H.264/H.265 streams decoded by libavcodec, [`video`]), plain
//! drives of two image folders or two video files with a calibration ([`drive`]), and the
//! annotated output channels ([`annotate`]) that both the annotated MCAP file ([`mcap_out`]) and
//! the sidecar's live Foxglove view (`serve::foxglove`) publish.
//!
//! An unrectified pair (raw cameras with distortion or rotation: a ROS `image_raw` topic, a
//! calibration file with K/D/R/T) keeps its images as recorded and its cameras beside them: the
//! decoded frame is rectified here ([`RecordedFrame::frame`], maps built once per camera by
//! `stages::rectify::Rectifiers`), and the request carries the cameras so the sidecar rectifies
//! it alike.
//!
//! Beside `eval`, below it and below `serve`: it knows frames, images, the pipeline's result types
//! and the gRPC request message, nothing of reports or transports.

pub mod annotate;
pub mod drive;
pub mod mcap_in;
pub mod mcap_out;
pub mod ros2;
pub mod video;

use std::sync::Arc;

use crate::frame::camera::StereoCameras;
use crate::frame::{Calibration, DepthMap, Frame, FrameInput};
use crate::image_io::{self, ImageError, PixelFormat};
use crate::proto::v1 as pb;
use crate::stages::rectify::{Rectifiers, RectifyError};

#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("--mcap {path}: {detail}")]
    Open { path: String, detail: String },
    #[error("--mcap {path}: {detail}")]
    Topics { path: String, detail: String },
    #[error("--out-mcap {path}: {detail}")]
    Write { path: String, detail: String },
    #[error(transparent)]
    Image(#[from] ImageError),
    #[error("frame {frame_id}: {source}")]
    Rectify { frame_id: String, source: RectifyError },
}

/// An image as it came: encoded (PNG/JPEG bytes, size from the header) or raw pixels.
#[derive(Debug, Clone)]
pub enum ImageData {
    Encoded {
        data: Vec<u8>,
        width: u32,
        height: u32,
    },
    Raw {
        width: u32,
        height: u32,
        stride: u32,
        format: PixelFormat,
        data: Vec<u8>,
    },
}

impl ImageData {
    pub fn size(&self) -> (u32, u32) {
        match self {
            ImageData::Encoded { width, height, .. } | ImageData::Raw { width, height, .. } => (*width, *height),
        }
    }

    fn message(&self) -> pb::Image {
        pb::Image {
            data: Some(match self {
                ImageData::Encoded { data, .. } => pb::image::Data::Encoded(data.clone()),
                ImageData::Raw {
                    width,
                    height,
                    stride,
                    format,
                    data,
                } => pb::image::Data::Raw(pb::RawImage {
                    width: *width,
                    height: *height,
                    stride: *stride,
                    format: match format {
                        PixelFormat::Bgr8 => pb::PixelFormat::Bgr8,
                        PixelFormat::Rgb8 => pb::PixelFormat::Rgb8,
                        PixelFormat::Gray8 => pb::PixelFormat::Gray8,
                    } as i32,
                    data: data.clone(),
                }),
            }),
        }
    }

    /// Decoded by the same calls the sidecar makes.
    fn decode(&self, field: &'static str, max_dim: u32) -> Result<opencv::core::Mat, ImageError> {
        match self {
            ImageData::Encoded { data, .. } => image_io::decode_image(field, data, max_dim),
            ImageData::Raw {
                width,
                height,
                stride,
                format,
                data,
            } => image_io::raw_image(field, data, *width, *height, *stride, *format, max_dim),
        }
    }
}

/// A depth map in metres (0 = unknown), row-major.
#[derive(Debug, Clone)]
pub struct DepthData {
    pub width: u32,
    pub height: u32,
    pub metres: Vec<f32>,
}

impl DepthData {
    fn le_bytes(&self) -> Vec<u8> {
        self.metres.iter().flat_map(|v| v.to_le_bytes()).collect()
    }
}

/// What completes the left image: the right camera (stereo) or a depth map (RGB-D).
#[derive(Debug, Clone)]
pub enum Second {
    Right(ImageData),
    Depth(DepthData),
}

/// A message as it was recorded (kept for the left image of the annotated output).
#[derive(Debug, Clone, PartialEq)]
pub struct SourceMessage {
    pub topic: String,
    pub schema_name: String,
    pub schema_encoding: String,
    pub schema_data: Vec<u8>,
    pub message_encoding: String,
    pub log_time_ns: u64,
    pub data: Vec<u8>,
}

impl SourceMessage {
    pub fn of(m: &mcap::Message<'_>) -> Self {
        let schema = m.channel.schema.as_ref();
        Self {
            topic: m.channel.topic.clone(),
            schema_name: schema.map_or(String::new(), |s| s.name.clone()),
            schema_encoding: schema.map_or(String::new(), |s| s.encoding.clone()),
            schema_data: schema.map_or(Vec::new(), |s| s.data.to_vec()),
            message_encoding: m.channel.message_encoding.clone(),
            log_time_ns: m.log_time,
            data: m.data.to_vec(),
        }
    }
}

/// One left/right (or left/depth) pair of a recording.
#[derive(Debug, Clone)]
pub struct RecordedFrame {
    /// Position among the pairs handed out (0, 1, …); `frame_id` is it as six digits.
    pub index: usize,
    pub frame_id: String,
    /// The left image's header stamp, nanoseconds.
    pub stamp_ns: i64,
    /// The left message's MCAP log time, nanoseconds.
    pub log_time_ns: u64,
    pub left: ImageData,
    pub second: Second,
    /// The rectified pair's calibration (what the pipeline sees).
    pub calibration: Calibration,
    /// The raw cameras of an unrectified pair: its images are rectified before stereo.
    pub cameras: Option<Arc<StereoCameras>>,
    pub left_message: Option<std::sync::Arc<SourceMessage>>,
}

impl RecordedFrame {
    pub fn is_stereo(&self) -> bool {
        matches!(self.second, Second::Right(_))
    }

    /// The `DetectRequest` of this pair: images as they came (encoded bytes untouched), depth as
    /// raw float32 metres.
    pub fn request(&self, camera_id: &str, options: pb::DetectOptions) -> pb::DetectRequest {
        let c = &self.calibration;
        let (right, depth) = match &self.second {
            Second::Right(r) => (Some(r.message()), None),
            Second::Depth(d) => (
                None,
                Some(pb::Depth {
                    data: Some(pb::depth::Data::RawF32(pb::RawDepth {
                        width: d.width,
                        height: d.height,
                        data: d.le_bytes(),
                    })),
                }),
            ),
        };
        pb::DetectRequest {
            camera_id: camera_id.into(),
            frame_id: self.frame_id.clone(),
            left: Some(self.left.message()),
            right,
            depth,
            calibration: Some(crate::proto::calibration_with_cameras(c, self.cameras.as_deref())),
            options: Some(options),
            // A recorded stamp is not a capture time on the sidecar's clock: a replay is aged from arrival.
            capture_time_unix_ns: 0,
            stream_id: String::new(),
            // The recorded stamp is the sensor's time: the sidecar's tracks measure speeds with it.
            sensor_time_ns: u64::try_from(self.stamp_ns).unwrap_or(0),
        }
    }

    /// The decoded frame, as the sidecar would decode the request: an unrectified pair rectified
    /// (with `camera_id`'s maps).
    pub fn frame(&self, camera_id: &str, max_dim: u32) -> Result<Frame, RecordingError> {
        let left = self.left.decode("left", max_dim)?;
        let input = match &self.second {
            Second::Right(r) => FrameInput::Stereo {
                left,
                right: r.decode("right", max_dim)?,
            },
            Second::Depth(d) => {
                let depth: DepthMap = image_io::raw_depth_f32("depth", &d.le_bytes(), d.width, d.height, max_dim)?;
                FrameInput::Rgbd { left, depth }
            }
        };
        let frame = Frame {
            frame_id: self.frame_id.clone(),
            camera_id: camera_id.into(),
            input,
            calibration: self.calibration,
        };
        match &self.cameras {
            None => Ok(frame),
            Some(c) => Rectifiers::global()
                .get(camera_id, c)
                .and_then(|r| r.rectify_frame(frame))
                .map_err(|source| RecordingError::Rectify {
                    frame_id: self.frame_id.clone(),
                    source,
                }),
        }
    }
}
