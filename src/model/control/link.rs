//! `anpid_link`: the model-free flexible PID that survives link delay.
//!
//! The structure is the paper's anPID (eqs. 5–9: virtual error, flexible gains, RBF network,
//! τ = −M̄ J⁺ u with M̄ = mbar·I), with four changes aimed at a command that acts a transport
//! delay after the state it was computed from:
//!
//! 1. **The delay from the measured age.** `d̂ = w_age · age + delay_s`, where `age` is the
//!    transport delay the loop measured for the newest command the plant applied
//!    ([`super::SensorSample::command_age_s`]) and `delay_s` a fixed, configured estimate.
//! 2. **The equaliser.** Each torque is held back `n = round((equalize_s − d̂)/Ts)` samples, so
//!    that the loop delay `D = d̂ + n Ts` is `equalize_s` for every link delay below it: the
//!    plant sees the same loop whatever the link does up to there.
//! 3. **Prediction by the horizon h = min(D, horizon_max_s).** The error the law sees is the
//!    one expected when the command acts. The task-space state is carried forward from the
//!    measured velocity and an acceleration that needs no model, the reference's (the arm is
//!    meant to follow it) blended with a finite difference of the measured velocity:
//!    `a = c_r ẍ_d + c_m (ẋ_k − ẋ_{k−1})/Ts`, `x̂ = x + ẋ h + ½ a h²`, `ẋ̂ = ẋ + a h`; the
//!    reference by its own Taylor series, `x_d⁺ = x_d + ẋ_d h + ½ ẍ_d h²`,
//!    `ẋ_d⁺ = ẋ_d + ẍ_d h`; then `ê = x̂ − x_d⁺`, `ê̇ = ẋ̂ − ẋ_d⁺`.
//! 4. **Back-off beyond the delay it is tuned for.** With `σ = min(1, (backoff_s/D)^p)` both
//!    learning rates, the bound of k0 and (`backoff_k2`) K2 scale by σ, so that a long delay
//!    leaves a loop softer than cPID's, which survives it. k0 is always bounded by `k0_max`:
//!    the stiffness the loop delay `equalize_s` still carries.
//!
//! Every term is computed from the measurement, the reference and the configured gains: no
//! plant model (the `[model]` section is never read).

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use super::gain_law::{adapt_k0, forgetting, pid_gains};
use super::jacobian::damped_inverse;
use super::rbf::{self, RbfActivations, RbfParams, outputs_and_learn};
use super::{Controller, ControllerOutput, ControllerParams, SensorSample, SnapshotLengthError};
use crate::model::arm::ArmParams;
use crate::model::reference::ReferenceSample;

/// The parameters of `anpid_link` (`[anpid_link]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AnpidLinkParams {
    /// Integral weight of the virtual error.
    pub k1: f64,
    /// Proportional weight of the virtual error (before the back-off).
    pub k2: f64,
    /// Forgetting rate of the gain law.
    pub alpha0: f64,
    /// Learning rate of the gain law (before the back-off).
    pub beta0: f64,
    /// Upper bound of k0 (before the back-off).
    pub k0_max: f64,
    /// Forgetting rate of the network weights.
    pub alpha_w: f64,
    /// Learning rate of the network weights (before the back-off).
    pub beta_w: f64,
    /// M̄ = mbar·I, the paper's value.
    pub mbar: f64,
    /// Weight of the measured command age in the delay estimate d̂.
    pub age_weight: f64,
    /// Fixed part of the delay estimate d̂ (s).
    pub delay_s: f64,
    /// The prediction horizon h is d̂ clipped to this (s).
    pub horizon_max_s: f64,
    /// Weight c_r of the reference's acceleration in the predicted acceleration.
    pub accel_ref: f64,
    /// Weight c_m of the measured (finite-difference) acceleration.
    pub accel_meas: f64,
    /// Delay (s) up to which the gains and rates are not scaled down.
    pub backoff_s: f64,
    /// Exponent p of the back-off σ = (backoff_s/d̂)^p.
    pub backoff_power: f64,
    /// Weight of the horizon in the network's input: ξ is evaluated at `q + w h q̇`,
    /// `q̇ + w h q̈` (q̈ by finite difference), the joints when the torque acts (0: the
    /// measured joints, as the paper).
    pub net_predict: f64,
    /// Whether the back-off also scales K2 (false: K2 stays, only k0's bound and the rates
    /// shrink, so that a long delay leaves cPID's loop plus the frozen network).
    pub backoff_k2: bool,
    /// Learning rate of the reference feedforward `u_ff = Θ φ`, φ = (ẍ_d⁺, ẋ_d⁺): the same law
    /// as the network's, `Θ̇ = β_ff e_v φᵀ` (0: off, Θ stays 0).
    pub beta_ff: f64,
    /// The total delay (s) the controller equalises the loop to (0: off): each torque is held
    /// back `n = round((equalize_s − d̂)/Ts)` samples (clipped to [0, 63]), so that for every
    /// link delay up to `equalize_s` the plant sees the same loop delay.
    pub equalize_s: f64,
    /// The network's centres and widths, the paper's grid by default.
    pub rbf: RbfParams,
}

impl Default for AnpidLinkParams {
    fn default() -> Self {
        let paper = ControllerParams::default();
        Self {
            k1: paper.k1,
            k2: 50.0,
            alpha0: 100.0,
            beta0: 4_000.0,
            k0_max: 70.0,
            alpha_w: paper.alpha_w,
            beta_w: 100.0,
            mbar: paper.mbar,
            age_weight: 1.0,
            delay_s: 0.0,
            horizon_max_s: 0.04,
            accel_ref: 1.0,
            accel_meas: 0.0,
            backoff_s: 0.01,
            backoff_power: 1.0,
            equalize_s: 0.008,
            net_predict: 0.0,
            beta_ff: 0.0,
            backoff_k2: true,
            rbf: RbfParams::default(),
        }
    }
}

/// What `anpid_link` carries from sample to sample. All zero at k = 0.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkState {
    /// ∫ê dt.
    pub integral: Vector2<f64>,
    /// Gain-law state per axis.
    pub k0: Vector2<f64>,
    /// Network weights, one row of 256 per axis.
    pub weights: [RbfActivations; 2],
    /// ẋ of the previous sample, for the finite-difference acceleration.
    pub dx_prev: Vector2<f64>,
    /// 1 once `dx_prev` holds a sample (0 at k = 0: no difference yet).
    pub has_prev: f64,
    /// q̇ of the previous sample, for the network's predicted input.
    pub dq_prev: Vector2<f64>,
    /// The reference feedforward's gains Θ, row by row (2 × 4).
    pub theta: [[f64; 4]; 2],
    /// The torques of the last [`HOLD_BACK`] samples, by sample modulo [`HOLD_BACK`].
    pub held: [[f64; 2]; HOLD_BACK],
    /// Samples stepped so far (an integer held in a double for the snapshot).
    pub steps: f64,
}

/// Samples of torque the equaliser can hold back, plus the current one.
pub const HOLD_BACK: usize = 64;

impl Default for LinkState {
    fn default() -> Self {
        Self {
            integral: Vector2::zeros(),
            k0: Vector2::zeros(),
            weights: [RbfActivations::zeros(); 2],
            dx_prev: Vector2::zeros(),
            has_prev: 0.0,
            dq_prev: Vector2::zeros(),
            theta: [[0.0; 4]; 2],
            held: [[0.0; 2]; HOLD_BACK],
            steps: 0.0,
        }
    }
}

impl LinkState {
    /// Values in a snapshot: integral, k0, the weights row by row, ẋ_{k−1}, the flag,
    /// q̇_{k−1}, Θ row by row, the held torques, the step count.
    pub const SNAPSHOT_VALUES: usize = 4 + 2 * rbf::RBF_NEURONS + 5 + 8 + 2 * HOLD_BACK + 1;
}

/// The `anpid_link` controller: parameters, the damping λ of J⁺, kinematics and state.
#[derive(Debug, Clone)]
pub struct AnpidLink {
    params: AnpidLinkParams,
    lambda: f64,
    kinematics: ArmParams,
    ts: f64,
    state: LinkState,
    activations: RbfActivations,
}

impl AnpidLink {
    pub fn new(params: AnpidLinkParams, lambda: f64, kinematics: ArmParams, ts: f64) -> Self {
        Self {
            params,
            lambda,
            kinematics,
            ts,
            state: LinkState::default(),
            activations: RbfActivations::zeros(),
        }
    }

    pub fn state(&self) -> &LinkState {
        &self.state
    }

    /// The samples n the torque is held back, the loop delay d̂ + n Ts, the horizon h and the
    /// back-off σ for a measured age.
    pub fn schedule(&self, age_s: f64) -> (usize, f64, f64, f64) {
        let p = &self.params;
        // A non-finite age (a foreign sample gone wrong) is no delay information at all.
        let age = if age_s.is_finite() {
            age_s.max(0.0)
        } else {
            0.0
        };
        let link = p.age_weight * age + p.delay_s;
        let hold = if p.equalize_s > link {
            (((p.equalize_s - link) / self.ts).round() as usize).min(HOLD_BACK - 1)
        } else {
            0
        };
        let delay = link + hold as f64 * self.ts;
        let horizon = delay.min(p.horizon_max_s);
        let backoff = if delay > p.backoff_s && delay > 0.0 {
            (p.backoff_s / delay).powf(p.backoff_power).min(1.0)
        } else {
            1.0
        };
        (hold, delay, horizon, backoff)
    }
}

impl Controller for AnpidLink {
    fn name(&self) -> &str {
        "anpid_link"
    }

    fn step(
        &mut self,
        sensor: &SensorSample,
        t: f64,
        reference: &ReferenceSample,
    ) -> ControllerOutput {
        let p = self.params;
        let (hold, _, h, sigma) = self.schedule(sensor.command_age_s);
        let x = self.kinematics.forward_kinematics(&sensor.q);
        let jacobian = self.kinematics.jacobian(&sensor.q);
        let dx = jacobian * sensor.dq;
        let e = x - reference.x;
        let de = dx - reference.dx;

        // The prediction: measured state and reference, both carried h forward.
        let measured_accel = if self.state.has_prev != 0.0 {
            (dx - self.state.dx_prev) / self.ts
        } else {
            Vector2::zeros()
        };
        let accel = reference.ddx * p.accel_ref + measured_accel * p.accel_meas;
        let x_hat = x + dx * h + accel * (0.5 * h * h);
        let dx_hat = dx + accel * h;
        let x_d = reference.x + reference.dx * h + reference.ddx * (0.5 * h * h);
        let dx_d = reference.dx + reference.ddx * h;
        let e_hat = x_hat - x_d;
        let de_hat = dx_hat - dx_d;

        let k2 = if p.backoff_k2 { p.k2 * sigma } else { p.k2 };
        let integral = self.state.integral;
        let ev = de_hat + e_hat * k2 + integral * p.k1;
        let k0 = self.state.k0;
        let gains = [pid_gains(p.k1, k2, k0.x), pid_gains(p.k1, k2, k0.y)];
        let u_pid = Vector2::new(
            gains[0].kp * e_hat.x + gains[0].kd * de_hat.x + gains[0].ki * integral.x,
            gains[1].kp * e_hat.y + gains[1].kd * de_hat.y + gains[1].ki * integral.y,
        );
        let joint_accel = if self.state.has_prev != 0.0 {
            (sensor.dq - self.state.dq_prev) / self.ts
        } else {
            Vector2::zeros()
        };
        let lead = p.net_predict * h;
        let q_hat = sensor.q + sensor.dq * lead;
        let dq_hat = sensor.dq + joint_accel * lead;
        let z = [q_hat.x, q_hat.y, dq_hat.x, dq_hat.y];
        p.rbf.activations(&z, &mut self.activations);
        let decay = [0, 1].map(|axis| -p.alpha_w * forgetting(e_hat[axis]));
        let drive = [0, 1].map(|axis| p.beta_w * sigma * ev[axis]);
        let u_nn = Vector2::from(outputs_and_learn(
            &mut self.state.weights,
            &self.activations,
            decay,
            drive,
            self.ts,
        ));
        // The reference feedforward, learnt like the network's weights from the same e_v.
        let phi = [reference.ddx.x, reference.ddx.y, dx_d.x, dx_d.y];
        let mut u_ff = Vector2::zeros();
        for (axis, row) in self.state.theta.iter_mut().enumerate() {
            let mut sum = 0.0;
            for (gain, regressor) in row.iter_mut().zip(phi) {
                sum += *gain * regressor;
                *gain += self.ts * p.beta_ff * sigma * ev[axis] * regressor;
            }
            u_ff[axis] = sum;
        }
        let u = u_pid + u_nn + u_ff;
        let computed = -(damped_inverse(&jacobian, self.lambda) * u) * p.mbar;
        // The equaliser: this sample's torque goes into the ring, the one of `hold` samples
        // ago comes out (zero before the first samples were computed).
        let steps = self.state.steps as usize;
        self.state.held[steps % HOLD_BACK] = computed.into();
        let tau = if hold <= steps {
            Vector2::from(self.state.held[(steps - hold) % HOLD_BACK])
        } else {
            Vector2::zeros()
        };
        self.state.steps += 1.0;

        self.state.integral = integral + e_hat * self.ts;
        let cap = p.k0_max * sigma;
        let beta0 = p.beta0 * sigma;
        self.state.k0 = Vector2::new(
            adapt_k0(k0.x, e_hat.x, ev.x, p.alpha0, beta0, self.ts).clamp(0.0, cap),
            adapt_k0(k0.y, e_hat.y, ev.y, p.alpha0, beta0, self.ts).clamp(0.0, cap),
        );
        self.state.dx_prev = dx;
        self.state.dq_prev = sensor.dq;
        self.state.has_prev = 1.0;

        ControllerOutput {
            t,
            tau,
            x,
            dx,
            x_d: reference.x,
            dx_d: reference.dx,
            // The measured error, not the predicted one: the log and the runners' divergence
            // watch read this field as the tracking error of sample k.
            e,
            de,
            ev,
            k0,
            gains,
            u_pid,
            u_nn,
        }
    }

    fn snapshot(&self, out: &mut Vec<f64>) {
        out.clear();
        let s = &self.state;
        out.extend_from_slice(s.integral.as_slice());
        out.extend_from_slice(s.k0.as_slice());
        for row in &s.weights {
            out.extend_from_slice(row.as_slice());
        }
        out.extend_from_slice(s.dx_prev.as_slice());
        out.push(s.has_prev);
        out.extend_from_slice(s.dq_prev.as_slice());
        for row in &s.theta {
            out.extend_from_slice(row);
        }
        for torque in &s.held {
            out.extend_from_slice(torque);
        }
        out.push(s.steps);
    }

    fn restore(&mut self, values: &[f64]) -> Result<(), SnapshotLengthError> {
        if values.len() != LinkState::SNAPSHOT_VALUES {
            return Err(SnapshotLengthError {
                got: values.len(),
                expected: LinkState::SNAPSHOT_VALUES,
            });
        }
        let n = rbf::RBF_NEURONS;
        let rest = 4 + 2 * n;
        let ring = rest + 13;
        let theta = [0, 1].map(|row| {
            let at = rest + 5 + 4 * row;
            [values[at], values[at + 1], values[at + 2], values[at + 3]]
        });
        let mut held = [[0.0; 2]; HOLD_BACK];
        for (slot, pair) in held.iter_mut().zip(values[ring..].chunks_exact(2)) {
            *slot = [pair[0], pair[1]];
        }
        self.state = LinkState {
            integral: Vector2::new(values[0], values[1]),
            k0: Vector2::new(values[2], values[3]),
            weights: [
                RbfActivations::from_column_slice(&values[4..4 + n]),
                RbfActivations::from_column_slice(&values[4 + n..rest]),
            ],
            dx_prev: Vector2::new(values[rest], values[rest + 1]),
            has_prev: values[rest + 2],
            dq_prev: Vector2::new(values[rest + 3], values[rest + 4]),
            theta,
            held,
            steps: values[ring + 2 * HOLD_BACK],
        };
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn controller(params: AnpidLinkParams) -> AnpidLink {
        AnpidLink::new(params, 0.01, ArmParams::default(), 1e-3)
    }

    fn sensor(age_s: f64) -> SensorSample {
        SensorSample {
            q: Vector2::new(0.2, 1.2),
            dq: Vector2::new(0.1, -0.2),
            command_age_s: age_s,
        }
    }

    fn reference() -> ReferenceSample {
        ReferenceSample {
            x: Vector2::new(0.3, 0.1),
            dx: Vector2::new(0.2, 0.0),
            ddx: Vector2::new(0.0, -1.0),
        }
    }

    #[test]
    fn the_equaliser_holds_every_link_delay_back_to_the_same_loop_delay() {
        let link = controller(AnpidLinkParams::default());
        for (age_ms, hold) in [(0.0, 8), (1.0, 7), (3.0, 5), (8.0, 0), (20.0, 0)] {
            let (n, delay, horizon, _) = link.schedule(age_ms * 1e-3);
            assert_eq!(n, hold, "{age_ms} ms");
            assert!(
                (delay - (age_ms * 1e-3).max(8e-3)).abs() < 1e-12,
                "{age_ms} ms"
            );
            assert_eq!(horizon, delay.min(0.04));
        }
        // The back-off starts beyond backoff_s and halves the gains at twice it.
        assert_eq!(link.schedule(0.0).3, 1.0);
        assert!((link.schedule(0.02).3 - 0.5).abs() < 1e-12);
        // A non-finite age is no information: the configured estimate alone.
        assert_eq!(link.schedule(f64::NAN), link.schedule(0.0));
    }

    #[test]
    fn a_held_torque_comes_out_hold_samples_later_bit_for_bit() {
        let mut held = controller(AnpidLinkParams::default());
        let mut direct = controller(AnpidLinkParams {
            equalize_s: 0.0,
            ..AnpidLinkParams::default()
        });
        let mut direct_taus = Vec::new();
        for k in 0..20 {
            let t = k as f64 * 1e-3;
            // With the age at 8 ms both compute the same torques; the equaliser holds none.
            let a = held.step(&sensor(8e-3), t, &reference());
            let b = direct.step(&sensor(8e-3), t, &reference());
            assert_eq!(a.tau.map(f64::to_bits), b.tau.map(f64::to_bits));
            direct_taus.push(b.tau);
        }
        // At age 0 it holds 8 samples: its torque now is the one computed 8 samples ago.
        let mut fresh = controller(AnpidLinkParams::default());
        let mut out = Vec::new();
        for k in 0..20 {
            out.push(fresh.step(&sensor(0.0), k as f64 * 1e-3, &reference()).tau);
        }
        assert!(out[..8].iter().all(|tau| *tau == Vector2::zeros()));
        assert!(out[8..].iter().all(|tau| *tau != Vector2::zeros()));
    }

    #[test]
    fn a_restored_snapshot_continues_bit_for_bit() {
        let mut original = controller(AnpidLinkParams {
            beta_ff: 10.0,
            net_predict: 0.5,
            accel_meas: 0.5,
            ..AnpidLinkParams::default()
        });
        let mut restored = original.clone();
        for k in 0..30 {
            original.step(&sensor(k as f64 * 1e-4), k as f64 * 1e-3, &reference());
        }
        let mut values = Vec::new();
        original.snapshot(&mut values);
        assert_eq!(values.len(), LinkState::SNAPSHOT_VALUES);
        restored.restore(&values).unwrap();
        assert_eq!(restored.state(), original.state());
        for k in 30..50 {
            let t = k as f64 * 1e-3;
            let a = original.step(&sensor(2e-3), t, &reference());
            let b = restored.step(&sensor(2e-3), t, &reference());
            assert_eq!(a.tau.map(f64::to_bits), b.tau.map(f64::to_bits));
        }
        assert!(restored.restore(&values[1..]).is_err());
    }
}
