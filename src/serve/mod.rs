//! The sidecar: everything between a socket and the pipeline.
//!
//! - [`service`] — transport-neutral core: the bounded worker pool, admission, deadlines,
//!   panic isolation; each worker owns a [`crate::pipeline::Pipeline`] (shared with its depth
//!   thread when streams are pipelined).
//! - [`stream`] — one `DetectStream`: frames in order, the next frame's depth while this one is
//!   in detection, the stream's state handed from frame to frame.
//! - [`api`] — thin gRPC ([`api::grpc`]) and HTTP ([`api::http`]) layers over the service.
//! - [`server`] — listeners, readiness, learner persistence, graceful shutdown.
//! - [`metrics`] — every Prometheus metric, registered once.
//! - [`tls`] — optional TLS / mutual TLS for both listeners.
//! - [`client`] — the project's own clients' connections (`http://`, `https://`, mutual TLS).
//! - [`conn`] — connection limits of both listeners (cap, handshake, header-read and keep-alive
//!   timeouts, streams per connection).
//! - [`foxglove`] — the live Foxglove WebSocket view, a frame observer beside the transports.
//! - [`tracks`] — the tracks of each stream (per camera) and of the unary calls' `stream_id`s.

pub mod api;
pub mod client;
pub mod conn;
pub mod foxglove;
pub mod metrics;
pub mod server;
pub mod service;
pub mod stream;
pub mod tls;
pub mod tracks;
