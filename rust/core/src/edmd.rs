//! EDMD with control: `G` and `A` accumulated over snapshot pairs in one streaming pass, in
//! mergeable partial sums, then `K = pinv(G) A`.

use faer::linalg::matmul::matmul;
use faer::reborrow::ReborrowMut;
use faer::{Accum, Mat, MatRef, Par};
use rayon::prelude::*;

use crate::data::{Block, Data, BLOCK_PAIRS};
use crate::error::{KoopError, Result};
use crate::features::FeatureMap;
use crate::guard;
use crate::identity::AccumulatorIdentity;
use crate::linalg::{GramInverse, Regularization};

/// Unnormalized sums `sum_m psi_m^T psi_m` and `sum_m psi_m^T psi_m+1` over `n_pairs` pairs.
/// Chunks of a data set accumulate separately and merge to the same sums.
#[derive(Clone, Debug)]
pub struct GramAccumulator {
    pub g_sum: Mat<f64>,
    pub a_sum: Mat<f64>,
    pub n_pairs: usize,
    /// What the sums are sums of (dictionary fingerprint, `Q`, `nx`, `nu`): set by the first
    /// `accumulate`, checked by every later `accumulate` and `merge`, and part of the state that
    /// is pickled. `None` only before any data (or for a state saved without it).
    pub identity: Option<AccumulatorIdentity>,
}

/// Per-task scratch buffers, sized for one block; reused across the blocks of a task.
pub(crate) struct Scratch {
    pub z: Vec<f64>,
    pub psi: Vec<f64>,
    pub jac: Vec<f64>,
    pub hess: Vec<f64>,
}

impl Scratch {
    /// Bytes of one `Scratch` (what [`Scratch::new`] allocates).
    pub fn bytes(nz: usize, q: usize, jac: bool, hess: bool) -> usize {
        let rows = BLOCK_PAIRS + 1;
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
        let rows = BLOCK_PAIRS + 1;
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
        let rows = BLOCK_PAIRS + 1;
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

    /// Evaluates the features of block `b` into the scratch buffers.
    pub fn eval(&mut self, fm: &dyn FeatureMap, data: &Data, b: &Block, jac: bool, hess: bool) {
        data.gather_z(b, &mut self.z);
        let j = if jac { Some(&mut self.jac[..]) } else { None };
        let h = if hess { Some(&mut self.hess[..]) } else { None };
        fm.eval_block(b, &self.z, &mut self.psi, j, h);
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

/// Below this many bytes for all task accumulators together, every task runs in one parallel
/// wave; above it, waves of one task per thread bound the memory. Results are the same either way.
const ONE_WAVE_BYTES: usize = 64 << 20;

/// Tasks per parallel wave of [`try_map_tasks`] for accumulators of `task_bytes` each.
fn wave_size(n_tasks: usize, task_bytes: usize) -> usize {
    if task_bytes.saturating_mul(n_tasks) <= ONE_WAVE_BYTES {
        n_tasks.max(1)
    } else {
        rayon::current_num_threads().clamp(1, n_tasks.max(1))
    }
}

/// How many task accumulators of `task_bytes` each are alive at once in [`try_map_tasks`] over
/// `data` (a wave's results plus the running total): multiply by `task_bytes` for the guard.
pub(crate) fn tasks_in_flight(data: &Data, task_bytes: usize) -> usize {
    let n = data.tasks().len();
    let w = wave_size(n, task_bytes);
    if w >= n {
        n
    } else {
        w + 1
    }
}

/// Runs `f` over every block, one accumulator per task (from `init`, which may fail, e.g. on an
/// allocation), in parallel, and adds the task results in task order, so the sums do not depend
/// on the number of threads (nor on the wave size: the additions are the same left fold).
/// `task_bytes` (the size of one accumulator) decides whether all tasks run in one wave or in
/// waves of one per thread, which bounds memory to [`tasks_in_flight`] accumulators.
pub(crate) fn try_map_tasks<T, I, F, R>(
    data: &Data,
    task_bytes: usize,
    init: I,
    f: F,
    reduce: R,
) -> Result<Option<T>>
where
    T: Send,
    I: Fn() -> Result<T> + Sync,
    F: Fn(&mut T, &Block) + Sync,
    R: Fn(&mut T, T),
{
    let tasks = data.tasks();
    let wave = wave_size(tasks.len(), task_bytes);
    let mut total: Option<T> = None;
    for chunk in tasks.chunks(wave) {
        let parts: Vec<Result<T>> = chunk
            .par_iter()
            .map(|blocks| {
                let mut acc = init()?;
                for b in blocks {
                    f(&mut acc, b);
                }
                Ok(acc)
            })
            .collect();
        for p in parts {
            let p = p?;
            match total.as_mut() {
                None => total = Some(p),
                Some(t) => reduce(t, p),
            }
        }
    }
    Ok(total)
}

/// [`try_map_tasks`] with an infallible `init`.
pub(crate) fn map_tasks<T, I, F, R>(
    data: &Data,
    task_bytes: usize,
    init: I,
    f: F,
    reduce: R,
) -> Option<T>
where
    T: Send,
    I: Fn() -> T + Sync,
    F: Fn(&mut T, &Block) + Sync,
    R: Fn(&mut T, T),
{
    try_map_tasks(data, task_bytes, || Ok(init()), f, reduce).unwrap_or(None)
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

/// Matrices of `Q x Q` the fit from normalized sums allocates at its peak (normalized `G`, `A`,
/// the symmetrized `G`, the eigenvectors of `G` and faer's workspace, the kept eigenvectors
/// twice, `pinv(G)`, the null-space projector and `K`), plus the accumulator's two sums.
const FIT_MATRICES: usize = 12;

/// Bytes of one task accumulator of [`GramAccumulator::accumulate`]: `[G | A]` (Q x 2Q) and
/// the column-major block features and `z`.
fn accumulate_task_bytes(q: usize, nz: usize) -> usize {
    let ld = BLOCK_PAIRS + 1;
    guard::total(&[
        guard::f64_bytes(&[q, 2 * q]),
        guard::f64_bytes(&[ld, nz]),
        guard::f64_bytes(&[ld, q]),
    ])
}

/// Refuses a fit whose buffers exceed the memory limit: the accumulation pass (the per-task
/// `[G | A]` sums of the tasks in flight, next to the accumulator's own) and the `Q x Q` algebra
/// after it.
pub fn check_fit_memory(q: usize, data: &Data) -> Result<()> {
    let task = accumulate_task_bytes(q, data.nz());
    let n = tasks_in_flight(data, task);
    let pass = guard::total(&[task.saturating_mul(n), guard::f64_bytes(&[2, q, q])]);
    let algebra = guard::f64_bytes(&[FIT_MATRICES, q, q]);
    guard::check(
        "the fit",
        pass.max(algebra),
        &format!("Q = {q}"),
        &format!(
            "Q x 2Q task accumulators in flight: {n}, then about {FIT_MATRICES} Q x Q matrices"
        ),
    )
}

impl GramAccumulator {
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
        Ok(GramAccumulator {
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
        let task_bytes = accumulate_task_bytes(q, nz);
        let in_flight = tasks_in_flight(data, task_bytes);
        guard::check(
            "the fit's per-task [G | A] sums",
            task_bytes.saturating_mul(in_flight),
            &format!("Q = {q}"),
            &format!("Q x 2Q task accumulators in flight: {in_flight}"),
        )?;
        // Per task: [G | A] sums (Q x 2Q). Features are evaluated column-major, feature by
        // feature down the rows of a block, and PsiY is PsiX shifted by one row.
        let ld = BLOCK_PAIRS + 1;
        struct Acc {
            ga: Mat<f64>,
            n: usize,
            z: Vec<f64>,
            psi: Vec<f64>,
        }
        let what = "a task's [G | A] sums";
        let part = try_map_tasks(
            data,
            task_bytes,
            || {
                Ok(Acc {
                    ga: guard::try_zeros(q, 2 * q, what)?,
                    n: 0,
                    z: guard::try_vec(ld * nz, 0.0, what)?,
                    psi: guard::try_vec(ld * q, 0.0, what)?,
                })
            },
            |acc, b| {
                data.gather_z(b, &mut acc.z);
                fm.eval_block_columns(b, &acc.z, &mut acc.psi, ld);
                let p = b.pairs;
                let psi = MatRef::from_column_major_slice_with_stride(&acc.psi, p + 1, q, ld);
                let (x, y) = (psi.subrows(0, p), psi.subrows(1, p));
                let (mut g, mut a) = acc.ga.as_mut().split_at_col_mut(q);
                matmul(g.rb_mut(), Accum::Add, x.transpose(), x, 1.0, Par::Seq);
                matmul(a.rb_mut(), Accum::Add, x.transpose(), y, 1.0, Par::Seq);
                acc.n += p;
            },
            |a, b| {
                a.ga += &b.ga;
                a.n += b.n;
            },
        )?;
        if let Some(p) = part {
            self.g_sum += p.ga.as_ref().subcols(0, q);
            self.a_sum += p.ga.as_ref().subcols(q, q);
            self.n_pairs += p.n;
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
    pub fn merge(&mut self, other: &GramAccumulator) -> Result<()> {
        if other.n_features() != self.n_features() {
            return Err(KoopError::Shape(format!(
                "cannot merge accumulators with Q = {} and Q = {}",
                self.n_features(),
                other.n_features()
            )));
        }
        let blank = |a: &GramAccumulator| a.identity.is_none() && a.n_pairs == 0;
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
        Ok((
            &self.g_sum * faer::Scale(inv),
            &self.a_sum * faer::Scale(inv),
        ))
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
        // Symmetrize: block sums are symmetric only up to rounding.
        let g = (&g + g.transpose()) * faer::Scale(0.5);
        let inverse = GramInverse::new(g.as_ref(), reg)?;
        let k = &inverse.h * &a;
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
    let mut acc = GramAccumulator::new(fm.n_features())?;
    acc.accumulate(fm, data)?;
    acc.fit(reg)
}

/// `K B`: the columns of `K` at the selected features (Q x nz).
pub fn select_columns(k: MatRef<'_, f64>, selection: &[usize]) -> Mat<f64> {
    Mat::from_fn(k.nrows(), selection.len(), |i, j| k[(i, selection[j])])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{Trajectory, BLOCKS_PER_TASK};

    #[test]
    fn waves_give_the_same_sums_as_one_wave() {
        // 40 tasks; per-task sums of values of very different magnitudes, so that any other
        // order of additions would change the bits.
        let len = 40 * BLOCKS_PER_TASK * BLOCK_PAIRS + 1;
        let x: Vec<f64> = (0..len)
            .map(|i| ((i as f64) * 0.618).sin() * 10f64.powi((i % 17) as i32 - 8))
            .collect();
        let data = Data::new(1, 0, vec![Trajectory { x: &x, u: &[], len }]).unwrap();
        let n_tasks = data.tasks().len();
        assert_eq!(n_tasks, 40);
        let run = |task_bytes: usize, threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| {
                    let flight = tasks_in_flight(&data, task_bytes);
                    let sum = try_map_tasks(
                        &data,
                        task_bytes,
                        || Ok([0.0f64; 2]),
                        |acc, b| {
                            for r in 0..b.pairs {
                                acc[0] += x[b.start + r];
                                acc[1] += x[b.start + r] * x[b.start + r + 1];
                            }
                        },
                        |a, b| {
                            a[0] += b[0];
                            a[1] += b[1];
                        },
                    )
                    .unwrap()
                    .unwrap();
                    (sum, flight)
                })
        };
        let (one, flight) = run(0, 2);
        assert_eq!(flight, n_tasks);
        for threads in [1, 2, 3] {
            // Accumulators too big for one wave: waves of one task per thread.
            let (waves, flight) = run(usize::MAX / 4096, threads);
            assert_eq!(flight, threads + 1);
            assert_eq!(
                waves.map(f64::to_bits),
                one.map(f64::to_bits),
                "{threads} threads"
            );
        }
        // A failing init is the pass's error.
        let r = try_map_tasks(
            &data,
            0,
            || -> Result<f64> { Err(KoopError::ResourceLimit("test".into())) },
            |_, _| {},
            |_, _| {},
        );
        assert!(matches!(r, Err(KoopError::ResourceLimit(_))));
    }
}
