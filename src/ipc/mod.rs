//! iceoryx2 wiring: the messages, the per-run service names, the QoS (fixed here, created by the
//! plant, opened by everyone else), and the wait strategies.

pub mod messages;

use std::time::Duration;

use iceoryx2::node::Node;
use iceoryx2::port::backpressure_strategy::BackpressureStrategy;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::PortFactory as _;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;

use crate::config::WaitStrategy;
use messages::{CommandMsg, CycleMsg, LateTorqueMsg, ProgressMsg, StateMsg};

/// The iceoryx2 service flavour: single-threaded inter-process ports.
pub type Ipc = ipc::Service;

/// Everything that names one run's shared-memory objects. Two runs with different ids never
/// meet: the id is both the iceoryx2 file prefix (the isolation domain) and part of every
/// service name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunNames {
    pub run_id: String,
}

/// A run id that is not usable as a file-name prefix.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "run id `{0}` must be 1-40 characters of letters, digits, '-' and '_' (it names shared-memory files)"
)]
pub struct BadRunIdError(pub String);

impl RunNames {
    pub fn new(run_id: &str) -> Result<Self, BadRunIdError> {
        let valid = !run_id.is_empty()
            && run_id.len() <= 40
            && run_id
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        if valid {
            Ok(Self {
                run_id: run_id.to_owned(),
            })
        } else {
            Err(BadRunIdError(run_id.to_owned()))
        }
    }

    /// A fresh id from the process id and the clock: unique per run and per test.
    pub fn unique() -> Self {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        Self {
            run_id: format!("{}-{:x}", std::process::id(), nanos & 0xffff_ffff_ffff),
        }
    }

    fn service(&self, leaf: &str) -> String {
        format!("anpid/{}/{leaf}", self.run_id)
    }

    pub fn state(&self) -> String {
        self.service("state")
    }

    pub fn command(&self) -> String {
        self.service("command")
    }

    pub fn cycle(&self) -> String {
        self.service("cycle")
    }

    pub fn progress(&self) -> String {
        self.service("progress")
    }

    pub fn late(&self) -> String {
        self.service("late")
    }
}

/// Why the iceoryx2 side could not be set up. One variant per step, each naming the object.
#[derive(Debug, thiserror::Error)]
pub enum IpcSetupError {
    #[error("iceoryx2 configuration for run `{run_id}`: {reason}")]
    Config { run_id: String, reason: String },
    #[error("cannot create iceoryx2 node `{node}`: {reason}")]
    Node { node: String, reason: String },
    #[error("cannot create service `{service}`: {reason}")]
    CreateService { service: String, reason: String },
    #[error(
        "cannot open service `{service}` within {timeout_ms} ms (is the plant of run `{run_id}` running?): {reason}"
    )]
    OpenService {
        service: String,
        run_id: String,
        timeout_ms: u64,
        reason: String,
    },
    #[error("cannot create a {port} port on `{service}`: {reason}")]
    Port {
        service: String,
        port: &'static str,
        reason: String,
    },
}

impl RunNames {
    /// The iceoryx2 file prefix of this run: its isolation domain.
    pub fn prefix(&self) -> String {
        format!("anpid_{}_", self.run_id.replace('-', "_"))
    }

    /// The iceoryx2 configuration of this run's domain.
    pub fn iceoryx_config(&self) -> Result<iceoryx2::config::Config, IpcSetupError> {
        let mut config = iceoryx2::config::Config::default();
        let prefix = self.prefix();
        config.global.prefix =
            FileName::new(prefix.as_bytes()).map_err(|e| IpcSetupError::Config {
                run_id: self.run_id.clone(),
                reason: format!("prefix `{prefix}`: {e:?}"),
            })?;
        Ok(config)
    }
}

/// Creates this process's node in the run's isolation domain. Signal handling stays with the
/// process (`crate::process::termination_requested`), not with iceoryx2.
pub fn create_node(names: &RunNames, node_name: &str) -> Result<Node<Ipc>, IpcSetupError> {
    iceoryx2::prelude::set_log_level(LogLevel::Error);
    let config = names.iceoryx_config()?;
    let name = NodeName::new(node_name).map_err(|e| IpcSetupError::Node {
        node: node_name.to_owned(),
        reason: format!("{e:?}"),
    })?;
    NodeBuilder::new()
        .name(&name)
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| IpcSetupError::Node {
            node: node_name.to_owned(),
            reason: format!("{e:?}"),
        })
}

/// Removes what a finished run left in shared memory: the resources of nodes that died
/// (SIGKILL leaves them), then the domain's node counter, which iceoryx2 keeps per prefix and
/// which would otherwise accumulate one file per run. Call it only once every process of the
/// run has been reaped. Returns the number of dead nodes cleaned up.
pub fn remove_run_leftovers(names: &RunNames) -> Result<usize, IpcSetupError> {
    let config = names.iceoryx_config()?;
    let mut cleaned = 0;
    let listed = Node::<Ipc>::list(&config, |state| {
        if let NodeState::Dead(view) = state
            && view.try_remove_stale_resources().is_ok()
        {
            cleaned += 1;
        }
        CallbackProgression::Continue
    });
    if let Err(e) = listed {
        return Err(IpcSetupError::Config {
            run_id: names.run_id.clone(),
            reason: format!("listing the run's nodes: {e:?}"),
        });
    }
    let prefix = names.prefix();
    if let Ok(entries) = std::fs::read_dir("/dev/shm") {
        for entry in entries.flatten() {
            let name = entry.file_name();
            let name = name.to_string_lossy();
            if name.starts_with(&prefix) && name.ends_with(".global_mgmt") {
                let _ = std::fs::remove_file(entry.path());
            }
        }
    }
    Ok(cleaned)
}

/// The QoS of the three channels, in one place.
///
/// A paced run must never block the plant: a full subscriber buffer drops its oldest sample
/// (safe overflow) and the logger counts the gap. A free-running run has no deadline to keep,
/// so it is lossless instead: a full buffer makes the publisher wait (backpressure), and the loop
/// runs as fast as its slowest member, the logger included.
#[derive(Debug, Clone, Copy)]
pub struct Qos {
    /// Buffer depth a subscriber may ask for (the logger's).
    pub max_buffer: usize,
    /// Backpressure instead of overflow.
    pub lossless: bool,
}

impl Qos {
    pub fn for_config(config: &crate::config::Config) -> Self {
        Self {
            max_buffer: config.loop_.logger_buffer,
            lossless: !config.loop_.paced,
        }
    }
}

/// Depth of the plant's and the controller's subscriber buffers: deep enough that a controller
/// that falls behind processes every state in order instead of skipping one.
pub const PEER_BUFFER: usize = 64;

/// Subscribers per pub-sub channel: the peer process, the logger and one spare.
pub const MAX_SUBSCRIBERS: usize = 3;
/// Samples a subscriber may hold at once.
pub const SUBSCRIBER_MAX_BORROWED: usize = 4;
/// Samples a publisher may loan at once.
pub const PUBLISHER_MAX_LOANED: usize = 2;

/// A conservative estimate of the shared memory (bytes) that the state, command and cycle
/// channels map when the logger's buffer is `logger_buffer` samples deep.
///
/// iceoryx2 0.10 preallocates each publisher's data segment for
/// `max_subscribers × (subscriber_max_buffer_size + max_borrowed) + history + max_loaned`
/// samples of `header + payload` (`required_amount_of_samples_per_data_segment`), and each
/// subscriber's connection holds queues of sample offsets as deep as the buffer. Measured on
/// the project VM (iceoryx2 0.10.0, buffer 100 000): 2 067 bytes per buffer slot in all; this
/// estimate counts 2 328 (16-byte rounding, 16 bytes of bookkeeping per sample, and 24 bytes per
/// slot for every possible connection).
pub const fn channels_shm_bytes(logger_buffer: usize) -> u64 {
    let depth = if logger_buffer > PEER_BUFFER {
        logger_buffer
    } else {
        PEER_BUFFER
    };
    let samples = (MAX_SUBSCRIBERS as u64)
        .saturating_mul((depth as u64).saturating_add(SUBSCRIBER_MAX_BORROWED as u64))
        .saturating_add(PUBLISHER_MAX_LOANED as u64);
    let chunks = sample_bytes(size_of::<StateMsg>())
        + sample_bytes(size_of::<CommandMsg>())
        + sample_bytes(size_of::<CycleMsg>());
    // State, command and cycle: each may have MAX_SUBSCRIBERS connections as deep as the buffer.
    let connection_slot_bytes = 3 * MAX_SUBSCRIBERS as u64 * 24;
    samples.saturating_mul(chunks).saturating_add(
        (depth as u64)
            .saturating_add(SUBSCRIBER_MAX_BORROWED as u64)
            .saturating_mul(connection_slot_bytes),
    )
}

/// Bytes one sample of a `payload`-byte message takes in a data segment, rounded up.
const fn sample_bytes(payload: usize) -> u64 {
    let header = size_of::<iceoryx2::service::header::publish_subscribe::Header>();
    ((header + payload).div_ceil(16) * 16 + 16) as u64
}

/// The three pub-sub services plus their wake-up events.
pub struct Services {
    pub state: PortFactory<Ipc, StateMsg, ()>,
    pub command: PortFactory<Ipc, CommandMsg, ()>,
    pub cycle: PortFactory<Ipc, CycleMsg, ()>,
    /// Torques that were not on time (plant → logger).
    pub late: PortFactory<Ipc, LateTorqueMsg, ()>,
    /// Always overflowing: a display must never hold the plant back.
    pub progress: PortFactory<Ipc, ProgressMsg, ()>,
    pub state_event: iceoryx2::service::port_factory::event::PortFactory<Ipc>,
    pub command_event: iceoryx2::service::port_factory::event::PortFactory<Ipc>,
}

fn service_name(name: &str) -> Result<ServiceName, IpcSetupError> {
    ServiceName::new(name).map_err(|e| IpcSetupError::CreateService {
        service: name.to_owned(),
        reason: format!("{e:?}"),
    })
}

macro_rules! pubsub_builder {
    ($node:expr, $name:expr, $ty:ty, $qos:expr, $subscribers:expr) => {
        $node
            .service_builder(&service_name(&$name)?)
            .publish_subscribe::<$ty>()
            .max_publishers(1)
            .max_subscribers($subscribers)
            .max_nodes(8)
            .history_size(0)
            .subscriber_max_buffer_size($qos.max_buffer.max(PEER_BUFFER))
            .subscriber_max_borrowed_samples(SUBSCRIBER_MAX_BORROWED)
            .enable_safe_overflow(!$qos.lossless)
    };
}

impl Services {
    /// Creates every service with the full QoS. Only the plant calls this.
    pub fn create(node: &Node<Ipc>, names: &RunNames, qos: Qos) -> Result<Self, IpcSetupError> {
        let fail = |service: String| {
            move |e: &dyn std::fmt::Debug| IpcSetupError::CreateService {
                service,
                reason: format!("{e:?}"),
            }
        };
        let state = pubsub_builder!(node, names.state(), StateMsg, qos, MAX_SUBSCRIBERS)
            .create()
            .map_err(|e| fail(names.state())(&e))?;
        let command = pubsub_builder!(node, names.command(), CommandMsg, qos, MAX_SUBSCRIBERS)
            .create()
            .map_err(|e| fail(names.command())(&e))?;
        let cycle = pubsub_builder!(node, names.cycle(), CycleMsg, qos, MAX_SUBSCRIBERS)
            .create()
            .map_err(|e| fail(names.cycle())(&e))?;
        let late = pubsub_builder!(node, names.late(), LateTorqueMsg, qos, 3)
            .create()
            .map_err(|e| fail(names.late())(&e))?;
        let progress = node
            .service_builder(&service_name(&names.progress())?)
            .publish_subscribe::<ProgressMsg>()
            .max_publishers(1)
            .max_subscribers(4)
            .history_size(1)
            .subscriber_max_buffer_size(2)
            .enable_safe_overflow(true)
            .create()
            .map_err(|e| fail(names.progress())(&e))?;
        let state_event = node
            .service_builder(&service_name(&names.state())?)
            .event()
            .max_notifiers(2)
            .max_listeners(3)
            .create()
            .map_err(|e| fail(names.state())(&e))?;
        let command_event = node
            .service_builder(&service_name(&names.command())?)
            .event()
            .max_notifiers(2)
            .max_listeners(3)
            .create()
            .map_err(|e| fail(names.command())(&e))?;
        Ok(Self {
            state,
            command,
            cycle,
            late,
            progress,
            state_event,
            command_event,
        })
    }

    /// Opens the services the plant created, retrying until `timeout`.
    pub fn open(
        node: &Node<Ipc>,
        names: &RunNames,
        timeout: Duration,
    ) -> Result<Self, IpcSetupError> {
        let started = std::time::Instant::now();
        loop {
            match Self::try_open(node, names) {
                Ok(services) => return Ok(services),
                Err((service, reason)) => {
                    if started.elapsed() >= timeout {
                        return Err(IpcSetupError::OpenService {
                            service,
                            run_id: names.run_id.clone(),
                            timeout_ms: timeout.as_millis() as u64,
                            reason,
                        });
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
            }
        }
    }

    fn try_open(node: &Node<Ipc>, names: &RunNames) -> Result<Self, (String, String)> {
        let err = |service: String| move |e: &dyn std::fmt::Debug| (service, format!("{e:?}"));
        let name = |n: String| ServiceName::new(&n).map_err(|e| (n.clone(), format!("{e:?}")));
        let state = node
            .service_builder(&name(names.state())?)
            .publish_subscribe::<StateMsg>()
            .open()
            .map_err(|e| err(names.state())(&e))?;
        let command = node
            .service_builder(&name(names.command())?)
            .publish_subscribe::<CommandMsg>()
            .open()
            .map_err(|e| err(names.command())(&e))?;
        let cycle = node
            .service_builder(&name(names.cycle())?)
            .publish_subscribe::<CycleMsg>()
            .open()
            .map_err(|e| err(names.cycle())(&e))?;
        let late = node
            .service_builder(&name(names.late())?)
            .publish_subscribe::<LateTorqueMsg>()
            .open()
            .map_err(|e| err(names.late())(&e))?;
        let progress = node
            .service_builder(&name(names.progress())?)
            .publish_subscribe::<ProgressMsg>()
            .open()
            .map_err(|e| err(names.progress())(&e))?;
        let state_event = node
            .service_builder(&name(names.state())?)
            .event()
            .open()
            .map_err(|e| err(names.state())(&e))?;
        let command_event = node
            .service_builder(&name(names.command())?)
            .event()
            .open()
            .map_err(|e| err(names.command())(&e))?;
        Ok(Self {
            state,
            command,
            cycle,
            late,
            progress,
            state_event,
            command_event,
        })
    }
}

fn port_error(
    service: &str,
    port: &'static str,
) -> impl FnOnce(&dyn std::fmt::Debug) -> IpcSetupError {
    let service = service.to_owned();
    move |e| IpcSetupError::Port {
        service,
        port,
        reason: format!("{e:?}"),
    }
}

pub fn publisher<T: std::fmt::Debug + ZeroCopySend>(
    factory: &PortFactory<Ipc, T, ()>,
) -> Result<Publisher<Ipc, T, ()>, IpcSetupError> {
    // The service's creator chose overflow or backpressure (see `Qos`); publishers follow it.
    let strategy = if factory.static_config().has_safe_overflow() {
        BackpressureStrategy::DiscardData
    } else {
        BackpressureStrategy::RetryUntilDelivered
    };
    factory
        .publisher_builder()
        .max_loaned_samples(PUBLISHER_MAX_LOANED)
        .backpressure_strategy(strategy)
        .create()
        .map_err(|e| port_error(&factory.name().to_string(), "publisher")(&e))
}

pub fn subscriber<T: std::fmt::Debug + ZeroCopySend>(
    factory: &PortFactory<Ipc, T, ()>,
    buffer: usize,
) -> Result<Subscriber<Ipc, T, ()>, IpcSetupError> {
    factory
        .subscriber_builder()
        .buffer_size(buffer)
        .create()
        .map_err(|e| port_error(&factory.name().to_string(), "subscriber")(&e))
}

pub fn notifier(
    factory: &iceoryx2::service::port_factory::event::PortFactory<Ipc>,
) -> Result<Notifier<Ipc>, IpcSetupError> {
    factory
        .notifier_builder()
        .create()
        .map_err(|e| port_error(&factory.name().to_string(), "notifier")(&e))
}

pub fn listener(
    factory: &iceoryx2::service::port_factory::event::PortFactory<Ipc>,
) -> Result<Listener<Ipc>, IpcSetupError> {
    factory
        .listener_builder()
        .create()
        .map_err(|e| port_error(&factory.name().to_string(), "listener")(&e))
}

/// Waits for the next sample on `subscriber` until `deadline_ns` (CLOCK_MONOTONIC), with the
/// configured strategy. Returns the sample's value, or None at the deadline.
///
/// Real-time path: no allocation; syscalls are the clock, `sched_yield` and the event wait.
pub fn receive_until<T: std::fmt::Debug + ZeroCopySend + Copy>(
    subscriber: &Subscriber<Ipc, T, ()>,
    listener: &Listener<Ipc>,
    strategy: WaitStrategy,
    deadline_ns: u64,
) -> Result<Option<T>, iceoryx2::port::ReceiveError> {
    loop {
        if let Some(sample) = subscriber.receive()? {
            return Ok(Some(*sample));
        }
        let now = crate::rt::now_ns();
        if now >= deadline_ns {
            return Ok(None);
        }
        match strategy {
            WaitStrategy::Spin => std::hint::spin_loop(),
            WaitStrategy::Yield => {
                // SAFETY: sched_yield has no preconditions.
                unsafe { libc::sched_yield() };
            }
            WaitStrategy::Event => {
                let remaining = Duration::from_nanos(deadline_ns - now);
                // A failed wait is retried by the loop; the deadline still bounds it.
                let _ = listener.timed_wait(|_| {}, remaining);
            }
        }
    }
}
