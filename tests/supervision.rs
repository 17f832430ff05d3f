//! No process a test or `pushgen up` starts outlives them: dropping the test's guard of
//! `pushgen up` ends every child of it, and a `pushgen up` killed with SIGKILL (no chance to
//! clean up) takes its children with it (`PR_SET_PDEATHSIG`).

use pushgen_e2e::{Up, assert_all_end};
use std::time::Duration;

const ARGS: &[&str] = &["--workers", "2", "--trainers", "0", "--worker-threads", "1"];

#[test]
fn dropping_the_guard_of_up_ends_every_child() {
    let dir = tempfile::tempdir().unwrap();
    let up = Up::start(dir.path(), ARGS, 3);
    let children = up.children();
    assert_eq!(children.len(), 3, "{children:?}");
    drop(up);
    assert_all_end(&children, Duration::from_secs(10));
}

#[test]
fn children_die_with_a_sigkilled_launcher() {
    let dir = tempfile::tempdir().unwrap();
    let mut up = Up::start(dir.path(), ARGS, 3);
    let children = up.children();
    // The launcher alone, not its process group: only the death signal can end the others.
    up.proc.signal(nix::sys::signal::Signal::SIGKILL);
    assert!(up.proc.wait_timeout(Duration::from_secs(10)).is_some());
    assert_all_end(&children, Duration::from_secs(10));
}
