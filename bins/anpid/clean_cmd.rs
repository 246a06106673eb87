//! `anpid clean`: removes the shared memory and iceoryx2 files of this user's runs whose
//! processes are all dead, and lists what it removed. Live runs are never touched.

use std::process::ExitCode;

use anpid::ipc;

#[derive(Debug, clap::Args)]
pub struct CleanArgs {
    /// Print what was removed as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: &CleanArgs) -> anyhow::Result<ExitCode> {
    let report = ipc::remove_dead_runs()?;
    let incomplete =
        !report.failed.is_empty() || report.removed.iter().any(|run| !run.remaining.is_empty());
    if args.json {
        let mut json = serde_json::to_value(&report)?;
        json["failed"] = report
            .failed
            .iter()
            .map(|failure| {
                serde_json::json!({
                    "run_id": failure.run_id,
                    "error": chain(&failure.error),
                })
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&json)?);
    } else {
        println!("runtime directory: {}", report.runtime_dir.display());
        if report.removed.is_empty() {
            println!("no dead runs");
        }
        for run in &report.removed {
            println!(
                "removed run {} (domain {}): {} dead nodes, {} files ({} left by iceoryx2's cleanup), {} bytes",
                run.run_id, run.domain, run.dead_nodes, run.files, run.swept, run.bytes
            );
            for path in &run.remaining {
                println!("  could not remove {}", path.display());
            }
        }
        for run_id in &report.live {
            println!("kept live run {run_id}");
        }
        for failure in &report.failed {
            eprintln!(
                "anpid: error: run {}: {}",
                failure.run_id,
                chain(&failure.error)
            );
        }
    }
    Ok(if incomplete {
        ExitCode::from(anpid::cli::EXIT_FAILURE)
    } else {
        ExitCode::SUCCESS
    })
}

/// An error and its causes on one line, as the CLI prints errors.
fn chain(error: &dyn std::error::Error) -> String {
    let mut text = error.to_string();
    let mut cause = error.source();
    while let Some(next) = cause {
        text.push_str(": ");
        text.push_str(&next.to_string());
        cause = next.source();
    }
    text
}
