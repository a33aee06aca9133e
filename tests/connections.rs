//! Idle, slow and half-open connections against the real `farsight serve` binary, with real
//! sockets, and short limits so the test is quick: `header_read_timeout_s`, `handshake_timeout_s`
//! = 2, HTTP/2 keep-alive 1 s + 1 s, `max_connections` = 1200 per listener,
//! `max_streams_per_connection` = 50.
//!
//! 1. 2200 idle connections: 1000 partial HTTP/1.1 headers on the HTTP listener, 1000 HTTP/2
//!    prefaces without SETTINGS on the gRPC listener, and 50 each of an h2c preface without
//!    SETTINGS on HTTP, a preface with SETTINGS then silence (pings unanswered) on gRPC, half a
//!    preface on gRPC, and HTTP/1 on gRPC (refused at once). Every other one is closed by the
//!    server after its timeout (never before, not much after), HTTP/1 on gRPC before any
//!    timeout could fire, both listeners advertise the stream limit, health keeps answering on
//!    fresh and on long-lived connections, and the server's descriptors go back to where they were.
//! 2. At the cap (a server whose idle connections outlast the phase, 60 s): 1258 idle connections
//!    on the HTTP listener (cap 1200, one slot held by a long-lived client) get 1200 descriptors
//!    and no more; the long-lived clients keep being served; the connections beyond the cap, and
//!    a fresh `/healthz`, wait in the backlog until the client closes idle ones, and then are
//!    accepted. Every check there is an ordering or a count, never a clock.
//! 3. With TLS on both listeners: connections that never start TLS are closed at the handshake
//!    timeout; connections that finish the handshake (ALPN `h2` on gRPC, `http/1.1` on HTTP) and
//!    then send nothing are closed at the preface bound (gRPC) and the header-read timeout (HTTP):
//!    the limits see the decrypted stream.
//!
//! Times are taken from just before the client's `connect`, so a close can never come before
//! its timeout (the server's timers start at accept, later); how late it may come is sized from
//! what this machine (AMD EPYC, 2 cores) measured with a parallel build at nice 19 ([`LATE_S`]).
//!
//! The test raises its own RLIMIT_NOFILE soft limit (to the hard limit, at most 16384) for the
//! ~2200 client sockets; the server, its child, inherits it.

mod common;

use std::io::BufRead;
use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

const TIMEOUT_S: f64 = 2.0;
/// How long after its timeout a connection may be closed (from before its connect). Measured on
/// this machine (AMD EPYC, 2 cores), the test at nice 19 beside parallel builds (load 5-7), 6
/// runs: at most 1.03 s past the timeout for plain connections (a SYN the full accept queue
/// dropped, sent again after 1 s) and 0.95 s with TLS, 0.04 s on an idle machine; the window is
/// three times the worst.
const LATE_S: f64 = 3.0;
/// The slowest health round a long-lived client may see while the idle connections are open.
/// Measured as above: at most 0.04 s; the window is 1 s, half the idle timeout (a server stalled
/// by its idle connections would stall until they time out).
const SLOWEST_HEALTH_S: f64 = 1.0;
const CAP: usize = 1200;
const STREAMS: u32 = 50;
const PREFACE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";
/// An empty SETTINGS frame: length 0, type 4, no flags, stream 0.
const EMPTY_SETTINGS: [u8; 9] = [0, 0, 0, 4, 0, 0, 0, 0, 0];

fn raise_nofile() {
    let mut l = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit/setrlimit with a valid pointer to a local struct.
    unsafe {
        assert_eq!(libc::getrlimit(libc::RLIMIT_NOFILE, &mut l), 0);
        let want = l.rlim_max.min(16384);
        if l.rlim_cur < want {
            l.rlim_cur = want;
            assert_eq!(libc::setrlimit(libc::RLIMIT_NOFILE, &l), 0);
        }
    }
    assert!(
        l.rlim_cur >= 4096,
        "RLIMIT_NOFILE {} (hard {}) is too small for this test",
        l.rlim_cur,
        l.rlim_max
    );
}

struct Server {
    child: Child,
    grpc: SocketAddr,
    http: SocketAddr,
    _stdout: std::io::BufReader<std::process::ChildStdout>,
}

impl Server {
    /// A server whose header-read and handshake timeouts are `timeout_s`.
    fn start(timeout_s: f64) -> Server {
        let dir = common::temp_db().with_extension("d");
        std::fs::create_dir_all(&dir).unwrap();
        let config = dir.join("connections.toml");
        std::fs::write(
            &config,
            format!(
                "[server]\nheader_read_timeout_s = {timeout_s}\nhandshake_timeout_s = {timeout_s}\nkeepalive_interval_s = 1.0\n\
                 keepalive_timeout_s = 1.0\nmax_connections = {CAP}\nmax_streams_per_connection = {STREAMS}\n"
            ),
        )
        .unwrap();
        let mut child = Command::new(env!("CARGO_BIN_EXE_farsight"))
            .arg("--config")
            .arg(&config)
            .args(["serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--db"])
            .arg(dir.join("learner.db"))
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        out.read_line(&mut line).unwrap();
        let addr = |k: &str| -> SocketAddr {
            let w = line.split_whitespace().find_map(|w| w.strip_prefix(k));
            w.unwrap_or_else(|| panic!("no {k} in {line:?}")).parse().unwrap()
        };
        Server {
            grpc: addr("grpc="),
            http: addr("http="),
            child,
            _stdout: out,
        }
    }

    fn fds(&self) -> usize {
        std::fs::read_dir(format!("/proc/{}/fd", self.child.id())).unwrap().count()
    }

    fn stop(mut self) {
        // SAFETY: kill(2) on our own child's pid.
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM);
        }
        let t = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                assert!(s.success(), "server exited with {s}");
                return;
            }
            assert!(t.elapsed() < Duration::from_secs(30), "server did not stop");
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
enum Kind {
    /// HTTP listener: a request line and part of the headers.
    Http1Partial,
    /// gRPC listener: the HTTP/2 preface, no SETTINGS.
    H2PrefaceGrpc,
    /// HTTP listener: an h2c preface, no SETTINGS.
    H2PrefaceHttp,
    /// gRPC listener: preface and SETTINGS, then silence (keep-alive pings unanswered).
    H2SilentGrpc,
    /// gRPC listener: the first 16 bytes of the preface.
    PartialPrefaceGrpc,
    /// gRPC listener: HTTP/1, not a preface: refused at once.
    Http1Grpc,
}

impl Kind {
    fn bytes(self) -> Vec<u8> {
        match self {
            Kind::Http1Partial => b"GET /healthz HTTP/1.1\r\nHost: farsight\r\nUser-Agent: slo".to_vec(),
            Kind::H2PrefaceGrpc | Kind::H2PrefaceHttp => PREFACE.to_vec(),
            Kind::H2SilentGrpc => [PREFACE, &EMPTY_SETTINGS].concat(),
            Kind::PartialPrefaceGrpc => PREFACE[..16].to_vec(),
            Kind::Http1Grpc => b"GET / HTTP/1.1\r\n".to_vec(),
        }
    }
}

/// How one idle connection ended: seconds from just before the client's connect (the server's
/// timers start at accept, later) to the server's close, and the first bytes it sent.
struct Closed {
    kind: Kind,
    after_s: Option<f64>,
    first: Vec<u8>,
}

/// Connects, writes `kind`'s bytes, then only reads (never answers) until the server closes.
async fn idle(addr: SocketAddr, kind: Kind, written: Arc<AtomicUsize>) -> Closed {
    let t = Instant::now();
    let mut s = TcpStream::connect(addr).await.unwrap_or_else(|e| panic!("connect {addr}: {e}"));
    s.write_all(&kind.bytes()).await.unwrap();
    written.fetch_add(1, Ordering::SeqCst);
    let mut first = Vec::new();
    let mut buf = [0u8; 4096];
    let read_all = async {
        loop {
            match s.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(n) => {
                    if first.len() < 256 {
                        first.extend_from_slice(&buf[..n]);
                    }
                }
            }
        }
    };
    let after_s = tokio::time::timeout(Duration::from_secs(30), read_all)
        .await
        .ok()
        .map(|_| t.elapsed().as_secs_f64());
    Closed { kind, after_s, first }
}

/// SETTINGS_MAX_CONCURRENT_STREAMS from the first frame the server sent, if it is SETTINGS.
fn max_concurrent_streams(bytes: &[u8]) -> Option<u32> {
    if bytes.len() < 9 {
        return None;
    }
    let (len, kind) = (u32::from_be_bytes([0, bytes[0], bytes[1], bytes[2]]) as usize, bytes[3]);
    if kind != 4 || bytes.len() < 9 + len {
        return None;
    }
    bytes[9..9 + len]
        .chunks(6)
        .find(|c| c[..2] == [0, 3])
        .map(|c| u32::from_be_bytes([c[2], c[3], c[4], c[5]]))
}

/// One HTTP/1.1 GET on a kept-alive connection; the status code.
async fn keepalive_get(s: &mut TcpStream, path: &str) -> u16 {
    s.write_all(format!("GET {path} HTTP/1.1\r\nHost: farsight\r\n\r\n").as_bytes())
        .await
        .unwrap();
    let mut head = Vec::new();
    let mut b = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        assert_eq!(s.read(&mut b).await.unwrap(), 1, "connection closed mid-answer");
        head.push(b[0]);
    }
    let head = String::from_utf8(head).unwrap();
    let len: usize = head
        .lines()
        .find_map(|l| {
            l.to_ascii_lowercase()
                .strip_prefix("content-length:")
                .map(|v| v.trim().parse().unwrap())
        })
        .expect("content-length");
    let mut body = vec![0u8; len];
    s.read_exact(&mut body).await.unwrap();
    head.split_whitespace().nth(1).unwrap().parse().unwrap()
}

async fn grpc_health(ch: tonic::transport::Channel) -> bool {
    let mut h = tonic_health::pb::health_client::HealthClient::new(ch);
    let r = h.check(tonic_health::pb::HealthCheckRequest { service: String::new() }).await;
    r.is_ok_and(|r| r.into_inner().status == tonic_health::pb::health_check_response::ServingStatus::Serving as i32)
}

/// Long-lived clients, one per listener, that ask for health every 300 ms until stopped; they
/// return how many answers they got and the slowest one.
fn long_lived(server: &Server, stop: tokio::sync::watch::Receiver<bool>) -> tokio::task::JoinHandle<(usize, f64)> {
    let (http, grpc) = (server.http, server.grpc);
    tokio::spawn(async move {
        let mut s = TcpStream::connect(http).await.unwrap();
        let ch = tonic::transport::Channel::from_shared(format!("http://{grpc}"))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let (mut n, mut slowest) = (0, 0.0f64);
        while !*stop.borrow() {
            let t = Instant::now();
            assert_eq!(keepalive_get(&mut s, "/healthz").await, 200);
            assert!(grpc_health(ch.clone()).await, "gRPC health on a long-lived channel");
            slowest = slowest.max(t.elapsed().as_secs_f64());
            n += 1;
            tokio::time::sleep(Duration::from_millis(300)).await;
        }
        (n, slowest)
    })
}

/// Opens `conns` in batches of 100, each once the server has accepted most of the batch before
/// (at most `accepts` in all; the wait is bounded), so that the listen backlog (1024) never
/// overflows: a connection dropped from a full accept queue looks open to the client but reaches
/// the server only after SYN-ACK retransmissions, seconds later.
async fn open_paced(
    set: &mut tokio::task::JoinSet<Closed>,
    conns: Vec<(Kind, SocketAddr)>,
    server: &Server,
    baseline: usize,
    accepts: usize,
    written: &Arc<AtomicUsize>,
) {
    let start = Instant::now();
    let mut opened = 0;
    for batch in conns.chunks(100) {
        for &(kind, addr) in batch {
            set.spawn(idle(addr, kind, written.clone()));
        }
        opened += batch.len();
        let t = Instant::now();
        while written.load(Ordering::SeqCst) < opened
            || (server.fds() + 100 < baseline + opened.min(accepts) && t.elapsed() < Duration::from_millis(500))
        {
            assert!(start.elapsed() < Duration::from_secs(30), "connecting took over 30 s");
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }
}

/// Waits (bounded) until the server holds at most `max` descriptors.
async fn settle_fds(server: &Server, max: usize) -> usize {
    let t = Instant::now();
    loop {
        let n = server.fds();
        if n <= max || t.elapsed() > Duration::from_secs(5) {
            return n;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[test]
fn idle_connections_are_closed_at_their_timeouts_and_health_goes_on() {
    raise_nofile();
    let server = Server::start(TIMEOUT_S);
    let rt = common::rt();
    rt.block_on(async {
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let clients = long_lived(&server, stop_rx);
        tokio::time::sleep(Duration::from_millis(500)).await;
        let baseline = server.fds();

        // 2200 idle connections on both listeners.
        let start = Instant::now();
        let written = Arc::new(AtomicUsize::new(0));
        let mut set = tokio::task::JoinSet::new();
        let plan = [
            (Kind::Http1Partial, server.http, 1000),
            (Kind::H2PrefaceGrpc, server.grpc, 1000),
            (Kind::H2PrefaceHttp, server.http, 50),
            (Kind::H2SilentGrpc, server.grpc, 50),
            (Kind::PartialPrefaceGrpc, server.grpc, 50),
            (Kind::Http1Grpc, server.grpc, 50),
        ];
        let total: usize = plan.iter().map(|p| p.2).sum();
        let conns: Vec<(Kind, SocketAddr)> = plan.iter().flat_map(|&(k, a, n)| std::iter::repeat_n((k, a), n)).collect();
        open_paced(&mut set, conns, &server, baseline, total, &written).await;
        let connected_s = start.elapsed().as_secs_f64();
        let open_fds = server.fds();
        // Health on fresh connections while they are open.
        let t = Instant::now();
        let http = server.http;
        let (code, _) = tokio::task::spawn_blocking(move || common::http_get(http, "/healthz")).await.unwrap().expect("/healthz");
        assert_eq!(code, 200);
        let ch = tonic::transport::Channel::from_shared(format!("http://{}", server.grpc)).unwrap().connect().await.unwrap();
        assert!(grpc_health(ch).await, "gRPC health on a fresh connection");
        let fresh_health_s = t.elapsed().as_secs_f64();
        let mut closed = Vec::new();
        while let Some(c) = set.join_next().await {
            closed.push(c.unwrap());
        }
        let mut by_kind = std::collections::BTreeMap::<Kind, (usize, f64, f64)>::new();
        for c in &closed {
            let after = c.after_s.unwrap_or_else(|| panic!("{:?}: still open after 30 s", c.kind));
            let e = by_kind.entry(c.kind).or_insert((0, f64::MAX, 0.0));
            *e = (e.0 + 1, e.1.min(after), e.2.max(after));
        }
        eprintln!(
            "{total} idle connections written in {connected_s:.2} s; server fds {baseline} -> {open_fds}; fresh health answered in {fresh_health_s:.2} s"
        );
        let timed = by_kind.iter().filter(|(k, _)| **k != Kind::Http1Grpc);
        let first_timeout = timed.clone().map(|(_, v)| v.1).fold(f64::MAX, f64::min);
        for (kind, (n, lo, hi)) in &by_kind {
            eprintln!("  {kind:?}: {n} closed by the server after {lo:.2}..{hi:.2} s");
            if *kind == Kind::Http1Grpc {
                // Refused at once: before any connection's timeout could close it.
                assert!(*hi < first_timeout, "HTTP/1 on the gRPC listener: closed after {hi:.2} s, a timeout at {first_timeout:.2} s");
                continue;
            }
            // Closed by the timeout (2 s; keep-alive 1 s + 1 s): never before it, not long after.
            assert!(*lo >= TIMEOUT_S - 0.001 && *hi <= TIMEOUT_S + LATE_S, "{kind:?}: closed after {lo:.3}..{hi:.3} s");
        }
        assert_eq!(by_kind.len(), plan.len());
        for (kind, first) in [(Kind::H2PrefaceGrpc, "gRPC"), (Kind::H2PrefaceHttp, "HTTP")] {
            let c = closed.iter().find(|c| c.kind == kind).unwrap();
            assert_eq!(max_concurrent_streams(&c.first), Some(STREAMS), "{first} listener's SETTINGS: {:?}", c.first);
        }
        let after_fds = settle_fds(&server, baseline + 2).await;
        assert!(after_fds <= baseline + 2, "server fds {baseline} before, {after_fds} after all closed");

        let _ = stop_tx.send(true);
        let (n, slowest) = clients.await.unwrap();
        eprintln!("long-lived HTTP and gRPC clients: {n} health rounds, slowest {slowest:.2} s");
        // Every round was answered (the client asserts it); rounds went on all along.
        assert!(n >= 3 && slowest < SLOWEST_HEALTH_S, "{n} rounds, slowest {slowest:.2} s");
    });
    server.stop();
}

/// Connects, writes a partial HTTP/1.1 header, counts itself written, and holds the connection
/// until `close` reaches its index; then closes it.
async fn hold(addr: SocketAddr, index: usize, written: Arc<AtomicUsize>, mut close: tokio::sync::watch::Receiver<usize>) {
    let mut s = TcpStream::connect(addr).await.unwrap_or_else(|e| panic!("connect {addr}: {e}"));
    s.write_all(&Kind::Http1Partial.bytes()).await.unwrap();
    written.fetch_add(1, Ordering::SeqCst);
    let _ = close.wait_for(|&n| n > index).await;
}

/// Waits (bounded) until `f` holds; whether it did.
async fn wait_for(limit: Duration, mut f: impl FnMut() -> bool) -> bool {
    let t = Instant::now();
    while !f() {
        if t.elapsed() > limit {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    true
}

#[test]
fn at_the_cap_new_connections_wait_in_the_backlog_until_a_slot_frees() {
    raise_nofile();
    // Idle connections outlast the phase (60 s; opening them took up to 5 s under load here), so
    // that slots free only when this client closes connections.
    let server = Server::start(60.0);
    let rt = common::rt();
    rt.block_on(async {
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let clients = long_lived(&server, stop_rx);
        tokio::time::sleep(Duration::from_millis(500)).await;
        let baseline = server.fds();
        let pid = server.child.id();
        let (sampling, sampler_stop) = tokio::sync::watch::channel(false);
        let sampler = tokio::spawn(async move {
            let mut peak = 0;
            while !*sampler_stop.borrow() {
                peak = peak.max(std::fs::read_dir(format!("/proc/{pid}/fd")).map_or(0, |d| d.count()));
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            peak
        });

        // The long-lived client holds one slot of the HTTP listener: CAP - 1 are accepted, 59 wait.
        let flood = CAP - 1 + 59;
        let written = Arc::new(AtomicUsize::new(0));
        let (close_tx, close_rx) = tokio::sync::watch::channel(0usize);
        let start = Instant::now();
        let mut set = tokio::task::JoinSet::new();
        for batch in (0..flood).collect::<Vec<_>>().chunks(100) {
            for &i in batch {
                set.spawn(hold(server.http, i, written.clone(), close_rx.clone()));
            }
            // Paced so that the listen backlog (1024) never overflows (see open_paced).
            let opened = batch[batch.len() - 1] + 1;
            let accepted = || server.fds() + 100 >= baseline + opened.min(CAP - 1);
            assert!(
                wait_for(Duration::from_secs(30), || written.load(Ordering::SeqCst) >= opened && accepted()).await,
                "{opened} connections not written and accepted within 30 s"
            );
        }
        let connected_s = start.elapsed().as_secs_f64();
        let full = wait_for(Duration::from_secs(30), || server.fds() >= baseline + CAP - 1).await;
        let at_cap = server.fds();
        assert!(full, "the cap was not reached: server fds {at_cap} (baseline {baseline}, cap {CAP})");
        // A fresh /healthz at the cap waits for a slot: not answered while none is free (given
        // half a second to go wrong), answered once the client closes idle connections.
        let http = server.http;
        let fresh = tokio::task::spawn_blocking(move || (common::http_get(http, "/healthz"), Instant::now()));
        tokio::time::sleep(Duration::from_millis(500)).await;
        assert!(!fresh.is_finished(), "a fresh /healthz was answered with every slot taken");
        assert!(server.fds() <= baseline + CAP + 1, "connections beyond the cap got descriptors: {}", server.fds());
        let freed_at = Instant::now();
        let _ = close_tx.send(100);
        let (answer, fresh_at) = fresh.await.unwrap();
        assert_eq!(answer.expect("/healthz at the cap").0, 200);
        assert!(fresh_at >= freed_at);
        // The 59 that waited are accepted now: 100 closed, 59 more open.
        let want = baseline + CAP - 1 - 100 + 59;
        let moved = wait_for(Duration::from_secs(30), || server.fds().abs_diff(want) <= 2).await;
        let after_free = server.fds();
        assert!(moved, "after freeing 100 slots: server fds {after_free}, expected {want} (the 59 waiting accepted)");
        let _ = close_tx.send(flood);
        while set.join_next().await.is_some() {}
        let _ = sampling.send(true);
        let peak = sampler.await.unwrap();
        eprintln!(
            "at the cap: {flood} idle connections written in {connected_s:.2} s; server fds {baseline} -> {at_cap} (peak {peak}, cap {CAP}); \
             fresh /healthz answered {:.3} s after 100 were closed; then {after_free} fds",
            (fresh_at - freed_at).as_secs_f64()
        );
        // Connections beyond the cap are not accepted: no descriptor for them.
        assert!(peak <= baseline + CAP + 2, "server fds peaked at {peak}: the cap is {CAP}");
        let after_fds = settle_fds(&server, baseline + 2).await;
        assert!(after_fds <= baseline + 2, "server fds {baseline} before, {after_fds} after all closed");

        let _ = stop_tx.send(true);
        let (n, slowest) = clients.await.unwrap();
        eprintln!("long-lived HTTP and gRPC clients at the cap: {n} health rounds, slowest {slowest:.2} s");
        assert!(n >= 3 && slowest < SLOWEST_HEALTH_S, "{n} rounds, slowest {slowest:.2} s");
    });
    server.stop();
}

#[test]
fn idle_tls_connections_are_closed() {
    use tokio_rustls::rustls;
    let dir = common::temp_db().with_extension("tls");
    std::fs::create_dir_all(&dir).unwrap();
    let ck = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    std::fs::write(dir.join("cert.pem"), ck.cert.pem()).unwrap();
    std::fs::write(dir.join("key.pem"), ck.signing_key.serialize_pem()).unwrap();
    let mut cfg = common::config();
    cfg.tls.enabled = true;
    cfg.tls.cert = dir.join("cert.pem").display().to_string();
    cfg.tls.key = dir.join("key.pem").display().to_string();
    cfg.server.header_read_timeout_s = TIMEOUT_S;
    cfg.server.handshake_timeout_s = TIMEOUT_S;
    let server = common::TestServer::start(cfg);
    let mut roots = rustls::RootCertStore::empty();
    roots.add(ck.cert.der().clone()).unwrap();
    let client = |alpn: &[u8]| {
        let mut c = rustls::ClientConfig::builder()
            .with_root_certificates(roots.clone())
            .with_no_client_auth();
        c.alpn_protocols = vec![alpn.to_vec()];
        tokio_rustls::TlsConnector::from(Arc::new(c))
    };
    let (grpc_tls, http_tls) = (client(b"h2"), client(b"http/1.1"));
    let rt = common::rt();
    rt.block_on(async {
        let mut set = tokio::task::JoinSet::new();
        for (name, addr, tls, alpn) in [
            ("gRPC", server.grpc, grpc_tls, &b"h2"[..]),
            ("HTTP", server.http, http_tls, &b"http/1.1"[..]),
        ] {
            for i in 0..40 {
                let tls = tls.clone();
                set.spawn(async move {
                    let t = Instant::now();
                    let tcp = TcpStream::connect(addr).await.unwrap();
                    let mut buf = [0u8; 1024];
                    if i % 2 == 0 {
                        // No ClientHello: the TLS handshake times out.
                        let mut tcp = tcp;
                        while !matches!(tcp.read(&mut buf).await, Ok(0) | Err(_)) {}
                        return (name, "no handshake", t.elapsed().as_secs_f64());
                    }
                    let name_ = rustls::pki_types::ServerName::try_from("localhost").unwrap();
                    let Ok(mut s) = tls.connect(name_, tcp).await else {
                        // A handshake slower than its bound (a loaded machine) is cut by it.
                        return (name, "handshake cut at its bound", t.elapsed().as_secs_f64());
                    };
                    assert_eq!(s.get_ref().1.alpn_protocol(), Some(alpn), "{name}: ALPN");
                    while !matches!(s.read(&mut buf).await, Ok(0) | Err(_)) {}
                    (name, "silent after the handshake", t.elapsed().as_secs_f64())
                });
            }
        }
        let mut seen = std::collections::BTreeMap::<(&str, &str), (usize, f64, f64)>::new();
        while let Some(r) = set.join_next().await {
            let (name, what, after) = r.unwrap();
            let e = seen.entry((name, what)).or_insert((0, f64::MAX, 0.0));
            *e = (e.0 + 1, e.1.min(after), e.2.max(after));
        }
        for ((name, what), (n, lo, hi)) in &seen {
            eprintln!("  TLS {name}, {what}: {n} closed by the server after {lo:.2}..{hi:.2} s");
            assert!(
                *lo >= TIMEOUT_S - 0.001 && *hi <= TIMEOUT_S + LATE_S,
                "TLS {name}, {what}: {lo:.3}..{hi:.3} s"
            );
        }
        for name in ["gRPC", "HTTP"] {
            for what in ["no handshake", "silent after the handshake"] {
                assert!(seen.contains_key(&(name, what)), "TLS {name}: no connection {what}: {seen:?}");
            }
        }
        // Health still answers over TLS.
        let mut s = http_tls_get(&server, &roots).await;
        let mut out = Vec::new();
        s.read_to_end(&mut out).await.unwrap();
        assert!(out.starts_with(b"HTTP/1.1 200"), "{}", String::from_utf8_lossy(&out));
    });
}

async fn http_tls_get(
    server: &common::TestServer,
    roots: &tokio_rustls::rustls::RootCertStore,
) -> tokio_rustls::client::TlsStream<TcpStream> {
    let c = tokio_rustls::rustls::ClientConfig::builder()
        .with_root_certificates(roots.clone())
        .with_no_client_auth();
    let name = tokio_rustls::rustls::pki_types::ServerName::try_from("localhost").unwrap();
    let tcp = TcpStream::connect(server.http).await.unwrap();
    let mut s = tokio_rustls::TlsConnector::from(Arc::new(c)).connect(name, tcp).await.unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    s
}
