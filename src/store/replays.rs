//! The store's side of replays (`crate::service::replay`): a derived run is an ordinary run
//! whose `source_run_id` names the run it replays. What is only a replay's: removing a
//! derived run whole when its replay is cancelled or fails, and, when a node starts, the
//! replays its previous process left unfinished (derived data that can be made again,
//! never a half-stored run that looks like a whole one).
//!
//! What it does not do: decide when a replay ends; the service does.

use super::{Store, StoreError, seq_i64};

/// The tables that hold a run's data, children first.
const RUN_TABLES: [&str; 5] = [
    "events",
    "moves",
    "chunk_overviews",
    "estimate_chunks",
    "sample_chunks",
];

impl Store {
    /// Removes run `id` and everything stored for it, if it is a replay this node holds at
    /// `epoch` and not finished; false when it is not (nothing is removed). Used when a
    /// replay is cancelled or fails, so no partly stored derived run remains.
    pub async fn discard_replay(&self, id: &str, epoch: u64) -> Result<bool, StoreError> {
        let mut tx = self.pool.begin().await?;
        let sql = format!(
            "SELECT id FROM runs WHERE {} AND source_run_id IS NOT NULL AND status <> 'finished'",
            Self::held_by_me("$1", "$2", "$3")
        );
        let held = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(id)
            .bind(self.node.node_id.as_ref())
            .bind(seq_i64(epoch))
            .fetch_optional(&mut *tx)
            .await?
            .is_some();
        if !held {
            return Ok(false);
        }
        for table in RUN_TABLES {
            sqlx::query(sqlx::AssertSqlSafe(format!(
                "DELETE FROM {table} WHERE run_id = $1"
            )))
            .bind(id)
            .execute(&mut *tx)
            .await?;
        }
        sqlx::query("DELETE FROM runs WHERE id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(true)
    }

    /// Removes the replays this node left open (its previous process ended mid-replay);
    /// returns how many. Runs of the node's streams are left to `interrupt_mine`.
    pub(super) async fn discard_my_open_replays(&self) -> Result<u64, StoreError> {
        let open: Vec<(String, i64)> = sqlx::query_as(
            "SELECT id, lease_epoch FROM runs WHERE status = 'open' AND source_run_id IS NOT NULL AND lease_node = $1",
        )
        .bind(self.node.node_id.as_ref())
        .fetch_all(&self.pool)
        .await?;
        let mut removed = 0;
        for (id, epoch) in open {
            if self.discard_replay(&id, super::to_u64(epoch)).await? {
                tracing::warn!(run = %id, "removed a replay this node left unfinished");
                removed += 1;
            }
        }
        Ok(removed)
    }
}
