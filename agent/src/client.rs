//! The coordinator as the agent loop sees it: the [`CoordinatorClient`] trait (one method per
//! `Workers` RPC the loop makes, with the wire messages and [`tonic::Status`] errors), and
//! [`GrpcCoordinator`], the real one over tonic's `WorkersClient`. The loop branches on status
//! codes (a refused token, a fenced lease), so errors stay `Status` rather than a narrower type.

use crate::AgentError;
use futures::future::BoxFuture;
use pushgen_proto::v1::workers_client::WorkersClient;
use pushgen_proto::{AuthChannel, ClientError, ClientTls, connect_workers, v1};
use std::future::Future;
use std::time::Duration;
use tokio::sync::watch;
use tokio::time::Instant;
use tonic::Status;

/// The future of one call. Boxed so that the trait is object-safe: a
/// [`JobContext`](crate::JobContext) holds the loop's client as `Arc<dyn CoordinatorClient>`
/// whichever client that is (one allocation next to an RPC costs nothing).
pub type Rpc<'a, T> = BoxFuture<'a, Result<T, Status>>;

/// The `Workers` RPCs the agent loop and its jobs make.
pub trait CoordinatorClient: Send + Sync + 'static {
    /// `RegisterWorker`: a new worker incarnation.
    fn register(&self, request: v1::RegisterWorkerRequest) -> Rpc<'_, v1::RegisterWorkerResponse>;
    /// `LeaseJobs`: waits up to `request.wait_ms` for jobs.
    fn lease(&self, request: v1::LeaseJobsRequest) -> Rpc<'_, v1::LeaseJobsResponse>;
    /// `Heartbeat`: renews leases, reports progress, says which leases are gone.
    fn heartbeat(&self, request: v1::HeartbeatRequest) -> Rpc<'_, v1::HeartbeatResponse>;
    /// `CompleteJob`.
    fn complete(&self, request: v1::CompleteJobRequest) -> Rpc<'_, v1::CompleteJobResponse>;
    /// `FailJob`.
    fn fail(&self, request: v1::FailJobRequest) -> Rpc<'_, v1::FailJobResponse>;
    /// `ReleaseJob`: gives a lease back without using an attempt.
    fn release(&self, request: v1::ReleaseJobRequest) -> Rpc<'_, v1::ReleaseJobResponse>;
    /// `PublishArtifact`: registers an artifact while the job runs.
    fn publish(&self, request: v1::PublishArtifactRequest) -> Rpc<'_, v1::PublishArtifactResponse>;
}

/// How to reach the coordinator.
#[derive(Debug, Clone)]
pub struct Connection {
    /// The coordinator's gRPC endpoint, e.g. `http://127.0.0.1:7070`.
    pub endpoint: String,
    /// The bearer token.
    pub token: String,
    /// TLS settings, for an `https://` endpoint.
    pub tls: Option<ClientTls>,
}

/// How long [`GrpcCoordinator::connect_with_retry`] keeps trying before it gives up.
const CONNECT_GIVE_UP: Duration = Duration::from_secs(60);
/// How long one RPC may take before the agent stops waiting and answers itself
/// `DEADLINE_EXCEEDED` (a `LeaseJobs` may take its `wait_ms` longer). A coordinator that
/// accepted the connection and then hangs would otherwise stall the agent for ever.
pub const RPC_TIMEOUT: Duration = Duration::from_secs(30);

/// The coordinator over gRPC (with the bearer-token interceptor).
#[derive(Debug, Clone)]
pub struct GrpcCoordinator {
    client: WorkersClient<AuthChannel>,
}

impl GrpcCoordinator {
    /// Wraps a connected client.
    pub fn new(client: WorkersClient<AuthChannel>) -> Self {
        Self { client }
    }

    /// Connects, retrying with backoff (the coordinator may still be starting) for up to 60 s.
    /// `Ok(None)` when `shutdown` turns true first; a malformed token is an error at once.
    pub async fn connect_with_retry(
        connection: &Connection,
        shutdown: &mut watch::Receiver<bool>,
    ) -> Result<Option<Self>, AgentError> {
        let mut backoff = Duration::from_millis(100);
        let started = Instant::now();
        loop {
            match connect_workers(
                &connection.endpoint,
                &connection.token,
                connection.tls.clone(),
            )
            .await
            {
                Ok(client) => return Ok(Some(Self::new(client))),
                Err(ClientError::BadToken) => return Err(AgentError::BadToken),
                Err(source) if started.elapsed() > CONNECT_GIVE_UP => {
                    return Err(AgentError::Unreachable {
                        endpoint: connection.endpoint.clone(),
                        source,
                    });
                }
                Err(e) => tracing::warn!(error = %e, "cannot reach the coordinator yet; retrying"),
            }
            tokio::select! {
                _ = shutdown.changed() => return Ok(None),
                _ = tokio::time::sleep(backoff) => {}
            }
            backoff = (backoff * 2).min(Duration::from_secs(2));
        }
    }

    /// One call on a clone of the client (tonic clients are cheap handles onto one channel,
    /// and each call needs `&mut`), given up after `timeout`.
    fn call<T, F>(
        &self,
        timeout: Duration,
        call: impl FnOnce(WorkersClient<AuthChannel>) -> F,
    ) -> Rpc<'static, T>
    where
        F: Future<Output = Result<tonic::Response<T>, Status>> + Send + 'static,
    {
        let reply = call(self.client.clone());
        Box::pin(async move {
            match tokio::time::timeout(timeout, reply).await {
                Ok(r) => r.map(tonic::Response::into_inner),
                Err(_) => Err(Status::deadline_exceeded(format!(
                    "no answer from the coordinator within {:.0} s",
                    timeout.as_secs_f64()
                ))),
            }
        })
    }
}

impl CoordinatorClient for GrpcCoordinator {
    fn register(&self, request: v1::RegisterWorkerRequest) -> Rpc<'_, v1::RegisterWorkerResponse> {
        self.call(RPC_TIMEOUT, |mut c| async move {
            c.register_worker(request).await
        })
    }

    fn lease(&self, request: v1::LeaseJobsRequest) -> Rpc<'_, v1::LeaseJobsResponse> {
        let timeout = RPC_TIMEOUT + Duration::from_millis(u64::from(request.wait_ms));
        self.call(timeout, |mut c| async move { c.lease_jobs(request).await })
    }

    fn heartbeat(&self, request: v1::HeartbeatRequest) -> Rpc<'_, v1::HeartbeatResponse> {
        self.call(
            RPC_TIMEOUT,
            |mut c| async move { c.heartbeat(request).await },
        )
    }

    fn complete(&self, request: v1::CompleteJobRequest) -> Rpc<'_, v1::CompleteJobResponse> {
        self.call(
            RPC_TIMEOUT,
            |mut c| async move { c.complete_job(request).await },
        )
    }

    fn fail(&self, request: v1::FailJobRequest) -> Rpc<'_, v1::FailJobResponse> {
        self.call(
            RPC_TIMEOUT,
            |mut c| async move { c.fail_job(request).await },
        )
    }

    fn release(&self, request: v1::ReleaseJobRequest) -> Rpc<'_, v1::ReleaseJobResponse> {
        self.call(
            RPC_TIMEOUT,
            |mut c| async move { c.release_job(request).await },
        )
    }

    fn publish(&self, request: v1::PublishArtifactRequest) -> Rpc<'_, v1::PublishArtifactResponse> {
        self.call(RPC_TIMEOUT, |mut c| async move {
            c.publish_artifact(request).await
        })
    }
}
