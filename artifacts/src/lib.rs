//! Every artifact the pushgen pipeline writes, and where: the object store (a local directory
//! or an S3-compatible bucket), the deterministic keys of `docs/SERVICE-CONTRACT.md`, checksums,
//! the safetensors shard format, the campaign manifest, evaluation results and the Table I
//! report (Markdown, JSON and PNG plots).
//!
//! Readers only ever see whole objects and verify sizes and sha256 checksums before parsing.

pub mod error;
pub mod eval;
pub mod expert;
pub mod keys;
pub mod manifest;
pub mod report;
pub mod shard;
pub mod store;

pub use error::{Error, Result};
pub use eval::{EvalRecord, Split};
pub use expert::{read_expert, read_the_expert};
pub use manifest::{
    DatasetCounts, Manifest, ManifestEntry, VerifySummary, dataset_sha256, verify_manifest,
};
pub use report::{
    ColumnLineage, Lineage, LossPoint, Provenance, RenderedReport, Table1, Table1Row,
    example_strips, render_rollout_strip,
};
pub use shard::{Pixels, ShardMeta, ShardReader, ShardRecord, ShardWriter, SparseImage};
pub use store::{ArtifactKind, ArtifactRef, ArtifactStore, ListedObject, S3Options, sha256_hex};
