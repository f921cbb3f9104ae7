"""Two koopfast builds side by side in one process: the fit of the large-dictionary cases
(``bench_python.py --large``, case 6) timed for both builds and numpy's two Gram GEMMs, round by
round, the rounds cycling through every order of the three, each call after an idle pause.

On a shared machine the GEMM rate moves by 20-40 % within minutes, so a change of a few percent
only shows as the median of per-round ratios measured in one process. Run from the repository
root::

    python benches/ab.py OTHER [--q 206,806] [--rounds 18] [--pause 0.3]

``OTHER`` is the build to compare with: a wheel (``.whl``) or a directory holding a ``koopfast``
package with its extension (another checkout's ``python/`` after ``scripts/dev-build.sh``, or a
``site-packages``). "This" build is the ``koopfast`` that ``import koopfast`` finds. Both are
copied into a temporary directory under the names ``kf_this`` and ``kf_other`` (the package's
imports are relative, and each extension keeps its own thread pool; only one runs at a time).
Prints, per ``Q``, the medians of the per-round ratios this / other, this / numpy and
other / numpy with their ranges, and how far the two builds' ``K`` differ.

Before round 7 the order only alternated (numpy, this, other, then reversed) without a pause, so
"this" alone came right after numpy's GEMMs, whose OpenBLAS threads keep spinning for a while:
the same build in both places read 1.10-1.15x at Q = 206. With every order and the pause it
reads 0.99.
"""

from __future__ import annotations

import argparse
import importlib
import itertools
import shutil
import sys
import tempfile
import time
import warnings
import zipfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_python import RBF_CASES, lifted_pairs, rbf_case, rel  # noqa: E402

#: Gaussian RBF centers and width of each Q (the centers plus ``[1, z]``, nz = 5).
CASES = {n + 6: (n, eps) for n, eps in RBF_CASES}


def package_dir(where: Path, tmp: Path) -> Path:
    """The ``koopfast`` package directory of a wheel (extracted into ``tmp``) or a directory."""
    if where.is_file() and where.suffix == ".whl":
        with zipfile.ZipFile(where) as z:
            z.extractall(tmp / "wheel", [n for n in z.namelist() if n.startswith("koopfast/")])
        where = tmp / "wheel"
    for d in (where / "koopfast", where):
        if (d / "__init__.py").is_file() and any(d.glob("_core*.so")):
            return d
    raise SystemExit(f"ab.py: no koopfast package with its extension in {where}")


def load(src: Path, name: str, tmp: Path):
    shutil.copytree(src, tmp / name, ignore=shutil.ignore_patterns("__pycache__"))
    return importlib.import_module(name)


def compare(this, other, q: int, rounds: int, pause: float) -> None:
    n_centers, eps = CASES[q]
    xs, us, centers = rbf_case(n_centers, eps)
    builds = {"this": this, "other": other}
    est = {
        k: m.EDMDc(m.RadialBasis(centers, kind="gaussian", epsilon=eps)) for k, m in builds.items()
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # rank warnings at Q = 806
        for e in est.values():
            e.fit(xs, us)
        px, py = lifted_pairs(est["this"], xs, us)
        runs = {
            "numpy": lambda: (px.T @ px, px.T @ py),
            "this": lambda: est["this"].fit(xs, us),
            "other": lambda: est["other"].fit(xs, us),
        }
        times: dict[str, list[float]] = {k: [] for k in runs}
        # Every order of the three in turn, so that each follows each other equally often, and a
        # pause before each call: OpenBLAS's threads keep spinning for a while after numpy's
        # GEMMs and would slow whichever fit comes right after them.
        orders = list(itertools.permutations(runs))
        for r in range(rounds):
            for k in orders[r % len(orders)]:
                time.sleep(pause)
                t0 = time.perf_counter()
                runs[k]()
                times[k].append(time.perf_counter() - t0)
    t = {k: np.array(v) for k, v in times.items()}

    def ratio(a: str, b: str) -> str:
        x = t[a] / t[b]
        return f"{np.median(x):.3f} [{x.min():.2f}, {x.max():.2f}]"

    k_diff = rel(est["this"].koopman_operator_, est["other"].koopman_operator_)
    print(
        f"| {q} | {rounds} | {np.median(t['this']):.4f} s | {np.median(t['other']):.4f} s | "
        f"{np.median(t['numpy']):.4f} s | {ratio('this', 'other')} | {ratio('this', 'numpy')} | "
        f"{ratio('other', 'numpy')} | {k_diff:.1e} |"
    )


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("other", type=Path, help="a wheel or a directory with a koopfast package")
    p.add_argument("--q", default="206,806", help="comma-separated Q among 26, 206, 806")
    p.add_argument(
        "--rounds", type=int, default=18, help="rounds per Q (default 18: each order 3 times)"
    )
    p.add_argument(
        "--pause", type=float, default=0.3, help="seconds of idle before each call (default 0.3)"
    )
    args = p.parse_args(argv)
    qs = [int(s) for s in args.q.split(",")]
    if bad := [q for q in qs if q not in CASES]:
        raise SystemExit(f"ab.py: --q takes values among {sorted(CASES)}, got {bad}")
    import koopfast

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        this_src = Path(koopfast.__file__).parent
        other_src = package_dir(args.other.resolve(), tmp)
        sys.path.insert(0, str(tmp))
        this, other = load(this_src, "kf_this", tmp), load(other_src, "kf_other", tmp)
        print(f"this: {this_src}\nother: {other_src}")
        print(
            "\n| Q | rounds | this | other | numpy's 2 GEMMs | this / other | this / numpy | "
            "other / numpy | K: max rel. diff |"
        )
        print("|---|---|---|---|---|---|---|---|---|")
        for q in qs:
            compare(this, other, q, args.rounds, args.pause)


if __name__ == "__main__":
    main()
