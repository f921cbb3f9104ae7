"""koopfast beside the Koopman / DMD libraries users compare it with: PyKoopman, pykoop and PyDMD,
on the same data, in one run. Peers that are not installed are skipped with a message.

Run from the repository root (``pip install 'koopfast[peers]'``; PyKoopman is not in the extra,
see benches/README.md)::

    python benches/bench_peers.py            # M = 10,000 training pairs, 5 noise draws
    python benches/bench_peers.py --quick    # M = 5,000, 3 draws, fewer repeats

Data: the paper's forced Van der Pol oscillator (RK4, Ts = 0.01 s, u ~ U[-1, 1]), one training
trajectory of M pairs; states measured with the paper's noise U[0, 0.2 |x(0)|] per state. Every
library lifts with monomials up to degree 3; what is lifted is each library's own model class:
koopfast and PyDMD (on koopfast's features) lift ``z = [x, u]`` (Q = 20), pykoop lifts ``[x, u]``
and regresses the lifted state on it, PyKoopman lifts ``x`` and adds ``B u``.

Timings (best of the repeats, wall clock, the thread counts printed): fit; ``predict`` for one
state (per call, in a loop); ``predict`` for a batch of 10,000 states.

Accuracy on noisy data (over the noise draws: median [min, max]): the noise-induced one-step
error of the state prediction on a clean test trajectory, ``pred(model from noisy data) -
pred(same method on the clean data)``, as an RMS relative to that of koopfast's plain EDMDc fit
(1 = as much noise-induced error as the plain least-squares fit; lower is better), and the RMSE
against the true next states. The noise-robust DMD variants (PyDMD's total least squares,
``tlsq_rank``, and forward-backward DMD) run on the lifted features ``Psi(z)`` of the noisy data,
against koopfast's deconvolved estimator (``DeconvolvedEDMDc``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib
import importlib.metadata as md
import os
import platform
import sys
import time
import warnings
from collections.abc import Callable

import koopfast as kf
import numpy as np
from koopfast.systems import collect_vanderpol

NOISE_C = 0.2
DEGREE = 3
N_BATCH = 10_000


def peer(name: str):
    """The imported module, or None with a message when it is not installed or fails to import."""
    try:
        return importlib.import_module(name)
    except Exception as e:  # an installed peer that fails to import is skipped as well
        print(f"skipping {name}: {type(e).__name__}: {e}".splitlines()[0])
        return None


def best(f: Callable[[], object], repeats: int) -> float:
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        t.append(time.perf_counter() - t0)
    return min(t)


def per_call(f: Callable[[], object], calls: int, repeats: int) -> float:
    def loop():
        for _ in range(calls):
            f()

    return best(loop, repeats) / calls


# -- the methods: each fit(X, U) returns predict(x (n, nx), u (n, nu)) -> (n, nx) ----------------
def koopfast_plain(X, U):
    m = kf.EDMDc(kf.Polynomial(DEGREE), rcond=1e-12).fit(X, U)
    return m.predict


def koopfast_deconvolved(X, U, noise):
    m = kf.DeconvolvedEDMDc(kf.Polynomial(DEGREE), noise).fit(X, U)
    return m.predict


def lifted_dmd(pydmd, **options):
    """DMD of PyDMD on the lifted snapshots ``Psi(z_t)`` (koopfast's features, one column per
    snapshot): ``Psi_t+1 ~ A Psi_t``; the state prediction is ``Psi(z) A^T B``."""

    def fit(X, U):
        lift = kf.EDMDc(kf.Polynomial(DEGREE), rcond=1e-12).fit(X, U)
        psi = lift.transform(X, U).T  # (Q, T)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            d = pydmd.DMD(svd_rank=-1, exact=False, **options).fit(psi)
        modes, eigs = d.modes, d.eigs
        A = (modes * eigs) @ np.linalg.pinv(modes)  # U Atilde U^H from the projected modes
        F = np.real(A).T @ lift.B_  # (Q, nz)
        nx = X.shape[1]
        return lambda x, u: (lift.transform(x, u) @ F)[..., :nx]

    return fit


def pykoop_edmd(pykoop):
    def fit(X, U):
        kp = pykoop.KoopmanPipeline(
            lifting_functions=[("poly", pykoop.PolynomialLiftingFn(order=DEGREE))],
            regressor=pykoop.Edmd(),
        )
        kp.fit(np.hstack([X, U]), n_inputs=U.shape[1], episode_feature=False)
        return lambda x, u: kp.predict(np.hstack([np.atleast_2d(x), np.atleast_2d(u)]))

    return fit


def pykoopman_edmdc(pk):
    def fit(X, U):
        m = pk.Koopman(
            observables=pk.observables.Polynomial(degree=DEGREE),
            regressor=pk.regression.EDMDc(),
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m.fit(X, u=U)
        return lambda x, u: m.predict(np.atleast_2d(x), u=np.atleast_2d(u))

    return fit


def versions() -> str:
    out = []
    for name in ("koopfast", "numpy", "pykoopman", "pykoop", "pydmd", "scikit-learn"):
        try:
            out.append(f"{name} {md.version(name)}")
        except md.PackageNotFoundError:
            pass
    return ", ".join(out)


def threads() -> str:
    try:
        from threadpoolctl import threadpool_info

        blas = ", ".join(f"{i['internal_api']} {i['num_threads']}" for i in threadpool_info())
    except ImportError:
        blas = "threadpoolctl not installed"
    rayon = os.environ.get("RAYON_NUM_THREADS", f"all {os.cpu_count()} cores")
    return f"Rust (rayon): {rayon}; numpy BLAS: {blas}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="M = 5,000, 3 noise draws, 3 repeats")
    args = ap.parse_args(argv)
    # M stays at 10,000: PyDMD's total least squares forms an M x M projection (0.8 GB here).
    M, draws, repeats = (5_000, 3, 3) if args.quick else (10_000, 5, 5)
    # Old peers (PyKoopman pins scikit-learn 1.1) warn about their own deprecated calls.
    warnings.filterwarnings("ignore", category=FutureWarning)
    warnings.filterwarnings("ignore", category=DeprecationWarning)

    X, U = collect_vanderpol(M, rng=0)
    Xt, Ut = collect_vanderpol(500, rng=1)  # clean test trajectory
    xt, ut, yt = Xt[:-1], Ut[:-1], Xt[1:]
    noise = kf.paper_uniform(NOISE_C, np.abs(X[0]))
    rng = np.random.default_rng(2)
    noisy = [kf.add_noise(X, noise, rng=rng) for _ in range(draws)]

    # label -> (fit, the label whose clean-data fit is the reference of the noise-induced error:
    # the plain least-squares fit of the same model class, which the robust variants try to
    # recover from the noisy data)
    plain = "koopfast EDMDc"
    methods: dict[str, tuple[Callable, str]] = {
        plain: (koopfast_plain, plain),
        "koopfast DeconvolvedEDMDc": (lambda X_, U_: koopfast_deconvolved(X_, U_, noise), plain),
    }
    pydmd = peer("pydmd")
    if pydmd is not None:
        methods["PyDMD DMD on Psi"] = (lifted_dmd(pydmd), plain)
        methods["PyDMD total-least-squares DMD on Psi (tlsq_rank=Q)"] = (
            lifted_dmd(pydmd, tlsq_rank=20),
            plain,
        )
        methods["PyDMD forward-backward DMD on Psi"] = (
            lifted_dmd(pydmd, forward_backward=True),
            plain,
        )
    pykoop = peer("pykoop")
    if pykoop is not None:
        methods["pykoop EDMD"] = (pykoop_edmd(pykoop), "pykoop EDMD")
    pk = peer("pykoopman")
    if pk is not None:
        methods["PyKoopman EDMDc"] = (pykoopman_edmdc(pk), "PyKoopman EDMDc")

    cpu = platform.processor() or platform.machine()
    print(f"# bench_peers: {dt.date.today().isoformat()}, {cpu}, {os.cpu_count()} cores")
    print(f"# {versions()}")
    print(f"# {threads()}")
    print(f"# Van der Pol, M = {M:,} pairs, noise U[0, {NOISE_C} |x(0)|], {draws} noise draws")

    # Timings on the clean data; the batch is the first N_BATCH training rows.
    xb, ub = X[:N_BATCH], U[:N_BATCH]
    x1, u1 = X[7], U[7]
    rows, clean_pred = [], {}
    for label, (fit, ref) in methods.items():
        t_fit = best(lambda fit=fit: fit(X, U), repeats)
        pred = fit(X, U)
        calls = 2000 if label.startswith("koopfast") else 200
        t_one = per_call(lambda pred=pred: pred(x1, u1), calls, repeats)
        t_batch = best(lambda pred=pred: pred(xb, ub), repeats)
        clean_pred[label] = pred(xt, ut)
        errs, rmse = [], []
        for Xn in noisy:
            p = fit(Xn, U)(xt, ut)
            errs.append(np.sqrt(np.mean((p - clean_pred[ref]) ** 2)))
            rmse.append(np.sqrt(np.mean((p - yt) ** 2)))
        rows.append((label, t_fit, t_one, t_batch, np.array(errs), np.array(rmse)))

    base = rows[0][4]  # koopfast's plain fit, draw by draw
    agree = np.abs(clean_pred.get("PyDMD DMD on Psi", clean_pred[plain]) - clean_pred[plain]).max()
    print(
        f"# PyDMD's plain DMD on Psi vs koopfast's EDMDc on the clean data: max |diff| {agree:.1e}"
    )
    print()
    print(
        "| method | fit | predict, one state | predict, 10,000 states "
        "| noise-induced error vs plain EDMDc | RMSE vs truth |"
    )
    print("|---|---|---|---|---|---|")
    for label, t_fit, t_one, t_batch, errs, rmse in rows:
        r = errs / base
        print(
            f"| {label} | {t_fit * 1e3:.1f} ms | {t_one * 1e6:.1f} us | {t_batch * 1e3:.2f} ms "
            f"| {np.median(r):.3g} [{r.min():.3g}, {r.max():.3g}] "
            f"| {np.median(rmse):.3g} [{rmse.min():.3g}, {rmse.max():.3g}] |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
