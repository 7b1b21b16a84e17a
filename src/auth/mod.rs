//! Who a request comes from and what it may do, in one room that REST, the dashboard's pages
//! and gRPC all call (issues 17, 34): authentication is on as soon as the store holds a
//! token, and then every request but the health checks carries one (`Authorization: Bearer
//! …` over HTTP, the `authorization` metadata over gRPC, the dashboard's cookie,
//! [`cookie`]) whose role covers what it asks. With no token a loopback server is open, as
//! the quick start needs.
//!
//! A server with a listener another machine can reach is *locked* for its whole life (the
//! bind rule, issue 34): authentication stays on even when the last token is revoked, so
//! a token rotation (revoke, then create) never opens it, and with no token nothing but
//! the health checks and the login page answers until one is made on the host
//! (`flexstate token create`). `App::start` refuses such a listener without tokens unless
//! told `insecure_no_auth`, the only way to serve it open.
//!
//! A client certificate the TLS handshake verified stands in for a token when its subject
//! is one of the settings' `tls_clients` (`NAME:ROLE:SUBJECT`, compared as parsed names,
//! `dn`); those identities turn authentication on by themselves, and cannot be revoked
//! without a restart. [`limits`] holds the REST request-rate buckets per identity.
//!
//! Not here: which role an HTTP route needs and the middleware asking (`rest::auth`), the
//! TLS handshake (`tls`), the tokens' storage (`store::tokens`), or the per-identity run
//! limit (`AppState::claim`).

pub mod cookie;
pub mod limits;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::dn::DistinguishedName;
use crate::error::ServiceError;
use crate::store::Store;
use crate::store::audit::Actor;
pub use crate::store::tokens::Role;

/// Who a request comes from, once authenticated.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Identity {
    /// The token's name (or the certificate identity's).
    pub name: String,
    /// What it may do.
    pub role: Role,
    /// The client certificate's subject, when that is how it authenticated.
    pub subject: Option<String>,
}

impl Identity {
    /// Who it is in the audit trail: the token's name, or the certificate's subject.
    pub fn actor(&self) -> &str {
        self.subject.as_deref().unwrap_or(&self.name)
    }
}

/// Who made a request or opened a stream: in the extensions of every HTTP request past the
/// token check, and held by every run stream (the audit trail's who and from where, a
/// run's owner).
#[derive(Debug, Clone)]
pub struct Caller {
    /// The authenticated identity (`None` while authentication is off).
    pub identity: Option<Identity>,
    /// The connection it came on.
    pub peer: crate::listen::Peer,
}

impl Caller {
    /// Who, for the audit trail: the token name or certificate subject, else `anonymous`.
    pub fn actor(&self) -> &str {
        self.identity.as_ref().map_or("anonymous", Identity::actor)
    }

    /// Who and from where, for the audit trail.
    pub fn audit_actor(&self) -> Actor {
        Actor {
            who: self.actor().to_owned(),
            address: self
                .peer
                .addr
                .map_or_else(|| "unknown".to_owned(), |a| a.ip().to_string()),
        }
    }

    /// The identity a run it opens is owned by, and its limits are counted for.
    pub fn owner(&self) -> Option<&str> {
        self.identity.as_ref().map(|i| i.name.as_str())
    }

    /// Refuses to let it attach to `run` (resume it, send samples to it, finish it) unless
    /// the run has no owner, it is the owner, it is an admin, or authentication is off:
    /// PERMISSION_DENIED naming the run and its owner.
    pub fn check_owns(&self, run_id: &str, owner: Option<&str>) -> Result<(), ServiceError> {
        let (Some(owner), Some(me)) = (owner, &self.identity) else {
            return Ok(());
        };
        if me.name == owner || me.role == Role::Admin {
            return Ok(());
        }
        Err(ServiceError::PermissionDenied(format!(
            "run {run_id} is owned by '{owner}': only its owner or an admin may resume it, stream into it or finish it"
        )))
    }
}

/// What a request presents: a bearer secret, a verified client-certificate subject.
#[derive(Debug, Clone, Copy, Default)]
pub struct Credentials<'a> {
    /// The `Bearer` secret.
    pub secret: Option<&'a str>,
    /// The verified client certificate's subject.
    pub subject: Option<&'a DistinguishedName>,
}

/// A client certificate's identity from the settings: `NAME:ROLE:SUBJECT`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ClientIdentity {
    /// The name it acts under (as a token's).
    pub name: String,
    /// What it may do.
    pub role: Role,
    /// The certificate subject, compared as a parsed name (`dn`).
    pub subject: DistinguishedName,
}

impl std::str::FromStr for ClientIdentity {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let mut parts = s.splitn(3, ':');
        let (Some(name), Some(role), Some(subject)) = (parts.next(), parts.next(), parts.next())
        else {
            return Err(format!(
                "'{s}': a client identity is NAME:ROLE:SUBJECT, e.g. cell-3:operator:CN=cell-3"
            ));
        };
        if !crate::config::is_valid_id(name) {
            return Err(format!(
                "'{name}': a name is 1–128 letters, digits, '-', '_' or '.'"
            ));
        }
        let subject = subject.parse().map_err(|e| {
            format!(
                "'{s}': its subject is not a distinguished name like CN=cell-3,O=Plant (RFC 4514, the certificate's order): {e}"
            )
        })?;
        Ok(Self {
            name: name.to_owned(),
            role: role.parse()?,
            subject,
        })
    }
}

impl std::fmt::Display for ClientIdentity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}:{}", self.name, self.role.as_str(), self.subject)
    }
}

impl serde::Serialize for ClientIdentity {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for ClientIdentity {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// Whether authentication is on (the server is locked by the bind rule, the store holds a
/// token, or client identities are configured), refreshed when tokens change over REST and
/// every second (`flexstate token` beside a running server).
#[derive(Debug, Clone, Default)]
pub struct Auth {
    enforced: Arc<AtomicBool>,
    /// On whatever the store holds (a reachable listener, served without
    /// `insecure_no_auth`).
    locked: bool,
    clients: Arc<Vec<ClientIdentity>>,
}

impl Auth {
    /// Authentication with these client-certificate identities (which turn it on); with
    /// `locked`, on for good, tokens or not.
    pub fn new(clients: Vec<ClientIdentity>, locked: bool) -> Self {
        Self {
            enforced: Arc::new(AtomicBool::new(locked || !clients.is_empty())),
            locked,
            clients: Arc::new(clients),
        }
    }

    /// Whether authentication stays on with no token (the bind rule).
    pub fn locked(&self) -> bool {
        self.locked
    }

    /// Whether requests must carry a token.
    pub fn enforced(&self) -> bool {
        self.enforced.load(Ordering::Relaxed)
    }

    /// Re-reads whether the store holds a token.
    pub async fn refresh(&self, store: &Store) -> Result<(), ServiceError> {
        let n = store.token_count().await?;
        self.enforced.store(
            self.locked || n > 0 || !self.clients.is_empty(),
            Ordering::Relaxed,
        );
        Ok(())
    }

    /// The identity of a request presenting `creds` that needs `need`: `None` while
    /// authentication is off. A bearer token wins over a certificate. UNAUTHENTICATED
    /// without either, with a token the store does not know (revoked) or a certificate
    /// whose subject is no client identity; PERMISSION_DENIED with a role below `need`.
    pub async fn check(
        &self,
        store: &Store,
        creds: Credentials<'_>,
        need: Role,
    ) -> Result<Option<Identity>, ServiceError> {
        if !self.enforced() {
            return Ok(None);
        }
        let (name, role, subject) = match (creds.secret, creds.subject) {
            (Some(secret), _) => {
                let Some((name, role)) = store.authenticate(secret).await? else {
                    return Err(ServiceError::Unauthenticated(
                        "the token is not known (revoked, or mistyped)".into(),
                    ));
                };
                (name, role, None)
            }
            (None, Some(subject)) => {
                let Some(c) = self.clients.iter().find(|c| c.subject == *subject) else {
                    return Err(ServiceError::Unauthenticated(format!(
                        "client certificate '{subject}' is not one of this server's tls_clients; add it, or send a token"
                    )));
                };
                (c.name.clone(), c.role, Some(subject.to_string()))
            }
            (None, None) => {
                return Err(ServiceError::Unauthenticated(
                    "this server requires a token: send Authorization: Bearer <token> (or a client certificate it knows)".into(),
                ));
            }
        };
        if role < need {
            return Err(ServiceError::PermissionDenied(format!(
                "token '{name}' is a {}; this needs {}",
                role.as_str(),
                need.as_str()
            )));
        }
        Ok(Some(Identity {
            name,
            role,
            subject,
        }))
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
