//! `flexstate` binary: parse the command line, run it, print the result or the error.
//! `serve` and `demo` run on a tokio runtime with tracing; the rest is synchronous.

use std::process::ExitCode;

use clap::Parser;
use flexstate::cli::{Cli, Command};

/// jemalloc, with a background thread that gives freed pages back to the system about a
/// second after they are freed (`.cargo/config.toml` sets its options at build time), so
/// the memory a burst of connections took does not stay with the process. Measured with
/// 1 000 half-open HTTP connections: 26 → 43 → 27 MB resident; glibc's allocator kept it
/// (24 → 41 → 41 MB), mimalloc returned half (42 → 64 → 54 MB).
#[global_allocator]
static ALLOCATOR: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

fn init_tracing(format: &str) {
    init_tracing_at(format, "info");
}

/// Tracing to stderr at `level` unless `RUST_LOG` says otherwise.
fn init_tracing_at(format: &str, level: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(level));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    if format == "json" {
        builder.json().init();
    } else {
        builder.init();
    }
}

/// `flexstate token`: against the database directly (no run is touched).
async fn token(
    action: flexstate::cli::TokenAction,
    database: &flexstate::store::DatabaseUrl,
) -> anyhow::Result<()> {
    use flexstate::cli::TokenAction;
    let store = flexstate::store::Store::connect(database, flexstate::store::Durability::Full)
        .await
        .map_err(|e| anyhow::anyhow!("database {database}: {e}"))?;
    match action {
        TokenAction::Create { name, role } => {
            if !flexstate::config::is_valid_id(&name) {
                anyhow::bail!("--name '{name}': 1–64 letters, digits, '-' or '_'");
            }
            let secret = store
                .create_token(&name, role, &flexstate::store::audit::Actor::cli())
                .await?;
            println!("{secret}");
            eprintln!(
                "token '{name}' ({}) created; its secret above is shown this once",
                role.as_str()
            );
        }
        TokenAction::List => {
            for t in store.tokens().await? {
                println!(
                    "{}\t{}\tcreated {}\tlast used {}",
                    t.name,
                    t.role.as_str(),
                    t.created_at_ms,
                    t.last_used_ms.map_or("never".to_owned(), |t| t.to_string())
                );
            }
        }
        TokenAction::Revoke { name } => {
            store
                .revoke_token(&name, &flexstate::store::audit::Actor::cli())
                .await?;
            eprintln!("token '{name}' revoked");
        }
    }
    Ok(())
}

fn service(command: Command) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    runtime.block_on(async move {
        match command {
            Command::Serve(args) => {
                init_tracing(&args.log_format);
                let settings = args.settings()?;
                let signal = flexstate::app::shutdown_signal()?;
                let app = flexstate::app::App::start(&settings).await?;
                // One line on stdout that scripts (and the tests) read for the ports.
                println!(
                    "flexstate listening grpc={} http={} database={} recovered_runs={}",
                    app.grpc_addr, app.http_addr, settings.database, app.recovered_runs
                );
                app.run_until(signal).await
            }
            Command::Demo(args) => {
                init_tracing(&args.serve.log_format);
                let mut settings = args.serve.settings()?;
                if args.serve.layer.database.is_none() && args.serve.config.is_none() {
                    settings.database = std::path::PathBuf::from("data/demo.db").into();
                }
                flexstate::demo::run(&args, &settings).await
            }
            Command::Token { action, database } => token(action, &database).await,
            Command::Migrate { database } => {
                let store =
                    flexstate::store::Store::connect(&database, flexstate::store::Durability::Full)
                        .await
                        .map_err(|e| anyhow::anyhow!("database {database}: {e}"))?;
                let (applied, _) = store.schema_versions().await?;
                println!("database {database} is at schema {applied}");
                Ok(())
            }
            Command::Loadgen(a) => {
                init_tracing("text");
                if !(a.rate_hz.is_finite()
                    && a.rate_hz > 0.0
                    && a.seconds.is_finite()
                    && a.seconds > 0.0)
                {
                    anyhow::bail!("--rate-hz and --seconds must be positive");
                }
                let report = flexstate::loadgen::run(&flexstate::loadgen::LoadOptions {
                    grpc: a.grpc,
                    http: a.http,
                    robots: a.robots.max(1),
                    batch: a.batch.max(1),
                    rate_hz: a.rate_hz,
                    seconds: a.seconds,
                    server_pid: a.server_pid,
                    bank_json: a.bank,
                    heavy_bank_json: a.heavy_bank,
                    access: a.access,
                })
                .await?;
                println!("{}", serde_json::to_string_pretty(&report)?);
                Ok(())
            }
            Command::EchoServer { addr } => flexstate::loadgen::echo_server(addr).await,
            Command::Replay(args) => {
                // Its own line says what it did; the log only what went wrong.
                init_tracing_at("text", "warn");
                flexstate::cli::runs::replay(args).await
            }
            Command::Tune(args) => {
                init_tracing_at("text", "warn");
                flexstate::cli::runs::tune(args).await
            }
            Command::Health(args) => {
                init_tracing_at("text", "warn");
                flexstate::cli::runs::health(args).await
            }
            _ => Ok(()),
        }
    })
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if matches!(
        cli.command,
        Command::Serve(_)
            | Command::Demo(_)
            | Command::Token { .. }
            | Command::Migrate { .. }
            | Command::Loadgen(_)
            | Command::EchoServer { .. }
            | Command::Replay(_)
            | Command::Tune(_)
            | Command::Health(_)
    ) {
        return match service(cli.command) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("error: {e:#}");
                ExitCode::FAILURE
            }
        };
    }
    match flexstate::cli::run(cli) {
        Ok(out) => {
            print!("{out}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
