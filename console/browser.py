"""What the console's benchmark and its browser tests share: how chromium is started headless
here, a free local port, and polling for a condition with a deadline."""

from __future__ import annotations

import contextlib
import shutil
import socket
import time

__all__ = ["CHROMIUM_ARGS", "free_port", "open_chromium", "wait_for_text", "wait_until"]

CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
"""Debian's chromium, headless, without a sandbox (root in CI) or a GPU, and quiet on the network."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` now."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def wait_until(predicate, timeout_s: float, what: str, *, poll_s: float = 0.1):
    """Poll ``predicate()`` until it returns something truthy and return that; raise
    AssertionError naming ``what`` after ``timeout_s`` seconds."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def wait_for_text(page, text: str, timeout_s: float = 120.0) -> None:
    """Poll a Playwright ``page`` until it shows ``text``; AssertionError after ``timeout_s``.
    Playwright's own waits poll on animation frames, which a software-rendered 3D page on a
    loaded machine gives too rarely (they time out with the element found)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if page.locator(f"text={text}").count():
            return
        page.wait_for_timeout(250)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {text!r} in the page")


@contextlib.contextmanager
def open_chromium():
    """Debian's chromium, driven by Playwright, for the duration of the block: yields the
    Playwright ``Browser``. Raises RuntimeError naming the fix when chromium is not installed
    (Playwright's own browser download is not used)."""
    from playwright.sync_api import sync_playwright

    executable = shutil.which("chromium")
    if executable is None:
        raise RuntimeError("chromium is not installed (make test installs it: apt-get install chromium)")
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()
