//! The sections of a campaign spec: `[mdp]`, `[rollouts]`, `[eval]` and `[train]`, each with
//! its defaults and a validation that names the field and its allowed range.

use super::SpecError;
use pushgen_core::{CuboidSize, PushCost, Randomisation, StateSpace};
use serde::{Deserialize, Serialize};

/// The discretised MDP of the expert (see `pushgen_core::state_space` and `pushgen_sim::mdp`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MdpSpec {
    /// Grid cell side of the relative fingertip position, m, in [0.002, 0.05].
    pub resolution_m: f64,
    /// Half width of the grid, m, in [0.05, 1.0]; `2 * bound_m / resolution_m` must be whole.
    pub bound_m: f64,
    /// Orientation bins over [0, 180) degrees: a multiple of 12 in [12, 360].
    pub ori_bins: u32,
    /// Continuous samples per (state, action), in [1, 1000].
    pub samples_per_state_action: u32,
    /// States per `transitions` job, >= 1.
    pub states_per_job: u32,
    /// What value iteration charges a push: `"per-push"` (the paper's -1 a push, the default)
    /// or `"per-travel"` (-1 per 3 cm of commanded travel, an expert that travels less). A
    /// plain value, so it comes before the `randomise` table. Left at the paper's, the TOML
    /// does not name it (earlier specs keep their bytes).
    #[serde(default, skip_serializing_if = "PushCost::is_paper")]
    pub cost: PushCost,
    /// A robust expert (`[mdp.randomise]`, the ranges of `[rollouts.randomise]` without
    /// `sensor_noise`): each transition sample is pushed under physics drawn from these
    /// ranges, so the expert plans for the whole range rather than the uniform object. Left
    /// out, the TOML does not name it (earlier specs keep their bytes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub randomise: Option<Randomisation>,
}

impl Default for MdpSpec {
    /// The simulator's default MDP (1 cm over +-32 cm, 36 bins: 147,456 states), 4 samples,
    /// 9 transitions jobs per size.
    fn default() -> Self {
        let s = StateSpace::default();
        Self {
            resolution_m: s.cell,
            bound_m: s.x_max,
            ori_bins: s.ori_bins as u32,
            samples_per_state_action: 4,
            states_per_job: 16_384,
            randomise: None,
            cost: PushCost::PerPush,
        }
    }
}

impl MdpSpec {
    /// The simulator's state space.
    pub fn state_space(&self) -> StateSpace {
        StateSpace {
            x_min: -self.bound_m,
            x_max: self.bound_m,
            y_min: -self.bound_m,
            y_max: self.bound_m,
            cell: self.resolution_m,
            ori_bins: self.ori_bins as usize,
        }
    }

    /// Number of MDP states.
    pub fn states(&self) -> u64 {
        self.state_space().len() as u64
    }

    /// The state ranges of the `transitions` jobs of one size, in order.
    pub fn state_ranges(&self) -> Vec<(u64, u64)> {
        ranges(self.states(), self.states_per_job as u64)
    }

    /// How many `transitions` jobs one size has: `state_ranges().len()`, without building them.
    pub fn transitions_jobs_per_size(&self) -> usize {
        range_count(self.states(), self.states_per_job as u64)
    }

    pub(super) fn validate(&self) -> Result<(), SpecError> {
        let r = self.resolution_m;
        if !(r.is_finite() && (0.002..=0.05).contains(&r)) {
            return Err(SpecError::new(
                "mdp.resolution_m",
                format!("{r} m is outside [0.002, 0.05] m"),
            ));
        }
        let b = self.bound_m;
        if !(b.is_finite() && (0.05..=1.0).contains(&b)) {
            return Err(SpecError::new(
                "mdp.bound_m",
                format!("{b} m is outside [0.05, 1.0] m"),
            ));
        }
        let cells = 2.0 * b / r;
        if (cells - cells.round()).abs() > 1e-6 {
            return Err(SpecError::new(
                "mdp.bound_m",
                format!("2 * bound_m / resolution_m = {cells:.4} must be a whole number of cells"),
            ));
        }
        if cells.round() > 2000.0 {
            return Err(SpecError::new(
                "mdp.resolution_m",
                format!("{} cells per axis; at most 2000 allowed", cells.round()),
            ));
        }
        let o = self.ori_bins;
        if !(12..=360).contains(&o) || !o.is_multiple_of(12) {
            return Err(SpecError::new(
                "mdp.ori_bins",
                format!("{o} must be a multiple of 12 in [12, 360]"),
            ));
        }
        let n = self.samples_per_state_action;
        if !(1..=1000).contains(&n) {
            return Err(SpecError::new(
                "mdp.samples_per_state_action",
                format!("{n} is outside [1, 1000]"),
            ));
        }
        if self.states_per_job == 0 {
            return Err(SpecError::new(
                "mdp.states_per_job",
                format!("0 is outside [1, {}]", u32::MAX),
            ));
        }
        if let Some(r) = &self.randomise {
            if r.sensor_noise != [0.0, 0.0] {
                return Err(SpecError::new(
                    "mdp.randomise.sensor_noise",
                    "the transition table sees no camera: leave it out (randomise the \
                     rollouts' sensor in [rollouts.randomise])",
                ));
            }
            r.validate()
                .map_err(|e| SpecError::new(format!("mdp.randomise.{}", e.field), e.message))?;
        }
        Ok(())
    }
}

/// Expert rollouts (image/action shards).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RolloutSpec {
    /// Sequences per training size, in [1, 1000000].
    pub sequences_per_size: u32,
    /// Sequences per `rollouts` job (one shard each), in [1, sequences_per_size].
    pub sequences_per_job: u32,
    /// Pushes after which a sequence is cut off, in [1, 1000].
    pub max_steps: u32,
    /// Domain randomisation of each sequence's sensor noise and friction
    /// (`[rollouts.randomise]`); left out, every sequence is seen by the perfect sensor in the
    /// nominal world, and the spec's TOML does not name it (earlier specs keep their bytes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub randomise: Option<Randomisation>,
}

impl Default for RolloutSpec {
    fn default() -> Self {
        Self {
            sequences_per_size: 100,
            sequences_per_job: 25,
            max_steps: 50,
            randomise: None,
        }
    }
}

impl RolloutSpec {
    /// The sequence ranges of the `rollouts` jobs of one size, in order.
    pub fn sequence_ranges(&self) -> Vec<(u64, u64)> {
        ranges(
            self.sequences_per_size as u64,
            self.sequences_per_job as u64,
        )
    }

    /// How many `rollouts` jobs one size has: `sequence_ranges().len()`, without building them.
    pub fn rollouts_jobs_per_size(&self) -> usize {
        range_count(
            self.sequences_per_size as u64,
            self.sequences_per_job as u64,
        )
    }

    pub(super) fn validate(&self) -> Result<(), SpecError> {
        let n = self.sequences_per_size;
        if !(1..=1_000_000).contains(&n) {
            return Err(SpecError::new(
                "rollouts.sequences_per_size",
                format!("{n} is outside [1, 1000000]"),
            ));
        }
        let j = self.sequences_per_job;
        if !(1..=n).contains(&j) {
            return Err(SpecError::new(
                "rollouts.sequences_per_job",
                format!("{j} is outside [1, {n}] (at most sequences_per_size)"),
            ));
        }
        let m = self.max_steps;
        if !(1..=1000).contains(&m) {
            return Err(SpecError::new(
                "rollouts.max_steps",
                format!("{m} is outside [1, 1000]"),
            ));
        }
        if let Some(r) = &self.randomise {
            r.validate().map_err(|e| {
                SpecError::new(format!("rollouts.randomise.{}", e.field), e.message)
            })?;
        }
        Ok(())
    }
}

/// Closed-loop evaluation (see `pushgen_sim::evaluation`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalSpec {
    /// Seeded trials per (policy, size), in [1, 100000].
    pub trials_per_size: u32,
    /// Pushes allowed per trial, in [1, 1000].
    pub push_budget: u32,
    /// Per-trial conditions (`[eval.randomise]`, the ranges of `[rollouts.randomise]`): trial
    /// i of every policy and size runs in the physics and is seen by the sensor drawn for its
    /// index, as `pushgen eval --randomise` does. Left out, every trial runs in the nominal
    /// world and the TOML does not name it (earlier specs keep their bytes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub randomise: Option<Randomisation>,
}

impl Default for EvalSpec {
    /// The paper's 50 trials and the simulator's 50-push budget.
    fn default() -> Self {
        let p = pushgen_core::EvalProtocol::default();
        Self {
            trials_per_size: p.trials as u32,
            push_budget: p.push_budget as u32,
            randomise: None,
        }
    }
}

impl EvalSpec {
    /// The per-trial conditions of the campaign's evaluations: `[eval.randomise]`, or
    /// [`Randomisation::NONE`] (every trial in the nominal world) when it is left out.
    pub fn trial_randomisation(&self) -> Randomisation {
        self.randomise.unwrap_or(Randomisation::NONE)
    }

    pub(super) fn validate(&self) -> Result<(), SpecError> {
        let t = self.trials_per_size;
        if !(1..=100_000).contains(&t) {
            return Err(SpecError::new(
                "eval.trials_per_size",
                format!("{t} is outside [1, 100000]"),
            ));
        }
        let b = self.push_budget;
        if !(1..=1000).contains(&b) {
            return Err(SpecError::new(
                "eval.push_budget",
                format!("{b} is outside [1, 1000]"),
            ));
        }
        if let Some(r) = &self.randomise {
            r.validate()
                .map_err(|e| SpecError::new(format!("eval.randomise.{}", e.field), e.message))?;
        }
        Ok(())
    }
}

/// The most optimiser steps a spec may ask for.
pub const MAX_TRAIN_STEPS: u64 = 100_000_000;

/// CNN training settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainSpec {
    /// Optimiser steps, in [1, [`MAX_TRAIN_STEPS`]].
    pub steps: u64,
    /// Samples per step, in [1, 65536].
    pub batch_size: u32,
    /// Adam's learning rate, in (0, 1].
    pub learning_rate: f64,
    /// Checkpoint period in steps, in [1, steps].
    pub checkpoint_every: u64,
    /// Fraction of sequences held out for validation, in [0, 0.5].
    pub validation_fraction: f64,
    /// Trainer threads, 0 = all cores, at most 1024.
    pub threads: u32,
    /// How the learning rate changes over the steps (`constant` when left out).
    #[serde(default, skip_serializing_if = "LrSchedule::is_constant")]
    pub lr_schedule: LrSchedule,
    /// What the network outputs and what it is trained to match (`regression` when left
    /// out: the paper's).
    #[serde(default, skip_serializing_if = "Head::is_regression")]
    pub head: Head,
}

/// What the network outputs, how it is trained and how its output becomes a push.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Head {
    /// The paper's: the 2-D push displacement, regressed with a mean squared error.
    #[default]
    Regression,
    /// Eight logits, one per push action, trained with cross-entropy on the expert's action,
    /// and a 2-D direction trained (MSE) on the perpendicular pushes only. The policy pushes
    /// the most likely action's displacement; for the perpendicular push, whose direction
    /// depends on the cuboid's pose, that is the direction output at the action's 3 cm.
    Classification,
}

impl Head {
    /// Whether it is [`Head::Regression`].
    pub fn is_regression(&self) -> bool {
        *self == Self::Regression
    }

    /// Its name in a spec.
    pub fn name(self) -> &'static str {
        match self {
            Self::Regression => "regression",
            Self::Classification => "classification",
        }
    }

    /// The head named `name` (empty is `regression`).
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "" | "regression" => Some(Self::Regression),
            "classification" => Some(Self::Classification),
            _ => None,
        }
    }
}

/// How the learning rate changes over a run's steps.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    /// `learning_rate` at every step (the paper's).
    #[default]
    Constant,
    /// Half a cosine from `learning_rate` at the first step down to 0 after the last: late
    /// checkpoints move less, so the one a campaign evaluates is not a matter of luck.
    Cosine,
}

impl LrSchedule {
    /// Whether it is [`LrSchedule::Constant`].
    pub fn is_constant(&self) -> bool {
        *self == Self::Constant
    }

    /// Its name in a spec.
    pub fn name(self) -> &'static str {
        match self {
            Self::Constant => "constant",
            Self::Cosine => "cosine",
        }
    }

    /// The schedule named `name` (empty is `constant`).
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "" | "constant" => Some(Self::Constant),
            "cosine" => Some(Self::Cosine),
            _ => None,
        }
    }

    /// The learning rate's multiplier for optimiser step `step` (1-based) of `total`.
    pub fn factor(self, step: u64, total: u64) -> f64 {
        match self {
            Self::Constant => 1.0,
            Self::Cosine => {
                let done = step.saturating_sub(1) as f64 / total.max(1) as f64;
                0.5 * (1.0 + (std::f64::consts::PI * done.min(1.0)).cos())
            }
        }
    }
}

impl Default for TrainSpec {
    fn default() -> Self {
        Self {
            steps: 5_000,
            batch_size: 64,
            learning_rate: 1e-3,
            checkpoint_every: 1_000,
            validation_fraction: 0.1,
            threads: 0,
            lr_schedule: LrSchedule::Constant,
            head: Head::Regression,
        }
    }
}

/// The learned policy as the paper trains it: the CNN regresses the 2-D push with a mean
/// squared error, on the expert's rollouts only.
pub const PAPER_VARIANT: &str = "paper: 2-D push regression (MSE) on expert rollouts";

/// The learned policy with [`Head::Classification`], on the expert's rollouts only.
pub const CLASSIFICATION_VARIANT: &str = "pushgen: 8-action classification (cross-entropy) + perpendicular direction, on expert rollouts";

impl TrainSpec {
    /// Which learned policy these settings train, as reports name its column: settings that
    /// change the recipe (not just its hyper-parameters) get their own name here.
    pub fn variant(&self) -> &'static str {
        match self.head {
            Head::Regression => PAPER_VARIANT,
            Head::Classification => CLASSIFICATION_VARIANT,
        }
    }

    pub(super) fn validate(&self) -> Result<(), SpecError> {
        let s = self.steps;
        if !(1..=MAX_TRAIN_STEPS).contains(&s) {
            return Err(SpecError::new(
                "train.steps",
                format!("{s} is outside [1, {MAX_TRAIN_STEPS}]"),
            ));
        }
        let b = self.batch_size;
        if !(1..=65_536).contains(&b) {
            return Err(SpecError::new(
                "train.batch_size",
                format!("{b} is outside [1, 65536]"),
            ));
        }
        let lr = self.learning_rate;
        if !(lr.is_finite() && lr > 0.0 && lr <= 1.0) {
            return Err(SpecError::new(
                "train.learning_rate",
                format!("{lr} is outside (0, 1]"),
            ));
        }
        let c = self.checkpoint_every;
        if !(1..=s).contains(&c) {
            return Err(SpecError::new(
                "train.checkpoint_every",
                format!("{c} is outside [1, {s}] (at most train.steps)"),
            ));
        }
        let v = self.validation_fraction;
        if !(v.is_finite() && (0.0..=0.5).contains(&v)) {
            return Err(SpecError::new(
                "train.validation_fraction",
                format!("{v} is outside [0, 0.5]"),
            ));
        }
        if self.threads > 1024 {
            return Err(SpecError::new(
                "train.threads",
                format!("{} is outside [0, 1024] (0 = all cores)", self.threads),
            ));
        }
        Ok(())
    }
}

/// Most DAgger rounds a spec may ask for.
pub const MAX_DAGGER_ROUNDS: u32 = 20;

/// DAgger rounds after the first training (`[dagger]`; needs `[train]`). Round `r` rolls the
/// learned policy of round `r - 1` out from `sequences_per_size` seeded starts of every
/// training size, labels every state it visits with the expert's action (its own pushes are
/// what the world carries out), adds the pairs as shards and trains `steps` more steps on
/// every shard so far, starting from round `r - 1`'s checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DaggerSpec {
    /// Rounds, in [1, [`MAX_DAGGER_ROUNDS`]].
    pub rounds: u32,
    /// Learned-policy sequences per training size and round, in [1, 1000000].
    pub sequences_per_size: u32,
    /// Sequences per `dagger` job (one shard each), in [1, sequences_per_size].
    pub sequences_per_job: u32,
    /// Optimiser steps of each round's training, in [1, [`MAX_TRAIN_STEPS`]]; the learning
    /// rate's schedule runs again over them.
    pub steps: u64,
    /// Adam's learning rate at a round's first step, in (0, 1]; left out (0 on the wire),
    /// the `[train]` section's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learning_rate: Option<f64>,
    /// Sizes the learned policy is also rolled out on, besides the training sizes (none a
    /// training or novel size, at most [`super::MAX_SIZES`]): each gets an MDP expert of its
    /// own to label the states. Left out (empty, and then not written), the training sizes
    /// only, as before the field existed.
    #[serde(
        with = "super::sizes_cm",
        default,
        skip_serializing_if = "Vec::is_empty"
    )]
    pub extra_sizes: Vec<CuboidSize>,
}

impl Default for DaggerSpec {
    fn default() -> Self {
        Self {
            rounds: 1,
            sequences_per_size: 100,
            sequences_per_job: 25,
            steps: 1_000,
            learning_rate: None,
            extra_sizes: Vec::new(),
        }
    }
}

impl DaggerSpec {
    /// The sequence ranges of one size's `dagger` jobs in a round, in order.
    pub fn sequence_ranges(&self) -> Vec<(u64, u64)> {
        ranges(
            self.sequences_per_size as u64,
            self.sequences_per_job as u64,
        )
    }

    /// How many `dagger` jobs one size has in a round, without building them.
    pub fn jobs_per_size(&self) -> usize {
        range_count(
            self.sequences_per_size as u64,
            self.sequences_per_job as u64,
        )
    }

    /// The learning rate of a round's first step, given the `[train]` section's.
    pub fn learning_rate_or(&self, train: f64) -> f64 {
        self.learning_rate.unwrap_or(train)
    }

    pub(super) fn validate(&self) -> Result<(), SpecError> {
        let r = self.rounds;
        if !(1..=MAX_DAGGER_ROUNDS).contains(&r) {
            return Err(SpecError::new(
                "dagger.rounds",
                format!("{r} is outside [1, {MAX_DAGGER_ROUNDS}]"),
            ));
        }
        let n = self.sequences_per_size;
        if !(1..=1_000_000).contains(&n) {
            return Err(SpecError::new(
                "dagger.sequences_per_size",
                format!("{n} is outside [1, 1000000]"),
            ));
        }
        let j = self.sequences_per_job;
        if !(1..=n).contains(&j) {
            return Err(SpecError::new(
                "dagger.sequences_per_job",
                format!("{j} is outside [1, {n}] (at most sequences_per_size)"),
            ));
        }
        let s = self.steps;
        if !(1..=MAX_TRAIN_STEPS).contains(&s) {
            return Err(SpecError::new(
                "dagger.steps",
                format!("{s} is outside [1, {MAX_TRAIN_STEPS}]"),
            ));
        }
        if let Some(lr) = self.learning_rate
            && !(lr.is_finite() && lr > 0.0 && lr <= 1.0)
        {
            return Err(SpecError::new(
                "dagger.learning_rate",
                format!("{lr} is outside (0, 1]"),
            ));
        }
        Ok(())
    }
}

/// The number of ranges [`ranges`] splits `total` into.
fn range_count(total: u64, per: u64) -> usize {
    total.div_ceil(per.max(1)) as usize
}

/// Splits `0..total` into consecutive ranges of `per` (the last may be shorter).
fn ranges(total: u64, per: u64) -> Vec<(u64, u64)> {
    let per = per.max(1);
    (0..total.div_ceil(per))
        .map(|i| (i * per, ((i + 1) * per).min(total)))
        .collect()
}
