//! The integration tests, one test binary (one link of the crate instead of one per file).
//! Each module is what a file of its own used to be; `common` holds the helpers they share.
//! `tests/log_alloc.rs` stays a binary of its own: its counting global allocator would count
//! every other test's allocations.

mod common;
// The example controller, compiled into the tests that drive it.
#[path = "../../examples/custom_controller/jacobian_transpose_pid.rs"]
mod jacobian_transpose_pid;

mod budget;
mod cli_config;
mod cli_controllers;
mod closed_loop;
mod controller_contract;
mod controller_stall;
mod controllers;
mod custom_controller_process;
mod cyclictest;
mod external_controller_combos;
mod faults;
mod foxglove_reader;
mod fuzz;
mod gates;
mod ipc_cleanup;
mod ipc_security;
mod late_apply;
mod layers;
mod layout_tune;
mod live_view;
mod log_cli;
mod log_roundtrip;
mod loop_ipc;
mod network_relay;
mod python_interop;
mod recover_cli;
mod remote;
mod snapshots_ipc;
mod stress;
mod timing_verdicts;
mod trace_controller_source;
