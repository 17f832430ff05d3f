//! The client-facing `Campaigns` service (submit, get, list, watch, cancel, jobs, artifacts,
//! report), and how a submitted spec becomes its stored campaign. Every handler first checks
//! its request against the limits of `validation`.

use super::errors::store_status;
use super::messages::{
    artifact_record, campaign_message, campaign_messages, campaign_or_404, job_info,
};
use super::report::report_response;
use super::shared::Core;
use super::validation::{DEFAULT_LIST_CAMPAIGNS, Validate, invalid_argument};
use super::watch::stream_events;
use crate::dag;
use crate::now_ms;
use crate::store::{NewCampaign, NewJob};
use prost::Message;
use pushgen_proto::v1::campaigns_server::Campaigns;
use pushgen_proto::{CampaignSpec, JobParams, v1};
use std::pin::Pin;
use std::sync::Arc;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};

/// The client-facing service.
pub struct CampaignsService(pub(crate) Arc<Core>);

/// Builds the stored form of a validated spec's campaign.
pub fn new_campaign(id: &str, spec: &CampaignSpec) -> NewCampaign {
    let jobs = dag::plan(spec)
        .into_iter()
        .map(|j| NewJob {
            key: j.params.key_stem(),
            kind: j.params.kind().name().to_string(),
            stage: j.params.stage(),
            params: j.params.to_proto().encode_to_vec(),
            deps: j.deps,
        })
        .collect();
    let wire = spec.to_proto();
    NewCampaign {
        id: id.to_string(),
        name: spec.name.clone(),
        spec_features: pushgen_proto::feature_mask(&pushgen_proto::features_used(&wire)),
        spec: wire.encode_to_vec(),
        jobs,
    }
}

/// A fresh campaign id: a UUIDv7 (time-ordered) in simple form.
pub fn new_campaign_id() -> String {
    uuid::Uuid::now_v7().simple().to_string()
}

/// Decodes stored job params (for tools and tests).
pub fn decode_params(bytes: &[u8]) -> Option<JobParams> {
    v1::JobParams::decode(bytes)
        .ok()
        .and_then(|p| JobParams::from_proto(&p).ok())
}

type EventStream =
    Pin<Box<dyn tokio_stream::Stream<Item = Result<v1::CampaignEvent, Status>> + Send>>;

#[tonic::async_trait]
impl Campaigns for CampaignsService {
    async fn submit_campaign(
        &self,
        req: Request<v1::SubmitCampaignRequest>,
    ) -> Result<Response<v1::SubmitCampaignResponse>, Status> {
        let r = req.into_inner();
        r.validate()?;
        // `validate` has refused a request without one.
        let p = r
            .spec
            .ok_or_else(|| Status::internal("spec: missing after validation"))?;
        let spec = CampaignSpec::from_proto(&p)
            .map_err(|e| invalid_argument(&format!("invalid campaign spec: {e}")))?;
        let id = new_campaign_id();
        let campaign = new_campaign(&id, &spec);
        let jobs = campaign.jobs.len() as u32;
        self.0
            .store
            .create_campaign(campaign, now_ms())
            .await
            .map_err(store_status)?;
        self.0.metrics.campaign_submitted();
        tracing::info!(campaign = %id, name = %spec.name, jobs, "campaign submitted");
        self.0.ready.notify_waiters();
        self.0.bump();
        Ok(Response::new(v1::SubmitCampaignResponse {
            campaign_id: id,
            jobs,
        }))
    }

    async fn get_campaign(
        &self,
        req: Request<v1::GetCampaignRequest>,
    ) -> Result<Response<v1::Campaign>, Status> {
        let r = req.into_inner();
        r.validate()?;
        let store = self.0.store.as_ref();
        let row = campaign_or_404(store, &r.campaign_id).await?;
        Ok(Response::new(
            campaign_message(store, &self.0.training, row, true).await?,
        ))
    }

    async fn list_campaigns(
        &self,
        req: Request<v1::ListCampaignsRequest>,
    ) -> Result<Response<v1::ListCampaignsResponse>, Status> {
        let r = req.into_inner();
        r.validate()?;
        let limit = match r.limit {
            0 => DEFAULT_LIST_CAMPAIGNS,
            n => n,
        };
        let store = self.0.store.as_ref();
        let rows = store.list_campaigns(limit).await.map_err(store_status)?;
        let campaigns = campaign_messages(store, &self.0.training, rows, true).await?;
        Ok(Response::new(v1::ListCampaignsResponse { campaigns }))
    }

    type WatchCampaignStream = EventStream;

    async fn watch_campaign(
        &self,
        req: Request<v1::WatchCampaignRequest>,
    ) -> Result<Response<Self::WatchCampaignStream>, Status> {
        let r = req.into_inner();
        r.validate()?;
        let id = r.campaign_id;
        campaign_or_404(self.0.store.as_ref(), &id).await?;
        let (tx, rx) = mpsc::channel(256);
        tokio::spawn(stream_events(self.0.clone(), id, tx));
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn cancel_campaign(
        &self,
        req: Request<v1::CancelCampaignRequest>,
    ) -> Result<Response<v1::CancelCampaignResponse>, Status> {
        let r = req.into_inner();
        r.validate()?;
        let id = r.campaign_id;
        let c = self
            .0
            .store
            .cancel_campaign(&id, now_ms())
            .await
            .map_err(store_status)?;
        tracing::info!(campaign = %id, jobs = c.jobs_cancelled, state = c.state.name(), "cancel");
        self.0.bump();
        Ok(Response::new(v1::CancelCampaignResponse {
            state: c.state as i32,
            jobs_cancelled: c.jobs_cancelled,
        }))
    }

    async fn list_jobs(
        &self,
        req: Request<v1::ListJobsRequest>,
    ) -> Result<Response<v1::ListJobsResponse>, Status> {
        let r = req.into_inner();
        r.validate()?;
        let store = self.0.store.as_ref();
        campaign_or_404(store, &r.campaign_id).await?;
        // `validate` has refused a value that is no job state.
        let state = match v1::JobState::try_from(r.state) {
            Ok(v1::JobState::Unspecified) | Err(_) => None,
            Ok(s) => Some(s),
        };
        let jobs = store
            .list_jobs(&r.campaign_id, state)
            .await
            .map_err(store_status)?;
        Ok(Response::new(v1::ListJobsResponse {
            jobs: jobs
                .into_iter()
                .map(|j| job_info(j, &self.0.training))
                .collect(),
        }))
    }

    async fn list_artifacts(
        &self,
        req: Request<v1::ListArtifactsRequest>,
    ) -> Result<Response<v1::ListArtifactsResponse>, Status> {
        let r = req.into_inner();
        r.validate()?;
        let id = r.campaign_id;
        let store = self.0.store.as_ref();
        campaign_or_404(store, &id).await?;
        let mut rows = store.list_artifacts(&id, 0).await.map_err(store_status)?;
        rows.sort_by(|a, b| a.artifact.key.cmp(&b.artifact.key));
        Ok(Response::new(v1::ListArtifactsResponse {
            artifacts: rows.into_iter().map(artifact_record).collect(),
        }))
    }

    async fn get_report(
        &self,
        req: Request<v1::GetReportRequest>,
    ) -> Result<Response<v1::GetReportResponse>, Status> {
        let r = req.into_inner();
        r.validate()?;
        let id = r.campaign_id;
        let store = self.0.store.as_ref();
        let row = campaign_or_404(store, &id).await?;
        let jobs = store
            .list_jobs(&id, Some(v1::JobState::Succeeded))
            .await
            .map_err(store_status)?;
        Ok(Response::new(report_response(row.state, jobs)))
    }
}
