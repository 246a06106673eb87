//! The Foxglove drawing of the arm (`/arm/scene`): one `SceneEntity` "arm" in frame "world",
//! replaced at every update (same id), with the links as a line strip base → elbow → tip,
//! spheres at the joints and the end effector, and the reference point x_d.

use nalgebra::Vector2;

use super::proto::foxglove::{
    Color, LinePrimitive, Point3, Pose, Quaternion, SceneEntity, SceneUpdate, SpherePrimitive,
    Vector3,
};
use crate::model::arm::ArmParams;

const LINK_THICKNESS_M: f64 = 0.01;
const JOINT_DIAMETER_M: f64 = 0.03;
const REFERENCE_DIAMETER_M: f64 = 0.02;
const LINK_COLOR: Color = Color {
    r: 0.2,
    g: 0.4,
    b: 0.9,
    a: 1.0,
};
const JOINT_COLOR: Color = Color {
    r: 0.9,
    g: 0.9,
    b: 0.9,
    a: 1.0,
};
const END_EFFECTOR_COLOR: Color = Color {
    r: 0.1,
    g: 0.8,
    b: 0.3,
    a: 1.0,
};
const REFERENCE_COLOR: Color = Color {
    r: 0.95,
    g: 0.2,
    b: 0.2,
    a: 1.0,
};

/// Sphere order in the entity.
const BASE: usize = 0;
const ELBOW: usize = 1;
const TIP: usize = 2;
const REFERENCE: usize = 3;

fn sphere(diameter: f64, color: Color) -> SpherePrimitive {
    SpherePrimitive {
        pose: Some(Pose {
            position: Some(Vector3::default()),
            orientation: Some(Quaternion {
                w: 1.0,
                ..Quaternion::default()
            }),
        }),
        size: Some(Vector3 {
            x: diameter,
            y: diameter,
            z: diameter,
        }),
        color: Some(color),
    }
}

/// A reusable scene message: built once, then only its numbers change (no allocation).
pub(crate) struct ArmScene {
    arm: ArmParams,
    message: SceneUpdate,
}

impl ArmScene {
    pub(crate) fn new(arm: ArmParams) -> Self {
        let line = LinePrimitive {
            r#type: 0, // LINE_STRIP
            pose: Some(Pose {
                position: Some(Vector3::default()),
                orientation: Some(Quaternion {
                    w: 1.0,
                    ..Quaternion::default()
                }),
            }),
            thickness: LINK_THICKNESS_M,
            scale_invariant: false,
            points: vec![Point3::default(); 3],
            color: Some(LINK_COLOR),
            colors: Vec::new(),
            indices: Vec::new(),
        };
        let entity = SceneEntity {
            timestamp: Some(prost_types::Timestamp::default()),
            frame_id: "world".to_owned(),
            id: "arm".to_owned(),
            lifetime: None,
            frame_locked: false,
            spheres: vec![
                sphere(JOINT_DIAMETER_M, JOINT_COLOR),
                sphere(JOINT_DIAMETER_M, JOINT_COLOR),
                sphere(JOINT_DIAMETER_M, END_EFFECTOR_COLOR),
                sphere(REFERENCE_DIAMETER_M, REFERENCE_COLOR),
            ],
            lines: vec![line],
        };
        Self {
            arm,
            message: SceneUpdate {
                entities: vec![entity],
            },
        }
    }

    /// The scene for joint angles `q` and reference `x_d` (None: the reference point is hidden,
    /// drawn transparent) at `log_time_ns`.
    pub(crate) fn update(
        &mut self,
        log_time_ns: u64,
        q: [f64; 2],
        x_d: Option<[f64; 2]>,
    ) -> &SceneUpdate {
        let q = Vector2::from(q);
        let elbow = self.arm.elbow_position(&q);
        let tip = self.arm.forward_kinematics(&q);
        let points = [[0.0, 0.0], [elbow.x, elbow.y], [tip.x, tip.y]];
        let entity = &mut self.message.entities[0];
        if let Some(timestamp) = entity.timestamp.as_mut() {
            const NANOS_PER_SECOND: u64 = 1_000_000_000;
            timestamp.seconds = (log_time_ns / NANOS_PER_SECOND) as i64;
            timestamp.nanos = (log_time_ns % NANOS_PER_SECOND) as i32;
        }
        for (point, [x, y]) in entity.lines[0].points.iter_mut().zip(points) {
            point.x = x;
            point.y = y;
        }
        for (index, [x, y]) in [(BASE, points[0]), (ELBOW, points[1]), (TIP, points[2])] {
            set_sphere_position(&mut entity.spheres[index], x, y);
        }
        let reference = &mut entity.spheres[REFERENCE];
        match x_d {
            Some([x, y]) => {
                set_sphere_position(reference, x, y);
                if let Some(color) = reference.color.as_mut() {
                    color.a = REFERENCE_COLOR.a;
                }
            }
            None => {
                if let Some(color) = reference.color.as_mut() {
                    color.a = 0.0;
                }
            }
        }
        &self.message
    }
}

fn set_sphere_position(sphere: &mut SpherePrimitive, x: f64, y: f64) {
    if let Some(position) = sphere.pose.as_mut().and_then(|pose| pose.position.as_mut()) {
        position.x = x;
        position.y = y;
    }
}
