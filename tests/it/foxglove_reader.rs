//! Opens a log with Foxglove's own MCAP reader library: `@mcap/core`'s `McapIndexedReader`
//! (what the Foxglove app uses to open a local file), decoding every channel — the
//! `foxglove.SceneUpdate` arm drawing included — with protobufjs from the stored schemas.
//!
//! Needs `npm ci` in `tests/foxglove` (`.ci/run` does it). Without it the test fails under CI
//! (`CI` set) and is skipped, loudly, elsewhere.

use crate::common;

use std::path::Path;
use std::process::Command;

use serde_json::Value;

#[test]
fn foxglove_reader_opens_and_decodes_every_channel() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/foxglove");
    if !dir.join("node_modules/@mcap/core").exists() {
        assert!(
            std::env::var_os("CI").is_none(),
            "run `npm ci` in {} first",
            dir.display()
        );
        eprintln!("SKIPPED: run `npm ci` in {} for this test", dir.display());
        return;
    }
    let log = common::scratch_root().join("foxglove.mcap");
    let sim = Command::new(env!("CARGO_BIN_EXE_anpid"))
        .args(["sim", "--set", "run.duration_s=2", "--mcap"])
        .arg(&log)
        .output()
        .expect("anpid starts");
    assert!(
        sim.status.success(),
        "{}",
        String::from_utf8_lossy(&sim.stderr)
    );
    let read = Command::new("node")
        .arg(dir.join("read.js"))
        .arg(&log)
        .output()
        .expect("node starts");
    assert!(
        read.status.success(),
        "the Foxglove reader failed: {}",
        String::from_utf8_lossy(&read.stderr)
    );
    let result: Value = serde_json::from_slice(&read.stdout).expect("read.js prints JSON");
    for topic in ["/plant/state", "/controller/command", "/cycle/timing"] {
        assert_eq!(result["counts"][topic], 2001, "{topic}: {result}");
    }
    // 2 s at the default 50 Hz drawing rate.
    assert_eq!(result["counts"]["/arm/scene"], 101, "{result}");
    assert_eq!(result["sceneEntity"], "arm");
    assert!(
        result["metadata"]
            .as_array()
            .unwrap()
            .contains(&Value::from("config"))
    );
    std::fs::remove_file(&log).ok();
}
