//! The store: SQLite or PostgreSQL through sqlx ([`backend`]), and all the SQL there is.
//!
//! - Configurations (robots and banks) are immutable revisions; an update adds one
//!   (`configs`).
//! - Runs, their events and moves (`runs`); their sample and estimate chunks, read by seq,
//!   time or page (`chunks`; the layout in [`codec`]).
//! - This file: the errors, the connection and migrations, the helpers the others share.
//! - One [`writer`] task commits every stream's chunks in group transactions; an Ack is
//!   sent only for what it committed.
//!
//! - A run is leased by the node that streams it ([`lease`]): every write into it checks
//!   the lease's epoch in its own transaction.
//!
//! Durability on SQLite: WAL journal, `synchronous = FULL` by default, so a committed
//! (acknowledged) chunk survives a process crash and a power loss; `Durability::Normal`
//! keeps it across a crash of the process but may lose the last commits on power loss. On
//! PostgreSQL a commit is as durable as the server's `synchronous_commit` makes it.
//! Migrations (`migrations/sqlite`, `migrations/postgres`) run at open. At open, the runs
//! this node left `open` are marked `interrupted` with their last durable seq.

pub mod audit;
pub mod backend;
mod chunks;
pub mod codec;
mod configs;
mod fixups;
mod health;
pub mod lease;
pub mod pg_cluster;
mod replays;
mod runs;
#[cfg(test)]
mod shared_tests;
pub mod tokens;
pub mod writer;

use std::time::{SystemTime, UNIX_EPOCH};

use serde::Serialize;
use sqlx::{AnyPool, Row};
use thiserror::Error;

use audit::{Actor, AuditAction, AuditKind};
pub use backend::{Backend, DatabaseUrl};
pub use chunks::Page;
use codec::{EstimateRecord, SampleRecord};
pub use configs::{ConfigKind, ConfigRevision};
pub use lease::{LeaseError, NodeLease};
pub use runs::{EventRow, MoveRow, NewRun, RunFilter, RunRow, RunStatus};

/// What the store can fail with.
#[derive(Debug, Error)]
pub enum StoreError {
    /// No such robot, bank, revision or run.
    #[error("{what} '{id}' not found")]
    NotFound {
        /// `robot`, `bank`, `revision`, `run`.
        what: &'static str,
        /// Its id.
        id: String,
    },
    /// The id is taken.
    #[error("{what} '{id}' already exists")]
    Exists {
        /// `robot` or `bank`.
        what: &'static str,
        /// Its id.
        id: String,
    },
    /// An If-Match precondition did not hold: someone else changed it first.
    #[error("{what} '{id}' is at revision {current}, not {expected}")]
    RevisionMismatch {
        /// `robot` or `bank`.
        what: &'static str,
        /// Its id.
        id: String,
        /// Revision the client expected.
        expected: u64,
        /// Latest revision.
        current: u64,
    },
    /// A stored row does not decode (corruption or a foreign writer).
    #[error("corrupt store row: {0}")]
    Corrupt(String),
    /// The writer task has stopped (shutdown or a failed disk).
    #[error("the store writer is not running")]
    WriterGone,
    /// The database failed.
    #[error("database: {0}")]
    Database(#[from] sqlx::Error),
    /// A migration failed.
    #[error("migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// The database's schema is newer than this build knows.
    #[error(
        "the database is at schema {applied}, newer than this flexstate knows ({known}): run a flexstate at least as new as the one that migrated it"
    )]
    SchemaTooNew {
        /// The newest migration applied.
        applied: i64,
        /// The newest this build has.
        known: i64,
    },
    /// A run's lease is not this node's.
    #[error(transparent)]
    Lease(#[from] LeaseError),
}

/// What an acknowledged commit survives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Durability {
    /// `synchronous = FULL`: a process crash and a power loss.
    #[default]
    Full,
    /// `synchronous = NORMAL`: a process crash; the last commits may go on power loss.
    Normal,
}

impl std::str::FromStr for Durability {
    type Err = String;

    /// `full` or `normal`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "full" => Ok(Durability::Full),
            "normal" => Ok(Durability::Normal),
            other => Err(format!("'{other}': expected full or normal")),
        }
    }
}

/// Most samples one stored chunk holds (the sessions flush before).
pub const MAX_CHUNK_SAMPLES: usize = 1_000;

/// Milliseconds since the Unix epoch.
pub fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

/// Column `c` of a row; a value that does not decode as `T` (a corrupt row, or one a
/// foreign writer left) is `StoreError::Corrupt` naming the column, never a panic.
fn col<'r, T, I>(r: &'r sqlx::any::AnyRow, c: I) -> Result<T, StoreError>
where
    T: sqlx::Decode<'r, sqlx::Any> + sqlx::Type<sqlx::Any>,
    I: sqlx::ColumnIndex<sqlx::any::AnyRow> + std::fmt::Display + Copy,
{
    r.try_get(c)
        .map_err(|e| StoreError::Corrupt(format!("column {c}: {e}")))
}

fn to_u64(v: i64) -> u64 {
    u64::try_from(v).unwrap_or(0)
}

fn seq_i64(v: u64) -> i64 {
    i64::try_from(v).unwrap_or(i64::MAX)
}

/// Fills `t_min_ns`/`t_max_ns` of sample chunks stored before migration 2, a page at a time.
/// A chunk that does not decode gets the widest range, so every time query reads it and
/// reports it corrupt.
async fn fill_chunk_times(pool: &AnyPool) -> Result<(), StoreError> {
    loop {
        let rows = sqlx::query(
            "SELECT c.run_id, c.first_seq, c.data, json_array_length(r.sensor_layout) AS p, r.joint_count AS j \
             FROM sample_chunks c JOIN runs r ON r.id = c.run_id WHERE c.t_min_ns IS NULL LIMIT 1000",
        )
        .fetch_all(pool)
        .await?;
        if rows.is_empty() {
            return Ok(());
        }
        let mut tx = pool.begin().await?;
        for r in &rows {
            let data: Vec<u8> = col(r, "data")?;
            let p: i64 = col(r, "p")?;
            let j: i64 = col(r, "j")?;
            let run_id: String = col(r, "run_id")?;
            let times = usize::try_from(p)
                .ok()
                .zip(usize::try_from(j).ok())
                .and_then(|(sensors, joints)| {
                    codec::t_range_ns(&data, codec::SampleShape { sensors, joints })
                });
            let (lo, hi) = times.unwrap_or_else(|| {
                tracing::warn!(run = %run_id, "sample chunk does not decode");
                (i64::MIN, i64::MAX)
            });
            sqlx::query(
                "UPDATE sample_chunks SET t_min_ns = $1, t_max_ns = $2 WHERE run_id = $3 AND first_seq = $4",
            )
            .bind(lo)
            .bind(hi)
            .bind(run_id)
            .bind(col::<i64, _>(r, "first_seq")?)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
    }
}

/// The store.
#[derive(Debug, Clone)]
pub struct Store {
    pool: AnyPool,
    backend: Backend,
    node: NodeLease,
}

impl Store {
    /// Opens (creating a SQLite file if needed) the database and applies the migrations,
    /// touching no run: what `flexstate token` and `flexstate migrate` use beside running
    /// servers. Refuses a schema newer than this build knows.
    pub async fn connect(url: &DatabaseUrl, durability: Durability) -> Result<Self, StoreError> {
        let (pool, backend) = backend::connect(url, durability).await?;
        backend::migrate(&pool, backend).await?;
        if backend == Backend::Sqlite {
            // Repairs of what older versions stored; PostgreSQL stores started past them.
            fill_chunk_times(&pool).await?;
            fixups::run(&pool).await?;
        }
        Ok(Self {
            pool,
            backend,
            node: NodeLease::default(),
        })
    }

    /// Opens the database for a serving process that is node `node`: as
    /// [`Store::connect`], then marks the runs this node left open (its previous process
    /// crashed) as interrupted; returns how many. Other nodes' runs are theirs until their
    /// leases expire.
    pub async fn open(
        url: &DatabaseUrl,
        durability: Durability,
        node: NodeLease,
    ) -> Result<(Self, u64), StoreError> {
        let mut store = Self::connect(url, durability).await?;
        store.node = node;
        store.discard_my_open_replays().await?;
        let marked = store.interrupt_mine().await?;
        Ok((store, marked))
    }

    /// The pool (the writer shares it).
    pub(crate) fn pool(&self) -> &AnyPool {
        &self.pool
    }

    /// The dialect.
    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// The newest schema version applied to the database, and the newest this build knows.
    pub async fn schema_versions(&self) -> Result<(i64, i64), StoreError> {
        let applied = backend::applied_version(&self.pool, self.backend).await?;
        Ok((applied, self.backend.known_version()))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A fresh store in a temporary directory named for the test, and that directory
    /// (`t.db` in it), for the crate's unit tests.
    pub(crate) async fn temp_store(name: &str) -> (Store, std::path::PathBuf) {
        let dir = std::env::temp_dir().join(format!("flexstate-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (store, _) = Store::open(
            &dir.join("t.db").into(),
            Durability::Normal,
            NodeLease::default(),
        )
        .await
        .unwrap();
        (store, dir)
    }

    /// What keeps a test's store: its SQLite directory (removed on drop) or its share of
    /// the throwaway PostgreSQL cluster.
    pub(crate) enum Keep {
        Dir(std::path::PathBuf),
        Cluster(#[allow(dead_code)] std::sync::Arc<pg_cluster::PgCluster>),
    }

    impl Drop for Keep {
        fn drop(&mut self) {
            if let Keep::Dir(d) = self {
                let _ = std::fs::remove_dir_all(d);
            }
        }
    }

    /// The URL of a fresh, empty database on `backend` for test `name`, and what keeps it.
    pub(crate) async fn test_database(backend: Backend, name: &str) -> (DatabaseUrl, Keep) {
        match backend {
            Backend::Sqlite => {
                let dir =
                    std::env::temp_dir().join(format!("flexstate-{name}-{}", std::process::id()));
                let _ = std::fs::remove_dir_all(&dir);
                (dir.join("t.db").into(), Keep::Dir(dir))
            }
            Backend::Postgres => {
                let cluster = pg_cluster::PgCluster::shared().unwrap_or_else(|e| panic!("{e}"));
                let url = cluster.database().await.unwrap_or_else(|e| panic!("{e}"));
                (url, Keep::Cluster(cluster))
            }
        }
    }

    /// The store at `url` as node `node`, with leases of 300 ms.
    pub(crate) async fn node(url: &DatabaseUrl, node: &str) -> Store {
        let lease = NodeLease {
            node_id: node.into(),
            period: std::time::Duration::from_millis(300),
        };
        Store::open(url, Durability::Normal, lease).await.unwrap().0
    }

    /// Runs `$body` (an async fn of a fresh [`Store`] of node `node-a` and its database's
    /// URL, for opening more nodes on it) as two tests in a module `$name`, `sqlite` and
    /// `postgres`: one test body for both stores.
    macro_rules! on_both_backends {
        ($name:ident, $body:ident) => {
            mod $name {
                use crate::store::Backend;

                async fn on(backend: Backend) {
                    let name = concat!(module_path!(), "-", stringify!($name)).replace("::", "-");
                    let (url, _keep) = crate::store::tests::test_database(backend, &name).await;
                    let store = crate::store::tests::node(&url, "node-a").await;
                    super::$body(store, url).await;
                }

                #[tokio::test]
                async fn sqlite() {
                    on(Backend::Sqlite).await;
                }

                #[tokio::test]
                async fn postgres() {
                    on(Backend::Postgres).await;
                }
            }
        };
    }
    pub(crate) use on_both_backends;

    /// A run of one accelerometer and two states (the writer's and session's tests use it
    /// too).
    pub(crate) fn new_run(id: &str) -> NewRun {
        NewRun {
            id: id.into(),
            robot_id: "robot".into(),
            robot_revision: 1,
            bank_id: "bank".into(),
            bank_revision: 1,
            label: String::new(),
            sample_rate_hz: 1000.0,
            sensor_layout: vec!["tip".into()],
            joint_count: 0,
            state_dim: 2,
            reply_every: 1,
            source_run_id: None,
            bank_body: None,
            owner: None,
        }
    }

    /// A row whose column does not decode (SQLite keeps whatever a foreign writer put
    /// there) is `StoreError::Corrupt` naming the column, not a panic.
    #[tokio::test]
    async fn a_corrupt_row_is_an_error_not_a_panic() {
        let (store, dir) = temp_store("corrupt").await;
        store.create_run(&new_run("r1")).await.unwrap();
        sqlx::query("UPDATE runs SET samples = 'many' WHERE id = 'r1'")
            .execute(store.pool())
            .await
            .unwrap();
        match store.get_run("r1").await {
            Err(StoreError::Corrupt(m)) => assert!(m.contains("samples"), "{m}"),
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            store
                .list_runs(&RunFilter {
                    limit: 10,
                    ..RunFilter::default()
                })
                .await,
            Err(StoreError::Corrupt(_))
        ));
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A chunk an older version stored across a seq jump is split at open, so every sample
    /// and estimate in it is found by seq; chunks without a jump are left as they are.
    #[tokio::test]
    async fn chunks_across_a_seq_jump_are_split_at_open() {
        let (store, dir) = temp_store("fixup").await;
        let path = dir.join("t.db");
        store.create_run(&new_run("r1")).await.unwrap();
        let seqs: Vec<u64> = (1..=50).chain(1_000_000..1_000_050).collect();
        let (mut samples, mut estimates) = (Vec::new(), Vec::new());
        for (k, seq) in seqs.iter().enumerate() {
            codec::put_sample(&mut samples, *seq, k as i64, 0.0, None, &[k as f64], &[]);
            codec::put_estimate(
                &mut estimates,
                &codec::tests::head_at_rest(*seq),
                &[0.0, 0.0],
            );
        }
        let mut next = Vec::new();
        codec::put_sample(&mut next, 2_000_000, 200, 0.0, None, &[0.0], &[]);
        for (first, data, count) in [(1i64, &samples, 100i64), (2_000_000, &next, 1)] {
            sqlx::query(
                "INSERT INTO sample_chunks (run_id, first_seq, count, data, t_min_ns, t_max_ns) VALUES ('r1', $1, $2, $3, 0, 200)",
            )
            .bind(first)
            .bind(count)
            .bind(data)
            .execute(store.pool())
            .await
            .unwrap();
        }
        sqlx::query(
            "INSERT INTO estimate_chunks (run_id, first_seq, count, data) VALUES ('r1', 1, 100, $1)",
        )
        .bind(&estimates)
        .execute(store.pool())
        .await
        .unwrap();
        sqlx::query("UPDATE runs SET durable_seq = 2000000 WHERE id = 'r1'")
            .execute(store.pool())
            .await
            .unwrap();
        // As an older version left it: the repair not yet done.
        sqlx::query("DELETE FROM store_fixups")
            .execute(store.pool())
            .await
            .unwrap();
        store.pool().close().await;
        let (store, _) = Store::open(
            &path.clone().into(),
            Durability::Normal,
            NodeLease::default(),
        )
        .await
        .unwrap();
        let r = store.get_run("r1").await.unwrap();
        let got: Vec<u64> = store
            .samples(&r, 0, u64::MAX)
            .await
            .unwrap()
            .iter()
            .map(|s| s.seq)
            .collect();
        assert_eq!(got.len(), 101);
        assert_eq!(
            store.samples(&r, 999_990, 1_000_100).await.unwrap().len(),
            50
        );
        assert_eq!(
            store
                .estimates(&r, 1_000_040, 1_000_060)
                .await
                .unwrap()
                .len(),
            10
        );
        assert_eq!(store.count_samples("r1", 0, u64::MAX).await.unwrap(), 101);
        let chunks: Vec<(i64, i64)> =
            sqlx::query_as("SELECT first_seq, count FROM sample_chunks ORDER BY first_seq")
                .fetch_all(store.pool())
                .await
                .unwrap();
        assert_eq!(chunks, [(1, 50), (1_000_000, 50), (2_000_000, 1)]);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Chunks from before migration 2 get their times at open; a time range then resolves
    /// to the seqs inside it, also when the clock steps back inside a chunk.
    #[tokio::test]
    async fn time_ranges_resolve_to_seqs_and_old_chunks_are_filled_in() {
        let (store, dir) = temp_store("store").await;
        let path = dir.join("t.db");
        store.create_run(&new_run("r1")).await.unwrap();
        // seq 0..10 at 1 ms, except seq 5 whose clock jumps back to 0.5 ms.
        for first in [0u64, 10] {
            let mut data = Vec::new();
            for seq in first..first + 10 {
                let t = if seq == 5 {
                    500_000
                } else {
                    seq as i64 * 1_000_000
                };
                codec::put_sample(&mut data, seq, t, 0.0, None, &[0.0], &[]);
            }
            sqlx::query(
                "INSERT INTO sample_chunks (run_id, first_seq, count, data) VALUES ('r1', $1, 10, $2)",
            )
            .bind(first as i64)
            .bind(data)
            .execute(store.pool())
            .await
            .unwrap();
        }
        store.pool().close().await;
        let (store, _) = Store::open(
            &path.clone().into(),
            Durability::Normal,
            NodeLease::default(),
        )
        .await
        .unwrap();
        let times: Vec<(i64, i64)> =
            sqlx::query_as("SELECT t_min_ns, t_max_ns FROM sample_chunks ORDER BY first_seq")
                .fetch_all(store.pool())
                .await
                .unwrap();
        assert_eq!(times, [(0, 9_000_000), (10_000_000, 19_000_000)]);
        let r = store.get_run("r1").await.unwrap();
        let at = |a, b| store.seq_bounds_at(&r, a, b);
        assert_eq!(
            at(Some(3_000_000), Some(12_500_000)).await.unwrap(),
            Some((3, 12))
        );
        assert_eq!(at(None, Some(700_000)).await.unwrap(), Some((0, 5)));
        assert_eq!(
            at(Some(18_500_000), None).await.unwrap(),
            Some((19, u64::MAX))
        );
        assert_eq!(at(Some(20_000_000), None).await.unwrap(), None);
        assert_eq!(at(Some(13_200_000), Some(13_900_000)).await.unwrap(), None);
        // Where the clock stepped back, the span runs to the stepped-back sample.
        assert_eq!(
            at(Some(3_200_000), Some(3_900_000)).await.unwrap(),
            Some((4, 5))
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
