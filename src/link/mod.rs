//! The link to a controller on another host (issue 21): who may drive a controller host
//! ([`auth`]: the shared secret's challenge–response, the secret never on the wire), and what
//! the network did to the samples ([`sequence`]: run tags and sequence numbers, so that a
//! duplicate is never acted on twice and a restarted peer's traffic is refused).
//!
//! May use: [`crate::wire`], [`crate::config`], [`crate::timing`] and [`crate::platform`].

pub mod auth;
pub mod sequence;
