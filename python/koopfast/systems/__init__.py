"""Simulated plants of the paper's studies: Van der Pol oscillator and ROSbot 2.0."""

from .rosbot import (
    Rosbot,
    RosbotParams,
    collect_rosbot,
    wrap_angle,
)
from .vanderpol import VanderPol, collect_vanderpol

__all__ = [
    "VanderPol",
    "collect_vanderpol",
    "Rosbot",
    "RosbotParams",
    "collect_rosbot",
    "wrap_angle",
]
