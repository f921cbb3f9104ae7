"""Straightforward vectorized numpy implementations of what koopfast computes in Rust, used by
``benches/bench_python.py`` as the baseline (and as an independent check of the numbers).

Conventions follow method.md: snapshots are rows of ``X`` (T, nx) and ``U`` (T, nu),
``z = [x, u]``; the dictionary is all monomials of ``z`` up to ``degree`` in koopfast's order
(by degree, then ``itertools.combinations_with_replacement``); ``PsiX``/``PsiY`` stack the
features of ``z_m``/``z_m+1`` over the pairs of every trajectory; ``G = PsiX^T PsiX / M``,
``A = PsiX^T PsiY / M``, ``K = pinv(G) A``. Features are kept as (Q, T) arrays (one contiguous
row per feature), so every product below is a BLAS matmul.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations_with_replacement

import numpy as np


# -- dictionary ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class PolynomialTables:
    """Index tables of the polynomial dictionary on ``nz`` coordinates up to ``degree``.

    Attributes
    ----------
    exponents : (Q, nz) int, exponent vector of every feature.
    parent, var : (Q,) int, ``psi_k = psi_parent[k] * z_var[k]`` for ``k > nz`` (the recurrence).
    lower : (Q, nz) int, index of the monomial with exponent ``e_k - e_i`` (-1 if ``e_ki = 0``).
    """

    exponents: np.ndarray
    parent: np.ndarray
    var: np.ndarray
    lower: np.ndarray

    @property
    def n_features(self) -> int:
        return self.exponents.shape[0]

    @property
    def selection(self) -> np.ndarray:
        """The columns of ``B``: features ``1 .. nz``."""
        return np.arange(1, self.exponents.shape[1] + 1)


def polynomial_tables(nz: int, degree: int) -> PolynomialTables:
    """Tables of all monomials of ``nz`` variables up to ``degree``, in koopfast's order."""
    tuples = [t for d in range(degree + 1) for t in combinations_with_replacement(range(nz), d)]
    exps = np.zeros((len(tuples), nz), dtype=np.int64)
    for k, t in enumerate(tuples):
        for i in t:
            exps[k, i] += 1
    index = {tuple(e): k for k, e in enumerate(exps.tolist())}
    parent = np.zeros(len(tuples), dtype=np.int64)
    var = np.zeros(len(tuples), dtype=np.int64)
    lower = -np.ones((len(tuples), nz), dtype=np.int64)
    for k, t in enumerate(tuples):
        if t:
            var[k] = t[-1]
            parent[k] = index[tuple(np.bincount(t[:-1], minlength=nz))] if len(t) > 1 else 0
        for i in range(nz):
            if exps[k, i] > 0:
                e = exps[k].copy()
                e[i] -= 1
                lower[k, i] = index[tuple(e)]
    return PolynomialTables(exps, parent, var, lower)


def features(tab: PolynomialTables, Z: np.ndarray) -> np.ndarray:
    """``Psi`` as a (Q, T) array for ``Z`` (T, nz), by vectorized products (one per monomial)."""
    q, nz = tab.exponents.shape
    P = np.empty((q, Z.shape[0]))
    P[0] = 1.0
    P[1 : nz + 1] = Z.T
    for k in range(nz + 1, q):
        np.multiply(P[tab.parent[k]], Z[:, tab.var[k]], out=P[k])
    return P


def jacobian(tab: PolynomialTables, P: np.ndarray, cols: int) -> np.ndarray:
    """``J[i, q, t] = d psi_q / d z_i`` at every snapshot for the first ``cols`` coordinates:
    (cols, Q, T)."""
    J = np.zeros((cols,) + P.shape)
    for i in range(cols):
        rows = np.nonzero(tab.lower[:, i] >= 0)[0]
        J[i, rows] = tab.exponents[rows, i, None] * P[tab.lower[rows, i]]
    return J


def second_term(tab: PolynomialTables, P: np.ndarray, S: np.ndarray) -> np.ndarray:
    """``1/2 sum_ij S_ij d2 psi / dz_i dz_j`` (Q, T) over the nx x nx covariance ``S``."""
    nx = S.shape[0]
    out = np.zeros_like(P)
    for i in range(nx):
        for j in range(nx):
            if S[i, j] == 0.0:
                continue
            for k in np.nonzero(tab.lower[:, i] >= 0)[0]:
                li = tab.lower[k, i]
                if tab.lower[li, j] >= 0:
                    c = tab.exponents[k, i] * tab.exponents[li, j]
                    out[k] += (0.5 * S[i, j] * c) * P[tab.lower[li, j]]
    return out


def psi_point(tab: PolynomialTables, z: np.ndarray) -> np.ndarray:
    """``Psi(z)`` (Q,) for one point ``z`` (nz,): ``prod_i z_i ** e_qi``, one vectorized op."""
    return np.prod(z**tab.exponents, axis=1)


# -- fit ----------------------------------------------------------------------------------------
@dataclass
class Fit:
    """``K`` (Q, Q), ``G``, ``A``, ``H = pinv(G)``, ``M`` and the per-trajectory features."""

    K: np.ndarray
    G: np.ndarray
    A: np.ndarray
    H: np.ndarray
    M: int
    P: list[np.ndarray]


def _stack(xs, us) -> list[np.ndarray]:
    return [np.hstack([x, u]) for x, u in zip(xs, us, strict=True)]


def fit(
    tab: PolynomialTables, xs: list[np.ndarray], us: list[np.ndarray], rcond: float = 1e-12
) -> Fit:
    """EDMDc: ``G`` and ``A`` by BLAS matmul over every trajectory's pairs, ``K = pinv(G) A``."""
    P = [features(tab, z) for z in _stack(xs, us)]
    M = sum(p.shape[1] - 1 for p in P)
    G = sum(p[:, :-1] @ p[:, :-1].T for p in P) / M
    A = sum(p[:, :-1] @ p[:, 1:].T for p in P) / M
    G = 0.5 * (G + G.T)
    H = np.linalg.pinv(G, rcond=rcond, hermitian=True)
    return Fit(H @ A, G, A, H, M, P)


# -- sensitivity --------------------------------------------------------------------------------
def pinv_derivative(G: np.ndarray, H: np.ndarray, dG: np.ndarray) -> np.ndarray:
    """Golub-Pereyra: ``-H dG H + H H^T dG^T (I - G H) + (I - H G) dG^T H^T H``."""
    eye = np.eye(G.shape[0])
    return -H @ dG @ H + H @ H.T @ dG.T @ (eye - G @ H) + (eye - H @ G) @ dG.T @ H.T @ H


def delta_koopman_from_gram(f: Fit, dG: np.ndarray, dA: np.ndarray) -> np.ndarray:
    """``dK = d(pinv G)[dG] A + pinv(G) dA``."""
    return pinv_derivative(f.G, f.H, dG) @ f.A + f.H @ dA


def noise_mean_delta_koopman(
    tab: PolynomialTables, f: Fit, nx: int, mu: np.ndarray, S: np.ndarray, order: int = 2
) -> np.ndarray:
    """Expected ``dK`` (Q, Q) under noise of mean ``mu`` (nx,) and covariance ``S`` (nx, nx) per
    snapshot (method.md, "What the first-order term misses"), evaluated on the training data."""
    w, V = np.linalg.eigh(S)
    C = V * np.sqrt(np.clip(w, 0.0, None))  # C C^T = S
    dG = np.zeros_like(f.G)
    dA = np.zeros_like(f.A)
    for P in f.P:
        J = jacobian(tab, P, nx)
        E = np.tensordot(mu, J, axes=(0, 0))  # E[dPsi] = J mu   (Q, T)
        if order == 2:
            E += second_term(tab, P, S)
            L = np.tensordot(C, J[:, :, :-1], axes=(0, 0))  # (nx, Q, M_k): J_m C per column
            dG += sum(lk @ lk.T for lk in L)
        dG += E[:, :-1] @ P[:, :-1].T + P[:, :-1] @ E[:, :-1].T
        dA += E[:, :-1] @ P[:, 1:].T + P[:, :-1] @ E[:, 1:].T
    return delta_koopman_from_gram(f, dG / f.M, dA / f.M)


def noise_ensemble(tab: PolynomialTables, f: Fit, nx: int, draws: list[np.ndarray]) -> np.ndarray:
    """First-order responses ``D_s = dK_s B`` (S, Q, nz) to zero-mean draws ``draws[k]``
    (S, T_k, nx) on every trajectory: per draw, ``dPsi = J dx``, ``dG``, ``dA``, the pinv
    derivative, ``dK_s``."""
    sel = tab.selection
    J = [jacobian(tab, P, nx) for P in f.P]
    n_samples = draws[0].shape[0]
    out = np.empty((n_samples, f.K.shape[0], len(sel)))
    for s in range(n_samples):
        dG = np.zeros_like(f.G)
        dA = np.zeros_like(f.A)
        for P, Jk, dx in zip(f.P, J, draws, strict=True):
            dP = np.einsum("iqt,ti->qt", Jk, dx[s], optimize=True)
            dG += dP[:, :-1] @ P[:, :-1].T + P[:, :-1] @ dP[:, :-1].T
            dA += dP[:, :-1] @ P[:, 1:].T + P[:, :-1] @ dP[:, 1:].T
        out[s] = delta_koopman_from_gram(f, dG / f.M, dA / f.M)[:, sel]
    return out


def uniform_draws(
    rng: np.random.Generator, low, high, n_samples: int, lengths: list[int]
) -> list[np.ndarray]:
    """Zero-mean uniform draws ``U[low, high] - (low + high) / 2``: (S, T_k, nx) per trajectory."""
    low, high = np.asarray(low, float), np.asarray(high, float)
    mu = 0.5 * (low + high)
    return [rng.uniform(low, high, size=(n_samples, t, low.size)) - mu for t in lengths]


# koopfast's counter-based SplitMix64 stream (rust/core/src/noise.rs), reproduced to feed the
# numpy ensemble the very draws the Rust one uses (for the agreement check only).
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_KEY = np.uint64(0xD1B54A32D192ED03)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


def _mix(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def koopfast_uniform_draws(
    seed: int, low, high, n_samples: int, lengths: list[int], block: int = 512
) -> list[np.ndarray]:
    """The centered uniform draws of ``koopfast``'s Rust ``noise_ensemble`` for ``seed``: one
    stream per (sample, trajectory, aligned block of ``block`` rows), consumed row by row, one
    ``uniform()`` per state (rust/core/src/noise.rs, ``row_block_stream``)."""
    low, high = np.asarray(low, float), np.asarray(high, float)
    mu = 0.5 * (low + high)
    nx = low.size
    out = []
    with np.errstate(over="ignore"):
        for k, t in enumerate(lengths):
            n_blocks = -(-t // block)
            d = np.empty((n_samples, n_blocks * block, nx))
            blocks = np.arange(n_blocks, dtype=np.uint64)
            for s in range(n_samples):
                st = np.full(n_blocks, np.uint64(seed) ^ _GOLDEN, dtype=np.uint64)
                for key in (
                    np.full(n_blocks, s, np.uint64),
                    np.full(n_blocks, k, np.uint64),
                    blocks,
                ):
                    st = (st ^ (key * _KEY)) + _GOLDEN
                # Counter-based: the n-th output of a stream is mix(state + n * GOLDEN).
                steps = np.arange(1, block * nx + 1, dtype=np.uint64) * _GOLDEN
                u = (_mix(st[:, None] + steps[None, :]) >> np.uint64(11)).astype(np.float64)
                u = u.reshape(n_blocks * block, nx) * (1.0 / (1 << 53))
                d[s] = low + (high - low) * u - mu
            out.append(d[:, :t])
    return out


# -- online step --------------------------------------------------------------------------------
def online_coefficients(F: np.ndarray, D: np.ndarray, ensemble: np.ndarray) -> np.ndarray:
    """``[F | D | D_1 .. D_S]`` (Q, (2 + S) nz)."""
    return np.hstack([F, D, *ensemble])


def online_step(
    tab: PolynomialTables, coef: np.ndarray, x: np.ndarray, u: np.ndarray, n_samples: int
):
    """One step at ``z = [x, u]``: ``psi(z)``, then ``psi @ [F | D | D_s..]``; returns the state
    prediction, the estimated error and the ensemble standard deviation (root mean square of
    ``psi D_s``), (nx,) each."""
    nx, nz = x.size, x.size + u.size
    out = psi_point(tab, np.concatenate([x, u])) @ coef
    ens = out[2 * nz :].reshape(n_samples, nz)[:, :nx]
    return out[:nx], out[nz : nz + nx], np.sqrt(np.mean(ens * ens, axis=0))


def paper_step(
    tab: PolynomialTables,
    z: np.ndarray,
    dK: np.ndarray,
    lam: np.ndarray,
    Xi: np.ndarray,
    W: np.ndarray,
    c_lambda: np.ndarray,
    c_xi: np.ndarray,
    c_w_B: np.ndarray,
    cols: np.ndarray,
) -> np.ndarray:
    """The paper's per-element prediction error for one step (eqs. first_term / pred_error):
    ``sum_ab dK_ab sum_q [(c_w^ab_q B) lambda_q (Psi xi_q) + (w_q* B) c_lambda^ab_q (Psi xi_q)
    + (w_q* B) lambda_q (Psi c_xi^ab_q)]`` for the outputs ``cols`` of ``B``.

    ``c_lambda`` (Q, Q, Q) and ``c_xi`` (Q, Q, Q, Q) are indexed [q, a, b(, r)]; ``c_w_B`` is the
    pretrained ``c_w[..., cols]`` (Q, Q, Q, len(cols)). Cost ``O(Q^4)`` per step.
    """
    psi = psi_point(tab, z)
    phi = psi @ Xi
    V = W[:, cols]
    t1 = np.einsum("qabk,ab->qk", c_w_B, dK)
    t2 = np.einsum("qab,ab->q", c_lambda, dK)
    t3 = np.einsum("qab,ab->q", c_xi @ psi.astype(complex), dK)
    e = (lam * phi) @ t1 + (t2 * phi) @ V + (lam * t3) @ V
    return e.real


# -- deconvolved fit (method.md, last section), polynomial dictionary, uniform noise ------------
def uniform_raw_moments(low: float, high: float, n: int) -> np.ndarray:
    """``E[e^k]``, ``k = 0 .. n``, for ``e ~ U[low, high]``:
    ``sum_j low^j high^(k-j) / (k + 1)``."""
    mu = np.empty(n + 1)
    for k in range(n + 1):
        mu[k] = sum(low**j * high ** (k - j) for j in range(k + 1)) / (k + 1)
    return mu


def _power_estimators(w: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """``t_a(w)`` (n + 1, T) with ``E[t_a(x + e)] = x^a``: ``t_a = w^a - sum_{j<a} C(a, j)
    mu_{a-j} t_j``."""
    from math import comb

    n = mu.size - 1
    t = np.empty((n + 1, w.size))
    t[0] = 1.0
    wp = np.ones_like(w)
    for a in range(1, n + 1):
        wp = wp * w
        t[a] = wp - sum(comb(a, j) * mu[a - j] * t[j] for j in range(a))
    return t


def deconvolved_fit(
    tab: PolynomialTables,
    xs: list[np.ndarray],
    us: list[np.ndarray],
    low,
    high,
    rcond: float = 1e-12,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``K_dec``, ``G_dec``, ``A_dec`` for the polynomial dictionary with uniform noise on the
    states (inputs exact): per coordinate the power estimators up to twice the degree, the mean
    of the estimator of every product monomial (exponents add) for ``G_dec``, and
    ``Psi~X^T Psi~Y / M`` for ``A_dec``; ``K_dec = pinv(G_dec+) A_dec``."""
    nx = np.asarray(low).size
    nz = tab.exponents.shape[1]
    deg = int(tab.exponents.sum(axis=1).max())
    # The product monomials of G: all exponent vectors e_i + e_j, deduplicated.
    pair = tab.exponents[:, None, :] + tab.exponents[None, :, :]
    prods, where = np.unique(pair.reshape(-1, nz), axis=0, return_inverse=True)
    q = tab.n_features
    g_sum = np.zeros(len(prods))
    a_sum = np.zeros((q, q))
    m_total = 0
    for z in _stack(xs, us):
        t = [
            _power_estimators(z[:, i], uniform_raw_moments(low[i], high[i], 2 * deg))
            if i < nx
            else np.vstack([z[:, i] ** p for p in range(2 * deg + 1)])
            for i in range(nz)
        ]
        # Estimator of a monomial: product over coordinates of the power estimators.
        est_g = np.ones((len(prods), z.shape[0] - 1))
        for i in range(nz):
            est_g *= t[i][prods[:, i], :-1]
        g_sum += est_g.sum(axis=1)
        est_f = np.ones((q, z.shape[0]))
        for i in range(nz):
            est_f *= t[i][tab.exponents[:, i]]
        a_sum += est_f[:, :-1] @ est_f[:, 1:].T
        m_total += z.shape[0] - 1
    G = (g_sum / m_total)[where].reshape(q, q)
    A = a_sum / m_total
    s, V = np.linalg.eigh(0.5 * (G + G.T))
    keep = (s > rcond * max(s.max(), 0.0)) & (s > 0)
    K = (V[:, keep] / s[keep]) @ V[:, keep].T @ A
    return K, G, A
