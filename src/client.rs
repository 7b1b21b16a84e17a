//! How the binary's own clients (`loadgen`, and `demo` against its server) reach a
//! flexstate server: plain or over TLS trusting a given CA, with or without an API token.
//! One [`Access`] gives both the HTTP client (the token as a default `Authorization`
//! header) and the gRPC channel (the token added to each call's metadata).
//!
//! What it does not do: client certificates (mutual TLS is for cell controllers; the
//! Python example shows it), or retries.

use std::path::PathBuf;

use tonic::transport::{Certificate, Channel, ClientTlsConfig};

use crate::grpc::proto::estimation_service_client::EstimationServiceClient;

/// A client's way in.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct Access {
    /// CA certificate (PEM) to trust for an `https://` server.
    #[arg(long)]
    pub ca: Option<PathBuf>,
    /// API token: an operator's for run streams, an admin's to store the robot and bank
    /// first.
    #[arg(long, env = "FLEXSTATE_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
}

impl Access {
    /// The HTTP client: trusting `ca` when given, sending the token with every request.
    pub fn http(&self) -> anyhow::Result<reqwest::Client> {
        crate::tls::install_default_provider();
        let mut builder = reqwest::Client::builder();
        if let Some(ca) = &self.ca {
            builder = builder.tls_backend_preconfigured(crate::tls::client_config(ca)?);
        }
        if let Some(t) = &self.token {
            let mut headers = reqwest::header::HeaderMap::new();
            let mut value = reqwest::header::HeaderValue::from_str(&format!("Bearer {t}"))?;
            value.set_sensitive(true);
            headers.insert(reqwest::header::AUTHORIZATION, value);
            builder = builder.default_headers(headers);
        }
        Ok(builder.build()?)
    }

    /// A gRPC client of `url` (`https://…` needs `ca`).
    pub async fn grpc(&self, url: &str) -> anyhow::Result<EstimationServiceClient<Channel>> {
        let mut endpoint = Channel::from_shared(url.to_owned())?;
        if let Some(ca) = &self.ca {
            let pem =
                std::fs::read(ca).map_err(|e| anyhow::anyhow!("--ca {}: {e}", ca.display()))?;
            endpoint = endpoint
                .tls_config(ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem)))?;
        }
        let channel = endpoint
            .connect()
            .await
            .map_err(|e| anyhow::anyhow!("{url}: {e:?}"))?;
        Ok(EstimationServiceClient::new(channel))
    }

    /// `message` as a call carrying the token.
    pub fn request<T>(&self, message: T) -> anyhow::Result<tonic::Request<T>> {
        let mut r = tonic::Request::new(message);
        if let Some(t) = &self.token {
            r.metadata_mut()
                .insert("authorization", format!("Bearer {t}").parse()?);
        }
        Ok(r)
    }
}
