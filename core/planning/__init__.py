"""Obstacle-aware local planning on the sonar cloud (paper section 3.2, Table 4; EGO-Planner).

- :mod:`.occupancy`: the incremental occupancy / inflation grid built from the filtered cloud;
- :mod:`.astar`: budgeted 3D A* on it;
- :mod:`.bspline`: uniform cubic B-splines (evaluation, derivatives, fitting);
- :mod:`.ego`: the EGO method (guide pairs, L-BFGS, rebound, time reallocation);
- :mod:`.replan`: the replanning policy and the stage's ``Planner.step()``.
"""

from core.planning.astar import AStarResult, astar
from core.planning.bspline import UniformBSpline
from core.planning.ego import EgoPlanner, PlanResult
from core.planning.occupancy import Occupancy
from core.planning.replan import Planner

__all__ = ["AStarResult", "EgoPlanner", "Occupancy", "PlanResult", "Planner", "UniformBSpline", "astar"]
