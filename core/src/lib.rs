//! pushgen's shared vocabulary, with no physics, no async and no I/O: what every crate must
//! agree on, from the simulator to the gRPC contract and the coordinator.
//!
//! - [`cost`]: how the MDP expert is charged for a push (per push or per travel);
//! - [`geometry`]: planar vectors, cuboid sizes (metres in code, `6x14` cm at the edges), the
//!   orientation convention and the goal region;
//! - [`state_space`]: the MDP's discretisation (cells and orientation bins) and its index
//!   arithmetic, which the spec, the coordinator's job ranges and the expert share;
//! - [`protocol`]: the parameters of a closed-loop evaluation (trials, seed, push budget, start
//!   gaps);
//! - [`randomisation`]: the ranges of a data set's domain randomisation (sensor noise and
//!   friction per sequence);
//! - [`seeds`]: how every job's seed derives from the campaign seed and the job's key;
//! - [`keys`]: the campaign prefix of every storage key (the keys are `pushgen_artifacts::keys`).
//!
//! It exists so that `pushgen-proto` and the coordinator build without rapier3d or libtorch;
//! `pushgen-sim` re-exports these types where its own API uses them.

pub mod cost;
pub mod geometry;
pub mod keys;
pub mod protocol;
pub mod randomisation;
pub mod seeds;
pub mod state_space;

pub use cost::PushCost;
pub use geometry::{CuboidSize, GeometryError, Shape, Vec2, in_goal_region, normalize_ori_deg};
pub use protocol::EvalProtocol;
pub use randomisation::{Randomisation, RandomisationError};
pub use seeds::derive_seed;
pub use state_space::{InvalidParameter, StateSpace};
