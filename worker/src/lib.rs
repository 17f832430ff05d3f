//! The pushgen worker. Two halves:
//!
//! - [`agent`]: the generic agent loop every job runner shares (the worker here, the trainer
//!   in `pushgen-trainer`): register with the coordinator, lease jobs of the kinds it runs,
//!   heartbeat while a job runs (and stop it when its lease is gone), complete or fail it,
//!   and on shutdown stop leasing and finish the current job.
//! - [`jobs`]: the simulation jobs (`transitions`, `solve`, `rollouts`, `evaluate` of the
//!   baseline and the expert, `report`), pure functions of the spec and the job's parameters
//!   (see [`seeds`]) that read their inputs from and write their outputs to the artifact store.

pub mod agent;
pub mod jobs;
pub mod seeds;

pub use agent::{
    AgentConfig, AgentStats, JobContext, JobError, JobExecutor, JobOutcome, run_agent,
};
pub use jobs::SimExecutor;
