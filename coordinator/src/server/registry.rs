//! The worker registry: the incarnations that called `RegisterWorker`, with what they run and
//! when they were last heard from. It lives in memory only: after a restart workers get
//! `NOT_FOUND` on their next call and register again.
//!
//! It is bounded: a worker not heard from for the eviction horizon (see [`eviction_horizon`])
//! is forgotten, and a registration into a full registry ([`MAX_WORKERS`]) first forgets the
//! worker heard from least recently. A forgotten worker that comes back gets `NOT_FOUND` and
//! registers again, as after a restart; its leases are not tied to its id, so they carry on.

use pushgen_proto::v1;
use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};
use tonic::Status;

/// Most worker incarnations registered at once.
pub const MAX_WORKERS: usize = 16_384;
/// The shortest eviction horizon: a live worker calls at least every `MAX_WAIT_MS` (a long
/// poll) or heartbeat interval, far more often than this.
pub const MIN_EVICTION_HORIZON: Duration = Duration::from_secs(600);

/// How long a worker may go unheard before it is forgotten: [`MIN_EVICTION_HORIZON`], or 20
/// heartbeat intervals if that is longer.
pub(crate) fn eviction_horizon(heartbeat_interval: Duration) -> Duration {
    MIN_EVICTION_HORIZON.max(heartbeat_interval * 20)
}

/// A registered worker incarnation.
#[derive(Debug, Clone)]
pub(crate) struct WorkerInfo {
    pub(crate) name: String,
    pub(crate) kinds: Vec<v1::JobKind>,
    pub(crate) policies: Vec<v1::EvalPolicy>,
    /// The spec features it declared (`RegisterWorkerRequest::spec_features`).
    pub(crate) spec_features: Vec<String>,
    pub(crate) last_seen: Instant,
}

/// The registered workers by id.
pub(crate) struct WorkerRegistry {
    state: Mutex<State>,
    /// Workers not heard from for this long are forgotten.
    horizon: Duration,
    /// Most workers held.
    capacity: usize,
}

struct State {
    workers: HashMap<String, WorkerInfo>,
    /// When workers older than the horizon were last forgotten.
    last_sweep: Instant,
}

impl WorkerRegistry {
    /// An empty registry that forgets workers unheard for `horizon` and holds at most
    /// `capacity` (at least 1).
    pub(crate) fn new(horizon: Duration, capacity: usize) -> Self {
        Self {
            state: Mutex::new(State {
                workers: HashMap::new(),
                last_sweep: Instant::now(),
            }),
            horizon,
            capacity: capacity.max(1),
        }
    }

    /// Registers a worker incarnation under a fresh id (a UUIDv7 with a `w` prefix), seen at
    /// `info.last_seen`. Only a registration adds an entry, so this is where the registry is
    /// kept within its bounds: every quarter horizon the workers unheard for the horizon are
    /// forgotten, and when it is full the least recently heard one is.
    pub(crate) fn register(&self, info: WorkerInfo) -> String {
        let now = info.last_seen;
        let worker_id = format!("w{}", uuid::Uuid::now_v7().simple());
        let mut s = self.lock();
        let full = s.workers.len() >= self.capacity;
        if full || now.saturating_duration_since(s.last_sweep) >= self.horizon / 4 {
            let before = s.workers.len();
            s.workers
                .retain(|_, w| now.saturating_duration_since(w.last_seen) < self.horizon);
            s.last_sweep = now;
            let forgotten = before - s.workers.len();
            if forgotten > 0 {
                tracing::info!(
                    forgotten,
                    horizon_s = self.horizon.as_secs(),
                    "forgot workers not heard from within the horizon"
                );
            }
        }
        if s.workers.len() >= self.capacity {
            let oldest = s
                .workers
                .iter()
                .min_by_key(|(_, w)| w.last_seen)
                .map(|(id, _)| id.clone());
            if let Some(id) = oldest {
                tracing::warn!(worker = %id, capacity = self.capacity,
                    "worker registry full: forgot the worker heard from least recently");
                s.workers.remove(&id);
            }
        }
        s.workers.insert(worker_id.clone(), info);
        worker_id
    }

    /// Marks a worker as seen now and returns what it registered; an unknown id is
    /// `NOT_FOUND` with what to do.
    pub(crate) fn touch(&self, worker_id: &str) -> Result<WorkerInfo, Status> {
        self.touch_at(worker_id, Instant::now())
    }

    fn touch_at(&self, worker_id: &str, now: Instant) -> Result<WorkerInfo, Status> {
        let mut s = self.lock();
        let info = s.workers.get_mut(worker_id).ok_or_else(|| {
            Status::not_found(format!(
                "unknown worker id {worker_id:?} (the coordinator restarted, never saw it, or \
                 forgot it after {} s without a call): call RegisterWorker again",
                self.horizon.as_secs()
            ))
        })?;
        info.last_seen = info.last_seen.max(now);
        Ok(info.clone())
    }

    /// Workers heard from within `horizon`.
    pub(crate) fn live(&self, horizon: Duration) -> usize {
        self.lock()
            .workers
            .values()
            .filter(|w| w.last_seen.elapsed() <= horizon)
            .count()
    }

    /// Every registered worker, by id.
    pub(crate) fn snapshot(&self) -> Vec<(String, WorkerInfo)> {
        let mut all: Vec<_> = self
            .lock()
            .workers
            .iter()
            .map(|(id, w)| (id.clone(), w.clone()))
            .collect();
        all.sort_by(|a, b| a.0.cmp(&b.0));
        all
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seen_at(last_seen: Instant) -> WorkerInfo {
        WorkerInfo {
            name: "w".into(),
            kinds: vec![v1::JobKind::Noop],
            policies: vec![],
            spec_features: vec![],
            last_seen,
        }
    }

    /// Time is passed in (registrations carry it, `touch_at` takes it), so no test sleeps.
    #[test]
    fn workers_unheard_for_the_horizon_are_forgotten_and_others_kept() {
        let horizon = Duration::from_secs(600);
        let reg = WorkerRegistry::new(horizon, 100);
        let t0 = Instant::now();
        let quiet = reg.register(seen_at(t0));
        let busy = reg.register(seen_at(t0));
        // `busy` calls now and then; `quiet` never again.
        for minute in 1..=15 {
            reg.touch_at(&busy, t0 + Duration::from_secs(60 * minute))
                .unwrap();
        }
        // A registration past the horizon sweeps: `quiet` is gone, `busy` stays.
        let late = reg.register(seen_at(t0 + Duration::from_secs(15 * 60)));
        let e = reg.touch_at(&quiet, t0 + horizon * 2).unwrap_err();
        assert_eq!(e.code(), tonic::Code::NotFound);
        assert!(e.message().contains("RegisterWorker"), "{}", e.message());
        reg.touch_at(&busy, t0 + horizon * 2).unwrap();
        reg.touch_at(&late, t0 + horizon * 2).unwrap();
        assert_eq!(reg.snapshot().len(), 2);
        // Forgotten, it registers again under a new id and is known again.
        let again = reg.register(seen_at(t0 + horizon * 2));
        assert_ne!(again, quiet);
        reg.touch_at(&again, t0 + horizon * 2).unwrap();
    }

    #[test]
    fn a_full_registry_forgets_the_worker_heard_from_least_recently() {
        let reg = WorkerRegistry::new(Duration::from_secs(600), 3);
        let t0 = Instant::now();
        let ids: Vec<String> = (0..3)
            .map(|i| reg.register(seen_at(t0 + Duration::from_secs(i))))
            .collect();
        // The first-registered is the most recently heard from.
        reg.touch_at(&ids[0], t0 + Duration::from_secs(10)).unwrap();
        let newcomer = reg.register(seen_at(t0 + Duration::from_secs(11)));
        assert_eq!(reg.snapshot().len(), 3);
        assert!(reg.touch_at(&ids[1], t0 + Duration::from_secs(12)).is_err());
        for id in [&ids[0], &ids[2], &newcomer] {
            reg.touch_at(id, t0 + Duration::from_secs(12)).unwrap();
        }
        // Many registrations later it still holds 3.
        for i in 0..1000 {
            reg.register(seen_at(t0 + Duration::from_secs(20 + i)));
        }
        assert_eq!(reg.snapshot().len(), 3);
    }

    #[test]
    fn the_horizon_is_at_least_ten_minutes_and_twenty_heartbeats() {
        assert_eq!(
            eviction_horizon(Duration::from_secs(10)),
            MIN_EVICTION_HORIZON
        );
        assert_eq!(
            eviction_horizon(Duration::from_secs(60)),
            Duration::from_secs(1200)
        );
    }
}
