//! No process a test or `pushgen up` starts outlives them: dropping the test's guard of
//! `pushgen up` ends every child of it, and a `pushgen up` killed with SIGKILL (no chance to
//! clean up) takes its children with it (`PR_SET_PDEATHSIG`), and a coordinator in a crash
//! loop ends `pushgen up` with an error.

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

/// A coordinator that cannot start again (its token file replaced by a directory) is
/// restarted with backoff until the crash loop is detected; then `pushgen up` reports it,
/// stops the rest and exits with an error, and no child is left.
#[test]
fn a_coordinator_in_a_crash_loop_stops_up_with_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let mut args = ARGS.to_vec();
    // 50 ms, doubling: the eight exits of a crash loop take about 6 s.
    args.extend(["--restart-backoff-s", "0.05"]);
    let mut up = Up::start(dir.path(), &args, 3);
    let children = up.children();
    let coordinator = up.child_named("coordinator").unwrap();
    let token = up.data.join("token");
    std::fs::remove_file(&token).unwrap();
    std::fs::create_dir(&token).unwrap();
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(coordinator),
        nix::sys::signal::Signal::SIGKILL,
    )
    .unwrap();
    let exit = up.proc.wait_timeout(Duration::from_secs(60));
    let log = up.log_text();
    assert!(exit.is_some_and(|s| !s.success()), "{exit:?}\n{log}");
    assert!(
        log.contains("pushgen: coordinator exited (signal: 9 (SIGKILL)); restarting it in 50ms")
            && log.contains("exit 8 within 300s, a crash loop; giving up on it")
            && log.contains("Error: coordinator exited"),
        "{log}"
    );
    // The workers (restarted too while they lose their coordinator) end with the launcher.
    let mut all = children;
    all.extend(up.children());
    assert_all_end(&all, Duration::from_secs(10));
}
