//! Runs `tests/python/test_mcap_interop.py`: a log written by `anpid sim --mcap`, decoded by
//! the stock Python `mcap` + `mcap-protobuf-support` readers.
//!
//! The interpreter is `$ANPID_PYTHON` (`.ci/run` makes a venv with the pinned packages), else
//! `python3`. Without the packages the test fails under CI (`CI` set) and is skipped, loudly,
//! elsewhere.

use std::process::Command;

use crate::common;

#[test]
fn stock_python_readers_decode_the_log() {
    let Some(python) =
        common::python_with("mcap, mcap_protobuf", "-r tests/python/requirements.txt")
    else {
        return;
    };
    let output = Command::new(&python)
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/python/test_mcap_interop.py"
        ))
        .env("ANPID_BIN", env!("CARGO_BIN_EXE_anpid"))
        .output()
        .expect("python starts");
    assert!(
        output.status.success(),
        "python interop test failed:\n{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
}
