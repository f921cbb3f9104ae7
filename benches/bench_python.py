"""Side-by-side benchmark: koopfast (Rust core, called from Python) against a vectorized numpy
implementation of the same computations (``tests/reference/vectorized.py``), on the same data in
one run, with a numerical agreement check for every pair.

Run from the repository root::

    python benches/bench_python.py            # full sizes (M = 200,000)
    python benches/bench_python.py --quick    # fewer repeats and steps (same sizes)

Cases (targets from the project brief):

1. EDMDc fit, Van der Pol, Q = 20, M = 200,000 (Rust >= 3x faster); and the deconvolved fit
   (``DeconvolvedEDMDc``, 20 jackknife blocks) against a vectorized numpy transcription (>= 10x)
   and against the plain fit in the same run (at most 3x its time).
2. Memory the fit adds beyond its inputs: peak RSS growth in a fresh subprocess (Rust < 16 MB).
3. Offline sensitivity: second-order noise-mean ``dK`` + a 32-member ensemble ``dK_s B``,
   Q = 20, M = 200,000 (Rust >= 10x faster).
4. One online step ``est.step(x, u)`` from Python vs a numpy step, Q = 20 (Van der Pol) and
   Q = 56 (unicycle robot, 3 states + 2 inputs, synthetic data), 32 ensemble members (>= 5x);
   the default (deconvolved) estimator's step with its 20 jackknife members (< 1.5 us at Q = 20)
   and ``model.predict(x, u)`` for one state beside it (within 2x of the step).
5. The modal per-step path (Rust, ``online(method="modal")``) vs the paper's per-element formula
   with its pretrained Q^4 tensors in numpy, Q = 56 (>= 50x).

``--large`` runs only the large-dictionary cases (issue 16) instead: Gaussian RBF dictionaries on
the unicycle data (nz = 5, 1000 trajectories, M = 50,000), Q = 26, 206, 806:

6. the whole fit against numpy's two Gram GEMMs alone (``PsiX^T PsiX``, ``PsiX^T PsiY`` on the
   precomputed features), target within 1.25x at Q = 806: the median of paired rounds' ratios
   (one fit and one pair of GEMMs, alternating which goes first, each after 0.3 s of idle) with
   their range, since the load of this shared machine moves single readings by 20 % and more;
   6b at Q = 806: the fit's two parts (the accumulation pass, features and sums; the ``Q x Q``
   algebra) each against the same GEMMs;
7. the deconvolved fit (Gaussian noise, J = 20) against the plain fit, target within 3x at Q = 206
   (paired rounds as in 6);
8. ``est.step_batch`` of 10,000 rows with 1 and 2 rayon threads (fresh subprocesses,
   ``RAYON_NUM_THREADS``), and from 2 Python threads at once on the 2-thread pool (the GIL is
   released; with a 1-thread pool both callers would queue on its one thread), target 2 threads
   >= 1.6x one.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

# The numpy baseline is the test suite's reference package (one numpy reference for both).
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

import koopfast  # noqa: E402
import reference.noise_estimate as rne  # noqa: E402
import reference.vectorized as rn  # noqa: E402
from koopfast.deconvolution import DeconvolvedEDMDc  # noqa: E402
from koopfast.dictionary import Polynomial  # noqa: E402
from koopfast.edmd import EDMDc  # noqa: E402
from koopfast.noise import UniformNoise, paper_uniform  # noqa: E402
from koopfast.sensitivity import NoiseSensitivity  # noqa: E402
from koopfast.systems.vanderpol import collect_vanderpol  # noqa: E402

SEED = 20210530
N_SAMPLES = 32


# -- data ---------------------------------------------------------------------------------------
def vanderpol_data(m: int, c: float = 0.2, seed: int = SEED):
    """One Van der Pol trajectory with ``m`` pairs, states observed with the paper's noise
    U[0, c |x(0)|]: X (m + 1, 2), U (m + 1, 1), the noise model."""
    X, U = collect_vanderpol(m, rng=seed)
    noise = paper_uniform(c, np.abs(X[0]))
    Xn = X + noise.sample(X.shape[0], np.random.default_rng(seed + 1))
    return np.ascontiguousarray(Xn), np.ascontiguousarray(U), noise


def unicycle_data(n_traj: int = 400, length: int = 50, c: float = 0.25, seed: int = SEED):
    """Synthetic unicycle trajectories from the origin: commands (v, omega) ~ U[0, 0.5] x
    U[-1, 1] redrawn every 0.1 s, integrated at 100 Hz; x, y observed with noise U[0, c].
    Lists of X (length + 1, 3) and U (length + 1, 2), and the noise model."""
    rng = np.random.default_rng(seed)
    cmd = np.stack(
        [rng.uniform(0.0, 0.5, (length + 1, n_traj)), rng.uniform(-1.0, 1.0, (length + 1, n_traj))],
        axis=-1,
    )
    pose = np.zeros((n_traj, 3))
    X = np.empty((length + 1, n_traj, 3))
    for t in range(length + 1):
        X[t] = pose
        v, w = cmd[t, :, 0], cmd[t, :, 1]
        for _ in range(10):
            pose = pose + 0.01 * np.stack(
                [v * np.cos(pose[:, 2]), v * np.sin(pose[:, 2]), w], axis=1
            )
    noise = UniformNoise(np.zeros(3), np.array([c, c, 0.0]))
    Xn = X + noise.sample(X.shape[:2], rng)
    xs = [np.ascontiguousarray(Xn[:, k]) for k in range(n_traj)]
    us = [np.ascontiguousarray(cmd[:, k]) for k in range(n_traj)]
    return xs, us, noise


# -- helpers ------------------------------------------------------------------------------------
def median_time(fn, repeats: int, number: int = 1) -> float:
    """Median over ``repeats`` of the mean wall time of ``number`` calls, in seconds."""
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t0) / number)
    return float(np.median(times))


def paired_times(
    fa, fb, pairs: int, min_round: float = 0.2, pause: float = 0.3
) -> tuple[float, float, list[float]]:
    """``pairs`` rounds of ``fa`` and ``fb`` (each repeated to fill ``min_round`` seconds, its mean
    per call), after a warm-up call of each: the medians of both per-call times and the per-round
    ratios ``fa / fb`` (a load change on this shared machine hits both halves of a round alike).
    The two alternate in which goes first, and each starts after ``pause`` seconds of idle:
    OpenBLAS's threads spin for a while after numpy's GEMMs return (about 2^28 cycles, its
    default thread timeout), and a fit timed right after them paid for it (Q = 206: 0.168 s
    against 0.146 s after an idle pause, medians of 15 calls; Q = 806: 1.70 s against 1.65 s)."""
    counts = []
    for f in (fa, fb):
        t0 = time.perf_counter()
        f()
        counts.append(max(1, math.ceil(min_round / max(time.perf_counter() - t0, 1e-9))))
    ta: list[float] = []
    tb: list[float] = []
    halves = [(fa, counts[0], ta), (fb, counts[1], tb)]
    for r in range(pairs):
        for f, n, ts in halves if r % 2 == 0 else halves[::-1]:
            time.sleep(pause)
            t0 = time.perf_counter()
            for _ in range(n):
                f()
            ts.append((time.perf_counter() - t0) / n)
    return float(np.median(ta)), float(np.median(tb)), [a / b for a, b in zip(ta, tb, strict=True)]


def rel(a, b) -> float:
    """``max |a - b| / max |b|``."""
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), np.finfo(float).tiny))


def fmt_time(s: float) -> str:
    if s >= 1.0:
        return f"{s:.3f} s"
    if s >= 1e-3:
        return f"{s * 1e3:.2f} ms"
    return f"{s * 1e6:.2f} us"


def status_kb(field: str) -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise KeyError(field)


def config() -> dict:
    """Thread counts and the BLAS configuration numpy runs on."""
    info = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "koopfast": getattr(koopfast, "__version__", "?"),
        "nproc": os.cpu_count(),
        "rayon_threads": int(os.environ.get("RAYON_NUM_THREADS") or os.cpu_count()),
        "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"),
        "OPENBLAS_L2_SIZE": os.environ.get("OPENBLAS_L2_SIZE"),
        "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
    }
    cpu = "?"
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next(
                line.split(":", 1)[1].strip() for line in fh if line.startswith("model name")
            )
    except (OSError, StopIteration):
        pass
    info["cpu"] = cpu
    try:
        from threadpoolctl import threadpool_info

        info["blas"] = [
            {
                k: p.get(k)
                for k in (
                    "internal_api",
                    "version",
                    "num_threads",
                    "architecture",
                    "threading_layer",
                    "filepath",
                )
            }
            for p in threadpool_info()
        ]
    except ImportError:
        info["blas"] = "threadpoolctl not installed (pip install threadpoolctl)"
    try:
        blas = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        info["numpy_blas_build"] = f"{blas.get('name')} {blas.get('version')}"
    except Exception:  # noqa: BLE001 - older numpy: no dict mode
        info["numpy_blas_build"] = "?"
    return info


# -- case 2: memory (fresh subprocess) ----------------------------------------------------------
def memory_child(kind: str, m: int) -> None:
    """Peak RSS growth of one fit beyond its (pre-touched) inputs, printed as JSON."""
    X, U, _ = vanderpol_data(m)
    tab = rn.polynomial_tables(3, 3)
    small = slice(0, 2048)
    # Warm-up on a small slice: loads code, starts the rayon pool / BLAS threads.
    if kind == "rust":
        EDMDc(Polynomial(3)).fit(X[small], U[small])
    else:
        rn.fit(tab, [X[small]], [U[small]])
    gc.collect()
    try:  # reset the peak (VmHWM) to the current RSS
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        reset = True
    except OSError:
        reset = False
    rss0, hwm0 = status_kb("VmRSS"), status_kb("VmHWM")
    if kind == "rust":
        model = EDMDc(Polynomial(3)).fit(X, U)
        k = model.koopman_operator_
    else:
        k = rn.fit(tab, [X], [U]).K
    hwm1 = status_kb("VmHWM")
    base = rss0 if reset else max(rss0, hwm0)
    print(
        json.dumps(
            {
                "kind": kind,
                "reset": reset,
                "rss0_kb": rss0,
                "hwm0_kb": hwm0,
                "hwm1_kb": hwm1,
                "growth_kb": hwm1 - base,
                "inputs_kb": (X.nbytes + U.nbytes) // 1024,
                "k00": float(k[0, 0]),
            }
        )
    )


def memory_case(m: int) -> dict:
    out = {}
    for kind in ("rust", "numpy"):
        r = subprocess.run(
            [sys.executable, __file__, "--memory-child", kind, "--m", str(m)],
            capture_output=True,
            text=True,
            check=True,
        )
        out[kind] = json.loads(r.stdout.strip().splitlines()[-1])
    return out


# -- main ---------------------------------------------------------------------------------------
def rbf_case(n_centers: int, epsilon: float, seed: int = SEED):
    """The unicycle data (1000 trajectories of 50 pairs) with Gaussian RBF centers drawn from
    the snapshots: lists xs, us, the centers."""
    xs, us, _ = unicycle_data(n_traj=1000, length=50, seed=seed)
    z = np.concatenate([np.hstack([x, u]) for x, u in zip(xs, us, strict=True)])
    rng = np.random.default_rng(seed + n_centers)
    return xs, us, z[rng.choice(len(z), n_centers, replace=False)]


#: (Gaussian RBF centers, width) of the large-dictionary cases: Q = 26, 206, 806.
RBF_CASES = ((20, 1.0), (200, 3.0), (800, 1.0))


def lifted_pairs(fitted: EDMDc, xs, us) -> tuple[np.ndarray, np.ndarray]:
    """The features ``PsiX``, ``PsiY`` (M x Q) of every snapshot pair of a fitted model (one
    ``transform`` per trajectory): numpy's GEMMs work on these."""
    psis = [fitted.transform(x, u) for x, u in zip(xs, us, strict=True)]
    return np.concatenate([p[:-1] for p in psis]), np.concatenate([p[1:] for p in psis])


STEP_CHILD = """
import os, sys, time, threading
import numpy as np
sys.path.insert(0, {benches!r})
from bench_python import rbf_case
import koopfast as kf
xs, us, C = rbf_case(200, 3.0)
noise = kf.GaussianNoise(np.zeros(3), np.array([0.05, 0.05, 0.02]))
model = kf.EDMDc(kf.RadialBasis(C, kind="gaussian", epsilon=3.0)).fit(xs, us)
est = kf.NoiseSensitivity(model, noise, estimator="second_order", n_samples=32).online()
X = np.concatenate(xs)[:10000]; U = np.concatenate(us)[:10000]
callers = int(sys.argv[1])
def work(n):
    for _ in range(n):
        est.step_batch(X, U)
work(2)
n = 20
t = time.perf_counter()
th = [threading.Thread(target=work, args=(n,)) for _ in range(callers)]
[x.start() for x in th]; [x.join() for x in th]
print(callers * n / (time.perf_counter() - t))
"""


def step_batch_rate(rayon_threads: int, callers: int) -> float:
    """Batches of 10,000 rows per second in a fresh process with ``rayon_threads`` threads and
    ``callers`` Python threads calling ``step_batch`` at once."""
    env = dict(os.environ, RAYON_NUM_THREADS=str(rayon_threads))
    here = str(Path(__file__).resolve().parent)
    env["PYTHONPATH"] = os.pathsep.join([str(Path(koopfast.__file__).resolve().parents[1])])
    code = STEP_CHILD.format(benches=here)
    r = subprocess.run(
        [sys.executable, "-W", "ignore", "-c", code, str(callers)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return float(r.stdout.split()[-1])


def rbf_fit_case(n_centers: int, eps: float, reps: int) -> None:
    """Case 6 at one Q (and case 7 at Q = 206): prints table rows."""
    from koopfast.dictionary import RadialBasis
    from koopfast.noise import GaussianNoise

    xs, us, C = rbf_case(n_centers, eps)
    est = EDMDc(RadialBasis(C, kind="gaussian", epsilon=eps))
    px, py = lifted_pairs(est.fit(xs, us), xs, us)
    q, m = px.shape[1], px.shape[0]
    # Paired rounds: the ratio is the median of the rounds' ratios, with their range.
    t_fit, t_np, ratios = paired_times(
        lambda: est.fit(xs, us), lambda: (px.T @ px, px.T @ py), 2 * reps + 1
    )
    d = rel(est.gram_, px.T @ px / m)
    target = "<= 1.25x" if q > 800 else "-"
    print(
        f"| 6. fit, Gaussian RBF Q={q}, M={m} vs numpy's 2 Gram GEMMs alone "
        f"({len(ratios)} paired rounds: median ratio [min, max]) | {fmt_time(t_fit)} | "
        f"{fmt_time(t_np)} | {np.median(ratios):.2f}x [{min(ratios):.2f}, {max(ratios):.2f}] | "
        f"{target} (G: {d:.1e}) |"
    )
    if q > 800:
        fit_parts(est, xs, us, px, py, 2 * reps + 1)
    if n_centers != 200:
        return
    noise = GaussianNoise(np.zeros(3), np.array([0.05, 0.05, 0.02]))
    rng = np.random.default_rng(SEED)
    xn = [x + noise.sample(len(x), rng) for x in xs]
    plain = EDMDc(RadialBasis(C, kind="gaussian", epsilon=eps))
    dec = DeconvolvedEDMDc(RadialBasis(C, kind="gaussian", epsilon=eps), noise)
    t_dec, t_plain, ratios = paired_times(
        lambda: dec.fit(xn, us), lambda: plain.fit(xn, us), 2 * reps + 1
    )
    print(
        f"| 7. deconvolved fit (J = 20, Gaussian noise), Q={q}, M={m} vs the plain fit "
        f"({len(ratios)} paired rounds) | {fmt_time(t_dec)} | {fmt_time(t_plain)} | "
        f"{np.median(ratios):.2f}x [{min(ratios):.2f}, {max(ratios):.2f}] | <= 3x |"
    )


def fit_parts(est: EDMDc, xs, us, px, py, rounds: int) -> None:
    """Case 6b: where the fit's time goes, each part in paired rounds against numpy's GEMMs: the
    accumulation pass (features and the ``[G | A]`` sums) and the ``Q x Q`` algebra after it."""
    from koopfast.edmd import GramAccumulator

    nx, nu = xs[0].shape[1], us[0].shape[1]

    def accumulate() -> GramAccumulator:
        return GramAccumulator(est, nx, nu).add(xs, us)

    def gemms():
        return px.T @ px, px.T @ py

    acc = accumulate()
    t_acc, t_np, r_acc = paired_times(accumulate, gemms, rounds)
    t_alg, _, r_alg = paired_times(acc.to_model, gemms, rounds)
    k = acc.to_model().koopman_operator_
    agree = rel(k, est.koopman_operator_)
    print(
        f"| 6b. the Q={px.shape[1]} fit's parts vs numpy's 2 Gram GEMMs ({rounds} paired rounds "
        f"each): accumulation pass; Q x Q algebra | {fmt_time(t_acc)}; {fmt_time(t_alg)} | "
        f"{fmt_time(t_np)} | {np.median(r_acc):.2f}x [{min(r_acc):.2f}, {max(r_acc):.2f}]; "
        f"{np.median(r_alg):.2f}x [{min(r_alg):.2f}, {max(r_alg):.2f}] | - (K: {agree:.1e}) |"
    )


def large_dictionaries(reps: int) -> None:
    """Cases 6-8 (issue 16): see the module docstring."""
    print(f"load average at start: {os.getloadavg()}; rayon threads: {config()['rayon_threads']}")
    print("\n| case | koopfast | baseline | ratio | target |")
    print("|---|---|---|---|---|")
    for n_centers, eps in RBF_CASES:
        rbf_fit_case(n_centers, eps, reps)
    r1 = step_batch_rate(1, 1)
    r2 = step_batch_rate(2, 1)
    r2c = step_batch_rate(2, 2)
    print(
        f"| 8. step_batch, 10,000 rows, Q=206, S=32: 2 rayon threads vs 1 (batches/s) | "
        f"{r2:.0f}/s | {r1:.0f}/s | {r2 / r1:.2f}x | >= 1.6x |"
    )
    print(
        f"| 8b. same, 2 Python threads calling at once (2 rayon threads) vs 1 thread | "
        f"{r2c:.0f}/s | {r1:.0f}/s | {r2c / r1:.2f}x | >= 1.6x |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats and steps")
    ap.add_argument("--m", type=int, default=200_000, help="snapshot pairs M (default 200,000)")
    ap.add_argument("--memory-child", choices=("rust", "numpy"), help=argparse.SUPPRESS)
    ap.add_argument("--large", action="store_true", help="only the large-dictionary cases 6-8")
    args = ap.parse_args()
    if args.memory_child:
        memory_child(args.memory_child, args.m)
        return
    if args.large:
        warnings.simplefilter("ignore")
        large_dictionaries(2 if args.quick else 3)
        return
    warnings.simplefilter("ignore")
    reps = 3 if args.quick else 7
    steps = 300 if args.quick else 3000
    paper_steps = 3 if args.quick else 10
    m = args.m

    cfg = config()
    print("# koopfast vs numpy")
    print(
        f"date: {time.strftime('%Y-%m-%d %H:%M:%S %Z')}; cpu: {cfg['cpu']}; nproc: {cfg['nproc']}"
    )
    print(f"python {cfg['python']}, numpy {cfg['numpy']} ({cfg['numpy_blas_build']})")
    print(
        f"rayon threads: {cfg['rayon_threads']} "
        f"(RAYON_NUM_THREADS={os.environ.get('RAYON_NUM_THREADS')})"
    )
    print(
        "env: "
        + " ".join(
            f"{v}={cfg[v]}"
            for v in (
                "OPENBLAS_CORETYPE",
                "OPENBLAS_L2_SIZE",
                "OPENBLAS_NUM_THREADS",
                "OMP_NUM_THREADS",
            )
        )
    )
    if isinstance(cfg["blas"], list):
        for p in cfg["blas"]:
            print(
                f"threadpoolctl: {p['internal_api']} {p['version']} num_threads={p['num_threads']} "
                f"kernel(architecture)={p['architecture']} threading={p['threading_layer']}"
            )
    else:
        print(f"threadpoolctl: {cfg['blas']}")
    print(f"load average at start: {os.getloadavg()}")
    rows = []

    # 1. fit ------------------------------------------------------------------------------------
    X, U, noise = vanderpol_data(m)
    tab20 = rn.polynomial_tables(3, 3)
    t_rust = median_time(lambda: EDMDc(Polynomial(3)).fit(X, U), reps)
    t_np = median_time(lambda: rn.fit(tab20, [X], [U]), reps)
    model = EDMDc(Polynomial(3)).fit(X, U)
    ref = rn.fit(tab20, [X], [U])
    diff = rel(model.koopman_operator_, ref.K)
    t_np_feat = median_time(lambda: rn.features(tab20, np.hstack([X, U])), reps)
    rows.append((f"1. fit, Q=20, M={m}", t_rust, t_np, 3.0, f"K: {diff:.1e}"))
    print(
        f"\n[1] fit: rust {fmt_time(t_rust)}, numpy {fmt_time(t_np)} (of which features "
        f"{fmt_time(t_np_feat)}), ratio {t_np / t_rust:.1f}x, max rel diff K {diff:.2e}"
    )

    # 1b. deconvolved fit: against numpy, and against the plain fit in the same run ----------------
    def rust_dec():
        return DeconvolvedEDMDc(Polynomial(3), noise).fit(X, U)

    t_dec = median_time(rust_dec, reps)
    t_plain = median_time(lambda: EDMDc(Polynomial(3)).fit(X, U), reps)
    t_np_dec = median_time(
        lambda: rn.deconvolved_fit(tab20, [X], [U], noise.low, noise.high), max(3, reps // 2)
    )
    k_np_dec = rn.deconvolved_fit(tab20, [X], [U], noise.low, noise.high)[0]
    d_dec = rel(rust_dec().koopman_operator_, k_np_dec)
    rows.append(
        (f"1b. deconvolved fit (J = 20), Q=20, M={m}", t_dec, t_np_dec, 10.0, f"K: {d_dec:.1e}")
    )
    print(
        f"[1b] deconvolved fit: rust {fmt_time(t_dec)} ({t_dec / t_plain:.2f}x the plain fit "
        f"{fmt_time(t_plain)} in this run; target <= 3x), numpy {fmt_time(t_np_dec)}, ratio "
        f"{t_np_dec / t_dec:.1f}x, max rel diff K {d_dec:.2e}"
    )

    # 1c. noise estimate: against the numpy transcription, and against the plain fit ------------
    Xn = koopfast.add_noise(X, noise, SEED)
    t_est = median_time(lambda: koopfast.estimate_noise(Xn, U), reps)
    t_plain = median_time(lambda: EDMDc(Polynomial(3)).fit(Xn, U), reps)
    t_np_est = median_time(lambda: rne.residual_variance([Xn], [U], 3), reps)
    d_est = rel(koopfast.estimate_noise(Xn, U).variance, rne.residual_variance([Xn], [U], 3))
    rows.append((f"1c. estimate_noise, M={m}", t_est, t_np_est, 1.0, f"var: {d_est:.1e}"))
    print(
        f"[1c] estimate_noise: rust {fmt_time(t_est)} ({t_est / t_plain:.2f}x the plain fit "
        f"{fmt_time(t_plain)} in this run; target <= 0.5x), numpy {fmt_time(t_np_est)}, ratio "
        f"{t_np_est / t_est:.1f}x, max rel diff variance {d_est:.2e}"
    )

    # 2. memory ---------------------------------------------------------------------------------
    mem = memory_case(m)
    mr, mn = mem["rust"]["growth_kb"] / 1024, mem["numpy"]["growth_kb"] / 1024
    print(
        f"[2] peak RSS growth of the fit beyond its inputs "
        f"({mem['rust']['inputs_kb'] / 1024:.1f} MB, "
        f"peak reset: {mem['rust']['reset']}): rust {mr:.1f} MB, numpy {mn:.1f} MB"
    )

    # 3. offline sensitivity --------------------------------------------------------------------
    nx = 2
    mu, S = noise.mean, noise.covariance

    def rust_sens():
        return NoiseSensitivity(
            model, noise, estimator="second_order", n_samples=N_SAMPLES, random_state=SEED
        )

    def np_sens(draws=None):
        dk = rn.noise_mean_delta_koopman(tab20, ref, nx, mu, S, order=2)
        if draws is None:
            draws = rn.uniform_draws(
                np.random.default_rng(SEED), noise.low, noise.high, N_SAMPLES, [X.shape[0]]
            )
        return dk, rn.noise_ensemble(tab20, ref, nx, draws)

    sreps = max(3, reps // 2)
    t_rust = median_time(rust_sens, sreps)
    t_np = median_time(np_sens, sreps)
    sens = rust_sens()
    seed = int(np.random.SeedSequence(SEED).generate_state(1, np.uint64)[0])
    same_draws = rn.koopfast_uniform_draws(seed, noise.low, noise.high, N_SAMPLES, [X.shape[0]])
    dk_np, ens_np = np_sens(same_draws)
    d_dk, d_ens = rel(sens.delta_koopman_, dk_np), rel(sens.ensemble_, ens_np)
    # Sub-steps, for where the time goes: the mean alone (no draws), the ensemble as the rest.
    t_r_mean = median_time(
        lambda: NoiseSensitivity(model, noise, estimator="second_order", n_samples=0), sreps
    )
    t_r_ens = max(t_rust - t_r_mean, 1e-9)
    t_n_mean = median_time(
        lambda: rn.noise_mean_delta_koopman(tab20, ref, nx, mu, S, order=2), sreps
    )
    t_n_ens = median_time(lambda: rn.noise_ensemble(tab20, ref, nx, same_draws), sreps)
    rows.append(
        (
            f"3b. second-order mean dK alone, Q=20, M={m}",
            t_r_mean,
            t_n_mean,
            5.0,
            f"dK: {d_dk:.1e}",
        )
    )
    rows.append(
        (
            f"3. sensitivity, order 2 + {N_SAMPLES} samples, Q=20, M={m}",
            t_rust,
            t_np,
            10.0,
            f"dK: {d_dk:.1e}, D_s: {d_ens:.1e}",
        )
    )
    print(
        f"[3] sensitivity (order 2 + {N_SAMPLES} draws): rust {fmt_time(t_rust)}, numpy "
        f"{fmt_time(t_np)}, ratio {t_np / t_rust:.1f}x; max rel diff dK {d_dk:.2e}, ensemble "
        f"{d_ens:.2e} (same draws)"
    )
    print(
        f"    parts: rust mean-dK {fmt_time(t_r_mean)}, ensemble (the rest) {fmt_time(t_r_ens)}; "
        f"numpy mean-dK {fmt_time(t_n_mean)} ({t_n_mean / t_r_mean:.1f}x), ensemble (draws given) "
        f"{fmt_time(t_n_ens)} ({t_n_ens / t_r_ens:.1f}x)"
    )

    # 4. online step ----------------------------------------------------------------------------
    xs56, us56, noise56 = unicycle_data()
    tab56 = rn.polynomial_tables(5, 3)
    model56 = EDMDc(Polynomial(3)).fit(xs56, us56)
    sens56 = NoiseSensitivity(
        model56, noise56, estimator="second_order", n_samples=N_SAMPLES, random_state=SEED
    )
    for name, mdl, sn, tab, xs, us in (
        ("Q=20 (Van der Pol)", model, sens, tab20, [X], [U]),
        ("Q=56 (unicycle, nz=5)", model56, sens56, tab56, xs56, us56),
    ):
        est = sn.online()
        sel = mdl.selection_
        coef = rn.online_coefficients(
            mdl.koopman_operator_[:, sel], sn.delta_koopman_[:, sel], sn.ensemble_
        )
        pts = [(np.array(xs[0][r]), np.array(us[0][r])) for r in range(1, 41, 3)]
        k = [0]

        def rust_step(est=est, pts=pts, k=k):
            k[0] = (k[0] + 1) % len(pts)
            return est.step(*pts[k[0]])

        def np_step(coef=coef, pts=pts, k=k, tab=tab):
            k[0] = (k[0] + 1) % len(pts)
            return rn.online_step(tab, coef, *pts[k[0]], N_SAMPLES)

        def predict(mdl=mdl, pts=pts, k=k):
            k[0] = (k[0] + 1) % len(pts)
            return mdl.predict(*pts[k[0]])

        t_rust = median_time(rust_step, reps, steps)
        t_np = median_time(np_step, reps, steps)
        t_pred = median_time(predict, reps, steps)
        worst = max(
            rel(
                np.concatenate(est.step(x, u)),
                np.concatenate(rn.online_step(tab, coef, x, u, N_SAMPLES)),
            )
            for x, u in pts
        )
        rows.append(
            (
                f"4. online step, {name}, S={N_SAMPLES}",
                t_rust,
                t_np,
                5.0,
                f"pred/err/std: {worst:.1e}",
            )
        )
        print(
            f"[4] step {name}: rust est.step {fmt_time(t_rust)}, "
            f"numpy {fmt_time(t_np)}, ratio {t_np / t_rust:.1f}x; max rel diff {worst:.2e}; "
            f"model.predict(x, u) {fmt_time(t_pred)} ({t_pred / t_rust:.2f}x the step)"
        )

    # 4b. the default estimator's step (deconvolved, 20 jackknife members) ------------------------
    sens_dec = NoiseSensitivity(model, noise)
    est_dec = sens_dec.online()
    pts = [(np.array(X[r]), np.array(U[r])) for r in range(1, 41, 3)]
    k = [0]

    def dec_step():
        k[0] = (k[0] + 1) % len(pts)
        return est_dec.step(*pts[k[0]])

    def dec_predict():
        k[0] = (k[0] + 1) % len(pts)
        return model.predict(*pts[k[0]])

    t_step_dec = median_time(dec_step, reps, steps)
    t_pred_dec = median_time(dec_predict, reps, steps)
    worst = max(
        rel(
            np.concatenate(est_dec.step(x, u)[1:]),
            np.concatenate([sens_dec.prediction_error(x, u), sens_dec.prediction_std(x, u)]),
        )
        for x, u in pts
    )
    print(
        f"[4b] default estimator ({sens_dec.estimator_}, {est_dec.n_samples} jackknife members), "
        f"Q=20: est.step {fmt_time(t_step_dec)} (target < 1.5 us), model.predict(x, u) "
        f"{fmt_time(t_pred_dec)} ({t_pred_dec / t_step_dec:.2f}x the step; target <= 2x); "
        f"step vs offline err/std max rel diff {worst:.1e}"
    )
    rows.append(
        (
            f"4b. est.step, deconvolved + {est_dec.n_samples} jackknife, Q=20",
            t_step_dec,
            None,
            None,
            f"err/std: {worst:.1e}",
        )
    )
    rows.append(
        (
            "4b. model.predict(x, u), one state, Q=20",
            t_pred_dec,
            None,
            None,
            f"{t_pred_dec / t_step_dec:.2f}x the step",
        )
    )

    # 5. modal per-step path vs the paper's per-element formula ---------------------------------
    q56 = model56.n_features_
    t0 = time.perf_counter()
    est_modal = sens56.online(method="modal")
    t_modal_pre = time.perf_counter() - t0
    t0 = time.perf_counter()
    c_lambda, c_xi, c_w = sens56.eigen_tensors(max_q=q56)
    t_tensors = time.perf_counter() - t0
    sel = model56.selection_
    cols = sel[: model56.nx_]
    c_w_B = np.ascontiguousarray(c_w[..., cols])  # pretrained with B, like c_lambda and c_xi
    del c_w
    lam, Xi, W = model56.eigenvalues_, model56.eigenvectors_, model56.left_eigenvectors_
    dK = sens56.delta_koopman_
    pts = [(np.array(xs56[0][r]), np.array(us56[0][r])) for r in range(1, 41, 3)]
    k = [0]

    def modal_step():
        k[0] = (k[0] + 1) % len(pts)
        return est_modal.step(*pts[k[0]])

    def paper():
        k[0] = (k[0] + 1) % len(pts)
        return rn.paper_step(
            tab56, np.concatenate(pts[k[0]]), dK, lam, Xi, W, c_lambda, c_xi, c_w_B, cols
        )

    t_rust = median_time(modal_step, reps, steps)
    t_np = median_time(paper, max(3, reps // 2), paper_steps)
    worst = max(
        rel(
            est_modal.step(x, u)[1],
            rn.paper_step(
                tab56, np.concatenate([x, u]), dK, lam, Xi, W, c_lambda, c_xi, c_w_B, cols
            ),
        )
        for x, u in pts[:4]
    )
    rows.append(
        (f"5. modal step vs paper per-element, Q={q56}", t_rust, t_np, 50.0, f"err: {worst:.1e}")
    )
    print(
        f"[5] Q={q56}: rust modal est.step {fmt_time(t_rust)}, numpy paper per-element "
        f"{fmt_time(t_np)}, ratio {t_np / t_rust:.0f}x; max rel diff {worst:.2e}"
    )
    print(
        f"    one-off: rust modal precompute (spectrum + D_modal + estimator) "
        f"{fmt_time(t_modal_pre)}, "
        f"paper tensors (Q^4, {2 * c_xi.nbytes / 2**20:.0f} MB) {fmt_time(t_tensors)}"
    )

    # summary -----------------------------------------------------------------------------------
    print("\n## Summary (median wall times; ratio = numpy / Rust)\n")
    print(
        f"rayon threads {cfg['rayon_threads']}, BLAS "
        + (
            ", ".join(
                f"{p['internal_api']} {p['version']} {p['architecture']} x{p['num_threads']}"
                for p in cfg["blas"]
            )
            if isinstance(cfg["blas"], list)
            else "?"
        )
        + f", OPENBLAS_CORETYPE={cfg['OPENBLAS_CORETYPE']}, "
        f"OPENBLAS_L2_SIZE={cfg['OPENBLAS_L2_SIZE']}\n"
    )
    print("| case | Rust | numpy | ratio | target | met | max rel diff |")
    print("|---|---|---|---|---|---|---|")
    for name, tr, tn, target, agree in rows:
        if tn is None:
            print(f"| {name} | {fmt_time(tr)} | - | - | - | - | {agree} |")
            continue
        ratio = tn / tr
        print(
            f"| {name} | {fmt_time(tr)} | {fmt_time(tn)} | {ratio:.1f}x | >= {target:g}x | "
            f"{'yes' if ratio >= target else 'NO'} | {agree} |"
        )
    print(
        f"| 2. fit peak RSS growth, M={m} | {mr:.1f} MB | {mn:.1f} MB | - | Rust < 16 MB | "
        f"{'yes' if mr < 16 else 'NO'} | - |"
    )


if __name__ == "__main__":
    main()
