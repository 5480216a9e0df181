//! Build script: bindgen over Debian's liblcm header, Rust message types generated from
//! `lcmtypes/*.lcm` (lcm-gen has no Rust back end), and the rpath to the project-local
//! libmujoco.so so that the binaries run without LD_LIBRARY_PATH.

#[path = "build_support/lcmgen/mod.rs"]
mod lcmgen;

use std::env;
use std::path::PathBuf;

fn main() {
    let out = PathBuf::from(env::var("OUT_DIR").expect("OUT_DIR"));
    let root = PathBuf::from(env::var("CARGO_MANIFEST_DIR").expect("CARGO_MANIFEST_DIR"));

    // LCM: bindgen over the C header; link -llcm directly (pkg-config lcm needs glib headers).
    let header = "/usr/include/lcm/lcm.h";
    println!("cargo:rerun-if-changed={header}");
    if !std::path::Path::new(header).exists() {
        panic!("{header} not found: run scripts/setup.sh (installs liblcm-dev)");
    }
    let bindings = bindgen::Builder::default()
        .header(header)
        .allowlist_function("lcm_.*")
        .allowlist_type("lcm_.*")
        .allowlist_var("LCM_.*")
        .generate()
        .unwrap_or_else(|e| panic!("bindgen over {header} failed: {e}"));
    bindings
        .write_to_file(out.join("lcm_ffi.rs"))
        .expect("write lcm_ffi.rs");
    println!("cargo:rustc-link-lib=lcm");

    // Message types.
    for (dir, file) in [("lcmtypes", "lcmtypes.rs"), ("tests/lcmtypes", "test_lcmtypes.rs")] {
        let src = root.join(dir);
        println!("cargo:rerun-if-changed={}", src.display());
        if let Err(e) = lcmgen::generate_dir(&src, &out.join(file)) {
            // A syntax error names the file, line and what was expected.
            eprintln!("error: {e}");
            panic!("LCM type generation failed: {e}");
        }
    }
    println!("cargo:rerun-if-changed=build_support");

    // MuJoCo: embed an rpath to the unpacked wheel's library.
    let mj = root.join(".deps/mujoco/lib");
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    let mj = env::var("MUJOCO_DYNAMIC_LINK_DIR")
        .map(PathBuf::from)
        .map(|p| if p.is_absolute() { p } else { root.join(p) })
        .unwrap_or(mj);
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", mj.display());
}
