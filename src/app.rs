//! `App`: opens the store, starts the writer, binds both listeners (gRPC and HTTP, each
//! with its connection limit, `listen`) and owns the one shutdown. Shutdown: health goes
//! NOT_SERVING and `/readyz` 503, every run stream commits, sends its final Ack and ends
//! with UNAVAILABLE; the HTTP listener keeps answering until the gRPC streams are closed,
//! then both stop. Past the deadline, the connections still open (a client that stopped
//! reading) are dropped and every run still attached is marked interrupted: what was
//! acknowledged is stored, and the process exits cleanly.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::net::TcpListener;
use tokio::sync::watch;

use crate::auth::Auth;
use crate::grpc::proto;
use crate::grpc::run::EstimationService;
use crate::listen;
use crate::metrics::Metrics;
use crate::service::AppState;
use crate::settings::ServeSettings;
use crate::store::{Store, writer};

/// One per core this process may run on.
fn default_parallelism() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZero::get)
}

/// The listener another machine can reach, if any, and what it is (`grpc`, `http`).
fn reachable_listener(settings: &ServeSettings) -> Option<(&'static str, SocketAddr)> {
    [("grpc", settings.grpc_addr), ("http", settings.http_addr)]
        .into_iter()
        .find(|(_, addr)| !addr.ip().is_loopback())
}

/// Whether the bind rule locks this server (`Auth::locked`): a listener another machine
/// can reach, served without `insecure_no_auth`.
fn locked_by_bind_rule(settings: &ServeSettings) -> bool {
    !settings.insecure_no_auth && reachable_listener(settings).is_some()
}

/// The bind rule at start: a listener another machine can reach needs authentication (a
/// token in the store, or client identities), unless the settings say `insecure_no_auth`.
fn check_bind(settings: &ServeSettings, authenticated: bool) -> anyhow::Result<()> {
    if authenticated || settings.insecure_no_auth {
        return Ok(());
    }
    if let Some((what, addr)) = reachable_listener(settings) {
        anyhow::bail!(
            "refusing to listen on {addr} ({what}) without authentication: anyone who reaches it could configure robots and banks, stream into runs and read every run. Create a token first (flexstate token create --database {} --name NAME --role admin), or pass --insecure-no-auth to serve open",
            settings.database
        );
    }
    Ok(())
}

/// Re-reads every second whether the store holds a token (`flexstate token` beside the
/// running server), and forgets the rate buckets that are full again, until shutdown.
fn spawn_auth_refresh(state: &AppState) {
    let (auth, store, rate, mut shutdown) = (
        state.auth.clone(),
        state.store.clone(),
        state.rate.clone(),
        state.shutdown.clone(),
    );
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs(1));
        loop {
            tokio::select! {
                _ = tick.tick() => {
                    if let Err(e) = auth.refresh(&store).await {
                        tracing::warn!(error = %e, "could not re-read the tokens");
                    }
                    rate.forget_idle();
                }
                _ = shutdown.changed() => break,
            }
        }
    });
}

/// Renews this node's leases of its open runs every third of the lease period, so a stream
/// that sends nothing for a while keeps its run (a commit renews the runs it writes), and
/// ends the runs whose lease expired more than a period ago (`Store::reap_expired`: any
/// node's, so a dead node's runs do not stay `open`). It stops with the process: a node
/// that is paused or cut off stops renewing, and its runs may be taken over once their
/// leases expire.
fn spawn_lease_heartbeat(state: &AppState) {
    let (store, mut shutdown) = (state.store.clone(), state.shutdown.clone());
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(store.node().period / 3);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = tick.tick() => {
                    if let Err(e) = store.renew_leases().await {
                        tracing::warn!(error = %e, "could not renew the leases of this node's runs");
                    }
                    match store.reap_expired().await {
                        Ok(0) => {}
                        Ok(n) => tracing::warn!(runs = n, "runs whose node stopped renewing their lease for a lease period marked interrupted"),
                        Err(e) => tracing::warn!(error = %e, "could not end the runs of expired leases"),
                    }
                }
                _ = shutdown.changed() => break,
            }
        }
    });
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
    state: AppState,
}

/// The connection limit of a listener: as configured, or 1024, within the share of the
/// open-file limit each listener gets.
fn connection_limit(
    name: &'static str,
    configured: Option<usize>,
    fd_limit: u64,
    metrics: &Metrics,
) -> anyhow::Result<listen::ConnectionLimit> {
    let share = usize::try_from(fd_limit.saturating_sub(listen::RESERVED_FDS) / 2)
        .unwrap_or(usize::MAX)
        .max(1);
    let max = match configured {
        None => share.min(1024),
        Some(0) => anyhow::bail!("max_{name}_connections: must be at least 1"),
        Some(n) if n > share => anyhow::bail!(
            "max_{name}_connections: {n} is more than the open-file limit ({fd_limit}) leaves each listener ({share}, with {} kept for the database); raise `ulimit -n` or lower it",
            listen::RESERVED_FDS
        ),
        Some(n) => n,
    };
    Ok(listen::ConnectionLimit::new(
        name,
        max,
        metrics.connections_refused.clone(),
    ))
}

impl App {
    /// Opens the store and starts both servers.
    pub async fn start(settings: &ServeSettings) -> anyhow::Result<Self> {
        let limits = settings.limits()?;
        let timeouts = settings.timeouts()?;
        let (deadline, header_read_timeout) = (timeouts.shutdown_deadline, timeouts.header_read);
        let per_address = settings.max_connections_per_address()?;
        let shard_count = settings.grpc_shards.unwrap_or_else(default_parallelism);
        if shard_count == 0 {
            anyhow::bail!("grpc_shards: must be at least 1");
        }
        let tls = settings.tls()?;
        let metrics = Arc::new(Metrics::new());
        let fd_limit = listen::raise_fd_limit();
        let grpc_limit =
            connection_limit("grpc", settings.max_grpc_connections, fd_limit, &metrics)?
                .with_first_byte_timeout(header_read_timeout)
                .with_idle_timeout(timeouts.idle_connection)
                .with_per_address(per_address);
        let http_limit =
            connection_limit("http", settings.max_http_connections, fd_limit, &metrics)?
                .with_idle_timeout(timeouts.idle_connection)
                .with_per_address(per_address)
                .with_health_slots();
        let node = settings.node_lease()?;
        let (store, recovered_runs) = Store::open(&settings.database, settings.durability, node)
            .await
            .map_err(|e| anyhow::anyhow!("database {}: {e}", settings.database))?;
        let credentials = store.token_count().await? > 0 || !settings.tls_clients.is_empty();
        check_bind(settings, credentials)?;
        let auth = Auth::new(settings.tls_clients.clone(), locked_by_bind_rule(settings));
        auth.refresh(&store).await?;
        let (writer_handle, health, writer) = writer::spawn(
            store.clone(),
            4096,
            limits.store_failure_timeout,
            metrics.clone(),
        );
        let (shutdown_tx, shutdown_rx) = watch::channel(false);
        let expensive = Arc::new(tokio::sync::Semaphore::new(limits.max_expensive_requests));
        let replays = Arc::new(crate::service::replay_jobs::ReplayJobs::new(
            crate::service::replay::ReplayContext {
                store: store.clone(),
                limits: Arc::new(limits.clone()),
                metrics: Arc::new(Metrics::new()),
            },
        ));
        let state = AppState {
            replays,
            store,
            writer: writer_handle,
            metrics,
            limits: Arc::new(limits.clone()),
            active: Arc::new(Mutex::new(Default::default())),
            shutdown: shutdown_rx.clone(),
            workers: Arc::new(crate::service::workers::BankWorkers::start(
                settings.bank_workers.unwrap_or_else(default_parallelism),
            )?),
            health,
            expensive,
            health_identifier: Arc::new(tokio::sync::Semaphore::new(1)),
            auth,
            rate: Arc::new(crate::auth::limits::RateLimits::new(
                limits.rate_limit_per_s,
                limits.rate_limit_burst,
            )),
            open_metrics: settings.open_metrics,
        };
        if let Some(tls) = &tls {
            tls.spawn_reload(shutdown_rx.clone());
        }
        spawn_auth_refresh(&state);
        spawn_lease_heartbeat(&state);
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
        let estimation = proto::estimation_service_server::EstimationServiceServer::new(
            EstimationService::new(state.clone()),
        )
        .max_decoding_message_size(crate::grpc::frames::MAX_FRAME_BYTES);
        let health_server = health_service.clone();
        let max_streams = u32::try_from(limits.max_streams_per_connection).unwrap_or(u32::MAX);
        // Each shard builds its own server over clones of the same services.
        let make: Arc<crate::shards::MakeServer> = Arc::new(move || {
            tonic::transport::Server::builder()
                .layer(listen::TrackInFlightLayer)
                .max_concurrent_streams(Some(max_streams))
                .http2_keepalive_interval(Some(Duration::from_secs(10)))
                .http2_keepalive_timeout(Some(Duration::from_secs(20)))
                .add_service(health_server.clone())
                .add_service(reflection_v1.clone())
                .add_service(reflection_v1alpha.clone())
                .add_service(estimation.clone())
        });
        let shards = crate::shards::Shards::start(
            shard_count,
            make,
            tls.as_ref().map(|t| t.grpc.clone()),
            header_read_timeout,
            shutdown_rx.clone(),
        )?;
        let mut stop_grpc = shutdown_rx.clone();
        let mut stop_http = shutdown_rx.clone();
        let http_settings = listen::HttpSettings {
            limit: http_limit,
            header_read_timeout,
            max_streams_per_connection: max_streams,
            tls: tls.as_ref().map(|t| t.http.clone()),
            health: crate::rest::health_router(state.clone()),
        };
        let router = crate::rest::router(state.clone());
        let servers = tokio::spawn(async move {
            let (grpc_done_tx, mut grpc_done) = watch::channel(false);
            let grpc = async move {
                shards
                    .serve(grpc_listener, grpc_limit, async move {
                        let _ = stop_grpc.wait_for(|s| *s).await;
                        health
                            .set_not_serving::<proto::estimation_service_server::EstimationServiceServer<EstimationService>>()
                            .await;
                        health
                            .set_service_status("", tonic_health::ServingStatus::NotServing)
                            .await;
                    })
                    .await;
                let _ = grpc_done_tx.send(true);
            };
            // HTTP answers (`/readyz` 503) until the gRPC streams are closed.
            let http = listen::serve_http(http_listener, router, http_settings, async move {
                let _ = stop_http.wait_for(|s| *s).await;
                let _ = grpc_done.wait_for(|d| *d).await;
            });
            tokio::join!(grpc, http);
        });
        Ok(Self {
            grpc_addr,
            http_addr,
            recovered_runs,
            shutdown_tx,
            servers,
            writer,
            deadline,
            state,
        })
    }

    /// A handle that starts the shutdown (for signal handlers).
    pub fn shutdown_trigger(&self) -> watch::Sender<bool> {
        self.shutdown_tx.clone()
    }

    /// Shuts down (if not already triggered) and waits, at most the deadline, for the
    /// streams to end and both servers to stop. Past it, the connections still open are
    /// dropped and every run still attached is marked interrupted (resumable); what was
    /// acknowledged is stored either way.
    pub async fn shutdown(self) -> anyhow::Result<()> {
        let _ = self.shutdown_tx.send(true);
        // A replay is derived data: it is cancelled (its derived run removed at its next
        // page), not waited for.
        self.state.replays.cancel_all();
        let mut servers = self.servers;
        if tokio::time::timeout(self.deadline, &mut servers)
            .await
            .is_err()
        {
            servers.abort();
            let open: Vec<String> = self
                .state
                .active
                .lock()
                .map(|a| a.keys().cloned().collect())
                .unwrap_or_default();
            for id in &open {
                if let Err(e) = self.state.store.interrupt_if_mine(id).await {
                    tracing::error!(run = %id, error = %e, "cannot mark the run interrupted");
                }
            }
            tracing::warn!(
                deadline_s = self.deadline.as_secs_f64(),
                runs = open.len(),
                "shutdown deadline passed: connections dropped, runs still attached marked interrupted"
            );
        }
        let replays_end = Instant::now() + Duration::from_secs(5);
        while self.state.replays.busy() && Instant::now() < replays_end {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        // The writer ends once the last stream let go of it; everything acknowledged is
        // committed already, so this only tidies up.
        drop(self.state);
        let _ = tokio::time::timeout(Duration::from_secs(1), self.writer).await;
        Ok(())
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
