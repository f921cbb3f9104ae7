//! The noise sensitivity of a fitted model: an estimate of `dK = K_fitted - K_clean` from the
//! noise model (first order, second order or deconvolved), a band (ensemble of first-order
//! responses, or a block jackknife), the eigen-sensitivities, prediction errors (one-step,
//! n-step, modal or direct) and the online estimator built from them.

use std::sync::{Arc, OnceLock};

use faer::{c64, Mat};

use crate::deconvolution::{
    add_z_sum, check_n_blocks, deconvolved_fit, fingerprint, DeconvolvedFit,
};
use crate::edmd::select_columns;
use crate::eigen_sensitivity::{power_delta, EigenSensitivity};
use crate::error::{KoopError, Result};
use crate::model::{row_major, ErrorMethod, Estimator, FittedModel, Outputs};
use crate::noise::NoiseModel;
use crate::online::{ensemble_rms, OnlineEstimator};
use crate::sensitivity::{self, Order};

pub mod tolerance;

/// Options of [`FittedModel::noise_sensitivity`].
#[derive(Clone, Copy, Debug)]
pub struct SensitivityOptions {
    pub estimator: Estimator,
    /// Zero-mean noise draws of the expansions' ensemble band.
    pub n_samples: usize,
    /// Seed of those draws.
    pub seed: u64,
    /// Contiguous blocks of pairs of the deconvolved estimator's jackknife band (>= 1; 1: none;
    /// see [`check_n_blocks`]).
    pub n_blocks: usize,
    /// Eigenvalues closer than `gap_tol * max(1, max |lambda|)` count as repeated.
    pub gap_tol: f64,
}

/// The most first-order noise draws of a band (more add nothing a user could see).
pub const MAX_SAMPLES: usize = 100_000;

impl SensitivityOptions {
    pub fn validate(&self) -> Result<()> {
        check_n_blocks(self.n_blocks)?;
        if self.n_samples > MAX_SAMPLES {
            return Err(KoopError::InvalidArgument(format!(
                "n_samples must be at most {MAX_SAMPLES}, got {}",
                self.n_samples
            )));
        }
        if !(self.gap_tol.is_finite() && self.gap_tol >= 0.0) {
            return Err(KoopError::InvalidArgument(format!(
                "gap_tol must be a finite number >= 0, got {}",
                self.gap_tol
            )));
        }
        Ok(())
    }
}

/// What the band of an estimate describes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Band {
    /// No band (zero spread).
    None,
    /// First-order responses to zero-mean noise draws: the random part of the expansions.
    Ensemble,
    /// Leave-one-block-out refits of the deconvolved estimator: its own randomness.
    Jackknife,
}

impl Band {
    pub fn name(self) -> &'static str {
        match self {
            Band::None => "none",
            Band::Ensemble => "ensemble",
            Band::Jackknife => "jackknife",
        }
    }
}

/// An estimated `dK` with its band and derived quantities, of the model it holds; immutable.
#[derive(Debug)]
pub struct NoiseSensitivity {
    /// The fitted model whose `dK` this is (every method below reads it).
    pub model: Arc<FittedModel>,
    /// The estimator used (another than requested after a fallback).
    pub estimator: Estimator,
    /// Why the requested estimator was not used, if it was not.
    pub fallback: Option<String>,
    /// `K_fitted - K_clean` (Q x Q).
    pub dk: Mat<f64>,
    /// `dG`, `dA` of the expansions (None for the deconvolved estimator).
    pub dg: Option<Mat<f64>>,
    pub da: Option<Mat<f64>>,
    /// Rank of the perturbed Gram matrix (expansions), to compare with the fit's rank.
    pub perturbed_rank: Option<usize>,
    /// Band members `D_s` (Q x nz each): their root mean square at a point is the std.
    pub members: Vec<Mat<f64>>,
    pub band: Band,
    /// The estimate of the clean `K` (`K - dK`; exactly `K_deconvolved` for the deconvolved
    /// estimator).
    pub clean_koopman: Mat<f64>,
    /// Non-positive eigenvalues of the deconvolved Gram matrix that were dropped.
    pub n_dropped: usize,
    /// The deconvolved fit (`G_dec`, `A_dec`, jackknife members), for that estimator.
    pub deconvolved: Option<DeconvolvedFit>,
    gap_tol: f64,
    eigen: OnceLock<Result<EigenSensitivity>>,
}

/// Where to evaluate: points `z = [x, u]` (rows x nz, a built-in dictionary evaluates them) or
/// features a user dictionary evaluated (rows x Q).
#[derive(Clone, Copy, Debug)]
pub enum Points<'a> {
    Z(&'a [f64]),
    Features(&'a [f64]),
}

/// A prediction-error matrix `D` (Q x nz, `error(z) = Psi(z) D`) and, when the requested
/// modal formula was replaced by the direct one, why.
pub struct ErrorMatrix {
    pub d: Mat<f64>,
    pub fallback: Option<String>,
}

impl FittedModel {
    /// The sensitivity of this model to `noise` on its training data (`noise` covers the `nx`
    /// states, or all `nx + nu` coordinates when the inputs were measured with noise too).
    pub fn noise_sensitivity(
        self: &Arc<Self>,
        noise: &NoiseModel,
        opts: &SensitivityOptions,
    ) -> Result<NoiseSensitivity> {
        opts.validate()?;
        let data = self.training_data()?;
        let mut fallback = None;
        let mut estimator = opts.estimator;
        if estimator == Estimator::Deconvolved {
            match self.deconvolved_sensitivity(noise, opts) {
                Ok(s) => return Ok(s),
                Err(KoopError::Unsupported(reason)) => {
                    fallback = Some(reason);
                    estimator = Estimator::SecondOrder;
                }
                Err(e) => return Err(e),
            }
        }
        let fm = self.features().as_map();
        if estimator == Estimator::SecondOrder && !fm.has_hessian() {
            let lacks = "the dictionary gives no second derivatives (a CustomDictionary without \
                         hessian)";
            if opts.estimator == Estimator::SecondOrder {
                return Err(KoopError::InvalidArgument(format!(
                    "estimator='second_order' needs second derivatives, but {lacks}: give the \
                     CustomDictionary a hessian, or use estimator='first_order'"
                )));
            }
            let why =
                format!("{lacks}, so the second-order mean is replaced by the first-order one");
            fallback = Some(match fallback {
                Some(r) => format!("{r}; {why}"),
                None => why,
            });
            estimator = Estimator::FirstOrder;
        }
        let order = if estimator == Estimator::FirstOrder {
            Order::First
        } else {
            Order::Second
        };
        let fit = self.fit_result();
        let d = sensitivity::noise_mean_delta_koopman(fm, &data, fit, noise, order)?;
        let members =
            sensitivity::noise_ensemble(fm, &data, fit, noise, opts.n_samples, opts.seed)?;
        let band = if members.is_empty() {
            Band::None
        } else {
            Band::Ensemble
        };
        let clean_koopman = self.koopman() - &d.dk;
        Ok(NoiseSensitivity {
            model: Arc::clone(self),
            estimator,
            fallback,
            dk: d.dk,
            dg: Some(d.dg),
            da: Some(d.da),
            perturbed_rank: Some(d.perturbed_rank),
            members,
            band,
            clean_koopman,
            n_dropped: 0,
            deconvolved: None,
            gap_tol: opts.gap_tol,
            eigen: OnceLock::new(),
        })
    }

    /// The deconvolved estimate; `Unsupported` where no unbiased estimator exists.
    fn deconvolved_sensitivity(
        self: &Arc<Self>,
        noise: &NoiseModel,
        opts: &SensitivityOptions,
    ) -> Result<NoiseSensitivity> {
        let data = self.training_data()?;
        let reg = self.fit_result().inverse.regularization;
        let dec = deconvolved_fit(self.features().as_map(), &data, noise, reg, opts.n_blocks)?;
        self.sensitivity_of_deconvolution(dec, noise, opts.gap_tol)
    }

    /// The deconvolved estimate from a deconvolved fit of this model's training data made
    /// elsewhere (e.g. merged from chunks) under `noise`: `dK = K - K_dec`, the jackknife band of
    /// its members. Fails unless the fit used this model's dictionary, `noise`, `(nx, nu)` and
    /// training data.
    pub fn sensitivity_of_deconvolution(
        self: &Arc<Self>,
        dec: DeconvolvedFit,
        noise: &NoiseModel,
        gap_tol: f64,
    ) -> Result<NoiseSensitivity> {
        if !(gap_tol.is_finite() && gap_tol >= 0.0) {
            return Err(KoopError::InvalidArgument(format!(
                "gap_tol must be a finite number >= 0, got {gap_tol}"
            )));
        }
        let q = self.n_features();
        if dec.k.nrows() != q {
            return Err(KoopError::Shape(format!(
                "the deconvolved fit has Q = {}, the model {q}",
                dec.k.nrows()
            )));
        }
        if dec.n_pairs != self.fit_result().n_pairs {
            return Err(KoopError::Shape(format!(
                "the deconvolved fit holds {} snapshot pairs, the model {}: fit both on the same \
                 data",
                dec.n_pairs,
                self.fit_result().n_pairs
            )));
        }
        let data = self.training_data()?;
        let mut z_sum = vec![0.0; data.nz()];
        add_z_sum(&data, &mut z_sum);
        let identity = fingerprint(self.features().as_map(), noise, self.nx(), self.nu());
        dec.check_matches(identity, &z_sum)?;
        let members = dec.jackknife_ensemble(self.selection());
        let band = if members.is_empty() {
            Band::None
        } else {
            Band::Jackknife
        };
        Ok(NoiseSensitivity {
            model: Arc::clone(self),
            estimator: Estimator::Deconvolved,
            fallback: None,
            dk: self.koopman() - &dec.k,
            dg: None,
            da: None,
            perturbed_rank: None,
            members,
            band,
            clean_koopman: dec.k.clone(),
            n_dropped: dec.n_dropped,
            deconvolved: Some(dec),
            gap_tol,
            eigen: OnceLock::new(),
        })
    }
}

/// The dominant `r` modes, plus the conjugate partner of the last one so that a pair is never
/// split (the modal prediction stays real).
pub fn kept_modes(eigenvalues: &[c64], r: usize) -> Vec<usize> {
    let mut kept: Vec<usize> = (0..r).collect();
    if r >= 1 && r < eigenvalues.len() {
        let (a, b) = (eigenvalues[r - 1], eigenvalues[r]);
        let close = (b - a.conj()).norm() <= 1e-8 + 1e-5 * a.norm();
        if a.im.abs() > 0.0 && close {
            kept.push(r);
        }
    }
    kept
}

/// A caution when a truncation to the modes `kept` separates two eigenvalues closer than
/// `sqrt(gap_tol) * max(1, max |lambda|)`: the truncated model's derivative carries the terms
/// `C_jq / (lambda_q - lambda_j)` between a kept and a dropped mode, which the full sum cancels,
/// so the truncated error is dominated by that near-degeneracy (and meaningless beyond it).
fn split_caution(eigenvalues: &[c64], kept: &[usize], gap_tol: f64) -> Option<String> {
    let scale = eigenvalues.iter().map(|l| l.norm()).fold(1.0, f64::max);
    let tol = gap_tol.sqrt() * scale;
    let mut worst: Option<(usize, usize, f64)> = None;
    for &q in kept {
        for j in (0..eigenvalues.len()).filter(|j| !kept.contains(j)) {
            let gap = (eigenvalues[q] - eigenvalues[j]).norm();
            if gap < tol && worst.is_none_or(|w| gap < w.2) {
                worst = Some((q, j, gap));
            }
        }
    }
    worst.map(|(q, j, gap)| {
        format!(
            "n_modes = {} separates the near-equal eigenvalues lambda_{q} (kept) and lambda_{j} \
             (dropped), |lambda_{q} - lambda_{j}| = {gap:.3e} below sqrt(gap_tol) = {:.1e} (relative): \
             the truncated modal error is dominated by 1 / {gap:.3e}; keep both modes or neither",
            kept.len(),
            tol / scale
        )
    })
}

impl NoiseSensitivity {
    /// The eigen-sensitivities to `dk` (computed once).
    pub fn eigen(&self) -> Result<&EigenSensitivity> {
        let model = &*self.model;
        self.eigen
            .get_or_init(|| {
                let spec = model.spectrum()?;
                EigenSensitivity::new(spec, self.dk.as_ref(), self.gap_tol)
            })
            .as_ref()
            .map_err(Clone::clone)
    }

    /// `D` (Q x nz) with `error(z) = Psi(z) D` of the `horizon`-step prediction `Psi K^n B`.
    /// A modal request with all modes falls back to the (exact) direct formula when the
    /// eigenvalues are near-repeated, and says so; a truncated modal request then fails.
    pub fn error_matrix(&self, method: ErrorMethod, horizon: u64) -> Result<ErrorMatrix> {
        let model = &*self.model;
        let q = model.n_features();
        if horizon == 0 {
            return Err(KoopError::InvalidArgument(
                "horizon must be a positive integer, got 0".into(),
            ));
        }
        let horizon = usize::try_from(horizon)
            .map_err(|_| KoopError::InvalidArgument(format!("horizon {horizon} is too large")))?;
        let sel = model.selection();
        let mut fallback = None;
        if let ErrorMethod::Modal { n_modes } = method {
            let r = n_modes.unwrap_or(q);
            if r == 0 || r > q {
                return Err(KoopError::InvalidArgument(format!(
                    "n_modes must be in 1..{q} (Q = {q}), got {r}"
                )));
            }
            let truncated = r < q;
            if truncated && horizon > 1 {
                return Err(KoopError::InvalidArgument(
                    "n_modes with horizon > 1 is not supported (n_modes < Q): the truncated modal model is \
                     not linear in K"
                        .into(),
                ));
            }
            match self.eigen() {
                Ok(e) => {
                    let spec = model.spectrum()?;
                    let kept = kept_modes(&spec.eigenvalues, r);
                    let d = if horizon > 1 {
                        e.horizon_error_matrix(spec, sel, horizon)?
                    } else {
                        e.modal_error_matrix(spec, sel, &kept)?
                    };
                    let caution = split_caution(&spec.eigenvalues, &kept, self.gap_tol);
                    return Ok(ErrorMatrix {
                        d,
                        fallback: caution,
                    });
                }
                Err(KoopError::NearRepeatedEigenvalues(m)) if !truncated => {
                    fallback = Some(format!("{m}; using the direct formula"));
                }
                Err(e) => return Err(e),
            }
        }
        let d = if horizon == 1 {
            select_columns(self.dk.as_ref(), sel)
        } else {
            let b = select_columns(Mat::<f64>::identity(q, q).as_ref(), sel);
            power_delta(
                model.koopman().as_ref(),
                self.dk.as_ref(),
                b.as_ref(),
                horizon,
            )?
        };
        Ok(ErrorMatrix { d, fallback })
    }

    /// The estimated error of the first `outputs` predicted entries at `rows` points, into
    /// `out` (rows x outputs); returns the modal fallback note, if any. The points are `z`
    /// (rows x nz) for a built-in dictionary, or the features a user dictionary evaluated
    /// (rows x Q).
    #[allow(clippy::too_many_arguments)]
    pub fn prediction_error(
        &self,
        at: Points<'_>,
        rows: usize,
        outputs: usize,
        method: ErrorMethod,
        horizon: u64,
        out: &mut [f64],
    ) -> Result<Option<String>> {
        let model = &*self.model;
        let e = self.error_matrix(method, horizon)?;
        let nz = model.nz();
        let coef = row_major(&e.d);
        match at {
            Points::Z(z) => model.apply(z, rows, &coef, nz, outputs, out)?,
            Points::Features(psi) => model.apply_features(psi, rows, &coef, nz, outputs, out)?,
        }
        Ok(e.fallback)
    }

    /// The band's standard deviation of the first `outputs` entries at `rows` points (zero
    /// without a band).
    pub fn prediction_std(
        &self,
        at: Points<'_>,
        rows: usize,
        outputs: usize,
        out: &mut [f64],
    ) -> Result<()> {
        let model = &*self.model;
        let nz = model.nz();
        let s = self.members.len();
        let width = s * nz;
        if s == 0 {
            let v = match at {
                Points::Z(z) | Points::Features(z) => z,
            };
            crate::error::check_finite("x or u", v.iter().copied())?;
            out.fill(0.0);
            return Ok(());
        }
        let q = model.n_features();
        let mut coef = vec![0.0; q * width];
        for (k, m) in self.members.iter().enumerate() {
            for r in 0..q {
                for c in 0..nz {
                    coef[r * width + k * nz + c] = m[(r, c)];
                }
            }
        }
        let mut vals = vec![0.0; rows * width];
        match at {
            Points::Z(z) => model.apply(z, rows, &coef, width, width, &mut vals)?,
            Points::Features(psi) => {
                model.apply_features(psi, rows, &coef, width, width, &mut vals)?
            }
        }
        for r in 0..rows {
            ensemble_rms(
                &vals[r * width..(r + 1) * width],
                nz,
                s,
                &mut out[r * outputs..(r + 1) * outputs],
            );
        }
        Ok(())
    }

    /// The per-step estimator: prediction of the fitted model, estimated error and band std.
    pub fn online(
        &self,
        outputs: Outputs,
        method: ErrorMethod,
    ) -> Result<(OnlineEstimator, usize, Option<String>)> {
        let model = &*self.model;
        let dict = model.dictionary()?.clone();
        let f = select_columns(model.koopman().as_ref(), model.selection());
        let e = self.error_matrix(method, 1)?;
        let est = OnlineEstimator::new(dict, &f, &e.d, &self.members)?;
        let n_out = match outputs {
            Outputs::State => model.nx(),
            Outputs::All => model.nz(),
        };
        Ok((est, n_out, e.fallback))
    }
}
