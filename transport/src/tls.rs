//! TLS for psqd's gRPC (rustls through tonic): a server's certificate and key, a client's CA.
//!
//! A run with TLS serves every gRPC server (coordinator, learner) over TLS, loopback included,
//! and every client — actors, the learner, `coordinator status` — verifies the server against the
//! run's CA only (no system roots). The files are PEM; each is read and checked when the run
//! starts, so a missing or wrong file is an error naming it, not a failed handshake later.

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use rustls_pki_types::pem::PemObject;
use rustls_pki_types::{CertificateDer, PrivateKeyDer};
use tonic::transport::{Certificate, ClientTlsConfig, Identity, ServerTlsConfig};

/// Why TLS material could not be used.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    #[error("cannot read {what} {path}: {source}")]
    Read {
        what: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{what} {path} holds no PEM {expected}")]
    NoPem {
        what: &'static str,
        path: PathBuf,
        expected: &'static str,
    },
    #[error("{what} {path}: {detail}")]
    Bad {
        what: &'static str,
        path: PathBuf,
        detail: String,
    },
}

fn read(what: &'static str, path: &Path) -> Result<Vec<u8>, TlsError> {
    std::fs::read(path).map_err(|source| TlsError::Read {
        what,
        path: path.to_owned(),
        source,
    })
}

/// Certificates in a PEM file: at least one, all parseable.
fn certificates(what: &'static str, path: &Path, pem: &[u8]) -> Result<usize, TlsError> {
    let mut n = 0;
    for cert in CertificateDer::pem_slice_iter(pem) {
        cert.map_err(|e| TlsError::Bad {
            what,
            path: path.to_owned(),
            detail: format!("not a PEM certificate: {e}"),
        })?;
        n += 1;
    }
    if n == 0 {
        return Err(TlsError::NoPem {
            what,
            path: path.to_owned(),
            expected: "certificate",
        });
    }
    Ok(n)
}

/// An error and its sources, `: `-joined (tonic's own message is often only "transport error").
pub(crate) fn chain(e: &dyn std::error::Error) -> String {
    let mut out = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        out.push_str(": ");
        out.push_str(&s.to_string());
        source = s.source();
    }
    out
}

/// A server's identity: its certificate chain and private key, PEM.
#[derive(Clone, PartialEq, Eq)]
pub struct ServerTls {
    cert_pem: Arc<[u8]>,
    key_pem: Arc<[u8]>,
    /// Where they came from (for messages; the key's bytes are never printed).
    cert_path: PathBuf,
}

impl fmt::Debug for ServerTls {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ServerTls")
            .field("cert", &self.cert_path)
            .field("key", &"<redacted>")
            .finish()
    }
}

impl ServerTls {
    /// Reads and checks a certificate chain and its private key.
    pub fn read(cert: &Path, key: &Path) -> Result<Self, TlsError> {
        let cert_pem = read("the TLS certificate", cert)?;
        certificates("the TLS certificate", cert, &cert_pem)?;
        let key_pem = read("the TLS key", key)?;
        PrivateKeyDer::from_pem_slice(&key_pem).map_err(|e| TlsError::Bad {
            what: "the TLS key",
            path: key.to_owned(),
            detail: format!("not a PEM private key (PKCS#8, PKCS#1 or SEC1): {e}"),
        })?;
        let tls = Self {
            cert_pem: cert_pem.into(),
            key_pem: key_pem.into(),
            cert_path: cert.to_owned(),
        };
        // Let rustls check that the key belongs to the certificate, now rather than at the
        // first handshake.
        tonic::transport::Server::builder()
            .tls_config(tls.config())
            .map_err(|e| TlsError::Bad {
                what: "the TLS certificate and key",
                path: cert.to_owned(),
                detail: chain(&e),
            })?;
        Ok(tls)
    }

    /// The tonic server configuration.
    pub fn config(&self) -> ServerTlsConfig {
        ServerTlsConfig::new().identity(Identity::from_pem(&*self.cert_pem, &*self.key_pem))
    }
}

/// What a client trusts: the run's CA certificates, PEM.
#[derive(Clone, PartialEq, Eq)]
pub struct ClientTls {
    ca_pem: Arc<[u8]>,
    ca_path: PathBuf,
}

impl fmt::Debug for ClientTls {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ClientTls")
            .field("ca", &self.ca_path)
            .finish()
    }
}

impl ClientTls {
    /// Reads and checks a CA file (one or more PEM certificates).
    pub fn read(ca: &Path) -> Result<Self, TlsError> {
        let ca_pem = read("the TLS CA", ca)?;
        certificates("the TLS CA", ca, &ca_pem)?;
        Ok(Self {
            ca_pem: ca_pem.into(),
            ca_path: ca.to_owned(),
        })
    }

    /// Reads the CA at `path` when one is given.
    pub fn read_opt(ca: Option<&Path>) -> Result<Option<Self>, TlsError> {
        ca.map(Self::read).transpose()
    }

    /// The CA file this was read from.
    pub fn path(&self) -> &Path {
        &self.ca_path
    }

    /// The tonic client configuration: the run's CA as the only root; the server's name is
    /// the host of the address dialled (a name or an IP address, as its certificate lists it).
    pub fn config(&self) -> ClientTlsConfig {
        ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&*self.ca_pem))
    }
}

/// Why the TLS handshake behind `err` refused the server's certificate (it names another
/// host, is signed by another CA, has expired), if that is what failed: such a connect is
/// not retried, since the same server gives the same answer.
pub fn refused_certificate(err: &(dyn std::error::Error + 'static)) -> Option<String> {
    let mut cause = Some(err);
    while let Some(e) = cause {
        let tls = e.downcast_ref::<rustls::Error>().or_else(|| {
            e.downcast_ref::<std::io::Error>()
                .and_then(|io| io.get_ref())
                .and_then(|inner| inner.downcast_ref::<rustls::Error>())
        });
        if let Some(rustls::Error::InvalidCertificate(why)) = tls {
            return Some(format!("{why:?}"));
        }
        cause = e.source();
    }
    None
}

/// `HOST:PORT` as a URL: `https://` with TLS, `http://` without; full URLs pass through.
pub fn url(addr: &str, tls: bool) -> String {
    if addr.contains("://") {
        addr.to_owned()
    } else if tls {
        format!("https://{addr}")
    } else {
        format!("http://{addr}")
    }
}

/// An endpoint for `addr`, with the client's TLS when it has one.
pub fn endpoint(
    addr: &str,
    tls: Option<&ClientTls>,
) -> Result<tonic::transport::Endpoint, tonic::transport::Error> {
    let endpoint = tonic::transport::Endpoint::from_shared(url(addr, tls.is_some()))?;
    match tls {
        Some(tls) => endpoint.tls_config(tls.config()),
        None => Ok(endpoint),
    }
}
