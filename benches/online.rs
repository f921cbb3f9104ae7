//! Benchmarks of the per-step (online) path:
//! - `OnlineEstimator::step` (prediction, estimated error, ensemble spread) at Q = 20 (Van der
//!   Pol, Polynomial degree 3 on nz = 3) and Q = 56 (a unicycle robot's 3 states + 2 inputs,
//!   Polynomial degree 3 on nz = 5, synthetic data), with 32 ensemble members;
//! - the modal per-step path (`Psi(z) D_modal`, `D_modal` = `EigenSensitivity::modal_error_matrix`
//!   with all modes, precomputed) against the paper's per-element formula (eqs. first_term /
//!   pred_error, method.md "Eigen-sensitivities") with its pretrained tensors `c_lambda` (Q^3),
//!   `c_xi`, `c_w` (Q^4 each), at Q = 56. The per-element formula is written here as a slow
//!   reference (it is not library code); the setup checks that both agree to 1e-8 relative.
//!
//! Run: `cargo bench --bench online`.

#![allow(clippy::needless_range_loop)] // the slow reference mirrors the paper's index notation

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use faer::{c64, Mat, MatRef};
use koopfast::data::{Data, Trajectory};
use koopfast::dictionary::{AnyDictionary, Dictionary, Polynomial};
use koopfast::edmd::{self, select_columns, EdmdFit};
use koopfast::eigen_sensitivity::{paper_tensors, EigenSensitivity};
use koopfast::linalg::Regularization;
use koopfast::noise::NoiseModel;
use koopfast::online::OnlineEstimator;
use koopfast::sensitivity::{noise_ensemble, noise_mean_delta_koopman, Order};
use koopfast::spectrum::Spectrum;

mod common;
use common::{vanderpol, Lcg};

/// Synthetic unicycle data: `n_traj` trajectories of `len` pairs from the origin, commands
/// (v, omega) ~ U[0, 0.5] x U[-1, 1] redrawn every 0.1 s (chattering) and integrated at 100 Hz;
/// observed x, y with noise U[0, c]. States (len + 1) x 3 and inputs (len + 1) x 2, row-major.
fn unicycle(n_traj: usize, len: usize, c: f64, seed: u64) -> Vec<(Vec<f64>, Vec<f64>)> {
    let mut rng = Lcg(seed);
    (0..n_traj)
        .map(|_| {
            let (mut px, mut py, mut th) = (0.0f64, 0.0f64, 0.0f64);
            let mut xs = Vec::with_capacity(3 * (len + 1));
            let mut us = Vec::with_capacity(2 * (len + 1));
            for _ in 0..=len {
                let (v, w) = (rng.uniform(0.0, 0.5), rng.uniform(-1.0, 1.0));
                xs.extend([px + c * rng.next_f64(), py + c * rng.next_f64(), th]);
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

/// A fitted model with its second-order noise-mean `dK` and a 32-member ensemble, ready for the
/// online step; `z_test` holds a few query points (row-major, nz each).
struct Setup {
    dict: AnyDictionary,
    fit: EdmdFit,
    dk: Mat<f64>,
    ensemble: Vec<Mat<f64>>,
    z_test: Vec<Vec<f64>>,
}

fn prepare(
    dict: AnyDictionary,
    nx: usize,
    nu: usize,
    trajs: &[(Vec<f64>, Vec<f64>)],
    noise: &NoiseModel,
) -> Setup {
    let ts = trajs
        .iter()
        .map(|(x, u)| Trajectory {
            x,
            u,
            len: x.len() / nx,
        })
        .collect();
    let data = Data::new(nx, nu, ts).unwrap();
    let fit = edmd::fit(&dict, &data, Regularization::Pinv { rcond: 1e-12 }).unwrap();
    let dk = noise_mean_delta_koopman(&dict, &data, &fit, noise, Order::Second)
        .unwrap()
        .dk;
    let ensemble = noise_ensemble(&dict, &data, &fit, noise, 32, 11).unwrap();
    let nz = nx + nu;
    let (x, u) = &trajs[0];
    let z_test = (0..8)
        .map(|r| {
            let r = 3 * r + 1;
            let mut z = x[r * nx..(r + 1) * nx].to_vec();
            z.extend_from_slice(&u[r * nu..(r + 1) * nu]);
            debug_assert_eq!(z.len(), nz);
            z
        })
        .collect();
    Setup {
        dict,
        fit,
        dk,
        ensemble,
        z_test,
    }
}

fn vanderpol_setup() -> Setup {
    let (m, seed, level) = (20_000, 42, 0.2);
    let (xs, us) = vanderpol(m, level, seed);
    let mut rng = Lcg(seed);
    let x0 = [rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)];
    let noise = NoiseModel::Uniform {
        low: vec![0.0; 2],
        high: vec![level * x0[0].abs(), level * x0[1].abs()],
    };
    prepare(
        Polynomial::new(3, 3).unwrap().into(),
        2,
        1,
        &[(xs, us)],
        &noise,
    )
}

fn unicycle_setup() -> Setup {
    let level = 0.25;
    let trajs = unicycle(400, 50, level, 5);
    let noise = NoiseModel::Uniform {
        low: vec![0.0; 3],
        high: vec![level, level, 0.0],
    };
    prepare(Polynomial::new(5, 3).unwrap().into(), 3, 2, &trajs, &noise)
}

fn bench_step(c: &mut Criterion) {
    let mut group = c.benchmark_group("online_step");
    group.measurement_time(Duration::from_secs(2));
    for (name, s) in [
        ("vanderpol", vanderpol_setup()),
        ("unicycle", unicycle_setup()),
    ] {
        let sel = s.dict.selection();
        let (q, nz) = (s.dict.n_features(), sel.len());
        let f = select_columns(s.fit.k.as_ref(), &sel);
        let d = select_columns(s.dk.as_ref(), &sel);
        let est = OnlineEstimator::new(s.dict.clone(), &f, &d, &s.ensemble).unwrap();
        let nx = nz - if name == "vanderpol" { 1 } else { 2 };
        let (mut p, mut e, mut sd) = (vec![0.0; nx], vec![0.0; nx], vec![0.0; nx]);
        let mut k = 0;
        group.bench_function(format!("{name}_Q{q}_S{}", s.ensemble.len()), |b| {
            b.iter(|| {
                k = (k + 1) % s.z_test.len();
                est.step(black_box(&s.z_test[k]), &mut p, &mut e, &mut sd)
                    .unwrap();
                black_box((&p, &e, &sd));
            })
        });
    }
    group.finish();
}

/// The paper's per-element prediction error for one step (eqs. first_term / pred_error):
/// `sum_{a,b} dK_ab sum_q [ (c_w^{ab}_q B) lambda_q (Psi xi_q) + (w_q* B) c_lambda^{ab}_q (Psi xi_q)
///  + (w_q* B) lambda_q (Psi c_xi^{ab}_q) ]`, real part (nz). Tensor layouts as
/// `koopfast::eigen_sensitivity::paper_tensors`: `c_lambda[q][a][b]`, `c_xi[q][a][b][r]`,
/// `c_w[q][a][b][r]`. Cost `O(Q^4)` per step (the `Psi c_xi` contractions).
struct PaperReference {
    q: usize,
    lambda: Vec<c64>,
    xi: Mat<c64>,
    /// `w_q* B`, row-major Q x nz.
    wb: Vec<c64>,
    sel: Vec<usize>,
    dk: Vec<f64>,
    cl: Vec<c64>,
    cxi: Vec<c64>,
    cw: Vec<c64>,
}

impl PaperReference {
    fn new(spec: &Spectrum, dk: MatRef<'_, f64>, sel: &[usize]) -> Self {
        let q = spec.eigenvalues.len();
        let (cl, cxi, cw) = paper_tensors(spec, 56, 1e-8).unwrap();
        let nz = sel.len();
        let mut wb = Vec::with_capacity(q * nz);
        for m in 0..q {
            wb.extend(sel.iter().map(|&s| spec.w[(m, s)]));
        }
        let dk = (0..q * q).map(|ab| dk[(ab / q, ab % q)]).collect();
        PaperReference {
            q,
            lambda: spec.eigenvalues.clone(),
            xi: spec.xi.clone(),
            wb,
            sel: sel.to_vec(),
            dk,
            cl,
            cxi,
            cw,
        }
    }

    fn step(&self, psi: &[f64], out: &mut [f64]) {
        let (q, nz) = (self.q, self.sel.len());
        let zero = c64::new(0.0, 0.0);
        let mut acc = vec![zero; nz];
        for m in 0..q {
            let mut phi = zero;
            for r in 0..q {
                phi += self.xi[(r, m)] * psi[r];
            }
            let (lam, wb) = (self.lambda[m], &self.wb[m * nz..(m + 1) * nz]);
            for ab in 0..q * q {
                let d = self.dk[ab];
                let base = m * q * q + ab;
                let cxi = &self.cxi[base * q..(base + 1) * q];
                let cw = &self.cw[base * q..(base + 1) * q];
                let mut psi_cxi = zero;
                for r in 0..q {
                    psi_cxi += cxi[r] * psi[r];
                }
                let cl = self.cl[base];
                for j in 0..nz {
                    let t = cw[self.sel[j]] * lam * phi + wb[j] * cl * phi + wb[j] * lam * psi_cxi;
                    acc[j] += t * d;
                }
            }
        }
        for (o, a) in out.iter_mut().zip(&acc) {
            *o = a.re;
        }
    }
}

fn max_rel(a: &[f64], b: &[f64]) -> f64 {
    let scale = b
        .iter()
        .fold(0.0f64, |s, v| s.max(v.abs()))
        .max(f64::MIN_POSITIVE);
    a.iter()
        .zip(b)
        .fold(0.0f64, |s, (x, y)| s.max((x - y).abs()))
        / scale
}

fn bench_modal_vs_paper(c: &mut Criterion) {
    let s = unicycle_setup();
    let sel = s.dict.selection();
    let (q, nz) = (s.dict.n_features(), sel.len());
    let spec = Spectrum::new(s.fit.k.as_ref()).unwrap();
    let all: Vec<usize> = (0..q).collect();
    let modal = |dk: MatRef<'_, f64>| {
        let e =
            EigenSensitivity::new(&spec, dk, 1e-8).expect("the Q = 56 spectrum must be separated");
        e.modal_error_matrix(&spec, &sel, &all).unwrap()
    };
    let d_modal = modal(s.dk.as_ref());
    let reference = PaperReference::new(&spec, s.dk.as_ref(), &sel);

    // Check once: Psi D_modal equals the per-element formula (and, with every mode, Psi dK B).
    let d_direct = select_columns(s.dk.as_ref(), &sel);
    let mut psi = vec![0.0; q];
    let (mut worst_paper, mut worst_direct) = (0.0f64, 0.0f64);
    for z in &s.z_test {
        s.dict.eval(z, &mut psi, None, None);
        let row = |d: &Mat<f64>| {
            (0..nz)
                .map(|j| (0..q).map(|r| psi[r] * d[(r, j)]).sum::<f64>())
                .collect::<Vec<_>>()
        };
        let (m, dir) = (row(&d_modal), row(&d_direct));
        let mut p = vec![0.0; nz];
        reference.step(&psi, &mut p);
        worst_paper = worst_paper.max(max_rel(&p, &m));
        worst_direct = worst_direct.max(max_rel(&dir, &m));
    }
    eprintln!(
        "modal vs paper per-element formula at Q = {q}: max relative difference {worst_paper:.2e}; \
         modal vs direct Psi dK B: {worst_direct:.2e}; cond(Xi) = {:.2e}, min eigenvalue gap = {:.2e}",
        spec.condition, spec.min_gap
    );
    assert!(
        worst_paper <= 1e-8,
        "the paper's per-element formula and the modal path disagree: {worst_paper:.3e} > 1e-8 relative"
    );

    let f = select_columns(s.fit.k.as_ref(), &sel);
    let est = OnlineEstimator::new(s.dict.clone(), &f, &d_modal, &[]).unwrap();
    let (mut p, mut e, mut sd) = (vec![0.0; nz], vec![0.0; nz], vec![0.0; nz]);
    let mut group = c.benchmark_group("modal_vs_paper_Q56");
    group.measurement_time(Duration::from_secs(2));
    let mut k = 0;
    group.bench_function(format!("modal_step_Q{q}"), |b| {
        b.iter(|| {
            k = (k + 1) % s.z_test.len();
            est.step(black_box(&s.z_test[k]), &mut p, &mut e, &mut sd)
                .unwrap();
            black_box((&p, &e));
        })
    });
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(3));
    group.bench_function(format!("modal_offline_precompute_Q{q}"), |b| {
        b.iter(|| {
            let spec = Spectrum::new(black_box(s.fit.k.as_ref())).unwrap();
            let e = EigenSensitivity::new(&spec, s.dk.as_ref(), 1e-8).unwrap();
            black_box(e.modal_error_matrix(&spec, &sel, &all))
        })
    });
    let mut out = vec![0.0; nz];
    group.bench_function(format!("paper_per_element_step_Q{q}"), |b| {
        b.iter(|| {
            k = (k + 1) % s.z_test.len();
            s.dict.eval(black_box(&s.z_test[k]), &mut psi, None, None);
            reference.step(&psi, &mut out);
            black_box(&out);
        })
    });
    group.finish();
}

/// Bulk calls (issue 16): `OnlineEstimator::step_batch` of 10,000 rows (unicycle, Q = 56, S = 32)
/// on rayon pools of 1 and 2 threads (target: 2 threads at least 1.6x one on 2 cores).
fn bench_step_batch(c: &mut Criterion) {
    let s = unicycle_setup();
    let sel = s.dict.selection();
    let f = select_columns(s.fit.k.as_ref(), &sel);
    let d = select_columns(s.dk.as_ref(), &sel);
    let est = OnlineEstimator::new(s.dict.clone(), &f, &d, &s.ensemble).unwrap();
    let (n, nz, k) = (10_000, 5, 3);
    let z: Vec<f64> = (0..n)
        .flat_map(|r| s.z_test[r % s.z_test.len()].clone())
        .collect();
    assert_eq!(z.len(), n * nz);
    let mut group = c.benchmark_group("bulk_step_batch");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(3));
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let (mut p, mut e, mut sd) = (vec![0.0; n * k], vec![0.0; n * k], vec![0.0; n * k]);
        group.bench_function(format!("rows{n}_Q56_S32/threads{threads}"), |b| {
            b.iter(|| {
                pool.install(|| est.step_batch(black_box(&z), &mut p, &mut e, &mut sd, k))
                    .unwrap();
                black_box((&p, &e, &sd));
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_step, bench_modal_vs_paper, bench_step_batch);
criterion_main!(benches);
