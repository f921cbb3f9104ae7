//! The (pseudo-)inverse of the symmetric Gram matrix `G` and its first derivative.

use faer::{Mat, MatRef, Side};

use crate::error::{KoopError, Result};

/// How `G` is inverted.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Regularization {
    /// Pseudo-inverse by truncated eigendecomposition (the SVD of a symmetric PSD matrix):
    /// values `<= rcond * max` are dropped.
    Pinv { rcond: f64 },
    /// Tikhonov: `(G + alpha I)^-1`.
    Tikhonov { alpha: f64 },
}

impl Regularization {
    pub fn validate(&self) -> Result<()> {
        match *self {
            Regularization::Pinv { rcond }
                if !(rcond.is_finite() && (0.0..1.0).contains(&rcond)) =>
            {
                Err(KoopError::InvalidArgument(format!(
                    "rcond must be in [0, 1), got {rcond}"
                )))
            }
            Regularization::Tikhonov { alpha } if !(alpha.is_finite() && alpha > 0.0) => Err(
                KoopError::InvalidArgument(format!("alpha must be a positive number, got {alpha}")),
            ),
            _ => Ok(()),
        }
    }
}

/// `H = pinv(G)` (or the Tikhonov inverse) with what its derivative needs.
#[derive(Clone, Debug)]
pub struct GramInverse {
    pub h: Mat<f64>,
    /// `I - G G+`, the projector on the null space of `G` (`None` when `G` is inverted in full).
    pub null_projector: Option<Mat<f64>>,
    /// Eigenvalues of `G` (its singular values), in nonincreasing order.
    pub singular_values: Vec<f64>,
    pub rank: usize,
    pub regularization: Regularization,
}

impl GramInverse {
    pub fn new(g: MatRef<'_, f64>, reg: Regularization) -> Result<Self> {
        Self::inverse(g, reg, false).map(|(inv, _)| inv)
    }

    /// The inverse of the positive part of a symmetric `g` that may be indefinite (an unbiased
    /// but noisy estimate of a Gram matrix): eigen-directions with eigenvalue `<= 0` are dropped
    /// (they contribute nothing to `h`, also under Tikhonov), the rest is inverted as in
    /// [`GramInverse::new`]. Returns the inverse and the number of dropped (non-positive)
    /// eigenvalues; for a PSD `g` with `Pinv` this equals `new` (whose truncation drops them too).
    pub fn of_positive_part(g: MatRef<'_, f64>, reg: Regularization) -> Result<(Self, usize)> {
        Self::inverse(g, reg, true)
    }

    fn inverse(
        g: MatRef<'_, f64>,
        reg: Regularization,
        drop_nonpositive: bool,
    ) -> Result<(Self, usize)> {
        reg.validate()?;
        let q = g.nrows();
        let evd = g
            .self_adjoint_eigen(Side::Lower)
            .map_err(|e| KoopError::Numerical(format!("eigendecomposition of G failed: {e:?}")))?;
        let (u, s) = (evd.U(), evd.S().column_vector());
        let n_nonpositive = (0..q).filter(|&i| s[i] <= 0.0).count();
        let mut sv: Vec<f64> = (0..q).map(|i| s[i].max(0.0)).collect();
        sv.sort_by(|a, b| b.total_cmp(a));
        let smax = sv.first().copied().unwrap_or(0.0);
        if !smax.is_finite() {
            return Err(KoopError::Numerical("G has non-finite entries".into()));
        }
        match reg {
            Regularization::Pinv { rcond } => {
                let tol = rcond * smax;
                let keep: Vec<usize> = (0..q).filter(|&i| s[i] > tol && s[i] > 0.0).collect();
                let mut h = Mat::<f64>::zeros(q, q);
                let mut n = Mat::<f64>::identity(q, q);
                for &k in &keep {
                    let inv = 1.0 / s[k];
                    for j in 0..q {
                        let ujk = u[(j, k)];
                        for i in 0..q {
                            h[(i, j)] += u[(i, k)] * inv * ujk;
                            n[(i, j)] -= u[(i, k)] * ujk;
                        }
                    }
                }
                let rank = keep.len();
                let null_projector = (rank < q).then_some(n);
                Ok((
                    GramInverse {
                        h,
                        null_projector,
                        singular_values: sv,
                        rank,
                        regularization: reg,
                    },
                    n_nonpositive,
                ))
            }
            Regularization::Tikhonov { alpha } => {
                let mut h = Mat::<f64>::zeros(q, q);
                let mut rank = 0;
                for k in 0..q {
                    if drop_nonpositive && s[k] <= 0.0 {
                        continue;
                    }
                    rank += 1;
                    let inv = 1.0 / (s[k].max(0.0) + alpha);
                    for j in 0..q {
                        for i in 0..q {
                            h[(i, j)] += u[(i, k)] * inv * u[(j, k)];
                        }
                    }
                }
                Ok((
                    GramInverse {
                        h,
                        null_projector: None,
                        singular_values: sv,
                        rank,
                        regularization: reg,
                    },
                    n_nonpositive,
                ))
            }
        }
    }

    /// `d(pinv G)` for a symmetric `dG` (Golub-Pereyra, with `G` and `dG` symmetric):
    /// `-H dG H + H H dG N + N dG H H`, `N = I - G G+`.
    pub fn derivative(&self, dg: MatRef<'_, f64>) -> Mat<f64> {
        let h = self.h.as_ref();
        let mut d = -(h * dg * h);
        if let Some(n) = &self.null_projector {
            let hh = h * h;
            let t = &hh * dg * n;
            d += &t + t.transpose();
        }
        d
    }

    /// Numerical rank of a symmetric `g` (e.g. `G + dG`, which need not stay positive
    /// semidefinite) under the same relative cutoff: singular values `|s_i| > rcond max |s|`.
    /// Tikhonov regularization never truncates, so its rank is full.
    pub fn rank_of(g: MatRef<'_, f64>, reg: Regularization) -> Result<usize> {
        let q = g.nrows();
        let rcond = match reg {
            Regularization::Pinv { rcond } => rcond,
            Regularization::Tikhonov { .. } => return Ok(q),
        };
        let s = g
            .self_adjoint_eigenvalues(Side::Lower)
            .map_err(|e| KoopError::Numerical(format!("eigenvalues of G + dG failed: {e:?}")))?;
        let smax = s.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        Ok(s.iter()
            .filter(|v| v.abs() > rcond * smax && v.abs() > 0.0)
            .count())
    }
}
