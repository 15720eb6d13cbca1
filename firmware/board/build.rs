//! Puts `memory.x` where the linker looks for it.
//!
//! cortex-m-rt's `link.x` does `INCLUDE memory.x`; the linker searches its library path, so the
//! file is copied into `OUT_DIR` and that directory is added to the path. (stm32f4xx-hal ships a
//! `memory.x` for a 128 KiB / 32 KiB part, but it does not export it, and it is too small for
//! the F446RE anyway.)

use std::{env, fs, path::PathBuf};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = PathBuf::from(env::var_os("OUT_DIR").ok_or("OUT_DIR is not set")?);
    fs::write(out.join("memory.x"), include_bytes!("memory.x"))?;
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-changed=memory.x");
    println!("cargo:rerun-if-changed=build.rs");
    Ok(())
}
