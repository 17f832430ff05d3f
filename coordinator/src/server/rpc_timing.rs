//! A tower layer on the gRPC server that times every call, from the request's arrival to its
//! response's headers, into `pushgen_rpc_duration_seconds{rpc}` (the server-side latency an
//! operator alerts on; `pushgen bench load` measures the same from the client side).
//!
//! For a streaming RPC (`WatchCampaign`) that is the time to its first message, not the
//! stream's life. The `rpc` label is a method of the compiled protocol or the health service;
//! any other path is counted as `other`, so a client cannot grow the label set.

use crate::metrics::Metrics;
use pushgen_proto::FILE_DESCRIPTOR_SET;
use std::collections::HashMap;
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Instant;
use tonic::codegen::http;

/// The `rpc` label of each known path: `/pushgen.v1.Workers/LeaseJobs` -> `LeaseJobs`.
fn known_paths() -> HashMap<String, String> {
    use prost::Message;
    let mut paths = HashMap::new();
    let fds = prost_types::FileDescriptorSet::decode(FILE_DESCRIPTOR_SET)
        .expect("the compiled protocol decodes");
    for file in &fds.file {
        for service in &file.service {
            let full = format!("{}.{}", file.package(), service.name());
            for m in &service.method {
                paths.insert(format!("/{full}/{}", m.name()), m.name().to_string());
            }
        }
    }
    for m in ["Check", "Watch"] {
        paths.insert(format!("/grpc.health.v1.Health/{m}"), format!("Health.{m}"));
    }
    paths
}

/// The layer: one per server.
#[derive(Clone)]
pub(crate) struct RpcTimingLayer {
    metrics: Arc<Metrics>,
    paths: Arc<HashMap<String, String>>,
}

impl RpcTimingLayer {
    pub(crate) fn new(metrics: Arc<Metrics>) -> Self {
        Self {
            metrics,
            paths: Arc::new(known_paths()),
        }
    }
}

impl<S> tower::Layer<S> for RpcTimingLayer {
    type Service = RpcTiming<S>;

    fn layer(&self, inner: S) -> Self::Service {
        RpcTiming {
            inner,
            layer: self.clone(),
        }
    }
}

/// The timed service.
#[derive(Clone)]
pub(crate) struct RpcTiming<S> {
    inner: S,
    layer: RpcTimingLayer,
}

impl<S, B, R> tower::Service<http::Request<B>> for RpcTiming<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<R>>,
    S::Future: Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<S::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        let rpc = self
            .layer
            .paths
            .get(req.uri().path())
            .cloned()
            .unwrap_or_else(|| "other".to_string());
        let metrics = self.layer.metrics.clone();
        let started = Instant::now();
        let answer = self.inner.call(req);
        Box::pin(async move {
            let r = answer.await;
            metrics.observe_rpc(&rpc, started.elapsed());
            r
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_rpc_of_the_protocol_has_its_label() {
        let paths = known_paths();
        assert_eq!(paths["/pushgen.v1.Workers/LeaseJobs"], "LeaseJobs");
        assert_eq!(
            paths["/pushgen.v1.Campaigns/SubmitCampaign"],
            "SubmitCampaign"
        );
        assert_eq!(paths["/grpc.health.v1.Health/Check"], "Health.Check");
        assert!(!paths.contains_key("/pushgen.v1.Workers/Nonsense"));
    }
}
