"""Small array helpers the stages share (they may not import each other, so they live here)."""

from __future__ import annotations

import numpy as np

__all__ = ["sorted_unique"]


def sorted_unique(a: np.ndarray) -> np.ndarray:
    """The sorted distinct values of an integer array (flattened), as ``np.unique(a)`` gives them,
    by one sort and a neighbour comparison: numpy 2's hash-table path of ``np.unique`` costs
    several times more on the arrays the map and the planner's grid pass (hundreds to thousands of
    slot, key or cell numbers)."""
    out = np.sort(a, axis=None)
    if len(out) > 1:
        keep = np.empty(len(out), bool)
        keep[0] = True
        np.not_equal(out[1:], out[:-1], out=keep[1:])
        out = out[keep]
    return out
