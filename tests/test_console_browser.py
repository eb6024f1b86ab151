"""The web console in a real browser: Debian's Chromium, driven by Playwright (launched with executable_path: no
browser download), against domed --sim; and the console's refusals (other sites' pages, other host names, no
login), over plain HTTP and WebSocket."""
import asyncio
import json
import shutil
import socket
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import tornado.httpclient
import tornado.websocket

from dome import stack as st
from dome.session import ACTIVE_STATES, Session
from dome.sim import synth
from domed_proc import refused, start_domed, stop_domed

CHROMIUM = shutil.which("chromium")
SHOTS = Path(__file__).resolve().parents[1] / "build" / "console-screenshots"


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def relief(tmp_path_factory):
    return synth.generate(tmp_path_factory.mktemp("relief"), synth.Scene(camera=synth.CameraModel(160, 120)))


@pytest.fixture
def console(tmp_path, relief):
    port = _port()
    sock, sessions, proc = start_domed(tmp_path, relief.root, "--no-fit", "--console", f"127.0.0.1:{port}")
    yield f"http://127.0.0.1:{port}", sessions
    stop_domed(proc)


def test_capture_watched_in_the_browser(console, relief):
    from playwright.sync_api import sync_playwright

    assert CHROMIUM, "Debian's chromium is not installed: `make setup` installs it"
    url, sessions = console
    SHOTS.mkdir(parents=True, exist_ok=True)
    n = len(relief.images)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        # (bypass_csp: the page's own Content-Security-Policy forbids eval, which Playwright's waits use; the
        # policy itself is checked below)
        page = browser.new_page(viewport={"width": 1200, "height": 800}, bypass_csp=True)
        errors = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.on("response", lambda r: errors.append(f"{r.status} {r.url}") if r.status >= 400 else None)
        page.goto(url + "/#capture")
        page.wait_for_selector("#link.up")
        assert page.locator("#lamp-map circle").count() == n                    # the lamp map, from the daemon
        # setting up the shot: the modelling light, a preview with its focus figure, a camera setting, the exposure
        page.click("button[data-page=dome]")
        page.click("[data-light='60']")
        page.wait_for_function("document.getElementById('modlight').textContent === '60 %'")
        page.click("#preview")
        page.wait_for_function("document.getElementById('preview-image').naturalWidth > 0")
        assert "best" in page.inner_text("#focus-figure")
        assert "GB free" in page.inner_text("dd[data-key=sessions]")             # the disk the sessions fill
        page.select_option("select[data-setting='imgsettings/iso']", "200")
        page.wait_for_function("document.querySelector(\"select[data-setting='imgsettings/iso']\").value === '200'")
        page.select_option("select[data-setting='imgsettings/iso']", "100")
        page.click("#exposure-check")
        page.wait_for_function("document.getElementById('exposure-picture').naturalWidth > 0", timeout=60_000)
        assert "lamp" in page.inner_text("#exposure-result")
        page.screenshot(path=str(SHOTS / "dome.png"))
        page.click("[data-light='0']")
        page.click("button[data-page=capture]")
        page.fill("input[name=object]", "")
        page.click("#start")                                                      # refused by the form: no object
        page.fill("#start-form input[name=lamps]", "0-3,x")
        page.fill("input[name=object]", "coin in the browser")
        page.click("#start")                                                      # lamps not a list: said, not sent
        page.wait_for_selector("#problem:not([hidden])")
        assert "lamps: give numbers and ranges" in page.inner_text("#problem")
        page.fill("#start-form input[name=lamps]", "")
        page.click("#start")
        other = browser.new_page(bypass_csp=True)                                 # a second watcher
        other.goto(url + "/#capture")
        page.wait_for_function("document.querySelectorAll('#lamp-map circle.verified').length >= 12")
        page.reload()                                                             # mid-session: the snapshot
        page.wait_for_selector("#link.up")
        after_reload = page.eval_on_selector_all("#lamp-map circle.verified", "cs => cs.length")
        assert page.is_hidden("#problem"), page.inner_text("#problem")           # every part of the snapshot shown
        assert after_reload >= 12, (errors, page.inner_text("#session-line"), page.inner_text("#dome-status"))
        page.wait_for_function(f"document.querySelectorAll('#lamp-map circle.verified').length === {n}",
                               timeout=120_000)
        page.screenshot(path=str(SHOTS / "capture.png"))
        other.wait_for_function(f"document.querySelectorAll('#lamp-map circle.verified').length === {n}")
        assert other.get_attribute("#session-line", "data-session") == page.get_attribute("#session-line",
                                                                                          "data-session")
        sid = page.get_attribute("#session-line", "data-session")
        s = Session.open(sessions / sid)
        report = {r["lamp"]: r for r in s.verification_report()}
        lamp = relief.lamp_indices[10]
        shown = page.get_attribute(f"#frame-{lamp}", "data-shift")
        want = report[lamp]["shift_px"]
        assert shown == ("–" if want is None else f"{want:.3f}")             # the figure is the session's
        page.wait_for_function(f"document.getElementById('thumb-{lamp}').naturalWidth > 0")
        thumb = page.evaluate(f"""async () => {{
            const img = document.getElementById('thumb-{lamp}');
            const c = document.createElement('canvas'); c.width = img.naturalWidth; c.height = img.naturalHeight;
            const g = c.getContext('2d'); g.drawImage(img, 0, 0);
            return [c.width, c.height, Array.from(g.getImageData(0, 0, c.width, c.height).data)];
        }}""")
        w, h, rgba = thumb
        shown_img = np.array(rgba, dtype=np.float64).reshape(h, w, 4)[..., :3] / 255
        frame = st.read_image(s.root / s.frames[lamp].linear)
        assert (w, h) == (frame.shape[1], frame.shape[0])                        # (160 px: not reduced)
        mse = float(((shown_img - st.linear_to_srgb(frame)) ** 2).mean())
        assert 10 * np.log10(1 / mse) > 30                                        # the frame itself, as JPEG
        page.click("button[data-page=sessions]")
        page.wait_for_selector(f"#sessions td:text('{sid}')")
        page.click(f"#sessions tr:has(td:text('{sid}')) button:text('frames')")
        page.wait_for_function(f"document.querySelectorAll('#detail-frames tbody tr').length === {n}")
        assert page.locator("#detail-thumbs img").count() == sum(r["status"] == "ok" for r in report.values())
        page.screenshot(path=str(SHOTS / "sessions.png"))
        # the viewer: the session fitted, relit in WebGL under a light, as `dome relight` renders it
        from dome.fit import FitParams
        from dome.fit.geometry import light_from_azel
        from dome.fit.pipeline import fit_stack, read_map
        from dome.fit.relight import load_maps, relight

        deadline = time.monotonic() + 60                  # (its brackets and last ambient frame after the lamps)
        while Session.open(s.root, check_files=False).state != "done":
            assert time.monotonic() < deadline, "the session did not finish"
            time.sleep(0.1)
        s = Session.open(s.root)
        assert s.check_shots
        page.wait_for_function(f"document.querySelectorAll('#checks tbody tr').length === {len(s.check_shots)}")
        # the page that watched it says so when the session ends (its session_finished event)
        page.wait_for_function("document.querySelector('#session-line').textContent.endsWith('(done)')",
                               timeout=120_000)
        page.reload()                                  # opened after the capture: the session shot last is shown
        page.wait_for_selector("#link.up")
        assert page.eval_on_selector_all("#lamp-map circle.verified", "cs => cs.length") == n
        assert page.inner_text("#session-line").endswith("(done)"), page.inner_text("#session-line")
        assert page.locator("#checks tbody tr").count() == len(s.check_shots)
        assert page.is_hidden("#problem"), page.inner_text("#problem")
        fit_stack(s.root, s.root / "fit", FitParams())
        page.click("button[data-page=viewer]")
        page.fill("#viewer-session", sid)
        page.click("#viewer-form button[type=submit]")
        page.wait_for_function("(window.viewer && window.viewer.ready) || !document.getElementById('problem').hidden",
                               timeout=10_000) if not errors else None
        assert not errors, errors
        assert page.is_hidden("#problem"), page.inner_text("#problem")
        page.evaluate("window.viewer.setLight(30, 40)")
        w, h, rgba = page.evaluate("window.viewer.pixels()")
        canvas = np.array(rgba, dtype=np.float64).reshape(h, w, 4)[..., :3]
        want = np.round(255 * st.linear_to_srgb(relight(load_maps(s.root / "fit"), light_from_azel(30, 40)[None],
                                                        shadows=False)))
        valid = read_map(s.root / "fit", "valid.png")[..., 0] > 0.5
        mse = float(((canvas - want) ** 2)[valid].mean())
        psnr = 10 * np.log10(255 ** 2 / max(mse, 1e-9))
        print(f"viewer against dome relight: {psnr:.1f} dB")
        assert psnr >= 35, psnr
        page.screenshot(path=str(SHOTS / "viewer.png"))
        # with the cast shadows the fit measured (its visibility map), as `dome relight` draws them
        page.check("#viewer-shadows")
        w, h, rgba = page.evaluate("window.viewer.pixels()")
        shaded = np.array(rgba, dtype=np.float64).reshape(h, w, 4)[..., :3]
        want_shadows = np.round(255 * st.linear_to_srgb(relight(load_maps(s.root / "fit"),
                                                                light_from_azel(30, 40)[None])))
        mse = float(((shaded - want_shadows) ** 2)[valid].mean())
        print(f"viewer with cast shadows against dome relight: {10 * np.log10(255 ** 2 / max(mse, 1e-9)):.1f} dB")
        assert 10 * np.log10(255 ** 2 / max(mse, 1e-9)) >= 35
        assert float(np.abs(want_shadows - want)[valid].max()) > 10         # (the shadows do change the picture)
        page.uncheck("#viewer-shadows")
        # deep zoom: opened at a coarser level (as a large fit opens), then zoomed in 2x: the part on screen comes
        # from the fit's own pixels, as `dome relight` renders them
        page.evaluate(f"window.viewer.open('{sid}', 80)")
        assert page.evaluate("[window.viewer.meta.overview, window.viewer.size]") == [1, [80, 60]]
        page.evaluate("window.viewer.setLight(30, 40)")
        page.evaluate("window.viewer.setView(2, [0, 0])")
        assert page.evaluate("window.viewer.detail.level") == 0
        w2, h2, rgba2 = page.evaluate("window.viewer.pixels()")
        zoomed = np.array(rgba2, dtype=np.float64).reshape(h2, w2, 4)[..., :3]
        part = (slice(0, h2), slice(0, w2))
        mse = float(((zoomed - want[part]) ** 2)[valid[part]].mean())
        assert 10 * np.log10(255 ** 2 / max(mse, 1e-9)) >= 35
        # the session's fit report and exports, and nothing else of the computer's
        assert _get(f"{url}/files/{sid}/export/dirs.lp")[0] == 200
        assert _get(f"{url}/files/{sid}/export/dirs.lp")[2]["Content-Disposition"].startswith("attachment")
        for bad in (f"/files/{sid}/fit/../session.json", f"/files/{sid}/export/%2e%2e/journal.jsonl",
                    f"/files/{sid}/linear/lamp00.tif", "/files/..%2f..%2fetc/export/passwd"):
            assert _get(url + bad)[0] == 404, bad
        # a dropped socket: the page connects again by itself, from a snapshot
        page.evaluate("state.ws.close()")
        page.wait_for_selector("#link.down")
        page.wait_for_selector("#link.up", timeout=15_000)
        # bad input from the page: the API's own error, shown
        page.click("button[data-page=capture]")
        page.evaluate("call('session.resume', {session_id: 'no-such-session'})"
                      ".catch((e) => problem('could not resume: ' + e.message))")
        page.wait_for_selector("#problem:not([hidden])")
        assert "no-such-session" in page.inner_text("#problem")
        # the calibration page: a sphere calibration started from the page; the relief is no sphere target, and
        # the page says what the daemon says
        page.click("button[data-page=calibration]")
        page.fill("#calibrate-form input[name=lamps]", "99")
        page.click("#calibrate")
        page.wait_for_selector("#problem:not([hidden])")
        assert "could not calibrate" in page.inner_text("#problem")            # lamp 99: refused, said
        page.fill("#calibrate-form input[name=lamps]", "")
        page.click("#calibrate")
        page.wait_for_function("document.getElementById('calibration-line').textContent.includes('failed')",
                               timeout=120_000)
        assert "the calibration in force stays" in page.inner_text("#calibration-line")
        page.screenshot(path=str(SHOTS / "calibration.png"))
        browser.close()


async def _ws(url: str, origin: str | None = None, cookie: str | None = None, host: str | None = None):
    headers = {k: v for k, v in (("Origin", origin), ("Cookie", cookie), ("Host", host)) if v}
    req = tornado.httpclient.HTTPRequest(url.replace("http", "ws") + "/ws", headers=headers)
    conn = await tornado.websocket.websocket_connect(req)
    first = json.loads(await conn.read_message())
    conn.close()
    return first


def _get(url: str, **headers):
    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers)) as r:
            return r.status, r.read().decode(errors="replace"), r.headers
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read().decode(errors="replace"), exc.headers


def test_a_fault_during_a_capture_is_shown(console, relief):
    """The controller's cable pulled mid-capture: the page lists the fault as it happens, and the session still
    completes (every lamp verified)."""
    from playwright.sync_api import sync_playwright

    url, _ = console
    lamps = relief.lamp_indices            # (every lamp: the capture outlasts the call on a fast machine too)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        page = browser.new_page(bypass_csp=True)
        page.goto(url + "/#capture")
        page.wait_for_selector("#link.up")
        page.fill("input[name=object]", "replugged")
        page.fill("#start-form input[name=lamps]", "")
        page.click("#start")
        page.wait_for_function("document.querySelectorAll('#lamp-map circle.verified').length >= 4")
        page.evaluate("call('sim.replug', { seconds: 0.5 })")
        page.wait_for_function("[...document.querySelectorAll('#warnings li.fault')]"
                               ".some((li) => li.textContent.startsWith('controller_lost: '))", timeout=60_000)
        page.wait_for_function(f"document.querySelectorAll('#lamp-map circle.verified').length === {len(lamps)}",
                               timeout=120_000)
        assert page.is_hidden("#problem"), page.inner_text("#problem")
        browser.close()


def test_a_page_opened_after_a_session_stopped_says_why_and_offers_resume(tmp_path, relief):
    """The dome opened at the fourth frame stops the session for the operator; a page opened after that shows the
    session with its state, the reason and the resume button (the page had seen no event of it)."""
    from playwright.sync_api import sync_playwright

    from dome.client import DomeClient

    port = _port()
    sock, _, proc = start_domed(tmp_path, relief.root, "--no-fit", "--console", f"127.0.0.1:{port}",
                                "--fault", "interlock:frame=3")
    try:
        with DomeClient(str(sock)) as c:
            sid = c.call("session.start", object="opened", lamps=relief.lamp_indices[:8])["slug"]
            deadline = time.monotonic() + 60
            while True:                     # (stopped, and the daemon idle: the page's snapshot shows the last one)
                st, listed = c.call("status"), c.call("sessions.list")
                if st["state"] == "idle" and not st["queue"] and listed and listed[0]["state"] not in ACTIVE_STATES:
                    break
                assert time.monotonic() < deadline, ("the session did not stop", st, listed)
                time.sleep(0.2)
            stopped = listed[0]
        assert stopped["state"] == "needs_attention", stopped
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
            page = browser.new_page(bypass_csp=True)
            page.goto(f"http://127.0.0.1:{port}/#capture")
            page.wait_for_selector("#link.up")
            line = page.inner_text("#session-line")
            assert line == f"session {stopped['id']}: opened (needs_attention)", (line, sid)
            assert page.is_visible("#stop-reason") and page.is_visible("#resume")
            assert page.inner_text("#stop-reason") == f"stopped: {stopped['reason']}"
            browser.close()
    finally:
        stop_domed(proc)


def test_local_console_refuses_other_sites_and_other_names(console):
    url, _ = console
    status, body, headers = _get(url + "/")
    assert status == 200 and "lamp-map" in body
    assert "default-src 'self'" in headers["Content-Security-Policy"] and headers["X-Frame-Options"] == "DENY"
    snap = asyncio.run(_ws(url, origin=url))
    assert snap["method"] == "snapshot" and snap["params"]["status"]["state"] == "idle"
    with pytest.raises(tornado.httpclient.HTTPClientError, match="403"):          # another site's page
        asyncio.run(_ws(url, origin="http://evil.example"))
    status, body, _ = _get(url + "/", Host="evil.example:80")                    # a name that resolves here
    assert status == 403 and "answers only as 127.0.0.1 or localhost" in body
    status, body, _ = _get(url + "/thumb/no-such/3.jpg")
    assert status == 404 and "no session" in body


def test_console_beyond_this_computer_needs_the_token(tmp_path, relief):
    r = refused(tmp_path, relief.root, "--socket", str(tmp_path / "x.sock"), "--sessions", str(tmp_path / "s"),
                "--console", f"0.0.0.0:{_port()}")
    assert r.returncode != 0 and "needs the token file" in r.stderr
    token = tmp_path / "token"
    token.write_text("a-token-of-twenty-chars\n")
    token.chmod(0o600)
    port = _port()
    sock, sessions, proc = start_domed(tmp_path, relief.root, "--no-fit", "--console", f"0.0.0.0:{port}",
                                       "--token-file", str(token))
    url = f"http://127.0.0.1:{port}"
    try:
        status, body, _ = _get(url + "/static/console.js")
        assert status == 401 and "log in first" in body                           # nothing without the login
        with pytest.raises(tornado.httpclient.HTTPClientError, match="401"):
            asyncio.run(_ws(url, origin=url))
        opener = urllib.request.build_opener(urllib.request.HTTPRedirectHandler())
        assert opener.open(url + "/").geturl().endswith("/login")                # the page sends one to log in
        bad = urllib.request.Request(url + "/login", data=b"token=wrong-token-of-twenty", method="POST")
        with pytest.raises(urllib.error.HTTPError, match="403"):
            urllib.request.urlopen(bad)

        class NoRedirect(urllib.request.HTTPRedirectHandler):
            def redirect_request(self, *a, **k):
                return None
        good = urllib.request.Request(url + "/login", data=b"token=a-token-of-twenty-chars", method="POST")
        with pytest.raises(urllib.error.HTTPError) as answer:
            urllib.request.build_opener(NoRedirect()).open(good)
        cookie = answer.value.headers["Set-Cookie"]
        assert answer.value.code == 302 and "HttpOnly" in cookie and "SameSite=Strict" in cookie
        key = cookie.split(";")[0]
        assert asyncio.run(_ws(url, origin=url, cookie=key))["method"] == "snapshot"
        with pytest.raises(tornado.httpclient.HTTPClientError, match="403"):      # logged in, but not its page
            asyncio.run(_ws(url, origin="http://evil.example", cookie=key))
        assert _get(url + "/static/console.js", Cookie=key)[0] == 200
    finally:
        stop_domed(proc)
