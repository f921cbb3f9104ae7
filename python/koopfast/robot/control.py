"""The hierarchical Koopman tracking controller of the robot study (paper Fig. 1, Sec. VI-B).

Two layers, one command per hold (0.1 s):

1. a nominal tracking law designed on the ideal unicycle (Kanayama et al. 1990) gives ``u_o``;
2. a Koopman layer refines it to the input whose one-step prediction best meets the next
   reference, regularized towards ``u_o`` and kept within the actuator bounds::

       u_hat = argmin_{lo <= u <= hi}  sum_i w_i (pred_i(x_t, u) - r_i,t+1)^2
                                       + sum_j rho_j (u_j - u_o,j)^2

   with ``pred(x, u) = Psi([x, u]) F``, ``F = K B`` restricted to the predicted states
   (``(x, y, theta)`` by default). Solved in Rust (:class:`koopfast._core.KoopmanRefiner`,
   projected Gauss-Newton on the dictionary's analytic Jacobian), one call per step.

With an error estimate (``correction``) the Koopman layer uses the corrected prediction: from a
:class:`~koopfast.sensitivity.NoiseSensitivity`, ``F - D`` with ``D = dK B`` (the prediction of the
estimated clean model, exact as a function of ``u``); from an
:class:`~koopfast.sensitivity.OnlineEstimator`, the error evaluated at ``(x_t, u_o)`` each step and
subtracted from the prediction as a constant offset (the paper's "use the learned prediction error
to complement the model constraints"), i.e. the target moves by ``+err``.

Why not the input part of the prediction: the paper writes ``u_hat = u(K, u_o)``, and the last
``nu`` entries of ``Psi(z_t) K B`` predict the *next input*. The models here are trained on
open-loop random chattering commands, so that part only learns how the chattering signal
persists from one hold to the next; it carries no tracking law. The state part of the
prediction is what relates the input to the robot's motion, which is what the refinement inverts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import _core
from ..edmd import EDMDc
from ..sensitivity import NoiseSensitivity, OnlineEstimator
from ..systems.rosbot import Rosbot
from .reference import SemicircleReference
from .tracking import NominalController

__all__ = ["KoopmanController", "Trajectory", "track"]


def _unwrap_near(angle: float, ref: float) -> float:
    """``angle + 2 pi n`` closest to ``ref`` (the model's theta is unwrapped)."""
    return float(angle + 2.0 * np.pi * np.round((ref - angle) / (2.0 * np.pi)))


def _ideal_step(pose: np.ndarray, v: float, w: float, h: float) -> np.ndarray:
    """Pose (3,) of the ideal unicycle after holding ``(v, w)`` for ``h`` (exact arc)."""
    half = 0.5 * w * h
    chord = v * h * (np.sin(half) / half if abs(half) > 1e-12 else 1.0)
    th = float(pose[2])
    return np.array(
        [pose[0] + chord * np.cos(th + half), pose[1] + chord * np.sin(th + half), th + 2 * half]
    )


class KoopmanController:
    """Nominal law refined by a Koopman model, optionally corrected by an estimated error.

    Parameters
    ----------
    model : EDMDc
        Fitted model on ``z = [x, y, theta, v, omega]`` with a built-in dictionary.
    correction : NoiseSensitivity or OnlineEstimator or None
        ``None``: the model as fitted. ``NoiseSensitivity``: prediction with ``F - D``,
        ``D = error_matrix()``. ``OnlineEstimator``: prediction minus the estimated error at
        ``(x_t, u_o)`` (a per-step offset).
    nominal : NominalController, optional
        The lower layer (default Kanayama with its default gains).
    weights : sequence of float, default (1, 1, 0.05)
        ``w_i`` of the predicted outputs; their number selects the outputs (2: x, y; 3: x, y,
        theta, targeting the reference heading).
    rho : sequence of float, default (0.002, 0.002)
        Regularization towards ``u_o`` per input.
    bounds : array_like, shape (nu, 2), default ((-1, 1), (-3, 3))
        ``[lo, hi]`` per input (the ROSbot's speed and yaw-rate limits).
    iters : int, default 20
        Maximal Gauss-Newton iterations per step.
    name : str, optional
        Label in reports.
    """

    def __init__(
        self,
        model: EDMDc,
        correction: NoiseSensitivity | OnlineEstimator | None = None,
        nominal: NominalController | None = None,
        weights=(1.0, 1.0, 0.05),
        rho=(0.002, 0.002),
        bounds=((-1.0, 1.0), (-3.0, 3.0)),
        iters: int = 20,
        horizon: int = 1,
        target: str = "reference",
        hold: float = 0.1,
        name: str | None = None,
    ):
        model._check_fitted()
        if model._custom:
            raise _core.KoopfastError("the Koopman controller needs a built-in (Rust) dictionary")
        w = np.ascontiguousarray(weights, dtype=np.float64)
        n_out = w.size
        if w.ndim != 1 or not 1 <= n_out <= model.nx_:
            raise _core.ShapeError(f"weights must have 1..{model.nx_} entries, got shape {w.shape}")
        if target not in ("reference", "nominal"):
            raise _core.KoopfastError(f"target must be 'reference' or 'nominal', got {target!r}")
        self.target_mode, self.hold, self.horizon = target, float(hold), int(horizon)
        self.model, self.correction = model, correction
        self.nominal_law = nominal if nominal is not None else NominalController()
        self.n_out = n_out
        self.name = name or ("Koopman" if correction is None else "Koopman (corrected)")
        sel = model.selection_[: model.nx_]
        f = model.koopman_operator_[:, sel]
        self._offset = None
        if isinstance(correction, NoiseSensitivity):
            f = f - correction.error_matrix()[:, : model.nx_]
        elif isinstance(correction, OnlineEstimator):
            self._offset = correction
        elif correction is not None:
            raise TypeError(
                "correction must be None, a NoiseSensitivity or an OnlineEstimator, "
                f"got {type(correction).__name__}"
            )
        self.F_ = np.ascontiguousarray(f)
        w_full = np.zeros(model.nx_)
        w_full[:n_out] = w
        self.refiner = _core.KoopmanRefiner(
            model.dictionary_,
            self.F_,
            model.nx_,
            w_full,
            np.ascontiguousarray(rho, dtype=np.float64),
            np.ascontiguousarray(bounds, dtype=np.float64),
            int(horizon),
            int(iters),
        )
        self._target = np.empty(model.nx_)

    def target(self, k: int, pose: np.ndarray, reference: SemicircleReference) -> np.ndarray:
        """The target of the refinement (n_out,).

        ``target="reference"``: the next reference ``r_k+1`` (position, then the reference heading
        unwrapped near ``pose``). ``target="nominal"``: where the ideal unicycle would be after
        one hold under ``u_o`` (the refinement then makes the real robot behave like the model
        the nominal law was designed on).
        """
        t = self._target
        if self.target_mode == "reference":
            j = min(k + self.horizon, len(reference) - 1)
            t[:2] = reference.xy[j]
            t[2] = _unwrap_near(reference.theta[j], float(pose[2]))
        else:
            v, w = self.nominal_law.nominal(k, pose, reference)
            t[:] = _ideal_step(pose, v, w, self.horizon * self.hold)
        return t.copy()

    def refine(self, pose: np.ndarray, u_o: np.ndarray, target: np.ndarray) -> np.ndarray:
        """``u_hat`` (2,) for the given nominal input and target."""
        x = np.ascontiguousarray(pose, dtype=np.float64)
        uo = np.ascontiguousarray(u_o, dtype=np.float64)
        tg = np.ascontiguousarray(target, dtype=np.float64)
        if self._offset is not None:
            _, err, _ = self._offset.step(x, uo)
            tg = tg + err[: self.model.nx_]
        return self.refiner.refine(x, uo, tg)

    def step(self, k: int, pose: np.ndarray, reference: SemicircleReference) -> np.ndarray:
        """The command (2,) to hold over ``[t_k, t_k+1)``.

        Records ``last_nominal`` (``u_o``) and ``last_target``.
        """
        pose = np.ascontiguousarray(pose, dtype=np.float64)
        u_o = self.nominal_law.nominal(k, pose, reference)
        tg = self.target(k, pose, reference)
        self.last_nominal, self.last_target = u_o, tg
        return self.refine(pose, u_o, tg)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A closed-loop run.

    Attributes
    ----------
    t : ndarray, shape (n,)
        Times [s].
    poses : ndarray, shape (n, 3)
        Measured poses ``(x, y, theta)``.
    commands : ndarray, shape (n - 1, 2)
        Applied commands.
    nominal : ndarray, shape (n - 1, 2)
        The nominal law's ``u_o`` at each step.
    targets : ndarray, shape (n - 1, n_out) or None
        The Koopman layer's targets (None for the nominal law alone).
    reference : SemicircleReference
    """

    t: np.ndarray
    poses: np.ndarray
    commands: np.ndarray
    nominal: np.ndarray
    targets: np.ndarray | None
    reference: SemicircleReference

    def mse(self) -> np.ndarray:
        """Mean squared position error ``[MSE_x, MSE_y]`` against the reference, shape (2,)."""
        return np.mean((self.poses[:, :2] - self.reference.xy) ** 2, axis=0)


def track(
    plant: Rosbot, controller, reference: SemicircleReference, pose0=(0.0, 0.0, 0.0)
) -> Trajectory:
    """Closed loop: reset ``plant`` at ``pose0`` (at rest), then one command per reference sample.

    Parameters
    ----------
    plant : Rosbot
        The plant (its own generator drives the process noise).
    controller : NominalController or KoopmanController
        Anything with ``step(k, pose, reference) -> (2,)``.
    reference : SemicircleReference
        ``n`` samples; ``n - 1`` commands are applied.
    pose0 : array_like, shape (3,)
        Initial pose.

    Returns
    -------
    Trajectory
    """
    n = len(reference)
    plant.reset(pose0)
    poses = np.empty((n, 3))
    cmds = np.empty((n - 1, 2))
    nom = np.empty((n - 1, 2))
    targets = None
    poses[0] = plant.pose
    for k in range(n - 1):
        u = controller.step(k, poses[k], reference)
        cmds[k] = u
        nom[k] = controller.last_nominal
        if controller.last_target is not None:
            if targets is None:
                targets = np.empty((n - 1, len(controller.last_target)))
            targets[k] = controller.last_target
        poses[k + 1] = plant.step(u)
    return Trajectory(reference.t.copy(), poses, cmds, nom, targets, reference)
