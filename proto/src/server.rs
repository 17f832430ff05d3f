//! What the two gRPC servers of pushgen (the coordinator and the policy server) share besides
//! the bearer token ([`crate::auth`]): their TLS identity.

use std::path::Path;
use tonic::transport::{Identity, ServerTlsConfig};

/// PEM files of a server's TLS identity.
#[derive(Debug, Clone)]
pub struct TlsFiles {
    /// Certificate chain, PEM.
    pub cert_pem: Vec<u8>,
    /// Private key, PEM.
    pub key_pem: Vec<u8>,
}

impl TlsFiles {
    /// Reads the certificate chain and the key (`--tls-cert`, `--tls-key`); an error names the
    /// file.
    pub fn read(cert: &Path, key: &Path) -> Result<Self, String> {
        let read = |p: &Path| std::fs::read(p).map_err(|e| format!("reading {}: {e}", p.display()));
        Ok(Self {
            cert_pem: read(cert)?,
            key_pem: read(key)?,
        })
    }

    /// The tonic server configuration of this identity (installs the process's rustls crypto
    /// provider first, as every TLS endpoint must).
    pub fn server_config(&self) -> ServerTlsConfig {
        crate::client::install_crypto_provider();
        ServerTlsConfig::new().identity(Identity::from_pem(&self.cert_pem, &self.key_pem))
    }
}
