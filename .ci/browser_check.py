#!/usr/bin/env python3
"""Open a written report's index.html in a real headless browser and check what a reader sees.

    python .ci/browser_check.py REPORT_DIR/index.html [--timeout 60] [--screenshot out.png]

Passes (exit 0, one line ``browser: N images loaded, 0 console errors (T s)``) only if the page
has at least one <img>, every <img> loaded (``complete`` and ``naturalWidth > 0``) and the
browser logged no console error (no SEVERE entry: console.error, an uncaught exception, a
resource that failed to load). Exit 1 on a failed check, 2 when the check cannot run.

Uses Debian's chromium and chromedriver (``bash .ci/install_browser.sh``) through selenium
(``python -m pip install "selenium>=4.20,<5"``). The driver path is passed explicitly, so
Selenium Manager never runs and nothing is downloaded. Runs as root, hence --no-sandbox.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

CHROMIUM = os.environ.get("RACCON_CHROMIUM", "/usr/bin/chromium")
CHROMEDRIVER = os.environ.get("RACCON_CHROMEDRIVER", "/usr/bin/chromedriver")
SELENIUM_REQ = "selenium>=4.20,<5"
FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
         "--window-size=1280,2000", "--no-first-run", "--no-default-browser-check",
         "--disable-extensions", "--disable-background-networking", "--disable-sync",
         "--disable-component-update", "--disable-default-apps", "--mute-audio")

# every <img>, with lazy ones made eager (a headless window would never scroll to them)
IMAGES_JS = """
return Array.from(document.images).map(function (img) {
  return {src: img.getAttribute('src'), url: img.currentSrc || img.src,
          complete: img.complete, width: img.naturalWidth, height: img.naturalHeight};
});
"""
EAGER_JS = "document.querySelectorAll('img[loading=lazy]').forEach(i => { i.loading = 'eager'; });"
ALL_SETTLED_JS = "return Array.from(document.images).every(i => i.complete);"


class SetupError(Exception):
    """The check could not run (not: the page failed it)."""


def _driver(timeout: float) -> Any:
    os.environ.setdefault("SE_OFFLINE", "true")  # belt and braces: Selenium Manager stays off
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError as err:
        raise SetupError(f"selenium is not installed ({err}); "
                         f"python -m pip install '{SELENIUM_REQ}'") from err
    for exe in (CHROMIUM, CHROMEDRIVER):
        if not os.access(exe, os.X_OK):
            raise SetupError(f"{exe} not found; run: bash .ci/install_browser.sh")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in FLAGS:
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    service = Service(executable_path=CHROMEDRIVER, log_output=os.devnull)
    try:
        driver = webdriver.Chrome(service=service, options=opts)
    except Exception as err:  # selenium wraps start-up failures in many types
        raise SetupError(f"could not start {CHROMIUM} through {CHROMEDRIVER}: {err}") from err
    driver.set_page_load_timeout(timeout)
    return driver


def check(html: Path, timeout: float, screenshot: Path | None) -> tuple[list[str], int, int]:
    """(failures, images loaded, console errors) of the page ``html``."""
    driver = _driver(timeout)  # first: it reports a missing selenium as a SetupError
    failures: list[str] = []
    try:
        from selenium.common.exceptions import TimeoutException
        from selenium.webdriver.support.ui import WebDriverWait

        try:
            driver.get(html.resolve().as_uri())  # returns after the load event
        except TimeoutException:
            failures.append(f"the page did not finish loading in {timeout:g} s")
        driver.execute_script(EAGER_JS)
        try:
            WebDriverWait(driver, timeout, poll_frequency=0.1).until(
                lambda d: d.execute_script(ALL_SETTLED_JS))
        except TimeoutException:
            pass  # the images still loading are reported below
        images = driver.execute_script(IMAGES_JS) or []
        logs = driver.get_log("browser")
        if screenshot is not None:
            driver.save_screenshot(str(screenshot))
    finally:
        driver.quit()

    if not images:
        failures.append("the page has no <img> at all")
    bad = [i for i in images if not (i["complete"] and i["width"] > 0)]
    for img in bad:
        why = "still loading" if not img["complete"] else "failed to load (naturalWidth 0)"
        failures.append(f"<img src={img['src']!r}> {why}: {img['url']}")
    errors = [e for e in logs if e.get("level") == "SEVERE"]
    for e in errors:
        failures.append(f"console error: {e.get('message', e)}")
    return failures, len(images) - len(bad), len(errors)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("html", type=Path, help="the report's index.html")
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds for load (default 60)")
    ap.add_argument("--screenshot", type=Path, help="also save a PNG of the page here")
    args = ap.parse_args(argv)
    if not args.html.is_file():
        print(f"browser check: no such file: {args.html}", file=sys.stderr)
        return 2
    t0 = time.monotonic()
    try:
        failures, loaded, errors = check(args.html, args.timeout, args.screenshot)
    except SetupError as err:
        print(f"browser check: cannot run: {err}", file=sys.stderr)
        return 2
    took = time.monotonic() - t0
    if failures:
        print(f"browser check FAILED for {args.html} ({took:.1f} s):", file=sys.stderr)
        for f in failures:
            print(f"  - {f}", file=sys.stderr)
        print(f"browser: {loaded} images loaded, {errors} console errors", file=sys.stderr)
        return 1
    print(f"browser: {loaded} images loaded, {errors} console errors ({took:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
