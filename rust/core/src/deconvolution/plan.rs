//! The compiled evaluation of every estimator a span needs, column by column.
//!
//! `G_dec` needs, per snapshot, the estimator of every product `Psi_i Psi_j`; each product is a
//! sum of terms (products of one-coordinate atoms), so only the distinct terms are evaluated
//! ("Gram terms": 84 for a degree-3 polynomial on nz = 3) and `G_dec` is a gather of their means.
//! `A_dec` needs the estimator of every feature (itself a term). A term's estimator is the
//! product of its atoms' estimators (noise independent across coordinates), and bump factors of
//! all coordinates merge into one exponential. The plan lists column operations in dependency
//! order (factor columns, bump columns, products sharing prefixes), each running down the rows
//! of a span; the `Q` feature estimators land in slots `0..Q`, laid out as the column-major
//! block `Psi~` the `A_dec` product reads directly.

use std::collections::HashMap;

use super::estimator::{AtomEstimator, CoordinateNoise};
use crate::dictionary::{Atom, Bump, Dictionary, Term, Wave};
use crate::error::{KoopError, Result};
use crate::features::FeatureMap;
use crate::noise::NoiseModel;

/// Where an operation writes: a persistent slot (read by later operations or by `A_dec`), or
/// the scratch column (a Gram term nothing else reads, summed right away).
#[derive(Clone, Copy, Debug, PartialEq)]
enum Out {
    Slot(usize),
    Scratch,
}

#[derive(Clone, Debug, PartialEq)]
enum Kind {
    Ones,
    /// `Re` / `Im` of `exp(i k v_c) (re + i im)(v_c)` (coefficients in increasing powers).
    Factor {
        coord: usize,
        k: u32,
        imag: bool,
        re: Vec<f64>,
        im: Vec<f64>,
    },
    /// `scale * exp(-sum_e b_e (v_{c_e} - center_e)^2)`.
    Bump {
        entries: Vec<(usize, f64, f64)>,
        scale: f64,
    },
    /// Product of two slots.
    Mul(usize, usize),
    /// `scale` times a slot.
    Scale(usize, f64),
}

#[derive(Clone, Debug, PartialEq)]
struct Op {
    kind: Kind,
    out: Out,
    /// The Gram term this column is, if any.
    gram: Option<usize>,
}

/// The compiled plan for one dictionary and noise model.
#[derive(Clone, Debug)]
pub(crate) struct Plan {
    pub q: usize,
    pub nz: usize,
    /// Per coordinate of `z`, the noise mean subtracted before evaluation (0 if noise-free).
    pub shifts: Vec<f64>,
    /// Per coordinate the highest wave frequency (0: none) and its first wave column.
    kmax: Vec<u32>,
    wave_col: Vec<usize>,
    n_wave_cols: usize,
    ops: Vec<Op>,
    pub n_slots: usize,
    pub n_gram: usize,
    /// For each pair `i <= j`, in row-major upper-triangle order, the Gram terms (index,
    /// coefficient) whose sum is the estimator of `Psi_i Psi_j`.
    pub gather: Vec<Vec<(u32, f64)>>,
    /// Families of Gaussian-bump features whose Gram block is one GEMM (see [`BumpFamily`]).
    families: Vec<BumpFamily>,
}

/// Features that are all `coef * exp(-sum_c a_c (z_c - center_c)^2)` over the same coordinates
/// with the same widths `a_c` (the centers of one Gaussian RBF dictionary). For two of them, with
/// `d = c_i - c_j` and `m = (c_i + c_j) / 2`, per coordinate
/// `psi_i psi_j = exp(-(a/2) d^2) exp(-2a (x - m)^2)`, whose estimator under `N(0, s^2)` noise is
/// `exp(-(a/2) d^2) exp(-b (v - m)^2) / sqrt(r)` with `r = 1 - 4 a s^2`, `b = 2a / r` (`r = 1`,
/// `b = 2a` on a noise-free coordinate). Completing the square,
/// `(v - m)^2 = ((v - c_i)^2 + (v - c_j)^2) / 2 - d^2 / 4`, so
/// `exp(-b (v - m)^2) = Phi_i(v) Phi_j(v) exp(b d^2 / 4)` with `Phi_i(v) = exp(-(b/2) (v - c_i)^2)`:
/// the estimator of the product is `C_ij Phi_i Phi_j`, with the pair's constant
/// `ln C_ij = sum_c (b_c / 4 - a_c / 2) d_c^2 - sum_c ln sqrt(r_c)` (`>= 0` in the exponent:
/// `b/4 >= a/2`). So the family's Gram block is `C .* (Phi^T Phi)`: one exponential per feature and
/// row, then a GEMM, instead of one exponential per pair and row.
///
/// Numerics: `Phi_i Phi_j = exp(-b (v - m)^2 - b d^2 / 4)` underflows where the true term
/// `exp(-b (v - m)^2)` does not, once `b d^2 / 4` nears 708 (distant centers, or `r` small).
/// Pairs with `sum_c b_c d_c^2 / 4 <= SAFE_EXPONENT` keep every term above `exp(-(708 -
/// SAFE_EXPONENT))` times the pair's peak exact; the others are evaluated directly, pair by pair,
/// as every other Gram term.
#[derive(Clone, Debug)]
struct BumpFamily {
    /// The coordinates of `z` the bumps act on, and `b_c / 2` on each.
    coords: Vec<usize>,
    half_b: Vec<f64>,
    /// The features' widths `a_c`, and `sum_c ln(1 / sqrt(r_c))`.
    a: Vec<f64>,
    ln_scale: f64,
    /// Per feature of the family (in feature order), its center on `coords` (row-major).
    centers: Vec<f64>,
    /// Features in the family.
    len: usize,
    /// Index of the first of the family's `len (len + 1) / 2` Gram terms: the sums
    /// `sum_t Phi_ti Phi_tj` for `i <= j`, row-major over the upper triangle.
    offset: usize,
}

/// See [`BumpFamily`]: above this `sum_c b_c d_c^2 / 4` a pair is evaluated directly.
const SAFE_EXPONENT: f64 = 300.0;

/// Position of `(i, j)`, `i <= j`, in the row-major upper triangle of an `n x n` matrix.
fn packed(i: usize, j: usize, n: usize) -> usize {
    i * (2 * n - i + 1) / 2 + (j - i)
}

/// Upper bound on the per-task column memory of a plan (slots x rows x 8 bytes): a dictionary
/// with very many features (e.g. thousands of RBF centers) must say so rather than exhaust memory.
pub const MAX_PLAN_BYTES: usize = 256 << 20;

fn bits(v: f64) -> u64 {
    if v == 0.0 {
        0
    } else {
        v.to_bits()
    }
}

type FactorKey = (usize, u32, bool, Vec<(u64, u64)>);
type BumpKey = (Vec<(usize, u64, u64)>, u64);

#[derive(Default)]
struct Builder {
    kinds: Vec<Kind>,
    factor_ids: HashMap<FactorKey, usize>,
    bump_ids: HashMap<BumpKey, usize>,
    mul_ids: HashMap<(usize, usize), usize>,
    ones: Option<usize>,
}

impl Builder {
    fn push(&mut self, k: Kind) -> usize {
        self.kinds.push(k);
        self.kinds.len() - 1
    }

    fn factor(&mut self, coord: usize, e: &AtomEstimator) -> usize {
        let key = (
            coord,
            e.k,
            e.imag,
            e.coefs.iter().map(|c| (bits(c.re), bits(c.im))).collect(),
        );
        if let Some(&id) = self.factor_ids.get(&key) {
            return id;
        }
        let id = self.push(Kind::Factor {
            coord,
            k: e.k,
            imag: e.imag,
            re: e.coefs.iter().map(|c| c.re).collect(),
            im: e.coefs.iter().map(|c| c.im).collect(),
        });
        self.factor_ids.insert(key, id);
        id
    }

    fn bump(&mut self, entries: Vec<(usize, f64, f64)>, scale: f64) -> usize {
        let key = (
            entries
                .iter()
                .map(|&(c, b, m)| (c, bits(b), bits(m)))
                .collect(),
            bits(scale),
        );
        if let Some(&id) = self.bump_ids.get(&key) {
            return id;
        }
        let id = self.push(Kind::Bump { entries, scale });
        self.bump_ids.insert(key, id);
        id
    }

    fn mul(&mut self, a: usize, b: usize) -> usize {
        if let Some(&id) = self.mul_ids.get(&(a, b)) {
            return id;
        }
        let id = self.push(Kind::Mul(a, b));
        self.mul_ids.insert((a, b), id);
        id
    }

    fn ones(&mut self) -> usize {
        match self.ones {
            Some(id) => id,
            None => {
                let id = self.push(Kind::Ones);
                self.ones = Some(id);
                id
            }
        }
    }

    /// The entity whose column is the estimator of the product of `t`'s atoms (its coefficient
    /// excluded); `context` names what needs it, for the error message.
    fn term(
        &mut self,
        t: &Term,
        coords: &[CoordinateNoise],
        context: &dyn Fn() -> String,
    ) -> Result<usize> {
        let mut ids = Vec::with_capacity(t.factors.len() + 1);
        let mut bump = Vec::new();
        let mut scale = 1.0;
        for (c, atom) in &t.factors {
            let e = coords[*c]
                .estimator(*c, atom)
                .map_err(|r| KoopError::Unsupported(format!("{r} (needed by {})", context())))?;
            if !e.is_unit_polynomial() {
                ids.push(self.factor(*c, &e));
            }
            if let Some(b) = e.bump {
                bump.push((*c, b.b, b.center));
                scale *= b.scale;
            }
        }
        if !bump.is_empty() {
            ids.push(self.bump(bump, scale));
        }
        Ok(match ids.split_first() {
            None => self.ones(),
            Some((&first, rest)) => rest.iter().fold(first, |acc, &f| self.mul(acc, f)),
        })
    }
}

/// How many leading coordinates of `z` the noise covers: `nx` (states) or `nx + nu`.
pub(crate) fn noisy_coordinates(noise: &NoiseModel, nx: usize, nu: usize) -> Result<usize> {
    let n = noise.nx();
    if n != nx && n != nx + nu {
        return Err(KoopError::Shape(format!(
            "the noise model has {n} entries; it needs nx = {nx} (noise on the states) or \
             nx + nu = {} (states and inputs)",
            nx + nu
        )));
    }
    noise.validate(n)?;
    Ok(n)
}

impl Plan {
    /// Compiles the estimators for `fm` (a built-in dictionary on `z = [x, u]`, `nx + nu`
    /// coordinates) under `noise` on the leading `noise.nx()` coordinates. `Unsupported` when some
    /// needed estimator does not exist, naming the feature (or Gram product), the coordinate and
    /// the condition.
    pub fn new(fm: &dyn FeatureMap, noise: &NoiseModel, nx: usize, nu: usize) -> Result<Plan> {
        let dict = fm.dictionary().ok_or_else(|| {
            KoopError::Unsupported(
                "the features are user-defined (precomputed values), so their structure is unknown \
                 and no unbiased estimator can be formed; use a built-in dictionary"
                    .into(),
            )
        })?;
        let nz = nx + nu;
        if Dictionary::dim_z(dict) != nz {
            return Err(KoopError::Shape(format!(
                "the dictionary takes z of length {}, but nx + nu = {nx} + {nu} = {nz}",
                Dictionary::dim_z(dict)
            )));
        }
        let n_noisy = noisy_coordinates(noise, nx, nu)?;
        let coords: Vec<CoordinateNoise> = (0..nz)
            .map(|c| {
                if c < n_noisy {
                    noise.marginal(c).map(|m| CoordinateNoise::of(&m))
                } else {
                    Ok(CoordinateNoise::noise_free())
                }
            })
            .collect::<Result<_>>()?;
        let feats = dict.separable()?;
        let q = feats.len();
        if q != Dictionary::n_features(dict) {
            return Err(KoopError::Numerical(format!(
                "the dictionary describes {q} separable features but has {}",
                Dictionary::n_features(dict)
            )));
        }

        let mut b = Builder::default();
        // Feature estimators (for A_dec).
        let mut feature_ids = Vec::with_capacity(q);
        for (f, t) in feats.iter().enumerate() {
            feature_ids.push(b.term(t, &coords, &|| format!("feature {f}"))?);
        }
        // Gaussian-bump families (factorized Gram blocks) and their pair constants.
        let (mut families, member) = bump_families(&feats, &coords)?;
        let mut deferred: Vec<(usize, usize, usize, usize, f64)> = Vec::new();
        // Gram terms: the distinct terms of every product Psi_i Psi_j, i <= j.
        let mut gram_index: HashMap<usize, u32> = HashMap::new();
        let mut gram_ids: Vec<usize> = Vec::new();
        let mut gather = Vec::with_capacity(q * (q + 1) / 2);
        for i in 0..q {
            for j in i..q {
                if let (Some((f, fi)), Some((g, fj))) = (member[i], member[j]) {
                    if f == g {
                        if let Some(ln_c) = families[f].pair_log_constant(fi, fj) {
                            let c = feats[i].coef * feats[j].coef * ln_c.exp();
                            deferred.push((gather.len(), f, fi, fj, c));
                            gather.push(Vec::new());
                            continue;
                        }
                    }
                }
                let mut list = Vec::new();
                for t in feats[i].times(&feats[j]) {
                    let id = b.term(&t, &coords, &|| {
                        format!("the Gram product of features {i} and {j}")
                    })?;
                    let next = gram_ids.len() as u32;
                    let g = *gram_index.entry(id).or_insert(next);
                    if g == next {
                        gram_ids.push(id);
                    }
                    list.push((g, t.coef));
                }
                gather.push(list);
            }
        }

        let mut n_gram = gram_ids.len();
        for fam in families.iter_mut() {
            fam.offset = n_gram;
            n_gram += fam.len * (fam.len + 1) / 2;
        }
        for (at, f, fi, fj, c) in deferred {
            let fam = &families[f];
            gather[at].push(((fam.offset + packed(fi, fj, fam.len)) as u32, c));
        }
        let families: Vec<BumpFamily> = families.into_iter().filter(|f| f.len > 0).collect();

        // Slots: features first (0..Q); an entity read by another operation or shared with a
        // feature keeps a slot; a Gram-only leaf is computed into the scratch column.
        let n_ent = b.kinds.len();
        let mut read = vec![false; n_ent];
        for k in &b.kinds {
            if let Kind::Mul(x, y) = *k {
                read[x] = true;
                read[y] = true;
            }
        }
        let mut slot: Vec<Option<usize>> = vec![None; n_ent];
        let mut extra_ops = Vec::new();
        for (f, (&id, t)) in feature_ids.iter().zip(&feats).enumerate() {
            if slot[id].is_none() && t.coef == 1.0 {
                slot[id] = Some(f);
            } else {
                read[id] = true;
                extra_ops.push((f, id, t.coef));
            }
        }
        let mut next = q;
        for id in 0..n_ent {
            if slot[id].is_none() && read[id] {
                slot[id] = Some(next);
                next += 1;
            }
        }
        let n_slots = next;
        let mut gram_of = vec![None; n_ent];
        for (g, &id) in gram_ids.iter().enumerate() {
            gram_of[id] = Some(g);
        }
        let mut ops: Vec<Op> = Vec::with_capacity(n_ent + extra_ops.len());
        for (id, kind) in b.kinds.into_iter().enumerate() {
            if slot[id].is_none() && gram_of[id].is_none() {
                continue;
            }
            let kind = match kind {
                Kind::Mul(x, y) => Kind::Mul(slot[x].expect("read"), slot[y].expect("read")),
                k => k,
            };
            ops.push(Op {
                kind,
                out: slot[id].map_or(Out::Scratch, Out::Slot),
                gram: gram_of[id],
            });
        }
        for (f, id, coef) in extra_ops {
            ops.push(Op {
                kind: Kind::Scale(slot[id].expect("read"), coef),
                out: Out::Slot(f),
                gram: None,
            });
        }

        let mut kmax = vec![0u32; nz];
        for op in &ops {
            if let Kind::Factor { coord, k, .. } = op.kind {
                kmax[coord] = kmax[coord].max(k);
            }
        }
        let mut wave_col = vec![0; nz];
        let mut n_wave_cols = 0;
        for c in 0..nz {
            wave_col[c] = n_wave_cols;
            n_wave_cols += 2 * kmax[c] as usize;
        }
        let plan = Plan {
            q,
            nz,
            shifts: coords.iter().map(|c| c.shift).collect(),
            kmax,
            wave_col,
            n_wave_cols,
            ops,
            n_slots,
            n_gram,
            gather,
            families,
        };
        let bytes = plan
            .columns()
            .saturating_mul(crate::data::SPAN_PAIRS + 1)
            .saturating_mul(8);
        if bytes > MAX_PLAN_BYTES {
            return Err(KoopError::ResourceLimit(format!(
                "the deconvolved estimator of this dictionary (Q = {q}) needs {} estimator columns, \
                 {} MB per worker, above the limit of {} MB; use fewer features",
                plan.columns(),
                bytes >> 20,
                MAX_PLAN_BYTES >> 20
            )));
        }
        Ok(plan)
    }

    /// Features of the largest bump family (0: none).
    fn max_family(&self) -> usize {
        self.families.iter().map(|f| f.len).max().unwrap_or(0)
    }

    /// Columns of work space per span row (slots, scratch, waves, `v`, one temporary, the
    /// family's `Phi`).
    fn columns(&self) -> usize {
        self.n_slots + self.n_wave_cols + self.nz + 2 + self.max_family()
    }

    /// Bytes of one [`Workspace`] (for the memory guard of the parallel pass).
    pub fn workspace_bytes(&self) -> usize {
        let ld = crate::data::SPAN_PAIRS + 1;
        let f = self.max_family();
        8 * (ld * self.columns() + f * f)
    }

    pub fn workspace(&self) -> Workspace {
        let ld = crate::data::SPAN_PAIRS + 1;
        let f = self.max_family();
        Workspace {
            ld,
            v: vec![0.0; self.nz * ld],
            waves: vec![0.0; self.n_wave_cols * ld],
            tmp: vec![0.0; ld],
            scratch: vec![0.0; ld],
            slots: vec![0.0; self.n_slots * ld],
            phi: vec![0.0; f * ld],
            phi_gram: faer::Mat::zeros(f, f),
        }
    }

    /// Evaluates every estimator on the `rows` rows whose shifted values `v` the caller wrote
    /// into `ws.v` (column-major), and adds each Gram term's sum over the rows of every segment
    /// `segs[s] = (r0, r1)` to `sums[s][term]`.
    pub fn eval_span(
        &self,
        ws: &mut Workspace,
        rows: usize,
        segs: &[(usize, usize)],
        sums: &mut [&mut [f64]],
    ) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2 (checked just above; std caches the check).
                return unsafe { self.eval_span_avx2(ws, rows, segs, sums) };
            }
        }
        self.eval_span_impl(ws, rows, segs, sums)
    }

    /// The same code on AVX2 lanes (no FMA: results are bitwise those of the portable path).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn eval_span_avx2(
        &self,
        ws: &mut Workspace,
        rows: usize,
        segs: &[(usize, usize)],
        sums: &mut [&mut [f64]],
    ) {
        self.eval_span_impl(ws, rows, segs, sums)
    }

    #[inline(always)]
    fn eval_span_impl(
        &self,
        ws: &mut Workspace,
        rows: usize,
        segs: &[(usize, usize)],
        sums: &mut [&mut [f64]],
    ) {
        let ld = ws.ld;
        for c in 0..self.nz {
            let kmax = self.kmax[c] as usize;
            let v = &ws.v[c * ld..c * ld + rows];
            for k in 1..=kmax {
                let base = (self.wave_col[c] + 2 * (k - 1)) * ld;
                let (cos, sin) = ws.waves[base..base + 2 * ld].split_at_mut(ld);
                let kf = k as f64;
                for r in 0..rows {
                    let (s, co) = (kf * v[r]).sin_cos();
                    cos[r] = co;
                    sin[r] = s;
                }
            }
        }
        for op in &self.ops {
            let (dst, before, after, at) = match op.out {
                Out::Slot(s) => {
                    let (before, rest) = ws.slots.split_at_mut(s * ld);
                    let (d, after) = rest.split_at_mut(ld);
                    (d, &before[..], &after[..], s)
                }
                Out::Scratch => (&mut ws.scratch[..], &ws.slots[..], &[][..], usize::MAX),
            };
            let src = |i: usize| -> &[f64] {
                if i < at {
                    &before[i * ld..i * ld + rows]
                } else {
                    &after[(i - at - 1) * ld..(i - at - 1) * ld + rows]
                }
            };
            let out = &mut dst[..rows];
            match &op.kind {
                Kind::Ones => out.fill(1.0),
                Kind::Factor {
                    coord,
                    k,
                    imag,
                    re,
                    im,
                } => {
                    let v = &ws.v[coord * ld..coord * ld + rows];
                    horner(re, v, out);
                    if *k > 0 {
                        let tmp = &mut ws.tmp[..rows];
                        horner(im, v, tmp);
                        let base = (self.wave_col[*coord] + 2 * (*k as usize - 1)) * ld;
                        let cos = &ws.waves[base..base + rows];
                        let sin = &ws.waves[base + ld..base + ld + rows];
                        if *imag {
                            for r in 0..rows {
                                out[r] = sin[r] * out[r] + cos[r] * tmp[r];
                            }
                        } else {
                            for r in 0..rows {
                                out[r] = cos[r] * out[r] - sin[r] * tmp[r];
                            }
                        }
                    }
                }
                Kind::Bump { entries, scale } => {
                    out.fill(0.0);
                    for &(c, b, m) in entries {
                        let v = &ws.v[c * ld..c * ld + rows];
                        for r in 0..rows {
                            let d = v[r] - m;
                            out[r] -= b * d * d;
                        }
                    }
                    // The core's block exponential (libm's scalar `exp` was a tenth of a
                    // deconvolved Gaussian-RBF fit).
                    crate::vmath::exp_in_place(out);
                    for o in out.iter_mut() {
                        *o *= scale;
                    }
                }
                Kind::Mul(a, b) => {
                    let (x, y) = (src(*a), src(*b));
                    if let Some(g) = op.gram {
                        // Product and Gram sums in one pass; a Gram-only leaf is a dot product.
                        let keep = op.out != Out::Scratch;
                        let mut r = 0;
                        for (seg, sum) in segs.iter().zip(sums.iter_mut()) {
                            let (r0, r1) = *seg;
                            sum[g] += if keep {
                                mul_sum(&x[r0..r1], &y[r0..r1], &mut out[r0..r1])
                            } else {
                                dot(&x[r0..r1], &y[r0..r1])
                            };
                            r = r1;
                        }
                        if keep {
                            for i in r..rows {
                                out[i] = x[i] * y[i];
                            }
                        }
                        continue;
                    }
                    for r in 0..rows {
                        out[r] = x[r] * y[r];
                    }
                }
                Kind::Scale(a, s) => {
                    let x = src(*a);
                    for r in 0..rows {
                        out[r] = s * x[r];
                    }
                }
            }
            if let Some(g) = op.gram {
                for (seg, sum) in segs.iter().zip(sums.iter_mut()) {
                    sum[g] += column_sum(&out[seg.0..seg.1]);
                }
            }
        }
        for fam in &self.families {
            let (n, nc) = (fam.len, fam.coords.len());
            for (k, center) in fam.centers.chunks_exact(nc).enumerate() {
                let col = &mut ws.phi[k * ld..k * ld + rows];
                col.fill(0.0);
                for ((&c, &hb), &m) in fam.coords.iter().zip(&fam.half_b).zip(center) {
                    let v = &ws.v[c * ld..c * ld + rows];
                    for (o, &x) in col.iter_mut().zip(v) {
                        let d = x - m;
                        *o -= hb * d * d;
                    }
                }
                crate::vmath::exp_in_place(col);
            }
            let phi = faer::MatRef::from_column_major_slice_with_stride(&ws.phi, rows, n, ld);
            for (&(r0, r1), sum) in segs.iter().zip(sums.iter_mut()) {
                let x = phi.subrows(r0, r1 - r0);
                let mut g = ws.phi_gram.as_mut().submatrix_mut(0, 0, n, n);
                crate::edmd::set_gram_lower(g.as_mut(), x);
                // Column i of the lower triangle (rows i..n) is row i of the packed upper one.
                for i in 0..n {
                    let at = fam.offset + packed(i, i, n);
                    let dst = &mut sum[at..at + n - i];
                    let col = g.as_ref().col(i);
                    for (t, d) in dst.iter_mut().enumerate() {
                        *d += col[i + t];
                    }
                }
            }
        }
    }

    /// `G[i, j] = sum_t coef_t s[t]` over the Gram terms of `Psi_i Psi_j`, times `scale`.
    pub fn gather_gram(&self, s: &[f64], scale: f64) -> faer::Mat<f64> {
        let q = self.q;
        let mut g = faer::Mat::<f64>::zeros(q, q);
        let mut idx = 0;
        for i in 0..q {
            for j in i..q {
                let v: f64 = self.gather[idx]
                    .iter()
                    .map(|&(t, c)| c * s[t as usize])
                    .sum();
                g[(i, j)] = v * scale;
                g[(j, i)] = v * scale;
                idx += 1;
            }
        }
        g
    }
}

/// `out = sum_j c_j v^j` down the rows (Horner, eight rows at a time in registers).
#[inline(always)]
fn horner(c: &[f64], v: &[f64], out: &mut [f64]) {
    let last = c.len() - 1;
    let n = out.len().min(v.len());
    let (oc, orest) = out[..n].as_chunks_mut::<8>();
    let (vc, vrest) = v[..n].as_chunks::<8>();
    for (o, x) in oc.iter_mut().zip(vc) {
        let mut a = [c[last]; 8];
        for &cj in c[..last].iter().rev() {
            for l in 0..8 {
                a[l] = a[l] * x[l] + cj;
            }
        }
        *o = a;
    }
    for (o, &x) in orest.iter_mut().zip(vrest) {
        let mut a = c[last];
        for &cj in c[..last].iter().rev() {
            a = a * x + cj;
        }
        *o = a;
    }
}

/// `out = x * y` elementwise, returning `sum(out)` (eight lanes in a fixed order).
#[inline(always)]
fn mul_sum(x: &[f64], y: &[f64], out: &mut [f64]) -> f64 {
    let n = out.len().min(x.len()).min(y.len());
    let mut acc = [0.0f64; 8];
    let (oc, orest) = out[..n].as_chunks_mut::<8>();
    let (xc, xrest) = x[..n].as_chunks::<8>();
    let (yc, yrest) = y[..n].as_chunks::<8>();
    for ((o, a), b) in oc.iter_mut().zip(xc).zip(yc) {
        for l in 0..8 {
            o[l] = a[l] * b[l];
            acc[l] += o[l];
        }
    }
    let mut tail = 0.0;
    for ((o, a), b) in orest.iter_mut().zip(xrest).zip(yrest) {
        *o = a * b;
        tail += *o;
    }
    lanes(&acc) + tail
}

/// `sum(x * y)` (eight lanes in a fixed order).
#[inline(always)]
fn dot(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len().min(y.len());
    let mut acc = [0.0f64; 8];
    let (xc, xrest) = x[..n].as_chunks::<8>();
    let (yc, yrest) = y[..n].as_chunks::<8>();
    for (a, b) in xc.iter().zip(yc) {
        for l in 0..8 {
            acc[l] += a[l] * b[l];
        }
    }
    let tail: f64 = xrest.iter().zip(yrest).map(|(a, b)| a * b).sum();
    lanes(&acc) + tail
}

#[inline(always)]
fn lanes(acc: &[f64; 8]) -> f64 {
    // The order of a vector reduction: halves, then quarters, then the pair.
    let v = [
        acc[0] + acc[4],
        acc[1] + acc[5],
        acc[2] + acc[6],
        acc[3] + acc[7],
    ];
    (v[0] + v[2]) + (v[1] + v[3])
}

/// Sum in a fixed order with eight independent partial sums (vectorizable, and the same for any
/// thread count).
#[inline(always)]
pub(crate) fn column_sum(x: &[f64]) -> f64 {
    let mut acc = [0.0f64; 8];
    let (xc, rest) = x.as_chunks::<8>();
    for ch in xc {
        for l in 0..8 {
            acc[l] += ch[l];
        }
    }
    let tail: f64 = rest.iter().sum();
    lanes(&acc) + tail
}

/// Per-task buffers of a plan's evaluation (column-major, leading dimension `ld`).
pub(crate) struct Workspace {
    pub ld: usize,
    pub v: Vec<f64>,
    waves: Vec<f64>,
    tmp: Vec<f64>,
    scratch: Vec<f64>,
    pub slots: Vec<f64>,
    /// The bump family's `Phi` (rows x family, column-major) and its Gram block.
    phi: Vec<f64>,
    phi_gram: faer::Mat<f64>,
}

impl BumpFamily {
    /// `ln C_ij` of features `i`, `j` of the family, or `None` when the pair must be evaluated
    /// directly (see [`SAFE_EXPONENT`]).
    fn pair_log_constant(&self, i: usize, j: usize) -> Option<f64> {
        let nc = self.coords.len();
        let (ci, cj) = (
            &self.centers[i * nc..(i + 1) * nc],
            &self.centers[j * nc..(j + 1) * nc],
        );
        let (mut loss, mut ln_c) = (0.0, self.ln_scale);
        for e in 0..nc {
            let d = ci[e] - cj[e];
            let d2 = d * d;
            loss += 0.5 * self.half_b[e] * d2;
            ln_c += (0.5 * self.half_b[e] - 0.5 * self.a[e]) * d2;
        }
        (loss <= SAFE_EXPONENT).then_some(ln_c)
    }
}

/// The bump families of `feats` (groups of at least two features that are pure Gaussian bumps on
/// the same coordinates with the same widths), and per feature its (family, index within it).
/// Fails with `Unsupported` where the Gram products of a family have no estimator.
#[allow(clippy::type_complexity)]
fn bump_families(
    feats: &[Term],
    coords: &[CoordinateNoise],
) -> Result<(Vec<BumpFamily>, Vec<Option<(usize, usize)>>)> {
    let key = |t: &Term| -> Option<Vec<(usize, u64)>> {
        if t.factors.is_empty() || t.coef == 0.0 {
            return None;
        }
        t.factors
            .iter()
            .map(|(c, a)| match a.bump {
                Some(b) if a.power == 0 && a.wave == Wave::One => Some((*c, bits(b.a))),
                _ => None,
            })
            .collect()
    };
    let mut groups: Vec<(Vec<(usize, u64)>, Vec<usize>)> = Vec::new();
    let mut index: HashMap<Vec<(usize, u64)>, usize> = HashMap::new();
    for (f, t) in feats.iter().enumerate() {
        if let Some(k) = key(t) {
            let g = *index.entry(k.clone()).or_insert_with(|| {
                groups.push((k, Vec::new()));
                groups.len() - 1
            });
            groups[g].1.push(f);
        }
    }
    let mut families = Vec::new();
    let mut member = vec![None; feats.len()];
    for (_, fs) in groups.into_iter().filter(|g| g.1.len() >= 2) {
        let first = &feats[fs[0]];
        let mut fam = BumpFamily {
            coords: Vec::new(),
            half_b: Vec::new(),
            a: Vec::new(),
            ln_scale: 0.0,
            centers: Vec::with_capacity(fs.len() * first.factors.len()),
            len: fs.len(),
            offset: 0,
        };
        for (c, atom) in &first.factors {
            let a = atom.bump.expect("a bump family").a;
            // The estimator of the Gram product's bump (width 2a), the same for every pair.
            let product = Atom {
                power: 0,
                wave: Wave::One,
                bump: Some(Bump {
                    a: 2.0 * a,
                    center: 0.0,
                }),
            };
            let e = coords[*c].estimator(*c, &product).map_err(|r| {
                KoopError::Unsupported(format!(
                    "{r} (needed by the Gram product of features {} and {})",
                    fs[0], fs[1]
                ))
            })?;
            let b = e.bump.expect("a bump estimator");
            fam.coords.push(*c);
            fam.half_b.push(0.5 * b.b);
            fam.a.push(a);
            fam.ln_scale += b.scale.ln();
        }
        for (k, &f) in fs.iter().enumerate() {
            fam.centers.extend(
                feats[f]
                    .factors
                    .iter()
                    .map(|(_, a)| a.bump.expect("a bump family").center),
            );
            member[f] = Some((families.len(), k));
        }
        families.push(fam);
    }
    Ok((families, member))
}
