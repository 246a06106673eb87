//! `anpid`: the command-line front end. Subcommands wire the library to files and terminals;
//! none of them holds control logic.

mod baseline_cmd;
mod budget_cmd;
mod clean_cmd;
mod contract_cmd;

mod deploy;
mod log_input;
mod plot;
mod recover_cmd;
mod remote_cmd;
mod replay_cmd;
mod report_cmd;
mod run_cmd;
mod sim_cmd;
mod table1_cmd;
mod tune_cmd;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

use anpid::cli::{self, PlantArgs, ProcessArgs, processes};
use anpid::platform::signals;

#[derive(Debug, Parser)]
#[command(
    name = "anpid",
    version,
    about = "Real-time control-loop testbed for the neural flexible PID (Nguyet & Ba)"
)]
struct Cli {
    /// Without a subcommand: `run` on the built-in config/default.toml (the main job).
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run one scenario in-process, as fast as the CPU allows.
    Sim(sim_cmd::SimArgs),
    /// Reproduce the paper's Table 1: 4 scenarios x 3 controllers.
    Table1(table1_cmd::Table1Args),
    /// Check a logged run bit for bit against this build (--resim: the whole loop), or re-run it
    /// with changes (--what-if).
    Replay(replay_cmd::ReplayArgs),
    /// Tracking, lost records, deadline misses and latency of a logged run.
    Report(report_cmd::ReportArgs),
    /// Salvage an MCAP log whose writer was killed.
    Recover(recover_cmd::RecoverArgs),
    /// Run the loop as three processes (plant, controller, logger) over iceoryx2.
    Run(run_cmd::RunArgs),
    /// Measure the machine's floor: timer wake lateness and raw iceoryx2 ping-pong.
    Baseline(baseline_cmd::BaselineArgs),
    /// Try the CPU placements and wait strategies this machine allows at a rate, rank them by
    /// measured runs, and write the best as a configuration.
    Tune(tune_cmd::TuneArgs),
    /// The controller contract of this build: services, message layouts, layout hashes.
    Contract(contract_cmd::ContractArgs),

    /// How much latency each controller tolerates (within a tolerance) and where it diverges.
    Budget(budget_cmd::BudgetArgs),
    /// Remove the shared memory of your runs whose processes are all dead.
    Clean(clean_cmd::CleanArgs),
    /// On the target computer: wait for runs (`anpid run --controller-at`) and serve each with
    /// the controller, one at a time, until stopped.
    ControllerHost(remote_cmd::ControllerHostArgs),
    /// The workstation's end of a remote run (`anpid run --controller-at` starts it).
    #[command(hide = true)]
    LinkWorkstation(remote_cmd::LinkWorkstationArgs),
    /// The plant process (as `anpid-plant`); `anpid run` starts it this way.
    #[command(hide = true)]
    Plant(PlantArgs),
    /// The controller process (as `anpid-controller`).
    #[command(hide = true)]
    Controller(ProcessArgs),
    /// The logger process (as `anpid-logger`).
    #[command(hide = true)]
    Logger(ProcessArgs),
}

fn main() -> ExitCode {
    signals::default_sigpipe();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        // A list item a typed value parser refused is one sentence and exit code 2, as the
        // command's other bad input; the rest is clap's (usage, help, version).
        Err(error) => match cli::value_refused(&error) {
            Some(refusal) => return cli::report_error("anpid", &refusal, &mut std::io::stderr()),
            None => error.exit(),
        },
    };
    let command = cli
        .command
        .unwrap_or_else(|| match Cli::parse_from(["anpid", "run"]).command {
            Some(run) => run,
            None => unreachable!("`anpid run` parses to the run command"),
        });
    let (mut out, mut err) = (std::io::stdout(), std::io::stderr());
    let console = |out, err| processes::Console { out, err };
    let result = match command {
        Command::Sim(args) => sim_cmd::run(&args),
        Command::Table1(args) => table1_cmd::run(&args),
        Command::Replay(args) => replay_cmd::run(&args),
        Command::Report(args) => report_cmd::run(&args),
        Command::Recover(args) => recover_cmd::run(&args),
        Command::Run(args) => run_cmd::run(&args),
        Command::Baseline(args) => baseline_cmd::run(&args),
        Command::Tune(args) => tune_cmd::run(&args),
        Command::Clean(args) => clean_cmd::run(&args),
        Command::ControllerHost(args) => remote_cmd::controller_host(&args),
        Command::LinkWorkstation(args) => remote_cmd::link_workstation(&args),
        Command::Contract(args) => contract_cmd::run(&args),
        Command::Budget(args) => budget_cmd::run(&args),
        Command::Plant(args) => processes::plant(&args, &mut console(&mut out, &mut err)),
        Command::Controller(args) => processes::controller(&args, &mut console(&mut out, &mut err)),
        Command::Logger(args) => processes::logger(&args, &mut console(&mut out, &mut err)),
    };
    cli::exit_code("anpid", result, &mut err)
}
