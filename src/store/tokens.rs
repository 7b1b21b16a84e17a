//! API tokens in the store: a token is a random 256-bit secret, shown once when made; the
//! store keeps only its SHA-256, the name it is known by, its role, and when it was made
//! and last used. Revoking deletes the row, so the next request with it is refused.
//!
//! Not here: what a role may do (`auth`), or how a secret travels (the edges).

use sha2::{Digest, Sha256};

use super::audit::{self, Actor, AuditAction, AuditKind};
use super::{Store, StoreError, col, now_ms};

/// What a token may do; each role may do everything the ones below it may.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Role {
    /// Every GET (runs, robots, banks, the dashboard) and `/metrics`.
    Reader,
    /// Also `Run` streams and simulations.
    Operator,
    /// Also robots, banks and tokens.
    Admin,
}

impl Role {
    /// The column's spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Reader => "reader",
            Role::Operator => "operator",
            Role::Admin => "admin",
        }
    }
}

impl std::str::FromStr for Role {
    type Err = String;

    /// `reader`, `operator` or `admin`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "reader" => Ok(Role::Reader),
            "operator" => Ok(Role::Operator),
            "admin" => Ok(Role::Admin),
            other => Err(format!("'{other}': expected reader, operator or admin")),
        }
    }
}

/// A token as listed (never its secret).
#[derive(Debug, Clone, PartialEq)]
pub struct TokenRow {
    /// The name it is known by.
    pub name: String,
    /// What it may do.
    pub role: Role,
    /// ms since the Unix epoch.
    pub created_at_ms: i64,
    /// ms since the Unix epoch, if it was ever used.
    pub last_used_ms: Option<i64>,
}

/// A secret's prefix, so a leaked one is recognisable in a log or a repository.
const SECRET_PREFIX: &str = "fst_";

/// Last-use times are written at most this often per token, ms (not a write per request).
const LAST_USE_RESOLUTION_MS: i64 = 60_000;

fn digest(secret: &str) -> Vec<u8> {
    Sha256::digest(secret.as_bytes()).to_vec()
}

fn role_of(s: &str) -> Result<Role, StoreError> {
    s.parse()
        .map_err(|e| StoreError::Corrupt(format!("tokens.role: {e}")))
}

impl Store {
    /// Makes token `name` with `role`; returns its secret, which is stored nowhere.
    pub async fn create_token(
        &self,
        name: &str,
        role: Role,
        actor: &Actor,
    ) -> Result<String, StoreError> {
        let mut bytes = [0u8; 32];
        getrandom::fill(&mut bytes)
            .map_err(|e| StoreError::Corrupt(format!("no random source: {e}")))?;
        let secret = format!("{SECRET_PREFIX}{}", hex::encode(bytes));
        let mut tx = self.pool().begin().await?;
        let inserted = sqlx::query(
            "INSERT INTO tokens (name, role, secret_sha256, created_at_ms) VALUES ($1, $2, $3, $4) ON CONFLICT (name) DO NOTHING",
        )
        .bind(name)
        .bind(role.as_str())
        .bind(digest(&secret))
        .bind(now_ms())
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if inserted == 0 {
            return Err(StoreError::Exists {
                what: "token",
                id: name.to_owned(),
            });
        }
        audit::record(
            &mut tx,
            actor,
            AuditAction::Create,
            AuditKind::Token,
            name,
            None,
        )
        .await?;
        tx.commit().await?;
        Ok(secret)
    }

    /// Every token, by name.
    pub async fn tokens(&self) -> Result<Vec<TokenRow>, StoreError> {
        let rows =
            sqlx::query("SELECT name, role, created_at_ms, last_used_ms FROM tokens ORDER BY name")
                .fetch_all(self.pool())
                .await?;
        rows.iter()
            .map(|r| {
                Ok(TokenRow {
                    name: col(r, "name")?,
                    role: role_of(&col::<String, _>(r, "role")?)?,
                    created_at_ms: col(r, "created_at_ms")?,
                    last_used_ms: col(r, "last_used_ms")?,
                })
            })
            .collect()
    }

    /// How many tokens there are (authentication is on when there is one).
    pub async fn token_count(&self) -> Result<u64, StoreError> {
        let n: i64 = sqlx::query_scalar("SELECT count(*) FROM tokens")
            .fetch_one(self.pool())
            .await?;
        Ok(u64::try_from(n).unwrap_or(0))
    }

    /// Revokes token `name`: the next request with it is refused.
    pub async fn revoke_token(&self, name: &str, actor: &Actor) -> Result<(), StoreError> {
        let mut tx = self.pool().begin().await?;
        let gone = sqlx::query("DELETE FROM tokens WHERE name = $1")
            .bind(name)
            .execute(&mut *tx)
            .await?
            .rows_affected();
        if gone == 0 {
            return Err(StoreError::NotFound {
                what: "token",
                id: name.to_owned(),
            });
        }
        audit::record(
            &mut tx,
            actor,
            AuditAction::Revoke,
            AuditKind::Token,
            name,
            None,
        )
        .await?;
        tx.commit().await?;
        Ok(())
    }

    /// The name and role of the token whose secret this is, if any; notes its use (at most
    /// once a minute, and only if the store takes the write).
    pub async fn authenticate(&self, secret: &str) -> Result<Option<(String, Role)>, StoreError> {
        if !secret.starts_with(SECRET_PREFIX) || secret.len() > 128 {
            return Ok(None);
        }
        let hash = digest(secret);
        let row =
            sqlx::query("SELECT name, role, last_used_ms FROM tokens WHERE secret_sha256 = $1")
                .bind(&hash)
                .fetch_optional(self.pool())
                .await?;
        let Some(r) = row else {
            return Ok(None);
        };
        let name: String = col(&r, "name")?;
        let role = role_of(&col::<String, _>(&r, "role")?)?;
        let last: Option<i64> = col(&r, "last_used_ms")?;
        let now = now_ms();
        // Bookkeeping, best-effort: a store that cannot take writes (full, read-only,
        // failing) must not turn a valid token away, so its error is logged, not returned.
        if last.is_none_or(|t| now - t >= LAST_USE_RESOLUTION_MS)
            && let Err(e) =
                sqlx::query("UPDATE tokens SET last_used_ms = $1 WHERE secret_sha256 = $2")
                    .bind(now)
                    .bind(&hash)
                    .execute(self.pool())
                    .await
        {
            tracing::warn!(token = %name, error = %e, "could not note the token's last use");
        }
        Ok(Some((name, role)))
    }
}
