//! `pushgen-trainer bench`: training throughput of the real model (Adam, MSE) on a fixed
//! batch, and batch-1 inference latency through [`PushNet::predict`] (what the policy pays
//! per push). `trainer/python/bench_torch.py` measures the same model, batch and thread count
//! in PyTorch from Python for the side-by-side comparison.

use crate::adam::{Adam, AdamConfig};
use crate::arch::Architecture;
use crate::data::{Record, densify};
use crate::model::{IMAGE_LEN, ModelError, Normalisation, PushNet};
use crate::train::{batch_tensors, label_tensor, train_step};
use pushgen_artifacts::SparseImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::time::Instant;
use tch::Device;

/// What to measure.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BenchConfig {
    /// Records per training batch.
    pub batch: usize,
    /// Untimed training steps first.
    pub warmup_steps: usize,
    /// Timed training steps per round.
    pub steps: usize,
    /// Rounds (the median is reported).
    pub rounds: usize,
    /// Timed batch-1 inferences.
    pub infer_iters: usize,
}

impl Default for BenchConfig {
    fn default() -> Self {
        Self {
            batch: 64,
            warmup_steps: 5,
            steps: 20,
            rounds: 3,
            infer_iters: 200,
        }
    }
}

/// The measured figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchResult {
    /// Median over rounds of training images per second.
    pub train_images_per_s: f64,
    /// Every round's training images per second.
    pub train_images_per_s_rounds: Vec<f64>,
    /// Median batch-1 inference latency, ms.
    pub infer_ms_batch1: f64,
    /// 90th percentile batch-1 inference latency, ms.
    pub infer_ms_batch1_p90: f64,
    /// Training batch size.
    pub batch: usize,
    /// libtorch intra-op threads.
    pub threads: usize,
    /// The device.
    pub device: String,
    /// Trainable parameters.
    pub parameters: i64,
    /// Multiply-accumulates of one forward pass of one image.
    pub macs_per_image: i64,
    /// The layer list, as in checkpoints.
    pub architecture: Architecture,
}

/// A batch of synthetic observations shaped like real ones: a filled, rotated rectangle of
/// cuboid pixels (a few hundred) with x/y values in the tens of centimetres.
pub fn synthetic_records(n: usize, seed: u64) -> Vec<Record> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let side = crate::arch::IMAGE_SIDE as usize;
    (0..n)
        .map(|_| {
            let (r0, c0) = (rng.random_range(20..70), rng.random_range(20..70));
            let (h, w) = (rng.random_range(8..20), rng.random_range(8..25));
            let mut dense = vec![0f32; IMAGE_LEN];
            let (dx, dy) = (
                rng.random_range(-0.3..0.3f32),
                rng.random_range(0.0..0.3f32),
            );
            for r in r0..r0 + h {
                for c in c0..c0 + w {
                    let i = r * side + c;
                    dense[i] = dx + (c - c0) as f32 * 0.0076;
                    dense[IMAGE_LEN / 2 + i] = dy + (r0 + h - r) as f32 * 0.0076;
                }
            }
            Record {
                image: SparseImage::from_dense(&dense),
                action: [rng.random_range(-0.02..0.02), rng.random_range(0.0..0.03)],
                label: rng.random_range(0..8),
            }
        })
        .collect()
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    v[v.len() / 2]
}

/// Measures `arch` on `device` with libtorch's current thread count.
pub fn bench(
    arch: &Architecture,
    config: &BenchConfig,
    device: Device,
) -> Result<BenchResult, ModelError> {
    let records = synthetic_records(config.batch, 7);
    let batch = densify(&records, 0, 0);
    let norm = Normalisation {
        input_mean: [0.0, 0.002],
        input_std: [0.02, 0.02],
        output_mean: [0.0, 0.015],
        output_std: [0.01, 0.01],
    };
    let net = PushNet::new(arch, norm, device, 1)?;
    let mut adam = Adam::new(AdamConfig::default(), net.parameters());
    let (x, y) = batch_tensors(&batch.images, &batch.actions, device);
    let labels = label_tensor(&batch.labels, device);
    for _ in 0..config.warmup_steps {
        train_step(&net, &mut adam, &x, &y, &labels);
    }
    let mut rounds = Vec::new();
    for _ in 0..config.rounds.max(1) {
        let t = Instant::now();
        for _ in 0..config.steps.max(1) {
            // The loss read-back synchronises a CUDA device, so the time is the real one.
            train_step(&net, &mut adam, &x, &y, &labels);
        }
        let s = t.elapsed().as_secs_f64();
        rounds.push((config.steps.max(1) * config.batch) as f64 / s);
    }
    let image = &batch.images[..IMAGE_LEN];
    for _ in 0..10 {
        net.predict(image, 1)?;
    }
    let mut lat = Vec::with_capacity(config.infer_iters);
    for _ in 0..config.infer_iters.max(1) {
        let t = Instant::now();
        net.predict(image, 1)?;
        lat.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let infer = median(&mut lat);
    let p90 = lat[(lat.len() * 9 / 10).min(lat.len() - 1)];
    Ok(BenchResult {
        train_images_per_s: median(&mut rounds.clone()),
        train_images_per_s_rounds: rounds,
        infer_ms_batch1: infer,
        infer_ms_batch1_p90: p90,
        batch: config.batch,
        threads: tch::get_num_threads() as usize,
        device: format!("{device:?}"),
        parameters: arch.parameter_count(),
        macs_per_image: arch.macs()?,
        architecture: arch.clone(),
    })
}
