//! Training data: one or several trajectories of states `x` and inputs `u`, borrowed (row-major,
//! snapshots as rows), and the fixed spans (runs of consecutive pairs) that every streaming pass
//! visits. ("Block" is the jackknife's word, for its partition of the pairs; a span is the
//! scheduler's unit of work.)

use crate::error::{check_finite, KoopError, Result};

/// One trajectory: `len` snapshots, `x` is `len x nx` and `u` is `len x nu`, both row-major.
#[derive(Clone, Copy, Debug)]
pub struct Trajectory<'a> {
    pub x: &'a [f64],
    pub u: &'a [f64],
    pub len: usize,
}

/// A validated set of trajectories sharing `nx` and `nu`.
#[derive(Clone, Debug)]
pub struct Data<'a> {
    pub nx: usize,
    pub nu: usize,
    pub trajectories: Vec<Trajectory<'a>>,
}

/// Snapshot pairs per span. Spans never cross a trajectory boundary, and partial sums are
/// formed per fixed group of spans (a task) and added in order, so results do not depend on
/// thread count.
pub const SPAN_PAIRS: usize = 512;
/// Spans per parallel work item (a task).
pub const SPANS_PER_TASK: usize = 16;

/// A span of consecutive snapshot pairs `(z_m, z_m+1)`, `m = start .. start + pairs`, in one trajectory.
#[derive(Clone, Copy, Debug)]
pub struct Span {
    pub trajectory: usize,
    pub start: usize,
    pub pairs: usize,
}

impl<'a> Data<'a> {
    /// Validates shapes and finiteness. Trajectories with fewer than two snapshots contribute no
    /// pair and are allowed, but at least one pair must exist overall.
    pub fn new(nx: usize, nu: usize, trajectories: Vec<Trajectory<'a>>) -> Result<Self> {
        if nx == 0 {
            return Err(KoopError::Shape(
                "X must have at least one state column".into(),
            ));
        }
        if trajectories.is_empty() {
            return Err(KoopError::NotEnoughData("no trajectory given".into()));
        }
        for (k, t) in trajectories.iter().enumerate() {
            if t.x.len() != t.len * nx {
                return Err(KoopError::Shape(format!(
                    "trajectory {k}: X has {} values, expected {} x {nx}",
                    t.x.len(),
                    t.len
                )));
            }
            if t.u.len() != t.len * nu {
                return Err(KoopError::Shape(format!(
                    "trajectory {k}: U has {} values, expected {} x {nu} (X and U need the same number of rows)",
                    t.u.len(),
                    t.len
                )));
            }
            check_finite(&format!("X of trajectory {k}"), t.x.iter().copied())?;
            check_finite(&format!("U of trajectory {k}"), t.u.iter().copied())?;
        }
        let d = Data {
            nx,
            nu,
            trajectories,
        };
        if d.n_pairs() == 0 {
            return Err(KoopError::NotEnoughData(
                "every trajectory has fewer than two snapshots, so there is no snapshot pair"
                    .into(),
            ));
        }
        Ok(d)
    }

    pub fn nz(&self) -> usize {
        self.nx + self.nu
    }

    /// `M`, the number of snapshot pairs (never across trajectories).
    pub fn n_pairs(&self) -> usize {
        self.trajectories
            .iter()
            .map(|t| t.len.saturating_sub(1))
            .sum()
    }

    /// The fixed list of spans, grouped into tasks of `SPANS_PER_TASK`.
    pub fn tasks(&self) -> Vec<Vec<Span>> {
        let mut spans = Vec::new();
        for (k, t) in self.trajectories.iter().enumerate() {
            let pairs = t.len.saturating_sub(1);
            let mut s = 0;
            while s < pairs {
                let n = SPAN_PAIRS.min(pairs - s);
                spans.push(Span {
                    trajectory: k,
                    start: s,
                    pairs: n,
                });
                s += n;
            }
        }
        spans.chunks(SPANS_PER_TASK).map(|c| c.to_vec()).collect()
    }

    /// Writes rows `start ..= start + pairs` of trajectory `k` as `z = [x, u]` into `z` (row-major).
    pub fn gather_z(&self, b: &Span, z: &mut [f64]) {
        let t = &self.trajectories[b.trajectory];
        let (nx, nu) = (self.nx, self.nu);
        let nz = nx + nu;
        for r in 0..=b.pairs {
            let row = b.start + r;
            // Element loops, not copy_from_slice: a memmove of a few bytes followed by scalar
            // loads of the same bytes stalls store forwarding in the dictionary right after.
            for i in 0..nx {
                z[r * nz + i] = t.x[row * nx + i];
            }
            for i in 0..nu {
                z[r * nz + nx + i] = t.u[row * nu + i];
            }
        }
    }
}
