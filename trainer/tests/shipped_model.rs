//! The checkpoints shipped in `models/paper/` (paper-faithful), `models/paper-randomised/`
//! (trained on domain-randomised rollouts), `models/paper-dagger/` (the paper's training plus
//! a DAgger round), `models/paper-robust-expert/` and `models/paper-12k-dagger-extra/` (a
//! DAgger round on sizes beyond the training sizes too, pushgen's best): each one's files are the bytes its provenance
//! names (the campaign's spec, dataset and checkpoint sha256s), it loads, and evaluated here
//! it reproduces the Table I rows recorded beside it within their Wilson intervals.

use pushgen_artifacts::sha256_hex;
use pushgen_sim::CuboidSize;
use pushgen_sim::evaluation::EvalProtocol;
use pushgen_trainer::Checkpoint;
use pushgen_trainer::jobs::run_learned_eval_job;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// The shipped models, by directory under `models/`.
const MODELS: &[&str] = &[
    "paper",
    "paper-randomised",
    "paper-dagger",
    "paper-robust-expert",
    "paper-12k-dagger-extra",
];

fn model_dir(model: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../models")
        .join(model)
}

fn read(model: &str, name: &str) -> Vec<u8> {
    let path = model_dir(model).join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn provenance(model: &str) -> Value {
    serde_json::from_slice(&read(model, "provenance.json")).unwrap()
}

#[test]
fn the_shipped_files_are_the_bytes_their_provenance_names() {
    for model in MODELS {
        files_are_the_bytes_their_provenance_names(model);
    }
}

fn files_are_the_bytes_their_provenance_names(model: &str) {
    let read = |name: &str| read(model, name);
    let p = provenance(model);
    assert_eq!(
        sha256_hex(&read("spec.toml")),
        p["spec_sha256"].as_str().unwrap()
    );
    assert_eq!(
        sha256_hex(&read("checkpoint.json")),
        p["checkpoint"]["meta_sha256"].as_str().unwrap()
    );
    assert_eq!(
        sha256_hex(&read("checkpoint.safetensors")),
        p["checkpoint"]["weights_sha256"].as_str().unwrap()
    );
    // The campaign's own Table I names the same spec, dataset and checkpoint.
    let table: Value = serde_json::from_slice(&read("table1.json")).unwrap();
    let lineage = &table["lineage"];
    assert_eq!(lineage["spec_sha256"], p["spec_sha256"]);
    assert_eq!(lineage["dataset_sha256"], p["dataset_sha256"]);
    let learned = lineage["columns"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["policy"] == "learned")
        .unwrap();
    let shas: Vec<&str> = learned["built_from"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["sha256"].as_str().unwrap())
        .collect();
    assert!(shas.contains(&p["checkpoint"]["meta_sha256"].as_str().unwrap()));
    assert!(shas.contains(&p["checkpoint"]["weights_sha256"].as_str().unwrap()));

    assert_eq!(learned["variant"], p["variant"], "{model}");
    // The shipped spec is the one its directory is named for, and it names that variant.
    let spec =
        pushgen_proto::CampaignSpec::from_toml(std::str::from_utf8(&read("spec.toml")).unwrap())
            .unwrap();
    assert_eq!(
        spec.learned_variant().as_deref(),
        p["variant"].as_str(),
        "{model}"
    );
    let expected = match model {
        // Made when the preset trained 9,000 steps (models/README.md); it trains 12,000 since.
        "paper" => {
            let mut paper = pushgen_proto::CampaignSpec::paper();
            if let Some(t) = paper.train.as_mut() {
                t.steps = 9_000;
            }
            paper
        }
        _ => pushgen_proto::CampaignSpec::from_toml(
            &std::fs::read_to_string(
                Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join("../docs/specs")
                    .join(format!("{model}.toml")),
            )
            .unwrap(),
        )
        .unwrap(),
    };
    assert_eq!(spec, expected, "{model}");
    let ck = Checkpoint::read(&model_dir(model).join("checkpoint.json")).unwrap();
    assert_eq!(
        ck.meta.dataset.manifest_sha256,
        p["dataset_sha256"].as_str().unwrap()
    );
    assert_eq!(ck.meta.step, p["checkpoint"]["step"].as_u64().unwrap());
}

#[test]
fn the_shipped_checkpoints_reproduce_their_table_rows() {
    for model in MODELS {
        reproduces_its_table_rows(model);
    }
}

fn reproduces_its_table_rows(model: &str) {
    let ck = Checkpoint::read(&model_dir(model).join("checkpoint.json")).unwrap();
    let p = provenance(model);
    let rows = p["reproduce"]["rows"].as_array().unwrap();
    assert!(!rows.is_empty());
    let trials = p["reproduce"]["trials"].as_u64().unwrap() as usize;
    let seed = p["reproduce"]["seed"].as_u64().unwrap();
    // Two rows (one training size, one novel) keep the test short; `models/README.md` has
    // the command for all sixteen.
    for row in rows.iter().filter(|r| r["checked_by_test"] == true) {
        let size = CuboidSize::parse_cm(row["size"].as_str().unwrap()).unwrap();
        let protocol = EvalProtocol {
            trials,
            seed,
            ..EvalProtocol::default()
        };
        let s = run_learned_eval_job(
            &ck,
            pushgen_sim::CuboidParams::new(size),
            &pushgen_sim::DepthCamera::default(),
            &pushgen_sim::evaluation::Randomisation::NONE,
            &protocol,
        )
        .unwrap();
        let lo = row["success_ci95"][0].as_f64().unwrap();
        let hi = row["success_ci95"][1].as_f64().unwrap();
        assert!(
            (lo..=hi).contains(&s.success_rate),
            "{model} {size}: success {} is outside the recorded [{lo}, {hi}]",
            s.success_rate
        );
        let travel = row["mean_travel_m"].as_f64().unwrap();
        let got = s.mean_travel_m.unwrap();
        assert!(
            (got - travel).abs() <= 0.1 * travel,
            "{model} {size}: mean travel {got} m, recorded {travel} m"
        );
    }
}
