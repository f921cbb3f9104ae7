"""Bulk calls on many rows (issue 16): ``predict``, ``prediction_error`` and ``apply_features``
split rows over the thread pool above a chunk of 256 rows; every row must equal the same call on
that row alone, and the plain-numpy formula."""

from __future__ import annotations

import koopfast as kf
import numpy as np


def test_bulk_rows_equal_single_rows_and_the_reference(vdp_trajs):
    xs, us = vdp_trajs
    m = kf.EDMDc(kf.Polynomial(3)).fit(xs, us)
    rng = np.random.default_rng(5)
    n = 1000  # several chunks of 256 rows and a partial one
    x, u = rng.uniform(-0.9, 0.9, (n, 2)), rng.uniform(-0.9, 0.9, (n, 1))
    K = m.koopman_operator_
    dK = 1e-3 * rng.standard_normal(K.shape)
    psi = m.transform(x, u)
    sel = m.selection_
    p, e = m.predict(x, u), m.prediction_error(x, u, dK)
    np.testing.assert_allclose(p, psi @ K[:, sel[:2]], rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(e, psi @ dK[:, sel[:2]], rtol=1e-12, atol=1e-15)
    core = m.model_  # the core model: its product on given (user) features
    nz = len(sel)
    np.testing.assert_allclose(
        core.apply_features(psi, nz), psi @ K[:, sel], rtol=1e-12, atol=1e-13
    )
    np.testing.assert_allclose(
        core.apply_features(psi, nz, dK), psi @ dK[:, sel], rtol=1e-12, atol=1e-15
    )
    for r in (0, 255, 256, 511, 999):
        np.testing.assert_array_equal(p[r], m.predict(x[r], u[r]))
        np.testing.assert_array_equal(e[r], m.prediction_error(x[r], u[r], dK))
    assert np.isfinite(p).all() and np.isfinite(e).all()
