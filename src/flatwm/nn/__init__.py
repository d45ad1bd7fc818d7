"""Building blocks shared by the world models: normalised MLPs, SimNorm, two-hot regression."""

from flatwm.nn.layers import (
    Dropout,
    Mish,
    NormedLinear,
    SimNorm,
    dropout,
    mish,
    mlp,
    shared_rows_first,
    simnorm,
    trunc_normal_init,
)
from flatwm.nn.twohot import TwoHot, symexp, symlog

__all__ = [
    "Dropout",
    "Mish",
    "NormedLinear",
    "SimNorm",
    "TwoHot",
    "dropout",
    "mish",
    "mlp",
    "shared_rows_first",
    "simnorm",
    "symexp",
    "symlog",
    "trunc_normal_init",
]
