//! The coordinator benchmark: a real coordinator on loopback gRPC, `workers` concurrent
//! simulated workers (each with its own connection) doing lease -> complete of empty jobs
//! until `jobs` are done. The jobs are `noop` jobs of one bench campaign inserted directly
//! through the store; at the end the campaign must have succeeded with every job done.
//!
//! [`load`] is the load test beside it: a coordinator process, many heartbeating workers and
//! watchers for a fixed time (`pushgen-coordinator load`).

pub mod load;

use crate::server::{Config, new_campaign_id};
use crate::store::{self, NewCampaign, NewJob, SharedStore};
use prost::Message;
use pushgen_proto::{CampaignSpec, JobParams, v1};
use serde::Serialize;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Which store the benchmark runs on.
#[derive(Debug, Clone)]
pub enum BenchBackend {
    /// A fresh SQLite file in a temporary directory (or `dir`).
    Sqlite,
    /// A PostgreSQL database at this URL.
    Postgres(String),
}

/// What to run.
#[derive(Debug, Clone)]
pub struct BenchConfig {
    /// The store.
    pub backend: BenchBackend,
    /// Concurrent simulated workers.
    pub workers: usize,
    /// Jobs to run.
    pub jobs: usize,
    /// Jobs per `LeaseJobs` call.
    pub lease_max: u32,
    /// Where the SQLite file goes (default: a temporary directory).
    pub dir: Option<PathBuf>,
}

impl Default for BenchConfig {
    fn default() -> Self {
        Self {
            backend: BenchBackend::Sqlite,
            workers: 64,
            jobs: 20_000,
            lease_max: 1,
            dir: None,
        }
    }
}

/// What was measured.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    /// `sqlite` or `postgres`.
    pub backend: String,
    /// Concurrent workers.
    pub workers: usize,
    /// Jobs run.
    pub jobs: usize,
    /// Jobs per lease call.
    pub lease_max: u32,
    /// Wall time from the first lease to the last completion, s.
    pub seconds: f64,
    /// Jobs leased and completed per second.
    pub jobs_per_s: f64,
    /// gRPC calls per second (leases + completions).
    pub rpcs_per_s: f64,
    /// Median `LeaseJobs` latency, ms.
    pub lease_p50_ms: f64,
    /// 99th percentile `LeaseJobs` latency, ms.
    pub lease_p99_ms: f64,
    /// Median `CompleteJob` latency, ms.
    pub complete_p50_ms: f64,
    /// 99th percentile `CompleteJob` latency, ms.
    pub complete_p99_ms: f64,
    /// The store's plan for the claim query.
    pub claim_plan: String,
}

/// Errors of the benchmark.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// The store failed.
    #[error(transparent)]
    Store(#[from] store::StoreError),
    /// The server failed to start.
    #[error("coordinator: {0}")]
    Server(String),
    /// A gRPC call failed.
    #[error("gRPC call failed: {0}")]
    Rpc(#[from] tonic::Status),
    /// A client could not connect.
    #[error(transparent)]
    Client(#[from] pushgen_proto::ClientError),
    /// I/O (temporary directory, listener).
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// The run did not do what it should have.
    #[error("benchmark check failed: {0}")]
    Check(String),
}

fn percentile_ms(v: &mut [u32], p: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_unstable();
    let i = ((v.len() as f64 - 1.0) * p).round() as usize;
    v[i] as f64 / 1000.0
}

/// The bench campaign: `n` ready `noop` jobs.
pub fn bench_campaign(n: usize) -> NewCampaign {
    NewCampaign {
        id: new_campaign_id(),
        name: "bench".into(),
        spec: CampaignSpec::smoke()
            .with_no_train()
            .to_proto()
            .encode_to_vec(),
        jobs: (0..n as u64)
            .map(|index| {
                let p = JobParams::Noop { index };
                NewJob {
                    key: p.key_stem(),
                    kind: "noop".into(),
                    stage: "noop".into(),
                    params: p.to_proto().encode_to_vec(),
                    deps: vec![],
                }
            })
            .collect(),
        spec_features: 0,
    }
}

/// Runs the benchmark (needs a multi-threaded tokio runtime).
pub async fn run(cfg: BenchConfig) -> Result<BenchReport, BenchError> {
    let tmp = tempfile::tempdir()?;
    let store: SharedStore = match &cfg.backend {
        BenchBackend::Sqlite => {
            let dir = cfg.dir.clone().unwrap_or_else(|| tmp.path().to_path_buf());
            let file = dir.join(format!("bench-{}.db", new_campaign_id()));
            store::open(&format!("sqlite://{}", file.display())).await?
        }
        BenchBackend::Postgres(url) => store::open(url).await?,
    };
    let campaign = bench_campaign(cfg.jobs);
    let campaign_id = campaign.id.clone();
    store.create_campaign(campaign, crate::now_ms()).await?;
    let claim_plan = store.explain(store::HotStatement::Claim).await?;

    let token = uuid::Uuid::new_v4().simple().to_string();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let config = Config::new(store.clone(), token.clone(), "bench://none");
    let server = tokio::spawn(crate::run(listener, None, config, async move {
        let _ = stop_rx.await;
    }));
    let endpoint = format!("http://{addr}");

    let mut clients = Vec::with_capacity(cfg.workers);
    for i in 0..cfg.workers {
        let mut c = pushgen_proto::connect_workers(&endpoint, &token, None).await?;
        let id = c
            .register_worker(v1::RegisterWorkerRequest {
                name: format!("bench-{i}"),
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
    let lease_max = cfg.lease_max.max(1);
    let tasks: Vec<_> = clients
        .into_iter()
        .map(|(mut c, worker_id)| {
            tokio::spawn(async move {
                let mut lease_us = Vec::new();
                let mut complete_us = Vec::new();
                let mut done = 0usize;
                loop {
                    let t = Instant::now();
                    let jobs = c
                        .lease_jobs(v1::LeaseJobsRequest {
                            worker_id: worker_id.clone(),
                            kinds: vec![],
                            eval_policies: vec![],
                            max_jobs: lease_max,
                            wait_ms: 0,
                        })
                        .await?
                        .into_inner()
                        .jobs;
                    lease_us.push(t.elapsed().as_micros() as u32);
                    if jobs.is_empty() {
                        break;
                    }
                    for j in jobs {
                        let t = Instant::now();
                        c.complete_job(v1::CompleteJobRequest {
                            job_id: j.job_id,
                            lease_token: j.lease_token,
                            outputs: vec![],
                            summary_json: String::new(),
                            cpu_ms: 0,
                        })
                        .await?;
                        complete_us.push(t.elapsed().as_micros() as u32);
                        done += 1;
                    }
                }
                Ok::<_, tonic::Status>((done, lease_us, complete_us))
            })
        })
        .collect();
    let mut done = 0;
    let mut lease_us = Vec::new();
    let mut complete_us = Vec::new();
    for t in tasks {
        let (d, l, c) = t
            .await
            .map_err(|e| BenchError::Check(format!("a worker task panicked: {e}")))??;
        done += d;
        lease_us.extend(l);
        complete_us.extend(c);
    }
    let seconds = start.elapsed().as_secs_f64();
    let _ = stop_tx.send(());
    match tokio::time::timeout(Duration::from_secs(10), server).await {
        Ok(Ok(Ok(()))) => {}
        Ok(Ok(Err(e))) => return Err(BenchError::Server(e.to_string())),
        Ok(Err(e)) => return Err(BenchError::Server(e.to_string())),
        Err(_) => return Err(BenchError::Server("did not shut down in 10 s".into())),
    }
    let c = store
        .get_campaign(&campaign_id)
        .await?
        .ok_or_else(|| BenchError::Check("the bench campaign vanished".into()))?;
    if done != cfg.jobs || c.jobs_left != 0 || c.state != v1::CampaignState::Succeeded {
        return Err(BenchError::Check(format!(
            "{done} of {} jobs completed; campaign {} with {} jobs left",
            cfg.jobs,
            c.state.name(),
            c.jobs_left
        )));
    }
    let rpcs = lease_us.len() + complete_us.len();
    Ok(BenchReport {
        backend: store.backend().to_string(),
        workers: cfg.workers,
        jobs: cfg.jobs,
        lease_max,
        seconds,
        jobs_per_s: cfg.jobs as f64 / seconds,
        rpcs_per_s: rpcs as f64 / seconds,
        lease_p50_ms: percentile_ms(&mut lease_us, 0.5),
        lease_p99_ms: percentile_ms(&mut lease_us, 0.99),
        complete_p50_ms: percentile_ms(&mut complete_us, 0.5),
        complete_p99_ms: percentile_ms(&mut complete_us, 0.99),
        claim_plan,
    })
}
