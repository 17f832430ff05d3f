//! The service's client commands: `submit`, `watch`, `status`, `report`, `cancel`. The
//! endpoint and token come from flags, from `PUSHGEN_ENDPOINT` / `PUSHGEN_TOKEN`, or from the
//! files `pushgen up` writes under `--data`.
//!
//! A coordinator that cannot be reached is named with what to do about it; `watch` rides out
//! a coordinator restart by reconnecting for up to [`WATCH_RECONNECT_FOR`].

use anyhow::Context;
use clap::Args;
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use pushgen_proto::v1::campaigns_client::CampaignsClient;
use pushgen_proto::{AuthChannel, CampaignSpec, connect_campaigns, v1};
use serde_json::json;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The file `pushgen up` writes under `--data` with the addresses it serves on.
pub const ENDPOINT_FILE: &str = "endpoint.json";
/// The file holding the bearer token under `--data`.
pub const TOKEN_FILE: &str = "token";

/// Where the coordinator is and how to authenticate.
#[derive(Args, Debug, Clone)]
pub struct ConnectArgs {
    /// The data directory of `pushgen up` (its endpoint and token are read from there).
    #[arg(long, env = "PUSHGEN_DATA", default_value = "./pushgen-data")]
    pub data: PathBuf,
    /// The coordinator's gRPC endpoint (default: from --data).
    #[arg(long, env = "PUSHGEN_ENDPOINT")]
    pub endpoint: Option<String>,
    /// The bearer token (default: from --data).
    #[arg(long, env = "PUSHGEN_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// PEM of a CA to trust for an https:// endpoint (a coordinator serving TLS).
    #[arg(long, env = "PUSHGEN_TLS_CA")]
    pub tls_ca: Option<PathBuf>,
}

impl ConnectArgs {
    /// The endpoint and token to use.
    pub fn resolve(&self) -> anyhow::Result<(String, String)> {
        let endpoint = match &self.endpoint {
            Some(e) => e.clone(),
            None => read_endpoint(&self.data)?.grpc,
        };
        let token = match &self.token {
            Some(t) => t.clone(),
            None => read_token(&self.data)?,
        };
        Ok((endpoint, token))
    }

    /// A connected `Campaigns` client.
    pub async fn connect(&self) -> anyhow::Result<CampaignsClient<AuthChannel>> {
        let (endpoint, token) = self.resolve()?;
        let tls = match &self.tls_ca {
            Some(p) => Some(pushgen_proto::ClientTls {
                ca_pem: Some(std::fs::read(p).with_context(|| format!("reading {}", p.display()))?),
                domain: None,
            }),
            None => None,
        };
        connect_campaigns(&endpoint, &token, tls)
            .await
            .map_err(|e| match e {
                pushgen_proto::ClientError::Connect { .. } => {
                    anyhow::Error::new(e).context(self.unreachable(&endpoint))
                }
                e => anyhow::Error::new(e)
                    .context(format!("connecting to the coordinator at {endpoint}")),
            })
    }

    /// What to say when the coordinator at `endpoint` does not answer.
    fn unreachable(&self, endpoint: &str) -> String {
        let hint = if self.endpoint.is_some() {
            "check that `pushgen-coordinator serve` (or `pushgen up`) is running there and that --endpoint is right".to_string()
        } else {
            format!(
                "{} names it but nothing answers: start the service with `pushgen up --data {}`, or pass --endpoint",
                self.data.join(ENDPOINT_FILE).display(),
                self.data.display()
            )
        };
        format!("the coordinator at {endpoint} is unreachable: {hint}")
    }
}

/// What `pushgen up` writes to `endpoint.json`.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct EndpointFile {
    /// gRPC endpoint URL.
    pub grpc: String,
    /// Metrics address (`http://.../metrics`).
    pub metrics: String,
    /// Process id of `pushgen up`.
    pub pid: u32,
}

/// Reads `endpoint.json` under `data`.
pub fn read_endpoint(data: &Path) -> anyhow::Result<EndpointFile> {
    let path = data.join(ENDPOINT_FILE);
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "no running service found: {} is missing; start one with `pushgen up --data {}` or pass --endpoint",
            path.display(),
            data.display()
        )
    })?;
    serde_json::from_str(&text).with_context(|| format!("reading {}", path.display()))
}

/// Reads the token under `data`.
pub fn read_token(data: &Path) -> anyhow::Result<String> {
    let path = data.join(TOKEN_FILE);
    Ok(std::fs::read_to_string(&path)
        .with_context(|| {
            format!(
                "no token at {}: pass --token or start the service with `pushgen up --data {}`",
                path.display(),
                data.display()
            )
        })?
        .trim()
        .to_string())
}

/// gRPC errors as one readable line.
pub fn status_error(what: &str, s: tonic::Status) -> anyhow::Error {
    RpcError {
        what: what.to_string(),
        status: s,
    }
    .into()
}

/// A refused or failed RPC: what was being done and the status, kept so that a caller can
/// branch on the code.
#[derive(Debug)]
pub struct RpcError {
    /// What was being done (`watching ID`).
    pub what: String,
    /// The status the call ended with.
    pub status: tonic::Status,
}

impl std::fmt::Display for RpcError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = &self.status;
        write!(f, "{}: {} ({:?})", self.what, s.message(), s.code())
    }
}

impl std::error::Error for RpcError {}

/// How long `pushgen watch` keeps reconnecting to a coordinator that went away (a restart
/// takes seconds; this also covers one that stays down longer than a lease TTL).
pub const WATCH_RECONNECT_FOR: Duration = Duration::from_secs(120);

/// Whether an error means the coordinator went away (connection refused or reset), rather
/// than that it answered with a refusal.
fn coordinator_gone(e: &anyhow::Error) -> bool {
    e.downcast_ref::<RpcError>().is_some_and(|r| {
        matches!(
            r.status.code(),
            tonic::Code::Unavailable | tonic::Code::Unknown | tonic::Code::Cancelled
        )
    })
}

/// `submit` flags.
#[derive(Args, Debug)]
pub struct SubmitArgs {
    #[command(flatten)]
    pub connect: ConnectArgs,
    #[command(flatten)]
    pub spec: SpecArgs,
}

/// Which campaign: a preset or a spec file (`submit`, `run`).
#[derive(Args, Debug)]
pub struct SpecArgs {
    /// A preset: smoke, quick or paper.
    #[arg(
        long,
        env = "PUSHGEN_PRESET",
        conflicts_with = "spec",
        required_unless_present = "spec"
    )]
    pub preset: Option<String>,
    /// A campaign spec file (TOML).
    #[arg(long, env = "PUSHGEN_SPEC")]
    pub spec: Option<PathBuf>,
    /// Leave training out (a data-only campaign).
    #[arg(long, env = "PUSHGEN_NO_TRAIN")]
    pub no_train: bool,
}

impl SpecArgs {
    /// The spec these flags name.
    pub fn load(&self) -> anyhow::Result<CampaignSpec> {
        load_spec(self.preset.as_deref(), self.spec.as_deref(), self.no_train)
    }
}

/// The spec a `submit` or `run` names.
fn load_spec(
    preset: Option<&str>,
    spec: Option<&Path>,
    no_train: bool,
) -> anyhow::Result<CampaignSpec> {
    let s = match (preset, spec) {
        (Some(p), _) => CampaignSpec::preset(p)?,
        (None, Some(f)) => {
            let text = std::fs::read_to_string(f)
                .with_context(|| format!("reading the spec {}", f.display()))?;
            CampaignSpec::from_toml(&text).with_context(|| format!("in {}", f.display()))?
        }
        (None, None) => anyhow::bail!("name a --preset or a --spec file"),
    };
    Ok(if no_train { s.with_no_train() } else { s })
}

/// Submits a spec and returns the campaign id.
pub async fn submit_spec(
    client: &mut CampaignsClient<AuthChannel>,
    spec: &CampaignSpec,
) -> anyhow::Result<String> {
    let r = client
        .submit_campaign(v1::SubmitCampaignRequest {
            spec: Some(spec.to_proto()),
        })
        .await
        .map_err(|s| status_error("submitting the campaign", s))?;
    Ok(r.into_inner().campaign_id)
}

/// `pushgen submit`.
pub async fn submit(a: SubmitArgs) -> anyhow::Result<()> {
    let spec = a.spec.load()?;
    let mut client = a.connect.connect().await?;
    println!("{}", submit_spec(&mut client, &spec).await?);
    Ok(())
}

/// Flags of the commands that take a campaign id.
#[derive(Args, Debug)]
pub struct CampaignArgs {
    #[command(flatten)]
    pub connect: ConnectArgs,
    /// The campaign id (from `submit`).
    pub id: String,
    /// Print one JSON object.
    #[arg(long, env = "PUSHGEN_JSON")]
    pub json: bool,
}

/// `status` flags: a campaign id is optional (without one, every campaign).
#[derive(Args, Debug)]
pub struct StatusArgs {
    #[command(flatten)]
    pub connect: ConnectArgs,
    /// The campaign id; every campaign without one.
    pub id: Option<String>,
    /// Print JSON.
    #[arg(long, env = "PUSHGEN_JSON")]
    pub json: bool,
}

/// A campaign state's name as `status --json` writes it.
pub fn state_name(state: i32) -> &'static str {
    match v1::CampaignState::try_from(state).unwrap_or(v1::CampaignState::Unspecified) {
        v1::CampaignState::Queued => "queued",
        v1::CampaignState::Running => "running",
        v1::CampaignState::Succeeded => "succeeded",
        v1::CampaignState::Failed => "failed",
        v1::CampaignState::Cancelled => "cancelled",
        v1::CampaignState::Unspecified => "unspecified",
    }
}

fn counts_json(c: Option<&v1::JobCounts>) -> serde_json::Value {
    let c = c.copied().unwrap_or_default();
    json!({
        "blocked": c.blocked, "ready": c.ready, "leased": c.leased,
        "succeeded": c.succeeded, "failed": c.failed, "cancelled": c.cancelled, "total": c.total,
    })
}

/// The JSON `status --json` prints for one campaign.
pub fn campaign_json(c: &v1::Campaign) -> serde_json::Value {
    let all_job_ms: i64 = c.stages.iter().map(|s| s.job_ms).sum();
    let all_cpu_ms: i64 = c.stages.iter().map(|s| s.cpu_ms).sum();
    let ms = |t: i64| (t > 0).then_some(t);
    let stages: BTreeMap<String, serde_json::Value> = c
        .stages
        .iter()
        .map(|s| {
            (
                s.stage.clone(),
                json!({
                    "jobs": counts_json(s.counts.as_ref()),
                    "progress": s.progress,
                    "samples": s.samples,
                    // Where the time went: the stage's span, and its runners' busy time and
                    // share of the campaign's.
                    "started_at_ms": ms(s.started_at_ms),
                    "finished_at_ms": ms(s.finished_at_ms),
                    "seconds": (s.started_at_ms > 0 && s.finished_at_ms > 0)
                        .then(|| (s.finished_at_ms - s.started_at_ms) as f64 / 1000.0),
                    "job_seconds": s.job_ms as f64 / 1000.0,
                    "job_time_share": (all_job_ms > 0).then(|| s.job_ms as f64 / all_job_ms as f64),
                    // CPU time its runners' processes used on its jobs, that time's share of
                    // the campaign's, and how many cores its jobs kept busy on average.
                    "cpu_seconds": s.cpu_ms as f64 / 1000.0,
                    "cpu_share": (all_cpu_ms > 0).then(|| s.cpu_ms as f64 / all_cpu_ms as f64),
                    "cores_busy": (s.job_ms > 0).then(|| s.cpu_ms as f64 / s.job_ms as f64),
                    "training": s.training.map(|t| json!({
                        "step": t.step,
                        "total_steps": t.total_steps,
                        "images_per_s": t.images_per_s,
                        "loss_step": t.loss_step,
                        "train_loss": t.train_loss,
                        "validation_loss": t.validation_loss,
                    })),
                }),
            )
        })
        .collect();
    json!({
        "id": c.id,
        "name": c.name,
        "state": state_name(c.state),
        "error": (!c.error.is_empty()).then(|| c.error.clone()),
        "jobs": counts_json(c.totals.as_ref()),
        "stages": stages,
    })
}

fn print_campaign(c: &v1::Campaign) {
    let t = c.totals.unwrap_or_default();
    println!(
        "{}  {}  {}  jobs {}/{} done, {} leased, {} failed",
        c.id,
        c.name,
        state_name(c.state),
        t.succeeded,
        t.total,
        t.leased,
        t.failed
    );
    for s in &c.stages {
        let k = s.counts.unwrap_or_default();
        println!(
            "  {:<18} {:>5}/{:<5} {}",
            s.stage,
            k.succeeded,
            k.total,
            stage_message(s)
        );
    }
    if !c.error.is_empty() {
        println!("  error: {}", c.error);
    }
}

/// `pushgen status`.
pub async fn status(a: StatusArgs) -> anyhow::Result<()> {
    let mut client = a.connect.connect().await?;
    let campaigns = match &a.id {
        Some(id) => vec![get_campaign(&mut client, id).await?],
        None => {
            client
                .list_campaigns(v1::ListCampaignsRequest { limit: 0 })
                .await
                .map_err(|s| status_error("listing campaigns", s))?
                .into_inner()
                .campaigns
        }
    };
    if a.json {
        let out: Vec<_> = campaigns.iter().map(campaign_json).collect();
        match (&a.id, out.as_slice()) {
            (Some(_), [one]) => println!("{one}"),
            _ => println!("{}", serde_json::Value::Array(out)),
        }
    } else {
        campaigns.iter().for_each(print_campaign);
    }
    Ok(())
}

/// One campaign.
pub async fn get_campaign(
    client: &mut CampaignsClient<AuthChannel>,
    id: &str,
) -> anyhow::Result<v1::Campaign> {
    Ok(client
        .get_campaign(v1::GetCampaignRequest {
            campaign_id: id.to_string(),
        })
        .await
        .map_err(|s| status_error(&format!("campaign {id}"), s))?
        .into_inner())
}

/// `pushgen report`.
pub async fn report(a: CampaignArgs) -> anyhow::Result<()> {
    let mut client = a.connect.connect().await?;
    let r = fetch_report(&mut client, &a.id).await?;
    if a.json {
        println!("{}", r.json);
    } else {
        println!("{}", r.markdown);
    }
    Ok(())
}

/// The report of a campaign (an error naming the state where there is none yet).
pub async fn fetch_report(
    client: &mut CampaignsClient<AuthChannel>,
    id: &str,
) -> anyhow::Result<v1::GetReportResponse> {
    let r = client
        .get_report(v1::GetReportRequest {
            campaign_id: id.to_string(),
        })
        .await
        .map_err(|s| status_error(&format!("report of {id}"), s))?
        .into_inner();
    anyhow::ensure!(
        !r.json.is_empty(),
        "campaign {id} has no report yet (it is {}); `pushgen watch {id}` follows it",
        state_name(r.state)
    );
    Ok(r)
}

/// `pushgen cancel`.
pub async fn cancel(a: CampaignArgs) -> anyhow::Result<()> {
    let mut client = a.connect.connect().await?;
    let r = client
        .cancel_campaign(v1::CancelCampaignRequest {
            campaign_id: a.id.clone(),
        })
        .await
        .map_err(|s| status_error(&format!("cancelling {}", a.id), s))?
        .into_inner();
    if a.json {
        println!(
            "{}",
            json!({"id": a.id, "state": state_name(r.state), "jobs_cancelled": r.jobs_cancelled})
        );
    } else {
        println!(
            "{}: {} ({} jobs cancelled)",
            a.id,
            state_name(r.state),
            r.jobs_cancelled
        );
    }
    Ok(())
}

/// `pushgen watch`. When the coordinator goes away mid-watch (it restarted), the watch says so
/// on stderr and reconnects with backoff for up to [`WATCH_RECONNECT_FOR`] (tonic's channel
/// reconnects by itself; the watch is simply asked for again), then gives up naming the
/// endpoint.
pub async fn watch(a: CampaignArgs) -> anyhow::Result<()> {
    let mut client = a.connect.connect().await?;
    let mut lost_since: Option<Instant> = None;
    let mut backoff = Duration::from_millis(200);
    let (state, c) = loop {
        let mut events = 0;
        let watched = match watch_campaign_counting(&mut client, &a.id, !a.json, &mut events).await
        {
            Ok(state) => get_campaign(&mut client, &a.id).await.map(|c| (state, c)),
            Err(e) => Err(e),
        };
        match watched {
            Ok(done) => break done,
            Err(e) if coordinator_gone(&e) => {
                // A watch that streamed events had reconnected: this is a new outage, with
                // its own reconnection window.
                if lost_since.is_some() && events > 0 {
                    eprintln!("reconnected to the coordinator");
                    lost_since = None;
                    backoff = Duration::from_millis(200);
                }
                let endpoint = a.connect.resolve()?.0;
                let since = *lost_since.get_or_insert_with(|| {
                    eprintln!(
                        "lost the coordinator at {endpoint} ({e:#}); reconnecting for up to {} s",
                        WATCH_RECONNECT_FOR.as_secs()
                    );
                    Instant::now()
                });
                if since.elapsed() > WATCH_RECONNECT_FOR {
                    return Err(e.context(format!(
                        "{}; `pushgen watch {}` again once it is back",
                        a.connect.unreachable(&endpoint),
                        a.id
                    )));
                }
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_secs(2));
            }
            Err(e) => return Err(e),
        }
    };
    if lost_since.is_some() {
        eprintln!("reconnected to the coordinator");
    }
    if a.json {
        println!("{}", campaign_json(&c));
    } else {
        print_campaign(&c);
    }
    anyhow::ensure!(
        state == v1::CampaignState::Succeeded,
        "campaign {} ended {}: {}",
        a.id,
        state_name(state as i32),
        c.error
    );
    Ok(())
}

/// The text beside a stage's bar: progress, samples, failures, and for the train stage the
/// step, images/s and the latest losses.
fn stage_message(s: &v1::StageStatus) -> String {
    let counts = s.counts.unwrap_or_default();
    let mut msg = format!("{:.0}%", 100.0 * s.progress);
    match &s.training {
        Some(t) => {
            msg.push_str(&format!(
                "  step {}/{}  {:.0} images/s",
                t.step, t.total_steps, t.images_per_s
            ));
            if t.loss_step > 0 {
                msg.push_str(&format!("  loss {:.4}", t.train_loss));
                if let Some(v) = t.validation_loss {
                    msg.push_str(&format!("  validation {v:.4}"));
                }
                msg.push_str(&format!(" (step {})", t.loss_step));
            }
        }
        None if s.samples > 0 => msg.push_str(&format!("  {} samples", s.samples)),
        None => {}
    }
    if counts.failed > 0 {
        msg.push_str(&format!("  {} failed", counts.failed));
    }
    msg
}

/// Follows a campaign's events until it ends, with a progress bar per stage (when `bars`),
/// and returns its final state.
pub async fn watch_campaign(
    client: &mut CampaignsClient<AuthChannel>,
    id: &str,
    bars: bool,
) -> anyhow::Result<v1::CampaignState> {
    watch_campaign_counting(client, id, bars, &mut 0).await
}

/// [`watch_campaign`], counting the events received in `events` (so that a caller can tell a
/// watch that streamed from one that never got through).
async fn watch_campaign_counting(
    client: &mut CampaignsClient<AuthChannel>,
    id: &str,
    bars: bool,
    events: &mut u64,
) -> anyhow::Result<v1::CampaignState> {
    let mut stream = client
        .watch_campaign(v1::WatchCampaignRequest {
            campaign_id: id.to_string(),
        })
        .await
        .map_err(|s| status_error(&format!("watching {id}"), s))?
        .into_inner();
    let multi = MultiProgress::new();
    if !bars {
        multi.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let style = ProgressStyle::with_template("{prefix:>18} {bar:32} {pos:>5}/{len:<5} {msg}")
        .expect("valid template");
    let mut stage_bars: BTreeMap<String, ProgressBar> = BTreeMap::new();
    let mut last_state = v1::CampaignState::Unspecified;
    while let Some(event) = stream
        .message()
        .await
        .map_err(|s| status_error(&format!("watching {id}"), s))?
    {
        *events += 1;
        match event.event {
            Some(v1::campaign_event::Event::Stage(s)) => {
                let counts = s.counts.unwrap_or_default();
                let bar = stage_bars.entry(s.stage.clone()).or_insert_with(|| {
                    let b = multi.add(ProgressBar::new(u64::from(counts.total)));
                    b.set_style(style.clone());
                    b.set_prefix(s.stage.clone());
                    b
                });
                bar.set_length(u64::from(counts.total));
                bar.set_position(u64::from(counts.succeeded));
                bar.set_message(stage_message(&s));
            }
            Some(v1::campaign_event::Event::Artifact(a)) => {
                if let Some(r) = a.record.and_then(|r| r.artifact)
                    && r.kind.starts_with("checkpoint")
                {
                    let _ = multi.println(format!("checkpoint {}", r.key));
                }
            }
            Some(v1::campaign_event::Event::State(s)) => {
                last_state =
                    v1::CampaignState::try_from(s.state).unwrap_or(v1::CampaignState::Unspecified);
                if matches!(
                    last_state,
                    v1::CampaignState::Succeeded
                        | v1::CampaignState::Failed
                        | v1::CampaignState::Cancelled
                ) {
                    break;
                }
            }
            None => {}
        }
    }
    for b in stage_bars.values() {
        b.finish();
    }
    if last_state == v1::CampaignState::Unspecified {
        // The stream ended without a final state: ask.
        last_state = v1::CampaignState::try_from(get_campaign(client, id).await?.state)
            .unwrap_or(v1::CampaignState::Unspecified);
    }
    Ok(last_state)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_train_bar_shows_step_speed_and_losses() {
        let mut s = v1::StageStatus {
            stage: "train".into(),
            progress: 0.25,
            samples: 1_250,
            counts: Some(v1::JobCounts {
                leased: 1,
                total: 1,
                ..Default::default()
            }),
            training: Some(v1::TrainingProgress {
                step: 1_250,
                total_steps: 5_000,
                images_per_s: 341.6,
                loss_step: 1_000,
                train_loss: 0.21349,
                validation_loss: Some(0.25),
            }),
            ..Default::default()
        };
        assert_eq!(
            stage_message(&s),
            "25%  step 1250/5000  342 images/s  loss 0.2135  validation 0.2500 (step 1000)"
        );
        s.training = None;
        assert_eq!(stage_message(&s), "25%  1250 samples");
    }
}
