//! The per-step online estimator: everything that does not depend on the current observation is
//! precomputed offline into one row-major coefficient matrix `[F | D | D_1 .. D_S]` (Q x (2+S) nz),
//! so a step is the dictionary evaluation plus one vector-matrix product, `O(Q nz (2 + S))`, with
//! no allocation.

use faer::Mat;

use crate::dictionary::{AnyDictionary, Dictionary};
use crate::error::{KoopError, Result};

#[derive(Clone, Debug)]
pub struct OnlineEstimator {
    dict: AnyDictionary,
    q: usize,
    nz: usize,
    n_samples: usize,
    /// Row-major Q x width coefficients.
    coef: Vec<f64>,
    width: usize,
    psi: Vec<f64>,
    out: Vec<f64>,
}

impl OnlineEstimator {
    /// `f = K B`, `d = dK B` and the ensemble `d_s = dK_s B`, all Q x nz.
    pub fn new(
        dict: AnyDictionary,
        f: &Mat<f64>,
        d: &Mat<f64>,
        ensemble: &[Mat<f64>],
    ) -> Result<Self> {
        let (q, nz) = (dict.n_features(), dict.dim_z());
        let ok = |m: &Mat<f64>| m.nrows() == q && m.ncols() == nz;
        if !ok(f) || !ok(d) || !ensemble.iter().all(ok) {
            return Err(KoopError::Shape(format!(
                "online coefficients must all be {q} x {nz}"
            )));
        }
        let n_samples = ensemble.len();
        let width = (2 + n_samples) * nz;
        let mut coef = vec![0.0; q * width];
        for (blk, m) in std::iter::once(f)
            .chain(std::iter::once(d))
            .chain(ensemble.iter())
            .enumerate()
        {
            for r in 0..q {
                for c in 0..nz {
                    coef[r * width + blk * nz + c] = m[(r, c)];
                }
            }
        }
        crate::error::check_finite("online coefficients", coef.iter().copied())?;
        Ok(OnlineEstimator {
            dict,
            q,
            nz,
            n_samples,
            coef,
            width,
            psi: vec![0.0; q],
            out: vec![0.0; width],
        })
    }

    pub fn dim_z(&self) -> usize {
        self.nz
    }
    pub fn n_samples(&self) -> usize {
        self.n_samples
    }

    /// One step at `z = [x, u]`: writes the first `pred.len()` outputs of the prediction
    /// `Psi F`, the estimated error `Psi D` and its standard deviation over the ensemble (root mean
    /// square of `Psi D_s`: the draws are zero-mean; zero without ensemble).
    pub fn step(&mut self, z: &[f64], pred: &mut [f64], err: &mut [f64], std: &mut [f64]) {
        let (q, nz, w) = (self.q, self.nz, self.width);
        self.dict.eval(z, &mut self.psi, None, None);
        row_times_matrix(&self.psi[..q], &self.coef, w, &mut self.out);
        let n = pred.len().min(nz);
        pred[..n].copy_from_slice(&self.out[..n]);
        err[..n].copy_from_slice(&self.out[nz..nz + n]);
        for (i, s) in std[..n].iter_mut().enumerate() {
            let mut acc = 0.0;
            for k in 0..self.n_samples {
                let v = self.out[(2 + k) * nz + i];
                acc += v * v;
            }
            *s = if self.n_samples > 0 {
                (acc / self.n_samples as f64).sqrt()
            } else {
                0.0
            };
        }
    }
}

/// `out = psi^T C` for `C` (Q x w, row-major): columns in register-sized chunks, each accumulated
/// over all rows before it is stored, in the same order of summation as the plain loop.
/// `FUSED` uses fused multiply-adds (only where the CPU has FMA: elsewhere `mul_add` is a slow
/// library call).
#[inline(always)]
fn row_times_matrix_generic<const FUSED: bool>(
    psi: &[f64],
    coef: &[f64],
    w: usize,
    out: &mut [f64],
) {
    const C: usize = 32;
    let mut j0 = 0;
    while j0 < w {
        let c = C.min(w - j0);
        let mut acc = [0.0f64; C];
        if c == C {
            for (r, &p) in psi.iter().enumerate() {
                let row = &coef[r * w + j0..r * w + j0 + C];
                for t in 0..C {
                    acc[t] = if FUSED {
                        p.mul_add(row[t], acc[t])
                    } else {
                        acc[t] + p * row[t]
                    };
                }
            }
        } else {
            for (r, &p) in psi.iter().enumerate() {
                let row = &coef[r * w + j0..r * w + j0 + c];
                for t in 0..c {
                    acc[t] = if FUSED {
                        p.mul_add(row[t], acc[t])
                    } else {
                        acc[t] + p * row[t]
                    };
                }
            }
        }
        out[j0..j0 + c].copy_from_slice(&acc[..c]);
        j0 += c;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn row_times_matrix_avx2(psi: &[f64], coef: &[f64], w: usize, out: &mut [f64]) {
    row_times_matrix_generic::<true>(psi, coef, w, out)
}

/// The per-step product, on 4-wide AVX2 lanes with FMA where the CPU has them (the crate is built
/// for baseline x86-64, whose SSE2 lanes are 2 wide).
fn row_times_matrix(psi: &[f64], coef: &[f64], w: usize, out: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports AVX2 and FMA (checked just above; std caches the check).
            return unsafe { row_times_matrix_avx2(psi, coef, w, out) };
        }
    }
    row_times_matrix_generic::<false>(psi, coef, w, out)
}
