//! Task-space references (spec §5): general, parameterised generators and the four scenarios
//! built from them. Every generator is analytic in t: position, velocity and acceleration.

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

/// The reference at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ReferenceSample {
    pub x: Vector2<f64>,
    pub dx: Vector2<f64>,
    pub ddx: Vector2<f64>,
}

impl ReferenceSample {
    fn at_rest(x: Vector2<f64>) -> Self {
        Self {
            x,
            dx: Vector2::zeros(),
            ddx: Vector2::zeros(),
        }
    }
}

/// `10s³ − 15s⁴ + 6s⁵` and its first two derivatives in s, with s clipped to [0, 1].
pub fn quintic(s: f64) -> (f64, f64, f64) {
    if s <= 0.0 {
        return (0.0, 0.0, 0.0);
    }
    if s >= 1.0 {
        return (1.0, 0.0, 0.0);
    }
    let s2 = s * s;
    let s3 = s2 * s;
    let one_minus = 1.0 - s;
    (
        10.0 * s3 - 15.0 * s2 * s2 + 6.0 * s3 * s2,
        30.0 * s2 * one_minus * one_minus,
        60.0 * s - 180.0 * s2 + 120.0 * s3,
    )
}

/// `3s² − 2s³` and its first two derivatives in s, with s clipped to [0, 1].
pub fn cubic_time_scaling(s: f64) -> (f64, f64, f64) {
    if s <= 0.0 {
        return (0.0, 0.0, 0.0);
    }
    if s >= 1.0 {
        return (1.0, 0.0, 0.0);
    }
    (
        3.0 * s * s - 2.0 * s * s * s,
        6.0 * s * (1.0 - s),
        6.0 - 12.0 * s,
    )
}

fn point(p: [f64; 2]) -> Vector2<f64> {
    Vector2::new(p[0], p[1])
}

/// A reference generator with its parameters; the `kind` key selects it in TOML.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ReferenceSpec {
    /// Waypoints joined by quintic moves: each segment holds for `hold_s`, then moves for
    /// `move_s`. After the `lead_in` points the `cycle` points repeat forever.
    Multistep {
        lead_in: Vec<[f64; 2]>,
        cycle: Vec<[f64; 2]>,
        hold_s: f64,
        move_s: f64,
    },
    /// `x = centre + radius (cos 2πft, sin 2πft)`.
    Circle {
        center: [f64; 2],
        radius: f64,
        frequency_hz: f64,
    },
    /// Rest at `from`, a cubic time-scaled straight move during `[start_s, start_s + duration_s]`,
    /// rest at `to`.
    Line {
        from: [f64; 2],
        to: [f64; 2],
        start_s: f64,
        duration_s: f64,
    },
    /// Rest at `from`, two cubic segments through `via` during `[start_s, start_s + duration_s]`,
    /// rest at `to`. The via velocity `3(to − from)/(2 duration_s)` keeps the acceleration
    /// continuous.
    ViaPoint {
        from: [f64; 2],
        via: [f64; 2],
        to: [f64; 2],
        start_s: f64,
        duration_s: f64,
    },
}

impl ReferenceSpec {
    /// The spec's case1_multistep.
    pub fn case1_multistep() -> Self {
        Self::Multistep {
            lead_in: vec![[0.2, 0.1], [0.1, 0.0]],
            cycle: vec![[0.15, -0.05], [0.2, 0.0], [0.15, 0.05]],
            hold_s: 1.5,
            move_s: 1.0,
        }
    }

    /// The spec's case2_circle.
    pub fn case2_circle() -> Self {
        Self::Circle {
            center: [0.3, 0.0],
            radius: 0.15,
            frequency_hz: 1.0,
        }
    }

    /// The spec's case3_line.
    pub fn case3_line() -> Self {
        Self::Line {
            from: [0.35, 0.25],
            to: [0.15, 0.05],
            start_s: 10.0,
            duration_s: 2.0,
        }
    }

    /// The spec's case3_obstacle.
    pub fn case3_obstacle() -> Self {
        Self::ViaPoint {
            from: [0.35, 0.25],
            via: [0.20, 0.20],
            to: [0.15, 0.05],
            start_s: 10.0,
            duration_s: 2.0,
        }
    }

    /// Points that the path passes through or rests at, for validation.
    pub fn key_points(&self) -> Vec<[f64; 2]> {
        match self {
            Self::Multistep { lead_in, cycle, .. } => {
                lead_in.iter().chain(cycle.iter()).copied().collect()
            }
            Self::Circle { center, radius, .. } => vec![
                [center[0] + radius, center[1]],
                [center[0], center[1] + radius],
                [center[0] - radius, center[1]],
                [center[0], center[1] - radius],
            ],
            Self::Line { from, to, .. } => vec![*from, *to],
            Self::ViaPoint { from, via, to, .. } => vec![*from, *via, *to],
        }
    }

    /// Bounds on the distance from the origin of every point of the path, where they follow
    /// from its shape alone: a circle's points lie between `| |c| − r |` and `|c| + r`.
    pub fn distance_bounds(&self) -> Option<(f64, f64)> {
        match self {
            Self::Circle { center, radius, .. } => {
                let centre = center[0].hypot(center[1]);
                Some(((centre - radius).abs(), centre + radius))
            }
            Self::Multistep { .. } | Self::Line { .. } | Self::ViaPoint { .. } => None,
        }
    }

    /// Evaluates the reference at time t.
    pub fn sample(&self, t: f64) -> ReferenceSample {
        match self {
            Self::Multistep {
                lead_in,
                cycle,
                hold_s,
                move_s,
            } => multistep(lead_in, cycle, *hold_s, *move_s, t),
            Self::Circle {
                center,
                radius,
                frequency_hz,
            } => {
                let omega = std::f64::consts::TAU * frequency_hz;
                let (sin, cos) = (omega * t).sin_cos();
                ReferenceSample {
                    x: Vector2::new(center[0] + radius * cos, center[1] + radius * sin),
                    dx: Vector2::new(-radius * omega * sin, radius * omega * cos),
                    ddx: Vector2::new(-radius * omega * omega * cos, -radius * omega * omega * sin),
                }
            }
            Self::Line {
                from,
                to,
                start_s,
                duration_s,
            } => {
                let (from, to) = (point(*from), point(*to));
                let (s, ds, dds) = cubic_time_scaling((t - start_s) / duration_s);
                let delta = to - from;
                ReferenceSample {
                    x: from + delta * s,
                    dx: delta * (ds / duration_s),
                    ddx: delta * (dds / (duration_s * duration_s)),
                }
            }
            Self::ViaPoint {
                from,
                via,
                to,
                start_s,
                duration_s,
            } => via_point(
                point(*from),
                point(*via),
                point(*to),
                *start_s,
                *duration_s,
                t,
            ),
        }
    }
}

fn multistep(
    lead_in: &[[f64; 2]],
    cycle: &[[f64; 2]],
    hold_s: f64,
    move_s: f64,
    t: f64,
) -> ReferenceSample {
    let waypoint = |index: usize| -> Vector2<f64> {
        if index < lead_in.len() {
            point(lead_in[index])
        } else if cycle.is_empty() {
            point(lead_in[lead_in.len() - 1])
        } else {
            point(cycle[(index - lead_in.len()) % cycle.len()])
        }
    };
    let segment_s = hold_s + move_s;
    let segment = (t.max(0.0) / segment_s).floor();
    let within = t.max(0.0) - segment * segment_s;
    let index = segment as usize;
    let (from, to) = (waypoint(index), waypoint(index + 1));
    let (s, ds, dds) = quintic((within - hold_s) / move_s);
    let delta = to - from;
    ReferenceSample {
        x: from + delta * s,
        dx: delta * (ds / move_s),
        ddx: delta * (dds / (move_s * move_s)),
    }
}

/// One cubic `p0 + v0 τ + a2 τ² + a3 τ³` from (p0, v0) to (p1, v1) over `h`.
fn cubic_segment(
    p0: Vector2<f64>,
    v0: Vector2<f64>,
    p1: Vector2<f64>,
    v1: Vector2<f64>,
    h: f64,
    tau: f64,
) -> ReferenceSample {
    let a2 = ((p1 - p0) * (3.0 / h) - v0 * 2.0 - v1) / h;
    let a3 = ((p0 - p1) * (2.0 / h) + v0 + v1) / (h * h);
    ReferenceSample {
        x: p0 + v0 * tau + a2 * (tau * tau) + a3 * (tau * tau * tau),
        dx: v0 + a2 * (2.0 * tau) + a3 * (3.0 * tau * tau),
        ddx: a2 * 2.0 + a3 * (6.0 * tau),
    }
}

fn via_point(
    from: Vector2<f64>,
    via: Vector2<f64>,
    to: Vector2<f64>,
    start_s: f64,
    duration_s: f64,
    t: f64,
) -> ReferenceSample {
    let half = duration_s / 2.0;
    let via_velocity = (to - from) * (3.0 / (4.0 * half));
    let tau = t - start_s;
    if tau <= 0.0 {
        ReferenceSample::at_rest(from)
    } else if tau < half {
        cubic_segment(from, Vector2::zeros(), via, via_velocity, half, tau)
    } else if tau < duration_s {
        cubic_segment(via, via_velocity, to, Vector2::zeros(), half, tau - half)
    } else {
        ReferenceSample::at_rest(to)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: Vector2<f64>, b: Vector2<f64>) -> bool {
        (a - b).norm() < 1e-12
    }

    #[test]
    fn multistep_follows_the_spec_timeline() {
        let reference = ReferenceSpec::case1_multistep();
        assert!(close(reference.sample(0.0).x, Vector2::new(0.2, 0.1)));
        assert!(close(reference.sample(1.5).x, Vector2::new(0.2, 0.1)));
        assert!(close(reference.sample(2.5).x, Vector2::new(0.1, 0.0)));
        assert!(close(reference.sample(3.9).x, Vector2::new(0.1, 0.0)));
        assert!(close(reference.sample(5.0).x, Vector2::new(0.15, -0.05)));
        assert!(close(reference.sample(7.5).x, Vector2::new(0.2, 0.0)));
        assert!(close(reference.sample(10.0).x, Vector2::new(0.15, 0.05)));
        assert!(close(reference.sample(12.5).x, Vector2::new(0.15, -0.05)));
        let mid = reference.sample(2.0);
        assert!(close(mid.x, Vector2::new(0.15, 0.05)));
        assert!(close(mid.dx, Vector2::new(-0.1 * 1.875, -0.1 * 1.875)));
    }

    #[test]
    fn circle_starts_at_its_rightmost_point_already_moving() {
        let start = ReferenceSpec::case2_circle().sample(0.0);
        assert!(close(start.x, Vector2::new(0.45, 0.0)));
        assert!(close(
            start.dx,
            Vector2::new(0.0, 0.15 * std::f64::consts::TAU)
        ));
    }

    #[test]
    fn line_rests_then_moves_then_rests() {
        let reference = ReferenceSpec::case3_line();
        assert!(close(reference.sample(9.0).x, Vector2::new(0.35, 0.25)));
        assert!(close(reference.sample(11.0).x, Vector2::new(0.25, 0.15)));
        assert!(close(reference.sample(12.5).x, Vector2::new(0.15, 0.05)));
        assert!(close(reference.sample(12.5).dx, Vector2::zeros()));
    }

    #[test]
    fn via_point_path_is_continuous_and_clears_the_obstacle() {
        let reference = ReferenceSpec::case3_obstacle();
        let via = reference.sample(11.0);
        assert!(close(via.x, Vector2::new(0.2, 0.2)));
        assert!(close(via.dx, Vector2::new(-0.15, -0.15)));
        let before = reference.sample(11.0 - 1e-9);
        assert!(
            (before.ddx - via.ddx).norm() < 1e-6,
            "acceleration jumps at V"
        );
        assert!(close(reference.sample(12.0).x, Vector2::new(0.15, 0.05)));
        let centre = Vector2::new(0.25, 0.15);
        let closest = (0..=2000)
            .map(|i| (reference.sample(10.0 + i as f64 * 1e-3).x - centre).norm())
            .fold(f64::INFINITY, f64::min);
        assert!(
            (closest - 0.0707).abs() < 1e-3,
            "closest approach {closest}"
        );
    }

    #[test]
    fn velocities_are_the_derivatives_of_positions() {
        let h = 1e-6;
        for reference in [
            ReferenceSpec::case1_multistep(),
            ReferenceSpec::case2_circle(),
            ReferenceSpec::case3_line(),
            ReferenceSpec::case3_obstacle(),
        ] {
            for t in [0.3, 2.1, 4.4, 10.5, 11.5, 11.9] {
                let numeric = (reference.sample(t + h).x - reference.sample(t - h).x) / (2.0 * h);
                assert!(
                    (numeric - reference.sample(t).dx).norm() < 1e-6,
                    "{reference:?} {t}"
                );
                let numeric_acc =
                    (reference.sample(t + h).dx - reference.sample(t - h).dx) / (2.0 * h);
                assert!((numeric_acc - reference.sample(t).ddx).norm() < 1e-4);
            }
        }
    }
}
