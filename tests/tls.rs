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

    /// (certificate PEM, key PEM) for these names, as a server or a client.
    fn leaf(&self, server: bool, names: &[&str]) -> (String, String) {
        let mut p = CertificateParams::new(names.iter().map(|n| n.to_string()).collect::<Vec<_>>()).unwrap();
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
        let write = |name: &str, (cert, key): (String, String)| {
            std::fs::write(dir.join(format!("{name}.pem")), cert).unwrap();
            std::fs::write(dir.join(format!("{name}.key")), key).unwrap();
        };
        // The TLS sidecar's certificate names localhost and 127.0.0.1; the mTLS sidecar's only
        // localhost (so https://127.0.0.1 to it is a name mismatch).
        write("server", ca.leaf(true, &["localhost", "127.0.0.1"]));
        write("named", ca.leaf(true, &["localhost"]));
        write("other", rogue.leaf(true, &["localhost"]));
        let client = ca.leaf(false, &["localhost"]);
        let rogue_client = rogue.leaf(false, &["localhost"]);
        write("client", client.clone());
        write("rogue-client", rogue_client.clone());
        std::fs::write(dir.join("ca.pem"), &ca.pem).unwrap();
        std::fs::write(dir.join("rogue-ca.pem"), &rogue.pem).unwrap();
        Pki {
            client,
            rogue_client,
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
            cert: self.path(if mutual { "named.pem" } else { "server.pem" }),
            key: self.path(if mutual { "named.key" } else { "server.key" }),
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
            policy: String::new(),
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

/// `farsight ARGS`: (success, stdout, stderr).
fn cli(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_farsight"))
        .args(args)
        .env("RUST_LOG", "off")
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let text = |b: &[u8]| String::from_utf8_lossy(b).trim().to_string();
    (out.status.success(), text(&out.stdout), text(&out.stderr))
}

/// `farsight client` on KITTI 000107 (near mode): its JSON, or the error line.
fn client(server: &str, tls: &[&str], data: &std::path::Path) -> Result<serde_json::Value, String> {
    let kitti = data.join("kitti/object");
    let mut args = vec!["client", "--server", server];
    args.extend_from_slice(tls);
    args.extend_from_slice(&["--kitti", kitti.to_str().unwrap(), "--frame", "000107", "--mode", "near"]);
    let (ok, out, err) = cli(&args);
    if ok {
        Ok(serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: {out}")))
    } else {
        Err(err)
    }
}

/// The one error line of a client that must fail before sending a frame; it names `needles`.
fn refused(args: &[&str], needles: &[&str]) {
    let (ok, out, err) = cli(args);
    assert!(!ok, "{args:?} succeeded: {out}");
    eprintln!("{err}");
    assert_eq!(err.lines().count(), 1, "{args:?}: {err}");
    assert!(err.starts_with("error: "), "{err}");
    for n in needles {
        assert!(err.contains(n), "{args:?}: {err:?} lacks {n:?}");
    }
}

/// `farsight load` that must fail at connecting.
fn refused_load(server: &str, tls: &[&str], needles: &[&str]) {
    let mut a = vec!["load", "--server", server];
    a.extend_from_slice(tls);
    a.extend_from_slice(&["--synthetic", "160x64", "--streams", "1", "--seconds", "1"]);
    refused(&a, needles);
}

/// `farsight load` for a second, unary near-mode frames: the answers per status code.
fn load(server: &str, tls: &[&str], json: &std::path::Path) -> serde_json::Value {
    let mut args = vec!["load", "--server", server];
    args.extend_from_slice(tls);
    let json_s = json.to_str().unwrap();
    args.extend_from_slice(&[
        "--streams",
        "1",
        "--seconds",
        "1",
        "--rpc",
        "unary",
        "--synthetic",
        "160x64",
        "--mode",
        "near",
        "--json",
        json_s,
    ]);
    let (ok, out, err) = cli(&args);
    assert!(ok, "{args:?}: {out}\n{err}");
    serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(json).unwrap()).unwrap()["codes"].clone()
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
            c.get_learner_state(pb::LearnerStateRequest {
                camera_id: "x".into(),
                policy: String::new(),
            })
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

    // The project's own clients over TLS.
    let https = format!("https://{}", server.grpc);
    let (ca, rogue_ca) = (pki.path("ca.pem"), pki.path("rogue-ca.pem"));
    let codes = load(&https, &["--tls-ca", &ca], &pki.dir.join("load-tls.json"));
    assert!(codes["OK"].as_u64().unwrap_or(0) >= 1, "farsight load over TLS: {codes}");
    if let Some(data) = common::require_shared("farsight client over TLS on KITTI 000107") {
        let v = client(&https, &["--tls-ca", &ca], &data).unwrap();
        assert_eq!(v["frame"], "000107");
        assert!(!v["detections"].as_array().unwrap().is_empty(), "no detections over TLS: {v}");
    }
    refused_load(&https, &["--tls-ca", &rogue_ca], &["unknown CA", "--tls-ca", "rogue-ca.pem"]);
    refused_load(&https, &[], &["--tls-ca: required with an https:// server"]);
    let plain = format!("http://{}", server.grpc);
    refused_load(&plain, &[], &["--server http://", "use https://"]);
    refused_load(&plain, &["--tls-ca", &ca], &["--server: ", "use https://"]);
    refused(
        &[
            "load",
            "--server",
            &https,
            "--tls-ca",
            &pki.path("server.key"),
            "--synthetic",
            "160x64",
        ],
        &["--tls-ca: ", "no PEM certificate"],
    );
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

    // The project's own clients with mutual TLS: the certificate names localhost only.
    let port = server.grpc.port();
    let https = format!("https://localhost:{port}");
    let ca = pki.path("ca.pem");
    let (cert, key) = (pki.path("client.pem"), pki.path("client.key"));
    let (rogue_cert, rogue_key) = (pki.path("rogue-client.pem"), pki.path("rogue-client.key"));
    let identity = ["--tls-ca", ca.as_str(), "--tls-cert", cert.as_str(), "--tls-key", key.as_str()];
    let codes = load(&https, &identity, &pki.dir.join("load-mtls.json"));
    assert!(codes["OK"].as_u64().unwrap_or(0) >= 1, "farsight load over mTLS: {codes}");
    if let Some(data) = common::require_shared("farsight client and replay over mTLS on KITTI 000107") {
        let v = client(&https, &identity, &data).unwrap();
        assert!(!v["detections"].as_array().unwrap().is_empty(), "no detections over mTLS: {v}");
        let kitti = data.join("kitti/object");
        let mut args = vec!["replay", "--server", &https];
        args.extend_from_slice(&identity);
        args.extend_from_slice(&["--kitti", kitti.to_str().unwrap(), "--frames", "000107", "--modes", "near"]);
        let (ok, out, err) = cli(&args);
        assert!(ok && out.contains("near"), "replay over mTLS: {out}\n{err}");
    }
    refused_load(
        &https,
        &["--tls-ca", &ca],
        &["missing client certificate", "--tls-cert FILE --tls-key FILE"],
    );
    refused_load(
        &https,
        &["--tls-ca", &ca, "--tls-cert", &rogue_cert, "--tls-key", &rogue_key],
        &["refused the client certificate", "rogue-client.pem"],
    );
    refused_load(
        &format!("https://127.0.0.1:{port}"),
        &identity,
        &["name mismatch", "--server https://127.0.0.1"],
    );
    // A certificate without its key is a usage error before anything connects.
    let (ok, _, err) = cli(&["client", "--server", &https, "--tls-ca", &ca, "--tls-cert", &cert]);
    assert!(!ok && err.contains("--tls-key"), "{err}");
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
