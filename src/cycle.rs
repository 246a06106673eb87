//! One control cycle, split into the side each process owns. Written once: the in-process
//! runner ([`crate::sim`]) and the IPC processes both drive exactly these two objects, so a
//! lockstep IPC run and `anpid sim` compute the same numbers.
//!
//! ```text
//! tick k:  plant.sample()  ──state_k──►  controller.step(state_k)  ──τ_k──►  plant.actuate(τ_k)
//!          (q, dq at t_k)                 (reference, gain law, NN)           (τ_k + w_k held over
//!                                                                               [t_k, t_k+1], RK4)
//! ```
//!
//! The plant owns the noise `w_k` (the actuator's disturbance) and the fallback policy; the
//! controller owns the reference and its adaptive state.

use nalgebra::Vector2;

use crate::arm::{ArmParams, ArmState, UnreachableError};
use crate::config::{Config, Fallback};
use crate::control::{ControllerOutput, FlexiblePid, SensorSample};
use crate::noise::NoiseParams;
use crate::reference::ReferenceSpec;

/// What the plant publishes at tick k.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlantSample {
    pub cycle: u64,
    /// t_k = k · Ts, computed by multiplication, never by summing.
    pub t: f64,
    pub q: [f64; 2],
    pub dq: [f64; 2],
}

impl PlantSample {
    pub fn is_finite(&self) -> bool {
        self.t.is_finite() && self.q.iter().chain(&self.dq).all(|v| v.is_finite())
    }
}

/// Where the torque that the plant integrated came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TorqueSource {
    /// The controller's τ_k, on time.
    #[default]
    Controller,
    /// τ_k missed its deadline; the last applied torque was held.
    Hold,
    /// τ_k missed its deadline; zero torque was applied.
    Zero,
}

impl TorqueSource {
    pub fn is_fallback(self) -> bool {
        self != Self::Controller
    }
}

/// What the plant did in cycle k.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Actuation {
    pub cycle: u64,
    pub source: TorqueSource,
    /// The torque before noise: τ_k, or the fallback.
    pub tau: [f64; 2],
    /// The noise pair w_k.
    pub noise: [f64; 2],
    /// τ + w_k, held over [t_k, t_k+1].
    pub applied: [f64; 2],
}

/// A torque that the plant refuses to integrate.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("cycle {cycle}: torque ({}, {}) is not finite", tau[0], tau[1])]
pub struct NonFiniteTorqueError {
    pub cycle: u64,
    pub tau: [f64; 2],
}

/// The plant's side of the cycle: the arm, its state, the noise, the fallback policy.
#[derive(Debug, Clone)]
pub struct PlantSide {
    arm: ArmParams,
    noise: NoiseParams,
    fallback: Fallback,
    ts: f64,
    substeps: u32,
    state: ArmState,
    cycle: u64,
    last_tau: [f64; 2],
}

impl PlantSide {
    /// The arm at rest at q(0) = IK(x_d(0)).
    pub fn new(config: &Config) -> Result<Self, UnreachableError> {
        let start = config.reference.sample(0.0).x;
        let q = config.arm.inverse_kinematics(&start, config.run.elbow)?;
        Ok(Self {
            arm: config.arm,
            noise: config.noise,
            fallback: config.loop_.fallback,
            ts: config.run.ts_s,
            substeps: config.run.substeps,
            state: ArmState {
                q,
                dq: Vector2::zeros(),
            },
            cycle: 0,
            last_tau: [0.0; 2],
        })
    }

    pub fn cycle(&self) -> u64 {
        self.cycle
    }

    pub fn state(&self) -> &ArmState {
        &self.state
    }

    /// The state sample of the current cycle k.
    pub fn sample(&self) -> PlantSample {
        PlantSample {
            cycle: self.cycle,
            t: self.cycle as f64 * self.ts,
            q: self.state.q.into(),
            dq: self.state.dq.into(),
        }
    }

    /// Integrates over [t_k, t_k+1] with `commanded` (None: the deadline was missed and the
    /// fallback applies), plus the noise w_k, and advances to cycle k+1.
    pub fn actuate(
        &mut self,
        commanded: Option<[f64; 2]>,
    ) -> Result<Actuation, NonFiniteTorqueError> {
        let (source, tau) = match (commanded, self.fallback) {
            (Some(tau), _) => (TorqueSource::Controller, tau),
            (None, Fallback::Hold) => (TorqueSource::Hold, self.last_tau),
            (None, Fallback::Zero) => (TorqueSource::Zero, [0.0; 2]),
        };
        if !tau.iter().all(|v| v.is_finite()) {
            return Err(NonFiniteTorqueError {
                cycle: self.cycle,
                tau,
            });
        }
        let noise = self.noise.torque_noise(self.cycle);
        let applied = [tau[0] + noise[0], tau[1] + noise[1]];
        self.state =
            self.arm
                .integrate(&self.state, &Vector2::from(applied), self.ts, self.substeps);
        let actuation = Actuation {
            cycle: self.cycle,
            source,
            tau,
            noise,
            applied,
        };
        self.last_tau = tau;
        self.cycle += 1;
        Ok(actuation)
    }
}

/// The controller's side of the cycle: the reference and the adaptive controller.
#[derive(Debug, Clone)]
pub struct ControllerSide {
    controller: FlexiblePid,
    reference: ReferenceSpec,
}

impl ControllerSide {
    pub fn new(config: &Config) -> Self {
        Self {
            controller: FlexiblePid::new(
                config.run.controller,
                config.controller,
                config.rbf,
                config.arm,
                config.run.ts_s,
            ),
            reference: config.reference.clone(),
        }
    }

    pub fn controller(&self) -> &FlexiblePid {
        &self.controller
    }

    /// τ_k and its internals for the state sample of cycle k.
    pub fn step(&mut self, sample: &PlantSample) -> ControllerOutput {
        let reference = self.reference.sample(sample.t);
        let sensor = SensorSample {
            q: Vector2::from(sample.q),
            dq: Vector2::from(sample.dq),
        };
        self.controller.step(&sensor, sample.t, &reference)
    }
}
