"""The cloud as chunks for the views: closed once, never resent, merged, rebuilt, bounded."""

import numpy as np

from console.chunks import ChunkBook
from core.types import Cloud


def _cloud(n, z=-2.0, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    pts[:, 2] = z
    return Cloud(pts, np.zeros(n), np.full(n, 200, np.uint8))


def test_chunks_are_closed_once_and_never_resent():
    book = ChunkBook(min_chunk_points=100, max_wait_s=1.0, merge_every=1000)
    book.add(_cloud(60), t_s=0.0)
    assert book.flush(t_s=0.1) == 0  # too few, too early
    book.add(_cloud(60, seed=1), t_s=0.1)
    assert book.flush(t_s=0.2) == 120
    gen, ops, cursor, reset = book.ops_since(-1, 0)
    assert reset and [o.kind for o in ops] == ["add"] and len(ops[0].points_m) == 120
    assert ops[0].points_m.dtype == np.float32
    book.add(_cloud(10, seed=2), t_s=0.3)
    assert book.flush(t_s=1.4) == 10  # waited long enough
    gen2, ops2, cursor2, reset2 = book.ops_since(gen, cursor)
    assert not reset2 and gen2 == gen and len(ops2) == 1 and len(ops2[0].points_m) == 10
    assert book.ops_since(gen2, cursor2)[1] == []
    assert book.drawn_points == 130


def test_small_chunks_are_merged_and_removals_trigger_a_rebuild():
    book = ChunkBook(min_chunk_points=1, merge_every=3, rebuild_fraction=0.2)
    for i in range(3):
        book.add(_cloud(10, seed=i), t_s=float(i))
        book.flush(t_s=float(i))
    _, ops, _, _ = book.ops_since(-1, 0)
    live = {}
    for o in ops:
        if o.kind == "add":
            live[o.chunk_id] = len(o.points_m)
        else:
            del live[o.chunk_id]
    assert list(live.values()) == [30]  # three small chunks became one
    book.add(None, t_s=4.0, removed=5)
    assert not book.needs_rebuild()
    book.add(None, t_s=4.0, removed=2)
    assert book.needs_rebuild()
    gen = book.generation
    book.rebuild(_cloud(25))
    g, ops, _, reset = book.ops_since(gen, 99)
    assert reset and g == gen + 1 and sum(len(o.points_m) for o in ops) == 25
    assert book.removed_since_rebuild == 0


def test_the_op_log_stays_bounded_and_a_reader_left_behind_gets_the_live_chunks():
    book = ChunkBook(min_chunk_points=1, merge_every=4, max_ops=16)
    gen, _, cursor, _ = book.ops_since(-1, 0)
    first = None
    for i in range(200):
        book.add(_cloud(5, seed=i), t_s=float(i))
        book.flush(t_s=float(i))
        if i == 0:
            first = book.ops_since(gen, cursor)  # a reader that then falls far behind
    assert len(book._ops) <= 16
    g, ops, end, reset = book.ops_since(first[0], first[2])
    assert reset and g == gen and all(o.kind == "add" for o in ops)
    assert sum(len(o.points_m) for o in ops) == book.drawn_points == 200 * 5
    assert book.ops_since(g, end) == (g, [], end, False)  # and it is then up to date
