"""Shared fixtures: small Van der Pol data sets and (library dictionary, numpy reference) pairs."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

import reference as ref  # noqa: E402

kf = pytest.importorskip("koopfast")
from koopfast.systems import collect_vanderpol  # noqa: E402

NZ = 3  # Van der Pol: x = (x1, x2), u scalar
_CENTERS = np.random.default_rng(1234).uniform(-1.0, 1.0, size=(4, NZ))


def _cases() -> dict:
    """name -> (koopfast dictionary, numpy feature map Z (T, nz) -> Psi (T, Q))."""
    c = _CENTERS
    return {
        "poly2": (kf.Polynomial(2), lambda Z: ref.polynomial(Z, 2)),
        "poly3": (kf.Polynomial(3), lambda Z: ref.polynomial(Z, 3)),
        "trig": (
            kf.Trigonometric(angles=[0, 1], multipliers=[2]),
            lambda Z: ref.trigonometric(Z, [0, 1], [2]),
        ),
        "thin_plate": (
            kf.RadialBasis(c, kind="thin_plate"),
            lambda Z: ref.radial_basis(Z, c, "thin_plate"),
        ),
        "gaussian": (
            kf.RadialBasis(c, kind="gaussian", epsilon=0.7),
            lambda Z: ref.radial_basis(Z, c, "gaussian", 0.7),
        ),
        "concat": (
            kf.Concat(
                kf.Polynomial(2),
                kf.Trigonometric(angles=[1], multipliers=[2]),
                kf.RadialBasis(c[:2], kind="gaussian", epsilon=1.3),
            ),
            lambda Z: ref.concat(
                Z,
                [
                    lambda W: ref.polynomial(W, 2),
                    lambda W: ref.trigonometric(W, [1], [2]),
                    lambda W: ref.radial_basis(W, c[:2], "gaussian", 1.3),
                ],
            ),
        ),
    }


CASES = _cases()
ALL_CASES = list(CASES)
#: well-conditioned dictionaries used for the (more expensive) sensitivity checks
SENS_CASES = ["poly2", "trig", "gaussian"]


@pytest.fixture(params=ALL_CASES)
def case(request):
    """(name, koopfast dictionary, numpy reference feature map)."""
    d, f = CASES[request.param]
    return request.param, d, f


@pytest.fixture(params=SENS_CASES)
def sens_case(request):
    d, f = CASES[request.param]
    return request.param, d, f


@pytest.fixture(scope="session")
def vdp_trajs():
    """Three Van der Pol trajectories of different lengths: (list of X (T_k, 2), list of U)."""
    out = [collect_vanderpol(n, rng=s) for n, s in [(150, 11), (220, 12), (90, 13)]]
    return [x for x, _ in out], [u for _, u in out]


@pytest.fixture(scope="session")
def vdp_one():
    """One Van der Pol trajectory, X (401, 2), U (401, 1)."""
    return collect_vanderpol(400, rng=7)


@pytest.fixture(scope="session")
def test_points():
    """Query points x (20, 2), u (20, 1) in the training box."""
    rng = np.random.default_rng(99)
    return rng.uniform(-0.9, 0.9, (20, 2)), rng.uniform(-0.9, 0.9, (20, 1))
