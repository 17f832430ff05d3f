//! The state that the services, the batchers, the reaper and the metrics server share.

use super::Config;
use super::batching::BatchQueues;
use super::registry::{MAX_WORKERS, WorkerRegistry, eviction_horizon};
use super::spec_cache::SpecCache;
use super::training::TrainingBoard;
use super::watch::Watched;
use crate::metrics::Metrics;
use crate::store::SharedStore;
use pushgen_proto::Auth;
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::{Notify, watch};

/// State shared by the services, the batchers, the reaper and the metrics server.
pub(crate) struct Core {
    pub(crate) store: SharedStore,
    pub(crate) config: Config,
    /// The bearer-token check of every RPC and of `/status`.
    pub(crate) auth: Auth,
    pub(crate) metrics: Arc<Metrics>,
    pub(crate) workers: WorkerRegistry,
    pub(crate) specs: SpecCache,
    /// The latest training progress of each train job.
    pub(crate) training: TrainingBoard,
    /// The queues to the lease and completion batchers.
    pub(crate) batches: BatchQueues,
    /// Jobs may have become ready (long-polling `LeaseJobs` calls wait on it).
    pub(crate) ready: Notify,
    /// Bumped on every change of any campaign (watchers re-read theirs).
    pub(crate) changed: watch::Sender<u64>,
    /// The readers of the campaigns being watched (`WatchCampaign`).
    pub(crate) watched: Watched,
    pub(crate) started: Instant,
}

impl Core {
    /// Fresh state around `config`, feeding the batchers through `batches`.
    pub(crate) fn new(config: Config, batches: BatchQueues) -> Self {
        Self {
            store: config.store.clone(),
            metrics: Arc::new(Metrics::new()),
            auth: Auth::new(&config.token),
            workers: WorkerRegistry::new(eviction_horizon(config.heartbeat_interval), MAX_WORKERS),
            specs: SpecCache::default(),
            // Live like a worker: heard from within three heartbeat intervals.
            training: TrainingBoard::new(config.heartbeat_interval * 3),
            batches,
            ready: Notify::new(),
            changed: watch::channel(0).0,
            watched: Watched::default(),
            started: Instant::now(),
            config,
        }
    }

    /// Tells the watchers that some campaign changed.
    pub(crate) fn bump(&self) {
        self.changed.send_modify(|g| *g += 1);
    }

    /// Workers heard from within three heartbeat intervals.
    pub(crate) fn live_workers(&self) -> usize {
        self.workers.live(self.config.heartbeat_interval * 3)
    }
}
