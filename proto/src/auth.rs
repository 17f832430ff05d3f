//! Bearer-token authentication on the server side: the interceptor that every RPC of the
//! coordinator's two services and of the policy server passes, and the same check for the
//! coordinator's `/status` (the client side is [`crate::client::BearerToken`]).
//!
//! The comparison takes the same time whatever the token sent: both the expected header value
//! and the one received are hashed (SHA-256) and the digests compared in constant time, so
//! neither the position of the first wrong byte nor the expected length can be timed.

use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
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

/// Why no bearer token could be had from the command line.
#[derive(Debug, thiserror::Error)]
pub enum TokenError {
    /// Neither a token nor a token file was given.
    #[error(
        "no token: pass --token or --token-file (or set PUSHGEN_TOKEN); `pushgen up` writes one \
         under its --data directory"
    )]
    Missing,
    /// The token file cannot be read.
    #[error("reading the token file {}: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The token file holds only white space.
    #[error("the token file {} is empty: put the bearer token in it", path.display())]
    Empty {
        /// The file.
        path: PathBuf,
    },
}

/// The bearer token of a `--token` / `--token-file` pair (the token wins), trimmed; what every
/// server and runner of pushgen reads its token with.
pub fn token_from(token: Option<String>, file: Option<&Path>) -> Result<String, TokenError> {
    let token = match (token, file) {
        (Some(t), _) => return Ok(t.trim().to_string()),
        (None, Some(path)) => std::fs::read_to_string(path)
            .map_err(|source| TokenError::Read {
                path: path.to_path_buf(),
                source,
            })?
            .trim()
            .to_string(),
        (None, None) => return Err(TokenError::Missing),
    };
    if token.is_empty() {
        return Err(TokenError::Empty {
            path: file.expect("read from the file").to_path_buf(),
        });
    }
    Ok(token)
}

fn digest(bytes: &[u8]) -> [u8; 32] {
    Sha256::digest(bytes).into()
}

impl Interceptor for Auth {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(value) = req.metadata().get("authorization") else {
            return Err(Status::unauthenticated(
                "missing bearer token: send `authorization: Bearer <token>` with the \
                 server's token (--token-file or PUSHGEN_TOKEN; `pushgen up` writes it \
                 under its --data directory)",
            ));
        };
        if !self.accepts(value.as_bytes()) {
            return Err(Status::unauthenticated(
                "wrong bearer token: use the token the server was started with \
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

    #[test]
    fn a_token_comes_from_the_flag_or_a_non_empty_file() {
        let dir = std::env::temp_dir().join(format!("pushgen-token-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("token");
        std::fs::write(&file, " t0ken\n").unwrap();
        assert_eq!(token_from(None, Some(&file)).unwrap(), "t0ken");
        assert_eq!(
            token_from(Some("flag".into()), Some(&file)).unwrap(),
            "flag"
        );
        std::fs::write(&file, " \n").unwrap();
        assert!(matches!(
            token_from(None, Some(&file)),
            Err(TokenError::Empty { .. })
        ));
        assert!(matches!(
            token_from(None, Some(&dir.join("missing"))),
            Err(TokenError::Read { .. })
        ));
        assert!(matches!(token_from(None, None), Err(TokenError::Missing)));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
