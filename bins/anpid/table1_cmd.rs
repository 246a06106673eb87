//! `anpid table1`: the paper's Table 1, ours beside the paper's, optionally with more
//! controllers and with configuration changes applied to every scenario.

use std::process::ExitCode;
use std::time::Instant;

use serde_json::json;

use anpid::analysis::table1::{Comparison, Contender};
use anpid::cli::BadInput;
use anpid::model::control::ControllerKind;

#[derive(Debug, clap::Args)]
pub struct Table1Args {
    /// Print {"cases": {...}, "ranking": {...}} as JSON.
    #[arg(long)]
    pub json: bool,
    /// Worker threads [default: the number of CPUs].
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Controllers to run, comma-separated: cpid, apid, anpid, ct, anpid_ff, anpid_plus,
    /// anpid_link [default: cpid,apid,anpid]. The ranking check is about cpid, apid and anpid.
    #[arg(long, value_name = "LIST", value_delimiter = ',')]
    pub controllers: Vec<ControllerKind>,
    /// Override a key of every scenario's configuration, e.g. --set arm.m2=5.25 (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    pub overrides: Vec<String>,
}

pub fn run(args: &Table1Args) -> anyhow::Result<ExitCode> {
    let kinds = if args.controllers.is_empty() {
        ControllerKind::PAPER.to_vec()
    } else {
        args.controllers.clone()
    };
    for (index, kind) in kinds.iter().enumerate() {
        if kinds[..index].contains(kind) {
            return Err(BadInput(format!("--controllers: `{kind}` is listed twice")).into());
        }
    }
    if args.threads == Some(0) {
        return Err(BadInput("--threads: must be at least 1 (got 0)".into()).into());
    }
    let mut comparison = Comparison::of(kinds.into_iter().map(Contender::from));
    comparison.overrides = args.overrides.clone();
    if let Some(threads) = args.threads {
        comparison.threads = threads;
    }
    let threads = comparison.threads;
    let started = Instant::now();
    let table = comparison.run()?;
    let wall = started.elapsed().as_secs_f64();
    let violations = table.ranking_violations();
    let comparisons = table.comparisons();
    let checked = table.has_paper_rows();
    let holds = checked && violations.is_empty();
    if args.json {
        let object = json!({
            "cases": table.cases,
            "ranking": {
                "checked": checked,
                "holds": holds,
                "comparisons": comparisons,
                "violations": violations,
            },
            "overrides": args.overrides,
            "wall_s": wall,
        });
        println!("{}", serde_json::to_string_pretty(&object)?);
    } else {
        println!("Table 1: MA / RMS in metres over 20-25 s (ours / paper)");
        for assignment in &args.overrides {
            println!("  with --set {assignment} (every scenario)");
        }
        println!();
        print!("{}", table.render());
        println!();
        if !checked {
            println!("ranking anPID < aPID < cPID not checked: it needs cpid, apid and anpid");
        } else if violations.is_empty() {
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
        println!(
            "{} simulations in {wall:.3} s wall on {threads} threads",
            table.simulations()
        );
    }
    Ok(ExitCode::SUCCESS)
}
