//! Domain randomisation of a data set's expert rollouts: the ranges each sequence's sensor
//! noise and physics are drawn from. The spec (`[rollouts.randomise]`), its validation and
//! the rollouts (`pushgen_sim::rollout`, which draws from them and documents the streams)
//! share this one definition.

use serde::{Deserialize, Serialize};

/// The ranges a sequence's conditions are drawn from, each uniformly (a range `[a, a]` is the
/// fixed value `a`). Fields left out of a spec keep [`Randomisation::NONE`]'s.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Randomisation {
    /// Factor of the Kinect-like sensor noise (`pushgen_sim::camera::DepthNoise::scaled`): 0
    /// is a perfect sensor, 1 the Kinect's published figures; in [0, 3].
    pub sensor_noise: [f64; 2],
    /// Factor of the table-cuboid friction coefficient, in [0.1, 3].
    pub table_friction: [f64; 2],
    /// Factor of the fingertip-cuboid friction coefficient, in [0.1, 3].
    pub fingertip_friction: [f64; 2],
}

/// The factors [`Randomisation::sensor_noise`] may range over.
pub const SENSOR_NOISE_BOUNDS: [f64; 2] = [0.0, 3.0];
/// The factors [`Randomisation::table_friction`] and [`Randomisation::fingertip_friction`] may
/// range over (`pushgen_sim`'s tests check that they keep the default cuboid's coefficients
/// inside the simulator's supported range).
pub const FRICTION_FACTOR_BOUNDS: [f64; 2] = [0.1, 3.0];

/// A range out of its bounds: the field and what is allowed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct RandomisationError {
    /// `sensor_noise`, `table_friction` or `fingertip_friction`.
    pub field: &'static str,
    /// What is wrong and what is allowed.
    pub message: String,
}

impl Randomisation {
    /// No randomisation: a perfect sensor and the nominal physics for every sequence.
    pub const NONE: Randomisation = Randomisation {
        sensor_noise: [0.0, 0.0],
        table_friction: [1.0, 1.0],
        fingertip_friction: [1.0, 1.0],
    };

    /// Whether every sequence gets the perfect sensor and the nominal physics.
    pub fn is_none(&self) -> bool {
        *self == Self::NONE
    }

    /// Checks that each range is ordered and inside its bounds.
    pub fn validate(&self) -> Result<(), RandomisationError> {
        for (field, [lo, hi], [min, max]) in [
            ("sensor_noise", self.sensor_noise, SENSOR_NOISE_BOUNDS),
            (
                "table_friction",
                self.table_friction,
                FRICTION_FACTOR_BOUNDS,
            ),
            (
                "fingertip_friction",
                self.fingertip_friction,
                FRICTION_FACTOR_BOUNDS,
            ),
        ] {
            if !(lo.is_finite() && hi.is_finite() && min <= lo && lo <= hi && hi <= max) {
                return Err(RandomisationError {
                    field,
                    message: format!("[{lo}, {hi}] must be an ordered range inside [{min}, {max}]"),
                });
            }
        }
        Ok(())
    }

    /// A short description for reports: `"sensor noise x0-1.5, table friction x0.7-1.3,
    /// fingertip friction x0.7-1.3"`.
    pub fn describe(&self) -> String {
        let range = |[lo, hi]: [f64; 2]| {
            if lo == hi {
                format!("x{lo}")
            } else {
                format!("x{lo}-{hi}")
            }
        };
        format!(
            "sensor noise {}, table friction {}, fingertip friction {}",
            range(self.sensor_noise),
            range(self.table_friction),
            range(self.fingertip_friction)
        )
    }
}

impl Default for Randomisation {
    fn default() -> Self {
        Self::NONE
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn none_is_valid_and_ranges_out_of_order_or_bounds_name_their_field() {
        assert!(Randomisation::NONE.validate().is_ok());
        assert!(Randomisation::default().is_none());
        let bad = |r: Randomisation| r.validate().unwrap_err().field;
        let n = Randomisation::NONE;
        assert_eq!(
            bad(Randomisation {
                sensor_noise: [1.0, 0.5],
                ..n
            }),
            "sensor_noise"
        );
        assert_eq!(
            bad(Randomisation {
                table_friction: [0.05, 1.0],
                ..n
            }),
            "table_friction"
        );
        assert_eq!(
            bad(Randomisation {
                fingertip_friction: [1.0, f64::NAN],
                ..n
            }),
            "fingertip_friction"
        );
        assert_eq!(
            Randomisation {
                sensor_noise: [0.0, 1.5],
                table_friction: [0.7, 1.3],
                ..n
            }
            .describe(),
            "sensor noise x0-1.5, table friction x0.7-1.3, fingertip friction x1"
        );
    }
}
