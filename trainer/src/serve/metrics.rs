//! The policy server's `/metrics` (Prometheus text, on its own HTTP port, no token: it holds
//! counts and latencies only): `Act` calls by input kind and outcome, their latency, the
//! network's batch sizes and call times, and the served checkpoint's step.

use axum::Router;
use axum::extract::State;
use axum::http::header;
use axum::response::IntoResponse;
use axum::routing::get;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;
use std::sync::Arc;
use std::time::Duration;

/// Labels of an `Act` call.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ActLabels {
    /// `image`, `point_cloud` or `none` (a request with neither).
    pub input: String,
    /// The gRPC code's name in snake case: `ok`, `invalid_argument`, ...
    pub code: String,
}

/// Labels of the latency histogram.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct InputLabels {
    /// `image` or `point_cloud`.
    pub input: String,
}

/// Everything `/metrics` shows.
pub struct PolicyMetrics {
    registry: Registry,
    act_calls: Family<ActLabels, Counter>,
    act_seconds: Family<InputLabels, Histogram>,
    batch_size: Histogram,
    batch_seconds: Histogram,
}

impl PolicyMetrics {
    /// The metrics of a server serving the checkpoint of `step`.
    pub fn new(step: u64) -> Self {
        let mut registry = Registry::default();
        let act_calls = Family::<ActLabels, Counter>::default();
        registry.register(
            "pushgen_policy_act",
            "Act calls by input kind and gRPC code (calls refused for their token are not counted)",
            act_calls.clone(),
        );
        let act_seconds = Family::<InputLabels, Histogram>::new_with_constructor(|| {
            Histogram::new(exponential_buckets(1e-4, 2.0, 16))
        });
        registry.register(
            "pushgen_policy_act_duration_seconds",
            "Time from a successful Act call's arrival to its answer, by input kind",
            act_seconds.clone(),
        );
        let batch_size = Histogram::new(exponential_buckets(1.0, 2.0, 9));
        registry.register(
            "pushgen_policy_batch_size",
            "Requests per network call",
            batch_size.clone(),
        );
        let batch_seconds = Histogram::new(exponential_buckets(1e-4, 2.0, 16));
        registry.register(
            "pushgen_policy_batch_duration_seconds",
            "Time of one network call",
            batch_seconds.clone(),
        );
        let checkpoint_step = Gauge::<i64>::default();
        checkpoint_step.set(step as i64);
        registry.register(
            "pushgen_policy_checkpoint_step",
            "Training step of the served checkpoint",
            checkpoint_step,
        );
        Self {
            registry,
            act_calls,
            act_seconds,
            batch_size,
            batch_seconds,
        }
    }

    /// One `Act` call ended with `code`; a successful one took `elapsed`.
    pub fn act(&self, input: &str, code: tonic::Code, elapsed: Duration) {
        self.act_calls
            .get_or_create(&ActLabels {
                input: input.to_string(),
                code: code_name(code),
            })
            .inc();
        if code == tonic::Code::Ok {
            self.act_seconds
                .get_or_create(&InputLabels {
                    input: input.to_string(),
                })
                .observe(elapsed.as_secs_f64());
        }
    }

    /// The network ran `n` requests in `elapsed`.
    pub fn batch(&self, n: usize, elapsed: Duration) {
        self.batch_size.observe(n as f64);
        self.batch_seconds.observe(elapsed.as_secs_f64());
    }

    fn encode(&self) -> String {
        let mut out = String::new();
        prometheus_client::encoding::text::encode(&mut out, &self.registry)
            .expect("writing to a String cannot fail");
        out
    }
}

/// `snake_case` of a gRPC code, as Prometheus labels are usually written.
fn code_name(code: tonic::Code) -> String {
    let camel = format!("{code:?}");
    let mut out = String::with_capacity(camel.len() + 4);
    for (i, c) in camel.chars().enumerate() {
        if c.is_ascii_uppercase() && i > 0 {
            out.push('_');
        }
        out.push(c.to_ascii_lowercase());
    }
    out
}

/// The HTTP router serving `/metrics`.
pub fn router(metrics: Arc<PolicyMetrics>) -> Router {
    Router::new()
        .route("/metrics", get(scrape))
        .with_state(metrics)
}

async fn scrape(State(m): State<Arc<PolicyMetrics>>) -> impl IntoResponse {
    (
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        m.encode(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_are_snake_case_labels() {
        assert_eq!(code_name(tonic::Code::Ok), "ok");
        assert_eq!(code_name(tonic::Code::InvalidArgument), "invalid_argument");
        assert_eq!(
            code_name(tonic::Code::ResourceExhausted),
            "resource_exhausted"
        );
    }
}
