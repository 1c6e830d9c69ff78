"""core/timing.py: the timing summaries of every benchmark, and freeze_long_lived."""

import pytest

from core.timing import freeze_long_lived, time_calls, timing_stats


def test_timing_stats_and_time_calls():
    s = timing_stats([3.0, 1.0, 2.0, 10.0])
    assert s["min_ms"] == 1.0 and s["median_ms"] == 2.5 and s["max_ms"] == 10.0 and 3.0 < s["p99_ms"] <= 10.0
    assert timing_stats([])["median_ms"] is None
    assert len(time_calls(lambda: None, repeats=4)) == 4
    with pytest.raises(ValueError, match="repeats"):
        time_calls(lambda: None, repeats=0)


def test_freeze_long_lived_takes_the_living_objects_out_of_the_collector():
    import gc

    try:
        keep = [[i] for i in range(1000)]  # tracked containers alive now
        frozen = freeze_long_lived()
        assert frozen == gc.get_freeze_count() >= len(keep)
        assert not any(keep[0] is o for o in gc.get_objects())  # no longer in any generation
    finally:
        gc.unfreeze()
    assert gc.get_freeze_count() == 0
