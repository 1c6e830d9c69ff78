"""Settings for the whole suite.

Hypothesis's per-example deadline is a wall-clock assert: on a loaded 2-core machine a correct
example can take longer than 200 ms. No test here asserts a wall-clock time, so the deadline is
off for every property test (speed is measured by ``tiltscan bench``)."""

from hypothesis import settings

settings.register_profile("tiltscan", deadline=None)
settings.load_profile("tiltscan")
