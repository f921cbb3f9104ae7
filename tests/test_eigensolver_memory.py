"""The fit's eigensolver under an address-space limit (issue 17).

``EDMDc(Polynomial(28)).fit`` on 500 points (Q = 4495) under ``ulimit -v 1500000`` aborted the
interpreter (SIGABRT) in faer's eigensolver, whose workspace was allocated infallibly. The
workspace and the Q x Q buffers around it are now checked and allocated fallibly: the fit either
succeeds or raises ``ResourceLimitError``, and the interpreter survives to say so.
"""

from __future__ import annotations

from address_space import linux_only, run_limited

CHILD = """
import numpy as np
import koopfast as kf
rng = np.random.default_rng(3)
X, U = rng.uniform(-1, 1, (500, 2)), rng.uniform(-1, 1, (500, 1))
try:
    kf.EDMDc(kf.Polynomial(28)).fit(X, U)
    print("fitted")
except kf.ResourceLimitError as e:
    print("refused:", e)
"""


@linux_only
def test_large_fit_under_an_address_space_limit_does_not_abort():
    r = run_limited(CHILD, timeout=600)
    assert r.stdout.startswith(("fitted", "refused:")), r.stdout
    if r.stdout.startswith("refused:"):
        assert "memory" in r.stdout or "allocat" in r.stdout
