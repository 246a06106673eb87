//! The command line, the top layer: what the four binaries (`anpid`, `anpid-plant`,
//! `anpid-controller`, `anpid-logger`) share — the configuration and process options, the
//! checks of the files a command names, how an error becomes one line and an exit code, and the
//! bodies of the three process commands. It may use every layer below.
//!
//! Nothing here writes to the terminal by itself: every line goes to a writer the binary hands
//! in. This is the one layer that uses `anyhow`: a command's error gathers context on its way
//! to the one line printed for it, and the exit code is read from its chain of typed causes.

pub mod args;
pub mod deploy;
pub mod exit;
pub mod files;
pub mod processes;

pub use args::{ConfigArgs, LoopFlags, ModeArg, PlantArgs, ProcessArgs};
pub use deploy::{GateArgs, GateOutputs, LoadArgs};
pub use exit::{
    EXIT_BAD_INPUT, EXIT_FAILURE, exit_code, is_bad_input, report_error, success_if, value_refused,
};
pub use files::{
    BadInput, LaunchRefusal, check_distinct_files, check_input_file, check_output_dir,
    check_output_file,
};
