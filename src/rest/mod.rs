//! The REST interface (axum, under `/api/v1`; OpenAPI 3.1 at `/openapi.json`, generated
//! from the handlers by utoipa): robots and banks as immutable revisions guarded by
//! ETag/If-Match, the derived model and placement of a robot, server-side simulations,
//! runs with their samples,
//! estimates, events, cycle analysis, CSV export and comparison; `/healthz`, `/readyz`
//! and `/metrics`. Every error, extractor rejections included, is problem+json.

mod audit;
pub mod auth;
mod configs;
mod derived;
mod health;
mod replays;
mod runs;
mod series;
mod simulations;
mod tokens;
pub mod views;

use axum::Json;
use axum::extract::{DefaultBodyLimit, State};
use axum::http::{StatusCode, header};
use axum::response::IntoResponse;
use utoipa::OpenApi;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::error::ServiceError;
use crate::service::AppState;

#[derive(OpenApi)]
#[openapi(info(
    title = "flexstate",
    description = "Flexible-state estimation, payload identification and vibration-damping control for flexible robots. Live runs stream over gRPC (flexstate.v1.EstimationService); this API configures robots and banks and reads run history."
))]
struct ApiDoc;

/// The router with its OpenAPI document.
pub fn router(state: AppState) -> axum::Router {
    let limit = state.limits.max_body_bytes;
    let (router, api) = OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(healthz))
        .routes(routes!(readyz))
        .routes(routes!(metrics))
        .routes(routes!(configs::create_robot, configs::list_robots))
        .routes(routes!(
            configs::get_robot,
            configs::update_robot,
            configs::delete_robot
        ))
        .routes(routes!(configs::robot_model))
        .routes(routes!(configs::robot_placement))
        .routes(routes!(health::robot_health_report))
        .routes(routes!(configs::create_bank, configs::list_banks))
        .routes(routes!(
            configs::get_bank,
            configs::update_bank,
            configs::delete_bank
        ))
        .routes(routes!(simulations::simulate))
        .routes(routes!(runs::list_runs))
        .routes(routes!(runs::compare_runs))
        .routes(routes!(runs::get_run))
        .routes(routes!(replays::create_replay, replays::list_replays))
        .routes(routes!(replays::get_replay, replays::cancel_replay))
        .routes(routes!(replays::compare_replays))
        .routes(routes!(replays::run_tuning))
        .routes(routes!(runs::run_samples))
        .routes(routes!(runs::run_estimates))
        .routes(routes!(runs::run_events))
        .routes(routes!(runs::run_cycles))
        .routes(routes!(runs::run_csv))
        .routes(routes!(series::run_series))
        .routes(routes!(series::run_live))
        .routes(routes!(derived::robot_along_link))
        .routes(routes!(derived::bank_design))
        .routes(routes!(tokens::create_token, tokens::list_tokens))
        .routes(routes!(tokens::revoke_token))
        .routes(routes!(audit::audit))
        .with_state(state.clone())
        .split_for_parts();
    let doc = document_errors(api).to_pretty_json().unwrap_or_default();
    router
        .route(
            "/openapi.json",
            axum::routing::get(move || async move {
                ([(header::CONTENT_TYPE, "application/json")], doc.clone())
            }),
        )
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            auth::require_token,
        ))
        .merge(crate::web::router().with_state(state.clone()).layer(
            axum::middleware::from_fn_with_state(state, auth::require_login),
        ))
        .layer(DefaultBodyLimit::max(limit))
        .layer(axum::middleware::from_fn(uri_limit))
        .layer(tower_http::catch_panic::CatchPanicLayer::custom(panicked))
        .layer(tower_http::trace::TraceLayer::new_for_http())
}

/// What a connection in one of the HTTP listener's health slots (`listen::HEALTH_SLOTS`)
/// is served when every other slot is taken: `/healthz` and `/readyz`, and a 503 naming
/// why for anything else.
pub fn health_router(state: AppState) -> axum::Router {
    axum::Router::new()
        .route("/healthz", axum::routing::get(healthz))
        .route("/readyz", axum::routing::get(readyz))
        .fallback(|| async {
            ServiceError::Unavailable(
                "every connection slot of this server is taken; only /healthz and /readyz answer now, retry later".into(),
            )
        })
        .with_state(state)
}

/// The error responses of every operation, written once instead of on every handler: each
/// is `application/problem+json` with the `Problem` schema (axum's `Json` would otherwise
/// document them as `application/json`), and each operation lists the ones the shared
/// extractors and layers give: 401 and 403 from the token check (all but the health
/// checks), 429 from the rate limits, 404 for an unknown `{id}`, 422 for a bad query, header or body, 413 for a body
/// over the limit, 414 for a URI over [`MAX_URI_BYTES`] and 503 when the store cannot
/// commit or the server is shutting down or busy.
fn document_errors(mut api: utoipa::openapi::OpenApi) -> utoipa::openapi::OpenApi {
    use utoipa::openapi::path::ParameterIn;
    use utoipa::openapi::{Content, Ref, RefOr, ResponseBuilder};
    for (path, item) in api.paths.paths.iter_mut() {
        let ops = [
            &mut item.get,
            &mut item.put,
            &mut item.post,
            &mut item.delete,
        ];
        for op in ops.into_iter().flatten() {
            let mut implied: Vec<(&str, &str)> = vec![
                ("414", "The request URI is longer than the server accepts"),
                (
                    "503",
                    "Not now: the store cannot commit, the server is shutting down, or every slot for expensive requests is busy (see Retry-After)",
                ),
            ];
            if !matches!(path.as_str(), "/healthz" | "/readyz") {
                implied.push((
                    "401",
                    "Authentication is on and the request has no token, an unknown or a revoked one (see WWW-Authenticate)",
                ));
                implied.push(("403", "The token's role does not cover the request"));
                implied.push((
                    "429",
                    "Over the request rate of the token or the client address (see Retry-After)",
                ));
            }
            if path.contains('{') {
                implied.push(("404", "No such resource"));
            }
            let checked = op
                .parameters
                .iter()
                .flatten()
                .any(|p| !matches!(p, RefOr::T(p) if p.parameter_in == ParameterIn::Path));
            if checked || op.request_body.is_some() {
                implied.push((
                    "422",
                    "A parameter or the body is invalid (the field is named)",
                ));
            }
            if op.request_body.is_some() {
                implied.push(("413", "The body is larger than the server accepts"));
                implied.push((
                    "415",
                    "The body is neither application/json nor application/toml",
                ));
            }
            for (status, description) in implied {
                op.responses
                    .responses
                    .entry(status.to_owned())
                    .or_insert_with(|| {
                        RefOr::T(ResponseBuilder::new().description(description).build())
                    });
            }
            for (status, response) in op.responses.responses.iter_mut() {
                let RefOr::T(r) = response else { continue };
                if r.description.is_empty() {
                    r.description = StatusCode::from_bytes(status.as_bytes())
                        .ok()
                        .and_then(|c| c.canonical_reason())
                        .unwrap_or_default()
                        .to_owned();
                }
                if status.starts_with(['4', '5']) {
                    r.content.clear();
                    r.content.insert(
                        "application/problem+json".to_owned(),
                        RefOr::T(Content::new(Some(Ref::from_schema_name("Problem")))),
                    );
                }
            }
        }
    }
    api
}

/// Largest page a list returns.
pub const MAX_PAGE: u32 = 500;

/// A list's `limit` query value: `default` when absent, 1–[`MAX_PAGE`] when given.
pub(crate) fn page_limit(limit: Option<u32>, default: u32) -> Result<u32, ServiceError> {
    let limit = limit.unwrap_or(default);
    if (1..=MAX_PAGE).contains(&limit) {
        Ok(limit)
    } else {
        Err(ServiceError::invalid(
            "limit",
            format!("{limit}: allowed 1–{MAX_PAGE}"),
        ))
    }
}

/// Longest request URI, bytes. Longer is a 414 problem document; a request head longer
/// than the HTTP listener's buffer (64 KiB) is refused by hyper itself (431, no body).
pub const MAX_URI_BYTES: usize = 8 << 10;

async fn uri_limit(
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    let len = req.uri().path_and_query().map_or(0, |p| p.as_str().len());
    if len <= MAX_URI_BYTES {
        return next.run(req).await;
    }
    crate::error::Problem {
        kind: "about:blank".into(),
        title: "URI Too Long".into(),
        status: 414,
        detail: format!("the request URI is {len} bytes; at most {MAX_URI_BYTES}"),
        field: None,
        grpc_code: "InvalidArgument".into(),
    }
    .into_response()
}

/// A handler's panic (a bug) as a 500 with a correlation id; the panic's message goes to
/// the log only.
fn panicked(panic: Box<dyn std::any::Any + Send + 'static>) -> axum::response::Response {
    let what = panic
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| panic.downcast_ref::<&str>().copied())
        .unwrap_or("a panic without a message");
    ServiceError::Internal(format!("a request handler panicked: {what}")).into_response()
}

async fn not_found(uri: axum::http::Uri) -> ServiceError {
    ServiceError::NotFound {
        what: "path",
        id: uri.path().to_owned(),
    }
}

async fn method_not_allowed(method: axum::http::Method, uri: axum::http::Uri) -> impl IntoResponse {
    crate::error::Problem {
        kind: "about:blank".into(),
        title: "Method Not Allowed".into(),
        status: 405,
        detail: format!("{method} is not allowed on {}", uri.path()),
        field: None,
        grpc_code: "Unimplemented".into(),
    }
}

/// How long `/readyz` waits for the database.
const READY_PROBE: std::time::Duration = std::time::Duration::from_secs(2);

/// Liveness: the process answers.
#[utoipa::path(get, path = "/healthz", responses((status = 200, description = "alive: `{\"status\": \"ok\"}`", body = Object)))]
async fn healthz() -> Json<serde_json::Value> {
    Json(serde_json::json!({"status": "ok"}))
}

/// Readiness: the server is not shutting down, the database answers and has every
/// migration this node knows applied (a newer schema, during a rolling upgrade, is ready).
#[utoipa::path(get, path = "/readyz", responses((status = 200, description = "ready: `{\"status\": \"ready\", \"node\": …, \"database\": …, \"schema\": applied, \"schema_known\": newest this node knows}`", body = Object), (status = 503, body = crate::error::Problem)))]
async fn readyz(State(s): State<AppState>) -> Result<Json<serde_json::Value>, ServiceError> {
    if *s.shutdown.borrow() {
        return Err(ServiceError::Unavailable("shutting down".into()));
    }
    if let crate::store::writer::StoreHealth::Failed { since } = *s.health.borrow() {
        return Err(ServiceError::Unavailable(format!(
            "the store has not committed for {:.1} s (a full or read-only disk, or a database that is down or does not answer?); runs are ended and writes refused until it does (the cause is in the server log)",
            since.elapsed().as_secs_f64()
        )));
    }
    // A database that hangs (a frozen server, a cut network) is as unready as one that
    // refuses: the probe is bounded.
    let versions = tokio::time::timeout(READY_PROBE, s.store.schema_versions()).await;
    let Ok(Ok((applied, known))) = versions else {
        return Err(ServiceError::Unavailable(format!(
            "the database does not answer (within {} s)",
            READY_PROBE.as_secs()
        )));
    };
    if applied < known {
        return Err(ServiceError::Unavailable(format!(
            "the database is at schema {applied}, older than this node's {known}: run `flexstate migrate`"
        )));
    }
    Ok(Json(serde_json::json!({
        "status": "ready",
        "node": s.store.node().node_id.as_ref(),
        "database": s.store.backend().as_str(),
        "schema": applied,
        "schema_known": known,
    })))
}

/// Prometheus metrics.
#[utoipa::path(get, path = "/metrics", responses((status = 200, description = "OpenMetrics text exposition", content_type = "application/openmetrics-text; version=1.0.0; charset=utf-8")))]
async fn metrics(State(s): State<AppState>) -> impl IntoResponse {
    (
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        s.metrics.render(),
    )
}

/// A request body: its text and the format its `Content-Type` names.
pub(crate) struct Document {
    /// The body, UTF-8.
    pub text: String,
    /// JSON (`application/json`, or no Content-Type) or TOML (`application/toml`: the
    /// files the CLI reads).
    pub format: crate::config::Format,
}

impl Document {
    /// Parses the body as a `T` in its format, errors naming the field.
    pub(crate) fn parse<T: serde::de::DeserializeOwned>(&self) -> Result<T, ServiceError> {
        crate::config::parse_document(&self.text, self.format)
            .map_err(|e| ServiceError::config("", e))
    }
}

/// The body in its declared format, with the size limit as problem+json (413), a format
/// other than JSON or TOML as 415 and a body that is not UTF-8 as 422.
pub(crate) fn body(
    headers: &axum::http::HeaderMap,
    b: Result<axum::body::Bytes, axum::extract::rejection::BytesRejection>,
) -> Result<Document, ServiceError> {
    let bytes = b.map_err(|e| {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ServiceError::exhausted("body", "the request body is larger than the server accepts")
        } else {
            ServiceError::invalid("body", e.body_text())
        }
    })?;
    let declared = headers
        .get(header::CONTENT_TYPE)
        .map(|v| String::from_utf8_lossy(v.as_bytes()).into_owned());
    let essence = declared.as_deref().map(|t| {
        t.split(';')
            .next()
            .unwrap_or("")
            .trim()
            .to_ascii_lowercase()
    });
    let format = match essence.as_deref() {
        None | Some("application/json") => crate::config::Format::Json,
        Some("application/toml") => crate::config::Format::Toml,
        Some(_) => {
            return Err(ServiceError::UnsupportedMediaType(
                declared.unwrap_or_default(),
            ));
        }
    };
    let text = String::from_utf8(Vec::from(bytes))
        .map_err(|_| ServiceError::invalid("body", "is not UTF-8"))?;
    Ok(Document { text, format })
}

/// A query string, its errors as problem+json.
pub(crate) fn query<T>(
    q: Result<axum::extract::Query<T>, axum::extract::rejection::QueryRejection>,
) -> Result<T, ServiceError> {
    q.map(|q| q.0)
        .map_err(|e| ServiceError::invalid("query", e.body_text()))
}
