"""Building blocks shared by the world models: normalised MLPs, SimNorm, two-hot regression."""

from flatwm.nn.layers import NormedLinear, SimNorm, mlp, trunc_normal_init
from flatwm.nn.twohot import TwoHot, symexp, symlog

__all__ = ["NormedLinear", "SimNorm", "TwoHot", "mlp", "symexp", "symlog", "trunc_normal_init"]
