//! alpha of the Lyapunov cross term (18), chosen each tick as a fraction of the bound (19).

/// Panda bound k_C of (20) on the null-space Coriolis term, |C_N(q, Z^T w2) w3| <= k_C |w2| |w3|
/// with C_N = Z (C Z^T + M dZ^T/dt) (docs/safety.md). Estimated offline by
/// `cargo run -p nscbf-control --release --example estimate_k_c`: 200,000 uniform random q within the
/// joint limits, of which 136,711 have sigma_min(J) >= 0.05 (the full-rank domain); their largest
/// |C_N(q, Z^T)| is 0.4173 (kg m^2/rad), times the safety factor 1.5 = 0.626. Default of the `k_c` setting.
pub const PANDA_K_C: f64 = 0.626;

/// alpha = fraction * min(sqrt(k / lambda), 2 k / d, d / (2 (lambda + k_C |Z dq|))), lambda = M_N |Z|^2
/// the only nonzero eigenvalue of Z^T M_N Z (r = 1). `k`, `d`: the stiffness and damping in force, i.e.
/// those applied at the previous tick (the current ones are the QP's output, which needs alpha).
/// Returns 0 (the cross term switched off, still a valid Lyapunov candidate) whenever the bound is not
/// positive and finite, e.g. k = 0 after a shutdown.
pub fn alpha(fraction: f64, k: f64, d: f64, m_n: f64, z_norm2: f64, k_c: f64, z_dq_abs: f64) -> f64 {
    let lambda = m_n * z_norm2;
    if !(lambda > 0.0 && k > 0.0 && d > 0.0) {
        return 0.0;
    }
    let bound = (k / lambda).sqrt().min(2.0 * k / d).min(d / (2.0 * (lambda + k_c * z_dq_abs)));
    let a = fraction * bound;
    if a.is_finite() && a > 0.0 {
        a
    } else {
        0.0
    }
}
