//! Optional TLS and mutual TLS for both listeners (rustls with ring): [`TlsListener`]
//! (concurrent handshakes, each bounded by `server.handshake_timeout_s`) under both the gRPC and
//! the HTTP server, so that the connection limits (`serve/conn.rs`) see the decrypted
//! stream (ALPN `h2` on gRPC, `http/1.1` on HTTP). Off by
//! default: a sidecar listens on loopback, where TLS buys nothing; turn it on when the listeners
//! leave the machine.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, Semaphore};
use tokio_rustls::rustls;
use tokio_rustls::rustls::pki_types::pem::PemObject;
use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer};

/// The `[tls]` section: one certificate for both listeners; a client CA turns on mutual TLS.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TlsConfig {
    /// Serve gRPC and HTTP over TLS.
    pub enabled: bool,
    /// PEM certificate chain of the server (leaf first).
    pub cert: String,
    /// PEM private key of `cert` (PKCS#8, PKCS#1 or SEC1).
    pub key: String,
    /// PEM CA certificate(s); non-empty = mutual TLS: clients must present a certificate it signed.
    pub client_ca: String,
}

#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// A setting or the file it names is wrong; the message names the key.
    #[error("tls.{field}: {detail}")]
    Invalid { field: &'static str, detail: String },
}

fn invalid(field: &'static str, detail: impl Into<String>) -> TlsError {
    TlsError::Invalid {
        field,
        detail: detail.into(),
    }
}

impl TlsConfig {
    /// Checks that need no files: with `enabled`, `cert` and `key` are required.
    pub fn validate(&self) -> Result<(), TlsError> {
        if !self.enabled {
            return Ok(());
        }
        if self.cert.trim().is_empty() {
            return Err(invalid("cert", "required when tls.enabled = true"));
        }
        if self.key.trim().is_empty() {
            return Err(invalid("key", "required when tls.enabled = true"));
        }
        Ok(())
    }

    /// Mutual TLS: a client CA is configured.
    pub fn mutual(&self) -> bool {
        !self.client_ca.trim().is_empty()
    }
}

/// Certificates and key read once at start-up and checked against each other.
pub struct TlsMaterial {
    mutual: bool,
    grpc: Arc<rustls::ServerConfig>,
    http: Arc<rustls::ServerConfig>,
}

impl std::fmt::Debug for TlsMaterial {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TlsMaterial").field("mutual", &self.mutual).finish_non_exhaustive()
    }
}

fn read(field: &'static str, path: &str) -> Result<Vec<u8>, TlsError> {
    std::fs::read(path).map_err(|e| invalid(field, format!("cannot read {path}: {e}")))
}

fn certs(field: &'static str, path: &str, pem: &[u8]) -> Result<Vec<CertificateDer<'static>>, TlsError> {
    let certs = CertificateDer::pem_slice_iter(pem)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| invalid(field, format!("{path}: not a PEM certificate file: {e}")))?;
    if certs.is_empty() {
        return Err(invalid(field, format!("{path}: no certificate found")));
    }
    Ok(certs)
}

impl TlsMaterial {
    /// Reads and parses the files; `None` when TLS is off. Every error names its key.
    pub fn load(cfg: &TlsConfig) -> Result<Option<TlsMaterial>, TlsError> {
        if !cfg.enabled {
            return Ok(None);
        }
        cfg.validate()?;
        let cert_pem = read("cert", &cfg.cert)?;
        let key_pem = read("key", &cfg.key)?;
        let chain = certs("cert", &cfg.cert, &cert_pem)?;
        let key =
            PrivateKeyDer::from_pem_slice(&key_pem).map_err(|e| invalid("key", format!("{}: no usable private key: {e}", cfg.key)))?;
        let client_ca_pem = if cfg.mutual() {
            Some(read("client_ca", &cfg.client_ca)?)
        } else {
            None
        };
        // The process's crypto provider: ring, the only one built in (see Cargo.toml).
        let builder = rustls::ServerConfig::builder();
        let builder = match &client_ca_pem {
            Some(pem) => {
                let mut roots = rustls::RootCertStore::empty();
                for c in certs("client_ca", &cfg.client_ca, pem)? {
                    roots.add(c).map_err(|e| invalid("client_ca", format!("{}: {e}", cfg.client_ca)))?;
                }
                let verifier = rustls::server::WebPkiClientVerifier::builder(Arc::new(roots))
                    .build()
                    .map_err(|e| invalid("client_ca", format!("{}: {e}", cfg.client_ca)))?;
                builder.with_client_cert_verifier(verifier)
            }
            None => builder.with_no_client_auth(),
        };
        let mut http = builder
            .with_single_cert(chain, key)
            .map_err(|e| invalid("key", format!("{} does not fit {}: {e}", cfg.key, cfg.cert)))?;
        let mut grpc = http.clone();
        grpc.alpn_protocols = vec![b"h2".to_vec()];
        http.alpn_protocols = vec![b"http/1.1".to_vec()];
        Ok(Some(TlsMaterial {
            mutual: client_ca_pem.is_some(),
            grpc: Arc::new(grpc),
            http: Arc::new(http),
        }))
    }

    /// Whether clients must present a certificate.
    pub fn mutual(&self) -> bool {
        self.mutual
    }

    /// The rustls configuration of the gRPC listener (ALPN `h2`; client certificates required
    /// when mutual).
    pub fn grpc(&self) -> Arc<rustls::ServerConfig> {
        self.grpc.clone()
    }

    /// The rustls configuration of the HTTP listener.
    pub fn http(&self) -> Arc<rustls::ServerConfig> {
        self.http.clone()
    }
}

/// Handshakes in progress at once; further connections wait in the kernel's backlog.
const MAX_HANDSHAKES: usize = 128;

/// An [`axum::serve::Listener`] that accepts TCP connections and completes their TLS handshakes
/// concurrently (each bounded by a timeout: a client that connects and stalls is dropped), so one
/// slow client cannot stall the accept loop. A failed handshake (no or wrong client certificate, plaintext) is logged and dropped.
pub struct TlsListener {
    local: SocketAddr,
    rx: mpsc::Receiver<(tokio_rustls::server::TlsStream<TcpStream>, SocketAddr)>,
    task: tokio::task::JoinHandle<()>,
}

impl TlsListener {
    /// `name` (gRPC, HTTP) goes into the log lines.
    pub fn new(
        listener: TcpListener,
        config: Arc<rustls::ServerConfig>,
        handshake_timeout: Duration,
        name: &'static str,
    ) -> std::io::Result<TlsListener> {
        let local = listener.local_addr()?;
        let acceptor = tokio_rustls::TlsAcceptor::from(config);
        let (tx, rx) = mpsc::channel(MAX_HANDSHAKES);
        let permits = Arc::new(Semaphore::new(MAX_HANDSHAKES));
        let task = tokio::spawn(async move {
            loop {
                let Ok(permit) = permits.clone().acquire_owned().await else {
                    return;
                };
                let (tcp, peer) = match listener.accept().await {
                    Ok(c) => c,
                    Err(e) => {
                        tracing::warn!(listener = name, error = %e, "accept failed");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                        continue;
                    }
                };
                if tx.is_closed() {
                    return;
                }
                let (acceptor, tx) = (acceptor.clone(), tx.clone());
                tokio::spawn(async move {
                    let _permit = permit;
                    match tokio::time::timeout(handshake_timeout, acceptor.accept(tcp)).await {
                        Ok(Ok(tls)) => {
                            let _ = tx.send((tls, peer)).await;
                        }
                        Ok(Err(e)) => tracing::info!(listener = name, %peer, error = %e, "TLS handshake refused"),
                        Err(_) => tracing::info!(listener = name, %peer, "TLS handshake timed out (server.handshake_timeout_s)"),
                    }
                });
            }
        });
        Ok(TlsListener { local, rx, task })
    }
}

impl Drop for TlsListener {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl axum::serve::Listener for TlsListener {
    type Io = tokio_rustls::server::TlsStream<TcpStream>;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        match self.rx.recv().await {
            Some(c) => c,
            None => std::future::pending().await,
        }
    }

    fn local_addr(&self) -> std::io::Result<SocketAddr> {
        Ok(self.local)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn enabled_needs_cert_and_key_and_errors_name_the_key() {
        assert!(TlsConfig::default().validate().is_ok());
        let mut c = TlsConfig {
            enabled: true,
            ..Default::default()
        };
        assert_eq!(c.validate().unwrap_err().to_string(), "tls.cert: required when tls.enabled = true");
        c.cert = "/nonexistent/cert.pem".into();
        assert!(c.validate().unwrap_err().to_string().starts_with("tls.key:"));
        c.key = "/nonexistent/key.pem".into();
        let e = TlsMaterial::load(&c).unwrap_err().to_string();
        assert!(e.starts_with("tls.cert: cannot read /nonexistent/cert.pem"), "{e}");
        let dir = std::env::temp_dir().join(format!("farsight-tls-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let junk = dir.join("junk.pem");
        std::fs::write(&junk, "not a certificate\n").unwrap();
        c.cert = junk.display().to_string();
        c.key = junk.display().to_string();
        let e = TlsMaterial::load(&c).unwrap_err().to_string();
        assert!(e.starts_with("tls.cert:") && e.contains("no certificate"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
