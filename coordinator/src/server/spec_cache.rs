//! The campaign spec cache: every lease hands the worker its campaign's spec, and a spec never
//! changes once submitted, so each is decoded from the store once and then shared. It holds
//! the specs of at most [`MAX_CACHED_SPECS`] campaigns (the first cached is forgotten first,
//! and read again from the store if its campaign is still leased).

use super::errors::store_status;
use crate::bounded::FifoMap;
use crate::store::JobStore;
use prost::Message;
use pushgen_proto::v1;
use std::sync::{Arc, Mutex};
use tonic::Status;

/// Most campaign specs kept decoded (a spec is a few hundred bytes; campaigns leased at once
/// are far fewer).
pub const MAX_CACHED_SPECS: usize = 1_024;

/// Decoded campaign specs by campaign id.
pub(crate) struct SpecCache {
    specs: Mutex<FifoMap<String, Arc<v1::CampaignSpec>>>,
}

impl Default for SpecCache {
    fn default() -> Self {
        Self::with_capacity(MAX_CACHED_SPECS)
    }
}

impl SpecCache {
    fn with_capacity(capacity: usize) -> Self {
        Self {
            specs: Mutex::new(FifoMap::new(capacity)),
        }
    }

    /// The spec of `campaign_id`, read from `store` when it is not cached.
    pub(crate) async fn get(
        &self,
        store: &dyn JobStore,
        campaign_id: &str,
    ) -> Result<Arc<v1::CampaignSpec>, Status> {
        if let Some(s) = self.lock().get(campaign_id) {
            return Ok(s.clone());
        }
        let row = store
            .get_campaign(campaign_id)
            .await
            .map_err(store_status)?
            .ok_or_else(|| Status::not_found(format!("no campaign {campaign_id}")))?;
        let spec = Arc::new(
            v1::CampaignSpec::decode(row.spec.as_slice())
                .map_err(|e| Status::internal(format!("stored spec does not decode: {e}")))?,
        );
        self.lock().insert(campaign_id.to_string(), spec.clone());
        Ok(spec)
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, FifoMap<String, Arc<v1::CampaignSpec>>> {
        self.specs.lock().unwrap_or_else(|e| e.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The cache stays at its capacity however many campaigns are leased, and a spec it
    /// forgot is read again from the store.
    #[tokio::test]
    async fn the_cache_is_bounded_and_reads_forgotten_specs_again() {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}", dir.path().join("specs.db").display());
        let store = crate::store::open(&url).await.unwrap();
        let mut ids = Vec::new();
        for i in 0..5 {
            let mut c = crate::bench::bench_campaign(1);
            c.id = format!("c{i}");
            c.name = format!("n{i}");
            c.spec = v1::CampaignSpec {
                name: c.name.clone(),
                seed: i,
                ..Default::default()
            }
            .encode_to_vec();
            store.create_campaign(c, 0).await.unwrap();
            ids.push(format!("c{i}"));
        }
        let cache = SpecCache::with_capacity(2);
        for (i, id) in ids.iter().enumerate() {
            let spec = cache.get(store.as_ref(), id).await.unwrap();
            assert_eq!(spec.seed, i as u64);
            assert!(cache.lock().len() <= 2);
        }
        assert!(!cache.lock().contains_key("c0"));
        assert_eq!(cache.get(store.as_ref(), "c0").await.unwrap().seed, 0);
        assert!(cache.lock().contains_key("c0"));
        assert_eq!(cache.lock().len(), 2);
    }
}
