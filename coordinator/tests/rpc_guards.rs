//! What guards every RPC, checked on a real server on loopback for every RPC of every service
//! that `pushgen.proto` declares. The RPCs are read from the compiled descriptor
//! (`pushgen_proto::FILE_DESCRIPTOR_SET`), not from a list kept here, so a new RPC without a
//! bad-request case fails the suite. Requests go out as raw bytes through a generic codec, so
//! any body can be sent to any method.
//!
//! - Authentication: no token, a wrong token, a longer one, and the right length with one byte
//!   changed are each refused with `UNAUTHENTICATED` by every RPC.
//! - Bad requests: missing, out-of-range and oversized fields get `INVALID_ARGUMENT` naming
//!   the field (or the documented code: `NOT_FOUND` for an id the coordinator does not know);
//!   a body over the request limit gets `OUT_OF_RANGE` and one that is not a protobuf message
//!   `INTERNAL`, from every RPC. The server still answers a health check and a valid call
//!   afterwards.
//! - `/status` needs the token; `/metrics` does not, and shows no campaign or worker names.

use bytes::{Buf, BufMut};
use prost::Message;
use pushgen_coordinator::server::validation::{
    MAX_ARTIFACT_KEY_BYTES, MAX_CAPABILITIES, MAX_HEARTBEAT_LEASES, MAX_ID_BYTES, MAX_JOB_CPU_MS,
    MAX_LEASE_JOBS, MAX_LEASE_TOKEN_BYTES, MAX_LIST_CAMPAIGNS, MAX_OUTPUTS, MAX_REQUEST_BYTES,
    MAX_SPEC_FEATURE_CHARS, MAX_SPEC_FEATURES, MAX_SUMMARY_BYTES, MAX_WAIT_MS,
    MAX_WORKER_NAME_CHARS,
};
use pushgen_proto::{CampaignSpec, v1};
use std::collections::{BTreeMap, BTreeSet};
use std::str::FromStr;
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};
use tonic::codegen::http::uri::PathAndQuery;
use tonic::transport::Channel;
use tonic::{Code, Status};

const TOKEN: &str = "guard-token-0123456789";

mod support;
use support::{Running, http_get};

async fn start() -> Running {
    Running::start(TOKEN, "bench://none", |_| {}).await
}

async fn channel(server: &Running) -> Channel {
    Channel::from_shared(format!("http://{}", server.grpc))
        .unwrap()
        .connect()
        .await
        .unwrap()
}

/// One RPC as the descriptor declares it.
#[derive(Debug, Clone)]
struct Rpc {
    /// `/pushgen.v1.Service/Method`.
    path: String,
    server_streaming: bool,
}

/// Every RPC of every service in `pushgen.proto`, from the compiled descriptor.
fn rpcs() -> Vec<Rpc> {
    let fds = prost_types::FileDescriptorSet::decode(pushgen_proto::FILE_DESCRIPTOR_SET).unwrap();
    let mut out = Vec::new();
    for file in &fds.file {
        for service in &file.service {
            for method in &service.method {
                out.push(Rpc {
                    path: format!("/{}.{}/{}", file.package(), service.name(), method.name()),
                    server_streaming: method.server_streaming(),
                });
            }
        }
    }
    // Both services, every RPC: a descriptor that lost them would make the suite vacuous.
    assert!(out.len() >= 15, "{out:?}");
    out
}

/// Sends and receives message bodies as they are: any bytes to any method.
#[derive(Debug, Clone, Copy, Default)]
struct RawCodec;

impl Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawCodec;
    type Decoder = RawCodec;

    fn encoder(&mut self) -> Self::Encoder {
        RawCodec
    }

    fn decoder(&mut self) -> Self::Decoder {
        RawCodec
    }
}

impl Encoder for RawCodec {
    type Item = Vec<u8>;
    type Error = Status;

    fn encode(&mut self, item: Vec<u8>, dst: &mut EncodeBuf<'_>) -> Result<(), Status> {
        dst.put_slice(&item);
        Ok(())
    }
}

impl Decoder for RawCodec {
    type Item = Vec<u8>;
    type Error = Status;

    fn decode(&mut self, src: &mut DecodeBuf<'_>) -> Result<Option<Vec<u8>>, Status> {
        let n = src.remaining();
        Ok(Some(src.copy_to_bytes(n).to_vec()))
    }
}

/// Calls `rpc` with `body` and `authorization` (none if `None`); a streaming call counts as
/// answered once its first message (or its end) arrives.
async fn call(
    channel: &Channel,
    rpc: &Rpc,
    body: Vec<u8>,
    authorization: Option<&str>,
) -> Result<(), Status> {
    let mut grpc = tonic::client::Grpc::new(channel.clone());
    grpc.ready()
        .await
        .map_err(|e| Status::unavailable(e.to_string()))?;
    let mut request = tonic::Request::new(body);
    if let Some(value) = authorization {
        request
            .metadata_mut()
            .insert("authorization", value.parse().unwrap());
    }
    let path = PathAndQuery::from_str(&rpc.path).unwrap();
    if rpc.server_streaming {
        let mut stream = grpc
            .server_streaming(request, path, RawCodec)
            .await?
            .into_inner();
        stream.message().await?;
    } else {
        grpc.unary(request, path, RawCodec).await?;
    }
    Ok(())
}

fn bearer() -> String {
    format!("Bearer {TOKEN}")
}

/// A request that must be refused: what it is, its body, the code, and text the message holds
/// (the field it names).
struct Case {
    what: &'static str,
    body: Vec<u8>,
    code: Code,
    says: &'static str,
}

fn case(what: &'static str, m: impl Message, code: Code, says: &'static str) -> Case {
    Case {
        what,
        body: m.encode_to_vec(),
        code,
        says,
    }
}

fn invalid(what: &'static str, m: impl Message, field: &'static str) -> Case {
    case(what, m, Code::InvalidArgument, field)
}

/// A campaign id that is well formed but names no campaign.
const UNKNOWN_CAMPAIGN: &str = "0123456789abcdef0123456789abcdef";

/// The missing, oversized and unknown campaign ids that every RPC taking only an id refuses.
fn campaign_id_cases<M: Message>(make: impl Fn(String) -> M) -> Vec<Case> {
    vec![
        invalid("missing campaign_id", make(String::new()), "campaign_id"),
        invalid(
            "oversized campaign_id",
            make("c".repeat(MAX_ID_BYTES + 1)),
            "campaign_id",
        ),
        case(
            "unknown campaign",
            make(UNKNOWN_CAMPAIGN.into()),
            Code::NotFound,
            UNKNOWN_CAMPAIGN,
        ),
    ]
}

fn artifact() -> v1::ArtifactRef {
    v1::ArtifactRef {
        key: format!("campaigns/{UNKNOWN_CAMPAIGN}/x.bin"),
        kind: "shard".into(),
        size_bytes: 1,
        records: 1,
        sha256: "a".repeat(64),
    }
}

fn training_progress() -> v1::TrainingProgress {
    v1::TrainingProgress {
        step: 5,
        total_steps: 10,
        images_per_s: 300.0,
        loss_step: 5,
        train_loss: 0.5,
        validation_loss: Some(0.6),
    }
}

fn lease_progress() -> v1::LeaseProgress {
    v1::LeaseProgress {
        job_id: 1,
        lease_token: "t".into(),
        progress: 0.5,
        samples: 0,
        training: None,
    }
}

fn beat(leases: Vec<v1::LeaseProgress>) -> v1::HeartbeatRequest {
    v1::HeartbeatRequest {
        worker_id: "w1".into(),
        leases,
    }
}

fn completion() -> v1::CompleteJobRequest {
    v1::CompleteJobRequest {
        job_id: 1,
        lease_token: "t".into(),
        outputs: vec![artifact()],
        summary_json: String::new(),
        cpu_ms: 0,
    }
}

fn lease_request() -> v1::LeaseJobsRequest {
    v1::LeaseJobsRequest {
        worker_id: "w1".into(),
        kinds: vec![],
        eval_policies: vec![],
        max_jobs: 1,
        wait_ms: 0,
    }
}

fn registration() -> v1::RegisterWorkerRequest {
    v1::RegisterWorkerRequest {
        name: "guard".into(),
        kinds: vec![v1::JobKind::Noop as i32],
        eval_policies: vec![],
        spec_features: vec![],
    }
}

/// The bad requests of each RPC, by path.
fn bad_requests() -> BTreeMap<&'static str, Vec<Case>> {
    let spec = || CampaignSpec::smoke().to_proto();
    let mut m: BTreeMap<&'static str, Vec<Case>> = BTreeMap::new();
    m.insert(
        "/pushgen.v1.Campaigns/SubmitCampaign",
        vec![
            invalid(
                "missing spec",
                v1::SubmitCampaignRequest { spec: None },
                "spec",
            ),
            invalid(
                "out-of-range ori_bins",
                v1::SubmitCampaignRequest {
                    spec: Some(v1::CampaignSpec {
                        mdp: Some(v1::MdpSettings {
                            ori_bins: 18,
                            ..spec().mdp.unwrap()
                        }),
                        ..spec()
                    }),
                },
                "mdp.ori_bins",
            ),
            invalid(
                "oversized name",
                v1::SubmitCampaignRequest {
                    spec: Some(v1::CampaignSpec {
                        name: "n".repeat(100_000),
                        ..spec()
                    }),
                },
                "name",
            ),
            invalid(
                "too many training sizes",
                v1::SubmitCampaignRequest {
                    spec: Some(v1::CampaignSpec {
                        training_sizes: spec()
                            .training_sizes
                            .into_iter()
                            .cycle()
                            .take(10_000)
                            .collect(),
                        ..spec()
                    }),
                },
                "training_sizes",
            ),
            invalid(
                "a campaign of 360 million jobs",
                v1::SubmitCampaignRequest {
                    spec: Some(v1::CampaignSpec {
                        mdp: Some(v1::MdpSettings {
                            resolution_m: 0.002,
                            bound_m: 1.0,
                            ori_bins: 360,
                            states_per_job: 1,
                            ..spec().mdp.unwrap()
                        }),
                        ..spec()
                    }),
                },
                "jobs",
            ),
        ],
    );
    m.insert(
        "/pushgen.v1.Campaigns/GetCampaign",
        campaign_id_cases(|campaign_id| v1::GetCampaignRequest { campaign_id }),
    );
    m.insert(
        "/pushgen.v1.Campaigns/ListCampaigns",
        vec![invalid(
            "limit above the most",
            v1::ListCampaignsRequest {
                limit: MAX_LIST_CAMPAIGNS + 1,
            },
            "limit",
        )],
    );
    m.insert(
        "/pushgen.v1.Campaigns/WatchCampaign",
        campaign_id_cases(|campaign_id| v1::WatchCampaignRequest { campaign_id }),
    );
    m.insert(
        "/pushgen.v1.Campaigns/CancelCampaign",
        campaign_id_cases(|campaign_id| v1::CancelCampaignRequest { campaign_id }),
    );
    let mut list_jobs = campaign_id_cases(|campaign_id| v1::ListJobsRequest {
        campaign_id,
        state: 0,
    });
    list_jobs.push(invalid(
        "state that is no job state",
        v1::ListJobsRequest {
            campaign_id: UNKNOWN_CAMPAIGN.into(),
            state: 99,
        },
        "state",
    ));
    m.insert("/pushgen.v1.Campaigns/ListJobs", list_jobs);
    m.insert(
        "/pushgen.v1.Campaigns/ListArtifacts",
        campaign_id_cases(|campaign_id| v1::ListArtifactsRequest { campaign_id }),
    );
    m.insert(
        "/pushgen.v1.Campaigns/GetReport",
        campaign_id_cases(|campaign_id| v1::GetReportRequest { campaign_id }),
    );
    m.insert(
        "/pushgen.v1.Workers/RegisterWorker",
        vec![
            invalid(
                "missing name",
                v1::RegisterWorkerRequest {
                    name: String::new(),
                    ..registration()
                },
                "name",
            ),
            invalid(
                "oversized name",
                v1::RegisterWorkerRequest {
                    name: "n".repeat(MAX_WORKER_NAME_CHARS + 1),
                    ..registration()
                },
                "name",
            ),
            invalid(
                "missing kinds",
                v1::RegisterWorkerRequest {
                    kinds: vec![],
                    ..registration()
                },
                "kinds",
            ),
            invalid(
                "a kind that is none",
                v1::RegisterWorkerRequest {
                    kinds: vec![99],
                    ..registration()
                },
                "kinds",
            ),
            invalid(
                "too many kinds",
                v1::RegisterWorkerRequest {
                    kinds: vec![v1::JobKind::Noop as i32; MAX_CAPABILITIES + 1],
                    ..registration()
                },
                "kinds",
            ),
            invalid(
                "evaluate without policies",
                v1::RegisterWorkerRequest {
                    kinds: vec![v1::JobKind::Evaluate as i32],
                    ..registration()
                },
                "eval_policies",
            ),
            invalid(
                "too many policies",
                v1::RegisterWorkerRequest {
                    eval_policies: vec![1; MAX_CAPABILITIES + 1],
                    ..registration()
                },
                "eval_policies",
            ),
            invalid(
                "too many spec features",
                v1::RegisterWorkerRequest {
                    spec_features: vec!["shape".into(); MAX_SPEC_FEATURES + 1],
                    ..registration()
                },
                "spec_features",
            ),
            invalid(
                "an empty spec feature",
                v1::RegisterWorkerRequest {
                    spec_features: vec![String::new()],
                    ..registration()
                },
                "spec_features",
            ),
            invalid(
                "an oversized spec feature",
                v1::RegisterWorkerRequest {
                    spec_features: vec!["f".repeat(MAX_SPEC_FEATURE_CHARS + 1)],
                    ..registration()
                },
                "spec_features",
            ),
        ],
    );
    m.insert(
        "/pushgen.v1.Workers/LeaseJobs",
        vec![
            invalid(
                "missing worker_id",
                v1::LeaseJobsRequest {
                    worker_id: String::new(),
                    ..lease_request()
                },
                "worker_id",
            ),
            invalid(
                "oversized worker_id",
                v1::LeaseJobsRequest {
                    worker_id: "w".repeat(MAX_ID_BYTES + 1),
                    ..lease_request()
                },
                "worker_id",
            ),
            invalid(
                "max_jobs above the most",
                v1::LeaseJobsRequest {
                    max_jobs: MAX_LEASE_JOBS + 1,
                    ..lease_request()
                },
                "max_jobs",
            ),
            invalid(
                "wait_ms above the most",
                v1::LeaseJobsRequest {
                    wait_ms: MAX_WAIT_MS + 1,
                    ..lease_request()
                },
                "wait_ms",
            ),
            invalid(
                "a kind that is none (checked before the worker id is looked up)",
                v1::LeaseJobsRequest {
                    kinds: vec![99],
                    ..lease_request()
                },
                "kinds",
            ),
            invalid(
                "too many policies",
                v1::LeaseJobsRequest {
                    eval_policies: vec![1; MAX_CAPABILITIES + 1],
                    ..lease_request()
                },
                "eval_policies",
            ),
            case(
                "unknown worker",
                lease_request(),
                Code::NotFound,
                "RegisterWorker",
            ),
        ],
    );
    m.insert(
        "/pushgen.v1.Workers/Heartbeat",
        vec![
            invalid(
                "missing worker_id",
                v1::HeartbeatRequest {
                    worker_id: String::new(),
                    leases: vec![],
                },
                "worker_id",
            ),
            invalid(
                "too many leases",
                beat(vec![lease_progress(); MAX_HEARTBEAT_LEASES + 1]),
                "leases",
            ),
            invalid(
                "missing job_id",
                beat(vec![v1::LeaseProgress {
                    job_id: 0,
                    ..lease_progress()
                }]),
                "leases[0].job_id",
            ),
            invalid(
                "job_id past the store's ids",
                beat(vec![v1::LeaseProgress {
                    job_id: u64::MAX,
                    ..lease_progress()
                }]),
                "leases[0].job_id",
            ),
            invalid(
                "missing lease_token",
                beat(vec![v1::LeaseProgress {
                    lease_token: String::new(),
                    ..lease_progress()
                }]),
                "leases[0].lease_token",
            ),
            invalid(
                "oversized lease_token",
                beat(vec![v1::LeaseProgress {
                    lease_token: "t".repeat(MAX_LEASE_TOKEN_BYTES + 1),
                    ..lease_progress()
                }]),
                "leases[0].lease_token",
            ),
            invalid(
                "progress that is not a number",
                beat(vec![v1::LeaseProgress {
                    progress: f64::NAN,
                    ..lease_progress()
                }]),
                "leases[0].progress",
            ),
            invalid(
                "progress above 1",
                beat(vec![v1::LeaseProgress {
                    progress: 2.0,
                    ..lease_progress()
                }]),
                "leases[0].progress",
            ),
            invalid(
                "samples past what the store keeps",
                beat(vec![v1::LeaseProgress {
                    samples: u64::MAX,
                    ..lease_progress()
                }]),
                "leases[0].samples",
            ),
            invalid(
                "training step past its total",
                beat(vec![v1::LeaseProgress {
                    training: Some(v1::TrainingProgress {
                        step: 11,
                        total_steps: 10,
                        ..training_progress()
                    }),
                    ..lease_progress()
                }]),
                "leases[0].training.step",
            ),
            invalid(
                "training steps past the spec's limit",
                beat(vec![v1::LeaseProgress {
                    training: Some(v1::TrainingProgress {
                        total_steps: u64::MAX,
                        ..training_progress()
                    }),
                    ..lease_progress()
                }]),
                "leases[0].training.total_steps",
            ),
            invalid(
                "a training loss that is not a number",
                beat(vec![v1::LeaseProgress {
                    training: Some(v1::TrainingProgress {
                        train_loss: f64::NAN,
                        ..training_progress()
                    }),
                    ..lease_progress()
                }]),
                "leases[0].training.train_loss",
            ),
            invalid(
                "a negative validation loss",
                beat(vec![v1::LeaseProgress {
                    training: Some(v1::TrainingProgress {
                        validation_loss: Some(-1.0),
                        ..training_progress()
                    }),
                    ..lease_progress()
                }]),
                "leases[0].training.validation_loss",
            ),
            invalid(
                "infinite images per second",
                beat(vec![v1::LeaseProgress {
                    training: Some(v1::TrainingProgress {
                        images_per_s: f64::INFINITY,
                        ..training_progress()
                    }),
                    ..lease_progress()
                }]),
                "leases[0].training.images_per_s",
            ),
            invalid(
                "a loss point after the current step",
                beat(vec![v1::LeaseProgress {
                    training: Some(v1::TrainingProgress {
                        loss_step: 6,
                        ..training_progress()
                    }),
                    ..lease_progress()
                }]),
                "leases[0].training.loss_step",
            ),
            case(
                "unknown worker",
                beat(vec![]),
                Code::NotFound,
                "RegisterWorker",
            ),
        ],
    );
    m.insert(
        "/pushgen.v1.Workers/CompleteJob",
        vec![
            invalid(
                "missing job_id",
                v1::CompleteJobRequest {
                    job_id: 0,
                    ..completion()
                },
                "job_id",
            ),
            invalid(
                "missing lease_token",
                v1::CompleteJobRequest {
                    lease_token: String::new(),
                    ..completion()
                },
                "lease_token",
            ),
            invalid(
                "an impossible CPU time",
                v1::CompleteJobRequest {
                    cpu_ms: MAX_JOB_CPU_MS + 1,
                    ..completion()
                },
                "cpu_ms",
            ),
            invalid(
                "too many outputs",
                v1::CompleteJobRequest {
                    outputs: vec![artifact(); MAX_OUTPUTS + 1],
                    ..completion()
                },
                "outputs",
            ),
            invalid(
                "oversized output key",
                v1::CompleteJobRequest {
                    outputs: vec![v1::ArtifactRef {
                        key: "k".repeat(MAX_ARTIFACT_KEY_BYTES + 1),
                        ..artifact()
                    }],
                    ..completion()
                },
                "outputs[0]",
            ),
            invalid(
                "output sha256 that is not one",
                v1::CompleteJobRequest {
                    outputs: vec![v1::ArtifactRef {
                        sha256: "x".repeat(100_000),
                        ..artifact()
                    }],
                    ..completion()
                },
                "outputs[0]",
            ),
            invalid(
                "output size past what the store keeps",
                v1::CompleteJobRequest {
                    outputs: vec![v1::ArtifactRef {
                        size_bytes: u64::MAX,
                        ..artifact()
                    }],
                    ..completion()
                },
                "outputs[0].size_bytes",
            ),
            invalid(
                "oversized summary_json",
                v1::CompleteJobRequest {
                    summary_json: format!("\"{}\"", "s".repeat(MAX_SUMMARY_BYTES)),
                    ..completion()
                },
                "summary_json",
            ),
            invalid(
                "summary_json that is not JSON",
                v1::CompleteJobRequest {
                    summary_json: "{".into(),
                    ..completion()
                },
                "summary_json",
            ),
        ],
    );
    let failure = || v1::FailJobRequest {
        job_id: 1,
        lease_token: "t".into(),
        error: "boom".into(),
        retryable: true,
    };
    m.insert(
        "/pushgen.v1.Workers/FailJob",
        vec![
            invalid(
                "missing job_id",
                v1::FailJobRequest {
                    job_id: 0,
                    ..failure()
                },
                "job_id",
            ),
            invalid(
                "missing lease_token",
                v1::FailJobRequest {
                    lease_token: String::new(),
                    ..failure()
                },
                "lease_token",
            ),
            invalid(
                "oversized lease_token",
                v1::FailJobRequest {
                    lease_token: "t".repeat(MAX_LEASE_TOKEN_BYTES + 1),
                    ..failure()
                },
                "lease_token",
            ),
        ],
    );
    m.insert(
        "/pushgen.v1.Workers/ReleaseJob",
        vec![
            invalid(
                "missing job_id",
                v1::ReleaseJobRequest {
                    job_id: 0,
                    lease_token: "t".into(),
                },
                "job_id",
            ),
            invalid(
                "missing lease_token",
                v1::ReleaseJobRequest {
                    job_id: 1,
                    lease_token: String::new(),
                },
                "lease_token",
            ),
        ],
    );
    let publish = || v1::PublishArtifactRequest {
        job_id: 1,
        lease_token: "t".into(),
        artifact: Some(artifact()),
    };
    m.insert(
        "/pushgen.v1.Workers/PublishArtifact",
        vec![
            invalid(
                "missing artifact",
                v1::PublishArtifactRequest {
                    artifact: None,
                    ..publish()
                },
                "artifact",
            ),
            invalid(
                "missing job_id",
                v1::PublishArtifactRequest {
                    job_id: 0,
                    ..publish()
                },
                "job_id",
            ),
            invalid(
                "artifact without a kind",
                v1::PublishArtifactRequest {
                    artifact: Some(v1::ArtifactRef {
                        kind: String::new(),
                        ..artifact()
                    }),
                    ..publish()
                },
                "artifact",
            ),
        ],
    );
    m
}

/// The bodies every RPC refuses whatever its message: one over the request limit, refused by
/// the transport before it is decoded, and one that is no protobuf message.
fn refused_by_every_rpc() -> Vec<Case> {
    vec![
        Case {
            what: "a body over the request limit",
            body: vec![0; MAX_REQUEST_BYTES + 1],
            code: Code::OutOfRange,
            says: "too large",
        },
        Case {
            // A field key whose varint never ends.
            what: "a body that is no protobuf message",
            body: vec![0xff; 11],
            code: Code::Internal,
            says: "",
        },
    ]
}

/// The server still serves: the health service says so and a valid call succeeds.
async fn still_serving(server: &Running) {
    let channel = channel(server).await;
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let h = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        h.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    let mut c = pushgen_proto::campaigns_client(channel, TOKEN).unwrap();
    c.list_campaigns(v1::ListCampaignsRequest { limit: 0 })
        .await
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_rpc_refuses_bad_requests_and_the_server_stays_up() {
    let server = start().await;
    let channel = channel(&server).await;
    let rpcs = rpcs();
    let mut cases = bad_requests();
    let declared: BTreeSet<&str> = rpcs.iter().map(|r| r.path.as_str()).collect();
    let covered: BTreeSet<&str> = cases.keys().copied().collect();
    let missing: Vec<_> = declared.difference(&covered).collect();
    assert!(
        missing.is_empty(),
        "RPCs without a bad-request case (add them to bad_requests()): {missing:?}"
    );
    let stale: Vec<_> = covered.difference(&declared).collect();
    assert!(
        stale.is_empty(),
        "cases for RPCs the proto does not declare: {stale:?}"
    );
    let mut checked = 0;
    for rpc in &rpcs {
        let mut all = cases.remove(rpc.path.as_str()).unwrap();
        all.extend(refused_by_every_rpc());
        for c in all {
            let e = call(&channel, rpc, c.body, Some(&bearer()))
                .await
                .expect_err(&format!("{} with {}: accepted", rpc.path, c.what));
            assert_eq!(
                e.code(),
                c.code,
                "{} with {}: {}",
                rpc.path,
                c.what,
                e.message()
            );
            assert!(
                e.message().contains(c.says),
                "{} with {}: the message does not say {:?}: {}",
                rpc.path,
                c.what,
                c.says,
                e.message()
            );
            checked += 1;
        }
    }
    assert!(checked > 2 * rpcs.len(), "{checked}");
    still_serving(&server).await;
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_rpc_refuses_a_missing_or_wrong_token() {
    let server = start().await;
    let channel = channel(&server).await;
    let mut one_byte_changed = TOKEN.as_bytes().to_vec();
    let last = one_byte_changed.len() - 1;
    one_byte_changed[last] ^= 1;
    let one_byte_changed = String::from_utf8(one_byte_changed).unwrap();
    assert_eq!(one_byte_changed.len(), TOKEN.len());
    let wrong: Vec<(&str, Option<String>)> = vec![
        ("no token", None),
        ("a wrong token", Some("Bearer nope".into())),
        ("the token with a byte more", Some(format!("{}x", bearer()))),
        (
            "the token with one byte changed",
            Some(format!("Bearer {one_byte_changed}")),
        ),
        ("the token without the scheme", Some(TOKEN.into())),
    ];
    for rpc in &rpcs() {
        for (what, authorization) in &wrong {
            // An empty body is a valid (default) message of every request type.
            let e = call(&channel, rpc, Vec::new(), authorization.as_deref())
                .await
                .expect_err(&format!("{} with {what}: accepted", rpc.path));
            assert_eq!(
                e.code(),
                Code::Unauthenticated,
                "{} with {what}: {}",
                rpc.path,
                e.message()
            );
        }
        // The control: with the token the same call gets past authentication.
        if let Err(e) = call(&channel, rpc, Vec::new(), Some(&bearer())).await {
            assert_ne!(
                e.code(),
                Code::Unauthenticated,
                "{} with the token: {}",
                rpc.path,
                e.message()
            );
        }
    }
    still_serving(&server).await;
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn status_needs_the_token_and_metrics_shows_no_names() {
    let server = start().await;
    let channel = channel(&server).await;
    let mut w = pushgen_proto::workers_client(channel.clone(), TOKEN).unwrap();
    w.register_worker(v1::RegisterWorkerRequest {
        name: "secret-worker-name".into(),
        ..registration()
    })
    .await
    .unwrap();
    let mut c = pushgen_proto::campaigns_client(channel, TOKEN).unwrap();
    let mut spec = CampaignSpec::smoke().with_no_train();
    spec.name = "secret-campaign-name".into();
    let id = c
        .submit_campaign(v1::SubmitCampaignRequest {
            spec: Some(spec.to_proto()),
        })
        .await
        .unwrap()
        .into_inner()
        .campaign_id;
    let mut one_byte_changed = bearer().into_bytes();
    one_byte_changed[7] ^= 1;
    let one_byte_changed = String::from_utf8(one_byte_changed).unwrap();
    for authorization in [None, Some("Bearer nope"), Some(one_byte_changed.as_str())] {
        let (code, body) = http_get(server.metrics, "/status", authorization).await;
        assert_eq!(code, 401, "{authorization:?}: {body}");
        for secret in ["secret-worker-name", "secret-campaign-name", id.as_str()] {
            assert!(!body.contains(secret), "{authorization:?}: {body}");
        }
    }
    let (code, body) = http_get(server.metrics, "/status", Some(&bearer())).await;
    assert_eq!(code, 200, "{body}");
    let status: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(status["workers"][0]["name"], "secret-worker-name");
    assert_eq!(status["campaigns"][0]["id"], id.as_str());
    assert_eq!(status["campaigns"][0]["name"], "secret-campaign-name");
    let (code, metrics) = http_get(server.metrics, "/metrics", None).await;
    assert_eq!(code, 200, "{metrics}");
    assert!(metrics.contains("pushgen_jobs{"), "{metrics}");
    for secret in ["secret-worker-name", "secret-campaign-name", id.as_str()] {
        assert!(
            !metrics.contains(secret),
            "/metrics shows {secret}:\n{metrics}"
        );
    }
    server.shutdown().await;
}
