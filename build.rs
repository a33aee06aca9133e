use std::process::Command;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("farsight_descriptor.bin"))
        .compile_protos(&["proto/farsight/v1/perception.proto"], &["proto"])?;
    println!("cargo:rerun-if-changed=proto");
    git_commit();
    Ok(())
}

/// `FARSIGHT_GIT_COMMIT`: the commit this is built from (`farsight doctor`, `/healthz?verbose`),
/// `unknown` outside a git checkout. Rebuilt when HEAD or the branch it names moves.
fn git_commit() {
    let git = |args: &[&str]| {
        Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
            .filter(|s| !s.is_empty())
    };
    let commit = git(&["rev-parse", "--short=12", "HEAD"]).unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=FARSIGHT_GIT_COMMIT={commit}");
    // Only files that exist: a missing one would rerun this script (and rebuild) every time.
    let watch = |name: &str| {
        if let Some(p) = git(&["rev-parse", "--path-format=absolute", "--git-path", name]) {
            if std::path::Path::new(&p).is_file() {
                println!("cargo:rerun-if-changed={p}");
            }
        }
    };
    watch("HEAD");
    if let Some(branch) = git(&["symbolic-ref", "-q", "HEAD"]) {
        watch(&branch);
        watch("packed-refs");
    }
}
