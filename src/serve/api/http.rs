//! HTTP (axum): `GET /healthz` (`?verbose`: the build and the model checks as JSON), `GET /readyz`,
//! `GET /metrics`, `POST /v1/detect` (multipart).

use std::sync::Arc;

use axum::extract::{DefaultBodyLimit, Multipart, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};

use crate::frame::Calibration;
use crate::output::FrameJson;
use crate::serve::service::{Admission, DepthInput, DetectInput, ImageInput, ServeError, Service};

/// A service error as an HTTP response with a JSON body `{"error": "..."}`.
pub struct ApiError(StatusCode, String);

impl From<ServeError> for ApiError {
    fn from(e: ServeError) -> Self {
        let code = match e {
            ServeError::Invalid(_) => StatusCode::BAD_REQUEST,
            ServeError::Overloaded(_) | ServeError::Limit(_) => StatusCode::TOO_MANY_REQUESTS,
            ServeError::Deadline => StatusCode::GATEWAY_TIMEOUT,
            ServeError::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
            ServeError::NotFound(_) => StatusCode::NOT_FOUND,
            ServeError::AlreadyExists(_) => StatusCode::CONFLICT,
            ServeError::PermissionDenied(_) => StatusCode::FORBIDDEN,
            ServeError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        };
        ApiError(code, e.to_string())
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        (self.0, Json(serde_json::json!({ "error": self.1 }))).into_response()
    }
}

/// The router; state is the shared service.
pub fn router(service: Arc<Service>) -> Router {
    let limit = service.config().max_message_bytes;
    Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/v1/detect", post(detect))
        .route("/v1/learner/{camera_id}", get(learner))
        .layer(DefaultBodyLimit::max(limit))
        .with_state(service)
}

/// `ok`, or with `?verbose` the build and the model checks made at start.
async fn healthz(State(s): State<Arc<Service>>, uri: axum::http::Uri) -> Response {
    let verbose = uri
        .query()
        .is_some_and(|q| q.split('&').any(|p| p == "verbose" || p.starts_with("verbose=")));
    if !verbose {
        return "ok\n".into_response();
    }
    Json(serde_json::json!({
        "status": "ok",
        "ready": s.is_ready(),
        "version": env!("CARGO_PKG_VERSION"),
        "commit": crate::GIT_COMMIT,
        "models": s.model_checks(),
    }))
    .into_response()
}

async fn readyz(State(s): State<Arc<Service>>) -> Response {
    if s.is_ready() {
        (StatusCode::OK, "ready\n").into_response()
    } else {
        (StatusCode::SERVICE_UNAVAILABLE, "not ready\n").into_response()
    }
}

/// `GET /v1/learner/{camera}[?policy=yield|paper]`.
async fn learner(
    State(s): State<Arc<Service>>,
    axum::extract::Path(camera): axum::extract::Path<String>,
    axum::extract::Query(q): axum::extract::Query<std::collections::HashMap<String, String>>,
) -> Response {
    let policy = q.get("policy").map_or("", String::as_str);
    match s.learner_state(&camera, policy) {
        Ok(l) => {
            let st = l.stats();
            Json(serde_json::json!({
                "camera_id": l.camera_id,
                "policy": l.policy.as_str(),
                "theta": l.theta,
                "phase": l.phase.as_str(),
                "threshold": l.threshold(),
                "frames_seen": l.frames_seen,
                "activation_ratio": st.activation_ratio,
                "far_distance_m": l.far_m,
                "max_tiles": l.max_tiles,
                "updates": l.updates,
                "bar_per_ms": l.bar(),
                "yield_per_ms": st.yield_per_ms,
                "far_ms": st.far_ms,
                "cost_ms": l.cost_ms,
                "capture": st.capture,
                "labels": l.labels,
                "weights": crate::learner::transfer::weights_map(&l.weights),
            }))
            .into_response()
        }
        Err(e) => ApiError::from(e).into_response(),
    }
}

async fn metrics(State(s): State<Arc<Service>>) -> Response {
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], s.metrics().render()).into_response()
}

fn bad(m: impl Into<String>) -> ApiError {
    ApiError(StatusCode::BAD_REQUEST, m.into())
}

fn number(name: &str, text: &str) -> Result<f64, ApiError> {
    text.trim()
        .parse::<f64>()
        .map_err(|_| bad(format!("calibration.{name}: {text:?} is not a number")))
}

async fn detect(State(s): State<Arc<Service>>, multipart: Result<Multipart, axum::extract::multipart::MultipartRejection>) -> Response {
    let r = detect_inner(&s, multipart).await;
    let code = match &r {
        Ok(_) => "200".to_string(),
        Err(e) => e.0.as_u16().to_string(),
    };
    s.metrics().observe_request("POST /v1/detect", &code);
    match r {
        Ok(j) => Json(j).into_response(),
        Err(e) => e.into_response(),
    }
}

async fn detect_inner(
    s: &Service,
    multipart: Result<Multipart, axum::extract::multipart::MultipartRejection>,
) -> Result<FrameJson, ApiError> {
    let mut mp = multipart.map_err(|e| bad(format!("body: expected multipart/form-data ({e})")))?;
    let mut input = DetectInput::default();
    let mut cal: [Option<f64>; 5] = [None; 5];
    let mut cx_right = None;
    const CAL: [&str; 5] = ["fx", "fy", "cx", "cy", "baseline_m"];
    loop {
        let field = match mp.next_field().await {
            Ok(Some(f)) => f,
            Ok(None) => break,
            Err(e) => {
                let code = if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
                    StatusCode::PAYLOAD_TOO_LARGE
                } else {
                    StatusCode::BAD_REQUEST
                };
                return Err(ApiError(code, format!("body: {}", e.body_text())));
            }
        };
        let name = field.name().unwrap_or("").to_string();
        let data = field.bytes().await.map_err(|e| {
            let code = if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
                StatusCode::PAYLOAD_TOO_LARGE
            } else {
                StatusCode::BAD_REQUEST
            };
            ApiError(code, format!("{name}: {}", e.body_text()))
        })?;
        let text = || String::from_utf8_lossy(&data).to_string();
        match name.as_str() {
            "left" => input.left = Some(ImageInput::Encoded(data.to_vec())),
            "right" => input.right = Some(ImageInput::Encoded(data.to_vec())),
            "depth" => input.depth = Some(DepthInput::PngU16(data.to_vec())),
            "camera_id" => input.camera_id = text(),
            "frame_id" => input.frame_id = text(),
            "mode" => input.mode = text(),
            "stream_id" => input.stream_id = text(),
            "return_depth" => input.return_depth = matches!(text().trim(), "1" | "true"),
            "min_score" => input.min_score = text().trim().parse().map_err(|_| bad(format!("options.min_score: {:?} is not a number", text())))?,
            "classes" => input.classes = text().split(',').map(|c| c.trim().to_string()).filter(|c| !c.is_empty()).collect(),
            "cx_right" => cx_right = Some(number("cx_right", &text())?),
            n if CAL.contains(&n) => {
                let i = CAL.iter().position(|c| *c == n).unwrap_or(0);
                cal[i] = Some(number(n, &text())?);
            }
            other => return Err(bad(format!("{other}: unknown form field (left, right, depth, fx, fy, cx, cy, baseline_m, cx_right, camera_id, frame_id, stream_id, mode, classes, min_score, return_depth)"))),
        }
    }
    if cal.iter().any(Option::is_some) {
        let get = |i: usize| cal[i].ok_or_else(|| bad(format!("calibration.{}: missing", CAL[i])));
        input.calibration = Some(Calibration {
            fx: get(0)?,
            fy: get(1)?,
            cx: get(2)?,
            cy: get(3)?,
            baseline_m: get(4)?,
            cx_right,
        });
    }
    let out = s.detect(input, Admission::TryNow, None).await?;
    let mut j = FrameJson::from(&out.result);
    j.frame = out.result.frame_id.clone();
    j.tracks_reset = out.tracks_reset.map(|r| r.as_str().to_string());
    j.rectified = out.rectified.as_ref().map(crate::output::RectifiedJson::from);
    Ok(j)
}
