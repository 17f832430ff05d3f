//! `WatchCampaign`'s event streams. Each watched campaign has one reader task that reads the
//! campaign (its state and per-stage counts) after changes, at most every [`MIN_INTERVAL`]
//! (longer when a read is slow) and at least every [`MAX_INTERVAL`], and hands the result, a
//! [`Snapshot`], to all its watchers through a `tokio::sync::watch` channel. Each watcher
//! sends what differs from what it sent before: each changed stage, each new artifact, a state
//! change. The stream ends with a terminal state, or with the store's error.
//!
//! Why one reader per campaign: the stage counts are a `GROUP BY` over all the campaign's
//! jobs, and the campaign changes with every lease, heartbeat and completion. When every
//! watcher ran that query itself, 50 watchers of a 1,000-worker campaign spent the
//! coordinator's CPU on it and the workers' RPCs waited (BENCHMARKS.md, "Load"). Now the cost
//! is one query per interval whatever the number of watchers. The reader ends when its last
//! watcher leaves or the campaign ends.

use super::errors::store_status;
use super::messages::{artifact_record, campaign_message, campaign_or_404};
use super::shared::Core;
use crate::now_ms;
use pushgen_proto::v1;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, watch};
use tonic::Status;

/// Shortest time between two reads of a campaign: a burst of changes is coalesced into one
/// update, and progress still moves four times a second.
const MIN_INTERVAL: Duration = Duration::from_millis(250);
/// Longest time between two reads, changed or not (a retry backoff ends without a change
/// notification; a watcher also learns this way that the store is unreachable).
const MAX_INTERVAL: Duration = Duration::from_secs(2);
/// A read may take at most this share of the reader's time: the next read waits this many
/// times the last read's duration if that is longer than [`MIN_INTERVAL`].
const READ_DUTY: u32 = 5;

/// One read of a watched campaign, shared by its watchers.
#[derive(Debug)]
pub(crate) struct Snapshot {
    /// When it was read, ms since the Unix epoch.
    time_ms: i64,
    /// What was read, or the status the read failed with (the last snapshot then).
    read: Result<CampaignRead, Status>,
}

/// A campaign's state and stages as read.
#[derive(Debug)]
struct CampaignRead {
    state: v1::CampaignState,
    error: String,
    stages: Vec<v1::StageStatus>,
    /// The highest artifact id of the campaign (0: none yet): watchers that have sent
    /// fewer look for the new ones.
    last_artifact: i64,
}

type Snapshots = watch::Sender<Option<Arc<Snapshot>>>;

/// The readers of the campaigns being watched, by campaign id.
#[derive(Default)]
pub(crate) struct Watched(Mutex<HashMap<String, Arc<Snapshots>>>);

impl Watched {
    /// The snapshots of campaign `id`, starting its reader if it has none. The receiver
    /// counts its current snapshot (if any) as not yet seen.
    fn subscribe(&self, core: &Arc<Core>, id: &str) -> watch::Receiver<Option<Arc<Snapshot>>> {
        let mut readers = self.0.lock().unwrap_or_else(|e| e.into_inner());
        let mut rx = match readers.get(id) {
            Some(tx) => tx.subscribe(),
            None => {
                let (tx, rx) = watch::channel(None);
                let tx = Arc::new(tx);
                readers.insert(id.to_string(), tx.clone());
                tokio::spawn(read_campaign(core.clone(), id.to_string(), tx));
                rx
            }
        };
        rx.mark_changed();
        rx
    }

    /// Takes `id`'s reader `tx` out if no watcher holds it (true), else leaves it (false).
    /// Under the lock that [`Watched::subscribe`] takes, so no watcher joins a reader that
    /// is ending.
    fn leave_if_unwatched(&self, id: &str, tx: &Arc<Snapshots>) -> bool {
        let mut readers = self.0.lock().unwrap_or_else(|e| e.into_inner());
        if tx.receiver_count() > 0 {
            return false;
        }
        if readers.get(id).is_some_and(|t| Arc::ptr_eq(t, tx)) {
            readers.remove(id);
        }
        true
    }

    /// Takes `id`'s reader `tx` out whatever its watchers (before its last snapshot).
    fn leave(&self, id: &str, tx: &Arc<Snapshots>) {
        let mut readers = self.0.lock().unwrap_or_else(|e| e.into_inner());
        if readers.get(id).is_some_and(|t| Arc::ptr_eq(t, tx)) {
            readers.remove(id);
        }
    }
}

/// The reader of campaign `id`: reads it and sends the snapshot to `tx` until the campaign
/// ends, a read fails, or no watcher is left.
async fn read_campaign(core: Arc<Core>, id: String, tx: Arc<Snapshots>) {
    let mut changed = core.changed.subscribe();
    let mut last_artifact = 0i64;
    loop {
        changed.borrow_and_update();
        let started = Instant::now();
        let snapshot = read_once(&core, &id, &mut last_artifact).await;
        let took = started.elapsed();
        let last = match &snapshot.read {
            Ok(r) => r.state.is_terminal(),
            Err(_) => true,
        };
        if last {
            // Out of the map first: a watcher that saw the last snapshot and ended has no
            // reader left behind it, and one that comes later starts a new reader.
            core.watched.leave(&id, &tx);
            tx.send_replace(Some(Arc::new(snapshot)));
            return;
        }
        tx.send_replace(Some(Arc::new(snapshot)));
        let earliest = started + MIN_INTERVAL.max(took * READ_DUTY);
        let latest = started + MAX_INTERVAL.max(took * READ_DUTY);
        tokio::select! {
            _ = changed.changed() => {}
            _ = tokio::time::sleep_until(latest.into()) => {}
            _ = tx.closed() => {}
        }
        if core.watched.leave_if_unwatched(&id, &tx) {
            return;
        }
        tokio::time::sleep_until(earliest.into()).await;
    }
}

/// Reads campaign `id` once; `last_artifact` is the highest artifact id read so far (only
/// newer rows are read).
async fn read_once(core: &Core, id: &str, last_artifact: &mut i64) -> Snapshot {
    let store = core.store.as_ref();
    let time_ms = now_ms();
    let read = async {
        let row = campaign_or_404(store, id).await?;
        let (state, error) = (row.state, row.error.clone());
        let msg = campaign_message(store, &core.training, row, false).await?;
        for a in store
            .list_artifacts(id, *last_artifact)
            .await
            .map_err(store_status)?
        {
            *last_artifact = (*last_artifact).max(a.id);
        }
        Ok(CampaignRead {
            state,
            error,
            stages: msg.stages,
            last_artifact: *last_artifact,
        })
    }
    .await;
    Snapshot { time_ms, read }
}

/// Sends campaign `id`'s events to `tx` until the campaign ends, the watcher hangs up, or
/// the store fails (sent as the last item).
pub(crate) async fn stream_events(
    core: Arc<Core>,
    id: String,
    tx: mpsc::Sender<Result<v1::CampaignEvent, Status>>,
) {
    let mut snapshots = core.watched.subscribe(&core, &id);
    let mut stages: HashMap<String, v1::StageStatus> = HashMap::new();
    let mut state = v1::CampaignState::Unspecified;
    let mut last_artifact = 0i64;
    loop {
        tokio::select! {
            // An error only once the reader has ended and its last snapshot was taken.
            r = snapshots.changed() => if r.is_err() { return },
            _ = tx.closed() => return,
        }
        let Some(snapshot) = snapshots.borrow_and_update().clone() else {
            continue;
        };
        let read = match &snapshot.read {
            Ok(read) => read,
            Err(status) => {
                let _ = tx.send(Err(status.clone())).await;
                return;
            }
        };
        let mut events = Vec::new();
        for s in &read.stages {
            if stages.get(&s.stage) != Some(s) {
                stages.insert(s.stage.clone(), s.clone());
                events.push(v1::campaign_event::Event::Stage(s.clone()));
            }
        }
        if read.last_artifact > last_artifact {
            // Only the new rows, and only for a watcher that has not sent them.
            match core.store.list_artifacts(&id, last_artifact).await {
                Ok(artifacts) => {
                    for a in artifacts {
                        last_artifact = last_artifact.max(a.id);
                        events.push(v1::campaign_event::Event::Artifact(v1::ArtifactEvent {
                            record: Some(artifact_record(a)),
                        }));
                    }
                }
                Err(e) => {
                    let _ = tx.send(Err(store_status(e))).await;
                    return;
                }
            }
        }
        if read.state != state {
            state = read.state;
            events.push(v1::campaign_event::Event::State(v1::CampaignStateChange {
                state: read.state as i32,
                error: read.error.clone(),
            }));
        }
        for e in events {
            let ev = v1::CampaignEvent {
                time_ms: snapshot.time_ms,
                event: Some(e),
            };
            if tx.send(Ok(ev)).await.is_err() {
                return;
            }
        }
        if state.is_terminal() {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::server::Config;
    use crate::server::batching::queues;

    /// A coordinator core on a fresh SQLite store with one bench campaign: the core, the
    /// campaign's id and the directory (kept for the test's length).
    async fn core_with_a_campaign() -> (Arc<Core>, String, tempfile::TempDir) {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}", dir.path().join("watch.db").display());
        let store = crate::store::open(&url).await.unwrap();
        let campaign = crate::bench::bench_campaign(10);
        let id = campaign.id.clone();
        store.create_campaign(campaign, now_ms()).await.unwrap();
        let (batches, _receivers) = queues();
        let core = Arc::new(Core::new(
            Config::new(store, "t0ken", "bench://none"),
            batches,
        ));
        (core, id, dir)
    }

    fn readers(core: &Core) -> usize {
        core.watched.0.lock().unwrap().len()
    }

    #[tokio::test]
    async fn watchers_of_a_campaign_share_one_reader_that_ends_with_the_last_of_them() {
        let (core, id, _dir) = core_with_a_campaign().await;
        let mut streams = Vec::new();
        for _ in 0..10 {
            let (tx, rx) = mpsc::channel(16);
            tokio::spawn(stream_events(core.clone(), id.clone(), tx));
            streams.push(rx);
        }
        for rx in &mut streams {
            // The first read: the bench campaign's one stage, then its state.
            let first = rx.recv().await.unwrap().unwrap().event.unwrap();
            assert!(
                matches!(&first, v1::campaign_event::Event::Stage(s) if s.stage == "noop"),
                "{first:?}"
            );
            let second = rx.recv().await.unwrap().unwrap().event.unwrap();
            assert!(
                matches!(&second, v1::campaign_event::Event::State(s)
                    if s.state == v1::CampaignState::Queued as i32),
                "{second:?}"
            );
        }
        assert_eq!(readers(&core), 1, "one reader for all the watchers");
        drop(streams);
        // The reader ends once its watchers have hung up (bounded, so a leak fails the test).
        let deadline = Instant::now() + Duration::from_secs(30);
        while readers(&core) > 0 {
            assert!(
                Instant::now() < deadline,
                "the reader outlived its watchers"
            );
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }

    #[tokio::test]
    async fn a_watch_ends_with_the_campaign_and_so_does_its_reader() {
        let (core, id, _dir) = core_with_a_campaign().await;
        let (tx, mut rx) = mpsc::channel(16);
        let watch = tokio::spawn(stream_events(core.clone(), id.clone(), tx));
        core.store.cancel_campaign(&id, now_ms()).await.unwrap();
        core.bump();
        let mut last_state = None;
        while let Some(event) = rx.recv().await {
            if let Some(v1::campaign_event::Event::State(s)) = event.unwrap().event {
                last_state = Some(s.state);
            }
        }
        assert_eq!(last_state, Some(v1::CampaignState::Cancelled as i32));
        watch.await.unwrap();
        assert_eq!(
            readers(&core),
            0,
            "the reader of an ended campaign has gone"
        );
    }
}
