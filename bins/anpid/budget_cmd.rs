//! `anpid budget`: the latency budget and the cliff of each controller (see
//! `anpid::analysis::budget`): the arguments into a [`BudgetRequest`], its report printed.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::Context;

use anpid::analysis::budget::{self, BudgetRequest, Sweep};
use anpid::analysis::budget_input as input;
use anpid::analysis::budget_report::{self, BudgetJson};
use anpid::analysis::frontier::{self, FrontierRequest};
use anpid::analysis::frontier_report::{self, FrontierJson};
use anpid::cli::{BadInput, check_input_file};
use anpid::config::{Config, LatePolicy, TABLE1_SCENARIOS};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Late {
    Apply,
    Discard,
}

#[derive(Debug, clap::Args)]
pub struct BudgetArgs {
    /// TOML configuration file [default: the built-in config/default.toml].
    #[arg(long, short = 'c', value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Controllers, comma-separated (cpid, apid, anpid, ct, anpid_ff, anpid_plus,
    /// anpid_link), or all [default: all, the seven]. Needed, even as `all`, with a --trace of an external
    /// controller's run.
    #[arg(long, value_name = "K[,K...]|all")]
    pub controller: Option<String>,
    /// Override any configuration key, e.g. --set run.duration_s=10 (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    pub overrides: Vec<String>,
    /// What happens to a late torque: apply (transport delay: it acts from its arrival) or
    /// discard (counted and dropped). Overrides loop.late.
    #[arg(long, value_enum, default_value = "apply")]
    pub late: Late,
    /// Fixed latencies to sweep, µs [default: 0,500,1000,2000,4000,8000,16000,32000].
    #[arg(
        long,
        value_name = "US,US,...",
        value_delimiter = ',',
        value_parser = input::fixed_item_us,
        conflicts_with = "trace",
        allow_hyphen_values = true
    )]
    pub fixed: Option<Vec<f64>>,
    /// Sweep scales of this recorded run's arrival offsets instead (an `anpid run` log).
    #[arg(long, value_name = "LOG")]
    pub trace: Option<PathBuf>,
    /// Scales of the trace [default: 0,1,2,4,8,16,32,64,128].
    #[arg(
        long,
        value_name = "S,S,...",
        value_delimiter = ',',
        value_parser = input::scale_item,
        requires = "trace",
        allow_hyphen_values = true
    )]
    pub scale: Option<Vec<f64>>,
    /// Relative degradation allowed: every tracking metric within (1 + tolerance) × its
    /// zero-latency value.
    #[arg(long, value_name = "FRACTION", default_value = "0.1")]
    pub tolerance: String,
    /// Bisect the budget and the cliff down to this, µs (with --trace: of the scaled p99.9).
    #[arg(long, value_name = "US", default_value = "100")]
    pub resolution: String,
    /// Threads to run points on [default: the cores available].
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Print the result as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Draw budget.png (tracking RMS against latency) into this directory; with --frontier,
    /// frontier.png (accuracy against latency margin).
    #[arg(long, value_name = "DIR")]
    pub plot: Option<PathBuf>,
    /// The accuracy–latency frontier: per controller, Table 1 at zero latency (cells below the
    /// paper's anPID, worst ratio to it) and the budget on each of Table 1's four scenarios,
    /// in one table.
    #[arg(long, conflicts_with_all = ["config", "trace"])]
    pub frontier: bool,
}

/// The question, its values checked in the order the errors have always come in.
fn request(args: &BudgetArgs) -> anyhow::Result<BudgetRequest> {
    let late = late_policy(args.late);
    input::check_overrides(&args.overrides)?;
    input::check_mode(&Config::load(args.config.as_deref(), &args.overrides)?)?;
    let mut overrides = args.overrides.clone();
    overrides.push(input::late_override(late));
    let config = Config::load(args.config.as_deref(), &overrides)?;
    input::check_window(&config)?;
    check_plot_dir(args.plot.as_deref())?;
    let tolerance = input::tolerance(&args.tolerance)?;
    let resolution_us = input::resolution_us(&args.resolution)?;
    let sweep = match &args.trace {
        Some(path) => {
            check_input_file(path, "trace log")?;
            crate::log_input::check_trace_controller(
                path,
                "`budget --trace`",
                args.controller.is_some(),
                "give --controller K[,K...] (or all) to run built-in controllers on that run's timing anyway",
            )?;
            Sweep::Trace {
                trace: Arc::new(input::load_trace(path)?),
                scales: input::scales(args.scale.as_deref())?,
            }
        }
        None => Sweep::Fixed(input::fixed_us(args.fixed.as_deref())?),
    };
    let threads = input::threads(args.threads)?;
    Ok(BudgetRequest {
        config,
        controllers: input::controllers(args.controller.as_deref().unwrap_or("all"))?,
        sweep,
        tolerance,
        resolution_us,
        threads,
    })
}

/// The frontier question: the budget's arguments but the scenario, checked in the same order.
fn frontier_request(args: &BudgetArgs) -> anyhow::Result<FrontierRequest> {
    input::check_overrides(&args.overrides)?;
    let mut overrides = args.overrides.clone();
    overrides.push(input::late_override(late_policy(args.late)));
    // The scenarios as the frontier loads them, their errors the configuration's own (exit 2).
    for scenario in TABLE1_SCENARIOS {
        input::check_mode(&Config::builtin_with(scenario, &args.overrides)?)?;
        input::check_window(&Config::builtin_with(scenario, &overrides)?)?;
    }
    check_plot_dir(args.plot.as_deref())?;
    Ok(FrontierRequest {
        controllers: input::controllers(args.controller.as_deref().unwrap_or("all"))?,
        overrides,
        sweep_us: input::fixed_us(args.fixed.as_deref())?,
        tolerance: input::tolerance(&args.tolerance)?,
        resolution_us: input::resolution_us(&args.resolution)?,
        threads: input::threads(args.threads)?,
    })
}

fn run_frontier(args: &BudgetArgs) -> anyhow::Result<ExitCode> {
    let request = frontier_request(args)?;
    let report = frontier::run(&request)?;
    if args.json {
        let json = FrontierJson::new(&report, &request);
        println!("{}", serde_json::to_string_pretty(&json)?);
    } else {
        print!("{}", frontier_report::text(&report));
    }
    if let Some(dir) = &args.plot {
        let path = anpid::tools::frontier_plot::write(&report, dir)
            .with_context(|| format!("cannot plot into {}", dir.display()))?;
        eprintln!("wrote {}", path.display());
    }
    Ok(ExitCode::SUCCESS)
}

fn late_policy(late: Late) -> LatePolicy {
    match late {
        Late::Apply => LatePolicy::Apply,
        Late::Discard => LatePolicy::Discard,
    }
}

/// `--plot DIR` must be a directory, or not exist yet.
fn check_plot_dir(dir: Option<&std::path::Path>) -> anyhow::Result<()> {
    if let Some(dir) = dir.filter(|d| d.exists() && !d.is_dir()) {
        return Err(BadInput(format!(
            "--plot {}: not a directory (the plot is written into a directory)",
            dir.display()
        ))
        .into());
    }
    Ok(())
}

pub fn run(args: &BudgetArgs) -> anyhow::Result<ExitCode> {
    if args.frontier {
        return run_frontier(args);
    }
    let request = request(args)?;
    let report = budget::run(&request)?;
    // The answer first: a plot that cannot be written then loses nothing of the sweep.
    if args.json {
        let json = BudgetJson::new(&report, &request.config);
        println!("{}", serde_json::to_string_pretty(&json)?);
    } else {
        let trace = args.trace.as_deref();
        print!("{}", budget_report::text(&report, &request.config, trace));
    }
    if let Some(dir) = &args.plot {
        let path = anpid::tools::budget_plot::write(&report, dir)
            .with_context(|| format!("cannot plot into {}", dir.display()))?;
        eprintln!("wrote {}", path.display());
    }
    Ok(ExitCode::SUCCESS)
}
