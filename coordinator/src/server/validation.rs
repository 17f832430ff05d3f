//! The limits of every RPC request, in one place, and the checks that enforce them before a
//! call does any work: each refusal is an `INVALID_ARGUMENT` that names the field and says
//! what is allowed. `docs/SERVICE-CONTRACT.md` ("Request limits") lists the same limits.
//!
//! Every request message of both services implements [`Validate`]; each handler calls it
//! first, so a malformed request costs a parse and nothing else (no store read, no registry
//! lookup). What a check needs the store for (a campaign that exists, a current lease token,
//! an artifact key under its job's campaign) is the store's answer, after these checks.

use pushgen_proto::spec::MAX_TRAIN_STEPS;
use pushgen_proto::v1;
use tonic::Status;

/// Largest encoded request the server decodes; a larger one is refused by the transport with
/// `OUT_OF_RANGE` before it is decoded. The largest valid request (a `CompleteJob` with
/// [`MAX_OUTPUTS`] outputs at their longest and a summary of [`MAX_SUMMARY_BYTES`]) is well
/// under it (a unit test checks).
pub const MAX_REQUEST_BYTES: usize = 4 * 1024 * 1024;
/// Longest campaign or worker id, in bytes (the coordinator makes 32- and 33-byte ids).
pub const MAX_ID_BYTES: usize = 64;
/// Longest lease token, in bytes (the store makes 32-byte tokens).
pub const MAX_LEASE_TOKEN_BYTES: usize = 64;
/// Longest worker name, in characters (no control characters).
pub const MAX_WORKER_NAME_CHARS: usize = 128;
/// Most entries of a `kinds` or `eval_policies` list (there are 7 kinds and 3 policies).
pub const MAX_CAPABILITIES: usize = 16;
/// Most entries of a `spec_features` list (this version knows `pushgen_proto::SPEC_FEATURES`).
pub const MAX_SPEC_FEATURES: usize = 32;
/// The longest name in a `spec_features` list.
pub const MAX_SPEC_FEATURE_CHARS: usize = 64;
/// Most jobs one `LeaseJobs` call asks for (`max_jobs`; 0 means 1).
pub const MAX_LEASE_JOBS: u32 = 256;
/// Longest `wait_ms` of a `LeaseJobs` call.
pub const MAX_WAIT_MS: u32 = 60_000;
/// Most leases one `Heartbeat` reports.
pub const MAX_HEARTBEAT_LEASES: usize = 1_024;
/// Most campaigns one `ListCampaigns` call asks for (`limit`; 0 means
/// [`DEFAULT_LIST_CAMPAIGNS`]).
pub const MAX_LIST_CAMPAIGNS: u32 = 1_000;
/// Campaigns `ListCampaigns` answers with when `limit` is 0.
pub const DEFAULT_LIST_CAMPAIGNS: u32 = 100;
/// Most outputs of one `CompleteJob` (a job writes at most a handful).
pub const MAX_OUTPUTS: usize = 256;
/// Longest artifact key, in bytes (S3's limit).
pub const MAX_ARTIFACT_KEY_BYTES: usize = 1_024;
/// Longest artifact kind, in bytes.
pub const MAX_ARTIFACT_KIND_BYTES: usize = 64;
/// Largest `summary_json` of a `CompleteJob`, in bytes.
pub const MAX_SUMMARY_BYTES: usize = 256 * 1024;
/// The most CPU time a completion may claim, ms: 1,000 cores busy for 11 days. Bounded so
/// that a stage's sum cannot overflow.
pub const MAX_JOB_CPU_MS: u64 = 1_000_000_000_000;
/// Longest `FailJob.error` kept, in characters. A longer error is cut to this length, not
/// refused: a failure report must get through whatever the failure said.
pub const MAX_ERROR_CHARS: usize = 16 * 1024;

/// Longest refusal message sent, in characters. A status message travels in an HTTP/2
/// header, and one over the client's header limit (16 KiB by default) turns the refusal into
/// a protocol error; a message that quotes the field it refuses could be that long.
pub const MAX_STATUS_MESSAGE_CHARS: usize = 2_048;

/// `INVALID_ARGUMENT` with `message` cut to [`MAX_STATUS_MESSAGE_CHARS`].
pub(crate) fn invalid_argument(message: &str) -> Status {
    if message.chars().count() <= MAX_STATUS_MESSAGE_CHARS {
        return Status::invalid_argument(message);
    }
    let cut: String = message.chars().take(MAX_STATUS_MESSAGE_CHARS).collect();
    Status::invalid_argument(format!("{cut}... (cut)"))
}

/// A request message's own checks, run before any work.
pub(crate) trait Validate {
    /// `INVALID_ARGUMENT` naming the first field that is missing, out of range or too long.
    fn validate(&self) -> Result<(), Status>;
}

fn invalid(field: &str, why: impl std::fmt::Display) -> Status {
    invalid_argument(&format!("{field}: {why}"))
}

/// A campaign or worker id: present and at most [`MAX_ID_BYTES`].
fn check_id(field: &str, id: &str, what_to_do: &str) -> Result<(), Status> {
    if id.is_empty() {
        return Err(invalid(field, format!("missing: {what_to_do}")));
    }
    if id.len() > MAX_ID_BYTES {
        return Err(invalid(
            field,
            format!("{} bytes, at most {MAX_ID_BYTES}", id.len()),
        ));
    }
    Ok(())
}

fn check_campaign_id(id: &str) -> Result<(), Status> {
    check_id(
        "campaign_id",
        id,
        "name a campaign (ListCampaigns lists them)",
    )
}

fn check_worker_id(id: &str) -> Result<(), Status> {
    check_id("worker_id", id, "send the id RegisterWorker returned")
}

/// A job id: 1 to `i64::MAX` (the store's ids are positive 64-bit integers).
fn check_job_id(field: &str, id: u64) -> Result<(), Status> {
    if id == 0 {
        return Err(invalid(field, "missing (0): send the leased job's id"));
    }
    check_stored_int(field, id)
}

/// A count the store keeps as a signed 64-bit integer.
fn check_stored_int(field: &str, n: u64) -> Result<(), Status> {
    if n > i64::MAX as u64 {
        return Err(invalid(field, format!("{n} is above {}", i64::MAX)));
    }
    Ok(())
}

/// A number that must be finite and at least 0.
fn check_non_negative(field: &str, x: f64) -> Result<(), Status> {
    if !(x.is_finite() && x >= 0.0) {
        return Err(invalid(field, format!("{x}, a finite number >= 0 allowed")));
    }
    Ok(())
}

/// A train job's progress: steps within the spec's limit and in order, finite losses.
fn check_training(field: &str, t: &v1::TrainingProgress) -> Result<(), Status> {
    if t.total_steps > MAX_TRAIN_STEPS {
        return Err(invalid(
            &format!("{field}.total_steps"),
            format!("{} is above {MAX_TRAIN_STEPS}", t.total_steps),
        ));
    }
    if t.step > t.total_steps {
        return Err(invalid(
            &format!("{field}.step"),
            format!("{} is above total_steps {}", t.step, t.total_steps),
        ));
    }
    if t.loss_step > t.step {
        return Err(invalid(
            &format!("{field}.loss_step"),
            format!("{} is above step {}", t.loss_step, t.step),
        ));
    }
    check_non_negative(&format!("{field}.images_per_s"), t.images_per_s)?;
    check_non_negative(&format!("{field}.train_loss"), t.train_loss)?;
    if let Some(v) = t.validation_loss {
        check_non_negative(&format!("{field}.validation_loss"), v)?;
    }
    Ok(())
}

/// A lease token: present and at most [`MAX_LEASE_TOKEN_BYTES`].
fn check_lease_token(field: &str, token: &str) -> Result<(), Status> {
    if token.is_empty() {
        return Err(invalid(
            field,
            "missing: send the token the lease came with",
        ));
    }
    if token.len() > MAX_LEASE_TOKEN_BYTES {
        return Err(invalid(
            field,
            format!("{} bytes, at most {MAX_LEASE_TOKEN_BYTES}", token.len()),
        ));
    }
    Ok(())
}

fn check_list_len(field: &str, len: usize, max: usize) -> Result<(), Status> {
    if len > max {
        return Err(invalid(field, format!("{len} entries, at most {max}")));
    }
    Ok(())
}

/// `kinds` and `eval_policies`: at most [`MAX_CAPABILITIES`] entries each.
fn check_capability_lists(kinds: &[i32], policies: &[i32]) -> Result<(), Status> {
    check_list_len("kinds", kinds.len(), MAX_CAPABILITIES)?;
    check_list_len("eval_policies", policies.len(), MAX_CAPABILITIES)
}

impl Validate for v1::SubmitCampaignRequest {
    fn validate(&self) -> Result<(), Status> {
        // The spec's own fields (name, sizes, the campaign's cost) are checked by
        // `CampaignSpec::from_proto` before anything is allocated for its jobs.
        if self.spec.is_none() {
            return Err(invalid("spec", "missing: send the campaign spec to submit"));
        }
        Ok(())
    }
}

impl Validate for v1::GetCampaignRequest {
    fn validate(&self) -> Result<(), Status> {
        check_campaign_id(&self.campaign_id)
    }
}

impl Validate for v1::ListCampaignsRequest {
    fn validate(&self) -> Result<(), Status> {
        if self.limit > MAX_LIST_CAMPAIGNS {
            return Err(invalid(
                "limit",
                format!(
                    "{}, at most {MAX_LIST_CAMPAIGNS} (0 = {DEFAULT_LIST_CAMPAIGNS})",
                    self.limit
                ),
            ));
        }
        Ok(())
    }
}

impl Validate for v1::WatchCampaignRequest {
    fn validate(&self) -> Result<(), Status> {
        check_campaign_id(&self.campaign_id)
    }
}

impl Validate for v1::CancelCampaignRequest {
    fn validate(&self) -> Result<(), Status> {
        check_campaign_id(&self.campaign_id)
    }
}

impl Validate for v1::ListJobsRequest {
    fn validate(&self) -> Result<(), Status> {
        check_campaign_id(&self.campaign_id)?;
        if v1::JobState::try_from(self.state).is_err() {
            return Err(invalid(
                "state",
                format!(
                    "{} is not a job state (unspecified = all, blocked, ready, leased, \
                     succeeded, failed, cancelled)",
                    self.state
                ),
            ));
        }
        Ok(())
    }
}

impl Validate for v1::ListArtifactsRequest {
    fn validate(&self) -> Result<(), Status> {
        check_campaign_id(&self.campaign_id)
    }
}

impl Validate for v1::GetReportRequest {
    fn validate(&self) -> Result<(), Status> {
        check_campaign_id(&self.campaign_id)
    }
}

impl Validate for v1::RegisterWorkerRequest {
    fn validate(&self) -> Result<(), Status> {
        let n = self.name.chars().count();
        if n == 0 || n > MAX_WORKER_NAME_CHARS || self.name.chars().any(char::is_control) {
            return Err(invalid(
                "name",
                format!(
                    "{n} characters; 1 to {MAX_WORKER_NAME_CHARS} without control characters \
                     allowed (a name for logs, e.g. host and pid)"
                ),
            ));
        }
        check_capability_lists(&self.kinds, &self.eval_policies)?;
        check_list_len("spec_features", self.spec_features.len(), MAX_SPEC_FEATURES)?;
        // Names this coordinator does not know are kept: a newer worker knows more features.
        if let Some(f) = self.spec_features.iter().find(|f| {
            f.is_empty()
                || f.len() > MAX_SPEC_FEATURE_CHARS
                || !f.bytes().all(|b| b.is_ascii_graphic())
        }) {
            return Err(invalid(
                "spec_features",
                format!(
                    "{f:?}: a feature name is 1 to {MAX_SPEC_FEATURE_CHARS} printable ASCII characters"
                ),
            ));
        }
        Ok(())
    }
}

impl Validate for v1::LeaseJobsRequest {
    fn validate(&self) -> Result<(), Status> {
        check_worker_id(&self.worker_id)?;
        check_capability_lists(&self.kinds, &self.eval_policies)?;
        if self.max_jobs > MAX_LEASE_JOBS {
            return Err(invalid(
                "max_jobs",
                format!("{}, at most {MAX_LEASE_JOBS} (0 = 1)", self.max_jobs),
            ));
        }
        if self.wait_ms > MAX_WAIT_MS {
            return Err(invalid(
                "wait_ms",
                format!("{}, at most {MAX_WAIT_MS}", self.wait_ms),
            ));
        }
        Ok(())
    }
}

impl Validate for v1::HeartbeatRequest {
    fn validate(&self) -> Result<(), Status> {
        check_worker_id(&self.worker_id)?;
        check_list_len("leases", self.leases.len(), MAX_HEARTBEAT_LEASES)?;
        for (i, l) in self.leases.iter().enumerate() {
            check_job_id(&format!("leases[{i}].job_id"), l.job_id)?;
            check_lease_token(&format!("leases[{i}].lease_token"), &l.lease_token)?;
            if !(0.0..=1.0).contains(&l.progress) {
                return Err(invalid(
                    &format!("leases[{i}].progress"),
                    format!("{}, a fraction in [0, 1] allowed", l.progress),
                ));
            }
            check_stored_int(&format!("leases[{i}].samples"), l.samples)?;
            if let Some(t) = &l.training {
                check_training(&format!("leases[{i}].training"), t)?;
            }
        }
        Ok(())
    }
}

impl Validate for v1::CompleteJobRequest {
    fn validate(&self) -> Result<(), Status> {
        check_job_id("job_id", self.job_id)?;
        check_lease_token("lease_token", &self.lease_token)?;
        check_list_len("outputs", self.outputs.len(), MAX_OUTPUTS)?;
        for (i, a) in self.outputs.iter().enumerate() {
            check_artifact(a, &format!("outputs[{i}]"))?;
        }
        if self.cpu_ms > MAX_JOB_CPU_MS {
            return Err(invalid(
                "cpu_ms",
                format!("{} ms is more than {MAX_JOB_CPU_MS}", self.cpu_ms),
            ));
        }
        check_summary(&self.summary_json)
    }
}

impl Validate for v1::FailJobRequest {
    fn validate(&self) -> Result<(), Status> {
        // `error` has no refusal: it is cut to `MAX_ERROR_CHARS` (see there).
        check_job_id("job_id", self.job_id)?;
        check_lease_token("lease_token", &self.lease_token)
    }
}

impl Validate for v1::ReleaseJobRequest {
    fn validate(&self) -> Result<(), Status> {
        check_job_id("job_id", self.job_id)?;
        check_lease_token("lease_token", &self.lease_token)
    }
}

impl Validate for v1::PublishArtifactRequest {
    fn validate(&self) -> Result<(), Status> {
        check_job_id("job_id", self.job_id)?;
        check_lease_token("lease_token", &self.lease_token)?;
        let a = self
            .artifact
            .as_ref()
            .ok_or_else(|| invalid("artifact", "missing: send the artifact to record"))?;
        check_artifact(a, "artifact")
    }
}

/// `FailJob.error` as kept: at most [`MAX_ERROR_CHARS`] characters.
pub(crate) fn kept_error(error: &str) -> String {
    error.chars().take(MAX_ERROR_CHARS).collect()
}

/// Job kinds from their wire values.
pub(crate) fn parse_kinds(kinds: &[i32]) -> Result<Vec<v1::JobKind>, Status> {
    kinds
        .iter()
        .map(|k| match v1::JobKind::try_from(*k) {
            Ok(v1::JobKind::Unspecified) | Err(_) => Err(Status::invalid_argument(format!(
                "kinds: {k} is not a job kind (transitions, solve, rollouts, train, evaluate, report)"
            ))),
            Ok(k) => Ok(k),
        })
        .collect()
}

/// Evaluation policies from their wire values.
pub(crate) fn parse_policies(policies: &[i32]) -> Result<Vec<v1::EvalPolicy>, Status> {
    policies
        .iter()
        .map(|p| match v1::EvalPolicy::try_from(*p) {
            Ok(v1::EvalPolicy::Unspecified) | Err(_) => Err(Status::invalid_argument(format!(
                "eval_policies: {p} is not a policy (baseline, expert, learned)"
            ))),
            Ok(p) => Ok(p),
        })
        .collect()
}

/// A worker runs at least one kind, and names its policies if it evaluates.
pub(crate) fn check_capabilities(
    kinds: &[v1::JobKind],
    policies: &[v1::EvalPolicy],
) -> Result<(), Status> {
    if kinds.is_empty() {
        return Err(Status::invalid_argument(
            "kinds: empty: list the job kinds this worker runs",
        ));
    }
    if kinds.contains(&v1::JobKind::Evaluate) && policies.is_empty() {
        return Err(Status::invalid_argument(
            "eval_policies: empty: a worker that runs evaluate jobs must list the policies \
             it runs (baseline, expert, learned)",
        ));
    }
    Ok(())
}

/// An artifact reference `field` of a report: a relative key of at most
/// [`MAX_ARTIFACT_KEY_BYTES`], a sha256, a kind of at most [`MAX_ARTIFACT_KIND_BYTES`], sizes
/// the store can keep. (The store checks that the key is under the job's campaign.)
fn check_artifact(a: &v1::ArtifactRef, field: &str) -> Result<(), Status> {
    let bad = |m: String| Err(invalid(field, m));
    if a.key.len() > MAX_ARTIFACT_KEY_BYTES {
        return bad(format!(
            "key: {} bytes, at most {MAX_ARTIFACT_KEY_BYTES}",
            a.key.len()
        ));
    }
    if a.key.is_empty() || a.key.contains("..") || a.key.starts_with('/') {
        return bad(format!(
            "key {:?} must be a relative object key under campaigns/{{campaign_id}}/",
            a.key
        ));
    }
    if a.sha256.len() != 64
        || !a
            .sha256
            .bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
    {
        return bad(format!(
            "sha256 {:?} must be 64 lowercase hex digits",
            a.sha256
        ));
    }
    if a.kind.is_empty() {
        return bad("kind is empty: say what the artifact is (shard, expert, ...)".into());
    }
    if a.kind.len() > MAX_ARTIFACT_KIND_BYTES {
        return bad(format!(
            "kind: {} bytes, at most {MAX_ARTIFACT_KIND_BYTES}",
            a.kind.len()
        ));
    }
    check_stored_int(&format!("{field}.size_bytes"), a.size_bytes)?;
    check_stored_int(&format!("{field}.records"), a.records)
}

/// A completion's `summary_json`: empty, or valid JSON of at most [`MAX_SUMMARY_BYTES`].
fn check_summary(summary_json: &str) -> Result<(), Status> {
    if summary_json.len() > MAX_SUMMARY_BYTES {
        return Err(invalid(
            "summary_json",
            format!(
                "{} bytes, at most {MAX_SUMMARY_BYTES}: put large results in an artifact and \
                 only a summary here",
                summary_json.len()
            ),
        ));
    }
    if !summary_json.is_empty()
        && let Err(e) = serde_json::from_str::<serde::de::IgnoredAny>(summary_json)
    {
        return Err(invalid("summary_json", format!("not valid JSON: {e}")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    fn longest_artifact() -> v1::ArtifactRef {
        v1::ArtifactRef {
            key: "k".repeat(MAX_ARTIFACT_KEY_BYTES),
            kind: "k".repeat(MAX_ARTIFACT_KIND_BYTES),
            size_bytes: i64::MAX as u64,
            records: i64::MAX as u64,
            sha256: "a".repeat(64),
        }
    }

    /// The transport's size limit never refuses a request that these checks accept.
    #[test]
    fn the_largest_valid_requests_fit_the_request_limit() {
        let complete = v1::CompleteJobRequest {
            job_id: i64::MAX as u64,
            lease_token: "t".repeat(MAX_LEASE_TOKEN_BYTES),
            outputs: vec![longest_artifact(); MAX_OUTPUTS],
            summary_json: format!("\"{}\"", "s".repeat(MAX_SUMMARY_BYTES - 2)),
            cpu_ms: 0,
        };
        complete.validate().unwrap();
        assert!(complete.encoded_len() < MAX_REQUEST_BYTES);
        let beat = v1::HeartbeatRequest {
            worker_id: "w".repeat(MAX_ID_BYTES),
            leases: vec![
                v1::LeaseProgress {
                    job_id: i64::MAX as u64,
                    lease_token: "t".repeat(MAX_LEASE_TOKEN_BYTES),
                    progress: 0.5,
                    samples: i64::MAX as u64,
                    training: None,
                };
                MAX_HEARTBEAT_LEASES
            ],
        };
        beat.validate().unwrap();
        assert!(beat.encoded_len() < MAX_REQUEST_BYTES);
        // A failure's error is the one unbounded string; at the transport's limit it still
        // gets through, cut.
        let fail = v1::FailJobRequest {
            job_id: 1,
            lease_token: "t".into(),
            error: "e".repeat(MAX_REQUEST_BYTES / 2),
            retryable: true,
        };
        fail.validate().unwrap();
        assert_eq!(kept_error(&fail.error).len(), MAX_ERROR_CHARS);
    }

    #[test]
    fn long_refusals_are_cut() {
        let e = invalid("summary_json", "x".repeat(100_000));
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().starts_with("summary_json: xxx"));
        assert!(e.message().ends_with("... (cut)"));
        assert!(e.message().chars().count() < MAX_STATUS_MESSAGE_CHARS + 20);
        assert_eq!(invalid("f", "short").message(), "f: short");
    }

    #[test]
    fn each_limit_is_refused_one_past_it_naming_the_field() {
        let refused = |r: Result<(), Status>, field: &str| {
            let e = r.unwrap_err();
            assert_eq!(e.code(), tonic::Code::InvalidArgument);
            assert!(e.message().starts_with(field), "{field}: {}", e.message());
        };
        let lease = || v1::LeaseJobsRequest {
            worker_id: "w1".into(),
            kinds: vec![],
            eval_policies: vec![],
            max_jobs: MAX_LEASE_JOBS,
            wait_ms: MAX_WAIT_MS,
        };
        lease().validate().unwrap();
        refused(
            v1::LeaseJobsRequest {
                max_jobs: MAX_LEASE_JOBS + 1,
                ..lease()
            }
            .validate(),
            "max_jobs",
        );
        refused(
            v1::LeaseJobsRequest {
                wait_ms: MAX_WAIT_MS + 1,
                ..lease()
            }
            .validate(),
            "wait_ms",
        );
        refused(
            v1::LeaseJobsRequest {
                worker_id: "w".repeat(MAX_ID_BYTES + 1),
                ..lease()
            }
            .validate(),
            "worker_id",
        );
        refused(
            v1::LeaseJobsRequest {
                kinds: vec![1; MAX_CAPABILITIES + 1],
                ..lease()
            }
            .validate(),
            "kinds",
        );
        refused(
            v1::ListCampaignsRequest {
                limit: MAX_LIST_CAMPAIGNS + 1,
            }
            .validate(),
            "limit",
        );
        v1::ListCampaignsRequest {
            limit: MAX_LIST_CAMPAIGNS,
        }
        .validate()
        .unwrap();
        let name = |name: String| v1::RegisterWorkerRequest {
            name,
            kinds: vec![1],
            eval_policies: vec![],
            spec_features: vec![],
        };
        name("é".repeat(MAX_WORKER_NAME_CHARS)).validate().unwrap();
        refused(
            name("é".repeat(MAX_WORKER_NAME_CHARS + 1)).validate(),
            "name",
        );
        refused(name("a\nb".into()).validate(), "name");
        let complete = |outputs: Vec<v1::ArtifactRef>| v1::CompleteJobRequest {
            job_id: 1,
            lease_token: "t".into(),
            outputs,
            summary_json: String::new(),
            cpu_ms: 0,
        };
        refused(
            complete(vec![longest_artifact(); MAX_OUTPUTS + 1]).validate(),
            "outputs",
        );
        let mut long_key = longest_artifact();
        long_key.key.push('k');
        refused(complete(vec![long_key]).validate(), "outputs[0]");
        let mut big = longest_artifact();
        big.records = i64::MAX as u64 + 1;
        refused(complete(vec![big]).validate(), "outputs[0].records");
        refused(
            v1::CompleteJobRequest {
                job_id: i64::MAX as u64 + 1,
                ..complete(vec![])
            }
            .validate(),
            "job_id",
        );
        for progress in [f64::NAN, -0.1, 1.5, f64::INFINITY] {
            refused(
                v1::HeartbeatRequest {
                    worker_id: "w1".into(),
                    leases: vec![v1::LeaseProgress {
                        job_id: 1,
                        lease_token: "t".into(),
                        progress,
                        samples: 0,
                        training: None,
                    }],
                }
                .validate(),
                "leases[0].progress",
            );
        }
    }
}
