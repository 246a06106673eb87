//! `anpid controller-host` (the target computer's end of a remote run) and the hidden
//! `anpid link-workstation` (the workstation's end, which `anpid run --controller-at` starts in
//! the controller's place).

use std::path::PathBuf;
use std::process::ExitCode;

use anpid::link::auth;
use anpid::platform::clock::{MonotonicClock, TerminationSignal};
use anpid::process::controller::ExternalRun;
use anpid::process::remote::{self, ControllerHost, HostEvent};

#[derive(Debug, clap::Args)]
pub struct ControllerHostArgs {
    /// Where to wait for runs, an explicit address: PROTOCOL/ADDRESS:PORT (e.g.
    /// tcp/10.0.0.2:7447, or quic/10.0.0.2:7447 for TLS).
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: String,
    /// The secret a run must prove it holds (owner-only file, 16 bytes or more).
    #[arg(long, value_name = "FILE")]
    pub secret_file: PathBuf,
    /// Serve each run with this foreign controller instead of the run's built-in one.
    #[arg(long, value_name = "CMD", conflicts_with = "controller")]
    pub controller_cmd: Option<String>,
    /// Serve each run with this built-in controller (cpid, apid, anpid, ct, anpid_ff,
    /// anpid_plus) instead of the one the run names.
    #[arg(long, value_name = "KIND")]
    pub controller: Option<anpid::model::control::ControllerKind>,
    /// This host's configuration: its [rt.controller] (pinning, priority) serves every run;
    /// the workstation decides the rest.
    #[arg(long, short = 'c', value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// A Zenoh configuration (JSON5) read first, e.g. the certificates of quic/ (TLS 1.3,
    /// with mutual authentication).
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Where each served run's directory goes.
    #[arg(long, default_value = "runs-served")]
    pub out: PathBuf,
}

pub fn controller_host(args: &ControllerHostArgs) -> anyhow::Result<ExitCode> {
    // Zenoh's own log (RUST_LOG, e.g. `zenoh=debug`), for diagnosing a link: off unless set.
    zenoh::try_init_log_from_env();
    anpid::link::session::config(
        &anpid::link::session::Endpoint::Listen(args.listen.clone()),
        args.zenoh_config.as_deref(),
    )
    .map_err(|e| anpid::cli::BadInput::of(&e))?;
    let secret =
        auth::read_secret_file(&args.secret_file).map_err(|e| anpid::cli::BadInput::of(&e))?;
    let rt_controller = match &args.config {
        Some(path) => Some(anpid::config::Config::load(Some(path), &[])?.rt.controller),
        None => None,
    };
    anpid::platform::signals::install_termination_handler();
    let host = ControllerHost {
        controller_kind: args.controller,
        rt_controller,
        endpoint: args.listen.clone(),
        zenoh_file: args.zenoh_config.clone(),
        secret: &secret,
        controller_cmd: args.controller_cmd.clone(),
        out: args.out.clone(),
    };
    host.serve(&TerminationSignal, &mut |event| match event {
        HostEvent::Listening { endpoint } => {
            println!("controller host: waiting for runs on {endpoint}")
        }
        HostEvent::Refused { run_id, refusal } => println!("refused run {run_id}: {refusal}"),
        HostEvent::Serving {
            run_id,
            local_run_id,
        } => {
            println!("serving run {run_id} (here {local_run_id})")
        }
        HostEvent::Served {
            run_id,
            states,
            outcome,
        } => println!("served run {run_id}: {states} states, {outcome}"),
    })?;
    Ok(ExitCode::SUCCESS)
}

#[derive(Debug, clap::Args)]
pub struct LinkWorkstationArgs {
    /// The details `anpid run` appends for a foreign controller (read from the environment).
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
    pub rest: Vec<String>,
}

pub fn link_workstation(_args: &LinkWorkstationArgs) -> anyhow::Result<ExitCode> {
    zenoh::try_init_log_from_env();
    anpid::platform::signals::install_termination_handler();
    let run = ExternalRun::from_env()?;
    let outcome =
        remote::serve_workstation(&run.names, &run.config, &MonotonicClock, &TerminationSignal)?;
    eprintln!(
        "link: {} states sent, {} commands taken, {} duplicates, {} overtaken, {} too old, {} from another run, {} forged",
        outcome.states_sent,
        outcome.commands.taken,
        outcome.commands.duplicates,
        outcome.commands.overtaken,
        outcome.commands.too_old,
        outcome.commands.foreign,
        outcome.commands.forged
    );
    Ok(ExitCode::SUCCESS)
}
