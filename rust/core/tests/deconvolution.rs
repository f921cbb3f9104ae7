//! Tests of the deconvolved (corrected-score) EDMDc and of the per-coordinate noise moments,
//! against independent computations: numerical integration, Monte Carlo over noise draws, exact
//! expectations over sampled noise, a naive per-snapshot transcription of method.md written here
//! (complex exponentials, uncentered moments, its own products of features), explicit refits.
//!
//! Meant for `cargo test --release` (about 15 s): the Monte Carlo, quadrature and M = 2e5
//! convergence tests are slow in a debug build. `second_order_caution_study` (ignored, slow) is
//! the full Monte Carlo study of the second-order double count behind docs/method.md, asserted:
//! `-- --ignored --nocapture` also prints its table.

// Transcriptions of formulas index several arrays in lockstep.
#![allow(clippy::needless_range_loop)]

use faer::{c64, Mat, MatRef};
use koopfast::deconvolution::{
    check_support, deconvolved_fit, CoordinateNoise, DeconvolvedAccumulator, DeconvolvedFit,
};
use koopfast::dictionary::{
    AnyDictionary, Atom, Bump, Concat, Dictionary, Polynomial, RadialBasis, RbfKind, Term,
    Trigonometric, Wave,
};
use koopfast::edmd::fit;
use koopfast::features::Precomputed;
use koopfast::linalg::Regularization;
use koopfast::noise::{Marginal, NoiseModel, Stream};
use koopfast::KoopError;

mod common;
use common::{data_of, same_bits, vdp_traj, Lcg, Traj};

const PINV: Regularization = Regularization::Pinv { rcond: 1e-12 };

// ---------------------------------------------------------------------------------------------
// Helpers
// ---------------------------------------------------------------------------------------------

/// i.i.d. snapshots uniform on [-amp, amp] (nx states, nu inputs).
fn random_traj(len: usize, nx: usize, nu: usize, amp: f64, rng: &mut Lcg) -> Traj {
    Traj {
        x: rng.vec(nx * len, -amp, amp),
        u: rng.vec(nu * len, -amp, amp),
        len,
    }
}

/// One draw of the noise (all `noise.nx()` coordinates) from `st`.
fn draw(noise: &NoiseModel, st: &mut Stream, out: &mut [f64]) {
    let zero = vec![0.0; out.len()];
    noise.centered_draw(st, &zero, out);
}

/// `trajs` with the noise added to the leading `noise.nx()` coordinates of every snapshot.
fn add_noise(trajs: &[Traj], nx: usize, nu: usize, noise: &NoiseModel, seed: u64) -> Vec<Traj> {
    let n = noise.nx();
    let mut e = vec![0.0; n];
    trajs
        .iter()
        .enumerate()
        .map(|(k, t)| {
            let mut t = t.clone();
            for r in 0..t.len {
                let mut st = Stream::new(seed, &[k as u64, r as u64]);
                draw(noise, &mut st, &mut e);
                for i in 0..n {
                    if i < nx {
                        t.x[r * nx + i] += e[i];
                    } else {
                        t.u[r * nu + i - nx] += e[i];
                    }
                }
            }
            t
        })
        .collect()
}

fn rel(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> f64 {
    (a - b).norm_l2() / b.norm_l2().max(1e-300)
}

fn max_abs_rel(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> f64 {
    let mut d: f64 = 0.0;
    let mut s: f64 = 0.0;
    for i in 0..a.nrows() {
        for j in 0..a.ncols() {
            d = d.max((a[(i, j)] - b[(i, j)]).abs());
            s = s.max(b[(i, j)].abs());
        }
    }
    d / s.max(1e-300)
}

fn unsupported(r: koopfast::Result<DeconvolvedFit>) -> String {
    match r {
        Err(KoopError::Unsupported(m)) => m,
        other => panic!("expected Unsupported, got {:?}", other.map(|f| f.n_pairs)),
    }
}

/// Composite Simpson rule of `f` on `[a, b]` with `n` (even) intervals.
fn simpson(f: impl Fn(f64) -> f64, a: f64, b: f64, n: usize) -> f64 {
    let h = (b - a) / n as f64;
    let mut s = f(a) + f(b);
    for i in 1..n {
        let w = if i % 2 == 1 { 4.0 } else { 2.0 };
        s += w * f(a + i as f64 * h);
    }
    s * h / 3.0
}

/// `E[g(e)]` under a marginal, by quadrature (uniform, Gaussian) or the exact finite mean
/// (samples).
fn expect(m: &Marginal, g: impl Fn(f64) -> f64) -> f64 {
    match m {
        Marginal::Uniform { low, high } => {
            // Enough intervals for the oscillations of the widest test laws.
            let n = (20_000.0f64).max(4_000.0 * (high - low)) as usize & !1;
            simpson(&g, *low, *high, n) / (high - low)
        }
        Marginal::Gaussian { mean, std } => {
            let dens = |e: f64| {
                let t = (e - mean) / std;
                (-0.5 * t * t).exp() / (std * (2.0 * std::f64::consts::PI).sqrt())
            };
            simpson(
                |e| g(e) * dens(e),
                mean - 14.0 * std,
                mean + 14.0 * std,
                40_000,
            )
        }
        Marginal::Samples { values } => {
            values.iter().map(|&v| g(v)).sum::<f64>() / values.len() as f64
        }
        Marginal::Laplace { mean, scale } => {
            // Each half-line separately (the density has a kink at the mean).
            let dens = |e: f64| (-(e - mean).abs() / scale).exp() / (2.0 * scale);
            let f = |e: f64| g(e) * dens(e);
            simpson(f, mean - 70.0 * scale, *mean, 40_000)
                + simpson(f, *mean, mean + 70.0 * scale, 40_000)
        }
    }
}

fn marginals_for_tests() -> Vec<Marginal> {
    let mut rng = Lcg(77);
    // A skewed sample law (squares of uniforms, shifted): not symmetric, nonzero mean.
    let values: Vec<f64> = (0..257).map(|_| 0.3 * rng.next().powi(2) - 0.02).collect();
    vec![
        Marginal::Uniform {
            low: 0.0,
            high: 0.3,
        },
        Marginal::Uniform {
            low: -0.12,
            high: 0.05,
        },
        Marginal::Gaussian {
            mean: 0.04,
            std: 0.11,
        },
        Marginal::Gaussian {
            mean: -0.2,
            std: 0.03,
        },
        Marginal::Samples { values },
        Marginal::Laplace {
            mean: 0.05,
            scale: 0.08,
        },
        Marginal::Laplace {
            mean: -0.1,
            scale: 0.02,
        },
    ]
}

// ---------------------------------------------------------------------------------------------
// 1. Per-coordinate noise moments
// ---------------------------------------------------------------------------------------------

#[test]
fn marginal_moments_match_integrals() {
    let mut cases = marginals_for_tests();
    // Wide uniform laws so that k d spans the series, recursion and quadrature ranges.
    for d in [0.004, 0.7, 1.3, 2.9, 8.0, 31.0, 75.0] {
        cases.push(Marginal::Uniform {
            low: 0.2 - d,
            high: 0.2 + d,
        });
    }
    for m in &cases {
        for k in [0.0, 1.0, -1.0, 2.0, 3.0, 0.37] {
            let n = 8;
            let mm = m.mixed_moments(n, k);
            assert_eq!(mm.len(), n + 1);
            for j in 0..=n {
                let re = expect(m, |e| e.powi(j as i32) * (k * e).cos());
                let im = expect(m, |e| e.powi(j as i32) * (k * e).sin());
                let scale = expect(m, |e| e.abs().powi(j as i32)).max(1e-300);
                let err = ((mm[j].re - re).powi(2) + (mm[j].im - im).powi(2)).sqrt() / scale;
                assert!(
                    err < 1e-11,
                    "{m:?} k={k} j={j}: {:?} vs ({re}, {im}), rel err {err:.2e}",
                    mm[j]
                );
            }
            let phi = m.characteristic(k);
            assert_eq!(phi, mm[0]);
            let raw = m.raw_moments(n);
            for j in 0..=n {
                let e = expect(m, |e| e.powi(j as i32));
                let scale = expect(m, |e| e.abs().powi(j as i32)).max(1e-300);
                assert!((raw[j] - e).abs() < 1e-11 * scale, "{m:?} raw moment {j}");
            }
        }
        let c = m.centered();
        assert!(c.mean().abs() < 1e-15, "{c:?}");
        assert!((c.raw_moments(2)[2] - (m.raw_moments(2)[2] - m.mean().powi(2))).abs() < 1e-14);
    }
}

/// Narrow uniform intervals far from 0: the naive closed form `(h^(j+1) - l^(j+1)) / ((j+1)(h-l))`
/// cancels catastrophically; the midpoint expansion must stay exact.
#[test]
fn uniform_moments_stable_for_narrow_intervals() {
    for (l, w) in [(1.0, 1e-9), (-3.0, 1e-12), (100.0, 1e-6), (0.5, 0.0)] {
        let m = Marginal::Uniform {
            low: l,
            high: l + w,
        };
        let raw = m.raw_moments(6);
        for j in 0..=6 {
            // E[(l + w t)^j], t ~ U[0, 1], expanded around the LOW end: sum_i C(j,i) l^(j-i) w^i / (i+1).
            let mut exact = 0.0;
            let mut binom = 1.0;
            for i in 0..=j {
                exact += binom * l.powi((j - i) as i32) * w.powi(i as i32) / (i + 1) as f64;
                binom = binom * (j - i) as f64 / (i + 1) as f64;
            }
            assert!(
                (raw[j] - exact).abs() <= 4.0 * f64::EPSILON * exact.abs(),
                "[{l}, {l} + {w}] moment {j}: {} vs {exact}",
                raw[j]
            );
        }
        let k = 2.5;
        let phi = m.characteristic(k);
        // phi = exp(i k l) (exp(i k w) - 1) / (i k w) = exp(i k (l + w/2)) sinc(k w / 2).
        let t = 0.5 * k * w;
        let sinc = if t == 0.0 { 1.0 } else { t.sin() / t };
        let c = l + 0.5 * w;
        let expect = c64::new((k * c).cos(), (k * c).sin()) * sinc;
        assert!(
            (phi - expect).norm() < 4.0 * f64::EPSILON,
            "phi {phi:?} vs {expect:?}"
        );
    }
}

#[test]
fn gaussian_moments_closed_forms() {
    let (m, s) = (0.3f64, 0.2f64);
    let g = Marginal::Gaussian { mean: m, std: s };
    let raw = g.raw_moments(4);
    let expect = [
        1.0,
        m,
        m * m + s * s,
        m.powi(3) + 3.0 * m * s * s,
        m.powi(4) + 6.0 * m * m * s * s + 3.0 * s.powi(4),
    ];
    for j in 0..=4 {
        assert!((raw[j] - expect[j]).abs() < 1e-15, "moment {j}");
    }
    let k = 1.7;
    let phi = g.characteristic(k);
    let e = c64::new((k * m).cos(), (k * m).sin()) * (-0.5 * k * k * s * s).exp();
    assert!((phi - e).norm() < 1e-16);
    // E[e exp(i k e)] = phi (m + i k s^2).
    let mm = g.mixed_moments(1, k);
    assert!((mm[1] - e * c64::new(m, k * s * s)).norm() < 1e-16);
}

#[test]
fn noise_model_marginals() {
    let n = NoiseModel::Samples {
        rows: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
        nx: 2,
    };
    assert_eq!(
        n.marginal(1).unwrap(),
        Marginal::Samples {
            values: vec![2.0, 4.0, 6.0]
        }
    );
    assert!(matches!(n.marginal(2), Err(KoopError::InvalidArgument(_))));
    let u = NoiseModel::Uniform {
        low: vec![0.0, 1.0],
        high: vec![0.5, 2.0],
    };
    assert_eq!(
        u.marginals()[1],
        Marginal::Uniform {
            low: 1.0,
            high: 2.0
        }
    );
}

// ---------------------------------------------------------------------------------------------
// 2. Per-coordinate estimators are unbiased
// ---------------------------------------------------------------------------------------------

fn atoms_for(m: &Marginal) -> Vec<Atom> {
    let mut v = Vec::new();
    for p in 0..=6 {
        v.push(Atom::power(p));
    }
    for k in [1, 2] {
        for p in 0..=2 {
            for wave in [Wave::Cos(k), Wave::Sin(k)] {
                v.push(Atom {
                    power: p,
                    wave,
                    bump: None,
                });
            }
        }
    }
    if matches!(m, Marginal::Gaussian { .. }) {
        for p in 0..=3 {
            for (a, c) in [(2.0, 0.3), (9.0, -0.2)] {
                v.push(Atom {
                    power: p,
                    wave: Wave::One,
                    bump: Some(Bump { a, center: c }),
                });
            }
        }
    }
    v
}

/// `E[est(x + e)] = atom(x)` by quadrature (exact mean for samples) to ~1e-10, and by Monte Carlo
/// over 200,000 draws within 5 standard errors.
#[test]
fn atom_estimators_are_unbiased() {
    for m in marginals_for_tests() {
        let noise = CoordinateNoise::of(&m);
        for atom in atoms_for(&m) {
            let est = noise.estimator(0, &atom).unwrap();
            for x in [-0.9, 0.0, 0.35, 1.2] {
                let clean = atom.value(x);
                let shift = noise.shift;
                // Quadrature / exact mean over the law.
                let mean = expect(&m, |e| est.eval(x + e - shift));
                let scale = expect(&m, |e| est.eval(x + e - shift).abs());
                assert!(
                    (mean - clean).abs() <= 1e-10 * scale.max(1.0),
                    "{m:?} {atom:?} x={x}: E[est] {mean} vs {clean}"
                );
            }
        }
    }
}

#[test]
fn atom_estimators_unbiased_monte_carlo() {
    let n_draws = 200_000;
    for (mi, m) in marginals_for_tests().into_iter().enumerate() {
        let noise = CoordinateNoise::of(&m);
        let model = match &m {
            Marginal::Uniform { low, high } => NoiseModel::Uniform {
                low: vec![*low],
                high: vec![*high],
            },
            Marginal::Gaussian { mean, std } => NoiseModel::Gaussian {
                mean: vec![*mean],
                std: vec![*std],
            },
            Marginal::Samples { values } => NoiseModel::Samples {
                rows: values.clone(),
                nx: 1,
            },
            Marginal::Laplace { mean, scale } => NoiseModel::Laplace {
                mean: vec![*mean],
                scale: vec![*scale],
            },
        };
        let mut st = Stream::new(1234 + mi as u64, &[]);
        let draws: Vec<f64> = (0..n_draws)
            .map(|_| {
                let mut e = [0.0];
                draw(&model, &mut st, &mut e);
                e[0]
            })
            .collect();
        for atom in atoms_for(&m) {
            let est = noise.estimator(0, &atom).unwrap();
            let x = 0.43;
            let (mut s1, mut s2) = (0.0, 0.0);
            for &e in &draws {
                let v = est.eval(x + e - noise.shift);
                s1 += v;
                s2 += v * v;
            }
            let n = n_draws as f64;
            let mean = s1 / n;
            let se = ((s2 / n - mean * mean).max(0.0) / n).sqrt();
            let clean = atom.value(x);
            assert!(
                (mean - clean).abs() <= 5.0 * se + 1e-12,
                "{m:?} {atom:?}: MC mean {mean} vs {clean} (SE {se:.2e})"
            );
        }
    }
}

// ---------------------------------------------------------------------------------------------
// 3. G_dec, A_dec against a naive per-snapshot transcription of method.md
// ---------------------------------------------------------------------------------------------

/// `coef * x^p * exp(i kappa x) * exp(-a (x - c)^2)` on one coordinate (complex exponentials,
/// so products only add exponents: an independent route from the library's real cos/sin rules).
#[derive(Clone, Copy, Debug)]
struct CAtom {
    coef: c64,
    p: u32,
    kappa: i32,
    bump: Option<(f64, f64)>,
}

/// A feature as, per coordinate, a sum of `CAtom`s (the feature is the product over coordinates).
type CFeature = Vec<Vec<CAtom>>;

fn one_catom() -> CAtom {
    CAtom {
        coef: c64::new(1.0, 0.0),
        p: 0,
        kappa: 0,
        bump: None,
    }
}

fn cfeature(t: &Term, nz: usize) -> CFeature {
    let mut f: CFeature = vec![vec![one_catom()]; nz];
    for (c, a) in &t.factors {
        let bump = a.bump.map(|b| (b.a, b.center));
        let mk = |coef: c64, kappa: i32| CAtom {
            coef,
            p: a.power,
            kappa,
            bump,
        };
        f[*c] = match a.wave {
            Wave::One => vec![mk(c64::new(1.0, 0.0), 0)],
            Wave::Cos(k) => vec![
                mk(c64::new(0.5, 0.0), k as i32),
                mk(c64::new(0.5, 0.0), -(k as i32)),
            ],
            Wave::Sin(k) => vec![
                mk(c64::new(0.0, -0.5), k as i32),
                mk(c64::new(0.0, 0.5), -(k as i32)),
            ],
        };
    }
    f[0].iter_mut().for_each(|a| a.coef *= t.coef);
    f
}

fn cproduct(f: &CFeature, g: &CFeature) -> CFeature {
    f.iter()
        .zip(g)
        .map(|(a, b)| {
            let mut out = Vec::new();
            for x in a {
                for y in b {
                    let (bump, k) = match (x.bump, y.bump) {
                        (None, b) | (b, None) => (b, 1.0),
                        (Some((a1, c1)), Some((a2, c2))) => {
                            let a = a1 + a2;
                            let c = (a1 * c1 + a2 * c2) / a;
                            // a1 (t-c1)^2 + a2 (t-c2)^2 = a (t-c)^2 + a1 c1^2 + a2 c2^2 - a c^2.
                            let rest = a1 * c1 * c1 + a2 * c2 * c2 - a * c * c;
                            (Some((a, c)), (-rest).exp())
                        }
                    };
                    out.push(CAtom {
                        coef: x.coef * y.coef * k,
                        p: x.p + y.p,
                        kappa: x.kappa + y.kappa,
                        bump,
                    });
                }
            }
            out
        })
        .collect()
}

fn binom(n: usize, k: usize) -> f64 {
    (0..k).fold(1.0, |acc, i| acc * (n - i) as f64 / (i + 1) as f64)
}

/// The estimator of `x^p exp(i kappa x) bump(x)` at the noisy value `w`, written from method.md:
/// the triangular recursion on the UNCENTERED mixed moments (no bump), or the Gaussian closed form
/// with the power recursion on the tilted law's central moments (bump, Gaussian noise).
fn naive_atom_estimator(m: Option<&Marginal>, a: &CAtom, w: f64) -> c64 {
    let p = a.p as usize;
    let e = |t: f64| c64::new((a.kappa as f64 * t).cos(), (a.kappa as f64 * t).sin());
    let Some(m) = m else {
        let b = a
            .bump
            .map_or(1.0, |(aa, c)| (-aa * (w - c) * (w - c)).exp());
        return e(w) * w.powi(p as i32) * b;
    };
    match a.bump {
        None => {
            let mm = m.mixed_moments(p, a.kappa as f64);
            let mut t: Vec<c64> = Vec::with_capacity(p + 1);
            for j in 0..=p {
                let mut v = e(w) * w.powi(j as i32);
                for l in 0..j {
                    v -= mm[j - l] * t[l] * binom(j, l);
                }
                t.push(v / mm[0]);
            }
            t[p]
        }
        Some((aa, c)) => {
            assert_eq!(a.kappa, 0);
            let Marginal::Gaussian { mean, std } = m else {
                panic!("bump under non-Gaussian noise")
            };
            let v = w - mean;
            let r = 1.0 - 2.0 * aa * std * std;
            let b = aa / r;
            let f = (-b * (v - c) * (v - c)).exp() / r.sqrt();
            let u = (v - c) / r + c;
            let s2 = std * std / r;
            // Central moments of N(0, s2).
            let mu = |k: usize| -> f64 {
                if k % 2 == 1 {
                    0.0
                } else {
                    (1..k).step_by(2).map(|i| i as f64).product::<f64>() * s2.powi((k / 2) as i32)
                }
            };
            let mut t: Vec<f64> = Vec::with_capacity(p + 1);
            for j in 0..=p {
                let mut val = u.powi(j as i32);
                for l in 0..j {
                    val -= binom(j, l) * mu(j - l) * t[l];
                }
                t.push(val);
            }
            c64::new(f * t[p], 0.0)
        }
    }
}

fn naive_feature_estimator(f: &CFeature, noise: &[Option<Marginal>], z: &[f64]) -> f64 {
    let mut prod = c64::new(1.0, 0.0);
    for (c, atoms) in f.iter().enumerate() {
        let mut s = c64::new(0.0, 0.0);
        for a in atoms {
            s += a.coef * naive_atom_estimator(noise[c].as_ref(), a, z[c]);
        }
        prod *= s;
    }
    assert!(
        prod.im.abs() <= 1e-9 * (1.0 + prod.re.abs()),
        "imaginary part {prod:?}"
    );
    prod.re
}

/// Naive `G_dec`, `A_dec`: per snapshot, the estimator of every product feature and of every
/// feature, averaged over the pairs of every trajectory.
fn naive_deconvolved(
    dict: &AnyDictionary,
    noise: &NoiseModel,
    nx: usize,
    nu: usize,
    trajs: &[Traj],
) -> (Mat<f64>, Mat<f64>) {
    let nz = nx + nu;
    let terms = dict.separable().unwrap();
    let q = terms.len();
    let feats: Vec<CFeature> = terms.iter().map(|t| cfeature(t, nz)).collect();
    let prods: Vec<Vec<CFeature>> = (0..q)
        .map(|i| (0..q).map(|j| cproduct(&feats[i], &feats[j])).collect())
        .collect();
    let marg: Vec<Option<Marginal>> = (0..nz)
        .map(|c| (c < noise.nx()).then(|| noise.marginal(c).unwrap()))
        .collect();
    let mut g = Mat::<f64>::zeros(q, q);
    let mut a = Mat::<f64>::zeros(q, q);
    let mut m = 0usize;
    for t in trajs {
        let z = |r: usize| -> Vec<f64> {
            let mut v = t.x[r * nx..(r + 1) * nx].to_vec();
            v.extend_from_slice(&t.u[r * nu..(r + 1) * nu]);
            v
        };
        let est: Vec<Vec<f64>> = (0..t.len)
            .map(|r| {
                let zr = z(r);
                feats
                    .iter()
                    .map(|f| naive_feature_estimator(f, &marg, &zr))
                    .collect()
            })
            .collect();
        for r in 0..t.len.saturating_sub(1) {
            let zr = z(r);
            for i in 0..q {
                for j in 0..q {
                    g[(i, j)] += naive_feature_estimator(&prods[i][j], &marg, &zr);
                    a[(i, j)] += est[r][i] * est[r + 1][j];
                }
            }
            m += 1;
        }
    }
    let s = 1.0 / m as f64;
    (g * faer::Scale(s), a * faer::Scale(s))
}

fn check_against_naive(
    label: &str,
    dict: AnyDictionary,
    noise: NoiseModel,
    nx: usize,
    nu: usize,
    trajs: &[Traj],
) {
    let data = data_of(nx, nu, trajs);
    let f = deconvolved_fit(&dict, &data, &noise, PINV, 1).unwrap();
    let (g, a) = naive_deconvolved(&dict, &noise, nx, nu, trajs);
    let (eg, ea) = (
        max_abs_rel(f.g.as_ref(), g.as_ref()),
        max_abs_rel(f.a.as_ref(), a.as_ref()),
    );
    eprintln!(
        "{label}: Q = {}, max |G_dec - naive| / max |naive| = {eg:.1e}, A: {ea:.1e}",
        g.nrows()
    );
    assert!(
        eg < 1e-12,
        "{label}: G_dec off the naive transcription by {eg:.2e}"
    );
    assert!(
        ea < 1e-12,
        "{label}: A_dec off the naive transcription by {ea:.2e}"
    );
}

#[test]
fn gram_matches_naive_polynomial() {
    let mut rng = Lcg(3);
    let trajs = vec![
        vdp_traj(300, &mut rng),
        vdp_traj(170, &mut rng),
        vdp_traj(1, &mut rng),
    ];
    let uniform = NoiseModel::Uniform {
        low: vec![0.0, -0.05],
        high: vec![0.2, 0.1],
    };
    let noisy = add_noise(&trajs, 2, 1, &uniform, 1);
    check_against_naive(
        "poly(3,3) uniform",
        Polynomial::new(3, 3).unwrap().into(),
        uniform,
        2,
        1,
        &noisy,
    );
    // Noisy inputs too (the noise model covers all of z).
    let gauss = NoiseModel::Gaussian {
        mean: vec![0.02, -0.01, 0.03],
        std: vec![0.05, 0.04, 0.1],
    };
    let noisy = add_noise(&trajs, 2, 1, &gauss, 2);
    check_against_naive(
        "poly(3,3) gaussian, noisy inputs",
        Polynomial::new(3, 3).unwrap().into(),
        gauss,
        2,
        1,
        &noisy,
    );
    let mut r = Lcg(8);
    let rows: Vec<f64> = (0..300).map(|_| 0.2 * r.next().powi(3)).collect();
    let samples = NoiseModel::Samples { rows, nx: 2 };
    let noisy = add_noise(&trajs, 2, 1, &samples, 3);
    check_against_naive(
        "poly(3,3) samples",
        Polynomial::new(3, 3).unwrap().into(),
        samples,
        2,
        1,
        &noisy,
    );
}

#[test]
fn gram_matches_naive_trigonometric() {
    // Unicycle-like z = [x, y, theta, v, omega]; the angle theta is noisy and also a multiplier.
    let mut rng = Lcg(4);
    let trajs = vec![
        random_traj(250, 3, 2, 1.5, &mut rng),
        random_traj(120, 3, 2, 1.5, &mut rng),
    ];
    let dict: AnyDictionary = Trigonometric::new(5, vec![2], vec![3, 4, 2, 0])
        .unwrap()
        .into();
    let gauss = NoiseModel::Gaussian {
        mean: vec![0.01, 0.0, -0.02],
        std: vec![0.05, 0.05, 0.2],
    };
    let noisy = add_noise(&trajs, 3, 2, &gauss, 5);
    check_against_naive("trig gaussian", dict.clone(), gauss, 3, 2, &noisy);
    let uniform = NoiseModel::Uniform {
        low: vec![0.0, 0.0, -0.1],
        high: vec![0.1, 0.1, 0.4],
    };
    let noisy = add_noise(&trajs, 3, 2, &uniform, 6);
    check_against_naive("trig uniform", dict, uniform, 3, 2, &noisy);
}

#[test]
fn gram_matches_naive_rbf_and_concat() {
    let mut rng = Lcg(5);
    let trajs = vec![vdp_traj(220, &mut rng), vdp_traj(90, &mut rng)];
    let gauss = NoiseModel::Gaussian {
        mean: vec![0.03, -0.02],
        std: vec![0.06, 0.08],
    };
    let noisy = add_noise(&trajs, 2, 1, &gauss, 7);
    let centers = rng.vec(5 * 3, -1.0, 1.0);
    let rbf = RadialBasis::new(3, centers, 5, RbfKind::Gaussian, 1.1).unwrap();
    check_against_naive(
        "gaussian rbf",
        rbf.clone().into(),
        gauss.clone(),
        2,
        1,
        &noisy,
    );
    // x^p times RBF (polynomial parts), and trig on the noise-free input times RBF.
    let cat = Concat::new(vec![
        Polynomial::new(3, 2).unwrap().into(),
        Trigonometric::new(3, vec![2], vec![0]).unwrap().into(),
        rbf.into(),
    ])
    .unwrap();
    check_against_naive("concat poly+trig+rbf", cat.into(), gauss, 2, 1, &noisy);
}

/// The factorized Gaussian-RBF Gram block (`C_ij (Phi^T Phi)_ij`) near the noise limit
/// (`1 - 4 a s^2 = 0.02`, so `b = 100 a`) with distant centers: for centers 6 apart the
/// factorized product `Phi_i Phi_j` underflows (`b d^2 / 4 = 900`) while the true entry is
/// `~exp(-(a/2) d^2) = 1.5e-8` of the diagonal, so such pairs must be evaluated directly. Every
/// entry (not only the largest) equals the naive transcription's to 1e-10 relative.
#[test]
fn rbf_gram_entries_exact_for_distant_centers_near_the_noise_limit() {
    let mut rng = Lcg(15);
    let trajs = vec![
        random_traj(400, 1, 1, 4.0, &mut rng),
        random_traj(300, 1, 1, 4.0, &mut rng),
    ];
    let s = (0.98f64 / 4.0).sqrt();
    let gauss = NoiseModel::Gaussian {
        mean: vec![0.1],
        std: vec![s],
    };
    let noisy = add_noise(&trajs, 1, 1, &gauss, 9);
    let centers = vec![-3.0, 0.0, 3.0, 0.0, 0.0, 0.5, 2.5, -0.5, 1.0, 1.0];
    let rbf: AnyDictionary = RadialBasis::new(2, centers, 5, RbfKind::Gaussian, 1.0)
        .unwrap()
        .into();
    let data = data_of(1, 1, &noisy);
    let f = deconvolved_fit(&rbf, &data, &gauss, PINV, 1).unwrap();
    let (g, a) = naive_deconvolved(&rbf, &gauss, 1, 1, &noisy);
    // Features 3 and 4 are the centers (-3, 0) and (3, 0).
    assert!(g[(3, 4)].abs() > 1e-12 * g[(3, 3)].abs(), "{:e}", g[(3, 4)]);
    for i in 0..g.nrows() {
        for j in 0..g.ncols() {
            let (x, y) = (f.g[(i, j)], g[(i, j)]);
            assert!(
                (x - y).abs() <= 1e-10 * y.abs(),
                "G_dec[{i}, {j}] = {x:e}, naive {y:e}"
            );
        }
    }
    assert!(max_abs_rel(f.a.as_ref(), a.as_ref()) < 1e-12);
}

// ---------------------------------------------------------------------------------------------
// 4. Zero noise, chunks, merging, state, thread count
// ---------------------------------------------------------------------------------------------

/// With noise of zero spread and zero mean the estimators are the features: G_dec, A_dec, K_dec
/// equal the plain fit's to rounding.
#[test]
fn zero_noise_equals_plain_fit() {
    let mut rng = Lcg(6);
    let trajs = vec![vdp_traj(700, &mut rng), vdp_traj(400, &mut rng)];
    let data = data_of(2, 1, &trajs);
    let dicts: Vec<AnyDictionary> = vec![
        Polynomial::new(3, 3).unwrap().into(),
        Trigonometric::new(3, vec![0, 2], vec![1, 0])
            .unwrap()
            .into(),
        RadialBasis::new(3, rng.vec(12, -1.0, 1.0), 4, RbfKind::Gaussian, 0.9)
            .unwrap()
            .into(),
    ];
    let noise = NoiseModel::Gaussian {
        mean: vec![0.0; 2],
        std: vec![0.0; 2],
    };
    for d in &dicts {
        let plain = fit(d, &data, PINV).unwrap();
        let dec = deconvolved_fit(d, &data, &noise, PINV, 3).unwrap();
        let (eg, ea, ek) = (
            max_abs_rel(dec.g.as_ref(), plain.g.as_ref()),
            max_abs_rel(dec.a.as_ref(), plain.a.as_ref()),
            rel(dec.k.as_ref(), plain.k.as_ref()),
        );
        // K inherits the rounding of G and A amplified by cond(G).
        let sv = &plain.inverse.singular_values;
        let cond = sv[0] / sv[plain.inverse.rank - 1];
        let ktol = 1e-10f64.max(10.0 * cond * eg.max(ea).max(f64::EPSILON));
        assert!(
            eg < 1e-13 && ea < 1e-13 && ek < ktol,
            "{d:?}: {eg:e} {ea:e} {ek:e} (cond {cond:e})"
        );
    }
}

#[test]
fn chunked_merged_equals_whole_and_state_round_trips() {
    let mut rng = Lcg(7);
    let trajs = vec![
        vdp_traj(3000, &mut rng),
        vdp_traj(1200, &mut rng),
        vdp_traj(800, &mut rng),
    ];
    let noise = NoiseModel::Uniform {
        low: vec![0.0, 0.0],
        high: vec![0.1, 0.15],
    };
    let noisy = add_noise(&trajs, 2, 1, &noise, 9);
    let dict: AnyDictionary = Polynomial::new(3, 3).unwrap().into();
    let whole = deconvolved_fit(&dict, &data_of(2, 1, &noisy), &noise, PINV, 20).unwrap();
    let mut a = DeconvolvedAccumulator::new(&dict, &noise, 2, 1, 20).unwrap();
    a.accumulate(&data_of(2, 1, &noisy[..1])).unwrap();
    let mut b = DeconvolvedAccumulator::new(&dict, &noise, 2, 1, 20).unwrap();
    b.accumulate(&data_of(2, 1, &noisy[1..])).unwrap();
    // Through a plain-vector state, as another process would send it.
    let b = DeconvolvedAccumulator::from_state(&dict, &noise, 2, 1, &b.state()).unwrap();
    a.merge(&b).unwrap();
    let merged = a.fit(PINV).unwrap();
    assert_eq!(merged.n_pairs, whole.n_pairs);
    let (eg, ea, ek) = (
        rel(merged.g.as_ref(), whole.g.as_ref()),
        rel(merged.a.as_ref(), whole.a.as_ref()),
        rel(merged.k.as_ref(), whole.k.as_ref()),
    );
    assert!(
        eg < 1e-14 && ea < 1e-14 && ek < 1e-10,
        "merged vs whole: {eg:e} {ea:e} {ek:e}"
    );
    // Block-wise merge: jackknife block j holds the j-th twentieth of each chunk.
    let grp = |m: usize, j: usize| -> usize { ((j + 1) * m).div_ceil(20) - (j * m).div_ceil(20) };
    let expect2: Vec<usize> = (0..20).map(|j| grp(2999, j) + grp(1998, j)).collect();
    assert_eq!(merged.block_pairs, expect2);
    // The state round trip is exact.
    let c = DeconvolvedAccumulator::from_state(&dict, &noise, 2, 1, &a.state()).unwrap();
    let f2 = c.fit(PINV).unwrap();
    assert!(same_bits(f2.k.as_ref(), merged.k.as_ref()));
    for (x, y) in f2.jackknife.iter().zip(&merged.jackknife) {
        assert!(same_bits(x.as_ref(), y.as_ref()));
    }
    // Merging validates dictionary, noise, nx/nu and block count.
    let other_noise = NoiseModel::Uniform {
        low: vec![0.0, 0.0],
        high: vec![0.1, 0.16],
    };
    let bad = [
        DeconvolvedAccumulator::new(&dict, &other_noise, 2, 1, 20).unwrap(),
        DeconvolvedAccumulator::new(
            &AnyDictionary::from(Polynomial::new(3, 2).unwrap()),
            &noise,
            2,
            1,
            20,
        )
        .unwrap(),
        DeconvolvedAccumulator::new(&dict, &noise, 2, 1, 10).unwrap(),
    ];
    for x in &bad {
        assert!(matches!(a.merge(x), Err(KoopError::InvalidArgument(_))));
    }
    let p3: AnyDictionary = Polynomial::new(3, 3).unwrap().into();
    let noise3 = NoiseModel::Uniform {
        low: vec![0.0; 3],
        high: vec![0.1; 3],
    };
    let x = DeconvolvedAccumulator::new(&p3, &noise3, 3, 0, 20).unwrap();
    assert!(matches!(a.merge(&x), Err(KoopError::InvalidArgument(_))));
    let st = a.state();
    assert!(DeconvolvedAccumulator::from_state(&dict, &other_noise, 2, 1, &st).is_err());
    assert!(DeconvolvedAccumulator::from_state(&dict, &noise, 2, 1, &st[..st.len() - 1]).is_err());
}

#[test]
fn deconvolved_independent_of_thread_count() {
    let mut rng = Lcg(8);
    // ~20000 pairs over three trajectories: several tasks, spans straddling jackknife-block boundaries.
    let trajs = vec![
        vdp_traj(9000, &mut rng),
        vdp_traj(6000, &mut rng),
        vdp_traj(5003, &mut rng),
    ];
    let noise = NoiseModel::Uniform {
        low: vec![0.0, 0.0],
        high: vec![0.1, 0.1],
    };
    let noisy = add_noise(&trajs, 2, 1, &noise, 1);
    let data = data_of(2, 1, &noisy);
    assert!(data.tasks().len() >= 2);
    let dict: AnyDictionary = Polynomial::new(3, 3).unwrap().into();
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| deconvolved_fit(&dict, &data, &noise, PINV, 20).unwrap())
    };
    let f1 = run(1);
    for threads in [2, 4] {
        let f2 = run(threads);
        assert!(
            same_bits(f1.g.as_ref(), f2.g.as_ref()),
            "G_dec, {threads} threads"
        );
        assert!(
            same_bits(f1.a.as_ref(), f2.a.as_ref()),
            "A_dec, {threads} threads"
        );
        assert!(
            same_bits(f1.k.as_ref(), f2.k.as_ref()),
            "K_dec, {threads} threads"
        );
        for (a, b) in f1.jackknife.iter().zip(&f2.jackknife) {
            assert!(
                same_bits(a.as_ref(), b.as_ref()),
                "jackknife, {threads} threads"
            );
        }
    }
}

// ---------------------------------------------------------------------------------------------
// 5. Consistency: K_dec -> K_clean as M grows, K_noisy does not
// ---------------------------------------------------------------------------------------------

#[test]
fn deconvolved_converges_to_clean() {
    let dict: AnyDictionary = Polynomial::new(3, 2).unwrap().into();
    let noise = NoiseModel::Uniform {
        low: vec![0.0, 0.0],
        high: vec![0.15, 0.15],
    };
    let sizes = [2_000usize, 20_000, 200_000];
    let mut dec = vec![0.0; sizes.len()];
    let mut noisy_err = vec![0.0; sizes.len()];
    let seeds = [11u64, 12, 13];
    for &seed in &seeds {
        let mut rng = Lcg(seed);
        // Trajectories of one fixed length, more of them as M grows: the same distribution of
        // states at every M, so that only the sample size changes.
        for (si, &m) in sizes.iter().enumerate() {
            let trajs: Vec<Traj> = (0..m / 200).map(|_| vdp_traj(201, &mut rng)).collect();
            let clean = fit(&dict, &data_of(2, 1, &trajs), PINV).unwrap().k;
            let noisy = add_noise(&trajs, 2, 1, &noise, seed * 100 + si as u64);
            let dn = data_of(2, 1, &noisy);
            let kn = fit(&dict, &dn, PINV).unwrap().k;
            let kd = deconvolved_fit(&dict, &dn, &noise, PINV, 1).unwrap().k;
            let (ed, en) = (
                rel(kd.as_ref(), clean.as_ref()),
                rel(kn.as_ref(), clean.as_ref()),
            );
            eprintln!(
                "seed {seed} M {m}: |K_dec - K_clean| / |K_clean| = {ed:.2e}, noisy {en:.2e}"
            );
            dec[si] += ed / seeds.len() as f64;
            noisy_err[si] += en / seeds.len() as f64;
        }
    }
    eprintln!("mean over seeds: deconvolved {dec:?}, noisy {noisy_err:?}");
    // The random part shrinks like 1/sqrt(M) (sqrt(100) = 10 over the range); the noisy fit's
    // errors-in-variables bias does not.
    assert!(
        dec[2] < dec[0] / 4.0,
        "deconvolved error does not shrink with M: {dec:?}"
    );
    assert!(dec[1] < dec[0] && dec[2] < dec[1], "{dec:?}");
    assert!(
        noisy_err[2] > 0.5 * noisy_err[0],
        "noisy error shrinks: {noisy_err:?}"
    );
    assert!(
        dec[2] < 0.1 * noisy_err[2],
        "deconvolved not far below noisy at M = 2e5"
    );
}

// ---------------------------------------------------------------------------------------------
// 6. Jackknife members are leave-one-block-out refits
// ---------------------------------------------------------------------------------------------

#[test]
fn jackknife_members_equal_refits() {
    let mut rng = Lcg(9);
    let trajs = vec![vdp_traj(900, &mut rng), vdp_traj(500, &mut rng)];
    let noise = NoiseModel::Gaussian {
        mean: vec![0.01, 0.02],
        std: vec![0.05, 0.05],
    };
    let noisy = add_noise(&trajs, 2, 1, &noise, 4);
    let dict: AnyDictionary = Polynomial::new(3, 3).unwrap().into();
    let nj = 7;
    let f = deconvolved_fit(&dict, &data_of(2, 1, &noisy), &noise, PINV, nj).unwrap();
    assert_eq!(f.jackknife.len(), nj);
    let m: usize = noisy.iter().map(|t| t.len - 1).sum();
    for j in 0..nj {
        // Pairs with global index in [lo, hi) belong to block j.
        let (lo, hi) = ((j * m).div_ceil(nj), ((j + 1) * m).div_ceil(nj));
        // Cut the trajectories so that exactly those pairs disappear.
        let mut pieces = Vec::new();
        let mut off = 0;
        for t in &noisy {
            let p = t.len - 1;
            // Local pair range to drop: [a, b).
            let (a, b) = (lo.saturating_sub(off).min(p), hi.saturating_sub(off).min(p));
            let piece = |r0: usize, r1: usize| Traj {
                x: t.x[r0 * 2..r1 * 2].to_vec(),
                u: t.u[r0..r1].to_vec(),
                len: r1 - r0,
            };
            if a >= b {
                pieces.push(t.clone());
            } else {
                pieces.push(piece(0, a + 1));
                pieces.push(piece(b, t.len));
            }
            off += p;
        }
        let refit = deconvolved_fit(&dict, &data_of(2, 1, &pieces), &noise, PINV, 1).unwrap();
        assert_eq!(refit.n_pairs, m - f.block_pairs[j]);
        let e = rel(f.jackknife[j].as_ref(), refit.k.as_ref());
        assert!(e < 1e-9, "member {j}: {e:.2e}");
    }
    // Ensemble columns: RMS over members of Psi D_j is the jackknife std.
    let sel = dict.selection();
    let d = f.jackknife_ensemble(&sel);
    let z = [0.3, -0.4, 0.2];
    let mut psi = vec![0.0; dict.n_features()];
    dict.eval(&z, &mut psi, None, None);
    let pred =
        |k: &Mat<f64>, c: usize| -> f64 { (0..psi.len()).map(|a| psi[a] * k[(a, sel[c])]).sum() };
    for c in 0..3 {
        let p: Vec<f64> = f.jackknife.iter().map(|k| pred(k, c)).collect();
        let mean = p.iter().sum::<f64>() / nj as f64;
        let std = ((nj - 1) as f64 / nj as f64 * p.iter().map(|v| (v - mean).powi(2)).sum::<f64>())
            .sqrt();
        let rms = (d
            .iter()
            .map(|dj| {
                (0..psi.len())
                    .map(|a| psi[a] * dj[(a, c)])
                    .sum::<f64>()
                    .powi(2)
            })
            .sum::<f64>()
            / nj as f64)
            .sqrt();
        assert!(
            (rms - std).abs() <= 1e-12 * std.max(1e-300),
            "output {c}: {rms} vs {std}"
        );
    }
}

// ---------------------------------------------------------------------------------------------
// 7. Unsupported cases and an indefinite G_dec
// ---------------------------------------------------------------------------------------------

#[test]
fn unsupported_cases_say_why() {
    let mut rng = Lcg(10);
    let trajs = vec![random_traj(50, 2, 1, 1.0, &mut rng)];
    let data = data_of(2, 1, &trajs);
    let gauss = NoiseModel::Gaussian {
        mean: vec![0.0; 2],
        std: vec![0.1; 2],
    };
    let uniform = NoiseModel::Uniform {
        low: vec![0.0; 2],
        high: vec![0.2; 2],
    };
    let go = |d: &AnyDictionary, n: &NoiseModel| {
        let m = unsupported(deconvolved_fit(d, &data, n, PINV, 1));
        // The cheap check agrees.
        assert_eq!(
            check_support(d, n, 2, 1),
            Err(KoopError::Unsupported(m.clone()))
        );
        eprintln!("{m}");
        m
    };
    // Thin-plate RBF (also inside a Concat), with the feature range.
    let tps = RadialBasis::new(3, rng.vec(6, -1.0, 1.0), 2, RbfKind::ThinPlate, 0.0).unwrap();
    let m = go(&tps.clone().into(), &gauss);
    assert!(m.contains("thin-plate") && m.contains("4..6"), "{m}");
    let cat: AnyDictionary = Concat::new(vec![Polynomial::new(3, 2).unwrap().into(), tps.into()])
        .unwrap()
        .into();
    assert!(go(&cat, &gauss).contains("10..12"));
    // Gaussian RBF under uniform noise.
    let rbf = RadialBasis::new(3, rng.vec(6, -1.0, 1.0), 2, RbfKind::Gaussian, 1.0).unwrap();
    let m = go(&rbf.clone().into(), &uniform);
    assert!(
        m.contains("Gaussian noise") && m.contains("coordinate 0") && m.contains("uniform"),
        "{m}"
    );
    // 2 a s^2 >= 1 for the feature itself: a = eps^2 = 100, s = 0.1.
    let sharp = RadialBasis::new(3, rng.vec(3, -1.0, 1.0), 1, RbfKind::Gaussian, 10.0).unwrap();
    let m = go(&sharp.into(), &gauss);
    assert!(m.contains("2 a s^2") && m.contains("feature 4"), "{m}");
    // Fine for the feature (2 a s^2 = 0.72) but not for its Gram square (1.44).
    let mid = RadialBasis::new(3, rng.vec(3, -1.0, 1.0), 1, RbfKind::Gaussian, 6.0).unwrap();
    let m = go(&mid.into(), &gauss);
    assert!(m.contains("Gram product of features"), "{m}");
    // A characteristic function near zero: uniform noise of width 2 d with sin(d)/d < 0.1 at k = 1.
    let trig: AnyDictionary = Trigonometric::new(3, vec![1], vec![]).unwrap().into();
    let wide = NoiseModel::Uniform {
        low: vec![0.0, -3.0],
        high: vec![0.1, 3.0],
    };
    let m = go(&trig, &wide);
    assert!(
        m.contains("characteristic function")
            && m.contains("coordinate 1")
            && m.contains("feature"),
        "{m}"
    );
    // Only the Gram products need frequency 2: d = 1.5, sin(3) / 3 = 0.047.
    let half = NoiseModel::Uniform {
        low: vec![0.0, -1.5],
        high: vec![0.1, 1.5],
    };
    let m = go(&trig, &half);
    assert!(m.contains("phi(2)") && m.contains("Gram product"), "{m}");
    // A Gaussian RBF times a sine of a noisy coordinate.
    let mixed: AnyDictionary = Concat::new(vec![
        Trigonometric::new(3, vec![0], vec![]).unwrap().into(),
        rbf.into(),
    ])
    .unwrap()
    .into();
    assert!(go(&mixed, &gauss).contains("sine or cosine"));
    // Precomputed (user) features.
    let pre = Precomputed::new(
        4,
        3,
        vec![1, 2, 3],
        vec![vec![0.0; 50 * 4]],
        vec![vec![0.0; 50 * 4 * 3]],
        None,
    )
    .unwrap();
    let m = unsupported(deconvolved_fit(&pre, &data, &gauss, PINV, 1));
    assert!(m.contains("user-defined"), "{m}");
    // Wrong noise size: a shape error, not Unsupported.
    let bad = NoiseModel::Gaussian {
        mean: vec![0.0; 1],
        std: vec![0.1; 1],
    };
    assert!(matches!(
        deconvolved_fit(
            &AnyDictionary::from(Polynomial::new(3, 2).unwrap()),
            &data,
            &bad,
            PINV,
            1
        ),
        Err(KoopError::Shape(_))
    ));
    assert!(matches!(
        deconvolved_fit(
            &AnyDictionary::from(Polynomial::new(3, 2).unwrap()),
            &data,
            &gauss,
            PINV,
            0
        ),
        Err(KoopError::InvalidArgument(_))
    ));
    // More groups than pairs: one group per pair.
    let few = deconvolved_fit(
        &AnyDictionary::from(Polynomial::new(3, 2).unwrap()),
        &data,
        &gauss,
        PINV,
        60,
    )
    .unwrap();
    assert!(data.n_pairs() < 60);
    assert_eq!(few.jackknife.len(), data.n_pairs());
    assert!(few.block_pairs.iter().all(|&n| n == 1));
}

#[test]
fn indefinite_gram_is_handled() {
    // Few pairs and large noise: the unbiased G_dec has negative eigenvalues.
    let mut rng = Lcg(12);
    let trajs = vec![vdp_traj(40, &mut rng)];
    let noise = NoiseModel::Gaussian {
        mean: vec![0.0, 0.0],
        std: vec![0.5, 0.5],
    };
    let noisy = add_noise(&trajs, 2, 1, &noise, 3);
    let dict: AnyDictionary = Polynomial::new(3, 3).unwrap().into();
    for reg in [PINV, Regularization::Tikhonov { alpha: 1e-6 }] {
        let f = deconvolved_fit(&dict, &data_of(2, 1, &noisy), &noise, reg, 1).unwrap();
        let ev = f.g.self_adjoint_eigenvalues(faer::Side::Lower).unwrap();
        let negatives = ev.iter().filter(|&&v| v <= 0.0).count();
        assert!(negatives > 0, "expected an indefinite G_dec: {ev:?}");
        assert_eq!(f.n_dropped, negatives);
        assert!(f.k.col_iter().all(|c| c.iter().all(|v| v.is_finite())));
        // K_dec = pinv(G+) A_dec with G+ the positive part: h G+ = projector, h annihilates the
        // dropped directions.
        let evd = f.g.self_adjoint_eigen(faer::Side::Lower).unwrap();
        let (u, s) = (evd.U(), evd.S().column_vector());
        for i in 0..s.nrows() {
            if s[i] <= 0.0 {
                let hu = f.inverse.h().unwrap() * u.col(i);
                assert!(
                    hu.norm_l2() < 1e-8 * f.inverse.h().unwrap().norm_l2(),
                    "dropped direction kept"
                );
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// 8. The second-order noise mean: closed form vs streaming pass, and method.md's caution
// ---------------------------------------------------------------------------------------------

/// Features, Jacobian and Hessian of `dict` on every snapshot, as a user dictionary would hand
/// them over: not closed under differentiation, so the streaming pass runs.
fn precomputed(dict: &AnyDictionary, nx: usize, nu: usize, trajs: &[Traj]) -> Precomputed {
    let (q, nz) = (dict.n_features(), nx + nu);
    let (mut ps, mut js, mut hs) = (Vec::new(), Vec::new(), Vec::new());
    for t in trajs {
        let (mut p, mut j, mut h) = (
            vec![0.0; t.len * q],
            vec![0.0; t.len * q * nz],
            vec![0.0; t.len * q * nz * nz],
        );
        for r in 0..t.len {
            let mut z = t.x[r * nx..(r + 1) * nx].to_vec();
            z.extend_from_slice(&t.u[r * nu..(r + 1) * nu]);
            dict.eval(
                &z,
                &mut p[r * q..(r + 1) * q],
                Some(&mut j[r * q * nz..(r + 1) * q * nz]),
                Some(&mut h[r * q * nz * nz..(r + 1) * q * nz * nz]),
            );
        }
        ps.push(p);
        js.push(j);
        hs.push(h);
    }
    Precomputed::new(q, nz, dict.selection(), ps, js, Some(hs)).unwrap()
}

/// Order 2 from the derivative operators and the fit's G, A equals the streaming pass over
/// per-snapshot Jacobians and Hessians (dG, dA to rounding; dK within cond(G)^2 rounding).
#[test]
fn second_order_closed_form_equals_pass() {
    use koopfast::sensitivity::{noise_mean_delta_koopman, Order};
    let mut rng = Lcg(21);
    let trajs = vec![vdp_traj(900, &mut rng), vdp_traj(400, &mut rng)];
    let dicts: Vec<AnyDictionary> = vec![
        Polynomial::new(3, 3).unwrap().into(),
        Concat::new(vec![
            Polynomial::new(3, 2).unwrap().into(),
            Trigonometric::new(3, vec![1], vec![2, 1]).unwrap().into(),
        ])
        .unwrap()
        .into(),
    ];
    let noises = [
        NoiseModel::Uniform {
            low: vec![0.0, -0.05],
            high: vec![0.1, 0.2],
        },
        NoiseModel::Gaussian {
            mean: vec![0.01, 0.0, -0.02],
            std: vec![0.03, 0.05, 0.1],
        },
    ];
    for d in &dicts {
        let data = data_of(2, 1, &trajs);
        let f = fit(d, &data, PINV).unwrap();
        let pre = precomputed(d, 2, 1, &trajs);
        for noise in &noises {
            let closed = noise_mean_delta_koopman(d, &data, &f, noise, Order::Second).unwrap();
            let pass = noise_mean_delta_koopman(&pre, &data, &f, noise, Order::Second).unwrap();
            let (eg, ea, ek) = (
                rel(closed.dg.as_ref(), pass.dg.as_ref()),
                rel(closed.da.as_ref(), pass.da.as_ref()),
                rel(closed.dk.as_ref(), pass.dk.as_ref()),
            );
            let sv = &f.inverse.singular_values;
            let cond = sv[0] / sv[f.inverse.rank - 1];
            eprintln!("closed vs pass: dG {eg:.1e} dA {ea:.1e} dK {ek:.1e} (cond G {cond:.1e})");
            assert!(eg < 1e-13 && ea < 1e-13, "dG {eg:e} dA {ea:e}");
            assert!(ek < 1e-13 * cond * cond + 1e-12, "dK {ek:e}");
            assert_eq!(closed.perturbed_rank, pass.perturbed_rank);
        }
    }
}

/// Unicycle `z = [x, y, theta, v, omega]` with chattering commands (v in [0, 0.6], omega in
/// [-1.5, 1.5], each held 3-9 holds of 0.1 s), exact integration, from the origin.
fn unicycle_traj(holds: usize, rng: &mut Lcg) -> Traj {
    let (mut x, mut y, mut th) = (0.0f64, 0.0f64, 0.0f64);
    let (mut v, mut w, mut left) = (0.0, 0.0, 0usize);
    let (mut xs, mut us) = (Vec::new(), Vec::new());
    for _ in 0..=holds {
        if left == 0 {
            v = rng.range(0.0, 0.6);
            w = rng.range(-1.5, 1.5);
            left = 3 + (rng.next() * 7.0) as usize;
        }
        left -= 1;
        xs.extend_from_slice(&[x, y, th]);
        us.extend_from_slice(&[v, w]);
        let h = 0.1;
        if w.abs() > 1e-12 {
            x += v / w * ((th + w * h).sin() - th.sin());
            y -= v / w * ((th + w * h).cos() - th.cos());
        } else {
            x += v * h * th.cos();
            y += v * h * th.sin();
        }
        th += w * h;
    }
    Traj {
        x: xs,
        u: us,
        len: holds + 1,
    }
}

/// The second-order noise mean with its second-order terms taken at the NOISY data (written here
/// for the study, from the derivative operators): with `w = x + e`, `E[f(w)] - f(x) ~ grad f(w) mu
/// + 1/2 hess f(w) : (S - mu mu^T)`, so `S` becomes `S - mu mu^T` in `E[dPsi]` and in
/// `sum J S J^T`, and `E[dA]` gains the lag-one term `- sum_m J_m mu mu^T J_m+1^T`.
fn noisy_data_form(
    dict: &AnyDictionary,
    f: &koopfast::edmd::EdmdFit,
    noise: &NoiseModel,
) -> koopfast::sensitivity::DeltaKoopman {
    let ops = dict.derivative_operators().unwrap();
    let (mu, s) = (noise.mean(), noise.covariance());
    let (q, n) = (f.g.nrows(), mu.len());
    let s2: Vec<f64> = (0..n * n)
        .map(|k| s[(k / n, k % n)] - mu[k / n] * mu[k % n])
        .collect();
    let de = ops.combine(q, &mu, &s2);
    let dm = ops.combine(q, &mu, &[]);
    let (g, a) = (&f.g, &f.a);
    let c = koopfast::noise::psd_sqrt(&s).unwrap();
    let mut dg = &de * g + g * de.transpose() - &dm * g * dm.transpose();
    for k in 0..n {
        let ck: Vec<f64> = (0..n).map(|i| c[(i, k)]).collect();
        let dk = ops.combine(q, &ck, &[]);
        dg += &dk * g * dk.transpose();
    }
    let da = &de * a + a * de.transpose() - &dm * a * dm.transpose();
    let dk = f.inverse.derivative(dg.as_ref()).unwrap() * a + f.inverse.h().unwrap() * &da;
    koopfast::sensitivity::DeltaKoopman {
        dk,
        dg,
        da,
        perturbed_rank: 0,
    }
}

struct CautionRow {
    gaps: [[f64; 3]; 4],
    /// dK with the exact inverse, `K(w) - pinv(G_w - E dG) (A_w - E dA)`: method.md form, noisy form.
    exact: [f64; 2],
    se: [f64; 3],
}

/// Monte Carlo means of dG = G(X + n) - G(X), dA, dK over `draws` noise draws, against the mean
/// over the same draws of each estimate evaluated at the noisy data: order 2 as method.md writes
/// it, order 2 with the noisy-data correction, the deconvolved `K(w) - K_dec(w)` (dK only), and
/// order 2 at the clean data (reference). Returns relative gaps `|mean est - MC| / |MC|`.
fn caution_study(
    dict: &AnyDictionary,
    trajs: &[Traj],
    nx: usize,
    nu: usize,
    noise: &NoiseModel,
    draws: usize,
    seed: u64,
) -> CautionRow {
    use koopfast::sensitivity::{noise_mean_delta_koopman, Order};
    let data = data_of(nx, nu, trajs);
    let f0 = fit(dict, &data, PINV).unwrap();
    let q = f0.k.nrows();
    let z = || Mat::<f64>::zeros(q, q);
    let mut mc = [z(), z(), z()];
    let mut sq = [0.0; 3];
    let mut est = [[z(), z(), z()], [z(), z(), z()], [z(), z(), z()]];
    let mut exact = [z(), z()];
    for s in 0..draws {
        let noisy = add_noise(trajs, nx, nu, noise, seed * 1000 + s as u64);
        let dn = data_of(nx, nu, &noisy);
        let fw = fit(dict, &dn, PINV).unwrap();
        let d = [&fw.g - &f0.g, &fw.a - &f0.a, &fw.k - &f0.k];
        for i in 0..3 {
            mc[i] += &d[i];
            sq[i] += d[i].squared_norm_l2();
        }
        let o2 = noise_mean_delta_koopman(dict, &dn, &fw, noise, Order::Second).unwrap();
        let o2n = noisy_data_form(dict, &fw, noise);
        let dec = deconvolved_fit(dict, &dn, noise, PINV, 1).unwrap();
        for (k, (e, o)) in est.iter_mut().zip([&o2, &o2n]).enumerate() {
            e[0] += &o.dg;
            e[1] += &o.da;
            e[2] += &o.dk;
            let g = &fw.g - &o.dg;
            let kc =
                koopfast::edmd::EdmdFit::from_gram(g, &fw.a - &o.da, fw.n_pairs, PINV).unwrap();
            exact[k] += &fw.k - &kc.k;
        }
        est[2][0] += &dec.g;
        est[2][1] += &dec.a;
        est[2][2] += &fw.k - &dec.k;
    }
    let inv = 1.0 / draws as f64;
    let clean = noise_mean_delta_koopman(dict, &data, &f0, noise, Order::Second).unwrap();
    let mut gaps = [[0.0; 3]; 4];
    let mut se = [0.0; 3];
    for i in 0..3 {
        let m = &mc[i] * faer::Scale(inv);
        let n = m.norm_l2();
        se[i] = ((sq[i] * inv - n * n).max(0.0) * inv).sqrt() / n;
        for (k, e) in est.iter().enumerate() {
            let e = &e[i] * faer::Scale(inv);
            gaps[k][i] = if k == 2 && i < 2 {
                // Deconvolved G, A estimate the clean ones: compare G_noisy - G_dec with MC.
                f64::NAN
            } else {
                (&e - &m).norm_l2() / n
            };
        }
        let c = [&clean.dg, &clean.da, &clean.dk][i];
        gaps[3][i] = (c - &m).norm_l2() / n;
    }
    let m = &mc[2] * faer::Scale(inv);
    let ex = [0, 1].map(|k| (&exact[k] * faer::Scale(inv) - &m).norm_l2() / m.norm_l2());
    CautionRow {
        gaps,
        exact: ex,
        se,
    }
}

/// method.md's caution and issue 10: evaluated at the noisy data, the second-order `E[dG]` holds
/// `J mu mu^T J^T` twice (and `E[dA]` its lag-one term). The full study behind docs/method.md's
/// figures (slow: `-- --ignored --nocapture` prints the table); it asserts what the doc claims
/// from it, per seed: without the extra copy `dG` and `dA` agree better with the Monte Carlo
/// mean (Van der Pol), the deconvolved `dK` beats the second-order one (Van der Pol), and the
/// corrected `dK` is worse than method.md's at Van der Pol c = 0.2 and robot-like c = 1.
#[test]
#[ignore]
fn second_order_caution_study() {
    let vdp: AnyDictionary = Polynomial::new(3, 3).unwrap().into();
    eprintln!("setting, c, seed: rel gap to MC mean for dG / dA / dK: order 2 (method.md) | order 2 noisy-data form | deconvolved (dK) | order 2 at clean data; MC SE");
    for c in [0.1, 0.2, 0.4] {
        for seed in [1u64, 2, 3] {
            let mut rng = Lcg(100 + seed);
            let t = vdp_traj(20_001, &mut rng);
            let noise = NoiseModel::Uniform {
                low: vec![0.0; 2],
                high: vec![c * t.x[0].abs(), c * t.x[1].abs()],
            };
            let r = caution_study(&vdp, &[t], 2, 1, &noise, 200, seed);
            let g = r.gaps;
            eprintln!(
                "vdp c={c} seed={seed}: {:.3}/{:.3}/{:.3} | {:.3}/{:.3}/{:.3} | {:.3} | {:.3}/{:.3}/{:.3}; exact inverse {:.3} | {:.3}; SE {:.3}/{:.3}/{:.3}",
                g[0][0], g[0][1], g[0][2], g[1][0], g[1][1], g[1][2], g[2][2], g[3][0], g[3][1], g[3][2],
                r.exact[0], r.exact[1], r.se[0], r.se[1], r.se[2]
            );
            assert!(
                g[1][0] < g[0][0] && g[1][1] < g[0][1],
                "vdp c={c} seed={seed}: {g:?}"
            );
            assert!(g[2][2] < g[0][2], "vdp c={c} seed={seed}: {g:?}");
            if c == 0.2 {
                assert!(g[1][2] > g[0][2], "vdp c={c} seed={seed}: {g:?}");
            }
        }
    }
    let robot: AnyDictionary = Trigonometric::new(5, vec![2], vec![3, 4]).unwrap().into();
    for c in [0.25, 0.5, 1.0] {
        for seed in [1u64, 2, 3] {
            let mut rng = Lcg(200 + seed);
            let trajs: Vec<Traj> = (0..10).map(|_| unicycle_traj(300, &mut rng)).collect();
            let scale = 2.0;
            // Noise on x and y only (theta exact: a degenerate law).
            let noise = NoiseModel::Uniform {
                low: vec![0.0; 3],
                high: vec![c * scale, c * scale, 0.0],
            };
            let r = caution_study(&robot, &trajs, 3, 2, &noise, 400, seed);
            let g = r.gaps;
            eprintln!(
                "robot c={c} seed={seed}: {:.3}/{:.3}/{:.3} | {:.3}/{:.3}/{:.3} | {:.3} | {:.3}/{:.3}/{:.3}; exact inverse {:.3} | {:.3}; SE {:.3}/{:.3}/{:.3}",
                g[0][0], g[0][1], g[0][2], g[1][0], g[1][1], g[1][2], g[2][2], g[3][0], g[3][1], g[3][2],
                r.exact[0], r.exact[1], r.se[0], r.se[1], r.se[2]
            );
            if c == 1.0 {
                assert!(g[1][2] > g[0][2], "robot c={c} seed={seed}: {g:?}");
            }
        }
    }
}

/// The quick form of the study above (asserted): at noisy data, method.md's second-order `E[dG]`
/// and `E[dA]` are off the Monte Carlo mean by several percent (the extra `J mu mu^T J^T`), the
/// noisy-data form is not, and the deconvolved `dK` beats the second-order `dK`.
#[test]
fn second_order_double_count_monte_carlo() {
    let vdp: AnyDictionary = Polynomial::new(3, 3).unwrap().into();
    for seed in [1u64, 2] {
        let mut rng = Lcg(300 + seed);
        let t = vdp_traj(5_001, &mut rng);
        let c = 0.2;
        let noise = NoiseModel::Uniform {
            low: vec![0.0; 2],
            high: vec![c * t.x[0].abs(), c * t.x[1].abs()],
        };
        let r = caution_study(&vdp, &[t], 2, 1, &noise, 100, seed);
        let g = r.gaps;
        eprintln!(
            "seed {seed}: dG gap method.md {:.3} noisy-data form {:.3} (SE {:.3}); dK second order {:.3}, deconvolved {:.3} (SE {:.3})",
            g[0][0], g[1][0], r.se[0], g[0][2], g[2][2], r.se[2]
        );
        assert!(
            g[0][0] > 0.02 && g[0][1] > 0.02,
            "no overcount visible: {g:?}"
        );
        assert!(
            g[1][0] < 0.25 * g[0][0] && g[1][1] < 0.25 * g[0][1],
            "{g:?}"
        );
        assert!(g[2][2] < g[0][2], "deconvolved dK not better: {g:?}");
    }
}
