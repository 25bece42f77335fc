"""The optimistix minimisers behind `Minimiser` (`_methods.py`), by method name.

A module of its own so that optimistix (with lineax, 0.17 s of import) loads only when a
run uses one of them: `make_minimiser` in `_methods.py` imports this module.
"""

from __future__ import annotations

from collections.abc import Callable

import optimistix as optx


class _ArmijoGradientDescent(optx.AbstractGradientDescent):
    """Steepest descent with a backtracking Armijo line search (optimistix's
    `GradientDescent` uses a fixed learning rate, which could accept an inverted mesh)."""

    rtol: float
    atol: float
    norm: Callable = optx.max_norm
    descent: optx.SteepestDescent = optx.SteepestDescent()
    search: optx.BacktrackingArmijo = optx.BacktrackingArmijo()


def make_minimiser(method: str) -> optx.AbstractMinimiser:
    """The optimistix minimiser of a method name. Its own tolerances are never met: the
    loop decides termination."""
    tol = dict(rtol=1e-14, atol=1e-300)
    if method == "lbfgs":
        return optx.LBFGS(**tol)
    if method == "bfgs":
        return optx.BFGS(**tol)
    if method == "nonlinear-cg":
        return optx.NonlinearCG(**tol)
    if method == "gradient-descent":
        return _ArmijoGradientDescent(**tol)
    raise ValueError(f"no optimistix minimiser for method {method!r}.")
