//! The service's one error type, mapped once to a gRPC status with google.rpc error details
//! (tonic-types) and once to an RFC 9457 problem+json response. The README's error table
//! lists every variant with both codes.

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use thiserror::Error;
use tonic::Code;
use tonic_types::{ErrorDetails, StatusExt};

use crate::config::ConfigError;
use crate::store::StoreError;

/// Why a request or a stream failed.
#[derive(Debug, Error)]
pub enum ServiceError {
    /// A field of the request is wrong (NaN, wrong count, bad seq, malformed config, …).
    #[error("{field}: {reason}")]
    InvalidArgument {
        /// The field, as a path into the request (`samples.samples[3].seq`).
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// A robot, bank, revision or run does not exist.
    #[error("{what} '{id}' not found")]
    NotFound {
        /// Its kind.
        what: &'static str,
        /// Its id.
        id: String,
    },
    /// The id is taken.
    #[error("{what} '{id}' already exists")]
    AlreadyExists {
        /// Its kind.
        what: &'static str,
        /// Its id.
        id: String,
    },
    /// The request does not fit the current state (samples before Start, resuming a
    /// finished run, a bank that does not fit the robot, …).
    #[error("{subject}: {reason}")]
    FailedPrecondition {
        /// What it is about.
        subject: String,
        /// What does not hold.
        reason: String,
    },
    /// An If-Match precondition failed (REST only; gRPC: ABORTED).
    #[error("{subject} is at revision {current}; the request expected {expected}")]
    RevisionMismatch {
        /// What it is about.
        subject: String,
        /// What the request expected (`revision 3`, or the If-Match that names none).
        expected: String,
        /// Latest revision.
        current: u64,
    },
    /// An update without If-Match (REST 428).
    #[error("{0}: send If-Match with the ETag of the revision you edited")]
    PreconditionRequired(String),
    /// A body in a format the endpoint does not read (REST 415; gRPC: INVALID_ARGUMENT).
    #[error("Content-Type {0} is not accepted: send application/json or application/toml")]
    UnsupportedMediaType(String),
    /// A limit was reached (bank size, runs, unread estimates, run duration, body size).
    #[error("{subject}: {reason}")]
    ResourceExhausted {
        /// Which limit.
        subject: String,
        /// What was asked for and what is allowed.
        reason: String,
    },
    /// A request-rate limit was reached (REST 429 with `Retry-After`).
    #[error("{subject}: over its request rate; retry in {retry_after_s} s")]
    RateLimited {
        /// Whose rate (a token, a client address).
        subject: String,
        /// When a request would be let through again, s (at least 1).
        retry_after_s: u64,
    },
    /// The stream was idle for longer than the idle timeout.
    #[error("no frame for {0} s: the run is interrupted; resume it with Resume")]
    IdleTimeout(f64),
    /// The client closed its side of a run stream without `Finish` (gRPC only).
    #[error("{0}")]
    Cancelled(String),
    /// No token, or one the store does not know (REST 401 with `WWW-Authenticate`).
    #[error("{0}")]
    Unauthenticated(String),
    /// The token's role does not cover the request (REST 403).
    #[error("{0}")]
    PermissionDenied(String),
    /// The service is shutting down or its store is not available; retry (or resume).
    #[error("{0}")]
    Unavailable(String),
    /// Another node streams the run and its lease has not expired: retry after the delay.
    #[error("{message}; retry in {:.1} s", retry_after.as_secs_f64())]
    Leased {
        /// Whose lease it is.
        message: String,
        /// Until the lease expires.
        retry_after: std::time::Duration,
    },
    /// A bug or a corrupt store.
    #[error("internal error: {0}")]
    Internal(String),
}

impl ServiceError {
    /// An INVALID_ARGUMENT for `field`.
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::InvalidArgument {
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// A FAILED_PRECONDITION about `subject`.
    pub fn precondition(subject: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::FailedPrecondition {
            subject: subject.into(),
            reason: reason.into(),
        }
    }

    /// A RESOURCE_EXHAUSTED for `subject`.
    pub fn exhausted(subject: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::ResourceExhausted {
            subject: subject.into(),
            reason: reason.into(),
        }
    }

    /// A configuration error inside the request body, its keys prefixed by `prefix`.
    pub fn config(prefix: &str, e: ConfigError) -> Self {
        match e {
            ConfigError::Invalid { field, reason } => {
                Self::invalid(format!("{prefix}{field}"), reason)
            }
            ConfigError::TooLarge { size, max } => Self::exhausted(
                prefix.trim_end_matches('.'),
                format!("{size} bytes; at most {max}"),
            ),
            ConfigError::Model(m) => match m.field() {
                Some(f) => Self::invalid(format!("{prefix}{f}"), m.to_string()),
                None => Self::invalid(prefix.trim_end_matches('.'), m.to_string()),
            },
            other => Self::invalid(prefix.trim_end_matches('.'), other.to_string()),
        }
    }

    /// The gRPC code.
    pub fn code(&self) -> Code {
        match self {
            Self::InvalidArgument { .. } | Self::UnsupportedMediaType(_) => Code::InvalidArgument,
            Self::NotFound { .. } => Code::NotFound,
            Self::AlreadyExists { .. } => Code::AlreadyExists,
            Self::FailedPrecondition { .. } | Self::PreconditionRequired(_) => {
                Code::FailedPrecondition
            }
            Self::RevisionMismatch { .. } => Code::Aborted,
            Self::ResourceExhausted { .. } | Self::RateLimited { .. } => Code::ResourceExhausted,
            Self::IdleTimeout(_) => Code::DeadlineExceeded,
            Self::Cancelled(_) => Code::Cancelled,
            Self::Unauthenticated(_) => Code::Unauthenticated,
            Self::PermissionDenied(_) => Code::PermissionDenied,
            Self::Unavailable(_) | Self::Leased { .. } => Code::Unavailable,
            Self::Internal(_) => Code::Internal,
        }
    }

    /// The HTTP status.
    pub fn http_status(&self) -> StatusCode {
        match self {
            Self::InvalidArgument { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            Self::NotFound { .. } => StatusCode::NOT_FOUND,
            Self::AlreadyExists { .. } => StatusCode::CONFLICT,
            Self::FailedPrecondition { .. } => StatusCode::CONFLICT,
            Self::RevisionMismatch { .. } => StatusCode::PRECONDITION_FAILED,
            Self::PreconditionRequired(_) => StatusCode::PRECONDITION_REQUIRED,
            Self::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            Self::ResourceExhausted { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            Self::RateLimited { .. } => StatusCode::TOO_MANY_REQUESTS,
            Self::IdleTimeout(_) => StatusCode::REQUEST_TIMEOUT,
            // Never answered over REST; the conventional "client closed" would be 499.
            Self::Cancelled(_) => StatusCode::CONFLICT,
            Self::Unauthenticated(_) => StatusCode::UNAUTHORIZED,
            Self::PermissionDenied(_) => StatusCode::FORBIDDEN,
            Self::Unavailable(_) | Self::Leased { .. } => StatusCode::SERVICE_UNAVAILABLE,
            Self::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// The gRPC status, with google.rpc details naming the field, precondition or quota.
    /// Whatever it echoes of the request is cut to [`MAX_ECHO_BYTES`] (message and each
    /// detail), so an absurd identifier never makes the status larger than a client's
    /// metadata limit (16 KiB by default).
    pub fn to_status(&self) -> tonic::Status {
        let msg = truncated(&self.client_message(), 4 * MAX_ECHO_BYTES);
        let t = |s: &str| truncated(s, MAX_ECHO_BYTES);
        let details = match self {
            Self::InvalidArgument { field, reason } => {
                ErrorDetails::with_bad_request_violation(t(field), t(reason))
            }
            Self::NotFound { what, id } | Self::AlreadyExists { what, id } => {
                ErrorDetails::with_resource_info(*what, t(id), "", msg.clone())
            }
            Self::FailedPrecondition { subject, reason } => {
                ErrorDetails::with_precondition_failure_violation("STATE", t(subject), t(reason))
            }
            Self::ResourceExhausted { subject, reason } => {
                ErrorDetails::with_quota_failure_violation(t(subject), t(reason))
            }
            Self::Unavailable(_) => {
                ErrorDetails::with_retry_info(Some(std::time::Duration::from_secs(1)))
            }
            Self::RateLimited { retry_after_s, .. } => {
                ErrorDetails::with_retry_info(Some(std::time::Duration::from_secs(*retry_after_s)))
            }
            Self::Leased { retry_after, .. } => ErrorDetails::with_retry_info(Some(*retry_after)),
            _ => ErrorDetails::new(),
        };
        tonic::Status::with_error_details(self.code(), msg, details)
    }
}

impl ServiceError {
    /// What the client is told. An internal error's cause (a database's text, a path, a
    /// panic) is logged here with a fresh correlation id, and the client gets only the id:
    /// the one place both edges (gRPC status, problem+json) take their message from.
    pub fn client_message(&self) -> String {
        match self {
            Self::Internal(cause) => {
                let id = uuid::Uuid::new_v4().simple().to_string();
                tracing::error!(error_id = %id, cause = %cause, "internal error");
                format!("internal error (error id {id}); the cause is in the server's log")
            }
            other => other.to_string(),
        }
    }
}

/// Most bytes of one echoed value (a field path, an id, a reason) in an error.
pub const MAX_ECHO_BYTES: usize = 512;

/// `s` cut to at most `max` bytes on a character boundary, saying how long it was.
pub fn truncated(s: &str, max: usize) -> String {
    if s.len() <= max {
        return s.to_owned();
    }
    let mut end = max.saturating_sub(32);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}… ({} bytes)", &s[..end], s.len())
}

impl From<StoreError> for ServiceError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::NotFound { what, id } => Self::NotFound { what, id },
            StoreError::Exists { what, id } => Self::AlreadyExists { what, id },
            StoreError::RevisionMismatch {
                what,
                id,
                expected,
                current,
            } => Self::RevisionMismatch {
                subject: format!("{what} '{id}'"),
                expected: format!("revision {expected}"),
                current,
            },
            StoreError::WriterGone => Self::Unavailable("the store is shutting down".into()),
            StoreError::Lease(e) => e.into(),
            StoreError::Database(sqlx::Error::PoolTimedOut) => {
                Self::Unavailable("the database is busy; retry".into())
            }
            StoreError::Database(e) if store_unavailable(&e) => {
                // The database's words (with paths) go to the log, not to the client.
                let id = uuid::Uuid::new_v4().simple().to_string();
                tracing::error!(error_id = %id, error = %e, "the store cannot take the request");
                Self::Unavailable(format!(
                    "the store cannot take writes right now (error id {id}); retry later"
                ))
            }
            other => Self::Internal(other.to_string()),
        }
    }
}

impl From<crate::store::LeaseError> for ServiceError {
    fn from(e: crate::store::LeaseError) -> Self {
        use crate::store::LeaseError;
        match e {
            LeaseError::Held { retry_after, .. } => Self::Leased {
                message: e.to_string(),
                retry_after,
            },
            LeaseError::Lost { ref run_id, .. } => {
                Self::precondition(format!("run {run_id}"), e.to_string())
            }
        }
    }
}

/// Whether a database error is the store being unable to work for now (a full, read-only
/// or failing disk, a lock, a lost connection), not a bad request or a bug. SQLite: the
/// primary result codes SQLITE_BUSY (5), LOCKED (6), NOMEM (7), READONLY (8), IOERR (10),
/// FULL (13) and CANTOPEN (14). PostgreSQL (a five-character SQLSTATE): classes 08
/// (connection), 53 (insufficient resources), 57 (operator intervention: a shutdown) and
/// 58 (system error), serialization failures and deadlocks (40001, 40P01). And I/O errors.
fn store_unavailable(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Io(_) => true,
        sqlx::Error::Database(db) => {
            let Some(code) = db.code() else {
                return false;
            };
            if db
                .try_downcast_ref::<sqlx::postgres::PgDatabaseError>()
                .is_some()
            {
                matches!(code.get(..2), Some("08" | "53" | "57" | "58"))
                    || code == "40001"
                    || code == "40P01"
            } else {
                code.parse::<i64>()
                    .is_ok_and(|c| matches!(c & 0xff, 5 | 6 | 7 | 8 | 10 | 13 | 14))
            }
        }
        _ => false,
    }
}

impl From<ServiceError> for tonic::Status {
    fn from(e: ServiceError) -> Self {
        e.to_status()
    }
}

/// An RFC 9457 problem document.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct Problem {
    /// A URI naming the problem type (`about:blank` plus `title` for the generic ones).
    #[serde(rename = "type")]
    pub kind: String,
    /// Short summary of the problem type.
    pub title: String,
    /// The HTTP status.
    pub status: u16,
    /// What went wrong this time.
    pub detail: String,
    /// The request field at fault, when one is.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
    /// The gRPC code of the same error (the README's table).
    pub grpc_code: String,
}

impl ServiceError {
    /// The problem+json document.
    pub fn problem(&self) -> Problem {
        let status = self.http_status();
        let slug = format!("{:?}", self.code());
        Problem {
            kind: format!("https://flexstate.dev/problems/{}", slug.to_lowercase()),
            title: status.canonical_reason().unwrap_or("Error").to_owned(),
            status: status.as_u16(),
            detail: truncated(&self.client_message(), 4 * MAX_ECHO_BYTES),
            field: match self {
                Self::InvalidArgument { field, .. } => Some(truncated(field, MAX_ECHO_BYTES)),
                _ => None,
            },
            grpc_code: slug,
        }
    }
}

impl IntoResponse for Problem {
    fn into_response(self) -> Response {
        let status = StatusCode::from_u16(self.status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
        let body = serde_json::to_string(&self).unwrap_or_default();
        (
            status,
            [(axum::http::header::CONTENT_TYPE, "application/problem+json")],
            body,
        )
            .into_response()
    }
}

impl IntoResponse for ServiceError {
    fn into_response(self) -> Response {
        let mut r = self.problem().into_response();
        if matches!(self, Self::Unauthenticated(_)) {
            r.headers_mut().insert(
                axum::http::header::WWW_AUTHENTICATE,
                axum::http::HeaderValue::from_static("Bearer realm=\"flexstate\""),
            );
        }
        // The same delay the gRPC status's RetryInfo gives.
        let retry_after_s = match self {
            Self::Unavailable(_) => Some(1),
            Self::Leased { retry_after, .. } => Some(retry_after.as_secs().max(1)),
            Self::RateLimited { retry_after_s, .. } => Some(retry_after_s),
            _ => None,
        };
        if let Some(s) = retry_after_s {
            r.headers_mut().insert(
                axum::http::header::RETRY_AFTER,
                axum::http::HeaderValue::from(s),
            );
        }
        r
    }
}
