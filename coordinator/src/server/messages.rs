//! Protocol messages built from store rows: a campaign with its per-stage status, a job's
//! info, an artifact record.

use super::errors::store_status;
use super::training::TrainingBoard;
use crate::dag;
use crate::store::{ArtifactRow, CampaignRow, JobRow, JobStore, StageRow};
use prost::Message;
use pushgen_proto::v1;
use tonic::Status;

/// A campaign message: its stages in DAG order (then any other stage), each with job counts,
/// mean progress and samples, the train stage with the latest training progress on `board`;
/// `with_spec` adds the decoded spec.
pub(crate) async fn campaign_message(
    store: &dyn JobStore,
    board: &TrainingBoard,
    row: CampaignRow,
    with_spec: bool,
) -> Result<v1::Campaign, Status> {
    let stages_rows = store.stage_counts(&row.id).await.map_err(store_status)?;
    campaign_from_rows(row, &stages_rows, board, with_spec)
}

/// [`campaign_message`] of each of `rows`, in their order, with the stage counts of all of
/// them read in one query (`ListCampaigns`, `/status`).
pub(crate) async fn campaign_messages(
    store: &dyn JobStore,
    board: &TrainingBoard,
    rows: Vec<CampaignRow>,
    with_spec: bool,
) -> Result<Vec<v1::Campaign>, Status> {
    let ids: Vec<String> = rows.iter().map(|r| r.id.clone()).collect();
    let mut counts = store.stage_counts_of(&ids).await.map_err(store_status)?;
    rows.into_iter()
        .map(|row| {
            let stages = counts.remove(&row.id).unwrap_or_default();
            campaign_from_rows(row, &stages, board, with_spec)
        })
        .collect()
}

/// The campaign message of `row` with its stage counts `stages_rows`.
fn campaign_from_rows(
    row: CampaignRow,
    stages_rows: &[StageRow],
    board: &TrainingBoard,
    with_spec: bool,
) -> Result<v1::Campaign, Status> {
    let mut stages: Vec<v1::StageStatus> = Vec::new();
    let mut totals = v1::JobCounts::default();
    let mut order: Vec<&str> = dag::STAGES.to_vec();
    for s in stages_rows {
        if !order.contains(&s.stage.as_str()) {
            order.push(&s.stage);
        }
    }
    for name in order {
        let rows: Vec<_> = stages_rows.iter().filter(|r| r.stage == name).collect();
        if rows.is_empty() {
            continue;
        }
        let (kind, policy) = stage_kind(name);
        let mut st = v1::StageStatus {
            stage: name.to_string(),
            kind: kind as i32,
            policy: policy as i32,
            counts: Some(v1::JobCounts::default()),
            progress: 0.0,
            samples: 0,
            training: if kind == v1::JobKind::Train {
                board.of_campaign(&row.id)
            } else {
                None
            },
            started_at_ms: 0,
            finished_at_ms: 0,
            job_ms: 0,
            cpu_ms: 0,
        };
        let started = rows
            .iter()
            .map(|r| r.first_started_ms)
            .filter(|t| *t > 0)
            .min();
        st.started_at_ms = started.unwrap_or(0);
        st.job_ms = rows.iter().map(|r| r.job_ms).sum();
        st.cpu_ms = rows.iter().map(|r| r.cpu_ms).sum();
        let counts = st.counts.get_or_insert_with(Default::default);
        let mut progress = 0.0;
        for r in &rows {
            counts_add(counts, r.state, r.count as u32);
            counts_add(&mut totals, r.state, r.count as u32);
            if matches!(r.state, v1::JobState::Succeeded | v1::JobState::Leased) {
                progress += r.progress;
                st.samples += r.samples as u64;
            }
        }
        let unfinished = counts.blocked + counts.ready + counts.leased;
        if unfinished == 0 {
            st.finished_at_ms = rows.iter().map(|r| r.last_finished_ms).max().unwrap_or(0);
        }
        st.progress = if counts.total > 0 {
            (progress / counts.total as f64).clamp(0.0, 1.0)
        } else {
            0.0
        };
        stages.push(st);
    }
    let spec = if with_spec {
        Some(
            v1::CampaignSpec::decode(row.spec.as_slice())
                .map_err(|e| Status::internal(format!("stored spec does not decode: {e}")))?,
        )
    } else {
        None
    };
    Ok(v1::Campaign {
        id: row.id,
        name: row.name,
        state: row.state as i32,
        spec,
        created_at_ms: row.created_ms,
        updated_at_ms: row.updated_ms,
        error: row.error,
        stages,
        totals: Some(totals),
    })
}

/// The campaign `id`, or `NOT_FOUND` saying how to list campaigns.
pub(crate) async fn campaign_or_404(store: &dyn JobStore, id: &str) -> Result<CampaignRow, Status> {
    store
        .get_campaign(id)
        .await
        .map_err(store_status)?
        .ok_or_else(|| {
            Status::not_found(format!(
                "no campaign {id:?}: list campaigns with ListCampaigns (`pushgen status`)"
            ))
        })
}

fn counts_add(c: &mut v1::JobCounts, state: v1::JobState, n: u32) {
    match state {
        v1::JobState::Blocked => c.blocked += n,
        v1::JobState::Ready => c.ready += n,
        v1::JobState::Leased => c.leased += n,
        v1::JobState::Succeeded => c.succeeded += n,
        v1::JobState::Failed => c.failed += n,
        v1::JobState::Cancelled => c.cancelled += n,
        v1::JobState::Unspecified => {}
    }
    c.total += n;
}

/// The job kind and evaluation policy of a stage (a stage).
fn stage_kind(stage: &str) -> (v1::JobKind, v1::EvalPolicy) {
    match stage.strip_prefix("evaluate/") {
        Some(p) => (
            v1::JobKind::Evaluate,
            v1::EvalPolicy::from_name(p).unwrap_or_default(),
        ),
        None => (
            v1::JobKind::from_name(stage).unwrap_or_default(),
            v1::EvalPolicy::Unspecified,
        ),
    }
}

/// A job as `ListJobs` shows it (the worker only while it is leased), with its training
/// progress on `board`.
pub(crate) fn job_info(j: JobRow, board: &TrainingBoard) -> v1::JobInfo {
    v1::JobInfo {
        training: board.of_job(j.id as u64),
        job_id: j.id as u64,
        campaign_id: j.campaign_id,
        kind: v1::JobKind::from_name(&j.kind).unwrap_or_default() as i32,
        params: v1::JobParams::decode(j.params.as_slice()).ok(),
        key: j.key,
        state: j.state as i32,
        attempt: j.attempt,
        error: j.error,
        progress: j.progress,
        samples: j.samples as u64,
        worker_id: if j.state == v1::JobState::Leased {
            j.worker_id
        } else {
            String::new()
        },
        created_at_ms: j.created_ms,
        started_at_ms: j.started_ms,
        finished_at_ms: j.finished_ms,
        depends_on: j.depends_on.iter().map(|d| *d as u64).collect(),
        summary_json: j.summary_json,
    }
}

/// An artifact as `ListArtifacts` and `WatchCampaign` show it.
pub(crate) fn artifact_record(a: ArtifactRow) -> v1::ArtifactRecord {
    v1::ArtifactRecord {
        artifact: Some(a.artifact),
        job_id: a.job_id as u64,
        stage: a.stage,
        r#final: a.job_succeeded,
        created_at_ms: a.created_ms,
    }
}
