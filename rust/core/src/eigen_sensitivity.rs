//! Eigen-sensitivities (paper Sec. III-B) kept factored: with `C = W* dK Xi`,
//! `dlambda_q = C_qq`, `dXi = Xi E`, `dW* = -E W*`, `E_jq = C_jq / (lambda_q - lambda_j)` (j != q).
//! The paper's per-element tensors `c^ab` are these with `dK = E_ab`; they hold Q^4 numbers and are
//! only formed on request (`paper_tensors`), never inside the estimators.

use faer::{c64, Mat, MatRef};

use crate::error::{KoopError, Result};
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
    ) -> Mat<f64> {
        let q = spec.eigenvalues.len();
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
        real_part(&out)
    }

    /// `d(K^n) B` (Q x nz) by the divided-difference formula `Xi (Dn o C) W* B`,
    /// `Dn_jq = (lambda_j^n - lambda_q^n) / (lambda_j - lambda_q)`, `Dn_qq = n lambda_q^(n-1)`.
    pub fn horizon_error_matrix(&self, spec: &Spectrum, selection: &[usize], n: usize) -> Mat<f64> {
        let q = spec.eigenvalues.len();
        let l = &spec.eigenvalues;
        let dn = Mat::from_fn(q, q, |j, k| self.c[(j, k)] * divided_power(l[j], l[k], n));
        let wb = Mat::from_fn(q, selection.len(), |i, j| spec.w[(i, selection[j])]);
        real_part(&(&spec.xi * dn * wb))
    }
}

/// `(a^n - b^n) / (a - b)`, continuous at `a = b` (the sum `sum_k a^k b^(n-1-k)` when close).
fn divided_power(a: c64, b: c64, n: usize) -> c64 {
    if n == 0 {
        return c64::new(0.0, 0.0);
    }
    let scale = a.norm().max(b.norm()).max(1e-300);
    if (a - b).norm() > 1e-6 * scale {
        (a.powu(n as u32) - b.powu(n as u32)) / (a - b)
    } else {
        let mut s = c64::new(0.0, 0.0);
        let mut ak = c64::new(1.0, 0.0);
        for k in 0..n {
            s += ak * b.powu((n - 1 - k) as u32);
            ak *= a;
        }
        s
    }
}

/// `d(K^n) B = sum_k K^k dK K^(n-1-k) B` (Q x nz) by Horner's rule, `O(n Q^2 nz)`: exact for any
/// `K`, defective or not. The direct path of the horizon-n error.
pub fn power_delta(
    k: MatRef<'_, f64>,
    dk: MatRef<'_, f64>,
    b_cols: MatRef<'_, f64>,
    n: usize,
) -> Mat<f64> {
    if n == 0 {
        return Mat::zeros(k.nrows(), b_cols.ncols());
    }
    // z[j] = K^j B.
    let mut z = vec![b_cols.to_owned()];
    for j in 1..n {
        let next = k * &z[j - 1];
        z.push(next);
    }
    let mut acc = dk * &z[0];
    for kk in (0..n - 1).rev() {
        acc = k * &acc + dk * &z[n - 1 - kk];
    }
    acc
}

/// The paper's per-element eigen-sensitivity tensors, for small `Q` only:
/// `c_lambda[q][a*Q+b] = w_q^a xi_q^b`, `c_xi[q][a*Q+b]` (len Q) and `c_w[q][a*Q+b]` (len Q).
/// Q^4 complex numbers each for `c_xi` and `c_w`; refused above `max_q`.
pub type PaperTensors = (Vec<c64>, Vec<c64>, Vec<c64>);

pub fn paper_tensors(spec: &Spectrum, max_q: usize) -> Result<PaperTensors> {
    let q = spec.eigenvalues.len();
    if q > max_q {
        return Err(KoopError::InvalidArgument(format!(
            "the per-element tensors hold Q^4 = {} numbers; refused for Q = {q} > {max_q}",
            q.pow(4)
        )));
    }
    let l = &spec.eigenvalues;
    let (xi, w) = (&spec.xi, &spec.w);
    let mut cl = vec![c64::new(0.0, 0.0); q * q * q];
    let mut cxi = vec![c64::new(0.0, 0.0); q * q * q * q];
    let mut cw = vec![c64::new(0.0, 0.0); q * q * q * q];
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
    Ok((cl, cxi, cw))
}
