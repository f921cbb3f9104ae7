//! Benchmarks of the dictionary evaluation (per snapshot) and of the EDMDc fit.
//!
//! Data: the paper's forced Van der Pol oscillator (method.md, "Van der Pol study"), integrated
//! here with RK4 at Ts = 0.01 s, inputs u ~ U[-1, 1] from a tiny LCG, states observed with the
//! paper's uniform noise U[0, c |x(0)|], c = 0.2.
//!
//! Run: `cargo bench --bench fit`.

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};
use koopfast::data::SPAN_PAIRS;
use koopfast::dictionary::{AnyDictionary, Dictionary, Polynomial, RadialBasis, RbfKind};
use koopfast::edmd;
use koopfast::features::FeatureMap;
use koopfast::linalg::Regularization;

mod common;
use common::{one_trajectory, random_walks, vanderpol, walks_data, Lcg};

fn bench_dictionary(c: &mut Criterion) {
    let mut group = c.benchmark_group("dictionary_eval_per_snapshot");
    group.measurement_time(Duration::from_secs(2));
    let mut rng = Lcg(7);
    for (nz, degree) in [(3usize, 3usize), (5, 3)] {
        let d: AnyDictionary = Polynomial::new(nz, degree).unwrap().into();
        let q = Dictionary::n_features(&d);
        let z: Vec<f64> = (0..nz).map(|_| rng.uniform(-1.0, 1.0)).collect();
        let mut psi = vec![0.0; q];
        let mut jac = vec![0.0; q * nz];
        let mut hess = vec![0.0; q * nz * nz];
        group.bench_function(format!("values/nz{nz}_deg{degree}_Q{q}"), |b| {
            b.iter(|| {
                Dictionary::eval(&d, black_box(&z), &mut psi, None, None);
                black_box(&psi);
            })
        });
        group.bench_function(format!("values+jacobian/nz{nz}_deg{degree}_Q{q}"), |b| {
            b.iter(|| {
                Dictionary::eval(&d, black_box(&z), &mut psi, Some(&mut jac), None);
                black_box((&psi, &jac));
            })
        });
        group.bench_function(
            format!("values+jacobian+hessian/nz{nz}_deg{degree}_Q{q}"),
            |b| {
                b.iter(|| {
                    Dictionary::eval(&d, black_box(&z), &mut psi, Some(&mut jac), Some(&mut hess));
                    black_box((&psi, &jac, &hess));
                })
            },
        );
    }
    group.finish();
}

fn bench_fit(c: &mut Criterion) {
    let m = 200_000;
    let (xs, us) = vanderpol(m, 0.2, 42);
    let d: AnyDictionary = Polynomial::new(3, 3).unwrap().into();
    let q = Dictionary::n_features(&d);
    let data = one_trajectory(&xs, &us);
    let reg = Regularization::Pinv { rcond: 1e-12 };
    let fit = edmd::fit(&d, &data, reg).unwrap();
    assert_eq!(
        fit.inverse.rank, q,
        "the Van der Pol Gram matrix should have full rank"
    );

    let mut group = c.benchmark_group("fit");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(3));
    group.bench_function(format!("vanderpol_M{m}_Q{q}"), |b| {
        b.iter(|| black_box(edmd::fit(&d, black_box(&data), reg).unwrap()))
    });
    group.finish();

    // Where the fit's time goes, single-threaded, over the same blocks the fit visits, in the
    // fit's own layout (features column-major per block): (a) gathering z and evaluating the
    // dictionary block by block, (b) the two `Psi^T Psi` GEMMs per block on a prepared block.
    let mut group = c.benchmark_group("fit_parts_single_thread");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(3));
    let blocks: Vec<_> = data.tasks().into_iter().flatten().collect();
    let rows = SPAN_PAIRS + 1;
    let (mut z, mut psi) = (vec![0.0; rows * 3], vec![0.0; rows * q]);
    group.bench_function(format!("gather_and_eval_blocks/M{m}_Q{q}"), |b| {
        b.iter(|| {
            for blk in &blocks {
                data.gather_z(blk, &mut z);
                d.eval_span_columns(blk, &z, &mut psi, rows);
            }
            black_box(&psi);
        })
    });
    let first = blocks[0];
    data.gather_z(&first, &mut z);
    group.bench_function(format!("eval_blocks_prepared_z/M{m}_Q{q}"), |b| {
        b.iter(|| {
            for _ in &blocks {
                d.eval_span_columns(&first, black_box(&z), &mut psi, rows);
            }
            black_box(&psi);
        })
    });
    group.bench_function(format!("gather_blocks_only/M{m}"), |b| {
        b.iter(|| {
            for blk in &blocks {
                data.gather_z(blk, &mut z);
            }
            black_box(&z);
        })
    });
    let (mut g, mut a) = (Mat::<f64>::zeros(q, q), Mat::<f64>::zeros(q, q));
    group.bench_function(format!("gram_gemms_blocks/M{m}_Q{q}"), |b| {
        b.iter(|| {
            for blk in &blocks {
                let p = blk.pairs;
                let all = MatRef::from_column_major_slice_with_stride(&psi, p + 1, q, rows);
                let (x, y) = (all.subrows(0, p), all.subrows(1, p));
                matmul(g.as_mut(), Accum::Add, x.transpose(), x, 1.0, Par::Seq);
                matmul(a.as_mut(), Accum::Add, x.transpose(), y, 1.0, Par::Seq);
            }
            black_box((&g, &a));
        })
    });
    group.finish();
}

/// Large dictionaries (issue 16): Gaussian RBF (epsilon = 1) on 1000 random walks of 50 pairs in
/// nz = 5 (M = 50,000), Q = 206 and 806: the whole fit, and its two halves (the streaming pass
/// that forms the Grams, the `Q x Q` algebra from them). `benches/bench_python.py --large` sets
/// the whole fit against numpy's two Gram GEMMs on the same features.
fn bench_fit_large(c: &mut Criterion) {
    let mut group = c.benchmark_group("fit_large_rbf");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(10));
    let reg = Regularization::Pinv { rcond: 1e-12 };
    for n_centers in [200, 800] {
        let (trajs, centers) = random_walks(1000, 50, n_centers, 3);
        let data = walks_data(&trajs);
        let d: AnyDictionary = RadialBasis::new(5, centers, n_centers, RbfKind::Gaussian, 1.0)
            .unwrap()
            .into();
        let (q, m) = (Dictionary::n_features(&d), data.n_pairs());
        // The features alone, as the fit evaluates them: column-major blocks of one trajectory
        // (51 rows) stacked into a panel of 2,049 rows, every trajectory once.
        let (rows, ld) = (51, 4 * SPAN_PAIRS + 1);
        let z: Vec<Vec<f64>> = trajs
            .iter()
            .map(|(xs, us)| {
                (0..rows)
                    .flat_map(|r| xs[3 * r..3 * r + 3].iter().chain(&us[2 * r..2 * r + 2]))
                    .copied()
                    .collect()
            })
            .collect();
        let mut panel = vec![0.0; ld * q];
        group.bench_function(format!("gaussian_features/M{m}_Q{q}"), |b| {
            b.iter(|| {
                for (i, zi) in z.iter().enumerate() {
                    let at = (i % 40) * (rows - 1);
                    d.eval_columns(black_box(zi), rows, &mut panel[at..], ld);
                }
                black_box(&panel);
            })
        });
        group.bench_function(format!("fit/M{m}_Q{q}"), |b| {
            b.iter(|| black_box(edmd::fit(&d, black_box(&data), reg).unwrap()))
        });
        group.bench_function(format!("accumulate/M{m}_Q{q}"), |b| {
            b.iter(|| {
                let mut acc = edmd::GramSums::new(q).unwrap();
                acc.accumulate(&d, black_box(&data)).unwrap();
                black_box(acc)
            })
        });
        let mut acc = edmd::GramSums::new(q).unwrap();
        acc.accumulate(&d, &data).unwrap();
        group.bench_function(format!("algebra_from_sums/Q{q}"), |b| {
            b.iter(|| black_box(black_box(&acc).fit(reg).unwrap()))
        });
    }
    group.finish();
}

criterion_group!(benches, bench_dictionary, bench_fit, bench_fit_large);
criterion_main!(benches);
