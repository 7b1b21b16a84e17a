//! The two listeners' connections: each listener holds at most a set number of
//! connections (a connection past it is closed as soon as it is accepted, so a flood of
//! idle or half-open sockets can never take the process's file descriptors from the other
//! listener or the database), the HTTP connections are served by hyper with a header-read
//! timeout that also closes an idle keep-alive connection, and a gRPC connection that sends
//! nothing at all is closed after the same time.
//!
//! With TLS configured (`tls`), each accepted connection does its handshake on the task
//! that will serve it, bounded by the same timeout, so a slow handshake holds up no other
//! connection. Either way a served connection is a [`Conn`], and its [`Peer`] (address,
//! verified client-certificate subject) is in every request's extensions.
//!
//! What it does not do: rate limiting per client (`rest::limits`, `service::runs`).

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use prometheus_client::metrics::counter::Counter;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// File descriptors kept free of both listeners' connections: the database and its WAL
/// files, the log, the bank workers, the runtime's own.
pub const RESERVED_FDS: u64 = 256;

/// The connection budget of one listener.
#[derive(Debug, Clone)]
pub struct ConnectionLimit {
    permits: Arc<Semaphore>,
    max: usize,
    name: &'static str,
    refused: Counter,
    first_byte_timeout: Option<Duration>,
}

impl ConnectionLimit {
    /// At most `max` open connections on the `name` listener; refusals are counted in
    /// `refused` (the `/metrics` counter).
    pub fn new(name: &'static str, max: usize, refused: Counter) -> Self {
        Self {
            permits: Arc::new(Semaphore::new(max)),
            max,
            name,
            refused,
            first_byte_timeout: None,
        }
    }

    /// Closes a connection that sends nothing for `timeout` after it is accepted (the gRPC
    /// listener: hyper's HTTP/2 server waits for a client's preface without a limit, so a
    /// socket that never speaks would hold its permit for ever).
    pub fn with_first_byte_timeout(mut self, timeout: Duration) -> Self {
        self.first_byte_timeout = Some(timeout);
        self
    }

    /// The most connections this listener holds.
    pub fn max(&self) -> usize {
        self.max
    }

    /// Connections open now.
    pub fn open(&self) -> usize {
        self.max - self.permits.available_permits()
    }
}

/// Raises the soft limit on open files to the hard limit, and returns it: the budget the
/// two listeners' limits must fit in, with [`RESERVED_FDS`] to spare.
pub fn raise_fd_limit() -> u64 {
    match rlimit::increase_nofile_limit(u64::MAX) {
        Ok(n) => n,
        Err(e) => {
            tracing::warn!(error = %e, "cannot read the open-file limit; assuming 1024");
            1024
        }
    }
}

/// A connection holding its listener's permit until it is dropped.
#[derive(Debug)]
pub struct Limited {
    inner: TcpStream,
    _permit: OwnedSemaphorePermit,
    /// Until the first byte arrives: a read fails once it has passed.
    first_byte: Option<Pin<Box<tokio::time::Sleep>>>,
}

impl Limited {
    /// `inner` holding `permit`, closed if nothing arrives within `first_byte_timeout`
    /// (timed on the current runtime's clock).
    fn new(
        inner: TcpStream,
        permit: OwnedSemaphorePermit,
        first_byte_timeout: Option<Duration>,
    ) -> Self {
        Self {
            inner,
            _permit: permit,
            first_byte: first_byte_timeout.map(|t| Box::pin(tokio::time::sleep(t))),
        }
    }
}

impl AsyncRead for Limited {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let before = buf.filled().len();
        match Pin::new(&mut self.inner).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                if buf.filled().len() > before {
                    self.first_byte = None;
                }
                Poll::Ready(Ok(()))
            }
            Poll::Pending => {
                let overdue = self
                    .first_byte
                    .as_mut()
                    .is_some_and(|d| d.as_mut().poll(cx).is_ready());
                if overdue {
                    return Poll::Ready(Err(io::Error::new(
                        io::ErrorKind::TimedOut,
                        "the client sent nothing within the first-byte timeout",
                    )));
                }
                Poll::Pending
            }
            other => other,
        }
    }
}

impl AsyncWrite for Limited {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}

/// Who is at the other end of a connection: in the extensions of every request it
/// carries (gRPC and HTTP).
#[derive(Debug, Clone, Default)]
pub struct Peer {
    /// The client's address.
    pub addr: Option<std::net::SocketAddr>,
    /// The subject of the client certificate the TLS handshake verified (`tls::subject_of`).
    pub subject: Option<String>,
    /// Whether the connection is TLS (the dashboard's cookie is then `Secure`).
    pub tls: bool,
}

/// A served connection: plain, or TLS over it.
#[derive(Debug)]
pub enum Conn {
    /// Plain TCP.
    Plain(Limited),
    /// TLS, handshake done.
    Tls(Box<tokio_rustls::server::TlsStream<Limited>>),
}

impl Conn {
    /// The client at the other end.
    pub fn peer(&self) -> Peer {
        match self {
            Conn::Plain(c) => Peer {
                addr: c.inner.peer_addr().ok(),
                subject: None,
                tls: false,
            },
            Conn::Tls(t) => {
                let (c, session) = t.get_ref();
                Peer {
                    addr: c.inner.peer_addr().ok(),
                    subject: session
                        .peer_certificates()
                        .and_then(|certs| certs.first())
                        .and_then(|leaf| crate::tls::subject_of(leaf)),
                    tls: true,
                }
            }
        }
    }
}

/// Makes `conn` a TLS connection, its handshake done within `timeout`.
pub async fn establish(
    conn: Limited,
    tls: &tokio_rustls::TlsAcceptor,
    timeout: Duration,
) -> io::Result<Conn> {
    match tokio::time::timeout(timeout, tls.accept(conn)).await {
        Ok(Ok(t)) => Ok(Conn::Tls(Box::new(t))),
        Ok(Err(e)) => Err(e),
        Err(_) => Err(io::Error::new(
            io::ErrorKind::TimedOut,
            "the TLS handshake did not finish within the header-read timeout",
        )),
    }
}

/// Forwards an I/O call to whichever stream a [`Conn`] holds.
macro_rules! conn_io {
    ($self:ident, $s:ident => $call:expr) => {
        match $self.get_mut() {
            Conn::Plain($s) => {
                let $s = Pin::new($s);
                $call
            }
            Conn::Tls(t) => {
                let $s = Pin::new(t.as_mut());
                $call
            }
        }
    };
}

impl AsyncRead for Conn {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        conn_io!(self, s => s.poll_read(cx, buf))
    }
}

impl AsyncWrite for Conn {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        conn_io!(self, s => s.poll_write(cx, buf))
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        conn_io!(self, s => s.poll_flush(cx))
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        conn_io!(self, s => s.poll_shutdown(cx))
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        conn_io!(self, s => s.poll_write_vectored(cx, bufs))
    }

    fn is_write_vectored(&self) -> bool {
        match self {
            Conn::Plain(c) => c.is_write_vectored(),
            Conn::Tls(t) => t.is_write_vectored(),
        }
    }
}

impl tonic::transport::server::Connected for Conn {
    type ConnectInfo = Peer;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.peer()
    }
}

/// The next connection within the limit, with its permit. One past it is closed at once
/// (the client sees the connection reset and may retry) and counted; accept errors such as
/// running out of descriptors are waited out, never returned, so the listener keeps
/// running.
async fn accept_permitted(
    listener: &TcpListener,
    limit: &ConnectionLimit,
) -> (TcpStream, OwnedSemaphorePermit) {
    loop {
        let stream = match listener.accept().await {
            Ok((stream, _)) => stream,
            Err(e) => {
                tracing::warn!(listener = limit.name, error = %e, "accept failed; retrying");
                tokio::time::sleep(Duration::from_millis(50)).await;
                continue;
            }
        };
        match limit.permits.clone().try_acquire_owned() {
            Ok(permit) => {
                // Small replies go out at once (Nagle would hold each one for the client's
                // next frame to acknowledge the previous).
                let _ = stream.set_nodelay(true);
                return (stream, permit);
            }
            Err(_) => {
                drop(stream);
                let n = limit.refused.inc() + 1;
                if n.is_power_of_two() {
                    tracing::warn!(
                        listener = limit.name,
                        max = limit.max,
                        refused = n,
                        "connection limit reached; closing new connections"
                    );
                }
            }
        }
    }
}

/// The next connection within the limit (one past it is closed at once and counted).
pub async fn accept(listener: &TcpListener, limit: &ConnectionLimit) -> Limited {
    let (inner, permit) = accept_permitted(listener, limit).await;
    Limited::new(inner, permit, limit.first_byte_timeout)
}

/// An accepted connection on its way to the runtime that will serve it: taken off the
/// accepting runtime's reactor, so that its readiness wakes the thread that owns it.
#[derive(Debug)]
pub struct Handoff {
    stream: std::net::TcpStream,
    permit: OwnedSemaphorePermit,
    first_byte_timeout: Option<Duration>,
}

impl Handoff {
    /// Registers the connection with the current runtime's reactor (and its first-byte
    /// timer with the current runtime's clock).
    pub fn adopt(self) -> io::Result<Limited> {
        Ok(Limited::new(
            TcpStream::from_std(self.stream)?,
            self.permit,
            self.first_byte_timeout,
        ))
    }
}

/// The next connection within the limit, ready to hand to another runtime.
pub async fn accept_for_handoff(listener: &TcpListener, limit: &ConnectionLimit) -> Handoff {
    loop {
        let (stream, permit) = accept_permitted(listener, limit).await;
        match stream.into_std() {
            Ok(stream) => {
                return Handoff {
                    stream,
                    permit,
                    first_byte_timeout: limit.first_byte_timeout,
                };
            }
            Err(e) => tracing::warn!(error = %e, "cannot hand an accepted connection over"),
        }
    }
}

/// How the HTTP listener serves its connections.
#[derive(Clone)]
pub struct HttpSettings {
    /// Connection budget.
    pub limit: ConnectionLimit,
    /// A request's head must arrive within this; an idle keep-alive connection is closed
    /// after it too; and a TLS handshake must finish within it.
    pub header_read_timeout: Duration,
    /// Concurrent requests on one HTTP/2 connection.
    pub max_streams_per_connection: u32,
    /// TLS, if configured.
    pub tls: Option<tokio_rustls::TlsAcceptor>,
}

impl std::fmt::Debug for HttpSettings {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HttpSettings")
            .field("limit", &self.limit)
            .field("header_read_timeout", &self.header_read_timeout)
            .field(
                "max_streams_per_connection",
                &self.max_streams_per_connection,
            )
            .field("tls", &self.tls.is_some())
            .finish()
    }
}

/// Serves `router` on `listener` until `stop` resolves, then lets the open connections
/// finish their requests (the caller bounds that with its shutdown deadline).
pub async fn serve_http(
    listener: TcpListener,
    router: axum::Router,
    settings: HttpSettings,
    stop: impl std::future::Future<Output = ()>,
) {
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    let mut builder = hyper_util::server::conn::auto::Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(settings.header_read_timeout)
        // A request head (line and headers) beyond this is refused before it is buffered.
        .max_buf_size(64 << 10);
    builder
        .http2()
        .timer(TokioTimer::new())
        .keep_alive_interval(Some(Duration::from_secs(10)))
        .keep_alive_timeout(Duration::from_secs(20))
        .max_concurrent_streams(settings.max_streams_per_connection);
    tokio::pin!(stop);
    let (opened_tx, mut opened) = tokio::sync::mpsc::channel::<Conn>(64);
    loop {
        let conn = tokio::select! {
            c = accept(&listener, &settings.limit) => c,
            Some(c) = opened.recv() => {
                serve_http_connection(&builder, &graceful, &router, c);
                continue;
            }
            () = &mut stop => break,
        };
        let Some(tls) = settings.tls.clone() else {
            serve_http_connection(&builder, &graceful, &router, Conn::Plain(conn));
            continue;
        };
        // The handshake on a task of its own; the connection comes back here to be served
        // (and watched by the graceful shutdown).
        let (timeout, opened_tx) = (settings.header_read_timeout, opened_tx.clone());
        tokio::spawn(async move {
            match establish(conn, &tls, timeout).await {
                Ok(c) => {
                    let _ = opened_tx.send(c).await;
                }
                Err(e) => tracing::debug!(error = %e, "HTTP connection failed its TLS handshake"),
            }
        });
    }
    drop(listener);
    graceful.shutdown().await;
}

/// Serves one established HTTP connection, its [`Peer`] in every request's extensions.
fn serve_http_connection(
    builder: &hyper_util::server::conn::auto::Builder<TokioExecutor>,
    graceful: &hyper_util::server::graceful::GracefulShutdown,
    router: &axum::Router,
    conn: Conn,
) {
    use tower::ServiceExt;
    let peer = conn.peer();
    let service =
        router
            .clone()
            .map_request(move |mut req: axum::http::Request<hyper::body::Incoming>| {
                req.extensions_mut().insert(peer.clone());
                req
            });
    let service = hyper_util::service::TowerToHyperService::new(service);
    let conn = builder
        .serve_connection_with_upgrades(TokioIo::new(conn), service)
        .into_owned();
    let watched = graceful.watch(conn);
    tokio::spawn(async move {
        if let Err(e) = watched.await {
            tracing::debug!(error = %e, "HTTP connection ended");
        }
    });
}
