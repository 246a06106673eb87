//! Runs `tests/python/test_mcap_interop.py`: a log written by `anpid sim --mcap`, decoded by
//! the stock Python `mcap` + `mcap-protobuf-support` readers.
//!
//! The interpreter is `$ANPID_PYTHON` (`.ci/run` makes a venv with the pinned packages), else
//! `python3`. Without the packages the test fails under CI (`CI` set) and is skipped, loudly,
//! elsewhere.

use std::process::Command;

fn python() -> String {
    std::env::var("ANPID_PYTHON").unwrap_or_else(|_| "python3".to_owned())
}

#[test]
fn stock_python_readers_decode_the_log() {
    let python = python();
    let has_readers = Command::new(&python)
        .args(["-c", "import mcap, mcap_protobuf"])
        .status()
        .is_ok_and(|status| status.success());
    if !has_readers {
        assert!(
            std::env::var_os("CI").is_none(),
            "{python} lacks mcap/mcap-protobuf-support: install tests/python/requirements.txt"
        );
        eprintln!(
            "SKIPPED: {python} lacks the mcap readers (pip install -r tests/python/requirements.txt)"
        );
        return;
    }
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
