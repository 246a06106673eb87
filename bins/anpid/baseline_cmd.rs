//! `anpid baseline`: what this machine allows without our logic — the timer floor
//! (cyclictest-style wake lateness on the absolute grid) and a raw iceoryx2 ping-pong between
//! two processes carrying the loop's payloads, with the loop's RT setup and wait strategies.

use std::io::Write;
use std::process::{Command, ExitCode, Stdio};
use std::time::Duration;

use anyhow::{Context, bail};
use serde::{Deserialize, Serialize};

use anpid::cli::{BadInput, ConfigArgs};
use anpid::config::Config;
use anpid::ipc::messages::{CommandMsg, StateMsg, kind};
use anpid::ipc::{self, Qos, RunNames, Services};
use anpid::latency::{PercentileSummary, new_latency_histogram};
use anpid::report::RunReport;
use anpid::rt;

#[derive(Debug, clap::Args)]
pub struct BaselineArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Rate in Hz of both measurements; 0 runs the ping-pong back to back.
    #[arg(long, value_name = "HZ", default_value_t = 1000.0)]
    pub rate: f64,
    /// Seconds per measurement.
    #[arg(long, value_name = "S", default_value_t = 2.0)]
    pub duration: f64,
    #[arg(long)]
    pub json: bool,
    /// Internal: be the echoing side of the ping-pong.
    #[arg(long, hide = true)]
    pub pong: bool,
    /// Internal: run id of the ping-pong to join.
    #[arg(long, hide = true, value_name = "ID")]
    pub run_id: Option<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Floor {
    pub rate_hz: f64,
    pub cycles: u64,
    /// Wake lateness of an absolute-grid sleep (+ the configured spin), no IPC.
    pub timer_wake_late_us: PercentileSummary,
    /// Two-process iceoryx2 round trip, state payload out, command payload back.
    pub pingpong_round_trip_us: PercentileSummary,
    pub ping_sched: String,
    pub pong_sched: String,
}

fn timer_floor(period_ns: u64, spin_ns: u64, cycles: u64) -> PercentileSummary {
    let mut histogram = new_latency_histogram();
    let t0 = rt::now_ns() + 2_000_000;
    for k in 0..cycles {
        let scheduled = t0 + k * period_ns;
        let woke = rt::wait_until_ns(scheduled, spin_ns);
        histogram.saturating_record(woke.saturating_sub(scheduled).max(1));
    }
    PercentileSummary::of(&histogram)
}

fn ping(
    config: &Config,
    names: &RunNames,
    period_ns: u64,
    cycles: u64,
) -> anyhow::Result<PercentileSummary> {
    let node = ipc::create_node(names, "ping")?;
    let services = Services::create(
        &node,
        names,
        Qos {
            max_buffer: ipc::PEER_BUFFER,
            lossless: false,
        },
    )?;
    let publisher = ipc::publisher(&services.state)?;
    let subscriber = ipc::subscriber(&services.command, ipc::PEER_BUFFER)?;
    let notifier = ipc::notifier(&services.state_event)?;
    let listener = ipc::listener(&services.command_event)?;
    let waited = std::time::Instant::now();
    use iceoryx2::service::port_factory::PortFactory as _;
    while services.command.dynamic_config().number_of_publishers() < 1 {
        if waited.elapsed() > Duration::from_millis(config.loop_.connect_timeout_ms) {
            bail!("the pong process did not connect");
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let mut histogram = new_latency_histogram();
    let spin = config.loop_.spin_us * 1000;
    let t0 = rt::now_ns() + 2_000_000;
    for k in 0..=cycles {
        if period_ns > 0 {
            rt::wait_until_ns(t0 + k * period_ns, spin);
        }
        let kind_code = if k == cycles { kind::END } else { kind::SAMPLE };
        let sent = rt::now_ns();
        publisher.send_copy(StateMsg {
            cycle: k,
            kind: kind_code,
            published_ns: sent,
            ..StateMsg::default()
        })?;
        let _ = notifier.notify();
        if k == cycles {
            break;
        }
        let deadline = sent + 1_000_000_000;
        loop {
            match ipc::receive_until(&subscriber, &listener, config.loop_.plant_wait, deadline)? {
                Some(reply) if reply.cycle == k => {
                    histogram.saturating_record((rt::now_ns() - sent).max(1));
                    break;
                }
                Some(_) => continue,
                None => bail!("no pong for ping {k} within 1 s"),
            }
        }
    }
    Ok(PercentileSummary::of(&histogram))
}

fn pong(config: &Config, names: &RunNames) -> anyhow::Result<()> {
    let node = ipc::create_node(names, "pong")?;
    let services = Services::open(
        &node,
        names,
        Duration::from_millis(config.loop_.connect_timeout_ms),
    )?;
    let subscriber = ipc::subscriber(&services.state, ipc::PEER_BUFFER)?;
    let listener = ipc::listener(&services.state_event)?;
    let publisher = ipc::publisher(&services.command)?;
    let notifier = ipc::notifier(&services.command_event)?;
    loop {
        let deadline = rt::now_ns() + 10_000_000_000;
        let Some(state) = ipc::receive_until(
            &subscriber,
            &listener,
            config.loop_.controller_wait,
            deadline,
        )?
        else {
            bail!("the ping process went silent");
        };
        if state.kind != kind::SAMPLE {
            return Ok(());
        }
        publisher.send_copy(CommandMsg {
            cycle: state.cycle,
            published_ns: rt::now_ns(),
            ..CommandMsg::default()
        })?;
        let _ = notifier.notify();
    }
}

/// Measures the floor with `config`'s plant RT setup (ping) and controller RT setup (pong).
pub fn measure_in_process(config: &Config, rate: f64, duration: f64) -> anyhow::Result<Floor> {
    let period_ns = if rate > 0.0 {
        (1e9 / rate).round() as u64
    } else {
        0
    };
    let cycles = if rate > 0.0 {
        (rate * duration).round() as u64
    } else {
        (duration * 50_000.0) as u64
    };
    let names = RunNames::unique();
    let config_file = std::env::temp_dir().join(format!("anpid-baseline-{}.toml", names.run_id));
    std::fs::write(&config_file, config.to_toml())?;
    // The pong starts before this process takes its RT setup: a child would inherit the
    // pinning and the FIFO priority and could be starved by a spinning parent.
    let child = Command::new(std::env::current_exe()?)
        .args(["baseline", "--pong", "--run-id", &names.run_id, "--config"])
        .arg(&config_file)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .spawn()
        .context("cannot start the pong process")?;
    let report = rt::apply_rt_settings(&config.rt.plant)?;
    // Free-running has no grid: its timer floor is taken at 10 kHz.
    let (timer_period, timer_cycles) = if period_ns == 0 {
        (100_000, (duration * 1e4) as u64)
    } else {
        (period_ns, cycles)
    };
    let timer = timer_floor(timer_period, config.loop_.spin_us * 1000, timer_cycles);
    let result = ping(config, &names, period_ns, cycles);
    let output = child.wait_with_output()?;
    let _ = std::fs::remove_file(&config_file);
    let round_trip = result?;
    let pong_sched = String::from_utf8_lossy(&output.stdout).trim().to_owned();
    Ok(Floor {
        rate_hz: rate,
        cycles,
        timer_wake_late_us: timer,
        pingpong_round_trip_us: round_trip,
        ping_sched: report.sched,
        pong_sched,
    })
}

/// Runs `anpid baseline --json` as a child, so that the caller keeps its own scheduling.
pub fn measure(config: &Config, _names: &RunNames) -> anyhow::Result<Floor> {
    let exe = std::env::current_exe()?;
    let config_file = std::env::temp_dir().join(format!("anpid-floor-{}.toml", std::process::id()));
    std::fs::write(&config_file, config.to_toml())?;
    let rate = if config.loop_.paced {
        1.0 / config.run.ts_s
    } else {
        0.0
    };
    let output = Command::new(exe)
        .args([
            "baseline",
            "--json",
            "--duration",
            "2",
            "--rate",
            &rate.to_string(),
            "--config",
        ])
        .arg(&config_file)
        .stdin(Stdio::null())
        .output()
        .context("cannot start anpid baseline")?;
    let _ = std::fs::remove_file(&config_file);
    if !output.status.success() {
        bail!(
            "anpid baseline failed: {}",
            String::from_utf8_lossy(&output.stderr)
        );
    }
    Ok(serde_json::from_slice(&output.stdout)?)
}

/// The loop's percentiles beside the floor's, as ratios.
pub fn render_ratios(floor: &Floor, report: &RunReport) -> String {
    let mut out = String::from("\nloop vs floor (same RT setup, same run):\n");
    let rows = [
        ("wake_late", "timer floor", &floor.timer_wake_late_us),
        (
            "round_trip",
            "iceoryx2 ping-pong",
            &floor.pingpong_round_trip_us,
        ),
    ];
    for (stage, label, reference) in rows {
        let Some(ours) = report.latency_us.get(stage) else {
            continue;
        };
        out.push_str(&format!("{stage:<11} vs {label:<19}"));
        for (name, a, b) in [
            ("p50", ours.p50, reference.p50),
            ("p99", ours.p99, reference.p99),
            ("p99.9", ours.p999, reference.p999),
        ] {
            out.push_str(&format!("  {name} {a:.2}/{b:.2} us = {:.2}x", a / b));
        }
        out.push('\n');
    }
    out
}

pub fn run(args: &BaselineArgs) -> anyhow::Result<ExitCode> {
    let config = args.config.load(&[])?;
    if args.pong {
        let names = RunNames::new(args.run_id.as_deref().unwrap_or("manual"))
            .map_err(|e| BadInput(e.to_string()))?;
        let report = rt::apply_rt_settings(&config.rt.controller)?;
        println!("{}", report.sched);
        std::io::stdout().flush()?;
        pong(&config, &names)?;
        return Ok(ExitCode::SUCCESS);
    }
    if !args.rate.is_finite() || !(0.0..=1e6).contains(&args.rate) {
        return Err(BadInput(format!("--rate {}: must be in 0..=1000000 Hz", args.rate)).into());
    }
    if !args.duration.is_finite() || args.duration <= 0.0 || args.duration > 3600.0 {
        return Err(BadInput(format!(
            "--duration {}: must be in (0, 3600] s",
            args.duration
        ))
        .into());
    }
    let floor = measure_in_process(&config, args.rate, args.duration)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&floor)?);
    } else {
        println!(
            "floor at {} Hz, {} cycles (ping {}, pong {})",
            floor.rate_hz, floor.cycles, floor.ping_sched, floor.pong_sched
        );
        println!(
            "{:<22} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
            "(us)", "p50", "p90", "p99", "p99.9", "p99.99", "max"
        );
        for (name, s) in [
            ("timer wake-late", &floor.timer_wake_late_us),
            ("iceoryx2 round trip", &floor.pingpong_round_trip_us),
        ] {
            println!(
                "{name:<22} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2}",
                s.p50, s.p90, s.p99, s.p999, s.p9999, s.max
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
