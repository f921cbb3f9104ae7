"""The numpy references of the test suite (and the benchmarks' baseline): this module holds the
plain transcriptions; ``reference.vectorized`` the vectorized implementations the benchmarks time
against; ``reference.deconvolution`` the deconvolved estimator of method.md.

Plain-numpy reference implementations of method.md, written from its formulas (never calling
koopfast), that the test suite compares the library against.

Conventions as in method.md: snapshots are rows, ``z = [x, u]``, ``Psi(z)`` a row of ``Q``
features starting with ``[1, z]``, ``G = PsiX^T PsiX / M``, ``A = PsiX^T PsiY / M``,
``K = pinv(G) A``; eigenvalues sorted by nonincreasing modulus, then nonincreasing real part, then
nonincreasing imaginary part.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence

import numpy as np

FeatureFn = Callable[[np.ndarray], np.ndarray]


# -- dictionaries --------------------------------------------------------------------------------
def polynomial_exponents(nz: int, degree: int) -> np.ndarray:
    """Exponents (Q, nz) of all monomials of total degree <= ``degree``.

    Order: by degree, then as ``itertools.combinations_with_replacement(range(nz), d)``.
    """
    rows = []
    for d in range(degree + 1):
        for combo in itertools.combinations_with_replacement(range(nz), d):
            e = np.zeros(nz, dtype=int)
            for i in combo:
                e[i] += 1
            rows.append(e)
    return np.array(rows)


def _monomials(Z: np.ndarray, P: np.ndarray, coef: np.ndarray) -> np.ndarray:
    """``coef[q] * prod_i Z[:, i] ** P[q, i]`` (T, Q); entries with ``coef == 0`` are 0."""
    P = np.where(coef[:, None] == 0, 0, P)
    return coef[None, :] * np.prod(Z[:, None, :] ** P[None, :, :], axis=2)


def polynomial(Z: np.ndarray, degree: int) -> np.ndarray:
    """Monomial features ``Psi`` (T, Q) of ``Z`` (T, nz)."""
    P = polynomial_exponents(Z.shape[1], degree)
    return _monomials(Z, P, np.ones(len(P)))


def polynomial_jacobian(Z: np.ndarray, degree: int) -> np.ndarray:
    """Analytic Jacobian (T, Q, nz) of :func:`polynomial`."""
    nz = Z.shape[1]
    P = polynomial_exponents(nz, degree)
    out = np.empty((Z.shape[0], len(P), nz))
    for k in range(nz):
        Pk = P.copy()
        Pk[:, k] -= 1
        out[:, :, k] = _monomials(Z, Pk, P[:, k].astype(float))
    return out


def polynomial_hessian(Z: np.ndarray, degree: int) -> np.ndarray:
    """Analytic second derivatives (T, Q, nz, nz) of :func:`polynomial`."""
    nz = Z.shape[1]
    P = polynomial_exponents(nz, degree)
    out = np.empty((Z.shape[0], len(P), nz, nz))
    for k in range(nz):
        for m in range(nz):
            Pkm = P.copy()
            Pkm[:, k] -= 1
            coef = P[:, k].astype(float)
            coef = coef * Pkm[:, m]
            Pkm[:, m] -= 1
            out[:, :, k, m] = _monomials(Z, Pkm, coef)
    return out


def trigonometric(Z: np.ndarray, angles: Sequence[int], multipliers: Sequence[int]) -> np.ndarray:
    """``[1, z, (sin z_a, cos z_a) for a, (sin z_a z_i, cos z_a z_i) for a for i]`` (T, Q)."""
    cols = [np.ones(len(Z))] + [Z[:, i] for i in range(Z.shape[1])]
    for a in angles:
        cols += [np.sin(Z[:, a]), np.cos(Z[:, a])]
    for a in angles:
        for i in multipliers:
            cols += [np.sin(Z[:, a]) * Z[:, i], np.cos(Z[:, a]) * Z[:, i]]
    return np.stack(cols, axis=1)


def radial_basis(Z: np.ndarray, centers: np.ndarray, kind: str, epsilon: float = 1.0) -> np.ndarray:
    """``[1, z, phi(||z - c_k||) for k]`` (T, Q): thin plate ``r^2 ln r``, gaussian
    ``exp(-(epsilon r)^2)``."""
    r = np.linalg.norm(Z[:, None, :] - np.atleast_2d(centers)[None, :, :], axis=2)
    if kind == "thin_plate":
        with np.errstate(divide="ignore", invalid="ignore"):
            phi = np.where(r > 0, r**2 * np.log(r), 0.0)
    elif kind == "gaussian":
        phi = np.exp(-((epsilon * r) ** 2))
    else:
        raise ValueError(kind)
    return np.hstack([np.ones((len(Z), 1)), Z, phi])


def concat(Z: np.ndarray, parts: Sequence[FeatureFn]) -> np.ndarray:
    """``[1, z]`` once, then the features of each part after its own ``[1, z]``."""
    nz = Z.shape[1]
    return np.hstack([np.ones((len(Z), 1)), Z] + [p(Z)[:, 1 + nz :] for p in parts])


# -- finite differences --------------------------------------------------------------------------
def fd_jacobian(f: FeatureFn, Z: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Central differences of ``f`` (T, nz) -> (T, Q), per row: (T, Q, nz)."""
    cols = []
    for k in range(Z.shape[1]):
        e = np.zeros(Z.shape[1])
        e[k] = h
        cols.append((f(Z + e) - f(Z - e)) / (2 * h))
    return np.stack(cols, axis=2)


def fd_hessian(f: FeatureFn, Z: np.ndarray, h: float = 1e-4) -> np.ndarray:
    """Second central differences of ``f``: (T, Q, nz, nz)."""
    nz = Z.shape[1]
    out = np.empty((Z.shape[0], f(Z[:1]).shape[1], nz, nz))
    eye = np.eye(nz) * h
    for k in range(nz):
        for m in range(nz):
            out[:, :, k, m] = (
                f(Z + eye[k] + eye[m])
                - f(Z + eye[k] - eye[m])
                - f(Z - eye[k] + eye[m])
                + f(Z - eye[k] - eye[m])
            ) / (4 * h * h)
    return out


# -- EDMDc ---------------------------------------------------------------------------------------
def snapshot_matrices(feat: FeatureFn, xs, us) -> tuple[np.ndarray, np.ndarray]:
    """``PsiX``, ``PsiY`` (M, Q); pairs never cross trajectory boundaries."""
    px, py = [], []
    for x, u in zip(xs, us, strict=True):
        psi = feat(np.hstack([x, u]))
        px.append(psi[:-1])
        py.append(psi[1:])
    return np.vstack(px), np.vstack(py)


def gram_cross(feat: FeatureFn, xs, us) -> tuple[np.ndarray, np.ndarray, int]:
    """``G`` and ``A`` (Q, Q) and ``M``."""
    px, py = snapshot_matrices(feat, xs, us)
    m = px.shape[0]
    return px.T @ px / m, px.T @ py / m, m


def koopman(G: np.ndarray, A: np.ndarray, rcond: float = 1e-12, alpha: float | None = None):
    """``pinv(G) A`` (SVD, relative cutoff ``rcond``) or ``(G + alpha I)^-1 A``."""
    if alpha is None:
        return np.linalg.pinv(G, rtol=rcond) @ A
    return np.linalg.solve(G + alpha * np.eye(len(G)), A)


def fit(feat: FeatureFn, xs, us, rcond: float = 1e-12, alpha: float | None = None) -> np.ndarray:
    """The Koopman operator ``K`` (Q, Q) of the trajectories ``xs``, ``us`` (lists)."""
    G, A, _ = gram_cross(feat, xs, us)
    return koopman(G, A, rcond, alpha)


def predict(K: np.ndarray, feat: FeatureFn, x, u, selection) -> np.ndarray:
    """``Psi(z) K B`` restricted to the state: (n, nx) for ``x`` (n, nx), ``u`` (n, nu)."""
    x, u = np.atleast_2d(x), np.atleast_2d(u)
    nx = x.shape[1]
    return feat(np.hstack([x, u])) @ K[:, np.asarray(selection)[:nx]]


def simulate(K: np.ndarray, feat: FeatureFn, x0, U, selection) -> np.ndarray:
    """Rollout ``x_t+1 = Psi([x_t, u_t]) K B_x``: (T + 1, nx)."""
    out = [np.asarray(x0, dtype=float)]
    for u in U:
        out.append(predict(K, feat, out[-1], u, selection)[0])
    return np.array(out)


# -- spectrum ------------------------------------------------------------------------------------
def sort_order(lam: np.ndarray) -> np.ndarray:
    """Indices sorting eigenvalues by nonincreasing modulus, real part, imaginary part."""
    key = lambda i: (-abs(lam[i]), -lam[i].real, -lam[i].imag)  # noqa: E731
    return np.array(sorted(range(len(lam)), key=key))


def spectrum(K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``lambda`` (Q,), ``Xi`` (Q, Q) and ``W* = inv(Xi)`` (Q, Q), sorted as :func:`sort_order`."""
    lam, xi = np.linalg.eig(K)
    idx = sort_order(lam)
    lam, xi = lam[idx], xi[:, idx]
    return lam, xi, np.linalg.inv(xi)


def kept_modes(lam: np.ndarray, r: int) -> list[int]:
    """The ``r`` dominant modes, plus the partner of a conjugate pair split at ``r``."""
    kept = list(range(r))
    if r < len(lam) and abs(lam[r - 1].imag) > 0 and np.isclose(lam[r], np.conj(lam[r - 1])):
        kept.append(r)
    return kept


def modal_operator(K: np.ndarray, kept: Sequence[int]) -> np.ndarray:
    """``sum_{q in kept} xi_q lambda_q w_q*`` (Q, Q), real part (the kept set is closed under
    conjugation). Invariant to the scaling of the eigenvectors."""
    lam, xi, w = spectrum(K)
    kept = list(kept)
    return (xi[:, kept] * lam[kept]) @ w[kept, :]


# -- sensitivities -------------------------------------------------------------------------------
def central_difference(f: Callable[[float], np.ndarray], eps: float) -> np.ndarray:
    """``(f(eps) - f(-eps)) / (2 eps)``."""
    return (f(eps) - f(-eps)) / (2 * eps)


def relative_error(a, b) -> float:
    """``||a - b|| / ||b||`` (Frobenius)."""
    a, b = np.asarray(a), np.asarray(b)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def pinv_derivative(G: np.ndarray, dG: np.ndarray, rcond: float = 1e-12) -> np.ndarray:
    """Golub-Pereyra ``d(pinv G)``:
    ``-G+ dG G+ + G+ G+^T dG^T (I - G G+) + (I - G+ G) dG^T G+^T G+``."""
    Gp = np.linalg.pinv(G, rtol=rcond)
    eye = np.eye(len(G))
    return -Gp @ dG @ Gp + Gp @ Gp.T @ dG.T @ (eye - G @ Gp) + (eye - Gp @ G) @ dG.T @ Gp.T @ Gp


def noise_mean_delta_koopman(
    feat: FeatureFn, jac, hess, xs, us, mu, S, order: int = 2, rcond: float = 1e-12
) -> np.ndarray:
    """method.md's ``E[dK]`` at the (noisy) training data for noise with per-state mean ``mu``
    (nx,) and covariance ``S`` (nx, nx), independent across snapshots, on the states only.

    ``jac(Z)`` (T, Q, nz) and ``hess(Z)`` (T, Q, nz, nz) are the dictionary's derivatives.
    ``order=1``: ``E[dPsi] = J mu`` and no covariance term; ``order=2`` adds
    ``1/2 S : d2Psi`` to ``E[dPsi]`` and ``sum_m J_m S J_m^T`` to ``E[dG]``.
    """
    mu, S = np.asarray(mu, float), np.asarray(S, float)
    nx = len(mu)
    px, py, ex, ey, jsj = [], [], [], [], 0.0
    for x, u in zip(xs, us, strict=True):
        Z = np.hstack([x, u])
        psi, J = feat(Z), jac(Z)[:, :, :nx]
        e = J @ mu
        if order == 2:
            e = e + 0.5 * np.einsum("tqij,ij->tq", hess(Z)[:, :, :nx, :nx], S)
            jsj = jsj + np.einsum("tqi,ij,tpj->qp", J[:-1], S, J[:-1])
        px.append(psi[:-1])
        py.append(psi[1:])
        ex.append(e[:-1])
        ey.append(e[1:])
    PX, PY, EX, EY = (np.vstack(a) for a in (px, py, ex, ey))
    M = len(PX)
    G, A = PX.T @ PX / M, PX.T @ PY / M
    dG = (EX.T @ PX + PX.T @ EX + jsj) / M
    dA = (EX.T @ PY + PX.T @ EY) / M
    return pinv_derivative(G, dG, rcond) @ A + np.linalg.pinv(G, rtol=rcond) @ dA
