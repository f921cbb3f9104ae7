//! The measurement-noise variance of each state coordinate, estimated from the noisy
//! trajectories themselves (method.md, "The noise level from the data").
//!
//! Measurement noise is white from snapshot to snapshot while the states are smooth at the
//! sampling rate: the `k`-th difference `d_t = sum_j c_j w_(t+j)` (`c_j = (-1)^(k-j) C(k, j)`) of
//! a noisy coordinate has variance `C(2k, k) s^2` plus the signal's own, which is small. The part
//! the inputs drive is not small (an input moves a state within one step), so the differences are
//! regressed on the inputs that act inside their window, `[1, u_t, ..., u_(t+k-1)]`, and the
//! residual variance is used. The pass keeps only the normal equations of that regression, so
//! chunks (trajectories) merge by adding sums, and it never differences across a trajectory
//! boundary. Orders `k` and `k + 1` are formed together: under white noise and a negligible
//! signal they agree, and their disagreement is the white-noise diagnostic.
//!
//! The mean of the noise is not identifiable (a constant offset looks like the signal); it is
//! given by the caller.

use faer::{Mat, Side};
use rayon::prelude::*;

use crate::data::Data;
use crate::error::{check_finite, KoopError, Result};
use crate::noise::NoiseModel;

/// The shape assumed for the noise distribution: the returned model's family, and the fourth
/// cumulant in the standard errors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NoiseShape {
    Gaussian,
    Uniform,
}

impl NoiseShape {
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "gaussian" => Ok(NoiseShape::Gaussian),
            "uniform" => Ok(NoiseShape::Uniform),
            _ => Err(KoopError::InvalidArgument(format!(
                "shape must be 'gaussian' or 'uniform', got {s:?}"
            ))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            NoiseShape::Gaussian => "gaussian",
            NoiseShape::Uniform => "uniform",
        }
    }

    /// Excess kurtosis `E[e^4] / s^4 - 3`.
    pub fn excess_kurtosis(self) -> f64 {
        match self {
            NoiseShape::Gaussian => 0.0,
            NoiseShape::Uniform => -1.2,
        }
    }
}

/// Largest accepted difference order.
pub const MAX_ORDER: usize = 8;

/// The coefficients `c_j = (-1)^(k-j) C(k, j)` of the `k`-th forward difference.
pub fn difference_coefficients(k: usize) -> Vec<f64> {
    let mut c = vec![0.0; k + 1];
    let mut b = 1.0f64;
    for j in 0..=k {
        c[j] = if (k - j).is_multiple_of(2) { b } else { -b };
        b = b * (k - j) as f64 / (j + 1) as f64;
    }
    c
}

/// `sum_h [2 (sum_j a_j b_(j+h))^2 + kappa sum_j a_j^2 b_(j+h)^2]` over every lag `h`: for white
/// noise of unit variance and excess kurtosis `kappa`, the long-run covariance of the squared
/// filtered series `(a * e)_t^2` and `(b * e)_t^2`, per observation.
pub fn squared_filter_covariance(a: &[f64], b: &[f64], kappa: f64) -> f64 {
    let (na, nb) = (a.len() as isize, b.len() as isize);
    let mut total = 0.0;
    for h in -(na - 1)..nb {
        let (mut g, mut f) = (0.0, 0.0);
        for j in 0..na {
            let i = j + h;
            if i >= 0 && i < nb {
                let (x, y) = (a[j as usize], b[i as usize]);
                g += x * y;
                f += x * x * y * y;
            }
        }
        total += 2.0 * g * g + kappa * f;
    }
    total
}

/// The normal equations of one difference order: regressors `r = [1, u_t, .., u_(t+k-1)]`.
#[derive(Clone, Debug, PartialEq)]
struct OrderSums {
    n: f64,
    /// `sum r r^T` (p x p, row-major).
    rtr: Vec<f64>,
    /// `sum r d^T` (p x nx, row-major).
    rtd: Vec<f64>,
    /// `sum d_i^2` (nx).
    dtd: Vec<f64>,
}

impl OrderSums {
    fn new(p: usize, nx: usize) -> Self {
        OrderSums {
            n: 0.0,
            rtr: vec![0.0; p * p],
            rtd: vec![0.0; p * nx],
            dtd: vec![0.0; nx],
        }
    }

    fn merge(&mut self, o: &OrderSums) {
        self.n += o.n;
        for (a, b) in self.rtr.iter_mut().zip(&o.rtr) {
            *a += b;
        }
        for (a, b) in self.rtd.iter_mut().zip(&o.rtd) {
            *a += b;
        }
        for (a, b) in self.dtd.iter_mut().zip(&o.dtd) {
            *a += b;
        }
    }

    fn len(p: usize, nx: usize) -> usize {
        1 + p * p + p * nx + nx
    }
}

/// `sum a_i b_i` with four partial sums (so that it vectorizes), in a fixed order.
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0f64; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..4 {
            acc[l] += x[l] * y[l];
        }
    }
    let tail: f64 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// Windows per parallel work item of the pass.
const SPAN: usize = 16_384;

/// Sums over windows `t` both orders share (`t < len - k - 1`), with the regressors of order
/// `k + 1`; order `k` reads their leading block, plus its one extra window per trajectory.
struct TrajectorySums {
    p: usize,
    /// Regressors of order `k`.
    p0: usize,
    n: f64,
    rtr: Vec<f64>,
    /// p x 2nx: columns `0..nx` the order-`k` differences, `nx..2nx` order `k + 1`.
    rtd: Vec<f64>,
    dtd: Vec<f64>,
    /// `sum d^k_t d^(k+1)_t` (nx): with `dtd` and `rtd`, the lag-1 products of order `k`
    /// (`d^k_(t+1) = d^k_t + d^(k+1)_t`).
    cross: Vec<f64>,
    /// The order-`k` window `t = len - k - 1`: its regressors (p0) and differences (nx); empty
    /// for a span that does not end its trajectory.
    last_r: Vec<f64>,
    last_d: Vec<f64>,
}

impl TrajectorySums {
    /// The sums of windows `t0 .. t1` of a trajectory of `len` snapshots.
    #[allow(clippy::too_many_arguments)]
    fn of(
        x: &[f64],
        u: &[f64],
        len: usize,
        nx: usize,
        nu: usize,
        k: usize,
        t0: usize,
        t1: usize,
    ) -> Self {
        let p = 1 + (k + 1) * nu;
        let w = 2 * nx;
        let mut s = TrajectorySums {
            p,
            p0: p - nu,
            n: (t1 - t0) as f64,
            rtr: vec![0.0; p * p],
            rtd: vec![0.0; p * w],
            dtd: vec![0.0; w],
            cross: vec![0.0; nx],
            last_r: Vec::new(),
            last_d: Vec::new(),
        };
        // Column-major copies of the span, then every sum is a dot product of shifted columns
        // (vectorized), instead of a small outer product per window.
        let n = t1 - t0;
        let mut dk: Vec<Vec<f64>> = (0..nx)
            .map(|i| (t0..t1 + k + 1).map(|t| x[t * nx + i]).collect())
            .collect();
        for col in dk.iter_mut() {
            for _ in 0..k {
                for t in 0..col.len() - 1 {
                    col[t] = col[t + 1] - col[t];
                }
                col.pop();
            }
        }
        // dk[i] holds the order-k differences of windows t0 ..= t1 (n + 1 values).
        let dk1: Vec<Vec<f64>> = dk
            .iter()
            .map(|c| (0..n).map(|t| c[t + 1] - c[t]).collect())
            .collect();
        let uc: Vec<Vec<f64>> = (0..nu)
            .map(|j| (t0..t1 + k + 1).map(|t| u[t * nu + j]).collect())
            .collect();
        let ones = vec![1.0; n];
        // Regressor `1 + a nu + j` is u_(t+a), input j.
        let reg: Vec<&[f64]> = std::iter::once(&ones[..])
            .chain((0..=k).flat_map(|a| uc.iter().map(move |c| &c[a..a + n])))
            .collect();
        let cols: Vec<&[f64]> = dk
            .iter()
            .map(|c| &c[..n])
            .chain(dk1.iter().map(|c| &c[..]))
            .collect();
        for a in 0..p {
            for b in a..p {
                s.rtr[a * p + b] = dot(reg[a], reg[b]);
            }
            for (i, col) in cols.iter().enumerate() {
                s.rtd[a * w + i] = dot(reg[a], col);
            }
        }
        for (i, col) in cols.iter().enumerate() {
            s.dtd[i] = dot(col, col);
        }
        for i in 0..nx {
            s.cross[i] = dot(cols[i], cols[nx + i]);
        }
        if t1 == len - k - 1 {
            s.last_r = vec![1.0; p - nu];
            s.last_r[1..].copy_from_slice(&u[t1 * nu..(t1 + k) * nu]);
            s.last_d = dk.iter().map(|c| c[n]).collect();
        }
        s
    }

    /// Adds these sums to the order-`k` (`sums[0]`) and order-`k + 1` (`sums[1]`) sums.
    fn add_to(&self, sums: &mut [OrderSums; 2], lag: &mut LagSums, nx: usize) {
        let (p, w) = (self.p, 2 * nx);
        let p0 = self.p0;
        for a in 0..p {
            for i in 0..nx {
                lag.rtd[a * nx + i] += self.rtd[a * w + i];
            }
        }
        for i in 0..nx {
            lag.dtd[i] += self.dtd[i];
            lag.cross[i] += self.cross[i];
        }
        for (o, (sz, col)) in [(p0, 0), (p, nx)].into_iter().enumerate() {
            let t = &mut sums[o];
            t.n += self.n;
            for a in 0..sz {
                for b in a..sz {
                    t.rtr[a * sz + b] += self.rtr[a * p + b];
                }
                for i in 0..nx {
                    t.rtd[a * nx + i] += self.rtd[a * w + col + i];
                }
            }
            for i in 0..nx {
                t.dtd[i] += self.dtd[col + i];
            }
        }
        if self.last_d.is_empty() {
            return;
        }
        let t = &mut sums[0];
        t.n += 1.0;
        for a in 0..p0 {
            let ra = self.last_r[a];
            for b in a..p0 {
                t.rtr[a * p0 + b] += ra * self.last_r[b];
            }
            for i in 0..nx {
                t.rtd[a * nx + i] += ra * self.last_d[i];
            }
        }
        for i in 0..nx {
            t.dtd[i] += self.last_d[i] * self.last_d[i];
        }
    }
}

/// Sums over the windows both orders share for the lag-1 autocorrelation of the order-`k`
/// residuals: `sum r^(k+1)_t d^k_t` (p x nx), `sum (d^k_t)^2` and `sum d^k_t d^(k+1)_t` (nx).
#[derive(Clone, Debug, PartialEq)]
struct LagSums {
    rtd: Vec<f64>,
    dtd: Vec<f64>,
    cross: Vec<f64>,
}

impl LagSums {
    fn new(p: usize, nx: usize) -> Self {
        LagSums {
            rtd: vec![0.0; p * nx],
            dtd: vec![0.0; nx],
            cross: vec![0.0; nx],
        }
    }
    fn merge(&mut self, o: &LagSums) {
        for (a, b) in self
            .rtd
            .iter_mut()
            .chain(self.dtd.iter_mut())
            .chain(self.cross.iter_mut())
            .zip(o.rtd.iter().chain(&o.dtd).chain(&o.cross))
        {
            *a += b;
        }
    }
}

/// Mergeable sums of the noise estimator (one streaming pass; chunks are whole trajectories).
#[derive(Clone, Debug, PartialEq)]
pub struct NoiseEstimateAccumulator {
    nx: usize,
    nu: usize,
    order: usize,
    /// Orders `order` and `order + 1`.
    sums: [OrderSums; 2],
    lag: LagSums,
    /// Trajectories too short for the differences (skipped).
    n_short: usize,
    n_trajectories: usize,
}

const STATE_VERSION: f64 = 1.0;

impl NoiseEstimateAccumulator {
    pub fn new(nx: usize, nu: usize, order: usize) -> Result<Self> {
        if nx == 0 {
            return Err(KoopError::Shape(
                "X must have at least one state column".into(),
            ));
        }
        if order == 0 || order > MAX_ORDER {
            return Err(KoopError::InvalidArgument(format!(
                "order must be between 1 and {MAX_ORDER}, got {order}"
            )));
        }
        let p = |k: usize| 1 + k * nu;
        Ok(NoiseEstimateAccumulator {
            nx,
            nu,
            order,
            sums: [
                OrderSums::new(p(order), nx),
                OrderSums::new(p(order + 1), nx),
            ],
            lag: LagSums::new(p(order + 1), nx),
            n_short: 0,
            n_trajectories: 0,
        })
    }

    pub fn nx(&self) -> usize {
        self.nx
    }
    pub fn nu(&self) -> usize {
        self.nu
    }
    pub fn order(&self) -> usize {
        self.order
    }
    /// Differences of the estimator's order accumulated so far.
    pub fn n_differences(&self) -> usize {
        self.sums[0].n as usize
    }

    /// Snapshots a trajectory needs to contribute (both orders).
    pub fn min_snapshots(&self) -> usize {
        self.order + 2
    }

    /// Adds the trajectories of `data` (its `nx`, `nu` must match).
    pub fn accumulate(&mut self, data: &Data<'_>) -> Result<()> {
        if data.nx != self.nx || data.nu != self.nu {
            return Err(KoopError::Shape(format!(
                "the data have (nx, nu) = ({}, {}), the noise estimator ({}, {}): X and U must \
                 keep their columns across chunks",
                data.nx, data.nu, self.nx, self.nu
            )));
        }
        let k = self.order;
        let mut spans = Vec::new();
        for (j, t) in data.trajectories.iter().enumerate() {
            self.n_trajectories += 1;
            if t.len < self.min_snapshots() {
                self.n_short += 1;
                continue;
            }
            let windows = t.len - k - 1;
            let mut t0 = 0;
            while t0 < windows {
                let t1 = (t0 + SPAN).min(windows);
                spans.push((j, t0, t1));
                t0 = t1;
            }
        }
        let (nx, nu) = (self.nx, self.nu);
        let parts: Vec<TrajectorySums> = spans
            .par_iter()
            .map(|&(j, t0, t1)| {
                let t = &data.trajectories[j];
                TrajectorySums::of(t.x, t.u, t.len, nx, nu, k, t0, t1)
            })
            .collect();
        // Added in a fixed order: the result does not depend on the thread count.
        for p in &parts {
            p.add_to(&mut self.sums, &mut self.lag, nx);
        }
        Ok(())
    }

    /// Adds another accumulator's sums (same `nx`, `nu`, order).
    pub fn merge(&mut self, other: &NoiseEstimateAccumulator) -> Result<()> {
        if (other.nx, other.nu, other.order) != (self.nx, self.nu, self.order) {
            return Err(KoopError::Shape(format!(
                "cannot merge noise estimators of (nx, nu, order) = ({}, {}, {}) and ({}, {}, {})",
                self.nx, self.nu, self.order, other.nx, other.nu, other.order
            )));
        }
        for (a, b) in self.sums.iter_mut().zip(&other.sums) {
            a.merge(b);
        }
        self.lag.merge(&other.lag);
        self.n_short += other.n_short;
        self.n_trajectories += other.n_trajectories;
        Ok(())
    }

    /// An empty accumulator of the same shape.
    pub fn empty_like(&self) -> Self {
        Self::new(self.nx, self.nu, self.order).expect("validated at construction")
    }

    /// The sums as a flat vector (for pickling), read back by [`from_state`](Self::from_state).
    pub fn state(&self) -> Vec<f64> {
        let mut s = vec![
            STATE_VERSION,
            self.nx as f64,
            self.nu as f64,
            self.order as f64,
            self.n_short as f64,
            self.n_trajectories as f64,
        ];
        for o in &self.sums {
            s.push(o.n);
            s.extend_from_slice(&o.rtr);
            s.extend_from_slice(&o.rtd);
            s.extend_from_slice(&o.dtd);
        }
        s.extend_from_slice(&self.lag.rtd);
        s.extend_from_slice(&self.lag.dtd);
        s.extend_from_slice(&self.lag.cross);
        s
    }

    pub fn from_state(state: &[f64]) -> Result<Self> {
        let bad =
            |m: &str| KoopError::InvalidArgument(format!("invalid noise estimator state: {m}"));
        if state.len() < 6 || state[0] != STATE_VERSION {
            return Err(bad("missing header or unknown version"));
        }
        let count = |v: f64| -> Result<usize> {
            if v.is_finite() && v >= 0.0 && v.fract() == 0.0 && v < 9.0e15 {
                Ok(v as usize)
            } else {
                Err(bad(&format!("{v} is not a count")))
            }
        };
        let mut acc = Self::new(count(state[1])?, count(state[2])?, count(state[3])?)?;
        acc.n_short = count(state[4])?;
        acc.n_trajectories = count(state[5])?;
        let nx = acc.nx;
        let mut want = 6;
        for k in [acc.order, acc.order + 1] {
            want += OrderSums::len(1 + k * acc.nu, nx);
        }
        want += (1 + (acc.order + 1) * acc.nu) * nx + 2 * nx;
        if state.len() != want {
            return Err(bad(&format!("{} values, expected {want}", state.len())));
        }
        check_finite("the noise estimator state", state.iter().copied())?;
        let mut at = 6;
        let mut take = |n: usize| {
            let v = state[at..at + n].to_vec();
            at += n;
            v
        };
        for o in 0..2 {
            let p = 1 + (acc.order + o) * acc.nu;
            acc.sums[o].n = count(take(1)[0])? as f64;
            acc.sums[o].rtr = take(p * p);
            acc.sums[o].rtd = take(p * nx);
            acc.sums[o].dtd = take(nx);
        }
        acc.lag.rtd = take((1 + (acc.order + 1) * acc.nu) * nx);
        acc.lag.dtd = take(nx);
        acc.lag.cross = take(nx);
        Ok(acc)
    }

    /// Residual sum of squares per coordinate, the regression's rank and its coefficients
    /// (p x nx, row-major), for sums `o`.
    fn residuals(&self, o: usize) -> Result<(Vec<f64>, usize, Vec<f64>)> {
        let (nx, k) = (self.nx, self.order + o);
        let p = 1 + k * self.nu;
        let s = &self.sums[o];
        let rtr = Mat::from_fn(p, p, |a, b| s.rtr[a.min(b) * p + a.max(b)]);
        let evd = rtr.self_adjoint_eigen(Side::Lower).map_err(|e| {
            KoopError::Numerical(format!(
                "the noise estimator's input regression failed: {e:?}"
            ))
        })?;
        let (v, ev) = (evd.U(), evd.S().column_vector());
        let top = (0..p).fold(0.0f64, |m, j| m.max(ev[j].abs()));
        let cut = top * 1e-12 * p as f64;
        let mut rank = 0;
        let mut rss = s.dtd.clone();
        let mut beta = vec![0.0; p * nx];
        for j in 0..p {
            if ev[j] <= cut {
                continue;
            }
            rank += 1;
            for i in 0..nx {
                // (v_j^T R^T d_i)^2 / lambda_j: the explained sum of squares along v_j.
                let proj: f64 = (0..p).map(|a| v[(a, j)] * s.rtd[a * nx + i]).sum();
                rss[i] -= proj * proj / ev[j];
                for a in 0..p {
                    beta[a * nx + i] += v[(a, j)] * proj / ev[j];
                }
            }
        }
        for r in rss.iter_mut() {
            // Rounding may leave a tiny negative residual for a noise-free coordinate.
            *r = r.max(0.0);
        }
        Ok((rss, rank, beta))
    }

    /// The lag-1 autocorrelation of the order-`k` residuals per coordinate (nx), over the
    /// windows both orders share.
    fn lag_correlation(&self, beta: &[f64]) -> Vec<f64> {
        let (nx, nu) = (self.nx, self.nu);
        let p = 1 + (self.order + 1) * nu;
        let p0 = p - nu;
        let (rtr, rtd1, lag) = (&self.sums[1].rtr, &self.sums[1].rtd, &self.lag);
        let g = |a: usize, b: usize| rtr[a.min(b) * p + a.max(b)];
        // r_(t+1) of order k is r^(k+1)_t without the inputs u_t.
        let next = |a: usize| if a == 0 { 0 } else { a + nu };
        (0..nx)
            .map(|i| {
                let b = |a: usize| beta[a * nx + i];
                let (mut s0, mut s1) = (lag.dtd[i], lag.dtd[i] + lag.cross[i]);
                for a in 0..p0 {
                    s0 -= 2.0 * b(a) * lag.rtd[a * nx + i];
                    s1 -= b(a) * (lag.rtd[a * nx + i] + rtd1[a * nx + i]);
                    s1 -= b(a) * lag.rtd[next(a) * nx + i];
                    for c in 0..p0 {
                        s0 += b(a) * b(c) * g(a, c);
                        s1 += b(a) * b(c) * g(a, next(c));
                    }
                }
                if s0 > 0.0 {
                    s1 / s0
                } else {
                    0.0
                }
            })
            .collect()
    }

    /// The estimate, with the noise mean `mean` (nx) and assumed `shape`.
    pub fn estimate(&self, mean: &[f64], shape: NoiseShape) -> Result<NoiseEstimate> {
        let nx = self.nx;
        if mean.len() != nx {
            return Err(KoopError::Shape(format!(
                "mean must be a scalar or have one entry per state (nx = {nx}), got {} entries",
                mean.len()
            )));
        }
        check_finite("mean", mean.iter().copied())?;
        let p_hi = 1 + (self.order + 1) * self.nu;
        let n_hi = self.sums[1].n as usize;
        if n_hi <= p_hi + 1 {
            return Err(KoopError::NotEnoughData(format!(
                "trajectories too short for the differences: order {} needs trajectories of at \
                 least {} snapshots and more than {} differences of order {} in all (for the \
                 regression on {} input lags), got {} from {} trajectories ({} too short)",
                self.order,
                self.min_snapshots(),
                p_hi + 1,
                self.order + 1,
                self.order + 1,
                n_hi,
                self.n_trajectories,
                self.n_short
            )));
        }
        if let Some(i) = self.sums[0].dtd.iter().position(|&v| v == 0.0) {
            return Err(KoopError::InvalidArgument(format!(
                "X column {i} is constant within every trajectory (its differences of order {} \
                 are all zero): constant data hold no information on their noise (drop the \
                 column, or give it zero noise)",
                self.order
            )));
        }
        let kappa = shape.excess_kurtosis();
        let mut var = [vec![0.0; nx], vec![0.0; nx]];
        let mut dof = [0.0; 2];
        let coefs: Vec<Vec<f64>> = (0..2)
            .map(|o| difference_coefficients(self.order + o))
            .collect();
        let mut lag_corr = Vec::new();
        for o in 0..2 {
            let (rss, rank, beta) = self.residuals(o)?;
            if o == 0 {
                lag_corr = self.lag_correlation(&beta);
            }
            dof[o] = self.sums[o].n - rank as f64;
            let c2: f64 = coefs[o].iter().map(|c| c * c).sum();
            for i in 0..nx {
                var[o][i] = rss[i] / (dof[o] * c2);
            }
        }
        let (a, b) = (&coefs[0], &coefs[1]);
        let (ca, cb) = (
            a.iter().map(|c| c * c).sum::<f64>(),
            b.iter().map(|c| c * c).sum::<f64>(),
        );
        let qaa = squared_filter_covariance(a, a, kappa);
        let qbb = squared_filter_covariance(b, b, kappa);
        let qab = squared_filter_covariance(a, b, kappa);
        // Var(s2_hat) / s^4 = Q(a, a) / (n C_a^2); the std's relative error is half of it.
        let rel_var_se = (qaa / (dof[0] * ca * ca)).sqrt();
        let rel_std_se = 0.5 * rel_var_se;
        let ratio_se = ((qaa / (ca * ca) + qbb / (cb * cb) - 2.0 * qab / (ca * cb)) / dof[0])
            .max(0.0)
            .sqrt();
        let std: Vec<f64> = var[0].iter().map(|v| v.sqrt()).collect();
        let (white_lag, lag_se) = lag_correlation_under_white_noise(a, dof[0]);
        let discrepancy: Vec<f64> = (0..nx)
            .map(|i| {
                if var[1][i] > 0.0 {
                    var[0][i] / var[1][i] - 1.0
                } else {
                    0.0
                }
            })
            .collect();
        let model = match shape {
            NoiseShape::Gaussian => NoiseModel::Gaussian {
                mean: mean.to_vec(),
                std: std.clone(),
            },
            NoiseShape::Uniform => {
                let h: Vec<f64> = std.iter().map(|s| 3f64.sqrt() * s).collect();
                NoiseModel::Uniform {
                    low: mean.iter().zip(&h).map(|(m, h)| m - h).collect(),
                    high: mean.iter().zip(&h).map(|(m, h)| m + h).collect(),
                }
            }
        };
        model.validate(nx)?;
        Ok(NoiseEstimate {
            model,
            shape,
            order: self.order,
            variance: var[0].clone(),
            variance_next_order: var[1].clone(),
            std,
            relative_std_error: rel_std_se,
            discrepancy,
            discrepancy_error: ratio_se,
            lag_correlation: lag_corr,
            lag_correlation_white: white_lag,
            lag_correlation_error: lag_se,
            n_differences: self.sums[0].n as usize,
            n_trajectories: self.n_trajectories,
            n_short: self.n_short,
        })
    }
}

/// The estimated measurement noise and its diagnostics.
#[derive(Clone, Debug)]
pub struct NoiseEstimate {
    /// The noise model: the given mean, the estimated variance, the assumed shape.
    pub model: NoiseModel,
    pub shape: NoiseShape,
    pub order: usize,
    /// Per coordinate, from the differences of the estimator's order (nx).
    pub variance: Vec<f64>,
    /// The same from order + 1 (nx): the diagnostic's second opinion.
    pub variance_next_order: Vec<f64>,
    pub std: Vec<f64>,
    /// Standard error of each estimated std relative to it (the same for every coordinate under
    /// white noise of the assumed shape: it depends on the counts only).
    pub relative_std_error: f64,
    /// `variance / variance_next_order - 1` per coordinate: near zero (within a few
    /// `discrepancy_error`) under white noise and a signal smooth at the sampling rate; positive
    /// where the signal leaks into the differences (coarse sampling), of either sign under
    /// coloured noise.
    pub discrepancy: Vec<f64>,
    /// Standard error of the discrepancy under white noise.
    pub discrepancy_error: f64,
    /// The lag-1 autocorrelation of the order-`k` residuals (nx): `lag_correlation_white`
    /// (`-k / (k + 1)`) under white noise, with standard error `lag_correlation_error`
    /// (Bartlett's formula); coloured noise or a leaking signal moves it.
    pub lag_correlation: Vec<f64>,
    pub lag_correlation_white: f64,
    pub lag_correlation_error: f64,
    pub n_differences: usize,
    pub n_trajectories: usize,
    pub n_short: usize,
}

impl NoiseEstimate {
    /// Standard error of each std (nx).
    pub fn std_error(&self) -> Vec<f64> {
        self.std
            .iter()
            .map(|s| s * self.relative_std_error)
            .collect()
    }

    /// Coordinates whose diagnostic rejects white noise: a discrepancy, or a lag-1 residual
    /// autocorrelation off its white-noise value, beyond `z` standard errors and beyond `rel`,
    /// on a coordinate whose noise is resolved (std above `floor` times the largest std).
    pub fn suspect(&self, z: f64, rel: f64, floor: f64) -> Vec<usize> {
        let top = self.std.iter().fold(0.0f64, |m, &s| m.max(s));
        (0..self.std.len())
            .filter(|&i| {
                let d = self.discrepancy[i].abs();
                let l = (self.lag_correlation[i] - self.lag_correlation_white).abs();
                let ratio_off = d > z * self.discrepancy_error && d > rel;
                let lag_off = l > z * self.lag_correlation_error && l > rel;
                self.std[i] > floor * top && (ratio_off || lag_off)
            })
            .collect()
    }
}

/// The lag-1 autocorrelation of the `c`-filtered white noise and the standard error of its
/// estimate from `n` values (Bartlett: `sum_h (rho(h+1) + rho(h-1) - 2 rho(1) rho(h))^2 / n`).
pub fn lag_correlation_under_white_noise(c: &[f64], n: f64) -> (f64, f64) {
    let m = c.len() as isize;
    let gamma = |h: isize| -> f64 {
        (0..m)
            .filter(|&j| j + h >= 0 && j + h < m)
            .map(|j| c[j as usize] * c[(j + h) as usize])
            .sum()
    };
    let g0 = gamma(0);
    let rho = |h: isize| gamma(h) / g0;
    let r1 = rho(1);
    let w: f64 = (-(m + 2)..=(m + 2))
        .map(|h| (rho(h + 1) + rho(h - 1) - 2.0 * r1 * rho(h)).powi(2))
        .sum();
    (r1, (w / n).sqrt())
}

/// The estimate from `data` in one pass.
pub fn estimate_noise(
    data: &Data<'_>,
    order: usize,
    mean: &[f64],
    shape: NoiseShape,
) -> Result<NoiseEstimate> {
    let mut acc = NoiseEstimateAccumulator::new(data.nx, data.nu, order)?;
    acc.accumulate(data)?;
    acc.estimate(mean, shape)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::Trajectory;

    fn series(n: usize, nx: usize, nu: usize) -> (Vec<f64>, Vec<f64>) {
        let mut s = 0x2545_F491_4F6C_DD1Du64;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let x = (0..n * nx).map(|_| next()).collect();
        let u = (0..n * nu).map(|_| next()).collect();
        (x, u)
    }

    #[test]
    fn coefficients_are_binomial() {
        assert_eq!(difference_coefficients(3), vec![-1.0, 3.0, -3.0, 1.0]);
        // Var of the third difference of unit white noise is C(6, 3) = 20.
        let c = difference_coefficients(3);
        assert_eq!(c.iter().map(|v| v * v).sum::<f64>(), 20.0);
    }

    #[test]
    fn merged_halves_equal_the_whole_and_state_round_trips() {
        let (x, u) = series(1000, 2, 1);
        let t = |a: usize, b: usize| Trajectory {
            x: &x[a * 2..b * 2],
            u: &u[a..b],
            len: b - a,
        };
        let whole = Data::new(2, 1, vec![t(0, 600), t(600, 1000)]).unwrap();
        let mut acc = NoiseEstimateAccumulator::new(2, 1, 3).unwrap();
        acc.accumulate(&whole).unwrap();
        let mut a = NoiseEstimateAccumulator::new(2, 1, 3).unwrap();
        a.accumulate(&Data::new(2, 1, vec![t(0, 600)]).unwrap())
            .unwrap();
        let mut b = a.empty_like();
        b.accumulate(&Data::new(2, 1, vec![t(600, 1000)]).unwrap())
            .unwrap();
        a.merge(&b).unwrap();
        let (ea, ew) = (
            a.estimate(&[0.0, 0.0], NoiseShape::Gaussian).unwrap(),
            acc.estimate(&[0.0, 0.0], NoiseShape::Gaussian).unwrap(),
        );
        for i in 0..2 {
            assert!((ea.variance[i] - ew.variance[i]).abs() <= 1e-12 * ew.variance[i]);
        }
        let back = NoiseEstimateAccumulator::from_state(&acc.state()).unwrap();
        assert_eq!(back, acc);
        assert!(NoiseEstimateAccumulator::from_state(&acc.state()[1..]).is_err());
    }

    #[test]
    fn timing_of_one_pass() {
        let n = 200_001;
        let (x, u) = series(n, 2, 1);
        let d = Data::new(
            2,
            1,
            vec![Trajectory {
                x: &x,
                u: &u,
                len: n,
            }],
        )
        .unwrap();
        let mut acc = NoiseEstimateAccumulator::new(2, 1, 3).unwrap();
        for _ in 0..3 {
            let t0 = std::time::Instant::now();
            acc = NoiseEstimateAccumulator::new(2, 1, 3).unwrap();
            acc.accumulate(&d).unwrap();
            eprintln!("one pass over 2e5 snapshots: {:?}", t0.elapsed());
        }
        let e = acc.estimate(&[0.0, 0.0], NoiseShape::Uniform).unwrap();
        // Uniform on [-0.5, 0.5]: variance 1/12.
        for v in &e.variance {
            assert!((v * 12.0 - 1.0).abs() < 0.02, "{v}");
        }
        // White noise: the residuals' lag-1 autocorrelation is -3/4 within a few errors.
        assert_eq!(e.lag_correlation_white, -0.75);
        for r in &e.lag_correlation {
            assert!((r + 0.75).abs() < 5.0 * e.lag_correlation_error, "{r}");
        }
    }
}
