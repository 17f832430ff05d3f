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
//!
//! The same campaign also survives its database going away: the coordinator runs on a
//! PostgreSQL cluster of the test's own, which is stopped (`pg_ctl stop -m fast`) mid-campaign
//! and started again on the same port. Calls that need the store meanwhile are answered
//! `UNAVAILABLE` (once the store's bounded wait for a connection ends, never a hang), the
//! coordinator reconnects by itself, and the campaign ends with the same bytes. A shorter
//! test checks just that for the RPCs, without a campaign.

use pushgen_artifacts::ArtifactStore;
use pushgen_e2e::cluster::{self, list_jobs};
use pushgen_e2e::{
    PostgresCluster, Proc, bin, json_of, postgres_program, postgres_url_or_skip, pushgen, wait_for,
};
use pushgen_proto::v1;
use std::collections::BTreeMap;
use std::path::Path;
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

/// Every artifact of campaign `id` in the local store at `artifacts`.
fn artifact_digests(artifacts: &Path, id: &str) -> BTreeMap<String, String> {
    let store = ArtifactStore::open(artifacts.to_str().unwrap()).unwrap();
    cluster::artifact_digests(&store, id)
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
    /// `None` where the PostgreSQL tests are not asked for ([`postgres_url_or_skip`]).
    fn create(test: &str) -> Option<Self> {
        let server = postgres_url_or_skip(test)?;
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
        let mut cmd = Command::new(postgres_program(tool));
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

/// What goes wrong mid-campaign.
#[derive(Clone, Copy)]
enum Fault<'a> {
    /// The coordinator is SIGKILLed and started again on the same port and store after
    /// this long (zero: at once).
    CoordinatorKilled { down_for: Duration },
    /// The coordinator's PostgreSQL cluster is stopped and started again on the same port;
    /// the coordinator keeps running.
    PostgresRestarted(&'a PostgresCluster),
}

/// Runs the smoke campaign through `fault`. `db` is the job store's URL (`None`: a SQLite
/// file in the test's directory).
fn campaign_survives(db: Option<&str>, fault: Fault<'_>) {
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

    // Strike once some jobs are done and a lease is held, so that one spans the fault.
    let before = wait_for("some jobs done and one leased", CAMPAIGN_TIMEOUT, || {
        let s = status(&endpoint, &id);
        (s["jobs"]["succeeded"].as_u64() >= Some(2) && s["jobs"]["leased"].as_u64() >= Some(1))
            .then_some(s)
    });
    assert_ne!(before["state"], "succeeded", "{before:#}");
    let (coordinator, up_at) = match fault {
        Fault::CoordinatorKilled { down_for } => {
            let restarted = kill_and_restart(first, data, db, down_for);
            let up_at = Instant::now();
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
            (restarted, up_at)
        }
        Fault::PostgresRestarted(cluster) => {
            let stopped_at = Instant::now();
            cluster.stop();
            // The database stays down until the coordinator has refused calls for want of
            // it: how long that takes is the store's connection wait, not chosen here.
            assert_store_calls_unavailable(&endpoint, &id);
            cluster.start();
            eprintln!(
                "PostgreSQL down {:.1} s ({} of {} jobs done when stopped)",
                stopped_at.elapsed().as_secs_f64(),
                before["jobs"]["succeeded"],
                before["jobs"]["total"]
            );
            (first, Instant::now())
        }
    };

    // `pushgen watch`, started before the fault, saw the campaign through (reconnecting
    // when its stream was cut).
    let exit = watch
        .wait_timeout(CAMPAIGN_TIMEOUT)
        .expect("pushgen watch did not end");
    let watch_log = std::fs::read_to_string(data.join("watch.log")).unwrap();
    assert!(exit.success(), "pushgen watch failed:\n{watch_log}");
    let lost = watch_log.contains("lost the coordinator at") && watch_log.contains("reconnected");
    if matches!(fault, Fault::CoordinatorKilled { .. }) {
        assert!(lost, "{watch_log}");
    } else {
        // Whether the stream is cut depends on when it last read the store.
        eprintln!("pushgen watch lost and reconnected its stream: {lost}");
    }
    let watched: serde_json::Value = watch_log
        .lines()
        .find_map(|l| serde_json::from_str(l).ok())
        .unwrap_or_else(|| panic!("no JSON status in:\n{watch_log}"));
    assert_eq!(watched["state"], "succeeded", "{watched:#}");
    eprintln!(
        "campaign done {:.1} s after the fault ended",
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
    let endpoint = coordinator.endpoint();
    let s = status(&endpoint, &id);
    assert_eq!(s["jobs"]["succeeded"], s["jobs"]["total"], "{s:#}");
    if matches!(fault, Fault::CoordinatorKilled { down_for } if !down_for.is_zero()) {
        // The leases held across the outage expired and their jobs were leased again.
        let jobs = list_jobs(&endpoint, TOKEN, &id);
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

/// SIGKILLs `first` and starts a coordinator again on its port and `db` after `down_for`.
fn kill_and_restart(first: Coordinator, data: &Path, db: &str, down_for: Duration) -> Coordinator {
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
    eprintln!(
        "coordinator down {:.1} s",
        killed_at.elapsed().as_secs_f64()
    );
    restarted
}

/// Longest a call may take before it counts as hung: far beyond the store's bounded wait
/// for a database connection (a few seconds), so only a hang reaches it.
const HUNG_CALL: Duration = Duration::from_secs(120);

/// With the job store's database down, calls of the coordinator at `endpoint` that need the
/// store (reading campaign `id`, a heartbeat, a lease) are answered `UNAVAILABLE`, saying
/// that the job store is unavailable, rather than hanging or failing as `INTERNAL`; a
/// registration, which needs no store, still works. How long each took is printed.
fn assert_store_calls_unavailable(endpoint: &str, id: &str) {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut campaigns = pushgen_proto::connect_campaigns(endpoint, TOKEN, None)
            .await
            .unwrap();
        let mut workers = pushgen_proto::connect_workers(endpoint, TOKEN, None)
            .await
            .unwrap();
        let worker_id = workers
            .register_worker(v1::RegisterWorkerRequest {
                name: "outage-probe".into(),
                kinds: vec![v1::JobKind::Noop as i32],
                eval_policies: vec![],
                spec_features: vec![],
            })
            .await
            .expect("RegisterWorker needs no store")
            .into_inner()
            .worker_id;
        let t = Instant::now();
        let get = campaigns
            .get_campaign(guarded(v1::GetCampaignRequest {
                campaign_id: id.to_string(),
            }))
            .await
            .map(drop);
        check_unavailable("GetCampaign", get, t);
        let t = Instant::now();
        let beat = workers
            .heartbeat(guarded(v1::HeartbeatRequest {
                worker_id: worker_id.clone(),
                leases: vec![v1::LeaseProgress {
                    job_id: 1,
                    lease_token: "0".repeat(32),
                    progress: 0.5,
                    samples: 0,
                    training: None,
                }],
            }))
            .await
            .map(drop);
        check_unavailable("Heartbeat", beat, t);
        let t = Instant::now();
        let lease = workers
            .lease_jobs(guarded(v1::LeaseJobsRequest {
                worker_id,
                kinds: vec![],
                eval_policies: vec![],
                max_jobs: 1,
                wait_ms: 0,
            }))
            .await
            .map(drop);
        check_unavailable("LeaseJobs", lease, t);
    });
}

/// `message` as a request that gives up after [`HUNG_CALL`].
fn guarded<T>(message: T) -> tonic::Request<T> {
    let mut r = tonic::Request::new(message);
    r.set_timeout(HUNG_CALL);
    r
}

/// Asserts that `rpc`, started at `t`, failed `UNAVAILABLE` naming the job store.
fn check_unavailable(rpc: &str, result: Result<(), tonic::Status>, t: Instant) {
    let status = result.expect_err(&format!("{rpc} succeeded with the database down"));
    eprintln!(
        "{rpc} with the database down: {:?} in {:.2} s: {}",
        status.code(),
        t.elapsed().as_secs_f64(),
        status.message()
    );
    assert_eq!(status.code(), tonic::Code::Unavailable, "{rpc}: {status:?}");
    assert!(
        status.message().contains("job store"),
        "{rpc}: {}",
        status.message()
    );
}

#[test]
fn workers_carry_on_after_the_coordinator_is_killed_and_restarted() {
    campaign_survives(
        None,
        Fault::CoordinatorKilled {
            down_for: Duration::ZERO,
        },
    );
}

#[test]
fn workers_carry_on_after_the_coordinator_is_down_longer_than_a_lease_ttl() {
    campaign_survives(
        None,
        Fault::CoordinatorKilled {
            down_for: LEASE_TTL * 2,
        },
    );
}

#[test]
fn workers_carry_on_after_a_coordinator_on_postgres_is_killed_and_restarted() {
    let test = "workers_carry_on_after_a_coordinator_on_postgres_is_killed_and_restarted";
    let Some(database) = PostgresDatabase::create(test) else {
        return;
    };
    campaign_survives(
        Some(&database.url),
        Fault::CoordinatorKilled {
            down_for: Duration::ZERO,
        },
    );
}

#[test]
fn campaign_survives_a_postgres_restart_with_the_same_bytes() {
    let test = "campaign_survives_a_postgres_restart_with_the_same_bytes";
    let Some(cluster) = PostgresCluster::start_or_skip(test) else {
        return;
    };
    campaign_survives(Some(&cluster.url()), Fault::PostgresRestarted(&cluster));
}

/// The RPCs alone, without a campaign: `UNAVAILABLE` while PostgreSQL is down, served again
/// (the store reconnected by itself) once it is back.
#[test]
fn rpcs_are_unavailable_while_postgres_is_down_and_served_once_it_is_back() {
    let test = "rpcs_are_unavailable_while_postgres_is_down_and_served_once_it_is_back";
    let Some(cluster) = PostgresCluster::start_or_skip(test) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let coordinator = Coordinator::start(dir.path(), &cluster.url(), "127.0.0.1:0", 1);
    let endpoint = coordinator.endpoint();
    let id = submit_smoke(&endpoint);
    cluster.stop();
    assert_store_calls_unavailable(&endpoint, &id);
    cluster.start();
    let s = status(&endpoint, &id);
    assert_eq!(s["state"], "queued", "{s:#}");
    assert!(s["jobs"]["total"].as_u64() > Some(0), "{s:#}");
}
