//! The controller process's snapshots: every `log.snapshot_interval_s` (the one rule,
//! [`crate::config::Config::snapshot_due`]) the controller's state before it steps that cycle,
//! published to the logger on the run's `snapshot` service ([`SnapshotMsg`]), which writes it
//! to `/controller/snapshot` as `anpid sim --mcap` does — so a sliced `replay` of an IPC run
//! starts there.
//!
//! At the edge of the real-time path: nothing here runs between a state's arrival and its
//! command. After command k−1 is published the state for cycle k (if due) is copied into a
//! preallocated buffer ("staged"); after command k is published the staged snapshot goes out —
//! only if the state the controller stepped was k's, so that a snapshot in the log is always
//! the state before that cycle's step. A snapshot that cannot go out (a skipped state, too many
//! values, a failed send) is counted, never sent wrong; one lost on the way shows as a gap in
//! [`SnapshotMsg::index`] at the logger, and the log check counts every due cycle with a
//! command but no snapshot.

use iceoryx2::port::publisher::Publisher;

use crate::config::Config;
use crate::ipc::{self, Ipc, IpcSetupError};
use crate::log::summaries::SnapshotCounts;
use crate::timing::cycle::CycleController;
use crate::wire::{SNAPSHOT_MAX_VALUES, SnapshotMsg};

/// The publisher and its preallocated buffer.
pub struct SnapshotSender {
    publisher: Publisher<Ipc, SnapshotMsg, ()>,
    schedule: crate::config::SnapshotSchedule,
    cycles: u64,
    /// The staged state, capacity [`SNAPSHOT_MAX_VALUES`]: filling it does not allocate.
    buffer: Vec<f64>,
    /// The cycle of the staged snapshot.
    staged: Option<u64>,
    pub counts: SnapshotCounts,
    /// Fault injection for the tests: the snapshot of this cycle is lost on the way (its
    /// index is used, nothing is sent).
    lose_at: Option<u64>,
    /// Fault injection for the tests: the snapshot of this cycle goes out 100 ms late (a
    /// controller preempted between the command and the snapshot).
    delay_at: Option<u64>,
}

impl SnapshotSender {
    /// The publisher on the run's snapshot service, and the buffer (allocated here, once).
    pub fn new(
        config: &Config,
        factory: &iceoryx2::service::port_factory::publish_subscribe::PortFactory<
            Ipc,
            SnapshotMsg,
            (),
        >,
    ) -> Result<Self, IpcSetupError> {
        Ok(Self {
            publisher: ipc::publisher(factory)?,
            schedule: config.snapshot_schedule(),
            cycles: config.cycles(),
            buffer: Vec::with_capacity(SNAPSHOT_MAX_VALUES),
            staged: None,
            counts: SnapshotCounts::default(),
            lose_at: crate::process::test_fault("lose_snapshot_at"),
            delay_at: crate::process::test_fault("delay_snapshot_at"),
        })
    }

    /// Connects to the logger's subscriber before the first state (the first transfer over a
    /// new connection maps the peer's segment, ~1 ms).
    pub fn update_connections(
        &self,
    ) -> Result<(), iceoryx2::port::update_connections::ConnectionFailure> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.publisher.update_connections()
    }

    /// Stages cycle 0's snapshot: before the first state.
    pub fn before_first_state(&mut self, controller: &impl CycleController) {
        if self.cycles > 0 {
            self.stage(0, controller);
        }
    }

    /// Real-time path edge: command `cycle` has been published. Sends the snapshot staged for
    /// `cycle` (the state before that step) and stages the next one if it is due. No
    /// allocation (a controller with more than [`SNAPSHOT_MAX_VALUES`] values grows the buffer
    /// once, and its snapshots are counted too large).
    pub fn after_command(&mut self, cycle: u64, controller: &impl CycleController) {
        match self.staged.take() {
            Some(staged) if staged == cycle => self.send(cycle, controller),
            // Staged for a state that never came: that state was skipped.
            Some(_) => self.counts.skipped_state += 1,
            None => {}
        }
        let next = cycle + 1;
        if next < self.cycles && self.schedule.due(next) {
            self.stage(next, controller);
        }
    }

    fn stage(&mut self, cycle: u64, controller: &impl CycleController) {
        if controller.snapshot_name().is_some() {
            controller.snapshot(&mut self.buffer);
            self.staged = Some(cycle);
        }
    }

    fn send(&mut self, cycle: u64, controller: &impl CycleController) {
        if self.lose_at == Some(cycle) {
            self.counts.published += 1;
            return;
        }
        if self.delay_at == Some(cycle) {
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        let name = controller.snapshot_name().unwrap_or_default();
        let Ok(mut sample) = self.publisher.loan() else {
            self.counts.send_failed += 1;
            return;
        };
        let filled = sample
            .payload_mut()
            .fill(cycle, self.counts.published, name, &self.buffer);
        if filled.is_err() {
            self.counts.too_large += 1;
            return;
        }
        match sample.send() {
            Ok(_) => self.counts.published += 1,
            Err(_) => self.counts.send_failed += 1,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::control::ControllerKind;
    use crate::timing::cycle::{ControllerSide, PlantSample};

    /// Staging a built-in controller's snapshot fills the preallocated buffer in place (no
    /// reallocation on the real-time path's edge) and fits a [`SnapshotMsg`].
    #[test]
    fn every_builtin_snapshot_fits_the_preallocated_buffer() {
        for kind in ControllerKind::ALL {
            let config = Config::load(None, &[format!("run.controller={kind}")]).unwrap();
            let mut side = ControllerSide::new(&config);
            for cycle in 0..5 {
                let sample = PlantSample {
                    cycle,
                    t: cycle as f64 * config.run.ts_s,
                    q: [0.1, 1.0],
                    dq: [0.0; 2],
                    command_age_ns: 0,
                };
                side.step_cycle(&sample).unwrap();
            }
            let mut buffer = Vec::with_capacity(SNAPSHOT_MAX_VALUES);
            let before = buffer.as_ptr();
            CycleController::snapshot(&side, &mut buffer);
            assert_eq!(
                buffer.as_ptr(),
                before,
                "{kind}: the buffer was reallocated"
            );
            assert!(buffer.len() <= SNAPSHOT_MAX_VALUES, "{kind}");
            assert_eq!(side.snapshot_name(), Some(kind.name()));
            let mut message = SnapshotMsg::default();
            message.fill(5, 0, kind.name(), &buffer).unwrap();
            let mut restored = ControllerSide::new(&config);
            restored.restore(message.values()).unwrap();
        }
    }
}
