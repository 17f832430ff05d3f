//! Compiles `proto/pushgen/v1/pushgen.proto` with protox (a pure-Rust protobuf compiler, so no
//! system `protoc` is needed), generates the prost messages and tonic services, and writes the
//! encoded `FileDescriptorSet` to `OUT_DIR` (exported as `pushgen_proto::FILE_DESCRIPTOR_SET`,
//! so that tests can enumerate every RPC from the descriptor instead of a hand-kept list).

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let file = "proto/pushgen/v1/pushgen.proto";
    println!("cargo:rerun-if-changed={file}");
    let fds = protox::compile([file], ["proto"])?;
    let out_dir = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out_dir.join("pushgen_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure()
        .build_server(true)
        .build_client(true)
        .compile_fds(fds)?;
    Ok(())
}
