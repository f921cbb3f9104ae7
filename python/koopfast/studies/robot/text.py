"""The robot study's report text (``report.md``)."""

from __future__ import annotations

from ...robot.reference import Reference
from ...systems.rosbot import RosbotParams
from .. import report as rp
from .config import PLANTS, RobotStudyConfig, dictionary, plant_params

__all__ = ["report_markdown"]


def _plant_text(name: str, p: RosbotParams) -> str:
    return (
        f"`{name}`: speed limit {p.v_max:g} m/s, yaw-rate limit {p.omega_max:g} rad/s, "
        f"acceleration ramp {p.accel_limit:g} m/s^2, yaw-rate gain {p.yaw_gain:.4g}, distance "
        f"gain {p.distance_gain:.4g}, process noise {p.process_noise_std:g} per 100 Hz substep"
    )


def report_markdown(results, summary, chk, figs, command) -> str:
    cfg: RobotStudyConfig = results["config"]
    pr = cfg.protocol
    ref: Reference = results["reference"]
    ests = results["estimators"]
    default = results["requested"].get("default", ests[0])
    lines = [f"## Robot study (paper Sec. VI-B), {cfg.plant} plant\n"]
    if command:
        lines.append(f"Command: `{command}`\n")
    lines.append(
        "Plants (simulated ROSbot 2.0, commands held 0.1 s, integrated at 100 Hz): "
        + "; ".join(_plant_text(n, plant_params(n, cfg.process_noise_std)) for n in PLANTS)
        + f". This run: **{cfg.plant}**. The tracking law is designed on the ideal unicycle.\n"
    )
    lines.append(
        f"Training: {pr.n_trials} open-loop trials x {pr.n_holds} holds from the test's start "
        f"pose, chattering commands v ~ U{list(pr.v_range)}, omega ~ U{list(pr.omega_range)}, "
        f"each held {pr.hold_steps[0]}-{pr.hold_steps[1]} holds (M = {results['n_pairs']} pairs; "
        f"spread of x, y: {results['train_spread'][0]:.2f} m, {results['train_spread'][1]:.2f} m). "
        f"Noise on x, y: U[0, c max|ref|] with max|ref| = ({results['noise_scale'][0]:g}, "
        f"{results['noise_scale'][1]:g}) m, {cfg.n_draws} independent draws per level. "
        f"Dictionary `{dictionary(cfg)!r}`. Test: `{ref.name}` reference "
        f"({len(ref)} samples, {ref.duration:g} s), {cfg.n_test_trials} trials (initial offset "
        f"x, y ~ U[+-{cfg.offset[0]:g}] m, theta ~ U[+-{cfg.offset[1]:g}] rad, own process-noise "
        f"seed), root seed {cfg.seed}.\n"
    )
    lines.append(
        "Controllers: Kanayama (designed on the ideal unicycle) gives u_o; the Koopman layer "
        f"returns the input that, held for H = {cfg.horizon} holds, minimizes "
        "sum_i w_i (x^(H)_i - r_i,t+H)^2 + sum_j rho_j (u_j - u_o,j)^2 within the bounds "
        f"{[list(b) for b in cfg.bounds]}, with the rollout x^(k+1) = Psi([x^(k), u]) F, "
        f"w = {list(cfg.weights)} on (x, y, theta), rho = {list(cfg.rho)}. F = K B: Ideal (K "
        "fitted to the same protocol on the ideal unicycle: no robot data), Nominal (clean K), "
        "Noisy (noisy K); Proposed: F - D, D = dK B from `NoiseSensitivity` with the estimator "
        f"in brackets ({', '.join(ests)}; the library's default here: **{default}**). The true "
        "input error is u(K_noisy) - u(K_clean), the estimate u(K_noisy) - u(K_noisy - dK), both "
        "at the states, nominal inputs and targets of the Nominal runs (the same points for every "
        "draw).\n"
    )
    lines.append("### Input error (paper Fig. 6)\n")
    lines.append(
        "`explained` = 1 - MSE(estimated - true) / MSE(true) per noise draw (pooled over the test "
        "trials), mean and std over draws (1 = perfect, 0 = no better than no correction). "
        "`ceiling` = the systematic share of the true error (next table).\n"
    )
    lines.append(
        rp.markdown_table(
            summary["input_error"],
            [
                "c",
                "input",
                "estimator",
                ("mse_true", "MSE(true)"),
                ("mse_est_minus_true", "MSE(est - true)"),
                "explained",
                ("explained_std", "std"),
                "ceiling",
                ("dF_relative_error", "|dF est - dF true| / |dF true|"),
            ],
        )
    )
    lines.append("\n### Systematic and random parts of the true input error\n")
    lines.append(
        "Over the noise draws at one level the true error e_d splits into its mean (the "
        "systematic part, the errors-in-variables bias that noise statistics can predict) and "
        "the rest (the random part of one draw, which no estimate from noise statistics can "
        "predict). `systematic` = |E e|^2 and `random` = E|e - E e|^2 (unbiased over "
        f"{cfg.n_draws} draws), `ceiling` = systematic / MSE(true): the best explained share an "
        "estimate that does not depend on the particular draw can reach. The estimators here are "
        "computed from the noisy training data themselves, so they can see part of the draw's "
        "random part and exceed it (an explained share above the ceiling is that, not an "
        "error).\n"
    )
    lines.append(
        rp.markdown_table(
            summary["decomposition"],
            ["c", "input", ("mse_true", "MSE(true)"), "systematic", "random", "ceiling"],
        )
    )
    lines.append("\n### Trajectory error (paper Fig. 7)\n")
    lines.append(
        "MSE against the reference [m^2], mean over test trials; for Noisy and Proposed, mean "
        "and std over noise draws of that (Kanayama, Ideal and Nominal do not depend on the "
        "noise: their rows repeat). `std over trials` is the spread of single test trials.\n"
    )
    lines.append(
        rp.markdown_table(
            summary["trajectory"],
            [
                "c",
                "controller",
                "estimator",
                ("mse_x", "MSE x"),
                ("mse_y", "MSE y"),
                ("mse_xy", "MSE x + y"),
                ("std_xy", "std over draws"),
                ("median_xy", "median over draws"),
                ("std_trials_xy", "std over trials"),
            ],
        )
    )
    lines.append("\n### Against Kanayama, per noise draw, and the trust layer's decisions\n")
    lines.append(
        "Per draw: the trajectory MSE (x + y, mean over the test trials) over Kanayama's; mean, "
        "worst and best over the draws, and the draws within 1.25 x Kanayama. Proposed uses the "
        "trust layer (`trust='band'`): the refinement d = u* - u_o is measured against its "
        "error M (the jackknife's variance plus squared bias of u*, from the leave-one-block-out "
        "models' refinements, one Newton step each from u*), chi2 = d^T M^+ d, and shortened by "
        f"the {100 * cfg.trust_level:g} % chi-square radius (`trust_level`): u = u_o + max(0, 1 - "
        f"sqrt(chi2_2({cfg.trust_level:g}) / chi2)) d; it falls "
        "back to u_o where chi2 is within that radius (band), where the rollout leaves the "
        "per-feature range of the training data (support) or where G_dec lost directions "
        "(model). "
        "`Proposed (plain)` is the paper's correction without it. The decision columns are "
        "shares of all test steps; `kept` is the mean share of the refinement the shrunk steps "
        "kept; `iters` the Newton iterations of the refinement (mean, max) and `conv` the share "
        "of refinements that converged.\n"
    )
    lines.append(
        rp.markdown_table(
            summary["relative"],
            [
                "c",
                "controller",
                "estimator",
                ("mean_vs_kanayama", "mean / Kanayama"),
                ("worst_vs_kanayama", "worst draw"),
                ("best_vs_kanayama", "best draw"),
                ("draws_within", "draws <= 1.25"),
                "trusted",
                "shrunk",
                ("fallback: band", "fallback band"),
                ("fallback: support", "fallback support"),
                ("fallback: model", "fallback model"),
                ("fallback: numerical", "fallback numerical"),
                ("kept_when_shrunk", "kept"),
                ("iterations_mean", "iters"),
                ("iterations_max", "max iters"),
                ("converged", "conv"),
            ],
        )
    )
    lines.append("\n### The trust layer's band against the refinement's true error\n")
    lines.append(
        "At the evaluation points: z = (u* - u*_clean) / std per input, u* the corrected "
        "model's refinement, std its band (the square root of the diagonal of M), u*_clean the "
        "refinement of the model fitted on the noise-free training data; pooled over the draws "
        "(`[min, max]`: the range of the per-draw values). A calibrated band has RMS z near 1 "
        "and about 5 % of |z| > 2 (4.6 % for Gaussian errors). `refinement / std` is the median "
        "of |u*_clean - u_o| / std, the true refinement in units of its band: where it is about "
        "1 or less, a rule that applies a refinement only as far as it exceeds its error keeps "
        "little of it, however well the band is calibrated. `with band`: the share of points "
        "where both inputs have a band (std > 0).\n"
    )
    cal = [
        {
            **r,
            **{
                f"range_{n}": f"[{r[f'rms_z_{n}_min']:.2f}, {r[f'rms_z_{n}_max']:.2f}]"
                for n in ("v", "omega")
            },
        }
        for r in summary["calibration"]
    ]
    lines.append(
        rp.markdown_table(
            cal,
            [
                "c",
                "estimator",
                ("rms_z_v", "RMS z v"),
                ("range_v", "v over draws"),
                ("rms_z_omega", "RMS z omega"),
                ("range_omega", "omega over draws"),
                ("beyond_2_v", "|z| > 2 v"),
                ("beyond_2_omega", "|z| > 2 omega"),
                ("refinement_in_std_v", "refinement / std v"),
                ("refinement_in_std_omega", "refinement / std omega"),
                ("with_band", "with band"),
            ],
        )
    )
    lines.append("\n### Checks (issue 10 and issue 15 targets)\n")
    lines.append(rp.markdown_table(chk, ["criterion", "value", "pass", "detail"]))
    misses = [r for r in chk if not r["pass"]]
    if misses:
        lines.append("\nMissed targets, with the numbers that explain them:\n")
        for r in misses:
            lines.append(f"- {r['criterion']}: {r['value']:.3g} ({r['detail']})")
        lines.append(
            "\nAn explained share far below its ceiling is the estimator's miss (the systematic "
            "part is there to be predicted); a ceiling below the target means the random part of "
            "one noise draw dominates, which no draw-independent estimate can reach.\n"
        )
    if figs:
        lines.append("\n### Figures\n")
        for f in figs:
            lines.append(f"![{f}]({f})\n")
    lines.append(
        f"\nRun time: {results['seconds']:.1f} s ({results['workers']} worker process"
        f"{'es' if results['workers'] > 1 else ''}).\n"
    )
    return "\n".join(lines)
