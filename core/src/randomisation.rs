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
    /// Factor of the object's mass, in [0.25, 4] (this and the next field are written out only
    /// when randomised, so earlier specs keep their bytes).
    #[serde(skip_serializing_if = "is_unit_range")]
    pub mass: [f64; 2],
    /// The largest shift of the centre of mass along each axis (the long one and across it),
    /// as a fraction of the half-side, in [0, 0.8]: each sequence's shifts are drawn
    /// uniformly in [-s, s] (0: a uniform object).
    #[serde(skip_serializing_if = "is_zero")]
    pub centre_of_mass_shift: f64,
}

fn is_unit_range(range: &[f64; 2]) -> bool {
    *range == [1.0, 1.0]
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// The factors [`Randomisation::sensor_noise`] may range over.
pub const SENSOR_NOISE_BOUNDS: [f64; 2] = [0.0, 3.0];
/// The factors [`Randomisation::table_friction`] and [`Randomisation::fingertip_friction`] may
/// range over (`pushgen_sim`'s tests check that they keep the default cuboid's coefficients
/// inside the simulator's supported range).
pub const FRICTION_FACTOR_BOUNDS: [f64; 2] = [0.1, 3.0];
/// The factors [`Randomisation::mass`] may range over.
pub const MASS_FACTOR_BOUNDS: [f64; 2] = [0.25, 4.0];
/// The largest [`Randomisation::centre_of_mass_shift`] (the simulator's own limit keeps the
/// centre of mass inside the object).
pub const MAX_CENTRE_OF_MASS_SHIFT: f64 = 0.8;

/// A range out of its bounds: the field and what is allowed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct RandomisationError {
    /// `sensor_noise`, `table_friction`, `fingertip_friction`, `mass` or
    /// `centre_of_mass_shift`.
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
        mass: [1.0, 1.0],
        centre_of_mass_shift: 0.0,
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
            ("mass", self.mass, MASS_FACTOR_BOUNDS),
        ] {
            if !(lo.is_finite() && hi.is_finite() && min <= lo && lo <= hi && hi <= max) {
                return Err(RandomisationError {
                    field,
                    message: format!("[{lo}, {hi}] must be an ordered range inside [{min}, {max}]"),
                });
            }
        }
        let s = self.centre_of_mass_shift;
        if !(s.is_finite() && (0.0..=MAX_CENTRE_OF_MASS_SHIFT).contains(&s)) {
            return Err(RandomisationError {
                field: "centre_of_mass_shift",
                message: format!("{s} must lie in [0, {MAX_CENTRE_OF_MASS_SHIFT}]"),
            });
        }
        Ok(())
    }

    /// Whether the mass or the centre of mass is randomised (the spec feature
    /// `randomise-mass`: a worker that knows only the sensor and friction ranges must not
    /// run such rollouts).
    pub fn randomises_mass(&self) -> bool {
        self.mass != Self::NONE.mass || self.centre_of_mass_shift != 0.0
    }

    /// A short description for reports: `"sensor noise x0-1.5, table friction x0.7-1.3,
    /// fingertip friction x0.7-1.3"`, followed by `", mass x0.5-2, centre of mass shifted up
    /// to 0.3 of the half-sides"` only where those are randomised (so the descriptions of
    /// earlier campaigns are unchanged).
    pub fn describe(&self) -> String {
        let range = |[lo, hi]: [f64; 2]| {
            if lo == hi {
                format!("x{lo}")
            } else {
                format!("x{lo}-{hi}")
            }
        };
        let mut described = format!(
            "sensor noise {}, table friction {}, fingertip friction {}",
            range(self.sensor_noise),
            range(self.table_friction),
            range(self.fingertip_friction)
        );
        if self.randomises_mass() {
            described += &format!(
                ", mass {}, centre of mass shifted up to {} of the half-sides",
                range(self.mass),
                self.centre_of_mass_shift
            );
        }
        described
    }

    /// [`Randomisation::describe`] without the sensor, for what sees no camera (a robust
    /// expert's transition table): `"table friction x0.7-1.3, fingertip friction x1, mass x1,
    /// centre of mass shifted up to 0.5 of the half-sides"`.
    pub fn describe_physics(&self) -> String {
        let described = self.describe();
        // `describe` always starts with the sensor.
        match described.split_once(", ") {
            Some((_sensor, physics)) => physics.to_string(),
            None => described,
        }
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
        assert_eq!(
            bad(Randomisation {
                mass: [0.1, 1.0],
                ..n
            }),
            "mass"
        );
        for shift in [-0.1, 0.9, f64::INFINITY] {
            assert_eq!(
                bad(Randomisation {
                    centre_of_mass_shift: shift,
                    ..n
                }),
                "centre_of_mass_shift"
            );
        }
        let heavy = Randomisation {
            mass: [0.5, 2.0],
            centre_of_mass_shift: 0.3,
            ..n
        };
        assert!(heavy.validate().is_ok() && heavy.randomises_mass());
        assert!(!n.randomises_mass());
        assert_eq!(
            heavy.describe(),
            "sensor noise x0, table friction x1, fingertip friction x1, mass x0.5-2, \
             centre of mass shifted up to 0.3 of the half-sides"
        );
    }
}
