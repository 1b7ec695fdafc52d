//! `/scene`: obstacle spheres, the end-effector reference and the obstacle-to-closest-point lines
//! coloured by their barrier value, as one Foxglove `SceneUpdate` that is rebuilt in place every time
//! (entity ids are stable, so Foxglove replaces the entities instead of piling them up); and `/models`,
//! the static scene written once: meshes, boxes and the robot's capsules in their link frames.

use foxglove::messages::{
    line_primitive, ArrowPrimitive, Color, CubePrimitive, CylinderPrimitive, LinePrimitive,
    ModelPrimitive, Point3, Pose, Quaternion, SceneEntity, SceneUpdate, SpherePrimitive, Timestamp,
    Vector3 as FgVector3,
};
use nalgebra::{Isometry3, UnitQuaternion, Vector3};

/// The frame of everything that is not attached to a link.
pub const WORLD_FRAME: &str = "world";

/// A capsule of the robot: the segment a-b swept by a sphere of `radius`, fixed in the link frame `frame`.
#[derive(Debug, Clone, PartialEq)]
pub struct CapsuleVisual {
    /// Entity id suffix (the capsule's name); the entity is `capsule/<name>`.
    pub name: String,
    /// The link frame the capsule is fixed in (a frame published on `/tf`).
    pub frame: String,
    /// Segment start in the link frame (m).
    pub a: Vector3<f64>,
    /// Segment end in the link frame (m).
    pub b: Vector3<f64>,
    /// Radius (m).
    pub radius: f64,
}

/// A sphere in the world frame, e.g. an obstacle point with its radius.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sphere {
    /// Centre in the world frame (m).
    pub center: Vector3<f64>,
    /// Radius (m).
    pub radius: f64,
}

/// A capsule obstacle in the world frame (a body part): the points within `radius` of the segment a-b.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObstacleCapsule {
    /// Segment start in the world frame (m).
    pub a: Vector3<f64>,
    /// Segment end in the world frame (m).
    pub b: Vector3<f64>,
    /// Radius (m).
    pub radius: f64,
}

/// The segment from an obstacle point to the closest point of a capsule, with the pair's barrier value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clearance {
    /// Obstacle point in the world frame (m).
    pub from: Vector3<f64>,
    /// Closest point on the capsule's segment in the world frame (m).
    pub to: Vector3<f64>,
    /// Barrier value h of the pair (m/s for the paper's (31)); sets the line's colour.
    pub h: f64,
}

/// The moving parts of the scene at one instant, all in the world frame.
#[derive(Debug, Clone, Copy, Default)]
pub struct SceneState<'a> {
    /// Obstacle spheres (the operator's head); may be empty.
    pub obstacles: &'a [Sphere],
    /// Obstacle capsules (body parts seen as segments); may be empty.
    pub obstacle_capsules: &'a [ObstacleCapsule],
    /// End-effector reference pose, drawn as an RGB (x, y, z) axis triad; `None` draws nothing.
    pub reference: Option<&'a Isometry3<f64>>,
    /// Obstacle-to-closest-point lines coloured by h; may be empty.
    pub clearances: &'a [Clearance],
}

/// A 3D model (mesh file) fixed in a frame, drawn with its own materials: e.g. a link's visual mesh.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelVisual {
    /// Entity id (e.g. `mesh/panda_link3`).
    pub id: String,
    /// The frame the model is fixed in (a frame published on `/tf`, or `world`).
    pub frame: String,
    /// Pose of the model in that frame (m).
    pub pose: Isometry3<f64>,
    /// Media type of `data`, e.g. `model/vnd.collada+xml`, `model/stl`, `model/gltf-binary`.
    pub media_type: String,
    /// The mesh file's bytes (embedded: the recording needs nothing else to draw it).
    pub data: Vec<u8>,
}

/// A box fixed in a frame (the table, a part on it or in the gripper).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxVisual<'a> {
    /// Entity id.
    pub id: &'a str,
    /// The frame the box is fixed in.
    pub frame: &'a str,
    /// Centre in that frame (m).
    pub center: Vector3<f64>,
    /// Full extents (m).
    pub size: Vector3<f64>,
    /// RGBA in [0, 1].
    pub rgba: [f64; 4],
}

/// The static scene as one `SceneUpdate`: every entity frame-locked, lifetime 0 (kept until replaced).
pub(crate) fn static_scene(
    stamp: Timestamp,
    models: &[ModelVisual],
    boxes: &[BoxVisual<'_>],
    capsules: &[CapsuleVisual],
) -> SceneUpdate {
    let mut entities = Vec::with_capacity(models.len() + boxes.len() + capsules.len());
    for m in models {
        let mut e = entity(m.id.clone(), &m.frame);
        e.timestamp = Some(stamp);
        e.models.push(ModelPrimitive {
            pose: pose(&m.pose.translation.vector, &m.pose.rotation),
            scale: Some(FgVector3 { x: 1.0, y: 1.0, z: 1.0 }),
            color: color([1.0, 1.0, 1.0, 1.0]),
            override_color: false,
            url: String::new(),
            media_type: m.media_type.clone(),
            data: m.data.clone().into(),
        });
        entities.push(e);
    }
    for b in boxes {
        let mut e = entity(b.id.to_string(), b.frame);
        e.timestamp = Some(stamp);
        e.cubes.push(CubePrimitive {
            pose: pose(&b.center, &UnitQuaternion::identity()),
            size: Some(vector(&b.size)),
            color: color(b.rgba),
        });
        entities.push(e);
    }
    for c in capsules {
        let mut e = capsule_entity(c);
        e.timestamp = Some(stamp);
        entities.push(e);
    }
    SceneUpdate { deletions: Vec::new(), entities }
}

/// Colour of a barrier value h: red for h < 0 (outside the safe set), yellow at h = 0 fading linearly to
/// green at h >= `h_green`, grey for a non-finite h. Returned as RGBA in [0, 1].
pub fn barrier_color(h: f64, h_green: f64) -> [f64; 4] {
    if !h.is_finite() {
        return [0.5, 0.5, 0.5, 1.0];
    }
    if h < 0.0 {
        return [1.0, 0.0, 0.0, 1.0];
    }
    let s = (h / h_green).min(1.0);
    [1.0 - s, 1.0 - 0.2 * s, 0.0, 1.0]
}

const CAPSULE_COLOR: [f64; 4] = [0.7, 0.72, 0.78, 0.45];
const OBSTACLE_COLOR: [f64; 4] = [1.0, 0.62, 0.45, 0.7];
const REFERENCE_COLOR: [f64; 4] = [1.0, 1.0, 1.0, 0.9];
const AXIS_COLORS: [[f64; 4]; 3] = [
    [1.0, 0.0, 0.0, 1.0],
    [0.0, 0.8, 0.0, 1.0],
    [0.0, 0.3, 1.0, 1.0],
];
const AXIS_LENGTH: f64 = 0.1;
const REFERENCE_SPHERE_DIAMETER: f64 = 0.015;
const LINE_THICKNESS: f64 = 0.004;

fn color(c: [f64; 4]) -> Option<Color> {
    Some(Color {
        r: c[0],
        g: c[1],
        b: c[2],
        a: c[3],
    })
}

fn vector(v: &Vector3<f64>) -> FgVector3 {
    FgVector3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

fn point(v: &Vector3<f64>) -> Point3 {
    Point3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

/// Foxglove's quaternion order is x, y, z, w.
pub(crate) fn quaternion(q: &UnitQuaternion<f64>) -> Quaternion {
    Quaternion {
        x: q.i,
        y: q.j,
        z: q.k,
        w: q.w,
    }
}

fn pose(position: &Vector3<f64>, orientation: &UnitQuaternion<f64>) -> Option<Pose> {
    Some(Pose {
        position: Some(vector(position)),
        orientation: Some(quaternion(orientation)),
    })
}

fn diameter(d: f64) -> Option<FgVector3> {
    Some(FgVector3 { x: d, y: d, z: d })
}

/// The rotation taking +z onto `dir` (cylinders are drawn along their z axis).
fn z_onto(dir: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::rotation_between(&Vector3::z(), dir)
        // None: dir is zero or points along -z; a half turn about x handles the latter, and a zero
        // segment draws no cylinder anyway.
        .unwrap_or_else(|| {
            if dir.z < 0.0 {
                UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
            } else {
                UnitQuaternion::identity()
            }
        })
}

fn entity(id: String, frame: &str) -> SceneEntity {
    // Lifetime 0 (kept until replaced) and frame-locked: every message carries every entity.
    SceneEntity {
        id,
        frame_id: frame.to_string(),
        frame_locked: true,
        ..Default::default()
    }
}

fn capsule_entity(c: &CapsuleVisual) -> SceneEntity {
    let mut e = entity(format!("capsule/{}", c.name), &c.frame);
    push_capsule(&mut e, &c.a, &c.b, c.radius, CAPSULE_COLOR);
    e
}

/// A capsule as primitives of `e`: a cylinder between the ends (none for a zero length) and two spheres.
fn push_capsule(e: &mut SceneEntity, a: &Vector3<f64>, b: &Vector3<f64>, radius: f64, rgba: [f64; 4]) {
    let d = b - a;
    let length = d.norm();
    if length > 0.0 {
        e.cylinders.push(CylinderPrimitive {
            pose: pose(&((a + b) * 0.5), &z_onto(&d)),
            size: Some(FgVector3 {
                x: 2.0 * radius,
                y: 2.0 * radius,
                z: length,
            }),
            bottom_scale: 1.0,
            top_scale: 1.0,
            color: color(rgba),
        });
    }
    for end in [a, b] {
        e.spheres.push(SpherePrimitive {
            pose: pose(end, &UnitQuaternion::identity()),
            size: diameter(2.0 * radius),
            color: color(rgba),
        });
    }
}

/// The reusable `SceneUpdate`: obstacles, reference, clearances (the capsules, fixed in their links,
/// are on `/models`).
#[derive(Debug)]
pub(crate) struct SceneMessage {
    pub(crate) update: SceneUpdate,
    h_green: f64,
}

impl SceneMessage {
    pub(crate) fn new(h_green: f64) -> Self {
        let mut entities = Vec::with_capacity(3);
        entities.push(entity("obstacles".to_string(), WORLD_FRAME));
        entities.push(entity("reference".to_string(), WORLD_FRAME));
        let mut lines = entity("clearances".to_string(), WORLD_FRAME);
        lines.lines.push(LinePrimitive {
            r#type: line_primitive::Type::LineList as i32,
            pose: pose(&Vector3::zeros(), &UnitQuaternion::identity()),
            thickness: LINE_THICKNESS,
            scale_invariant: false,
            ..Default::default()
        });
        entities.push(lines);
        Self {
            update: SceneUpdate {
                deletions: Vec::new(),
                entities,
            },
            h_green,
        }
    }

    /// Rewrites the moving parts in place (no allocation once the vectors have grown to size).
    pub(crate) fn update(&mut self, stamp: Timestamp, state: &SceneState<'_>) {
        let h_green = self.h_green;
        for e in &mut self.update.entities {
            e.timestamp = Some(stamp);
        }
        let [obstacles, reference, clearances] = match &mut self.update.entities[..] {
            [o, r, c] => [o, r, c],
            _ => return, // unreachable: new() makes the three
        };
        obstacles.spheres.clear();
        obstacles.cylinders.clear();
        obstacles
            .spheres
            .extend(state.obstacles.iter().map(|s| SpherePrimitive {
                pose: pose(&s.center, &UnitQuaternion::identity()),
                size: diameter(2.0 * s.radius),
                color: color(OBSTACLE_COLOR),
            }));
        for c in state.obstacle_capsules {
            push_capsule(obstacles, &c.a, &c.b, c.radius, OBSTACLE_COLOR);
        }

        reference.arrows.clear();
        reference.spheres.clear();
        if let Some(iso) = state.reference {
            let r = iso.rotation;
            let p = iso.translation.vector;
            // Arrows point along their +x: rotate +x onto the reference's x, y and z axes.
            let half = std::f64::consts::FRAC_PI_2;
            let axes = [
                r,
                r * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), half),
                r * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -half),
            ];
            for (axis, c) in axes.iter().zip(AXIS_COLORS) {
                reference.arrows.push(ArrowPrimitive {
                    pose: pose(&p, axis),
                    shaft_length: 0.8 * AXIS_LENGTH,
                    shaft_diameter: 0.006,
                    head_length: 0.2 * AXIS_LENGTH,
                    head_diameter: 0.014,
                    color: color(c),
                });
            }
            reference.spheres.push(SpherePrimitive {
                pose: pose(&p, &UnitQuaternion::identity()),
                size: diameter(REFERENCE_SPHERE_DIAMETER),
                color: color(REFERENCE_COLOR),
            });
        }

        if let Some(line) = clearances.lines.first_mut() {
            line.points.clear();
            line.colors.clear();
            for c in state.clearances {
                let rgba = barrier_color(c.h, h_green);
                line.points.push(point(&c.from));
                line.points.push(point(&c.to));
                line.colors.push(Color {
                    r: rgba[0],
                    g: rgba[1],
                    b: rgba[2],
                    a: rgba[3],
                });
                line.colors.push(Color {
                    r: rgba[0],
                    g: rgba[1],
                    b: rgba[2],
                    a: rgba[3],
                });
            }
        }
        for e in &mut self.update.entities {
            drawn_entity(e);
        }
    }
}

/// Mantissa bits (of f32's 23) that what is only drawn keeps: a relative 1.2e-4 (2^-13), 0.1 mm at 1 m
/// and, in a quaternion, 2.4e-4 rad: far below what a 3D view shows (docs/recording.md).
pub const DRAWN_MANTISSA_BITS: u32 = 12;

/// What is only drawn (`/tf`, the moving `/scene` entities) is rounded to [`DRAWN_MANTISSA_BITS`]: the
/// zeroed low mantissa bits are what zstd then stores almost for free (docs/recording.md). The exact
/// state is on /joint_states, /safety and /truth.
pub(crate) fn drawn(x: f64) -> f64 {
    f64::from(crate::telemetry::round_mantissa(x as f32, DRAWN_MANTISSA_BITS))
}

fn drawn_pose(p: &mut Option<Pose>) {
    if let Some(p) = p {
        if let Some(v) = &mut p.position {
            (v.x, v.y, v.z) = (drawn(v.x), drawn(v.y), drawn(v.z));
        }
        if let Some(q) = &mut p.orientation {
            (q.x, q.y, q.z, q.w) = (drawn(q.x), drawn(q.y), drawn(q.z), drawn(q.w));
        }
    }
}

fn drawn_color(c: &mut Color) {
    (c.r, c.g, c.b, c.a) = (drawn(c.r), drawn(c.g), drawn(c.b), drawn(c.a));
}

/// Rounds the moving primitives of a `/scene` entity (spheres, cylinders, arrows, lines) with [`drawn`].
fn drawn_entity(e: &mut SceneEntity) {
    for s in &mut e.spheres {
        drawn_pose(&mut s.pose);
        s.color.iter_mut().for_each(drawn_color);
    }
    for c in &mut e.cylinders {
        drawn_pose(&mut c.pose);
        if let Some(v) = &mut c.size {
            (v.x, v.y, v.z) = (drawn(v.x), drawn(v.y), drawn(v.z));
        }
        c.color.iter_mut().for_each(drawn_color);
    }
    for a in &mut e.arrows {
        drawn_pose(&mut a.pose);
    }
    for l in &mut e.lines {
        for p in &mut l.points {
            (p.x, p.y, p.z) = (drawn(p.x), drawn(p.y), drawn(p.z));
        }
        l.colors.iter_mut().for_each(drawn_color);
    }
}

/// Whether every value the scene state would put in the message is finite; names the first bad one.
pub(crate) fn first_non_finite(state: &SceneState<'_>) -> Option<String> {
    for (i, s) in state.obstacles.iter().enumerate() {
        if !(s.center.iter().all(|x| x.is_finite()) && s.radius.is_finite()) {
            return Some(format!("obstacle {i}"));
        }
    }
    for (i, c) in state.obstacle_capsules.iter().enumerate() {
        if !(c.a.iter().chain(c.b.iter()).all(|x| x.is_finite()) && c.radius.is_finite()) {
            return Some(format!("obstacle capsule {i}"));
        }
    }
    if let Some(r) = state.reference {
        if !(r.translation.vector.iter().all(|x| x.is_finite())
            && r.rotation.coords.iter().all(|x| x.is_finite()))
        {
            return Some("reference pose".to_string());
        }
    }
    for (i, c) in state.clearances.iter().enumerate() {
        if !(c.from.iter().all(|x| x.is_finite()) && c.to.iter().all(|x| x.is_finite())) {
            return Some(format!("clearance {i}"));
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn color_map_is_red_below_zero_yellow_at_zero_green_above_scale() {
        assert_eq!(barrier_color(-1e-9, 0.5), [1.0, 0.0, 0.0, 1.0]);
        assert_eq!(barrier_color(0.0, 0.5), [1.0, 1.0, 0.0, 1.0]);
        let mid = barrier_color(0.25, 0.5);
        assert!((mid[0] - 0.5).abs() < 1e-12 && (mid[1] - 0.9).abs() < 1e-12 && mid[2] == 0.0);
        assert_eq!(barrier_color(0.5, 0.5), [0.0, 0.8, 0.0, 1.0]);
        assert_eq!(barrier_color(7.0, 0.5), [0.0, 0.8, 0.0, 1.0]);
        assert_eq!(barrier_color(f64::NAN, 0.5), [0.5, 0.5, 0.5, 1.0]);
    }

    #[test]
    fn z_onto_maps_z_onto_every_direction_including_minus_z() {
        for dir in [
            Vector3::new(1.0, 2.0, 3.0),
            Vector3::new(0.0, 0.0, -2.0),
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(-1.0, 0.0, 0.0),
        ] {
            let r = z_onto(&dir);
            assert!(
                (r * Vector3::z() - dir.normalize()).norm() < 1e-12,
                "{dir:?}"
            );
        }
    }

    #[test]
    fn obstacle_capsules_are_drawn_beside_the_spheres_and_cleared_each_update() {
        let mut msg = SceneMessage::new(0.5);
        let sphere = [Sphere { center: Vector3::new(0.5, 0.0, 0.5), radius: 0.1 }];
        let arm = [ObstacleCapsule { a: Vector3::new(0.4, 0.2, 0.3), b: Vector3::new(0.6, 0.2, 0.3), radius: 0.05 }];
        let state = SceneState { obstacles: &sphere, obstacle_capsules: &arm, ..SceneState::default() };
        for _ in 0..2 {
            msg.update(Timestamp::default(), &state);
            let e = &msg.update.entities[0];
            assert_eq!(e.id, "obstacles");
            // the sphere, then the capsule's cylinder and its two end spheres; nothing left from before
            assert_eq!((e.spheres.len(), e.cylinders.len()), (3, 1));
            let size = e.cylinders[0].size.unwrap_or_default();
            // drawn with DRAWN_MANTISSA_BITS (`drawn`): a relative 2^-13
            let bound = 2f64.powi(-(DRAWN_MANTISSA_BITS as i32) - 1);
            assert!((size.z - 0.2).abs() <= bound * 0.2 && (size.x - 0.1).abs() <= bound * 0.1);
            assert_eq!(size.z, drawn(size.z), "rounded once, to the documented bits");
        }
        assert_eq!(first_non_finite(&state), None);
        let bad = [ObstacleCapsule { b: Vector3::new(f64::NAN, 0.0, 0.0), ..arm[0] }];
        let state = SceneState { obstacle_capsules: &bad, ..state };
        assert_eq!(first_non_finite(&state).as_deref(), Some("obstacle capsule 0"));
    }

    #[test]
    fn capsule_is_cylinder_between_the_ends_plus_two_spheres() {
        let c = CapsuleVisual {
            name: "l3".into(),
            frame: "panda_link3".into(),
            a: Vector3::new(0.0, 0.0, -0.1),
            b: Vector3::new(0.1, 0.0, 0.1),
            radius: 0.06,
        };
        let e = capsule_entity(&c);
        assert_eq!(
            (e.id.as_str(), e.frame_id.as_str()),
            ("capsule/l3", "panda_link3")
        );
        let cyl = &e.cylinders[0];
        let size = cyl.size.unwrap_or_default();
        assert!((size.z - (c.b - c.a).norm()).abs() < 1e-12 && (size.x - 0.12).abs() < 1e-12);
        let p = cyl.pose.unwrap_or_default();
        let (pos, q) = (
            p.position.unwrap_or_default(),
            p.orientation.unwrap_or_default(),
        );
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
        // The cylinder's end caps, centre -/+ half height along its z axis, are the segment ends.
        let centre = Vector3::new(pos.x, pos.y, pos.z);
        let half = q * Vector3::new(0.0, 0.0, size.z / 2.0);
        assert!((centre - half - c.a).norm() < 1e-12 && (centre + half - c.b).norm() < 1e-12);
        assert_eq!((cyl.bottom_scale, cyl.top_scale), (1.0, 1.0));
        assert_eq!(e.spheres.len(), 2);
    }
}
