//! Checks of what workers send, each refusal an `INVALID_ARGUMENT` that names the field and
//! says what is allowed.

use super::MAX_SUMMARY_BYTES;
use pushgen_proto::v1;
use tonic::Status;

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

/// An artifact reference `field` of a report: a relative key, a sha256, a kind. (The store
/// checks that the key is under the job's campaign.)
pub(crate) fn check_artifact(a: &v1::ArtifactRef, field: &str) -> Result<(), Status> {
    let bad = |m: String| Err(Status::invalid_argument(format!("{field}: {m}")));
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
    Ok(())
}

/// A completion's `summary_json`: empty, or valid JSON of at most [`MAX_SUMMARY_BYTES`].
pub(crate) fn check_summary(summary_json: &str) -> Result<(), Status> {
    if summary_json.len() > MAX_SUMMARY_BYTES {
        return Err(Status::invalid_argument(format!(
            "summary_json: {} bytes, at most {MAX_SUMMARY_BYTES}: put large results in an \
             artifact and only a summary here",
            summary_json.len()
        )));
    }
    if !summary_json.is_empty()
        && let Err(e) = serde_json::from_str::<serde::de::IgnoredAny>(summary_json)
    {
        return Err(Status::invalid_argument(format!(
            "summary_json: not valid JSON: {e}"
        )));
    }
    Ok(())
}
