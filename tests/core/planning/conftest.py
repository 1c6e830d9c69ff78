"""Shared builders for the planning tests: small maps and synthetic clouds (the ``build`` fixture;
the suite runs with ``--import-mode=importlib``, so helpers come as a fixture, not an import)."""

import dataclasses
import math
import types

import numpy as np
import pytest

from core.config import PlannerConfig
from core.types import Cloud


def small_config(**overrides) -> PlannerConfig:
    """A 20 x 20 x 10 m map (z -10 .. 0) at the Table 4 resolution, inflation and limits, with
    generous time budgets (so that a busy machine cannot turn a test about geometry into a test
    about wall time; the budgets have tests of their own)."""
    base = {"map_size_m": [20.0, 20.0, 10.0], "astar_time_budget_ms": 2000.0, "plan_time_budget_ms": 10000.0}
    base.update(overrides)
    return dataclasses.replace(PlannerConfig(), **base)


def pillar_points(
    x: float, y: float, radius: float, *, z_lo: float = -10.0, z_hi: float = 0.0, step: float = 0.1
) -> np.ndarray:
    """Points on the surface of a vertical cylinder (a pillar), every ``step`` metres."""
    n = max(8, math.ceil(2 * math.pi * radius / step))
    a = np.arange(n) * 2 * math.pi / n
    z = np.arange(z_lo + step / 2, z_hi, step)
    ring = np.column_stack([x + radius * np.cos(a), y + radius * np.sin(a)])
    return np.column_stack([np.tile(ring, (z.size, 1)), np.repeat(z, n)])


def box_shell_points(lo, hi, *, step: float = 0.15) -> np.ndarray:
    """Points on the six faces of an axis-aligned box."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    axes = [np.arange(lo[k], hi[k] + 1e-9, step) for k in range(3)]
    faces = []
    for k in range(3):
        i, j = [a for a in range(3) if a != k]
        u, v = np.meshgrid(axes[i], axes[j], indexing="ij")
        for value in (lo[k], hi[k]):
            f = np.zeros((u.size, 3))
            f[:, i], f[:, j], f[:, k] = u.ravel(), v.ravel(), value
            faces.append(f)
    return np.concatenate(faces)


def as_cloud(points) -> Cloud:
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    return Cloud(p, np.zeros(len(p)), np.zeros(len(p), np.uint8))


@pytest.fixture(scope="session")
def build():
    return types.SimpleNamespace(config=small_config, pillar=pillar_points, box_shell=box_shell_points, cloud=as_cloud)
