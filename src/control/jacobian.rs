//! The damped Jacobian inverse `J⁺ = Jᵀ (J Jᵀ + λ² I)⁻¹` in closed form (spec §3).
//! λ = 0 gives the plain inverse.

use nalgebra::Matrix2;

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arm::ArmParams;
    use nalgebra::Vector2;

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
}
