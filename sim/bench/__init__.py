"""``tiltscan bench``: every stage's time beside a reference measured in the same run.

The benchmarks live here, apart from the algorithms they time (``core/`` holds only algorithms):

- :mod:`sim.bench.table`: the ``tiltscan bench`` entry (:func:`~sim.bench.table.bench`), the stage
  table, its rows and their ratios;
- :mod:`sim.bench.perception`: frontier extraction, projection and the map update and filter;
- :mod:`sim.bench.planner`: occupancy updates, EGO replans and trajectory safety;
- :mod:`sim.bench.control`: NMPC solve times per QP solver and horizon, closed-loop tracking;
- :mod:`sim.bench.simulation`: the sonar frame, the physics step and the closed loop.

The reference implementations the perception benchmarks compare against (the literal Algorithm 1
loop, the per-point eq. 6-9 projection, the full open3d filter) stay with their algorithms in
``core/perception``, where the tests use them too. The console's own benchmark
(``tiltscan bench console``) is :mod:`console.bench`: sim never imports the console.
"""
