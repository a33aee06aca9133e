//! The live Foxglove view (`farsight serve --foxglove-addr`): every answered frame is published
//! over the Foxglove WebSocket protocol (the Foxglove SDK's server) on the same channels as an
//! annotated MCAP file ([`crate::recordings::annotate`]): the request's left image on
//! `/farsight/image` (`foxglove.CompressedImage`; raw pixels as `foxglove.RawImage` on
//! `/farsight/image/raw`), `/farsight/annotations`, `/farsight/detections`, `/farsight/decision`.
//! It is a [`FrameObserver`] on the service: nothing is encoded for a channel no client subscribed.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};

use crate::image_io::PixelFormat;
use crate::learner::CameraLearner;
use crate::recordings::annotate::{self, Annotated, Channels, LeftImage};
use crate::serve::service::{DetectInput, DetectOutput, FrameObserver, ImageInput};

#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    #[error("--foxglove-addr {addr}: {detail}")]
    Start { addr: String, detail: String },
}

/// The running live view.
pub struct LiveView {
    channels: Channels,
    server: Mutex<Option<foxglove::WebSocketServerHandle>>,
    addr: SocketAddr,
    _ctx: Arc<foxglove::Context>,
}

impl std::fmt::Debug for LiveView {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveView").field("addr", &self.addr).finish()
    }
}

/// The learner state as the API's `LearnerState` has it.
fn learner_json(l: &CameraLearner) -> serde_json::Value {
    let st = l.stats();
    serde_json::json!({
        "phase": l.phase.as_str(), "threshold": l.threshold(), "frames_seen": l.frames_seen,
        "activation_ratio": st.activation_ratio, "far_distance_m": l.far_m,
        "max_tiles": l.max_tiles, "updates": l.updates, "bar_per_ms": l.bar(),
        "yield_per_ms": st.yield_per_ms, "far_ms": st.far_ms, "cost_ms": l.cost_ms,
        "capture": st.capture, "labels": l.labels,
    })
}

impl LiveView {
    /// Starts the WebSocket server on `addr` (port 0: any free port) in the current runtime.
    pub async fn start(addr: SocketAddr) -> Result<Arc<Self>, LiveError> {
        let err = |detail: String| LiveError::Start {
            addr: addr.to_string(),
            detail,
        };
        if !addr.ip().is_loopback() {
            tracing::warn!(%addr, "the live Foxglove view listens beyond loopback, unencrypted and without authentication");
        }
        let ctx = foxglove::Context::new();
        let channels = Channels::new(&ctx).map_err(|e| err(e.to_string()))?;
        let handle = ctx
            .websocket_server()
            .name("farsight")
            .bind(addr.ip().to_string(), addr.port())
            .tokio_runtime(&tokio::runtime::Handle::current())
            .start()
            .await
            .map_err(|e| err(format!("cannot start: {e}")))?;
        let bound = SocketAddr::new(addr.ip(), handle.port());
        tracing::info!(addr = %bound, "live Foxglove view");
        Ok(Arc::new(Self {
            channels,
            server: Mutex::new(Some(handle)),
            addr: bound,
            _ctx: ctx,
        }))
    }

    /// The address it listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Closes the server and its client connections.
    pub async fn stop(&self) {
        let handle = self.server.lock().unwrap_or_else(|p| p.into_inner()).take();
        if let Some(h) = handle {
            h.stop().wait().await;
        }
    }
}

impl FrameObserver for LiveView {
    fn observe(&self, input: &DetectInput, output: &DetectOutput, learner: Option<&CameraLearner>) {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        let left = match &input.left {
            Some(ImageInput::Encoded(b)) => LeftImage::Encoded(b),
            Some(ImageInput::Raw {
                width,
                height,
                stride,
                format,
                data,
            }) => LeftImage::Raw {
                width: *width,
                height: *height,
                stride: if *stride == 0 {
                    *width * format.map_or(3, |f| f.channels() as u32)
                } else {
                    *stride
                },
                format: format.unwrap_or(PixelFormat::Bgr8),
                data,
            },
            None => LeftImage::None,
        };
        let r = &output.result;
        let learner = learner
            .map(learner_json)
            .or_else(|| r.decision.as_ref().map(annotate::learner_from_decision));
        let frame = Annotated {
            camera_id: &output.camera_id,
            frame_id: &input.frame_id,
            mode: r.mode.as_str(),
            stamp_ns: now,
            log_time_ns: now,
            left,
            detections: &r.detections,
            tiles: &r.tiles,
            timings: &r.timings,
            decision: r.decision.as_ref(),
            learner: learner.as_ref(),
            forecast: output.forecast,
        };
        if let Err(e) = self.channels.publish(&frame) {
            tracing::warn!(error = %e, "live Foxglove view: frame not published");
        }
    }
}
