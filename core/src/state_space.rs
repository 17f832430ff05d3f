//! The MDP's discretisation and its index arithmetic.
//!
//! State: the fingertip's position relative to the cuboid's centre, in world axes, on a square
//! grid of `cell` metres over `[x_min, x_max) x [y_min, y_max)`, and the cuboid's orientation
//! `ori` in `ori_bins` equal bins over [0, 180). The bins are aligned with the goal region
//! (75 and 105 degrees are bin edges), so "the state is a goal state" and "the cuboid is in the
//! goal region" are the same statement. A position outside the grid is clamped to the nearest
//! boundary cell. The campaign spec sizes its `transitions` jobs with [`StateSpace::len`]; the
//! expert (`pushgen_sim::mdp`) looks states up with [`StateSpace::discretise`].

use crate::geometry::{GOAL_MAX_DEG, GOAL_MIN_DEG, Vec2, normalize_ori_deg};
use serde::{Deserialize, Serialize};

/// A parameter out of range: which one, and what is allowed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid {name}: {message}")]
pub struct InvalidParameter {
    /// Parameter name.
    pub name: &'static str,
    /// What is wrong and what is allowed.
    pub message: String,
}

impl InvalidParameter {
    /// An error about parameter `name`.
    pub fn new(name: &'static str, message: impl Into<String>) -> Self {
        Self {
            name,
            message: message.into(),
        }
    }
}

/// The discretisation of the MDP.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StateSpace {
    /// Lower x bound of the relative fingertip position, m.
    pub x_min: f64,
    /// Upper x bound, m.
    pub x_max: f64,
    /// Lower y bound, m.
    pub y_min: f64,
    /// Upper y bound, m.
    pub y_max: f64,
    /// Grid cell side, m.
    pub cell: f64,
    /// Orientation bins over [0, 180) degrees (a multiple of 12, so 75 and 105 are bin edges).
    pub ori_bins: usize,
}

impl Default for StateSpace {
    /// 1 cm cells over +-32 cm and 5-degree bins: every start of the evaluation protocol (the
    /// fingertip up to 20 cm from the surface of cuboids up to 18 cm long) lies inside.
    fn default() -> Self {
        Self {
            x_min: -0.32,
            x_max: 0.32,
            y_min: -0.32,
            y_max: 0.32,
            cell: 0.01,
            ori_bins: 36,
        }
    }
}

impl StateSpace {
    /// Checks the fields.
    pub fn validate(&self) -> Result<(), InvalidParameter> {
        let bad = |name, message: String| Err(InvalidParameter::new(name, message));
        if !(self.cell >= 0.002 && self.cell <= 0.05) {
            return bad(
                "cell",
                format!("{} m is outside [0.002, 0.05] m", self.cell),
            );
        }
        if !(self.x_max > self.x_min && self.y_max > self.y_min) {
            return bad("bounds", "each max must exceed its min".into());
        }
        if self.x_max - self.x_min > 2.0 || self.y_max - self.y_min > 2.0 {
            return bad("bounds", "the grid may span at most 2 m".into());
        }
        if self.nx() == 0 || self.ny() == 0 {
            return bad(
                "bounds",
                format!("each side must span at least one {} m cell", self.cell),
            );
        }
        if self.ori_bins == 0 || !self.ori_bins.is_multiple_of(12) || self.ori_bins > 360 {
            return bad(
                "ori_bins",
                format!("{} must be a multiple of 12 in [12, 360]", self.ori_bins),
            );
        }
        Ok(())
    }
    /// Cells along x.
    pub fn nx(&self) -> usize {
        libm::round((self.x_max - self.x_min) / self.cell) as usize
    }
    /// Cells along y.
    pub fn ny(&self) -> usize {
        libm::round((self.y_max - self.y_min) / self.cell) as usize
    }
    /// Number of states.
    pub fn len(&self) -> usize {
        self.nx() * self.ny() * self.ori_bins
    }
    /// Whether the space is empty (never, once validated).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Width of an orientation bin, degrees.
    pub fn bin_deg(&self) -> f64 {
        180.0 / self.ori_bins as f64
    }
    /// State index of grid cell (ix, iy) and bin io.
    pub fn index(&self, ix: usize, iy: usize, io: usize) -> usize {
        (io * self.ny() + iy) * self.nx() + ix
    }
    /// Grid cell and bin of a state index.
    pub fn coords(&self, s: usize) -> (usize, usize, usize) {
        let (nx, ny) = (self.nx(), self.ny());
        (s % nx, (s / nx) % ny, s / (nx * ny))
    }
    /// The state of a relative fingertip position and orientation, and whether it was clamped.
    pub fn discretise(&self, rel: Vec2, ori_deg: f64) -> (usize, bool) {
        let fx = libm::floor((rel.x - self.x_min) / self.cell);
        let fy = libm::floor((rel.y - self.y_min) / self.cell);
        let (nx, ny) = (self.nx() as f64, self.ny() as f64);
        let clamped = fx < 0.0 || fy < 0.0 || fx >= nx || fy >= ny;
        let ix = fx.clamp(0.0, nx - 1.0) as usize;
        let iy = fy.clamp(0.0, ny - 1.0) as usize;
        let io = ((normalize_ori_deg(ori_deg) / self.bin_deg()) as usize).min(self.ori_bins - 1);
        (self.index(ix, iy, io), clamped)
    }
    /// Whether orientation bin `io` lies inside the goal region.
    pub fn is_goal_bin(&self, io: usize) -> bool {
        let lo = io as f64 * self.bin_deg();
        lo >= GOAL_MIN_DEG - 1e-9 && lo + self.bin_deg() <= GOAL_MAX_DEG + 1e-9
    }
    /// Whether state `s` is a goal (terminal) state.
    pub fn is_goal(&self, s: usize) -> bool {
        self.is_goal_bin(self.coords(s).2)
    }
    /// The continuous point of cell `s` at fractions `(fx, fy, fo)` in [0, 1) of its extent:
    /// relative fingertip position (m) and orientation (degrees). (0.5, 0.5, 0.5) is the centre.
    pub fn point_in_cell(&self, s: usize, fx: f64, fy: f64, fo: f64) -> (Vec2, f64) {
        let (ix, iy, io) = self.coords(s);
        let x = self.x_min + (ix as f64 + fx) * self.cell;
        let y = self.y_min + (iy as f64 + fy) * self.cell;
        let o = (io as f64 + fo) * self.bin_deg();
        (Vec2::new(x, y), o)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_space_has_the_documented_size_and_goal_bins() {
        let s = StateSpace::default();
        s.validate().unwrap();
        assert_eq!((s.nx(), s.ny(), s.ori_bins), (64, 64, 36));
        assert_eq!(s.len(), 147_456);
        // 5-degree bins: 75..80, ..., 100..105 are the six goal bins (15..=20).
        let goal: Vec<usize> = (0..s.ori_bins).filter(|&io| s.is_goal_bin(io)).collect();
        assert_eq!(goal, (15..=20).collect::<Vec<_>>());
    }

    #[test]
    fn index_and_coords_are_inverse_and_discretise_clamps() {
        let s = StateSpace::default();
        for idx in [0, 1, 63, 64, 4095, 4096, 147_455] {
            let (ix, iy, io) = s.coords(idx);
            assert_eq!(s.index(ix, iy, io), idx);
        }
        // The cell holding (0.005, -0.015) at 77 degrees: ix 32, iy 30, bin 15.
        assert_eq!(
            s.discretise(Vec2::new(0.005, -0.015), 77.0),
            (s.index(32, 30, 15), false)
        );
        // Far outside: clamped to the corner cell, orientation wrapped by the half turn.
        assert_eq!(
            s.discretise(Vec2::new(5.0, -5.0), 182.0),
            (s.index(63, 0, 0), true)
        );
        let (p, o) = s.point_in_cell(s.index(32, 30, 15), 0.5, 0.5, 0.5);
        assert!((p.x - 0.005).abs() < 1e-12 && (p.y + 0.015).abs() < 1e-12);
        assert!((o - 77.5).abs() < 1e-12);
    }

    #[test]
    fn validation_names_the_bad_parameter() {
        let bins = StateSpace {
            ori_bins: 30,
            ..StateSpace::default()
        };
        assert_eq!(bins.validate().unwrap_err().name, "ori_bins");
        let cell = StateSpace {
            cell: 0.001,
            ..StateSpace::default()
        };
        assert_eq!(cell.validate().unwrap_err().name, "cell");
        let tiny = StateSpace {
            x_max: -0.316,
            ..StateSpace::default()
        };
        assert_eq!(tiny.validate().unwrap_err().name, "bounds");
    }
}
