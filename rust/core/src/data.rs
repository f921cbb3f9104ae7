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
/// Spans per parallel work item, at most (long trajectories: tasks of this many full spans).
pub const SPANS_PER_TASK: usize = 8;
/// Snapshot pairs per parallel work item, at most: spans are grouped by pairs, not by count, so
/// that short trajectories (spans of a few pairs) still make tasks of substantial work: every
/// task allocates, and is added into the total, its own accumulator (two `Q x Q` sums in the
/// fit), which at large `Q` costs as much as a few hundred rows of its products.
pub const TASK_PAIRS: usize = SPANS_PER_TASK * SPAN_PAIRS;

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

    /// The fixed list of spans, grouped in order into tasks of at most [`TASK_PAIRS`] pairs (a
    /// task closes when the next span would not fit).
    pub fn tasks(&self) -> Vec<Vec<Span>> {
        self.groups(TASK_PAIRS)
    }

    /// The fixed list of spans, grouped in order into groups of at most `max_pairs` pairs
    /// (`>= SPAN_PAIRS`; a group closes when the next span would not fit).
    pub fn groups(&self, max_pairs: usize) -> Vec<Vec<Span>> {
        debug_assert!(max_pairs >= SPAN_PAIRS);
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
        let mut tasks: Vec<Vec<Span>> = Vec::new();
        let mut pairs = 0;
        for b in spans {
            match tasks.last_mut() {
                Some(t) if pairs + b.pairs <= max_pairs => t.push(b),
                _ => {
                    pairs = 0;
                    tasks.push(vec![b]);
                }
            }
            pairs += b.pairs;
        }
        tasks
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tasks_cover_the_spans_in_order_grouped_by_pairs() {
        // Short trajectories (spans of 3..60 pairs), one long one, and one without pairs.
        let lens: Vec<usize> = (0..300)
            .map(|k| 4 + (k * 37) % 58)
            .chain([3 * SPAN_PAIRS + 7, 1])
            .collect();
        let values: Vec<Vec<f64>> = lens.iter().map(|&n| vec![0.5; n]).collect();
        let trajs = values
            .iter()
            .zip(&lens)
            .map(|(x, &len)| Trajectory { x, u: &[], len })
            .collect();
        let data = Data::new(1, 0, trajs).unwrap();
        let tasks = data.tasks();
        let pairs = |t: &[Span]| t.iter().map(|b| b.pairs).sum::<usize>();
        // Every pair once, in trajectory order, in spans of at most SPAN_PAIRS.
        let flat: Vec<Span> = tasks.iter().flatten().copied().collect();
        let mut next = (0, 0);
        for b in &flat {
            if (b.trajectory, b.start) != next {
                assert_eq!(
                    (b.start, b.trajectory > next.0),
                    (0, true),
                    "{b:?} after {next:?}"
                );
            }
            assert!(b.pairs >= 1 && b.pairs <= SPAN_PAIRS);
            next = (b.trajectory, b.start + b.pairs);
        }
        assert_eq!(pairs(&flat), data.n_pairs());
        // Tasks hold at most TASK_PAIRS pairs and close only when the next span would not fit.
        for w in tasks.windows(2) {
            assert!(pairs(&w[0]) <= TASK_PAIRS);
            assert!(pairs(&w[0]) + w[1][0].pairs > TASK_PAIRS);
        }
        assert!(tasks.len() < flat.len() / SPANS_PER_TASK);
    }
}
