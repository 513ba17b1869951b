// Compiles the public contract. No system protoc exists here, so point prost at the vendored binary
// through its config (not through PROTOC at run time).
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    let mut config = tonic_prost_build::Config::new();
    config.protoc_executable(protoc_bin_vendored::protoc_bin_path()?);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("skupatch_descriptor.bin"))
        .compile_with_config(config, &["proto/skupatch/v1/skupatch.proto"], &["proto"])?;
    println!("cargo:rerun-if-changed=proto");
    Ok(())
}
