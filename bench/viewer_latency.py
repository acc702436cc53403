"""Slider change -> redrawn plan + flight in the viewer, measured in a real browser.

Run: ``python bench/viewer_latency.py [--changes N] [--mode MODE] [--screenshot PNG]``. Starts a
viewer server in this process and headless Chromium (W3C WebDriver, ``tests/viewer_helpers.py``),
loads the seed, then makes N slider changes one after another, like a slow drag: the start's north
offset in 2 m steps, then its altitude in 5 m steps. For each change the page itself measures
``performance.now()`` from the change (the slider's ``input`` event) to the flight drawn (two
requests, ``/api/solve`` and ``/api/fly``, sent together, and both drawings); the server's
compute time (the solve, by whichever request came first, and the flight) is read from their
answers. Prints medians and the 90th percentile; the target is a
median of at most 0.3 s (SPEC section 5), and the page's breakdown of where a cycle's time goes.
``--screenshot`` writes the page as a PNG at the end, showing the realistic preset and its
envelope (the README's picture).
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from viewer_helpers import Browser, ViewerThread, browser_binaries  # noqa: E402

TARGET_MEDIAN_S = 0.3
SETTLED = "window.viewer && !viewer.busy && !viewer.pending && viewer.flight !== null"
# One change: set a slider's value as a drag does, and fire its input event.
MOVE = """
const el = document.getElementById(arguments[0]);
el.value = String(arguments[1]);
el.dispatchEvent(new Event("input", {bubbles: true}));
"""
TIMINGS = """
const v = window.viewer;
const p = v.plan.viewer, f = v.flight.viewer;
return {browser_ms: v.cycleMs[v.cycleMs.length - 1], solve_s: p.solve_s + f.solve_s,
        fly_s: f.fly_s, warm: p.warm_started || f.warm_started, outcome: v.flight.outcome,
        parts: v.cycleParts[v.cycleParts.length - 1]};
"""
# The page's breakdown of one cycle (ms, page clock; app.js `cycleParts`), as printed.
PARTS = {
    "plan_answer_ms": "plan answer arrived (solve + its document + transfer)",
    "plan_draw_ms": "plan drawn",
    "flight_answer_ms": "flight answer arrived (+ fly + its document + transfer)",
    "encode_ms": "server JSON encoding (both answers)",
    "read_ms": "body read (both answers)",
    "parse_ms": "JSON.parse (both answers)",
    "flight_draw_ms": "flight drawn",
    "total_ms": "change -> flight drawn",
}


def changes(n: int, vehicle: bool = False) -> list[tuple[str, float]]:
    """N slider moves: north +2 m steps for the first half, then altitude +5 m steps; with
    ``vehicle``, vehicle edits instead (each a new physics): mass +1 t steps, then thrust
    +0.1 MN steps."""
    half = n // 2
    if vehicle:
        out = [("f-vehicle.mass_kg", 181000.0 + 1000.0 * (i + 1)) for i in range(half)]
        return out + [("f-vehicle.max_thrust_n", 6.7e6 + 1e5 * (i + 1)) for i in range(n - half)]
    out = [("f-initial.north_m", 2.0 * (i + 1)) for i in range(half)]
    out += [("f-initial.altitude_m", 550.0 + 5.0 * (i + 1)) for i in range(n - half)]
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--changes", type=int, default=20)
    parser.add_argument("--mode", default="tracking")
    parser.add_argument("--screenshot", type=Path, default=None, metavar="PNG")
    parser.add_argument(
        "--vehicle", action="store_true", help="drag the vehicle's mass and thrust instead"
    )
    args = parser.parse_args()
    found = browser_binaries()
    if isinstance(found, str):
        print(f"viewer_latency: {found}", file=sys.stderr)
        return 2
    viewer = ViewerThread()
    # Tall enough for the envelope under the plots (the screenshot).
    browser = Browser(*found, width_px=1400, height_px=1250)
    try:
        browser.get(viewer.url + "/")
        browser.wait_for(f"return {SETTLED};", 120)
        browser.execute(
            "const m = document.getElementById('mode'); m.value = arguments[0];"
            "m.dispatchEvent(new Event('change'));",
            args.mode,
        )
        browser.wait_for(f"return {SETTLED} && viewer.flight.mode === arguments[0];", 60, args.mode)
        rows = []
        for element, value in changes(args.changes, args.vehicle):
            count = browser.execute("return viewer.cycleMs.length;")
            browser.execute(MOVE, element, value)
            browser.wait_for(
                f"return {SETTLED} && viewer.cycleMs.length > arguments[0];", 60, count
            )
            rows.append(browser.execute(TIMINGS))
        if args.screenshot is not None:
            screenshot(browser, args.screenshot)
    finally:
        browser.close()
        viewer.close()
    report(rows, args.mode, args.vehicle)
    return 0


def screenshot(browser: Browser, path: Path) -> None:
    """The README's picture: the realistic preset (wind, turbulence, sensors, lags) flown with
    tracking, and its coarse envelope in the tracking and pd modes."""
    browser.execute(
        "const p = document.getElementById('preset'); p.value = 'realistic';"
        "p.dispatchEvent(new Event('change'));"
    )
    browser.wait_for(f"return {SETTLED} && viewer.scenario.name === 'realistic';", 60)
    browser.execute(
        "document.getElementById('env-modes').value = 'tracking,pd';"
        "document.getElementById('envelope').click();"
    )
    browser.wait_for("return Number(document.body.dataset.envelopes) > 0;", 300)
    path.write_bytes(browser.screenshot_png())
    print(f"viewer_latency: wrote {path}")


def report(rows: list[dict], mode: str, vehicle: bool = False) -> None:
    browser_s = [r["browser_ms"] / 1e3 for r in rows]
    server_s = [r["solve_s"] + r["fly_s"] for r in rows]
    q90 = statistics.quantiles(browser_s, n=10)[-1]
    what = "vehicle (mass, thrust)" if vehicle else "start (north, altitude)"
    print(f"viewer_latency: {len(rows)} {what} slider changes, mode {mode}, seed scenario")
    print(
        f"  browser (change -> plan + flight drawn): median {statistics.median(browser_s):.3f} s, "
        f"p90 {q90:.3f} s, max {max(browser_s):.3f} s"
    )
    print(
        f"  server compute: solve median {statistics.median(r['solve_s'] for r in rows):.3f} s, "
        f"fly median {statistics.median(r['fly_s'] for r in rows):.3f} s, "
        f"both {statistics.median(server_s):.3f} s"
    )
    print("  where the time goes (medians, ms; the page's clock from the change):")
    for key, label in PARTS.items():
        print(f"    {statistics.median(r['parts'][key] for r in rows):7.1f}  {label}")
    kb = statistics.median(r["parts"]["flight_bytes"] for r in rows) / 1e3
    print(f"    flight answer: {kb:.0f} kB")
    warm = sum(bool(r["warm"]) for r in rows)
    landed = sum(r["outcome"] == "landed" for r in rows)
    print(f"  {warm}/{len(rows)} solves warm-started, {landed}/{len(rows)} flights landed")
    verdict = "meets" if statistics.median(browser_s) <= TARGET_MEDIAN_S else "misses"
    print(f"  target: median <= {TARGET_MEDIAN_S} s: {verdict}")


if __name__ == "__main__":
    raise SystemExit(main())
