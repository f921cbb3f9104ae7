//! Integration tests of the koopfast core against independent computations (naive dense EDMD,
//! finite differences of refits, Monte Carlo, hand-computed online steps).
//!
//! Every tolerance is stated at its assertion. The data are small so that the whole file runs in
//! a debug build in well under a minute.

use faer::{c64, Mat, MatRef};
use koopfast::data::{Data, Trajectory, SPAN_PAIRS};
use koopfast::dictionary::{
    AnyDictionary, Concat, Dictionary, Polynomial, RadialBasis, RbfKind, Trigonometric,
};
use koopfast::edmd::{fit, select_columns, EdmdFit, GramSums};
use koopfast::eigen_sensitivity::{paper_tensors, power_delta, EigenSensitivity};
use koopfast::linalg::Regularization;
use koopfast::noise::{snapshot_draw, NoiseModel, Stream};
use koopfast::online::OnlineEstimator;
use koopfast::sensitivity::{delta_koopman, noise_ensemble, noise_mean_delta_koopman, Order};
use koopfast::spectrum::Spectrum;
use koopfast::KoopError;

mod common;
use common::{data_of, same_bits, vdp_traj, Lcg, Traj};

// ---------------------------------------------------------------------------------------------
// Helpers: data, RNG, naive EDMD, matrix comparisons
// ---------------------------------------------------------------------------------------------

/// Snapshots with i.i.d. states and inputs uniform on [-amp, amp]: generic, well spread points
/// (the derivative tests need no dynamics; they need `G` not too ill-conditioned).
fn random_traj(len: usize, amp: f64, rng: &mut Lcg) -> Traj {
    Traj {
        x: rng.vec(2 * len, -amp, amp),
        u: rng.vec(len, -amp, amp),
        len,
    }
}

fn poly(nz: usize, degree: usize) -> AnyDictionary {
    Polynomial::new(nz, degree).unwrap().into()
}

/// `Psi` of every snapshot of `t` (len x Q, as a faer matrix).
fn psi_of(dict: &AnyDictionary, t: &Traj, nx: usize, nu: usize) -> Mat<f64> {
    let q = dict.n_features();
    let mut out = Mat::<f64>::zeros(t.len, q);
    let mut z = vec![0.0; nx + nu];
    let mut p = vec![0.0; q];
    for r in 0..t.len {
        z[..nx].copy_from_slice(&t.x[r * nx..(r + 1) * nx]);
        z[nx..].copy_from_slice(&t.u[r * nu..(r + 1) * nu]);
        dict.eval(&z, &mut p, None, None);
        for (c, v) in p.iter().enumerate() {
            out[(r, c)] = *v;
        }
    }
    out
}

/// Naive `G`, `A` and `M` from dense `PsiX`, `PsiY` built per trajectory.
fn naive_gram(
    dict: &AnyDictionary,
    trajs: &[Traj],
    nx: usize,
    nu: usize,
) -> (Mat<f64>, Mat<f64>, usize) {
    let q = dict.n_features();
    let m: usize = trajs.iter().map(|t| t.len.saturating_sub(1)).sum();
    let mut px = Mat::<f64>::zeros(m, q);
    let mut py = Mat::<f64>::zeros(m, q);
    let mut row = 0;
    for t in trajs {
        let p = psi_of(dict, t, nx, nu);
        for r in 0..t.len.saturating_sub(1) {
            for c in 0..q {
                px[(row, c)] = p[(r, c)];
                py[(row, c)] = p[(r + 1, c)];
            }
            row += 1;
        }
    }
    let s = 1.0 / m as f64;
    let g = px.transpose() * &px * faer::Scale(s);
    let a = px.transpose() * &py * faer::Scale(s);
    (g, a, m)
}

/// Pseudo-inverse by faer's thin SVD, dropping singular values `<= rcond * max`.
fn naive_pinv(g: MatRef<'_, f64>, rcond: f64) -> Mat<f64> {
    let svd = g.thin_svd().unwrap();
    let (u, s, v) = (svd.U(), svd.S().column_vector(), svd.V());
    let n = s.nrows();
    let smax = (0..n).map(|i| s[i]).fold(0.0, f64::max);
    let mut h = Mat::<f64>::zeros(g.ncols(), g.nrows());
    for k in 0..n {
        if s[k] > rcond * smax && s[k] > 0.0 {
            let inv = 1.0 / s[k];
            for i in 0..g.ncols() {
                for j in 0..g.nrows() {
                    h[(i, j)] += v[(i, k)] * inv * u[(j, k)];
                }
            }
        }
    }
    h
}

/// Tolerance for `K` against an independent pinv: `1e-10`, or `100 eps cond(G)` when `G` is worse
/// conditioned than that allows (two backward-stable inverses differ by about `eps cond`).
fn k_tol(f: &EdmdFit) -> f64 {
    let sv = &f.inverse.singular_values;
    let cond = sv[0] / sv[f.inverse.rank - 1];
    1e-10_f64.max(100.0 * f64::EPSILON * cond)
}

fn rel(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> f64 {
    assert_eq!(
        (a.nrows(), a.ncols()),
        (b.nrows(), b.ncols()),
        "shape mismatch"
    );
    (a - b).norm_l2() / b.norm_l2().max(1e-300)
}

fn relc(a: MatRef<'_, c64>, b: MatRef<'_, c64>) -> f64 {
    assert_eq!(
        (a.nrows(), a.ncols()),
        (b.nrows(), b.ncols()),
        "shape mismatch"
    );
    (a - b).norm_l2() / b.norm_l2().max(1e-300)
}

fn to_c(m: MatRef<'_, f64>) -> Mat<c64> {
    Mat::from_fn(m.nrows(), m.ncols(), |i, j| c64::new(m[(i, j)], 0.0))
}

fn all_finite(m: MatRef<'_, f64>) -> bool {
    (0..m.nrows()).all(|i| (0..m.ncols()).all(|j| m[(i, j)].is_finite()))
}

fn all_finite_c(m: MatRef<'_, c64>) -> bool {
    (0..m.nrows())
        .all(|i| (0..m.ncols()).all(|j| m[(i, j)].re.is_finite() && m[(i, j)].im.is_finite()))
}

/// `trajs` with states moved by `e * dx`.
fn perturbed(trajs: &[Traj], dx: &[Vec<f64>], e: f64) -> Vec<Traj> {
    trajs
        .iter()
        .zip(dx)
        .map(|(t, d)| Traj {
            x: t.x.iter().zip(d).map(|(a, b)| a + e * b).collect(),
            u: t.u.clone(),
            len: t.len,
        })
        .collect()
}

fn refs(dx: &[Vec<f64>]) -> Vec<&[f64]> {
    dx.iter().map(|v| v.as_slice()).collect()
}

/// A perturbation of the states of about noise size (entries uniform on [-0.01, 0.01]).
fn random_dx(trajs: &[Traj], nx: usize, rng: &mut Lcg) -> Vec<Vec<f64>> {
    trajs
        .iter()
        .map(|t| rng.vec(t.len * nx, -0.01, 0.01))
        .collect()
}

/// Central difference of `K` over refits at `X +- e dX`.
fn fd_k(
    dict: &AnyDictionary,
    trajs: &[Traj],
    dx: &[Vec<f64>],
    e: f64,
    reg: Regularization,
) -> Mat<f64> {
    let (nx, nu) = (trajs_nx(trajs), trajs_nu(trajs));
    let p = perturbed(trajs, dx, e);
    let m = perturbed(trajs, dx, -e);
    let kp = fit(dict, &data_of(nx, nu, &p), reg).unwrap().k;
    let km = fit(dict, &data_of(nx, nu, &m), reg).unwrap().k;
    (&kp - &km) * faer::Scale(0.5 / e)
}

// All Van der Pol trajectories here have nx = 2, nu = 1.
fn trajs_nx(_: &[Traj]) -> usize {
    2
}
fn trajs_nu(_: &[Traj]) -> usize {
    1
}

fn concat_dict() -> AnyDictionary {
    // z = [x1, x2, u]: all monomials to degree 2, plus sin/cos(x2) and u sin/cos(x2).
    Concat::new(vec![
        poly(3, 2),
        Trigonometric::new(3, vec![1], vec![2]).unwrap().into(),
    ])
    .unwrap()
    .into()
}

/// Indices in `b` of the values nearest to each of `a` (one-to-one, greedy); panics if the
/// nearest distance exceeds `tol`.
fn match_eigs(a: &[c64], b: &[c64], tol: f64) -> Vec<usize> {
    let mut used = vec![false; b.len()];
    a.iter()
        .map(|x| {
            let (j, d) = b
                .iter()
                .enumerate()
                .filter(|(j, _)| !used[*j])
                .map(|(j, y)| (j, (*x - *y).norm()))
                .min_by(|p, q| p.1.total_cmp(&q.1))
                .unwrap();
            assert!(
                d <= tol,
                "eigenvalue {x:?} has no partner within {tol:e} (nearest {d:e})"
            );
            used[j] = true;
            j
        })
        .collect()
}

const RCOND: f64 = 1e-12;
const PINV: Regularization = Regularization::Pinv { rcond: RCOND };

// ---------------------------------------------------------------------------------------------
// 1. fit against a naive dense computation
// ---------------------------------------------------------------------------------------------

#[test]
fn fit_matches_naive_polynomial_vdp() {
    let mut rng = Lcg(1);
    let trajs = vec![vdp_traj(300, &mut rng), vdp_traj(200, &mut rng)];
    let dict = poly(3, 3);
    let data = data_of(2, 1, &trajs);
    let f = fit(&dict, &data, PINV).unwrap();
    let (g, a, m) = naive_gram(&dict, &trajs, 2, 1);
    assert_eq!(f.n_pairs, 498);
    assert_eq!(m, 498);
    assert_eq!(f.inverse.rank, 20, "G should be full rank on this data");
    let k = naive_pinv(g.as_ref(), RCOND) * &a;
    let (eg, ea, ek) = (
        rel(f.g.as_ref(), g.as_ref()),
        rel(f.a.as_ref(), a.as_ref()),
        rel(f.k.as_ref(), k.as_ref()),
    );
    eprintln!(
        "poly(3,3) vdp: rel err G {eg:.2e} A {ea:.2e} K {ek:.2e} (tol {:.1e})",
        k_tol(&f)
    );
    assert!(eg < 1e-12 && ea < 1e-12, "G {eg:e} A {ea:e}");
    assert!(ek < k_tol(&f), "K rel err {ek:e}");

    // Tikhonov: K = (G + alpha I)^-1 A.
    let alpha = 1e-3;
    let ft = fit(&dict, &data, Regularization::Tikhonov { alpha }).unwrap();
    let ga = Mat::from_fn(20, 20, |i, j| g[(i, j)] + if i == j { alpha } else { 0.0 });
    let kt = naive_pinv(ga.as_ref(), 0.0) * &a;
    let et = rel(ft.k.as_ref(), kt.as_ref());
    eprintln!("tikhonov: K rel err {et:.2e}");
    assert!(et < 1e-10, "Tikhonov K rel err {et:e}");
    assert!(
        rel(ft.k.as_ref(), f.k.as_ref()) > 1e-6,
        "Tikhonov should differ from pinv"
    );
}

#[test]
fn fit_matches_naive_concat_uneven_trajectories() {
    let mut rng = Lcg(2);
    // The middle trajectory has one snapshot, hence no pair.
    let trajs = vec![
        vdp_traj(60, &mut rng),
        vdp_traj(1, &mut rng),
        vdp_traj(45, &mut rng),
    ];
    let dict = concat_dict();
    assert_eq!(dict.n_features(), 1 + 3 + 6 + 4);
    let data = data_of(2, 1, &trajs);
    assert_eq!(data.n_pairs(), 59 + 44);
    let f = fit(&dict, &data, PINV).unwrap();
    let (g, a, m) = naive_gram(&dict, &trajs, 2, 1);
    assert_eq!(f.n_pairs, m);
    let k = naive_pinv(g.as_ref(), RCOND) * &a;
    let (eg, ea, ek) = (
        rel(f.g.as_ref(), g.as_ref()),
        rel(f.a.as_ref(), a.as_ref()),
        rel(f.k.as_ref(), k.as_ref()),
    );
    eprintln!(
        "concat: rel err G {eg:.2e} A {ea:.2e} K {ek:.2e} (tol {:.1e}), rank {}",
        k_tol(&f),
        f.inverse.rank
    );
    assert!(eg < 1e-12 && ea < 1e-12, "G {eg:e} A {ea:e}");
    assert!(ek < k_tol(&f), "K rel err {ek:e}");

    // Pairs never cross trajectories: fitting the concatenation as one trajectory adds the two
    // boundary pairs and changes A; the naive concatenated computation agrees with that fit.
    let cat = Traj {
        x: trajs.iter().flat_map(|t| t.x.iter().copied()).collect(),
        u: trajs.iter().flat_map(|t| t.u.iter().copied()).collect(),
        len: trajs.iter().map(|t| t.len).sum(),
    };
    let fc = fit(&dict, &data_of(2, 1, std::slice::from_ref(&cat)), PINV).unwrap();
    assert_eq!(fc.n_pairs, 105);
    let (gc, ac, _) = naive_gram(&dict, std::slice::from_ref(&cat), 2, 1);
    assert!(rel(fc.a.as_ref(), ac.as_ref()) < 1e-12);
    assert!(rel(fc.g.as_ref(), gc.as_ref()) < 1e-12);
    let d = rel(fc.a.as_ref(), f.a.as_ref());
    assert!(
        d > 1e-3,
        "concatenated and per-trajectory A should differ, rel diff {d:e}"
    );
}

// ---------------------------------------------------------------------------------------------
// 2. chunked accumulation and thread-count independence
// ---------------------------------------------------------------------------------------------

#[test]
fn chunked_accumulation_merges_to_one_shot() {
    let mut rng = Lcg(3);
    let trajs = vec![vdp_traj(1500, &mut rng), vdp_traj(700, &mut rng)];
    let dict = poly(3, 3);
    let q = dict.n_features();
    let data = data_of(2, 1, &trajs);
    let mut one = GramSums::new(q).unwrap();
    one.accumulate(&dict, &data).unwrap();

    // Chunk 1: rows 0..=800 of trajectory 0; chunk 2: rows 800.. of trajectory 0 plus trajectory 1
    // (the shared snapshot 800 makes the pair (800, 801) belong to chunk 2 only).
    let c1 = Traj {
        x: trajs[0].x[..801 * 2].to_vec(),
        u: trajs[0].u[..801].to_vec(),
        len: 801,
    };
    let c2 = Traj {
        x: trajs[0].x[800 * 2..].to_vec(),
        u: trajs[0].u[800..].to_vec(),
        len: 700,
    };
    let mut a1 = GramSums::new(q).unwrap();
    a1.accumulate(&dict, &data_of(2, 1, &[c1])).unwrap();
    let mut a2 = GramSums::new(q).unwrap();
    a2.accumulate(&dict, &data_of(2, 1, &[c2, trajs[1].clone()]))
        .unwrap();
    a1.merge(&a2).unwrap();
    assert_eq!(a1.n_pairs, one.n_pairs);
    assert_eq!(one.n_pairs, 1499 + 699);
    let (eg, ea) = (
        rel(a1.g_sum.as_ref(), one.g_sum.as_ref()),
        rel(a1.a_sum.as_ref(), one.a_sum.as_ref()),
    );
    eprintln!(
        "chunked vs one-shot: rel G {eg:.2e} A {ea:.2e}, bitwise G {} A {}",
        same_bits(a1.g_sum.as_ref(), one.g_sum.as_ref()),
        same_bits(a1.a_sum.as_ref(), one.a_sum.as_ref())
    );
    assert!(eg <= 1e-13 && ea <= 1e-13, "G {eg:e} A {ea:e}");
    let (k1, k2) = (a1.fit(PINV).unwrap().k, one.fit(PINV).unwrap().k);
    let ek = rel(k1.as_ref(), k2.as_ref());
    assert!(ek < 1e-10, "K from merged chunks rel err {ek:e}");
    // The one-shot accumulator equals `fit`.
    assert!(same_bits(
        one.fit(PINV).unwrap().k.as_ref(),
        fit(&dict, &data, PINV).unwrap().k.as_ref()
    ));

    // Accumulating in two calls on the same accumulator also works.
    let mut twice = GramSums::new(q).unwrap();
    twice
        .accumulate(&dict, &data_of(2, 1, &trajs[..1]))
        .unwrap();
    twice
        .accumulate(&dict, &data_of(2, 1, &trajs[1..]))
        .unwrap();
    assert_eq!(twice.n_pairs, one.n_pairs);
    assert!(rel(twice.g_sum.as_ref(), one.g_sum.as_ref()) <= 1e-13);

    // Mismatched Q.
    let mut other = GramSums::new(q + 1).unwrap();
    assert!(matches!(other.merge(&one), Err(KoopError::Shape(_))));
    assert!(matches!(
        other.accumulate(&dict, &data),
        Err(KoopError::Shape(_))
    ));
    assert!(matches!(
        GramSums::new(q).unwrap().fit(PINV),
        Err(KoopError::NotEnoughData(_))
    ));
}

/// `f` run on a fresh rayon pool of `threads` threads.
fn on_threads<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

#[test]
fn large_dictionary_sums_match_the_dense_products_on_any_thread_count() {
    // Q >= 256: the pass shares one [G | A] sum between the threads (stacks of features added
    // by faer's parallel GEMM). Trajectories of several lengths (one shorter than a span, one
    // spanning several stacks), so that stacks mix spans of different trajectories.
    let mut rng = Lcg(21);
    let trajs = vec![
        vdp_traj(5100, &mut rng),
        vdp_traj(37, &mut rng),
        vdp_traj(2300, &mut rng),
        vdp_traj(900, &mut rng),
    ];
    let n_centers = 300;
    let dict: AnyDictionary = RadialBasis::new(
        3,
        rng.vec(3 * n_centers, -1.5, 1.5),
        n_centers,
        RbfKind::Gaussian,
        0.8,
    )
    .unwrap()
    .into();
    let q = dict.n_features();
    assert!(q >= 256, "Q = {q} must take the shared pass");
    let data = data_of(2, 1, &trajs);
    let run = |threads: usize| {
        on_threads(threads, || {
            let mut s = GramSums::new(q).unwrap();
            s.accumulate(&dict, &data).unwrap();
            s
        })
    };
    let one = run(1);
    let (g, a, m) = naive_gram(&dict, &trajs, 2, 1);
    assert_eq!(one.n_pairs, m);
    let inv = 1.0 / m as f64;
    let eg = rel((&one.g_sum * faer::Scale(inv)).as_ref(), g.as_ref());
    let ea = rel((&one.a_sum * faer::Scale(inv)).as_ref(), a.as_ref());
    assert!(
        eg < 1e-13 && ea < 1e-13,
        "against the dense products: G {eg:e}, A {ea:e}"
    );
    for threads in [2, 3] {
        let s = run(threads);
        assert!(
            same_bits(s.g_sum.as_ref(), one.g_sum.as_ref())
                && same_bits(s.a_sum.as_ref(), one.a_sum.as_ref()),
            "the sums differ with {threads} threads"
        );
        assert_eq!(s.n_pairs, m);
    }
}

#[test]
fn results_independent_of_thread_count() {
    let mut rng = Lcg(4);
    // ~20000 pairs over three trajectories: several tasks of up to TASK_PAIRS pairs.
    let trajs = vec![
        vdp_traj(9000, &mut rng),
        vdp_traj(6000, &mut rng),
        vdp_traj(5003, &mut rng),
    ];
    let dict = poly(3, 3);
    let data = data_of(2, 1, &trajs);
    assert!(
        data.tasks().len() >= 2,
        "need several tasks, got {}",
        data.tasks().len()
    );
    let dx = random_dx(&trajs, 2, &mut rng);
    let noise = NoiseModel::Gaussian {
        mean: vec![0.01, -0.02],
        std: vec![0.05, 0.03],
    };
    let run = |threads: usize| {
        on_threads(threads, || {
            let f = fit(&dict, &data, PINV).unwrap();
            let d = delta_koopman(&dict, &data, &f, &refs(&dx)).unwrap();
            let o2 = noise_mean_delta_koopman(&dict, &data, &f, &noise, Order::Second).unwrap();
            let ens = noise_ensemble(&dict, &data, &f, &noise, 2, 7).unwrap();
            (f, d, o2, ens)
        })
    };
    let (f1, d1, o1, e1) = run(1);
    for threads in [2, 4] {
        let (f2, d2, o2, e2) = run(threads);
        assert!(
            same_bits(f1.g.as_ref(), f2.g.as_ref()),
            "G differs with {threads} threads"
        );
        assert!(
            same_bits(f1.a.as_ref(), f2.a.as_ref()),
            "A differs with {threads} threads"
        );
        assert!(
            same_bits(f1.k.as_ref(), f2.k.as_ref()),
            "K differs with {threads} threads"
        );
        assert!(
            same_bits(d1.dk.as_ref(), d2.dk.as_ref()),
            "dK differs with {threads} threads"
        );
        assert!(
            same_bits(o1.dk.as_ref(), o2.dk.as_ref()),
            "order-2 dK differs with {threads} threads"
        );
        for (a, b) in e1.iter().zip(&e2) {
            assert!(
                same_bits(a.as_ref(), b.as_ref()),
                "ensemble differs with {threads} threads"
            );
        }
    }
}

// ---------------------------------------------------------------------------------------------
// 3. delta_koopman against central differences of refits
// ---------------------------------------------------------------------------------------------

fn check_delta_fd(
    dict: &AnyDictionary,
    trajs: &[Traj],
    reg: Regularization,
    seed: u64,
    label: &str,
) -> f64 {
    let mut rng = Lcg(seed);
    let data = data_of(2, 1, trajs);
    let f = fit(dict, &data, reg).unwrap();
    let dx = random_dx(trajs, 2, &mut rng);
    let d = delta_koopman(dict, &data, &f, &refs(&dx)).unwrap();
    assert_eq!(d.perturbed_rank, f.inverse.rank, "{label}: rank changed");
    // e dX ~ 1e-6 on states of order 1.
    let e = 1e-4;
    let fd = fd_k(dict, trajs, &dx, e, reg);
    let err = rel(d.dk.as_ref(), fd.as_ref());
    // dG and dA separately (G and A are quadratic in Psi: the central difference is nearly exact).
    let (gp, ap, _) = naive_gram(dict, &perturbed(trajs, &dx, e), 2, 1);
    let (gm, am, _) = naive_gram(dict, &perturbed(trajs, &dx, -e), 2, 1);
    let dg_fd = (&gp - &gm) * faer::Scale(0.5 / e);
    let da_fd = (&ap - &am) * faer::Scale(0.5 / e);
    let (eg, ea) = (
        rel(d.dg.as_ref(), dg_fd.as_ref()),
        rel(d.da.as_ref(), da_fd.as_ref()),
    );
    let sv = &f.inverse.singular_values;
    eprintln!(
        "{label}: cond {:.1e}, rank {} of {}, rel err dK {err:.2e} dG {eg:.2e} dA {ea:.2e}, |dK|/|K| {:.2e}",
        sv[0] / sv[f.inverse.rank - 1],
        f.inverse.rank,
        dict.n_features(),
        d.dk.norm_l2() / f.k.norm_l2()
    );
    assert!(eg < 1e-7 && ea < 1e-7, "{label}: dG {eg:e} dA {ea:e}");
    assert!(err < 1e-5, "{label}: dK vs FD rel err {err:e}");
    err
}

#[test]
fn delta_koopman_matches_finite_differences() {
    let mut rng = Lcg(5);
    let trajs = vec![
        vdp_traj(250, &mut rng),
        vdp_traj(150, &mut rng),
        vdp_traj(90, &mut rng),
    ];
    check_delta_fd(&poly(3, 3), &trajs, PINV, 51, "poly(3,3)");
    // Van der Pol trajectories make the trigonometric features nearly polynomial (cond(G) ~ 1e7,
    // which leaves the central difference itself only ~1e-3 accurate); use spread-out points.
    let trajs2 = vec![
        random_traj(120, 2.0, &mut rng),
        random_traj(1, 2.0, &mut rng),
        random_traj(200, 2.0, &mut rng),
    ];
    check_delta_fd(&concat_dict(), &trajs2, PINV, 52, "concat");
    check_delta_fd(
        &poly(3, 3),
        &trajs,
        Regularization::Tikhonov { alpha: 1e-4 },
        53,
        "poly(3,3) tikhonov",
    );
}

#[test]
fn delta_koopman_rank_deficient_zero_input() {
    // u == 0: the features u, u x1, u x2, u^2 vanish, so G has rank 6 of 10.
    let mut rng = Lcg(6);
    let mut trajs = vec![vdp_traj(200, &mut rng), vdp_traj(150, &mut rng)];
    for t in &mut trajs {
        t.u.iter_mut().for_each(|u| *u = 0.0);
    }
    let dict = poly(3, 2);
    let reg = Regularization::Pinv { rcond: 1e-10 };
    let f = fit(&dict, &data_of(2, 1, &trajs), reg).unwrap();
    assert_eq!(f.inverse.rank, 6);
    assert!(f.inverse.has_null_space());
    check_delta_fd(&dict, &trajs, reg, 61, "poly(3,2) u=0");
}

#[test]
fn delta_koopman_rank_deficient_fewer_pairs_than_features() {
    // M = 12 < Q = 20: G has rank 12 and its range rotates with X, so the null-projector terms of
    // the Golub-Pereyra derivative matter.
    let mut rng = Lcg(7);
    let trajs = vec![random_traj(13, 1.0, &mut rng)];
    let dict = poly(3, 3);
    let reg = Regularization::Pinv { rcond: 1e-10 };
    let data = data_of(2, 1, &trajs);
    let f = fit(&dict, &data, reg).unwrap();
    assert_eq!(f.inverse.rank, 12);
    check_delta_fd(&dict, &trajs, reg, 71, "poly(3,3) M<Q");
    // Without the null-projector terms the derivative is wrong here (so the FD test above really
    // exercises them).
    let dx = random_dx(&trajs, 2, &mut Lcg(71));
    let d = delta_koopman(&dict, &data, &f, &refs(&dx)).unwrap();
    let h = f.inverse.h().unwrap().as_ref();
    let no_null = -(h * &d.dg * h) * &f.a + h * &d.da;
    let fd = fd_k(&dict, &trajs, &dx, 1e-4, reg);
    let wrong = rel(no_null.as_ref(), fd.as_ref());
    eprintln!("M<Q: without null-projector terms rel err {wrong:.2e}");
    assert!(
        wrong > 1e-3,
        "null-projector terms should matter, rel err without them {wrong:e}"
    );
}

// ---------------------------------------------------------------------------------------------
// 4. noise-mean estimates
// ---------------------------------------------------------------------------------------------

#[test]
fn noise_mean_order1_equals_delta_of_mean() {
    let mut rng = Lcg(8);
    let trajs = vec![
        vdp_traj(300, &mut rng),
        vdp_traj(1, &mut rng),
        vdp_traj(120, &mut rng),
    ];
    let dict = concat_dict();
    let data = data_of(2, 1, &trajs);
    let f = fit(&dict, &data, PINV).unwrap();
    let noise = NoiseModel::Uniform {
        low: vec![0.0, -0.05],
        high: vec![0.1, 0.25],
    };
    let mu = [0.05, 0.1];
    let o1 = noise_mean_delta_koopman(&dict, &data, &f, &noise, Order::First).unwrap();
    let dx: Vec<Vec<f64>> = trajs.iter().map(|t| mu.repeat(t.len)).collect();
    let d = delta_koopman(&dict, &data, &f, &refs(&dx)).unwrap();
    let (ek, eg, ea) = (
        rel(o1.dk.as_ref(), d.dk.as_ref()),
        rel(o1.dg.as_ref(), d.dg.as_ref()),
        rel(o1.da.as_ref(), d.da.as_ref()),
    );
    eprintln!(
        "order 1 vs delta(mu): rel dK {ek:.1e} dG {eg:.1e} dA {ea:.1e}, bitwise dK {}",
        same_bits(o1.dk.as_ref(), d.dk.as_ref())
    );
    assert!(ek <= 1e-13 && eg <= 1e-13 && ea <= 1e-13);
    // Order 2 adds something for nonzero covariance.
    let o2 = noise_mean_delta_koopman(&dict, &data, &f, &noise, Order::Second).unwrap();
    assert!(rel(o2.dk.as_ref(), o1.dk.as_ref()) > 1e-3);
}

/// Monte Carlo of `E[K(X + n) - K(X)]` with antithetic pairs `mu +- d` (valid for symmetric
/// centered noise). Returns (mean plain, SE plain, mean antithetic, SE antithetic) in Frobenius.
fn mc_delta_k(
    dict: &AnyDictionary,
    trajs: &[Traj],
    noise: &NoiseModel,
    draws: usize,
    seed: u64,
) -> (Mat<f64>, f64, Mat<f64>, f64) {
    let data = data_of(2, 1, trajs);
    let k0 = fit(dict, &data, PINV).unwrap().k;
    let q = k0.nrows();
    let mu = noise.mean();
    let (mut s1, mut s2) = (Mat::<f64>::zeros(q, q), Mat::<f64>::zeros(q, q));
    let (mut a1, mut a2) = (Mat::<f64>::zeros(q, q), Mat::<f64>::zeros(q, q));
    let mut d = [0.0; 2];
    for s in 0..draws {
        let mut plus = trajs.to_vec();
        let mut minus = trajs.to_vec();
        for (k, t) in trajs.iter().enumerate() {
            for r in 0..t.len {
                let mut st = Stream::new(seed, &[s as u64, k as u64, r as u64]);
                noise.centered_draw(&mut st, &mu, &mut d);
                for i in 0..2 {
                    plus[k].x[r * 2 + i] += mu[i] + d[i];
                    minus[k].x[r * 2 + i] += mu[i] - d[i];
                }
            }
        }
        let kp = fit(dict, &data_of(2, 1, &plus), PINV).unwrap().k;
        let km = fit(dict, &data_of(2, 1, &minus), PINV).unwrap().k;
        let plain = &kp - &k0;
        let anti = (&kp + &km) * faer::Scale(0.5) - &k0;
        for i in 0..q {
            for j in 0..q {
                s1[(i, j)] += plain[(i, j)];
                s2[(i, j)] += plain[(i, j)] * plain[(i, j)];
                a1[(i, j)] += anti[(i, j)];
                a2[(i, j)] += anti[(i, j)] * anti[(i, j)];
            }
        }
    }
    let n = draws as f64;
    let stats = |s1: &Mat<f64>, s2: &Mat<f64>| {
        let mean = s1 * faer::Scale(1.0 / n);
        let mut var = 0.0;
        for i in 0..q {
            for j in 0..q {
                var += (s2[(i, j)] / n - mean[(i, j)].powi(2)).max(0.0) * n / (n - 1.0) / n;
            }
        }
        (mean, var.sqrt())
    };
    let (mp, sep) = stats(&s1, &s2);
    let (ma, sea) = stats(&a1, &a2);
    (mp, sep, ma, sea)
}

/// Order 2 at the clean data against the Monte Carlo mean of `K(X + n) - K(X)`.
///
/// Measured (M = 400, Polynomial(3, 2), Gaussian noise on both states, release-mode exploration with
/// M up to 6400): the relative gap `|o2 - MC| / |MC|` does not depend on M and grows like sigma^2
/// (about 4% at sigma = 0.015, 15% at 0.03, 55% at 0.06), i.e. the absolute gap is the O(sigma^4)
/// truncation of the expansion, while order 1 (zero for zero-mean noise) misses the whole O(sigma^2)
/// mean. So the test asserts the convergence order, not a fixed small gap.
#[test]
fn noise_mean_order2_matches_monte_carlo() {
    let mut rng = Lcg(9);
    let trajs = vec![vdp_traj(401, &mut rng)];
    let dict = poly(3, 2);
    let data = data_of(2, 1, &trajs);
    let f = fit(&dict, &data, PINV).unwrap();
    let draws = 250;

    // (a) Zero-mean Gaussian noise: order 1 is exactly zero, the whole mean is the O(S) bias.
    let mut gaps = Vec::new();
    for (sig, seed) in [(0.015, 99u64), (0.03, 98)] {
        let noise = NoiseModel::Gaussian {
            mean: vec![0.0, 0.0],
            std: vec![sig, sig],
        };
        let o1 = noise_mean_delta_koopman(&dict, &data, &f, &noise, Order::First)
            .unwrap()
            .dk;
        let o2 = noise_mean_delta_koopman(&dict, &data, &f, &noise, Order::Second)
            .unwrap()
            .dk;
        let (mp, sep, ma, sea) = mc_delta_k(&dict, &trajs, &noise, draws, seed);
        let n = ma.norm_l2();
        let e2 = (&o2 - &ma).norm_l2();
        let e2p = (&o2 - &mp).norm_l2();
        eprintln!(
            "zero-mean sigma={sig}, M=400, {draws} antithetic pairs: |MC| {n:.3e} (SE {sea:.1e}; plain MC SE {sep:.1e}), \
             |o2| {:.3e}, |o2 - MC| / |MC| = {:.3} ({:.0} SE), vs plain MC {:.3}; |o1 - MC| / |MC| = 1",
            o2.norm_l2(),
            e2 / n,
            e2 / sea,
            e2p / mp.norm_l2()
        );
        assert!(
            o1.norm_l2() == 0.0,
            "order 1 with zero-mean noise must vanish"
        );
        assert!(
            n > 20.0 * sea,
            "MC mean not resolved: |MC| {n:e}, SE {sea:e}"
        );
        assert!(e2p <= e2 + 4.0 * sep, "antithetic and plain MC disagree");
        gaps.push(e2 / n);
    }
    assert!(
        gaps[0] < 0.10,
        "order 2 off the MC mean by {:.1}% at sigma = 0.015",
        100.0 * gaps[0]
    );
    assert!(
        gaps[1] < 0.25,
        "order 2 off the MC mean by {:.1}% at sigma = 0.03",
        100.0 * gaps[1]
    );
    // Relative gap O(sigma^2): halving sigma at least halves it (about a quarter expected). A
    // wrong O(S) coefficient would leave a constant relative gap.
    assert!(
        gaps[0] < 0.5 * gaps[1],
        "relative gap does not shrink with sigma: {gaps:?}"
    );

    // (b) Small nonzero mean: order 2 clearly beats order 1.
    let sig = 0.015;
    let noise = NoiseModel::Gaussian {
        mean: vec![0.004, -0.003],
        std: vec![sig, sig],
    };
    let o1 = noise_mean_delta_koopman(&dict, &data, &f, &noise, Order::First)
        .unwrap()
        .dk;
    let o2 = noise_mean_delta_koopman(&dict, &data, &f, &noise, Order::Second)
        .unwrap()
        .dk;
    let (_, _, ma, sea) = mc_delta_k(&dict, &trajs, &noise, draws, 97);
    let n = ma.norm_l2();
    let (e1, e2) = ((&o1 - &ma).norm_l2(), (&o2 - &ma).norm_l2());
    eprintln!(
        "mean (0.004,-0.003), sigma={sig}: |MC| {n:.3e} (SE {sea:.1e}); |o1 - MC| / |MC| = {:.3}, |o2 - MC| / |MC| = {:.3}",
        e1 / n,
        e2 / n
    );
    assert!(
        e2 < 0.5 * e1,
        "order 2 should be clearly closer to the MC mean than order 1"
    );
    assert!(
        e2 < 0.15 * n,
        "order 2 off the MC mean by {:.1}%",
        100.0 * e2 / n
    );

    // (c) method.md's use: order 2 evaluated at the noisy data. Report its average over noisy data
    // sets against the same MC mean (both approximate E[K(X + n) - K(X)] to O(S)).
    let sig = 0.03;
    let noise = NoiseModel::Gaussian {
        mean: vec![0.0, 0.0],
        std: vec![sig, sig],
    };
    let (_, _, ma, _) = mc_delta_k(&dict, &trajs, &noise, draws, 98);
    let mut avg = Mat::<f64>::zeros(10, 10);
    let nd = 40;
    let mut d = [0.0; 2];
    for s in 0..nd {
        let mut noisy = trajs.clone();
        for r in 0..noisy[0].len {
            let mut st = Stream::new(5, &[s as u64, 0, r as u64]);
            noise.centered_draw(&mut st, &[0.0, 0.0], &mut d);
            noisy[0].x[2 * r] += d[0];
            noisy[0].x[2 * r + 1] += d[1];
        }
        let dn = data_of(2, 1, &noisy);
        let fnz = fit(&dict, &dn, PINV).unwrap();
        avg += noise_mean_delta_koopman(&dict, &dn, &fnz, &noise, Order::Second)
            .unwrap()
            .dk
            * faer::Scale(1.0 / nd as f64);
    }
    let gap = (&avg - &ma).norm_l2() / ma.norm_l2();
    eprintln!("sigma={sig}: order 2 evaluated at noisy data, mean over {nd} data sets: |o2(X~) - MC| / |MC| = {gap:.3}");
    assert!(
        gap < 0.3,
        "order 2 at noisy data off the MC mean by {:.1}%",
        100.0 * gap
    );
}

// ---------------------------------------------------------------------------------------------
// 5. noise_ensemble against explicit draws
// ---------------------------------------------------------------------------------------------

/// The draw of ensemble member `s` at snapshot `row` of trajectory `k`, keyed as sensitivity.rs /
/// noise.rs document it: one `Stream::new(seed, [s, k, row / SPAN_PAIRS])` per aligned block of
/// `SPAN_PAIRS` rows, consumed row by row.
fn replay_draw(
    noise: &NoiseModel,
    mu: &[f64],
    seed: u64,
    s: usize,
    k: usize,
    row: usize,
    out: &mut [f64],
) {
    let bp = SPAN_PAIRS;
    let mut st = Stream::new(seed, &[s as u64, k as u64, (row / bp) as u64]);
    for _ in 0..=row % bp {
        noise.centered_draw(&mut st, mu, out);
    }
}

fn check_ensemble(
    dict: &AnyDictionary,
    trajs: &[Traj],
    noise: &NoiseModel,
    reg: Regularization,
    label: &str,
) {
    let data = data_of(2, 1, trajs);
    let f = fit(dict, &data, reg).unwrap();
    let (n_samples, seed) = (4, 12345u64);
    let ens = noise_ensemble(dict, &data, &f, noise, n_samples, seed).unwrap();
    assert_eq!(ens.len(), n_samples);
    let mu = noise.mean();
    let sel = dict.selection();
    let mut worst: f64 = 0.0;
    for (s, ds) in ens.iter().enumerate() {
        let dx: Vec<Vec<f64>> = trajs
            .iter()
            .enumerate()
            .map(|(k, t)| {
                let mut v = vec![0.0; t.len * 2];
                for r in 0..t.len {
                    replay_draw(noise, &mu, seed, s, k, r, &mut v[r * 2..r * 2 + 2]);
                }
                // The crate's own replay helper agrees.
                let mut w = [0.0; 2];
                for r in [0, t.len / 2, t.len - 1] {
                    snapshot_draw(noise, seed, s, k, r, &mut w);
                    assert_eq!(&w[..], &v[r * 2..r * 2 + 2]);
                }
                v
            })
            .collect();
        let d = delta_koopman(dict, &data, &f, &refs(&dx)).unwrap();
        let db = select_columns(d.dk.as_ref(), &sel);
        let e = rel(ds.as_ref(), db.as_ref());
        worst = worst.max(e);
        assert!(e < 1e-10, "{label}: sample {s}: rel err {e:e}");
    }
    eprintln!("{label}: ensemble vs delta_koopman(draw) B worst rel err {worst:.2e}");
    // Different samples and seeds give different draws.
    assert!(rel(ens[0].as_ref(), ens[1].as_ref()) > 1e-3);
    let other = noise_ensemble(dict, &data, &f, noise, 1, seed + 1).unwrap();
    assert!(rel(other[0].as_ref(), ens[0].as_ref()) > 1e-3);
    // Same seed: same bits.
    let again = noise_ensemble(dict, &data, &f, noise, 2, seed).unwrap();
    assert!(same_bits(again[1].as_ref(), ens[1].as_ref()));
    assert!(noise_ensemble(dict, &data, &f, noise, 0, seed)
        .unwrap()
        .is_empty());
}

#[test]
fn noise_ensemble_matches_explicit_draws_full_rank() {
    let mut rng = Lcg(10);
    // Trajectory 0 spans two blocks (row keys continue across the block boundary).
    let trajs = vec![
        vdp_traj(700, &mut rng),
        vdp_traj(1, &mut rng),
        vdp_traj(80, &mut rng),
    ];
    let uni = NoiseModel::Uniform {
        low: vec![0.0, 0.0],
        high: vec![0.1, 0.2],
    };
    check_ensemble(&poly(3, 2), &trajs, &uni, PINV, "poly(3,2) uniform");
    let gau = NoiseModel::Gaussian {
        mean: vec![0.02, 0.0],
        std: vec![0.05, 0.1],
    };
    check_ensemble(&concat_dict(), &trajs, &gau, PINV, "concat gaussian");
    let smp = NoiseModel::Samples {
        rows: vec![0.0, 0.1, 0.05, -0.02, 0.2, 0.0],
        nx: 2,
    };
    check_ensemble(
        &poly(3, 2),
        &trajs,
        &smp,
        Regularization::Tikhonov { alpha: 1e-4 },
        "poly(3,2) samples tikhonov",
    );
}

#[test]
fn noise_ensemble_matches_explicit_draws_rank_deficient() {
    let mut rng = Lcg(11);
    let reg = Regularization::Pinv { rcond: 1e-10 };
    // M < Q: rotating null space.
    let trajs = vec![random_traj(13, 1.0, &mut rng)];
    let f = fit(&poly(3, 3), &data_of(2, 1, &trajs), reg).unwrap();
    assert!(f.inverse.has_null_space() && f.inverse.rank == 12);
    let gau = NoiseModel::Gaussian {
        mean: vec![0.0, 0.0],
        std: vec![0.05, 0.1],
    };
    check_ensemble(&poly(3, 3), &trajs, &gau, reg, "poly(3,3) M<Q");
    // u == 0: vanishing columns.
    let mut trajs = vec![vdp_traj(200, &mut rng), vdp_traj(90, &mut rng)];
    for t in &mut trajs {
        t.u.iter_mut().for_each(|u| *u = 0.0);
    }
    let uni = NoiseModel::Uniform {
        low: vec![0.0, 0.0],
        high: vec![0.1, 0.2],
    };
    check_ensemble(&poly(3, 2), &trajs, &uni, reg, "poly(3,2) u=0");
}

// ---------------------------------------------------------------------------------------------
// 6. spectrum
// ---------------------------------------------------------------------------------------------

fn check_spectrum(k: MatRef<'_, f64>, label: &str) -> Spectrum {
    let q = k.nrows();
    let spec = Spectrum::new(k).unwrap();
    let lam = &spec.eigenvalues;
    assert_eq!(lam.len(), q);
    let kc = to_c(k);
    let diag = Mat::from_fn(
        q,
        q,
        |i, j| if i == j { lam[i] } else { c64::new(0.0, 0.0) },
    );
    let res = (&kc * &spec.xi - &spec.xi * &diag).norm_l2() / (kc.norm_l2() * spec.xi.norm_l2());
    let wx = &spec.w * &spec.xi;
    let id = Mat::from_fn(q, q, |i, j| c64::new(if i == j { 1.0 } else { 0.0 }, 0.0));
    let ew = (&wx - &id).norm_l2();
    eprintln!(
        "{label}: |K Xi - Xi L| rel {res:.1e}, |W Xi - I| {ew:.1e}, cond {:.2e}, min gap {:.2e}",
        spec.condition, spec.min_gap
    );
    assert!(res < 1e-10, "{label}: eigen residual {res:e}");
    assert!(ew < 1e-10, "{label}: W Xi - I = {ew:e}");
    // Ordering: nonincreasing modulus; in a conjugate pair, positive imaginary part first.
    for i in 1..q {
        assert!(
            lam[i].norm() <= lam[i - 1].norm(),
            "{label}: order broken at {i}: {lam:?}"
        );
    }
    let mut i = 0;
    while i < q {
        if lam[i].im != 0.0 {
            assert!(
                lam[i].im > 0.0,
                "{label}: pair at {i} starts with negative imaginary part"
            );
            assert!(
                i + 1 < q && (lam[i + 1] - lam[i].conj()).norm() <= 1e-12 * lam[i].norm().max(1.0)
            );
            i += 2;
        } else {
            i += 1;
        }
    }
    // Normalization: unit 2-norm columns with the largest entry real positive.
    for c in 0..q {
        let col = spec.xi.col(c);
        let nrm = col.iter().map(|v| v.norm_sqr()).sum::<f64>().sqrt();
        assert!((nrm - 1.0).abs() < 1e-12);
        let nmax = (0..q).map(|r| col[r].norm()).fold(0.0, f64::max);
        let big = (0..q)
            .find(|&r| col[r].norm() >= nmax * (1.0 - 1e-11))
            .unwrap();
        assert!(
            col[big].re > 0.0 && col[big].im.abs() <= 1e-12,
            "{label}: column {c} phase"
        );
    }
    // Eigenvalues agree with nalgebra's Schur form.
    let nk = nalgebra::DMatrix::from_fn(q, q, |i, j| k[(i, j)]);
    let ne: Vec<c64> = nk
        .complex_eigenvalues()
        .iter()
        .map(|z| c64::new(z.re, z.im))
        .collect();
    let scale = lam[0].norm().max(1.0);
    match_eigs(lam, &ne, 1e-8 * scale);
    // Deterministic.
    let again = Spectrum::new(k).unwrap();
    let bits = |v: c64| (v.re.to_bits(), v.im.to_bits());
    for (a, b) in again.eigenvalues.iter().zip(lam) {
        assert_eq!(bits(*a), bits(*b));
    }
    for i in 0..q {
        for j in 0..q {
            assert_eq!(bits(again.xi[(i, j)]), bits(spec.xi[(i, j)]));
            assert_eq!(bits(again.w[(i, j)]), bits(spec.w[(i, j)]));
        }
    }
    spec
}

#[test]
fn spectrum_of_fitted_and_random_k() {
    let mut rng = Lcg(12);
    let trajs = vec![vdp_traj(400, &mut rng), vdp_traj(300, &mut rng)];
    let f = fit(&poly(3, 2), &data_of(2, 1, &trajs), PINV).unwrap();
    check_spectrum(f.k.as_ref(), "fitted poly(3,2)");
    let f3 = fit(&poly(3, 3), &data_of(2, 1, &trajs), PINV).unwrap();
    check_spectrum(f3.k.as_ref(), "fitted poly(3,3)");
    let k = rng.mat(8, 8, -0.5, 0.5);
    let spec = check_spectrum(k.as_ref(), "random 8x8");
    assert!(
        spec.eigenvalues.iter().any(|l| l.im != 0.0),
        "want a complex pair in the random test"
    );
}

#[test]
fn spectrum_tie_breaking() {
    // Span diagonal: 0.5, 0.6 -+ 0.3i (as [[0.6, 0.3], [-0.3, 0.6]]), -0.9, 0.9.
    let mut k = Mat::<f64>::zeros(5, 5);
    k[(0, 0)] = 0.5;
    k[(1, 1)] = 0.6;
    k[(1, 2)] = 0.3;
    k[(2, 1)] = -0.3;
    k[(2, 2)] = 0.6;
    k[(3, 3)] = -0.9;
    k[(4, 4)] = 0.9;
    let spec = Spectrum::new(k.as_ref()).unwrap();
    let l = &spec.eigenvalues;
    let want = [(0.9, 0.0), (-0.9, 0.0), (0.6, 0.3), (0.6, -0.3), (0.5, 0.0)];
    for (i, &(re, im)) in want.iter().enumerate() {
        assert!(
            (l[i].re - re).abs() < 1e-14 && (l[i].im - im).abs() < 1e-14,
            "position {i}: {l:?}"
        );
    }
    // Modes are the selected columns of W.
    let m = spec.modes(&[1, 3]);
    assert_eq!((m.nrows(), m.ncols()), (5, 2));
    assert_eq!(m[(2, 1)], spec.w[(2, 3)]);
}

// ---------------------------------------------------------------------------------------------
// 7. eigen-sensitivities
// ---------------------------------------------------------------------------------------------

/// A random 6x6 `K` with well separated eigenvalues (a complex pair included) and a random `dK`.
fn random_k(seed: u64) -> (Mat<f64>, Mat<f64>) {
    let mut rng = Lcg(seed);
    loop {
        let k = rng.mat(6, 6, -0.6, 0.6);
        let dk = rng.mat(6, 6, -1.0, 1.0);
        let s = Spectrum::new(k.as_ref()).unwrap();
        if s.min_gap > 0.05 && s.eigenvalues.iter().any(|l| l.im != 0.0) && s.condition < 100.0 {
            return (k, dk);
        }
    }
}

fn spectrum_at(k: MatRef<'_, f64>, dk: MatRef<'_, f64>, e: f64) -> Spectrum {
    Spectrum::new((k + dk * faer::Scale(e)).as_ref()).unwrap()
}

/// Reorders the eigenpairs of `s` to follow `reference`'s eigenvalues.
fn reorder(s: &Spectrum, reference: &[c64], tol: f64) -> (Vec<c64>, Mat<c64>, Mat<c64>) {
    let idx = match_eigs(reference, &s.eigenvalues, tol);
    let q = idx.len();
    let lam = idx.iter().map(|&i| s.eigenvalues[i]).collect();
    let xi = Mat::from_fn(q, q, |r, c| s.xi[(r, idx[c])]);
    let w = Mat::from_fn(q, q, |r, c| s.w[(idx[r], c)]);
    (lam, xi, w)
}

fn check_eigen_sensitivity(k: MatRef<'_, f64>, dk: MatRef<'_, f64>, sel: &[usize], label: &str) {
    let q = k.nrows();
    let spec = Spectrum::new(k).unwrap();
    let es = EigenSensitivity::new(&spec, dk, 1e-8).unwrap();
    let e = 1e-6 * k.norm_l2() / dk.norm_l2();
    let sp = spectrum_at(k, dk, e);
    let sm = spectrum_at(k, dk, -e);
    let tol = 1e-3 * spec.min_gap;
    let (lp, xp, wp) = reorder(&sp, &spec.eigenvalues, tol);
    let (lm, xm, wm) = reorder(&sm, &spec.eigenvalues, tol);
    let s2 = 0.5 / e;
    let cs2 = faer::Scale(c64::new(s2, 0.0));

    // dlambda.
    let dl_fd = Mat::from_fn(q, 1, |i, _| (lp[i] - lm[i]) * s2);
    let dl = Mat::from_fn(q, 1, |i, _| es.dlambda[i]);
    let el = relc(dl.as_ref(), dl_fd.as_ref());

    // dXi: W (Xi+ - Xi-) / 2e = E + diag (the diagonal is the arbitrary rescaling of the
    // normalized eigenvectors); likewise (W+ - W-) / 2e Xi = -E - diag.
    let pxi = &spec.w * (&xp - &xm) * cs2;
    let pw = (&wp - &wm) * &spec.xi * cs2;
    let off = |m: &Mat<c64>, sign: f64| {
        Mat::from_fn(q, q, |i, j| {
            if i == j {
                c64::new(0.0, 0.0)
            } else {
                m[(i, j)] * sign
            }
        })
    };
    let exi = relc(off(&pxi, 1.0).as_ref(), off(&es.e, 1.0).as_ref());
    let ew = relc(off(&pw, 1.0).as_ref(), off(&es.e, -1.0).as_ref());
    // Diagonals of the two projections cancel (W Xi = I along the path).
    let dd = (0..q)
        .map(|i| (pxi[(i, i)] + pw[(i, i)]).norm())
        .fold(0.0, f64::max);
    // delta_right / delta_left versus the FD with the rescaling removed.
    let alpha = Mat::from_fn(q, q, |i, j| {
        if i == j {
            pxi[(i, i)]
        } else {
            c64::new(0.0, 0.0)
        }
    });
    let dxi_fd = (&xp - &xm) * cs2 - &spec.xi * &alpha;
    let dw_fd = (&wp - &wm) * cs2 + &alpha * &spec.w;
    let exr = relc(es.delta_right(&spec).as_ref(), dxi_fd.as_ref());
    let ewl = relc(es.delta_left(&spec).as_ref(), dw_fd.as_ref());
    eprintln!(
        "{label}: Q={q} min gap {:.2e} cond {:.1e}: dlambda {el:.1e}, offdiag W dXi {exi:.1e}, offdiag dW Xi {ew:.1e}, \
         diag sum {dd:.1e}, dXi {exr:.1e}, dW {ewl:.1e}",
        spec.min_gap, spec.condition
    );
    assert!(el < 1e-6, "{label}: dlambda rel err {el:e}");
    assert!(
        exi < 1e-5 && ew < 1e-5,
        "{label}: E rel err {exi:e} / {ew:e}"
    );
    assert!(exr < 1e-5 && ewl < 1e-5, "{label}: dXi {exr:e} dW {ewl:e}");
    assert!(dd < 1e-5 * es.e.norm_l2().max(1.0));

    // Modal error with all modes kept equals dK B.
    let all: Vec<usize> = (0..q).collect();
    let db = select_columns(dk, sel);
    let em = rel(
        es.modal_error_matrix(&spec, sel, &all).unwrap().as_ref(),
        db.as_ref(),
    );
    assert!(
        em < 1e-9,
        "{label}: modal error (all modes) vs dK B rel err {em:e}"
    );
    // Truncated modal model: FD of Re sum_{kept} xi_q lambda_q w_q* B.
    let mut r = q / 2;
    if r > 0 && spec.eigenvalues[r - 1].im > 0.0 {
        r += 1;
    }
    let kept: Vec<usize> = (0..r).collect();
    let modal = |l: &[c64], x: &Mat<c64>, w: &Mat<c64>| {
        Mat::from_fn(q, sel.len(), |a, j| {
            kept.iter()
                .map(|&m| x[(a, m)] * l[m] * w[(m, sel[j])])
                .sum::<c64>()
                .re
        })
    };
    let fd_modal = (modal(&lp, &xp, &wp) - modal(&lm, &xm, &wm)) * faer::Scale(s2);
    let et = rel(
        es.modal_error_matrix(&spec, sel, &kept).unwrap().as_ref(),
        fd_modal.as_ref(),
    );
    assert!(
        et < 1e-5,
        "{label}: truncated modal error ({r} modes) vs FD rel err {et:e}"
    );

    // Horizon-n error: divided differences = Horner = FD of K^n B.
    let bcols = select_columns(Mat::<f64>::identity(q, q).as_ref(), sel);
    let pow = |m: MatRef<'_, f64>, n: usize| {
        let mut p = Mat::<f64>::identity(q, q);
        for _ in 0..n {
            p = m * &p;
        }
        p * &bcols
    };
    for n in [1usize, 3, 10] {
        let h = es.horizon_error_matrix(&spec, sel, n).unwrap();
        let p = horner_power_delta(k, dk, bcols.as_ref(), n);
        let kp = k + dk * faer::Scale(e);
        let km = k - dk * faer::Scale(e);
        let fd = (pow(kp.as_ref(), n) - pow(km.as_ref(), n)) * faer::Scale(s2);
        let (ehp, epf) = (rel(h.as_ref(), p.as_ref()), rel(p.as_ref(), fd.as_ref()));
        eprintln!(
            "{label}: horizon({n}) vs sum_k K^k dK K^(n-1-k) B rel {ehp:.1e}; that vs FD {epf:.1e}"
        );
        assert!(
            ehp < 1e-9,
            "{label}: horizon({n}) vs exact sum rel err {ehp:e}"
        );
        assert!(epf < 1e-6, "{label}: exact sum ({n}) vs FD rel err {epf:e}");
        if n == 1 {
            assert!(rel(h.as_ref(), db.as_ref()) < 1e-12);
        }
    }
}

/// `sum_{k<n} K^k dK K^(n-1-k) B`, term by term (the test's own reference for `d(K^n) B`).
fn horner_power_delta(
    k: MatRef<'_, f64>,
    dk: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    n: usize,
) -> Mat<f64> {
    let q = k.nrows();
    let pow = |m: usize| {
        let mut p = Mat::<f64>::identity(q, q);
        for _ in 0..m {
            p = k * &p;
        }
        p
    };
    let mut out = Mat::<f64>::zeros(q, b.ncols());
    for j in 0..n {
        out += pow(j) * dk * pow(n - 1 - j) * b;
    }
    out
}

#[test]
fn power_delta_matches_exact_sum_and_fd() {
    let (k, dk) = random_k(19);
    let b = select_columns(Mat::<f64>::identity(6, 6).as_ref(), &[1, 2, 4]);
    assert_eq!(
        power_delta(k.as_ref(), dk.as_ref(), b.as_ref(), 0)
            .unwrap()
            .norm_l2(),
        0.0
    );
    let e = 1e-6;
    for n in [1usize, 2, 3, 10] {
        let p = power_delta(k.as_ref(), dk.as_ref(), b.as_ref(), n).unwrap();
        let want = horner_power_delta(k.as_ref(), dk.as_ref(), b.as_ref(), n);
        let kp = &k + &dk * faer::Scale(e);
        let km = &k - &dk * faer::Scale(e);
        let fd =
            (horner_pow(kp.as_ref(), n) - horner_pow(km.as_ref(), n)) * &b * faer::Scale(0.5 / e);
        let (ew, ef) = (rel(p.as_ref(), want.as_ref()), rel(p.as_ref(), fd.as_ref()));
        eprintln!("power_delta({n}): vs exact sum {ew:.2e}, vs FD {ef:.2e}");
        assert!(
            ew < 1e-12 && ef < 1e-6,
            "power_delta({n}) rel err {ew:e} (exact sum), {ef:e} (FD)"
        );
    }
    // Exact for a defective K too: d(K^2) = dK K + K dK.
    let mut j = Mat::<f64>::identity(2, 2);
    j[(0, 1)] = 1.0;
    let dj = Mat::from_fn(2, 2, |i, c| 0.1 * (1 + i + 2 * c) as f64);
    let p = power_delta(
        j.as_ref(),
        dj.as_ref(),
        Mat::<f64>::identity(2, 2).as_ref(),
        2,
    )
    .unwrap();
    let want = &dj * &j + &j * &dj;
    assert!(rel(p.as_ref(), want.as_ref()) < 1e-15);
}

fn horner_pow(m: MatRef<'_, f64>, n: usize) -> Mat<f64> {
    let mut p = Mat::<f64>::identity(m.nrows(), m.ncols());
    for _ in 0..n {
        p = m * &p;
    }
    p
}

#[test]
fn eigen_sensitivity_random_k() {
    let (k, dk) = random_k(13);
    check_eigen_sensitivity(k.as_ref(), dk.as_ref(), &[1, 2, 4], "random 6x6");
}

#[test]
fn eigen_sensitivity_fitted_k() {
    let mut rng = Lcg(14);
    let trajs = vec![vdp_traj(400, &mut rng), vdp_traj(300, &mut rng)];
    let dict = poly(3, 2);
    let data = data_of(2, 1, &trajs);
    let f = fit(&dict, &data, PINV).unwrap();
    let dx = random_dx(&trajs, 2, &mut rng);
    let d = delta_koopman(&dict, &data, &f, &refs(&dx)).unwrap();
    check_eigen_sensitivity(
        f.k.as_ref(),
        d.dk.as_ref(),
        &dict.selection(),
        "fitted poly(3,2)",
    );
}

#[test]
fn paper_tensors_contract_to_factored_form() {
    let (k, dk) = random_k(15);
    let q: usize = 6;
    let spec = Spectrum::new(k.as_ref()).unwrap();
    let es = EigenSensitivity::new(&spec, dk.as_ref(), 1e-8).unwrap();
    let (cl, cxi, cw) = paper_tensors(&spec, 6, 1e-8).unwrap();
    assert_eq!(
        (cl.len(), cxi.len(), cw.len()),
        (q * q * q, q.pow(4), q.pow(4))
    );
    let dxi = es.delta_right(&spec);
    let dw = es.delta_left(&spec);
    let mut dl_t = Mat::<c64>::zeros(q, 1);
    let mut dxi_t = Mat::<c64>::zeros(q, q);
    let mut dw_t = Mat::<c64>::zeros(q, q);
    for m in 0..q {
        for a in 0..q {
            for b in 0..q {
                let ab = a * q + b;
                let v = dk[(a, b)];
                dl_t[(m, 0)] += cl[m * q * q + ab] * v;
                for r in 0..q {
                    dxi_t[(r, m)] += cxi[(m * q * q + ab) * q + r] * v;
                    dw_t[(m, r)] += cw[(m * q * q + ab) * q + r] * v;
                }
            }
        }
    }
    let dl = Mat::from_fn(q, 1, |i, _| es.dlambda[i]);
    let (e1, e2, e3) = (
        relc(dl_t.as_ref(), dl.as_ref()),
        relc(dxi_t.as_ref(), dxi.as_ref()),
        relc(dw_t.as_ref(), dw.as_ref()),
    );
    eprintln!("paper tensors: dlambda {e1:.1e} dXi {e2:.1e} dW {e3:.1e}");
    assert!(e1 < 1e-10 && e2 < 1e-10 && e3 < 1e-10);
    assert!(matches!(
        paper_tensors(&spec, 5, 1e-8),
        Err(KoopError::InvalidArgument(_))
    ));
}

// ---------------------------------------------------------------------------------------------
// 8. near-repeated and defective spectra
// ---------------------------------------------------------------------------------------------

#[test]
fn near_repeated_eigenvalues_are_refused() {
    let mut rng = Lcg(16);
    let t = Mat::from_fn(3, 3, |i, j| if i == j { 1.0 } else { 0.0 }) + rng.mat(3, 3, -0.3, 0.3);
    let tinv = naive_pinv(t.as_ref(), 0.0);
    let dk = rng.mat(3, 3, -1.0, 1.0);
    let build = |d: [f64; 3]| {
        let dm = Mat::from_fn(3, 3, |i, j| if i == j { d[i] } else { 0.0 });
        &t * dm * &tinv
    };
    let near = build([0.9, 0.9 + 1e-10, 0.3]);
    let spec = Spectrum::new(near.as_ref()).unwrap();
    let r = EigenSensitivity::new(&spec, dk.as_ref(), 1e-6);
    assert!(
        matches!(r, Err(KoopError::NearRepeatedEigenvalues(_))),
        "got {r:?}"
    );
    // Control: separated eigenvalues pass with the same tolerance.
    let far = build([0.9, 0.5, 0.3]);
    let spec = Spectrum::new(far.as_ref()).unwrap();
    assert!(EigenSensitivity::new(&spec, dk.as_ref(), 1e-6).is_ok());
    // Shape check.
    assert!(matches!(
        EigenSensitivity::new(&spec, Mat::<f64>::zeros(2, 2).as_ref(), 1e-6),
        Err(KoopError::Shape(_))
    ));
}

#[test]
fn defective_jordan_block_errors_without_nan() {
    let mut k = Mat::<f64>::identity(2, 2);
    k[(0, 1)] = 1.0;
    let dk = Mat::from_fn(2, 2, |i, j| 0.1 * (1 + i + 2 * j) as f64);
    match Spectrum::new(k.as_ref()) {
        Err(e) => {
            eprintln!("Jordan block: Spectrum::new -> {e:?}");
            assert!(matches!(
                e,
                KoopError::Numerical(_) | KoopError::NearRepeatedEigenvalues(_)
            ));
        }
        Ok(spec) => {
            eprintln!(
                "Jordan block: eigenvalues {:?}, cond {:.2e}",
                spec.eigenvalues, spec.condition
            );
            assert!(spec
                .eigenvalues
                .iter()
                .all(|l| l.re.is_finite() && l.im.is_finite()));
            assert!(all_finite_c(spec.w.as_ref()) && all_finite_c(spec.xi.as_ref()));
            let r = EigenSensitivity::new(&spec, dk.as_ref(), 1e-6);
            assert!(
                matches!(
                    r,
                    Err(KoopError::NearRepeatedEigenvalues(_)) | Err(KoopError::Numerical(_))
                ),
                "got {r:?}"
            );
            // Even with no gap tolerance: an error, or finite output.
            if let Ok(es) = EigenSensitivity::new(&spec, dk.as_ref(), 0.0) {
                assert!(all_finite_c(es.c.as_ref()) && all_finite_c(es.e.as_ref()));
                assert!(all_finite(
                    es.horizon_error_matrix(&spec, &[0, 1], 3).unwrap().as_ref()
                ));
            }
        }
    }
    // Non-finite and non-square K.
    let mut bad = k.clone();
    bad[(0, 0)] = f64::NAN;
    assert!(matches!(
        Spectrum::new(bad.as_ref()),
        Err(KoopError::NonFinite(_))
    ));
    assert!(matches!(
        Spectrum::new(Mat::<f64>::zeros(2, 3).as_ref()),
        Err(KoopError::Shape(_))
    ));
}

// ---------------------------------------------------------------------------------------------
// 9. online estimator
// ---------------------------------------------------------------------------------------------

#[test]
fn online_step_matches_hand_computation() {
    let mut rng = Lcg(17);
    let dict = poly(3, 2);
    let (q, nz) = (dict.n_features(), 3);
    let f = rng.mat(q, nz, -1.0, 1.0);
    let d = rng.mat(q, nz, -0.1, 0.1);
    let ens: Vec<Mat<f64>> = (0..5).map(|_| rng.mat(q, nz, -0.1, 0.1)).collect();
    let est = OnlineEstimator::new(dict.clone(), &f, &d, &ens).unwrap();
    assert_eq!((est.dim_z(), est.n_samples()), (3, 5));
    let mut psi = vec![0.0; q];
    for _ in 0..5 {
        let z = rng.vec(3, -1.0, 1.0);
        dict.eval(&z, &mut psi, None, None);
        let p = Mat::from_fn(1, q, |_, j| psi[j]);
        let (pf, pd) = (&p * &f, &p * &d);
        let pe: Vec<Mat<f64>> = ens.iter().map(|m| &p * m).collect();
        let (mut pred, mut err, mut std) = (vec![0.0; 3], vec![0.0; 3], vec![0.0; 3]);
        est.step(&z, &mut pred, &mut err, &mut std).unwrap();
        for i in 0..3 {
            let rms = (pe.iter().map(|m| m[(0, i)].powi(2)).sum::<f64>() / 5.0).sqrt();
            assert!((pred[i] - pf[(0, i)]).abs() <= 1e-13 * pf[(0, i)].abs().max(1.0));
            assert!((err[i] - pd[(0, i)]).abs() <= 1e-13 * pd[(0, i)].abs().max(1.0));
            assert!(
                (std[i] - rms).abs() <= 1e-13 * rms.max(1.0),
                "std {} vs {rms}",
                std[i]
            );
        }
        // Only the states requested.
        let (mut p2, mut e2, mut s2) = (vec![0.0; 2], vec![0.0; 2], vec![0.0; 2]);
        est.step(&z, &mut p2, &mut e2, &mut s2).unwrap();
        assert_eq!(
            (&p2[..], &e2[..], &s2[..]),
            (&pred[..2], &err[..2], &std[..2])
        );
    }
    // No ensemble: zero spread.
    let est0 = OnlineEstimator::new(dict.clone(), &f, &d, &[]).unwrap();
    let (mut pred, mut err, mut std) = (vec![0.0; 3], vec![0.0; 3], vec![1.0; 3]);
    est0.step(&[0.1, 0.2, 0.3], &mut pred, &mut err, &mut std)
        .unwrap();
    assert_eq!(std, vec![0.0; 3]);
    // Shapes and finiteness.
    let wrong = Mat::<f64>::zeros(q, 2);
    assert!(matches!(
        OnlineEstimator::new(dict.clone(), &wrong, &d, &[]),
        Err(KoopError::Shape(_))
    ));
    assert!(matches!(
        OnlineEstimator::new(dict.clone(), &f, &d, &[wrong]),
        Err(KoopError::Shape(_))
    ));
    let mut nan = d.clone();
    nan[(0, 0)] = f64::NAN;
    assert!(matches!(
        OnlineEstimator::new(dict, &f, &nan, &[]),
        Err(KoopError::NonFinite(_))
    ));
}

// ---------------------------------------------------------------------------------------------
// 10. bad input
// ---------------------------------------------------------------------------------------------

#[test]
fn bad_input_gives_the_right_error() {
    fn tr<'a>(x: &'a [f64], u: &'a [f64], len: usize) -> Trajectory<'a> {
        Trajectory { x, u, len }
    }
    let xs: &[f64] = &[0.1, 0.2, 0.3, 0.4, 0.5, 0.6];
    let us: &[f64] = &[0.0, 1.0, 2.0];
    // Mismatched lengths.
    assert!(matches!(
        Data::new(2, 1, vec![tr(xs, &us[..2], 3)]),
        Err(KoopError::Shape(_))
    ));
    assert!(matches!(
        Data::new(2, 1, vec![tr(&xs[..5], us, 3)]),
        Err(KoopError::Shape(_))
    ));
    assert!(matches!(
        Data::new(0, 1, vec![tr(&[], us, 3)]),
        Err(KoopError::Shape(_))
    ));
    // NaN / infinity.
    let xn: &[f64] = &[0.1, f64::NAN, 0.3, 0.4, 0.5, 0.6];
    let ui: &[f64] = &[0.0, f64::INFINITY, 2.0];
    assert!(matches!(
        Data::new(2, 1, vec![tr(xn, us, 3)]),
        Err(KoopError::NonFinite(_))
    ));
    assert!(matches!(
        Data::new(2, 1, vec![tr(xs, ui, 3)]),
        Err(KoopError::NonFinite(_))
    ));
    // No pairs.
    assert!(matches!(
        Data::new(2, 1, vec![]),
        Err(KoopError::NotEnoughData(_))
    ));
    assert!(matches!(
        Data::new(2, 1, vec![tr(&xs[..2], &us[..1], 1), tr(&[], &[], 0)]),
        Err(KoopError::NotEnoughData(_))
    ));
    // Accepted: empty and single-snapshot trajectories next to a real one, and nu = 0.
    let ok = Data::new(
        2,
        1,
        vec![tr(&[], &[], 0), tr(xs, us, 3), tr(&xs[..2], &us[..1], 1)],
    )
    .unwrap();
    assert_eq!(ok.n_pairs(), 2);
    let auto = Data::new(2, 0, vec![tr(xs, &[], 3)]).unwrap();
    assert_eq!(auto.nz(), 2);
    assert!(fit(&poly(2, 1), &auto, PINV).is_ok());

    // Regularization validation.
    for bad in [
        Regularization::Pinv { rcond: -1e-3 },
        Regularization::Pinv { rcond: 1.0 },
        Regularization::Pinv { rcond: f64::NAN },
        Regularization::Tikhonov { alpha: 0.0 },
        Regularization::Tikhonov { alpha: -1.0 },
        Regularization::Tikhonov {
            alpha: f64::INFINITY,
        },
    ] {
        assert!(
            matches!(bad.validate(), Err(KoopError::InvalidArgument(_))),
            "{bad:?}"
        );
        assert!(
            matches!(
                fit(&poly(3, 2), &ok, bad),
                Err(KoopError::InvalidArgument(_))
            ),
            "{bad:?}"
        );
    }
    assert!(Regularization::Pinv { rcond: 0.0 }.validate().is_ok());
    assert!(Regularization::Tikhonov { alpha: 1e-8 }.validate().is_ok());

    // Dictionary dimension mismatch.
    assert!(matches!(
        fit(&poly(4, 2), &ok, PINV),
        Err(KoopError::Shape(_))
    ));
    assert!(matches!(
        fit(&poly(2, 2), &ok, PINV),
        Err(KoopError::Shape(_))
    ));

    // Sensitivity arguments.
    let mut rng = Lcg(18);
    let trajs = vec![vdp_traj(30, &mut rng), vdp_traj(20, &mut rng)];
    let data = data_of(2, 1, &trajs);
    let dict = poly(3, 2);
    let f = fit(&dict, &data, PINV).unwrap();
    let dx = random_dx(&trajs, 2, &mut rng);
    assert!(matches!(
        delta_koopman(&dict, &data, &f, &refs(&dx[..1])),
        Err(KoopError::Shape(_))
    ));
    let short = [dx[0].as_slice(), &dx[1][..10]];
    assert!(matches!(
        delta_koopman(&dict, &data, &f, &short),
        Err(KoopError::Shape(_))
    ));
    let mut dxn = dx.clone();
    dxn[1][3] = f64::NAN;
    assert!(matches!(
        delta_koopman(&dict, &data, &f, &refs(&dxn)),
        Err(KoopError::NonFinite(_))
    ));
    assert!(matches!(
        delta_koopman(&poly(4, 2), &data, &f, &refs(&dx)),
        Err(KoopError::Shape(_))
    ));
    // Noise needs nx (states) or nx + nu (states and inputs) entries.
    let wrong_nx = NoiseModel::Gaussian {
        mean: vec![0.0; 7],
        std: vec![0.1; 7],
    };
    assert!(matches!(
        noise_mean_delta_koopman(&dict, &data, &f, &wrong_nx, Order::First),
        Err(KoopError::Shape(_))
    ));
    assert!(matches!(
        noise_ensemble(&dict, &data, &f, &wrong_nx, 2, 0),
        Err(KoopError::Shape(_))
    ));
    let neg = NoiseModel::Gaussian {
        mean: vec![0.0; 2],
        std: vec![0.1, -0.1],
    };
    assert!(matches!(
        noise_ensemble(&dict, &data, &f, &neg, 2, 0),
        Err(KoopError::InvalidArgument(_))
    ));
    let inv = NoiseModel::Uniform {
        low: vec![0.0, 1.0],
        high: vec![1.0, 0.0],
    };
    assert!(matches!(
        noise_mean_delta_koopman(&dict, &data, &f, &inv, Order::Second),
        Err(KoopError::InvalidArgument(_))
    ));
    // EdmdFit::from_gram shape and finiteness.
    let g = Mat::<f64>::identity(3, 3);
    assert!(matches!(
        EdmdFit::from_gram(g.clone(), Mat::zeros(3, 2), 5, PINV),
        Err(KoopError::Shape(_))
    ));
    let mut gn = g.clone();
    gn[(1, 1)] = f64::NAN;
    assert!(matches!(
        EdmdFit::from_gram(gn, Mat::zeros(3, 3), 5, PINV),
        Err(KoopError::NonFinite(_))
    ));
}
