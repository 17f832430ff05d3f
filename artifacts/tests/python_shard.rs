//! Python reads our shards: `artifacts/python/read_shard.py` (`pushgen_shard.load_shard`:
//! safetensors.numpy + numpy) on a shard written by `ShardWriter` (sparse, version 2) and on a
//! dense version 1 shard must see the same metadata, dtypes, shapes, dense bytes and values as
//! the Rust reader. Uses `.venv/bin/python` (or `PUSHGEN_PYTHON`); skips with a notice when
//! it lacks safetensors, fails instead when `PUSHGEN_REQUIRE_PYTHON=1`.

mod common;

use pushgen_artifacts::{ShardReader, sha256_hex};
use serde_json::Value;
use std::path::PathBuf;
use std::time::Duration;

fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn python() -> PathBuf {
    std::env::var_os("PUSHGEN_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join(".venv/bin/python"))
}

async fn run(cmd: &mut tokio::process::Command) -> std::process::Output {
    tokio::time::timeout(Duration::from_secs(120), cmd.kill_on_drop(true).output())
        .await
        .expect("python ran past 120 s")
        .expect("python could not be started")
}

/// Whether the Python has safetensors and numpy; else `test` is skipped, or fails under
/// `PUSHGEN_REQUIRE_PYTHON=1`.
async fn python_ready(test: &str) -> bool {
    let py = python();
    let ok = py.exists()
        && run(tokio::process::Command::new(&py).args(["-c", "import numpy, safetensors.numpy"]))
            .await
            .status
            .success();
    if !ok {
        let msg = format!(
            "{} lacks numpy/safetensors; run scripts/setup-python.sh",
            py.display()
        );
        pushgen_e2e::skip_or_fail("PUSHGEN_REQUIRE_PYTHON", test, &msg);
    }
    ok
}

fn le_f32(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}
fn le_i64(v: &[i64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

#[tokio::test]
async fn python_reads_the_same_shard() {
    if !python_ready("python_reads_the_same_shard").await {
        return;
    }
    let w = common::sample_shard("6.5x14", 40, 4, 9);
    let v = read_with_python(&w.to_bytes()).await;
    let meta = &v["metadata"];
    assert_eq!(meta["format"], "pushgen-shard");
    assert_eq!(meta["version"], "2");
    assert_eq!(meta["size_cm"], "6.5x14");
    assert_eq!(meta["sequence_begin"], "40");
    assert_eq!(meta["sequence_end"], "44");
    assert_eq!(meta.as_object().unwrap().len(), 5);
    let r = ShardReader::parse(&w.key("py"), &w.to_bytes()).unwrap();
    assert_same_records(&v, &r);
}

/// A dense shard of the format before sparse observations: Python's loader gives the same
/// dense arrays as from the Rust reader, and as from the same records written sparse.
#[tokio::test]
async fn python_reads_dense_version_1_shards_as_the_same_arrays() {
    if !python_ready("python_reads_dense_version_1_shards_as_the_same_arrays").await {
        return;
    }
    let v1 = include_bytes!("fixtures/shard-v1.safetensors");
    let dense = read_with_python(v1).await;
    assert_eq!(dense["metadata"]["version"], "1");
    let r = ShardReader::parse("v1.safetensors", v1).unwrap();
    assert_same_records(&dense, &r);
    let mut w = pushgen_artifacts::ShardWriter::new(
        r.meta().size,
        r.meta().sequence_begin,
        r.meta().sequence_end,
    );
    for rec in r.records() {
        w.push(&rec).unwrap();
    }
    let sparse = read_with_python(&w.to_bytes()).await;
    assert_eq!(sparse["metadata"]["version"], "2");
    assert_eq!(sparse["tensors"], dense["tensors"]);
    assert_eq!(sparse["records"], dense["records"]);
}

/// What `read_shard.py` prints of shard `bytes`.
async fn read_with_python(bytes: &[u8]) -> Value {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("shard.safetensors");
    std::fs::write(&path, bytes).unwrap();
    let script = workspace_root().join("artifacts/python/read_shard.py");
    let out = run(tokio::process::Command::new(python())
        .arg(&script)
        .arg(&path))
    .await;
    assert!(
        out.status.success(),
        "read_shard.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Python's description `v` holds exactly the records the Rust reader `r` decoded.
fn assert_same_records(v: &Value, r: &ShardReader) {
    let observations = r.dense_observations();
    let n = r.len();
    // (name, numpy dtype, shape, little-endian bytes, sum of values)
    type Expected<'a> = (&'a str, &'a str, Vec<usize>, Vec<u8>, f64);
    let expect: [Expected<'_>; 7] = [
        (
            "observations",
            "float32",
            vec![n, 2, 100, 100],
            le_f32(&observations),
            sum_f32(&observations),
        ),
        (
            "actions",
            "float32",
            vec![n, 2],
            le_f32(r.actions()),
            sum_f32(r.actions()),
        ),
        (
            "states",
            "float32",
            vec![n, 5],
            le_f32(r.states()),
            sum_f32(r.states()),
        ),
        (
            "q_values",
            "float32",
            vec![n, 8],
            le_f32(r.q_values()),
            sum_f32(r.q_values()),
        ),
        (
            "state_index",
            "int64",
            vec![n],
            le_i64(r.state_index()),
            sum_i64(r.state_index()),
        ),
        (
            "sequence_ids",
            "int64",
            vec![n],
            le_i64(r.sequence_ids()),
            sum_i64(r.sequence_ids()),
        ),
        (
            "step_ids",
            "int64",
            vec![n],
            le_i64(r.step_ids()),
            sum_i64(r.step_ids()),
        ),
    ];
    let tensors = v["tensors"].as_object().unwrap();
    assert_eq!(tensors.len(), 7);
    for (name, dtype, shape, raw, sum) in &expect {
        let t = &tensors[*name];
        assert_eq!(t["dtype"], *dtype, "{name}");
        let got: Vec<usize> = serde_json::from_value(t["shape"].clone()).unwrap();
        assert_eq!(&got, shape, "{name}");
        assert_eq!(t["sha256"], sha256_hex(raw), "{name}");
        let s = t["sum"].as_f64().unwrap();
        assert!(
            (s - sum).abs() <= 1e-6 * sum.abs().max(1.0),
            "{name}: {s} vs {sum}"
        );
    }
    // Pixel layout: [record, channel, row, col], channel-major.
    for p in v["probes"].as_array().unwrap() {
        let ix: Vec<usize> = serde_json::from_value(p["index"].clone()).unwrap();
        let want =
            observations[ix[0] * 2 * 100 * 100 + ix[1] * 100 * 100 + ix[2] * 100 + ix[3]] as f64;
        assert_eq!(p["value"].as_f64().unwrap(), want, "{ix:?}");
    }
    let recs = v["records"].as_array().unwrap();
    assert_eq!(recs.len(), n);
    for (rec, py) in r.records().zip(recs) {
        assert_eq!(py["sequence_id"], rec.sequence_id);
        assert_eq!(py["step_id"], rec.step_id);
        assert_eq!(py["state_index"], rec.state_index);
        let f = |k: &str| -> Vec<f32> { serde_json::from_value(py[k].clone()).unwrap() };
        assert_eq!(f("action"), rec.action);
        assert_eq!(f("state"), rec.state);
        assert_eq!(f("q_values"), rec.q_values);
    }
}

fn sum_f32(v: &[f32]) -> f64 {
    v.iter().map(|&x| x as f64).sum()
}
fn sum_i64(v: &[i64]) -> f64 {
    v.iter().map(|&x| x as f64).sum()
}
