"""``planetcal report`` (issue 30, item 3) loaded in a real headless Chromium (Debian's
``chromium`` package, driven by playwright over the DevTools protocol; playwright never
downloads a browser here): no console errors, every image loads, and a screenshot shows
the cards."""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from test_inspect import RUN_ID, truth_catalog
from typer.testing import CliRunner

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _browser_or_skip() -> str:
    if CHROMIUM is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed on CI: `make system-deps` installs it")
        pytest.skip("Debian's chromium is not installed (apt-get install chromium)")
    pytest.importorskip("playwright.sync_api", reason="playwright is in the dev extras")
    return CHROMIUM


def _report(tmp_path: Path, *args: str) -> Path:
    from planetcal.flows.cli import app

    db = truth_catalog(tmp_path)
    out = tmp_path / "site" / "report.html"
    res = CliRunner().invoke(app, ["report", "--db", str(db), "--out", str(out), *args])
    assert res.exit_code == 0, res.output
    return out


def test_report_page_content_without_a_browser(tmp_path: Path) -> None:
    out = _report(tmp_path, "--run", RUN_ID)
    page = out.read_text()
    assert "<script" not in page and "http://" not in page.replace(
        'xmlns="http://www.w3.org/2000/svg"', ""
    )
    assert "https://" not in page  # nothing fetched at view time
    for src in re.findall(r'<img src="([^"]+)"', page):
        assert not src.startswith("/") and (out.parent / src).is_file(), src
    assert page.count('<article class="card') == 2
    assert "too few matches (12 &lt; 30)" in page  # the failed camera says why
    assert "accepted 1" in page and "failed 1" in page and "125 s" in page
    assert page.count("<circle") == 2  # both cameras on the map (the failed one from the catalog)


def test_report_errors_are_one_line(tmp_path: Path) -> None:
    from planetcal.flows.cli import app

    db = truth_catalog(tmp_path)
    res = CliRunner().invoke(app, ["report", "--db", str(db), "--run", "run-x", "--out",
                                   str(tmp_path / "r.html")])  # fmt: skip
    assert res.exit_code == 2 and "error: run 'run-x' is not in the catalog" in res.output
    res = CliRunner().invoke(app, ["report", "--db", str(tmp_path / "none.duckdb")])
    assert res.exit_code == 2 and "error: " in res.output and "Traceback" not in res.output


def test_report_in_headless_chromium(tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    exe = _browser_or_skip()
    out = _report(tmp_path)  # --run latest
    shot = tmp_path / "report.png"
    errors: list[str] = []
    failed: list[str] = []
    with sync_playwright() as p:
        # --no-sandbox: the tests run as root, where Chromium's sandbox refuses to start.
        browser = p.chromium.launch(executable_path=exe, args=["--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("requestfailed", lambda r: failed.append(r.url))
            # Anything but the page's own folder is refused: the page must need no network.
            page.route(re.compile(r"^(?!file://).*"), lambda route: route.abort())
            page.goto(out.resolve().as_uri(), wait_until="load")
            images = page.eval_on_selector_all(
                "img", "els => els.map(e => [e.getAttribute('src'), e.complete, e.naturalWidth])"
            )
            cards = page.locator("article.card").count()
            box = page.locator("#cameras").bounding_box()
            page.screenshot(path=str(shot), full_page=True)
        finally:
            browser.close()
    assert errors == [] and failed == [], (errors, failed)
    assert len(images) >= 3  # overlay and bird's-eye of the accepted camera, overlay of the failed
    assert all(done and width > 0 for _src, done, width in images), images
    assert cards == 2 and box is not None

    import cv2

    img = cv2.imread(str(shot))
    assert img is not None and img.shape[1] == 1280
    # The cards' area of the screenshot is a picture, not a blank page: many distinct
    # colours, and the accepted card's green edge.
    top = int(box["y"])
    area = img[top : top + int(box["height"])]
    assert area.shape[0] > 300
    colours = np.unique(area.reshape(-1, 3) // 16, axis=0)
    assert len(colours) > 200, len(colours)
    green = np.all(np.abs(area.astype(int) - [0x50, 0x98, 0x1A]) < 30, axis=2)
    assert green.sum() > 1000
