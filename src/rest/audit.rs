//! `GET /api/v1/audit` (admin): the audit trail, newest first, in pages (`before` the last
//! entry's id of the previous page). Entries are written by the store in each change's own
//! transaction (`store::audit`).

use axum::Json;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Query, State};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::query;
use crate::error::ServiceError;
use crate::service::AppState;
use crate::store::audit::{AuditAction, AuditRow};

/// Which entries.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct AuditQuery {
    /// Page size, 1–500 (default 100).
    #[param(minimum = 1, maximum = 500)]
    pub limit: Option<u32>,
    /// Entries older than this one (the previous page's `next_before`).
    #[param(minimum = 1)]
    pub before: Option<i64>,
}

/// One change.
#[derive(Debug, Serialize, ToSchema)]
pub struct AuditJson {
    /// The entry's id (increasing with time).
    pub id: i64,
    /// When, ms since the epoch.
    pub at_ms: i64,
    /// Who: a token's name, a client certificate's subject, `anonymous` (authentication
    /// off) or `cli:<user>`.
    pub actor: String,
    /// The client's address (`local` for the command line).
    pub address: String,
    /// `create`, `update`, `delete` or `revoke`.
    #[schema(value_type = String)]
    pub action: AuditAction,
    /// `robot`, `bank` or `token`.
    pub kind: String,
    /// The configuration's id or the token's name.
    pub target: String,
    /// The revision the change made (for a delete, the revision deleted).
    pub revision: Option<u64>,
}

impl From<AuditRow> for AuditJson {
    fn from(r: AuditRow) -> Self {
        Self {
            id: r.id,
            at_ms: r.at_ms,
            actor: r.actor,
            address: r.address,
            action: r.action,
            kind: r.kind,
            target: r.target,
            revision: r.revision,
        }
    }
}

/// A page of the trail.
#[derive(Debug, Serialize, ToSchema)]
pub struct AuditPage {
    /// Newest first.
    pub items: Vec<AuditJson>,
    /// Pass as `before` for the next page; absent on the last.
    pub next_before: Option<i64>,
}

/// The audit trail of configuration and token changes, newest first.
#[utoipa::path(get, path = "/api/v1/audit", params(AuditQuery), responses((status = 200, body = AuditPage)))]
pub async fn audit(
    State(s): State<AppState>,
    q: Result<Query<AuditQuery>, QueryRejection>,
) -> Result<Json<AuditPage>, ServiceError> {
    let q = query(q)?;
    let limit = super::page_limit(q.limit, 100)?;
    if let Some(b) = q.before
        && b < 1
    {
        return Err(ServiceError::invalid("before", format!("{b}: allowed ≥ 1")));
    }
    let rows = s.store.audit(q.before, limit).await?;
    let next_before = (rows.len() == limit as usize).then(|| rows[rows.len() - 1].id);
    Ok(Json(AuditPage {
        items: super::views::all(rows),
        next_before,
    }))
}
