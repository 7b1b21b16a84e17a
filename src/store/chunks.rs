//! Reading a run's chunks: samples and estimates by seq or time, pages of both, the
//! chunk overviews the series endpoint reads, and the columns of the cycle analysis. A
//! chunk holds consecutive seqs ([`MAX_CHUNK_SAMPLES`](super::MAX_CHUNK_SAMPLES) at most);
//! one that does not decode is `StoreError::Corrupt` naming its run and first seq.
//!
//! Not here: writing chunks (`writer`, the one task that commits them).

use super::*;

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

impl Store {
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
}
