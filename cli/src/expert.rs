//! `pushgen expert build`: learn the transition table of one cuboid size in simulation, solve
//! the MDP, and write both to a directory (`transitions.bin`, `expert.bin`, `expert.json`).

use anyhow::Context;
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use pushgen_sim::mdp::{self, PushCost, Solution, SolveParams, StateSpace, TransitionParams};
use pushgen_sim::{Body, CuboidParams, CuboidSize, PhysicsParams, Shape};
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Subcommand)]
pub enum ExpertCommand {
    /// Sample transitions for one size, run value iteration, write the expert.
    Build(BuildArgs),
}

#[derive(Args)]
pub struct BuildArgs {
    /// Footprint in cm, e.g. 6x14.
    #[arg(long, env = "PUSHGEN_SIZE")]
    size: String,
    /// The pushed object: cuboid, ellipsoid or capsule.
    #[arg(long, env = "PUSHGEN_SHAPE", default_value_t = Shape::Cuboid)]
    shape: Shape,
    /// Output directory (created if missing).
    #[arg(long, env = "PUSHGEN_OUT")]
    out: PathBuf,
    /// Continuous samples per (state, action).
    #[arg(long, env = "PUSHGEN_SAMPLES", default_value_t = 4)]
    samples: usize,
    /// Grid cell side, cm.
    #[arg(long, env = "PUSHGEN_CELL_CM", default_value_t = 1.0)]
    cell_cm: f64,
    /// Half width of the grid of relative fingertip positions, cm.
    #[arg(long, env = "PUSHGEN_HALF_EXTENT_CM", default_value_t = 32.0)]
    half_extent_cm: f64,
    /// Orientation bins over [0, 180) degrees (a multiple of 12).
    #[arg(long, env = "PUSHGEN_ORI_BINS", default_value_t = 36)]
    ori_bins: usize,
    /// What a push costs in value iteration: the paper's -1 per push, or -1 per 3 cm of
    /// fingertip travel.
    #[arg(long, env = "PUSHGEN_COST", value_enum, default_value_t = CostArg::PerPush)]
    cost: CostArg,
    /// Discount factor of value iteration, in (0, 1).
    #[arg(long, env = "PUSHGEN_DISCOUNT", default_value_t = mdp::DISCOUNT)]
    discount: f64,
    /// Seed of the transition samples.
    #[arg(long, env = "PUSHGEN_SEED", default_value_t = 1)]
    seed: u64,
    /// A robust expert: each transition sample is pushed under physics drawn from these
    /// ranges, written as a `[rollouts.randomise]` table on one line without `sensor_noise`
    /// (e.g. `centre_of_mass_shift = 0.5`); more `--samples` then cover the ranges better.
    #[arg(long, env = "PUSHGEN_RANDOMISE", value_parser = pushgen_sim::cli::parse_randomisation)]
    randomise: Option<pushgen_sim::evaluation::Randomisation>,
    /// Worker threads (default: all cores).
    #[arg(long, env = "PUSHGEN_THREADS")]
    threads: Option<usize>,
    /// Print the summary as one JSON object.
    #[arg(long, env = "PUSHGEN_JSON")]
    json: bool,
}

/// `--cost` values.
#[derive(Clone, Copy, clap::ValueEnum)]
enum CostArg {
    PerPush,
    PerTravel,
}

pub fn run(cmd: ExpertCommand) -> anyhow::Result<()> {
    match cmd {
        ExpertCommand::Build(a) => build(a),
    }
}

fn build(a: BuildArgs) -> anyhow::Result<()> {
    let size = CuboidSize::parse_cm(&a.size)?;
    let body = Body::new(a.shape, size);
    let h = a.half_extent_cm / 100.0;
    let params = TransitionParams {
        cuboid: CuboidParams::of(body),
        physics: PhysicsParams::default(),
        space: StateSpace {
            x_min: -h,
            x_max: h,
            y_min: -h,
            y_max: h,
            cell: a.cell_cm / 100.0,
            ori_bins: a.ori_bins,
        },
        samples: a.samples,
        seed: a.seed,
        randomisation: a.randomise.unwrap_or_default(),
    };
    params.validate()?;
    let solve = SolveParams {
        cost: match a.cost {
            CostArg::PerPush => PushCost::PerPush,
            CostArg::PerTravel => PushCost::PerTravel,
        },
        discount: a.discount,
        ..SolveParams::default()
    };
    solve.validate()?;
    if let Some(t) = a.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global()
            .context("setting the thread count")?;
    }
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create output directory {}", a.out.display()))?;
    let n = params.space.len();
    let bar = ProgressBar::new(n as u64).with_style(
        ProgressStyle::with_template(
            "sampling {bar:40} {pos}/{len} states  {elapsed_precise} (eta {eta})",
        )
        .expect("valid template"),
    );
    let t0 = Instant::now();
    let table = mdp::estimate_transitions(&params, 0..n, &|k| bar.inc(k))?;
    bar.finish_and_clear();
    let sampling_s = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let solution = mdp::value_iteration(&table, &solve)?;
    let solve_s = t1.elapsed().as_secs_f64();
    write(&a.out.join("transitions.bin"), &table.to_bytes())?;
    write(&a.out.join("expert.bin"), &solution.to_bytes())?;
    let summary = json!({
        "size_cm": [size.cm().0, size.cm().1],
        "shape": a.shape.name(),
        "states": n,
        "samples_per_state_action": a.samples,
        "cell_m": params.space.cell,
        "ori_bins": params.space.ori_bins,
        "cost": solve.cost,
        "discount": solve.discount,
        "transitions": table.next.len(),
        "sampling_s": sampling_s,
        "value_iteration_s": solve_s,
        "sweeps": solution.sweeps,
        "residual": solution.residual,
        "threads": rayon::current_num_threads(),
        "out": a.out.display().to_string(),
    });
    write(
        &a.out.join("expert.json"),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    if a.json {
        println!("{summary}");
    } else {
        println!(
            "expert for {body} cm: {n} states, {} transitions; sampling {sampling_s:.1} s, value iteration {solve_s:.1} s ({} sweeps) -> {}",
            table.next.len(),
            solution.sweeps,
            a.out.display()
        );
    }
    Ok(())
}

fn write(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("cannot write {}", path.display()))
}

/// Loads the expert in `dir` and checks it was built for `body` (shape and size).
pub fn load(dir: &Path, body: Body) -> anyhow::Result<Solution> {
    let size = body.size;
    let path = dir.join("expert.bin");
    let bytes = std::fs::read(&path).with_context(|| {
        format!(
            "cannot read {}: build one with `pushgen expert build --size {size} --shape {} --out {}`",
            path.display(),
            body.shape,
            dir.display()
        )
    })?;
    let sol =
        Solution::from_bytes(&bytes).with_context(|| format!("reading {}", path.display()))?;
    let built = sol.params.cuboid.body();
    anyhow::ensure!(
        sol.is_for(body),
        "the expert in {} was built for a {} cm {}, not a {size} cm {}",
        dir.display(),
        built.size,
        built.shape,
        body.shape
    );
    Ok(sol)
}
