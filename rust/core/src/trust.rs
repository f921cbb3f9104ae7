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
//! 3. **Band**: each band member `m_s` (the jackknife's leave-one-block-out operators, recentred
//!    on the estimate, or the expansions' first-order responses to noise draws) refines `u*` by
//!    one Newton step of its own problem on its model `F - D + eps m_s` (its rollout, gradient
//!    and Hessian at `u*`, from the dictionary's second derivatives); the spread of those refinements is the standard
//!    deviation `s_j` of `u*_j`. The refinement is soft-thresholded per input at `2 s_j` (two
//!    standard deviations: a refinement within its own noise is not applied):
//!    `u_j = u_o,j + sign(d_j) max(|d_j| - 2 s_j, 0)`, `d = u* - u_o`.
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

/// The soft threshold, in standard deviations of the refinement (two-sided 95 % of a normal).
pub const N_SIGMA: f64 = 2.0;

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
    /// Row-major `Q x nx` member models `F - D + eps m_s`.
    members: Vec<Vec<f64>>,
    eps: f64,
    /// Per-feature `[lo, hi]` of `Psi` over the training snapshots.
    support: Option<(Vec<f64>, Vec<f64>)>,
    /// Why the whole model falls back, if it does.
    model_fallback: Option<String>,
    ro: Rollout,
    step: Vec<f64>,
    sumsq: Vec<f64>,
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
        let mut weights = vec![0.0; nx];
        weights[..opts.weights.len()].copy_from_slice(opts.weights);
        let fsel = select_columns(model.koopman().as_ref(), model.selection());
        let mut f = state_columns(&fsel, nx);
        let mut members = Vec::new();
        let mut eps = 1.0;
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
                // Jackknife members are sqrt(J - 1) (K^(-j) - mean) B: the leave-one-block-out
                // models are the estimate plus m_j / sqrt(J - 1), and the refinements' spread is
                // scaled back by sqrt(J - 1). Ensemble members are first-order responses to noise
                // draws, used as they are.
                eps = match s.band {
                    Band::Jackknife => 1.0 / ((n - 1) as f64).sqrt(),
                    _ => 1.0,
                };
                crate::guard::check(
                    "the trust layer's member models",
                    crate::guard::f64_bytes(&[n, q, nx]),
                    &format!("n_members = {n}, Q = {q}"),
                    "",
                )?;
                members = s
                    .members
                    .iter()
                    .map(|m| {
                        let ms = state_columns(m, nx);
                        f.iter().zip(ms).map(|(a, b)| a + eps * b).collect()
                    })
                    .collect();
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
        let nu = model.nu();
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
        Ok(KoopmanLayer {
            refiner,
            trust,
            members,
            eps,
            support,
            model_fallback,
            ro: Rollout::new(q, nx, nu, opts.horizon),
            step: vec![0.0; nu],
            sumsq: vec![0.0; nu],
            xbuf: vec![0.0; nx],
            zbuf: vec![0.0; nx + nu],
        })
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
                let us = (refined[j] + self.step[j]).clamp(lo[j], hi[j]);
                let d = (us - refined[j]) / self.eps;
                self.sumsq[j] += d * d;
            }
        }
        let n = self.members.len() as f64;
        for j in 0..nu {
            std[j] = (self.sumsq[j] / n).sqrt();
        }
        if !std.iter().all(|s| s.is_finite()) {
            return Ok(fallback(u, refined, Reason::Numerical, Some(info)));
        }
        let mut kept_any = false;
        for j in 0..nu {
            let d = refined[j] - u_o[j];
            let keep = (d.abs() - N_SIGMA * std[j]).max(0.0);
            kept_any |= keep > 0.0;
            u[j] = u_o[j] + d.signum() * keep;
        }
        let status = if std.iter().all(|&s| s == 0.0) {
            u.copy_from_slice(refined);
            Status::Trusted
        } else if !kept_any {
            return Ok(fallback(u, refined, Reason::Band, Some(info)));
        } else {
            Status::Shrunk
        };
        Ok(LayerStep {
            status,
            reason: if status == Status::Trusted {
                Reason::None
            } else {
                Reason::Band
            },
            iterations: info.iterations,
            converged: info.converged,
            cost: info.cost,
        })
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
