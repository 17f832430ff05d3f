//! `pushgen up` and `pushgen run`: the local launcher. It starts the coordinator, N workers
//! and M trainers as child processes on the embedded default (a SQLite file and a local
//! artifact directory under `--data`), writes the endpoint and the token there for the other
//! subcommands, and on Ctrl-C or SIGTERM stops the children (SIGTERM, then SIGKILL after a
//! grace period). `run` is `up` + `submit` + `watch` + `report` in one.

use crate::client::{
    self, ENDPOINT_FILE, EndpointFile, TOKEN_FILE, campaign_json, fetch_report, get_campaign,
    submit_spec, watch_campaign,
};
use anyhow::Context;
use clap::Args;
use pushgen_proto::v1;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;
use tokio::process::{Child, Command};

/// `up` flags.
#[derive(Args, Debug, Clone)]
pub struct UpArgs {
    /// Directory for the job store, the artifacts, the token, the endpoint file and the logs.
    #[arg(long, env = "PUSHGEN_DATA", default_value = "./pushgen-data")]
    pub data: PathBuf,
    /// Worker processes.
    #[arg(long, env = "PUSHGEN_WORKERS", default_value_t = 2)]
    pub workers: usize,
    /// Trainer processes (they need `pushgen-trainer`, the binary that links libtorch).
    #[arg(long, env = "PUSHGEN_TRAINERS", default_value_t = 1)]
    pub trainers: usize,
    /// Job store URL (default: `sqlite://DATA/jobs.db`).
    #[arg(long, env = "PUSHGEN_DB")]
    pub db: Option<String>,
    /// Artifact root (default: `DATA/artifacts`; or `s3://bucket/prefix`).
    #[arg(long, env = "PUSHGEN_ARTIFACTS")]
    pub artifacts: Option<String>,
    /// gRPC listen address.
    #[arg(long, env = "PUSHGEN_LISTEN", default_value = "127.0.0.1:0")]
    pub listen: String,
    /// Metrics listen address.
    #[arg(long, env = "PUSHGEN_METRICS_LISTEN", default_value = "127.0.0.1:0")]
    pub metrics_listen: String,
    /// Threads per worker (default: all cores; workers share them).
    #[arg(long, env = "PUSHGEN_WORKER_THREADS")]
    pub worker_threads: Option<usize>,
    /// libtorch threads per trainer (default: all cores).
    #[arg(long, env = "PUSHGEN_TRAINER_THREADS")]
    pub trainer_threads: Option<usize>,
    /// Lease time to live handed to the coordinator, seconds.
    #[arg(long, env = "PUSHGEN_LEASE_TTL_S", default_value_t = 30.0)]
    pub lease_ttl_s: f64,
    /// Heartbeat interval handed to the coordinator, seconds.
    #[arg(long, env = "PUSHGEN_HEARTBEAT_S", default_value_t = 5.0)]
    pub heartbeat_s: f64,
}

/// The running service: the children and where they serve.
pub struct Service {
    children: Vec<(String, Child)>,
    /// Where clients connect.
    pub endpoint: EndpointFile,
    data: PathBuf,
}

/// Finds a sibling binary of this executable (cargo puts them side by side), else on PATH.
pub fn binary(name: &str) -> PathBuf {
    if let Ok(exe) = std::env::current_exe()
        && let Some(dir) = exe.parent()
    {
        let p = dir.join(name);
        if p.is_file() {
            return p;
        }
    }
    PathBuf::from(name)
}

/// Reads or creates the token file (owner-only permissions).
fn ensure_token(data: &Path) -> anyhow::Result<PathBuf> {
    let path = data.join(TOKEN_FILE);
    if !path.exists() {
        let token = format!(
            "{}{}",
            uuid::Uuid::new_v4().simple(),
            uuid::Uuid::new_v4().simple()
        );
        std::fs::write(&path, format!("{token}\n"))
            .with_context(|| format!("writing {}", path.display()))?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600))?;
        }
    }
    Ok(path)
}

fn spawn_logged(name: &str, program: &Path, args: &[String], logs: &Path) -> anyhow::Result<Child> {
    let log = std::fs::File::create(logs.join(format!("{name}.log")))
        .with_context(|| format!("creating the log of {name}"))?;
    Command::new(program)
        .args(args)
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .kill_on_drop(true)
        .spawn()
        .with_context(|| {
            format!(
                "starting {name} ({}); build it with `cargo build --release` so it sits next to `pushgen`",
                program.display()
            )
        })
}

impl Service {
    /// Starts the coordinator and waits until it listens, then the workers and trainers.
    pub async fn start(a: &UpArgs) -> anyhow::Result<Self> {
        std::fs::create_dir_all(&a.data)
            .with_context(|| format!("creating the data directory {}", a.data.display()))?;
        let data = a.data.canonicalize()?;
        let logs = data.join("logs");
        std::fs::create_dir_all(&logs)?;
        let token_file = ensure_token(&data)?;
        let db =
            a.db.clone()
                .unwrap_or_else(|| format!("sqlite://{}", data.join("jobs.db").display()));
        let artifacts = a
            .artifacts
            .clone()
            .unwrap_or_else(|| data.join("artifacts").display().to_string());
        let ready = data.join("coordinator.ready.json");
        let _ = std::fs::remove_file(&ready);
        let _ = std::fs::remove_file(data.join(ENDPOINT_FILE));
        let mut service = Service {
            children: Vec::new(),
            endpoint: EndpointFile {
                grpc: String::new(),
                metrics: String::new(),
                pid: std::process::id(),
            },
            data: data.clone(),
        };
        let coordinator = spawn_logged(
            "coordinator",
            &binary("pushgen-coordinator"),
            &[
                "serve".into(),
                "--db".into(),
                db,
                "--artifacts".into(),
                artifacts,
                "--listen".into(),
                a.listen.clone(),
                "--metrics-listen".into(),
                a.metrics_listen.clone(),
                "--token-file".into(),
                token_file.display().to_string(),
                "--ready-file".into(),
                ready.display().to_string(),
                "--lease-ttl-s".into(),
                a.lease_ttl_s.to_string(),
                "--heartbeat-s".into(),
                a.heartbeat_s.to_string(),
            ],
            &logs,
        )?;
        service.children.push(("coordinator".into(), coordinator));
        let addrs = service.wait_ready(&ready, &logs).await?;
        service.endpoint.grpc = format!("http://{}", addrs.0);
        service.endpoint.metrics = format!("http://{}", addrs.1);
        let token_arg = token_file.display().to_string();
        for i in 0..a.workers {
            let mut args = vec![
                "--endpoint".to_string(),
                service.endpoint.grpc.clone(),
                "--token-file".into(),
                token_arg.clone(),
                "--name".into(),
                format!("worker-{i}"),
            ];
            if let Some(t) = a.worker_threads {
                args.extend(["--threads".into(), t.to_string()]);
            }
            let child = spawn_logged(
                &format!("worker-{i}"),
                &binary("pushgen-worker"),
                &args,
                &logs,
            )?;
            service.children.push((format!("worker-{i}"), child));
        }
        for i in 0..a.trainers {
            let mut args = vec![
                "serve".to_string(),
                "--endpoint".into(),
                service.endpoint.grpc.clone(),
                "--token-file".into(),
                token_arg.clone(),
                "--name".into(),
                format!("trainer-{i}"),
            ];
            if let Some(t) = a.trainer_threads {
                args.extend(["--threads".into(), t.to_string()]);
            }
            let child = spawn_logged(
                &format!("trainer-{i}"),
                &binary("pushgen-trainer"),
                &args,
                &logs,
            )?;
            service.children.push((format!("trainer-{i}"), child));
        }
        let endpoint_path = data.join(ENDPOINT_FILE);
        std::fs::write(
            &endpoint_path,
            serde_json::to_vec_pretty(&service.endpoint)?,
        )
        .with_context(|| format!("writing {}", endpoint_path.display()))?;
        Ok(service)
    }

    /// Waits for the coordinator's ready file; fails early if the coordinator exits.
    async fn wait_ready(&mut self, ready: &Path, logs: &Path) -> anyhow::Result<(String, String)> {
        let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
        loop {
            if let Ok(text) = std::fs::read_to_string(ready)
                && let Ok(v) = serde_json::from_str::<serde_json::Value>(&text)
                && let (Some(g), Some(m)) = (v["grpc"].as_str(), v["metrics"].as_str())
            {
                return Ok((g.to_string(), m.to_string()));
            }
            if let Some(status) = self.children[0].1.try_wait()? {
                let log = std::fs::read_to_string(logs.join("coordinator.log")).unwrap_or_default();
                anyhow::bail!(
                    "the coordinator exited ({status}) before listening:\n{}",
                    log.lines()
                        .rev()
                        .take(20)
                        .collect::<Vec<_>>()
                        .into_iter()
                        .rev()
                        .collect::<Vec<_>>()
                        .join("\n")
                );
            }
            anyhow::ensure!(
                tokio::time::Instant::now() < deadline,
                "the coordinator did not start listening within 60 s; see {}",
                logs.join("coordinator.log").display()
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// The first child that exited, if any.
    pub fn exited(&mut self) -> Option<(String, std::process::ExitStatus)> {
        self.children
            .iter_mut()
            .find_map(|(name, c)| c.try_wait().ok().flatten().map(|s| (name.clone(), s)))
    }

    /// Stops every child: SIGTERM, then SIGKILL after `grace`. Workers and trainers first, so
    /// they can release their jobs to a coordinator that still listens.
    pub async fn stop(mut self, grace: Duration) {
        let coordinator = self.children.remove(0);
        Self::stop_all(&mut self.children, grace).await;
        Self::stop_all(&mut [coordinator], grace).await;
        let _ = std::fs::remove_file(self.data.join(ENDPOINT_FILE));
    }

    async fn stop_all(children: &mut [(String, Child)], grace: Duration) {
        for (_, c) in children.iter() {
            if let Some(pid) = c.id() {
                let _ = nix::sys::signal::kill(
                    nix::unistd::Pid::from_raw(pid as i32),
                    nix::sys::signal::Signal::SIGTERM,
                );
            }
        }
        for (name, c) in children.iter_mut() {
            match tokio::time::timeout(grace, c.wait()).await {
                Ok(_) => {}
                Err(_) => {
                    tracing_note(&format!("{name} did not stop within {grace:?}; killing it"));
                    let _ = c.kill().await;
                }
            }
        }
    }
}

fn tracing_note(msg: &str) {
    eprintln!("pushgen: {msg}");
}

/// Resolves on Ctrl-C or SIGTERM.
pub async fn shutdown_signal() {
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .expect("installing the SIGTERM handler");
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term.recv() => {}
    }
}

/// `pushgen up`.
pub async fn up(a: UpArgs) -> anyhow::Result<()> {
    let mut service = Service::start(&a).await?;
    println!(
        "pushgen is up: gRPC {}  metrics {}/metrics  data {}",
        service.endpoint.grpc,
        service.endpoint.metrics,
        a.data.display()
    );
    println!(
        "submit with: pushgen submit --data {} --preset smoke",
        a.data.display()
    );
    let mut tick = tokio::time::interval(Duration::from_millis(500));
    let result = loop {
        tokio::select! {
            _ = shutdown_signal() => break Ok(()),
            _ = tick.tick() => {
                if let Some((name, status)) = service.exited() {
                    break Err(anyhow::anyhow!(
                        "{name} exited ({status}); see {}",
                        a.data.join("logs").join(format!("{name}.log")).display()
                    ));
                }
            }
        }
    };
    eprintln!("pushgen: stopping");
    service.stop(Duration::from_secs(40)).await;
    result
}

/// `run` flags.
#[derive(Args, Debug)]
pub struct RunArgs {
    #[command(flatten)]
    pub up: UpArgs,
    #[command(flatten)]
    pub spec: client::SpecArgs,
    /// End by printing the report (or the status where there is none) as one JSON object.
    #[arg(long, env = "PUSHGEN_JSON")]
    pub json: bool,
}

/// `pushgen run`.
pub async fn run(a: RunArgs) -> anyhow::Result<()> {
    let spec = a.spec.load()?;
    let mut up = a.up.clone();
    if spec.train.is_none() {
        up.trainers = 0;
    }
    let service = Service::start(&up).await?;
    let outcome = run_campaign(&service, &up, &spec, a.json).await;
    service.stop(Duration::from_secs(40)).await;
    outcome
}

async fn run_campaign(
    service: &Service,
    up: &UpArgs,
    spec: &pushgen_proto::CampaignSpec,
    json: bool,
) -> anyhow::Result<()> {
    let token = client::read_token(&service.data)?;
    let mut c = pushgen_proto::connect_campaigns(&service.endpoint.grpc, &token, None).await?;
    let id = submit_spec(&mut c, spec).await?;
    if !json {
        println!(
            "campaign {id} ({}) on {} workers, {} trainers; metrics {}/metrics",
            spec.name, up.workers, up.trainers, service.endpoint.metrics
        );
    }
    let state = tokio::select! {
        s = watch_campaign(&mut c, &id, !json) => s?,
        _ = shutdown_signal() => anyhow::bail!("interrupted; campaign {id} stays in the store under {}", up.data.display()),
    };
    if state == v1::CampaignState::Succeeded {
        let r = fetch_report(&mut c, &id).await?;
        if json {
            let mut v: serde_json::Value = serde_json::from_str(&r.json)?;
            v["campaign_id"] = serde_json::Value::String(id.clone());
            println!("{v}");
        } else {
            println!("{}", r.markdown);
            println!(
                "artifacts under {}; `pushgen report --data {} {id}` prints this again",
                up.artifacts.clone().unwrap_or_else(|| up
                    .data
                    .join("artifacts")
                    .display()
                    .to_string()),
                up.data.display()
            );
        }
        Ok(())
    } else {
        let camp = get_campaign(&mut c, &id).await?;
        if json {
            println!("{}", campaign_json(&camp));
        }
        anyhow::bail!(
            "campaign {id} ended {}: {}",
            client::state_name(camp.state),
            camp.error
        )
    }
}
