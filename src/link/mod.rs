//! The link to a controller on another host (issue 21).
//!
//! - [`auth`]: who may drive a controller host — the shared secret's challenge–response, the
//!   secret never on the wire;
//! - [`handshake`]: version, layout and secret agreed before any cycle, or one sentence on
//!   both ends;
//! - [`sequence`]: what the network did to the samples — run tags and sequence numbers, so
//!   that a duplicate is never acted on twice and a restarted peer's traffic is refused.
//!
//! May use: [`crate::wire`], [`crate::config`], [`crate::timing`], [`crate::platform`] and
//! [`crate::ipc`].

pub mod auth;
pub mod frame;
pub mod handshake;
pub mod sequence;
pub mod session;
