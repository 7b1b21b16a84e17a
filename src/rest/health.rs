//! `GET /api/v1/robots/{id}/health`: the drive-health figures of a robot's runs, their
//! trend and the warning (`crate::service::health`).

use axum::Json;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use serde::Deserialize;
use utoipa::IntoParams;

use super::query;
use crate::error::{Problem, ServiceError};
use crate::service::AppState;
use crate::service::health::{DEFAULT_RUNS, RobotHealth, robot_health};

/// How many runs.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct HealthQuery {
    /// The robot's last runs listed (default 1000).
    #[param(minimum = 1, maximum = 100000)]
    pub limit: Option<u64>,
}

/// Is the drive wearing? Per finished run (oldest first) the drive mode's frequency and
/// damping and each beam mode's frequency identified from its settle windows, with 95 %
/// intervals, and the belt stiffness they imply; the stiffness trend per 1 000 runs; a
/// warning once the last run's stiffness is more than `health_warning_share` below the
/// configured value.
#[utoipa::path(get, path = "/api/v1/robots/{id}/health", params(("id" = String, Path), HealthQuery),
    responses((status = 200, body = RobotHealth), (status = 404, body = Problem), (status = 422, body = Problem)))]
pub async fn robot_health_report(
    State(s): State<AppState>,
    Path(id): Path<String>,
    q: Result<Query<HealthQuery>, QueryRejection>,
) -> Result<Json<RobotHealth>, ServiceError> {
    let q = query(q)?;
    let limit = q.limit.unwrap_or(DEFAULT_RUNS);
    Ok(Json(
        robot_health(&s.store, &id, limit, s.limits.health_warning_share).await?,
    ))
}
