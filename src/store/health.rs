//! The store's side of drive health (`crate::service::health`): one row of identified
//! figures per finished run, read back per robot in the order the runs finished.
//!
//! What it does not do: identify anything, or judge the figures; the service does.

use super::{Store, StoreError, seq_i64};

impl Store {
    /// Stores (or replaces) the drive-health figures of run `run_id` (JSON).
    pub async fn put_run_health(
        &self,
        run_id: &str,
        robot_id: &str,
        finished_at_ms: i64,
        figures: &serde_json::Value,
    ) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT INTO run_health (run_id, robot_id, finished_at_ms, figures) VALUES ($1, $2, $3, $4) \
             ON CONFLICT (run_id) DO UPDATE SET robot_id = excluded.robot_id, \
             finished_at_ms = excluded.finished_at_ms, figures = excluded.figures",
        )
        .bind(run_id)
        .bind(robot_id)
        .bind(finished_at_ms)
        .bind(figures.to_string())
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// The figures of robot `robot_id`'s last `limit` runs, oldest first.
    pub async fn run_health(
        &self,
        robot_id: &str,
        limit: u64,
    ) -> Result<Vec<serde_json::Value>, StoreError> {
        let rows: Vec<(String,)> = sqlx::query_as(
            "SELECT figures FROM (SELECT figures, finished_at_ms, run_id FROM run_health \
             WHERE robot_id = $1 ORDER BY finished_at_ms DESC, run_id DESC LIMIT $2) AS last \
             ORDER BY finished_at_ms, run_id",
        )
        .bind(robot_id)
        .bind(seq_i64(limit))
        .fetch_all(&self.pool)
        .await?;
        rows.into_iter()
            .map(|(text,)| {
                serde_json::from_str(&text)
                    .map_err(|e| StoreError::Corrupt(format!("run_health figures: {e}")))
            })
            .collect()
    }

    /// The finished runs of robot `robot_id` (not replays) with no drive-health row yet,
    /// oldest first: runs that finished before drive health existed, or whose node stopped
    /// between finishing a run and storing its figures.
    pub async fn runs_without_health(&self, robot_id: &str) -> Result<Vec<String>, StoreError> {
        let rows: Vec<(String,)> = sqlx::query_as(
            "SELECT id FROM runs WHERE robot_id = $1 AND status = 'finished' \
             AND source_run_id IS NULL \
             AND NOT EXISTS (SELECT 1 FROM run_health h WHERE h.run_id = runs.id) \
             ORDER BY ended_at_ms, id",
        )
        .bind(robot_id)
        .fetch_all(&self.pool)
        .await?;
        Ok(rows.into_iter().map(|(id,)| id).collect())
    }
}
