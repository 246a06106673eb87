//! `anpid budget`: the latency budget and the cliff of each controller (see `anpid::analysis::budget`).

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::Context;
use serde_json::{Value, json};

use anpid::analysis::budget::{self, BudgetReport, BudgetRequest, ControllerBudget, Point, Sweep};
use anpid::cli::{BadInput, check_input_file};
use anpid::config::{Config, LatePolicy};
use anpid::model::control::ControllerKind;
use anpid::sim::latency_model::{MAX_OFFSET_US, MAX_SCALE, Trace, TraceNote};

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
    /// Controllers, comma-separated (cpid, apid, anpid, ct, anpid_ff, anpid_plus), or all
    /// [default: all, the six]. Needed, even as `all`, with a --trace of an external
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
        conflicts_with = "trace",
        allow_hyphen_values = true
    )]
    pub fixed: Option<Vec<String>>,
    /// Sweep scales of this recorded run's arrival offsets instead (an `anpid run` log).
    #[arg(long, value_name = "LOG")]
    pub trace: Option<PathBuf>,
    /// Scales of the trace [default: 0,1,2,4,8,16,32,64,128].
    #[arg(
        long,
        value_name = "S,S,...",
        value_delimiter = ',',
        requires = "trace",
        allow_hyphen_values = true
    )]
    pub scale: Option<Vec<String>>,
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
    /// Draw budget.png (tracking RMS against latency) into this directory.
    #[arg(long, value_name = "DIR")]
    pub plot: Option<PathBuf>,
}

fn parse_number(flag: &str, text: &str, low: f64, high: f64) -> Result<f64, BadInput> {
    let value: f64 = text
        .trim()
        .parse()
        .map_err(|_| BadInput(format!("{flag}: `{text}` is not a number")))?;
    if !value.is_finite() || value < low || value > high {
        return Err(BadInput(format!(
            "{flag}: {text} is outside [{low}, {high}]"
        )));
    }
    Ok(value)
}

fn parse_list(flag: &str, items: &[String], high: f64) -> Result<Vec<f64>, BadInput> {
    if items.is_empty() {
        return Err(BadInput(format!("{flag}: no values")));
    }
    items
        .iter()
        .map(|item| parse_number(flag, item, 0.0, high))
        .collect()
}

fn controllers(text: &str) -> Result<Vec<ControllerKind>, BadInput> {
    if text.trim() == "all" {
        return Ok(ControllerKind::ALL.to_vec());
    }
    let mut kinds = Vec::new();
    for name in text.split(',') {
        if name.trim() == "all" {
            return Err(BadInput(format!(
                "--controller {text}: `all` stands alone, not in a list"
            )));
        }
        let kind: ControllerKind = name
            .trim()
            .parse()
            .map_err(|e| BadInput(format!("--controller: {e}")))?;
        if !kinds.contains(&kind) {
            kinds.push(kind);
        }
    }
    Ok(kinds)
}

/// cPID, aPID, anPID, … as the plot labels them.
fn display(contender: &anpid::analysis::table1::Contender) -> String {
    anpid::tools::budget_plot::contender_label(contender)
}

fn ms(us: f64) -> String {
    let trimmed = |v: f64| {
        let text = format!("{v:.3}");
        text.trim_end_matches('0').trim_end_matches('.').to_owned()
    };
    if us >= 1000.0 {
        format!("{} ms", trimmed(us / 1e3))
    } else {
        format!("{} µs", trimmed(us))
    }
}

fn request(args: &BudgetArgs) -> anyhow::Result<BudgetRequest> {
    let late = match args.late {
        Late::Apply => "apply",
        Late::Discard => "discard",
    };
    if let Some(set) = args.overrides.iter().find(|set| {
        set.split('=')
            .next()
            .is_some_and(|key| key.trim() == "loop.late")
    }) {
        return Err(BadInput(format!(
            "--set {set}: budget takes the late-torque rule from --late (default apply), not from loop.late"
        ))
        .into());
    }
    // The mode first, from the configuration as given: `--late apply` on a lockstep
    // configuration would otherwise be reported as the conflict.
    let given = Config::load(args.config.as_deref(), &args.overrides)?;
    if !given.loop_.deadline_mode() {
        return Err(BadInput(
            "budget runs deadline mode: it needs loop.mode = \"deadline\" and loop.paced = true"
                .into(),
        )
        .into());
    }
    let mut overrides = args.overrides.clone();
    overrides.push(format!("loop.late={late}"));
    let config = Config::load(args.config.as_deref(), &overrides)?;
    anpid::sim::check_tracking_window(&config).map_err(|empty| {
        BadInput(format!(
            "{empty}: budget compares tracking over that window, so set \
             metrics.window_start_s within run.duration_s"
        ))
    })?;
    if let Some(dir) = args
        .plot
        .as_ref()
        .filter(|dir| dir.exists() && !dir.is_dir())
    {
        return Err(BadInput(format!(
            "--plot {}: not a directory (budget.png is written into a directory)",
            dir.display()
        ))
        .into());
    }
    let tolerance = parse_number("--tolerance", &args.tolerance, 0.0, 1e6)?;
    let resolution_us = parse_number("--resolution", &args.resolution, 1e-3, MAX_OFFSET_US)?;
    let sweep = match &args.trace {
        Some(path) => {
            check_input_file(path, "trace log")?;
            crate::log_input::check_trace_controller(
                path,
                "`budget --trace`",
                args.controller.is_some(),
                "give --controller K[,K...] (or all) to run built-in controllers on that run's timing anyway",
            )?;
            let trace = Trace::load(path).map_err(|e| {
                BadInput(format!(
                    "--trace: {}",
                    anpid::model::errors::error_chain_sentence(&e)
                ))
            })?;
            if trace.percentiles().max_us == 0.0 {
                return Err(BadInput(format!(
                    "--trace {}: every torque in it that arrived did so at its tick (the largest \
                     offset is 0 µs), so no scale of it is a latency: give a recorded `anpid \
                     run` or an `anpid sim --latency` log",
                    path.display()
                ))
                .into());
            }
            let scales = match &args.scale {
                Some(items) => parse_list("--scale", items, MAX_SCALE)?,
                None => budget::DEFAULT_SCALES.to_vec(),
            };
            Sweep::Trace {
                trace: Arc::new(trace),
                scales,
            }
        }
        None => Sweep::Fixed(match &args.fixed {
            Some(items) => parse_list("--fixed", items, MAX_OFFSET_US)?,
            None => budget::DEFAULT_SWEEP_US.to_vec(),
        }),
    };
    let threads = match args.threads {
        Some(0) => return Err(BadInput("--threads: 0 threads cannot run anything".into()).into()),
        Some(n) => n,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    Ok(BudgetRequest {
        config,
        controllers: controllers(args.controller.as_deref().unwrap_or("all"))?
            .into_iter()
            .map(anpid::analysis::table1::Contender::Builtin)
            .collect(),
        sweep,
        tolerance,
        resolution_us,
        threads,
    })
}

fn point_json(point: &Point, trace: bool) -> Value {
    let axis = |pick: fn(
        &anpid::model::metrics::TrackingMetrics,
    ) -> anpid::model::metrics::AxisMetrics| {
        point
            .tracking
            .map(|m| {
                let a = pick(&m);
                json!({"ma": a.ma, "rms": a.rms})
            })
            .unwrap_or(Value::Null)
    };
    json!({
        "latency_us": if trace { Value::Null } else { json!(point.value) },
        "scale": if trace { json!(point.value) } else { Value::Null },
        "x": axis(|m| m.x),
        "y": axis(|m| m.y),
        "misses": point.misses,
        "diverged": point.diverged,
        "peak_tau": point.peak_tau,
        "cycles": point.cycles,
        "swept": point.swept,
    })
}

fn report_json(report: &BudgetReport, bound: f64) -> Value {
    let trace = report.trace.is_some();
    let p999 = report.trace.map(|p| p.p999_us);
    let controllers: serde_json::Map<String, Value> = report
        .controllers
        .iter()
        .map(|c| {
            let (budget_us, budget_scale, cliff_us, cliff_scale) = if trace {
                (Value::Null, json!(c.budget), Value::Null, json!(c.cliff))
            } else {
                (json!(c.budget), Value::Null, json!(c.cliff), Value::Null)
            };
            (
                c.contender.name().to_owned(),
                json!({
                    "points": c.points.iter().map(|p| point_json(p, trace)).collect::<Vec<_>>(),
                    "budget_us": budget_us,
                    "cliff_us": cliff_us,
                    "budget_scale": budget_scale,
                    "cliff_scale": cliff_scale,
                    "budget_open": c.budget_open,
                    "budget_p999_us": p999.zip(c.budget).map(|(p, s)| p * s),
                }),
            )
        })
        .collect();
    json!({
        "late": report.late.name(),
        "tolerance": report.tolerance,
        "resolution_us": report.resolution_us,
        "divergence_bound_m": bound,
        "trace": report.trace,
        "trace_notes": report.trace_notes.iter().map(TraceNote::to_json).collect::<Vec<_>>(),
        "controllers": controllers,
    })
}

/// "aPID: within 10 % up to 6.2 ms, diverges at 6.5 ms".
fn answer(c: &ControllerBudget, report: &BudgetReport) -> String {
    let percent = format!("{} %", report.tolerance * 100.0);
    let name = display(&c.contender);
    let value = |v: f64| match report.trace {
        Some(p) => format!("{v:.3}× this run's latency (p99.9 {})", ms(v * p.p999_us)),
        None => ms(v),
    };
    let within = match c.budget {
        None => format!("{name}: not within {percent} even at zero latency"),
        Some(b) if c.budget_open => {
            format!(
                "{name}: within {percent} over the whole sweep (up to {})",
                value(b)
            )
        }
        Some(b) if report.trace.is_some() => {
            format!("{name}: stays within {percent} up to {}", value(b))
        }
        Some(b) => format!("{name}: within {percent} up to {}", value(b)),
    };
    match c.cliff {
        Some(cliff) => format!("{within}, diverges at {}", value(cliff)),
        None => format!("{within}, does not diverge in the sweep"),
    }
}

fn print_text(report: &BudgetReport, config: &Config, bound: f64, trace_path: Option<&PathBuf>) {
    println!(
        "budget: {} for {} s at Ts = {} s, deadline {} × Ts",
        config.run.scenario, config.run.duration_s, config.run.ts_s, config.loop_.deadline_fraction
    );
    match report.late {
        LatePolicy::Apply => println!(
            "late torques: apply (transport delay: a late torque acts from its arrival; \
             --late discard drops it)"
        ),
        LatePolicy::Discard => {
            println!("late torques: discard (a late torque is counted and dropped)")
        }
    }
    println!(
        "within: every tracking metric (MA, RMS per axis) ≤ (1 + {}) × its zero-latency value; \
         diverged: a non-finite state or |e| > {bound} m",
        report.tolerance
    );
    if let (Some(p), Some(path)) = (report.trace, trace_path) {
        println!(
            "recorded offsets of {} (torque_received − tick, {} cycles, {} never arrived): \
             p50 {:.1} µs, p99 {:.1} µs, p99.9 {:.1} µs, max {:.1} µs",
            path.display(),
            p.cycles,
            p.never_arrived,
            p.p50_us,
            p.p99_us,
            p.p999_us,
            p.max_us
        );
    }
    for note in &report.trace_notes {
        println!("note: {note}");
    }
    let unit = if report.trace.is_some() {
        "scale"
    } else {
        "latency"
    };
    for c in &report.controllers {
        println!();
        println!(
            "{}:\n  {:>12} {:>7} {:>11} {:>11} {:>11} {:>11} {:>9} {:>9}",
            display(&c.contender),
            unit,
            "misses",
            "x MA (m)",
            "x RMS (m)",
            "y MA (m)",
            "y RMS (m)",
            "|τ1|max",
            "|τ2|max"
        );
        for p in &c.points {
            let shown = if report.trace.is_some() {
                format!("{:.3}×", p.value)
            } else {
                ms(p.value)
            };
            let mark = if p.swept {
                ""
            } else if p.value == 0.0 {
                " (reference)"
            } else {
                " (bisection)"
            };
            match p.tracking {
                Some(m) => println!(
                    "  {:>12} {:>7} {:>11.4e} {:>11.4e} {:>11.4e} {:>11.4e} {:>9.2} {:>9.2}{mark}",
                    shown, p.misses, m.x.ma, m.x.rms, m.y.ma, m.y.rms, p.peak_tau[0], p.peak_tau[1]
                ),
                None => println!(
                    "  {:>12} {:>7} {:>47} {:>9.2} {:>9.2}{mark}",
                    shown,
                    p.misses,
                    if p.diverged {
                        format!("diverged after {} cycles", p.cycles)
                    } else {
                        "no samples in the metric window".to_owned()
                    },
                    p.peak_tau[0],
                    p.peak_tau[1]
                ),
            }
        }
    }
    println!();
    for c in &report.controllers {
        println!("{}", answer(c, report));
    }
}

pub fn run(args: &BudgetArgs) -> anyhow::Result<ExitCode> {
    let request = request(args)?;
    let bound = budget::divergence_bound_m(&request.config);
    let report = budget::run(&request)?;
    // The answer first: a plot that cannot be written then loses nothing of the sweep.
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&report_json(&report, bound))?
        );
    } else {
        print_text(&report, &request.config, bound, args.trace.as_ref());
    }
    if let Some(dir) = &args.plot {
        let path = anpid::tools::budget_plot::write(&report, dir)
            .with_context(|| format!("cannot plot into {}", dir.display()))?;
        eprintln!("wrote {}", path.display());
    }
    Ok(ExitCode::SUCCESS)
}
