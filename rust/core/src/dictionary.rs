//! Dictionaries (observables) `Psi(z)`, `z = [x, u]`, with their Jacobian and second derivatives,
//! all computed in one pass.
//!
//! Every built-in dictionary starts with the same `1 + nz` features: the constant 1 and the
//! coordinates of `z` themselves (so `z = Psi(z) B` with `B` selecting features `1..=nz`), followed
//! by its own extra features. `Concat` keeps `[1, z]` once and appends the extras of every part.

use crate::error::{KoopError, Result};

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
        let (q, nz) = (self.n_features(), self.dim_z());
        let mut row = vec![0.0; q];
        for r in 0..rows {
            self.eval(&z[r * nz..(r + 1) * nz], &mut row, None, None);
            for (f, v) in row.iter().enumerate() {
                psi[f * ld + r] = *v;
            }
        }
    }
}

/// Upper bound on the number of features of a [`Polynomial`], so that a typo in `nz` or `degree`
/// fails with an error instead of exhausting memory while building the derivative tables.
pub const MAX_POLYNOMIAL_FEATURES: usize = 200_000;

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
// Polynomial
// ---------------------------------------------------------------------------------------------

/// One nonzero Jacobian entry of a monomial: `jac[row, col] = coef * psi[src]`.
#[derive(Debug, Clone, Copy)]
struct JacEntry {
    row: u32, // extras-relative feature index
    col: u32,
    src: u32, // full feature index (in the standalone polynomial's order)
    coef: f64,
}

/// One nonzero Hessian entry of a monomial: `hess[row, i, j] = coef * psi[src]`.
#[derive(Debug, Clone, Copy)]
struct HessEntry {
    row: u32, // extras-relative feature index
    ij: u32,  // i * nz + j
    src: u32, // full feature index (in the standalone polynomial's order)
    coef: f64,
}

/// All monomials of `z` up to total degree `degree`, the constant included.
///
/// Feature order: by total degree ascending (degree 0: `[1]`; degree 1: `z_0, ..., z_{nz-1}`, so
/// [`Dictionary::selection`] is `[1, 2, ..., nz]`); within a degree `d`, in the order of Python's
/// `itertools.combinations_with_replacement(range(nz), d)` (non-decreasing index tuples in
/// lexicographic order), the monomial being the product of `z[idx]` over the tuple. For `nz = 3`
/// the degree-2 block is `z0z0, z0z1, z0z2, z1z1, z1z2, z2z2`. `Q = C(nz + degree, degree)`, at
/// most [`MAX_POLYNOMIAL_FEATURES`].
///
/// Evaluation costs one multiply per monomial (`psi[q] = psi[parent(q)] * z[var(q)]`, parent = the
/// index tuple without its last entry); derivatives come from precomputed sparse tables
/// (`d psi_q / dz_i = e_qi * psi[q with e_i - 1]`, and likewise for second derivatives).
#[derive(Debug, Clone)]
pub struct Polynomial {
    nz: usize,
    degree: usize,
    /// Exponent vector of every feature (len `Q`, each of len `nz`).
    exponents: Vec<Vec<u32>>,
    /// Number of degree-2 monomials: their parents are base features `[1, z]`.
    n_deg2: usize,
    /// For extra `k`: (parent, var). Parent is a full index for `k < n_deg2` (a base feature) and an
    /// extras-relative index otherwise.
    recipe: Vec<(u32, u32)>,
    /// For feature `q` (full index, all extras): (q, full parent index, var), for `eval_values`.
    full_recipe: Vec<(u32, u32, u32)>,
    jac_entries: Vec<JacEntry>,
    hess_entries: Vec<HessEntry>,
}

/// Next non-decreasing tuple over `0..n` in lexicographic order; false after the last one.
fn next_combination(t: &mut [usize], n: usize) -> bool {
    let mut i = t.len();
    while i > 0 {
        i -= 1;
        if t[i] + 1 < n {
            let v = t[i] + 1;
            t[i..].fill(v);
            return true;
        }
    }
    false
}

impl Polynomial {
    /// All monomials of total degree `0..=degree` in `nz` variables; `nz >= 1`, `degree >= 1`.
    pub fn new(nz: usize, degree: usize) -> Result<Self> {
        check_nz(nz)?;
        if degree == 0 {
            return Err(KoopError::InvalidArgument(
                "degree must be >= 1, got 0".into(),
            ));
        }
        // Q = C(nz + degree, degree), each partial product C(nz + k, k) being exact.
        let mut q: usize = 1;
        for k in 1..=degree {
            q = q
                .checked_mul(nz + k)
                .map(|v| v / k)
                .filter(|&v| v <= MAX_POLYNOMIAL_FEATURES)
                .ok_or_else(|| {
                    KoopError::InvalidArgument(format!(
                        "nz = {nz} and degree = {degree} give more than {MAX_POLYNOMIAL_FEATURES} \
                         polynomial features"
                    ))
                })?;
        }

        let mut exponents: Vec<Vec<u32>> = Vec::with_capacity(q);
        let mut last_var: Vec<usize> = Vec::with_capacity(q);
        for d in 0..=degree {
            let mut t = vec![0usize; d];
            loop {
                let mut e = vec![0u32; nz];
                for &i in &t {
                    e[i] += 1;
                }
                exponents.push(e);
                last_var.push(t.last().copied().unwrap_or(0));
                if !next_combination(&mut t, nz) {
                    break;
                }
            }
        }
        debug_assert_eq!(exponents.len(), q);
        let index: std::collections::HashMap<&[u32], usize> = exponents
            .iter()
            .enumerate()
            .map(|(k, e)| (e.as_slice(), k))
            .collect();
        let lookup_reduced = |e: &[u32], i: usize| -> u32 {
            let mut r = e.to_vec();
            r[i] -= 1;
            // Every exponent vector of lower total degree is present by construction.
            index[r.as_slice()] as u32
        };

        let base = 1 + nz;
        let n_deg2 = if degree >= 2 { nz * (nz + 1) / 2 } else { 0 };
        let mut recipe = Vec::with_capacity(q - base);
        let mut jac_entries = Vec::new();
        let mut hess_entries = Vec::new();
        for (full, e) in exponents.iter().enumerate().skip(base) {
            let row = (full - base) as u32;
            let v = last_var[full];
            let parent = lookup_reduced(e, v);
            let parent = if (row as usize) < n_deg2 {
                parent
            } else {
                parent - base as u32
            };
            recipe.push((parent, v as u32));
            for i in 0..nz {
                if e[i] == 0 {
                    continue;
                }
                let ri = lookup_reduced(e, i);
                jac_entries.push(JacEntry {
                    row,
                    col: i as u32,
                    src: ri,
                    coef: f64::from(e[i]),
                });
                let ei = &exponents[ri as usize];
                for j in 0..nz {
                    if ei[j] == 0 {
                        continue;
                    }
                    // e_i * (e_j - [i == j]) is exactly the exponent of z_j in the reduced monomial.
                    hess_entries.push(HessEntry {
                        row,
                        ij: (i * nz + j) as u32,
                        src: lookup_reduced(ei, j),
                        coef: f64::from(e[i]) * f64::from(ei[j]),
                    });
                }
            }
        }
        let full_recipe = recipe
            .iter()
            .enumerate()
            .map(|(k, &(p, v))| {
                let parent = if k < n_deg2 {
                    p
                } else {
                    (base + p as usize) as u32
                };
                ((base + k) as u32, parent, v)
            })
            .collect();
        Ok(Polynomial {
            nz,
            degree,
            exponents,
            n_deg2,
            recipe,
            full_recipe,
            jac_entries,
            hess_entries,
        })
    }

    /// The maximal total degree.
    pub fn degree(&self) -> usize {
        self.degree
    }

    /// Exponent vector (len `nz`) of every feature, in feature order (len `Q`).
    pub fn exponents(&self) -> &[Vec<u32>] {
        &self.exponents
    }
}

impl Extras for Polynomial {
    fn n_extras(&self) -> usize {
        self.recipe.len()
    }

    fn eval_extras(
        &self,
        z: &[f64],
        psi: &mut [f64],
        offset: usize,
        jac: Option<&mut [f64]>,
        hess: Option<&mut [f64]>,
    ) {
        let nz = self.nz;
        let base = 1 + nz;
        let ne = self.recipe.len();
        let (head, ext) = psi.split_at_mut(offset);
        let ext = &mut ext[..ne];
        let (deg2, higher) = self.recipe.split_at(self.n_deg2);
        for (k, &(p, v)) in deg2.iter().enumerate() {
            ext[k] = head[p as usize] * z[v as usize];
        }
        for (k, &(p, v)) in higher.iter().enumerate() {
            ext[self.n_deg2 + k] = ext[p as usize] * z[v as usize];
        }
        // Full (standalone) index -> position in the caller's buffer: base features stay put, the
        // extras are shifted to `offset`.
        let at = |src: u32| -> f64 {
            let s = src as usize;
            if s < base {
                head[s]
            } else {
                ext[s - base]
            }
        };
        if let Some(j) = jac {
            let rows = &mut j[offset * nz..(offset + ne) * nz];
            rows.fill(0.0);
            for en in &self.jac_entries {
                rows[en.row as usize * nz + en.col as usize] = en.coef * at(en.src);
            }
        }
        if let Some(h) = hess {
            let nn = nz * nz;
            let rows = &mut h[offset * nn..(offset + ne) * nn];
            rows.fill(0.0);
            for en in &self.hess_entries {
                rows[en.row as usize * nn + en.ij as usize] = en.coef * at(en.src);
            }
        }
    }
}

#[inline(always)]
fn polynomial_columns(d: &Polynomial, z: &[f64], rows: usize, psi: &mut [f64], ld: usize) {
    let nz = d.nz;
    psi[..rows].fill(1.0);
    for i in 0..nz {
        let col = &mut psi[(1 + i) * ld..(1 + i) * ld + rows];
        for (r, v) in col.iter_mut().enumerate() {
            *v = z[r * nz + i];
        }
    }
    for &(k, p, v) in &d.full_recipe {
        let (k, p, v) = (k as usize, p as usize, 1 + v as usize);
        // Parents and coordinates come before the feature itself in the order.
        let (done, rest) = psi.split_at_mut(k * ld);
        let (pc, vc) = (&done[p * ld..p * ld + rows], &done[v * ld..v * ld + rows]);
        for ((o, a), b) in rest[..rows].iter_mut().zip(pc).zip(vc) {
            *o = a * b;
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn polynomial_columns_avx2(
    d: &Polynomial,
    z: &[f64],
    rows: usize,
    psi: &mut [f64],
    ld: usize,
) {
    polynomial_columns(d, z, rows, psi, ld)
}

impl Dictionary for Polynomial {
    /// Each monomial column is its parent column times a coordinate column: one vector multiply
    /// per feature, running down the rows (on AVX2 lanes where the CPU has them).
    fn eval_columns(&self, z: &[f64], rows: usize, psi: &mut [f64], ld: usize) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2 (checked just above; std caches the check).
                return unsafe { polynomial_columns_avx2(self, z, rows, psi, ld) };
            }
        }
        polynomial_columns(self, z, rows, psi, ld)
    }

    fn n_features(&self) -> usize {
        1 + self.nz + self.recipe.len()
    }
    fn dim_z(&self) -> usize {
        self.nz
    }
    /// `[1, 2, ..., nz]`.
    fn selection(&self) -> Vec<usize> {
        base_selection(self.nz)
    }
    fn eval(&self, z: &[f64], psi: &mut [f64], jac: Option<&mut [f64]>, hess: Option<&mut [f64]>) {
        eval_full(self, self.nz, z, psi, jac, hess);
    }
}

// ---------------------------------------------------------------------------------------------
// Trigonometric
// ---------------------------------------------------------------------------------------------

/// Sines and cosines of some coordinates ("angles"), alone and multiplied by other coordinates.
///
/// Feature order: `[1, z_0, ..., z_{nz-1}]`, then for each `a` in `angles`: `sin(z_a), cos(z_a)`;
/// then for each `a` in `angles`, for each `i` in `multipliers`: `sin(z_a) * z_i, cos(z_a) * z_i`.
/// `Q = 1 + nz + 2 * n_angles * (1 + n_multipliers)`. [`Dictionary::selection`] is
/// `[1, 2, ..., nz]`.
///
/// A multiplier may also be an angle (`sin(z_a) * z_a` is differentiated correctly). For a unicycle
/// `z = [x, y, theta, v, omega]`, `angles = [2]`, `multipliers = [3, 4]` gives `v cos(theta)` etc.
#[derive(Debug, Clone)]
pub struct Trigonometric {
    nz: usize,
    angles: Vec<usize>,
    multipliers: Vec<usize>,
}

fn check_indices(what: &str, idx: &[usize], nz: usize) -> Result<()> {
    for (k, &i) in idx.iter().enumerate() {
        if i >= nz {
            return Err(KoopError::InvalidArgument(format!(
                "{what}[{k}] = {i} is out of range for nz = {nz}"
            )));
        }
        if idx[..k].contains(&i) {
            return Err(KoopError::InvalidArgument(format!(
                "{what} contains {i} twice"
            )));
        }
    }
    Ok(())
}

impl Trigonometric {
    /// `angles`: nonempty, distinct indices `< nz`; `multipliers`: distinct indices `< nz`
    /// (may be empty, may overlap `angles`).
    pub fn new(nz: usize, angles: Vec<usize>, multipliers: Vec<usize>) -> Result<Self> {
        check_nz(nz)?;
        if angles.is_empty() {
            return Err(KoopError::InvalidArgument("angles must be nonempty".into()));
        }
        check_indices("angles", &angles, nz)?;
        check_indices("multipliers", &multipliers, nz)?;
        Ok(Trigonometric {
            nz,
            angles,
            multipliers,
        })
    }

    pub fn angles(&self) -> &[usize] {
        &self.angles
    }

    pub fn multipliers(&self) -> &[usize] {
        &self.multipliers
    }
}

impl Extras for Trigonometric {
    fn n_extras(&self) -> usize {
        2 * self.angles.len() * (1 + self.multipliers.len())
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
        let ne = self.n_extras();
        if let Some(j) = jac.as_deref_mut() {
            j[offset * nz..(offset + ne) * nz].fill(0.0);
        }
        if let Some(h) = hess.as_deref_mut() {
            h[offset * nn..(offset + ne) * nn].fill(0.0);
        }
        let prod0 = offset + 2 * self.angles.len();
        let nm = self.multipliers.len();
        for (ia, &a) in self.angles.iter().enumerate() {
            let (s, c) = z[a].sin_cos();
            // (f, f', f'') for sin and cos.
            let fs = [(s, c, -s), (c, -s, -c)];
            for (t, &(f, d1, d2)) in fs.iter().enumerate() {
                let row = offset + 2 * ia + t;
                psi[row] = f;
                if let Some(j) = jac.as_deref_mut() {
                    j[row * nz + a] = d1;
                }
                if let Some(h) = hess.as_deref_mut() {
                    h[row * nn + a * nz + a] = d2;
                }
            }
            for (im, &i) in self.multipliers.iter().enumerate() {
                for (t, &(f, d1, d2)) in fs.iter().enumerate() {
                    // g = f(z_a) z_i; accumulate (+=) so that i == a gets both terms.
                    let row = prod0 + 2 * (ia * nm + im) + t;
                    psi[row] = f * z[i];
                    if let Some(j) = jac.as_deref_mut() {
                        j[row * nz + a] += d1 * z[i];
                        j[row * nz + i] += f;
                    }
                    if let Some(h) = hess.as_deref_mut() {
                        let r = row * nn;
                        h[r + a * nz + a] += d2 * z[i];
                        h[r + a * nz + i] += d1;
                        h[r + i * nz + a] += d1;
                    }
                }
            }
        }
    }
}

impl Dictionary for Trigonometric {
    fn n_features(&self) -> usize {
        1 + self.nz + self.n_extras()
    }
    fn dim_z(&self) -> usize {
        self.nz
    }
    /// `[1, 2, ..., nz]`.
    fn selection(&self) -> Vec<usize> {
        base_selection(self.nz)
    }
    fn eval(&self, z: &[f64], psi: &mut [f64], jac: Option<&mut [f64]>, hess: Option<&mut [f64]>) {
        eval_full(self, self.nz, z, psi, jac, hess);
    }
}

// ---------------------------------------------------------------------------------------------
// Radial basis functions
// ---------------------------------------------------------------------------------------------

/// The radial profile of a [`RadialBasis`] dictionary, `r = ||z - c||_2`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RbfKind {
    /// `r^2 ln r` (0 at `r = 0`).
    ThinPlate,
    /// `exp(-(epsilon r)^2)`.
    Gaussian,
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
                "epsilon must be > 0 and finite for Gaussian RBFs, got {epsilon}"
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
    fn n_extras(&self) -> usize {
        self.n_centers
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
                    let phi = (-self.eps2 * s).exp();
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

impl Dictionary for RadialBasis {
    fn n_features(&self) -> usize {
        1 + self.nz + self.n_centers
    }
    fn dim_z(&self) -> usize {
        self.nz
    }
    /// `[1, 2, ..., nz]`.
    fn selection(&self) -> Vec<usize> {
        base_selection(self.nz)
    }
    fn eval(&self, z: &[f64], psi: &mut [f64], jac: Option<&mut [f64]>, hess: Option<&mut [f64]>) {
        eval_full(self, self.nz, z, psi, jac, hess);
    }
}

// ---------------------------------------------------------------------------------------------
// Concat and AnyDictionary
// ---------------------------------------------------------------------------------------------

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
    fn n_extras(&self) -> usize {
        self.n_extras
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
    fn n_features(&self) -> usize {
        1 + self.nz + self.n_extras
    }
    fn dim_z(&self) -> usize {
        self.nz
    }
    /// `[1, 2, ..., nz]`.
    fn selection(&self) -> Vec<usize> {
        base_selection(self.nz)
    }
    fn eval(&self, z: &[f64], psi: &mut [f64], jac: Option<&mut [f64]>, hess: Option<&mut [f64]>) {
        eval_full(self, self.nz, z, psi, jac, hess);
    }
}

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

#[cfg(test)]
mod tests {
    use super::*;

    /// Tiny deterministic LCG (no rand crate in the core).
    struct Lcg(u64);

    impl Lcg {
        fn next_f64(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
        fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * self.next_f64()
        }
        fn vec(&mut self, n: usize, lo: f64, hi: f64) -> Vec<f64> {
            (0..n).map(|_| self.uniform(lo, hi)).collect()
        }
    }

    fn eval_all(d: &dyn Dictionary, z: &[f64]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let (q, nz) = (d.n_features(), d.dim_z());
        // NaN-filled: every entry must be overwritten.
        let mut psi = vec![f64::NAN; q];
        let mut jac = vec![f64::NAN; q * nz];
        let mut hess = vec![f64::NAN; q * nz * nz];
        d.eval(z, &mut psi, Some(&mut jac), Some(&mut hess));
        (psi, jac, hess)
    }

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs()))
    }

    /// Checks the base block, selection, finite-ness, consistency of the optional paths, and the
    /// Jacobian / Hessian against central finite differences of the values / Jacobian.
    fn check_derivatives(d: &dyn Dictionary, z: &[f64]) {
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

    /// Recursive, independent generator of `combinations_with_replacement(range(n), d)`.
    fn combos(
        n: usize,
        d: usize,
        start: usize,
        prefix: &mut Vec<usize>,
        out: &mut Vec<Vec<usize>>,
    ) {
        if prefix.len() == d {
            out.push(prefix.clone());
            return;
        }
        for i in start..n {
            prefix.push(i);
            combos(n, d, i, prefix, out);
            prefix.pop();
        }
    }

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
    fn polynomial_order_and_values() {
        let mut rng = Lcg(3);
        for (nz, degree) in [(1, 4), (3, 3), (5, 3), (4, 2), (2, 1)] {
            let p = Polynomial::new(nz, degree).unwrap();
            let mut tuples = Vec::new();
            for d in 0..=degree {
                combos(nz, d, 0, &mut Vec::new(), &mut tuples);
            }
            assert_eq!(p.n_features(), tuples.len());
            for (e, t) in p.exponents().iter().zip(&tuples) {
                let mut expect = vec![0u32; nz];
                t.iter().for_each(|&i| expect[i] += 1);
                assert_eq!(e, &expect);
            }
            let z = rng.vec(nz, -2.0, 2.0);
            let (psi, _, _) = eval_all(&p, &z);
            for (k, t) in tuples.iter().enumerate() {
                let direct: f64 = t.iter().map(|&i| z[i]).product();
                assert!(
                    close(psi[k], direct, 1e-14),
                    "nz={nz} degree={degree} feature {k}"
                );
            }
        }
        let p = Polynomial::new(3, 2).unwrap();
        let e2: Vec<Vec<u32>> = p.exponents()[4..].to_vec();
        let expect = [
            [2, 0, 0],
            [1, 1, 0],
            [1, 0, 1],
            [0, 2, 0],
            [0, 1, 1],
            [0, 0, 2],
        ];
        assert_eq!(e2, expect.iter().map(|e| e.to_vec()).collect::<Vec<_>>());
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
    fn trigonometric_values() {
        let t = Trigonometric::new(5, vec![2], vec![3, 4]).unwrap();
        let z = [0.1, 0.2, 0.7, 1.5, -0.3];
        let (psi, _, _) = eval_all(&t, &z);
        let (s, c) = (0.7f64.sin(), 0.7f64.cos());
        let expect = [
            1.0,
            0.1,
            0.2,
            0.7,
            1.5,
            -0.3,
            s,
            c,
            s * 1.5,
            c * 1.5,
            s * -0.3,
            c * -0.3,
        ];
        assert_eq!(psi, expect);
    }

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
}
