//! Evaluation results (`campaigns/{id}/eval/{policy}/{size}.json`): an [`EvalRecord`] is the
//! harness's [`EvalSummary`] plus the split the size belongs to. Its JSON keeps the field names
//! of `pushgen eval --json` at the top level (`policy`, `size_cm`, `trials`, `successes`,
//! `success_rate`, `success_ci95`, `mean_travel_m`, `mean_pushes`), adds `split`, and keeps every
//! trial under `results`. A record of a policy built from artifacts names them
//! (`policy_artifacts`: the expert's `expert.bin`, the learned policy's checkpoint) and, for the
//! learned policy, its `variant` (how it was trained), so that a result traces to exact bytes.

use crate::error::{Error, Result};
use crate::keys::eval_key;
use crate::store::{ArtifactKind, ArtifactRef, ArtifactStore};
use pushgen_core::Randomisation;
use pushgen_sim::evaluation::EvalSummary;
use pushgen_sim::geometry::CuboidSize;
use serde::{Deserialize, Serialize};
use std::fmt;

/// Which set of sizes a size belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    /// A size the expert was built for and the learned policy trained on.
    Training,
    /// A size never trained on.
    Novel,
}

impl Split {
    /// `training` or `novel`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Training => "training",
            Self::Novel => "novel",
        }
    }
}

impl fmt::Display for Split {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One evaluation of one policy on one size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalRecord {
    /// The harness's summary, flattened into the top level of the JSON.
    #[serde(flatten)]
    pub summary: EvalSummary,
    /// The size's split.
    pub split: Split,
    /// The artifacts the evaluated policy was built from, sorted by key (the expert's
    /// `expert.bin`; the learned policy's checkpoint metadata and weights); empty for the
    /// baseline, which is built from none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub policy_artifacts: Vec<ArtifactRef>,
    /// How the policy was made, where there is more than one way (the learned policy's
    /// training recipe, `pushgen_proto::TrainSpec::variant`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub variant: Option<String>,
    /// The ranges each trial's physics and sensor were drawn from (the spec's
    /// `[eval.randomise]`); absent when every trial ran in the nominal world, so such records
    /// keep their bytes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trial_randomisation: Option<Randomisation>,
}

impl EvalRecord {
    /// A record of `summary` on a size of `split`, of a policy built from no artifact.
    pub fn new(split: Split, summary: EvalSummary) -> Self {
        Self {
            summary,
            split,
            policy_artifacts: Vec::new(),
            variant: None,
            trial_randomisation: None,
        }
    }

    /// The record of trials whose conditions were drawn from `randomisation` (nothing is
    /// recorded for [`Randomisation::NONE`]: the nominal world).
    pub fn in_worlds(mut self, randomisation: &Randomisation) -> Self {
        self.trial_randomisation = (!randomisation.is_none()).then_some(*randomisation);
        self
    }

    /// The record with the artifacts its policy was built from (kept sorted by key).
    /// Keys are kept below their campaign's prefix, so that the same policy gives the same
    /// record in any campaign (docs/SERVICE-CONTRACT.md, "Determinism").
    pub fn built_from(mut self, mut artifacts: Vec<ArtifactRef>) -> Self {
        for a in &mut artifacts {
            a.key = crate::keys::campaign_relative_key(&a.key).to_string();
        }
        artifacts.sort_by(|a, b| a.key.cmp(&b.key));
        artifacts.dedup();
        self.policy_artifacts = artifacts;
        self
    }

    /// The record with the variant of its policy.
    pub fn with_variant(mut self, variant: impl Into<String>) -> Self {
        self.variant = Some(variant.into());
        self
    }

    /// The cuboid size evaluated.
    pub fn size(&self) -> Result<CuboidSize> {
        let (a, b) = self.summary.size_cm;
        CuboidSize::from_cm(a, b).map_err(|e| Error::InvalidJson {
            key: format!("eval/{}", self.summary.policy),
            reason: format!("size_cm: {e}"),
        })
    }

    /// Its key in campaign `campaign_id`: `eval/{policy}/{size}.json`.
    pub fn key(&self, campaign_id: &str) -> Result<String> {
        Ok(eval_key(campaign_id, &self.summary.policy, self.size()?))
    }

    /// Pretty JSON ending in a newline (deterministic for a given record).
    pub fn to_json_bytes(&self) -> Vec<u8> {
        let mut out = serde_json::to_vec_pretty(self).expect("an eval record serialises");
        out.push(b'\n');
        out
    }

    /// The record without its per-trial results and example frames, as compact JSON: what an
    /// `evaluate` job completes with (`CompleteJob.summary_json`, the coordinator's
    /// `GetReport`). Its size does not grow with the number of trials, so a completion stays
    /// far below the coordinator's summary limit whatever the spec's trial count; the whole
    /// record is the job's artifact.
    pub fn completion_summary_json(&self) -> String {
        let mut compact = self.clone();
        compact.summary.results = Vec::new();
        compact.summary.example = None;
        serde_json::to_string(&compact).expect("an eval record serialises")
    }

    /// Parses and checks record JSON read from `key`.
    pub fn from_json(key: &str, bytes: &[u8]) -> Result<Self> {
        let bad = |reason: String| Error::InvalidJson {
            key: key.to_string(),
            reason,
        };
        let r: Self = serde_json::from_slice(bytes).map_err(|e| bad(e.to_string()))?;
        r.check().map_err(bad)?;
        Ok(r)
    }

    fn check(&self) -> std::result::Result<(), String> {
        let s = &self.summary;
        if s.policy.is_empty() || s.policy.contains('/') {
            return Err(format!("policy name {:?} is empty or has a '/'", s.policy));
        }
        if s.successes > s.trials {
            return Err(format!("{} successes of {} trials", s.successes, s.trials));
        }
        if !s.results.is_empty() && s.results.len() != s.trials {
            return Err(format!(
                "{} trial results for {} trials",
                s.results.len(),
                s.trials
            ));
        }
        self.size().map(|_| ()).map_err(|e| e.to_string())
    }

    /// Writes the record to its key; the reference's `records` is the number of trials.
    pub async fn write(&self, store: &ArtifactStore, campaign_id: &str) -> Result<ArtifactRef> {
        self.check().map_err(|reason| Error::InvalidJson {
            key: format!("eval/{}", self.summary.policy),
            reason,
        })?;
        store
            .put(
                &self.key(campaign_id)?,
                self.to_json_bytes(),
                ArtifactKind::Eval,
                self.summary.trials as u64,
            )
            .await
    }

    /// Reads a record back through its reference (size and sha256 checked).
    pub async fn read(store: &ArtifactStore, reference: &ArtifactRef) -> Result<Self> {
        let bytes = store.get_verified(reference).await?;
        Self::from_json(&reference.key, &bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pushgen_sim::evaluation::TrialResult;

    /// The spec allows 100,000 trials a size; the whole record of that many is megabytes, far
    /// over the coordinator's 256 KiB summary limit, while the completion summary stays the
    /// same small size and still parses as a record.
    #[test]
    fn the_completion_summary_does_not_grow_with_the_trials() {
        let trials = 100_000;
        let results: Vec<TrialResult> = (0..trials)
            .map(|index| TrialResult {
                index,
                success: index % 10 != 0,
                pushes: 7,
                travel_m: 0.3,
                final_ori_deg: 1.5,
                error: None,
            })
            .collect();
        let successes = results.iter().filter(|r| r.success).count();
        let record = EvalRecord::new(
            Split::Novel,
            EvalSummary {
                policy: "learned".into(),
                size_cm: (8.0, 18.0),
                shape: Default::default(),
                trials,
                successes,
                success_rate: successes as f64 / trials as f64,
                success_ci95: (0.89, 0.91),
                mean_travel_m: Some(0.3),
                mean_pushes: Some(7.0),
                results,
                example: None,
            },
        );
        assert!(record.to_json_bytes().len() > 256 * 1024);
        let summary = record.completion_summary_json();
        assert!(summary.len() < 1024, "{} bytes: {summary}", summary.len());
        let back = EvalRecord::from_json("eval/learned/8x18.json", summary.as_bytes()).unwrap();
        assert_eq!(back.summary.trials, trials);
        assert_eq!(back.summary.successes, successes);
        assert_eq!(back.split, Split::Novel);
        assert!(back.summary.results.is_empty());
    }
}
