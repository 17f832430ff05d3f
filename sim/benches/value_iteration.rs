//! Criterion bench of value iteration: state-action backups per second on a real transition
//! table (6x14 cm, 2 cm cells over +-32 cm, 36 orientation bins: 36,864 states).
#![allow(missing_docs)] // criterion_group! generates undocumented items

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use pushgen_sim::mdp::{ACTIONS, SolveParams, estimate_transitions, value_iteration};
use pushgen_sim::workload;
use std::hint::black_box;

/// Sweeps per measured solve; the tolerance is 0 so every solve runs exactly this many.
const SWEEPS: usize = 20;

fn value_iteration_backups(c: &mut Criterion) {
    let params = workload::coarse_transition_params();
    let n = params.space.len();
    let table = estimate_transitions(&params, 0..n, &|_| {}).unwrap();
    let solve = SolveParams {
        tolerance: 0.0,
        max_sweeps: SWEEPS,
        ..SolveParams::default()
    };
    // One solve ends with the Q-table pass: count it as one more sweep of backups.
    let backups = (SWEEPS + 1) * n * ACTIONS;
    let mut group = c.benchmark_group("value_iteration");
    group.throughput(Throughput::Elements(backups as u64));
    group.sample_size(10);
    group.bench_function("state_action_backups_6x14_2cm", |b| {
        b.iter(|| {
            let sol = value_iteration(black_box(&table), &solve).unwrap();
            assert_eq!(sol.sweeps, SWEEPS);
            sol
        })
    });
    group.finish();
    println!(
        "table: {n} states, {} (state, action, successor) entries, {:.2} successors per state-action",
        table.next.len(),
        table.next.len() as f64 / (n * ACTIONS) as f64
    );
}

criterion_group!(benches, value_iteration_backups);
criterion_main!(benches);
