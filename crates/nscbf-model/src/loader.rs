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

pub(crate) fn load(xml_text: &str, tip: &str) -> Result<RobotModel, ModelError> {
    let elements = xml::scan(xml_text).map_err(|message| ModelError::Parse { message })?;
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
            if is_revolute && part.mass <= 0.0 {
                let reason = format!("mass {} must be > 0", part.mass);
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

/// Checks on the raw elements (presence, which urdf-rs hides behind defaults). Returns the names of the
/// links that carry an `<inertial>`.
fn check_raw<'a>(els: &[Element<'a>]) -> Result<HashSet<&'a str>, ModelError> {
    let root = els
        .iter()
        .position(|e| e.parent.is_none() && e.name == "robot");
    let root = root.ok_or_else(|| ModelError::Parse {
        message: "no <robot> root element".into(),
    })?;
    let child = |parent: usize, name: &str| {
        els.iter()
            .enumerate()
            .find(|(_, e)| e.parent == Some(parent) && e.name == name)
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
    if !inr.mass.value.is_finite() || inr.mass.value < 0.0 || local.iter().any(|x| !x.is_finite()) {
        return Err(bad("mass and inertia must be finite, mass >= 0"));
    }
    let link_from_inertial = pose(&inr.origin, &format!("{}/inertial", link.name))?;
    let iso = body_from_link * link_from_inertial;
    let r = iso.rotation.to_rotation_matrix();
    Ok(MassPart {
        mass: inr.mass.value,
        com: iso.translation.vector,
        inertia: r.matrix() * local * r.matrix().transpose(),
    })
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

/// One capsule per `<collision>` whose geometry is `<capsule>` (URDF: along the origin's z, centred).
fn capsules(
    chain: &[(&urdf_rs::Link, Option<&urdf_rs::Joint>)],
) -> Result<Vec<Capsule>, ModelError> {
    let mut out = Vec::new();
    for (frame, (link, _)) in chain.iter().enumerate() {
        for c in &link.collision {
            if let urdf_rs::Geometry::Capsule { radius, length } = c.geometry {
                let owner = format!("{}/collision", link.name);
                if !(radius.is_finite() && radius > 0.0 && length.is_finite() && length >= 0.0) {
                    return Err(ModelError::BadValue {
                        element: owner,
                        reason: format!(
                            "capsule radius {radius} must be > 0 and length {length} >= 0"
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
            }
        }
    }
    Ok(out)
}
