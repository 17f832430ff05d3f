//! Artifact keys, exactly as `docs/SERVICE-CONTRACT.md` lays them out: everything of a campaign
//! lives under `campaigns/{campaign_id}/`, sizes are written `6x14` (cm, short side first,
//! fractional cm as `6.5x14`) and ranges are zero-padded to 6 digits.
//!
//! These are the storage-side builders taking plain values; the same keys built anywhere else
//! must agree with these (the tests below pin the exact strings).

use pushgen_core::CuboidSize;

/// File name of a campaign's manifest, under its prefix.
pub const MANIFEST_FILE: &str = "manifest.json";

pub use pushgen_core::keys::{CAMPAIGNS_DIR, campaign_prefix};

/// A size as keys (and reports) write it: `6x14`, short side first, in cm.
pub fn size_label(size: CuboidSize) -> String {
    size.to_string()
}

fn range(begin: u64, end: u64) -> String {
    format!("{begin:06}-{end:06}")
}

/// `campaigns/{id}/transitions/{size}/{begin:06}-{end:06}.pgt`: a chunk of a transition table.
pub fn transitions_key(campaign_id: &str, size: CuboidSize, begin: u64, end: u64) -> String {
    format!(
        "{}transitions/{}/{}.pgt",
        campaign_prefix(campaign_id),
        size_label(size),
        range(begin, end)
    )
}

/// `campaigns/{id}/experts/{size}/expert.pge`: a solved MDP expert.
pub fn expert_key(campaign_id: &str, size: CuboidSize) -> String {
    format!(
        "{}experts/{}/expert.pge",
        campaign_prefix(campaign_id),
        size_label(size)
    )
}

/// `campaigns/{id}/shards/{size}/{begin:06}-{end:06}.safetensors`: the shard of a rollouts job
/// over sequences `begin..end`.
pub fn shard_key(campaign_id: &str, size: CuboidSize, begin: u64, end: u64) -> String {
    format!(
        "{}shards/{}/{}.safetensors",
        campaign_prefix(campaign_id),
        size_label(size),
        range(begin, end)
    )
}

/// `campaigns/{id}/eval/{policy}/{size}.json`: one evaluation result.
pub fn eval_key(campaign_id: &str, policy: &str, size: CuboidSize) -> String {
    format!(
        "{}eval/{}/{}.json",
        campaign_prefix(campaign_id),
        policy,
        size_label(size)
    )
}

/// `step-{step:08}`: the file stem of a checkpoint's weights (`.safetensors`) and metadata
/// (`.json`), under a campaign's `checkpoints/` and in a local checkpoint directory alike.
pub fn checkpoint_stem(step: u64) -> String {
    format!("step-{step:08}")
}

/// The step of a checkpoint metadata file name (`step-00001200.json` -> 1200).
pub fn parse_checkpoint_meta_file(name: &str) -> Option<u64> {
    let digits = name.strip_prefix("step-")?.strip_suffix(".json")?;
    if digits.len() < 8 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// `campaigns/{id}/checkpoints/step-{step:08}.safetensors`: checkpoint weights.
pub fn checkpoint_weights_key(campaign_id: &str, step: u64) -> String {
    format!(
        "{}checkpoints/{}.safetensors",
        campaign_prefix(campaign_id),
        checkpoint_stem(step)
    )
}

/// `campaigns/{id}/checkpoints/step-{step:08}.json`: checkpoint metadata.
pub fn checkpoint_meta_key(campaign_id: &str, step: u64) -> String {
    format!(
        "{}checkpoints/{}.json",
        campaign_prefix(campaign_id),
        checkpoint_stem(step)
    )
}

/// `campaigns/{id}/report/{file}`: a report file (`table1.md`, `table1.json`, `*.png`).
pub fn report_key(campaign_id: &str, file: &str) -> String {
    format!("{}report/{file}", campaign_prefix(campaign_id))
}

/// `campaigns/{id}/manifest.json`.
pub fn manifest_key(campaign_id: &str) -> String {
    format!("{}{MANIFEST_FILE}", campaign_prefix(campaign_id))
}

/// What a shard key says: the size label and the sequence range.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShardKeyParts {
    /// The campaign id.
    pub campaign_id: String,
    /// The size as written in the key, e.g. `6x14`.
    pub size_label: String,
    /// First sequence.
    pub sequence_begin: u64,
    /// One past the last sequence.
    pub sequence_end: u64,
}

/// Parses a key built by [`shard_key`]; `None` for anything else.
pub fn parse_shard_key(key: &str) -> Option<ShardKeyParts> {
    let rest = key.strip_prefix("campaigns/")?;
    let (campaign_id, rest) = rest.split_once('/')?;
    let rest = rest.strip_prefix("shards/")?;
    let (size, file) = rest.split_once('/')?;
    let stem = file.strip_suffix(".safetensors")?;
    let (b, e) = stem.split_once('-')?;
    let digits = |s: &str| s.len() >= 6 && s.bytes().all(|c| c.is_ascii_digit());
    if campaign_id.is_empty() || size.is_empty() || !digits(b) || !digits(e) {
        return None;
    }
    Some(ShardKeyParts {
        campaign_id: campaign_id.to_string(),
        size_label: size.to_string(),
        sequence_begin: b.parse().ok()?,
        sequence_end: e.parse().ok()?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(text: &str) -> CuboidSize {
        CuboidSize::parse_cm(text).unwrap()
    }

    #[test]
    fn keys_match_the_contract() {
        let c = "c42";
        assert_eq!(
            transitions_key(c, s("6x14"), 0, 4096),
            "campaigns/c42/transitions/6x14/000000-004096.pgt"
        );
        assert_eq!(
            expert_key(c, s("14x6")),
            "campaigns/c42/experts/6x14/expert.pge"
        );
        assert_eq!(
            shard_key(c, s("6x14"), 0, 50),
            "campaigns/c42/shards/6x14/000000-000050.safetensors"
        );
        assert_eq!(
            eval_key(c, "baseline", s("6.5x14")),
            "campaigns/c42/eval/baseline/6.5x14.json"
        );
        assert_eq!(
            checkpoint_weights_key(c, 1200),
            "campaigns/c42/checkpoints/step-00001200.safetensors"
        );
        assert_eq!(
            checkpoint_meta_key(c, 1200),
            "campaigns/c42/checkpoints/step-00001200.json"
        );
        assert_eq!(parse_checkpoint_meta_file("step-00001200.json"), Some(1200));
        assert_eq!(
            parse_checkpoint_meta_file("step-00001200.safetensors"),
            None
        );
        assert_eq!(parse_checkpoint_meta_file("step-12.json"), None);
        assert_eq!(parse_checkpoint_meta_file("step-0000120x.json"), None);
        assert_eq!(report_key(c, "table1.md"), "campaigns/c42/report/table1.md");
        assert_eq!(manifest_key(c), "campaigns/c42/manifest.json");
    }

    #[test]
    fn shard_keys_parse_back() {
        let k = shard_key("abc", s("8x18"), 950, 1000);
        assert_eq!(
            parse_shard_key(&k),
            Some(ShardKeyParts {
                campaign_id: "abc".into(),
                size_label: "8x18".into(),
                sequence_begin: 950,
                sequence_end: 1000,
            })
        );
        assert_eq!(parse_shard_key("campaigns/abc/eval/expert/6x14.json"), None);
        assert_eq!(
            parse_shard_key("campaigns/abc/shards/6x14/1-2.safetensors"),
            None
        );
    }
}
