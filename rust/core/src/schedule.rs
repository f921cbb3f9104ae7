//! The streaming scheduler of every pass over the training data (the fit, the deconvolved fit,
//! the sensitivity passes): the fixed spans of [`Data::tasks`], one accumulator per task, run in
//! parallel and added in task order, so that results do not depend on the number of threads, in
//! waves that bound how many accumulators are alive at once. It knows nothing of what the passes
//! accumulate; they depend on it, never the other way round.

use rayon::prelude::*;

use crate::data::{Data, Span};
use crate::error::Result;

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

/// Runs `f` over every span, one accumulator per task (from `init`, which may fail, e.g. on an
/// allocation), in parallel, runs `finish` on each task's accumulator after its last span (e.g.
/// to flush rows a task stacked for one large product), and adds the task results in task
/// order, so the sums do not depend on the number of threads (nor on the wave size: the
/// additions are the same left fold). `task_bytes` (the size of one accumulator) decides whether
/// all tasks run in one wave or in waves of one per thread, which bounds memory to
/// [`tasks_in_flight`] accumulators.
pub(crate) fn try_map_tasks<T, I, F, E, R>(
    data: &Data,
    task_bytes: usize,
    init: I,
    f: F,
    finish: E,
    reduce: R,
) -> Result<Option<T>>
where
    T: Send,
    I: Fn() -> Result<T> + Sync,
    F: Fn(&mut T, &Span) + Sync,
    E: Fn(&mut T) + Sync,
    R: Fn(&mut T, T),
{
    let tasks = data.tasks();
    let wave = wave_size(tasks.len(), task_bytes);
    let mut total: Option<T> = None;
    for chunk in tasks.chunks(wave) {
        let parts: Vec<Result<T>> = chunk
            .par_iter()
            .map(|spans| {
                let mut acc = init()?;
                for b in spans {
                    f(&mut acc, b);
                }
                finish(&mut acc);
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
    F: Fn(&mut T, &Span) + Sync,
    R: Fn(&mut T, T),
{
    try_map_tasks(data, task_bytes, || Ok(init()), f, |_| {}, reduce).unwrap_or(None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{Trajectory, SPANS_PER_TASK, SPAN_PAIRS};
    use crate::error::KoopError;

    #[test]
    fn waves_give_the_same_sums_as_one_wave() {
        // 40 tasks; per-task sums of values of very different magnitudes, so that any other
        // order of additions would change the bits.
        let len = 40 * SPANS_PER_TASK * SPAN_PAIRS + 1;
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
                        |_| {},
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
            |_| {},
            |_, _| {},
        );
        assert!(matches!(r, Err(KoopError::ResourceLimit(_))));
    }
}
