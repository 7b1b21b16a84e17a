//! `/api/v1/runs/{id}/replays`: replay a stored run under another bank (stored or inline)
//! and robot revision, follow its progress, cancel it (`service::replay_jobs`). A replay's
//! id is its derived run's id: the finished replay is an ordinary run under
//! `/api/v1/runs/{replay_id}`, with `source_run_id` naming its source.

use axum::Json;
use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{Path, Query, State};
use axum::http::{StatusCode, header};
use axum::response::IntoResponse;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::{body, query};
use crate::config::bank::BankConfig;
use crate::error::{Problem, ServiceError};
use crate::service::AppState;
use crate::service::compare::{ReplayComparison, compare};
use crate::service::replay::{BankChoice, ReplayRequest};
use crate::service::replay_jobs::ReplayView;
use crate::service::setup::MAX_LABEL_BYTES;
use crate::service::tuning::{TuningReport, TuningRequest, tuning};
use crate::store::RunFilter;

/// What to replay a run under: a stored bank (`bank_id`, optionally `bank_revision`) or an
/// inline one (`bank`), not both.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ReplayBody {
    /// A stored bank configuration.
    pub bank_id: Option<String>,
    /// Its revision (default: the latest).
    pub bank_revision: Option<u64>,
    /// A bank given here instead (kept with the derived run).
    pub bank: Option<BankConfig>,
    /// The robot revision (default: the one the run ran with); its sensors must be the
    /// run's layout.
    pub robot_revision: Option<u64>,
    /// The derived run's label (default "replay of RUN").
    pub label: Option<String>,
}

/// The replays of a run.
#[derive(Debug, Serialize, ToSchema)]
pub struct ReplayPage {
    /// Oldest first.
    pub items: Vec<ReplayView>,
}

impl ReplayBody {
    fn request(self) -> Result<ReplayRequest, ServiceError> {
        let bank = match (self.bank_id, self.bank) {
            (Some(id), None) => {
                if !crate::config::is_valid_id(&id) {
                    return Err(ServiceError::invalid(
                        "bank_id",
                        "1–64 letters, digits, '-' or '_'",
                    ));
                }
                BankChoice::Stored {
                    id,
                    revision: self.bank_revision,
                }
            }
            (None, Some(bank)) => {
                if self.bank_revision.is_some() {
                    return Err(ServiceError::invalid(
                        "bank_revision",
                        "names a revision of a stored bank; an inline bank has none",
                    ));
                }
                BankChoice::Inline(Box::new(bank))
            }
            (Some(_), Some(_)) => {
                return Err(ServiceError::invalid(
                    "bank",
                    "give either bank_id (a stored bank) or bank (inline), not both",
                ));
            }
            (None, None) => {
                return Err(ServiceError::invalid(
                    "bank_id",
                    "is required (or an inline bank in `bank`)",
                ));
            }
        };
        if let Some(l) = &self.label
            && l.len() > MAX_LABEL_BYTES
        {
            return Err(ServiceError::invalid(
                "label",
                format!("{} bytes; at most {MAX_LABEL_BYTES}", l.len()),
            ));
        }
        Ok(ReplayRequest {
            bank,
            robot_revision: self.robot_revision,
            label: self.label,
        })
    }
}

/// Replays a stored run (finished or interrupted) under another bank, off the live path:
/// 202 with the replay to follow (`Location`). Refused: a run that does not exist (404),
/// one still open or itself a replay, a robot revision with other sensors, a bank that
/// does not fit the robot (409), a bank over the model cap or a full queue (413).
#[utoipa::path(post, path = "/api/v1/runs/{id}/replays", params(("id" = String, Path)), request_body = ReplayBody,
    responses((status = 202, body = ReplayView), (status = 404, body = Problem), (status = 409, body = Problem), (status = 413, body = Problem), (status = 422, body = Problem)))]
pub async fn create_replay(
    State(s): State<AppState>,
    Path(id): Path<String>,
    headers: axum::http::HeaderMap,
    b: Result<Bytes, BytesRejection>,
) -> Result<impl IntoResponse, ServiceError> {
    s.check_writable()?;
    let req: ReplayBody = body(&headers, b)?.parse()?;
    let job = s.replays.submit(&id, req.request()?).await?;
    let location = format!("/api/v1/runs/{id}/replays/{}", job.id);
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, location)],
        Json(job.view()),
    ))
}

/// The replays of a run: those this server runs or remembers, and the finished ones in
/// the store.
#[utoipa::path(get, path = "/api/v1/runs/{id}/replays", params(("id" = String, Path)), responses((status = 200, body = ReplayPage), (status = 404, body = Problem)))]
pub async fn list_replays(
    State(s): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<ReplayPage>, ServiceError> {
    s.store.get_run(&id).await?;
    let mut items: Vec<ReplayView> = s.replays.of_source(&id).iter().map(|j| j.view()).collect();
    let stored = s
        .store
        .list_runs(&RunFilter {
            source_run_id: Some(id.clone()),
            limit: 500,
            ..RunFilter::default()
        })
        .await?;
    for r in stored.iter().rev() {
        if !items.iter().any(|j| j.id == r.id) {
            items.push(ReplayView::of_stored(r));
        }
    }
    Ok(Json(ReplayPage { items }))
}

async fn find(s: &AppState, id: &str, replay_id: &str) -> Result<ReplayView, ServiceError> {
    if let Some(j) = s.replays.get(id, replay_id) {
        return Ok(j.view());
    }
    let not_found = || ServiceError::NotFound {
        what: "replay",
        id: replay_id.to_owned(),
    };
    match s.store.get_run(replay_id).await {
        Ok(r) if r.source_run_id.as_deref() == Some(id) => Ok(ReplayView::of_stored(&r)),
        Ok(_) | Err(crate::store::StoreError::NotFound { .. }) => Err(not_found()),
        Err(e) => Err(e.into()),
    }
}

/// One replay: its status, samples done of the total and the time left.
#[utoipa::path(get, path = "/api/v1/runs/{id}/replays/{replay_id}", params(("id" = String, Path), ("replay_id" = String, Path)), responses((status = 200, body = ReplayView), (status = 404, body = Problem)))]
pub async fn get_replay(
    State(s): State<AppState>,
    Path((id, replay_id)): Path<(String, String)>,
) -> Result<Json<ReplayView>, ServiceError> {
    Ok(Json(find(&s, &id, &replay_id).await?))
}

/// Cancels a queued or running replay: it stops at its next page (10 000 samples) and its
/// derived run is removed. 202 with its state; 409 for one that has ended.
#[utoipa::path(delete, path = "/api/v1/runs/{id}/replays/{replay_id}", params(("id" = String, Path), ("replay_id" = String, Path)), responses((status = 202, body = ReplayView), (status = 404, body = Problem), (status = 409, body = Problem)))]
pub async fn cancel_replay(
    State(s): State<AppState>,
    Path((id, replay_id)): Path<(String, String)>,
) -> Result<impl IntoResponse, ServiceError> {
    let Some(job) = s.replays.get(&id, &replay_id) else {
        let found = find(&s, &id, &replay_id).await?;
        return Err(ServiceError::precondition(
            format!("replay {replay_id}"),
            format!(
                "is {}; only a replay this server is running can be cancelled",
                found.status.as_str()
            ),
        ));
    };
    let v = job.view();
    if v.status.ended() {
        return Err(ServiceError::precondition(
            format!("replay {replay_id}"),
            "has ended; there is nothing to cancel",
        ));
    }
    job.progress.cancel();
    Ok((StatusCode::ACCEPTED, Json(job.view())))
}

/// Which replays to compare, and when payloads count as diverged.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct CompareReplaysQuery {
    /// Comma-separated replay ids (default: every finished replay of the run).
    pub replays: Option<String>,
    /// Payload estimates this far apart count as diverged, kg (default 0.01).
    #[param(minimum = 0.0)]
    pub payload_tolerance_kg: Option<f64>,
}

/// A run and its finished replays side by side: per move the payload each bank had
/// identified and the residual vibration under each bank's command (measured for the run,
/// predicted through the model for a replay, whose command never drove the plant), and
/// where each replay's payload estimate diverged from the run's.
#[utoipa::path(get, path = "/api/v1/runs/{id}/compare", params(("id" = String, Path), CompareReplaysQuery),
    responses((status = 200, body = ReplayComparison), (status = 404, body = Problem), (status = 409, body = Problem), (status = 422, body = Problem), (status = 503, body = Problem)))]
pub async fn compare_replays(
    State(s): State<AppState>,
    Path(id): Path<String>,
    q: Result<Query<CompareReplaysQuery>, QueryRejection>,
) -> Result<Json<ReplayComparison>, ServiceError> {
    let q = query(q)?;
    let tol = q.payload_tolerance_kg.unwrap_or(0.01);
    if !(tol.is_finite() && tol >= 0.0) {
        return Err(ServiceError::invalid(
            "payload_tolerance_kg",
            "must be finite and ≥ 0",
        ));
    }
    let only: Option<Vec<String>> = q.replays.map(|r| {
        r.split(',')
            .map(|x| x.trim().to_owned())
            .filter(|x| !x.is_empty())
            .collect()
    });
    let _permit = s.expensive_permit()?;
    Ok(Json(
        compare(&s.store, &s.limits, &id, only.as_deref(), tol).await?,
    ))
}

/// The tuning report's parameters.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct TuningQuery {
    /// Confidence of the χ² bounds and the whiteness band (default 0.95).
    #[param(exclusive_minimum = 0.5, maximum = 0.9999)]
    pub confidence: Option<f64>,
    /// NIS window, s (default 1).
    #[param(minimum = 0.01, maximum = 3600.0)]
    pub window_s: Option<f64>,
    /// Autocorrelation lags tested (default 20).
    #[param(minimum = 1, maximum = 1000)]
    pub lags: Option<usize>,
}

/// Are the run's noise settings honest? Its most selected candidate's Kalman filter over
/// the stored samples: per sensor the normalised innovation squared against its χ² bounds,
/// the innovation's whiteness and the noise measured where the robot is still against the
/// configured; per move whether the bank was excited enough; what to change.
#[utoipa::path(get, path = "/api/v1/runs/{id}/tuning", params(("id" = String, Path), TuningQuery),
    responses((status = 200, body = TuningReport), (status = 404, body = Problem), (status = 409, body = Problem), (status = 422, body = Problem), (status = 503, body = Problem)))]
pub async fn run_tuning(
    State(s): State<AppState>,
    Path(id): Path<String>,
    q: Result<Query<TuningQuery>, QueryRejection>,
) -> Result<Json<TuningReport>, ServiceError> {
    let q = query(q)?;
    let d = TuningRequest::default();
    let req = TuningRequest {
        confidence: q.confidence.unwrap_or(d.confidence),
        window_s: q.window_s.unwrap_or(d.window_s),
        lags: q.lags.unwrap_or(d.lags),
    };
    let _permit = s.expensive_permit()?;
    Ok(Json(tuning(&s.store, &s.limits, &id, req).await?))
}
