//! The command-line flags of the world an evaluation runs in, shared by `pushgen eval` and
//! `pushgen-trainer eval` (feature `cli`): the object's physics moved off the training world
//! by fixed factors and a fixed centre-of-mass shift, and per-trial randomisation drawn from
//! ranges written as the spec's `[rollouts.randomise]` table.

use crate::camera::DepthCamera;
use crate::evaluation::TrialWorlds;
use crate::geometry::Body;
use crate::world::{CuboidParams, PhysicsParams, PhysicsPerturbation, PushWorld, SimError};
use pushgen_core::Randomisation;

/// The physics of an evaluation's trials: fixed factors and shift for every trial, and
/// optionally ranges each trial draws its own from (on top of the fixed ones).
#[derive(clap::Args, Debug, Clone)]
pub struct PhysicsArgs {
    /// Multiplies the table-object friction coefficient (robustness: off the training world).
    #[arg(long, env = "PUSHGEN_MU_TABLE_SCALE", default_value_t = 1.0)]
    pub mu_table_scale: f64,
    /// Multiplies the fingertip-object friction coefficient.
    #[arg(long, env = "PUSHGEN_MU_FINGER_SCALE", default_value_t = 1.0)]
    pub mu_finger_scale: f64,
    /// Multiplies the object's mass.
    #[arg(long, env = "PUSHGEN_MASS_SCALE", default_value_t = 1.0)]
    pub mass_scale: f64,
    /// Shifts the centre of mass along the long axis and across it, as fractions of the
    /// half-sides, each in [-0.8, 0.8] (e.g. `0.5,0`: halfway to one end).
    #[arg(long, env = "PUSHGEN_COM_SHIFT", allow_hyphen_values = true, default_value = "0,0",
          value_parser = crate::world::parse_com_shift)]
    pub com_shift: [f64; 2],
    /// Draws each trial's physics (and, for the learned policy, its sensor noise) from these
    /// ranges, written as the campaign spec's `[rollouts.randomise]` table on one line, e.g.
    /// `table_friction = [0.7, 1.3], mass = [0.5, 2.0], centre_of_mass_shift = 0.5`. Trial
    /// `i` draws what sequence `i` of a data set so randomised draws; the draws multiply (and
    /// the shift adds to) the fixed flags above.
    #[arg(long, env = "PUSHGEN_RANDOMISE", value_parser = parse_randomisation)]
    pub randomise: Option<Randomisation>,
}

impl PhysicsArgs {
    /// The fixed factors and shift.
    pub fn perturbation(&self) -> PhysicsPerturbation {
        PhysicsPerturbation {
            mu_table: self.mu_table_scale,
            mu_finger: self.mu_finger_scale,
            mass: self.mass_scale,
            com_shift: self.com_shift,
        }
    }

    /// The per-trial ranges ([`Randomisation::NONE`] without `--randomise`).
    pub fn randomisation(&self) -> Randomisation {
        self.randomise.unwrap_or(Randomisation::NONE)
    }

    /// `body`'s object with the fixed factors and shift applied.
    ///
    /// # Errors
    ///
    /// A factor or shift outside the supported range.
    pub fn cuboid(&self, body: Body) -> Result<CuboidParams, SimError> {
        CuboidParams::of(body).perturbed(&self.perturbation())
    }

    /// The nominal world of `body`'s trials: its object with the fixed factors and shift.
    ///
    /// # Errors
    ///
    /// As [`PhysicsArgs::cuboid`].
    pub fn world(&self, body: Body) -> Result<PushWorld, SimError> {
        PushWorld::new(self.cuboid(body)?, PhysicsParams::default())
    }

    /// The trials' worlds: `world` (from [`PhysicsArgs::world`]) seen by `camera`, each
    /// trial's conditions drawn from the ranges.
    ///
    /// # Errors
    ///
    /// A range that could draw a condition the simulator does not support for this object.
    pub fn trial_worlds<'a>(
        &self,
        world: &'a PushWorld,
        camera: DepthCamera,
    ) -> Result<TrialWorlds<'a>, SimError> {
        TrialWorlds::randomised(world, camera, self.randomisation())
    }

    /// Adds to an evaluation's JSON object what its trials ran under, each only where it is
    /// not the training world: `physics_perturbation` (the fixed factors and shift) and
    /// `randomisation` (the per-trial ranges).
    pub fn describe_in(&self, json: &mut serde_json::Value) {
        let perturbation = self.perturbation();
        if !perturbation.is_none() {
            json["physics_perturbation"] =
                serde_json::to_value(perturbation).expect("plain numbers serialise");
        }
        let randomisation = self.randomisation();
        if !randomisation.is_none() {
            json["randomisation"] =
                serde_json::to_value(randomisation).expect("plain numbers serialise");
        }
    }
}

/// Parses `--randomise`: the fields of a `[rollouts.randomise]` table on one line (TOML, comma
/// separated, braces optional), checked against their bounds.
pub fn parse_randomisation(text: &str) -> Result<Randomisation, String> {
    #[derive(serde::Deserialize)]
    struct Line {
        randomise: Randomisation,
    }
    let inner = text.trim();
    let inner = inner
        .strip_prefix('{')
        .and_then(|t| t.strip_suffix('}'))
        .unwrap_or(inner);
    let line: Line = toml::from_str(&format!("randomise = {{ {inner} }}")).map_err(|e| {
        format!(
            "{text:?} is not a [rollouts.randomise] table on one line \
             (e.g. `table_friction = [0.7, 1.3], centre_of_mass_shift = 0.5`): {}",
            e.message()
        )
    })?;
    line.randomise.validate().map_err(|e| e.to_string())?;
    Ok(line.randomise)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn randomise_reads_the_specs_table_on_one_line() {
        let r =
            parse_randomisation("table_friction = [0.7, 1.3], centre_of_mass_shift = 0.5").unwrap();
        assert_eq!(r.table_friction, [0.7, 1.3]);
        assert_eq!(r.centre_of_mass_shift, 0.5);
        assert_eq!(r.mass, Randomisation::NONE.mass);
        assert_eq!(
            parse_randomisation("{ mass = [0.5, 2.0] }").unwrap().mass,
            [0.5, 2.0]
        );
    }

    #[test]
    fn randomise_refuses_unknown_fields_and_ranges_out_of_bounds() {
        let unknown = parse_randomisation("friction = [0.7, 1.3]").unwrap_err();
        assert!(unknown.contains("friction"), "{unknown}");
        let out = parse_randomisation("mass = [0.1, 2.0]").unwrap_err();
        assert!(out.contains("mass") && out.contains("[0.25, 4]"), "{out}");
        let garbled = parse_randomisation("mass = [0.5,").unwrap_err();
        assert!(garbled.contains("[rollouts.randomise]"), "{garbled}");
    }
}
