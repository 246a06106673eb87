//! Tools around the log and the machine: salvaging a log whose writer was killed
//! ([`recover`]), plots of a log, of a latency budget and of the accuracy–latency frontier ([`plot`], [`budget_plot`], [`frontier_plot`]), the live WebSocket view for Foxglove ([`live`]),
//! and the search for the best process layout at a rate ([`tune`]).
//!
//! May use: every layer below it, up to [`crate::analysis`].

pub mod budget_plot;
pub mod frontier_plot;
pub mod live;
pub mod plot;
pub mod recover;
pub mod recover_report;
pub mod tune;
