//! The learned policy: the CNN maps the observation to the push, behind the same
//! [`Policy`] trait as the expert and the baseline; its closed-loop evaluation with
//! `pushgen_sim::evaluation::evaluate` and the diagnosis of its failed trials with
//! `pushgen_sim::failure`.

use crate::checkpoint::{Checkpoint, CheckpointError};
use crate::model::PushNet;
use pushgen_sim::evaluation::{EvalProtocol, EvalSummary, Randomisation, TrialWorlds, evaluate_in};
use pushgen_sim::failure::{TrialDiagnosis, diagnose_failures};
use pushgen_sim::mdp::ExpertPolicy;
use pushgen_sim::{
    Body, CuboidParams, DepthCamera, Observation, PhysicsParams, Policy, PolicyError, PolicyStep,
    PushWorld, SceneState, SimError, Vec2,
};
use std::sync::Arc;
use tch::Device;

/// The CNN as a push policy: needs the observation; pushes from where the fingertip is by the
/// network's output displacement.
#[derive(Debug)]
pub struct LearnedPolicy {
    net: PushNet,
}

impl LearnedPolicy {
    /// The policy of a network.
    pub fn new(net: PushNet) -> Self {
        Self { net }
    }

    /// The policy of a checkpoint's model, on the CPU.
    pub fn from_checkpoint(checkpoint: &Checkpoint) -> Result<Self, CheckpointError> {
        Ok(Self::new(checkpoint.model(Device::Cpu)?))
    }

    /// The network.
    pub fn net(&self) -> &PushNet {
        &self.net
    }
}

impl Policy for LearnedPolicy {
    fn name(&self) -> &str {
        "learned"
    }
    fn needs_observation(&self) -> bool {
        true
    }
    fn act(
        &mut self,
        observation: Option<&Observation>,
        _scene: &SceneState,
    ) -> Result<PolicyStep, PolicyError> {
        let cannot = |reason: String| PolicyError::CannotAct {
            policy: "learned".into(),
            reason,
        };
        let obs = observation.ok_or_else(|| cannot("no observation was rendered".into()))?;
        let push = self
            .net
            .predict(&obs.data, 1)
            .map_err(|e| cannot(e.to_string()))?[0];
        let push = Vec2::new(push[0] as f64, push[1] as f64);
        if !(push.x.is_finite() && push.y.is_finite()) {
            return Err(cannot(format!("the network output {push:?}")));
        }
        Ok(PolicyStep::push(push))
    }
}

/// Why a learned-policy evaluation could not run.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// The checkpoint could not be turned into a model.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// The cuboid or physics is invalid.
    #[error(transparent)]
    Sim(#[from] SimError),
}

/// The world of `cuboid` and a maker of the checkpoint's policy, one per trial (each trial
/// gets its own copy of the network on the CPU). The model is built once here, so that a bad
/// checkpoint fails here rather than inside a trial.
fn world_and_policies(
    checkpoint: &Checkpoint,
    cuboid: CuboidParams,
) -> Result<(PushWorld, impl Fn() -> LearnedPolicy + Sync), EvalError> {
    let world = PushWorld::new(cuboid, PhysicsParams::default())?;
    LearnedPolicy::from_checkpoint(checkpoint)?;
    let shared = Arc::new(checkpoint.clone());
    let make = move || {
        LearnedPolicy::from_checkpoint(&shared).expect("the checkpoint built a model a moment ago")
    };
    Ok((world, make))
}

/// Evaluates the checkpoint's policy on `cuboid` (`CuboidParams::new(size)` for the training
/// world) with the closed-loop harness: trials run in parallel on rayon's pool, each with
/// its own copy of the network on the CPU. Set libtorch's intra-op threads to 1 first
/// (`tch::set_num_threads(1)`) so the two pools do not oversubscribe the cores.
pub fn evaluate_checkpoint(
    checkpoint: &Checkpoint,
    cuboid: CuboidParams,
    protocol: &EvalProtocol,
) -> Result<EvalSummary, EvalError> {
    evaluate_checkpoint_in(
        checkpoint,
        cuboid,
        &DepthCamera::default(),
        &Randomisation::NONE,
        protocol,
    )
}

/// [`evaluate_checkpoint`] with the observations rendered by `camera` (a noisy sensor, for
/// example, its noise drawn per trial) and each trial's physics and sensor noise drawn from
/// `randomisation`, as `pushgen_sim::evaluation::TrialWorlds` says.
pub fn evaluate_checkpoint_in(
    checkpoint: &Checkpoint,
    cuboid: CuboidParams,
    camera: &DepthCamera,
    randomisation: &Randomisation,
    protocol: &EvalProtocol,
) -> Result<EvalSummary, EvalError> {
    let (world, make) = world_and_policies(checkpoint, cuboid)?;
    let worlds = TrialWorlds::randomised(&world, *camera, *randomisation)?;
    Ok(evaluate_in(&worlds, make, protocol))
}

/// Every failed trial of `protocol` on `body`, diagnosed
/// ([`pushgen_sim::failure::diagnose_failures`]): how it ended and, with the expert of that
/// size, where the checkpoint's policy first departed from it. Set libtorch's intra-op threads
/// to 1 first, as for [`evaluate_checkpoint`].
pub fn diagnose_checkpoint(
    checkpoint: &Checkpoint,
    body: Body,
    expert: Option<&ExpertPolicy>,
    protocol: &EvalProtocol,
) -> Result<Vec<TrialDiagnosis>, EvalError> {
    let (world, make) = world_and_policies(checkpoint, CuboidParams::of(body))?;
    Ok(diagnose_failures(&world, make, expert, protocol))
}
