//! The training board: the latest [`v1::TrainingProgress`] of each train job, as its trainer
//! sent it with a heartbeat, kept in memory for `JobInfo.training`, the train stage's
//! `StageStatus.training` (and so `WatchCampaign`) and the training gauges on `/metrics`.
//!
//! Why memory and not the job store: it changes with every trainer heartbeat and matters only
//! while the job runs. After a coordinator restart the next heartbeat (one interval) brings it
//! back; the durable loss curve is in the checkpoints' metadata and the campaign's report.

use crate::bounded::FifoMap;
use pushgen_proto::v1;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Train jobs remembered at most; the oldest is forgotten first (one per running campaign is
/// the usual number).
const CAPACITY: usize = 4_096;

/// One train job's latest progress.
#[derive(Debug, Clone)]
struct Entry {
    campaign_id: String,
    progress: v1::TrainingProgress,
    updated: Instant,
}

/// The latest training progress by job id.
#[derive(Debug)]
pub(crate) struct TrainingBoard {
    jobs: Mutex<FifoMap<u64, Entry>>,
    /// A job heard from within this long is live (its gauges are on `/metrics`).
    live_for: Duration,
}

/// A live train job on `/metrics`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct LiveTraining {
    pub(crate) campaign_id: String,
    pub(crate) job_id: u64,
    pub(crate) progress: v1::TrainingProgress,
}

impl TrainingBoard {
    /// An empty board; a job counts as live for `live_for` after its last report.
    pub(crate) fn new(live_for: Duration) -> Self {
        Self {
            jobs: Mutex::new(FifoMap::new(CAPACITY)),
            live_for,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, FifoMap<u64, Entry>> {
        self.jobs.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The campaign of job `job_id` if the board knows the job.
    pub(crate) fn campaign_of(&self, job_id: u64) -> Option<String> {
        self.lock().get(&job_id).map(|e| e.campaign_id.clone())
    }

    /// Records `progress` of job `job_id` of campaign `campaign_id`.
    pub(crate) fn record(&self, job_id: u64, campaign_id: &str, progress: v1::TrainingProgress) {
        self.lock().insert(
            job_id,
            Entry {
                campaign_id: campaign_id.to_string(),
                progress,
                updated: Instant::now(),
            },
        );
    }

    /// Job `job_id`'s latest progress.
    pub(crate) fn of_job(&self, job_id: u64) -> Option<v1::TrainingProgress> {
        self.lock().get(&job_id).map(|e| e.progress)
    }

    /// The latest progress any train job of campaign `campaign_id` reported.
    pub(crate) fn of_campaign(&self, campaign_id: &str) -> Option<v1::TrainingProgress> {
        self.lock()
            .values()
            .filter(|e| e.campaign_id == campaign_id)
            .max_by_key(|e| e.updated)
            .map(|e| e.progress)
    }

    /// Every job heard from within the live period, by campaign then job id.
    pub(crate) fn live(&self) -> Vec<LiveTraining> {
        let now = Instant::now();
        let jobs = self.lock();
        let mut live: Vec<LiveTraining> = jobs
            .iter()
            .filter(|(_, e)| now.duration_since(e.updated) <= self.live_for)
            .map(|(id, e)| LiveTraining {
                campaign_id: e.campaign_id.clone(),
                job_id: *id,
                progress: e.progress,
            })
            .collect();
        live.sort_by(|a, b| (&a.campaign_id, a.job_id).cmp(&(&b.campaign_id, b.job_id)));
        live
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn progress(step: u64) -> v1::TrainingProgress {
        v1::TrainingProgress {
            step,
            total_steps: 100,
            images_per_s: 300.0,
            loss_step: step,
            train_loss: 0.5,
            validation_loss: None,
        }
    }

    #[test]
    fn the_latest_report_wins_per_job_and_per_campaign() {
        let board = TrainingBoard::new(Duration::from_secs(60));
        board.record(7, "c1", progress(10));
        board.record(7, "c1", progress(20));
        board.record(9, "c2", progress(5));
        assert_eq!(board.of_job(7).unwrap().step, 20);
        assert_eq!(board.of_campaign("c1").unwrap().step, 20);
        assert_eq!(board.of_campaign("c2").unwrap().step, 5);
        assert_eq!(board.of_campaign("c3"), None);
        assert_eq!(board.campaign_of(9).as_deref(), Some("c2"));
        let live = board.live();
        assert_eq!(
            live.iter()
                .map(|l| (l.campaign_id.as_str(), l.job_id))
                .collect::<Vec<_>>(),
            [("c1", 7), ("c2", 9)]
        );
    }

    #[test]
    fn a_job_not_heard_from_leaves_the_live_set_but_keeps_its_progress() {
        let board = TrainingBoard::new(Duration::ZERO);
        board.record(7, "c1", progress(10));
        std::thread::sleep(Duration::from_millis(5));
        assert!(board.live().is_empty());
        assert_eq!(board.of_job(7).unwrap().step, 10);
    }
}
