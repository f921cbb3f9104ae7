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
}

thread_local! {
    // Per-thread scratch (features, then the product): `step` takes `&self`, so one estimator
    // serves many threads at once without locks, and a step allocates nothing after the first.
    static SCRATCH: std::cell::RefCell<Vec<f64>> = const { std::cell::RefCell::new(Vec::new()) };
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
        let what = "the online coefficients [F | D | D_1 .. D_S]";
        crate::guard::check(
            what,
            crate::guard::f64_bytes(&[q, 2 + n_samples, nz]),
            &format!("Q = {q}, n_samples = {n_samples}"),
            "",
        )?;
        let mut coef = crate::guard::try_vec(q * width, 0.0, what)?;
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
        })
    }

    pub fn dim_z(&self) -> usize {
        self.nz
    }
    pub fn n_features(&self) -> usize {
        self.q
    }
    pub fn n_samples(&self) -> usize {
        self.n_samples
    }

    /// One step at `z = [x, u]` (finite, len nz): writes the first `pred.len()` outputs of the
    /// prediction `Psi F`, the estimated error `Psi D` and its standard deviation over the
    /// ensemble (root mean square of `Psi D_s`: the members are zero-mean; zero without
    /// ensemble). A non-finite output (a state far outside the data) is an error, not a number.
    pub fn step(
        &self,
        z: &[f64],
        pred: &mut [f64],
        err: &mut [f64],
        std: &mut [f64],
    ) -> Result<()> {
        let (q, nz, w) = (self.q, self.nz, self.width);
        let n = pred.len();
        if z.len() != nz || n > nz || err.len() != n || std.len() != n {
            return Err(KoopError::Shape(format!(
                "a step takes z of length {nz} and at most {nz} outputs, got {} and {n}",
                z.len()
            )));
        }
        if z.iter().any(|v| !v.is_finite()) {
            return Err(KoopError::NonFinite(
                "x or u has NaN or infinite values".into(),
            ));
        }
        SCRATCH.with_borrow_mut(|buf| {
            if buf.len() < q + w {
                buf.resize(q + w, 0.0);
            }
            let (psi, out) = buf.split_at_mut(q);
            let out = &mut out[..w];
            self.dict.eval(z, psi, None, None);
            row_times_matrix(psi, &self.coef, w, out);
            pred.copy_from_slice(&out[..n]);
            err.copy_from_slice(&out[nz..nz + n]);
            ensemble_rms(&out[2 * nz..], nz, self.n_samples, std);
        });
        if pred
            .iter()
            .chain(err.iter())
            .chain(std.iter())
            .all(|v| v.is_finite())
        {
            Ok(())
        } else {
            Err(KoopError::NonFinite(
                "the online step produced NaN or infinite values (the state is too large for \
                 this model?)"
                    .into(),
            ))
        }
    }

    /// The corrected prediction `Psi (F - D)`: the estimated clean model's, first `out.len()`
    /// outputs.
    pub fn corrected(&self, z: &[f64], out: &mut [f64]) -> Result<()> {
        let n = out.len();
        let mut e = [0.0; 64];
        let mut s = [0.0; 64];
        if n > 64 {
            return Err(KoopError::Shape("at most 64 outputs".into()));
        }
        self.step(z, out, &mut e[..n], &mut s[..n])?;
        for (o, e) in out.iter_mut().zip(&e[..n]) {
            *o -= e;
        }
        Ok(())
    }

    /// `n` steps at once: `z` is n x nz, each output n x `k` (row-major, `k <= nz`), in parallel
    /// for large batches.
    pub fn step_batch(
        &self,
        z: &[f64],
        pred: &mut [f64],
        err: &mut [f64],
        std: &mut [f64],
        k: usize,
    ) -> Result<()> {
        use rayon::prelude::*;
        let nz = self.nz;
        let n = z.len() / nz.max(1);
        if z.len() != n * nz || pred.len() != n * k || err.len() != n * k || std.len() != n * k {
            return Err(KoopError::Shape(format!(
                "step_batch takes z (n, {nz}) and outputs (n, {k})"
            )));
        }
        if k == 0 {
            return Ok(());
        }
        const CHUNK: usize = 256;
        z.par_chunks(CHUNK * nz)
            .zip(pred.par_chunks_mut(CHUNK * k))
            .zip(err.par_chunks_mut(CHUNK * k))
            .zip(std.par_chunks_mut(CHUNK * k))
            .try_for_each(|(((zc, pc), ec), sc)| {
                for r in 0..zc.len() / nz {
                    let o = r * k..(r + 1) * k;
                    self.step(
                        &zc[r * nz..(r + 1) * nz],
                        &mut pc[o.clone()],
                        &mut ec[o.clone()],
                        &mut sc[o],
                    )?;
                }
                Ok(())
            })
    }
}

/// Per output `i < std.len()`: the root mean square over the `n_samples` members of the values
/// `v[s * nz + i]` (zero without members). The spread of every ensemble and jackknife band.
pub fn ensemble_rms(v: &[f64], nz: usize, n_samples: usize, std: &mut [f64]) {
    for (i, s) in std.iter_mut().enumerate() {
        if n_samples == 0 {
            *s = 0.0;
            continue;
        }
        let mut acc = 0.0;
        for k in 0..n_samples {
            let x = v[k * nz + i];
            acc += x * x;
        }
        if !acc.is_finite() {
            // Squares beyond the float range: rescale by the largest member (the rare path).
            let m = (0..n_samples).fold(0.0f64, |m, k| m.max(v[k * nz + i].abs()));
            let sum: f64 = (0..n_samples).map(|k| (v[k * nz + i] / m).powi(2)).sum();
            *s = m * (sum / n_samples as f64).sqrt();
            continue;
        }
        *s = (acc / n_samples as f64).sqrt();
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
pub(crate) fn row_times_matrix(psi: &[f64], coef: &[f64], w: usize, out: &mut [f64]) {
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
