"""3D A* on the inflated grid, with a node budget and a time budget.

26-connected moves between free cells (cost 1, sqrt 2, sqrt 3 cells; a diagonal move only where
its axis-aligned components are free too, so a path never squeezes between two blocked cells that
touch at an edge or a corner, a slot no smooth curve can follow), the 3D octile heuristic
(the exact free-space distance on this grid: ``max + (sqrt2 - 1) mid + (sqrt3 - sqrt2) min`` of
the index differences) times ``heuristic_weight`` (1 gives shortest paths; EGO only needs a guide
around the obstacle, so the planner uses a weight > 1, which expands far fewer nodes; closed nodes
are not reopened). ``near_cost`` makes moves into the occupancy's near shell dearer. The search
runs on the occupancy's padded flat cell classes, whose pad is blocked, so a move never needs a
bounds check.

It never hangs and never grows without bound: it stops with ``ok=False`` and a reason when the
open set empties (no path), after ``max_nodes`` expansions, or when ``time_budget_ms`` has passed
(checked every 128 expansions; None: no time budget). Memory is bounded by the node budget (at most 26 entries per
expansion).
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from core.planning.occupancy import BLOCKED, Occupancy
from core.types import as_array

__all__ = ["AStarResult", "astar"]


@dataclass(frozen=True)
class AStarResult:
    """``ok`` and the path ``path_m`` (K, 3): the start, free cell centres, the goal; on failure
    an empty (0, 3) path and ``reason``. ``expanded`` nodes, ``elapsed_ms`` wall time,
    ``length_m`` the path's length."""

    ok: bool
    path_m: np.ndarray
    reason: str = ""
    expanded: int = 0
    elapsed_ms: float = 0.0
    length_m: float = math.inf


def _point(name: str, value: npt.ArrayLike) -> np.ndarray:
    """A finite 3-vector as a writable float64 array, or a ValueError naming ``name``."""
    return np.array(as_array(name, value, (3,)))


def astar(
    occupancy: Occupancy,
    start_m: npt.ArrayLike,
    goal_m: npt.ArrayLike,
    *,
    max_nodes: int = 30000,
    time_budget_ms: float | None = 30.0,
    heuristic_weight: float = 1.0,
    near_cost: float = 0.0,
) -> AStarResult:
    """Search a free path from ``start_m`` to ``goal_m`` (each (3,) in W, inside the map).
    ``time_budget_ms`` None: no wall-time budget, only ``max_nodes`` (a result that depends on
    the inputs alone, not on the machine's load). ``near_cost`` > 0 makes a move into a cell of
    the occupancy's near layer cost ``1 + near_cost`` times its length, so that paths avoid slots
    barely wider than a cell."""
    t_start = time.perf_counter()
    start = _point("start_m", start_m)
    goal = _point("goal_m", goal_m)
    if isinstance(max_nodes, bool) or int(max_nodes) != max_nodes or max_nodes < 1:
        raise ValueError(f"max_nodes: must be an integer >= 1, got {max_nodes!r}")
    if time_budget_ms is not None and not (time_budget_ms > 0.0 and math.isfinite(time_budget_ms)):
        raise ValueError(f"time_budget_ms: must be a finite number > 0 or None, got {time_budget_ms!r}")
    if not (near_cost >= 0.0 and math.isfinite(near_cost)):
        raise ValueError(f"near_cost: must be a finite number >= 0, got {near_cost!r}")
    if not (heuristic_weight >= 1.0 and math.isfinite(heuristic_weight)):
        raise ValueError(f"heuristic_weight: must be >= 1, got {heuristic_weight!r}")
    inside = occupancy.contains(np.stack([start, goal]))
    if not inside[0]:
        raise ValueError(f"start_m: {start.tolist()} lies outside the planner's map")
    if not inside[1]:
        raise ValueError(f"goal_m: {goal.tolist()} lies outside the planner's map")

    def fail(reason: str, expanded: int = 0) -> AStarResult:
        return AStarResult(False, np.zeros((0, 3)), reason, expanded, 1e3 * (time.perf_counter() - t_start))

    s_flat, g_flat = (int(v) for v in occupancy.flat_index(np.stack([start, goal])))
    cls = occupancy.cell_classes().data  # a memoryview of the flat uint8 grid
    if cls[s_flat] == BLOCKED:
        return fail("A*: start lies inside an inflated obstacle")
    if cls[g_flat] == BLOCKED:
        return fail("A*: goal lies inside an inflated obstacle")
    sx, sy, _ = occupancy.strides
    gi, rem = divmod(g_flat, sx)
    gj, gk = divmod(rem, sy)
    moves = []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                if dx or dy or dz:
                    step = math.sqrt(dx * dx + dy * dy + dz * dz)
                    # a diagonal move needs its axis-aligned components free: no corner cutting
                    sides = tuple(o for o, d in ((dx * sx, dx), (dy * sy, dy), (dz, dz)) if d) if step > 1.0 else ()
                    moves.append((dx * sx + dy * sy + dz, dx, dy, dz, step, step * (1.0 + float(near_cost)), sides))
    w = float(heuristic_weight)
    push, pop = heapq.heappush, heapq.heappop
    si, rem = divmod(s_flat, sx)
    sj, sk = divmod(rem, sy)
    g_score = {s_flat: 0.0}
    parent = {s_flat: -1}
    closed: set[int] = set()
    c2, c3 = math.sqrt(2.0) - 1.0, math.sqrt(3.0) - math.sqrt(2.0)
    e0 = sorted((abs(si - gi), abs(sj - gj), abs(sk - gk)))
    heap = [(w * (e0[2] + c2 * e0[1] + c3 * e0[0]), s_flat)]
    deadline = math.inf if time_budget_ms is None else t_start + time_budget_ms / 1e3
    expanded = 0
    found = False
    while heap:
        _, cur = pop(heap)
        if cur in closed:
            continue
        if cur == g_flat:
            found = True
            break
        closed.add(cur)
        expanded += 1
        if expanded > max_nodes:
            return fail(f"A*: node budget of {max_nodes} expansions exhausted", expanded - 1)
        if not expanded & 127 and time.perf_counter() > deadline:
            return fail(f"A*: time budget of {time_budget_ms:g} ms exhausted after {expanded} expansions", expanded)
        ci, rem = divmod(cur, sx)
        cj, ck = divmod(rem, sy)
        gc = g_score[cur]
        for off, dx, dy, dz, cost, near_cost_step, sides in moves:
            n = cur + off
            c = cls[n]
            if c == 2 or n in closed:
                continue
            if sides and (
                cls[cur + sides[0]] == 2 or cls[cur + sides[1]] == 2 or (len(sides) == 3 and cls[cur + sides[2]] == 2)
            ):
                continue
            ng = gc + (near_cost_step if c else cost)
            old = g_score.get(n)
            if old is not None and ng >= old:
                continue
            g_score[n] = ng
            parent[n] = cur
            ex = abs(ci + dx - gi)
            ey = abs(cj + dy - gj)
            ez = abs(ck + dz - gk)
            hi = max(ex, ey, ez)
            lo = min(ex, ey, ez)
            push(heap, (ng + w * (hi + c2 * (ex + ey + ez - hi - lo) + c3 * lo), n))
    if not found:
        return fail(f"A*: no free path (searched {expanded} cells)", expanded)
    chain = []
    node = g_flat
    while node != -1:
        chain.append(node)
        node = parent[node]
    chain.reverse()
    path = occupancy.flat_to_world(np.asarray(chain, dtype=np.int64))
    path[0] = start
    path[-1] = goal
    if path.shape[0] == 1:
        path = np.stack([start, goal])
    length = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
    return AStarResult(True, path, "", expanded, 1e3 * (time.perf_counter() - t_start), length)
