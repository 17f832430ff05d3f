//! `pushgen bench ...`: system-level throughput figures, printed as one JSON object.
//!
//! Each figure is the median over repeated timed runs of the same workload the criterion
//! benches use (`pushgen_sim::workload`), on one thread.

use clap::{Args, Subcommand};
use pushgen_sim::workload;
use serde_json::json;
use std::hint::black_box;
use std::time::{Duration, Instant};

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Pushes and observations per second of the pushing world, single thread.
    Sim(SimBenchArgs),
    /// Jobs per second through a loopback coordinator (runs `pushgen-coordinator bench`;
    /// `pushgen bench coordinator --help` lists its flags: --backend sqlite|postgres,
    /// --workers 64, --jobs N, --json).
    #[command(disable_help_flag = true)]
    Coordinator(CoordinatorBenchArgs),
    /// Load test of a coordinator process: many heartbeating workers and watchers for a fixed
    /// time (runs `pushgen-coordinator load`; `pushgen bench load --help` lists its flags:
    /// --backend sqlite|postgres, --workers 1000, --watchers 50, --duration-s 60, --json).
    #[command(disable_help_flag = true)]
    Load(CoordinatorBenchArgs),
}

#[derive(Args)]
pub struct CoordinatorBenchArgs {
    /// Flags for `pushgen-coordinator bench` (or `load`).
    #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
    args: Vec<String>,
}

#[derive(Args)]
pub struct SimBenchArgs {
    /// Timed runs per figure; the median is reported.
    #[arg(long, env = "PUSHGEN_BENCH_REPEATS", default_value_t = 7)]
    repeats: usize,
    /// Approximate length of one timed run, seconds.
    #[arg(long, env = "PUSHGEN_BENCH_RUN_SECONDS", default_value_t = 0.5)]
    run_seconds: f64,
    /// Print one JSON object (the only output format; kept for symmetry with other commands).
    #[arg(long, env = "PUSHGEN_JSON")]
    json: bool,
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Sim(a) => sim(a),
        BenchCommand::Coordinator(a) => coordinator("bench", a),
        BenchCommand::Load(a) => coordinator("load", a),
    }
}

/// Runs the coordinator binary's own `subcommand` (`bench` or `load`) with the same flags, so
/// both commands measure one thing in one place.
fn coordinator(subcommand: &str, a: CoordinatorBenchArgs) -> anyhow::Result<()> {
    let program = crate::launcher::binary("pushgen-coordinator");
    let status = std::process::Command::new(&program)
        .arg(subcommand)
        .args(&a.args)
        .status()
        .map_err(|e| {
            anyhow::anyhow!(
                "running {}: {e}; build it with `cargo build --release`",
                program.display()
            )
        })?;
    anyhow::ensure!(
        status.success(),
        "pushgen-coordinator {subcommand} failed ({status})"
    );
    Ok(())
}

/// Runs `op` in timed batches and returns the median rate in operations per second.
fn median_rate(repeats: usize, run_seconds: f64, mut op: impl FnMut()) -> f64 {
    // Calibrate a batch size that takes about `run_seconds`.
    let mut batch = 1u64;
    loop {
        let t = Instant::now();
        for _ in 0..batch {
            op();
        }
        let e = t.elapsed();
        if e >= Duration::from_secs_f64(run_seconds / 4.0) {
            batch = ((batch as f64) * run_seconds / e.as_secs_f64()).max(1.0) as u64;
            break;
        }
        batch *= 4;
    }
    let mut rates: Vec<f64> = (0..repeats.max(1))
        .map(|_| {
            let t = Instant::now();
            for _ in 0..batch {
                op();
            }
            batch as f64 / t.elapsed().as_secs_f64()
        })
        .collect();
    rates.sort_by(f64::total_cmp);
    rates[rates.len() / 2]
}

fn sim(a: SimBenchArgs) -> anyhow::Result<()> {
    let _ = a.json;
    let world = workload::world();
    let (scene, d) = workload::contact_push();
    let sample = world.push(&scene, d)?;
    anyhow::ensure!(sample.contact, "the contact workload must touch the cuboid");
    let contact = median_rate(a.repeats, a.run_seconds, || {
        black_box(world.push(black_box(&scene), black_box(d)).unwrap());
    });
    let (miss_scene, miss_d) = workload::miss_push();
    anyhow::ensure!(world.push(&miss_scene, miss_d)?.fast_path);
    let miss = median_rate(a.repeats, a.run_seconds, || {
        black_box(
            world
                .push(black_box(&miss_scene), black_box(miss_d))
                .unwrap(),
        );
    });
    let (mut renderer, obs_scene, mut obs) = workload::observation();
    let observations = median_rate(a.repeats, a.run_seconds, || {
        renderer.observe_into(black_box(&obs_scene), None, &mut obs);
        black_box(&obs);
    });
    let v = json!({
        "contact_pushes_per_s": contact.round(),
        "miss_pushes_per_s": miss.round(),
        "observations_per_s": observations.round(),
        "contact_push_steps": sample.steps,
        "observation_points": obs.point_count(),
        "repeats": a.repeats,
        "threads": 1,
        "build": if cfg!(debug_assertions) { "debug" } else { "release" },
    });
    println!("{v}");
    Ok(())
}
