//! Dictionaries (observables) `Psi(z)`, `z = [x, u]`, with their Jacobian and second derivatives,
//! all computed in one pass.
//!
//! Every built-in dictionary starts with the same `1 + nz` features: the constant 1 and the
//! coordinates of `z` themselves (so `z = Psi(z) B` with `B` selecting features `1..=nz`), followed
//! by its own extra features. `Concat` keeps `[1, z]` once and appends the extras of every part.

use crate::error::{KoopError, Result};
use crate::identity::{Spec, SpecValue};

/// The methods every built-in dictionary shares: `[1, z]` and then its extras (the `Extras`
/// trait), on a type with an `nz` field. Used inside each `impl Dictionary for ...`.
macro_rules! builtin_dictionary_methods {
    () => {
        fn n_features(&self) -> usize {
            1 + self.nz + super::Extras::n_extras(self)
        }
        fn dim_z(&self) -> usize {
            self.nz
        }
        /// `[1, 2, ..., nz]`.
        fn selection(&self) -> Vec<usize> {
            super::base_selection(self.nz)
        }
        fn eval(
            &self,
            z: &[f64],
            psi: &mut [f64],
            jac: Option<&mut [f64]>,
            hess: Option<&mut [f64]>,
        ) {
            super::eval_full(self, self.nz, z, psi, jac, hess);
        }
        fn separable(&self) -> $crate::error::Result<Vec<super::Term>> {
            super::separable_full(self, self.nz)
        }
    };
}

mod concat;
mod polynomial;
mod radial_basis;
pub mod separable;
mod trigonometric;

pub use concat::Concat;
pub use polynomial::{Polynomial, MAX_POLYNOMIAL_FEATURES};
pub use radial_basis::{RadialBasis, RbfKind};
pub use separable::{Atom, Bump, Term, Wave};
pub use trigonometric::Trigonometric;

/// A dictionary of `Q` observables on `z` (length `nz`).
pub trait Dictionary: Send + Sync {
    /// `Q`, the number of features.
    fn n_features(&self) -> usize;
    /// `nz = nx + nu`, the length of `z`.
    fn dim_z(&self) -> usize;
    /// For each coordinate `i` of `z`, the feature index `s` with `psi[s] == z[i]` (the columns of `B`).
    fn selection(&self) -> Vec<usize>;
    /// Evaluates at one point `z` (len `nz`).
    /// - `psi`: len `Q`.
    /// - `jac`: if given, len `Q * nz`, row-major: `jac[q * nz + i] = d psi_q / d z_i`.
    /// - `hess`: if given, len `Q * nz * nz`: `hess[(q * nz + i) * nz + j] = d2 psi_q / dz_i dz_j`.
    ///
    /// Buffers are overwritten, never accumulated into. `z` is assumed finite (checked upstream).
    fn eval(&self, z: &[f64], psi: &mut [f64], jac: Option<&mut [f64]>, hess: Option<&mut [f64]>);

    /// Values only at `rows` points, feature by feature: `z` is rows x nz (row-major) and feature
    /// `f` of row `r` goes to `psi[f * ld + r]` (column-major, leading dimension `ld >= rows`).
    /// The fit's hot loop; dictionaries may override it with a loop that runs down the rows.
    fn eval_columns(&self, z: &[f64], rows: usize, psi: &mut [f64], ld: usize) {
        eval_columns_by_rows(self, z, rows, psi, ld)
    }

    /// Every feature as a product of one-coordinate atoms (len `Q`, in feature order), the form
    /// the deconvolved estimators need; `Unsupported` (naming the features) for dictionaries
    /// whose features are not such products.
    fn separable(&self) -> Result<Vec<Term>> {
        Err(KoopError::Unsupported(
            "this dictionary does not describe its features as products of one-coordinate functions"
                .into(),
        ))
    }

    /// For a dictionary closed under differentiation (every first and second derivative of a
    /// feature is a linear combination of features, as for polynomials and the trigonometric
    /// dictionary), the sparse matrices `D_i`, `D_ij` with `dPsi/dz_i = D_i Psi` and
    /// `d2Psi/dz_i dz_j = D_ij Psi`; `None` otherwise.
    fn derivative_operators(&self) -> Option<DerivativeOperators> {
        None
    }
}

/// Derivatives as linear maps of the features themselves: `first[i]` lists the entries
/// `(q, s, c)` of `D_i` (`dPsi_q/dz_i = sum c Psi_s`), `second[i * nz + j]` those of `D_ij`.
/// Entries may repeat a `(q, s)` pair; they add.
#[derive(Clone, Debug)]
pub struct DerivativeOperators {
    pub nz: usize,
    pub first: Vec<Vec<(usize, usize, f64)>>,
    pub second: Vec<Vec<(usize, usize, f64)>>,
}

impl DerivativeOperators {
    fn new(nz: usize) -> Self {
        DerivativeOperators {
            nz,
            first: vec![Vec::new(); nz],
            second: vec![Vec::new(); nz * nz],
        }
    }

    /// `sum_i v[i] D_i + 1/2 sum_ij s[i, j] D_ij` as a dense `q x q` matrix (`v`, `s` over the
    /// leading `v.len()` coordinates; `s` row-major, may be empty for first order only).
    pub fn combine(&self, q: usize, v: &[f64], s: &[f64]) -> faer::Mat<f64> {
        let n = v.len();
        let mut d = faer::Mat::<f64>::zeros(q, q);
        for (i, &vi) in v.iter().enumerate() {
            if vi != 0.0 {
                for &(r, c, w) in &self.first[i] {
                    d[(r, c)] += vi * w;
                }
            }
        }
        if !s.is_empty() {
            for i in 0..n {
                for j in 0..n {
                    let sij = 0.5 * s[i * n + j];
                    if sij != 0.0 {
                        for &(r, c, w) in &self.second[i * self.nz + j] {
                            d[(r, c)] += sij * w;
                        }
                    }
                }
            }
        }
        d
    }
}

/// Per-type evaluation of the extra features (everything after the common `[1, z]`).
///
/// `psi`, `jac`, `hess` are the FULL buffers of the outermost dictionary (lengths `Q_total`,
/// `Q_total * nz`, `Q_total * nz * nz`); `psi[0..=nz]` already holds `[1, z]`, and this part writes
/// its `n_extras()` features (and their Jacobian / Hessian rows) starting at feature index
/// `offset`. Working on the full buffer lets `Polynomial` reuse `[1, z]` and `Concat` place each part
/// without scratch memory.
trait Extras {
    fn n_extras(&self) -> usize;
    fn eval_extras(
        &self,
        z: &[f64],
        psi: &mut [f64],
        offset: usize,
        jac: Option<&mut [f64]>,
        hess: Option<&mut [f64]>,
    );
    /// Adds the extras' derivative operators ([`Dictionary::derivative_operators`]) with the
    /// extras starting at feature `offset`; false if some derivative leaves the dictionary.
    fn derivative_extras(&self, _offset: usize, _ops: &mut DerivativeOperators) -> bool {
        false
    }
    /// The extras as products of atoms ([`Dictionary::separable`]); `offset` is the index of the
    /// first extra in the outermost dictionary (for error messages).
    fn separable_extras(&self, offset: usize) -> Result<Vec<Term>>;
    /// The names of the extras, for coordinates named `names` (len `nz`).
    fn extra_names(&self, names: &[String]) -> Vec<String>;
}

/// `[1, z_0, ..., z_{nz-1}]` and the extras, as products of atoms.
fn separable_full<D: Extras>(d: &D, nz: usize) -> Result<Vec<Term>> {
    let mut t = vec![Term::one()];
    t.extend((0..nz).map(Term::coordinate));
    t.extend(d.separable_extras(1 + nz)?);
    Ok(t)
}

/// The derivative operators of `[1, z]` and the extras, if the dictionary is closed.
fn derivative_full<D: Extras>(d: &D, nz: usize) -> Option<DerivativeOperators> {
    let mut ops = DerivativeOperators::new(nz);
    for i in 0..nz {
        ops.first[i].push((1 + i, 0, 1.0));
    }
    d.derivative_extras(1 + nz, &mut ops).then_some(ops)
}

/// [`Dictionary::eval_columns`] one point at a time (the default).
fn eval_columns_by_rows<D: Dictionary + ?Sized>(
    d: &D,
    z: &[f64],
    rows: usize,
    psi: &mut [f64],
    ld: usize,
) {
    let (q, nz) = (d.n_features(), d.dim_z());
    let mut row = vec![0.0; q];
    for r in 0..rows {
        d.eval(&z[r * nz..(r + 1) * nz], &mut row, None, None);
        for (f, v) in row.iter().enumerate() {
            psi[f * ld + r] = *v;
        }
    }
}

fn check_nz(nz: usize) -> Result<()> {
    if nz == 0 {
        return Err(KoopError::InvalidArgument("nz must be >= 1, got 0".into()));
    }
    Ok(())
}

/// `[1, 2, ..., nz]`: the positions of `z` in every built-in dictionary.
fn base_selection(nz: usize) -> Vec<usize> {
    (1..=nz).collect()
}

/// Writes the common `[1, z]` block and its (constant) derivatives, then the type's extras.
fn eval_full<D: Extras>(
    d: &D,
    nz: usize,
    z: &[f64],
    psi: &mut [f64],
    mut jac: Option<&mut [f64]>,
    mut hess: Option<&mut [f64]>,
) {
    let q = 1 + nz + d.n_extras();
    assert_eq!(z.len(), nz, "z must have length nz = {nz}");
    assert_eq!(psi.len(), q, "psi must have length Q = {q}");
    psi[0] = 1.0;
    // An element loop, not copy_from_slice: the extras read these entries back at once, and a
    // vector memmove followed by scalar loads of the same bytes defeats store forwarding.
    #[allow(clippy::manual_memcpy)]
    for i in 0..nz {
        psi[1 + i] = z[i];
    }
    if let Some(j) = jac.as_deref_mut() {
        assert_eq!(j.len(), q * nz, "jac must have length Q * nz = {}", q * nz);
        j[..(1 + nz) * nz].fill(0.0);
        for i in 0..nz {
            j[(1 + i) * nz + i] = 1.0;
        }
    }
    if let Some(h) = hess.as_deref_mut() {
        assert_eq!(
            h.len(),
            q * nz * nz,
            "hess must have length Q * nz * nz = {}",
            q * nz * nz
        );
        h[..(1 + nz) * nz * nz].fill(0.0);
    }
    d.eval_extras(z, psi, 1 + nz, jac, hess);
}

// ---------------------------------------------------------------------------------------------
// Concat and AnyDictionary
// ---------------------------------------------------------------------------------------------
/// Any built-in dictionary (what the Python binding holds); delegates to the wrapped one.
#[derive(Debug, Clone)]
pub enum AnyDictionary {
    Polynomial(Polynomial),
    Trigonometric(Trigonometric),
    RadialBasis(RadialBasis),
    Concat(Concat),
}

macro_rules! delegate {
    ($self:ident, $d:ident => $e:expr) => {
        match $self {
            AnyDictionary::Polynomial($d) => $e,
            AnyDictionary::Trigonometric($d) => $e,
            AnyDictionary::RadialBasis($d) => $e,
            AnyDictionary::Concat($d) => $e,
        }
    };
}

impl Extras for AnyDictionary {
    fn n_extras(&self) -> usize {
        delegate!(self, d => d.n_extras())
    }

    fn eval_extras(
        &self,
        z: &[f64],
        psi: &mut [f64],
        offset: usize,
        jac: Option<&mut [f64]>,
        hess: Option<&mut [f64]>,
    ) {
        delegate!(self, d => d.eval_extras(z, psi, offset, jac, hess))
    }
    fn separable_extras(&self, offset: usize) -> Result<Vec<Term>> {
        delegate!(self, d => d.separable_extras(offset))
    }
    fn derivative_extras(&self, offset: usize, ops: &mut DerivativeOperators) -> bool {
        delegate!(self, d => d.derivative_extras(offset, ops))
    }
    fn extra_names(&self, names: &[String]) -> Vec<String> {
        delegate!(self, d => d.extra_names(names))
    }
}

impl AnyDictionary {
    /// The names of the `Q` features for coordinates of `z` named `names` (len `nz`): `"1"`,
    /// the names themselves, then the extras' (`"x0 x1"` for a product, `"sin(x2)"`, `"rbf3"`).
    pub fn feature_names(&self, names: &[String]) -> Result<Vec<String>> {
        let nz = self.dim_z();
        if names.len() != nz {
            return Err(KoopError::Shape(format!(
                "names must have one entry per coordinate of z ({nz}), got {}",
                names.len()
            )));
        }
        let mut out = vec!["1".to_string()];
        out.extend(names.iter().cloned());
        out.extend(self.extra_names(names));
        Ok(out)
    }

    /// The one description of this dictionary ([`AnyDictionary::from_spec`] rebuilds it);
    /// pickling and fingerprints go through it.
    pub fn spec(&self) -> Spec {
        match self {
            AnyDictionary::Polynomial(p) => Spec::new(
                "polynomial",
                vec![
                    ("nz", SpecValue::Int(p.dim_z())),
                    ("degree", SpecValue::Int(p.degree())),
                ],
            ),
            AnyDictionary::Trigonometric(t) => Spec::new(
                "trigonometric",
                vec![
                    ("nz", SpecValue::Int(t.dim_z())),
                    ("angles", SpecValue::Ints(t.angles().to_vec())),
                    ("multipliers", SpecValue::Ints(t.multipliers().to_vec())),
                ],
            ),
            AnyDictionary::RadialBasis(r) => Spec::new(
                "radial_basis",
                vec![
                    (
                        "centers",
                        SpecValue::Array {
                            shape: vec![r.n_centers(), r.dim_z()],
                            data: r.centers().to_vec(),
                        },
                    ),
                    ("kind", SpecValue::Text(r.kind().name().to_string())),
                    ("epsilon", SpecValue::Real(r.epsilon())),
                ],
            ),
            AnyDictionary::Concat(c) => Spec::new(
                "concat",
                vec![(
                    "parts",
                    SpecValue::List(c.parts().iter().map(AnyDictionary::spec).collect()),
                )],
            ),
        }
    }

    /// The dictionary a [`Spec`] describes (kinds `polynomial` (`nz`, `degree`), `trigonometric`
    /// (`nz`, `angles`, `multipliers`), `radial_basis` (`centers` (n, nz), `kind`, `epsilon`),
    /// `concat` (`parts`)), every parameter validated.
    pub fn from_spec(spec: &Spec) -> Result<AnyDictionary> {
        Ok(match spec.kind.as_str() {
            "polynomial" => {
                spec.check_names("Polynomial", &["nz", "degree"])?;
                Polynomial::new(spec.int("nz")?, spec.int("degree")?)?.into()
            }
            "trigonometric" => {
                spec.check_names("Trigonometric", &["nz", "angles", "multipliers"])?;
                Trigonometric::new(
                    spec.int("nz")?,
                    spec.ints("angles")?,
                    spec.ints("multipliers")?,
                )?
                .into()
            }
            "radial_basis" => {
                spec.check_names("RadialBasis", &["centers", "kind", "epsilon"])?;
                let (shape, centers) = spec.array("centers")?;
                let kind = RbfKind::parse(spec.text("kind")?)?;
                let &[n, nz] = &shape[..] else {
                    return Err(KoopError::Shape(format!(
                        "centers must be a 2-D array (n_centers, nz), got shape {shape:?}"
                    )));
                };
                RadialBasis::new(nz, centers, n, kind, spec.real("epsilon")?)?.into()
            }
            "concat" => {
                spec.check_names("Concat", &["parts"])?;
                let parts = spec
                    .list("parts")?
                    .iter()
                    .map(AnyDictionary::from_spec)
                    .collect::<Result<Vec<_>>>()?;
                Concat::new(parts)?.into()
            }
            other => {
                return Err(KoopError::InvalidArgument(format!(
                    "unknown dictionary kind {other:?}"
                )))
            }
        })
    }
}

impl Dictionary for AnyDictionary {
    fn n_features(&self) -> usize {
        delegate!(self, d => d.n_features())
    }
    fn dim_z(&self) -> usize {
        delegate!(self, d => d.dim_z())
    }
    /// `[1, 2, ..., nz]`.
    fn selection(&self) -> Vec<usize> {
        delegate!(self, d => d.selection())
    }
    fn eval(&self, z: &[f64], psi: &mut [f64], jac: Option<&mut [f64]>, hess: Option<&mut [f64]>) {
        delegate!(self, d => d.eval(z, psi, jac, hess))
    }
    fn eval_columns(&self, z: &[f64], rows: usize, psi: &mut [f64], ld: usize) {
        delegate!(self, d => d.eval_columns(z, rows, psi, ld))
    }
    fn separable(&self) -> Result<Vec<Term>> {
        delegate!(self, d => d.separable())
    }
    fn derivative_operators(&self) -> Option<DerivativeOperators> {
        delegate!(self, d => d.derivative_operators())
    }
}

impl From<Polynomial> for AnyDictionary {
    fn from(d: Polynomial) -> Self {
        AnyDictionary::Polynomial(d)
    }
}

impl From<Trigonometric> for AnyDictionary {
    fn from(d: Trigonometric) -> Self {
        AnyDictionary::Trigonometric(d)
    }
}

impl From<RadialBasis> for AnyDictionary {
    fn from(d: RadialBasis) -> Self {
        AnyDictionary::RadialBasis(d)
    }
}

impl From<Concat> for AnyDictionary {
    fn from(d: Concat) -> Self {
        AnyDictionary::Concat(d)
    }
}
/// Helpers shared by the dictionaries' unit tests.
#[cfg(test)]
mod test_util {
    use super::*;

    /// Tiny deterministic LCG (no rand crate in the core).
    pub(crate) struct Lcg(pub(crate) u64);

    impl Lcg {
        pub(crate) fn next_f64(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
        pub(crate) fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * self.next_f64()
        }
        pub(crate) fn vec(&mut self, n: usize, lo: f64, hi: f64) -> Vec<f64> {
            (0..n).map(|_| self.uniform(lo, hi)).collect()
        }
    }

    pub(crate) fn eval_all(d: &dyn Dictionary, z: &[f64]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let (q, nz) = (d.n_features(), d.dim_z());
        // NaN-filled: every entry must be overwritten.
        let mut psi = vec![f64::NAN; q];
        let mut jac = vec![f64::NAN; q * nz];
        let mut hess = vec![f64::NAN; q * nz * nz];
        d.eval(z, &mut psi, Some(&mut jac), Some(&mut hess));
        (psi, jac, hess)
    }

    pub(crate) fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs()))
    }

    /// Checks the base block, selection, finite-ness, consistency of the optional paths, and the
    /// Jacobian / Hessian against central finite differences of the values / Jacobian.
    pub(crate) fn check_derivatives(d: &dyn Dictionary, z: &[f64]) {
        let (q, nz) = (d.n_features(), d.dim_z());
        let (psi, jac, hess) = eval_all(d, z);
        assert!(psi.iter().chain(&jac).chain(&hess).all(|v| v.is_finite()));
        assert_eq!(d.selection(), (1..=nz).collect::<Vec<_>>());
        assert_eq!(psi[0], 1.0);
        for (s, &zi) in d.selection().iter().zip(z) {
            assert_eq!(psi[*s], zi);
        }
        // Values only, and values + Jacobian only, must agree with the full call.
        let mut p2 = vec![f64::NAN; q];
        d.eval(z, &mut p2, None, None);
        assert_eq!(p2, psi);
        let mut j2 = vec![f64::NAN; q * nz];
        d.eval(z, &mut p2, Some(&mut j2), None);
        assert_eq!(j2, jac);
        // Hessian symmetry.
        for k in 0..q {
            for i in 0..nz {
                for j in 0..nz {
                    let (a, b) = (hess[(k * nz + i) * nz + j], hess[(k * nz + j) * nz + i]);
                    assert!(
                        close(a, b, 1e-12),
                        "hess not symmetric at q={k} i={i} j={j}"
                    );
                }
            }
        }
        let h = 1e-5;
        for i in 0..nz {
            let mut zp = z.to_vec();
            let mut zm = z.to_vec();
            zp[i] += h;
            zm[i] -= h;
            let (pp, jp, _) = eval_all(d, &zp);
            let (pm, jm, _) = eval_all(d, &zm);
            for k in 0..q {
                let fd = (pp[k] - pm[k]) / (2.0 * h);
                let an = jac[k * nz + i];
                assert!(
                    close(fd, an, 1e-6),
                    "jac q={k} i={i}: fd {fd} vs {an} at z={z:?}"
                );
                for j in 0..nz {
                    let fd = (jp[k * nz + j] - jm[k * nz + j]) / (2.0 * h);
                    let an = hess[(k * nz + j) * nz + i];
                    assert!(
                        close(fd, an, 1e-6),
                        "hess q={k} j={j} i={i}: fd {fd} vs {an} at z={z:?}"
                    );
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::test_util::*;
    use super::*;

    fn sample_dicts() -> Vec<AnyDictionary> {
        let mut rng = Lcg(7);
        let poly = Polynomial::new(3, 3).unwrap();
        let trig = Trigonometric::new(3, vec![2, 0], vec![1, 2]).unwrap();
        let tps = RadialBasis::new(3, rng.vec(12, -1.0, 1.0), 4, RbfKind::ThinPlate, 0.0).unwrap();
        let gau = RadialBasis::new(3, rng.vec(9, -1.0, 1.0), 3, RbfKind::Gaussian, 0.8).unwrap();
        let cat = Concat::new(vec![
            poly.clone().into(),
            trig.clone().into(),
            tps.clone().into(),
            gau.clone().into(),
        ])
        .unwrap();
        let nested = Concat::new(vec![
            cat.clone().into(),
            Polynomial::new(3, 2).unwrap().into(),
        ])
        .unwrap();
        vec![
            poly.into(),
            trig.into(),
            tps.into(),
            gau.into(),
            cat.into(),
            nested.into(),
        ]
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let mut rng = Lcg(42);
        for d in sample_dicts() {
            for _ in 0..20 {
                let z = rng.vec(3, -1.5, 1.5);
                check_derivatives(&d, &z);
            }
        }
        // Higher degree and a unicycle-like trig dictionary (multiplier == angle included).
        let p = Polynomial::new(2, 5).unwrap();
        let t = Trigonometric::new(5, vec![2], vec![3, 4, 2]).unwrap();
        for _ in 0..20 {
            check_derivatives(&p, &rng.vec(2, -1.0, 1.0));
            check_derivatives(&t, &rng.vec(5, -2.0, 2.0));
        }
    }

    #[test]
    fn feature_counts() {
        assert_eq!(Polynomial::new(3, 3).unwrap().n_features(), 20);
        assert_eq!(Polynomial::new(5, 3).unwrap().n_features(), 56);
        assert_eq!(Polynomial::new(4, 1).unwrap().n_features(), 5);
        let t = Trigonometric::new(5, vec![2], vec![3, 4]).unwrap();
        assert_eq!(t.n_features(), 1 + 5 + 2 + 4);
        let r = RadialBasis::new(2, vec![0.0; 6], 3, RbfKind::Gaussian, 1.0).unwrap();
        assert_eq!(r.n_features(), 6);
        let c = Concat::new(vec![
            Polynomial::new(5, 3).unwrap().into(),
            t.clone().into(),
            RadialBasis::new(5, vec![0.0; 10], 2, RbfKind::ThinPlate, 0.0)
                .unwrap()
                .into(),
        ])
        .unwrap();
        assert_eq!(c.n_features(), 1 + 5 + (56 - 6) + (12 - 6) + 2);
        assert_eq!(c.selection(), vec![1, 2, 3, 4, 5]);
    }

    #[test]
    fn constructor_errors() {
        let msg = |r: Result<()>| match r {
            Err(KoopError::InvalidArgument(m)) => m,
            other => panic!("expected InvalidArgument, got {other:?}"),
        };
        assert!(msg(Polynomial::new(3, 0).map(|_| ())).contains("degree"));
        assert!(msg(Polynomial::new(0, 2).map(|_| ())).contains("nz"));
        assert!(msg(Polynomial::new(1000, 10).map(|_| ())).contains("features"));
        assert!(msg(Trigonometric::new(3, vec![], vec![]).map(|_| ())).contains("angles"));
        assert!(msg(Trigonometric::new(3, vec![3], vec![]).map(|_| ())).contains("angles"));
        assert!(msg(Trigonometric::new(3, vec![1, 1], vec![]).map(|_| ())).contains("angles"));
        assert!(msg(Trigonometric::new(3, vec![1], vec![5]).map(|_| ())).contains("multipliers"));
        assert!(msg(Trigonometric::new(3, vec![1], vec![0, 0]).map(|_| ())).contains("multipliers"));
        assert!(msg(Trigonometric::new(0, vec![0], vec![]).map(|_| ())).contains("nz"));
        let rb = |nz, c: Vec<f64>, n, k, e| RadialBasis::new(nz, c, n, k, e).map(|_| ());
        assert!(msg(rb(2, vec![0.0; 3], 2, RbfKind::Gaussian, 1.0)).contains("centers"));
        assert!(msg(rb(2, vec![], 0, RbfKind::Gaussian, 1.0)).contains("n_centers"));
        assert!(msg(rb(2, vec![0.0, f64::NAN], 1, RbfKind::ThinPlate, 1.0)).contains("centers"));
        assert!(msg(rb(2, vec![0.0; 2], 1, RbfKind::Gaussian, 0.0)).contains("epsilon"));
        assert!(msg(rb(2, vec![0.0; 2], 1, RbfKind::Gaussian, f64::INFINITY)).contains("epsilon"));
        assert!(msg(rb(2, vec![0.0; 2], 1, RbfKind::Gaussian, f64::NAN)).contains("epsilon"));
        assert!(msg(rb(2, vec![0.0; 2], 1, RbfKind::Gaussian, 1e200)).contains("epsilon"));
        assert!(msg(rb(0, vec![], 1, RbfKind::Gaussian, 1.0)).contains("nz"));
        assert!(rb(2, vec![0.0; 2], 1, RbfKind::ThinPlate, f64::NAN).is_ok());
        assert!(msg(Concat::new(vec![]).map(|_| ())).contains("parts"));
        let mixed = vec![
            Polynomial::new(2, 2).unwrap().into(),
            Polynomial::new(3, 2).unwrap().into(),
        ];
        assert!(msg(Concat::new(mixed).map(|_| ())).contains("parts[1]"));
    }

    /// The fit's column-major block evaluation equals per-point `eval`, bit for bit, for every
    /// dictionary (the polynomial fast path and the default).
    #[test]
    fn eval_columns_matches_eval() {
        let mut rng = Lcg(11);
        let rows = 37;
        let ld = rows + 3;
        let dicts: Vec<AnyDictionary> = vec![
            Polynomial::new(3, 3).unwrap().into(),
            Polynomial::new(5, 2).unwrap().into(),
            Trigonometric::new(3, vec![2], vec![0, 1]).unwrap().into(),
            RadialBasis::new(3, rng.vec(6, -1.0, 1.0), 2, RbfKind::Gaussian, 1.3)
                .unwrap()
                .into(),
            // Narrow bumps: values from 1 down through the subnormals to 0, in the blocks of
            // the vectorized exponential and in its remainder rows.
            RadialBasis::new(3, rng.vec(15, -1.0, 1.0), 5, RbfKind::Gaussian, 16.0)
                .unwrap()
                .into(),
        ];
        for d in &dicts {
            let (q, nz) = (d.n_features(), d.dim_z());
            let z = rng.vec(rows * nz, -1.0, 1.0);
            let mut cols = vec![f64::NAN; q * ld];
            d.eval_columns(&z, rows, &mut cols, ld);
            let mut row = vec![0.0; q];
            for r in 0..rows {
                d.eval(&z[r * nz..(r + 1) * nz], &mut row, None, None);
                for f in 0..q {
                    assert_eq!(
                        cols[f * ld + r].to_bits(),
                        row[f].to_bits(),
                        "{d:?} row {r} feature {f}"
                    );
                }
            }
        }
    }

    /// `separable()` describes exactly the features `eval` computes; thin plates are refused
    /// with the feature range named.
    #[test]
    fn separable_matches_eval() {
        let mut rng = Lcg(5);
        let mut n_ok = 0;
        for d in sample_dicts() {
            let q = d.n_features();
            match d.separable() {
                Ok(terms) => {
                    n_ok += 1;
                    assert_eq!(terms.len(), q, "{d:?}");
                    for _ in 0..10 {
                        let z = rng.vec(3, -1.5, 1.5);
                        let (psi, _, _) = eval_all(&d, &z);
                        for (f, t) in terms.iter().enumerate() {
                            assert!(close(t.value(&z), psi[f], 1e-14), "{d:?} feature {f}");
                        }
                    }
                }
                Err(KoopError::Unsupported(m)) => {
                    assert!(m.contains("thin-plate"), "{m}");
                }
                Err(e) => panic!("{e:?}"),
            }
        }
        assert_eq!(
            n_ok, 3,
            "polynomial, trigonometric and Gaussian RBF are separable"
        );
        let t = Trigonometric::new(5, vec![2], vec![3, 4, 2]).unwrap();
        let terms = t.separable().unwrap();
        let z = rng.vec(5, -2.0, 2.0);
        let (psi, _, _) = eval_all(&t, &z);
        for (f, term) in terms.iter().enumerate() {
            assert!(close(term.value(&z), psi[f], 1e-14), "feature {f}");
        }
    }

    /// `D_i Psi` and `D_ij Psi` equal the Jacobian and Hessian from `eval` for the closed
    /// dictionaries; RBFs are not closed.
    #[test]
    fn derivative_operators_match_eval() {
        let mut rng = Lcg(9);
        let poly = Polynomial::new(3, 3).unwrap();
        let trig = Trigonometric::new(3, vec![2, 0], vec![1, 2]).unwrap();
        let dicts: Vec<AnyDictionary> = vec![
            poly.clone().into(),
            trig.clone().into(),
            Trigonometric::new(3, vec![1], vec![1, 0]).unwrap().into(),
            Concat::new(vec![poly.into(), trig.into()]).unwrap().into(),
        ];
        for d in &dicts {
            let (q, nz) = (d.n_features(), d.dim_z());
            let ops = d
                .derivative_operators()
                .expect("closed under differentiation");
            for _ in 0..5 {
                let z = rng.vec(nz, -1.5, 1.5);
                let (psi, jac, hess) = eval_all(d, &z);
                for i in 0..nz {
                    let mut v = vec![0.0; q];
                    for &(r, c, w) in &ops.first[i] {
                        v[r] += w * psi[c];
                    }
                    for r in 0..q {
                        assert!(
                            close(v[r], jac[r * nz + i], 1e-14),
                            "{d:?} d/dz{i} feature {r}"
                        );
                    }
                    for j in 0..nz {
                        let mut v = vec![0.0; q];
                        for &(r, c, w) in &ops.second[i * nz + j] {
                            v[r] += w * psi[c];
                        }
                        for r in 0..q {
                            let h = hess[(r * nz + i) * nz + j];
                            assert!(close(v[r], h, 1e-14), "{d:?} d2/dz{i}dz{j} feature {r}");
                        }
                    }
                }
            }
        }
        let rbf = RadialBasis::new(3, rng.vec(6, -1.0, 1.0), 2, RbfKind::Gaussian, 1.0).unwrap();
        assert!(rbf.derivative_operators().is_none());
        let cat = Concat::new(vec![Polynomial::new(3, 2).unwrap().into(), rbf.into()]).unwrap();
        assert!(cat.derivative_operators().is_none());
    }
}
