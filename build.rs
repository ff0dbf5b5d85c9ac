//! Compiles `proto/raceline/v1/raceline.proto` with the pure-Rust `protox` (no `protoc` needed),
//! writes the descriptor set to `OUT_DIR/raceline_descriptor.bin` (served by gRPC reflection)
//! and generates the prost messages and the tonic client/server from it.

use std::path::PathBuf;

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "proto/raceline/v1/raceline.proto";
    println!("cargo:rerun-if-changed={proto}");
    let fds = protox::compile([proto], ["proto"])?;
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out_dir.join("raceline_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .compile_fds(fds)?;
    Ok(())
}
