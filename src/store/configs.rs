//! Configurations in the store: robots and banks as immutable revisions (an update adds
//! one, conditional on the revision the client saw; a delete keeps the id reserved), each
//! change and its audit entry in one transaction.
//!
//! Not here: what a configuration means (`config`), or runs.

use super::*;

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

impl Store {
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
}
