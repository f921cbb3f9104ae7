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

   with ``F`` the state columns of ``K B``. Built and solved in Rust from the fitted model and its
   correction (:class:`koopfast._core.KoopmanLayer`; projected Newton with the dictionary's
   second derivatives propagated through the rollout), one call per step; only the first hold
   of ``u_hat`` is applied, the next step solves again.
3. the trust layer (``trust="band"``, the default with a ``NoiseSensitivity``) decides how much
   of the refinement to apply: the refinement ``d = u_hat - u_o`` is measured against its error
   from the band (the jackknife's variance plus its squared bias, from the leave-one-block-out
   models' own refinements), ``chi2 = d^T M^+ d``, and shortened by the radius of the
   chi-square distribution at ``trust_level`` (95 % by default):
   ``u = u_o + max(0, 1 - sqrt(chi2_nu(level) / chi2)) d`` (what its own error explains at that
   level is not applied); the layer falls back to ``u_o`` where the rollout leaves the
   training data's feature range, or for a deconvolved estimate whose Gram matrix lost
   directions. Each step reports what it applied and why
   (:class:`koopfast._core.LayerStep`; :class:`Trajectory` records it).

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

import operator
from dataclasses import dataclass

import numpy as np

from .. import _core
from ..edmd import EDMDc
from ..sensitivity import NoiseSensitivity, OnlineEstimator
from ..systems.rosbot import Rosbot
from .reference import Reference, _check_dt, as_reference
from .tracking import NominalController

__all__ = ["KoopmanController", "Trajectory", "track"]


def _unwrap_near(angle: float, ref: float) -> float:
    """``angle + 2 pi n`` closest to ``ref`` (the model's theta is unwrapped)."""
    return float(angle + 2.0 * np.pi * np.round((ref - angle) / (2.0 * np.pi)))


class KoopmanController:
    """Nominal law refined by a Koopman model, optionally corrected by an estimated error, with
    the trust layer by default.

    Parameters
    ----------
    model : EDMDc
        Fitted model on ``z = [x, y, theta, v, omega]`` with a built-in dictionary.
    correction : NoiseSensitivity or OnlineEstimator or None
        ``None``: the model as fitted. ``NoiseSensitivity``: the rollout uses ``F - D``,
        ``D`` the state columns of ``dK B`` (the layer is built in the core from the model and
        the correction). ``OnlineEstimator`` (only with ``horizon=1``, ``trust=None``):
        prediction minus the estimated error at ``(x_t, u_o)`` (a per-step offset).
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
        Maximal Newton iterations per step.
    hold : float, default 0.1
        Command hold [s] (the sampling period of the references the controller accepts).
    trust : "band" or None, default "band"
        With a ``NoiseSensitivity`` correction: ``"band"`` applies the refinement only as far as
        the correction's uncertainty allows (the refinement shortened by the radius of its
        error at ``trust_level``, from the band members' refinements; fallback to ``u_o`` where
        the rollout leaves the training data's feature range or where the deconvolved Gram
        matrix lost directions; see
        :mod:`koopfast` ``trust`` in the core); ``None`` is the paper's plain correction. Without
        a correction (or with an ``OnlineEstimator``) there is nothing to gate: the plain layer.
    trust_level : float, default 0.95
        Confidence level of the band's radius, in ``(0, 1)``: the refinement is shortened by the
        radius of the ``trust_level`` quantile of the chi-square distribution with ``nu``
        degrees of freedom. Lower keeps more of each refinement (more of the benefit where the
        band is right, more harm where it underestimates the error, as at large noise); higher
        keeps less.
    name : str, optional
        Label in reports.

    Attributes
    ----------
    layer : koopfast._core.KoopmanLayer
        The core's layer (one call per step).
    last_step : koopfast._core.LayerStep or None
        The last step's report: ``u``, ``refined``, ``std``, ``status`` ('trusted', 'shrunk',
        'fallback'), ``reason``, ``iterations``, ``converged``.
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
        trust: str | None = "band",
        trust_level: float = 0.95,
        name: str | None = None,
    ):
        model._check_fitted()
        if model._custom:
            raise _core.KoopfastError("the Koopman controller needs a built-in (Rust) dictionary")
        core_correction = None
        self._offset = None
        if isinstance(correction, NoiseSensitivity):
            core_correction = correction.core_
        elif isinstance(correction, OnlineEstimator):
            if operator.index(horizon) != 1:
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
        self.model, self.correction = model, correction
        self.hold = _check_dt(hold, "hold")
        self.nominal_law = nominal if nominal is not None else NominalController()
        self.layer = _core.KoopmanLayer(
            model._m(),
            core_correction,
            np.ascontiguousarray(weights, dtype=np.float64).reshape(-1),
            np.ascontiguousarray(rho, dtype=np.float64).reshape(-1),
            np.ascontiguousarray(bounds, dtype=np.float64),
            operator.index(horizon),
            operator.index(iters),
            trust,
            float(trust_level),
        )
        self.horizon, self.trust = self.layer.horizon, self.layer.trust
        if name is None:
            name = "Koopman" if correction is None else "Koopman (corrected)"
        self.name = name
        self.last_step: _core.LayerStep | None = None

    def target(self, k: int, pose: np.ndarray, reference: Reference) -> np.ndarray:
        """The target (nx,): the reference pose ``H`` holds after step ``k`` (continued past the
        end along the last feedforward arc), its heading unwrapped near ``pose``."""
        t = reference.pose_ahead(k, self.horizon)
        t[2] = _unwrap_near(t[2], float(pose[2]))
        return t

    def layer_step(self, pose: np.ndarray, u_o: np.ndarray, target: np.ndarray) -> _core.LayerStep:
        """The layer's :class:`~koopfast._core.LayerStep` for the given nominal input and target
        (one core call)."""
        x = np.ascontiguousarray(pose, dtype=np.float64)
        uo = np.ascontiguousarray(u_o, dtype=np.float64)
        tg = np.ascontiguousarray(target, dtype=np.float64)
        if self._offset is not None:
            _, err, _ = self._offset.step(x, uo)
            tg = tg + err[: self.model.nx_]
        return self.layer.step(x, uo, tg)

    def refine(self, pose: np.ndarray, u_o: np.ndarray, target: np.ndarray) -> np.ndarray:
        """The applied input (2,) for the given nominal input and target."""
        return self.layer_step(pose, u_o, target).u

    def step(self, k: int, pose: np.ndarray, reference: Reference) -> np.ndarray:
        """The command (2,) to hold over ``[t_k, t_k+1)``.

        Records ``last_nominal`` (``u_o``), ``last_target`` and ``last_step``.
        """
        reference = as_reference(reference, self.hold)
        pose = np.ascontiguousarray(pose, dtype=np.float64)
        u_o = self.nominal_law.nominal(k, pose, reference)
        tg = self.target(k, pose, reference)
        self.last_nominal, self.last_target = u_o, tg
        self.last_step = self.layer_step(pose, u_o, tg)
        return self.last_step.u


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
    status : ndarray of str, shape (n - 1,), or None
        What the Koopman layer applied at each step: ``"trusted"`` (its refinement),
        ``"shrunk"`` (the refinement moved towards ``u_o`` by its band) or ``"fallback"``
        (``u_o``); None for the nominal law alone.
    reason : ndarray of str, shape (n - 1,), or None
        Why: ``""`` (trusted), ``"band"``, ``"support"``, ``"model"`` or ``"numerical"``.
    refined : ndarray, shape (n - 1, 2), or None
        The refinement ``u*`` of the (corrected) model before the trust decision.
    iterations : ndarray of int, shape (n - 1,), or None
        Newton iterations of each step's refinement.
    converged : ndarray of bool, shape (n - 1,), or None
        Whether each step's refinement converged.
    """

    t: np.ndarray
    poses: np.ndarray
    commands: np.ndarray
    nominal: np.ndarray
    targets: np.ndarray | None
    reference: Reference
    status: np.ndarray | None = None
    reason: np.ndarray | None = None
    refined: np.ndarray | None = None
    iterations: np.ndarray | None = None
    converged: np.ndarray | None = None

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
    steps: list = []
    poses[0] = plant.pose
    for k in range(n - 1):
        u = controller.step(k, poses[k], reference)
        cmds[k] = u
        nom[k] = controller.last_nominal
        if controller.last_target is not None:
            if targets is None:
                targets = np.empty((n - 1, len(controller.last_target)))
            targets[k] = controller.last_target
        step = getattr(controller, "last_step", None)
        if step is not None:
            steps.append(step)
        poses[k + 1] = plant.step(u)
    record: dict = {}
    if steps and len(steps) == n - 1:
        record = {
            "status": np.array([s.status for s in steps]),
            "reason": np.array([s.reason or "" for s in steps]),
            "refined": np.array([s.refined for s in steps]),
            "iterations": np.array([s.iterations for s in steps]),
            "converged": np.array([s.converged for s in steps]),
        }
    return Trajectory(reference.t.copy(), poses, cmds, nom, targets, reference, **record)
