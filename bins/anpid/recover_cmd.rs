//! `anpid recover BROKEN OUT`: salvage a damaged or unfinished log, and say what was lost.

use std::path::PathBuf;
use std::process::ExitCode;

use std::io::ErrorKind;

use anpid::analysis::json::to_sorted_json;
use anpid::cli::{BadInput, check_distinct_files, check_input_file, check_output_file};
use anpid::tools::recover::{RecoverError, recover};

#[derive(Debug, clap::Args)]
pub struct RecoverArgs {
    /// The damaged or unfinished MCAP log (never written to).
    #[arg(value_name = "BROKEN")]
    pub broken: PathBuf,
    /// Where to write the recovered log; replaced only once it is complete.
    #[arg(value_name = "OUT")]
    pub out: PathBuf,
    /// Print the report as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Exit 0 when nothing was lost, 1 when anything was (or may have been), 2 on unusable input.
pub fn run(args: &RecoverArgs) -> anyhow::Result<ExitCode> {
    // Before any work, as every command checks its files: BROKEN readable, OUT not BROKEN by
    // any path, OUT creatable in a directory that exists.
    check_input_file(&args.broken, "log")?;
    check_distinct_files(
        &[("the input", Some(&args.broken))],
        &[("the output", Some(&args.out))],
    )?;
    check_output_file(&args.out, "the output")?;
    let report = recover(&args.broken, &args.out).map_err(|error| match error {
        // The temporary file's name (tempfile adds it to the error) is of no use to the user.
        RecoverError::CreateTemporary { dir, source } => {
            let sentence = format!(
                "the output {}: cannot create a file in {}: {}",
                args.out.display(),
                dir.display(),
                source.kind()
            );
            if matches!(
                source.kind(),
                ErrorKind::PermissionDenied
                    | ErrorKind::ReadOnlyFilesystem
                    | ErrorKind::NotFound
                    | ErrorKind::NotADirectory
            ) {
                anyhow::Error::new(BadInput(sentence))
            } else {
                anyhow::anyhow!(sentence)
            }
        }
        error if error.is_bad_input() => anyhow::Error::new(BadInput(error.to_string())),
        error => anyhow::Error::new(error),
    })?;
    if args.json {
        println!("{}", to_sorted_json(&report.to_json(&args.out))?);
    } else {
        print!("{}", report.text(&args.broken, &args.out));
    }
    Ok(if report.is_complete() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}
