//! The bad-input matrix against a running server (gRPC and HTTP over real loopback sockets):
//! every case gets its exact status and a message naming the field; none may panic, hang, or
//! change the learner's state, and the server answers a valid frame afterwards.

mod common;

use std::io::{Read, Write};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use farsight::proto::v1 as pb;
use pb::perception_client::PerceptionClient;
use prost::bytes::{Buf, BufMut};
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};
use tonic::{Code, Status};

/// Panics anywhere in this process (the server runs in it) since the hook was installed.
static PANICS: AtomicUsize = AtomicUsize::new(0);

/// Largest accepted message of the matrix's server.
const LIMIT: usize = 2 << 20;
/// No case may take longer (a hang).
const CASE_TIMEOUT: Duration = Duration::from_secs(60);

// ---- inputs ----

fn encode(ext: &str, m: &opencv::core::Mat) -> Vec<u8> {
    use opencv::core::{Vector, VectorToVec};
    let mut buf = Vector::<u8>::new();
    opencv::imgcodecs::imencode(ext, m, &mut buf, &Vector::new()).unwrap();
    buf.to_vec()
}

fn mat(w: i32, h: i32, typ: i32, v: f64) -> opencv::core::Mat {
    opencv::core::Mat::new_rows_cols_with_default(h, w, typ, opencv::core::Scalar::all(v)).unwrap()
}

fn png(w: i32, h: i32) -> Vec<u8> {
    encode(".png", &mat(w, h, opencv::core::CV_8UC3, 80.0))
}

fn jpeg(w: i32, h: i32) -> Vec<u8> {
    encode(".jpg", &mat(w, h, opencv::core::CV_8UC3, 80.0))
}

fn png16(w: i32, h: i32) -> Vec<u8> {
    encode(".png", &mat(w, h, opencv::core::CV_16UC1, 5120.0))
}

fn png8_gray(w: i32, h: i32) -> Vec<u8> {
    encode(".png", &mat(w, h, opencv::core::CV_8UC1, 80.0))
}

fn crc32(data: &[u8]) -> u32 {
    let mut c = 0xFFFF_FFFFu32;
    for &b in data {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}

fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let mut body = kind.to_vec();
    body.extend_from_slice(data);
    out.extend_from_slice(&body);
    out.extend_from_slice(&crc32(&body).to_be_bytes());
}

/// A zlib stream of `n` zero bytes: fixed-Huffman deflate, one literal and then 258-byte matches
/// at distance 1 (13 bits per 258 bytes).
fn zlib_zeros(n: usize) -> Vec<u8> {
    struct Bits {
        out: Vec<u8>,
        acc: u32,
        len: u32,
    }
    impl Bits {
        fn put(&mut self, v: u32, n: u32) {
            self.acc |= v << self.len;
            self.len += n;
            while self.len >= 8 {
                self.out.push(self.acc as u8);
                self.acc >>= 8;
                self.len -= 8;
            }
        }
        /// Huffman codes go most significant bit first.
        fn code(&mut self, v: u32, n: u32) {
            let rev = (0..n).fold(0, |r, i| r | (((v >> i) & 1) << (n - 1 - i)));
            self.put(rev, n);
        }
    }
    let mut b = Bits {
        out: vec![0x78, 0x01],
        acc: 0,
        len: 0,
    };
    b.put(1, 1); // final block
    b.put(1, 2); // fixed Huffman
    b.code(0x30, 8); // literal 0
    let mut left = n - 1;
    while left >= 258 {
        b.code(0xC5, 8); // length 258 (symbol 285)
        b.code(0, 5); // distance 1
        left -= 258;
    }
    for _ in 0..left {
        b.code(0x30, 8);
    }
    b.code(0, 7); // end of block
    if b.len > 0 {
        b.put(0, 8 - b.len);
    }
    let adler = ((n as u32 % 65521) << 16) | 1;
    b.out.extend_from_slice(&adler.to_be_bytes());
    b.out
}

/// A structurally complete grey PNG (valid CRCs, IDAT, IEND) declaring `w`×`h`, whose IDAT
/// inflates to 1 MiB of zero rows: a decoder that trusted the header would allocate w·h·3 bytes.
fn png_bomb(w: u32, h: u32) -> Vec<u8> {
    let mut d = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = w.to_be_bytes().to_vec();
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 0, 0, 0, 0]);
    chunk(&mut d, b"IHDR", &ihdr);
    chunk(&mut d, b"IDAT", &zlib_zeros(1 << 20));
    chunk(&mut d, b"IEND", &[]);
    d
}

/// A JPEG whose frame header declares `w`×`h` (and nothing else).
fn jpeg_bomb(w: u16, h: u16) -> Vec<u8> {
    let mut d = vec![0xFF, 0xD8, 0xFF, 0xC0, 0x00, 0x11, 8];
    d.extend_from_slice(&h.to_be_bytes());
    d.extend_from_slice(&w.to_be_bytes());
    d.extend_from_slice(&[3, 1, 0x22, 0, 2, 0x11, 1, 3, 0x11, 1, 0xFF, 0xD9]);
    d
}

/// A valid PNG with bytes of its compressed data overwritten (the CRC no longer matches).
fn png_corrupt() -> Vec<u8> {
    let mut d = png(W, H);
    let mid = d.len() / 2;
    for b in &mut d[mid - 8..mid + 8] {
        *b ^= 0x5A;
    }
    d
}

/// A JPEG's headers up to its frame header, then the end marker: no scan at all.
fn jpeg_no_scan() -> Vec<u8> {
    let full = jpeg(W, H);
    let sos = full.windows(2).position(|w| w == [0xFF, 0xDA]).unwrap();
    let mut d = full[..sos].to_vec();
    d.extend_from_slice(&[0xFF, 0xD9]);
    d
}

fn enc(b: Vec<u8>) -> Option<pb::Image> {
    Some(pb::Image {
        data: Some(pb::image::Data::Encoded(b)),
    })
}

fn raw(w: u32, h: u32, stride: u32, format: pb::PixelFormat, len: usize) -> Option<pb::Image> {
    Some(pb::Image {
        data: Some(pb::image::Data::Raw(pb::RawImage {
            width: w,
            height: h,
            stride,
            format: format as i32,
            data: vec![90; len],
        })),
    })
}

const CAMERA: &str = "matrix-cam";
/// The valid frame's size: wider than SGBM's 128-disparity range.
const W: i32 = 160;
const H: i32 = 48;

fn valid() -> pb::DetectRequest {
    pb::DetectRequest {
        camera_id: CAMERA.into(),
        frame_id: "f1".into(),
        left: enc(png(W, H)),
        right: enc(png(W, H)),
        depth: None,
        calibration: Some(pb::Calibration {
            fx: 700.0,
            fy: 700.0,
            cx: 80.0,
            cy: 24.0,
            baseline_m: 0.5,
            ..Default::default()
        }),
        // "" = the server's default, adaptive: every case would reach the learner if it got that far.
        options: Some(pb::DetectOptions::default()),
        capture_time_unix_ns: 0,
        ..Default::default()
    }
}

fn with(f: impl FnOnce(&mut pb::DetectRequest)) -> pb::DetectRequest {
    let mut r = valid();
    f(&mut r);
    r
}

fn cal(f: impl FnOnce(&mut pb::Calibration)) -> pb::DetectRequest {
    with(|r| f(r.calibration.as_mut().unwrap()))
}

/// A raw camera of the valid request's size (plumb_bob distortion), its projection's `Tx`.
fn raw_camera(tx: f64) -> pb::CameraModel {
    pb::CameraModel {
        width: W as u32,
        height: H as u32,
        distortion_model: "plumb_bob".into(),
        d: vec![-0.1, 0.01, 0.0, 0.0, 0.0],
        k: vec![700.0, 0.0, 80.0, 0.0, 700.0, 24.0, 0.0, 0.0, 1.0],
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: vec![700.0, 0.0, 80.0, tx, 0.0, 700.0, 24.0, 0.0, 0.0, 0.0, 1.0, 0.0],
    }
}

/// The valid request with raw cameras (fx..baseline_m zero: taken from the projections), changed by `f`.
fn cameras(f: impl FnOnce(&mut pb::CameraModel, &mut pb::CameraModel)) -> pb::DetectRequest {
    with(|r| {
        let (mut l, mut rr) = (raw_camera(0.0), raw_camera(-350.0));
        f(&mut l, &mut rr);
        r.calibration = Some(pb::Calibration {
            left_camera: Some(l),
            right_camera: Some(rr),
            ..Default::default()
        });
    })
}

fn opt(f: impl FnOnce(&mut pb::DetectOptions)) -> pb::DetectRequest {
    with(|r| f(r.options.as_mut().unwrap()))
}

fn depth_png(b: Vec<u8>) -> Option<pb::Depth> {
    Some(pb::Depth {
        data: Some(pb::depth::Data::PngU16(b)),
    })
}

// ---- raw gRPC (malformed messages) ----

struct RawCodec;
struct RawEncoder;
struct RawDecoder;

impl Encoder for RawEncoder {
    type Item = Vec<u8>;
    type Error = Status;
    fn encode(&mut self, item: Vec<u8>, dst: &mut EncodeBuf<'_>) -> Result<(), Status> {
        dst.put_slice(&item);
        Ok(())
    }
}

impl Decoder for RawDecoder {
    type Item = Vec<u8>;
    type Error = Status;
    fn decode(&mut self, src: &mut DecodeBuf<'_>) -> Result<Option<Vec<u8>>, Status> {
        Ok(Some(src.copy_to_bytes(src.remaining()).to_vec()))
    }
}

impl Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawEncoder;
    type Decoder = RawDecoder;
    fn encoder(&mut self) -> RawEncoder {
        RawEncoder
    }
    fn decoder(&mut self) -> RawDecoder {
        RawDecoder
    }
}

async fn raw_call(url: String, stream: bool, body: Vec<u8>) -> Result<(), Status> {
    let ch = tonic::transport::Channel::from_shared(url).unwrap().connect().await.unwrap();
    let mut g = tonic::client::Grpc::new(ch).max_encoding_message_size(256 << 20);
    g.ready().await.map_err(|e| Status::unknown(e.to_string()))?;
    if stream {
        let path = http::uri::PathAndQuery::from_static("/farsight.v1.Perception/DetectStream");
        let mut s = g
            .streaming(tonic::Request::new(tokio_stream::iter(vec![body])), path, RawCodec)
            .await?
            .into_inner();
        while s.message().await?.is_some() {}
        Ok(())
    } else {
        let path = http::uri::PathAndQuery::from_static("/farsight.v1.Perception/Detect");
        g.unary(tonic::Request::new(body), path, RawCodec).await.map(|_| ())
    }
}

// ---- the cases ----

enum Call {
    Detect(Box<pb::DetectRequest>),
    Stream(Vec<pb::DetectRequest>),
    Raw { stream: bool, body: Vec<u8> },
    GetLearner(String),
    ResetLearner(String),
}

struct Case {
    name: &'static str,
    call: Call,
    code: Code,
    /// The message must contain this (the field it names).
    field: &'static str,
}

fn case(name: &'static str, req: pb::DetectRequest, field: &'static str) -> Case {
    Case {
        name,
        call: Call::Detect(Box::new(req)),
        code: Code::InvalidArgument,
        field,
    }
}

fn grpc_cases() -> Vec<Case> {
    use pb::PixelFormat::{Bgr8, Gray8, Unspecified};
    let (w, h) = (W as u32, H as u32);
    let px = (W * H) as usize;
    let mut truncated_png = png(W, H);
    truncated_png.truncate(truncated_png.len() / 2);
    let mut truncated_jpeg = jpeg(W, H);
    truncated_jpeg.truncate(truncated_jpeg.len() / 2);
    let mut v = vec![
        case("empty request", pb::DetectRequest::default(), "left: missing"),
        case("missing left", with(|r| r.left = None), "left: missing"),
        case("neither right nor depth", with(|r| r.right = None), "right/depth: missing"),
        case("both right and depth", with(|r| r.depth = depth_png(png16(W, H))), "right/depth"),
        case(
            "left image without data",
            with(|r| r.left = Some(pb::Image { data: None })),
            "left: image has neither",
        ),
        case(
            "depth without data",
            with(|r| {
                r.right = None;
                r.depth = Some(pb::Depth { data: None });
            }),
            "depth: neither",
        ),
        case(
            "not an image",
            with(|r| r.left = enc(b"hello, world".to_vec())),
            "left: not a PNG or JPEG",
        ),
        case("empty image bytes", with(|r| r.left = enc(Vec::new())), "left: empty image data"),
        case(
            "undecodable PNG (corrupt data)",
            with(|r| r.left = enc(png_corrupt())),
            "left: image could not be decoded",
        ),
        case(
            "undecodable JPEG (no scan)",
            with(|r| r.left = enc(jpeg_no_scan())),
            "left: image could not be decoded",
        ),
        case(
            "truncated PNG",
            with(|r| r.left = enc(truncated_png)),
            "left: image could not be decoded",
        ),
        case(
            "truncated JPEG",
            with(|r| r.right = enc(truncated_jpeg)),
            "right: image could not be decoded",
        ),
        case(
            "zero-size PNG",
            with(|r| r.left = enc(png_bomb(0, 0))),
            "left: truncated or corrupt PNG header",
        ),
        case(
            "1x1 image",
            with(|r| {
                r.left = enc(png(1, 1));
                r.right = enc(png(1, 1));
            }),
            "left: 1x1 is below the minimum",
        ),
        case(
            "width over the limit (PNG header)",
            with(|r| r.left = enc(png_bomb(4097, 16))),
            "left: declared size 4097x16 exceeds",
        ),
        case(
            "height over the limit (JPEG header)",
            with(|r| r.right = enc(jpeg_bomb(64, 5000))),
            "right: declared size 64x5000 exceeds",
        ),
        case(
            "PNG decompression bomb 60000x60000",
            with(|r| r.left = enc(png_bomb(60_000, 60_000))),
            "left: declared size 60000x60000 exceeds",
        ),
        case(
            "JPEG bomb 65000x65000",
            with(|r| r.left = enc(jpeg_bomb(65_000, 65_000))),
            "left: declared size 65000x65000 exceeds",
        ),
        case(
            "raw width over the limit",
            with(|r| r.left = raw(5000, 20, 0, Bgr8, 5000 * 20 * 3)),
            "left: declared size 5000x20 exceeds",
        ),
        case(
            "raw height over the limit",
            with(|r| r.right = raw(20, 5000, 0, Bgr8, 5000 * 20 * 3)),
            "right: declared size 20x5000 exceeds",
        ),
        case(
            "raw length != stride*height",
            with(|r| r.left = raw(w, h, 0, Bgr8, px * 3 - 1)),
            "left: raw image data length",
        ),
        case(
            "raw stride < width*channels",
            with(|r| r.left = raw(w, h, 400, Bgr8, 400 * 48)),
            "left: raw image stride 400",
        ),
        case(
            "raw zero size",
            with(|r| r.left = raw(0, h, 0, Bgr8, 0)),
            "left: raw image has zero size",
        ),
        case(
            "raw format unspecified",
            with(|r| r.left = raw(w, h, 0, Unspecified, px * 3)),
            "left.raw.format: unspecified",
        ),
        case(
            "left/right size mismatch",
            with(|r| r.right = enc(png(150, 48))),
            "right: size 150x48 differs from left 160x48",
        ),
        case(
            "grey vs colour raw pair",
            with(|r| {
                r.left = raw(w, h, 0, Gray8, px);
                r.right = raw(w, h, 0, Bgr8, px * 3);
            }),
            "right.raw.format: grey and colour",
        ),
        case(
            "stereo pair narrower than the disparity range",
            with(|r| {
                // Used to abort the whole process inside OpenCV's SGBM. The automatic disparity
                // range shrinks to the width, down to 16 disparities: 17 px at least.
                r.left = enc(png(16, 48));
                r.right = enc(png(16, 48));
                r.calibration.as_mut().unwrap().cx = 8.0;
            }),
            "left: a stereo pair must be at least 17 px wide",
        ),
        case(
            "depth map wrong size",
            with(|r| {
                r.right = None;
                r.depth = depth_png(png16(32, 24));
            }),
            "depth: size 32x24 differs from left 160x48",
        ),
        case(
            "depth PNG is 8-bit",
            with(|r| {
                r.right = None;
                r.depth = depth_png(png8_gray(W, H));
            }),
            "depth: depth map must be a 16-bit",
        ),
        case(
            "raw depth length wrong",
            with(|r| {
                r.right = None;
                r.depth = Some(pb::Depth {
                    data: Some(pb::depth::Data::RawF32(pb::RawDepth {
                        width: w,
                        height: h,
                        data: vec![0; px * 4 - 2],
                    })),
                });
            }),
            "depth: raw image float32 data length",
        ),
        case("calibration missing", with(|r| r.calibration = None), "calibration: missing"),
        case("fx NaN", cal(|c| c.fx = f64::NAN), "calibration.fx: must be finite and > 0"),
        case("fy +inf", cal(|c| c.fy = f64::INFINITY), "calibration.fy: must be finite and > 0"),
        case("fx 0", cal(|c| c.fx = 0.0), "calibration.fx: must be finite and > 0"),
        case("fx negative", cal(|c| c.fx = -700.0), "calibration.fx: must be finite and > 0"),
        case(
            "baseline negative",
            cal(|c| c.baseline_m = -0.5),
            "calibration.baseline_m: must be finite and > 0",
        ),
        case(
            "baseline NaN",
            cal(|c| c.baseline_m = f64::NAN),
            "calibration.baseline_m: must be finite and > 0",
        ),
        case(
            "baseline 0",
            cal(|c| c.baseline_m = 0.0),
            "calibration.baseline_m: must be finite and > 0",
        ),
        case(
            "cx -inf",
            cal(|c| c.cx = f64::NEG_INFINITY),
            "calibration.cx: must be finite and > 0",
        ),
        case(
            "cx outside the image",
            cal(|c| c.cx = 500.0),
            "calibration.cx: 500 lies outside the image (0..160)",
        ),
        case(
            "cy outside the image",
            cal(|c| c.cy = 48.0),
            "calibration.cy: 48 lies outside the image",
        ),
        case(
            "absurd focal length 1e300",
            cal(|c| c.fx = 1e300),
            "calibration.fx: 1e300 is not a plausible value",
        ),
        case(
            "absurd baseline 1e6 m",
            cal(|c| c.baseline_m = 1e6),
            "calibration.baseline_m: 1e6 is not a plausible value",
        ),
        case(
            "cx_right NaN",
            cal(|c| c.cx_right = Some(f64::NAN)),
            "calibration.cx_right: must be finite",
        ),
        case(
            "cx_right beyond the image width from cx",
            cal(|c| c.cx_right = Some(400.0)),
            "calibration.cx_right: 400 is not within the image width 160",
        ),
        case(
            "left camera without the right one",
            cal(|c| c.left_camera = Some(raw_camera(0.0))),
            "calibration.right_camera: missing",
        ),
        case(
            "camera K of 8 values",
            cameras(|l, _| l.k.truncate(8)),
            "calibration.left_camera.k: 8 values, expected 9",
        ),
        case(
            "unknown distortion model",
            cameras(|l, _| l.distortion_model = "kannala_brandt8".into()),
            "calibration.left_camera.distortion_model: unknown distortion model \"kannala_brandt8\"",
        ),
        case(
            "singular camera K",
            cameras(|_, r| r.k = vec![0.0; 9]),
            "calibration.right_camera.K: is singular",
        ),
        case(
            "three distortion coefficients",
            cameras(|l, _| l.d = vec![0.1, 0.0, 0.0]),
            "calibration.left_camera.D: 3 coefficients",
        ),
        case(
            "zero baseline in the projections",
            cameras(|_, r| r.p[3] = 0.0),
            "calibration.right_camera.P: baseline",
        ),
        case(
            "rows of the rectified pair differ",
            cameras(|_, r| r.p[6] = 30.0),
            "calibration.right_camera.P: cy'",
        ),
        case(
            "cameras of two sizes",
            cameras(|_, r| r.width = 161),
            "calibration.right_camera.size: 161x48 differs",
        ),
        case(
            "camera size differs from the images",
            cameras(|l, r| {
                l.width = 200;
                r.width = 200;
            }),
            "calibration: left: image 160x48 differs from the calibration's 200x48",
        ),
        case(
            "fx disagrees with the cameras' projection",
            with(|r| {
                let c = r.calibration.as_mut().unwrap();
                c.left_camera = Some(raw_camera(0.0));
                c.right_camera = Some(raw_camera(-350.0));
                c.fx = 650.0;
            }),
            "calibration.fx: 650 disagrees with the cameras' projections",
        ),
        case(
            "unknown mode",
            opt(|o| o.mode = "magic".into()),
            "options.mode: unknown mode \"magic\"",
        ),
        case(
            "100 kB mode string",
            opt(|o| o.mode = "m".repeat(100_000)),
            "options.mode: unknown mode",
        ),
        case(
            "unknown class name",
            opt(|o| o.classes = vec!["car".into(), "unicorn".into()]),
            "options.classes: unknown class \"unicorn\"",
        ),
        case(
            "100 kB class name",
            opt(|o| o.classes = vec!["c".repeat(100_000)]),
            "options.classes: unknown class",
        ),
        case(
            "5000 class names",
            opt(|o| o.classes = vec!["car".into(); 5000]),
            "options.classes: 5000 names",
        ),
        case(
            "negative minimum score",
            opt(|o| o.min_score = -0.5),
            "options.min_score: -0.5 is not within 0..=1",
        ),
        case("NaN minimum score", opt(|o| o.min_score = f32::NAN), "options.min_score: NaN"),
        case("minimum score above 1", opt(|o| o.min_score = 1.5), "options.min_score: 1.5"),
        case(
            "very long camera_id",
            with(|r| r.camera_id = "c".repeat(10_000)),
            "camera_id: 10000 bytes, at most 128",
        ),
        case(
            "camera_id with a newline",
            with(|r| r.camera_id = "cam\nera".into()),
            "camera_id: control characters",
        ),
        case(
            "very long frame_id",
            with(|r| r.frame_id = "f".repeat(300)),
            "frame_id: at most 256 bytes",
        ),
        Case {
            name: "oversized message",
            call: Call::Detect(Box::new(with(|r| r.left = enc(vec![7u8; LIMIT + 4096])))),
            code: Code::ResourceExhausted,
            field: "message length too large",
        },
        Case {
            name: "oversized message on DetectStream",
            call: Call::Stream(vec![with(|r| r.left = enc(vec![7u8; LIMIT + 4096]))]),
            code: Code::ResourceExhausted,
            field: "message length too large",
        },
        Case {
            name: "invalid frame ends a DetectStream",
            call: Call::Stream(vec![with(|r| r.left = None)]),
            code: Code::InvalidArgument,
            field: "left: missing",
        },
        Case {
            name: "malformed protobuf",
            call: Call::Raw {
                stream: false,
                body: vec![0x1A, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0x01],
            },
            code: Code::InvalidArgument,
            field: "request: malformed protobuf message",
        },
        Case {
            name: "malformed protobuf (bad nested message) names the field",
            call: Call::Raw {
                stream: false,
                body: vec![0x1A, 0x03, 0x0A, 0x05, 0x01],
            },
            code: Code::InvalidArgument,
            field: "DetectRequest.left",
        },
        Case {
            name: "camera_id not UTF-8",
            call: Call::Raw {
                stream: false,
                body: vec![0x0A, 0x02, 0xC3, 0x28],
            },
            code: Code::InvalidArgument,
            field: "DetectRequest.camera_id",
        },
        Case {
            name: "malformed protobuf on DetectStream",
            call: Call::Raw {
                stream: true,
                body: vec![0xFF; 16],
            },
            code: Code::InvalidArgument,
            field: "request: malformed protobuf message",
        },
        Case {
            name: "GetLearnerState without camera_id",
            call: Call::GetLearner(String::new()),
            code: Code::InvalidArgument,
            field: "camera_id: missing",
        },
        Case {
            name: "ResetLearner with a 500-byte camera_id",
            call: Call::ResetLearner("r".repeat(500)),
            code: Code::InvalidArgument,
            field: "camera_id: 500 bytes",
        },
        Case {
            name: "GetLearnerState of a path-like camera_id",
            call: Call::GetLearner("../../../etc/passwd".into()),
            code: Code::NotFound,
            field: "camera_id: no learner state",
        },
    ];
    // The same checks on the right image.
    v.push(case(
        "right not an image",
        with(|r| r.right = enc(b"\x89PNG\r\n\x1a\n\0\0\0\x0dIHDR".to_vec())),
        "right: truncated or corrupt PNG header",
    ));
    v
}

async fn run_case(url: String, c: Call) -> Result<(), Status> {
    let mut client = PerceptionClient::connect(url.clone())
        .await
        .unwrap()
        .max_encoding_message_size(256 << 20)
        .max_decoding_message_size(256 << 20);
    match c {
        Call::Detect(r) => client.detect(*r).await.map(|_| ()),
        Call::Stream(rs) => {
            let mut s = client.detect_stream(tokio_stream::iter(rs)).await?.into_inner();
            while s.message().await?.is_some() {}
            Ok(())
        }
        Call::Raw { stream, body } => raw_call(url, stream, body).await,
        Call::GetLearner(c) => client
            .get_learner_state(pb::LearnerStateRequest {
                camera_id: c,
                policy: String::new(),
            })
            .await
            .map(|_| ()),
        Call::ResetLearner(c) => client.reset_learner(pb::ResetLearnerRequest { camera_id: c }).await.map(|_| ()),
    }
}

// ---- HTTP ----

fn http(addr: std::net::SocketAddr, method: &str, path: &str, content_type: Option<&str>, body: &[u8]) -> (u16, String) {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(CASE_TIMEOUT)).unwrap();
    let mut head = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    if let Some(ct) = content_type {
        head.push_str(&format!("Content-Type: {ct}\r\n"));
    }
    head.push_str("\r\n");
    s.write_all(head.as_bytes()).unwrap();
    // The server may answer (413) and close before the whole body is written.
    let _ = s.write_all(body);
    let mut out = Vec::new();
    let _ = s.read_to_end(&mut out);
    let text = String::from_utf8_lossy(&out).to_string();
    let code = text.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
    let body = text.split_once("\r\n\r\n").map(|(_, b)| b.to_string()).unwrap_or_default();
    (code, body)
}

const BOUNDARY: &str = "matrixboundary7";

fn form(parts: &[(&str, &[u8])], close: bool) -> Vec<u8> {
    let mut body = Vec::new();
    for (name, data) in parts {
        body.extend_from_slice(format!("--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"{name}\"").as_bytes());
        if matches!(*name, "left" | "right" | "depth") {
            body.extend_from_slice(format!("; filename=\"{name}.png\"\r\nContent-Type: image/png").as_bytes());
        }
        body.extend_from_slice(b"\r\n\r\n");
        body.extend_from_slice(data);
        body.extend_from_slice(b"\r\n");
    }
    if close {
        body.extend_from_slice(format!("--{BOUNDARY}--\r\n").as_bytes());
    }
    body
}

struct HttpCase {
    name: &'static str,
    method: &'static str,
    path: String,
    content_type: Option<String>,
    body: Vec<u8>,
    code: u16,
    field: &'static str,
}

fn http_cases() -> Vec<HttpCase> {
    let ct = Some(format!("multipart/form-data; boundary={BOUNDARY}"));
    let l = png(W, H);
    let cal: Vec<(&str, &[u8])> = vec![
        ("fx", b"700"),
        ("fy", b"700"),
        ("cx", b"80"),
        ("cy", b"24"),
        ("baseline_m", b"0.5"),
        ("camera_id", CAMERA.as_bytes()),
    ];
    let full = |extra: &[(&'static str, &'static [u8])], drop: &[&str]| -> Vec<u8> {
        let mut p: Vec<(&str, &[u8])> = vec![("left", &l), ("right", &l)];
        p.extend(cal.iter().copied());
        for (k, v) in extra {
            p.retain(|(n, _)| n != k);
            p.push((k, v));
        }
        p.retain(|(n, _)| !drop.contains(n));
        form(&p, true)
    };
    let bomb = png_bomb(60_000, 60_000);
    let mut bomb_form: Vec<(&str, &[u8])> = vec![("left", &bomb), ("right", &l)];
    bomb_form.extend(cal.iter().copied());
    let post = |name, body: Vec<u8>, code, field| HttpCase {
        name,
        method: "POST",
        path: "/v1/detect".into(),
        content_type: ct.clone(),
        body,
        code,
        field,
    };
    let mut truncated = full(&[], &[]);
    truncated.truncate(truncated.len() - 40);
    vec![
        post("multipart with only left", form(&[("left", &l)], true), 400, "right/depth: missing"),
        post(
            "multipart without calibration",
            full(&[], &["fx", "fy", "cx", "cy", "baseline_m"]),
            400,
            "calibration: missing",
        ),
        post(
            "multipart missing one calibration part",
            full(&[], &["fy"]),
            400,
            "calibration.fy: missing",
        ),
        post(
            "fx not a number",
            full(&[("fx", b"seven hundred")], &[]),
            400,
            "calibration.fx: \\\"seven hundred\\\" is not a number",
        ),
        post(
            "fx NaN",
            full(&[("fx", b"NaN")], &[]),
            400,
            "calibration.fx: must be finite and > 0",
        ),
        post(
            "min_score not a number",
            full(&[("min_score", b"high")], &[]),
            400,
            "options.min_score",
        ),
        post(
            "unknown form field",
            full(&[("colour", b"red")], &[]),
            400,
            "colour: unknown form field",
        ),
        post("unknown mode", full(&[("mode", b"magic")], &[]), 400, "options.mode"),
        post(
            "decompression bomb as left",
            form(&bomb_form, true),
            400,
            "left: declared size 60000x60000 exceeds",
        ),
        post("truncated multipart body", truncated, 400, "body: "),
        post("body over the limit", form(&[("left", &vec![0u8; LIMIT + 1024])], true), 413, ""),
        HttpCase {
            name: "wrong content type",
            method: "POST",
            path: "/v1/detect".into(),
            content_type: Some("application/json".into()),
            body: b"{\"left\": 1}".to_vec(),
            code: 400,
            field: "body: expected multipart/form-data",
        },
        HttpCase {
            name: "multipart without a boundary",
            method: "POST",
            path: "/v1/detect".into(),
            content_type: Some("multipart/form-data".into()),
            body: b"--x\r\n\r\n".to_vec(),
            code: 400,
            field: "body: expected multipart/form-data",
        },
        HttpCase {
            name: "learner state of a 300-byte camera_id",
            method: "GET",
            path: format!("/v1/learner/{}", "a".repeat(300)),
            content_type: None,
            body: Vec::new(),
            code: 400,
            field: "camera_id: 300 bytes",
        },
        HttpCase {
            name: "learner state of a path (traversal never reaches a file)",
            method: "GET",
            path: "/v1/learner/..%2F..%2F..%2Fetc%2Fpasswd".into(),
            content_type: None,
            body: Vec::new(),
            code: 404,
            field: "camera_id: no learner state for \\\"../../../etc/passwd\\\"",
        },
        HttpCase {
            name: "GET on the detect route",
            method: "GET",
            path: "/v1/detect".into(),
            content_type: None,
            body: Vec::new(),
            code: 405,
            field: "",
        },
        HttpCase {
            name: "unknown route",
            method: "GET",
            path: "/../../etc/passwd".into(),
            content_type: None,
            body: Vec::new(),
            code: 404,
            field: "",
        },
    ]
}

fn metric_sum(text: &str, name: &str, label: &str) -> f64 {
    text.lines()
        .filter(|l| l.starts_with(name) && l.contains(label))
        .filter_map(|l| l.rsplit_once(' ').and_then(|(_, v)| v.parse::<f64>().ok()))
        .sum()
}

fn vm_hwm_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|t| {
            t.lines()
                .find_map(|l| l.strip_prefix("VmHWM:")?.split_whitespace().next()?.parse().ok())
        })
        .unwrap_or(0)
}

#[test]
fn bad_input_matrix() {
    let prev = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        PANICS.fetch_add(1, Ordering::SeqCst);
        prev(info);
    }));
    let mut cfg = common::config();
    cfg.server.workers = 1;
    cfg.server.max_message_bytes = LIMIT;
    cfg.learner.persist_every_frames = 1;
    let db = std::path::PathBuf::from(&cfg.learner.db);
    let server = common::TestServer::start(cfg);
    let url = server.url();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let state = |camera: &str| {
        let url = url.clone();
        let camera = camera.to_string();
        rt.block_on(async move {
            let mut c = PerceptionClient::connect(url).await.unwrap();
            c.get_learner_state(pb::LearnerStateRequest {
                camera_id: camera,
                policy: String::new(),
            })
            .await
        })
    };
    // One valid adaptive frame: the learner state every bad case must leave as it is.
    rt.block_on(async {
        let mut c = PerceptionClient::connect(url.clone()).await.unwrap();
        let r = c.detect(valid()).await.expect("valid frame").into_inner();
        assert_eq!(r.mode, "adaptive");
    });
    let before = state(CAMERA).expect("learner state").into_inner();
    assert_eq!(before.frames_seen, 1);
    let (_, metrics_before) = http(server.http, "GET", "/metrics", None, b"");
    let hwm_before = vm_hwm_kib();

    let mut tried = 0;
    let mut failures = Vec::new();
    for c in grpc_cases() {
        let t = Instant::now();
        let r = rt.block_on(async { tokio::time::timeout(CASE_TIMEOUT, run_case(url.clone(), c.call)).await });
        tried += 1;
        let took = t.elapsed();
        match r {
            Err(_) => failures.push(format!("{}: no answer within {CASE_TIMEOUT:?} (hang)", c.name)),
            Ok(Ok(())) => failures.push(format!("{}: accepted, expected {:?}", c.name, c.code)),
            Ok(Err(s)) => {
                if s.code() != c.code || !s.message().contains(c.field) {
                    failures.push(format!(
                        "{}: got {:?} {:?}, expected {:?} naming {:?}",
                        c.name,
                        s.code(),
                        s.message(),
                        c.code,
                        c.field
                    ));
                } else if s.message().len() > 1024 {
                    failures.push(format!("{}: {}-byte message", c.name, s.message().len()));
                }
                eprintln!(
                    "ok  {:<55} {:>5.0} ms  {:?}: {}",
                    c.name,
                    took.as_secs_f64() * 1e3,
                    s.code(),
                    &s.message()[..s.message().len().min(110)]
                );
            }
        }
    }
    // The bombs were refused without allocating what they declared (60000² × 3 bytes = 10 GB).
    let hwm_grpc = vm_hwm_kib();
    for c in http_cases() {
        let (code, body) = http(server.http, c.method, &c.path, c.content_type.as_deref(), &c.body);
        tried += 1;
        if code != c.code || !body.contains(c.field) {
            failures.push(format!(
                "HTTP {}: got {code} {body:?}, expected {} naming {:?}",
                c.name, c.code, c.field
            ));
        } else {
            eprintln!("ok  HTTP {:<50} {code} {}", c.name, &body[..body.len().min(110)]);
        }
    }
    let hwm_after = vm_hwm_kib();
    eprintln!("bad-input matrix: {tried} cases, {} failures", failures.len());
    assert!(
        failures.is_empty(),
        "{} of {tried} cases failed:\n{}",
        failures.len(),
        failures.join("\n")
    );
    assert!(tried >= 30);
    assert!(
        hwm_after.saturating_sub(hwm_before) < 512 * 1024,
        "peak memory grew by {} MiB during the matrix ({} after gRPC)",
        (hwm_after - hwm_before) / 1024,
        (hwm_grpc.saturating_sub(hwm_before)) / 1024
    );

    // Nothing changed the learner; a camera that only ever sent bad frames has no state.
    let after = state(CAMERA).expect("learner state").into_inner();
    assert_eq!(before, after);
    assert_eq!(state("default").unwrap_err().code(), Code::NotFound);
    // No panic anywhere, no INTERNAL, and the server still answers a valid frame (over HTTP too).
    assert_eq!(PANICS.load(Ordering::SeqCst), 0, "a case panicked");
    let (_, metrics_after) = http(server.http, "GET", "/metrics", None, b"");
    for m in [&metrics_before, &metrics_after] {
        assert_eq!(metric_sum(m, "farsight_requests_total", "code=\"INTERNAL\""), 0.0);
        assert_eq!(metric_sum(m, "farsight_requests_total", "code=\"500\""), 0.0);
    }
    assert!(
        metric_sum(&metrics_after, "farsight_requests_total", "code=\"INVALID_ARGUMENT\"") >= 40.0,
        "invalid requests are counted"
    );
    assert_eq!(
        metric_sum(&metrics_after, "farsight_frames_total", "camera=\"matrix-cam\""),
        metric_sum(&metrics_before, "farsight_frames_total", "camera=\"matrix-cam\""),
    );
    rt.block_on(async {
        let mut c = PerceptionClient::connect(url.clone()).await.unwrap();
        // A path-like camera id is only a label: the frame is served and no file appears.
        let r = c
            .detect(with(|r| {
                r.camera_id = "../../../../tmp/farsight-matrix-evil".into();
                r.frame_id = "/etc/passwd".into();
                r.options.as_mut().unwrap().mode = "baseline".into();
            }))
            .await
            .expect("valid frame after the matrix")
            .into_inner();
        assert_eq!(r.frame_id, "/etc/passwd");
    });
    assert!(!std::path::Path::new("/tmp/farsight-matrix-evil").exists());
    let dir: Vec<String> = std::fs::read_dir(db.parent().unwrap())
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.contains("evil") || n.contains("passwd"))
        .collect();
    assert!(dir.is_empty(), "{dir:?}");
    let (code, _) = http(server.http, "GET", "/readyz", None, b"");
    assert_eq!(code, 200);
}
