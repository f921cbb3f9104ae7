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
use koopfast::data::{Data, Trajectory};
use koopfast::dictionary::{AnyDictionary, Dictionary, Polynomial};
use koopfast::edmd;
use koopfast::linalg::Regularization;

/// Tiny deterministic LCG (Knuth's MMIX constants); uniform on [0, 1) from the top 53 bits.
struct Lcg(u64);

impl Lcg {
    fn next_f64(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (self.0 >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next_f64()
    }
}

/// Van der Pol vector field `x1' = 2 x2`, `x2' = -0.8 x1 + 2 x2 - 10 x1^2 x2 + u`.
fn vdp(x: [f64; 2], u: f64) -> [f64; 2] {
    [
        2.0 * x[1],
        -0.8 * x[0] + 2.0 * x[1] - 10.0 * x[0] * x[0] * x[1] + u,
    ]
}

/// One RK4 step of length `h`, input held.
fn rk4(x: [f64; 2], u: f64, h: f64) -> [f64; 2] {
    let add = |a: [f64; 2], k: [f64; 2], s: f64| [a[0] + s * k[0], a[1] + s * k[1]];
    let k1 = vdp(x, u);
    let k2 = vdp(add(x, k1, 0.5 * h), u);
    let k3 = vdp(add(x, k2, 0.5 * h), u);
    let k4 = vdp(add(x, k3, h), u);
    [
        x[0] + h / 6.0 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]),
        x[1] + h / 6.0 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]),
    ]
}

/// One Van der Pol trajectory with `n_pairs` pairs: states (n_pairs + 1) x 2 with the paper's
/// noise U[0, c |x(0)|] added, inputs (n_pairs + 1) x 1 (the last one a filler), row-major.
fn vanderpol(n_pairs: usize, c: f64, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = Lcg(seed);
    let mut x = [rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)];
    let scale = [c * x[0].abs(), c * x[1].abs()];
    let n = n_pairs + 1;
    let mut xs = Vec::with_capacity(2 * n);
    let mut us = Vec::with_capacity(n);
    for _ in 0..n {
        let u = rng.uniform(-1.0, 1.0);
        xs.push(x[0] + scale[0] * rng.next_f64());
        xs.push(x[1] + scale[1] * rng.next_f64());
        us.push(u);
        x = rk4(x, u, 0.01);
    }
    (xs, us)
}

fn bench_dictionary(c: &mut Criterion) {
    let mut group = c.benchmark_group("dictionary_eval_per_snapshot");
    group.measurement_time(Duration::from_secs(2));
    let mut rng = Lcg(7);
    for (nz, degree) in [(3usize, 3usize), (5, 3)] {
        let d: AnyDictionary = Polynomial::new(nz, degree).unwrap().into();
        let q = d.n_features();
        let z: Vec<f64> = (0..nz).map(|_| rng.uniform(-1.0, 1.0)).collect();
        let mut psi = vec![0.0; q];
        let mut jac = vec![0.0; q * nz];
        let mut hess = vec![0.0; q * nz * nz];
        group.bench_function(format!("values/nz{nz}_deg{degree}_Q{q}"), |b| {
            b.iter(|| {
                d.eval(black_box(&z), &mut psi, None, None);
                black_box(&psi);
            })
        });
        group.bench_function(format!("values+jacobian/nz{nz}_deg{degree}_Q{q}"), |b| {
            b.iter(|| {
                d.eval(black_box(&z), &mut psi, Some(&mut jac), None);
                black_box((&psi, &jac));
            })
        });
        group.bench_function(
            format!("values+jacobian+hessian/nz{nz}_deg{degree}_Q{q}"),
            |b| {
                b.iter(|| {
                    d.eval(black_box(&z), &mut psi, Some(&mut jac), Some(&mut hess));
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
    let q = d.n_features();
    let data = Data::new(
        2,
        1,
        vec![Trajectory {
            x: &xs,
            u: &us,
            len: m + 1,
        }],
    )
    .unwrap();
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
}

criterion_group!(benches, bench_dictionary, bench_fit);
criterion_main!(benches);
