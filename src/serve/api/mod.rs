//! Thin transport layers over [`crate::serve::service::Service`]: protobuf/JSON ↔ service types, and
//! service errors → gRPC status codes / HTTP status codes. No pipeline logic lives here.

pub mod grpc;
pub mod http;
