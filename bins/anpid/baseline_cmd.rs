//! `anpid baseline`: the machine's floor (timer wake lateness, raw iceoryx2 ping-pong), alone
//! or beside cyclictest and under load; measured by `anpid::process::baseline`.

use std::process::ExitCode;

use anyhow::Context;

use anpid::cli::{BadInput, ConfigArgs};
use anpid::process::baseline::{self, BaselineRequest, Comparison};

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
    #[command(flatten)]
    pub load: anpid::cli::LoadArgs,
    /// Also run the real cyclictest with the same rate, priority, CPU, memory locking, PM QoS
    /// request and length, one after the other, and print its percentiles beside anpid's.
    #[arg(long)]
    pub cyclictest: bool,
    /// Measure N times (with --cyclictest in alternating order: anpid first in odd rounds).
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub repeat: u32,
    /// Also measure the floor of the link to the `anpid controller-host` at ENDPOINT
    /// (PROTOCOL/ADDRESS:PORT): a raw Zenoh ping-pong with the loop's payloads.
    #[arg(long, value_name = "ENDPOINT")]
    pub zenoh: Option<String>,
    /// A Zenoh configuration (JSON5) for --zenoh, e.g. the certificates of quic/ (mutual TLS).
    #[arg(long, value_name = "FILE", requires = "zenoh")]
    pub zenoh_config: Option<std::path::PathBuf>,
    /// The controller host's secret, for --zenoh (its echo answers only pings sealed with it).
    #[arg(long, value_name = "FILE", requires = "zenoh")]
    pub secret_file: Option<std::path::PathBuf>,
    /// Internal: be the echoing side of the ping-pong.
    #[arg(long, hide = true)]
    pub pong: bool,
    /// Internal: run id of the ping-pong to join.
    #[arg(long, hide = true, value_name = "ID")]
    pub run_id: Option<String>,
}

pub fn run(args: &BaselineArgs) -> anyhow::Result<ExitCode> {
    let config = args.config.load(&[])?;
    // The ping-pong waits as the loop does: a layout where one side starves the other cannot
    // be measured either.
    if let Some(refusal) = anpid::config::layout::Layout::of(&config).refusal() {
        return Err(BadInput(refusal.to_string()).into());
    }
    if args.pong {
        let run_id = args.run_id.as_deref().unwrap_or("manual");
        let (stdin, mut stdout) = (std::io::stdin(), std::io::stdout());
        baseline::serve_pong(&config, run_id, &mut stdin.lock(), &mut stdout)?;
        return Ok(ExitCode::SUCCESS);
    }
    let request = BaselineRequest {
        rate: args.rate,
        duration: args.duration,
        repeat: args.repeat,
    };
    request.check()?;
    if args.cyclictest || args.repeat > 1 || args.load.stress.is_some() {
        if args.zenoh.is_some() {
            return Err(BadInput(
                "--zenoh measures one round of the link alone: give it without --cyclictest, --repeat or --stress".into(),
            )
            .into());
        }
        return compare(args, &request, &config);
    }
    let secret = match (&args.zenoh, &args.secret_file) {
        (Some(endpoint), Some(file)) => {
            anpid::link::session::config(
                &anpid::link::session::Endpoint::Connect(endpoint.clone()),
                args.zenoh_config.as_deref(),
            )
            .map_err(|e| BadInput::of(&e))?;
            Some(anpid::link::auth::read_secret_file(file).map_err(|e| BadInput::of(&e))?)
        }
        (Some(_), None) => {
            return Err(BadInput(
                "--zenoh needs --secret-file: the controller host's echo answers only pings sealed with its secret"
                    .into(),
            )
            .into());
        }
        (None, _) => None,
    };
    let mut floor = baseline::measure_in_process(&config, args.rate, args.duration)?;
    if let (Some(endpoint), Some(secret)) = (&args.zenoh, &secret) {
        let period_ns = if args.rate > 0.0 {
            (1e9 / args.rate).round() as u64
        } else {
            0
        };
        let histogram = anpid::process::remote::zenoh_ping(
            endpoint,
            args.zenoh_config.as_deref(),
            secret,
            period_ns,
            floor.cycles,
            std::time::Duration::from_millis(config.loop_.connect_timeout_ms),
            config.loop_.link_wait,
        )
        .map_err(|e| match e {
            // A wrong secret is refused input, as it is for `anpid run --controller-at`.
            anpid::process::remote::RemoteError::PingRefused { .. } => {
                anyhow::Error::new(BadInput::of(&e))
            }
            other => {
                anyhow::Error::new(other).context(format!("the Zenoh ping-pong to {endpoint}"))
            }
        })?;
        floor.zenoh = Some(anpid::analysis::floor::ZenohFloor {
            endpoint: endpoint.clone(),
            wait: config.loop_.link_wait,
            round_trip_us: anpid::platform::latency::PercentileSummary::of(&histogram),
        });
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&floor)?);
    } else {
        print!("{}", baseline::floor_text(&floor));
    }
    Ok(ExitCode::SUCCESS)
}

/// `--cyclictest`, `--repeat` or `--stress`: the rounds, under the load if one was asked for.
fn compare(
    args: &BaselineArgs,
    request: &BaselineRequest,
    config: &anpid::config::Config,
) -> anyhow::Result<ExitCode> {
    let cyclictest = args
        .cyclictest
        .then(|| baseline::cyclictest_options(config, args.rate, args.duration))
        .transpose()?;
    args.load.check(config)?;
    let scratch = tempfile::Builder::new()
        .prefix("anpid-baseline-")
        .tempdir()
        .context("cannot create a temporary directory")?;
    let planned = baseline::planned_duration(request, args.cyclictest);
    let load = args
        .load
        .start(config, scratch.path(), planned, &mut std::io::stderr())?;
    let rounds = baseline::compare_rounds(config, request, cyclictest.as_ref(), scratch.path());
    let comparison = Comparison::new(request, rounds?, load.map(|guard| guard.stop()));
    drop(scratch);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&comparison)?);
    } else {
        print!("{}", comparison.text(config));
    }
    let errors = comparison.errors();
    for error in &errors {
        eprintln!("anpid: error: {error}");
    }
    Ok(if errors.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(anpid::cli::EXIT_FAILURE)
    })
}
