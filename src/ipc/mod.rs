//! iceoryx2 wiring: the messages, the per-run service names and domains, the QoS (fixed here,
//! created by the plant, opened by everyone else), the wait strategies, and the removal of what
//! dead runs leave behind.
//!
//! Who can reach a run's shared memory, and what remains open, is documented in [`domain`].
//!
//! May use: [`crate::model`], [`crate::wire`], [`crate::config`], [`crate::timing`],
//! [`crate::platform`].

pub mod contract;
pub mod domain;
mod leftovers;
pub mod messages;

use std::path::PathBuf;
use std::time::Duration;

use iceoryx2::node::{Node, NodeCreationFailure, NodeListFailure};
use iceoryx2::port::backpressure_strategy::BackpressureStrategy;
use iceoryx2::port::listener::{Listener, ListenerCreateError};
use iceoryx2::port::notifier::{Notifier, NotifierCreateError};
use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::subscriber::{Subscriber, SubscriberCreateError};
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::{EventCreateError, EventOpenError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeCreateError, PublishSubscribeOpenError,
};
use iceoryx2::service::port_factory::PortFactory as _;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::service_name::ServiceNameError;

use crate::config::WaitStrategy;
use crate::timing::clock::{Clock, StopToken};
use crate::wire::{
    CommandMsg, CycleMsg, HelloMsg, LateTorqueMsg, MAX_SUBSCRIBERS, PEER_BUFFER,
    PUBLISHER_MAX_LOANED, ProgressMsg, SUBSCRIBER_MAX_BORROWED, SnapshotMsg, StateMsg,
};
use domain::{Domain, NodeCounterError, RuntimeDirError};
pub use leftovers::{
    CleanReport, RemovedRun, RunCleanupFailure, remove_dead_runs, remove_run_leftovers,
};

/// The iceoryx2 service flavour: single-threaded inter-process ports.
pub type Ipc = ipc::Service;

/// The same inter-process ports, usable from any thread (each call behind a mutex): only the
/// link's ends, which publish from Zenoh's own thread. Same shared memory and layout as [`Ipc`]
/// (iceoryx2 0.10 differs only in the in-process locking policy), so their peers use `Ipc`.
pub type IpcThreadsafe = ipc_threadsafe::Service;

/// What every flavour here is.
pub use iceoryx2::service::Service as Flavour;

/// Everything that names one run's shared-memory objects. Two runs with different ids never
/// meet: the id names the run's private iceoryx2 domain (see [`domain`]) and is part of every
/// service name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunNames {
    pub run_id: String,
}

/// A run id that is not usable as a file name.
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

    /// A fresh id: the process id and 48 random bits, unique per run and per test. (The run's
    /// domain gets its own random salt besides, whatever the id.)
    pub fn unique() -> Self {
        let mut random = [0u8; 6];
        if getrandom::fill(&mut random).is_err() {
            // Uniqueness is all the id needs; the clock gives it if the OS RNG does not.
            let nanos = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos());
            random.copy_from_slice(&nanos.to_le_bytes()[..6]);
        }
        let random: String = random.iter().map(|b| format!("{b:02x}")).collect();
        Self {
            run_id: format!("{}-{random}", std::process::id()),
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

    /// The controller's snapshots (controller → logger, [`crate::wire::SnapshotMsg`], optional).
    pub fn snapshot(&self) -> String {
        self.service("snapshot")
    }

    /// The start-up handshake (controller → plant, [`crate::wire::HelloMsg`]).
    pub fn hello(&self) -> String {
        self.service("hello")
    }

    /// What every service name of the run starts with: `anpid/<run id>/`.
    pub fn service_prefix(&self) -> String {
        self.service("")
    }

    /// The iceoryx2 root path of this run's domain (the per-user directory's `iceoryx2/`).
    pub fn iceoryx_root(&self) -> Result<PathBuf, IpcSetupError> {
        Ok(domain::domain(&self.run_id)?.iceoryx_root)
    }

    /// Makes the run's domain ready for a process that is not anpid's (a foreign controller):
    /// joins it and creates its node counter privately, as [`create_node`] does, so that the
    /// foreign process's iceoryx2 opens a private counter instead of creating a world-writable
    /// one.
    pub fn prepare_domain(&self) -> Result<(), IpcSetupError> {
        let domain = domain::join(&self.run_id)?;
        let config = config_for(&domain, &self.run_id)?;
        let counter_error = |source| IpcSetupError::NodeCounter {
            run_id: self.run_id.clone(),
            source,
        };
        create_private_node_counter(&config).map_err(counter_error)?;
        domain::secure_node_counter(&domain.prefix, true).map_err(counter_error)?;
        Ok(())
    }

    /// The iceoryx2 file prefix of this run (its isolation domain), drawn at random by the
    /// first process that needs it and kept in the run file of this user's runtime directory.
    pub fn prefix(&self) -> Result<String, IpcSetupError> {
        Ok(domain::domain(&self.run_id)?.prefix)
    }

    /// The iceoryx2 configuration of this run's domain.
    pub fn iceoryx_config(&self) -> Result<iceoryx2::config::Config, IpcSetupError> {
        config_for(&domain::domain(&self.run_id)?, &self.run_id)
    }
}

/// A publish-subscribe or event open failure.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    #[error(transparent)]
    PublishSubscribe(PublishSubscribeOpenError),
    #[error(transparent)]
    Event(EventOpenError),
}

/// A port creation failure, by kind of port.
#[derive(Debug, thiserror::Error)]
pub enum PortError {
    #[error(transparent)]
    Publisher(PublisherCreateError),
    #[error(transparent)]
    Subscriber(SubscriberCreateError),
    #[error(transparent)]
    Notifier(NotifierCreateError),
    #[error(transparent)]
    Listener(ListenerCreateError),
}

/// Why the iceoryx2 side could not be set up or cleaned up. One variant per step, each naming
/// the object; the iceoryx2 error is the source.
#[derive(Debug, thiserror::Error)]
pub enum IpcSetupError {
    #[error("cannot use the per-user runtime directory")]
    RuntimeDir(#[from] RuntimeDirError),
    #[error("iceoryx2 does not accept `{value}` as the {what} of run `{run_id}`")]
    Name {
        run_id: String,
        what: &'static str,
        value: String,
        #[source]
        source: SemanticStringError,
    },
    #[error("`{service}` is not a valid iceoryx2 service name")]
    ServiceName {
        service: String,
        #[source]
        source: ServiceNameError,
    },
    #[error("run `{run_id}` cannot use its node counter")]
    NodeCounter {
        run_id: String,
        #[source]
        source: NodeCounterError,
    },
    #[error("cannot create iceoryx2 node `{node}` of run `{run_id}` under {root}")]
    Node {
        node: String,
        run_id: String,
        root: PathBuf,
        #[source]
        source: NodeCreationFailure,
    },
    #[error("cannot create service `{service}`")]
    CreateService {
        service: String,
        #[source]
        source: PublishSubscribeCreateError,
    },
    #[error("cannot create event service `{service}`")]
    CreateEvent {
        service: String,
        #[source]
        source: EventCreateError,
    },
    #[error(
        "the service `{service}` exists with another message type than this build's `{expected}` (a process of another anpid build?)"
    )]
    IncompatibleTypes {
        service: String,
        expected: &'static str,
        #[source]
        source: PublishSubscribeOpenError,
    },
    #[error("cannot open service `{service}` of run `{run_id}`")]
    OpenService {
        service: String,
        run_id: String,
        #[source]
        source: OpenError,
    },
    #[error(
        "service `{service}` did not appear within {timeout_ms} ms (is the plant of run `{run_id}` running, as this user, with the iceoryx2 root {root}?)"
    )]
    OpenTimeout {
        service: String,
        run_id: String,
        timeout_ms: u64,
        root: String,
        #[source]
        source: OpenError,
    },
    #[error("interrupted while waiting for service `{service}` of run `{run_id}`")]
    Interrupted { service: String, run_id: String },
    #[error("cannot create a {port} port on `{service}`")]
    Port {
        service: String,
        port: &'static str,
        #[source]
        source: PortError,
    },
    #[error("cannot list the iceoryx2 nodes of run `{run_id}`")]
    ListNodes {
        run_id: String,
        #[source]
        source: NodeListFailure,
    },
    #[error("run `{run_id}` still has a live process: its shared memory stays")]
    RunLive { run_id: String },
    #[error("{count} files of run `{run_id}` could not be removed, e.g. {first}")]
    Remaining {
        run_id: String,
        count: usize,
        first: PathBuf,
    },
}

impl IpcSetupError {
    /// A termination signal ended the setup: the wait for a service, or a call into iceoryx2
    /// that the signal interrupted (`EventOpenError::Interrupt`, an `EINTR`). The process was
    /// asked to stop; it did not fail.
    pub fn is_interruption(&self) -> bool {
        matches!(self, Self::Interrupted { .. })
            || crate::platform::signals::termination_requested()
    }

    /// True when the service is not ready yet: it does not exist, or its creator has not
    /// finished creating it (iceoryx2's `HangsInCreation`, which a creator descheduled by a heavy
    /// load shows for a while). These are the only failures worth waiting out; a creator that
    /// died mid-creation still ends in [`IpcSetupError::OpenTimeout`] with that cause.
    fn service_not_ready(&self) -> bool {
        matches!(
            self,
            Self::OpenService {
                source: OpenError::PublishSubscribe(
                    PublishSubscribeOpenError::DoesNotExist
                        | PublishSubscribeOpenError::HangsInCreation
                ) | OpenError::Event(
                    EventOpenError::DoesNotExist | EventOpenError::HangsInCreation
                ),
                ..
            }
        )
    }
}

/// The iceoryx2 configuration of a domain: its prefix and the per-user root.
fn config_for(domain: &Domain, run_id: &str) -> Result<iceoryx2::config::Config, IpcSetupError> {
    let name_error = |what: &'static str, value: String| {
        let run_id = run_id.to_owned();
        move |source| IpcSetupError::Name {
            run_id,
            what,
            value,
            source,
        }
    };
    let mut config = iceoryx2::config::Config::default();
    config.global.prefix = FileName::new(domain.prefix.as_bytes())
        .map_err(name_error("iceoryx2 prefix", domain.prefix.clone()))?;
    let root = format!("{}/", domain.iceoryx_root.display());
    let root_path =
        Path::new(root.as_bytes()).map_err(name_error("iceoryx2 root path", root.clone()))?;
    config.global.set_root_path(&root_path);
    Ok(config)
}

/// Creates this process's node in the run's domain, joining the run (see [`domain`]). Signal
/// handling stays with the process (`crate::platform::signals::termination_requested`), not with
/// iceoryx2.
pub fn create_node(names: &RunNames, node_name: &str) -> Result<Node<Ipc>, IpcSetupError> {
    create_node_as::<Ipc>(names, node_name)
}

/// [`create_node`] of another flavour ([`IpcThreadsafe`]).
pub fn create_node_as<S: Flavour>(
    names: &RunNames,
    node_name: &str,
) -> Result<Node<S>, IpcSetupError> {
    iceoryx2::prelude::set_log_level(LogLevel::Error);
    let domain = domain::join(&names.run_id)?;
    let config = config_for(&domain, &names.run_id)?;
    let name = NodeName::new(node_name).map_err(|source| IpcSetupError::Name {
        run_id: names.run_id.clone(),
        what: "node name",
        value: node_name.to_owned(),
        source,
    })?;
    let counter_error = |source| IpcSetupError::NodeCounter {
        run_id: names.run_id.clone(),
        source,
    };
    create_private_node_counter(&config).map_err(counter_error)?;
    // Refuse a counter someone else made before iceoryx2 opens it.
    domain::secure_node_counter(&domain.prefix, false).map_err(counter_error)?;
    let node = NodeBuilder::new()
        .name(&name)
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<S>()
        .map_err(|source| IpcSetupError::Node {
            node: node_name.to_owned(),
            run_id: names.run_id.clone(),
            root: domain.iceoryx_root.clone(),
            source,
        })?;
    domain::secure_node_counter(&domain.prefix, true).map_err(counter_error)?;
    Ok(node)
}

/// `core::any::type_name` of iceoryx2 0.10's node counter payload.
const ICEORYX2_NODE_COUNTER_TYPE: &str = "iceoryx2::node::global_management_segment::State";

/// The layout of iceoryx2's node counter (`GlobalManagementSegment`'s private `State` in
/// `node/global_management_segment.rs`, 0.10.0): one atomic u32 of the same type.
#[derive(Debug, Default, ZeroCopySend)]
#[repr(C)]
struct NodeCounter {
    node_counter: iceoryx2_bb_concurrency::atomic::AtomicU32,
}

/// Creates the domain's node counter (`<prefix>node.<version>.global_mgmt`) before iceoryx2
/// does, with iceoryx2's own storage code but without its global access: iceoryx2 0.10 creates
/// it 0666 (`enable_global_access(true)`), and a `chmod` after the node's creation leaves it
/// writable by anyone for the rest of that creation (measured 0.3-38 ms on this loaded VM, enough
/// for a user watching /dev/shm to grab a descriptor). Created here it is 0200 while being
/// initialised and 0600 from then on; `NodeBuilder::create` opens it like any existing one.
/// Another process of the run being first is fine (`AlreadyExists`).
fn create_private_node_counter(config: &iceoryx2::config::Config) -> Result<(), NodeCounterError> {
    use iceoryx2_cal::dynamic_storage::{
        DynamicStorage, DynamicStorageBuilder, DynamicStorageCreateError,
    };
    use iceoryx2_cal::named_concept::{
        NamedConceptBuilder, NamedConceptConfiguration, NamedConceptMgmt,
    };
    type Storage = iceoryx2_cal::dynamic_storage::recommended::PersistentIpc<NodeCounter>;
    let version = iceoryx2_bb_elementary::package_version::PackageVersion::get();
    let mut suffix = config.global.node.global_mgmt_suffix;
    let version_part = format!(
        ".{}_{}_{}",
        version.major(),
        version.minor(),
        version.patch()
    );
    suffix
        .insert_bytes(0, version_part.as_bytes())
        .map_err(|source| NodeCounterError::Name { source })?;
    let mut storage_config = <Storage as NamedConceptMgmt>::Configuration::default()
        .prefix(&config.global.prefix)
        .suffix(&suffix)
        .path_hint(config.global.root_path());
    // The file name carries a hash of the payload's type name: iceoryx2's, not ours. (Should a
    // later iceoryx2 name it otherwise, iceoryx2 creates its own file next to this one and
    // `secure_node_counter` still restricts it; tests/ipc_security.rs checks there is one.)
    // SAFETY: only sets the type name the storage's file name is derived from.
    unsafe {
        <Storage as DynamicStorage<NodeCounter>>::__internal_set_type_name_in_config(
            &mut storage_config,
            ICEORYX2_NODE_COUNTER_TYPE,
        );
    }
    // SAFETY: a constant, valid file name (no slash, not empty).
    let name = unsafe { FileName::new_unchecked_const(b"node") };
    let created = <<Storage as DynamicStorage<NodeCounter>>::Builder<'_> as NamedConceptBuilder<
        Storage,
    >>::new(&name)
    .config(&storage_config)
    .has_ownership(false)
    .timeout(config.global.creation_timeout)
    .enable_global_access(false)
    .initializer(|counter, _| {
        counter.write(NodeCounter::default());
        true
    })
    .create();
    match created {
        Ok(_) | Err(DynamicStorageCreateError::AlreadyExists) => Ok(()),
        Err(source) => Err(NodeCounterError::Create { source }),
    }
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

/// Depth of the logger's snapshot buffer: a snapshot comes every `log.snapshot_interval_s`
/// (at least 1 ms), so 64 cover any drain stall of the logger but the longest; a snapshot the
/// buffer drops shows as a gap in [`crate::wire::SnapshotMsg::index`]. Fixed, so that the channel
/// maps about 1.2 MB (not counted by [`channels_shm_bytes`], which does not grow with it).
pub const SNAPSHOT_BUFFER: usize = 64;

/// The three pub-sub services plus their wake-up events.
pub struct Services<S: Flavour = Ipc> {
    pub state: PortFactory<S, StateMsg, ()>,
    pub command: PortFactory<S, CommandMsg, ()>,
    pub cycle: PortFactory<S, CycleMsg, ()>,
    /// Torques that were not on time (plant → logger).
    pub late: PortFactory<S, LateTorqueMsg, ()>,
    /// Always overflowing: a display must never hold the plant back.
    pub progress: PortFactory<S, ProgressMsg, ()>,
    /// The start-up handshake: each controller publishes one [`HelloMsg`] (history 1).
    pub hello: PortFactory<S, HelloMsg, ()>,
    /// The controller's snapshots, to the logger ([`SNAPSHOT_BUFFER`] deep, the run's
    /// overflow rule).
    pub snapshot: PortFactory<S, SnapshotMsg, ()>,
    pub state_event: iceoryx2::service::port_factory::event::PortFactory<S>,
    pub command_event: iceoryx2::service::port_factory::event::PortFactory<S>,
}

fn service_name(name: &str) -> Result<ServiceName, IpcSetupError> {
    ServiceName::new(name).map_err(|source| IpcSetupError::ServiceName {
        service: name.to_owned(),
        source,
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

fn create_failed(service: String) -> impl FnOnce(PublishSubscribeCreateError) -> IpcSetupError {
    move |source| IpcSetupError::CreateService { service, source }
}

fn create_event<S: Flavour>(
    node: &Node<S>,
    service: String,
) -> Result<EventFactory<S>, IpcSetupError> {
    node.service_builder(&service_name(&service)?)
        .event()
        .max_notifiers(2)
        .max_listeners(3)
        .create()
        .map_err(|source| IpcSetupError::CreateEvent { service, source })
}

/// The event half of a channel.
pub type EventFactory<S = Ipc> = iceoryx2::service::port_factory::event::PortFactory<S>;

/// The name iceoryx2 matches a payload type by.
fn type_name_of<T: ZeroCopySend>() -> &'static str {
    // SAFETY: `type_name` only returns the name the derive recorded; it has no preconditions.
    unsafe { <T as ZeroCopySend>::type_name() }
}

fn open_pubsub<S: Flavour, T: std::fmt::Debug + ZeroCopySend>(
    node: &Node<S>,
    names: &RunNames,
    service: String,
) -> Result<PortFactory<S, T, ()>, IpcSetupError> {
    node.service_builder(&service_name(&service)?)
        .publish_subscribe::<T>()
        .open()
        .map_err(|source| match source {
            PublishSubscribeOpenError::IncompatibleTypes => IpcSetupError::IncompatibleTypes {
                service,
                expected: type_name_of::<T>(),
                source,
            },
            _ => IpcSetupError::OpenService {
                service,
                run_id: names.run_id.clone(),
                source: OpenError::PublishSubscribe(source),
            },
        })
}

fn open_event<S: Flavour>(
    node: &Node<S>,
    names: &RunNames,
    service: String,
) -> Result<EventFactory<S>, IpcSetupError> {
    node.service_builder(&service_name(&service)?)
        .event()
        .open()
        .map_err(|source| IpcSetupError::OpenService {
            service,
            run_id: names.run_id.clone(),
            source: OpenError::Event(source),
        })
}

/// How often `Services::open` looks again for services that are not there yet.
const OPEN_RETRY: Duration = Duration::from_millis(5);

impl<S: Flavour> Services<S> {
    /// Creates every service with the full QoS. Only the plant calls this.
    pub fn create(node: &Node<S>, names: &RunNames, qos: Qos) -> Result<Self, IpcSetupError> {
        let state = pubsub_builder!(node, names.state(), StateMsg, qos, MAX_SUBSCRIBERS)
            .create()
            .map_err(create_failed(names.state()))?;
        let command = pubsub_builder!(node, names.command(), CommandMsg, qos, MAX_SUBSCRIBERS)
            .create()
            .map_err(create_failed(names.command()))?;
        let cycle = pubsub_builder!(node, names.cycle(), CycleMsg, qos, MAX_SUBSCRIBERS)
            .create()
            .map_err(create_failed(names.cycle()))?;
        let late = pubsub_builder!(node, names.late(), LateTorqueMsg, qos, MAX_SUBSCRIBERS)
            .create()
            .map_err(create_failed(names.late()))?;
        let progress = node
            .service_builder(&service_name(&names.progress())?)
            .publish_subscribe::<ProgressMsg>()
            .max_publishers(1)
            .max_subscribers(4)
            .history_size(1)
            .subscriber_max_buffer_size(2)
            .enable_safe_overflow(true)
            .create()
            .map_err(create_failed(names.progress()))?;
        let hello = node
            .service_builder(&service_name(&names.hello())?)
            .publish_subscribe::<HelloMsg>()
            .max_publishers(2)
            .max_subscribers(2)
            .history_size(1)
            .subscriber_max_buffer_size(2)
            .enable_safe_overflow(true)
            .create()
            .map_err(create_failed(names.hello()))?;
        let snapshot = node
            .service_builder(&service_name(&names.snapshot())?)
            .publish_subscribe::<SnapshotMsg>()
            .max_publishers(1)
            .max_subscribers(2)
            .max_nodes(8)
            .history_size(0)
            .subscriber_max_buffer_size(SNAPSHOT_BUFFER)
            .subscriber_max_borrowed_samples(SUBSCRIBER_MAX_BORROWED)
            .enable_safe_overflow(!qos.lossless)
            .create()
            .map_err(create_failed(names.snapshot()))?;
        let state_event = create_event(node, names.state())?;
        let command_event = create_event(node, names.command())?;
        Ok(Self {
            state,
            command,
            cycle,
            late,
            progress,
            hello,
            snapshot,
            state_event,
            command_event,
        })
    }

    /// Opens the services the plant created. Waits up to `timeout` for services that are not
    /// ready yet (the plant is starting), and no longer once termination is requested
    /// ([`IpcSetupError::Interrupted`]); any other failure (another message type, missing
    /// permissions, a corrupted service) is returned at once.
    pub fn open(
        node: &Node<S>,
        names: &RunNames,
        timeout: Duration,
    ) -> Result<Self, IpcSetupError> {
        let started = std::time::Instant::now();
        loop {
            let error = match Self::try_open(node, names) {
                Ok(services) => return Ok(services),
                Err(error) if error.service_not_ready() => error,
                Err(error) => return Err(error),
            };
            let IpcSetupError::OpenService {
                service, source, ..
            } = error
            else {
                return Err(error);
            };
            if crate::platform::signals::termination_requested() {
                return Err(IpcSetupError::Interrupted {
                    service,
                    run_id: names.run_id.clone(),
                });
            }
            if started.elapsed() >= timeout {
                return Err(IpcSetupError::OpenTimeout {
                    service,
                    run_id: names.run_id.clone(),
                    timeout_ms: timeout.as_millis() as u64,
                    root: node.config().global.root_path().to_string(),
                    source,
                });
            }
            std::thread::sleep(OPEN_RETRY);
        }
    }

    fn try_open(node: &Node<S>, names: &RunNames) -> Result<Self, IpcSetupError> {
        Ok(Self {
            state: open_pubsub(node, names, names.state())?,
            command: open_pubsub(node, names, names.command())?,
            cycle: open_pubsub(node, names, names.cycle())?,
            late: open_pubsub(node, names, names.late())?,
            progress: open_pubsub(node, names, names.progress())?,
            hello: open_pubsub(node, names, names.hello())?,
            snapshot: open_pubsub(node, names, names.snapshot())?,
            state_event: open_event(node, names, names.state())?,
            command_event: open_event(node, names, names.command())?,
        })
    }
}

fn port_error<E>(
    service: &str,
    port: &'static str,
    kind: fn(E) -> PortError,
) -> impl FnOnce(E) -> IpcSetupError {
    let service = service.to_owned();
    move |e| IpcSetupError::Port {
        service,
        port,
        source: kind(e),
    }
}

pub fn publisher<S: Flavour, T: std::fmt::Debug + ZeroCopySend>(
    factory: &PortFactory<S, T, ()>,
) -> Result<Publisher<S, T, ()>, IpcSetupError> {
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
        .map_err(port_error(
            &factory.name().to_string(),
            "publisher",
            PortError::Publisher,
        ))
}

pub fn subscriber<S: Flavour, T: std::fmt::Debug + ZeroCopySend>(
    factory: &PortFactory<S, T, ()>,
    buffer: usize,
) -> Result<Subscriber<S, T, ()>, IpcSetupError> {
    factory
        .subscriber_builder()
        .buffer_size(buffer)
        .create()
        .map_err(port_error(
            &factory.name().to_string(),
            "subscriber",
            PortError::Subscriber,
        ))
}

pub fn notifier<S: Flavour>(factory: &EventFactory<S>) -> Result<Notifier<S>, IpcSetupError> {
    factory.notifier_builder().create().map_err(port_error(
        &factory.name().to_string(),
        "notifier",
        PortError::Notifier,
    ))
}

pub fn listener<S: Flavour>(factory: &EventFactory<S>) -> Result<Listener<S>, IpcSetupError> {
    factory.listener_builder().create().map_err(port_error(
        &factory.name().to_string(),
        "listener",
        PortError::Listener,
    ))
}

/// An iceoryx2 port call on a loop's path that failed, with iceoryx2's own error kept. It reads
/// as that error's `Debug` text (what every log and report has always shown), and keeps it as a
/// value rather than as a further cause, so that a chain of causes prints it once.
#[derive(Debug, thiserror::Error)]
pub enum TransferFailure {
    #[error("{0:?}")]
    Send(iceoryx2::port::SendError),
    #[error("{0:?}")]
    Receive(iceoryx2::port::ReceiveError),
    #[error("{0:?}")]
    Connect(iceoryx2::port::update_connections::ConnectionFailure),
}

impl From<iceoryx2::port::SendError> for TransferFailure {
    fn from(error: iceoryx2::port::SendError) -> Self {
        Self::Send(error)
    }
}

impl From<iceoryx2::port::ReceiveError> for TransferFailure {
    fn from(error: iceoryx2::port::ReceiveError) -> Self {
        Self::Receive(error)
    }
}

impl From<iceoryx2::port::update_connections::ConnectionFailure> for TransferFailure {
    fn from(error: iceoryx2::port::update_connections::ConnectionFailure) -> Self {
        Self::Connect(error)
    }
}

/// Waits for the next sample on `subscriber` until `deadline_ns` on `clock` (CLOCK_MONOTONIC in
/// a real process: the event wait's timeout is real time), with the configured strategy.
/// Returns the sample's value, or None at the deadline — or earlier, once `stop` says so
/// (callers tell the two apart with it).
///
/// The event wait ends at the deadline within the timer's resolution: it polls the listener's
/// file descriptor with a nanosecond timeout ([`wait_readable`]), never iceoryx2's
/// `Listener::timed_wait`, whose socket receive timeout the kernel counts in scheduler ticks
/// (4 ms at HZ = 250) and which truncates a remaining time under 1 µs to "no timeout".
///
/// Real-time path: no allocation; syscalls are the clock, `sched_yield`, `ppoll` and the
/// listener's non-blocking drain.
pub fn receive_until<T: std::fmt::Debug + ZeroCopySend + Copy>(
    subscriber: &Subscriber<Ipc, T, ()>,
    listener: &Listener<Ipc>,
    strategy: WaitStrategy,
    deadline_ns: u64,
    clock: &impl Clock,
    stop: &impl StopToken,
) -> Result<Option<T>, iceoryx2::port::ReceiveError> {
    loop {
        if let Some(sample) = subscriber.receive()? {
            return Ok(Some(*sample));
        }
        let now = clock.now_ns();
        if now >= deadline_ns || stop.stop_requested() {
            return Ok(None);
        }
        match strategy {
            WaitStrategy::Spin => std::hint::spin_loop(),
            WaitStrategy::Yield => rustix::thread::sched_yield(),
            WaitStrategy::Event => {
                // Consume what is pending first: iceoryx2's notifier sends no wake-up while the
                // listener's state still says "notified", so a stale state would leave the poll
                // below deaf to this cycle's sample. The drain may take the wake-up of a sample
                // already queued: look again before blocking.
                let _ = listener.try_wait(|_| {});
                if let Some(sample) = subscriber.receive()? {
                    return Ok(Some(*sample));
                }
                let remaining_ns = deadline_ns.saturating_sub(clock.now_ns());
                if remaining_ns == 0 {
                    continue;
                }
                // A failed or interrupted wait is retried by the loop; the deadline bounds it.
                let _ = wait_readable(listener, remaining_ns.min(EVENT_WAIT_SLICE_NS));
            }
        }
    }
}

/// Longest single event wait inside [`receive_until`]: a termination request is seen at least
/// this often, whether or not the signal interrupts the wait.
const EVENT_WAIT_SLICE_NS: u64 = 10_000_000;

/// Blocks until `listener` has a notification or `timeout_ns` (> 0) has passed: `ppoll` on its
/// file descriptor, whose timeout is a high-resolution timer (nanoseconds, no tick rounding).
/// Returns whether the descriptor became readable. The notification is not consumed.
pub fn wait_readable(listener: &Listener<Ipc>, timeout_ns: u64) -> rustix::io::Result<bool> {
    // SAFETY: the descriptor belongs to `listener`, which iceoryx2 keeps open for the port's
    // whole life; the borrow below ends before this function returns, while `listener` is
    // borrowed.
    let fd =
        unsafe { std::os::fd::BorrowedFd::borrow_raw(listener.file_descriptor().native_handle()) };
    let mut fds = [rustix::event::PollFd::from_borrowed_fd(
        fd,
        rustix::event::PollFlags::IN,
    )];
    let timeout = crate::platform::rt::timespec_from_ns(timeout_ns);
    Ok(rustix::event::poll(&mut fds, Some(&timeout))? > 0)
}
