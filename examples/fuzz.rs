//! Fuzzes the log reader, `recover`, the config loader and `--set` (issue 8), on stable Rust:
//!
//! ```text
//! cargo run --release --example fuzz -- [--inputs 1000000] [--seed 1] [--target recover]
//! cargo run --release --example fuzz -- --target recover --replay target/fuzz-crashes/recover/X.bin
//! ```
//!
//! Exits 1 when any input panicked or broke an invariant (the inputs are saved under
//! `--crash-dir`); aborts, naming the saved input, when one runs over `--time-limit-ms` of
//! CPU time or `--wall-limit-ms` of wall time.

#[path = "../fuzz/harness.rs"]
mod harness;
#[path = "../fuzz/targets.rs"]
mod targets;

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;

#[derive(Debug, Parser)]
struct Args {
    /// Inputs per target (the seeds first, then mutations).
    #[arg(long, default_value_t = 1_000_000)]
    inputs: u64,
    /// Campaign seed: the same seed runs the same inputs.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Targets to run (read_log, recover, config, set); all by default.
    #[arg(long)]
    target: Vec<String>,
    /// An input using more CPU time than this is a hang.
    #[arg(long, default_value_t = 2_000)]
    time_limit_ms: u64,
    /// An input taking more wall time than this is a (blocked) hang.
    #[arg(long, default_value_t = 120_000)]
    wall_limit_ms: u64,
    /// Where failing inputs go (one directory per target).
    #[arg(long, default_value = "target/fuzz-crashes")]
    crash_dir: PathBuf,
    /// Run this one saved input through the target(s) instead, panics unhidden.
    #[arg(long, value_name = "FILE")]
    replay: Option<PathBuf>,
}

fn main() -> anyhow::Result<ExitCode> {
    let args = Args::parse();
    let mut all = targets::all();
    // Only by name: checks that the watchdog catches a spinning input (the run must abort).
    all.push(harness::Target {
        name: "watchdog-self-test",
        seeds: vec![Vec::new()],
        dictionary: Vec::new(),
        run: |_| loop {
            std::hint::black_box(0u64);
        },
    });
    let targets: Vec<_> = all
        .into_iter()
        .filter(|t| t.name != "watchdog-self-test" || args.target.iter().any(|n| n == t.name))
        .filter(|t| args.target.is_empty() || args.target.iter().any(|n| n == t.name))
        .collect();
    anyhow::ensure!(!targets.is_empty(), "no target named {:?}", args.target);
    if let Some(path) = &args.replay {
        let input = std::fs::read(path)?;
        for target in &targets {
            match harness::replay(target, &input) {
                Ok(()) => println!("{}: ok", target.name),
                Err(invariant) => println!("{}: broken invariant: {invariant}", target.name),
            }
        }
        return Ok(ExitCode::SUCCESS);
    }
    let campaign = harness::Campaign {
        seed: args.seed,
        inputs: args.inputs,
        time_limit: Duration::from_millis(args.time_limit_ms),
        wall_limit: Duration::from_millis(args.wall_limit_ms),
        crash_dir: args.crash_dir.clone(),
        max_saved: 20,
    };
    let mut failed = false;
    for target in &targets {
        let outcome = harness::fuzz(target, &campaign);
        println!(
            "{}: {} inputs ({} seeds, mean {:.0} B) in {:.1} s = {:.0} inputs/s; {} panics, {} \
             broken invariants, 0 hangs (limits {} ms CPU, {} ms wall); slowest input {:.1} ms \
             wall",
            outcome.target,
            outcome.inputs,
            target.seeds.len(),
            outcome.total_input_bytes as f64 / outcome.inputs.max(1) as f64,
            outcome.wall.as_secs_f64(),
            outcome.inputs_per_second(),
            outcome.panics,
            outcome.broken_invariants,
            args.time_limit_ms,
            args.wall_limit_ms,
            outcome.slowest.as_secs_f64() * 1e3,
        );
        for path in &outcome.saved {
            println!("  saved {}", path.display());
        }
        failed |= outcome.failures() > 0;
    }
    Ok(if failed {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}
