//! Compiles proto/*.proto with protox (pure Rust, no system protoc) into prost types, and
//! writes the self-contained FileDescriptorSet that every MCAP log stores as its schema.
//! Also records the git revision for the log's `build` metadata.

use std::path::PathBuf;
use std::process::Command;

const PROTO_FILES: [&str; 2] = ["anpid.proto", "foxglove/SceneUpdate.proto"];

fn main() {
    let out_dir = PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    println!("cargo:rerun-if-changed=proto");

    let mut compiler = protox::Compiler::new(["proto"]).expect("proto include path");
    // Imports included: the stored schema must decode without any other file (Foxglove, Python).
    compiler.include_imports(true).include_source_info(false);
    for file in PROTO_FILES {
        if let Err(error) = compiler.open_file(file) {
            panic!("cannot compile proto/{file}: {error:?}");
        }
    }
    std::fs::write(
        out_dir.join("anpid.fds.bin"),
        compiler.encode_file_descriptor_set(),
    )
    .expect("write the FileDescriptorSet");
    prost_build::Config::new()
        .compile_fds(compiler.file_descriptor_set())
        .expect("generate Rust types from the descriptors");

    let revision = Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()
        .filter(|output| output.status.success())
        .and_then(|output| String::from_utf8(output.stdout).ok())
        .map(|text| text.trim().to_owned())
        .unwrap_or_else(|| "unknown".to_owned());
    let dirty = Command::new("git")
        .args(["status", "--porcelain", "--untracked-files=no"])
        .output()
        .ok()
        .filter(|output| output.status.success())
        .is_some_and(|output| !output.stdout.is_empty());
    let revision = if dirty {
        format!("{revision}-dirty")
    } else {
        revision
    };
    println!("cargo:rustc-env=ANPID_GIT_REVISION={revision}");
    let profile = std::env::var("PROFILE").unwrap_or_else(|_| "unknown".to_owned());
    println!("cargo:rustc-env=ANPID_BUILD_PROFILE={profile}");
    // Re-run when HEAD moves, so the stored revision stays true.
    println!("cargo:rerun-if-changed=.git/HEAD");
    println!("cargo:rerun-if-changed=.git/index");
}
