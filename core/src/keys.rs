//! The one piece of the storage layout that the coordinator needs without linking the artifact
//! store: the prefix under which a campaign's artifacts live. Every key under it is built in
//! `pushgen_artifacts::keys`.

/// The top-level directory of the store that holds one directory per campaign.
pub const CAMPAIGNS_DIR: &str = "campaigns";

/// The prefix of every artifact of a campaign: `campaigns/{campaign_id}/`.
pub fn campaign_prefix(campaign_id: &str) -> String {
    format!("{CAMPAIGNS_DIR}/{campaign_id}/")
}

#[cfg(test)]
mod tests {
    #[test]
    fn prefix_is_the_contracts() {
        assert_eq!(super::campaign_prefix("c-1"), "campaigns/c-1/");
    }
}
