//! A private CA and a server certificate for a run's gRPC (`coordinator certs`): enough for a
//! test cluster or a lab; a site with its own PKI gives its own files instead.

use std::path::Path;
use std::time::{Duration, SystemTime};

use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};

/// Names every server certificate covers besides the given hosts: clients on the server's own
/// host (spawned children, probes) dial loopback.
pub const LOOPBACK_NAMES: [&str; 3] = ["localhost", "127.0.0.1", "::1"];

/// How long the certificates are valid from now.
pub const VALIDITY: Duration = Duration::from_secs(365 * 24 * 3600);

/// A CA certificate and a server certificate it signed, PEM.
pub struct Certs {
    pub ca_pem: String,
    pub server_pem: String,
    pub server_key_pem: String,
}

impl std::fmt::Debug for Certs {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Certs").finish_non_exhaustive()
    }
}

/// Makes a fresh CA (its key is not kept) and a server certificate for `hosts` (DNS names or IP
/// addresses) plus [`LOOPBACK_NAMES`]. ECDSA P-256 keys from the OS's random source.
pub fn make(hosts: &[String]) -> Result<Certs, rcgen::Error> {
    let now = SystemTime::now();
    let ca_key = KeyPair::generate()?;
    let mut ca = CertificateParams::new(Vec::<String>::new())?;
    ca.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca.distinguished_name
        .push(DnType::CommonName, "psqd run CA");
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    ca.not_before = now.into();
    ca.not_after = (now + VALIDITY).into();
    let ca_cert = ca.self_signed(&ca_key)?;
    let issuer = Issuer::new(ca, ca_key);

    let mut names: Vec<String> = hosts.to_vec();
    for n in LOOPBACK_NAMES {
        if !names.iter().any(|h| h == n) {
            names.push(n.to_owned());
        }
    }
    let server_key = KeyPair::generate()?;
    let mut server = CertificateParams::new(names)?;
    server.distinguished_name.push(
        DnType::CommonName,
        hosts.first().map_or("localhost", String::as_str),
    );
    server.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    server.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth];
    server.not_before = now.into();
    server.not_after = (now + VALIDITY).into();
    let server_cert = server.signed_by(&server_key, &issuer)?;
    Ok(Certs {
        ca_pem: ca_cert.pem(),
        server_pem: server_cert.pem(),
        server_key_pem: server_key.serialize_pem(),
    })
}

/// File names [`write`] uses in its directory.
pub const CA_FILE: &str = "ca.pem";
pub const CERT_FILE: &str = "server.pem";
pub const KEY_FILE: &str = "server.key";

/// Writes `ca.pem`, `server.pem` (0644) and `server.key` (0600) into `dir`, creating it. Refuses,
/// before writing anything, when any of the three exists: certificates a run trusts are never
/// replaced by accident.
pub fn write(dir: &Path, certs: &Certs) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    for name in [CA_FILE, CERT_FILE, KEY_FILE] {
        let path = dir.join(name);
        if path.exists() {
            return Err(std::io::Error::new(
                std::io::ErrorKind::AlreadyExists,
                format!(
                    "{} exists; remove it or choose another --out",
                    path.display()
                ),
            ));
        }
    }
    for (name, text, mode) in [
        (CA_FILE, &certs.ca_pem, 0o644),
        (CERT_FILE, &certs.server_pem, 0o644),
        (KEY_FILE, &certs.server_key_pem, 0o600),
    ] {
        psqd_core::durable::write_new_synced_with_mode(&dir.join(name), text.as_bytes(), mode)?;
    }
    psqd_core::durable::sync_dir(dir)
}
