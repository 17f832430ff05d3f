//! `pushgen eval`: closed-loop evaluation of the baseline or an MDP expert on one object size,
//! printed as a row of the paper's Table I (or one JSON object).

use crate::expert;
use anyhow::Context;
use clap::{Args, ValueEnum};
use pushgen_sim::baseline::BaselinePolicy;
use pushgen_sim::evaluation::{EvalProtocol, evaluate};
use pushgen_sim::mdp::ExpertPolicy;
use pushgen_sim::{
    Body, CuboidParams, CuboidSize, PhysicsParams, PhysicsPerturbation, PushWorld, Shape,
};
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
    /// Multiplies the table-cuboid friction coefficient (robustness: off the training world).
    #[arg(long, env = "PUSHGEN_MU_TABLE_SCALE", default_value_t = 1.0)]
    mu_table_scale: f64,
    /// Multiplies the fingertip-cuboid friction coefficient.
    #[arg(long, env = "PUSHGEN_MU_FINGER_SCALE", default_value_t = 1.0)]
    mu_finger_scale: f64,
    /// Multiplies the cuboid's mass.
    #[arg(long, env = "PUSHGEN_MASS_SCALE", default_value_t = 1.0)]
    mass_scale: f64,
    /// Shifts the centre of mass along the long axis and across it, as fractions of the
    /// half-sides, each in [-0.8, 0.8] (e.g. `0.5,0`: halfway to one end).
    #[arg(long, env = "PUSHGEN_COM_SHIFT", allow_hyphen_values = true, default_value = "0,0",
          value_parser = pushgen_sim::world::parse_com_shift)]
    com_shift: [f64; 2],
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
    let scale = PhysicsPerturbation {
        mu_table: a.mu_table_scale,
        mu_finger: a.mu_finger_scale,
        mass: a.mass_scale,
        com_shift: a.com_shift,
    };
    let world = PushWorld::new(
        CuboidParams::of(body).perturbed(&scale)?,
        PhysicsParams::default(),
    )?;
    let protocol = EvalProtocol {
        trials: a.trials,
        seed: a.seed,
        push_budget: a.push_budget,
        ..EvalProtocol::default()
    };
    let summary = match a.policy {
        PolicyKind::Baseline => evaluate(&world, || BaselinePolicy::new(body), &protocol),
        PolicyKind::Expert => {
            let dir = a
                .expert
                .as_ref()
                .context("--policy expert needs --expert DIR (from `pushgen expert build`)")?;
            let sol = Arc::new(expert::load(dir, body)?);
            evaluate(&world, || ExpertPolicy::new(sol.clone()), &protocol)
        }
    };
    if a.json {
        let mut json = summary.to_json();
        if !scale.is_none() {
            json["physics_scale"] = serde_json::to_value(scale)?;
        }
        println!("{json}");
    } else {
        println!("{}", summary.table_row());
    }
    Ok(())
}
