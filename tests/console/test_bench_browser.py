"""``tiltscan bench console``'s browsers (Debian's chromium driven by Playwright): they stand in
for browsers on other machines, so each of their threads runs below the console's priority."""

import shutil

import pytest

pytest.importorskip("playwright.sync_api")

from console.bench import BROWSER_NICE, _renice_browsers, browser_threads_by_nice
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
