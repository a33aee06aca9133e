//! The bodies of farsight's fuzz targets, shared by the cargo-fuzz (libFuzzer) binaries in
//! `fuzz_targets/` and the stable-toolchain harness in `tests/fuzz_stable.rs`.
//!
//! Each body must never panic on any input; where a call succeeds it also checks the promise
//! the caller relies on (sizes within the limit, finite values, error messages naming a field).
#![allow(dead_code)]

use std::collections::HashSet;

use farsight::eval::kitti::{self, KittiCalib};
use farsight::frame::FrameInput;
use farsight::image_io::{self, PixelFormat};
use farsight::pipeline::Mode;
use farsight::proto::v1 as pb;
use farsight::serve::api::grpc::input_from_proto;
use farsight::serve::service::{self, ServeError, ServerConfig};
use opencv::core::MatTraitConst;
use opencv::prelude::MatTraitConstManual;
use prost::Message;

/// The size limit the targets decode under (the server's default is 4096; smaller keeps each
/// execution fast without changing any code path).
pub const MAX_DIM: u32 = 1024;

/// Names every fuzz target answers to, in order.
pub const TARGETS: [&str; 5] = ["image_decode", "raw_input", "kitti_parse", "request", "tracks"];

/// Runs the target called `name` on `data`.
pub fn run(name: &str, data: &[u8]) {
    match name {
        "image_decode" => image_decode(data),
        "raw_input" => raw_input(data),
        "kitti_parse" => kitti_parse(data),
        "request" => request(data),
        "tracks" => tracks(data),
        other => panic!("unknown fuzz target {other}"),
    }
}

/// Frames of boxes, distances and time stamps (any bit patterns: NaN, infinities, huge, negative,
/// time going backwards, image sizes changing) through one tracker: never a panic, never more than
/// `max_tracks` tracks, never a non-finite speed, an id never back once its track ended.
///
/// Layout: per frame a header of 8 bytes (`f32` time, `u16` width, `u8` boxes, `u8` flags), then
/// per box 20 bytes (`f32` x1, y1, x2, y2, distance).
pub fn tracks(data: &[u8]) {
    use farsight::frame::{BBox, Branch, Detection};
    use farsight::stages::track::{FrameGeometry, TrackConfig, Tracker};
    let cfg = TrackConfig {
        max_tracks: 16,
        ..TrackConfig::default()
    };
    let mut tracker = Tracker::new(&cfg);
    let f32_at = |b: &[u8], i: usize| f32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
    let mut rest = data;
    let mut last_seen: std::collections::HashMap<u64, usize> = std::collections::HashMap::new();
    let mut frame = 0usize;
    while rest.len() >= 8 {
        let (t, width, n, flags) = (f32_at(rest, 0), u16::from_le_bytes([rest[4], rest[5]]), rest[6] as usize, rest[7]);
        rest = &rest[8..];
        let mut dets = Vec::new();
        for _ in 0..n {
            if rest.len() < 20 {
                break;
            }
            dets.push(Detection {
                bbox: BBox::new(f32_at(rest, 0), f32_at(rest, 4), f32_at(rest, 8), f32_at(rest, 12)),
                score: 0.5,
                class_id: u32::from(flags & 3),
                class_name: ["car", "truck", "person", "bicycle"][usize::from(flags & 3)].into(),
                distance_m: Some(f32_at(rest, 16)).filter(|_| flags & 4 == 0),
                branch: Branch::Near,
                track: None,
            });
            rest = &rest[20..];
        }
        let geometry = FrameGeometry {
            width: i32::from(width.max(1)),
            height: 376,
            focal_baseline: 386.0,
        };
        let time = (flags & 8 == 0).then_some(f64::from(t));
        match tracker.update(&mut dets, time, geometry) {
            Ok(u) => {
                assert!(u.tracks <= cfg.max_tracks && tracker.len() <= cfg.max_tracks);
                for d in &dets {
                    let Some(s) = d.track else { continue };
                    assert!(s.closing_speed_mps.is_none_or(f32::is_finite), "{s:?}");
                    assert!(s.time_to_contact_s.is_none_or(|t| t.is_finite() && t >= 0.0), "{s:?}");
                    // A track lives at most max_missed_frames without its object: an id not seen
                    // for longer never comes back.
                    if let Some(&last) = last_seen.get(&s.id) {
                        assert!(frame - last <= cfg.max_missed_frames as usize + 1, "id {} came back", s.id);
                    }
                    last_seen.insert(s.id, frame);
                }
                let _ = tracker.predict(tracker.next_time().unwrap_or(0.0));
                let _ = tracker.tracks();
            }
            Err(e) => assert!(e.to_string().contains("time stamp"), "{e}"),
        }
        frame += 1;
    }
}

/// PNG/JPEG bytes through the header check and OpenCV's decoders, as an image and as a depth map.
pub fn image_decode(data: &[u8]) {
    let declared = image_io::sniff_size("left", data);
    if let Ok(m) = image_io::decode_image("left", data, MAX_DIM) {
        let (w, h) = (m.cols() as u32, m.rows() as u32);
        assert!(w > 0 && h > 0 && w <= MAX_DIM && h <= MAX_DIM, "decoded {w}x{h} beyond the limit");
        assert_eq!(m.channels(), 3, "decoded image is not BGR");
        let (dw, dh) = declared.unwrap_or_else(|e| panic!("decoded although the header was refused: {e}"));
        // EXIF orientation may swap the sides of a JPEG.
        assert!((w, h) == (dw, dh) || (w, h) == (dh, dw), "decoded {w}x{h}, header said {dw}x{dh}");
    }
    if let Ok(d) = image_io::decode_depth_png("depth", data, MAX_DIM) {
        let (w, h) = (d.width() as u32, d.height() as u32);
        assert!(w > 0 && h > 0 && w <= MAX_DIM && h <= MAX_DIM, "depth {w}x{h} beyond the limit");
    }
}

/// Raw pixel buffers: `[w lo, w hi, h lo, h hi, stride lo, stride hi, kind, data…]`; with the
/// high bit of `kind` set, the height is taken from the data length so that lengths often fit.
pub fn raw_input(data: &[u8]) {
    if data.len() < 7 {
        return;
    }
    let w = u32::from(u16::from_le_bytes([data[0], data[1]]));
    let mut h = u32::from(u16::from_le_bytes([data[2], data[3]]));
    let stride = u32::from(u16::from_le_bytes([data[4], data[5]]));
    let kind = data[6];
    let rest = &data[7..];
    let format = match kind & 3 {
        0 => PixelFormat::Bgr8,
        1 => PixelFormat::Rgb8,
        2 => PixelFormat::Gray8,
        _ => {
            if kind & 0x80 != 0 && w > 0 {
                h = (rest.len() / (w as usize * 4)) as u32;
            }
            if let Ok(d) = image_io::raw_depth_f32("depth", rest, w, h, MAX_DIM) {
                assert_eq!((d.width() as u32, d.height() as u32), (w, h));
                for v in d.metres.data_typed::<f32>().unwrap_or(&[]) {
                    assert!(v.is_finite() && *v >= 0.0, "raw depth kept {v}");
                }
            }
            return;
        }
    };
    if kind & 0x80 != 0 {
        let row = if stride == 0 {
            w as usize * format.channels()
        } else {
            stride as usize
        };
        if let Some(rows) = rest.len().checked_div(row) {
            h = rows as u32;
        }
    }
    if let Ok(m) = image_io::raw_image("left", rest, w, h, stride, format, MAX_DIM) {
        assert_eq!((m.cols() as u32, m.rows() as u32), (w, h));
        assert_eq!(m.channels(), 3);
    }
}

/// KITTI calibration and label text; a parsed calibration projects a few lidar points taken
/// from the input.
pub fn kitti_parse(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    if let Ok(c) = KittiCalib::parse("fuzz", &text) {
        let cal = c.calibration();
        let _ = cal.validate(1242, 375);
        let points: Vec<[f32; 4]> = data
            .chunks_exact(16)
            .take(64)
            .map(|b| {
                let f = |i: usize| f32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
                [f(0), f(4), f(8), f(12)]
            })
            .chain([[10.0, 0.0, 0.0, 0.0], [30.0, 1.0, -0.5, 0.0]])
            .collect();
        if let Ok(d) = c.project_velodyne(&points, 64, 32) {
            for v in d.metres.data_typed::<f32>().unwrap_or(&[]) {
                assert!(v.is_finite() && *v >= 0.0, "projected depth {v}");
            }
        }
    }
    if let Ok(labels) = kitti::parse_labels("fuzz", &text) {
        for l in labels {
            assert!(l.distance_m().is_finite() || l.location.iter().any(|v| v.abs() > 1e18));
        }
    }
}

/// Field names an INVALID_ARGUMENT message may start with.
const FIELDS: [&str; 8] = [
    "left",
    "right",
    "depth",
    "calibration",
    "camera_id",
    "frame_id",
    "options.",
    "right/depth",
];

/// A protobuf `DetectRequest` through everything the server does before the pipeline: decoding
/// the message, the cheap checks, image/depth decoding and frame validation.
pub fn request(data: &[u8]) {
    let Ok(req) = pb::DetectRequest::decode(data) else {
        return;
    };
    let named = |e: &ServeError| {
        let ServeError::Invalid(m) = e else {
            panic!("bad input gave a non-INVALID_ARGUMENT error: {e:?}");
        };
        assert!(FIELDS.iter().any(|f| m.starts_with(f)), "message names no field: {m}");
        assert!(m.len() < 1024, "message of {} bytes", m.len());
    };
    let mut input = match input_from_proto(req) {
        Ok(i) => i,
        Err(e) => return named(&e),
    };
    let classes: HashSet<String> = ["person", "bicycle", "car", "motorcycle", "bus", "truck"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    if let Err(e) = service::check_request(&mut input, &ServerConfig::default(), Mode::Adaptive, &classes) {
        return named(&e);
    }
    match service::prepare_frame(&input, MAX_DIM) {
        Ok(frame) => {
            assert!(frame.validate(MAX_DIM as i32).is_ok());
            let l = frame.left();
            assert!(l.cols() >= 16 && l.rows() >= 16 && l.cols() <= MAX_DIM as i32 && l.rows() <= MAX_DIM as i32);
            if let FrameInput::Stereo { right, .. } = &frame.input {
                assert_eq!((right.cols(), right.rows()), (l.cols(), l.rows()));
            }
            let c = frame.calibration;
            assert!(c.fx.is_finite() && c.fx > 0.0 && (c.fx * c.baseline_m).is_finite());
        }
        Err(e) => named(&e),
    }
}

// ---- seeds ----

fn png(w: i32, h: i32, typ: i32, value: f64) -> Vec<u8> {
    use opencv::core::{Mat, Scalar, Vector, VectorToVec};
    let m = Mat::new_rows_cols_with_default(h, w, typ, Scalar::all(value)).expect("seed image");
    let mut buf = Vector::<u8>::new();
    opencv::imgcodecs::imencode(".png", &m, &mut buf, &Vector::new()).expect("seed png");
    buf.to_vec()
}

fn jpeg(w: i32, h: i32) -> Vec<u8> {
    use opencv::core::{Mat, Scalar, Vector, VectorToVec, CV_8UC3};
    let m = Mat::new_rows_cols_with_default(h, w, CV_8UC3, Scalar::new(10.0, 120.0, 240.0, 0.0)).expect("seed image");
    let mut buf = Vector::<u8>::new();
    opencv::imgcodecs::imencode(".jpg", &m, &mut buf, &Vector::new()).expect("seed jpeg");
    buf.to_vec()
}

/// A PNG header declaring `w`×`h` with no image data.
fn png_header(w: u32, h: u32) -> Vec<u8> {
    let mut d = b"\x89PNG\r\n\x1a\n\0\0\0\x0dIHDR".to_vec();
    d.extend_from_slice(&w.to_be_bytes());
    d.extend_from_slice(&h.to_be_bytes());
    d.extend_from_slice(&[8, 2, 0, 0, 0, 0, 0, 0, 0]);
    d
}

const CALIB: &str = "P0: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
P2: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
P3: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
R0_rect: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01
Tr_velo_to_cam: 7.533745e-03 -9.999714e-01 -6.166020e-04 -4.069766e-03 1.480249e-02 7.280733e-04 -9.998902e-01 -7.631618e-02 9.998621e-01 7.523790e-03 1.480755e-02 -2.717806e-01
";

const LABEL: &str = "Car 0.00 0 -1.57 599.41 156.40 629.75 189.25 2.85 2.63 12.34 0.47 1.49 69.44 -1.56
Pedestrian 0.00 1 0.30 883.68 144.15 937.35 259.01 1.90 0.42 1.04 5.06 1.43 12.42 0.68
DontCare -1 -1 -10 800.38 163.67 825.45 184.07 -1 -1 -1 -1000 -1000 -1000 -10
";

fn request_bytes(left: pb::Image, right: Option<pb::Image>, depth: Option<pb::Depth>, mode: &str) -> Vec<u8> {
    pb::DetectRequest {
        camera_id: "fuzz".into(),
        frame_id: "1".into(),
        left: Some(left),
        right,
        depth,
        calibration: Some(pb::Calibration {
            fx: 700.0,
            fy: 700.0,
            cx: 16.0,
            cy: 12.0,
            baseline_m: 0.54,
            ..Default::default()
        }),
        options: Some(pb::DetectOptions {
            mode: mode.into(),
            classes: vec!["car".into()],
            min_score: 0.25,
            return_depth: false,
        }),
        capture_time_unix_ns: 0,
        ..Default::default()
    }
    .encode_to_vec()
}

/// Starting inputs for `name`: valid inputs and near misses.
pub fn seeds(name: &str) -> Vec<Vec<u8>> {
    use opencv::core::{CV_16UC1, CV_8UC1, CV_8UC3};
    let colour = png(32, 24, CV_8UC3, 90.0);
    match name {
        "image_decode" => {
            let mut truncated = colour.clone();
            truncated.truncate(colour.len() / 2);
            vec![
                colour.clone(),
                png(17, 16, CV_8UC1, 200.0),
                png(20, 18, CV_16UC1, 5000.0),
                jpeg(24, 16),
                png_header(100_000, 100_000),
                png_header(0, 0),
                truncated,
            ]
        }
        "raw_input" => {
            let mut v = Vec::new();
            for (kind, ch) in [(0u8, 3usize), (1, 3), (2, 1), (3, 4)] {
                let mut d = vec![16, 0, 16, 0, 0, 0, kind];
                d.extend(std::iter::repeat_n(7u8, 16 * 16 * ch));
                v.push(d);
            }
            v.push(vec![20, 0, 0, 0, 64, 0, 0x80, 1, 2, 3]);
            v
        }
        "kitti_parse" => vec![
            CALIB.as_bytes().to_vec(),
            LABEL.as_bytes().to_vec(),
            format!("{CALIB}{LABEL}").into_bytes(),
        ],
        "request" => {
            let enc = |b: Vec<u8>| pb::Image {
                data: Some(pb::image::Data::Encoded(b)),
            };
            let raw = |format: pb::PixelFormat, ch: usize| pb::Image {
                data: Some(pb::image::Data::Raw(pb::RawImage {
                    width: 32,
                    height: 24,
                    stride: 0,
                    format: format as i32,
                    data: vec![50; 32 * 24 * ch],
                })),
            };
            vec![
                request_bytes(enc(colour.clone()), Some(enc(colour.clone())), None, "baseline"),
                request_bytes(raw(pb::PixelFormat::Bgr8, 3), Some(raw(pb::PixelFormat::Gray8, 1)), None, ""),
                request_bytes(
                    raw(pb::PixelFormat::Rgb8, 3),
                    None,
                    Some(pb::Depth {
                        data: Some(pb::depth::Data::RawF32(pb::RawDepth {
                            width: 32,
                            height: 24,
                            data: vec![0x42; 32 * 24 * 4],
                        })),
                    }),
                    "adaptive",
                ),
                request_bytes(
                    enc(jpeg(32, 24)),
                    None,
                    Some(pb::Depth {
                        data: Some(pb::depth::Data::PngU16(png(32, 24, CV_16UC1, 2560.0))),
                    }),
                    "dynamic",
                ),
            ]
        }
        "tracks" => {
            // Two cars moving and closing over five frames, then time going back, a new width,
            // a NaN box, an inverted one and an untimed frame.
            let frame = |t: f32, width: u16, flags: u8, boxes: &[[f32; 5]]| {
                let mut v = t.to_le_bytes().to_vec();
                v.extend(width.to_le_bytes());
                v.extend([boxes.len() as u8, flags]);
                for b in boxes {
                    for x in b {
                        v.extend(x.to_le_bytes());
                    }
                }
                v
            };
            let mut seq = Vec::new();
            for i in 0..5 {
                let x = i as f32 * 4.0;
                seq.extend(frame(
                    i as f32 * 0.1,
                    1241,
                    0,
                    &[
                        [100.0 + x, 180.0, 140.0 + x, 210.0, 30.0 - x],
                        [500.0 - x, 170.0, 520.0 - x, 185.0, 60.0],
                    ],
                ));
            }
            seq.extend(frame(0.05, 1241, 0, &[[100.0, 180.0, 140.0, 210.0, 30.0]]));
            seq.extend(frame(0.2, 640, 4, &[[f32::NAN, 0.0, 1.0, 1.0, 0.0], [10.0, 10.0, 5.0, 5.0, -1.0]]));
            seq.extend(frame(0.0, 640, 8, &[[10.0, 10.0, 50.0, 40.0, 1e30]]));
            vec![seq]
        }
        other => panic!("unknown fuzz target {other}"),
    }
}
