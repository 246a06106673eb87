//! anpid: a real-time control-loop testbed for the neural flexible PID of Nguyet & Ba.
//!
//! The layers, from the bottom up; each uses only the layers above it in this list:
//! 1. [`model`] — the pure core: arm, controllers, references, noise, metrics;
//! 2. [`wire`] — the message layouts on shared memory and the memory their channels map;
//! 3. [`config`] — the TOML schema, `--set` overrides, validation, the process layout rules;
//! 4. [`timing`] — the timing rules of one cycle (the timing machine, the two sides of a cycle);
//! 5. [`platform`] — clocks, sleeping, real-time setup, signals, latency histograms, load;
//! 6. [`ipc`] — the iceoryx2 services, filling and reading the messages, the controller contract;
//! 7. [`link`] — the link to a controller on another host: the shared secret's
//!    challenge–response, run tags and sequence numbers;
//! 8. [`log`] — what a run leaves: the MCAP log format (codec, reader, writer, stream, scan) and
//!    the processes' summaries;
//! 9. [`sim`] — the in-process runner (simulated time) and its latency models;
//! 10. [`analysis`] — report, verify, replay, budget, gates, Table 1, the machine's floor;
//! 11. [`tools`] — recover, plots, the live view, layout tuning;
//! 12. [`process`] — the process runtime: plant, controller, logger, launcher;
//! 13. [`cli`] — the command line the binaries share: options, file checks, exit codes, the
//!     process commands.
//!
//! No layer uses one below it in this list: `tests/it/layers.rs` checks it.

pub mod model;

pub mod wire;

pub mod config;

pub mod timing;

pub mod platform;

pub mod ipc;

pub mod link;

pub mod log;

pub mod sim;

pub mod analysis;

pub mod tools;

pub mod process;

pub mod cli;
