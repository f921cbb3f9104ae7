//! A noise level known only roughly: the relative standard uncertainty `tol` of the noise's scale
//! (the noise `e` is `(1 + eps) e_given` with `std(eps) = tol`) widens the band by the first-order
//! response of the estimated error to that scale, `tol * d D / d log(scale)`, where `D = dK B` is
//! the error matrix. The derivative is a central difference of two refits at the scales
//! `1 +- SCALE_STEP` with the same estimator (no band, so it costs two passes over the data).

use faer::Mat;

use super::{NoiseSensitivity, SensitivityOptions};
use crate::edmd::select_columns;
use crate::error::{KoopError, Result};
use crate::noise::NoiseModel;

/// Relative step of the central difference in the noise scale. The estimated error is smooth in
/// the scale (polynomial for the deconvolved polynomial fit, quadratic for the expansions), so
/// the step only needs to stay well above rounding.
pub const SCALE_STEP: f64 = 0.05;

impl NoiseSensitivity {
    /// `d dK / d log(scale)` (Q x Q) of this estimate's estimator on its model's training data.
    pub fn noise_scale_derivative(&self, noise: &NoiseModel) -> Result<Mat<f64>> {
        let opts = SensitivityOptions {
            estimator: self.estimator,
            n_samples: 0,
            seed: 0,
            n_blocks: 1,
            gap_tol: self.gap_tol,
        };
        let at = |f: f64| -> Result<Mat<f64>> {
            let s = self.model.noise_sensitivity(&noise.scaled(f)?, &opts)?;
            if s.estimator != self.estimator {
                return Err(KoopError::Numerical(format!(
                    "the {} estimator is not available at a noise scale of {f}",
                    self.estimator.name()
                )));
            }
            Ok(s.dk)
        };
        let (hi, lo) = (at(1.0 + SCALE_STEP)?, at(1.0 - SCALE_STEP)?);
        Ok((hi - lo) * faer::Scale(0.5 / SCALE_STEP))
    }

    /// This estimate with its band widened by a relative standard uncertainty `tolerance` of the
    /// noise scale: the members are rescaled so that their mean square is the band's variance
    /// plus `(tolerance * Psi dD/dlog(scale) B)^2`. `tolerance = 0` returns a copy.
    pub fn with_noise_tolerance(
        &self,
        noise: &NoiseModel,
        tolerance: f64,
    ) -> Result<NoiseSensitivity> {
        let model = &self.model;
        if !(tolerance.is_finite() && tolerance >= 0.0) {
            return Err(KoopError::InvalidArgument(format!(
                "noise_tolerance must be a finite number >= 0, got {tolerance}"
            )));
        }
        let mut members = self.members.clone();
        if tolerance > 0.0 {
            let d = self.noise_scale_derivative(noise)?;
            let s = members.len() as f64;
            if s > 0.0 {
                let grow = ((s + 1.0) / s).sqrt();
                for m in members.iter_mut() {
                    *m *= faer::Scale(grow);
                }
            }
            let scale = tolerance * (s + 1.0).sqrt();
            members.push(select_columns(d.as_ref(), model.selection()) * faer::Scale(scale));
        }
        Ok(NoiseSensitivity {
            model: self.model.clone(),
            estimator: self.estimator,
            fallback: self.fallback.clone(),
            dk: self.dk.clone(),
            dg: self.dg.clone(),
            da: self.da.clone(),
            perturbed_rank: self.perturbed_rank,
            members,
            band: self.band,
            clean_koopman: self.clean_koopman.clone(),
            n_dropped: self.n_dropped,
            deconvolved: self.deconvolved.clone(),
            gap_tol: self.gap_tol,
            eigen: std::sync::OnceLock::new(),
        })
    }
}
