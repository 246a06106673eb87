//! The controller on another host (issue 21), across two network namespaces joined only by the
//! test's relay: `anpid controller-host` in one (under its own host name, `unshare --uts`),
//! `anpid run --controller-at` in the other. Real processes, real Zenoh sessions, and each side
//! in its own iceoryx2 domain, so the link is the only path between them (the link down ends
//! the run; the relay's counters grow with the cycles).

use crate::common::net::NamespacePair;
use crate::common::relay::{Impairment, Relay};
use crate::common::{self, ANPID, output_text, report_of, text, write_secret};

use serde_json::Value;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

const PORT: u16 = 7447;
const HOST_NAME: &str = "anpid-target";

/// A controller host in the host namespace; killed when dropped.
struct Host {
    child: Child,
    log: PathBuf,
}

impl Host {
    fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// The host's line for the last run it served (empty if none).
    fn last_served(&self) -> String {
        self.log_text()
            .lines()
            .rfind(|line| line.starts_with("served run "))
            .unwrap_or_default()
            .to_owned()
    }

    /// Waits until the host's output holds `line` (20 s at most).
    fn wait_for(&self, line: &str) {
        self.wait_for_count(line, 1);
    }

    /// Waits until the host's output holds `line` `times` times (20 s at most).
    fn wait_for_count(&self, line: &str, times: usize) {
        let started = Instant::now();
        while self.log_text().matches(line).count() < times {
            assert!(
                started.elapsed() < Duration::from_secs(20),
                "the controller host never printed `{line}`: {}",
                self.log_text()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Host {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Both namespaces, the relay between them, the secret, and where everything goes.
struct Remote {
    pair: NamespacePair,
    dir: PathBuf,
    secret: PathBuf,
    relay: Relay,
    hosts: u32,
}

impl Remote {
    fn new(test: &str, impairment: Impairment) -> Self {
        Self::with_relay(test, impairment, Relay::tcp)
    }

    fn with_relay(
        test: &str,
        impairment: Impairment,
        relay: fn(SocketAddr, SocketAddr, Impairment) -> Relay,
    ) -> Self {
        let pair = NamespacePair::create().unwrap_or_else(|e| panic!("network namespaces: {e}"));
        let dir = common::out_dir(test);
        let secret = dir.join("secret");
        write_secret(&secret, "a secret of this test, 32 bytes!\n");
        let relay = relay(
            SocketAddr::from((pair.relay_ip_for_workstation(), PORT)),
            SocketAddr::from((pair.host_ip(), PORT)),
            impairment,
        );
        Self {
            pair,
            dir,
            secret,
            relay,
            hosts: 0,
        }
    }

    /// Starts `anpid controller-host` (named [`HOST_NAME`]) with `extra` options and waits
    /// until it listens.
    fn start_host(&mut self, protocol: &str, extra: &[&str]) -> Host {
        self.start_host_with_fault(protocol, extra, "")
    }

    /// [`Self::start_host`] with `ANPID_TEST_FAULT=fault` (empty: none) in its environment.
    fn start_host_with_fault(&mut self, protocol: &str, extra: &[&str], fault: &str) -> Host {
        self.hosts += 1;
        let log = self.dir.join(format!("host-{}.log", self.hosts));
        let output = std::fs::File::create(&log).unwrap();
        let child = Command::new("ip")
            .args([
                "netns",
                "exec",
                &self.pair.host,
                "unshare",
                "--uts",
                "sh",
                "-c",
            ])
            .arg(r#"hostname "$0" && exec "$@""#)
            .args([HOST_NAME, ANPID, "controller-host", "--listen"])
            .arg(format!("{protocol}/{}:{PORT}", self.pair.host_ip()))
            .arg("--secret-file")
            .arg(&self.secret)
            .arg("--out")
            .arg(self.dir.join("served"))
            .args(extra)
            .env("ANPID_TEST_FAULT", fault)
            .stdin(Stdio::null())
            .stdout(output.try_clone().unwrap())
            .stderr(output)
            .spawn()
            .unwrap();
        let host = Host { child, log };
        host.wait_for("controller host: waiting for runs on");
        host
    }

    /// The workstation's side: `anpid run --json --controller-at` (through the relay) with
    /// `args`, into `out`.
    fn run_command(&self, protocol: &str, secret: &Path, out: &str, args: &[&str]) -> Command {
        let mut command = Command::new("ip");
        command
            .args([
                "netns",
                "exec",
                &self.pair.workstation,
                ANPID,
                "run",
                "--json",
            ])
            .arg("--controller-at")
            .arg(format!(
                "{protocol}/{}:{PORT}",
                self.pair.relay_ip_for_workstation()
            ))
            .arg("--secret-file")
            .arg(secret)
            .arg("--out")
            .arg(self.dir.join(out))
            .args(args);
        command
    }

    /// [`Self::run`] in the background.
    fn spawn_run(&self, out: &str, args: &[&str]) -> Child {
        self.run_command("tcp", &self.secret, out, args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    }

    fn run(&self, out: &str, args: &[&str]) -> Output {
        self.run_command("tcp", &self.secret, out, args)
            .output()
            .unwrap()
    }
}

/// A run that never took its first cycle: the plant heard no controller for the logger's
/// start-up wait. Not the run a test is about; known and open (issue 21), so the test retries
/// it. One cause is fixed (the workstation forwarded only the first of the host's repeated
/// hellos, which a plant subscriber that connected later never saw); whether another remains
/// is not known yet.
fn never_started(report: &Value) -> Option<String> {
    (report["status"] == "log_incomplete" && report["cycles_completed"] == 0)
        .then(|| format!("the run never started: {}", report["errors"]))
}

/// A deadline run that lost its controller mid-run: `controller_lost`, exit code 1. A run that
/// never started or whose arm diverged first (a loaded host can hold torques that long) is
/// not the run a test is about: retried.
fn lost_its_controller(report: &Value, output: &Output) -> Result<(), String> {
    if let Some(why) = never_started(report) {
        return Err(why);
    }
    if report["status"] == "diverged" {
        return Err(format!("the arm diverged: {}", report["errors"]));
    }
    assert_eq!(
        report["status"],
        "controller_lost",
        "{}",
        output_text(output)
    );
    assert_eq!(output.status.code(), Some(1), "{report:#}");
    Ok(())
}

fn count(report: &Value, key: &str) -> u64 {
    report[key]
        .as_u64()
        .unwrap_or_else(|| panic!("no {key} in {report:#}"))
}

/// `[run.remote]` of a run directory's configuration.
fn recorded_remote(run_dir: &Path) -> toml::Table {
    let text = std::fs::read_to_string(run_dir.join("config.toml")).unwrap();
    let config: toml::Table = text.parse().unwrap();
    config["run"]["remote"]
        .as_table()
        .unwrap_or_else(|| panic!("no [run.remote] in {text}"))
        .clone()
}

fn anpid_ok(args: &[&str]) -> Output {
    let output = common::anpid(args);
    assert_eq!(
        output.status.code(),
        Some(0),
        "anpid {}: {}",
        args.join(" "),
        output_text(&output)
    );
    output
}

#[test]
fn a_lockstep_run_across_namespaces_equals_sim_bit_for_bit_and_its_log_says_where_the_controller_ran()
 {
    let mut remote = Remote::new(
        "remote-lockstep",
        Impairment::delay(Duration::from_micros(500), Duration::from_micros(200)),
    );
    // The host's own configuration decides its [rt.controller]; the workstation's, the rest.
    let host_config = remote.dir.join("host.toml");
    std::fs::write(
        &host_config,
        "[rt.controller]\ncpu = 1\ntimer_slack_ns = 7\n",
    )
    .unwrap();
    // The host also sends every command a second time with its message altered and the seal
    // kept (`forge_commands`), as a party on the network without the secret would: each copy
    // is refused as forged (not taken as a duplicate of the real one), and the run stays the
    // simulation's bit for bit.
    let host = remote.start_host_with_fault(
        "tcp",
        &["--config", host_config.to_str().unwrap()],
        "forge_commands=1",
    );
    let run = remote.run("runs", &["--mode", "lockstep", "--duration", "2"]);
    let report = report_of(&run);
    assert_eq!(report["status"], "ok", "{}", output_text(&run));
    assert_eq!(run.status.code(), Some(0));
    assert_eq!(count(&report, "cycles_completed"), 2001);
    assert_eq!(count(&report, "lost_records"), 0);
    // Every state and command went through the relay: the link is the only path.
    let (to_host, to_workstation) = (
        remote.relay.to_target.get().0,
        remote.relay.to_client.get().0,
    );
    assert!(
        to_host > 0 && to_workstation > 0,
        "{to_host} {to_workstation}"
    );
    host.wait_for("served run");
    assert!(
        host.log_text().contains("2002 states, ended"),
        "{}",
        host.log_text()
    );
    let served: Vec<_> = std::fs::read_dir(remote.dir.join("served"))
        .unwrap()
        .flatten()
        .collect();
    assert_eq!(served.len(), 1, "{served:?}");
    let served: toml::Table = std::fs::read_to_string(served[0].path().join("config.toml"))
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(
        served["rt"]["controller"]["timer_slack_ns"].as_integer(),
        Some(7)
    );

    // The same configuration in-process: bit for bit.
    let run_dir = common::run_dir(&remote.dir.join("runs"));
    let counts = link_counts(&run_dir);
    let taken = counts(" commands taken");
    assert!(taken >= 2001, "{taken}");
    assert_eq!(
        counts(" forged"),
        taken,
        "every forged copy refused as forged"
    );
    assert_eq!(counts(" duplicates"), 0);
    let config = run_dir.join("config.toml");
    let sim = anpid_ok(&["sim", "--config", config.to_str().unwrap(), "--json"]);
    assert_eq!(report_of(&sim)["final"], report["final"]);

    // The log says where the controller ran, and the clocks of the two namespaces (one
    // machine's) agree within the stated uncertainty.
    let recorded = recorded_remote(&run_dir);
    assert_eq!(
        recorded["host_name"].as_str(),
        Some(HOST_NAME),
        "{recorded:#?}"
    );
    let endpoint = format!("tcp/{}:{PORT}", remote.pair.relay_ip_for_workstation());
    assert_eq!(recorded["endpoint"].as_str(), Some(endpoint.as_str()));
    assert!(
        recorded.get("host_controller_cmd").is_none(),
        "{recorded:#?}"
    );
    let offset = recorded["clock_offset_ns"].as_integer().unwrap();
    let uncertainty = recorded["clock_offset_uncertainty_ns"]
        .as_integer()
        .unwrap();
    assert!(uncertainty > 0, "{recorded:#?}");
    assert!(offset.abs() <= uncertainty, "{recorded:#?}");
    assert_eq!(recorded["clock_exchanges"].as_integer(), Some(16));
    // The run's own cycles check that offset: on one machine's clock the moved stamps read
    // exactly −offset off the plant's, which every window's interval must hold.
    let clock = &report["log_check"]["clock_check"];
    assert_eq!(clock["beyond"], 0, "{clock:#}");
    assert_eq!(clock["contradictory"], 0, "{clock:#}");
    assert!(clock["windows"].as_u64().unwrap() >= 1, "{clock:#}");
    for window in [&clock["first"], &clock["last"]] {
        let low = window["low_ns"].as_i64().unwrap();
        let high = window["high_ns"].as_i64().unwrap();
        assert!(low <= -offset && -offset <= high, "{clock:#}");
    }

    // The link's own floor: a raw Zenoh ping-pong with the loop's payloads to that host.
    let relayed = remote.relay.to_target.get().0;
    let baseline = Command::new("ip")
        .args([
            "netns",
            "exec",
            &remote.pair.workstation,
            ANPID,
            "baseline",
            "--json",
        ])
        .args(["--rate", "1000", "--duration", "0.5", "--zenoh", &endpoint])
        .arg("--secret-file")
        .arg(&remote.secret)
        .output()
        .unwrap();
    let floor = report_of(&baseline);
    assert_eq!(floor["zenoh"]["endpoint"], endpoint.as_str(), "{floor:#}");
    assert_eq!(floor["zenoh"]["round_trip_us"]["count"], 500, "{floor:#}");
    // Each ping crossed the relay.
    assert!(remote.relay.to_target.get().0 > relayed, "{floor:#}");

    // Replay, re-simulation and report take the log as any other.
    let log = run_dir.join("run.mcap");
    let log = log.to_str().unwrap();
    for extra in [&[][..], &["--resim"][..]] {
        let mut args = vec!["replay", log];
        args.extend(extra);
        let replay = anpid_ok(&args);
        assert!(
            text(&replay.stdout).contains("bit-exact"),
            "{}",
            output_text(&replay)
        );
    }
    // The controller's snapshots crossed the link too: a slice starts from one.
    let slice = anpid_ok(&["replay", log, "--from-cycle", "1500"]);
    let sliced = text(&slice.stdout);
    assert!(
        sliced.contains("started at the controller snapshot of cycle 1000")
            && sliced.contains("bit-exact"),
        "{sliced}"
    );
    let shown = anpid_ok(&["report", log]);
    let shown = text(&shown.stdout);
    assert!(
        shown.contains(&format!("controller on host `{HOST_NAME}` at {endpoint}")),
        "{shown}"
    );
    assert!(shown.contains("offset-corrected ± "), "{shown}");
    assert!(
        shown.contains("clock check from the run's own stamps")
            && shown.contains("every window is within the connect offset's ± "),
        "{shown}"
    );
}

#[test]
fn a_controller_host_whose_clock_drifts_is_caught_by_the_run_s_own_stamps_and_no_verdict_moves() {
    let mut remote = Remote::new(
        "remote-drift",
        Impairment::delay(Duration::ZERO, Duration::ZERO),
    );
    // The host's stamps run 500 ppm fast from its first clock exchange: 1.5 ms after 3 s, far
    // beyond the connect offset's uncertainty (half a round trip over the relay), and 125 µs
    // within one 250 ms window.
    let ppm = 500.0;
    let _host = remote.start_host_with_fault("tcp", &[], "clock_drift_ppm=500");
    // Both ends of the link poll and yield (`loop.link_wait`): the host takes the run's value.
    let (report, out) = common::observed("a drift beyond the connect offset", |attempt| {
        let out = format!("runs-{attempt}");
        let run = remote.run(
            &out,
            &[
                "--mode",
                "lockstep",
                "--duration",
                "3",
                "--set",
                "loop.link_wait=\"yield\"",
            ],
        );
        let report = report_of(&run);
        if let Some(why) = never_started(&report) {
            return Err(why);
        }
        // The verdicts use the plant's clock alone: the host's drift moves none of them.
        assert_eq!(report["status"], "ok", "{}", output_text(&run));
        assert_eq!(run.status.code(), Some(0), "{report:#}");
        assert_eq!(
            report["log_check"]["verdict_disagreements"], 0,
            "{report:#}"
        );
        if report["log_check"]["clock_check"]["beyond"] == 0 {
            // Causality bounds the residual only as tightly as the shortest transfers of a
            // window: none came within 1.3 ms (a host stalled for the whole last second).
            return Err(format!(
                "no window's transfers were short enough to show the drift: {:#}",
                report["log_check"]["clock_check"]
            ));
        }
        Ok((report, out))
    });
    let clock = &report["log_check"]["clock_check"];
    assert!(clock["worst_excess_ns"].as_u64().unwrap() > 0, "{clock:#}");
    // The drift between the first and the last window holds the true one, widened by the
    // drift within a window (neglected by the bounds): 125 µs over the windows between them.
    let apart =
        clock["last"]["index"].as_u64().unwrap() - clock["first"]["index"].as_u64().unwrap();
    assert!(apart >= 4, "{clock:#}");
    let slack = 125_000.0 / (apart as f64 * 0.25e9) * 1e6;
    let ns = |window: &Value, side: &str| window[side].as_i64().unwrap() as f64;
    let span = apart as f64 * 0.25e9;
    let low = (ns(&clock["last"], "low_ns") - ns(&clock["first"], "high_ns")) / span * 1e6;
    let high = (ns(&clock["last"], "high_ns") - ns(&clock["first"], "low_ns")) / span * 1e6;
    assert!(
        low - slack <= ppm && ppm <= high + slack,
        "{low} {high} ± {slack}: {clock:#}"
    );
    // Said where the log is read, which recomputes it.
    let warning = "the run's own stamps put the host's clock beyond the connect offset's ± ";
    let log = common::run_dir(&remote.dir.join(&out)).join("run.mcap");
    let shown = anpid_ok(&["report", log.to_str().unwrap()]);
    assert!(
        text(&shown.stdout).contains(warning),
        "{}",
        output_text(&shown)
    );
    // The yielding link: still lockstep's bit-exact equal of `sim`, and the host ran it so.
    let run_dir = common::run_dir(&remote.dir.join(out));
    let config = run_dir.join("config.toml");
    let sim = anpid_ok(&["sim", "--config", config.to_str().unwrap(), "--json"]);
    assert_eq!(report_of(&sim)["final"], report["final"]);
    let served = std::fs::read_dir(remote.dir.join("served"))
        .unwrap()
        .flatten()
        .map(|entry| std::fs::read_to_string(entry.path().join("config.toml")).unwrap())
        .collect::<Vec<_>>();
    assert!(
        !served.is_empty() && served.iter().all(|c| c.contains("link_wait = \"yield\"")),
        "{served:?}"
    );
    // The floor measured the same way: the pinger polls and yields for each pong.
    let endpoint = format!("tcp/{}:{PORT}", remote.pair.relay_ip_for_workstation());
    let baseline = Command::new("ip")
        .args(["netns", "exec", &remote.pair.workstation, ANPID, "baseline"])
        .args([
            "--json",
            "--rate",
            "1000",
            "--duration",
            "0.3",
            "--zenoh",
            &endpoint,
        ])
        .args(["--set", "loop.link_wait=\"yield\"", "--secret-file"])
        .arg(&remote.secret)
        .output()
        .unwrap();
    let floor = report_of(&baseline);
    assert_eq!(floor["zenoh"]["wait"], "yield", "{floor:#}");
    assert_eq!(floor["zenoh"]["round_trip_us"]["count"], 300, "{floor:#}");
}

#[test]
fn a_1_khz_deadline_run_behind_2_ms_each_way_applies_every_late_torque_and_replays_bit_for_bit() {
    let mut remote = Remote::new(
        "remote-deadline",
        Impairment::delay(Duration::from_millis(2), Duration::from_micros(500)),
    );
    let _host = remote.start_host("tcp", &[]);
    let (report, run_dir) = common::observed("a deadline run behind a 2 ms link", |attempt| {
        let out = format!("runs-{attempt}");
        let run = remote.run(
            &out,
            &[
                "--mode",
                "deadline",
                "--rate",
                "1000",
                "--duration",
                "3",
                "--set",
                "metrics.window_start_s=1",
                "--set",
                "metrics.window_end_s=3",
            ],
        );
        let report = report_of(&run);
        if let Some(why) = never_started(&report) {
            return Err(why);
        }
        if report["status"] == "diverged" {
            return Err(format!("the arm diverged: {}", report["errors"]));
        }
        match report["lost_records"].as_u64() {
            Some(0) => {}
            lost => return Err(format!("the run lost {lost:?} log records")),
        }
        assert_eq!(report["status"], "ok", "{}", output_text(&run));
        assert_eq!(run.status.code(), Some(0), "{report:#}");
        Ok((report, common::run_dir(&remote.dir.join(&out))))
    });
    // `--controller-at` made late torques act from their arrival; over 4 ms of round trip
    // every torque missed its deadline, and the run still completed.
    let cycles = count(&report, "cycles_completed");
    assert_eq!(cycles, 3001, "{report:#}");
    assert_eq!(count(&report, "deadline_misses"), cycles, "{report:#}");
    let applied = count(&report, "late_applied");
    let discarded = count(&report, "late_torques");
    assert!(applied > cycles / 2, "{applied} of {cycles}: {report:#}");
    let config = std::fs::read_to_string(run_dir.join("config.toml")).unwrap();
    assert!(config.contains("late = \"apply\""), "{config}");
    // Every verdict re-checked from the plant's stamps.
    let check = &report["log_check"];
    assert_eq!(check["verdict_disagreements"], 0, "{report:#}");
    assert_eq!(check["verdicts_checked"], cycles, "{report:#}");
    assert_eq!(check["recomputed"]["late_applied"], applied, "{report:#}");
    assert_eq!(
        check["recomputed"]["late_discarded"], discarded,
        "{report:#}"
    );
    // Every torque came after the next tick, so each round trip is counted from the late
    // torque that brought it: one per late torque (the link takes none twice; the last few,
    // still in flight at the end, never came), none shorter than the relay's two delays.
    let round_trip = &report["latency_us"]["round_trip"];
    let round_trips = round_trip["count"].as_u64().unwrap();
    assert_eq!(round_trips, applied + discarded, "{report:#}");
    assert!(round_trips > cycles / 2, "{report:#}");
    assert!(round_trip["p50"].as_f64().unwrap() > 3000.0, "{report:#}");
    // The plant measured each command's age as it applied it, and each state carried it to
    // the controller over the link: none younger than the relay's two shortest delays.
    let contents = anpid::log::read_log(&run_dir.join("run.mcap")).unwrap();
    let timing: std::collections::BTreeMap<u64, _> = contents
        .timing
        .iter()
        .map(|t| (t.cycle, &t.verdict))
        .collect();
    let mut aged = 0u64;
    for state in &contents.states {
        let Some(before) = state
            .sample
            .cycle
            .checked_sub(1)
            .and_then(|k| timing.get(&k))
        else {
            continue;
        };
        if before
            .switches
            .as_slice()
            .iter()
            .any(|s| s.command_cycle.is_some())
        {
            aged += 1;
            assert!(
                state.sample.command_age_ns >= 3_000_000,
                "cycle {}: command age {} ns",
                state.sample.cycle,
                state.sample.command_age_ns
            );
        }
    }
    assert!(
        aged > cycles / 2,
        "{aged} states after a sample that took a command"
    );

    // The run's own trace in simulated time: the same tracking and final state, bit for bit.
    let log = run_dir.join("run.mcap");
    let log = log.to_str().unwrap();
    // The log's own recount of those round trips agrees with the logger's histograms.
    let recheck = report_of(&anpid_ok(&["report", log, "--json"]));
    assert_eq!(recheck["latency_consistent"], true, "{recheck:#}");
    let recounted = recheck["latency"]
        .as_array()
        .and_then(|stages| stages.iter().find(|s| s["stage"] == "round_trip"))
        .map(|s| s["recomputed"]["count"].clone());
    assert_eq!(recounted, Some(round_trips.into()), "{recheck:#}");
    let latency = format!("trace:{log}");
    let config_path = run_dir.join("config.toml");
    let sim = anpid_ok(&[
        "sim",
        "--config",
        config_path.to_str().unwrap(),
        "--latency",
        &latency,
        "--json",
    ]);
    let sim = report_of(&sim);
    assert_eq!(sim["deadline_misses"], cycles, "{sim:#}");
    assert_eq!(sim["late_applied"], applied, "{sim:#}");
    assert_eq!(sim["final"], report["final"], "{sim:#}");
    for key in ["x_ma", "x_rms", "y_ma", "y_rms"] {
        assert_eq!(
            sim["tracking"][key], report["tracking"][key],
            "{key}: {sim:#}"
        );
    }
    let replay = anpid_ok(&["replay", log, "--resim"]);
    assert!(
        text(&replay.stdout).contains("bit-exact"),
        "{}",
        output_text(&replay)
    );
    // And the latency budget on that link's trace runs.
    let budget = anpid_ok(&[
        "budget",
        "--trace",
        log,
        "--scale",
        "0,1",
        "--controller",
        "cpid",
        "--set",
        "run.duration_s=1",
        "--set",
        "metrics.window_start_s=0.5",
        "--set",
        "metrics.window_end_s=1",
        "--json",
    ]);
    assert_eq!(report_of(&budget)["late"], "apply");
}

#[test]
fn a_wrong_secret_and_a_second_run_are_refused_before_any_cycle_with_one_sentence_on_both_sides() {
    let mut remote = Remote::new(
        "remote-refusals",
        Impairment::delay(Duration::ZERO, Duration::ZERO),
    );
    let host = remote.start_host("tcp", &[]);
    let wrong = remote.dir.join("wrong-secret");
    write_secret(&wrong, "not the host's secret, 32 bytes!\n");
    let refused = remote
        .run_command("tcp", &wrong, "refused", &["--duration", "1"])
        .output()
        .unwrap();
    assert_eq!(refused.status.code(), Some(2), "{}", output_text(&refused));
    let sentence = "the controller host and the workstation hold different secrets (--secret-file): no run is served without the same secret on both ends";
    assert!(
        text(&refused.stderr).contains(sentence),
        "{}",
        output_text(&refused)
    );
    host.wait_for("refused run ");
    assert!(host.log_text().contains(sentence), "{}", host.log_text());
    // The link's floor is the host's to give too: pings under another secret get no echo.
    let floor = Command::new("ip")
        .args(["netns", "exec", &remote.pair.workstation, ANPID, "baseline"])
        .args([
            "--rate",
            "1000",
            "--duration",
            "0.2",
            "--zenoh",
            &format!("tcp/{}:{PORT}", remote.pair.relay_ip_for_workstation()),
        ])
        .arg("--secret-file")
        .arg(&wrong)
        .output()
        .unwrap();
    assert_eq!(floor.status.code(), Some(2), "{}", output_text(&floor));
    assert!(
        text(&floor.stderr).contains(
            "refused the pings: they are not sealed with its secret (--secret-file differs)"
        ),
        "{}",
        output_text(&floor)
    );
    // Nothing ran: no run directory is left.
    let left: Vec<_> = std::fs::read_dir(remote.dir.join("refused"))
        .map(|d| d.flatten().collect())
        .unwrap_or_default();
    assert!(left.is_empty(), "{left:?}");

    // One run at a time: a second one while the first is served is refused.
    let mut first = remote.spawn_run("first", &["--mode", "lockstep", "--duration", "6"]);
    host.wait_for("serving run ");
    let second = remote.run("second", &["--duration", "1"]);
    assert_eq!(second.status.code(), Some(2), "{}", output_text(&second));
    assert!(
        text(&second.stderr).contains("it serves one run at a time, try again when that run ends"),
        "{}",
        output_text(&second)
    );
    let first = {
        let _ = first.wait();
        first.wait_with_output().unwrap()
    };
    let report = report_of(&first);
    assert_eq!(report["status"], "ok", "{}", output_text(&first));

    // A host of another build: another version, or the same version with another contract
    // layout. Refused before any cycle, with the sentence naming both ends on both sides.
    drop(host);
    let this_build = anpid::link::handshake::own_identity();
    for (fault, sentence) in [
        (
            "other_version=7",
            format!(
                "the controller host runs anpid {v}+7 and the workstation anpid {v}: both ends must run the same version",
                v = this_build.version
            ),
        ),
        (
            "other_layout=1",
            format!(
                "the controller host's message layout (hash {:016x}) differs from the workstation's ({:016x}): both ends must run the same contract",
                this_build.layout_hash ^ 1,
                this_build.layout_hash
            ),
        ),
    ] {
        let other = remote.start_host_with_fault("tcp", &[], fault);
        let refused = remote.run("other-build", &["--duration", "1"]);
        assert_eq!(refused.status.code(), Some(2), "{}", output_text(&refused));
        assert!(
            text(&refused.stderr).contains(&sentence),
            "{sentence}\n{}",
            output_text(&refused)
        );
        other.wait_for("refused run ");
        assert!(other.log_text().contains(&sentence), "{}", other.log_text());
        drop(other);
    }
    let left: Vec<_> = std::fs::read_dir(remote.dir.join("other-build"))
        .map(|d| d.flatten().collect())
        .unwrap_or_default();
    assert!(left.is_empty(), "{left:?}");
}

/// Waits for the host to serve `run` (attempt `attempt`), lets it run 2 s, takes the
/// workstation's end of the veth pair down until the run has ended, and waits for the host to
/// give the run up.
fn lose_the_link_mid_run(remote: &Remote, host: &Host, run: Child, attempt: u32) -> Output {
    let inner = format!("{}i", remote.pair.workstation_link);
    let ip = |state: &str| {
        let status = Command::new("ip")
            .args(["-n", &remote.pair.workstation, "link", "set", &inner, state])
            .status()
            .unwrap();
        assert!(status.success(), "ip link set {inner} {state}");
    };
    host.wait_for_count("serving run ", attempt as usize);
    std::thread::sleep(Duration::from_secs(2));
    ip("down");
    let output = run.wait_with_output().unwrap();
    ip("up");
    host.wait_for_count("served run ", attempt as usize);
    output
}

/// The log holds every cycle up to the last, and every verdict re-checks from the stamps.
fn assert_log_complete_and_verdicts_rechecked(report: &Value, cycles: u64) {
    assert_eq!(count(report, "lost_records"), 0, "{report:#}");
    assert_eq!(
        report["log_check"]["verdicts_checked"], cycles,
        "{report:#}"
    );
    assert_eq!(
        report["log_check"]["verdict_disagreements"], 0,
        "{report:#}"
    );
}

#[test]
fn the_link_going_down_mid_run_loses_the_controller_with_the_log_complete_and_the_next_run_works() {
    let mut remote = Remote::new(
        "remote-link-down",
        Impairment::delay(Duration::from_micros(200), Duration::ZERO),
    );
    let host = remote.start_host("tcp", &[]);
    let (report, run_dir) = common::observed("a deadline run whose link goes down", |attempt| {
        let out = format!("down-{attempt}");
        let run = remote.spawn_run(
            &out,
            &["--mode", "deadline", "--rate", "1000", "--duration", "20"],
        );
        let output = lose_the_link_mid_run(&remote, &host, run, attempt);
        let report = report_of(&output);
        lost_its_controller(&report, &output)?;
        Ok((report, common::run_dir(&remote.dir.join(&out))))
    });
    let cycles = count(&report, "cycles_completed");
    assert!(cycles > 1000 && cycles < 20001, "{report:#}");
    // The log holds every cycle up to the last, and every verdict re-checks.
    assert_log_complete_and_verdicts_rechecked(&report, cycles);
    let log = run_dir.join("run.mcap");
    // Replay compares every cycle the controller answered, bit for bit, and says which it
    // could not (those the plant ran without a command, after the link went): INCOMPLETE,
    // exit 1, as for any run that lost its controller.
    let replay = common::anpid(&["replay", log.to_str().unwrap()]);
    let replayed = text(&replay.stdout);
    assert_eq!(replay.status.code(), Some(1), "{}", output_text(&replay));
    assert!(replayed.contains("0 mismatched"), "{replayed}");
    assert!(
        replayed.contains("INCOMPLETE: the ")
            && replayed.contains(" cycles compared are bit-exact"),
        "{replayed}"
    );
    assert!(
        replayed.contains(&format!(
            "the run ended `controller_lost` after {cycles} of its 20001 planned cycles"
        )),
        "{replayed}"
    );
    // The host's line for the failed run says how far it got: the states it forwarded before
    // the link went, the same count as in its reason (a failed run is not "0 states").
    let served = host.last_served();
    let states: u64 = served
        .split(": ")
        .nth(1)
        .and_then(|rest| rest.split(" states").next()?.parse().ok())
        .unwrap_or_else(|| panic!("no state count in `{served}`"));
    assert!(states > 1000 && states <= cycles, "{served}");
    assert!(
        served.contains(&format!("({states} forwarded;")),
        "{served}"
    );
    // The host gave the run up and waits again; the next run goes through.
    let next = remote.run("next", &["--mode", "lockstep", "--duration", "1"]);
    assert_eq!(report_of(&next)["status"], "ok", "{}", output_text(&next));
}

/// In lockstep the plant waits for each command: a link that goes down mid-run is its
/// watchdog, with the log complete up to the last cycle and every verdict re-checked.
#[test]
fn the_link_going_down_mid_lockstep_run_is_the_watchdog_with_the_log_complete() {
    let mut remote = Remote::new(
        "remote-lockstep-down",
        Impairment::delay(Duration::from_micros(200), Duration::ZERO),
    );
    let host = remote.start_host("tcp", &[]);
    let (report, run_dir) = common::observed("a lockstep run whose link goes down", |attempt| {
        let out = format!("lockstep-down-{attempt}");
        let run = remote.spawn_run(
            &out,
            &[
                "--mode",
                "lockstep",
                "--rate",
                "1000",
                "--duration",
                "20",
                "--set",
                "loop.watchdog_ms=500",
            ],
        );
        let output = lose_the_link_mid_run(&remote, &host, run, attempt);
        let report = report_of(&output);
        if let Some(why) = never_started(&report) {
            return Err(why);
        }
        assert_eq!(report["status"], "watchdog", "{}", output_text(&output));
        assert_eq!(output.status.code(), Some(1), "{report:#}");
        Ok((report, common::run_dir(&remote.dir.join(&out))))
    });
    let cycles = count(&report, "cycles_completed");
    assert!(cycles > 100 && cycles < 20001, "{report:#}");
    assert_log_complete_and_verdicts_rechecked(&report, cycles);
    // Every cycle the plant ran had its command (lockstep waits for it): replay compares them
    // all, bit for bit (its exit code is the comparison's: 0), and says that the run ended
    // early and where.
    let log = run_dir.join("run.mcap");
    let replay = common::anpid(&["replay", log.to_str().unwrap()]);
    let replayed = text(&replay.stdout);
    assert!(
        replayed.contains(&format!("{cycles} cycles compared, 0 mismatched")),
        "{replayed}"
    );
    assert!(
        replayed.contains(&format!(
            "the run ended `watchdog` after {cycles} of its 20001 planned cycles"
        )),
        "{}",
        output_text(&replay)
    );
    assert_eq!(replay.status.code(), Some(0), "{}", output_text(&replay));
}

#[test]
fn a_controller_host_killed_mid_run_ends_that_run_and_a_restarted_one_serves_the_next() {
    let mut remote = Remote::new(
        "remote-host-killed",
        Impairment::delay(Duration::from_micros(200), Duration::ZERO),
    );
    common::observed("a deadline run whose host is killed", |attempt| {
        let mut host = remote.start_host("tcp", &[]);
        let out = format!("killed-{attempt}");
        let run = remote.spawn_run(
            &out,
            &["--mode", "deadline", "--rate", "1000", "--duration", "20"],
        );
        host.wait_for("serving run ");
        std::thread::sleep(Duration::from_secs(2));
        host.child.kill().unwrap();
        let _ = host.child.wait();
        let output = run.wait_with_output().unwrap();
        let report = report_of(&output);
        if let Some(why) = never_started(&report) {
            return Err(why);
        }
        if report["status"] == "diverged" {
            return Err(format!("the arm diverged: {}", report["errors"]));
        }
        assert_eq!(
            report["status"],
            "controller_lost",
            "{}",
            output_text(&output)
        );
        assert_eq!(count(&report, "lost_records"), 0, "{report:#}");
        Ok(())
    });
    // A new host process: the old run's samples can never be taken for the new one's.
    let host = remote.start_host("tcp", &[]);
    let next = remote.run("next", &["--mode", "lockstep", "--duration", "1"]);
    assert_eq!(report_of(&next)["status"], "ok", "{}", output_text(&next));
    host.wait_for("served run ");
}

/// Kills (SIGKILL) the controllers the host runs for `remote`'s runs, found by their
/// configuration under its `served` directory; how many.
fn kill_served_controllers(remote: &Remote) -> usize {
    let served = remote.dir.join("served");
    let served = served.to_str().unwrap();
    let mut killed = 0;
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Some(pid) = entry
            .file_name()
            .to_str()
            .and_then(|n| n.parse::<i32>().ok())
        else {
            continue;
        };
        let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<&[u8]> = cmdline.split(|&b| b == 0).collect();
        let is_controller = args.get(1) == Some(&&b"controller"[..])
            && args
                .iter()
                .any(|arg| arg.starts_with(served.as_bytes()) && arg.ends_with(b"config.toml"));
        if is_controller
            && let Some(pid) = rustix::process::Pid::from_raw(pid)
            && rustix::process::kill_process(pid, rustix::process::Signal::KILL).is_ok()
        {
            killed += 1;
        }
    }
    killed
}

#[test]
fn a_host_whose_controller_is_killed_mid_run_says_so_and_serves_the_next() {
    let mut remote = Remote::new(
        "remote-controller-killed",
        Impairment::delay(Duration::from_micros(200), Duration::ZERO),
    );
    let host = remote.start_host("tcp", &[]);
    common::observed(
        "a deadline run whose host's controller is killed",
        |attempt| {
            let out = format!("killed-{attempt}");
            let run = remote.spawn_run(
                &out,
                &["--mode", "deadline", "--rate", "1000", "--duration", "20"],
            );
            host.wait_for_count("serving run ", attempt as usize);
            std::thread::sleep(Duration::from_secs(2));
            assert_eq!(kill_served_controllers(&remote), 1, "{}", host.log_text());
            let output = run.wait_with_output().unwrap();
            host.wait_for_count("served run ", attempt as usize);
            let report = report_of(&output);
            // The workstation sees what a lost link looks like: no command for the limit.
            lost_its_controller(&report, &output)?;
            assert_eq!(count(&report, "lost_records"), 0, "{report:#}");
            Ok(())
        },
    );
    // The host says what happened to its controller, not that the run "ended".
    let served = host.last_served();
    assert!(
        served.ends_with(" states, the controller was killed by signal 9"),
        "{}",
        host.log_text()
    );
    // It waits again, and the next run's controller ends as a controller should.
    let before = host.log_text().matches("served run ").count();
    let next = remote.run("next", &["--mode", "lockstep", "--duration", "1"]);
    assert_eq!(report_of(&next)["status"], "ok", "{}", output_text(&next));
    host.wait_for_count("served run ", before + 1);
    let last = host.last_served();
    assert!(last.ends_with(" states, ended"), "{}", host.log_text());
}

/// A CA, the host's certificate (for both of its addresses), a workstation's from the same CA
/// and a stray one from another CA, and the Zenoh configurations of each (openssl, as a user
/// would make them).
fn certificates(dir: &Path, host_ips: [std::net::Ipv4Addr; 2]) -> [PathBuf; 3] {
    let openssl = |args: &[&str]| {
        let output = Command::new("openssl")
            .args(args)
            .current_dir(dir)
            .output()
            .unwrap_or_else(|e| panic!("openssl cannot run: {e}"));
        assert!(
            output.status.success(),
            "openssl {}: {}",
            args.join(" "),
            output_text(&output)
        );
    };
    for ca in ["ca", "rogue"] {
        openssl(&[
            "req",
            "-x509",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
            "-keyout",
            &format!("{ca}.key"),
            "-out",
            &format!("{ca}.pem"),
            "-days",
            "2",
            "-subj",
            &format!("/CN=anpid test {ca}"),
        ]);
    }
    for (name, ca, san) in [
        (
            "host",
            "ca",
            format!("IP:{},IP:{}", host_ips[0], host_ips[1]),
        ),
        ("workstation", "ca", "DNS:workstation".to_owned()),
        ("stray", "rogue", "DNS:workstation".to_owned()),
    ] {
        openssl(&[
            "req",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
            "-keyout",
            &format!("{name}.key"),
            "-out",
            &format!("{name}.csr"),
            "-subj",
            &format!("/CN={name}"),
        ]);
        std::fs::write(
            dir.join(format!("{name}.ext")),
            format!("subjectAltName={san}\n"),
        )
        .unwrap();
        openssl(&[
            "x509",
            "-req",
            "-in",
            &format!("{name}.csr"),
            "-CA",
            &format!("{ca}.pem"),
            "-CAkey",
            &format!("{ca}.key"),
            "-CAcreateserial",
            "-out",
            &format!("{name}.pem"),
            "-days",
            "2",
            "-extfile",
            &format!("{name}.ext"),
        ]);
    }
    let path = |name: &str| dir.join(name).display().to_string();
    let host = dir.join("host.json5");
    std::fs::write(
        &host,
        format!(
            r#"{{ transport: {{ link: {{ tls: {{ root_ca_certificate: "{}", listen_private_key: "{}", listen_certificate: "{}", enable_mtls: true }} }} }} }}"#,
            path("ca.pem"),
            path("host.key"),
            path("host.pem")
        ),
    )
    .unwrap();
    let client = |name: &str| {
        let file = dir.join(format!("{name}.json5"));
        std::fs::write(
            &file,
            format!(
                r#"{{ transport: {{ link: {{ tls: {{ root_ca_certificate: "{}", connect_private_key: "{}", connect_certificate: "{}", enable_mtls: true }} }} }} }}"#,
                path("ca.pem"),
                path(&format!("{name}.key")),
                path(&format!("{name}.pem"))
            ),
        )
        .unwrap();
        file
    };
    [host, client("workstation"), client("stray")]
}

/// Mutual TLS is Zenoh's `quic/` transport (TLS 1.3), through the relay's UDP: its `tls/`
/// is refused (src/link/session.rs, zenoh#2557).
#[test]
fn over_mutual_tls_a_run_is_served_and_a_client_without_the_right_certificate_cannot_attach() {
    let mut remote = Remote::with_relay(
        "remote-mtls",
        Impairment::delay(Duration::ZERO, Duration::ZERO),
        Relay::udp,
    );
    let tls = remote.dir.join("tls");
    std::fs::create_dir_all(&tls).unwrap();
    let [host_config, workstation_config, stray_config] = certificates(
        &tls,
        // The workstation reaches the host through the relay's address.
        [
            remote.pair.host_ip(),
            remote.pair.relay_ip_for_workstation(),
        ],
    );
    let host = remote.start_host("quic", &["--zenoh-config", host_config.to_str().unwrap()]);
    let zenoh = |config: &Path| ["--zenoh-config".to_owned(), config.display().to_string()];
    let served = remote
        .run_command(
            "quic",
            &remote.secret,
            "served",
            &["--mode", "lockstep", "--duration", "1"],
        )
        .args(zenoh(&workstation_config))
        .output()
        .unwrap();
    if report_of(&served)["status"] != "ok" {
        host.wait_for("served run ");
        panic!(
            "{}\nhost: {}\nserved: {}",
            output_text(&served),
            host.log_text(),
            served_logs(&remote)
        );
    }
    host.wait_for("served run ");
    // A certificate from another CA, and plain UDP: neither gets an answer.
    for (protocol, extra) in [("quic", zenoh(&stray_config).to_vec()), ("udp", Vec::new())] {
        let stray = remote
            .run_command(
                protocol,
                &remote.secret,
                "stray",
                &["--duration", "1", "--set", "loop.connect_timeout_ms=3000"],
            )
            .args(&extra)
            .output()
            .unwrap();
        assert_ne!(stray.status.code(), Some(0), "{}", output_text(&stray));
        assert!(
            text(&stray.stderr).contains("did not answer within 3000 ms"),
            "{protocol}: {}",
            output_text(&stray)
        );
    }
    assert_eq!(
        host.log_text().matches("serving run ").count(),
        1,
        "{}",
        host.log_text()
    );
}

#[test]
fn ctrl_c_on_the_workstation_interrupts_the_run_and_on_the_host_aborts_it_and_stops_the_host() {
    let mut remote = Remote::new(
        "remote-ctrl-c",
        Impairment::delay(Duration::from_micros(200), Duration::ZERO),
    );
    let mut host = remote.start_host("tcp", &[]);
    // Lockstep: the run is only stopped by the signals (a deadline run on a loaded host can
    // diverge first, its torques held too long).
    let paced_run = ["--mode", "lockstep", "--rate", "1000", "--duration", "20"];
    let interrupt = |child: &Child| {
        rustix::process::kill_process(
            rustix::process::Pid::from_child(child),
            rustix::process::Signal::INT,
        )
        .unwrap();
    };
    // Ctrl-C on the workstation: `interrupted` there, and the host goes back to waiting.
    let run = remote.spawn_run("workstation", &paced_run);
    host.wait_for("serving run ");
    std::thread::sleep(Duration::from_secs(2));
    interrupt(&run);
    let output = run.wait_with_output().unwrap();
    let report = report_of(&output);
    assert_eq!(report["status"], "interrupted", "{}", output_text(&output));
    assert_ne!(output.status.code(), Some(0), "{report:#}");
    host.wait_for("served run ");
    assert!(host.log_text().contains(", ended"), "{}", host.log_text());

    // Ctrl-C on the host: its run ends `controller_aborted` on the workstation, and the host
    // exits.
    let run = remote.spawn_run("host", &paced_run);
    let started = Instant::now();
    while host.log_text().matches("serving run ").count() < 2 {
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "{}",
            host.log_text()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_secs(2));
    interrupt(&host.child);
    let output = run.wait_with_output().unwrap();
    let report = report_of(&output);
    assert_eq!(
        report["status"],
        "controller_aborted",
        "{}",
        output_text(&output)
    );
    assert_eq!(count(&report, "lost_records"), 0, "{report:#}");
    let status = host.child.wait().unwrap();
    assert_eq!(status.code(), Some(0), "{}", host.log_text());
    assert!(
        host.log_text().contains("the controller host was stopped"),
        "{}",
        host.log_text()
    );
}

/// One run over UDP through a relay that drops and duplicates 1 % of the datagrams each way.
fn udp_run() -> (Remote, Host, Output) {
    let mut remote = Remote::with_relay(
        "remote-udp",
        Impairment {
            drop: 0.01,
            duplicate: 0.01,
            // Both sessions (the handshake's and the link's) open first: a duplicated
            // handshake datagram keeps Zenoh 1.10's UDP session from opening at all.
            spare_first: 400,
            seed: 21,
            ..Impairment::delay(Duration::from_micros(300), Duration::from_micros(100))
        },
        Relay::udp,
    );
    let host = remote.start_host("udp", &[]);
    let run = remote
        .run_command(
            "udp",
            &remote.secret,
            "runs",
            // One snapshot, at the start: one lost later would (rightly) be a lost record.
            &[
                "--mode",
                "deadline",
                "--rate",
                "1000",
                "--duration",
                "3",
                "--set",
                "log.snapshot_interval_s=3600",
            ],
        )
        .output()
        .unwrap();
    (remote, host, run)
}

#[test]
fn over_udp_with_loss_and_duplication_the_damage_is_counted_and_no_command_is_taken_twice() {
    // Each attempt with its own namespaces, relay and host: the relay spares the first
    // datagrams of its life only.
    let (remote, _host, report, run) = common::observed("a UDP run that starts", |_| {
        let (remote, host, run) = udp_run();
        // Zenoh's UDP session or the hello through it not coming up (issue 21, open): not the
        // run this test is about.
        let stderr = String::from_utf8_lossy(&run.stderr);
        if stderr.contains("did not answer within") {
            return Err(format!("the handshake session never opened: {stderr}"));
        }
        let report = report_of(&run);
        if report["cycles_completed"] == 0 && report["status"] != "ok" {
            return Err(format!("the run never started: {}", report["errors"]));
        }
        // 1 % loss cannot silence 50 commands in a row (1e-100): a lost controller is a host
        // starved of the CPU, not the damage this test counts.
        if report["status"] == "controller_lost" {
            return Err(format!("the controller was starved: {}", report["errors"]));
        }
        Ok((remote, host, report, run))
    });
    assert_eq!(report["status"], "ok", "{}", output_text(&run));
    let cycles = count(&report, "cycles_completed");
    assert_eq!(cycles, 3001, "{report:#}");
    assert_eq!(count(&report, "lost_records"), 0, "{report:#}");
    // The relay dropped and duplicated datagrams both ways.
    let (_, dropped_out, duplicated_out) = remote.relay.to_target.get();
    let (_, dropped_back, duplicated_back) = remote.relay.to_client.get();
    assert!(
        dropped_out > 0 && dropped_back > 0,
        "{dropped_out} {dropped_back}"
    );
    assert!(
        duplicated_out > 0 && duplicated_back > 0,
        "{duplicated_out} {duplicated_back}"
    );
    // What the link's end took, counted: never more commands than the plant sent states, and
    // a lost state or command is a cycle without a command, a miss like any other.
    let run_dir = common::run_dir(&remote.dir.join("runs"));
    let number = link_counts(&run_dir);
    let counts = std::fs::read_to_string(run_dir.join("controller.log")).unwrap();
    let taken = number(" commands taken");
    assert!(taken > 0 && taken <= cycles, "{counts}");
    assert_eq!(number(" from another run"), 0, "{counts}");
    // Every verdict re-checks from the stamps, and the log holds each command once: every
    // cycle has the one command the link took for it, or none ("never sent", a miss).
    assert_eq!(
        report["log_check"]["verdict_disagreements"], 0,
        "{report:#}"
    );
    let log = run_dir.join("run.mcap");
    let shown = anpid_ok(&["report", log.to_str().unwrap()]);
    let commands = text(&shown.stdout)
        .lines()
        .find(|line| line.trim_start().starts_with("/controller/command "))
        .map(str::to_owned)
        .unwrap_or_else(|| panic!("{}", output_text(&shown)));
    let field = |after: &str| -> u64 {
        commands
            .split(',')
            .find_map(|part| {
                let part = part.trim();
                part.find(after).map(|at| part[..at].trim())
            })
            .and_then(|n| n.rsplit(' ').next())
            .and_then(|n| n.parse().ok())
            .unwrap_or(0)
    };
    let (present, never_sent) = (field(" present"), field(" never sent"));
    assert!(commands.contains(" 0 duplicated"), "{commands}");
    assert!(commands.contains(" 0 missing"), "{commands}");
    assert_eq!(present + never_sent, cycles, "{commands}");
    assert!(present <= taken, "{commands} / {counts}");
}

/// The workstation's link counts of a run (the `link:` line of its `controller.log`), by the
/// words after each number.
fn link_counts(run_dir: &Path) -> impl Fn(&str) -> u64 {
    let link = std::fs::read_to_string(run_dir.join("controller.log")).unwrap();
    let counts = link
        .lines()
        .find_map(|line| line.strip_prefix("link: "))
        .unwrap_or_else(|| panic!("no link counts in {link}"))
        .to_owned();
    move |after: &str| -> u64 {
        counts
            .split(", ")
            .find_map(|part| part.strip_suffix(after))
            .unwrap_or_else(|| panic!("no `{after}` in {counts}"))
            .parse()
            .unwrap()
    }
}

/// What the host's served runs' directories hold (each controller.log), for a failure's message.
fn served_logs(remote: &Remote) -> String {
    let mut text = String::new();
    for run in std::fs::read_dir(remote.dir.join("served"))
        .into_iter()
        .flatten()
        .flatten()
    {
        let log = std::fs::read_to_string(run.path().join("controller.log")).unwrap_or_default();
        text.push_str(&format!("{}:\n{log}\n", run.path().display()));
    }
    text
}
