//! Benchmarks of the offline noise sensitivity at the paper's Van der Pol setting (Q = 20,
//! M = 200,000): the second-order noise-mean `dK` (`noise_mean_delta_koopman`, order 2) and the
//! ensemble of 32 first-order responses `dK_s B` (`noise_ensemble`).
//!
//! Data as in `benches/fit.rs`: RK4 Van der Pol at Ts = 0.01 s, u ~ U[-1, 1] from a tiny LCG,
//! states observed with the paper's noise U[0, c |x(0)|], c = 0.2.
//!
//! Run: `cargo bench --bench sensitivity`.

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use koopfast::dictionary::{AnyDictionary, Polynomial};
use koopfast::edmd;
use koopfast::linalg::Regularization;
use koopfast::sensitivity::{noise_ensemble, noise_mean_delta_koopman, Order};

mod common;
use common::{one_trajectory, paper_noise, vanderpol};

fn bench_sensitivity(c: &mut Criterion) {
    let (m, seed, level) = (200_000, 42, 0.2);
    let (xs, us) = vanderpol(m, level, seed);
    let noise = paper_noise(seed, level);
    let d: AnyDictionary = Polynomial::new(3, 3).unwrap().into();
    let data = one_trajectory(&xs, &us);
    let fit = edmd::fit(&d, &data, Regularization::Pinv { rcond: 1e-12 }).unwrap();
    let q = fit.k.nrows();

    let mut group = c.benchmark_group("sensitivity");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(3));
    for (name, order) in [("order1", Order::First), ("order2", Order::Second)] {
        group.bench_function(format!("noise_mean_delta_koopman_{name}/M{m}_Q{q}"), |b| {
            b.iter(|| {
                black_box(
                    noise_mean_delta_koopman(&d, black_box(&data), &fit, &noise, order).unwrap(),
                )
            })
        });
    }
    let s = 32;
    group.bench_function(format!("noise_ensemble_S{s}/M{m}_Q{q}"), |b| {
        b.iter(|| black_box(noise_ensemble(&d, black_box(&data), &fit, &noise, s, 7).unwrap()))
    });
    group.finish();
}

criterion_group!(benches, bench_sensitivity);
criterion_main!(benches);
