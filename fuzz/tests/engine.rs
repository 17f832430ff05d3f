//! The engine end to end, through the binary: a planted panic and a planted over-budget
//! allocation (an abort, recovered by the supervisor's replay) are caught and their inputs
//! saved; the real targets run clean on the committed corpus.

use std::path::Path;
use std::process::{Command, Output};

fn fuzz(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pushgen-fuzz"))
        .args(args)
        .output()
        .expect("pushgen-fuzz runs")
}

fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// Runs `target` over a corpus of the one seed "abc" and returns the saved crash inputs with
/// their reasons.
fn planted(target: &str) -> (Output, Vec<(Vec<u8>, String)>) {
    let dir = tempfile::tempdir().unwrap();
    let corpus = dir.path().join("corpus");
    std::fs::create_dir_all(corpus.join(target)).unwrap();
    std::fs::write(corpus.join(target).join("seed"), b"abc").unwrap();
    let crashes = dir.path().join("crashes");
    let out = fuzz(&[
        "run",
        target,
        "--execs",
        "200000",
        "--corpus",
        corpus.to_str().unwrap(),
        "--crashes",
        crashes.to_str().unwrap(),
    ]);
    (out, saved(&crashes))
}

fn saved(crashes: &Path) -> Vec<(Vec<u8>, String)> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir(crashes).into_iter().flatten() {
        let path = entry.unwrap().path();
        if path.extension().is_none() {
            let reason = std::fs::read_to_string(path.with_extension("txt")).unwrap();
            found.push((std::fs::read(&path).unwrap(), reason));
        }
    }
    found
}

#[test]
fn a_panic_is_caught_and_its_input_saved() {
    let (out, crashes) = planted("self-panic");
    assert_eq!(out.status.code(), Some(1), "{}", text(&out));
    assert!(text(&out).contains("CRASH"), "{}", text(&out));
    assert_eq!(crashes.len(), 1, "{}", text(&out));
    let (input, reason) = &crashes[0];
    assert!(input.contains(&b'!'));
    assert!(reason.contains("planted panic"), "{reason}");
}

#[test]
fn an_allocation_over_budget_aborts_and_the_replay_saves_its_input() {
    let (out, crashes) = planted("self-abort");
    assert_eq!(out.status.code(), Some(1), "{}", text(&out));
    assert!(text(&out).contains("replaying"), "{}", text(&out));
    assert_eq!(crashes.len(), 1, "{}", text(&out));
    let (input, reason) = &crashes[0];
    assert!(
        input.contains(&b'!'),
        "the saved input is the one that aborted"
    );
    assert!(reason.contains("the process died"), "{reason}");
}

#[test]
fn the_targets_run_clean_on_the_committed_corpus() {
    let dir = tempfile::tempdir().unwrap();
    let out = fuzz(&[
        "run",
        "--execs",
        "3000",
        "--crashes",
        dir.path().to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", text(&out));
    for target in ["spec", "spec-wire", "shard", "transitions", "expert"] {
        assert!(
            text(&out).contains(&format!("{target:<12} {:>9}", 3000)),
            "{target}: {}",
            text(&out)
        );
    }
}
