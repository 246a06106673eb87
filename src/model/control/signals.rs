//! The controller output's field list, defined once: every 2-vector signal of a
//! [`ControllerOutput`], by name, in log order (τ first: it is what the plant consumes).
//!
//! The shared-memory command message, the MCAP `ControllerCommand` schema, the CSV columns and
//! the replay comparison all derive from [`SIGNALS`], [`ControllerOutput::signals`] and
//! [`ControllerOutput::from_signals`]; the `.proto` is checked against it by a test.

use nalgebra::Vector2;

use super::ControllerOutput;
use super::gain_law::PidGains;

/// How many 2-vector signals an output has.
pub const SIGNAL_COUNT: usize = 14;

/// The signals' names, in order.
pub const SIGNALS: [&str; SIGNAL_COUNT] = [
    "tau", "x", "dx", "x_d", "dx_d", "e", "de", "ev", "k0", "kp", "kd", "ki", "u_pid", "u_nn",
];

/// Every signal of one output, in [`SIGNALS`] order.
pub type Signals = [[f64; 2]; SIGNAL_COUNT];

impl ControllerOutput {
    /// The signals in [`SIGNALS`] order.
    pub fn signals(&self) -> Signals {
        let pair = |v: &Vector2<f64>| [v.x, v.y];
        let gains = &self.gains;
        [
            pair(&self.tau),
            pair(&self.x),
            pair(&self.dx),
            pair(&self.x_d),
            pair(&self.dx_d),
            pair(&self.e),
            pair(&self.de),
            pair(&self.ev),
            pair(&self.k0),
            [gains[0].kp, gains[1].kp],
            [gains[0].kd, gains[1].kd],
            [gains[0].ki, gains[1].ki],
            pair(&self.u_pid),
            pair(&self.u_nn),
        ]
    }

    /// The output with time `t` and these signals: the inverse of [`Self::signals`].
    pub fn from_signals(t: f64, s: &Signals) -> Self {
        let vector = |i: usize| Vector2::new(s[i][0], s[i][1]);
        let gains = |axis: usize| PidGains {
            kp: s[9][axis],
            kd: s[10][axis],
            ki: s[11][axis],
        };
        Self {
            t,
            tau: vector(0),
            x: vector(1),
            dx: vector(2),
            x_d: vector(3),
            dx_d: vector(4),
            e: vector(5),
            de: vector(6),
            ev: vector(7),
            k0: vector(8),
            gains: [gains(0), gains(1)],
            u_pid: vector(12),
            u_nn: vector(13),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signals_round_trip_and_every_value_has_its_own_slot() {
        // Distinct values everywhere: a swapped or duplicated slot would not round-trip.
        let mut signals = [[0.0; 2]; SIGNAL_COUNT];
        for (i, pair) in signals.iter_mut().enumerate() {
            *pair = [i as f64 + 0.25, -(i as f64) - 0.5];
        }
        let output = ControllerOutput::from_signals(1.5, &signals);
        assert_eq!(output.signals(), signals);
        assert_eq!(output.t, 1.5);
        assert_eq!(
            ControllerOutput::from_signals(1.5, &output.signals()),
            output
        );
        assert_eq!(SIGNALS[0], "tau");
        assert_eq!(output.tau, Vector2::new(0.25, -0.5));
    }
}
