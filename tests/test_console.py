"""The operator console in a real browser (Playwright driving Debian's chromium) on a five-device lab.

Playwright cannot download its own browsers here; scripts/setup installs
Debian's `chromium`, passed to Playwright as its executable. Without either, the
browser tests are skipped and say why. `HANDLE_CONSOLE_SCREENSHOT=docs/console.png`
keeps the screenshot taken while the run records.
"""

from __future__ import annotations

import json
import os
import shutil
import urllib.error
import urllib.request

import pytest

from acq_console.watch import run_verdict
from replay.lab import LocalLab
from tests.support.zenoh_router import Proc, free_port

pytestmark = pytest.mark.slow

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--headless", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
DEVICES = ("cyberglove", "polhemus", "rubik", "sensing_can", "tekscan")


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    with LocalLab(str(tmp_path_factory.mktemp("console-lab")), session="console") as lab:
        yield lab


@pytest.fixture(scope="module")
def console(lab, tmp_path_factory):
    port = free_port()
    p = Proc(["console", "--connect", lab.endpoint, "--http", f"127.0.0.1:{port}"],
             str(tmp_path_factory.mktemp("console") / "console.log"))
    try:
        p.wait_log("operator console on", timeout=30)
        yield f"http://127.0.0.1:{port}/"
    finally:
        p.close()


@pytest.fixture
def browser():
    sync_api = pytest.importorskip("playwright.sync_api", reason="the browser tests need the 'playwright' package")
    if not os.access(CHROMIUM, os.X_OK):
        pytest.skip(f"the browser tests need Debian's chromium at {CHROMIUM} (scripts/setup installs it)")
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


def _post(url: str, body: dict, headers: dict | None = None) -> tuple[int, dict]:
    req = urllib.request.Request(url, data=json.dumps(body).encode(), method="POST",
                                 headers={"Content-Type": "application/json", **(headers or {})})
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def test_console_runs_a_session_in_the_browser(lab, console, browser, tmp_path):
    from playwright.sync_api import expect

    page = browser.new_page(viewport={"width": 1500, "height": 900})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("requestfailed", lambda r: errors.append(f"request failed: {r.url}") if "/api/events" not in r.url else None)
    page.goto(console)

    rows = page.locator("#clients tbody tr")
    expect(rows).to_have_count(5, timeout=20_000)
    assert sorted(rows.evaluate_all("rs => rs.map(r => r.dataset.client)")) == list(DEVICES)
    for d in DEVICES:
        expect(page.locator(f'#clients tr[data-client="{d}"] td').nth(2)).to_have_text("idle", timeout=10_000)
    expect(page.get_by_role("button", name="Stop")).to_be_disabled()

    page.get_by_label("Run name").fill("pour")
    page.get_by_role("button", name="Start").click()
    expect(page.locator("#message")).to_contain_text("run 1 'pour' running", timeout=30_000)
    expect(page.locator("#run-line")).to_contain_text("run 1 'pour'", timeout=10_000)
    for d in DEVICES:  # every device recording, and its live plots drawn
        expect(page.locator(f'#clients tr[data-client="{d}"] td').nth(2)).to_have_text("recording", timeout=15_000)
        page.wait_for_function("sel => [...document.querySelectorAll(sel)].length > 0 && [...document.querySelectorAll(sel)]"
                               ".every(c => Number(c.dataset.samples || 0) >= 10)",
                               arg=f'#clients tr[data-client="{d}"] canvas', timeout=15_000)

    page.get_by_label("Note").fill("cube slipped at 3 s")
    page.get_by_role("button", name="Note").click()
    expect(page.locator("#message")).to_have_text("note added to run 1", timeout=15_000)
    expect(page.locator("#events")).to_contain_text("note on run 1: cube slipped at 3 s", timeout=10_000)
    shot = tmp_path / "console.png"
    page.screenshot(path=str(shot), full_page=True)
    if os.environ.get("HANDLE_CONSOLE_SCREENSHOT"):
        shutil.copy(shot, os.environ["HANDLE_CONSOLE_SCREENSHOT"])

    page.get_by_role("button", name="Stop").click()
    expect(page.locator("#message")).to_contain_text("run 1 stopped", timeout=30_000)
    row = page.locator('#runs tr[data-run="1"]')
    expect(row.locator(".verdict")).to_have_text(_one_of("complete", "incomplete"), timeout=10_000)
    expect(row).to_contain_text("cube slipped at 3 s")
    # the verdict shown is the run's, as judged from the coordinator's record of it
    done = next(r for r in lab.coordinator.status()["recent_runs"] if r["number"] == 1)
    expect(row.locator(".verdict")).to_have_text(run_verdict(done)["verdict"])
    expect(page.locator("#run-line")).to_have_text("no run in progress")
    assert not errors, errors


def test_commands_from_another_origin_or_malformed_are_refused(lab, console):
    status, doc = _post(console + "api/note", {"text": "x"}, {"Origin": "http://elsewhere.example"})
    assert status == 403 and "only from this console's page" in doc["error"]
    status, doc = _post(console + "api/run/start", {"name": "../etc"})
    assert status == 400 and "path separator" in doc["error"]
    status, doc = _post(console + "api/run/stop", {})
    assert status == 409 and "no run is in progress" in doc["error"]
    status, doc = _post(console + "api/note", {"text": ""})
    assert status == 400 and "empty" in doc["error"]
    status, doc = _post(console + "api/nothing", {})
    assert status == 404


def _one_of(*words: str):
    import re

    return re.compile("^(" + "|".join(map(re.escape, words)) + ")$")
