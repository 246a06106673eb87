//! The link to a controller on another host (issue 21): who may drive a controller host
//! ([`auth`]: the shared secret's challenge–response, the secret never on the wire).
//!
//! May use: [`crate::wire`], [`crate::config`], [`crate::timing`] and [`crate::platform`].

pub mod auth;
