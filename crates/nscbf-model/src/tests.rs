//! Unit tests: finite differences, structural properties of M and C, and one test per loader error.

use nalgebra::{Vector3, Vector6};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::*;

const URDF: &str = include_str!("../../../models/panda.urdf");

fn panda() -> RobotModel {
    match RobotModel::from_urdf_str(URDF, "panda_hand_tcp") {
        Ok(m) => m,
        Err(e) => panic!("models/panda.urdf must load: {e}"),
    }
}

/// Random states uniform in the joint limits, qd up to qd_max.
fn states(model: &RobotModel, n: usize) -> Vec<(Vec7, Vec7)> {
    let mut rng = StdRng::seed_from_u64(7);
    (0..n)
        .map(|_| {
            let q = Vec7::from_fn(|i, _| rng.random_range(model.q_min()[i]..model.q_max()[i]));
            let qd = Vec7::from_fn(|i, _| rng.random_range(-1.0..1.0) * model.qd_max()[i]);
            (q, qd)
        })
        .collect()
}

fn max_abs<const R: usize, const C: usize>(m: &SMatrix<f64, R, C>) -> f64 {
    m.amax()
}

#[test]
fn loads_the_panda() {
    let m = panda();
    let frames: Vec<_> = m.frame_names().iter().map(String::as_str).collect();
    let mut expected: Vec<String> = (0..9).map(|i| format!("panda_link{i}")).collect();
    expected.extend(["panda_hand".into(), "panda_hand_tcp".into()]);
    assert_eq!(frames, expected);
    assert_eq!(m.joint_names().len(), NV);
    assert_eq!(m.tip_frame(), 10);
    assert!(
        (m.q_mid() - Vec7::from_column_slice(&[0.0, 0.0, 0.0, -(3.0718 + 0.0698) / 2.0, 0.0, (3.7525 - 0.0175) / 2.0, 0.0])).amax()
            < 1e-12
    );
    assert_eq!(m.tau_max()[4], 12.0);
    assert_eq!(m.qd_max()[6], 2.61);
    assert_eq!(m.capsules().len(), 8);
    // Link7's body carries the hand: total moving mass is the sum of the table's masses.
    let total: f64 = m.bodies.iter().map(|b| b.mass).sum();
    assert!(
        (total
            - (4.970684 + 0.646926 + 3.228604 + 3.587895 + 1.225946 + 1.666555 + 0.735522 + 0.73))
            .abs()
            < 1e-12
    );
    // The link5 capsule is the slanted one: its ends come back as written.
    let c5 = &m.capsules()[4];
    assert_eq!(m.frame_names()[c5.frame], "panda_link5");
    assert!((c5.a - Vector3::new(0.0, 0.064, 0.003)).norm() < 1e-12);
    assert!((c5.b - Vector3::new(0.0, 0.01, -0.243)).norm() < 1e-12);
}

#[test]
fn forward_kinematics_at_zero_matches_the_datasheet_geometry() {
    let m = panda();
    let mut d = RobotData::new(&m);
    m.update_kinematics(&mut d, &Vec7::zeros());
    let p = |name: &str| {
        d.frame_poses[m.frame_index(name).unwrap_or(usize::MAX).min(10)]
            .translation
            .vector
    };
    // Flange at q = 0: x = a4 - a5 + a7 (0.088), z = d1 + d3 + d5 - d_flange.
    assert!(
        (p("panda_link8") - Vector3::new(0.088, 0.0, 0.333 + 0.316 + 0.384 - 0.107)).norm() < 1e-12
    );
    assert!(
        (p("panda_hand_tcp") - Vector3::new(0.088, 0.0, 0.333 + 0.316 + 0.384 - 0.107 - 0.1034))
            .norm()
            < 1e-12
    );
}

#[test]
fn jacobians_match_finite_differences_of_forward_kinematics() {
    let m = panda();
    let (mut d, mut dp, mut dm) = (RobotData::new(&m), RobotData::new(&m), RobotData::new(&m));
    let h = 1e-6;
    for (q, _) in states(&m, 50) {
        m.update_kinematics(&mut d, &q);
        for frame in 0..m.frame_names().len() {
            let mut jac = Mat6x7::zeros();
            m.frame_jacobian(&d, frame, &mut jac);
            // A point fixed on the frame, away from its origin.
            let offset = Vector3::new(0.05, -0.03, 0.08);
            let p_world = d.frame_poses[frame] * nalgebra::Point3::from(offset);
            let mut pj = Mat3x7::zeros();
            m.point_jacobian(&d, frame, &p_world.coords, &mut pj);
            for j in 0..NV {
                let mut e = Vec7::zeros();
                e[j] = h;
                m.update_kinematics(&mut dp, &(q + e));
                m.update_kinematics(&mut dm, &(q - e));
                let (tp, tm) = (dp.frame_poses[frame], dm.frame_poses[frame]);
                let v = (tp.translation.vector - tm.translation.vector) / (2.0 * h);
                // Angular velocity from the rotation difference: log(R+ R-^T) / 2h.
                let w = (tp.rotation * tm.rotation.inverse()).scaled_axis() / (2.0 * h);
                let fd = Vector6::new(v.x, v.y, v.z, w.x, w.y, w.z);
                assert!(
                    (jac.column(j) - fd).amax() < 1e-8,
                    "frame {frame} joint {j}: {} vs {fd}",
                    jac.column(j)
                );
                let vp = ((tp * nalgebra::Point3::from(offset))
                    - (tm * nalgebra::Point3::from(offset)))
                    / (2.0 * h);
                assert!((pj.column(j) - vp).amax() < 1e-8);
            }
        }
        assert_eq!(d.jacobian, {
            let mut jac = Mat6x7::zeros();
            m.frame_jacobian(&d, m.tip_frame(), &mut jac);
            jac
        });
    }
}

#[test]
fn body_motions_and_inverse_inertia_jacobians_equal_the_point_jacobians_products() {
    // Against the point Jacobian J_p of a point fixed on each frame: J_p w = point_motion(V_b(w), p) and
    // M^-1 J_p^T n = K_b [p x n; n], for random w and n (the safety rows' per-body shortcut).
    let m = panda();
    let mut d = RobotData::new(&m);
    let mut rng = StdRng::seed_from_u64(11);
    let mut k = [Mat7x6::zeros(); NV];
    for (q, qd) in states(&m, 50) {
        m.update(&mut d, &q, &qd);
        let mass_inv = d.mass.cholesky().map(|c| c.inverse()).unwrap_or_else(Mat7::zeros);
        let w = Vec7::from_fn(|_, _| rng.random_range(-2.0..2.0));
        let motions = m.body_motions(&d, &w);
        m.body_inverse_inertia_jacobians(&d, &mass_inv, &mut k);
        for frame in 0..m.frame_names().len() {
            let p = d.frame_poses[frame] * nalgebra::Point3::new(0.05, -0.03, 0.08);
            let n = Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            let mut pj = Mat3x7::zeros();
            m.point_jacobian(&d, frame, &p.coords, &mut pj);
            let (v, a) = match m.frame_body(frame) {
                Some(b) => (point_motion(&motions[b], &p.coords), k[b] * point_force(&p.coords, &n)),
                None => (Vector3::zeros(), Vec7::zeros()),
            };
            let (v_ref, a_ref) = (pj * w, mass_inv * (pj.transpose() * n));
            assert!((v - v_ref).amax() < 1e-12 * (1.0 + v_ref.amax()), "frame {frame}: {v} vs {v_ref}");
            assert!((a - a_ref).amax() < 1e-12 * (1.0 + a_ref.amax()), "frame {frame}: {a} vs {a_ref}");
        }
    }
}

#[test]
fn jdot_qd_matches_finite_differences_of_the_jacobian() {
    let m = panda();
    let (mut d, mut dp, mut dm) = (RobotData::new(&m), RobotData::new(&m), RobotData::new(&m));
    let h = 1e-6;
    for (q, qd) in states(&m, 100) {
        m.update(&mut d, &q, &qd);
        m.update_kinematics(&mut dp, &(q + qd * h));
        m.update_kinematics(&mut dm, &(q - qd * h));
        let fd = (dp.jacobian - dm.jacobian) / (2.0 * h) * qd;
        assert!(
            (d.jdot_qd - fd).amax() < 1e-6 * (1.0 + fd.amax()),
            "{} vs {fd}",
            d.jdot_qd
        );
        // A world point held fixed on link5: J(q(t)) for the point that moves with the link.
        let frame = 5;
        let offset = nalgebra::Point3::new(0.02, 0.1, -0.2);
        let (mut jp, mut jm) = (Mat3x7::zeros(), Mat3x7::zeros());
        m.point_jacobian(
            &dp,
            frame,
            &(dp.frame_poses[frame] * offset).coords,
            &mut jp,
        );
        m.point_jacobian(
            &dm,
            frame,
            &(dm.frame_poses[frame] * offset).coords,
            &mut jm,
        );
        let fd = (jp - jm) / (2.0 * h) * qd;
        let ours = m.point_jdot_qd(&d, frame, &(d.frame_poses[frame] * offset).coords);
        assert!(
            (ours - fd).amax() < 1e-6 * (1.0 + fd.amax()),
            "{ours} vs {fd}"
        );
    }
}

#[test]
fn mass_matrix_is_symmetric_positive_definite_and_equals_the_jacobian_sum() {
    let m = panda();
    let mut d = RobotData::new(&m);
    for (q, _) in states(&m, 200) {
        m.update(&mut d, &q, &Vec7::zeros());
        assert!(max_abs(&(d.mass - d.mass.transpose())) < 1e-12);
        assert!(d.mass.cholesky().is_some());
        // Independent construction: M = sum_b m Jc^T Jc + Jw^T Ic Jw over the bodies' centres of mass.
        let mut expected = Mat7::zeros();
        for (j, body) in m.bodies.iter().enumerate() {
            let frame = m.joint_frame[j];
            let pose = d.frame_poses[frame];
            let c = pose * nalgebra::Point3::from(body.com);
            let mut jc = Mat3x7::zeros();
            m.point_jacobian(&d, frame, &c.coords, &mut jc);
            let mut jf = Mat6x7::zeros();
            m.frame_jacobian(&d, frame, &mut jf);
            let jw = jf.fixed_rows::<3>(3).into_owned();
            let r = pose.rotation.to_rotation_matrix();
            let ic = r.matrix() * body.inertia * r.matrix().transpose();
            expected += jc.transpose() * jc * body.mass + jw.transpose() * ic * jw;
        }
        assert!(max_abs(&(d.mass - expected)) < 1e-12 * (1.0 + max_abs(&expected)));
    }
}

#[test]
fn coriolis_is_consistent_with_rnea_and_skew_symmetric() {
    let m = panda();
    let (mut d, mut dp, mut dm, mut scratch) = (
        RobotData::new(&m),
        RobotData::new(&m),
        RobotData::new(&m),
        RobotData::new(&m),
    );
    let h = 1e-6;
    let mut rng = StdRng::seed_from_u64(11);
    for (q, qd) in states(&m, 200) {
        m.update(&mut d, &q, &qd);
        let g = m.inverse_dynamics(&mut scratch, &q, &Vec7::zeros(), &Vec7::zeros());
        assert!((d.gravity - g).amax() < 1e-12 * (1.0 + g.amax()));
        let bias = m.inverse_dynamics(&mut scratch, &q, &qd, &Vec7::zeros()) - g;
        assert!((d.coriolis * qd - bias).amax() < 1e-10 * (1.0 + bias.amax()));
        assert!((d.coriolis_qd - bias).amax() < 1e-10 * (1.0 + bias.amax()));
        // RNEA with qdd recovers M column by column.
        let e3 = Vec7::from_fn(|i, _| if i == 3 { 1.0 } else { 0.0 });
        let col = m.inverse_dynamics(&mut scratch, &q, &Vec7::zeros(), &e3) - g;
        assert!((col - d.mass.column(3)).amax() < 1e-12);
        // dM/dt by central differences along qd.
        m.update(&mut dp, &(q + qd * h), &qd);
        m.update(&mut dm, &(q - qd * h), &qd);
        let mdot = (dp.mass - dm.mass) / (2.0 * h);
        let n = mdot - d.coriolis * 2.0;
        assert!(
            max_abs(&(n + n.transpose())) < 1e-6 * (1.0 + max_abs(&mdot)),
            "dM/dt - 2C not skew"
        );
        assert!(
            (qd.transpose() * n * qd)[(0, 0)].abs()
                < 1e-6 * (1.0 + max_abs(&mdot)) * qd.norm_squared()
        );
        // Christoffel form: C(q, v) w = C(q, w) v for any v, w.
        let w = Vec7::from_fn(|_, _| rng.random_range(-1.0..1.0));
        m.update(&mut scratch, &q, &w);
        let (cvw, cwv) = (d.coriolis * w, scratch.coriolis * qd);
        assert!((cvw - cwv).amax() < 1e-11 * (1.0 + cvw.amax()));
    }
}

#[test]
fn update_is_deterministic_and_finite() {
    let m = panda();
    let (mut a, mut b) = (RobotData::new(&m), RobotData::new(&m));
    for (q, qd) in states(&m, 20) {
        m.update(&mut a, &q, &qd);
        m.update(&mut b, &(q * 0.5), &qd);
        m.update(&mut b, &q, &qd);
        assert_eq!(a.mass, b.mass);
        assert_eq!(a.coriolis, b.coriolis);
        assert!(a
            .mass
            .iter()
            .chain(a.coriolis.iter())
            .chain(a.gravity.iter())
            .all(|x| x.is_finite()));
    }
}

/// The Panda URDF with `from` replaced by `to` (which must occur).
fn edited(from: &str, to: &str) -> String {
    assert!(URDF.contains(from), "test edit target missing: {from}");
    URDF.replacen(from, to, 1)
}

fn load_err(xml: &str, tip: &str) -> String {
    match RobotModel::from_urdf_str(xml, tip) {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

/// The text of the `<tag name="name"..>` element, up to its closing tag.
fn element_block(tag: &str, name: &str) -> &'static str {
    let start = URDF.find(&format!("<{tag} name=\"{name}\"")).unwrap_or(0);
    let close = format!("</{tag}>");
    let len = URDF[start..].find(&close).unwrap_or(0) + close.len();
    &URDF[start..start + len]
}

/// The `<joint name=..>` element text of `joint`.
fn joint_block(joint: &str) -> &'static str {
    element_block("joint", joint)
}

#[test]
fn error_missing_inertial_names_the_link() {
    let start = URDF.find("<link name=\"panda_link4\">").unwrap_or(0);
    let i0 = start + URDF[start..].find("<inertial>").unwrap_or(0);
    let i1 = i0 + URDF[i0..].find("</inertial>").unwrap_or(0) + "</inertial>".len();
    let xml = format!("{}{}", &URDF[..i0], &URDF[i1..]);
    let e = load_err(&xml, "panda_link8");
    assert!(e.contains("'panda_link4'") && e.contains("inertial"), "{e}");
}

#[test]
fn error_zero_mass_on_a_moving_link_names_the_link() {
    let e = load_err(
        &edited("<mass value=\"1.225946\"/>", "<mass value=\"0\"/>"),
        "panda_link8",
    );
    assert!(e.contains("'panda_link5'") && e.contains("mass"), "{e}");
}

#[test]
fn error_missing_limit_names_the_joint() {
    let block = joint_block("panda_joint3");
    let limit0 = block.find("<limit").unwrap_or(0);
    let limit1 = limit0 + block[limit0..].find("/>").unwrap_or(0) + 2;
    let without = format!("{}{}", &block[..limit0], &block[limit1..]);
    let e = load_err(&edited(block, &without), "panda_link8");
    assert!(
        e.contains("'panda_joint3'") && e.contains("no <limit>"),
        "{e}"
    );
    // An incomplete limit (urdf-rs would fill in zeros).
    let e = load_err(
        &edited(block, &block.replace(" effort=\"87\"", "")),
        "panda_link8",
    );
    assert!(e.contains("'panda_joint3'") && e.contains("effort"), "{e}");
    // lower >= upper.
    let e = load_err(
        &edited(block, &block.replace("lower=\"-2.8973\"", "lower=\"3\"")),
        "panda_link8",
    );
    assert!(e.contains("'panda_joint3'") && e.contains("lower"), "{e}");
}

#[test]
fn error_missing_or_zero_axis_names_the_joint() {
    let block = joint_block("panda_joint6");
    let e = load_err(
        &edited(block, &block.replace("<axis xyz=\"0 0 1\"/>", "")),
        "panda_link8",
    );
    assert!(e.contains("'panda_joint6'") && e.contains("axis"), "{e}");
    let e = load_err(
        &edited(
            block,
            &block.replace("<axis xyz=\"0 0 1\"/>", "<axis xyz=\"0 0 0\"/>"),
        ),
        "panda_link8",
    );
    assert!(e.contains("'panda_joint6'") && e.contains("zero"), "{e}");
}

#[test]
fn error_duplicate_names() {
    let e = load_err(
        &edited(
            "<link name=\"panda_hand_tcp\">",
            "<link name=\"panda_link2\">",
        ),
        "panda_link8",
    );
    assert!(e.contains("'panda_link2'") && e.contains("two link"), "{e}");
    let e = load_err(
        &edited(
            "<joint name=\"panda_joint5\"",
            "<joint name=\"panda_joint4\"",
        ),
        "panda_link8",
    );
    assert!(
        e.contains("'panda_joint4'") && e.contains("two joint"),
        "{e}"
    );
}

#[test]
fn error_unknown_tip_lists_the_frames() {
    let e = load_err(URDF, "panda_flange");
    assert!(
        e.contains("'panda_flange'") && e.contains("panda_hand_tcp"),
        "{e}"
    );
}

#[test]
fn error_branching_or_disconnected_chain_names_the_link() {
    // A second child joint on link8.
    let extra = "<link name=\"camera\"/><joint name=\"cam_joint\" type=\"fixed\"><parent link=\"panda_link8\"/>\
                 <child link=\"camera\"/></joint></robot>";
    let e = load_err(&edited("</robot>", extra), "panda_link8");
    assert!(e.contains("'panda_link8'") && e.contains("branches"), "{e}");
    // A link that no joint connects.
    let e = load_err(
        &edited("</robot>", "<link name=\"floating_box\"/></robot>"),
        "panda_link8",
    );
    assert!(
        e.contains("'floating_box'") && e.contains("not connected"),
        "{e}"
    );
    // A joint to a link that does not exist.
    let e = load_err(
        &edited(
            "<child link=\"panda_hand_tcp\"/>",
            "<child link=\"panda_tcp\"/>",
        ),
        "panda_link8",
    );
    assert!(e.contains("'panda_tcp'"), "{e}");
}

#[test]
fn error_wrong_dof_and_unsupported_types() {
    let block = joint_block("panda_joint7");
    let fixed = block.replace("type=\"revolute\"", "type=\"fixed\"");
    let e = load_err(&edited(block, &fixed), "panda_link8");
    assert!(e.contains("found 6"), "{e}");
    for kind in ["prismatic", "continuous", "floating", "planar"] {
        let e = load_err(
            &edited(
                block,
                &block.replace("type=\"revolute\"", &format!("type=\"{kind}\"")),
            ),
            "panda_link8",
        );
        assert!(e.contains("'panda_joint7'") && e.contains(kind), "{e}");
    }
}

#[test]
fn error_from_a_file_names_the_file() {
    let dir = std::env::temp_dir().join(format!("nscbf-model-test-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    let path = dir.join("bad.urdf");
    let _ = std::fs::write(&path, edited("<axis xyz=\"0 0 1\"/>", ""));
    match RobotModel::from_urdf_file(&path, "panda_link8") {
        Ok(_) => panic!("expected an error"),
        Err(e) => {
            let e = e.to_string();
            assert!(
                e.contains("bad.urdf") && e.contains("'panda_joint1'"),
                "{e}"
            );
        }
    }
    let missing = dir.join("missing.urdf");
    let e = RobotModel::from_urdf_file(&missing, "panda_link8")
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(e.contains("missing.urdf"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn error_malformed_xml_is_a_parse_error() {
    let e = load_err(&URDF.replacen("</robot>", "", 1), "panda_link8");
    assert!(e.contains("not a valid URDF"), "{e}");
}

#[test]
fn error_a_number_that_is_not_one_names_the_link_or_joint() {
    let e = load_err(&edited("<mass value=\"3.228604\"/>", "<mass value=\"heavy\"/>"), "panda_link8");
    assert!(e.contains("link 'panda_link3'") && e.contains("<inertial><mass>") && e.contains("heavy"), "{e}");
    let e = load_err(&edited("effort=\"87\"", "effort=\"1e999\""), "panda_link8");
    assert!(e.contains("joint 'panda_joint1'") && e.contains("effort") && e.contains("finite"), "{e}");
    let e = load_err(&edited("<axis xyz=\"0 0 1\"/>", "<axis xyz=\"0 1\"/>"), "panda_link8");
    assert!(e.contains("joint 'panda_joint1' <axis> xyz") && e.contains("3 finite numbers"), "{e}");
}

#[test]
fn error_inertia_not_positive_definite_or_impossible_names_the_link() {
    let link3 = "ixx=\"0.037242\" ixy=\"-0.004761\" ixz=\"-0.011396\" iyy=\"0.036155\" iyz=\"-0.012805\" izz=\"0.01083\"";
    let e = load_err(&edited(link3, "ixx=\"0.01\" ixy=\"0\" ixz=\"0\" iyy=\"-0.01\" iyz=\"0\" izz=\"0.01\""), "panda_link8");
    assert!(e.contains("'panda_link3'") && e.contains("positive definite"), "{e}");
    // Principal moments 0.01, 0.01, 0.03: 0.01 + 0.01 < 0.03, no rigid body has them.
    let e = load_err(&edited(link3, "ixx=\"0.01\" ixy=\"0\" ixz=\"0\" iyy=\"0.01\" iyz=\"0\" izz=\"0.03\""), "panda_link8");
    assert!(e.contains("'panda_link3'") && e.contains("triangle inequality"), "{e}");
    // A thin rod (A + B = C exactly) is a rigid body.
    let rod = edited(link3, "ixx=\"0.01\" ixy=\"0\" ixz=\"0\" iyy=\"0.01\" iyz=\"0\" izz=\"0.02\"");
    assert!(RobotModel::from_urdf_str(&rod, "panda_link8").is_ok());
    let e = load_err(&edited("<mass value=\"3.228604\"/>", "<mass value=\"5e-324\"/>"), "panda_link8");
    assert!(e.contains("'panda_link3'") && e.contains("mass"), "{e}");
    let e = load_err(&edited("<mass value=\"3.228604\"/>", "<mass value=\"1e300\"/>"), "panda_link8");
    assert!(e.contains("'panda_link3'") && e.contains("mass"), "{e}");
}

/// The `<collision>...</collision>` element of `link`.
fn collision_block(link: &str) -> &'static str {
    element_block("collision", &format!("{link}_capsule"))
}

#[test]
fn error_capsules_not_one_per_moving_link_and_the_hand_names_the_link() {
    let c4 = collision_block("panda_link4");
    let e = load_err(&edited(c4, ""), "panda_link8");
    assert!(e.contains("link 'panda_link4'") && e.contains("no <collision> capsule"), "{e}");
    // two on link4 (link5's moved there): link4 is named first
    let c5 = collision_block("panda_link5");
    let e = load_err(&edited(c5, "").replacen(c4, &format!("{c4}{c5}"), 1), "panda_link8");
    assert!(e.contains("link 'panda_link4'") && e.contains("2 capsules"), "{e}");
    let e = load_err(&edited(collision_block("panda_hand"), ""), "panda_link8");
    assert!(e.contains("no capsule on the hand") && e.contains("panda_link8, panda_hand, panda_hand_tcp"), "{e}");
    let hand = collision_block("panda_hand");
    let on_tcp = edited("<link name=\"panda_hand_tcp\">", &format!("<link name=\"panda_hand_tcp\">{hand}"));
    let e = load_err(&on_tcp, "panda_link8");
    assert!(e.contains("link 'panda_hand_tcp'") && e.contains("already has a capsule on 'panda_hand'"), "{e}");
    let on_base = edited("<link name=\"panda_link0\">", &format!("<link name=\"panda_link0\">{hand}"));
    let e = load_err(&on_base, "panda_link8");
    assert!(e.contains("link 'panda_link0'") && e.contains("never moves"), "{e}");
    let mesh = c4.replace(
        "<capsule radius=\"0.072\" length=\"0.123685083983478\"/>",
        "<mesh filename=\"link4.stl\"/>",
    );
    let e = load_err(&edited(c4, &mesh), "panda_link8");
    assert!(e.contains("link 'panda_link4'") && e.contains("not a <capsule>"), "{e}");
}

#[test]
fn error_a_tip_moved_by_fewer_than_six_joints_is_singular_everywhere() {
    for (tip, joints) in [("panda_link0", 0), ("panda_link1", 1), ("panda_link5", 5)] {
        let e = load_err(URDF, tip);
        assert!(e.contains(&format!("tip frame '{tip}' is moved by {joints} joint")) && e.contains("singular"), "{e}");
    }
    assert!(RobotModel::from_urdf_str(URDF, "panda_link6").is_ok());
}

#[test]
fn hostile_files_are_refused_before_urdf_rs_parses_them() {
    // 200,000 nested elements inside a link: urdf-rs's recursive parser would overflow the stack.
    let deep = edited(
        "<link name=\"panda_link8\">",
        &format!("<link name=\"panda_link8\">{}{}", "<x>".repeat(200_000), "</x>".repeat(200_000)),
    );
    let e = load_err(&deep, "panda_link8");
    assert!(e.contains("not a valid URDF") && e.contains("nested deeper than 64"), "{e}");
    let huge = format!("{URDF}<!--{}-->", " ".repeat(loader::MAX_URDF_BYTES));
    let e = load_err(&huge, "panda_link8");
    assert!(e.contains("more than the 16777216 accepted"), "{e}");
}
