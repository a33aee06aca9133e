//! TLS and mutual TLS on both listeners, with certificates generated here at run time (rcgen;
//! no key is ever committed): a real server, tonic and rustls clients over loopback.

mod common;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::Arc;

use farsight::proto::v1 as pb;
use farsight::serve::tls::TlsConfig;
use pb::perception_client::PerceptionClient;
use rcgen::{BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair, KeyUsagePurpose};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_rustls::rustls;
use tokio_rustls::rustls::pki_types::pem::PemObject;
use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer, ServerName};
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Identity};

/// A certificate authority and the PEM files of what it signed.
struct Ca {
    issuer: Issuer<'static, KeyPair>,
    pem: String,
}

impl Ca {
    fn new(name: &str) -> Ca {
        let mut p = CertificateParams::new(Vec::<String>::new()).unwrap();
        p.distinguished_name.push(DnType::CommonName, name);
        p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        p.key_usages = vec![
            KeyUsagePurpose::KeyCertSign,
            KeyUsagePurpose::CrlSign,
            KeyUsagePurpose::DigitalSignature,
        ];
        let key = KeyPair::generate().unwrap();
        let pem = p.self_signed(&key).unwrap().pem();
        Ca {
            issuer: Issuer::new(p, key),
            pem,
        }
    }

    /// (certificate PEM, key PEM) for `localhost`, as a server or a client.
    fn leaf(&self, server: bool) -> (String, String) {
        let mut p = CertificateParams::new(vec!["localhost".to_string()]).unwrap();
        p.distinguished_name
            .push(DnType::CommonName, if server { "farsight" } else { "client" });
        p.extended_key_usages = vec![if server {
            ExtendedKeyUsagePurpose::ServerAuth
        } else {
            ExtendedKeyUsagePurpose::ClientAuth
        }];
        let key = KeyPair::generate().unwrap();
        let cert = p.signed_by(&key, &self.issuer).unwrap();
        (cert.pem(), key.serialize_pem())
    }
}

struct Pki {
    dir: PathBuf,
    ca: String,
    client: (String, String),
    /// A client certificate from another CA.
    rogue_client: (String, String),
    rogue_ca: String,
}

impl Pki {
    fn new() -> Pki {
        let dir = common::temp_db().with_extension("pki");
        std::fs::create_dir_all(&dir).unwrap();
        let ca = Ca::new("farsight test CA");
        let rogue = Ca::new("another CA");
        let (cert, key) = ca.leaf(true);
        std::fs::write(dir.join("server.pem"), cert).unwrap();
        std::fs::write(dir.join("server.key"), key).unwrap();
        std::fs::write(dir.join("ca.pem"), &ca.pem).unwrap();
        let (other_cert, _) = rogue.leaf(true);
        std::fs::write(dir.join("other.pem"), other_cert).unwrap();
        Pki {
            client: ca.leaf(false),
            rogue_client: rogue.leaf(false),
            rogue_ca: rogue.pem.clone(),
            ca: ca.pem,
            dir,
        }
    }

    fn path(&self, f: &str) -> String {
        self.dir.join(f).display().to_string()
    }

    fn config(&self, mutual: bool) -> farsight::config::Config {
        let mut cfg = common::config();
        cfg.server.workers = 1;
        cfg.tls = TlsConfig {
            enabled: true,
            cert: self.path("server.pem"),
            key: self.path("server.key"),
            client_ca: if mutual { self.path("ca.pem") } else { String::new() },
        };
        cfg
    }
}

async fn grpc(addr: SocketAddr, ca: &str, identity: Option<&(String, String)>) -> Result<PerceptionClient<Channel>, String> {
    let mut tls = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(ca))
        .domain_name("localhost");
    if let Some((c, k)) = identity {
        tls = tls.identity(Identity::from_pem(c, k));
    }
    let ch = Channel::from_shared(format!("https://{addr}"))
        .unwrap()
        .tls_config(tls)
        .map_err(|e| e.to_string())?
        .connect()
        .await
        .map_err(|e| format!("{e:?}"))?;
    Ok(PerceptionClient::new(ch))
}

/// A gRPC call over TLS: GetLearnerState of an unknown camera answers NOT_FOUND when the
/// connection works. Err = the connection or the call failed at the transport.
async fn grpc_works(addr: SocketAddr, ca: &str, identity: Option<&(String, String)>) -> Result<(), String> {
    let mut c = grpc(addr, ca, identity).await?;
    match c
        .get_learner_state(pb::LearnerStateRequest {
            camera_id: "tls-cam".into(),
        })
        .await
    {
        Err(s) if s.code() == tonic::Code::NotFound => Ok(()),
        other => Err(format!("{other:?}")),
    }
}

/// An HTTPS GET with rustls; the raw response, or why there was none.
async fn https_get(addr: SocketAddr, path: &str, ca: &str, identity: Option<&(String, String)>) -> Result<String, String> {
    let mut roots = rustls::RootCertStore::empty();
    for c in CertificateDer::pem_slice_iter(ca.as_bytes()) {
        roots.add(c.unwrap()).unwrap();
    }
    let builder = rustls::ClientConfig::builder().with_root_certificates(roots);
    let config = match identity {
        Some((c, k)) => {
            let certs = CertificateDer::pem_slice_iter(c.as_bytes()).collect::<Result<Vec<_>, _>>().unwrap();
            builder
                .with_client_auth_cert(certs, PrivateKeyDer::from_pem_slice(k.as_bytes()).unwrap())
                .unwrap()
        }
        None => builder.with_no_client_auth(),
    };
    let connector = tokio_rustls::TlsConnector::from(Arc::new(config));
    let tcp = tokio::net::TcpStream::connect(addr).await.map_err(|e| e.to_string())?;
    let mut tls = connector
        .connect(ServerName::try_from("localhost").unwrap(), tcp)
        .await
        .map_err(|e| format!("handshake: {e}"))?;
    tls.write_all(format!("GET {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n").as_bytes())
        .await
        .map_err(|e| format!("write: {e}"))?;
    let mut out = Vec::new();
    tls.read_to_end(&mut out).await.map_err(|e| format!("read: {e}"))?;
    Ok(String::from_utf8_lossy(&out).to_string())
}

fn ok_200(r: &Result<String, String>) -> bool {
    r.as_ref().is_ok_and(|t| t.starts_with("HTTP/1.1 200"))
}

/// Plain HTTP/1.1 on a TLS port gets no HTTP answer.
fn plain_http(addr: SocketAddr) -> String {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(std::time::Duration::from_secs(15))).unwrap();
    let _ = s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n");
    let mut out = Vec::new();
    let _ = s.read_to_end(&mut out);
    String::from_utf8_lossy(&out).to_string()
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap()
}

#[test]
fn tls_on_both_listeners_and_plaintext_is_refused() {
    let pki = Pki::new();
    let server = common::TestServer::start(pki.config(false));
    rt().block_on(async {
        grpc_works(server.grpc, &pki.ca, None).await.expect("gRPC over TLS");
        // A real frame over TLS.
        let mut c = grpc(server.grpc, &pki.ca, None).await.unwrap();
        let r = c
            .detect(farsight::commands::load::synthetic_request(160, 64, "tls-cam", "near").unwrap())
            .await
            .expect("Detect over TLS")
            .into_inner();
        assert_eq!(r.mode, "near");
        // A client that does not trust the server's CA refuses it.
        assert!(grpc_works(server.grpc, &pki.rogue_ca, None).await.is_err());
        // Plaintext gRPC on the TLS port fails.
        let plain = async {
            let mut c = PerceptionClient::connect(format!("http://{}", server.grpc))
                .await
                .map_err(|e| e.to_string())?;
            c.get_learner_state(pb::LearnerStateRequest { camera_id: "x".into() })
                .await
                .map_err(|e| e.to_string())
        };
        let r = tokio::time::timeout(std::time::Duration::from_secs(20), plain)
            .await
            .expect("no hang");
        assert!(r.is_err(), "plaintext gRPC answered: {r:?}");
        // HTTPS.
        let h = https_get(server.http, "/healthz", &pki.ca, None).await;
        assert!(ok_200(&h) && h.as_ref().unwrap().ends_with("ok\n"), "{h:?}");
        let m = https_get(server.http, "/metrics", &pki.ca, None).await;
        assert!(ok_200(&m) && m.unwrap().contains("farsight_requests_total"));
        assert!(https_get(server.http, "/healthz", &pki.rogue_ca, None).await.is_err());
    });
    let p = plain_http(server.http);
    assert!(!p.starts_with("HTTP/1.1 200"), "plaintext HTTP answered: {p:?}");
}

#[test]
fn mutual_tls_requires_a_client_certificate_from_the_ca() {
    let pki = Pki::new();
    let server = common::TestServer::start(pki.config(true));
    rt().block_on(async {
        grpc_works(server.grpc, &pki.ca, Some(&pki.client))
            .await
            .expect("gRPC with a client certificate");
        let none = grpc_works(server.grpc, &pki.ca, None).await;
        assert!(none.is_err(), "gRPC without a client certificate: {none:?}");
        let rogue = grpc_works(server.grpc, &pki.ca, Some(&pki.rogue_client)).await;
        assert!(rogue.is_err(), "gRPC with another CA's certificate: {rogue:?}");

        let h = https_get(server.http, "/healthz", &pki.ca, Some(&pki.client)).await;
        assert!(ok_200(&h), "{h:?}");
        let none = https_get(server.http, "/healthz", &pki.ca, None).await;
        assert!(!ok_200(&none), "HTTPS without a client certificate: {none:?}");
        let rogue = https_get(server.http, "/healthz", &pki.ca, Some(&pki.rogue_client)).await;
        assert!(!ok_200(&rogue), "HTTPS with another CA's certificate: {rogue:?}");
        // The listener still serves after refusing.
        assert!(ok_200(&https_get(server.http, "/readyz", &pki.ca, Some(&pki.client)).await));
    });
}

fn startup_error(env: &[(&str, String)]) -> String {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_farsight"));
    cmd.args(["serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--db"])
        .arg(common::temp_db())
        .env("RUST_LOG", "off")
        .stdout(Stdio::null());
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = cmd.output().unwrap();
    assert!(!out.status.success());
    String::from_utf8_lossy(&out.stderr).trim().to_string()
}

#[test]
fn tls_misconfiguration_is_a_startup_error_naming_the_key() {
    let pki = Pki::new();
    let on = ("FARSIGHT__TLS__ENABLED", "true".to_string());
    let cert = |p: &str| ("FARSIGHT__TLS__CERT", pki.path(p));
    let key = |p: &str| ("FARSIGHT__TLS__KEY", pki.path(p));
    let e = startup_error(std::slice::from_ref(&on));
    assert_eq!(e, "error: config: tls.cert: required when tls.enabled = true");
    let e = startup_error(&[on.clone(), cert("missing.pem"), key("server.key")]);
    assert!(
        e.starts_with("error: start-up: tls.cert: cannot read") && e.contains("missing.pem"),
        "{e}"
    );
    let e = startup_error(&[on.clone(), cert("server.key"), key("server.key")]);
    assert!(e.contains("tls.cert:") && e.contains("no certificate"), "{e}");
    let e = startup_error(&[on.clone(), cert("server.pem"), key("server.pem")]);
    assert!(e.contains("tls.key:") && e.contains("no usable private key"), "{e}");
    // A key that is not the certificate's.
    let e = startup_error(&[on.clone(), cert("other.pem"), key("server.key")]);
    assert!(e.contains("tls.key:") && e.contains("does not fit"), "{e}");
    let e = startup_error(&[
        on,
        cert("server.pem"),
        key("server.key"),
        ("FARSIGHT__TLS__CLIENT_CA", pki.path("nope.pem")),
    ]);
    assert!(e.contains("tls.client_ca: cannot read"), "{e}");
}
