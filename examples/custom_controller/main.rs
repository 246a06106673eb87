//! Your own controller in the loop, through the library:
//!
//! ```text
//! cargo run --release --example custom_controller -- sim [SCENARIO] [--set KEY=VALUE]...
//! cargo run --release --example custom_controller -- table [--set KEY=VALUE]...
//! cargo run --release --example custom_controller -- budget [SCENARIO] [--set KEY=VALUE]...
//! cargo run --release --example custom_controller -- serve --run-id ID [--config F] [--set K=V]...
//! ```
//!
//! `serve` is the controller process of a three-process run, in place of `anpid-controller`:
//! start `anpid-plant` and `anpid-logger` with the same `--run-id`, or give the command to
//! `anpid run --controller-cmd` (it appends `--run-id ID --config FILE …`).
//!
//! The controller lives in its own file (`jacobian_transpose_pid.rs`) and implements
//! [`anpid::model::control::Controller`]; the library does the wiring: the plant, the noise, the
//! reference, the metrics, the table.

mod jacobian_transpose_pid;

use anpid::analysis::budget;
use anpid::analysis::table1::{Comparison, Contender};
use anpid::config::Config;
use anpid::model::control::ControllerKind;
use anpid::process::ProcessOptions;
use anpid::process::controller::serve_process;
use anpid::sim;
use jacobian_transpose_pid::JacobianTransposePid;

const USAGE: &str = "usage: custom_controller sim [SCENARIO] [--set KEY=VALUE]... | \
                     table [--set KEY=VALUE]... | budget [SCENARIO] [--set KEY=VALUE]... | serve --run-id ID [--config F] [--set K=V]... [--out DIR]";

/// The subcommand, an optional scenario and the `--set` overrides.
fn parse(args: &[String]) -> Result<(String, Option<String>, Vec<String>), String> {
    let mut args = args.iter();
    let command = args.next().ok_or(USAGE)?.clone();
    let (mut scenario, mut overrides) = (None, Vec::new());
    while let Some(arg) = args.next() {
        match arg.as_str() {
            "--set" => overrides.push(args.next().ok_or("--set needs KEY=VALUE")?.clone()),
            other if scenario.is_none() && !other.starts_with('-') => {
                scenario = Some(other.to_owned())
            }
            other => return Err(format!("unexpected argument `{other}`; {USAGE}")),
        }
    }
    Ok((command, scenario, overrides))
}

fn main() -> Result<std::process::ExitCode, Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.first().map(String::as_str) == Some("serve") {
        // The options of `anpid-controller` (those `anpid run --controller-cmd` appends); a
        // wrong one is bad input, exit code 2.
        let options = match ProcessOptions::from_args(&args[1..]) {
            Ok(options) => options,
            Err(error) => {
                eprintln!("custom_controller: error: {error}");
                return Ok(std::process::ExitCode::from(2));
            }
        };
        let run = serve_process(&options, |config| {
            Box::new(JacobianTransposePid::new(config))
        })?;
        let s = &run.summary;
        println!(
            "custom_controller: jt_pid processed {} states, {} skipped",
            s.cycles_processed, s.states_skipped
        );
        // The exit codes of anpid-controller: 1 on an error, 128 + the signal when one cut the
        // run short, else 0.
        let signal = anpid::platform::signals::termination_signal().filter(|_| s.interrupted);
        return Ok(match (&run.error, signal) {
            (Some(error), _) => {
                eprintln!(
                    "custom_controller: error: {}",
                    anpid::process::error_chain(error)
                );
                std::process::ExitCode::FAILURE
            }
            (None, Some(signal)) => std::process::ExitCode::from(
                anpid::platform::signals::interrupted_exit_code(signal),
            ),
            (None, None) => std::process::ExitCode::SUCCESS,
        });
    }
    let (command, scenario, overrides) = parse(&args)?;
    match command.as_str() {
        "sim" => {
            // One scenario, in-process, every torque on time.
            let scenario = scenario.unwrap_or_else(|| "case2_circle".into());
            let config = Config::builtin_with(&scenario, &overrides)?;
            let controller = JacobianTransposePid::new(&config);
            let outcome = sim::run_custom(&config, Box::new(controller))?;
            println!("{scenario} with jt_pid: {} cycles", outcome.cycles);
            if let Some(m) = outcome.tracking {
                println!(
                    "X MA {:.3e} RMS {:.3e}, Y MA {:.3e} RMS {:.3e} (m, metric window)",
                    m.x.ma, m.x.rms, m.y.ma, m.y.rms
                );
            }
        }
        "table" => {
            // Table 1's scenarios, yours beside the built-in controllers.
            let mut comparison = Comparison::of(
                [
                    ControllerKind::Cpid,
                    ControllerKind::Apid,
                    ControllerKind::Anpid,
                    ControllerKind::Ct,
                    ControllerKind::AnpidFf,
                    ControllerKind::AnpidPlus,
                ]
                .map(Contender::from),
            )
            .with(Contender::custom("jt_pid", JacobianTransposePid::new));
            comparison.overrides = overrides;
            print!("{}", comparison.run()?.render());
        }
        "budget" => {
            // The latency budget (anpid budget's default sweep, late torques applied), yours
            // beside anPID.
            let scenario = scenario.unwrap_or_else(|| "case2_circle".into());
            let mut overrides = overrides;
            overrides.extend(["loop.mode=deadline".into(), "loop.late=apply".into()]);
            let config = Config::builtin_with(&scenario, &overrides)?;
            let request = budget::BudgetRequest {
                config,
                controllers: vec![
                    Contender::from(ControllerKind::Anpid),
                    Contender::custom("jt_pid", JacobianTransposePid::new),
                ],
                sweep: budget::Sweep::Fixed(budget::DEFAULT_SWEEP_US.to_vec()),
                tolerance: 0.1,
                resolution_us: 100.0,
                threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            };
            let report = budget::run(&request)?;
            println!("{scenario}, late torques applied, tolerance 10 %:");
            for c in &report.controllers {
                let ms =
                    |us: Option<f64>| us.map_or("—".to_owned(), |us| format!("{} ms", us / 1e3));
                println!(
                    "  {}: within 10 % up to {}, diverges at {}",
                    c.contender.name(),
                    ms(c.budget),
                    ms(c.cliff)
                );
            }
        }
        _ => return Err(USAGE.into()),
    }
    Ok(std::process::ExitCode::SUCCESS)
}
