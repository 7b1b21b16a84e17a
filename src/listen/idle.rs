//! A connection's idle time (issue 34): [`TrackInFlight`] (a tower layer on both
//! listeners) marks each request in flight on its connection's [`Activity`] from when it
//! arrives until its response body is dropped — for a gRPC stream, until the stream ends;
//! the connection's reads (`Limited`) fail once nothing has been in flight for the idle
//! timeout, however the client keeps the connection alive (HTTP/2 PINGs).
//!
//! Not here: the timeout's value (`idle_connection_timeout_s`) or the reads that enforce it.

use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};

use futures_util::task::AtomicWaker;

use super::Peer;

/// Whether a connection has a request or stream open, and since when it has had none:
/// shared by its reads ([`Limited`](super::Limited), which end the connection once it has been idle for
/// the idle timeout) and its requests ([`TrackInFlight`]).
#[derive(Debug)]
pub struct Activity {
    state: Mutex<ActivityState>,
    /// The connection's reader, woken when its last request ends (to arm the timer).
    pub(super) reader: AtomicWaker,
}

#[derive(Debug)]
struct ActivityState {
    in_flight: usize,
    idle_since: tokio::time::Instant,
}

impl Activity {
    pub(super) fn new() -> Arc<Self> {
        Arc::new(Self {
            state: Mutex::new(ActivityState {
                in_flight: 0,
                idle_since: tokio::time::Instant::now(),
            }),
            reader: AtomicWaker::new(),
        })
    }

    /// Marks a request in flight until the returned guard is dropped.
    pub fn begin(self: &Arc<Self>) -> InFlight {
        self.state
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .in_flight += 1;
        InFlight(self.clone())
    }

    /// Since when nothing has been in flight (`None` while something is).
    pub(super) fn idle_since(&self) -> Option<tokio::time::Instant> {
        let s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        (s.in_flight == 0).then_some(s.idle_since)
    }
}

/// A request in flight on its connection; the connection's idle time starts when the last
/// one is dropped.
#[derive(Debug)]
pub struct InFlight(Arc<Activity>);

impl Drop for InFlight {
    fn drop(&mut self) {
        let mut s = self.0.state.lock().unwrap_or_else(|p| p.into_inner());
        s.in_flight -= 1;
        if s.in_flight == 0 {
            s.idle_since = tokio::time::Instant::now();
            drop(s);
            self.0.reader.wake();
        }
    }
}

/// Counts each request in flight on its connection's [`Activity`] (found in the
/// request's [`Peer`]) from when it arrives until its response body is dropped — for a
/// gRPC stream, until the stream ends — so an idle connection can be told from a busy
/// one.
#[derive(Debug, Clone)]
pub struct TrackInFlight<S> {
    inner: S,
}

impl<S> TrackInFlight<S> {
    /// Counts the requests `inner` serves.
    pub fn new(inner: S) -> Self {
        Self { inner }
    }
}

/// The layer of [`TrackInFlight`] (for tonic's server builder).
#[derive(Debug, Clone, Copy, Default)]
pub struct TrackInFlightLayer;

impl<S> tower::Layer<S> for TrackInFlightLayer {
    type Service = TrackInFlight<S>;

    fn layer(&self, inner: S) -> Self::Service {
        TrackInFlight::new(inner)
    }
}

impl<S, ReqBody, ResBody> tower::Service<axum::http::Request<ReqBody>> for TrackInFlight<S>
where
    S: tower::Service<axum::http::Request<ReqBody>, Response = axum::http::Response<ResBody>>,
    S::Future: Send + 'static,
    ResBody: Send + 'static,
{
    type Response = axum::http::Response<Guarded<ResBody>>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: axum::http::Request<ReqBody>) -> Self::Future {
        let guard = req
            .extensions()
            .get::<Peer>()
            .and_then(|p| p.activity.as_ref())
            .map(Activity::begin);
        let response = self.inner.call(req);
        Box::pin(async move {
            let r = response.await?;
            Ok(r.map(|body| Guarded {
                body: Box::pin(body),
                _in_flight: guard,
            }))
        })
    }
}

/// A response body that holds its request's [`InFlight`] until it is dropped.
#[derive(Debug)]
pub struct Guarded<B> {
    body: Pin<Box<B>>,
    _in_flight: Option<InFlight>,
}

impl<B: http_body::Body> http_body::Body for Guarded<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        self.body.as_mut().poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.body.size_hint()
    }
}
