//! A fitted EDMDc model that owns what it was fitted on (dictionary, a copy of the training
//! trajectories, the fit, its spectrum on demand), with the sensitivity and online constructors
//! as its methods. This is the object the Python binding wraps; it is immutable once built, so it
//! is shared freely between threads.

use std::str::FromStr;
use std::sync::{Arc, OnceLock};

use faer::Mat;

use crate::data::{Data, Trajectory};
use crate::dictionary::{AnyDictionary, Dictionary};
use crate::edmd::{self, select_columns, EdmdFit, GramAccumulator};
use crate::error::{check_finite, KoopError, Result};
use crate::features::{FeatureMap, Precomputed};
use crate::linalg::Regularization;
use crate::spectrum::Spectrum;

/// Where the training features come from: a built-in dictionary (evaluated on the fly, also at
/// new points) or features a user dictionary evaluated beforehand (training data only).
#[derive(Clone, Debug)]
pub enum Features {
    Dictionary(AnyDictionary),
    Precomputed(Precomputed),
}

impl Features {
    pub fn as_map(&self) -> &dyn FeatureMap {
        match self {
            Features::Dictionary(d) => d,
            Features::Precomputed(p) => p,
        }
    }

    /// The built-in dictionary, if any (what evaluates at new points).
    pub fn dictionary(&self) -> Option<&AnyDictionary> {
        match self {
            Features::Dictionary(d) => Some(d),
            Features::Precomputed(_) => None,
        }
    }
}

/// An owned copy of training trajectories (row-major, snapshots as rows), validated once.
#[derive(Clone, Debug)]
pub struct TrainingSet {
    nx: usize,
    nu: usize,
    x: Vec<Vec<f64>>,
    u: Vec<Vec<f64>>,
    len: Vec<usize>,
}

impl TrainingSet {
    /// Copies validated data, so that later edits of the caller's arrays cannot change the model.
    pub fn copy_of(data: &Data<'_>) -> Result<Self> {
        let values: usize = data
            .trajectories
            .iter()
            .map(|t| t.x.len() + t.u.len())
            .sum();
        crate::guard::check(
            "the model's copy of its training data",
            crate::guard::f64_bytes(&[values]),
            &format!(
                "{} snapshots",
                data.trajectories.iter().map(|t| t.len).sum::<usize>()
            ),
            "",
        )?;
        Ok(TrainingSet {
            nx: data.nx,
            nu: data.nu,
            x: data.trajectories.iter().map(|t| t.x.to_vec()).collect(),
            u: data.trajectories.iter().map(|t| t.u.to_vec()).collect(),
            len: data.trajectories.iter().map(|t| t.len).collect(),
        })
    }

    /// A borrowed view for the streaming passes (already validated: no second scan).
    pub fn data(&self) -> Data<'_> {
        Data {
            nx: self.nx,
            nu: self.nu,
            trajectories: (0..self.len.len())
                .map(|k| Trajectory {
                    x: &self.x[k],
                    u: &self.u[k],
                    len: self.len[k],
                })
                .collect(),
        }
    }

    pub fn n_trajectories(&self) -> usize {
        self.len.len()
    }
}

/// How the Koopman operator was regularized, parsed from the Python options.
pub fn regularization(rcond: Option<f64>, alpha: Option<f64>) -> Result<Regularization> {
    let r = match (rcond, alpha) {
        (_, Some(alpha)) => Regularization::Tikhonov { alpha },
        (Some(rcond), None) => Regularization::Pinv { rcond },
        (None, None) => {
            return Err(KoopError::InvalidArgument(
                "rcond must be in [0, 1) (or give alpha), got None".into(),
            ))
        }
    };
    r.validate()?;
    Ok(r)
}

/// A fitted EDMDc model.
#[derive(Debug)]
pub struct FittedModel {
    // Shared, not copied, by the models derived with `with_koopman`.
    features: Arc<Features>,
    training: Option<Arc<TrainingSet>>,
    fit: EdmdFit,
    nx: usize,
    nu: usize,
    selection: Vec<usize>,
    /// `K B` (Q x nz), row-major: the one-step prediction's coefficients.
    kb: Vec<f64>,
    spectrum: OnceLock<Result<Spectrum>>,
}

impl FittedModel {
    /// Fits on `data` in one streaming pass and keeps a copy of the data.
    pub fn fit(features: Features, data: &Data<'_>, reg: Regularization) -> Result<Self> {
        let fit = edmd::fit(features.as_map(), data, reg)?;
        Self::new(
            Arc::new(features),
            Some(Arc::new(TrainingSet::copy_of(data)?)),
            fit,
            data.nx,
            data.nu,
        )
    }

    /// The deconvolved model of noisy `data` (method.md, last section): `K = K_deconvolved`,
    /// `G`, `A` the deconvolved moments; the data are kept. Returns the fit's details too.
    pub fn fit_deconvolved(
        features: Features,
        data: &Data<'_>,
        noise: &crate::noise::NoiseModel,
        reg: Regularization,
        n_blocks: usize,
    ) -> Result<(Self, crate::deconvolution::DeconvolvedFit)> {
        let dec =
            crate::deconvolution::deconvolved_fit(features.as_map(), data, noise, reg, n_blocks)?;
        let m = Self::from_deconvolution(features, Some(data), data.nx, data.nu, &dec)?;
        Ok((m, dec))
    }

    /// The model of a deconvolved fit (from a single pass or merged accumulators).
    pub fn from_deconvolution(
        features: Features,
        training: Option<&Data<'_>>,
        nx: usize,
        nu: usize,
        dec: &crate::deconvolution::DeconvolvedFit,
    ) -> Result<Self> {
        let fit = EdmdFit {
            k: dec.k.clone(),
            g: dec.g.clone(),
            a: dec.a.clone(),
            inverse: dec.inverse.clone(),
            n_pairs: dec.n_pairs,
        };
        Self::new(
            Arc::new(features),
            training
                .map(|d| TrainingSet::copy_of(d).map(Arc::new))
                .transpose()?,
            fit,
            nx,
            nu,
        )
    }

    /// The model of accumulated sums (chunked or distributed fitting); `training`, if given, must
    /// hold exactly the accumulated pairs (the sensitivities read it).
    pub fn from_accumulator(
        acc: &GramAccumulator,
        reg: Regularization,
        training: Option<&Data<'_>>,
    ) -> Result<Self> {
        let ((nx, nu), n_pairs) = (acc.dims(), acc.n_pairs());
        if let Some(d) = training {
            if d.nx != nx || d.nu != nu {
                return Err(KoopError::Shape(format!(
                    "the training data have nx = {}, nu = {}, the accumulator {nx}, {nu}",
                    d.nx, d.nu
                )));
            }
            if d.n_pairs() != n_pairs {
                return Err(KoopError::Shape(format!(
                    "the training data hold {} snapshot pairs but the accumulator has {n_pairs}",
                    d.n_pairs(),
                )));
            }
        }
        let fit = acc.sums().fit(reg)?;
        Self::new(
            Arc::new(Features::Dictionary(acc.dictionary().clone())),
            training
                .map(|d| TrainingSet::copy_of(d).map(Arc::new))
                .transpose()?,
            fit,
            nx,
            nu,
        )
    }

    /// A model from its saved parts (unpickling): the fit is rebuilt from `G`, `A` and `M`, then
    /// given the saved `K` (which may have been replaced by `with_koopman`).
    pub fn from_parts(
        features: Features,
        training: Option<&Data<'_>>,
        nx: usize,
        nu: usize,
        gram: (Mat<f64>, Mat<f64>, usize),
        reg: Regularization,
        k: Mat<f64>,
    ) -> Result<Self> {
        if features.as_map().dim_z() != nx + nu {
            return Err(KoopError::Shape(format!(
                "the features take z of length {}, but nx + nu = {nx} + {nu}",
                features.as_map().dim_z()
            )));
        }
        let (g, a, n_pairs) = gram;
        let fit = EdmdFit::from_gram(g, a, n_pairs, reg)?;
        let m = Self::new(
            Arc::new(features),
            training
                .map(|d| TrainingSet::copy_of(d).map(Arc::new))
                .transpose()?,
            fit,
            nx,
            nu,
        )?;
        m.with_koopman(k)
    }

    fn new(
        features: Arc<Features>,
        training: Option<Arc<TrainingSet>>,
        fit: EdmdFit,
        nx: usize,
        nu: usize,
    ) -> Result<Self> {
        let selection = features.as_map().selection();
        let q = fit.k.nrows();
        let kb = select_columns(fit.k.as_ref(), &selection);
        let nz = selection.len();
        let mut flat = Vec::with_capacity(q * nz);
        for r in 0..q {
            for c in 0..nz {
                flat.push(kb[(r, c)]);
            }
        }
        Ok(FittedModel {
            features,
            training,
            fit,
            nx,
            nu,
            selection,
            kb: flat,
            spectrum: OnceLock::new(),
        })
    }

    /// The same model with another Koopman operator (same dictionary, training data, G and A).
    pub fn with_koopman(&self, k: Mat<f64>) -> Result<Self> {
        let q = self.n_features();
        if k.nrows() != q || k.ncols() != q {
            return Err(KoopError::Shape(format!(
                "K must be ({q}, {q}), got ({}, {})",
                k.nrows(),
                k.ncols()
            )));
        }
        if k.col_iter().any(|c| c.iter().any(|v| !v.is_finite())) {
            return Err(KoopError::NonFinite("K has NaN or infinite entries".into()));
        }
        let mut fit = self.fit.clone();
        fit.k = k;
        Self::new(
            self.features.clone(),
            self.training.clone(),
            fit,
            self.nx,
            self.nu,
        )
    }

    pub fn features(&self) -> &Features {
        &self.features
    }
    pub fn fit_result(&self) -> &EdmdFit {
        &self.fit
    }
    pub fn koopman(&self) -> &Mat<f64> {
        &self.fit.k
    }
    pub fn nx(&self) -> usize {
        self.nx
    }
    pub fn nu(&self) -> usize {
        self.nu
    }
    pub fn nz(&self) -> usize {
        self.nx + self.nu
    }
    pub fn n_features(&self) -> usize {
        self.fit.k.nrows()
    }
    pub fn selection(&self) -> &[usize] {
        &self.selection
    }
    pub fn training(&self) -> Option<&TrainingSet> {
        self.training.as_deref()
    }

    /// The training data, or an error naming why the sensitivities cannot run without them.
    pub fn training_data(&self) -> Result<Data<'_>> {
        self.training
            .as_deref()
            .map(TrainingSet::data)
            .ok_or_else(|| {
                KoopError::InvalidArgument(
                "the model keeps no training trajectories (fitted from accumulated sums): give \
                 them to to_model(X, U) or fit with fit(X, U)"
                    .into(),
            )
            })
    }

    /// The built-in dictionary, or an error for a user (precomputed) dictionary.
    pub fn dictionary(&self) -> Result<&AnyDictionary> {
        self.features.dictionary().ok_or_else(|| {
            KoopError::InvalidArgument(
                "this needs a built-in dictionary; a CustomDictionary is evaluated in Python"
                    .into(),
            )
        })
    }

    /// The spectrum of `K`, computed once.
    pub fn spectrum(&self) -> Result<&Spectrum> {
        self.spectrum
            .get_or_init(|| Spectrum::new(self.fit.k.as_ref()))
            .as_ref()
            .map_err(Clone::clone)
    }

    /// Features at `rows` points `z` (rows x nz, row-major) into `psi` (rows x Q).
    pub fn transform(&self, z: &[f64], rows: usize, psi: &mut [f64]) -> Result<()> {
        let d = self.dictionary()?;
        let (q, nz) = (self.n_features(), self.nz());
        check_points(z, rows, nz)?;
        if psi.len() != rows * q {
            return Err(KoopError::Shape(format!(
                "psi must hold {rows} x {q} values"
            )));
        }
        for r in 0..rows {
            d.eval(
                &z[r * nz..(r + 1) * nz],
                &mut psi[r * q..(r + 1) * q],
                None,
                None,
            );
        }
        check_finite(
            "the dictionary's values (z too large?)",
            psi.iter().copied(),
        )
    }

    /// `Psi(z) C` for `rows` points: `coef` is Q x `width` (row-major), `out` rows x `outputs`
    /// (the leading `outputs <= width` columns). The one row-vector product behind every
    /// prediction and prediction error.
    pub fn apply(
        &self,
        z: &[f64],
        rows: usize,
        coef: &[f64],
        width: usize,
        outputs: usize,
        out: &mut [f64],
    ) -> Result<()> {
        let d = self.dictionary()?;
        let (q, nz) = (self.n_features(), self.nz());
        check_points(z, rows, nz)?;
        if coef.len() != q * width || outputs > width || out.len() != rows * outputs {
            return Err(KoopError::Shape(format!(
                "coefficients must be {q} x {width} and out {rows} x {outputs}"
            )));
        }
        rows_in_parallel(z, nz, out, outputs, |zc, oc| {
            let mut psi = vec![0.0; q];
            for (zr, or) in zc.chunks_exact(nz).zip(oc.chunks_exact_mut(outputs)) {
                d.eval(zr, &mut psi, None, None);
                apply_row(&psi, coef, width, or);
            }
        });
        check_finite(
            "the prediction (the state is too large for this model?)",
            out.iter().copied(),
        )
    }

    /// The one-step prediction `Psi(z) K B` of the first `outputs` entries of `z`.
    pub fn predict(&self, z: &[f64], rows: usize, outputs: usize, out: &mut [f64]) -> Result<()> {
        self.apply(z, rows, &self.kb, self.nz(), outputs, out)
    }
}

impl FittedModel {
    /// Rollout `x_t+1 = Psi([x_t, u_t]) K B[:, :nx]` from `x0` (nx) under `u` (steps x nu), into
    /// `out` ((steps + 1) x nx).
    pub fn simulate(&self, x0: &[f64], u: &[f64], steps: usize, out: &mut [f64]) -> Result<()> {
        let d = self.dictionary()?;
        let (nx, nu, q, nz) = (self.nx, self.nu, self.n_features(), self.nz());
        if x0.len() != nx || u.len() != steps * nu || out.len() != (steps + 1) * nx {
            return Err(KoopError::Shape(format!(
                "x0 must be ({nx},) and U ({steps}, {nu})"
            )));
        }
        check_finite("x0", x0.iter().copied())?;
        check_finite("U", u.iter().copied())?;
        out[..nx].copy_from_slice(x0);
        let (mut z, mut psi) = (vec![0.0; nz], vec![0.0; q]);
        for t in 0..steps {
            z[..nx].copy_from_slice(&out[t * nx..(t + 1) * nx]);
            z[nx..].copy_from_slice(&u[t * nu..(t + 1) * nu]);
            d.eval(&z, &mut psi, None, None);
            apply_row(&psi, &self.kb, nz, &mut out[(t + 1) * nx..(t + 2) * nx]);
        }
        check_finite(
            "the rollout (it diverged: the model is unstable along this input?)",
            out.iter().copied(),
        )
    }

    /// `K B` (row-major Q x nz): the one-step prediction's coefficients.
    pub fn prediction_coefficients(&self) -> &[f64] {
        &self.kb
    }

    /// `D B` (row-major Q x nz) of a `Q x Q` change `d` of `K` (the columns of `d` at the
    /// selected features), or a `Shape` error naming `d` as `name`.
    pub fn selected_columns(&self, d: faer::MatRef<'_, f64>, name: &str) -> Result<Vec<f64>> {
        let q = self.n_features();
        if d.nrows() != q || d.ncols() != q {
            return Err(KoopError::Shape(format!(
                "{name} must be ({q}, {q}), got ({}, {})",
                d.nrows(),
                d.ncols()
            )));
        }
        Ok(row_major(&select_columns(d, self.selection())))
    }

    /// `Psi C` for features `psi` (rows x Q) a user dictionary evaluated: `C = K B` (the
    /// prediction) or a user's `dK B`, first `outputs` columns.
    pub fn apply_features(
        &self,
        psi: &[f64],
        rows: usize,
        coef: &[f64],
        width: usize,
        outputs: usize,
        out: &mut [f64],
    ) -> Result<()> {
        let q = self.n_features();
        if psi.len() != rows * q
            || coef.len() != q * width
            || outputs > width
            || out.len() != rows * outputs
        {
            return Err(KoopError::Shape(format!(
                "features must be ({rows}, {q}) and coefficients ({q}, {width})"
            )));
        }
        check_finite("features", psi.iter().copied())?;
        rows_in_parallel(psi, q, out, outputs, |pc, oc| {
            for (pr, or) in pc.chunks_exact(q).zip(oc.chunks_exact_mut(outputs)) {
                apply_row(pr, coef, width, or);
            }
        });
        check_finite("the prediction", out.iter().copied())
    }
}

/// Rows per parallel work item of the bulk calls (predictions and prediction errors).
const APPLY_CHUNK_ROWS: usize = 256;

/// Runs `f` on matching chunks of input rows (`width_in` values each) and output rows
/// (`width_out` each): on the calling thread for at most [`APPLY_CHUNK_ROWS`] rows (a single point
/// must not pay for a trip through the thread pool), in parallel on rayon's pool above. Every row
/// is computed the same way either way.
fn rows_in_parallel<F>(input: &[f64], width_in: usize, out: &mut [f64], width_out: usize, f: F)
where
    F: Fn(&[f64], &mut [f64]) + Sync,
{
    use rayon::prelude::*;
    if width_out == 0 || width_in == 0 {
        return;
    }
    if out.len() / width_out <= APPLY_CHUNK_ROWS {
        return f(input, out);
    }
    input
        .par_chunks(APPLY_CHUNK_ROWS * width_in)
        .zip(out.par_chunks_mut(APPLY_CHUNK_ROWS * width_out))
        .for_each(|(i, o)| f(i, o));
}

/// `out = psi C[:, :out.len()]` for a row-major `C` of `width` columns: the online estimator's
/// product kernel (one implementation of `Psi C` for predictions, errors and the step).
#[inline]
pub fn apply_row(psi: &[f64], coef: &[f64], width: usize, out: &mut [f64]) {
    if out.len() == width {
        return crate::online::row_times_matrix(psi, coef, width, out);
    }
    let mut small = [0.0f64; 64];
    let mut large = Vec::new();
    let full: &mut [f64] = if width <= small.len() {
        &mut small[..width]
    } else {
        large.resize(width, 0.0);
        &mut large
    };
    crate::online::row_times_matrix(psi, coef, width, full);
    out.copy_from_slice(&full[..out.len()]);
}

fn check_points(z: &[f64], rows: usize, nz: usize) -> Result<()> {
    if z.len() != rows * nz {
        return Err(KoopError::Shape(format!(
            "points must be (n, {nz}) rows of z = [x, u], got {} values for n = {rows}",
            z.len()
        )));
    }
    check_finite("x or u", z.iter().copied())
}

/// Row-major copy of a Q x c matrix.
pub fn row_major(m: &Mat<f64>) -> Vec<f64> {
    let mut v = Vec::with_capacity(m.nrows() * m.ncols());
    for r in 0..m.nrows() {
        for c in 0..m.ncols() {
            v.push(m[(r, c)]);
        }
    }
    v
}

/// Which estimate of the noise-induced error `dK = K_fitted - K_clean`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Estimator {
    /// `E[dK]` to first order from the noise mean (the paper's practical form).
    FirstOrder,
    /// Adds the covariance and second-derivative terms (method.md).
    SecondOrder,
    /// `K_fitted - K_deconvolved`: unbiased Gram moments from the noise distribution.
    Deconvolved,
}

impl FromStr for Estimator {
    type Err = KoopError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "first_order" => Ok(Estimator::FirstOrder),
            "second_order" => Ok(Estimator::SecondOrder),
            "deconvolved" => Ok(Estimator::Deconvolved),
            _ => Err(KoopError::InvalidArgument(format!(
                "estimator must be one of 'deconvolved', 'second_order', 'first_order', got {s:?}"
            ))),
        }
    }
}

impl Estimator {
    pub fn name(self) -> &'static str {
        match self {
            Estimator::FirstOrder => "first_order",
            Estimator::SecondOrder => "second_order",
            Estimator::Deconvolved => "deconvolved",
        }
    }
}

/// How a prediction error is computed from `dK`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ErrorMethod {
    /// `Psi dK B` (exact power sum for a horizon).
    Direct,
    /// Through the eigen-sensitivities, optionally keeping only the dominant `n_modes`.
    Modal { n_modes: Option<usize> },
}

impl ErrorMethod {
    pub fn parse(method: &str, n_modes: Option<usize>) -> Result<Self> {
        match method {
            "direct" if n_modes.is_some() => Err(KoopError::InvalidArgument(
                "n_modes needs method='modal' (the direct formula uses every mode)".into(),
            )),
            "direct" => Ok(ErrorMethod::Direct),
            "modal" => Ok(ErrorMethod::Modal { n_modes }),
            _ => Err(KoopError::InvalidArgument(format!(
                "method must be 'direct' or 'modal', got {method:?}"
            ))),
        }
    }
}

/// Which outputs the online estimator reports.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outputs {
    /// The `nx` state entries.
    State,
    /// The state and the predicted next input (`nz` entries).
    All,
}

impl FromStr for Outputs {
    type Err = KoopError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "state" => Ok(Outputs::State),
            "all" => Ok(Outputs::All),
            _ => Err(KoopError::InvalidArgument(format!(
                "outputs must be 'state' or 'all', got {s:?}"
            ))),
        }
    }
}
