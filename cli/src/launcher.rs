//! `pushgen up` and `pushgen run`: the local launcher. It starts the coordinator, N workers
//! and M trainers as child processes on the embedded default (a SQLite file and a local
//! artifact directory under `--data`), writes the endpoint and the token there for the other
//! subcommands, supervises the children and on Ctrl-C or SIGTERM stops them (SIGTERM, then
//! SIGKILL after a grace period). `run` is `up` + `submit` + `watch` + `report` in one.
//!
//! Supervision: a child that exits without being asked to is logged and started again after
//! an exponential backoff ([`RestartHistory`]: 1 s, 2 s, 4 s, ... capped at 30 s by default,
//! `--restart-backoff-s` scales it). A child
//! that exits [`CRASH_LOOP_EXITS`] times within [`CRASH_LOOP_WINDOW`] is in a crash loop: it
//! is reported and given up on. The others keep running; `up` itself fails (stopping every
//! other child, exit code non-zero) only when it gives up on the coordinator, since nothing
//! works without it. A restarted coordinator listens on the addresses its first run got, so
//! the workers' endpoint and `endpoint.json` stay valid.
//!
//! Children die with the launcher even when it is SIGKILLed: each is started through
//! `pushgen __exec-child` (see [`exec_child`]), which sets `PR_SET_PDEATHSIG` on itself and
//! then `exec`s the service binary (the setting survives `execve`).

use crate::client::{
    self, ENDPOINT_FILE, EndpointFile, TOKEN_FILE, campaign_json, fetch_report, get_campaign,
    submit_spec, watch_campaign,
};
use anyhow::Context;
use clap::Args;
use pushgen_proto::v1;
use std::collections::VecDeque;
use std::fs::OpenOptions;
use std::io::Write;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;
use tokio::process::{Child, Command};
use tokio::time::Instant;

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
    /// Backoff before restarting a child that exited, seconds; it doubles with each exit of
    /// that child within 300 s, up to 30 times this, and the 8th exit is a crash loop.
    #[arg(long, env = "PUSHGEN_RESTART_BACKOFF_S", default_value_t = 1.0)]
    pub restart_backoff_s: f64,
}

/// `pushgen __exec-child` flags (internal: how the launcher starts each child).
#[derive(Args, Debug)]
pub struct ExecChildArgs {
    /// The launcher's pid: if it is already gone when the death signal is armed, exit.
    #[arg(long)]
    pub parent_pid: i32,
    /// The program and its arguments.
    #[arg(last = true, required = true)]
    pub command: Vec<String>,
}

/// Arms `PR_SET_PDEATHSIG` (SIGKILL) on this process, then replaces it with the child's
/// program. This is the safe way to get the death signal into a child: setting it between
/// `fork` and `exec` needs `CommandExt::pre_exec`, which is `unsafe` (the workspace forbids
/// it), while here it is an ordinary call in a process of its own, and Linux keeps the setting
/// across `execve`. A process group would not do: nobody is left to kill it when the launcher
/// is SIGKILLed. SIGKILL rather than SIGTERM because a service without its launcher has no
/// one to report to, and every service survives a SIGKILL by design (leases expire, jobs are
/// retried).
pub fn exec_child(a: ExecChildArgs) -> anyhow::Result<()> {
    use std::os::unix::process::CommandExt;
    nix::sys::prctl::set_pdeathsig(nix::sys::signal::Signal::SIGKILL)
        .context("setting PR_SET_PDEATHSIG")?;
    // The launcher may have died between the fork and the line above.
    anyhow::ensure!(
        nix::unistd::getppid().as_raw() == a.parent_pid,
        "the launcher (pid {}) is gone",
        a.parent_pid
    );
    let (program, args) = a.command.split_first().context("no program")?;
    let err = std::process::Command::new(program).args(args).exec();
    Err(err).with_context(|| format!("running {program}"))
}

/// Exits of one child within this window count towards a crash loop.
pub const CRASH_LOOP_WINDOW: Duration = Duration::from_secs(300);
/// This many exits of one child within [`CRASH_LOOP_WINDOW`] make a crash loop: the child is
/// given up on (with the default backoff, about 90 s after its first exit).
pub const CRASH_LOOP_EXITS: usize = 8;
/// The longest backoff, in units of the first one (`--restart-backoff-s`).
const MAX_BACKOFF_FACTOR: u32 = 30;

/// What to do about a child that exited.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Restart {
    /// Start it again after this delay.
    After(Duration),
    /// It is in a crash loop: leave it stopped.
    GiveUp,
}

/// The recent exits of one child, which decide its next backoff and when to give up.
#[derive(Debug)]
pub struct RestartHistory {
    /// The backoff before the first restart; it doubles with each exit in the window, up to
    /// [`MAX_BACKOFF_FACTOR`] times this.
    first_backoff: Duration,
    exits: VecDeque<Instant>,
}

impl RestartHistory {
    /// No exits yet; restarts back off from `first_backoff`.
    pub fn new(first_backoff: Duration) -> Self {
        Self {
            first_backoff,
            exits: VecDeque::new(),
        }
    }

    /// Records an exit at `now` and says what to do.
    pub fn on_exit(&mut self, now: Instant) -> Restart {
        while self
            .exits
            .front()
            .is_some_and(|t| now.duration_since(*t) >= CRASH_LOOP_WINDOW)
        {
            self.exits.pop_front();
        }
        self.exits.push_back(now);
        if self.exits.len() >= CRASH_LOOP_EXITS {
            return Restart::GiveUp;
        }
        let doublings = (self.exits.len() - 1) as u32;
        Restart::After(
            self.first_backoff
                .saturating_mul(1 << doublings.min(16))
                .min(self.first_backoff * MAX_BACKOFF_FACTOR),
        )
    }

    /// Exits within the window, the last one included.
    pub fn recent_exits(&self) -> usize {
        self.exits.len()
    }
}

/// A supervised child: how to start it, and its current process if it runs.
struct Supervised {
    name: String,
    program: PathBuf,
    args: Vec<String>,
    child: Option<Child>,
    history: RestartHistory,
    /// When a child waiting to be restarted is due; `None` with no process: given up on.
    restart_at: Option<Instant>,
}

impl Supervised {
    fn log_path(&self, logs: &Path) -> PathBuf {
        logs.join(format!("{}.log", self.name))
    }
}

/// The running service: the children and where they serve.
pub struct Service {
    /// The coordinator first.
    children: Vec<Supervised>,
    /// Where clients connect.
    pub endpoint: EndpointFile,
    data: PathBuf,
    logs: PathBuf,
    /// The first backoff of every child's [`RestartHistory`].
    restart_backoff: Duration,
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

/// Whether `program` (a path, or a bare name looked up on PATH) is a file.
fn found(program: &Path) -> bool {
    if program.components().count() > 1 {
        return program.is_file();
    }
    std::env::var_os("PATH")
        .is_some_and(|paths| std::env::split_paths(&paths).any(|d| d.join(program).is_file()))
}

/// Reads or creates the token file. A new one is created owner-only (0600) before the token
/// is written, so it is never readable by others, not even for a moment.
fn ensure_token(data: &Path) -> anyhow::Result<PathBuf> {
    let path = data.join(TOKEN_FILE);
    let token = format!(
        "{}{}",
        uuid::Uuid::new_v4().simple(),
        uuid::Uuid::new_v4().simple()
    );
    match OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&path)
    {
        Ok(mut f) => f
            .write_all(format!("{token}\n").as_bytes())
            .with_context(|| format!("writing {}", path.display()))?,
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(e).with_context(|| format!("creating {}", path.display())),
    }
    Ok(path)
}

/// Starts `program args` through `pushgen __exec-child`, output appended to `log`.
fn spawn_logged(name: &str, program: &Path, args: &[String], log: &Path) -> anyhow::Result<Child> {
    let log = OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("opening the log of {name}"))?;
    let launcher = std::env::current_exe().context("finding the pushgen executable")?;
    Command::new(launcher)
        .arg("__exec-child")
        .arg("--parent-pid")
        .arg(std::process::id().to_string())
        .arg("--")
        .arg(program)
        .args(args)
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .kill_on_drop(true)
        .spawn()
        .with_context(|| format!("starting {name} ({})", program.display()))
}

impl Service {
    /// Starts the coordinator and waits until it listens, then the workers and trainers.
    pub async fn start(a: &UpArgs) -> anyhow::Result<Self> {
        std::fs::create_dir_all(&a.data)
            .with_context(|| format!("creating the data directory {}", a.data.display()))?;
        let data = a.data.canonicalize()?;
        let logs = data.join("logs");
        std::fs::create_dir_all(&logs)?;
        let token_file = ensure_token(&data)?.display().to_string();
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
            logs,
            restart_backoff: Duration::try_from_secs_f64(a.restart_backoff_s)
                .ok()
                .filter(|d| !d.is_zero())
                .context("--restart-backoff-s must be a positive number of seconds")?,
        };
        let coordinator_args = |listen: &str, metrics_listen: &str| -> Vec<String> {
            [
                "serve",
                "--db",
                &db,
                "--artifacts",
                &artifacts,
                "--listen",
                listen,
                "--metrics-listen",
                metrics_listen,
                "--token-file",
                &token_file,
                "--ready-file",
                &ready.display().to_string(),
                "--lease-ttl-s",
                &a.lease_ttl_s.to_string(),
                "--heartbeat-s",
                &a.heartbeat_s.to_string(),
            ]
            .map(String::from)
            .to_vec()
        };
        service.add(
            "coordinator",
            "pushgen-coordinator",
            coordinator_args(&a.listen, &a.metrics_listen),
        )?;
        let (grpc, metrics) = service.wait_ready(&ready).await?;
        // A restarted coordinator must serve where the workers and clients already connect.
        service.children[0].args = coordinator_args(&grpc, &metrics);
        service.endpoint.grpc = format!("http://{grpc}");
        service.endpoint.metrics = format!("http://{metrics}");
        let connection = |name: &str| -> Vec<String> {
            [
                "--endpoint",
                &service.endpoint.grpc,
                "--token-file",
                &token_file,
                "--name",
                name,
            ]
            .map(String::from)
            .to_vec()
        };
        let mut planned = Vec::new();
        for i in 0..a.workers {
            let name = format!("worker-{i}");
            let mut args = connection(&name);
            if let Some(t) = a.worker_threads {
                args.extend(["--threads".into(), t.to_string()]);
            }
            planned.push((name, "pushgen-worker", args));
        }
        for i in 0..a.trainers {
            let name = format!("trainer-{i}");
            let mut args = vec!["serve".to_string()];
            args.extend(connection(&name));
            if let Some(t) = a.trainer_threads {
                args.extend(["--threads".into(), t.to_string()]);
            }
            planned.push((name, "pushgen-trainer", args));
        }
        for (name, program, args) in planned {
            service.add(&name, program, args)?;
        }
        let endpoint_path = data.join(ENDPOINT_FILE);
        std::fs::write(
            &endpoint_path,
            serde_json::to_vec_pretty(&service.endpoint)?,
        )
        .with_context(|| format!("writing {}", endpoint_path.display()))?;
        Ok(service)
    }

    /// Starts a new child `name` running the sibling binary `program` with `args`; its log
    /// (`logs/{name}.log`) starts empty.
    fn add(&mut self, name: &str, program: &str, args: Vec<String>) -> anyhow::Result<()> {
        let program = binary(program);
        anyhow::ensure!(
            found(&program),
            "{} is not next to `pushgen` nor on PATH; build it with `cargo build --release`",
            program.display()
        );
        let log = self.logs.join(format!("{name}.log"));
        std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
        let child = spawn_logged(name, &program, &args, &log)?;
        self.children.push(Supervised {
            name: name.to_string(),
            program,
            args,
            child: Some(child),
            history: RestartHistory::new(self.restart_backoff),
            restart_at: None,
        });
        Ok(())
    }

    /// Waits for the coordinator's ready file (its gRPC and metrics addresses); fails early
    /// if the coordinator exits.
    async fn wait_ready(&mut self, ready: &Path) -> anyhow::Result<(String, String)> {
        let deadline = Instant::now() + Duration::from_secs(60);
        let log = self.children[0].log_path(&self.logs);
        loop {
            if let Ok(text) = std::fs::read_to_string(ready)
                && let Ok(v) = serde_json::from_str::<serde_json::Value>(&text)
                && let (Some(g), Some(m)) = (v["grpc"].as_str(), v["metrics"].as_str())
            {
                return Ok((g.to_string(), m.to_string()));
            }
            let coordinator = self.children[0].child.as_mut().context("no coordinator")?;
            if let Some(status) = coordinator.try_wait()? {
                let text = std::fs::read_to_string(&log).unwrap_or_default();
                let lines: Vec<&str> = text.lines().collect();
                anyhow::bail!(
                    "the coordinator exited ({status}) before listening:\n{}",
                    lines[lines.len().saturating_sub(20)..].join("\n")
                );
            }
            anyhow::ensure!(
                Instant::now() < deadline,
                "the coordinator did not start listening within 60 s; see {}",
                log.display()
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Watches the children until the coordinator is given up on (the error says why);
    /// restarts the others as [`RestartHistory`] says. Cancel-safe: only its sleep awaits.
    pub async fn supervise(&mut self) -> anyhow::Error {
        loop {
            tokio::time::sleep(Duration::from_millis(200)).await;
            if let Err(e) = self.check_children(Instant::now()) {
                return e;
            }
        }
    }

    /// One round of supervision at `now`: records exits, starts children whose backoff has
    /// passed. An error when the coordinator is given up on.
    fn check_children(&mut self, now: Instant) -> anyhow::Result<()> {
        for (index, s) in self.children.iter_mut().enumerate() {
            let log = s.log_path(&self.logs);
            let failure = if let Some(child) = s.child.as_mut() {
                let Ok(Some(status)) = child.try_wait() else {
                    continue;
                };
                s.child = None;
                format!("exited ({status})")
            } else if s.restart_at.is_some_and(|t| t <= now) {
                s.restart_at = None;
                match spawn_logged(&s.name, &s.program, &s.args, &log) {
                    Ok(child) => {
                        note(&format!(
                            "{} restarted (pid {})",
                            s.name,
                            child.id().unwrap_or(0)
                        ));
                        s.child = Some(child);
                        continue;
                    }
                    // Counted like an exit: a child that cannot start is a crash loop too.
                    Err(e) => format!("could not be restarted ({e:#})"),
                }
            } else {
                continue;
            };
            match s.history.on_exit(now) {
                Restart::After(delay) => {
                    note(&format!(
                        "{} {failure}; restarting it in {delay:?} (exit {} of {CRASH_LOOP_EXITS} allowed within {CRASH_LOOP_WINDOW:?}); see {}",
                        s.name,
                        s.history.recent_exits(),
                        log.display()
                    ));
                    s.restart_at = Some(now + delay);
                }
                // Left with neither a process nor a restart time: never started again.
                Restart::GiveUp => {
                    let msg = format!(
                        "{} {failure}: exit {CRASH_LOOP_EXITS} within {CRASH_LOOP_WINDOW:?}, a crash loop; giving up on it; see {}",
                        s.name,
                        log.display()
                    );
                    note(&msg);
                    if index == 0 {
                        anyhow::bail!("{msg}");
                    }
                }
            }
        }
        Ok(())
    }

    /// Stops every child: SIGTERM, then SIGKILL after `grace`. Workers and trainers first, so
    /// they can release their jobs to a coordinator that still listens.
    pub async fn stop(mut self, grace: Duration) {
        let coordinator = self.children.remove(0);
        Self::stop_all(&mut self.children, grace).await;
        Self::stop_all(&mut [coordinator], grace).await;
        let _ = std::fs::remove_file(self.data.join(ENDPOINT_FILE));
    }

    async fn stop_all(children: &mut [Supervised], grace: Duration) {
        for c in children.iter().filter_map(|s| s.child.as_ref()) {
            if let Some(pid) = c.id() {
                let _ = nix::sys::signal::kill(
                    nix::unistd::Pid::from_raw(pid as i32),
                    nix::sys::signal::Signal::SIGTERM,
                );
            }
        }
        for s in children.iter_mut() {
            let Some(c) = s.child.as_mut() else { continue };
            if tokio::time::timeout(grace, c.wait()).await.is_err() {
                note(&format!(
                    "{} did not stop within {grace:?}; killing it",
                    s.name
                ));
                let _ = c.kill().await;
            }
        }
    }
}

fn note(msg: &str) {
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

/// Runs `up` or `run` on a current-thread runtime: every child is then spawned from the main
/// thread, which lives as long as the launcher. That matters because `PR_SET_PDEATHSIG` fires
/// when the *thread* that forked the child ends, and a multi-thread runtime may retire threads.
pub fn on_launcher_runtime(
    f: impl std::future::Future<Output = anyhow::Result<()>>,
) -> anyhow::Result<()> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?
        .block_on(f)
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
    let result = tokio::select! {
        _ = shutdown_signal() => Ok(()),
        e = service.supervise() => Err(e),
    };
    note("stopping");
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
    let mut service = Service::start(&up).await?;
    let (endpoint, data) = (service.endpoint.clone(), service.data.clone());
    let outcome = tokio::select! {
        outcome = run_campaign(&endpoint, &data, &up, &spec, a.json) => outcome,
        e = service.supervise() => Err(e),
    };
    service.stop(Duration::from_secs(40)).await;
    outcome
}

async fn run_campaign(
    endpoint: &EndpointFile,
    data: &Path,
    up: &UpArgs,
    spec: &pushgen_proto::CampaignSpec,
    json: bool,
) -> anyhow::Result<()> {
    let token = client::read_token(data)?;
    let mut c = pushgen_proto::connect_campaigns(&endpoint.grpc, &token, None).await?;
    let id = submit_spec(&mut c, spec).await?;
    if !json {
        println!(
            "campaign {id} ({}) on {} workers, {} trainers; metrics {}/metrics",
            spec.name, up.workers, up.trainers, endpoint.metrics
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    const FIRST: Duration = Duration::from_secs(1);

    #[test]
    fn the_token_file_is_owner_only_and_kept() {
        let dir = tempfile::tempdir().unwrap();
        let path = ensure_token(dir.path()).unwrap();
        let meta = std::fs::metadata(&path).unwrap();
        assert_eq!(meta.permissions().mode() & 0o777, 0o600);
        let token = std::fs::read_to_string(&path).unwrap();
        assert_eq!(token.trim().len(), 64, "{token:?}");
        ensure_token(dir.path()).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), token);
    }

    #[test]
    fn restarts_back_off_and_a_crash_loop_is_given_up() {
        let mut h = RestartHistory::new(FIRST);
        let t0 = Instant::now();
        let delays: Vec<Restart> = (0..CRASH_LOOP_EXITS as u64)
            .map(|i| h.on_exit(t0 + Duration::from_secs(i)))
            .collect();
        let secs = |s| Restart::After(Duration::from_secs(s));
        let expected = [1, 2, 4, 8, 16, 30, 30].map(secs);
        assert_eq!(delays[..CRASH_LOOP_EXITS - 1], expected);
        assert_eq!(delays[CRASH_LOOP_EXITS - 1], Restart::GiveUp);
    }

    #[test]
    fn exits_outside_the_window_are_forgotten() {
        let mut h = RestartHistory::new(FIRST);
        let t0 = Instant::now();
        for i in 0..CRASH_LOOP_EXITS as u32 - 1 {
            h.on_exit(t0 + i * Duration::from_secs(1));
        }
        // Long after: the backoff starts again from the first step.
        let later = t0 + CRASH_LOOP_WINDOW + Duration::from_secs(10);
        assert_eq!(h.on_exit(later), Restart::After(FIRST));
        assert_eq!(h.recent_exits(), 1);
        assert_eq!(
            h.on_exit(later + Duration::from_secs(1)),
            Restart::After(FIRST * 2)
        );
        // A child that dies once per window, however often in all, is never given up on.
        for k in 1..20u32 {
            let t = later + k * CRASH_LOOP_WINDOW + Duration::from_secs(2);
            assert_eq!(h.on_exit(t), Restart::After(FIRST));
        }
    }
}
