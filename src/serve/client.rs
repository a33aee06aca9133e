//! The project's own clients (`farsight client`, `load`, `replay`, `bench`) connect to a sidecar
//! here, in one place: `http://` in plaintext, `https://` over TLS with the CA to trust
//! (`--tls-ca`) and optionally a client identity for mutual TLS (`--tls-cert`, `--tls-key`).
//! A connection is checked with one health call before it is handed out, so a refused TLS
//! handshake (TLS 1.3 reports a missing client certificate only after the handshake) is a
//! start-up error naming what failed and the flag that fixes it, not a stream of failed frames.

use std::error::Error as StdError;
use std::path::{Path, PathBuf};
use std::time::Duration;

use tokio_rustls::rustls;
use tokio_rustls::rustls::pki_types::pem::PemObject;
use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer};
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};

use crate::proto::v1::perception_client::PerceptionClient;

/// Largest message either way on a client connection (a full-size frame with depth).
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;
/// How long connecting, the TLS handshake and the first health answer may take.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);

/// TLS settings of a client: files as given on the command line.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ClientTls {
    /// `--tls-ca`: PEM CA certificate(s) the server's certificate must chain to.
    pub ca: Option<PathBuf>,
    /// `--tls-cert`: PEM client certificate chain (mutual TLS).
    pub cert: Option<PathBuf>,
    /// `--tls-key`: PEM private key of `cert`.
    pub key: Option<PathBuf>,
}

impl ClientTls {
    fn any(&self) -> bool {
        self.ca.is_some() || self.cert.is_some() || self.key.is_some()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// A flag or the file it names is wrong; the message names the flag.
    #[error("{flag}: {detail}")]
    Flag { flag: &'static str, detail: String },
    /// The server was not reached, or the TLS handshake failed: what failed and what fixes it.
    #[error("--server {server}: {detail}")]
    Connect { server: String, detail: String },
}

fn flag(flag: &'static str, detail: impl Into<String>) -> ClientError {
    ClientError::Flag {
        flag,
        detail: detail.into(),
    }
}

fn read_pem(name: &'static str, path: &Path) -> Result<Vec<u8>, ClientError> {
    std::fs::read(path).map_err(|e| flag(name, format!("cannot read {}: {e}", path.display())))
}

/// Reads a PEM file of certificates and checks that it holds at least one.
fn read_certs(name: &'static str, path: &Path) -> Result<Vec<u8>, ClientError> {
    let pem = read_pem(name, path)?;
    let n = CertificateDer::pem_slice_iter(&pem)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| flag(name, format!("{}: not a PEM certificate file: {e}", path.display())))?
        .len();
    if n == 0 {
        return Err(flag(name, format!("{}: no PEM certificate found", path.display())));
    }
    Ok(pem)
}

/// tonic's TLS settings from the flags; every file is read and parsed here.
fn tls_config(tls: &ClientTls) -> Result<ClientTlsConfig, ClientError> {
    let ca = tls.ca.as_deref().ok_or_else(|| {
        flag(
            "--tls-ca",
            "required with an https:// server: the PEM file of the CA that signed the server's certificate",
        )
    })?;
    let mut c = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(read_certs("--tls-ca", ca)?))
        .timeout(CONNECT_TIMEOUT);
    match (&tls.cert, &tls.key) {
        (Some(cert), Some(key)) => {
            let cert_pem = read_certs("--tls-cert", cert)?;
            let key_pem = read_pem("--tls-key", key)?;
            PrivateKeyDer::from_pem_slice(&key_pem)
                .map_err(|e| flag("--tls-key", format!("{}: no usable PEM private key: {e}", key.display())))?;
            c = c.identity(Identity::from_pem(cert_pem, key_pem));
        }
        (Some(_), None) => return Err(flag("--tls-key", "required with --tls-cert (the client certificate's private key)")),
        (None, Some(_)) => return Err(flag("--tls-cert", "required with --tls-key (the client certificate)")),
        (None, None) => {}
    }
    Ok(c)
}

/// The endpoint for `server` (`http://` or `https://`), not yet connected.
pub fn endpoint(server: &str, tls: &ClientTls) -> Result<Endpoint, ClientError> {
    let bad = |d: String| flag("--server", format!("{server:?}: {d}"));
    let ep = Endpoint::from_shared(server.to_string()).map_err(|e| bad(format!("not a URL: {e}")))?;
    let ep = ep
        .connect_timeout(CONNECT_TIMEOUT)
        .tcp_nodelay(true)
        .initial_stream_window_size(crate::serve::conn::STREAM_WINDOW_BYTES)
        .initial_connection_window_size(crate::serve::conn::CONNECTION_WINDOW_BYTES);
    match ep.uri().scheme_str() {
        Some("https") => ep.tls_config(tls_config(tls)?).map_err(|e| bad(chain(&e))),
        Some("http") if tls.any() => Err(bad(
            "plaintext http:// with --tls-ca/--tls-cert/--tls-key; use https:// for a TLS server".into(),
        )),
        Some("http") => Ok(ep),
        _ => Err(bad("give http://HOST:PORT, or https://HOST:PORT for a TLS server".into())),
    }
}

/// Connects to `server` and checks the connection with one health call.
pub async fn channel(server: &str, tls: &ClientTls) -> Result<Channel, ClientError> {
    let ep = endpoint(server, tls)?;
    let https = ep.uri().scheme_str() == Some("https");
    let failed = |e: &(dyn StdError + 'static)| ClientError::Connect {
        server: server.to_string(),
        detail: explain(e, https, tls),
    };
    let ch = ep.connect().await.map_err(|e| failed(&e))?;
    let mut health = tonic_health::pb::health_client::HealthClient::new(ch.clone());
    let mut probe = tonic::Request::new(tonic_health::pb::HealthCheckRequest::default());
    probe.set_timeout(CONNECT_TIMEOUT);
    match tokio::time::timeout(CONNECT_TIMEOUT, health.check(probe)).await {
        Ok(Ok(_)) => Ok(ch),
        // An answer from the server (even NOT_FOUND or UNIMPLEMENTED) means the connection
        // works; a status with a source is the client's own transport failure.
        Ok(Err(s)) if s.source().is_none() => Ok(ch),
        Ok(Err(s)) => Err(failed(&s)),
        Err(_) => Err(ClientError::Connect {
            server: server.to_string(),
            detail: format!("no answer within {} s", CONNECT_TIMEOUT.as_secs()),
        }),
    }
}

/// A `Perception` client on a checked connection, messages up to [`MAX_MESSAGE_BYTES`].
pub async fn perception(server: &str, tls: &ClientTls) -> Result<PerceptionClient<Channel>, ClientError> {
    Ok(PerceptionClient::new(channel(server, tls).await?)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES))
}

/// Every message of an error's chain, `: `-joined.
fn chain(e: &(dyn StdError + 'static)) -> String {
    // A status's Display repeats its code and source; its message is the part to show.
    let first = e
        .downcast_ref::<tonic::Status>()
        .map_or_else(|| e.to_string(), |s| s.message().to_string());
    let mut parts = vec![first];
    let mut cur = e.source();
    while let Some(s) = cur {
        let t = s.to_string();
        if !parts.iter().any(|p| p.contains(&t)) {
            parts.push(t);
        }
        cur = s.source();
    }
    parts.join(": ")
}

/// The rustls error in a chain (tokio-rustls wraps it in an `io::Error`, whose `source()`
/// skips it: look inside with `get_ref`).
fn rustls_error<'a>(e: &'a (dyn StdError + 'static)) -> Option<&'a rustls::Error> {
    let mut cur = Some(e);
    while let Some(err) = cur {
        if let Some(r) = err.downcast_ref::<rustls::Error>() {
            return Some(r);
        }
        if let Some(r) = err
            .downcast_ref::<std::io::Error>()
            .and_then(|io| io.get_ref())
            .and_then(|inner| inner.downcast_ref::<rustls::Error>())
        {
            return Some(r);
        }
        cur = err.source();
    }
    None
}

/// The peer closed or reset the connection (after it was established).
fn closed_by_peer(e: &(dyn StdError + 'static)) -> bool {
    use std::io::ErrorKind as K;
    let mut cur = Some(e);
    while let Some(err) = cur {
        if let Some(io) = err.downcast_ref::<std::io::Error>() {
            if matches!(
                io.kind(),
                K::BrokenPipe | K::ConnectionReset | K::ConnectionAborted | K::UnexpectedEof
            ) {
                return true;
            }
        }
        cur = err.source();
    }
    // A connection that the server closes between the handshake and the first call reaches
    // the health probe as a service that never became ready (tonic's "connection was not
    // ready", hyper's canceled dispatch).
    let text = chain(e);
    ["connection closed", "broken pipe", "connection reset", "connection was not ready"]
        .iter()
        .any(|t| text.contains(t))
}

fn shown(p: &Option<PathBuf>) -> String {
    p.as_deref().map_or_else(String::new, |p| format!(" {}", p.display()))
}

/// What went wrong with a TLS connection, from the typed rustls error or, where a layer
/// between (h2, hyper) kept only its text, from that text.
#[derive(Debug, Clone, PartialEq)]
enum Failure {
    UnknownCa,
    NameMismatch,
    Expired,
    ServerCertificate(String),
    /// The server wants a client certificate, or refused the one it got.
    ClientCertificate,
    NotTls,
    Other(String),
}

fn from_rustls(r: &rustls::Error) -> Failure {
    use rustls::{AlertDescription as A, CertificateError as C};
    match r {
        rustls::Error::InvalidCertificate(C::UnknownIssuer | C::BadSignature) => Failure::UnknownCa,
        rustls::Error::InvalidCertificate(C::NotValidForName | C::NotValidForNameContext { .. }) => Failure::NameMismatch,
        rustls::Error::InvalidCertificate(C::Expired | C::ExpiredContext { .. } | C::NotValidYet | C::NotValidYetContext { .. }) => {
            Failure::Expired
        }
        rustls::Error::InvalidCertificate(other) => Failure::ServerCertificate(format!("{other:?}")),
        rustls::Error::AlertReceived(
            A::CertificateRequired
            | A::HandshakeFailure
            | A::BadCertificate
            | A::UnknownCA
            | A::CertificateUnknown
            | A::DecryptError
            | A::AccessDenied,
        ) => Failure::ClientCertificate,
        rustls::Error::InvalidMessage(_)
        | rustls::Error::InappropriateMessage { .. }
        | rustls::Error::InappropriateHandshakeMessage { .. } => Failure::NotTls,
        other => Failure::Other(other.to_string()),
    }
}

/// The same from rustls's messages (`received fatal alert: UnknownCA`, `invalid peer
/// certificate: UnknownIssuer`), for errors that reach the client only as text.
fn from_text(text: &str) -> Option<Failure> {
    if let Some(rest) = text.split("received fatal alert: ").nth(1) {
        let alert: String = rest.chars().take_while(char::is_ascii_alphanumeric).collect();
        return Some(match alert.as_str() {
            "CertificateRequired"
            | "HandshakeFailure"
            | "BadCertificate"
            | "UnknownCA"
            | "CertificateUnknown"
            | "DecryptError"
            | "AccessDenied" => Failure::ClientCertificate,
            _ => Failure::Other(format!("the server sent the alert {alert}")),
        });
    }
    let rest = text.split("invalid peer certificate: ").nth(1)?;
    Some(if rest.starts_with("UnknownIssuer") || rest.starts_with("BadSignature") {
        Failure::UnknownCa
    } else if rest.starts_with("NotValidForName") {
        Failure::NameMismatch
    } else if rest.starts_with("Expired") || rest.starts_with("NotValidYet") {
        Failure::Expired
    } else {
        Failure::ServerCertificate(rest.chars().take_while(|c| *c != ')' && *c != '"').collect())
    })
}

/// One line: what failed and which flag fixes it.
fn explain(e: &(dyn StdError + 'static), https: bool, tls: &ClientTls) -> String {
    let text = chain(e);
    let failure = rustls_error(e).map(from_rustls).or_else(|| from_text(&text)).or_else(|| {
        // TLS 1.3 finishes the client's side of the handshake before the server checks the
        // client certificate: a refusal then often reaches the client as a closed connection
        // rather than as the server's alert.
        (https && closed_by_peer(e)).then_some(Failure::ClientCertificate)
    });
    let (ca, cert) = (shown(&tls.ca), shown(&tls.cert));
    match failure {
        None if https => format!("cannot connect: {text}"),
        None => format!("cannot connect: {text} (if the server serves TLS, use https:// with --tls-ca)"),
        Some(Failure::UnknownCa) => {
            format!("TLS: unknown CA: the server's certificate is not signed by the CA in --tls-ca{ca}; give the CA that issued it")
        }
        Some(Failure::NameMismatch) => {
            "TLS: name mismatch: the server's certificate is not valid for the host in --server; connect by a name or address the certificate lists".into()
        }
        Some(Failure::Expired) => {
            "TLS: the server's certificate has expired or is not valid yet (check the clocks, renew the certificate)".into()
        }
        Some(Failure::ServerCertificate(why)) => format!("TLS: the server's certificate was refused: {why}"),
        Some(Failure::ClientCertificate) if tls.cert.is_none() => {
            "TLS: missing client certificate: the server requires mutual TLS and closed the connection; give --tls-cert FILE --tls-key FILE".into()
        }
        Some(Failure::ClientCertificate) => format!(
            "TLS: the server refused the client certificate --tls-cert{cert} and closed the connection (is it signed by the server's tls.client_ca?)"
        ),
        Some(Failure::NotTls) => "TLS: the server did not answer in TLS (a plaintext server? then use http://)".into(),
        Some(Failure::Other(why)) => format!("TLS: {why}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tls(ca: Option<&str>, cert: Option<&str>, key: Option<&str>) -> ClientTls {
        ClientTls {
            ca: ca.map(PathBuf::from),
            cert: cert.map(PathBuf::from),
            key: key.map(PathBuf::from),
        }
    }

    #[test]
    fn failures_are_read_from_text_where_the_type_was_lost() {
        assert_eq!(
            from_text("hyper::Error(Io, Custom { kind: InvalidData, error: \"received fatal alert: UnknownCA\" })"),
            Some(Failure::ClientCertificate)
        );
        assert_eq!(from_text("invalid peer certificate: UnknownIssuer"), Some(Failure::UnknownCa));
        assert_eq!(
            from_text("invalid peer certificate: NotValidForNameContext { .. }"),
            Some(Failure::NameMismatch)
        );
        assert_eq!(from_text("connection refused"), None);
    }

    #[test]
    fn a_connection_closed_before_the_first_call_is_a_client_certificate_refusal_over_tls() {
        // What tonic reports when a TLS 1.3 server drops the connection after the handshake
        // (seen in CI for a client without a certificate).
        let e = std::io::Error::other("operation was canceled: transport error: connection was not ready");
        let ca = tls(Some("ca.pem"), None, None);
        assert!(explain(&e, true, &ca).contains("missing client certificate"));
        let with_cert = tls(Some("ca.pem"), Some("rogue.pem"), Some("rogue.key"));
        assert!(explain(&e, true, &with_cert).contains("refused the client certificate --tls-cert rogue.pem"));
        // Over plaintext the same failure is only a failed connection.
        assert!(explain(&e, false, &ClientTls::default()).starts_with("cannot connect: "));
    }

    #[test]
    fn flags_are_checked_before_connecting_and_errors_name_the_flag() {
        let none = ClientTls::default();
        assert!(endpoint("http://127.0.0.1:1", &none).is_ok());
        let e = endpoint("https://127.0.0.1:1", &none).unwrap_err().to_string();
        assert!(e.starts_with("--tls-ca: required with an https:// server"), "{e}");
        let e = endpoint("http://127.0.0.1:1", &tls(Some("/x/ca.pem"), None, None))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("--server: ") && e.contains("use https://"), "{e}");
        let e = endpoint("127.0.0.1:1", &none).unwrap_err().to_string();
        assert!(e.starts_with("--server: "), "{e}");
        let e = endpoint("https://127.0.0.1:1", &tls(Some("/nonexistent/ca.pem"), None, None))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("--tls-ca: cannot read /nonexistent/ca.pem"), "{e}");
        let dir = std::env::temp_dir().join(format!("farsight-client-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let junk = dir.join("junk.pem");
        std::fs::write(&junk, "not a certificate\n").unwrap();
        let j = junk.to_str().unwrap();
        let e = endpoint("https://127.0.0.1:1", &tls(Some(j), None, None)).unwrap_err().to_string();
        assert!(e.starts_with("--tls-ca: ") && e.contains("no PEM certificate"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
