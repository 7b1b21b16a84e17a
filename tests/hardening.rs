//! Issue 34: the faults found when the secured service was attacked as a demanding user
//! would, each a black-box test (the real `serve` and `token` commands, reqwest, tonic and
//! raw sockets on loopback) that failed on 62d6d93 for the reason the issue gives:
//! - the last token's revocation opened a reachable server (item 1);
//! - idle HTTP/2 connections kept their slots for ever, one address could take every slot,
//!   and the health checks were refused when the slots were full (item 3);
//! - a token not used in the last minute could not read a failing store (item 4);
//! - a CSV export that failed mid-stream ended silently (item 5);
//! - any operator could take over any run (item 6);
//! - the CLI's audit actor came from `$USER` (item 7);
//! - shadow banks did not count against the run limits (item 8);
//! - and `model?at=nan` on a modal robot was a 409.
//!
//! Item 2 (certificate names) is in tests/tls.rs, the PostgreSQL restart and freeze in
//! tests/multinode.rs.

mod common;

use std::io::{Read, Write};
use std::net::SocketAddr;
use std::time::{Duration, Instant};

use common::*;
use flexstate::grpc::proto;
use flexstate::grpc::proto::client_frame::Frame as In;
use flexstate::grpc::proto::estimation_service_client::EstimationServiceClient;
use reqwest::Method;
use serde_json::Value;
use tonic::Code;

/// `method path` with `token`: the status and the JSON body.
async fn call(
    s: &Server,
    method: Method,
    path: &str,
    token: Option<&str>,
    body: Option<&str>,
) -> (u16, Value) {
    let r = request(&reqwest::Client::new(), s, method, path, token, body).await;
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

/// How a Run stream opened with `token` is first answered.
async fn run_code(s: &Server, token: Option<&str>) -> Code {
    let client = EstimationServiceClient::connect(s.grpc.clone())
        .await
        .unwrap();
    let st = open_stream_with(client, token);
    // A stream refused at once has no one to send to.
    let _ = st
        .tx
        .send(start_frame(vec!["cart".into(), "mid".into(), "tip".into()]))
        .await;
    match started(&st).await {
        Ok(_) => Code::Ok,
        Err(e) => e.code(),
    }
}

fn db_arg(db: &std::path::Path) -> &str {
    db.to_str().unwrap()
}

/// Item 1: on a listener another machine can reach, revoking the last token leaves the
/// server locked: between the revocation and the next token (a rotation) nothing but the
/// health checks and the login page answers, over REST or gRPC, and no token can be made
/// anonymously; the next is made on the host.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn revoking_the_last_token_never_opens_a_reachable_server() {
    let db = temp_db("hard-rotate");
    let first = create_token(&db, "first", "admin");
    let s = Server::start_with(&db, ("127.0.0.1:0", "0.0.0.0:0"), &[], None);
    let robots = "/api/v1/robots";
    assert_eq!(
        call(&s, Method::GET, robots, Some(&first), None).await.0,
        200
    );

    let o = flexstate(&[
        "token",
        "revoke",
        "--database",
        db_arg(&db),
        "--name",
        "first",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Probed across several of the server's token refreshes (every second).
    let until = Instant::now() + Duration::from_millis(3500);
    let mut probes = 0;
    while Instant::now() < until {
        for token in [None, Some(first.as_str())] {
            let (st, p) = call(&s, Method::GET, robots, token, None).await;
            assert_eq!(st, 401, "probe {probes}: {p}");
        }
        let (st, p) = call(
            &s,
            Method::POST,
            "/api/v1/tokens",
            None,
            Some(r#"{"name": "mine", "role": "admin"}"#),
        )
        .await;
        assert_eq!(st, 401, "an anonymous client made a token: {p}");
        assert_eq!(run_code(&s, None).await, Code::Unauthenticated);
        for open in ["/healthz", "/readyz", "/login"] {
            let r = request(&reqwest::Client::new(), &s, Method::GET, open, None, None).await;
            assert_eq!(r.status().as_u16(), 200, "{open}");
        }
        probes += 1;
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    assert!(probes >= 5, "{probes} probes");

    // The next token is made on the host, and is the only one.
    let second = create_token(&db, "second", "admin");
    assert!(
        eventually(Duration::from_secs(3), || async {
            call(&s, Method::GET, robots, Some(&second), None).await.0 == 200
        })
        .await
    );
    let (st, tokens) = call(&s, Method::GET, "/api/v1/tokens", Some(&second), None).await;
    assert_eq!(st, 200, "{tokens}");
    let names: Vec<&str> = tokens["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["second"]);
    s.stop();
}

/// A connection from `ip` (a loopback address) to `to`.
async fn connect_from(ip: &str, to: &str) -> std::net::TcpStream {
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket
        .bind(SocketAddr::new(ip.parse().unwrap(), 0))
        .unwrap();
    let to: SocketAddr = to.trim_start_matches("http://").parse().unwrap();
    let stream = socket.connect(to).await.unwrap().into_std().unwrap();
    stream.set_nonblocking(false).unwrap();
    stream
}

/// Whether the server closes `c` within `within` (EOF, or a reset), reading and
/// discarding whatever it sends meanwhile and calling `tick` every 100 ms.
fn closed_within(
    c: &mut std::net::TcpStream,
    within: Duration,
    mut tick: impl FnMut(&mut std::net::TcpStream),
) -> Option<Duration> {
    let t = Instant::now();
    c.set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let mut buf = [0u8; 4096];
    while t.elapsed() < within {
        match c.read(&mut buf) {
            Ok(0) => return Some(t.elapsed()),
            Ok(_) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => return Some(t.elapsed()),
        }
        tick(c);
    }
    None
}

/// The HTTP/2 client preface and an empty SETTINGS frame.
const H2_PREFACE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\x00\x00\x00\x04\x00\x00\x00\x00\x00";
/// A PING frame (stream 0, 8 bytes of payload).
const H2_PING: &[u8] = b"\x00\x00\x08\x06\x00\x00\x00\x00\x00pingpong";

/// Item 3: a connection with no request or stream open is closed after the idle timeout
/// however it keeps itself alive (an HTTP/2 client that speaks its preface and PINGs, on
/// either listener), while a run stream that is silent for longer stays open.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_connection_is_closed_however_it_keeps_itself_alive() {
    let db = temp_db("hard-idle");
    let config = config_file("hard-idle", "idle_connection_timeout_s = 1.5\n");
    let s = Server::start(&db, &["--config", &config]);
    provision(&s).await;
    let mut waits = Vec::new();
    for addr in [s.grpc.clone(), s.http.clone()] {
        let mut c = connect_from("127.0.0.1", &addr).await;
        c.write_all(H2_PREFACE).unwrap();
        waits.push(tokio::task::spawn_blocking(move || {
            closed_within(&mut c, Duration::from_secs(8), |c| {
                let _ = c.write_all(H2_PING);
            })
        }));
    }
    // Meanwhile a run stream waits longer than the idle timeout between its frames.
    let st = open_stream(&s).await;
    let (frames, layout) = cell_frames(100, 100);
    st.tx.send(start_frame(layout)).await.unwrap();
    started(&st).await.unwrap();
    tokio::time::sleep(Duration::from_secs(3)).await;
    for f in frames {
        st.tx.send(f).await.unwrap();
    }
    let got = st.finish().await;
    assert!(got.error.is_none(), "{:?}", got.error);
    assert_eq!(got.acks.iter().max(), Some(&99));
    for (w, listener) in waits.into_iter().zip(["gRPC", "HTTP"]) {
        let closed = w.await.unwrap();
        let after = closed.unwrap_or_else(|| {
            panic!("an idle {listener} connection answering PINGs was never closed")
        });
        assert!(
            after >= Duration::from_millis(1200) && after < Duration::from_secs(5),
            "{listener}: closed after {after:?}"
        );
    }
    s.stop();
}

/// Item 3: one client address holds at most `max_connections_per_address` connections on
/// each listener (one more is closed at once) while others still connect; and with every
/// HTTP slot taken, `/healthz` and `/readyz` still answer (the reserved health slots),
/// nothing else does there.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_address_cannot_take_every_slot_and_health_answers_when_they_are_full() {
    let db = temp_db("hard-slots");
    let config = config_file(
        "hard-slots",
        "max_connections_per_address = 20\nmax_http_connections = 40\nmax_grpc_connections = 40\nheader_read_timeout_s = 30\n",
    );
    let s = Server::start(&db, &["--config", &config]);
    provision(&s).await;
    for addr in [s.http.clone(), s.grpc.clone()] {
        let mut held = Vec::new();
        for _ in 0..20 {
            held.push(connect_from("127.0.0.2", &addr).await);
        }
        let mut extra = connect_from("127.0.0.2", &addr).await;
        assert!(
            closed_within(&mut extra, Duration::from_secs(2), |_| {}).is_some(),
            "a 21st connection from one address was kept ({addr})"
        );
        // The first 20 are still open.
        let mut first = held.remove(0);
        assert!(closed_within(&mut first, Duration::from_millis(300), |_| {}).is_none());
    }
    // Another address is served, on both listeners.
    let other = reqwest::Client::builder()
        .local_address("127.0.0.3".parse::<std::net::IpAddr>().unwrap())
        .build()
        .unwrap();
    let r = other.get(s.url("/healthz")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    drop(other);
    assert_eq!(run_code(&s, None).await, Code::Ok);

    // Every HTTP slot taken, from two addresses.
    let mut full = Vec::new();
    for ip in ["127.0.0.4", "127.0.0.5"] {
        for _ in 0..20 {
            full.push(connect_from(ip, &s.http).await);
        }
    }
    let mut probe = connect_from("127.0.0.6", &s.http).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    let monitor = reqwest::Client::builder()
        .local_address("127.0.0.7".parse::<std::net::IpAddr>().unwrap())
        .build()
        .unwrap();
    for (path, want) in [("/healthz", 200), ("/readyz", 200), ("/api/v1/robots", 503)] {
        let r = monitor
            .get(s.url(path))
            .send()
            .await
            .unwrap_or_else(|e| panic!("{path} refused with every slot taken: {e}"));
        assert_eq!(r.status().as_u16(), want, "{path}");
    }
    let _ = probe.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n");
    drop(full);
    assert!(
        eventually(Duration::from_secs(3), || async {
            get(&s, "/api/v1/robots").await.0 == 200
        })
        .await,
        "the slots were not given back"
    );
    s.stop();
}

/// Item 4: a token not used in the last minute still reads a store that cannot take
/// writes (the last-use bookkeeping is best-effort).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_token_reads_a_full_store_though_its_last_use_cannot_be_written() {
    let Some(disk) = SmallDisk::mount("hard-full", 8) else {
        return;
    };
    let db = disk.dir.join("db.sqlite");
    let admin = create_token(&db, "admin", "admin");
    // Never used: its first use would write its last-use time.
    let reader = create_token(&db, "viewer", "reader");
    let s = Server::start(&db, &[]);
    provision_as(&s, &admin).await;
    disk.fill();
    for path in ["/api/v1/robots", "/api/v1/robots/flashman", "/api/v1/runs"] {
        let (st, p) = call(&s, Method::GET, path, Some(&reader), None).await;
        assert_eq!(st, 200, "{path}: {p}");
    }
    disk.free();
    s.stop();
}

/// Item 5: a CSV export whose store read fails mid-stream ends with a trailing `# error`
/// line carrying an error id and an aborted body (the client can tell it is incomplete),
/// and the server's log names the id, the run and the chunk.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_csv_export_that_fails_mid_stream_says_so_and_is_logged() {
    let db = temp_db("hard-csv");
    let log = db.with_file_name("server.log");
    let s = Server::start_with(&db, ("127.0.0.1:0", "127.0.0.1:0"), &[], Some(&log));
    provision(&s).await;
    let (frames, layout) = cell_frames(12_000, 100);
    let mut all = vec![start_frame(layout)];
    all.extend(frames);
    all.push(finish_frame());
    let got = exchange(&s, all).await;
    assert!(got.error.is_none(), "{:?}", got.error);
    let run = got.run_id;
    // The chunk holding seq 7000 no longer decodes.
    let py = format!(
        "import sqlite3; c = sqlite3.connect({db:?}); \
         c.execute(\"UPDATE sample_chunks SET data = x'00' WHERE run_id = ? AND first_seq = (SELECT max(first_seq) FROM sample_chunks WHERE run_id = ? AND first_seq <= 7000)\", ({run:?}, {run:?})); \
         c.commit(); print(c.total_changes)",
        db = db.to_str().unwrap()
    );
    let o = std::process::Command::new("python3")
        .args(["-c", &py])
        .output()
        .unwrap();
    assert_eq!(String::from_utf8_lossy(&o.stdout).trim(), "1", "{o:?}");

    let mut r = reqwest::get(s.url(&format!("/api/v1/runs/{run}/export.csv")))
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let mut body = Vec::new();
    let mut aborted = false;
    loop {
        match r.chunk().await {
            Ok(Some(b)) => body.extend_from_slice(&b),
            Ok(None) => break,
            Err(_) => {
                aborted = true;
                break;
            }
        }
    }
    assert!(aborted, "the body ended as if whole");
    let text = String::from_utf8(body).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let trailer = lines.last().unwrap();
    assert!(
        trailer.starts_with("# error: export incomplete"),
        "{trailer}"
    );
    let id = trailer
        .split("error id ")
        .nth(1)
        .and_then(|t| t.get(..32))
        .unwrap_or_else(|| panic!("no error id: {trailer}"));
    // The header, the first page whole (seqs 0..5000), then the trailer.
    assert_eq!(lines.len(), 1 + 5000 + 1, "{:?}", &lines[..3]);
    assert!(lines[5000].starts_with("4999,"), "{}", lines[5000]);
    s.stop();
    let logged = std::fs::read_to_string(&log).unwrap();
    let line = logged
        .lines()
        .find(|l| l.contains(id))
        .unwrap_or_else(|| panic!("error id {id} not in the log:\n{logged}"));
    assert!(line.contains(&run) && line.contains("first_seq"), "{line}");
}

/// `Start` naming `n` shadow banks `s1`, `s2`, ….
fn start_with_shadows(layout: Vec<String>, n: usize) -> proto::ClientFrame {
    let mut f = start_frame(layout);
    if let Some(In::Start(x)) = &mut f.frame {
        x.shadow_banks = (1..=n)
            .map(|i| proto::ShadowBank {
                bank_id: format!("s{i}"),
                bank_revision: 0,
            })
            .collect();
    }
    f
}

/// Items 6 and 8: a run belongs to the identity that started it (only it or an admin may
/// resume it; the owner is in the run, its listing and the audit trail), and each shadow
/// bank counts against the run limits as one more run.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn runs_belong_to_who_started_them_and_shadow_banks_count_against_the_limits() {
    let db = temp_db("hard-owner");
    let admin = create_token(&db, "admin", "admin");
    let config = config_file("hard-owner", "max_runs_per_token = 4\n");
    let s = Server::start(&db, &["--config", &config]);
    provision_as(&s, &admin).await;
    for i in 1..=4 {
        let (st, p) = call(
            &s,
            Method::POST,
            &format!("/api/v1/banks?id=s{i}"),
            Some(&admin),
            Some(flexstate::demo::DEMO_BANK_JSON),
        )
        .await;
        assert_eq!(st, 201, "{p}");
    }
    let mut tokens = Vec::new();
    for name in ["cell-a", "cell-b"] {
        let p = token_over_rest(&s, &admin, name, "operator").await;
        tokens.push(p["secret"].as_str().unwrap().to_owned());
    }
    let (a, b) = (tokens[0].as_str(), tokens[1].as_str());
    let connect = || async {
        EstimationServiceClient::connect(s.grpc.clone())
            .await
            .unwrap()
    };

    // Item 8: four shadows and the run are five units, over cell-a's four.
    let (frames, layout) = cell_frames(400, 100);
    let st = open_stream_with(connect().await, Some(a));
    st.tx
        .send(start_with_shadows(layout.clone(), 4))
        .await
        .unwrap();
    let e = started(&st).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(
        e.message().contains("runs_per_token") && e.message().contains("shadow"),
        "{e:?}"
    );
    // Three shadows fit; then nothing more does.
    let held = open_stream_with(connect().await, Some(a));
    held.tx
        .send(start_with_shadows(layout.clone(), 3))
        .await
        .unwrap();
    started(&held).await.unwrap();
    let more = open_stream_with(connect().await, Some(a));
    more.tx.send(start_frame(layout.clone())).await.unwrap();
    assert_eq!(
        started(&more).await.unwrap_err().code(),
        Code::ResourceExhausted
    );
    let got = held.finish().await;
    assert!(got.error.is_none(), "{:?}", got.error);

    // Item 6: cell-a's run, left unfinished.
    let st = open_stream_with(connect().await, Some(a));
    st.tx.send(start_frame(layout.clone())).await.unwrap();
    let run = started(&st).await.unwrap();
    for f in &frames[..2] {
        st.tx.send(f.clone()).await.unwrap();
    }
    assert!(
        eventually(Duration::from_secs(5), || async {
            st.last_ack() == Some(199)
        })
        .await
    );
    drop(st.tx);
    let _ = st.done.await;
    let run_path = format!("/api/v1/runs/{run}");
    assert!(
        eventually(Duration::from_secs(5), || async {
            call(&s, Method::GET, &run_path, Some(&admin), None).await.1["status"] == "interrupted"
        })
        .await
    );
    // cell-b may not resume it; nothing changes.
    let other = open_stream_with(connect().await, Some(b));
    other.tx.send(resume_frame(&run, 199)).await.unwrap();
    let e = started(&other).await.unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied, "{e:?}");
    assert!(
        e.message().contains(&run) && e.message().contains("cell-a"),
        "{e:?}"
    );
    let (_, r) = call(&s, Method::GET, &run_path, Some(&admin), None).await;
    assert_eq!(
        (r["samples"].as_u64(), r["status"].as_str()),
        (Some(200), Some("interrupted")),
        "{r}"
    );
    assert_eq!(r["owner"], "cell-a", "{r}");
    // Its owner may, and so may an admin: the admin finishes it.
    let mut resumed = vec![resume_frame(&run, 199)];
    resumed.extend(frames[2..].iter().cloned());
    resumed.push(finish_frame());
    let st = open_stream_with(connect().await, Some(&admin));
    for f in resumed {
        st.tx.send(f).await.unwrap();
    }
    let got = st.finish().await;
    assert!(got.error.is_none(), "{:?}", got.error);
    let (_, r) = call(&s, Method::GET, &run_path, Some(&admin), None).await;
    assert_eq!(
        (r["samples"].as_u64(), r["status"].as_str()),
        (Some(400), Some("finished")),
        "{r}"
    );
    assert_eq!(r["owner"], "cell-a", "the owner stays who started it: {r}");
    let (_, list) = call(
        &s,
        Method::GET,
        "/api/v1/runs?limit=100",
        Some(&admin),
        None,
    )
    .await;
    let listed = list["items"]
        .as_array()
        .unwrap()
        .iter()
        .find(|x| x["id"] == run.as_str())
        .unwrap();
    assert_eq!(listed["owner"], "cell-a");
    // The audit trail: cell-a started it, the admin resumed it.
    let (_, audit) = call(
        &s,
        Method::GET,
        "/api/v1/audit?limit=100",
        Some(&admin),
        None,
    )
    .await;
    let entries: Vec<(String, String)> = audit["items"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["kind"] == "run" && e["target"] == run.as_str())
        .map(|e| {
            (
                e["actor"].as_str().unwrap().to_owned(),
                e["action"].as_str().unwrap().to_owned(),
            )
        })
        .collect();
    assert_eq!(
        entries,
        [
            ("admin".to_owned(), "resume".to_owned()),
            ("cell-a".to_owned(), "start".to_owned())
        ]
    );
    s.stop();
}

/// Item 7: the CLI's audit actor is the effective OS user, whatever `$USER` says.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_cli_audit_actor_is_the_os_user_not_the_environment() {
    let db = temp_db("hard-actor");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_flexstate"))
        .args([
            "token",
            "create",
            "--database",
            db_arg(&db),
            "--name",
            "admin",
            "--role",
            "admin",
        ])
        .env("USER", "forged-user")
        .env("LOGNAME", "forged-user")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let admin = String::from_utf8(o.stdout).unwrap().trim().to_owned();
    let me = std::process::Command::new("id")
        .arg("-un")
        .output()
        .unwrap();
    let me = String::from_utf8(me.stdout).unwrap().trim().to_owned();
    let s = Server::start(&db, &[]);
    let (st, audit) = call(&s, Method::GET, "/api/v1/audit", Some(&admin), None).await;
    assert_eq!(st, 200, "{audit}");
    assert_eq!(audit["items"][0]["actor"], format!("cli:{me}"), "{audit}");
    s.stop();
}

/// `GET …/model?at=` on a modal robot: a value that is not one of its parameter's is a 422
/// naming `at`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_modal_robots_model_at_a_value_it_does_not_have_is_422_naming_at() {
    let db = temp_db("hard-at");
    let s = Server::start(&db, &[]);
    let toml = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("examples/modal/flashman-table10-modal.toml"),
    )
    .unwrap();
    let r = post_as(&s, "/api/v1/robots?id=modal", "application/toml", &toml).await;
    assert_eq!(r.status().as_u16(), 201);
    for at in ["nan", "inf", "7"] {
        let (st, p) = get(&s, &format!("/api/v1/robots/modal/model?at={at}")).await;
        assert_eq!(st, 422, "at={at}: {p}");
        assert_eq!(p["field"], "at", "{p}");
    }
    assert_eq!(get(&s, "/api/v1/robots/modal/model?at=0.25").await.0, 200);
    s.stop();
}
