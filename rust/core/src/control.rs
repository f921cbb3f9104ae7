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
//! Solved by projected Newton with the dictionary's second derivatives. The rollout's first and
//! second derivatives follow the chain rule through the holds: with `P_k = [S_k; I]`
//! (`dz_k / du`, nz x nu), `S_0 = 0`, `T_0 = 0`,
//!
//! ```text
//! S_k+1 = F^T (J(z_k) P_k)                                   (nx x nu)
//! T_k+1 = F^T (P_k^T H(z_k) P_k + J_x(z_k) T_k)              (nx x nu x nu)
//! ```
//!
//! with `J`, `H` the dictionary's analytic Jacobian and Hessians at `z_k = [x^(k), u]`. The cost's
//! Hessian is `S^T W S + sum_i w_i (x^(H)_i - r_i) T_i + diag(rho)`: the Gauss-Newton matrix plus
//! the residual term, which Gauss-Newton drops and which decides its convergence when the target
//! is out of reach (the residual then stays large and Gauss-Newton converges only linearly). Each
//! iteration solves the `nu x nu` Newton system on the variables not held at a bound (a Cholesky
//! factorization); where the full Hessian is not positive definite (far from a minimum) the
//! Gauss-Newton matrix replaces it (a singular pivot substituted). The step is projected onto the
//! box and backtracked (Armijo) until the cost decreases. Every buffer lives in the struct: a call
//! allocates nothing.

use crate::dictionary::{AnyDictionary, Dictionary};
use crate::error::{check_finite, KoopError, Result};

/// The iteration stops once the Newton step moves no input by more than this, relative to
/// `1 + |u_j|` (the remaining error is then of that order, far below any actuator's resolution).
const STEP_TOL: f64 = 1e-10;
/// ... or once the decrease of the cost it predicts is below this fraction of the cost (the
/// rounding error of the cost itself is a few 1e-16 of it).
const DECREASE_TOL: f64 = 1e-13;

/// Outcome of one refinement.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RefineInfo {
    /// Newton iterations taken (accepted steps).
    pub iterations: usize,
    /// Cost at the returned input.
    pub cost: f64,
    /// Whether the iteration stopped at a stationary point of the box-constrained problem (its
    /// step or predicted decrease below the tolerances), not at the iteration cap or at a failed
    /// line search.
    pub converged: bool,
}

/// How far [`Rollout::run`] differentiates.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) enum Order {
    Value,
    Jacobian,
    Hessian,
}

/// Whether a rollout reuses the first hold of the previous one: every band member's rollout
/// starts at the same `z_0 = [x, u]`, where the features and the chain rule do not depend on `F`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum FirstHold {
    /// Evaluate it.
    Compute,
    /// Evaluate it and keep it for the next rollouts.
    Store,
    /// Use the kept one (the caller guarantees the same dictionary, `x`, `u` and order).
    Reuse,
}

/// The buffers of the `H`-hold rollout of one dictionary: `x^(H)` (`state`), `S_H = dx^(H)/du`
/// (`sens`, row-major nx x nu) and `T_H = d2 x^(H) / du2` (`sens2`, `[(i * nu + a) * nu + b]`).
#[derive(Clone, Debug)]
pub(crate) struct Rollout {
    pub(crate) q: usize,
    pub(crate) nx: usize,
    pub(crate) nu: usize,
    pub(crate) horizon: usize,
    z: Vec<f64>,
    pub(crate) psi: Vec<f64>,
    /// Row-major `Q x nz` dictionary Jacobian at `z_k`.
    jac: Vec<f64>,
    /// `Q x nz x nz` dictionary Hessians at `z_k`.
    hess: Vec<f64>,
    /// Row-major `Q x nu`: `J_u(z_0)` at the first hold (later holds contract with `F` first).
    chain: Vec<f64>,
    /// `Q x nu x nu`: `H_uu(z_0)` at the first hold.
    chain2: Vec<f64>,
    /// `Hbar_i P_k` of one state (nz x nu).
    hp: Vec<f64>,
    /// For holds `k >= 1`: `Jbar_i = sum_r F[r, i] J_r(z_k)` (nx x nz), `Hbar_i = sum_r F[r, i]
    /// H_r(z_k)` (nx x nz x nz), and `S_k+1`, `T_k+1` before they replace `sens`, `sens2`.
    jbar: Vec<f64>,
    hbar: Vec<f64>,
    sens_next: Vec<f64>,
    sens2_next: Vec<f64>,
    pub(crate) state: Vec<f64>,
    next: Vec<f64>,
    pub(crate) sens: Vec<f64>,
    pub(crate) sens2: Vec<f64>,
    /// The kept first hold: features, chain and second-order chain at `z_0`.
    first_psi: Vec<f64>,
    first_chain: Vec<f64>,
    first_chain2: Vec<f64>,
}

impl Rollout {
    pub(crate) fn new(q: usize, nx: usize, nu: usize, horizon: usize) -> Self {
        let nz = nx + nu;
        Rollout {
            q,
            nx,
            nu,
            horizon,
            z: vec![0.0; nz],
            psi: vec![0.0; q],
            jac: vec![0.0; q * nz],
            hess: vec![0.0; q * nz * nz],
            chain: vec![0.0; q * nu],
            chain2: vec![0.0; q * nu * nu],
            hp: vec![0.0; nz * nu],
            jbar: vec![0.0; nx * nz],
            hbar: vec![0.0; nx * nz * nz],
            sens_next: vec![0.0; nx * nu],
            sens2_next: vec![0.0; nx * nu * nu],
            state: vec![0.0; nx],
            next: vec![0.0; nx],
            sens: vec![0.0; nx * nu],
            sens2: vec![0.0; nx * nu * nu],
            first_psi: vec![0.0; q],
            first_chain: vec![0.0; q * nu],
            first_chain2: vec![0.0; q * nu * nu],
        }
    }

    /// The rollout of `x^(k+1) = Psi([x^(k), u]) F` (`f` row-major Q x nx) from `x` under `u`,
    /// differentiated to `order`. `visit(k, psi)` sees the features at every `z_k`,
    /// `k = 0 .. H-1`, and may stop the rollout by returning false (then `run` returns false).
    pub(crate) fn run(
        &mut self,
        dict: &AnyDictionary,
        f: &[f64],
        x: &[f64],
        u: &[f64],
        order: Order,
        visit: impl FnMut(usize, &[f64]) -> bool,
    ) -> bool {
        self.run_with(dict, f, x, u, order, FirstHold::Compute, visit)
    }

    /// [`run`](Self::run), with the first hold kept or reused.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn run_with(
        &mut self,
        dict: &AnyDictionary,
        f: &[f64],
        x: &[f64],
        u: &[f64],
        order: Order,
        first: FirstHold,
        mut visit: impl FnMut(usize, &[f64]) -> bool,
    ) -> bool {
        let (q, nx, nu) = (self.q, self.nx, self.nu);
        self.state.copy_from_slice(x);
        self.z[nx..].copy_from_slice(u);
        self.sens.fill(0.0);
        self.sens2.fill(0.0);
        for k in 0..self.horizon {
            let reuse = k == 0 && first == FirstHold::Reuse;
            if reuse {
                self.psi.copy_from_slice(&self.first_psi);
            } else {
                self.z[..nx].copy_from_slice(&self.state);
                let jac = (order >= Order::Jacobian).then_some(&mut self.jac[..]);
                let hess = (order >= Order::Hessian).then_some(&mut self.hess[..]);
                dict.eval(&self.z, &mut self.psi, jac, hess);
            }
            if !visit(k, &self.psi) {
                return false;
            }
            self.next.fill(0.0);
            for r in 0..q {
                let p = self.psi[r];
                let row = &f[r * nx..(r + 1) * nx];
                for (o, c) in self.next.iter_mut().zip(row) {
                    *o += p * c;
                }
            }
            if order >= Order::Jacobian {
                let second = order == Order::Hessian;
                if k > 0 {
                    // Holds after the first: contracted with F first (see `contracted`).
                    self.contracted(f, second);
                    std::mem::swap(&mut self.sens, &mut self.sens_next);
                    if second {
                        std::mem::swap(&mut self.sens2, &mut self.sens2_next);
                    }
                } else {
                    // The first hold per feature: the form band members reuse (their rollouts
                    // start at the same z_0), and a cheap one (S_0 = 0, T_0 = 0).
                    if reuse {
                        self.chain.copy_from_slice(&self.first_chain);
                        self.chain2.copy_from_slice(&self.first_chain2);
                    } else {
                        self.first_chain_rule(second);
                        if first == FirstHold::Store {
                            self.first_psi.copy_from_slice(&self.psi);
                            self.first_chain.copy_from_slice(&self.chain);
                            self.first_chain2.copy_from_slice(&self.chain2);
                        }
                    }
                    // S_1 = F^T chain, T_1 = F^T chain2.
                    self.sens.fill(0.0);
                    if second {
                        self.sens2.fill(0.0);
                    }
                    let nn = nu * nu;
                    for r in 0..q {
                        let frow = &f[r * nx..(r + 1) * nx];
                        let crow = &self.chain[r * nu..(r + 1) * nu];
                        let c2 = &self.chain2[r * nn..(r + 1) * nn];
                        for (i, &fi) in frow.iter().enumerate() {
                            if fi == 0.0 {
                                continue;
                            }
                            for (s, c) in self.sens[i * nu..(i + 1) * nu].iter_mut().zip(crow) {
                                *s += fi * c;
                            }
                            if second {
                                for (s, c) in self.sens2[i * nn..(i + 1) * nn].iter_mut().zip(c2) {
                                    *s += fi * c;
                                }
                            }
                        }
                    }
                }
            }
            std::mem::swap(&mut self.state, &mut self.next);
        }
        true
    }

    /// `S_k+1` and (with `second`) `T_k+1` for a hold `k >= 1`, into `sens_next` and
    /// `sens2_next`, contracted with `F` first: with `Jbar_i = sum_r F[r, i] J_r` and
    /// `Hbar_i = sum_r F[r, i] H_r` at `z_k` and `P_k = [S_k; I]`,
    /// `S_k+1[i] = Jbar_i P_k` and `T_k+1[i] = P_k^T Hbar_i P_k + sum_j Jbar_i[x_j] T_k[j]`.
    /// The same sums as the chain rule feature by feature, in another order; a dictionary's
    /// derivatives are mostly zero (each feature depends on few coordinates), and their zeros
    /// are skipped.
    fn contracted(&mut self, f: &[f64], second: bool) {
        let (q, nx, nu) = (self.q, self.nx, self.nu);
        let nz = nx + nu;
        let (nzz, nn) = (nz * nz, nu * nu);
        self.jbar.fill(0.0);
        if second {
            self.hbar.fill(0.0);
        }
        for r in 0..q {
            let frow = &f[r * nx..(r + 1) * nx];
            for (j, &jv) in self.jac[r * nz..(r + 1) * nz].iter().enumerate() {
                if jv != 0.0 {
                    for (i, &fi) in frow.iter().enumerate() {
                        self.jbar[i * nz + j] += fi * jv;
                    }
                }
            }
            if !second {
                continue;
            }
            let h = &self.hess[r * nzz..(r + 1) * nzz];
            for (e, &hv) in h.iter().enumerate() {
                if hv != 0.0 {
                    for (i, &fi) in frow.iter().enumerate() {
                        self.hbar[i * nzz + e] += fi * hv;
                    }
                }
            }
        }
        for i in 0..nx {
            let jb = &self.jbar[i * nz..(i + 1) * nz];
            for a in 0..nu {
                let mut v = jb[nx + a];
                for m in 0..nx {
                    v += jb[m] * self.sens[m * nu + a];
                }
                self.sens_next[i * nu + a] = v;
            }
            if !second {
                continue;
            }
            let hb = &self.hbar[i * nzz..(i + 1) * nzz];
            // hp = Hbar_i P_k.
            for c in 0..nz {
                let hrow = &hb[c * nz..(c + 1) * nz];
                for a in 0..nu {
                    let mut v = hrow[nx + a];
                    for m in 0..nx {
                        v += hrow[m] * self.sens[m * nu + a];
                    }
                    self.hp[c * nu + a] = v;
                }
            }
            let out = &mut self.sens2_next[i * nn..(i + 1) * nn];
            for a in 0..nu {
                for b in 0..nu {
                    let mut v = self.hp[(nx + a) * nu + b];
                    for m in 0..nx {
                        v += self.sens[m * nu + a] * self.hp[m * nu + b];
                        if jb[m] != 0.0 {
                            v += jb[m] * self.sens2[(m * nu + a) * nu + b];
                        }
                    }
                    out[a * nu + b] = v;
                }
            }
        }
    }

    /// At the first hold (`P_0 = [0; I]`): `chain = J_u` per feature and (with `second`)
    /// `chain2 = H_uu`.
    fn first_chain_rule(&mut self, second: bool) {
        let (q, nx, nu) = (self.q, self.nx, self.nu);
        let nz = nx + nu;
        let nn = nu * nu;
        for r in 0..q {
            self.chain[r * nu..(r + 1) * nu].copy_from_slice(&self.jac[r * nz + nx..(r + 1) * nz]);
            if !second {
                continue;
            }
            let h = &self.hess[r * nz * nz..(r + 1) * nz * nz];
            let c2 = &mut self.chain2[r * nn..(r + 1) * nn];
            for a in 0..nu {
                c2[a * nu..(a + 1) * nu].copy_from_slice(&h[(nx + a) * nz + nx..(nx + a + 1) * nz]);
            }
        }
    }
}

/// The refinement problem of one model; reusable across control steps.
#[derive(Clone, Debug)]
pub struct KoopmanRefiner {
    dict: AnyDictionary,
    nx: usize,
    nu: usize,
    /// Row-major `Q x nx`: `x^(k+1) = Psi(z_k) F`.
    f: Vec<f64>,
    weights: Vec<f64>,
    rho: Vec<f64>,
    lo: Vec<f64>,
    hi: Vec<f64>,
    iters: usize,
    // scratch
    ro: Rollout,
    grad: Vec<f64>,
    /// Half the cost's Hessian (row-major nu x nu), and its Gauss-Newton part.
    hess: Vec<f64>,
    gauss_newton: Vec<f64>,
    /// Cholesky factor of the `nu x nu` Newton matrix (row-major lower triangle), and whether
    /// the last factorization succeeded.
    factor: Vec<f64>,
    factored: bool,
    rhs: Vec<f64>,
    step: Vec<f64>,
    trial: Vec<f64>,
    free: Vec<bool>,
}

impl KoopmanRefiner {
    /// - `dict`: the model's dictionary on `z = [x, u]`, `nz = nx + nu`.
    /// - `f`: row-major `Q x nx` state-prediction coefficients (`x+ = Psi(z) F`).
    /// - `horizon >= 1`: holds `H` the input is held for; the target is `x^(H)`.
    /// - `weights` (`nx`), `rho` (`nu`): finite, `>= 0`.
    /// - `lo`, `hi` (`nu`): bounds on `u`, `lo <= hi`, not NaN (infinite = unbounded).
    /// - `iters >= 1`: maximal Newton iterations.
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
        crate::guard::check(
            "the refiner's rollout buffers",
            crate::guard::f64_bytes(&[q, nz, nz]) + crate::guard::f64_bytes(&[q, nx]),
            &format!("Q = {q}, nz = {nz}"),
            "",
        )?;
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
            nx,
            nu,
            f: f.to_vec(),
            weights: weights.to_vec(),
            rho: rho.to_vec(),
            lo: lo.to_vec(),
            hi: hi.to_vec(),
            iters,
            ro: Rollout::new(q, nx, nu, horizon),
            grad: vec![0.0; nu],
            hess: vec![0.0; nu * nu],
            gauss_newton: vec![0.0; nu * nu],
            factor: vec![0.0; nu * nu],
            factored: false,
            rhs: vec![0.0; nu],
            step: vec![0.0; nu],
            trial: vec![0.0; nu],
            free: vec![true; nu],
        })
    }

    pub fn nx(&self) -> usize {
        self.nx
    }
    pub fn nu(&self) -> usize {
        self.nu
    }
    pub fn horizon(&self) -> usize {
        self.ro.horizon
    }
    pub(crate) fn dictionary(&self) -> &AnyDictionary {
        &self.dict
    }
    pub(crate) fn coefficients(&self) -> &[f64] {
        &self.f
    }
    pub(crate) fn bounds(&self) -> (&[f64], &[f64]) {
        (&self.lo, &self.hi)
    }

    fn evaluate(&mut self, x: &[f64], u: &[f64], order: Order) {
        self.ro.run(&self.dict, &self.f, x, u, order, |_, _| true);
    }

    fn cost_at(&self, state: &[f64], u: &[f64], u_o: &[f64], target: &[f64]) -> f64 {
        let mut c = 0.0;
        for i in 0..self.nx {
            let r = state[i] - target[i];
            c += self.weights[i] * r * r;
        }
        for j in 0..self.nu {
            let d = u[j] - u_o[j];
            c += self.rho[j] * d * d;
        }
        c
    }

    /// Half the gradient of the cost at a rollout `(state, sens)` of `u`, into `out`.
    pub(crate) fn gradient_of(
        &self,
        state: &[f64],
        sens: &[f64],
        u: &[f64],
        u_o: &[f64],
        target: &[f64],
        out: &mut [f64],
    ) {
        let (nx, nu) = (self.nx, self.nu);
        for j in 0..nu {
            let mut g = self.rho[j] * (u[j] - u_o[j]);
            for i in 0..nx {
                g += self.weights[i] * sens[i * nu + j] * (state[i] - target[i]);
            }
            out[j] = g;
        }
    }

    /// Gradient, Gauss-Newton matrix and full Hessian (halves) at the last `Order::Hessian`
    /// evaluation.
    fn derivatives(&mut self, u: &[f64], u_o: &[f64], target: &[f64]) {
        let ro = std::mem::replace(&mut self.ro, Rollout::new(0, 0, 0, 0));
        self.derivatives_of(&ro, u, u_o, target);
        self.ro = ro;
    }

    /// The same at the `Order::Hessian` rollout `ro` of another model (a band member).
    fn derivatives_of(&mut self, ro: &Rollout, u: &[f64], u_o: &[f64], target: &[f64]) {
        let (nx, nu) = (self.nx, self.nu);
        let mut grad = std::mem::take(&mut self.grad);
        self.gradient_of(&ro.state, &ro.sens, u, u_o, target, &mut grad);
        self.grad = grad;
        let s = &ro.sens;
        for j in 0..nu {
            for k in 0..nu {
                let mut gn = if j == k { self.rho[j] } else { 0.0 };
                let mut second = 0.0;
                for i in 0..nx {
                    gn += self.weights[i] * s[i * nu + j] * s[i * nu + k];
                    second += self.weights[i]
                        * (ro.state[i] - target[i])
                        * ro.sens2[(i * nu + j) * nu + k];
                }
                self.gauss_newton[j * nu + k] = gn;
                self.hess[j * nu + k] = gn + second;
            }
        }
    }

    /// One Newton step of the refinement on another model from `u` (its rollout `ro` at `u`,
    /// differentiated to `Order::Hessian`), on every variable (the box is applied by the
    /// caller), into `step`. Leaves the refiner's own derivatives overwritten.
    pub(crate) fn newton_step_of(
        &mut self,
        ro: &Rollout,
        u: &[f64],
        u_o: &[f64],
        target: &[f64],
        step: &mut [f64],
    ) {
        self.derivatives_of(ro, u, u_o, target);
        self.free.fill(true);
        self.factorize();
        for j in 0..self.nu {
            self.rhs[j] = -self.grad[j];
        }
        self.solve_rhs();
        step.copy_from_slice(&self.step);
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
        let order = if jac.is_some() {
            Order::Jacobian
        } else {
            Order::Value
        };
        self.evaluate(x, u, order);
        out.copy_from_slice(&self.ro.state);
        if let Some(j) = jac {
            j.copy_from_slice(&self.ro.sens);
        }
        Ok(())
    }

    /// The second derivatives `d2 x^(H)_i / du_a du_b` (len `nx * nu * nu`,
    /// `[(i * nu + a) * nu + b]`) of the rollout, into `out`.
    pub fn rollout_hessian(&mut self, x: &[f64], u: &[f64], out: &mut [f64]) -> Result<()> {
        self.check(x, u, "u")?;
        let n = self.nx * self.nu * self.nu;
        if out.len() != n {
            return Err(KoopError::Shape(format!(
                "out must have nx * nu * nu = {n} entries, got {}",
                out.len()
            )));
        }
        self.evaluate(x, u, Order::Hessian);
        out.copy_from_slice(&self.ro.sens2);
        Ok(())
    }

    /// Validates the arguments of [`refine`](Self::refine).
    fn check_refine(&self, x: &[f64], u_o: &[f64], target: &[f64], u: &[f64]) -> Result<()> {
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
        Ok(())
    }

    /// The refined input for state `x` (nx), nominal input `u_o` (nu) and target (nx), into
    /// `u` (nu). Starts from `u_o` clipped to the bounds. On return the rollout buffers hold the
    /// rollout of `u` with its derivatives, and `grad`/`hess` the cost's at `u`.
    pub fn refine(
        &mut self,
        x: &[f64],
        u_o: &[f64],
        target: &[f64],
        u: &mut [f64],
    ) -> Result<RefineInfo> {
        self.check_refine(x, u_o, target, u)?;
        let nu = self.nu;
        for j in 0..nu {
            u[j] = u_o[j].clamp(self.lo[j], self.hi[j]);
        }
        self.evaluate(x, u, Order::Hessian);
        let mut cost = self.cost_at(&self.ro.state, u, u_o, target);
        let mut iterations = 0;
        let mut converged = false;
        for _ in 0..self.iters {
            self.derivatives(u, u_o, target);
            // Variables held at a bound by a gradient pointing outwards stay fixed.
            for j in 0..nu {
                let at_lo = u[j] <= self.lo[j] && self.grad[j] > 0.0;
                let at_hi = u[j] >= self.hi[j] && self.grad[j] < 0.0;
                self.free[j] = !(at_lo || at_hi);
            }
            if (0..nu).all(|j| !self.free[j] || self.grad[j] == 0.0) || !cost.is_finite() {
                converged = cost.is_finite();
                break;
            }
            self.solve_free();
            // Converged once the Newton correction is negligible, in the inputs or in the
            // decrease it predicts (`-grad . step`): further iterations would only chase
            // rounding errors, and their line search would fail after many halvings.
            let mut largest = 0.0f64;
            let mut predicted = 0.0;
            for j in 0..nu {
                largest = largest.max(self.step[j].abs() / (1.0 + u[j].abs()));
                predicted -= self.grad[j] * self.step[j];
            }
            if largest <= STEP_TOL || predicted <= DECREASE_TOL * cost {
                converged = true;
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
                self.evaluate(x, &trial, Order::Value);
                let c = self.cost_at(&self.ro.state, &trial, u_o, target);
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
            self.evaluate(x, u, Order::Hessian);
        }
        if iterations == self.iters {
            // The cap was reached after an accepted step: the derivatives at `u` are still due.
            self.derivatives(u, u_o, target);
        }
        if !u.iter().all(|v| v.is_finite()) || !cost.is_finite() {
            return Err(KoopError::Numerical(format!(
                "the refinement produced a non-finite input or cost (the model's {}-hold rollout \
                 diverges from this state)",
                self.ro.horizon
            )));
        }
        Ok(RefineInfo {
            iterations,
            cost,
            converged,
        })
    }

    /// Solves `M_ff step_f = -grad_f` on the free variables, step 0 on the others: the fixed
    /// variables' rows and columns are replaced by the identity (and their gradient by 0), so the
    /// system keeps its `nu x nu` size and the factorization runs on the struct's own buffer.
    fn solve_free(&mut self) {
        self.factorize();
        for j in 0..self.nu {
            self.rhs[j] = if self.free[j] { -self.grad[j] } else { 0.0 };
        }
        self.solve_rhs();
    }

    /// `M` = the full Hessian on the free variables if positive definite, else the Gauss-Newton
    /// matrix with a zero or negative pivot (singular with `rho = 0`) replaced by a tiny positive
    /// one; the projected line search then guards the step.
    fn factorize(&mut self) {
        let hess = std::mem::take(&mut self.hess);
        let ok = self.cholesky(&hess, false);
        self.hess = hess;
        if !ok {
            let gn = std::mem::take(&mut self.gauss_newton);
            self.cholesky(&gn, true);
            self.gauss_newton = gn;
        }
    }

    /// Cholesky factor `L` (row-major, lower triangle) of `src` restricted to the free variables
    /// (identity on the fixed ones) into `factor`. Without `substitute`, false if `src` is not
    /// positive definite; with it, non-positive pivots become `1e-14` of the largest diagonal
    /// entry.
    fn cholesky(&mut self, src: &[f64], substitute: bool) -> bool {
        let nu = self.nu;
        let l = &mut self.factor;
        let mut scale = 0.0f64;
        for j in 0..nu {
            for k in 0..nu {
                l[j * nu + k] = match (self.free[j] && self.free[k], j == k) {
                    (true, _) => src[j * nu + k],
                    (false, true) => 1.0,
                    (false, false) => 0.0,
                };
            }
            scale = scale.max(l[j * nu + j].abs());
        }
        let tiny = 1e-14 * scale.max(f64::MIN_POSITIVE);
        for j in 0..nu {
            let mut d = l[j * nu + j];
            for k in 0..j {
                d -= l[j * nu + k] * l[j * nu + k];
            }
            if d.is_nan() || d <= 0.0 {
                if !substitute || d.is_nan() {
                    return false;
                }
                d = tiny;
            }
            let d = d.sqrt();
            l[j * nu + j] = d;
            for i in j + 1..nu {
                let mut v = l[i * nu + j];
                for k in 0..j {
                    v -= l[i * nu + k] * l[j * nu + k];
                }
                l[i * nu + j] = v / d;
            }
        }
        self.factored = true;
        true
    }

    /// `step = M^{-1} rhs` with the factor of the last factorization (no step without one).
    fn solve_rhs(&mut self) {
        let nu = self.nu;
        let l = &self.factor;
        if !self.factored || l.iter().any(|v| v.is_nan()) {
            self.step.fill(0.0);
            return;
        }
        for j in 0..nu {
            let mut v = self.rhs[j];
            for k in 0..j {
                v -= l[j * nu + k] * self.rhs[k];
            }
            self.rhs[j] = v / l[j * nu + j];
        }
        for j in (0..nu).rev() {
            let mut v = self.rhs[j];
            for k in j + 1..nu {
                v -= l[k * nu + j] * self.rhs[k];
            }
            self.rhs[j] = v / l[j * nu + j];
        }
        for j in 0..nu {
            self.step[j] = if self.free[j] { self.rhs[j] } else { 0.0 };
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
    fn rollout_hessian_matches_finite_differences_of_the_jacobian() {
        let (d, f) = unicycle();
        for h in [1, 2, 4] {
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
            let mut hess = [0.0; 12];
            r.rollout_hessian(&x, &u, &mut hess).unwrap();
            let e = 1e-5;
            for b in 0..2 {
                let (mut up, mut um) = (u, u);
                up[b] += e;
                um[b] -= e;
                let (mut jp, mut jm, mut o) = ([0.0; 6], [0.0; 6], [0.0; 3]);
                r.rollout(&x, &up, &mut o, Some(&mut jp)).unwrap();
                r.rollout(&x, &um, &mut o, Some(&mut jm)).unwrap();
                for i in 0..3 {
                    for a in 0..2 {
                        let fd = (jp[i * 2 + a] - jm[i * 2 + a]) / (2.0 * e);
                        let an = hess[(i * 2 + a) * 2 + b];
                        assert!(
                            (an - fd).abs() <= 1e-7 * (1.0 + fd.abs()),
                            "H = {h}: d2 x{i} / du{a} du{b}: {an} vs {fd}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn newton_converges_on_unreachable_targets() {
        // Targets far beyond what H holds within the bounds can reach: the residual stays large,
        // where Gauss-Newton converges only linearly. Newton stops at a stationary point well
        // before the cap, and no input of a grid does better.
        let (d, f) = unicycle();
        let (w, rho) = ([1.0, 1.0, 0.0], [0.002, 0.002]);
        let (lo, hi) = ([-1.0, -3.0], [1.0, 3.0]);
        for h in [1, 3] {
            let mut r = KoopmanRefiner::new(d.clone(), &f, 3, h, &w, &rho, &lo, &hi, 20).unwrap();
            for (x, t) in [
                ([0.0, 0.0, 0.3], [0.05, 0.6, 0.0]),
                ([0.2, -0.1, 1.2], [-0.3, 0.5, 0.0]),
                ([0.0, 0.0, 0.0], [0.0, -0.4, 0.0]),
            ] {
                let mut u = [0.0; 2];
                let info = r.refine(&x, &[0.3, 0.3], &t, &mut u).unwrap();
                assert!(info.converged && info.iterations < 20, "H = {h}: {info:?}");
                let n = 400;
                let mut best = f64::INFINITY;
                for a in 0..=n {
                    for b in 0..=n {
                        let uu = [
                            lo[0] + a as f64 * (hi[0] - lo[0]) / n as f64,
                            lo[1] + b as f64 * (hi[1] - lo[1]) / n as f64,
                        ];
                        let p = naive_rollout(&d, &f, &x, &uu, h);
                        let c = (0..3).map(|i| w[i] * (p[i] - t[i]).powi(2)).sum::<f64>()
                            + (0..2).map(|j| rho[j] * (uu[j] - 0.3).powi(2)).sum::<f64>();
                        best = best.min(c);
                    }
                }
                assert!(info.cost <= best + 1e-9, "H = {h}: {info:?} vs grid {best}");
                assert!(info.cost > 1e-3, "the target must be out of reach");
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
