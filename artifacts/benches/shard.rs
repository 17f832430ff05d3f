//! Shard throughput: serialising, checksumming and parsing a rollouts job's shard of 500
//! image/action pairs (about 40 MB), the size a 50-sequence job of ~10 pushes writes.
#![allow(missing_docs)] // criterion_group! generates undocumented items

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use pushgen_artifacts::shard::OBS_LEN;
use pushgen_artifacts::{ShardReader, ShardRecord, ShardWriter, SparseImage, sha256_hex};
use pushgen_sim::CuboidSize;
use std::hint::black_box;

const RECORDS: usize = 500;

fn shard() -> ShardWriter {
    let mut w = ShardWriter::new(CuboidSize::parse_cm("6x14").unwrap(), 0, 50);
    let mut obs = vec![0.0f32; OBS_LEN];
    for i in 0..RECORDS {
        for (j, o) in obs.iter_mut().enumerate() {
            *o = if (i + j) % 9 == 0 {
                (j % 300) as f32 * 1e-3
            } else {
                0.0
            };
        }
        w.push(&ShardRecord {
            image: SparseImage::from_dense(&obs).pixels(),
            action: [0.0, 0.03],
            state: [0.0, 0.0, 1.0, 0.1, -0.2],
            state_index: i as i64,
            q_values: [1.0; 8],
            sequence_id: (i / 10) as i64,
            step_id: (i % 10) as i64,
        })
        .unwrap();
    }
    w
}

fn bench(c: &mut Criterion) {
    let w = shard();
    let bytes = w.to_bytes();
    let mut g = c.benchmark_group("shard_500");
    g.throughput(Throughput::Bytes(bytes.len() as u64));
    g.sample_size(20);
    // Building the writer from dense images (the pattern's cost is in both versions alike).
    g.bench_function("push_500", |b| b.iter(|| black_box(shard())));
    g.bench_function("to_bytes", |b| b.iter(|| black_box(w.to_bytes())));
    g.bench_function("sha256", |b| b.iter(|| black_box(sha256_hex(&bytes))));
    g.bench_function("parse", |b| {
        b.iter(|| black_box(ShardReader::parse("bench.safetensors", &bytes).unwrap()))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
