//! Runs in the store: their rows (what `GET /runs` lists), their creation under this node's
//! lease, their finalisation with summary and moves, and their events.
//!
//! Not here: the chunks of samples and estimates (`chunks`), the writer's commits
//! (`writer`), leases and takeovers (`lease`).

use super::*;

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

/// A stored move of the cycle analysis: the core's `MoveAnalysis` with its sample indices
/// turned into the run's seqs (a run's samples are addressed by seq, across seq jumps).
/// Kept apart from the REST answer (`rest::views::MoveJson`, the same fields) because the
/// store's rows carry no wire or schema derives: the JSON names are the edge's contract.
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

impl Store {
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

    pub(super) fn run_from(r: &sqlx::any::AnyRow) -> Result<RunRow, StoreError> {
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
