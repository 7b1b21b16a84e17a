//! `flexstate replay`: a stored run replayed under another bank straight against the
//! database (`service::replay`, the code the server's replays run), with a progress bar on
//! a terminal. Ctrl-C cancels it, and the derived run is removed.
//!
//! It holds the derived run under a node id of its own (`replay-HOST-PID`) with a long
//! lease, renewed by every page's commit, so a server on the same store neither takes
//! the run for its own at start-up nor reaps it while a large bank steps a page.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context as _;

use crate::cli::ReplayArgs;
use crate::config::bank::BankConfig;
use crate::config::{Format, parse_document};
use crate::metrics::Metrics;
use crate::service::replay::{BankChoice, Progress, ReplayContext, ReplayRequest, prepare, run};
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
pub async fn main(args: ReplayArgs) -> anyhow::Result<()> {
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
    let mut settings = ServeSettings {
        max_models: args.max_models,
        ..ServeSettings::default()
    };
    settings.database = args.database.clone();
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
