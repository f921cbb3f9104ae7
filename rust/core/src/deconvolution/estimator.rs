//! Unbiased estimators of one-coordinate atoms from a noisy value `w = x + e` (method.md, "Beyond
//! second order"), with `e` of a known law. The noise mean is shifted out first (`v = w - E[e]`
//! is `x` plus centered noise), so the recursions below see the centered law's moments.
//!
//! - Powers and waves: with `m_j(k) = E[e^j exp(i k e)]` (centered `e`), the estimator of
//!   `x^p exp(i k x)` is `exp(i k v) P_p(v)` with the triangular recursion
//!   `P_p = (v^p - sum_{j<p} C(p, j) m_{p-j}(k) P_j) / m_0(k)`, `m_0(k) = phi(k)`; `k = 0` is the
//!   power recursion `t_p = v^p - sum_j C(p, j) mu_{p-j} t_j` of method.md. Its real and imaginary
//!   parts estimate `x^p cos(k x)` and `x^p sin(k x)`.
//! - Gaussian bumps under Gaussian noise `N(0, s^2)`: with `r = 1 - 2 a s^2 > 0` and `b = a / r`,
//!   `E[exp(-b (v - c)^2)] = sqrt(r) exp(-a (x - c)^2)`, and under the law tilted by that factor
//!   `u = (v - c) / r + c` is `N(x, s^2 / r)`. So `x^p exp(-a (x - c)^2)` has the estimator
//!   `exp(-b (v - c)^2) / sqrt(r) * T_p(u)`, `T_p` the Hermite-type estimator of `x^p` under
//!   `N(0, s^2 / r)`: `T_0 = 1`, `T_1 = u`, `T_p = u T_{p-1} - (p - 1) (s^2 / r) T_{p-2}`
//!   (this is the `p`-th derivative of the closed form with respect to the center, rearranged).

use faer::c64;

use crate::dictionary::{Atom, Wave};
use crate::noise::Marginal;

/// Smallest attenuation accepted: `|phi(k)|` for a wave of frequency `k`, `sqrt(1 - 2 a s^2)` for a
/// Gaussian bump. Below it the noise leaves less than a tenth of the atom's amplitude, and the
/// estimator's variance grows like the inverse square of the attenuation (over 100x).
pub const MIN_ATTENUATION: f64 = 0.1;

/// The estimator of one atom of one coordinate, evaluated at `v = w - shift` (`shift` = the noise
/// mean, 0 for a noise-free coordinate):
/// `Re` (or `Im` when `imag`) of `exp(i k v) sum_j coefs[j] v^j`, times
/// `bump.scale * exp(-bump.b (v - bump.center)^2)` when a bump is present.
#[derive(Clone, Debug, PartialEq)]
pub struct AtomEstimator {
    pub k: u32,
    pub imag: bool,
    pub coefs: Vec<c64>,
    pub bump: Option<BumpEstimator>,
}

/// `scale * exp(-b (v - center)^2)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BumpEstimator {
    pub b: f64,
    pub center: f64,
    pub scale: f64,
}

impl AtomEstimator {
    /// The estimator's value at `v` (scalar path, for tests and inspection).
    pub fn eval(&self, v: f64) -> f64 {
        let mut p = c64::new(0.0, 0.0);
        for c in self.coefs.iter().rev() {
            p = p * v + c;
        }
        let k = f64::from(self.k);
        let e = c64::new((k * v).cos(), (k * v).sin()) * p;
        let w = if self.imag { e.im } else { e.re };
        match self.bump {
            Some(b) => w * b.scale * (-b.b * (v - b.center) * (v - b.center)).exp(),
            None => w,
        }
    }

    /// Whether the non-bump part is the constant 1.
    pub fn is_unit_polynomial(&self) -> bool {
        self.k == 0 && self.coefs.len() == 1 && self.coefs[0] == c64::new(1.0, 0.0)
    }
}

/// The noise on one coordinate of `z`, as the estimators see it.
#[derive(Clone, Debug)]
pub struct CoordinateNoise {
    /// `E[e]` (0 for a noise-free coordinate).
    pub shift: f64,
    /// The centered law `e - E[e]`; `None` for a noise-free coordinate.
    pub centered: Option<Marginal>,
}

impl CoordinateNoise {
    pub fn noise_free() -> Self {
        CoordinateNoise {
            shift: 0.0,
            centered: None,
        }
    }

    pub fn of(m: &Marginal) -> Self {
        CoordinateNoise {
            shift: m.mean(),
            centered: Some(m.centered()),
        }
    }

    /// The unbiased estimator of `atom` on coordinate `coord`, or why none is available.
    pub fn estimator(
        &self,
        coord: usize,
        atom: &Atom,
    ) -> std::result::Result<AtomEstimator, String> {
        let p = atom.power as usize;
        let k = atom.wave.frequency();
        let imag = matches!(atom.wave, Wave::Sin(_));
        let Some(noise) = &self.centered else {
            // Noise-free: the atom itself.
            let mut coefs = vec![c64::new(0.0, 0.0); p + 1];
            coefs[p] = c64::new(1.0, 0.0);
            return Ok(AtomEstimator {
                k,
                imag,
                coefs,
                bump: atom.bump.map(|b| BumpEstimator {
                    b: b.a,
                    center: b.center,
                    scale: 1.0,
                }),
            });
        };
        match atom.bump {
            None => {
                let m = noise.mixed_moments(p, f64::from(k));
                let phi = m[0];
                if k > 0 && phi.norm() < MIN_ATTENUATION {
                    return Err(format!(
                        "the characteristic function of the noise on coordinate {coord} is \
                         |phi({k})| = {:.3e} at frequency {k}, below {MIN_ATTENUATION}: the noise \
                         nearly erases that frequency, so cos/sin({k} z_{coord}) has no usable \
                         unbiased estimator",
                        phi.norm()
                    ));
                }
                Ok(AtomEstimator {
                    k,
                    imag,
                    coefs: moment_recursion(&m, p),
                    bump: None,
                })
            }
            Some(bump) => {
                if atom.wave != Wave::One {
                    return Err(format!(
                        "a product of a Gaussian RBF and a sine or cosine of the noisy coordinate \
                         {coord} is not supported by the deconvolved estimator"
                    ));
                }
                let Marginal::Gaussian { std, .. } = noise else {
                    return Err(format!(
                        "Gaussian RBF features have an unbiased estimator only under Gaussian \
                         noise, and the noise on coordinate {coord} is {}",
                        noise.describe()
                    ));
                };
                let s2 = std * std;
                let r = 1.0 - 2.0 * bump.a * s2;
                if !(r > 0.0 && r.sqrt() >= MIN_ATTENUATION) {
                    return Err(format!(
                        "a Gaussian RBF factor exp(-a (z_{coord} - c)^2) with a = {:.4e} under \
                         noise of std s = {std:.4e} on coordinate {coord} needs 2 a s^2 < 1 (with \
                         sqrt(1 - 2 a s^2) >= {MIN_ATTENUATION}); here 2 a s^2 = {:.4} (Gram \
                         products of two RBFs double a)",
                        bump.a,
                        2.0 * bump.a * s2
                    ));
                }
                Ok(AtomEstimator {
                    k: 0,
                    imag: false,
                    coefs: tilted_hermite(p, r, bump.center, s2 / r),
                    bump: Some(BumpEstimator {
                        b: bump.a / r,
                        center: bump.center,
                        scale: 1.0 / r.sqrt(),
                    }),
                })
            }
        }
    }
}

/// Coefficients (in `v`) of `P_p` from the mixed moments `m_0..=m_p` at one frequency.
fn moment_recursion(m: &[c64], p: usize) -> Vec<c64> {
    let zero = c64::new(0.0, 0.0);
    let inv0 = c64::new(1.0, 0.0) / m[0];
    let mut polys: Vec<Vec<c64>> = Vec::with_capacity(p + 1);
    for a in 0..=p {
        let mut c = vec![zero; a + 1];
        c[a] = c64::new(1.0, 0.0);
        let mut binom = 1.0; // C(a, j)
        for j in 0..a {
            let w = m[a - j] * binom;
            for (ci, pj) in c.iter_mut().zip(&polys[j]) {
                *ci -= w * pj;
            }
            binom = binom * (a - j) as f64 / (j + 1) as f64;
        }
        for ci in c.iter_mut() {
            *ci *= inv0;
        }
        polys.push(c);
    }
    polys.pop().unwrap_or_default()
}

/// Coefficients (in `v`) of `T_p(u)`, `u = (v - c) / r + c`, `T` the power estimator under
/// `N(0, sigma2)`.
fn tilted_hermite(p: usize, r: f64, c: f64, sigma2: f64) -> Vec<c64> {
    let (alpha, beta) = (1.0 / r, c - c / r);
    let mut prev: Vec<f64> = vec![1.0];
    let mut cur: Vec<f64> = vec![beta, alpha];
    if p == 0 {
        return vec![c64::new(1.0, 0.0)];
    }
    for n in 2..=p {
        // T_n = u T_{n-1} - (n - 1) sigma2 T_{n-2}.
        let mut next = vec![0.0; n + 1];
        for (j, &t) in cur.iter().enumerate() {
            next[j] += beta * t;
            next[j + 1] += alpha * t;
        }
        for (j, &t) in prev.iter().enumerate() {
            next[j] -= (n - 1) as f64 * sigma2 * t;
        }
        prev = cur;
        cur = next;
    }
    cur.into_iter().map(|v| c64::new(v, 0.0)).collect()
}
