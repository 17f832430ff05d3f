//! Helpers of the whole-system tests: finding the workspace's binaries, starting processes
//! that are killed when the test ends (with every process they started), finding a process's
//! children, waiting on files and campaigns with deadlines, a minimal HTTP GET for the
//! metrics endpoint, and PostgreSQL for the tests that need it (the server of
//! `scripts/postgres-test.sh`, or a cluster of a test's own that it may stop and start);
//! [`cluster`]: a coordinator and workers on any artifact store; [`s3`]: an S3 test server
//! and a proxy to cut it; [`skip_or_fail`]: how a test says it was skipped.
//!
//! The binaries are the ones `cargo test --workspace` builds (every crate with a binary has
//! integration tests, so cargo builds its binary before any test runs) next to the test
//! executable's `deps/` directory.

pub mod cluster;
pub mod s3;

use anyhow::Context;
use std::io::{Read, Write};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// A workspace binary (`pushgen`, `pushgen-coordinator`, `pushgen-worker`), from
/// `PUSHGEN_E2E_BIN_DIR` when set (e.g. a release build, or a copy that a concurrent build in
/// the same target directory cannot replace mid-test), else next to the test executable.
pub fn bin(name: &str) -> PathBuf {
    let dir = match std::env::var_os("PUSHGEN_E2E_BIN_DIR") {
        Some(dir) => PathBuf::from(dir),
        None => {
            let exe = std::env::current_exe().expect("test executable path");
            exe.parent()
                .and_then(Path::parent)
                .expect("target/<profile>/deps")
                .to_path_buf()
        }
    };
    let p = dir.join(name);
    assert!(
        p.is_file(),
        "{} is missing: run the tests with `cargo test --workspace` (scripts/test.sh does), which builds every binary",
        p.display()
    );
    p
}

/// A child process in a process group of its own; the whole group (the child and whatever it
/// started, unless that moved to another group) is killed with SIGKILL when this is dropped,
/// whether the test passed, failed or panicked.
pub struct Proc {
    /// The child.
    pub child: Child,
    /// A name for messages.
    pub name: String,
}

impl Proc {
    /// Starts `program args`, stdout and stderr to `log`.
    pub fn start(name: &str, program: &Path, args: &[&str], log: &Path) -> Self {
        Self::start_with_env(name, program, args, &[], log)
    }

    /// [`Proc::start`] with extra environment variables.
    pub fn start_with_env(
        name: &str,
        program: &Path,
        args: &[&str],
        env: &[(&str, &str)],
        log: &Path,
    ) -> Self {
        use std::os::unix::process::CommandExt;
        let f = std::fs::File::create(log).expect("log file");
        let child = Command::new(program)
            .process_group(0)
            .args(args)
            .envs(env.iter().copied())
            .stdin(Stdio::null())
            .stdout(f.try_clone().unwrap())
            .stderr(f)
            .spawn()
            .unwrap_or_else(|e| panic!("starting {}: {e}", program.display()));
        Self {
            child,
            name: name.to_string(),
        }
    }

    /// The child's pid (also its process group's id).
    pub fn pid(&self) -> i32 {
        self.child.id() as i32
    }

    /// Sends a signal to the child alone (not its group).
    pub fn signal(&self, signal: nix::sys::signal::Signal) {
        nix::sys::signal::kill(nix::unistd::Pid::from_raw(self.pid()), signal).expect("signal");
    }

    /// Waits for exit at most `timeout`; `None` if it is still running.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(s) = self.child.try_wait().expect("try_wait") {
                return Some(s);
            }
            if Instant::now() > deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        // The group outlives its leader: kill it even when the child itself has exited.
        let _ = nix::sys::signal::killpg(
            nix::unistd::Pid::from_raw(self.pid()),
            nix::sys::signal::Signal::SIGKILL,
        );
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The pids of `pid`'s children (from `/proc/PID/task/*/children`); empty once it is gone.
pub fn children_of(pid: i32) -> Vec<i32> {
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return Vec::new();
    };
    let mut out: Vec<i32> = tasks
        .flatten()
        .filter_map(|t| std::fs::read_to_string(t.path().join("children")).ok())
        .flat_map(|text| {
            text.split_whitespace()
                .filter_map(|p| p.parse().ok())
                .collect::<Vec<i32>>()
        })
        .collect();
    out.sort_unstable();
    out.dedup();
    out
}

/// Whether `pid` is a live process (a zombie, dead but not yet reaped, is not).
pub fn is_alive(pid: i32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|stat| {
        // `pid (comm) STATE ...`: the state follows the last ')', since comm may hold one.
        stat.rsplit_once(')')
            .and_then(|(_, rest)| rest.split_whitespace().next())
            .is_some_and(|state| state != "Z" && state != "X")
    })
}

/// `pid`'s command line, arguments joined by spaces (empty once it is gone).
pub fn cmdline(pid: i32) -> String {
    std::fs::read(format!("/proc/{pid}/cmdline"))
        .map(|b| {
            b.split(|c| *c == 0)
                .map(String::from_utf8_lossy)
                .collect::<Vec<_>>()
                .join(" ")
                .trim()
                .to_string()
        })
        .unwrap_or_default()
}

/// Waits at most `timeout` until none of `pids` is alive; panics naming those still alive.
pub fn assert_all_end(pids: &[i32], timeout: Duration) {
    let deadline = Instant::now() + timeout;
    loop {
        let alive: Vec<i32> = pids.iter().copied().filter(|p| is_alive(*p)).collect();
        if alive.is_empty() {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "still running {timeout:?} later: {:?}",
            alive.iter().map(|p| (p, cmdline(*p))).collect::<Vec<_>>()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Runs `pushgen args` to completion.
pub fn pushgen(args: &[&str]) -> Output {
    Command::new(bin("pushgen"))
        .args(args)
        .output()
        .expect("run pushgen")
}

/// Polls `f` every 20 ms until it gives `Some` or `timeout` passes (then panics with `what`).
pub fn wait_for<T>(what: &str, timeout: Duration, mut f: impl FnMut() -> Option<T>) -> T {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(
            Instant::now() < deadline,
            "timed out after {timeout:?} waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// `GET path` on `addr` (host:port), HTTP/1.0; the body.
pub fn http_get(addr: &str, path: &str) -> anyhow::Result<String> {
    let mut s = std::net::TcpStream::connect(addr).with_context(|| format!("connecting {addr}"))?;
    s.set_read_timeout(Some(Duration::from_secs(10)))?;
    write!(s, "GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n")?;
    let mut out = String::new();
    s.read_to_string(&mut out)?;
    let (head, body) = out.split_once("\r\n\r\n").context("no HTTP header end")?;
    anyhow::ensure!(
        head.starts_with("HTTP/1.") && head.contains(" 200"),
        "{head}"
    );
    Ok(body.to_string())
}

/// Parses stdout as one JSON value, with stderr in the panic message.
pub fn json_of(out: &Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "exit {:?}\nstdout: {}\nstderr: {}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&out.stdout)))
}

/// `pushgen up` under a [`Proc`], with its data directory and its log.
pub struct Up {
    /// The launcher.
    pub proc: Proc,
    /// Its `--data` directory.
    pub data: PathBuf,
    /// Its stdout and stderr.
    pub log: PathBuf,
}

impl Up {
    /// Starts `pushgen up --data DIR/data ARGS...` and waits (60 s at most) until
    /// `endpoint.json` exists and `children` children run their service binaries.
    pub fn start(dir: &Path, args: &[&str], children: usize) -> Self {
        let data = dir.join("data");
        let log = dir.join("up.log");
        let mut all = vec!["up", "--data", data.to_str().unwrap()];
        all.extend_from_slice(args);
        let up = Up {
            proc: Proc::start("up", &bin("pushgen"), &all, &log),
            data,
            log,
        };
        wait_for("endpoint.json", Duration::from_secs(60), || {
            up.data.join("endpoint.json").exists().then_some(())
        });
        wait_for(
            &format!("{children} children of pushgen up"),
            Duration::from_secs(60),
            || {
                let pids = up.children();
                // A child starts as `pushgen __exec-child` and then execs its binary.
                let started = pids.iter().all(|p| !cmdline(*p).contains("__exec-child"));
                (pids.len() == children && started).then_some(())
            },
        );
        up
    }

    /// The pids of the launcher's children.
    pub fn children(&self) -> Vec<i32> {
        children_of(self.proc.pid())
    }

    /// The child started with `--name name` (or the coordinator for `"coordinator"`).
    pub fn child_named(&self, name: &str) -> Option<i32> {
        self.children().into_iter().find(|p| {
            let cmd = cmdline(*p);
            if name == "coordinator" {
                cmd.contains("pushgen-coordinator")
            } else {
                cmd.split_whitespace()
                    .collect::<Vec<_>>()
                    .windows(2)
                    .any(|w| w == ["--name", name])
            }
        })
    }

    /// What the launcher printed so far.
    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Waits at most `timeout` for a line of the launcher's output that starts with `prefix`;
    /// the rest of that line. Panics with the whole output on timeout.
    pub fn wait_for_line(&self, prefix: &str, timeout: Duration) -> String {
        let deadline = Instant::now() + timeout;
        loop {
            let text = self.log_text();
            if let Some(rest) = text.lines().find_map(|l| l.strip_prefix(prefix)) {
                return rest.to_string();
            }
            assert!(
                Instant::now() < deadline,
                "no line {prefix:?} from pushgen up within {timeout:?}:\n{text}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// The coordinator's gRPC URL and the token, from `endpoint.json` and `token`.
    pub fn connection(&self) -> (String, String) {
        let endpoint: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(self.data.join("endpoint.json")).unwrap(),
        )
        .unwrap();
        let token = std::fs::read_to_string(self.data.join("token")).unwrap();
        (
            endpoint["grpc"].as_str().unwrap().to_string(),
            token.trim().to_string(),
        )
    }
}

/// The PostgreSQL server the tests use (`PUSHGEN_TEST_POSTGRES_URL`, which
/// `scripts/postgres-test.sh` exports), or `None` after a `SKIPPED: test: ...` line on stderr
/// when it is unset; unset under `PUSHGEN_REQUIRE_POSTGRES=1` (`scripts/test.sh`) is a panic.
pub fn postgres_url_or_skip(test: &str) -> Option<String> {
    if let Ok(url) = std::env::var("PUSHGEN_TEST_POSTGRES_URL") {
        return Some(url);
    }
    assert_ne!(
        std::env::var("PUSHGEN_REQUIRE_POSTGRES").as_deref(),
        Ok("1"),
        "PUSHGEN_REQUIRE_POSTGRES=1 but PUSHGEN_TEST_POSTGRES_URL is unset: \
         source scripts/postgres-test.sh first"
    );
    // Straight to stderr: the test harness would hide an `eprintln!` of a passing test.
    let _ = writeln!(
        std::io::stderr(),
        "SKIPPED: {test}: PUSHGEN_TEST_POSTGRES_URL unset \
         (source scripts/postgres-test.sh to run it)"
    );
    None
}

/// A PostgreSQL program (`createdb`, `pg_ctl`, ...): from `PUSHGEN_PG_BIN`, else where
/// Debian's postgresql-15 puts it, as `scripts/postgres-test.sh` finds them.
pub fn postgres_program(name: &str) -> PathBuf {
    std::env::var_os("PUSHGEN_PG_BIN")
        .map_or_else(
            || PathBuf::from("/usr/lib/postgresql/15/bin"),
            PathBuf::from,
        )
        .join(name)
}

/// A PostgreSQL cluster of one test's own, in a temporary directory on a free loopback port,
/// with the database `pushgen_test`: unlike the shared server of `scripts/postgres-test.sh`,
/// the test may stop it and start it again (on the same port) without disturbing the tests
/// running beside it. Stopped (immediately) and removed when dropped. `initdb` and `pg_ctl`
/// refuse to run as root, so as root they run as the `postgres` user, as in the script.
pub struct PostgresCluster {
    dir: tempfile::TempDir,
    port: u16,
}

impl PostgresCluster {
    /// A new running cluster, or `None` (with [`postgres_url_or_skip`]'s `SKIPPED:` line, or
    /// its panic) where the PostgreSQL tests are not asked for.
    pub fn start_or_skip(test: &str) -> Option<Self> {
        postgres_url_or_skip(test)?;
        let dir = tempfile::Builder::new()
            .prefix("pushgen-pg-own.")
            .tempdir()
            .expect("temporary directory");
        // The cluster's files belong to whoever runs the server.
        std::fs::set_permissions(
            dir.path(),
            std::os::unix::fs::PermissionsExt::from_mode(0o755),
        )
        .unwrap();
        if running_as_root() {
            run_ok(Command::new("chown").arg("postgres:").arg(dir.path()));
        }
        // A free port, from the kernel; the listener is closed before the server binds it.
        let port = TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let cluster = Self { dir, port };
        run_ok(
            cluster
                .as_postgres("initdb")
                .arg("-D")
                .arg(cluster.data())
                .args(["-U", "postgres", "-A", "trust", "--no-sync", "-E", "UTF8"]),
        );
        cluster.start();
        run_ok(
            cluster
                .as_postgres("createdb")
                .args(["-h", "127.0.0.1", "-p", &port.to_string(), "-U", "postgres"])
                .arg("pushgen_test"),
        );
        Some(cluster)
    }

    /// The URL of its `pushgen_test` database.
    pub fn url(&self) -> String {
        format!("postgres://postgres@127.0.0.1:{}/pushgen_test", self.port)
    }

    /// Starts the server (again) on its port; returns once it accepts connections.
    pub fn start(&self) {
        let options = format!(
            "-c listen_addresses=127.0.0.1 -p {} -k {} -c max_connections=200",
            self.port,
            self.dir.path().display()
        );
        run_ok(
            self.as_postgres("pg_ctl")
                .arg("-D")
                .arg(self.data())
                .arg("-l")
                .arg(self.dir.path().join("server.log"))
                .args(["-w", "-t", "60", "-o", &options, "start"]),
        );
    }

    /// Stops the server the way an operator's restart does (`pg_ctl stop -m fast`: open
    /// sessions are terminated); returns once it is down.
    pub fn stop(&self) {
        run_ok(&mut self.pg_ctl_stop("fast"));
    }

    fn data(&self) -> PathBuf {
        self.dir.path().join("data")
    }

    fn pg_ctl_stop(&self, mode: &str) -> Command {
        let mut cmd = self.as_postgres("pg_ctl");
        cmd.arg("-D")
            .arg(self.data())
            .args(["-m", mode, "-w", "-t", "60", "stop"]);
        cmd
    }

    /// `program` from [`postgres_program`], as the `postgres` user when running as root.
    fn as_postgres(&self, program: &str) -> Command {
        let path = postgres_program(program);
        let mut cmd = if running_as_root() {
            let mut c = Command::new("runuser");
            c.args(["-u", "postgres", "--"]).arg(path);
            c
        } else {
            Command::new(path)
        };
        cmd.current_dir(self.dir.path());
        cmd
    }
}

impl Drop for PostgresCluster {
    fn drop(&mut self) {
        // Already stopped (a test that failed mid-outage) is fine: nothing to end then.
        let _ = self.pg_ctl_stop("immediate").output();
    }
}

/// Whether this process runs as root (`/proc/self` belongs to the process's effective user).
fn running_as_root() -> bool {
    use std::os::unix::fs::MetadataExt;
    std::fs::metadata("/proc/self").is_ok_and(|m| m.uid() == 0)
}

/// Runs `cmd` to completion; panics with its output if it fails.
fn run_ok(cmd: &mut Command) {
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("running {cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?}: {}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Reports that `test` cannot run for `reason`: a `SKIPPED: test: reason` line on stderr
/// (visible in `cargo test` output), or a panic when the environment variable `require`
/// (`PUSHGEN_REQUIRE_S3`, `PUSHGEN_REQUIRE_PYTHON`; scripts/test.sh sets them) is `1`.
pub fn skip_or_fail(require: &str, test: &str, reason: &str) {
    if std::env::var(require).as_deref() == Ok("1") {
        panic!("{require}=1 but {test} cannot run: {reason}");
    }
    // Straight to the process's stderr: the test harness captures `eprintln!` and shows it
    // only for failed tests, and a skip must be visible in a passing run.
    let _ = writeln!(std::io::stderr(), "SKIPPED: {test}: {reason}");
}

/// Every file under `dir` (recursively; directories themselves are not listed), sorted.
pub fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = vec![];
    let mut dirs = vec![dir.to_path_buf()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap_or_else(|e| panic!("listing {}: {e}", d.display())) {
            let p = e.unwrap().path();
            if p.is_dir() {
                dirs.push(p);
            } else {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}
