"""Plain-numpy transcription of the noise estimator of method.md ("The noise level from the
data"), written from the formulas (never calling koopfast): per trajectory the order-``k``
differences ``np.diff(x, k)`` and the regressors ``[1, u_t, ..., u_(t+k-1)]``, pooled; the
residual variance of the least-squares fit divided by ``C(2k, k)``; the standard error of the
variance from the long-run covariance of the squared differenced white noise."""

from __future__ import annotations

from math import comb

import numpy as np


def differences_and_regressors(xs, us, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Stacked order-``k`` differences (n, nx) and regressors (n, 1 + k nu) of every trajectory
    with at least ``k + 2`` snapshots (the estimator's rule), never across trajectories."""
    ds, rs = [], []
    for x, u in zip(xs, us, strict=True):
        if x.shape[0] < k + 2:
            continue
        d = np.diff(x, n=k, axis=0)
        n = d.shape[0]
        lags = [u[j : j + n] for j in range(k)]
        r = np.hstack([np.ones((n, 1)), *lags]) if u.shape[1] else np.ones((n, 1))
        ds.append(d)
        rs.append(r)
    return np.vstack(ds), np.vstack(rs)


def residual_variance(xs, us, k: int) -> np.ndarray:
    """``s^2`` per coordinate from the order-``k`` differences (nx,)."""
    d, r = differences_and_regressors(xs, us, k)
    beta, _, rank, _ = np.linalg.lstsq(r, d, rcond=None)
    resid = d - r @ beta
    return (resid**2).sum(axis=0) / ((d.shape[0] - rank) * comb(2 * k, k))


def relative_variance_error(n: int, k: int, excess_kurtosis: float) -> float:
    """Standard error of ``s^2_hat / s^2`` from ``n`` order-``k`` differences of white noise."""
    c = np.array([(-1) ** (k - j) * comb(k, j) for j in range(k + 1)], dtype=float)
    gamma = np.correlate(c, c, mode="full")  # autocovariances of the differenced unit noise
    fourth = np.correlate(c**2, c**2, mode="full")
    long_run = np.sum(2 * gamma**2 + excess_kurtosis * fourth)
    return float(np.sqrt(long_run / n) / np.sum(c**2))


def residual_lag_correlation(xs, us, k: int) -> np.ndarray:
    """Lag-1 autocorrelation of the order-``k`` residuals (pooled least squares over every
    window), over the windows whose successor is in the same trajectory (nx,)."""
    d, r = differences_and_regressors(xs, us, k)
    beta = np.linalg.lstsq(r, d, rcond=None)[0]
    num = np.zeros(d.shape[1])
    den = np.zeros(d.shape[1])
    for x, u in zip(xs, us, strict=True):
        if x.shape[0] < k + 2:
            continue
        dt, rt = differences_and_regressors([x], [u], k)
        e = dt - rt @ beta
        num += (e[:-1] * e[1:]).sum(axis=0)
        den += (e[:-1] ** 2).sum(axis=0)
    return num / den


def white_lag_correlation(k: int, n: int) -> tuple[float, float]:
    """``rho(1)`` of the order-``k`` differenced white noise and Bartlett's standard error of its
    estimate from ``n`` values."""
    c = np.array([(-1) ** (k - j) * comb(k, j) for j in range(k + 1)], dtype=float)
    g = np.correlate(c, c, mode="full")
    rho = np.concatenate([np.zeros(3), g / g[k], np.zeros(3)])  # rho(h), h = -k-3 .. k+3
    mid = k + 3
    r1 = rho[mid + 1]
    w = sum(
        (rho[mid + h + 1] + rho[mid + h - 1] - 2 * r1 * rho[mid + h]) ** 2
        for h in range(-(k + 2), k + 3)
    )
    return float(r1), float(np.sqrt(w / n))
