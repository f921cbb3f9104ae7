"""The robot-specific parts of koopfast: tracking laws designed on the ideal unicycle
(:mod:`~koopfast.robot.tracking`), reference paths (:mod:`~koopfast.robot.reference`), the
Koopman layer of the hierarchical controller and the closed loop (:mod:`~koopfast.robot.control`),
and the rosbag reader (:mod:`~koopfast.robot.rosbag`, needs the optional ``rosbags`` package).
The plants themselves live in :mod:`koopfast.systems`."""

from .control import KoopmanController, Trajectory, track
from .reference import (
    BUILTIN,
    Reference,
    as_reference,
    figure_eight,
    line_with_turn,
    semicircle,
)
from .tracking import NominalController, kanayama

__all__ = [
    "BUILTIN",
    "KoopmanController",
    "NominalController",
    "Reference",
    "Trajectory",
    "as_reference",
    "figure_eight",
    "kanayama",
    "line_with_turn",
    "semicircle",
    "track",
]
