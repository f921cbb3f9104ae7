//! The deconvolved (corrected-score) EDMDc of method.md, last section: unbiased estimates of the
//! clean `G` and `A` from noisy data and the noise's known law, so that `K_dec = pinv(G_dec) A_dec`
//! is consistent and `K_noisy - K_dec` estimates the whole noise-induced error.
//!
//! - `G_dec[i, j]` = mean over the X-role snapshots of the unbiased estimator of the PRODUCT
//!   feature `Psi_i Psi_j` (never the product of two estimators, which is biased).
//! - `A_dec = (1/M) sum_m Psi~(w_m)^T Psi~(w_m+1)`: noise independent in time makes the product of
//!   two snapshots' estimators unbiased. Pairs never cross trajectories, as in the plain fit.
//! - `K_dec = pinv(G_dec) A_dec` with the fit's regularization, after dropping the non-positive
//!   eigenvalues of `G_dec` (unbiased, so indefinite at small `M` or large noise).
//!
//! Assumptions: additive noise on the leading `noise.nx()` coordinates of `z` (`nx`: states, or
//! `nx + nu`: inputs too), independent across snapshots and across coordinates (each coordinate's
//! marginal is used; for sampled noise, dependence between the sample columns is ignored).
//! Per-coordinate estimators: [`estimator`]; the compiled evaluation: `plan`.
//!
//! Spread: a block jackknife over `J` contiguous blocks of pairs. Pair `g` (global index, counting
//! pairs over the trajectories in order) of an accumulation over `M` pairs belongs to block
//! `floor(g J / M)`. The accumulator keeps per-block sums, so the leave-one-block-out fits
//! `K_dec^(-j)` come from (total - block j). Chunks accumulated separately (or in other processes)
//! each split their own pairs into `J` blocks, and merging adds block `j` to block `j`: block `j`
//! of the merged accumulator is the union of the `j`-th sub-range of every chunk. `K_dec` does not
//! depend on the chunking; the jackknife members do (slightly).

pub mod estimator;
mod plan;

use std::sync::Arc;

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};

pub use estimator::{AtomEstimator, BumpEstimator, CoordinateNoise, MIN_ATTENUATION};
pub use plan::MAX_PLAN_BYTES;

use crate::data::Data;
use crate::dictionary::AnyDictionary;
use crate::edmd::select_columns;
use crate::error::{KoopError, Result};
use crate::features::FeatureMap;
use crate::guard;
use crate::linalg::{GramInverse, Regularization};
use crate::noise::NoiseModel;
use crate::schedule::map_tasks;
use plan::Plan;

/// The deconvolved fit.
#[derive(Clone, Debug)]
pub struct DeconvolvedFit {
    /// `K_dec = pinv(G_dec+) A_dec` (Q x Q), `G_dec+` the positive part of `G_dec`.
    pub k: Mat<f64>,
    /// `G_dec` (Q x Q, symmetric, possibly indefinite).
    pub g: Mat<f64>,
    /// `A_dec` (Q x Q).
    pub a: Mat<f64>,
    /// The inverse used for `K_dec` (of the positive part of `G_dec`).
    pub inverse: GramInverse,
    pub n_pairs: usize,
    /// Number of non-positive eigenvalues of `G_dec` that were dropped (0 when it is PSD; values
    /// within rounding of zero count too).
    pub n_dropped: usize,
    /// The leave-one-block-out fits `K_dec^(-j)`, `j = 0..J` (empty when `J = 1`).
    pub jackknife: Vec<Mat<f64>>,
    /// Pairs in each jackknife blocks (len `J`; blocks that received no pair are left out).
    pub block_pairs: Vec<usize>,
    /// The fingerprint of the dictionary, the noise model and `(nx, nu)` of the fit, so that a
    /// sensitivity built from it can check that it describes the model's setting.
    pub identity: u64,
    /// The sum of `z` over the X-role snapshots of the pairs (nz), so that a sensitivity can
    /// check that the fit saw the model's training data.
    pub z_sum: Vec<f64>,
}

impl DeconvolvedFit {
    /// A fit from its saved parts (unpickling): the inverse of the positive part of `G_dec` and
    /// the dropped count are recomputed under `reg`.
    #[allow(clippy::too_many_arguments)]
    pub fn from_parts(
        k: Mat<f64>,
        g: Mat<f64>,
        a: Mat<f64>,
        jackknife: Vec<Mat<f64>>,
        block_pairs: Vec<usize>,
        reg: Regularization,
        identity: u64,
        z_sum: Vec<f64>,
    ) -> Result<Self> {
        let q = k.nrows();
        let square = |m: &Mat<f64>| m.nrows() == q && m.ncols() == q;
        if !(square(&k) && square(&g) && square(&a) && jackknife.iter().all(square)) {
            return Err(KoopError::Shape(format!(
                "K, G, A and the jackknife operators must all be ({q}, {q})"
            )));
        }
        if !jackknife.is_empty() && jackknife.len() != block_pairs.len() {
            return Err(KoopError::Shape(format!(
                "{} jackknife operators for {} blocks",
                jackknife.len(),
                block_pairs.len()
            )));
        }
        let (inverse, n_dropped) = GramInverse::of_positive_part(g.as_ref(), reg)?;
        Ok(DeconvolvedFit {
            k,
            g,
            a,
            inverse,
            n_pairs: block_pairs.iter().sum(),
            n_dropped,
            jackknife,
            block_pairs,
            identity,
            z_sum,
        })
    }

    /// A caution about the fit, if any: `G_dec` was indefinite (non-positive eigenvalues dropped
    /// from its inverse), which happens when the noise is large against the spread of the data or
    /// the pairs are too few; `K_dec` and its band are then unreliable.
    pub fn note(&self) -> Option<String> {
        (self.n_dropped > 0).then(|| {
            format!(
                "G_dec is indefinite: {} of its {} eigenvalues are not positive and were dropped \
                 from its inverse; the noise is too large for these data (or the {} pairs too \
                 few), so K_deconvolved and its band are unreliable",
                self.n_dropped,
                self.g.nrows(),
                self.n_pairs
            )
        })
    }

    /// Checks that this fit describes a model's setting: same dictionary, noise model and
    /// `(nx, nu)` (`identity`), and the same training data (the sum of `z` over the X-role
    /// snapshots, `z_sum`, equal up to the rounding of a different summation order).
    pub fn check_matches(&self, identity: u64, z_sum: &[f64]) -> Result<()> {
        if identity != self.identity {
            return Err(KoopError::InvalidArgument(
                "deconvolved: the deconvolved fit was made with another dictionary, noise model \
                 or (nx, nu) than this model and noise; fit it with the model's dictionary and \
                 the same noise"
                    .into(),
            ));
        }
        let scale: f64 = z_sum.iter().map(|v| v.abs()).sum::<f64>().max(1.0);
        let same = z_sum.len() == self.z_sum.len()
            && z_sum
                .iter()
                .zip(&self.z_sum)
                .all(|(a, b)| (a - b).abs() <= 1e-9 * scale);
        if !same {
            return Err(KoopError::InvalidArgument(
                "deconvolved: the deconvolved fit was made on other training data than the \
                 model (the sums of the snapshots differ); fit both on the same data"
                    .into(),
            ));
        }
        Ok(())
    }

    /// The jackknife members as ensemble columns of the online estimator:
    /// `D_j = sqrt(J - 1) (K_dec^(-j) - mean_j K_dec^(-j)) B` (Q x nz each, `B` the columns of
    /// `selection`), so that the root mean square over members of `Psi D_j` is the jackknife
    /// standard deviation `sqrt((J - 1) / J sum_j (p_j - mean p)^2)` of `p_j = Psi K_dec^(-j) B`.
    pub fn jackknife_ensemble(&self, selection: &[usize]) -> Vec<Mat<f64>> {
        let n = self.jackknife.len();
        if n == 0 {
            return Vec::new();
        }
        let q = self.k.nrows();
        let mut mean = Mat::<f64>::zeros(q, q);
        for k in &self.jackknife {
            mean += k;
        }
        mean *= faer::Scale(1.0 / n as f64);
        let s = ((n - 1) as f64).sqrt();
        self.jackknife
            .iter()
            .map(|k| select_columns((k - &mean).as_ref(), selection) * faer::Scale(s))
            .collect()
    }
}

/// The sums of one jackknife blocks: pairs, the Gram-term sums (the gather of which, divided by
/// the pairs, is `G_dec`), and `sum_m Psi~(w_m)^T Psi~(w_m+1)`.
#[derive(Clone, Debug)]
struct BlockSums {
    n_pairs: usize,
    gram_terms: Vec<f64>,
    a_sum: Mat<f64>,
}

impl BlockSums {
    fn new(n_gram: usize, q: usize) -> Self {
        BlockSums {
            n_pairs: 0,
            gram_terms: vec![0.0; n_gram],
            a_sum: Mat::zeros(q, q),
        }
    }

    /// Like `new`, allocated fallibly (the accumulator's blocks: a failure is a `ResourceLimit`).
    fn try_new(n_gram: usize, q: usize) -> Result<Self> {
        let what = "the deconvolved accumulator's block sums";
        Ok(BlockSums {
            n_pairs: 0,
            gram_terms: guard::try_vec(n_gram, 0.0, what)?,
            a_sum: guard::try_zeros(q, q, what)?,
        })
    }

    fn add(&mut self, o: &BlockSums) {
        self.n_pairs += o.n_pairs;
        for (a, b) in self.gram_terms.iter_mut().zip(&o.gram_terms) {
            *a += b;
        }
        self.a_sum += &o.a_sum;
    }
}

/// Mergeable sums of the deconvolved fit, per jackknife blocks, with what they are sums of (the
/// dictionary, the noise model, `nx`, `nu`).
#[derive(Clone, Debug)]
pub struct DeconvolvedAccumulator {
    plan: Arc<Plan>,
    dictionary: Arc<AnyDictionary>,
    noise: Arc<NoiseModel>,
    nx: usize,
    nu: usize,
    fingerprint: u64,
    blocks: Vec<BlockSums>,
    /// The sum of `z` over the X-role snapshots of the accumulated pairs (nz).
    z_sum: Vec<f64>,
}

/// Version tag of [`DeconvolvedAccumulator::state`] (2: with the sum of the snapshots).
const STATE_VERSION: f64 = 2.0;
const STATE_HEADER: usize = 8;

/// A fingerprint of the dictionary, the noise model and the layout that is the same in every
/// process (for merging accumulators built elsewhere, and for checking a fit against a model).
pub fn fingerprint(fm: &dyn FeatureMap, noise: &NoiseModel, nx: usize, nu: usize) -> u64 {
    use crate::identity::{combine, dictionary_fingerprint, noise_fingerprint};
    let dict = fm.dictionary().map_or(0, dictionary_fingerprint);
    combine(&[dict, noise_fingerprint(noise), nx as u64, nu as u64])
}

/// Checks cheaply (no data pass) whether the deconvolved estimator exists for this dictionary and
/// noise model on `z = [x, u]` (`nx` states, `nu` inputs); `Unsupported` says which feature (or
/// Gram product), which coordinate and which condition fails.
pub fn check_support(fm: &dyn FeatureMap, noise: &NoiseModel, nx: usize, nu: usize) -> Result<()> {
    Plan::new(fm, noise, nx, nu).map(|_| ())
}

/// Fits the deconvolved EDMDc on noisy `data` in one streaming pass, with a block jackknife over
/// `n_blocks` blocks (`n_blocks = 1`: no jackknife; at most one block per pair).
pub fn deconvolved_fit(
    fm: &dyn FeatureMap,
    data: &Data,
    noise: &NoiseModel,
    reg: Regularization,
    n_blocks: usize,
) -> Result<DeconvolvedFit> {
    reg.validate()?;
    check_n_blocks(n_blocks)?;
    // A block needs at least one pair: with fewer pairs than blocks, one block per pair.
    let n_blocks = n_blocks.min(data.n_pairs()).max(1);
    let mut acc = DeconvolvedAccumulator::new(fm, noise, data.nx, data.nu, n_blocks)?;
    acc.accumulate(data)?;
    acc.fit(reg)
}

/// The one rule of `n_blocks`: at least 1 (1 means no jackknife); a fit uses at most one block
/// per pair, and blocks that receive no pair are left out of the jackknife.
pub fn check_n_blocks(n_blocks: usize) -> Result<()> {
    if n_blocks == 0 {
        return Err(KoopError::InvalidArgument(
            "n_blocks must be >= 1 (1 means no jackknife), got 0".into(),
        ));
    }
    Ok(())
}

/// Refuses (`ResourceLimit`) an accumulator whose block sums would not fit the memory limit,
/// before anything is built: `J` blocks of `n_gram + Q^2` sums, as many again for the per-task
/// block sums of a pass (a task may touch every block when blocks are short), the fit's `J`
/// leave-one-block-out operators and the dense algebra of one solve (about 8 `Q x Q`).
/// `n_gram = 0` (not yet known) gives a lower bound.
fn check_accumulator_memory(q: usize, n_gram: usize, n_blocks: usize) -> Result<()> {
    let terms = if n_gram == 0 {
        "Q x Q".to_string()
    } else {
        format!("{n_gram} Gram-term and Q x Q")
    };
    guard::check(
        "the deconvolved fit",
        guard::total(&[
            guard::f64_bytes(&[2, n_blocks, n_gram.saturating_add(guard::elements(&[q, q]))]),
            guard::f64_bytes(&[n_blocks, q, q]),
            guard::f64_bytes(&[8, q, q]),
        ]),
        &format!("n_blocks = {n_blocks}, Q = {q}"),
        &format!(
            "{n_blocks} blocks of {terms} sums, twice during a pass, and {n_blocks} jackknife operators"
        ),
    )
}

/// `M` pairs split into `J` blocks: the block of pair `g`, and the first pair of block `j`.
fn block_of(g: usize, j: usize, m: usize) -> usize {
    ((g as u128 * j as u128) / m as u128) as usize
}
fn block_start(blk: usize, j: usize, m: usize) -> usize {
    ((blk as u128 * m as u128).div_ceil(j as u128)) as usize
}

impl DeconvolvedAccumulator {
    /// An empty accumulator for `fm` (a built-in dictionary) on `z = [x, u]` under `noise`, with
    /// `n_blocks >= 1` jackknife blocks. Fails with `Unsupported` where no estimator exists.
    pub fn new(
        fm: &dyn FeatureMap,
        noise: &NoiseModel,
        nx: usize,
        nu: usize,
        n_blocks: usize,
    ) -> Result<Self> {
        check_n_blocks(n_blocks)?;
        // Before compiling the plan (whose Gram gather alone grows like Q^2): the block sums
        // need at least J Q^2 numbers.
        check_accumulator_memory(fm.n_features(), 0, n_blocks)?;
        noise.check_independent()?;
        let plan = Plan::new(fm, noise, nx, nu)?;
        // The plan exists only for built-in dictionaries.
        let dictionary = fm.dictionary().cloned().ok_or_else(|| {
            KoopError::Unsupported("deconvolved fitting needs a built-in dictionary".into())
        })?;
        check_accumulator_memory(plan.q, plan.n_gram, n_blocks)?;
        let blocks = (0..n_blocks)
            .map(|_| BlockSums::try_new(plan.n_gram, plan.q))
            .collect::<Result<_>>()?;
        Ok(DeconvolvedAccumulator {
            plan: Arc::new(plan),
            dictionary: Arc::new(dictionary),
            noise: Arc::new(noise.clone()),
            nx,
            nu,
            fingerprint: fingerprint(fm, noise, nx, nu),
            blocks,
            z_sum: vec![0.0; nx + nu],
        })
    }

    pub fn n_features(&self) -> usize {
        self.plan.q
    }

    /// An empty accumulator of the same dictionary, noise model and blocks (the plan is shared).
    pub fn empty_like(&self) -> Self {
        DeconvolvedAccumulator {
            plan: Arc::clone(&self.plan),
            dictionary: Arc::clone(&self.dictionary),
            noise: Arc::clone(&self.noise),
            nx: self.nx,
            nu: self.nu,
            fingerprint: self.fingerprint,
            blocks: vec![BlockSums::new(self.plan.n_gram, self.plan.q); self.blocks.len()],
            z_sum: vec![0.0; self.nx + self.nu],
        }
    }

    /// The dictionary the sums are of.
    pub fn dictionary(&self) -> &AnyDictionary {
        &self.dictionary
    }

    /// The noise model of the estimators.
    pub fn noise(&self) -> &NoiseModel {
        &self.noise
    }

    /// `(nx, nu)` of the accumulated data.
    pub fn dims(&self) -> (usize, usize) {
        (self.nx, self.nu)
    }

    /// The fitted deconvolved model of the sums and the fit's details; `training` (the chunks'
    /// union), if given, is kept on the model and must hold exactly the accumulated pairs.
    pub fn to_model(
        &self,
        reg: Regularization,
        training: Option<&Data>,
    ) -> Result<(crate::model::FittedModel, DeconvolvedFit)> {
        let (nx, nu) = (self.nx, self.nu);
        if let Some(d) = training {
            if d.n_pairs() != self.n_pairs() || d.nx != nx || d.nu != nu {
                return Err(KoopError::Shape(format!(
                    "the training data hold {} pairs of (nx, nu) = ({}, {}), the accumulator {} of ({nx}, {nu})",
                    d.n_pairs(),
                    d.nx,
                    d.nu,
                    self.n_pairs()
                )));
            }
        }
        let dec = self.fit(reg)?;
        let m = crate::model::FittedModel::from_deconvolution(
            crate::model::Features::Dictionary((*self.dictionary).clone()),
            training,
            nx,
            nu,
            &dec,
        )?;
        Ok((m, dec))
    }

    /// `J`, the number of jackknife blocks.
    pub fn n_blocks(&self) -> usize {
        self.blocks.len()
    }

    /// Pairs accumulated so far.
    pub fn n_pairs(&self) -> usize {
        self.blocks.iter().map(|g| g.n_pairs).sum()
    }

    /// Adds every snapshot pair of `data` (one chunk: its pairs are split into the `J` blocks by
    /// their index within `data`).
    pub fn accumulate(&mut self, data: &Data) -> Result<()> {
        if data.nx != self.nx || data.nu != self.nu {
            return Err(KoopError::Shape(format!(
                "the accumulator is for nx = {}, nu = {}, the data have nx = {}, nu = {}",
                self.nx, self.nu, data.nx, data.nu
            )));
        }
        let plan = &*self.plan;
        let (q, nz, ng, nj) = (plan.q, plan.nz, plan.n_gram, self.blocks.len());
        let m = data.n_pairs();
        let mut offsets = Vec::with_capacity(data.trajectories.len());
        let mut o = 0;
        for t in &data.trajectories {
            offsets.push(o);
            o += t.len.saturating_sub(1);
        }
        struct Task {
            ws: plan::Workspace,
            parts: Vec<(usize, BlockSums)>,
        }
        // One task's workspace and its per-block sums (a task touches one or two blocks).
        let task_bytes = plan.workspace_bytes() + 2 * 8 * (ng + q * q);
        let total = map_tasks(
            data,
            task_bytes,
            || Task {
                ws: plan.workspace(),
                parts: Vec::new(),
            },
            |t, b| {
                let (rows, p, ld) = (b.pairs + 1, b.pairs, t.ws.ld);
                // v = z - noise mean, column by column, straight from the trajectory.
                let tr = &data.trajectories[b.trajectory];
                let (nx, nu) = (data.nx, data.nu);
                for c in 0..nz {
                    let shift = plan.shifts[c];
                    let v = &mut t.ws.v[c * ld..c * ld + rows];
                    let (src, w, i) = if c < nx {
                        (tr.x, nx, c)
                    } else {
                        (tr.u, nu, c - nx)
                    };
                    let src = &src[b.start * w..(b.start + rows) * w];
                    for (x, row) in v.iter_mut().zip(src.chunks_exact(w)) {
                        *x = row[i] - shift;
                    }
                }
                // Segments of the span's pairs with one jackknife blocks each.
                let g0 = offsets[b.trajectory] + b.start;
                let mut segs: Vec<(usize, usize)> = Vec::new();
                let mut r0 = 0;
                while r0 < p {
                    let blk = block_of(g0 + r0, nj, m);
                    let r1 = (block_start(blk + 1, nj, m) - g0).min(p);
                    if t.parts.last().is_none_or(|l| l.0 != blk) {
                        t.parts.push((blk, BlockSums::new(ng, q)));
                    }
                    segs.push((r0, r1));
                    r0 = r1;
                }
                let first = t.parts.len() - segs.len();
                let mut sums: Vec<&mut [f64]> = t.parts[first..]
                    .iter_mut()
                    .map(|(_, s)| &mut s.gram_terms[..])
                    .collect();
                plan.eval_span(&mut t.ws, rows, &segs, &mut sums);
                let psi = MatRef::from_column_major_slice_with_stride(&t.ws.slots, rows, q, ld);
                for (&(r0, r1), (_, part)) in segs.iter().zip(&mut t.parts[first..]) {
                    let x = psi.subrows(r0, r1 - r0);
                    let y = psi.subrows(r0 + 1, r1 - r0);
                    matmul(
                        part.a_sum.as_mut(),
                        Accum::Add,
                        x.transpose(),
                        y,
                        1.0,
                        Par::Seq,
                    );
                    part.n_pairs += r1 - r0;
                }
            },
            |a, b| {
                for (blk, s) in b.parts {
                    match a.parts.last_mut() {
                        Some(l) if l.0 == blk => l.1.add(&s),
                        _ => a.parts.push((blk, s)),
                    }
                }
            },
        );
        if let Some(t) = total {
            for (blk, s) in &t.parts {
                self.blocks[*blk].add(s);
            }
        }
        add_z_sum(data, &mut self.z_sum);
        let bad = self.blocks.iter().any(|g| {
            g.gram_terms.iter().any(|v| !v.is_finite())
                || g.a_sum.col_iter().any(|c| c.iter().any(|v| !v.is_finite()))
        });
        if bad {
            return Err(KoopError::NonFinite(
                "the deconvolved estimators of the features are NaN or infinite on the data: the data or the noise moments are too large for float64"
                    .into(),
            ));
        }
        Ok(())
    }

    fn check_compatible(&self, nx: usize, nu: usize, j: usize, fp: u64) -> Result<()> {
        if nx != self.nx || nu != self.nu {
            return Err(KoopError::InvalidArgument(format!(
                "cannot merge deconvolved accumulators for (nx, nu) = ({}, {}) and ({nx}, {nu})",
                self.nx, self.nu
            )));
        }
        if j != self.blocks.len() {
            return Err(KoopError::InvalidArgument(format!(
                "cannot merge deconvolved accumulators with n_blocks = {} and {j}",
                self.blocks.len()
            )));
        }
        if fp != self.fingerprint {
            return Err(KoopError::InvalidArgument(
                "cannot merge deconvolved accumulators built with different dictionaries or noise \
                 models"
                    .into(),
            ));
        }
        Ok(())
    }

    /// Adds another accumulator's sums, block by block (another chunk of the data set); both must
    /// have the same dictionary, noise model, `nx`, `nu` and number of blocks.
    pub fn merge(&mut self, other: &DeconvolvedAccumulator) -> Result<()> {
        self.check_compatible(other.nx, other.nu, other.blocks.len(), other.fingerprint)?;
        for (a, b) in self.blocks.iter_mut().zip(&other.blocks) {
            a.add(b);
        }
        for (a, b) in self.z_sum.iter_mut().zip(&other.z_sum) {
            *a += b;
        }
        Ok(())
    }

    /// `K_dec`, `G_dec`, `A_dec` and the jackknife members. Blocks that received no pair (a
    /// chunk smaller than the blocks) are left out of the jackknife; with `J >= 2`, at least two
    /// blocks must hold pairs.
    pub fn fit(&self, reg: Regularization) -> Result<DeconvolvedFit> {
        reg.validate()?;
        let (q, ng) = (self.plan.q, self.plan.n_gram);
        let mut total = BlockSums::new(ng, q);
        for g in &self.blocks {
            total.add(g);
        }
        if total.n_pairs == 0 {
            return Err(KoopError::NotEnoughData(
                "no snapshot pair accumulated".into(),
            ));
        }
        let (g, a, inverse, n_dropped, k) = self.solve(&total, reg)?;
        let nj = self.blocks.len();
        let filled: Vec<&BlockSums> = self.blocks.iter().filter(|g| g.n_pairs > 0).collect();
        let mut jackknife = Vec::new();
        if nj >= 2 {
            if filled.len() < 2 {
                return Err(KoopError::NotEnoughData(format!(
                    "all {} pairs fell into one of the n_blocks = {nj} jackknife blocks; the \
                     jackknife needs pairs in at least two (accumulate more data, or use \
                     n_blocks = 1 for no jackknife)",
                    total.n_pairs
                )));
            }
            for blk in &filled {
                let rest = BlockSums {
                    n_pairs: total.n_pairs - blk.n_pairs,
                    gram_terms: total
                        .gram_terms
                        .iter()
                        .zip(&blk.gram_terms)
                        .map(|(t, s)| t - s)
                        .collect(),
                    a_sum: &total.a_sum - &blk.a_sum,
                };
                jackknife.push(self.solve(&rest, reg)?.4);
            }
        }
        Ok(DeconvolvedFit {
            k,
            g,
            a,
            inverse,
            n_pairs: total.n_pairs,
            n_dropped,
            jackknife,
            block_pairs: if nj >= 2 {
                filled.iter().map(|g| g.n_pairs).collect()
            } else {
                vec![total.n_pairs]
            },
            identity: self.fingerprint,
            z_sum: self.z_sum.clone(),
        })
    }

    /// `G`, `A`, the inverse, the dropped count and `K` from one set of sums.
    #[allow(clippy::type_complexity)]
    fn solve(
        &self,
        s: &BlockSums,
        reg: Regularization,
    ) -> Result<(Mat<f64>, Mat<f64>, GramInverse, usize, Mat<f64>)> {
        let inv_n = 1.0 / s.n_pairs as f64;
        let g = self.plan.gather_gram(&s.gram_terms, inv_n);
        let a = &s.a_sum * faer::Scale(inv_n);
        let (inverse, n_dropped) = GramInverse::of_positive_part(g.as_ref(), reg)?;
        let k = inverse.times(a.as_ref(), "K_deconvolved = pinv(G_dec) A_dec")?;
        Ok((g, a, inverse, n_dropped, k))
    }

    /// The sums as a plain vector (for pickling): a header `[version, nx, nu, J, Q, n_terms,
    /// fingerprint high 32 bits, low 32 bits]`, then per block `[n_pairs, n_terms Gram-term sums,
    /// Q x Q A sums column-major]`, then the sum of the snapshots (nz).
    pub fn state(&self) -> Vec<f64> {
        let (q, ng) = (self.plan.q, self.plan.n_gram);
        let mut s = Vec::with_capacity(STATE_HEADER + self.blocks.len() * (1 + ng + q * q));
        s.extend_from_slice(&[
            STATE_VERSION,
            self.nx as f64,
            self.nu as f64,
            self.blocks.len() as f64,
            q as f64,
            ng as f64,
            (self.fingerprint >> 32) as f64,
            (self.fingerprint & 0xffff_ffff) as f64,
        ]);
        for g in &self.blocks {
            s.push(g.n_pairs as f64);
            s.extend_from_slice(&g.gram_terms);
            for j in 0..q {
                s.extend(g.a_sum.col(j).iter().copied());
            }
        }
        s.extend_from_slice(&self.z_sum);
        s
    }

    /// Rebuilds an accumulator from [`state`](Self::state), for the same dictionary and noise
    /// model (checked by fingerprint).
    pub fn from_state(
        fm: &dyn FeatureMap,
        noise: &NoiseModel,
        nx: usize,
        nu: usize,
        state: &[f64],
    ) -> Result<Self> {
        let bad = |m: &str| KoopError::InvalidArgument(format!("invalid accumulator state: {m}"));
        if state.len() < STATE_HEADER || state[0] != STATE_VERSION {
            return Err(bad("missing header or unknown version"));
        }
        let as_count = |v: f64, what: &str| -> Result<usize> {
            if v.is_finite() && v >= 0.0 && v.fract() == 0.0 && v < 9.0e15 {
                Ok(v as usize)
            } else {
                Err(bad(&format!("{what} = {v} is not a count")))
            }
        };
        let j = as_count(state[3], "n_blocks")?;
        let mut acc = DeconvolvedAccumulator::new(fm, noise, nx, nu, j.max(1))?;
        let fp = (as_count(state[6], "fingerprint")? as u64) << 32
            | as_count(state[7], "fingerprint")? as u64;
        acc.check_compatible(as_count(state[1], "nx")?, as_count(state[2], "nu")?, j, fp)?;
        let (q, ng) = (acc.plan.q, acc.plan.n_gram);
        if as_count(state[4], "Q")? != q || as_count(state[5], "n_terms")? != ng {
            return Err(bad(
                "Q or the number of Gram terms differs from this dictionary's",
            ));
        }
        let per = 1 + ng + q * q;
        let nz = nx + nu;
        if state.len() != STATE_HEADER + j * per + nz {
            return Err(bad(&format!(
                "length {} instead of {}",
                state.len(),
                STATE_HEADER + j * per + nz
            )));
        }
        acc.z_sum.copy_from_slice(&state[state.len() - nz..]);
        crate::error::check_finite("accumulator state", state.iter().copied())?;
        for (g, chunk) in acc
            .blocks
            .iter_mut()
            .zip(state[STATE_HEADER..state.len() - nz].chunks_exact(per))
        {
            g.n_pairs = as_count(chunk[0], "n_pairs")?;
            g.gram_terms.copy_from_slice(&chunk[1..1 + ng]);
            g.a_sum = Mat::from_fn(q, q, |r, c| chunk[1 + ng + c * q + r]);
        }
        Ok(acc)
    }
}

/// Adds `z` of every X-role snapshot of `data` (rows `0..T-1` of each trajectory) to `sum` (nz).
pub fn add_z_sum(data: &Data, sum: &mut [f64]) {
    let (nx, nu) = (data.nx, data.nu);
    for t in &data.trajectories {
        for r in 0..t.len.saturating_sub(1) {
            for (c, s) in sum.iter_mut().enumerate() {
                *s += if c < nx {
                    t.x[r * nx + c]
                } else {
                    t.u[r * nu + c - nx]
                };
            }
        }
    }
}
