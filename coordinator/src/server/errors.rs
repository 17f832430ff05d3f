//! How the server's failures become gRPC statuses: store errors by what went wrong, and the
//! one status of a coordinator that is shutting down.
//!
//! A job store that cannot be reached (its database is down or restarting, the pool waited
//! its bounded time for a connection) is `UNAVAILABLE` with a message that says so: clients
//! retry those, and the store reconnects by itself once the database is back. A stored row
//! that does not decode is `INTERNAL`: retrying cannot fix it.

use crate::store::StoreError;
use tonic::Status;

/// The gRPC status of a store error.
pub(crate) fn store_status(e: StoreError) -> Status {
    match e {
        StoreError::NotFound(m) => Status::not_found(m),
        StoreError::Fenced(m) => Status::failed_precondition(m),
        StoreError::Conflict(m) => Status::already_exists(m),
        StoreError::Invalid(m) => Status::invalid_argument(m),
        StoreError::Db(e) if unreachable(&e) => {
            // One line per refused call while the database is away: a warning, not an
            // error of the coordinator.
            tracing::warn!(error = %e, "job store unreachable");
            Status::unavailable(format!(
                "the job store is unavailable (its database cannot be reached: {e}); retry later"
            ))
        }
        StoreError::Corrupt(m) => {
            tracing::error!(error = %m, "corrupt job store row");
            Status::internal(format!("corrupt job store row: {m}"))
        }
        other => {
            tracing::error!(error = %other, "job store error");
            Status::unavailable(format!("{other}; retry later"))
        }
    }
}

/// Whether a database error means that the database cannot be reached (rather than that it
/// refused a statement): connecting failed or timed out, the connection broke, or the server
/// is shutting down or starting (PostgreSQL's SQLSTATE class 08 and 57P01-57P03).
fn unreachable(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Io(_)
        | sqlx::Error::Tls(_)
        | sqlx::Error::Protocol(_)
        | sqlx::Error::PoolTimedOut
        | sqlx::Error::PoolClosed
        | sqlx::Error::WorkerCrashed => true,
        sqlx::Error::Database(d) => d
            .code()
            .is_some_and(|c| c.starts_with("08") || matches!(&*c, "57P01" | "57P02" | "57P03")),
        _ => false,
    }
}

/// The status of a call that a batcher can no longer serve.
pub(crate) fn shutting_down() -> Status {
    Status::unavailable("the coordinator is shutting down")
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::Code;

    #[test]
    fn an_unreachable_database_is_unavailable_and_says_so() {
        for e in [
            sqlx::Error::PoolTimedOut,
            sqlx::Error::PoolClosed,
            sqlx::Error::Io(std::io::Error::from(std::io::ErrorKind::ConnectionRefused)),
            sqlx::Error::Io(std::io::Error::from(std::io::ErrorKind::UnexpectedEof)),
        ] {
            let what = format!("{e:?}");
            let s = store_status(StoreError::Db(e));
            assert_eq!(s.code(), Code::Unavailable, "{what}");
            assert!(
                s.message().contains("the job store is unavailable"),
                "{what}: {}",
                s.message()
            );
        }
    }

    #[test]
    fn other_store_errors_keep_their_codes() {
        let cases = [
            (StoreError::NotFound("no job 7".into()), Code::NotFound),
            (
                StoreError::Fenced("stale token".into()),
                Code::FailedPrecondition,
            ),
            (
                StoreError::Conflict("key taken".into()),
                Code::AlreadyExists,
            ),
            (StoreError::Invalid("bad key".into()), Code::InvalidArgument),
            (
                StoreError::Corrupt("job state \"x\"".into()),
                Code::Internal,
            ),
            (StoreError::Db(sqlx::Error::RowNotFound), Code::Unavailable),
        ];
        for (e, code) in cases {
            let what = format!("{e:?}");
            let s = store_status(e);
            assert_eq!(s.code(), code, "{what}");
            assert!(
                !s.message().contains("cannot be reached"),
                "{what}: {}",
                s.message()
            );
        }
    }
}
