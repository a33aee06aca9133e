fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("farsight_descriptor.bin"))
        .compile_protos(&["proto/farsight/v1/perception.proto"], &["proto"])?;
    println!("cargo:rerun-if-changed=proto");
    Ok(())
}
