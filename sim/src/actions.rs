//! The paper's eight push actions and the fingertip displacement each one means in a scene.

use crate::geometry::{Body, Vec2};
use crate::world::SceneState;
use serde::{Deserialize, Serialize};

/// One of the paper's push actions. Forward is +y (away from the robot), left is -x.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum PushAction {
    /// 1 cm forward.
    Forward1,
    /// 2 cm forward.
    Forward2,
    /// 3 cm forward.
    Forward3,
    /// 1 cm left.
    Left1,
    /// 2 cm left.
    Left2,
    /// 1 cm right.
    Right1,
    /// 2 cm right.
    Right2,
    /// 3 cm perpendicular to the cuboid side nearest the fingertip, toward the cuboid.
    Perpendicular3,
}

impl PushAction {
    /// All actions, in their stable index order (the order of Q-value columns).
    pub const ALL: [PushAction; 8] = [
        PushAction::Forward1,
        PushAction::Forward2,
        PushAction::Forward3,
        PushAction::Left1,
        PushAction::Left2,
        PushAction::Right1,
        PushAction::Right2,
        PushAction::Perpendicular3,
    ];

    /// Stable index in [`PushAction::ALL`].
    pub fn index(self) -> usize {
        PushAction::ALL.iter().position(|a| *a == self).unwrap()
    }

    /// Short name used in files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            PushAction::Forward1 => "forward1",
            PushAction::Forward2 => "forward2",
            PushAction::Forward3 => "forward3",
            PushAction::Left1 => "left1",
            PushAction::Left2 => "left2",
            PushAction::Right1 => "right1",
            PushAction::Right2 => "right2",
            PushAction::Perpendicular3 => "perpendicular3",
        }
    }

    /// Length of the fingertip displacement this action commands, m (the same in every scene).
    pub fn nominal_length(self) -> f64 {
        match self {
            PushAction::Forward1 | PushAction::Left1 | PushAction::Right1 => 0.01,
            PushAction::Forward2 | PushAction::Left2 | PushAction::Right2 => 0.02,
            PushAction::Forward3 | PushAction::Perpendicular3 => 0.03,
        }
    }

    /// The displacement of an action that is the same in every scene (all but
    /// [`PushAction::Perpendicular3`], which depends on the cuboid's pose), m.
    pub fn fixed_displacement(self) -> Option<Vec2> {
        match self {
            PushAction::Forward1 => Some(Vec2::new(0.0, 0.01)),
            PushAction::Forward2 => Some(Vec2::new(0.0, 0.02)),
            PushAction::Forward3 => Some(Vec2::new(0.0, 0.03)),
            PushAction::Left1 => Some(Vec2::new(-0.01, 0.0)),
            PushAction::Left2 => Some(Vec2::new(-0.02, 0.0)),
            PushAction::Right1 => Some(Vec2::new(0.01, 0.0)),
            PushAction::Right2 => Some(Vec2::new(0.02, 0.0)),
            PushAction::Perpendicular3 => None,
        }
    }

    /// The fingertip displacement this action commands in `scene` for the object `body` (a
    /// bare size is the cuboid), m. The perpendicular push goes against the outward normal of
    /// the surface nearest the fingertip ([`crate::geometry::Footprint::push_normal`]).
    pub fn displacement(self, body: impl Into<Body>, scene: &SceneState) -> Vec2 {
        self.fixed_displacement().unwrap_or_else(|| {
            body.into()
                .at(scene.cuboid)
                .push_normal(scene.fingertip)
                .scale(-0.03)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{CuboidSize, Pose2};

    #[test]
    fn perpendicular_points_into_the_nearest_side() {
        let size = CuboidSize::from_cm(6.0, 14.0).unwrap();
        let scene = SceneState {
            cuboid: Pose2::from_deg(0.0, 0.0, 90.0),
            fingertip: Vec2::new(-0.08, 0.02),
        };
        // Rotated 90 degrees, a long side faces -x: the push goes +x.
        let d = PushAction::Perpendicular3.displacement(size, &scene);
        assert!((d.x - 0.03).abs() < 1e-12 && d.y.abs() < 1e-12, "{d:?}");
        assert_eq!(PushAction::ALL.map(|a| a.index()), [0, 1, 2, 3, 4, 5, 6, 7]);
        for a in PushAction::ALL {
            let len = a.displacement(size, &scene).norm();
            assert!((len - a.nominal_length()).abs() < 1e-12, "{a:?}: {len}");
        }
    }
}
