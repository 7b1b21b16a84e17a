//! The black-box tests' harness: the real `flexstate serve` binary on random ports with a
//! temporary database, and the frames and requests a cell and an engineer send it.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use flexstate::demo::{DEMO_BANK_JSON, DEMO_ROBOT_TOML, SimulatedCell};
use flexstate::grpc::proto;
use flexstate::grpc::proto::client_frame::Frame as In;
use flexstate::grpc::proto::estimation_service_client::EstimationServiceClient;
use flexstate::grpc::proto::server_frame::Frame as Out;
use serde_json::Value;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic_types::StatusExt;

pub struct Server {
    pub child: Child,
    pub grpc: String,
    pub http: String,
    /// The line `serve` printed on start.
    pub line: String,
}

impl Server {
    /// `serve` on `db` (a SQLite path or a PostgreSQL URL) with `extra` flags.
    pub fn start(db: impl AsRef<std::ffi::OsStr>, extra: &[&str]) -> Self {
        Self::start_with(db, ("127.0.0.1:0", "127.0.0.1:0"), extra, None)
    }

    /// `serve` on `db` listening on `(grpc, http)` (a wildcard address is reached through
    /// loopback), with `extra` flags, its log (stderr) written to `log` if given.
    pub fn start_with(
        db: impl AsRef<std::ffi::OsStr>,
        (grpc, http): (&str, &str),
        extra: &[&str],
        log: Option<&Path>,
    ) -> Self {
        // The HTTP client (reqwest on rustls without a built-in provider) needs one.
        flexstate::tls::install_default_provider();
        let scheme = if extra.contains(&"--tls-cert") {
            "https"
        } else {
            "http"
        };
        let stderr = match log {
            Some(p) => Stdio::from(std::fs::File::create(p).unwrap()),
            None => Stdio::inherit(),
        };
        let mut child = Command::new(env!("CARGO_BIN_EXE_flexstate"))
            .args(["serve", "--grpc-addr", grpc, "--http-addr", http])
            .arg("--database")
            .arg(db)
            .args(extra)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(stderr)
            .spawn()
            .expect("start flexstate serve");
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let field = |k: &str| {
            line.split_whitespace()
                .find_map(|w| w.strip_prefix(k))
                .unwrap_or_else(|| panic!("no {k} in {line:?}"))
                .replace("0.0.0.0:", "127.0.0.1:")
        };
        Server {
            grpc: format!("{scheme}://{}", field("grpc=")),
            http: format!("{scheme}://{}", field("http=")),
            child,
            line,
        }
    }

    /// Sends `signal` (`KILL`, `STOP`, `CONT`, …) to the server process.
    pub fn signal(&self, signal: &str) {
        let pid = self.child.id().to_string();
        let ok = Command::new("kill")
            .args([format!("-{signal}"), pid])
            .status()
            .unwrap()
            .success();
        assert!(ok, "kill -{signal}");
    }

    /// SIGTERM and wait for a clean exit.
    pub fn stop(mut self) {
        let pid = self.child.id().to_string();
        Command::new("kill").args(["-TERM", &pid]).status().unwrap();
        let status = self.child.wait().unwrap();
        assert!(status.success(), "serve exited with {status}");
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.http)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `method path` on `client` with `token` as the bearer and `body` as JSON, if given.
pub async fn request(
    client: &reqwest::Client,
    s: &Server,
    method: reqwest::Method,
    path: &str,
    token: Option<&str>,
    body: Option<&str>,
) -> reqwest::Response {
    let mut r = client.request(method, s.url(path));
    if let Some(t) = token {
        r = r.bearer_auth(t);
    }
    if let Some(b) = body {
        r = r
            .header("content-type", "application/json")
            .body(b.to_owned());
    }
    r.send().await.unwrap()
}

/// `POST /api/v1/tokens` with `admin`'s token: the answer (201 asserted), its `secret` the
/// new token's.
pub async fn token_over_rest(s: &Server, admin: &str, name: &str, role: &str) -> Value {
    let body = format!(r#"{{"name": "{name}", "role": "{role}"}}"#);
    let r = request(
        &reqwest::Client::new(),
        s,
        reqwest::Method::POST,
        "/api/v1/tokens",
        Some(admin),
        Some(&body),
    )
    .await;
    let status = r.status().as_u16();
    let p: Value = r.json().await.unwrap_or(Value::Null);
    assert_eq!(status, 201, "{p}");
    p
}

/// `flexstate token create` against `db`: the secret it prints.
pub fn create_token(db: &Path, name: &str, role: &str) -> String {
    let o = flexstate(&[
        "token",
        "create",
        "--database",
        db.to_str().unwrap(),
        "--name",
        name,
        "--role",
        role,
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let secret = String::from_utf8(o.stdout).unwrap().trim().to_owned();
    assert!(secret.starts_with("fst_") && secret.len() == 68, "{secret}");
    secret
}

/// `flexstate serve` on free ports with database `db`.
pub fn serve_command(db: impl AsRef<std::ffi::OsStr>) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_flexstate"));
    c.args([
        "serve",
        "--grpc-addr",
        "127.0.0.1:0",
        "--http-addr",
        "127.0.0.1:0",
    ])
    .arg("--database")
    .arg(db);
    c
}

/// Runs the `flexstate` binary with `args` from the crate's directory (so example paths
/// resolve), logging warnings only, and waits for it.
pub fn flexstate(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_flexstate"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .env("RUST_LOG", "warn")
        .output()
        .expect("the flexstate binary runs")
}

/// A TOML settings file for `serve --config`.
pub fn config_file(name: &str, text: &str) -> String {
    let p = std::env::temp_dir().join(format!("flexstate-{name}-{}.toml", std::process::id()));
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

pub fn temp_db(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("flexstate-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir.join("db.sqlite")
}

pub fn robot_json() -> String {
    let v: toml::Value = toml::from_str(DEMO_ROBOT_TOML).unwrap();
    serde_json::to_string(&v).unwrap()
}

pub async fn post_as(s: &Server, path: &str, content_type: &str, body: &str) -> reqwest::Response {
    reqwest::Client::new()
        .post(s.url(path))
        .header("content-type", content_type)
        .body(body.to_owned())
        .send()
        .await
        .unwrap()
}

pub async fn post(s: &Server, path: &str, body: &str) -> (u16, Value) {
    let r = post_as(s, path, "application/json", body).await;
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

pub async fn get(s: &Server, path: &str) -> (u16, Value) {
    let r = reqwest::get(s.url(path)).await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

pub async fn provision(s: &Server) {
    let (st, _) = post(s, "/api/v1/robots?id=flashman", &robot_json()).await;
    assert_eq!(st, 201);
    let (st, _) = post(s, "/api/v1/banks?id=payload", DEMO_BANK_JSON).await;
    assert_eq!(st, 201);
}

/// [`provision`] with `admin`'s token.
pub async fn provision_as(s: &Server, admin: &str) {
    let c = reqwest::Client::new();
    for (path, body) in [
        ("/api/v1/robots?id=flashman", robot_json()),
        (
            "/api/v1/banks?id=payload",
            flexstate::demo::DEMO_BANK_JSON.to_owned(),
        ),
    ] {
        let r = request(&c, s, reqwest::Method::POST, path, Some(admin), Some(&body)).await;
        assert_eq!(r.status(), 201);
    }
}

/// Waits until the stream has started (Some(run id)) or ended with an error (None).
pub async fn started(stream: &OpenStream) -> Result<String, tonic::Status> {
    loop {
        {
            let r = stream.received.lock().unwrap();
            if !r.run_id.is_empty() {
                return Ok(r.run_id.clone());
            }
            if let Some(e) = &r.error {
                return Err(e.clone());
            }
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
}

pub fn start_frame(layout: Vec<String>) -> proto::ClientFrame {
    proto::ClientFrame {
        frame: Some(In::Start(proto::Start {
            robot_id: "flashman".into(),
            robot_revision: 0,
            bank_id: "payload".into(),
            bank_revision: 0,
            sample_rate_hz: 1000.0,
            sensor_layout: layout,
            label: "test run".into(),
            reply_every: 1,
            shadow_banks: Vec::new(),
        })),
    }
}

pub fn samples_frame(first: u64, samples: Vec<proto::Sample>) -> proto::ClientFrame {
    proto::ClientFrame {
        frame: Some(In::Samples(proto::Samples {
            first_seq: first,
            samples,
        })),
    }
}

pub fn resume_frame(run_id: &str, last_acked_seq: u64) -> proto::ClientFrame {
    proto::ClientFrame {
        frame: Some(In::Resume(proto::Resume {
            run_id: run_id.into(),
            last_acked_seq,
        })),
    }
}

pub fn finish_frame() -> proto::ClientFrame {
    proto::ClientFrame {
        frame: Some(In::Finish(proto::Finish {})),
    }
}

/// Everything the server sent on one stream, and how it ended.
#[derive(Default, Debug)]
pub struct Received {
    pub run_id: String,
    pub state_names: Vec<String>,
    pub estimates: Vec<proto::Estimate>,
    pub acks: Vec<u64>,
    pub summary: Option<proto::RunSummary>,
    pub error: Option<tonic::Status>,
}

/// Sends `frames` in order on one stream and collects the answers until it ends.
pub async fn exchange(s: &Server, frames: Vec<proto::ClientFrame>) -> Received {
    let OpenStream { tx, received, done } = open_stream(s).await;
    let sender = tokio::spawn(async move {
        for f in frames {
            if tx.send(f).await.is_err() {
                break;
            }
        }
        // Keep the stream open until the server ends it.
        tx.closed().await;
    });
    let _ = done.await;
    sender.abort();
    std::mem::take(&mut *received.lock().unwrap())
}

/// `n` samples of the simulated Table 13 cell in batches of `batch`, with its events.
pub fn cell_frames(n: u64, batch: usize) -> (Vec<proto::ClientFrame>, Vec<String>) {
    cell_frames_of(SimulatedCell::new(1000.0, 7).unwrap(), n, batch)
}

/// `n` samples of `cell` in batches of `batch`, with its events.
pub fn cell_frames_of(
    mut cell: SimulatedCell,
    n: u64,
    batch: usize,
) -> (Vec<proto::ClientFrame>, Vec<String>) {
    let layout = cell.sensor_layout();
    let mut frames = Vec::new();
    let mut k = 0;
    while k < n {
        let first = k;
        let mut samples = Vec::new();
        let mut events = Vec::new();
        while samples.len() < batch && k < n {
            let s = cell.next_sample().unwrap();
            if let Some(e) = s.event {
                events.push(proto::ClientFrame {
                    frame: Some(In::Event(e)),
                });
            }
            samples.push(s.sample);
            k += 1;
        }
        frames.push(samples_frame(first, samples));
        frames.extend(events);
    }
    (frames, layout)
}

/// The samples of [`cell_frames`] alone, in seq order from 0, with the layout.
pub fn cell_samples(n: u64) -> (Vec<proto::Sample>, Vec<String>) {
    let (frames, layout) = cell_frames(n, 100);
    let samples = frames
        .into_iter()
        .filter_map(|f| match f.frame {
            Some(In::Samples(b)) => Some(b.samples),
            _ => None,
        })
        .flatten()
        .collect();
    (samples, layout)
}

/// The key an error names: its bad request's field, or its failed precondition's subject.
pub fn field_of(status: &tonic::Status) -> String {
    status
        .get_details_bad_request()
        .and_then(|b| b.field_violations.first().map(|v| v.field.clone()))
        .or_else(|| {
            status
                .get_details_precondition_failure()
                .and_then(|p| p.violations.first().map(|v| v.subject.clone()))
        })
        .unwrap_or_default()
}

/// A stream the test feeds frame by frame: send on `tx`; `done` gives everything the
/// server sent, once it ended the stream (or the test dropped `tx` and the server ended).
pub struct OpenStream {
    pub tx: mpsc::Sender<proto::ClientFrame>,
    pub received: std::sync::Arc<std::sync::Mutex<Received>>,
    pub done: tokio::task::JoinHandle<()>,
}

/// Opens a Run stream fed through a channel; the answers collect in `received`.
pub async fn open_stream(s: &Server) -> OpenStream {
    let client = EstimationServiceClient::connect(s.grpc.clone())
        .await
        .unwrap();
    open_stream_with(client, None)
}

/// [`open_stream`] on a given client (a TLS channel, a shared connection), with `token`.
pub fn open_stream_with(
    mut client: EstimationServiceClient<tonic::transport::Channel>,
    token: Option<&str>,
) -> OpenStream {
    let (tx, rx) = mpsc::channel(64);
    let mut request = tonic::Request::new(ReceiverStream::new(rx));
    if let Some(t) = token {
        request
            .metadata_mut()
            .insert("authorization", format!("Bearer {t}").parse().unwrap());
    }
    let received = std::sync::Arc::new(std::sync::Mutex::new(Received::default()));
    let out = received.clone();
    let done = tokio::spawn(async move {
        match client.run(request).await {
            Err(e) => out.lock().unwrap().error = Some(e),
            Ok(resp) => {
                let mut stream = resp.into_inner();
                loop {
                    let m = stream.message().await;
                    let mut out = out.lock().unwrap();
                    match m {
                        Ok(Some(f)) => match f.frame {
                            Some(Out::Started(st)) => {
                                out.run_id = st.run_id;
                                out.state_names = st.state_names;
                            }
                            Some(Out::Estimates(e)) => out.estimates.extend(e.estimates),
                            Some(Out::Ack(a)) => out.acks.push(a.durable_up_to_seq),
                            Some(Out::Finished(f)) => out.summary = f.summary,
                            None => {}
                        },
                        Ok(None) => break,
                        Err(e) => {
                            out.error = Some(e);
                            break;
                        }
                    }
                }
            }
        }
    });
    OpenStream { tx, received, done }
}

impl OpenStream {
    /// The highest seq acknowledged so far.
    pub fn last_ack(&self) -> Option<u64> {
        self.received.lock().unwrap().acks.iter().copied().max()
    }

    /// Whether the server ended the stream.
    pub fn ended(&self) -> bool {
        self.done.is_finished()
    }

    /// Sends Finish, waits for the server to end the stream, and returns all it sent.
    pub async fn finish(self) -> Received {
        let _ = self.tx.send(finish_frame()).await;
        let _ = self.done.await;
        std::mem::take(&mut *self.received.lock().unwrap())
    }
}

/// Waits for `f` to hold, polling every 5 ms (a takeover is timed with it), at most
/// `limit`; whether it held.
pub async fn eventually<F, Fut>(limit: std::time::Duration, mut f: F) -> bool
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    let until = tokio::time::Instant::now() + limit;
    while tokio::time::Instant::now() < until {
        if f().await {
            return true;
        }
        tokio::time::sleep(std::time::Duration::from_millis(5)).await;
    }
    false
}

/// Streams `frames` after `start` until seq `until` is acknowledged, then vanishes (no
/// Finish) and waits for the server to mark the run interrupted; returns the run id.
pub async fn stream_then_vanish(
    s: &Server,
    start: proto::ClientFrame,
    frames: &[proto::ClientFrame],
    until: u64,
) -> String {
    let mut client = EstimationServiceClient::connect(s.grpc.clone())
        .await
        .unwrap();
    let (tx, rx) = mpsc::channel(frames.len() + 1);
    tx.send(start).await.unwrap();
    for f in frames {
        tx.send(f.clone()).await.unwrap();
    }
    let mut stream = client
        .run(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let mut run_id = String::new();
    let mut acked = 0;
    while acked < until {
        match stream.message().await.unwrap().unwrap().frame {
            Some(Out::Started(st)) => run_id = st.run_id,
            Some(Out::Ack(a)) => acked = a.durable_up_to_seq,
            _ => {}
        }
    }
    drop(tx);
    drop(stream);
    drop(client);
    let mut status = String::new();
    for _ in 0..100 {
        let (_, r) = get(s, &format!("/api/v1/runs/{run_id}")).await;
        status = r["status"].as_str().unwrap_or("").to_owned();
        if status == "interrupted" {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    assert_eq!(status, "interrupted");
    run_id
}

/// Every number in `a` against the same place in `b`, relative to the largest |b| of
/// the array it sits in (recursing through objects and arrays).
pub fn assert_close(a: &Value, b: &Value, tol: f64, path: &str) {
    match (a, b) {
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{path}");
            let scale = y
                .iter()
                .filter_map(Value::as_f64)
                .fold(0.0f64, |m, v| m.max(v.abs()));
            for (i, (p, q)) in x.iter().zip(y).enumerate() {
                match (p.as_f64(), q.as_f64()) {
                    (Some(p), Some(q)) => assert!(
                        (p - q).abs() <= tol * scale.max(q.abs()).max(1e-300),
                        "{path}[{i}]: {p} vs {q}"
                    ),
                    _ => assert_close(p, q, tol, &format!("{path}[{i}]")),
                }
            }
        }
        (Value::Object(x), Value::Object(_)) => {
            for (k, v) in x {
                assert_close(v, &b[k], tol, &format!("{path}.{k}"));
            }
        }
        (Value::Number(p), Value::Number(q)) => {
            let (p, q) = (p.as_f64().unwrap(), q.as_f64().unwrap());
            assert!(
                (p - q).abs() <= tol * q.abs().max(1e-300),
                "{path}: {p} vs {q}"
            );
        }
        _ => {}
    }
}

/// Waits for replay `id` of `run` to end; its last state.
pub async fn await_replay(s: &Server, run: &str, id: &str) -> Value {
    let url = format!("/api/v1/runs/{run}/replays/{id}");
    for _ in 0..2_400 {
        let (st, v) = get(s, &url).await;
        assert_eq!(st, 200, "{v}");
        if !matches!(v["status"].as_str(), Some("queued" | "running")) {
            return v;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    panic!("replay {id} did not end within 120 s");
}

/// Replays `run` under `body`; the replay's id once it finished.
pub async fn replay(s: &Server, run: &str, body: Value) -> String {
    let (st, v) = post(s, &format!("/api/v1/runs/{run}/replays"), &body.to_string()).await;
    assert_eq!(st, 202, "{v}");
    let id = v["id"].as_str().unwrap().to_owned();
    let end = await_replay(s, run, &id).await;
    assert_eq!(end["status"], "finished", "{end}");
    id
}

/// A tmpfs of `size_mb` mounted for the test (root only), unmounted when dropped.
pub struct SmallDisk {
    pub dir: std::path::PathBuf,
}

impl SmallDisk {
    pub fn mount(name: &str, size_mb: u32) -> Option<Self> {
        if !is_root() {
            eprintln!("skipped: mounting a small filesystem needs root (CI runs as root)");
            return None;
        }
        let dir =
            std::env::temp_dir().join(format!("flexstate-disk-{name}-{}", std::process::id()));
        let _ = std::process::Command::new("umount").arg(&dir).status();
        std::fs::create_dir_all(&dir).unwrap();
        let ok = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size_mb}m"), "tmpfs"])
            .arg(&dir)
            .status()
            .unwrap()
            .success();
        assert!(ok, "mount -t tmpfs failed (as root)");
        Some(Self { dir })
    }

    /// Writes zeros into `filler` until the filesystem is full.
    pub fn fill(&self) {
        use std::io::Write;
        let mut f = std::fs::File::create(self.dir.join("filler")).unwrap();
        let block = vec![0u8; 64 << 10];
        while f.write_all(&block).is_ok() {}
        let _ = f.sync_all();
    }

    pub fn free(&self) {
        std::fs::remove_file(self.dir.join("filler")).unwrap();
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg("-l")
            .arg(&self.dir)
            .status();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

pub fn is_root() -> bool {
    std::fs::read_to_string("/proc/self/status")
        .map(|s| {
            s.lines()
                .any(|l| l.starts_with("Uid:") && l.split_whitespace().nth(1) == Some("0"))
        })
        .unwrap_or(false)
}
