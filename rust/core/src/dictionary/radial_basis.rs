//! Radial basis functions (thin plate, Gaussian) around fixed centers.

use super::{check_nz, Atom, Dictionary, Extras, Term};
use crate::error::{KoopError, Result};
use crate::vmath;

/// The radial profile of a [`RadialBasis`] dictionary, `r = ||z - c||_2`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RbfKind {
    /// `r^2 ln r` (0 at `r = 0`).
    ThinPlate,
    /// `exp(-(epsilon r)^2)`.
    Gaussian,
}

impl RbfKind {
    /// `"thin_plate"` or `"gaussian"`.
    pub fn name(&self) -> &'static str {
        match self {
            RbfKind::ThinPlate => "thin_plate",
            RbfKind::Gaussian => "gaussian",
        }
    }

    pub fn parse(kind: &str) -> Result<RbfKind> {
        match kind {
            "thin_plate" => Ok(RbfKind::ThinPlate),
            "gaussian" => Ok(RbfKind::Gaussian),
            _ => Err(KoopError::InvalidArgument(format!(
                "unknown RBF kind {kind:?}: use 'thin_plate' or 'gaussian'"
            ))),
        }
    }
}

/// Radial basis functions around fixed centers.
///
/// Feature order: `[1, z_0, ..., z_{nz-1}, phi(||z - c_0||), ..., phi(||z - c_{n-1}||)]`,
/// `Q = 1 + nz + n_centers`. [`Dictionary::selection`] is `[1, 2, ..., nz]`.
///
/// Thin plate `phi = r^2 ln r`: value and gradient are 0 at `r = 0`; its Hessian
/// `(2 ln r + 1) I + 2 (z-c)(z-c)^T / r^2` diverges like `ln r` there, so for `r < 1e-300` the
/// Hessian block is set to 0. `epsilon` is ignored for thin plates. Gaussian
/// `phi = exp(-(epsilon r)^2)`; where `phi` underflows to 0 its derivatives are reported as 0 too.
#[derive(Debug, Clone)]
pub struct RadialBasis {
    nz: usize,
    centers: Vec<f64>,
    n_centers: usize,
    kind: RbfKind,
    epsilon: f64,
    /// `epsilon^2` (Gaussian only).
    eps2: f64,
}

/// Below this distance the thin-plate Hessian block is reported as 0 (it diverges like `ln r`).
const THIN_PLATE_HESS_CUTOFF: f64 = 1e-300;

impl RadialBasis {
    /// `centers`: row-major `n_centers x nz`, finite; `n_centers >= 1`; for `Gaussian`,
    /// `epsilon > 0` and finite (with `epsilon^2` finite).
    pub fn new(
        nz: usize,
        centers: Vec<f64>,
        n_centers: usize,
        kind: RbfKind,
        epsilon: f64,
    ) -> Result<Self> {
        check_nz(nz)?;
        if n_centers == 0 {
            return Err(KoopError::InvalidArgument(
                "n_centers must be >= 1, got 0".into(),
            ));
        }
        if n_centers.checked_mul(nz) != Some(centers.len()) {
            return Err(KoopError::InvalidArgument(format!(
                "centers must have length n_centers * nz = {n_centers} * {nz}, got {}",
                centers.len()
            )));
        }
        if let Some(k) = centers.iter().position(|v| !v.is_finite()) {
            return Err(KoopError::InvalidArgument(format!(
                "centers has a NaN or infinite value at flat index {k}"
            )));
        }
        let eps2 = epsilon * epsilon;
        if kind == RbfKind::Gaussian && !(epsilon > 0.0 && eps2.is_finite() && eps2 > 0.0) {
            return Err(KoopError::InvalidArgument(format!(
                "epsilon must be positive with epsilon^2 a positive finite number (about 1.5e-154 <= epsilon <= 1.3e154) for Gaussian RBFs, got {epsilon:e}"
            )));
        }
        Ok(RadialBasis {
            nz,
            centers,
            n_centers,
            kind,
            epsilon,
            eps2,
        })
    }

    /// Row-major `n_centers x nz`.
    pub fn centers(&self) -> &[f64] {
        &self.centers
    }

    pub fn n_centers(&self) -> usize {
        self.n_centers
    }

    pub fn kind(&self) -> RbfKind {
        self.kind
    }

    pub fn epsilon(&self) -> f64 {
        self.epsilon
    }
}

/// `(r, ln r)` for `r = ||d||_2` with `d_i = z_i - c_i`, scaled when `r^2` is subnormal so that
/// `ln r` stays accurate; `ln r = -inf` when `r = 0`.
fn dist_and_log(z: &[f64], c: &[f64]) -> (f64, f64) {
    let s: f64 = z.iter().zip(c).map(|(a, b)| (a - b) * (a - b)).sum();
    if s >= f64::MIN_POSITIVE {
        return (s.sqrt(), 0.5 * s.ln());
    }
    let m = z
        .iter()
        .zip(c)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    if m == 0.0 {
        return (0.0, f64::NEG_INFINITY);
    }
    let t: f64 = z
        .iter()
        .zip(c)
        .map(|(a, b)| ((a - b) / m) * ((a - b) / m))
        .sum();
    (m * t.sqrt(), m.ln() + 0.5 * t.ln())
}

impl Extras for RadialBasis {
    /// `rbf0`, `rbf1`, ... (one per center).
    fn extra_names(&self, _names: &[String]) -> Vec<String> {
        (0..self.n_centers).map(|k| format!("rbf{k}")).collect()
    }

    fn n_extras(&self) -> usize {
        self.n_centers
    }

    /// A Gaussian RBF is the product over coordinates of `exp(-epsilon^2 (z_c - center_c)^2)`;
    /// a thin-plate spline is no such product.
    fn separable_extras(&self, offset: usize) -> Result<Vec<Term>> {
        if self.kind == RbfKind::ThinPlate {
            return Err(KoopError::Unsupported(format!(
                "the thin-plate RBF features {offset}..{} are not products of one-coordinate \
                 functions, and no unbiased estimator of r^2 ln r under additive noise exists",
                offset + self.n_centers
            )));
        }
        Ok(self
            .centers
            .chunks_exact(self.nz)
            .map(|c| {
                let f = c
                    .iter()
                    .enumerate()
                    .map(|(j, &center)| {
                        (
                            j,
                            Atom {
                                power: 0,
                                wave: super::Wave::One,
                                bump: Some(super::Bump {
                                    a: self.eps2,
                                    center,
                                }),
                            },
                        )
                    })
                    .collect();
                Term::from_factors(1.0, f)
            })
            .collect())
    }

    fn eval_extras(
        &self,
        z: &[f64],
        psi: &mut [f64],
        offset: usize,
        mut jac: Option<&mut [f64]>,
        mut hess: Option<&mut [f64]>,
    ) {
        let nz = self.nz;
        let nn = nz * nz;
        for (k, c) in self.centers.chunks_exact(nz).enumerate() {
            let row = offset + k;
            // Value, and the Jacobian/Hessian in the form g = gc * d, H = ha * I + hb * (u u^T)
            // with u = d * us (us scales d so that the outer product cannot overflow).
            let (phi, gc, ha, hb, us) = match self.kind {
                RbfKind::Gaussian => {
                    let s: f64 = z.iter().zip(c).map(|(a, b)| (a - b) * (a - b)).sum();
                    let phi = vmath::exp(-self.eps2 * s);
                    if phi == 0.0 {
                        (0.0, 0.0, 0.0, 0.0, 0.0)
                    } else {
                        // H = phi (2 eps^2 d)(2 eps^2 d)^T - 2 eps^2 phi I.
                        let a2 = 2.0 * self.eps2;
                        (phi, -a2 * phi, -a2 * phi, phi, a2)
                    }
                }
                RbfKind::ThinPlate => {
                    let (r, lnr) = dist_and_log(z, c);
                    if r == 0.0 {
                        (0.0, 0.0, 0.0, 0.0, 0.0)
                    } else {
                        let g = 2.0 * lnr + 1.0;
                        if r < THIN_PLATE_HESS_CUTOFF {
                            (r * r * lnr, g, 0.0, 0.0, 0.0)
                        } else {
                            (r * r * lnr, g, g, 2.0, 1.0 / r)
                        }
                    }
                }
            };
            psi[row] = phi;
            if let Some(j) = jac.as_deref_mut() {
                for (i, jv) in j[row * nz..(row + 1) * nz].iter_mut().enumerate() {
                    *jv = gc * (z[i] - c[i]);
                }
            }
            if let Some(h) = hess.as_deref_mut() {
                let blk = &mut h[row * nn..(row + 1) * nn];
                for i in 0..nz {
                    let ui = (z[i] - c[i]) * us;
                    for j in 0..nz {
                        let uj = (z[j] - c[j]) * us;
                        let diag = if i == j { ha } else { 0.0 };
                        blk[i * nz + j] = hb * ui * uj + diag;
                    }
                }
            }
        }
    }
}

/// The fit's column-major evaluation of a Gaussian RBF dictionary: `[1, z]` copied down the
/// rows, then per center blocks of [`vmath::LANES`] rows, whose squared distances are accumulated
/// coordinate by coordinate in registers and go through one block exponential; the same
/// operations in the same order as `eval`, so the values are equal bit for bit.
#[inline(always)]
fn gaussian_columns(d: &RadialBasis, z: &[f64], rows: usize, psi: &mut [f64], ld: usize) {
    const L: usize = vmath::LANES;
    let nz = d.nz;
    psi[..rows].fill(1.0);
    for c in 0..nz {
        let col = &mut psi[(1 + c) * ld..(1 + c) * ld + rows];
        for (r, v) in col.iter_mut().enumerate() {
            *v = z[r * nz + c];
        }
    }
    let (head, tail) = psi.split_at_mut((1 + nz) * ld);
    let full = rows - rows % L;
    for (k, center) in d.centers.chunks_exact(nz).enumerate() {
        let col = &mut tail[k * ld..k * ld + rows];
        for r0 in (0..full).step_by(L) {
            let mut s = [0.0; L];
            for (c, &cc) in center.iter().enumerate() {
                let zc = &head[(1 + c) * ld + r0..(1 + c) * ld + r0 + L];
                for l in 0..L {
                    let t = zc[l] - cc;
                    s[l] += t * t;
                }
            }
            for v in s.iter_mut() {
                *v *= -d.eps2;
            }
            vmath::exp_lanes(&mut s);
            col[r0..r0 + L].copy_from_slice(&s);
        }
        for (r, v) in col.iter_mut().enumerate().skip(full) {
            let mut s = 0.0;
            for (c, &cc) in center.iter().enumerate() {
                let t = head[(1 + c) * ld + r] - cc;
                s += t * t;
            }
            *v = vmath::exp(-d.eps2 * s);
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn gaussian_columns_avx2(
    d: &RadialBasis,
    z: &[f64],
    rows: usize,
    psi: &mut [f64],
    ld: usize,
) {
    gaussian_columns(d, z, rows, psi, ld)
}

impl Dictionary for RadialBasis {
    fn eval_columns(&self, z: &[f64], rows: usize, psi: &mut [f64], ld: usize) {
        if self.kind != RbfKind::Gaussian {
            return super::eval_columns_by_rows(self, z, rows, psi, ld);
        }
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2 (checked just above; std caches the check).
                return unsafe { gaussian_columns_avx2(self, z, rows, psi, ld) };
            }
        }
        gaussian_columns(self, z, rows, psi, ld)
    }

    builtin_dictionary_methods!();
}

#[cfg(test)]
mod tests {
    use super::super::test_util::*;
    use super::*;

    #[test]
    fn radial_basis_values_and_center() {
        let g = RadialBasis::new(2, vec![1.0, 2.0], 1, RbfKind::Gaussian, 0.5).unwrap();
        let (psi, _, _) = eval_all(&g, &[2.0, 4.0]);
        assert!(close(psi[3], (-(0.25 * 5.0f64)).exp(), 1e-15));
        let t =
            RadialBasis::new(2, vec![1.0, 2.0, 0.0, 0.0], 2, RbfKind::ThinPlate, f64::NAN).unwrap();
        let (psi, jac, hess) = eval_all(&t, &[1.0, 2.0]);
        assert!(psi.iter().chain(&jac).chain(&hess).all(|v| v.is_finite()));
        assert_eq!(psi[3], 0.0);
        assert_eq!(&jac[6..8], &[0.0, 0.0]);
        assert_eq!(&hess[12..16], &[0.0; 4]);
        assert!(close(psi[4], 5.0 * 0.5 * 5.0f64.ln(), 1e-15));
        // Tiny but nonzero distance to the center at the origin (feature 4): finite, Hessian
        // block cut off below 1e-300, accurate (scaled) above.
        let (psi, jac, hess) = eval_all(&t, &[1e-310, 0.0]);
        assert!(psi.iter().chain(&jac).chain(&hess).all(|v| v.is_finite()));
        assert_eq!(psi[4], 0.0);
        assert!(jac[8] < 0.0 && jac[8].abs() < 1e-300);
        assert_eq!(&hess[16..20], &[0.0; 4]);
        let (_, jac, hess) = eval_all(&t, &[1e-200, -1e-200]);
        assert!(jac.iter().chain(&hess).all(|v| v.is_finite()));
        // (2 ln r + 1) I + 2 u u^T with r = sqrt(2) 1e-200, u = (1, -1) / sqrt(2).
        let g = 2.0 * (2f64.sqrt() * 1e-200).ln() + 1.0;
        assert!(close(hess[16], g + 1.0, 1e-12) && close(hess[17], -1.0, 1e-12));
        assert!(close(hess[19], g + 1.0, 1e-12) && close(hess[18], -1.0, 1e-12));
    }
}
