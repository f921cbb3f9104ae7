"""Simulated plants of the paper's studies: Van der Pol oscillator and ROSbot 2.0."""

from .rosbot import (
    Rosbot,
    RosbotParams,
    SemicircleReference,
    collect_rosbot,
    kanayama,
    semicircle_reference,
    wrap_angle,
)
from .vanderpol import VanderPol, collect_vanderpol

__all__ = [
    "VanderPol",
    "collect_vanderpol",
    "Rosbot",
    "RosbotParams",
    "SemicircleReference",
    "collect_rosbot",
    "kanayama",
    "semicircle_reference",
    "wrap_angle",
]
