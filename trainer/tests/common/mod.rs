//! Shared fixtures: a small real dataset of expert rollouts (coarse 6x14 expert), built once
//! per test binary in a temporary artifact directory by `gen-data`'s `generate`.

#![allow(dead_code)]

use pushgen_sim::CuboidSize;
use pushgen_trainer::arch::ArchConfig;
use pushgen_trainer::rollouts::{GenerateSpec, coarse_space, generate};
use pushgen_trainer::{Architecture, DataConfig, TrainConfig};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;

/// The project's Python (`.venv`, or `PUSHGEN_PYTHON`).
pub fn python() -> PathBuf {
    std::env::var_os("PUSHGEN_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python"))
}

/// Whether the project's Python can import `module`. When it cannot, `test` is skipped with
/// a visible `SKIPPED` line saying what to do (`fix`), or fails under
/// `PUSHGEN_REQUIRE_PYTHON=1` (CI).
pub fn python_can_import(module: &str, test: &str, fix: &str) -> bool {
    let py = python();
    let ok = py.exists()
        && Command::new(&py)
            .args(["-c", &format!("import {module}")])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
    if !ok {
        let msg = format!("{} cannot import {module}; {fix}", py.display());
        if std::env::var("PUSHGEN_REQUIRE_PYTHON").as_deref() == Ok("1") {
            panic!("PUSHGEN_REQUIRE_PYTHON=1 but {msg}");
        }
        eprintln!("SKIPPED {test}: {msg}");
    }
    ok
}

/// The dataset's artifact directory (`campaigns/local/manifest.json` and the shards under
/// `campaigns/local/shards/`), generated on first use. Also sets
/// libtorch to one intra-op thread: on a shared 2-core machine two OpenMP threads that
/// spin-wait for each other ran 10x slower than one.
pub fn dataset() -> &'static Path {
    tch::set_num_threads(1);
    static DIR: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    let (_, p) = DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let spec = GenerateSpec {
            campaign_id: "local".into(),
            sizes: vec![CuboidSize::from_cm(6.0, 14.0).unwrap()],
            sequences: 48,
            sequences_per_shard: 12,
            space: coarse_space(),
            samples: 1,
            expert_seed: 1,
            data_seed: 99,
            max_steps: 40,
        };
        generate(dir.path(), &spec, &mut |_| {}).unwrap();
        let p = dir.path().to_path_buf();
        (dir, p)
    });
    p
}

/// A small network that trains fast on two cores.
pub fn small_arch() -> Architecture {
    ArchConfig {
        channels: [8, 8, 16, 16],
        kernels: [3, 3, 3, 3],
        hidden: 32,
    }
    .build()
    .unwrap()
}

/// A training configuration for the small network.
pub fn config(steps: u64, checkpoint_every: u64) -> TrainConfig {
    TrainConfig {
        architecture: small_arch(),
        adam: pushgen_trainer::adam::AdamConfig::default(),
        data: DataConfig {
            batch_size: 16,
            validation_fraction: 0.2,
            max_validation_records: 256,
            shuffle_buffer: 128,
            prefetch_batches: 2,
            seed: 5,
        },
        total_steps: steps,
        lr_schedule: pushgen_proto::LrSchedule::Constant,
        checkpoint_every,
        validate_every: 25,
        init_seed: 3,
        first_step: 0,
    }
}

/// Copies an artifact directory (manifest and shards) to a new temporary directory.
pub fn copy_dataset(from: &Path) -> tempfile::TempDir {
    let to = tempfile::tempdir().unwrap();
    copy_dir(from, to.path());
    to
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), dst).unwrap();
        }
    }
}
