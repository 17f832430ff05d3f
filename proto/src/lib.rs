//! `pushgen-proto`: the `pushgen.v1` gRPC protocol and the types every service crate shares.
//!
//! - [`v1`]: the generated prost messages and tonic clients/servers of the `Campaigns`
//!   (client-facing) and `Workers` (worker-facing) services, compiled from
//!   `proto/pushgen/v1/pushgen.proto` with protox (no system `protoc`).
//! - [`spec`]: [`CampaignSpec`], read from TOML or a preset, validated field by field, and its
//!   conversion to and from the wire message.
//! - [`job`]: typed job parameters ([`JobParams`]), their artifact-key stems and output keys
//!   (the service contract's table), and [`derive_seed`].
//! - [`client`]: connecting to the coordinator with a bearer token (and optional TLS).
//! - [`FILE_DESCRIPTOR_SET`]: the compiled protocol as an encoded `FileDescriptorSet`.

pub mod client;
pub mod job;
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

pub use client::{
    AuthChannel, BearerToken, ClientError, ClientTls, campaigns_client, connect, connect_campaigns,
    connect_workers, workers_client,
};
pub use job::{JobParams, campaign_prefix, derive_seed};
pub use spec::{
    CampaignSpec, EvalSpec, LrSchedule, MdpSpec, PAPER_VARIANT, PRESETS, RolloutSpec, SpecError,
    SpecReadError, TrainSpec,
};
