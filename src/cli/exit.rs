//! How a command's end becomes its exit code: 0 on success, 1 for a run that started and
//! failed, 2 for input rejected before anything ran (the classification the README documents),
//! and the one line an error is printed as.

use std::io::Write;
use std::process::ExitCode;

use crate::analysis::budget_input::BudgetInputError;
use crate::config::ConfigError;
use crate::model::errors::{error_chain_sentence, error_sentence};

use super::files::BadInput;

/// Exit code for a configuration or command-line value that was rejected before anything ran.
pub const EXIT_BAD_INPUT: u8 = crate::analysis::run_report::exit_code::BAD_INPUT;
/// Exit code for a run that started and failed.
pub const EXIT_FAILURE: u8 = crate::analysis::run_report::exit_code::FAILED;

/// Exit code 0 when `ok`, else 1: a command that ran to its end and found what fails.
pub fn success_if(ok: bool) -> ExitCode {
    if ok {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(EXIT_FAILURE)
    }
}

/// Whether the error rejects the input (exit code 2) rather than reporting a failed run.
pub fn is_bad_input(error: &anyhow::Error) -> bool {
    error.chain().any(|cause| {
        cause.downcast_ref::<ConfigError>().is_some()
            || cause.downcast_ref::<BadInput>().is_some()
            || cause
                .downcast_ref::<super::files::LaunchRefusal>()
                .is_some()
            || cause
                .downcast_ref::<crate::analysis::budget_input::BudgetInputError>()
                .is_some()
            || cause
                .downcast_ref::<crate::tools::tune::TuneInputError>()
                .is_some()
            || cause.downcast_ref::<crate::ipc::BadRunIdError>().is_some()
            || cause
                .downcast_ref::<crate::process::baseline::BaselineInputError>()
                .is_some()
            || cause
                .downcast_ref::<crate::analysis::replay_report::WhatIfWindowError>()
                .is_some()
            || cause
                .downcast_ref::<crate::analysis::sim_run::SimFilesError>()
                .is_some_and(crate::analysis::sim_run::SimFilesError::is_bad_input)
            || cause
                .downcast_ref::<crate::process::baseline::BaselineError>()
                .is_some_and(crate::process::baseline::BaselineError::is_bad_input)
            || cause
                .downcast_ref::<crate::analysis::gate::GateFileError>()
                .is_some()
            || cause
                .downcast_ref::<crate::platform::load::LoadError>()
                .is_some_and(crate::platform::load::LoadError::is_bad_input)
    })
}

/// The bad input inside a command line clap refused: a value that one of the library's typed
/// value parsers refused (a [`BudgetInputError`], whose sentence names the flag and the value).
/// The binary reports it as every other bad input of the command ([`report_error`]: one line,
/// exit code 2), not in clap's frame ("invalid value 'x' for '--fixed <..>'" and a usage tip).
/// `None` for everything else clap refuses or answers (usage, help, version), which clap reports
/// itself (`clap::Error::exit`).
pub fn value_refused(error: &clap::Error) -> Option<anyhow::Error> {
    if error.kind() != clap::error::ErrorKind::ValueValidation {
        return None;
    }
    let refusal = std::error::Error::source(error)?.downcast_ref::<BudgetInputError>()?;
    Some(anyhow::Error::new(BadInput(error_chain_sentence(refusal))))
}

/// Writes an error with its causes as one line to `err` and picks the exit code: 2 when the
/// input was rejected.
pub fn report_error(program: &str, error: &anyhow::Error, err: &mut dyn Write) -> ExitCode {
    // Best effort: the reader of stderr may be gone; the exit code still tells.
    let _ = writeln!(err, "{program}: error: {}", error_sentence(error.chain()));
    ExitCode::from(if is_bad_input(error) {
        EXIT_BAD_INPUT
    } else {
        EXIT_FAILURE
    })
}

/// The exit code of a binary's body: its own on success, else the error written to `err` by
/// [`report_error`].
pub fn exit_code(program: &str, result: anyhow::Result<ExitCode>, err: &mut dyn Write) -> ExitCode {
    result.unwrap_or_else(|error| report_error(program, &error, err))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::process::ProcessOptions;

    fn root() -> std::io::Error {
        std::io::Error::from_raw_os_error(21)
    }

    #[test]
    fn an_anyhow_chain_is_one_line() {
        let error = anyhow::Error::new(root()).context("while replaying");
        assert_eq!(
            error_sentence(error.chain()),
            format!("while replaying: {}", root())
        );
        let multi_line = anyhow::anyhow!("first line\n  second line\n");
        assert_eq!(error_sentence(multi_line.chain()), "first line second line");
    }

    #[test]
    fn input_errors_exit_2_and_run_errors_1() {
        let config = Config::from_text("x.toml", "", &["arm.l1=-1".into()]).unwrap_err();
        assert!(is_bad_input(&anyhow::Error::new(config).context("loading")));
        assert!(is_bad_input(&anyhow::Error::new(BadInput("--rate".into()))));
        let run_id = ProcessOptions {
            run_id: "a/b".into(),
            ..ProcessOptions::default()
        };
        assert!(is_bad_input(&anyhow::Error::new(
            run_id.names().unwrap_err()
        )));
        assert!(!is_bad_input(&anyhow::Error::new(root())));
    }

    #[test]
    fn a_value_a_typed_parser_refused_is_one_line_of_bad_input() {
        use clap::Parser as _;
        #[derive(Debug, clap::Parser)]
        struct Cli {
            #[arg(long, value_delimiter = ',', allow_hyphen_values = true,
                  value_parser = crate::analysis::budget_input::fixed_item_us)]
            fixed: Vec<f64>,
            #[arg(long)]
            threads: Option<usize>,
        }
        let parsed = Cli::try_parse_from(["b", "--fixed", "0, 5"]).expect("two numbers");
        assert_eq!(parsed.fixed, vec![0.0, 5.0]);
        let refused = |args: &[&str]| {
            let error = Cli::try_parse_from(args).expect_err("refused");
            value_refused(&error).map(|refusal| {
                let mut err = Vec::new();
                let code = report_error("anpid", &refusal, &mut err);
                (String::from_utf8(err).unwrap(), code)
            })
        };
        let (text, code) = refused(&["b", "--fixed", "0,abc"]).expect("ours");
        assert_eq!(text, "anpid: error: --fixed: `abc` is not a number\n");
        assert_eq!(code, ExitCode::from(EXIT_BAD_INPUT));
        let (text, _) = refused(&["b", "--fixed", "-1,abc"]).expect("ours");
        assert_eq!(
            text,
            "anpid: error: --fixed: -1 is outside [0, 1000000000]\n"
        );
        // clap's own refusals stay clap's.
        assert!(refused(&["b", "--threads", "x"]).is_none());
        assert!(refused(&["b", "--bogus"]).is_none());
        assert!(refused(&["b", "--help"]).is_none());
    }
}
