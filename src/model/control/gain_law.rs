//! The flexible PID gain law (paper eq. 5) and its adaptation (eq. 7), per task-space axis.

use serde::{Deserialize, Serialize};

/// The three gains of one axis.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PidGains {
    pub kp: f64,
    pub kd: f64,
    pub ki: f64,
}

/// `Kp = K2² + K1 + K2 k0`, `Kd = 2 K2 + k0`, `Ki = K2 K1 + k0 K1`.
pub fn pid_gains(k1: f64, k2: f64, k0: f64) -> PidGains {
    PidGains {
        kp: k2 * k2 + k1 + k2 * k0,
        kd: 2.0 * k2 + k0,
        ki: k2 * k1 + k0 * k1,
    }
}

/// The forgetting factor `|e|/(1+|e|)` shared by the k0 and W learning laws.
pub fn forgetting(error: f64) -> f64 {
    let magnitude = error.abs();
    magnitude / (1.0 + magnitude)
}

/// One forward-Euler step of `k0' = −α0 |e|/(1+|e|) k0 + β0 e_v²`.
pub fn adapt_k0(k0: f64, error: f64, virtual_error: f64, alpha0: f64, beta0: f64, ts: f64) -> f64 {
    k0 + ts * (-alpha0 * forgetting(error) * k0 + beta0 * virtual_error * virtual_error)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conventional_gains_are_2505_100_250() {
        assert_eq!(
            pid_gains(5.0, 50.0, 0.0),
            PidGains {
                kp: 2505.0,
                kd: 100.0,
                ki: 250.0
            }
        );
    }

    #[test]
    fn k0_grows_with_the_virtual_error_and_forgets_with_the_error() {
        assert!(adapt_k0(0.0, 0.0, 0.1, 0.01, 40.0, 1e-3) > 0.0);
        assert!(adapt_k0(10.0, 1.0, 0.0, 0.01, 40.0, 1e-3) < 10.0);
        assert_eq!(adapt_k0(10.0, 0.0, 0.0, 0.01, 40.0, 1e-3), 10.0);
    }
}
