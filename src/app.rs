//! `App`: opens the store, starts the writer, binds both listeners (gRPC and HTTP) and
//! owns the one shutdown. Shutdown: health goes NOT_SERVING, every run stream commits,
//! sends its final Ack and ends with UNAVAILABLE, then both listeners stop; a hard deadline
//! bounds it.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::Deserialize;
use tokio::net::TcpListener;
use tokio::sync::watch;

use crate::grpc::proto;
use crate::grpc::run::EstimationService;
use crate::metrics::Metrics;
use crate::service::{AppState, Limits};
use crate::store::{Durability, Store, writer};

/// Everything `serve` can be told (flags, `FLEXSTATE_*` variables or a TOML file).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServeSettings {
    /// SQLite database file.
    pub database: PathBuf,
    /// gRPC listen address.
    pub grpc_addr: SocketAddr,
    /// HTTP listen address.
    pub http_addr: SocketAddr,
    /// What an Ack survives.
    #[serde(skip)]
    pub durability: Durability,
    /// Open runs at once.
    pub max_runs: usize,
    /// Candidates per bank.
    pub max_models: usize,
    /// Idle timeout of a run stream, s.
    pub idle_timeout_s: f64,
    /// Longest run, s.
    pub max_run_duration_s: f64,
    /// Hard deadline of a graceful shutdown, s.
    pub shutdown_deadline_s: f64,
    /// Bank worker threads (default: one per core).
    pub bank_workers: Option<usize>,
}

impl Default for ServeSettings {
    fn default() -> Self {
        let l = Limits::default();
        Self {
            database: PathBuf::from("data/flexstate.db"),
            grpc_addr: SocketAddr::from(([127, 0, 0, 1], 50051)),
            http_addr: SocketAddr::from(([127, 0, 0, 1], 8080)),
            durability: Durability::Full,
            max_runs: l.max_runs,
            max_models: l.max_models,
            idle_timeout_s: l.idle_timeout.as_secs_f64(),
            max_run_duration_s: l.max_run_duration.as_secs_f64(),
            shutdown_deadline_s: 10.0,
            bank_workers: None,
        }
    }
}

fn seconds(name: &str, v: f64) -> anyhow::Result<Duration> {
    if !(v.is_finite() && v > 0.0 && v < 1e9) {
        anyhow::bail!("{name}: {v} s is not a positive duration");
    }
    Ok(Duration::from_secs_f64(v))
}

/// A running server.
pub struct App {
    /// Bound gRPC address.
    pub grpc_addr: SocketAddr,
    /// Bound HTTP address.
    pub http_addr: SocketAddr,
    /// Runs a previous crash left open, marked interrupted at start-up.
    pub recovered_runs: u64,
    shutdown_tx: watch::Sender<bool>,
    servers: tokio::task::JoinHandle<()>,
    writer: tokio::task::JoinHandle<()>,
    deadline: Duration,
}

impl App {
    /// Opens the store and starts both servers.
    pub async fn start(settings: &ServeSettings) -> anyhow::Result<Self> {
        let limits = Limits {
            max_runs: settings.max_runs.max(1),
            max_models: settings.max_models.max(1),
            idle_timeout: seconds("idle_timeout_s", settings.idle_timeout_s)?,
            max_run_duration: seconds("max_run_duration_s", settings.max_run_duration_s)?,
            ..Limits::default()
        };
        let deadline = seconds("shutdown_deadline_s", settings.shutdown_deadline_s)?;
        let (store, recovered_runs) = Store::open(&settings.database, settings.durability).await?;
        let metrics = Arc::new(Metrics::new());
        let (writer_handle, writer) = writer::spawn(store.clone(), 4096, metrics.clone());
        let (shutdown_tx, shutdown_rx) = watch::channel(false);
        let state = AppState {
            store,
            writer: writer_handle,
            metrics,
            limits: Arc::new(limits),
            active: Arc::new(Mutex::new(Default::default())),
            shutdown: shutdown_rx.clone(),
            workers: Arc::new(crate::service::workers::BankWorkers::start(
                settings.bank_workers.unwrap_or_else(|| {
                    std::thread::available_parallelism().map_or(1, std::num::NonZero::get)
                }),
            )?),
        };
        let grpc_listener = TcpListener::bind(settings.grpc_addr).await?;
        let http_listener = TcpListener::bind(settings.http_addr).await?;
        let grpc_addr = grpc_listener.local_addr()?;
        let http_addr = http_listener.local_addr()?;

        let (health, health_service) = tonic_health::server::health_reporter();
        health
            .set_serving::<proto::estimation_service_server::EstimationServiceServer<EstimationService>>()
            .await;
        let reflection_v1 = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .build_v1()?;
        let reflection_v1alpha = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .build_v1alpha()?;
        let grpc = tonic::transport::Server::builder()
            .http2_keepalive_interval(Some(Duration::from_secs(10)))
            .http2_keepalive_timeout(Some(Duration::from_secs(20)))
            .add_service(health_service)
            .add_service(reflection_v1)
            .add_service(reflection_v1alpha)
            .add_service(
                proto::estimation_service_server::EstimationServiceServer::new(
                    EstimationService::new(state.clone()),
                ),
            );
        let mut stop_grpc = shutdown_rx.clone();
        let mut stop_http = shutdown_rx.clone();
        let http = axum::serve(http_listener, crate::rest::router(state)).with_graceful_shutdown(
            async move {
                let _ = stop_http.wait_for(|s| *s).await;
            },
        );
        let servers = tokio::spawn(async move {
            // Our own listener (bound before, to learn the port), so tonic's tcp_nodelay does
            // not reach the accepted sockets: set it here. Without it Nagle holds each small
            // response until the client's next frame acknowledges the previous one.
            let incoming =
                tonic::transport::server::TcpIncoming::from(grpc_listener).with_nodelay(Some(true));
            let grpc = grpc.serve_with_incoming_shutdown(
                incoming,
                async move {
                    let _ = stop_grpc.wait_for(|s| *s).await;
                    health
                        .set_not_serving::<proto::estimation_service_server::EstimationServiceServer<EstimationService>>()
                        .await;
                    health.set_service_status("", tonic_health::ServingStatus::NotServing).await;
                },
            );
            let (g, h) = tokio::join!(grpc, http);
            if let Err(e) = g {
                tracing::error!(error = %e, "gRPC server");
            }
            if let Err(e) = h {
                tracing::error!(error = %e, "HTTP server");
            }
        });
        Ok(Self {
            grpc_addr,
            http_addr,
            recovered_runs,
            shutdown_tx,
            servers,
            writer,
            deadline,
        })
    }

    /// A handle that starts the shutdown (for signal handlers).
    pub fn shutdown_trigger(&self) -> watch::Sender<bool> {
        self.shutdown_tx.clone()
    }

    /// Shuts down (if not already triggered) and waits, at most the deadline, for the
    /// streams to end, both servers to stop and the writer to commit what was queued.
    pub async fn shutdown(self) -> anyhow::Result<()> {
        let _ = self.shutdown_tx.send(true);
        let all = async {
            let _ = self.servers.await;
            let _ = self.writer.await;
        };
        tokio::time::timeout(self.deadline, all)
            .await
            .map_err(|_| anyhow::anyhow!("shutdown took longer than {:?}", self.deadline))
    }

    /// Waits for `signal` (see [`shutdown_signal`]), then shuts down.
    pub async fn run_until(
        self,
        signal: impl std::future::Future<Output = ()>,
    ) -> anyhow::Result<()> {
        signal.await;
        tracing::info!("shutting down");
        self.shutdown().await
    }
}

/// Registers for Ctrl-C and (on Unix) SIGTERM now, so a signal that comes before the
/// returned future is awaited is not lost, and returns the future that waits for either.
pub fn shutdown_signal() -> anyhow::Result<impl std::future::Future<Output = ()>> {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        let mut term = signal(SignalKind::terminate())?;
        let mut int = signal(SignalKind::interrupt())?;
        Ok(async move {
            tokio::select! {
                _ = term.recv() => {}
                _ = int.recv() => {}
            }
        })
    }
    #[cfg(not(unix))]
    {
        Ok(async {
            let _ = tokio::signal::ctrl_c().await;
        })
    }
}
