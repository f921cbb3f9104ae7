"""A fit under an address-space limit (issue 9).

faer's x86 GEMM backend gave every thread that ran a matrix product a thread-local packing
buffer of 2 x (machine L3 from /sys), 960 MiB per thread on a VM reporting a 480 MiB L3, so
under ``ulimit -v`` a tiny fit aborted the interpreter (SIGABRT, which Python cannot catch).
koopfast patches the backend to cap that L3 at 16 MiB (rust/vendor/private-gemm-x86, see
Cargo.toml): at most 32 MiB per thread. The fit runs in a subprocess whose RLIMIT_AS is 1.5 GB,
with several worker threads, and must give the same operator as an unlimited fit.
"""

from __future__ import annotations

import koopfast as kf
import numpy as np
from address_space import linux_only, run_limited

CHILD = """
import sys
import numpy as np
import koopfast as kf
rng = np.random.default_rng(7)
X, U = rng.uniform(-1, 1, (20000, 2)), rng.uniform(-1, 1, (20000, 1))
K = kf.EDMDc().fit(X, U).koopman_operator_
np.save(sys.argv[1], K)
print("fitted", K.shape)
"""


@linux_only
def test_fit_under_an_address_space_limit(tmp_path):
    out = tmp_path / "k.npy"
    # Several threads run GEMMs, each with its own buffer.
    r = run_limited(CHILD, str(out), env={"RAYON_NUM_THREADS": "4"})
    assert "fitted (20, 20)" in r.stdout
    rng = np.random.default_rng(7)
    X, U = rng.uniform(-1, 1, (20000, 2)), rng.uniform(-1, 1, (20000, 1))
    np.testing.assert_array_equal(np.load(out), kf.EDMDc().fit(X, U).koopman_operator_)
