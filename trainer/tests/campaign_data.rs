//! `pushgen-trainer train --data` reads a campaign's artifacts as the service writes them: a
//! campaign is written here through the artifacts crate exactly as the worker's jobs and the
//! report job write one (`ShardWriter::write` at the shard keys, `ArtifactStore::put` at the
//! expert's key, `Manifest::build` + `Manifest::write`), then trained on by the binary from
//! the artifact root, the campaign directory and the manifest file. A tampered shard is
//! refused with an error naming its key; a path that holds no dataset is refused with an
//! error naming the path and what was expected.

use pushgen_artifacts::keys::{campaign_prefix, expert_key, manifest_key};
use pushgen_artifacts::{ArtifactKind, ArtifactStore, Manifest};
use pushgen_sim::CuboidSize;
use pushgen_sim::mdp::{Solution, StateSpace};
use pushgen_trainer::data::{DataError, DirShardSource, ShardSource};
use pushgen_trainer::rollouts::{build_expert, rollout_shard};
use pushgen_trainer::{Control, DataConfig, TrainConfig, train};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::{Arc, OnceLock};

/// A campaign id of the coordinator's form (a UUIDv7 in simple form).
const CAMPAIGN: &str = "01938a7e5c2b7f3e9d4c1b0a98765432";

/// The small network of `tests/common`, as the CLI's `--arch` writes it.
const ARCH: &str = "8,8,16,16/3,3,3,3/32";

fn size() -> CuboidSize {
    CuboidSize::from_cm(6.0, 14.0).unwrap()
}

/// A very coarse 6x14 expert (4 cm cells, 15-degree bins, one sample): quick to build, and the
/// data only has to be real rollouts, not good ones.
fn expert() -> Arc<Solution> {
    static SOLUTION: OnceLock<Arc<Solution>> = OnceLock::new();
    SOLUTION
        .get_or_init(|| {
            let space = StateSpace {
                cell: 0.04,
                ori_bins: 12,
                ..StateSpace::default()
            };
            Arc::new(build_expert(size(), space, 1, 1).unwrap())
        })
        .clone()
}

/// Writes campaign [`CAMPAIGN`] under the artifact root `root` as the service does: the
/// solve job's expert, three rollouts jobs' shards, then the report job's manifest of every
/// artifact (named by its producing stage, as the report job names them).
fn write_campaign(root: &Path) -> Manifest {
    let solution = expert();
    let shards: Vec<_> = [(0, 6), (6, 12), (12, 18)]
        .into_iter()
        .map(|(begin, end)| rollout_shard(&solution, 7, begin, end, 12).unwrap())
        .collect();
    let store = ArtifactStore::open(root.to_str().unwrap()).unwrap();
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    runtime.block_on(async {
        let mut listed = vec![(
            "experts".to_string(),
            store
                .put(
                    &expert_key(CAMPAIGN, size()),
                    solution.to_bytes(),
                    ArtifactKind::Expert,
                    solution.values.len() as u64,
                )
                .await
                .unwrap(),
        )];
        for shard in &shards {
            listed.push((
                "shards".into(),
                shard.write(&store, CAMPAIGN).await.unwrap(),
            ));
        }
        let spec = serde_json::json!({ "name": "campaign-data-test" });
        let manifest = Manifest::build(CAMPAIGN, spec, listed).unwrap();
        manifest.write(&store).await.unwrap();
        manifest
    })
}

fn trainer(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pushgen-trainer"))
        .args(["--threads", "1", "--device", "cpu"])
        .args(args)
        .output()
        .unwrap()
}

/// `train --data DATA` for 3 steps of the small network with checkpoints in `checkpoints`.
fn train_cli(data: &Path, checkpoints: &Path) -> Output {
    let spec = r#"{"checkpoint_every": 3, "validate_every": 3, "shuffle_buffer": 64, "validation_fraction": 0.2}"#;
    trainer(&[
        "train",
        "--data",
        data.to_str().unwrap(),
        "--checkpoints",
        checkpoints.to_str().unwrap(),
        "--arch",
        ARCH,
        "--steps",
        "3",
        "--batch",
        "8",
        "--spec",
        spec,
        "--json",
    ])
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn train_data_trains_on_a_campaign_written_like_the_service_writes_one() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("artifacts");
    let manifest = write_campaign(&root);
    let counts = manifest.dataset_counts();
    assert_eq!((counts.shards, counts.sequences), (3, 18));
    let campaign_dir = root.join(campaign_prefix(CAMPAIGN));
    let manifest_file = root.join(manifest_key(CAMPAIGN));

    // The artifact root, the campaign directory and the manifest mean the same dataset: the
    // manifest's three shards (not its expert), at their keys.
    let listing = |p: &Path| DirShardSource::open(p).unwrap().shards();
    let expected: Vec<String> = manifest
        .of_kind(ArtifactKind::Shard)
        .map(|e| e.key.clone())
        .collect();
    for p in [&root, &campaign_dir, &manifest_file] {
        let keys: Vec<String> = listing(p).into_iter().map(|s| s.key).collect();
        assert_eq!(keys, expected, "{}", p.display());
    }

    // The binary trains from the artifact root.
    let checkpoints = dir.path().join("checkpoints");
    let out = train_cli(&root, &checkpoints);
    assert!(out.status.success(), "{}", stderr(&out));
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["step"], 3);
    assert_eq!(summary["architecture"], ARCH);
    let manifest_seen = PathBuf::from(summary["manifest"].as_str().unwrap());
    assert_eq!(manifest_seen, manifest_file.canonicalize().unwrap());
    let dataset = &summary["dataset"];
    assert_eq!(dataset["shards"], 3);
    // Every record of every shard was read, into one split or the other.
    let records = dataset["train_records"].as_u64().unwrap()
        + dataset["validation_records"].as_u64().unwrap();
    assert_eq!(records, counts.pairs);
    assert!(checkpoints.join("step-00000003.json").is_file());

    // The same dataset through the manifest file: the run is already complete and resumes
    // from its checkpoint (the dataset identity is the same).
    let again = train_cli(&manifest_file, &checkpoints);
    assert!(again.status.success(), "{}", stderr(&again));
    let summary: serde_json::Value = serde_json::from_slice(&again.stdout).unwrap();
    assert_eq!(summary["resumed_from"], 3);
}

#[test]
fn a_tampered_campaign_shard_is_refused_with_its_key() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("artifacts");
    write_campaign(&root);
    let source = DirShardSource::open(&root).unwrap();
    let victim = source.shards()[1].clone();
    let path = root.join(&victim.key);
    let mut bytes = std::fs::read(&path).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x01;
    std::fs::write(&path, &bytes).unwrap();

    let config = TrainConfig {
        architecture: pushgen_trainer::ArchConfig::parse(ARCH)
            .unwrap()
            .build()
            .unwrap(),
        adam: Default::default(),
        data: DataConfig {
            batch_size: 8,
            validation_fraction: 0.2,
            shuffle_buffer: 64,
            ..DataConfig::default()
        },
        total_steps: 3,
        lr_schedule: pushgen_proto::LrSchedule::Constant,
        checkpoint_every: 3,
        validate_every: 3,
        init_seed: 1,
        first_step: 0,
    };
    let mut store = pushgen_trainer::checkpoint::MemoryCheckpointStore::default();
    let e = train(
        &config,
        Arc::new(source),
        &mut store,
        tch::Device::Cpu,
        &mut |_| Control::Continue,
    )
    .unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains(&victim.key) && msg.contains("corrupt"),
        "{msg}"
    );
    assert!(store.saved.is_empty());

    // The binary says the same and exits with an error.
    let out = train_cli(&root, &dir.path().join("checkpoints"));
    assert!(!out.status.success());
    assert!(stderr(&out).contains(&victim.key), "{}", stderr(&out));
}

#[test]
fn a_path_without_a_dataset_is_refused_naming_it_and_what_was_expected() {
    let dir = tempfile::tempdir().unwrap();
    let message = |p: &Path| match DirShardSource::open(p) {
        Err(e @ DataError::NotADataset { .. }) => e.to_string(),
        Err(e) => panic!("{}: another error: {e}", p.display()),
        Ok(_) => panic!("{} opened", p.display()),
    };

    let missing = dir.path().join("nowhere");
    let m = message(&missing);
    assert!(
        m.contains(&missing.display().to_string()) && m.contains("does not exist"),
        "{m}"
    );
    assert!(m.contains("campaigns/ID/manifest.json"), "{m}");

    // A campaign directory whose report job has not run yet: no manifest.
    let root = dir.path().join("artifacts");
    std::fs::create_dir_all(root.join(campaign_prefix("c1")).join("shards")).unwrap();
    let m = message(&root);
    assert!(
        m.contains("no campaign under campaigns/ has a manifest.json"),
        "{m}"
    );

    // Two campaigns with a manifest: the error names both directories to choose from.
    write_campaign(&root);
    let other = root.join(campaign_prefix("c2"));
    std::fs::create_dir_all(&other).unwrap();
    std::fs::copy(
        root.join(manifest_key(CAMPAIGN)),
        other.join("manifest.json"),
    )
    .unwrap();
    let m = message(&root);
    assert!(m.contains("holds 2 campaigns"), "{m}");
    assert!(m.contains(CAMPAIGN) && m.contains("c2"), "{m}");
    // A manifest away from its campaign's key cannot say where the shards are.
    let m = message(&other);
    assert!(
        m.contains(&format!("ROOT/{}", manifest_key(CAMPAIGN))),
        "{m}"
    );

    // Through the binary: a non-zero exit and the same message.
    let out = train_cli(&missing, &dir.path().join("checkpoints"));
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains(&missing.display().to_string()),
        "{}",
        stderr(&out)
    );
}
