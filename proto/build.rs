//! Compiles the two protocols with protox (a pure-Rust protobuf compiler, so no system
//! `protoc` is needed): `proto/pushgen/v1/pushgen.proto` (the coordinator's services) and
//! `proto/pushgen/policy/v1/policy.proto` (the policy server's). It generates the prost
//! messages and tonic services and writes each one's encoded `FileDescriptorSet` to `OUT_DIR`
//! (exported as `pushgen_proto::FILE_DESCRIPTOR_SET` and `POLICY_FILE_DESCRIPTOR_SET`, so
//! that tests can enumerate every RPC from the descriptor instead of a hand-kept list).

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out_dir = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    for (file, descriptor) in [
        ("proto/pushgen/v1/pushgen.proto", "pushgen_descriptor.bin"),
        (
            "proto/pushgen/policy/v1/policy.proto",
            "policy_descriptor.bin",
        ),
    ] {
        println!("cargo:rerun-if-changed={file}");
        let fds = protox::compile([file], ["proto"])?;
        std::fs::write(out_dir.join(descriptor), fds.encode_to_vec())?;
        tonic_prost_build::configure()
            .build_server(true)
            .build_client(true)
            .compile_fds(fds)?;
    }
    Ok(())
}
