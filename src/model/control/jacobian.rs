//! The damped Jacobian inverse `J⁺ = Jᵀ (J Jᵀ + λ² I)⁻¹` in closed form (spec §3), with
//! λ = 0 the plain inverse, and the task-space bias acceleration `J̇ q̇`.

use nalgebra::{Matrix2, Vector2};

use crate::model::arm::ArmParams;

pub fn damped_inverse(j: &Matrix2<f64>, lambda: f64) -> Matrix2<f64> {
    let (j11, j12, j21, j22) = (j[(0, 0)], j[(0, 1)], j[(1, 0)], j[(1, 1)]);
    let damping = lambda * lambda;
    let a11 = j11 * j11 + j12 * j12 + damping;
    let a12 = j11 * j21 + j12 * j22;
    let a22 = j21 * j21 + j22 * j22 + damping;
    let det = a11 * a22 - a12 * a12;
    let (b11, b12, b22) = (a22 / det, -a12 / det, a11 / det);
    Matrix2::new(
        j11 * b11 + j21 * b12,
        j11 * b12 + j21 * b22,
        j12 * b11 + j22 * b12,
        j12 * b12 + j22 * b22,
    )
}

/// `J̇(q, q̇) q̇`, the part of `ẍ = J q̈ + J̇ q̇` that does not depend on q̈: the derivative of
/// `ẋ = J q̇` at constant q̇. From `x = l1 c1 + l2 c12`, `y = l1 s1 + l2 s12`:
/// `J̇q̇ = (−l1 c1 q̇1² − l2 c12 (q̇1+q̇2)², −l1 s1 q̇1² − l2 s12 (q̇1+q̇2)²)`.
pub fn jacobian_rate_times_dq(
    arm: &ArmParams,
    q: &Vector2<f64>,
    dq: &Vector2<f64>,
) -> Vector2<f64> {
    let (s1, c1) = q.x.sin_cos();
    let (s12, c12) = (q.x + q.y).sin_cos();
    let w1 = dq.x * dq.x;
    let dq12 = dq.x + dq.y;
    let w12 = dq12 * dq12;
    Vector2::new(
        -arm.l1 * c1 * w1 - arm.l2 * c12 * w12,
        -arm.l1 * s1 * w1 - arm.l2 * s12 * w12,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn undamped_equals_the_inverse_away_from_the_singularity() {
        let arm = ArmParams::default();
        for q in [
            Vector2::new(0.3, 1.1),
            Vector2::new(-1.0, 2.0),
            Vector2::new(2.0, 0.6),
        ] {
            let j = arm.jacobian(&q);
            let inverse = j.try_inverse().unwrap();
            let pseudo = damped_inverse(&j, 0.0);
            assert!((pseudo - inverse).norm() < 1e-10 * inverse.norm());
            assert!((pseudo * j - Matrix2::identity()).norm() < 1e-10);
        }
    }

    #[test]
    fn damping_keeps_the_singular_point_finite() {
        let arm = ArmParams::default();
        let singular = Vector2::new(0.0, std::f64::consts::PI);
        let pseudo = damped_inverse(&arm.jacobian(&singular), 0.01);
        assert!(pseudo.iter().all(|v| v.is_finite()));
        assert!(pseudo.norm() < 1.0 / 0.01);
    }

    /// `d/dt (J(q(t)) q̇)` at constant q̇ by a central difference along `q(t) = q + t q̇`.
    #[test]
    fn jacobian_rate_matches_a_finite_difference() {
        let arm = ArmParams {
            l1: 0.25,
            l2: 0.35,
            ..ArmParams::default()
        };
        for (q, dq) in [
            (Vector2::new(0.3, 1.1), Vector2::new(0.7, -1.9)),
            (Vector2::new(-2.2, 2.6), Vector2::new(-3.0, 4.0)),
            (Vector2::new(1.0, -0.4), Vector2::new(0.0, 2.5)),
        ] {
            let h = 1e-6;
            let ahead = arm.jacobian(&(q + dq * h)) * dq;
            let behind = arm.jacobian(&(q - dq * h)) * dq;
            let numeric = (ahead - behind) / (2.0 * h);
            let analytic = jacobian_rate_times_dq(&arm, &q, &dq);
            assert!(
                (numeric - analytic).norm() < 1e-6 * analytic.norm().max(1.0),
                "{numeric:?} vs {analytic:?}"
            );
        }
        assert_eq!(
            jacobian_rate_times_dq(&arm, &Vector2::new(0.4, 0.9), &Vector2::zeros()),
            Vector2::zeros()
        );
    }
}
