//! Run leases: several nodes share one store, and a run is written by one of them at a time.
//!
//! A run's row holds its lease: the node's id, an epoch, and an expiry on the database's
//! clock ([`Backend::now_ms`](super::Backend)). The node that starts a run holds it at the
//! first epoch. The writer's commits renew the lease of every run they write, and a heartbeat
//! ([`Store::renew_leases`]) renews the leases of streams that are idle. Another node takes
//! a run over ([`Store::acquire_run`]) only once its lease has expired or its stream ended
//! (`interrupted`), by raising the epoch; every write into a run names the epoch it holds
//! and is applied only while that is still the run's, inside the same transaction. A node
//! that was paused or cut off past its lease therefore can never write into a run another
//! node has taken: its commit finds a newer epoch and stores nothing of that run.
//!
//! The expiry and the takeover are decided by the database (one row, one statement), so
//! the nodes' clocks need not agree. What this does not do: detect that a node died before
//! its lease runs out (a cell whose node died waits up to one lease period), or move a run
//! by itself (a client's `Resume` through another node does).

use std::sync::Arc;
use std::time::Duration;

use thiserror::Error;

use super::{RunRow, Store, StoreError, seq_i64, to_u64};

/// This node and how long its leases last.
#[derive(Debug, Clone)]
pub struct NodeLease {
    /// The node's id (unique among the nodes sharing a store).
    pub node_id: Arc<str>,
    /// How long a lease lasts without a renewal.
    pub period: Duration,
}

impl Default for NodeLease {
    /// Node `local`, 3 s: a single node, where leases only fence its own old streams.
    fn default() -> Self {
        Self {
            node_id: "local".into(),
            period: Duration::from_secs(3),
        }
    }
}

impl NodeLease {
    /// The period in ms, as the SQL that computes expiries binds it.
    pub(super) fn period_ms(&self) -> i64 {
        i64::try_from(self.period.as_millis()).unwrap_or(i64::MAX)
    }
}

/// A run's lease is not this node's to use.
#[derive(Debug, Clone, Error, PartialEq, Eq)]
pub enum LeaseError {
    /// Another node streams the run and its lease has not expired.
    #[error(
        "run {run_id} is streamed by node '{node}' (lease epoch {epoch}); it may be taken over once that lease expires"
    )]
    Held {
        /// The run.
        run_id: String,
        /// The node holding it.
        node: String,
        /// Its epoch.
        epoch: u64,
        /// Until the lease expires (at the time of asking).
        retry_after: Duration,
    },
    /// This node's lease of the run was taken over: it writes nothing more into it.
    #[error(
        "run {run_id} was taken over by another node (this node held lease epoch {epoch}); nothing more is stored through this stream"
    )]
    Lost {
        /// The run.
        run_id: String,
        /// The epoch this node held.
        epoch: u64,
    },
}

impl Store {
    /// This node's lease settings.
    pub fn node(&self) -> &NodeLease {
        &self.node
    }

    /// Takes run `id` (not finished) for this node at a new epoch, if its lease is free:
    /// never held, expired, ended (`interrupted`), or this node's own (a stream this
    /// process no longer has: the service's claim keeps two local streams apart). The run
    /// is `open` afterwards. Returns its row as taken (at the new epoch); `LeaseError::Held`
    /// with the time left while another node's lease runs.
    pub async fn acquire_run(&self, id: &str) -> Result<RunRow, StoreError> {
        let now = self.backend.now_ms();
        let sql = format!(
            "UPDATE runs SET lease_node = $1, lease_epoch = lease_epoch + 1, \
             lease_expires_ms = {now} + $2, status = 'open', ended_at_ms = NULL \
             WHERE id = $3 AND status <> 'finished' AND (lease_node IS NULL OR lease_node = $1 \
             OR status = 'interrupted' OR lease_expires_ms IS NULL OR lease_expires_ms < {now}) \
             RETURNING *"
        );
        let taken = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(self.node.node_id.as_ref())
            .bind(self.node.period_ms())
            .bind(id)
            .fetch_optional(&self.pool)
            .await?;
        if let Some(row) = taken {
            return Self::run_from(&row);
        }
        let sql = format!(
            "SELECT status, lease_node, lease_epoch, lease_expires_ms - {now} FROM runs WHERE id = $1"
        );
        let row: Option<(String, Option<String>, i64, Option<i64>)> =
            sqlx::query_as(sqlx::AssertSqlSafe(sql))
                .bind(id)
                .fetch_optional(&self.pool)
                .await?;
        match row {
            None => Err(StoreError::NotFound {
                what: "run",
                id: id.to_owned(),
            }),
            Some((status, _, _, _)) if status == "finished" => Err(StoreError::Corrupt(format!(
                "run {id} finished while it was being taken over"
            ))),
            Some((_, node, epoch, left_ms)) => Err(LeaseError::Held {
                run_id: id.to_owned(),
                node: node.unwrap_or_default(),
                epoch: to_u64(epoch),
                // The lease may have run out between the two statements: try again soon.
                retry_after: Duration::from_millis(left_ms.unwrap_or(0).clamp(50, i64::MAX) as u64),
            }
            .into()),
        }
    }

    /// Renews the unexpired leases this node holds on open runs (the heartbeat of idle
    /// streams; a commit renews its runs itself). An expired lease is never revived: the run
    /// may be another node's by now. Returns how many were renewed.
    pub async fn renew_leases(&self) -> Result<u64, StoreError> {
        let now = self.backend.now_ms();
        let sql = format!(
            "UPDATE runs SET lease_expires_ms = {now} + $1 WHERE lease_node = $2 \
             AND status = 'open' AND lease_expires_ms >= {now}"
        );
        Ok(sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(self.node.period_ms())
            .bind(self.node.node_id.as_ref())
            .execute(&self.pool)
            .await?
            .rows_affected())
    }

    /// Marks the open runs whose lease expired more than one lease period ago as
    /// interrupted: their node died or lost the database, and nobody has resumed them. The
    /// run list then says so, live views end, and a Resume through any node takes the run
    /// at once. The epoch stays: this is not a takeover, so a node that was only slow (an
    /// overloaded database can hold its commits past the lease) keeps writing under its
    /// lease until a Resume elsewhere takes the run. Returns how many.
    pub async fn reap_expired(&self) -> Result<u64, StoreError> {
        let now = self.backend.now_ms();
        let sql = format!(
            "UPDATE runs SET status = 'interrupted', ended_at_ms = lease_expires_ms \
             WHERE status = 'open' AND lease_expires_ms < {now} - $1"
        );
        Ok(sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(self.node.period_ms())
            .execute(&self.pool)
            .await?
            .rows_affected())
    }

    /// The SQL condition that run `id` (parameter `$id`) is still this node's at epoch
    /// `$epoch`, for the statements that end or finish a run.
    pub(super) fn held_by_me(id: &str, node: &str, epoch: &str) -> String {
        format!("id = {id} AND lease_node = {node} AND lease_epoch = {epoch}")
    }

    /// Marks every run this node holds open as interrupted, at a new epoch (so a stream of
    /// this node's previous process, paused somewhere, cannot write any more): what a
    /// serving process does at start. Returns how many.
    pub(super) async fn interrupt_mine(&self) -> Result<u64, StoreError> {
        Ok(sqlx::query(
            "UPDATE runs SET status = 'interrupted', ended_at_ms = $1, lease_epoch = lease_epoch + 1 \
             WHERE status = 'open' AND (lease_node = $2 OR lease_node IS NULL)",
        )
        .bind(super::now_ms())
        .bind(self.node.node_id.as_ref())
        .execute(&self.pool)
        .await?
        .rows_affected())
    }

    /// Marks run `id` interrupted if this node still holds it at `epoch` and it is open;
    /// false when it was not (finished, or taken over).
    pub async fn interrupt_run(&self, id: &str, epoch: u64) -> Result<bool, StoreError> {
        let sql = format!(
            "UPDATE runs SET status = 'interrupted', ended_at_ms = $1 WHERE {} AND status = 'open'",
            Self::held_by_me("$2", "$3", "$4")
        );
        Ok(sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(super::now_ms())
            .bind(id)
            .bind(self.node.node_id.as_ref())
            .bind(seq_i64(epoch))
            .execute(&self.pool)
            .await?
            .rows_affected()
            > 0)
    }

    /// Marks run `id` interrupted if it is open under this node's lease, whatever the
    /// epoch: a shutdown past its deadline, for the streams still attached (a run that
    /// finished or was taken over meanwhile is left as it is).
    pub async fn interrupt_if_mine(&self, id: &str) -> Result<(), StoreError> {
        sqlx::query(
            "UPDATE runs SET status = 'interrupted', ended_at_ms = $1 \
             WHERE id = $2 AND lease_node = $3 AND status = 'open'",
        )
        .bind(super::now_ms())
        .bind(id)
        .bind(self.node.node_id.as_ref())
        .execute(&self.pool)
        .await?;
        Ok(())
    }
}
