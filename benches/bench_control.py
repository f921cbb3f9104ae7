"""Per-step cost of the Koopman layer, measured from Python.

Run: ``python benches/bench_control.py``. Prints the median microseconds per call of the Rust
layer (``KoopmanLayer.step``, the input held for H = 1 and H = 3 holds) and of a whole
controller step (nominal law, target, layer), for the plain and the error-corrected
(``F - D``) controllers at one off-track pose, then the distribution of the layer's time along
closed-loop runs on the semicircle (what the study's control loop sees), for the plain
correction (``trust=None``) and the trust layer (``trust="band"``) side by side in the same run,
with their ratio, on a model fitted like the robot study's (10 trials x 300 holds of
chattering commands, v in [0, 0.6], omega in [-1.5, 1.5], held 3-9 holds). The refinement
releases the GIL; the numbers are single-threaded calls.
"""

from __future__ import annotations

import os
import time
import warnings

import koopfast as kf
import numpy as np
from koopfast.robot import KoopmanController, semicircle
from koopfast.systems.rosbot import Rosbot, RosbotParams, collect_rosbot


def median_us(fn, n: int = 5000, repeats: int = 7) -> float:
    """Median over ``repeats`` batches of the mean time per call of ``fn()`` [us]."""
    for _ in range(200):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        out.append((time.perf_counter() - t0) / n * 1e6)
    return float(np.median(out))


def main() -> None:
    warnings.simplefilter("ignore")
    X, U = collect_rosbot(
        10,
        300,
        rng=0,
        params=RosbotParams(process_noise_std=0.001),
        v_range=(0.0, 0.6),
        omega_range=(-1.5, 1.5),
        hold_steps=(3, 9),
        pose0=(0.0, 0.0, 0.0),
    )
    d = kf.Trigonometric(angles=[2], multipliers=[3, 4])
    noise = kf.paper_uniform(0.5, [1.0, 2.0, 0.0])
    noisy = kf.EDMDc(d).fit(kf.add_noise(X, noise, rng=1), U)
    sens = kf.NoiseSensitivity(noisy, noise)
    ref = semicircle(20.0)
    pose = np.array([0.31, 0.05, 0.32])
    u_o = np.array([0.3, 0.35])
    print(
        f"Q = {noisy.n_features_}, nz = 5, 2 inputs; weights (1, 1, 0); "
        f"one Python thread (RAYON_NUM_THREADS={os.environ.get('RAYON_NUM_THREADS', 'unset')}, "
        f"{os.cpu_count()} cores)"
    )
    for horizon in (1, 3):
        for name, corr, trust in (
            ("Noisy (F)", None, None),
            ("Proposed (F - D) plain", sens, None),
            ("Proposed (F - D) trust", sens, "band"),
        ):
            ctrl = KoopmanController(noisy, corr, horizon=horizon, trust=trust)
            tgt = ctrl.target(10, pose, ref)
            r = median_us(lambda c=ctrl, t=tgt: c.layer.step(pose, u_o, t))
            s = median_us(lambda c=ctrl: c.step(10, pose, ref))
            st = ctrl.layer.step(pose, u_o, tgt)
            print(
                f"H = {horizon}  {name:22s} layer {r:7.2f} us   controller step {s:7.2f} us   "
                f"(Newton iterations: {st.iterations}, {st.status})"
            )

    print(
        "closed loop on the semicircle (100 steps x 5 runs, offsets up to 10 cm), H = 3; the "
        "plain and the trust layer step at the same states (the plain one drives):"
    )
    clean = kf.EDMDc(d).fit(X, U)
    rng = np.random.default_rng(2)
    for name, ctrl, shadow in (
        ("Nominal (clean F)", KoopmanController(clean), None),
        ("Noisy (F), c = 0.5", KoopmanController(noisy), None),
        (
            "Proposed (F - D), c = 0.5",
            KoopmanController(noisy, sens, trust=None),
            KoopmanController(noisy, sens),
        ),
    ):
        times, iters, shadow_times = [], [], []
        for _ in range(5):
            bot = Rosbot(RosbotParams(process_noise_std=0.001), rng=rng)
            bot.reset(ref.start_pose + rng.uniform(-0.1, 0.1, 3))
            pose = bot.pose
            for k in range(len(ref) - 1):
                u0 = ctrl.nominal_law.nominal(k, pose, ref)
                tgt = ctrl.target(k, pose, ref)
                t0 = time.perf_counter()
                st = ctrl.layer.step(pose, u0, tgt)
                times.append(time.perf_counter() - t0)
                iters.append(st.iterations)
                if shadow is not None:
                    t0 = time.perf_counter()
                    shadow.layer.step(pose, u0, tgt)
                    shadow_times.append(time.perf_counter() - t0)
                pose = bot.step(st.u)
        t = 1e6 * np.array(times)
        print(
            f"  {name:26s} layer median {np.median(t):6.2f} us, 99% {np.quantile(t, 0.99):6.2f} "
            f"us, max {t.max():6.2f} us; Newton iterations mean {np.mean(iters):.1f}, max "
            f"{max(iters)}, at the cap (20) {np.mean(np.array(iters) == 20):.0%}"
        )
        if shadow_times:
            ts = 1e6 * np.array(shadow_times)
            print(
                f"  {'  the same steps, trust':26s} layer median {np.median(ts):6.2f} us, 99% "
                f"{np.quantile(ts, 0.99):6.2f} us; trust / plain, medians: "
                f"{np.median(ts) / np.median(t):.2f}, per-step mean {np.mean(ts / t):.2f}"
            )


if __name__ == "__main__":
    main()
