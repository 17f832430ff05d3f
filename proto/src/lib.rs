//! `pushgen-proto`: the `pushgen.v1` gRPC protocol and the types every service crate shares.
//!
//! - [`v1`]: the generated prost messages and tonic clients/servers of the `Campaigns`
//!   (client-facing) and `Workers` (worker-facing) services, compiled from
//!   `proto/pushgen/v1/pushgen.proto` with protox (no system `protoc`).
//! - [`spec`]: [`CampaignSpec`], read from TOML or a preset, validated field by field, and its
//!   conversion to and from the wire message.
//! - [`job`]: typed job parameters ([`JobParams`]), their artifact-key stems and output keys
//!   (the service contract's table), and [`derive_seed`].
//! - [`client`]: connecting to the coordinator or the policy server with a bearer token (and
//!   optional TLS); [`auth`]: the servers' side of the same token, and reading it from the
//!   command line; [`server`]: the servers' TLS identity.
//! - [`policy_v1`]: the `pushgen.policy.v1` protocol of the policy server (`Act`, `Describe`),
//!   from `proto/pushgen/policy/v1/policy.proto`.
//! - [`FILE_DESCRIPTOR_SET`], [`POLICY_FILE_DESCRIPTOR_SET`]: the compiled protocols as encoded
//!   `FileDescriptorSet`s.

pub mod auth;
pub mod client;
pub mod job;
pub mod server;
pub mod spec;

/// The generated `pushgen.v1` protocol: messages, `campaigns_client`/`campaigns_server`,
/// `workers_client`/`workers_server`.
#[allow(missing_docs, clippy::all, clippy::pedantic)]
pub mod v1 {
    tonic::include_proto!("pushgen.v1");
}

/// The encoded `google.protobuf.FileDescriptorSet` of `pushgen.proto` (decode it with
/// `prost_types::FileDescriptorSet`): every service and RPC, for tools and for the tests that
/// must cover each RPC (auth, bad requests) without a hand-kept list that could miss one.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/pushgen_descriptor.bin"));

/// The generated `pushgen.policy.v1` protocol of the policy server
/// (`pushgen-trainer serve-policy`): messages, `push_policy_client`/`push_policy_server`.
#[allow(missing_docs, clippy::all, clippy::pedantic)]
pub mod policy_v1 {
    tonic::include_proto!("pushgen.policy.v1");
}

/// The encoded `FileDescriptorSet` of `policy.proto`, as [`FILE_DESCRIPTOR_SET`] is of
/// `pushgen.proto`.
pub const POLICY_FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/policy_descriptor.bin"));

pub use auth::{Auth, TokenError, token_from};
pub use client::{
    AuthChannel, BearerToken, ClientError, ClientTls, campaigns_client, connect, connect_campaigns,
    connect_workers, policy_client, workers_client,
};
pub use job::{JobParams, campaign_prefix, derive_seed};
/// The size type of the spec's size lists ([`DaggerSpec::extra_sizes`] and the splits).
pub use pushgen_core::CuboidSize;
pub use server::TlsFiles;
pub use spec::{
    CLASSIFICATION_VARIANT, CampaignSpec, DaggerSpec, EvalSpec, Head, LrSchedule, MdpSpec,
    PAPER_VARIANT, PRESETS, PushCost, Randomisation, RolloutSpec, SPEC_FEATURES, Shape, SpecError,
    SpecReadError, TrainSpec, feature_mask, features_used,
};
