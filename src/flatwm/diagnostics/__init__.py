"""Instruments for flatness: Hessian spectra and sharpness of a loss at the current parameters."""

from flatwm.diagnostics.hessian import (
    TopEigen,
    hessian_top_eigen,
    hessian_top_eigenvalues,
    hessian_trace,
    hvp_operator,
    lanczos,
)
from flatwm.diagnostics.sharpness import first_order_sharpness, zeroth_order_sharpness

__all__ = [
    "TopEigen",
    "first_order_sharpness",
    "hessian_top_eigen",
    "hessian_top_eigenvalues",
    "hessian_trace",
    "hvp_operator",
    "lanczos",
    "zeroth_order_sharpness",
]
