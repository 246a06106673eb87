//! `anpid table1`: the paper's Table 1, ours beside the paper's.

use std::process::ExitCode;
use std::time::Instant;

use serde_json::json;

use anpid::table1::Table1;

#[derive(Debug, clap::Args)]
pub struct Table1Args {
    /// Print {"cases": {...}} as JSON.
    #[arg(long)]
    pub json: bool,
    /// Worker threads [default: the number of CPUs].
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
}

pub fn run(args: &Table1Args) -> anyhow::Result<ExitCode> {
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let started = Instant::now();
    let table = Table1::compute(threads)?;
    let wall = started.elapsed().as_secs_f64();
    let violations = table.ranking_violations();
    let comparisons = table.comparisons();
    if args.json {
        let object = json!({
            "cases": table.cases,
            "ranking": {
                "holds": violations.is_empty(),
                "comparisons": comparisons,
                "violations": violations,
            },
            "wall_s": wall,
        });
        println!("{}", serde_json::to_string_pretty(&object)?);
    } else {
        println!("Table 1: MA / RMS in metres over 20-25 s (ours / paper)\n");
        print!("{}", table.render());
        println!();
        if violations.is_empty() {
            println!(
                "ranking anPID < aPID < cPID holds on all {comparisons} comparisons (every case, axis and metric)"
            );
        } else {
            println!(
                "ranking anPID < aPID < cPID FAILS on {} of {comparisons} comparisons:",
                violations.len()
            );
            for v in &violations {
                println!(
                    "  {} {}: {} {:.3e} is not below {} {:.3e}",
                    v.scenario, v.column, v.better, v.better_value, v.worse, v.worse_value
                );
            }
        }
        println!("12 simulations in {wall:.3} s wall on {threads} threads");
    }
    Ok(ExitCode::SUCCESS)
}
