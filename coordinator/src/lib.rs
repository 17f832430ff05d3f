//! `pushgen-coordinator`: turns campaigns into job DAGs, leases jobs to workers, fences stale
//! reports, retries failures, and tells clients how campaigns go.
//!
//! - [`store`]: the [`store::JobStore`] trait with its SQLite and PostgreSQL backends.
//! - [`dag`]: a campaign spec's job DAG.
//! - [`server`]: the `Campaigns` and `Workers` gRPC services, bearer-token auth, TLS, the
//!   health service, the lease reaper; [`run`] is the entry point (mini-redis style: the
//!   caller binds the listeners, so tests use port 0).
//! - [`metrics`]: Prometheus text at `/metrics` and JSON at `/status` on their own port.
//! - [`bench`]: the loopback gRPC throughput benchmark (`pushgen-coordinator bench`,
//!   `pushgen bench coordinator`).

pub mod bench;
mod bounded;
pub mod dag;
pub mod metrics;
pub mod server;
pub mod store;

pub use server::{Config, ServerError, TlsFiles, run};
pub use store::{RetryPolicy, SharedStore, StoreError};

/// Milliseconds since the Unix epoch.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}
