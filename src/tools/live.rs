//! The live view (`log.live`, `anpid run --live`): the logger serves the run while it runs over
//! Foxglove's WebSocket protocol, through the Foxglove SDK's server. Foxglove: *Open connection →
//! Foxglove WebSocket → `ws://127.0.0.1:8765`*. The SDK speaks the protocol under the
//! subprotocol names `foxglove.sdk.v1`/`foxglove.sdk.v1.1` only: a client offering nothing but
//! the old name `foxglove.websocket.v1` (old Foxglove Studio, Lichtblick before its support of
//! the new name) is refused with HTTP 400.
//!
//! | topic | schema | rate |
//! |---|---|---|
//! | `/plant/state` | `anpid.PlantState` | `log.live_rate_hz`, decimated by cycle |
//! | `/controller/command` | `anpid.ControllerCommand` | with the state, when its command was logged |
//! | `/cycle/timing` | `anpid.CycleTiming` | with the state |
//! | `/arm/scene` | `foxglove.SceneUpdate` | with the state |
//! | `/latency/summary` | `anpid.LatencySummary` (percentiles; no `hdr_v2_deflate`) | every `log.summary_interval_s` |
//!
//! The messages are those of the MCAP log, built by the same functions, with the same
//! `log_time` (t_k in ns since the run start), so a live sample and the logged one of the same
//! cycle are equal bit for bit.
//!
//! # Never in the way of the log
//!
//! * The logger only copies a decimated [`LoggedCycle`] (and once per summary interval the
//!   percentiles) into a bounded queue with `try_send`: it never waits, and a full queue drops
//!   the sample (counted, `live_dropped` in the log's `summary` record). Encoding and serving
//!   happen on the live view's own threads.
//! * The SDK keeps a bounded, lossy queue per client (`message_backlog_size`, oldest dropped
//!   first) and disconnects a client whose control queue overflows; a client that stops reading
//!   costs at most [`CLIENT_BACKLOG_MESSAGES`] queued messages plus its socket buffers.
//!
//! # Threads
//!
//! The server's threads (publisher `anpid-live`, runtime workers `anpid-live-io`) must not
//! inherit the logger's `[rt.logger]` setup: the publisher thread first resets itself to
//! `SCHED_OTHER` and moves to the CPUs that no real-time process is pinned to, and only then
//! creates the runtime, whose threads inherit that. The CPU rule, first non-empty set that the
//! kernel accepts: every CPU except those of `rt.plant.cpu`, `rt.controller.cpu` and
//! `rt.logger.cpu`; else every CPU except the plant's and the controller's (a `SCHED_OTHER`
//! thread beside a `SCHED_FIFO` logger only runs when the logger sleeps); else every CPU.
//!
//! `mlockall(MCL_CURRENT | MCL_FUTURE)` (`rt.logger.mlockall`) is process-wide and cannot be
//! undone per thread, so everything the server maps is locked too. Its memory is kept bounded
//! instead: one runtime worker, at most one blocking thread, fixed stack sizes, a fixed-size
//! handoff queue, and a fixed backlog per client. Only the number of clients is not capped: the
//! default address is loopback, so only this machine's users can connect.

use std::collections::BTreeMap;
use std::io;
use std::net::{SocketAddr, TcpListener};
use std::sync::Arc;
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::thread::JoinHandle;
use std::time::Duration;

use foxglove::{ChannelBuilder, Context, FoxgloveError, PartialMetadata, RawChannel, Schema};
use rustix::thread::CpuSet;

use crate::config::Config;
use crate::log::codec;
use crate::log::proto::anpid as pb;
use crate::log::scene::ArmScene;
use crate::log::writer::stage_percentiles;
use crate::log::{FILE_DESCRIPTOR_SET, LoggedCycle, topic};
use crate::model::arm::ArmParams;
use crate::platform::latency::{LatencyHistograms, PercentileSummary, Stage};
use crate::timing::cycle::TorqueSource;

/// Samples waiting between the logger and the publisher. At the default 50 Hz this is over a
/// second; a publisher that falls further behind loses samples, never the logger time.
const HANDOFF_CAPACITY: usize = 64;
/// Messages queued per client before the oldest are dropped (about a second at 50 Hz on every
/// topic). The SDK uses the same bound for the control queue, whose overflow drops the client.
pub const CLIENT_BACKLOG_MESSAGES: usize = 256;
const PUBLISHER_STACK_BYTES: usize = 512 * 1024;
const RUNTIME_STACK_BYTES: usize = 1024 * 1024;
/// How long `LiveFeed::start` waits for the server to listen.
const START_TIMEOUT: Duration = Duration::from_secs(10);
/// How long a stopping server waits for its clients to take the close before it drops them.
const STOP_GRACE: Duration = Duration::from_millis(500);
/// How long the server lets its clients' queues drain after the last sample before it closes:
/// the SDK's close is sent at once and whatever is still queued for the client is dropped, so
/// without this the run's last cycle reached a client cut short (its state without its scene).
/// The SDK does not expose its queues, so this is a time and not a condition; a client that
/// reads takes four messages in microseconds, and this wait only happens with a client.
const DRAIN_BEFORE_CLOSE: Duration = Duration::from_millis(500);
const PUBLISHER_THREAD: &str = "anpid-live";
const RUNTIME_THREAD: &str = "anpid-live-io";

/// Why the live view could not start.
#[derive(Debug, thiserror::Error)]
pub enum LiveStartError {
    #[error("cannot start the live view thread")]
    Spawn(#[source] io::Error),
    #[error("cannot reset the live view thread to SCHED_OTHER")]
    Policy(#[source] io::Error),
    #[error("cannot move the live view threads to CPUs {cpus:?}")]
    Affinity {
        cpus: Vec<usize>,
        #[source]
        source: io::Error,
    },
    #[error("cannot block the termination signals in the live view threads")]
    SignalMask(#[source] io::Error),
    #[error("cannot build the live view's runtime")]
    Runtime(#[source] io::Error),
    #[error("cannot register the live channel {topic}")]
    Channel {
        topic: &'static str,
        #[source]
        source: FoxgloveError,
    },
    #[error("cannot serve the live view on {address}")]
    Serve {
        address: SocketAddr,
        #[source]
        source: FoxgloveError,
    },
    #[error("cannot listen for the live view on {address}")]
    Listen {
        address: SocketAddr,
        #[source]
        source: io::Error,
    },
    #[error("the live view did not start listening within {0:?}")]
    Timeout(Duration),
    #[error("the live view thread ended before it listened")]
    ThreadEnded,
}

/// Checks that the live view could listen on `address` now (binds and releases it), so that a
/// launcher can reject a taken or foreign address before it starts any process.
pub fn check_address(address: SocketAddr) -> Result<(), LiveStartError> {
    TcpListener::bind(address)
        .map(drop)
        .map_err(|source| LiveStartError::Listen { address, source })
}

/// Where the live view's threads run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ThreadPlacement {
    /// As [`crate::platform::rt::current_sched`] reports it; `SCHED_OTHER` once set up.
    pub sched: String,
    /// The CPUs the threads may run on.
    pub cpus: Vec<usize>,
}

/// What the live view did, for the log's `summary` record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LiveRecord {
    pub address: SocketAddr,
    pub placement: ThreadPlacement,
    /// Samples (cycles and latency summaries) the logger handed over.
    pub offered: u64,
    /// Samples dropped because the handoff queue was full.
    pub dropped: u64,
    /// Samples the publisher took (encoded for the subscribed clients, if any).
    pub published: u64,
    /// Most clients connected at once, as seen at the samples.
    pub max_clients: usize,
}

impl LiveRecord {
    /// The record as `summary` metadata entries (`live_*`).
    pub fn to_metadata(&self) -> BTreeMap<String, String> {
        let cpus: Vec<String> = self.placement.cpus.iter().map(usize::to_string).collect();
        BTreeMap::from([
            ("live_address".to_owned(), self.address.to_string()),
            ("live_sched".to_owned(), self.placement.sched.clone()),
            ("live_cpus".to_owned(), cpus.join(",")),
            ("live_offered".to_owned(), self.offered.to_string()),
            ("live_dropped".to_owned(), self.dropped.to_string()),
            ("live_published".to_owned(), self.published.to_string()),
            ("live_max_clients".to_owned(), self.max_clients.to_string()),
        ])
    }
}

/// What the logger hands over: plain copies, no allocation.
// Boxing the large variant would allocate per sample on the logger's side; the bounded queue's
// slots are this size either way.
#[allow(clippy::large_enum_variant)]
enum Sample {
    Cycle(LoggedCycle),
    Latency {
        log_time_ns: u64,
        stages: [PercentileSummary; Stage::ALL.len()],
    },
}

/// What the publisher thread reports when it ends.
#[derive(Debug, Default)]
struct PublisherTally {
    published: u64,
    max_clients: usize,
}

/// The logger's end of the live view: decimates and hands samples over without ever waiting.
pub struct LiveFeed {
    sender: Option<SyncSender<Sample>>,
    thread: Option<JoinHandle<PublisherTally>>,
    address: SocketAddr,
    placement: ThreadPlacement,
    every_cycles: u64,
    offered: u64,
    dropped: u64,
}

impl LiveFeed {
    /// Starts the live view if `log.live` is set: spawns its thread, which leaves the real-time
    /// setup, builds the runtime and listens on `log.live_addr`. Returns once it listens.
    pub fn start(config: &Config) -> Result<Option<Self>, LiveStartError> {
        if !config.log.live {
            return Ok(None);
        }
        let period_ns = config.period_ns().max(1);
        let every_cycles =
            ((1e9 / config.log.live_rate_hz / period_ns as f64).round() as u64).max(1);
        let avoid = AvoidCpus {
            loop_cpus: [config.rt.plant.cpu, config.rt.controller.cpu]
                .into_iter()
                .flatten()
                .collect(),
            logger_cpu: config.rt.logger.cpu,
        };
        let address = config.log.live_addr;
        let arm = config.arm;
        let (sender, samples) = mpsc::sync_channel(HANDOFF_CAPACITY);
        let (ready_sender, ready) = mpsc::sync_channel(1);
        let thread = std::thread::Builder::new()
            .name(PUBLISHER_THREAD.to_owned())
            .stack_size(PUBLISHER_STACK_BYTES)
            .spawn(move || publish(address, arm, period_ns, &avoid, &samples, &ready_sender))
            .map_err(LiveStartError::Spawn)?;
        let listening = match ready.recv_timeout(START_TIMEOUT) {
            Ok(result) => result,
            Err(mpsc::RecvTimeoutError::Timeout) => Err(LiveStartError::Timeout(START_TIMEOUT)),
            Err(mpsc::RecvTimeoutError::Disconnected) => Err(LiveStartError::ThreadEnded),
        };
        let (address, placement) = match listening {
            Ok(listening) => listening,
            Err(error) => {
                drop(sender);
                // The thread ends by itself once the queue is closed; a hung one is left behind.
                return Err(error);
            }
        };
        Ok(Some(Self {
            sender: Some(sender),
            thread: Some(thread),
            address,
            placement,
            every_cycles,
            offered: 0,
            dropped: 0,
        }))
    }

    /// The address the server listens on (the actual port when `live_addr` asked for port 0).
    pub fn address(&self) -> SocketAddr {
        self.address
    }

    /// Offers every `every_cycles`-th cycle to the live view; never blocks.
    pub fn offer_cycle(&mut self, cycle: &LoggedCycle) {
        if cycle.sample.cycle.is_multiple_of(self.every_cycles) {
            self.offer(Sample::Cycle(*cycle));
        }
    }

    /// Offers the percentiles of a latency-summary interval ending at `log_time_ns`; call it at
    /// the summary rate (each percentile walks the histogram), never blocks.
    pub fn offer_latency(&mut self, log_time_ns: u64, interval: &LatencyHistograms) {
        let stages = Stage::ALL.map(|stage| interval.summary(stage));
        self.offer(Sample::Latency {
            log_time_ns,
            stages,
        });
    }

    fn offer(&mut self, sample: Sample) {
        let Some(sender) = &self.sender else {
            return;
        };
        self.offered += 1;
        match sender.try_send(sample) {
            Ok(()) => {}
            // Full: the publisher is behind. Disconnected: it is gone; the log goes on.
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => self.dropped += 1,
        }
    }

    /// Stops the server (clients get a close, and are dropped after a short grace) and returns
    /// what the live view did.
    pub fn finish(mut self) -> LiveRecord {
        self.sender = None;
        let tally = self
            .thread
            .take()
            .and_then(|thread| thread.join().ok())
            .unwrap_or_default();
        LiveRecord {
            address: self.address,
            placement: self.placement.clone(),
            offered: self.offered,
            dropped: self.dropped,
            published: tally.published,
            max_clients: tally.max_clients,
        }
    }
}

/// The live view thread: set up, report readiness, publish until the logger closes the queue.
fn publish(
    address: SocketAddr,
    arm: ArmParams,
    period_ns: u64,
    avoid: &AvoidCpus,
    samples: &Receiver<Sample>,
    ready: &SyncSender<Result<(SocketAddr, ThreadPlacement), LiveStartError>>,
) -> PublisherTally {
    let server = match LiveServer::open(address, avoid) {
        Ok(server) => server,
        Err(error) => {
            let _ = ready.send(Err(error));
            return PublisherTally::default();
        }
    };
    let _ = ready.send(Ok((server.local_address, server.placement.clone())));
    let mut publisher = Publisher::new(&server, arm, period_ns);
    let mut tally = PublisherTally::default();
    while let Ok(sample) = samples.recv() {
        tally.published += 1;
        tally.max_clients = tally.max_clients.max(server.handle.client_count());
        match sample {
            Sample::Cycle(cycle) => publisher.cycle(&cycle),
            Sample::Latency {
                log_time_ns,
                stages,
            } => publisher.latency(log_time_ns, &stages),
        }
    }
    if server.handle.client_count() > 0 {
        std::thread::sleep(DRAIN_BEFORE_CLOSE);
    }
    server.stop();
    tally
}

/// The CPUs the live view keeps off, by the rule in the module documentation.
struct AvoidCpus {
    loop_cpus: Vec<usize>,
    logger_cpu: Option<usize>,
}

/// The running server with its runtime and channels.
struct LiveServer {
    runtime: tokio::runtime::Runtime,
    handle: foxglove::WebSocketServerHandle,
    local_address: SocketAddr,
    placement: ThreadPlacement,
    channels: Channels,
    /// Owns the channels: the server and the channels only hold weak references to it.
    _context: Arc<Context>,
}

struct Channels {
    plant_state: Arc<RawChannel>,
    controller_command: Arc<RawChannel>,
    cycle_timing: Arc<RawChannel>,
    latency_summary: Arc<RawChannel>,
    arm_scene: Arc<RawChannel>,
}

impl LiveServer {
    /// Leaves the real-time setup on this thread, then builds the runtime (its threads inherit
    /// this thread's policy, affinity and signal mask), the channels and the server.
    fn open(address: SocketAddr, avoid: &AvoidCpus) -> Result<Self, LiveStartError> {
        let placement = leave_real_time(avoid)?;
        // SIGINT, SIGTERM and SIGHUP keep going to the logger's own thread, which turns them
        // into an orderly end of the run; the live view's threads inherit this mask.
        crate::platform::signals::block_termination_signals()
            .map_err(LiveStartError::SignalMask)?;
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .max_blocking_threads(1)
            .thread_name(RUNTIME_THREAD)
            .thread_stack_size(RUNTIME_STACK_BYTES)
            .enable_io()
            .enable_time()
            .build()
            .map_err(LiveStartError::Runtime)?;
        // Its own context: nothing else in the process logs into the live view by accident.
        let context = Context::new();
        let channel = |topic: &'static str, schema: &str| {
            ChannelBuilder::new(topic)
                .context(&context)
                .message_encoding("protobuf")
                .schema(Schema::new(schema, "protobuf", FILE_DESCRIPTOR_SET))
                .build_raw()
                .map_err(|source| LiveStartError::Channel { topic, source })
        };
        let channels = Channels {
            plant_state: channel(topic::PLANT_STATE, "anpid.PlantState")?,
            controller_command: channel(topic::CONTROLLER_COMMAND, "anpid.ControllerCommand")?,
            cycle_timing: channel(topic::CYCLE_TIMING, "anpid.CycleTiming")?,
            latency_summary: channel(topic::LATENCY_SUMMARY, "anpid.LatencySummary")?,
            arm_scene: channel(topic::ARM_SCENE, "foxglove.SceneUpdate")?,
        };
        // A literal IP (IPv6 in brackets), so binding needs no resolver thread.
        let host = match address {
            SocketAddr::V4(v4) => v4.ip().to_string(),
            SocketAddr::V6(v6) => format!("[{}]", v6.ip()),
        };
        let server = foxglove::WebSocketServer::new()
            .name("anpid")
            .context(&context)
            .bind(host, address.port())
            .message_backlog_size(CLIENT_BACKLOG_MESSAGES);
        let handle = runtime
            .block_on(server.start())
            .map_err(|source| LiveStartError::Serve { address, source })?;
        let local_address = SocketAddr::new(address.ip(), handle.port());
        Ok(Self {
            runtime,
            handle,
            local_address,
            placement,
            channels,
            _context: context,
        })
    }

    /// Closes every connection: gracefully within [`STOP_GRACE`], then by dropping the clients.
    fn stop(self) {
        let shutdown = self.handle.stop();
        self.runtime.block_on(async {
            // A timeout means a client that does not read: it is dropped below.
            let _ = tokio::time::timeout(STOP_GRACE, shutdown.wait()).await;
        });
        self.runtime.shutdown_timeout(STOP_GRACE);
    }
}

/// Encodes the samples for the clients that subscribed (nothing at all when none did).
struct Publisher<'a> {
    channels: &'a Channels,
    period_ns: u64,
    scene: ArmScene,
    plant_state: pb::PlantState,
    controller_command: pb::ControllerCommand,
    cycle_timing: pb::CycleTiming,
    encoded: Vec<u8>,
}

impl<'a> Publisher<'a> {
    fn new(server: &'a LiveServer, arm: ArmParams, period_ns: u64) -> Self {
        Self {
            channels: &server.channels,
            period_ns,
            scene: ArmScene::new(arm),
            plant_state: pb::PlantState::default(),
            controller_command: pb::ControllerCommand::default(),
            cycle_timing: pb::CycleTiming::default(),
            encoded: Vec::with_capacity(1024),
        }
    }

    fn cycle(&mut self, cycle: &LoggedCycle) {
        let k = cycle.sample.cycle;
        let log_time = k.saturating_mul(self.period_ns);
        let channels = self.channels;
        if channels.plant_state.has_sinks() {
            codec::encode_state(&cycle.sample, &cycle.actuation, &mut self.plant_state);
            send(
                &channels.plant_state,
                &self.plant_state,
                &mut self.encoded,
                log_time,
            );
        }
        if let Some(command) = &cycle.command
            && channels.controller_command.has_sinks()
        {
            codec::encode_command(
                k,
                &command.output,
                cycle.verdict.source == TorqueSource::Controller,
                command.flags,
                &mut self.controller_command,
            );
            send(
                &channels.controller_command,
                &self.controller_command,
                &mut self.encoded,
                log_time,
            );
        }
        if channels.cycle_timing.has_sinks() {
            codec::encode_timing(&cycle.stamps, &cycle.verdict, &mut self.cycle_timing);
            send(
                &channels.cycle_timing,
                &self.cycle_timing,
                &mut self.encoded,
                log_time,
            );
        }
        if channels.arm_scene.has_sinks() {
            let x_d = cycle.command.map(|command| command.output.x_d.into());
            let scene = self.scene.update(log_time, cycle.sample.q, x_d);
            send(&channels.arm_scene, scene, &mut self.encoded, log_time);
        }
    }

    fn latency(&mut self, log_time_ns: u64, stages: &[PercentileSummary; Stage::ALL.len()]) {
        if !self.channels.latency_summary.has_sinks() {
            return;
        }
        let message = pb::LatencySummary {
            t: log_time_ns as f64 / 1e9,
            stages: Stage::ALL
                .iter()
                .zip(stages)
                .map(|(stage, summary)| stage_percentiles(stage.name(), summary))
                .collect(),
        };
        send(
            &self.channels.latency_summary,
            &message,
            &mut self.encoded,
            log_time_ns,
        );
    }
}

fn send(channel: &RawChannel, message: &impl prost::Message, buffer: &mut Vec<u8>, log_time: u64) {
    buffer.clear();
    // Encoding into a Vec cannot run out of room (it grows), the one way prost fails.
    if message.encode(buffer).is_ok() {
        channel.log_with_meta(buffer, PartialMetadata::with_log_time(log_time));
    }
}

// ---------------------------------------------------------------------------------------------
// Leaving the real-time setup. rustix for the CPU sets (core_affinity sets single CPUs only);
// libc for the scheduling policy and the CPU count, which rustix has no call for.
// ---------------------------------------------------------------------------------------------

/// Resets the calling thread to `SCHED_OTHER` and moves it off the real-time CPUs.
fn leave_real_time(avoid: &AvoidCpus) -> Result<ThreadPlacement, LiveStartError> {
    // libc: rustix has no sched_setscheduler.
    // SAFETY: an all-zero sched_param is a valid value of this plain C struct (priority 0, the
    // only one SCHED_OTHER takes).
    let param: libc::sched_param = unsafe { std::mem::zeroed() };
    // SAFETY: `param` is a valid sched_param; pid 0 means the calling thread on Linux.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) } != 0 {
        return Err(LiveStartError::Policy(io::Error::last_os_error()));
    }
    let every_cpu = configured_cpus();
    let without = |excluded: &[usize]| -> Vec<usize> {
        every_cpu
            .iter()
            .copied()
            .filter(|cpu| !excluded.contains(cpu))
            .collect()
    };
    let mut real_time_cpus = avoid.loop_cpus.clone();
    real_time_cpus.extend(avoid.logger_cpu);
    let candidates = [
        without(&real_time_cpus),
        without(&avoid.loop_cpus),
        every_cpu.clone(),
    ];
    let mut refused = None;
    for cpus in candidates.iter().filter(|cpus| !cpus.is_empty()) {
        match set_affinity(cpus) {
            Ok(()) => {
                return Ok(ThreadPlacement {
                    sched: crate::platform::rt::current_sched(),
                    cpus: current_affinity().unwrap_or_else(|_| cpus.clone()),
                });
            }
            Err(source) => refused = Some((cpus.clone(), source)),
        }
    }
    let (cpus, source) = refused.unwrap_or_else(|| {
        (
            Vec::new(),
            io::Error::new(io::ErrorKind::NotFound, "no CPU is configured"),
        )
    });
    Err(LiveStartError::Affinity { cpus, source })
}

/// CPUs 0..N of the machine (configured, online or not: the kernel keeps the usable ones).
fn configured_cpus() -> Vec<usize> {
    // libc: rustix has no sysconf(_SC_NPROCESSORS_CONF) (glibc counts /sys's cpuN entries).
    // SAFETY: sysconf only reads a system constant.
    let configured = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_CONF) };
    let count = usize::try_from(configured).unwrap_or(1).max(1);
    (0..count.min(CpuSet::MAX_CPU)).collect()
}

/// `sched_setaffinity` of the calling thread; every CPU < [`CpuSet::MAX_CPU`] (from
/// [`configured_cpus`]).
fn set_affinity(cpus: &[usize]) -> io::Result<()> {
    let mut set = CpuSet::new();
    for &cpu in cpus {
        set.set(cpu);
    }
    rustix::thread::sched_setaffinity(None, &set)?;
    Ok(())
}

fn current_affinity() -> io::Result<Vec<usize>> {
    let set = rustix::thread::sched_getaffinity(None)?;
    Ok((0..CpuSet::MAX_CPU)
        .filter(|&cpu| set.is_set(cpu))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn live_config(address: SocketAddr) -> Config {
        let mut config = Config::default();
        config.log.live = true;
        config.log.live_addr = address;
        config
    }

    #[test]
    fn without_log_live_nothing_starts() {
        assert!(LiveFeed::start(&Config::default()).unwrap().is_none());
    }

    #[test]
    fn a_taken_address_is_refused_by_the_check_and_by_the_server() {
        let taken = TcpListener::bind("127.0.0.1:0").unwrap();
        let address = taken.local_addr().unwrap();
        let checked = check_address(address).unwrap_err();
        assert!(
            matches!(checked, LiveStartError::Listen { .. }),
            "{checked}"
        );
        let served = LiveFeed::start(&live_config(address)).err().unwrap();
        assert!(matches!(served, LiveStartError::Serve { .. }), "{served}");
    }

    #[test]
    fn port_zero_reports_the_port_and_the_threads_leave_real_time() {
        let feed = LiveFeed::start(&live_config("127.0.0.1:0".parse().unwrap()))
            .unwrap()
            .unwrap();
        assert_ne!(feed.address().port(), 0);
        assert_eq!(feed.placement.sched, "SCHED_OTHER");
        assert!(!feed.placement.cpus.is_empty());
        let record = feed.finish();
        assert_eq!(
            (record.offered, record.dropped, record.published),
            (0, 0, 0)
        );
        assert_eq!(record.to_metadata()["live_sched"], "SCHED_OTHER");
    }

    #[test]
    fn a_full_handoff_drops_and_counts_without_waiting() {
        let (sender, _kept_open) = mpsc::sync_channel(HANDOFF_CAPACITY);
        let mut feed = LiveFeed {
            sender: Some(sender),
            thread: None,
            address: "127.0.0.1:1".parse().unwrap(),
            placement: ThreadPlacement {
                sched: "SCHED_OTHER".into(),
                cpus: vec![0],
            },
            every_cycles: 1,
            offered: 0,
            dropped: 0,
        };
        let interval = LatencyHistograms::new();
        for k in 0..(HANDOFF_CAPACITY as u64 + 10) {
            feed.offer_latency(k, &interval);
        }
        let record = feed.finish();
        assert_eq!(record.offered, HANDOFF_CAPACITY as u64 + 10);
        assert_eq!(record.dropped, 10);
    }

    #[test]
    fn the_cpu_rule_avoids_the_loop_cpus_when_it_can() {
        let every = configured_cpus();
        let feed_cpus = |avoid: AvoidCpus| {
            std::thread::spawn(move || leave_real_time(&avoid).map(|placement| placement.cpus))
                .join()
                .unwrap()
                .unwrap()
        };
        let cpus = feed_cpus(AvoidCpus {
            loop_cpus: vec![0],
            logger_cpu: None,
        });
        if every.len() > 1 {
            assert!(!cpus.contains(&0), "{cpus:?}");
        }
        let cpus = feed_cpus(AvoidCpus {
            loop_cpus: every.clone(),
            logger_cpu: None,
        });
        assert!(!cpus.is_empty(), "every CPU avoided: falls back to all");
    }
}
