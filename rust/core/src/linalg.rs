//! The (pseudo-)inverse of the symmetric Gram matrix `G` and its first derivative.

use std::sync::OnceLock;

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

/// `H = pinv(G)` (or the Tikhonov inverse) with what its derivative needs, held as the kept
/// eigenvectors `U_k` (Q x r) and the inverted values `w_k` (`1 / s_k`, or `1 / (s_k + alpha)`), so
/// `H = U_k diag(w) U_k^T`. A fit needs only `K = H A`, which [`GramInverse::times`] forms as
/// `(U_k diag(w)) (U_k^T A)`: at `Q = 806` with rank 281 that is 0.7 GFLOP against 1.8 for `H`,
/// `N` and `H A`. `H` and `N` themselves (for the derivatives) are formed on first use.
#[derive(Clone, Debug)]
pub struct GramInverse {
    kept: Mat<f64>,
    weights: Vec<f64>,
    h: OnceLock<Mat<f64>>,
    null_projector: OnceLock<Mat<f64>>,
    /// Eigenvalues of `G` (its singular values), in nonincreasing order.
    pub singular_values: Vec<f64>,
    pub rank: usize,
    pub regularization: Regularization,
}

/// The value of `cell`, formed by `make` on first use (a failed `make` leaves it empty). Two
/// threads racing here both form it; the bits are the same and one copy is kept.
fn formed(cell: &OnceLock<Mat<f64>>, make: impl FnOnce() -> Result<Mat<f64>>) -> Result<&Mat<f64>> {
    if let Some(m) = cell.get() {
        return Ok(m);
    }
    let m = make()?;
    Ok(cell.get_or_init(|| m))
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
        // The eigenvectors and faer's workspace and the kept eigenvectors (an upper bound; `H`
        // and `N` are checked when they are formed).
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
        // The kept eigenpairs and their weights: H = U_k diag(w) U_k^T, N = I - U_k U_k^T.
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
        // Every buffer is allocated fallibly: an address-space limit gives ResourceLimit.
        let what = "the pseudo-inverse of G";
        let r = keep.len();
        let mut kept = guard::try_zeros(q, r, what)?;
        for (c, &k) in keep.iter().enumerate() {
            kept.col_mut(c).copy_from(u.col(k));
        }
        let rank = match reg {
            Regularization::Pinv { .. } => r,
            Regularization::Tikhonov { .. } if drop_nonpositive => r,
            Regularization::Tikhonov { .. } => q,
        };
        Ok((
            GramInverse {
                kept,
                weights: inv,
                h: OnceLock::new(),
                null_projector: OnceLock::new(),
                singular_values: sv,
                rank,
                regularization: reg,
            },
            n_nonpositive,
        ))
    }

    fn n_features(&self) -> usize {
        self.kept.nrows()
    }

    /// `U_k diag(w)` (Q x r).
    fn scaled_kept(&self, what: &str) -> Result<Mat<f64>> {
        let (q, r) = (self.kept.nrows(), self.kept.ncols());
        let mut us = guard::try_zeros(q, r, what)?;
        for c in 0..r {
            let w = self.weights[c];
            for (d, s) in us.col_mut(c).iter_mut().zip(self.kept.col(c).iter()) {
                *d = s * w;
            }
        }
        Ok(us)
    }

    /// `H = pinv(G)` (Q x Q; or the Tikhonov inverse), formed on first use.
    pub fn h(&self) -> Result<&Mat<f64>> {
        formed(&self.h, || {
            let what = "the pseudo-inverse H of G";
            let q = self.n_features();
            guard::check(what, guard::f64_bytes(&[2, q, q]), &format!("Q = {q}"), "")?;
            let us = self.scaled_kept(what)?;
            let mut h = guard::try_zeros(q, q, what)?;
            matmul_columns(
                h.as_mut(),
                Accum::Replace,
                us.as_ref(),
                self.kept.transpose(),
                1.0,
            );
            Ok(h)
        })
    }

    /// Whether `pinv(G)` truncates (a `Pinv` with rank below `Q`): then the derivative has the
    /// null-space terms and [`GramInverse::null_projector`] is `Some`.
    pub fn has_null_space(&self) -> bool {
        matches!(self.regularization, Regularization::Pinv { .. })
            && self.kept.ncols() < self.n_features()
    }

    /// `N = I - G G+ = I - U_k U_k^T`, the projector on the null space of `G` (Q x Q), formed on
    /// first use; `None` when `G` is inverted in full.
    pub fn null_projector(&self) -> Result<Option<&Mat<f64>>> {
        if !self.has_null_space() {
            return Ok(None);
        }
        formed(&self.null_projector, || {
            let what = "the null-space projector of G";
            let q = self.n_features();
            guard::check(what, guard::f64_bytes(&[q, q]), &format!("Q = {q}"), "")?;
            let mut n = guard::try_zeros(q, q, what)?;
            for i in 0..q {
                n[(i, i)] = 1.0;
            }
            let uk = self.kept.as_ref();
            matmul_columns(n.as_mut(), Accum::Add, uk, uk.transpose(), -1.0);
            Ok(n)
        })
        .map(Some)
    }

    /// `H A` (`K = pinv(G) A` of a fit) as `(U_k diag(w)) (U_k^T A)`, on every core
    /// ([`matmul_columns`]), its buffers allocated fallibly.
    pub fn times(&self, a: MatRef<'_, f64>, what: &str) -> Result<Mat<f64>> {
        let (q, r) = (self.kept.nrows(), self.kept.ncols());
        let mut ka = guard::try_zeros(r, a.ncols(), what)?;
        matmul_columns(ka.as_mut(), Accum::Replace, self.kept.transpose(), a, 1.0);
        let us = self.scaled_kept(what)?;
        let mut k = guard::try_zeros(q, a.ncols(), what)?;
        matmul_columns(k.as_mut(), Accum::Replace, us.as_ref(), ka.as_ref(), 1.0);
        Ok(k)
    }

    /// `d(pinv G)` for a symmetric `dG` (Golub-Pereyra, with `G` and `dG` symmetric):
    /// `-H dG H + H H dG N + N dG H H`, `N = I - G G+`.
    pub fn derivative(&self, dg: MatRef<'_, f64>) -> Result<Mat<f64>> {
        let h = self.h()?.as_ref();
        // Callers check the memory of their Q x Q temporaries (see `delta_koopman_from_gram`).
        let mut d = -(h * dg * h);
        if let Some(n) = self.null_projector()? {
            let hh = h * h;
            let t = &hh * dg * n;
            d += &t + t.transpose();
        }
        Ok(d)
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

    #[test]
    fn the_inverse_from_its_factors_is_the_pseudo_inverse() {
        // G = X^T X of rank 23 < 40: K = H A formed from the factors, H and N formed on first
        // use, against nalgebra's SVD pseudo-inverse (an independent algorithm).
        let (m, n, r) = (90, 40, 23);
        let x = lcg_mat(21, m, r) * lcg_mat(22, r, n);
        let g = x.transpose() * &x;
        let a = lcg_mat(23, n, n);
        let inv = GramInverse::new(g.as_ref(), Regularization::Pinv { rcond: 1e-10 }).unwrap();
        assert_eq!(inv.rank, r);
        assert!(inv.has_null_space());
        let gn = nalgebra::DMatrix::from_fn(n, n, |i, j| g[(i, j)]);
        let eps = 1e-10 * gn.norm();
        let want = gn.pseudo_inverse(eps).unwrap();
        let want = Mat::from_fn(n, n, |i, j| want[(i, j)]);
        let h = inv.h().unwrap();
        assert!((h - &want).norm_max() <= 1e-9 * want.norm_max());
        // The same H on the second call (formed once), and K = H A from the factors.
        assert!(std::ptr::eq(h, inv.h().unwrap()));
        let k = inv.times(a.as_ref(), "K").unwrap();
        assert!((&k - &want * &a).norm_max() <= 1e-9 * (&want * &a).norm_max());
        // N = I - G G+: the projector on the null space of G.
        let nproj = inv.null_projector().unwrap().unwrap();
        let ggp = &g * &want;
        let id = Mat::<f64>::identity(n, n);
        assert!((nproj - (&id - &ggp)).norm_max() <= 1e-9);
        assert!((nproj * &g).norm_max() <= 1e-9 * g.norm_max());
        // A clone taken before either was formed forms the same bits.
        let fresh = GramInverse::new(g.as_ref(), Regularization::Pinv { rcond: 1e-10 }).unwrap();
        let copy = fresh.clone();
        assert_eq!(copy.h().unwrap(), inv.h().unwrap());
        // Tikhonov inverts in full: no null space, (G + alpha I) H = I.
        let alpha = 0.3;
        let tik = GramInverse::new(g.as_ref(), Regularization::Tikhonov { alpha }).unwrap();
        assert!(!tik.has_null_space() && tik.null_projector().unwrap().is_none());
        let shifted = &g + &id * faer::Scale(alpha);
        assert!((&shifted * tik.h().unwrap() - &id).norm_max() <= 1e-10);
        let kt = tik.times(a.as_ref(), "K").unwrap();
        assert!((&shifted * &kt - &a).norm_max() <= 1e-10 * a.norm_max());
    }

    #[test]
    fn the_patched_gemm_agrees_with_a_plain_sum_across_depth_blocks() {
        // The vendored GEMM backend runs its AVX2 f64 kernel in depth blocks of 1024 (see
        // rust/vendor/private-gemm-x86/KOOPFAST.md): depths just below, at and above one and two
        // blocks, rows not a multiple of the 12-row kernel, full and lower-triangle products
        // (the fit's `G`), on one thread and on a pool of 2, against a plain sum.
        use faer::linalg::matmul::triangular::{matmul as tri, BlockStructure};
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let n = 61;
        for depth in [511, 1023, 1024, 1025, 2049] {
            let x = lcg_mat(31 + depth as u64, depth, n);
            let y = lcg_mat(32 + depth as u64, depth, n);
            let plain = |l: &Mat<f64>, r: &Mat<f64>, i: usize, j: usize| -> f64 {
                (0..depth).map(|k| l[(k, i)] * r[(k, j)]).sum()
            };
            for par in [Par::Seq, Par::rayon(2)] {
                let mut a = Mat::<f64>::zeros(n, n);
                let mut g = Mat::<f64>::zeros(n, n);
                pool.install(|| {
                    matmul(
                        a.as_mut(),
                        Accum::Replace,
                        x.transpose(),
                        y.as_ref(),
                        1.0,
                        par,
                    );
                    tri(
                        g.as_mut(),
                        BlockStructure::TriangularLower,
                        Accum::Replace,
                        x.transpose(),
                        BlockStructure::Rectangular,
                        x.as_ref(),
                        BlockStructure::Rectangular,
                        1.0,
                        par,
                    );
                });
                for j in 0..n {
                    for i in 0..n {
                        let want = plain(&x, &y, i, j);
                        assert!(
                            (a[(i, j)] - want).abs() <= 1e-12 * depth as f64,
                            "A {depth}"
                        );
                        if i >= j {
                            let want = plain(&x, &x, i, j);
                            assert!(
                                (g[(i, j)] - want).abs() <= 1e-12 * depth as f64,
                                "G {depth}"
                            );
                        }
                    }
                }
            }
        }
    }
}
