//! Noise models on the states and a counter-based random stream, so that a draw depends only on
//! (seed, sample, trajectory, snapshot) and not on the spans or threads.

use faer::{c64, Mat, Side};

use crate::error::{check_finite, KoopError, Result};
use crate::identity::{Spec, SpecValue};

/// A per-coordinate parameter: a scalar or a 1-D array (a scalar is a length-1 vector).
fn coordinate_vector(spec: &Spec, name: &str) -> Result<Vec<f64>> {
    let (shape, data) = spec.array(name)?;
    if shape.len() > 1 || data.is_empty() {
        return Err(KoopError::Shape(format!(
            "{name} must be a scalar or a 1-D array, got shape {shape:?}"
        )));
    }
    check_finite(name, data.iter().copied())?;
    Ok(data)
}

/// The per-coordinate parameters `names` of `spec`, broadcast to one length (a length-1 one is
/// repeated); the only parameters `spec` may have.
fn per_coordinate<const N: usize>(
    spec: &Spec,
    what: &str,
    names: [&str; N],
) -> Result<[Vec<f64>; N]> {
    spec.check_names(what, &names)?;
    let mut vs: [Vec<f64>; N] = std::array::from_fn(|_| Vec::new());
    for (v, name) in vs.iter_mut().zip(names) {
        *v = coordinate_vector(spec, name)?;
    }
    let (longest, n) = names
        .iter()
        .zip(&vs)
        .map(|(name, v)| (*name, v.len()))
        .max_by_key(|&(_, len)| len)
        .unwrap_or(("", 1));
    for (v, name) in vs.iter_mut().zip(names) {
        if v.len() == 1 {
            *v = vec![v[0]; n];
        } else if v.len() != n {
            return Err(KoopError::Shape(format!(
                "{name} (length {}) and {longest} (length {n}) do not broadcast",
                v.len()
            )));
        }
    }
    Ok(vs)
}

/// Noise on the `nx` states, independent across snapshots.
#[derive(Clone, Debug)]
pub enum NoiseModel {
    /// Per state uniform on `[low_i, high_i]`.
    Uniform { low: Vec<f64>, high: Vec<f64> },
    /// Per state Gaussian with `mean_i` and standard deviation `std_i` (independent states).
    Gaussian { mean: Vec<f64>, std: Vec<f64> },
    /// Explicit samples (`n` rows of `nx`, row-major); draws pick rows uniformly with replacement.
    Samples { rows: Vec<f64>, nx: usize },
    /// Per state Laplace with `mean_i` and scale `scale_i > 0`: density
    /// `exp(-|e - mean| / scale) / (2 scale)`, variance `2 scale^2` (heavy-tailed sensor noise).
    Laplace { mean: Vec<f64>, scale: Vec<f64> },
}

impl NoiseModel {
    /// The model a [`Spec`] describes, every parameter validated (the messages name it). Kinds:
    /// `uniform` (`low`, `high`), `gaussian` (`mean`, `std`), `samples` (`samples`, (S, n) or
    /// (S,)), `laplace` (`mean`, `scale`), and `paper_uniform` (`c`, `scale`: the paper's
    /// uniform on `[0, c scale]`).
    /// Per-coordinate parameters are scalars or 1-D arrays, a length-1 one broadcast to the
    /// others' length.
    pub fn from_spec(spec: &Spec) -> Result<NoiseModel> {
        let model = match spec.kind.as_str() {
            "uniform" => {
                let [low, high] = per_coordinate(spec, "uniform noise", ["low", "high"])?;
                if let Some(i) = (0..low.len()).find(|&i| high[i] < low[i]) {
                    return Err(KoopError::InvalidArgument(format!(
                        "uniform noise needs high >= low for every state, got high[{i}] = {} < \
                         low[{i}] = {}",
                        high[i], low[i]
                    )));
                }
                NoiseModel::Uniform { low, high }
            }
            "gaussian" => {
                let [mean, std] = per_coordinate(spec, "gaussian noise", ["mean", "std"])?;
                if let Some(i) = std.iter().position(|&s| s < 0.0) {
                    return Err(KoopError::InvalidArgument(format!(
                        "gaussian noise needs std >= 0, got std[{i}] = {}",
                        std[i]
                    )));
                }
                NoiseModel::Gaussian { mean, std }
            }
            "laplace" => {
                let [mean, scale] = per_coordinate(spec, "laplace noise", ["mean", "scale"])?;
                if let Some(i) = scale.iter().position(|&b| b <= 0.0) {
                    return Err(KoopError::InvalidArgument(format!(
                        "laplace noise needs scale > 0, got scale[{i}] = {}",
                        scale[i]
                    )));
                }
                NoiseModel::Laplace { mean, scale }
            }
            "samples" => {
                spec.check_names("sampled noise", &["samples"])?;
                let (shape, rows) = spec.array("samples")?;
                let (s, n) = match shape[..] {
                    [s] => (s, 1),
                    [s, n] => (s, n),
                    _ => (0, 0),
                };
                if s == 0 || n == 0 {
                    return Err(KoopError::Shape(format!(
                        "samples must have shape (S, nx) with S, nx >= 1, got {shape:?}"
                    )));
                }
                check_finite("samples", rows.iter().copied())?;
                NoiseModel::Samples { rows, nx: n }
            }
            "paper_uniform" => {
                spec.check_names("paper_uniform", &["c", "scale"])?;
                let c = spec.real("c")?;
                if !(c.is_finite() && c >= 0.0) {
                    return Err(KoopError::InvalidArgument(format!(
                        "c must be a finite scalar >= 0, got {c}"
                    )));
                }
                let scale = coordinate_vector(spec, "scale")?;
                if scale.iter().any(|s| !(s.is_finite() && *s >= 0.0)) {
                    return Err(KoopError::InvalidArgument(format!(
                        "scale must be finite and >= 0 (use |x(0)|), got {scale:?}"
                    )));
                }
                let high: Vec<f64> = scale.iter().map(|s| c * s).collect();
                if high.iter().any(|h| !h.is_finite()) {
                    return Err(KoopError::NonFinite(format!(
                        "c * scale is too large: the noise bounds overflow (c = {c})"
                    )));
                }
                NoiseModel::Uniform {
                    low: vec![0.0; high.len()],
                    high,
                }
            }
            other => {
                return Err(KoopError::InvalidArgument(format!(
                    "unknown noise model kind {other:?}"
                )))
            }
        };
        model.validate(model.nx())?;
        let cov = model.covariance();
        if model
            .mean()
            .iter()
            .chain(cov.col_iter().flat_map(|c| c.iter()))
            .any(|v| !v.is_finite())
        {
            let names: Vec<&str> = spec.params.iter().map(|(n, _)| n.as_str()).collect();
            return Err(KoopError::NonFinite(format!(
                "the noise's mean or covariance overflows: {} too large for float64",
                names.join(" and ")
            )));
        }
        Ok(model)
    }

    /// The one description of this model ([`NoiseModel::from_spec`] rebuilds it); pickling and
    /// fingerprints go through it.
    pub fn spec(&self) -> Spec {
        let v = Spec::vector;
        match self {
            NoiseModel::Uniform { low, high } => {
                Spec::new("uniform", vec![("low", v(low)), ("high", v(high))])
            }
            NoiseModel::Gaussian { mean, std } => {
                Spec::new("gaussian", vec![("mean", v(mean)), ("std", v(std))])
            }
            NoiseModel::Laplace { mean, scale } => {
                Spec::new("laplace", vec![("mean", v(mean)), ("scale", v(scale))])
            }
            NoiseModel::Samples { rows, nx } => Spec::new(
                "samples",
                vec![(
                    "samples",
                    SpecValue::Array {
                        shape: vec![rows.len() / nx, *nx],
                        data: rows.clone(),
                    },
                )],
            ),
        }
    }

    /// The same model on `n` coordinates: itself when `n == nx()`, and a one-coordinate model
    /// with per-coordinate parameters repeated (independent coordinates with the same law).
    pub fn expand(&self, n: usize) -> Result<NoiseModel> {
        let have = self.nx();
        if n == have {
            return Ok(self.clone());
        }
        let mut spec = self.spec();
        let per_coordinate = spec
            .params
            .iter()
            .all(|(_, v)| matches!(v, SpecValue::Array { shape, .. } if shape[..] == [1]));
        if n == 0 || have != 1 || !per_coordinate {
            let hint = if matches!(self, NoiseModel::Samples { .. }) && n > 0 {
                "; give samples with one column per state"
            } else {
                ""
            };
            return Err(KoopError::Shape(format!(
                "cannot expand a noise model with {have} states to {n} states{hint}"
            )));
        }
        for (_, v) in spec.params.iter_mut() {
            if let SpecValue::Array { shape, data } = v {
                *shape = vec![n];
                *data = vec![data[0]; n];
            }
        }
        NoiseModel::from_spec(&spec)
    }

    /// The noise `f e` (`f > 0`): every draw scaled by `f`. Every parameter of a noise model is
    /// in the units of the noise, so each is scaled by `f`.
    pub fn scaled(&self, f: f64) -> Result<NoiseModel> {
        if !(f.is_finite() && f > 0.0) {
            return Err(KoopError::InvalidArgument(format!(
                "the noise scale factor must be finite and > 0, got {f}"
            )));
        }
        let mut spec = self.spec();
        for (_, v) in spec.params.iter_mut() {
            if let SpecValue::Array { data, .. } = v {
                data.iter_mut().for_each(|x| *x *= f);
            }
        }
        NoiseModel::from_spec(&spec)
    }

    /// `prod(shape)` independent draws (each of `nx()` values) from the stream keyed by `seed`:
    /// returns the shape of the result (`shape + [nx]`) and its row-major values. The same seed
    /// gives the same draws.
    pub fn sample(&self, shape: &[i64], seed: u64) -> Result<(Vec<usize>, Vec<f64>)> {
        if shape.iter().any(|&s| s < 0) {
            return Err(KoopError::InvalidArgument(format!(
                "sample shape must be non-negative, got {shape:?}"
            )));
        }
        let nx = self.nx();
        let mut dims: Vec<usize> = shape.iter().map(|&s| s as usize).collect();
        dims.push(nx);
        let len = dims
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .ok_or_else(|| {
                KoopError::ResourceLimit(format!("sample shape {shape:?} is too large"))
            })?;
        crate::guard::check(
            "the noise draws",
            crate::guard::f64_bytes(&[len]),
            "the sample shape",
            "",
        )?;
        let mut out = crate::guard::try_vec(len, 0.0, "the noise draws")?;
        let zero = vec![0.0; nx];
        let mut rng = Stream::new(seed, &[]);
        for row in out.chunks_exact_mut(nx.max(1)) {
            self.centered_draw(&mut rng, &zero, row);
        }
        Ok((dims, out))
    }

    pub fn validate(&self, nx: usize) -> Result<()> {
        let fail = |m: String| Err(KoopError::InvalidArgument(m));
        match self {
            NoiseModel::Uniform { low, high } => {
                if low.len() != nx || high.len() != nx {
                    return fail(format!(
                        "uniform noise needs low and high of length nx = {nx}"
                    ));
                }
                check_finite("noise low", low.iter().copied())?;
                check_finite("noise high", high.iter().copied())?;
                if low.iter().zip(high).any(|(l, h)| h < l) {
                    return fail("uniform noise needs high >= low for every state".into());
                }
            }
            NoiseModel::Gaussian { mean, std } => {
                if mean.len() != nx || std.len() != nx {
                    return fail(format!(
                        "gaussian noise needs mean and std of length nx = {nx}"
                    ));
                }
                check_finite("noise mean", mean.iter().copied())?;
                check_finite("noise std", std.iter().copied())?;
                if std.iter().any(|&s| s < 0.0) {
                    return fail("gaussian noise needs std >= 0".into());
                }
            }
            NoiseModel::Laplace { mean, scale } => {
                if mean.len() != nx || scale.len() != nx {
                    return fail(format!(
                        "laplace noise needs mean and scale of length nx = {nx}"
                    ));
                }
                check_finite("noise mean", mean.iter().copied())?;
                check_finite("noise scale", scale.iter().copied())?;
                if scale.iter().any(|&b| b <= 0.0) {
                    return fail("laplace noise needs scale > 0".into());
                }
            }
            NoiseModel::Samples { rows, nx: n } => {
                if *n != nx || rows.is_empty() || rows.len() % nx != 0 {
                    return fail(format!(
                        "noise samples must be an (S, {nx}) array with S >= 1"
                    ));
                }
                check_finite("noise samples", rows.iter().copied())?;
            }
        }
        Ok(())
    }
    /// Refuses (`Unsupported`) sampled noise whose columns are visibly correlated: the
    /// deconvolved estimator needs noise independent across coordinates (it uses each column's
    /// marginal). A sample correlation counts as visible above `max(0.05, 4 / sqrt(S))`, four
    /// standard errors of a correlation of independent columns. Parametric models are
    /// independent by construction.
    pub fn check_independent(&self) -> Result<()> {
        let NoiseModel::Samples { rows, nx } = self else {
            return Ok(());
        };
        let n = rows.len() / nx;
        let cov = self.covariance();
        let tol = (4.0 / (n as f64).sqrt()).max(0.05);
        for i in 0..*nx {
            for j in 0..i {
                let d = (cov[(i, i)] * cov[(j, j)]).sqrt();
                if d > 0.0 && (cov[(i, j)] / d).abs() > tol {
                    return Err(KoopError::Unsupported(format!(
                        "the noise samples of coordinates {j} and {i} are correlated (sample \
                         correlation {:.3} over {n} samples), but the deconvolved estimator needs \
                         noise independent across coordinates",
                        cov[(i, j)] / d
                    )));
                }
            }
        }
        Ok(())
    }

    pub fn nx(&self) -> usize {
        match self {
            NoiseModel::Uniform { low, .. } => low.len(),
            NoiseModel::Gaussian { mean, .. } | NoiseModel::Laplace { mean, .. } => mean.len(),
            NoiseModel::Samples { nx, .. } => *nx,
        }
    }

    /// Per-state mean `mu` (nx).
    pub fn mean(&self) -> Vec<f64> {
        match self {
            NoiseModel::Uniform { low, high } => low
                .iter()
                .zip(high)
                .map(|(l, h)| 0.5 * l + 0.5 * h)
                .collect(),
            NoiseModel::Gaussian { mean, .. } | NoiseModel::Laplace { mean, .. } => mean.clone(),
            NoiseModel::Samples { rows, nx } => {
                let n = rows.len() / nx;
                (0..*nx)
                    .map(|i| (0..n).map(|r| rows[r * nx + i]).sum::<f64>() / n as f64)
                    .collect()
            }
        }
    }

    /// Covariance `S` (nx x nx) of one snapshot's noise.
    pub fn covariance(&self) -> Mat<f64> {
        let nx = self.nx();
        match self {
            NoiseModel::Uniform { low, high } => Mat::from_fn(nx, nx, |i, j| {
                if i == j {
                    (high[i] - low[i]).powi(2) / 12.0
                } else {
                    0.0
                }
            }),
            NoiseModel::Gaussian { std, .. } => {
                Mat::from_fn(nx, nx, |i, j| if i == j { std[i] * std[i] } else { 0.0 })
            }
            NoiseModel::Laplace { scale, .. } => Mat::from_fn(nx, nx, |i, j| {
                if i == j {
                    2.0 * scale[i] * scale[i]
                } else {
                    0.0
                }
            }),
            NoiseModel::Samples { rows, .. } => {
                let n = rows.len() / nx;
                let mu = self.mean();
                // Population covariance of the given samples: they are the distribution.
                Mat::from_fn(nx, nx, |i, j| {
                    (0..n)
                        .map(|r| (rows[r * nx + i] - mu[i]) * (rows[r * nx + j] - mu[j]))
                        .sum::<f64>()
                        / n as f64
                })
            }
        }
    }

    /// Writes one draw minus `mu` (nx values) from the stream `rng` (`mu` the mean: a centered
    /// draw; `mu = 0`: a draw).
    pub fn centered_draw(&self, rng: &mut Stream, mu: &[f64], out: &mut [f64]) {
        match self {
            NoiseModel::Uniform { low, high } => {
                for i in 0..out.len() {
                    out[i] = low[i] + (high[i] - low[i]) * rng.uniform() - mu[i];
                }
            }
            NoiseModel::Gaussian { mean, std } => {
                // (mean - mu) is exactly 0 for a centered draw.
                let mut i = 0;
                while i < out.len() {
                    let (a, b) = rng.normal_pair();
                    out[i] = (mean[i] - mu[i]) + std[i] * a;
                    if i + 1 < out.len() {
                        out[i + 1] = (mean[i + 1] - mu[i + 1]) + std[i + 1] * b;
                    }
                    i += 2;
                }
            }
            NoiseModel::Laplace { mean, scale } => {
                // The difference of two independent unit exponentials -ln(1 - u), u in [0, 1).
                for i in 0..out.len() {
                    let (a, b) = (rng.uniform(), rng.uniform());
                    out[i] = (mean[i] - mu[i]) + scale[i] * ((-b).ln_1p() - (-a).ln_1p());
                }
            }
            NoiseModel::Samples { rows, nx } => {
                let n = rows.len() / nx;
                let r = ((rng.uniform() * n as f64) as usize).min(n - 1);
                for i in 0..out.len() {
                    out[i] = rows[r * nx + i] - mu[i];
                }
            }
        }
    }
}

/// The draws of one ensemble member on one trajectory come from one stream per aligned span of
/// `SPAN_PAIRS` snapshots (rows `j*BP .. (j+1)*BP`), consumed row by row: cheap to generate in
/// the streaming pass, and a function of (seed, sample, trajectory, row) only.
pub fn row_span_stream(seed: u64, sample: usize, trajectory: usize, row_span: usize) -> Stream {
    Stream::new(seed, &[sample as u64, trajectory as u64, row_span as u64])
}

/// The centered draw (nx) of ensemble member `sample` at snapshot `row` of `trajectory`, replayed
/// from its span stream (for tests and inspection; the pass itself draws sequentially).
pub fn snapshot_draw(
    noise: &NoiseModel,
    seed: u64,
    sample: usize,
    trajectory: usize,
    row: usize,
    out: &mut [f64],
) {
    let bp = crate::data::SPAN_PAIRS;
    let mu = noise.mean();
    let mut st = row_span_stream(seed, sample, trajectory, row / bp);
    for _ in 0..=row % bp {
        noise.centered_draw(&mut st, &mu, out);
    }
}

/// A symmetric square root `C` with `C C^T = S` for a PSD `S` (negative eigenvalues clipped).
pub fn psd_sqrt(s: &Mat<f64>) -> Result<Mat<f64>> {
    let n = s.nrows();
    let evd = s.self_adjoint_eigen(Side::Lower).map_err(|e| {
        KoopError::Numerical(format!(
            "eigendecomposition of the noise covariance failed: {e:?}"
        ))
    })?;
    let (u, d) = (evd.U(), evd.S().column_vector());
    Ok(Mat::from_fn(n, n, |i, j| u[(i, j)] * d[j].max(0.0).sqrt()))
}

/// SplitMix64 stream keyed by a counter: cheap, statistically sound for Monte Carlo draws, and
/// reproducible regardless of the order in which snapshots are visited.
#[derive(Clone, Debug)]
pub struct Stream(u64);

impl Stream {
    pub fn new(seed: u64, key: &[u64]) -> Self {
        let mut s = Stream(seed ^ 0x9E37_79B9_7F4A_7C15);
        for &k in key {
            s.0 ^= k.wrapping_mul(0xD1B5_4A32_D192_ED03);
            s.next_u64();
        }
        s
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform on [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Two independent standard normals (Box-Muller).
    pub fn normal_pair(&mut self) -> (f64, f64) {
        let u1 = 1.0 - self.uniform();
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let t = std::f64::consts::TAU * u2;
        (r * t.cos(), r * t.sin())
    }
}

// ---------------------------------------------------------------------------------------------
// Per-coordinate noise: raw moments, characteristic function, mixed moments
// ---------------------------------------------------------------------------------------------

/// The noise of one coordinate: a marginal of a [`NoiseModel`].
///
/// The deconvolved estimators use the marginals only, so they assume the noise independent
/// across coordinates; for `Samples` the joint law of a row is replaced by the product of its
/// columns' empirical laws (dependence between the columns of the given samples is ignored).
#[derive(Clone, Debug, PartialEq)]
pub enum Marginal {
    /// Uniform on `[low, high]`.
    Uniform { low: f64, high: f64 },
    /// Gaussian with mean `mean` and standard deviation `std`.
    Gaussian { mean: f64, std: f64 },
    /// The empirical distribution of `values` (each with weight `1 / len`).
    Samples { values: Vec<f64> },
    /// Laplace with mean `mean` and scale `scale`.
    Laplace { mean: f64, scale: f64 },
}

impl NoiseModel {
    /// The marginal of coordinate `i` (`i < self.nx()`).
    pub fn marginal(&self, i: usize) -> Result<Marginal> {
        let n = self.nx();
        if i >= n {
            return Err(KoopError::InvalidArgument(format!(
                "the noise model has {n} coordinates, asked for coordinate {i}"
            )));
        }
        Ok(match self {
            NoiseModel::Uniform { low, high } => Marginal::Uniform {
                low: low[i],
                high: high[i],
            },
            NoiseModel::Gaussian { mean, std } => Marginal::Gaussian {
                mean: mean[i],
                std: std[i],
            },
            NoiseModel::Samples { rows, nx } => Marginal::Samples {
                values: rows.iter().skip(i).step_by(*nx).copied().collect(),
            },
            NoiseModel::Laplace { mean, scale } => Marginal::Laplace {
                mean: mean[i],
                scale: scale[i],
            },
        })
    }

    /// The marginals of all `nx()` coordinates.
    pub fn marginals(&self) -> Vec<Marginal> {
        (0..self.nx())
            .map(|i| self.marginal(i).expect("index below nx"))
            .collect()
    }
}

impl Marginal {
    /// The law's name, for messages ("uniform", "Gaussian", ...).
    pub fn describe(&self) -> &'static str {
        match self {
            Marginal::Uniform { .. } => "uniform",
            Marginal::Gaussian { .. } => "Gaussian",
            Marginal::Samples { .. } => "given by samples",
            Marginal::Laplace { .. } => "Laplace",
        }
    }

    /// `E[e]`.
    pub fn mean(&self) -> f64 {
        match self {
            Marginal::Uniform { low, high } => low + 0.5 * (high - low),
            Marginal::Gaussian { mean, .. } | Marginal::Laplace { mean, .. } => *mean,
            Marginal::Samples { values } => values.iter().sum::<f64>() / values.len() as f64,
        }
    }

    /// The law of `e - E[e]`.
    pub fn centered(&self) -> Marginal {
        match self {
            Marginal::Uniform { low, high } => {
                let d = 0.5 * (high - low);
                Marginal::Uniform { low: -d, high: d }
            }
            Marginal::Gaussian { std, .. } => Marginal::Gaussian {
                mean: 0.0,
                std: *std,
            },
            Marginal::Samples { values } => {
                let m = self.mean();
                Marginal::Samples {
                    values: values.iter().map(|v| v - m).collect(),
                }
            }
            Marginal::Laplace { scale, .. } => Marginal::Laplace {
                mean: 0.0,
                scale: *scale,
            },
        }
    }

    /// Raw moments `E[e^j]`, `j = 0..=n` (len `n + 1`).
    pub fn raw_moments(&self, n: usize) -> Vec<f64> {
        self.mixed_moments(n, 0.0).iter().map(|m| m.re).collect()
    }

    /// The characteristic function `phi(k) = E[exp(i k e)]`.
    pub fn characteristic(&self, k: f64) -> c64 {
        self.mixed_moments(0, k)[0]
    }

    /// Mixed moments `E[e^j exp(i k e)]`, `j = 0..=n` (len `n + 1`); `j = 0` is `phi(k)` and
    /// `k = 0` gives the raw moments.
    ///
    /// Uniform: with `e = c + d t`, `t ~ U[-1, 1]` (`c` the midpoint, `d` the half-width),
    /// `E[e^j e^{ike}] = e^{ikc} sum_i C(j, i) c^(j-i) d^i E[t^i e^{i k d t}]`, the unit moments
    /// from a power series for `|k d| <= 1` (no cancellation, so narrow intervals stay exact), by
    /// integration by parts where that recursion is stable (`i <= |k d|`), and by 64-point
    /// Gauss-Legendre quadrature otherwise. Gaussian `N(m, s^2)`: `e^{ike}` tilts the law to
    /// `N(m + i k s^2, s^2)`, so `E[e^j e^{ike}] = phi(k) M_j` with `M_j = mu M_{j-1} + (j - 1)
    /// s^2 M_{j-2}`, `mu = m + i k s^2`, `phi(k) = exp(i k m - k^2 s^2 / 2)`. Samples: the
    /// empirical means. Laplace, `e = m + x` with `x` of density `exp(-|x| / b) / (2 b)`:
    /// `E[x^i e^{ikx}] = (i! b^i / 2) ((1 - i k b)^-(i+1) + (-1)^i (1 + i k b)^-(i+1))` (the two
    /// half-lines), so `phi(k) = e^{ikm} / (1 + b^2 k^2)`, raw centered moments `i! b^i` for even
    /// `i` and 0 for odd; then the binomial expansion around `m`.
    pub fn mixed_moments(&self, n: usize, k: f64) -> Vec<c64> {
        match self {
            Marginal::Uniform { low, high } => {
                let d = 0.5 * (high - low);
                let c = low + d;
                // d^i U_i, then the binomial expansion around the midpoint.
                let mut scaled = unit_uniform_moments(n, k * d);
                let mut p = 1.0;
                for u in scaled.iter_mut() {
                    *u *= p;
                    p *= d;
                }
                shifted_moments(&scaled, c, k)
            }
            Marginal::Gaussian { mean, std } => {
                let s2 = std * std;
                let mu = c64::new(*mean, k * s2);
                let phi = c64::new((k * mean).cos(), (k * mean).sin()) * (-0.5 * k * k * s2).exp();
                let mut m = vec![c64::new(0.0, 0.0); n + 1];
                m[0] = c64::new(1.0, 0.0);
                if n >= 1 {
                    m[1] = mu;
                }
                for j in 2..=n {
                    m[j] = mu * m[j - 1] + m[j - 2] * ((j - 1) as f64 * s2);
                }
                m.into_iter().map(|v| phi * v).collect()
            }
            Marginal::Laplace { mean, scale } => {
                let one = c64::new(1.0, 0.0);
                let (minus, plus) = (
                    one / c64::new(1.0, -k * scale),
                    one / c64::new(1.0, k * scale),
                );
                // x-moments: (i! b^i / 2) (minus^(i+1) + (-1)^i plus^(i+1)).
                let mut centered = Vec::with_capacity(n + 1);
                let (mut pm, mut pp, mut f) = (minus, plus, 0.5);
                for i in 0..=n {
                    let sign = if i % 2 == 0 { 1.0 } else { -1.0 };
                    centered.push((pm + pp * sign) * f);
                    pm *= minus;
                    pp *= plus;
                    f *= (i + 1) as f64 * scale;
                }
                shifted_moments(&centered, *mean, k)
            }
            Marginal::Samples { values } => {
                let mut m = vec![c64::new(0.0, 0.0); n + 1];
                for &v in values {
                    let mut t = c64::new((k * v).cos(), (k * v).sin());
                    for mj in m.iter_mut() {
                        *mj += t;
                        t *= v;
                    }
                }
                let inv = 1.0 / values.len() as f64;
                m.into_iter().map(|v| v * inv).collect()
            }
        }
    }
}

/// `E[(c + x)^j e^{ik(c + x)}]`, `j = 0..=n`, from `centered[i] = E[x^i e^{ikx}]`, by the
/// binomial expansion around `c`.
fn shifted_moments(centered: &[c64], c: f64, k: f64) -> Vec<c64> {
    let shift = c64::new((k * c).cos(), (k * c).sin());
    (0..centered.len())
        .map(|j| {
            let mut s = c64::new(0.0, 0.0);
            let mut binom = 1.0;
            for (i, &x) in centered.iter().enumerate().take(j + 1) {
                s += x * (binom * c.powi((j - i) as i32));
                binom = binom * (j - i) as f64 / (i + 1) as f64;
            }
            shift * s
        })
        .collect()
}

/// Quadrature nodes used for the unit-uniform moments where neither the series nor the
/// recursion is accurate: exact for polynomials of degree 127, and to rounding for
/// `t^i e^{i theta t}` with `|theta| <= 60`.
const GAUSS_LEGENDRE_POINTS: usize = 64;

/// `E[t^i exp(i theta t)]` for `t ~ U[-1, 1]`, `i = 0..=n`: real for even `i`, imaginary for odd.
fn unit_uniform_moments(n: usize, theta: f64) -> Vec<c64> {
    let a = theta.abs();
    let mut re = vec![0.0; n + 1]; // even i: the value; odd i: the imaginary part
    if a <= 1.0 {
        // sum over m with i + m even of (i a)^m / (m! (i + m + 1)); a^m / m! <= 1 / m!.
        const TERMS: usize = 30;
        let mut f = [0.0f64; TERMS];
        f[0] = 1.0;
        for m in 1..TERMS {
            f[m] = f[m - 1] * a / m as f64;
        }
        for (i, out) in re.iter_mut().enumerate() {
            let mut s = 0.0;
            // Smallest terms first.
            for m in (i % 2..TERMS).step_by(2).rev() {
                let sign = if (m / 2) % 2 == 0 { 1.0 } else { -1.0 };
                s += sign * f[m] / (i + m + 1) as f64;
            }
            *out = s;
        }
    } else {
        // Integration by parts, C_i = int_0^1 t^i cos(a t), S_i = int_0^1 t^i sin(a t):
        // C_i = sin a / a - (i / a) S_{i-1}, S_i = -cos a / a + (i / a) C_{i-1}; each step
        // multiplies earlier errors by i / a, so it is used while i <= a.
        let (s, c) = a.sin_cos();
        let stable = (a.floor() as usize).min(n);
        let (mut ci, mut si) = (s / a, (1.0 - c) / a);
        re[0] = ci;
        for i in 1..=stable {
            let f = i as f64 / a;
            let (cn, sn) = (s / a - f * si, -c / a + f * ci);
            ci = cn;
            si = sn;
            re[i] = if i % 2 == 0 { ci } else { si };
        }
        if stable < n {
            let owned;
            let (x, w): (&[f64], &[f64]) = if a <= 60.0 || n < 120 {
                let nodes = gauss_legendre_64();
                (&nodes.0, &nodes.1)
            } else {
                owned = gauss_legendre((a as usize + n / 2 + 40) & !1);
                (&owned.0, &owned.1)
            };
            for i in stable + 1..=n {
                let mut acc = 0.0;
                for (&xk, &wk) in x.iter().zip(w) {
                    let t = if i % 2 == 0 {
                        (a * xk).cos()
                    } else {
                        (a * xk).sin()
                    };
                    acc += wk * xk.powi(i as i32) * t;
                }
                re[i] = acc;
            }
        }
    }
    re.iter()
        .enumerate()
        .map(|(i, &v)| {
            if i % 2 == 0 {
                c64::new(v, 0.0)
            } else {
                // U_i(-theta) = conj(U_i(theta)).
                c64::new(0.0, if theta < 0.0 { -v } else { v })
            }
        })
        .collect()
}

/// The positive half of the `n`-point Gauss-Legendre rule on `[-1, 1]` (`n` even): nodes and
/// weights, by Newton's method on the Legendre recurrence.
fn gauss_legendre(n: usize) -> (Vec<f64>, Vec<f64>) {
    let n = n.max(2);
    let (mut xs, mut ws) = (Vec::with_capacity(n / 2), Vec::with_capacity(n / 2));
    for k in 1..=n / 2 {
        let mut x = (std::f64::consts::PI * (k as f64 - 0.25) / (n as f64 + 0.5)).cos();
        let mut dp = 1.0;
        for _ in 0..100 {
            let (mut p0, mut p1) = (1.0, x);
            for j in 2..=n {
                let p2 = ((2 * j - 1) as f64 * x * p1 - (j - 1) as f64 * p0) / j as f64;
                p0 = p1;
                p1 = p2;
            }
            dp = n as f64 * (x * p1 - p0) / (x * x - 1.0);
            let dx = p1 / dp;
            x -= dx;
            if dx.abs() <= 1e-16 {
                break;
            }
        }
        xs.push(x);
        ws.push(2.0 / ((1.0 - x * x) * dp * dp));
    }
    (xs, ws)
}

fn gauss_legendre_64() -> &'static (Vec<f64>, Vec<f64>) {
    static NODES: std::sync::OnceLock<(Vec<f64>, Vec<f64>)> = std::sync::OnceLock::new();
    NODES.get_or_init(|| gauss_legendre(GAUSS_LEGENDRE_POINTS))
}
