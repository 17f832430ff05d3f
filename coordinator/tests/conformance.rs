//! The job-store conformance suite: one generic function, [`suite`], run against every
//! backend. SQLite always runs (a temporary file); PostgreSQL runs when
//! `PUSHGEN_TEST_POSTGRES_URL` is set (`scripts/postgres-test.sh` starts a throwaway server)
//! and is skipped with a notice otherwise, unless `PUSHGEN_REQUIRE_POSTGRES=1` (CI), where a
//! missing URL fails.
//!
//! Time is passed explicitly (`now`), so expiry and backoff are tested without sleeping.

use pushgen_coordinator::server::{new_campaign, new_campaign_id};
use pushgen_coordinator::store::{
    self, Beat, Completion, JobStore, Lease, LeaseRequest, RetryPolicy, StoreError,
};
use pushgen_proto::{CampaignSpec, v1};
use std::time::Duration;

const ALL: [&str; 9] = pushgen_coordinator::dag::CLASS_PRIORITY;
const TTL: i64 = 1_000;
const RETRY: RetryPolicy = RetryPolicy {
    max_attempts: 3,
    backoff_base_ms: 100,
    backoff_max_ms: 250,
};

fn req(worker: &str, classes: &[&str], max: u32) -> LeaseRequest {
    LeaseRequest {
        worker_id: worker.into(),
        classes: classes.iter().map(|c| c.to_string()).collect(),
        max,
        ttl_ms: TTL,
    }
}

async fn lease<S: JobStore + ?Sized>(s: &S, classes: &[&str], max: u32, now: i64) -> Vec<Lease> {
    s.lease(&[req("w1", classes, max)], now)
        .await
        .unwrap()
        .pop()
        .unwrap()
}

fn output(campaign: &str, l: &Lease, records: u64) -> v1::ArtifactRef {
    v1::ArtifactRef {
        key: format!("campaigns/{campaign}/{}.bin", l.job.key),
        kind: l.job.kind.clone(),
        size_bytes: 100 + l.job.id as u64,
        records,
        sha256: format!("{:064x}", l.job.id),
    }
}

async fn complete<S: JobStore + ?Sized>(
    s: &S,
    l: &Lease,
    outputs: Vec<v1::ArtifactRef>,
    now: i64,
) -> Result<store::Completed, StoreError> {
    s.complete(
        &[Completion {
            job_id: l.job.id,
            token: l.token.clone(),
            outputs,
            summary_json: String::new(),
        }],
        now,
    )
    .await
    .unwrap()
    .pop()
    .unwrap()
}

async fn submit<S: JobStore + ?Sized>(s: &S, spec: &CampaignSpec, now: i64) -> String {
    let id = new_campaign_id();
    s.create_campaign(new_campaign(&id, spec), now)
        .await
        .unwrap();
    id
}

async fn state_of<S: JobStore + ?Sized>(s: &S, job_id: i64) -> v1::JobState {
    s.get_job(job_id).await.unwrap().unwrap().state
}

fn small() -> CampaignSpec {
    CampaignSpec::smoke().with_no_train()
}

/// DAG creation: every job of the plan, dependencies as planned, the right ones ready.
async fn dag_creation<S: JobStore + ?Sized>(s: &S) {
    let spec = CampaignSpec::smoke();
    let id = submit(s, &spec, 1_000).await;
    let c = s.get_campaign(&id).await.unwrap().unwrap();
    assert_eq!(c.state, v1::CampaignState::Queued);
    assert_eq!(c.jobs_total as usize, spec.job_count());
    let jobs = s.list_jobs(&id, None).await.unwrap();
    assert_eq!(jobs.len(), spec.job_count());
    let plan = pushgen_coordinator::dag::plan(&spec);
    for (j, p) in jobs.iter().zip(&plan) {
        assert_eq!(j.key, p.params.key_stem());
        let deps: Vec<String> = j
            .depends_on
            .iter()
            .map(|d| jobs.iter().find(|x| x.id == *d).unwrap().key.clone())
            .collect();
        let want: Vec<String> = p.deps.iter().map(|&d| plan[d].params.key_stem()).collect();
        let (mut a, mut b) = (deps, want);
        a.sort();
        b.sort();
        assert_eq!(a, b, "dependencies of {}", j.key);
        let expect = if p.deps.is_empty() {
            v1::JobState::Ready
        } else {
            v1::JobState::Blocked
        };
        assert_eq!(j.state, expect, "{}", j.key);
    }
    let ready = s.list_jobs(&id, Some(v1::JobState::Ready)).await.unwrap();
    assert_eq!(ready.len(), 4 + 2, "4 transitions + 2 baseline evaluations");
    assert!(s.get_campaign("nope").await.unwrap().is_none());
}

/// Dependency gating, outputs handed to dependants, the report getting every artifact, the
/// campaign succeeding when its last job completes.
async fn gating_inputs_and_success<S: JobStore + ?Sized>(s: &S) {
    let spec = small();
    let id = submit(s, &spec, 1_000).await;
    let mut now = 2_000;
    assert!(
        lease(s, &["solve", "rollouts", "report"], 10, now)
            .await
            .is_empty()
    );
    let t = lease(s, &["transitions"], 10, now).await;
    assert_eq!(t.len(), 4);
    assert_eq!(
        s.get_campaign(&id).await.unwrap().unwrap().state,
        v1::CampaignState::Running
    );
    for (i, l) in t.iter().enumerate() {
        assert!(lease(s, &["solve"], 1, now).await.is_empty(), "solve gated");
        let done = complete(s, l, vec![output(&id, l, 0)], now).await.unwrap();
        assert_eq!(done.unblocked, u32::from(i == 3));
        now += 1;
    }
    let solve = lease(s, &["solve"], 1, now).await;
    assert_eq!(solve.len(), 1);
    let mut want: Vec<String> = t.iter().map(|l| output(&id, l, 0).key).collect();
    want.sort();
    let got: Vec<String> = solve[0].inputs.iter().map(|a| a.key.clone()).collect();
    assert_eq!(got, want, "solve gets its transitions' outputs");
    assert_eq!(solve[0].inputs[0].sha256.len(), 64);
    complete(s, &solve[0], vec![output(&id, &solve[0], 0)], now)
        .await
        .unwrap();
    // Drain the rest in priority order.
    let mut records = 0;
    loop {
        let ls = lease(s, &ALL, 3, now).await;
        if ls.is_empty() {
            break;
        }
        for l in ls {
            if l.job.class == "report" {
                let keys: Vec<&str> = l.inputs.iter().map(|a| a.key.as_str()).collect();
                assert_eq!(
                    keys.len(),
                    spec.job_count() - 1,
                    "every artifact but its own"
                );
                assert!(keys.windows(2).all(|w| w[0] < w[1]), "sorted by key");
            }
            if l.job.class == "evaluate/expert" {
                assert_eq!(l.inputs.len(), 1);
                assert!(l.inputs[0].key.ends_with("experts/6x14/expert.bin"));
            }
            let n = if l.job.kind == "rollouts" { 10 } else { 0 };
            records += n;
            let done = complete(s, &l, vec![output(&id, &l, n)], now)
                .await
                .unwrap();
            assert_eq!(done.campaign_succeeded, l.job.class == "report");
        }
        now += 1;
    }
    assert_eq!(records, 20);
    let c = s.get_campaign(&id).await.unwrap().unwrap();
    assert_eq!(c.state, v1::CampaignState::Succeeded);
    assert_eq!(c.jobs_left, 0);
    let arts = s.list_artifacts(&id, 0).await.unwrap();
    assert_eq!(arts.len(), spec.job_count());
    assert!(arts.iter().all(|a| a.job_succeeded && !a.published));
    let stages = s.stage_counts(&id).await.unwrap();
    let rollouts = stages.iter().find(|r| r.class == "rollouts").unwrap();
    assert_eq!((rollouts.count, rollouts.samples), (2, 20));
}

/// Lease TTL, a fresh token per grant, heartbeat renewal, expired leases requeued, and
/// fencing: every report with the stale token is refused and changes nothing.
async fn leases_expiry_and_fencing<S: JobStore + ?Sized>(s: &S) {
    let id = submit(s, &small(), 1_000).await;
    let first = lease(s, &["transitions"], 1, 10_000).await.pop().unwrap();
    assert_eq!(first.job.attempt, 1);
    assert_eq!(first.job.lease_expires_ms, 10_000 + TTL);
    assert!(first.token.len() >= 16);
    // Heartbeat at 10,900 renews to 11,900: the reaper at 11,500 leaves it alone.
    let beat = |tok: &str, p: f64| Beat {
        job_id: first.job.id,
        token: tok.into(),
        progress: p,
        samples: 7,
    };
    assert!(
        s.heartbeat(&[beat(&first.token, 0.5)], TTL, 10_900)
            .await
            .unwrap()
            .is_empty()
    );
    assert!(s.reap_expired(&RETRY, 11_500).await.unwrap().is_empty());
    let j = s.get_job(first.job.id).await.unwrap().unwrap();
    assert_eq!(
        (j.progress, j.samples, j.lease_expires_ms),
        (0.5, 7, 11_900)
    );
    // Expired at 11,900: requeued at 12,000.
    let reaped = s.reap_expired(&RETRY, 12_000).await.unwrap();
    assert_eq!(reaped.len(), 1);
    assert!(reaped[0].requeued);
    assert_eq!(reaped[0].worker_id, "w1");
    assert_eq!(state_of(s, first.job.id).await, v1::JobState::Ready);
    // The same job comes back with a fresh token.
    let second = lease(s, &["transitions"], 1, 12_001).await.pop().unwrap();
    assert_eq!(second.job.id, first.job.id);
    assert_eq!(second.job.attempt, 2);
    assert_ne!(second.token, first.token);
    // The zombie's reports are all refused.
    let lost = s
        .heartbeat(&[beat(&first.token, 0.9)], TTL, 12_002)
        .await
        .unwrap();
    assert_eq!(lost.len(), 1);
    assert_eq!(lost[0].reason, v1::LeaseLoss::Expired);
    let before = s.get_job(first.job.id).await.unwrap().unwrap();
    let err = complete(s, &first, vec![output(&id, &first, 0)], 12_003)
        .await
        .unwrap_err();
    assert!(
        matches!(&err, StoreError::Fenced(m) if m.contains("leased again")),
        "{err}"
    );
    let err = s
        .fail(first.job.id, &first.token, "zombie", true, &RETRY, 12_004)
        .await
        .unwrap_err();
    assert!(matches!(err, StoreError::Fenced(_)), "{err}");
    let err = s
        .publish(first.job.id, &first.token, &output(&id, &first, 0), 12_005)
        .await
        .unwrap_err();
    assert!(matches!(err, StoreError::Fenced(_)), "{err}");
    let err = s
        .release(first.job.id, &first.token, 12_006)
        .await
        .unwrap_err();
    assert!(matches!(err, StoreError::Fenced(_)), "{err}");
    assert_eq!(s.get_job(first.job.id).await.unwrap().unwrap(), before);
    assert!(s.list_artifacts(&id, 0).await.unwrap().is_empty());
    // The current holder completes normally.
    complete(s, &second, vec![output(&id, &second, 0)], 12_007)
        .await
        .unwrap();
    // An unknown job in a heartbeat.
    let lost = s
        .heartbeat(
            &[Beat {
                job_id: 987_654_321,
                token: "x".into(),
                progress: 0.0,
                samples: 0,
            }],
            TTL,
            12_008,
        )
        .await
        .unwrap();
    assert_eq!(lost[0].reason, v1::LeaseLoss::UnknownJob);
}

/// Double completion with the same token is refused and changes nothing; a batch with one
/// refused completion still completes the others.
async fn double_complete_and_batches<S: JobStore + ?Sized>(s: &S) {
    let id = submit(s, &small(), 1_000).await;
    let ls = lease(s, &["transitions"], 3, 2_000).await;
    assert_eq!(ls.len(), 3);
    complete(s, &ls[0], vec![output(&id, &ls[0], 0)], 2_001)
        .await
        .unwrap();
    let before = s.get_job(ls[0].job.id).await.unwrap().unwrap();
    let left = s.get_campaign(&id).await.unwrap().unwrap().jobs_left;
    let err = complete(s, &ls[0], vec![output(&id, &ls[0], 99)], 2_002)
        .await
        .unwrap_err();
    assert!(
        matches!(&err, StoreError::Fenced(m) if m.contains("already completed")),
        "{err}"
    );
    assert_eq!(s.get_job(ls[0].job.id).await.unwrap().unwrap(), before);
    assert_eq!(s.get_campaign(&id).await.unwrap().unwrap().jobs_left, left);
    assert_eq!(
        s.list_artifacts(&id, 0).await.unwrap()[0].artifact.records,
        0
    );
    // Batch: [ok, stale, conflicting key, ok].
    let batch = vec![
        Completion {
            job_id: ls[1].job.id,
            token: ls[1].token.clone(),
            outputs: vec![output(&id, &ls[1], 0)],
            summary_json: "{\"a\":1}".into(),
        },
        Completion {
            job_id: ls[0].job.id,
            token: ls[0].token.clone(),
            outputs: vec![],
            summary_json: String::new(),
        },
        Completion {
            job_id: ls[2].job.id,
            token: ls[2].token.clone(),
            outputs: vec![output(&id, &ls[0], 0)], // ls[0]'s key: owned by another job
            summary_json: String::new(),
        },
    ];
    let r = s.complete(&batch, 2_003).await.unwrap();
    assert!(r[0].is_ok());
    assert!(matches!(r[1], Err(StoreError::Fenced(_))));
    assert!(matches!(r[2], Err(StoreError::Conflict(_))), "{:?}", r[2]);
    assert_eq!(
        state_of(s, ls[2].job.id).await,
        v1::JobState::Leased,
        "rolled back"
    );
    assert_eq!(
        s.get_job(ls[1].job.id).await.unwrap().unwrap().summary_json,
        "{\"a\":1}"
    );
    // A key outside the campaign is refused too.
    let mut outside = output(&id, &ls[2], 0);
    outside.key = "campaigns/other/x.bin".into();
    let err = complete(s, &ls[2], vec![outside], 2_004).await.unwrap_err();
    assert!(matches!(err, StoreError::Invalid(_)), "{err}");
    complete(s, &ls[2], vec![output(&id, &ls[2], 0)], 2_005)
        .await
        .unwrap();
    assert_eq!(
        s.get_campaign(&id).await.unwrap().unwrap().jobs_left,
        left - 2
    );
}

/// Retries with exponential backoff up to the attempt limit; then the job and its campaign
/// fail with the error visible and the campaign's other jobs are cancelled.
async fn retries_backoff_and_failure<S: JobStore + ?Sized>(s: &S) {
    let id = submit(s, &small(), 1_000).await;
    let l1 = lease(s, &["evaluate/baseline"], 1, 5_000)
        .await
        .pop()
        .unwrap();
    let f = s
        .fail(l1.job.id, &l1.token, "boom 1", true, &RETRY, 5_010)
        .await
        .unwrap();
    assert!(f.will_retry);
    assert_eq!(f.retry_at_ms, 5_110, "base backoff after attempt 1");
    let j = s.get_job(l1.job.id).await.unwrap().unwrap();
    assert_eq!(j.state, v1::JobState::Ready);
    assert!(j.error.contains("boom 1"));
    // Not leasable during the backoff: the other baseline evaluation comes instead.
    let other = lease(s, &["evaluate/baseline"], 1, 5_109)
        .await
        .pop()
        .unwrap();
    assert_ne!(other.job.id, l1.job.id);
    assert!(lease(s, &["evaluate/baseline"], 1, 5_109).await.is_empty());
    let l2 = lease(s, &["evaluate/baseline"], 1, 5_110)
        .await
        .pop()
        .unwrap();
    assert_eq!((l2.job.id, l2.job.attempt), (l1.job.id, 2));
    let f = s
        .fail(l2.job.id, &l2.token, "boom 2", true, &RETRY, 6_000)
        .await
        .unwrap();
    assert_eq!(f.retry_at_ms, 6_200, "doubled");
    let l3 = lease(s, &["evaluate/baseline"], 1, 6_200)
        .await
        .pop()
        .unwrap();
    assert_eq!(l3.job.attempt, 3);
    let f = s
        .fail(l3.job.id, &l3.token, "boom 3", true, &RETRY, 7_000)
        .await
        .unwrap();
    assert!(!f.will_retry && f.campaign_failed);
    let j = s.get_job(l3.job.id).await.unwrap().unwrap();
    assert_eq!(j.state, v1::JobState::Failed);
    let c = s.get_campaign(&id).await.unwrap().unwrap();
    assert_eq!(c.state, v1::CampaignState::Failed);
    assert!(
        c.error.contains("boom 3") && c.error.contains(&j.key),
        "{}",
        c.error
    );
    assert_eq!(state_of(s, other.job.id).await, v1::JobState::Cancelled);
    assert!(
        s.list_jobs(&id, Some(v1::JobState::Ready))
            .await
            .unwrap()
            .is_empty()
    );
    let lost = s
        .heartbeat(
            &[Beat {
                job_id: other.job.id,
                token: other.token.clone(),
                progress: 0.1,
                samples: 0,
            }],
            TTL,
            7_001,
        )
        .await
        .unwrap();
    assert_eq!(lost[0].reason, v1::LeaseLoss::Cancelled);
    // Backoff is capped.
    assert_eq!(RETRY.backoff_ms(3), 250);

    // Not retryable: fails at once.
    let id2 = submit(s, &small(), 8_000).await;
    let l = lease(s, &["transitions"], 1, 8_001).await.pop().unwrap();
    let f = s
        .fail(l.job.id, &l.token, "bad spec", false, &RETRY, 8_002)
        .await
        .unwrap();
    assert!(!f.will_retry && f.campaign_failed);
    assert_eq!(
        s.get_campaign(&id2).await.unwrap().unwrap().state,
        v1::CampaignState::Failed
    );

    // Expiry counts as an attempt: the last one fails the job and the campaign.
    let id3 = submit(s, &small(), 9_000).await;
    let mut now = 9_001;
    let mut job = 0;
    for attempt in 1..=3 {
        let l = lease(s, &["transitions"], 1, now).await.pop().unwrap();
        if attempt == 1 {
            job = l.job.id;
        }
        assert_eq!((l.job.id, l.job.attempt), (job, attempt));
        now += TTL + 1;
        let r = s.reap_expired(&RETRY, now).await.unwrap();
        assert_eq!(r.len(), 1);
        assert_eq!(r[0].requeued, attempt < 3);
    }
    let c = s.get_campaign(&id3).await.unwrap().unwrap();
    assert_eq!(c.state, v1::CampaignState::Failed);
    assert!(c.error.contains("expired"), "{}", c.error);
}

/// Cancel stops every unfinished job; a finished campaign keeps its state.
async fn cancel<S: JobStore + ?Sized>(s: &S) {
    let id = submit(s, &small(), 1_000).await;
    let l = lease(s, &["transitions"], 1, 2_000).await.pop().unwrap();
    let c = s.cancel_campaign(&id, 2_001).await.unwrap();
    assert_eq!(c.state, v1::CampaignState::Cancelled);
    assert_eq!(c.jobs_cancelled as usize, small().job_count());
    assert!(
        lease(s, &ALL, 100, 2_002)
            .await
            .iter()
            .all(|x| x.job.campaign_id != id)
    );
    let err = complete(s, &l, vec![], 2_003).await.unwrap_err();
    assert!(
        matches!(&err, StoreError::Fenced(m) if m.contains("cancelled")),
        "{err}"
    );
    let again = s.cancel_campaign(&id, 2_004).await.unwrap();
    assert_eq!(
        (again.state, again.jobs_cancelled),
        (v1::CampaignState::Cancelled, 0)
    );
    assert!(matches!(
        s.cancel_campaign("nope", 2_005).await,
        Err(StoreError::NotFound(_))
    ));
}

/// Published artifacts come back with a later lease; release does not use up an attempt.
async fn publish_and_release<S: JobStore + ?Sized>(s: &S) {
    let id = submit(s, &small(), 1_000).await;
    let l = lease(s, &["transitions"], 1, 2_000).await.pop().unwrap();
    let mut ckpt = output(&id, &l, 0);
    ckpt.key = format!("campaigns/{id}/checkpoints/step-00000100.safetensors");
    s.publish(l.job.id, &l.token, &ckpt, 2_001).await.unwrap();
    let arts = s.list_artifacts(&id, 0).await.unwrap();
    assert_eq!(arts.len(), 1);
    assert!(arts[0].published && !arts[0].job_succeeded);
    s.release(l.job.id, &l.token, 2_002).await.unwrap();
    let again = lease(s, &["transitions"], 1, 2_003).await.pop().unwrap();
    assert_eq!(again.job.id, l.job.id);
    assert_eq!(
        again.job.attempt, 1,
        "a release does not count as an attempt"
    );
    assert_eq!(again.published, vec![ckpt.clone()]);
    // Rewriting the same key by the same job is allowed (a retry writes the same bytes).
    s.publish(again.job.id, &again.token, &ckpt, 2_004)
        .await
        .unwrap();
    assert_eq!(s.list_artifacts(&id, 0).await.unwrap().len(), 1);
}

/// Concurrent lease batches never hand out a job twice.
async fn no_double_grants<S: JobStore + ?Sized>(s: &S) {
    let id = submit(s, &CampaignSpec::quick().with_no_train(), 1_000).await;
    let ready = s
        .list_jobs(&id, Some(v1::JobState::Ready))
        .await
        .unwrap()
        .len();
    let reqs: Vec<LeaseRequest> = (0..8)
        .map(|i| req(&format!("w{i}"), &["transitions", "evaluate/baseline"], 4))
        .collect();
    let (a, b) = tokio::join!(s.lease(&reqs, 2_000), s.lease(&reqs, 2_000));
    let mut ids: Vec<i64> = a
        .unwrap()
        .into_iter()
        .chain(b.unwrap())
        .flatten()
        .filter(|l| l.job.campaign_id == id)
        .map(|l| l.job.id)
        .collect();
    let n = ids.len();
    ids.sort();
    ids.dedup();
    assert_eq!(ids.len(), n, "a job was granted twice");
    assert_eq!(n, ready.min(64));
}

/// Cancels every unfinished campaign, so that each test leases only its own jobs (a
/// PostgreSQL database may also hold campaigns of earlier runs).
async fn reset<S: JobStore + ?Sized>(s: &S) {
    for c in s.list_campaigns(100_000).await.unwrap() {
        if !c.state.is_terminal() {
            s.cancel_campaign(&c.id, 0).await.unwrap();
        }
    }
}

/// The whole suite, against one store.
async fn suite<S: JobStore + ?Sized>(s: &S) {
    reset(s).await;
    dag_creation(s).await;
    reset(s).await;
    gating_inputs_and_success(s).await;
    reset(s).await;
    leases_expiry_and_fencing(s).await;
    reset(s).await;
    double_complete_and_batches(s).await;
    reset(s).await;
    retries_backoff_and_failure(s).await;
    reset(s).await;
    cancel(s).await;
    reset(s).await;
    publish_and_release(s).await;
    reset(s).await;
    no_double_grants(s).await;
    reset(s).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sqlite_conformance() {
    let dir = tempfile::tempdir().unwrap();
    let url = format!("sqlite://{}", dir.path().join("jobs.db").display());
    let s = store::open(&url).await.unwrap();
    assert_eq!(s.backend(), "sqlite");
    tokio::time::timeout(Duration::from_secs(120), suite(s.as_ref()))
        .await
        .expect("the suite took over 120 s");
    // Reopening runs the migrations again without error and keeps the data.
    drop(s);
    let s = store::open(&url).await.unwrap();
    assert!(!s.list_campaigns(100).await.unwrap().is_empty());
}

#[tokio::test]
async fn sqlite_claim_query_uses_the_partial_index() {
    let dir = tempfile::tempdir().unwrap();
    let s = store::SqliteStore::open(&format!(
        "sqlite://{}",
        dir.path().join("plan.db").display()
    ))
    .await
    .unwrap();
    let plan = s.explain_claim_plan().await.unwrap();
    assert!(plan.contains("jobs_ready"), "claim plan: {plan}");
    assert!(
        !plan.contains("SCAN jobs"),
        "claim plan scans the table: {plan}"
    );
    assert!(!plan.contains("TEMP B-TREE"), "claim plan sorts: {plan}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_conformance() {
    let Ok(url) = std::env::var("PUSHGEN_TEST_POSTGRES_URL") else {
        if std::env::var("PUSHGEN_REQUIRE_POSTGRES").as_deref() == Ok("1") {
            panic!(
                "PUSHGEN_REQUIRE_POSTGRES=1 but PUSHGEN_TEST_POSTGRES_URL is unset: \
                 source scripts/postgres-test.sh first"
            );
        }
        eprintln!(
            "SKIPPED postgres_conformance: PUSHGEN_TEST_POSTGRES_URL is unset \
             (source scripts/postgres-test.sh to run it)"
        );
        return;
    };
    let s = store::open(&url).await.unwrap();
    assert_eq!(s.backend(), "postgres");
    tokio::time::timeout(Duration::from_secs(120), suite(s.as_ref()))
        .await
        .expect("the suite took over 120 s");
    let plan = s.explain_claim().await.unwrap();
    eprintln!("postgres claim plan:\n{plan}");
}
