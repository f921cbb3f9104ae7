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
        self.out.fill(0.0);
        for r in 0..q {
            let p = self.psi[r];
            let row = &self.coef[r * w..(r + 1) * w];
            for (o, c) in self.out.iter_mut().zip(row) {
                *o += p * c;
            }
        }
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
