//! TLS as a cell network meets it: certificates made in the test (rcgen), the real `serve`
//! with `--tls-cert`/`--tls-key` (and a client CA for mutual TLS), reqwest and tonic over
//! rustls. Both listeners speak only TLS; a client certificate named in `--tls-clients`
//! authenticates as that identity and one that is not is refused naming its subject; a
//! certificate replaced on disk is served to the next handshake while a stream opened
//! before it keeps streaming to its Finish.

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use common::*;
use flexstate::grpc::proto::estimation_service_client::EstimationServiceClient;
use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair};
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Identity};

/// A certificate authority made for the test.
struct Ca {
    issuer: Issuer<'static, KeyPair>,
    pem: String,
}

fn ca(name: &str) -> Ca {
    let key = KeyPair::generate().unwrap();
    let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    params.distinguished_name.push(DnType::CommonName, name);
    let pem = params.self_signed(&key).unwrap().pem();
    Ca {
        issuer: Issuer::new(params, key),
        pem,
    }
}

/// A certificate and key (PEM) signed by `ca`, for `names` (DNS names or IP addresses),
/// with subject `CN=cn`.
fn leaf(ca: &Ca, cn: &str, names: &[&str]) -> (String, String) {
    leaf_with(ca, &[(DnType::CommonName, cn)], names)
}

/// A certificate and key signed by `ca` whose subject's RDNs are `subject`, in order.
fn leaf_with(ca: &Ca, subject: &[(DnType, &str)], names: &[&str]) -> (String, String) {
    let key = KeyPair::generate().unwrap();
    let mut params =
        CertificateParams::new(names.iter().map(|n| n.to_string()).collect::<Vec<_>>()).unwrap();
    params.distinguished_name = rcgen::DistinguishedName::new();
    for (kind, value) in subject {
        params.distinguished_name.push(kind.clone(), *value);
    }
    let cert = params.signed_by(&key, &ca.issuer).unwrap();
    (cert.pem(), key.serialize_pem())
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// The server's files: its certificate and key from `server_ca`, and the client CA.
struct Files {
    cert: PathBuf,
    key: PathBuf,
    client_ca: PathBuf,
}

fn server_files(dir: &Path, server_ca: &Ca, client_ca: &Ca) -> Files {
    let (cert, key) = leaf(server_ca, "flexstate", &["localhost", "127.0.0.1"]);
    Files {
        cert: write(dir, "server.pem", &cert),
        key: write(dir, "server.key", &key),
        client_ca: write(dir, "clients-ca.pem", &client_ca.pem),
    }
}

fn start_tls(db: &Path, f: &Files, extra: &[&str]) -> Server {
    let mut args = vec![
        "--tls-cert",
        f.cert.to_str().unwrap(),
        "--tls-key",
        f.key.to_str().unwrap(),
        "--tls-client-ca",
        f.client_ca.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    Server::start(db, &args)
}

/// A gRPC channel trusting `ca`, presenting `identity` (certificate, key) if given.
async fn channel(
    s: &Server,
    ca: &Ca,
    identity: Option<&(String, String)>,
) -> Result<EstimationServiceClient<Channel>, tonic::transport::Error> {
    let mut tls = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(&ca.pem))
        .domain_name("localhost");
    if let Some((c, k)) = identity {
        tls = tls.identity(Identity::from_pem(c, k));
    }
    let ch = Channel::from_shared(s.grpc.clone())
        .unwrap()
        .tls_config(tls)?
        .connect()
        .await?;
    Ok(EstimationServiceClient::new(ch))
}

/// An HTTPS client trusting `ca`, presenting `identity` if given.
fn https(ca: &Ca, identity: Option<&(String, String)>) -> reqwest::Client {
    use rustls::pki_types::pem::PemObject;
    use rustls::pki_types::{CertificateDer, PrivateKeyDer};
    let mut roots = rustls::RootCertStore::empty();
    roots
        .add(CertificateDer::from_pem_slice(ca.pem.as_bytes()).unwrap())
        .unwrap();
    let builder = rustls::ClientConfig::builder_with_provider(flexstate::tls::provider())
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots);
    let config = match identity {
        None => builder.with_no_client_auth(),
        Some((c, k)) => builder
            .with_client_auth_cert(
                vec![CertificateDer::from_pem_slice(c.as_bytes()).unwrap()],
                PrivateKeyDer::from_pem_slice(k.as_bytes()).unwrap(),
            )
            .unwrap(),
    };
    reqwest::Client::builder()
        .tls_backend_preconfigured(config)
        .build()
        .unwrap()
}

#[tokio::test(flavor = "multi_thread")]
async fn both_listeners_speak_tls_and_client_certificates_authenticate_by_subject() {
    let db = temp_db("tls-mtls");
    let dir = db.parent().unwrap().join("tls-mtls-pki");
    std::fs::create_dir_all(&dir).unwrap();
    let (server_ca, client_ca) = (ca("server CA"), ca("cell CA"));
    let files = server_files(&dir, &server_ca, &client_ca);
    let admin = create_token(&db, "admin", "admin");
    let s = start_tls(&db, &files, &["--tls-clients", "cell-3:operator:CN=cell-3"]);
    assert!(s.http.starts_with("https://"), "{}", s.http);

    // Plain HTTP to the TLS port gets no HTTP answer.
    let plain = s.http.replace("https://", "http://");
    assert!(
        reqwest::Client::new()
            .get(format!("{plain}/healthz"))
            .timeout(Duration::from_secs(5))
            .send()
            .await
            .is_err(),
        "plain HTTP was answered on the TLS listener"
    );
    // A client that does not trust the server's CA refuses it.
    assert!(
        https(&client_ca, None)
            .get(s.url("/healthz"))
            .send()
            .await
            .is_err()
    );

    let anonymous = https(&server_ca, None);
    let r = anonymous.get(s.url("/healthz")).send().await.unwrap();
    assert_eq!(r.status(), 200, "the health check stays open over TLS");
    let r = anonymous.get(s.url("/api/v1/runs")).send().await.unwrap();
    assert_eq!(r.status(), 401);
    let r = anonymous
        .post(s.url("/api/v1/robots?id=flashman"))
        .bearer_auth(&admin)
        .header("content-type", "application/json")
        .body(robot_json())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201, "a token works over TLS");
    let r = anonymous
        .post(s.url("/api/v1/banks?id=payload"))
        .bearer_auth(&admin)
        .header("content-type", "application/json")
        .body(flexstate::demo::DEMO_BANK_JSON)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);

    // The mapped certificate acts as operator cell-3: it reads, it may not configure.
    let cell3 = leaf(&client_ca, "cell-3", &["cell-3.plant"]);
    let as_cell3 = https(&server_ca, Some(&cell3));
    let r = as_cell3.get(s.url("/api/v1/runs")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let r = as_cell3
        .delete(s.url("/api/v1/robots/flashman"))
        .header("if-match", "*")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 403);
    let body = r.text().await.unwrap();
    assert!(
        body.contains("cell-3") && body.contains("operator"),
        "{body}"
    );

    // A certificate from the client CA whose subject is not mapped is refused by name.
    let stranger = leaf(&client_ca, "stranger", &["stranger.plant"]);
    let r = https(&server_ca, Some(&stranger))
        .get(s.url("/api/v1/runs"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    let body = r.text().await.unwrap();
    assert!(body.contains("CN=stranger"), "{body}");
    // A certificate from another CA fails the handshake.
    let foreign = leaf(&ca("rogue CA"), "cell-3", &["cell-3.plant"]);
    assert!(
        https(&server_ca, Some(&foreign))
            .get(s.url("/api/v1/runs"))
            .send()
            .await
            .is_err(),
        "a certificate the client CA did not sign was accepted"
    );

    // gRPC: the certificate streams a run as cell-3; without it or a token, UNAUTHENTICATED.
    let (frames, layout) = cell_frames(300, 10);
    let stream = open_stream_with(channel(&s, &server_ca, Some(&cell3)).await.unwrap(), None);
    stream.tx.send(start_frame(layout.clone())).await.unwrap();
    for f in frames {
        stream.tx.send(f).await.unwrap();
    }
    let got = stream.finish().await;
    assert!(got.error.is_none(), "{:?}", got.error);
    assert_eq!(got.summary.map(|s| s.samples), Some(300));

    // loadgen over TLS with a token (it stores its robot and bank as the admin).
    let ca_file = write(&dir, "server-ca.pem", &server_ca.pem);
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_flexstate"))
        .args([
            "loadgen", "--grpc", &s.grpc, "--http", &s.http, "--robots", "2",
        ])
        .args([
            "--seconds",
            "1",
            "--ca",
            ca_file.to_str().unwrap(),
            "--token",
            &admin,
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["failed_streams"], 0, "{report}");
    assert!(report["estimates"].as_u64().unwrap() > 1000, "{report}");

    let bare = open_stream_with(channel(&s, &server_ca, None).await.unwrap(), None);
    // The server may refuse the stream before this frame is sent (the request stream is
    // then dropped): what counts is how the stream ended.
    let _ = bare.tx.send(start_frame(layout)).await;
    let _ = bare.done.await;
    let code = bare
        .received
        .lock()
        .unwrap()
        .error
        .as_ref()
        .map(|e| e.code());
    assert_eq!(code, Some(tonic::Code::Unauthenticated));
    s.stop();
}

#[tokio::test(flavor = "multi_thread")]
async fn a_replaced_certificate_is_served_to_new_handshakes_while_an_open_stream_keeps_going() {
    let db = temp_db("tls-reload");
    let dir = db.parent().unwrap().join("tls-reload-pki");
    std::fs::create_dir_all(&dir).unwrap();
    let (old_ca, client_ca) = (ca("old server CA"), ca("cell CA"));
    let files = server_files(&dir, &old_ca, &client_ca);
    let s = start_tls(&db, &files, &[]);
    let http = https(&old_ca, None);
    for (path, body) in [
        ("/api/v1/robots?id=flashman", robot_json()),
        (
            "/api/v1/banks?id=payload",
            flexstate::demo::DEMO_BANK_JSON.to_owned(),
        ),
    ] {
        let r = http
            .post(s.url(path))
            .header("content-type", "application/json")
            .body(body)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 201);
    }

    // A stream opened under the old certificate.
    let (frames, layout) = cell_frames(2_000, 10);
    let mut frames = frames.into_iter();
    let stream = open_stream_with(channel(&s, &old_ca, None).await.unwrap(), None);
    stream.tx.send(start_frame(layout)).await.unwrap();
    for f in frames.by_ref().take(100) {
        stream.tx.send(f).await.unwrap();
    }

    // The certificate is renewed from another CA; the key is written first, then the
    // certificate (a moment in between where the pair does not match).
    let new_ca = ca("new server CA");
    let (cert, key) = leaf(&new_ca, "flexstate", &["localhost", "127.0.0.1"]);
    std::fs::write(&files.key, key).unwrap();
    tokio::time::sleep(Duration::from_millis(1500)).await;
    std::fs::write(&files.cert, cert).unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    loop {
        let new_ok = channel(&s, &new_ca, None).await.is_ok();
        if new_ok {
            break;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "the new certificate was not served within 10 s"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    assert!(
        channel(&s, &old_ca, None).await.is_err(),
        "a new handshake still got the old certificate"
    );
    let r = https(&new_ca, None).get(s.url("/healthz")).send().await;
    assert_eq!(r.map(|r| r.status().as_u16()).ok(), Some(200));

    // The old stream never noticed.
    for f in frames {
        stream.tx.send(f).await.unwrap();
    }
    let got = stream.finish().await;
    assert!(got.error.is_none(), "{:?}", got.error);
    assert_eq!(got.summary.map(|s| s.samples), Some(2_000));
    assert_eq!(got.acks.iter().max(), Some(&1_999));
    s.stop();
}

/// Issue 34 item 2: a client certificate's subject is compared as a parsed name. A
/// certificate from the trusted CA whose one CN is `cell-3,O=Plant` is not the identity
/// of subject `CN=cell-3,O=Plant` (two attributes); the certificate that has those two is.
#[tokio::test(flavor = "multi_thread")]
async fn a_comma_inside_a_certificate_name_is_not_a_second_attribute() {
    let db = temp_db("tls-comma");
    let dir = db.parent().unwrap().join("tls-comma-pki");
    std::fs::create_dir_all(&dir).unwrap();
    let (server_ca, client_ca) = (ca("server CA"), ca("cell CA"));
    let files = server_files(&dir, &server_ca, &client_ca);
    let s = start_tls(
        &db,
        &files,
        &["--tls-clients", "cell-3:operator:CN=cell-3, O=Plant"],
    );
    let genuine = leaf_with(
        &client_ca,
        &[
            (DnType::CommonName, "cell-3"),
            (DnType::OrganizationName, "Plant"),
        ],
        &[],
    );
    let impostor = leaf(&client_ca, "cell-3,O=Plant", &[]);
    let r = https(&server_ca, Some(&genuine))
        .get(s.url("/api/v1/runs"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "the configured subject is let in");
    let r = https(&server_ca, Some(&impostor))
        .get(s.url("/api/v1/runs"))
        .send()
        .await
        .unwrap();
    assert_eq!(
        r.status(),
        401,
        "one CN with a comma in it was taken for two attributes"
    );
    let body: serde_json::Value = r.json().await.unwrap();
    // Named with its escape, so the log and the client see which certificate it was.
    assert!(
        body["detail"]
            .as_str()
            .unwrap()
            .contains(r"CN=cell-3\,O\=Plant"),
        "{body}"
    );
    // Over gRPC alike: the impostor cannot open a run.
    let mut client = channel(&s, &server_ca, Some(&impostor)).await.unwrap();
    let frames = vec![start_frame(vec!["cart".into(), "mid".into(), "tip".into()])];
    let code = match client.run(tokio_stream::iter(frames)).await {
        Err(status) => status.code(),
        Ok(resp) => match resp.into_inner().message().await {
            Err(status) => status.code(),
            Ok(_) => tonic::Code::Ok,
        },
    };
    assert_eq!(code, tonic::Code::Unauthenticated);
    s.stop();
}

#[test]
fn tls_settings_that_cannot_work_stop_the_start_naming_the_setting() {
    let db = temp_db("tls-bad");
    let dir = db.parent().unwrap().join("tls-bad-pki");
    std::fs::create_dir_all(&dir).unwrap();
    let c = ca("server CA");
    let files = server_files(&dir, &c, &c);
    let other_key = write(
        &dir,
        "other.key",
        &KeyPair::generate().unwrap().serialize_pem(),
    );
    let not_pem = write(&dir, "garbage.pem", "not a certificate");
    let cert = files.cert.to_str().unwrap();
    let key = files.key.to_str().unwrap();
    for (args, expect) in [
        (vec!["--tls-cert", cert], "tls_cert and tls_key go together"),
        (vec!["--tls-key", key], "tls_cert and tls_key go together"),
        (
            vec!["--tls-cert", not_pem.to_str().unwrap(), "--tls-key", key],
            "tls_cert",
        ),
        (
            vec!["--tls-cert", cert, "--tls-key", other_key.to_str().unwrap()],
            "tls_key",
        ),
        (
            vec!["--tls-client-ca", files.client_ca.to_str().unwrap()],
            "tls_client_ca needs tls_cert",
        ),
        (
            vec!["--tls-clients", "cell:superuser:CN=cell"],
            "expected reader, operator or admin",
        ),
        // A subject that is no distinguished name stops the start, naming it.
        (
            vec!["--tls-clients", "cell:operator:CN=a\"b"],
            "'\"' must be escaped",
        ),
        (
            vec!["--tls-clients", "cell:operator:XX=cell"],
            "'XX' is not an attribute type",
        ),
    ] {
        let o = serve_command(&db).args(&args).output().unwrap();
        assert!(!o.status.success(), "{args:?} started");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(expect), "{args:?}: {err}");
    }
}
