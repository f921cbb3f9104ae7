"""The robot-specific parts of koopfast: tracking laws designed on the ideal unicycle
(:mod:`~koopfast.robot.tracking`), reference paths (:mod:`~koopfast.robot.reference`), the
Koopman layer of the hierarchical controller and the closed loop (:mod:`~koopfast.robot.control`),
and the rosbag reader (:mod:`~koopfast.robot.rosbag`, needs the optional ``rosbags`` package).
The plants themselves live in :mod:`koopfast.systems`."""

from .control import KoopmanController, Trajectory, track
from .reference import SemicircleReference, semicircle_reference
from .tracking import NominalController, kanayama

__all__ = [
    "KoopmanController",
    "NominalController",
    "SemicircleReference",
    "Trajectory",
    "kanayama",
    "semicircle_reference",
    "track",
]
