"""Building blocks shared by the world models: normalised MLPs, SimNorm, two-hot regression."""

from flatwm.nn.layers import Mish, NormedLinear, SimNorm, mish, mlp, simnorm, trunc_normal_init
from flatwm.nn.twohot import TwoHot, symexp, symlog

__all__ = [
    "Mish",
    "NormedLinear",
    "SimNorm",
    "TwoHot",
    "mish",
    "mlp",
    "simnorm",
    "symexp",
    "symlog",
    "trunc_normal_init",
]
