//! `/api/v1/robots` and `/api/v1/banks`: create, list, get, update, delete, as immutable
//! revisions. `ETag: "r<revision>"`; PUT and DELETE need `If-Match` with the latest ETag
//! (428 without it, 412 if someone changed it first). Plus the robot's derived model and
//! placement analysis, computed exactly as the CLI computes them.

use axum::Json;
use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{Extension, Path, Query, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use flexstate_core::analysis::placement::place_source;
use flexstate_core::model::ModelSource;

use super::{Document, body, query};
use crate::auth::Caller;
use crate::config::bank::BankConfig;
use crate::config::{AnyRobot, ModelReport, PlacementOutput, PlacementRequest, parse_any_robot};
use crate::error::{Problem, ServiceError};
use crate::service::AppState;
use crate::store::audit::Actor;
use crate::store::{ConfigKind, ConfigRevision};

/// A stored configuration revision.
#[derive(Debug, Serialize, ToSchema)]
pub struct ConfigDocument {
    /// Id.
    pub id: String,
    /// This revision.
    pub revision: u64,
    /// The latest revision.
    pub latest_revision: u64,
    /// When this revision was made, ms since the Unix epoch.
    pub created_at_ms: i64,
    /// The configuration (a robot description as `flexstate model` reads it, or a bank).
    #[schema(value_type = Object)]
    pub config: serde_json::Value,
}

/// A page of configurations.
#[derive(Debug, Serialize, ToSchema)]
pub struct ConfigPage {
    /// Latest revisions, by id.
    pub items: Vec<ConfigDocument>,
    /// Pass as `after` for the next page (absent on the last).
    pub next_after: Option<String>,
}

/// Query of a create.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct CreateQuery {
    /// Id to create (letters, digits, `-`, `_`; 1–64); default a random one.
    #[param(pattern = "^[A-Za-z0-9_-]{1,64}$")]
    pub id: Option<String>,
}

/// Query of a list.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct ListQuery {
    /// Page size, 1–500 (default 50).
    #[param(minimum = 1, maximum = 500)]
    pub limit: Option<u32>,
    /// Ids after this one.
    pub after: Option<String>,
}

/// Query of a get.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct RevisionQuery {
    /// A revision number (default the latest).
    pub revision: Option<u64>,
}

/// Query of the model view.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct ModelQuery {
    /// Also discretise with a zero-order hold at this rate, Hz: [1, 1e6].
    #[param(minimum = 1.0, maximum = 1e6)]
    pub sample_rate_hz: Option<f64>,
    /// A revision number (default the latest).
    pub revision: Option<u64>,
    /// A modal robot: the parameter value (default its lowest listed value; between two
    /// sets the model is interpolated).
    pub at: Option<f64>,
}

fn document(r: &ConfigRevision) -> Result<ConfigDocument, ServiceError> {
    Ok(ConfigDocument {
        id: r.id.clone(),
        revision: r.revision,
        latest_revision: r.latest_revision,
        created_at_ms: r.created_at_ms,
        config: serde_json::from_str(&r.body)
            .map_err(|e| ServiceError::Internal(format!("stored config {}: {e}", r.id)))?,
    })
}

fn etag(revision: u64) -> HeaderValue {
    HeaderValue::from_str(&format!("\"r{revision}\"")).unwrap_or(HeaderValue::from_static("\"\""))
}

fn with_etag(
    status: StatusCode,
    r: &ConfigRevision,
    location: Option<String>,
) -> Result<Response, ServiceError> {
    let mut resp = (status, Json(document(r)?)).into_response();
    resp.headers_mut().insert(header::ETAG, etag(r.revision));
    if let Some(l) = location
        && let Ok(v) = HeaderValue::from_str(&l)
    {
        resp.headers_mut().insert(header::LOCATION, v);
    }
    Ok(resp)
}

/// The revision an update or delete may replace: the latest, if the `If-Match` list names
/// it or is `*` (RFC 9110 §13.1.1). If-Match compares strongly, so a weak tag never matches;
/// a list that does not name the latest is a 412, one that does not parse a 422.
async fn if_match(
    state: &AppState,
    kind: ConfigKind,
    id: &str,
    headers: &HeaderMap,
) -> Result<u64, ServiceError> {
    let subject = format!("{} '{id}'", kind.as_str());
    let v = headers
        .get(header::IF_MATCH)
        .ok_or_else(|| ServiceError::PreconditionRequired(subject.clone()))?;
    let text = v.to_str().unwrap_or("").trim();
    let any = text == "*";
    let tags = if any {
        Vec::new()
    } else {
        entity_tags(text).ok_or_else(|| {
            ServiceError::invalid(
                "If-Match",
                format!("'{text}' is not a list of entity tags (\"r<revision>\") or *"),
            )
        })?
    };
    let current = state
        .store
        .get_config(kind, id, None)
        .await?
        .latest_revision;
    let named = tags
        .iter()
        .any(|&(weak, opaque)| !weak && revision_of(opaque) == Some(current));
    if any || named {
        Ok(current)
    } else {
        Err(ServiceError::RevisionMismatch {
            subject,
            expected: format!("If-Match: {text}"),
            current,
        })
    }
}

/// The revision of an ETag's opaque part (`r3`).
fn revision_of(opaque: &str) -> Option<u64> {
    opaque.strip_prefix('r')?.parse().ok()
}

/// The `(weak, opaque)` entity tags of a comma-separated `If-Match` list, or `None` if one
/// is not `[W/]"…"`.
fn entity_tags(text: &str) -> Option<Vec<(bool, &str)>> {
    let mut tags = Vec::new();
    let mut rest = text;
    loop {
        rest = rest.trim_start_matches([' ', '\t', ',']);
        if rest.is_empty() {
            return (!tags.is_empty()).then_some(tags);
        }
        let weak = rest.starts_with("W/");
        let quoted = rest.strip_prefix("W/").unwrap_or(rest).strip_prefix('"')?;
        let end = quoted.find('"')?;
        tags.push((weak, &quoted[..end]));
        rest = &quoted[end + 1..];
        if !(rest.is_empty() || rest.starts_with([' ', '\t', ','])) {
            return None;
        }
    }
}

pub(crate) fn check_id(field: &str, id: &str) -> Result<(), ServiceError> {
    if !crate::config::is_valid_id(id) {
        return Err(ServiceError::invalid(
            field,
            format!("'{id}': 1–64 letters, digits, '-' or '_'"),
        ));
    }
    Ok(())
}

/// Validates a body for `kind` with the code a run's `Start` uses, and returns its
/// canonical JSON text: a robot is parsed and its model built (modes, outputs and the
/// zero-order hold at 1 kHz), a bank's spec is checked in everything that does not depend
/// on the robot. What remains for `Start` is whether the two fit each other.
async fn validate(
    kind: ConfigKind,
    doc: &Document,
    state: &AppState,
) -> Result<String, ServiceError> {
    match kind {
        ConfigKind::Robot => {
            let robot =
                parse_any_robot(&doc.text, doc.format).map_err(|e| ServiceError::config("", e))?;
            tokio::task::spawn_blocking(move || {
                let robot = match robot {
                    // Every set of a state-space robot samples at 1 kHz.
                    AnyRobot::StateSpace(r) => {
                        return r.values().into_iter().try_for_each(|v| {
                            r.at(v).and_then(|m| m.discretise(1000.0)).map(|_| ())
                        });
                    }
                    AnyRobot::Link(r) => ModelSource::Link(r),
                    AnyRobot::Modal(r) => ModelSource::Imported(r),
                    AnyRobot::Chain(r) => ModelSource::Chain(r),
                };
                // Every listed set of an imported robot builds (a link has one model).
                let values = match &robot {
                    ModelSource::Link(_) | ModelSource::Chain(_) => vec![None],
                    ModelSource::Imported(r) => r.values().into_iter().map(Some).collect(),
                };
                values
                    .into_iter()
                    .try_for_each(|v| ModelReport::of_source(&robot, v, Some(1000.0)).map(|_| ()))
            })
            .await
            .map_err(|e| ServiceError::Internal(e.to_string()))?
            .map_err(|e| ServiceError::config("", e.into()))?;
            Ok(doc.parse::<serde_json::Value>()?.to_string())
        }
        ConfigKind::Bank => {
            let b: BankConfig = doc.parse()?;
            b.checked_spec(usize::MAX, state.limits.max_models)
                .map_err(|e| ServiceError::config("", e))?;
            serde_json::to_string(&b).map_err(|e| ServiceError::Internal(e.to_string()))
        }
    }
}

async fn create(
    state: AppState,
    kind: ConfigKind,
    q: Result<Query<CreateQuery>, QueryRejection>,
    headers: HeaderMap,
    b: Result<Bytes, BytesRejection>,
    actor: Actor,
) -> Result<Response, ServiceError> {
    let q = query(q)?;
    state.check_writable()?;
    let b = body(&headers, b)?;
    let id =
        q.id.unwrap_or_else(|| uuid::Uuid::new_v4().simple().to_string()[..12].to_owned());
    check_id("id", &id)?;
    let text = validate(kind, &b, &state).await?;
    let r = state.store.create_config(kind, &id, &text, &actor).await?;
    with_etag(
        StatusCode::CREATED,
        &r,
        Some(format!("/api/v1/{}s/{id}", kind.as_str())),
    )
}

async fn list(
    state: AppState,
    kind: ConfigKind,
    q: Result<Query<ListQuery>, QueryRejection>,
) -> Result<Json<ConfigPage>, ServiceError> {
    let q = query(q)?;
    let limit = super::page_limit(q.limit, 50)?;
    let rows = state
        .store
        .list_configs(kind, q.after.as_deref(), limit)
        .await?;
    let items = rows.iter().map(document).collect::<Result<Vec<_>, _>>()?;
    let next_after = (items.len() == limit as usize).then(|| items[items.len() - 1].id.clone());
    Ok(Json(ConfigPage { items, next_after }))
}

async fn get(
    state: AppState,
    kind: ConfigKind,
    id: String,
    q: Result<Query<RevisionQuery>, QueryRejection>,
) -> Result<Response, ServiceError> {
    let q = query(q)?;
    let r = state.store.get_config(kind, &id, q.revision).await?;
    with_etag(StatusCode::OK, &r, None)
}

async fn update(
    state: AppState,
    kind: ConfigKind,
    id: String,
    headers: HeaderMap,
    b: Result<Bytes, BytesRejection>,
    actor: Actor,
) -> Result<Response, ServiceError> {
    state.check_writable()?;
    let b = body(&headers, b)?;
    // A malformed body is a 422 whatever the precondition says.
    let text = validate(kind, &b, &state).await?;
    let expected = if_match(&state, kind, &id, &headers).await?;
    let r = state
        .store
        .update_config(kind, &id, expected, &text, &actor)
        .await?;
    with_etag(StatusCode::OK, &r, None)
}

async fn delete(
    state: AppState,
    kind: ConfigKind,
    id: String,
    headers: HeaderMap,
    actor: Actor,
) -> Result<StatusCode, ServiceError> {
    state.check_writable()?;
    let expected = if_match(&state, kind, &id, &headers).await?;
    state
        .store
        .delete_config(kind, &id, expected, &actor)
        .await?;
    Ok(StatusCode::NO_CONTENT)
}

/// Creates a robot (body: a robot description in JSON, as `flexstate model` reads it).
#[utoipa::path(post, path = "/api/v1/robots", params(CreateQuery), request_body(description = "A robot description, as JSON or as the TOML files the CLI reads: a gantry or rotary link (this schema), or a `kind = \"modal\"`, `\"chain\"` or `\"state_space\"` file (README, \"Robot files\")", content((crate::config::robot::RobotConfig = "application/json"), (crate::config::robot::RobotConfig = "application/toml"))),
    responses((status = 201, body = ConfigDocument), (status = 409, body = Problem), (status = 422, body = Problem), (status = 413, body = Problem)))]
pub async fn create_robot(
    State(s): State<AppState>,
    Extension(caller): Extension<Caller>,
    q: Result<Query<CreateQuery>, QueryRejection>,
    headers: HeaderMap,
    b: Result<Bytes, BytesRejection>,
) -> Result<Response, ServiceError> {
    create(s, ConfigKind::Robot, q, headers, b, caller.audit_actor()).await
}

/// Lists robots (latest revisions), by id.
#[utoipa::path(get, path = "/api/v1/robots", params(ListQuery), responses((status = 200, body = ConfigPage)))]
pub async fn list_robots(
    State(s): State<AppState>,
    q: Result<Query<ListQuery>, QueryRejection>,
) -> Result<Json<ConfigPage>, ServiceError> {
    list(s, ConfigKind::Robot, q).await
}

/// One robot revision.
#[utoipa::path(get, path = "/api/v1/robots/{id}", params(("id" = String, Path), RevisionQuery),
    responses((status = 200, body = ConfigDocument), (status = 404, body = Problem)))]
pub async fn get_robot(
    State(s): State<AppState>,
    Path(id): Path<String>,
    q: Result<Query<RevisionQuery>, QueryRejection>,
) -> Result<Response, ServiceError> {
    get(s, ConfigKind::Robot, id, q).await
}

/// Adds a revision (If-Match: the ETag of the latest).
#[utoipa::path(put, path = "/api/v1/robots/{id}", params(("id" = String, Path), ("If-Match" = String, Header, description = "The ETag of the latest revision, as GET returned it, or `*` for whichever is latest")), request_body(description = "A robot description, as JSON or as the TOML files the CLI reads: a gantry or rotary link (this schema), or a `kind = \"modal\"`, `\"chain\"` or `\"state_space\"` file (README, \"Robot files\")", content((crate::config::robot::RobotConfig = "application/json"), (crate::config::robot::RobotConfig = "application/toml"))),
    responses((status = 200, body = ConfigDocument), (status = 412, body = Problem), (status = 428, body = Problem)))]
pub async fn update_robot(
    State(s): State<AppState>,
    Extension(caller): Extension<Caller>,
    Path(id): Path<String>,
    headers: HeaderMap,
    b: Result<Bytes, BytesRejection>,
) -> Result<Response, ServiceError> {
    update(s, ConfigKind::Robot, id, headers, b, caller.audit_actor()).await
}

/// Deletes a robot (its revisions stay for the runs that used them).
#[utoipa::path(delete, path = "/api/v1/robots/{id}", params(("id" = String, Path), ("If-Match" = String, Header, description = "The ETag of the latest revision, as GET returned it, or `*` for whichever is latest")),
    responses((status = 204), (status = 412, body = Problem), (status = 428, body = Problem)))]
pub async fn delete_robot(
    State(s): State<AppState>,
    Extension(caller): Extension<Caller>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> Result<StatusCode, ServiceError> {
    delete(s, ConfigKind::Robot, id, headers, caller.audit_actor()).await
}

/// The robot's low-order model: the same JSON as `flexstate model --json`.
#[utoipa::path(get, path = "/api/v1/robots/{id}/model", params(("id" = String, Path), ModelQuery),
    responses((status = 200, description = "The model report (`flexstate model --json`)", body = crate::config::model::ModelReport), (status = 404, body = Problem)))]
pub async fn robot_model(
    State(s): State<AppState>,
    Path(id): Path<String>,
    q: Result<Query<ModelQuery>, QueryRejection>,
) -> Result<Json<serde_json::Value>, ServiceError> {
    let q = query(q)?;
    if let Some(r) = q.sample_rate_hz {
        flexstate_core::model::discrete::check_sample_rate(r)
            .map_err(|e| ServiceError::invalid("sample_rate_hz", e.to_string()))?;
    }
    let (_, robot) = s.robot(&id, q.revision).await?;
    check_model_at(&robot, q.at)?;
    let report = tokio::task::spawn_blocking(move || {
        ModelReport::of_source(&robot, q.at, q.sample_rate_hz).map(|(r, _)| r)
    })
    .await
    .map_err(|e| ServiceError::Internal(e.to_string()))?
    .map_err(|e| ServiceError::precondition(format!("robot '{id}'"), e.to_string()))?;
    Ok(Json(
        serde_json::to_value(report).map_err(|e| ServiceError::Internal(e.to_string()))?,
    ))
}

/// Refuses an `at` that is no value of the robot's parameter (422 naming `at`): not a
/// finite number, or outside a modal robot's listed sets. A link or chain robot has no
/// parameter axis and ignores it.
fn check_model_at(robot: &ModelSource, at: Option<f64>) -> Result<(), ServiceError> {
    let Some(at) = at else {
        return Ok(());
    };
    if !at.is_finite() {
        return Err(ServiceError::invalid(
            "at",
            format!("{at} is not a finite number"),
        ));
    }
    if let ModelSource::Imported(r) = robot {
        let values = r.values();
        let (lo, hi) = (values[0], values[values.len() - 1]);
        if !(lo..=hi).contains(&at) {
            return Err(ServiceError::invalid(
                "at",
                format!(
                    "{at} is outside the listed sets of {}: allowed [{lo}, {hi}]",
                    r.spec().parameter
                ),
            ));
        }
    }
    Ok(())
}

/// Sensor placement for the robot: the same request keys and JSON as `flexstate placement
/// --json`.
#[utoipa::path(post, path = "/api/v1/robots/{id}/placement", params(("id" = String, Path)), request_body(description = "The placement request, as JSON or TOML", content((crate::config::placement::PlacementRequest = "application/json"), (crate::config::placement::PlacementRequest = "application/toml"))),
    responses((status = 200, description = "The placement report (`flexstate placement --json`)", body = crate::config::placement::PlacementOutput), (status = 422, body = Problem)))]
pub async fn robot_placement(
    State(s): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    b: Result<Bytes, BytesRejection>,
) -> Result<Json<serde_json::Value>, ServiceError> {
    let request: PlacementRequest = body(&headers, b)?.parse()?;
    let (_, robot) = s.robot(&id, None).await?;
    let spec = request
        .to_spec(&robot)
        .map_err(|e| ServiceError::config("", e))?;
    AppState::check_budget(
        "placement",
        spec.gramian_evaluations(),
        s.limits.max_placement_work,
        "gramian evaluations (population × generations and the dense grids, for each payload)",
        "lower them (or use the CLI)",
    )?;
    let out = s
        .expensive(move |cancel| {
            let (problem, report) = place_source(&robot, None, &spec, cancel)?;
            PlacementOutput::build(
                &robot,
                None,
                &request,
                &spec,
                &problem,
                &report,
                request.sweep_points,
            )
        })
        .await?
        .map_err(|e| ServiceError::invalid("placement", e.to_string()))?;
    Ok(Json(
        serde_json::to_value(out).map_err(|e| ServiceError::Internal(e.to_string()))?,
    ))
}

/// Creates a bank configuration.
#[utoipa::path(post, path = "/api/v1/banks", params(CreateQuery), request_body(description = "A bank configuration, as JSON or TOML", content((BankConfig = "application/json"), (BankConfig = "application/toml"))),
    responses((status = 201, body = ConfigDocument), (status = 409, body = Problem), (status = 422, body = Problem)))]
pub async fn create_bank(
    State(s): State<AppState>,
    Extension(caller): Extension<Caller>,
    q: Result<Query<CreateQuery>, QueryRejection>,
    headers: HeaderMap,
    b: Result<Bytes, BytesRejection>,
) -> Result<Response, ServiceError> {
    create(s, ConfigKind::Bank, q, headers, b, caller.audit_actor()).await
}

/// Lists banks.
#[utoipa::path(get, path = "/api/v1/banks", params(ListQuery), responses((status = 200, body = ConfigPage)))]
pub async fn list_banks(
    State(s): State<AppState>,
    q: Result<Query<ListQuery>, QueryRejection>,
) -> Result<Json<ConfigPage>, ServiceError> {
    list(s, ConfigKind::Bank, q).await
}

/// One bank revision.
#[utoipa::path(get, path = "/api/v1/banks/{id}", params(("id" = String, Path), RevisionQuery),
    responses((status = 200, body = ConfigDocument), (status = 404, body = Problem)))]
pub async fn get_bank(
    State(s): State<AppState>,
    Path(id): Path<String>,
    q: Result<Query<RevisionQuery>, QueryRejection>,
) -> Result<Response, ServiceError> {
    get(s, ConfigKind::Bank, id, q).await
}

/// Adds a bank revision (If-Match required).
#[utoipa::path(put, path = "/api/v1/banks/{id}", params(("id" = String, Path), ("If-Match" = String, Header, description = "The ETag of the latest revision, as GET returned it, or `*` for whichever is latest")), request_body(description = "A bank configuration, as JSON or TOML", content((BankConfig = "application/json"), (BankConfig = "application/toml"))),
    responses((status = 200, body = ConfigDocument), (status = 412, body = Problem), (status = 428, body = Problem)))]
pub async fn update_bank(
    State(s): State<AppState>,
    Extension(caller): Extension<Caller>,
    Path(id): Path<String>,
    headers: HeaderMap,
    b: Result<Bytes, BytesRejection>,
) -> Result<Response, ServiceError> {
    update(s, ConfigKind::Bank, id, headers, b, caller.audit_actor()).await
}

/// Deletes a bank (If-Match required).
#[utoipa::path(delete, path = "/api/v1/banks/{id}", params(("id" = String, Path), ("If-Match" = String, Header, description = "The ETag of the latest revision, as GET returned it, or `*` for whichever is latest")),
    responses((status = 204), (status = 412, body = Problem), (status = 428, body = Problem)))]
pub async fn delete_bank(
    State(s): State<AppState>,
    Extension(caller): Extension<Caller>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> Result<StatusCode, ServiceError> {
    delete(s, ConfigKind::Bank, id, headers, caller.audit_actor()).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn if_match_lists_parse_as_entity_tags() {
        assert_eq!(entity_tags("\"r3\""), Some(vec![(false, "r3")]));
        assert_eq!(
            entity_tags(" W/\"r1\" ,\"a,b\",\t\"r2\""),
            Some(vec![(true, "r1"), (false, "a,b"), (false, "r2")])
        );
        // Not entity tags: unquoted, unterminated, junk after a tag, empty.
        for bad in ["r3", "\"r3", "\"r3\"x", "", " , ", "W/r3"] {
            assert_eq!(entity_tags(bad), None, "{bad:?}");
        }
        assert_eq!(revision_of("r12"), Some(12));
        assert_eq!(revision_of("12"), None);
        assert_eq!(revision_of("r-1"), None);
    }
}
