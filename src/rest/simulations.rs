//! `POST /api/v1/simulations`: a scenario run server-side, the same as `flexstate simulate
//! --json`, with the scenario's `robot` naming a stored robot (`robot_revision` in the query
//! picks a revision; default the latest).

use axum::Json;
use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{Query, State};
use serde::Deserialize;
use utoipa::IntoParams;

use super::{body, query};
use crate::config::scenario::{ScenarioConfig, SimulationReport, scenario_spec};
use crate::error::{Problem, ServiceError};
use crate::service::AppState;

/// Longest simulation a request may ask for, samples (10 minutes at 1 kHz).
pub const MAX_SIMULATION_SAMPLES: f64 = 600_000.0;

/// Query of a simulation.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct SimulationQuery {
    /// Revision of the scenario's robot (default the latest).
    pub robot_revision: Option<u64>,
}

/// Runs a scenario (the JSON form of a scenario file; `robot` is a stored robot id) and
/// returns the report of `flexstate simulate --json`.
#[utoipa::path(post, path = "/api/v1/simulations", params(SimulationQuery), request_body(description = "A scenario, as JSON or as the TOML files the CLI reads (`robot`: a stored robot id)", content((crate::config::scenario::ScenarioConfig = "application/json"), (crate::config::scenario::ScenarioConfig = "application/toml"))),
    responses((status = 200, description = "The simulation report (`flexstate simulate --json`)", body = crate::config::scenario::SimulationReport), (status = 404, body = Problem), (status = 422, body = Problem), (status = 413, body = Problem)))]
pub async fn simulate(
    State(s): State<AppState>,
    q: Result<Query<SimulationQuery>, QueryRejection>,
    headers: axum::http::HeaderMap,
    b: Result<Bytes, BytesRejection>,
) -> Result<Json<serde_json::Value>, ServiceError> {
    let q = query(q)?;
    let c: ScenarioConfig = body(&headers, b)?.parse()?;
    let (_, robot) = s.robot(&c.robot, q.robot_revision).await?;
    let spec = scenario_spec(&c, &robot.into()).map_err(|e| ServiceError::config("", e))?;
    let samples = spec.motion.duration_s() * spec.sample_rate_hz;
    if !(samples.is_finite() && samples <= MAX_SIMULATION_SAMPLES) {
        return Err(ServiceError::exhausted(
            "motion",
            format!(
                "{samples:.0} samples; a request simulates at most {MAX_SIMULATION_SAMPLES:.0} (use the CLI for longer runs)"
            ),
        ));
    }
    // The server's model cap holds here as at a run's Start, and the work (samples ×
    // models) is bounded before anything is built.
    for (i, e) in spec.estimators.iter().enumerate() {
        s.limits
            .check_models(&format!("estimators[{i}].bank.candidates"), e.models())?;
    }
    let models: usize = spec.estimators.iter().map(|e| e.models()).sum();
    AppState::check_budget(
        "scenario",
        samples * models as f64,
        s.limits.max_simulation_work,
        &format!("model-steps ({samples:.0} samples × {models} models)"),
        "shorten the motion or use fewer candidates (or the CLI)",
    )?;
    let report = s
        .expensive(move |cancel| {
            flexstate_core::sim::scenario::run_cancellable(&spec, cancel)
                .map(|r| SimulationReport::new(&c, &spec, &r))
        })
        .await?
        .map_err(|e| ServiceError::invalid("scenario", e.to_string()))?;
    Ok(Json(
        serde_json::to_value(report).map_err(|e| ServiceError::Internal(e.to_string()))?,
    ))
}
