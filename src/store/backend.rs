//! Which database the store runs on: SQLite (a file, the embedded default) or PostgreSQL
//! (a server several nodes share), both through sqlx's `Any` driver so the store has one
//! body of SQL. What the two dialects spell differently is here, as [`Backend`] methods;
//! everything else in the store is SQL both accept (`$n` parameters, `ON CONFLICT`,
//! `UPDATE … FROM (VALUES …)`, `RETURNING`).
//!
//! Each backend has its own migrations (`migrations/sqlite`, `migrations/postgres`) that
//! produce the same tables, columns and keys. PostgreSQL starts at schema 10, the first it
//! supports; every later migration is added to both folders under one version number.
//!
//! Not here: the SQL of the store's operations (`store/mod.rs` and its modules).

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;
use std::sync::Once;
use std::time::Duration;

use sqlx::any::{AnyConnectOptions, AnyPoolOptions};
use sqlx::migrate::Migrator;
use sqlx::sqlite::SqliteConnectOptions;
use sqlx::{AnyPool, ConnectOptions, Executor};

use super::{Durability, StoreError};

/// The SQLite migrations.
static SQLITE: Migrator = sqlx::migrate!("./migrations/sqlite");
/// The PostgreSQL migrations.
static POSTGRES: Migrator = sqlx::migrate!("./migrations/postgres");

/// Where the store is: `--database` / `FLEXSTATE_DATABASE`. A `postgres://` or
/// `postgresql://` URL is a PostgreSQL database; `sqlite://PATH`, `sqlite:PATH` or a plain
/// path is a SQLite file.
#[derive(Clone, PartialEq, Eq)]
pub enum DatabaseUrl {
    /// A SQLite file (created if missing).
    Sqlite(PathBuf),
    /// A PostgreSQL connection URL (its password is never shown: see `Display`).
    Postgres(String),
}

impl FromStr for DatabaseUrl {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s.starts_with("postgres://") || s.starts_with("postgresql://") {
            url_without_secret(s)?;
            return Ok(Self::Postgres(s.to_owned()));
        }
        if let Some((scheme, _)) = s.split_once("://")
            && scheme != "sqlite"
        {
            return Err(format!(
                "'{scheme}://' is not a database this server runs on: give a postgres:// URL or a SQLite file path"
            ));
        }
        let path = s
            .strip_prefix("sqlite://")
            .or_else(|| s.strip_prefix("sqlite:"))
            .unwrap_or(s);
        if path.is_empty() {
            return Err("an empty path: give the SQLite file, or a postgres:// URL".into());
        }
        Ok(Self::Sqlite(PathBuf::from(path)))
    }
}

/// `url` with its password replaced by `***`; an error when it is not a URL.
fn url_without_secret(url: &str) -> Result<String, String> {
    let (scheme, rest) = url.split_once("://").ok_or("not a URL")?;
    let (authority, tail) = rest.split_at(rest.find(['/', '?']).unwrap_or(rest.len()));
    let shown = match authority.rsplit_once('@') {
        Some((user, host)) => match user.split_once(':') {
            Some((name, _)) => format!("{name}:***@{host}"),
            None => format!("{user}@{host}"),
        },
        None => authority.to_owned(),
    };
    if shown.is_empty() || shown.ends_with('@') {
        return Err(format!("'{scheme}://…' names no host"));
    }
    Ok(format!("{scheme}://{shown}{tail}"))
}

impl fmt::Display for DatabaseUrl {
    /// The path, or the URL without its password (safe for logs and the settings dump).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Sqlite(p) => write!(f, "{}", p.display()),
            Self::Postgres(u) => f.write_str(&url_without_secret(u).unwrap_or_default()),
        }
    }
}

impl fmt::Debug for DatabaseUrl {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "DatabaseUrl({self})")
    }
}

impl serde::Serialize for DatabaseUrl {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for DatabaseUrl {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

impl From<PathBuf> for DatabaseUrl {
    fn from(p: PathBuf) -> Self {
        Self::Sqlite(p)
    }
}

/// The dialect a store speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// SQLite.
    Sqlite,
    /// PostgreSQL.
    Postgres,
}

impl Backend {
    /// `sqlite` or `postgres` (as `/readyz` reports it).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Sqlite => "sqlite",
            Self::Postgres => "postgres",
        }
    }

    /// The smaller of two integer expressions.
    pub(super) fn least(self, a: &str, b: &str) -> String {
        match self {
            Self::Sqlite => format!("min({a}, {b})"),
            Self::Postgres => format!("LEAST({a}, {b})"),
        }
    }

    /// The larger of two integer expressions.
    pub(super) fn greatest(self, a: &str, b: &str) -> String {
        match self {
            Self::Sqlite => format!("max({a}, {b})"),
            Self::Postgres => format!("GREATEST({a}, {b})"),
        }
    }

    /// Whether `haystack` contains `needle` (both SQL expressions).
    pub(super) fn contains(self, haystack: &str, needle: &str) -> String {
        match self {
            Self::Sqlite => format!("instr({haystack}, {needle}) > 0"),
            Self::Postgres => format!("strpos({haystack}, {needle}) > 0"),
        }
    }

    /// The column that orders events as they came.
    pub(super) fn event_order(self) -> &'static str {
        match self {
            Self::Sqlite => "rowid",
            Self::Postgres => "ord",
        }
    }

    /// The database's clock, ms since the Unix epoch: leases are on it, so the nodes'
    /// own clocks never have to agree.
    pub(super) fn now_ms(self) -> &'static str {
        match self {
            Self::Sqlite => "CAST((julianday('now') - 2440587.5) * 86400000 AS INTEGER)",
            Self::Postgres => "CAST(extract(epoch FROM clock_timestamp()) * 1000 AS BIGINT)",
        }
    }

    /// The migrations of this backend.
    pub(super) fn migrator(self) -> &'static Migrator {
        match self {
            Self::Sqlite => &SQLITE,
            Self::Postgres => &POSTGRES,
        }
    }

    /// The newest schema version this build knows.
    pub fn known_version(self) -> i64 {
        self.migrator().iter().map(|m| m.version).max().unwrap_or(0)
    }
}

/// Makes the Any driver know SQLite and PostgreSQL (once per process).
pub(super) fn install_drivers() {
    static DRIVERS: Once = Once::new();
    DRIVERS.call_once(sqlx::any::install_default_drivers);
}

/// PostgreSQL ends a session whose transaction has been idle this long, s: a node paused or
/// hung in the middle of a commit (a frozen VM, a SIGSTOP) would otherwise hold its row
/// locks on `runs` and stall every other node's commits and takeovers for as long as it is
/// stopped (the multi-node test that pauses a node hung once on exactly that). Our
/// transactions send their statements back to back, so 10 s is far beyond a live one's
/// gaps; the paused node finds its connection gone when it wakes, and its retried commit
/// learns it lost the lease.
const IDLE_IN_TRANSACTION_S: u64 = 10;

/// A connected pool and its dialect.
pub(super) async fn connect(
    url: &DatabaseUrl,
    durability: Durability,
) -> Result<(AnyPool, Backend), StoreError> {
    install_drivers();
    match url {
        DatabaseUrl::Sqlite(path) => {
            if let Some(dir) = path.parent()
                && !dir.as_os_str().is_empty()
            {
                std::fs::create_dir_all(dir)
                    .map_err(|e| StoreError::Database(sqlx::Error::Io(e)))?;
            }
            // The Any driver takes SQLite's options from a URL, which carries the file and
            // its mode only; the rest are pragmas on every new connection.
            let url = SqliteConnectOptions::new()
                .filename(path)
                .create_if_missing(true)
                .to_url_lossy();
            let options = AnyConnectOptions::from_str(url.as_str())?;
            let synchronous = match durability {
                Durability::Full => "FULL",
                Durability::Normal => "NORMAL",
            };
            let pool = AnyPoolOptions::new()
                .max_connections(4)
                .after_connect(move |conn, _| {
                    Box::pin(async move {
                        conn.execute(sqlx::AssertSqlSafe(format!(
                            "PRAGMA journal_mode = WAL; PRAGMA synchronous = {synchronous}; \
                             PRAGMA busy_timeout = 5000; PRAGMA foreign_keys = ON;"
                        )))
                        .await?;
                        Ok(())
                    })
                })
                .connect_with(options)
                .await?;
            Ok((pool, Backend::Sqlite))
        }
        DatabaseUrl::Postgres(url) => {
            // Durability is the server's (`synchronous_commit`), not the client's.
            let options = AnyConnectOptions::from_str(url)?;
            let pool = AnyPoolOptions::new()
                .max_connections(16)
                .acquire_timeout(Duration::from_secs(10))
                .after_connect(|conn, _| {
                    Box::pin(async move {
                        conn.execute(sqlx::AssertSqlSafe(format!(
                            "SET idle_in_transaction_session_timeout = '{IDLE_IN_TRANSACTION_S}s'"
                        )))
                        .await?;
                        Ok(())
                    })
                })
                .connect_with(options)
                .await?;
            Ok((pool, Backend::Postgres))
        }
    }
}

/// The newest schema version applied to the database (0: none yet).
pub(super) async fn applied_version(pool: &AnyPool, backend: Backend) -> Result<i64, StoreError> {
    let exists = match backend {
        Backend::Sqlite => {
            "SELECT count(*) FROM sqlite_master WHERE type = 'table' AND name = '_sqlx_migrations'"
        }
        Backend::Postgres => {
            "SELECT count(*) FROM pg_catalog.pg_tables WHERE tablename = '_sqlx_migrations' \
             AND schemaname = current_schema()"
        }
    };
    let n: i64 = sqlx::query_scalar(exists).fetch_one(pool).await?;
    if n == 0 {
        return Ok(0);
    }
    let v: Option<i64> =
        sqlx::query_scalar("SELECT max(version) FROM _sqlx_migrations WHERE success")
            .fetch_one(pool)
            .await?;
    Ok(v.unwrap_or(0))
}

/// Applies the migrations this build has and the database lacks; refuses a database whose
/// schema is newer than this build knows (a newer flexstate migrated it: upgrade this one).
pub(super) async fn migrate(pool: &AnyPool, backend: Backend) -> Result<i64, StoreError> {
    let applied = applied_version(pool, backend).await?;
    let known = backend.known_version();
    if applied > known {
        return Err(StoreError::SchemaTooNew { applied, known });
    }
    backend.migrator().run(pool).await?;
    Ok(known)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_and_paths_select_the_backend() {
        let pg: DatabaseUrl = "postgres://fs:hunter2@db:5432/plant".parse().unwrap();
        assert!(matches!(pg, DatabaseUrl::Postgres(_)));
        assert_eq!(pg.to_string(), "postgres://fs:***@db:5432/plant");
        assert_eq!(
            "postgresql://db/plant?sslmode=require"
                .parse::<DatabaseUrl>()
                .unwrap()
                .to_string(),
            "postgresql://db/plant?sslmode=require"
        );
        for (s, path) in [
            ("data/flexstate.db", "data/flexstate.db"),
            ("sqlite://data/a.db", "data/a.db"),
            ("sqlite:/var/lib/fs.db", "/var/lib/fs.db"),
        ] {
            assert_eq!(
                s.parse::<DatabaseUrl>().unwrap(),
                DatabaseUrl::Sqlite(PathBuf::from(path))
            );
        }
        let e = "mysql://db/plant".parse::<DatabaseUrl>().unwrap_err();
        assert!(e.contains("'mysql://'"), "{e}");
        assert!("postgres://".parse::<DatabaseUrl>().is_err());
        assert!("".parse::<DatabaseUrl>().is_err());
    }
}
