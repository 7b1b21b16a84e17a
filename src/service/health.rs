//! Drive health (issue 20 §4): once a streamed run has finished, in the background, its
//! settle windows are read back and identified (`flexstate_core::analysis::drive_health`: the drive mode's
//! frequency and damping, each beam mode's frequency, and the belt stiffness the drive mode
//! implies), and the figures are stored beside the run (`run_health`).
//! `GET /api/v1/robots/{id}/health` lists them per run, with the trend over the runs and a
//! warning once the stiffness has fallen more than `health_warning_share` below the
//! robot's configured value.
//!
//! A window is a move and its settle window: from the move's first sample to at most
//! [`WINDOW_S`] into its dwell, cut at a pick or drop (the plant changes there), at a
//! reading the bank could not use and at a gap in the seqs. The motion is in it on
//! purpose: under feedback the dwell alone does not tell the plant from the loop
//! (`modal_fit`'s doc has the measurement); the move's setpoint is the excitation. Up to
//! [`MAX_WINDOWS`] windows spread over the run are fitted; each at the payload the bank had
//! identified at its last sample.
//!
//! What it does not do: identify replays (their samples are their source's). Runs that
//! finished before this version have no row until `flexstate health ROBOT
//! --identify-missing` (`identify_missing`) identifies them; the endpoint lists what is
//! stored.

use flexstate_core::analysis::drive_health::{
    Estimate, WindowHealth, combine, identify_window, trend,
};
use flexstate_core::analysis::modal_fit::FitWindow;
use flexstate_core::model::{ModeLabel, ModelSource, Robot};
use serde::{Deserialize, Serialize};

use super::AppState;
use crate::error::ServiceError;
use crate::store::{EventRow, MoveRow, RunRow, Store};

/// Longest part of a dwell fitted, s: FLASHMan's drive mode (23 Hz, ζ 0.03) has decayed
/// by e⁻⁵ within it.
pub const WINDOW_S: f64 = 1.0;
/// Shortest window fitted, s.
pub const MIN_WINDOW_S: f64 = 0.3;
/// Most windows fitted per run, spread evenly over its moves.
pub const MAX_WINDOWS: usize = 8;
/// Runs a health request lists when it does not say.
pub const DEFAULT_RUNS: u64 = 1000;
/// Most runs one health request lists.
pub const MAX_RUNS: u64 = 100_000;

/// A figure and the half-width of its 95 % interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Figure {
    /// The value.
    pub value: f64,
    /// Half-width of the 95 % interval (same unit).
    pub ci95: f64,
}

impl Figure {
    /// `value ± ci95` with `digits` decimals, or a dash for none.
    pub fn show(f: Option<Figure>, digits: usize) -> String {
        f.map_or("—".to_owned(), |f| {
            format!("{:.digits$} ± {:.digits$}", f.value, f.ci95)
        })
    }
}

impl From<Estimate> for Figure {
    fn from(e: Estimate) -> Self {
        Self {
            value: e.value,
            ci95: e.ci95(),
        }
    }
}

/// One beam mode of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct BeamHealth {
    /// `beam_1`, `beam_2`, …
    pub mode: String,
    /// Identified natural frequency, Hz (over windows that may carry different payloads).
    pub natural_hz: Figure,
    /// The model's, at each window's payload and the configured belt, averaged, Hz.
    pub model_hz: f64,
    /// Identified over the model's frequency, window by window.
    pub ratio_to_model: Figure,
    /// Windows that identified this mode.
    pub windows: u32,
}

/// The drive-health figures of one finished run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct RunHealth {
    /// The run.
    pub run_id: String,
    /// The robot revision it ran with.
    pub robot_revision: u64,
    /// When it finished, ms since the Unix epoch.
    pub finished_at_ms: i64,
    /// Settle windows fitted.
    pub windows: u32,
    /// Settle windows left out (too short once cut, or the fit failed).
    pub windows_skipped: u32,
    /// Drive (cart on belt) mode's natural frequency, Hz.
    pub drive_natural_hz: Option<Figure>,
    /// Drive mode's damping ratio.
    pub drive_damping_ratio: Option<Figure>,
    /// Each beam mode the windows identified.
    pub beam_modes: Vec<BeamHealth>,
    /// Belt stiffness the drive mode implies (eq. 105–106 inverted through the model), N/m.
    pub belt_stiffness_n_m: Option<Figure>,
    /// The robot revision's configured belt stiffness, N/m.
    pub configured_belt_stiffness_n_m: Option<f64>,
    /// Identified over configured stiffness.
    pub stiffness_share: Option<f64>,
    /// Mean RMS of the weighted fit residual: near 1 when the noise is as configured and
    /// the plant is the model; well above 1, the model misses something.
    pub fit_residual_scale: Option<f64>,
    /// Why nothing (or not everything) was identified.
    pub note: Option<String>,
    /// Whether this run's stiffness is more than the warning share below the configured
    /// value (set when listed, with the server's share).
    #[serde(default)]
    pub warning: bool,
}

/// Identifies and stores the drive health of `run` (just finished, not a replay) in the
/// background, one run at a time (`AppState::health_identifier`): the client's `Finished`
/// does not wait for it, and runs that finish together do not take every core at once.
pub fn record_later(state: &AppState, run: RunRow, robot: ModelSource) {
    let store = state.store.clone();
    let permits = state.health_identifier.clone();
    tokio::spawn(async move {
        let Ok(_permit) = permits.acquire_owned().await else {
            return;
        };
        record(&store, &run, &robot).await;
    });
}

/// Identifies and stores the drive health of `run` (just finished, not a replay). A run
/// it cannot judge gets a row saying why; a failure to read or store is logged and the run
/// stays finished without one.
pub async fn record(store: &Store, run: &RunRow, robot: &ModelSource) {
    // An imported robot has no drive parameters to identify: no row, nothing to log.
    let ModelSource::Link(robot) = robot else {
        return;
    };
    let health = match identify_run(store, run, robot).await {
        Ok(h) => h,
        Err(e) => {
            tracing::warn!(run_id = %run.id, error = %e, "drive health not identified");
            return;
        }
    };
    let stored = match serde_json::to_value(&health) {
        Ok(json) => {
            store
                .put_run_health(&run.id, &run.robot_id, health.finished_at_ms, &json)
                .await
        }
        Err(e) => Err(crate::store::StoreError::Corrupt(e.to_string())),
    };
    if let Err(e) = stored {
        tracing::warn!(run_id = %run.id, error = %e, "drive health not stored");
    }
}

/// Identifies and stores the drive health of every finished run of `robot_id` that has
/// none yet (`Store::runs_without_health`), each with its own robot revision; how many.
pub async fn identify_missing(store: &Store, robot_id: &str) -> Result<usize, ServiceError> {
    let missing = store.runs_without_health(robot_id).await?;
    for id in &missing {
        let run = store.get_run(id).await?;
        let (_, robot) = super::load_robot(store, &run.robot_id, Some(run.robot_revision)).await?;
        record(store, &run, &robot).await;
    }
    Ok(missing.len())
}

/// One window to fit: its seqs (inclusive) and the payload at its end.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Window {
    from: u64,
    to: u64,
}

/// The windows of a run's moves (see the module doc), at most [`MAX_WINDOWS`].
fn settle_windows(moves: &[MoveRow], events: &[EventRow], last_seq: u64, fs: f64) -> Vec<Window> {
    let longest = (WINDOW_S * fs).round() as u64;
    let shortest = (MIN_WINDOW_S * fs).round() as u64;
    let changes: Vec<u64> = events
        .iter()
        .filter(|e| e.kind == "pick" || e.kind == "drop")
        .map(|e| e.seq)
        .collect();
    let all: Vec<Window> = moves
        .iter()
        .enumerate()
        .filter_map(|(i, m)| {
            let next = moves.get(i + 1).map_or(last_seq + 1, |n| n.start_seq);
            let dwell_end = next.min(m.end_seq.saturating_add(longest));
            // Up to the plant's first change after the move starts (exclusive).
            let end = changes
                .iter()
                .copied()
                .find(|&c| c > m.start_seq && c < dwell_end)
                .unwrap_or(dwell_end);
            (end - m.start_seq >= shortest).then(|| Window {
                from: m.start_seq,
                to: end - 1,
            })
        })
        .collect();
    if all.len() <= MAX_WINDOWS {
        return all;
    }
    (0..MAX_WINDOWS)
        .map(|k| all[k * all.len() / MAX_WINDOWS])
        .collect()
}

/// One window's data, read and cut, ready to fit.
struct WindowData {
    input: Vec<f64>,
    outputs: Vec<Vec<f64>>,
    payload_kg: f64,
}

/// The run's sensors the robot knows, as (layout index, noise standard deviation).
fn channels(run: &RunRow, robot: &ModelSource) -> Vec<(usize, f64)> {
    let band = run.sample_rate_hz / 2.0;
    super::finalize::layout_sensors(run, robot)
        .map(|(i, s)| (i, s.noise_density * band.sqrt()))
        .collect()
}

/// Reads window `w` of `run`, cut at the first unusable reading or seq gap.
async fn read_window(
    store: &Store,
    run: &RunRow,
    robot: &Robot,
    channels: &[(usize, f64)],
    w: Window,
) -> Result<WindowData, ServiceError> {
    let samples = store.samples(run, w.from, w.to).await?;
    let mut input = Vec::with_capacity(samples.len());
    let mut outputs = vec![Vec::with_capacity(samples.len()); channels.len()];
    let mut last = None;
    for s in &samples {
        let contiguous = last.is_none_or(|l: u64| s.seq == l + 1);
        if s.unusable != 0 || !contiguous || !s.drive_position_m.is_finite() {
            break;
        }
        input.push(s.drive_position_m);
        for (out, &(i, _)) in outputs.iter_mut().zip(channels) {
            out.push(s.accelerations_m_s2[i]);
        }
        last = Some(s.seq);
    }
    let end = last.unwrap_or(w.from);
    let payload = store
        .estimates(run, end, end)
        .await?
        .first()
        .map(|e| e.head.payload_kg)
        .filter(|p| p.is_finite())
        .unwrap_or(robot.spec().tip.mass_kg);
    Ok(WindowData {
        input,
        outputs,
        payload_kg: payload,
    })
}

/// Reads `run`'s settle windows and identifies them with `robot`, the revision it ran with
/// (whose belt is the configured stiffness the run is judged against).
pub async fn identify_run(
    store: &Store,
    run: &RunRow,
    robot: &Robot,
) -> Result<RunHealth, ServiceError> {
    let moves = store.moves(&run.id).await?;
    let events = store.events(&run.id).await?;
    let last_seq = run.durable_seq.unwrap_or(0);
    let fs = run.sample_rate_hz;
    let chans = channels(run, &ModelSource::Link(robot.clone()));
    let shortest = (MIN_WINDOW_S * fs).round() as usize;
    let mut data = Vec::new();
    let mut skipped = 0u32;
    for w in settle_windows(&moves, &events, last_seq, fs) {
        let d = read_window(store, run, robot, &chans, w).await?;
        if d.input.len() >= shortest {
            data.push(d);
        } else {
            skipped += 1;
        }
    }
    let configured = belt_stiffness(&ModelSource::Link(robot.clone()));
    let robot = robot.clone();
    let noise: Vec<f64> = chans.iter().map(|c| c.1).collect();
    let fits = tokio::task::spawn_blocking(move || {
        data.iter()
            .map(|d| {
                let window = FitWindow {
                    sample_rate_hz: fs,
                    input: &d.input,
                    outputs: &d.outputs,
                    noise_std: &noise,
                };
                identify_window(&robot, d.payload_kg, &window).map_err(|e| e.to_string())
            })
            .collect::<Vec<_>>()
    })
    .await
    .map_err(|e| ServiceError::Internal(format!("drive health task: {e}")))?;
    Ok(summarise(run, configured, skipped, fits))
}

/// A gantry's configured belt stiffness, N/m.
pub fn belt_stiffness(robot: &ModelSource) -> Option<f64> {
    match robot {
        ModelSource::Link(r) => match r.drive() {
            flexstate_core::model::DriveSpec::Gantry { belt, .. } => Some(belt.stiffness_n_m()),
            flexstate_core::model::DriveSpec::Rotary { .. } => None,
        },
        ModelSource::Imported(_) | ModelSource::Chain(_) => None,
    }
}

/// A run's figures from its windows' fits.
fn summarise(
    run: &RunRow,
    configured: Option<f64>,
    mut skipped: u32,
    fits: Vec<Result<WindowHealth, String>>,
) -> RunHealth {
    let mut first_error = None;
    let windows: Vec<WindowHealth> = fits
        .into_iter()
        .filter_map(|f| {
            f.map_err(|e| {
                skipped += 1;
                first_error.get_or_insert(e);
            })
            .ok()
        })
        .collect();
    let mode = |label: ModeLabel| {
        windows
            .iter()
            .filter_map(move |w| w.modes.iter().find(|m| m.label == label))
    };
    let drive_natural_hz = combine(mode(ModeLabel::Drive).map(|m| Estimate {
        value: m.fit.natural_hz,
        se: m.fit.natural_hz_se,
    }));
    let drive_damping_ratio = combine(mode(ModeLabel::Drive).map(|m| Estimate {
        value: m.fit.damping_ratio,
        se: m.fit.damping_ratio_se,
    }));
    let beam_modes = beam_health(&windows);
    let stiffness = combine(windows.iter().filter_map(|w| w.belt_stiffness_n_m));
    let note = match (&stiffness, first_error) {
        (_, Some(e)) => Some(format!(
            "{skipped} window(s) left out; the first failed fit: {e}"
        )),
        (None, None) if windows.is_empty() => Some(format!(
            "no settle window of at least {MIN_WINDOW_S} s without a pick, a drop, an unusable reading or a gap"
        )),
        (None, None) if configured.is_none() => {
            Some("the robot has no belt: no stiffness to infer".into())
        }
        (None, None) => Some("no window identified the drive mode".into()),
        _ if skipped > 0 => Some(format!(
            "{skipped} window(s) shorter than {MIN_WINDOW_S} s once cut at an unusable reading or a gap"
        )),
        _ => None,
    };
    RunHealth {
        run_id: run.id.clone(),
        robot_revision: run.robot_revision,
        finished_at_ms: run.ended_at_ms.unwrap_or_else(crate::store::now_ms),
        windows: windows.len() as u32,
        windows_skipped: skipped,
        drive_natural_hz: drive_natural_hz.map(Figure::from),
        drive_damping_ratio: drive_damping_ratio.map(Figure::from),
        beam_modes,
        stiffness_share: stiffness.zip(configured).map(|(s, c)| s.value / c),
        belt_stiffness_n_m: stiffness.map(Figure::from),
        configured_belt_stiffness_n_m: configured,
        fit_residual_scale: (!windows.is_empty())
            .then(|| windows.iter().map(|w| w.residual_scale).sum::<f64>() / windows.len() as f64),
        note,
        warning: false,
    }
}

/// Each beam mode over the windows that identified it: the frequency, and its ratio to the
/// model's at each window's payload.
fn beam_health(windows: &[WindowHealth]) -> Vec<BeamHealth> {
    let beams = windows
        .iter()
        .flat_map(|w| w.modes.iter())
        .filter_map(|m| match m.label {
            ModeLabel::Beam(k) => Some(k),
            _ => None,
        })
        .max()
        .unwrap_or(0);
    (1..=beams)
        .filter_map(|k| {
            let ms: Vec<_> = windows
                .iter()
                .filter_map(|w| w.modes.iter().find(|m| m.label == ModeLabel::Beam(k)))
                .collect();
            let hz = combine(ms.iter().map(|m| Estimate {
                value: m.fit.natural_hz,
                se: m.fit.natural_hz_se,
            }))?;
            let ratio = combine(ms.iter().map(|m| Estimate {
                value: m.fit.natural_hz / m.model.natural_hz,
                se: m.fit.natural_hz_se / m.model.natural_hz,
            }))?;
            Some(BeamHealth {
                mode: ModeLabel::Beam(k).key(),
                natural_hz: hz.into(),
                model_hz: ms.iter().map(|m| m.model.natural_hz).sum::<f64>() / ms.len() as f64,
                ratio_to_model: ratio.into(),
                windows: ms.len() as u32,
            })
        })
        .collect()
}

/// The change of the belt stiffness over the listed runs, per 1 000 runs.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct HealthTrend {
    /// Runs with a stiffness figure the line is fitted to.
    pub runs: u32,
    /// Least-squares slope of the stiffness against the run's place in order, per 1 000
    /// runs, N/m.
    pub belt_stiffness_change_per_1000_runs_n_m: Figure,
    /// The same as a share of the current configured stiffness.
    pub share_change_per_1000_runs: Option<Figure>,
}

/// The warning, when the last run's stiffness is more than the share below configured.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct HealthWarning {
    /// The first of the runs, in order, since which every listed run is below the line.
    pub since_run_id: String,
    /// The last run's stiffness over its configured value.
    pub stiffness_share: f64,
    /// In words, with the figures.
    pub message: String,
}

/// `GET /api/v1/robots/{id}/health`.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct RobotHealth {
    /// The robot.
    pub robot_id: String,
    /// Its current revision's configured belt stiffness, N/m (null: no belt).
    pub configured_belt_stiffness_n_m: Option<f64>,
    /// A run warns when its stiffness is more than this share below its configured value
    /// (`health_warning_share`).
    pub warning_share: f64,
    /// The runs, oldest first.
    pub runs: Vec<RunHealth>,
    /// The stiffness trend (three runs with a figure at least).
    pub trend: Option<HealthTrend>,
    /// Present when the last run with a figure warns.
    pub warning: Option<HealthWarning>,
}

/// The health of robot `robot_id` over its last `limit` runs.
pub async fn robot_health(
    store: &Store,
    robot_id: &str,
    limit: u64,
    warning_share: f64,
) -> Result<RobotHealth, ServiceError> {
    if !(1..=MAX_RUNS).contains(&limit) {
        return Err(ServiceError::invalid(
            "limit",
            format!("{limit} is outside 1..={MAX_RUNS}"),
        ));
    }
    let (_, robot) = super::load_robot(store, robot_id, None).await?;
    let mut runs: Vec<RunHealth> = store
        .run_health(robot_id, limit)
        .await?
        .into_iter()
        .map(serde_json::from_value)
        .collect::<Result<_, _>>()
        .map_err(|e| ServiceError::Internal(format!("stored drive health: {e}")))?;
    for r in &mut runs {
        r.warning = r.stiffness_share.is_some_and(|s| s < 1.0 - warning_share);
    }
    let configured = belt_stiffness(&robot);
    let judged: Vec<&RunHealth> = runs
        .iter()
        .filter(|r| r.stiffness_share.is_some())
        .collect();
    let trend = stiffness_trend(&judged, configured);
    let warning = warning_of(&judged, warning_share);
    Ok(RobotHealth {
        robot_id: robot_id.to_owned(),
        configured_belt_stiffness_n_m: configured,
        warning_share,
        runs,
        trend,
        warning,
    })
}

/// The least-squares line of the runs' stiffness in order, per 1 000 runs (three runs with
/// a figure at least), and as a share of `configured`.
fn stiffness_trend(judged: &[&RunHealth], configured: Option<f64>) -> Option<HealthTrend> {
    let stiffness: Vec<f64> = judged
        .iter()
        .filter_map(|r| r.belt_stiffness_n_m.map(|f| f.value))
        .collect();
    let slope = trend(&stiffness)?;
    let per_1000 = Estimate {
        value: 1000.0 * slope.value,
        se: 1000.0 * slope.se,
    };
    Some(HealthTrend {
        runs: stiffness.len() as u32,
        belt_stiffness_change_per_1000_runs_n_m: per_1000.into(),
        share_change_per_1000_runs: configured.map(|c| {
            Figure::from(Estimate {
                value: per_1000.value / c,
                se: per_1000.se / c,
            })
        }),
    })
}

/// The warning when the last judged run warns, naming the first of the unbroken stretch of
/// warning runs it ends.
fn warning_of(judged: &[&RunHealth], warning_share: f64) -> Option<HealthWarning> {
    let last = judged.last().filter(|r| r.warning)?;
    let since = judged.iter().rposition(|r| !r.warning).map_or(0, |i| i + 1);
    let share = last.stiffness_share.unwrap_or(f64::NAN);
    let since_run_id = judged[since].run_id.clone();
    Some(HealthWarning {
        message: format!(
            "belt stiffness {:.4e} N/m is {:.1} % below the configured {:.4e} N/m (warning at {:.1} %), since run {since_run_id}",
            last.belt_stiffness_n_m.map_or(f64::NAN, |f| f.value),
            100.0 * (1.0 - share),
            last.configured_belt_stiffness_n_m.unwrap_or(f64::NAN),
            100.0 * warning_share,
        ),
        since_run_id,
        stiffness_share: share,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mv(start: u64, end: u64) -> MoveRow {
        MoveRow {
            index: 0,
            start_seq: start,
            end_seq: end,
            from_m: 0.0,
            to_m: 0.0,
            motion_time_s: 0.0,
            settle_time_s: None,
            residual_peak_m_s2: 0.0,
            residual_rms_m_s2: 0.0,
            payload_at_end_kg: 0.0,
        }
    }

    fn ev(seq: u64, kind: &str) -> EventRow {
        EventRow {
            seq,
            kind: kind.into(),
            mass_kg: None,
            text: None,
        }
    }

    #[test]
    fn windows_are_moves_and_dwells_cut_at_the_plants_changes() {
        let moves = [mv(0, 1000), mv(4000, 5000), mv(8000, 9000)];
        // A pick 400 samples into the first dwell ends its window; a marker changes
        // nothing; the second window is the move and 1 s of its dwell. The third move's
        // dwell ends with the run, 0.2 s in: its window is the move and those 0.2 s. A
        // drop 0.1 s into the fourth move leaves too short a window.
        let moves = [
            moves[0].clone(),
            moves[1].clone(),
            moves[2].clone(),
            mv(9500, 10_000),
        ];
        let events = [ev(1400, "pick"), ev(5100, "marker"), ev(9600, "drop")];
        let w = settle_windows(&moves, &events, 11_999, 1000.0);
        assert_eq!(
            w,
            [
                Window { from: 0, to: 1399 },
                Window {
                    from: 4000,
                    to: 5999
                },
                Window {
                    from: 8000,
                    to: 9499
                },
            ]
        );
        // A long run: at most MAX_WINDOWS, spread over it.
        let many: Vec<MoveRow> = (0..100).map(|i| mv(i * 4000, i * 4000 + 1000)).collect();
        let w = settle_windows(&many, &[], 400_000, 1000.0);
        assert_eq!(w.len(), MAX_WINDOWS);
        assert_eq!(w[0].from, 0);
        assert!(w[MAX_WINDOWS - 1].from > 80 * 4000);
    }
}
