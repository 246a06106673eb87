//! The message layouts on shared memory, defined once for every process and for the log's
//! checks: `#[repr(C)]`, plain values only (no pointers), and a versioned iceoryx2 type name —
//! iceoryx2 matches types by name and size but not by field layout, so a layout change must
//! change the name (`.v2`, …). Also the depths and counts the channels are built with and the
//! shared memory they map ([`channels_shm_bytes`]), which the configuration's checks bound.
//! How the processes fill and read these messages is [`crate::ipc::messages`].
//!
//! May use: [`crate::model`].

use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

use crate::model::control::signals::Signals;

/// Timestamps of one control cycle, all `CLOCK_MONOTONIC` ns ([`crate::platform::rt::now_ns`]); 0 means
/// "did not happen" (e.g. a torque that never arrived).
///
/// Plain `u64` fields, `repr(C)`, no padding: it is embedded as-is in shared-memory messages.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CycleStamps {
    /// The deadline the plant's wait was programmed for.
    pub scheduled_ns: u64,
    /// When the plant's wait returned.
    pub wake_ns: u64,
    /// When the plant published the state.
    pub state_published_ns: u64,
    /// When the controller received the state.
    pub state_received_ns: u64,
    /// When the controller published the torque.
    pub torque_published_ns: u64,
    /// When the plant received the torque.
    pub torque_received_ns: u64,
}

// SAFETY: CycleStamps is #[repr(C)] and holds only u64 fields: no pointers, no padding, valid
// for every bit pattern, so it may be shared between processes.
unsafe impl ZeroCopySend for CycleStamps {}

/// What a message stands for.
pub mod kind {
    /// A sample of the running loop.
    pub const SAMPLE: u32 = 0;
    /// The sender has finished; `cycle` is the number of cycles it completed.
    pub const END: u32 = 1;
    /// The sender is giving up; `cycle` is the cycle at which it failed.
    pub const ABORT: u32 = 2;
}

/// Plant → controller, logger: the state at tick k.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("anpid::StateMsg.v2")]
pub struct StateMsg {
    pub cycle: u64,
    pub kind: u32,
    pub _reserved: u32,
    pub t: f64,
    pub q: [f64; 2],
    pub dq: [f64; 2],
    pub scheduled_ns: u64,
    pub wake_ns: u64,
    pub published_ns: u64,
    /// [`crate::timing::cycle::PlantSample::command_age_ns`]: how old the newest command
    /// the plant applied in the previous sample was when it acted.
    pub command_age_ns: u64,
}

/// [`CommandMsg::flags`] bits.
pub mod command_flags {
    /// The controller's output was not finite: `tau` holds the controller's fallback (zero) and
    /// the plant treats the command as a miss (deadline mode) or a fault (lockstep).
    pub const NOT_FINITE: u32 = 1;
}

/// Controller → plant, logger: τ_k and every internal signal that produced it.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("anpid::CommandMsg.v2")]
pub struct CommandMsg {
    pub cycle: u64,
    pub kind: u32,
    /// [`command_flags`] bits.
    pub flags: u32,
    pub t: f64,
    /// Every signal of the output, in [`crate::model::control::signals::SIGNALS`] order (τ first).
    pub signals: Signals,
    /// The state's publish stamp, echoed so that the plant can match and time the round trip.
    pub state_published_ns: u64,
    pub state_received_ns: u64,
    pub published_ns: u64,
}

/// One torque switch on the wire (see [`Switch`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct SwitchMsg {
    pub offset_ns: u64,
    pub tau: [f64; 2],
    /// [`source`] code.
    pub source: u32,
    /// 1 when `command_cycle` is set.
    pub has_command: u32,
    pub command_cycle: u64,
}

/// `TorqueSource` on the wire.
pub mod source {
    pub const CONTROLLER: u32 = 0;
    pub const HOLD: u32 = 1;
    pub const ZERO: u32 = 2;
}

/// Switches a cycle record carries, and so a sample holds in every runner
/// (`timing::machine::MAX_SWITCHES`): two without `loop.late = "apply"` (the torque in force,
/// then the command or the zero fallback); with it, room for two late commands more in one
/// sample before the next arrival is deferred to the following one.
pub const WIRE_SWITCHES: usize = 4;

/// Plant → logger: cycle k, complete — the state, what acted when, every stamp, the verdict.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("anpid::CycleMsg.v4")]
pub struct CycleMsg {
    pub cycle: u64,
    pub kind: u32,
    /// [`source`] code of what the cycle resolved to.
    pub source: u32,
    pub t: f64,
    pub q: [f64; 2],
    pub dq: [f64; 2],
    pub noise: [f64; 2],
    pub stamps: CycleStamps,
    /// 0 in lockstep.
    pub deadline_ns: u64,
    pub wait_end_ns: u64,
    pub skipped_ticks: u64,
    pub miss_streak: u64,
    pub verdict: u32,
    pub late_discarded: u32,
    pub late_applied: u32,
    pub deferred_switches: u32,
    pub controller_lost: u32,
    pub switch_count: u32,
    /// 1 when torque k, as received, was finite and not flagged (or none was received).
    pub torque_valid: u32,
    pub _reserved: u32,
    pub switches: [SwitchMsg; WIRE_SWITCHES],
    /// The state's [`crate::timing::cycle::PlantSample::command_age_ns`].
    pub command_age_ns: u64,
}

/// Plant → logger: a torque that was not on time, received during another cycle's wait (or
/// its own, after the deadline — then it is also in that cycle's stamps).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("anpid::LateTorqueMsg.v2")]
pub struct LateTorqueMsg {
    /// The cycle the torque was computed for.
    pub cycle: u64,
    pub received_ns: u64,
    pub received_in_cycle: u64,
    /// Counts the late torques of the run from 0, so that a lost record shows.
    pub index: u64,
    /// With `first_arrival`: when the plant published the state of the torque's own cycle.
    pub state_published_ns: u64,
    /// With `first_arrival`: when the controller published the torque.
    pub torque_published_ns: u64,
    pub valid: u32,
    pub applied: u32,
    /// 1 when this is the first arrival of a torque whose own cycle took none: its round trip
    /// is counted from this record ([`crate::timing::machine::FirstArrival`]).
    pub first_arrival: u32,
    pub _reserved: u32,
}

/// Longest type name a [`HelloMsg`] carries (NUL-padded).
pub const HELLO_NAME_BYTES: usize = 64;

/// `HelloMsg::magic`: "anpidhi1" as a little-endian u64.
pub const HELLO_MAGIC: u64 = u64::from_le_bytes(*b"anpidhi1");

/// Controller → plant, once, before the controller opens the state and command services: the
/// start-up handshake (see `docs/controller-contract.md`). It names the state and command types
/// the controller was written against and a hash of each one's full layout (field names,
/// types, offsets; [`crate::ipc::contract`]), so that a controller with another layout is
/// refused with a sentence naming the difference, where iceoryx2 alone (it matches a type by
/// name, size and alignment only) would connect it to garbage or leave the plant waiting.
///
/// This layout is frozen: a new handshake gets a new type name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("anpid::HelloMsg.v1")]
pub struct HelloMsg {
    /// [`HELLO_MAGIC`].
    pub magic: u64,
    /// The controller's process id (for messages only).
    pub pid: u32,
    pub _reserved: u32,
    /// [`crate::ipc::contract::MessageLayout::hash`] of the state type the controller reads.
    pub state_hash: u64,
    /// The same for the command type it publishes.
    pub command_hash: u64,
    /// The state type's iceoryx2 type name, UTF-8, NUL-padded.
    pub state_type: [u8; HELLO_NAME_BYTES],
    /// The command type's iceoryx2 type name, UTF-8, NUL-padded.
    pub command_type: [u8; HELLO_NAME_BYTES],
}

impl Default for HelloMsg {
    fn default() -> Self {
        Self {
            magic: 0,
            pid: 0,
            _reserved: 0,
            state_hash: 0,
            command_hash: 0,
            state_type: [0; HELLO_NAME_BYTES],
            command_type: [0; HELLO_NAME_BYTES],
        }
    }
}

/// Values a [`SnapshotMsg`] carries at most (the built-in controllers need 516).
pub const SNAPSHOT_MAX_VALUES: usize = 1024;

/// Longest controller name a [`SnapshotMsg`] carries (UTF-8, NUL-padded).
pub const SNAPSHOT_NAME_BYTES: usize = 32;

/// Controller → logger, optional: the controller's state *before* it steps cycle `cycle`
/// ([`crate::model::control::Controller::snapshot`]), every `log.snapshot_interval_s` from cycle 0
/// ([`crate::config::Config::snapshot_due`]). The logger writes it to `/controller/snapshot`,
/// where a sliced replay starts. A controller that publishes none is still a valid controller;
/// its log's slices then replay from cycle 0.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("anpid::SnapshotMsg.v1")]
pub struct SnapshotMsg {
    /// The cycle whose state the controller had not yet stepped.
    pub cycle: u64,
    /// Counts the run's published snapshots from 0, so that a lost one shows.
    pub index: u64,
    pub kind: u32,
    /// Values used in `values` (≤ [`SNAPSHOT_MAX_VALUES`]); the rest are 0.
    pub len: u32,
    /// The controller's name ([`crate::model::control::Controller::name`]), NUL-padded.
    pub controller: [u8; SNAPSHOT_NAME_BYTES],
    pub values: [f64; SNAPSHOT_MAX_VALUES],
}

impl Default for SnapshotMsg {
    fn default() -> Self {
        Self {
            cycle: 0,
            index: 0,
            kind: kind::SAMPLE,
            len: 0,
            controller: [0; SNAPSHOT_NAME_BYTES],
            values: [0.0; SNAPSHOT_MAX_VALUES],
        }
    }
}

/// Plant → anyone watching: the run so far, about 20 times per second.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("anpid::ProgressMsg.v1")]
pub struct ProgressMsg {
    pub cycles_completed: u64,
    pub deadline_misses: u64,
    pub late_torques: u64,
    pub skipped_ticks: u64,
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

/// A conservative estimate of the shared memory (bytes) that the state, command, cycle and
/// late channels map when the logger's buffer is `logger_buffer` samples deep.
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
        + sample_bytes(size_of::<CycleMsg>())
        + sample_bytes(size_of::<LateTorqueMsg>());
    // State, command, cycle and late: each may have MAX_SUBSCRIBERS connections as deep as the
    // buffer.
    let connection_slot_bytes = 4 * MAX_SUBSCRIBERS as u64 * 24;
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
