//! The token check of every HTTP request (issue 17): which role a route needs, and the
//! middleware that asks `auth` before the handler runs: [`require_token`] on the API (401
//! problem+json), [`require_login`] on the dashboard's pages (a page asked for without a
//! token redirects to the login form). `/healthz`, `/readyz` and
//! `/openapi.json` stay open, and so do the dashboard's login and its static assets; every GET (and `/metrics`) needs a reader; simulations,
//! placements and other computations an operator; writes to robots and banks, everything
//! about tokens and the audit trail, an admin. `/metrics` is open with `open_metrics`.
//! A request past the check carries its [`Caller`] and has passed the rate limits.

use axum::extract::{Request, State};
use axum::http::{Method, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use crate::auth::{Caller, Credentials, Role, bearer};
use crate::error::ServiceError;
use crate::listen::Peer;
use crate::service::AppState;

/// The role a request needs, `None` for the open routes.
pub fn needed_role(method: &Method, path: &str, open_metrics: bool) -> Option<Role> {
    if matches!(
        path,
        "/healthz" | "/readyz" | "/openapi.json" | "/login" | "/logout"
    ) || path.starts_with("/assets/")
        || (open_metrics && path == "/metrics")
    {
        return None;
    }
    if path == "/api/v1/tokens" || path.starts_with("/api/v1/tokens/") || path == "/api/v1/audit" {
        return Some(Role::Admin);
    }
    if method == Method::GET || method == Method::HEAD {
        return Some(Role::Reader);
    }
    let config = path.starts_with("/api/v1/robots") || path.starts_with("/api/v1/banks");
    if config && !path.ends_with("/placement") {
        Some(Role::Admin)
    } else {
        Some(Role::Operator)
    }
}

/// Refuses an API request whose token does not cover its route (401 with
/// `WWW-Authenticate`, or 403).
pub async fn require_token(State(s): State<AppState>, req: Request, next: Next) -> Response {
    check(&s, req, next, false).await
}

/// [`require_token`] for the dashboard's pages: a page asked for without a token
/// redirects to the login form.
pub async fn require_login(State(s): State<AppState>, req: Request, next: Next) -> Response {
    check(&s, req, next, true).await
}

/// The token check; `page`: answer an unauthenticated request with the login form.
async fn check(s: &AppState, mut req: Request, next: Next, page: bool) -> Response {
    let Some(need) = needed_role(req.method(), req.uri().path(), s.open_metrics) else {
        return next.run(req).await;
    };
    // The header wins; the dashboard's cookie stands in for it.
    let secret = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(bearer)
        .or_else(|| crate::auth::cookie::session_secret(req.headers()))
        .map(str::to_owned);
    let peer = req.extensions().get::<Peer>().cloned().unwrap_or_default();
    let creds = Credentials {
        secret: secret.as_deref(),
        subject: peer.subject.as_ref(),
    };
    match s.auth.check(&s.store, creds, need).await {
        Ok(identity) => {
            let caller = Caller { identity, peer };
            if let Err(e) = s.rate.check(&caller) {
                return e.into_response();
            }
            req.extensions_mut().insert(caller);
            next.run(req).await
        }
        // A page asked for without a token: the login form.
        Err(ServiceError::Unauthenticated(_)) if page => {
            axum::response::Redirect::to("/login").into_response()
        }
        // Guessing tokens costs the address's bucket.
        Err(e @ ServiceError::Unauthenticated(_)) => {
            let anonymous = Caller {
                identity: None,
                peer,
            };
            s.rate.check(&anonymous).err().unwrap_or(e).into_response()
        }
        Err(e) => e.into_response(),
    }
}
