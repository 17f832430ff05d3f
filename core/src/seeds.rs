//! Seed derivation: every seed of a campaign is a pure function of the campaign seed and a
//! job's key (never of time, thread or worker), so the same spec gives the same bytes anywhere.

use sha2::{Digest, Sha256};

/// `derive_seed(campaign_seed, job_key)`: the first 8 bytes, as a little-endian u64, of
/// `sha256(campaign_seed.to_le_bytes() || job_key)`.
pub fn derive_seed(campaign_seed: u64, job_key: &str) -> u64 {
    let mut h = Sha256::new();
    h.update(campaign_seed.to_le_bytes());
    h.update(job_key.as_bytes());
    let d = h.finalize();
    let mut b = [0u8; 8];
    b.copy_from_slice(&d[..8]);
    u64::from_le_bytes(b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn derive_seed_is_pinned() {
        // Computed independently: Python's
        // hashlib.sha256(struct.pack('<Q', 1) + b'rollouts/6x14/000000-000050'), first 8
        // bytes little-endian. Changing it changes every artifact of every campaign.
        assert_eq!(
            derive_seed(1, "rollouts/6x14/000000-000050"),
            0x1bbc_2205_8890_5003
        );
        assert_eq!(
            derive_seed(42, "transitions/6x14/000000-016384"),
            0x0380_acac_adeb_d06a
        );
        assert_ne!(
            derive_seed(2, "rollouts/6x14/000000-000050"),
            0x1bbc_2205_8890_5003
        );
    }
}
