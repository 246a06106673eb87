//! A controller written against [`anpid::model::control::Controller`], outside the library: a
//! task-space PID through the Jacobian transpose,
//!
//! ```text
//! F = −(Kp e + Kd ė + Ki ∫e dt),   τ = Jᵀ F,   e = x − x_d
//! ```
//!
//! a classic that needs neither an inertia estimate nor a Jacobian inverse (so it is indifferent
//! to the singular point of case 1). The integral takes up gravity.

use nalgebra::Vector2;

use anpid::config::Config;
use anpid::model::arm::ArmParams;
use anpid::model::control::gain_law::PidGains;
use anpid::model::control::{Controller, ControllerOutput, SensorSample, SnapshotLengthError};
use anpid::model::reference::ReferenceSample;

#[derive(Debug, Clone)]
pub struct JacobianTransposePid {
    /// Kp (N/m), Kd (N·s/m), Ki (N/(m·s)), both axes.
    gains: PidGains,
    kinematics: ArmParams,
    ts: f64,
    /// ∫e dt, the only state.
    integral: Vector2<f64>,
}

impl JacobianTransposePid {
    /// Its gains are fixed here; the arm's kinematics and Ts come from the configuration.
    pub fn new(config: &Config) -> Self {
        Self {
            gains: PidGains {
                kp: 6000.0,
                kd: 400.0,
                ki: 60_000.0,
            },
            kinematics: config.arm,
            ts: config.run.ts_s,
            integral: Vector2::zeros(),
        }
    }
}

impl Controller for JacobianTransposePid {
    fn name(&self) -> &str {
        "jt_pid"
    }

    fn step(
        &mut self,
        sensor: &SensorSample,
        t: f64,
        reference: &ReferenceSample,
    ) -> ControllerOutput {
        let PidGains { kp, kd, ki } = self.gains;
        let x = self.kinematics.forward_kinematics(&sensor.q);
        let jacobian = self.kinematics.jacobian(&sensor.q);
        let dx = jacobian * sensor.dq;
        let e = x - reference.x;
        let de = dx - reference.dx;
        let force = e * kp + de * kd + self.integral * ki;
        let tau = -(jacobian.transpose() * force);
        self.integral += e * self.ts;
        ControllerOutput {
            t,
            tau,
            x,
            dx,
            x_d: reference.x,
            dx_d: reference.dx,
            e,
            de,
            gains: [self.gains; 2],
            u_pid: force,
            ..ControllerOutput::default()
        }
    }

    /// The state (∫e dt) for the log's snapshots: a sliced replay starts from one.
    fn snapshot(&self, out: &mut Vec<f64>) {
        out.clear();
        out.extend_from_slice(self.integral.as_slice());
    }

    fn restore(&mut self, values: &[f64]) -> Result<(), SnapshotLengthError> {
        match values {
            [x, y] => {
                self.integral = Vector2::new(*x, *y);
                Ok(())
            }
            _ => Err(SnapshotLengthError {
                got: values.len(),
                expected: 2,
            }),
        }
    }
}
