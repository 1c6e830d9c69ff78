"""The speed table, its check, and the pace the loop keeps."""

import math
import threading
import time

import pytest

from console.cli import build_parser
from console.session.pacing import DEFAULT_SPEED, SPEEDS, Pacer, TickTimes, check_speed


def test_speed_is_checked():
    with pytest.raises(ValueError, match="speed"):
        check_speed(-1.0)
    with pytest.raises(ValueError, match="speed"):
        check_speed(math.nan)
    with pytest.raises(ValueError, match="speed"):
        check_speed(True)
    assert check_speed(2) == 2.0 and check_speed(math.inf) == math.inf


def test_the_command_line_offers_the_session_speeds():
    parser = build_parser()
    assert parser.parse_args(["console"]).speed == DEFAULT_SPEED
    for name in SPEEDS:
        assert parser.parse_args(["console", "--speed", name]).speed == name
    with pytest.raises(SystemExit):
        parser.parse_args(["console", "--speed", "3x"])


def test_the_pace_counts_from_an_anchor_and_restarts_when_far_behind():
    p = Pacer()
    assert p.restarted
    assert p.deadline(100.0, 5.0, 2.0) == 100.0  # the anchor: due now
    assert not p.restarted
    assert p.deadline(100.1, 6.0, 2.0) == pytest.approx(100.5)  # 1 s of vehicle time at 2x
    assert p.deadline(102.0, 6.5, 2.0) is None  # 1.25 s behind: pace from now
    assert p.deadline(102.0, 7.0, 2.0) == pytest.approx(102.25)
    p.restart()
    assert p.restarted and p.deadline(200.0, 7.0, 1.0) == 200.0


def test_tick_stats_read_from_another_thread_while_ticks_are_added():
    # The command line reads the stats on Ctrl-C while the loop thread adds ticks: iterating the
    # deques as they grew raised "RuntimeError: deque mutated during iteration".
    ticks = TickTimes(maxlen=20_000)
    added = 60_000  # three times the window: the deques also drop their oldest as they grow
    done = threading.Event()

    def loop() -> None:
        for i in range(added):
            ticks.add(float(i), i + 0.002, 0.05 * i)
            if i % 64 == 0:
                time.sleep(0)  # hand the interpreter to the reader now and then, as a tick does
        done.set()

    thread = threading.Thread(target=loop)
    thread.start()
    reads = 0
    try:
        while not done.is_set() or reads < 50:
            stats = ticks.stats(budget_ms=50.0)
            assert stats["ticks"] == 0 or stats["median_ms"] == pytest.approx(2.0, abs=1e-6)
            reads += 1
    finally:
        thread.join()
    assert ticks.stats(budget_ms=50.0)["ticks"] == 20_000
    ms, wall_s = ticks.copy()
    assert len(ms) == len(wall_s) == 20_000 and wall_s[-1] == pytest.approx(added - 1 + 0.002)


def test_a_speed_choice_is_one_of_the_table_by_name():
    from console.session.pacing import speed_of_choice

    assert speed_of_choice("2x") == 2.0 and speed_of_choice("max") == math.inf
    for bad in ("bogus", "2", 2.0, None, True):
        with pytest.raises(ValueError, match=r"speed: must be one of \['pause'"):
            speed_of_choice(bad)


def test_the_slowest_ticks_of_a_window_say_where_their_time_went():
    ticks = TickTimes(maxlen=1000, detail_maxlen=100)
    for i in range(200):  # 2 ms ticks, every 40th 60 ms in the planner, and one that waited
        slow = i % 40 == 0
        ms = 60.0 if slow else 2.0
        cpu = 10.0 if i == 120 else ms
        ticks.add(float(i), i + ms / 1e3, 0.05 * i, cpu_ms=cpu, stages_ms={"planner": ms - 1.0, "nmpc": 0.5})
    stats = ticks.stats(budget_ms=50.0, since_wall_s=100.0)
    slowest = stats["slowest"]
    assert len(slowest) == 5 and stats["over_budget"] == 2  # ticks 120 and 160 (0, 40, 80: before the window)
    assert [s["ms"] for s in slowest[:3]] == [60.0, 60.0, 2.0]
    assert slowest[0]["stages_ms"] == {"planner": 59.0}  # stages under 1 ms left out
    assert sorted(s["cpu_ms"] for s in slowest[:2]) == [10.0, 60.0]  # the one that waited shows it
    # the detail is kept for the last ticks only: an older window has none
    assert ticks.stats(budget_ms=50.0, until_wall_s=50.0)["slowest"] == []
