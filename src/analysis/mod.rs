//! What a run or a log says, recomputed: the log report with every verdict re-checked
//! ([`log_report`], its text and CSV [`log_report_output`], [`verify`]), bit-exact replay,
//! re-simulation and what-if runs ([`replay`]), the run report of the three processes
//! ([`run_report`]) and its gates ([`gate`]), the latency budget ([`budget`], its checked
//! arguments [`budget_input`] and its JSON and text [`budget_report`]), the accuracy–latency
//! frontier ([`frontier`], [`frontier_report`]), the paper's Table 1
//! ([`table1`]) and the machine's floor ([`floor`], [`cyclictest`]).
//!
//! May use: every layer below it — [`crate::model`], [`crate::wire`], [`crate::config`],
//! [`crate::timing`], [`crate::platform`], [`crate::ipc`], [`crate::log`], [`crate::sim`].

pub mod budget;
pub mod budget_input;
pub mod budget_report;
pub mod cyclictest;
pub mod floor;
pub mod frontier;
pub mod frontier_report;
pub mod gate;
pub mod json;
#[cfg(test)]
mod link_goal;
pub mod log_report;
pub mod log_report_output;
pub mod replay;
pub mod replay_report;
pub mod run_report;
pub mod sim_run;
pub mod table1;
pub mod verify;
