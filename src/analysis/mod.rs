//! What a run or a log says, recomputed: the log report with every verdict re-checked
//! ([`log_report`], [`verify`]), bit-exact replay, re-simulation and what-if runs
//! ([`replay`]), the run report of the three processes ([`run_report`]) and its gates
//! ([`gate`]), the latency budget ([`budget`]), the paper's Table 1
//! ([`table1`]) and the machine's floor ([`floor`], [`cyclictest`]).
//!
//! May use: every layer below it — [`crate::model`], [`crate::wire`], [`crate::config`],
//! [`crate::timing`], [`crate::platform`], [`crate::ipc`], [`crate::log`], [`crate::sim`].

pub mod budget;
pub mod cyclictest;
pub mod floor;
pub mod gate;
pub mod json;
pub mod log_report;
pub mod replay;
pub mod replay_report;
pub mod run_report;
pub mod sim_run;
pub mod table1;
pub mod verify;
