//! Generates the MuJoCo FFI from the installed 2.2.2 header, so that struct layouts (mjModel,
//! mjData) are the library's own, and links `libmujoco.so`.
use std::env;
use std::path::PathBuf;

const INSTALL_HINT: &str = "install Debian's MuJoCo 2.2 and libclang: \
     `sudo apt-get install libmujoco-dev libclang-dev` (or run `bash scripts/setup.sh`)";

fn main() {
    println!("cargo:rerun-if-env-changed=MUJOCO_INCLUDE_DIR");
    println!("cargo:rerun-if-env-changed=MUJOCO_LIB_DIR");
    let include = PathBuf::from(
        env::var("MUJOCO_INCLUDE_DIR").unwrap_or_else(|_| "/usr/include".to_string()),
    );
    let header = include.join("mujoco/mujoco.h");
    if !header.exists() {
        panic!(
            "MuJoCo header not found at {}: {INSTALL_HINT}",
            header.display()
        );
    }
    println!("cargo:rerun-if-changed={}", header.display());
    let lib_dir =
        env::var("MUJOCO_LIB_DIR").unwrap_or_else(|_| "/usr/lib/x86_64-linux-gnu".to_string());
    if !PathBuf::from(&lib_dir).join("libmujoco.so").exists() {
        panic!("libmujoco.so not found in {lib_dir}: {INSTALL_HINT}");
    }
    println!("cargo:rustc-link-search=native={lib_dir}");
    println!("cargo:rustc-link-lib=dylib=mujoco");

    let bindings = bindgen::Builder::default()
        .header(header.to_string_lossy())
        .clang_arg(format!("-I{}", include.display()))
        .allowlist_function("mj_(loadXML|deleteModel|makeData|deleteData|resetData|step|forward|rnePostConstraint|defaultVFS|makeEmptyFileVFS|deleteVFS|version|name2id)")
        .allowlist_type("mjModel|mjData|mjVFS")
        .allowlist_var("mjMAXVFS|mjMAXVFSNAME|mjVERSION_HEADER")
        .layout_tests(false)
        .derive_default(false)
        .generate()
        .unwrap_or_else(|e| panic!("bindgen failed on {}: {e}; {INSTALL_HINT}", header.display()));
    let out = PathBuf::from(env::var("OUT_DIR").unwrap()).join("mujoco_bindings.rs");
    bindings
        .write_to_file(&out)
        .expect("writing MuJoCo bindings");
}
