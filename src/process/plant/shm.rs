//! The plant's [`PlantPorts`] on iceoryx2 shared memory: the publishers, the subscriber and the
//! events of a run's services (`crate::ipc::Services`), created and connected before the first
//! tick.

use crate::config::WaitStrategy;
use crate::ipc::{self, Ipc, IpcSetupError, Services, TransferFailure};
use crate::timing::clock::{Clock, StopToken};
use crate::wire::{CommandMsg, CycleMsg, HelloMsg, LateTorqueMsg, ProgressMsg, StateMsg};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;

use super::cycles::PlantPorts;

/// The plant's ports of one run.
pub struct ShmPlantPorts {
    state: Publisher<Ipc, StateMsg, ()>,
    cycle: Publisher<Ipc, CycleMsg, ()>,
    late: Publisher<Ipc, LateTorqueMsg, ()>,
    progress: Publisher<Ipc, ProgressMsg, ()>,
    command: Subscriber<Ipc, CommandMsg, ()>,
    state_event: Notifier<Ipc>,
    command_event: Listener<Ipc>,
    /// The controller's handshake (read before the loop, by `super::wait_for_peers`).
    pub hello: Subscriber<Ipc, HelloMsg, ()>,
    wait: WaitStrategy,
}

impl ShmPlantPorts {
    /// The plant's ports on `services`; the command wait uses `wait`.
    pub fn create(services: &Services, wait: WaitStrategy) -> Result<Self, IpcSetupError> {
        Ok(Self {
            state: ipc::publisher(&services.state)?,
            cycle: ipc::publisher(&services.cycle)?,
            late: ipc::publisher(&services.late)?,
            progress: ipc::publisher(&services.progress)?,
            command: ipc::subscriber(&services.command, crate::wire::PEER_BUFFER)?,
            state_event: ipc::notifier(&services.state_event)?,
            command_event: ipc::listener(&services.command_event)?,
            hello: ipc::subscriber(&services.hello, 2)?,
            wait,
        })
    }

    /// Connects every port now, not on the first transfer of the loop: mapping a peer's
    /// segment costs ~1 ms.
    pub fn connect(&self) -> Result<(), TransferFailure> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.state.update_connections()?;
        self.cycle.update_connections()?;
        self.late.update_connections()?;
        self.progress.update_connections()?;
        self.command.update_connections()?;
        Ok(())
    }
}

impl PlantPorts for ShmPlantPorts {
    fn send_state(&mut self, state: StateMsg) -> Result<(), TransferFailure> {
        self.state.send_copy(state)?;
        // Best effort: the controller also notices a state on its own timeout.
        let _ = self.state_event.notify();
        Ok(())
    }

    fn receive_command(
        &mut self,
        limit_ns: u64,
        clock: &impl Clock,
        stop: &impl StopToken,
    ) -> Result<Option<CommandMsg>, TransferFailure> {
        Ok(ipc::receive_until(
            &self.command,
            &self.command_event,
            self.wait,
            limit_ns,
            clock,
            stop,
        )?)
    }

    fn send_late(&mut self, late: LateTorqueMsg) -> Result<(), TransferFailure> {
        self.late.send_copy(late)?;
        Ok(())
    }

    fn send_cycle(&mut self, record: CycleMsg) -> Result<(), TransferFailure> {
        self.cycle.send_copy(record)?;
        Ok(())
    }

    fn send_progress(&mut self, progress: ProgressMsg) {
        // Best effort: the progress channel drops what nobody reads.
        let _ = self.progress.send_copy(progress);
    }
}
