//! All monomials up to a total degree, with sparse derivative tables and a column-major fast path.

use super::{check_nz, Atom, Dictionary, Extras, Term};
use crate::error::{KoopError, Result};

/// Upper bound on the number of features of a [`Polynomial`], so that a typo in `nz` or `degree`
/// fails with an error instead of exhausting memory while building the derivative tables.
pub const MAX_POLYNOMIAL_FEATURES: usize = 200_000;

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
    /// A monomial's name is its factors' names joined by spaces (`"x0 x0 u1"`).
    fn extra_names(&self, names: &[String]) -> Vec<String> {
        self.exponents[1 + self.nz..]
            .iter()
            .map(|e| {
                let factors: Vec<&str> = e
                    .iter()
                    .enumerate()
                    .flat_map(|(i, &k)| std::iter::repeat_n(names[i].as_str(), k as usize))
                    .collect();
                factors.join(" ")
            })
            .collect()
    }

    fn n_extras(&self) -> usize {
        self.recipe.len()
    }

    /// `d psi_q / dz_i = e_qi psi[q - e_i]` and likewise for second derivatives: the Jacobian
    /// and Hessian tables are the operators.
    fn derivative_extras(&self, offset: usize, ops: &mut super::DerivativeOperators) -> bool {
        let (nz, base) = (self.nz, 1 + self.nz);
        let at = |src: u32| {
            let s = src as usize;
            if s < base {
                s
            } else {
                s - base + offset
            }
        };
        for e in &self.jac_entries {
            ops.first[e.col as usize].push((offset + e.row as usize, at(e.src), e.coef));
        }
        for e in &self.hess_entries {
            let (i, j) = (e.ij as usize / nz, e.ij as usize % nz);
            ops.second[i * nz + j].push((offset + e.row as usize, at(e.src), e.coef));
        }
        true
    }

    /// Each monomial is the product of `z_c^(e_c)` over its coordinates.
    fn separable_extras(&self, _offset: usize) -> Result<Vec<Term>> {
        Ok(self.exponents[1 + self.nz..]
            .iter()
            .map(|e| {
                let f = e
                    .iter()
                    .enumerate()
                    .map(|(c, &p)| (c, Atom::power(p)))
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

    builtin_dictionary_methods!();
    fn derivative_operators(&self) -> Option<super::DerivativeOperators> {
        super::derivative_full(self, self.nz)
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_util::*;
    use super::*;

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
}
