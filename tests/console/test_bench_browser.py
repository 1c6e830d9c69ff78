"""``tiltscan bench console``'s browsers (Debian's chromium driven by Playwright): they stand in
for browsers on other machines, so each of their threads runs below the console's priority."""

import shutil

import pytest

pytest.importorskip("playwright.sync_api")

from console.bench import (
    BROWSER_NICE,
    _own_autogroup,
    _renice_browsers,
    browser_autogroups_by_nice,
    browser_threads_by_nice,
)
from console.browser import open_chromium

pytestmark = [pytest.mark.slow, pytest.mark.serial]


@pytest.mark.skipif(shutil.which("chromium") is None, reason="needs Debian's chromium (make test installs it)")
def test_every_thread_of_every_browser_process_is_reniced():
    with open_chromium() as browser:
        page = browser.new_page()
        page.set_content("<canvas id=c></canvas><script>document.getElementById('c').getContext('webgl')</script>")
        page.wait_for_timeout(500)  # the GPU process and its threads
        before = browser_threads_by_nice()
        assert sum(before.values()) > 10  # a browser is many threads in several processes
        changed = _renice_browsers()
        after = browser_threads_by_nice()
        # not only the processes' main threads: every one, those chromium raised above 0 too
        assert after == {BROWSER_NICE: sum(after.values())}, after
        assert changed >= sum(n for nice, n in before.items() if nice != BROWSER_NICE) > 0


def _autogroup_nice() -> int:
    with open("/proc/self/autogroup", encoding="utf-8") as fh:
        return int(fh.read().split()[2])


@pytest.mark.skipif(shutil.which("chromium") is None, reason="needs Debian's chromium (make test installs it)")
@pytest.mark.skipif(_own_autogroup() is None, reason="the kernel has no autogroups (no /proc/self/autogroup)")
def test_the_browsers_scheduling_group_is_reniced_and_the_consoles_is_not():
    own_nice = _autogroup_nice()
    with open_chromium() as browser:
        page = browser.new_page()
        page.set_content("<p>x</p>")
        page.wait_for_timeout(300)
        before = browser_autogroups_by_nice()
        assert before, "no chromium process with an autogroup"
        # Playwright starts chromium in a session of its own: its group is not the console's
        assert _own_autogroup() not in before
        _renice_browsers()
        after = browser_autogroups_by_nice()
        assert set(after) == set(before)
        assert set(after.values()) == {BROWSER_NICE}, after
    assert _autogroup_nice() == own_nice  # the console's own group is left as it was
