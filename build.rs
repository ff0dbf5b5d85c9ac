//! With the `service` feature: compiles `proto/raceline/v1/raceline.proto` with the pure-Rust
//! `protox` (no `protoc` needed), writes the descriptor set to
//! `OUT_DIR/raceline_descriptor.bin` (served by gRPC reflection) and generates the prost
//! messages and the tonic client/server from it. Without it (the numerical core alone) there
//! is nothing to generate, and the codegen crates, optional build-dependencies of `service`,
//! are not even built.
//!
//! Cargo compiles this script with the package's features as `cfg`s (the same fact as
//! `CARGO_FEATURE_SERVICE` at run time); the `cfg` is what keeps the script compiling
//! without the codegen crates.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    #[cfg(feature = "service")]
    proto_codegen()?;
    #[cfg(not(feature = "service"))]
    println!("cargo:rerun-if-changed=build.rs");
    Ok(())
}

#[cfg(feature = "service")]
fn proto_codegen() -> Result<(), Box<dyn std::error::Error>> {
    use prost::Message;

    let proto = "proto/raceline/v1/raceline.proto";
    println!("cargo:rerun-if-changed={proto}");
    let fds = protox::compile([proto], ["proto"])?;
    let out_dir = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out_dir.join("raceline_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .compile_fds(fds)?;
    Ok(())
}
