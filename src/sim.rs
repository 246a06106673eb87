//! The in-process closed loop: plant and controller sides of [`crate::cycle`] called back to
//! back, as fast as the CPU allows. No clock, no I/O: observers see every cycle.

use crate::arm::{ArmState, UnreachableError};
use crate::config::Config;
use crate::control::ControllerOutput;
use crate::cycle::{Actuation, ControllerSide, NonFiniteTorqueError, PlantSample, PlantSide};
use crate::metrics::{TrackingMetrics, TrackingWindow};

/// Everything one cycle produced, for observers (CSV, MCAP, tests).
#[derive(Debug, Clone, Copy)]
pub struct CycleRecord<'a> {
    pub sample: &'a PlantSample,
    pub output: &'a ControllerOutput,
    pub actuation: &'a Actuation,
}

/// The result of a whole run.
#[derive(Debug, Clone, PartialEq)]
pub struct SimOutcome {
    pub cycles: u64,
    pub tracking: Option<TrackingMetrics>,
    /// The plant state after the last cycle's integration.
    pub final_state: ArmState,
}

/// Why an in-process run could not complete.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("initial state: x_d(0) is unreachable: {0}")]
    Unreachable(#[from] UnreachableError),
    #[error("the closed loop diverged: {0}")]
    Diverged(#[from] NonFiniteTorqueError),
    #[error("cycle {cycle}: observer failed: {message}")]
    Observer { cycle: u64, message: String },
}

/// The tracking window of a configuration, in samples.
pub fn tracking_window(config: &Config) -> TrackingWindow {
    TrackingWindow::from_times(
        config.metrics.window_start_s,
        config.metrics.window_end_s,
        config.run.ts_s,
    )
}

/// Runs the configured scenario in-process. `decide` picks, per cycle, whether the plant uses
/// the controller's torque (true) or its fallback (false): always true for `anpid sim`, the
/// logged decisions for a re-simulation of a deadline-mode run.
pub fn run_with<F, D>(
    config: &Config,
    mut decide: D,
    mut observe: F,
) -> Result<SimOutcome, SimError>
where
    D: FnMut(u64) -> bool,
    F: FnMut(&CycleRecord<'_>) -> Result<(), String>,
{
    let mut plant = PlantSide::new(config)?;
    let mut controller = ControllerSide::new(config);
    let mut window = tracking_window(config);
    let cycles = config.cycles();
    for _ in 0..cycles {
        let sample = plant.sample();
        let output = controller.step(&sample);
        window.record(sample.cycle, output.e.into());
        let commanded = decide(sample.cycle).then_some(output.tau.into());
        let actuation = plant.actuate(commanded)?;
        observe(&CycleRecord {
            sample: &sample,
            output: &output,
            actuation: &actuation,
        })
        .map_err(|message| SimError::Observer {
            cycle: sample.cycle,
            message,
        })?;
    }
    Ok(SimOutcome {
        cycles,
        tracking: window.result(),
        final_state: *plant.state(),
    })
}

/// Runs the configured scenario in-process with every torque on time.
pub fn run(config: &Config) -> Result<SimOutcome, SimError> {
    run_with(config, |_| true, |_| Ok(()))
}
