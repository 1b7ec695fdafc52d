//! Spatial (6D) algebra in world coordinates, Featherstone's conventions with the angular part first:
//! a motion vector is `[omega; v_O]` (v_O: velocity of the body point at the world origin), a force is
//! `[moment about the origin; force]`.

use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};

/// The angular (upper) part of a spatial vector.
pub(crate) fn ang(v: &Vector6<f64>) -> Vector3<f64> {
    v.fixed_rows::<3>(0).into_owned()
}

/// The linear (lower) part of a spatial vector.
pub(crate) fn lin(v: &Vector6<f64>) -> Vector3<f64> {
    v.fixed_rows::<3>(3).into_owned()
}

/// `[a; b]`.
pub(crate) fn join(a: &Vector3<f64>, b: &Vector3<f64>) -> Vector6<f64> {
    Vector6::new(a.x, a.y, a.z, b.x, b.y, b.z)
}

/// Motion cross product `v x m = [w x m_w; u x m_w + w x m_u]`.
pub(crate) fn cross_motion(v: &Vector6<f64>, m: &Vector6<f64>) -> Vector6<f64> {
    let (w, u, mw, mu) = (ang(v), lin(v), ang(m), lin(m));
    join(&w.cross(&mw), &(u.cross(&mw) + w.cross(&mu)))
}

/// Force cross product `v x* f = [w x f_n + u x f_l; w x f_l]`.
pub(crate) fn cross_force(v: &Vector6<f64>, f: &Vector6<f64>) -> Vector6<f64> {
    let (w, u, n, l) = (ang(v), lin(v), ang(f), lin(f));
    join(&(w.cross(&n) + u.cross(&l)), &w.cross(&l))
}

/// Blocks `[[a, b], [c, d]]`.
fn blocks(a: &Matrix3<f64>, b: &Matrix3<f64>, c: &Matrix3<f64>, d: &Matrix3<f64>) -> Matrix6<f64> {
    let mut m = Matrix6::zeros();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(a);
    m.fixed_view_mut::<3, 3>(0, 3).copy_from(b);
    m.fixed_view_mut::<3, 3>(3, 0).copy_from(c);
    m.fixed_view_mut::<3, 3>(3, 3).copy_from(d);
    m
}

/// The matrix of `f -> v x* f`: `[[wx, ux], [0, wx]]`.
pub(crate) fn cross_force_matrix(v: &Vector6<f64>) -> Matrix6<f64> {
    let (w, u) = (ang(v).cross_matrix(), lin(v).cross_matrix());
    blocks(&w, &u, &Matrix3::zeros(), &w)
}

/// The matrix of `m -> v x m`: `[[wx, 0], [ux, wx]]` (-cross_force_matrix(v)^T, which the dynamics use).
#[cfg(test)]
pub(crate) fn cross_motion_matrix(v: &Vector6<f64>) -> Matrix6<f64> {
    let (w, u) = (ang(v).cross_matrix(), lin(v).cross_matrix());
    blocks(&w, &Matrix3::zeros(), &u, &w)
}

/// The matrix of `y -> y x* f` for a fixed force `f = [n; l]`: `[[-nx, -lx], [-lx, 0]]`.
pub(crate) fn force_cross_bar_matrix(f: &Vector6<f64>) -> Matrix6<f64> {
    let (n, l) = (ang(f).cross_matrix(), lin(f).cross_matrix());
    blocks(&-n, &-l, &-l, &Matrix3::zeros())
}

/// Spatial inertia about the world origin of a body with mass `m`, centre of mass `c` and rotational
/// inertia `ic` about `c` (world axes): `[[Ic - m cx cx, m cx], [-m cx, m 1]]`.
pub(crate) fn inertia(m: f64, c: &Vector3<f64>, ic: &Matrix3<f64>) -> Matrix6<f64> {
    let cx = c.cross_matrix();
    blocks(
        &(ic - cx * cx * m),
        &(cx * m),
        &(cx * -m),
        &(Matrix3::identity() * m),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matrices_match_the_cross_products() {
        let v = Vector6::new(0.3, -1.2, 0.7, 2.0, 0.1, -0.4);
        let m = Vector6::new(-0.5, 0.25, 1.5, 0.9, -2.2, 0.6);
        assert!((cross_motion_matrix(&v) * m - cross_motion(&v, &m)).norm() < 1e-14);
        assert!((cross_force_matrix(&v) * m - cross_force(&v, &m)).norm() < 1e-14);
        assert!((force_cross_bar_matrix(&m) * v - cross_force(&v, &m)).norm() < 1e-14);
        // x* is the negative transpose of x.
        assert!((cross_force_matrix(&v) + cross_motion_matrix(&v).transpose()).norm() < 1e-14);
    }

    #[test]
    fn inertia_gives_the_kinetic_energy_of_a_point_mass() {
        let (m, c) = (2.5, Vector3::new(0.3, -0.2, 0.5));
        let v = Vector6::new(0.4, -0.1, 0.9, 0.2, 0.3, -0.7);
        let vc = lin(&v) + ang(&v).cross(&c);
        let e = 0.5 * v.dot(&(inertia(m, &c, &Matrix3::zeros()) * v));
        assert!((e - 0.5 * m * vc.norm_squared()).abs() < 1e-14);
    }
}
