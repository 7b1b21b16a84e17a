//! The two listeners' connections: each listener holds at most a set number of
//! connections, and at most a set number from one client address (a connection past
//! either is closed as soon as it is accepted, so a flood of idle or half-open sockets can
//! never take the process's file descriptors from the other listener or the database, nor
//! one host every slot); the HTTP connections are served by hyper with a header-read
//! timeout that also closes an idle keep-alive connection, and a gRPC connection that sends
//! nothing at all is closed after the same time.
//!
//! Every connection is also closed once it has had no request or stream open for the idle
//! timeout (issue 34: an HTTP/2 client that answers PINGs would otherwise hold its slot for
//! ever). [`TrackInFlight`] marks each request in flight on its connection's [`Activity`]
//! until its response body is dropped; the connection's reads ([`Limited`]) fail once the
//! count has stayed at zero for the timeout.
//!
//! The HTTP listener keeps [`HEALTH_SLOTS`] connections in reserve for when its slots are
//! full: a connection accepted into one is served only `/healthz` and `/readyz` (no
//! keep-alive), so a monitor still sees the server during a flood.
//!
//! With TLS configured (`tls`), each accepted connection does its handshake on the task
//! that will serve it, bounded by the same timeout, so a slow handshake holds up no other
//! connection. Either way a served connection is a [`Conn`], and its [`Peer`] (address,
//! verified client-certificate subject) is in every request's extensions.
//!
//! What it does not do: rate limiting per client (`auth::limits`, `service::runs`).

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::sync::Mutex;

use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use prometheus_client::metrics::counter::Counter;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

mod idle;

pub use idle::{Activity, Guarded, InFlight, TrackInFlight, TrackInFlightLayer};

/// File descriptors kept free of both listeners' connections: the database and its WAL
/// files, the log, the bank workers, the runtime's own (and the HTTP listener's
/// [`HEALTH_SLOTS`]).
pub const RESERVED_FDS: u64 = 256;

/// Connections the HTTP listener keeps for `/healthz` and `/readyz` when its slots are
/// full.
pub const HEALTH_SLOTS: usize = 16;

/// The connection budget of one listener.
#[derive(Debug, Clone)]
pub struct ConnectionLimit {
    permits: Arc<Semaphore>,
    max: usize,
    name: &'static str,
    refused: Counter,
    first_byte_timeout: Option<Duration>,
    idle_timeout: Option<Duration>,
    per_address: Option<Arc<AddressCap>>,
    health: Option<Arc<Semaphore>>,
}

/// Open connections per client address, at most `max` each.
#[derive(Debug)]
struct AddressCap {
    max: usize,
    open: Mutex<HashMap<IpAddr, usize>>,
}

/// One connection's share of its address's cap, given back on drop.
#[derive(Debug)]
struct AddressSlot {
    cap: Arc<AddressCap>,
    ip: IpAddr,
}

impl AddressCap {
    fn take(self: &Arc<Self>, ip: IpAddr) -> Option<AddressSlot> {
        let mut open = self.open.lock().unwrap_or_else(|p| p.into_inner());
        let n = open.entry(ip).or_insert(0);
        if *n >= self.max {
            return None;
        }
        *n += 1;
        Some(AddressSlot {
            cap: self.clone(),
            ip,
        })
    }
}

impl Drop for AddressSlot {
    fn drop(&mut self) {
        let mut open = self.cap.open.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(n) = open.get_mut(&self.ip) {
            *n -= 1;
            if *n == 0 {
                open.remove(&self.ip);
            }
        }
    }
}

/// What an accepted connection holds of its listener's budget, given back when dropped.
#[derive(Debug)]
struct Slot {
    _permit: OwnedSemaphorePermit,
    _address: Option<AddressSlot>,
    /// One of the HTTP listener's health slots.
    health: bool,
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
            idle_timeout: None,
            per_address: None,
            health: None,
        }
    }

    /// Closes a connection that has had no request or stream open for `timeout`.
    pub fn with_idle_timeout(mut self, timeout: Duration) -> Self {
        self.idle_timeout = Some(timeout);
        self
    }

    /// At most `max` open connections from one client address.
    pub fn with_per_address(mut self, max: usize) -> Self {
        self.per_address = Some(Arc::new(AddressCap {
            max,
            open: Mutex::new(HashMap::new()),
        }));
        self
    }

    /// Keeps [`HEALTH_SLOTS`] connections for the health checks when the others are taken
    /// (the HTTP listener).
    pub fn with_health_slots(mut self) -> Self {
        self.health = Some(Arc::new(Semaphore::new(HEALTH_SLOTS)));
        self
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
    slot: Slot,
    /// Until the first byte arrives: a read fails once it has passed.
    first_byte: Option<Pin<Box<tokio::time::Sleep>>>,
    activity: Arc<Activity>,
    idle_timeout: Option<Duration>,
    /// Armed while nothing is in flight: a read fails once it has passed.
    idle: Option<Pin<Box<tokio::time::Sleep>>>,
}

impl Limited {
    /// `inner` holding `slot`, closed if nothing arrives within `first_byte_timeout` or
    /// nothing is in flight for `idle_timeout` (timed on the current runtime's clock).
    fn new(
        inner: TcpStream,
        slot: Slot,
        first_byte_timeout: Option<Duration>,
        idle_timeout: Option<Duration>,
    ) -> Self {
        Self {
            inner,
            slot,
            first_byte: first_byte_timeout.map(|t| Box::pin(tokio::time::sleep(t))),
            activity: Activity::new(),
            idle_timeout,
            idle: None,
        }
    }

    /// Whether it has been idle for the idle timeout (registering `cx` to be polled again
    /// when that may change: its timer, or its last request ending).
    fn idle_overdue(&mut self, cx: &mut Context<'_>) -> bool {
        let Some(timeout) = self.idle_timeout else {
            return false;
        };
        self.activity.reader.register(cx.waker());
        let Some(since) = self.activity.idle_since() else {
            return false;
        };
        let deadline = since + timeout;
        let timer = self
            .idle
            .get_or_insert_with(|| Box::pin(tokio::time::sleep_until(deadline)));
        if timer.deadline() != deadline {
            timer.as_mut().reset(deadline);
        }
        timer.as_mut().poll(cx).is_ready()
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
                if self.idle_overdue(cx) {
                    return Poll::Ready(Err(io::Error::new(
                        io::ErrorKind::TimedOut,
                        "no request or stream open within the idle-connection timeout",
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
    pub subject: Option<crate::dn::DistinguishedName>,
    /// Whether the connection is TLS (the dashboard's cookie is then `Secure`).
    pub tls: bool,
    /// Its requests in flight, for its idle timeout ([`TrackInFlight`]).
    pub activity: Option<Arc<Activity>>,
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
    /// Whether it holds one of the HTTP listener's health slots.
    pub fn health_only(&self) -> bool {
        match self {
            Conn::Plain(c) => c.slot.health,
            Conn::Tls(t) => t.get_ref().0.slot.health,
        }
    }

    /// The client at the other end.
    pub fn peer(&self) -> Peer {
        match self {
            Conn::Plain(c) => Peer {
                addr: c.inner.peer_addr().ok(),
                subject: None,
                tls: false,
                activity: Some(c.activity.clone()),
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
                    activity: Some(c.activity.clone()),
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

/// The next connection within the limit and its address's, with its slot. One past either
/// is closed at once (the client sees the connection reset and may retry) and counted;
/// accept errors such as running out of descriptors are waited out, never returned, so the
/// listener keeps running.
async fn accept_permitted(listener: &TcpListener, limit: &ConnectionLimit) -> (TcpStream, Slot) {
    loop {
        let (stream, addr) = match listener.accept().await {
            Ok(accepted) => accepted,
            Err(e) => {
                tracing::warn!(listener = limit.name, error = %e, "accept failed; retrying");
                tokio::time::sleep(Duration::from_millis(50)).await;
                continue;
            }
        };
        match take_slot(limit, addr) {
            Ok(slot) => {
                // Small replies go out at once (Nagle would hold each one for the client's
                // next frame to acknowledge the previous).
                let _ = stream.set_nodelay(true);
                return (stream, slot);
            }
            Err(why) => {
                drop(stream);
                let n = limit.refused.inc() + 1;
                if n.is_power_of_two() {
                    tracing::warn!(
                        listener = limit.name,
                        address = %addr.ip(),
                        refused = n,
                        "{why}; closing new connections"
                    );
                }
            }
        }
    }
}

/// A slot for a connection from `addr`: within its address's cap, then one of the
/// listener's, else one of its health slots.
fn take_slot(limit: &ConnectionLimit, addr: SocketAddr) -> Result<Slot, String> {
    let address = match &limit.per_address {
        None => None,
        Some(cap) => Some(cap.take(addr.ip()).ok_or_else(|| {
            format!(
                "connection limit per address reached ({} from {})",
                cap.max,
                addr.ip()
            )
        })?),
    };
    if let Ok(permit) = limit.permits.clone().try_acquire_owned() {
        return Ok(Slot {
            _permit: permit,
            _address: address,
            health: false,
        });
    }
    let health = limit
        .health
        .as_ref()
        .and_then(|h| h.clone().try_acquire_owned().ok());
    match health {
        Some(permit) => Ok(Slot {
            _permit: permit,
            _address: address,
            health: true,
        }),
        None => Err(format!("connection limit reached ({})", limit.max)),
    }
}

/// The next connection within the limit (one past it is closed at once and counted).
pub async fn accept(listener: &TcpListener, limit: &ConnectionLimit) -> Limited {
    let (inner, slot) = accept_permitted(listener, limit).await;
    Limited::new(inner, slot, limit.first_byte_timeout, limit.idle_timeout)
}

/// An accepted connection on its way to the runtime that will serve it: taken off the
/// accepting runtime's reactor, so that its readiness wakes the thread that owns it.
#[derive(Debug)]
pub struct Handoff {
    stream: std::net::TcpStream,
    slot: Slot,
    first_byte_timeout: Option<Duration>,
    idle_timeout: Option<Duration>,
}

impl Handoff {
    /// Registers the connection with the current runtime's reactor (and its first-byte
    /// timer with the current runtime's clock).
    pub fn adopt(self) -> io::Result<Limited> {
        Ok(Limited::new(
            TcpStream::from_std(self.stream)?,
            self.slot,
            self.first_byte_timeout,
            self.idle_timeout,
        ))
    }
}

/// The next connection within the limit, ready to hand to another runtime.
pub async fn accept_for_handoff(listener: &TcpListener, limit: &ConnectionLimit) -> Handoff {
    loop {
        let (stream, slot) = accept_permitted(listener, limit).await;
        match stream.into_std() {
            Ok(stream) => {
                return Handoff {
                    stream,
                    slot,
                    first_byte_timeout: limit.first_byte_timeout,
                    idle_timeout: limit.idle_timeout,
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
    /// What a connection in one of the health slots is served: `/healthz` and `/readyz`.
    pub health: axum::Router,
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
    let builder = http_builder(&settings, true);
    // A health slot serves one request per connection, so a slot is never held between
    // probes.
    let health_builder = http_builder(&settings, false);
    let serve = |c: Conn| {
        if c.health_only() {
            serve_http_connection(&health_builder, &graceful, &settings.health, c);
        } else {
            serve_http_connection(&builder, &graceful, &router, c);
        }
    };
    tokio::pin!(stop);
    let (opened_tx, mut opened) = tokio::sync::mpsc::channel::<Conn>(64);
    loop {
        let conn = tokio::select! {
            c = accept(&listener, &settings.limit) => c,
            Some(c) = opened.recv() => {
                serve(c);
                continue;
            }
            () = &mut stop => break,
        };
        let Some(tls) = settings.tls.clone() else {
            serve(Conn::Plain(conn));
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

/// How the HTTP connections are served; `keep_alive` off for the health slots.
fn http_builder(
    settings: &HttpSettings,
    keep_alive: bool,
) -> hyper_util::server::conn::auto::Builder<TokioExecutor> {
    let mut builder = hyper_util::server::conn::auto::Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .keep_alive(keep_alive)
        .header_read_timeout(settings.header_read_timeout)
        // A request head (line and headers) beyond this is refused before it is buffered.
        .max_buf_size(64 << 10);
    builder
        .http2()
        .timer(TokioTimer::new())
        .keep_alive_interval(Some(Duration::from_secs(10)))
        .keep_alive_timeout(Duration::from_secs(20))
        .max_concurrent_streams(settings.max_streams_per_connection);
    builder
}

/// Serves one established HTTP connection, its [`Peer`] in every request's extensions and
/// each request counted in flight on it until its response is done.
fn serve_http_connection(
    builder: &hyper_util::server::conn::auto::Builder<TokioExecutor>,
    graceful: &hyper_util::server::graceful::GracefulShutdown,
    router: &axum::Router,
    conn: Conn,
) {
    use tower::ServiceExt;
    let peer = conn.peer();
    let service = TrackInFlight::new(router.clone()).map_request(
        move |mut req: axum::http::Request<hyper::body::Incoming>| {
            req.extensions_mut().insert(peer.clone());
            req
        },
    );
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
