//! The controller contract in code: the layout of every shared-memory message (type name, size,
//! alignment, and each field's name, type, offset, size and unit), derived from the message
//! types themselves with `offset_of!` and `size_of` — the one place a binding can check itself
//! against (`anpid contract --json`) and the source of the start-up handshake's layout hashes.
//! The prose is `docs/controller-contract.md`.
//!
//! A layout's *canonical text* is
//! `TYPE_NAME size=S align=A;NAME:TYPE@OFFSET+SIZE;…` (fields in declaration order, nested
//! structures by their own canonical text in braces, units not included), and its hash is the
//! 64-bit FNV-1a of that text's UTF-8 bytes. `python/anpid_contract.py` builds the same text from
//! its ctypes structures.

use std::mem::{align_of, size_of};

use iceoryx2::prelude::ZeroCopySend;
use serde::Serialize;

use crate::wire::{
    CommandMsg, CycleMsg, CycleStamps, HelloMsg, LateTorqueMsg, ProgressMsg, SnapshotMsg, StateMsg,
    SwitchMsg,
};

/// The contract's version: bumped with any change of what a controller must do.
pub const CONTRACT_VERSION: u32 = 1;

/// A value type on the wire, by its contract name.
pub trait WireType {
    /// `u32`, `u64`, `f64`, `u8`, `[T; N]`, or a structure's name.
    fn wire_name() -> String;
    /// A structure's own layout (nested structures only).
    fn nested() -> Option<MessageLayout> {
        None
    }
}

macro_rules! primitive {
    ($($ty:ty => $name:literal),*) => {
        $(impl WireType for $ty {
            fn wire_name() -> String {
                $name.to_owned()
            }
        })*
    };
}

primitive!(u8 => "u8", u32 => "u32", u64 => "u64", f64 => "f64");

impl<T: WireType, const N: usize> WireType for [T; N] {
    fn wire_name() -> String {
        format!("[{}; {N}]", T::wire_name())
    }

    fn nested() -> Option<MessageLayout> {
        T::nested()
    }
}

impl WireType for CycleStamps {
    fn wire_name() -> String {
        "CycleStamps".to_owned()
    }

    fn nested() -> Option<MessageLayout> {
        Some(cycle_stamps())
    }
}

impl WireType for SwitchMsg {
    fn wire_name() -> String {
        "SwitchMsg".to_owned()
    }

    fn nested() -> Option<MessageLayout> {
        Some(switch())
    }
}

/// One field of a message.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct FieldLayout {
    pub name: &'static str,
    /// Contract type name (`u64`, `[f64; 2]`, `CycleStamps`…).
    #[serde(rename = "type")]
    pub ty: String,
    pub offset: usize,
    pub size: usize,
    /// Unit or meaning (`ns CLOCK_MONOTONIC`, `rad`, `N·m`, `count`…).
    pub unit: &'static str,
    /// Who writes it: `plant`, `controller`, `logger`.
    #[serde(skip_serializing_if = "str::is_empty")]
    pub written_by: &'static str,
}

/// The layout of one message type.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct MessageLayout {
    /// The iceoryx2 type name (`#[type_name]`), empty for structures only nested in others.
    pub type_name: &'static str,
    /// The Rust type.
    pub rust_name: &'static str,
    pub size: usize,
    pub align: usize,
    pub fields: Vec<FieldLayout>,
    /// Layouts of nested structures, by their contract name.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub nested: Vec<MessageLayout>,
    /// The layout hash (see the module documentation), as 16 hex digits.
    pub hash: String,
    /// The canonical text the hash is taken of.
    pub canonical: String,
}

impl MessageLayout {
    fn new<T>(
        type_name: &'static str,
        rust_name: &'static str,
        fields: Vec<(FieldLayout, Option<MessageLayout>)>,
    ) -> Self {
        let mut nested: Vec<MessageLayout> = Vec::new();
        let fields = fields
            .into_iter()
            .map(|(field, inner)| {
                if let Some(inner) = inner
                    && !nested.iter().any(|n| n.rust_name == inner.rust_name)
                {
                    nested.push(inner);
                }
                field
            })
            .collect::<Vec<_>>();
        let mut layout = Self {
            type_name,
            rust_name,
            size: size_of::<T>(),
            align: align_of::<T>(),
            fields,
            nested,
            hash: String::new(),
            canonical: String::new(),
        };
        layout.canonical = layout.canonical_text();
        layout.hash = format!("{:016x}", fnv1a(layout.canonical.as_bytes()));
        layout
    }

    fn canonical_text(&self) -> String {
        let name = if self.type_name.is_empty() {
            self.rust_name
        } else {
            self.type_name
        };
        let mut text = format!("{name} size={} align={}", self.size, self.align);
        for field in &self.fields {
            text.push_str(&format!(
                ";{}:{}@{}+{}",
                field.name, field.ty, field.offset, field.size
            ));
            if let Some(inner) = self.nested.iter().find(|n| field.ty.contains(n.rust_name)) {
                text.push_str(&format!("{{{}}}", inner.canonical));
            }
        }
        text
    }

    /// The layout hash as a number.
    pub fn hash_value(&self) -> u64 {
        fnv1a(self.canonical.as_bytes())
    }
}

/// 64-bit FNV-1a.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    for byte in bytes {
        hash ^= u64::from(*byte);
        hash = hash.wrapping_mul(0x0000_0100_0000_01b3);
    }
    hash
}

/// The contract type of a field, from a projection (so that the type is the field's own).
fn wire_of<S, F: WireType>(_: fn(&S) -> &F) -> (String, usize, Option<MessageLayout>) {
    (F::wire_name(), size_of::<F>(), F::nested())
}

/// `field!(Type, name, unit, writer)`: the field's layout, every number from the code.
macro_rules! field {
    ($ty:ty, $name:ident, $unit:expr, $writer:expr) => {{
        let (ty, size, nested) = wire_of(|m: &$ty| &m.$name);
        (
            FieldLayout {
                name: stringify!($name),
                ty,
                offset: std::mem::offset_of!($ty, $name),
                size,
                unit: $unit,
                written_by: $writer,
            },
            nested,
        )
    }};
}

fn type_name_of<T: ZeroCopySend>() -> &'static str {
    // SAFETY: `type_name` only returns the name the derive recorded; it has no preconditions.
    unsafe { <T as ZeroCopySend>::type_name() }
}

const NS: &str = "ns, CLOCK_MONOTONIC";

/// [`StateMsg`]: plant → controller, logger.
pub fn state() -> MessageLayout {
    const P: &str = "plant";
    MessageLayout::new::<StateMsg>(
        type_name_of::<StateMsg>(),
        "StateMsg",
        vec![
            field!(StateMsg, cycle, "cycle number k, from 0", P),
            field!(StateMsg, kind, "0 sample, 1 end, 2 abort", P),
            field!(StateMsg, _reserved, "0", P),
            field!(StateMsg, t, "s, simulated time k·Ts", P),
            field!(StateMsg, q, "rad, joint angles", P),
            field!(StateMsg, dq, "rad/s, joint velocities", P),
            field!(StateMsg, scheduled_ns, NS, P),
            field!(StateMsg, wake_ns, NS, P),
            field!(StateMsg, published_ns, NS, P),
            field!(
                StateMsg,
                command_age_ns,
                "ns, age of the last command the plant applied in the previous sample",
                P
            ),
        ],
    )
}

/// [`CommandMsg`]: controller → plant, logger.
pub fn command() -> MessageLayout {
    const C: &str = "controller";
    MessageLayout::new::<CommandMsg>(
        type_name_of::<CommandMsg>(),
        "CommandMsg",
        vec![
            field!(CommandMsg, cycle, "the state's cycle k", C),
            field!(CommandMsg, kind, "0 sample, 2 abort", C),
            field!(
                CommandMsg,
                flags,
                "bit 0: output not finite (tau zeroed)",
                C
            ),
            field!(CommandMsg, t, "s, the state's t", C),
            field!(
                CommandMsg,
                signals,
                "signals[0] = tau (N·m), then x, dx, x_d, dx_d, e, de, ev, k0, kp, kd, ki, u_pid, u_nn (0 if unused)",
                C
            ),
            field!(
                CommandMsg,
                state_published_ns,
                "ns, the state's published_ns echoed",
                C
            ),
            field!(CommandMsg, state_received_ns, NS, C),
            field!(CommandMsg, published_ns, NS, C),
        ],
    )
}

/// [`HelloMsg`]: the start-up handshake, controller → plant.
pub fn hello() -> MessageLayout {
    const C: &str = "controller";
    MessageLayout::new::<HelloMsg>(
        type_name_of::<HelloMsg>(),
        "HelloMsg",
        vec![
            field!(HelloMsg, magic, "\"anpidhi1\" as little-endian u64", C),
            field!(HelloMsg, pid, "the controller's process id", C),
            field!(HelloMsg, _reserved, "0", C),
            field!(HelloMsg, state_hash, "layout hash of the state type", C),
            field!(HelloMsg, command_hash, "layout hash of the command type", C),
            field!(HelloMsg, state_type, "UTF-8, NUL-padded", C),
            field!(HelloMsg, command_type, "UTF-8, NUL-padded", C),
        ],
    )
}

fn cycle_stamps() -> MessageLayout {
    MessageLayout::new::<CycleStamps>(
        "",
        "CycleStamps",
        vec![
            field!(CycleStamps, scheduled_ns, NS, ""),
            field!(CycleStamps, wake_ns, NS, ""),
            field!(CycleStamps, state_published_ns, NS, ""),
            field!(CycleStamps, state_received_ns, NS, ""),
            field!(CycleStamps, torque_published_ns, NS, ""),
            field!(CycleStamps, torque_received_ns, NS, ""),
        ],
    )
}

fn switch() -> MessageLayout {
    MessageLayout::new::<SwitchMsg>(
        "",
        "SwitchMsg",
        vec![
            field!(SwitchMsg, offset_ns, "ns after the tick", ""),
            field!(SwitchMsg, tau, "N·m", ""),
            field!(SwitchMsg, source, "0 controller, 1 hold, 2 zero", ""),
            field!(SwitchMsg, has_command, "1 when command_cycle is set", ""),
            field!(SwitchMsg, command_cycle, "cycle", ""),
        ],
    )
}

/// [`CycleMsg`]: plant → logger (not a controller's concern; listed for monitors).
pub fn cycle() -> MessageLayout {
    const P: &str = "plant";
    MessageLayout::new::<CycleMsg>(
        type_name_of::<CycleMsg>(),
        "CycleMsg",
        vec![
            field!(CycleMsg, cycle, "cycle k", P),
            field!(CycleMsg, kind, "0 sample, 1 end, 2 abort", P),
            field!(CycleMsg, source, "0 controller, 1 hold, 2 zero", P),
            field!(CycleMsg, t, "s", P),
            field!(CycleMsg, q, "rad", P),
            field!(CycleMsg, dq, "rad/s", P),
            field!(CycleMsg, noise, "N·m", P),
            field!(CycleMsg, stamps, NS, P),
            field!(CycleMsg, deadline_ns, NS, P),
            field!(CycleMsg, wait_end_ns, NS, P),
            field!(CycleMsg, skipped_ticks, "count", P),
            field!(CycleMsg, miss_streak, "count", P),
            field!(CycleMsg, verdict, "verdict code", P),
            field!(CycleMsg, late_discarded, "count", P),
            field!(CycleMsg, late_applied, "count", P),
            field!(CycleMsg, deferred_switches, "count", P),
            field!(CycleMsg, controller_lost, "0/1", P),
            field!(CycleMsg, switch_count, "count", P),
            field!(CycleMsg, torque_valid, "0/1", P),
            field!(CycleMsg, _reserved, "0", P),
            field!(CycleMsg, switches, "torque switches", P),
            field!(CycleMsg, command_age_ns, "ns, the state's command age", P),
        ],
    )
}

/// [`LateTorqueMsg`]: plant → logger.
pub fn late_torque() -> MessageLayout {
    const P: &str = "plant";
    MessageLayout::new::<LateTorqueMsg>(
        type_name_of::<LateTorqueMsg>(),
        "LateTorqueMsg",
        vec![
            field!(LateTorqueMsg, cycle, "cycle the torque was for", P),
            field!(LateTorqueMsg, received_ns, NS, P),
            field!(LateTorqueMsg, received_in_cycle, "cycle", P),
            field!(LateTorqueMsg, index, "count from 0", P),
            field!(LateTorqueMsg, state_published_ns, NS, P),
            field!(LateTorqueMsg, torque_published_ns, NS, P),
            field!(LateTorqueMsg, valid, "0/1", P),
            field!(LateTorqueMsg, applied, "0/1", P),
            field!(LateTorqueMsg, first_arrival, "0/1", P),
            field!(LateTorqueMsg, _reserved, "0", P),
        ],
    )
}

/// [`ProgressMsg`]: plant → displays.
pub fn progress() -> MessageLayout {
    const P: &str = "plant";
    MessageLayout::new::<ProgressMsg>(
        type_name_of::<ProgressMsg>(),
        "ProgressMsg",
        vec![
            field!(ProgressMsg, cycles_completed, "count", P),
            field!(ProgressMsg, deadline_misses, "count", P),
            field!(ProgressMsg, late_torques, "count", P),
            field!(ProgressMsg, skipped_ticks, "count", P),
        ],
    )
}

/// [`SnapshotMsg`]: controller → logger, optional.
pub fn snapshot() -> MessageLayout {
    const C: &str = "controller";
    MessageLayout::new::<SnapshotMsg>(
        type_name_of::<SnapshotMsg>(),
        "SnapshotMsg",
        vec![
            field!(
                SnapshotMsg,
                cycle,
                "the cycle whose state the controller has not yet stepped",
                C
            ),
            field!(
                SnapshotMsg,
                index,
                "count of published snapshots, from 0",
                C
            ),
            field!(SnapshotMsg, kind, "0 sample", C),
            field!(SnapshotMsg, len, "values used (the rest are 0)", C),
            field!(
                SnapshotMsg,
                controller,
                "the controller's name, UTF-8, NUL-padded",
                C
            ),
            field!(
                SnapshotMsg,
                values,
                "the controller's state, as its restore reads it",
                C
            ),
        ],
    )
}

/// A service of a run: its name below the run's service prefix and its messages.
#[derive(Debug, Clone, Serialize)]
pub struct ServiceEntry {
    /// Below `anpid/<run id>/`.
    pub leaf: &'static str,
    pub pattern: &'static str,
    pub payload: &'static str,
    pub controller_role: &'static str,
}

/// Every service of a run, as a controller sees it.
pub const SERVICES: [ServiceEntry; 9] = [
    ServiceEntry {
        leaf: "hello",
        pattern: "publish_subscribe",
        payload: "anpid::HelloMsg.v1",
        controller_role: "publish one HelloMsg first",
    },
    ServiceEntry {
        leaf: "state",
        pattern: "publish_subscribe",
        payload: "anpid::StateMsg.v2",
        controller_role: "subscribe",
    },
    ServiceEntry {
        leaf: "state",
        pattern: "event",
        payload: "",
        controller_role: "listen (woken after each state)",
    },
    ServiceEntry {
        leaf: "command",
        pattern: "publish_subscribe",
        payload: "anpid::CommandMsg.v2",
        controller_role: "publish",
    },
    ServiceEntry {
        leaf: "command",
        pattern: "event",
        payload: "",
        controller_role: "notify after each publish",
    },
    ServiceEntry {
        leaf: "cycle",
        pattern: "publish_subscribe",
        payload: "anpid::CycleMsg.v4",
        controller_role: "none",
    },
    ServiceEntry {
        leaf: "late",
        pattern: "publish_subscribe",
        payload: "anpid::LateTorqueMsg.v2",
        controller_role: "none",
    },
    ServiceEntry {
        leaf: "progress",
        pattern: "publish_subscribe",
        payload: "anpid::ProgressMsg.v1",
        controller_role: "none",
    },
    ServiceEntry {
        leaf: "snapshot",
        pattern: "publish_subscribe",
        payload: "anpid::SnapshotMsg.v1",
        controller_role: "optional: publish its state every log.snapshot_interval_s (sliced replay starts there)",
    },
];

/// The whole contract as `anpid contract --json` prints it.
#[derive(Debug, Clone, Serialize)]
pub struct Contract {
    pub contract_version: u32,
    pub iceoryx2_version: &'static str,
    pub service_prefix: &'static str,
    pub services: Vec<ServiceEntry>,
    /// `StateMsg`, `CommandMsg`, `HelloMsg`, then the plant's other messages.
    pub messages: Vec<MessageLayout>,
    pub hash_algorithm: &'static str,
}

/// The contract of this build.
pub fn contract() -> Contract {
    Contract {
        contract_version: CONTRACT_VERSION,
        iceoryx2_version: "0.10.0",
        service_prefix: "anpid/<run id>/",
        services: SERVICES.to_vec(),
        messages: vec![
            state(),
            command(),
            hello(),
            cycle(),
            late_torque(),
            progress(),
            snapshot(),
        ],
        hash_algorithm: "fnv1a64 of the canonical text",
    }
}

/// The handshake this build's own controller sends.
pub fn own_hello() -> HelloMsg {
    HelloMsg {
        magic: crate::wire::HELLO_MAGIC,
        pid: std::process::id(),
        _reserved: 0,
        state_hash: state().hash_value(),
        command_hash: command().hash_value(),
        state_type: super::messages::hello_name(type_name_of::<StateMsg>()),
        command_type: super::messages::hello_name(type_name_of::<CommandMsg>()),
    }
}

/// A controller's handshake that this build refuses, with what differs.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ContractMismatch {
    #[error(
        "the controller (pid {pid}) sent a handshake without the magic \"anpidhi1\" (got 0x{magic:016x}): it does not speak this contract"
    )]
    Magic { pid: u32, magic: u64 },
    #[error(
        "the controller (pid {pid}) uses the {what} type `{theirs}`, this build uses `{ours}` (see `anpid contract --json`)"
    )]
    TypeName {
        pid: u32,
        what: &'static str,
        theirs: String,
        ours: &'static str,
    },
    #[error(
        "the controller (pid {pid}) has another layout of `{type_name}`: layout hash {theirs:016x}, this build's is {ours:016x} (field names, types or offsets differ; check the binding against `anpid contract --json`)"
    )]
    Layout {
        pid: u32,
        type_name: &'static str,
        theirs: u64,
        ours: u64,
    },
}

/// Checks a controller's handshake against this build's contract.
pub fn check_hello(hello: &HelloMsg) -> Result<(), ContractMismatch> {
    let pid = hello.pid;
    if hello.magic != crate::wire::HELLO_MAGIC {
        return Err(ContractMismatch::Magic {
            pid,
            magic: hello.magic,
        });
    }
    let pairs = [
        (
            "state",
            &hello.state_type,
            hello.state_hash,
            type_name_of::<StateMsg>(),
            state().hash_value(),
        ),
        (
            "command",
            &hello.command_type,
            hello.command_hash,
            type_name_of::<CommandMsg>(),
            command().hash_value(),
        ),
    ];
    for (what, name, hash, ours, our_hash) in pairs {
        let theirs = super::messages::hello_name_text(name);
        if theirs != ours {
            return Err(ContractMismatch::TypeName {
                pid,
                what,
                theirs,
                ours,
            });
        }
        if hash != our_hash {
            return Err(ContractMismatch::Layout {
                pid,
                type_name: ours,
                theirs: hash,
                ours: our_hash,
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every field is listed, in order, without overlap; only padding-free gaps are allowed,
    /// so a field added to a message but not here fails.
    #[test]
    fn every_field_of_every_message_is_listed() {
        let mut all = contract().messages;
        all.extend([cycle_stamps(), switch()]);
        for layout in all {
            let mut end = 0;
            for field in &layout.fields {
                assert_eq!(
                    field.offset, end,
                    "{}: gap or overlap before {}",
                    layout.rust_name, field.name
                );
                end = field.offset + field.size;
            }
            assert_eq!(
                end, layout.size,
                "{}: fields do not cover it",
                layout.rust_name
            );
        }
    }

    #[test]
    fn the_own_handshake_is_accepted_and_a_changed_one_refused() {
        let hello = own_hello();
        assert_eq!(check_hello(&hello), Ok(()));
        let mut wrong = hello;
        wrong.command_hash ^= 1;
        assert!(matches!(
            check_hello(&wrong),
            Err(ContractMismatch::Layout {
                type_name: "anpid::CommandMsg.v2",
                ..
            })
        ));
        let mut wrong = hello;
        wrong.state_type = super::super::messages::hello_name("anpid::StateMsg.v0");
        let error = check_hello(&wrong).unwrap_err().to_string();
        assert!(error.contains("anpid::StateMsg.v0"), "{error}");
    }

    #[test]
    fn the_canonical_text_names_every_field() {
        let state = state();
        assert_eq!(
            state.canonical,
            "anpid::StateMsg.v2 size=88 align=8;cycle:u64@0+8;kind:u32@8+4;_reserved:u32@12+4;\
             t:f64@16+8;q:[f64; 2]@24+16;dq:[f64; 2]@40+16;scheduled_ns:u64@56+8;\
             wake_ns:u64@64+8;published_ns:u64@72+8;command_age_ns:u64@80+8"
        );
        assert_eq!(fnv1a(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a(b"a"), 0xaf63_dc4c_8601_ec8c);
    }
}
