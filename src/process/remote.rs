//! The controller on another host (issue 21), over Zenoh, without a second loop: each end
//! bridges the run's iceoryx2 services to the link, so the plant, the logger and the
//! controller run the code they run on one machine.
//!
//! - **Workstation** ([`serve_workstation`]): started by `anpid run --controller-at` in the
//!   controller's place (as a foreign controller is, so the launcher's supervision, summaries
//!   and report are the ones of `--controller-cmd`). It proves the secret, then forwards every
//!   state to the host and every command and the controller's handshake back.
//! - **Controller host** ([`ControllerHost`]): answers offers, one run at a time; for an
//!   accepted run it creates the run's services in a domain of its own (so the only path between
//!   the ends is the link, even on one machine), starts the controller process on them, and
//!   bridges.
//!
//! Every sample carries the run's tag and a sequence number ([`crate::link::sequence`]) and is
//! sealed with the run's key ([`crate::link::auth::LinkKey`], derived from the secret by both
//! ends): a duplicate is never forwarded twice, a restarted peer's samples are refused, and a
//! sample forged by a party without the secret is refused and counted.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use zenoh::Wait as _;

use crate::config::{Config, RemoteController, WaitStrategy};
use crate::ipc::{self, IpcThreadsafe, RunNames, Services};
use crate::link::auth::{self, LinkKey, Nonce, Secret};
use crate::link::frame;
use crate::link::handshake::{
    self, HostAnswer, HostSide, HostVerdict, Offer, ProofOrRefusal, Refusal, Refused,
    WorkstationAnswer, WorkstationSide,
};
use crate::link::sequence::{SequenceCheck, SequenceCounts};
use crate::link::session::{self, Endpoint, keys};
use crate::timing::clock::{Clock, StopToken};
use crate::timing::clock_offset::{self, Exchange, OffsetEstimate};
use crate::wire::{CommandMsg, HelloMsg, SnapshotMsg, StateMsg, kind};

/// Why a remote run could not be bridged.
#[derive(Debug, thiserror::Error)]
pub enum RemoteError {
    #[error(transparent)]
    Session(#[from] session::SessionError),
    #[error(
        "the controller host at {endpoint} did not answer within {waited_ms} ms (is `anpid controller-host` listening there, on the same protocol, and over quic/ does it accept this end's certificate?)"
    )]
    NoAnswer { endpoint: String, waited_ms: u64 },
    #[error("the run was refused: {0}")]
    Refused(Refusal),
    #[error("the link failed: {reason}")]
    Link { reason: String },
    #[error(transparent)]
    Ipc(#[from] ipc::IpcSetupError),
    #[error("iceoryx2 {operation} failed")]
    Transfer {
        operation: &'static str,
        #[source]
        source: ipc::TransferFailure,
    },
    #[error("cannot prepare the run on the controller host")]
    Prepare(#[source] std::io::Error),
    #[error("the run's configuration from the workstation is not valid here")]
    Config(#[source] crate::config::ConfigError),
    #[error("cannot start the controller")]
    Spawn(#[source] crate::process::launcher::SpawnError),
    #[error("cannot draw a nonce")]
    Random(#[source] getrandom::Error),
    #[error("cannot estimate the controller host's clock offset")]
    Clock(#[source] crate::timing::clock_offset::OffsetError),
    #[error("the controller host was stopped")]
    HostStopped,
    /// The host's controller did not end as a run's controller should (its log is in the
    /// served run's directory).
    #[error("the controller {how}")]
    ControllerEnded { how: String },
    #[error("interrupted while connecting to the controller host; nothing ran")]
    Interrupted,
    #[error(transparent)]
    SecretFile(#[from] auth::SecretFileError),
    #[error(
        "the run's [run.remote] holds no valid handshake nonces (`workstation_nonce`, `host_nonce`): it was not made by `anpid run --controller-at` of this version"
    )]
    NoNonces,
    #[error(
        "the controller host at {endpoint} answered a ping with a pong not sealed with this secret"
    )]
    ForgedPong { endpoint: String },
    #[error(
        "the controller host at {endpoint} refused the pings: they are not sealed with its secret (--secret-file differs)"
    )]
    PingRefused { endpoint: String },
    #[error(
        "the run's configuration has no [run.remote]: `anpid run --controller-at` starts this end"
    )]
    NotRemote,
    #[error(
        "the controller host at {endpoint} is not serving run {run_id} (no subscriber for its states after {waited_ms} ms): it may have ended the run or restarted"
    )]
    NotServing {
        endpoint: String,
        run_id: String,
        waited_ms: u64,
    },
}

fn link_error(e: impl std::fmt::Display) -> RemoteError {
    RemoteError::Link {
        reason: e.to_string(),
    }
}

fn transfer(operation: &'static str) -> impl FnOnce(ipc::TransferFailure) -> RemoteError {
    move |source| RemoteError::Transfer { operation, source }
}

/// Whether a forwarder takes each sample once ([`SequenceCheck`]) or every copy (the hello,
/// which the host repeats under one number until the workstation shows it is there).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Checked {
    Yes,
    EveryCopy,
}

/// What a [`Forwarder`] has done so far.
#[derive(Debug, Default)]
struct Progress {
    counts: SequenceCounts,
    forwarded: u64,
    last_taken: Option<Instant>,
    /// A message that ends the stream was forwarded.
    ended: bool,
    /// The iceoryx2 side failed; nothing more is forwarded.
    failure: Option<RemoteError>,
}

/// The run's ports a forwarder publishes into, and its tally, behind one lock.
struct ForwardState<T: frame::Plain + std::fmt::Debug + iceoryx2::prelude::ZeroCopySend> {
    publisher: iceoryx2::port::publisher::Publisher<IpcThreadsafe, T, ()>,
    notifier: Option<iceoryx2::port::notifier::Notifier<IpcThreadsafe>>,
    check: SequenceCheck,
    on_taken: Box<dyn FnMut(T) -> T + Send>,
    progress: Progress,
}

/// One direction of the link into this end's iceoryx2 services, done on Zenoh's own thread as
/// each sample arrives: decode and check it, publish it, wake its reader. No thread of ours
/// sits between Zenoh and the run's shared memory, so a sample costs no extra wake-up (each one
/// is tens of µs on a VM). The lock is taken by that thread and by [`Self::progress`] only.
struct Forwarder<T: frame::Plain + std::fmt::Debug + iceoryx2::prelude::ZeroCopySend> {
    state: Arc<std::sync::Mutex<ForwardState<T>>>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

impl<T: frame::Plain + std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + Send> Forwarder<T> {
    /// Forwards the samples of `key_expr` sealed with `link_key` to `publisher` (and wakes
    /// `notifier`'s listener), each first passed through `on_taken`; `ends` tells the one that
    /// ends the stream.
    #[allow(clippy::too_many_arguments)]
    fn on_arrival(
        session: &zenoh::Session,
        key_expr: String,
        link_key: LinkKey,
        publisher: iceoryx2::port::publisher::Publisher<IpcThreadsafe, T, ()>,
        notifier: Option<iceoryx2::port::notifier::Notifier<IpcThreadsafe>>,
        checked: Checked,
        on_taken: impl FnMut(T) -> T + Send + 'static,
        ends: fn(&T) -> bool,
    ) -> Result<Self, RemoteError>
    where
        iceoryx2::port::publisher::Publisher<IpcThreadsafe, T, ()>: Send,
    {
        let state = Arc::new(std::sync::Mutex::new(ForwardState {
            publisher,
            notifier,
            check: SequenceCheck::new(link_key.run_tag()),
            on_taken: Box::new(on_taken),
            progress: Progress::default(),
        }));
        let shared = state.clone();
        let subscriber = session
            .declare_subscriber(key_expr)
            .callback(move |sample| {
                let Ok(mut guard) = shared.lock() else {
                    return;
                };
                let ForwardState {
                    publisher,
                    notifier,
                    check,
                    on_taken,
                    progress,
                } = &mut *guard;
                if progress.failure.is_some() {
                    return;
                }
                let bytes = sample.payload().to_bytes();
                let (header, message) = match frame::decode::<T>(&link_key, &bytes) {
                    Ok(decoded) => decoded,
                    Err(why) => {
                        check.refuse(why);
                        return;
                    }
                };
                if checked == Checked::Yes
                    && !check.admit(header.run_tag, header.sequence).is_taken()
                {
                    return;
                }
                let message = on_taken(message);
                if let Err(e) = publisher.send_copy(message) {
                    progress.failure = Some(transfer("send")(e.into()));
                    return;
                }
                if let Some(notifier) = notifier {
                    let _ = notifier.notify();
                }
                progress.forwarded += 1;
                progress.last_taken = Some(Instant::now());
                progress.ended |= ends(&message);
            })
            .wait()
            .map_err(link_error)?;
        Ok(Self {
            state,
            _subscriber: subscriber,
        })
    }

    /// What it has done so far (a failure is handed over once).
    fn progress(&self) -> Progress {
        let Ok(mut guard) = self.state.lock() else {
            return Progress {
                failure: Some(link_error("a forwarder panicked")),
                ..Progress::default()
            };
        };
        let ForwardState {
            check, progress, ..
        } = &mut *guard;
        Progress {
            counts: check.counts(),
            forwarded: progress.forwarded,
            last_taken: progress.last_taken,
            ended: progress.ended,
            failure: progress.failure.take(),
        }
    }
}

/// The identity the controller host answers with: this build's
/// ([`handshake::own_identity`]). The fault tests make a host claim another build
/// (`ANPID_TEST_FAULT`: `other_version=N` appends `+N` to the version, `other_layout=N` flips
/// the layout hash's bits in N), as a host of another build would.
fn host_identity() -> handshake::Identity {
    let mut identity = handshake::own_identity();
    if let Some(other) = crate::process::test_fault("other_version") {
        identity.version.push_str(&format!("+{other}"));
    }
    identity.layout_hash ^= crate::process::test_fault("other_layout").unwrap_or(0);
    identity
}

/// How long a Zenoh session may take to reach the controller host before a new one is opened in
/// its place. Over UDP, a session whose opening lost or doubled a datagram never opens (Zenoh
/// 1.10 sends its opening once); a new session is a new socket and a new opening.
const SESSION_TRY: Duration = Duration::from_secs(3);

/// The workstation's end of a run's link: the session and the states' publisher.
struct WorkstationLink {
    session: zenoh::Session,
    states: zenoh::pubsub::Publisher<'static>,
}

impl WorkstationLink {
    fn open(remote: &crate::config::RemoteController, key: &LinkKey) -> Result<Self, RemoteError> {
        let session = session::open(
            &Endpoint::Connect(remote.endpoint.clone()),
            remote.zenoh_config.as_deref(),
        )?;
        let states = session::loop_publisher(&session, keys::data(key.run_tag(), "state"))
            .map_err(link_error)?;
        Ok(Self { session, states })
    }
}

/// One query to the controller host: its first reply's bytes.
fn ask(
    session: &zenoh::Session,
    key: &str,
    payload: Vec<u8>,
    endpoint: &str,
    timeout: Duration,
    stop: &dyn StopToken,
) -> Result<Vec<u8>, RemoteError> {
    let no_answer = || RemoteError::NoAnswer {
        endpoint: endpoint.to_owned(),
        waited_ms: timeout.as_millis() as u64,
    };
    let started = Instant::now();
    // The session connects in the background: ask again until the host's queryable answers.
    while started.elapsed() < timeout {
        if stop.stop_requested() {
            return Err(RemoteError::Interrupted);
        }
        let replies = session
            .get(key)
            .payload(payload.clone())
            .timeout(Duration::from_millis(500))
            .wait()
            .map_err(link_error)?;
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                return Ok(sample.payload().to_bytes().into_owned());
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Err(no_answer())
}

/// What the workstation's end did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WorkstationOutcome {
    pub states_sent: u64,
    pub commands: SequenceCounts,
}

/// Where the workstation finds the controller host, and what it proves with.
#[derive(Debug)]
pub struct HostAddress<'a> {
    /// The host's Zenoh endpoint (`tcp/ADDR:PORT`).
    pub endpoint: &'a str,
    pub zenoh_file: Option<&'a Path>,
    pub secret: &'a Secret,
    /// The secret's file, for the record.
    pub secret_file: &'a Path,
}

/// Clock exchanges at connect: enough for the minimum-round-trip filter to find a quiet one.
pub const CLOCK_EXCHANGES: usize = 16;

/// The workstation's side of the handshake, made by `anpid run --controller-at` before any
/// process of the run starts: the clock exchanges, then the offer, the host's challenge, the
/// proof and the host's verdict. On `Ok` the host serves run `run_id` (configured by
/// `config_toml`, the run's own) and waits for its states; the result is what the log records.
pub fn connect(
    run_id: &str,
    config_toml: String,
    host: &HostAddress<'_>,
    timeout: Duration,
    clock: &impl Clock,
    stop: &dyn StopToken,
) -> Result<RemoteController, RemoteError> {
    let endpoint = host.endpoint;
    // The first answer also proves that the session is up; a session that gets none within a
    // try is given up for a new one.
    let started = Instant::now();
    let session = loop {
        let session = session::open(&Endpoint::Connect(endpoint.to_owned()), host.zenoh_file)?;
        let left = timeout.saturating_sub(started.elapsed());
        match ask(
            &session,
            keys::CLOCK,
            Vec::new(),
            endpoint,
            left.min(SESSION_TRY),
            stop,
        ) {
            Ok(_) => break session,
            Err(RemoteError::NoAnswer { .. }) if started.elapsed() < timeout => {}
            Err(RemoteError::NoAnswer { .. }) => {
                return Err(RemoteError::NoAnswer {
                    endpoint: endpoint.to_owned(),
                    waited_ms: timeout.as_millis() as u64,
                });
            }
            Err(other) => return Err(other),
        }
    };
    let side = WorkstationSide {
        secret: host.secret,
        identity: handshake::own_identity(),
        run_id: run_id.to_owned(),
        nonce: auth::fresh_nonce().map_err(RemoteError::Random)?,
    };
    let mut exchanges = Vec::with_capacity(CLOCK_EXCHANGES);
    let workstation_nonce = side.nonce;
    for _ in 0..CLOCK_EXCHANGES {
        let sent_ns = clock.now_ns();
        let answer = ask(&session, keys::CLOCK, Vec::new(), endpoint, timeout, stop)?;
        let received_ns = clock.now_ns();
        if let Some((remote_received_ns, remote_sent_ns)) = decode_clock(&answer) {
            exchanges.push(Exchange {
                sent_ns,
                remote_received_ns,
                remote_sent_ns,
                received_ns,
            });
        }
    }
    let estimate = clock_offset::estimate(&exchanges).map_err(RemoteError::Clock)?;
    let offer = Offer {
        config_toml,
        ..side.offer()
    };
    let answer = ask(&session, keys::OFFER, json(&offer), endpoint, timeout, stop)?;
    let answer: HostAnswer = serde_json::from_slice(&answer).map_err(link_error)?;
    let proof = match side.on_answer(&answer) {
        Ok(proof) => proof,
        Err(refusal) => {
            if matches!(answer, HostAnswer::Challenge(_)) {
                // The host learns why from us, and prints it too.
                let refused = WorkstationAnswer {
                    run_id: run_id.to_owned(),
                    outcome: ProofOrRefusal::Refused(Refused {
                        refusal: refusal.clone(),
                    }),
                };
                let _ = ask(
                    &session,
                    keys::PROOF,
                    json(&refused),
                    endpoint,
                    timeout,
                    stop,
                );
            }
            return Err(RemoteError::Refused(refusal));
        }
    };
    let HostAnswer::Challenge(challenge) = answer else {
        unreachable!("a proof answers a challenge")
    };
    let verdict = ask(
        &session,
        keys::PROOF,
        json(&WorkstationAnswer {
            run_id: run_id.to_owned(),
            outcome: ProofOrRefusal::Proof(proof.to_vec()),
        }),
        endpoint,
        timeout,
        stop,
    )?;
    match serde_json::from_slice::<HostVerdict>(&verdict).map_err(link_error)? {
        HostVerdict::Serving => {}
        HostVerdict::Refused(refused) => return Err(RemoteError::Refused(refused.refusal)),
    }
    Ok(RemoteController {
        endpoint: endpoint.to_owned(),
        secret_file: host.secret_file.to_owned(),
        zenoh_config: host.zenoh_file.map(Path::to_owned),
        host_name: challenge.host_name,
        host_version: challenge.identity.version,
        host_controller_kind: match &challenge.controller_kind {
            Some(name) => Some(name.parse().map_err(|_| {
                link_error(format!(
                    "the controller host serves with an unknown controller `{name}`"
                ))
            })?),
            None => None,
        },
        host_controller_cmd: challenge.controller_cmd,
        clock_offset_ns: estimate.offset_ns,
        clock_offset_uncertainty_ns: estimate.uncertainty_ns,
        clock_round_trip_ns: estimate.round_trip_ns,
        clock_exchanges: estimate.exchanges,
        workstation_nonce: workstation_nonce.to_hex(),
        host_nonce: Nonce(challenge.nonce).to_hex(),
    })
}

/// The run's key on the link, derived again from the secret file and the handshake that
/// [`connect`] recorded in `remote`.
pub fn recorded_link_key(run_id: &str, remote: &RemoteController) -> Result<LinkKey, RemoteError> {
    let secret = auth::read_secret_file(&remote.secret_file)?;
    let (Some(workstation_nonce), Some(host_nonce)) = (
        Nonce::from_hex(&remote.workstation_nonce),
        Nonce::from_hex(&remote.host_nonce),
    ) else {
        return Err(RemoteError::NoNonces);
    };
    Ok(auth::Challenge {
        run_id,
        workstation_nonce,
        host_nonce,
    }
    .link_key(&secret))
}

/// The controller host's clock answer: when it received the query and when it answered.
fn encode_clock(received_ns: u64, sent_ns: u64) -> Vec<u8> {
    let mut bytes = received_ns.to_le_bytes().to_vec();
    bytes.extend_from_slice(&sent_ns.to_le_bytes());
    bytes
}

fn decode_clock(bytes: &[u8]) -> Option<(u64, u64)> {
    let received = u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?);
    let sent = u64::from_le_bytes(bytes.get(8..16)?.try_into().ok()?);
    Some((received, sent))
}

/// The offset `anpid run` measured at connect, as the log holds it.
pub fn recorded_offset(remote: &RemoteController) -> OffsetEstimate {
    OffsetEstimate {
        offset_ns: remote.clock_offset_ns,
        uncertainty_ns: remote.clock_offset_uncertainty_ns,
        round_trip_ns: remote.clock_round_trip_ns,
        exchanges: remote.clock_exchanges,
    }
}

/// The workstation's end of run `names` (`anpid link-workstation`, started in the
/// controller's place once [`connect`] was accepted): bridges the run's services to the
/// controller host of `config.run.remote` until the plant's end marker has gone over. The
/// controller's stamps come back on the plant's clock through the offset measured at connect.
pub fn serve_workstation(
    names: &RunNames,
    config: &Config,
    clock: &impl Clock,
    stop: &(impl StopToken + Sync),
) -> Result<WorkstationOutcome, RemoteError> {
    let remote = config.run.remote.as_ref().ok_or(RemoteError::NotRemote)?;
    let offset = recorded_offset(remote);
    let key = recorded_link_key(&names.run_id, remote)?;
    let tag = key.run_tag();
    // A state put before the host's subscriber is known here would go nowhere. A session
    // that shows no such subscriber within a try is given up for a new one.
    let connect = Duration::from_millis(config.loop_.connect_timeout_ms.max(1000));
    let started = Instant::now();
    let WorkstationLink { session, states } = loop {
        let link = WorkstationLink::open(remote, &key)?;
        let try_started = Instant::now();
        let matched = loop {
            let matching = link
                .states
                .matching_status()
                .wait()
                .map_err(link_error)?
                .matching();
            if matching || started.elapsed() > connect || stop.stop_requested() {
                break matching;
            }
            if try_started.elapsed() > SESSION_TRY {
                break false;
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        if matched {
            break link;
        }
        if started.elapsed() > connect || stop.stop_requested() {
            return Err(RemoteError::NotServing {
                endpoint: remote.endpoint.clone(),
                run_id: names.run_id.clone(),
                waited_ms: connect.as_millis() as u64,
            });
        }
    };

    // Back from the link: commands, the controller's hello and its snapshots, each forwarded
    // into the run's services as it arrives. The host repeats the hello until the first state
    // reaches it, and each repetition is forwarded: the plant's hello subscriber may connect
    // after the first one went out, and a publisher that sends nothing more never hands its
    // history to a subscriber that came later (the local controller resends too).
    let back_node = ipc::create_node_as::<IpcThreadsafe>(names, "link-back")?;
    let back = Services::open(
        &back_node,
        names,
        Duration::from_millis(config.loop_.connect_timeout_ms),
    )?;
    let commands = Forwarder::on_arrival(
        &session,
        keys::data(tag, "command"),
        key.clone(),
        ipc::publisher(&back.command)?,
        Some(ipc::notifier(&back.command_event)?),
        Checked::Yes,
        move |command| on_plant_clock(command, &offset),
        |_| false,
    )?;
    let hellos = Forwarder::on_arrival(
        &session,
        keys::data(tag, "hello"),
        key.clone(),
        ipc::publisher(&back.hello)?,
        None,
        Checked::EveryCopy,
        |hello: HelloMsg| hello,
        |_| false,
    )?;
    let snapshots = Forwarder::on_arrival(
        &session,
        keys::data(tag, "snapshot"),
        key.clone(),
        ipc::publisher(&back.snapshot)?,
        None,
        Checked::Yes,
        |snapshot: SnapshotMsg| snapshot,
        |_| false,
    )?;
    let node = ipc::create_node(names, "link")?;
    let services = Services::open(
        &node,
        names,
        Duration::from_millis(config.loop_.connect_timeout_ms),
    )?;
    let state_subscriber = ipc::subscriber(&services.state, crate::wire::PEER_BUFFER)?;
    let state_listener = ipc::listener(&services.state_event)?;
    let mut frame_bytes = Vec::with_capacity(frame::frame_bytes::<StateMsg>());
    let mut sequence = 0u64;
    let result = loop {
        let deadline = clock.now_ns() + 20_000_000;
        let received = ipc::receive_until(
            &state_subscriber,
            &state_listener,
            config.loop_.link_wait,
            deadline,
            clock,
            stop,
        );
        let state = match received {
            Ok(Some(state)) => state,
            Ok(None) if stop.stop_requested() => break Ok(()),
            Ok(None) => continue,
            Err(e) => break Err(transfer("receive(state)")(e.into())),
        };
        frame::encode(&key, sequence, &state, &mut frame_bytes);
        sequence += 1;
        if let Err(e) = states.put(frame_bytes.clone()).wait() {
            break Err(link_error(e));
        }
        if state.kind != kind::SAMPLE {
            break Ok(());
        }
    };
    // The controller's last commands may still be on their way.
    std::thread::sleep(Duration::from_millis(200));
    for forwarder in [commands.progress(), hellos.progress(), snapshots.progress()] {
        if let Some(failure) = forwarder.failure {
            return Err(failure);
        }
    }
    result?;
    Ok(WorkstationOutcome {
        states_sent: sequence,
        commands: commands.progress().counts,
    })
}

/// A command with the controller host's stamps moved onto the plant's clock (the plant's
/// own echo, `state_published_ns`, stays as it is; a missing stamp stays missing).
fn on_plant_clock(mut command: CommandMsg, offset: &OffsetEstimate) -> CommandMsg {
    let moved = |ns: u64| {
        if ns == 0 {
            0
        } else {
            offset.to_plant_ns(ns).max(1)
        }
    };
    command.state_received_ns = moved(command.state_received_ns);
    command.published_ns = moved(command.published_ns);
    command
}

/// A stamp of this host's clock as the fault tests' drifting clock reads it
/// (`ANPID_TEST_FAULT=clock_drift_ppm=N`: N ppm fast from the first stamp taken, as a host
/// whose crystal is off); without the fault, the stamp itself. 0 (missing) stays 0.
fn drifted(ns: u64) -> u64 {
    static DRIFT: std::sync::OnceLock<Option<(u64, u64)>> = std::sync::OnceLock::new();
    let Some((ppm, origin)) =
        *DRIFT.get_or_init(|| crate::process::test_fault("clock_drift_ppm").map(|ppm| (ppm, ns)))
    else {
        return ns;
    };
    if ns == 0 {
        return 0;
    }
    let gained = u128::from(ns.saturating_sub(origin)) * u128::from(ppm) / 1_000_000;
    ns.saturating_add(u64::try_from(gained).unwrap_or(u64::MAX))
}

/// A handshake message as the JSON that crosses (these types always serialize).
fn json(value: &impl serde::Serialize) -> Vec<u8> {
    serde_json::to_vec(value).unwrap_or_default()
}

/// An error and its causes, as one line.
fn chain_text(error: &dyn std::error::Error) -> String {
    let mut text = error.to_string();
    let mut source = error.source();
    while let Some(cause) = source {
        text.push_str(": ");
        text.push_str(&cause.to_string());
        source = cause.source();
    }
    text
}

/// What the controller host reports as it goes (the binary prints it, one line each).
#[derive(Debug, Clone, PartialEq)]
pub enum HostEvent {
    Listening {
        endpoint: String,
    },
    Refused {
        run_id: String,
        refusal: Refusal,
    },
    Serving {
        run_id: String,
        local_run_id: String,
    },
    Served {
        run_id: String,
        states: u64,
        outcome: String,
    },
}

/// The thread that serves one run: the states it forwarded, and how the run ended.
type RunBridge = std::thread::JoinHandle<(u64, Result<(), RemoteError>)>;

/// The event of a run whose bridge thread `handle` has ended (or is ending): `ended`, or its
/// error.
fn served(run_id: String, handle: RunBridge) -> Result<HostEvent, RemoteError> {
    let (states, outcome) = handle
        .join()
        .map_err(|_| link_error("a run's bridge panicked"))?;
    Ok(HostEvent::Served {
        run_id,
        states,
        outcome: match outcome {
            Ok(_) => "ended".to_owned(),
            Err(e) => chain_text(&e),
        },
    })
}

/// The controller host: `anpid controller-host`.
pub struct ControllerHost<'a> {
    pub endpoint: String,
    pub zenoh_file: Option<PathBuf>,
    pub secret: &'a Secret,
    /// A foreign controller for every run (`--controller-cmd`).
    pub controller_cmd: Option<String>,
    /// A built-in controller for every run (`--controller KIND`); None: each run's own.
    pub controller_kind: Option<crate::model::control::ControllerKind>,
    /// Where each served run's directory goes.
    pub out: PathBuf,
    /// The host's own `[rt.controller]` (its `--config`): pinning and priority are the
    /// target's to decide; the workstation decides the rest of the run.
    pub rt_controller: Option<crate::config::rt_settings::RtSettings>,
}

impl ControllerHost<'_> {
    /// Serves runs until `stop`.
    pub fn serve(
        &self,
        stop: &(impl StopToken + Sync),
        on_event: &mut dyn FnMut(HostEvent),
    ) -> Result<(), RemoteError> {
        let session = session::open(
            &Endpoint::Listen(self.endpoint.clone()),
            self.zenoh_file.as_deref(),
        )?;
        let offers = session
            .declare_queryable(keys::OFFER)
            .wait()
            .map_err(link_error)?;
        let proofs = session
            .declare_queryable(keys::PROOF)
            .wait()
            .map_err(link_error)?;
        // Answered on Zenoh's own thread, stamped as the query arrives: the turnaround is what
        // the offset's uncertainty must not include.
        let _clock = session
            .declare_queryable(keys::CLOCK)
            .callback(|query| {
                let clock = crate::platform::clock::MonotonicClock;
                let received_ns = drifted(clock.now_ns());
                let _ = query
                    .reply(
                        keys::CLOCK,
                        encode_clock(received_ns, drifted(clock.now_ns())),
                    )
                    .wait();
            })
            .wait()
            .map_err(link_error)?;
        // `anpid baseline --zenoh`: every ping answered at once with a command's bytes, on
        // Zenoh's own thread, as the loop's samples go (real-time priority, express). Only pings
        // sealed with this host's secret are answered (each id's key derived once), and the
        // pong is sealed with the same key and numbered as its ping.
        let echo_session = session.clone();
        let echo_secret = self.secret.clone();
        let echo_key: std::sync::Mutex<Option<(String, LinkKey)>> = std::sync::Mutex::new(None);
        let _echo = session
            .declare_subscriber(format!("{}/*", keys::PING))
            .callback(move |sample| {
                let Some(id) = sample.key_expr().as_str().rsplit('/').next() else {
                    return;
                };
                let Ok(mut cached) = echo_key.lock() else {
                    return;
                };
                let key = match &*cached {
                    Some((cached_id, key)) if cached_id == id => key.clone(),
                    _ => {
                        let key = LinkKey::for_pings(&echo_secret, id);
                        *cached = Some((id.to_owned(), key.clone()));
                        key
                    }
                };
                drop(cached);
                let bytes = sample.payload().to_bytes();
                let mut pong = Vec::with_capacity(frame::frame_bytes::<CommandMsg>());
                match frame::decode::<StateMsg>(&key, &bytes) {
                    Ok((header, _)) => {
                        frame::encode(&key, header.sequence, &CommandMsg::default(), &mut pong)
                    }
                    // Said, so that a wrong secret is one sentence rather than a time-out.
                    Err(_) => pong.extend_from_slice(PING_REFUSED),
                }
                let _ = echo_session
                    .put(format!("{}/{id}", keys::PONG), pong)
                    .priority(zenoh::qos::Priority::RealTime)
                    .express(true)
                    .congestion_control(zenoh::qos::CongestionControl::Block)
                    .wait();
            })
            .wait()
            .map_err(link_error)?;
        on_event(HostEvent::Listening {
            endpoint: self.endpoint.clone(),
        });
        let host_name = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|name| name.trim().to_owned())
            .unwrap_or_default();
        let side = HostSide {
            secret: self.secret,
            identity: host_identity(),
            host_name,
            controller_cmd: self.controller_cmd.clone(),
            controller_kind: self.controller_kind.map(|kind| kind.to_string()),
        };
        let stopping = Arc::new(AtomicBool::new(false));
        let mut handshakes = handshake::HostHandshakes::default();
        let mut serving: Option<(String, RunBridge)> = None;
        while !stop.stop_requested() {
            if let Some((run_id, handle)) = serving.take_if(|(_, h)| h.is_finished()) {
                handshakes.run_ended();
                on_event(served(run_id, handle)?);
            }
            if let Ok(Some(query)) = offers.try_recv() {
                let offer = query
                    .payload()
                    .map(|p| p.to_bytes().into_owned())
                    .and_then(|b| serde_json::from_slice::<Offer>(&b).ok());
                let serving_id = serving.as_ref().map(|(id, _)| id.as_str());
                if let Some(offer) = offer {
                    let run_id = offer.run_id.clone();
                    let answer = handshakes
                        .offer(&side, offer, auth::fresh_nonce, serving_id)
                        .map_err(RemoteError::Random)?;
                    if let Some(HostAnswer::Refused(refused)) = &answer {
                        on_event(HostEvent::Refused {
                            run_id,
                            refusal: refused.refusal.clone(),
                        });
                    }
                    if let Some(answer) = answer {
                        let _ = query
                            .reply(keys::OFFER, serde_json::to_vec(&answer).unwrap_or_default())
                            .wait();
                    }
                }
            }
            if let Ok(Some(query)) = proofs.try_recv() {
                let answer = query
                    .payload()
                    .map(|p| p.to_bytes().into_owned())
                    .and_then(|b| serde_json::from_slice::<WorkstationAnswer>(&b).ok());
                let run_id = answer
                    .as_ref()
                    .map(|a| a.run_id.clone())
                    .unwrap_or_default();
                let serving_id = serving.as_ref().map(|(id, _)| id.as_str());
                let verdict = match handshakes.proof(&side, answer, serving_id) {
                    handshake::ProofOutcome::Serve { offer, host_nonce } => {
                        let key = side.link_key(&offer, host_nonce);
                        let local = RunNames::unique();
                        on_event(HostEvent::Serving {
                            run_id: offer.run_id.clone(),
                            local_run_id: local.run_id.clone(),
                        });
                        let run_id = offer.run_id.clone();
                        let handle = self.start_run(&session, offer, key, local, &stopping);
                        serving = Some((run_id, handle));
                        HostVerdict::Serving
                    }
                    handshake::ProofOutcome::Answer { verdict, announce } => {
                        if let (true, HostVerdict::Refused(refused)) = (announce, &verdict) {
                            on_event(HostEvent::Refused {
                                run_id,
                                refusal: refused.refusal.clone(),
                            });
                        }
                        verdict
                    }
                };
                let _ = query
                    .reply(
                        keys::PROOF,
                        serde_json::to_vec(&verdict).unwrap_or_default(),
                    )
                    .wait();
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        // Stopped: the run being served ends first (its controller aborts, and the abort
        // reaches the workstation).
        if let Some((run_id, handle)) = serving.take() {
            stopping.store(true, Ordering::SeqCst);
            on_event(served(run_id, handle)?);
        }
        Ok(())
    }

    /// Serves `offer` as local run `local` on a thread of its own: the run's states come
    /// from the link, its commands go back.
    fn start_run(
        &self,
        session: &zenoh::Session,
        offer: Offer,
        key: LinkKey,
        local: RunNames,
        stopping: &Arc<AtomicBool>,
    ) -> RunBridge {
        let served = ServedRun {
            session: session.clone(),
            offer,
            key,
            local,
            out: self.out.clone(),
            controller_cmd: self.controller_cmd.clone(),
            controller_kind: self.controller_kind,
            rt_controller: self.rt_controller.clone(),
            stopping: stopping.clone(),
        };
        std::thread::spawn(move || {
            let mut forwarded = 0;
            let outcome = serve_run(&served, &mut forwarded);
            (forwarded, outcome)
        })
    }
}

/// A run the controller host accepted, and what serving it needs.
struct ServedRun {
    session: zenoh::Session,
    offer: Offer,
    /// The run's key on the link.
    key: LinkKey,
    local: RunNames,
    out: PathBuf,
    controller_cmd: Option<String>,
    controller_kind: Option<crate::model::control::ControllerKind>,
    rt_controller: Option<crate::config::rt_settings::RtSettings>,
    /// Set when the host is stopped.
    stopping: Arc<AtomicBool>,
}

/// One accepted run on the controller host. `forwarded` ends as the count of states it
/// forwarded to the controller, whether the run ended or failed (a failed run's line says how
/// far it got).
fn serve_run(run: &ServedRun, forwarded: &mut u64) -> Result<(), RemoteError> {
    let (session, offer, local) = (&run.session, &run.offer, &run.local);
    let key = &run.key;
    let tag = key.run_tag();
    let dir = run.out.join(format!("remote-{}", offer.run_id));
    std::fs::create_dir_all(&dir).map_err(RemoteError::Prepare)?;
    let config_path = dir.join("config.toml");
    let mut config = Config::from_text(
        &format!("the configuration of run {}", offer.run_id),
        &offer.config_toml,
        &[],
    )
    .map_err(RemoteError::Config)?;
    if let Some(rt) = &run.rt_controller {
        config.rt.controller = rt.clone();
    }
    if let Some(kind) = run.controller_kind {
        config.run.controller = kind;
    }
    std::fs::write(&config_path, config.to_toml()).map_err(RemoteError::Prepare)?;
    let node = ipc::create_node_as::<IpcThreadsafe>(local, "host")?;
    let services = Services::create(&node, local, ipc::Qos::for_config(&config))?;
    let first_state = Arc::new(AtomicBool::new(false));
    let states = {
        let first_state = first_state.clone();
        Forwarder::on_arrival(
            session,
            keys::data(tag, "state"),
            key.clone(),
            ipc::publisher(&services.state)?,
            Some(ipc::notifier(&services.state_event)?),
            Checked::Yes,
            move |state: StateMsg| {
                first_state.store(true, Ordering::SeqCst);
                state
            },
            |state| state.kind != kind::SAMPLE,
        )?
    };
    let mut controller = crate::process::launcher::spawn_remote_controller(
        local,
        &dir,
        &config_path,
        run.controller_cmd.as_deref(),
    )
    .map_err(RemoteError::Spawn)?;
    // The fault tests' forger (`ANPID_TEST_FAULT=forge_commands=1`): every command goes out a
    // second time, altered.
    let forge = crate::process::test_fault("forge_commands").is_some();
    // Commands and the handshake back: a thread with its own node.
    let done = Arc::new(AtomicBool::new(false));
    let back = {
        let (local, done, session, key) =
            (local.clone(), done.clone(), session.clone(), key.clone());
        let first_state = first_state.clone();
        let connect = Duration::from_millis(config.loop_.connect_timeout_ms);
        let link_wait = config.loop_.link_wait;
        std::thread::spawn(move || -> Result<(), RemoteError> {
            let node = ipc::create_node(&local, "host-back")?;
            let services = Services::open(&node, &local, connect)?;
            let commands = ipc::subscriber(&services.command, crate::wire::PEER_BUFFER)?;
            let command_listener = ipc::listener(&services.command_event)?;
            let hellos = ipc::subscriber(&services.hello, 2)?;
            let snapshots = ipc::subscriber(&services.snapshot, crate::ipc::SNAPSHOT_BUFFER)?;
            let snapshot_out = session::snapshot_publisher(&session, keys::data(tag, "snapshot"))
                .map_err(link_error)?;
            let mut snapshot_sequence = 0u64;
            let command_out = session::loop_publisher(&session, keys::data(tag, "command"))
                .map_err(link_error)?;
            let hello_out =
                session::loop_publisher(&session, keys::data(tag, "hello")).map_err(link_error)?;
            let clock = crate::platform::clock::MonotonicClock;
            let never = crate::timing::clock::StopAfter::never();
            let mut bytes = Vec::new();
            let mut sequence = 0u64;
            // The workstation's end subscribes after the handshake: the hello goes again
            // every 100 ms until the first state shows that it is there.
            let mut hello: Option<HelloMsg> = None;
            let mut hello_sent_ns = 0u64;
            while !done.load(Ordering::SeqCst) {
                while let Ok(Some(received)) = hellos.receive() {
                    hello = Some(*received);
                    hello_sent_ns = 0;
                }
                if let Some(hello) = &hello
                    && !first_state.load(Ordering::SeqCst)
                    && clock.now_ns().saturating_sub(hello_sent_ns) > 100_000_000
                {
                    frame::encode(&key, 0, hello, &mut bytes);
                    hello_out.put(bytes.clone()).wait().map_err(link_error)?;
                    hello_sent_ns = clock.now_ns();
                }
                while let Ok(Some(snapshot)) = snapshots.receive() {
                    frame::encode(&key, snapshot_sequence, &*snapshot, &mut bytes);
                    snapshot_sequence += 1;
                    snapshot_out.put(bytes.clone()).wait().map_err(link_error)?;
                }
                let deadline = clock.now_ns() + 10_000_000;
                let received = ipc::receive_until(
                    &commands,
                    &command_listener,
                    link_wait,
                    deadline,
                    &clock,
                    &never,
                )
                .map_err(|e| transfer("receive(command)")(e.into()))?;
                if let Some(mut command) = received {
                    command.state_received_ns = drifted(command.state_received_ns);
                    command.published_ns = drifted(command.published_ns);
                    frame::encode(&key, sequence, &command, &mut bytes);
                    sequence += 1;
                    command_out.put(bytes.clone()).wait().map_err(link_error)?;
                    if forge {
                        // A copy with its message altered and the seal kept, as a party
                        // without the key would forge it: refused at the other end.
                        bytes[frame::HEADER_BYTES] ^= 1;
                        command_out.put(bytes.clone()).wait().map_err(link_error)?;
                    }
                }
            }
            Ok(())
        })
    };
    // Without a state for this long the workstation is gone (its watchdog is the plant's);
    // the first state may take the run's start-up as well.
    let silence = Duration::from_millis(config.loop_.watchdog_ms.max(2000));
    let start_up = silence + Duration::from_millis(config.loop_.connect_timeout_ms.max(5000));
    let started = Instant::now();
    let result = loop {
        if run.stopping.load(Ordering::SeqCst) {
            // SIGTERM: the controller ends its loop with an abort, which goes back as any
            // command does.
            crate::process::launcher::signal_group(&controller, rustix::process::Signal::TERM);
            break Err(RemoteError::HostStopped);
        }
        std::thread::sleep(Duration::from_millis(20));
        let progress = states.progress();
        if let Some(failure) = progress.failure {
            break Err(failure);
        }
        if progress.ended {
            break Ok(());
        }
        let quiet = progress.last_taken.unwrap_or(started).elapsed();
        if quiet
            > if progress.forwarded == 0 {
                start_up
            } else {
                silence
            }
        {
            let c = progress.counts;
            break Err(link_error(format!(
                "no state from the workstation for {} ms ({} forwarded; {} missing, {} duplicates, {} too old, {} from another run, {} forged)",
                quiet.as_millis(),
                progress.forwarded,
                c.missing,
                c.duplicates,
                c.too_old,
                c.foreign,
                c.forged
            )));
        }
    };
    *forwarded = states.progress().forwarded;
    // The controller ends on the end marker; its last command goes back before the bridge.
    let ended = Instant::now();
    let mut exit = None;
    while ended.elapsed() < CONTROLLER_END {
        if let Ok(Some(status)) = controller.try_wait() {
            exit = Some(status);
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    crate::process::launcher::signal_group(&controller, rustix::process::Signal::KILL);
    let _ = controller.wait();
    // Its last command (an end or an abort) is read before the bridge stops.
    std::thread::sleep(Duration::from_millis(100));
    done.store(true, Ordering::SeqCst);
    let _ = back.join();
    // A run that ended is "ended" only if its controller did too; one that failed says why
    // it failed (its controller was then ended here).
    result.and_then(|()| match exit {
        Some(status) if status.success() => Ok(()),
        Some(status) => Err(RemoteError::ControllerEnded {
            how: crate::process::launcher::exit_text(status),
        }),
        None => Err(RemoteError::ControllerEnded {
            how: format!(
                "was still running {} ms after the run's end and was killed",
                CONTROLLER_END.as_millis()
            ),
        }),
    })
}

/// How long the host's controller has, after the run's end reached it, to end by itself.
const CONTROLLER_END: Duration = Duration::from_secs(2);

/// `anpid baseline --zenoh ENDPOINT`: the floor of the link to a controller host, a raw Zenoh
/// ping-pong with the loop's payloads (a state's frame out, a command's back) and the loop's
/// QoS, `cycles` times on a grid of `period_ns` (0: back to back), sealed with `secret` as the
/// host's echo requires. The pinger waits for each pong as the link's ends wait for their
/// samples (`loop.link_wait`): asleep in Zenoh's channel (`event`), or polling it and yielding
/// (`yield`), so that the floor and the loop are measured with the same CPUs awake. Round trips
/// in ns.
pub fn zenoh_ping(
    endpoint: &str,
    zenoh_file: Option<&Path>,
    secret: &Secret,
    period_ns: u64,
    cycles: u64,
    timeout: Duration,
    wait: WaitStrategy,
) -> Result<hdrhistogram::Histogram<u64>, RemoteError> {
    let session = session::open(&Endpoint::Connect(endpoint.to_owned()), zenoh_file)?;
    let nonce = auth::fresh_nonce().map_err(RemoteError::Random)?;
    let id = nonce.to_hex()[..16].to_owned();
    let key = LinkKey::for_pings(secret, &id);
    let pongs = session
        .declare_subscriber(format!("{}/{id}", keys::PONG))
        .with(zenoh::handlers::FifoChannel::new(64))
        .wait()
        .map_err(link_error)?;
    let pings =
        session::loop_publisher(&session, format!("{}/{id}", keys::PING)).map_err(link_error)?;
    let no_answer = || RemoteError::NoAnswer {
        endpoint: endpoint.to_owned(),
        waited_ms: timeout.as_millis() as u64,
    };
    let started = Instant::now();
    while !pings
        .matching_status()
        .wait()
        .map_err(link_error)?
        .matching()
    {
        if started.elapsed() > timeout {
            return Err(no_answer());
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let mut ping = Vec::with_capacity(frame::frame_bytes::<StateMsg>());
    let mut histogram = crate::platform::latency::new_latency_histogram();
    let clock = crate::platform::clock::MonotonicClock;
    let t0 = clock.now_ns() + 2_000_000;
    // The first pong can take the subscriber's declaration to reach the host: warm up.
    for k in 0..cycles + WARM_UP_PINGS {
        if period_ns > 0 {
            crate::platform::rt::sleep_until_ns(t0 + k * period_ns);
        }
        frame::encode(&key, k, &StateMsg::default(), &mut ping);
        let sent = clock.now_ns();
        pings.put(ping.clone()).wait().map_err(link_error)?;
        // A pong of an earlier ping (answered after its wait) is not this one's.
        loop {
            let pong = match wait {
                WaitStrategy::Event => pongs.recv_timeout(timeout),
                // `spin` is refused by the configuration; polled as `yield` were it not.
                WaitStrategy::Yield | WaitStrategy::Spin => {
                    let until = Instant::now() + timeout;
                    loop {
                        match pongs.try_recv() {
                            Ok(None) if Instant::now() < until => {
                                rustix::thread::sched_yield();
                            }
                            other => break other,
                        }
                    }
                }
            };
            match pong {
                Ok(Some(pong)) => {
                    let bytes = pong.payload().to_bytes();
                    match frame::decode::<CommandMsg>(&key, &bytes) {
                        Ok((header, _)) if header.sequence == k => break,
                        Ok(_) => {}
                        Err(_) if *bytes == *PING_REFUSED => {
                            return Err(RemoteError::PingRefused {
                                endpoint: endpoint.to_owned(),
                            });
                        }
                        Err(_) => {
                            return Err(RemoteError::ForgedPong {
                                endpoint: endpoint.to_owned(),
                            });
                        }
                    }
                }
                _ => return Err(no_answer()),
            }
        }
        if k >= WARM_UP_PINGS {
            let _ = histogram.record(clock.now_ns().saturating_sub(sent).max(1));
        }
    }
    Ok(histogram)
}

/// The echo's answer to a ping not sealed with its secret.
const PING_REFUSED: &[u8] = b"refused: not sealed with this host's secret";

/// Pings before the measured ones.
const WARM_UP_PINGS: u64 = 20;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_clock_answer_round_trips_and_a_short_one_is_refused() {
        let bytes = encode_clock(123, u64::MAX);
        assert_eq!(decode_clock(&bytes), Some((123, u64::MAX)));
        assert_eq!(decode_clock(&bytes[..15]), None);
    }

    #[test]
    fn the_controllers_stamps_move_onto_the_plants_clock_and_a_missing_one_stays_missing() {
        let offset = OffsetEstimate {
            offset_ns: 5_000,
            uncertainty_ns: 100,
            round_trip_ns: 200,
            exchanges: 16,
        };
        let command = CommandMsg {
            state_published_ns: 1_000,
            state_received_ns: 7_000,
            published_ns: 0,
            ..CommandMsg::default()
        };
        let moved = on_plant_clock(command, &offset);
        // The plant's own echo is untouched; the host's receive stamp is 5 µs earlier here.
        assert_eq!(moved.state_published_ns, 1_000);
        assert_eq!(moved.state_received_ns, 2_000);
        assert_eq!(moved.published_ns, 0);
        // A stamp that would fall before the plant's epoch stays a stamp (1), not "missing".
        let early = CommandMsg {
            state_received_ns: 10,
            ..CommandMsg::default()
        };
        assert_eq!(on_plant_clock(early, &offset).state_received_ns, 1);
    }
}
