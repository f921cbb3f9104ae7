//! The (pseudo-)inverse of the symmetric Gram matrix `G` and its first derivative.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatMut, MatRef, Par};

use crate::error::{KoopError, Result};
use crate::guard;

/// Flops a task of [`matmul_columns`] should have at least (about a millisecond of one core),
/// so that small products stay on the calling thread.
const MIN_TASK_FLOPS: usize = 1 << 24;

/// `dst = alpha lhs rhs` (or `dst += ...`), the columns of `dst` and `rhs` split over rayon's
/// threads when the product is large enough. faer's own parallel GEMM is off (see Cargo.toml:
/// its packing buffers); each task runs faer's sequential kernel on its own columns, reusing the
/// thread's small packing buffer, so the Q x Q products of a fit use every core without more
/// memory than the sequential product. Every entry is computed by the same kernel as with one
/// task, so the result does not depend on the thread count beyond the kernel's own blocking.
pub fn matmul_columns(
    dst: MatMut<'_, f64>,
    accum: Accum,
    lhs: MatRef<'_, f64>,
    rhs: MatRef<'_, f64>,
    alpha: f64,
) {
    let flops = 2 * lhs.nrows() * lhs.ncols() * dst.ncols();
    let tasks = rayon::current_num_threads()
        .min(flops / MIN_TASK_FLOPS)
        .min(dst.ncols())
        .max(1);
    split_columns(dst, accum, lhs, rhs, alpha, tasks);
}

fn split_columns(
    dst: MatMut<'_, f64>,
    accum: Accum,
    lhs: MatRef<'_, f64>,
    rhs: MatRef<'_, f64>,
    alpha: f64,
    tasks: usize,
) {
    if tasks <= 1 {
        matmul(dst, accum, lhs, rhs, alpha, Par::Seq);
        return;
    }
    let half = tasks / 2;
    let j = dst.ncols() * half / tasks;
    let (d0, d1) = dst.split_at_col_mut(j);
    let (r0, r1) = rhs.split_at_col(j);
    rayon::join(
        || split_columns(d0, accum, lhs, r0, alpha, half),
        || split_columns(d1, accum, lhs, r1, alpha, tasks - half),
    );
}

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
        if g.ncols() != q {
            return Err(KoopError::Shape(format!(
                "G must be square, got {q} x {}",
                g.ncols()
            )));
        }
        // The eigenvectors and faer's workspace, the kept eigenvectors twice, H and N.
        guard::check(
            "the pseudo-inverse of G",
            guard::f64_bytes(&[7, q, q]),
            &format!("Q = {q}"),
            "",
        )?;
        if g.col_iter().any(|c| c.iter().any(|v| !v.is_finite())) {
            return Err(KoopError::NonFinite("G has NaN or infinite entries".into()));
        }
        let (s, u) = symmetric_eigen(g, "the eigendecomposition of G")?;
        let u = u.as_ref();
        let n_nonpositive = (0..q).filter(|&i| s[i] <= 0.0).count();
        let mut sv: Vec<f64> = (0..q).map(|i| s[i].max(0.0)).collect();
        sv.sort_by(|a, b| b.total_cmp(a));
        let smax = sv.first().copied().unwrap_or(0.0);
        if !smax.is_finite() || (0..q).any(|i| !s[i].is_finite()) {
            return Err(KoopError::Numerical(
                "the eigenvalues of G are not finite".into(),
            ));
        }
        // H = U_k diag(1 / s_k) U_k^T over the kept eigenpairs, N = I - U_k U_k^T: two GEMMs.
        let (keep, inv): (Vec<usize>, Vec<f64>) = match reg {
            Regularization::Pinv { rcond } => {
                let tol = rcond * smax;
                (0..q)
                    .filter(|&i| s[i] > tol && s[i] > 0.0)
                    .map(|i| (i, 1.0 / s[i]))
                    .unzip()
            }
            Regularization::Tikhonov { alpha } => (0..q)
                .filter(|&i| !(drop_nonpositive && s[i] <= 0.0))
                .map(|i| (i, 1.0 / (s[i].max(0.0) + alpha)))
                .unzip(),
        };
        // Every Q x Q buffer is allocated fallibly: an address-space limit gives ResourceLimit.
        let what = "the pseudo-inverse of G";
        let r = keep.len();
        let mut uk = guard::try_zeros(q, r, what)?;
        let mut us = guard::try_zeros(q, r, what)?;
        for c in 0..r {
            for i in 0..q {
                uk[(i, c)] = u[(i, keep[c])];
                us[(i, c)] = u[(i, keep[c])] * inv[c];
            }
        }
        let mut h = guard::try_zeros(q, q, what)?;
        matmul_columns(h.as_mut(), Accum::Replace, us.as_ref(), uk.transpose(), 1.0);
        drop(us);
        let null_projector = match reg {
            Regularization::Pinv { .. } if r < q => {
                let mut n = guard::try_zeros(q, q, what)?;
                for i in 0..q {
                    n[(i, i)] = 1.0;
                }
                matmul_columns(n.as_mut(), Accum::Add, uk.as_ref(), uk.transpose(), -1.0);
                Some(n)
            }
            _ => None,
        };
        let rank = match reg {
            Regularization::Pinv { .. } => r,
            Regularization::Tikhonov { .. } if drop_nonpositive => r,
            Regularization::Tikhonov { .. } => q,
        };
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

    /// `H A` (`K = pinv(G) A` of a fit), on every core ([`matmul_columns`]), its buffer
    /// allocated fallibly.
    pub fn times(&self, a: MatRef<'_, f64>, what: &str) -> Result<Mat<f64>> {
        let mut k = guard::try_zeros(self.h.nrows(), a.ncols(), what)?;
        matmul_columns(k.as_mut(), Accum::Replace, self.h.as_ref(), a, 1.0);
        Ok(k)
    }

    /// `d(pinv G)` for a symmetric `dG` (Golub-Pereyra, with `G` and `dG` symmetric):
    /// `-H dG H + H H dG N + N dG H H`, `N = I - G G+`.
    pub fn derivative(&self, dg: MatRef<'_, f64>) -> Mat<f64> {
        let h = self.h.as_ref();
        // Callers check the memory of their Q x Q temporaries (see `delta_koopman_from_gram`).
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
        guard::check(
            "the eigenvalues of G + dG",
            guard::f64_bytes(&[3, q, q]),
            &format!("Q = {q}"),
            "",
        )?;
        let rcond = match reg {
            Regularization::Pinv { rcond } => rcond,
            Regularization::Tikhonov { .. } => return Ok(q),
        };
        if g.col_iter().any(|c| c.iter().any(|v| !v.is_finite())) {
            return Err(KoopError::NonFinite(
                "the perturbed Gram matrix G + dG + dPsi^T dPsi / M has NaN or infinite entries (the perturbation or the noise is too large)".into(),
            ));
        }
        let s = symmetric_eigenvalues(g, "the eigenvalues of G + dG")?;
        let smax = s.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        Ok(s.iter()
            .filter(|v| v.abs() > rcond * smax && v.abs() > 0.0)
            .count())
    }
}

/// Matrices from this size on are decomposed on rayon's threads (smaller ones stay on the calling
/// thread, where the threads' hand-offs would cost more than they save).
const PARALLEL_EVD_MIN: usize = 192;

/// faer's parallelism for the symmetric eigensolver of an `n x n` matrix.
fn evd_par(n: usize) -> Par {
    let threads = rayon::current_num_threads();
    if n >= PARALLEL_EVD_MIN && threads > 1 {
        Par::rayon(threads)
    } else {
        Par::Seq
    }
}

/// faer's workspace for the symmetric eigensolver of an `n x n` matrix, in bytes.
pub fn eigen_workspace_bytes(n: usize, vectors: bool) -> usize {
    use faer::linalg::evd::{self_adjoint_evd_scratch, ComputeEigenvectors};
    let v = if vectors {
        ComputeEigenvectors::Yes
    } else {
        ComputeEigenvectors::No
    };
    self_adjoint_evd_scratch::<f64>(n, v, evd_par(n), Default::default()).size_bytes()
}

/// The eigenvalues (ascending) and, if `vectors`, the eigenvectors of a symmetric `g` (its lower
/// triangle is read), with faer's workspace and the outputs allocated fallibly and checked
/// against the memory limit first: too large a request is `ResourceLimit` naming `what`, never an
/// abort inside the eigensolver.
fn symmetric_evd(g: MatRef<'_, f64>, vectors: bool, what: &str) -> Result<(Vec<f64>, Mat<f64>)> {
    use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
    use faer::linalg::evd::{self_adjoint_evd, self_adjoint_evd_scratch, ComputeEigenvectors};
    let n = g.nrows();
    let cv = if vectors {
        ComputeEigenvectors::Yes
    } else {
        ComputeEigenvectors::No
    };
    let par = evd_par(n);
    let req: StackReq = self_adjoint_evd_scratch::<f64>(n, cv, par, Default::default());
    let bytes = guard::total(&[
        req.size_bytes(),
        if vectors {
            guard::f64_bytes(&[n, n])
        } else {
            0
        },
    ]);
    guard::check(
        what,
        bytes,
        &format!("Q = {n}"),
        "faer's workspace and the eigenvectors",
    )?;
    let mut buf = MemBuffer::try_new(req).map_err(|_| guard::alloc_failed(what, bytes))?;
    let mut u = if vectors {
        guard::try_zeros(n, n, what)?
    } else {
        Mat::new()
    };
    let mut s = faer::diag::Diag::<f64>::zeros(n);
    self_adjoint_evd(
        g,
        s.as_mut(),
        if vectors { Some(u.as_mut()) } else { None },
        par,
        MemStack::new(&mut buf),
        Default::default(),
    )
    .map_err(|e| KoopError::Numerical(format!("{what} failed: {e:?}")))?;
    let s = s.column_vector();
    Ok(((0..n).map(|i| s[i]).collect(), u))
}

/// [`symmetric_evd`] with eigenvectors.
pub fn symmetric_eigen(g: MatRef<'_, f64>, what: &str) -> Result<(Vec<f64>, Mat<f64>)> {
    symmetric_evd(g, true, what)
}

/// [`symmetric_evd`], eigenvalues only.
pub fn symmetric_eigenvalues(g: MatRef<'_, f64>, what: &str) -> Result<Vec<f64>> {
    symmetric_evd(g, false, what).map(|(s, _)| s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg_mat(seed: u64, r: usize, c: usize) -> Mat<f64> {
        crate::testing::lcg_mat(seed, r, c, 1.0)
    }

    #[test]
    fn parallel_eigendecomposition_equals_the_sequential_one() {
        // Above PARALLEL_EVD_MIN the eigensolver runs on rayon's threads: the eigenpairs must
        // agree with one thread's to rounding (and reconstruct G).
        let n = PARALLEL_EVD_MIN + 57;
        let x = lcg_mat(11, 2 * n, n);
        let g = x.transpose() * &x;
        let run = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| symmetric_eigen(g.as_ref(), "test").unwrap())
        };
        let (s1, u1) = run(1);
        for threads in [2, 3] {
            let (s, u) = run(threads);
            let smax = s1.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for (a, b) in s.iter().zip(&s1) {
                assert!(
                    (a - b).abs() <= 1e-12 * smax,
                    "{threads} threads: {a} vs {b}"
                );
            }
            // Eigenvectors up to sign: |u_i . u1_i| = 1 for the well-separated pairs.
            let mut rec = Mat::<f64>::zeros(n, n);
            for k in 0..n {
                let dot: f64 = (0..n).map(|i| u[(i, k)] * u1[(i, k)]).sum();
                assert!(
                    (dot.abs() - 1.0).abs() < 1e-8,
                    "{threads} threads: pair {k}: {dot}"
                );
                for j in 0..n {
                    for i in 0..n {
                        rec[(i, j)] += u[(i, k)] * s[k] * u[(j, k)];
                    }
                }
            }
            assert!((&rec - &g).norm_max() <= 1e-11 * smax);
            eprintln!(
                "{threads} threads: bitwise equal to one thread's: eigenvalues {}, vectors {}",
                s == s1,
                (0..n).all(|j| (0..n).all(|i| u[(i, j)].to_bits() == u1[(i, j)].to_bits()))
            );
        }
    }

    #[test]
    fn column_split_product_equals_the_sequential_one() {
        // 3 threads, so that the split is uneven (tasks of 1 and 2 column ranges), and a
        // product large enough for every thread; the sums of A += and A = are both checked.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        let (m, k, n) = (401, 257, 299);
        let (l, r, d0) = (lcg_mat(1, m, k), lcg_mat(2, k, n), lcg_mat(3, m, n));
        assert!(2 * m * k * n / MIN_TASK_FLOPS >= 3);
        for accum in [Accum::Replace, Accum::Add] {
            let mut want = d0.clone();
            matmul(want.as_mut(), accum, l.as_ref(), r.as_ref(), -0.7, Par::Seq);
            let mut got = d0.clone();
            pool.install(|| matmul_columns(got.as_mut(), accum, l.as_ref(), r.as_ref(), -0.7));
            let err = (&got - &want).norm_max() / want.norm_max();
            assert!(err < 1e-14, "{accum:?}: {err:e}");
            // A transposed right factor (the pseudo-inverse's U_k^T) splits the same way.
            let rt = r.transpose().to_owned();
            let mut got_t = d0.clone();
            pool.install(|| {
                matmul_columns(got_t.as_mut(), accum, l.as_ref(), rt.transpose(), -0.7)
            });
            assert!((&got_t - &want).norm_max() / want.norm_max() < 1e-14);
        }
        // A small product stays on one task (and still equals the sequential one).
        let (ls, rs) = (lcg_mat(4, 5, 4), lcg_mat(5, 4, 6));
        let mut got = Mat::zeros(5, 6);
        pool.install(|| {
            matmul_columns(got.as_mut(), Accum::Replace, ls.as_ref(), rs.as_ref(), 1.0)
        });
        assert!((&got - &ls * &rs).norm_max() < 1e-15);
    }
}
