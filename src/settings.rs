//! The server's settings: one field per knob, layered defaults → TOML file (`--config`) →
//! `FLEXSTATE_*` environment variables → flags. The `settings!` list below is the only
//! place a knob is declared: it gives the resolved [`ServeSettings`], the partial
//! [`SettingsLayer`] that the file and the command line each fill (clap reads a flag and
//! its variable, a flag winning), the merge, and the README's settings table
//! ([`ServeSettings::table`], tested against the README). [`ServeSettings::limits`] checks
//! every value once, naming its key and the allowed range.
//!
//! Not here: protocol limits that are part of the wire contract (frame and batch sizes,
//! seq range), which stay constants beside the code they bound.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::auth::ClientIdentity;
use crate::service::Limits;
use crate::store::{DatabaseUrl, Durability, NodeLease};

/// A field's resolved type: `val T` is a `T` with a default, `opt T` an `Option<T>` whose
/// default (None) the code decides at start-up.
macro_rules! resolved_type {
    (val $ty:ty) => { $ty };
    (opt $ty:ty) => { Option<$ty> };
}

/// How a layer's value lands in the resolved field.
macro_rules! resolved_value {
    (val $v:expr) => {
        $v
    };
    (opt $v:expr) => {
        Some($v)
    };
}

macro_rules! settings {
    ($(
        $(#[doc = $doc:literal])*
        $name:ident: $kind:ident $ty:ty = $default:expr, env $env:literal, default $shown:literal
            $(, clap($($extra:tt)*))?;
    )*) => {
        /// Everything `serve` can be told, resolved.
        #[derive(Debug, Clone, PartialEq, Serialize)]
        pub struct ServeSettings {
            $( $(#[doc = $doc])* pub $name: resolved_type!($kind $ty), )*
        }

        impl Default for ServeSettings {
            fn default() -> Self {
                Self { $( $name: $default, )* }
            }
        }

        /// One layer of settings (the TOML file, or the flags with their environment
        /// variables): what it sets, the rest `None`.
        #[derive(Debug, Clone, Default, Deserialize, clap::Args)]
        #[serde(deny_unknown_fields)]
        pub struct SettingsLayer {
            $(
                $(#[doc = $doc])*
                #[arg(long, env = $env, help = help_text(&[$($doc),*], $shown) $(, $($extra)*)?)]
                pub $name: Option<$ty>,
            )*
        }

        impl ServeSettings {
            /// Applies what `layer` sets on top of these settings.
            pub fn apply(&mut self, layer: SettingsLayer) {
                $( if let Some(v) = layer.$name { self.$name = resolved_value!($kind v); } )*
            }

            /// The README's settings table: key (also the file's key), flag, variable,
            /// default, and what it is.
            pub fn table() -> String {
                let mut t = String::from(
                    "| key | flag | env | default | what it is |\n|---|---|---|---|---|\n",
                );
                $(
                    t.push_str(&format!(
                        "| `{}` | `--{}` | `{}` | {} | {} |\n",
                        stringify!($name),
                        stringify!($name).replace('_', "-"),
                        $env,
                        $shown,
                        one_line(&[$($doc),*]),
                    ));
                )*
                t
            }
        }
    };
}

settings! {
    /// The store: a SQLite file (`PATH` or `sqlite://PATH`) or a PostgreSQL URL
    /// (`postgres://USER:PASSWORD@HOST:PORT/DB`) that several nodes share.
    database: val DatabaseUrl = DatabaseUrl::Sqlite(PathBuf::from("data/flexstate.db")),
        env "FLEXSTATE_DATABASE", default "`data/flexstate.db`";
    /// This node's id among the nodes sharing a store (the holder of its runs' leases).
    node_id: opt String = None,
        env "FLEXSTATE_NODE_ID", default "the host name (on PostgreSQL, with the gRPC port)";
    /// How long a node's lease on a run it streams lasts without a commit, s: another node
    /// takes the run over (a client's Resume through it) only once the lease expired.
    lease_s: val f64 = 3.0,
        env "FLEXSTATE_LEASE_S", default "3";
    /// The gRPC listen address (port 0: a free one).
    grpc_addr: val SocketAddr = SocketAddr::from(([127, 0, 0, 1], 50051)),
        env "FLEXSTATE_GRPC_ADDR", default "`127.0.0.1:50051`";
    /// The HTTP listen address (port 0: a free one).
    http_addr: val SocketAddr = SocketAddr::from(([127, 0, 0, 1], 8080)),
        env "FLEXSTATE_HTTP_ADDR", default "`127.0.0.1:8080`";
    /// What an Ack survives: `full` (a process crash and a power loss) or `normal` (a
    /// process crash; the last commits may go on power loss).
    durability: val Durability = Durability::Full,
        env "FLEXSTATE_DURABILITY", default "`full`";
    /// Open runs at once; each shadow bank counts as one more.
    max_runs: val usize = 256,
        env "FLEXSTATE_MAX_RUNS", default "256";
    /// Candidate models per bank.
    max_models: val usize = 20_000,
        env "FLEXSTATE_MAX_MODELS", default "20 000";
    /// A run stream with no frame for this long, s, is ended and its run interrupted.
    idle_timeout_s: val f64 = 30.0,
        env "FLEXSTATE_IDLE_TIMEOUT_S", default "30";
    /// The longest run, s (finalizing reads 32 bytes per sample for the cycle analysis,
    /// about 460 MB for 4 h at 1 kHz).
    max_run_duration_s: val f64 = 4.0 * 3600.0,
        env "FLEXSTATE_MAX_RUN_DURATION_S", default "14 400 (4 h)";
    /// A graceful shutdown's deadline, s; past it open connections are dropped and
    /// attached runs marked interrupted.
    shutdown_deadline_s: val f64 = 10.0,
        env "FLEXSTATE_SHUTDOWN_DEADLINE_S", default "10";
    /// Threads serving gRPC: each owns its connections, their streams and the steps of
    /// their light banks.
    grpc_shards: opt usize = None,
        env "FLEXSTATE_GRPC_SHARDS", default "one per core";
    /// Threads the heavy banks step on.
    bank_workers: opt usize = None,
        env "FLEXSTATE_BANK_WORKERS", default "one per core";
    /// A bank whose step costs more than this, µs (judged from its size, 35 ns per model,
    /// before the first sample, then as measured over 256 samples), steps on the bank
    /// workers, not on its connection's shard.
    heavy_step_us: val f64 = crate::service::workers::HEAVY_STEP_NS / 1e3,
        env "FLEXSTATE_HEAVY_STEP_US", default "50";
    /// How long commits may fail (and are retried), s, before the runs waiting on them end
    /// UNAVAILABLE and new runs and writes are refused.
    store_failure_timeout_s: val f64 = 5.0,
        env "FLEXSTATE_STORE_FAILURE_TIMEOUT_S", default "5";
    /// Samples per stored chunk at most (a chunk is also cut after `flush_after_ms` of
    /// silence, so acks follow a paused client).
    chunk_samples: val usize = 100,
        env "FLEXSTATE_CHUNK_SAMPLES", default "100";
    /// What a paused client sent is committed after this much silence, ms.
    flush_after_ms: val f64 = 50.0,
        env "FLEXSTATE_FLUSH_AFTER_MS", default "50";
    /// Unsent estimates kept for a client that does not read before the oldest are
    /// dropped.
    coalesce_limit: val usize = 2_000,
        env "FLEXSTATE_COALESCE_LIMIT", default "2 000";
    /// Estimates dropped in a row (the client not reading) before its stream ends with
    /// RESOURCE_EXHAUSTED.
    drop_limit: val u64 = 30_000,
        env "FLEXSTATE_DROP_LIMIT", default "30 000";
    /// Open HTTP connections at most (at most half of what the open-file limit leaves
    /// after 256 kept for the database; `serve` raises its soft limit to the hard one).
    max_http_connections: opt usize = None,
        env "FLEXSTATE_MAX_HTTP_CONNECTIONS", default "1024";
    /// Open gRPC connections at most (the same share of the open-file limit).
    max_grpc_connections: opt usize = None,
        env "FLEXSTATE_MAX_GRPC_CONNECTIONS", default "1024";
    /// An HTTP request head must arrive within this, s; an idle keep-alive connection, or
    /// a gRPC connection that sends nothing, is closed after it.
    header_read_timeout_s: val f64 = 10.0,
        env "FLEXSTATE_HEADER_READ_TIMEOUT_S", default "10";
    /// A connection (HTTP/2, gRPC, HTTP/1 keep-alive) with no request or stream open for
    /// this long, s, is closed, however it keeps itself alive (PINGs).
    idle_connection_timeout_s: val f64 = 30.0,
        env "FLEXSTATE_IDLE_CONNECTION_TIMEOUT_S", default "30";
    /// Open connections one client address may hold on each listener (past it a new one
    /// is closed at once), so one host cannot take every slot.
    max_connections_per_address: val usize = 256,
        env "FLEXSTATE_MAX_CONNECTIONS_PER_ADDRESS", default "256";
    /// The largest REST request body, bytes.
    max_body_bytes: val usize = 1 << 20,
        env "FLEXSTATE_MAX_BODY_BYTES", default "1 MiB";
    /// Simulations, placements, replay comparisons and tuning reports computed at once (one more is a 503).
    max_expensive_requests: val usize = 2,
        env "FLEXSTATE_MAX_EXPENSIVE_REQUESTS", default "2";
    /// Replays of stored runs computed at once, each on one core (more wait their turn,
    /// up to 32 queued).
    max_replays: val usize = 1,
        env "FLEXSTATE_MAX_REPLAYS", default "1";
    /// Drive health warns once a run's belt stiffness is more than this share below the
    /// robot's configured value (`GET /api/v1/robots/{id}/health`).
    health_warning_share: val f64 = 0.1,
        env "FLEXSTATE_HEALTH_WARNING_SHARE", default "0.1";
    /// Model-steps (samples × candidate models) one simulation may cost, about half a
    /// minute of a core at the default.
    max_simulation_work: val f64 = 6e8,
        env "FLEXSTATE_MAX_SIMULATION_WORK", default "6e8";
    /// Gramian evaluations one placement may cost (population × generations and the dense
    /// grids, per payload).
    max_placement_work: val f64 = 2e6,
        env "FLEXSTATE_MAX_PLACEMENT_WORK", default "2e6";
    /// Serve on a non-loopback address although the store holds no token: anyone who
    /// reaches the port may then configure robots and banks, stream into runs and read every
    /// run. Without it such a listener refuses to start (create a token first:
    /// `flexstate token create`).
    insecure_no_auth: val bool = false,
        env "FLEXSTATE_INSECURE_NO_AUTH", default "off",
        clap(num_args = 0..=1, default_missing_value = "true");
    /// Serve `/metrics` without a token (for a scraper on the cell network) while
    /// authentication is on.
    open_metrics: val bool = false,
        env "FLEXSTATE_OPEN_METRICS", default "off",
        clap(num_args = 0..=1, default_missing_value = "true");
    /// The server's certificate chain (PEM); with `tls_key`, both listeners speak TLS only.
    /// Re-read when the file changes, open streams keeping their session.
    tls_cert: opt PathBuf = None,
        env "FLEXSTATE_TLS_CERT", default "none (plain TCP)";
    /// The private key of `tls_cert` (PEM: PKCS#8, PKCS#1 or SEC1).
    tls_key: opt PathBuf = None,
        env "FLEXSTATE_TLS_KEY", default "none";
    /// CA certificates (PEM) whose client certificates are asked for and verified (mutual
    /// TLS); a client without one may still send a token.
    tls_client_ca: opt PathBuf = None,
        env "FLEXSTATE_TLS_CLIENT_CA", default "none";
    /// Client-certificate identities, `NAME:ROLE:SUBJECT` (`cell-3:operator:CN=cell-3,O=Plant`):
    /// a verified certificate with that subject acts as a token named NAME with ROLE.
    /// Repeat the flag; `;` separates them in the variable; a list in the file.
    tls_clients: val Vec<ClientIdentity> = Vec::new(),
        env "FLEXSTATE_TLS_CLIENTS", default "none",
        clap(value_delimiter = ';');
    /// Open runs one token (or client certificate) may hold at once; each shadow bank
    /// counts as one more.
    max_runs_per_token: opt usize = None,
        env "FLEXSTATE_MAX_RUNS_PER_TOKEN", default "a quarter of `max_runs`";
    /// REST requests per second one token, and one client address, may make on average
    /// (past it: 429 with `Retry-After`).
    rate_limit_per_s: val f64 = 200.0,
        env "FLEXSTATE_RATE_LIMIT_PER_S", default "200";
    /// REST requests one token or address may make in a burst above the average rate.
    rate_limit_burst: val usize = 400,
        env "FLEXSTATE_RATE_LIMIT_BURST", default "400";
    /// Concurrent streams on one HTTP/2 connection (gRPC runs and REST requests).
    max_streams_per_connection: val usize = 100,
        env "FLEXSTATE_MAX_STREAMS_PER_CONNECTION", default "100";
}

/// A doc comment's lines as one line.
fn one_line(doc: &[&str]) -> String {
    doc.iter().map(|l| l.trim()).collect::<Vec<_>>().join(" ")
}

/// A setting's `--help`: its doc (without the closing full stop) and its default.
fn help_text(doc: &[&str], default: &str) -> String {
    let text = one_line(doc);
    format!("{} (default {default})", text.trim_end_matches('.'))
}

/// Why a setting cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{key} = {value} is out of range: allowed {allowed}")]
pub struct SettingError {
    /// The setting's key.
    pub key: &'static str,
    /// The value given.
    pub value: String,
    /// The allowed range, with its unit.
    pub allowed: String,
}

fn check<T: PartialOrd + std::fmt::Display>(
    key: &'static str,
    v: T,
    ok: impl Fn(&T) -> bool,
    allowed: impl FnOnce() -> String,
) -> Result<T, SettingError> {
    if ok(&v) {
        Ok(v)
    } else {
        Err(SettingError {
            key,
            value: v.to_string(),
            allowed: allowed(),
        })
    }
}

/// `v` in `unit` (`s`, `ms` or `µs`) as a duration in (0, 1e9 s).
fn duration(key: &'static str, v: f64, unit: &'static str) -> Result<Duration, SettingError> {
    let per_s = match unit {
        "ms" => 1e3,
        "µs" => 1e6,
        _ => 1.0,
    };
    let v = check(
        key,
        v,
        |v| v.is_finite() && *v > 0.0 && *v / per_s < 1e9,
        || format!("(0, {:e}) {unit}", 1e9 * per_s),
    )?;
    Ok(Duration::from_secs_f64(v / per_s))
}

/// A count in 1..=`max`.
fn count(key: &'static str, v: usize, max: usize) -> Result<usize, SettingError> {
    check(key, v, |v| (1..=max).contains(v), || format!("1..={max}"))
}

fn work(key: &'static str, v: f64) -> Result<f64, SettingError> {
    check(
        key,
        v,
        |v| v.is_finite() && *v >= 1.0 && *v <= 1e15,
        || "[1, 1e15]".into(),
    )
}

impl SettingsLayer {
    /// The settings the TOML file `text` sets (unknown keys refused).
    pub fn from_toml(text: &str) -> Result<SettingsLayer, toml::de::Error> {
        toml::from_str(text)
    }
}

impl ServeSettings {
    /// The service's limits, every value checked (the key and the allowed range named).
    pub fn limits(&self) -> Result<Limits, SettingError> {
        Ok(Limits {
            max_runs: count("max_runs", self.max_runs, 1 << 20)?,
            max_models: count(
                "max_models",
                self.max_models,
                flexstate_core::estimate::bank::MAX_MODELS,
            )?,
            idle_timeout: duration("idle_timeout_s", self.idle_timeout_s, "s")?,
            max_run_duration: duration("max_run_duration_s", self.max_run_duration_s, "s")?,
            flush_after: duration("flush_after_ms", self.flush_after_ms, "ms")?,
            chunk_samples: count("chunk_samples", self.chunk_samples, 100_000)?,
            coalesce_limit: count("coalesce_limit", self.coalesce_limit, 1 << 40)?,
            drop_limit: check("drop_limit", self.drop_limit, |v| *v >= 1, || "≥ 1".into())?,
            max_body_bytes: count("max_body_bytes", self.max_body_bytes, 1 << 30)?,
            store_failure_timeout: duration(
                "store_failure_timeout_s",
                self.store_failure_timeout_s,
                "s",
            )?,
            max_expensive_requests: count(
                "max_expensive_requests",
                self.max_expensive_requests,
                1 << 16,
            )?,
            max_replays: count("max_replays", self.max_replays, 1 << 10)?,
            health_warning_share: check(
                "health_warning_share",
                self.health_warning_share,
                |v| *v > 0.0 && *v < 1.0,
                || "(0, 1)".into(),
            )?,
            max_simulation_work: work("max_simulation_work", self.max_simulation_work)?,
            max_placement_work: work("max_placement_work", self.max_placement_work)?,
            heavy_step_ns: duration("heavy_step_us", self.heavy_step_us, "µs")?.as_secs_f64() * 1e9,
            max_runs_per_token: count(
                "max_runs_per_token",
                self.max_runs_per_token
                    .unwrap_or((self.max_runs / 4).max(1)),
                self.max_runs,
            )?,
            rate_limit_per_s: check(
                "rate_limit_per_s",
                self.rate_limit_per_s,
                |v| v.is_finite() && *v >= 0.01 && *v <= 1e6,
                || "[0.01, 1e6] per s".into(),
            )?,
            rate_limit_burst: count("rate_limit_burst", self.rate_limit_burst, 1 << 20)?,
            max_streams_per_connection: count(
                "max_streams_per_connection",
                self.max_streams_per_connection,
                1 << 16,
            )?,
        })
    }

    /// TLS for both listeners, if `tls_cert` and `tls_key` are set (both or neither); the
    /// files are read now, so a bad one stops the start-up naming it.
    pub fn tls(&self) -> Result<Option<crate::tls::Tls>, crate::tls::TlsError> {
        match (&self.tls_cert, &self.tls_key) {
            (None, None) => {
                if self.tls_client_ca.is_some() {
                    return Err(crate::tls::TlsError::ClientsWithoutTls("tls_client_ca"));
                }
                if !self.tls_clients.is_empty() {
                    return Err(crate::tls::TlsError::ClientsWithoutTls("tls_clients"));
                }
                Ok(None)
            }
            (Some(_), Some(_)) if !self.tls_clients.is_empty() && self.tls_client_ca.is_none() => {
                Err(crate::tls::TlsError::ClientsWithoutTls(
                    "tls_clients (without tls_client_ca)",
                ))
            }
            (Some(cert), Some(key)) => Ok(Some(crate::tls::Tls::new(
                cert,
                key,
                self.tls_client_ca.as_deref(),
            )?)),
            (Some(_), None) => Err(crate::tls::TlsError::Unpaired("tls_cert")),
            (None, Some(_)) => Err(crate::tls::TlsError::Unpaired("tls_key")),
        }
    }

    /// This node's id and lease period, checked. Without `node_id`, the host name; on
    /// PostgreSQL with the gRPC port (`cell-host:50051`), so two nodes on one host differ.
    pub fn node_lease(&self) -> Result<NodeLease, SettingError> {
        let node_id = match &self.node_id {
            Some(id) => check(
                "node_id",
                id.clone(),
                |v| !v.is_empty() && v.len() <= 128 && v.chars().all(|c| c.is_ascii_graphic()),
                || "1 to 128 printable ASCII characters, no spaces".into(),
            )?,
            None => {
                let host = host_name();
                match self.database {
                    DatabaseUrl::Sqlite(_) => host.to_owned(),
                    // A free port (0) is not known yet: the process id tells nodes apart.
                    DatabaseUrl::Postgres(_) => match self.grpc_addr.port() {
                        0 => format!("{host}:pid{}", std::process::id()),
                        port => format!("{host}:{port}"),
                    },
                }
            }
        };
        let period = check(
            "lease_s",
            self.lease_s,
            |v| (0.2..=600.0).contains(v),
            || "[0.2, 600] s".into(),
        )?;
        Ok(NodeLease {
            node_id: node_id.into(),
            period: Duration::from_secs_f64(period),
        })
    }

    /// The shutdown deadline and the connections' timeouts, checked.
    pub fn timeouts(&self) -> Result<Timeouts, SettingError> {
        Ok(Timeouts {
            shutdown_deadline: duration("shutdown_deadline_s", self.shutdown_deadline_s, "s")?,
            header_read: duration("header_read_timeout_s", self.header_read_timeout_s, "s")?,
            idle_connection: duration(
                "idle_connection_timeout_s",
                self.idle_connection_timeout_s,
                "s",
            )?,
        })
    }

    /// The connections one client address may hold on each listener, checked.
    pub fn max_connections_per_address(&self) -> Result<usize, SettingError> {
        count(
            "max_connections_per_address",
            self.max_connections_per_address,
            1 << 20,
        )
    }
}

/// The timeouts of the process and its connections ([`ServeSettings::timeouts`]).
#[derive(Debug, Clone, Copy)]
pub struct Timeouts {
    /// A graceful shutdown's deadline.
    pub shutdown_deadline: Duration,
    /// A request head (and a TLS handshake, and a gRPC connection's first byte) must
    /// arrive within this.
    pub header_read: Duration,
    /// A connection with no request or stream open this long is closed.
    pub idle_connection: Duration,
}

/// This host's name (`localhost` when it has none): the default node id.
pub fn host_name() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| std::env::var("HOSTNAME"))
        .unwrap_or_default();
    match host.trim() {
        "" => "localhost".to_owned(),
        h => h.to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_readme_has_the_settings_table() {
        let readme = include_str!("../README.md");
        let table = ServeSettings::table();
        assert!(
            readme.contains(&table),
            "the README's settings table is not the settings' own; paste this:\n{table}"
        );
    }

    #[test]
    fn the_defaults_make_valid_limits_and_a_bad_value_names_its_key() {
        assert!(ServeSettings::default().limits().is_ok());
        assert!(ServeSettings::default().timeouts().is_ok());
        for (layer, key) in [
            ("max_runs = 0", "max_runs"),
            ("chunk_samples = 0", "chunk_samples"),
            ("flush_after_ms = -1.0", "flush_after_ms"),
            ("heavy_step_us = 1e300", "heavy_step_us"),
            ("max_placement_work = 0.5", "max_placement_work"),
            ("max_body_bytes = 0", "max_body_bytes"),
            ("drop_limit = 0", "drop_limit"),
        ] {
            let mut s = ServeSettings::default();
            s.apply(SettingsLayer::from_toml(layer).unwrap());
            let e = s.limits().unwrap_err();
            assert_eq!(e.key, key, "{layer}: {e}");
        }
        for (layer, key) in [
            ("lease_s = 0.01", "lease_s"),
            ("node_id = 'a b'", "node_id"),
        ] {
            let mut s = ServeSettings::default();
            s.apply(SettingsLayer::from_toml(layer).unwrap());
            assert_eq!(s.node_lease().unwrap_err().key, key, "{layer}");
        }
        let mut s = ServeSettings::default();
        s.apply(SettingsLayer::from_toml("database = 'postgres://fs:pw@db/plant'").unwrap());
        assert!(matches!(s.database, DatabaseUrl::Postgres(_)));
        assert!(s.node_lease().unwrap().node_id.ends_with(":50051"));
        assert!(
            !ServeSettings::default()
                .node_lease()
                .unwrap()
                .node_id
                .contains(':')
        );
        let mut s = ServeSettings::default();
        s.apply(SettingsLayer::from_toml("shutdown_deadline_s = 0.0").unwrap());
        assert_eq!(s.timeouts().unwrap_err().key, "shutdown_deadline_s");
        assert!(
            SettingsLayer::from_toml("max_run = 3").is_err(),
            "unknown keys are refused"
        );
    }
}
