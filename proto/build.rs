//! Compiles `psqd/v1/*.proto` with protox (pure Rust, no system `protoc`) and generates the
//! tonic/prost code plus the file descriptor set that server reflection serves.

use std::path::PathBuf;

const PROTOS: &[&str] = &[
    "psqd/v1/transport.proto",
    "psqd/v1/learner.proto",
    "psqd/v1/coordinator.proto",
    "psqd/v1/env.proto",
    "psqd/v1/policy.proto",
];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    for proto in PROTOS {
        println!("cargo:rerun-if-changed={proto}");
    }
    let fds = protox::compile(PROTOS, ["."])?;
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    let fds_path = out_dir.join("psqd_v1_descriptor.bin");
    std::fs::write(&fds_path, prost::Message::encode_to_vec(&fds))?;
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .bytes(".psqd.v1")
        .compile_fds(fds)?;
    Ok(())
}
