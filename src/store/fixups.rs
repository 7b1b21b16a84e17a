//! One-time repairs, at open, of what older versions stored: each runs once and is
//! recorded in `store_fixups`.
//!
//! - `split_seq_jumps`: before a chunk was closed at every seq jump, one sample chunk (and
//!   its estimate chunk) could hold seqs 1–50 and 1 000 000–1 000 049; the store finds
//!   samples by a chunk's first seq and count, so the samples past the jump could not be
//!   read by seq or time. Such chunks are split at their jumps. Only a chunk followed by a
//!   gap (or the last of a run that ends past it) can hold one, so only those are decoded.

use sqlx::{AnyPool, Row};

use super::codec;
use super::{StoreError, now_ms};

/// Runs every repair not yet recorded as done.
pub(super) async fn run(pool: &AnyPool) -> Result<(), StoreError> {
    const SPLIT: &str = "split_seq_jumps";
    if !done(pool, SPLIT).await? {
        let split = split_seq_jumps(pool).await?;
        if split > 0 {
            tracing::info!(chunks = split, "split stored chunks at their seq jumps");
        }
        sqlx::query("INSERT INTO store_fixups (name, done_at_ms) VALUES ($1, $2)")
            .bind(SPLIT)
            .bind(now_ms())
            .execute(pool)
            .await?;
    }
    Ok(())
}

async fn done(pool: &AnyPool, name: &str) -> Result<bool, StoreError> {
    let n: Option<i64> = sqlx::query_scalar("SELECT 1 FROM store_fixups WHERE name = $1")
        .bind(name)
        .fetch_optional(pool)
        .await?;
    Ok(n.is_some())
}

/// The byte ranges of `data` (records of `stride` bytes, each starting with its seq) that
/// hold consecutive seqs, with the first seq of each.
fn consecutive_runs(data: &[u8], stride: usize) -> Vec<(u64, std::ops::Range<usize>)> {
    let seq_at = |i: usize| {
        let mut b = [0u8; 8];
        b.copy_from_slice(&data[i * stride..i * stride + 8]);
        u64::from_le_bytes(b)
    };
    let n = data.len() / stride;
    let mut runs = Vec::new();
    let mut start = 0;
    for i in 1..=n {
        if i == n || seq_at(i) != seq_at(i - 1).wrapping_add(1) {
            runs.push((seq_at(start), start * stride..i * stride));
            start = i;
        }
    }
    runs
}

/// Splits every sample chunk (and its estimate chunk) that spans a seq jump; returns how
/// many were split.
async fn split_seq_jumps(pool: &AnyPool) -> Result<u64, StoreError> {
    let candidates = sqlx::query(
        "SELECT c.run_id, c.first_seq, json_array_length(r.sensor_layout) AS p, r.joint_count AS j, r.state_dim \
         FROM (SELECT run_id, first_seq, count, \
               lead(first_seq) OVER (PARTITION BY run_id ORDER BY first_seq) AS next \
               FROM sample_chunks) c JOIN runs r ON r.id = c.run_id \
         WHERE (c.next IS NOT NULL AND c.next > c.first_seq + c.count) \
            OR (c.next IS NULL AND coalesce(r.durable_seq, 0) > c.first_seq + c.count - 1)",
    )
    .fetch_all(pool)
    .await?;
    let mut split = 0;
    for c in &candidates {
        let run_id: String = c.try_get("run_id")?;
        let first: i64 = c.try_get("first_seq")?;
        let shape = codec::SampleShape {
            sensors: usize::try_from(c.try_get::<i64, _>("p")?).unwrap_or(0),
            joints: usize::try_from(c.try_get::<i64, _>("j")?).unwrap_or(0),
        };
        let n = usize::try_from(c.try_get::<i64, _>("state_dim")?).unwrap_or(0);
        let mut tx = pool.begin().await?;
        let samples: Option<Vec<u8>> = sqlx::query_scalar(
            "SELECT data FROM sample_chunks WHERE run_id = $1 AND first_seq = $2",
        )
        .bind(&run_id)
        .bind(first)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(samples) = samples else { continue };
        let stride = shape.stride();
        if samples.is_empty() || !samples.len().is_multiple_of(stride) {
            tracing::warn!(run = %run_id, first_seq = first, "sample chunk does not decode; left as it is");
            continue;
        }
        let pieces = consecutive_runs(&samples, stride);
        if pieces.len() < 2 {
            continue;
        }
        let estimates: Option<Vec<u8>> = sqlx::query_scalar(
            "SELECT data FROM estimate_chunks WHERE run_id = $1 AND first_seq = $2",
        )
        .bind(&run_id)
        .bind(first)
        .fetch_optional(&mut *tx)
        .await?;
        for sql in [
            "DELETE FROM sample_chunks WHERE run_id = $1 AND first_seq = $2",
            "DELETE FROM estimate_chunks WHERE run_id = $1 AND first_seq = $2",
        ] {
            sqlx::query(sql)
                .bind(&run_id)
                .bind(first)
                .execute(&mut *tx)
                .await?;
        }
        for (seq, range) in pieces {
            let data = &samples[range];
            let (lo, hi) = codec::t_range_ns(data, shape).unwrap_or((i64::MIN, i64::MAX));
            sqlx::query(
                "INSERT INTO sample_chunks (run_id, first_seq, count, data, t_min_ns, t_max_ns) VALUES ($1, $2, $3, $4, $5, $6)",
            )
            .bind(&run_id)
            .bind(super::seq_i64(seq))
            .bind((data.len() / stride) as i64)
            .bind(data)
            .bind(lo)
            .bind(hi)
            .execute(&mut *tx)
            .await?;
        }
        let e_stride = codec::estimate_stride(n);
        if let Some(est) = estimates.filter(|e| !e.is_empty() && e.len().is_multiple_of(e_stride)) {
            for (seq, range) in consecutive_runs(&est, e_stride) {
                let data = &est[range];
                sqlx::query(
                    "INSERT INTO estimate_chunks (run_id, first_seq, count, data) VALUES ($1, $2, $3, $4)",
                )
                .bind(&run_id)
                .bind(super::seq_i64(seq))
                .bind((data.len() / e_stride) as i64)
                .bind(data)
                .execute(&mut *tx)
                .await?;
            }
        }
        tx.commit().await?;
        split += 1;
    }
    Ok(split)
}
