//! `farsight client`: one `Detect` call to a running sidecar, printed as the JSON `detect` prints.

use clap::Args;

use crate::commands::args::{self, ArgsError, InputArgs, TlsArgs};
use crate::config::Config;
use crate::eval::kitti::{KittiError, KittiSource};
use crate::eval::replay::{self, ReplayError};
use crate::proto::v1 as pb;
use crate::serve::client::ClientError;

#[derive(Debug, Clone, Args)]
pub struct ClientArgs {
    /// The sidecar's gRPC address (https:// for TLS, with --tls-ca).
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub server: String,
    #[command(flatten)]
    pub tls: TlsArgs,
    #[command(flatten)]
    pub input: InputArgs,
    /// Mode override ("" = the server's default).
    #[arg(long, default_value = "")]
    pub mode: String,
    #[arg(long, default_value = "cli")]
    pub camera_id: String,
    /// gRPC deadline, milliseconds (0 = none).
    #[arg(long, default_value_t = 0)]
    pub timeout_ms: u64,
}

#[derive(Debug, thiserror::Error)]
pub enum ClientCmdError {
    #[error("{0}")]
    Usage(String),
    #[error(transparent)]
    Args(#[from] ArgsError),
    #[error("--kitti: {0}")]
    KittiDir(#[source] KittiError),
    #[error(transparent)]
    Replay(#[from] ReplayError),
    #[error(transparent)]
    Connect(#[from] ClientError),
    #[error("{code:?}: {message}")]
    Rpc { code: tonic::Code, message: String },
    #[error(transparent)]
    Json(#[from] serde_json::Error),
}

pub fn command(cfg: &Config, a: &ClientArgs) -> Result<(), ClientCmdError> {
    let max_dim = cfg.limits.max_dim as u32;
    let options = pb::DetectOptions {
        mode: a.mode.clone(),
        ..Default::default()
    };
    let req = match &a.input.kitti {
        Some(dir) => {
            let id = a
                .input
                .frame
                .as_deref()
                .ok_or_else(|| ClientCmdError::Usage("--frame is required with --kitti".into()))?;
            replay::request(
                &KittiSource::open(dir).map_err(ClientCmdError::KittiDir)?,
                id,
                &a.camera_id,
                options,
                max_dim,
            )?
            .0
        }
        None => args::file_request(&a.input, &a.camera_id, options)?,
    };
    let (server, tls) = (a.server.clone(), a.tls.client());
    let timeout = a.timeout_ms;
    let resp = args::runtime()?.block_on(async move {
        let mut client = crate::serve::client::perception(&server, &tls).await?;
        let mut request = tonic::Request::new(req);
        if timeout > 0 {
            request.set_timeout(std::time::Duration::from_millis(timeout));
        }
        let r = client.detect(request).await.map_err(|s| ClientCmdError::Rpc {
            code: s.code(),
            message: s.message().to_string(),
        })?;
        Ok::<_, ClientCmdError>(r.into_inner())
    })?;
    println!("{}", serde_json::to_string(&response_json(&resp))?);
    Ok(())
}

/// The `detect` JSON from a gRPC response.
pub fn response_json(r: &pb::DetectResponse) -> serde_json::Value {
    let dets: Vec<serde_json::Value> = r
        .detections
        .iter()
        .map(|d| {
            let b = d.r#box.unwrap_or_default();
            serde_json::json!({
                "box": [b.x1, b.y1, b.x2, b.y2], "score": d.score, "class": d.class_name, "class_id": d.class_id,
                "distance_m": d.distance_m, "branch": if d.branch == 2 { "far" } else { "near" },
                "track": d.track.map(|t| serde_json::json!({"id": t.id, "age": t.age, "hits": t.hits, "distance_m": t.distance_m, "closing_speed_mps": t.closing_speed_mps, "time_to_contact_s": t.time_to_contact_s})),
            })
        })
        .collect();
    let tiles: Vec<serde_json::Value> = r
        .tiles
        .iter()
        .map(|t| {
            let b = t.r#box.unwrap_or_default();
            serde_json::json!({"box": [b.x1 as i32, b.y1 as i32, b.x2 as i32, b.y2 as i32], "scale": t.scale})
        })
        .collect();
    let t = r.timings.unwrap_or_default();
    serde_json::json!({
        "frame": r.frame_id, "mode": r.mode, "detections": dets, "tiles": tiles, "decision": r.decision.as_ref().map(|d| serde_json::json!({"score": d.score, "curvature": d.curvature, "density": d.density, "visibility": d.visibility, "stability": d.stability, "threshold": d.threshold, "far_share": d.far_share, "sr_on": d.sr_on, "reason": d.reason, "phase": d.phase, "far_distance_m": d.far_distance_m})),
        "timings_ms": {"stereo": t.stereo_ms, "tiling": t.tiling_ms, "sr": t.sr_ms, "near": t.near_ms, "far": t.far_ms, "fusion": t.fusion_ms, "total": t.total_ms},
    })
}
