//! Training on real expert rollouts: the loss goes down, a stopped run resumes from its last
//! checkpoint to the same weights, a corrupted shard is refused by name, and a checkpoint
//! saved and loaded gives identical outputs.

mod common;

use pushgen_artifacts::Error as ArtifactError;
use pushgen_proto::LrSchedule;
use pushgen_trainer::checkpoint::{Checkpoint, MemoryCheckpointStore};
use pushgen_trainer::data::{DataError, DirShardSource, ShardSource, read_verified};
use pushgen_trainer::model::IMAGE_LEN;
use pushgen_trainer::{
    CheckpointStore, Control, DirCheckpointStore, TrainConfig, TrainError, train, train_from,
};
use std::sync::Arc;
use tch::Device;

fn source(dir: &std::path::Path) -> Arc<dyn ShardSource> {
    Arc::new(DirShardSource::open(dir).unwrap())
}

#[test]
fn a_few_hundred_steps_drive_the_loss_down() {
    let data = common::dataset();
    let mut store = MemoryCheckpointStore::default();
    let config = common::config(300, 100);
    let out = train(&config, source(data), &mut store, Device::Cpu, &mut |_| {
        Control::Continue
    })
    .unwrap();
    assert_eq!(out.step, 300);
    assert!(!out.stopped);
    assert!(out.dataset.train_records > 200, "{:?}", out.dataset);
    assert!(out.dataset.validation_sequences > 0, "{:?}", out.dataset);
    let ck = out.checkpoint.unwrap();
    let losses = &ck.meta.losses;
    assert_eq!(losses.len(), 12);
    let (first, last) = (losses[0], *losses.last().unwrap());
    // The first point averages steps 1-25; an untrained network's loss is about 1 (the
    // targets are normalised), a network that learnt nothing stays there.
    let (v0, v1) = (first.validation.unwrap(), last.validation.unwrap());
    assert!(
        last.train < 0.7 * first.train && v1 < 0.9 * v0,
        "train loss {} -> {}, validation loss {v0} -> {v1}: {losses:?}",
        first.train,
        last.train
    );
    // Checkpoints at 100, 200, 300.
    let steps: Vec<u64> = store.saved.iter().map(|c| c.meta.step).collect();
    assert_eq!(steps, [100, 200, 300]);
    // The metadata is complete.
    assert_eq!(ck.meta.dataset.manifest_sha256.len(), 64);
    assert_eq!(ck.meta.architecture, common::small_arch());
    assert!(ck.meta.normalisation.input_std[0] > 0.0);
    assert_eq!(ck.meta.training.total_steps, 300);
}

#[test]
fn a_stopped_run_resumes_from_its_last_checkpoint_to_the_same_weights() {
    let constant = stop_and_resume(LrSchedule::Constant);
    // The cosine schedule's rates are a function of the step alone, so it resumes exactly
    // too; and it is applied (its weights are not the constant rate's).
    let cosine = stop_and_resume(LrSchedule::Cosine);
    assert_ne!(constant, cosine);
}

/// Trains 40 steps without a stop and with a stop at step 25 and a resume, checks the two
/// end bit-identical, and returns the final weights' sha256.
fn stop_and_resume(schedule: LrSchedule) -> String {
    let data = common::dataset();
    let config = TrainConfig {
        lr_schedule: schedule,
        ..common::config(40, 10)
    };
    // Uninterrupted reference.
    let mut reference = MemoryCheckpointStore::default();
    let full = train(
        &config,
        source(data),
        &mut reference,
        Device::Cpu,
        &mut |_| Control::Continue,
    )
    .unwrap();
    // Stopped ("killed") at step 25, after the checkpoint at step 20.
    let dir = tempfile::tempdir().unwrap();
    let mut store = DirCheckpointStore::new(dir.path());
    let first = train(&config, source(data), &mut store, Device::Cpu, &mut |p| {
        if p.step == 25 {
            Control::Stop
        } else {
            Control::Continue
        }
    })
    .unwrap();
    assert!(first.stopped);
    assert_eq!(first.step, 25);
    assert_eq!(store.steps(), [10, 20]);
    // A new store object on the same directory, as a restarted process would have.
    let mut store = DirCheckpointStore::new(dir.path());
    let mut seen = Vec::new();
    let second = train(&config, source(data), &mut store, Device::Cpu, &mut |p| {
        seen.push(p.step);
        Control::Continue
    })
    .unwrap();
    assert_eq!(second.resumed_from, Some(20));
    assert_eq!(seen.first(), Some(&21));
    assert_eq!(second.step, 40);
    let (a, b) = (full.checkpoint.unwrap(), second.checkpoint.unwrap());
    // Weights and Adam's moments are bit-identical to the uninterrupted run's.
    assert_eq!(a.meta.weights_sha256, b.meta.weights_sha256);
    assert_eq!(a.weights, b.weights);
    assert_eq!(a.meta.losses, b.meta.losses);
    // A run that is already complete returns its checkpoint without training.
    let again = train(&config, source(data), &mut store, Device::Cpu, &mut |_| {
        panic!("no step should run")
    })
    .unwrap();
    assert_eq!(again.step, 40);
    assert_eq!(again.checkpoint.unwrap().meta.step, 40);
    a.meta.weights_sha256
}

/// A continued run (a DAgger round, `train_from` a parent) validates and checkpoints every
/// period counted from its own first step, not at multiples of the absolute step: a parent
/// that stopped at step 30 with periods of 20 gets its children's checkpoints at 50 and 70,
/// each with a validation loss for the campaign's checkpoint rule.
#[test]
fn a_continued_run_counts_its_periods_from_its_first_step() {
    let data = common::dataset();
    let mut parents = MemoryCheckpointStore::default();
    let parent = train(
        &common::config(30, 20),
        source(data),
        &mut parents,
        Device::Cpu,
        &mut |_| Control::Continue,
    )
    .unwrap()
    .checkpoint
    .unwrap();
    assert_eq!(parent.meta.step, 30);
    let config = TrainConfig {
        first_step: 30,
        validate_every: 20,
        ..common::config(70, 20)
    };
    let mut store = MemoryCheckpointStore::default();
    let out = train_from(
        &config,
        source(data),
        &mut store,
        Device::Cpu,
        Some(&parent),
        &mut |_| Control::Continue,
    )
    .unwrap();
    assert_eq!(out.step, 70);
    let steps: Vec<u64> = store.saved.iter().map(|c| c.meta.step).collect();
    assert_eq!(steps, [50, 70]);
    let validated: Vec<u64> = out
        .checkpoint
        .unwrap()
        .meta
        .losses
        .iter()
        .filter(|p| p.step > 30 && p.validation.is_some())
        .map(|p| p.step)
        .collect();
    assert_eq!(validated, [50, 70]);
}

#[test]
fn resuming_with_another_configuration_is_refused() {
    let data = common::dataset();
    let dir = tempfile::tempdir().unwrap();
    let mut store = DirCheckpointStore::new(dir.path());
    train(
        &common::config(10, 10),
        source(data),
        &mut store,
        Device::Cpu,
        &mut |_| Control::Continue,
    )
    .unwrap();
    let mut other = common::config(20, 10);
    other.adam.lr = 1e-4;
    let e = train(&other, source(data), &mut store, Device::Cpu, &mut |_| {
        Control::Continue
    })
    .unwrap_err();
    assert!(
        matches!(e, TrainError::Incompatible { step: 10, .. }),
        "{e}"
    );
}

#[test]
fn a_corrupted_shard_is_refused_with_its_name() {
    let copy = common::copy_dataset(common::dataset());
    let src = DirShardSource::open(copy.path()).unwrap();
    let victim = src.shards()[2].clone();
    let path = copy.path().join(&victim.key);
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    std::fs::write(&path, &bytes).unwrap();
    let e = read_verified(&src, &victim).unwrap_err();
    assert!(
        matches!(&e, DataError::Shard(ArtifactError::ChecksumMismatch { key, .. }) if *key == victim.key),
        "{e}"
    );
    let mut store = MemoryCheckpointStore::default();
    let e = train(
        &common::config(10, 10),
        Arc::new(src),
        &mut store,
        Device::Cpu,
        &mut |_| Control::Continue,
    )
    .unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains(&victim.key), "{msg}");
    assert!(msg.contains("corrupt"), "{msg}");
    assert!(store.saved.is_empty());
    // A truncated shard: the size check names it too.
    std::fs::write(&path, &bytes[..100]).unwrap();
    let src = DirShardSource::open(copy.path()).unwrap();
    let e = read_verified(&src, &victim).unwrap_err();
    assert!(
        matches!(e, DataError::Shard(ArtifactError::SizeMismatch { .. })),
        "{e}"
    );
    assert!(e.to_string().contains(&victim.key));
}

#[test]
fn checkpoint_save_then_load_gives_identical_outputs() {
    let data = common::dataset();
    let mut store = MemoryCheckpointStore::default();
    let out = train(
        &common::config(20, 20),
        source(data),
        &mut store,
        Device::Cpu,
        &mut |_| Control::Continue,
    )
    .unwrap();
    let ck = out.checkpoint.unwrap();
    let dir = tempfile::tempdir().unwrap();
    let json = ck.write_to_dir(dir.path()).unwrap();
    assert!(json.ends_with("step-00000020.json"));
    assert!(dir.path().join("step-00000020.safetensors").exists());
    let back = Checkpoint::read(&json).unwrap();
    assert_eq!(back, ck);
    let shard = read_verified(&*source(data), &source(data).shards()[0]).unwrap();
    let dense = shard.dense_observations();
    let images = &dense[..8 * IMAGE_LEN];
    let a = ck.model(Device::Cpu).unwrap().predict(images, 8).unwrap();
    let b = back.model(Device::Cpu).unwrap().predict(images, 8).unwrap();
    assert_eq!(a, b);
    assert!(
        a.iter().any(|p| p[0] != a[0][0] || p[1] != a[0][1]),
        "{a:?}"
    );
    // A campaign's checkpoint (keys carry the weights' hash) is read from the artifact
    // directory as it is: the weights file of the same stem.
    let campaign = tempfile::tempdir().unwrap();
    let stem = "step-00000020-0123456789abcdef";
    std::fs::copy(&json, campaign.path().join(format!("{stem}.json"))).unwrap();
    std::fs::copy(
        dir.path().join("step-00000020.safetensors"),
        campaign.path().join(format!("{stem}.safetensors")),
    )
    .unwrap();
    let from_campaign = Checkpoint::read(&campaign.path().join(format!("{stem}.json"))).unwrap();
    assert_eq!(from_campaign, ck);
    // The weights must match the metadata's sha256.
    let mut bad = back.weights.clone();
    bad[100] ^= 1;
    let e = Checkpoint::from_parts(&back.meta_json(), bad, "test").unwrap_err();
    assert!(e.to_string().contains("sha256"), "{e}");
    // The store's latest is this checkpoint.
    let store = DirCheckpointStore::new(dir.path());
    assert_eq!(store.latest().unwrap().unwrap().meta.step, 20);
}

#[test]
fn the_learned_policy_runs_in_the_closed_loop_harness() {
    use pushgen_sim::evaluation::EvalProtocol;
    use pushgen_sim::{CuboidSize, Policy};
    use pushgen_trainer::jobs::run_learned_eval_job;
    let data = common::dataset();
    let mut store = MemoryCheckpointStore::default();
    let ck = train(
        &common::config(50, 50),
        source(data),
        &mut store,
        Device::Cpu,
        &mut |_| Control::Continue,
    )
    .unwrap()
    .checkpoint
    .unwrap();
    let policy = pushgen_trainer::LearnedPolicy::from_checkpoint(&ck).unwrap();
    assert!(policy.needs_observation());
    assert_eq!(policy.name(), "learned");
    let protocol = EvalProtocol {
        trials: 3,
        push_budget: 8,
        ..EvalProtocol::default()
    };
    let size = CuboidSize::from_cm(6.0, 14.0).unwrap();
    let s = run_learned_eval_job(
        &ck,
        pushgen_sim::CuboidParams::new(size),
        &pushgen_sim::DepthCamera::default(),
        &pushgen_sim::evaluation::Randomisation::NONE,
        &protocol,
    )
    .unwrap();
    assert_eq!(s.policy, "learned");
    assert_eq!(s.trials, 3);
    assert_eq!(s.size_cm, (6.0, 14.0));
    for r in &s.results {
        assert!(r.pushes >= 1, "{r:?}");
        assert!(r.travel_m > 0.0, "{r:?}");
        assert_eq!(r.error, None);
    }
    let j = s.to_json();
    assert_eq!(j["policy"], "learned");
    assert_eq!(j["trials"], 3);
}

/// The classification head (`train.head = "classification"`) learns the expert's actions on
/// real rollouts, and every push its policy makes is one of the eight actions: a fixed
/// action's own displacement, or a 3 cm perpendicular push.
#[test]
fn the_classification_head_learns_the_experts_actions_and_pushes_one_of_them() {
    use pushgen_sim::PushAction;
    use pushgen_trainer::arch::{ArchConfig, Head};
    use pushgen_trainer::data::{Record, expert_label};
    let data = common::dataset();
    let mut config = common::config(600, 600);
    config.architecture = ArchConfig {
        channels: [8, 8, 16, 16],
        kernels: [3, 3, 3, 3],
        hidden: 32,
    }
    .build_for(Head::Classification)
    .unwrap();
    config.adam.lr = 3e-3;
    let mut store = MemoryCheckpointStore::default();
    let out = train(&config, source(data), &mut store, Device::Cpu, &mut |_| {
        Control::Continue
    })
    .unwrap();
    let ck = out.checkpoint.unwrap();
    let losses = &ck.meta.losses;
    let (first, last) = (losses[0], *losses.last().unwrap());
    assert!(
        last.train < 0.75 * first.train,
        "cross-entropy + direction loss {} -> {}: {losses:?}",
        first.train,
        last.train
    );
    // Reloaded from its checkpoint, the network is still a classifier.
    let ck = Checkpoint::from_parts(&ck.meta_json(), ck.weights.clone(), "test").unwrap();
    let net = ck.model(Device::Cpu).unwrap();
    assert_eq!(net.head(), Head::Classification);

    // Every record of the dataset, training and validation split alike.
    let src = source(data);
    let records: Vec<Record> = src
        .shards()
        .iter()
        .flat_map(|info| {
            let shard = read_verified(&*src, info).unwrap();
            (0..shard.len())
                .map(|i| {
                    let r = shard.record(i);
                    Record {
                        image: r.image.to_image(),
                        action: r.action,
                        label: expert_label(r.action, &r.q_values),
                    }
                })
                .collect::<Vec<_>>()
        })
        .collect();
    let mut images = vec![0f32; records.len() * IMAGE_LEN];
    for (r, img) in records.iter().zip(images.chunks_exact_mut(IMAGE_LEN)) {
        r.image.scatter_into(img);
    }
    let pushes = net.predict(&images, records.len()).unwrap();
    let mut counts = [0usize; 8];
    let mut agree = 0;
    for (r, push) in records.iter().zip(&pushes) {
        counts[r.label as usize] += 1;
        let fixed = PushAction::ALL.iter().find(|a| {
            a.fixed_displacement()
                .is_some_and(|d| [d.x as f32, d.y as f32] == *push)
        });
        let len = (push[0] as f64).hypot(push[1] as f64);
        assert!(
            fixed.is_some() || (len - 0.03).abs() < 1e-6,
            "{push:?} is no action's push"
        );
        let expert = PushAction::ALL[r.label as usize];
        agree += match (fixed, expert.fixed_displacement()) {
            (Some(a), Some(_)) => (*a == expert) as usize,
            // Both perpendicular: the direction within 30 degrees.
            (None, None) => {
                let cos = (push[0] * r.action[0] + push[1] * r.action[1]) as f64 / (0.03 * 0.03);
                (cos > 30f64.to_radians().cos()) as usize
            }
            _ => 0,
        };
    }
    // It chooses among the actions by what it sees: better than always answering the most
    // common one (the coarse expert's labels are noisy, so the bar is modest).
    let majority = *counts.iter().max().unwrap();
    assert!(
        agree > majority + records.len() / 20,
        "{agree} of {} pushes are the expert's; the most common action alone gives {majority} \
         (labels {counts:?})",
        records.len()
    );
}
