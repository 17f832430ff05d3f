//! The trainer's two job kinds as library calls, for the lease loop of the service (which
//! leases the job, turns its input artifacts into a [`ShardSource`] and its checkpoint
//! prefix into a [`CheckpointStore`], and stops the job through the progress callback when
//! its lease is lost):
//!
//! - `train`: [`run_train_job`] trains per a [`TrainJobSpec`] and resumes from the store's
//!   latest checkpoint (a retried or re-leased job continues where the last one stopped);
//! - `evaluate(learned, size)`: [`run_learned_eval_job`] runs the closed-loop harness on a
//!   checkpoint and returns the summary (`EvalSummary::to_json` gives the JSON of `pushgen eval`).

use crate::adam::AdamConfig;
use crate::arch::ArchConfig;
use crate::checkpoint::{Checkpoint, CheckpointStore, LossPoint};
use crate::data::{DataConfig, ShardSource};
use crate::policy::{EvalError, evaluate_checkpoint_in};
use crate::train::{Control, Progress, TrainConfig, TrainError, TrainOutcome, train_from};
use pushgen_proto::{Head, LrSchedule};
use pushgen_sim::evaluation::{EvalProtocol, EvalSummary, Randomisation};
use pushgen_sim::{CuboidParams, DepthCamera};
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use tch::Device;

/// The parameters of a `train` job (every field has a default, so `{}` is a valid spec).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainJobSpec {
    /// The CNN, `C1,C2,C3,C4/K1,K2,K3,K4/HIDDEN` (see [`ArchConfig::parse`]).
    pub architecture: String,
    /// Optimiser steps.
    pub steps: u64,
    /// Records per batch.
    pub batch_size: usize,
    /// Adam's learning rate.
    pub learning_rate: f64,
    /// How the learning rate changes over the steps.
    pub lr_schedule: LrSchedule,
    /// What the network outputs and is trained to match.
    pub head: Head,
    /// Steps between checkpoints.
    pub checkpoint_every: u64,
    /// Steps between validations.
    pub validate_every: u64,
    /// Fraction of sequences held out.
    pub validation_fraction: f64,
    /// Records in the shuffle buffer.
    pub shuffle_buffer: usize,
    /// Seed of the weights, the split and the shuffle (derive it from the campaign seed and
    /// the job key).
    pub seed: u64,
    /// The step of the parent checkpoint a DAgger round starts from (0: fresh weights);
    /// `steps` counts from it.
    pub first_step: u64,
}

impl Default for TrainJobSpec {
    fn default() -> Self {
        let data = DataConfig::default();
        Self {
            architecture: ArchConfig::default().label(),
            steps: 3000,
            batch_size: data.batch_size,
            learning_rate: AdamConfig::default().lr,
            lr_schedule: LrSchedule::Constant,
            head: Head::Regression,
            checkpoint_every: 500,
            validate_every: 250,
            validation_fraction: data.validation_fraction,
            shuffle_buffer: data.shuffle_buffer,
            seed: 1,
            first_step: 0,
        }
    }
}

impl TrainJobSpec {
    /// The training configuration it means.
    pub fn config(&self) -> Result<TrainConfig, TrainError> {
        let arch = ArchConfig::parse(&self.architecture)
            .map_err(TrainError::Config)?
            .build_for(self.head)
            .map_err(|e| TrainError::Config(e.to_string()))?;
        let config = TrainConfig {
            architecture: arch,
            adam: AdamConfig {
                lr: self.learning_rate,
                ..AdamConfig::default()
            },
            data: DataConfig {
                batch_size: self.batch_size,
                validation_fraction: self.validation_fraction,
                shuffle_buffer: self.shuffle_buffer,
                seed: self.seed,
                ..DataConfig::default()
            },
            total_steps: self.first_step + self.steps,
            lr_schedule: self.lr_schedule,
            checkpoint_every: self.checkpoint_every,
            validate_every: self.validate_every,
            init_seed: self.seed,
            first_step: self.first_step,
        };
        config.validate()?;
        Ok(config)
    }
}

/// Runs a `train` job: trains on `shards`, checkpointing into `checkpoints` and resuming
/// from its latest checkpoint; with no checkpoint yet, a DAgger round's job starts from
/// `parent` (its previous round's chosen checkpoint, at `spec.first_step`). `progress`
/// returning [`Control::Stop`] (lease lost, shutdown) ends the job without another checkpoint.
pub fn run_train_job(
    spec: &TrainJobSpec,
    shards: Arc<dyn ShardSource>,
    checkpoints: &mut dyn CheckpointStore,
    device: Device,
    parent: Option<&Checkpoint>,
    progress: &mut dyn FnMut(&Progress) -> Control,
) -> Result<TrainOutcome, TrainError> {
    let config = spec.config()?;
    train_from(&config, shards, checkpoints, device, parent, progress)
}

/// Which of a training run's checkpoints its learned policy is evaluated with: of the steps
/// `checkpoints` names, the one whose validation loss on the loss curve `curve` (the last
/// checkpoint's, which records every validation of the run) is lowest, ties to the later
/// step; the last checkpoint when none of their steps was validated (no validation split, or
/// checkpoints between validations). Over the paper preset's 14 measured checkpoints the
/// validation loss ranked closed-loop success almost exactly (BENCHMARKS.md, "Which
/// checkpoint a campaign evaluates"), and, unlike the last step, it does not pick a
/// checkpoint at an unlucky swing of a constant learning rate.
pub fn select_checkpoint(checkpoints: &[u64], curve: &[LossPoint]) -> Option<u64> {
    let validated = checkpoints.iter().filter_map(|&step| {
        curve
            .iter()
            .find(|p| p.step == step)
            .and_then(|p| p.validation)
            .filter(|v| v.is_finite())
            .map(|v| (step, v))
    });
    let best = validated.fold(None, |best: Option<(u64, f64)>, (step, v)| match best {
        Some((s, b)) if b < v || (b == v && s > step) => Some((s, b)),
        _ => Some((step, v)),
    });
    best.map(|(step, _)| step)
        .or_else(|| checkpoints.iter().copied().max())
}

/// Runs an `evaluate(learned, size)` job: `trials` seeded trials of the checkpoint's policy
/// on `cuboid`, seen by `camera`, each trial's conditions drawn from `randomisation`
/// (libtorch single-threaded per trial; trials in parallel on rayon's pool).
pub fn run_learned_eval_job(
    checkpoint: &Checkpoint,
    cuboid: CuboidParams,
    camera: &DepthCamera,
    randomisation: &Randomisation,
    protocol: &EvalProtocol,
) -> Result<EvalSummary, EvalError> {
    let before = tch::get_num_threads();
    tch::set_num_threads(1);
    let out = evaluate_checkpoint_in(checkpoint, cuboid, camera, randomisation, protocol);
    tch::set_num_threads(before);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_checkpoint_of_lowest_validation_loss_is_selected() {
        let point = |step, validation| LossPoint {
            step,
            train: 1.0,
            validation,
        };
        let curve = [
            point(250, Some(0.5)),
            point(500, Some(0.3)),
            point(750, Some(0.2)),
            point(1000, Some(0.31)),
            point(1250, Some(0.3)),
        ];
        // 750 has the lowest loss but is no checkpoint; 500 and 1250 tie: the later wins.
        assert_eq!(select_checkpoint(&[500, 1000, 1250], &curve), Some(1250));
        assert_eq!(select_checkpoint(&[500, 1000], &curve), Some(500));
        // A step that was never validated is not a candidate...
        assert_eq!(select_checkpoint(&[500, 1100], &curve), Some(500));
        // ...and with no validated checkpoint at all, the last one is evaluated.
        let unvalidated = [point(500, None), point(1000, None)];
        assert_eq!(select_checkpoint(&[500, 1000], &unvalidated), Some(1000));
        assert_eq!(select_checkpoint(&[50, 100], &curve), Some(100));
        assert_eq!(select_checkpoint(&[], &curve), None);
        let nan = [point(500, Some(f64::NAN)), point(1000, Some(0.4))];
        assert_eq!(select_checkpoint(&[500, 1000], &nan), Some(1000));
    }

    #[test]
    fn empty_spec_is_the_default_and_valid() {
        let spec: TrainJobSpec = serde_json::from_str("{}").unwrap();
        assert_eq!(spec, TrainJobSpec::default());
        spec.config().unwrap();
        let bad: Result<TrainJobSpec, _> = serde_json::from_str(r#"{"stepz": 3}"#);
        assert!(bad.is_err());
    }
}
