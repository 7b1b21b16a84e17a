//! Tokens and roles, as a user meets them: the real `serve` and `token` commands, reqwest
//! and a tonic client. A server without tokens on loopback is open (the other tests); the
//! first token turns authentication on; the roles gate what a token may do over REST and
//! gRPC; a revoked token is refused on its next request; a non-loopback listener without
//! tokens refuses to start.

mod common;

use std::process::Command;

use common::*;
use flexstate::grpc::proto;
use flexstate::grpc::proto::estimation_service_client::EstimationServiceClient;
use serde_json::Value;

async fn send(
    s: &Server,
    method: reqwest::Method,
    path: &str,
    token: Option<&str>,
    body: Option<&str>,
) -> (u16, reqwest::header::HeaderMap, Value) {
    let r = request(&reqwest::Client::new(), s, method, path, token, body).await;
    let status = r.status().as_u16();
    let headers = r.headers().clone();
    let v = r.json().await.unwrap_or(Value::Null);
    (status, headers, v)
}

/// A Run stream's first answer with `token`: the status it ends with (or OK and a frame).
async fn run_status(s: &Server, token: Option<&str>) -> tonic::Code {
    let mut client = EstimationServiceClient::connect(s.grpc.clone())
        .await
        .unwrap();
    let frames = vec![start_frame(vec!["cart".into(), "mid".into(), "tip".into()])];
    let mut req = tonic::Request::new(tokio_stream::iter(frames));
    if let Some(t) = token {
        req.metadata_mut()
            .insert("authorization", format!("Bearer {t}").parse().unwrap());
    }
    match client.run(req).await {
        Err(status) => status.code(),
        Ok(resp) => {
            let mut inbound = resp.into_inner();
            match inbound.message().await {
                Ok(Some(proto::ServerFrame { .. })) => tonic::Code::Ok,
                Ok(None) => tonic::Code::Ok,
                Err(status) => status.code(),
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tokens_gate_rest_and_grpc_by_role_and_revoking_takes_effect_at_once() {
    let db = temp_db("auth-roles");
    // The first admin token, made against the database before the server starts.
    let admin = create_token(&db, "first-admin", "admin");
    let s = Server::start(&db, &[]);
    use reqwest::Method;

    // No token: 401 with a Bearer challenge; the health checks stay open.
    let (st, headers, p) = send(&s, Method::GET, "/api/v1/robots", None, None).await;
    assert_eq!(st, 401, "{p}");
    assert!(
        headers["www-authenticate"]
            .to_str()
            .unwrap()
            .starts_with("Bearer"),
        "{headers:?}"
    );
    assert_eq!(p["grpc_code"], "Unauthenticated", "{p}");
    for open in ["/healthz", "/readyz", "/openapi.json"] {
        let (st, _, _) = send(&s, Method::GET, open, None, None).await;
        assert_eq!(st, 200, "{open}");
    }
    let (st, _, _) = send(&s, Method::GET, "/metrics", None, None).await;
    assert_eq!(st, 401, "/metrics needs a reader");
    let (st, _, _) = send(
        &s,
        Method::GET,
        "/api/v1/robots",
        Some("fst_not-a-token"),
        None,
    )
    .await;
    assert_eq!(st, 401);

    // The admin provisions a robot and bank and makes a reader and an operator.
    let client = reqwest::Client::new();
    let r = client
        .post(s.url("/api/v1/robots?id=flashman"))
        .bearer_auth(&admin)
        .header("content-type", "application/toml")
        .body(flexstate::demo::DEMO_ROBOT_TOML)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 201);
    let (st, _, p) = send(
        &s,
        Method::POST,
        "/api/v1/banks?id=payload",
        Some(&admin),
        Some(flexstate::demo::DEMO_BANK_JSON),
    )
    .await;
    assert_eq!(st, 201, "{p}");
    let mut secrets = std::collections::HashMap::new();
    for (name, role) in [("viewer", "reader"), ("cell-3", "operator")] {
        let p = token_over_rest(&s, &admin, name, role).await;
        assert_eq!(p["role"], role);
        secrets.insert(name, p["secret"].as_str().unwrap().to_owned());
    }
    let (reader, operator) = (&secrets["viewer"], &secrets["cell-3"]);
    // The list shows names and roles, never a secret.
    let (st, _, p) = send(&s, Method::GET, "/api/v1/tokens", Some(&admin), None).await;
    assert_eq!(st, 200);
    let text = p.to_string();
    assert!(text.contains("cell-3") && !text.contains("fst_"), "{text}");
    assert_eq!(p["items"].as_array().unwrap().len(), 3);

    // A reader reads; it may not write or list tokens; an operator may not change robots
    // or banks.
    let bank = Some(flexstate::demo::DEMO_BANK_JSON);
    for (method, path, token, body, want) in [
        (Method::GET, "/api/v1/robots", reader, None, 200),
        (Method::GET, "/metrics", reader, None, 200),
        (Method::POST, "/api/v1/banks?id=other", reader, bank, 403),
        (Method::GET, "/api/v1/tokens", reader, None, 403),
        (Method::DELETE, "/api/v1/banks/payload", operator, None, 403),
    ] {
        let (st, _, p) = send(&s, method.clone(), path, Some(token), body).await;
        assert_eq!(st, want, "{method} {path}: {p}");
        if want == 403 {
            assert_eq!(p["grpc_code"], "PermissionDenied", "{p}");
        }
    }

    // gRPC: a Run needs an operator.
    assert_eq!(run_status(&s, None).await, tonic::Code::Unauthenticated);
    assert_eq!(
        run_status(&s, Some(reader)).await,
        tonic::Code::PermissionDenied
    );
    assert_eq!(run_status(&s, Some(operator)).await, tonic::Code::Ok);
    assert_eq!(run_status(&s, Some(&admin)).await, tonic::Code::Ok);

    // A revoked token's open stream ends UNAUTHENTICATED within about a second.
    let mut grpc = EstimationServiceClient::connect(s.grpc.clone())
        .await
        .unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    tx.send(start_frame(vec!["cart".into(), "mid".into(), "tip".into()]))
        .await
        .unwrap();
    let mut req = tonic::Request::new(tokio_stream::wrappers::ReceiverStream::new(rx));
    req.metadata_mut().insert(
        "authorization",
        format!("Bearer {operator}").parse().unwrap(),
    );
    let mut inbound = grpc.run(req).await.unwrap().into_inner();
    let started = inbound.message().await.unwrap();
    assert!(started.is_some(), "the operator's run starts");
    let (st, _, _) = send(
        &s,
        Method::DELETE,
        "/api/v1/tokens/cell-3",
        Some(&admin),
        None,
    )
    .await;
    assert_eq!(st, 204);
    let revoked_at = std::time::Instant::now();
    let end = tokio::time::timeout(std::time::Duration::from_secs(5), async {
        loop {
            match inbound.message().await {
                Ok(Some(_)) => continue,
                Ok(None) => return tonic::Code::Ok,
                Err(status) => return status.code(),
            }
        }
    })
    .await
    .expect("the stream ends");
    assert_eq!(end, tonic::Code::Unauthenticated);
    assert!(revoked_at.elapsed() < std::time::Duration::from_secs(3));
    drop(tx);

    // Revoking takes effect on the next request; a token revoked twice is not found.
    let viewer = "/api/v1/tokens/viewer";
    for (method, path, token, want) in [
        (Method::DELETE, viewer, admin.as_str(), 204),
        (Method::GET, "/api/v1/robots", reader.as_str(), 401),
        (Method::DELETE, viewer, admin.as_str(), 404),
    ] {
        let (st, _, p) = send(&s, method.clone(), path, Some(token), None).await;
        assert_eq!(st, want, "{method} {path}: {p}");
    }
    // A token made by the CLI beside the running server works at once.
    let late = create_token(&db, "late", "reader");
    let (st, _, _) = send(&s, Method::GET, "/api/v1/runs", Some(&late), None).await;
    assert_eq!(st, 200);
    s.stop();
}

#[test]
fn a_reachable_listener_without_tokens_refuses_to_start_unless_told() {
    let db = temp_db("auth-bind");
    let db_s = db.to_str().unwrap();
    let args = [
        "serve",
        "--database",
        db_s,
        "--http-addr",
        "0.0.0.0:0",
        "--grpc-addr",
        "127.0.0.1:0",
    ];
    let o = flexstate(&args);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("0.0.0.0:0")
            && err.contains("--insecure-no-auth")
            && err.contains("token create"),
        "{err}"
    );
    // Told so, it serves open; with a token it needs no flag.
    let reachable = |extra: &[&str]| {
        let mut child = Command::new(env!("CARGO_BIN_EXE_flexstate"))
            .args(args)
            .args(extra)
            .env("RUST_LOG", "warn")
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let mut line = String::new();
        std::io::BufRead::read_line(
            &mut std::io::BufReader::new(child.stdout.take().unwrap()),
            &mut line,
        )
        .unwrap();
        let _ = child.kill();
        let _ = child.wait();
        line
    };
    let line = reachable(&["--insecure-no-auth"]);
    assert!(line.starts_with("flexstate listening"), "{line}");
    create_token(&db, "admin", "admin");
    let line = reachable(&[]);
    assert!(line.starts_with("flexstate listening"), "{line}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_opened_without_a_token_ends_once_authentication_is_turned_on() {
    let db = temp_db("auth-turned-on");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    let (frames, layout) = cell_frames(200, 10);
    let stream = open_stream(&s).await;
    stream.tx.send(start_frame(layout)).await.unwrap();
    for f in frames {
        stream.tx.send(f).await.unwrap();
    }
    while stream.last_ack() != Some(199) {
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    // The first token, made beside the running server, turns authentication on.
    let made_at = std::time::Instant::now();
    create_token(&db, "first", "admin");
    let _ = stream.done.await;
    let r = stream.received.lock().unwrap();
    let e = r
        .error
        .as_ref()
        .expect("the open stream went on without a token");
    assert_eq!(e.code(), tonic::Code::Unauthenticated, "{e:?}");
    assert!(
        e.message().contains("authentication was turned on"),
        "{e:?}"
    );
    assert!(made_at.elapsed() < std::time::Duration::from_secs(4));
    assert_eq!(
        r.acks.iter().max(),
        Some(&199),
        "what it sent is acknowledged"
    );
    drop(r);
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn open_metrics_serves_metrics_without_a_token_and_nothing_else() {
    let db = temp_db("auth-open-metrics");
    create_token(&db, "admin", "admin");
    let s = Server::start(&db, &["--open-metrics"]);
    let (st, _, _) = send(&s, reqwest::Method::GET, "/metrics", None, None).await;
    assert_eq!(st, 200);
    let (st, _, _) = send(&s, reqwest::Method::GET, "/api/v1/runs", None, None).await;
    assert_eq!(st, 401);
    s.stop();
}
