//! Bearer-token authentication: the interceptor that every RPC of both services passes.

use std::sync::Arc;
use tonic::service::Interceptor;
use tonic::{Request, Status};

/// Checks `authorization: Bearer <token>` on every request.
#[derive(Clone)]
pub struct Auth {
    expected: Arc<[u8]>,
}

impl Auth {
    /// An interceptor that accepts `token`.
    pub fn new(token: &str) -> Self {
        Self {
            expected: format!("Bearer {}", token.trim()).into_bytes().into(),
        }
    }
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
        let got = value.as_bytes();
        // Constant-time comparison of equal-length values.
        let same = got.len() == self.expected.len()
            && got
                .iter()
                .zip(self.expected.iter())
                .fold(0u8, |acc, (a, b)| acc | (a ^ b))
                == 0;
        if !same {
            return Err(Status::unauthenticated(
                "wrong bearer token: use the token the coordinator was started with \
                 (--token-file / PUSHGEN_TOKEN)",
            ));
        }
        Ok(req)
    }
}
