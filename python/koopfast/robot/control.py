"""The hierarchical Koopman tracking controller of the robot study (paper Fig. 1, Sec. VI-B).

Two layers, one command per hold (0.1 s):

1. a nominal tracking law designed on the ideal unicycle (:class:`~.tracking.NominalController`,
   Kanayama et al. 1990) gives ``u_o``;
2. a Koopman layer refines it to the input that, held for ``H`` holds, brings the model's state
   closest to the reference ``H`` holds ahead, regularized towards ``u_o`` and kept within the
   actuator bounds::

       u_hat = argmin_{lo <= u <= hi}  sum_i w_i (x^(H)_i(x_t, u) - r_i,t+H)^2
                                       + sum_j rho_j (u_j - u_o,j)^2
       x^(0) = x_t,   x^(k+1) = Psi([x^(k), u]) F

   with ``F`` the state columns of ``K B``. Solved in Rust (:class:`koopfast._core.KoopmanRefiner`,
   projected Gauss-Newton with the Jacobian propagated through the rollout), one call per step;
   only the first hold of ``u_hat`` is applied, the next step solves again.

Defaults, and why: position-only weights ``(1, 1, 0)``, because a heading term competes with the
nominal law's cross-track steering (the law turns the robot towards the path, away from the path's
heading); ``H = 3``, because one 0.1 s hold moves the robot a few centimetres, so a one-step target
mostly measures the robot's inertia rather than where the input takes it.

With an error estimate (``correction``) the layer uses the corrected model: from a
:class:`~koopfast.sensitivity.NoiseSensitivity`, ``F - D`` with ``D`` the state columns of
``dK B`` (the estimated clean model, exact as a function of ``u`` along the whole rollout); from an
:class:`~koopfast.sensitivity.OnlineEstimator` (``H = 1`` only), the error evaluated at
``(x_t, u_o)`` each step and subtracted from the prediction as a constant offset (the paper's "use
the learned prediction error to complement the model constraints"), i.e. the target moves by
``+err``.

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
from .reference import Reference, as_reference
from .tracking import NominalController

__all__ = ["KoopmanController", "Trajectory", "track"]


def _unwrap_near(angle: float, ref: float) -> float:
    """``angle + 2 pi n`` closest to ``ref`` (the model's theta is unwrapped)."""
    return float(angle + 2.0 * np.pi * np.round((ref - angle) / (2.0 * np.pi)))


class KoopmanController:
    """Nominal law refined by a Koopman model, optionally corrected by an estimated error.

    Parameters
    ----------
    model : EDMDc
        Fitted model on ``z = [x, y, theta, v, omega]`` with a built-in dictionary.
    correction : NoiseSensitivity or OnlineEstimator or None
        ``None``: the model as fitted. ``NoiseSensitivity``: the rollout uses ``F - D``,
        ``D = error_matrix()``. ``OnlineEstimator`` (only with ``horizon=1``): prediction minus
        the estimated error at ``(x_t, u_o)`` (a per-step offset).
    nominal : NominalController, optional
        The lower layer (default Kanayama with its default gains).
    weights : sequence of float, default (1, 1, 0)
        ``w_i`` of the states ``(x, y, theta)`` at the end of the rollout; fewer than ``nx``
        entries are padded with zeros.
    rho : sequence of float, default (0.002, 0.002)
        Regularization towards ``u_o`` per input.
    bounds : array_like, shape (nu, 2), default ((-1, 1), (-3, 3))
        ``[lo, hi]`` per input (the ROSbot's speed and yaw-rate limits).
    horizon : int, default 3
        Holds ``H`` the candidate input is held for; the target is the reference ``H`` holds
        ahead. ``horizon=1`` is the one-step layer.
    iters : int, default 20
        Maximal Gauss-Newton iterations per step.
    hold : float, default 0.1
        Command hold [s] (the sampling period of the references the controller accepts).
    name : str, optional
        Label in reports.
    """

    def __init__(
        self,
        model: EDMDc,
        correction: NoiseSensitivity | OnlineEstimator | None = None,
        nominal: NominalController | None = None,
        weights=(1.0, 1.0, 0.0),
        rho=(0.002, 0.002),
        bounds=((-1.0, 1.0), (-3.0, 3.0)),
        horizon: int = 3,
        iters: int = 20,
        hold: float = 0.1,
        name: str | None = None,
    ):
        model._check_fitted()
        if model._custom:
            raise _core.KoopfastError("the Koopman controller needs a built-in (Rust) dictionary")
        nx = model.nx_
        w = np.asarray(weights, dtype=np.float64)
        if w.ndim != 1 or not 1 <= w.size <= nx:
            raise _core.ShapeError(f"weights must have 1..{nx} entries, got shape {w.shape}")
        if int(horizon) != horizon or horizon < 1:
            raise _core.KoopfastError(f"horizon must be a positive integer, got {horizon!r}")
        self.model, self.correction = model, correction
        self.horizon, self.hold = int(horizon), float(hold)
        self.nominal_law = nominal if nominal is not None else NominalController()
        self.name = name or ("Koopman" if correction is None else "Koopman (corrected)")
        f = model.koopman_operator_[:, model.selection_[:nx]]
        self._offset = None
        if isinstance(correction, NoiseSensitivity):
            f = f - correction.error_matrix()[:, :nx]
        elif isinstance(correction, OnlineEstimator):
            if self.horizon != 1:
                raise _core.KoopfastError(
                    "an OnlineEstimator correction is a one-step offset: it needs horizon=1 "
                    "(pass the NoiseSensitivity for a corrected multi-hold rollout)"
                )
            self._offset = correction
        elif correction is not None:
            raise TypeError(
                "correction must be None, a NoiseSensitivity or an OnlineEstimator, "
                f"got {type(correction).__name__}"
            )
        self.F_ = np.ascontiguousarray(f)
        self.weights_ = np.zeros(nx)
        self.weights_[: w.size] = w
        self.refiner = _core.KoopmanRefiner(
            model.dictionary_,
            self.F_,
            nx,
            self.weights_,
            np.ascontiguousarray(rho, dtype=np.float64),
            np.ascontiguousarray(bounds, dtype=np.float64),
            self.horizon,
            int(iters),
        )

    def target(self, k: int, pose: np.ndarray, reference: Reference) -> np.ndarray:
        """The target (nx,): the reference pose ``H`` holds after step ``k`` (continued past the
        end along the last feedforward arc), its heading unwrapped near ``pose``."""
        t = reference.pose_ahead(k, self.horizon)
        t[2] = _unwrap_near(t[2], float(pose[2]))
        return t

    def refine(self, pose: np.ndarray, u_o: np.ndarray, target: np.ndarray) -> np.ndarray:
        """``u_hat`` (2,) for the given nominal input and target."""
        x = np.ascontiguousarray(pose, dtype=np.float64)
        uo = np.ascontiguousarray(u_o, dtype=np.float64)
        tg = np.ascontiguousarray(target, dtype=np.float64)
        if self._offset is not None:
            _, err, _ = self._offset.step(x, uo)
            tg = tg + err[: self.model.nx_]
        return self.refiner.refine(x, uo, tg)

    def step(self, k: int, pose: np.ndarray, reference: Reference) -> np.ndarray:
        """The command (2,) to hold over ``[t_k, t_k+1)``.

        Records ``last_nominal`` (``u_o``) and ``last_target``.
        """
        reference = as_reference(reference, self.hold)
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
    targets : ndarray, shape (n - 1, nx) or None
        The Koopman layer's targets (None for the nominal law alone).
    reference : Reference
    """

    t: np.ndarray
    poses: np.ndarray
    commands: np.ndarray
    nominal: np.ndarray
    targets: np.ndarray | None
    reference: Reference

    def mse(self) -> np.ndarray:
        """Mean squared position error ``[MSE_x, MSE_y]`` against the reference, shape (2,)."""
        return np.mean((self.poses[:, :2] - self.reference.xy) ** 2, axis=0)


def track(
    plant: Rosbot,
    controller,
    reference,
    pose0=None,
    duration: float | None = None,
) -> Trajectory:
    """Closed loop: reset ``plant`` at ``pose0`` (at rest), then one command per reference sample.

    Parameters
    ----------
    plant : Rosbot
        The plant (its own generator drives the process noise).
    controller : NominalController or KoopmanController
        Anything with ``step(k, pose, reference) -> (2,)`` and ``last_nominal``.
    reference : Reference, (t, poses[, velocities]) or callable t -> pose
        Sampled every ``plant.params.hold`` (see :func:`~.reference.as_reference`; a callable
        needs ``duration``). ``n`` samples; ``n - 1`` commands are applied.
    pose0 : array_like, shape (3,), optional
        Initial pose; default: the reference's start pose.
    duration : float, optional
        Length [s] of a reference given as a callable.

    Returns
    -------
    Trajectory
    """
    reference = as_reference(reference, plant.params.hold, duration)
    n = len(reference)
    plant.reset(reference.start_pose if pose0 is None else pose0)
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
