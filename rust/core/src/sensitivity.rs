//! First-order sensitivity of `G`, `A` and `K` to perturbations of the training states, its
//! second-order noise mean, and an ensemble of first-order responses to noise draws.
//!
//! Every routine is one streaming pass over the snapshot pairs (`O(M Q^2)`), with no Q x Q
//! matrix per snapshot; `x_m` enters both row m of `PsiX` and row m-1 of `PsiY`.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};

use crate::data::{Data, Span};
use crate::edmd::{add_stacked_at_b, check_features, select_columns, EdmdFit, Scratch};
use crate::error::{KoopError, Result};
use crate::features::FeatureMap;
use crate::guard;
use crate::linalg::GramInverse;
use crate::noise::{psd_sqrt, row_span_stream, NoiseModel};
use crate::schedule::{map_tasks, tasks_in_flight, try_map_tasks};

/// `dG` and `dA` (both normalized by `M`).
#[derive(Clone, Debug)]
pub struct DeltaGram {
    pub dg: Mat<f64>,
    pub da: Mat<f64>,
    /// `dPsiX^T dPsiX / M`: with it `G + dG + dPP` is the (PSD) Gram matrix of the perturbed
    /// features to first order in `dPsi`, whose rank is the one to compare with `G`'s.
    pub dpp: Mat<f64>,
}

/// `dK` with what a user needs to trust it.
#[derive(Clone, Debug)]
pub struct DeltaKoopman {
    pub dk: Mat<f64>,
    pub dg: Mat<f64>,
    pub da: Mat<f64>,
    /// Rank of the perturbed features' Gram matrix `G + dG + dPsiX^T dPsiX / M` under the fit's
    /// truncation rule; differs from the fit's rank when the perturbation changes the numerical
    /// rank (the first-order formula then does not hold).
    pub perturbed_rank: usize,
}

/// Which noise-mean estimate of `dK`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Order {
    /// `E[dPsi] = J mu` (the paper's practical form).
    First,
    /// Adds `1/2 S : d2Psi` to `E[dPsi]` and `sum_m J_m S J_m^T` to `E[dG]` (method.md).
    Second,
}

/// Bytes of one task accumulator of [`delta_gram_pass`] (`dG`, `dA`, `dPP`, the feature scratch,
/// `dPsi`, the `J C` rows and the stacked GEMM operands), and of its whole pass.
fn delta_gram_bytes(data: &Data, q: usize, nx: usize, hess: bool) -> (usize, usize) {
    let (nz, bp) = (data.nz(), crate::data::SPAN_PAIRS);
    let task = guard::total(&[
        guard::f64_bytes(&[3, q, q]),
        Scratch::bytes(nz, q, true, hess),
        guard::f64_bytes(&[bp + 1, q]),
        guard::f64_bytes(&[bp, nx, q]),
        guard::f64_bytes(&[2, bp, nx + 1, q]),
    ]);
    let n = tasks_in_flight(data, task);
    (
        task,
        guard::total(&[task.saturating_mul(n), guard::f64_bytes(&[4, q, q])]),
    )
}

/// The streaming pass shared by every `dG`, `dA` estimate: `dpsi(span, row, jac_row, hess_row, out)`
/// gives `dPsi` of one row; `jsj_root` (`C` with `C C^T = S`) adds `sum_m J_m S J_m^T` to `dG`.
fn delta_gram_pass<F>(
    fm: &dyn FeatureMap,
    data: &Data,
    need_hess: bool,
    jsj_root: Option<&Mat<f64>>,
    dpsi: F,
) -> Result<DeltaGram>
where
    F: Fn(&Span, usize, &[f64], &[f64], &mut [f64]) + Sync,
{
    check_features(fm, data)?;
    // Noisy coordinates (the leading states, or all of z): the size of the noise covariance.
    let (q, nz, nx) = (
        fm.n_features(),
        data.nz(),
        jsj_root.map_or(0, |c| c.nrows()),
    );
    let (task_bytes, pass_bytes) = delta_gram_bytes(data, q, nx, need_hess);
    guard::check(
        "the dG, dA pass",
        pass_bytes,
        &format!("Q = {q}, nz = {nz}"),
        "per-task Q x Q sums and feature derivatives of the tasks in flight",
    )?;
    struct Acc {
        dg: Mat<f64>,
        da: Mat<f64>,
        dpp: Mat<f64>,
        s: Scratch,
        dp: Vec<f64>,
        l: Vec<f64>,
        bl: Vec<f64>,
        br: Vec<f64>,
    }
    let init = || Acc {
        dg: Mat::zeros(q, q),
        da: Mat::zeros(q, q),
        dpp: Mat::zeros(q, q),
        s: Scratch::new(nz, q, true, need_hess),
        dp: vec![0.0; (crate::data::SPAN_PAIRS + 1) * q],
        l: vec![0.0; crate::data::SPAN_PAIRS * nx * q],
        bl: Vec::new(),
        br: Vec::new(),
    };
    let total = map_tasks(
        data,
        task_bytes,
        init,
        |acc, b| {
            acc.s.eval(fm, data, b, true, need_hess);
            let rows = b.pairs + 1;
            let (wj, wh) = (q * nz, q * nz * nz);
            for r in 0..rows {
                let h = if need_hess {
                    &acc.s.hess[r * wh..(r + 1) * wh]
                } else {
                    &[][..]
                };
                dpsi(
                    b,
                    r,
                    &acc.s.jac[r * wj..(r + 1) * wj],
                    h,
                    &mut acc.dp[r * q..(r + 1) * q],
                );
            }
            let p = b.pairs;
            let (psi, dp) = (&acc.s.psi[..], &acc.dp[..]);
            // M dA = dPsiX^T PsiY + PsiX^T dPsiY.
            add_stacked_at_b(
                &mut acc.da,
                &[(dp, &psi[q..], p), (psi, &dp[q..], p)],
                q,
                q,
                &mut acc.bl,
                &mut acc.br,
            );
            if let Some(c) = jsj_root {
                // Rows (m, k) of L hold column k of J_m[:, :nx] C; sum_m J_m S J_m^T = L^T L.
                for r in 0..p {
                    let j = &acc.s.jac[r * wj..(r + 1) * wj];
                    for k in 0..nx {
                        let row = &mut acc.l[(r * nx + k) * q..(r * nx + k + 1) * q];
                        for (qq, out) in row.iter_mut().enumerate() {
                            let mut v = 0.0;
                            for i in 0..nx {
                                v += j[qq * nz + i] * c[(i, k)];
                            }
                            *out = v;
                        }
                    }
                }
                // Scaled by 1/sqrt(2): dG is symmetrized (dg + dg^T) at the end.
                for v in acc.l[..p * nx * q].iter_mut() {
                    *v *= std::f64::consts::FRAC_1_SQRT_2;
                }
                let l = &acc.l[..p * nx * q];
                add_stacked_at_b(
                    &mut acc.dg,
                    &[(dp, psi, p), (l, l, p * nx)],
                    q,
                    q,
                    &mut acc.bl,
                    &mut acc.br,
                );
            } else {
                add_stacked_at_b(&mut acc.dg, &[(dp, psi, p)], q, q, &mut acc.bl, &mut acc.br);
            }
            add_stacked_at_b(&mut acc.dpp, &[(dp, dp, p)], q, q, &mut acc.bl, &mut acc.br);
        },
        |a, b| {
            a.dg += &b.dg;
            a.da += &b.da;
            a.dpp += &b.dpp;
        },
    )
    .ok_or_else(|| KoopError::NotEnoughData("no snapshot pair".into()))?;
    let inv = 1.0 / data.n_pairs() as f64;
    let dg = (&total.dg + total.dg.transpose()) * faer::Scale(inv);
    let da = &total.da * faer::Scale(inv);
    let dpp = &total.dpp * faer::Scale(inv);
    Ok(DeltaGram { dg, da, dpp })
}

/// How many leading coordinates of `z` the noise perturbs: the states (`nx`), or all of `z` when
/// the model gives noise on the inputs too (`nz` entries).
fn noisy_coordinates(noise: &NoiseModel, data: &Data) -> Result<usize> {
    let n = noise.nx();
    if n != data.nx && n != data.nz() {
        return Err(KoopError::Shape(format!(
            "the noise model has {n} entries; it needs nx = {} (noise on the states) or nx + nu = {} (states and inputs)",
            data.nx,
            data.nz()
        )));
    }
    noise.validate(n)?;
    Ok(n)
}

/// `dK = d(pinv G)[dG] A + pinv(G) dA`.
pub fn delta_koopman_from_gram(fit: &EdmdFit, d: DeltaGram) -> Result<DeltaKoopman> {
    let q = fit.k.nrows();
    guard::check(
        "dK and the pinv derivative",
        guard::f64_bytes(&[10, q, q]),
        &format!("Q = {q}"),
        "",
    )?;
    let dk = fit.inverse.derivative(d.dg.as_ref())? * &fit.a + fit.inverse.h()? * &d.da;
    if dk.col_iter().any(|c| c.iter().any(|v| !v.is_finite())) {
        return Err(KoopError::NonFinite(
            "dK has NaN or infinite entries (dG or dA overflowed: the perturbation or noise, or the features, are too large)".into(),
        ));
    }
    let perturbed = &fit.g + &d.dg + &d.dpp;
    let perturbed_rank = GramInverse::rank_of(perturbed.as_ref(), fit.inverse.regularization)?;
    Ok(DeltaKoopman {
        dk,
        dg: d.dg,
        da: d.da,
        perturbed_rank,
    })
}

/// First-order `dK` for an explicit perturbation of the training data: `dx[k]` is `len_k x nx`
/// (row-major) for trajectory `k`, the states moving and the inputs exact; or `len_k x nz` to
/// perturb the inputs too (`[dx, du]` rows).
pub fn delta_koopman(
    fm: &dyn FeatureMap,
    data: &Data,
    fit: &EdmdFit,
    dx: &[&[f64]],
) -> Result<DeltaKoopman> {
    if dx.len() != data.trajectories.len() {
        return Err(KoopError::Shape(format!(
            "dX needs one array per trajectory: got {}, the model has {}",
            dx.len(),
            data.trajectories.len()
        )));
    }
    let nz = data.nz();
    let t0 = &data.trajectories[0];
    let nx = if dx[0].len() == t0.len * nz && nz != data.nx {
        nz
    } else {
        data.nx
    };
    for (k, (d, t)) in dx.iter().zip(&data.trajectories).enumerate() {
        if d.len() != t.len * nx {
            return Err(KoopError::Shape(format!(
                "dX of trajectory {k} must be ({}, {nx}) like the first one (states, or states and inputs), got {} values",
                t.len,
                d.len()
            )));
        }
        crate::error::check_finite(&format!("dX of trajectory {k}"), d.iter().copied())?;
    }
    let q = fm.n_features();
    let d = delta_gram_pass(fm, data, false, None, |b, r, jac, _, out| {
        let row = b.start + r;
        let x = &dx[b.trajectory][row * nx..(row + 1) * nx];
        for qq in 0..q {
            let mut v = 0.0;
            for i in 0..nx {
                v += jac[qq * nz + i] * x[i];
            }
            out[qq] = v;
        }
    })?;
    delta_koopman_from_gram(fit, d)
}

/// The expected `dK` under `noise` (per-snapshot mean `mu`, covariance `S`), to first or second
/// order, evaluated on the (noisy) training data.
///
/// For a dictionary closed under differentiation (polynomials, trigonometric, and concatenations
/// of them; [`Dictionary::derivative_operators`]) `E[dPsi_m] = D_E Psi_m` and `J_m C_k = D_k Psi_m`
/// with constant `Q x Q` matrices, so every sum over snapshots is a product with the fit's `G` or
/// `A` (`M E[dG] = D_E (M G) + (M G) D_E^T + sum_k D_k (M G) D_k^T`, ...): order 2 needs no pass
/// over the data. Other dictionaries, and order 1, take one streaming pass. `fit` must be the fit
/// of `data`.
///
/// [`Dictionary::derivative_operators`]: crate::dictionary::Dictionary::derivative_operators
pub fn noise_mean_delta_koopman(
    fm: &dyn FeatureMap,
    data: &Data,
    fit: &EdmdFit,
    noise: &NoiseModel,
    order: Order,
) -> Result<DeltaKoopman> {
    noise_mean_impl(fm, data, fit, noise, order)
}

fn noise_mean_impl(
    fm: &dyn FeatureMap,
    data: &Data,
    fit: &EdmdFit,
    noise: &NoiseModel,
    order: Order,
) -> Result<DeltaKoopman> {
    let nx = noisy_coordinates(noise, data)?;
    if order == Order::Second && !fm.has_hessian() {
        return Err(KoopError::InvalidArgument(
            "order=2 needs second derivatives of the dictionary, which this user dictionary does not give".into(),
        ));
    }
    check_features(fm, data)?;
    let (mu, s) = (noise.mean(), noise.covariance());
    let nz = data.nz();
    let q = fm.n_features();
    let second = order == Order::Second;
    // Order 1 keeps the streaming pass: it then equals `delta_koopman` of the constant shift
    // `mu` to the last bit (the same arithmetic), which rounding-level differences in `dG`,
    // amplified by cond(G)^2 in `dK`, would break.
    let closed = if second {
        fm.dictionary()
            .and_then(crate::dictionary::Dictionary::derivative_operators)
    } else {
        None
    };
    if let Some(ops) = closed {
        if fit.n_pairs != data.n_pairs() || fit.g.nrows() != q {
            return Err(KoopError::InvalidArgument(format!(
                "the fit ({} pairs, Q = {}) is not the fit of these data ({} pairs, Q = {q})",
                fit.n_pairs,
                fit.g.nrows(),
                data.n_pairs()
            )));
        }
        let d = closed_noise_mean_gram(&ops, fit, &mu, second.then_some(&s))?;
        return delta_koopman_from_gram(fit, d);
    }
    let root = if second { Some(psd_sqrt(&s)?) } else { None };
    let d = delta_gram_pass(fm, data, second, root.as_ref(), |_, _, jac, hess, out| {
        for qq in 0..q {
            let mut v = 0.0;
            for i in 0..nx {
                v += jac[qq * nz + i] * mu[i];
            }
            if second {
                let h = &hess[qq * nz * nz..(qq + 1) * nz * nz];
                let mut t = 0.0;
                for i in 0..nx {
                    for j in 0..nx {
                        t += s[(i, j)] * h[i * nz + j];
                    }
                }
                v += 0.5 * t;
            }
            out[qq] = v;
        }
    })?;
    delta_koopman_from_gram(fit, d)
}

/// The noise-mean `dG`, `dA` from derivative operators and the fit's `G`, `A` (see
/// [`noise_mean_delta_koopman`]); `s = None` for first order.
fn closed_noise_mean_gram(
    ops: &crate::dictionary::DerivativeOperators,
    fit: &EdmdFit,
    mu: &[f64],
    s: Option<&Mat<f64>>,
) -> Result<DeltaGram> {
    let q = fit.g.nrows();
    let n = mu.len();
    let (g, a) = (fit.g.as_ref(), fit.a.as_ref());
    let s_flat: Vec<f64> = match s {
        Some(s) => (0..n * n).map(|k| s[(k / n, k % n)]).collect(),
        None => Vec::new(),
    };
    let de = ops.combine(q, mu, &s_flat);
    let deg = &de * g;
    let mut dg = &deg + deg.transpose();
    let dea = &de * a;
    let da = &dea + a * de.transpose();
    if let Some(s) = s {
        // sum_m J_m S J_m^T = sum_k D_k (M G) D_k^T, D_k = sum_i C_ik D_i, C C^T = S.
        let c = psd_sqrt(s)?;
        for k in 0..n {
            let ck: Vec<f64> = (0..n).map(|i| c[(i, k)]).collect();
            let dk = ops.combine(q, &ck, &[]);
            dg += &dk * g * dk.transpose();
        }
    }
    let dpp = &deg * de.transpose();
    Ok(DeltaGram { dg, da, dpp })
}

/// First-order responses `D_s = dK_s B` (Q x nz each) to `n_samples` zero-mean noise draws
/// (draws of `noise` minus its mean), in one pass, without forming any `dK_s`.
///
/// With `F = K B` and residuals `r_m = z_m+1 - Psi_m F`,
/// `M (dA_s B - dG_s F) = sum_m dPsi_m r_m^T + Psi_m (dz_m+1 - F^T dPsi_m)^T`, which is linear in the
/// draws: each span contributes `T += DX Phi` with `Phi` (rows nx x Q nz) fixed and `DX`
/// (S x rows nx) the draws, one GEMM per span, `O(M nx Q nz S)` in all. A rank-deficient `G` adds
/// the null-space terms `H H dG P + N dG R` (`P = N A B`, `R = H F`).
pub fn noise_ensemble(
    fm: &dyn FeatureMap,
    data: &Data,
    fit: &EdmdFit,
    noise: &NoiseModel,
    n_samples: usize,
    seed: u64,
) -> Result<Vec<Mat<f64>>> {
    check_features(fm, data)?;
    let (nx, nz, q) = (noisy_coordinates(noise, data)?, data.nz(), fm.n_features());
    if n_samples == 0 {
        return Ok(Vec::new());
    }
    let task_bytes = ensemble_task_bytes(data, fit, q, nx, n_samples);
    let in_flight = tasks_in_flight(data, task_bytes);
    guard::check(
        "the noise ensemble",
        guard::total(&[
            task_bytes.saturating_mul(in_flight),
            // The S members D_s (Q x nz), and one member's transients (Q x 3 nz, and H H).
            guard::f64_bytes(&[n_samples, q, nz]),
            guard::f64_bytes(&[3, q, q.max(3 * nz)]),
        ]),
        &format!("n_samples = {n_samples}, Q = {q}"),
        &format!(
            "nz = {nz}; tasks in flight: {in_flight}, each with S x Q (3 nz) sums and \
             (513 nx) x Q (3 nz) coefficients, then S results of Q x nz"
        ),
    )?;
    let mu = noise.mean();
    let sel = fm.selection();
    let h = fit.inverse.h()?.as_ref();
    let f = select_columns(fit.k.as_ref(), &sel);
    // Extra right factors of dG for the null-space terms (empty when G is inverted in full).
    let vx: Option<Mat<f64>> = fit.inverse.null_projector()?.map(|n| {
        let p = n * select_columns(fit.a.as_ref(), &sel);
        let r = h * &f;
        let mut v = Mat::zeros(q, 2 * nz);
        v.as_mut().subcols_mut(0, nz).copy_from(&p);
        v.as_mut().subcols_mut(nz, nz).copy_from(&r);
        v
    });
    let nvx = vx.as_ref().map_or(0, |v| v.ncols());
    let width = nz + nvx;
    let ncol = q * width;
    let bp = crate::data::SPAN_PAIRS;
    struct Acc {
        t: Mat<f64>,
        s: Scratch,
        phi: Vec<f64>,
        dx: Vec<f64>,
        resid: Vec<f64>,
        g: Vec<f64>,
        pv: Vec<f64>,
        jv: Vec<f64>,
    }
    let what = "a task's ensemble sums";
    let init = || -> Result<Acc> {
        Ok(Acc {
            t: guard::try_zeros(n_samples, ncol, what)?,
            s: Scratch::try_new(nz, q, true, false)?,
            phi: guard::try_vec((bp + 1) * nx * ncol, 0.0, what)?,
            dx: guard::try_vec(n_samples * (bp + 1) * nx, 0.0, what)?,
            resid: vec![0.0; nz],
            g: vec![0.0; nz],
            pv: vec![0.0; nvx],
            jv: vec![0.0; nvx],
        })
    };
    let total = try_map_tasks(
        data,
        task_bytes,
        init,
        |acc, b| {
            acc.s.eval(fm, data, b, true, false);
            let (rows, p) = (b.pairs + 1, b.pairs);
            let kdim = rows * nx;
            let (psi, jac, z) = (&acc.s.psi, &acc.s.jac, &acc.s.z);
            let phi = &mut acc.phi[..kdim * ncol];
            phi.fill(0.0);
            let wj = q * nz;
            for k in 0..rows {
                let pk = &psi[k * q..(k + 1) * q];
                let jk = &jac[k * wj..(k + 1) * wj];
                if k < p {
                    // X role of snapshot k in pair k.
                    for c in 0..nz {
                        let mut pred = 0.0;
                        for a in 0..q {
                            pred += pk[a] * f[(a, c)];
                        }
                        acc.resid[c] = z[(k + 1) * nz + c] - pred;
                    }
                    if let Some(v) = &vx {
                        for c in 0..nvx {
                            acc.pv[c] = (0..q).map(|a| pk[a] * v[(a, c)]).sum();
                        }
                    }
                    for i in 0..nx {
                        for c in 0..nz {
                            acc.g[c] = (0..q).map(|a| f[(a, c)] * jk[a * nz + i]).sum();
                        }
                        if let Some(v) = &vx {
                            for c in 0..nvx {
                                acc.jv[c] = (0..q).map(|a| v[(a, c)] * jk[a * nz + i]).sum();
                            }
                        }
                        let row = &mut phi[(k * nx + i) * ncol..(k * nx + i + 1) * ncol];
                        for a in 0..q {
                            let (ja, pa) = (jk[a * nz + i], pk[a]);
                            let cell = &mut row[a * width..(a + 1) * width];
                            for c in 0..nz {
                                cell[c] += ja * acc.resid[c] - pa * acc.g[c];
                            }
                            for c in 0..nvx {
                                cell[nz + c] += ja * acc.pv[c] + pa * acc.jv[c];
                            }
                        }
                    }
                }
                if k >= 1 {
                    // Y role of snapshot k in pair k-1: Psi_k-1 dz_k^T, dz = [dx, 0].
                    let prev = &psi[(k - 1) * q..k * q];
                    for i in 0..nx {
                        let row = &mut phi[(k * nx + i) * ncol..(k * nx + i + 1) * ncol];
                        for a in 0..q {
                            row[a * width + i] += prev[a];
                        }
                    }
                }
            }
            // Draws: rows start .. start + min(p, bp - 1) from this span's stream; a full
            // span's last row is the first row of the next span's stream.
            let rb = b.start / bp;
            let own = rows.min(bp);
            for s in 0..n_samples {
                let d = &mut acc.dx[s * kdim..(s + 1) * kdim];
                let mut st = row_span_stream(seed, s, b.trajectory, rb);
                for k in 0..own {
                    noise.centered_draw(&mut st, &mu, &mut d[k * nx..(k + 1) * nx]);
                }
                if rows > own {
                    let mut st = row_span_stream(seed, s, b.trajectory, rb + 1);
                    noise.centered_draw(&mut st, &mu, &mut d[own * nx..(own + 1) * nx]);
                }
            }
            let dxm = MatRef::from_row_major_slice(&acc.dx[..n_samples * kdim], n_samples, kdim);
            let phim = MatRef::from_row_major_slice(&acc.phi[..kdim * ncol], kdim, ncol);
            matmul(acc.t.as_mut(), Accum::Add, dxm, phim, 1.0, Par::Seq);
        },
        |_| {},
        |a, b| a.t += &b.t,
    )?
    .ok_or_else(|| KoopError::NotEnoughData("no snapshot pair".into()))?;
    let inv = 1.0 / data.n_pairs() as f64;
    let mut out = Vec::with_capacity(n_samples);
    for s in 0..n_samples {
        let ts = Mat::from_fn(q, width, |a, c| total.t[(s, a * width + c)] * inv);
        let mut d = h * ts.as_ref().subcols(0, nz);
        if let Some(n) = fit.inverse.null_projector()? {
            d += h * h * ts.as_ref().subcols(nz, nz) + n * ts.as_ref().subcols(2 * nz, nz);
        }
        if d.col_iter().any(|c| c.iter().any(|v| !v.is_finite())) {
            return Err(KoopError::NonFinite(format!(
                "ensemble member {s} (dK_s B) has NaN or infinite entries (a noise draw or the features are too large)"
            )));
        }
        out.push(d);
    }
    Ok(out)
}

/// Bytes of one task accumulator of [`noise_ensemble`] (an upper bound: the null-space columns
/// counted when `G` is rank-deficient).
fn ensemble_task_bytes(data: &Data, fit: &EdmdFit, q: usize, nx: usize, s: usize) -> usize {
    let (nz, bp) = (data.nz(), crate::data::SPAN_PAIRS);
    let width = if fit.inverse.has_null_space() {
        3 * nz
    } else {
        nz
    };
    guard::total(&[
        guard::f64_bytes(&[s, q, width]),
        Scratch::bytes(nz, q, true, false),
        guard::f64_bytes(&[bp + 1, nx, q, width]),
        guard::f64_bytes(&[s, bp + 1, nx]),
    ])
}
