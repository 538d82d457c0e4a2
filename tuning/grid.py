"""Coarse grid search of the objective: a check on the gradient result, and the landscape.

The grid is log-spaced within the bounds of the first two tuned parameters (``size`` points
each, end points included); any further tuned parameter is held at a given value (the tuned
one). With one tuned parameter the grid is one-dimensional.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from .parameters import ParameterSet


class Grid(NamedTuple):
    """Objective over a grid."""

    names: tuple[str, ...]  # the one or two gridded parameters
    axes: list[np.ndarray]  # their values, SI units, (size,) each
    loss: np.ndarray  # (size,) or (size, size), indexed [i, j] = (axes[0][i], axes[1][j])
    best_values: np.ndarray  # all tuned parameters at the best grid point, (n,)
    best_loss: float


def axes(parameters: ParameterSet, size: int) -> list[np.ndarray]:
    """Log-spaced grid axes of the first (up to) two parameters."""
    return [np.geomspace(p.low, p.high, size) for p in parameters.parameters[:2]]


def search(
    loss: Callable[[np.ndarray], float],
    parameters: ParameterSet,
    size: int,
    hold: np.ndarray,
    callback: Callable[[int, int, float], None] | None = None,
) -> Grid:
    """Evaluate ``loss`` on the grid.

    Args:
        loss: ``values (n,) -> J`` (SI units).
        parameters: the tuned parameters (bounds and order).
        size: points per axis (>= 2).
        hold: ``(n,)`` values of the parameters that are not gridded (the first two entries
            are ignored).
        callback: ``(done, total, J)`` after each point.

    Returns:
        :class:`Grid`; NaN entries (failed runs) are never the best.
    """
    ax = axes(parameters, size)
    shape = tuple(len(a) for a in ax)
    out = np.full(shape, np.nan)
    total = int(np.prod(shape))
    for flat in range(total):
        idx = np.unravel_index(flat, shape)
        values = np.array(hold, float).copy()
        for d, i in enumerate(idx):
            values[d] = ax[d][i]
        out[idx] = float(loss(values))
        if callback is not None:
            callback(flat + 1, total, out[idx])
    if np.all(np.isnan(out)):
        raise FloatingPointError("every grid point has a failed run")
    best = np.unravel_index(np.nanargmin(out), shape)
    values = np.array(hold, float).copy()
    for d, i in enumerate(best):
        values[d] = ax[d][i]
    return Grid(parameters.names[: len(ax)], ax, out, values, float(out[best]))
