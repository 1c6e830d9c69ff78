"""core.native.CompiledPart: a module's compiled part, loaded once per process, with its
fallback said once."""

import logging
import threading

import pytest

from core.native import CodegenError, CompiledPart


def test_a_part_is_loaded_once_and_then_given_as_it_was():
    calls = []

    def load():
        calls.append(1)
        return object()

    part = CompiledPart(load)
    assert not part.decided and part.error is None
    got = [None] * 8

    def take(i):
        got[i] = part.get()

    threads = [threading.Thread(target=take, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and part.decided and part.error is None
    assert all(g is got[0] for g in got) and got[0] is not None
    assert part.prepare() is None and len(calls) == 1


def test_a_part_that_cannot_be_built_gives_none_says_why_and_warns_once(caplog):
    calls = []

    def load():
        calls.append(1)
        raise CodegenError("no C compiler (tried gcc, cc)")

    part = CompiledPart(load, fallback="thing: its numpy path runs (slower)", logger=logging.getLogger("tests.native"))
    with caplog.at_level("WARNING", logger="tests.native"):
        assert part.get() is None
        assert part.get() is None
        assert part.prepare() == "no C compiler (tried gcc, cc)"
    assert len(calls) == 1 and part.decided
    warnings = [r.getMessage() for r in caplog.records]
    assert warnings == ["thing: its numpy path runs (slower): no C compiler (tried gcc, cc)"]
    again = part.fresh()
    assert not again.decided and again.error is None
    with caplog.at_level("WARNING", logger="tests.native"):
        assert again.get() is None
    assert len(calls) == 2 and len(caplog.records) == 2


def test_other_errors_are_not_taken_for_a_missing_compiler():
    def load():
        raise ValueError("a bug in the loader")

    part = CompiledPart(load)
    with pytest.raises(ValueError, match="a bug"):
        part.get()
    assert not part.decided  # asked again next time, not silently degraded
