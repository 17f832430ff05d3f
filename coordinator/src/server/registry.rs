//! The worker registry: the incarnations that called `RegisterWorker`, with what they run and
//! when they were last heard from. It lives in memory only: after a restart workers get
//! `NOT_FOUND` on their next call and register again.

use pushgen_proto::v1;
use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};
use tonic::Status;

/// A registered worker incarnation.
#[derive(Debug, Clone)]
pub(crate) struct WorkerInfo {
    pub(crate) name: String,
    pub(crate) kinds: Vec<v1::JobKind>,
    pub(crate) policies: Vec<v1::EvalPolicy>,
    pub(crate) last_seen: Instant,
}

/// The registered workers by id.
#[derive(Default)]
pub(crate) struct WorkerRegistry {
    workers: Mutex<HashMap<String, WorkerInfo>>,
}

impl WorkerRegistry {
    /// Registers a worker incarnation under a fresh id (a UUIDv7 with a `w` prefix).
    pub(crate) fn register(&self, info: WorkerInfo) -> String {
        let worker_id = format!("w{}", uuid::Uuid::now_v7().simple());
        self.lock().insert(worker_id.clone(), info);
        worker_id
    }

    /// Marks a worker as seen now and returns what it registered; an unknown id is
    /// `NOT_FOUND` with what to do.
    pub(crate) fn touch(&self, worker_id: &str) -> Result<WorkerInfo, Status> {
        let mut workers = self.lock();
        let info = workers.get_mut(worker_id).ok_or_else(|| {
            Status::not_found(format!(
                "unknown worker id {worker_id:?} (the coordinator restarted or never saw it): \
                 call RegisterWorker again"
            ))
        })?;
        info.last_seen = Instant::now();
        Ok(info.clone())
    }

    /// Workers heard from within `horizon`.
    pub(crate) fn live(&self, horizon: Duration) -> usize {
        self.lock()
            .values()
            .filter(|w| w.last_seen.elapsed() <= horizon)
            .count()
    }

    /// Every registered worker, by id.
    pub(crate) fn snapshot(&self) -> Vec<(String, WorkerInfo)> {
        let mut all: Vec<_> = self
            .lock()
            .iter()
            .map(|(id, w)| (id.clone(), w.clone()))
            .collect();
        all.sort_by(|a, b| a.0.cmp(&b.0));
        all
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, WorkerInfo>> {
        self.workers.lock().unwrap_or_else(|e| e.into_inner())
    }
}
