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

/// `campaigns/{id}/shards/dagger-{round}/{size}/{begin:06}-{end:06}.safetensors`: the shard
/// of a `dagger` job of DAgger round `round` (from 1) over learned-policy sequences
/// `begin..end`; round 0 is [`shard_key`]'s expert rollouts.
pub fn dagger_shard_key(
    campaign_id: &str,
    round: u32,
    size: CuboidSize,
    begin: u64,
    end: u64,
) -> String {
    if round == 0 {
        return shard_key(campaign_id, size, begin, end);
    }
    format!(
        "{}shards/dagger-{round}/{}/{}.safetensors",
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
/// (`.json`) in a local checkpoint directory, and the start of a campaign checkpoint's stem
/// (see [`checkpoint_weights_key`]).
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

/// Hex digits of the weights' sha256 in a campaign checkpoint's key.
const CHECKPOINT_KEY_SHA_DIGITS: usize = 16;

/// `step-{step:08}-{sha16}`: the stem of a checkpoint in a campaign, named by its step and
/// the first 16 hex digits of its weights' sha256.
///
/// Training is not bit-reproducible across thread counts, so two attempts of one train job
/// (a zombie whose lease expired, and the job's new holder) can write different weights for
/// the same step. Naming the files by their content keeps every published key immutable
/// (puts are create-only): the attempts write side by side, the coordinator's record says
/// which one counts, and the report job sweeps the others away.
fn campaign_checkpoint_stem(step: u64, weights_sha256: &str) -> String {
    let digits = weights_sha256
        .get(..CHECKPOINT_KEY_SHA_DIGITS)
        .unwrap_or(weights_sha256);
    format!("{}-{digits}", checkpoint_stem(step))
}

/// `campaigns/{id}/checkpoints/`: where a campaign's checkpoints lie.
pub fn checkpoints_prefix(campaign_id: &str) -> String {
    format!("{}checkpoints/", campaign_prefix(campaign_id))
}

/// `campaigns/{id}/checkpoints/step-{step:08}-{sha16}.safetensors`: checkpoint weights.
pub fn checkpoint_weights_key(campaign_id: &str, step: u64, weights_sha256: &str) -> String {
    format!(
        "{}{}.safetensors",
        checkpoints_prefix(campaign_id),
        campaign_checkpoint_stem(step, weights_sha256)
    )
}

/// `campaigns/{id}/checkpoints/step-{step:08}-{sha16}.json`: the metadata of the weights
/// with that sha256.
pub fn checkpoint_meta_key(campaign_id: &str, step: u64, weights_sha256: &str) -> String {
    format!(
        "{}{}.json",
        checkpoints_prefix(campaign_id),
        campaign_checkpoint_stem(step, weights_sha256)
    )
}

/// The weights key that belongs with a campaign checkpoint's metadata key (`.json` ->
/// `.safetensors`), or None for a key that is not checkpoint metadata.
pub fn checkpoint_weights_key_of_meta(meta_key: &str) -> Option<String> {
    parse_checkpoint_key(meta_key)?;
    Some(format!("{}.safetensors", meta_key.strip_suffix(".json")?))
}

/// The step of a campaign checkpoint key (weights or metadata,
/// `.../checkpoints/step-00000500-0123456789abcdef.json` -> 500), or None for another key.
pub fn parse_checkpoint_key(key: &str) -> Option<u64> {
    let (dir, file) = key.rsplit_once('/')?;
    if !dir.ends_with("/checkpoints") {
        return None;
    }
    let stem = file
        .strip_suffix(".json")
        .or_else(|| file.strip_suffix(".safetensors"))?;
    let (digits, sha) = stem.strip_prefix("step-")?.split_once('-')?;
    let hex = |s: &str| s.bytes().all(|b| b.is_ascii_hexdigit());
    if digits.len() < 8
        || !digits.bytes().all(|b| b.is_ascii_digit())
        || sha.is_empty()
        || !hex(sha)
    {
        return None;
    }
    digits.parse().ok()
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
    /// The DAgger round whose learned-policy sequences the shard holds; 0 for the expert's
    /// rollouts.
    pub dagger_round: u32,
}

/// The part of `key` below its campaign's prefix (`shards/6x14/000000-000050.safetensors` of
/// `campaigns/ID/shards/...`), or the whole key when it is not under `campaigns/{id}/`: what
/// names an artifact whatever the campaign id.
pub fn campaign_relative_key(key: &str) -> &str {
    key.strip_prefix("campaigns/")
        .and_then(|rest| rest.split_once('/'))
        .map_or(key, |(_, relative)| relative)
}

/// Parses a key built by [`shard_key`] or [`dagger_shard_key`]; `None` for anything else.
pub fn parse_shard_key(key: &str) -> Option<ShardKeyParts> {
    let rest = key.strip_prefix("campaigns/")?;
    let (campaign_id, rest) = rest.split_once('/')?;
    let rest = rest.strip_prefix("shards/")?;
    let (dagger_round, rest) = match rest.strip_prefix("dagger-") {
        Some(r) => {
            let (round, rest) = r.split_once('/')?;
            let canonical = round
                .parse::<u32>()
                .ok()
                .filter(|r| *r >= 1 && r.to_string() == round)?;
            (canonical, rest)
        }
        None => (0, rest),
    };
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
        dagger_round,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_keys_drop_only_the_campaign_prefix() {
        let key = shard_key("c1", s("6x14"), 0, 50);
        assert_eq!(
            campaign_relative_key(&key),
            "shards/6x14/000000-000050.safetensors"
        );
        assert_eq!(campaign_relative_key("elsewhere/x"), "elsewhere/x");
    }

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
        let sha = "0123456789abcdef".repeat(4);
        assert_eq!(
            checkpoint_weights_key(c, 1200, &sha),
            "campaigns/c42/checkpoints/step-00001200-0123456789abcdef.safetensors"
        );
        assert_eq!(
            checkpoint_meta_key(c, 1200, &sha),
            "campaigns/c42/checkpoints/step-00001200-0123456789abcdef.json"
        );
        assert_eq!(
            checkpoint_weights_key_of_meta(&checkpoint_meta_key(c, 1200, &sha)),
            Some(checkpoint_weights_key(c, 1200, &sha))
        );
        assert_eq!(
            parse_checkpoint_key(&checkpoint_meta_key(c, 1200, &sha)),
            Some(1200)
        );
        assert_eq!(
            parse_checkpoint_key(&checkpoint_weights_key(c, 7, &sha)),
            Some(7)
        );
        for not_one in [
            "campaigns/c42/checkpoints/step-00001200.json",
            "campaigns/c42/checkpoints/step-00001200-xyz.json",
            "campaigns/c42/report/step-00001200-0123.json",
            "campaigns/c42/checkpoints/step-12-0123.json",
        ] {
            assert_eq!(parse_checkpoint_key(not_one), None, "{not_one}");
            assert_eq!(checkpoint_weights_key_of_meta(not_one), None, "{not_one}");
        }
        assert_eq!(
            checkpoint_weights_key_of_meta(&checkpoint_weights_key(c, 1200, &sha)),
            None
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
                dagger_round: 0,
            })
        );
        let d = dagger_shard_key("abc", 3, s("6x14"), 0, 50);
        assert_eq!(
            d,
            "campaigns/abc/shards/dagger-3/6x14/000000-000050.safetensors"
        );
        assert_eq!(
            parse_shard_key(&d),
            Some(ShardKeyParts {
                campaign_id: "abc".into(),
                size_label: "6x14".into(),
                sequence_begin: 0,
                sequence_end: 50,
                dagger_round: 3,
            })
        );
        assert_eq!(
            dagger_shard_key("abc", 0, s("6x14"), 0, 50),
            shard_key("abc", s("6x14"), 0, 50)
        );
        for not_one in [
            "campaigns/abc/shards/dagger-0/6x14/000000-000050.safetensors",
            "campaigns/abc/shards/dagger-01/6x14/000000-000050.safetensors",
            "campaigns/abc/shards/dagger-x/6x14/000000-000050.safetensors",
            "campaigns/abc/shards/dagger-1/000000-000050.safetensors",
        ] {
            assert_eq!(parse_shard_key(not_one), None, "{not_one}");
        }
        assert_eq!(parse_shard_key("campaigns/abc/eval/expert/6x14.json"), None);
        assert_eq!(
            parse_shard_key("campaigns/abc/shards/6x14/1-2.safetensors"),
            None
        );
    }
}
