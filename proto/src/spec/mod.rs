//! The campaign spec: what a campaign produces, read from TOML or a preset, validated field by
//! field (every error names the field and the allowed range), and converted to and from the
//! wire message `v1::CampaignSpec`.
//!
//! Sizes are written in TOML as the paper writes them, cm with the short side first
//! (`"6x14"`); on the wire and in code they are metres ([`CuboidSize`]).
//!
//! ```toml
//! name = "smoke"
//! seed = 1
//! training_sizes = ["6x14"]
//! novel_sizes = ["5x13"]
//! [mdp]
//! resolution_m = 0.02
//! bound_m = 0.24
//! ori_bins = 12
//! samples_per_state_action = 2
//! states_per_job = 1728
//! [rollouts]
//! sequences_per_size = 8
//! sequences_per_job = 4
//! max_steps = 30
//! [eval]
//! trials_per_size = 5
//! push_budget = 30
//! [train]            # absent: a data-only campaign
//! steps = 200
//! [dagger]           # absent: no DAgger rounds
//! rounds = 1
//! sequences_per_size = 8
//! sequences_per_job = 4
//! steps = 50
//! extra_sizes = ["6x20"]   # absent: DAgger rolls out on the training sizes only
//! ```
//!
//! Sections and fields left out take the defaults of [`MdpSpec::default`] etc.; unknown
//! fields are errors (a typo must not silently fall back to a default).

mod sections;

pub use sections::{
    CLASSIFICATION_VARIANT, DaggerSpec, EvalSpec, Head, LrSchedule, MAX_DAGGER_ROUNDS,
    MAX_TRAIN_STEPS, MdpSpec, PAPER_VARIANT, RolloutSpec, TrainSpec,
};

use crate::job::JobParams;
use crate::v1;
use pushgen_core::CuboidSize;
pub use pushgen_core::{PushCost, Randomisation, Shape};
use serde::{Deserialize, Serialize};
use std::fmt;

/// Most sizes per split.
pub const MAX_SIZES: usize = 32;
/// Most jobs a campaign may create.
pub const MAX_JOBS: usize = 100_000;

/// A spec that is not valid: which field, and what is allowed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct SpecError {
    /// The field, as a path (`mdp.resolution_m`, `training_sizes[2]`).
    pub field: String,
    /// What is wrong and what is allowed.
    pub message: String,
}

impl SpecError {
    /// An error about `field`.
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            message: message.into(),
        }
    }
}

/// The spec features a worker of this version understands ([`CampaignSpec::features`]):
/// `RegisterWorkerRequest::spec_features` declares them.
///
/// The order is part of the job store's format: a feature's index is its bit in the stores'
/// `spec_features` masks (`feature_mask`), so a new feature is appended, never inserted.
pub const SPEC_FEATURES: [&str; 8] = [
    "randomise",
    "shape",
    "dagger",
    "randomise-mass",
    "robust-expert",
    "randomised-eval",
    "dagger-extra-sizes",
    "per-travel-cost",
];

/// The mask of `names` over [`SPEC_FEATURES`]: bit `i` set where `SPEC_FEATURES[i]` is
/// named. Names this version does not know set no bit: no spec it decodes can use them.
pub fn feature_mask<S: AsRef<str>>(names: &[S]) -> u64 {
    SPEC_FEATURES
        .iter()
        .enumerate()
        .filter(|(_, f)| names.iter().any(|n| n.as_ref() == **f))
        .fold(0, |mask, (i, _)| mask | 1 << i)
}

/// The features of [`SPEC_FEATURES`] that the spec `p` uses: a worker must declare each to be
/// given its jobs. A nominal (empty) randomisation and the cuboid use none: a worker that
/// does not know them runs such jobs exactly as they are meant.
pub fn features_used(p: &v1::CampaignSpec) -> Vec<&'static str> {
    // A section left out, or one with only nominal ranges, randomises nothing.
    let ranges = |r: Option<&v1::Randomisation>| {
        r.map(randomisation_from_proto)
            .unwrap_or(Randomisation::NONE)
    };
    let mut used = vec![];
    let rollouts = ranges(p.rollouts.as_ref().and_then(|r| r.randomise.as_ref()));
    if !rollouts.is_none() {
        used.push("randomise");
    }
    if !(p.shape.is_empty() || p.shape == Shape::Cuboid.name()) {
        used.push("shape");
    }
    if p.dagger.is_some() {
        used.push("dagger");
    }
    if rollouts.randomises_mass() {
        used.push("randomise-mass");
    }
    if !ranges(p.mdp.as_ref().and_then(|m| m.randomise.as_ref())).is_none() {
        used.push("robust-expert");
    }
    if !ranges(p.eval.as_ref().and_then(|e| e.randomise.as_ref())).is_none() {
        used.push("randomised-eval");
    }
    if p.dagger.as_ref().is_some_and(|d| !d.extra_sizes.is_empty()) {
        used.push("dagger-extra-sizes");
    }
    // An older worker would solve every size's MDP with the paper's cost.
    if p.mdp
        .as_ref()
        .is_some_and(|m| !m.cost.is_empty() && m.cost != PushCost::PerPush.name())
    {
        used.push("per-travel-cost");
    }
    used
}

fn randomisation_to_proto(r: &Randomisation) -> v1::Randomisation {
    v1::Randomisation {
        sensor_noise_min: r.sensor_noise[0],
        sensor_noise_max: r.sensor_noise[1],
        table_friction_min: r.table_friction[0],
        table_friction_max: r.table_friction[1],
        fingertip_friction_min: r.fingertip_friction[0],
        fingertip_friction_max: r.fingertip_friction[1],
        mass_min: r.mass[0],
        mass_max: r.mass[1],
        centre_of_mass_shift: r.centre_of_mass_shift,
    }
}

fn randomisation_from_proto(r: &v1::Randomisation) -> Randomisation {
    Randomisation {
        sensor_noise: [r.sensor_noise_min, r.sensor_noise_max],
        table_friction: [r.table_friction_min, r.table_friction_max],
        fingertip_friction: [r.fingertip_friction_min, r.fingertip_friction_max],
        // A client that predates mass randomisation leaves both ends 0: the nominal mass.
        mass: if r.mass_min == 0.0 && r.mass_max == 0.0 {
            Randomisation::NONE.mass
        } else {
            [r.mass_min, r.mass_max]
        },
        centre_of_mass_shift: r.centre_of_mass_shift,
    }
}

/// What a campaign produces.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CampaignSpec {
    /// A name, 1 to 128 printable characters.
    pub name: String,
    /// The campaign seed.
    pub seed: u64,
    /// Training sizes (1 to 32, distinct), `"6x14"` in TOML.
    #[serde(with = "sizes_cm")]
    pub training_sizes: Vec<CuboidSize>,
    /// Novel sizes (0 to 32, distinct, none a training size).
    #[serde(with = "sizes_cm", default)]
    pub novel_sizes: Vec<CuboidSize>,
    /// The pushed object: the paper's cuboid (the default, left out of a written spec, so a
    /// cuboid campaign's spec and its sha256 are what they were before shapes), an ellipsoid
    /// or a capsule, on every size of the campaign.
    #[serde(default, skip_serializing_if = "Shape::is_cuboid")]
    pub shape: Shape,
    /// The MDP.
    #[serde(default)]
    pub mdp: MdpSpec,
    /// The rollouts.
    #[serde(default)]
    pub rollouts: RolloutSpec,
    /// The evaluation.
    #[serde(default)]
    pub eval: EvalSpec,
    /// Training; `None` is a data-only campaign.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub train: Option<TrainSpec>,
    /// DAgger rounds after the first training; `None` (left out of a written spec): the
    /// learned policy learns from the expert's rollouts only, as the paper's does.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dagger: Option<DaggerSpec>,
}

/// Errors reading a spec file or naming a preset.
#[derive(Debug, thiserror::Error)]
pub enum SpecReadError {
    /// The TOML does not parse into a spec.
    #[error("cannot read the campaign spec: {0}")]
    Toml(#[from] toml::de::Error),
    /// It parses but is not valid.
    #[error("invalid campaign spec: {0}")]
    Invalid(#[from] SpecError),
    /// No preset of that name.
    #[error("no preset named {0:?}: the presets are smoke, quick and paper")]
    UnknownPreset(String),
}

/// The preset names.
pub const PRESETS: [&str; 3] = ["smoke", "quick", "paper"];

fn sizes(list: &[&str]) -> Vec<CuboidSize> {
    list.iter()
        .map(|s| CuboidSize::parse_cm(s).expect("preset sizes are valid"))
        .collect()
}

impl CampaignSpec {
    /// The `smoke` preset: one training size (6x14) and one novel size (5x13), a coarse MDP
    /// (2 cm cells over +-24 cm, 12 bins of 15 degrees, 2 samples: 6,912 states in 4 jobs), 8
    /// sequences, 5 trials. The data-only campaign takes well under a minute on 2 cores.
    pub fn smoke() -> Self {
        Self {
            name: "smoke".into(),
            seed: 1,
            training_sizes: sizes(&["6x14"]),
            novel_sizes: sizes(&["5x13"]),
            shape: Shape::Cuboid,
            mdp: MdpSpec {
                resolution_m: 0.02,
                bound_m: 0.24,
                ori_bins: 12,
                samples_per_state_action: 2,
                states_per_job: 1728,
                randomise: None,
                cost: PushCost::PerPush,
            },
            rollouts: RolloutSpec {
                sequences_per_size: 8,
                sequences_per_job: 4,
                max_steps: 30,
                randomise: None,
            },
            eval: EvalSpec {
                trials_per_size: 5,
                push_budget: 30,
                randomise: None,
            },
            train: Some(TrainSpec {
                steps: 100,
                batch_size: 32,
                learning_rate: 1e-3,
                checkpoint_every: 50,
                validation_fraction: 0.1,
                threads: 0,
                lr_schedule: LrSchedule::Constant,
                head: Head::Regression,
            }),
            dagger: None,
        }
    }

    /// The `quick` preset: three training sizes, two novel ones, the default 1 cm MDP, 100
    /// sequences per size, 20 trials: a few minutes.
    pub fn quick() -> Self {
        Self {
            name: "quick".into(),
            seed: 1,
            training_sizes: sizes(&["4x10", "6x14", "8x18"]),
            novel_sizes: sizes(&["5x13", "7x20"]),
            shape: Shape::Cuboid,
            mdp: MdpSpec::default(),
            rollouts: RolloutSpec {
                sequences_per_size: 100,
                sequences_per_job: 25,
                max_steps: 50,
                randomise: None,
            },
            eval: EvalSpec {
                trials_per_size: 20,
                push_budget: 50,
                randomise: None,
            },
            // ~19k images of batch 32 (batches of 64 make libtorch's largest activations too
            // big for glibc's heap, and every step pays their page faults: BENCHMARKS.md,
            // "Training time"), the rate annealed by a cosine.
            train: Some(TrainSpec {
                steps: 600,
                batch_size: 32,
                learning_rate: 1e-3,
                checkpoint_every: 200,
                validation_fraction: 0.1,
                threads: 0,
                lr_schedule: LrSchedule::Cosine,
                head: Head::Regression,
            }),
            dagger: None,
        }
    }

    /// The `paper` preset: the paper's 8 training and 8 novel sizes, 1000 sequences per
    /// training size, 50 trials per size, the default MDP.
    pub fn paper() -> Self {
        Self {
            name: "paper".into(),
            seed: 1,
            training_sizes: sizes(&[
                "4x10", "4x12", "4x14", "6x10", "6x14", "8x14", "8x16", "8x18",
            ]),
            novel_sizes: sizes(&[
                "4x11", "4x13", "5x13", "5x19", "6x19", "6x22", "7x13", "7x20",
            ]),
            shape: Shape::Cuboid,
            mdp: MdpSpec::default(),
            rollouts: RolloutSpec {
                sequences_per_size: 1000,
                sequences_per_job: 50,
                max_steps: 50,
                randomise: None,
            },
            eval: EvalSpec {
                trials_per_size: 50,
                push_budget: 50,
                randomise: None,
            },
            // 384k images (5 epochs) of batch 32 with a cosine-annealed rate. The learning curve
            // of the paper's 25,000 steps of 64 at a constant rate stopped rising after about
            // 320k images (BENCHMARKS.md, "Training time"); 9,000 steps (288k images) fell
            // below that model's interval on the training split on some CPUs, 12,000 reach its
            // 398/400 and 393/400 (BENCHMARKS.md, "The paper preset at 12,000 steps"). The
            // campaign evaluates the checkpoint of lowest validation loss.
            train: Some(TrainSpec {
                steps: 12_000,
                batch_size: 32,
                learning_rate: 1e-3,
                checkpoint_every: 1_000,
                validation_fraction: 0.1,
                threads: 0,
                lr_schedule: LrSchedule::Cosine,
                head: Head::Regression,
            }),
            dagger: None,
        }
    }

    /// A preset by name (`smoke`, `quick`, `paper`).
    pub fn preset(name: &str) -> Result<Self, SpecReadError> {
        match name {
            "smoke" => Ok(Self::smoke()),
            "quick" => Ok(Self::quick()),
            "paper" => Ok(Self::paper()),
            other => Err(SpecReadError::UnknownPreset(other.to_string())),
        }
    }

    /// The same spec without training (and so without DAgger): a data-only campaign.
    pub fn with_no_train(mut self) -> Self {
        self.train = None;
        self.dagger = None;
        self
    }

    /// Parses and validates a TOML spec.
    pub fn from_toml(text: &str) -> Result<Self, SpecReadError> {
        let spec: Self = toml::from_str(text)?;
        spec.validate()?;
        Ok(spec)
    }

    /// The spec as TOML (the form [`CampaignSpec::from_toml`] reads).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a campaign spec always serialises")
    }

    /// Checks every field; the first error names the field and the allowed range.
    pub fn validate(&self) -> Result<(), SpecError> {
        let n = self.name.chars().count();
        if !(1..=128).contains(&n) || self.name.chars().any(char::is_control) {
            return Err(SpecError::new(
                "name",
                format!(
                    "{:?} has {n} characters; [1, 128] printable ones allowed",
                    self.name
                ),
            ));
        }
        validate_sizes("training_sizes", &self.training_sizes, 1)?;
        validate_sizes("novel_sizes", &self.novel_sizes, 0)?;
        for (i, s) in self.novel_sizes.iter().enumerate() {
            if self
                .training_sizes
                .iter()
                .any(|t| t.to_string() == s.to_string())
            {
                return Err(SpecError::new(
                    format!("novel_sizes[{i}]"),
                    format!("{s} is also a training size; a novel size must not be one"),
                ));
            }
        }
        self.mdp.validate()?;
        self.rollouts.validate()?;
        self.eval.validate()?;
        if let Some(t) = &self.train {
            t.validate()?;
        }
        if let Some(d) = &self.dagger {
            if self.train.is_none() {
                return Err(SpecError::new(
                    "dagger",
                    "DAgger rounds need a [train] section: they resume its training",
                ));
            }
            d.validate()?;
            validate_sizes("dagger.extra_sizes", &d.extra_sizes, 0)?;
            for (i, s) in d.extra_sizes.iter().enumerate() {
                let (label, field) = (s.to_string(), format!("dagger.extra_sizes[{i}]"));
                if self.training_sizes.iter().any(|t| t.to_string() == label) {
                    return Err(SpecError::new(
                        field,
                        format!("{s} is a training size: DAgger rolls out on those already"),
                    ));
                }
                if self.novel_sizes.iter().any(|t| t.to_string() == label) {
                    return Err(SpecError::new(
                        field,
                        format!(
                            "{s} is a novel size: the novel split measures sizes the policy never learned from"
                        ),
                    ));
                }
            }
        }
        let jobs = self.job_count();
        if jobs > MAX_JOBS {
            // Name the stage with the most jobs a size (DAgger's: over all its rounds).
            let per_size_t = self.mdp.transitions_jobs_per_size();
            let per_size_r = self.rollouts.rollouts_jobs_per_size();
            let per_size_d = self
                .dagger
                .as_ref()
                .map_or(0, |d| d.rounds as usize * d.jobs_per_size());
            let field = if per_size_d > per_size_t.max(per_size_r) {
                "dagger.sequences_per_job"
            } else if per_size_t >= per_size_r {
                "mdp.states_per_job"
            } else {
                "rollouts.sequences_per_job"
            };
            return Err(SpecError::new(
                field,
                format!(
                    "the campaign would have {jobs} jobs, [1, {MAX_JOBS}] allowed: raise {field}"
                ),
            ));
        }
        Ok(())
    }

    /// The name reports give the learned policy's column: the training recipe
    /// ([`TrainSpec::variant`]) and, when the rollouts are randomised, on what data; `None`
    /// for a data-only spec.
    pub fn learned_variant(&self) -> Option<String> {
        let train = self.train?.variant();
        let recipe = match &self.dagger {
            // DAgger is pushgen's, not the paper's, whatever the head.
            Some(d) => format!(
                "pushgen: {} + DAgger ({} round{} of {} learned-policy sequences a size{}, {} steps each)",
                train
                    .strip_prefix("paper: ")
                    .or_else(|| train.strip_prefix("pushgen: "))
                    .unwrap_or(train),
                d.rounds,
                if d.rounds == 1 { "" } else { "s" },
                d.sequences_per_size,
                if d.extra_sizes.is_empty() {
                    String::new()
                } else {
                    format!(
                        " on the training sizes and {}",
                        d.extra_sizes
                            .iter()
                            .map(|s| s.to_string())
                            .collect::<Vec<_>>()
                            .join(", ")
                    )
                },
                d.steps
            ),
            None => train.to_string(),
        };
        let recipe = match &self.rollouts.randomise {
            Some(r) if !r.is_none() => format!("{recipe}, domain-randomised ({})", r.describe()),
            // An all-nominal section rolls out exactly the unrandomised data.
            _ => recipe,
        };
        Some(match self.expert_variant() {
            Some(expert) => format!("{recipe}, labelled by an expert {expert}"),
            None => recipe,
        })
    }

    /// The name reports give the expert's column when it is not the paper's: its transition
    /// table sampled under randomised physics (`[mdp.randomise]`: `"robust to table friction
    /// x0.7-1.3, ..."`) and/or solved with another cost (`[mdp] cost`: `"charged -1 per 3 cm
    /// of commanded travel"`); `None` for the paper's expert of a uniform object.
    pub fn expert_variant(&self) -> Option<String> {
        let mut parts = vec![];
        if let Some(r) = self.mdp.randomise.filter(|r| !r.is_none()) {
            parts.push(format!("robust to {}", r.describe_physics()));
        }
        if self.mdp.cost == PushCost::PerTravel {
            parts.push(format!(
                "charged -1 per {} cm of commanded travel",
                pushgen_core::cost::TRAVEL_COST_UNIT_M * 100.0
            ));
        }
        (!parts.is_empty()).then(|| parts.join(", "))
    }

    /// The features of [`SPEC_FEATURES`] this spec uses (see [`features_used`]).
    pub fn features(&self) -> Vec<&'static str> {
        features_used(&self.to_proto())
    }

    /// Whether the spec trains a CNN (otherwise it is data-only).
    pub fn trains(&self) -> bool {
        self.train.is_some()
    }

    /// How many jobs the campaign's DAG has, computed without building any of them (so that
    /// validation refuses a huge spec in microseconds, before anything is allocated for it).
    pub fn job_count(&self) -> usize {
        let t = self.training_sizes.len();
        let all = t + self.novel_sizes.len();
        let per_size =
            self.mdp.transitions_jobs_per_size() + 1 + self.rollouts.rollouts_jobs_per_size();
        let learned = if self.trains() { 1 + all } else { 0 };
        // Each extra DAgger size has an MDP expert: its transitions and a solve.
        let dagger = self.dagger.as_ref().map_or(0, |d| {
            let extra = d.extra_sizes.len();
            extra * (self.mdp.transitions_jobs_per_size() + 1)
                + d.rounds as usize * ((t + extra) * d.jobs_per_size() + 1)
        });
        t * per_size + all + t + learned + dagger + 1
    }

    /// Every evaluate job's parameters, in DAG order: baseline on every size (training, then
    /// novel), expert on every training size, learned on every size if the spec trains.
    pub fn evaluations(&self) -> Vec<JobParams> {
        let split_sizes = || {
            self.training_sizes
                .iter()
                .map(|s| (*s, v1::SizeSplit::Training))
                .chain(self.novel_sizes.iter().map(|s| (*s, v1::SizeSplit::Novel)))
        };
        let mut out: Vec<JobParams> = split_sizes()
            .map(|(size, split)| JobParams::Evaluate {
                policy: v1::EvalPolicy::Baseline,
                size,
                split,
            })
            .collect();
        out.extend(self.training_sizes.iter().map(|&size| JobParams::Evaluate {
            policy: v1::EvalPolicy::Expert,
            size,
            split: v1::SizeSplit::Training,
        }));
        if self.trains() {
            out.extend(split_sizes().map(|(size, split)| JobParams::Evaluate {
                policy: v1::EvalPolicy::Learned,
                size,
                split,
            }));
        }
        out
    }

    /// The wire message.
    pub fn to_proto(&self) -> v1::CampaignSpec {
        v1::CampaignSpec {
            name: self.name.clone(),
            seed: self.seed,
            training_sizes: self.training_sizes.iter().map(size_to_proto).collect(),
            novel_sizes: self.novel_sizes.iter().map(size_to_proto).collect(),
            mdp: Some(v1::MdpSettings {
                resolution_m: self.mdp.resolution_m,
                bound_m: self.mdp.bound_m,
                ori_bins: self.mdp.ori_bins,
                samples_per_state_action: self.mdp.samples_per_state_action,
                states_per_job: self.mdp.states_per_job,
                randomise: self.mdp.randomise.map(|r| randomisation_to_proto(&r)),
                // The paper's cost goes as the empty string, as a spec from before the field.
                cost: if self.mdp.cost.is_paper() {
                    String::new()
                } else {
                    self.mdp.cost.name().to_string()
                },
            }),
            rollouts: Some(v1::RolloutSettings {
                sequences_per_size: self.rollouts.sequences_per_size,
                sequences_per_job: self.rollouts.sequences_per_job,
                max_steps: self.rollouts.max_steps,
                randomise: self.rollouts.randomise.map(|r| randomisation_to_proto(&r)),
            }),
            eval: Some(v1::EvalSettings {
                trials_per_size: self.eval.trials_per_size,
                push_budget: self.eval.push_budget,
                randomise: self.eval.randomise.map(|r| randomisation_to_proto(&r)),
            }),
            shape: if self.shape.is_cuboid() {
                String::new()
            } else {
                self.shape.name().to_string()
            },
            train: self.train.map(|t| v1::TrainSettings {
                steps: t.steps,
                batch_size: t.batch_size,
                learning_rate: t.learning_rate,
                checkpoint_every: t.checkpoint_every,
                validation_fraction: t.validation_fraction,
                threads: t.threads,
                lr_schedule: if t.lr_schedule.is_constant() {
                    String::new()
                } else {
                    t.lr_schedule.name().to_string()
                },
                head: if t.head.is_regression() {
                    String::new()
                } else {
                    t.head.name().to_string()
                },
            }),
            dagger: self.dagger.as_ref().map(|d| v1::DaggerSettings {
                rounds: d.rounds,
                sequences_per_size: d.sequences_per_size,
                sequences_per_job: d.sequences_per_job,
                steps: d.steps,
                learning_rate: d.learning_rate.unwrap_or(0.0),
                extra_sizes: d.extra_sizes.iter().map(size_to_proto).collect(),
            }),
        }
    }

    /// From the wire message, validated.
    pub fn from_proto(p: &v1::CampaignSpec) -> Result<Self, SpecError> {
        let sizes = |field: &str, list: &[v1::CuboidSize]| {
            list.iter()
                .enumerate()
                .map(|(i, s)| size_from_proto(Some(s), &format!("{field}[{i}]")))
                .collect::<Result<Vec<_>, _>>()
        };
        let missing = |f: &str| SpecError::new(f, "missing: the section is required");
        let mdp = p.mdp.as_ref().ok_or_else(|| missing("mdp"))?;
        let ro = p.rollouts.as_ref().ok_or_else(|| missing("rollouts"))?;
        let ev = p.eval.as_ref().ok_or_else(|| missing("eval"))?;
        let spec = Self {
            name: p.name.clone(),
            seed: p.seed,
            training_sizes: sizes("training_sizes", &p.training_sizes)?,
            novel_sizes: sizes("novel_sizes", &p.novel_sizes)?,
            shape: if p.shape.is_empty() {
                Shape::Cuboid
            } else {
                p.shape.parse().map_err(|e: pushgen_core::GeometryError| {
                    SpecError::new("shape", e.to_string())
                })?
            },
            mdp: MdpSpec {
                resolution_m: mdp.resolution_m,
                bound_m: mdp.bound_m,
                ori_bins: mdp.ori_bins,
                samples_per_state_action: mdp.samples_per_state_action,
                states_per_job: mdp.states_per_job,
                randomise: mdp.randomise.as_ref().map(randomisation_from_proto),
                cost: PushCost::from_name(&mdp.cost).ok_or_else(|| {
                    SpecError::new(
                        "mdp.cost",
                        format!("{:?} is not a cost: per-push or per-travel", mdp.cost),
                    )
                })?,
            },
            rollouts: RolloutSpec {
                sequences_per_size: ro.sequences_per_size,
                sequences_per_job: ro.sequences_per_job,
                max_steps: ro.max_steps,
                randomise: ro.randomise.as_ref().map(randomisation_from_proto),
            },
            eval: EvalSpec {
                trials_per_size: ev.trials_per_size,
                push_budget: ev.push_budget,
                randomise: ev.randomise.as_ref().map(randomisation_from_proto),
            },
            train: p
                .train
                .as_ref()
                .map(|t| {
                    Ok::<_, SpecError>(TrainSpec {
                        steps: t.steps,
                        batch_size: t.batch_size,
                        learning_rate: t.learning_rate,
                        checkpoint_every: t.checkpoint_every,
                        validation_fraction: t.validation_fraction,
                        threads: t.threads,
                        lr_schedule: LrSchedule::from_name(&t.lr_schedule).ok_or_else(|| {
                            SpecError::new(
                                "train.lr_schedule",
                                format!(
                                    "{:?} is not a schedule: constant or cosine",
                                    t.lr_schedule
                                ),
                            )
                        })?,
                        head: Head::from_name(&t.head).ok_or_else(|| {
                            SpecError::new(
                                "train.head",
                                format!("{:?} is not a head: regression or classification", t.head),
                            )
                        })?,
                    })
                })
                .transpose()?,
            dagger: p
                .dagger
                .as_ref()
                .map(|d| {
                    Ok::<_, SpecError>(DaggerSpec {
                        rounds: d.rounds,
                        sequences_per_size: d.sequences_per_size,
                        sequences_per_job: d.sequences_per_job,
                        steps: d.steps,
                        learning_rate: (d.learning_rate != 0.0).then_some(d.learning_rate),
                        extra_sizes: sizes("dagger.extra_sizes", &d.extra_sizes)?,
                    })
                })
                .transpose()?,
        };
        spec.validate()?;
        Ok(spec)
    }
}

impl fmt::Display for CampaignSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.to_toml())
    }
}

fn validate_sizes(field: &str, list: &[CuboidSize], min: usize) -> Result<(), SpecError> {
    if list.len() < min || list.len() > MAX_SIZES {
        return Err(SpecError::new(
            field,
            format!("{} sizes given; [{min}, {MAX_SIZES}] allowed", list.len()),
        ));
    }
    for (i, s) in list.iter().enumerate() {
        let f = format!("{field}[{i}]");
        let text = s.to_string();
        if at_hundredth_cm(s) != Some(*s) {
            return Err(SpecError::new(
                &f,
                format!("{text}: give sides to at most 0.01 cm"),
            ));
        }
        if list[..i].iter().any(|o| o.to_string() == text) {
            return Err(SpecError::new(&f, format!("{text} is listed twice")));
        }
    }
    Ok(())
}

/// The size that `s`'s label (`"6x14"`, to 0.01 cm) stands for, when `s` is within 1e-9 m of
/// it on both sides; `None` for a finer size. Keys name sizes by their label, so two sizes
/// with one label must be the same size: the readers of both forms replace a size by this
/// (floats in metres from the wire, or cm text such as `"5.0000000001x13"`, are off by a
/// rounding), and validation refuses any size that is not its own.
pub fn at_hundredth_cm(s: &CuboidSize) -> Option<CuboidSize> {
    let back = CuboidSize::parse_cm(&s.to_string()).ok()?;
    let close = (back.long - s.long).abs() <= 1e-9 && (back.short - s.short).abs() <= 1e-9;
    close.then_some(back)
}

/// The wire form of a size.
pub fn size_to_proto(s: &CuboidSize) -> v1::CuboidSize {
    v1::CuboidSize {
        short_m: s.short,
        long_m: s.long,
    }
}

/// A size from the wire; `field` names it in the error.
pub fn size_from_proto(s: Option<&v1::CuboidSize>, field: &str) -> Result<CuboidSize, SpecError> {
    let s = s.ok_or_else(|| SpecError::new(field, "missing"))?;
    let size = CuboidSize::new(s.short_m, s.long_m).map_err(|e| {
        SpecError::new(
            field,
            format!("{} (short_m {} m, long_m {} m)", e, s.short_m, s.long_m),
        )
    })?;
    Ok(at_hundredth_cm(&size).unwrap_or(size))
}

/// Serde for `Vec<CuboidSize>` as `["6x14", ...]`.
pub(crate) mod sizes_cm {
    use pushgen_core::CuboidSize;
    use serde::{Deserialize, Deserializer, Serializer, de::Error, ser::SerializeSeq};

    pub fn serialize<S: Serializer>(v: &[CuboidSize], s: S) -> Result<S::Ok, S::Error> {
        let mut seq = s.serialize_seq(Some(v.len()))?;
        for size in v {
            seq.serialize_element(&size.to_string())?;
        }
        seq.end()
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<CuboidSize>, D::Error> {
        let texts = Vec::<String>::deserialize(d)?;
        texts
            .iter()
            .map(|t| {
                let size = CuboidSize::parse_cm(t).map_err(D::Error::custom)?;
                Ok(super::at_hundredth_cm(&size).unwrap_or(size))
            })
            .collect()
    }
}

/// The evaluation protocols of a campaign's sizes, derived from the spec alone (the service
/// contract's "Determinism and seeds"): every job of a size shares these seeds, so chunked
/// rollouts are the sequences one run would give and every policy of an `evaluate` stage
/// sees the same trials.
///
/// | what | seed |
/// | --- | --- |
/// | initial scene of rollout sequence `i` of a size | stream `i` of `derive_seed(seed, "shards/{size}")` |
/// | evaluation trials of a size (every policy) | `derive_seed(seed, "eval/{size}")` |
/// | start of learned-policy sequence `i` of a size in DAgger round `r` | stream `i` of `derive_seed(seed, "shards/dagger-{r}/{size}")` |
impl CampaignSpec {
    /// The protocol of the initial scenes of `size`'s rollout sequences: sequence `i` starts
    /// from `initial_scene(world, &protocol, i)`, the evaluation's distribution with its own
    /// seed.
    pub fn rollout_protocol(&self, size: CuboidSize) -> pushgen_core::EvalProtocol {
        pushgen_core::EvalProtocol {
            trials: self.rollouts.sequences_per_size as usize,
            seed: crate::derive_seed(self.seed, &format!("shards/{size}")),
            push_budget: self.rollouts.max_steps as usize,
            ..Default::default()
        }
    }

    /// The protocol of the starts of `size`'s learned-policy sequences in DAgger round
    /// `round`: sequence `i` starts from `initial_scene(world, &protocol, i)`, the
    /// evaluation's distribution with the seed of the round and size, and ends after
    /// `rollouts.max_steps` pushes as an expert rollout does.
    pub fn dagger_protocol(&self, size: CuboidSize, round: u32) -> pushgen_core::EvalProtocol {
        pushgen_core::EvalProtocol {
            trials: self
                .dagger
                .as_ref()
                .map_or(0, |d| d.sequences_per_size as usize),
            seed: crate::derive_seed(self.seed, &format!("shards/dagger-{round}/{size}")),
            push_budget: self.rollouts.max_steps as usize,
            ..Default::default()
        }
    }

    /// The evaluation protocol of `size`, the same for every policy.
    pub fn evaluation_protocol(&self, size: CuboidSize) -> pushgen_core::EvalProtocol {
        pushgen_core::EvalProtocol {
            trials: self.eval.trials_per_size as usize,
            seed: crate::derive_seed(self.seed, &format!("eval/{size}")),
            push_budget: self.eval.push_budget as usize,
            ..Default::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_sized_as_documented() {
        for name in PRESETS {
            let s = CampaignSpec::preset(name).unwrap();
            s.validate().unwrap();
            assert_eq!(s.name, name);
            s.clone().with_no_train().validate().unwrap();
        }
        let smoke = CampaignSpec::smoke();
        assert_eq!(smoke.mdp.states(), 24 * 24 * 12);
        assert_eq!(smoke.mdp.state_ranges().len(), 4);
        let paper = CampaignSpec::paper();
        assert_eq!(paper.training_sizes.len(), 8);
        assert_eq!(paper.novel_sizes.len(), 8);
        assert_eq!(paper.eval.trials_per_size, 50);
        assert_eq!(paper.training_sizes[0].to_string(), "4x10");
        assert_eq!(paper.novel_sizes[7].to_string(), "7x20");
        assert!(CampaignSpec::preset("huge").is_err());
    }

    #[test]
    fn job_counts_per_size_equal_the_ranges_they_stand_for() {
        for name in PRESETS {
            let s = CampaignSpec::preset(name).unwrap();
            assert_eq!(
                s.mdp.transitions_jobs_per_size(),
                s.mdp.state_ranges().len()
            );
            assert_eq!(
                s.rollouts.rollouts_jobs_per_size(),
                s.rollouts.sequence_ranges().len()
            );
        }
        let mut odd = CampaignSpec::smoke();
        odd.mdp.states_per_job = 1000; // 6,912 states: 6 full ranges and a partial one
        odd.rollouts.sequences_per_job = 3; // 8 sequences: 3 + 3 + 2
        assert_eq!(odd.mdp.transitions_jobs_per_size(), 7);
        assert_eq!(odd.rollouts.rollouts_jobs_per_size(), 3);
    }

    #[test]
    fn a_spec_of_hundreds_of_millions_of_jobs_is_refused_without_building_them() {
        // The spec that used to take 10 s and 5.6 GB to refuse: 2 mm cells over +-1 m, 360
        // bins and one state per job is 360,000,000 transitions jobs for smoke's one training
        // size, plus its solve, 2 rollouts, 2 baseline, 1 expert, train, 2 learned and report.
        let mut s = CampaignSpec::smoke();
        s.mdp.resolution_m = 0.002;
        s.mdp.bound_m = 1.0;
        s.mdp.ori_bins = 360;
        s.mdp.states_per_job = 1;
        let e = s.validate().unwrap_err();
        assert_eq!(e.field, "mdp.states_per_job");
        assert!(
            e.message
                .contains("the campaign would have 360000010 jobs, [1, 100000] allowed"),
            "{e}"
        );
    }

    #[test]
    fn job_count_matches_the_dag_shape() {
        let s = CampaignSpec::smoke();
        // 1 size: 4 transitions + solve + 2 rollouts; baseline x2, expert x1; train;
        // learned x2; report.
        assert_eq!(s.job_count(), 4 + 1 + 2 + 2 + 1 + 1 + 2 + 1);
        assert_eq!(s.clone().with_no_train().job_count(), 4 + 1 + 2 + 2 + 1 + 1);
        assert_eq!(s.evaluations().len(), 5);
        assert_eq!(s.with_no_train().evaluations().len(), 3);
    }

    #[test]
    fn toml_round_trip_and_defaults() {
        let s = CampaignSpec::quick();
        let back = CampaignSpec::from_toml(&s.to_toml()).unwrap();
        assert_eq!(back, s);
        let minimal =
            CampaignSpec::from_toml("name = \"m\"\nseed = 3\ntraining_sizes = [\"14x6\"]\n")
                .unwrap();
        assert_eq!(minimal.training_sizes[0].to_string(), "6x14");
        assert_eq!(minimal.mdp, MdpSpec::default());
        assert!(minimal.train.is_none());
        assert!(minimal.novel_sizes.is_empty());
    }

    #[test]
    fn unknown_fields_and_bad_sizes_are_refused() {
        let e = CampaignSpec::from_toml(
            "name = \"m\"\nseed = 3\ntraining_sizes = [\"6x14\"]\n[mdp]\nresolutoin_m = 0.01\n",
        )
        .unwrap_err();
        assert!(e.to_string().contains("resolutoin_m"), "{e}");
        let e = CampaignSpec::from_toml("name = \"m\"\nseed = 3\ntraining_sizes = [\"2x14\"]\n")
            .unwrap_err();
        assert!(e.to_string().contains("3..=30 cm"), "{e}");
    }

    #[test]
    fn every_error_names_its_field_and_range() {
        let base = CampaignSpec::smoke();
        type Mutation = Box<dyn Fn(&mut CampaignSpec)>;
        let cases: Vec<(&str, Mutation)> = vec![
            ("name", Box::new(|s| s.name.clear())),
            ("training_sizes", Box::new(|s| s.training_sizes.clear())),
            (
                "training_sizes[1]",
                Box::new(|s| s.training_sizes.push(s.training_sizes[0])),
            ),
            (
                "novel_sizes[0]",
                Box::new(|s| s.novel_sizes[0] = s.training_sizes[0]),
            ),
            (
                "training_sizes[0]",
                Box::new(|s| s.training_sizes[0] = CuboidSize::new(0.06001, 0.14).unwrap()),
            ),
            ("mdp.resolution_m", Box::new(|s| s.mdp.resolution_m = 0.1)),
            ("mdp.bound_m", Box::new(|s| s.mdp.bound_m = 0.245)),
            ("mdp.bound_m", Box::new(|s| s.mdp.bound_m = f64::NAN)),
            ("mdp.ori_bins", Box::new(|s| s.mdp.ori_bins = 18)),
            (
                "mdp.samples_per_state_action",
                Box::new(|s| s.mdp.samples_per_state_action = 0),
            ),
            ("mdp.states_per_job", Box::new(|s| s.mdp.states_per_job = 0)),
            (
                "mdp.states_per_job",
                Box::new(|s| {
                    s.mdp.ori_bins = 360;
                    s.mdp.states_per_job = 1;
                }),
            ),
            (
                "rollouts.sequences_per_size",
                Box::new(|s| s.rollouts.sequences_per_size = 0),
            ),
            (
                "rollouts.sequences_per_job",
                Box::new(|s| s.rollouts.sequences_per_job = 9),
            ),
            ("rollouts.max_steps", Box::new(|s| s.rollouts.max_steps = 0)),
            (
                "eval.trials_per_size",
                Box::new(|s| s.eval.trials_per_size = 0),
            ),
            ("eval.push_budget", Box::new(|s| s.eval.push_budget = 5000)),
            (
                "train.steps",
                Box::new(|s| s.train.as_mut().unwrap().steps = 0),
            ),
            (
                "train.batch_size",
                Box::new(|s| s.train.as_mut().unwrap().batch_size = 0),
            ),
            (
                "train.learning_rate",
                Box::new(|s| s.train.as_mut().unwrap().learning_rate = 0.0),
            ),
            (
                "train.checkpoint_every",
                Box::new(|s| s.train.as_mut().unwrap().checkpoint_every = 1000),
            ),
            (
                "train.validation_fraction",
                Box::new(|s| s.train.as_mut().unwrap().validation_fraction = 0.9),
            ),
            (
                "train.threads",
                Box::new(|s| s.train.as_mut().unwrap().threads = 5000),
            ),
        ];
        for (field, mutate) in cases {
            let mut s = base.clone();
            mutate(&mut s);
            let err = s
                .validate()
                .err()
                .unwrap_or_else(|| panic!("no error for a bad {field}"));
            assert_eq!(err.field, field, "{err}");
            assert!(
                err.message.contains('[')
                    || err.message.contains("(0, 1]")
                    || err.message.contains("twice")
                    || err.message.contains("training size")
                    || err.message.contains("0.01 cm")
                    || err.message.contains("whole number"),
                "the message should state the allowed range: {err}"
            );
        }
        base.validate().unwrap();
    }

    #[test]
    fn proto_round_trip_and_missing_sections() {
        for s in [CampaignSpec::smoke(), CampaignSpec::paper().with_no_train()] {
            assert_eq!(CampaignSpec::from_proto(&s.to_proto()).unwrap(), s);
        }
        let mut p = CampaignSpec::smoke().to_proto();
        p.mdp = None;
        assert_eq!(CampaignSpec::from_proto(&p).unwrap_err().field, "mdp");
        let mut p = CampaignSpec::smoke().to_proto();
        p.novel_sizes[0].long_m = 0.5;
        assert_eq!(
            CampaignSpec::from_proto(&p).unwrap_err().field,
            "novel_sizes[0]"
        );
    }

    #[test]
    fn the_learning_rate_schedule_goes_through_toml_and_the_wire() {
        let mut s = CampaignSpec::smoke();
        s.train.as_mut().unwrap().lr_schedule = LrSchedule::Cosine;
        let text = s.to_toml();
        assert!(text.contains("lr_schedule = \"cosine\""), "{text}");
        assert_eq!(CampaignSpec::from_toml(&text).unwrap(), s);
        assert_eq!(CampaignSpec::from_proto(&s.to_proto()).unwrap(), s);
        // Left out, it is constant, and a constant spec's TOML does not name it.
        assert!(!CampaignSpec::smoke().to_toml().contains("lr_schedule"));
        let e = CampaignSpec::from_toml(&text.replace("\"cosine\"", "\"linear\"")).unwrap_err();
        assert!(e.to_string().contains("linear"), "{e}");
        let mut p = s.to_proto();
        p.train.as_mut().unwrap().lr_schedule = "linear".into();
        assert_eq!(
            CampaignSpec::from_proto(&p).unwrap_err().field,
            "train.lr_schedule"
        );
    }

    #[test]
    fn the_measured_specs_in_docs_are_a_preset_with_their_one_change() {
        // They were measured when the preset trained 9,000 steps, which their [train] keeps.
        let paper = CampaignSpec {
            train: CampaignSpec::paper()
                .train
                .map(|t| TrainSpec { steps: 9_000, ..t }),
            ..CampaignSpec::paper()
        };
        let read = |text: &str| CampaignSpec::from_toml(text).unwrap();
        let mut classification = paper.clone();
        classification.name = "paper-classification".into();
        classification.train.as_mut().unwrap().head = Head::Classification;
        assert_eq!(
            read(include_str!(
                "../../../docs/specs/paper-classification.toml"
            )),
            classification
        );
        let mut randomised = paper.clone();
        randomised.name = "paper-randomised".into();
        randomised.rollouts.randomise = Some(Randomisation {
            sensor_noise: [0.0, 1.5],
            table_friction: [0.7, 1.3],
            fingertip_friction: [0.7, 1.3],
            ..Randomisation::NONE
        });
        assert_eq!(
            read(include_str!("../../../docs/specs/paper-randomised.toml")),
            randomised
        );
        let mut heavy = paper.clone();
        heavy.name = "paper-randomised-mass".into();
        heavy.rollouts.randomise = Some(Randomisation {
            mass: [0.5, 2.0],
            centre_of_mass_shift: 0.5,
            ..Randomisation::NONE
        });
        assert_eq!(
            read(include_str!(
                "../../../docs/specs/paper-randomised-mass.toml"
            )),
            heavy
        );
        let mut robust = heavy.clone();
        robust.name = "paper-robust-expert".into();
        robust.mdp.samples_per_state_action = 16;
        robust.mdp.randomise = Some(Randomisation {
            centre_of_mass_shift: 0.5,
            ..Randomisation::NONE
        });
        assert_eq!(
            read(include_str!("../../../docs/specs/paper-robust-expert.toml")),
            robust
        );
        let mut dagger = paper.clone();
        dagger.name = "paper-dagger".into();
        dagger.dagger = Some(DaggerSpec {
            rounds: 1,
            sequences_per_size: 200,
            sequences_per_job: 50,
            steps: 3000,
            learning_rate: Some(3e-4),
            extra_sizes: vec![],
        });
        assert_eq!(
            read(include_str!("../../../docs/specs/paper-dagger.toml")),
            dagger
        );
        let mut control = dagger.clone();
        control.name = "paper-dagger-control".into();
        if let Some(d) = control.dagger.as_mut() {
            d.sequences_per_size = 1;
            d.sequences_per_job = 1;
        }
        assert_eq!(
            read(include_str!(
                "../../../docs/specs/paper-dagger-control.toml"
            )),
            control
        );
        // The DAgger round on today's preset (12,000 steps): not the 9,000-step `paper` above.
        let mut dagger_12k = CampaignSpec::paper();
        dagger_12k.name = "paper-12k-dagger".into();
        dagger_12k.dagger = dagger.dagger.clone();
        assert_eq!(
            read(include_str!("../../../docs/specs/paper-12k-dagger.toml")),
            dagger_12k
        );
        // Its round rolling out on eight more sizes as well, none in either split.
        let mut extra = dagger_12k.clone();
        extra.name = "paper-12k-dagger-extra".into();
        extra.dagger.as_mut().unwrap().extra_sizes = sizes(&[
            "5x15", "5x21", "6x17", "6x20", "6x24", "7x17", "7x22", "8x21",
        ]);
        assert_eq!(
            read(include_str!(
                "../../../docs/specs/paper-12k-dagger-extra.toml"
            )),
            extra
        );
        // And that round trained twice as long.
        let mut extra_6k = extra.clone();
        extra_6k.name = "paper-12k-dagger-extra-6k".into();
        extra_6k.dagger.as_mut().unwrap().steps = 6000;
        assert_eq!(
            read(include_str!(
                "../../../docs/specs/paper-12k-dagger-extra-6k.toml"
            )),
            extra_6k
        );
        // The same with an expert charged for travel, on a 0.5 cm grid.
        let mut travel = extra.clone();
        travel.name = "paper-12k-dagger-extra-travel".into();
        travel.mdp.resolution_m = 0.005;
        travel.mdp.cost = PushCost::PerTravel;
        assert_eq!(
            read(include_str!(
                "../../../docs/specs/paper-12k-dagger-extra-travel.toml"
            )),
            travel
        );
        // The DAgger round on 16 sizes with the 0.5 cm grid and the paper's cost.
        let mut extra_fine = extra.clone();
        extra_fine.name = "paper-12k-dagger-extra-fine".into();
        extra_fine.mdp.resolution_m = 0.005;
        assert_eq!(
            read(include_str!(
                "../../../docs/specs/paper-12k-dagger-extra-fine.toml"
            )),
            extra_fine
        );
        // The preset on a 0.5 cm grid with the paper's cost: its control.
        let mut fine = CampaignSpec::paper();
        fine.name = "paper-12k-fine".into();
        fine.mdp.resolution_m = 0.005;
        assert_eq!(
            read(include_str!("../../../docs/specs/paper-12k-fine.toml")),
            fine
        );
        let mut ellipsoid = CampaignSpec::quick();
        ellipsoid.name = "quick-ellipsoid".into();
        ellipsoid.shape = Shape::Ellipsoid;
        assert_eq!(
            read(include_str!("../../../docs/specs/quick-ellipsoid.toml")),
            ellipsoid
        );
    }

    #[test]
    fn a_dagger_section_goes_through_toml_and_the_wire_and_is_checked() {
        let plain = CampaignSpec::smoke();
        assert!(!plain.to_toml().contains("dagger"));
        assert_eq!(plain.features(), Vec::<&str>::new());
        let text = format!(
            "{}\n[dagger]\nrounds = 2\nsequences_per_size = 6\nsequences_per_job = 4\nsteps = 20\n",
            plain.to_toml()
        );
        let s = CampaignSpec::from_toml(&text).unwrap();
        let d = s.dagger.clone().unwrap();
        assert_eq!((d.rounds, d.sequences_per_size, d.steps), (2, 6, 20));
        assert!(d.extra_sizes.is_empty());
        assert!(!s.to_toml().contains("extra_sizes"));
        assert_eq!(d.learning_rate, None);
        assert_eq!(d.learning_rate_or(1e-3), 1e-3);
        assert_eq!(CampaignSpec::from_proto(&s.to_proto()).unwrap(), s);
        assert_eq!(CampaignSpec::from_toml(&s.to_toml()).unwrap(), s);
        assert_eq!(s.features(), ["dagger"]);
        // 2 rounds x (2 dagger jobs of the one training size + a train job).
        assert_eq!(s.job_count(), plain.job_count() + 2 * (2 + 1));
        assert_eq!(
            s.learned_variant().unwrap(),
            "pushgen: 2-D push regression (MSE) on expert rollouts + DAgger (2 rounds of 6 learned-policy sequences a size, 20 steps each)"
        );
        // Each round's starts have their own seed, apart from the expert's rollouts'.
        let size = s.training_sizes[0];
        let seeds = [
            s.rollout_protocol(size).seed,
            s.dagger_protocol(size, 1).seed,
            s.dagger_protocol(size, 2).seed,
        ];
        assert!(seeds[0] != seeds[1] && seeds[1] != seeds[2] && seeds[0] != seeds[2]);
        assert_eq!(s.dagger_protocol(size, 1).trials, 6);
        assert_eq!(
            s.dagger_protocol(size, 1).push_budget,
            s.rollouts.max_steps as usize
        );
        // Refusals name the field.
        for (bad, field) in [
            ("rounds = 0", "dagger.rounds"),
            ("rounds = 21", "dagger.rounds"),
            ("sequences_per_size = 0", "dagger.sequences_per_size"),
            ("sequences_per_job = 7", "dagger.sequences_per_job"),
            ("steps = 0", "dagger.steps"),
            ("learning_rate = 0.0", "dagger.learning_rate"),
            ("learning_rate = 2.0", "dagger.learning_rate"),
        ] {
            let key = bad.split(' ').next().unwrap();
            let fields: Vec<&str> = [
                "rounds = 2",
                "sequences_per_size = 6",
                "sequences_per_job = 4",
                "steps = 20",
            ]
            .into_iter()
            .filter(|f| !f.starts_with(key))
            .collect();
            let spec = format!(
                "{}\n[dagger]\n{}\n{bad}\n",
                plain.to_toml(),
                fields.join("\n")
            );
            match CampaignSpec::from_toml(&spec) {
                Err(SpecReadError::Invalid(e)) => assert_eq!(e.field, field, "{bad}"),
                other => panic!("{bad}: {other:?}"),
            }
        }
        let mut no_train = s.clone();
        no_train.train = None;
        assert_eq!(no_train.validate().unwrap_err().field, "dagger");
        // Too many DAgger jobs: the error names DAgger's field, not another stage's.
        let mut huge = CampaignSpec::smoke();
        huge.dagger = Some(DaggerSpec {
            rounds: 1,
            sequences_per_size: 1_000_000,
            sequences_per_job: 1,
            steps: 10,
            learning_rate: None,
            extra_sizes: vec![],
        });
        assert_eq!(
            huge.validate().unwrap_err().field,
            "dagger.sequences_per_job"
        );
        assert_eq!(s.with_no_train().dagger, None);
    }

    #[test]
    fn dagger_extra_sizes_go_through_toml_and_the_wire_as_a_feature_and_no_split_size_is_one() {
        let plain = CampaignSpec::smoke();
        let dagger =
            "[dagger]\nrounds = 1\nsequences_per_size = 6\nsequences_per_job = 4\nsteps = 20";
        let with = |extra: &str| {
            CampaignSpec::from_toml(&format!(
                "{}\n{dagger}\nextra_sizes = [{extra}]\n",
                plain.to_toml()
            ))
        };
        let s = with("\"20x6\", \"5x21\"").unwrap();
        let extra: Vec<String> = s
            .dagger
            .as_ref()
            .unwrap()
            .extra_sizes
            .iter()
            .map(|s| s.to_string())
            .collect();
        assert_eq!(extra, ["6x20", "5x21"]);
        assert_eq!(CampaignSpec::from_proto(&s.to_proto()).unwrap(), s);
        assert_eq!(CampaignSpec::from_toml(&s.to_toml()).unwrap(), s);
        // An older worker knows DAgger but would roll out on the training sizes only, which
        // would be another data set under the same report: a feature of its own.
        assert_eq!(s.features(), ["dagger", "dagger-extra-sizes"]);
        // Each extra size: the smoke MDP's 4 transitions chunks and a solve, then 2 dagger
        // jobs in the one round.
        let mut without = s.clone();
        without.dagger.as_mut().unwrap().extra_sizes.clear();
        assert_eq!(without.features(), ["dagger"]);
        assert_eq!(s.job_count(), without.job_count() + 2 * (4 + 1 + 2));
        assert!(s.learned_variant().unwrap().contains(
            "6 learned-policy sequences a size on the training sizes and 6x20, 5x21, 20 steps each"
        ));
        for (extra, field, says) in [
            ("\"6x14\"", "dagger.extra_sizes[0]", "is a training size"),
            (
                "\"6x20\", \"5x13\"",
                "dagger.extra_sizes[1]",
                "is a novel size",
            ),
            (
                "\"6x20\", \"20x6\"",
                "dagger.extra_sizes[1]",
                "listed twice",
            ),
            ("\"6.001x20\"", "dagger.extra_sizes[0]", "0.01 cm"),
        ] {
            match with(extra) {
                Err(SpecReadError::Invalid(e)) => {
                    assert_eq!(e.field, field, "{extra}");
                    assert!(e.message.contains(says), "{extra}: {e}");
                }
                other => panic!("{extra}: {other:?}"),
            }
        }
        assert!(with("\"2x20\"").is_err(), "a size the simulator refuses");
    }

    #[test]
    fn feature_masks_give_each_known_feature_its_index_as_a_bit() {
        // The indices are stored in job stores: these must never change.
        assert_eq!(feature_mask(&["randomise"]), 1);
        assert_eq!(feature_mask(&["dagger", "shape"]), 0b110);
        assert_eq!(feature_mask(&["dagger-extra-sizes"]), 1 << 6);
        assert_eq!(feature_mask(&SPEC_FEATURES), (1 << SPEC_FEATURES.len()) - 1);
        // A name this version does not know sets nothing; no name, no bit.
        assert_eq!(
            feature_mask(&["from-the-future", "randomised-eval"]),
            1 << 5
        );
        assert_eq!(feature_mask::<&str>(&[]), 0);
    }

    #[test]
    fn domain_randomisation_goes_through_toml_and_the_wire_and_names_the_variant() {
        let mut s = CampaignSpec::paper();
        assert_eq!(s.learned_variant().unwrap(), PAPER_VARIANT);
        // Left out, the section is not in the TOML: earlier specs keep their bytes.
        assert!(!s.to_toml().contains("randomise"));
        // Written by hand as a user would: a sub-table of [rollouts], unnamed fields nominal.
        let text = format!(
            "{}\n[rollouts.randomise]\nsensor_noise = [0.0, 1.5]\ntable_friction = [0.7, 1.3]\n",
            s.to_toml()
        );
        let read = CampaignSpec::from_toml(&text).unwrap();
        let r = read.rollouts.randomise.unwrap();
        assert_eq!(r.sensor_noise, [0.0, 1.5]);
        assert_eq!(r.table_friction, [0.7, 1.3]);
        assert_eq!(r.fingertip_friction, [1.0, 1.0]);
        s.rollouts.randomise = Some(r);
        assert_eq!(read, s);
        assert_eq!(CampaignSpec::from_toml(&s.to_toml()).unwrap(), s);
        assert_eq!(CampaignSpec::from_proto(&s.to_proto()).unwrap(), s);
        assert_eq!(
            s.learned_variant().unwrap(),
            format!(
                "{PAPER_VARIANT}, domain-randomised (sensor noise x0-1.5, table friction x0.7-1.3, fingertip friction x1)"
            )
        );
        let e = CampaignSpec::from_toml(&text.replace("[0.7, 1.3]", "[1.3, 0.7]")).unwrap_err();
        assert!(
            e.to_string().contains("rollouts.randomise.table_friction"),
            "{e}"
        );
        let e = CampaignSpec::from_toml(&text.replace("sensor_noise", "sensor_nois")).unwrap_err();
        assert!(e.to_string().contains("sensor_nois"), "{e}");
        let mut p = s.to_proto();
        p.rollouts
            .as_mut()
            .unwrap()
            .randomise
            .as_mut()
            .unwrap()
            .sensor_noise_max = 9.0;
        assert_eq!(
            CampaignSpec::from_proto(&p).unwrap_err().field,
            "rollouts.randomise.sensor_noise"
        );
        assert_eq!(
            CampaignSpec::paper().with_no_train().learned_variant(),
            None
        );
        // An empty section is the nominal world: valid, and not named as randomisation.
        let empty = CampaignSpec::from_toml(&format!(
            "{}\n[rollouts.randomise]\n",
            CampaignSpec::paper().to_toml()
        ))
        .unwrap();
        assert_eq!(empty.rollouts.randomise, Some(Randomisation::NONE));
        assert_eq!(empty.learned_variant().unwrap(), PAPER_VARIANT);
        // The mass and the centre of mass: written only when randomised, through both forms.
        assert!(!s.to_toml().contains("mass"), "{}", s.to_toml());
        let heavy = CampaignSpec::from_toml(&format!(
            "{text}mass = [0.5, 2.0]\ncentre_of_mass_shift = 0.3\n"
        ))
        .unwrap();
        let r = heavy.rollouts.randomise.unwrap();
        assert_eq!((r.mass, r.centre_of_mass_shift), ([0.5, 2.0], 0.3));
        assert_eq!(CampaignSpec::from_toml(&heavy.to_toml()).unwrap(), heavy);
        assert_eq!(CampaignSpec::from_proto(&heavy.to_proto()).unwrap(), heavy);
        assert!(heavy.learned_variant().unwrap().contains("mass x0.5-2"));
        let e =
            CampaignSpec::from_toml(&format!("{text}centre_of_mass_shift = 0.95\n")).unwrap_err();
        assert!(
            e.to_string()
                .contains("rollouts.randomise.centre_of_mass_shift"),
            "{e}"
        );
    }

    /// A robust expert (`[mdp.randomise]`): through TOML and the wire, named in both the
    /// expert's and the learned policy's variants, a feature of its own, and a sensor range
    /// refused (the table sees no camera).
    #[test]
    fn a_robust_expert_goes_through_toml_and_the_wire_and_names_its_variants() {
        let paper = CampaignSpec::paper();
        assert_eq!(paper.expert_variant(), None);
        assert!(!paper.to_toml().contains("randomise"));
        let text = paper.to_toml().replace(
            "[rollouts]",
            "[mdp.randomise]\ncentre_of_mass_shift = 0.5\n\n[rollouts]",
        );
        let robust = CampaignSpec::from_toml(&text).unwrap();
        let r = robust.mdp.randomise.unwrap();
        assert_eq!(r.centre_of_mass_shift, 0.5);
        assert_eq!(r.table_friction, [1.0, 1.0]);
        assert_eq!(CampaignSpec::from_toml(&robust.to_toml()).unwrap(), robust);
        assert_eq!(
            CampaignSpec::from_proto(&robust.to_proto()).unwrap(),
            robust
        );
        assert_eq!(robust.features(), ["robust-expert"]);
        let expert = robust.expert_variant().unwrap();
        assert_eq!(
            expert,
            "robust to table friction x1, fingertip friction x1, mass x1, centre of mass \
             shifted up to 0.5 of the half-sides"
        );
        assert_eq!(
            robust.learned_variant().unwrap(),
            format!("{PAPER_VARIANT}, labelled by an expert {expert}")
        );
        let e = CampaignSpec::from_toml(
            &text.replace("centre_of_mass_shift = 0.5", "sensor_noise = [0.0, 1.0]"),
        )
        .unwrap_err();
        assert!(e.to_string().contains("mdp.randomise.sensor_noise"), "{e}");
        let e = CampaignSpec::from_toml(&text.replace("= 0.5", "= 0.9")).unwrap_err();
        assert!(
            e.to_string().contains("mdp.randomise.centre_of_mass_shift"),
            "{e}"
        );
    }

    /// Per-trial conditions of the campaign's evaluations (`[eval.randomise]`): through TOML
    /// and the wire, a feature of their own, a bad range named by its field, and nothing
    /// written or used when left out.
    #[test]
    fn randomised_evaluations_go_through_toml_and_the_wire_as_a_feature() {
        let paper = CampaignSpec::paper();
        assert_eq!(paper.eval.trial_randomisation(), Randomisation::NONE);
        let text = paper.to_toml().replace(
            "push_budget = 50\n",
            "push_budget = 50\n\n[eval.randomise]\nmass = [0.5, 2.0]\ncentre_of_mass_shift = 0.5\n",
        );
        let randomised = CampaignSpec::from_toml(&text).unwrap();
        let r = randomised.eval.trial_randomisation();
        assert_eq!((r.mass, r.centre_of_mass_shift), ([0.5, 2.0], 0.5));
        assert_eq!(r.sensor_noise, [0.0, 0.0]);
        assert_eq!(
            CampaignSpec::from_toml(&randomised.to_toml()).unwrap(),
            randomised
        );
        assert_eq!(
            CampaignSpec::from_proto(&randomised.to_proto()).unwrap(),
            randomised
        );
        assert_eq!(randomised.features(), ["randomised-eval"]);
        // What is trained and how it is labelled are untouched: only the trials' worlds are.
        assert_eq!(randomised.learned_variant(), paper.learned_variant());
        let e = CampaignSpec::from_toml(&text.replace("mass = [0.5, 2.0]", "mass = [0.1, 2.0]"))
            .unwrap_err();
        assert!(e.to_string().contains("eval.randomise.mass"), "{e}");
        let mut nominal = paper.clone();
        nominal.eval.randomise = Some(Randomisation::NONE);
        assert!(nominal.features().is_empty());
    }

    /// `[mdp] cost = "per-travel"`: through TOML and the wire, a feature of its own (an older
    /// worker would solve with the paper's cost), named in the expert's and the learned
    /// policy's variants; the paper's cost is not written, and an unknown cost is refused.
    #[test]
    fn a_per_travel_cost_goes_through_toml_and_the_wire_and_names_its_variants() {
        let paper = CampaignSpec::paper();
        assert!(!paper.to_toml().contains("cost"));
        assert_eq!(paper.to_proto().mdp.unwrap().cost, "");
        let text = paper
            .to_toml()
            .replace("[mdp]\n", "[mdp]\ncost = \"per-travel\"\n");
        let travel = CampaignSpec::from_toml(&text).unwrap();
        assert_eq!(travel.mdp.cost, PushCost::PerTravel);
        assert_eq!(CampaignSpec::from_toml(&travel.to_toml()).unwrap(), travel);
        assert_eq!(
            CampaignSpec::from_proto(&travel.to_proto()).unwrap(),
            travel
        );
        assert_eq!(travel.features(), ["per-travel-cost"]);
        assert!(paper.features().is_empty());
        let expert = travel.expert_variant().unwrap();
        assert_eq!(expert, "charged -1 per 3 cm of commanded travel");
        assert_eq!(
            travel.learned_variant().unwrap(),
            format!("{PAPER_VARIANT}, labelled by an expert {expert}")
        );
        let mut both = travel.clone();
        both.mdp.randomise = Some(Randomisation {
            centre_of_mass_shift: 0.5,
            ..Randomisation::NONE
        });
        assert_eq!(CampaignSpec::from_toml(&both.to_toml()).unwrap(), both);
        assert!(
            both.expert_variant()
                .unwrap()
                .ends_with("of the half-sides, charged -1 per 3 cm of commanded travel"),
            "{:?}",
            both.expert_variant()
        );
        // TOML names the line and the costs there are.
        let e = CampaignSpec::from_toml(&text.replace("per-travel", "per-metre")).unwrap_err();
        assert!(
            e.to_string()
                .contains("expected `per-push` or `per-travel`"),
            "{e}"
        );
        let mut wire = travel.to_proto();
        wire.mdp.as_mut().unwrap().cost = "per-metre".into();
        let e = CampaignSpec::from_proto(&wire).unwrap_err();
        assert!(e.to_string().contains("mdp.cost"), "{e}");
    }

    #[test]
    fn the_head_goes_through_toml_and_the_wire_and_names_the_variant() {
        let mut s = CampaignSpec::smoke();
        assert_eq!(s.train.unwrap().variant(), PAPER_VARIANT);
        s.train.as_mut().unwrap().head = Head::Classification;
        let text = s.to_toml();
        assert!(text.contains("head = \"classification\""), "{text}");
        assert_eq!(CampaignSpec::from_toml(&text).unwrap(), s);
        assert_eq!(CampaignSpec::from_proto(&s.to_proto()).unwrap(), s);
        assert_eq!(s.train.unwrap().variant(), CLASSIFICATION_VARIANT);
        // Left out, it is the paper's regression, and such a spec's TOML does not name it (so
        // the bytes, and the sha256 reports name, of every earlier spec are unchanged).
        assert!(!CampaignSpec::paper().to_toml().contains("head"));
        let e = CampaignSpec::from_toml(&text.replace("\"classification\"", "\"softmax\""))
            .unwrap_err();
        assert!(e.to_string().contains("softmax"), "{e}");
        let mut p = s.to_proto();
        p.train.as_mut().unwrap().head = "softmax".into();
        assert_eq!(
            CampaignSpec::from_proto(&p).unwrap_err().field,
            "train.head"
        );
    }

    #[test]
    fn a_spec_uses_a_feature_only_when_it_changes_what_jobs_do() {
        let mut s = CampaignSpec::smoke();
        assert!(s.features().is_empty());
        s.rollouts.randomise = Some(Randomisation::NONE);
        assert!(
            s.features().is_empty(),
            "a nominal randomisation changes nothing"
        );
        s.rollouts.randomise = Some(Randomisation {
            table_friction: [0.7, 1.3],
            ..Randomisation::NONE
        });
        assert_eq!(s.features(), ["randomise"]);
        s.shape = Shape::Capsule;
        assert_eq!(s.features(), ["randomise", "shape"]);
        s.rollouts.randomise = Some(Randomisation {
            mass: [0.5, 2.0],
            ..Randomisation::NONE
        });
        assert_eq!(s.features(), ["randomise", "shape", "randomise-mass"]);
        s.rollouts.randomise = None;
        assert_eq!(s.features(), ["shape"]);
    }

    #[test]
    fn the_shape_goes_through_toml_and_the_wire_and_a_cuboid_spec_does_not_name_it() {
        let mut s = CampaignSpec::smoke();
        s.shape = Shape::Ellipsoid;
        let text = s.to_toml();
        assert!(text.contains("shape = \"ellipsoid\""), "{text}");
        assert_eq!(CampaignSpec::from_toml(&text).unwrap(), s);
        assert_eq!(s.to_proto().shape, "ellipsoid");
        assert_eq!(CampaignSpec::from_proto(&s.to_proto()).unwrap(), s);
        // The cuboid is the default: left out of the TOML and of the wire.
        assert!(!CampaignSpec::paper().to_toml().contains("shape"));
        assert_eq!(CampaignSpec::paper().to_proto().shape, "");
        let cuboid = text.replace("\"ellipsoid\"", "\"cuboid\"");
        assert_eq!(
            CampaignSpec::from_toml(&cuboid).unwrap().shape,
            Shape::Cuboid
        );
        let e = CampaignSpec::from_toml(&text.replace("\"ellipsoid\"", "\"ball\"")).unwrap_err();
        assert!(e.to_string().contains("ball"), "{e}");
        let mut p = s.to_proto();
        p.shape = "ball".into();
        let e = CampaignSpec::from_proto(&p).unwrap_err();
        assert_eq!(e.field, "shape");
        assert!(e.message.contains("ellipsoid"), "{e}");
    }

    #[test]
    fn a_cosine_schedule_starts_at_the_rate_and_ends_near_zero() {
        let c = LrSchedule::Cosine;
        assert_eq!(c.factor(1, 100), 1.0);
        assert!((c.factor(51, 100) - 0.5).abs() < 1e-12);
        assert!(c.factor(100, 100) < 1e-3 && c.factor(100, 100) > 0.0);
        assert!((1..100).all(|k| c.factor(k + 1, 100) < c.factor(k, 100)));
        assert_eq!(LrSchedule::Constant.factor(77, 100), 1.0);
    }

    /// The seeds are pinned to values computed outside Rust (sha256 of the little-endian seed
    /// and the key, first 8 bytes little-endian), so a change of the key format or of
    /// `derive_seed` shows here; the other fields come from their own spec fields.
    #[test]
    fn protocols_are_pinned_per_size_and_seed() {
        use pushgen_core::EvalProtocol;
        let mut spec = CampaignSpec::smoke();
        spec.rollouts.max_steps = 25;
        spec.eval.push_budget = 40;
        let (trained, novel) = (spec.training_sizes[0], spec.novel_sizes[0]);
        assert_eq!(
            (trained.to_string(), novel.to_string()),
            ("6x14".into(), "5x13".into())
        );
        let harness = EvalProtocol::default();
        assert_eq!(
            spec.rollout_protocol(trained),
            EvalProtocol {
                trials: 8,
                seed: 3_278_697_736_786_816_063,
                push_budget: 25,
                ..harness
            }
        );
        assert_eq!(
            spec.evaluation_protocol(trained),
            EvalProtocol {
                trials: 5,
                seed: 5_049_868_530_869_174_577,
                push_budget: 40,
                ..harness
            }
        );
        assert_eq!(
            spec.evaluation_protocol(novel).seed,
            4_951_709_846_207_258_804
        );
        assert_eq!(spec.rollout_protocol(novel).seed, 6_376_070_356_742_479_498);
        let reseeded = CampaignSpec { seed: 2, ..spec };
        assert_eq!(
            reseeded.evaluation_protocol(trained).seed,
            2_756_104_287_816_064_775
        );
        assert_eq!(
            reseeded.rollout_protocol(trained).seed,
            154_726_172_920_615_143
        );
    }

    /// Regression found by fuzzing (`pushgen-fuzz run spec-wire`): a size within the 1e-9 m
    /// that validation tolerates was kept as sent, so the spec did not read back from its own
    /// TOML, and two campaigns with different sides shared the size's keys.
    #[test]
    fn sizes_off_by_a_rounding_are_read_as_the_size_their_label_names() {
        let mut p = CampaignSpec::smoke().to_proto();
        p.novel_sizes[0].long_m = 0.12999999995998224;
        let spec = CampaignSpec::from_proto(&p).unwrap();
        assert_eq!(spec, CampaignSpec::smoke());
        assert_eq!(CampaignSpec::from_toml(&spec.to_toml()).unwrap(), spec);
        let text = CampaignSpec::smoke()
            .to_toml()
            .replace("\"5x13\"", "\"5.0000000001x13\"");
        assert_eq!(
            CampaignSpec::from_toml(&text).unwrap(),
            CampaignSpec::smoke()
        );
        // A size finer than 0.01 cm is still refused, not rounded.
        p.novel_sizes[0].long_m = 0.13001;
        let e = CampaignSpec::from_proto(&p).unwrap_err();
        assert_eq!(e.field, "novel_sizes[0]");
    }
}
