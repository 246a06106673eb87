//! anpid: a real-time control-loop testbed for the neural flexible PID of Nguyet & Ba.
//!
//! Layering, from the bottom up:
//! - the pure core: [`arm`], [`control`], [`reference`], [`noise`], [`metrics`] — no I/O, no
//!   clock, no allocation in any `step`;
//! - [`config`]: the TOML schema, `--set` overrides and validation;
//! - [`cycle`]: the plant side and the controller side of one cycle, shared by the in-process
//!   runner ([`sim`]) and the IPC processes;
//! - the runtime: [`rt`] (clocks, sleeping, RT setup), [`latency`] (histograms).

pub mod arm;
pub mod budget;
pub mod budget_plot;
pub mod config;
pub mod control;
pub mod cycle;
pub mod cyclictest;
pub mod errors;
pub mod floor;
pub mod gate;
pub mod input_file;
pub mod ipc;
pub mod latency;
pub mod latency_model;
pub mod layout;
pub mod load;
pub mod log;
pub mod lossless;
pub mod metrics;
pub mod noise;
pub mod process;
pub mod reference;
pub mod report;
pub mod rt;
pub mod sim;
pub mod table1;
pub mod timing;
pub mod tune;
