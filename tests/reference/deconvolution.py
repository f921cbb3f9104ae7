"""Plain-numpy transcription of method.md's deconvolved (corrected-score) EDMDc, written from its
formulas (never calling koopfast), for the test suite to compare the library against.

A feature is described per coordinate as a sum of complex atoms ``coef * x^p * exp(i kappa x) *
exp(-a (x - c)^2)`` and is the product over coordinates of those sums (sines and cosines as two
complex exponentials, so products of features only add exponents). Per coordinate the unbiased
estimators are:

- no bump: the triangular recursion of method.md on the UNCENTERED mixed moments
  ``m_j(kappa) = E[e^j exp(i kappa e)]``:
  ``t_p(w) = (w^p exp(i kappa w) - sum_{l<p} C(p, l) m_{p-l}(kappa) t_l(w)) / m_0(kappa)``;
- a Gaussian bump under Gaussian noise ``N(mean, s^2)`` (``kappa = 0``): with ``v = w - mean``,
  ``r = 1 - 2 a s^2``, ``b = a / r``: ``exp(-b (v - c)^2) / sqrt(r) * T_p(u)`` with
  ``u = (v - c) / r + c`` and ``T_p`` the power recursion under ``N(0, s^2 / r)``;
- noise-free coordinates: the atom itself.

``G_dec[i, j]`` is the mean over the X-role snapshots of the estimator of the product feature
``Psi_i Psi_j``; ``A_dec`` the mean of ``Psi~(w_m)^T Psi~(w_m+1)`` over pairs (never across
trajectories); ``K_dec = pinv(G_dec+) A_dec``, the non-positive eigenvalues of ``G_dec`` dropped.

Noise models are dicts: ``{"kind": "uniform", "low": [...], "high": [...]}``,
``{"kind": "gaussian", "mean": [...], "std": [...]}``, ``{"kind": "laplace", "mean": [...],
"scale": [...]}`` or ``{"kind": "samples", "rows": (S, n)}``,
with ``n = nx`` (states) or ``nx + nu`` (inputs too) entries. Mixed moments come from quadrature
(Gauss-Legendre for uniform, Gauss-Hermite for Gaussian) or the sample mean.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from math import comb

import numpy as np

# (coef, power, kappa, bump) with bump None or (a, center)
Atom = tuple[complex, int, int, "tuple[float, float] | None"]
Feature = list[list[Atom]]  # per coordinate, a sum of atoms

ONE: Atom = (1.0 + 0j, 0, 0, None)


# -- dictionaries as products of per-coordinate sums of atoms ------------------------------------
def _base(nz: int) -> list[Feature]:
    feats = [[[ONE] for _ in range(nz)]]
    for i in range(nz):
        f = [[ONE] for _ in range(nz)]
        f[i] = [(1.0 + 0j, 1, 0, None)]
        feats.append(f)
    return feats


def polynomial_features(nz: int, degree: int) -> list[Feature]:
    """All monomials up to ``degree``, in koopfast's order (by degree, then
    ``itertools.combinations_with_replacement``)."""
    feats = []
    for d in range(degree + 1):
        for combo in itertools.combinations_with_replacement(range(nz), d):
            f = [[ONE] for _ in range(nz)]
            for i in set(combo):
                f[i] = [(1.0 + 0j, combo.count(i), 0, None)]
            feats.append(f)
    return feats


def _wave(kind: str, p: int) -> list[Atom]:
    # sin x = (e^{ix} - e^{-ix}) / 2i, cos x = (e^{ix} + e^{-ix}) / 2
    if kind == "sin":
        return [(-0.5j, p, 1, None), (0.5j, p, -1, None)]
    return [(0.5 + 0j, p, 1, None), (0.5 + 0j, p, -1, None)]


def trigonometric_features(
    nz: int, angles: Sequence[int], multipliers: Sequence[int]
) -> list[Feature]:
    """``[1, z, (sin z_a, cos z_a) for a, (sin z_a z_i, cos z_a z_i) for a for i]``."""
    feats = _base(nz)
    for a in angles:
        for kind in ("sin", "cos"):
            f = [[ONE] for _ in range(nz)]
            f[a] = _wave(kind, 0)
            feats.append(f)
    for a in angles:
        for i in multipliers:
            for kind in ("sin", "cos"):
                f = [[ONE] for _ in range(nz)]
                if i == a:
                    f[a] = _wave(kind, 1)
                else:
                    f[a] = _wave(kind, 0)
                    f[i] = [(1.0 + 0j, 1, 0, None)]
                feats.append(f)
    return feats


def gaussian_rbf_features(centers: np.ndarray, epsilon: float) -> list[Feature]:
    """``[1, z, exp(-epsilon^2 |z - c_k|^2) for k]`` (``centers`` (n, nz))."""
    centers = np.asarray(centers, float)
    nz = centers.shape[1]
    feats = _base(nz)
    for c in centers:
        feats.append([[(1.0 + 0j, 0, 0, (epsilon**2, float(c[j])))] for j in range(nz)])
    return feats


def concat_features(nz: int, *parts: list[Feature]) -> list[Feature]:
    """``[1, z]`` once, then the features after the first ``1 + nz`` of every part."""
    out = _base(nz)
    for p in parts:
        out += p[1 + nz :]
    return out


def _product(f: Feature, g: Feature) -> Feature:
    out = []
    for a_list, b_list in zip(f, g, strict=True):
        atoms = []
        for ca, pa, ka, ba in a_list:
            for cb, pb, kb, bb in b_list:
                if ba is None or bb is None:
                    bump, k = ba if bb is None else bb, 1.0
                else:
                    (a1, c1), (a2, c2) = ba, bb
                    a = a1 + a2
                    c = (a1 * c1 + a2 * c2) / a
                    bump, k = (a, c), np.exp(-(a1 * c1 * c1 + a2 * c2 * c2 - a * c * c))
                atoms.append((ca * cb * k, pa + pb, ka + kb, bump))
        out.append(atoms)
    return out


def feature_values(f: Feature, Z: np.ndarray) -> np.ndarray:
    """Plain values (T,) of a feature at ``Z`` (T, nz)."""
    out = np.ones(len(Z), dtype=complex)
    for c, atoms in enumerate(f):
        out *= sum(_plain_atom(a, Z[:, c]) for a in atoms)
    return out.real


def _plain_atom(atom: Atom, x: np.ndarray) -> np.ndarray:
    coef, p, kappa, bump = atom
    b = 1.0 if bump is None else np.exp(-bump[0] * (x - bump[1]) ** 2)
    return coef * x**p * np.exp(1j * kappa * x) * b


# -- noise ---------------------------------------------------------------------------------------
def _marginal(noise: dict, c: int) -> dict:
    kind = noise["kind"]
    if kind == "uniform":
        return {"kind": kind, "low": noise["low"][c], "high": noise["high"][c]}
    if kind == "gaussian":
        return {"kind": kind, "mean": noise["mean"][c], "std": noise["std"][c]}
    if kind == "laplace":
        return {"kind": kind, "mean": noise["mean"][c], "scale": noise["scale"][c]}
    return {"kind": kind, "values": np.asarray(noise["rows"], float)[:, c]}


def n_noisy(noise: dict) -> int:
    if noise["kind"] == "samples":
        return np.asarray(noise["rows"]).shape[1]
    return len(noise["low"] if noise["kind"] == "uniform" else noise["mean"])


def mixed_moments(m: dict, n: int, kappa: float) -> np.ndarray:
    """``E[e^j exp(i kappa e)]``, ``j = 0..n`` (uncentered), by quadrature or the sample mean."""
    if m["kind"] == "uniform":
        t, w = np.polynomial.legendre.leggauss(200)
        lo, hi = m["low"], m["high"]
        e, w = 0.5 * (hi - lo) * t + 0.5 * (hi + lo), 0.5 * w
    elif m["kind"] == "gaussian":
        t, w = np.polynomial.hermite_e.hermegauss(120)
        e, w = m["mean"] + m["std"] * t, w / np.sqrt(2 * np.pi)
    elif m["kind"] == "laplace":
        # Gauss-Laguerre on each half-line: E[g(e)] = (1/2) int_0^inf (g(m + b t) + g(m - b t)) e^-t
        t, w = np.polynomial.laguerre.laggauss(80)
        e = np.concatenate([m["mean"] + m["scale"] * t, m["mean"] - m["scale"] * t])
        w = np.concatenate([w, w]) / 2
    else:
        e = m["values"]
        w = np.full(len(e), 1.0 / len(e))
    return np.array([np.sum(w * e**j * np.exp(1j * kappa * e)) for j in range(n + 1)])


def _atom_estimator(m: dict | None, atom: Atom, w: np.ndarray) -> np.ndarray:
    coef, p, kappa, bump = atom
    if m is None:
        return _plain_atom(atom, w)
    if bump is None:
        mm = mixed_moments(m, p, kappa)
        t = []
        for j in range(p + 1):
            v = w**j * np.exp(1j * kappa * w)
            for i in range(j):
                v = v - comb(j, i) * mm[j - i] * t[i]
            t.append(v / mm[0])
        return coef * t[p]
    if m["kind"] != "gaussian" or kappa != 0:
        raise ValueError("a Gaussian bump needs Gaussian noise and no wave on its coordinate")
    a, c = bump
    s = m["std"]
    v = w - m["mean"]
    r = 1.0 - 2.0 * a * s * s
    if r <= 0:
        raise ValueError("2 a s^2 >= 1: no unbiased estimator")
    f = np.exp(-(a / r) * (v - c) ** 2) / np.sqrt(r)
    u = (v - c) / r + c
    s2 = s * s / r

    def central(k: int) -> float:  # central moments of N(0, s2)
        return 0.0 if k % 2 else float(np.prod(np.arange(1, k, 2))) * s2 ** (k // 2)

    t = []
    for j in range(p + 1):
        val = u**j
        for i in range(j):
            val = val - comb(j, i) * central(j - i) * t[i]
        t.append(val)
    return coef * f * t[p]


def feature_estimator(f: Feature, noise: dict, W: np.ndarray) -> np.ndarray:
    """Unbiased estimator (T,) of feature ``f`` at the noisy snapshots ``W`` (T, nz)."""
    n = n_noisy(noise)
    out = np.ones(len(W), dtype=complex)
    for c, atoms in enumerate(f):
        m = _marginal(noise, c) if c < n else None
        out *= sum(_atom_estimator(m, a, W[:, c]) for a in atoms)
    return out.real


# -- deconvolved G, A, K -------------------------------------------------------------------------
def deconvolved_gram(
    features: list[Feature], noise: dict, xs, us
) -> tuple[np.ndarray, np.ndarray, int]:
    """``G_dec``, ``A_dec`` (Q, Q) and ``M`` from noisy trajectories ``xs[k]`` (T, nx), ``us[k]``
    (T, nu) (arrays for one trajectory, or lists)."""
    if isinstance(xs, np.ndarray):
        xs, us = [xs], [us]
    q = len(features)
    G = np.zeros((q, q))
    A = np.zeros((q, q))
    M = 0
    for x, u in zip(xs, us, strict=True):
        Z = np.hstack([np.asarray(x, float), np.asarray(u, float).reshape(len(x), -1)])
        if len(Z) < 2:
            continue
        est = np.stack([feature_estimator(f, noise, Z) for f in features], axis=1)
        A += est[:-1].T @ est[1:]
        X = Z[:-1]
        for i in range(q):
            for j in range(i, q):
                G[i, j] += feature_estimator(_product(features[i], features[j]), noise, X).sum()
                G[j, i] = G[i, j]
        M += len(Z) - 1
    return G / M, A / M, M


def deconvolved_koopman(
    G: np.ndarray, A: np.ndarray, rcond: float = 1e-12
) -> tuple[np.ndarray, int]:
    """``K_dec = pinv(G+) A`` (non-positive eigenvalues of ``G`` dropped) and their count."""
    s, U = np.linalg.eigh(0.5 * (G + G.T))
    keep = (s > rcond * max(s.max(), 0.0)) & (s > 0)
    H = (U[:, keep] / s[keep]) @ U[:, keep].T
    return H @ A, int(np.sum(s <= 0))
