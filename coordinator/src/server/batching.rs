//! Group commit: `LeaseJobs`, `Heartbeat` and `CompleteJob` calls are queued to batcher tasks
//! that each drain whatever is waiting (up to [`MAX_BATCH`]) into one store transaction, so
//! under load many workers share a commit and at low load a call goes straight through. The
//! batchers run in the caller's [`JoinSet`] until told to stop, so `run` can wait for them to
//! end.
//!
//! Heartbeats are most of the calls (a fleet of 1,000 workers heartbeating every 0.5 s sends
//! 2,000 a second): one transaction each kept SQLite's single writer and PostgreSQL's commits
//! busy and made every other call wait behind them.

use super::MAX_BATCH;
use super::errors::{shutting_down, store_status};
use super::shared::Core;
use crate::now_ms;
use crate::store::{Beat, Completed, Completion, Lease, LeaseRequest, LostLease, StoreError};
use std::sync::Arc;
use tokio::sync::{mpsc, oneshot, watch};
use tokio::task::JoinSet;
use tonic::Status;

/// Consecutive yields without a new call after which a batch is closed.
const LINGER_YIELDS: u32 = 3;

/// Calls waiting in a queue.
const QUEUE_DEPTH: usize = 4096;

type LeaseCall = (LeaseRequest, oneshot::Sender<Result<Vec<Lease>, Status>>);
type CompleteCall = (Completion, oneshot::Sender<Result<Completed, Status>>);
type HeartbeatCall = (Vec<Beat>, oneshot::Sender<Result<Vec<LostLease>, Status>>);
type Queue<T> = Arc<tokio::sync::Mutex<mpsc::Receiver<T>>>;

/// The sending side of the batch queues: what the services call.
pub(crate) struct BatchQueues {
    lease: mpsc::Sender<LeaseCall>,
    heartbeat: mpsc::Sender<HeartbeatCall>,
    complete: mpsc::Sender<CompleteCall>,
}

/// The receiving side of the batch queues, for [`spawn`].
pub(crate) struct BatchReceivers {
    lease: mpsc::Receiver<LeaseCall>,
    heartbeat: mpsc::Receiver<HeartbeatCall>,
    complete: mpsc::Receiver<CompleteCall>,
}

/// Empty queues.
pub(crate) fn queues() -> (BatchQueues, BatchReceivers) {
    let (lease_tx, lease_rx) = mpsc::channel(QUEUE_DEPTH);
    let (heartbeat_tx, heartbeat_rx) = mpsc::channel(QUEUE_DEPTH);
    let (complete_tx, complete_rx) = mpsc::channel(QUEUE_DEPTH);
    (
        BatchQueues {
            lease: lease_tx,
            heartbeat: heartbeat_tx,
            complete: complete_tx,
        },
        BatchReceivers {
            lease: lease_rx,
            heartbeat: heartbeat_rx,
            complete: complete_rx,
        },
    )
}

impl BatchQueues {
    /// Leases jobs for one request in the next lease batch.
    pub(crate) async fn lease(&self, request: LeaseRequest) -> Result<Vec<Lease>, Status> {
        let (tx, rx) = oneshot::channel();
        self.lease
            .send((request, tx))
            .await
            .map_err(|_| shutting_down())?;
        rx.await.map_err(|_| shutting_down())?
    }

    /// Renews one worker's leases (`beats`, not empty) in the next heartbeat batch: those of
    /// its leases that are gone.
    pub(crate) async fn heartbeat(&self, beats: Vec<Beat>) -> Result<Vec<LostLease>, Status> {
        let (tx, rx) = oneshot::channel();
        self.heartbeat
            .send((beats, tx))
            .await
            .map_err(|_| shutting_down())?;
        rx.await.map_err(|_| shutting_down())?
    }

    /// Completes one job in the next completion batch.
    pub(crate) async fn complete(&self, completion: Completion) -> Result<Completed, Status> {
        let (tx, rx) = oneshot::channel();
        self.complete
            .send((completion, tx))
            .await
            .map_err(|_| shutting_down())?;
        rx.await.map_err(|_| shutting_down())?
    }
}

/// Starts `per_queue` batchers on each queue in `tasks`; they end once `stop` turns true (or
/// its sender is dropped). SQLite has one writer, so it gets one per queue; PostgreSQL commits
/// concurrent transactions in parallel (and flushes their WAL together), so it gets a few.
///
/// The batchers cannot wait for their queues to close instead: the senders live in [`Core`],
/// which the batchers themselves (and every other task) hold.
pub(crate) fn spawn(
    tasks: &mut JoinSet<()>,
    core: Arc<Core>,
    receivers: BatchReceivers,
    per_queue: usize,
    stop: watch::Receiver<bool>,
) {
    let lease_rx = Arc::new(tokio::sync::Mutex::new(receivers.lease));
    let heartbeat_rx = Arc::new(tokio::sync::Mutex::new(receivers.heartbeat));
    let complete_rx = Arc::new(tokio::sync::Mutex::new(receivers.complete));
    for _ in 0..per_queue.max(1) {
        tasks.spawn(lease_batcher(core.clone(), lease_rx.clone(), stop.clone()));
        tasks.spawn(heartbeat_batcher(
            core.clone(),
            heartbeat_rx.clone(),
            stop.clone(),
        ));
        tasks.spawn(complete_batcher(
            core.clone(),
            complete_rx.clone(),
            stop.clone(),
        ));
    }
}

/// The next batch, or `None` once `stop` says so. A batch being gathered when the stop comes
/// is dropped before reaching the store, so its callers are told the coordinator is shutting
/// down (by then the gRPC server has already answered every call it accepted).
async fn next_batch_or_stop<T>(
    rx: &tokio::sync::Mutex<mpsc::Receiver<T>>,
    stop: &mut watch::Receiver<bool>,
) -> Option<Vec<T>> {
    tokio::select! {
        biased;
        _ = stop.wait_for(|s| *s) => None,
        calls = next_batch(rx) => calls,
    }
}

/// Waits for one call, then takes whatever else is already queued, up to [`MAX_BATCH`].
async fn next_batch<T>(rx: &tokio::sync::Mutex<mpsc::Receiver<T>>) -> Option<Vec<T>> {
    let mut rx = rx.lock().await;
    let first = rx.recv().await?;
    let mut calls = vec![first];
    // Let the handlers that are already runnable enqueue their calls too (group commit):
    // yielding costs nothing when nothing else is runnable, and under load it turns many
    // one-call transactions into a few large ones.
    let mut quiet = 0;
    while calls.len() < MAX_BATCH && quiet < LINGER_YIELDS {
        let before = calls.len();
        while calls.len() < MAX_BATCH {
            match rx.try_recv() {
                Ok(c) => calls.push(c),
                Err(_) => break,
            }
        }
        quiet = if calls.len() == before { quiet + 1 } else { 0 };
        tokio::task::yield_now().await;
    }
    Some(calls)
}

/// Sends one error to every caller of a failed batch.
fn fail_batch<T, R>(calls: Vec<(T, oneshot::Sender<Result<R, Status>>)>, e: StoreError) {
    let status = store_status(e);
    for (_, reply) in calls {
        let _ = reply.send(Err(status.clone()));
    }
}

async fn lease_batcher(core: Arc<Core>, rx: Queue<LeaseCall>, mut stop: watch::Receiver<bool>) {
    while let Some(calls) = next_batch_or_stop(&rx, &mut stop).await {
        core.metrics.observe_batch("lease", calls.len());
        let reqs: Vec<LeaseRequest> = calls.iter().map(|(r, _)| r.clone()).collect();
        match core.store.lease(&reqs, now_ms()).await {
            Ok(results) => {
                let mut any = false;
                for ((_, reply), leases) in calls.into_iter().zip(results) {
                    for l in &leases {
                        core.metrics.lease_granted(&l.job.kind, &l.job.stage);
                    }
                    any |= !leases.is_empty();
                    let _ = reply.send(Ok(leases));
                }
                if any {
                    core.bump();
                }
            }
            Err(e) => fail_batch(calls, e),
        }
    }
}

async fn heartbeat_batcher(
    core: Arc<Core>,
    rx: Queue<HeartbeatCall>,
    mut stop: watch::Receiver<bool>,
) {
    let ttl_ms = core.config.lease_ttl.as_millis() as i64;
    while let Some(calls) = next_batch_or_stop(&rx, &mut stop).await {
        core.metrics.observe_batch("heartbeat", calls.len());
        let beats: Vec<Beat> = calls.iter().flat_map(|(b, _)| b.iter().cloned()).collect();
        match core.store.heartbeat(&beats, ttl_ms, now_ms()).await {
            Ok(lost) => {
                for (mine, reply) in calls {
                    // Lost leases are rare: a scan of them per call costs nothing.
                    let gone = lost
                        .iter()
                        .filter(|l| {
                            mine.iter()
                                .any(|b| b.job_id == l.job_id && b.token == l.token)
                        })
                        .cloned()
                        .collect();
                    let _ = reply.send(Ok(gone));
                }
                core.bump();
            }
            Err(e) => fail_batch(calls, e),
        }
    }
}

async fn complete_batcher(
    core: Arc<Core>,
    rx: Queue<CompleteCall>,
    mut stop: watch::Receiver<bool>,
) {
    while let Some(calls) = next_batch_or_stop(&rx, &mut stop).await {
        core.metrics.observe_batch("complete", calls.len());
        let batch: Vec<Completion> = calls.iter().map(|(c, _)| c.clone()).collect();
        match core.store.complete(&batch, now_ms()).await {
            Ok(results) => {
                let mut unblocked = false;
                let mut finished: Vec<String> = Vec::new();
                for ((c, reply), r) in calls.into_iter().zip(results) {
                    let r = match r {
                        Ok(done) => {
                            unblocked |= done.unblocked > 0;
                            core.metrics.job_completed(&done, &c.outputs);
                            if done.campaign_succeeded && !finished.contains(&done.campaign_id) {
                                tracing::info!(campaign = %done.campaign_id, "campaign succeeded");
                                finished.push(done.campaign_id.clone());
                            }
                            Ok(done)
                        }
                        Err(e) => Err(store_status(e)),
                    };
                    let _ = reply.send(r);
                }
                if unblocked {
                    core.ready.notify_waiters();
                }
                core.bump();
            }
            Err(e) => fail_batch(calls, e),
        }
    }
}
