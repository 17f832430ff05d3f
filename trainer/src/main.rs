//! `pushgen-trainer`: evaluate a checkpoint, benchmark the model (optionally side by side with
//! PyTorch from Python), generate expert data locally, and train locally from a directory of
//! shards. The service's `train` / `evaluate(learned)` jobs call the library's
//! `jobs::run_train_job` / `jobs::run_learned_eval_job`.

use anyhow::{Context, bail, ensure};
use clap::{Args, Parser, Subcommand, ValueEnum};
use pushgen_artifacts::keys::manifest_key;
use pushgen_proto::LrSchedule;
use pushgen_sim::CuboidSize;
use pushgen_sim::evaluation::EvalProtocol;
use pushgen_sim::failure::FailureMode;
use pushgen_sim::mdp::{ExpertPolicy, Solution, StateSpace};
use pushgen_trainer::arch::ArchConfig;
use pushgen_trainer::bench::{BenchConfig, BenchResult, bench};
use pushgen_trainer::jobs::{TrainJobSpec, run_learned_eval_job, run_train_job};
use pushgen_trainer::policy::diagnose_checkpoint;
use pushgen_trainer::rollouts::{GenerateSpec, coarse_space, generate};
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
    /// Build MDP experts and write expert rollouts into an artifact directory, laid out like a
    /// campaign's (shards + manifest.json under campaigns/ID/).
    GenData(GenDataArgs),
    /// Train from a campaign's shards (as `pushgen up` or `gen-data` write them), resuming from
    /// the checkpoint directory's latest checkpoint.
    Train(TrainArgs),
}

#[derive(Args)]
struct EvalArgs {
    /// The checkpoint's JSON metadata (its .safetensors beside it).
    #[arg(long, env = "PUSHGEN_CHECKPOINT")]
    checkpoint: PathBuf,
    /// Footprint in cm, e.g. 6x14.
    #[arg(long, env = "PUSHGEN_SIZE")]
    size: String,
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

#[derive(Args)]
struct FailuresArgs {
    #[command(flatten)]
    eval: EvalArgs,
    /// The MDP expert of the size (`expert.bin` of `pushgen expert build`, or a campaign's
    /// `experts/SIZE/expert.pge`): finds where the policy departed from it.
    #[arg(long, env = "PUSHGEN_EXPERT")]
    expert: Option<PathBuf>,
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
    /// Seed.
    #[arg(long, env = "PUSHGEN_SEED")]
    seed: Option<u64>,
    /// Print the outcome as one JSON object.
    #[arg(long, env = "PUSHGEN_JSON")]
    json: bool,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    // A service logs what it does; the one-shot commands only their warnings.
    let default_level = match cli.command {
        Command::Serve(_) => "info",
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
    /// The bearer token (or use --token-file).
    #[arg(long, env = "PUSHGEN_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// A file holding the bearer token.
    #[arg(long, env = "PUSHGEN_TOKEN_FILE")]
    token_file: Option<PathBuf>,
    /// PEM of a CA to trust for an https:// endpoint (a coordinator serving TLS).
    #[arg(long, env = "PUSHGEN_TLS_CA")]
    tls_ca: Option<PathBuf>,
    /// Name shown in logs and by the coordinator.
    #[arg(long, env = "PUSHGEN_TRAINER_NAME")]
    name: Option<String>,
    /// Seconds the current job may still run after SIGTERM before it is released.
    #[arg(long, env = "PUSHGEN_DRAIN_TIMEOUT_S", default_value_t = 30.0)]
    drain_timeout_s: f64,
}

fn serve(a: ServeArgs, device: Device) -> anyhow::Result<()> {
    let token = match (a.token, a.token_file) {
        (Some(t), _) => t,
        (None, Some(f)) => std::fs::read_to_string(&f)
            .with_context(|| format!("reading the token file {}", f.display()))?
            .trim()
            .to_string(),
        (None, None) => anyhow::bail!(
            "no token: pass --token or --token-file (or set PUSHGEN_TOKEN); `pushgen up` writes one under its --data directory"
        ),
    };
    let tls = match &a.tls_ca {
        Some(p) => Some(pushgen_proto::ClientTls {
            ca_pem: Some(std::fs::read(p).with_context(|| format!("reading {}", p.display()))?),
            domain: None,
        }),
        None => None,
    };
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

/// The checkpoint, size and protocol of `pushgen-trainer eval`-style arguments.
fn eval_inputs(a: &EvalArgs) -> anyhow::Result<(Checkpoint, CuboidSize, EvalProtocol)> {
    let size = CuboidSize::parse_cm(&a.size)?;
    ensure!(
        (1..=100_000).contains(&a.trials),
        "--trials must be between 1 and 100000, got {}",
        a.trials
    );
    ensure!(
        (1..=1000).contains(&a.push_budget),
        "--push-budget must be between 1 and 1000"
    );
    let ck = Checkpoint::read(&a.checkpoint)
        .with_context(|| format!("loading the checkpoint {}", a.checkpoint.display()))?;
    let protocol = EvalProtocol {
        trials: a.trials,
        seed: a.seed,
        push_budget: a.push_budget,
        ..EvalProtocol::default()
    };
    Ok((ck, size, protocol))
}

fn eval(a: EvalArgs) -> anyhow::Result<()> {
    let (ck, size, protocol) = eval_inputs(&a)?;
    let s = run_learned_eval_job(&ck, size, &protocol)?;
    if a.json {
        println!("{}", s.to_json());
    } else {
        println!("{}", s.table_row());
    }
    Ok(())
}

fn failures(a: FailuresArgs) -> anyhow::Result<()> {
    let (ck, size, protocol) = eval_inputs(&a.eval)?;
    let expert = match &a.expert {
        Some(path) => {
            let bytes =
                std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
            let solution = Solution::from_bytes(&bytes)
                .with_context(|| format!("reading the expert {}", path.display()))?;
            let built = solution.params.cuboid.size;
            ensure!(
                (built.long - size.long).abs() < 1e-9 && (built.short - size.short).abs() < 1e-9,
                "{} is the expert of a {built} cm cuboid, not {size} cm",
                path.display()
            );
            Some(ExpertPolicy::new(Arc::new(solution)))
        }
        None => None,
    };
    let before = tch::get_num_threads();
    tch::set_num_threads(1);
    let diagnoses = diagnose_checkpoint(&ck, size, expert.as_ref(), &protocol);
    tch::set_num_threads(before);
    let diagnoses = diagnoses?;
    let mut by_mode = serde_json::Map::new();
    for mode in FailureMode::ALL {
        let n = diagnoses.iter().filter(|d| d.mode == mode).count();
        by_mode.insert(mode.name().to_string(), n.into());
    }
    if a.eval.json {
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
        let out = std::process::Command::new(&python)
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
    if let Some(v) = a.seed {
        spec.seed = v;
    }
    let source = Arc::new(DirShardSource::open(&a.data)?);
    let manifest = source.manifest_path().to_path_buf();
    let mut store = DirCheckpointStore::new(&a.checkpoints);
    let t0 = std::time::Instant::now();
    let outcome = run_train_job(&spec, source, &mut store, device, &mut |p| {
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
