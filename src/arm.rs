//! The plant: a 2-link arm in a vertical plane with point masses at the link ends
//! (spec §1, paper eq. 16), its kinematics, and RK4 integration.
//!
//! Everything here is a pure function of its arguments: no I/O, no clock, no allocation.

use nalgebra::{Matrix2, Vector2};
use serde::{Deserialize, Serialize};

/// Physical parameters of the arm. Angles are measured from +x, q2 relative to link 1,
/// gravity along −y.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ArmParams {
    /// Length of link 1 (m).
    pub l1: f64,
    /// Length of link 2 (m).
    pub l2: f64,
    /// Point mass at the elbow (kg).
    pub m1: f64,
    /// Point mass at the end effector (kg).
    pub m2: f64,
    /// Viscous friction of joint 1 (N·m·s/rad).
    pub a1: f64,
    /// Viscous friction of joint 2 (N·m·s/rad).
    pub a2: f64,
    /// Gravitational acceleration (m/s²).
    pub g: f64,
}

impl Default for ArmParams {
    fn default() -> Self {
        Self {
            l1: 0.2,
            l2: 0.3,
            m1: 7.0,
            m2: 3.5,
            a1: 3.0,
            a2: 10.0,
            g: 9.81,
        }
    }
}

/// Identifies the plant's arithmetic (1 = before torque switches within a sample; bump whenever
/// the plant's floating-point results change), logged with every run so that a re-simulation
/// of an older log can say it cannot be bit-exact.
pub const PHYSICS_VERSION: u32 = 2;

/// The applied torque (τ + noise, N·m) that acts from `offset_ns` into the sample until the
/// next switch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TorqueSwitch {
    pub offset_ns: u64,
    pub applied: Vector2<f64>,
}

/// Joint positions and velocities.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ArmState {
    pub q: Vector2<f64>,
    pub dq: Vector2<f64>,
}

/// Which of the two inverse-kinematics solutions to take.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Elbow {
    /// `q2 = +acos(..)`: with the spec's conventions the elbow lies below the base→tip line.
    Positive,
    /// `q2 = −acos(..)`.
    Negative,
}

/// A point that the arm cannot reach.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("point ({x}, {y}) is at radius {radius} m, outside the workspace [{inner}, {outer}] m")]
pub struct UnreachableError {
    pub x: f64,
    pub y: f64,
    pub radius: f64,
    pub inner: f64,
    pub outer: f64,
}

impl ArmParams {
    /// Inner and outer radius of the reachable annulus.
    pub fn workspace(&self) -> (f64, f64) {
        ((self.l1 - self.l2).abs(), self.l1 + self.l2)
    }

    /// Mass matrix M(q).
    pub fn mass_matrix(&self, q: &Vector2<f64>) -> Matrix2<f64> {
        let c2 = q.y.cos();
        let m2l2l2 = self.m2 * self.l2 * self.l2;
        let m2l1l2c2 = self.m2 * self.l1 * self.l2 * c2;
        let m11 = m2l2l2 + 2.0 * m2l1l2c2 + (self.m1 + self.m2) * self.l1 * self.l1;
        let m12 = m2l2l2 + m2l1l2c2;
        Matrix2::new(m11, m12, m12, m2l2l2)
    }

    /// Coriolis, centrifugal, gravity and friction terms n(q, dq).
    pub fn bias_torque(&self, q: &Vector2<f64>, dq: &Vector2<f64>) -> Vector2<f64> {
        let h = self.m2 * self.l1 * self.l2 * q.y.sin();
        let gravity_link2 = self.m2 * self.l2 * self.g * (q.x + q.y).cos();
        let n1 = -h * dq.y * (dq.y + 2.0 * dq.x)
            + gravity_link2
            + (self.m1 + self.m2) * self.l1 * self.g * q.x.cos()
            + self.a1 * dq.x;
        let n2 = h * dq.x * dq.x + gravity_link2 + self.a2 * dq.y;
        Vector2::new(n1, n2)
    }

    /// Joint accelerations from `M(q) ddq = τ − n(q, dq)`, solved in closed form.
    ///
    /// The same formulas as [`Self::mass_matrix`] and [`Self::bias_torque`], written for the
    /// integrator's inner loop: two `sin_cos` calls (cos(q1+q2) by the angle-sum identity) and
    /// one division.
    pub fn forward_dynamics(
        &self,
        q: &Vector2<f64>,
        dq: &Vector2<f64>,
        tau: &Vector2<f64>,
    ) -> Vector2<f64> {
        let (s1, c1) = q.x.sin_cos();
        let (s2, c2) = q.y.sin_cos();
        let c12 = c1 * c2 - s1 * s2;
        let m2l2l2 = self.m2 * self.l2 * self.l2;
        let m2l1l2 = self.m2 * self.l1 * self.l2;
        let m11 = m2l2l2 + 2.0 * (m2l1l2 * c2) + (self.m1 + self.m2) * self.l1 * self.l1;
        let m12 = m2l2l2 + m2l1l2 * c2;
        let m22 = m2l2l2;
        let h = m2l1l2 * s2;
        let gravity_link2 = self.m2 * self.l2 * self.g * c12;
        let n1 = -h * dq.y * (dq.y + 2.0 * dq.x)
            + gravity_link2
            + (self.m1 + self.m2) * self.l1 * self.g * c1
            + self.a1 * dq.x;
        let n2 = h * dq.x * dq.x + gravity_link2 + self.a2 * dq.y;
        let (r1, r2) = (tau.x - n1, tau.y - n2);
        let inverse_det = 1.0 / (m11 * m22 - m12 * m12);
        Vector2::new(
            (m22 * r1 - m12 * r2) * inverse_det,
            (m11 * r2 - m12 * r1) * inverse_det,
        )
    }

    /// End-effector position.
    pub fn forward_kinematics(&self, q: &Vector2<f64>) -> Vector2<f64> {
        let q12 = q.x + q.y;
        Vector2::new(
            self.l1 * q.x.cos() + self.l2 * q12.cos(),
            self.l1 * q.x.sin() + self.l2 * q12.sin(),
        )
    }

    /// Elbow position (end of link 1).
    pub fn elbow_position(&self, q: &Vector2<f64>) -> Vector2<f64> {
        Vector2::new(self.l1 * q.x.cos(), self.l1 * q.x.sin())
    }

    /// Task-space Jacobian ∂x/∂q.
    pub fn jacobian(&self, q: &Vector2<f64>) -> Matrix2<f64> {
        let (s1, c1) = q.x.sin_cos();
        let (s12, c12) = (q.x + q.y).sin_cos();
        Matrix2::new(
            -self.l1 * s1 - self.l2 * s12,
            -self.l2 * s12,
            self.l1 * c1 + self.l2 * c12,
            self.l2 * c12,
        )
    }

    /// Analytic inverse kinematics (spec §7). Points outside the annulus are rejected; the
    /// acos argument is still clamped so that points on the boundary are exact.
    pub fn inverse_kinematics(
        &self,
        x: &Vector2<f64>,
        elbow: Elbow,
    ) -> Result<Vector2<f64>, UnreachableError> {
        let (inner, outer) = self.workspace();
        let radius = x.norm();
        let tolerance = 1e-12;
        if !(radius >= inner - tolerance && radius <= outer + tolerance) {
            return Err(UnreachableError {
                x: x.x,
                y: x.y,
                radius,
                inner,
                outer,
            });
        }
        let cos_q2 = ((x.x * x.x + x.y * x.y - self.l1 * self.l1 - self.l2 * self.l2)
            / (2.0 * self.l1 * self.l2))
            .clamp(-1.0, 1.0);
        let q2 = match elbow {
            Elbow::Positive => cos_q2.acos(),
            Elbow::Negative => -cos_q2.acos(),
        };
        let q1 = x.y.atan2(x.x) - (self.l2 * q2.sin()).atan2(self.l1 + self.l2 * q2.cos());
        Ok(Vector2::new(q1, q2))
    }

    /// Kinetic plus potential energy (potential zero at y = 0).
    pub fn energy(&self, state: &ArmState) -> f64 {
        let kinetic = 0.5 * state.dq.dot(&(self.mass_matrix(&state.q) * state.dq));
        let elbow_height = self.l1 * state.q.x.sin();
        let tip_height = self.forward_kinematics(&state.q).y;
        kinetic + self.g * (self.m1 * elbow_height + self.m2 * tip_height)
    }

    fn derivative(&self, state: &ArmState, tau: &Vector2<f64>) -> ArmState {
        ArmState {
            q: state.dq,
            dq: self.forward_dynamics(&state.q, &state.dq, tau),
        }
    }

    /// One classical RK4 step of length `h` with the torque held constant.
    pub fn rk4_step(&self, state: &ArmState, tau: &Vector2<f64>, h: f64) -> ArmState {
        let shifted = |by: &ArmState, scale: f64| ArmState {
            q: state.q + by.q * scale,
            dq: state.dq + by.dq * scale,
        };
        let k1 = self.derivative(state, tau);
        let k2 = self.derivative(&shifted(&k1, 0.5 * h), tau);
        let k3 = self.derivative(&shifted(&k2, 0.5 * h), tau);
        let k4 = self.derivative(&shifted(&k3, h), tau);
        let sixth = h / 6.0;
        ArmState {
            q: state.q + (k1.q + (k2.q + k3.q) * 2.0 + k4.q) * sixth,
            dq: state.dq + (k1.dq + (k2.dq + k3.dq) * 2.0 + k4.dq) * sixth,
        }
    }

    /// PROVISIONAL (replaced by the integrator work): one sample with a piecewise-constant
    /// torque, see [`TorqueSwitch`].
    pub fn integrate_switched(
        &self,
        state: &ArmState,
        switches: &[TorqueSwitch],
        dt: f64,
        period_ns: u64,
        substeps: u32,
    ) -> ArmState {
        let Some(first) = switches.first() else {
            return self.integrate(state, &Vector2::zeros(), dt, substeps);
        };
        if switches.len() == 1 {
            return self.integrate(state, &first.applied, dt, substeps);
        }
        let h = dt / f64::from(substeps);
        let at = |offset_ns: u64| dt * (offset_ns as f64 / period_ns as f64);
        let mut next = *state;
        let mut index = 0;
        for j in 0..substeps {
            let start = f64::from(j) * h;
            let end_units = u64::from(j + 1) * period_ns;
            let mut from = start;
            while index + 1 < switches.len()
                && switches[index + 1].offset_ns * u64::from(substeps) < end_units
            {
                let instant = switches[index + 1].offset_ns;
                if instant * u64::from(substeps) > u64::from(j) * period_ns {
                    let split = at(instant);
                    next = self.rk4_step(&next, &switches[index].applied, split - from);
                    from = split;
                }
                index += 1;
            }
            let step = if from == start { h } else { start + h - from };
            next = self.rk4_step(&next, &switches[index].applied, step);
        }
        next
    }

    /// Integrates over one sample of length `dt` in `substeps` RK4 steps, with the torque held
    /// (zero-order hold).
    pub fn integrate(
        &self,
        state: &ArmState,
        tau: &Vector2<f64>,
        dt: f64,
        substeps: u32,
    ) -> ArmState {
        let h = dt / f64::from(substeps);
        let mut next = *state;
        for _ in 0..substeps {
            next = self.rk4_step(&next, tau, h);
        }
        next
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frictionless() -> ArmParams {
        ArmParams {
            a1: 0.0,
            a2: 0.0,
            ..ArmParams::default()
        }
    }

    #[test]
    fn energy_is_conserved_without_friction_and_torque() {
        let arm = frictionless();
        let mut state = ArmState {
            q: Vector2::new(0.3, 1.1),
            dq: Vector2::new(0.5, -0.7),
        };
        let initial = arm.energy(&state);
        for _ in 0..2000 {
            state = arm.integrate(&state, &Vector2::zeros(), 1e-3, 10);
        }
        let drift = (arm.energy(&state) - initial).abs();
        assert!(drift < 1e-9, "energy drift {drift} J over 2 s");
        assert!(state.dq.norm() > 0.1, "the arm must actually have moved");
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let arm = ArmParams::default();
        let h = 1e-6;
        for q in [
            Vector2::new(0.3, 1.1),
            Vector2::new(-2.0, 0.4),
            Vector2::new(1.5, 2.9),
        ] {
            let jacobian = arm.jacobian(&q);
            for column in 0..2 {
                let mut step = Vector2::zeros();
                step[column] = h;
                let numeric = (arm.forward_kinematics(&(q + step))
                    - arm.forward_kinematics(&(q - step)))
                    / (2.0 * h);
                for row in 0..2 {
                    assert!(
                        (numeric[row] - jacobian[(row, column)]).abs() < 1e-8,
                        "J[{row},{column}] at {q:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn inverse_kinematics_round_trips_for_both_elbows() {
        let arm = ArmParams::default();
        for point in [
            Vector2::new(0.2, 0.1),
            Vector2::new(0.45, 0.0),
            Vector2::new(0.15, -0.05),
            Vector2::new(-0.3, 0.2),
            Vector2::new(0.35, 0.25),
        ] {
            for elbow in [Elbow::Positive, Elbow::Negative] {
                let q = arm.inverse_kinematics(&point, elbow).unwrap();
                let back = arm.forward_kinematics(&q);
                assert!((back - point).norm() < 1e-12, "{point:?} {elbow:?}");
                assert_eq!(q.y >= 0.0, elbow == Elbow::Positive);
            }
        }
    }

    #[test]
    fn inverse_kinematics_rejects_unreachable_points() {
        let arm = ArmParams::default();
        assert!(
            arm.inverse_kinematics(&Vector2::new(0.6, 0.0), Elbow::Positive)
                .is_err()
        );
        assert!(
            arm.inverse_kinematics(&Vector2::new(0.05, 0.0), Elbow::Positive)
                .is_err()
        );
        assert!(
            arm.inverse_kinematics(&Vector2::new(0.1, 0.0), Elbow::Positive)
                .is_ok()
        );
    }

    #[test]
    fn dynamics_solve_the_mass_matrix_equation() {
        let arm = ArmParams::default();
        let (q, dq, tau) = (
            Vector2::new(0.4, 0.9),
            Vector2::new(-1.0, 2.0),
            Vector2::new(3.0, -1.5),
        );
        let ddq = arm.forward_dynamics(&q, &dq, &tau);
        let residual = arm.mass_matrix(&q) * ddq + arm.bias_torque(&q, &dq) - tau;
        assert!(residual.norm() < 1e-12);
    }
}
