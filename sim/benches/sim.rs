//! Criterion benches of the pushing world: contact pushes, misses and observations.
#![allow(missing_docs)] // criterion_group! generates undocumented items

use criterion::{Criterion, criterion_group, criterion_main};
use pushgen_sim::workload;
use std::hint::black_box;

fn pushes(c: &mut Criterion) {
    let w = workload::world();
    let (scene, d) = workload::contact_push();
    c.bench_function("contact_push_3cm", |b| {
        b.iter(|| w.push(black_box(&scene), black_box(d)).unwrap())
    });
    let (scene, d) = workload::miss_push();
    c.bench_function("miss_push", |b| {
        b.iter(|| w.push(black_box(&scene), black_box(d)).unwrap())
    });
}

fn observations(c: &mut Criterion) {
    let (mut r, scene, mut out) = workload::observation();
    c.bench_function("observation_100x100", |b| {
        b.iter(|| r.observe_into(black_box(&scene), None, &mut out))
    });
}

criterion_group!(benches, pushes, observations);
criterion_main!(benches);
