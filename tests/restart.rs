//! Whole-system tests of a coordinator restart, with real processes on loopback: a
//! `pushgen-coordinator serve` (SQLite file, local artifact directory) and two
//! `pushgen-worker`s run the smoke campaign data-only; the coordinator is SIGKILLed once some
//! jobs are done and a lease is held, and started again on the same port and store. The
//! workers register again and carry on, `pushgen watch` reconnects, and the campaign ends
//! `succeeded` with every artifact byte-identical to an undisturbed run of the same spec.
//! Once with the coordinator started again at once, once with it down for longer than a
//! lease TTL (the held leases expire and their jobs are redone), and once more at once on
//! PostgreSQL (a new database on the server `PUSHGEN_TEST_POSTGRES_URL` names; skipped, and
//! said so, when that is unset).

use pushgen_artifacts::{ArtifactStore, Manifest, verify_manifest};
use pushgen_e2e::{Proc, bin, json_of, pushgen, wait_for};
use pushgen_proto::v1;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// The whole campaign, restart included, must end within this.
const CAMPAIGN_TIMEOUT: Duration = Duration::from_secs(300);
/// The coordinator's lease TTL in these tests (`--lease-ttl-s`).
const LEASE_TTL: Duration = Duration::from_secs(2);
const TOKEN: &str = "e2e-token-restart";

/// A coordinator process and the files it was started with.
struct Coordinator {
    proc: Proc,
    /// `host:port` of its gRPC listener.
    grpc_addr: String,
}

impl Coordinator {
    /// Starts `pushgen-coordinator serve` on `listen` (port 0: a free one) with the job store
    /// `db` and artifacts under `data`, short leases (2 s TTL, heartbeats every 0.3 s) and a
    /// 0.2 s retry backoff; returns once it listens. `run` numbers the log file.
    fn start(data: &Path, db: &str, listen: &str, run: u32) -> Self {
        let token_file = data.join("token");
        std::fs::write(&token_file, TOKEN).unwrap();
        let ready = data.join("ready.json");
        // A stale file from the previous run would be read as this one's.
        let _ = std::fs::remove_file(&ready);
        let ttl = LEASE_TTL.as_secs().to_string();
        let proc = Proc::start_with_env(
            "coordinator",
            &bin("pushgen-coordinator"),
            &[
                "serve",
                "--db",
                db,
                "--artifacts",
                data.join("artifacts").to_str().unwrap(),
                "--listen",
                listen,
                "--metrics-listen",
                "127.0.0.1:0",
                "--token-file",
                token_file.to_str().unwrap(),
                "--ready-file",
                ready.to_str().unwrap(),
                "--lease-ttl-s",
                &ttl,
                "--heartbeat-s",
                "0.3",
                "--backoff-s",
                "0.2",
            ],
            &[("RUST_LOG", "info")],
            &data.join(format!("coordinator-{run}.log")),
        );
        let grpc_addr = wait_for("the coordinator", Duration::from_secs(60), || {
            let v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&ready).ok()?).ok()?;
            Some(v["grpc"].as_str()?.to_string())
        });
        Self { proc, grpc_addr }
    }

    fn endpoint(&self) -> String {
        format!("http://{}", self.grpc_addr)
    }
}

/// `pushgen-worker --threads 1` connected to `endpoint`, logging at info level to
/// `data/{name}.log`.
fn worker(data: &Path, endpoint: &str, name: &str) -> Proc {
    Proc::start_with_env(
        name,
        &bin("pushgen-worker"),
        &[
            "--threads",
            "1",
            "--endpoint",
            endpoint,
            "--token",
            TOKEN,
            "--name",
            name,
        ],
        &[("RUST_LOG", "info")],
        &data.join(format!("{name}.log")),
    )
}

/// `pushgen submit --preset smoke --no-train`: the campaign id.
fn submit_smoke(endpoint: &str) -> String {
    let out = pushgen(&[
        "submit",
        "--endpoint",
        endpoint,
        "--token",
        TOKEN,
        "--preset",
        "smoke",
        "--no-train",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap().trim().to_string()
}

/// `pushgen status ID --json`.
fn status(endpoint: &str, id: &str) -> serde_json::Value {
    json_of(&pushgen(&[
        "status",
        id,
        "--json",
        "--endpoint",
        endpoint,
        "--token",
        TOKEN,
    ]))
}

/// The jobs of campaign `id`, from the coordinator.
fn list_jobs(endpoint: &str, id: &str) -> Vec<v1::JobInfo> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut c = pushgen_proto::connect_campaigns(endpoint, TOKEN, None)
            .await
            .unwrap();
        c.list_jobs(v1::ListJobsRequest {
            campaign_id: id.to_string(),
            state: 0,
        })
        .await
        .unwrap()
        .into_inner()
        .jobs
    })
}

/// Every artifact of campaign `id` (manifest verified against the store): key relative to
/// the campaign -> sha256.
fn artifact_digests(artifacts: &Path, id: &str) -> BTreeMap<String, String> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let store = ArtifactStore::open(artifacts.to_str().unwrap()).unwrap();
    let m = rt.block_on(async {
        let m = Manifest::read_campaign(&store, id).await.unwrap();
        verify_manifest(&store, &m).await.unwrap();
        m
    });
    let prefix = format!("campaigns/{id}/");
    m.artifacts
        .iter()
        .map(|e| {
            let key = e.key.strip_prefix(&prefix).unwrap_or(&e.key).to_string();
            (key, e.sha256.clone())
        })
        .collect()
}

/// Lines of `log` that contain `needle`.
fn lines_with(log: &Path, needle: &str) -> Vec<String> {
    std::fs::read_to_string(log)
        .unwrap_or_default()
        .lines()
        .filter(|l| l.contains(needle))
        .map(str::to_string)
        .collect()
}

/// A new PostgreSQL database on the server `PUSHGEN_TEST_POSTGRES_URL` names, dropped when
/// this is dropped (made and dropped with PostgreSQL's `createdb` and `dropdb`, from
/// `PUSHGEN_PG_BIN`, as `scripts/postgres-test.sh` finds them).
struct PostgresDatabase {
    server: String,
    name: String,
    /// The database's URL.
    url: String,
}

impl PostgresDatabase {
    /// `None`, said on stderr, when `PUSHGEN_TEST_POSTGRES_URL` is unset (a panic when
    /// `PUSHGEN_REQUIRE_POSTGRES=1`).
    fn create(test: &str) -> Option<Self> {
        let Ok(server) = std::env::var("PUSHGEN_TEST_POSTGRES_URL") else {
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
            return None;
        };
        let name = format!("pushgen_restart_{}", std::process::id());
        Self::pg_tool("createdb", &server, &name);
        // The server URL with its database (the path) replaced; query parameters dropped.
        let base = server.split('?').next().unwrap_or_default();
        let host_at = base.find("://").map_or(0, |i| i + 3);
        let root = base[host_at..]
            .find('/')
            .map_or(base, |i| &base[..host_at + i]);
        let url = format!("{root}/{name}");
        Some(Self { server, name, url })
    }

    fn pg_tool(tool: &str, server: &str, name: &str) {
        let bin = std::env::var("PUSHGEN_PG_BIN").map_or_else(
            |_| PathBuf::from("/usr/lib/postgresql/15/bin"),
            PathBuf::from,
        );
        let mut cmd = Command::new(bin.join(tool));
        if tool == "dropdb" {
            cmd.arg("--force");
        }
        let out = cmd
            .arg(format!("--maintenance-db={server}"))
            .arg(name)
            .output()
            .unwrap_or_else(|e| panic!("running {tool}: {e}"));
        assert!(
            out.status.success(),
            "{tool} {name}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

impl Drop for PostgresDatabase {
    fn drop(&mut self) {
        Self::pg_tool("dropdb", &self.server, &self.name);
    }
}

/// Runs the smoke campaign through a coordinator SIGKILL; the coordinator is started again
/// on the same store after `down_for` (zero: at once). `db` is the job store's URL (`None`:
/// a SQLite file in the test's directory).
fn campaign_survives_a_coordinator_restart(db: Option<&str>, down_for: Duration) {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path();
    let artifacts = data.join("artifacts");
    let sqlite = format!("sqlite://{}", data.join("jobs.db").display());
    let db = db.unwrap_or(&sqlite);
    let first = Coordinator::start(data, db, "127.0.0.1:0", 1);
    let endpoint = first.endpoint();
    let workers = ["worker-a", "worker-b"];
    let _workers: Vec<Proc> = workers
        .iter()
        .map(|name| worker(data, &endpoint, name))
        .collect();
    let id = submit_smoke(&endpoint);
    let mut watch = Proc::start(
        "watch",
        &bin("pushgen"),
        &[
            "watch",
            &id,
            "--json",
            "--endpoint",
            &endpoint,
            "--token",
            TOKEN,
        ],
        &data.join("watch.log"),
    );

    // Kill once some jobs are done and a lease is held, so that one spans the restart.
    let before = wait_for("some jobs done and one leased", CAMPAIGN_TIMEOUT, || {
        let s = status(&endpoint, &id);
        (s["jobs"]["succeeded"].as_u64() >= Some(2) && s["jobs"]["leased"].as_u64() >= Some(1))
            .then_some(s)
    });
    assert_ne!(before["state"], "succeeded", "{before:#}");
    let Coordinator {
        proc: mut killed,
        grpc_addr,
    } = first;
    killed.signal(nix::sys::signal::Signal::SIGKILL);
    assert!(
        killed.wait_timeout(Duration::from_secs(10)).is_some(),
        "the coordinator did not die on SIGKILL"
    );
    drop(killed);
    let killed_at = Instant::now();
    if !down_for.is_zero() {
        // Staying down is what is tested here, not a wait for something to happen.
        std::thread::sleep(down_for);
    }

    let restarted = Coordinator::start(data, db, &grpc_addr, 2);
    let up_at = Instant::now();
    eprintln!(
        "coordinator down {:.1} s ({} of {} jobs done when killed)",
        (up_at - killed_at).as_secs_f64(),
        before["jobs"]["succeeded"],
        before["jobs"]["total"]
    );
    for name in workers {
        let log = data.join(format!("{name}.log"));
        wait_for(
            &format!("{name} to register again"),
            Duration::from_secs(60),
            || (!lines_with(&log, "registered again").is_empty()).then_some(()),
        );
        eprintln!(
            "{name} registered again {:.2} s after the coordinator was back",
            up_at.elapsed().as_secs_f64()
        );
    }

    // `pushgen watch`, started before the kill, reconnected and saw the campaign through.
    let exit = watch
        .wait_timeout(CAMPAIGN_TIMEOUT)
        .expect("pushgen watch did not end");
    let watch_log = std::fs::read_to_string(data.join("watch.log")).unwrap();
    assert!(exit.success(), "pushgen watch failed:\n{watch_log}");
    assert!(
        watch_log.contains("lost the coordinator at") && watch_log.contains("reconnected"),
        "{watch_log}"
    );
    let watched: serde_json::Value = watch_log
        .lines()
        .find_map(|l| serde_json::from_str(l).ok())
        .unwrap_or_else(|| panic!("no JSON status in:\n{watch_log}"));
    assert_eq!(watched["state"], "succeeded", "{watched:#}");
    eprintln!(
        "campaign done {:.1} s after the restart",
        up_at.elapsed().as_secs_f64()
    );
    // What the workers went through, for the test's output.
    for name in workers {
        let log = data.join(format!("{name}.log"));
        for needle in [
            "registered again",
            "lease lost",
            "completion failed",
            "fenced",
        ] {
            eprintln!(
                "{name}: {} line(s) with {needle:?}",
                lines_with(&log, needle).len()
            );
        }
    }
    let endpoint = restarted.endpoint();
    let s = status(&endpoint, &id);
    assert_eq!(s["jobs"]["succeeded"], s["jobs"]["total"], "{s:#}");
    if !down_for.is_zero() {
        // The leases held across the outage expired and their jobs were leased again.
        let jobs = list_jobs(&endpoint, &id);
        assert!(
            jobs.iter().any(|j| j.attempt >= 2),
            "no job was leased again: {jobs:#?}"
        );
    }

    // Every artifact byte-identical to an undisturbed run of the same spec.
    let reference = submit_smoke(&endpoint);
    let undisturbed = wait_for("the undisturbed run", CAMPAIGN_TIMEOUT, || {
        let s = status(&endpoint, &reference);
        matches!(
            s["state"].as_str(),
            Some("succeeded" | "failed" | "cancelled")
        )
        .then_some(s)
    });
    assert_eq!(undisturbed["state"], "succeeded", "{undisturbed:#}");
    let disturbed = artifact_digests(&artifacts, &id);
    assert!(!disturbed.is_empty());
    assert_eq!(disturbed, artifact_digests(&artifacts, &reference));
}

#[test]
fn workers_carry_on_after_the_coordinator_is_killed_and_restarted() {
    campaign_survives_a_coordinator_restart(None, Duration::ZERO);
}

#[test]
fn workers_carry_on_after_the_coordinator_is_down_longer_than_a_lease_ttl() {
    campaign_survives_a_coordinator_restart(None, LEASE_TTL * 2);
}

#[test]
fn workers_carry_on_after_a_coordinator_on_postgres_is_killed_and_restarted() {
    let test = "workers_carry_on_after_a_coordinator_on_postgres_is_killed_and_restarted";
    let Some(database) = PostgresDatabase::create(test) else {
        return;
    };
    campaign_survives_a_coordinator_restart(Some(&database.url), Duration::ZERO);
}
