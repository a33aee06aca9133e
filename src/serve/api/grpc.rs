//! The `farsight.v1.Perception` gRPC service.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use crate::frame::{Branch, Calibration};
use crate::image_io::PixelFormat;
use crate::learner::CameraLearner;
use crate::proto::v1 as pb;
use crate::serve::service::{
    parse_grpc_timeout, Admission, DepthInput, DetectInput, DetectOutput, ImageInput, Received, ServeError, Service,
};
use crate::serve::stream::{self, StreamAnswer, StreamEnd};

/// Maps a service error to a gRPC status.
pub fn status(e: ServeError) -> Status {
    match e {
        ServeError::Invalid(m) => Status::invalid_argument(m),
        ServeError::Overloaded(_) => Status::resource_exhausted(e.to_string()),
        ServeError::Limit(m) => Status::resource_exhausted(m),
        ServeError::Deadline => Status::deadline_exceeded(e.to_string()),
        ServeError::Unavailable(m) => Status::unavailable(m),
        ServeError::NotFound(m) => Status::not_found(m),
        ServeError::AlreadyExists(m) => Status::already_exists(m),
        ServeError::PermissionDenied(m) => Status::permission_denied(m),
        ServeError::Internal(m) => Status::internal(m),
    }
}

/// Whether a status message is tonic's report of a body that is not the expected protobuf
/// message (plain or percent-encoded as in a `grpc-message` header).
pub fn is_decode_error(message: &str) -> bool {
    message.contains("failed to decode Protobuf message") || message.contains("failed%20to%20decode%20Protobuf%20message")
}

/// A stream's read error as the client should see it: too large is RESOURCE_EXHAUSTED, a
/// malformed message INVALID_ARGUMENT (tonic says OUT_OF_RANGE and INTERNAL).
fn inbound_error(s: Status) -> Status {
    if s.code() == tonic::Code::OutOfRange && s.message().contains("message length too large") {
        Status::resource_exhausted(s.message().to_string())
    } else if s.code() == tonic::Code::Internal && is_decode_error(s.message()) {
        Status::invalid_argument(format!("request: malformed protobuf message: {}", s.message()))
    } else {
        s
    }
}

fn image(field: &str, img: Option<pb::Image>) -> Result<Option<ImageInput>, ServeError> {
    let Some(img) = img else { return Ok(None) };
    Ok(Some(match img.data {
        None => return Err(ServeError::Invalid(format!("{field}: image has neither encoded nor raw data"))),
        Some(pb::image::Data::Encoded(b)) => ImageInput::Encoded(b),
        Some(pb::image::Data::Raw(r)) => {
            let format = match pb::PixelFormat::try_from(r.format) {
                Ok(pb::PixelFormat::Bgr8) => Some(PixelFormat::Bgr8),
                Ok(pb::PixelFormat::Rgb8) => Some(PixelFormat::Rgb8),
                Ok(pb::PixelFormat::Gray8) => Some(PixelFormat::Gray8),
                _ => None,
            };
            ImageInput::Raw {
                width: r.width,
                height: r.height,
                stride: r.stride,
                format,
                data: r.data,
            }
        }
    }))
}

/// Converts a request message into the service's input.
pub fn input_from_proto(req: pb::DetectRequest) -> Result<DetectInput, ServeError> {
    let options = req.options.unwrap_or_default();
    let depth = match req.depth {
        None => None,
        Some(d) => Some(match d.data {
            None => return Err(ServeError::Invalid("depth: neither png_u16 nor raw_f32 data".into())),
            Some(pb::depth::Data::PngU16(b)) => DepthInput::PngU16(b),
            Some(pb::depth::Data::RawF32(r)) => DepthInput::RawF32 {
                width: r.width,
                height: r.height,
                data: r.data,
            },
        }),
    };
    let cameras = match &req.calibration {
        Some(c) => crate::proto::cameras(c).map_err(|e| ServeError::Invalid(e.to_string()))?,
        None => None,
    };
    Ok(DetectInput {
        cameras: cameras.map(std::sync::Arc::new),
        camera_id: req.camera_id,
        frame_id: req.frame_id,
        left: image("left", req.left)?,
        right: image("right", req.right)?,
        depth,
        calibration: req.calibration.map(Calibration::from),
        mode: options.mode,
        classes: options.classes,
        min_score: options.min_score,
        return_depth: options.return_depth,
        capture_time_unix_ns: req.capture_time_unix_ns,
        received: None,
        stream_id: req.stream_id,
        sensor_time_ns: req.sensor_time_ns,
        tracks: None,
    })
}

/// Converts a result into the response message.
pub fn response(out: DetectOutput) -> pb::DetectResponse {
    let r = &out.result;
    let t = &r.timings;
    pb::DetectResponse {
        frame_id: r.frame_id.clone(),
        detections: r
            .detections
            .iter()
            .map(|d| pb::Detection {
                r#box: Some(pb::Box {
                    x1: d.bbox.x1,
                    y1: d.bbox.y1,
                    x2: d.bbox.x2,
                    y2: d.bbox.y2,
                }),
                score: d.score,
                class_id: d.class_id,
                class_name: d.class_name.clone(),
                distance_m: d.distance_m,
                branch: match d.branch {
                    Branch::Near => pb::Branch::Near as i32,
                    Branch::Far => pb::Branch::Far as i32,
                },
                track: d.track.as_ref().map(pb::Track::from),
            })
            .collect(),
        tiles: r
            .tiles
            .iter()
            .map(|tl| pb::Tile {
                r#box: Some(pb::Box {
                    x1: tl.x as f32,
                    y1: tl.y as f32,
                    x2: (tl.x + tl.width) as f32,
                    y2: (tl.y + tl.height) as f32,
                }),
                scale: tl.scale,
            })
            .collect(),
        timings: Some(pb::StageTimings {
            stereo_ms: t.stereo,
            tiling_ms: t.tiling,
            sr_ms: t.sr,
            near_ms: t.near,
            far_ms: t.far,
            fusion_ms: t.fusion,
            total_ms: t.total,
        }),
        depth_png: out.depth_png.unwrap_or_default(),
        mode: r.mode.as_str().to_string(),
        camera_id: out.camera_id,
        decision: r.decision.as_ref().map(|d| pb::Decision {
            score: d.score,
            curvature: d.curvature,
            density: d.density,
            visibility: d.visibility,
            stability: d.stability,
            threshold: d.threshold,
            far_share: d.far_share,
            sr_on: d.sr_on,
            reason: d.reason.clone(),
            phase: d.phase.clone(),
            far_distance_m: d.far_distance_m,
            activation_ratio: out.activation_ratio.unwrap_or_default(),
            p_yield: d.p_yield,
            expected_yield: d.expected_yield,
            cost_ms: d.cost_ms,
            value_per_ms: d.value_per_ms,
            bar_per_ms: d.bar_per_ms,
            explore: d.explore,
            under_bar: d.under_bar,
            crop_mpx: d.crop_mpx,
            far_yield: r.far_yield.as_ref().map_or(-1, |y| i32::try_from(y.len()).unwrap_or(i32::MAX)),
            features: d.features.map(|f| crate::stages::decision::feature_map(&f)).unwrap_or_default(),
        }),
        skipped: out.skipped.map(|s| s.reason.as_str().to_string()).unwrap_or_default(),
        tracks_reset: out.tracks_reset.map(|r| r.as_str().to_string()).unwrap_or_default(),
        forecast: out.forecast,
        rectified: out.rectified.is_some(),
        rectified_calibration: out.rectified.as_ref().map(pb::Calibration::from),
    }
}

/// A learner's state as the response message.
#[allow(deprecated)]
pub fn learner_state(l: &CameraLearner) -> pb::LearnerState {
    let st = l.stats();
    pb::LearnerState {
        camera_id: l.camera_id.clone(),
        phase: l.phase.as_str().to_string(),
        threshold: l.threshold(),
        frames_seen: l.frames_seen,
        activation_ratio: st.activation_ratio,
        far_distance_m: f64::from(l.far_m),
        curvature_threshold: 0.0,
        density_threshold: 0.0,
        visibility_threshold: 0.0,
        max_tiles: l.max_tiles as u32,
        updates: l.updates,
        bar_per_ms: l.bar(),
        yield_per_ms: st.yield_per_ms,
        far_ms: st.far_ms,
        cost_ms: l.cost_ms,
        capture: st.capture.unwrap_or(-1.0),
        labels: l.labels,
        weights: crate::learner::transfer::weights_map(&l.weights).into_iter().collect(),
        policy: l.policy.as_str().to_string(),
        theta: l.theta,
    }
}

fn code_name(s: &Status) -> &'static str {
    match s.code() {
        tonic::Code::Ok => "OK",
        tonic::Code::InvalidArgument => "INVALID_ARGUMENT",
        tonic::Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        tonic::Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        tonic::Code::Unavailable => "UNAVAILABLE",
        tonic::Code::Internal => "INTERNAL",
        tonic::Code::Unimplemented => "UNIMPLEMENTED",
        tonic::Code::NotFound => "NOT_FOUND",
        tonic::Code::Cancelled => "CANCELLED",
        tonic::Code::AlreadyExists => "ALREADY_EXISTS",
        tonic::Code::PermissionDenied => "PERMISSION_DENIED",
        _ => "OTHER",
    }
}

/// The gRPC service implementation.
#[derive(Debug, Clone)]
pub struct GrpcApi {
    pub service: Arc<Service>,
}

impl GrpcApi {
    fn record<T>(&self, rpc: &str, r: &Result<T, Status>) {
        let code = match r {
            Ok(_) => "OK",
            Err(s) => code_name(s),
        };
        self.service.metrics().observe_request(rpc, code);
    }
}

/// When a gRPC request's headers arrived, before its body was read: a deadline counts from here.
#[derive(Clone, Copy)]
pub(crate) struct Arrival(Instant);

/// Stamps each gRPC request with its [`Arrival`] (a layer on the gRPC server).
pub(crate) fn stamp_arrival<B>(mut req: ::http::Request<B>) -> ::http::Request<B> {
    req.extensions_mut().insert(Arrival(Instant::now()));
    req
}

type DetectStreamOut = Pin<Box<dyn Stream<Item = Result<pb::DetectResponse, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl pb::perception_server::Perception for GrpcApi {
    async fn detect(&self, request: Request<pb::DetectRequest>) -> Result<Response<pb::DetectResponse>, Status> {
        let deadline = request
            .metadata()
            .get("grpc-timeout")
            .and_then(|v| v.to_str().ok())
            .and_then(parse_grpc_timeout)
            // Counted from the request's arrival (tonic's own timer starts there too, before the body is read) and
            // finished a little before that timer, which would answer CANCELLED rather than DEADLINE_EXCEEDED.
            .map(|d| {
                let arrived = request.extensions().get::<Arrival>().map_or_else(Instant::now, |a| a.0);
                arrived + d.mul_f64(0.9).saturating_sub(std::time::Duration::from_millis(5))
            });
        let run = async {
            let input = input_from_proto(request.into_inner()).map_err(status)?;
            let out = self.service.detect(input, Admission::TryNow, deadline).await.map_err(status)?;
            Ok(Response::new(response(out)))
        };
        let r = run.await;
        self.record("Detect", &r);
        r
    }

    type DetectStreamStream = DetectStreamOut;

    async fn detect_stream(&self, request: Request<Streaming<pb::DetectRequest>>) -> Result<Response<Self::DetectStreamStream>, Status> {
        // Each request converted as it is read, stamped with its receive time; the service's
        // stream runner reads them (at most two frames ahead of the answers) and answers in order.
        let inputs = request.into_inner().map(|m| match m {
            Ok(m) => {
                let received = Received::now();
                input_from_proto(m)
                    .map(|mut input| {
                        input.received = Some(received);
                        input
                    })
                    .map_err(status)
            }
            Err(s) => Err(inbound_error(s)),
        });
        // Capacity 1: an answer waits for the client to take the one before it.
        let (tx, rx) = mpsc::channel::<Result<pb::DetectResponse, Status>>(1);
        let (answers_tx, mut answers) = mpsc::channel::<StreamAnswer<Status>>(1);
        let api = self.clone();
        tokio::spawn(stream::run(api.service.clone(), inputs, answers_tx));
        tokio::spawn(async move {
            while let Some(a) = answers.recv().await {
                let r = a.map(response).map_err(|e| match e {
                    StreamEnd::Serve(e) => status(e),
                    StreamEnd::Read(s) => s,
                });
                // Counted per frame, so a long-lived stream's errors show in the error rate.
                api.record("DetectStream", &r);
                if tx.send(r).await.is_err() {
                    return; // the client is gone: dropping `answers` stops the stream's runner
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn get_learner_state(&self, request: Request<pb::LearnerStateRequest>) -> Result<Response<pb::LearnerState>, Status> {
        let req = request.into_inner();
        let r = self
            .service
            .learner_state(&req.camera_id, &req.policy)
            .map(|l| Response::new(learner_state(&l)))
            .map_err(status);
        self.record("GetLearnerState", &r);
        r
    }

    async fn reset_learner(&self, request: Request<pb::ResetLearnerRequest>) -> Result<Response<pb::LearnerState>, Status> {
        let camera = request.into_inner().camera_id;
        let r = self
            .service
            .reset_learner(&camera)
            .map(|l| Response::new(learner_state(&l)))
            .map_err(status);
        self.record("ResetLearner", &r);
        r
    }

    async fn export_learner(&self, request: Request<pb::ExportLearnerRequest>) -> Result<Response<pb::LearnerDocument>, Status> {
        let camera = request.into_inner().camera_id;
        let r = self
            .service
            .export_learner(&camera)
            .map(|d| {
                Response::new(pb::LearnerDocument {
                    cameras: d.cameras.len() as u32,
                    json: d.to_json(),
                })
            })
            .map_err(status);
        self.record("ExportLearner", &r);
        r
    }

    async fn import_learner(&self, request: Request<pb::ImportLearnerRequest>) -> Result<Response<pb::ImportLearnerResponse>, Status> {
        let req = request.into_inner();
        let r = import_options(&req)
            .and_then(|opts| self.service.import_learner(&req.json, &opts))
            .map(|states| {
                Response::new(pb::ImportLearnerResponse {
                    cameras: states.iter().map(learner_state).collect(),
                })
            })
            .map_err(status);
        self.record("ImportLearner", &r);
        r
    }
}

/// The options of an `ImportLearnerRequest`.
fn import_options(req: &pb::ImportLearnerRequest) -> Result<crate::learner::transfer::ImportOptions, ServeError> {
    use crate::learner::Phase;
    let phase = match req.phase.as_str() {
        "" => None,
        "learn" => Some(Phase::Learn),
        "optimize" => Some(Phase::Optimize),
        other => {
            return Err(ServeError::Invalid(format!(
                "phase: {other:?} is not learn or optimize (\"\" keeps the document's)"
            )))
        }
    };
    Ok(crate::learner::transfer::ImportOptions {
        rename: (!req.as_camera_id.is_empty()).then(|| req.as_camera_id.clone()),
        phase,
        replace: req.replace,
    })
}
