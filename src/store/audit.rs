//! The audit trail (issue 17): who changed which configuration or token, when, from where,
//! and to which revision. An entry is written in the transaction of the change it records
//! (`record`), so the trail and the configurations cannot disagree; reading it back is
//! newest first, in pages.
//!
//! Runs appear as who started them (`start`) and who resumed one it did not own (an admin's
//! `resume`); their samples and statuses are in the runs table.
//!
//! What it does not do: record reads, or expire old entries.

use serde::Serialize;

use super::{ConfigKind, Store, StoreError, col, now_ms, seq_i64, to_u64};

/// Who makes a change, from where.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Actor {
    /// A token's name, a client certificate's subject, `anonymous` (no authentication) or
    /// `cli:<user>` (the command line against the database, as its effective OS user).
    pub who: String,
    /// The client's address, or `local`.
    pub address: String,
}

impl Actor {
    /// The command line, run by the process's effective user as the operating system
    /// knows it (`cli:NAME`, or `cli:uid-N` for a uid without a name): never the
    /// environment's `$USER`, which anyone can set.
    pub fn cli() -> Self {
        let uid = nix::unistd::geteuid();
        let who = match nix::unistd::User::from_uid(uid) {
            Ok(Some(user)) => format!("cli:{}", user.name),
            _ => format!("cli:uid-{uid}"),
        };
        Self {
            who,
            address: "local".into(),
        }
    }
}

/// What a change did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum AuditAction {
    /// Made a configuration (revision 1) or a token.
    Create,
    /// Added a configuration revision.
    Update,
    /// Deleted a configuration.
    Delete,
    /// Revoked a token.
    Revoke,
    /// Started a run (its owner).
    Start,
    /// Resumed a run it does not own (an admin).
    Resume,
}

impl AuditAction {
    fn as_str(self) -> &'static str {
        match self {
            Self::Create => "create",
            Self::Update => "update",
            Self::Delete => "delete",
            Self::Revoke => "revoke",
            Self::Start => "start",
            Self::Resume => "resume",
        }
    }

    fn parse(s: &str) -> Result<Self, StoreError> {
        Ok(match s {
            "create" => Self::Create,
            "update" => Self::Update,
            "delete" => Self::Delete,
            "revoke" => Self::Revoke,
            "start" => Self::Start,
            "resume" => Self::Resume,
            other => return Err(StoreError::Corrupt(format!("audit.action: '{other}'"))),
        })
    }
}

/// What a change was about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AuditKind {
    /// A robot or a bank.
    Config(ConfigKind),
    /// An API token.
    Token,
    /// A streamed run.
    Run,
}

impl AuditKind {
    /// `robot`, `bank`, `token` or `run`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Config(k) => k.as_str(),
            Self::Token => "token",
            Self::Run => "run",
        }
    }
}

/// One entry.
#[derive(Debug, Clone, PartialEq)]
pub struct AuditRow {
    /// Increasing with time; pages continue `before` one.
    pub id: i64,
    /// When, ms since the epoch.
    pub at_ms: i64,
    /// Who.
    pub actor: String,
    /// From where.
    pub address: String,
    /// What was done.
    pub action: AuditAction,
    /// `robot`, `bank`, `token` or `run`.
    pub kind: String,
    /// The configuration's id or the token's name.
    pub target: String,
    /// The revision a configuration change made (the one deleted, for a delete).
    pub revision: Option<u64>,
}

/// Records a change in the transaction `tx` that makes it.
pub(super) async fn record(
    tx: &mut sqlx::AnyConnection,
    actor: &Actor,
    action: AuditAction,
    kind: AuditKind,
    target: &str,
    revision: Option<u64>,
) -> Result<(), StoreError> {
    sqlx::query(
        "INSERT INTO audit (at_ms, actor, address, action, kind, target, revision) VALUES ($1, $2, $3, $4, $5, $6, $7)",
    )
    .bind(now_ms())
    .bind(&actor.who)
    .bind(&actor.address)
    .bind(action.as_str())
    .bind(kind.as_str())
    .bind(target)
    .bind(revision.map(seq_i64))
    .execute(&mut *tx)
    .await?;
    Ok(())
}

impl Store {
    /// Records that `actor` started run `run_id` (`AuditAction::Start`), or resumed one it
    /// does not own (`AuditAction::Resume`).
    pub async fn audit_run(
        &self,
        actor: &Actor,
        action: AuditAction,
        run_id: &str,
    ) -> Result<(), StoreError> {
        let mut tx = self.pool().begin().await?;
        record(&mut tx, actor, action, AuditKind::Run, run_id, None).await?;
        tx.commit().await?;
        Ok(())
    }

    /// Up to `limit` entries, newest first, older than entry `before` when given.
    pub async fn audit(
        &self,
        before: Option<i64>,
        limit: u32,
    ) -> Result<Vec<AuditRow>, StoreError> {
        let rows = sqlx::query(
            "SELECT id, at_ms, actor, address, action, kind, target, revision FROM audit WHERE id < $1 ORDER BY id DESC LIMIT $2",
        )
        .bind(before.unwrap_or(i64::MAX))
        .bind(i64::from(limit))
        .fetch_all(self.pool())
        .await?;
        rows.iter()
            .map(|r| {
                Ok(AuditRow {
                    id: col(r, "id")?,
                    at_ms: col(r, "at_ms")?,
                    actor: col(r, "actor")?,
                    address: col(r, "address")?,
                    action: AuditAction::parse(&col::<String, _>(r, "action")?)?,
                    kind: col(r, "kind")?,
                    target: col(r, "target")?,
                    revision: col::<Option<i64>, _>(r, "revision")?.map(to_u64),
                })
            })
            .collect()
    }
}
