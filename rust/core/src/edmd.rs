//! EDMD with control: `G` and `A` accumulated over snapshot pairs in one streaming pass, in
//! mergeable partial sums, then `K = pinv(G) A`.

use faer::linalg::matmul::matmul;
use faer::reborrow::ReborrowMut;
use faer::{Accum, Mat, MatRef, Par};
use rayon::prelude::*;

use crate::data::{Block, Data, BLOCK_PAIRS};
use crate::error::{KoopError, Result};
use crate::features::FeatureMap;
use crate::linalg::{GramInverse, Regularization};

/// Unnormalized sums `sum_m psi_m^T psi_m` and `sum_m psi_m^T psi_m+1` over `n_pairs` pairs.
/// Chunks of a data set accumulate separately and merge to the same sums.
#[derive(Clone, Debug)]
pub struct GramAccumulator {
    pub g_sum: Mat<f64>,
    pub a_sum: Mat<f64>,
    pub n_pairs: usize,
}

/// Per-task scratch buffers, sized for one block; reused across the blocks of a task.
pub(crate) struct Scratch {
    pub z: Vec<f64>,
    pub psi: Vec<f64>,
    pub jac: Vec<f64>,
    pub hess: Vec<f64>,
}

impl Scratch {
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

/// Runs `f` over every block, one accumulator per task, in parallel, and adds the task results
/// in task order (so the sums do not depend on the number of threads).
pub(crate) fn map_tasks<T, I, F, R>(data: &Data, init: I, f: F, reduce: R) -> Option<T>
where
    T: Send,
    I: Fn() -> T + Sync,
    F: Fn(&mut T, &Block) + Sync,
    R: Fn(&mut T, T),
{
    let tasks = data.tasks();
    let parts: Vec<T> = tasks
        .par_iter()
        .map(|blocks| {
            let mut acc = init();
            for b in blocks {
                f(&mut acc, b);
            }
            acc
        })
        .collect();
    let mut it = parts.into_iter();
    let mut total = it.next()?;
    for p in it {
        reduce(&mut total, p);
    }
    Some(total)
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

impl GramAccumulator {
    pub fn new(q: usize) -> Self {
        GramAccumulator {
            g_sum: Mat::zeros(q, q),
            a_sum: Mat::zeros(q, q),
            n_pairs: 0,
        }
    }

    pub fn n_features(&self) -> usize {
        self.g_sum.nrows()
    }

    /// Adds every snapshot pair of `data`.
    pub fn accumulate(&mut self, fm: &dyn FeatureMap, data: &Data) -> Result<()> {
        check_features(fm, data)?;
        let q = fm.n_features();
        if q != self.n_features() {
            return Err(KoopError::Shape(format!(
                "accumulator has Q = {}, dictionary has Q = {q}",
                self.n_features()
            )));
        }
        let nz = data.nz();
        // Per task: [G | A] sums (Q x 2Q). Features are evaluated column-major, feature by
        // feature down the rows of a block, and PsiY is PsiX shifted by one row.
        let ld = BLOCK_PAIRS + 1;
        struct Acc {
            ga: Mat<f64>,
            n: usize,
            z: Vec<f64>,
            psi: Vec<f64>,
        }
        let part = map_tasks(
            data,
            || Acc {
                ga: Mat::zeros(q, 2 * q),
                n: 0,
                z: vec![0.0; ld * nz],
                psi: vec![0.0; ld * q],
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
        );
        if let Some(p) = part {
            let add = GramAccumulator {
                g_sum: p.ga.as_ref().subcols(0, q).to_owned(),
                a_sum: p.ga.as_ref().subcols(q, q).to_owned(),
                n_pairs: p.n,
            };
            self.merge(&add)?;
        }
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

    fn merge_unchecked(&mut self, other: &GramAccumulator) {
        self.g_sum += &other.g_sum;
        self.a_sum += &other.a_sum;
        self.n_pairs += other.n_pairs;
    }

    /// Adds another accumulator's sums (from another chunk of the data set).
    pub fn merge(&mut self, other: &GramAccumulator) -> Result<()> {
        if other.n_features() != self.n_features() {
            return Err(KoopError::Shape(format!(
                "cannot merge accumulators with Q = {} and Q = {}",
                self.n_features(),
                other.n_features()
            )));
        }
        self.merge_unchecked(other);
        Ok(())
    }

    /// `G = sum / M`, `A = sum / M`.
    pub fn normalized(&self) -> Result<(Mat<f64>, Mat<f64>)> {
        if self.n_pairs == 0 {
            return Err(KoopError::NotEnoughData(
                "no snapshot pair accumulated".into(),
            ));
        }
        let inv = 1.0 / self.n_pairs as f64;
        Ok((
            &self.g_sum * faer::Scale(inv),
            &self.a_sum * faer::Scale(inv),
        ))
    }

    /// Fits `K = pinv(G) A`.
    pub fn fit(&self, reg: Regularization) -> Result<EdmdFit> {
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
        // Symmetrize: block sums are symmetric only up to rounding.
        let g = (&g + g.transpose()) * faer::Scale(0.5);
        let inverse = GramInverse::new(g.as_ref(), reg)?;
        let k = &inverse.h * &a;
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
    let mut acc = GramAccumulator::new(fm.n_features());
    acc.accumulate(fm, data)?;
    acc.fit(reg)
}

/// `K B`: the columns of `K` at the selected features (Q x nz).
pub fn select_columns(k: MatRef<'_, f64>, selection: &[usize]) -> Mat<f64> {
    Mat::from_fn(k.nrows(), selection.len(), |i, j| k[(i, selection[j])])
}
