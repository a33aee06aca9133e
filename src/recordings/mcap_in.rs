//! Recorded drives from MCAP files: ROS 2 bags (`sensor_msgs/msg/CompressedImage`, `Image`,
//! `CameraInfo`; CDR) and Foxglove recordings (`foxglove.CompressedImage`, `RawImage`,
//! `CompressedVideo`, `CameraCalibration`; protobuf), read with the `mcap` crate.
//!
//! [`Recording::open`] chooses the topics (given, or the image topics whose names hold `left` and
//! `right` with the calibration topic beside each); [`Recording::for_each`] reads the file once in
//! order and hands out left/right (or left/depth) pairs whose header stamps lie within the sync
//! tolerance. Each image takes the calibration of its own camera whose stamp is nearest its own
//! within the tolerance, whichever of the two messages came first in the file (as ROS
//! `message_filters` pairs them): a pair waits until both calibrations are there, or until a
//! calibration topic has moved past the pair's stamp (then the latest calibration stamped before the
//! image serves: a camera that publishes its calibration once, or at another rate), or until
//! [`MAX_WAITING_PAIRS`] pairs wait. What cannot be paired or decoded is skipped and counted
//! ([`Skips`]), never fatal; a truncated file gives the frames before the cut.
//!
//! The pipeline's calibration comes from the cameras' projections `P`. Where the images are the
//! cameras' raw ones — an `image_raw` topic (ROS's name for the unrectified, distorted image) whose
//! calibrations have a distortion `D`, a rectifying rotation `R` or intrinsics `K` other than
//! `P`'s, or `--rectify yes` — the pair carries both cameras (`RecordedFrame::cameras`) and is
//! rectified before stereo with OpenCV's `initUndistortRectifyMap`/`remap` (`--rectify no`
//! takes every image as rectified).

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use prost::Message as _;

use crate::calibration::RectifyMode;
use crate::frame::camera::{CameraModel, DistortionModel, StereoCameras};
use crate::frame::Calibration;
use crate::image_io::{self, PixelFormat};
use crate::recordings::ros2;
use crate::recordings::video::VideoDecoder;
use crate::recordings::{DepthData, ImageData, RecordedFrame, RecordingError, Second, SourceMessage};

/// How a recording is read (`farsight replay/eval --mcap`).
#[derive(Debug, Clone)]
pub struct McapOptions {
    pub left_topic: Option<String>,
    pub right_topic: Option<String>,
    pub left_info_topic: Option<String>,
    pub right_info_topic: Option<String>,
    /// A depth image topic (`32FC1` metres, `16UC1` millimetres): RGB-D input instead of a right camera.
    pub depth_topic: Option<String>,
    /// Left and right (or depth) header stamps further apart than this are not a pair, milliseconds.
    pub sync_tolerance_ms: f64,
    /// RGB-D only: the depth sensor's baseline, metres (fusion's distance-error model needs f·b).
    pub depth_baseline_m: Option<f64>,
    /// Largest accepted image side.
    pub max_dim: u32,
    /// Whether raw pairs are rectified (`auto`: `image_raw` topics whose cameras need it).
    pub rectify: RectifyMode,
}

impl Default for McapOptions {
    fn default() -> Self {
        Self {
            left_topic: None,
            right_topic: None,
            left_info_topic: None,
            right_info_topic: None,
            depth_topic: None,
            sync_tolerance_ms: 5.0,
            depth_baseline_m: None,
            max_dim: 4096,
            rectify: RectifyMode::Auto,
        }
    }
}

/// What a channel carries, by schema name and message encoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    RosCompressedImage,
    RosImage,
    RosCameraInfo,
    FoxgloveCompressedImage,
    FoxgloveRawImage,
    FoxgloveCompressedVideo,
    FoxgloveCalibration,
}

impl Kind {
    fn of(schema: &str, encoding: &str) -> Option<Kind> {
        Some(match (schema, encoding) {
            ("sensor_msgs/msg/CompressedImage", "cdr") => Kind::RosCompressedImage,
            ("sensor_msgs/msg/Image", "cdr") => Kind::RosImage,
            ("sensor_msgs/msg/CameraInfo", "cdr") => Kind::RosCameraInfo,
            ("foxglove.CompressedImage", "protobuf") => Kind::FoxgloveCompressedImage,
            ("foxglove.RawImage", "protobuf") => Kind::FoxgloveRawImage,
            ("foxglove.CompressedVideo", "protobuf") => Kind::FoxgloveCompressedVideo,
            ("foxglove.CameraCalibration", "protobuf") => Kind::FoxgloveCalibration,
            _ => return None,
        })
    }
    fn is_image(self) -> bool {
        !self.is_calibration()
    }
    fn is_calibration(self) -> bool {
        matches!(self, Kind::RosCameraInfo | Kind::FoxgloveCalibration)
    }
    /// `ros2` or `foxglove`, for the report.
    pub fn family(self) -> &'static str {
        match self {
            Kind::RosCompressedImage | Kind::RosImage | Kind::RosCameraInfo => "ros2",
            _ => "foxglove",
        }
    }
}

/// The topics a recording is read from.
#[derive(Debug, Clone, PartialEq)]
pub struct Topics {
    pub left: String,
    pub right: Option<String>,
    pub depth: Option<String>,
    pub left_info: String,
    pub right_info: Option<String>,
}

/// Frames not handed out, by reason; `examples` keeps the first message of each reason.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Skips {
    pub counts: BTreeMap<String, usize>,
    pub examples: BTreeMap<String, String>,
}

impl Skips {
    fn add(&mut self, reason: &str, example: String) {
        *self.counts.entry(reason.to_string()).or_default() += 1;
        self.examples.entry(reason.to_string()).or_insert(example);
    }
    pub fn total(&self) -> usize {
        self.counts.values().sum()
    }
    /// One line per reason: `N × reason (first: …)`.
    pub fn lines(&self) -> Vec<String> {
        self.counts
            .iter()
            .map(|(r, n)| format!("{n} × {r} (first: {})", self.examples.get(r).map_or("", String::as_str)))
            .collect()
    }
}

/// What one pass over a recording gave.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PassSummary {
    pub frames: usize,
    pub skips: Skips,
    /// Set when the file ends early (no end magic, or a record cut off): what was read before it.
    pub truncated: Option<String>,
}

/// An opened recording: its path, chosen topics and how to read it.
#[derive(Debug, Clone)]
pub struct Recording {
    pub path: PathBuf,
    pub topics: Topics,
    pub options: McapOptions,
    kinds: BTreeMap<String, Kind>,
}

fn open_err(path: &Path, detail: impl Into<String>) -> RecordingError {
    RecordingError::Open {
        path: path.display().to_string(),
        detail: detail.into(),
    }
}

/// A read-only map of the file.
fn map(path: &Path) -> Result<memmap2::Mmap, RecordingError> {
    let file = std::fs::File::open(path).map_err(|e| open_err(path, format!("cannot open: {e}")))?;
    // SAFETY: the map is read-only and lives only while this reader runs; a recording changed
    // underneath it by another process may read as garbage (then decoding fails), never as UB
    // for safe code beyond what a file read would give.
    unsafe { memmap2::Mmap::map(&file) }.map_err(|e| open_err(path, format!("cannot map: {e}")))
}

const MAGIC_LEN: usize = 8;

fn ends_with_magic(buf: &[u8]) -> bool {
    buf.len() >= 2 * MAGIC_LEN && buf.ends_with(mcap::MAGIC)
}

/// Every channel of the file with a kind this reader knows: from the summary, else (a file cut
/// short) by reading it through.
fn channels(path: &Path, buf: &[u8]) -> Result<(BTreeMap<String, Kind>, Vec<String>), RecordingError> {
    if !buf.starts_with(mcap::MAGIC) {
        return Err(open_err(path, "not an MCAP file (no MCAP magic at the start)"));
    }
    let mut list: Vec<(String, String, String)> = Vec::new();
    let summary = if ends_with_magic(buf) {
        mcap::read::Summary::read(buf).ok().flatten()
    } else {
        None
    };
    match summary {
        Some(s) => {
            for c in s.channels.values() {
                let schema = c.schema.as_ref().map_or(String::new(), |s| s.name.clone());
                list.push((c.topic.clone(), schema, c.message_encoding.clone()));
            }
        }
        None => {
            let stream = mcap::MessageStream::new_with_options(buf, mcap::read::Options::IgnoreEndMagic.into())
                .map_err(|e| open_err(path, format!("not readable as MCAP: {e}")))?;
            let mut seen = std::collections::HashSet::new();
            for m in stream {
                let Ok(m) = m else { break };
                if seen.insert(m.channel.id) {
                    let schema = m.channel.schema.as_ref().map_or(String::new(), |s| s.name.clone());
                    list.push((m.channel.topic.clone(), schema, m.channel.message_encoding.clone()));
                }
            }
        }
    }
    let mut kinds = BTreeMap::new();
    let mut others = Vec::new();
    for (topic, schema, enc) in list {
        match Kind::of(&schema, &enc) {
            Some(k) => {
                kinds.insert(topic, k);
            }
            None => others.push(format!("{topic} ({schema}, {enc})")),
        }
    }
    others.sort();
    Ok((kinds, others))
}

/// The longest common prefix of two topics, in bytes.
fn common_prefix(a: &str, b: &str) -> usize {
    a.bytes().zip(b.bytes()).take_while(|(x, y)| x == y).count()
}

fn is_depth_topic(topic: &str) -> bool {
    topic.to_ascii_lowercase().contains("depth")
}

/// Chooses the topics: the options' own, else by name (see the module docs).
pub fn choose_topics(path: &Path, kinds: &BTreeMap<String, Kind>, others: &[String], o: &McapOptions) -> Result<Topics, RecordingError> {
    let err = |detail: String| RecordingError::Topics {
        path: path.display().to_string(),
        detail,
    };
    let listing = || {
        let mut all: Vec<String> = kinds.iter().map(|(t, k)| format!("{t} ({k:?})")).collect();
        all.extend(others.iter().cloned());
        if all.is_empty() {
            "none".to_string()
        } else {
            all.join(", ")
        }
    };
    let check = |flag: &str, topic: &str, want_image: bool| -> Result<String, RecordingError> {
        match kinds.get(topic) {
            Some(k) if k.is_image() == want_image => Ok(topic.to_string()),
            Some(k) => Err(err(format!(
                "{flag} {topic}: is a {k:?} topic, not {}",
                if want_image { "an image" } else { "a calibration" }
            ))),
            None => Err(err(format!(
                "{flag} {topic}: no such image or calibration topic; the file has {}",
                listing()
            ))),
        }
    };
    let images: Vec<&String> = kinds
        .iter()
        .filter(|(t, k)| k.is_image() && !is_depth_topic(t))
        .map(|(t, _)| t)
        .collect();
    let pick = |word: &str| -> Result<Option<String>, RecordingError> {
        let hits: Vec<&&String> = images.iter().filter(|t| t.to_ascii_lowercase().contains(word)).collect();
        match hits.as_slice() {
            [] => Ok(None),
            [one] => Ok(Some((**one).clone())),
            many => Err(err(format!(
                "several image topics hold {word:?}: {}; choose one with --{word}-topic",
                many.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ")
            ))),
        }
    };
    let depth = match &o.depth_topic {
        Some(t) => Some(check("--depth-topic", t, true)?),
        None => None,
    };
    let right = match &o.right_topic {
        Some(t) => Some(check("--right-topic", t, true)?),
        None if depth.is_some() => None,
        None => pick("right")?,
    };
    let left = match &o.left_topic {
        Some(t) => check("--left-topic", t, true)?,
        None => match pick("left")? {
            Some(t) => t,
            None if images.len() == 1 => images[0].clone(),
            None => {
                return Err(err(format!(
                    "no image topic holds \"left\"; choose one with --left-topic; the file has {}",
                    listing()
                )))
            }
        },
    };
    // A lone camera: a depth topic beside it makes RGB-D input.
    let depth = match (&right, depth) {
        (None, None) => {
            let found: Vec<&String> = kinds
                .iter()
                .filter(|(t, k)| **k == Kind::RosImage && is_depth_topic(t))
                .map(|(t, _)| t)
                .collect();
            match found.as_slice() {
                [one] => Some((*one).clone()),
                _ => {
                    return Err(err(format!(
                        "only one camera: {left} has no right camera beside it (an image topic holding \"right\", or --right-topic) and no depth topic (--depth-topic); the file has {}",
                        listing()
                    )))
                }
            }
        }
        (_, d) => d,
    };
    if right.as_deref() == Some(left.as_str()) {
        return Err(err(format!("left and right are the same topic {left}")));
    }
    let calibrations: Vec<&String> = kinds.iter().filter(|(_, k)| k.is_calibration()).map(|(t, _)| t).collect();
    let beside = |image: &str, flag: &str| -> Result<String, RecordingError> {
        let mut best: Vec<(usize, &String)> = calibrations.iter().map(|c| (common_prefix(c, image), *c)).collect();
        best.sort_by_key(|b| std::cmp::Reverse(b.0));
        match best.as_slice() {
            [] => Err(err(format!(
                "no calibration topic (sensor_msgs/msg/CameraInfo or foxglove.CameraCalibration) for {image}; the file has {}",
                listing()
            ))),
            [(n, one), rest @ ..] if rest.first().is_none_or(|(m, _)| m < n) => Ok((*one).clone()),
            _ => Err(err(format!(
                "cannot tell which calibration topic belongs to {image} ({}); choose with {flag}",
                calibrations.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ")
            ))),
        }
    };
    let left_info = match &o.left_info_topic {
        Some(t) => check("--left-info-topic", t, false)?,
        None => beside(&left, "--left-info-topic")?,
    };
    let right_info = match (&o.right_info_topic, &right) {
        (Some(t), _) => Some(check("--right-info-topic", t, false)?),
        (None, Some(r)) => Some(beside(r, "--right-info-topic")?),
        (None, None) => None,
    };
    if right_info.as_deref() == Some(left_info.as_str()) {
        return Err(err(format!(
            "left and right would share the calibration topic {left_info}; give --left-info-topic and --right-info-topic"
        )));
    }
    if depth.is_some() && right.is_none() && o.depth_baseline_m.is_none() {
        return Err(err(
            "RGB-D input needs --depth-baseline-m (the depth sensor's baseline, metres: fusion's distance-error model uses f·b)".into(),
        ));
    }
    Ok(Topics {
        left,
        right,
        depth,
        left_info,
        right_info,
    })
}

/// A camera's intrinsics and `P[0,3]` from its latest calibration message, and the raw camera
/// it describes (or why it describes none: needed only to rectify).
#[derive(Debug, Clone)]
struct Intrinsics {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    tx: f64,
    raw: Result<CameraModel, String>,
}

/// The fields of a `CameraInfo` / `CameraCalibration` message.
struct Info<'a> {
    width: u32,
    height: u32,
    distortion_model: &'a str,
    d: &'a [f64],
    k: &'a [f64],
    r: &'a [f64],
    p: &'a [f64],
}

/// The [`Info`] of a message with `CameraInfo`'s field names (ROS `CameraInfo`, Foxglove
/// `CameraCalibration`: the same fields in two types).
macro_rules! info_of {
    ($m:expr) => {
        Info {
            width: $m.width,
            height: $m.height,
            distortion_model: &$m.distortion_model,
            d: &$m.d,
            k: &$m.k,
            r: &$m.r,
            p: &$m.p,
        }
    };
}

fn raw_camera(m: &Info<'_>) -> Result<CameraModel, String> {
    let arr = |name: &str, v: &[f64]| -> Result<[f64; 9], String> {
        <[f64; 9]>::try_from(v).map_err(|_| format!("{name} has {} values, expected 9", v.len()))
    };
    let mut p = [0.0; 12];
    p.copy_from_slice(&m.p[..12]);
    Ok(CameraModel {
        width: m.width,
        height: m.height,
        k: arr("K", m.k)?,
        model: DistortionModel::parse("distortion_model", m.distortion_model).map_err(|e| e.to_string())?,
        d: m.d.to_vec(),
        r: if m.r.is_empty() {
            [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        } else {
            arr("R", m.r)?
        },
        p,
    })
}

fn intrinsics(m: &Info<'_>) -> Result<Intrinsics, String> {
    let p = m.p;
    if p.len() != 12 {
        return Err(format!("P has {} values, expected 12", p.len()));
    }
    if p.iter().all(|v| *v == 0.0) {
        return Err("P is all zero (an uncalibrated camera)".into());
    }
    if p.iter().any(|v| !v.is_finite()) {
        return Err("P has non-finite values".into());
    }
    Ok(Intrinsics {
        fx: p[0],
        fy: p[5],
        cx: p[2],
        cy: p[6],
        tx: p[3],
        raw: raw_camera(m),
    })
}

/// A pair's calibration, and its raw cameras when it is rectified before stereo.
type PairCalibration = (Calibration, Option<Arc<StereoCameras>>);

/// Pairs that may wait for their calibration at once; beyond, the oldest takes the latest
/// calibration stamped before it.
pub const MAX_WAITING_PAIRS: usize = 8;

/// Calibration messages kept per topic for pairing.
const CALIBRATION_HISTORY: usize = 64;

/// The latest calibration messages of one topic: stamp (`None` where the message could not be
/// read) and intrinsics, in file order.
#[derive(Default)]
struct Calibrations {
    entries: VecDeque<(Option<i64>, Result<Intrinsics, String>)>,
    newest: Option<i64>,
}

/// What [`Calibrations::pick`] found for an image.
enum Pick<'a> {
    /// One within the tolerance may still come.
    Wait,
    Found(&'a Result<Intrinsics, String>),
    /// None within the tolerance, none before the image.
    Missing,
}

impl Calibrations {
    fn push(&mut self, stamp: Option<i64>, c: Result<Intrinsics, String>) {
        if self.entries.len() >= CALIBRATION_HISTORY {
            self.entries.pop_front();
        }
        self.entries.push_back((stamp, c));
        if let Some(t) = stamp {
            self.newest = Some(self.newest.map_or(t, |n| n.max(t)));
        }
    }

    /// The calibration for an image stamped `stamp`: the nearest within `tol` (the newest of
    /// equals); else, once the topic moved past `stamp + tol` (or `force`), the latest received
    /// with a stamp not after the image.
    fn pick(&self, stamp: i64, tol: i64, force: bool) -> Pick<'_> {
        let near = self
            .entries
            .iter()
            .rev()
            .filter_map(|(t, c)| t.map(|t| (t.abs_diff(stamp), c)))
            .filter(|(d, _)| *d <= tol.unsigned_abs())
            .min_by_key(|(d, _)| *d);
        if let Some((_, c)) = near {
            return Pick::Found(c);
        }
        if !force && self.newest.is_none_or(|n| n <= stamp.saturating_add(tol)) {
            return Pick::Wait;
        }
        match self.entries.iter().rev().find(|(t, _)| t.is_none_or(|t| t <= stamp)) {
            Some((_, c)) => Pick::Found(c),
            None => Pick::Missing,
        }
    }
}

/// An image or depth message decoded far enough to pair and send.
struct Item {
    stamp_ns: i64,
    log_time_ns: u64,
    data: Payload,
    message: Option<Arc<SourceMessage>>,
}

enum Payload {
    Image(ImageData),
    Depth(DepthData),
}

/// A decoded payload, or why the message is skipped (the skip reason and its detail).
type Decoded = Result<Payload, (&'static str, String)>;

/// A video packet waiting for its frame: its log time and the message to copy into the output.
type Pending = (u64, Option<Arc<SourceMessage>>);

fn ros_time(t: ros2::Time) -> i64 {
    t.nanos()
}

fn fox_time(t: Option<foxglove::messages::Timestamp>, log_time: u64) -> i64 {
    match t {
        Some(t) if t.total_nanos() > 0 => t.total_nanos() as i64,
        _ => log_time as i64,
    }
}

/// An encoded image, its header checked so that a pair is never sent with an image the decoder refuses.
fn encoded(format: &str, data: Vec<u8>) -> Result<ImageData, (&'static str, String)> {
    let f = format.to_ascii_lowercase();
    if f.contains("compresseddepth") {
        return Err((
            "unknown image encoding",
            format!("format {format:?} (compressedDepth is not read; record depth as sensor_msgs/msg/Image)"),
        ));
    }
    if !(f.contains("png") || f.contains("jpeg") || f.contains("jpg")) {
        return Err(("unknown image encoding", format!("format {format:?} (png or jpeg)")));
    }
    match image_io::sniff_size("image", &data) {
        Ok((w, h)) => Ok(ImageData::Encoded { data, width: w, height: h }),
        Err(e) => Err(("undecodable image", e.to_string())),
    }
}

fn raw(encoding: &str, width: u32, height: u32, step: u32, data: Vec<u8>) -> Result<ImageData, (&'static str, String)> {
    let format = match encoding {
        "rgb8" => PixelFormat::Rgb8,
        "bgr8" => PixelFormat::Bgr8,
        "mono8" => PixelFormat::Gray8,
        other => return Err(("unknown image encoding", format!("encoding {other:?} (rgb8, bgr8 or mono8)"))),
    };
    let row = width as usize * format.channels();
    let stride = if step == 0 { row } else { step as usize };
    if width == 0 || height == 0 || stride < row || data.len() < stride * height as usize {
        return Err((
            "undecodable image",
            format!(
                "{width}x{height} {encoding} with step {step} needs {} bytes, has {}",
                stride * height as usize,
                data.len()
            ),
        ));
    }
    Ok(ImageData::Raw {
        width,
        height,
        stride: stride as u32,
        format,
        data,
    })
}

fn depth(img: ros2::Image) -> Result<DepthData, (&'static str, String)> {
    let (w, h) = (img.width as usize, img.height as usize);
    let size = match img.encoding.as_str() {
        "32FC1" => 4,
        "16UC1" | "mono16" => 2,
        other => {
            return Err((
                "unknown depth encoding",
                format!("encoding {other:?} (32FC1 metres or 16UC1 millimetres)"),
            ))
        }
    };
    let stride = if img.step == 0 { w * size } else { img.step as usize };
    if w == 0 || h == 0 || stride < w * size || img.data.len() < stride * h {
        return Err((
            "undecodable depth",
            format!("{w}x{h} {} with step {} has {} bytes", img.encoding, img.step, img.data.len()),
        ));
    }
    let big = img.is_bigendian != 0;
    let mut metres = Vec::with_capacity(w * h);
    for row in img.data.chunks(stride).take(h) {
        for px in row[..w * size].chunks_exact(size) {
            let v = if size == 4 {
                let b = [px[0], px[1], px[2], px[3]];
                if big {
                    f32::from_be_bytes(b)
                } else {
                    f32::from_le_bytes(b)
                }
            } else {
                let b = [px[0], px[1]];
                f32::from(if big { u16::from_be_bytes(b) } else { u16::from_le_bytes(b) }) / 1000.0
            };
            metres.push(if v.is_finite() && v > 0.0 { v } else { 0.0 });
        }
    }
    Ok(DepthData {
        width: img.width,
        height: img.height,
        metres,
    })
}

/// Reading state of one pass.
struct Pass<'a> {
    rec: &'a Recording,
    tolerance_ns: i64,
    left: VecDeque<Item>,
    other: VecDeque<Item>,
    /// Pairs waiting for their calibrations, in order.
    waiting: VecDeque<(Item, Item)>,
    left_cal: Calibrations,
    right_cal: Calibrations,
    decoders: BTreeMap<String, VideoDecoder>,
    /// Packets of a video topic by stamp, until their frame comes out of the decoder.
    packets: BTreeMap<(String, i64), Pending>,
    summary: PassSummary,
}

impl Pass<'_> {
    fn skip(&mut self, reason: &str, topic: &str, detail: String) {
        self.summary.skips.add(reason, format!("{topic}: {detail}"));
    }

    /// Decodes one image-topic message into zero or more items (video may hold frames back).
    fn items(&mut self, kind: Kind, topic: &str, msg: &mcap::Message<'_>, source: Option<Arc<SourceMessage>>) -> Vec<Item> {
        let log_time_ns = msg.log_time;
        let is_depth = self.rec.topics.depth.as_deref() == Some(topic);
        let one = |stamp_ns: i64, r: Decoded| vec![(stamp_ns, r)];
        let decoded: Vec<(i64, Decoded)> = match kind {
            Kind::RosCompressedImage => match ros2::decode::<ros2::CompressedImage>(&msg.data) {
                Ok(m) => one(ros_time(m.header.stamp), encoded(&m.format, m.data).map(Payload::Image)),
                Err(e) => one(0, Err(("malformed message", e))),
            },
            Kind::RosImage => match ros2::decode::<ros2::Image>(&msg.data) {
                Ok(m) if is_depth => one(ros_time(m.header.stamp), depth(m).map(Payload::Depth)),
                Ok(m) => one(
                    ros_time(m.header.stamp),
                    raw(&m.encoding, m.width, m.height, m.step, m.data).map(Payload::Image),
                ),
                Err(e) => one(0, Err(("malformed message", e))),
            },
            Kind::FoxgloveCompressedImage => match foxglove::messages::CompressedImage::decode(msg.data.as_ref()) {
                Ok(m) => one(
                    fox_time(m.timestamp, log_time_ns),
                    encoded(&m.format, m.data.to_vec()).map(Payload::Image),
                ),
                Err(e) => one(0, Err(("malformed message", format!("malformed protobuf: {e}")))),
            },
            Kind::FoxgloveRawImage => match foxglove::messages::RawImage::decode(msg.data.as_ref()) {
                Ok(m) => one(
                    fox_time(m.timestamp, log_time_ns),
                    raw(&m.encoding, m.width, m.height, m.step, m.data.to_vec()).map(Payload::Image),
                ),
                Err(e) => one(0, Err(("malformed message", format!("malformed protobuf: {e}")))),
            },
            Kind::FoxgloveCompressedVideo => return self.video(topic, msg, source),
            Kind::RosCameraInfo | Kind::FoxgloveCalibration => Vec::new(),
        };
        let mut out = Vec::new();
        for (stamp_ns, r) in decoded {
            match r {
                Ok(data) => out.push(Item {
                    stamp_ns,
                    log_time_ns,
                    data,
                    message: source.clone(),
                }),
                Err((reason, detail)) => self.skip(reason, topic, format!("log time {log_time_ns} ns: {detail}")),
            }
        }
        out
    }

    fn video(&mut self, topic: &str, msg: &mcap::Message<'_>, source: Option<Arc<SourceMessage>>) -> Vec<Item> {
        let m = match foxglove::messages::CompressedVideo::decode(msg.data.as_ref()) {
            Ok(m) => m,
            Err(e) => {
                self.skip(
                    "malformed message",
                    topic,
                    format!("log time {} ns: malformed protobuf: {e}", msg.log_time),
                );
                return Vec::new();
            }
        };
        let stamp = fox_time(m.timestamp, msg.log_time);
        if !self.decoders.contains_key(topic) {
            match VideoDecoder::new(topic, &m.format) {
                Ok(d) => {
                    self.decoders.insert(topic.to_string(), d);
                }
                Err(e) => {
                    self.skip("unknown image encoding", topic, e.to_string());
                    return Vec::new();
                }
            }
        }
        self.packets.insert((topic.to_string(), stamp), (msg.log_time, source));
        let frames = match self.decoders.get_mut(topic).map(|d| d.push(&m.data, stamp)) {
            Some(Ok(f)) => f,
            Some(Err(e)) => {
                self.skip("undecodable video packet", topic, e.to_string());
                Vec::new()
            }
            None => Vec::new(),
        };
        self.video_items(topic, frames)
    }

    fn video_items(&mut self, topic: &str, frames: Vec<crate::recordings::video::DecodedFrame>) -> Vec<Item> {
        frames
            .into_iter()
            .map(|f| {
                let (log_time_ns, message) = self.packets.remove(&(topic.to_string(), f.stamp_ns)).unwrap_or((0, None));
                Item {
                    stamp_ns: f.stamp_ns,
                    log_time_ns,
                    data: Payload::Image(ImageData::Raw {
                        width: f.width,
                        height: f.height,
                        stride: f.stride,
                        format: PixelFormat::Bgr8,
                        data: f.bgr,
                    }),
                    message,
                }
            })
            .collect()
    }

    fn calibration(&mut self, kind: Kind, topic: &str, data: &[u8], log_time_ns: u64) {
        let (stamp, parsed) = match kind {
            Kind::RosCameraInfo => match ros2::decode::<ros2::CameraInfo>(data) {
                Ok(m) => (Some(ros_time(m.header.stamp)), intrinsics(&info_of!(m))),
                Err(e) => (None, Err(e)),
            },
            _ => match foxglove::messages::CameraCalibration::decode(data) {
                Ok(m) => (Some(fox_time(m.timestamp, log_time_ns)), intrinsics(&info_of!(m))),
                Err(e) => (None, Err(format!("malformed protobuf: {e}"))),
            },
        };
        if topic == self.rec.topics.left_info {
            self.left_cal.push(stamp, parsed.clone());
        }
        if self.rec.topics.right_info.as_deref() == Some(topic) {
            self.right_cal.push(stamp, parsed);
        }
    }

    /// The calibration of a pair (left image stamped `left_ns`, right `right_ns`), or `None` while
    /// one may still come: `fx, fy, cx, cy` of the left camera; the baseline
    /// `(P_left[0,3] − P_right[0,3]) / fx`, which is ROS's `−P_right[0,3] / P_right[0,0]` where the
    /// left camera's `Tx` is 0 as the ROS stereo convention has it.
    fn pair_calibration(&self, left_ns: i64, right_ns: i64, force: bool) -> Option<Result<PairCalibration, String>> {
        let t = &self.rec.topics;
        let tol = self.tolerance_ns;
        let ms = self.rec.options.sync_tolerance_ms;
        let missing = |topic: &str| format!("no calibration on {topic} before this frame or within {ms} ms after it");
        let left = self.left_cal.pick(left_ns, tol, force);
        let right = t.right_info.as_ref().map(|_| self.right_cal.pick(right_ns, tol, force));
        if matches!(left, Pick::Wait) || matches!(right, Some(Pick::Wait)) {
            return None;
        }
        Some(self.combine(left, right, &missing))
    }

    fn combine(&self, left: Pick<'_>, right: Option<Pick<'_>>, missing: &dyn Fn(&str) -> String) -> Result<PairCalibration, String> {
        let t = &self.rec.topics;
        let left = match left {
            Pick::Wait | Pick::Missing => return Err(missing(&t.left_info)),
            Pick::Found(Err(e)) => return Err(format!("{}: {e}", t.left_info)),
            Pick::Found(Ok(l)) => l,
        };
        let (baseline_m, right) = match (&t.right_info, right) {
            (None, _) | (_, None) => (self.rec.options.depth_baseline_m.unwrap_or(0.0), None),
            (Some(r), Some(Pick::Wait | Pick::Missing)) => return Err(missing(r)),
            (Some(r), Some(Pick::Found(Err(e)))) => return Err(format!("{r}: {e}")),
            (Some(r), Some(Pick::Found(Ok(right)))) => {
                if right.fx <= 0.0 {
                    return Err(format!("{r}: P[0,0] = {} is not a focal length", right.fx));
                }
                let b = (left.tx - right.tx) / right.fx;
                if !(b > 0.0 && b.is_finite()) {
                    return Err(format!(
                        "{r}: baseline −(P_right[0,3] − P_left[0,3]) / fx = {b} m is not positive (is the right camera's Tx = −fx·B set?)"
                    ));
                }
                (b, Some((r, right)))
            }
        };
        let calibration = Calibration {
            fx: left.fx,
            fy: left.fy,
            cx: left.cx,
            cy: left.cy,
            baseline_m,
            cx_right: right.and_then(|(_, r)| Calibration::right_cx(left.cx, r.cx)),
        };
        // The raw cameras, where the images are raw and differ from their rectified ones.
        let cameras = match right {
            Some((r, right)) if self.rec.rectifies_raw() => {
                let l = left.raw.clone().map_err(|e| format!("{}: {e}", t.left_info))?;
                let rr = right.raw.clone().map_err(|e| format!("{r}: {e}"))?;
                let pair = StereoCameras { left: l, right: rr };
                if self.rec.options.rectify == RectifyMode::Yes || pair.needs_remap() {
                    pair.validate().map_err(|e| format!("{} / {r}: cannot rectify: {e}", t.left_info))?;
                    Some(Arc::new(pair))
                } else {
                    None
                }
            }
            _ => None,
        };
        Ok((calibration, cameras))
    }

    /// Queues decoded items on the left queue or on the other camera's (right or depth).
    fn queue(&mut self, is_left: bool, items: impl IntoIterator<Item = Item>) {
        let q = if is_left { &mut self.left } else { &mut self.other };
        q.extend(items);
    }

    /// Pairs the queue fronts while it can; stamps on each topic are taken to rise.
    fn pair(&mut self, emit: &mut dyn FnMut(RecordedFrame) -> bool) -> bool {
        let t = self.rec.topics.clone();
        let other_topic = t.right.clone().or(t.depth.clone()).unwrap_or_default();
        while let (Some(a), Some(b)) = (self.left.front(), self.other.front()) {
            let d = a.stamp_ns - b.stamp_ns;
            if d.abs() <= self.tolerance_ns {
                let (Some(a), Some(b)) = (self.left.pop_front(), self.other.pop_front()) else {
                    break;
                };
                self.waiting.push_back((a, b));
                if !self.release(emit, false) {
                    return false;
                }
            } else if d < 0 {
                let stamp = a.stamp_ns;
                let near = b.stamp_ns;
                self.left.pop_front();
                let ms = self.rec.options.sync_tolerance_ms;
                self.skip(
                    "left image without a partner",
                    &t.left,
                    format!("stamp {stamp} ns has no {other_topic} message within {ms} ms (next at {near} ns)"),
                );
            } else {
                let stamp = b.stamp_ns;
                let near = a.stamp_ns;
                self.other.pop_front();
                let ms = self.rec.options.sync_tolerance_ms;
                self.skip(
                    if t.depth.is_some() {
                        "depth image without a partner"
                    } else {
                        "right image without a partner"
                    },
                    &other_topic,
                    format!("stamp {stamp} ns has no {} message within {ms} ms (next at {near} ns)", t.left),
                );
            }
        }
        true
    }

    /// Hands out the waiting pairs, in order, whose calibrations are decided; `force` (the end of
    /// the file) decides them all. Beyond [`MAX_WAITING_PAIRS`] the oldest is decided at once.
    fn release(&mut self, emit: &mut dyn FnMut(RecordedFrame) -> bool, force: bool) -> bool {
        while let Some((a, b)) = self.waiting.front() {
            let must = force || self.waiting.len() > MAX_WAITING_PAIRS;
            let Some(calibration) = self.pair_calibration(a.stamp_ns, b.stamp_ns, must) else {
                return true;
            };
            let Some((a, b)) = self.waiting.pop_front() else { break };
            if !self.emit_pair(a, b, calibration, emit) {
                return false;
            }
        }
        true
    }

    fn emit_pair(
        &mut self,
        a: Item,
        b: Item,
        calibration: Result<PairCalibration, String>,
        emit: &mut dyn FnMut(RecordedFrame) -> bool,
    ) -> bool {
        let t = self.rec.topics.clone();
        let (calibration, cameras) = match calibration {
            Ok(c) => c,
            Err(e) => {
                self.skip("missing calibration", &t.left, format!("stamp {} ns: {e}", a.stamp_ns));
                return true;
            }
        };
        let Payload::Image(left) = a.data else {
            return true;
        };
        let second = match b.data {
            Payload::Image(r) => Second::Right(r),
            Payload::Depth(d) => Second::Depth(d),
        };
        let (lw, lh) = left.size();
        let (ow, oh) = match &second {
            Second::Right(r) => r.size(),
            Second::Depth(d) => (d.width, d.height),
        };
        if (lw, lh) != (ow, oh) {
            self.skip(
                "size mismatch",
                &t.left,
                format!(
                    "stamp {} ns: left {lw}x{lh}, {} {ow}x{oh}",
                    a.stamp_ns,
                    t.right.as_deref().or(t.depth.as_deref()).unwrap_or("")
                ),
            );
            return true;
        }
        if let Some(c) = cameras.as_deref().filter(|c| c.size() != (lw, lh)) {
            let (cw, ch) = c.size();
            self.skip(
                "size mismatch",
                &t.left,
                format!(
                    "stamp {} ns: images {lw}x{lh}, their calibration ({}) is for {cw}x{ch}",
                    a.stamp_ns, t.left_info
                ),
            );
            return true;
        }
        if lw.max(lh) > self.rec.options.max_dim {
            self.skip(
                "image too large",
                &t.left,
                format!(
                    "stamp {} ns: {lw}x{lh} exceeds limits.max_dim = {}",
                    a.stamp_ns, self.rec.options.max_dim
                ),
            );
            return true;
        }
        let index = self.summary.frames;
        self.summary.frames += 1;
        emit(RecordedFrame {
            index,
            frame_id: format!("{index:06}"),
            stamp_ns: a.stamp_ns,
            log_time_ns: a.log_time_ns,
            left,
            second,
            calibration,
            cameras,
            left_message: a.message,
        })
    }
}

impl Recording {
    /// Opens `path` and chooses its topics.
    pub fn open(path: &Path, options: McapOptions) -> Result<Self, RecordingError> {
        if !(options.sync_tolerance_ms.is_finite() && options.sync_tolerance_ms >= 0.0) {
            return Err(open_err(
                path,
                format!("--sync-tolerance-ms: {} is not a duration", options.sync_tolerance_ms),
            ));
        }
        if let Some(b) = options.depth_baseline_m {
            if !(b.is_finite() && b > 0.0) {
                return Err(open_err(path, format!("--depth-baseline-m: {b} is not a positive length")));
            }
        }
        let buf = map(path)?;
        let (kinds, others) = channels(path, &buf)?;
        let topics = choose_topics(path, &kinds, &others, &options)?;
        if options.rectify == RectifyMode::Yes && topics.right.is_none() {
            return Err(open_err(
                path,
                "--rectify yes: rectifies stereo pairs; this recording is RGB-D (a depth topic)",
            ));
        }
        Ok(Self {
            path: path.to_path_buf(),
            topics,
            options,
            kinds,
        })
    }

    /// `ros2` or `foxglove` (by the left topic's schema).
    pub fn family(&self) -> &'static str {
        self.kinds.get(&self.topics.left).map_or("mcap", |k| k.family())
    }

    /// True for stereo input (a right camera), false for RGB-D.
    pub fn is_stereo(&self) -> bool {
        self.topics.right.is_some()
    }

    /// Whether pairs whose cameras need it are rectified: both topics are `image_raw` ones
    /// (`--rectify auto`), or `--rectify yes`.
    pub fn rectifies_raw(&self) -> bool {
        let raw = |t: &str| t.contains("image_raw");
        match self.options.rectify {
            RectifyMode::Yes => true,
            RectifyMode::No => false,
            RectifyMode::Auto => raw(&self.topics.left) && self.topics.right.as_deref().is_some_and(raw),
        }
    }

    /// Reads the file once, handing each pair to `emit` in order until it returns false.
    pub fn for_each(&self, emit: &mut dyn FnMut(RecordedFrame) -> bool) -> Result<PassSummary, RecordingError> {
        let buf = map(&self.path)?;
        let mut pass = Pass {
            rec: self,
            tolerance_ns: (self.options.sync_tolerance_ms * 1e6).round() as i64,
            left: VecDeque::new(),
            other: VecDeque::new(),
            waiting: VecDeque::new(),
            left_cal: Calibrations::default(),
            right_cal: Calibrations::default(),
            decoders: BTreeMap::new(),
            packets: BTreeMap::new(),
            summary: PassSummary::default(),
        };
        if !ends_with_magic(&buf) {
            pass.summary.truncated = Some(format!(
                "{}: the file is truncated (no MCAP end magic after {} bytes); reading the messages before the cut",
                self.path.display(),
                buf.len()
            ));
        }
        let stream = mcap::MessageStream::new_with_options(&buf, mcap::read::Options::IgnoreEndMagic.into())
            .map_err(|e| open_err(&self.path, format!("not readable as MCAP: {e}")))?;
        let t = self.topics.clone();
        for (read, m) in stream.enumerate() {
            let m = match m {
                Ok(m) => m,
                Err(e) => {
                    pass.summary.truncated = Some(format!(
                        "{}: reading stopped after {read} messages: {e} (a truncated or damaged file); the frames before it are processed",
                        self.path.display()
                    ));
                    break;
                }
            };
            let topic = m.channel.topic.as_str();
            let Some(&kind) = self.kinds.get(topic) else { continue };
            if kind.is_calibration() {
                pass.calibration(kind, topic, &m.data, m.log_time);
                if !pass.release(emit, false) {
                    return Ok(pass.summary);
                }
                continue;
            }
            let is_left = topic == t.left;
            let is_other = t.right.as_deref() == Some(topic) || t.depth.as_deref() == Some(topic);
            if !(is_left || is_other) {
                continue;
            }
            let source = is_left.then(|| Arc::new(SourceMessage::of(&m)));
            let items = pass.items(kind, topic, &m, source);
            pass.queue(is_left, items);
            if !pass.pair(emit) {
                return Ok(pass.summary);
            }
        }
        // Frames still inside the video decoders.
        let topics: Vec<String> = pass.decoders.keys().cloned().collect();
        for topic in topics {
            let frames = match pass.decoders.get_mut(&topic).map(VideoDecoder::finish) {
                Some(Ok(f)) => f,
                Some(Err(e)) => {
                    pass.skip("undecodable video packet", &topic, e.to_string());
                    Vec::new()
                }
                None => Vec::new(),
            };
            let is_left = topic == t.left;
            let items = pass.video_items(&topic, frames);
            pass.queue(is_left, items);
        }
        if !pass.pair(emit) || !pass.release(emit, true) {
            return Ok(pass.summary);
        }
        let ms = self.options.sync_tolerance_ms;
        let other_topic = t.right.clone().or(t.depth.clone()).unwrap_or_default();
        while let Some(a) = pass.left.pop_front() {
            pass.skip(
                "left image without a partner",
                &t.left,
                format!("stamp {} ns has no {other_topic} message within {ms} ms (end of file)", a.stamp_ns),
            );
        }
        while let Some(b) = pass.other.pop_front() {
            pass.skip(
                if t.depth.is_some() {
                    "depth image without a partner"
                } else {
                    "right image without a partner"
                },
                &other_topic,
                format!("stamp {} ns has no {} message within {ms} ms (end of file)", b.stamp_ns, t.left),
            );
        }
        Ok(pass.summary)
    }
}
