//! TLS for both listeners (issue 17), with rustls on the `ring` provider (no OpenSSL, no
//! C build beyond ring's): the server's certificate and key come from PEM files that are
//! re-read when they change (checked every second), so a renewed certificate is served to
//! the next handshake while the connections already open keep the session they have.
//! Optionally, client certificates signed by a configured CA are asked for (mutual TLS);
//! a verified certificate's subject, parsed (`dn`), is what `auth` maps to an
//! identity.
//!
//! Also the client side the binary's own clients use (`client::Access`): a rustls client
//! configuration trusting a given CA.
//!
//! What it does not do: re-read the client CA (a restart does), check revocation lists of
//! client certificates, or terminate TLS for anything but our own two listeners.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, SystemTime};

use rustls::crypto::CryptoProvider;
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use rustls::server::{ClientHello, ResolvesServerCert, WebPkiClientVerifier};
use rustls::sign::CertifiedKey;
use tokio::sync::watch;
use tokio_rustls::TlsAcceptor;

/// Why TLS cannot be set up; each names the setting whose file is at fault.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// A file cannot be read or holds no PEM object of the kind wanted.
    #[error("{key} {path}: {reason}")]
    File {
        /// The setting (`tls_cert`, `tls_key`, `tls_client_ca`, `--ca`).
        key: &'static str,
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// The certificate and key do not fit together, or rustls refuses the configuration.
    #[error("{key}: {source}")]
    Rustls {
        /// The setting concerned.
        key: &'static str,
        /// rustls's reason.
        #[source]
        source: rustls::Error,
    },
    /// One of the pair given without the other.
    #[error("tls_cert and tls_key go together: {0} is set, the other is not")]
    Unpaired(&'static str),
    /// Client certificates asked for without TLS.
    #[error("{0} needs tls_cert and tls_key (client certificates come in a TLS handshake)")]
    ClientsWithoutTls(&'static str),
}

/// The crypto provider every TLS configuration here uses: `ring`. rustls deprecates its
/// constructor because ring has no post-quantum key exchange; the alternative, aws-lc-rs,
/// needs CMake and a long C build on every fresh machine. X25519 and the NIST curves
/// remain; revisit when ring gains ML-KEM.
#[allow(deprecated)]
pub fn provider() -> Arc<CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

/// Makes [`provider`] the process's default (the HTTP client looks it up); harmless when
/// one is installed already.
pub fn install_default_provider() {
    let _ = CryptoProvider::install_default(Arc::unwrap_or_clone(provider()));
}

fn file_error(key: &'static str, path: &Path, reason: impl ToString) -> TlsError {
    TlsError::File {
        key,
        path: path.to_owned(),
        reason: reason.to_string(),
    }
}

/// Every certificate in a PEM file (at least one).
pub fn read_certs(
    key: &'static str,
    path: &Path,
) -> Result<Vec<CertificateDer<'static>>, TlsError> {
    let certs = CertificateDer::pem_file_iter(path)
        .map_err(|e| file_error(key, path, e))?
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| file_error(key, path, e))?;
    if certs.is_empty() {
        return Err(file_error(key, path, "no CERTIFICATE block in the file"));
    }
    Ok(certs)
}

fn read_key_pair(cert: &Path, key: &Path) -> Result<CertifiedKey, TlsError> {
    let chain = read_certs("tls_cert", cert)?;
    let private = PrivateKeyDer::from_pem_file(key).map_err(|e| file_error("tls_key", key, e))?;
    CertifiedKey::from_der(chain, private, &provider()).map_err(|source| TlsError::Rustls {
        key: "tls_key",
        source,
    })
}

/// When the pair of files was last modified (either changing means a reload).
fn stamps(cert: &Path, key: &Path) -> Option<(SystemTime, SystemTime)> {
    let m = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
    Some((m(cert)?, m(key)?))
}

/// The server's certificate, replaced when its files change.
#[derive(Debug)]
pub struct ReloadingCert {
    cert_path: PathBuf,
    key_path: PathBuf,
    current: RwLock<Arc<CertifiedKey>>,
    stamp: Mutex<Option<(SystemTime, SystemTime)>>,
}

impl ReloadingCert {
    /// Reads the pair now (an error here stops the start-up).
    pub fn load(cert: &Path, key: &Path) -> Result<Self, TlsError> {
        let stamp = stamps(cert, key);
        Ok(Self {
            current: RwLock::new(Arc::new(read_key_pair(cert, key)?)),
            cert_path: cert.to_owned(),
            key_path: key.to_owned(),
            stamp: Mutex::new(stamp),
        })
    }

    /// Re-reads the pair if either file changed since it was last read; `Ok(true)` when a
    /// new certificate is in use. A pair that does not load (say, the key written after the
    /// certificate) leaves the old one in use and is tried again at the next change.
    pub fn reload_if_changed(&self) -> Result<bool, TlsError> {
        let now = stamps(&self.cert_path, &self.key_path);
        {
            let mut seen = self.stamp.lock().unwrap_or_else(|p| p.into_inner());
            if now.is_none() || *seen == now {
                return Ok(false);
            }
            *seen = now;
        }
        let pair = read_key_pair(&self.cert_path, &self.key_path)?;
        *self.current.write().unwrap_or_else(|p| p.into_inner()) = Arc::new(pair);
        Ok(true)
    }
}

impl ResolvesServerCert for ReloadingCert {
    fn resolve(&self, _hello: ClientHello<'_>) -> Option<Arc<CertifiedKey>> {
        Some(
            self.current
                .read()
                .unwrap_or_else(|p| p.into_inner())
                .clone(),
        )
    }
}

/// What the listeners need to speak TLS.
#[derive(Clone)]
pub struct Tls {
    /// For the HTTP listener (ALPN h2 and http/1.1).
    pub http: TlsAcceptor,
    /// For the gRPC listener (ALPN h2).
    pub grpc: TlsAcceptor,
    /// The certificate both serve.
    pub cert: Arc<ReloadingCert>,
}

impl std::fmt::Debug for Tls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tls").field("cert", &self.cert).finish()
    }
}

impl Tls {
    /// TLS with the certificate and key at these paths; with `client_ca`, client
    /// certificates signed by it are asked for (not required: a client may still
    /// authenticate with a token).
    pub fn new(cert: &Path, key: &Path, client_ca: Option<&Path>) -> Result<Self, TlsError> {
        let cert = Arc::new(ReloadingCert::load(cert, key)?);
        let rustls_err = |key| move |source| TlsError::Rustls { key, source };
        let builder = rustls::ServerConfig::builder_with_provider(provider())
            .with_safe_default_protocol_versions()
            .map_err(rustls_err("tls_cert"))?;
        let builder = match client_ca {
            None => builder.with_no_client_auth(),
            Some(ca) => {
                let mut roots = rustls::RootCertStore::empty();
                for c in read_certs("tls_client_ca", ca)? {
                    roots
                        .add(c)
                        .map_err(|e| file_error("tls_client_ca", ca, e))?;
                }
                let verifier =
                    WebPkiClientVerifier::builder_with_provider(Arc::new(roots), provider())
                        .allow_unauthenticated()
                        .build()
                        .map_err(|e| file_error("tls_client_ca", ca, e))?;
                builder.with_client_cert_verifier(verifier)
            }
        };
        let config = builder.with_cert_resolver(cert.clone());
        let with_alpn = |protocols: &[&[u8]]| {
            let mut c = config.clone();
            c.alpn_protocols = protocols.iter().map(|p| p.to_vec()).collect();
            TlsAcceptor::from(Arc::new(c))
        };
        Ok(Self {
            http: with_alpn(&[b"h2", b"http/1.1"]),
            grpc: with_alpn(&[b"h2"]),
            cert,
        })
    }

    /// Checks the certificate's files every second until shutdown, serving a changed pair
    /// to the next handshake.
    pub fn spawn_reload(&self, mut shutdown: watch::Receiver<bool>) {
        let cert = self.cert.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs(1));
            loop {
                tokio::select! {
                    _ = tick.tick() => match cert.reload_if_changed() {
                        Ok(true) => tracing::info!(cert = %cert.cert_path.display(), "TLS certificate reloaded"),
                        Ok(false) => {}
                        Err(e) => tracing::warn!(error = %e, "TLS certificate changed but does not load; the previous one stays in use"),
                    },
                    _ = shutdown.changed() => break,
                }
            }
        });
    }
}

/// The subject of a DER certificate as a parsed name (`dn`), compared with the client
/// identities' by attribute, never as text.
pub fn subject_of(der: &[u8]) -> Option<crate::dn::DistinguishedName> {
    let (_, cert) = x509_parser::parse_x509_certificate(der).ok()?;
    crate::dn::DistinguishedName::of_x509(cert.subject())
}

/// A rustls client configuration trusting the CAs in `ca` (PEM), for the binary's own
/// clients; ALPN h2 and http/1.1.
pub fn client_config(ca: &Path) -> Result<rustls::ClientConfig, TlsError> {
    let mut roots = rustls::RootCertStore::empty();
    for c in read_certs("--ca", ca)? {
        roots.add(c).map_err(|e| file_error("--ca", ca, e))?;
    }
    let mut config = rustls::ClientConfig::builder_with_provider(provider())
        .with_safe_default_protocol_versions()
        .map_err(|source| TlsError::Rustls {
            key: "--ca",
            source,
        })?
        .with_root_certificates(roots)
        .with_no_client_auth();
    config.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
    Ok(config)
}
