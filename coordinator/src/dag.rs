//! A campaign's job DAG, exactly as the service contract lists it:
//!
//! - `transitions(size, state range)` for every training size (`mdp.states_per_job` states
//!   each);
//! - `solve(size)` after all of its size's `transitions`;
//! - `rollouts(size, sequence range)` after its size's `solve`;
//! - `evaluate(baseline, size)` for every size of both splits, no dependencies;
//! - `evaluate(expert, size)` for every training size, after its `solve`;
//! - `transitions` and `solve` as above for every `[dagger] extra_sizes` entry (an expert to
//!   label DAgger's states; no rollouts, no evaluation);
//! - if the spec trains: `train(0)` after every `rollouts`;
//! - for each DAgger round `r` of the spec: `dagger(r, size, sequence range)` for every
//!   training size, then every extra size, after `train(r - 1)` and its size's `solve`,
//!   then `train(r)` after
//!   `train(r - 1)`, every `rollouts` and every `dagger` job of rounds `1..=r` (those are its
//!   inputs: the previous round's checkpoints and every shard so far);
//! - `evaluate(learned, size)` for every size of both splits after the last `train`;
//! - `report` after every `evaluate`, and in a data-only campaign after every `rollouts`
//!   too (nothing else waits for them there, and the report's manifest must list every
//!   shard).
//!
//! [`plan`] is a pure function of the spec; the coordinator stores its result in one
//! transaction.

use pushgen_proto::{CampaignSpec, JobParams, v1};

/// One job of the plan.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedJob {
    /// What it does.
    pub params: JobParams,
    /// Indices of the jobs it depends on (all earlier in the plan).
    pub deps: Vec<usize>,
}

/// The job DAG of a (valid) spec, dependencies first.
pub fn plan(spec: &CampaignSpec) -> Vec<PlannedJob> {
    let mut jobs: Vec<PlannedJob> = Vec::with_capacity(spec.job_count());
    let push = |jobs: &mut Vec<PlannedJob>, params, deps| {
        jobs.push(PlannedJob { params, deps });
        jobs.len() - 1
    };
    // The MDP expert of a size: its transitions chunks, then the solve; returns the solve.
    let expert = |jobs: &mut Vec<PlannedJob>, size| {
        let transitions: Vec<usize> = spec
            .mdp
            .state_ranges()
            .into_iter()
            .map(|(state_begin, state_end)| {
                push(
                    jobs,
                    JobParams::Transitions {
                        size,
                        state_begin,
                        state_end,
                    },
                    vec![],
                )
            })
            .collect();
        push(jobs, JobParams::Solve { size }, transitions)
    };
    let mut solve_of = Vec::new();
    let mut rollouts = Vec::new();
    for &size in &spec.training_sizes {
        let solve = expert(&mut jobs, size);
        solve_of.push((size.to_string(), solve));
        for (sequence_begin, sequence_end) in spec.rollouts.sequence_ranges() {
            rollouts.push(push(
                &mut jobs,
                JobParams::Rollouts {
                    size,
                    sequence_begin,
                    sequence_end,
                },
                vec![solve],
            ));
        }
    }
    // DAgger's extra sizes: an expert to label the learned policy's states, no rollouts.
    let extra_sizes = spec.dagger.as_ref().map_or(&[][..], |d| &d.extra_sizes[..]);
    let mut dagger_sizes: Vec<_> = spec
        .training_sizes
        .iter()
        .copied()
        .zip(solve_of.iter().map(|(_, s)| *s))
        .collect();
    for &size in extra_sizes {
        dagger_sizes.push((size, expert(&mut jobs, size)));
    }
    let mut train = spec
        .trains()
        .then(|| push(&mut jobs, JobParams::Train { round: 0 }, rollouts.clone()));
    let mut shards = rollouts.clone();
    if let (Some(dagger), Some(mut previous)) = (spec.dagger.as_ref(), train) {
        for round in 1..=dagger.rounds {
            for &(size, solve) in &dagger_sizes {
                for (sequence_begin, sequence_end) in dagger.sequence_ranges() {
                    shards.push(push(
                        &mut jobs,
                        JobParams::Dagger {
                            round,
                            size,
                            sequence_begin,
                            sequence_end,
                        },
                        vec![previous, solve],
                    ));
                }
            }
            let mut deps = vec![previous];
            deps.extend(&shards);
            previous = push(&mut jobs, JobParams::Train { round }, deps);
        }
        train = Some(previous);
    }
    let mut evaluations = Vec::new();
    for e in spec.evaluations() {
        let deps = match e {
            JobParams::Evaluate {
                policy: v1::EvalPolicy::Expert,
                size,
                ..
            } => solve_of
                .iter()
                .filter(|(s, _)| *s == size.to_string())
                .map(|(_, i)| *i)
                .collect(),
            JobParams::Evaluate {
                policy: v1::EvalPolicy::Learned,
                ..
            } => train.into_iter().collect(),
            _ => vec![],
        };
        evaluations.push(push(&mut jobs, e, deps));
    }
    let mut report_deps = evaluations;
    if train.is_none() {
        report_deps.extend(rollouts);
    }
    push(&mut jobs, JobParams::Report, report_deps);
    jobs
}

/// The stages in DAG order, for display.
pub const STAGES: [&str; 9] = [
    "transitions",
    "solve",
    "rollouts",
    "train",
    "dagger",
    "evaluate/baseline",
    "evaluate/expert",
    "evaluate/learned",
    "report",
];

/// The order in which a worker's stages are tried: the end of the DAG first (finish
/// what is started, results early), the baseline evaluations (no dependencies, filler work)
/// last.
pub const LEASE_ORDER: [&str; 10] = [
    "report",
    "evaluate/expert",
    "evaluate/learned",
    "train",
    "dagger",
    "solve",
    "rollouts",
    "transitions",
    "evaluate/baseline",
    "noop",
];

/// The stages of a worker that runs `kinds` (and `policies` for evaluate), in
/// [`LEASE_ORDER`].
pub fn lease_stages(kinds: &[v1::JobKind], policies: &[v1::EvalPolicy]) -> Vec<String> {
    let mut wanted: Vec<String> = Vec::new();
    for k in kinds {
        if *k == v1::JobKind::Evaluate {
            for p in policies {
                wanted.push(format!("evaluate/{}", p.name()));
            }
        } else {
            wanted.push(k.name().to_string());
        }
    }
    LEASE_ORDER
        .iter()
        .filter(|c| wanted.iter().any(|w| w == *c))
        .map(|c| c.to_string())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The index of the job with key stem `stem`.
    fn position_of(jobs: &[PlannedJob], stem: &str) -> usize {
        jobs.iter()
            .position(|j| j.params.key_stem() == stem)
            .unwrap_or_else(|| panic!("no job {stem}"))
    }

    #[test]
    fn smoke_dag_has_the_contracts_shape() {
        let spec = CampaignSpec::smoke();
        let jobs = plan(&spec);
        assert_eq!(jobs.len(), spec.job_count());
        let key = |i: usize| jobs[i].params.key_stem();
        let find = |stem: &str| position_of(&jobs, stem);
        let solve = find("experts/6x14/expert");
        assert_eq!(jobs[solve].deps.len(), 4);
        assert!(
            jobs[solve]
                .deps
                .iter()
                .all(|&d| key(d).starts_with("transitions/6x14/"))
        );
        let r = find("shards/6x14/000004-000008");
        assert_eq!(jobs[r].deps, vec![solve]);
        let train = find("checkpoints");
        assert_eq!(jobs[train].deps.len(), 2);
        assert!(jobs[find("eval/baseline/5x13")].deps.is_empty());
        assert_eq!(jobs[find("eval/expert/6x14")].deps, vec![solve]);
        assert_eq!(jobs[find("eval/learned/5x13")].deps, vec![train]);
        let report = find("report");
        assert_eq!(report, jobs.len() - 1);
        assert_eq!(jobs[report].deps.len(), 5);
        for (i, j) in jobs.iter().enumerate() {
            assert!(j.deps.iter().all(|&d| d < i), "{} depends forward", key(i));
        }
    }

    #[test]
    fn dagger_rounds_chain_train_dagger_train() {
        let mut spec = CampaignSpec::smoke();
        spec.dagger = Some(pushgen_proto::DaggerSpec {
            rounds: 2,
            sequences_per_size: 6,
            sequences_per_job: 4,
            steps: 20,
            learning_rate: None,
            extra_sizes: vec![],
        });
        let jobs = plan(&spec);
        assert_eq!(jobs.len(), spec.job_count());
        let find = |stem: &str| position_of(&jobs, stem);
        let (solve, train0) = (find("experts/6x14/expert"), find("checkpoints"));
        let (train1, train2) = (find("checkpoints/dagger-1"), find("checkpoints/dagger-2"));
        let d1 = [
            find("shards/dagger-1/6x14/000000-000004"),
            find("shards/dagger-1/6x14/000004-000006"),
        ];
        let d2 = [
            find("shards/dagger-2/6x14/000000-000004"),
            find("shards/dagger-2/6x14/000004-000006"),
        ];
        for d in d1 {
            assert_eq!(jobs[d].deps, vec![train0, solve]);
        }
        for d in d2 {
            assert_eq!(jobs[d].deps, vec![train1, solve]);
        }
        let rollouts = [
            find("shards/6x14/000000-000004"),
            find("shards/6x14/000004-000008"),
        ];
        let mut want1 = vec![train0];
        want1.extend(rollouts);
        want1.extend(d1);
        assert_eq!(jobs[train1].deps, want1);
        let mut want2 = vec![train1];
        want2.extend(rollouts);
        want2.extend(d1);
        want2.extend(d2);
        assert_eq!(jobs[train2].deps, want2);
        // The learned policy evaluated is the last round's.
        assert_eq!(jobs[find("eval/learned/5x13")].deps, vec![train2]);
        for (i, j) in jobs.iter().enumerate() {
            assert!(j.deps.iter().all(|&d| d < i));
        }
    }

    #[test]
    fn dagger_extra_sizes_get_an_expert_and_dagger_jobs_but_no_rollouts_or_evaluations() {
        let mut spec = CampaignSpec::smoke();
        let extra = pushgen_proto::CuboidSize::parse_cm("6x20").unwrap();
        spec.dagger = Some(pushgen_proto::DaggerSpec {
            rounds: 1,
            sequences_per_size: 6,
            sequences_per_job: 4,
            steps: 20,
            learning_rate: None,
            extra_sizes: vec![extra],
        });
        spec.validate().unwrap();
        let jobs = plan(&spec);
        assert_eq!(jobs.len(), spec.job_count());
        let find = |stem: &str| position_of(&jobs, stem);
        let key = |i: usize| jobs[i].params.key_stem();
        let (solve, train0) = (find("experts/6x20/expert"), find("checkpoints"));
        // Its own transitions chunks, as many as a training size's, and nothing waits on it
        // before DAgger: train(0) needs only the training sizes' rollouts.
        let chunks = &jobs[solve].deps;
        assert_eq!(chunks.len(), jobs[find("experts/6x14/expert")].deps.len());
        assert!(
            chunks
                .iter()
                .all(|&d| key(d).starts_with("transitions/6x20/"))
        );
        assert!(!jobs[train0].deps.contains(&solve));
        let d = [
            find("shards/dagger-1/6x20/000000-000004"),
            find("shards/dagger-1/6x20/000004-000006"),
        ];
        for i in d {
            assert_eq!(jobs[i].deps, vec![train0, solve]);
        }
        // The round's training reads the extra size's shards; nobody rolls the expert out on
        // it or evaluates anything there.
        let train1 = find("checkpoints/dagger-1");
        assert!(d.iter().all(|i| jobs[train1].deps.contains(i)));
        for j in &jobs {
            let stem = j.params.key_stem();
            if stem.contains("6x20") {
                assert!(
                    stem.starts_with("transitions/")
                        || stem.starts_with("experts/")
                        || stem.starts_with("shards/dagger-1/"),
                    "{stem}"
                );
            }
        }
        for (i, j) in jobs.iter().enumerate() {
            assert!(j.deps.iter().all(|&d| d < i));
        }
        // Without the field, the plan is the one it always was, job for job.
        let mut without = spec.clone();
        without.dagger.as_mut().unwrap().extra_sizes.clear();
        let before = plan(&without);
        let kept: Vec<_> = jobs
            .iter()
            .filter(|j| !j.params.key_stem().contains("6x20"))
            .map(|j| j.params.key_stem())
            .collect();
        assert_eq!(
            kept,
            before
                .iter()
                .map(|j| j.params.key_stem())
                .collect::<Vec<_>>()
        );
    }

    #[test]
    fn data_only_dag_has_no_train_or_learned() {
        let jobs = plan(&CampaignSpec::quick().with_no_train());
        assert!(jobs.iter().all(|j| j.params.kind() != v1::JobKind::Train));
        assert!(jobs.iter().all(|j| j.params.stage() != "evaluate/learned"));
        let report = jobs.last().unwrap();
        // baseline on 5 sizes + expert on 3, and the 3 x 4 rollouts that nothing else awaits.
        assert_eq!(report.deps.len(), 8 + 12);
        assert!(
            jobs.iter()
                .enumerate()
                .filter(|(_, j)| j.params.kind() == v1::JobKind::Rollouts)
                .all(|(i, _)| report.deps.contains(&i))
        );
    }

    #[test]
    fn lease_stages_follow_priority() {
        let c = lease_stages(
            &[
                v1::JobKind::Transitions,
                v1::JobKind::Evaluate,
                v1::JobKind::Report,
            ],
            &[v1::EvalPolicy::Baseline, v1::EvalPolicy::Expert],
        );
        assert_eq!(
            c,
            [
                "report",
                "evaluate/expert",
                "transitions",
                "evaluate/baseline"
            ]
        );
    }
}
