//! The commands on stored runs, straight against the database (beside a running server or
//! without one), through the code the server's endpoints run:
//! - `flexstate replay` (`service::replay`), with a progress bar on a terminal; Ctrl-C
//!   cancels it, and the derived run is removed. It holds the derived run under a node id
//!   of its own (`replay-HOST-PID`) with a long lease, renewed by every page's commit, so a
//!   server on the same store neither takes the run for its own at start-up nor reaps it
//!   while a large bank steps a page;
//! - `flexstate tune` (`service::tuning`): the tuning report, as text or JSON.
//! - `flexstate health` (`service::health`): a robot's drive health, as text or JSON.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context as _;

use crate::cli::{HealthArgs, ReplayArgs, TuneArgs};
use crate::config::bank::BankConfig;
use crate::config::{Format, parse_document};
use crate::metrics::Metrics;
use crate::service::replay::{BankChoice, Progress, ReplayContext, ReplayRequest, prepare, run};
use crate::service::tuning::{TuningRequest, tuning};
use crate::settings::{ServeSettings, host_name};
use crate::store::lease::NodeLease;
use crate::store::{Durability, Store};

/// The derived run's lease: long enough for the slowest page of the largest bank.
const LEASE: Duration = Duration::from_secs(120);

/// `ID` or `ID@REVISION`.
fn stored_bank(s: &str) -> anyhow::Result<BankChoice> {
    let (id, revision) = match s.split_once('@') {
        Some((id, rev)) => (
            id,
            Some(
                rev.parse::<u64>()
                    .with_context(|| format!("--bank {s}: the revision after @ is a number"))?,
            ),
        ),
        None => (s, None),
    };
    if !crate::config::is_valid_id(id) {
        anyhow::bail!("--bank '{id}': 1–64 letters, digits, '-' or '_'");
    }
    Ok(BankChoice::Stored {
        id: id.to_owned(),
        revision,
    })
}

/// Runs `flexstate replay`; prints the derived run's id on stdout.
pub async fn replay(args: ReplayArgs) -> anyhow::Result<()> {
    let bank = match (&args.bank, &args.bank_file) {
        (Some(b), _) => stored_bank(b)?,
        (None, Some(path)) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("--bank-file {}", path.display()))?;
            let bank: BankConfig = parse_document(&text, Format::from_path(path))
                .map_err(|e| anyhow::anyhow!("--bank-file {}: {e}", path.display()))?;
            BankChoice::Inline(Box::new(bank))
        }
        (None, None) => anyhow::bail!("give --bank ID[@REVISION] or --bank-file FILE"),
    };
    let node = NodeLease {
        node_id: format!("replay-{}-{}", host_name(), std::process::id()).into(),
        period: LEASE,
    };
    let (store, _) = Store::open(&args.database, Durability::Full, node)
        .await
        .map_err(|e| anyhow::anyhow!("database {}: {e}", args.database))?;
    let settings = ServeSettings {
        max_models: args.max_models,
        ..ServeSettings::default()
    };
    let ctx = ReplayContext {
        store,
        limits: Arc::new(settings.limits()?),
        metrics: Arc::new(Metrics::new()),
    };
    let req = ReplayRequest {
        bank,
        robot_revision: args.robot_revision,
        label: args.label.clone(),
    };
    let prepared = prepare(&ctx, &args.run_id, req).await?;
    let derived_id = prepared.derived.id.clone();
    let fs = prepared.source.sample_rate_hz;
    let progress = Arc::new(Progress::default());
    let bar = if args.quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(prepared.source.samples)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} replay [{bar:40}] {human_pos}/{human_len} samples  {per_sec}  ETA {eta}",
        )?
        .progress_chars("=> "),
    );
    let started = Instant::now();
    let work = run(&ctx, prepared, &progress);
    tokio::pin!(work);
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    let result = loop {
        tokio::select! {
            r = &mut work => break r,
            _ = tick.tick() => bar.set_position(progress.done()),
            _ = tokio::signal::ctrl_c() => {
                progress.cancel();
                bar.set_message("cancelling");
            }
        }
    };
    bar.finish_and_clear();
    let finished = result?;
    let took = started.elapsed().as_secs_f64();
    let run_s = finished.samples as f64 / fs;
    eprintln!(
        "replayed run {} as {}: {} samples ({run_s:.1} s of run) in {took:.2} s, {:.0}× real time",
        args.run_id,
        finished.id,
        finished.samples,
        run_s / took.max(1e-9)
    );
    println!("{derived_id}");
    Ok(())
}

/// Runs `flexstate tune`: the report on stdout, its suggestions first.
pub async fn tune(args: TuneArgs) -> anyhow::Result<()> {
    let store = Store::connect(&args.database, Durability::Full)
        .await
        .map_err(|e| anyhow::anyhow!("database {}: {e}", args.database))?;
    let settings = ServeSettings {
        max_models: args.max_models,
        ..ServeSettings::default()
    };
    let req = TuningRequest {
        confidence: args.confidence,
        ..TuningRequest::default()
    };
    let report = tuning(&store, &settings.limits()?, &args.run_id, req).await?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    let c = &report.candidate;
    println!(
        "run {}: {} samples judged; most selected candidate {} ({}) for {:.0} % of the run, {} candidates in all",
        report.run_id,
        report.samples,
        c.index,
        c.parameters
            .iter()
            .zip(&c.values)
            .map(|(p, v)| format!("{p} = {v}"))
            .collect::<Vec<_>>()
            .join(", "),
        c.selected_share * 100.0,
        c.candidates_used
    );
    for s in &report.suggestions {
        println!("- {}", s.text);
    }
    println!(
        "\nsensor   NIS (bounds at {:.0} %)        white lags out  noise measured/configured",
        report.confidence * 100.0
    );
    for s in &report.sensors {
        println!(
            "{:<8} {:>7.3} [{:.3}, {:.3}] {:>4}  {:>3}/{:<3}      {}",
            s.id,
            s.nis.mean,
            s.nis.lo,
            s.nis.hi,
            if s.nis.consistent { "ok" } else { "off" },
            s.whiteness.lags_outside,
            s.whiteness.lags,
            s.noise
                .ratio
                .map_or("too few still samples".to_owned(), |r| format!("{r:.2}×"))
        );
    }
    for m in &report.moves {
        println!(
            "move {:>3}: low excitation {:>3.0} % of it, {}",
            m.index + 1,
            m.low_excitation_share * 100.0,
            if m.identified {
                "identified"
            } else {
                "not identified"
            }
        );
    }
    Ok(())
}

/// Runs `flexstate health`: one line per run, then the trend and the warning.
pub async fn health(args: HealthArgs) -> anyhow::Result<()> {
    use crate::service::health::{Figure, identify_missing, robot_health};
    let store = Store::connect(&args.database, Durability::Full)
        .await
        .map_err(|e| anyhow::anyhow!("database {}: {e}", args.database))?;
    if !(args.warning_share > 0.0 && args.warning_share < 1.0) {
        anyhow::bail!("--warning-share: {} is outside (0, 1)", args.warning_share);
    }
    if args.identify_missing {
        let n = identify_missing(&store, &args.robot_id).await?;
        eprintln!("identified {n} run(s) that had no drive-health figures");
    }
    let h = robot_health(&store, &args.robot_id, args.limit, args.warning_share).await?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&h)?);
        return Ok(());
    }
    let fig = Figure::show;
    println!(
        "robot {}: configured belt stiffness {}; warning below {:.0} %",
        h.robot_id,
        h.configured_belt_stiffness_n_m
            .map_or("— (no belt)".to_owned(), |k| format!("{k:.4e} N/m")),
        100.0 * (1.0 - h.warning_share)
    );
    println!(
        "run                               windows  drive Hz          drive ζ             belt stiffness N/m      share"
    );
    for r in &h.runs {
        println!(
            "{:<33} {:>7}  {:<17} {:<19} {:<23} {}{}",
            r.run_id,
            r.windows,
            fig(r.drive_natural_hz, 3),
            fig(r.drive_damping_ratio, 4),
            fig(r.belt_stiffness_n_m, 0),
            r.stiffness_share
                .map_or("—".to_owned(), |s| format!("{:.3}", s)),
            if r.warning { "  WARNING" } else { "" }
        );
        if let Some(note) = &r.note {
            println!("    {note}");
        }
    }
    if let Some(t) = &h.trend {
        println!(
            "trend over {} runs: {:+.4e} ± {:.1e} N/m per 1 000 runs{}",
            t.runs,
            t.belt_stiffness_change_per_1000_runs_n_m.value,
            t.belt_stiffness_change_per_1000_runs_n_m.ci95,
            t.share_change_per_1000_runs
                .map_or(String::new(), |s| format!(
                    " ({:+.2} % ± {:.2} %)",
                    100.0 * s.value,
                    100.0 * s.ci95
                ))
        );
    }
    match &h.warning {
        Some(w) => println!("WARNING: {}", w.message),
        None => println!("no warning"),
    }
    Ok(())
}
