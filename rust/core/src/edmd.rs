//! EDMD with control: `G` and `A` accumulated over snapshot pairs in one streaming pass, in
//! mergeable partial sums, then `K = pinv(G) A`.

use faer::linalg::matmul::matmul;
use faer::reborrow::ReborrowMut;
use faer::{Accum, Mat, MatRef, Par};

use crate::data::{Data, Span, SPAN_PAIRS};
use crate::dictionary::{AnyDictionary, Dictionary};
use crate::error::{KoopError, Result};
use crate::features::FeatureMap;
use crate::guard;
use crate::identity::AccumulatorIdentity;
use crate::linalg::{GramInverse, Regularization};
use crate::schedule::{tasks_in_flight, try_map_tasks};

/// Unnormalized sums `sum_m psi_m^T psi_m` and `sum_m psi_m^T psi_m+1` over `n_pairs` pairs, of
/// any feature map (the one-shot fit's, and the sums a [`GramAccumulator`] owns).
/// Chunks of a data set accumulate separately and merge to the same sums.
#[derive(Clone, Debug)]
pub struct GramSums {
    pub g_sum: Mat<f64>,
    pub a_sum: Mat<f64>,
    pub n_pairs: usize,
    /// What the sums are sums of (dictionary fingerprint, `Q`, `nx`, `nu`): set by the first
    /// `accumulate`, checked by every later `accumulate` and `merge`, and part of the state that
    /// is pickled. `None` only before any data (or for a state saved without it).
    pub identity: Option<AccumulatorIdentity>,
}

/// Per-task scratch buffers, sized for one span; reused across the spans of a task.
pub(crate) struct Scratch {
    pub z: Vec<f64>,
    pub psi: Vec<f64>,
    pub jac: Vec<f64>,
    pub hess: Vec<f64>,
}

impl Scratch {
    /// Bytes of one `Scratch` (what [`Scratch::new`] allocates).
    pub fn bytes(nz: usize, q: usize, jac: bool, hess: bool) -> usize {
        let rows = SPAN_PAIRS + 1;
        guard::total(&[
            guard::f64_bytes(&[rows, nz]),
            guard::f64_bytes(&[rows, q]),
            if jac {
                guard::f64_bytes(&[rows, q, nz])
            } else {
                0
            },
            if hess {
                guard::f64_bytes(&[rows, q, nz, nz])
            } else {
                0
            },
        ])
    }

    /// [`Scratch::new`], allocated fallibly.
    pub fn try_new(nz: usize, q: usize, jac: bool, hess: bool) -> Result<Self> {
        let rows = SPAN_PAIRS + 1;
        let what = "the per-task feature scratch";
        let n = |on: bool, len: usize| if on { len } else { 0 };
        Ok(Scratch {
            z: guard::try_vec(rows * nz, 0.0, what)?,
            psi: guard::try_vec(rows * q, 0.0, what)?,
            jac: guard::try_vec(n(jac, guard::elements(&[rows, q, nz])), 0.0, what)?,
            hess: guard::try_vec(n(hess, guard::elements(&[rows, q, nz, nz])), 0.0, what)?,
        })
    }

    pub fn new(nz: usize, q: usize, jac: bool, hess: bool) -> Self {
        let rows = SPAN_PAIRS + 1;
        Scratch {
            z: vec![0.0; rows * nz],
            psi: vec![0.0; rows * q],
            jac: if jac {
                vec![0.0; rows * q * nz]
            } else {
                Vec::new()
            },
            hess: if hess {
                vec![0.0; rows * q * nz * nz]
            } else {
                Vec::new()
            },
        }
    }

    /// Evaluates the features of span `b` into the scratch buffers.
    pub fn eval(&mut self, fm: &dyn FeatureMap, data: &Data, b: &Span, jac: bool, hess: bool) {
        data.gather_z(b, &mut self.z);
        let j = if jac { Some(&mut self.jac[..]) } else { None };
        let h = if hess { Some(&mut self.hess[..]) } else { None };
        fm.eval_span(b, &self.z, &mut self.psi, j, h);
    }
}

/// Checks that the feature map fits the data.
pub fn check_features(fm: &dyn FeatureMap, data: &Data) -> Result<()> {
    if fm.dim_z() != data.nz() {
        return Err(KoopError::Shape(format!(
            "the dictionary takes z of length {}, but the data have nx + nu = {} + {} = {}",
            fm.dim_z(),
            data.nx,
            data.nu,
            data.nz()
        )));
    }
    if fm.n_features() == 0 {
        return Err(KoopError::InvalidArgument(
            "the dictionary has no feature".into(),
        ));
    }
    Ok(())
}

/// `dst += sum_i L_i^T R_i` for row-major blocks `L_i` (rows_i x q1) and `R_i` (rows_i x q2), as
/// ONE product of the stacked blocks: small-Q products are far more efficient batched.
/// `buf_l`, `buf_r` are reused scratch.
pub(crate) fn add_stacked_at_b(
    dst: &mut Mat<f64>,
    parts: &[(&[f64], &[f64], usize)],
    q1: usize,
    q2: usize,
    buf_l: &mut Vec<f64>,
    buf_r: &mut Vec<f64>,
) {
    let rows: usize = parts.iter().map(|p| p.2).sum();
    buf_l.clear();
    buf_r.clear();
    for (l, r, n) in parts {
        buf_l.extend_from_slice(&l[..n * q1]);
        buf_r.extend_from_slice(&r[..n * q2]);
    }
    let l = MatRef::from_row_major_slice(&buf_l[..], rows, q1);
    let r = MatRef::from_row_major_slice(&buf_r[..], rows, q2);
    matmul(dst.as_mut(), Accum::Add, l.transpose(), r, 1.0, Par::Seq);
}

/// `g += x^T x` on the lower triangle only (diagonal included): half the flops of the full
/// product; [`mirror_lower`] completes the symmetric matrix once, after the pass.
pub(crate) fn add_gram_lower(g: faer::MatMut<'_, f64>, x: MatRef<'_, f64>, par: Par) {
    use faer::linalg::matmul::triangular::{matmul as tri_matmul, BlockStructure};
    tri_matmul(
        g,
        BlockStructure::TriangularLower,
        Accum::Add,
        x.transpose(),
        BlockStructure::Rectangular,
        x,
        BlockStructure::Rectangular,
        1.0,
        par,
    );
}

/// `g = x^T x` on the lower triangle only (the strict upper triangle is left as it was).
pub(crate) fn set_gram_lower(g: faer::MatMut<'_, f64>, x: MatRef<'_, f64>) {
    use faer::linalg::matmul::triangular::{matmul as tri_matmul, BlockStructure};
    tri_matmul(
        g,
        BlockStructure::TriangularLower,
        Accum::Replace,
        x.transpose(),
        BlockStructure::Rectangular,
        x,
        BlockStructure::Rectangular,
        1.0,
        Par::Seq,
    );
}

/// Copies the strict lower triangle of a square `g` onto its upper one.
pub(crate) fn mirror_lower(mut g: faer::MatMut<'_, f64>) {
    for j in 0..g.ncols() {
        for i in 0..j {
            g[(i, j)] = g[(j, i)];
        }
    }
}

/// Matrices of `Q x Q` the fit from normalized sums allocates at its peak, an upper bound: the
/// normalized `G` (symmetrized in place) and `A`, the eigenvectors of `G` and faer's workspace,
/// the kept eigenvectors, `U_k^T A`, the weighted kept eigenvectors and `K`, plus the
/// accumulator's two sums. (`pinv(G)` and the null-space projector are formed when a
/// derivative first needs them, under their own check.)
const FIT_MATRICES: usize = 12;

/// From this many features on, the pass shares one `[G | A]` sum between the threads: each
/// thread evaluates the features of its own stack of rows, and the stacks are added by faer's
/// parallel GEMM, whose threads share the packed panels (at large `Q` the two cores then run
/// at the rate of one two-core GEMM, not of two one-core GEMMs that each pack their own; and
/// one `Q x 2Q` sum replaces one per task). Below it, one sum per task, each added by one
/// thread's GEMM (small products do not pay for the threads' hand-offs).
const SHARED_SUM_MIN_Q: usize = 256;
/// Pairs per stack of the shared pass: a tall panel for the GEMM (its depth).
const SHARED_STACK_PAIRS: usize = 4 * SPAN_PAIRS;

/// Bytes of one stack of `pairs` rows: the column-major X- and Y-role features and `z`.
fn stack_bytes(pairs: usize, q: usize, nz: usize) -> usize {
    let ld = pairs + 1;
    guard::total(&[guard::f64_bytes(&[ld, nz]), guard::f64_bytes(&[2, ld, q])])
}

/// Bytes of one task accumulator of the per-task pass: `[G | A]` (Q x 2Q) and its stack.
fn accumulate_task_bytes(q: usize, nz: usize) -> usize {
    guard::total(&[
        guard::f64_bytes(&[q, 2 * q]),
        stack_bytes(SPAN_PAIRS, q, nz),
    ])
}

/// The accumulation pass's buffers for `q` features: bytes, and what they are (for messages).
fn accumulate_pass(q: usize, data: &Data) -> (usize, String) {
    let nz = data.nz();
    if q >= SHARED_SUM_MIN_Q {
        let stacks = rayon::current_num_threads().min(data.groups(SHARED_STACK_PAIRS).len());
        let bytes = guard::total(&[
            guard::f64_bytes(&[q, 2 * q]),
            stack_bytes(SHARED_STACK_PAIRS, q, nz).saturating_mul(stacks),
        ]);
        (
            bytes,
            format!("one Q x 2Q sum and {stacks} stacks of {SHARED_STACK_PAIRS} rows"),
        )
    } else {
        let task = accumulate_task_bytes(q, nz);
        let n = tasks_in_flight(data, task);
        (
            task.saturating_mul(n),
            format!("Q x 2Q task accumulators in flight: {n}"),
        )
    }
}

/// Refuses a fit whose buffers exceed the memory limit: the accumulation pass (its sums and
/// stacks, next to the accumulator's own) and the `Q x Q` algebra after it.
pub fn check_fit_memory(q: usize, data: &Data) -> Result<()> {
    let (bytes, what) = accumulate_pass(q, data);
    let pass = guard::total(&[bytes, guard::f64_bytes(&[2, q, q])]);
    let algebra = guard::f64_bytes(&[FIT_MATRICES, q, q]);
    guard::check(
        "the fit",
        pass.max(algebra),
        &format!("Q = {q}"),
        &format!("{what}, then about {FIT_MATRICES} Q x Q matrices"),
    )
}

/// Column-major features of consecutive spans, stacked: `x` holds the X-role rows, `y` their
/// successors (both `ld = capacity + 1` rows per column), so that short trajectories (spans of
/// a few pairs) still feed the GEMMs tall panels.
struct Stack {
    ld: usize,
    rows: usize,
    z: Vec<f64>,
    x: Vec<f64>,
    y: Vec<f64>,
}

impl Stack {
    fn new(pairs: usize, q: usize, nz: usize, what: &str) -> Result<Self> {
        let ld = pairs + 1;
        Ok(Stack {
            ld,
            rows: 0,
            z: guard::try_vec(ld * nz, 0.0, what)?,
            x: guard::try_vec(ld * q, 0.0, what)?,
            y: guard::try_vec(ld * q, 0.0, what)?,
        })
    }

    /// Whether `pairs` more rows fit.
    fn fits(&self, pairs: usize) -> bool {
        self.rows + pairs < self.ld
    }

    /// Appends the span's pairs (the caller checked [`Stack::fits`]). Features are evaluated
    /// column-major, feature by feature down the rows: rows `at ..= at + p` of `x`, where row
    /// `at + p` (the span's last snapshot, a Y-role row only) is overwritten by the next span's
    /// first; `y` gets rows `at + 1 ..= at + p` of `x`.
    fn push(&mut self, fm: &dyn FeatureMap, data: &Data, b: &Span) {
        let (p, at, ld) = (b.pairs, self.rows, self.ld);
        data.gather_z(b, &mut self.z);
        fm.eval_span_columns(b, &self.z, &mut self.x[at..], ld);
        for f in 0..fm.n_features() {
            let src = f * ld + at + 1;
            self.y[f * ld + at..f * ld + at + p].copy_from_slice(&self.x[src..src + p]);
        }
        self.rows += p;
    }

    /// `[G | A] += [X^T X (lower triangle) | X^T Y]` of the stacked rows, then empties the stack;
    /// returns the number of rows added.
    fn flush(&mut self, ga: &mut Mat<f64>, par: Par) -> usize {
        let (r, q) = (self.rows, ga.nrows());
        if r == 0 {
            return 0;
        }
        let x = MatRef::from_column_major_slice_with_stride(&self.x, r, q, self.ld);
        let y = MatRef::from_column_major_slice_with_stride(&self.y, r, q, self.ld);
        let (g, mut a) = ga.as_mut().split_at_col_mut(q);
        add_gram_lower(g, x, par);
        matmul(a.rb_mut(), Accum::Add, x.transpose(), y, 1.0, par);
        self.rows = 0;
        r
    }
}

/// The shared pass (see [`SHARED_SUM_MIN_Q`]): the span groups of [`SHARED_STACK_PAIRS`] pairs
/// in waves of one group per stack, each wave's stacks filled in parallel and then added in
/// group order by the parallel GEMM. The groups and the order of the additions do not depend
/// on the thread count, nor do the GEMM's entries (faer splits a product by output blocks).
fn accumulate_shared(fm: &dyn FeatureMap, data: &Data) -> Result<(Mat<f64>, usize)> {
    use rayon::prelude::*;
    let (q, nz) = (fm.n_features(), data.nz());
    let groups = data.groups(SHARED_STACK_PAIRS);
    let threads = rayon::current_num_threads();
    let what = "the fit's shared [G | A] sum and stacks";
    let mut ga = guard::try_zeros(q, 2 * q, what)?;
    let mut stacks = (0..threads.min(groups.len()))
        .map(|_| Stack::new(SHARED_STACK_PAIRS, q, nz, what))
        .collect::<Result<Vec<_>>>()?;
    let par = if threads > 1 {
        Par::rayon(threads)
    } else {
        Par::Seq
    };
    let mut n = 0;
    for wave in groups.chunks(stacks.len().max(1)) {
        stacks[..wave.len()]
            .par_iter_mut()
            .zip(wave.par_iter())
            .for_each(|(st, spans)| {
                for b in spans {
                    st.push(fm, data, b);
                }
            });
        for st in &mut stacks[..wave.len()] {
            n += st.flush(&mut ga, par);
        }
    }
    Ok((ga, n))
}

impl GramSums {
    /// Zero sums for `Q = q` features, without identity (it is set by the first `accumulate`).
    /// Refused (`ResourceLimit`) if the two `Q x Q` sums exceed the memory limit.
    pub fn new(q: usize) -> Result<Self> {
        guard::check(
            "the accumulator's G and A sums",
            guard::f64_bytes(&[2, q, q]),
            &format!("Q = {q}"),
            "",
        )?;
        let what = "the accumulator's G and A sums";
        Ok(GramSums {
            g_sum: guard::try_zeros(q, q, what)?,
            a_sum: guard::try_zeros(q, q, what)?,
            n_pairs: 0,
            identity: None,
        })
    }

    pub fn n_features(&self) -> usize {
        self.g_sum.nrows()
    }

    /// Adds every snapshot pair of `data`. The first call sets the accumulator's identity
    /// (dictionary fingerprint, `Q`, `nx`, `nu`); later calls must match it.
    pub fn accumulate(&mut self, fm: &dyn FeatureMap, data: &Data) -> Result<()> {
        check_features(fm, data)?;
        let q = fm.n_features();
        if q != self.n_features() {
            return Err(KoopError::Shape(format!(
                "accumulator has Q = {}, dictionary has Q = {q}",
                self.n_features()
            )));
        }
        let id = AccumulatorIdentity {
            dictionary: fm.fingerprint(),
            n_features: q,
            nx: data.nx,
            nu: data.nu,
        };
        match &self.identity {
            Some(own) => own.ensure_same(&id, "accumulate these data")?,
            None if self.n_pairs > 0 => {
                return Err(KoopError::InvalidArgument(
                    "this accumulator holds sums of unknown origin (a state saved without its identity); it cannot take more data".into(),
                ))
            }
            None => {}
        }
        let nz = data.nz();
        let (pass_bytes, pass_what) = accumulate_pass(q, data);
        guard::check(
            "the fit's accumulation pass",
            pass_bytes,
            &format!("Q = {q}"),
            &pass_what,
        )?;
        let part = if q >= SHARED_SUM_MIN_Q {
            Some(accumulate_shared(fm, data)?)
        } else {
            // Per task: its own [G | A] sums (Q x 2Q) and stack, flushed (one thread's GEMMs)
            // when the next span would not fit, and at the end of the task.
            struct Acc {
                ga: Mat<f64>,
                n: usize,
                stack: Stack,
            }
            let what = "a task's [G | A] sums";
            try_map_tasks(
                data,
                accumulate_task_bytes(q, nz),
                || {
                    Ok(Acc {
                        ga: guard::try_zeros(q, 2 * q, what)?,
                        n: 0,
                        stack: Stack::new(SPAN_PAIRS, q, nz, what)?,
                    })
                },
                |acc, b| {
                    if !acc.stack.fits(b.pairs) {
                        acc.n += acc.stack.flush(&mut acc.ga, Par::Seq);
                    }
                    acc.stack.push(fm, data, b);
                },
                |acc| acc.n += acc.stack.flush(&mut acc.ga, Par::Seq),
                |a, b| {
                    a.ga += &b.ga;
                    a.n += b.n;
                },
            )?
            .map(|acc| (acc.ga, acc.n))
        };
        if let Some((mut ga, n)) = part {
            mirror_lower(ga.as_mut().subcols_mut(0, q));
            self.g_sum += ga.as_ref().subcols(0, q);
            self.a_sum += ga.as_ref().subcols(q, q);
            self.n_pairs += n;
        }
        self.identity = Some(id);
        let bad = self
            .g_sum
            .col_iter()
            .chain(self.a_sum.col_iter())
            .any(|c| c.iter().any(|v| !v.is_finite()));
        if bad {
            return Err(KoopError::NonFinite(
                "the dictionary produced NaN or infinite features on the data (values too large?)"
                    .into(),
            ));
        }
        Ok(())
    }

    /// Adds another accumulator's sums (from another chunk of the same data set). Both must
    /// have the same identity (dictionary, `Q`, `nx`, `nu`); an empty accumulator without
    /// identity merges with anything.
    pub fn merge(&mut self, other: &GramSums) -> Result<()> {
        if other.n_features() != self.n_features() {
            return Err(KoopError::Shape(format!(
                "cannot merge accumulators with Q = {} and Q = {}",
                self.n_features(),
                other.n_features()
            )));
        }
        let blank = |a: &GramSums| a.identity.is_none() && a.n_pairs == 0;
        if blank(other) {
            return Ok(());
        }
        if blank(self) {
            self.identity = other.identity;
        }
        match (&self.identity, &other.identity) {
            (Some(a), Some(b)) => a.ensure_same(b, "merge these accumulators")?,
            (None, None) => {}
            _ => {
                return Err(KoopError::InvalidArgument(
                    "cannot merge these accumulators: one holds sums of unknown origin (a state saved without its identity)".into(),
                ))
            }
        }
        self.g_sum += &other.g_sum;
        self.a_sum += &other.a_sum;
        self.n_pairs += other.n_pairs;
        Ok(())
    }

    /// `G = sum / M`, `A = sum / M`.
    pub fn normalized(&self) -> Result<(Mat<f64>, Mat<f64>)> {
        if self.n_pairs == 0 {
            return Err(KoopError::NotEnoughData(
                "no snapshot pair accumulated".into(),
            ));
        }
        let q = self.n_features();
        guard::check(
            "the normalized G and A",
            guard::f64_bytes(&[2, q, q]),
            &format!("Q = {q}"),
            "",
        )?;
        let inv = 1.0 / self.n_pairs as f64;
        let what = "the normalized G and A";
        let (mut g, mut a) = (guard::try_zeros(q, q, what)?, guard::try_zeros(q, q, what)?);
        g.copy_from(&self.g_sum);
        a.copy_from(&self.a_sum);
        g *= faer::Scale(inv);
        a *= faer::Scale(inv);
        Ok((g, a))
    }

    /// Fits `K = pinv(G) A`.
    pub fn fit(&self, reg: Regularization) -> Result<EdmdFit> {
        let q = self.n_features();
        guard::check(
            "the fit from the accumulated sums",
            guard::f64_bytes(&[FIT_MATRICES, q, q]),
            &format!("Q = {q}"),
            &format!("about {FIT_MATRICES} Q x Q matrices"),
        )?;
        let (g, a) = self.normalized()?;
        EdmdFit::from_gram(g, a, self.n_pairs, reg)
    }
}

/// A fitted EDMDc model's matrices.
#[derive(Clone, Debug)]
pub struct EdmdFit {
    /// `K` (Q x Q).
    pub k: Mat<f64>,
    /// `G = PsiX^T PsiX / M` (Q x Q).
    pub g: Mat<f64>,
    /// `A = PsiX^T PsiY / M` (Q x Q).
    pub a: Mat<f64>,
    pub inverse: GramInverse,
    pub n_pairs: usize,
}

impl EdmdFit {
    /// The fit from normalized `G` (symmetrized here) and `A`.
    pub fn from_gram(
        g: Mat<f64>,
        a: Mat<f64>,
        n_pairs: usize,
        reg: Regularization,
    ) -> Result<Self> {
        let q = g.nrows();
        if g.ncols() != q || a.nrows() != q || a.ncols() != q {
            return Err(KoopError::Shape(format!("G and A must both be {q} x {q}")));
        }
        let bad = g
            .col_iter()
            .chain(a.col_iter())
            .any(|c| c.iter().any(|v| !v.is_finite()));
        if bad {
            return Err(KoopError::NonFinite(
                "G or A has NaN or infinite entries".into(),
            ));
        }
        guard::check(
            "the fit from G and A",
            guard::f64_bytes(&[FIT_MATRICES - 2, q, q]),
            &format!("Q = {q}"),
            "",
        )?;
        // Symmetrize in place: span sums are symmetric only up to rounding.
        let mut g = g;
        for j in 0..q {
            for i in 0..j {
                let v = 0.5 * (g[(i, j)] + g[(j, i)]);
                g[(i, j)] = v;
                g[(j, i)] = v;
            }
        }
        let inverse = GramInverse::new(g.as_ref(), reg)?;
        let k = inverse.times(a.as_ref(), "K = pinv(G) A")?;
        if k.col_iter().any(|c| c.iter().any(|v| !v.is_finite())) {
            return Err(KoopError::Numerical(format!(
                "K = pinv(G) A has NaN or infinite entries: G is too ill-conditioned for {reg:?} (its smallest kept singular value is {:.3e}); use a larger rcond or alpha",
                inverse.singular_values.get(inverse.rank.max(1) - 1).copied().unwrap_or(0.0)
            )));
        }
        Ok(EdmdFit {
            k,
            g,
            a,
            inverse,
            n_pairs,
        })
    }
}

/// Fits EDMDc on `data` in one streaming pass.
pub fn fit(fm: &dyn FeatureMap, data: &Data, reg: Regularization) -> Result<EdmdFit> {
    reg.validate()?;
    check_features(fm, data)?;
    check_fit_memory(fm.n_features(), data)?;
    let mut acc = GramSums::new(fm.n_features())?;
    acc.accumulate(fm, data)?;
    acc.fit(reg)
}

/// `K B`: the columns of `K` at the selected features (Q x nz).
pub fn select_columns(k: MatRef<'_, f64>, selection: &[usize]) -> Mat<f64> {
    Mat::from_fn(k.nrows(), selection.len(), |i, j| k[(i, selection[j])])
}

/// Mergeable sums of a plain EDMDc fit over chunks of a data set, with what they are sums of:
/// the dictionary, `nx` and `nu` (as the deconvolved accumulator owns its own). Chunks
/// accumulate separately (in other threads or processes), merge, and give the model.
#[derive(Clone, Debug)]
pub struct GramAccumulator {
    dictionary: std::sync::Arc<AnyDictionary>,
    nx: usize,
    nu: usize,
    sums: GramSums,
}

impl GramAccumulator {
    /// Empty sums of `dictionary` on `z = [x, u]` with `nx` states and `nu` inputs.
    pub fn new(dictionary: &AnyDictionary, nx: usize, nu: usize) -> Result<Self> {
        if Dictionary::dim_z(dictionary) != nx + nu {
            return Err(KoopError::Shape(format!(
                "the dictionary takes z of length {}, but nx + nu = {nx} + {nu}",
                Dictionary::dim_z(dictionary)
            )));
        }
        let q = Dictionary::n_features(dictionary);
        let mut sums = GramSums::new(q)?;
        sums.identity = Some(AccumulatorIdentity {
            dictionary: Some(crate::identity::dictionary_fingerprint(dictionary)),
            n_features: q,
            nx,
            nu,
        });
        Ok(GramAccumulator {
            dictionary: std::sync::Arc::new(dictionary.clone()),
            nx,
            nu,
            sums,
        })
    }

    /// Saved sums of `dictionary` (unpickling). `identity`, if the state has one, must be that
    /// of `dictionary`, `nx`, `nu`; a state saved before identities were kept was saved beside
    /// its dictionary, so it takes theirs.
    pub fn from_state(
        dictionary: &AnyDictionary,
        nx: usize,
        nu: usize,
        g_sum: Mat<f64>,
        a_sum: Mat<f64>,
        n_pairs: usize,
        identity: Option<AccumulatorIdentity>,
    ) -> Result<Self> {
        let mut acc = Self::new(dictionary, nx, nu)?;
        let q = acc.sums.n_features();
        if [g_sum.nrows(), g_sum.ncols(), a_sum.nrows(), a_sum.ncols()] != [q; 4] {
            return Err(KoopError::Shape(format!(
                "g_sum and a_sum must be ({q}, {q}), got ({}, {}) and ({}, {})",
                g_sum.nrows(),
                g_sum.ncols(),
                a_sum.nrows(),
                a_sum.ncols()
            )));
        }
        if let (Some(saved), Some(own)) = (identity, acc.sums.identity) {
            own.ensure_same(&saved, "restore these sums")?;
        }
        acc.sums.g_sum = g_sum;
        acc.sums.a_sum = a_sum;
        acc.sums.n_pairs = n_pairs;
        Ok(acc)
    }

    /// Empty sums of the same dictionary and layout (for a chunk formed apart, then merged).
    pub fn empty_like(&self) -> Result<Self> {
        let mut sums = GramSums::new(self.sums.n_features())?;
        sums.identity = self.sums.identity;
        Ok(GramAccumulator {
            dictionary: std::sync::Arc::clone(&self.dictionary),
            nx: self.nx,
            nu: self.nu,
            sums,
        })
    }

    pub fn dictionary(&self) -> &AnyDictionary {
        &self.dictionary
    }

    /// `(nx, nu)` of the accumulated data.
    pub fn dims(&self) -> (usize, usize) {
        (self.nx, self.nu)
    }

    /// The sums (and their identity).
    pub fn sums(&self) -> &GramSums {
        &self.sums
    }

    pub fn n_pairs(&self) -> usize {
        self.sums.n_pairs
    }

    /// Adds every snapshot pair of `data`, which must have this accumulator's `nx` and `nu`.
    pub fn accumulate(&mut self, data: &Data) -> Result<()> {
        if data.nx != self.nx || data.nu != self.nu {
            return Err(KoopError::Shape(format!(
                "chunks must have nx = {} and nu = {}, got {} and {}",
                self.nx, self.nu, data.nx, data.nu
            )));
        }
        self.sums.accumulate(&*self.dictionary, data)
    }

    /// Adds another accumulator's sums (another chunk of the same data set): same dictionary,
    /// `nx` and `nu`, empty or not.
    pub fn merge(&mut self, other: &GramAccumulator) -> Result<()> {
        self.sums.merge(&other.sums)
    }

    /// The fitted model of the sums; `training` (the chunks' union), if given, is kept on the
    /// model and must hold exactly the accumulated pairs.
    pub fn to_model(
        &self,
        reg: Regularization,
        training: Option<&Data>,
    ) -> Result<crate::model::FittedModel> {
        crate::model::FittedModel::from_accumulator(self, reg, training)
    }
}
