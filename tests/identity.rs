//! What one identity may take and what is recorded about it, as a user meets it (the real
//! `serve`, reqwest, tonic): a token's open runs are capped so one client opening 300
//! streams leaves room for another token's run; REST's rate limits answer 429 with
//! `Retry-After` to the client over them and no one else; every configuration and token
//! change is in the audit trail with who, from where and which revision; an internal
//! error tells the client a correlation id and nothing of its cause.

mod common;

use std::net::{IpAddr, Ipv4Addr};
use std::time::Duration;

use common::*;
use flexstate::grpc::proto::estimation_service_client::EstimationServiceClient;
use reqwest::Method;
use serde_json::Value;

#[tokio::test(flavor = "multi_thread")]
async fn one_token_opening_300_streams_leaves_room_for_another_tokens_run() {
    let db = temp_db("runs-per-token");
    let admin = create_token(&db, "admin", "admin");
    let greedy = create_token(&db, "greedy", "operator");
    let cell = create_token(&db, "cell-7", "operator");
    // 256 runs at most, a quarter of them (64) per token by default.
    let s = Server::start(&db, &[]);
    provision_as(&s, &admin).await;
    let layout = vec!["cart".to_owned(), "mid".to_owned(), "tip".to_owned()];

    // 300 streams over 4 connections (HTTP/2 allows 100 at once on each).
    let mut connections = Vec::new();
    for _ in 0..4 {
        connections.push(
            EstimationServiceClient::connect(s.grpc.clone())
                .await
                .unwrap(),
        );
    }
    let mut streams = Vec::new();
    for i in 0..300 {
        let st = open_stream_with(connections[i % 4].clone(), Some(&greedy));
        st.tx.send(start_frame(layout.clone())).await.unwrap();
        streams.push(st);
    }
    let (mut open, mut refused) = (0, 0);
    for st in &streams {
        match started(st).await {
            Ok(_) => open += 1,
            Err(e) => {
                assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
                assert!(e.message().contains("max_runs_per_token"), "{e:?}");
                refused += 1;
            }
        }
    }
    assert_eq!((open, refused), (64, 236));

    // Another token's run starts and finishes.
    let (frames, layout) = cell_frames(200, 10);
    let mine = open_stream_with(
        EstimationServiceClient::connect(s.grpc.clone())
            .await
            .unwrap(),
        Some(&cell),
    );
    mine.tx.send(start_frame(layout)).await.unwrap();
    for f in frames {
        mine.tx.send(f).await.unwrap();
    }
    let got = mine.finish().await;
    assert!(got.error.is_none(), "{:?}", got.error);
    assert_eq!(got.summary.map(|s| s.samples), Some(200));
    drop(streams);
    s.stop();
}

#[tokio::test(flavor = "multi_thread")]
async fn rest_rate_limits_slow_the_client_over_them_and_no_one_else() {
    // Without tokens: per client address (127.0.0.1 and 127.0.0.2 are both loopback).
    let db = temp_db("rate-address");
    let s = Server::start(&db, &["--rate-limit-per-s", "2", "--rate-limit-burst", "5"]);
    let from = |ip: [u8; 4]| {
        reqwest::Client::builder()
            .local_address(IpAddr::V4(Ipv4Addr::from(ip)))
            .build()
            .unwrap()
    };
    let (noisy, quiet) = (from([127, 0, 0, 1]), from([127, 0, 0, 2]));
    let mut limited = None;
    for _ in 0..20 {
        let r = request(&noisy, &s, Method::GET, "/api/v1/runs", None, None).await;
        if r.status() == 429 {
            limited = Some(r);
            break;
        }
        assert_eq!(r.status(), 200);
    }
    let r = limited.expect("20 requests at once passed a burst of 5");
    let retry: u64 = r.headers()["retry-after"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    assert!((1..=2).contains(&retry), "Retry-After {retry}");
    let p: Value = r.json().await.unwrap();
    assert!(p["detail"].as_str().unwrap().contains("127.0.0.1"), "{p}");
    assert_eq!(p["grpc_code"], "ResourceExhausted");
    let r = request(&quiet, &s, Method::GET, "/api/v1/runs", None, None).await;
    assert_eq!(r.status(), 200, "another address was limited too");
    // Health checks are never limited.
    let r = request(&noisy, &s, Method::GET, "/healthz", None, None).await;
    assert_eq!(r.status(), 200);
    s.stop();

    // With tokens: per token, so two cells behind one address do not share a bucket.
    let db = temp_db("rate-token");
    let a = create_token(&db, "cell-a", "reader");
    let b = create_token(&db, "cell-b", "reader");
    let s = Server::start(&db, &["--rate-limit-per-s", "2", "--rate-limit-burst", "5"]);
    let c = reqwest::Client::new();
    let mut codes = Vec::new();
    for _ in 0..20 {
        codes.push(
            request(&c, &s, Method::GET, "/api/v1/runs", Some(&a), None)
                .await
                .status()
                .as_u16(),
        );
    }
    assert!(codes.contains(&429), "{codes:?}");
    let r = request(&c, &s, Method::GET, "/api/v1/runs", Some(&b), None).await;
    assert_eq!(r.status(), 200, "the other token was limited too");
    // Guessing tokens takes from the address's bucket.
    let mut guesses = Vec::new();
    for i in 0..20 {
        let t = format!("fst_{i:064}");
        guesses.push(
            request(&c, &s, Method::GET, "/api/v1/runs", Some(&t), None)
                .await
                .status()
                .as_u16(),
        );
    }
    assert!(
        guesses.contains(&401) && guesses.contains(&429),
        "{guesses:?}"
    );
    s.stop();
}

#[tokio::test(flavor = "multi_thread")]
async fn every_configuration_and_token_change_is_in_the_audit_trail() {
    let db = temp_db("audit");
    let admin = create_token(&db, "root-admin", "admin");
    let s = Server::start(&db, &[]);
    let c = reqwest::Client::new();
    let robot = robot_json();
    let r = request(
        &c,
        &s,
        Method::POST,
        "/api/v1/robots?id=arm",
        Some(&admin),
        Some(&robot),
    )
    .await;
    assert_eq!(r.status(), 201);
    let r = c
        .put(s.url("/api/v1/robots/arm"))
        .bearer_auth(&admin)
        .header("if-match", "\"r1\"")
        .header("content-type", "application/json")
        .body(robot.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let r = c
        .delete(s.url("/api/v1/robots/arm"))
        .bearer_auth(&admin)
        .header("if-match", "\"r2\"")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    let r = request(
        &c,
        &s,
        Method::POST,
        "/api/v1/tokens",
        Some(&admin),
        Some(r#"{"name": "viewer", "role": "reader"}"#),
    )
    .await;
    assert_eq!(r.status(), 201);
    let viewer: Value = r.json().await.unwrap();
    let viewer = viewer["secret"].as_str().unwrap().to_owned();
    let r = request(
        &c,
        &s,
        Method::DELETE,
        "/api/v1/tokens/viewer",
        Some(&admin),
        None,
    )
    .await;
    assert_eq!(r.status(), 204);
    // The token a request carries cannot revoke itself (it would lock its holder out).
    let r = request(
        &c,
        &s,
        Method::DELETE,
        "/api/v1/tokens/root-admin",
        Some(&admin),
        None,
    )
    .await;
    assert_eq!(r.status(), 409);
    // A refused change is not recorded.
    let r = request(
        &c,
        &s,
        Method::POST,
        "/api/v1/robots?id=arm2",
        Some(&viewer),
        Some(&robot),
    )
    .await;
    assert_eq!(r.status(), 401);

    let r = request(&c, &s, Method::GET, "/api/v1/audit", Some(&admin), None).await;
    assert_eq!(r.status(), 200);
    let page: Value = r.json().await.unwrap();
    let rows: Vec<(String, String, String, String, String, Value)> = page["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            let s = |k: &str| e[k].as_str().unwrap().to_owned();
            (
                s("actor"),
                s("address"),
                s("action"),
                s("kind"),
                s("target"),
                e["revision"].clone(),
            )
        })
        .collect();
    // The effective OS user, as `Actor::cli` names it (never `$USER`).
    let user = std::process::Command::new("id")
        .arg("-un")
        .output()
        .unwrap();
    let user = String::from_utf8(user.stdout).unwrap().trim().to_owned();
    let who = |a: &str, addr: &str, act: &str, kind: &str, t: &str, rev: Value| {
        (
            a.to_owned(),
            addr.to_owned(),
            act.to_owned(),
            kind.to_owned(),
            t.to_owned(),
            rev,
        )
    };
    let local = "127.0.0.1";
    assert_eq!(
        rows,
        vec![
            who(
                "root-admin",
                local,
                "revoke",
                "token",
                "viewer",
                Value::Null
            ),
            who(
                "root-admin",
                local,
                "create",
                "token",
                "viewer",
                Value::Null
            ),
            who("root-admin", local, "delete", "robot", "arm", 2.into()),
            who("root-admin", local, "update", "robot", "arm", 2.into()),
            who("root-admin", local, "create", "robot", "arm", 1.into()),
            who(
                &format!("cli:{user}"),
                "local",
                "create",
                "token",
                "root-admin",
                Value::Null
            ),
        ]
    );
    // Pages continue from `next_before`; readers may not see the trail.
    let r = request(
        &c,
        &s,
        Method::GET,
        "/api/v1/audit?limit=4",
        Some(&admin),
        None,
    )
    .await;
    let first: Value = r.json().await.unwrap();
    let before = first["next_before"].as_i64().unwrap();
    let r = request(
        &c,
        &s,
        Method::GET,
        &format!("/api/v1/audit?limit=4&before={before}"),
        Some(&admin),
        None,
    )
    .await;
    let second: Value = r.json().await.unwrap();
    assert_eq!(second["items"].as_array().unwrap().len(), 2);
    assert!(second["next_before"].is_null());
    let reader = create_token(&db, "reader", "reader");
    tokio::time::sleep(Duration::from_millis(100)).await;
    let r = request(&c, &s, Method::GET, "/api/v1/audit", Some(&reader), None).await;
    assert_eq!(r.status(), 403);
    s.stop();
}

#[tokio::test(flavor = "multi_thread")]
async fn an_internal_error_gives_the_client_a_correlation_id_and_not_its_cause() {
    let db = temp_db("internal");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    let (frames, layout) = cell_frames(50, 10);
    let mut all = vec![start_frame(layout)];
    all.extend(frames);
    all.push(finish_frame());
    let run = exchange(&s, all).await;
    assert!(run.error.is_none(), "{:?}", run.error);
    // The store is damaged behind the server's back.
    let secret = "/var/secret/path.db: disk I/O";
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", db.display()))
        .await
        .unwrap();
    sqlx::query("UPDATE runs SET status = ? WHERE id = ?")
        .bind(secret)
        .bind(&run.run_id)
        .execute(&pool)
        .await
        .unwrap();
    pool.close().await;

    let r = reqwest::get(s.url(&format!("/api/v1/runs/{}", run.run_id)))
        .await
        .unwrap();
    assert_eq!(r.status(), 500);
    let p: Value = r.json().await.unwrap();
    let detail = p["detail"].as_str().unwrap();
    assert!(detail.contains("error id "), "{p}");
    assert!(
        !p.to_string().contains("secret") && !p.to_string().contains("runs.status"),
        "{p}"
    );

    let resumed = exchange(&s, vec![resume_frame(&run.run_id, 0)]).await;
    let e = resumed.error.expect("resuming a damaged run succeeded");
    assert_eq!(e.code(), tonic::Code::Internal);
    assert!(e.message().contains("error id "), "{e:?}");
    assert!(!e.message().contains("secret"), "{e:?}");
    s.stop();
}

#[tokio::test(flavor = "multi_thread")]
async fn one_connection_carries_at_most_max_streams_per_connection_streams_at_once() {
    let db = temp_db("streams-per-connection");
    let s = Server::start(&db, &["--max-streams-per-connection", "2"]);
    provision(&s).await;
    let layout = vec!["cart".to_owned(), "mid".to_owned(), "tip".to_owned()];
    let conn = EstimationServiceClient::connect(s.grpc.clone())
        .await
        .unwrap();
    // One at a time: the first stream's round trip also settles the connection's HTTP/2
    // settings (a limit applies once the client has acknowledged it).
    let mut streams = Vec::new();
    for _ in 0..3 {
        let st = open_stream_with(conn.clone(), None);
        st.tx.send(start_frame(layout.clone())).await.unwrap();
        if streams.len() < 2 {
            started(&st).await.unwrap();
        }
        streams.push(st);
    }
    let rest = &streams[1..];
    // The third waits for a stream of its connection to end (HTTP/2 flow, not an error).
    tokio::time::sleep(Duration::from_millis(800)).await;
    assert!(
        rest[1].received.lock().unwrap().run_id.is_empty(),
        "a third stream ran on a connection that allows two"
    );
    let mut streams = streams.into_iter();
    let got = streams.next().unwrap().finish().await;
    assert!(got.error.is_none(), "{:?}", got.error);
    let third = streams.nth(1).unwrap();
    tokio::time::timeout(Duration::from_secs(5), started(&third))
        .await
        .expect("the third stream never started")
        .unwrap();
    s.stop();
}
