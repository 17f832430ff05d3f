//! `WatchCampaign`'s event stream: after every change of any campaign (and at least every
//! 2 s) the watched campaign is read again and what differs from what was sent is sent: each
//! changed stage, each new artifact, a state change. The stream ends with a terminal state.

use super::errors::store_status;
use super::messages::{artifact_record, campaign_message, campaign_or_404};
use super::shared::Core;
use crate::now_ms;
use pushgen_proto::v1;
use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;
use tonic::Status;

/// Sends campaign `id`'s events to `tx` until the campaign ends, the watcher hangs up, or
/// the store fails (sent as the last item).
pub(crate) async fn stream_events(
    core: Arc<Core>,
    id: String,
    tx: mpsc::Sender<Result<v1::CampaignEvent, Status>>,
) {
    let mut changed = core.changed.subscribe();
    let mut stages: HashMap<String, v1::StageStatus> = HashMap::new();
    let mut state = v1::CampaignState::Unspecified;
    let mut last_artifact = 0i64;
    let store = core.store.as_ref();
    loop {
        changed.borrow_and_update();
        let step = async {
            let row = campaign_or_404(store, &id).await?;
            let msg = campaign_message(store, row.clone(), false).await?;
            let now = now_ms();
            let mut events = Vec::new();
            for s in msg.stages {
                if stages.get(&s.stage) != Some(&s) {
                    stages.insert(s.stage.clone(), s.clone());
                    events.push(v1::campaign_event::Event::Stage(s));
                }
            }
            for a in store
                .list_artifacts(&id, last_artifact)
                .await
                .map_err(store_status)?
            {
                last_artifact = last_artifact.max(a.id);
                events.push(v1::campaign_event::Event::Artifact(v1::ArtifactEvent {
                    record: Some(artifact_record(a)),
                }));
            }
            if row.state != state {
                state = row.state;
                events.push(v1::campaign_event::Event::State(v1::CampaignStateChange {
                    state: row.state as i32,
                    error: row.error.clone(),
                }));
            }
            Ok::<_, Status>((now, events, row.state.is_terminal()))
        };
        match step.await {
            Ok((now, events, terminal)) => {
                for e in events {
                    let ev = v1::CampaignEvent {
                        time_ms: now,
                        event: Some(e),
                    };
                    if tx.send(Ok(ev)).await.is_err() {
                        return;
                    }
                }
                if terminal {
                    return;
                }
            }
            Err(status) => {
                let _ = tx.send(Err(status)).await;
                return;
            }
        }
        tokio::select! {
            r = changed.changed() => if r.is_err() { return },
            _ = tokio::time::sleep(Duration::from_secs(2)) => {}
            _ = tx.closed() => return,
        }
        // Coalesce bursts of changes into one update.
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
