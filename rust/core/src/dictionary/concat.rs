//! Several dictionaries on the same `z`, sharing one `[1, z]` block.

use super::{AnyDictionary, Dictionary, Extras, Term};
use crate::error::{KoopError, Result};

/// Several dictionaries on the same `z`, sharing one `[1, z]` block.
///
/// Feature order: `[1, z_0, ..., z_{nz-1}]`, then the extras (features after the first `1 + nz`)
/// of part 0, of part 1, ... `Q = 1 + nz + sum_p (Q_p - 1 - nz)`. [`Dictionary::selection`] is
/// `[1, 2, ..., nz]`.
#[derive(Debug, Clone)]
pub struct Concat {
    nz: usize,
    parts: Vec<AnyDictionary>,
    n_extras: usize,
}

impl Concat {
    /// At least one part; all parts must have the same `nz`.
    pub fn new(parts: Vec<AnyDictionary>) -> Result<Self> {
        let nz = match parts.first() {
            Some(p) => p.dim_z(),
            None => {
                return Err(KoopError::InvalidArgument(
                    "parts must contain at least one dictionary".into(),
                ))
            }
        };
        if let Some((k, p)) = parts.iter().enumerate().find(|(_, p)| p.dim_z() != nz) {
            return Err(KoopError::InvalidArgument(format!(
                "parts[{k}] has nz = {}, but parts[0] has nz = {nz}",
                p.dim_z()
            )));
        }
        let n_extras = parts.iter().map(|p| p.n_extras()).sum();
        Ok(Concat {
            nz,
            parts,
            n_extras,
        })
    }

    pub fn parts(&self) -> &[AnyDictionary] {
        &self.parts
    }
}

impl Extras for Concat {
    fn extra_names(&self, names: &[String]) -> Vec<String> {
        self.parts
            .iter()
            .flat_map(|p| p.extra_names(names))
            .collect()
    }

    fn n_extras(&self) -> usize {
        self.n_extras
    }

    fn derivative_extras(&self, offset: usize, ops: &mut super::DerivativeOperators) -> bool {
        let mut off = offset;
        for p in &self.parts {
            if !p.derivative_extras(off, ops) {
                return false;
            }
            off += p.n_extras();
        }
        true
    }

    fn separable_extras(&self, offset: usize) -> Result<Vec<Term>> {
        let mut out = Vec::with_capacity(self.n_extras);
        let mut off = offset;
        for p in &self.parts {
            out.extend(p.separable_extras(off)?);
            off += p.n_extras();
        }
        Ok(out)
    }

    fn eval_extras(
        &self,
        z: &[f64],
        psi: &mut [f64],
        offset: usize,
        mut jac: Option<&mut [f64]>,
        mut hess: Option<&mut [f64]>,
    ) {
        let mut off = offset;
        for p in &self.parts {
            p.eval_extras(z, psi, off, jac.as_deref_mut(), hess.as_deref_mut());
            off += p.n_extras();
        }
    }
}

impl Dictionary for Concat {
    builtin_dictionary_methods!();
    fn derivative_operators(&self) -> Option<super::DerivativeOperators> {
        super::derivative_full(self, self.nz)
    }
}
