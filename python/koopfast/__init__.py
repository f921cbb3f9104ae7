"""koopfast: Koopman EDMDc models with noise sensitivity, on a Rust core.

>>> import koopfast as kf
>>> model = kf.EDMDc(dictionary=kf.Polynomial(degree=3)).fit(X, U)       # doctest: +SKIP
>>> sens = kf.NoiseSensitivity(model, kf.UniformNoise(0, 0.1))          # doctest: +SKIP
>>> pred, err, std = sens.online().step(x, u)                            # doctest: +SKIP
"""

from . import _core
from . import noise as _noise
from ._core import (
    KoopfastError,
    NearRepeatedEigenvaluesError,
    NonFiniteError,
    NotEnoughDataError,
    NumericalError,
    ResourceLimitError,
    ShapeError,
    UnsupportedError,
    memory_limit,
    set_memory_limit,
)
from .deconvolution import DeconvolvedAccumulator, DeconvolvedEDMDc
from .dictionary import Concat, CustomDictionary, Dictionary, Polynomial, RadialBasis, Trigonometric
from .edmd import EDMDc, GramAccumulator, NotFittedError, RankWarning
from .noise import *  # noqa: F403  (every noise model, through noise.__all__)
from .noise_estimate import EstimatedNoise, NoiseAccumulator, WhiteNoiseWarning, estimate_noise
from .sensitivity import (
    DeconvolutionWarning,
    ModalFallbackWarning,
    NoiseSensitivity,
    OnlineEstimator,
    RankChangeWarning,
    delta_koopman,
)

__version__: str = _core.__version__

__all__ = [
    "Concat",
    "CustomDictionary",
    "DeconvolutionWarning",
    "DeconvolvedAccumulator",
    "DeconvolvedEDMDc",
    "Dictionary",
    "EDMDc",
    "EstimatedNoise",
    "GramAccumulator",
    "KoopfastError",
    "ModalFallbackWarning",
    "NearRepeatedEigenvaluesError",
    "NoiseAccumulator",
    "NoiseSensitivity",
    "NonFiniteError",
    "NotEnoughDataError",
    "NotFittedError",
    "NumericalError",
    "OnlineEstimator",
    "Polynomial",
    "RadialBasis",
    "RankChangeWarning",
    "RankWarning",
    "ResourceLimitError",
    "ShapeError",
    "Trigonometric",
    "UnsupportedError",
    "WhiteNoiseWarning",
    "delta_koopman",
    "estimate_noise",
    "memory_limit",
    "set_memory_limit",
    *_noise.__all__,
]
