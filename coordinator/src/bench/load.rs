//! The coordinator load test (`pushgen-coordinator load`): a coordinator started as its own
//! process (`pushgen-coordinator serve`, so its peak RSS is read from `/proc/PID/status`),
//! `workers` simulated workers, each on its own gRPC connection, that register, lease one
//! `noop` job, heartbeat it at an interval while "running" it for a while, complete it and
//! lease again until the duration is up, and `watchers` clients streaming `WatchCampaign` on
//! the bench campaign. Everything is on loopback. Errors are counted by RPC and status code,
//! never retried away; the coordinator must exit cleanly on SIGTERM at the end.

use super::{BenchBackend, BenchError, bench_campaign, percentile_ms};
use crate::server::new_campaign_id;
use crate::store;
use pushgen_proto::v1;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};
use tokio::sync::Mutex;

/// What to run.
#[derive(Debug, Clone)]
pub struct LoadConfig {
    /// The `pushgen-coordinator` binary to start with `serve`.
    pub coordinator: PathBuf,
    /// The store.
    pub backend: BenchBackend,
    /// Simulated workers, one connection each.
    pub workers: usize,
    /// Clients streaming `WatchCampaign`, one connection each.
    pub watchers: usize,
    /// How long workers keep leasing.
    pub duration: Duration,
    /// How long a worker "runs" each job.
    pub job_time: Duration,
    /// How often a worker heartbeats its lease while running.
    pub heartbeat: Duration,
    /// Jobs in the bench campaign (more than the run can finish, so workers never idle).
    pub jobs: usize,
}

/// Latency figures of one RPC, ms.
#[derive(Debug, Clone, Serialize)]
pub struct Latency {
    /// Calls that returned OK.
    pub calls: usize,
    /// Median.
    pub p50_ms: f64,
    /// 99th percentile.
    pub p99_ms: f64,
    /// Slowest.
    pub max_ms: f64,
}

impl Latency {
    fn of(mut us: Vec<u32>) -> Self {
        Self {
            calls: us.len(),
            p50_ms: percentile_ms(&mut us, 0.5),
            p99_ms: percentile_ms(&mut us, 0.99),
            max_ms: percentile_ms(&mut us, 1.0),
        }
    }
}

/// What was measured.
#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    /// `sqlite` or `postgres`.
    pub backend: String,
    /// Simulated workers.
    pub workers: usize,
    /// Watchers.
    pub watchers: usize,
    /// Leasing time, s.
    pub duration_s: f64,
    /// Time each job "ran", s.
    pub job_time_s: f64,
    /// Heartbeat interval, s.
    pub heartbeat_s: f64,
    /// Wall time from the first lease to the last completion, s.
    pub seconds: f64,
    /// Jobs completed.
    pub jobs_done: u64,
    /// Jobs completed per second.
    pub jobs_per_s: f64,
    /// `LeaseJobs` calls that granted a job.
    pub lease: Latency,
    /// `Heartbeat` calls.
    pub heartbeat: Latency,
    /// `CompleteJob` calls.
    pub complete: Latency,
    /// `CampaignEvent`s the watchers received, all together.
    pub watch_events: u64,
    /// Failed calls by `RPC: code` (target: none).
    pub errors: BTreeMap<String, u64>,
    /// All failed calls.
    pub error_total: u64,
    /// Leases a heartbeat reported lost (expired under load; target: none).
    pub leases_lost: u64,
    /// The coordinator's peak resident set (`VmHWM`), MB.
    pub coordinator_peak_rss_mb: f64,
    /// This load generator's peak resident set, MB.
    pub client_peak_rss_mb: f64,
    /// Seconds from SIGTERM to the coordinator's exit.
    pub shutdown_s: f64,
    /// The file-descriptor soft limit the run had (raised to the hard limit if too low).
    pub nofile_limit: u64,
}

/// Counts failed calls by RPC and status code.
#[derive(Default)]
struct Errors(std::sync::Mutex<BTreeMap<String, u64>>);

impl Errors {
    fn record(&self, rpc: &str, status: &tonic::Status) {
        let key = format!("{rpc}: {:?}", status.code());
        tracing::debug!(rpc, error = %status, "load: call failed");
        *self
            .0
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .entry(key)
            .or_default() += 1;
    }

    fn record_other(&self, what: &str) {
        *self
            .0
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .entry(what.to_string())
            .or_default() += 1;
    }

    fn take(&self) -> BTreeMap<String, u64> {
        std::mem::take(&mut self.0.lock().unwrap_or_else(|e| e.into_inner()))
    }
}

/// Latencies of one worker, µs.
#[derive(Default)]
struct WorkerLatencies {
    lease: Vec<u32>,
    heartbeat: Vec<u32>,
    complete: Vec<u32>,
}

/// A `serve` child that is killed if the load test ends early.
struct Coordinator {
    child: tokio::process::Child,
    pid: i32,
}

impl Coordinator {
    /// `VmHWM` of the running process, MB.
    fn peak_rss_mb(&self) -> Result<f64, BenchError> {
        peak_rss_mb(&format!("/proc/{}/status", self.pid))
    }

    /// Sends SIGTERM and waits for a clean exit.
    async fn stop(mut self) -> Result<f64, BenchError> {
        let t = Instant::now();
        nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(self.pid),
            nix::sys::signal::Signal::SIGTERM,
        )
        .map_err(|e| BenchError::Check(format!("signalling the coordinator: {e}")))?;
        let status = tokio::time::timeout(Duration::from_secs(20), self.child.wait())
            .await
            .map_err(|_| BenchError::Check("the coordinator did not exit in 20 s".into()))??;
        if !status.success() {
            return Err(BenchError::Check(format!(
                "the coordinator exited with {status}"
            )));
        }
        Ok(t.elapsed().as_secs_f64())
    }
}

/// `VmHWM` in a `/proc/*/status` file, MB.
fn peak_rss_mb(status_file: &str) -> Result<f64, BenchError> {
    let text = std::fs::read_to_string(status_file)?;
    let kb: f64 = text
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .ok_or_else(|| BenchError::Check(format!("no VmHWM in {status_file}")))?;
    Ok(kb / 1024.0)
}

/// Makes sure `needed` file descriptors fit under the soft limit, raising it to the hard
/// limit if not (the coordinator child inherits it). Returns the soft limit in force.
fn ensure_nofile(needed: u64) -> Result<u64, BenchError> {
    use nix::sys::resource::{Resource, getrlimit, setrlimit};
    let (soft, hard) = getrlimit(Resource::RLIMIT_NOFILE)
        .map_err(|e| BenchError::Check(format!("getrlimit: {e}")))?;
    if soft >= needed {
        return Ok(soft);
    }
    if hard < needed {
        return Err(BenchError::Check(format!(
            "{needed} file descriptors needed, the hard limit is {hard} (ulimit -Hn)"
        )));
    }
    setrlimit(Resource::RLIMIT_NOFILE, hard, hard)
        .map_err(|e| BenchError::Check(format!("setrlimit: {e}")))?;
    tracing::info!(
        from = soft,
        to = hard,
        "raised the file-descriptor soft limit"
    );
    Ok(hard)
}

/// Starts `serve` on the store and waits for its ready file.
async fn start_coordinator(
    cfg: &LoadConfig,
    db: &str,
    dir: &std::path::Path,
    token: &str,
) -> Result<(Coordinator, String), BenchError> {
    let token_file = dir.join("token");
    std::fs::write(&token_file, token)?;
    let ready = dir.join("ready.json");
    let child = tokio::process::Command::new(&cfg.coordinator)
        .arg("serve")
        .args(["--db", db])
        .arg("--artifacts")
        .arg(dir.join("artifacts"))
        .args(["--listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0"])
        .arg("--token-file")
        .arg(&token_file)
        .arg("--ready-file")
        .arg(&ready)
        // Heartbeats far more often than the TTL: a lease lost under load is an error.
        .args(["--lease-ttl-s", "30", "--heartbeat-s"])
        .arg(cfg.heartbeat.as_secs_f64().min(29.0).to_string())
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::null())
        .kill_on_drop(true)
        .spawn()
        .map_err(|e| {
            BenchError::Check(format!("starting {} serve: {e}", cfg.coordinator.display()))
        })?;
    let pid = child
        .id()
        .ok_or_else(|| BenchError::Check("the coordinator exited at once".into()))?
        as i32;
    let mut coordinator = Coordinator { child, pid };
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if let Ok(text) = std::fs::read_to_string(&ready) {
            let v: serde_json::Value = serde_json::from_str(&text)
                .map_err(|e| BenchError::Check(format!("the ready file: {e}")))?;
            let grpc = v["grpc"]
                .as_str()
                .ok_or_else(|| BenchError::Check("no grpc address in the ready file".into()))?;
            return Ok((coordinator, format!("http://{grpc}")));
        }
        if let Some(status) = coordinator.child.try_wait()? {
            return Err(BenchError::Check(format!(
                "the coordinator exited before listening: {status}"
            )));
        }
        if Instant::now() > deadline {
            return Err(BenchError::Check(
                "the coordinator was not listening after 30 s".into(),
            ));
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Runs the load test (needs a multi-threaded tokio runtime).
pub async fn run(cfg: LoadConfig) -> Result<LoadReport, BenchError> {
    // Each worker and watcher has a socket here and one in the coordinator, plus slack for
    // the store and the runtime.
    let nofile_limit = ensure_nofile(2 * (cfg.workers + cfg.watchers) as u64 + 256)?;
    let tmp = tempfile::tempdir()?;
    let db = match &cfg.backend {
        BenchBackend::Sqlite => format!(
            "sqlite://{}",
            tmp.path()
                .join(format!("load-{}.db", new_campaign_id()))
                .display()
        ),
        BenchBackend::Postgres(url) => url.clone(),
    };
    let campaign = bench_campaign(cfg.jobs);
    let campaign_id = campaign.id.clone();
    let backend = {
        let store = store::open(&db).await?;
        store.create_campaign(campaign, crate::now_ms()).await?;
        store.backend().to_string()
    };
    let token = uuid::Uuid::new_v4().simple().to_string();
    let (coordinator, endpoint) = start_coordinator(&cfg, &db, tmp.path(), &token).await?;

    let errors = Arc::new(Errors::default());
    let watch_events = Arc::new(AtomicU64::new(0));
    let mut watchers = tokio::task::JoinSet::new();
    for _ in 0..cfg.watchers {
        let mut c = pushgen_proto::connect_campaigns(&endpoint, &token, None).await?;
        let (id, errors, events) = (campaign_id.clone(), errors.clone(), watch_events.clone());
        watchers.spawn(async move {
            let mut stream = match c
                .watch_campaign(v1::WatchCampaignRequest { campaign_id: id })
                .await
            {
                Ok(s) => s.into_inner(),
                Err(e) => return errors.record("WatchCampaign", &e),
            };
            loop {
                match stream.message().await {
                    Ok(Some(_)) => {
                        events.fetch_add(1, Ordering::Relaxed);
                    }
                    Ok(None) => return errors.record_other("WatchCampaign: ended early"),
                    Err(e) => return errors.record("WatchCampaign", &e),
                }
            }
        });
    }

    let mut clients = Vec::with_capacity(cfg.workers);
    for i in 0..cfg.workers {
        let mut c = pushgen_proto::connect_workers(&endpoint, &token, None).await?;
        let id = c
            .register_worker(v1::RegisterWorkerRequest {
                name: format!("load-{i}"),
                kinds: vec![v1::JobKind::Noop as i32],
                eval_policies: vec![],
                spec_features: vec![],
            })
            .await?
            .into_inner()
            .worker_id;
        clients.push((c, id));
    }

    let start = Instant::now();
    let stop_leasing = start + cfg.duration;
    let jobs_done = Arc::new(AtomicU64::new(0));
    let leases_lost = Arc::new(AtomicU64::new(0));
    let latencies = Arc::new(Mutex::new(WorkerLatencies::default()));
    let workers = cfg.workers;
    let mut tasks = tokio::task::JoinSet::new();
    for (i, (mut c, worker_id)) in clients.into_iter().enumerate() {
        let (errors, jobs_done, leases_lost, latencies) = (
            errors.clone(),
            jobs_done.clone(),
            leases_lost.clone(),
            latencies.clone(),
        );
        let (job_time, heartbeat) = (cfg.job_time, cfg.heartbeat);
        tasks.spawn(async move {
            // Spread the workers over one job time, as a fleet that did not start at once.
            let offset = job_time.mul_f64(i as f64 / workers as f64);
            tokio::time::sleep(offset).await;
            let mut mine = WorkerLatencies::default();
            while Instant::now() < stop_leasing {
                let t = Instant::now();
                let leased = c
                    .lease_jobs(v1::LeaseJobsRequest {
                        worker_id: worker_id.clone(),
                        kinds: vec![],
                        eval_policies: vec![],
                        max_jobs: 1,
                        wait_ms: 0,
                    })
                    .await;
                let job = match leased {
                    Ok(r) => {
                        mine.lease.push(t.elapsed().as_micros() as u32);
                        match r.into_inner().jobs.pop() {
                            Some(j) => j,
                            None => {
                                errors.record_other("LeaseJobs: no job (campaign too small)");
                                tokio::time::sleep(job_time).await;
                                continue;
                            }
                        }
                    }
                    Err(e) => {
                        errors.record("LeaseJobs", &e);
                        tokio::time::sleep(heartbeat).await;
                        continue;
                    }
                };
                let ends = Instant::now() + job_time;
                let mut lost = false;
                loop {
                    let now = Instant::now();
                    if now >= ends {
                        break;
                    }
                    tokio::time::sleep(heartbeat.min(ends - now)).await;
                    if Instant::now() >= ends {
                        break;
                    }
                    let t = Instant::now();
                    let progress =
                        1.0 - (ends - Instant::now()).as_secs_f64() / job_time.as_secs_f64();
                    match c
                        .heartbeat(v1::HeartbeatRequest {
                            worker_id: worker_id.clone(),
                            leases: vec![v1::LeaseProgress {
                                job_id: job.job_id,
                                lease_token: job.lease_token.clone(),
                                progress,
                                samples: 0,
                                training: None,
                            }],
                        })
                        .await
                    {
                        Ok(r) => {
                            mine.heartbeat.push(t.elapsed().as_micros() as u32);
                            if !r.into_inner().lost.is_empty() {
                                leases_lost.fetch_add(1, Ordering::Relaxed);
                                lost = true;
                                break;
                            }
                        }
                        Err(e) => errors.record("Heartbeat", &e),
                    }
                }
                if lost {
                    continue;
                }
                let t = Instant::now();
                match c
                    .complete_job(v1::CompleteJobRequest {
                        job_id: job.job_id,
                        lease_token: job.lease_token,
                        outputs: vec![],
                        summary_json: String::new(),
                        cpu_ms: 0,
                    })
                    .await
                {
                    Ok(_) => {
                        mine.complete.push(t.elapsed().as_micros() as u32);
                        jobs_done.fetch_add(1, Ordering::Relaxed);
                    }
                    Err(e) => errors.record("CompleteJob", &e),
                }
            }
            let mut all = latencies.lock().await;
            all.lease.extend(mine.lease);
            all.heartbeat.extend(mine.heartbeat);
            all.complete.extend(mine.complete);
        });
    }
    while let Some(ended) = tasks.join_next().await {
        ended.map_err(|e| BenchError::Check(format!("a worker task panicked: {e}")))?;
    }
    let seconds = start.elapsed().as_secs_f64();
    let coordinator_peak_rss_mb = coordinator.peak_rss_mb()?;
    // The watchers hang up before the coordinator stops: an open stream would hold its
    // graceful shutdown.
    watchers.abort_all();
    while watchers.join_next().await.is_some() {}
    // Cancel the unfinished rest, so a PostgreSQL database used again has no ready jobs left.
    pushgen_proto::connect_campaigns(&endpoint, &token, None)
        .await?
        .cancel_campaign(v1::CancelCampaignRequest {
            campaign_id: campaign_id.clone(),
        })
        .await?;
    let shutdown_s = coordinator.stop().await?;
    let client_peak_rss_mb = peak_rss_mb("/proc/self/status")?;

    let errors = errors.take();
    let lat = std::mem::take(&mut *latencies.lock().await);
    let jobs_done = jobs_done.load(Ordering::Relaxed);
    Ok(LoadReport {
        backend,
        workers: cfg.workers,
        watchers: cfg.watchers,
        duration_s: cfg.duration.as_secs_f64(),
        job_time_s: cfg.job_time.as_secs_f64(),
        heartbeat_s: cfg.heartbeat.as_secs_f64(),
        seconds,
        jobs_done,
        jobs_per_s: jobs_done as f64 / seconds,
        lease: Latency::of(lat.lease),
        heartbeat: Latency::of(lat.heartbeat),
        complete: Latency::of(lat.complete),
        watch_events: watch_events.load(Ordering::Relaxed),
        error_total: errors.values().sum(),
        errors,
        leases_lost: leases_lost.load(Ordering::Relaxed),
        coordinator_peak_rss_mb,
        client_peak_rss_mb,
        shutdown_s,
        nofile_limit,
    })
}
