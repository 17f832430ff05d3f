//! Connecting to the coordinator or the policy server: a channel (plain or TLS), and the
//! service clients (`Campaigns`, `Workers`, `PushPolicy`) with a bearer-token interceptor
//! that adds `authorization: Bearer <token>` to every call.
//!
//! ```no_run
//! # async fn demo() -> Result<(), Box<dyn std::error::Error>> {
//! let mut campaigns = pushgen_proto::connect_campaigns("http://127.0.0.1:7070", "secret", None).await?;
//! let spec = pushgen_proto::CampaignSpec::smoke().with_no_train();
//! let id = campaigns
//!     .submit_campaign(pushgen_proto::v1::SubmitCampaignRequest { spec: Some(spec.to_proto()) })
//!     .await?
//!     .into_inner()
//!     .campaign_id;
//! # let _ = id; Ok(()) }
//! ```

use crate::policy_v1::push_policy_client::PushPolicyClient;
use crate::v1::campaigns_client::CampaignsClient;
use crate::v1::workers_client::WorkersClient;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

/// Makes aws-lc-rs rustls's process-wide crypto provider (idempotent). The workspace links two
/// providers (ring through tonic, aws-lc-rs through object_store), and rustls refuses to pick
/// one on its own, so every TLS client and server calls this first.
pub fn install_crypto_provider() {
    let _ = rustls::crypto::aws_lc_rs::default_provider().install_default();
}

/// Largest message either side accepts (a report job's inputs list every artifact).
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;

/// Errors connecting to the coordinator.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The endpoint is not a valid URI.
    #[error("invalid coordinator endpoint {endpoint:?}: {source}")]
    Endpoint {
        /// What was given.
        endpoint: String,
        /// Why it is invalid.
        source: tonic::transport::Error,
    },
    /// The token cannot go in an HTTP header.
    #[error("the token must be printable ASCII without spaces")]
    BadToken,
    /// The connection failed.
    #[error("cannot connect to the coordinator at {endpoint}: {source}")]
    Connect {
        /// Where.
        endpoint: String,
        /// Why.
        source: tonic::transport::Error,
    },
}

/// TLS settings of a client.
#[derive(Debug, Clone, Default)]
pub struct ClientTls {
    /// PEM of the CA (or self-signed certificate) to trust; `None` trusts nothing extra.
    pub ca_pem: Option<Vec<u8>>,
    /// The server name to verify (default: the endpoint's host).
    pub domain: Option<String>,
}

/// Adds `authorization: Bearer <token>` to every request.
#[derive(Debug, Clone)]
pub struct BearerToken {
    value: MetadataValue<Ascii>,
}

impl BearerToken {
    /// An interceptor for `token`.
    pub fn new(token: &str) -> Result<Self, ClientError> {
        let value = format!("Bearer {}", token.trim())
            .parse()
            .map_err(|_| ClientError::BadToken)?;
        if token.trim().is_empty() || token.trim().contains(char::is_whitespace) {
            return Err(ClientError::BadToken);
        }
        Ok(Self { value })
    }
}

impl Interceptor for BearerToken {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        req.metadata_mut()
            .insert("authorization", self.value.clone());
        Ok(req)
    }
}

/// A channel whose every call carries the bearer token.
pub type AuthChannel = InterceptedService<Channel, BearerToken>;

/// Connects to `endpoint` (`http://host:port`, `https://host:port`, or `host:port`, which
/// means http, or https when `tls` is given).
pub async fn connect(endpoint: &str, tls: Option<ClientTls>) -> Result<Channel, ClientError> {
    let uri = if endpoint.contains("://") {
        endpoint.to_string()
    } else if tls.is_some() {
        format!("https://{endpoint}")
    } else {
        format!("http://{endpoint}")
    };
    let bad = |source| ClientError::Endpoint {
        endpoint: endpoint.to_string(),
        source,
    };
    // HTTP/2 keepalive pings find a dead connection (a peer that vanished without a reset:
    // a host whose address changed, a cable pulled while the server restarted) within
    // 15 s, so the channel reconnects instead of waiting on it for TCP's retransmission
    // timeout (many minutes).
    let mut ep = Endpoint::from_shared(uri.clone())
        .map_err(bad)?
        .tcp_nodelay(true)
        .connect_timeout(std::time::Duration::from_secs(10))
        .http2_keep_alive_interval(std::time::Duration::from_secs(10))
        .keep_alive_timeout(std::time::Duration::from_secs(5))
        .keep_alive_while_idle(true);
    if let Some(t) = tls {
        install_crypto_provider();
        let mut cfg = ClientTlsConfig::new();
        if let Some(ca) = t.ca_pem {
            cfg = cfg.ca_certificate(Certificate::from_pem(ca));
        }
        if let Some(d) = t.domain {
            cfg = cfg.domain_name(d);
        }
        ep = ep.tls_config(cfg).map_err(bad)?;
    }
    ep.connect().await.map_err(|source| ClientError::Connect {
        endpoint: uri,
        source,
    })
}

/// A `Campaigns` client on `channel` with the token.
pub fn campaigns_client(
    channel: Channel,
    token: &str,
) -> Result<CampaignsClient<AuthChannel>, ClientError> {
    Ok(
        CampaignsClient::with_interceptor(channel, BearerToken::new(token)?)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES),
    )
}

/// A `Workers` client on `channel` with the token.
pub fn workers_client(
    channel: Channel,
    token: &str,
) -> Result<WorkersClient<AuthChannel>, ClientError> {
    Ok(
        WorkersClient::with_interceptor(channel, BearerToken::new(token)?)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES),
    )
}

/// A `PushPolicy` client (the policy server's) on `channel` with the token.
pub fn policy_client(
    channel: Channel,
    token: &str,
) -> Result<PushPolicyClient<AuthChannel>, ClientError> {
    Ok(
        PushPolicyClient::with_interceptor(channel, BearerToken::new(token)?)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES),
    )
}

/// Connects and returns a `Campaigns` client with the token.
pub async fn connect_campaigns(
    endpoint: &str,
    token: &str,
    tls: Option<ClientTls>,
) -> Result<CampaignsClient<AuthChannel>, ClientError> {
    BearerToken::new(token)?;
    campaigns_client(connect(endpoint, tls).await?, token)
}

/// Connects and returns a `Workers` client with the token.
pub async fn connect_workers(
    endpoint: &str,
    token: &str,
    tls: Option<ClientTls>,
) -> Result<WorkersClient<AuthChannel>, ClientError> {
    BearerToken::new(token)?;
    workers_client(connect(endpoint, tls).await?, token)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bearer_token_sets_the_header_and_refuses_bad_tokens() {
        let mut b = BearerToken::new("abc123").unwrap();
        let req = b.call(tonic::Request::new(())).unwrap();
        assert_eq!(
            req.metadata().get("authorization").unwrap(),
            "Bearer abc123"
        );
        assert!(BearerToken::new("").is_err());
        assert!(BearerToken::new("a b").is_err());
        assert!(BearerToken::new("caf\u{e9}").is_err());
    }
}
