//! Connection limits of both listeners, so that idle, slow or half-open clients cannot hold the
//! sidecar's sockets: at most `server.max_connections` open connections per listener, bounded
//! handshakes, an HTTP/1 header-read timeout, HTTP/2 keep-alive pings and a per-connection
//! stream limit.
//!
//! What hyper, hyper-util and tonic provide is only configured here: the header-read timeout
//! (hyper-util's auto-detecting builder applies it to a new connection's first bytes too), HTTP/2
//! keep-alive and `SETTINGS_MAX_CONCURRENT_STREAMS`, the TLS handshake bound
//! ([`crate::serve::tls::TlsListener`]). Written here is what they lack: the cap (a semaphore
//! around accept; the permit travels with the connection and frees its slot when it closes) and,
//! on the gRPC listener, a bound on the HTTP/2 client preface. tonic serves gRPC over HTTP/2
//! only, and hyper's HTTP/2 server waits for a client's preface (and h2 for its first SETTINGS
//! frame) without a timer; keep-alive pings start only after that.

use std::convert::Infallible;
use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use axum::serve::Listener;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use hyper_util::server::graceful::GracefulShutdown;
use hyper_util::service::TowerToHyperService;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::sync::{mpsc, OwnedSemaphorePermit, Semaphore};
use tokio_stream::wrappers::ReceiverStream;

use crate::serve::service::ServerConfig;

/// The HTTP/2 client connection preface (RFC 9113 §3.4), 24 bytes, which the client must follow
/// with a SETTINGS frame: its 9-byte frame header completes the part of the handshake that is
/// bounded here (the rest is h2's, and keep-alive's once the connection runs).
pub const PREFACE_AND_SETTINGS_HEADER: usize = 24 + 9;

/// The `[server]` connection settings.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    pub header_read: Duration,
    pub handshake: Duration,
    pub keepalive_interval: Duration,
    pub keepalive_timeout: Duration,
    pub max_connections: usize,
    pub max_streams: u32,
}

impl From<&ServerConfig> for Limits {
    fn from(c: &ServerConfig) -> Self {
        let secs = |s: f64| Duration::try_from_secs_f64(s).unwrap_or(Duration::from_secs(10));
        Limits {
            header_read: secs(c.header_read_timeout_s),
            handshake: secs(c.handshake_timeout_s),
            keepalive_interval: secs(c.keepalive_interval_s),
            keepalive_timeout: secs(c.keepalive_timeout_s),
            max_connections: c.max_connections.max(1),
            max_streams: c.max_streams_per_connection.max(1),
        }
    }
}

/// An accepted connection that holds one of its listener's slots until it is dropped; on the
/// gRPC listener it also fails its reads once [`Limits::handshake`] has passed before the first
/// [`PREFACE_AND_SETTINGS_HEADER`] bytes came (the server then closes it).
pub struct Guarded<IO> {
    io: IO,
    _slot: OwnedSemaphorePermit,
    preface: Option<Preface>,
}

struct Preface {
    deadline: Pin<Box<tokio::time::Sleep>>,
    left: usize,
}

impl<IO> Guarded<IO> {
    fn new(io: IO, slot: OwnedSemaphorePermit, preface_within: Option<Duration>) -> Self {
        Guarded {
            io,
            _slot: slot,
            preface: preface_within.map(|d| Preface {
                deadline: Box::pin(tokio::time::sleep(d)),
                left: PREFACE_AND_SETTINGS_HEADER,
            }),
        }
    }
}

fn preface_timeout() -> io::Error {
    io::Error::new(
        io::ErrorKind::TimedOut,
        "no HTTP/2 client preface and SETTINGS within server.handshake_timeout_s",
    )
}

impl<IO: AsyncRead + Unpin> AsyncRead for Guarded<IO> {
    fn poll_read(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        let before = buf.filled().len();
        let polled = Pin::new(&mut this.io).poll_read(cx, buf);
        let Some(p) = &mut this.preface else { return polled };
        match polled {
            Poll::Ready(Ok(())) => {
                let n = buf.filled().len() - before;
                p.left = p.left.saturating_sub(n);
                if p.left == 0 || n == 0 {
                    this.preface = None; // handshake bytes complete, or end of stream
                } else if tokio::time::Instant::now() >= p.deadline.deadline() {
                    return Poll::Ready(Err(preface_timeout())); // trickled too slowly
                }
                Poll::Ready(Ok(()))
            }
            // Register the deadline's waker beside the socket's.
            Poll::Pending if p.deadline.as_mut().poll(cx).is_ready() => Poll::Ready(Err(preface_timeout())),
            other => other,
        }
    }
}

impl<IO: AsyncWrite + Unpin> AsyncWrite for Guarded<IO> {
    fn poll_write(self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().io).poll_write(cx, buf)
    }
    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().io).poll_flush(cx)
    }
    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().io).poll_shutdown(cx)
    }
    fn poll_write_vectored(self: Pin<&mut Self>, cx: &mut Context<'_>, bufs: &[io::IoSlice<'_>]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().io).poll_write_vectored(cx, bufs)
    }
    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }
}

impl<IO: tonic::transport::server::Connected> tonic::transport::server::Connected for Guarded<IO> {
    type ConnectInfo = IO::ConnectInfo;
    fn connect_info(&self) -> Self::ConnectInfo {
        self.io.connect_info()
    }
}

/// A listener whose `accept` first waits for a free slot: at the cap, new connections wait in
/// the kernel's backlog (nothing is accepted, no descriptor is used) until one closes.
pub struct Capped<L> {
    inner: L,
    slots: Arc<Semaphore>,
    preface_within: Option<Duration>,
}

impl<L> Capped<L> {
    /// `preface_within`: bound the HTTP/2 client preface (the gRPC listener).
    pub fn new(inner: L, max_connections: usize, preface_within: Option<Duration>) -> Self {
        Capped {
            inner,
            slots: Arc::new(Semaphore::new(max_connections.max(1))),
            preface_within,
        }
    }
}

impl<L> Listener for Capped<L>
where
    L: Listener,
    L::Io: Unpin,
{
    type Io = Guarded<L::Io>;
    type Addr = L::Addr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        let Ok(slot) = self.slots.clone().acquire_owned().await else {
            return std::future::pending().await; // the semaphore is never closed
        };
        let (io, addr) = self.inner.accept().await;
        (Guarded::new(io, slot, self.preface_within), addr)
    }

    fn local_addr(&self) -> io::Result<Self::Addr> {
        self.inner.local_addr()
    }
}

/// The gRPC listener's connections for tonic's `serve_with_incoming_shutdown`: capped, with the
/// client preface bounded. Accepting stops (and the listener closes) when tonic drops the stream.
pub fn grpc_incoming<L>(listener: L, limits: &Limits) -> ReceiverStream<Result<Guarded<L::Io>, Infallible>>
where
    L: Listener,
    L::Io: Unpin,
{
    let (tx, rx) = mpsc::channel(1);
    let mut capped = Capped::new(listener, limits.max_connections, Some(limits.handshake));
    tokio::spawn(async move {
        loop {
            let io = tokio::select! {
                (io, _) = capped.accept() => io,
                _ = tx.closed() => return,
            };
            if tx.send(Ok(io)).await.is_err() {
                return;
            }
        }
    });
    ReceiverStream::new(rx)
}

/// tonic's server with the keep-alive and stream settings (TLS is done by the listener).
pub fn grpc_server(limits: &Limits) -> tonic::transport::Server {
    tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(limits.keepalive_interval))
        .http2_keepalive_timeout(Some(limits.keepalive_timeout))
        .max_concurrent_streams(limits.max_streams)
        .initial_stream_window_size(Some(STREAM_WINDOW_BYTES))
        .initial_connection_window_size(Some(CONNECTION_WINDOW_BYTES))
}

/// HTTP/2 flow-control windows of the gRPC listener (and the project's clients): a raw stereo
/// frame (two 1242×375 BGR images, 2.8 MB) arrives without waiting for the receiver's window
/// updates, which HTTP/2's default 64 KiB would make it do some 40 times per frame.
pub const STREAM_WINDOW_BYTES: u32 = 4 << 20;
pub const CONNECTION_WINDOW_BYTES: u32 = 8 << 20;

/// Serves `app` on the HTTP listener (HTTP/1.1 and h2c, detected per connection) with the
/// limits, until `shutdown` resolves; then stops accepting and lets open connections finish
/// (HTTP/1 idle ones close at once, HTTP/2 ones get GOAWAY).
pub async fn serve_http<L>(listener: L, app: axum::Router, limits: Limits, shutdown: impl Future<Output = ()>) -> io::Result<()>
where
    L: Listener,
    L::Io: Unpin,
{
    let mut builder = auto::Builder::new(TokioExecutor::new());
    builder.http1().timer(TokioTimer::new()).header_read_timeout(limits.header_read);
    builder
        .http2()
        .timer(TokioTimer::new())
        .keep_alive_interval(limits.keepalive_interval)
        .keep_alive_timeout(limits.keepalive_timeout)
        .max_concurrent_streams(limits.max_streams);
    let graceful = GracefulShutdown::new();
    let mut listener = Capped::new(listener, limits.max_connections, None);
    let mut shutdown = std::pin::pin!(shutdown);
    loop {
        let (io, _) = tokio::select! {
            c = listener.accept() => c,
            _ = &mut shutdown => break,
        };
        let conn = builder.serve_connection(TokioIo::new(io), TowerToHyperService::new(app.clone()));
        let conn = graceful.watch(conn.into_owned());
        tokio::spawn(async move {
            if let Err(e) = conn.await {
                tracing::debug!(error = %e, "HTTP connection closed");
            }
        });
    }
    drop(listener);
    graceful.shutdown().await;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    use tokio::time::Instant;

    fn guarded(io: tokio::io::DuplexStream, within: Duration) -> Guarded<tokio::io::DuplexStream> {
        let slots = Arc::new(Semaphore::new(1));
        let slot = slots.try_acquire_owned().unwrap();
        Guarded::new(io, slot, Some(within))
    }

    // Paused time: the runtime's clock moves only by the sleeps and the deadline itself, so
    // every instant below is exact, whatever the machine's load.
    #[tokio::test(start_paused = true)]
    async fn the_preface_must_arrive_in_time_even_when_trickled() {
        // Complete in time: reads go on past the deadline.
        let (mut client, server) = tokio::io::duplex(1024);
        let mut g = guarded(server, Duration::from_millis(200));
        client.write_all(&[0u8; PREFACE_AND_SETTINGS_HEADER]).await.unwrap();
        let mut buf = [0u8; 64];
        assert_eq!(g.read(&mut buf).await.unwrap(), PREFACE_AND_SETTINGS_HEADER);
        tokio::time::sleep(Duration::from_millis(300)).await;
        client.write_all(b"later").await.unwrap();
        assert_eq!(g.read(&mut buf).await.unwrap(), 5);

        // Nothing at all: the read fails at the deadline, not before and not after.
        let (_client, server) = tokio::io::duplex(1024);
        let mut g = guarded(server, Duration::from_millis(100));
        let t = Instant::now();
        let e = g.read(&mut buf).await.unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::TimedOut);
        assert_eq!(t.elapsed(), Duration::from_millis(100));

        // All but the last byte in time, the last one just before the deadline: accepted.
        let (mut client, server) = tokio::io::duplex(1024);
        let mut g = guarded(server, Duration::from_millis(100));
        client.write_all(&[0u8; PREFACE_AND_SETTINGS_HEADER - 1]).await.unwrap();
        assert_eq!(g.read(&mut buf).await.unwrap(), PREFACE_AND_SETTINGS_HEADER - 1);
        tokio::time::sleep(Duration::from_millis(99)).await;
        client.write_all(b"P").await.unwrap();
        assert_eq!(g.read(&mut buf).await.unwrap(), 1);
        tokio::time::sleep(Duration::from_millis(50)).await;
        client.write_all(b"after").await.unwrap();
        assert_eq!(g.read(&mut buf).await.unwrap(), 5, "the bound ends with the handshake bytes");

        // A byte every 20 ms: bytes read at 0, 20, 40, 60 and 80 ms are taken; the one read at
        // 100 ms, the deadline, fails.
        let (mut client, server) = tokio::io::duplex(1024);
        let mut g = guarded(server, Duration::from_millis(100));
        let t = Instant::now();
        let mut failed = None;
        for i in 0..PREFACE_AND_SETTINGS_HEADER {
            client.write_all(b"P").await.unwrap();
            match g.read(&mut buf).await {
                Ok(1) => tokio::time::sleep(Duration::from_millis(20)).await,
                Ok(n) => panic!("read {n}"),
                Err(e) => {
                    assert_eq!(e.kind(), io::ErrorKind::TimedOut);
                    failed = Some(i);
                    break;
                }
            }
        }
        assert_eq!(failed, Some(5));
        assert_eq!(t.elapsed(), Duration::from_millis(100));
    }
}
