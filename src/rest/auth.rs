//! The token check of every HTTP request (issue 17): which role a route needs, and the
//! middleware that asks `service::auth` before the handler runs. `/healthz`, `/readyz` and
//! `/openapi.json` stay open; every GET (and `/metrics`) needs a reader; simulations,
//! placements and other computations an operator; writes to robots and banks, and
//! everything about tokens, an admin.

use axum::extract::{Request, State};
use axum::http::{Method, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use crate::service::AppState;
use crate::service::auth::{Role, bearer};

/// The role a request needs, `None` for the open routes.
pub fn needed_role(method: &Method, path: &str) -> Option<Role> {
    if matches!(path, "/healthz" | "/readyz" | "/openapi.json") {
        return None;
    }
    if path == "/api/v1/tokens" || path.starts_with("/api/v1/tokens/") {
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

/// Refuses a request whose token does not cover its route (401 with `WWW-Authenticate`,
/// or 403).
pub async fn require_token(State(s): State<AppState>, req: Request, next: Next) -> Response {
    let Some(need) = needed_role(req.method(), req.uri().path()) else {
        return next.run(req).await;
    };
    let secret = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(bearer)
        .map(str::to_owned);
    match s.auth.check(&s.store, secret.as_deref(), need).await {
        Ok(_) => next.run(req).await,
        Err(e) => e.into_response(),
    }
}
