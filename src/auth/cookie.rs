//! The dashboard's session cookie: the token itself, in an HttpOnly, SameSite=Strict
//! cookie the login form sets (`web`), read back here for the token check of every HTTP
//! request that has no `Authorization` header.
//!
//! Not here: sessions of our own (revoking the token logs every browser using it out).

use axum::http::{HeaderMap, header};

/// The cookie holding the dashboard's token.
pub const SESSION_COOKIE: &str = "flexstate_token";

/// The token in a request's `Cookie` header, if any.
pub fn session_secret(headers: &HeaderMap) -> Option<&str> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('='))
        .find(|(k, _)| *k == SESSION_COOKIE)
        .map(|(_, v)| v.trim())
        .filter(|v| !v.is_empty())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_session_cookie_is_found_among_others() {
        let mut h = HeaderMap::new();
        h.append(
            header::COOKIE,
            "a=1; flexstate_token=abc ; b=2".parse().unwrap(),
        );
        assert_eq!(session_secret(&h), Some("abc"));
        let mut h = HeaderMap::new();
        h.append(header::COOKIE, "flexstate_token=".parse().unwrap());
        assert_eq!(session_secret(&h), None);
        assert_eq!(session_secret(&HeaderMap::new()), None);
    }
}
