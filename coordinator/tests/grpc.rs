//! The coordinator over real gRPC on loopback (port 0): auth refusals, spec validation, the
//! smoke campaign driven through the real client in DAG order to success, WatchCampaign
//! events, a zombie's CompleteJob refused after its lease expired and was re-granted, the
//! report, the metrics endpoints, the health service, and TLS.

use pushgen_coordinator::{RetryPolicy, TlsFiles};
use pushgen_proto::v1::campaigns_client::CampaignsClient;
use pushgen_proto::v1::{self, campaign_event::Event};
use pushgen_proto::{AuthChannel, CampaignSpec, ClientTls};
use std::collections::{HashMap, HashSet};
use std::net::SocketAddr;
use std::time::Duration;
use tonic::Code;

const TOKEN: &str = "s3cret-token";

mod support;
use support::Running;

async fn start(tls: Option<TlsFiles>) -> Running {
    Running::start(TOKEN, "file:///tmp/pushgen-artifacts", |config| {
        config.lease_ttl = Duration::from_millis(400);
        config.heartbeat_interval = Duration::from_millis(100);
        config.retry = RetryPolicy {
            max_attempts: 3,
            backoff_base_ms: 10,
            backoff_max_ms: 100,
        };
        config.tls = tls;
    })
    .await
}

/// `GET path` with the token (which `/status` needs), asserting `200 OK`.
async fn http_get(addr: SocketAddr, path: &str) -> String {
    let (code, body) = support::http_get(addr, path, Some(&format!("Bearer {TOKEN}"))).await;
    assert_eq!(code, 200, "{body}");
    body
}

fn all_kinds() -> Vec<i32> {
    [
        v1::JobKind::Transitions,
        v1::JobKind::Solve,
        v1::JobKind::Rollouts,
        v1::JobKind::Train,
        v1::JobKind::Evaluate,
        v1::JobKind::Report,
    ]
    .iter()
    .map(|k| *k as i32)
    .collect()
}

fn all_policies() -> Vec<i32> {
    [
        v1::EvalPolicy::Baseline,
        v1::EvalPolicy::Expert,
        v1::EvalPolicy::Learned,
    ]
    .iter()
    .map(|p| *p as i32)
    .collect()
}

type Workers = pushgen_proto::v1::workers_client::WorkersClient<AuthChannel>;

/// A campaigns and a workers client of `srv`, with the token.
async fn clients(srv: &Running) -> (CampaignsClient<AuthChannel>, Workers) {
    let ep = format!("http://{}", srv.grpc);
    let c = pushgen_proto::connect_campaigns(&ep, TOKEN, None)
        .await
        .unwrap();
    let w = pushgen_proto::connect_workers(&ep, TOKEN, None)
        .await
        .unwrap();
    (c, w)
}

async fn register(w: &mut Workers, name: &str) -> v1::RegisterWorkerResponse {
    w.register_worker(v1::RegisterWorkerRequest {
        name: name.into(),
        kinds: all_kinds(),
        eval_policies: all_policies(),
        spec_features: pushgen_proto::SPEC_FEATURES
            .iter()
            .map(|f| f.to_string())
            .collect(),
    })
    .await
    .unwrap()
    .into_inner()
}

async fn lease_one(w: &mut Workers, worker: &str, wait_ms: u32) -> Option<v1::LeasedJob> {
    w.lease_jobs(v1::LeaseJobsRequest {
        worker_id: worker.into(),
        kinds: vec![],
        eval_policies: vec![],
        max_jobs: 1,
        wait_ms,
    })
    .await
    .unwrap()
    .into_inner()
    .jobs
    .pop()
}

fn output_of(j: &v1::LeasedJob) -> v1::ArtifactRef {
    let records = if j.kind == v1::JobKind::Rollouts as i32 {
        40
    } else {
        0
    };
    v1::ArtifactRef {
        key: format!("{}{}.out", j.key_prefix, j.key),
        kind: v1::JobKind::try_from(j.kind).unwrap().name().into(),
        size_bytes: 1000,
        records,
        sha256: format!("{:064x}", j.job_id),
    }
}

async fn auth_refusals(addr: SocketAddr) {
    let channel = pushgen_proto::connect(&addr.to_string(), None)
        .await
        .unwrap();
    let mut bare = CampaignsClient::new(channel.clone());
    let e = bare
        .list_campaigns(v1::ListCampaignsRequest::default())
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    assert!(
        e.message().contains("missing bearer token"),
        "{}",
        e.message()
    );
    let mut wrong = pushgen_proto::campaigns_client(channel.clone(), "nope").unwrap();
    let e = wrong
        .list_campaigns(v1::ListCampaignsRequest::default())
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    assert!(
        e.message().contains("wrong bearer token"),
        "{}",
        e.message()
    );
    let mut wrong_w = pushgen_proto::workers_client(channel.clone(), "nope").unwrap();
    let e = wrong_w
        .register_worker(v1::RegisterWorkerRequest::default())
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    // The health service answers without a token (for probes).
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let h = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "pushgen.v1.Workers".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        h.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_end_to_end() {
    tokio::time::timeout(Duration::from_secs(90), end_to_end())
        .await
        .expect("the gRPC test took over 90 s");
}

async fn end_to_end() {
    let srv = start(None).await;
    let ep = format!("http://{}", srv.grpc);
    auth_refusals(srv.grpc).await;
    let (mut c, mut w) = clients(&srv).await;

    // A bad spec names its field.
    let mut bad = CampaignSpec::smoke().to_proto();
    bad.mdp.as_mut().unwrap().ori_bins = 18;
    let e = c
        .submit_campaign(v1::SubmitCampaignRequest { spec: Some(bad) })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("mdp.ori_bins"), "{}", e.message());
    let e = c
        .get_campaign(v1::GetCampaignRequest {
            campaign_id: "nope".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    // A worker that runs evaluate must name its policies.
    let e = w
        .register_worker(v1::RegisterWorkerRequest {
            name: "x".into(),
            kinds: vec![v1::JobKind::Evaluate as i32],
            eval_policies: vec![],
            spec_features: vec![],
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("eval_policies"), "{}", e.message());

    // Submit the smoke spec and watch it.
    let spec = CampaignSpec::smoke();
    let sub = c
        .submit_campaign(v1::SubmitCampaignRequest {
            spec: Some(spec.to_proto()),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(sub.jobs as usize, spec.job_count());
    let id = sub.campaign_id.clone();
    let mut stream = c
        .watch_campaign(v1::WatchCampaignRequest {
            campaign_id: id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    let watcher = tokio::spawn(async move {
        let mut events = Vec::new();
        while let Some(e) = stream.message().await.unwrap() {
            events.push(e.event.unwrap());
        }
        events
    });

    let reg = register(&mut w, "test-worker").await;
    assert_eq!(reg.lease_ttl_ms, 400);
    assert_eq!(reg.artifact_root, "file:///tmp/pushgen-artifacts");

    // Drive it in DAG order: lease one, check its dependencies are done, complete it.
    let jobs = c
        .list_jobs(v1::ListJobsRequest {
            campaign_id: id.clone(),
            state: 0,
        })
        .await
        .unwrap()
        .into_inner()
        .jobs;
    let deps: HashMap<u64, Vec<u64>> = jobs
        .iter()
        .map(|j| (j.job_id, j.depends_on.clone()))
        .collect();
    let mut done: HashSet<u64> = HashSet::new();
    let mut outputs: HashMap<u64, v1::ArtifactRef> = HashMap::new();
    while done.len() < jobs.len() {
        let j = lease_one(&mut w, &reg.worker_id, 2_000)
            .await
            .expect("a job is leasable while the campaign is unfinished");
        assert_eq!(j.campaign_id, id);
        assert_eq!(j.seed, pushgen_proto::derive_seed(spec.seed, &j.key));
        assert_eq!(j.key_prefix, format!("campaigns/{id}/"));
        assert_eq!(j.spec.as_ref().unwrap().name, "smoke");
        let p = pushgen_proto::JobParams::from_proto(j.params.as_ref().unwrap()).unwrap();
        assert_eq!(p.key_stem(), j.key);
        for d in &deps[&j.job_id] {
            assert!(
                done.contains(d),
                "job {} leased before its dependency {d}",
                j.key
            );
        }
        // Inputs: the outputs of its dependencies (report: every artifact).
        let mut want: Vec<String> = if j.kind == v1::JobKind::Report as i32 {
            outputs.values().map(|a| a.key.clone()).collect()
        } else {
            deps[&j.job_id]
                .iter()
                .map(|d| outputs[d].key.clone())
                .collect()
        };
        want.sort();
        let got: Vec<String> = j.inputs.iter().map(|a| a.key.clone()).collect();
        assert_eq!(got, want, "inputs of {}", j.key);
        // Every job's heartbeat carries training progress here: only a train job's is kept.
        let is_train = j.kind == v1::JobKind::Train as i32;
        w.heartbeat(v1::HeartbeatRequest {
            worker_id: reg.worker_id.clone(),
            leases: vec![v1::LeaseProgress {
                job_id: j.job_id,
                lease_token: j.lease_token.clone(),
                progress: 0.5,
                samples: 3,
                training: Some(TRAINING),
            }],
        })
        .await
        .unwrap();
        training_is_shown(&mut c, srv.metrics, &id, j.job_id, is_train).await;
        let summary = match v1::JobKind::try_from(j.kind).unwrap() {
            v1::JobKind::Report => {
                serde_json::json!({"markdown": "# Table I", "json": {"rows": 3}}).to_string()
            }
            v1::JobKind::Evaluate => serde_json::json!({"success_rate": 1.0}).to_string(),
            _ => String::new(),
        };
        let out = output_of(&j);
        w.complete_job(v1::CompleteJobRequest {
            job_id: j.job_id,
            lease_token: j.lease_token.clone(),
            outputs: vec![out.clone()],
            summary_json: summary,
            cpu_ms: 25,
        })
        .await
        .unwrap();
        // Completing twice is refused.
        let e = w
            .complete_job(v1::CompleteJobRequest {
                job_id: j.job_id,
                lease_token: j.lease_token.clone(),
                outputs: vec![],
                summary_json: String::new(),
                cpu_ms: 0,
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::FailedPrecondition);
        done.insert(j.job_id);
        outputs.insert(j.job_id, out);
    }
    let events = tokio::time::timeout(Duration::from_secs(20), watcher)
        .await
        .expect("the watch stream ends once the campaign is done")
        .unwrap();
    let states: Vec<i32> = events
        .iter()
        .filter_map(|e| match e {
            Event::State(s) => Some(s.state),
            _ => None,
        })
        .collect();
    assert_eq!(states.first(), Some(&(v1::CampaignState::Queued as i32)));
    assert_eq!(states.last(), Some(&(v1::CampaignState::Succeeded as i32)));
    let artifacts = events
        .iter()
        .filter(|e| matches!(e, Event::Artifact(_)))
        .count();
    assert_eq!(artifacts, jobs.len(), "one artifact event per output");
    let mut last_stage: HashMap<String, v1::StageStatus> = HashMap::new();
    for e in &events {
        if let Event::Stage(s) = e {
            last_stage.insert(s.stage.clone(), s.clone());
        }
    }
    assert_eq!(last_stage.len(), 8, "{:?}", last_stage.keys());
    for s in last_stage.values() {
        let n = s.counts.as_ref().unwrap();
        assert_eq!(n.succeeded, n.total, "stage {}", s.stage);
        assert_eq!(s.progress, 1.0);
    }
    assert_eq!(last_stage["rollouts"].samples, 80);
    // Each completion claimed 25 ms of CPU: a stage's status sums its jobs'.
    let rollouts = last_stage["rollouts"].counts.as_ref().unwrap().total as i64;
    assert_eq!(last_stage["rollouts"].cpu_ms, 25 * rollouts);

    let camp = c
        .get_campaign(v1::GetCampaignRequest {
            campaign_id: id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(camp.state, v1::CampaignState::Succeeded as i32);
    assert_eq!(camp.totals.unwrap().succeeded as usize, jobs.len());
    let report = c
        .get_report(v1::GetReportRequest {
            campaign_id: id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(report.markdown, "# Table I");
    assert_eq!(report.json, "{\"rows\":3}");
    assert_eq!(report.evaluations.len(), spec.evaluations().len());
    let arts = c
        .list_artifacts(v1::ListArtifactsRequest {
            campaign_id: id.clone(),
        })
        .await
        .unwrap()
        .into_inner()
        .artifacts;
    assert_eq!(arts.len(), jobs.len());
    assert!(arts.iter().all(|a| a.r#final));

    zombie(&mut c, &mut w, &ep).await;

    // Metrics.
    let text = http_get(srv.metrics, "/metrics").await;
    assert!(
        text.contains("pushgen_jobs{kind=\"rollouts\",stage=\"rollouts\",state=\"succeeded\"} 2"),
        "{text}"
    );
    assert!(text.contains("pushgen_leases_granted_total{kind=\"solve\",stage=\"solve\"}"));
    assert!(
        text.contains("pushgen_samples_written_total{kind=\"rollouts\",stage=\"rollouts\"} 80")
    );
    assert!(text.contains("pushgen_leases_expired_total"), "{text}");
    assert!(text.contains("pushgen_job_duration_seconds_bucket"));
    assert!(text.contains("pushgen_live_workers "), "{text}");
    // Every RPC's server-side latency, by method.
    for rpc in ["LeaseJobs", "Heartbeat", "CompleteJob", "SubmitCampaign"] {
        assert!(
            text.contains(&format!(
                "pushgen_rpc_duration_seconds_count{{rpc=\"{rpc}\"}}"
            )),
            "{rpc}: {text}"
        );
    }
    let status: serde_json::Value =
        serde_json::from_str(&http_get(srv.metrics, "/status").await).unwrap();
    assert_eq!(status["backend"], "sqlite");
    assert!(
        status["campaigns"]
            .as_array()
            .unwrap()
            .iter()
            .any(|c| c["id"] == id.as_str() && c["state"] == "succeeded")
    );

    srv.shutdown().await;
}

/// Worker A leases a job and goes silent; its lease expires and worker B gets the job;
/// A's CompleteJob is then refused and B's accepted.
/// The training progress every heartbeat of [`end_to_end`] sends.
const TRAINING: v1::TrainingProgress = v1::TrainingProgress {
    step: 300,
    total_steps: 1_000,
    images_per_s: 321.5,
    loss_step: 250,
    train_loss: 0.125,
    validation_loss: Some(0.25),
};

/// After a heartbeat of job `job_id` with [`TRAINING`]: a train job's progress is in its
/// `JobInfo`, in the train stage's status and on `/metrics` labelled with the campaign; any
/// other job's is nowhere.
async fn training_is_shown(
    c: &mut CampaignsClient<AuthChannel>,
    metrics: SocketAddr,
    id: &str,
    job_id: u64,
    is_train: bool,
) {
    let jobs = c
        .list_jobs(v1::ListJobsRequest {
            campaign_id: id.to_string(),
            state: 0,
        })
        .await
        .unwrap()
        .into_inner()
        .jobs;
    let job = jobs.iter().find(|j| j.job_id == job_id).unwrap();
    let campaign = c
        .get_campaign(v1::GetCampaignRequest {
            campaign_id: id.to_string(),
        })
        .await
        .unwrap()
        .into_inner();
    let stage = campaign.stages.iter().find(|s| s.stage == "train").unwrap();
    let text = http_get(metrics, "/metrics").await;
    let step = format!("pushgen_training_step{{campaign=\"{id}\"}} 300");
    if is_train {
        assert_eq!(job.training, Some(TRAINING));
        assert_eq!(stage.training, Some(TRAINING));
        for line in [
            step.as_str(),
            &format!("pushgen_training_total_steps{{campaign=\"{id}\"}} 1000"),
            &format!("pushgen_training_images_per_second{{campaign=\"{id}\"}} 321.5"),
            &format!("pushgen_training_loss{{campaign=\"{id}\"}} 0.125"),
            &format!("pushgen_training_validation_loss{{campaign=\"{id}\"}} 0.25"),
        ] {
            assert!(text.lines().any(|l| l == line), "no {line:?} in\n{text}");
        }
    } else {
        assert_eq!(job.training, None, "{job:?}");
        if stage.training.is_none() {
            assert!(!text.contains("pushgen_training_step{"), "{text}");
        }
    }
}

async fn zombie(c: &mut CampaignsClient<AuthChannel>, w: &mut Workers, ep: &str) {
    let spec = CampaignSpec::smoke().with_no_train();
    let id = c
        .submit_campaign(v1::SubmitCampaignRequest {
            spec: Some(spec.to_proto()),
        })
        .await
        .unwrap()
        .into_inner()
        .campaign_id;
    let a = register(w, "zombie").await.worker_id;
    let mut w2 = pushgen_proto::connect_workers(ep, TOKEN, None)
        .await
        .unwrap();
    let b = register(&mut w2, "healthy").await.worker_id;
    let ja = lease_one(w, &a, 0).await.unwrap();
    assert_eq!(ja.attempt, 1);
    // B waits for work: the other ready jobs first, then A's job once its lease expires.
    let jb = loop {
        let j = lease_one(&mut w2, &b, 5_000).await.expect("B gets work");
        if j.job_id == ja.job_id {
            break j;
        }
        w2.complete_job(v1::CompleteJobRequest {
            job_id: j.job_id,
            lease_token: j.lease_token.clone(),
            outputs: vec![output_of(&j)],
            summary_json: String::new(),
            cpu_ms: 0,
        })
        .await
        .unwrap();
    };
    assert_eq!(jb.attempt, 2);
    assert_ne!(jb.lease_token, ja.lease_token);
    let lost = w
        .heartbeat(v1::HeartbeatRequest {
            worker_id: a.clone(),
            leases: vec![v1::LeaseProgress {
                job_id: ja.job_id,
                lease_token: ja.lease_token.clone(),
                progress: 0.9,
                samples: 1,
                training: None,
            }],
        })
        .await
        .unwrap()
        .into_inner()
        .lost;
    assert_eq!(lost.len(), 1);
    assert_eq!(lost[0].reason, v1::LeaseLoss::Expired as i32);
    let e = w
        .complete_job(v1::CompleteJobRequest {
            job_id: ja.job_id,
            lease_token: ja.lease_token.clone(),
            outputs: vec![output_of(&ja)],
            summary_json: String::new(),
            cpu_ms: 0,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition);
    assert!(e.message().contains("stale lease token"), "{}", e.message());
    let e = w
        .publish_artifact(v1::PublishArtifactRequest {
            job_id: ja.job_id,
            lease_token: ja.lease_token.clone(),
            artifact: Some(output_of(&ja)),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition);
    w2.complete_job(v1::CompleteJobRequest {
        job_id: jb.job_id,
        lease_token: jb.lease_token.clone(),
        outputs: vec![output_of(&jb)],
        summary_json: String::new(),
        cpu_ms: 0,
    })
    .await
    .unwrap();
    let job = c
        .list_jobs(v1::ListJobsRequest {
            campaign_id: id.clone(),
            state: v1::JobState::Succeeded as i32,
        })
        .await
        .unwrap()
        .into_inner()
        .jobs
        .into_iter()
        .find(|j| j.job_id == ja.job_id)
        .expect("B's completion stands");
    assert_eq!(job.attempt, 2);
    // Bad outputs are refused with INVALID_ARGUMENT, naming the field.
    let j = lease_one(&mut w2, &b, 2_000).await.unwrap();
    let mut bad = output_of(&j);
    bad.sha256 = "xyz".into();
    let e = w2
        .complete_job(v1::CompleteJobRequest {
            job_id: j.job_id,
            lease_token: j.lease_token.clone(),
            outputs: vec![bad],
            summary_json: String::new(),
            cpu_ms: 0,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("outputs[0]"), "{}", e.message());
    // Cancel: B's lease is reported gone.
    let cc = c
        .cancel_campaign(v1::CancelCampaignRequest {
            campaign_id: id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(cc.state, v1::CampaignState::Cancelled as i32);
    let lost = w2
        .heartbeat(v1::HeartbeatRequest {
            worker_id: b.clone(),
            leases: vec![v1::LeaseProgress {
                job_id: j.job_id,
                lease_token: j.lease_token.clone(),
                progress: 0.1,
                samples: 0,
                training: None,
            }],
        })
        .await
        .unwrap()
        .into_inner()
        .lost;
    assert_eq!(lost[0].reason, v1::LeaseLoss::Cancelled as i32);
}

/// A worker too old to know a spec feature (it declares none) is given no job of a campaign
/// that uses one, and runs a later cuboid campaign's jobs meanwhile (the claim passes over
/// the jobs it cannot run rather than handing them out and taking them back); a worker that
/// declares the feature gets that campaign's jobs as first attempts.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_without_a_spec_feature_gets_no_job_of_a_campaign_that_uses_it() {
    tokio::time::timeout(Duration::from_secs(60), async {
        let srv = start(None).await;
        let (mut c, mut w) = clients(&srv).await;
        let submit = |spec: CampaignSpec| v1::SubmitCampaignRequest {
            spec: Some(spec.to_proto()),
        };
        let old = w
            .register_worker(v1::RegisterWorkerRequest {
                name: "old-worker".into(),
                kinds: all_kinds(),
                eval_policies: all_policies(),
                spec_features: vec![],
            })
            .await
            .unwrap()
            .into_inner();
        let mut shaped = CampaignSpec::smoke();
        shaped.shape = pushgen_proto::Shape::Ellipsoid;
        assert_eq!(shaped.features(), ["shape"]);
        let shaped_id = c
            .submit_campaign(submit(shaped))
            .await
            .unwrap()
            .into_inner()
            .campaign_id;
        let plain_id = c
            .submit_campaign(submit(CampaignSpec::smoke()))
            .await
            .unwrap()
            .into_inner()
            .campaign_id;
        // The ellipsoid campaign's ready jobs come first in every stage; the old worker,
        // asking for one job at a time, is handed the cuboid campaign's.
        for _ in 0..3 {
            let j = lease_one(&mut w, &old.worker_id, 2_000).await.unwrap();
            assert_eq!(
                j.campaign_id, plain_id,
                "the old worker runs the cuboid campaign"
            );
        }
        c.cancel_campaign(v1::CancelCampaignRequest {
            campaign_id: plain_id,
        })
        .await
        .unwrap();
        for _ in 0..2 {
            assert!(lease_one(&mut w, &old.worker_id, 200).await.is_none());
        }
        let new = register(&mut w, "new-worker").await;
        let j = lease_one(&mut w, &new.worker_id, 2_000).await.unwrap();
        assert_eq!(j.campaign_id, shaped_id);
        assert_eq!(j.spec.as_ref().unwrap().shape, "ellipsoid");
        assert_eq!(j.attempt, 1, "no lease of it was taken and given back");
    })
    .await
    .expect("the test took over 60 s");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_over_tls() {
    let cert = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let cert_pem = cert.cert.pem();
    let key_pem = cert.signing_key.serialize_pem();
    let srv = start(Some(TlsFiles {
        cert_pem: cert_pem.clone().into_bytes(),
        key_pem: key_pem.into_bytes(),
    }))
    .await;
    let ep = format!("https://{}", srv.grpc);
    let tls = ClientTls {
        ca_pem: Some(cert_pem.into_bytes()),
        domain: Some("localhost".into()),
    };
    let mut c = tokio::time::timeout(
        Duration::from_secs(20),
        pushgen_proto::connect_campaigns(&ep, TOKEN, Some(tls)),
    )
    .await
    .unwrap()
    .unwrap();
    let r = c
        .list_campaigns(v1::ListCampaignsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert!(r.campaigns.is_empty());
    // A plain-text client cannot talk to it.
    let plain = tokio::time::timeout(
        Duration::from_secs(20),
        pushgen_proto::connect_campaigns(&format!("http://{}", srv.grpc), TOKEN, None),
    )
    .await
    .unwrap();
    if let Ok(mut p) = plain {
        assert!(
            p.list_campaigns(v1::ListCampaignsRequest::default())
                .await
                .is_err()
        );
    }
    srv.shutdown().await;
}
