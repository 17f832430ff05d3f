//! `pushgen-trainer`: evaluate a checkpoint, benchmark the model (optionally side by side with
//! PyTorch from Python), generate expert data locally, and train locally from a directory of
//! shards. The service's `train` / `evaluate(learned)` jobs call the library's
//! `jobs::run_train_job` / `jobs::run_learned_eval_job`.

use anyhow::{Context, bail, ensure};
use clap::{Args, Parser, Subcommand, ValueEnum};
use pushgen_artifacts::keys::manifest_key;
use pushgen_proto::{Head, LrSchedule};
use pushgen_sim::camera::DepthNoise;
use pushgen_sim::cli::PhysicsArgs;
use pushgen_sim::evaluation::EvalProtocol;
use pushgen_sim::failure::FailureMode;
use pushgen_sim::mdp::{ExpertPolicy, Solution, StateSpace};
use pushgen_sim::point_cloud::Segmentation;
use pushgen_sim::{Body, CuboidSize, DepthCamera, Shape};
use pushgen_trainer::arch::ArchConfig;
use pushgen_trainer::bench::{BenchConfig, BenchResult, bench};
use pushgen_trainer::jobs::{TrainJobSpec, run_learned_eval_job, run_train_job};
use pushgen_trainer::policy::diagnose_checkpoint;
use pushgen_trainer::remote::{RemoteInput, evaluate_remote};
use pushgen_trainer::rollouts::{GenerateSpec, coarse_space, generate};
use pushgen_trainer::serve::ServePolicyConfig;
use pushgen_trainer::{Checkpoint, Control, DirCheckpointStore, DirShardSource};
use serde_json::json;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tch::Device;

#[derive(Parser)]
#[command(
    name = "pushgen-trainer",
    version,
    about = "The pushgen CNN trainer (libtorch)"
)]
struct Cli {
    /// libtorch intra-op threads (and rayon threads for evaluation); default: all cores.
    #[arg(long, global = true, env = "PUSHGEN_THREADS")]
    threads: Option<usize>,
    /// Where tensors live: auto (CUDA if available), cpu, cuda.
    #[arg(long, global = true, env = "PUSHGEN_DEVICE", value_enum, default_value_t = DeviceArg::Auto)]
    device: DeviceArg,
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum DeviceArg {
    Auto,
    Cpu,
    Cuda,
}

impl DeviceArg {
    fn device(self) -> anyhow::Result<Device> {
        Ok(match self {
            DeviceArg::Auto => Device::cuda_if_available(),
            DeviceArg::Cpu => Device::Cpu,
            DeviceArg::Cuda => {
                ensure!(
                    tch::Cuda::is_available(),
                    "--device cuda: no CUDA device is available"
                );
                Device::Cuda(0)
            }
        })
    }
}

#[derive(Subcommand)]
enum Command {
    /// Lease `train` and `evaluate(learned)` jobs from a coordinator until SIGTERM / Ctrl-C.
    Serve(ServeArgs),
    /// Closed-loop evaluation of a checkpoint's learned policy (same JSON as `pushgen eval`).
    Eval(EvalArgs),
    /// Why a checkpoint's learned policy fails: every failed trial of a seeded evaluation, how
    /// it ended and where the policy first departed from the MDP expert.
    Failures(FailuresArgs),
    /// Training throughput (Adam, MSE) and batch-1 inference latency of the model.
    Bench(BenchArgs),
    /// Serve a checkpoint's learned policy over gRPC (`Act`: an image, or a point cloud and
    /// the fingertip, in; the push out) for a robot or `eval --policy-endpoint`.
    ServePolicy(ServePolicyArgs),
    /// Latency and throughput of a policy server's `Act`: p50/p99 per call and calls/s for
    /// each number of concurrent clients.
    BenchPolicy(BenchPolicyArgs),
    /// Build MDP experts and write expert rollouts into an artifact directory, laid out like a
    /// campaign's (shards + manifest.json under campaigns/ID/).
    GenData(GenDataArgs),
    /// Train from a campaign's shards (as `pushgen up` or `gen-data` write them), resuming from
    /// the checkpoint directory's latest checkpoint.
    Train(TrainArgs),
}

#[derive(Args)]
struct EvalArgs {
    /// The checkpoint's JSON metadata (its .safetensors beside it); or --policy-endpoint.
    #[arg(
        long,
        env = "PUSHGEN_CHECKPOINT",
        required_unless_present = "policy_endpoint"
    )]
    checkpoint: Option<PathBuf>,
    #[command(flatten)]
    trials: TrialArgs,
    /// Drive every push through a policy server (`serve-policy`) at this gRPC endpoint
    /// instead of a checkpoint in this process.
    #[arg(long, env = "PUSHGEN_POLICY_ENDPOINT", conflicts_with = "checkpoint")]
    policy_endpoint: Option<String>,
    /// What each call sends the policy server: the rendered image, or the simulated
    /// sensor's whole point cloud for the server to segment.
    #[arg(long, env = "PUSHGEN_POLICY_INPUT", value_enum, default_value_t = RemoteInput::Image)]
    policy_input: RemoteInput,
    #[command(flatten)]
    client: ClientArgs,
    #[command(flatten)]
    physics: PhysicsArgs,
    /// The depth sensor's errors: none (the simulator's perfect camera, as in training) or
    /// kinect (`DepthNoise::KINECT`), drawn per trial from the seed.
    #[arg(long, env = "PUSHGEN_SENSOR_NOISE", value_enum, default_value_t = SensorNoise::None)]
    sensor_noise: SensorNoise,
    /// Multiplies every figure of the kinect noise (`DepthNoise::scaled`), in [0, 3]: 0.5
    /// is a sensor half as noisy, 2 one twice as noisy.
    #[arg(
        long,
        env = "PUSHGEN_SENSOR_NOISE_SCALE",
        default_value_t = 1.0,
        requires = "sensor_noise"
    )]
    sensor_noise_scale: f64,
}

#[derive(Clone, Copy, PartialEq, ValueEnum)]
enum SensorNoise {
    None,
    Kinect,
}

/// The seeded trials of an evaluation.
#[derive(Args)]
struct TrialArgs {
    /// Footprint in cm, e.g. 6x14.
    #[arg(long, env = "PUSHGEN_SIZE")]
    size: String,
    /// The pushed object: cuboid (the training shape), ellipsoid or capsule.
    #[arg(long, env = "PUSHGEN_SHAPE", default_value_t = Shape::Cuboid)]
    shape: Shape,
    /// Number of seeded trials.
    #[arg(long, env = "PUSHGEN_TRIALS", default_value_t = 50)]
    trials: usize,
    /// Seed of the initial poses.
    #[arg(long, env = "PUSHGEN_SEED", default_value_t = 1)]
    seed: u64,
    /// Pushes allowed per trial.
    #[arg(long, env = "PUSHGEN_PUSH_BUDGET", default_value_t = 50)]
    push_budget: usize,
    /// Print one JSON object.
    #[arg(long, env = "PUSHGEN_JSON")]
    json: bool,
}

/// The bearer token and TLS trust of the server a command calls (the coordinator or a policy
/// server).
#[derive(Args)]
struct ClientArgs {
    /// The server's bearer token (or use --token-file).
    #[arg(long, env = "PUSHGEN_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// A file holding the server's bearer token.
    #[arg(long, env = "PUSHGEN_TOKEN_FILE")]
    token_file: Option<PathBuf>,
    /// PEM of a CA to trust for an https:// endpoint (a server serving TLS).
    #[arg(long, env = "PUSHGEN_TLS_CA")]
    tls_ca: Option<PathBuf>,
}

impl ClientArgs {
    fn token_and_tls(&self) -> anyhow::Result<(String, Option<pushgen_proto::ClientTls>)> {
        let token = pushgen_proto::token_from(self.token.clone(), self.token_file.as_deref())?;
        let tls = match &self.tls_ca {
            Some(p) => Some(pushgen_proto::ClientTls {
                ca_pem: Some(std::fs::read(p).with_context(|| format!("reading {}", p.display()))?),
                domain: None,
            }),
            None => None,
        };
        Ok((token, tls))
    }
}

#[derive(Args)]
struct FailuresArgs {
    /// The checkpoint's JSON metadata (its .safetensors beside it).
    #[arg(long, env = "PUSHGEN_CHECKPOINT")]
    checkpoint: PathBuf,
    #[command(flatten)]
    trials: TrialArgs,
    /// The MDP expert of the size (`expert.bin` of `pushgen expert build`, or a campaign's
    /// `experts/SIZE/expert.pge`): finds where the policy departed from it.
    #[arg(long, env = "PUSHGEN_EXPERT")]
    expert: Option<PathBuf>,
}

#[derive(Args)]
struct ServePolicyArgs {
    /// The checkpoint's JSON metadata (its .safetensors beside it), e.g.
    /// models/paper/checkpoint.json.
    #[arg(long, env = "PUSHGEN_CHECKPOINT")]
    checkpoint: PathBuf,
    /// gRPC address to listen on (port 0: a free port). The bound addresses are printed on
    /// stdout as one JSON line, {"grpc": ..., "metrics": ...}.
    #[arg(long, env = "PUSHGEN_POLICY_LISTEN", default_value = "127.0.0.1:7090")]
    listen: String,
    /// Address of the `/metrics` HTTP server (none if not given).
    #[arg(long, env = "PUSHGEN_POLICY_METRICS_LISTEN")]
    metrics_listen: Option<String>,
    /// The bearer token every call must carry (or use --token-file).
    #[arg(long, env = "PUSHGEN_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// A file holding the bearer token.
    #[arg(long, env = "PUSHGEN_TOKEN_FILE")]
    token_file: Option<PathBuf>,
    /// TLS certificate chain (PEM); with --tls-key, serve TLS.
    #[arg(long, env = "PUSHGEN_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// TLS private key (PEM).
    #[arg(long, env = "PUSHGEN_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Most concurrent requests one network call runs.
    #[arg(long, env = "PUSHGEN_POLICY_MAX_BATCH", default_value_t = 32)]
    max_batch: usize,
    /// Point clouds: a point at most this high above the table is table, m (the default
    /// reproduces the simulator's segmentation; a real sensor needs more than its noise).
    #[arg(long, env = "PUSHGEN_TABLE_MARGIN_M", default_value_t = Segmentation::SIMULATOR.table_margin)]
    table_margin_m: f64,
    /// Point clouds: a point within the fingertip's radius plus this of its centre is
    /// fingertip, m.
    #[arg(long, env = "PUSHGEN_FINGERTIP_MARGIN_M", default_value_t = Segmentation::SIMULATOR.fingertip_margin)]
    fingertip_margin_m: f64,
}

#[derive(Args)]
struct BenchPolicyArgs {
    /// The policy server's gRPC endpoint.
    #[arg(
        long,
        env = "PUSHGEN_POLICY_ENDPOINT",
        default_value = "http://127.0.0.1:7090"
    )]
    endpoint: String,
    #[command(flatten)]
    client: ClientArgs,
    /// What each call sends.
    #[arg(long, env = "PUSHGEN_POLICY_INPUT", value_enum, default_value_t = RemoteInput::Image)]
    input: RemoteInput,
    /// Concurrent clients of each round, e.g. 1,8 (each on its own connection).
    #[arg(
        long,
        env = "PUSHGEN_BENCH_CLIENTS",
        value_delimiter = ',',
        default_value = "1,8"
    )]
    clients: Vec<usize>,
    /// Seconds each round calls for (after one warm-up call per client).
    #[arg(long, env = "PUSHGEN_BENCH_SECONDS", default_value_t = 10.0)]
    seconds: f64,
}

#[derive(Args)]
struct BenchArgs {
    /// The CNN, C1,C2,C3,C4/K1,K2,K3,K4/HIDDEN (default: the chosen one).
    #[arg(long, env = "PUSHGEN_ARCH")]
    arch: Option<String>,
    /// Training batch size.
    #[arg(long, env = "PUSHGEN_BATCH", default_value_t = 64)]
    batch: usize,
    /// Timed training steps per round.
    #[arg(long, env = "PUSHGEN_BENCH_STEPS", default_value_t = 20)]
    steps: usize,
    /// Rounds (median reported).
    #[arg(long, env = "PUSHGEN_BENCH_ROUNDS", default_value_t = 3)]
    rounds: usize,
    /// Also measure the same model in PyTorch from Python, rounds interleaved, and print the
    /// ratio.
    #[arg(long, env = "PUSHGEN_COMPARE_PYTHON")]
    compare_python: bool,
    /// Python with torch (default: the workspace's .venv/bin/python).
    #[arg(long, env = "PUSHGEN_PYTHON")]
    python: Option<PathBuf>,
    /// Print one JSON object.
    #[arg(long, env = "PUSHGEN_JSON")]
    json: bool,
}

#[derive(Args)]
struct GenDataArgs {
    /// Artifact directory to write into: OUT/campaigns/CAMPAIGN/shards/SIZE/... and
    /// OUT/campaigns/CAMPAIGN/manifest.json.
    #[arg(long, env = "PUSHGEN_OUT")]
    out: PathBuf,
    /// Campaign id the artifacts are written under.
    #[arg(long, env = "PUSHGEN_CAMPAIGN", default_value = "local")]
    campaign: String,
    /// Sizes in cm, comma separated.
    #[arg(
        long,
        env = "PUSHGEN_SIZES",
        default_value = "4x10,4x12,4x14,6x10,6x14,8x14,8x16,8x18"
    )]
    sizes: String,
    /// Sequences (rollouts) per size.
    #[arg(long, env = "PUSHGEN_SEQUENCES", default_value_t = 1000)]
    sequences: u64,
    /// Sequences per shard.
    #[arg(long, env = "PUSHGEN_SEQUENCES_PER_SHARD", default_value_t = 50)]
    sequences_per_shard: u64,
    /// Use the coarse expert (2 cm cells) instead of the default 1 cm grid.
    #[arg(long, env = "PUSHGEN_COARSE")]
    coarse: bool,
    /// Transition samples per state-action.
    #[arg(long, env = "PUSHGEN_SAMPLES", default_value_t = 4)]
    samples: usize,
    /// Seed of the initial scenes (the expert's transitions use seed 1).
    #[arg(long, env = "PUSHGEN_SEED", default_value_t = 1000)]
    seed: u64,
    /// Pushes allowed per sequence.
    #[arg(long, env = "PUSHGEN_MAX_STEPS", default_value_t = 50)]
    max_steps: usize,
}

#[derive(Args)]
struct TrainArgs {
    /// The dataset: a campaign's manifest.json, its directory ROOT/campaigns/ID, or an
    /// artifact root ROOT holding one campaign (`pushgen up` writes ROOT at DATA/artifacts,
    /// `gen-data` at its --out). Every shard is verified against the manifest as it is read.
    #[arg(long, env = "PUSHGEN_DATA")]
    data: PathBuf,
    /// Checkpoint directory (resumes from its latest checkpoint).
    #[arg(long, env = "PUSHGEN_CHECKPOINTS")]
    checkpoints: PathBuf,
    /// The job spec as JSON (fields of TrainJobSpec); flags below override it.
    #[arg(long, env = "PUSHGEN_TRAIN_SPEC", default_value = "{}")]
    spec: String,
    /// The CNN, C1,C2,C3,C4/K1,K2,K3,K4/HIDDEN.
    #[arg(long, env = "PUSHGEN_ARCH")]
    arch: Option<String>,
    /// Optimiser steps.
    #[arg(long, env = "PUSHGEN_STEPS")]
    steps: Option<u64>,
    /// Batch size.
    #[arg(long, env = "PUSHGEN_BATCH")]
    batch: Option<usize>,
    /// Learning rate.
    #[arg(long, env = "PUSHGEN_LR")]
    lr: Option<f64>,
    /// Learning-rate schedule: constant or cosine (from --lr down to 0 at the last step).
    #[arg(long, env = "PUSHGEN_LR_SCHEDULE", value_parser = parse_lr_schedule)]
    lr_schedule: Option<LrSchedule>,
    /// What the network outputs: regression (the paper's 2-D push) or classification (8
    /// action logits and the perpendicular push's direction).
    #[arg(long, env = "PUSHGEN_HEAD", value_parser = parse_head)]
    head: Option<Head>,
    /// Seed.
    #[arg(long, env = "PUSHGEN_SEED")]
    seed: Option<u64>,
    /// Print the outcome as one JSON object.
    #[arg(long, env = "PUSHGEN_JSON")]
    json: bool,
}

fn main() -> anyhow::Result<()> {
    pushgen_trainer::heap::restart_with_heap_settings();
    let cli = Cli::parse();
    // A service logs what it does; the one-shot commands only their warnings.
    let default_level = match cli.command {
        Command::Serve(_) | Command::ServePolicy(_) => "info",
        _ => "warn",
    };
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_level)),
        )
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr)
        .init();
    if let Some(t) = cli.threads {
        ensure!(t >= 1, "--threads must be at least 1");
        tch::set_num_threads(t as i32);
        rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global()
            .context("setting the thread count")?;
    }
    let device = cli.device.device()?;
    match cli.command {
        Command::Serve(a) => serve(a, device),
        Command::Eval(a) => eval(a),
        Command::Failures(a) => failures(a),
        Command::Bench(a) => bench_cmd(a, device),
        Command::ServePolicy(a) => serve_policy(a, device),
        Command::BenchPolicy(a) => bench_policy(a),
        Command::GenData(a) => gen_data(a),
        Command::Train(a) => train_cmd(a, device),
    }
}

#[derive(Args)]
struct ServeArgs {
    /// The coordinator's gRPC endpoint.
    #[arg(
        long,
        env = "PUSHGEN_ENDPOINT",
        default_value = "http://127.0.0.1:7070"
    )]
    endpoint: String,
    #[command(flatten)]
    client: ClientArgs,
    /// Name shown in logs and by the coordinator.
    #[arg(long, env = "PUSHGEN_TRAINER_NAME")]
    name: Option<String>,
    /// Seconds the current job may still run after SIGTERM before it is released.
    #[arg(long, env = "PUSHGEN_DRAIN_TIMEOUT_S", default_value_t = 30.0)]
    drain_timeout_s: f64,
}

fn serve(a: ServeArgs, device: Device) -> anyhow::Result<()> {
    let (token, tls) = a.client.token_and_tls()?;
    let (kinds, eval_policies) = pushgen_trainer::service::trainer_job_kinds();
    let connection = pushgen_agent::Connection {
        endpoint: a.endpoint,
        token,
        tls,
    };
    let config = pushgen_agent::AgentConfig {
        name: a
            .name
            .unwrap_or_else(|| format!("trainer-{}", std::process::id())),
        kinds,
        eval_policies,
        lease_wait: std::time::Duration::from_secs(2),
        drain_timeout: std::time::Duration::from_secs_f64(a.drain_timeout_s.max(0.0)),
        max_jobs: None,
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            let mut term =
                tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
                    .expect("installing the SIGTERM handler");
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
            let _ = stop_tx.send(true);
        });
        let executor = Arc::new(pushgen_trainer::service::TrainerExecutor { device });
        pushgen_agent::run_agent(&connection, config, executor, stop_rx)
            .await
            .map(|_| ())
            .map_err(anyhow::Error::from)
    })
}

/// The object and protocol of `pushgen-trainer eval`-style arguments.
fn trial_inputs(a: &TrialArgs) -> anyhow::Result<(Body, EvalProtocol)> {
    let body = Body::new(a.shape, CuboidSize::parse_cm(&a.size)?);
    ensure!(
        (1..=100_000).contains(&a.trials),
        "--trials must be between 1 and 100000, got {}",
        a.trials
    );
    ensure!(
        (1..=1000).contains(&a.push_budget),
        "--push-budget must be between 1 and 1000"
    );
    let protocol = EvalProtocol {
        trials: a.trials,
        seed: a.seed,
        push_budget: a.push_budget,
        ..EvalProtocol::default()
    };
    Ok((body, protocol))
}

fn read_checkpoint(path: &Path) -> anyhow::Result<Checkpoint> {
    Checkpoint::read(path).with_context(|| format!("loading the checkpoint {}", path.display()))
}

fn eval(a: EvalArgs) -> anyhow::Result<()> {
    let (body, protocol) = trial_inputs(&a.trials)?;
    let cuboid = a.physics.cuboid(body)?;
    let randomisation = a.physics.randomisation();
    let [lo, hi] = pushgen_sim::randomisation::SENSOR_NOISE_BOUNDS;
    ensure!(
        (lo..=hi).contains(&a.sensor_noise_scale),
        "--sensor-noise-scale must lie in [{lo}, {hi}], got {}",
        a.sensor_noise_scale
    );
    let camera = DepthCamera {
        noise: match a.sensor_noise {
            SensorNoise::None => DepthNoise::NONE,
            SensorNoise::Kinect => DepthNoise::KINECT.scaled(a.sensor_noise_scale),
        },
        ..DepthCamera::default()
    };
    let s = match (&a.checkpoint, &a.policy_endpoint) {
        (Some(path), _) => run_learned_eval_job(
            &read_checkpoint(path)?,
            cuboid,
            &camera,
            &randomisation,
            &protocol,
        )?,
        (None, Some(endpoint)) => {
            ensure!(
                a.sensor_noise == SensorNoise::None && randomisation.sensor_noise == [0.0, 0.0],
                "--sensor-noise and a randomised sensor_noise are for in-process evaluations; \
                 a policy server sees what it is sent"
            );
            let (token, tls) = a.client.token_and_tls()?;
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(1)
                .enable_all()
                .build()?;
            let channel = rt
                .block_on(pushgen_proto::connect(endpoint, tls))
                .with_context(|| format!("connecting to the policy server at {endpoint}"))?;
            let client = pushgen_proto::policy_client(channel, &token)?;
            evaluate_remote(
                client,
                rt.handle().clone(),
                a.policy_input,
                cuboid,
                &randomisation,
                &protocol,
            )?
        }
        (None, None) => bail!("give --checkpoint or --policy-endpoint"),
    };
    if a.trials.json {
        let mut json = s.to_json();
        a.physics.describe_in(&mut json);
        if !camera.noise.is_none() {
            json["sensor_noise"] = serde_json::to_value(camera.noise)?;
        }
        println!("{json}");
    } else {
        println!("{}", s.table_row());
    }
    Ok(())
}

fn failures(a: FailuresArgs) -> anyhow::Result<()> {
    let (body, protocol) = trial_inputs(&a.trials)?;
    let size = body.size;
    let ck = read_checkpoint(&a.checkpoint)?;
    let expert = match &a.expert {
        Some(path) => {
            let bytes =
                std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
            let solution = Solution::from_bytes(&bytes)
                .with_context(|| format!("reading the expert {}", path.display()))?;
            let built = solution.params.cuboid.body();
            ensure!(
                solution.is_for(body),
                "{} is the expert of a {} cm {}, not a {size} cm {}",
                path.display(),
                built.size,
                built.shape,
                body.shape
            );
            Some(ExpertPolicy::new(Arc::new(solution)))
        }
        None => None,
    };
    let before = tch::get_num_threads();
    tch::set_num_threads(1);
    let diagnoses = diagnose_checkpoint(&ck, body, expert.as_ref(), &protocol);
    tch::set_num_threads(before);
    let diagnoses = diagnoses?;
    let mut by_mode = serde_json::Map::new();
    for mode in FailureMode::ALL {
        let n = diagnoses.iter().filter(|d| d.mode == mode).count();
        by_mode.insert(mode.name().to_string(), n.into());
    }
    if a.trials.json {
        println!(
            "{}",
            serde_json::json!({
                "size_cm": size.cm(), "trials": protocol.trials, "seed": protocol.seed,
                "push_budget": protocol.push_budget, "failures": diagnoses.len(),
                "by_mode": by_mode, "expert": a.expert, "diagnoses": diagnoses,
            })
        );
    } else {
        println!(
            "{size} cm: {} of {} trials failed; {}",
            diagnoses.len(),
            protocol.trials,
            serde_json::Value::Object(by_mode)
        );
        for d in &diagnoses {
            let departed = d.departure.as_ref().map_or("-".to_string(), |p| {
                format!(
                    "push {} ({} for the expert's {}, q gap {:.3})",
                    p.step, p.nearest_action, p.expert_action, p.q_gap
                )
            });
            println!(
                "  trial {:>4}: {:<13} {:>3} pushes, final {:>5.1} deg, first departure {departed}",
                d.index, d.mode, d.pushes, d.final_ori_deg
            );
        }
    }
    Ok(())
}

/// Resolves when SIGTERM or Ctrl-C arrives.
async fn terminated() {
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .expect("installing the SIGTERM handler");
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term.recv() => {}
    }
}

fn serve_policy(a: ServePolicyArgs, device: Device) -> anyhow::Result<()> {
    let token = pushgen_proto::token_from(a.token, a.token_file.as_deref())?;
    let tls = match (&a.tls_cert, &a.tls_key) {
        (Some(c), Some(k)) => {
            Some(pushgen_proto::TlsFiles::read(c, k).map_err(anyhow::Error::msg)?)
        }
        _ => None,
    };
    let segmentation = Segmentation {
        table_margin: a.table_margin_m,
        fingertip_margin: a.fingertip_margin_m,
    };
    segmentation.validate()?;
    let checkpoint = read_checkpoint(&a.checkpoint)?;
    let config = ServePolicyConfig {
        checkpoint,
        token,
        tls,
        device,
        max_batch: a.max_batch,
        camera: pushgen_sim::DepthCamera::default(),
        segmentation,
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let grpc = tokio::net::TcpListener::bind(&a.listen)
            .await
            .with_context(|| format!("listening on {}", a.listen))?;
        let metrics = match &a.metrics_listen {
            Some(addr) => Some(
                tokio::net::TcpListener::bind(addr)
                    .await
                    .with_context(|| format!("listening on {addr}"))?,
            ),
            None => None,
        };
        let bound = json!({
            "grpc": grpc.local_addr()?.to_string(),
            "metrics": metrics.as_ref().map(|m| m.local_addr().map(|a| a.to_string())).transpose()?,
        });
        println!("{bound}");
        tracing::info!(%bound, checkpoint = %a.checkpoint.display(), "serving the policy");
        pushgen_trainer::serve::run(grpc, metrics, config, terminated()).await?;
        tracing::info!("policy server stopped");
        Ok(())
    })
}

fn bench_policy(a: BenchPolicyArgs) -> anyhow::Result<()> {
    ensure!(
        a.seconds > 0.0 && a.seconds <= 3600.0,
        "--seconds must be in (0, 3600]"
    );
    ensure!(
        a.clients.iter().all(|&c| (1..=1024).contains(&c)),
        "--clients must be 1 to 1024 each"
    );
    let (token, tls) = a.client.token_and_tls()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let requests = pushgen_trainer::remote::bench_requests(a.input, 64);
    let mut rounds = Vec::new();
    for &clients in &a.clients {
        let report = rt.block_on(pushgen_trainer::remote::measure_load(
            &a.endpoint,
            &token,
            tls.clone(),
            clients,
            std::time::Duration::from_secs_f64(a.seconds),
            &requests,
        ))?;
        eprintln!(
            "{clients} clients: {:.0} calls/s, p50 {:.2} ms, p99 {:.2} ms, mean batch {:.1}",
            report.calls_per_s, report.p50_ms, report.p99_ms, report.mean_batch
        );
        rounds.push(report);
    }
    println!(
        "{}",
        json!({"endpoint": a.endpoint, "input": format!("{:?}", a.input), "rounds": rounds})
    );
    Ok(())
}

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap_or(Path::new("."))
        .to_path_buf()
}

fn bench_cmd(a: BenchArgs, device: Device) -> anyhow::Result<()> {
    let arch = match &a.arch {
        Some(l) => ArchConfig::parse(l).map_err(anyhow::Error::msg)?,
        None => ArchConfig::default(),
    }
    .build()?;
    let config = BenchConfig {
        batch: a.batch,
        steps: a.steps,
        rounds: if a.compare_python { 1 } else { a.rounds },
        ..BenchConfig::default()
    };
    if !a.compare_python {
        let r = bench(&arch, &config, device)?;
        if a.json {
            println!("{}", serde_json::to_string(&r)?);
        } else {
            print_bench("tch", &r);
        }
        return Ok(());
    }
    ensure!(
        device == Device::Cpu,
        "--compare-python compares CPU throughput: add --device cpu"
    );
    let python = a
        .python
        .clone()
        .unwrap_or_else(|| workspace_root().join(".venv/bin/python"));
    let script = workspace_root().join("trainer/python/bench_torch.py");
    let arch_file =
        std::env::temp_dir().join(format!("pushgen-bench-arch-{}.json", std::process::id()));
    std::fs::write(&arch_file, serde_json::to_vec(&arch)?)?;
    let (mut rust, mut py) = (Vec::new(), Vec::new());
    let mut last_rust = None;
    let mut last_py = serde_json::Value::Null;
    for _ in 0..a.rounds.max(1) {
        let r = bench(&arch, &config, device)?;
        rust.push(r.train_images_per_s);
        last_rust = Some(r);
        let out = pushgen_trainer::heap::with_inherited_heap_settings(
            &mut std::process::Command::new(&python),
        )
        .arg(&script)
        .arg("--arch")
        .arg(&arch_file)
        .args([
            "--batch",
            &a.batch.to_string(),
            "--steps",
            &a.steps.to_string(),
        ])
        .args(["--threads", &tch::get_num_threads().to_string()])
        .output()
        .with_context(|| format!("running {} {}", python.display(), script.display()))?;
        if !out.status.success() {
            bail!(
                "{} failed: {}",
                script.display(),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        last_py = serde_json::from_slice(&out.stdout)
            .with_context(|| format!("parsing the output of {}", script.display()))?;
        py.push(last_py["train_images_per_s"].as_f64().unwrap_or(f64::NAN));
    }
    let _ = std::fs::remove_file(&arch_file);
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (mr, mp) = (med(&mut rust.clone()), med(&mut py.clone()));
    let r = last_rust.context("no round ran")?;
    let report = json!({
        "train_images_per_s": mr,
        "python_train_images_per_s": mp,
        "ratio": mr / mp,
        "rust_rounds": rust,
        "python_rounds": py,
        "infer_ms_batch1": r.infer_ms_batch1,
        "python_infer_ms_batch1": last_py["infer_ms_batch1"],
        "batch": r.batch,
        "threads": r.threads,
        "torch_version": last_py["torch_version"],
        "architecture": r.architecture,
    });
    if a.json {
        println!("{report}");
    } else {
        println!(
            "train images/s: tch {mr:.1}, PyTorch {mp:.1}, ratio {:.3} (batch {}, {} threads, {} rounds interleaved)\n\
             batch-1 inference: tch {:.3} ms, PyTorch {} ms",
            mr / mp,
            r.batch,
            r.threads,
            rust.len(),
            r.infer_ms_batch1,
            last_py["infer_ms_batch1"]
        );
    }
    Ok(())
}

fn print_bench(label: &str, r: &BenchResult) {
    println!(
        "{label}: train {:.1} images/s (batch {}, {} threads, {}), batch-1 inference {:.3} ms (p90 {:.3}); {} parameters, {:.1} M MACs/image",
        r.train_images_per_s,
        r.batch,
        r.threads,
        r.device,
        r.infer_ms_batch1,
        r.infer_ms_batch1_p90,
        r.parameters,
        r.macs_per_image as f64 / 1e6
    );
}

fn gen_data(a: GenDataArgs) -> anyhow::Result<()> {
    let sizes = a
        .sizes
        .split(',')
        .map(|s| CuboidSize::parse_cm(s.trim()))
        .collect::<Result<Vec<_>, _>>()?;
    let spec = GenerateSpec {
        campaign_id: a.campaign,
        sizes,
        sequences: a.sequences,
        sequences_per_shard: a.sequences_per_shard,
        space: if a.coarse {
            coarse_space()
        } else {
            StateSpace::default()
        },
        samples: a.samples,
        expert_seed: 1,
        data_seed: a.seed,
        max_steps: a.max_steps,
    };
    let manifest = generate(&a.out, &spec, &mut |line| eprintln!("{line}"))?;
    let counts = manifest.dataset_counts();
    println!(
        "{} shards, {} pairs -> {}",
        counts.shards,
        counts.pairs,
        a.out.join(manifest_key(&manifest.campaign_id)).display()
    );
    Ok(())
}

fn parse_lr_schedule(name: &str) -> Result<LrSchedule, String> {
    LrSchedule::from_name(name).ok_or_else(|| format!("{name:?}: constant or cosine"))
}

fn parse_head(name: &str) -> Result<Head, String> {
    Head::from_name(name).ok_or_else(|| format!("{name:?}: regression or classification"))
}

fn train_cmd(a: TrainArgs, device: Device) -> anyhow::Result<()> {
    let mut spec: TrainJobSpec = serde_json::from_str(&a.spec).context("--spec")?;
    if let Some(v) = a.arch {
        spec.architecture = v;
    }
    if let Some(v) = a.steps {
        spec.steps = v;
    }
    if let Some(v) = a.batch {
        spec.batch_size = v;
    }
    if let Some(v) = a.lr {
        spec.learning_rate = v;
    }
    if let Some(v) = a.lr_schedule {
        spec.lr_schedule = v;
    }
    if let Some(v) = a.head {
        spec.head = v;
    }
    if let Some(v) = a.seed {
        spec.seed = v;
    }
    let source = Arc::new(DirShardSource::open(&a.data)?);
    let manifest = source.manifest_path().to_path_buf();
    let mut store = DirCheckpointStore::new(&a.checkpoints);
    let t0 = std::time::Instant::now();
    let outcome = run_train_job(&spec, source, &mut store, device, None, &mut |p| {
        if let Some(pt) = &p.loss_point {
            let validation = pt.validation.map_or("-".into(), |v| format!("{v:.4}"));
            eprintln!(
                "step {}/{} epoch {} loss {:.4} validation {validation} ({:.0} images/s)",
                p.step, p.total_steps, p.epoch, pt.train, p.images_per_s
            );
        }
        Control::Continue
    })?;
    let ck = outcome
        .checkpoint
        .as_ref()
        .context("no checkpoint was taken")?;
    let summary = json!({
        "step": outcome.step,
        "resumed_from": outcome.resumed_from,
        "train_loss": ck.meta.train_loss,
        "validation_loss": ck.meta.validation_loss,
        "images_per_s": outcome.images_per_s,
        "wall_s": t0.elapsed().as_secs_f64(),
        "dataset": outcome.dataset,
        "manifest": manifest,
        "checkpoint": store.dir().join(format!("{}.json", pushgen_artifacts::keys::checkpoint_stem(ck.meta.step))),
        "architecture": spec.architecture,
    });
    if a.json {
        println!("{summary}");
    } else {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    }
    Ok(())
}
