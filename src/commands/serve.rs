//! `farsight serve`: binds the listeners the configuration (or the flags) name, optionally starts
//! the live Foxglove view, and runs the sidecar ([`crate::serve::server::run`]) until SIGTERM/SIGINT.

use std::path::PathBuf;
use std::sync::Arc;

use clap::Args;

use crate::commands::args::{self, ArgsError};
use crate::config::Config;
use crate::serve::foxglove::{LiveError, LiveView};
use crate::serve::server::{self, ServerError};

#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    /// gRPC listen address (default: server.grpc_addr).
    #[arg(long)]
    pub grpc_addr: Option<String>,
    /// HTTP listen address (default: server.http_addr).
    #[arg(long)]
    pub http_addr: Option<String>,
    /// Learner SQLite database (default: learner.db, else ~/.local/state/farsight/learner.db).
    #[arg(long)]
    pub db: Option<PathBuf>,
    /// Move an unusable learner database aside and start anew.
    #[arg(long)]
    pub reset_learner: bool,
    /// Accept ImportLearner (it overwrites learned state; off by default).
    #[arg(long)]
    pub allow_import: bool,
    /// Publish every answered frame over the Foxglove WebSocket protocol here (a live view in
    /// Foxglove); without a value 127.0.0.1:8765. Off by default.
    #[arg(long, num_args = 0..=1, default_missing_value = "127.0.0.1:8765")]
    pub foxglove_addr: Option<std::net::SocketAddr>,
}

#[derive(Debug, thiserror::Error)]
pub enum ServeCmdError {
    #[error(transparent)]
    Args(#[from] ArgsError),
    #[error(transparent)]
    Live(#[from] LiveError),
    /// `key` is the configuration key of the address (`server.grpc_addr`).
    #[error("{key}: cannot bind {addr}: {source}")]
    Bind {
        key: &'static str,
        addr: String,
        source: std::io::Error,
    },
    #[error(transparent)]
    Server(#[from] ServerError),
}

pub fn command(mut cfg: Config, a: &ServeArgs) -> Result<(), ServeCmdError> {
    if let Some(g) = &a.grpc_addr {
        cfg.server.grpc_addr = g.clone();
    }
    if let Some(h) = &a.http_addr {
        cfg.server.http_addr = h.clone();
    }
    if let Some(db) = &a.db {
        cfg.learner.db = db.display().to_string();
    }
    let summary = crate::commands::doctor::inspect(&cfg, &Default::default());
    crate::commands::doctor::log(&summary);
    let models = summary.models;
    let (reset_learner, allow_import) = (a.reset_learner, a.allow_import);
    let foxglove_addr = a.foxglove_addr;
    args::runtime()?.block_on(async move {
        let live = match foxglove_addr {
            Some(addr) => Some(LiveView::start(addr).await?),
            None => None,
        };
        let opts = server::RunOptions {
            reset_learner,
            allow_import,
            observer: live.clone().map(|l| l as Arc<dyn crate::serve::service::FrameObserver>),
            models,
        };
        let foxglove = live.as_ref().map(|l| format!(" foxglove={}", l.addr())).unwrap_or_default();
        let bind = |key: &'static str, addr: String| async move {
            tokio::net::TcpListener::bind(&addr)
                .await
                .map_err(|source| ServeCmdError::Bind { key, addr, source })
        };
        let grpc = bind("server.grpc_addr", cfg.server.grpc_addr.clone()).await?;
        let http = bind("server.http_addr", cfg.server.http_addr.clone()).await?;
        server::run(cfg, grpc, http, opts, server::shutdown_signal(), |g, h| {
            use std::io::Write;
            println!("farsight serving grpc={g} http={h}{foxglove}");
            let _ = std::io::stdout().flush();
        })
        .await?;
        if let Some(l) = live {
            l.stop().await;
        }
        Ok(())
    })
}
