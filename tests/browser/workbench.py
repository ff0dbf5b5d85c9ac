#!/usr/bin/env python3
"""The workbench (issue 11) in a real headless Chromium against a live `raceline serve`.

Loads the page, uploads Monza, checks the lap time shown equals the REST answer for the same
request, zooms into a corner, drags control points and checks the edited lap time equals
/v1/evaluate of the edited spline (and that a line pushed off the track is highlighted),
re-optimizes a section and checks the control points away from it did not move, compares
TUM's line, uploads a broken file and checks the service's error is shown, and fails on any
JavaScript error, console error or failed request not expected by the step. Saves
screenshots and the measured timings (median over the drags) under --out.

Loopback only; every wait is bounded, and the whole run is cut off after --timeout-s.

    python3 tests/browser/workbench.py --bin target/release/raceline --out docs/workbench
"""

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request

from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.action_chains import ActionChains
from selenium.webdriver.common.actions.wheel_input import ScrollOrigin
from selenium.webdriver.common.by import By

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))


class Failed(Exception):
    pass


def check(condition, what):
    if not condition:
        raise Failed(what)
    print(f"  ok: {what}")


def free_ports(n):
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def post(base, path, body, content_type="application/json"):
    data = body if isinstance(body, bytes) else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, headers={"content-type": content_type})
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def wait_for(driver, script, what, timeout_s=60, refusal_expected=False):
    """Poll `script` (a JS expression) until it is truthy; its value. Fails at once when the
    page shows an error it was not expected to."""
    end = time.time() + timeout_s
    while time.time() < end:
        value = driver.execute_script(f"return ({script});")
        if value:
            return value
        if not refusal_expected:
            shown = driver.execute_script(
                "const e = document.getElementById('error'); return e.hidden ? null : e.textContent")
            if shown:
                raise Failed(f"the page shows an error while waiting for {what}: {' '.join(shown.split())}")
        time.sleep(0.05)
    raise Failed(f"timed out after {timeout_s} s waiting for {what} ({script})")


class Console:
    """The browser's console, drained step by step: any SEVERE entry fails the step unless the
    step expects it (a substring of its message)."""

    def __init__(self, driver):
        self.driver = driver

    def drain(self, step, expected=()):
        entries = self.driver.get_log("browser")
        bad = [e for e in entries if e["level"] == "SEVERE"
               and not any(x in e["message"] for x in expected)]
        errors = self.driver.execute_script("return window.workbench.errors.splice(0)")
        found = [e["message"] for e in bad] + errors
        check(not found, f"{step}: no console error or failed request "
                         f"({len(found)}: {found[:3]}{' …' if len(found) > 3 else ''})")
        return entries


def start_browser(width, height):
    options = webdriver.ChromeOptions()
    options.binary_location = os.environ.get("CHROMIUM", "/usr/bin/chromium")
    for arg in ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic",
                "--no-first-run", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--disable-extensions",
                "--disable-dev-shm-usage", f"--window-size={width},{height}",
                f"--user-data-dir={tempfile.mkdtemp(prefix='raceline-chromium-')}"]:
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    service = Service(os.environ.get("CHROMEDRIVER", "/usr/bin/chromedriver"))
    driver = webdriver.Chrome(service=service, options=options)
    driver.set_page_load_timeout(30)
    driver.set_script_timeout(30)
    # the viewport itself at width × height (the window has borders even headless)
    inner = driver.execute_script("return [window.innerWidth, window.innerHeight]")
    driver.set_window_size(2 * width - inner[0], 2 * height - inner[1])
    return driver


def shot(driver, out, name, element_id=None):
    path = os.path.join(out, f"{name}.png")
    if element_id:
        element = driver.find_element(By.ID, element_id)
        driver.execute_script("arguments[0].scrollIntoView({block: 'center'})", element)
        element.screenshot(path)
    else:
        driver.save_screenshot(path)
    print(f"  screenshot {path}")


def form_request(driver):
    """The vehicle and options the form holds, as the page sends them (defaults shown)."""
    return driver.execute_script("""
        const out = {vehicle: {}, options: {}};
        for (const i of document.querySelectorAll('#params input, #params select')) {
          if (i.value.trim() === '') continue;
          const t = i.dataset.type;
          out[i.dataset.section][i.dataset.name] = (t === 'number' || t === 'integer') ? Number(i.value) : i.value;
        }
        return out;""")


def run(args):
    tracks = os.environ.get("RACELINE_TRACKS", os.path.join(REPO, "..", "shared", "tracks"))
    monza = os.path.join(tracks, "Monza.csv")
    peer = os.path.join(tracks, "..", "peer", "Monza", "iqp.csv")
    monza_csv = open(monza).read()
    os.makedirs(args.out, exist_ok=True)
    http_port, grpc_port = free_ports(2)
    base = f"http://127.0.0.1:{http_port}"
    # the default cache: every upload and drag of the test is a new request, so a miss; the
    # page's edits name the track by its hash (the track store is part of the cache's budget)
    server = subprocess.Popen(
        [args.bin, "serve", "--http", f"127.0.0.1:{http_port}", "--grpc", f"127.0.0.1:{grpc_port}",
         "--cache-mb", str(args.cache_mb)],
        stdout=subprocess.DEVNULL, stderr=open(os.path.join(tempfile.gettempdir(), "workbench-server.log"), "w"),
        env={**os.environ, "RUST_LOG": "warn"})
    driver = None
    try:
        for _ in range(300):
            try:
                urllib.request.urlopen(base + "/healthz", timeout=1)
                break
            except OSError:
                time.sleep(0.1)
        else:
            raise Failed("raceline serve did not come up within 30 s")
        driver = start_browser(args.width, args.height)
        console = Console(driver)
        timings = {"machine": args.machine}

        print("page")
        driver.get(base + "/")
        wait_for(driver, "document.getElementById('status').textContent.startsWith('ready')", "the form")
        fields = driver.execute_script("return document.querySelectorAll('#params input, #params select').length")
        schema = json.load(urllib.request.urlopen(base + "/openapi.json", timeout=10))["components"]["schemas"]
        check(fields == len(schema["Vehicle"]["properties"]) + len(schema["Options"]["properties"]) - 4,
              f"the form has one input per schema field ({fields})")
        label = driver.execute_script("return document.querySelector(\"label[for='f-vehicle-accel_mps2']\").textContent")
        check(label == "accel_mps2 (m/s²)", f"labels carry the unit ({label!r})")
        console.drain("page")

        print("upload Monza")
        driver.find_element(By.ID, "track-file").send_keys(os.path.abspath(monza))
        wait_for(driver, "window.workbench.timings.load_to_line_ms.length === 1", "the optimized line")
        load_ms = driver.execute_script("return window.workbench.timings.load_to_line_ms[0]")
        shown = driver.find_element(By.ID, "lap-time")
        request = form_request(driver)
        query = "&".join(f"{k}={v}" for sec in ("vehicle", "options") for k, v in request[sec].items())
        status, rest = post(base, f"/v1/optimize?{query}", monza_csv.encode(), "text/csv")
        check(status == 200, "REST optimizes the same request")
        check(float(shown.get_attribute("data-lap-time-s")) == rest["metrics"]["lap_time_s"],
              f"the lap time shown equals REST's ({shown.text} vs {rest['metrics']['lap_time_s']})")
        check(shown.text == f"{rest['metrics']['lap_time_s']:.3f} s", "and is printed to the ms")
        drawn = driver.execute_script("return document.querySelectorAll('#map .line path.speed').length")
        check(drawn >= 8, f"the line is drawn in speed colours ({drawn} bins)")
        check(driver.execute_script("return document.querySelectorAll('#map .start line').length") == 1,
              "the start line is marked")
        table = driver.execute_script(
            "return document.querySelector(\"#metrics-table tr[data-metric='lap_time_s']\").textContent")
        check(f"{rest['reference']['metrics']['lap_time_s']:.3f}" in table, "the metrics table has the reference line")
        console.drain("upload")
        shot(driver, args.out, "workbench")
        shot(driver, args.out, "map", "map-wrap")
        shot(driver, args.out, "profiles", "profile")

        print("hover")
        profile = driver.find_element(By.ID, "profile")
        ActionChains(driver).move_to_element_with_offset(profile, 100, 0).perform()
        readout = driver.find_element(By.ID, "readout").text
        check("optimized" in readout and "reference" in readout, "hovering the profile reads out both lines")

        print("zoom into a corner")
        apex = driver.execute_script("""
            const p = window.workbench.result.path; let best = 0;
            for (let i = 0; i < p.kappa_radpm.length; i++) if (Math.abs(p.kappa_radpm[i]) > Math.abs(p.kappa_radpm[best])) best = i;
            return best;""")
        width0 = driver.execute_script("return window.workbench.view.w")
        driver.execute_script("document.getElementById('map').scrollIntoView({block: 'center'})")
        for _ in range(args.zoom_steps):
            # aim the wheel at the apex where it is on screen now (pixels from the map's centre)
            sx, sy, w, h = driver.execute_script(f"""
                const s = window.workbench, v = s.view, m = document.getElementById('map');
                const W = m.clientWidth, H = m.clientHeight, px = v.w / W;
                return [(s.result.path.x_m[{apex}] - v.cx) / px, (v.cy - s.result.path.y_m[{apex}]) / px, W, H];""")
            # the wheel's origin is an offset from the element's centre, as (sx, sy) is
            origin = ScrollOrigin.from_element(driver.find_element(By.ID, "map"), int(sx), int(sy))
            ActionChains(driver).scroll_from_origin(origin, 0, -240).perform()
            time.sleep(0.05)
        width1 = driver.execute_script("return window.workbench.view.w")
        check(width1 < width0 / 8, f"the wheel zooms in ({width0:.0f} m → {width1:.0f} m wide)")
        inside = driver.execute_script(f"""
            const s = window.workbench, v = s.view, m = document.getElementById('map');
            const h = v.w * m.clientHeight / m.clientWidth;
            return Math.abs(s.result.path.x_m[{apex}] - v.cx) < v.w / 2 && Math.abs(s.result.path.y_m[{apex}] - v.cy) < h / 2;""")
        check(inside, "the corner stays in view")
        drift = driver.execute_script(f"""
            const s = window.workbench, v = s.view, m = document.getElementById('map'), px = v.w / m.clientWidth;
            return [(s.result.path.x_m[{apex}] - v.cx) / px, (v.cy - s.result.path.y_m[{apex}]) / px];""")
        check(abs(drift[0] - sx) < 3 and abs(drift[1] - sy) < 3,
              f"the apex stays under the cursor ({sx:.0f}, {sy:.0f}) → ({drift[0]:.0f}, {drift[1]:.0f}) px")
        shot(driver, args.out, "corner", "map-wrap")

        print(f"drag control points ({args.drags} drags)")
        handle_index = driver.execute_script(f"""
            const s = window.workbench, p = s.result.path, cps = s.spline.control_points;
            let best = 0, bd = Infinity;
            cps.forEach((c, i) => {{ const d = (c[0]-p.x_m[{apex}])**2 + (c[1]-p.y_m[{apex}])**2; if (d < bd) {{ bd = d; best = i; }} }});
            return best;""")
        # screen direction from the handle towards the nearest centre-line point: the drags go
        # back and forth along it and end a few pixels inwards, so the edited line stays on the
        # track and can be the base of the section below
        ux, uy = driver.execute_script(f"""
            const s = window.workbench, c = s.spline.control_points[{handle_index}];
            let best = null, bd = Infinity;
            for (const p of s.track.points) {{ const d = (p.x_m-c[0])**2 + (p.y_m-c[1])**2; if (d < bd) {{ bd = d; best = p; }} }}
            const dx = best.x_m - c[0], dy = -(best.y_m - c[1]), n = Math.hypot(dx, dy) || 1;
            return [dx / n, dy / n];""")
        drag_ms = []
        for k in range(args.drags):
            before = driver.execute_script("return window.workbench.timings.drag_to_lap_ms.length")
            handle = driver.find_element(By.CSS_SELECTOR, f"#map .handle[data-index='{handle_index}']")
            sign = 1 if k % 2 == 0 else -1
            dx, dy = round(sign * 8 * ux), round(sign * 8 * uy)
            ActionChains(driver).click_and_hold(handle).move_by_offset(dx // 2, dy // 2) \
                .move_by_offset(dx - dx // 2, dy - dy // 2).release().perform()
            wait_for(driver, f"window.workbench.timings.drag_to_lap_ms.length > {before}", "the edited lap time")
            drag_ms.append(driver.execute_script("return window.workbench.timings.drag_to_lap_ms.at(-1)"))
        spline = driver.execute_script("return window.workbench.spline")
        status, edited = post(base, "/v1/evaluate", {"spline": spline, "track": {"csv": monza_csv}, **form_evaluate(request)})
        check(status == 200, "REST evaluates the edited spline")
        shown = driver.find_element(By.ID, "edit-lap-time")
        check(float(shown.get_attribute("data-lap-time-s")) == edited["metrics"]["lap_time_s"],
              f"the edited lap time shown equals /v1/evaluate's ({shown.text})")
        delta = edited["metrics"]["lap_time_s"] - rest["metrics"]["lap_time_s"]
        check(driver.find_element(By.ID, "edit-delta").text == f"{'+' if delta >= 0 else ''}{delta:.3f} s",
              "the delta against the optimized line is shown")
        # without a track store (--cache-mb 0) each edit's hash is unknown and the page resends
        # the points: that 404 is expected then
        console.drain("drag", expected=() if args.cache_mb else ("/v1/evaluate - Failed to load resource: the server responded with a status of 404",))

        print("re-optimize a section around the edit")
        s_apex = driver.execute_script(f"return window.workbench.edit.path.s_m[{apex}]")
        lo, hi = s_apex - args.section_half_m, s_apex + args.section_half_m
        for field, value in (("section-start", lo), ("section-end", hi)):
            box = driver.find_element(By.ID, field)
            box.clear()
            box.send_keys(f"{value:.1f}")
        knots = driver.execute_script("return window.workbench.spline.knots")
        before_runs = driver.execute_script("return window.workbench.timings.load_to_line_ms.length")
        driver.find_element(By.ID, "reoptimize-button").click()
        wait_for(driver, f"window.workbench.timings.load_to_line_ms.length > {before_runs}", "the section's result")
        moved = driver.execute_script("""
            const r = window.workbench.lastSection;
            return r.before.map((c, i) => c[0] !== r.after[i][0] || c[1] !== r.after[i][1]);""")
        # control point i of the periodic spline acts on [t_i, t_{i+4}] (knots in metres, about
        # the arc length); those whose support misses the section by a margin must not move
        untouched = [i for i in range(len(moved)) if support_misses(knots, i, lo, hi, args.margin_m)]
        check(len(untouched) > len(moved) // 2,
              f"most control points act away from the section ({len(untouched)} of {len(moved)})")
        check(not any(moved[i] for i in untouched), "no control point acting away from the section moved "
              f"({[i for i in untouched if moved[i]][:10]})")
        check(any(moved), f"control points acting on the section moved ({sum(moved)})")
        console.drain("section", expected=() if args.cache_mb else ("/v1/evaluate - Failed to load resource: the server responded with a status of 404",))

        print("push a control point off the track")
        # a long drag across the track: the line leaves the limits, and the map says where
        before = driver.execute_script("return window.workbench.timings.drag_to_lap_ms.length")
        handle = driver.find_element(By.CSS_SELECTOR, f"#map .handle[data-index='{handle_index}']")
        ActionChains(driver).click_and_hold(handle).move_by_offset(40, 40).move_by_offset(40, 40).release().perform()
        wait_for(driver, f"window.workbench.timings.drag_to_lap_ms.length > {before}", "the off-track edit")
        drag_ms.append(driver.execute_script("return window.workbench.timings.drag_to_lap_ms.at(-1)"))
        spline = driver.execute_script("return window.workbench.spline")
        status, off = post(base, "/v1/evaluate", {"spline": spline, "track": {"csv": monza_csv}, **form_evaluate(request)})
        check(off["track_limit_excursions"], "REST finds the pushed line off the track")
        marked = driver.execute_script("return document.querySelectorAll('#map .excursion').length")
        check(marked == len(off["track_limit_excursions"]), f"each excursion is highlighted on the map ({marked})")
        check("outside" in driver.find_element(By.ID, "edit-limits").text, "the edit summary says the line is outside")
        console.drain("off-track drag", expected=() if args.cache_mb else ("/v1/evaluate - Failed to load resource: the server responded with a status of 404",))
        shot(driver, args.out, "edit", "map-wrap")

        print("compare TUM's line (its iterative minimum-curvature method)")
        driver.find_element(By.ID, "compare-file").send_keys(os.path.abspath(peer))
        wait_for(driver, "window.workbench.compare !== null", "the compared line")
        status, cmp = post(base, "/v1/evaluate", {"line": {"csv": open(peer).read()}, "track": {"csv": monza_csv},
                                                  **form_evaluate(request)})
        cells = driver.execute_script(
            "return [...document.querySelectorAll(\"#metrics-table tr[data-metric='lap_time_s'] td\")].map(c => c.textContent)")
        check(f"{cmp['metrics']['lap_time_s']:.3f}" in cells, f"the compared line's lap time is in the table ({cells})")
        console.drain("compare")
        driver.find_element(By.ID, "fit-button").click()
        shot(driver, args.out, "compare", "tables")

        print("export")
        head = driver.execute_async_script("""
            const done = arguments[arguments.length - 1];
            const b = window.workbench.lastOptimizeRequest;
            fetch('/v1/optimize?format=csv', {method: 'POST', headers: {'content-type': 'application/json'},
                  body: typeof b === 'string' ? b : JSON.stringify(b)})
              .then(r => r.text().then(t => done([r.status, t.split('\\n')[0]])));""")
        check(head == [200, "# s_m,x_m,y_m,psi_rad,kappa_radpm,vx_mps,ax_mps2"], f"the raceline CSV export ({head})")
        console.drain("export")

        print("a broken file")
        broken = os.path.join(tempfile.mkdtemp(), "broken.csv")
        with open(broken, "w") as f:
            f.write("# x_m,y_m,w_tr_right_m,w_tr_left_m\n0,0,5,5\n10,0,5,5\n20,abc,5,5\n")
        status, refusal = post(base, "/v1/optimize", open(broken, "rb").read(), "text/csv")
        check(status == 400, "REST refuses the broken file")
        lap_before = driver.find_element(By.ID, "lap-time").text
        driver.find_element(By.ID, "track-file").send_keys(broken)
        wait_for(driver, "!document.getElementById('error').hidden", "the error box", refusal_expected=True)
        message = driver.find_element(By.CSS_SELECTOR, "#error .message").text
        field = driver.find_element(By.CSS_SELECTOR, "#error .field").text
        check(message == refusal["error"]["message"], f"the page shows the service's message ({message!r})")
        check(field == refusal["error"]["field"], f"and its field ({field!r})")
        check(driver.find_element(By.ID, "lap-time").text == lap_before, "the previous line stays")
        console.drain("broken file", expected=("/v1/optimize - Failed to load resource: the server responded with a status of 400",))
        shot(driver, args.out, "error")

        print("a bad form value")
        box = driver.find_element(By.ID, "f-vehicle-accel_mps2")
        box.clear()
        box.send_keys("-3")
        driver.find_element(By.ID, "optimize-button").click()
        wait_for(driver, "document.querySelector('#error .field').textContent === 'vehicle.accel_mps2'", "the refusal",
                 refusal_expected=True)
        check("invalid" in box.get_attribute("class"), "the offending input is marked")
        console.drain("bad value", expected=("/v1/optimize - Failed to load resource: the server responded with a status of 400",))

        timings.update({
            "monza_upload_to_line_ms": round(load_ms, 1),
            "drag_to_lap_time_ms_median": round(statistics.median(drag_ms), 1),
            "drag_to_lap_time_ms": [round(x, 1) for x in drag_ms],
            "drags": len(drag_ms),
            "viewport": [args.width, args.height],
        })
        with open(os.path.join(args.out, "timings.json"), "w") as f:
            json.dump(timings, f, indent=1)
            f.write("\n")
        print("timings:", json.dumps(timings))
        print("workbench: every check passed")
    finally:
        if driver is not None:
            driver.quit()
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()


def support_misses(knots, i, lo, hi, margin):
    """Whether the support [t_i, t_{i+4}] of control point i of a periodic cubic spline (S+1
    knots, period t_S - t_0) stays `margin` away from [lo, hi]."""
    S = len(knots) - 1
    period = knots[S] - knots[0]
    t = lambda k: knots[k % S] + (k // S) * period
    a, b = t(i), t(i + 4)
    for shift in (-period, 0.0, period):
        if a + shift < hi + margin and b + shift > lo - margin:
            return False
    return True


def form_evaluate(request):
    body = {"vehicle": request["vehicle"]}
    if "step_m" in request["options"]:
        body["options"] = {"step_m": request["options"]["step_m"]}
    return body


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", default=os.path.join(os.environ.get("CARGO_TARGET_DIR", os.path.join(REPO, "target")), "release", "raceline"))
    ap.add_argument("--out", default=os.path.join(REPO, "docs", "workbench"))
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=800)
    ap.add_argument("--drags", type=int, default=9)
    ap.add_argument("--zoom-steps", type=int, default=8)
    ap.add_argument("--section-half-m", type=float, default=200.0)
    ap.add_argument("--margin-m", type=float, default=50.0,
                    help="control points whose support misses the section by this much must not move "
                         "(the knots are metres of the centre line, the section metres of the line)")
    ap.add_argument("--machine", default=os.environ.get("RACELINE_MACHINE", "unnamed machine"))
    ap.add_argument("--timeout-s", type=int, default=240)
    ap.add_argument("--cache-mb", type=int, default=256,
                    help="the server's result cache (0: no track store, so edits send the points)")
    args = ap.parse_args()
    signal.signal(signal.SIGALRM, lambda *_: (_ for _ in ()).throw(Failed(f"the whole run took over {args.timeout_s} s")))
    signal.alarm(args.timeout_s)
    try:
        run(args)
    except Failed as e:
        print(f"workbench: FAILED: {e}")
        sys.exit(1)


if __name__ == "__main__":
    main()
