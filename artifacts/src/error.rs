//! The crate's error type: every failure names the artifact key (or URL) it is about and, for
//! integrity failures, what was expected and what was found.

/// Errors from storing, reading, parsing or rendering artifacts.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The store URL could not be used.
    #[error("cannot open artifact store {url:?}: {reason}")]
    InvalidUrl {
        /// The URL or path given.
        url: String,
        /// What was wrong with it.
        reason: String,
    },
    /// A key is not a valid object path (empty segments, `..`, control characters).
    #[error("invalid artifact key {key:?}: {reason}")]
    InvalidKey {
        /// The key given.
        key: String,
        /// What was wrong with it.
        reason: String,
    },
    /// The object store failed an operation.
    #[error("artifact store {op} of {key:?} failed: {source}")]
    Store {
        /// The operation (put, get, list, ...).
        op: &'static str,
        /// The key (or prefix) it was about.
        key: String,
        /// The store's error.
        #[source]
        source: object_store::Error,
    },
    /// The store ran out of space (a full disk, an exhausted quota); nothing was left under
    /// the key.
    #[error("artifact store {op} of {key:?} failed: no space left in the store: {source}")]
    StorageFull {
        /// The operation (put).
        op: &'static str,
        /// The key it was about.
        key: String,
        /// The store's error.
        #[source]
        source: object_store::Error,
    },
    /// A put found its key published already with other bytes: a published key never
    /// changes, so the object keeps its first bytes.
    #[error(
        "artifact {key:?} is already published with other bytes (sha256 {existing_sha256} stored, {new_sha256} refused): a published key never changes"
    )]
    AlreadyPublished {
        /// The key.
        key: String,
        /// sha256 (hex) of the bytes stored under it.
        existing_sha256: String,
        /// sha256 (hex) of the bytes this put was refused for.
        new_sha256: String,
    },
    /// The artifact does not exist.
    #[error("artifact {key:?} does not exist in the store")]
    NotFound {
        /// The missing key.
        key: String,
    },
    /// An artifact read back has another size than its reference says.
    #[error(
        "artifact {key:?} is {actual} bytes, its reference says {expected}: it is truncated or was rewritten"
    )]
    SizeMismatch {
        /// The artifact's key.
        key: String,
        /// Size in the reference.
        expected: u64,
        /// Size read back.
        actual: u64,
    },
    /// An artifact read back has another sha256 than its reference says.
    #[error("artifact {key:?} is corrupt: sha256 {actual} read back, {expected} expected")]
    ChecksumMismatch {
        /// The artifact's key.
        key: String,
        /// sha256 (hex) in the reference.
        expected: String,
        /// sha256 (hex) of the bytes read back.
        actual: String,
    },
    /// A shard's bytes are not a valid pushgen shard.
    #[error("shard {key:?} is invalid: {reason}")]
    InvalidShard {
        /// The shard's key.
        key: String,
        /// What was wrong.
        reason: String,
    },
    /// A record handed to a shard writer is invalid.
    #[error("invalid shard record {index}: {reason}")]
    InvalidRecord {
        /// Index the record would have had in the shard.
        index: usize,
        /// What was wrong.
        reason: String,
    },
    /// A JSON artifact (manifest, eval record) could not be parsed or is inconsistent.
    #[error("artifact {key:?} is invalid JSON of its kind: {reason}")]
    InvalidJson {
        /// The artifact's key.
        key: String,
        /// What was wrong.
        reason: String,
    },
    /// A manifest lists an artifact twice, or verification found failures.
    #[error("manifest of campaign {campaign_id:?}: {reason}")]
    Manifest {
        /// The campaign.
        campaign_id: String,
        /// What was wrong (every failing key is named).
        reason: String,
    },
    /// A solved expert does not decode, or is another object's expert.
    #[error("expert {key:?} is unusable: {reason}")]
    InvalidExpert {
        /// The artifact's key.
        key: String,
        /// What was wrong.
        reason: String,
    },
    /// A job that reads one expert was given none, or several.
    #[error("expected one expert among the job's inputs, got {count}")]
    ExpertInputs {
        /// How many experts the inputs hold.
        count: usize,
    },
    /// A report could not be built or drawn.
    #[error("report: {reason}")]
    Report {
        /// What was wrong.
        reason: String,
    },
}

/// The crate's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;
