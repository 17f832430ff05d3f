//! The pushing world of pushgen: a fingertip pushing a cuboid on a table (rapier3d), the
//! paper's push actions, collision-free fingertip navigation, a simulated depth camera (and the
//! way back from a real sensor's point cloud to its image), and a quasi-static reference model
//! to check the physics against.
//!
//! A pure library: no async, no files, no network. Every result is a deterministic function of
//! its inputs (and of an explicit seed where randomness is involved).

pub mod actions;
pub mod baseline;
pub mod camera;
#[cfg(feature = "cli")]
pub mod cli;
pub mod evaluation;
pub mod failure;
pub mod geometry;
pub mod mdp;
pub mod navigation;
pub mod point_cloud;
pub mod policy;
pub mod quasi_static;
/// The ranges of domain randomisation and their bounds (`pushgen_core`'s, re-exported).
pub use pushgen_core::randomisation;
pub mod rollout;
pub mod spheroid;
pub mod workload;
pub mod world;

pub use actions::PushAction;
pub use camera::{DepthCamera, Observation, Renderer};
pub use geometry::{Body, CuboidSize, Footprint, Pose2, Shape, Vec2};
pub use navigation::{Navigator, Path};
pub use policy::{Policy, PolicyError, PolicyStep};
pub use world::{
    CuboidParams, PhysicsParams, PhysicsPerturbation, PushOutcome, PushWorld, SceneState, SimError,
};
