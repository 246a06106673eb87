//! `anpid recover BROKEN OUT`: salvage a log whose writer was killed.

use std::path::PathBuf;
use std::process::ExitCode;

use anpid::cli::BadInput;
use anpid::log::{RecoverError, recover};

#[derive(Debug, clap::Args)]
pub struct RecoverArgs {
    /// The damaged or unfinished MCAP log.
    #[arg(value_name = "BROKEN")]
    pub broken: PathBuf,
    /// Where to write the recovered log.
    #[arg(value_name = "OUT")]
    pub out: PathBuf,
}

pub fn run(args: &RecoverArgs) -> anyhow::Result<ExitCode> {
    let report = recover(&args.broken, &args.out).map_err(|error| match error {
        RecoverError::Empty { .. } | RecoverError::NotMcap { .. } => {
            anyhow::Error::new(BadInput(error.to_string()))
        }
        other => anyhow::Error::new(other),
    })?;
    println!(
        "recovered {} messages, {} metadata records and {} attachments into {}",
        report.messages,
        report.metadata,
        report.attachments,
        args.out.display()
    );
    for (topic, count) in &report.messages_per_topic {
        println!("  {topic}: {count}");
    }
    match &report.lost_tail {
        Some(reason) => println!("the rest of {} was lost: {reason}", args.broken.display()),
        None => println!("nothing was lost"),
    }
    Ok(ExitCode::SUCCESS)
}
