//! Shadow banks (issue 20 §2): up to [`MAX_SHADOWS`] more banks a `Start` names, stepping
//! on the run's samples beside its own bank (`machine::lane`). At Start each is loaded
//! and built on the run's robot, and every bank's step is measured on a copy; the Start is
//! refused, with the measured costs, when together they would take more than
//! [`BUDGET_SHARE`] of the sample period (the run steps on one thread: inline on its shard
//! or on one bank worker). Each shadow then gets a run of its own, a derived run whose
//! `source_run_id` names the live run, held by this node like the run, so `compare` lists
//! it as it lists a replay. When the run finishes its shadows finish with it; when it is
//! interrupted they are removed, and a resumed run goes on without them (a replay under
//! their banks gives their estimates of the whole run).
//!
//! Not here: stepping them (the machine) or writing their chunks (the stream's driver).

use std::sync::Arc;
use std::time::{Duration, Instant};

use flexstate_core::estimate::bank::Bank;

use tokio::sync::watch;

use super::AppState;
use super::machine::lane::{BankLane, ShadowLane};
use super::setup::{StartRun, build_bank, check_id, machine_settings};
use super::workers::{OnBlockingPool, SESSION_OVERHEAD_NS};
use crate::config::bank::BankConfig;
use crate::error::ServiceError;
use crate::store::writer::Durable;
use crate::store::{NewRun, RunRow, Store};
use flexstate_core::model::Description;

/// Most shadow banks a run may name.
pub const MAX_SHADOWS: usize = 4;
/// The run's banks together must step within this share of its sample period.
pub const BUDGET_SHARE: f64 = 0.5;
/// Steps timed per bank at Start (after as many to warm up); the median counts.
const MEASURE_STEPS: usize = 64;
/// Longest wait for a shadow's last chunk once the run's own are stored.
const SHADOW_COMMIT_WAIT: Duration = Duration::from_secs(5);

/// A shadow bank named at Start, built and measured, not yet stored.
pub struct PreparedShadow {
    bank_id: String,
    bank_revision: u64,
    config: BankConfig,
    bank: Bank,
}

/// A shadow's run while the live run streams.
#[derive(Debug, Clone)]
pub struct ShadowRun {
    /// Its row as created.
    pub row: RunRow,
    /// Its durable seq, as the writer publishes it.
    pub durable: Arc<watch::Sender<Durable>>,
}

/// The median time of one step of a copy of `bank` (command included when it schedules
/// gains) on a still robot, ns.
fn measure_step_ns(bank: &Bank, sensors: usize) -> f64 {
    let mut bank = bank.clone();
    let mut est = bank.new_estimate();
    let y = vec![0.0; sensors];
    let scheduled = bank.closed_loop_radius().is_some();
    let mut times = Vec::with_capacity(MEASURE_STEPS);
    for k in 0..2 * MEASURE_STEPS {
        let started = Instant::now();
        if bank.step(0.0, &y, &mut est).is_err() {
            return f64::INFINITY;
        }
        if scheduled {
            let _ = bank.command(0.0, &est.weights);
        }
        if k >= MEASURE_STEPS {
            times.push(started.elapsed().as_nanos() as f64);
        }
    }
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

/// Loads, builds and measures the shadow banks `s` names beside the run's `main` bank;
/// refuses too many, a missing or unfitting bank (naming `start.shadow_banks[i]`) and
/// a set that would make the run late.
pub async fn prepare(
    state: &AppState,
    s: &StartRun,
    robot: &Description,
    main: &Bank,
) -> Result<Vec<PreparedShadow>, ServiceError> {
    if s.shadow_banks.is_empty() {
        return Ok(Vec::new());
    }
    if s.shadow_banks.len() > MAX_SHADOWS {
        return Err(ServiceError::invalid(
            "start.shadow_banks",
            format!(
                "{} banks; a run may have at most {MAX_SHADOWS}",
                s.shadow_banks.len()
            ),
        ));
    }
    let mut prepared = Vec::with_capacity(s.shadow_banks.len());
    for (i, (id, revision)) in s.shadow_banks.iter().enumerate() {
        let field = format!("start.shadow_banks[{i}]");
        check_id(&format!("{field}.bank_id"), id)?;
        let (rev, config) = state.bank(id, *revision).await?;
        let bank = build_bank(&state.limits, robot, &config, s.sample_rate_hz)
            .await
            .map_err(|e| match e {
                ServiceError::FailedPrecondition { subject, reason } => {
                    ServiceError::precondition(format!("{field}: {subject}"), reason)
                }
                other => other,
            })?;
        prepared.push(PreparedShadow {
            bank_id: id.clone(),
            bank_revision: rev.revision,
            config,
            bank,
        });
    }
    let banks: Vec<Bank> = std::iter::once(main.clone())
        .chain(prepared.iter().map(|p| p.bank.clone()))
        .collect();
    let sensors = robot.sensor_ids().len();
    let costs = tokio::task::spawn_blocking(move || {
        banks
            .iter()
            .map(|b| measure_step_ns(b, sensors))
            .collect::<Vec<f64>>()
    })
    .await
    .map_err(|e| ServiceError::Internal(e.to_string()))?;
    check_budget(s, &prepared, &costs)?;
    Ok(prepared)
}

/// Refuses the first shadow past which the run's banks (`costs[0]` its own, then the
/// shadows') and its per-sample overhead no longer fit the budget.
fn check_budget(
    s: &StartRun,
    prepared: &[PreparedShadow],
    costs: &[f64],
) -> Result<(), ServiceError> {
    let period_ns = 1e9 / s.sample_rate_hz;
    let budget_ns = BUDGET_SHARE * period_ns;
    let mut total = SESSION_OVERHEAD_NS + costs[0];
    for (i, (p, &ns)) in prepared.iter().zip(&costs[1..]).enumerate() {
        total += ns;
        if total > budget_ns {
            return Err(ServiceError::precondition(
                format!("start.shadow_banks[{i}]"),
                format!(
                    "bank '{}' steps in {:.1} µs per sample (measured at Start); with the run's bank ({:.1} µs), the shadows before it and {:.1} µs of overhead the run would take {:.1} µs of every sample, over its budget of {:.1} µs ({:.0} % of the {:.1} µs sample period at {} Hz): it would make the run late",
                    p.bank_id,
                    ns / 1e3,
                    costs[0] / 1e3,
                    SESSION_OVERHEAD_NS / 1e3,
                    total / 1e3,
                    budget_ns / 1e3,
                    BUDGET_SHARE * 100.0,
                    period_ns / 1e3,
                    s.sample_rate_hz
                ),
            ));
        }
    }
    Ok(())
}

/// Creates each prepared shadow's run beside the live `run` (held by this node) and its
/// machine lane, in order.
pub async fn create(
    state: &AppState,
    run: &RunRow,
    robot: &Description,
    prepared: Vec<PreparedShadow>,
) -> Result<(Vec<ShadowLane>, Vec<ShadowRun>), ServiceError> {
    let mut lanes = Vec::with_capacity(prepared.len());
    let mut runs = Vec::with_capacity(prepared.len());
    for p in prepared {
        let id = uuid::Uuid::new_v4().simple().to_string();
        state
            .store
            .create_run(&NewRun {
                id: id.clone(),
                robot_id: run.robot_id.clone(),
                robot_revision: run.robot_revision,
                bank_id: p.bank_id.clone(),
                bank_revision: p.bank_revision,
                label: format!("shadow of {}", run.id),
                sample_rate_hz: run.sample_rate_hz,
                sensor_layout: run.sensor_layout.clone(),
                joint_count: run.joint_count,
                state_dim: p.bank.new_estimate().state.len(),
                reply_every: run.reply_every,
                source_run_id: Some(run.id.clone()),
                bank_body: None,
                owner: run.owner.clone(),
            })
            .await?;
        let row = state.store.get_run(&id).await?;
        let settings = machine_settings(&row, robot, &p.config, state.limits.chunk_samples);
        let lane = BankLane::new(
            p.bank,
            settings.warmup_samples,
            run.sample_rate_hz,
            Box::new(OnBlockingPool),
        );
        lanes.push(ShadowLane::new(lane, settings.chunk_samples));
        runs.push(ShadowRun {
            row,
            durable: Arc::new(watch::channel(Durable::default()).0),
        });
    }
    Ok((lanes, runs))
}

/// Ends the shadows of a run whose stream ended: with `finished`, each is finished (cycle
/// analysis and summary of its own estimates) once its chunks up to `last_seq` are stored;
/// otherwise, or when one's chunks did not all arrive, it is removed, never left looking
/// whole. Failures are logged: the run's own end does not depend on its shadows.
pub async fn end(
    store: &Store,
    shadows: &[ShadowRun],
    robot: &Description,
    finished: bool,
    last_seq: Option<u64>,
) {
    for sh in shadows {
        let id = sh.row.id.as_str();
        let mut durable = sh.durable.subscribe();
        let complete = finished
            && tokio::time::timeout(
                SHADOW_COMMIT_WAIT,
                durable.wait_for(|d| d.ended() || last_seq.is_none_or(|t| d.seq >= Some(t))),
            )
            .await
            .is_ok_and(|r| r.is_ok_and(|d| !d.ended()));
        let outcome = if complete {
            super::finalize::finish(store, &sh.row, robot)
                .await
                .map(|_| ())
        } else {
            store
                .discard_replay(id, sh.row.lease_epoch)
                .await
                .map(|_| ())
                .map_err(ServiceError::from)
        };
        if let Err(e) = outcome {
            tracing::warn!(shadow = %id, source = ?sh.row.source_run_id, error = %e, "a shadow bank's run did not end cleanly");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_budget_names_the_first_shadow_past_it() {
        let robot =
            crate::config::parse_robot(crate::demo::DEMO_ROBOT_TOML, crate::config::Format::Toml)
                .unwrap();
        let config: BankConfig = serde_json::from_str(r#"{"candidates": "0.3,0.4"}"#).unwrap();
        let spec = config
            .to_spec(robot.sensors().len(), 10, &|f| f.to_owned())
            .unwrap();
        let bank = Bank::new(&robot, spec, 1000.0, 0.0).unwrap();
        let shadow = |id: &str| PreparedShadow {
            bank_id: id.into(),
            bank_revision: 1,
            config: config.clone(),
            bank: bank.clone(),
        };
        let s = StartRun {
            robot_id: "r".into(),
            robot_revision: None,
            bank_id: "b".into(),
            bank_revision: None,
            sample_rate_hz: 1000.0,
            sensor_layout: vec![],
            label: String::new(),
            reply_every: 1,
            shadow_banks: vec![],
        };
        // 1 kHz: a budget of 500 µs; 2 µs overhead + 100 µs of the run's own.
        let prepared = [shadow("a"), shadow("b"), shadow("c")];
        assert!(check_budget(&s, &prepared, &[100e3, 100e3, 100e3, 100e3]).is_ok());
        let e = check_budget(&s, &prepared, &[100e3, 100e3, 350e3, 100e3]).unwrap_err();
        let text = e.to_string();
        assert!(text.starts_with("start.shadow_banks[1]"), "{text}");
        assert!(
            text.contains("'b' steps in 350.0 µs") && text.contains("552.0 µs"),
            "{text}"
        );
        // The measurement is of the bank itself: finite and positive.
        let ns = measure_step_ns(&bank, robot.sensors().len());
        assert!(ns.is_finite() && ns > 0.0, "{ns}");
    }
}
