//! The Python module `trainer/python/pushgen_model.py` rebuilds the network from a checkpoint's
//! metadata and gives the Rust model's outputs on the same input, for both heads (needs `.venv`, from
//! `scripts/setup-torch.sh`; skipped with a `SKIPPED:` line without it, a failure under
//! `PUSHGEN_REQUIRE_PYTHON=1`).

use pushgen_trainer::arch::{ArchConfig, Head};
use pushgen_trainer::bench::synthetic_records;
use pushgen_trainer::checkpoint::{Checkpoint, CheckpointMeta, DatasetInfo, TrainSettings};
use pushgen_trainer::data::{DataConfig, densify};
use pushgen_trainer::{Normalisation, PushNet};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::path::PathBuf;
use std::process::Command;
use tch::Device;

/// The workspace's Python if it has torch; else `None` after a `SKIPPED: test: ...` line, or a
/// panic under `PUSHGEN_REQUIRE_PYTHON=1`.
fn python(test: &str) -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
    let ready = Command::new(&p)
        .args(["-c", "import torch, safetensors"])
        .status()
        .is_ok_and(|s| s.success());
    if ready {
        return Some(p);
    }
    let reason = format!("{} lacks torch; run scripts/setup-torch.sh", p.display());
    if std::env::var("PUSHGEN_REQUIRE_PYTHON").as_deref() == Ok("1") {
        panic!("PUSHGEN_REQUIRE_PYTHON=1 but {test} cannot run: {reason}");
    }
    // Straight to the process's stderr: the test harness captures `eprintln!` and shows it
    // only for failed tests, and a skip must be visible in a passing run.
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "SKIPPED: {test}: {reason}");
    None
}

fn meta() -> CheckpointMeta {
    let training = TrainSettings {
        adam: Default::default(),
        data: DataConfig::default(),
        total_steps: 0,
        lr_schedule: pushgen_proto::LrSchedule::Constant,
        checkpoint_every: 1,
        validate_every: 1,
        init_seed: 11,
        first_step: 0,
    };
    let dataset = DatasetInfo {
        manifest_sha256: "0".repeat(64),
        shards: 0,
        train_records: 0,
        validation_records: 0,
        train_sequences: 0,
        validation_sequences: 0,
    };
    CheckpointMeta::new(training, dataset)
}

#[test]
fn python_rebuild_matches_the_rust_model() {
    let Some(python) = python("python_rebuild_matches_the_rust_model") else {
        return;
    };
    for head in [Head::Regression, Head::Classification] {
        rebuild_and_compare(&python, head);
    }
}

fn rebuild_and_compare(python: &std::path::Path, head: Head) {
    let arch = ArchConfig::default().build_for(head).unwrap();
    let norm = Normalisation {
        input_mean: [0.001, 0.004],
        input_std: [0.02, 0.03],
        output_mean: [-0.002, 0.012],
        output_std: [0.011, 0.009],
    };
    let net = PushNet::new(&arch, norm, Device::Cpu, 11).unwrap();
    let ck = Checkpoint::capture(&net, None, meta()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let json = ck.write_to_dir(dir.path()).unwrap();

    let n = 6;
    let batch = densify(&synthetic_records(n, 3), 0, 0);
    let bytes: Vec<u8> = batch.images.iter().flat_map(|x| x.to_le_bytes()).collect();
    let images = dir.path().join("images.safetensors");
    let view = TensorView::new(Dtype::F32, vec![n, 2, 100, 100], &bytes).unwrap();
    std::fs::write(
        &images,
        safetensors::serialize([("images", view)], None).unwrap(),
    )
    .unwrap();
    let out = dir.path().join("pushes.safetensors");
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("python/pushgen_model.py");
    let status = Command::new(python)
        .arg(&script)
        .arg(&json)
        .arg(&images)
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success(), "{} failed", script.display());
    let out_bytes = std::fs::read(&out).unwrap();
    let st = SafeTensors::deserialize(&out_bytes).unwrap();
    let t = st.tensor("pushes").unwrap();
    assert_eq!(t.shape(), [n, 2]);
    let py: Vec<f32> = t
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    let rust: Vec<f32> = net
        .predict(&batch.images, n)
        .unwrap()
        .into_iter()
        .flatten()
        .collect();
    for (a, b) in rust.iter().zip(&py) {
        assert!(
            (a - b).abs() <= 1e-6 + 1e-4 * b.abs(),
            "rust {rust:?}\npython {py:?}"
        );
    }
    // The outputs vary with the input, so matching is not an accident of a constant output
    // (a freshly initialised classifier may well choose one action for every image).
    if head == Head::Regression {
        assert!((rust[0] - rust[2]).abs() > 1e-6, "{rust:?}");
    }
}

/// `bench --compare-python` runs the PyTorch reference as its caller would run it: with the
/// caller's `GLIBC_TUNABLES` (or none), not the heap settings the trainer restarted itself
/// with (`pushgen_trainer::heap`), which would speed PyTorch up too and hide what a user of
/// PyTorch gets. A stand-in Python records the environment it was given.
#[test]
fn the_pytorch_reference_runs_with_the_callers_heap_settings() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let seen = dir.path().join("seen");
    let stand_in = dir.path().join("python");
    std::fs::write(
        &stand_in,
        format!(
            "#!/bin/sh\nprintf '%s' \"${{GLIBC_TUNABLES-unset}}\" > '{}'\n\
             echo '{{\"train_images_per_s\": 100.0, \"infer_ms_batch1\": 1.0, \"torch_version\": \"stand-in\"}}'\n",
            seen.display()
        ),
    )
    .unwrap();
    std::fs::set_permissions(&stand_in, std::fs::Permissions::from_mode(0o755)).unwrap();
    let callers = "glibc.rtld.optional_static_tls=4096";
    for (given, expected) in [(None, "unset"), (Some(callers), callers)] {
        let mut bench = Command::new(env!("CARGO_BIN_EXE_pushgen-trainer"));
        bench
            .args(["--threads", "1", "--device", "cpu", "bench"])
            .args(["--batch", "4", "--steps", "2", "--rounds", "1", "--json"])
            .arg("--compare-python")
            .arg("--python")
            .arg(&stand_in);
        match given {
            Some(t) => bench.env("GLIBC_TUNABLES", t),
            None => bench.env_remove("GLIBC_TUNABLES"),
        };
        let out = bench.output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(report["python_train_images_per_s"], 100.0);
        assert_eq!(
            std::fs::read_to_string(&seen).unwrap(),
            expected,
            "{given:?}"
        );
    }
}
