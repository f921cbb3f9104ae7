//! The Koopman layer of the hierarchical controller (paper Fig. 1, Sec. VI-B): refine a nominal
//! command `u_o` into
//!
//! ```text
//! u_hat = argmin_{lo <= u <= hi}  sum_i w_i (pred_i(x, u) - r_i)^2 + sum_j rho_j (u_j - u_o,j)^2
//! ```
//!
//! where `pred(x, u) = Psi([x, u]) F` is a one-step prediction of the Koopman model (`F` = the
//! `n_out` leading columns of `K B`, or of `(K - dK) B` for the error-corrected model) and `r` the
//! target (e.g. the next reference pose).
//!
//! Solved by projected Gauss-Newton: the Jacobian `d pred / du = J_Psi[:, nx..]^T F` comes from the
//! dictionary's analytic Jacobian; each iteration solves the `nu x nu` normal equations on the
//! variables not held at a bound (nalgebra's Cholesky, a singular pivot substituted), projects
//! the step onto the box and backtracks (Armijo) until the cost decreases. Every buffer lives in
//! the struct: a call allocates nothing.

use nalgebra::{Cholesky, DMatrix, DVector};

use crate::dictionary::{AnyDictionary, Dictionary};
use crate::error::{check_finite, KoopError, Result};

/// Outcome of one refinement.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RefineInfo {
    /// Gauss-Newton iterations taken (accepted steps).
    pub iterations: usize,
    /// Cost at the returned input.
    pub cost: f64,
}

/// The refinement problem of one model; reusable across control steps.
#[derive(Clone, Debug)]
pub struct KoopmanRefiner {
    dict: AnyDictionary,
    q: usize,
    nx: usize,
    nu: usize,
    n_out: usize,
    /// Row-major `Q x n_out`.
    f: Vec<f64>,
    weights: Vec<f64>,
    rho: Vec<f64>,
    lo: Vec<f64>,
    hi: Vec<f64>,
    iters: usize,
    // scratch
    z: Vec<f64>,
    psi: Vec<f64>,
    jac: Vec<f64>,
    pred: Vec<f64>,
    /// Row-major `n_out x nu`: `d pred_i / d u_j`.
    dp: Vec<f64>,
    grad: Vec<f64>,
    hess: Vec<f64>,
    /// The `nu x nu` normal-equation matrix, factorized in place.
    normal: DMatrix<f64>,
    rhs: DVector<f64>,
    step: Vec<f64>,
    trial: Vec<f64>,
    free: Vec<usize>,
}

impl KoopmanRefiner {
    /// - `dict`: the model's dictionary on `z = [x, u]`, `nz = nx + nu`.
    /// - `f`: row-major `Q x n_out` prediction coefficients (`pred = Psi(z) F`), `n_out >= 1`.
    /// - `weights` (`n_out`), `rho` (`nu`): finite, `>= 0`.
    /// - `lo`, `hi` (`nu`): bounds on `u`, `lo <= hi`, not NaN (infinite = unbounded).
    /// - `iters >= 1`: maximal Gauss-Newton iterations.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        dict: AnyDictionary,
        f: &[f64],
        n_out: usize,
        nx: usize,
        weights: &[f64],
        rho: &[f64],
        lo: &[f64],
        hi: &[f64],
        iters: usize,
    ) -> Result<Self> {
        let (q, nz) = (dict.n_features(), dict.dim_z());
        if nx == 0 || nx >= nz {
            return Err(KoopError::InvalidArgument(format!(
                "nx must be in 1..{nz} (the dictionary has nz = {nz}), got {nx}"
            )));
        }
        let nu = nz - nx;
        if n_out == 0 {
            return Err(KoopError::Shape("F must have at least one column".into()));
        }
        if f.len() != q * n_out {
            return Err(KoopError::Shape(format!(
                "F must be {q} x {n_out} ({} values), got {}",
                q * n_out,
                f.len()
            )));
        }
        check_finite("F", f.iter().copied())?;
        if weights.len() != n_out {
            return Err(KoopError::Shape(format!(
                "weights must have {n_out} entries (one per column of F), got {}",
                weights.len()
            )));
        }
        if rho.len() != nu || lo.len() != nu || hi.len() != nu {
            return Err(KoopError::Shape(format!(
                "rho and the bounds must have nu = {nu} entries, got {}, {} and {}",
                rho.len(),
                lo.len(),
                hi.len()
            )));
        }
        check_finite("weights", weights.iter().copied())?;
        check_finite("rho", rho.iter().copied())?;
        if weights.iter().chain(rho).any(|&w| w < 0.0) {
            return Err(KoopError::InvalidArgument(
                "weights and rho must be >= 0".into(),
            ));
        }
        if lo.iter().chain(hi).any(|b| b.is_nan()) {
            return Err(KoopError::NonFinite("the bounds must not be NaN".into()));
        }
        if let Some(j) =
            (0..nu).find(|&j| lo[j] > hi[j] || lo[j] == f64::INFINITY || hi[j] == f64::NEG_INFINITY)
        {
            return Err(KoopError::InvalidArgument(format!(
                "bounds of input {j} are empty: [{}, {}]",
                lo[j], hi[j]
            )));
        }
        if iters == 0 {
            return Err(KoopError::InvalidArgument("iters must be >= 1".into()));
        }
        Ok(KoopmanRefiner {
            dict,
            q,
            nx,
            nu,
            n_out,
            f: f.to_vec(),
            weights: weights.to_vec(),
            rho: rho.to_vec(),
            lo: lo.to_vec(),
            hi: hi.to_vec(),
            iters,
            z: vec![0.0; nz],
            psi: vec![0.0; q],
            jac: vec![0.0; q * nz],
            pred: vec![0.0; n_out],
            dp: vec![0.0; n_out * nu],
            grad: vec![0.0; nu],
            hess: vec![0.0; nu * nu],
            normal: DMatrix::zeros(nu, nu),
            rhs: DVector::zeros(nu),
            step: vec![0.0; nu],
            trial: vec![0.0; nu],
            free: Vec::with_capacity(nu),
        })
    }

    pub fn nx(&self) -> usize {
        self.nx
    }
    pub fn nu(&self) -> usize {
        self.nu
    }
    pub fn n_out(&self) -> usize {
        self.n_out
    }

    /// `pred = Psi([x, u]) F` into `self.pred`, and `self.dp` if `with_jac`.
    fn evaluate(&mut self, x: &[f64], u: &[f64], with_jac: bool) {
        let (q, nx, nu, no) = (self.q, self.nx, self.nu, self.n_out);
        let nz = nx + nu;
        self.z[..nx].copy_from_slice(x);
        self.z[nx..].copy_from_slice(u);
        let jac = if with_jac {
            Some(&mut self.jac[..])
        } else {
            None
        };
        self.dict.eval(&self.z, &mut self.psi, jac, None);
        self.pred.fill(0.0);
        for r in 0..q {
            let p = self.psi[r];
            let row = &self.f[r * no..(r + 1) * no];
            for (o, c) in self.pred.iter_mut().zip(row) {
                *o += p * c;
            }
        }
        if with_jac {
            self.dp.fill(0.0);
            for r in 0..q {
                let jrow = &self.jac[r * nz + nx..r * nz + nz];
                if jrow.iter().all(|&v| v == 0.0) {
                    continue;
                }
                let frow = &self.f[r * no..(r + 1) * no];
                for (i, &fi) in frow.iter().enumerate() {
                    for (j, &dj) in jrow.iter().enumerate() {
                        self.dp[i * nu + j] += dj * fi;
                    }
                }
            }
        }
    }

    fn cost_at(&self, u: &[f64], u_o: &[f64], target: &[f64]) -> f64 {
        let mut c = 0.0;
        for i in 0..self.n_out {
            let r = self.pred[i] - target[i];
            c += self.weights[i] * r * r;
        }
        for j in 0..self.nu {
            let d = u[j] - u_o[j];
            c += self.rho[j] * d * d;
        }
        c
    }

    fn check(&self, x: &[f64], u: &[f64], what_u: &str) -> Result<()> {
        if x.len() != self.nx {
            return Err(KoopError::Shape(format!(
                "x must have nx = {} entries, got {}",
                self.nx,
                x.len()
            )));
        }
        if u.len() != self.nu {
            return Err(KoopError::Shape(format!(
                "{what_u} must have nu = {} entries, got {}",
                self.nu,
                u.len()
            )));
        }
        check_finite("x", x.iter().copied())?;
        check_finite(what_u, u.iter().copied())
    }

    /// The model's prediction `Psi([x, u]) F` (len `n_out`) into `out`.
    pub fn predict(&mut self, x: &[f64], u: &[f64], out: &mut [f64]) -> Result<()> {
        self.check(x, u, "u")?;
        if out.len() != self.n_out {
            return Err(KoopError::Shape(format!(
                "out must have {} entries",
                self.n_out
            )));
        }
        self.evaluate(x, u, false);
        out.copy_from_slice(&self.pred);
        Ok(())
    }

    /// The refined input for state `x` (nx), nominal input `u_o` (nu) and target (n_out), into
    /// `u` (nu). Starts from `u_o` clipped to the bounds.
    pub fn refine(
        &mut self,
        x: &[f64],
        u_o: &[f64],
        target: &[f64],
        u: &mut [f64],
    ) -> Result<RefineInfo> {
        self.check(x, u_o, "u_o")?;
        if target.len() != self.n_out {
            return Err(KoopError::Shape(format!(
                "target must have {} entries (one per column of F), got {}",
                self.n_out,
                target.len()
            )));
        }
        check_finite("target", target.iter().copied())?;
        if u.len() != self.nu {
            return Err(KoopError::Shape(format!(
                "u must have nu = {} entries",
                self.nu
            )));
        }
        let (nu, no) = (self.nu, self.n_out);
        for j in 0..nu {
            u[j] = u_o[j].clamp(self.lo[j], self.hi[j]);
        }
        self.evaluate(x, u, true);
        let mut cost = self.cost_at(u, u_o, target);
        let mut iterations = 0;
        for _ in 0..self.iters {
            // Gradient (half of it) and Gauss-Newton Hessian of the cost.
            for j in 0..nu {
                let mut g = self.rho[j] * (u[j] - u_o[j]);
                for i in 0..no {
                    g += self.weights[i] * self.dp[i * nu + j] * (self.pred[i] - target[i]);
                }
                self.grad[j] = g;
                for k in 0..nu {
                    let mut h = if j == k { self.rho[j] } else { 0.0 };
                    for i in 0..no {
                        h += self.weights[i] * self.dp[i * nu + j] * self.dp[i * nu + k];
                    }
                    self.hess[j * nu + k] = h;
                }
            }
            // Variables held at a bound by a gradient pointing outwards stay fixed.
            self.free.clear();
            for j in 0..nu {
                let at_lo = u[j] <= self.lo[j] && self.grad[j] > 0.0;
                let at_hi = u[j] >= self.hi[j] && self.grad[j] < 0.0;
                if !(at_lo || at_hi) {
                    self.free.push(j);
                }
            }
            if self.free.is_empty() || self.free.iter().all(|&j| self.grad[j] == 0.0) {
                break;
            }
            self.solve_free();
            // Projected backtracking line search.
            let mut alpha = 1.0;
            let mut accepted = false;
            for _ in 0..40 {
                let mut dec = 0.0;
                for j in 0..nu {
                    self.trial[j] = (u[j] + alpha * self.step[j]).clamp(self.lo[j], self.hi[j]);
                    dec += self.grad[j] * (self.trial[j] - u[j]);
                }
                let trial = std::mem::take(&mut self.trial);
                self.evaluate(x, &trial, false);
                let c = self.cost_at(&trial, u_o, target);
                self.trial = trial;
                // `dec` is half the directional derivative (grad is half the gradient).
                if c <= cost + 2e-4 * dec && c.is_finite() {
                    cost = c;
                    accepted = true;
                    break;
                }
                alpha *= 0.5;
            }
            if !accepted {
                self.evaluate(x, u, false);
                break;
            }
            let mut moved = 0.0f64;
            for j in 0..nu {
                moved = moved.max((self.trial[j] - u[j]).abs() / (1.0 + u[j].abs()));
                u[j] = self.trial[j];
            }
            iterations += 1;
            if moved <= 1e-15 {
                break;
            }
            self.evaluate(x, u, true);
        }
        if !u.iter().all(|v| v.is_finite()) || !cost.is_finite() {
            return Err(KoopError::Numerical(
                "the refinement produced a non-finite input".into(),
            ));
        }
        Ok(RefineInfo { iterations, cost })
    }

    /// Solves `H_ff step_f = -grad_f` on the free variables, step 0 on the others: the fixed
    /// variables' rows and columns are replaced by the identity (and their gradient by 0), so the
    /// system keeps its `nu x nu` size and nalgebra's Cholesky runs on the struct's own buffer.
    /// A zero or negative pivot (a singular Gauss-Newton matrix with `rho = 0`) is replaced by a
    /// tiny positive one; the projected line search then guards the step.
    fn solve_free(&mut self) {
        let nu = self.nu;
        let mut h = std::mem::replace(&mut self.normal, DMatrix::zeros(0, 0));
        let mut scale = 0.0f64;
        for j in 0..nu {
            let fj = self.free.contains(&j);
            self.rhs[j] = if fj { -self.grad[j] } else { 0.0 };
            for k in 0..nu {
                let fk = self.free.contains(&k);
                h[(j, k)] = match (fj && fk, j == k) {
                    (true, _) => self.hess[j * nu + k],
                    (false, true) => 1.0,
                    (false, false) => 0.0,
                };
            }
            scale = scale.max(h[(j, j)].abs());
        }
        let tiny = 1e-14 * scale.max(f64::MIN_POSITIVE);
        match Cholesky::new_with_substitute(h, tiny) {
            Some(chol) => {
                chol.solve_mut(&mut self.rhs);
                self.normal = chol.unpack_dirty();
                for j in 0..nu {
                    self.step[j] = self.rhs[j];
                }
            }
            None => {
                // Only NaN gets here (checked inputs make it unreachable); take no step.
                self.normal = DMatrix::zeros(nu, nu);
                self.step.fill(0.0);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dictionary::Trigonometric;

    /// A unicycle-like model on `z = [x, y, theta, v, omega]` with the dictionary
    /// `[1, z, sin th, cos th, v sin th, v cos th, w sin th, w cos th]` (Q = 12): outputs x, y, th.
    fn unicycle() -> (AnyDictionary, Vec<f64>) {
        let d: AnyDictionary = Trigonometric::new(5, vec![2], vec![3, 4]).unwrap().into();
        let q = d.n_features();
        let mut f = vec![0.0; q * 3];
        let h = 0.1;
        // x' = x + h v cos th - 0.3 h w sin th ; y' = y + h v sin th + 0.2 h w cos th; th' = th + h w
        f[3] = 1.0; // psi[1] = x -> out 0
        f[2 * 3 + 1] = 1.0; // psi[2] = y -> out 1
        f[3 * 3 + 2] = 1.0; // psi[3] = th -> out 2
        f[5 * 3 + 2] = h; // psi[5] = w -> th
        f[9 * 3] = h; // v cos th -> x
        f[8 * 3 + 1] = h; // v sin th -> y
        f[10 * 3] = -0.3 * h; // w sin th -> x
        f[11 * 3 + 1] = 0.2 * h; // w cos th -> y
        f[3] = 1.0;
        (d, f)
    }

    fn f_cols(f: &[f64], q: usize, cols: &[usize]) -> Vec<f64> {
        let mut out = Vec::with_capacity(q * cols.len());
        for r in 0..q {
            for &c in cols {
                out.push(f[r * 3 + c]);
            }
        }
        out
    }

    #[test]
    fn meets_a_reachable_target_exactly_without_regularization() {
        let (d, f) = unicycle();
        let q = d.n_features();
        let f2 = f_cols(&f, q, &[0, 1]);
        let mut r = KoopmanRefiner::new(
            d,
            &f2,
            2,
            3,
            &[1.0, 1.0],
            &[0.0, 0.0],
            &[-1.0, -3.0],
            &[1.0, 3.0],
            50,
        )
        .unwrap();
        let x = [0.3, -0.2, 0.7];
        for u_star in [[0.4, 0.9], [-0.6, -2.1], [0.95, 0.1]] {
            let mut target = [0.0; 2];
            r.predict(&x, &u_star, &mut target).unwrap();
            let mut u = [0.0; 2];
            let info = r.refine(&x, &[0.0, 0.0], &target, &mut u).unwrap();
            for j in 0..2 {
                assert!(
                    (u[j] - u_star[j]).abs() < 1e-8,
                    "u = {u:?}, u* = {u_star:?}, {info:?}"
                );
            }
            assert!(info.cost < 1e-20);
        }
    }

    #[test]
    fn matches_a_grid_search_with_regularization_and_bounds() {
        let (d, f) = unicycle();
        let mut r = KoopmanRefiner::new(
            d,
            &f,
            3,
            3,
            &[1.0, 1.0, 0.3],
            &[0.02, 0.005],
            &[-0.2, -1.0],
            &[0.8, 1.0],
            30,
        )
        .unwrap();
        let cases = [
            ([0.0, 0.0, 0.3], [0.2, 0.1], [0.05, 0.02, 0.35]),
            ([1.0, 0.5, -2.0], [0.6, -0.5], [0.9, 0.4, -2.2]),
            ([0.0, 0.0, 0.0], [0.5, 0.0], [0.3, 0.0, 0.5]), // pushes both inputs onto bounds
        ];
        for (x, uo, t) in cases {
            let mut u = [0.0; 2];
            let info = r.refine(&x, &uo, &t, &mut u).unwrap();
            let mut best = (f64::INFINITY, [0.0; 2]);
            let n = 1000;
            let mut p = [0.0; 3];
            for a in 0..=n {
                for b in 0..=n {
                    let uu = [
                        -0.2 + a as f64 * 1.0 / n as f64,
                        -1.0 + b as f64 * 2.0 / n as f64,
                    ];
                    r.predict(&x, &uu, &mut p).unwrap();
                    let c = (p[0] - t[0]).powi(2)
                        + (p[1] - t[1]).powi(2)
                        + 0.3 * (p[2] - t[2]).powi(2)
                        + 0.02 * (uu[0] - uo[0]).powi(2)
                        + 0.005 * (uu[1] - uo[1]).powi(2);
                    if c < best.0 {
                        best = (c, uu);
                    }
                }
            }
            assert!(info.cost <= best.0 + 1e-12, "{info:?} vs grid {best:?}");
            for j in 0..2 {
                assert!(
                    (u[j] - best.1[j]).abs() < 3e-3,
                    "u = {u:?} grid = {:?}",
                    best.1
                );
            }
        }
    }

    #[test]
    fn validates_inputs() {
        let (d, f) = unicycle();
        let q = d.n_features();
        let mk = |f: &[f64], no: usize, w: &[f64], lo: &[f64], hi: &[f64]| {
            KoopmanRefiner::new(d.clone(), f, no, 3, w, &[0.1, 0.1], lo, hi, 5).map(|_| ())
        };
        assert!(matches!(
            mk(&f[..q * 3 - 1], 3, &[1.0; 3], &[-1.0; 2], &[1.0; 2]),
            Err(KoopError::Shape(_))
        ));
        assert!(matches!(
            mk(&f, 3, &[1.0; 2], &[-1.0; 2], &[1.0; 2]),
            Err(KoopError::Shape(_))
        ));
        assert!(matches!(
            mk(&f, 3, &[1.0, -1.0, 1.0], &[-1.0; 2], &[1.0; 2]),
            Err(KoopError::InvalidArgument(_))
        ));
        assert!(matches!(
            mk(&f, 3, &[1.0; 3], &[1.0; 2], &[-1.0; 2]),
            Err(KoopError::InvalidArgument(_))
        ));
        assert!(matches!(
            mk(&f, 3, &[1.0; 3], &[f64::NAN; 2], &[1.0; 2]),
            Err(KoopError::NonFinite(_))
        ));
        let mut r =
            KoopmanRefiner::new(d, &f, 3, 3, &[1.0; 3], &[0.1; 2], &[-1.0; 2], &[1.0; 2], 5)
                .unwrap();
        let mut u = [0.0; 2];
        assert!(matches!(
            r.refine(&[0.0, f64::NAN, 0.0], &[0.0; 2], &[0.0; 3], &mut u),
            Err(KoopError::NonFinite(_))
        ));
        assert!(matches!(
            r.refine(&[0.0; 3], &[0.0; 2], &[0.0; 2], &mut u),
            Err(KoopError::Shape(_))
        ));
        assert!(matches!(
            r.refine(&[0.0; 2], &[0.0; 2], &[0.0; 3], &mut u),
            Err(KoopError::Shape(_))
        ));
    }
}
