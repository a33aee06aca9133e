//! `farsight serve`: gRPC and HTTP on their own listeners over one [`Service`], readiness after the
//! models load, and one shutdown path that drains both within a grace period.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio::sync::watch;

use crate::learner::store::{DbLock, Retention, Store};
use crate::learner::{LearnerConfig, Learners};
use crate::pipeline::PipelineSettings;
use crate::proto::v1::perception_server::PerceptionServer;
use crate::serve::api::{grpc::GrpcApi, http};
use crate::serve::conn::{self, Limits};
use crate::serve::metrics::Metrics;
use crate::serve::service::{ServerConfig, Service};
use crate::serve::tls::{TlsConfig, TlsListener};

#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    #[error("metrics: {0}")]
    Metrics(#[from] prometheus::Error),
    #[error("start-up: {0}")]
    Startup(String),
    #[error("gRPC server: {0}")]
    Grpc(#[from] tonic::transport::Error),
    #[error("HTTP server: {0}")]
    Http(std::io::Error),
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    #[error("start-up: {0}")]
    Tls(#[from] crate::serve::tls::TlsError),
}

/// Client mistakes that tonic reports with codes meant for server faults: a too-large message
/// (OUT_OF_RANGE; clients expect RESOURCE_EXHAUSTED) and a body that is not the RPC's protobuf
/// message (INTERNAL, gRPC's library default; here INVALID_ARGUMENT naming the request, so that
/// INTERNAL stays reserved for faults of the server).
fn client_errors_are_client_codes<B>(mut resp: ::http::Response<B>) -> ::http::Response<B> {
    let h = resp.headers();
    let status = h.get("grpc-status").and_then(|v| v.to_str().ok()).unwrap_or("0");
    let message = h.get("grpc-message").and_then(|m| m.to_str().ok()).unwrap_or("");
    let too_large = status == "11" && (message.contains("message%20length%20too%20large") || message.contains("message length too large"));
    let malformed = status == "13" && crate::serve::api::grpc::is_decode_error(message);
    if too_large {
        resp.headers_mut().insert("grpc-status", ::http::HeaderValue::from_static("8"));
    } else if malformed {
        // The original message (already percent-encoded) names the protobuf field.
        let text = format!("request: malformed protobuf message: {message}");
        if let Ok(v) = ::http::HeaderValue::from_str(&text) {
            resp.headers_mut().insert("grpc-message", v);
        }
        resp.headers_mut().insert("grpc-status", ::http::HeaderValue::from_static("3"));
    }
    resp
}

/// Start-up choices that are not configuration.
#[derive(Clone, Default)]
pub struct RunOptions {
    /// Move an unusable learner database aside and start anew instead of failing.
    pub reset_learner: bool,
    /// Accept `ImportLearner` (off by default: it overwrites what the sidecar learned).
    pub allow_import: bool,
    /// Sees every answered frame (the live Foxglove view of `--foxglove-addr`).
    pub observer: Option<Arc<dyn crate::serve::service::FrameObserver>>,
    /// The model checks made at start (`farsight serve`), for `/healthz?verbose`.
    pub models: Vec<crate::install::ModelCheck>,
}

impl std::fmt::Debug for RunOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunOptions")
            .field("reset_learner", &self.reset_learner)
            .field("allow_import", &self.allow_import)
            .field("observer", &self.observer.is_some())
            .field("models", &self.models.len())
            .finish()
    }
}

/// Writes pending learner state; a failure is logged and counted, and retried next time.
async fn flush_learners(store: &Store, learners: &Learners, metrics: &Metrics) {
    let (states, history) = learners.take_pending();
    if states.is_empty() && history.is_empty() {
        return;
    }
    if let Err(e) = store.save(&states, &history).await {
        metrics.learner_write_errors_total.inc();
        tracing::error!(error = %e, "learner state not written; serving goes on, retrying later");
        learners.restore_pending(states, history);
    }
}

/// What the sidecar is built from: its own sections and the pipeline's settings (composed from
/// `Config` in config.rs, which this module never imports).
#[derive(Debug, Clone)]
pub struct ServeSettings {
    pub server: ServerConfig,
    pub tls: TlsConfig,
    pub learner: LearnerConfig,
    pub schedule: crate::schedule::ScheduleConfig,
    pub pipeline: PipelineSettings,
}

/// Runs until `shutdown` resolves (or start-up fails). `on_ready` is called with the bound
/// addresses once the database is open, the models are loaded and the service answers.
pub async fn run(
    cfg: impl Into<ServeSettings>,
    grpc: TcpListener,
    http_listener: TcpListener,
    opts: RunOptions,
    shutdown: impl Future<Output = ()> + Send,
    on_ready: impl FnOnce(std::net::SocketAddr, std::net::SocketAddr) + Send,
) -> Result<(), ServerError> {
    let cfg: ServeSettings = cfg.into();
    let grpc_addr = grpc.local_addr().map_err(|e| ServerError::Startup(e.to_string()))?;
    let http_addr = http_listener.local_addr().map_err(|e| ServerError::Startup(e.to_string()))?;
    // Certificates first: a bad file is a start-up error naming its key, before anything loads.
    let tls = crate::serve::tls::TlsMaterial::load(&cfg.tls)?;
    for (key, addr) in [("server.grpc_addr", grpc_addr), ("server.http_addr", http_addr)] {
        if tls.is_none() && !addr.ip().is_loopback() {
            tracing::warn!(%addr, key, "listening beyond loopback in plaintext; set [tls] enabled = true with cert and key");
        }
    }
    if let Some(t) = &tls {
        tracing::info!(mutual = t.mutual(), "TLS on for gRPC and HTTP");
    }
    let metrics = Arc::new(Metrics::for_vehicle(
        cfg.server.activation_window,
        cfg.server.max_cameras,
        &cfg.server.vehicle,
    )?);
    let db = cfg.learner.db_path();
    let store = Store::open(&db, opts.reset_learner)
        .await
        .map_err(|e| ServerError::Startup(e.to_string()))?
        .with_retention(Retention::of(&cfg.learner))
        .await
        .map_err(|e| ServerError::Startup(e.to_string()))?;
    // Held until this function returns: `farsight learner import` refuses the file meanwhile.
    let _db_lock = DbLock::acquire(&db).map_err(|e| ServerError::Startup(e.to_string()))?;
    let loaded = store.load_all().await.map_err(|e| ServerError::Startup(e.to_string()))?;
    tracing::info!(db = %db.display(), cameras = loaded.len(), "learner database open");
    let learners = Arc::new(Learners::new(&cfg.learner, cfg.pipeline.tiling.max_tiles, loaded));
    let (service, loading) = Service::start(&cfg.server, &cfg.schedule, &cfg.pipeline, metrics.clone(), learners.clone())
        .map_err(|e| ServerError::Startup(e.to_string()))?;
    service.set_allow_import(opts.allow_import);
    if let Some(o) = opts.observer {
        service.set_observer(o);
    }
    service.set_model_checks(opts.models);

    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_not_serving::<PerceptionServer<GrpcApi>>().await;
    // Reflection v1 and v1alpha (most tools still speak v1alpha: grpcurl ≤ 1.8, grpcui,
    // Postman, Python's grpcio-reflection), each listing both.
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .include_reflection_service(false)
            .register_encoded_file_descriptor_set(crate::proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_reflection::pb::v1::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_reflection::pb::v1alpha::FILE_DESCRIPTOR_SET)
    };
    let (reflection_v1, reflection_v1alpha) = (reflection().build_v1()?, reflection().build_v1alpha()?);
    let max = cfg.server.max_message_bytes;
    let perception = PerceptionServer::new(GrpcApi { service: service.clone() })
        .max_decoding_message_size(max)
        .max_encoding_message_size(max.max(64 << 20));

    let (stop_tx, stop_rx) = watch::channel(false);
    // Learner persistence: at most every `persist_every_s` seconds or `persist_every_frames` frames.
    let flusher = {
        let (store, learners, metrics, notify) = (store.clone(), learners.clone(), metrics.clone(), service.flush_signal().clone());
        let mut stop = stop_rx.clone();
        let period = Duration::from_secs_f64(cfg.learner.persist_every_s.max(0.05));
        tokio::spawn(async move {
            loop {
                tokio::select! {
                    _ = tokio::time::sleep(period) => {}
                    _ = notify.notified() => {}
                    _ = stop.wait_for(|s| *s) => break,
                }
                flush_learners(&store, &learners, &metrics).await;
            }
        })
    };
    let wait_stop = |mut rx: watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|s| *s).await;
    };
    // Connection limits (crate::serve::conn); TLS is done by the listeners.
    let limits = Limits::from(&cfg.server);
    let grpc_router = conn::grpc_server(&limits)
        .layer(tower::util::MapResponseLayer::new(client_errors_are_client_codes))
        .layer(tower::util::MapRequestLayer::new(crate::serve::api::grpc::stamp_arrival))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(perception);
    let grpc_task = match &tls {
        Some(t) => {
            let listener = TlsListener::new(grpc, t.grpc(), limits.handshake, "gRPC").map_err(ServerError::Http)?;
            let incoming = conn::grpc_incoming(listener, &limits);
            tokio::spawn(grpc_router.serve_with_incoming_shutdown(incoming, wait_stop(stop_rx.clone())))
        }
        None => {
            let incoming = conn::grpc_incoming(grpc, &limits);
            tokio::spawn(grpc_router.serve_with_incoming_shutdown(incoming, wait_stop(stop_rx.clone())))
        }
    };
    let app = http::router(service.clone());
    let http_task = match &tls {
        Some(t) => {
            let listener = TlsListener::new(http_listener, t.http(), limits.handshake, "HTTP").map_err(ServerError::Http)?;
            tokio::spawn(conn::serve_http(listener, app, limits, wait_stop(stop_rx.clone())))
        }
        None => tokio::spawn(conn::serve_http(http_listener, app, limits, wait_stop(stop_rx.clone()))),
    };

    // Load the models off the reactor; a failure is a start-up error.
    let loaded = tokio::task::spawn_blocking(move || loading.wait())
        .await
        .map_err(|e| ServerError::Startup(e.to_string()))?;
    if let Err(e) = loaded {
        let _ = stop_tx.send(true);
        let _ = flusher.await;
        store.close().await;
        return Err(ServerError::Startup(e));
    }
    service.set_ready();
    health.set_serving::<PerceptionServer<GrpcApi>>().await;
    health.set_service_status("", tonic_health::ServingStatus::Serving).await;
    tracing::info!(%grpc_addr, %http_addr, "serving");
    on_ready(grpc_addr, http_addr);

    shutdown.await;
    tracing::info!(inflight = service.inflight(), "shutting down");
    service.begin_shutdown();
    health.set_not_serving::<PerceptionServer<GrpcApi>>().await;
    health.set_service_status("", tonic_health::ServingStatus::NotServing).await;
    // Let in-flight work finish (bounded), then stop both servers.
    let grace = Duration::from_secs_f64(cfg.server.shutdown_grace_s.max(0.0));
    let deadline = tokio::time::Instant::now() + grace;
    while service.inflight() > 0 && tokio::time::Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let _ = stop_tx.send(true);
    let left = deadline
        .saturating_duration_since(tokio::time::Instant::now())
        .max(Duration::from_millis(200));
    match tokio::time::timeout(left, async { (grpc_task.await, http_task.await) }).await {
        Ok((g, h)) => {
            if let Ok(Err(e)) = g {
                return Err(ServerError::Grpc(e));
            }
            if let Ok(Err(e)) = h {
                return Err(ServerError::Http(e));
            }
        }
        Err(_) => tracing::warn!("grace period over; closing remaining connections"),
    }
    let _ = flusher.await;
    flush_learners(&store, &learners, &metrics).await;
    store.close().await;
    tracing::info!("stopped");
    Ok(())
}

/// Resolves on SIGTERM or SIGINT.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}
