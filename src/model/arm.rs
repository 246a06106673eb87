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

/// Identifies the plant's floating-point arithmetic: under one version the same configuration
/// gives bit for bit the same trajectory (on one architecture). It is logged with every run so
/// that a re-simulation of a log from another version says it cannot be bit-exact.
///
/// - 1: RK4 with `sin_cos` at every stage, the torque held over the whole sample.
/// - 2: as 1, with a provisional piecewise-constant torque.
/// - 3: exact switching instants and sines rotated from one `sin_cos` per sample
///   ([`ArmParams::integrate_switched`]); differs from 2 by about an ulp per dynamics
///   evaluation.
/// - 4: as 3, in an order with shorter dependency chains (the stage increments from the
///   anchor built directly, det M as m2 l1² l2² (m1 + m2 sin² q2), the velocity terms last);
///   differs from 3 by about an ulp per step.
///
/// Bump it whenever a change alters any floating-point result of the plant.
pub const PHYSICS_VERSION: u32 = 4;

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
    /// integrator's inner loop: cos(q1+q2) by the angle-sum identity and one division. This is
    /// the reference form, with `sin_cos`; the integrator feeds the same formulas rotated sines
    /// ([`Self::integrate_switched`]).
    pub fn forward_dynamics(
        &self,
        q: &Vector2<f64>,
        dq: &Vector2<f64>,
        tau: &Vector2<f64>,
    ) -> Vector2<f64> {
        let (s1, c1) = q.x.sin_cos();
        let (s2, c2) = q.y.sin_cos();
        self.acceleration(&JointTrig { s1, c1, s2, c2 }, dq, tau)
    }

    /// ddq given sin and cos of the joint angles.
    #[inline(always)]
    fn acceleration(
        &self,
        trig: &JointTrig,
        dq: &Vector2<f64>,
        tau: &Vector2<f64>,
    ) -> Vector2<f64> {
        let JointTrig { s1, c1, s2, c2 } = *trig;
        // The terms of the joint angles first, the velocities last: an RK4 stage's angles are
        // known a stage before its velocities, so only the last few operations wait on them.
        let c12 = c1 * c2 - s1 * s2;
        let m2l2l2 = self.m2 * self.l2 * self.l2;
        let m2l1l2 = self.m2 * self.l1 * self.l2;
        let m11 = m2l2l2 + 2.0 * (m2l1l2 * c2) + (self.m1 + self.m2) * self.l1 * self.l1;
        let m12 = m2l2l2 + m2l1l2 * c2;
        let m22 = m2l2l2;
        // det M = m11 m22 − m12² = m2 l1² l2² (m1 + m2 sin² q2), without the cancellation and
        // in fewer steps.
        let inverse_det = (1.0 / (self.m2 * self.l1 * self.l1 * self.l2 * self.l2))
            / (self.m1 + self.m2 * (s2 * s2));
        let (p11, p12, p22) = (m11 * inverse_det, m12 * inverse_det, m22 * inverse_det);
        let h = m2l1l2 * s2;
        let gravity_link2 = self.m2 * self.l2 * self.g * c12;
        let free1 = tau.x - (gravity_link2 + (self.m1 + self.m2) * self.l1 * self.g * c1);
        let free2 = tau.y - gravity_link2;
        let v1 = -h * dq.y * (dq.y + 2.0 * dq.x) + self.a1 * dq.x;
        let v2 = h * dq.x * dq.x + self.a2 * dq.y;
        let (r1, r2) = (free1 - v1, free2 - v2);
        Vector2::new(p22 * r1 - p12 * r2, p11 * r2 - p12 * r1)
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

    /// One classical RK4 step of length `h` with the torque held constant, taking `sin_cos` at
    /// every stage: the reference arithmetic (that of [`PHYSICS_VERSION`] 2). The plant
    /// integrates with [`Self::integrate_switched`], which differs from it by a few ulp per
    /// dynamics evaluation.
    pub fn rk4_step(&self, state: &ArmState, tau: &Vector2<f64>, h: f64) -> ArmState {
        self.rk4_step_with(&mut LibmTrig, state, tau, h)
    }

    /// Classical RK4 with the stage sines and cosines from `trig`.
    #[inline(always)]
    fn rk4_step_with(
        &self,
        trig: &mut impl StageTrig,
        state: &ArmState,
        tau: &Vector2<f64>,
        h: f64,
    ) -> ArmState {
        let mut derivative = |at: &ArmState| ArmState {
            q: at.dq,
            dq: self.acceleration(&trig.at(&at.q), &at.dq, tau),
        };
        let shifted = |by: &ArmState, scale: f64| ArmState {
            q: state.q + by.q * scale,
            dq: state.dq + by.dq * scale,
        };
        let k1 = derivative(state);
        let k2 = derivative(&shifted(&k1, 0.5 * h));
        let k3 = derivative(&shifted(&k2, 0.5 * h));
        let k4 = derivative(&shifted(&k3, h));
        let sixth = h / 6.0;
        ArmState {
            q: state.q + (k1.q + (k2.q + k3.q) * 2.0 + k4.q) * sixth,
            dq: state.dq + (k1.dq + (k2.dq + k3.dq) * 2.0 + k4.dq) * sixth,
        }
    }

    /// Classical RK4 with the stages' sines rotated from `trig`'s anchor, written so that each
    /// stage waits on as few operations as possible after the accelerations it needs:
    /// - the stage angles are never formed: each stage's increment from the anchor is built
    ///   from the step's start and the acceleration two stages back, e.g.
    ///   δ₃ = (q − qₐ) + (h/2) q̇ + (h²/4) a₁, one multiply-add after a₁;
    /// - the end's velocity and increment are the sums of everything known early plus one
    ///   multiple of the last acceleration, and so is the next step's δ₂ when `next_h` says
    ///   that the next step has the same length (it is carried to it in `ahead`).
    ///
    /// `from_anchor` is the start's increment from the anchor, `ahead` the δ₂ carried from the
    /// previous step (None: computed here).
    #[inline(always)]
    fn rk4_step_rotated(
        &self,
        trig: &RotatedTrig,
        start: &RotatedStart,
        tau: &Vector2<f64>,
        h: f64,
        next_h: Option<f64>,
    ) -> RotatedStart {
        let RotatedStart {
            state,
            from_anchor,
            ahead,
        } = start;
        let half = 0.5 * h;
        let sixth = h / 6.0;
        let half_ahead = ahead.unwrap_or_else(|| from_anchor + state.dq * half);
        let full_ahead = from_anchor + state.dq * h;
        let a1 = self.acceleration(&trig.at_increment(from_anchor), &state.dq, tau);
        let dq2 = state.dq + a1 * half;
        let a2 = self.acceleration(&trig.at_increment(&half_ahead), &dq2, tau);
        let dq3 = state.dq + a2 * half;
        let a3 = self.acceleration(
            &trig.at_increment(&(half_ahead + a1 * (half * half))),
            &dq3,
            tau,
        );
        let dq4 = state.dq + a3 * h;
        let a4 = self.acceleration(
            &trig.at_increment(&(full_ahead + a2 * (h * half))),
            &dq4,
            tau,
        );
        // dq4 = q̇ + h a₃ folded into the increment: one multiply-add after a₃.
        let end_from_anchor =
            (from_anchor + (state.dq * 2.0 + (dq2 + dq3) * 2.0) * sixth) + a3 * (h * sixth);
        let early = state.dq + (a1 + (a2 + a3) * 2.0) * sixth;
        let next_ahead = next_h
            .filter(|next| next.to_bits() == h.to_bits())
            .map(|_| (end_from_anchor + early * half) + a4 * (sixth * half));
        RotatedStart {
            state: ArmState {
                q: state.q + (state.dq + (dq2 + dq3) * 2.0 + dq4) * sixth,
                dq: early + a4 * sixth,
            },
            from_anchor: end_from_anchor,
            ahead: next_ahead,
        }
    }

    /// Integrates over one sample of length `dt` in `substeps` RK4 steps, with the torque held
    /// (zero-order hold): [`Self::integrate_switched`] with a single switch at offset 0.
    pub fn integrate(
        &self,
        state: &ArmState,
        tau: &Vector2<f64>,
        dt: f64,
        substeps: u32,
    ) -> ArmState {
        let hold = [TorqueSwitch {
            offset_ns: 0,
            applied: *tau,
        }];
        // The period only places switches after the first; with one switch any value will do.
        self.integrate_switched(state, &hold, dt, 1, substeps)
    }

    /// Integrates one sample of `dt` seconds (`period_ns` ns on the plant's clock) in
    /// `substeps` RK4 steps with a piecewise-constant torque: `switches` is in time order, the
    /// first at offset 0, and each entry's `applied` torque (τ plus the sample's noise w_k,
    /// the same for every entry) acts from its `offset_ns` until the next entry.
    ///
    /// With P = `period_ns`, S = `substeps`, h = dt / S and an entry's offset o:
    /// - Substep j covers [j·P/S, (j+1)·P/S) ns. Every RK4 step uses the torque in force; a
    ///   substep with no instant strictly inside it is one RK4 step of exactly h. So a single
    ///   entry at 0 (or any number of entries at 0: the last wins) is bit for bit the
    ///   whole-sample integration [`Self::integrate`].
    /// - Where an instant lies is decided in exact integer arithmetic: o·S is compared with
    ///   j·P. An instant on a substep boundary (o·S a multiple of P) causes no split; its torque
    ///   acts from that substep on. An entry with o ≥ P has no effect in this sample.
    /// - An instant strictly inside substep j sits at the fraction f = (o·S − j·P) / P of it.
    ///   The substep is split into RK4 steps of h·f₁, h·(f₂ − f₁), …, h·(1 − fₙ) at its
    ///   instants f₁ ≤ … ≤ fₙ, each with the torque in force; a zero-length piece (entries at
    ///   the same instant) takes no step, and the later entry wins.
    /// - sin and cos of the joint angles are taken with `sin_cos` once at the start of the
    ///   sample (the anchor) and rotated to every RK4 stage's angle by its small increment from
    ///   the anchor ([`RotatedTrig`]); they agree with `sin_cos` to about 1 ulp. A joint that has
    ///   moved more than [`REANCHOR_ANGLE`] from its anchor at the start of a substep is
    ///   re-anchored there. Switches play no part in the anchoring, so a sample integrated with
    ///   switches takes the same arithmetic as the same RK4 steps taken one by one.
    /// - Caller bugs are caught by `debug_assert!`; a release build does not panic: an empty
    ///   slice acts as zero torque, zero torque acts before a first entry above 0, an
    ///   out-of-order entry takes effect where it is reached.
    ///
    /// Pure and allocation-free: no I/O, no clock.
    pub fn integrate_switched(
        &self,
        state: &ArmState,
        switches: &[TorqueSwitch],
        dt: f64,
        period_ns: u64,
        substeps: u32,
    ) -> ArmState {
        debug_assert!(
            switches.first().is_none_or(|first| first.offset_ns == 0),
            "integrate_switched: the first switch must be at offset 0"
        );
        debug_assert!(
            switches.is_sorted_by_key(|switch| switch.offset_ns),
            "integrate_switched: switches must be in time order"
        );
        let h = dt / f64::from(substeps);
        let period = u128::from(period_ns);
        // o·S: an entry's offset in units of P/S ns, so that substep j starts at j·P.
        let scaled = |switch: &TorqueSwitch| u128::from(switch.offset_ns) * u128::from(substeps);
        let mut pending = switches.iter().peekable();
        let mut torque = Vector2::zeros();
        let mut stepper = Stepper::new(self, state);
        for j in 0..substeps {
            let start = u128::from(j) * period;
            let end = start + period;
            while let Some(switch) = pending.next_if(|switch| scaled(switch) <= start) {
                torque = switch.applied;
            }
            let mut starts_substep = true;
            // The fraction of the substep integrated so far.
            let mut done = 0.0;
            while let Some(switch) = pending.next_if(|switch| scaled(switch) < end) {
                let at = scaled(switch).saturating_sub(start) as f64 / period as f64;
                if at > done {
                    stepper.push(torque, h * (at - done), starts_substep);
                    starts_substep = false;
                    done = at;
                }
                torque = switch.applied;
            }
            let rest = if done == 0.0 { h } else { h * (1.0 - done) };
            stepper.push(torque, rest, starts_substep);
        }
        stepper.finish()
    }
}

/// Where an RK4 step starts: the state, its increment from the anchor, and the next δ₂ if the
/// previous step could compute it ([`ArmParams::rk4_step_rotated`]).
#[derive(Debug, Clone, Copy)]
struct RotatedStart {
    state: ArmState,
    from_anchor: Vector2<f64>,
    ahead: Option<Vector2<f64>>,
}

/// Runs a sample's RK4 steps one behind as they are pushed, so that each step knows the length
/// of the next.
struct Stepper<'a> {
    arm: &'a ArmParams,
    trig: RotatedTrig,
    start: RotatedStart,
    /// The step pushed last and not yet taken: (torque, length, starts a substep).
    pending: Option<(Vector2<f64>, f64, bool)>,
}

impl<'a> Stepper<'a> {
    fn new(arm: &'a ArmParams, state: &ArmState) -> Self {
        Self {
            arm,
            trig: RotatedTrig::anchored(&state.q),
            start: RotatedStart {
                state: *state,
                from_anchor: Vector2::zeros(),
                ahead: None,
            },
            pending: None,
        }
    }

    /// A step of length `h` with `torque`; a substep's first step re-anchors a joint that has
    /// moved more than [`REANCHOR_ANGLE`] from its anchor.
    #[inline(always)]
    fn push(&mut self, torque: Vector2<f64>, h: f64, starts_substep: bool) {
        if let Some(step) = self.pending.replace((torque, h, starts_substep)) {
            self.take(step, Some(h));
        }
    }

    #[inline(always)]
    fn take(
        &mut self,
        (torque, h, starts_substep): (Vector2<f64>, f64, bool),
        next_h: Option<f64>,
    ) {
        if starts_substep
            && self
                .trig
                .keep_close(&self.start.state.q, &mut self.start.from_anchor)
        {
            self.start.ahead = None;
        }
        self.start = self
            .arm
            .rk4_step_rotated(&self.trig, &self.start, &torque, h, next_h);
    }

    fn finish(mut self) -> ArmState {
        if let Some(step) = self.pending.take() {
            self.take(step, None);
        }
        self.start.state
    }
}

/// sin and cos of both joint angles.
#[derive(Debug, Clone, Copy, PartialEq)]
struct JointTrig {
    s1: f64,
    c1: f64,
    s2: f64,
    c2: f64,
}

/// Where an RK4 stage gets sin and cos of its joint angles.
trait StageTrig {
    fn at(&mut self, q: &Vector2<f64>) -> JointTrig;
}

/// `sin_cos` at every stage: the reference.
struct LibmTrig;

impl StageTrig for LibmTrig {
    #[inline(always)]
    fn at(&mut self, q: &Vector2<f64>) -> JointTrig {
        let (s1, c1) = q.x.sin_cos();
        let (s2, c2) = q.y.sin_cos();
        JointTrig { s1, c1, s2, c2 }
    }
}

/// Largest increment |δ| from the anchor that [`small_angle_sin_cos`] takes (rad); a stage
/// beyond it (or a NaN) takes `sin_cos`.
const SMALL_ANGLE_BOUND: f64 = 1.0 / 32.0;

/// A joint farther than this from its anchor at the start of a substep is re-anchored, so the
/// stages stay within [`SMALL_ANGLE_BOUND`] unless a joint moves more than 1/64 rad in one
/// substep (156 rad/s at the default 0.1 ms substep).
const REANCHOR_ANGLE: f64 = SMALL_ANGLE_BOUND / 2.0;

/// sin δ and cos δ of both joints for |δ| ≤ [`SMALL_ANGLE_BOUND`] = 2⁻⁵ from their Taylor
/// series, sin through δ⁷ and cos through δ⁸: the first terms left out, δ⁹/9! < 2⁻⁶⁶·|δ| and
/// δ¹⁰/10! < 2⁻⁷², are far below the rounding of the result (2⁻⁵³). Written on both joints at
/// once so that the compiler may pack them, split in halves as (δ − δ³/6) + δ⁵ (1/5! − δ²/7!)
/// and (1 − δ²/2 + δ⁴/4!) + δ⁶ (−1/6! + δ²/8!): five multiplications deep instead of six, a
/// short dependency chain (the RK4 stages wait on it).
#[inline(always)]
fn small_angle_sin_cos(delta: &Vector2<f64>) -> (Vector2<f64>, Vector2<f64>) {
    const S3: f64 = -1.0 / 6.0;
    const S5: f64 = 1.0 / 120.0;
    const S7: f64 = -1.0 / 5040.0;
    const C2: f64 = -1.0 / 2.0;
    const C4: f64 = 1.0 / 24.0;
    const C6: f64 = -1.0 / 720.0;
    const C8: f64 = 1.0 / 40320.0;
    let d2 = delta.component_mul(delta);
    let d3 = delta.component_mul(&d2);
    let d4 = d2.component_mul(&d2);
    let d5 = d3.component_mul(&d2);
    let d6 = d4.component_mul(&d2);
    let sin = (delta + d3 * S3) + d5.component_mul(&(d2 * S7).add_scalar(S5));
    let cos = ((d2 * C2).add_scalar(1.0) + d4 * C4) + d6.component_mul(&(d2 * C8).add_scalar(C6));
    (sin, cos)
}

/// sin and cos of each joint angle by rotation from an anchor angle qₐ at which they were
/// taken with `sin_cos`: at q = qₐ + δ, sin q = sin qₐ cos δ + cos qₐ sin δ and
/// cos q = cos qₐ cos δ − sin qₐ sin δ, with [`small_angle_sin_cos`]. Every stage rotates from
/// the anchor directly, so rounding does not accumulate along the sample. The integrator
/// carries δ itself from step to step ([`ArmParams::rk4_step_rotated`]) rather than forming q
/// and subtracting qₐ: δ is then rounded relative to its own small size, not to |q|.
#[derive(Debug, Clone, Copy)]
struct RotatedTrig {
    angle: Vector2<f64>,
    sin: Vector2<f64>,
    cos: Vector2<f64>,
}

impl RotatedTrig {
    fn anchored(q: &Vector2<f64>) -> Self {
        let (s1, c1) = q.x.sin_cos();
        let (s2, c2) = q.y.sin_cos();
        Self {
            angle: *q,
            sin: Vector2::new(s1, s2),
            cos: Vector2::new(c1, c2),
        }
    }

    /// Re-anchors, at `q`, a joint whose increment `from_anchor` is beyond [`REANCHOR_ANGLE`]
    /// (its increment becomes 0); true if a joint was re-anchored.
    #[inline(always)]
    fn keep_close(&mut self, q: &Vector2<f64>, from_anchor: &mut Vector2<f64>) -> bool {
        let mut moved = false;
        for joint in 0..2 {
            // NaN re-anchors too (then sin_cos takes over).
            let drift = from_anchor[joint].abs();
            if drift.is_nan() || drift > REANCHOR_ANGLE {
                let (sin, cos) = q[joint].sin_cos();
                self.angle[joint] = q[joint];
                self.sin[joint] = sin;
                self.cos[joint] = cos;
                from_anchor[joint] = 0.0;
                moved = true;
            }
        }
        moved
    }
}

impl RotatedTrig {
    /// sin and cos at the anchor plus `delta`.
    #[inline(always)]
    fn at_increment(&self, delta: &Vector2<f64>) -> JointTrig {
        let delta = *delta;
        // Negated so that NaN falls back too.
        if !(delta.x.abs() <= SMALL_ANGLE_BOUND && delta.y.abs() <= SMALL_ANGLE_BOUND) {
            return LibmTrig.at(&(self.angle + delta));
        }
        let (sin_delta, cos_delta) = small_angle_sin_cos(&delta);
        let sin = self.sin.component_mul(&cos_delta) + self.cos.component_mul(&sin_delta);
        let cos = self.cos.component_mul(&cos_delta) - self.sin.component_mul(&sin_delta);
        JointTrig {
            s1: sin.x,
            c1: cos.x,
            s2: sin.y,
            c2: cos.y,
        }
    }
}

/// For the tests, which compare a rotated stage with `sin_cos` at the same angle.
#[cfg(test)]
impl StageTrig for RotatedTrig {
    #[inline(always)]
    fn at(&mut self, q: &Vector2<f64>) -> JointTrig {
        self.at_increment(&(q - self.angle))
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

    const P: u64 = 1_000_000;
    const S: u32 = 10;
    const DT: f64 = 1e-3;

    fn moving() -> ArmState {
        ArmState {
            q: Vector2::new(-0.6, 1.9),
            dq: Vector2::new(0.4, -2.2),
        }
    }

    fn switch(offset_ns: u64, x: f64, y: f64) -> TorqueSwitch {
        TorqueSwitch {
            offset_ns,
            applied: Vector2::new(x, y),
        }
    }

    /// The integrator's arithmetic, step by step: each item is (torque, step length), the
    /// anchor kept close at the start of every listed `substep_starts` index.
    fn manual(arm: &ArmParams, state: &ArmState, steps: &[(Vector2<f64>, f64, bool)]) -> ArmState {
        let mut stepper = Stepper::new(arm, state);
        for (tau, h, substep_start) in steps {
            stepper.push(*tau, *h, *substep_start);
        }
        stepper.finish()
    }

    fn assert_bits(a: &ArmState, b: &ArmState) {
        let bits = |s: &ArmState| [s.q.x, s.q.y, s.dq.x, s.dq.y].map(f64::to_bits);
        assert_eq!(bits(a), bits(b), "{a:?} vs {b:?}");
    }

    #[test]
    fn arrival_at_offset_zero_is_the_whole_sample_bit_for_bit() {
        let arm = ArmParams::default();
        let (a, b) = (Vector2::new(1.0, -0.5), Vector2::new(-2.0, 3.0));
        let whole = arm.integrate(&moving(), &b, DT, S);
        let h = DT / f64::from(S);
        let steps: Vec<_> = (0..S).map(|_| (b, h, true)).collect();
        assert_bits(&whole, &manual(&arm, &moving(), &steps));
        // The previous torque and the command both at 0: the command wins, no step taken.
        let switched = arm.integrate_switched(
            &moving(),
            &[switch(0, a.x, a.y), switch(0, b.x, b.y)],
            DT,
            P,
            S,
        );
        assert_bits(&whole, &switched);
        let alone = arm.integrate_switched(&moving(), &[switch(0, b.x, b.y)], DT, P, S);
        assert_bits(&whole, &alone);
    }

    #[test]
    fn a_switch_on_a_substep_boundary_does_not_split() {
        let arm = ArmParams::default();
        let (a, b) = (Vector2::new(1.0, -0.5), Vector2::new(-2.0, 3.0));
        let h = DT / f64::from(S);
        for boundary in 1..S {
            let offset = u64::from(boundary) * P / u64::from(S);
            let switched = arm.integrate_switched(
                &moving(),
                &[switch(0, a.x, a.y), switch(offset, b.x, b.y)],
                DT,
                P,
                S,
            );
            let steps: Vec<_> = (0..S)
                .map(|j| (if j < boundary { a } else { b }, h, true))
                .collect();
            assert_bits(&switched, &manual(&arm, &moving(), &steps));
        }
        // A period that S does not divide: boundaries are where o·S is a multiple of P.
        let period = 1_000_003u64;
        let switched = arm.integrate_switched(
            &moving(),
            &[switch(0, a.x, a.y), switch(period * 3, b.x, b.y)],
            DT,
            period,
            S,
        );
        assert_eq!(period * 3 * u64::from(S) % period, 0);
        // period·3 ≥ period: past the sample, no effect.
        assert_bits(&switched, &arm.integrate(&moving(), &a, DT, S));
    }

    #[test]
    fn a_switch_inside_a_substep_splits_it_in_two_rk4_steps() {
        let arm = ArmParams::default();
        let (a, b) = (Vector2::new(1.0, -0.5), Vector2::new(-2.0, 3.0));
        let h = DT / f64::from(S);
        // 325 µs: a quarter into substep 3.
        let switched = arm.integrate_switched(
            &moving(),
            &[switch(0, a.x, a.y), switch(325_000, b.x, b.y)],
            DT,
            P,
            S,
        );
        let mut steps = vec![(a, h, true); 3];
        steps.push((a, h * 0.25, true));
        steps.push((b, h * (1.0 - 0.25), false));
        steps.extend(vec![(b, h, true); 6]);
        assert_bits(&switched, &manual(&arm, &moving(), &steps));
        // And it lies between holding either torque throughout.
        let all_a = arm.integrate(&moving(), &a, DT, S);
        let all_b = arm.integrate(&moving(), &b, DT, S);
        for i in 0..2 {
            let (lo, hi) = (all_a.dq[i].min(all_b.dq[i]), all_a.dq[i].max(all_b.dq[i]));
            assert!(lo < switched.dq[i] && switched.dq[i] < hi);
        }
    }

    #[test]
    fn several_switches_in_one_sample_and_in_one_substep() {
        let arm = ArmParams::default();
        let (a, b, c, d) = (
            Vector2::new(1.0, -0.5),
            Vector2::new(-2.0, 3.0),
            Vector2::new(0.5, 0.5),
            Vector2::new(4.0, -4.0),
        );
        let h = DT / f64::from(S);
        // b at 120 µs (0.2 into substep 1), c at 170 µs (0.7 into it), d at 600 µs (boundary).
        let switched = arm.integrate_switched(
            &moving(),
            &[
                switch(0, a.x, a.y),
                switch(120_000, b.x, b.y),
                switch(170_000, c.x, c.y),
                switch(600_000, d.x, d.y),
            ],
            DT,
            P,
            S,
        );
        let fraction = |ns: u64| (ns * u64::from(S) - P) as f64 / P as f64;
        let (f1, f2) = (fraction(120_000), fraction(170_000));
        let mut steps = vec![(a, h, true)];
        steps.push((a, h * f1, true));
        steps.push((b, h * (f2 - f1), false));
        steps.push((c, h * (1.0 - f2), false));
        steps.extend(vec![(c, h, true); 4]);
        steps.extend(vec![(d, h, true); 4]);
        assert_bits(&switched, &manual(&arm, &moving(), &steps));
    }

    #[test]
    fn switches_act_in_time_order_and_the_later_of_equal_instants_wins() {
        let arm = ArmParams::default();
        let (a, b, c) = (
            Vector2::new(1.0, -0.5),
            Vector2::new(-2.0, 3.0),
            Vector2::new(0.5, 0.5),
        );
        let ab = arm.integrate_switched(
            &moving(),
            &[switch(0, a.x, a.y), switch(450_000, b.x, b.y)],
            DT,
            P,
            S,
        );
        let ba = arm.integrate_switched(
            &moving(),
            &[switch(0, b.x, b.y), switch(450_000, a.x, a.y)],
            DT,
            P,
            S,
        );
        assert_ne!(ab, ba);
        let same_instant = arm.integrate_switched(
            &moving(),
            &[
                switch(0, a.x, a.y),
                switch(450_000, c.x, c.y),
                switch(450_000, b.x, b.y),
            ],
            DT,
            P,
            S,
        );
        assert_bits(&ab, &same_instant);
        // An instant at or after the end of the sample has no effect in it.
        let beyond = arm.integrate_switched(
            &moving(),
            &[switch(0, a.x, a.y), switch(P, b.x, b.y)],
            DT,
            P,
            S,
        );
        assert_bits(&beyond, &arm.integrate(&moving(), &a, DT, S));
        // No torque given: zero torque.
        assert_bits(
            &arm.integrate_switched(&moving(), &[], DT, P, S),
            &arm.integrate(&moving(), &Vector2::zeros(), DT, S),
        );
    }

    #[test]
    fn rotated_sines_agree_with_sin_cos_to_about_an_ulp() {
        let mut worst = 0.0f64;
        for i in 0..2000 {
            let anchor = -3.2 + 6.4 * f64::from(i) / 2000.0;
            let mut trig = RotatedTrig::anchored(&Vector2::new(anchor, -anchor));
            for d in [
                -1.0 / 32.0,
                -1e-3,
                -1e-9,
                0.0,
                3e-7,
                2e-4,
                0.017,
                1.0 / 32.0,
            ] {
                let q = Vector2::new(anchor + d, -anchor - d);
                let rotated = trig.at(&q);
                let exact = LibmTrig.at(&q);
                for (r, e) in [
                    (rotated.s1, exact.s1),
                    (rotated.c1, exact.c1),
                    (rotated.s2, exact.s2),
                    (rotated.c2, exact.c2),
                ] {
                    worst = worst.max((r - e).abs());
                }
            }
        }
        assert!(worst <= 3.0 * f64::EPSILON, "worst difference {worst:e}");
    }

    #[test]
    fn the_rotated_integrator_stays_with_the_sin_cos_reference() {
        let arm = ArmParams::default();
        let tau = Vector2::new(1.0, -0.5);
        let (mut fast, mut reference) = (moving(), moving());
        let h = DT / f64::from(S);
        for _ in 0..1000 {
            fast = arm.integrate(&fast, &tau, DT, S);
            for _ in 0..S {
                reference = arm.rk4_step(&reference, &tau, h);
            }
        }
        let difference = (fast.q - reference.q).norm() + (fast.dq - reference.dq).norm();
        assert!(difference < 1e-11, "after 1 s: {difference:e}");
        assert!(fast.dq.norm() > 0.1, "the arm must actually have moved");
    }

    #[test]
    fn a_fast_joint_is_re_anchored_and_stays_exact() {
        // 300 rad/s: 0.03 rad per substep, beyond the small-angle bound within one substep.
        let arm = frictionless();
        let start = ArmState {
            q: Vector2::new(0.1, 0.2),
            dq: Vector2::new(300.0, -250.0),
        };
        let fast = arm.integrate(&start, &Vector2::zeros(), DT, S);
        let mut reference = start;
        for _ in 0..S {
            reference = arm.rk4_step(&reference, &Vector2::zeros(), DT / f64::from(S));
        }
        assert!(
            (fast.q - reference.q).norm() < 1e-12,
            "{fast:?} {reference:?}"
        );
        assert!(
            ((fast.dq - reference.dq).norm()) < 1e-9,
            "{fast:?} {reference:?}"
        );
        let nan = ArmState {
            q: Vector2::new(f64::NAN, 0.2),
            ..start
        };
        assert!(arm.integrate(&nan, &Vector2::zeros(), DT, S).q.x.is_nan());
    }
}
