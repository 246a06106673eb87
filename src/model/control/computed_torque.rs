//! Computed torque in task space, the model-based baseline `ct`:
//!
//! ```text
//! τ = M̂(q) J⁺ (ẍ_d − J̇ q̇ − K_d ė − K_p e) + n̂(q, q̇),   e = x − x_d,  ė = ẋ − ẋ_d
//! ```
//!
//! With an exact model the closed loop is `ë + K_d ė + K_p e = J M⁻¹ w` (the torque noise w
//! only). M̂ and n̂ come from the `[model]` section, which is independent of `[arm]`: a payload
//! that the plant carries (`arm.m2`) is unknown to the model unless `model.m2` says so too.
//! Positions and the Jacobian use the measured kinematics, as every controller here does.
//!
//! [`ComputedTorque::step`] is pure: no I/O, no clock, no allocation, and no state.

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use super::gain_law::PidGains;
use super::jacobian::{damped_inverse, jacobian_rate_times_dq};
use super::{Controller, ControllerOutput, SensorSample};
use crate::model::arm::ArmParams;
use crate::model::reference::ReferenceSample;

/// The controller's dynamic model of the arm (`[model]`). Defaults are the spec's nominal arm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelParams {
    /// Link lengths in M̂ and n̂ (m).
    pub l1: f64,
    pub l2: f64,
    /// Point masses at the elbow and the end effector (kg), before `mass_scale`.
    pub m1: f64,
    pub m2: f64,
    /// Viscous friction (N·m·s/rad).
    pub a1: f64,
    pub a2: f64,
    /// Gravity along −y (m/s²).
    pub g: f64,
    /// Multiplies m1 and m2: 1 is the nominal model, 0.8 a model 20 % too light.
    pub mass_scale: f64,
}

impl Default for ModelParams {
    fn default() -> Self {
        let nominal = ArmParams::default();
        Self {
            l1: nominal.l1,
            l2: nominal.l2,
            m1: nominal.m1,
            m2: nominal.m2,
            a1: nominal.a1,
            a2: nominal.a2,
            g: nominal.g,
            mass_scale: 1.0,
        }
    }
}

impl ModelParams {
    /// The model as arm parameters, masses scaled: the plant's own formulas give M̂ and n̂.
    pub fn arm(&self) -> ArmParams {
        ArmParams {
            l1: self.l1,
            l2: self.l2,
            m1: self.m1 * self.mass_scale,
            m2: self.m2 * self.mass_scale,
            a1: self.a1,
            a2: self.a2,
            g: self.g,
        }
    }
}

/// The task-space PD gains of `ct` (`[ct]`), the same on both axes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CtParams {
    /// K_p (1/s²).
    pub kp: f64,
    /// K_d (1/s).
    pub kd: f64,
}

impl Default for CtParams {
    /// ω = 100 rad/s, critically damped: `s² + 200 s + 10⁴ = (s + 100)²`.
    fn default() -> Self {
        Self {
            kp: 10_000.0,
            kd: 200.0,
        }
    }
}

/// Computed torque on a model, with the damped Jacobian inverse of spec §3.
#[derive(Debug, Clone)]
pub struct ComputedTorque {
    gains: CtParams,
    /// M̂ and n̂.
    model: ArmParams,
    /// x = fk(q) and J(q).
    kinematics: ArmParams,
    lambda: f64,
}

impl ComputedTorque {
    pub fn new(gains: CtParams, model: ModelParams, kinematics: ArmParams, lambda: f64) -> Self {
        Self {
            gains,
            model: model.arm(),
            kinematics,
            lambda,
        }
    }

    pub fn step(
        &mut self,
        sensor: &SensorSample,
        t: f64,
        reference: &ReferenceSample,
    ) -> ControllerOutput {
        let CtParams { kp, kd } = self.gains;
        let (q, dq) = (&sensor.q, &sensor.dq);
        let x = self.kinematics.forward_kinematics(q);
        let jacobian = self.kinematics.jacobian(q);
        let dx = jacobian * dq;
        let e = x - reference.x;
        let de = dx - reference.dx;
        let u_pd = de * kd + e * kp;
        let task_acceleration =
            reference.ddx - jacobian_rate_times_dq(&self.kinematics, q, dq) - u_pd;
        let joint_acceleration = damped_inverse(&jacobian, self.lambda) * task_acceleration;
        let tau = self.model.mass_matrix(q) * joint_acceleration + self.model.bias_torque(q, dq);
        let gains = PidGains { kp, kd, ki: 0.0 };
        ControllerOutput {
            t,
            tau,
            x,
            dx,
            x_d: reference.x,
            dx_d: reference.dx,
            e,
            de,
            ev: Vector2::zeros(),
            k0: Vector2::zeros(),
            gains: [gains; 2],
            u_pid: u_pd,
            u_nn: Vector2::zeros(),
        }
    }
}

impl Controller for ComputedTorque {
    fn name(&self) -> &str {
        "ct"
    }

    fn step(
        &mut self,
        sensor: &SensorSample,
        t: f64,
        reference: &ReferenceSample,
    ) -> ControllerOutput {
        ComputedTorque::step(self, sensor, t, reference)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// With the exact model, the commanded torque produces exactly the commanded task-space
    /// acceleration `ẍ_d − K_d ė − K_p e` (away from the singularity, λ = 0).
    #[test]
    fn an_exact_model_yields_the_commanded_task_acceleration() {
        let arm = ArmParams::default();
        let mut ct = ComputedTorque::new(CtParams::default(), ModelParams::default(), arm, 0.0);
        let sensor = SensorSample {
            q: Vector2::new(-0.7, 1.6),
            dq: Vector2::new(0.8, -1.3),
            ..Default::default()
        };
        let reference = ReferenceSample {
            x: arm.forward_kinematics(&sensor.q) + Vector2::new(0.002, -0.001),
            dx: Vector2::new(0.1, 0.05),
            ddx: Vector2::new(-2.0, 3.0),
        };
        let out = ct.step(&sensor, 0.0, &reference);
        let ddq = arm.forward_dynamics(&sensor.q, &sensor.dq, &out.tau);
        let achieved =
            arm.jacobian(&sensor.q) * ddq + jacobian_rate_times_dq(&arm, &sensor.q, &sensor.dq);
        let wanted = reference.ddx - out.de * 200.0 - out.e * 10_000.0;
        assert!(
            (achieved - wanted).norm() < 1e-9 * wanted.norm(),
            "{achieved:?} {wanted:?}"
        );
    }

    #[test]
    fn the_model_is_independent_of_the_plant_and_scales_its_masses() {
        let model = ModelParams {
            mass_scale: 0.5,
            ..ModelParams::default()
        };
        assert_eq!(model.arm().m2, 1.75);
        assert_eq!(model.arm().m1, 3.5);
        assert_eq!(ModelParams::default().arm(), ArmParams::default());
    }
}
