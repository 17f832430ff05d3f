//! Typed job parameters, their key stems, and seed derivation: the service contract's
//! "Determinism and seeds" section as pure functions, so workers, trainers and the coordinator
//! agree on every job's name and seed.
//!
//! A job's key stem is unique within its campaign, names the job in logs and the store, and is
//! the `job_key` its seed derives from. The storage keys of what a job writes are built in one
//! place, `pushgen_artifacts::keys`; for the jobs with one output that key is
//! `campaigns/{id}/` + stem + extension (pinned by a test in the worker crate):
//!
//! | job | stem | output |
//! | --- | --- | --- |
//! | transitions | `transitions/{size}/{begin:06}-{end:06}` | `.pgt` |
//! | solve | `experts/{size}/expert` | `.pge` |
//! | rollouts | `shards/{size}/{begin:06}-{end:06}` | `.safetensors` |
//! | evaluate | `eval/{policy}/{size}` | `.json` |
//! | train | `checkpoints` (round 0), `checkpoints/dagger-{round}` | `checkpoints/step-{step:08}-{sha16}.safetensors` and `.json` (a DAgger round's steps continue its parent's count) |
//! | dagger | `shards/dagger-{round}/{size}/{begin:06}-{end:06}` | `.safetensors` |
//! | report | `report` | `report/table1.*`, `report/*.png`, `manifest.json` |

use crate::spec::{SpecError, size_from_proto, size_to_proto};
use crate::v1;
use pushgen_core::CuboidSize;
pub use pushgen_core::derive_seed;
pub use pushgen_core::keys::campaign_prefix;

impl v1::EvalPolicy {
    /// Lowercase name used in keys and stage names: `baseline`, `expert`, `learned`.
    pub fn name(self) -> &'static str {
        match self {
            v1::EvalPolicy::Unspecified => "unspecified",
            v1::EvalPolicy::Baseline => "baseline",
            v1::EvalPolicy::Expert => "expert",
            v1::EvalPolicy::Learned => "learned",
        }
    }
    /// The inverse of [`v1::EvalPolicy::name`].
    pub fn from_name(name: &str) -> Option<Self> {
        Some(match name {
            "baseline" => v1::EvalPolicy::Baseline,
            "expert" => v1::EvalPolicy::Expert,
            "learned" => v1::EvalPolicy::Learned,
            _ => return None,
        })
    }
}

impl v1::SizeSplit {
    /// Lowercase name: `training`, `novel`.
    pub fn name(self) -> &'static str {
        match self {
            v1::SizeSplit::Unspecified => "unspecified",
            v1::SizeSplit::Training => "training",
            v1::SizeSplit::Novel => "novel",
        }
    }
}

impl v1::JobKind {
    /// Lowercase name: `transitions`, `solve`, `rollouts`, `train`, `evaluate`, `report`,
    /// `dagger`, `noop`.
    pub fn name(self) -> &'static str {
        match self {
            v1::JobKind::Unspecified => "unspecified",
            v1::JobKind::Transitions => "transitions",
            v1::JobKind::Solve => "solve",
            v1::JobKind::Rollouts => "rollouts",
            v1::JobKind::Train => "train",
            v1::JobKind::Evaluate => "evaluate",
            v1::JobKind::Report => "report",
            v1::JobKind::Dagger => "dagger",
            v1::JobKind::Noop => "noop",
        }
    }
    /// The inverse of [`v1::JobKind::name`].
    pub fn from_name(name: &str) -> Option<Self> {
        Some(match name {
            "transitions" => v1::JobKind::Transitions,
            "solve" => v1::JobKind::Solve,
            "rollouts" => v1::JobKind::Rollouts,
            "train" => v1::JobKind::Train,
            "evaluate" => v1::JobKind::Evaluate,
            "report" => v1::JobKind::Report,
            "dagger" => v1::JobKind::Dagger,
            "noop" => v1::JobKind::Noop,
            _ => return None,
        })
    }
}

impl v1::CampaignState {
    /// Lowercase name: `queued`, `running`, `succeeded`, `failed`, `cancelled`.
    pub fn name(self) -> &'static str {
        match self {
            v1::CampaignState::Unspecified => "unspecified",
            v1::CampaignState::Queued => "queued",
            v1::CampaignState::Running => "running",
            v1::CampaignState::Succeeded => "succeeded",
            v1::CampaignState::Failed => "failed",
            v1::CampaignState::Cancelled => "cancelled",
        }
    }
    /// Whether no more changes will happen.
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            v1::CampaignState::Succeeded | v1::CampaignState::Failed | v1::CampaignState::Cancelled
        )
    }
}

impl v1::JobState {
    /// Lowercase name: `blocked`, `ready`, `leased`, `succeeded`, `failed`, `cancelled`.
    pub fn name(self) -> &'static str {
        match self {
            v1::JobState::Unspecified => "unspecified",
            v1::JobState::Blocked => "blocked",
            v1::JobState::Ready => "ready",
            v1::JobState::Leased => "leased",
            v1::JobState::Succeeded => "succeeded",
            v1::JobState::Failed => "failed",
            v1::JobState::Cancelled => "cancelled",
        }
    }
}

/// A job's typed parameters (the Rust side of `v1::JobParams`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum JobParams {
    /// Estimate transitions of states `[state_begin, state_end)` of one size.
    Transitions {
        /// The cuboid.
        size: CuboidSize,
        /// First state.
        state_begin: u64,
        /// One past the last state.
        state_end: u64,
    },
    /// Merge a size's transitions and solve the MDP.
    Solve {
        /// The cuboid.
        size: CuboidSize,
    },
    /// Roll the expert out over sequences `[sequence_begin, sequence_end)` of one size.
    Rollouts {
        /// The cuboid.
        size: CuboidSize,
        /// First sequence.
        sequence_begin: u64,
        /// One past the last sequence.
        sequence_end: u64,
    },
    /// Train the CNN: round 0 on the expert's rollouts, DAgger round `r` resumed from round
    /// `r - 1` on every shard so far.
    Train {
        /// The DAgger round (0: the first training).
        round: u32,
    },
    /// DAgger round `round`: roll the learned policy out over sequences
    /// `[sequence_begin, sequence_end)` of one size and label each state with the expert's
    /// action.
    Dagger {
        /// The round, from 1.
        round: u32,
        /// The cuboid.
        size: CuboidSize,
        /// First sequence.
        sequence_begin: u64,
        /// One past the last sequence.
        sequence_end: u64,
    },
    /// Evaluate a policy on a size.
    Evaluate {
        /// The policy.
        policy: v1::EvalPolicy,
        /// The cuboid.
        size: CuboidSize,
        /// Training or novel size.
        split: v1::SizeSplit,
    },
    /// Write the report and the manifest.
    Report,
    /// A benchmark no-op job, numbered.
    Noop {
        /// Its number (only for its key).
        index: u64,
    },
}

impl JobParams {
    /// The job kind.
    pub fn kind(&self) -> v1::JobKind {
        match self {
            JobParams::Transitions { .. } => v1::JobKind::Transitions,
            JobParams::Solve { .. } => v1::JobKind::Solve,
            JobParams::Rollouts { .. } => v1::JobKind::Rollouts,
            JobParams::Train { .. } => v1::JobKind::Train,
            JobParams::Dagger { .. } => v1::JobKind::Dagger,
            JobParams::Evaluate { .. } => v1::JobKind::Evaluate,
            JobParams::Report => v1::JobKind::Report,
            JobParams::Noop { .. } => v1::JobKind::Noop,
        }
    }

    /// The stage the job belongs to: the kind's name, or `evaluate/{policy}`.
    pub fn stage(&self) -> String {
        match self {
            JobParams::Evaluate { policy, .. } => format!("evaluate/{}", policy.name()),
            other => other.kind().name().to_string(),
        }
    }

    /// The artifact-key stem (and seed key) of the job; see the module table.
    pub fn key_stem(&self) -> String {
        match self {
            JobParams::Transitions {
                size,
                state_begin,
                state_end,
            } => format!("transitions/{size}/{state_begin:06}-{state_end:06}"),
            JobParams::Solve { size } => format!("experts/{size}/expert"),
            JobParams::Rollouts {
                size,
                sequence_begin,
                sequence_end,
            } => format!("shards/{size}/{sequence_begin:06}-{sequence_end:06}"),
            JobParams::Train { round: 0 } => "checkpoints".to_string(),
            JobParams::Train { round } => format!("checkpoints/dagger-{round}"),
            JobParams::Dagger {
                round,
                size,
                sequence_begin,
                sequence_end,
            } => format!("shards/dagger-{round}/{size}/{sequence_begin:06}-{sequence_end:06}"),
            JobParams::Evaluate { policy, size, .. } => format!("eval/{}/{size}", policy.name()),
            JobParams::Report => "report".to_string(),
            JobParams::Noop { index } => format!("noop/{index:08}"),
        }
    }

    /// The job's seed: `derive_seed(campaign_seed, key_stem)`.
    pub fn seed(&self, campaign_seed: u64) -> u64 {
        derive_seed(campaign_seed, &self.key_stem())
    }

    /// The wire message.
    pub fn to_proto(&self) -> v1::JobParams {
        use v1::job_params::Params;
        let p = match *self {
            JobParams::Transitions {
                size,
                state_begin,
                state_end,
            } => Params::Transitions(v1::TransitionsParams {
                size: Some(size_to_proto(&size)),
                state_begin,
                state_end,
            }),
            JobParams::Solve { size } => Params::Solve(v1::SolveParams {
                size: Some(size_to_proto(&size)),
            }),
            JobParams::Rollouts {
                size,
                sequence_begin,
                sequence_end,
            } => Params::Rollouts(v1::RolloutsParams {
                size: Some(size_to_proto(&size)),
                sequence_begin,
                sequence_end,
            }),
            JobParams::Train { round } => Params::Train(v1::TrainParams { round }),
            JobParams::Dagger {
                round,
                size,
                sequence_begin,
                sequence_end,
            } => Params::Dagger(v1::DaggerParams {
                round,
                size: Some(size_to_proto(&size)),
                sequence_begin,
                sequence_end,
            }),
            JobParams::Evaluate {
                policy,
                size,
                split,
            } => Params::Evaluate(v1::EvaluateParams {
                policy: policy as i32,
                size: Some(size_to_proto(&size)),
                split: split as i32,
            }),
            JobParams::Report => Params::Report(v1::ReportParams {}),
            JobParams::Noop { .. } => Params::Noop(v1::NoopParams {}),
        };
        v1::JobParams { params: Some(p) }
    }

    /// From the wire message (a `noop` comes back with index 0).
    pub fn from_proto(p: &v1::JobParams) -> Result<Self, SpecError> {
        use v1::job_params::Params;
        let size = |s: &Option<v1::CuboidSize>| size_from_proto(s.as_ref(), "params.size");
        Ok(match p.params.as_ref() {
            None => return Err(SpecError::new("params", "missing: a job needs parameters")),
            Some(Params::Transitions(t)) => JobParams::Transitions {
                size: size(&t.size)?,
                state_begin: t.state_begin,
                state_end: t.state_end,
            },
            Some(Params::Solve(s)) => JobParams::Solve {
                size: size(&s.size)?,
            },
            Some(Params::Rollouts(r)) => JobParams::Rollouts {
                size: size(&r.size)?,
                sequence_begin: r.sequence_begin,
                sequence_end: r.sequence_end,
            },
            Some(Params::Train(t)) => JobParams::Train { round: t.round },
            Some(Params::Dagger(d)) => {
                if d.round == 0 {
                    return Err(SpecError::new(
                        "params.round",
                        "a dagger job's round starts at 1",
                    ));
                }
                JobParams::Dagger {
                    round: d.round,
                    size: size(&d.size)?,
                    sequence_begin: d.sequence_begin,
                    sequence_end: d.sequence_end,
                }
            }
            Some(Params::Evaluate(e)) => JobParams::Evaluate {
                policy: v1::EvalPolicy::try_from(e.policy)
                    .ok()
                    .filter(|p| *p != v1::EvalPolicy::Unspecified)
                    .ok_or_else(|| {
                        SpecError::new("params.policy", "must be baseline, expert or learned")
                    })?,
                size: size(&e.size)?,
                split: v1::SizeSplit::try_from(e.split)
                    .ok()
                    .filter(|s| *s != v1::SizeSplit::Unspecified)
                    .ok_or_else(|| SpecError::new("params.split", "must be training or novel"))?,
            },
            Some(Params::Report(_)) => JobParams::Report,
            Some(Params::Noop(_)) => JobParams::Noop { index: 0 },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_stems_follow_the_contract() {
        let size = CuboidSize::parse_cm("6x14").unwrap();
        let t = JobParams::Transitions {
            size,
            state_begin: 0,
            state_end: 16384,
        };
        assert_eq!(t.key_stem(), "transitions/6x14/000000-016384");
        assert_eq!(JobParams::Solve { size }.key_stem(), "experts/6x14/expert");
        let r = JobParams::Rollouts {
            size,
            sequence_begin: 50,
            sequence_end: 100,
        };
        assert_eq!(r.key_stem(), "shards/6x14/000050-000100");
        let e = JobParams::Evaluate {
            policy: v1::EvalPolicy::Baseline,
            size: CuboidSize::parse_cm("6.5x14").unwrap(),
            split: v1::SizeSplit::Novel,
        };
        assert_eq!(e.key_stem(), "eval/baseline/6.5x14");
        assert_eq!(e.stage(), "evaluate/baseline");
        assert_eq!(JobParams::Train { round: 0 }.key_stem(), "checkpoints");
        assert_eq!(
            JobParams::Train { round: 2 }.key_stem(),
            "checkpoints/dagger-2"
        );
        let d = JobParams::Dagger {
            round: 1,
            size,
            sequence_begin: 0,
            sequence_end: 50,
        };
        assert_eq!(d.key_stem(), "shards/dagger-1/6x14/000000-000050");
        assert_eq!(d.stage(), "dagger");
        assert_eq!(JobParams::Report.key_stem(), "report");
    }

    #[test]
    fn params_round_trip_through_proto() {
        let size = CuboidSize::parse_cm("4x10").unwrap();
        for p in [
            JobParams::Transitions {
                size,
                state_begin: 3,
                state_end: 9,
            },
            JobParams::Solve { size },
            JobParams::Rollouts {
                size,
                sequence_begin: 0,
                sequence_end: 25,
            },
            JobParams::Train { round: 0 },
            JobParams::Train { round: 3 },
            JobParams::Dagger {
                round: 2,
                size,
                sequence_begin: 5,
                sequence_end: 10,
            },
            JobParams::Evaluate {
                policy: v1::EvalPolicy::Learned,
                size,
                split: v1::SizeSplit::Training,
            },
            JobParams::Report,
        ] {
            let back = JobParams::from_proto(&p.to_proto()).unwrap();
            assert_eq!(back.key_stem(), p.key_stem());
            assert_eq!(back.kind(), p.kind());
        }
    }
}
