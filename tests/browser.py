"""Headless Chromium for browser tests: Debian's ``/usr/bin/chromium`` driven by Playwright.

Never downloads a browser. Use it from a test module::

    browser = load_browser_helpers()          # see tests/analysis/test_dashboard_browser.py
    pytestmark = [pytest.mark.browser, browser.needs_chromium]

    def test_x(chromium):                     # a fresh persistent context per module
        page = chromium.new_page()

``chromium`` is provided by :func:`chromium_fixture` (register it with
``chromium = browser.chromium_fixture()`` at module level). Console errors and page errors are
collected on ``page.console_errors``.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator

import pytest

CHROMIUM = os.environ.get("REHAB_CHROMIUM", "/usr/bin/chromium")
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def chromium_available() -> str | None:
    """None when Chromium and Playwright are usable, else the reason to skip."""
    if not (os.path.isfile(CHROMIUM) and os.access(CHROMIUM, os.X_OK)):
        return f"{CHROMIUM} not found (apt-get install chromium)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed"
    return None


_reason = chromium_available()
needs_chromium = pytest.mark.skipif(_reason is not None, reason=_reason or "")


def launch() -> Iterator:
    """Yield a fresh persistent Chromium context (its own user-data-dir), closed afterwards."""
    from playwright.sync_api import sync_playwright

    profile = tempfile.mkdtemp(prefix="rehab-chromium-")
    try:
        with sync_playwright() as p:
            ctx = p.chromium.launch_persistent_context(
                profile,
                executable_path=CHROMIUM,
                headless=True,
                args=ARGS,
                viewport={"width": 1400, "height": 1000},
            )
            try:
                yield ctx
            finally:
                ctx.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)


def new_page(ctx):
    """A page that records console errors and uncaught page errors in ``page.console_errors``."""
    page = ctx.new_page()
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.console_errors = errors
    return page


def chromium_fixture(scope: str = "module"):
    @pytest.fixture(scope=scope)
    def chromium():
        yield from launch()

    return chromium
