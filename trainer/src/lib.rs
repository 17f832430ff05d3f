//! The pushgen trainer: the paper's CNN push policy in tch (libtorch), trained from image/action
//! shards with Adam (the paper's push regression, or a classification head over the eight
//! actions), checkpointed as safetensors + JSON, and
//! evaluated in closed loop as a [`pushgen_sim::Policy`].
//!
//! This is the only crate of the workspace that links libtorch (`scripts/setup-torch.sh`
//! installs it). Entry points for the service: [`jobs::run_train_job`] and
//! [`jobs::run_learned_eval_job`]; for tools: [`train::train`], [`policy::evaluate_checkpoint`],
//! [`bench::bench`]; for a robot: [`serve::run`] (the policy server, `pushgen-trainer
//! serve-policy`) and [`remote::RemotePolicy`] (its client as a policy of the harness).

pub mod adam;
pub mod arch;
pub mod bench;
pub mod checkpoint;
pub mod data;
pub mod heap;
pub mod jobs;
pub mod model;
pub mod policy;
pub mod remote;
pub mod rollouts;
pub mod serve;
pub mod service;
pub mod train;

pub use arch::{ArchConfig, Architecture, Layer};
pub use checkpoint::{Checkpoint, CheckpointMeta, CheckpointStore, DirCheckpointStore};
pub use data::{DataConfig, DirShardSource, ShardInfo, ShardSource};
pub use model::{Normalisation, PushNet};
pub use policy::LearnedPolicy;
pub use train::{Control, Progress, TrainConfig, TrainError, TrainOutcome, train, train_from};
