//! The Koopman layer built from a fitted model and its correction, and the trust layer that
//! decides at every control step how much of the refinement to apply (issue 15).
//!
//! The refinement `u* = u(K - dK, u_o)` ([`KoopmanRefiner`]) is only as good as the corrected
//! model. Three checks, each from what koopfast knows about that model:
//!
//! 1. **Model**: a deconvolved estimate whose Gram matrix `G_dec` had non-positive eigenvalues
//!    dropped is not the Gram matrix of any data set (the noise is too large for the data): the
//!    layer falls back to the nominal law `u_o` at every step.
//! 2. **Support**: the corrected model's rollout under `u*` must stay within the per-feature range
//!    of `Psi` over the training snapshots (states and inputs), at every hold `z_0 .. z_H`;
//!    outside it the model extrapolates, and the layer falls back to `u_o`.
//! 3. **Band**: the error of `u*` from the band's members. Each member refines `u*` by one
//!    Newton step of its own problem (its rollout, gradient and Hessian at `u*`, from the
//!    dictionary's second derivatives), giving `Delta_s = u_s - u*`. For the deconvolved
//!    estimator's jackknife the members are the `J` leave-one-block-out fits `K^(-j)` themselves,
//!    so that the jackknife gives both the variance of `u*`,
//!    `V = (J - 1) / J sum_j (Delta_j - mean)(Delta_j - mean)^T`, and its bias,
//!    `b = (J - 1) mean_j Delta_j`; the error matrix is their sum `M = V + b b^T` (the mean
//!    squared error: a refinement the estimator's bias explains is no more trusted than one its
//!    variance explains). For the expansions' ensemble (first-order responses to noise draws)
//!    `M = mean_s Delta_s Delta_s^T`. The refinement `d = u* - u_o` is measured in the metric of
//!    its error, `chi2 = d^T M^+ d`, and soft-thresholded at the radius of the `trust_level`
//!    quantile of the chi-square distribution with `nu` degrees of freedom, `r^2 = chi2_nu(level)`
//!    (95 % by default, in the Python signature): `u = u_o + max(0, 1 - r / sqrt(chi2)) d`. What
//!    its own error explains at that level is not applied, the rest is (at 95 %, the multivariate
//!    form of soft-thresholding each input at two standard deviations, with the inputs'
//!    correlations and the exact quantile); a refinement within the radius falls back to `u_o`.
//!    A lower level keeps more of every refinement (more benefit where the band is right, more
//!    harm where it underestimates the error); a higher one keeps less.
//!
//! Every step reports what it applied and why ([`Status`], [`Reason`]), the Newton iterations and
//! whether they converged. One call per control step; no allocation.

use faer::Mat;

use crate::control::{FirstHold, KoopmanRefiner, Order, RefineInfo, Rollout};
use crate::dictionary::{AnyDictionary, Dictionary};
use crate::edmd::select_columns;
use crate::error::{KoopError, Result};
use crate::model::FittedModel;
use crate::noise_sensitivity::{Band, NoiseSensitivity};

/// How the layer uses the correction's uncertainty.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Trust {
    /// The paper's plain correction: `u*` applied as is.
    None,
    /// The three checks of the module documentation.
    Band,
}

impl Trust {
    /// `"band"` or none.
    pub fn parse(s: Option<&str>) -> Result<Self> {
        match s {
            None => Ok(Trust::None),
            Some("band") => Ok(Trust::Band),
            Some(o) => Err(KoopError::InvalidArgument(format!(
                "trust must be 'band' or None, got {o:?}"
            ))),
        }
    }
}

/// What a step applied.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Status {
    /// The refinement `u*` in full (no band, or a band of zero).
    Trusted,
    /// `u*` moved towards `u_o` by the band (some of the refinement kept).
    Shrunk,
    /// The nominal law's `u_o`, exactly.
    Fallback,
}

impl Status {
    pub fn name(self) -> &'static str {
        match self {
            Status::Trusted => "trusted",
            Status::Shrunk => "shrunk",
            Status::Fallback => "fallback",
        }
    }
}

/// Why a step shrank or fell back.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Reason {
    /// Trusted.
    None,
    /// The band (shrunk; or every input's refinement within `2 s_j`: fallback).
    Band,
    /// The rollout leaves the training data's feature range.
    Support,
    /// The model as a whole is not trusted (`G_dec` lost directions).
    Model,
    /// The rollout of the corrected model diverges (non-finite) from this state.
    Numerical,
}

impl Reason {
    pub fn name(self) -> &'static str {
        match self {
            Reason::None => "",
            Reason::Band => "band",
            Reason::Support => "support",
            Reason::Model => "model",
            Reason::Numerical => "numerical",
        }
    }
}

/// A count given as a signed integer (from Python), `>= 1`.
pub fn positive_count(name: &str, v: i64) -> Result<usize> {
    usize::try_from(v).ok().filter(|&n| n >= 1).ok_or_else(|| {
        KoopError::InvalidArgument(format!("{name} must be an integer >= 1, got {v}"))
    })
}

/// Settings of the layer. `weights` may have `1 ..= nx` entries (the rest are 0).
#[derive(Clone, Copy, Debug)]
pub struct LayerOptions<'a> {
    pub weights: &'a [f64],
    pub rho: &'a [f64],
    pub lo: &'a [f64],
    pub hi: &'a [f64],
    pub horizon: usize,
    pub iters: usize,
    pub trust: Trust,
    /// Confidence level of the band's radius, in `(0, 1)` (used with `Trust::Band`).
    pub trust_level: f64,
}

/// One step's report.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LayerStep {
    pub status: Status,
    pub reason: Reason,
    /// The refinement's Newton iterations (0 where it was not run) ...
    pub iterations: usize,
    /// ... whether they converged, and the cost at `u*`.
    pub converged: bool,
    pub cost: f64,
}

/// The Koopman layer of one model and correction (see the module documentation).
#[derive(Clone, Debug)]
pub struct KoopmanLayer {
    refiner: KoopmanRefiner,
    trust: Trust,
    /// Row-major `Q x nx` member models: the jackknife's leave-one-block-out fits `K^(-j) B`
    /// (not recentred), or the ensemble's `F - D + m_s`.
    members: Vec<Vec<f64>>,
    /// Whether the members are jackknife fits (their mean gives the bias, their spread is
    /// scaled by `J - 1`) or zero-mean ensemble draws.
    jackknife: bool,
    /// Per-feature `[lo, hi]` of `Psi` over the training snapshots.
    support: Option<(Vec<f64>, Vec<f64>)>,
    /// Why the whole model falls back, if it does.
    model_fallback: Option<String>,
    ro: Rollout,
    step: Vec<f64>,
    /// Sums over the members of `Delta_s = u_s - u*` (nu) and `Delta_s Delta_s^T` (nu x nu),
    /// then the error matrix `M` of `u*` (nu x nu) and the factor of `M` (nu x nu).
    sum: Vec<f64>,
    sumsq: Vec<f64>,
    mse: Vec<f64>,
    ldl: Vec<f64>,
    refinement: Vec<f64>,
    /// The chi-square quantile at the trust level (nu degrees of freedom): the squared radius.
    critical: f64,
    xbuf: Vec<f64>,
    zbuf: Vec<f64>,
}

/// Row-major copy of the first `nx` columns of `m`.
fn state_columns(m: &Mat<f64>, nx: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(m.nrows() * nx);
    for r in 0..m.nrows() {
        for c in 0..nx {
            out.push(m[(r, c)]);
        }
    }
    out
}

impl KoopmanLayer {
    /// The layer of `model` (a built-in dictionary), corrected by `correction` (its estimate
    /// `dK` and band) if given: `F = (K - dK) B`, state columns. The trust checks need a
    /// correction; without one the layer is the plain refinement of the model.
    pub fn new(
        model: &FittedModel,
        correction: Option<&NoiseSensitivity>,
        opts: &LayerOptions<'_>,
    ) -> Result<Self> {
        let dict: AnyDictionary = model.dictionary()?.clone();
        let (q, nx) = (model.n_features(), model.nx());
        if opts.weights.is_empty() || opts.weights.len() > nx {
            return Err(KoopError::Shape(format!(
                "weights must have 1..{nx} entries (the first states; the rest weigh 0), got {}",
                opts.weights.len()
            )));
        }
        if !(opts.trust_level > 0.0 && opts.trust_level < 1.0) {
            return Err(KoopError::InvalidArgument(format!(
                "trust_level must be a confidence level in (0, 1), got {}",
                opts.trust_level
            )));
        }
        let mut weights = vec![0.0; nx];
        weights[..opts.weights.len()].copy_from_slice(opts.weights);
        let fsel = select_columns(model.koopman().as_ref(), model.selection());
        let mut f = state_columns(&fsel, nx);
        let mut members = Vec::new();
        let mut jackknife = false;
        let mut support = None;
        let mut model_fallback = None;
        let trust = if correction.is_some() {
            opts.trust
        } else {
            Trust::None
        };
        if let Some(s) = correction {
            check_same_model(model, s)?;
            let d = select_columns(s.dk.as_ref(), model.selection());
            for (v, dv) in f.iter_mut().zip(state_columns(&d, nx)) {
                *v -= dv;
            }
            if trust == Trust::Band {
                let n = s.members.len();
                if n < 2 {
                    return Err(KoopError::InvalidArgument(format!(
                        "trust='band' needs the correction's band, which has {n} members: build \
                         the NoiseSensitivity with n_blocks >= 2 (deconvolved) or n_samples >= 2 \
                         (expansions), or pass trust=None for the plain correction"
                    )));
                }
                crate::guard::check(
                    "the trust layer's member models",
                    crate::guard::f64_bytes(&[n, q, nx]),
                    &format!("n_members = {n}, Q = {q}"),
                    "",
                )?;
                // Jackknife: the leave-one-block-out fits themselves, so that their mean gives
                // the jackknife's bias of `u*` and their spread its variance. Ensemble members
                // are first-order responses to noise draws around the estimate, used as they are.
                match (s.band, &s.deconvolved) {
                    (Band::Jackknife, Some(dec)) if dec.jackknife.len() == n => {
                        jackknife = true;
                        members = dec
                            .jackknife
                            .iter()
                            .map(|k| {
                                state_columns(&select_columns(k.as_ref(), model.selection()), nx)
                            })
                            .collect();
                    }
                    _ => {
                        members = s
                            .members
                            .iter()
                            .map(|m| {
                                let ms = state_columns(m, nx);
                                f.iter().zip(ms).map(|(a, b)| a + b).collect()
                            })
                            .collect();
                    }
                }
                if s.n_dropped > 0 {
                    model_fallback = Some(format!(
                        "the deconvolved Gram matrix G_dec had {} non-positive eigenvalue(s) \
                         dropped: the noise is too large for the data to deconvolve",
                        s.n_dropped
                    ));
                }
                support = feature_range(model, &dict)?;
            }
        }
        let refiner = KoopmanRefiner::new(
            dict,
            &f,
            nx,
            opts.horizon,
            &weights,
            opts.rho,
            opts.lo,
            opts.hi,
            opts.iters,
        )?;
        let critical = chi_square_quantile(opts.trust_level, refiner.nu() as f64);
        Ok(KoopmanLayer {
            trust,
            members,
            jackknife,
            support,
            model_fallback,
            critical,
            ..Self::plain(refiner)
        })
    }

    /// The plain layer of a refinement problem (no correction, no trust checks).
    pub fn plain(refiner: KoopmanRefiner) -> Self {
        let (nx, nu) = (refiner.nx(), refiner.nu());
        let q = refiner.dictionary().n_features();
        let horizon = refiner.horizon();
        KoopmanLayer {
            refiner,
            trust: Trust::None,
            members: Vec::new(),
            jackknife: false,
            support: None,
            model_fallback: None,
            ro: Rollout::new(q, nx, nu, horizon),
            step: vec![0.0; nu],
            sum: vec![0.0; nu],
            sumsq: vec![0.0; nu * nu],
            mse: vec![0.0; nu * nu],
            ldl: vec![0.0; nu * nu],
            refinement: vec![0.0; nu],
            // No band test without a band (set by `new` for `Trust::Band`).
            critical: f64::NAN,
            xbuf: vec![0.0; nx],
            zbuf: vec![0.0; nx + nu],
        }
    }

    pub fn nx(&self) -> usize {
        self.refiner.nx()
    }
    pub fn nu(&self) -> usize {
        self.refiner.nu()
    }
    pub fn horizon(&self) -> usize {
        self.refiner.horizon()
    }
    pub fn trust(&self) -> Trust {
        self.trust
    }
    /// Band members the trust layer uses (0 for the plain layer).
    pub fn n_members(&self) -> usize {
        self.members.len()
    }
    /// Why the whole model falls back, or None.
    pub fn model_fallback(&self) -> Option<&str> {
        self.model_fallback.as_deref()
    }
    /// Per-feature `[lo, hi]` of the training data's features (the trust layer's support).
    pub fn support(&self) -> Option<(&[f64], &[f64])> {
        self.support
            .as_ref()
            .map(|(a, b)| (a.as_slice(), b.as_slice()))
    }
    /// The refinement problem of the (corrected) model.
    pub fn refiner_mut(&mut self) -> &mut KoopmanRefiner {
        &mut self.refiner
    }

    /// One control step at state `x` (nx) with nominal input `u_o` (nu) and target (nx): the
    /// applied input into `u` (nu), the refinement `u*` into `refined` and its band standard
    /// deviation into `std` (both nu; 0 for the plain layer).
    pub fn step(
        &mut self,
        x: &[f64],
        u_o: &[f64],
        target: &[f64],
        u: &mut [f64],
        refined: &mut [f64],
        std: &mut [f64],
    ) -> Result<LayerStep> {
        let nu = self.nu();
        if refined.len() != nu || std.len() != nu {
            return Err(KoopError::Shape(format!(
                "refined and std must have nu = {nu} entries"
            )));
        }
        std.fill(0.0);
        let fallback = |u: &mut [f64], refined: &mut [f64], reason, info: Option<RefineInfo>| {
            u.copy_from_slice(u_o);
            if info.is_none() {
                refined.copy_from_slice(u_o);
            }
            LayerStep {
                status: Status::Fallback,
                reason,
                iterations: info.map_or(0, |i| i.iterations),
                converged: info.is_some_and(|i| i.converged),
                cost: info.map_or(f64::NAN, |i| i.cost),
            }
        };
        if self.trust == Trust::None {
            let info = self.refiner.refine(x, u_o, target, refined)?;
            u.copy_from_slice(refined);
            return Ok(LayerStep {
                status: Status::Trusted,
                reason: Reason::None,
                iterations: info.iterations,
                converged: info.converged,
                cost: info.cost,
            });
        }
        if self.model_fallback.is_some() {
            // Validates the arguments as a refinement would, then applies u_o.
            self.check_args(x, u_o, target, u)?;
            return Ok(fallback(u, refined, Reason::Model, None));
        }
        let info = match self.refiner.refine(x, u_o, target, refined) {
            Ok(i) => i,
            Err(KoopError::Numerical(_)) => {
                return Ok(fallback(u, refined, Reason::Numerical, None));
            }
            Err(e) => return Err(e),
        };
        if !self.in_support(x, refined) {
            return Ok(fallback(u, refined, Reason::Support, Some(info)));
        }
        // The members' refinements: one Newton step of each member's own problem from u*.
        self.sum.fill(0.0);
        self.sumsq.fill(0.0);
        for (s, fm) in self.members.iter().enumerate() {
            let dict = self.refiner.dictionary();
            let first = if s == 0 {
                FirstHold::Store
            } else {
                FirstHold::Reuse
            };
            self.ro
                .run_with(dict, fm, x, refined, Order::Hessian, first, |_, _| true);
            self.refiner
                .newton_step_of(&self.ro, refined, u_o, target, &mut self.step);
            let (lo, hi) = self.refiner.bounds();
            for j in 0..nu {
                self.step[j] = (refined[j] + self.step[j]).clamp(lo[j], hi[j]) - refined[j];
            }
            for j in 0..nu {
                self.sum[j] += self.step[j];
                for k in 0..nu {
                    self.sumsq[j * nu + k] += self.step[j] * self.step[k];
                }
            }
        }
        self.error_matrix();
        for j in 0..nu {
            std[j] = self.mse[j * nu + j].sqrt();
            self.refinement[j] = refined[j] - u_o[j];
        }
        if !std.iter().all(|s| s.is_finite()) {
            return Ok(fallback(u, refined, Reason::Numerical, Some(info)));
        }
        let report = |status| LayerStep {
            status,
            reason: if status == Status::Trusted {
                Reason::None
            } else {
                Reason::Band
            },
            iterations: info.iterations,
            converged: info.converged,
            cost: info.cost,
        };
        if std.iter().all(|&s| s == 0.0) {
            u.copy_from_slice(refined);
            return Ok(report(Status::Trusted));
        }
        let chi2 = whitened_norm2(&self.mse, &self.refinement, &mut self.ldl, &mut self.step);
        let keep = kept_share(chi2, self.critical);
        if keep <= 0.0 {
            return Ok(fallback(u, refined, Reason::Band, Some(info)));
        }
        for j in 0..nu {
            u[j] = u_o[j] + keep * self.refinement[j];
        }
        Ok(report(if keep >= 1.0 {
            Status::Trusted
        } else {
            Status::Shrunk
        }))
    }

    /// The error matrix `M` of `u*` from the members' deviations `Delta_s = u_s - u*`: for the
    /// jackknife (J members) the variance `(J - 1) / J sum_s (Delta_s - mean)(...)^T` plus the
    /// bias `b b^T`, `b = (J - 1) mean_s Delta_s`; for an ensemble `mean_s Delta_s Delta_s^T`.
    fn error_matrix(&mut self) {
        let nu = self.nu();
        let n = self.members.len() as f64;
        for j in 0..nu {
            for k in 0..nu {
                let second = self.sumsq[j * nu + k] / n;
                self.mse[j * nu + k] = if self.jackknife {
                    let (mj, mk) = (self.sum[j] / n, self.sum[k] / n);
                    let var = (n - 1.0) * (second - mj * mk);
                    var + (n - 1.0) * (n - 1.0) * mj * mk
                } else {
                    second
                };
            }
        }
    }

    fn check_args(&mut self, x: &[f64], u_o: &[f64], target: &[f64], u: &[f64]) -> Result<()> {
        let nx = self.nx();
        self.refiner.rollout(x, u_o, &mut self.xbuf, None)?;
        if target.len() != nx || u.len() != self.nu() {
            return Err(KoopError::Shape(format!(
                "target must have nx = {nx} entries and u nu = {}",
                self.nu()
            )));
        }
        crate::error::check_finite("target", target.iter().copied())
    }

    /// Whether the rollout of the corrected model under `u` stays within the support at every
    /// `z_k`, `k = 0 .. H` (true without a support).
    fn in_support(&mut self, x: &[f64], u: &[f64]) -> bool {
        let Some((lo, hi)) = &self.support else {
            return true;
        };
        let inside = |psi: &[f64]| {
            psi.iter()
                .zip(lo.iter().zip(hi))
                .all(|(p, (l, h))| *l <= *p && *p <= *h)
        };
        let dict = self.refiner.dictionary();
        let f = self.refiner.coefficients();
        if !self
            .ro
            .run(dict, f, x, u, Order::Value, |_, psi| inside(psi))
        {
            return false;
        }
        let nx = self.ro.nx;
        self.zbuf[..nx].copy_from_slice(&self.ro.state);
        self.zbuf[nx..].copy_from_slice(u);
        dict.eval(&self.zbuf, &mut self.ro.psi, None, None);
        inside(&self.ro.psi)
    }
}

/// A correction belongs to `model` iff its `dK + K_clean` is the model's `K` (both estimators
/// define `K_clean = K - dK`), to rounding.
fn check_same_model(model: &FittedModel, s: &NoiseSensitivity) -> Result<()> {
    let k = model.koopman();
    let q = k.nrows();
    if s.dk.nrows() != q || s.dk.ncols() != q {
        return Err(KoopError::Shape(format!(
            "the correction is for a model with Q = {}, this model has Q = {q}: build the \
             NoiseSensitivity from this model",
            s.dk.nrows()
        )));
    }
    let mut scale = 0.0f64;
    let mut diff = 0.0f64;
    for c in 0..q {
        for r in 0..q {
            scale = scale
                .max(k[(r, c)].abs())
                .max(s.clean_koopman[(r, c)].abs());
            diff = diff.max((k[(r, c)] - s.clean_koopman[(r, c)] - s.dk[(r, c)]).abs());
        }
    }
    if diff.is_nan() || diff > 1e-10 * scale.max(1.0) {
        return Err(KoopError::InvalidArgument(format!(
            "the correction was computed for another model (its clean_koopman + delta_koopman \
             differs from this model's Koopman operator by {diff:.3e}): build the \
             NoiseSensitivity from this model"
        )));
    }
    Ok(())
}

/// Per-feature `[lo, hi]` of `Psi` over every training snapshot, or None without training data.
fn feature_range(
    model: &FittedModel,
    dict: &AnyDictionary,
) -> Result<Option<(Vec<f64>, Vec<f64>)>> {
    let Ok(data) = model.training_data() else {
        return Ok(None);
    };
    let (q, nx, nu) = (model.n_features(), model.nx(), model.nu());
    let mut lo = vec![f64::INFINITY; q];
    let mut hi = vec![f64::NEG_INFINITY; q];
    let mut z = vec![0.0; nx + nu];
    let mut psi = vec![0.0; q];
    for t in &data.trajectories {
        for m in 0..t.len {
            z[..nx].copy_from_slice(&t.x[m * nx..(m + 1) * nx]);
            z[nx..].copy_from_slice(&t.u[m * nu..(m + 1) * nu]);
            dict.eval(&z, &mut psi, None, None);
            for r in 0..q {
                lo[r] = lo[r].min(psi[r]);
                hi[r] = hi[r].max(psi[r]);
            }
        }
    }
    Ok(Some((lo, hi)))
}

/// `d^T M^+ d` for a symmetric positive semi-definite `M` (row-major nu x nu), by an `L D L^T`
/// factorization (into `ldl`) whose zero pivots (below `1e-12` of the largest diagonal entry)
/// mark directions without spread: `d` in such a direction counts as infinitely significant
/// (every member agrees on it), `d` within rounding of zero there adds nothing.
fn whitened_norm2(m: &[f64], d: &[f64], ldl: &mut [f64], y: &mut [f64]) -> f64 {
    let nu = d.len();
    let scale = (0..nu).map(|j| m[j * nu + j]).fold(0.0, f64::max);
    let tiny = 1e-12 * scale;
    let dscale = d.iter().fold(0.0f64, |a, v| a.max(v.abs()));
    ldl.copy_from_slice(m);
    // ldl: D on the diagonal, L (unit) below it; y = L^{-1} d accumulated on the way.
    let mut chi2 = 0.0;
    for j in 0..nu {
        let mut dj = ldl[j * nu + j];
        for k in 0..j {
            dj -= ldl[j * nu + k] * ldl[j * nu + k] * ldl[k * nu + k];
        }
        let mut yj = d[j];
        for k in 0..j {
            yj -= ldl[j * nu + k] * y[k];
        }
        y[j] = yj;
        let zero = dj.is_nan() || dj <= tiny;
        ldl[j * nu + j] = if zero { 0.0 } else { dj };
        if zero {
            if yj.abs() > 1e-9 * dscale {
                return f64::INFINITY;
            }
        } else {
            chi2 += yj * yj / dj;
        }
        for i in j + 1..nu {
            let mut v = ldl[i * nu + j];
            for k in 0..j {
                v -= ldl[i * nu + k] * ldl[j * nu + k] * ldl[k * nu + k];
            }
            ldl[i * nu + j] = if zero { 0.0 } else { v / dj };
        }
    }
    chi2
}

/// The share of the refinement applied: the part of its whitened length `sqrt(chi2)` beyond the
/// test's radius `sqrt(crit)`, `max(0, 1 - sqrt(crit / chi2))` (0 where `chi2` is NaN).
fn kept_share(chi2: f64, crit: f64) -> f64 {
    if chi2.is_nan() {
        return 0.0;
    }
    (1.0 - (crit / chi2).sqrt()).max(0.0)
}

/// The `level` quantile of the chi-square distribution with `p` degrees of freedom (bisection
/// on the regularized lower incomplete gamma function `P(p / 2, x / 2)`, series expansion).
pub fn chi_square_quantile(level: f64, p: f64) -> f64 {
    let a = 0.5 * p;
    let cdf = |x: f64| -> f64 {
        let t = 0.5 * x;
        if t <= 0.0 {
            return 0.0;
        }
        if t > a + 1.0 {
            // Continued fraction of Q(a, t) (Lentz), accurate where the series converges slowly.
            let tiny = 1e-300;
            let mut b = t + 1.0 - a;
            let mut c = 1.0 / tiny;
            let mut d = 1.0 / b;
            let mut h = d;
            for i in 1..500 {
                let an = -(i as f64) * (i as f64 - a);
                b += 2.0;
                d = an * d + b;
                if d.abs() < tiny {
                    d = tiny;
                }
                c = b + an / c;
                if c.abs() < tiny {
                    c = tiny;
                }
                d = 1.0 / d;
                let del = d * c;
                h *= del;
                if (del - 1.0).abs() < 1e-16 {
                    break;
                }
            }
            return 1.0 - (-t + a * t.ln() - ln_gamma(a)).exp() * h;
        }
        let mut term = 1.0 / a;
        let mut sum = term;
        for n in 1..1000 {
            term *= t / (a + n as f64);
            sum += term;
            if term < sum * 1e-17 {
                break;
            }
        }
        sum * (-t + a * t.ln() - ln_gamma(a)).exp()
    };
    let (mut lo, mut hi) = (0.0, p.max(1.0));
    while cdf(hi) < level {
        hi *= 2.0;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if cdf(mid) < level {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// `ln Gamma(a)`, `a > 0` (Lanczos, g = 7, n = 9; relative error ~1e-15).
fn ln_gamma(a: f64) -> f64 {
    const G: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if a < 0.5 {
        return (std::f64::consts::PI / (std::f64::consts::PI * a).sin()).ln() - ln_gamma(1.0 - a);
    }
    let x = a - 1.0;
    let mut s = G[0];
    for (i, g) in G.iter().enumerate().skip(1) {
        s += g / (x + i as f64);
    }
    let t = x + 7.5;
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + s.ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chi_square_quantiles_match_tables() {
        // Abramowitz & Stegun / scipy.stats.chi2.ppf(0.95, p); p = 2 is exactly -2 ln 0.05.
        for (p, q) in [
            (1.0, 3.841_458_820_694_124),
            (2.0, -2.0 * 0.05f64.ln()),
            (3.0, 7.814_727_903_251_178),
            (10.0, 18.307_038_053_275_146),
        ] {
            let got = chi_square_quantile(0.95, p);
            assert!((got - q).abs() < 1e-9 * q, "p = {p}: {got} vs {q}");
        }
        assert!((chi_square_quantile(0.5, 2.0) - 2.0 * 2f64.ln()).abs() < 1e-12);
    }

    #[test]
    fn whitened_norm_against_the_inverse_and_without_spread() {
        let m = [4.0, 1.0, 0.5, 1.0, 3.0, -0.2, 0.5, -0.2, 2.0];
        let d = [0.3, -1.2, 0.7];
        // M^-1 d by Cramer's rule, independently of the LDL^T.
        let det = |a: &[f64; 9]| {
            a[0] * (a[4] * a[8] - a[5] * a[7]) - a[1] * (a[3] * a[8] - a[5] * a[6])
                + a[2] * (a[3] * a[7] - a[4] * a[6])
        };
        let dm = det(&m);
        let mut want = 0.0;
        for c in 0..3 {
            let mut mc = m;
            for r in 0..3 {
                mc[r * 3 + c] = d[r];
            }
            want += d[c] * det(&mc) / dm;
        }
        let (mut ldl, mut y) = ([0.0; 9], [0.0; 3]);
        let got = whitened_norm2(&m, &d, &mut ldl, &mut y);
        assert!((got - want).abs() < 1e-12 * want, "{got} vs {want}");
        // Rank one: M = v v^T. d along v: (d . v)^2 / |v|^4; d off v: infinitely significant.
        let v = [1.0, 2.0, -1.0];
        let mut r1 = [0.0; 9];
        for i in 0..3 {
            for j in 0..3 {
                r1[i * 3 + j] = v[i] * v[j];
            }
        }
        let along = [0.5, 1.0, -0.5];
        let got = whitened_norm2(&r1, &along, &mut ldl, &mut y);
        assert!((got - 0.25).abs() < 1e-12, "{got}");
        let off = [0.5, 1.0, 0.5];
        assert_eq!(whitened_norm2(&r1, &off, &mut ldl, &mut y), f64::INFINITY);
        // The share: nothing within the radius, the rest beyond it.
        assert_eq!(kept_share(3.0, 4.0), 0.0);
        assert!((kept_share(16.0, 4.0) - 0.5).abs() < 1e-15);
        assert_eq!(kept_share(f64::NAN, 4.0), 0.0);
        assert_eq!(kept_share(f64::INFINITY, 4.0), 1.0);
    }
}
