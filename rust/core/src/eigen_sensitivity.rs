//! Eigen-sensitivities (paper Sec. III-B) kept factored: with `C = W* dK Xi`,
//! `dlambda_q = C_qq`, `dXi = Xi E`, `dW* = -E W*`, `E_jq = C_jq / (lambda_q - lambda_j)` (j != q).
//! The paper's per-element tensors `c^ab` are these with `dK = E_ab`; they hold Q^4 numbers and are
//! only formed on request (`paper_tensors`), never inside the estimators.

use faer::{c64, Mat, MatRef};

use crate::error::{KoopError, Result};
use crate::guard;
use crate::spectrum::Spectrum;

/// Above this condition number of `Xi` the modal formulas are refused.
pub const MAX_EIGENVECTOR_CONDITION: f64 = 1e12;

#[derive(Clone, Debug)]
pub struct EigenSensitivity {
    /// `C = W* dK Xi` (Q x Q).
    pub c: Mat<c64>,
    /// `dlambda_q = C_qq`.
    pub dlambda: Vec<c64>,
    /// `E` with `dXi = Xi E` and `dW* = -E W*` (zero diagonal).
    pub e: Mat<c64>,
}

fn to_complex(m: MatRef<'_, f64>) -> Mat<c64> {
    Mat::from_fn(m.nrows(), m.ncols(), |i, j| c64::new(m[(i, j)], 0.0))
}

fn real_part(m: &Mat<c64>) -> Mat<f64> {
    Mat::from_fn(m.nrows(), m.ncols(), |i, j| m[(i, j)].re)
}

fn finite_c(m: &Mat<c64>) -> bool {
    m.col_iter()
        .all(|c| c.iter().all(|v| v.re.is_finite() && v.im.is_finite()))
}

fn finite(m: &Mat<f64>) -> bool {
    m.col_iter().all(|c| c.iter().all(|v| v.is_finite()))
}

fn check_indices(what: &str, idx: &[usize], q: usize) -> Result<()> {
    match idx.iter().position(|&i| i >= q) {
        Some(p) => Err(KoopError::InvalidArgument(format!(
            "{what}[{p}] = {} is out of range for Q = {q}",
            idx[p]
        ))),
        None => Ok(()),
    }
}

impl EigenSensitivity {
    /// Needs eigenvalues separated by more than `gap_tol * max(1, max |lambda|)`.
    pub fn new(spec: &Spectrum, dk: MatRef<'_, f64>, gap_tol: f64) -> Result<Self> {
        let q = spec.eigenvalues.len();
        if dk.nrows() != q || dk.ncols() != q {
            return Err(KoopError::Shape(format!(
                "dK must be {q} x {q}, got {} x {}",
                dk.nrows(),
                dk.ncols()
            )));
        }
        if !(gap_tol.is_finite() && gap_tol >= 0.0) {
            return Err(KoopError::InvalidArgument(format!(
                "gap_tol must be a finite number >= 0, got {gap_tol}"
            )));
        }
        if dk.col_iter().any(|c| c.iter().any(|v| !v.is_finite())) {
            return Err(KoopError::NonFinite(
                "dK has NaN or infinite entries".into(),
            ));
        }
        guard::check(
            "the eigen-sensitivities (C = W* dK Xi and E)",
            guard::c64_bytes(&[5, q, q]),
            &format!("Q = {q}"),
            "",
        )?;
        spec.check_separated(gap_tol)?;
        // Nearly parallel eigenvectors (K close to defective) make W* = inv(Xi) meaningless even
        // when the eigenvalues look separated.
        if spec.condition > MAX_EIGENVECTOR_CONDITION {
            return Err(KoopError::NearRepeatedEigenvalues(format!(
                "the eigenvector matrix has condition number {:.3e} > {MAX_EIGENVECTOR_CONDITION:.0e}: K is close to defective",
                spec.condition
            )));
        }
        let c = &spec.w * to_complex(dk) * &spec.xi;
        let l = &spec.eigenvalues;
        let dlambda = (0..q).map(|i| c[(i, i)]).collect();
        let e = Mat::from_fn(q, q, |j, k| {
            if j == k {
                c64::new(0.0, 0.0)
            } else {
                c[(j, k)] / (l[k] - l[j])
            }
        });
        if !(finite_c(&c) && finite_c(&e)) {
            return Err(KoopError::Numerical(
                "the eigen-sensitivities C = W* dK Xi or E = C / (lambda_q - lambda_j) have NaN or infinite entries (dK too large, or eigenvalues too close for gap_tol)".into(),
            ));
        }
        Ok(EigenSensitivity { c, dlambda, e })
    }

    /// `dXi = Xi E` (Q x Q), column q is `d xi_q`.
    pub fn delta_right(&self, spec: &Spectrum) -> Mat<c64> {
        &spec.xi * &self.e
    }

    /// `dW* = -E W*` (Q x Q), row q is `d w_q*`.
    pub fn delta_left(&self, spec: &Spectrum) -> Mat<c64> {
        -(&self.e * &spec.w)
    }

    /// The matrix `D_r` (Q x nz, real) with `Psi(z) D_r` the first-order change of the modal
    /// prediction `sum_{q in kept} phi_q(z) lambda_q v_q^T` (paper eqs. first_term/pred_error).
    /// With every mode kept it equals `dK B`.
    pub fn modal_error_matrix(
        &self,
        spec: &Spectrum,
        selection: &[usize],
        kept: &[usize],
    ) -> Result<Mat<f64>> {
        let q = spec.eigenvalues.len();
        check_indices("selection", selection, q)?;
        check_indices("kept modes", kept, q)?;
        guard::check(
            "the modal error matrix (dXi, dW*)",
            guard::c64_bytes(&[3, q, q.max(selection.len())]),
            &format!("Q = {q}"),
            "",
        )?;
        let dxi = self.delta_right(spec);
        let dw = self.delta_left(spec);
        let nz = selection.len();
        let mut out = Mat::<c64>::zeros(q, nz);
        for &m in kept {
            let l = spec.eigenvalues[m];
            let dl = self.dlambda[m];
            for j in 0..nz {
                let v = spec.w[(m, selection[j])];
                let dv = dw[(m, selection[j])];
                for a in 0..q {
                    out[(a, j)] += dxi[(a, m)] * l * v + spec.xi[(a, m)] * (dl * v + l * dv);
                }
            }
        }
        let out = real_part(&out);
        if !finite(&out) {
            return Err(KoopError::Numerical(
                "the modal error matrix has NaN or infinite entries".into(),
            ));
        }
        Ok(out)
    }

    /// `d(K^n) B` (Q x nz) by the divided-difference formula `Xi (Dn o C) W* B`,
    /// `Dn_jq = (lambda_j^n - lambda_q^n) / (lambda_j - lambda_q)`, `Dn_qq = n lambda_q^(n-1)`:
    /// `O(Q^2)` work per entry-independent of `n` (see [`divided_power`]), any `n` (no
    /// truncation). Fails with `Numerical` naming the horizon if `d(K^n)` overflows.
    pub fn horizon_error_matrix(
        &self,
        spec: &Spectrum,
        selection: &[usize],
        n: usize,
    ) -> Result<Mat<f64>> {
        let q = spec.eigenvalues.len();
        check_indices("selection", selection, q)?;
        guard::check(
            "the horizon error matrix",
            guard::c64_bytes(&[3, q, q.max(selection.len())]),
            &format!("Q = {q}, horizon n = {n}"),
            "",
        )?;
        let l = &spec.eigenvalues;
        let mut dn = Mat::<c64>::zeros(q, q);
        for k in 0..q {
            for j in 0..q {
                let d = divided_power(l[j], l[k], n as u64).ok_or_else(|| {
                    let term = if j == k {
                        format!("n lambda_{j}^(n-1) exceeds the floating-point range (|lambda_{j}| = {:.6})", l[j].norm())
                    } else {
                        format!(
                            "(lambda_{j}^n - lambda_{k}^n) / (lambda_{j} - lambda_{k}) exceeds the floating-point range (|lambda_{j}| = {:.6}, |lambda_{k}| = {:.6})",
                            l[j].norm(),
                            l[k].norm()
                        )
                    };
                    KoopError::Numerical(format!(
                        "d(K^n) at horizon n = {n} overflows: {term}; use a shorter horizon"
                    ))
                })?;
                dn[(j, k)] = self.c[(j, k)] * d;
            }
        }
        let wb = Mat::from_fn(q, selection.len(), |i, j| spec.w[(i, selection[j])]);
        let out = real_part(&(&spec.xi * dn * wb));
        if !finite(&out) {
            return Err(KoopError::Numerical(format!(
                "d(K^n) B at horizon n = {n} overflows the floating-point range; use a shorter horizon"
            )));
        }
        Ok(out)
    }
}

/// `log(1 + d)` for complex `d`, accurate for small `|d|`: `Re = log1p(2 Re d + |d|^2) / 2`
/// (that is `log |1 + d|`), `Im = arg(1 + d)`.
fn log1p_c(d: c64) -> c64 {
    let (x, y) = (d.re, d.im);
    c64::new(0.5 * (2.0 * x + x * x + y * y).ln_1p(), y.atan2(1.0 + x))
}

/// `exp(w) - 1` for complex `w`, accurate for small `|w|`:
/// `Re = expm1(x) cos y - 2 sin^2(y / 2)`, `Im = exp(x) sin y`.
fn expm1_c(w: c64) -> c64 {
    let (x, y) = (w.re, w.im);
    let h = (0.5 * y).sin();
    c64::new(x.exp_m1() * y.cos() - 2.0 * h * h, x.exp() * y.sin())
}

/// `b^m` as `(ln |b|^m, phase)`, `b != 0`: the phase is exact (a sign by the parity of `m`) for
/// real `b`, `exp(i m arg b)` otherwise.
fn power_parts(b: c64, m: u64) -> (f64, c64) {
    let log_mag = if m == 0 {
        0.0
    } else {
        m as f64 * b.norm().ln()
    };
    let phase = if b.im == 0.0 {
        let neg = b.re < 0.0 && m % 2 == 1;
        c64::new(if neg { -1.0 } else { 1.0 }, 0.0)
    } else {
        let t = m as f64 * b.im.atan2(b.re);
        c64::new(t.cos(), t.sin())
    };
    (log_mag, phase)
}

/// `(a^n - b^n) / (a - b) = sum_{k<n} a^k b^(n-1-k)` (`n b^(n-1)` at `a = b`), for any `n` in
/// `O(1)`, accurate for near-equal `a`, `b` and large `n`; `None` if it overflows.
///
/// With `|b| >= |a|` (the expression is symmetric) and `d = (a - b) / b`, so `|1 + d| <= 1`:
/// `b^(n-1) * ((1 + d)^n - 1) / d`, the quotient as `expm1(n log1p(d)) / d` (no cancellation when
/// `d` is small; it is `n` at `d = 0` and at most `min(n, 2 / |d|)` in modulus, so only `b^(n-1)`
/// can overflow, which is decided on logarithms). The relative error is about `n eps` for complex
/// `b` (the rounding of the phase `(n - 1) arg b`, which is the conditioning of `b -> b^n`), a few
/// `eps` for real ones.
pub fn divided_power(a: c64, b: c64, n: u64) -> Option<c64> {
    let zero = c64::new(0.0, 0.0);
    if n == 0 {
        return Some(zero);
    }
    if n == 1 {
        return Some(c64::new(1.0, 0.0));
    }
    let (a, b) = if a.norm() > b.norm() { (b, a) } else { (a, b) };
    if b == zero {
        return Some(zero);
    }
    let nf = n as f64;
    let f = if a == b {
        c64::new(nf, 0.0)
    } else if a == zero {
        c64::new(1.0, 0.0)
    } else if a.im == 0.0 && b.im == 0.0 {
        // Real: exact signs for negative ratios (a complex logarithm would carry n pi).
        // d from the exact difference: a / b - 1 would lose d's digits when a ~ b.
        let d = (a.re - b.re) / b.re;
        let r = a.re / b.re;
        if r >= 0.0 {
            c64::new((nf * d.ln_1p()).exp_m1() / d, 0.0)
        } else {
            let rn = (nf * (-r).ln()).exp() * if n % 2 == 1 { -1.0 } else { 1.0 };
            c64::new((rn - 1.0) / d, 0.0)
        }
    } else {
        let d = (a - b) / b;
        let mut l = log1p_c(d);
        // Moduli equal to rounding (a conjugate pair): log |1 + d| is rounding noise of order
        // eps, which n would amplify into a false growth (and overflow) at long horizons; it is
        // kept where n leaves it negligible (it matters there, against the tiny d).
        let same_modulus = (a.norm() - b.norm()).abs() <= 4.0 * f64::EPSILON * b.norm();
        if same_modulus && nf * l.re.abs() > 1e-3 {
            l = c64::new(0.0, l.im);
        }
        expm1_c(l * nf) / d
    };
    let (log_mag, phase) = power_parts(b, n - 1);
    let fm = f.norm();
    if fm == 0.0 {
        return Some(zero);
    }
    if log_mag + fm.ln() > f64::MAX.ln() {
        return None;
    }
    let v = phase * f * log_mag.exp();
    (v.re.is_finite() && v.im.is_finite()).then_some(v)
}

/// `d(K^n) B = sum_k K^k dK K^(n-1-k) B` (Q x nz) for any `K`, defective or not, in `O(Q^2)`
/// memory: by the recurrence `Z_j = K Z_(j-1)`, `S_j = K S_(j-1) + dK Z_j` (`3 n Q^2 nz`
/// operations) when `n` is small, else by squaring the pair `(K^m, d(K^m))` (`3 Q^3` per bit of
/// `n`; `[[K, dK], [0, K]]^n` holds `d(K^n)` in its upper-right block). Fails with `Numerical`
/// naming the horizon if the powers overflow (an eigenvalue of modulus > 1 and a long horizon).
pub fn power_delta(
    k: MatRef<'_, f64>,
    dk: MatRef<'_, f64>,
    b_cols: MatRef<'_, f64>,
    n: usize,
) -> Result<Mat<f64>> {
    let q = k.nrows();
    if k.ncols() != q || dk.nrows() != q || dk.ncols() != q || b_cols.nrows() != q {
        return Err(KoopError::Shape(format!(
            "K and dK must be square of the same size and B must have Q rows: K is {} x {}, dK {} x {}, B {} x {}",
            k.nrows(),
            k.ncols(),
            dk.nrows(),
            dk.ncols(),
            b_cols.nrows(),
            b_cols.ncols()
        )));
    }
    for (what, m) in [("K", k), ("dK", dk), ("B", b_cols)] {
        if m.col_iter().any(|c| c.iter().any(|v| !v.is_finite())) {
            return Err(KoopError::NonFinite(format!(
                "{what} has NaN or infinite entries"
            )));
        }
    }
    let nz = b_cols.ncols();
    if n == 0 {
        return Ok(Mat::zeros(q, nz));
    }
    let bits = (usize::BITS - n.leading_zeros()) as u128;
    let by_squaring = (n as u128) * (nz as u128) > (q as u128) * bits;
    guard::check(
        "the horizon-n power sum d(K^n) B",
        if by_squaring {
            guard::total(&[guard::f64_bytes(&[6, q, q]), guard::f64_bytes(&[4, q, nz])])
        } else {
            guard::f64_bytes(&[4, q, nz])
        },
        &format!("Q = {q}, horizon n = {n}"),
        "",
    )?;
    let out = if by_squaring {
        power_delta_by_squaring(k, dk, b_cols, n as u64).ok_or_else(|| {
            KoopError::Numerical(format!(
                "d(K^n) B at horizon n = {n} overflows: the powers of K leave the floating-point range (K has an eigenvalue of modulus > 1); use a shorter horizon"
            ))
        })?
    } else {
        power_delta_recurrence(k, dk, b_cols, n)
    };
    if !finite(&out) {
        return Err(KoopError::Numerical(format!(
            "d(K^n) B at horizon n = {n} overflows the floating-point range (K has an eigenvalue of modulus > 1); use a shorter horizon"
        )));
    }
    Ok(out)
}

/// `S_n` of `Z_0 = B`, `S_0 = dK B`, `Z_j = K Z_(j-1)`, `S_j = K S_(j-1) + dK Z_j` (n >= 1).
fn power_delta_recurrence(
    k: MatRef<'_, f64>,
    dk: MatRef<'_, f64>,
    b_cols: MatRef<'_, f64>,
    n: usize,
) -> Mat<f64> {
    let mut z = b_cols.to_owned();
    let mut acc = dk * &z;
    for _ in 1..n {
        z = k * &z;
        acc = k * &acc + dk * &z;
    }
    acc
}

/// `d(K^n) B` by binary powering of the pair `(P, dP) = (K^(2^i), d(K^(2^i)))`, with
/// `(P, dP)^2 = (P P, P dP + dP P)` and the running `(R, dR) = (K^m B, d(K^m) B)` updated by
/// `(P R, P dR + dP R)` for each set bit; `None` if a power overflows.
fn power_delta_by_squaring(
    k: MatRef<'_, f64>,
    dk: MatRef<'_, f64>,
    b_cols: MatRef<'_, f64>,
    n: u64,
) -> Option<Mat<f64>> {
    let (mut p, mut dp) = (k.to_owned(), dk.to_owned());
    let mut r = b_cols.to_owned();
    let mut dr = Mat::<f64>::zeros(r.nrows(), r.ncols());
    let mut m = n;
    loop {
        if m & 1 == 1 {
            dr = &p * &dr + &dp * &r;
            r = &p * &r;
        }
        m >>= 1;
        if m == 0 {
            break;
        }
        dp = &p * &dp + &dp * &p;
        p = &p * &p;
        if !(finite(&p) && finite(&dp)) {
            return None;
        }
    }
    Some(dr)
}

/// The paper's per-element eigen-sensitivity tensors, for small `Q` only:
/// `c_lambda[q][a*Q+b] = w_q^a xi_q^b`, `c_xi[q][a*Q+b]` (len Q) and `c_w[q][a*Q+b]` (len Q).
/// Q^4 complex numbers each for `c_xi` and `c_w`; refused above `max_q`, over the memory limit,
/// and, like [`EigenSensitivity::new`], for eigenvalues closer than `gap_tol * max(1, max
/// |lambda|)` or a near-defective `Xi` (whose `1 / (lambda_q - lambda_j)` would give entries
/// near `1e15`).
pub type PaperTensors = (Vec<c64>, Vec<c64>, Vec<c64>);

pub fn paper_tensors(spec: &Spectrum, max_q: usize, gap_tol: f64) -> Result<PaperTensors> {
    let q = spec.eigenvalues.len();
    if q > max_q {
        return Err(KoopError::InvalidArgument(format!(
            "the per-element tensors hold Q^4 = {} numbers; refused for Q = {q} > {max_q}",
            guard::elements(&[q, q, q, q])
        )));
    }
    if !(gap_tol.is_finite() && gap_tol >= 0.0) {
        return Err(KoopError::InvalidArgument(format!(
            "gap_tol must be a finite number >= 0, got {gap_tol}"
        )));
    }
    guard::check(
        "the per-element tensors c_lambda, c_xi, c_w",
        guard::total(&[
            guard::c64_bytes(&[2, q, q, q, q]),
            guard::c64_bytes(&[q, q, q]),
        ]),
        &format!("Q = {q}"),
        "2 Q^4 + Q^3 complex numbers",
    )?;
    spec.check_separated(gap_tol)?;
    if spec.condition > MAX_EIGENVECTOR_CONDITION {
        return Err(KoopError::NearRepeatedEigenvalues(format!(
            "the eigenvector matrix has condition number {:.3e} > {MAX_EIGENVECTOR_CONDITION:.0e}: K is close to defective, the per-element tensors would be meaningless",
            spec.condition
        )));
    }
    let l = &spec.eigenvalues;
    let (xi, w) = (&spec.xi, &spec.w);
    let zero = c64::new(0.0, 0.0);
    let what = "the per-element tensors";
    let mut cl = guard::try_vec(q * q * q, zero, what)?;
    let mut cxi = guard::try_vec(q * q * q * q, zero, what)?;
    let mut cw = guard::try_vec(q * q * q * q, zero, what)?;
    for m in 0..q {
        for a in 0..q {
            for b in 0..q {
                let ab = a * q + b;
                cl[(m * q * q) + ab] = w[(m, a)] * xi[(b, m)];
                for j in 0..q {
                    if j == m {
                        continue;
                    }
                    // dK = E_ab: C_jm = w_j^a xi_m^b, dxi_m = sum_j C_jm / (l_m - l_j) xi_j,
                    // dw_m* = -sum_j C_mj / (l_j - l_m) w_j*.
                    let cjm = w[(j, a)] * xi[(b, m)] / (l[m] - l[j]);
                    let cmj = w[(m, a)] * xi[(b, j)] / (l[j] - l[m]);
                    for r in 0..q {
                        cxi[((m * q * q) + ab) * q + r] += cjm * xi[(r, j)];
                        cw[((m * q * q) + ab) * q + r] -= cmj * w[(j, r)];
                    }
                }
            }
        }
    }
    let ok = |v: &[c64]| v.iter().all(|x| x.re.is_finite() && x.im.is_finite());
    if !(ok(&cl) && ok(&cxi) && ok(&cw)) {
        return Err(KoopError::Numerical(
            "the per-element tensors have NaN or infinite entries".into(),
        ));
    }
    Ok((cl, cxi, cw))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c(re: f64, im: f64) -> c64 {
        c64::new(re, im)
    }

    /// `sum_{k<n} a^k b^(n-1-k)`, term by term.
    fn explicit_sum(a: c64, b: c64, n: u64) -> c64 {
        let mut s = c(0.0, 0.0);
        for k in 0..n {
            s += a.powu(k as u32) * b.powu((n - 1 - k) as u32);
        }
        s
    }

    fn rel(x: c64, y: c64) -> f64 {
        (x - y).norm() / y.norm()
    }

    #[test]
    fn divided_power_matches_explicit_sums_for_small_n() {
        let base = [
            c(0.9, 0.0),
            c(-0.7, 0.0),
            c(0.6, 0.5),
            c(-0.3, -0.8),
            c(1.0, 0.0),
            c(1.2, 0.1),
            c(0.0, 1.0),
        ];
        let gaps = [0.0, 1e-12, 1e-9, 1e-6, 1e-3, 0.3];
        let mut worst = 0.0f64;
        for &b in &base {
            for &g in &gaps {
                for a in [
                    b * (1.0 + g),
                    b + c(0.0, g),
                    b * c((g * 3.0).cos(), (g * 3.0).sin()),
                    -b,
                    c(0.0, 0.0),
                ] {
                    for n in 0..40u64 {
                        let want = explicit_sum(a, b, n);
                        // Both argument orders (the expression is symmetric).
                        for got in [divided_power(a, b, n), divided_power(b, a, n)] {
                            let got = got.unwrap();
                            // Relative to the sum's scale (it cancels to 0 at a = -b, n even).
                            let scale = want
                                .norm()
                                .max(a.norm().max(b.norm()).powi(n.max(1) as i32 - 1));
                            let e = (got - want).norm() / scale.max(1e-300);
                            worst = worst.max(e);
                            assert!(
                                e < 1e-12,
                                "a = {a}, b = {b}, n = {n}: {got} vs {want} ({e:e})"
                            );
                        }
                    }
                }
            }
        }
        eprintln!("divided_power vs explicit sums, n < 40: worst rel err {worst:.1e}");
    }

    /// `((1 + d)^n - 1) / d = sum_{k>=1} C(n, k) d^(k-1)`, summed until the terms vanish: an
    /// independent reference when `n |d|` is moderate (the terms then decay like `(n d)^k / k!`).
    fn binomial_series(d: c64, n: u64) -> c64 {
        let mut term = c(n as f64, 0.0);
        let mut s = term;
        for k in 1..400u64 {
            term = term * d * ((n - k) as f64 / (k + 1) as f64);
            s += term;
            if term.norm() < 1e-20 * s.norm() {
                break;
            }
        }
        s
    }

    #[test]
    fn divided_power_at_horizon_beyond_u32() {
        // n = 2^32 + 2 (where a 32-bit exponent wraps to 2) and near-equal eigenvalues; b^(n-1)
        // is exact for b in {1, -1, i}, and a = b (1 + d) with d exact.
        let n = (1u64 << 32) + 2;
        let cases = [
            (c(1.0, 0.0), c(-(2f64.powi(-30)), 0.0)),
            (c(-1.0, 0.0), c(-(2f64.powi(-31)), 0.0)),
            (c(0.0, 1.0), c(-(2f64.powi(-31)), 2f64.powi(-33))),
            (c(1.0, 0.0), c(-(2f64.powi(-34)), -(2f64.powi(-32)))),
        ];
        for (b, d) in cases {
            let a = b * (c(1.0, 0.0) + d);
            let bpow = match ((n - 1) % 4, b.im != 0.0) {
                (r, true) => [c(1.0, 0.0), c(0.0, 1.0), c(-1.0, 0.0), c(0.0, -1.0)][r as usize],
                (r, false) => c(b.re.powi((r % 2) as i32), 0.0),
            };
            let want = bpow * binomial_series(d, n);
            let t = std::time::Instant::now();
            let got = divided_power(a, b, n).unwrap();
            let e = rel(got, want);
            eprintln!(
                "n = 2^32 + 2, b = {b}, d = {d}: rel err {e:.1e} in {:?}",
                t.elapsed()
            );
            // A complex b carries its phase (n - 1) arg b, whose rounding is n eps relative (the
            // conditioning of b -> b^n); real b have exact signs.
            let tol = if b.im != 0.0 {
                8.0 * n as f64 * f64::EPSILON
            } else {
                1e-12
            };
            assert!(
                e < tol,
                "b = {b}, d = {d}: {got} vs {want} ({e:e} > {tol:e})"
            );
        }
    }

    #[test]
    fn divided_power_overflow_is_reported() {
        assert_eq!(divided_power(c(1.01, 0.0), c(1.02, 0.0), 1 << 20), None);
        assert_eq!(divided_power(c(2.0, 0.0), c(2.0, 0.0), 2000), None);
        // Decaying modes underflow to zero, the correct limit.
        assert_eq!(
            divided_power(c(0.5, 0.1), c(0.5, 0.1 + 1e-12), u64::MAX),
            Some(c(0.0, 0.0))
        );
        // |lambda| = 1: d(K^n) grows like n, which stays finite.
        let v = divided_power(c(1.0, 0.0), c(1.0, 0.0), u64::MAX).unwrap();
        assert_eq!(v, c(u64::MAX as f64, 0.0));
    }

    fn lcg_mat(seed: u64, q: usize, scale: f64) -> Mat<f64> {
        crate::testing::lcg_mat(seed, q, q, scale)
    }

    #[test]
    fn squaring_matches_recurrence() {
        let q = 7;
        let k = lcg_mat(3, q, 0.6);
        let dk = lcg_mat(4, q, 1.0);
        let b = Mat::from_fn(q, 3, |i, j| if i == j + 1 { 1.0 } else { 0.0 });
        for n in 1..48usize {
            let r = power_delta_recurrence(k.as_ref(), dk.as_ref(), b.as_ref(), n);
            let s = power_delta_by_squaring(k.as_ref(), dk.as_ref(), b.as_ref(), n as u64).unwrap();
            let e = (&s - &r).norm_l2() / r.norm_l2();
            assert!(e < 1e-12, "n = {n}: rel err {e:e}");
        }
        // Overflow of the powers is detected, not returned.
        let big = &k * faer::Scale(10.0);
        assert!(power_delta_by_squaring(big.as_ref(), dk.as_ref(), b.as_ref(), 1 << 40).is_none());
    }
}
