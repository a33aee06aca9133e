//! The channels of an annotated drive, on a Foxglove SDK [`Context`] so that any sink — an MCAP
//! file (`--out-mcap`) or the live WebSocket view (`serve::foxglove`) — gets
//! the same messages:
//!
//! * the left image, as it came (its own topic and schema), or, for the live view, the request's
//!   left image as `foxglove.CompressedImage` / `foxglove.RawImage` on `/farsight/image`;
//! * `/farsight/annotations` (`foxglove.ImageAnnotations`): a box per detection with its label
//!   (class, score, distance; on a stream its track: `#id`, closing speed, time to contact), the SR
//!   tiles in another colour;
//! * `/farsight/detections` (JSON): the frame's API JSON (`output::FrameJson`) with camera and stamp;
//! * `/farsight/decision` (JSON): the adaptive decision and the learner state the frame ran under.
//!
//! Every message of a frame carries the left image's log time; annotations carry its header stamp.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use foxglove::messages::{
    Color, CompressedImage, ImageAnnotations, KeyValuePair, Point2, PointsAnnotation, RawImage, TextAnnotation, Timestamp,
};
use foxglove::{Channel, Context, PartialMetadata, RawChannel, Schema};

use crate::frame::{Branch, Detection, Tile};
use crate::image_io::PixelFormat;
use crate::output::FrameJson;
use crate::pipeline::StageTimings;
use crate::recordings::SourceMessage;
use crate::stages::decision::Decision;

pub const ANNOTATIONS_TOPIC: &str = "/farsight/annotations";
pub const DETECTIONS_TOPIC: &str = "/farsight/detections";
pub const DECISION_TOPIC: &str = "/farsight/decision";
/// The live view's left image (a recording keeps its own topic).
pub const IMAGE_TOPIC: &str = "/farsight/image";

/// JSON Schema of `/farsight/detections` (the API's frame JSON plus camera and stamp).
const DETECTIONS_SCHEMA: &str = r#"{"title":"farsight.Detections","type":"object","properties":{
"camera_id":{"type":"string"},"stamp_ns":{"type":"integer"},"frame":{"type":"string"},"mode":{"type":"string"},
"detections":{"type":"array","items":{"type":"object","properties":{"box":{"type":"array","items":{"type":"number"}},
"score":{"type":"number"},"class":{"type":"string"},"class_id":{"type":"integer"},"distance_m":{"type":["number","null"]},
"branch":{"type":"string"},"track":{"type":"object","properties":{"id":{"type":"integer"},"age":{"type":"integer"},
"hits":{"type":"integer"},"distance_m":{"type":["number","null"]},"closing_speed_mps":{"type":["number","null"]},
"time_to_contact_s":{"type":["number","null"]},"velocity_px_s":{"type":["array","null"],"items":{"type":"number"}}}}}}},
"tiles":{"type":"array","items":{"type":"object","properties":{"box":{"type":"array","items":{"type":"integer"}},"scale":{"type":"integer"}}}},
"timings_ms":{"type":"object"},"forecast":{"type":"boolean"}}}"#;

/// JSON Schema of `/farsight/decision`.
const DECISION_SCHEMA: &str = r#"{"title":"farsight.Decision","type":"object","properties":{
"camera_id":{"type":"string"},"stamp_ns":{"type":"integer"},"frame":{"type":"string"},"mode":{"type":"string"},
"sr_on":{"type":"boolean"},"decision":{"type":["object","null"]},"learner":{"type":["object","null"]}}}"#;

/// Detection boxes (green), forecast boxes (amber), SR tiles (magenta), label text and its backdrop.
const BOX: Color = Color {
    r: 0.1,
    g: 0.9,
    b: 0.2,
    a: 1.0,
};
const FORECAST: Color = Color {
    r: 1.0,
    g: 0.7,
    b: 0.1,
    a: 1.0,
};
const TILE: Color = Color {
    r: 0.9,
    g: 0.2,
    b: 0.9,
    a: 1.0,
};
const TEXT: Color = Color {
    r: 1.0,
    g: 1.0,
    b: 1.0,
    a: 1.0,
};
const TEXT_BG: Color = Color {
    r: 0.0,
    g: 0.0,
    b: 0.0,
    a: 0.6,
};

/// The left image of a frame.
#[derive(Debug, Clone, Copy)]
pub enum LeftImage<'a> {
    /// A recorded message, copied as it came.
    Original(&'a SourceMessage),
    /// PNG or JPEG bytes (the live view's request).
    Encoded(&'a [u8]),
    /// Raw pixels (the live view's request).
    Raw {
        width: u32,
        height: u32,
        stride: u32,
        format: PixelFormat,
        data: &'a [u8],
    },
    /// Nothing to write.
    None,
}

/// One frame's outcome, whatever ran it.
#[derive(Debug, Clone, Copy)]
pub struct Annotated<'a> {
    pub camera_id: &'a str,
    pub frame_id: &'a str,
    pub mode: &'a str,
    /// The left image's header stamp (annotation timestamps), nanoseconds.
    pub stamp_ns: u64,
    /// The log time of every message of the frame, nanoseconds.
    pub log_time_ns: u64,
    pub left: LeftImage<'a>,
    pub detections: &'a [Detection],
    pub tiles: &'a [Tile],
    pub timings: &'a StageTimings,
    pub decision: Option<&'a Decision>,
    /// The learner's state after the frame, where the runner knows it (JSON object).
    pub learner: Option<&'a serde_json::Value>,
    /// A skipped frame answered with its tracks' forecast: the boxes are forecasts (amber,
    /// labelled `forecast`, `"forecast": true` in the JSON).
    pub forecast: bool,
}

/// The channels on one context.
pub struct Channels {
    ctx: Arc<Context>,
    annotations: Channel<ImageAnnotations>,
    detections: Arc<RawChannel>,
    decision: Arc<RawChannel>,
    compressed: Channel<CompressedImage>,
    raw: Channel<RawImage>,
    /// Recorded topics, created on first use with their own schema.
    originals: Mutex<HashMap<String, Arc<RawChannel>>>,
}

impl std::fmt::Debug for Channels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Channels").finish_non_exhaustive()
    }
}

fn json_channel(ctx: &Arc<Context>, topic: &str, name: &str, schema: &'static str) -> Result<Arc<RawChannel>, foxglove::FoxgloveError> {
    ctx.channel_builder(topic)
        .message_encoding("json")
        .schema(Schema::new(name, "jsonschema", schema.as_bytes()))
        .build_raw()
}

fn timestamp(ns: u64) -> Timestamp {
    Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}

fn rect(x1: f64, y1: f64, x2: f64, y2: f64, color: Color, thickness: f64, ts: Timestamp) -> PointsAnnotation {
    PointsAnnotation {
        timestamp: Some(ts),
        r#type: foxglove::messages::points_annotation::Type::LineLoop as i32,
        points: vec![
            Point2 { x: x1, y: y1 },
            Point2 { x: x2, y: y1 },
            Point2 { x: x2, y: y2 },
            Point2 { x: x1, y: y2 },
        ],
        outline_color: Some(color),
        thickness,
        ..Default::default()
    }
}

/// The label of a detection: `car 0.87 42.1 m`; on a stream with its track,
/// `car 0.87 42.1 m #7 closing 28.3 m/s ttc 1.5 s` (the closing speed is negative while the object
/// moves away; the time to contact only while closing).
pub fn label(d: &Detection) -> String {
    let mut s = match d.distance_m {
        Some(z) => format!("{} {:.2} {:.1} m", d.class_name, d.score, z),
        None => format!("{} {:.2}", d.class_name, d.score),
    };
    if let Some(t) = &d.track {
        s.push_str(&format!(" #{}", t.id));
        if let Some(c) = t.closing_speed_mps {
            s.push_str(&format!(" closing {c:.1} m/s"));
        }
        if let Some(ttc) = t.time_to_contact_s {
            s.push_str(&format!(" ttc {ttc:.1} s"));
        }
    }
    s
}

/// The `foxglove.ImageAnnotations` of one frame.
pub fn image_annotations(a: &Annotated<'_>) -> ImageAnnotations {
    let ts = timestamp(a.stamp_ns);
    let mut points = Vec::with_capacity(a.detections.len() + a.tiles.len());
    let mut texts = Vec::with_capacity(a.detections.len());
    for t in a.tiles {
        let (x, y) = (f64::from(t.x), f64::from(t.y));
        points.push(rect(x, y, x + f64::from(t.width), y + f64::from(t.height), TILE, 1.0, ts));
    }
    for d in a.detections {
        let b = &d.bbox;
        let (x1, y1, x2, y2) = (f64::from(b.x1), f64::from(b.y1), f64::from(b.x2), f64::from(b.y2));
        let mut p = rect(x1, y1, x2, y2, if a.forecast { FORECAST } else { BOX }, 2.0, ts);
        p.metadata = vec![
            KeyValuePair {
                key: "class".into(),
                value: d.class_name.clone(),
            },
            KeyValuePair {
                key: "branch".into(),
                value: match d.branch {
                    Branch::Near => "near".into(),
                    Branch::Far => "far".into(),
                },
            },
        ];
        if let Some(t) = &d.track {
            p.metadata.push(KeyValuePair {
                key: "track_id".into(),
                value: t.id.to_string(),
            });
        }
        points.push(p);
        texts.push(TextAnnotation {
            timestamp: Some(ts),
            position: Some(Point2 {
                x: x1,
                y: (y1 - 2.0).max(0.0),
            }),
            text: if a.forecast { format!("forecast {}", label(d)) } else { label(d) },
            font_size: 12.0,
            text_color: Some(TEXT),
            background_color: Some(TEXT_BG),
            ..Default::default()
        });
    }
    let kv = |key: &str, value: &str| KeyValuePair {
        key: key.into(),
        value: value.into(),
    };
    ImageAnnotations {
        timestamp: Some(ts),
        points,
        texts,
        metadata: vec![kv("camera_id", a.camera_id), kv("frame_id", a.frame_id), kv("mode", a.mode)],
        ..Default::default()
    }
}

/// The learner state a frame ran under, from its decision record (phase, θ, far distance).
pub fn learner_from_decision(d: &Decision) -> serde_json::Value {
    serde_json::json!({"phase": d.phase, "threshold": d.threshold, "far_distance_m": d.far_distance_m})
}

/// `png` or `jpeg` from the bytes' magic.
fn format_of(data: &[u8]) -> &'static str {
    if data.starts_with(&[0x89, b'P', b'N', b'G']) {
        "png"
    } else {
        "jpeg"
    }
}

impl Channels {
    /// The channels on `ctx` (created once; sinks on the context see them at once).
    pub fn new(ctx: &Arc<Context>) -> Result<Self, foxglove::FoxgloveError> {
        Ok(Self {
            annotations: ctx.channel_builder(ANNOTATIONS_TOPIC).build(),
            detections: json_channel(ctx, DETECTIONS_TOPIC, "farsight.Detections", DETECTIONS_SCHEMA)?,
            decision: json_channel(ctx, DECISION_TOPIC, "farsight.Decision", DECISION_SCHEMA)?,
            compressed: ctx.channel_builder(IMAGE_TOPIC).build(),
            raw: ctx.channel_builder(format!("{IMAGE_TOPIC}/raw")).build(),
            originals: Mutex::new(HashMap::new()),
            ctx: ctx.clone(),
        })
    }

    fn original(&self, m: &SourceMessage) -> Result<Arc<RawChannel>, foxglove::FoxgloveError> {
        let mut map = self.originals.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(c) = map.get(&m.topic) {
            return Ok(c.clone());
        }
        let mut b = self
            .ctx
            .channel_builder(m.topic.as_str())
            .message_encoding(m.message_encoding.as_str());
        if !m.schema_name.is_empty() {
            b = b.schema(Schema::new(
                m.schema_name.as_str(),
                m.schema_encoding.as_str(),
                m.schema_data.clone(),
            ));
        }
        let c = b.build_raw()?;
        map.insert(m.topic.clone(), c.clone());
        Ok(c)
    }

    /// Logs one frame on every channel. Serialising is skipped for channels no sink wants.
    pub fn publish(&self, a: &Annotated<'_>) -> Result<(), foxglove::FoxgloveError> {
        let meta = || PartialMetadata {
            log_time: Some(a.log_time_ns),
        };
        match a.left {
            LeftImage::Original(m) => self.original(m)?.log_with_meta(&m.data, meta()),
            LeftImage::Encoded(data) if self.compressed.has_sinks() => self.compressed.log_with_meta(
                &CompressedImage {
                    timestamp: Some(timestamp(a.stamp_ns)),
                    frame_id: a.camera_id.into(),
                    data: data.to_vec().into(),
                    format: format_of(data).into(),
                },
                meta(),
            ),
            LeftImage::Raw {
                width,
                height,
                stride,
                format,
                data,
            } if self.raw.has_sinks() => self.raw.log_with_meta(
                &RawImage {
                    timestamp: Some(timestamp(a.stamp_ns)),
                    frame_id: a.camera_id.into(),
                    width,
                    height,
                    encoding: match format {
                        PixelFormat::Bgr8 => "bgr8",
                        PixelFormat::Rgb8 => "rgb8",
                        PixelFormat::Gray8 => "mono8",
                    }
                    .into(),
                    step: stride,
                    data: data.to_vec().into(),
                },
                meta(),
            ),
            _ => {}
        }
        if self.annotations.has_sinks() {
            self.annotations.log_with_meta(&image_annotations(a), meta());
        }
        if self.detections.has_sinks() {
            let json = FrameJson::from_parts(a.frame_id, a.mode, a.detections, a.tiles, a.timings, None);
            let mut v = serde_json::to_value(&json).map_err(|e| foxglove::FoxgloveError::ValueError(e.to_string()))?;
            if let Some(o) = v.as_object_mut() {
                o.insert("camera_id".into(), a.camera_id.into());
                o.insert("stamp_ns".into(), a.stamp_ns.into());
                o.insert("forecast".into(), a.forecast.into());
            }
            self.detections.log_with_meta(v.to_string().as_bytes(), meta());
        }
        if self.decision.has_sinks() {
            let v = serde_json::json!({
                "camera_id": a.camera_id, "stamp_ns": a.stamp_ns, "frame": a.frame_id, "mode": a.mode,
                "sr_on": !a.tiles.is_empty(), "decision": a.decision, "learner": a.learner,
            });
            self.decision.log_with_meta(v.to_string().as_bytes(), meta());
        }
        Ok(())
    }
}
