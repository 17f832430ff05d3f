//! The standard benchmark workloads of the pushing world, shared by the criterion benches and
//! `pushgen bench sim` so both measure the same thing.

use crate::camera::{DepthCamera, Observation, Renderer};
use crate::geometry::{CuboidSize, Pose2, Vec2};
use crate::world::{CuboidParams, FINGERTIP_RADIUS, PhysicsParams, PushWorld, SceneState};

/// The benchmark cuboid: 6 x 14 cm with default physical parameters.
pub fn cuboid() -> CuboidParams {
    CuboidParams::new(CuboidSize {
        long: 0.14,
        short: 0.06,
    })
}

/// The benchmark world with default physics (60 Hz, 4 solver iterations).
pub fn world() -> PushWorld {
    PushWorld::new(cuboid(), PhysicsParams::default()).expect("default parameters are valid")
}

/// A contact push: 3 cm forward at 5 cm/s, 85% along the robot-facing long side, then settle.
pub fn contact_push() -> (SceneState, Vec2) {
    (
        SceneState {
            cuboid: Pose2::default(),
            fingertip: Vec2::new(0.049, -0.03 - FINGERTIP_RADIUS - 0.0005),
        },
        Vec2::new(0.0, 0.03),
    )
}

/// A push that misses: 3 cm sideways, 5 cm short of the cuboid.
pub fn miss_push() -> (SceneState, Vec2) {
    (
        SceneState {
            cuboid: Pose2::from_deg(0.0, 0.0, 30.0),
            fingertip: Vec2::new(-0.15, -0.12),
        },
        Vec2::new(0.03, 0.0),
    )
}

/// A renderer with the default camera and a scene with the fingertip beside the cuboid.
pub fn observation() -> (Renderer, SceneState, Observation) {
    let scene = SceneState {
        cuboid: Pose2::from_deg(0.01, 0.02, 30.0),
        fingertip: Vec2::new(0.0, -0.06),
    };
    let cam = DepthCamera::default();
    (
        Renderer::new(cam, cuboid()),
        scene,
        Observation::empty(cam.width, cam.height),
    )
}

/// A coarse MDP of the benchmark cuboid (2 cm cells over +-32 cm, 36 orientation bins: 36,864
/// states, 4 samples per state-action): a few seconds to build, used by the value-iteration
/// bench and by tests that need a real expert.
pub fn coarse_transition_params() -> crate::mdp::TransitionParams {
    crate::mdp::TransitionParams {
        cuboid: cuboid(),
        physics: PhysicsParams::default(),
        space: crate::mdp::StateSpace {
            x_min: -0.32,
            x_max: 0.32,
            y_min: -0.32,
            y_max: 0.32,
            cell: 0.02,
            ori_bins: 36,
        },
        samples: 4,
        seed: 1,
        randomisation: crate::evaluation::Randomisation::NONE,
    }
}
