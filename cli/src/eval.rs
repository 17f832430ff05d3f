//! `pushgen eval`: closed-loop evaluation of the baseline or an MDP expert on one object size,
//! printed as a row of the paper's Table I (or one JSON object).

use crate::expert;
use anyhow::Context;
use clap::{Args, ValueEnum};
use pushgen_sim::baseline::BaselinePolicy;
use pushgen_sim::cli::PhysicsArgs;
use pushgen_sim::evaluation::{EvalProtocol, evaluate_in};
use pushgen_sim::mdp::ExpertPolicy;
use pushgen_sim::{Body, CuboidSize, DepthCamera, Shape};
use std::path::PathBuf;
use std::sync::Arc;

#[derive(Clone, Copy, ValueEnum)]
pub enum PolicyKind {
    /// The paper's scripted baseline (85% push point, A* navigation, perpendicular pushes).
    Baseline,
    /// An MDP expert built by `pushgen expert build` (needs --expert DIR).
    Expert,
}

#[derive(Args)]
pub struct EvalArgs {
    /// Which policy to evaluate.
    #[arg(long, env = "PUSHGEN_POLICY", value_enum)]
    policy: PolicyKind,
    /// Footprint in cm, e.g. 6x14.
    #[arg(long, env = "PUSHGEN_SIZE")]
    size: String,
    /// The pushed object: cuboid, ellipsoid or capsule.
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
    /// Directory of the expert (from `pushgen expert build`).
    #[arg(long, env = "PUSHGEN_EXPERT")]
    expert: Option<PathBuf>,
    #[command(flatten)]
    physics: PhysicsArgs,
    /// Print one JSON object.
    #[arg(long, env = "PUSHGEN_JSON")]
    json: bool,
}

pub fn run(a: EvalArgs) -> anyhow::Result<()> {
    let body = Body::new(a.shape, CuboidSize::parse_cm(&a.size)?);
    anyhow::ensure!(
        (1..=100_000).contains(&a.trials),
        "--trials must be between 1 and 100000, got {}",
        a.trials
    );
    anyhow::ensure!(
        (1..=1000).contains(&a.push_budget),
        "--push-budget must be between 1 and 1000"
    );
    let world = a.physics.world(body)?;
    let worlds = a.physics.trial_worlds(&world, DepthCamera::default())?;
    let protocol = EvalProtocol {
        trials: a.trials,
        seed: a.seed,
        push_budget: a.push_budget,
        ..EvalProtocol::default()
    };
    let summary = match a.policy {
        PolicyKind::Baseline => evaluate_in(&worlds, || BaselinePolicy::new(body), &protocol),
        PolicyKind::Expert => {
            let dir = a
                .expert
                .as_ref()
                .context("--policy expert needs --expert DIR (from `pushgen expert build`)")?;
            let sol = Arc::new(expert::load(dir, body)?);
            evaluate_in(&worlds, || ExpertPolicy::new(sol.clone()), &protocol)
        }
    };
    if a.json {
        let mut json = summary.to_json();
        a.physics.describe_in(&mut json);
        println!("{json}");
    } else {
        println!("{}", summary.table_row());
    }
    Ok(())
}
