//! Benchmark of the Koopman layer's per-step solve, `KoopmanRefiner::refine`, at H = 1 (the
//! one-step layer) and H = 3 (the input held for three holds, the robot study's default), on a
//! model fitted to synthetic unicycle data like the robot study's training protocol: 10 trials of
//! 300 holds from the origin, commands (v, omega) ~ U[0, 0.6] x U[-1.5, 1.5] held 3-9 holds,
//! integrated at 100 Hz; dictionary `Trigonometric(angles = [theta], multipliers = [v, omega])`
//! (Q = 12). Weights (1, 1, 0) on (x, y, theta), rho = 0.002, bounds [-1, 1] x [-3, 3].
//!
//! `koopman_layer`: one control step of the Koopman layer built from a fitted model and its
//! deconvolved correction (`KoopmanLayer::step`, H = 3), the plain correction (`trust = None`)
//! against the trust layer (`trust = band`: the support check and one Newton step of each of
//! the 20 jackknife members), on the same model and the same steps: the model is fitted to the
//! same protocol with uniform noise U[0, 0.5] x U[0, 1] on x, y (the robot study's c = 0.5).
//!
//! Run: `cargo bench --bench control`.

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use koopfast::control::KoopmanRefiner;
use koopfast::data::{Data, Trajectory};
use koopfast::dictionary::{AnyDictionary, Dictionary, Trigonometric};
use koopfast::edmd;
use koopfast::linalg::Regularization;
use koopfast::model::{Estimator, Features, FittedModel};
use koopfast::noise::NoiseModel;
use koopfast::noise_sensitivity::SensitivityOptions;
use koopfast::trust::{KoopmanLayer, LayerOptions, Trust};

mod common;
use common::Lcg;

/// 10 trials x 300 holds of chattering commands on the ideal unicycle (states 301 x 3, inputs
/// 301 x 2 per trial, row-major; the last input is a filler).
fn training() -> Vec<(Vec<f64>, Vec<f64>)> {
    let mut rng = Lcg(7);
    (0..10)
        .map(|_| {
            let (mut px, mut py, mut th) = (0.0f64, 0.0f64, 0.0f64);
            let (mut v, mut w, mut left) = (0.0, 0.0, 0usize);
            let mut xs = Vec::with_capacity(3 * 301);
            let mut us = Vec::with_capacity(2 * 301);
            for _ in 0..=300 {
                if left == 0 {
                    v = rng.uniform(0.0, 0.6);
                    w = rng.uniform(-1.5, 1.5);
                    left = 3 + (rng.next_f64() * 7.0) as usize;
                }
                left -= 1;
                xs.extend([px, py, th]);
                us.extend([v, w]);
                for _ in 0..10 {
                    px += 0.01 * v * th.cos();
                    py += 0.01 * v * th.sin();
                    th += 0.01 * w;
                }
            }
            (xs, us)
        })
        .collect()
}

/// The trajectories (x: len x 3, u: len x 2, row-major) as the core's training data.
fn data_of(trajs: &[(Vec<f64>, Vec<f64>)]) -> Data<'_> {
    let ts = trajs
        .iter()
        .map(|(x, u)| Trajectory {
            x,
            u,
            len: x.len() / 3,
        })
        .collect();
    Data::new(3, 2, ts).unwrap()
}

/// The state columns of `K B` (row-major Q x 3) of the fitted model.
fn fitted(dict: &AnyDictionary) -> Vec<f64> {
    let trajs = training();
    let data = data_of(&trajs);
    let fit = edmd::fit(dict, &data, Regularization::Pinv { rcond: 1e-12 }).unwrap();
    let sel = dict.selection();
    let q = dict.n_features();
    let mut f = Vec::with_capacity(q * 3);
    for r in 0..q {
        for &s in &sel[..3] {
            f.push(fit.k[(r, s)]);
        }
    }
    f
}

fn bench_refine(c: &mut Criterion) {
    let dict: AnyDictionary = Trigonometric::new(5, vec![2], vec![3, 4]).unwrap().into();
    let f = fitted(&dict);
    let mut group = c.benchmark_group("koopman_refine");
    group.measurement_time(Duration::from_secs(3));
    for h in [1usize, 3] {
        let mut r = KoopmanRefiner::new(
            dict.clone(),
            &f,
            3,
            h,
            &[1.0, 1.0, 0.0],
            &[0.002, 0.002],
            &[-1.0, -3.0],
            &[1.0, 3.0],
            20,
        )
        .unwrap();
        // Poses along a unit semicircle, nominal inputs near its feedforward, targets where a
        // slightly different input would take the model (a reachable, nontrivial problem).
        let mut rng = Lcg(3);
        let cases: Vec<([f64; 3], [f64; 2], [f64; 3])> = (0..16)
            .map(|i| {
                let a = 0.2 * i as f64;
                let x = [a.sin() + 0.02, 1.0 - a.cos() - 0.02, a + 0.05];
                let uo = [rng.uniform(0.2, 0.5), rng.uniform(0.0, 0.6)];
                let us = [
                    uo[0] + rng.uniform(-0.1, 0.1),
                    uo[1] + rng.uniform(-0.3, 0.3),
                ];
                let mut t = [0.0; 3];
                r.rollout(&x, &us, &mut t, None).unwrap();
                (x, uo, t)
            })
            .collect();
        let mut u = [0.0; 2];
        let mut k = 0usize;
        group.bench_function(format!("H={h}"), |b| {
            b.iter(|| {
                let (x, uo, t) = &cases[k % cases.len()];
                k += 1;
                black_box(r.refine(black_box(x), uo, t, &mut u).unwrap());
            })
        });
    }
    group.finish();
}

fn bench_layer(c: &mut Criterion) {
    let dict: AnyDictionary = Trigonometric::new(5, vec![2], vec![3, 4]).unwrap().into();
    let mut rng = Lcg(11);
    let noisy: Vec<(Vec<f64>, Vec<f64>)> = training()
        .into_iter()
        .map(|(mut x, u)| {
            for row in x.chunks_mut(3) {
                row[0] += rng.uniform(0.0, 0.5);
                row[1] += rng.uniform(0.0, 1.0);
            }
            (x, u)
        })
        .collect();
    let data = data_of(&noisy);
    let model = std::sync::Arc::new(
        FittedModel::fit(
            Features::Dictionary(dict),
            &data,
            Regularization::Pinv { rcond: 1e-12 },
        )
        .unwrap(),
    );
    let noise = NoiseModel::Uniform {
        low: vec![0.0; 3],
        high: vec![0.5, 1.0, 0.0],
    };
    let sens = model
        .noise_sensitivity(
            &noise,
            &SensitivityOptions {
                estimator: Estimator::Deconvolved,
                n_samples: 0,
                seed: 0,
                n_blocks: 20,
                gap_tol: 1e-8,
            },
        )
        .unwrap();
    let mut group = c.benchmark_group("koopman_layer");
    group.measurement_time(Duration::from_secs(3));
    let mut rng = Lcg(3);
    let cases: Vec<([f64; 3], [f64; 2], [f64; 3])> = (0..16)
        .map(|i| {
            let a = 0.2 * i as f64;
            let x = [a.sin() + 0.02, 1.0 - a.cos() - 0.02, a + 0.05];
            let uo = [rng.uniform(0.2, 0.5), rng.uniform(0.0, 0.6)];
            // the reference three holds ahead on the semicircle (v = omega = 0.314)
            let b = a + 3.0 * 0.1 * 0.314;
            (x, uo, [b.sin(), 1.0 - b.cos(), b])
        })
        .collect();
    for (name, trust) in [("plain", Trust::None), ("trust", Trust::Band)] {
        let opts = LayerOptions {
            weights: &[1.0, 1.0, 0.0],
            rho: &[0.002, 0.002],
            lo: &[-1.0, -3.0],
            hi: &[1.0, 3.0],
            horizon: 3,
            iters: 20,
            trust,
            trust_level: 0.95,
        };
        let mut layer = KoopmanLayer::new(&model, Some(&sens), &opts).unwrap();
        let (mut u, mut refined, mut std) = ([0.0; 2], [0.0; 2], [0.0; 2]);
        let mut k = 0usize;
        group.bench_function(format!("H=3_{name}"), |b| {
            b.iter(|| {
                let (x, uo, t) = &cases[k % cases.len()];
                k += 1;
                black_box(
                    layer
                        .step(black_box(x), uo, t, &mut u, &mut refined, &mut std)
                        .unwrap(),
                );
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_refine, bench_layer);
criterion_main!(benches);
