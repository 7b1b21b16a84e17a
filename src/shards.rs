//! The gRPC shards: N threads (one per core by default), each the one worker of its own
//! tokio runtime, owning its connections end to end: the socket's readiness, the HTTP/2
//! connection, every stream's driver and, for a light bank, its step (`grpc::stream`) all
//! run on that thread, so a sample crosses no thread between its frame and its estimate.
//!
//! A one-worker multi-thread runtime rather than a current-thread one: its LIFO slot runs
//! the task a task just woke next, so a frame's hops (connection task → stream's driver →
//! connection task) do not each wait behind every other stream's ready tasks. Measured
//! with 50 robots × 1 sample per frame on one core: p50 1.3–1.6 → 0.87–0.92 ms, p99
//! 12.7–15.8 → 6.5–6.8 ms, the CPU per sample the same.
//!
//! One accept loop (on the main runtime, with the listener's connection limit) hands each
//! accepted socket to the next shard in turn, taken off the main runtime's reactor and
//! registered with the shard's (`listen::Handoff`). Chosen over one `SO_REUSEPORT`
//! listener per shard: the kernel spreads connections by a hash of their addresses, which
//! for a few dozen robots leaves shards uneven (50 loopback connections over two such
//! listeners split as unevenly as 30/20), and one loop keeps one connection limit and
//! one place that stops accepting at shutdown.
//!
//! What it does not do: move a connection between shards once it is served (a heavy bank
//! moves its steps to the bank workers instead), or serve HTTP (the main runtime does).

use std::future::Future;
use std::io;
use std::time::Duration;

use tokio_rustls::TlsAcceptor;

use tokio::net::TcpListener;
use tokio::sync::{mpsc, oneshot, watch};
use tokio_stream::StreamExt;
use tokio_stream::wrappers::ReceiverStream;

use crate::listen::{self, Conn, ConnectionLimit, Handoff};

/// Accepted connections queued for one shard.
const HANDOFF_QUEUE: usize = 64;

/// How a shard serves its connections: it builds its own server on its thread.
pub type MakeServer = dyn Fn() -> tonic::transport::server::Router<
        tower::layer::util::Stack<crate::listen::TrackInFlightLayer, tower::layer::util::Identity>,
    > + Send
    + Sync;

struct Shard {
    conns: mpsc::Sender<Handoff>,
    /// Resolves once the shard's server has returned (its connections closed).
    done: oneshot::Receiver<()>,
    /// Dropped to make the shard drop its connections at once.
    _abort: oneshot::Sender<()>,
}

/// The shard's handed-off connections, adopted by its reactor and established: a plain
/// one at once, a TLS one after its handshake on a task of its own (so a slow handshake
/// holds up no other connection).
fn established(
    mut handoffs: mpsc::Receiver<Handoff>,
    tls: Option<TlsAcceptor>,
    timeout: Duration,
) -> mpsc::Receiver<Conn> {
    let (tx, rx) = mpsc::channel(HANDOFF_QUEUE);
    tokio::spawn(async move {
        while let Some(h) = handoffs.recv().await {
            let conn = match h.adopt() {
                Ok(c) => c,
                Err(e) => {
                    tracing::debug!(error = %e, "gRPC connection not adopted");
                    continue;
                }
            };
            let Some(tls) = tls.clone() else {
                let _ = tx.send(Conn::Plain(conn)).await;
                continue;
            };
            let tx = tx.clone();
            tokio::spawn(async move {
                match listen::establish(conn, &tls, timeout).await {
                    Ok(c) => {
                        let _ = tx.send(c).await;
                    }
                    Err(e) => tracing::debug!(error = %e, "gRPC connection not established"),
                }
            });
        }
    });
    rx
}

/// The running shards. Dropping this drops every connection they serve.
pub struct Shards {
    shards: Vec<Shard>,
}

impl std::fmt::Debug for Shards {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Shards({})", self.shards.len())
    }
}

impl Shards {
    /// Starts `count` shards (at least one), each serving what `make` builds; `stop` makes
    /// each one stop taking streams and end gracefully.
    pub fn start(
        count: usize,
        make: std::sync::Arc<MakeServer>,
        tls: Option<TlsAcceptor>,
        handshake_timeout: Duration,
        stop: watch::Receiver<bool>,
    ) -> io::Result<Self> {
        let mut shards = Vec::with_capacity(count.max(1));
        for i in 0..count.max(1) {
            let runtime = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(1)
                .thread_name(format!("grpc-shard-{i}"))
                .enable_all()
                .build()?;
            let (conns, rx) = mpsc::channel::<Handoff>(HANDOFF_QUEUE);
            let (done_tx, done) = oneshot::channel();
            let (abort, aborted) = oneshot::channel::<()>();
            let make = make.clone();
            let tls = tls.clone();
            let mut stop = stop.clone();
            // The server runs on the shard's one worker thread; this thread only owns the
            // runtime, to drop it (and every connection's task) when the shard ends.
            std::thread::Builder::new()
                .name(format!("grpc-owner-{i}"))
                .spawn(move || {
                    let serve = runtime.spawn(async move {
                        let incoming = ReceiverStream::new(established(rx, tls, handshake_timeout))
                            .map(Ok::<_, io::Error>);
                        let stopped = async move {
                            let _ = stop.wait_for(|s| *s).await;
                        };
                        if let Err(e) = make().serve_with_incoming_shutdown(incoming, stopped).await
                        {
                            tracing::error!(shard = i, error = %e, "gRPC shard");
                        }
                    });
                    runtime.block_on(async move {
                        tokio::select! {
                            _ = serve => {}
                            _ = aborted => {}
                        }
                    });
                    drop(runtime);
                    let _ = done_tx.send(());
                })?;
            shards.push(Shard {
                conns,
                done,
                _abort: abort,
            });
        }
        Ok(Self { shards })
    }

    /// Accepts connections on `listener` within `limit` and hands them to the shards in
    /// turn until `stop` resolves; then waits until every shard has finished.
    pub async fn serve(
        mut self,
        listener: TcpListener,
        limit: ConnectionLimit,
        stop: impl Future<Output = ()>,
    ) {
        tokio::pin!(stop);
        let mut next = 0;
        loop {
            let conn = tokio::select! {
                c = listen::accept_for_handoff(&listener, &limit) => c,
                () = &mut stop => break,
            };
            let n = self.shards.len();
            // A shard whose queue is full (it is busy) passes its turn to the next.
            let unsent = 'send: {
                let mut conn = conn;
                for k in 0..n {
                    match self.shards[(next + k) % n].conns.try_send(conn) {
                        Ok(()) => break 'send None,
                        Err(
                            mpsc::error::TrySendError::Full(c)
                            | mpsc::error::TrySendError::Closed(c),
                        ) => conn = c,
                    }
                }
                Some(conn)
            };
            if let Some(c) = unsent {
                // Every shard is full: wait for this one.
                let _ = self.shards[next % n].conns.send(c).await;
            }
            next = (next + 1) % n;
        }
        drop(listener);
        for shard in &mut self.shards {
            let _ = (&mut shard.done).await;
        }
    }
}
