"""The session's loop driven without its thread: the cloud drawn follows the map, and queued
commands are applied in order when the loop takes them."""

import math

import numpy as np


def test_the_session_cloud_follows_the_map(session):
    session.commands.reset(role="pilot")
    session.apply_commands()
    for _ in range(60):  # 3 s: about 30 sonar frames
        session.tick()
    session.chunks.flush(t_s=session.vehicle.time_s, force=True)
    mapped = len(session.autonomy.cloud())
    assert mapped > 0
    # what was drawn is what entered the map (chunks), give or take what the filter removed since
    assert session.chunks.drawn_points >= mapped * 0.8
    session.publish()
    snap = session.snapshot
    assert snap.points == session.chunks.drawn_points and snap.fan_image is not None
    assert snap.frontier_count == len(session.run_view.frontier)
    assert snap.series["t"].size > 10 and np.isfinite(snap.series["thrust0"][-1])


def test_queued_commands_apply_in_order_and_one_the_loop_refuses_says_why(session):
    c = session.commands
    c.set_speed(2.0, role="pilot")
    c.set_hold_heading(90.0, role="pilot")  # the pool mission has waypoints: refused by the loop, with a warning
    c.set_speed(math.inf, role="pilot")
    assert session.speed == 0.0  # nothing applied before the loop takes the queue
    session.apply_commands()
    assert session.speed == math.inf
    alerts, cursor = session.alerts_since(0)
    assert [a.title for a in alerts][-1] == "Heading" and alerts[-1].level == "warning"
    session.apply_commands()  # the queue is empty now
    assert session.alerts_since(cursor) == ([], cursor)


def test_tick_stats_read_while_the_loop_thread_runs(pool_scenario):
    # what the command line does on Ctrl-C: the stats of a loop that is still ticking
    from console.browser import wait_until
    from console.session import Session

    s = Session(pool_scenario, speed=math.inf)
    s.start()
    try:
        reads = []

        def enough() -> bool:
            reads.append(s.tick_stats())
            return reads[-1]["ticks"] >= 40 and len(reads) >= 200

        wait_until(enough, 120, "40 loop ticks", poll_s=0.0)
    finally:
        s.close()
    counts = [r["ticks"] for r in reads]
    assert counts == sorted(counts)  # each read saw every tick before it, never a torn window
    assert s.errors == []
