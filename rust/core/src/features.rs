//! Feature maps: what the streaming passes call to get `Psi`, `J` and second derivatives on the
//! rows of a span. Built-in dictionaries evaluate on the fly; `Precomputed` serves values that a
//! user dictionary (e.g. a Python callable) evaluated beforehand.

use crate::data::Span;
use crate::dictionary::{AnyDictionary, Dictionary};
use crate::error::{KoopError, Result};

pub trait FeatureMap: Sync {
    fn n_features(&self) -> usize;
    fn dim_z(&self) -> usize;
    fn selection(&self) -> Vec<usize>;
    /// Whether second derivatives are available.
    fn has_hessian(&self) -> bool {
        true
    }
    /// The built-in dictionary behind this feature map, if any: the deconvolved estimators need
    /// its structure, which precomputed (user) features do not reveal.
    fn dictionary(&self) -> Option<&AnyDictionary> {
        None
    }
    /// A fingerprint of the dictionary's hyperparameters
    /// ([`crate::identity::dictionary_fingerprint`]); `None` when the features come from outside
    /// the core and cannot be identified.
    fn fingerprint(&self) -> Option<u64> {
        None
    }
    /// Feature values only, column-major (feature `f` of row `r` at `psi[f * ld + r]`), of the
    /// `b.pairs + 1` rows of span `b`: the fit's layout.
    fn eval_span_columns(&self, b: &Span, z: &[f64], psi: &mut [f64], ld: usize);
    /// Features of the `b.pairs + 1` rows of span `b`, whose `z` values are in `z` (row-major).
    /// `psi` is rows x Q, `jac` rows x Q x nz, `hess` rows x Q x nz x nz, all row-major.
    fn eval_span(
        &self,
        b: &Span,
        z: &[f64],
        psi: &mut [f64],
        jac: Option<&mut [f64]>,
        hess: Option<&mut [f64]>,
    );
}

impl FeatureMap for AnyDictionary {
    fn dictionary(&self) -> Option<&AnyDictionary> {
        Some(self)
    }
    fn fingerprint(&self) -> Option<u64> {
        Some(crate::identity::dictionary_fingerprint(self))
    }
    fn eval_span_columns(&self, b: &Span, z: &[f64], psi: &mut [f64], ld: usize) {
        self.eval_columns(z, b.pairs + 1, psi, ld)
    }
    fn n_features(&self) -> usize {
        Dictionary::n_features(self)
    }
    fn dim_z(&self) -> usize {
        Dictionary::dim_z(self)
    }
    fn selection(&self) -> Vec<usize> {
        Dictionary::selection(self)
    }
    fn eval_span(
        &self,
        b: &Span,
        z: &[f64],
        psi: &mut [f64],
        mut jac: Option<&mut [f64]>,
        mut hess: Option<&mut [f64]>,
    ) {
        let q = Dictionary::n_features(self);
        let nz = Dictionary::dim_z(self);
        for r in 0..=b.pairs {
            let j = jac
                .as_deref_mut()
                .map(|j| &mut j[r * q * nz..(r + 1) * q * nz]);
            let h = hess
                .as_deref_mut()
                .map(|h| &mut h[r * q * nz * nz..(r + 1) * q * nz * nz]);
            self.eval(&z[r * nz..(r + 1) * nz], &mut psi[r * q..(r + 1) * q], j, h);
        }
    }
}

/// Features evaluated elsewhere, one entry per trajectory (rows x Q, rows x Q x nz, and optionally
/// rows x Q x nz x nz, row-major).
#[derive(Clone, Debug)]
pub struct Precomputed {
    q: usize,
    nz: usize,
    selection: Vec<usize>,
    psi: Vec<Vec<f64>>,
    jac: Vec<Vec<f64>>,
    hess: Option<Vec<Vec<f64>>>,
}

impl Precomputed {
    pub fn new(
        q: usize,
        nz: usize,
        selection: Vec<usize>,
        psi: Vec<Vec<f64>>,
        jac: Vec<Vec<f64>>,
        hess: Option<Vec<Vec<f64>>>,
    ) -> Result<Self> {
        if selection.len() != nz || selection.iter().any(|&s| s >= q) {
            return Err(KoopError::InvalidArgument(format!(
                "selection must list {nz} feature indices below Q = {q}, got {selection:?}"
            )));
        }
        // One feature per coordinate of z: a repeated index would make B rank-deficient.
        if let Some((k, s)) = selection
            .iter()
            .enumerate()
            .find(|(k, s)| selection[..*k].contains(s))
        {
            return Err(KoopError::InvalidArgument(format!(
                "selection lists feature {s} twice (entry {k}): each coordinate of z needs its own feature"
            )));
        }
        if psi.len() != jac.len() || hess.as_ref().is_some_and(|h| h.len() != psi.len()) {
            return Err(KoopError::Shape(
                "psi, jacobian and hessian need one entry per trajectory".into(),
            ));
        }
        for (k, p) in psi.iter().enumerate() {
            let rows = p.len() / q.max(1);
            if p.len() != rows * q || jac[k].len() != rows * q * nz {
                return Err(KoopError::Shape(format!(
                    "trajectory {k}: features must be (T, {q}) and jacobian (T, {q}, {nz})"
                )));
            }
            if let Some(h) = &hess {
                if h[k].len() != rows * q * nz * nz {
                    return Err(KoopError::Shape(format!(
                        "trajectory {k}: hessian must be (T, {q}, {nz}, {nz})"
                    )));
                }
            }
            crate::error::check_finite(&format!("features of trajectory {k}"), p.iter().copied())?;
            crate::error::check_finite(
                &format!("jacobian of trajectory {k}"),
                jac[k].iter().copied(),
            )?;
        }
        Ok(Precomputed {
            q,
            nz,
            selection,
            psi,
            jac,
            hess,
        })
    }

    /// The feature values (rows x Q), Jacobians and optional Hessians of trajectory `k`.
    #[allow(clippy::type_complexity)]
    pub fn parts(&self, k: usize) -> (&[f64], &[f64], Option<&[f64]>) {
        (
            &self.psi[k],
            &self.jac[k],
            self.hess.as_ref().map(|h| &h[k][..]),
        )
    }

    /// Rows stored for trajectory `k`.
    pub fn rows(&self, k: usize) -> usize {
        self.psi.get(k).map_or(0, |p| p.len() / self.q.max(1))
    }
    pub fn n_trajectories(&self) -> usize {
        self.psi.len()
    }
}

impl FeatureMap for Precomputed {
    fn eval_span_columns(&self, b: &Span, _z: &[f64], psi: &mut [f64], ld: usize) {
        let (q, k) = (self.q, b.trajectory);
        for r in 0..=b.pairs {
            for f in 0..q {
                psi[f * ld + r] = self.psi[k][(b.start + r) * q + f];
            }
        }
    }
    fn n_features(&self) -> usize {
        self.q
    }
    fn dim_z(&self) -> usize {
        self.nz
    }
    fn selection(&self) -> Vec<usize> {
        self.selection.clone()
    }
    fn has_hessian(&self) -> bool {
        self.hess.is_some()
    }
    fn eval_span(
        &self,
        b: &Span,
        _z: &[f64],
        psi: &mut [f64],
        jac: Option<&mut [f64]>,
        hess: Option<&mut [f64]>,
    ) {
        let (q, nz, k) = (self.q, self.nz, b.trajectory);
        let rows = b.pairs + 1;
        psi[..rows * q].copy_from_slice(&self.psi[k][b.start * q..(b.start + rows) * q]);
        if let Some(j) = jac {
            let w = q * nz;
            j[..rows * w].copy_from_slice(&self.jac[k][b.start * w..(b.start + rows) * w]);
        }
        if let Some(h) = hess {
            let w = q * nz * nz;
            match &self.hess {
                Some(hs) => {
                    h[..rows * w].copy_from_slice(&hs[k][b.start * w..(b.start + rows) * w])
                }
                None => h[..rows * w].fill(0.0),
            }
        }
    }
}

/// Values (rows x Q), and optionally Jacobians (rows x Q x nz) and second derivatives
/// (rows x Q x nz x nz), of a dictionary at `rows` points `z` (rows x nz), all row-major.
pub fn evaluate_rows(
    d: &dyn Dictionary,
    z: &[f64],
    rows: usize,
    psi: &mut [f64],
    mut jac: Option<&mut [f64]>,
    mut hess: Option<&mut [f64]>,
) -> Result<()> {
    let (q, nz) = (d.n_features(), d.dim_z());
    let ok = z.len() == rows * nz
        && psi.len() == rows * q
        && jac.as_ref().is_none_or(|j| j.len() == rows * q * nz)
        && hess.as_ref().is_none_or(|h| h.len() == rows * q * nz * nz);
    if !ok {
        return Err(KoopError::Shape(format!(
            "z must be ({rows}, {nz}) and the outputs ({rows}, {q}[, {nz}[, {nz}]])"
        )));
    }
    crate::error::check_finite("z", z.iter().copied())?;
    let (wj, wh) = (q * nz, q * nz * nz);
    for r in 0..rows {
        let j = jac.as_deref_mut().map(|j| &mut j[r * wj..(r + 1) * wj]);
        let h = hess.as_deref_mut().map(|h| &mut h[r * wh..(r + 1) * wh]);
        d.eval(&z[r * nz..(r + 1) * nz], &mut psi[r * q..(r + 1) * q], j, h);
    }
    crate::error::check_finite(
        "the dictionary's values (z too large?)",
        psi.iter().copied(),
    )
}
