//! URDF -> [`RobotModel`]: everything urdf-rs does not check is validated here, and each failure names
//! the link or joint.

use std::collections::{HashMap, HashSet};

use nalgebra::{Isometry3, Matrix3, Point3, Translation3, Unit, UnitQuaternion, Vector3};

use crate::xml::{self, Element};
use crate::{Body, Capsule, Frame, ModelError, RobotModel, Vec7, NV};

/// The joint types the model supports (a serial arm of revolute joints with fixed frames between).
const SUPPORTED: [&str; 2] = ["revolute", "fixed"];
/// The four attributes a revolute `<limit>` must carry.
const LIMIT_ATTRS: [&str; 4] = ["lower", "upper", "effort", "velocity"];

/// Largest URDF accepted (bytes): the Panda's is 8 KB; meshes are referenced, never inlined.
pub(crate) const MAX_URDF_BYTES: usize = 16 << 20;
/// Physical ranges: values beyond them are typos or hostile, and would overflow the dynamics (M, C, G
/// and the torques stay far from f64's range) or be refused by MuJoCo (its mjMINVAL = 1e-15).
const MIN_MOVING_MASS: f64 = 1e-6; // kg: a moving link lighter than a milligram
const MAX_MASS: f64 = 1e4; // kg
const MIN_PRINCIPAL_INERTIA: f64 = 1e-12; // kg m^2, of a link with mass
const MAX_INERTIA: f64 = 1e4; // kg m^2
const MAX_LENGTH: f64 = 100.0; // m: origins, capsule radii and lengths
const MIN_CAPSULE_RADIUS: f64 = 1e-4; // m: MuJoCo refuses sizes below mjMINVAL = 1e-15; 0.1 mm is no link
const MAX_JOINT_RANGE: f64 = 100.0; // rad: |lower|, |upper|
const MAX_EFFORT: f64 = 1e5; // Nm
const MAX_VELOCITY: f64 = 1e3; // rad/s
/// The Cartesian task has 6 dimensions: a tip moved by fewer joints has a rank-deficient Jacobian
/// everywhere (no null space of dimension 1 to shape).
const MIN_TIP_JOINTS: usize = 6;

/// Attributes read as numbers, by element: (element, attribute, how many numbers). They are checked here
/// so that a bad one names its link or joint (urdf-rs says only "invalid float literal").
const NUMERIC_ATTRS: &[(&str, &str, usize)] = &[
    ("origin", "xyz", 3),
    ("origin", "rpy", 3),
    ("mass", "value", 1),
    ("inertia", "ixx", 1),
    ("inertia", "ixy", 1),
    ("inertia", "ixz", 1),
    ("inertia", "iyy", 1),
    ("inertia", "iyz", 1),
    ("inertia", "izz", 1),
    ("axis", "xyz", 3),
    ("limit", "lower", 1),
    ("limit", "upper", 1),
    ("limit", "effort", 1),
    ("limit", "velocity", 1),
    ("capsule", "radius", 1),
    ("capsule", "length", 1),
    ("cylinder", "radius", 1),
    ("cylinder", "length", 1),
    ("sphere", "radius", 1),
    ("box", "size", 3),
    ("mesh", "scale", 3),
    ("dynamics", "damping", 1),
    ("dynamics", "friction", 1),
];

pub(crate) fn load(xml_text: &str, tip: &str) -> Result<RobotModel, ModelError> {
    if xml_text.len() > MAX_URDF_BYTES {
        return Err(ModelError::Parse {
            message: format!("{} bytes, more than the {MAX_URDF_BYTES} accepted for a URDF", xml_text.len()),
        });
    }
    let elements = xml::scan(xml_text).map_err(|message| ModelError::Parse { message })?;
    check_numbers(&elements)?;
    let with_inertial = check_raw(&elements)?;
    let robot = urdf_rs::read_from_string(xml_text).map_err(|e| ModelError::Parse {
        message: e.to_string(),
    })?;
    let chain = serial_chain(&robot)?;

    let revolute = chain
        .iter()
        .filter(|(_, j)| j.is_some_and(|j| j.joint_type == urdf_rs::JointType::Revolute));
    let found = revolute.count();
    if found != NV {
        return Err(ModelError::WrongDof {
            found,
            expected: NV,
        });
    }

    let mut frames = Vec::with_capacity(chain.len());
    let mut frame_names = Vec::with_capacity(chain.len());
    let mut joint_names = Vec::with_capacity(NV);
    let mut axes = [Unit::new_unchecked(Vector3::z()); NV];
    let mut limits = [[0.0; 4]; NV];
    let mut parts: [Vec<MassPart>; NV] = Default::default();
    // Pose of the current frame in the frame of the body it is fixed to (None before the first joint).
    let mut in_body: Option<(usize, Isometry3<f64>)> = None;
    for (link, joint) in &chain {
        let is_revolute = joint.is_some_and(|j| j.joint_type == urdf_rs::JointType::Revolute);
        let origin = match joint {
            Some(j) => pose(&j.origin, &j.name)?,
            None => Isometry3::identity(),
        };
        let mut joint_index = None;
        if let (true, Some(joint)) = (is_revolute, joint) {
            let j = joint_names.len();
            let (axis, limit) = revolute_data(joint)?;
            if let (Some(a), Some(l)) = (axes.get_mut(j), limits.get_mut(j)) {
                *a = axis;
                *l = limit;
            }
            joint_names.push(joint.name.clone());
            joint_index = Some(j);
            in_body = Some((j, Isometry3::identity()));
        } else if let Some((b, iso)) = in_body {
            in_body = Some((b, iso * origin));
        }
        let has_inertial = with_inertial.contains(link.name.as_str());
        if is_revolute && !has_inertial {
            return Err(ModelError::MissingInertial {
                link: link.name.clone(),
                reason: "no <inertial> element".into(),
            });
        }
        // Links before the first joint never move: their inertia does not enter the dynamics.
        if let (Some((b, iso)), true) = (in_body, has_inertial) {
            let part = mass_part(link, &iso)?;
            if is_revolute && part.mass < MIN_MOVING_MASS {
                let reason = format!("mass {:?} must be >= {MIN_MOVING_MASS:e} kg", part.mass);
                return Err(ModelError::MissingInertial {
                    link: link.name.clone(),
                    reason,
                });
            }
            if let Some(p) = parts.get_mut(b) {
                p.push(part);
            }
        }
        frames.push(Frame {
            origin,
            joint: joint_index,
            body: in_body.map(|(b, _)| b),
        });
        frame_names.push(link.name.clone());
    }

    let tip_frame =
        frame_names
            .iter()
            .position(|n| n == tip)
            .ok_or_else(|| ModelError::UnknownTip {
                tip: tip.to_string(),
                known: frame_names.join(", "),
            })?;
    let moving_the_tip = frames.iter().take(tip_frame + 1).filter(|f| f.joint.is_some()).count();
    if moving_the_tip < MIN_TIP_JOINTS {
        return Err(ModelError::SingularTip {
            tip: tip.to_string(),
            joints: moving_the_tip,
            needed: MIN_TIP_JOINTS,
        });
    }
    let mut joint_frame = [0; NV];
    for (k, f) in frames.iter().enumerate() {
        if let Some(slot) = f.joint.and_then(|j| joint_frame.get_mut(j)) {
            *slot = k;
        }
    }
    let bodies = std::array::from_fn(|b| combine(parts.get(b).map(Vec::as_slice).unwrap_or(&[])));
    let column = |i: usize| Vec7::from_fn(|j, _| limits.get(j).map_or(0.0, |l| l[i]));
    let capsules = capsules(&chain)?;
    Ok(RobotModel {
        frame_names,
        joint_names,
        frames,
        axes,
        joint_frame,
        bodies,
        tip: tip_frame,
        q_min: column(0),
        q_max: column(1),
        tau_max: column(2),
        qd_max: column(3),
        capsules,
        gravity: Vector3::new(0.0, 0.0, -9.81),
    })
}

/// Every numeric attribute of a link or joint (see [`NUMERIC_ATTRS`]) holds the right count of finite
/// numbers; the error names the link or joint and the element path.
fn check_numbers(els: &[Element<'_>]) -> Result<(), ModelError> {
    for (i, e) in els.iter().enumerate() {
        for &(_, attr, count) in NUMERIC_ATTRS.iter().filter(|(el, _, _)| *el == e.name) {
            let Some(text) = e.attr(attr) else { continue };
            let values: Vec<Result<f64, _>> = text.split_whitespace().map(str::parse::<f64>).collect();
            let ok = values.len() == count && values.iter().all(|v| v.as_ref().is_ok_and(|x| x.is_finite()));
            if !ok {
                let what = if count == 1 { "a finite number".to_string() } else { format!("{count} finite numbers") };
                return Err(ModelError::BadValue {
                    element: format!("{} {attr}=\"{text}\"", owner_path(els, i)),
                    reason: format!("must be {what}"),
                });
            }
        }
    }
    Ok(())
}

/// "link 'panda_link3' <inertial><mass>": the link or joint (a child of `<robot>`) holding element `i`,
/// and the path of elements below it.
fn owner_path(els: &[Element<'_>], i: usize) -> String {
    let mut path = Vec::new();
    let mut at = Some(i);
    while let Some(k) = at {
        let Some(e) = els.get(k) else { break };
        let parent = e.parent.and_then(|p| els.get(p));
        if parent.is_some_and(|p| p.parent.is_none()) {
            // e is a child of the root: the owner
            path.reverse();
            let below: String = path.iter().map(|n| format!("<{n}>")).collect();
            return format!("{} '{}' {below}", e.name, e.attr("name").unwrap_or(""));
        }
        path.push(e.name);
        at = e.parent;
    }
    path.reverse();
    path.iter().map(|n| format!("<{n}>")).collect()
}

/// Checks on the raw elements (presence, which urdf-rs hides behind defaults). Returns the names of the
/// links that carry an `<inertial>`.
fn check_raw<'a>(els: &[Element<'a>]) -> Result<HashSet<&'a str>, ModelError> {
    let root = els
        .iter()
        .position(|e| e.parent.is_none() && e.name == "robot");
    let root = root.ok_or_else(|| ModelError::Parse {
        message: "no <robot> root element".into(),
    })?;
    // First child of each name per element, in one pass (a lookup per joint must not scan the file).
    let mut first_child: HashMap<(usize, &str), usize> = HashMap::new();
    for (i, e) in els.iter().enumerate() {
        if let Some(p) = e.parent {
            first_child.entry((p, e.name)).or_insert(i);
        }
    }
    let child = |parent: usize, name: &str| {
        first_child
            .get(&(parent, name))
            .and_then(|&i| els.get(i).map(|e| (i, e)))
    };
    let mut with_inertial = HashSet::new();
    for (i, e) in els
        .iter()
        .enumerate()
        .filter(|(_, e)| e.parent == Some(root))
    {
        let name = e.attr("name").unwrap_or("");
        match e.name {
            "link" if child(i, "inertial").is_some() => {
                with_inertial.insert(name);
            }
            "joint" => {
                let kind = e.attr("type").unwrap_or("");
                if !SUPPORTED.contains(&kind) {
                    return Err(ModelError::UnsupportedJoint {
                        joint: name.to_string(),
                        kind: kind.to_string(),
                    });
                }
                if kind != "revolute" {
                    continue;
                }
                if child(i, "axis").and_then(|(_, a)| a.attr("xyz")).is_none() {
                    return Err(ModelError::MissingAxis {
                        joint: name.to_string(),
                        reason: "no <axis xyz=\"..\"/>".into(),
                    });
                }
                let limit = child(i, "limit").map(|(_, l)| l);
                let missing: Vec<&str> = LIMIT_ATTRS
                    .iter()
                    .copied()
                    .filter(|a| limit.and_then(|l| l.attr(a)).is_none())
                    .collect();
                if limit.is_none() {
                    return Err(ModelError::MissingLimit {
                        joint: name.to_string(),
                        reason: "no <limit> element".into(),
                    });
                }
                if !missing.is_empty() {
                    return Err(ModelError::MissingLimit {
                        joint: name.to_string(),
                        reason: format!("<limit> lacks {}", missing.join(", ")),
                    });
                }
            }
            _ => {}
        }
    }
    Ok(with_inertial)
}

/// The links root first, each with the joint that connects it to the previous one; errors unless the
/// links and joints form exactly one unbranched chain.
fn serial_chain(
    robot: &urdf_rs::Robot,
) -> Result<Vec<(&urdf_rs::Link, Option<&urdf_rs::Joint>)>, ModelError> {
    let mut links: HashMap<&str, &urdf_rs::Link> = HashMap::new();
    for l in &robot.links {
        if links.insert(&l.name, l).is_some() {
            return Err(ModelError::DuplicateName {
                name: l.name.clone(),
                kind: "link",
            });
        }
    }
    let mut names = HashSet::new();
    let mut parent_joint: HashMap<&str, &urdf_rs::Joint> = HashMap::new();
    let mut child_joint: HashMap<&str, &urdf_rs::Joint> = HashMap::new();
    for j in &robot.joints {
        if !names.insert(j.name.as_str()) {
            return Err(ModelError::DuplicateName {
                name: j.name.clone(),
                kind: "joint",
            });
        }
        for end in [&j.parent.link, &j.child.link] {
            if !links.contains_key(end.as_str()) {
                return Err(ModelError::NotSerial {
                    link: end.clone(),
                    reason: format!("joint '{}' refers to it but there is no such link", j.name),
                });
            }
        }
        if let Some(other) = parent_joint.insert(&j.child.link, j) {
            return Err(ModelError::NotSerial {
                link: j.child.link.clone(),
                reason: format!(
                    "it is the child of two joints ('{}' and '{}')",
                    other.name, j.name
                ),
            });
        }
        if let Some(other) = child_joint.insert(&j.parent.link, j) {
            return Err(ModelError::NotSerial {
                link: j.parent.link.clone(),
                reason: format!(
                    "the chain branches into joints '{}' and '{}'",
                    other.name, j.name
                ),
            });
        }
    }
    let mut roots = robot
        .links
        .iter()
        .filter(|l| !parent_joint.contains_key(l.name.as_str()));
    let root = roots.next().ok_or_else(|| ModelError::NotSerial {
        link: robot
            .links
            .first()
            .map(|l| l.name.clone())
            .unwrap_or_default(),
        reason: "no root link (the joints form a cycle)".into(),
    })?;
    if let Some(second) = roots.next() {
        return Err(ModelError::NotSerial {
            link: second.name.clone(),
            reason: format!("it is not connected to the chain rooted at '{}'", root.name),
        });
    }
    let mut chain = vec![(root, None)];
    let mut current = root.name.as_str();
    while let Some(j) = child_joint.get(current) {
        let link = links.get(j.child.link.as_str()).copied();
        let link = link.ok_or_else(|| ModelError::NotSerial {
            link: j.child.link.clone(),
            reason: "missing".into(),
        })?;
        if chain.len() > robot.links.len() {
            return Err(ModelError::NotSerial {
                link: link.name.clone(),
                reason: "the joints form a cycle".into(),
            });
        }
        chain.push((link, Some(*j)));
        current = &link.name;
    }
    if let Some(lost) = robot
        .links
        .iter()
        .find(|l| !chain.iter().any(|(c, _)| c.name == l.name))
    {
        return Err(ModelError::NotSerial {
            link: lost.name.clone(),
            reason: format!("it is not connected to the chain rooted at '{}'", root.name),
        });
    }
    Ok(chain)
}

/// Unit axis and [lower, upper, effort, velocity] of a revolute joint, validated.
fn revolute_data(joint: &urdf_rs::Joint) -> Result<(Unit<Vector3<f64>>, [f64; 4]), ModelError> {
    let axis = Vector3::from(joint.axis.xyz.0);
    let axis = Unit::try_new(axis, 1e-9)
        .filter(|_| axis.iter().all(|x| x.is_finite()))
        .ok_or_else(|| ModelError::MissingAxis {
            joint: joint.name.clone(),
            reason: format!("axis {axis:?} is zero or not finite"),
        })?;
    let l = &joint.limit;
    let bad = |reason: String| {
        Err(ModelError::MissingLimit {
            joint: joint.name.clone(),
            reason,
        })
    };
    let values = [l.lower, l.upper, l.effort, l.velocity];
    if values.iter().any(|x| !x.is_finite()) {
        return bad(format!(
            "lower/upper/effort/velocity = {values:?} must be finite"
        ));
    }
    if l.lower >= l.upper {
        return bad(format!("lower {} must be < upper {}", l.lower, l.upper));
    }
    if l.effort <= 0.0 || l.velocity <= 0.0 {
        return bad(format!(
            "effort {} and velocity {} must be > 0",
            l.effort, l.velocity
        ));
    }
    if l.lower.abs().max(l.upper.abs()) > MAX_JOINT_RANGE || l.effort > MAX_EFFORT || l.velocity > MAX_VELOCITY {
        return bad(format!(
            "lower/upper {} / {} must be within +-{MAX_JOINT_RANGE} rad, effort {} <= {MAX_EFFORT} Nm, \
             velocity {} <= {MAX_VELOCITY} rad/s",
            l.lower, l.upper, l.effort, l.velocity
        ));
    }
    Ok((axis, values))
}

/// Isometry of a URDF `<origin>` (rpy is roll about x, then pitch about y, then yaw about z, fixed axes).
fn pose(p: &urdf_rs::Pose, owner: &str) -> Result<Isometry3<f64>, ModelError> {
    if p.xyz.iter().chain(p.rpy.iter()).any(|x| !x.is_finite()) {
        return Err(ModelError::BadValue {
            element: format!("{owner}/origin"),
            reason: "not finite".into(),
        });
    }
    if p.xyz.iter().any(|x| x.abs() > MAX_LENGTH) {
        return Err(ModelError::BadValue {
            element: format!("{owner}/origin"),
            reason: format!("xyz {:?} must be within +-{MAX_LENGTH} m", p.xyz.0),
        });
    }
    let rot = UnitQuaternion::from_euler_angles(p.rpy[0], p.rpy[1], p.rpy[2]);
    Ok(Isometry3::from_parts(
        Translation3::new(p.xyz[0], p.xyz[1], p.xyz[2]),
        rot,
    ))
}

/// Mass, centre of mass and inertia about it, all in some body frame.
struct MassPart {
    mass: f64,
    com: Vector3<f64>,
    inertia: Matrix3<f64>,
}

/// A link's inertial expressed in the frame of the body it is fixed to (`body_from_link`).
fn mass_part(
    link: &urdf_rs::Link,
    body_from_link: &Isometry3<f64>,
) -> Result<MassPart, ModelError> {
    let inr = &link.inertial;
    let i = &inr.inertia;
    let local = Matrix3::new(
        i.ixx, i.ixy, i.ixz, i.ixy, i.iyy, i.iyz, i.ixz, i.iyz, i.izz,
    );
    let bad = |reason: &str| ModelError::MissingInertial {
        link: link.name.clone(),
        reason: reason.into(),
    };
    check_inertia(inr.mass.value, &local).map_err(|reason| bad(&reason))?;
    let link_from_inertial = pose(&inr.origin, &format!("{}/inertial", link.name))?;
    let iso = body_from_link * link_from_inertial;
    let r = iso.rotation.to_rotation_matrix();
    Ok(MassPart {
        mass: inr.mass.value,
        com: iso.translation.vector,
        inertia: r.matrix() * local * r.matrix().transpose(),
    })
}

/// Mass and rotational inertia (about the centre of mass) that a rigid body can have: finite, in the
/// physical ranges, and for a body with mass positive-definite with principal moments satisfying the
/// triangle inequality (A + B >= C, as MuJoCo requires); a massless part has no inertia.
fn check_inertia(mass: f64, inertia: &Matrix3<f64>) -> Result<(), String> {
    if !(mass.is_finite() && (0.0..=MAX_MASS).contains(&mass)) {
        return Err(format!("mass {mass:?} must be in [0, {MAX_MASS}] kg"));
    }
    if inertia.iter().any(|x| !(x.is_finite() && x.abs() <= MAX_INERTIA)) {
        return Err(format!("inertia entries must be finite and within +-{MAX_INERTIA} kg m^2"));
    }
    if mass == 0.0 {
        if inertia.iter().any(|x| *x != 0.0) {
            return Err("a massless link must have zero inertia".into());
        }
        return Ok(());
    }
    let mut moments = inertia.symmetric_eigenvalues();
    moments.as_mut_slice().sort_by(f64::total_cmp);
    let (a, b, c) = (moments[0], moments[1], moments[2]);
    if !(a > MIN_PRINCIPAL_INERTIA) {
        return Err(format!(
            "inertia must be positive definite (principal moments {a:.3e}, {b:.3e}, {c:.3e} kg m^2, the least \
             must be > {MIN_PRINCIPAL_INERTIA:e})"
        ));
    }
    // The largest moment against the sum of the other two, with rounding slack for a thin rod (A + B = C).
    if a + b < c * (1.0 - 1e-9) {
        return Err(format!(
            "principal moments {a:.6e}, {b:.6e}, {c:.6e} kg m^2 violate the triangle inequality A + B >= C \
             (no rigid body has them)"
        ));
    }
    Ok(())
}

/// The rigid body of several parts fixed together (parallel-axis theorem).
fn combine(parts: &[MassPart]) -> Body {
    let mass: f64 = parts.iter().map(|p| p.mass).sum();
    let com = if mass > 0.0 {
        parts.iter().map(|p| p.com * p.mass).sum::<Vector3<f64>>() / mass
    } else {
        Vector3::zeros()
    };
    let inertia = parts
        .iter()
        .map(|p| {
            let d = p.com - com;
            p.inertia + (Matrix3::identity() * d.norm_squared() - d * d.transpose()) * p.mass
        })
        .sum();
    Body { mass, com, inertia }
}

/// The capsules, in chain order: one `<collision>` capsule (URDF: along the origin's z, centred) on each
/// child of a revolute joint and one on the links fixed after the last joint (the hand), none elsewhere
/// (docs/model.md). The barriers and MuJoCo's ground truth both use exactly these; any other collision
/// geometry would touch the head in MuJoCo where the controller sees nothing, so it is an error.
fn capsules(
    chain: &[(&urdf_rs::Link, Option<&urdf_rs::Joint>)],
) -> Result<Vec<Capsule>, ModelError> {
    let is_revolute = |j: &Option<&urdf_rs::Joint>| j.is_some_and(|j| j.joint_type == urdf_rs::JointType::Revolute);
    let first_joint = chain.iter().position(|(_, j)| is_revolute(j)).unwrap_or(chain.len());
    let last_joint = chain.iter().rposition(|(_, j)| is_revolute(j)).unwrap_or(0);
    let convention = |link: &str, reason: String| ModelError::Capsules { link: link.to_string(), reason };
    let mut out = Vec::new();
    let mut hand: Option<&str> = None;
    for (frame, (link, joint)) in chain.iter().enumerate() {
        let mut count = 0;
        for c in &link.collision {
            let owner = format!("{}/collision", link.name);
            let urdf_rs::Geometry::Capsule { radius, length } = c.geometry else {
                return Err(convention(
                    &link.name,
                    "has a <collision> that is not a <capsule> (only capsules are supported: the controller \
                     and the ground truth see capsules only)"
                        .into(),
                ));
            };
            if !((MIN_CAPSULE_RADIUS..=MAX_LENGTH).contains(&radius) && (0.0..=MAX_LENGTH).contains(&length)) {
                return Err(ModelError::BadValue {
                    element: owner,
                    reason: format!(
                        "capsule radius {radius:?} must be in [{MIN_CAPSULE_RADIUS:e}, {MAX_LENGTH}] and length \
                         {length:?} in [0, {MAX_LENGTH}] m"
                    ),
                });
            }
            let iso = pose(&c.origin, &owner)?;
            let end = |s: f64| (iso * Point3::new(0.0, 0.0, s * length / 2.0)).coords;
            out.push(Capsule {
                frame,
                a: end(-1.0),
                b: end(1.0),
                radius,
                name: c.name.clone().unwrap_or_else(|| link.name.clone()),
            });
            count += 1;
        }
        if frame < first_joint && count > 0 {
            return Err(convention(&link.name, "never moves, so a barrier on it could not act; remove its capsule".into()));
        }
        if is_revolute(joint) && count != 1 {
            let reason = if count == 0 {
                "is moved by a joint but has no <collision> capsule (it would move unprotected)".to_string()
            } else {
                format!("has {count} capsules; a moving link needs exactly one")
            };
            return Err(convention(&link.name, reason));
        }
        if !is_revolute(joint) && frame > first_joint && frame < last_joint && count > 0 {
            return Err(convention(&link.name, "is fixed between two joints; put its capsule on the moving link it is fixed to".into()));
        }
        if frame > last_joint && count > 0 {
            if let Some(first) = hand {
                return Err(convention(&link.name, format!("the hand (the links after the last joint) already has a capsule on '{first}'")));
            }
            hand = Some(&link.name);
        }
    }
    if hand.is_none() {
        let after: Vec<&str> = chain.iter().skip(last_joint + 1).map(|(l, _)| l.name.as_str()).collect();
        let link = after.first().copied().unwrap_or("");
        return Err(convention(
            link,
            format!("no capsule on the hand (one of the links after the last joint: {})", after.join(", ")),
        ));
    }
    Ok(out)
}
