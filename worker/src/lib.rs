//! The pushgen worker: the simulation jobs, run by `pushgen-agent`'s lease loop.
//!
//! - [`jobs`]: the simulation jobs (`transitions`, `solve`, `rollouts`, `evaluate` of the
//!   baseline and the expert, `report`), pure functions of the spec and the job's parameters
//!   that read their inputs from and write their outputs to the artifact store.
//! - [`seeds`]: the transition parameters of a size (the rollout and evaluation protocols
//!   are `pushgen_proto::CampaignSpec`'s, which the trainer shares).

pub mod jobs;
pub mod seeds;

pub use jobs::SimExecutor;
