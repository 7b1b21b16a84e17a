//! The store: SQLite or PostgreSQL through sqlx ([`backend`]), and all the SQL there is.
//!
//! - Configurations (robots and banks) are immutable revisions; an update adds one.
//! - Runs, their sample and estimate chunks (layout in [`codec`]), events and moves.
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
pub mod codec;
mod fixups;
mod health;
pub mod lease;
pub mod pg_cluster;
mod replays;
#[cfg(test)]
mod shared_tests;
pub mod tokens;
pub mod writer;

use std::time::{SystemTime, UNIX_EPOCH};

use serde::Serialize;
use sqlx::{AnyPool, Row};
use thiserror::Error;

/// `select` (a chunk table's columns) restricted to one run's chunks overlapping a seq
/// range, for [`Store::overlapping`].
macro_rules! overlapping {
    ($select:literal) => {
        concat!(
            $select,
            " WHERE run_id = $1 AND first_seq BETWEEN $2 AND $3 AND first_seq + count > $4 ORDER BY first_seq"
        )
    };
}

/// A stored chunk that does not decode, named by its run and first seq (what the log
/// line of a failed read says).
fn corrupt_chunk(kind: &str, run: &RunRow, first_seq: i64) -> StoreError {
    StoreError::Corrupt(format!(
        "{kind} chunk of run {} at first_seq {first_seq} does not decode",
        run.id
    ))
}

use audit::{Actor, AuditAction, AuditKind};
pub use backend::{Backend, DatabaseUrl};
use codec::{EstimateRecord, SampleRecord};
pub use lease::{LeaseError, NodeLease};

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

/// `robot` or `bank`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConfigKind {
    /// Robot configurations.
    Robot,
    /// Bank configurations.
    Bank,
}

impl ConfigKind {
    /// The `kind` column and the word in messages.
    pub fn as_str(self) -> &'static str {
        match self {
            ConfigKind::Robot => "robot",
            ConfigKind::Bank => "bank",
        }
    }
}

/// One revision of a configuration.
#[derive(Debug, Clone)]
pub struct ConfigRevision {
    /// Id.
    pub id: String,
    /// This revision (1, 2, …).
    pub revision: u64,
    /// Latest revision of the configuration.
    pub latest_revision: u64,
    /// The JSON document.
    pub body: String,
    /// When this revision was created, ms since the Unix epoch.
    pub created_at_ms: i64,
}

/// Where a run stands (the `runs.status` column).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunStatus {
    /// A stream is attached (or was, until a crash: `Store::open` marks those interrupted).
    Open,
    /// Ended without Finish, or by an error: resumable.
    Interrupted,
    /// Finished and analysed; final.
    Finished,
}

impl RunStatus {
    /// Every status, in the column's spelling.
    pub const ALL: [RunStatus; 3] = [RunStatus::Open, RunStatus::Interrupted, RunStatus::Finished];

    /// The column's spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            RunStatus::Open => "open",
            RunStatus::Interrupted => "interrupted",
            RunStatus::Finished => "finished",
        }
    }

    /// The status spelled `s`, if any.
    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|st| st.as_str() == s)
    }
}

/// A page of a run (`Store::page`): samples and their estimates, in seq order.
#[derive(Debug)]
pub struct Page {
    /// The samples.
    pub samples: Vec<SampleRecord>,
    /// Their estimates, one per sample.
    pub estimates: Vec<EstimateRecord>,
    /// Where the next page starts, if any.
    pub next: Option<u64>,
}

/// A run as stored (its JSON is `rest::views::RunJson`).
#[derive(Debug, Clone)]
pub struct RunRow {
    /// Run id.
    pub id: String,
    /// Robot configuration and the revision used.
    pub robot_id: String,
    /// See `robot_id`.
    pub robot_revision: u64,
    /// Bank configuration and the revision used.
    pub bank_id: String,
    /// See `bank_id`.
    pub bank_revision: u64,
    /// Free text.
    pub label: String,
    /// Hz.
    pub sample_rate_hz: f64,
    /// Sensor ids in sample order.
    pub sensor_layout: Vec<String>,
    /// Joint angles per sample (a chain robot's joints; 0 otherwise).
    pub joint_count: usize,
    /// State entries per estimate.
    pub state_dim: usize,
    /// Estimates go out for every k-th sample.
    pub reply_every: u64,
    /// Where the run stands.
    pub status: RunStatus,
    /// ms since the Unix epoch.
    pub started_at_ms: i64,
    /// ms since the Unix epoch, once ended.
    pub ended_at_ms: Option<i64>,
    /// Highest seq committed.
    pub durable_seq: Option<u64>,
    /// Samples stored.
    pub samples: u64,
    /// Resent samples ignored as duplicates.
    pub duplicates: u64,
    /// Samples after a timestamp gap or clock jump.
    pub time_gaps: u64,
    /// Samples with a reading the bank could not use (non-finite or saturated).
    pub unusable_samples: u64,
    /// The summary once finalized (JSON).
    pub summary: Option<serde_json::Value>,
    /// The node whose lease the run is under, if any yet ([`lease`]).
    pub lease_node: Option<String>,
    /// The lease's epoch (raised by every takeover).
    pub lease_epoch: u64,
    /// The run this one replays (`service::replay`), if it is a replay.
    pub source_run_id: Option<String>,
    /// The bank configuration (JSON) of a replay under a bank given inline rather than
    /// stored (`bank_id` then names it, revision 0).
    pub bank_body: Option<String>,
    /// The identity that started it (`None`: authentication was off, or a replay).
    pub owner: Option<String>,
}

impl RunRow {
    /// What its sample records hold.
    pub fn sample_shape(&self) -> codec::SampleShape {
        codec::SampleShape {
            sensors: self.sensor_layout.len(),
            joints: self.joint_count,
        }
    }
}

/// A new run.
#[derive(Debug, Clone)]
pub struct NewRun {
    /// Run id.
    pub id: String,
    /// Robot id and revision.
    pub robot_id: String,
    /// See `robot_id`.
    pub robot_revision: u64,
    /// Bank id and revision.
    pub bank_id: String,
    /// See `bank_id`.
    pub bank_revision: u64,
    /// Label.
    pub label: String,
    /// Hz.
    pub sample_rate_hz: f64,
    /// Sensor ids.
    pub sensor_layout: Vec<String>,
    /// Joint angles per sample.
    pub joint_count: usize,
    /// State entries per estimate.
    pub state_dim: usize,
    /// Estimates go out for every k-th sample (≥ 1).
    pub reply_every: u64,
    /// The run it replays, for a replay.
    pub source_run_id: Option<String>,
    /// An inline bank's JSON, for a replay under one.
    pub bank_body: Option<String>,
    /// The identity starting it (`None`: authentication is off, or a replay).
    pub owner: Option<String>,
}

/// A stored event.
#[derive(Debug, Clone, PartialEq)]
pub struct EventRow {
    /// Sample it applies from.
    pub seq: u64,
    /// `pick`, `drop` or `marker`.
    pub kind: String,
    /// Pick: the payload mass if known, kg.
    pub mass_kg: Option<f64>,
    /// Marker text.
    pub text: Option<String>,
}

/// A stored move of the cycle analysis.
#[derive(Debug, Clone, PartialEq)]
pub struct MoveRow {
    /// 0-based index in the run.
    pub index: usize,
    /// seq of the first sample of the motion and of the first sample of the dwell.
    pub start_seq: u64,
    /// See `start_seq`.
    pub end_seq: u64,
    /// Motion signal at start and end, m.
    pub from_m: f64,
    /// See `from_m`.
    pub to_m: f64,
    /// Motion time, s.
    pub motion_time_s: f64,
    /// Settle time after the motion (§6.6.1 RMS tip-acceleration rule), s; null if it did
    /// not settle before the next move.
    pub settle_time_s: Option<f64>,
    /// Peak |tip acceleration| over the dwell, m/s².
    pub residual_peak_m_s2: f64,
    /// RMS tip acceleration over the dwell, m/s².
    pub residual_rms_m_s2: f64,
    /// Payload estimate at the end of the dwell, kg.
    pub payload_at_end_kg: f64,
}

/// Filters of the run list.
#[derive(Debug, Clone, Default)]
pub struct RunFilter {
    /// Only this robot.
    pub robot_id: Option<String>,
    /// Only this status.
    pub status: Option<RunStatus>,
    /// Label contains this text.
    pub label: Option<String>,
    /// Started at or after, ms.
    pub from_ms: Option<i64>,
    /// Started before, ms.
    pub to_ms: Option<i64>,
    /// Only the replays of this run.
    pub source_run_id: Option<String>,
    /// Page size.
    pub limit: u32,
    /// Page start.
    pub offset: u64,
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

/// Adds revision `revision` of `id` (inside the caller's transaction).
async fn insert_revision(
    tx: &mut sqlx::AnyConnection,
    kind: ConfigKind,
    id: &str,
    revision: u64,
    body: &str,
    now: i64,
) -> Result<(), StoreError> {
    sqlx::query(
        "INSERT INTO config_revisions (kind, id, revision, body, created_at_ms) VALUES ($1, $2, $3, $4, $5)",
    )
    .bind(kind.as_str())
    .bind(id)
    .bind(seq_i64(revision))
    .bind(body)
    .bind(now)
    .execute(&mut *tx)
    .await?;
    Ok(())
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

    /// Creates configuration `id` at revision 1.
    pub async fn create_config(
        &self,
        kind: ConfigKind,
        id: &str,
        body: &str,
        actor: &Actor,
    ) -> Result<ConfigRevision, StoreError> {
        let now = now_ms();
        let mut tx = self.pool.begin().await?;
        // One statement decides, so two nodes creating the same id cannot both win. A
        // deleted id stays reserved: runs refer to its revisions.
        let created = sqlx::query(
            "INSERT INTO configs (kind, id, latest_revision, created_at_ms, updated_at_ms) VALUES ($1, $2, 1, $3, $4) \
             ON CONFLICT (kind, id) DO NOTHING",
        )
        .bind(kind.as_str())
        .bind(id)
        .bind(now)
        .bind(now)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if created == 0 {
            return Err(StoreError::Exists {
                what: kind.as_str(),
                id: id.to_owned(),
            });
        }
        insert_revision(&mut tx, kind, id, 1, body, now).await?;
        let what = AuditKind::Config(kind);
        audit::record(&mut tx, actor, AuditAction::Create, what, id, Some(1)).await?;
        tx.commit().await?;
        Ok(ConfigRevision {
            id: id.to_owned(),
            revision: 1,
            latest_revision: 1,
            body: body.to_owned(),
            created_at_ms: now,
        })
    }

    /// Adds a revision to `id`, if its latest revision is `expected`.
    pub async fn update_config(
        &self,
        kind: ConfigKind,
        id: &str,
        expected: u64,
        body: &str,
        actor: &Actor,
    ) -> Result<ConfigRevision, StoreError> {
        let now = now_ms();
        let mut tx = self.pool.begin().await?;
        // The precondition and the new revision number in one conditional update: of two
        // nodes updating from the same revision, the second finds it changed (PostgreSQL
        // re-checks the row once the first commits), so revisions have no gaps.
        let next = expected + 1;
        let change = "latest_revision = latest_revision + 1";
        self.change_at(&mut tx, kind, id, expected, change, now)
            .await?;
        insert_revision(&mut tx, kind, id, next, body, now).await?;
        let what = AuditKind::Config(kind);
        audit::record(&mut tx, actor, AuditAction::Update, what, id, Some(next)).await?;
        tx.commit().await?;
        Ok(ConfigRevision {
            id: id.to_owned(),
            revision: next,
            latest_revision: next,
            body: body.to_owned(),
            created_at_ms: now,
        })
    }

    /// Applies `change` (a SET clause) to configuration `id`, if it exists and its latest
    /// revision is `expected` (an If-Match): one conditional statement, so of two nodes
    /// changing it from the same revision the second finds it changed; otherwise why not.
    async fn change_at(
        &self,
        tx: &mut sqlx::AnyConnection,
        kind: ConfigKind,
        id: &str,
        expected: u64,
        change: &'static str,
        now: i64,
    ) -> Result<(), StoreError> {
        let sql = format!(
            "UPDATE configs SET {change}, updated_at_ms = $1 \
             WHERE kind = $2 AND id = $3 AND deleted = 0 AND latest_revision = $4"
        );
        let changed = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(now)
            .bind(kind.as_str())
            .bind(id)
            .bind(seq_i64(expected))
            .execute(&mut *tx)
            .await?
            .rows_affected();
        if changed == 0 {
            return Err(self.not_at(tx, kind, id, expected).await);
        }
        Ok(())
    }

    /// Why `id` is not at revision `expected`: gone, or at another revision.
    async fn not_at(
        &self,
        tx: &mut sqlx::AnyConnection,
        kind: ConfigKind,
        id: &str,
        expected: u64,
    ) -> StoreError {
        let row: Result<Option<(i64, i64)>, _> = sqlx::query_as(
            "SELECT latest_revision, deleted FROM configs WHERE kind = $1 AND id = $2",
        )
        .bind(kind.as_str())
        .bind(id)
        .fetch_optional(&mut *tx)
        .await;
        match row {
            Err(e) => e.into(),
            Ok(Some((rev, 0))) => StoreError::RevisionMismatch {
                what: kind.as_str(),
                id: id.to_owned(),
                expected,
                current: to_u64(rev),
            },
            Ok(_) => StoreError::NotFound {
                what: kind.as_str(),
                id: id.to_owned(),
            },
        }
    }

    /// Marks `id` deleted, if its latest revision is `expected`. Its revisions stay, for the
    /// runs that used them.
    pub async fn delete_config(
        &self,
        kind: ConfigKind,
        id: &str,
        expected: u64,
        actor: &Actor,
    ) -> Result<(), StoreError> {
        let mut tx = self.pool.begin().await?;
        self.change_at(&mut tx, kind, id, expected, "deleted = 1", now_ms())
            .await?;
        let what = AuditKind::Config(kind);
        audit::record(
            &mut tx,
            actor,
            AuditAction::Delete,
            what,
            id,
            Some(expected),
        )
        .await?;
        tx.commit().await?;
        Ok(())
    }

    /// Revision `revision` of `id` (`None`: the latest). A deleted configuration's
    /// revisions are found only by number (runs refer to them).
    pub async fn get_config(
        &self,
        kind: ConfigKind,
        id: &str,
        revision: Option<u64>,
    ) -> Result<ConfigRevision, StoreError> {
        let head: Option<(i64, i64)> = sqlx::query_as(
            "SELECT latest_revision, deleted FROM configs WHERE kind = $1 AND id = $2",
        )
        .bind(kind.as_str())
        .bind(id)
        .fetch_optional(&self.pool)
        .await?;
        let not_found = || StoreError::NotFound {
            what: kind.as_str(),
            id: id.to_owned(),
        };
        let (latest, deleted) = head.ok_or_else(not_found)?;
        if deleted != 0 && revision.is_none() {
            return Err(not_found());
        }
        let rev = revision.map_or(latest, seq_i64);
        let row: Option<(String, i64)> = sqlx::query_as(
            "SELECT body, created_at_ms FROM config_revisions WHERE kind = $1 AND id = $2 AND revision = $3",
        )
        .bind(kind.as_str())
        .bind(id)
        .bind(rev)
        .fetch_optional(&self.pool)
        .await?;
        let (body, created_at_ms) = row.ok_or_else(|| StoreError::NotFound {
            what: "revision",
            id: format!("{id}@{rev}"),
        })?;
        Ok(ConfigRevision {
            id: id.to_owned(),
            revision: to_u64(rev),
            latest_revision: to_u64(latest),
            body,
            created_at_ms,
        })
    }

    /// A page of configurations (latest revisions) ordered by id, after `after`.
    pub async fn list_configs(
        &self,
        kind: ConfigKind,
        after: Option<&str>,
        limit: u32,
    ) -> Result<Vec<ConfigRevision>, StoreError> {
        let rows = sqlx::query(
            "SELECT c.id, c.latest_revision, r.body, r.created_at_ms FROM configs c \
             JOIN config_revisions r ON r.kind = c.kind AND r.id = c.id AND r.revision = c.latest_revision \
             WHERE c.kind = $1 AND c.deleted = 0 AND c.id > $2 ORDER BY c.id LIMIT $3",
        )
        .bind(kind.as_str())
        .bind(after.unwrap_or(""))
        .bind(i64::from(limit))
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                let rev = to_u64(col::<i64, _>(r, 1)?);
                Ok(ConfigRevision {
                    id: col(r, 0)?,
                    revision: rev,
                    latest_revision: rev,
                    body: col(r, 2)?,
                    created_at_ms: col(r, 3)?,
                })
            })
            .collect()
    }

    /// Records a new open run, leased by this node at epoch 1.
    pub async fn create_run(&self, run: &NewRun) -> Result<(), StoreError> {
        let sql = format!(
            "INSERT INTO runs (id, robot_id, robot_revision, bank_id, bank_revision, label, sample_rate_hz, sensor_layout, state_dim, reply_every, status, started_at_ms, \
             lease_node, lease_epoch, lease_expires_ms, source_run_id, bank_body, joint_count, owner) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, 'open', $11, $12, 1, {} + $13, $14, $15, $16, $17)",
            self.backend.now_ms()
        );
        sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(&run.id)
            .bind(&run.robot_id)
            .bind(seq_i64(run.robot_revision))
            .bind(&run.bank_id)
            .bind(seq_i64(run.bank_revision))
            .bind(&run.label)
            .bind(run.sample_rate_hz)
            .bind(serde_json::to_string(&run.sensor_layout).unwrap_or_else(|_| "[]".into()))
            .bind(run.state_dim as i64)
            .bind(seq_i64(run.reply_every))
            .bind(now_ms())
            .bind(self.node.node_id.as_ref())
            .bind(self.node.period_ms())
            .bind(run.source_run_id.as_deref())
            .bind(run.bank_body.as_deref())
            .bind(run.joint_count as i64)
            .bind(run.owner.as_deref())
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// Closes a run as finished with its summary and moves, if this node still holds it at
    /// `epoch` (`LeaseError::Lost` if not: nothing is changed).
    pub async fn finalize_run(
        &self,
        id: &str,
        epoch: u64,
        summary: &serde_json::Value,
        moves: &[MoveRow],
    ) -> Result<(), StoreError> {
        let mut tx = self.pool.begin().await?;
        let sql = format!(
            "UPDATE runs SET status = $1, ended_at_ms = $2, summary = $3 WHERE {}",
            Self::held_by_me("$4", "$5", "$6")
        );
        let held = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(RunStatus::Finished.as_str())
            .bind(now_ms())
            .bind(summary.to_string())
            .bind(id)
            .bind(self.node.node_id.as_ref())
            .bind(seq_i64(epoch))
            .execute(&mut *tx)
            .await?
            .rows_affected();
        if held == 0 {
            return Err(LeaseError::Lost {
                run_id: id.to_owned(),
                epoch,
            }
            .into());
        }
        sqlx::query("DELETE FROM moves WHERE run_id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        for m in moves {
            sqlx::query(
                "INSERT INTO moves (run_id, idx, start_seq, end_seq, from_m, to_m, motion_time_s, settle_time_s, residual_peak_m_s2, residual_rms_m_s2, payload_at_end_kg) \
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11)",
            )
            .bind(id)
            .bind(m.index as i64)
            .bind(seq_i64(m.start_seq))
            .bind(seq_i64(m.end_seq))
            .bind(m.from_m)
            .bind(m.to_m)
            .bind(m.motion_time_s)
            .bind(m.settle_time_s)
            .bind(m.residual_peak_m_s2)
            .bind(m.residual_rms_m_s2)
            .bind(m.payload_at_end_kg)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(())
    }

    fn run_from(r: &sqlx::any::AnyRow) -> Result<RunRow, StoreError> {
        let layout: String = col(r, "sensor_layout")?;
        let summary: Option<String> = col(r, "summary")?;
        Ok(RunRow {
            id: col(r, "id")?,
            robot_id: col(r, "robot_id")?,
            robot_revision: to_u64(col(r, "robot_revision")?),
            bank_id: col(r, "bank_id")?,
            bank_revision: to_u64(col(r, "bank_revision")?),
            label: col(r, "label")?,
            sample_rate_hz: col(r, "sample_rate_hz")?,
            sensor_layout: serde_json::from_str(&layout)
                .map_err(|e| StoreError::Corrupt(format!("runs.sensor_layout: {e}")))?,
            joint_count: usize::try_from(col::<i64, _>(r, "joint_count")?).unwrap_or(0),
            state_dim: usize::try_from(col::<i64, _>(r, "state_dim")?).unwrap_or(0),
            reply_every: to_u64(col(r, "reply_every")?).max(1),
            status: {
                let s: String = col(r, "status")?;
                RunStatus::parse(&s)
                    .ok_or_else(|| StoreError::Corrupt(format!("runs.status: '{s}'")))?
            },
            started_at_ms: col(r, "started_at_ms")?,
            ended_at_ms: col(r, "ended_at_ms")?,
            durable_seq: r.get::<Option<i64>, _>("durable_seq").map(to_u64),
            samples: to_u64(col(r, "samples")?),
            duplicates: to_u64(col(r, "duplicates")?),
            time_gaps: to_u64(col(r, "time_gaps")?),
            unusable_samples: to_u64(col(r, "unusable_samples")?),
            summary: summary
                .map(|s| serde_json::from_str(&s))
                .transpose()
                .map_err(|e| StoreError::Corrupt(format!("runs.summary: {e}")))?,
            lease_node: col(r, "lease_node")?,
            lease_epoch: to_u64(col(r, "lease_epoch")?),
            source_run_id: col(r, "source_run_id")?,
            bank_body: col(r, "bank_body")?,
            owner: col(r, "owner")?,
        })
    }

    /// One run.
    pub async fn get_run(&self, id: &str) -> Result<RunRow, StoreError> {
        let row = sqlx::query("SELECT * FROM runs WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| StoreError::NotFound {
                what: "run",
                id: id.to_owned(),
            })?;
        Self::run_from(&row)
    }

    /// Runs matching `f`, newest first.
    pub async fn list_runs(&self, f: &RunFilter) -> Result<Vec<RunRow>, StoreError> {
        // Each filter adds its condition with the next parameter number, in bind order.
        let mut sql = String::from("SELECT * FROM runs WHERE 1 = 1");
        let mut n = 0;
        let mut param = || {
            n += 1;
            format!("${n}")
        };
        if f.robot_id.is_some() {
            sql += &format!(" AND robot_id = {}", param());
        }
        if f.status.is_some() {
            sql += &format!(" AND status = {}", param());
        }
        if f.label.is_some() {
            sql += &format!(" AND {}", self.backend.contains("label", &param()));
        }
        if f.from_ms.is_some() {
            sql += &format!(" AND started_at_ms >= {}", param());
        }
        if f.to_ms.is_some() {
            sql += &format!(" AND started_at_ms < {}", param());
        }
        if f.source_run_id.is_some() {
            sql += &format!(" AND source_run_id = {}", param());
        }
        sql += &format!(
            " ORDER BY started_at_ms DESC, id LIMIT {} OFFSET {}",
            param(),
            param()
        );
        let mut q = sqlx::query(sqlx::AssertSqlSafe(sql));
        if let Some(r) = &f.robot_id {
            q = q.bind(r.clone());
        }
        if let Some(st) = f.status {
            q = q.bind(st.as_str());
        }
        if let Some(l) = &f.label {
            q = q.bind(l.clone());
        }
        if let Some(t) = f.from_ms {
            q = q.bind(t);
        }
        if let Some(t) = f.to_ms {
            q = q.bind(t);
        }
        if let Some(r) = &f.source_run_id {
            q = q.bind(r.clone());
        }
        let rows = q
            .bind(i64::from(f.limit))
            .bind(seq_i64(f.offset))
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(Self::run_from).collect()
    }

    /// Samples of `run` with seq in `from..=to`, in order.
    pub async fn samples(
        &self,
        run: &RunRow,
        from: u64,
        to: u64,
    ) -> Result<Vec<SampleRecord>, StoreError> {
        let shape = run.sample_shape();
        let rows: Vec<(i64, Vec<u8>, Option<Vec<u8>>)> = self
            .overlapping(
                overlapping!("SELECT first_seq, data, unusable FROM sample_chunks"),
                &run.id,
                from,
                to,
            )
            .await?;
        let mut out = Vec::new();
        for (first, data, unusable) in rows {
            let corrupt = || corrupt_chunk("sample", run, first);
            let mut recs = codec::decode_samples(&data, shape).ok_or_else(corrupt)?;
            if let Some(list) = unusable {
                codec::apply_unusable(&mut recs, &list).ok_or_else(corrupt)?;
            }
            out.extend(recs.into_iter().filter(|s| s.seq >= from && s.seq <= to));
        }
        Ok(out)
    }

    /// Estimates of `run` with seq in `from..=to`, in order.
    pub async fn estimates(
        &self,
        run: &RunRow,
        from: u64,
        to: u64,
    ) -> Result<Vec<EstimateRecord>, StoreError> {
        let chunks: Vec<(i64, Vec<u8>)> = self
            .overlapping(
                overlapping!("SELECT first_seq, data FROM estimate_chunks"),
                &run.id,
                from,
                to,
            )
            .await?;
        let mut out = Vec::new();
        for (first, data) in chunks {
            let recs = codec::decode_estimates(&data, run.state_dim)
                .ok_or_else(|| corrupt_chunk("estimate", run, first))?;
            out.extend(
                recs.into_iter()
                    .filter(|s| s.head.seq >= from && s.head.seq <= to),
            );
        }
        Ok(out)
    }

    /// The seqs of `run` whose samples lie in a time range on the client's clock (t_ns):
    /// from the first sample at or after `from_t_ns` to the last at or before `to_t_ns`
    /// (an open end is the run's end). `None` when no sample lies in the range. Where the
    /// clock stepped back (flagged `time_gap`), the span can hold samples outside the range.
    pub async fn seq_bounds_at(
        &self,
        run: &RunRow,
        from_t_ns: Option<i64>,
        to_t_ns: Option<i64>,
    ) -> Result<Option<(u64, u64)>, StoreError> {
        const FIRST: &str = "SELECT data FROM sample_chunks WHERE run_id = $1 AND t_max_ns >= $2 ORDER BY first_seq LIMIT 1";
        const LAST: &str = "SELECT data FROM sample_chunks WHERE run_id = $1 AND t_min_ns <= $2 ORDER BY first_seq DESC LIMIT 1";
        let from = match from_t_ns {
            None => 0,
            Some(t) => match self
                .chunk_at(run, FIRST, t)
                .await?
                .and_then(|recs| recs.into_iter().find(|s| s.t_ns >= t).map(|s| s.seq))
            {
                Some(s) => s,
                None => return Ok(None),
            },
        };
        let to = match to_t_ns {
            None => u64::MAX,
            Some(t) => match self
                .chunk_at(run, LAST, t)
                .await?
                .and_then(|recs| recs.into_iter().rev().find(|s| s.t_ns <= t).map(|s| s.seq))
            {
                Some(s) => s,
                None => return Ok(None),
            },
        };
        Ok((from <= to).then_some((from, to)))
    }

    /// The samples of the one chunk of `run` that `sql` selects for time `t`, if any.
    async fn chunk_at(
        &self,
        run: &RunRow,
        sql: &'static str,
        t: i64,
    ) -> Result<Option<Vec<SampleRecord>>, StoreError> {
        let data: Option<Vec<u8>> = sqlx::query_scalar(sql)
            .bind(&run.id)
            .bind(t)
            .fetch_optional(&self.pool)
            .await?;
        data.map(|d| {
            codec::decode_samples(&d, run.sample_shape())
                .ok_or_else(|| StoreError::Corrupt(format!("sample chunk of run {}", run.id)))
        })
        .transpose()
    }

    /// The rows `sql` (a [`overlapping!`] query) selects of `run_id`'s chunks that overlap
    /// seqs `from..=to`, in order. A chunk overlaps when first_seq ≤ to and first_seq +
    /// count > from; no chunk holds more than MAX_CHUNK_SAMPLES, which bounds the index
    /// range scanned.
    async fn overlapping<T>(
        &self,
        sql: &'static str,
        run_id: &str,
        from: u64,
        to: u64,
    ) -> Result<Vec<T>, StoreError>
    where
        T: for<'r> sqlx::FromRow<'r, sqlx::any::AnyRow> + Send + Unpin,
    {
        Ok(sqlx::query_as(sql)
            .bind(run_id)
            .bind(seq_i64(from.saturating_sub(MAX_CHUNK_SAMPLES as u64)))
            .bind(seq_i64(to))
            .bind(seq_i64(from))
            .fetch_all(&self.pool)
            .await?)
    }

    /// How many samples of `run` are stored with seq in `from..=to`: the overlap of each
    /// chunk's seqs with the range, summed (a chunk holds consecutive seqs), so a range
    /// across a seq jump counts only what is there.
    pub async fn count_samples(&self, run_id: &str, from: u64, to: u64) -> Result<u64, StoreError> {
        let b = self.backend;
        let sql = format!(
            "SELECT CAST(sum({} - {} + 1) AS BIGINT) FROM sample_chunks \
             WHERE run_id = $1 AND first_seq BETWEEN $4 AND $2 AND first_seq + count > $3",
            b.least("first_seq + count - 1", "$2"),
            b.greatest("first_seq", "$3")
        );
        let n: Option<i64> = sqlx::query_scalar(sqlx::AssertSqlSafe(sql))
            .bind(run_id)
            .bind(seq_i64(to))
            .bind(seq_i64(from))
            .bind(seq_i64(from.saturating_sub(MAX_CHUNK_SAMPLES as u64)))
            .fetch_one(&self.pool)
            .await?;
        Ok(n.map_or(0, to_u64))
    }

    /// The first seq of `run` stored at or after `from`, if any (a reader paging through a
    /// run steps over a seq jump with it instead of through the missing seqs).
    pub async fn first_stored_seq_from(
        &self,
        run_id: &str,
        from: u64,
    ) -> Result<Option<u64>, StoreError> {
        let sql = format!(
            "SELECT {} FROM sample_chunks WHERE run_id = $1 AND first_seq >= $3 \
             AND first_seq + count > $2 ORDER BY first_seq LIMIT 1",
            self.backend.greatest("first_seq", "$2")
        );
        let seq: Option<i64> = sqlx::query_scalar(sqlx::AssertSqlSafe(sql))
            .bind(run_id)
            .bind(seq_i64(from))
            .bind(seq_i64(from.saturating_sub(MAX_CHUNK_SAMPLES as u64)))
            .fetch_optional(&self.pool)
            .await?;
        Ok(seq.map(to_u64))
    }

    /// One page of `run`'s samples and their estimates: the seqs from `next` to
    /// `next + len − 1` (at most `end`), and where the next page starts (past a seq jump,
    /// the next stored seq; `None` after `end`). Readers that walk a whole run take it page
    /// by page, so none holds the run in memory.
    pub async fn page(
        &self,
        run: &RunRow,
        next: u64,
        end: u64,
        len: u64,
    ) -> Result<Page, StoreError> {
        let hi = next.saturating_add(len.max(1) - 1).min(end);
        let (samples, following) = self.sample_page(run, next, end, len).await?;
        let estimates = self.estimates(run, next, hi).await?;
        Ok(Page {
            samples,
            estimates,
            next: following,
        })
    }

    /// The samples of [`Store::page`] alone, and where the next page starts (what a replay
    /// reads: it makes the estimates itself).
    pub async fn sample_page(
        &self,
        run: &RunRow,
        next: u64,
        end: u64,
        len: u64,
    ) -> Result<(Vec<SampleRecord>, Option<u64>), StoreError> {
        let hi = next.saturating_add(len.max(1) - 1).min(end);
        let samples = self.samples(run, next, hi).await?;
        let following = if hi >= end {
            None
        } else if samples.len() as u64 == hi - next + 1 {
            Some(hi + 1)
        } else {
            self.first_stored_seq_from(&run.id, hi + 1)
                .await?
                .filter(|n| *n <= end)
        };
        Ok((samples, following))
    }

    /// Up to `limit` of the overviews of `run_id`'s chunks that overlap seqs `from..=to`
    /// and start after `after` (None: any), in order: first seq, count and overview. Read
    /// from `chunk_overviews` alone (a chunk's own row would cost a page read each); chunks
    /// without one are the seqs between them.
    pub async fn overviews(
        &self,
        run_id: &str,
        from: u64,
        to: u64,
        after: Option<u64>,
        limit: u32,
    ) -> Result<Vec<(u64, u32, Vec<u8>)>, StoreError> {
        // The index range starts past `after` (a filter alone would scan every earlier row
        // again for each page).
        let lo = match after {
            Some(a) => a.saturating_add(1),
            None => from.saturating_sub(MAX_CHUNK_SAMPLES as u64),
        };
        let rows: Vec<(i64, i64, Vec<u8>)> = sqlx::query_as(
            "SELECT first_seq, count, overview FROM chunk_overviews WHERE run_id = $1 \
             AND first_seq BETWEEN $2 AND $3 AND first_seq + count > $4 \
             ORDER BY first_seq LIMIT $5",
        )
        .bind(run_id)
        .bind(seq_i64(lo))
        .bind(seq_i64(to))
        .bind(seq_i64(from))
        .bind(i64::from(limit))
        .fetch_all(&self.pool)
        .await?;
        Ok(rows
            .into_iter()
            .map(|(f, c, o)| (to_u64(f), u32::try_from(c).unwrap_or(0), o))
            .collect())
    }

    /// The columns of the cycle analysis over the whole run, read chunk by chunk.
    pub async fn cycle_columns(
        &self,
        run: &RunRow,
        tip: Option<usize>,
    ) -> Result<codec::CycleColumns, StoreError> {
        let shape = run.sample_shape();
        let mut out = codec::CycleColumns::default();
        let mut rows = sqlx::query_scalar::<_, Vec<u8>>(
            "SELECT data FROM sample_chunks WHERE run_id = $1 ORDER BY first_seq",
        )
        .bind(&run.id)
        .fetch(&self.pool);
        while let Some(data) = futures_util::TryStreamExt::try_next(&mut rows).await? {
            out.push_samples(&data, shape, tip)
                .ok_or_else(|| StoreError::Corrupt(format!("sample chunk of run {}", run.id)))?;
        }
        drop(rows);
        let mut rows = sqlx::query_scalar::<_, Vec<u8>>(
            "SELECT data FROM estimate_chunks WHERE run_id = $1 ORDER BY first_seq",
        )
        .bind(&run.id)
        .fetch(&self.pool);
        while let Some(data) = futures_util::TryStreamExt::try_next(&mut rows).await? {
            out.push_estimates(&data, run.state_dim)
                .ok_or_else(|| StoreError::Corrupt(format!("estimate chunk of run {}", run.id)))?;
        }
        Ok(out)
    }

    /// Events of a run, in seq order.
    pub async fn events(&self, run_id: &str) -> Result<Vec<EventRow>, StoreError> {
        let sql = format!(
            "SELECT seq, kind, mass_kg, text FROM events WHERE run_id = $1 ORDER BY seq, {}",
            self.backend.event_order()
        );
        let rows = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(run_id)
            .fetch_all(&self.pool)
            .await?;
        rows.iter()
            .map(|r| {
                Ok(EventRow {
                    seq: to_u64(col(r, 0)?),
                    kind: col(r, 1)?,
                    mass_kg: col(r, 2)?,
                    text: col(r, 3)?,
                })
            })
            .collect()
    }

    /// Moves of a finalized run.
    pub async fn moves(&self, run_id: &str) -> Result<Vec<MoveRow>, StoreError> {
        let rows = sqlx::query(
            "SELECT idx, start_seq, end_seq, from_m, to_m, motion_time_s, settle_time_s, residual_peak_m_s2, residual_rms_m_s2, payload_at_end_kg \
             FROM moves WHERE run_id = $1 ORDER BY idx",
        )
        .bind(run_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                Ok(MoveRow {
                    index: usize::try_from(col::<i64, _>(r, 0)?).unwrap_or(0),
                    start_seq: to_u64(col(r, 1)?),
                    end_seq: to_u64(col(r, 2)?),
                    from_m: col(r, 3)?,
                    to_m: col(r, 4)?,
                    motion_time_s: col(r, 5)?,
                    settle_time_s: col(r, 6)?,
                    residual_peak_m_s2: col(r, 7)?,
                    residual_rms_m_s2: col(r, 8)?,
                    payload_at_end_kg: col(r, 9)?,
                })
            })
            .collect()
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
