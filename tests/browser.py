"""The real browser of the console tests: Debian's Chromium (``apt-get install chromium``)
driven by Playwright, which cannot download a browser of its own here."""
from __future__ import annotations

import os
from contextlib import contextmanager
from typing import Any, Iterator

import pytest

CHROMIUM = "/usr/bin/chromium"
#: headless, and nothing that reaches beyond loopback
ARGS = ["--no-sandbox", "--headless", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync"]


def playwright_or_skip() -> Any:
    """Playwright's sync API; the test is skipped when Chromium or Playwright is absent (call it
    before starting anything the test would have to stop)."""
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is absent (apt-get install chromium)")
    return pytest.importorskip("playwright.sync_api", reason="the playwright package is not installed")


@contextmanager
def chromium(sync_api: Any) -> Iterator[Any]:
    """A launched Chromium, closed on the way out."""
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            yield browser
        finally:
            browser.close()


def log_in(page: Any, url: str, username: str, password: str) -> None:
    """Open the console at ``url`` and submit its login form."""
    page.goto(url)
    page.fill("#username", username)
    page.fill("#password", password)
    page.click("#login-button")
