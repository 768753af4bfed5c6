//! Generates `dejavu.h` from this crate's sources with cbindgen into `OUT_DIR`;
//! `tests/header.rs` checks that `include/dejavu.h` equals it.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR")?);
    println!("cargo:rerun-if-changed=src");
    println!("cargo:rerun-if-changed=cbindgen.toml");
    let config = cbindgen::Config::from_file(dir.join("cbindgen.toml"))
        .map_err(|e| format!("clients/c/cbindgen.toml: {e}"))?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?).join("dejavu.h");
    cbindgen::Builder::new()
        .with_config(config)
        .with_src(dir.join("src/lib.rs"))
        .generate()
        .map_err(|e| format!("cbindgen over clients/c/src: {e}"))?
        .write_to_file(&out);
    Ok(())
}
