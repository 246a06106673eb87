//! Task-space controllers for the 2-link arm, behind one [`Controller`] trait.
//!
//! - [`FlexiblePid`]: the paper's family (eqs. 5–9, spec §2) — cPID, aPID and anPID are one
//!   controller with two switches, the gain law and the network — and two members beyond the
//!   paper: `anpid_ff` (plus the feedforward `M̄ J⁺ (ẍ_d − J̇ q̇)`) and `anpid_plus` (the
//!   model-free variant, its own parameters in [`AnpidPlusParams`]).
//! - [`ComputedTorque`]: `ct`, the model-based baseline
//!   `τ = M̂ J⁺ (ẍ_d − J̇ q̇ − K_d ė − K_p e) + n̂`.
//! - Yours: implement [`Controller`] and run it with [`crate::sim::run_controller`]
//!   (through [`crate::timing::cycle::ControllerSide::with_controller`]) or in a
//!   [`crate::analysis::table1::Comparison`].
//!
//! Every `step` is pure computation on explicit state: no I/O, no clock, no allocation.

pub mod computed_torque;
pub mod exp;
pub mod gain_law;
pub mod jacobian;
pub mod link;
pub mod rbf;
pub mod signals;

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use crate::model::arm::ArmParams;
use crate::model::reference::ReferenceSample;
use gain_law::{PidGains, adapt_k0, forgetting, pid_gains};
use jacobian::{damped_inverse, jacobian_rate_times_dq};
use rbf::{RbfActivations, RbfParams, outputs_and_learn};

pub use computed_torque::{ComputedTorque, CtParams, ModelParams};
pub use link::{AnpidLink, AnpidLinkParams};

/// A task-space controller: one torque per sample from the joint measurement, the time and the
/// reference (x_d, ẋ_d, ẍ_d).
///
/// Contract:
/// - [`Self::step`] is pure: no I/O, no clock, no allocation, no locks (it runs on the
///   real-time path of the controller process). Time comes in as `t`; whatever carries over to
///   the next sample lives in `self`.
/// - Deterministic: the same sequence of inputs gives the same outputs, bit for bit (replay
///   relies on it).
/// - `Clone` (through [`CloneController`], implemented for every `Clone` type) gives an
///   independent copy: the controller process warms up on one.
///
/// The returned [`ControllerOutput`] carries τ and the internal signals for the log; a
/// controller without one of them (a PD has no k0, no network) leaves it at zero. The metrics
/// never take its `e` on trust: the runners compute the error from the plant's joints.
pub trait Controller: CloneController + Send {
    /// A short name for tables and logs, e.g. `anpid`.
    fn name(&self) -> &str;

    /// τ_k and its internals for the measurement of sample k at time `t`, and the advance of
    /// the controller's state to sample k+1.
    fn step(
        &mut self,
        sensor: &SensorSample,
        t: f64,
        reference: &ReferenceSample,
    ) -> ControllerOutput;

    /// The controller's state flattened into `out` (cleared first), for the log's snapshots
    /// (sliced replay starts from one). A controller without state keeps the default; one with
    /// state must write all of it, or a sliced replay of its log is not bit-exact.
    fn snapshot(&self, out: &mut Vec<f64>) {
        out.clear();
    }

    /// Continues from a [`Controller::snapshot`], bit for bit.
    fn restore(&mut self, values: &[f64]) -> Result<(), SnapshotLengthError> {
        if values.is_empty() {
            Ok(())
        } else {
            Err(SnapshotLengthError {
                got: values.len(),
                expected: 0,
            })
        }
    }
}

/// The object-safe clone of a [`Controller`], implemented for every `Clone` controller: write
/// `#[derive(Clone)]` and nothing else.
pub trait CloneController {
    fn clone_boxed(&self) -> Box<dyn Controller>;
}

impl<T: Controller + Clone + 'static> CloneController for T {
    fn clone_boxed(&self) -> Box<dyn Controller> {
        Box::new(self.clone())
    }
}

impl Clone for Box<dyn Controller> {
    fn clone(&self) -> Self {
        (**self).clone_boxed()
    }
}

impl std::fmt::Debug for dyn Controller {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Controller({})", self.name())
    }
}

/// The version of the built-in controllers' floating-point arithmetic, recorded in every log's
/// `build` metadata (`controller_version`; a log from before it was recorded is version 1).
/// Replaying a log reproduces a controller's torques bit for bit only if that controller's
/// arithmetic has not changed between the log's version and this one
/// ([`ControllerKind::arithmetic_changed_in`]).
///
/// - 1: the network's Gaussians by the platform's `exp` (libm).
/// - 2: the Gaussians by [`exp::exp`], the same bits in every build and on every machine, 4 at a
///   time; within 1 ulp of version 1's, and Table 1 within 5e-14 relative of it.
///
/// Bump it, and [`ControllerKind::arithmetic_changed_in`], whenever a change alters any
/// floating-point result of a built-in controller.
pub const CONTROLLER_VERSION: u32 = 2;

/// Which built-in controller runs (`run.controller`, `--controller`, `table1 --controllers`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControllerKind {
    /// Conventional PID: k0 ≡ 0, no network [paper].
    Cpid,
    /// Adaptive gains (k0 learning), no network [paper].
    Apid,
    /// Adaptive gains plus the RBF network [paper].
    Anpid,
    /// Computed torque on the `[model]` section, gains from `[ct]`: the model-based baseline.
    Ct,
    /// anPID plus the feedforward `M̄ J⁺ (ẍ_d − J̇ q̇)`.
    AnpidFf,
    /// The model-free variant beyond the paper, parameters from `[anpid_plus]`.
    AnpidPlus,
    /// The model-free variant that survives link delay ([`link`]), parameters from
    /// `[anpid_link]`.
    AnpidLink,
}

impl ControllerKind {
    /// Every built-in controller.
    pub const ALL: [ControllerKind; 7] = [
        Self::Cpid,
        Self::Apid,
        Self::Anpid,
        Self::Ct,
        Self::AnpidFf,
        Self::AnpidPlus,
        Self::AnpidLink,
    ];

    /// The paper's three: the rows of its Table 1 and of the ranking check.
    pub const PAPER: [ControllerKind; 3] = [Self::Cpid, Self::Apid, Self::Anpid];

    pub fn name(self) -> &'static str {
        match self {
            Self::Cpid => "cpid",
            Self::Apid => "apid",
            Self::Anpid => "anpid",
            Self::Ct => "ct",
            Self::AnpidFf => "anpid_ff",
            Self::AnpidPlus => "anpid_plus",
            Self::AnpidLink => "anpid_link",
        }
    }

    /// Whether the gain law (k0) adapts.
    pub fn adapts_gains(self) -> bool {
        matches!(
            self,
            Self::Apid | Self::Anpid | Self::AnpidFf | Self::AnpidPlus | Self::AnpidLink
        )
    }

    /// Whether the RBF network is on.
    pub fn uses_network(self) -> bool {
        matches!(
            self,
            Self::Anpid | Self::AnpidFf | Self::AnpidPlus | Self::AnpidLink
        )
    }

    /// Whether τ gains the feedforward `M̄ J⁺ (ẍ_d − J̇ q̇)` (`anpid_plus`: its own switch).
    pub fn feedforward(self) -> bool {
        matches!(self, Self::AnpidFf)
    }

    /// The last [`CONTROLLER_VERSION`] that changed this controller's arithmetic: a log of
    /// version `v` replays bit for bit if `arithmetic_changed_in() <= v <= CONTROLLER_VERSION`.
    pub fn arithmetic_changed_in(self) -> u32 {
        if self.uses_network() { 2 } else { 1 }
    }

    /// Whether the controller uses a dynamic model of the plant (beyond M̄ and J).
    pub fn uses_model(self) -> bool {
        matches!(self, Self::Ct)
    }
}

/// A controller name that is not a built-in one.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown controller `{0}` (expected one of {names})", names = kind_names())]
pub struct UnknownControllerError(pub String);

fn kind_names() -> String {
    ControllerKind::ALL.map(ControllerKind::name).join(", ")
}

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

/// The parameters of `anpid_plus` (`[anpid_plus]`): the paper's anPID — same structure, same
/// M̄, no plant model — with a stiffer base loop (K2), a gain law that rises fast in a transient
/// and forgets in steady state (β0, α0), and a faster network (βw). λ is shared with the paper's
/// controllers (`controller.lambda`).
///
/// Why these values: with exact measurement the error left in the 20–25 s window is the torque
/// noise and the part of the disturbance the network has not learnt, and both shrink as the loop
/// stiffens. The paper's rates leave k0 at 1–57. K2 = 100 gives Kp = 10⁴ + 100 k0 and
/// Kd = 200 + k0; β0 = 4·10⁴ lets k0 reach a few hundred in the first transient; α0 = 100 makes
/// the forgetting strong enough that k0 then settles instead of creeping up with the noise;
/// βw = 500 learns the lumped disturbance ten times faster.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AnpidPlusParams {
    /// Integral weight of the virtual error.
    pub k1: f64,
    /// Proportional weight of the virtual error.
    pub k2: f64,
    /// Forgetting rate of the gain law.
    pub alpha0: f64,
    /// Learning rate of the gain law.
    pub beta0: f64,
    /// Forgetting rate of the network weights.
    pub alpha_w: f64,
    /// Learning rate of the network weights.
    pub beta_w: f64,
    /// M̄ = mbar·I, the paper's value.
    pub mbar: f64,
    /// Add `M̄ J⁺ (ẍ_d − J̇ q̇)`.
    pub feedforward: bool,
    /// The network's centres and widths, the paper's grid by default.
    pub rbf: RbfParams,
}

impl Default for AnpidPlusParams {
    fn default() -> Self {
        let paper = ControllerParams::default();
        Self {
            k1: paper.k1,
            k2: 100.0,
            alpha0: 100.0,
            beta0: 40_000.0,
            alpha_w: paper.alpha_w,
            beta_w: 500.0,
            mbar: paper.mbar,
            feedforward: false,
            rbf: RbfParams::default(),
        }
    }
}

impl AnpidPlusParams {
    /// The gains and rates in the family's form, with the shared damping λ.
    pub fn controller_params(&self, lambda: f64) -> ControllerParams {
        ControllerParams {
            k1: self.k1,
            k2: self.k2,
            alpha0: self.alpha0,
            beta0: self.beta0,
            alpha_w: self.alpha_w,
            beta_w: self.beta_w,
            mbar: self.mbar,
            lambda,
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
    /// The transport delay (s) the loop measured for the newest command the plant applied up
    /// to t_k: `(k − 1 − j) Ts + o`, where command j acted from offset o into sample k − 1 (the
    /// last switch of that sample that carries a command). 0 at k = 0, with every torque on
    /// its tick, and wherever the runner does not measure it. Only `anpid_link` reads it.
    pub command_age_s: f64,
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

/// A member of the family (cPID, aPID, anPID, anpid_ff, anpid_plus) with its parameters and
/// state.
#[derive(Debug, Clone)]
pub struct FlexiblePid {
    kind: ControllerKind,
    /// τ gains `M̄ J⁺ (ẍ_d − J̇ q̇)`.
    feedforward: bool,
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
            feedforward: kind.feedforward(),
            params,
            rbf,
            kinematics,
            ts,
            state: ControllerState::default(),
            activations: RbfActivations::zeros(),
        }
    }

    /// The same controller with the feedforward on or off (the kind's default otherwise).
    pub fn with_feedforward(mut self, feedforward: bool) -> Self {
        self.feedforward = feedforward;
        self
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
            let decay = [0, 1].map(|axis| -p.alpha_w * forgetting(e[axis]));
            let drive = [0, 1].map(|axis| p.beta_w * ev[axis]);
            Vector2::from(outputs_and_learn(
                &mut self.state.weights,
                &self.activations,
                decay,
                drive,
                self.ts,
            ))
        } else {
            Vector2::zeros()
        };
        let u = u_pid + u_nn;
        // τ = M̄ J⁺ (ẍ_d − J̇q̇) − M̄ J⁺ u. Without the feedforward this is the paper's
        // τ = −M̄ J⁺ u, computed in the same order, so cPID, aPID and anPID keep their bits.
        let command = if self.feedforward {
            u - (reference.ddx - jacobian_rate_times_dq(&self.kinematics, &sensor.q, &sensor.dq))
        } else {
            u
        };
        let tau = -(damped_inverse(&jacobian, p.lambda) * command) * p.mbar;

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

impl Controller for FlexiblePid {
    fn name(&self) -> &str {
        self.kind.name()
    }

    fn step(
        &mut self,
        sensor: &SensorSample,
        t: f64,
        reference: &ReferenceSample,
    ) -> ControllerOutput {
        FlexiblePid::step(self, sensor, t, reference)
    }

    fn snapshot(&self, out: &mut Vec<f64>) {
        FlexiblePid::snapshot(self, out);
    }

    fn restore(&mut self, values: &[f64]) -> Result<(), SnapshotLengthError> {
        FlexiblePid::restore(self, values)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_names_list_the_choices() {
        for kind in ControllerKind::ALL {
            assert_eq!(kind.name().parse::<ControllerKind>(), Ok(kind));
            let toml = toml::to_string(&std::collections::BTreeMap::from([("k", kind)])).unwrap();
            assert_eq!(toml.trim(), format!("k = \"{}\"", kind.name()));
        }
        let error = "pid".parse::<ControllerKind>().unwrap_err().to_string();
        assert!(error.contains("`pid`"), "{error}");
        assert!(
            error.contains("cpid, apid, anpid, ct, anpid_ff, anpid_plus, anpid_link"),
            "{error}"
        );
    }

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
            ..Default::default()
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
            ..Default::default()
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
            ..Default::default()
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
            ..Default::default()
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
