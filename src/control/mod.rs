//! The task-space flexible PID family (paper eqs. 5–9, spec §2): cPID, aPID and anPID are one
//! controller with two switches, the gain law and the network.
//!
//! [`FlexiblePid::step`] is pure computation on explicit state: no I/O, no clock, no allocation.

pub mod gain_law;
pub mod jacobian;
pub mod rbf;
pub mod signals;

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use crate::arm::ArmParams;
use crate::reference::ReferenceSample;
use gain_law::{PidGains, adapt_k0, forgetting, pid_gains};
use jacobian::damped_inverse;
use rbf::{RbfActivations, RbfParams, output_and_learn};

/// Which member of the family runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ControllerKind {
    /// Conventional PID: k0 ≡ 0, no network.
    Cpid,
    /// Adaptive gains (k0 learning), no network.
    Apid,
    /// Adaptive gains plus the RBF network.
    Anpid,
}

impl ControllerKind {
    pub const ALL: [ControllerKind; 3] = [Self::Cpid, Self::Apid, Self::Anpid];

    pub fn name(self) -> &'static str {
        match self {
            Self::Cpid => "cpid",
            Self::Apid => "apid",
            Self::Anpid => "anpid",
        }
    }

    pub fn adapts_gains(self) -> bool {
        !matches!(self, Self::Cpid)
    }

    pub fn uses_network(self) -> bool {
        matches!(self, Self::Anpid)
    }
}

/// A controller name that is not one of cpid, apid, anpid.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown controller `{0}` (expected cpid, apid or anpid)")]
pub struct UnknownControllerError(pub String);

impl std::str::FromStr for ControllerKind {
    type Err = UnknownControllerError;

    fn from_str(name: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|kind| kind.name() == name)
            .ok_or_else(|| UnknownControllerError(name.to_owned()))
    }
}

impl std::fmt::Display for ControllerKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Gains and learning rates. Defaults are the paper's values and the spec's choices.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerParams {
    /// Integral weight of the virtual error (both axes).
    pub k1: f64,
    /// Proportional weight of the virtual error (both axes).
    pub k2: f64,
    /// Forgetting rate of the gain law.
    pub alpha0: f64,
    /// Learning rate of the gain law.
    pub beta0: f64,
    /// Forgetting rate of the network weights.
    pub alpha_w: f64,
    /// Learning rate of the network weights.
    pub beta_w: f64,
    /// Scalar of the task-space inertia estimate M̄ = mbar·I.
    pub mbar: f64,
    /// Damping of the Jacobian inverse (m); 0 is the plain inverse.
    pub lambda: f64,
}

impl Default for ControllerParams {
    fn default() -> Self {
        Self {
            k1: 5.0,
            k2: 50.0,
            alpha0: 0.01,
            beta0: 40.0,
            alpha_w: 0.01,
            beta_w: 50.0,
            mbar: 0.1,
            lambda: 0.01,
        }
    }
}

/// The adaptive state carried from sample to sample. All zero at k = 0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControllerState {
    /// ∫e dt.
    pub integral: Vector2<f64>,
    /// Gain-law state per axis.
    pub k0: Vector2<f64>,
    /// Network weights W, one row of 256 per axis.
    pub weights: [RbfActivations; 2],
}

impl Default for ControllerState {
    fn default() -> Self {
        Self {
            integral: Vector2::zeros(),
            k0: Vector2::zeros(),
            weights: [RbfActivations::zeros(); 2],
        }
    }
}

/// A snapshot whose length does not fit the controller it is restored into.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("a controller snapshot holds {got} values, this controller's state has {expected}")]
pub struct SnapshotLengthError {
    pub got: usize,
    pub expected: usize,
}

impl ControllerState {
    /// Values in a snapshot: integral, k0, then the weights row by row.
    pub const SNAPSHOT_VALUES: usize = 4 + 2 * rbf::RBF_NEURONS;

    /// The state flattened (integral, k0, weights row by row), appended to `out`.
    pub fn snapshot_into(&self, out: &mut Vec<f64>) {
        out.extend_from_slice(self.integral.as_slice());
        out.extend_from_slice(self.k0.as_slice());
        for row in &self.weights {
            out.extend_from_slice(row.as_slice());
        }
    }

    /// The state of [`Self::snapshot_into`]'s values, bit for bit.
    pub fn from_snapshot(values: &[f64]) -> Result<Self, SnapshotLengthError> {
        if values.len() != Self::SNAPSHOT_VALUES {
            return Err(SnapshotLengthError {
                got: values.len(),
                expected: Self::SNAPSHOT_VALUES,
            });
        }
        let n = rbf::RBF_NEURONS;
        Ok(Self {
            integral: Vector2::new(values[0], values[1]),
            k0: Vector2::new(values[2], values[3]),
            weights: [
                RbfActivations::from_column_slice(&values[4..4 + n]),
                RbfActivations::from_column_slice(&values[4 + n..4 + 2 * n]),
            ],
        })
    }
}

/// Joint measurement at t_k.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SensorSample {
    pub q: Vector2<f64>,
    pub dq: Vector2<f64>,
}

/// The torque of one sample and every internal signal that produced it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ControllerOutput {
    pub t: f64,
    pub tau: Vector2<f64>,
    pub x: Vector2<f64>,
    pub dx: Vector2<f64>,
    pub x_d: Vector2<f64>,
    pub dx_d: Vector2<f64>,
    pub e: Vector2<f64>,
    pub de: Vector2<f64>,
    pub ev: Vector2<f64>,
    /// k0 of sample k (before its update).
    pub k0: Vector2<f64>,
    pub gains: [PidGains; 2],
    pub u_pid: Vector2<f64>,
    pub u_nn: Vector2<f64>,
}

/// cPID, aPID or anPID with its parameters and state.
#[derive(Debug, Clone)]
pub struct FlexiblePid {
    kind: ControllerKind,
    params: ControllerParams,
    rbf: RbfParams,
    /// The controller's kinematic model of the arm.
    kinematics: ArmParams,
    ts: f64,
    state: ControllerState,
    activations: RbfActivations,
}

impl FlexiblePid {
    pub fn new(
        kind: ControllerKind,
        params: ControllerParams,
        rbf: RbfParams,
        kinematics: ArmParams,
        ts: f64,
    ) -> Self {
        Self {
            kind,
            params,
            rbf,
            kinematics,
            ts,
            state: ControllerState::default(),
            activations: RbfActivations::zeros(),
        }
    }

    pub fn kind(&self) -> ControllerKind {
        self.kind
    }

    pub fn state(&self) -> &ControllerState {
        &self.state
    }

    /// The adaptive state flattened into `out` (cleared first): a snapshot.
    pub fn snapshot(&self, out: &mut Vec<f64>) {
        out.clear();
        self.state.snapshot_into(out);
    }

    /// Continues from a [`Self::snapshot`], bit for bit.
    pub fn restore(&mut self, values: &[f64]) -> Result<(), SnapshotLengthError> {
        self.state = ControllerState::from_snapshot(values)?;
        Ok(())
    }

    /// One controller sample: measure, compare with the reference, compute τ_k, and advance
    /// I, k0 and W by forward Euler using the values of sample k (W in the same pass that
    /// computes u_NN).
    pub fn step(
        &mut self,
        sensor: &SensorSample,
        t: f64,
        reference: &ReferenceSample,
    ) -> ControllerOutput {
        let p = &self.params;
        let x = self.kinematics.forward_kinematics(&sensor.q);
        let jacobian = self.kinematics.jacobian(&sensor.q);
        let dx = jacobian * sensor.dq;
        let e = x - reference.x;
        let de = dx - reference.dx;
        let integral = self.state.integral;
        let ev = de + e * p.k2 + integral * p.k1;
        let k0 = self.state.k0;
        let gains = [pid_gains(p.k1, p.k2, k0.x), pid_gains(p.k1, p.k2, k0.y)];
        let u_pid = Vector2::new(
            gains[0].kp * e.x + gains[0].kd * de.x + gains[0].ki * integral.x,
            gains[1].kp * e.y + gains[1].kd * de.y + gains[1].ki * integral.y,
        );
        let u_nn = if self.kind.uses_network() {
            let z = [sensor.q.x, sensor.q.y, sensor.dq.x, sensor.dq.y];
            self.rbf.activations(&z, &mut self.activations);
            let mut output = [0.0; 2];
            for (axis, (row, out)) in self.state.weights.iter_mut().zip(&mut output).enumerate() {
                let decay = -p.alpha_w * forgetting(e[axis]);
                let drive = p.beta_w * ev[axis];
                *out = output_and_learn(row, &self.activations, decay, drive, self.ts);
            }
            Vector2::from(output)
        } else {
            Vector2::zeros()
        };
        let u = u_pid + u_nn;
        let tau = -(damped_inverse(&jacobian, p.lambda) * u) * p.mbar;

        self.state.integral = integral + e * self.ts;
        if self.kind.adapts_gains() {
            self.state.k0 = Vector2::new(
                adapt_k0(k0.x, e.x, ev.x, p.alpha0, p.beta0, self.ts),
                adapt_k0(k0.y, e.y, ev.y, p.alpha0, p.beta0, self.ts),
            );
        }

        ControllerOutput {
            t,
            tau,
            x,
            dx,
            x_d: reference.x,
            dx_d: reference.dx,
            e,
            de,
            ev,
            k0,
            gains,
            u_pid,
            u_nn,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn controller(kind: ControllerKind) -> FlexiblePid {
        FlexiblePid::new(
            kind,
            ControllerParams::default(),
            RbfParams::default(),
            ArmParams::default(),
            1e-3,
        )
    }

    #[test]
    fn cpid_keeps_the_conventional_gains() {
        let mut cpid = controller(ControllerKind::Cpid);
        let sensor = SensorSample {
            q: Vector2::new(0.2, 1.2),
            dq: Vector2::new(0.1, -0.3),
        };
        let reference = ReferenceSample {
            x: Vector2::new(0.3, 0.1),
            ..Default::default()
        };
        for k in 0..10 {
            let out = cpid.step(&sensor, k as f64 * 1e-3, &reference);
            for axis in out.gains {
                assert_eq!(axis, pid_gains(5.0, 50.0, 0.0));
                assert_eq!((axis.kp, axis.kd, axis.ki), (2505.0, 100.0, 250.0));
            }
            assert_eq!(out.u_nn, Vector2::zeros());
        }
        assert_eq!(cpid.state().k0, Vector2::zeros());
    }

    #[test]
    fn a_restored_snapshot_continues_bit_for_bit() {
        let sensor = SensorSample {
            q: Vector2::new(0.2, 1.2),
            dq: Vector2::new(0.1, 0.0),
        };
        let reference = ReferenceSample {
            x: Vector2::new(0.3, 0.1),
            ..Default::default()
        };
        let mut original = controller(ControllerKind::Anpid);
        for k in 0..7 {
            original.step(&sensor, k as f64 * 1e-3, &reference);
        }
        let mut values = Vec::new();
        original.snapshot(&mut values);
        assert_eq!(values.len(), ControllerState::SNAPSHOT_VALUES);
        let mut restored = controller(ControllerKind::Anpid);
        restored.restore(&values).unwrap();
        for k in 7..12 {
            let a = original.step(&sensor, k as f64 * 1e-3, &reference);
            let b = restored.step(&sensor, k as f64 * 1e-3, &reference);
            assert_eq!(a.tau.map(f64::to_bits), b.tau.map(f64::to_bits));
        }
        assert!(restored.restore(&values[1..]).is_err());
    }

    #[test]
    fn adaptive_variants_learn_from_the_error() {
        let sensor = SensorSample {
            q: Vector2::new(0.2, 1.2),
            dq: Vector2::zeros(),
        };
        let reference = ReferenceSample {
            x: Vector2::new(0.3, 0.1),
            ..Default::default()
        };
        let mut apid = controller(ControllerKind::Apid);
        let mut anpid = controller(ControllerKind::Anpid);
        for k in 0..5 {
            apid.step(&sensor, k as f64 * 1e-3, &reference);
            anpid.step(&sensor, k as f64 * 1e-3, &reference);
        }
        assert!(apid.state().k0.iter().all(|k0| *k0 > 0.0));
        assert!(apid.state().weights.iter().flatten().all(|w| *w == 0.0));
        assert!(anpid.state().weights.iter().flatten().any(|w| *w != 0.0));
        let out = anpid.step(&sensor, 5e-3, &reference);
        assert!(out.u_nn.norm() > 0.0);
    }

    #[test]
    fn torque_opposes_the_task_space_error() {
        let arm = ArmParams::default();
        let q = Vector2::new(0.3, 1.4);
        let x = arm.forward_kinematics(&q);
        let mut cpid = controller(ControllerKind::Cpid);
        let sensor = SensorSample {
            q,
            dq: Vector2::zeros(),
        };
        let reference = ReferenceSample {
            x: x - Vector2::new(0.01, 0.0),
            ..Default::default()
        };
        let out = cpid.step(&sensor, 0.0, &reference);
        let task_acceleration = arm.jacobian(&q) * out.tau;
        assert!(task_acceleration.x < 0.0, "{task_acceleration:?}");
    }
}
