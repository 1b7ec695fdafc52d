//! Compiles proto/nscbf/*.proto (the schemas of the nscbf channels) with protox, in pure Rust: Rust types
//! through prost-build, and one FileDescriptorSet (imports included) that every nscbf channel stores as
//! its schema, so that Foxglove and any protobuf reader decode the file alone.

use std::path::PathBuf;

const PROTOS: [&str; 4] = [
    "nscbf/common.proto",
    "nscbf/NominalTelemetry.proto",
    "nscbf/SafetyTelemetry.proto",
    "nscbf/Truth.proto",
];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto");
    let fds = protox::compile(PROTOS, ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out.join("nscbf_descriptors.bin"),
        prost::Message::encode_to_vec(&fds),
    )?;
    prost_build::Config::new().compile_fds(fds)?;
    Ok(())
}
