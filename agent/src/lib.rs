//! `pushgen-agent`: the loop every job runner shares (the sim worker in `pushgen-worker`, the
//! trainer in `pushgen-trainer`): register with the coordinator, lease jobs of the kinds it
//! runs, heartbeat while a job runs (reporting its progress, and stopping it when its lease
//! is gone), complete or fail it, and on shutdown stop leasing, let the current job finish
//! within a drain timeout and release it after that.
//!
//! - [`client`]: the [`CoordinatorClient`] trait the loop talks through, and
//!   [`GrpcCoordinator`], the real one over gRPC; tests drive the loop in-process with a fake.
//! - [`job`]: what a runner implements ([`JobExecutor`]) and what a job sees
//!   ([`JobContext`]), its [`JobOutcome`] or [`JobError`], wire-to-artifacts conversions.
//! - [`lease_loop`]: [`run_agent`] (connect, then the loop) and [`run_agent_with`] (the loop
//!   on any client).

pub mod client;
pub mod job;
pub mod lease_loop;

pub use client::{Connection, CoordinatorClient, GrpcCoordinator, Rpc};
pub use job::{
    JobContext, JobError, JobExecutor, JobOutcome, from_proto_ref, split_of, to_proto_ref,
};
pub use lease_loop::{
    AgentConfig, AgentError, AgentStats, process_cpu_ms, run_agent, run_agent_with,
};
