//! The artifact store: an [`object_store`] backend (a local directory by default, or an
//! S3-compatible bucket) that writes artifacts whole, describes each one by an [`ArtifactRef`]
//! (key, kind, size, record count, sha256) and reads them back only after checking both.
//!
//! # Publish once
//!
//! A published key never changes. [`ArtifactStore::put`] is create-only (`PutMode::Create`):
//! an absent key is written; a key that already holds the same bytes (same size and sha256)
//! gives the same reference, so a retried job, or a zombie that lost its lease writing what its
//! successor wrote, is harmless; a key that holds other bytes is refused with
//! [`Error::AlreadyPublished`] and keeps the bytes it had. On a local directory the create is a
//! hard link of the staged file (fails if the key exists); in memory a checked insert; on S3 a
//! `PutObject` with `If-None-Match: *`, which S3 (and moto) answer with 412 when the key exists.
//!
//! # Atomic writes
//!
//! A reader never sees a half-written object. On a local directory, `object_store`'s
//! `LocalFileSystem` writes every object to a staging file beside its destination (`KEY#N`),
//! links it into place once complete and removes the staging file; a write that fails (a full
//! disk: [`Error::StorageFull`]) removes its staging file and leaves nothing under the key. On
//! S3 a single `PutObject` becomes visible only once complete.
//!
//! # Retries (S3)
//!
//! A failed S3 request (connection refused or reset before the request was sent, a 5xx, a 429)
//! is retried inside the store with exponential backoff and jitter, within [`S3Retry`]'s
//! bounds: by default at most 40 retries and 60 s from the first try, backoffs from 100 ms
//! growing by up to 2x (drawn at random between 100 ms and twice the previous one) to at most
//! 5 s, so an outage of some seconds costs a pause, not a failed job. The time is the bound
//! that binds: backoffs drawn at random can stay short, and 10 retries were once used up
//! within a 2 s outage. Past those bounds the
//! operation fails with an [`Error::Store`] that names the operation and the key, the job fails
//! as retryable and the coordinator retries it after its own backoff, up to its attempts.
//! `PUSHGEN_S3_MAX_RETRIES` and `PUSHGEN_S3_RETRY_TIMEOUT_S` override the two bounds.
//! Connections time out after 5 s, requests after 120 s (a large shard on a slow link).
//!
//! # URLs
//!
//! - a plain path (`./pushgen-data/artifacts`) or `file:///abs/dir`: a local directory, created
//!   if missing;
//! - `s3://bucket` or `s3://bucket/prefix`: credentials, region and endpoint from the usual
//!   `AWS_*` variables (`AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_REGION`,
//!   `AWS_ENDPOINT_URL`, `AWS_ALLOW_HTTP`), overridable with [`S3Options`]; an `http://` endpoint
//!   (a loopback test server) allows plain HTTP;
//! - `memory://`: an in-process store, for tests.

use crate::error::{Error, Result};
use bytes::Bytes;
use futures::TryStreamExt;
use object_store::aws::{AmazonS3Builder, AmazonS3ConfigKey};
use object_store::local::LocalFileSystem;
use object_store::memory::InMemory;
use object_store::path::Path;
use object_store::prefix::PrefixStore;
use object_store::{
    BackoffConfig, ClientConfigKey, ObjectStore, ObjectStoreExt, PutMode, PutOptions, PutPayload,
    RetryConfig,
};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::fmt;
use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

/// What an artifact is. Written in JSON (manifests, references) as the snake-case name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ArtifactKind {
    /// A chunk of a transition table (`transitions/...pgt`).
    Transitions,
    /// A solved MDP expert (`experts/.../expert.pge`).
    Expert,
    /// An image/action shard (`shards/...safetensors`).
    Shard,
    /// Checkpoint weights (`checkpoints/step-*.safetensors`).
    Checkpoint,
    /// Checkpoint metadata (`checkpoints/step-*.json`).
    CheckpointMeta,
    /// One evaluation result (`eval/{policy}/{size}.json`).
    Eval,
    /// A report file (`report/*`).
    Report,
    /// A campaign manifest (`manifest.json`).
    Manifest,
}

impl ArtifactKind {
    /// Every kind, in declaration order.
    pub const ALL: [ArtifactKind; 8] = [
        Self::Transitions,
        Self::Expert,
        Self::Shard,
        Self::Checkpoint,
        Self::CheckpointMeta,
        Self::Eval,
        Self::Report,
        Self::Manifest,
    ];

    /// The name used in JSON and on the wire.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Transitions => "transitions",
            Self::Expert => "expert",
            Self::Shard => "shard",
            Self::Checkpoint => "checkpoint",
            Self::CheckpointMeta => "checkpoint_meta",
            Self::Eval => "eval",
            Self::Report => "report",
            Self::Manifest => "manifest",
        }
    }
}

impl fmt::Display for ArtifactKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for ArtifactKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| {
                let names: Vec<_> = Self::ALL.iter().map(|k| k.as_str()).collect();
                format!(
                    "unknown artifact kind {s:?}; expected one of {}",
                    names.join(", ")
                )
            })
    }
}

/// A reference to a stored artifact: everything needed to read it back and check it.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct ArtifactRef {
    /// Key relative to the store's root, e.g. `campaigns/c1/shards/6x14/000000-000050.safetensors`.
    pub key: String,
    /// What it is.
    pub kind: ArtifactKind,
    /// Exact size, bytes.
    pub size_bytes: u64,
    /// Records it holds (image/action pairs of a shard, trials of an eval, 0 where meaningless).
    pub records: u64,
    /// sha256 of its bytes, lower-case hex.
    pub sha256: String,
}

impl ArtifactRef {
    /// The reference of `bytes` stored at `key`.
    pub fn of_bytes(
        key: impl Into<String>,
        kind: ArtifactKind,
        records: u64,
        bytes: &[u8],
    ) -> Self {
        Self {
            key: key.into(),
            kind,
            size_bytes: bytes.len() as u64,
            records,
            sha256: sha256_hex(bytes),
        }
    }

    /// Checks that `bytes` are this artifact's: size first, then sha256.
    pub fn verify(&self, bytes: &[u8]) -> Result<()> {
        if bytes.len() as u64 != self.size_bytes {
            return Err(Error::SizeMismatch {
                key: self.key.clone(),
                expected: self.size_bytes,
                actual: bytes.len() as u64,
            });
        }
        let actual = sha256_hex(bytes);
        if !actual.eq_ignore_ascii_case(&self.sha256) {
            return Err(Error::ChecksumMismatch {
                key: self.key.clone(),
                expected: self.sha256.clone(),
                actual,
            });
        }
        Ok(())
    }
}

/// sha256 of `bytes`, lower-case hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// Whether `e` comes from a full disk or an exhausted quota (ENOSPC, EDQUOT) somewhere in its
/// chain of sources.
fn is_out_of_space(e: &(dyn std::error::Error + 'static)) -> bool {
    use std::io::ErrorKind;
    let mut next = Some(e);
    while let Some(e) = next {
        if let Some(io) = e.downcast_ref::<std::io::Error>()
            && matches!(io.kind(), ErrorKind::StorageFull | ErrorKind::QuotaExceeded)
        {
            return true;
        }
        next = e.source();
    }
    false
}

/// An object found by [`ArtifactStore::list`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ListedObject {
    /// Key relative to the store's root.
    pub key: String,
    /// Size, bytes.
    pub size_bytes: u64,
}

/// S3 settings that override the `AWS_*` environment (tests use these instead of mutating the
/// process environment).
#[derive(Debug, Clone, Default)]
pub struct S3Options {
    /// Endpoint URL, e.g. `http://127.0.0.1:5000` for a loopback test server.
    pub endpoint: Option<String>,
    /// Region (default from `AWS_REGION`, else `us-east-1`).
    pub region: Option<String>,
    /// Access key id.
    pub access_key_id: Option<String>,
    /// Secret access key.
    pub secret_access_key: Option<String>,
    /// Allow plain HTTP (implied by an `http://` endpoint).
    pub allow_http: Option<bool>,
    /// Retry bounds (default: [`S3Retry::from_env`]).
    pub retry: Option<S3Retry>,
}

/// How far a failed S3 request is retried inside the store (see "Retries (S3)").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct S3Retry {
    /// Retries after the first try, at most.
    pub max_retries: usize,
    /// No retry starts later than this after the first try.
    pub retry_timeout: Duration,
    /// The first backoff.
    pub init_backoff: Duration,
    /// The longest backoff.
    pub max_backoff: Duration,
}

impl S3Retry {
    /// The bounds every S3 store gets unless told otherwise: 40 retries, 60 s, backoffs from
    /// 100 ms to 5 s.
    pub const DEFAULT: Self = Self {
        max_retries: 40,
        retry_timeout: Duration::from_secs(60),
        init_backoff: Duration::from_millis(100),
        max_backoff: Duration::from_secs(5),
    };

    /// [`S3Retry::DEFAULT`] with `PUSHGEN_S3_MAX_RETRIES` (a count) and
    /// `PUSHGEN_S3_RETRY_TIMEOUT_S` (seconds) applied where set; what is wrong with a bad value.
    pub fn from_env() -> Result<Self, String> {
        let var = |name: &str| std::env::var(name).ok().filter(|v| !v.trim().is_empty());
        let bad =
            |name: &str, value: &str, what: &str| format!("{name}={value:?}: expected {what}");
        let mut r = Self::DEFAULT;
        if let Some(v) = var("PUSHGEN_S3_MAX_RETRIES") {
            r.max_retries = v
                .trim()
                .parse()
                .map_err(|_| bad("PUSHGEN_S3_MAX_RETRIES", &v, "a count of retries"))?;
        }
        if let Some(v) = var("PUSHGEN_S3_RETRY_TIMEOUT_S") {
            r.retry_timeout = v
                .trim()
                .parse::<f64>()
                .ok()
                .and_then(|s| Duration::try_from_secs_f64(s).ok())
                .ok_or_else(|| bad("PUSHGEN_S3_RETRY_TIMEOUT_S", &v, "seconds, 0 or more"))?;
        }
        Ok(r)
    }

    fn config(&self) -> RetryConfig {
        RetryConfig {
            backoff: BackoffConfig {
                init_backoff: self.init_backoff,
                max_backoff: self.max_backoff,
                base: 2.0,
            },
            max_retries: self.max_retries,
            retry_timeout: self.retry_timeout,
        }
    }
}

/// Where artifacts live: a cheap-to-clone handle on an object store.
#[derive(Clone)]
pub struct ArtifactStore {
    inner: Arc<dyn ObjectStore>,
    url: String,
}

impl fmt::Debug for ArtifactStore {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ArtifactStore")
            .field("url", &self.url)
            .finish()
    }
}

fn bad_url(url: &str, reason: impl fmt::Display) -> Error {
    Error::InvalidUrl {
        url: url.to_string(),
        reason: reason.to_string(),
    }
}

impl ArtifactStore {
    /// Opens the store at `url` (see the module documentation), S3 settings from the environment.
    pub fn open(url: &str) -> Result<Self> {
        Self::open_with(url, &S3Options::default())
    }

    /// Opens the store at `url`, with `s3` overriding the environment for `s3://` URLs.
    pub fn open_with(url: &str, s3: &S3Options) -> Result<Self> {
        let trimmed = url.trim();
        if trimmed.is_empty() {
            return Err(bad_url(
                url,
                "empty; give a directory or an s3://bucket/prefix URL",
            ));
        }
        let inner: Arc<dyn ObjectStore> = if let Some(rest) = trimmed.strip_prefix("s3://") {
            Self::open_s3(url, rest, s3)?
        } else if trimmed == "memory://" {
            Arc::new(InMemory::new())
        } else if trimmed.starts_with("file://") {
            let parsed = url::Url::parse(trimmed).map_err(|e| bad_url(url, e))?;
            let dir = parsed
                .to_file_path()
                .map_err(|()| bad_url(url, "not an absolute local path"))?;
            Self::open_dir(url, &dir)?
        } else if let Some((scheme, _)) = trimmed.split_once("://") {
            return Err(bad_url(
                url,
                format!("unsupported scheme {scheme:?}; use a path, file://, s3:// or memory://"),
            ));
        } else {
            Self::open_dir(url, std::path::Path::new(trimmed))?
        };
        Ok(Self {
            inner,
            url: trimmed.to_string(),
        })
    }

    /// An empty in-process store (the same as `open("memory://")`).
    pub fn in_memory() -> Self {
        Self {
            inner: Arc::new(InMemory::new()),
            url: "memory://".to_string(),
        }
    }

    fn open_dir(url: &str, dir: &std::path::Path) -> Result<Arc<dyn ObjectStore>> {
        std::fs::create_dir_all(dir)
            .map_err(|e| bad_url(url, format!("cannot create {}: {e}", dir.display())))?;
        let fs = LocalFileSystem::new_with_prefix(dir).map_err(|e| bad_url(url, e))?;
        Ok(Arc::new(fs))
    }

    fn open_s3(url: &str, rest: &str, s3: &S3Options) -> Result<Arc<dyn ObjectStore>> {
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        if bucket.is_empty() {
            return Err(bad_url(
                url,
                "no bucket; write s3://bucket or s3://bucket/prefix",
            ));
        }
        let retry = match s3.retry {
            Some(r) => r,
            None => S3Retry::from_env().map_err(|e| bad_url(url, e))?,
        };
        let mut b = AmazonS3Builder::from_env()
            .with_bucket_name(bucket)
            .with_retry(retry.config())
            // Set key by key: `with_client_options` would drop what `from_env` read
            // (`AWS_ALLOW_HTTP`, proxies).
            .with_config(
                AmazonS3ConfigKey::Client(ClientConfigKey::ConnectTimeout),
                "5s",
            )
            .with_config(AmazonS3ConfigKey::Client(ClientConfigKey::Timeout), "120s");
        if let Some(e) = &s3.endpoint {
            b = b.with_endpoint(e);
        }
        if let Some(r) = &s3.region {
            b = b.with_region(r);
        }
        if let Some(k) = &s3.access_key_id {
            b = b.with_access_key_id(k);
        }
        if let Some(k) = &s3.secret_access_key {
            b = b.with_secret_access_key(k);
        }
        let endpoint = s3
            .endpoint
            .clone()
            .or_else(|| std::env::var("AWS_ENDPOINT_URL").ok())
            .or_else(|| std::env::var("AWS_ENDPOINT").ok());
        let http_endpoint = endpoint.is_some_and(|e| e.starts_with("http://"));
        if s3.allow_http.unwrap_or(false) || http_endpoint {
            b = b.with_allow_http(true);
        }
        let store = b.build().map_err(|e| bad_url(url, e))?;
        let prefix = prefix.trim_matches('/');
        if prefix.is_empty() {
            Ok(Arc::new(store))
        } else {
            let p = Path::parse(prefix).map_err(|e| bad_url(url, e))?;
            Ok(Arc::new(PrefixStore::new(store, p)))
        }
    }

    /// The URL the store was opened from.
    pub fn url(&self) -> &str {
        &self.url
    }

    fn path(key: &str) -> Result<Path> {
        let invalid = |reason: String| Error::InvalidKey {
            key: key.to_string(),
            reason,
        };
        if key.is_empty() || key.starts_with('/') || key.ends_with('/') {
            return Err(invalid(
                "a key is a relative path like campaigns/ID/shards/6x14/000000-000050.safetensors"
                    .into(),
            ));
        }
        if key.split('/').any(|s| s == "." || s == "..") {
            return Err(invalid("`.` and `..` segments are not allowed".into()));
        }
        Path::parse(key).map_err(|e| invalid(e.to_string()))
    }

    fn store_err(op: &'static str, key: &str, source: object_store::Error) -> Error {
        match source {
            object_store::Error::NotFound { .. } => Error::NotFound {
                key: key.to_string(),
            },
            source if is_out_of_space(&source) => Error::StorageFull {
                op,
                key: key.to_string(),
                source,
            },
            source => Error::Store {
                op,
                key: key.to_string(),
                source,
            },
        }
    }

    /// Publishes `bytes` at `key` once (see "Publish once" and "Atomic writes") and returns
    /// its reference: the same reference again if the key already holds these bytes,
    /// [`Error::AlreadyPublished`] if it holds others.
    pub async fn put(
        &self,
        key: &str,
        bytes: impl Into<Bytes>,
        kind: ArtifactKind,
        records: u64,
    ) -> Result<ArtifactRef> {
        let bytes: Bytes = bytes.into();
        let path = Self::path(key)?;
        let reference = ArtifactRef::of_bytes(key, kind, records, &bytes);
        let create = PutOptions {
            mode: PutMode::Create,
            ..PutOptions::default()
        };
        match self
            .inner
            .put_opts(&path, PutPayload::from(bytes), create)
            .await
        {
            Ok(_) => {
                tracing::debug!(key, kind = %kind, size = reference.size_bytes, records, "artifact written");
                Ok(reference)
            }
            Err(object_store::Error::AlreadyExists { .. }) => {
                let existing = self.get_unverified(key).await?;
                let existing_sha256 = sha256_hex(&existing);
                if existing.len() as u64 == reference.size_bytes
                    && existing_sha256 == reference.sha256
                {
                    tracing::debug!(key, kind = %kind, "artifact already published with the same bytes");
                    Ok(reference)
                } else {
                    Err(Error::AlreadyPublished {
                        key: key.to_string(),
                        existing_sha256,
                        new_sha256: reference.sha256,
                    })
                }
            }
            Err(e) => Err(Self::store_err("put", key, e)),
        }
    }

    /// Reads the bytes at `key` without any check (prefer [`ArtifactStore::get_verified`]).
    pub async fn get_unverified(&self, key: &str) -> Result<Bytes> {
        let path = Self::path(key)?;
        let got = self
            .inner
            .get(&path)
            .await
            .map_err(|e| Self::store_err("get", key, e))?;
        got.bytes()
            .await
            .map_err(|e| Self::store_err("get", key, e))
    }

    /// Reads an artifact and checks its size and sha256 against `reference`.
    pub async fn get_verified(&self, reference: &ArtifactRef) -> Result<Bytes> {
        let bytes = self.get_unverified(&reference.key).await?;
        reference.verify(&bytes)?;
        Ok(bytes)
    }

    /// Whether an object exists at `key`.
    pub async fn exists(&self, key: &str) -> Result<bool> {
        let path = Self::path(key)?;
        match self.inner.head(&path).await {
            Ok(_) => Ok(true),
            Err(object_store::Error::NotFound { .. }) => Ok(false),
            Err(e) => Err(Self::store_err("head", key, e)),
        }
    }

    /// Every object under `prefix` (whole path segments: `campaigns/c1` or `campaigns/c1/`
    /// lists campaign `c1` and not `c10`; an empty prefix lists everything), sorted by key.
    pub async fn list(&self, prefix: &str) -> Result<Vec<ListedObject>> {
        let trimmed = prefix.trim_matches('/');
        let path = if trimmed.is_empty() {
            None
        } else {
            Some(Self::path(trimmed)?)
        };
        let mut out: Vec<ListedObject> = self
            .inner
            .list(path.as_ref())
            .map_ok(|m| ListedObject {
                key: m.location.to_string(),
                size_bytes: m.size,
            })
            .try_collect()
            .await
            .map_err(|e| Self::store_err("list", prefix, e))?;
        out.sort_by(|a, b| a.key.cmp(&b.key));
        Ok(out)
    }

    /// Deletes the object at `key` (no error if it is absent).
    pub async fn delete(&self, key: &str) -> Result<()> {
        let path = Self::path(key)?;
        match self.inner.delete(&path).await {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(Self::store_err("delete", key, e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_round_trip_through_their_names() {
        for k in ArtifactKind::ALL {
            assert_eq!(k.as_str().parse::<ArtifactKind>().unwrap(), k);
            assert_eq!(serde_json::to_string(&k).unwrap(), format!("\"{k}\""));
        }
        assert!(
            "shards"
                .parse::<ArtifactKind>()
                .unwrap_err()
                .contains("shard")
        );
    }

    #[test]
    fn bad_urls_and_keys_are_refused() {
        assert!(matches!(
            ArtifactStore::open(""),
            Err(Error::InvalidUrl { .. })
        ));
        assert!(matches!(
            ArtifactStore::open("gs://b/p"),
            Err(Error::InvalidUrl { .. })
        ));
        assert!(matches!(
            ArtifactStore::open("s3:///p"),
            Err(Error::InvalidUrl { .. })
        ));
        for key in ["", "/abs", "a//b", "a/../b", "dir/"] {
            assert!(
                matches!(ArtifactStore::path(key), Err(Error::InvalidKey { .. })),
                "{key:?}"
            );
        }
    }

    #[test]
    fn verify_names_the_key_and_both_checksums() {
        let r = ArtifactRef::of_bytes("k/a.bin", ArtifactKind::Shard, 1, b"hello");
        r.verify(b"hello").unwrap();
        let e = r.verify(b"hellO").unwrap_err().to_string();
        assert!(
            e.contains("k/a.bin") && e.contains(&r.sha256) && e.contains(&sha256_hex(b"hellO")),
            "{e}"
        );
        let e = r.verify(b"hell").unwrap_err().to_string();
        assert!(e.contains("4 bytes") && e.contains("says 5"), "{e}");
    }
}
