//! Who a request comes from and what it may do (issue 17): authentication is on as soon as
//! the store holds a token, and then every request but the health checks carries one
//! (`Authorization: Bearer …` over HTTP, the `authorization` metadata over gRPC) whose role
//! covers what it asks. With no token a loopback server is open, as the quick start needs;
//! `App::start` refuses a non-loopback listener without tokens unless told
//! `insecure_no_auth`.
//!
//! Not here: which role an HTTP route needs (`rest::auth`), TLS, or per-identity limits.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::error::ServiceError;
use crate::store::Store;
pub use crate::store::tokens::Role;

/// The token a request came with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Identity {
    /// The token's name.
    pub name: String,
    /// What it may do.
    pub role: Role,
}

/// Whether authentication is on (the store holds a token), refreshed when tokens change
/// over REST and every second (`flexstate token` beside a running server).
#[derive(Debug, Clone, Default)]
pub struct Auth {
    enforced: Arc<AtomicBool>,
}

impl Auth {
    /// Whether requests must carry a token.
    pub fn enforced(&self) -> bool {
        self.enforced.load(Ordering::Relaxed)
    }

    /// Re-reads whether the store holds a token.
    pub async fn refresh(&self, store: &Store) -> Result<(), ServiceError> {
        let n = store.token_count().await?;
        self.enforced.store(n > 0, Ordering::Relaxed);
        Ok(())
    }

    /// The identity of a request carrying `secret` (the bearer token, if any) that needs
    /// `need`: `None` while authentication is off; UNAUTHENTICATED without a token or with
    /// one the store does not know (revoked), PERMISSION_DENIED with a role below `need`.
    pub async fn check(
        &self,
        store: &Store,
        secret: Option<&str>,
        need: Role,
    ) -> Result<Option<Identity>, ServiceError> {
        if !self.enforced() {
            return Ok(None);
        }
        let Some(secret) = secret else {
            return Err(ServiceError::Unauthenticated(
                "this server requires a token: send Authorization: Bearer <token>".into(),
            ));
        };
        let Some((name, role)) = store.authenticate(secret).await? else {
            return Err(ServiceError::Unauthenticated(
                "the token is not known (revoked, or mistyped)".into(),
            ));
        };
        if role < need {
            return Err(ServiceError::PermissionDenied(format!(
                "token '{name}' is a {}; this needs {}",
                role.as_str(),
                need.as_str()
            )));
        }
        Ok(Some(Identity { name, role }))
    }
}

/// The secret of an `authorization` value `Bearer <secret>` (the scheme case-insensitive).
pub fn bearer(value: &str) -> Option<&str> {
    let (scheme, secret) = value.split_once(' ')?;
    scheme
        .eq_ignore_ascii_case("bearer")
        .then(|| secret.trim())
        .filter(|s| !s.is_empty())
}
