//! Storage faults, with real processes on loopback:
//!
//! - an S3 outage (a proxy in front of moto, cut and restored on the same port, so the
//!   bucket keeps its objects): requests are retried inside the store with backoff, within
//!   bounds, and past them fail naming the operation and the key; a smoke campaign whose S3
//!   goes away for 4 s mid-campaign ends `succeeded` with every artifact byte-identical to
//!   an undisturbed run (skipped, and said so, without an S3 server; failing instead under
//!   `PUSHGEN_REQUIRE_S3=1`);
//! - corruption at rest: an expert file with one byte flipped after its solve job published
//!   it fails the first job that reads it, at once (retrying cannot repair a published key),
//!   and the campaign's error in `pushgen status` names the key and both sha256s.

use pushgen_agent::{AgentConfig, Connection, run_agent};
use pushgen_artifacts::store::S3Retry;
use pushgen_artifacts::{ArtifactKind, ArtifactStore, Error, sha256_hex};
use pushgen_e2e::cluster::{Cluster, artifact_digests};
use pushgen_e2e::s3::{S3Server, TcpProxy};
use pushgen_e2e::{files_under, skip_or_fail, wait_for};
use pushgen_proto::v1;
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

/// A whole campaign, fault included, must end within this.
const CAMPAIGN_TIMEOUT: Duration = Duration::from_secs(300);
/// How long the S3 outage of the whole-system test lasts: longer than the workers' store
/// retries (1 s there), shorter than the coordinator's 4 attempts (backoffs 1 + 2 + 4 s).
const OUTAGE: Duration = Duration::from_secs(4);

/// The S3 server with a fresh bucket for `test`, or `None` after saying why it is skipped.
fn s3_or_skip(test: &str) -> Option<(S3Server, String)> {
    match S3Server::start() {
        Ok(s3) => {
            let bucket = format!("pushgen-faults-{}-{}", std::process::id(), test.len());
            s3.create_bucket(&bucket).unwrap();
            Some((s3, bucket))
        }
        Err(reason) => {
            skip_or_fail("PUSHGEN_REQUIRE_S3", test, &reason);
            None
        }
    }
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

/// Store level: while S3 is away, a request is retried with backoff and succeeds once S3 is
/// back within the retry bounds; past them it fails naming the operation and the key, and a
/// failed put leaves nothing behind. The create-only put goes out as `If-None-Match: *`.
#[test]
fn s3_requests_ride_out_an_outage_within_their_retries_and_name_the_key_past_them() {
    let test = "s3_requests_ride_out_an_outage_within_their_retries_and_name_the_key_past_them";
    let Some((s3, bucket)) = s3_or_skip(test) else {
        return;
    };
    let proxy = TcpProxy::start(s3.addr());
    let url = format!("s3://{bucket}/outage");
    let patient = ArtifactStore::open_with(
        &url,
        &S3Server::options(&proxy.endpoint(), Some(S3Retry::DEFAULT)),
    )
    .unwrap();
    let brief = S3Retry {
        max_retries: 3,
        retry_timeout: Duration::from_millis(500),
        init_backoff: Duration::from_millis(50),
        max_backoff: Duration::from_millis(200),
    };
    let impatient =
        ArtifactStore::open_with(&url, &S3Server::options(&proxy.endpoint(), Some(brief))).unwrap();
    let rt = runtime();
    rt.block_on(async {
        let before = patient
            .put("a/before.bin", b"before".to_vec(), ArtifactKind::Report, 0)
            .await
            .unwrap();
        let sent = String::from_utf8_lossy(&proxy.client_bytes()).to_ascii_lowercase();
        assert!(
            sent.contains("put /") && sent.contains("if-none-match: *"),
            "the put did not go out as a conditional PutObject"
        );

        proxy.cut();
        for (op, result) in [
            (
                "put",
                impatient
                    .put("a/lost.bin", b"lost".to_vec(), ArtifactKind::Report, 0)
                    .await
                    .map(drop),
            ),
            ("get", impatient.get_verified(&before).await.map(drop)),
        ] {
            let err = result.expect_err("S3 is away");
            let text = err.to_string();
            assert!(
                matches!(&err, Error::Store { op: o, .. } if *o == op),
                "{err:?}"
            );
            let key = if op == "put" {
                "a/lost.bin"
            } else {
                "a/before.bin"
            };
            assert!(text.contains(key) && text.contains(op), "{text}");
            eprintln!("past the retries: {text}");
        }

        // A put and a get started during the outage finish once S3 is back.
        let put = tokio::spawn({
            let store = patient.clone();
            async move {
                store
                    .put("a/during.bin", b"during".to_vec(), ArtifactKind::Report, 0)
                    .await
            }
        });
        let get = tokio::spawn({
            let (store, r) = (patient.clone(), before.clone());
            async move { store.get_verified(&r).await }
        });
        // Being away is the fault under test, not a wait for something to happen.
        tokio::time::sleep(Duration::from_secs(2)).await;
        assert!(!put.is_finished() && !get.is_finished(), "S3 was away");
        proxy.restore();
        let during = put.await.unwrap().unwrap();
        assert_eq!(get.await.unwrap().unwrap().as_ref(), b"before");
        assert_eq!(
            patient.get_verified(&during).await.unwrap().as_ref(),
            b"during"
        );
        assert!(
            !patient.exists("a/lost.bin").await.unwrap(),
            "a failed put left an object"
        );
    });
    eprintln!(
        "{} connections through the proxy; retries per store: {:?}",
        proxy.accepted(),
        S3Retry::DEFAULT
    );
}

/// Whole system: the smoke campaign (data only) on S3 through a proxy that is cut for
/// [`OUTAGE`] once some jobs are done and one is leased. The workers' store gives up after
/// 1 s (`PUSHGEN_S3_RETRY_TIMEOUT_S`), so a job that touches S3 during the outage fails and
/// the coordinator retries it; the campaign ends `succeeded` with every artifact
/// byte-identical to an undisturbed run of the same spec.
#[test]
fn a_campaign_on_s3_survives_an_outage_with_the_same_bytes() {
    let test = "a_campaign_on_s3_survives_an_outage_with_the_same_bytes";
    let Some((s3, bucket)) = s3_or_skip(test) else {
        return;
    };
    let proxy = TcpProxy::start(s3.addr());
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path();
    let endpoint = proxy.endpoint();
    let env = [
        ("AWS_ENDPOINT_URL", endpoint.as_str()),
        ("AWS_ACCESS_KEY_ID", "test"),
        ("AWS_SECRET_ACCESS_KEY", "test"),
        ("AWS_REGION", "us-east-1"),
        ("PUSHGEN_S3_RETRY_TIMEOUT_S", "1"),
    ];
    let url = format!("s3://{bucket}/campaigns-on-s3");
    let cluster = Cluster::start(data, &url, &env);
    let names = ["worker-a", "worker-b"];
    let _workers: Vec<_> = names.iter().map(|n| cluster.worker(data, n)).collect();
    let smoke = ["--preset", "smoke", "--no-train"];
    let id = cluster.submit(&smoke);

    let before = wait_for("some jobs done and one leased", CAMPAIGN_TIMEOUT, || {
        let s = cluster.status(&id);
        (s["jobs"]["succeeded"].as_u64() >= Some(2) && s["jobs"]["leased"].as_u64() >= Some(1))
            .then_some(s)
    });
    assert_ne!(before["state"], "succeeded", "{before:#}");
    proxy.cut();
    // Being away is the fault under test, not a wait for something to happen.
    std::thread::sleep(OUTAGE);
    proxy.restore();
    eprintln!(
        "S3 away {:?} with {} of {} jobs done",
        OUTAGE, before["jobs"]["succeeded"], before["jobs"]["total"]
    );

    let done = cluster.wait_until_done(&id, CAMPAIGN_TIMEOUT);
    assert_eq!(done["state"], "succeeded", "{done:#}");
    let retried: Vec<String> = cluster
        .jobs(&id)
        .into_iter()
        .filter(|j| j.attempt >= 2)
        .map(|j| format!("{} (attempt {}): {}", j.key, j.attempt, j.error))
        .collect();
    eprintln!("jobs the outage cost an attempt: {retried:#?}");
    for name in names {
        let log = std::fs::read_to_string(data.join(format!("{name}.log"))).unwrap();
        for line in log.lines().filter(|l| l.contains("job failed")) {
            eprintln!("{name}: {line}");
        }
    }

    let reference = cluster.submit(&smoke);
    let undisturbed = cluster.wait_until_done(&reference, CAMPAIGN_TIMEOUT);
    assert_eq!(undisturbed["state"], "succeeded", "{undisturbed:#}");
    let direct = ArtifactStore::open_with(&url, &S3Server::options(&s3.endpoint, None)).unwrap();
    let disturbed = artifact_digests(&direct, &id);
    assert!(!disturbed.is_empty());
    assert_eq!(disturbed, artifact_digests(&direct, &reference));
    eprintln!(
        "{} artifacts byte-identical to the undisturbed run",
        disturbed.len()
    );
}

/// The jobs of kind `kind` in `jobs`: how many, and how many succeeded.
fn of_kind(jobs: &[v1::JobInfo], kind: v1::JobKind) -> (usize, usize) {
    let of: Vec<_> = jobs.iter().filter(|j| j.kind == kind as i32).collect();
    let ok = of
        .iter()
        .filter(|j| j.state == v1::JobState::Succeeded as i32)
        .count();
    (of.len(), ok)
}

/// Flips one byte in the middle of the file at `path`: (sha256 before, sha256 after).
fn flip_a_byte(path: &Path) -> (String, String) {
    let mut bytes = std::fs::read(path).unwrap();
    let before = sha256_hex(&bytes);
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x01;
    std::fs::write(path, &bytes).unwrap();
    (before, sha256_hex(&bytes))
}

/// Corruption at rest: the smoke campaign (data only, local artifact directory) runs its
/// transitions and solve jobs in an agent in this process, which then stops; a byte of one
/// expert file is flipped on disk; a worker started then leases the jobs that read the
/// experts. The first to read the damaged one fails, not retryable, and the campaign fails at
/// once with an error naming the key and both sha256s.
#[test]
fn a_corrupted_expert_fails_its_reader_naming_the_key_and_both_sha256s() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path();
    let artifacts = data.join("artifacts");
    let cluster = Cluster::start(data, artifacts.to_str().unwrap(), &[]);
    let id = cluster.submit(&["--preset", "smoke", "--no-train"]);

    // Only the stages before the experts' readers.
    let connection = Connection {
        endpoint: cluster.endpoint.clone(),
        token: cluster.token.clone(),
        tls: None,
    };
    let config = AgentConfig {
        name: "solver".into(),
        kinds: vec![v1::JobKind::Transitions, v1::JobKind::Solve],
        eval_policies: vec![],
        lease_wait: Duration::from_millis(500),
        drain_timeout: Duration::from_secs(30),
        max_jobs: None,
    };
    let rt = runtime();
    let (stop, stopped) = tokio::sync::watch::channel(false);
    let agent = rt.spawn(async move {
        run_agent(
            &connection,
            config,
            Arc::new(pushgen_worker::SimExecutor),
            stopped,
        )
        .await
    });
    wait_for("every solve job done", CAMPAIGN_TIMEOUT, || {
        let (solves, done) = of_kind(&cluster.jobs(&id), v1::JobKind::Solve);
        (solves > 0 && done == solves).then_some(())
    });
    stop.send(true).unwrap();
    let stats = rt.block_on(agent).unwrap().unwrap();
    eprintln!("in-process agent: {stats:?}");

    let experts = artifacts.join(format!("campaigns/{id}/experts"));
    let victims = files_under(&experts);
    let victim = victims.first().expect("no expert file").clone();
    let key = victim
        .strip_prefix(&artifacts)
        .unwrap()
        .to_str()
        .unwrap()
        .to_string();
    let (published, damaged) = flip_a_byte(&victim);

    let _worker = cluster.worker(data, "reader");
    let done = cluster.wait_until_done(&id, CAMPAIGN_TIMEOUT);
    assert_eq!(done["state"], "failed", "{done:#}");
    let error = done["error"].as_str().unwrap_or_default();
    assert!(
        error.contains(&key) && error.contains(&published) && error.contains(&damaged),
        "the campaign's error does not name {key}, {published} and {damaged}: {error}"
    );
    assert!(error.contains("not retryable"), "{error}");
    let failed: Vec<_> = cluster
        .jobs(&id)
        .into_iter()
        .filter(|j| j.state == v1::JobState::Failed as i32)
        .collect();
    assert_eq!(failed.len(), 1, "{failed:#?}");
    assert_eq!(failed[0].attempt, 1, "a corrupted input was retried");
    // The published expert keeps its damaged bytes: put refuses to change a published key.
    let store = ArtifactStore::open(artifacts.to_str().unwrap()).unwrap();
    let rewrite = rt.block_on(store.put(&key, b"repair".to_vec(), ArtifactKind::Expert, 0));
    assert!(
        matches!(rewrite, Err(Error::AlreadyPublished { .. })),
        "{rewrite:?}"
    );
    eprintln!("pushgen status error: {error}");
}
