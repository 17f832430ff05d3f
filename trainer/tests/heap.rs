//! The trainer's heap settings (`pushgen_trainer::heap`), by what they are for: a training
//! step that does not fault its largest tensors in again. This file holds one test, so the
//! page faults of the waited-for children are the trainer runs it starts.

use nix::sys::resource::{UsageWho, getrusage};
use std::process::Command;

/// Minor page faults of the `pushgen-trainer bench` run with `GLIBC_TUNABLES` set to
/// `tunables`.
fn bench_page_faults(tunables: &str) -> i64 {
    let before = getrusage(UsageWho::RUSAGE_CHILDREN)
        .unwrap()
        .minor_page_faults();
    let out = Command::new(env!("CARGO_BIN_EXE_pushgen-trainer"))
        .args(["--threads", "1", "--device", "cpu", "bench"])
        .args(["--batch", "32", "--steps", "10", "--rounds", "1", "--json"])
        .env("GLIBC_TUNABLES", tunables)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    getrusage(UsageWho::RUSAGE_CHILDREN)
        .unwrap()
        .minor_page_faults()
        - before
}

/// With its own settings a bench of 10 training steps at batch 32 faults a few pages a step;
/// with a user's own malloc threshold (kept: the user's settings win) it faults the first
/// layer's tensors in again every step, several times as many (measured 0.14 million against
/// 1.3 million on 2 cores).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[test]
fn the_trainer_keeps_its_freed_tensor_memory_unless_the_user_set_their_own() {
    let own = bench_page_faults("");
    let users = bench_page_faults("glibc.malloc.mmap_threshold=131072");
    assert!(
        users > 3 * own,
        "page faults: {own} with the trainer's settings, {users} with the user's"
    );
}
