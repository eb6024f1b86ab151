"""The web console in headless Chromium (Playwright, Debian's chromium) against domed --sim: how long a frame's
verification takes to turn its lamp green on the page (from domed's frame_verified event to the page's lamp-map
change, same clock), the time from opening the viewer to the first relit image of the session's fit, and the
viewer's frames per second while the light is dragged (whatever headless Chromium's software GL gives).
Last line: console verify_to_page_ms_median= first_relit_s= drag_fps= fit_px=
Usage: python bench/console.py [--size 320x240]"""
import argparse
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from playwright.sync_api import sync_playwright  # noqa: E402

from dome.fit import FitParams  # noqa: E402
from dome.fit.pipeline import fit_stack  # noqa: E402
from dome.session import Session  # noqa: E402
from dome.sim import synth  # noqa: E402
from domed_proc import start_domed  # noqa: E402

WATCH = """() => {
  window.greenAt = {};
  new MutationObserver((changes) => {
    for (const c of changes) {
      const lamp = c.target.id && c.target.id.startsWith('lamp-') ? c.target.id.slice(5) : null;
      if (lamp !== null && c.target.classList.contains('verified') && !(lamp in window.greenAt))
        window.greenAt[lamp] = Date.now() / 1000;
    }
  }).observe(document.getElementById('lamp-map'), {attributes: true, subtree: true, attributeFilter: ['class']});
  window.verifiedAt = {};
  const ws = state.ws, seen = ws.onmessage;
  ws.onmessage = (m) => { const msg = JSON.parse(m.data);
    if (msg.method === 'event' && msg.params.ev === 'frame_verified') window.verifiedAt[msg.params.lamp] = msg.params.time;
    seen(m); };
}"""


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="320x240")
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    with tempfile.TemporaryDirectory(prefix="dome-bench-console-") as tmp:
        tmp = Path(tmp)
        relief = synth.generate(tmp / "relief", synth.Scene(camera=synth.CameraModel(w, h)))
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        sock, sessions, proc = start_domed(tmp, relief.root, "--no-fit", "--console", f"127.0.0.1:{port}")
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=["--no-sandbox"])
                page = browser.new_page(bypass_csp=True)
                page.goto(f"http://127.0.0.1:{port}/#capture")
                page.wait_for_selector("#link.up")
                page.evaluate(WATCH)
                page.fill("input[name=object]", "bench")
                page.click("#start")
                n = len(relief.images)
                page.wait_for_function(f"Object.keys(window.greenAt).length === {n}", timeout=300_000)
                green, verified = page.evaluate("[window.greenAt, window.verifiedAt]")
                lat = [1000 * (green[k] - verified[k]) for k in green if k in verified]
                sid = page.get_attribute("#session-line", "data-session")
                while Session.open(sessions / sid, check_files=False).state != "done":
                    time.sleep(0.1)
                fit_stack(sessions / sid, sessions / sid / "fit", FitParams.from_dict({"write_visibility": False}))
                page.click("button[data-page=viewer]")
                page.fill("#viewer-session", sid)
                t0 = time.perf_counter()
                page.click("#viewer-form button[type=submit]")
                page.wait_for_function("window.viewer.ready")
                page.evaluate("window.viewer.gl.finish()")
                first = time.perf_counter() - t0
                # (each frame read back, one pixel: a finish() alone does not wait for the software rasteriser)
                fps = page.evaluate("""() => { const gl = window.viewer.gl, px = new Uint8Array(4);
                    const t0 = performance.now(); let k = 0;
                    while (performance.now() - t0 < 2000) { window.viewer.setLight(k % 360, 20 + (k % 60));
                      gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px); k++; }
                    return k / ((performance.now() - t0) / 1000); }""")
                browser.close()
        finally:
            proc.terminate()
            proc.wait(timeout=30)
    lat.sort()
    print(f"verification -> lamp green on the page: median {statistics.median(lat):.1f} ms, p95 "
          f"{lat[int(0.95 * (len(lat) - 1))]:.1f} ms, max {lat[-1]:.1f} ms over {len(lat)} frames")
    print(f"viewer: first relit image of a {w}x{h} fit in {first:.2f} s; {fps:.0f} frames/s while the light moves "
          "(headless Chromium, software GL)")
    print(f"console verify_to_page_ms_median={statistics.median(lat):.1f} first_relit_s={first:.2f} drag_fps={fps:.0f} "
          f"fit_px={w * h}")


if __name__ == "__main__":
    main()
