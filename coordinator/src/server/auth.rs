//! Bearer-token authentication: the interceptor that every RPC of both services passes, and
//! the same check for the metrics server's `/status`.
//!
//! The comparison takes the same time whatever the token sent: both the expected header value
//! and the one received are hashed (SHA-256) and the digests compared in constant time, so
//! neither the position of the first wrong byte nor the expected length can be timed.

use sha2::{Digest, Sha256};
use std::sync::Arc;
use subtle::ConstantTimeEq;
use tonic::service::Interceptor;
use tonic::{Request, Status};

/// Checks `authorization: Bearer <token>` on every request.
#[derive(Clone)]
pub struct Auth {
    /// SHA-256 of the expected `authorization` value, `Bearer <token>`.
    expected: Arc<[u8; 32]>,
}

impl Auth {
    /// An interceptor that accepts `token`.
    pub fn new(token: &str) -> Self {
        Self {
            expected: Arc::new(digest(format!("Bearer {}", token.trim()).as_bytes())),
        }
    }

    /// Whether an `authorization` header value is `Bearer <token>`, compared in constant time.
    pub fn accepts(&self, authorization: &[u8]) -> bool {
        bool::from(digest(authorization).ct_eq(self.expected.as_ref()))
    }
}

fn digest(bytes: &[u8]) -> [u8; 32] {
    Sha256::digest(bytes).into()
}

impl Interceptor for Auth {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(value) = req.metadata().get("authorization") else {
            return Err(Status::unauthenticated(
                "missing bearer token: send `authorization: Bearer <token>` with the \
                 coordinator's token (--token/--token-file or PUSHGEN_TOKEN; `pushgen up` \
                 writes it under its --data directory)",
            ));
        };
        if !self.accepts(value.as_bytes()) {
            return Err(Status::unauthenticated(
                "wrong bearer token: use the token the coordinator was started with \
                 (--token-file / PUSHGEN_TOKEN)",
            ));
        }
        Ok(req)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_exact_header_value_is_accepted() {
        let auth = Auth::new(" s3cret \n");
        assert!(auth.accepts(b"Bearer s3cret"));
        for wrong in [
            &b""[..],
            b"s3cret",
            b"Bearer s3cre",
            b"Bearer s3cret ",
            b"Bearer s3cres",
            b"bearer s3cret",
            b"Bearer S3cret",
        ] {
            assert!(!auth.accepts(wrong), "{:?}", String::from_utf8_lossy(wrong));
        }
    }
}
