//! A throwaway PostgreSQL cluster for the tests and benchmarks: `initdb` into a temporary
//! directory, a server on a free loopback port with its socket in that directory, stopped
//! and deleted when the last handle goes. No test depends on a server someone left
//! running, and nothing is downloaded: the binaries are the Debian `postgresql` package's
//! (in its versioned `lib/postgresql/N/bin`, which is not on PATH), or `initdb` on PATH.
//! `initdb` and `postgres` refuse to run as root, so as root both run as the `postgres`
//! user that package creates.
//!
//! Not for production: authentication is `trust` on loopback.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Mutex, Weak};

use super::DatabaseUrl;

/// Why a cluster could not be started.
#[derive(Debug, thiserror::Error)]
pub enum PgClusterError {
    /// No PostgreSQL server binaries on this machine.
    #[error(
        "PostgreSQL server binaries not found (no /usr/lib/postgresql/*/bin/initdb, no initdb on PATH): install the Debian package `postgresql` (apt-get install postgresql)"
    )]
    NotInstalled,
    /// A step failed.
    #[error("{step}: {detail}")]
    Step {
        /// `initdb`, `pg_ctl start`, ….
        step: &'static str,
        /// Its output.
        detail: String,
    },
}

/// A running throwaway cluster.
#[derive(Debug)]
pub struct PgCluster {
    dir: PathBuf,
    bin: PathBuf,
    port: u16,
    as_postgres: bool,
    fsync: bool,
    databases: AtomicU32,
}

fn bin_dir() -> Option<PathBuf> {
    let mut found: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let v = e.file_name().to_str()?.parse::<u32>().ok()?;
            let bin = e.path().join("bin");
            bin.join("initdb").exists().then_some((v, bin))
        })
        .collect();
    found.sort();
    if let Some((_, bin)) = found.pop() {
        return Some(bin);
    }
    std::env::var_os("PATH")?
        .to_str()?
        .split(':')
        .map(PathBuf::from)
        .find(|d| d.join("initdb").exists())
}

fn is_root() -> bool {
    Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| o.stdout.trim_ascii() == b"0")
}

fn free_port() -> Result<u16, PgClusterError> {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .map_err(|e| PgClusterError::Step {
            step: "free port",
            detail: e.to_string(),
        })
}

impl PgCluster {
    /// A new cluster. `fsync` off is for tests (a crash of the test machine loses nothing
    /// that matters); benchmarks keep it on.
    pub fn start(fsync: bool) -> Result<Self, PgClusterError> {
        static N: AtomicU32 = AtomicU32::new(0);
        let bin = bin_dir().ok_or(PgClusterError::NotInstalled)?;
        let as_postgres = is_root();
        let dir = std::env::temp_dir().join(format!(
            "flexstate-pg-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        let _ = std::fs::remove_dir_all(&dir);
        // The parent of the cluster's directory is /tmp (writable by the postgres user).
        let mut c = PgCluster {
            dir,
            bin,
            port: 0,
            as_postgres,
            fsync,
            databases: AtomicU32::new(0),
        };
        let dir = c.dir.to_str().unwrap_or_default().to_owned();
        c.run(
            "initdb",
            "initdb",
            &[
                "-D",
                &dir,
                "-U",
                "postgres",
                "--auth=trust",
                "-E",
                "UTF8",
                "--no-sync",
            ],
        )?;
        let mut last = None;
        // A free port can be taken between finding and binding it: try a few.
        for _ in 0..3 {
            c.port = free_port()?;
            match c.start_server() {
                Ok(()) => return Ok(c),
                Err(e) => last = Some(e),
            }
        }
        Err(last.unwrap_or(PgClusterError::NotInstalled))
    }

    /// Starts the server on its port (`pg_ctl start`, waiting until it takes connections).
    pub fn start_server(&self) -> Result<(), PgClusterError> {
        let dir = self.dir.to_str().unwrap_or_default();
        let opts = format!(
            "-p {} -k {dir} -c listen_addresses=127.0.0.1 -c max_connections=400 -c fsync={}",
            self.port,
            if self.fsync { "on" } else { "off" }
        );
        let log = format!("{dir}/server.log");
        self.run(
            "pg_ctl start",
            "pg_ctl",
            &[
                "-D", dir, "-o", &opts, "-l", &log, "-w", "-t", "60", "start",
            ],
        )
    }

    /// Stops the server (`pg_ctl stop -m fast`: every connection is cut), keeping its data
    /// for [`PgCluster::start_server`]: a database restart, for the fault tests.
    pub fn stop_server(&self) -> Result<(), PgClusterError> {
        let dir = self.dir.to_str().unwrap_or_default();
        self.run(
            "pg_ctl stop",
            "pg_ctl",
            &["-D", dir, "-m", "fast", "-w", "stop"],
        )
    }

    /// Sends `signal` (`STOP` freezes the server, `CONT` thaws it) to the postmaster and
    /// every process it started: a database that hangs without closing a connection.
    pub fn signal_server(&self, signal: &str) -> Result<(), PgClusterError> {
        let step = |detail: String| PgClusterError::Step {
            step: "signal the server",
            detail,
        };
        let pid_file = std::fs::read_to_string(self.dir.join("postmaster.pid"))
            .map_err(|e| step(e.to_string()))?;
        let postmaster = pid_file
            .lines()
            .next()
            .unwrap_or_default()
            .trim()
            .to_owned();
        let mut pids = vec![postmaster.clone()];
        for entry in std::fs::read_dir("/proc")
            .map_err(|e| step(e.to_string()))?
            .flatten()
        {
            let stat = std::fs::read_to_string(entry.path().join("stat")).unwrap_or_default();
            // `pid (comm) state ppid …`; comm may hold spaces, so read after its ')'.
            let ppid = stat
                .rsplit_once(')')
                .and_then(|(_, rest)| rest.split_whitespace().nth(1));
            if ppid == Some(postmaster.as_str()) {
                pids.push(entry.file_name().to_string_lossy().into_owned());
            }
        }
        let out = Command::new("kill")
            .arg(format!("-{signal}"))
            .args(&pids)
            .output()
            .map_err(|e| step(e.to_string()))?;
        if out.status.success() {
            Ok(())
        } else {
            Err(step(String::from_utf8_lossy(&out.stderr).into_owned()))
        }
    }

    /// One cluster shared by whoever holds it now (the tests of one binary, which run in
    /// parallel): started on the first call, stopped when the last `Arc` is dropped.
    pub fn shared() -> Result<Arc<Self>, PgClusterError> {
        static SHARED: Mutex<Weak<PgCluster>> = Mutex::new(Weak::new());
        let mut slot = SHARED.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(c) = slot.upgrade() {
            return Ok(c);
        }
        let c = Arc::new(Self::start(false)?);
        *slot = Arc::downgrade(&c);
        Ok(c)
    }

    fn run(&self, step: &'static str, tool: &str, args: &[&str]) -> Result<(), PgClusterError> {
        let exe = self.bin.join(tool);
        let mut cmd = if self.as_postgres {
            let mut c = Command::new("runuser");
            c.args(["-u", "postgres", "--"]).arg(&exe);
            c
        } else {
            Command::new(&exe)
        };
        let out = cmd
            .args(args)
            .current_dir(std::env::temp_dir())
            .stdin(Stdio::null())
            .output()
            .map_err(|e| PgClusterError::Step {
                step,
                detail: format!("{}: {e}", exe.display()),
            })?;
        if out.status.success() {
            return Ok(());
        }
        Err(PgClusterError::Step {
            step,
            detail: format!(
                "{}{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            ),
        })
    }

    /// The port it listens on (127.0.0.1).
    pub fn port(&self) -> u16 {
        self.port
    }

    /// The cluster's directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The URL of database `name` on this cluster.
    pub fn url(&self, name: &str) -> DatabaseUrl {
        DatabaseUrl::Postgres(format!(
            "postgres://postgres@127.0.0.1:{}/{name}",
            self.port
        ))
    }

    /// A new empty database of its own (`flexstate_N`), for one test.
    pub async fn database(&self) -> Result<DatabaseUrl, PgClusterError> {
        use sqlx::Connection;
        let name = format!(
            "flexstate_{}",
            self.databases.fetch_add(1, Ordering::Relaxed)
        );
        super::backend::install_drivers();
        let DatabaseUrl::Postgres(admin) = self.url("postgres") else {
            unreachable!("url() is a PostgreSQL URL")
        };
        let step = |e: sqlx::Error| PgClusterError::Step {
            step: "create database",
            detail: e.to_string(),
        };
        let mut conn = sqlx::AnyConnection::connect(&admin).await.map_err(step)?;
        sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}")))
            .execute(&mut conn)
            .await
            .map_err(step)?;
        let _ = conn.close().await;
        Ok(self.url(&name))
    }
}

impl Drop for PgCluster {
    fn drop(&mut self) {
        // A frozen server would never stop.
        let _ = self.signal_server("CONT");
        let dir = self.dir.to_str().unwrap_or_default().to_owned();
        let _ = self.run(
            "pg_ctl stop",
            "pg_ctl",
            &["-D", &dir, "-m", "immediate", "-w", "stop"],
        );
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}
