//! The campaign spec cache: every lease hands the worker its campaign's spec, and a spec never
//! changes once submitted, so each is decoded from the store once and then shared.

use super::errors::store_status;
use crate::store::JobStore;
use prost::Message;
use pushgen_proto::v1;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use tonic::Status;

/// Decoded campaign specs by campaign id.
#[derive(Default)]
pub(crate) struct SpecCache {
    specs: Mutex<HashMap<String, Arc<v1::CampaignSpec>>>,
}

impl SpecCache {
    /// The spec of `campaign_id`, read from `store` the first time.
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

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, Arc<v1::CampaignSpec>>> {
        self.specs.lock().unwrap_or_else(|e| e.into_inner())
    }
}
