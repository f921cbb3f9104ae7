//! The deconvolved EDMDc against the plain fit, and the second-order noise-mean pass, at the
//! paper's Van der Pol setting (Q = 20, M = 200,000; data as in `benches/fit.rs`: RK4 at
//! Ts = 0.01 s, u ~ U[-1, 1], states observed with the paper's noise U[0, c |x(0)|], c = 0.2).
//!
//! Run: `cargo bench --bench deconvolution -- --warm-up-time 1 --measurement-time 3`.
//! The ratio deconvolved / plain is the target (at most 3x); report it from one run, with
//! `RAYON_NUM_THREADS` (default: all cores).

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use koopfast::deconvolution::deconvolved_fit;
use koopfast::dictionary::{AnyDictionary, Dictionary, Polynomial, RadialBasis, RbfKind};
use koopfast::edmd;
use koopfast::linalg::Regularization;
use koopfast::noise::NoiseModel;
use koopfast::sensitivity::{noise_mean_delta_koopman, Order};

mod common;
use common::{one_trajectory, paper_noise, random_walks, vanderpol, walks_data};

fn bench_deconvolution(c: &mut Criterion) {
    let (m, seed, level) = (200_000, 42, 0.2);
    let (xs, us) = vanderpol(m, level, seed);
    let noise = paper_noise(seed, level);
    let d: AnyDictionary = Polynomial::new(3, 3).unwrap().into();
    let data = one_trajectory(&xs, &us);
    let reg = Regularization::Pinv { rcond: 1e-12 };
    let fit = edmd::fit(&d, &data, reg).unwrap();
    let q = fit.k.nrows();
    eprintln!("rayon threads: {}", rayon::current_num_threads());

    let mut group = c.benchmark_group("deconvolution");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(3));
    group.bench_function(format!("plain_fit/M{m}_Q{q}"), |b| {
        b.iter(|| black_box(edmd::fit(&d, black_box(&data), reg).unwrap()))
    });
    group.bench_function(format!("deconvolved_fit_J20/M{m}_Q{q}"), |b| {
        b.iter(|| black_box(deconvolved_fit(&d, black_box(&data), &noise, reg, 20).unwrap()))
    });
    group.bench_function(format!("second_order_mean/M{m}_Q{q}"), |b| {
        b.iter(|| {
            black_box(
                noise_mean_delta_koopman(&d, black_box(&data), &fit, &noise, Order::Second)
                    .unwrap(),
            )
        })
    });
    group.finish();
}

/// The deconvolved Gaussian-RBF Gram as a GEMM (issue 16): 200 centres (Q = 206, epsilon = 3)
/// on 1000 random walks of 50 pairs (M = 50,000), Gaussian noise on the 3 states, J = 20,
/// against the plain fit of the same data (target: at most 3x).
fn bench_deconvolution_rbf(c: &mut Criterion) {
    let (trajs, centers) = random_walks(1000, 50, 200, 4);
    let data = walks_data(&trajs);
    let d: AnyDictionary = RadialBasis::new(5, centers, 200, RbfKind::Gaussian, 3.0)
        .unwrap()
        .into();
    let noise = NoiseModel::Gaussian {
        mean: vec![0.0; 3],
        std: vec![0.05, 0.05, 0.02],
    };
    let reg = Regularization::Pinv { rcond: 1e-12 };
    let (q, m) = (Dictionary::n_features(&d), data.n_pairs());
    let mut group = c.benchmark_group("deconvolution_rbf");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(5));
    group.bench_function(format!("plain_fit/M{m}_Q{q}"), |b| {
        b.iter(|| black_box(edmd::fit(&d, black_box(&data), reg).unwrap()))
    });
    group.bench_function(format!("deconvolved_fit_J20/M{m}_Q{q}"), |b| {
        b.iter(|| black_box(deconvolved_fit(&d, black_box(&data), &noise, reg, 20).unwrap()))
    });
    group.finish();
}

criterion_group!(benches, bench_deconvolution, bench_deconvolution_rbf);
criterion_main!(benches);
