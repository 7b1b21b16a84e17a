//! The dashboard's login: a form that takes a token once and keeps it in an HttpOnly,
//! SameSite=Strict cookie (Secure over TLS), so the pages' scripts never hold it and it is
//! never in a URL. `rest::auth` reads the cookie (`auth::cookie`) when a request has no `Authorization`
//! header; a cross-site request does not carry it.
//!
//! Not here: sessions of our own. The cookie is the token itself: revoking the token logs
//! every browser using it out on its next request.

use axum::Form;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{Html, IntoResponse, Response};
use serde::Deserialize;

use super::escape;
use crate::auth::cookie::SESSION_COOKIE;
use crate::auth::{Credentials, Role};
use crate::listen::Peer;
use crate::service::AppState;

/// The login form's fields.
#[derive(Debug, Deserialize)]
pub struct LoginForm {
    token: String,
}

fn form_page(message: Option<&str>, status: StatusCode) -> Response {
    let message = message.map_or_else(String::new, |m| {
        format!(r#"<p class="error" role="alert">{}</p>"#, escape(m))
    });
    let html = format!(
        r#"<!doctype html>
<html lang="en">
<head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>Log in · flexstate</title><link rel="icon" href="data:,"><link rel="stylesheet" href="/assets/style.css"></head>
<body data-page="login"><main class="login">
<h1>flexstate</h1>
<p>This server requires a token. A reader token is enough to look at runs, robots and banks.</p>
{message}
<form method="post" action="/login">
<label for="token">Token</label>
<input id="token" name="token" type="password" autocomplete="current-password" required>
<button type="submit">Log in</button>
</form>
</main></body></html>
"#
    );
    (status, Html(html)).into_response()
}

/// `GET /login`.
pub async fn form(State(s): State<AppState>) -> Response {
    if !s.auth.enforced() {
        return see_other("/", None);
    }
    form_page(None, StatusCode::OK)
}

/// `POST /login`: checks the token as a reader's and sets the cookie.
pub async fn login(
    State(s): State<AppState>,
    peer: Option<axum::Extension<Peer>>,
    f: Result<Form<LoginForm>, axum::extract::rejection::FormRejection>,
) -> Response {
    let Ok(Form(f)) = f else {
        return form_page(Some("Enter a token."), StatusCode::UNPROCESSABLE_ENTITY);
    };
    let secret = f.token.trim();
    let peer = peer.map(|p| p.0).unwrap_or_default();
    let creds = Credentials {
        secret: Some(secret),
        subject: None,
    };
    match s.auth.check(&s.store, creds, Role::Reader).await {
        Ok(_) if !secret.is_empty() && secret.chars().all(|c| c.is_ascii_graphic()) => {
            let secure = if peer.tls { "; Secure" } else { "" };
            let cookie = format!(
                "{SESSION_COOKIE}={secret}; Path=/; HttpOnly; SameSite=Strict; Max-Age=2592000{secure}"
            );
            see_other("/", Some(cookie))
        }
        Ok(_) => form_page(Some("That is not a token."), StatusCode::UNAUTHORIZED),
        Err(e) => {
            // Guessing tokens here costs the address's bucket, as on the API.
            let anonymous = crate::auth::Caller {
                identity: None,
                peer,
            };
            let e = s.rate.check(&anonymous).err().unwrap_or(e);
            form_page(Some(&e.client_message()), e.http_status())
        }
    }
}

/// `POST /logout`: clears the cookie.
pub async fn logout() -> Response {
    see_other(
        "/login",
        Some(format!(
            "{SESSION_COOKIE}=; Path=/; HttpOnly; SameSite=Strict; Max-Age=0"
        )),
    )
}

fn see_other(to: &str, cookie: Option<String>) -> Response {
    let mut r = (StatusCode::SEE_OTHER, [(header::LOCATION, to.to_owned())]).into_response();
    if let Some(c) = cookie
        && let Ok(v) = c.parse()
    {
        r.headers_mut().insert(header::SET_COOKIE, v);
    }
    r
}
