//! Compiles `proto/pushgen/v1/pushgen.proto` with protox (a pure-Rust protobuf compiler, so no
//! system `protoc` is needed) and generates the prost messages and tonic services.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let file = "proto/pushgen/v1/pushgen.proto";
    println!("cargo:rerun-if-changed={file}");
    let fds = protox::compile([file], ["proto"])?;
    tonic_prost_build::configure()
        .build_server(true)
        .build_client(true)
        .compile_fds(fds)?;
    Ok(())
}
