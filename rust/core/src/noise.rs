//! Noise models on the states and a counter-based random stream, so that a draw depends only on
//! (seed, sample, trajectory, snapshot) and not on blocking or threads.

use faer::{Mat, Side};

use crate::error::{check_finite, KoopError, Result};

/// Noise on the `nx` states, independent across snapshots.
#[derive(Clone, Debug)]
pub enum NoiseModel {
    /// Per state uniform on `[low_i, high_i]`.
    Uniform { low: Vec<f64>, high: Vec<f64> },
    /// Per state Gaussian with `mean_i` and standard deviation `std_i` (independent states).
    Gaussian { mean: Vec<f64>, std: Vec<f64> },
    /// Explicit samples (`n` rows of `nx`, row-major); draws pick rows uniformly with replacement.
    Samples { rows: Vec<f64>, nx: usize },
}

impl NoiseModel {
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

    pub fn nx(&self) -> usize {
        match self {
            NoiseModel::Uniform { low, .. } => low.len(),
            NoiseModel::Gaussian { mean, .. } => mean.len(),
            NoiseModel::Samples { nx, .. } => *nx,
        }
    }

    /// Per-state mean `mu` (nx).
    pub fn mean(&self) -> Vec<f64> {
        match self {
            NoiseModel::Uniform { low, high } => {
                low.iter().zip(high).map(|(l, h)| 0.5 * (l + h)).collect()
            }
            NoiseModel::Gaussian { mean, .. } => mean.clone(),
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

    /// Writes one draw minus the mean (nx values) from the stream `rng`.
    pub fn centered_draw(&self, rng: &mut Stream, mu: &[f64], out: &mut [f64]) {
        match self {
            NoiseModel::Uniform { low, high } => {
                for i in 0..out.len() {
                    out[i] = low[i] + (high[i] - low[i]) * rng.uniform() - mu[i];
                }
            }
            NoiseModel::Gaussian { std, .. } => {
                let mut i = 0;
                while i < out.len() {
                    let (a, b) = rng.normal_pair();
                    out[i] = std[i] * a;
                    if i + 1 < out.len() {
                        out[i + 1] = std[i + 1] * b;
                    }
                    i += 2;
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

/// The draws of one ensemble member on one trajectory come from one stream per aligned block of
/// `BLOCK_PAIRS` snapshots (rows `j*BP .. (j+1)*BP`), consumed row by row: cheap to generate in
/// the streaming pass, and a function of (seed, sample, trajectory, row) only.
pub fn row_block_stream(seed: u64, sample: usize, trajectory: usize, row_block: usize) -> Stream {
    Stream::new(seed, &[sample as u64, trajectory as u64, row_block as u64])
}

/// The centered draw (nx) of ensemble member `sample` at snapshot `row` of `trajectory`, replayed
/// from its block stream (for tests and inspection; the pass itself draws sequentially).
pub fn snapshot_draw(
    noise: &NoiseModel,
    seed: u64,
    sample: usize,
    trajectory: usize,
    row: usize,
    out: &mut [f64],
) {
    let bp = crate::data::BLOCK_PAIRS;
    let mu = noise.mean();
    let mut st = row_block_stream(seed, sample, trajectory, row / bp);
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
