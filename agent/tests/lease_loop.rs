//! The lease loop driven in-process by a scripted coordinator, on tokio's paused clock: each
//! test scripts the coordinator's replies and a job's behaviour, then checks every call the
//! coordinator saw, with the (virtual) time it came at, and the agent's stats.
//!
//! The coordinator in these tests asks for a heartbeat every second, so a job running from
//! t = 0 beats at 0 s, 1 s, 2 s, ... (the first tick comes at once). Job durations and drain
//! timeouts are chosen off the whole seconds so that no two timers fire together.

use pushgen_agent::{
    AgentConfig, AgentError, AgentStats, CoordinatorClient, JobContext, JobError, JobExecutor,
    JobOutcome, Rpc, run_agent_with,
};
use pushgen_artifacts::{ArtifactKind, ArtifactRef};
use pushgen_proto::{CampaignSpec, JobParams, v1};
use std::collections::VecDeque;
use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::watch;
use tokio::time::{Instant, sleep};
use tonic::Status;

/// A call the coordinator saw.
#[derive(Debug, Clone, PartialEq)]
enum Call {
    Register,
    Lease,
    Heartbeat {
        job_id: u64,
        token: String,
        progress: f64,
        samples: u64,
        training: Option<v1::TrainingProgress>,
    },
    Complete {
        job_id: u64,
        token: String,
        outputs: Vec<String>,
        summary_json: String,
    },
    Fail {
        job_id: u64,
        token: String,
        error: String,
        retryable: bool,
    },
    Release {
        job_id: u64,
        token: String,
    },
    Publish {
        job_id: u64,
        token: String,
        key: String,
    },
}

/// The coordinator's scripted replies. A reply script that runs out answers as a healthy
/// coordinator would (registrations and reports accepted, leases renewed), except leasing:
/// once `leases` is used up the coordinator asks the agent to shut down, so every test ends
/// by itself.
///
/// Each accepted registration gets the next id (`w1`, `w2`, ...), and every lease and
/// heartbeat must come under the latest one: a test scripts `NOT_FOUND` (a restarted
/// coordinator that forgot the agent) and the fake checks that the agent moved to its new id.
struct Script {
    heartbeat_interval_ms: u32,
    registers: VecDeque<Result<(), Status>>,
    leases: VecDeque<Result<Vec<v1::LeasedJob>, Status>>,
    heartbeats: VecDeque<Result<v1::HeartbeatResponse, Status>>,
    complete: Option<Status>,
    publish: Option<Status>,
}

impl Default for Script {
    fn default() -> Self {
        Self {
            heartbeat_interval_ms: 1000,
            registers: VecDeque::new(),
            leases: VecDeque::new(),
            heartbeats: VecDeque::new(),
            complete: None,
            publish: None,
        }
    }
}

struct FakeCoordinator {
    script: Mutex<Script>,
    registrations: Mutex<u32>,
    calls: Mutex<Vec<(Duration, Call)>>,
    /// The `cpu_ms` of every completion, in order (kept out of [`Call`]: it is measured).
    completion_cpu_ms: Mutex<Vec<u64>>,
    started: Instant,
    shutdown: Arc<watch::Sender<bool>>,
}

impl FakeCoordinator {
    fn new(script: Script, shutdown: Arc<watch::Sender<bool>>) -> Arc<Self> {
        Arc::new(Self {
            script: Mutex::new(script),
            registrations: Mutex::default(),
            calls: Mutex::default(),
            completion_cpu_ms: Mutex::default(),
            started: Instant::now(),
            shutdown,
        })
    }

    fn record(&self, call: Call) {
        let at = self.started.elapsed();
        self.calls.lock().unwrap().push((at, call));
    }

    fn calls(&self) -> Vec<(Duration, Call)> {
        self.calls.lock().unwrap().clone()
    }

    /// The id of the latest accepted registration.
    fn worker_id(&self) -> String {
        format!("w{}", self.registrations.lock().unwrap())
    }

    fn reply<T: Send + 'static>(&self, call: Call, reply: Result<T, Status>) -> Rpc<'_, T> {
        self.record(call);
        Box::pin(std::future::ready(reply))
    }
}

impl CoordinatorClient for FakeCoordinator {
    fn register(&self, _: v1::RegisterWorkerRequest) -> Rpc<'_, v1::RegisterWorkerResponse> {
        let (interval, refusal) = {
            let mut script = self.script.lock().unwrap();
            let refusal = script.registers.pop_front().and_then(Result::err);
            (script.heartbeat_interval_ms, refusal)
        };
        if refusal.is_none() {
            *self.registrations.lock().unwrap() += 1;
        }
        let reply = refusal.map_or_else(
            || {
                Ok(v1::RegisterWorkerResponse {
                    worker_id: self.worker_id(),
                    lease_ttl_ms: 30_000,
                    heartbeat_interval_ms: interval,
                    artifact_root: "memory://".into(),
                })
            },
            Err,
        );
        self.reply(Call::Register, reply)
    }

    fn lease(&self, request: v1::LeaseJobsRequest) -> Rpc<'_, v1::LeaseJobsResponse> {
        assert_eq!(request.worker_id, self.worker_id());
        assert_eq!(request.max_jobs, 1);
        let next = self.script.lock().unwrap().leases.pop_front();
        let reply = next.unwrap_or_else(|| {
            self.shutdown.send_replace(true);
            Ok(Vec::new())
        });
        self.reply(
            Call::Lease,
            reply.map(|jobs| v1::LeaseJobsResponse {
                jobs,
                lease_ttl_ms: 30_000,
            }),
        )
    }

    fn heartbeat(&self, request: v1::HeartbeatRequest) -> Rpc<'_, v1::HeartbeatResponse> {
        assert_eq!(request.worker_id, self.worker_id());
        let [lease] = &request.leases[..] else {
            panic!("one job at a time, one lease per heartbeat: {request:?}");
        };
        let next = self.script.lock().unwrap().heartbeats.pop_front();
        self.reply(
            Call::Heartbeat {
                job_id: lease.job_id,
                token: lease.lease_token.clone(),
                progress: lease.progress,
                samples: lease.samples,
                training: lease.training,
            },
            next.unwrap_or_else(|| Ok(v1::HeartbeatResponse::default())),
        )
    }

    fn complete(&self, request: v1::CompleteJobRequest) -> Rpc<'_, v1::CompleteJobResponse> {
        let refusal = self.script.lock().unwrap().complete.take();
        self.completion_cpu_ms.lock().unwrap().push(request.cpu_ms);
        self.reply(
            Call::Complete {
                job_id: request.job_id,
                token: request.lease_token,
                outputs: request.outputs.into_iter().map(|r| r.key).collect(),
                summary_json: request.summary_json,
            },
            refusal.map_or(Ok(v1::CompleteJobResponse::default()), Err),
        )
    }

    fn fail(&self, request: v1::FailJobRequest) -> Rpc<'_, v1::FailJobResponse> {
        self.reply(
            Call::Fail {
                job_id: request.job_id,
                token: request.lease_token,
                error: request.error,
                retryable: request.retryable,
            },
            Ok(v1::FailJobResponse::default()),
        )
    }

    fn release(&self, request: v1::ReleaseJobRequest) -> Rpc<'_, v1::ReleaseJobResponse> {
        self.reply(
            Call::Release {
                job_id: request.job_id,
                token: request.lease_token,
            },
            Ok(v1::ReleaseJobResponse::default()),
        )
    }

    fn publish(&self, request: v1::PublishArtifactRequest) -> Rpc<'_, v1::PublishArtifactResponse> {
        let refusal = self.script.lock().unwrap().publish.take();
        self.reply(
            Call::Publish {
                job_id: request.job_id,
                token: request.lease_token,
                key: request.artifact.map(|a| a.key).unwrap_or_default(),
            },
            refusal.map_or(Ok(v1::PublishArtifactResponse::default()), Err),
        )
    }
}

/// A job runner from a closure.
struct Jobs<F>(F);

impl<F, Fut> JobExecutor for Jobs<F>
where
    F: Fn(JobContext) -> Fut + Send + Sync + 'static,
    Fut: Future<Output = Result<JobOutcome, JobError>> + Send + 'static,
{
    fn run(&self, ctx: JobContext) -> impl Future<Output = Result<JobOutcome, JobError>> + Send {
        (self.0)(ctx)
    }
}

/// What a test can see of a job from outside: whether it ran to its end, whether its future
/// was dropped (finished or aborted), and its lease-lost flag.
#[derive(Clone, Default)]
struct JobProbe {
    finished: Arc<AtomicBool>,
    dropped: Arc<AtomicBool>,
    lost_flag: Arc<Mutex<Option<Arc<AtomicBool>>>>,
}

/// Sets the probe's `dropped` when the job's future goes away.
struct DropGuard(Arc<AtomicBool>);

impl Drop for DropGuard {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

impl JobProbe {
    /// Called first thing in a job: keeps its lost flag and arms the drop guard.
    fn enter(&self, ctx: &JobContext) -> DropGuard {
        *self.lost_flag.lock().unwrap() = Some(ctx.lost_flag());
        DropGuard(self.dropped.clone())
    }

    fn finished(&self) -> bool {
        self.finished.load(Ordering::Relaxed)
    }

    fn dropped(&self) -> bool {
        self.dropped.load(Ordering::Relaxed)
    }

    fn saw_lease_lost(&self) -> bool {
        let flag = self.lost_flag.lock().unwrap();
        flag.as_ref().expect("the job ran").load(Ordering::Relaxed)
    }
}

/// A job that calls `on_start`, then would run for an hour unless it is aborted.
fn hour_long(probe: &JobProbe, on_start: impl Fn() + Send + Sync + 'static) -> impl JobExecutor {
    let probe = probe.clone();
    Jobs(move |ctx: JobContext| {
        let p = probe.clone();
        let guard = p.enter(&ctx);
        on_start();
        async move {
            let _guard = guard;
            sleep(Duration::from_secs(3600)).await;
            p.finished.store(true, Ordering::Relaxed);
            Ok(JobOutcome::default())
        }
    })
}

fn token(job_id: u64) -> String {
    format!("token-{job_id}")
}

/// A well-formed lease of a `report` job of the smoke campaign.
fn leased(job_id: u64) -> v1::LeasedJob {
    v1::LeasedJob {
        job_id,
        campaign_id: "c1".into(),
        kind: v1::JobKind::Report as i32,
        params: Some(JobParams::Report.to_proto()),
        spec: Some(CampaignSpec::smoke().to_proto()),
        lease_token: token(job_id),
        attempt: 1,
        key: JobParams::Report.key_stem(),
        ..Default::default()
    }
}

fn config(drain_timeout: Duration, max_jobs: Option<u64>) -> AgentConfig {
    AgentConfig {
        name: "agent-under-test".into(),
        kinds: vec![v1::JobKind::Report],
        eval_policies: Vec::new(),
        lease_wait: Duration::from_secs(2),
        drain_timeout,
        max_jobs,
    }
}

fn shard(key: &str) -> ArtifactRef {
    ArtifactRef {
        key: key.into(),
        kind: ArtifactKind::Shard,
        size_bytes: 100,
        records: 30,
        sha256: "00".repeat(32),
    }
}

fn secs(s: f64) -> Duration {
    Duration::from_secs_f64(s)
}

fn completed(job_id: u64, outputs: &[&str], summary_json: &str) -> Call {
    Call::Complete {
        job_id,
        token: token(job_id),
        outputs: outputs.iter().map(|k| k.to_string()).collect(),
        summary_json: summary_json.into(),
    }
}

fn failed(job_id: u64, error: &str, retryable: bool) -> Call {
    Call::Fail {
        job_id,
        token: token(job_id),
        error: error.into(),
        retryable,
    }
}

fn released(job_id: u64) -> Call {
    Call::Release {
        job_id,
        token: token(job_id),
    }
}

fn only_completed(n: u64) -> AgentStats {
    AgentStats {
        completed: n,
        ..AgentStats::default()
    }
}

fn only_failed(n: u64) -> AgentStats {
    AgentStats {
        failed: n,
        ..AgentStats::default()
    }
}

fn only_lost(n: u64) -> AgentStats {
    AgentStats {
        lost: n,
        ..AgentStats::default()
    }
}

fn only_released(n: u64) -> AgentStats {
    AgentStats {
        released: n,
        ..AgentStats::default()
    }
}

fn beat(job_id: u64, progress: f64, samples: u64) -> Call {
    Call::Heartbeat {
        job_id,
        token: token(job_id),
        progress,
        samples,
        training: None,
    }
}

/// The coordinator and the agent's shutdown channel, which the coordinator (and a job) can
/// trigger.
struct Harness {
    coordinator: Arc<FakeCoordinator>,
    shutdown_tx: Arc<watch::Sender<bool>>,
    shutdown_rx: watch::Receiver<bool>,
}

impl Harness {
    fn new(script: Script) -> Self {
        let (tx, shutdown_rx) = watch::channel(false);
        let shutdown_tx = Arc::new(tx);
        Self {
            coordinator: FakeCoordinator::new(script, shutdown_tx.clone()),
            shutdown_tx,
            shutdown_rx,
        }
    }

    async fn run<E: JobExecutor>(
        &self,
        config: AgentConfig,
        jobs: E,
    ) -> Result<AgentStats, AgentError> {
        run_agent_with(
            self.coordinator.clone(),
            config,
            Arc::new(jobs),
            self.shutdown_rx.clone(),
        )
        .await
    }
}

/// Lets every timer a leftover task could still be waiting on fire: a job that was not
/// aborted would finish here.
async fn long_after() {
    sleep(Duration::from_secs(24 * 3600)).await;
}

#[tokio::test(start_paused = true)]
async fn a_lost_lease_aborts_the_job_and_reports_nothing() {
    let h = Harness::new(Script {
        leases: [Ok(vec![leased(7)])].into(),
        heartbeats: [
            Ok(v1::HeartbeatResponse::default()),
            Ok(v1::HeartbeatResponse {
                lost: vec![v1::LostLease {
                    job_id: 7,
                    lease_token: token(7),
                    reason: v1::LeaseLoss::Expired as i32,
                }],
                lease_ttl_ms: 30_000,
            }),
        ]
        .into(),
        ..Script::default()
    });
    let probe = JobProbe::default();
    let stats = h
        .run(config(secs(10.0), None), hour_long(&probe, || {}))
        .await
        .unwrap();
    long_after().await;
    assert_eq!(stats, only_lost(1));
    assert_eq!(
        h.coordinator.calls(),
        vec![
            (secs(0.0), Call::Register),
            (secs(0.0), Call::Lease),
            (secs(0.0), beat(7, 0.0, 0)),
            (secs(1.0), beat(7, 0.0, 0)),
            // Abandoned at once: no complete, fail or release, straight back to leasing.
            (secs(1.0), Call::Lease),
        ]
    );
    assert!(probe.saw_lease_lost(), "the job's lost flag is set");
    assert!(probe.dropped() && !probe.finished(), "the job was aborted");
}

#[tokio::test(start_paused = true)]
async fn a_refused_heartbeat_is_logged_and_the_job_goes_on() {
    let h = Harness::new(Script {
        leases: [Ok(vec![leased(3)])].into(),
        heartbeats: [
            Err(Status::unavailable("coordinator restarting")),
            Err(Status::deadline_exceeded("slow store")),
        ]
        .into(),
        ..Script::default()
    });
    let probe = JobProbe::default();
    let p = probe.clone();
    let stats = h
        .run(
            config(secs(10.0), None),
            Jobs(move |ctx: JobContext| {
                let p = p.clone();
                async move {
                    let _guard = p.enter(&ctx);
                    sleep(secs(2.5)).await;
                    Ok(JobOutcome {
                        outputs: vec![shard("campaigns/c1/report/table1.md")],
                        summary_json: "{}".into(),
                    })
                }
            }),
        )
        .await
        .unwrap();
    assert_eq!(stats, only_completed(1));
    assert_eq!(
        h.coordinator.calls(),
        vec![
            (secs(0.0), Call::Register),
            (secs(0.0), Call::Lease),
            (secs(0.0), beat(3, 0.0, 0)),
            (secs(1.0), beat(3, 0.0, 0)),
            (secs(2.0), beat(3, 0.0, 0)),
            (
                secs(2.5),
                completed(3, &["campaigns/c1/report/table1.md"], "{}")
            ),
            (secs(2.5), Call::Lease),
        ]
    );
    assert!(!probe.saw_lease_lost());
}

#[tokio::test(start_paused = true)]
async fn shutdown_releases_a_job_that_outlives_the_drain_timeout() {
    let h = Harness::new(Script {
        leases: [Ok(vec![leased(5)])].into(),
        ..Script::default()
    });
    let probe = JobProbe::default();
    let stop = h.shutdown_tx.clone();
    let stats = h
        .run(
            config(secs(2.5), None),
            hour_long(&probe, move || {
                stop.send_replace(true);
            }),
        )
        .await
        .unwrap();
    long_after().await;
    assert_eq!(stats, only_released(1));
    assert_eq!(
        h.coordinator.calls(),
        vec![
            (secs(0.0), Call::Register),
            (secs(0.0), Call::Lease),
            (secs(0.0), beat(5, 0.0, 0)),
            // Still renewing the lease while it drains.
            (secs(1.0), beat(5, 0.0, 0)),
            (secs(2.0), beat(5, 0.0, 0)),
            (secs(2.5), released(5)),
            // No lease after shutdown.
        ]
    );
    assert!(probe.saw_lease_lost(), "a released job is told to stop");
    assert!(probe.dropped() && !probe.finished(), "the job was aborted");
}

#[tokio::test(start_paused = true)]
async fn shutdown_lets_a_job_finish_within_the_drain_timeout() {
    let h = Harness::new(Script {
        leases: [Ok(vec![leased(5)]), Ok(vec![leased(6)])].into(),
        ..Script::default()
    });
    let stop = h.shutdown_tx.clone();
    let stats = h
        .run(
            config(secs(2.5), None),
            Jobs(move |_ctx: JobContext| {
                let stop = stop.clone();
                async move {
                    stop.send_replace(true);
                    sleep(secs(1.5)).await;
                    Ok(JobOutcome {
                        outputs: Vec::new(),
                        summary_json: r#"{"done":true}"#.into(),
                    })
                }
            }),
        )
        .await
        .unwrap();
    assert_eq!(stats, only_completed(1));
    assert_eq!(
        h.coordinator.calls(),
        vec![
            (secs(0.0), Call::Register),
            (secs(0.0), Call::Lease),
            (secs(0.0), beat(5, 0.0, 0)),
            (secs(1.0), beat(5, 0.0, 0)),
            (secs(1.5), completed(5, &[], r#"{"done":true}"#)),
            // Job 6 is never leased: shutdown stops leasing.
        ]
    );
}

#[tokio::test(start_paused = true)]
async fn failed_jobs_are_reported_with_their_reason_and_retryability() {
    let h = Harness::new(Script {
        leases: [
            Ok(vec![leased(1)]),
            Ok(vec![leased(2)]),
            Ok(vec![leased(3)]),
        ]
        .into(),
        ..Script::default()
    });
    let stats = h
        .run(
            config(secs(10.0), None),
            Jobs(|ctx: JobContext| async move {
                sleep(secs(0.5)).await;
                match ctx.job.job_id {
                    1 => Err(JobError::permanent("6x14 is not a size of this campaign")),
                    2 => Err(JobError::Retryable(anyhow::anyhow!("the store timed out"))),
                    _ => panic!("a bug in the job"),
                }
            }),
        )
        .await
        .unwrap();
    assert_eq!(stats, only_failed(3));
    let calls = h.coordinator.calls();
    assert_eq!(
        calls[..8],
        [
            (secs(0.0), Call::Register),
            (secs(0.0), Call::Lease),
            (secs(0.0), beat(1, 0.0, 0)),
            (
                secs(0.5),
                failed(1, "6x14 is not a size of this campaign", false)
            ),
            (secs(0.5), Call::Lease),
            (secs(0.5), beat(2, 0.0, 0)),
            (secs(1.0), failed(2, "the store timed out", true)),
            (secs(1.0), Call::Lease),
        ]
    );
    assert_eq!(calls[8], (secs(1.0), beat(3, 0.0, 0)));
    let (
        at,
        Call::Fail {
            job_id: 3,
            error,
            retryable: false,
            ..
        },
    ) = &calls[9]
    else {
        panic!("a panicking job fails permanently: {:?}", calls[9]);
    };
    assert_eq!(*at, secs(1.5));
    assert!(
        error.starts_with("the job panicked") && error.contains("a bug in the job"),
        "{error}"
    );
    assert_eq!(calls[10..], [(secs(1.5), Call::Lease)]);
}

#[tokio::test(start_paused = true)]
async fn a_malformed_lease_fails_without_running_the_job() {
    let no_params = v1::LeasedJob {
        params: None,
        ..leased(8)
    };
    let no_spec = v1::LeasedJob {
        spec: None,
        ..leased(9)
    };
    let h = Harness::new(Script {
        leases: [Ok(vec![no_params]), Ok(vec![no_spec])].into(),
        ..Script::default()
    });
    let ran = Arc::new(AtomicBool::new(false));
    let r = ran.clone();
    let stats = h
        .run(
            config(secs(10.0), None),
            Jobs(move |_ctx: JobContext| {
                r.store(true, Ordering::Relaxed);
                async { Ok(JobOutcome::default()) }
            }),
        )
        .await
        .unwrap();
    assert_eq!(stats, only_failed(2));
    assert!(!ran.load(Ordering::Relaxed));
    assert_eq!(
        h.coordinator.calls(),
        vec![
            (secs(0.0), Call::Register),
            (secs(0.0), Call::Lease),
            (secs(0.0), failed(8, "the lease has no parameters", false)),
            (secs(0.0), Call::Lease),
            (
                secs(0.0),
                failed(9, "the lease has no campaign spec", false)
            ),
            (secs(0.0), Call::Lease),
        ]
    );
}

#[tokio::test(start_paused = true)]
async fn a_completed_job_reports_its_progress_and_outputs() {
    let h = Harness::new(Script {
        leases: [Ok(vec![leased(4)]), Ok(vec![leased(5)])].into(),
        ..Script::default()
    });
    let stats = h
        .run(
            // Stops after one job, before the second lease.
            config(secs(10.0), Some(1)),
            Jobs(|ctx: JobContext| async move {
                ctx.set_progress(0.25, 10);
                sleep(secs(1.5)).await;
                let report = ctx.progress_reporter();
                std::thread::scope(|s| {
                    s.spawn(|| report(0.75, 30));
                });
                sleep(secs(1.0)).await;
                // Out-of-range fractions are clamped.
                ctx.set_progress(1.5, 40);
                sleep(secs(1.0)).await;
                Ok(JobOutcome {
                    outputs: vec![
                        shard("campaigns/c1/shards/a.safetensors"),
                        shard("campaigns/c1/shards/b.safetensors"),
                    ],
                    summary_json: r#"{"pairs":40}"#.into(),
                })
            }),
        )
        .await
        .unwrap();
    assert_eq!(stats, only_completed(1));
    assert_eq!(
        h.coordinator.calls(),
        vec![
            (secs(0.0), Call::Register),
            (secs(0.0), Call::Lease),
            (secs(0.0), beat(4, 0.0, 0)),
            (secs(1.0), beat(4, 0.25, 10)),
            (secs(2.0), beat(4, 0.75, 30)),
            (secs(3.0), beat(4, 1.0, 40)),
            (
                secs(3.5),
                completed(
                    4,
                    &[
                        "campaigns/c1/shards/a.safetensors",
                        "campaigns/c1/shards/b.safetensors"
                    ],
                    r#"{"pairs":40}"#
                )
            ),
        ]
    );
}

#[tokio::test(start_paused = true)]
async fn a_completion_says_how_much_cpu_time_its_attempt_used() {
    let h = Harness::new(Script {
        leases: [Ok(vec![leased(4)])].into(),
        ..Script::default()
    });
    const BURN_MS: u64 = 60;
    let stats = h
        .run(
            config(secs(10.0), Some(1)),
            Jobs(|_ctx: JobContext| async move {
                // Work until the process has used BURN_MS more CPU time (the clock is paused:
                // the job's wall time is zero, its CPU time is not).
                let start = pushgen_agent::process_cpu_ms();
                let mut x = 0u64;
                while pushgen_agent::process_cpu_ms() < start + BURN_MS {
                    for i in 0..10_000u64 {
                        x = std::hint::black_box(x.wrapping_mul(31).wrapping_add(i));
                    }
                }
                Ok(JobOutcome {
                    outputs: vec![],
                    summary_json: format!("{{\"x\":{}}}", x % 2),
                })
            }),
        )
        .await
        .unwrap();
    assert_eq!(stats, only_completed(1));
    let cpu = h.coordinator.completion_cpu_ms.lock().unwrap().clone();
    assert_eq!(cpu.len(), 1);
    assert!(cpu[0] >= BURN_MS, "{cpu:?}");
}

#[tokio::test(start_paused = true)]
async fn training_progress_rides_the_heartbeats_as_the_coordinator_accepts_it() {
    let h = Harness::new(Script {
        leases: [Ok(vec![leased(4)])].into(),
        ..Script::default()
    });
    let at = |step, train_loss, validation_loss| v1::TrainingProgress {
        step,
        total_steps: 100,
        images_per_s: 300.0,
        loss_step: step,
        train_loss,
        validation_loss,
    };
    h.run(
        config(secs(10.0), Some(1)),
        Jobs(move |ctx: JobContext| async move {
            ctx.set_training(at(50, 0.5, Some(0.6)));
            sleep(secs(1.5)).await;
            // A value the coordinator would refuse the whole heartbeat for is left out.
            ctx.set_training(v1::TrainingProgress {
                step: 200,
                images_per_s: f64::NAN,
                ..at(90, f64::INFINITY, Some(-1.0))
            });
            sleep(secs(1.0)).await;
            Ok(JobOutcome::default())
        }),
    )
    .await
    .unwrap();
    let sent: Vec<_> = h
        .coordinator
        .calls()
        .into_iter()
        .filter_map(|(_, c)| match c {
            Call::Heartbeat { training, .. } => Some(training),
            _ => None,
        })
        .collect();
    assert_eq!(
        sent,
        vec![
            None,
            Some(at(50, 0.5, Some(0.6))),
            Some(v1::TrainingProgress {
                step: 100,
                images_per_s: 0.0,
                loss_step: 90,
                ..at(100, 0.0, None)
            }),
        ]
    );
}

#[tokio::test(start_paused = true)]
async fn a_fenced_publish_marks_the_lease_lost_and_nothing_is_reported() {
    let h = Harness::new(Script {
        leases: [Ok(vec![leased(2)])].into(),
        publish: Some(Status::failed_precondition("the lease was re-granted")),
        ..Script::default()
    });
    let probe = JobProbe::default();
    let p = probe.clone();
    let stats = h
        .run(
            config(secs(10.0), None),
            Jobs(move |ctx: JobContext| {
                let p = p.clone();
                async move {
                    let _guard = p.enter(&ctx);
                    sleep(secs(0.5)).await;
                    let published = ctx.publish(&shard("campaigns/c1/checkpoints/s.json")).await;
                    assert!(
                        matches!(published, Err(JobError::LeaseLost)),
                        "{published:?}"
                    );
                    assert!(ctx.lease_lost());
                    published.map(|()| JobOutcome::default())
                }
            }),
        )
        .await
        .unwrap();
    assert_eq!(stats, only_lost(1));
    assert_eq!(
        h.coordinator.calls(),
        vec![
            (secs(0.0), Call::Register),
            (secs(0.0), Call::Lease),
            (secs(0.0), beat(2, 0.0, 0)),
            (
                secs(0.5),
                Call::Publish {
                    job_id: 2,
                    token: token(2),
                    key: "campaigns/c1/checkpoints/s.json".into(),
                }
            ),
            (secs(0.5), Call::Lease),
        ]
    );
    assert!(probe.saw_lease_lost());
}

#[tokio::test(start_paused = true)]
async fn a_fenced_completion_counts_as_lost() {
    let h = Harness::new(Script {
        leases: [Ok(vec![leased(6)])].into(),
        complete: Some(Status::failed_precondition("already completed")),
        ..Script::default()
    });
    let stats = h
        .run(
            config(secs(10.0), None),
            Jobs(|_ctx: JobContext| async { Ok(JobOutcome::default()) }),
        )
        .await
        .unwrap();
    assert_eq!(stats, only_lost(1));
    let calls: Vec<Call> = h.coordinator.calls().into_iter().map(|(_, c)| c).collect();
    assert_eq!(
        calls,
        vec![
            Call::Register,
            Call::Lease,
            beat(6, 0.0, 0),
            completed(6, &[], ""),
            // Neither failed nor retried: the lease is someone else's.
            Call::Lease,
        ]
    );
}

#[tokio::test(start_paused = true)]
async fn failed_lease_requests_back_off_and_a_refused_token_ends_the_agent() {
    let h = Harness::new(Script {
        leases: [
            Err(Status::unavailable("starting")),
            Err(Status::unavailable("starting")),
            Err(Status::internal("database locked")),
            Ok(Vec::new()),
            Err(Status::unavailable("restarting")),
            Err(Status::unauthenticated("bad token")),
        ]
        .into(),
        ..Script::default()
    });
    let err = h
        .run(
            config(secs(10.0), None),
            Jobs(|_ctx: JobContext| async { Ok(JobOutcome::default()) }),
        )
        .await
        .unwrap_err();
    assert!(
        matches!(&err, AgentError::TokenRefused(s) if s.code() == tonic::Code::Unauthenticated),
        "{err:?}"
    );
    assert_eq!(
        err.to_string(),
        "the coordinator refused the token: bad token"
    );
    // 100 ms, doubling; a successful lease request starts over.
    assert_eq!(
        h.coordinator.calls(),
        vec![
            (secs(0.0), Call::Register),
            (secs(0.0), Call::Lease),
            (secs(0.1), Call::Lease),
            (secs(0.3), Call::Lease),
            (secs(0.7), Call::Lease),
            (secs(0.7), Call::Lease),
            (secs(0.8), Call::Lease),
        ]
    );
}

#[tokio::test(start_paused = true)]
async fn heartbeats_come_at_least_50_ms_apart() {
    let h = Harness::new(Script {
        // The coordinator asks for heartbeats as often as possible.
        heartbeat_interval_ms: 0,
        leases: [Ok(vec![leased(1)])].into(),
        ..Script::default()
    });
    let stats = h
        .run(
            config(secs(10.0), Some(1)),
            Jobs(|_ctx: JobContext| async {
                sleep(Duration::from_millis(120)).await;
                Ok(JobOutcome::default())
            }),
        )
        .await
        .unwrap();
    assert_eq!(stats, only_completed(1));
    let beats: Vec<Duration> = h
        .coordinator
        .calls()
        .into_iter()
        .filter(|(_, c)| matches!(c, Call::Heartbeat { .. }))
        .map(|(at, _)| at)
        .collect();
    assert_eq!(beats, [0, 50, 100].map(Duration::from_millis));
}

#[tokio::test(start_paused = true)]
async fn an_unknown_worker_id_registers_again_and_leases_on() {
    let h = Harness::new(Script {
        leases: [
            Err(Status::not_found("unknown worker id \"w1\"")),
            Ok(vec![leased(2)]),
        ]
        .into(),
        ..Script::default()
    });
    let stats = h
        .run(
            config(secs(10.0), None),
            Jobs(|_ctx: JobContext| async { Ok(JobOutcome::default()) }),
        )
        .await
        .unwrap();
    assert_eq!(stats, only_completed(1));
    // Registered again at once (no backoff); the fake checked that the lease, heartbeat and
    // next lease after it came as `w2`.
    assert_eq!(
        h.coordinator.calls(),
        vec![
            (secs(0.0), Call::Register),
            (secs(0.0), Call::Lease),
            (secs(0.0), Call::Register),
            (secs(0.0), Call::Lease),
            (secs(0.0), beat(2, 0.0, 0)),
            (secs(0.0), completed(2, &[], "")),
            (secs(0.0), Call::Lease),
        ]
    );
    assert_eq!(h.coordinator.worker_id(), "w2");
}

#[tokio::test(start_paused = true)]
async fn a_running_job_keeps_its_lease_across_a_coordinator_restart() {
    let h = Harness::new(Script {
        leases: [Ok(vec![leased(4)])].into(),
        heartbeats: [
            Ok(v1::HeartbeatResponse::default()),
            Err(Status::not_found("unknown worker id \"w1\"")),
        ]
        .into(),
        ..Script::default()
    });
    let probe = JobProbe::default();
    let p = probe.clone();
    let stats = h
        .run(
            config(secs(10.0), None),
            Jobs(move |ctx: JobContext| {
                let p = p.clone();
                async move {
                    let _guard = p.enter(&ctx);
                    sleep(secs(2.5)).await;
                    Ok(JobOutcome::default())
                }
            }),
        )
        .await
        .unwrap();
    assert_eq!(stats, only_completed(1));
    // The job is not interrupted: the beat after the new registration renews the same lease
    // token under `w2`, and the completion carries that token.
    assert_eq!(
        h.coordinator.calls(),
        vec![
            (secs(0.0), Call::Register),
            (secs(0.0), Call::Lease),
            (secs(0.0), beat(4, 0.0, 0)),
            (secs(1.0), beat(4, 0.0, 0)),
            (secs(1.0), Call::Register),
            (secs(2.0), beat(4, 0.0, 0)),
            (secs(2.5), completed(4, &[], "")),
            (secs(2.5), Call::Lease),
        ]
    );
    assert!(!probe.saw_lease_lost());
    assert_eq!(h.coordinator.worker_id(), "w2");
}

#[tokio::test(start_paused = true)]
async fn a_lease_that_expired_while_the_coordinator_was_down_is_abandoned_after_registering_again()
{
    let h = Harness::new(Script {
        leases: [Ok(vec![leased(6)])].into(),
        heartbeats: [
            Ok(v1::HeartbeatResponse::default()),
            Err(Status::unavailable("connection refused")),
            Err(Status::unavailable("connection refused")),
            Err(Status::not_found("unknown worker id \"w1\"")),
            Ok(v1::HeartbeatResponse {
                lost: vec![v1::LostLease {
                    job_id: 6,
                    lease_token: token(6),
                    reason: v1::LeaseLoss::Expired as i32,
                }],
                lease_ttl_ms: 30_000,
            }),
        ]
        .into(),
        ..Script::default()
    });
    let probe = JobProbe::default();
    let stats = h
        .run(config(secs(10.0), None), hour_long(&probe, || {}))
        .await
        .unwrap();
    long_after().await;
    assert_eq!(stats, only_lost(1));
    assert_eq!(
        h.coordinator.calls(),
        vec![
            (secs(0.0), Call::Register),
            (secs(0.0), Call::Lease),
            (secs(0.0), beat(6, 0.0, 0)),
            (secs(1.0), beat(6, 0.0, 0)),
            (secs(2.0), beat(6, 0.0, 0)),
            (secs(3.0), beat(6, 0.0, 0)),
            (secs(3.0), Call::Register),
            (secs(4.0), beat(6, 0.0, 0)),
            // The new holder's results count: nothing reported, back to leasing as `w2`.
            (secs(4.0), Call::Lease),
        ]
    );
    assert!(probe.saw_lease_lost() && probe.dropped() && !probe.finished());
}

#[tokio::test(start_paused = true)]
async fn registering_again_backs_off_while_the_coordinator_refuses_it() {
    let unknown = || Err(Status::not_found("unknown worker id \"w1\""));
    let h = Harness::new(Script {
        registers: [Ok(()), Err(Status::unavailable("store not ready"))].into(),
        leases: [unknown(), unknown(), Ok(vec![leased(1)])].into(),
        ..Script::default()
    });
    let stats = h
        .run(
            config(secs(10.0), None),
            Jobs(|_ctx: JobContext| async { Ok(JobOutcome::default()) }),
        )
        .await
        .unwrap();
    assert_eq!(stats, only_completed(1));
    // A refused registration waits the lease backoff (100 ms) and leases again under the old
    // id, which a restarted coordinator answers with `NOT_FOUND` again.
    assert_eq!(
        h.coordinator.calls(),
        vec![
            (secs(0.0), Call::Register),
            (secs(0.0), Call::Lease),
            (secs(0.0), Call::Register),
            (secs(0.1), Call::Lease),
            (secs(0.1), Call::Register),
            (secs(0.1), Call::Lease),
            (secs(0.1), beat(1, 0.0, 0)),
            (secs(0.1), completed(1, &[], "")),
            (secs(0.1), Call::Lease),
        ]
    );
    assert_eq!(h.coordinator.worker_id(), "w2");
}

/// An agent cut off from the coordinator (every heartbeat fails) stops its job by itself when
/// the lease's time to live (30 s here) has passed since the last renewal, and reports
/// nothing: by then the job may be someone else's.
#[tokio::test(start_paused = true)]
async fn a_job_whose_lease_deadline_passes_without_a_heartbeat_stops_by_itself() {
    let h = Harness::new(Script {
        leases: [Ok(vec![leased(9)])].into(),
        heartbeats: (0..100)
            .map(|_| Err(Status::unavailable("partitioned")))
            .collect(),
        ..Script::default()
    });
    let probe = JobProbe::default();
    let stats = h
        .run(config(secs(10.0), None), hour_long(&probe, || {}))
        .await
        .unwrap();
    long_after().await;
    assert_eq!(stats, only_lost(1));
    let calls = h.coordinator.calls();
    let beats: Vec<Duration> = calls
        .iter()
        .filter(|(_, c)| matches!(c, Call::Heartbeat { .. }))
        .map(|(at, _)| *at)
        .collect();
    assert_eq!(beats.first(), Some(&secs(0.0)));
    assert!(
        beats.iter().all(|at| *at <= secs(30.0)),
        "beats at {beats:?}"
    );
    // Straight back to leasing once the 30 s are up: no complete, fail or release.
    assert_eq!(calls.last(), Some(&(secs(30.0), Call::Lease)), "{calls:#?}");
    assert!(probe.saw_lease_lost() && probe.dropped() && !probe.finished());
}

/// A completion the coordinator refuses for what it is (here: too large) is reported with
/// FailJob, its reason and no retry, instead of waiting for the lease to expire.
#[tokio::test(start_paused = true)]
async fn a_completion_refused_for_its_content_fails_the_job_with_the_reason() {
    let h = Harness::new(Script {
        leases: [Ok(vec![leased(4)])].into(),
        complete: Some(Status::invalid_argument(
            "summary_json: 300000 bytes, at most 262144",
        )),
        ..Script::default()
    });
    let stats = h
        .run(
            config(secs(10.0), None),
            Jobs(|_ctx: JobContext| async { Ok(JobOutcome::default()) }),
        )
        .await
        .unwrap();
    assert_eq!(stats, only_failed(1));
    let calls: Vec<Call> = h.coordinator.calls().into_iter().map(|(_, c)| c).collect();
    assert_eq!(
        calls,
        vec![
            Call::Register,
            Call::Lease,
            beat(4, 0.0, 0),
            completed(4, &[], ""),
            failed(
                4,
                "the coordinator refused the job's completion (InvalidArgument): \
                 summary_json: 300000 bytes, at most 262144",
                false
            ),
            Call::Lease,
        ]
    );
}

/// A completion lost in transit is sent again (after 200 ms) and counts once it lands.
#[tokio::test(start_paused = true)]
async fn a_completion_that_fails_in_transit_is_retried() {
    let h = Harness::new(Script {
        leases: [Ok(vec![leased(2)])].into(),
        complete: Some(Status::unavailable("connection reset")),
        ..Script::default()
    });
    let stats = h
        .run(
            config(secs(10.0), None),
            Jobs(|_ctx: JobContext| async { Ok(JobOutcome::default()) }),
        )
        .await
        .unwrap();
    assert_eq!(stats, only_completed(1));
    assert_eq!(
        h.coordinator.calls(),
        vec![
            (secs(0.0), Call::Register),
            (secs(0.0), Call::Lease),
            (secs(0.0), beat(2, 0.0, 0)),
            (secs(0.0), completed(2, &[], "")),
            (secs(0.2), completed(2, &[], "")),
            (secs(0.2), Call::Lease),
        ]
    );
}

/// A coordinator that answers but cannot register yet (its store restarting) is asked again
/// with backoff; a standalone worker does not give up on its first try.
#[tokio::test(start_paused = true)]
async fn the_first_registration_is_retried_while_the_coordinator_is_unavailable() {
    let h = Harness::new(Script {
        registers: [
            Err(Status::unavailable("store not ready")),
            Err(Status::unavailable("store not ready")),
            Ok(()),
        ]
        .into(),
        ..Script::default()
    });
    let stats = h
        .run(
            config(secs(10.0), None),
            Jobs(|_ctx: JobContext| async { Ok(JobOutcome::default()) }),
        )
        .await
        .unwrap();
    assert_eq!(stats, AgentStats::default());
    assert_eq!(
        h.coordinator.calls(),
        vec![
            (secs(0.0), Call::Register),
            (secs(0.1), Call::Register),
            (secs(0.3), Call::Register),
            (secs(0.3), Call::Lease),
        ]
    );
    assert_eq!(h.coordinator.worker_id(), "w1");
}
