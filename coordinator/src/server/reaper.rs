//! The lease reaper: takes back leases whose worker stopped heartbeating (requeued, or failed
//! for good once their attempts are used up) and wakes the long-polling `LeaseJobs` calls.

use super::shared::Core;
use crate::now_ms;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;

/// Runs reaper passes until `stop` turns true: every `reaper_interval`, by default a quarter
/// of the lease TTL within [10 ms, 1 s].
pub(crate) async fn run(core: Arc<Core>, mut stop: watch::Receiver<bool>) {
    let every = core.config.reaper_interval.unwrap_or_else(|| {
        (core.config.lease_ttl / 4).clamp(Duration::from_millis(10), Duration::from_secs(1))
    });
    let mut tick = tokio::time::interval(every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = stop.wait_for(|s| *s) => return,
        }
        match core.store.reap_expired(&core.config.retry, now_ms()).await {
            Ok(expired) if !expired.is_empty() => {
                for e in &expired {
                    core.metrics.lease_expired(&e.class, e.requeued);
                    tracing::warn!(
                        job = e.job_id, campaign = %e.campaign_id, worker = %e.worker_id,
                        requeued = e.requeued, "lease expired"
                    );
                }
                core.ready.notify_waiters();
                core.bump();
            }
            Ok(_) => {}
            Err(e) => tracing::error!(error = %e, "reaper pass failed"),
        }
    }
}
