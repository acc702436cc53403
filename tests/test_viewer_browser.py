"""The viewer's page in a real browser (headless Chromium): it loads, draws a solved and flown
landing, and redraws a new one when a slider is dragged.

Skipped with a reason when Chromium or chromedriver is missing, unless
``STARSHIP_MJ_REQUIRE_BROWSER=1`` (CI, ``.ci/run``), where that is a failure.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
from viewer_helpers import Browser, ViewerThread, browser_binaries, browser_required

# The page's state, read in the browser: cycles completed, the drawn t_f, the slider's value, the
# flight's start, and a fingerprint of the path canvas's pixels.
PAGE_STATE = """
const v = window.viewer, tf = document.getElementById("tf");
const slider = document.getElementById("f-initial.north_m");
return {cycles: Number(document.body.dataset.cycles), busy: v.busy, pending: v.pending,
        tf: tf ? tf.textContent : null, status: document.getElementById("status").textContent,
        error: document.getElementById("status").className === "error",
        slider: slider ? Number(slider.value) : null,
        flown_north: v.flight ? v.flight.initial_state.north_m : null,
        outcome: document.getElementById("outcome") ? document.getElementById("outcome").textContent : null,
        canvas: document.getElementById("path").toDataURL()};
"""
# The page has drawn the answer to its latest change: nothing in flight or waiting, a flight drawn.
SETTLED = "window.viewer && !viewer.busy && !viewer.pending && viewer.flight !== null"
# Seconds for the first cycle (a cold solve and the NLP build on a busy 2-core machine) and later.
FIRST_DRAW_TIMEOUT_S = 120.0


@pytest.fixture
def browser() -> Iterator[Browser]:
    found = browser_binaries()
    if isinstance(found, str):
        if browser_required():
            pytest.fail(f"browser test required (STARSHIP_MJ_REQUIRE_BROWSER=1): {found}")
        pytest.skip(found)
    b = Browser(*found)
    yield b
    b.close()


@pytest.fixture
def viewer() -> Iterator[ViewerThread]:
    v = ViewerThread()
    yield v
    v.close()


def test_slider_drag_redraws_the_landing(browser: Browser, viewer: ViewerThread):
    browser.get(viewer.url + "/")
    browser.wait_for(f"return {SETTLED};", FIRST_DRAW_TIMEOUT_S)
    before = browser.execute(PAGE_STATE)
    assert not before["error"], before["status"]
    assert before["outcome"] == "landed" and before["flown_north"] == 0.0
    assert before["tf"] == "8.8465"  # the seed's t_f (8.84650 s), as drawn

    browser.drag(browser.element('[id="f-initial.north_m"]'), 12)
    browser.wait_for(
        f"return {SETTLED} && Number(document.body.dataset.cycles) > arguments[0] && "
        "viewer.flight.initial_state.north_m === "
        "Number(document.getElementById('f-initial.north_m').value);",
        FIRST_DRAW_TIMEOUT_S,
        before["cycles"],
    )
    after = browser.execute(PAGE_STATE)
    assert not after["error"], after["status"]
    assert after["slider"] > 0.0  # dragged to the right: the pad is now south of the start
    assert after["flown_north"] == after["slider"]
    assert after["tf"] != before["tf"] and after["canvas"] != before["canvas"]
    png = browser.screenshot_png()
    assert png.startswith(b"\x89PNG") and len(png) > 10_000

    # Two changes at once (as a fast drag): the first cycle's flight is dropped before it runs,
    # so three jobs run (two solves, one flight) instead of four, and the second change is flown.
    # The test holds the server's job slot until the page has dropped that flight and the
    # hang-up has reached the server's socket: else, on a loaded machine, the server may start
    # the flight before the browser's network process has closed its connection.
    jobs, cycles = viewer.session.jobs_run, browser.execute(PAGE_STATE)["cycles"]
    hung_up = viewer.hung_up_connections()
    assert viewer.session._job.acquire(timeout=FIRST_DRAW_TIMEOUT_S)
    try:
        browser.execute(
            "const el = document.getElementById('f-initial.north_m');"
            "for (const v of [el.value - 4, el.value - 8]) {"
            "  el.value = String(v); el.dispatchEvent(new Event('input', {bubbles: true})); }"
        )
        browser.wait_for("return viewer.busy && viewer.pending;", FIRST_DRAW_TIMEOUT_S)
        end = time.monotonic() + FIRST_DRAW_TIMEOUT_S
        while viewer.hung_up_connections() <= hung_up:
            assert time.monotonic() < end, "the dropped flight's connection never closed"
            time.sleep(0.02)
    finally:
        viewer.session._job.release()
    browser.wait_for(
        f"return {SETTLED} && Number(document.body.dataset.cycles) >= arguments[0] + 2;",
        FIRST_DRAW_TIMEOUT_S,
        cycles,
    )
    moved = browser.execute(PAGE_STATE)
    assert moved["flown_north"] == moved["slider"] == after["slider"] - 8
    assert viewer.session.jobs_run - jobs == 3 and viewer.session.jobs_dropped >= 1
    after = moved

    # The controller selector (its options are the library's modes) flies the same plan again.
    browser.click(browser.element("#mode"))
    browser.click(browser.element('#mode option[value="open-loop"]'))
    browser.wait_for(f"return {SETTLED} && viewer.flight.mode === 'open-loop';", 60)
    flown = browser.execute(PAGE_STATE)
    assert flown["tf"] == after["tf"] and flown["canvas"] != after["canvas"]


# The centre of envelope cell (column, row) of the first (plan) panel, from the canvas's centre
# in CSS pixels: the page's own layout function, so the test clicks where the page drew.
CELL_OFFSET = """
const canvas = document.getElementById("env"), r = canvas.getBoundingClientRect();
const p = envelopeLayout(canvas)[0], i = arguments[0], j = arguments[1];
const px = p.x0 + (i + 0.5) * p.cw, py = p.y0 + (p.ny - 1 - j + 0.5) * p.ch;
const k = r.width / canvas.width;
return [(px - canvas.width / 2) * k, (py - canvas.height / 2) * k];
"""


def test_envelope_is_drawn_and_a_click_moves_the_start(browser: Browser, viewer: ViewerThread):
    browser.get(viewer.url + "/")
    browser.wait_for(f"return {SETTLED};", FIRST_DRAW_TIMEOUT_S)
    # A 3 x 2 grid flown in one mode (small: the sweep's cost is the test's).
    browser.execute(
        "document.getElementById('env-x').value = 'altitude_m=500:600:3';"
        "document.getElementById('env-y').value = 'v_up_m_s=-130:-115:2';"
        "document.getElementById('env-modes').value = 'tracking';"
    )
    before = browser.execute("return document.getElementById('env').toDataURL();")
    browser.click(browser.element("#envelope"))
    browser.wait_for("return Number(document.body.dataset.envelopes) > 0;", FIRST_DRAW_TIMEOUT_S)
    env = browser.execute(
        "return {doc: viewer.envelope, status: document.getElementById('env-status').textContent,"
        " error: document.getElementById('env-status').className === 'error',"
        " canvas: document.getElementById('env').toDataURL()};"
    )
    assert not env["error"], env["status"]
    doc = env["doc"]
    assert doc["x"]["values"] == [500.0, 550.0, 600.0] and doc["y"]["values"] == [-130.0, -115.0]
    assert list(doc["landed"]) == ["tracking"] and env["canvas"] != before
    assert all(all(row) for row in doc["feasible"])  # within 50 m and 8 m/s of the seed

    # Clicking cell (column 2, row 0) sets the start there, and the landing is solved again.
    cycles = browser.execute("return Number(document.body.dataset.cycles);")
    dx, dy = browser.execute(CELL_OFFSET, 2, 0)
    browser.click_at(browser.element("#env"), dx, dy)
    browser.wait_for(
        f"return {SETTLED} && Number(document.body.dataset.cycles) > arguments[0];",
        FIRST_DRAW_TIMEOUT_S,
        cycles,
    )
    flown = browser.execute("return viewer.flight.initial_state;")
    assert flown["altitude_m"] == 600.0 and flown["v_up_m_s"] == -130.0
    shown = browser.execute("return document.getElementById('f-initial.altitude_m').value;")
    assert float(shown) == 600.0


def test_mpc_replans_are_drawn_and_played(browser: Browser, viewer: ViewerThread):
    browser.get(viewer.url + "/")
    browser.wait_for(f"return {SETTLED};", FIRST_DRAW_TIMEOUT_S)
    tracked = browser.execute(PAGE_STATE)
    # The budget's latency (as the form's mpc.latency field would set it): with the measured
    # one a loaded machine may adopt no re-plan at all, and there would be nothing to draw.
    browser.execute("viewer.scenario.mpc.latency = 'budget';")
    browser.click(browser.element("#mode"))
    browser.click(browser.element('#mode option[value="mpc"]'))
    browser.wait_for(f"return {SETTLED} && viewer.flight.mode === 'mpc';", FIRST_DRAW_TIMEOUT_S)
    flown = browser.execute(
        PAGE_STATE.replace(
            "return {",
            "return {replans: viewer.flight.replans.length, adopted: viewer.flight.replan.adopted,"
            " shown: document.getElementById('replans') ? "
            "document.getElementById('replans').textContent : null,",
        )
    )
    assert not flown["error"], flown["status"]
    assert flown["replans"] == flown["adopted"] > 0
    assert browser.execute("return viewer.flight.replan.latency;") == "budget"
    assert flown["shown"].startswith(f"{flown['adopted']}/")  # "k/n re-plans adopted, ..."
    assert flown["canvas"] != tracked["canvas"]
    # Playback runs the flight's time forward and ends by itself.
    browser.click(browser.element("#play"))
    browser.wait_for("return viewer.playT !== null && viewer.playT > 0;", 10)
    browser.wait_for("return viewer.playT === null;", 60)
