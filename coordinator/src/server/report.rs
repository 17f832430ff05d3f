//! `GetReport`'s answer, assembled from a campaign's succeeded jobs: every evaluation's
//! summary, and the Markdown and JSON that the `report` job left in its summary.

use crate::store::JobRow;
use prost::Message;
use pushgen_proto::v1;

/// The report of a campaign in `state` whose succeeded jobs are `jobs`.
pub(crate) fn report_response(
    state: v1::CampaignState,
    jobs: Vec<JobRow>,
) -> v1::GetReportResponse {
    let mut out = v1::GetReportResponse {
        state: state as i32,
        ..Default::default()
    };
    for j in jobs {
        match j.kind.as_str() {
            "evaluate" => {
                let params = v1::JobParams::decode(j.params.as_slice())
                    .ok()
                    .and_then(|p| match p.params {
                        Some(v1::job_params::Params::Evaluate(e)) => Some(e),
                        _ => None,
                    });
                out.evaluations.push(v1::EvaluationSummary {
                    job_id: j.id as u64,
                    params,
                    summary_json: j.summary_json,
                });
            }
            "report" => {
                let v: serde_json::Value =
                    serde_json::from_str(&j.summary_json).unwrap_or_default();
                out.markdown = v
                    .get("markdown")
                    .and_then(|m| m.as_str())
                    .unwrap_or_default()
                    .to_string();
                out.json = match v.get("json") {
                    Some(serde_json::Value::String(s)) => s.clone(),
                    Some(other) => other.to_string(),
                    None => String::new(),
                };
            }
            _ => {}
        }
    }
    out
}
