"""The web console in headless Chromium (Playwright, Debian's chromium) against domed --sim: how long a frame's
verification takes to turn its lamp green on the page (from domed's frame_verified event to the page's lamp-map
change, same clock), the time from opening the viewer to the first relit image of the session's fit and of a 10 MP
fit (its maps written as a fit writes them), the time to the fit's own pixels once zoomed in, and the
viewer's frames per second while the light is dragged (whatever headless Chromium's software GL gives).
Last line: console verify_to_page_ms_median= first_relit_s= (a 10 MP fit) drag_fps= first_relit_small_s= zoom_detail_s=
Usage: python bench/console.py [--size 320x240]"""
import argparse
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from playwright.sync_api import sync_playwright  # noqa: E402

from dome.fit import FitParams  # noqa: E402
from dome.fit.pipeline import fit_stack  # noqa: E402
from dome.fit.pyramid import build  # noqa: E402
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


def big_fit(sessions: Path, width: int = 3872, height: int = 2592) -> str:
    """A session whose fit is `width` x `height` (10 MP): maps of a tilted plane with a Lorentzian lobe, written as
    the fit writes them (its EXR maps and fit.json), for the viewer's time to its first image."""
    import json

    from dome import stack as st

    s = Session.create(sessions, object_name="big fit", lamps=[0], light_dirs={0: [0.0, 0.0, 1.0]})
    fit = s.root / "fit"
    fit.mkdir()
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    n = np.stack([0.2 * np.sin(xx / 97), 0.2 * np.cos(yy / 53), np.ones_like(xx)], axis=2)
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    one = np.ones((height, width, 1), np.float32)
    maps = {"normals.exr": n, "lobe_axis.exr": n, "albedo.exr": np.concatenate([0.3 * one, 0.25 * one, 0.2 * one], 2),
            "specular_colour.exr": np.concatenate([one, one, one], 2) * 0.9, "ambient.exr": np.concatenate([one] * 3, 2) * 0.01,
            "pa.exr": 30 * one, "ps.exr": 6 * one, "fa.exr": 0 * one, "fs.exr": one}
    for name, arr in maps.items():
        st.write_image(fit / name, arr, "half", {"compression": "zip"})
    (fit / "fit.json").write_text(json.dumps({"maps": list(maps), "geometry": {"near": False}, "lamps": [0]}))
    t0 = time.perf_counter()
    build(fit)                                   # (what `dome fit` and the daemon do after every fit)
    print(f"the 10 MP fit's pyramid made in {time.perf_counter() - t0:.1f} s, after the fit", file=sys.stderr)
    return s.id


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
                big = big_fit(sessions)
                t0 = time.perf_counter()
                page.evaluate(f"window.viewer.open('{big}')")
                page.evaluate("window.viewer.gl.readPixels(0, 0, 1, 1, window.viewer.gl.RGBA, "
                              "window.viewer.gl.UNSIGNED_BYTE, new Uint8Array(4))")
                first_big = time.perf_counter() - t0
                big_size = page.evaluate("window.viewer.size")
                t0 = time.perf_counter()
                page.evaluate("window.viewer.setView(8, [-2000, -1500])")
                zoom_in = time.perf_counter() - t0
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
    print(f"viewer: a 3872x2592 (10 MP) fit opens at its {big_size[0]}x{big_size[1]} level in {first_big:.2f} s "
          f"(from its pyramid, made after the fit); zoomed 8x, the part on screen from the fit's own pixels in "
          f"{zoom_in:.2f} s")
    print(f"console verify_to_page_ms_median={statistics.median(lat):.1f} first_relit_s={first_big:.2f} "
          f"drag_fps={fps:.0f} first_relit_small_s={first:.2f} zoom_detail_s={zoom_in:.2f}")


if __name__ == "__main__":
    main()
