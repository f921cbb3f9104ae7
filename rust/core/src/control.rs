//! The Koopman layer of the hierarchical controller (paper Fig. 1, Sec. VI-B): refine a nominal
//! command `u_o` into the input that, held for `H` holds, brings the model's state closest to a
//! target (the reference `H` holds ahead):
//!
//! ```text
//! u_hat = argmin_{lo <= u <= hi}  sum_i w_i (x^(H)_i(x, u) - r_i)^2 + sum_j rho_j (u_j - u_o,j)^2
//! x^(0) = x,   x^(k+1) = Psi([x^(k), u]) F
//! ```
//!
//! `F` (Q x nx) is the state part of `K B` (or of `(K - dK) B` for the error-corrected model).
//! `H = 1` is the one-step layer. Holding the input over several holds makes the layer aim at
//! where the robot can be, not where a single 0.1 s hold can take it.
//!
//! Solved by projected Gauss-Newton. The Jacobian of the rollout follows the chain rule through
//! the holds, `S_0 = 0`, `S_k+1 = F^T (J_x(z_k) S_k + J_u(z_k))` with `S_k = dx^(k)/du` (nx x nu)
//! and `J` the dictionary's analytic Jacobian at `z_k = [x^(k), u]`. Each iteration solves the
//! `nu x nu` normal equations on the variables not held at a bound (nalgebra's Cholesky, a
//! singular pivot substituted), projects the step onto the box and backtracks (Armijo) until the
//! cost decreases. Every buffer lives in the struct: a call allocates nothing.

use nalgebra::{Cholesky, DMatrix, DVector};

use crate::dictionary::{AnyDictionary, Dictionary};
use crate::error::{check_finite, KoopError, Result};

/// The iteration stops once the Gauss-Newton step moves no input by more than this, relative to
/// `1 + |u_j|` (the remaining error is then of that order, far below any actuator's resolution).
const STEP_TOL: f64 = 1e-10;
/// ... or once the decrease of the cost it predicts is below this fraction of the cost (the
/// rounding error of the cost itself is a few 1e-16 of it).
const DECREASE_TOL: f64 = 1e-13;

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
    horizon: usize,
    /// Row-major `Q x nx`: `x^(k+1) = Psi(z_k) F`.
    f: Vec<f64>,
    weights: Vec<f64>,
    rho: Vec<f64>,
    lo: Vec<f64>,
    hi: Vec<f64>,
    iters: usize,
    // scratch
    z: Vec<f64>,
    psi: Vec<f64>,
    /// Row-major `Q x nz` dictionary Jacobian at `z_k`.
    jac: Vec<f64>,
    /// Row-major `Q x nu`: `J_x S_k + J_u`.
    chain: Vec<f64>,
    /// `x^(k)` during the rollout, then `x^(H)`.
    state: Vec<f64>,
    next: Vec<f64>,
    /// Row-major `nx x nu`: `S_k = d x^(k) / d u` during the rollout, then `S_H`.
    sens: Vec<f64>,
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
    /// - `f`: row-major `Q x nx` state-prediction coefficients (`x+ = Psi(z) F`).
    /// - `horizon >= 1`: holds `H` the input is held for; the target is `x^(H)`.
    /// - `weights` (`nx`), `rho` (`nu`): finite, `>= 0`.
    /// - `lo`, `hi` (`nu`): bounds on `u`, `lo <= hi`, not NaN (infinite = unbounded).
    /// - `iters >= 1`: maximal Gauss-Newton iterations.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        dict: AnyDictionary,
        f: &[f64],
        nx: usize,
        horizon: usize,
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
        if f.len() != q * nx {
            return Err(KoopError::Shape(format!(
                "F must be Q x nx = {q} x {nx} ({} values, the state columns of K B), got {}",
                q * nx,
                f.len()
            )));
        }
        check_finite("F", f.iter().copied())?;
        if horizon == 0 {
            return Err(KoopError::InvalidArgument(
                "horizon must be >= 1 (holds the input is held for)".into(),
            ));
        }
        if weights.len() != nx {
            return Err(KoopError::Shape(format!(
                "weights must have nx = {nx} entries (one per state), got {}",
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
            horizon,
            f: f.to_vec(),
            weights: weights.to_vec(),
            rho: rho.to_vec(),
            lo: lo.to_vec(),
            hi: hi.to_vec(),
            iters,
            z: vec![0.0; nz],
            psi: vec![0.0; q],
            jac: vec![0.0; q * nz],
            chain: vec![0.0; q * nu],
            state: vec![0.0; nx],
            next: vec![0.0; nx],
            sens: vec![0.0; nx * nu],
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
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// The rollout `x^(H)` into `self.state`, and `S_H = dx^(H)/du` into `self.sens` if
    /// `with_jac`.
    fn evaluate(&mut self, x: &[f64], u: &[f64], with_jac: bool) {
        let (q, nx, nu) = (self.q, self.nx, self.nu);
        let nz = nx + nu;
        self.state.copy_from_slice(x);
        self.z[nx..].copy_from_slice(u);
        if with_jac {
            self.sens.fill(0.0);
        }
        for k in 0..self.horizon {
            self.z[..nx].copy_from_slice(&self.state);
            let jac = if with_jac {
                Some(&mut self.jac[..])
            } else {
                None
            };
            self.dict.eval(&self.z, &mut self.psi, jac, None);
            self.next.fill(0.0);
            for r in 0..q {
                let p = self.psi[r];
                let row = &self.f[r * nx..(r + 1) * nx];
                for (o, c) in self.next.iter_mut().zip(row) {
                    *o += p * c;
                }
            }
            if with_jac {
                // chain = J_x S_k + J_u (S_0 = 0), then S_k+1 = F^T chain.
                for r in 0..q {
                    let jrow = &self.jac[r * nz..(r + 1) * nz];
                    let crow = &mut self.chain[r * nu..(r + 1) * nu];
                    crow.copy_from_slice(&jrow[nx..]);
                    if k > 0 {
                        for (i, &ji) in jrow[..nx].iter().enumerate() {
                            if ji != 0.0 {
                                let srow = &self.sens[i * nu..(i + 1) * nu];
                                for (c, s) in crow.iter_mut().zip(srow) {
                                    *c += ji * s;
                                }
                            }
                        }
                    }
                }
                self.sens.fill(0.0);
                for r in 0..q {
                    let crow = &self.chain[r * nu..(r + 1) * nu];
                    if crow.iter().all(|&v| v == 0.0) {
                        continue;
                    }
                    let frow = &self.f[r * nx..(r + 1) * nx];
                    for (i, &fi) in frow.iter().enumerate() {
                        let srow = &mut self.sens[i * nu..(i + 1) * nu];
                        for (s, c) in srow.iter_mut().zip(crow) {
                            *s += fi * c;
                        }
                    }
                }
            }
            std::mem::swap(&mut self.state, &mut self.next);
        }
    }

    fn cost_at(&self, u: &[f64], u_o: &[f64], target: &[f64]) -> f64 {
        let mut c = 0.0;
        for i in 0..self.nx {
            let r = self.state[i] - target[i];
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

    /// The model's state after holding `u` for `H` holds from `x`, `x^(H)` (len `nx`), into
    /// `out`; with `jac` (len `nx * nu`, row-major) also `d x^(H) / d u`.
    pub fn rollout(
        &mut self,
        x: &[f64],
        u: &[f64],
        out: &mut [f64],
        jac: Option<&mut [f64]>,
    ) -> Result<()> {
        self.check(x, u, "u")?;
        if out.len() != self.nx {
            return Err(KoopError::Shape(format!(
                "out must have nx = {} entries, got {}",
                self.nx,
                out.len()
            )));
        }
        if let Some(j) = &jac {
            if j.len() != self.nx * self.nu {
                return Err(KoopError::Shape(format!(
                    "jac must have nx * nu = {} entries, got {}",
                    self.nx * self.nu,
                    j.len()
                )));
            }
        }
        self.evaluate(x, u, jac.is_some());
        out.copy_from_slice(&self.state);
        if let Some(j) = jac {
            j.copy_from_slice(&self.sens);
        }
        Ok(())
    }

    /// The refined input for state `x` (nx), nominal input `u_o` (nu) and target (nx), into
    /// `u` (nu). Starts from `u_o` clipped to the bounds.
    pub fn refine(
        &mut self,
        x: &[f64],
        u_o: &[f64],
        target: &[f64],
        u: &mut [f64],
    ) -> Result<RefineInfo> {
        self.check(x, u_o, "u_o")?;
        if target.len() != self.nx {
            return Err(KoopError::Shape(format!(
                "target must have nx = {} entries (one per state), got {}",
                self.nx,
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
        let (nx, nu) = (self.nx, self.nu);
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
                for i in 0..nx {
                    g += self.weights[i] * self.sens[i * nu + j] * (self.state[i] - target[i]);
                }
                self.grad[j] = g;
                for k in 0..nu {
                    let mut h = if j == k { self.rho[j] } else { 0.0 };
                    for i in 0..nx {
                        h += self.weights[i] * self.sens[i * nu + j] * self.sens[i * nu + k];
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
            // Converged once the Gauss-Newton correction is negligible, in the inputs or in the
            // decrease it predicts (`-grad . step`, the model's decrease of the cost): further
            // iterations would only chase rounding errors, and their line search would fail
            // after many halvings.
            let mut largest = 0.0f64;
            let mut predicted = 0.0;
            for j in 0..nu {
                largest = largest.max(self.step[j].abs() / (1.0 + u[j].abs()));
                predicted -= self.grad[j] * self.step[j];
            }
            if largest <= STEP_TOL || predicted <= DECREASE_TOL * cost {
                break;
            }
            // Projected backtracking line search, down to steps of STEP_TOL.
            let mut alpha = 1.0;
            let mut accepted = false;
            while alpha * largest > STEP_TOL {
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
                break;
            }
            u.copy_from_slice(&self.trial);
            iterations += 1;
            self.evaluate(x, u, true);
        }
        if !u.iter().all(|v| v.is_finite()) || !cost.is_finite() {
            return Err(KoopError::Numerical(format!(
                "the refinement produced a non-finite input or cost (the model's {}-hold rollout \
                 diverges from this state)",
                self.horizon
            )));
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
    use crate::dictionary::{Concat, Polynomial, Trigonometric};

    /// A unicycle-like model on `z = [x, y, theta, v, omega]` with the dictionary
    /// `[1, z, sin th, cos th, v sin th, v cos th, w sin th, w cos th]` (Q = 12), row-major
    /// `Q x 3` (x, y, theta); nonlinear in theta, so the rollout's chain rule is exercised.
    fn unicycle() -> (AnyDictionary, Vec<f64>) {
        let d: AnyDictionary = Trigonometric::new(5, vec![2], vec![3, 4]).unwrap().into();
        let q = d.n_features();
        let mut f = vec![0.0; q * 3];
        let h = 0.1;
        // x' = x + h v cos th - 0.3 h w sin th ; y' = y + h v sin th + 0.2 h w cos th;
        // th' = 0.98 th + h w + 0.05 sin th
        f[3] = 1.0; // psi[1] = x -> out 0
        f[2 * 3 + 1] = 1.0; // psi[2] = y -> out 1
        f[3 * 3 + 2] = 0.98; // psi[3] = th -> out 2
        f[5 * 3 + 2] = h; // psi[5] = w -> th
        f[6 * 3 + 2] = 0.05; // sin th -> th
        f[9 * 3] = h; // v cos th -> x
        f[8 * 3 + 1] = h; // v sin th -> y
        f[10 * 3] = -0.3 * h; // w sin th -> x
        f[11 * 3 + 1] = 0.2 * h; // w cos th -> y
        (d, f)
    }

    /// Naive rollout: `H` plain one-step predictions `Psi([x, u]) F` from the dictionary's values.
    fn naive_rollout(d: &AnyDictionary, f: &[f64], x: &[f64], u: &[f64], h: usize) -> Vec<f64> {
        let (q, nx) = (d.n_features(), x.len());
        let mut s = x.to_vec();
        let mut psi = vec![0.0; q];
        for _ in 0..h {
            let z: Vec<f64> = s.iter().chain(u).copied().collect();
            d.eval(&z, &mut psi, None, None);
            s = (0..nx)
                .map(|i| (0..q).map(|r| psi[r] * f[r * nx + i]).sum())
                .collect();
        }
        s
    }

    fn refiner(h: usize, w: &[f64], rho: &[f64], lo: &[f64], hi: &[f64]) -> KoopmanRefiner {
        let (d, f) = unicycle();
        KoopmanRefiner::new(d, &f, 3, h, w, rho, lo, hi, 50).unwrap()
    }

    #[test]
    fn rollout_matches_repeated_one_step_predictions() {
        let (d, f) = unicycle();
        for h in [1, 2, 3, 7] {
            let mut r = refiner(h, &[1.0; 3], &[0.0; 2], &[-1.0; 2], &[1.0; 2]);
            let (x, u) = ([0.3, -0.2, 0.7], [0.4, -0.9]);
            let mut out = [0.0; 3];
            r.rollout(&x, &u, &mut out, None).unwrap();
            let want = naive_rollout(&d, &f, &x, &u, h);
            for i in 0..3 {
                assert!(
                    (out[i] - want[i]).abs() < 1e-14,
                    "H = {h}: {out:?} vs {want:?}"
                );
            }
        }
    }

    #[test]
    fn rollout_jacobian_matches_finite_differences() {
        // Also on a polynomial-plus-trigonometric dictionary, where J_x has many nonzeros.
        let (du, fu) = unicycle();
        let dc: AnyDictionary = Concat::new(vec![
            Polynomial::new(5, 2).unwrap().into(),
            Trigonometric::new(5, vec![2], vec![3, 4]).unwrap().into(),
        ])
        .unwrap()
        .into();
        let qc = dc.n_features();
        let mut fc = vec![0.0; qc * 3];
        for (k, v) in fc.iter_mut().enumerate() {
            // Small pseudo-random coefficients keep the rollout bounded.
            *v = 0.03 * ((k as f64 * 0.7548776662).fract() - 0.5);
        }
        for i in 0..3 {
            fc[(1 + i) * 3 + i] += 1.0; // identity on the state part of [1, z, ...]
        }
        for (d, f) in [(du, fu), (dc, fc)] {
            for h in [1, 3, 5] {
                let mut r = KoopmanRefiner::new(
                    d.clone(),
                    &f,
                    3,
                    h,
                    &[1.0; 3],
                    &[0.0; 2],
                    &[-1.0; 2],
                    &[1.0; 2],
                    5,
                )
                .unwrap();
                let (x, u) = ([0.3, -0.2, 0.7], [0.4, -0.9]);
                let (mut out, mut jac) = ([0.0; 3], [0.0; 6]);
                r.rollout(&x, &u, &mut out, Some(&mut jac)).unwrap();
                let e = 1e-6;
                for j in 0..2 {
                    let (mut up, mut um) = (u, u);
                    up[j] += e;
                    um[j] -= e;
                    let p = naive_rollout(&d, &f, &x, &up, h);
                    let m = naive_rollout(&d, &f, &x, &um, h);
                    for i in 0..3 {
                        let fd = (p[i] - m[i]) / (2.0 * e);
                        let a = jac[i * 2 + j];
                        assert!(
                            (a - fd).abs() <= 1e-7 * (1.0 + fd.abs()),
                            "H = {h}, d x{i} / d u{j}: analytic {a} vs fd {fd}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn meets_a_reachable_target_exactly_without_regularization() {
        for h in [1, 3] {
            let mut r = refiner(h, &[1.0, 1.0, 0.0], &[0.0, 0.0], &[-1.0, -3.0], &[1.0, 3.0]);
            let x = [0.3, -0.2, 0.7];
            for u_star in [[0.4, 0.9], [-0.6, -2.1], [0.95, 0.1]] {
                let mut target = [0.0; 3];
                r.rollout(&x, &u_star, &mut target, None).unwrap();
                let mut u = [0.0; 2];
                let info = r.refine(&x, &[0.0, 0.0], &target, &mut u).unwrap();
                for j in 0..2 {
                    assert!(
                        (u[j] - u_star[j]).abs() < 1e-8,
                        "H = {h}: u = {u:?}, u* = {u_star:?}, {info:?}"
                    );
                }
                assert!(info.cost < 1e-20);
            }
        }
    }

    #[test]
    fn matches_a_grid_search_with_regularization_and_bounds() {
        let (d, f) = unicycle();
        let (w, rho) = ([1.0, 1.0, 0.3], [0.02, 0.005]);
        let (lo, hi) = ([-0.2, -1.0], [0.8, 1.0]);
        for h in [1, 3] {
            let mut r = refiner(h, &w, &rho, &lo, &hi);
            let s = h as f64;
            let cases = [
                ([0.0, 0.0, 0.3], [0.2, 0.1], [0.05 * s, 0.02 * s, 0.35]),
                (
                    [1.0, 0.5, -2.0],
                    [0.6, -0.5],
                    [1.0 - 0.03 * s, 0.5 - 0.04 * s, -2.2],
                ),
                // pushes both inputs onto bounds
                ([0.0, 0.0, 0.0], [0.5, 0.0], [0.3 * s, 0.0, 0.5 * s]),
            ];
            for (x, uo, t) in cases {
                let mut u = [0.0; 2];
                let info = r.refine(&x, &uo, &t, &mut u).unwrap();
                let mut best = (f64::INFINITY, [0.0; 2]);
                let n = 800;
                for a in 0..=n {
                    for b in 0..=n {
                        let uu = [
                            lo[0] + a as f64 * (hi[0] - lo[0]) / n as f64,
                            lo[1] + b as f64 * (hi[1] - lo[1]) / n as f64,
                        ];
                        let p = naive_rollout(&d, &f, &x, &uu, h);
                        let c = (0..3).map(|i| w[i] * (p[i] - t[i]).powi(2)).sum::<f64>()
                            + (0..2)
                                .map(|j| rho[j] * (uu[j] - uo[j]).powi(2))
                                .sum::<f64>();
                        if c < best.0 {
                            best = (c, uu);
                        }
                    }
                }
                assert!(
                    info.cost <= best.0 + 1e-12,
                    "H = {h}: {info:?} vs grid {best:?}"
                );
                for j in 0..2 {
                    assert!(
                        (u[j] - best.1[j]).abs() < 4e-3,
                        "H = {h}: u = {u:?} grid = {:?}",
                        best.1
                    );
                }
            }
        }
    }

    #[test]
    fn validates_inputs() {
        let (d, f) = unicycle();
        let q = d.n_features();
        let mk = |f: &[f64], h: usize, w: &[f64], lo: &[f64], hi: &[f64]| {
            KoopmanRefiner::new(d.clone(), f, 3, h, w, &[0.1, 0.1], lo, hi, 5).map(|_| ())
        };
        assert!(matches!(
            mk(&f[..q * 3 - 1], 1, &[1.0; 3], &[-1.0; 2], &[1.0; 2]),
            Err(KoopError::Shape(_))
        ));
        assert!(matches!(
            mk(&f, 0, &[1.0; 3], &[-1.0; 2], &[1.0; 2]),
            Err(KoopError::InvalidArgument(_))
        ));
        assert!(matches!(
            mk(&f, 1, &[1.0; 2], &[-1.0; 2], &[1.0; 2]),
            Err(KoopError::Shape(_))
        ));
        assert!(matches!(
            mk(&f, 1, &[1.0, -1.0, 1.0], &[-1.0; 2], &[1.0; 2]),
            Err(KoopError::InvalidArgument(_))
        ));
        assert!(matches!(
            mk(&f, 1, &[1.0; 3], &[1.0; 2], &[-1.0; 2]),
            Err(KoopError::InvalidArgument(_))
        ));
        assert!(matches!(
            mk(&f, 1, &[1.0; 3], &[f64::NAN; 2], &[1.0; 2]),
            Err(KoopError::NonFinite(_))
        ));
        let mut r = refiner(3, &[1.0; 3], &[0.1; 2], &[-1.0; 2], &[1.0; 2]);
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
        let mut out = [0.0; 3];
        assert!(matches!(
            r.rollout(&[0.0; 3], &[0.0; 2], &mut out, Some(&mut [0.0; 5])),
            Err(KoopError::Shape(_))
        ));
    }

    #[test]
    fn a_diverging_rollout_is_a_numerical_error_not_a_panic() {
        // x+ = 10 x^2: overflows within a few holds from x = 1e30.
        let d: AnyDictionary = Polynomial::new(2, 2).unwrap().into();
        let q = d.n_features();
        let mut f = vec![0.0; q];
        let e = Polynomial::new(2, 2).unwrap();
        let sq = e.exponents().iter().position(|p| p == &vec![2, 0]).unwrap();
        f[sq] = 10.0;
        let mut r = KoopmanRefiner::new(d, &f, 1, 4, &[1.0], &[0.0], &[-1.0], &[1.0], 5).unwrap();
        let mut u = [0.0];
        assert!(matches!(
            r.refine(&[1e30], &[0.0], &[0.0], &mut u),
            Err(KoopError::Numerical(_))
        ));
    }
}
