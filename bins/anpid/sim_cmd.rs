//! `anpid sim`: one scenario in-process.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use serde_json::json;

use anpid::cli::ConfigArgs;
use anpid::latency::{CycleStamps, LatencyHistograms};
use anpid::log::{LoggedCycle, McapLogWriter, RunMetadata, RunSummary};
use anpid::sim::{self, CycleRecord};

#[derive(Debug, clap::Args)]
pub struct SimArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Print the result as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Write the per-sample series (t, q, dq, x, x_d, e, tau, k0, u_NN) to this CSV file.
    #[arg(long, value_name = "FILE")]
    pub csv: Option<PathBuf>,
    /// Write every cycle to this MCAP log (zero timing stamps: the run reads no clock).
    #[arg(long, value_name = "FILE")]
    pub mcap: Option<PathBuf>,
}

const CSV_HEADER: &str = "cycle,t,q1,q2,dq1,dq2,x,y,x_d,y_d,e_x,e_y,tau1,tau2,tau_applied1,tau_applied2,k0_x,k0_y,u_nn_x,u_nn_y";

fn write_csv_row(out: &mut impl Write, record: &CycleRecord<'_>) -> std::io::Result<()> {
    let (s, o, a) = (record.sample, record.output, record.actuation);
    writeln!(
        out,
        "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
        s.cycle,
        s.t,
        s.q[0],
        s.q[1],
        s.dq[0],
        s.dq[1],
        o.x.x,
        o.x.y,
        o.x_d.x,
        o.x_d.y,
        o.e.x,
        o.e.y,
        a.tau[0],
        a.tau[1],
        a.applied[0],
        a.applied[1],
        o.k0.x,
        o.k0.y,
        o.u_nn.x,
        o.u_nn.y
    )
}

/// An in-process cycle as the log records it: every torque on time, no clock read.
pub fn logged_cycle(record: &CycleRecord<'_>) -> LoggedCycle {
    LoggedCycle {
        sample: *record.sample,
        actuation: *record.actuation,
        command: Some(*record.output),
        stamps: CycleStamps::default(),
        deadline_missed: false,
        late_discarded: 0,
    }
}

pub fn run(args: &SimArgs) -> anyhow::Result<ExitCode> {
    let config = args.config.load(&[])?;
    let mut csv = match &args.csv {
        Some(path) => {
            let file = File::create(path)
                .with_context(|| format!("cannot create CSV file {}", path.display()))?;
            let mut out = BufWriter::new(file);
            writeln!(out, "{CSV_HEADER}")?;
            Some(out)
        }
        None => None,
    };
    let mut log = match &args.mcap {
        Some(path) => Some(
            McapLogWriter::create(path, &RunMetadata::new(&config))
                .with_context(|| format!("cannot start MCAP log {}", path.display()))?,
        ),
        None => None,
    };
    let started = Instant::now();
    let outcome = sim::run_with(
        &config,
        |_| true,
        |record| {
            if let Some(out) = csv.as_mut() {
                write_csv_row(out, record).map_err(|e| e.to_string())?;
            }
            if let Some(log) = log.as_mut() {
                log.write_cycle(&logged_cycle(record))
                    .map_err(|e| e.to_string())?;
            }
            Ok(())
        },
    )?;
    let wall = started.elapsed().as_secs_f64();
    if let Some(mut out) = csv {
        out.flush().context("cannot write the CSV file")?;
    }
    if let Some(log) = log {
        let summary = RunSummary {
            cycles: outcome.cycles,
            tracking: outcome.tracking,
            final_q: outcome.final_state.q.into(),
            final_dq: outcome.final_state.dq.into(),
            ..RunSummary::default()
        };
        log.finish(&summary, &LatencyHistograms::new())
            .context("cannot finish the MCAP log")?;
    }
    let simulated = outcome.cycles as f64 * config.run.ts_s;
    let realtime_factor = simulated / wall;
    let final_q: [f64; 2] = outcome.final_state.q.into();
    let final_dq: [f64; 2] = outcome.final_state.dq.into();

    if args.json {
        let tracking = outcome.tracking.map(|m| {
            json!({"x": m.x, "y": m.y, "window": {"first_sample": m.first_sample,
                   "last_sample": m.last_sample, "samples": m.samples}})
        });
        let mut object = json!({
            "scenario": config.run.scenario,
            "controller": config.run.controller,
            "samples": outcome.cycles,
            "final": {"q": final_q, "dq": final_dq},
            "wall_s": wall,
            "realtime_factor": realtime_factor,
        });
        if let Some(tracking) = tracking {
            object["x"] = tracking["x"].clone();
            object["y"] = tracking["y"].clone();
            object["window"] = tracking["window"].clone();
        }
        println!("{}", serde_json::to_string_pretty(&object)?);
    } else {
        println!(
            "{} with {}: {} samples at Ts = {} s ({} s simulated)",
            config.run.scenario, config.run.controller, outcome.cycles, config.run.ts_s, simulated
        );
        match outcome.tracking {
            Some(m) => println!("{m}"),
            None => println!("tracking: the run ends before the metric window starts"),
        }
        println!(
            "final state: q = ({:.17}, {:.17}) rad, dq = ({:.17}, {:.17}) rad/s",
            final_q[0], final_q[1], final_dq[0], final_dq[1]
        );
        println!(
            "wall time {:.3} s, {:.0}x faster than real time",
            wall, realtime_factor
        );
    }
    Ok(ExitCode::SUCCESS)
}
