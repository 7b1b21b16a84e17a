//! `/api/v1/tokens` (admin): make a token (its secret is in the answer and nowhere else),
//! list them (never a secret), revoke one. The first token turns authentication on; the
//! last one revoked turns it off again (a loopback server is then open).

use axum::Json;
use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{Extension, Path, State};
use axum::http::{HeaderMap, StatusCode};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::body;
use super::configs::check_id;
use crate::auth::Caller;
use crate::auth::Role;
use crate::error::{Problem, ServiceError};
use crate::service::AppState;
use crate::store::tokens::TokenRow;

/// What a token may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum RoleJson {
    /// Every GET and `/metrics`.
    Reader,
    /// Also `Run` streams, simulations and placements.
    Operator,
    /// Also robots, banks and tokens.
    Admin,
}

impl From<RoleJson> for Role {
    fn from(r: RoleJson) -> Self {
        match r {
            RoleJson::Reader => Role::Reader,
            RoleJson::Operator => Role::Operator,
            RoleJson::Admin => Role::Admin,
        }
    }
}

impl From<Role> for RoleJson {
    fn from(r: Role) -> Self {
        match r {
            Role::Reader => RoleJson::Reader,
            Role::Operator => RoleJson::Operator,
            Role::Admin => RoleJson::Admin,
        }
    }
}

/// A token to make.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewToken {
    /// The name it is known by (1–64 letters, digits, '-' or '_').
    pub name: String,
    /// What it may do.
    pub role: RoleJson,
}

/// A token just made: the only time its secret is shown.
#[derive(Debug, Serialize, ToSchema)]
pub struct CreatedToken {
    /// The name.
    pub name: String,
    /// The role.
    pub role: RoleJson,
    /// The secret: send it as `Authorization: Bearer <secret>` (HTTP) or in the
    /// `authorization` metadata (gRPC). It is not stored and cannot be shown again.
    pub secret: String,
}

/// A token as listed.
#[derive(Debug, Serialize, ToSchema)]
pub struct TokenJson {
    /// The name.
    pub name: String,
    /// The role.
    pub role: RoleJson,
    /// ms since the Unix epoch.
    pub created_at_ms: i64,
    /// ms since the Unix epoch, to the minute; null if never used.
    pub last_used_ms: Option<i64>,
}

impl From<TokenRow> for TokenJson {
    fn from(t: TokenRow) -> Self {
        Self {
            name: t.name,
            role: t.role.into(),
            created_at_ms: t.created_at_ms,
            last_used_ms: t.last_used_ms,
        }
    }
}

/// The tokens.
#[derive(Debug, Serialize, ToSchema)]
pub struct TokenPage {
    /// By name.
    pub items: Vec<TokenJson>,
}

/// Makes a token; the answer holds its secret, shown this once.
#[utoipa::path(post, path = "/api/v1/tokens", request_body = NewToken,
    responses((status = 201, body = CreatedToken), (status = 409, body = Problem), (status = 422, body = Problem)))]
pub async fn create_token(
    State(s): State<AppState>,
    Extension(caller): Extension<Caller>,
    headers: HeaderMap,
    b: Result<Bytes, BytesRejection>,
) -> Result<(StatusCode, Json<CreatedToken>), ServiceError> {
    s.check_writable()?;
    let t: NewToken = body(&headers, b)?.parse()?;
    check_id("name", &t.name)?;
    let secret = s
        .store
        .create_token(&t.name, t.role.into(), &caller.audit_actor())
        .await?;
    s.auth.refresh(&s.store).await?;
    Ok((
        StatusCode::CREATED,
        Json(CreatedToken {
            name: t.name,
            role: t.role,
            secret,
        }),
    ))
}

/// Lists the tokens (never a secret).
#[utoipa::path(get, path = "/api/v1/tokens", responses((status = 200, body = TokenPage)))]
pub async fn list_tokens(State(s): State<AppState>) -> Result<Json<TokenPage>, ServiceError> {
    let items = s.store.tokens().await?;
    Ok(Json(TokenPage {
        items: super::views::all(items),
    }))
}

/// Revokes a token: the next request with it is refused. Not the token the request
/// carries (409): that would lock its holder out mid-task; another admin token or
/// `flexstate token revoke` does it.
#[utoipa::path(delete, path = "/api/v1/tokens/{name}", params(("name" = String, Path)),
    responses((status = 204), (status = 404, body = Problem), (status = 409, body = Problem)))]
pub async fn revoke_token(
    State(s): State<AppState>,
    Extension(caller): Extension<Caller>,
    Path(name): Path<String>,
) -> Result<StatusCode, ServiceError> {
    s.check_writable()?;
    if caller
        .identity
        .as_ref()
        .is_some_and(|i| i.subject.is_none() && i.name == name)
    {
        return Err(ServiceError::precondition(
            format!("token '{name}'"),
            "is the token this request carries; revoke it with another admin token or `flexstate token revoke`",
        ));
    }
    s.store.revoke_token(&name, &caller.audit_actor()).await?;
    s.auth.refresh(&s.store).await?;
    Ok(StatusCode::NO_CONTENT)
}
