//! The spectrum of `K`: `K Xi = Xi diag(lambda)`, `W* = inv(Xi)`, in a deterministic order.

use faer::linalg::solvers::DenseSolveCore;
use faer::{c64, Mat, MatRef};

use crate::error::{KoopError, Result};
use crate::guard;

/// Eigendecomposition of `K` with left eigenvectors as the rows of `W* = inv(Xi)`.
#[derive(Clone, Debug)]
pub struct Spectrum {
    /// Eigenvalues, by nonincreasing modulus, then nonincreasing real part, then the member of a
    /// conjugate pair with positive imaginary part first.
    pub eigenvalues: Vec<c64>,
    /// Right eigenvectors as columns (Q x Q), each of unit 2-norm with its largest entry real positive.
    pub xi: Mat<c64>,
    /// `W* = inv(Xi)` (Q x Q); row q is `w_q*`, so `W* Xi = I`.
    pub w: Mat<c64>,
    /// Smallest distance between two eigenvalues (infinity for Q = 1).
    pub min_gap: f64,
    /// Frobenius-norm condition number of `Xi`, large when `K` is close to defective.
    pub condition: f64,
}

fn order(a: &c64, b: &c64) -> std::cmp::Ordering {
    b.norm()
        .total_cmp(&a.norm())
        .then(b.re.total_cmp(&a.re))
        .then(b.im.total_cmp(&a.im))
}

impl Spectrum {
    pub fn new(k: MatRef<'_, f64>) -> Result<Self> {
        let q = k.nrows();
        if q == 0 || k.ncols() != q {
            return Err(KoopError::Shape(format!(
                "K must be square and nonempty, got {} x {}",
                q,
                k.ncols()
            )));
        }
        if k.col_iter().any(|c| c.iter().any(|v| !v.is_finite())) {
            return Err(KoopError::NonFinite("K has NaN or infinite entries".into()));
        }
        // faer's Schur form and eigenvectors (real and complex), Xi, and W* with its LU.
        guard::check(
            "the eigendecomposition of K",
            guard::c64_bytes(&[8, q, q]),
            &format!("Q = {q}"),
            "",
        )?;
        let evd = k
            .eigen()
            .map_err(|e| KoopError::Numerical(format!("eigendecomposition of K failed: {e:?}")))?;
        let s = evd.S().column_vector();
        let u = evd.U();
        let finite = |v: &c64| v.re.is_finite() && v.im.is_finite();
        if !(s.iter().all(finite) && u.col_iter().all(|c| c.iter().all(finite))) {
            return Err(KoopError::Numerical(
                "the eigendecomposition of K returned NaN or infinite eigenvalues or eigenvectors"
                    .into(),
            ));
        }
        let mut idx: Vec<usize> = (0..q).collect();
        idx.sort_by(|&i, &j| order(&s[i], &s[j]));
        let eigenvalues: Vec<c64> = idx.iter().map(|&i| s[i]).collect();
        let mut xi = Mat::<c64>::zeros(q, q);
        for (c, &i) in idx.iter().enumerate() {
            let col = u.col(i);
            let norm = col.iter().map(|v| v.norm_sqr()).sum::<f64>().sqrt();
            // Phase: make the entry of largest modulus (first on ties) real positive.
            let mut big = 0;
            for r in 0..q {
                if col[r].norm() > col[big].norm() * (1.0 + 1e-12) {
                    big = r;
                }
            }
            let p = col[big];
            let phase = if p.norm() > 0.0 {
                p.conj() / p.norm()
            } else {
                c64::new(1.0, 0.0)
            };
            for r in 0..q {
                xi[(r, c)] = col[r] * phase / norm;
            }
        }
        let w = xi.partial_piv_lu().inverse();
        let fro = |m: &Mat<c64>| {
            m.col_iter()
                .flat_map(|c| c.iter().map(|v| v.norm_sqr()).collect::<Vec<_>>())
                .sum::<f64>()
                .sqrt()
        };
        let condition = fro(&xi) * fro(&w);
        if !condition.is_finite() || !w.col_iter().all(|c| c.iter().all(finite)) {
            return Err(KoopError::Numerical(
                "the eigenvectors of K are linearly dependent (K is defective); the modal form does not exist".into(),
            ));
        }
        let mut min_gap = f64::INFINITY;
        for i in 0..q {
            for j in i + 1..q {
                min_gap = min_gap.min((eigenvalues[i] - eigenvalues[j]).norm());
            }
        }
        Ok(Spectrum {
            eigenvalues,
            xi,
            w,
            min_gap,
            condition,
        })
    }

    /// Modes `v_q^T = w_q* B` as rows (Q x nz).
    pub fn modes(&self, selection: &[usize]) -> Mat<c64> {
        Mat::from_fn(self.w.nrows(), selection.len(), |q, j| {
            self.w[(q, selection[j])]
        })
    }

    /// Fails if two eigenvalues are closer than `tol * max(1, max |lambda|)`, naming them.
    pub fn check_separated(&self, tol: f64) -> Result<()> {
        let q = self.eigenvalues.len();
        let scale = self.eigenvalues.first().map_or(1.0, |l| l.norm().max(1.0));
        for i in 0..q {
            for j in i + 1..q {
                let d = (self.eigenvalues[i] - self.eigenvalues[j]).norm();
                if d <= tol * scale {
                    let (a, b) = (self.eigenvalues[i], self.eigenvalues[j]);
                    return Err(KoopError::NearRepeatedEigenvalues(format!(
                        "eigenvalues {i} ({:.6}{:+.6}i) and {j} ({:.6}{:+.6}i) differ by {d:.3e} <= {tol:.1e} x {scale:.3}; 1/(lambda_q - lambda_j) is unreliable",
                        a.re, a.im, b.re, b.im
                    )));
                }
            }
        }
        Ok(())
    }
}
