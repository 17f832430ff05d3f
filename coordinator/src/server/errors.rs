//! How the server's failures become gRPC statuses: store errors by what went wrong, and the
//! one status of a coordinator that is shutting down.

use crate::store::StoreError;
use tonic::Status;

/// The gRPC status of a store error.
pub(crate) fn store_status(e: StoreError) -> Status {
    match e {
        StoreError::NotFound(m) => Status::not_found(m),
        StoreError::Fenced(m) => Status::failed_precondition(m),
        StoreError::Conflict(m) => Status::already_exists(m),
        StoreError::Invalid(m) => Status::invalid_argument(m),
        other => {
            tracing::error!(error = %other, "job store error");
            Status::unavailable(format!("{other}; retry later"))
        }
    }
}

/// The status of a call that a batcher can no longer serve.
pub(crate) fn shutting_down() -> Status {
    Status::unavailable("the coordinator is shutting down")
}
