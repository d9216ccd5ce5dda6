"""Functions that take NumPy arrays or CasADi expressions alike and return the same kind
(the physics the NLP and the forward simulation share): the elementary ones, and the
smooth versions of ``max`` and ``min`` the NLP needs (twice differentiable)."""

from __future__ import annotations

import numpy as np

__all__ = ["is_symbolic", "sqrt", "tanh", "clip", "softplus", "smooth_min"]


def is_symbolic(x) -> bool:
    """Whether ``x`` is a CasADi expression (else NumPy or a number)."""
    return type(x).__module__.startswith("casadi")


def sqrt(x):
    if is_symbolic(x):
        import casadi

        return casadi.sqrt(x)
    return np.sqrt(x)


def tanh(x):
    if is_symbolic(x):
        import casadi

        return casadi.tanh(x)
    return np.tanh(x)


def clip(x, lo: float, hi: float):
    if is_symbolic(x):
        import casadi

        return casadi.fmin(casadi.fmax(x, lo), hi)
    return np.clip(x, lo, hi)


def softplus(x, width: float, lib=None):
    """``width * log(1 + exp(x / width))``, overflow-free: max(x, 0) smoothed over about
    ``width`` (C-infinity; below zero it vanishes like ``exp(x / width)``). ``lib``: the
    casadi module to build an expression of a number too (None: by the type of ``x``)."""
    import casadi

    if lib is casadi or (lib is None and is_symbolic(x)):
        return casadi.fmax(x, 0.0) + width * casadi.log(1.0 + casadi.exp(-casadi.fabs(x) / width))
    x = np.asarray(x, dtype=float)
    return np.maximum(x, 0.0) + width * np.log1p(np.exp(-np.abs(x) / width))


def smooth_min(x, cap: float, width: float):
    """``min(x, cap)``; ``width > 0``: smoothed over about ``width`` (a softplus, for the NLP)."""
    if width <= 0:
        if is_symbolic(x):
            import casadi

            return casadi.fmin(x, cap)
        return np.minimum(x, cap)
    return x - softplus(x - cap, width)
