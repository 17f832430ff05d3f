//! The campaign manifest (`campaigns/{id}/manifest.json`): every artifact of the campaign with
//! the job that wrote it, its size, record count and sha256, sorted by key; and
//! [`verify_manifest`], which reads every one back and checks it.

use crate::error::{Error, Result};
use crate::keys::{campaign_prefix, campaign_relative_key, manifest_key, parse_shard_key};
use crate::store::{ArtifactKind, ArtifactRef, ArtifactStore, sha256_hex};
use futures::StreamExt;
use serde::{Deserialize, Serialize};

/// One artifact in a manifest.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ManifestEntry {
    /// Key relative to the store's root.
    pub key: String,
    /// What it is.
    pub kind: ArtifactKind,
    /// The job that wrote it.
    pub job_id: String,
    /// Exact size, bytes.
    pub size_bytes: u64,
    /// Records it holds.
    pub records: u64,
    /// sha256, lower-case hex.
    pub sha256: String,
}

impl ManifestEntry {
    /// The entry of `reference`, written by job `job_id`.
    pub fn new(job_id: impl Into<String>, reference: &ArtifactRef) -> Self {
        Self {
            key: reference.key.clone(),
            kind: reference.kind,
            job_id: job_id.into(),
            size_bytes: reference.size_bytes,
            records: reference.records,
            sha256: reference.sha256.clone(),
        }
    }

    /// The reference to read it back with.
    pub fn artifact_ref(&self) -> ArtifactRef {
        ArtifactRef {
            key: self.key.clone(),
            kind: self.kind,
            size_bytes: self.size_bytes,
            records: self.records,
            sha256: self.sha256.clone(),
        }
    }
}

/// How much training data a campaign produced.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DatasetCounts {
    /// Image/action pairs (records of every shard).
    pub pairs: u64,
    /// Rollout sequences (the sum of the shards' sequence ranges).
    pub sequences: u64,
    /// Shards.
    pub shards: u64,
}

/// A campaign's manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// The campaign.
    pub campaign_id: String,
    /// The campaign spec, as JSON.
    pub spec: serde_json::Value,
    /// Every artifact, sorted by key.
    pub artifacts: Vec<ManifestEntry>,
}

impl Manifest {
    /// Builds the manifest of `campaign_id` from `(job_id, reference)` pairs. Refuses a key
    /// listed twice, a key outside the campaign's prefix and the manifest's own key.
    pub fn build(
        campaign_id: &str,
        spec: serde_json::Value,
        artifacts: impl IntoIterator<Item = (String, ArtifactRef)>,
    ) -> Result<Self> {
        let fail = |reason: String| Error::Manifest {
            campaign_id: campaign_id.to_string(),
            reason,
        };
        let prefix = campaign_prefix(campaign_id);
        let own = manifest_key(campaign_id);
        let mut entries: Vec<ManifestEntry> = artifacts
            .into_iter()
            .map(|(job, r)| ManifestEntry::new(job, &r))
            .collect();
        entries.sort_by(|a, b| a.key.cmp(&b.key));
        for e in &entries {
            if !e.key.starts_with(&prefix) {
                return Err(fail(format!("artifact {:?} is not under {prefix}", e.key)));
            }
            if e.key == own {
                return Err(fail("a manifest cannot list itself".into()));
            }
        }
        if let Some(w) = entries.windows(2).find(|w| w[0].key == w[1].key) {
            return Err(fail(format!(
                "artifact {:?} is listed twice (jobs {} and {})",
                w[0].key, w[0].job_id, w[1].job_id
            )));
        }
        Ok(Self {
            campaign_id: campaign_id.to_string(),
            spec,
            artifacts: entries,
        })
    }

    /// The entries of one kind, in key order.
    pub fn of_kind(&self, kind: ArtifactKind) -> impl Iterator<Item = &ManifestEntry> + '_ {
        self.artifacts.iter().filter(move |e| e.kind == kind)
    }

    /// Pairs, sequences and shards: shard records summed, shard key ranges summed.
    pub fn dataset_counts(&self) -> DatasetCounts {
        let mut c = DatasetCounts::default();
        for e in self.of_kind(ArtifactKind::Shard) {
            c.shards += 1;
            c.pairs += e.records;
            if let Some(p) = parse_shard_key(&e.key) {
                c.sequences += p.sequence_end.saturating_sub(p.sequence_begin);
            }
        }
        c
    }

    /// The identity of the campaign's dataset: [`dataset_sha256`] of its shards.
    pub fn dataset_sha256(&self) -> String {
        let shards: Vec<ArtifactRef> = self
            .of_kind(ArtifactKind::Shard)
            .map(ManifestEntry::artifact_ref)
            .collect();
        dataset_sha256(&shards)
    }

    /// The manifest as pretty JSON, ending in a newline (deterministic for a given manifest).
    pub fn to_json_bytes(&self) -> Vec<u8> {
        let mut out = serde_json::to_vec_pretty(self).expect("a manifest serialises");
        out.push(b'\n');
        out
    }

    /// Parses manifest JSON read from `key`.
    pub fn from_json(key: &str, bytes: &[u8]) -> Result<Self> {
        let m: Self = serde_json::from_slice(bytes).map_err(|e| Error::InvalidJson {
            key: key.to_string(),
            reason: e.to_string(),
        })?;
        if m.artifacts.windows(2).any(|w| w[0].key >= w[1].key) {
            return Err(Error::InvalidJson {
                key: key.to_string(),
                reason: "artifacts are not sorted by key, or one is listed twice".into(),
            });
        }
        Ok(m)
    }

    /// Writes the manifest to `campaigns/{id}/manifest.json`.
    pub async fn write(&self, store: &ArtifactStore) -> Result<ArtifactRef> {
        store
            .put(
                &manifest_key(&self.campaign_id),
                self.to_json_bytes(),
                ArtifactKind::Manifest,
                self.artifacts.len() as u64,
            )
            .await
    }

    /// Reads a manifest back through its reference (size and sha256 checked).
    pub async fn read(store: &ArtifactStore, reference: &ArtifactRef) -> Result<Self> {
        let bytes = store.get_verified(reference).await?;
        Self::from_json(&reference.key, &bytes)
    }

    /// Reads the manifest of `campaign_id` without a reference to check it against (its
    /// entries are still verified by [`verify_manifest`]).
    pub async fn read_campaign(store: &ArtifactStore, campaign_id: &str) -> Result<Self> {
        let key = manifest_key(campaign_id);
        let bytes = store.get_unverified(&key).await?;
        Self::from_json(&key, &bytes)
    }
}

/// The identity of a dataset: the sha256 of the canonical JSON of its shard listing, sorted by
/// key (`[{"key", "records", "sha256", "size_bytes"}, ...]`, compact, keys sorted, each artifact
/// key below its campaign's prefix), so the same shards are the same dataset whatever campaign
/// holds them. Checkpoints record it (`dataset.manifest_sha256`) and Table I names it.
pub fn dataset_sha256(shards: &[ArtifactRef]) -> String {
    let mut sorted: Vec<&ArtifactRef> = shards.iter().collect();
    sorted.sort_by(|a, b| a.key.cmp(&b.key));
    let listing: Vec<serde_json::Value> = sorted
        .iter()
        .map(|s| {
            // The key below the campaign's prefix: the same data gives the same checkpoint
            // metadata whatever the campaign id (docs/SERVICE-CONTRACT.md, "Determinism").
            serde_json::json!({
                "key": campaign_relative_key(&s.key), "records": s.records,
                "sha256": s.sha256, "size_bytes": s.size_bytes
            })
        })
        .collect();
    sha256_hex(&serde_json::to_vec(&listing).expect("a listing serialises"))
}

/// What [`verify_manifest`] checked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VerifySummary {
    /// Artifacts read back and verified.
    pub artifacts: usize,
    /// Bytes read back.
    pub bytes: u64,
}

/// How many artifacts [`verify_manifest`] reads at once.
const VERIFY_CONCURRENCY: usize = 8;

/// Reads back every artifact of `manifest` and checks its size and sha256. Fails with one error
/// naming every artifact that is missing or differs.
pub async fn verify_manifest(store: &ArtifactStore, manifest: &Manifest) -> Result<VerifySummary> {
    let results: Vec<(String, Result<u64>)> =
        futures::stream::iter(manifest.artifacts.iter().map(|e| {
            let r = e.artifact_ref();
            async move {
                let got = store.get_verified(&r).await.map(|b| b.len() as u64);
                (r.key, got)
            }
        }))
        .buffer_unordered(VERIFY_CONCURRENCY)
        .collect()
        .await;
    let mut failures: Vec<String> = vec![];
    let mut bytes = 0;
    for (key, r) in results {
        match r {
            Ok(n) => bytes += n,
            Err(e) => failures.push(format!("{key}: {e}")),
        }
    }
    if failures.is_empty() {
        return Ok(VerifySummary {
            artifacts: manifest.artifacts.len(),
            bytes,
        });
    }
    failures.sort();
    let total = failures.len();
    let shown: Vec<String> = failures.into_iter().take(20).collect();
    let more = if total > shown.len() {
        format!("; and {} more", total - shown.len())
    } else {
        String::new()
    };
    Err(Error::Manifest {
        campaign_id: manifest.campaign_id.clone(),
        reason: format!(
            "{total} of {} artifacts failed verification: {}{more}",
            manifest.artifacts.len(),
            shown.join("; ")
        ),
    })
}
