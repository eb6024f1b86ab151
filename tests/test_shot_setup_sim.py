"""Setting up the shot through domed on the simulated dome: live view and focus figure, the live-view stream, the
camera's settings and presets, the modelling light, the exposure check."""
import base64
import json
import subprocess
import sys

import pytest

from dome import stack as st
from dome.client import DaemonError, DomeClient
from dome.sim import synth
from domed_proc import start_domed, stop_domed


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    return synth.generate(tmp_path_factory.mktemp("stack"), synth.Scene(camera=synth.CameraModel(160, 120)))


def _refused_while_capturing(c, message: str, method: str, **params) -> dict:
    """Start a session; at its first verified frame `method` must be refused busy (-32000) with `message`; returns
    the session's finishing event."""
    c.subscribe()
    c.call("session.start", object="coin", lamps=list(range(0, 64, 4)))     # (16: outlasts a call on a loaded machine)
    refused = False
    for ev in c.events():
        if ev["ev"] == "frame_verified" and not refused:
            with pytest.raises(DaemonError, match=message) as e:
                c.call(method, **params)
            assert e.value.code == -32000
            refused = True
        if ev["ev"] == "session_finished":
            assert refused
            return ev


def test_live_view_and_focus_figure_through_the_daemon_and_none_while_capturing(domed, tmp_path):
    """camera.preview on the simulated dome: a JPEG of the object and the focus figure of its centre (or a box
    given), the best so far kept until a reset; a box outside the frame is refused by name; while a session
    captures the live view is refused (it stops when one starts), and comes back after."""

    sock, _, _ = domed
    with DomeClient(str(sock)) as c:
        first = c.call("camera.preview", reset=True)
        img = st.read_image_bytes(base64.b64decode(first["jpeg"]), ".jpg")
        assert img.shape == (first["height"], first["width"], 3) == (120, 160, 3)
        assert first["sharpness"] > 0 and first["best"] == first["sharpness"]
        assert first["box"] == [60, 45, 100, 75]                              # the centre quarter
        boxed = c.call("camera.preview", box=[0, 0, 80, 60])
        assert boxed["box"] == [0, 0, 80, 60] and boxed["best"] >= max(first["sharpness"], boxed["sharpness"])
        with pytest.raises(DaemonError, match="inside the 160x120 frame") as e:
            c.call("camera.preview", box=[100, 100, 400, 300])
        assert e.value.code == -32602
        ev = _refused_while_capturing(c, "is capturing: no live view", "camera.preview")
        assert ev["state"] == "done"
        assert c.call("camera.preview")["sharpness"] > 0
    r = subprocess.run([sys.executable, "-m", "dome.cli", "preview", "--socket", str(sock), "--out",
                        str(tmp_path / "p.jpg")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert st.read_image(tmp_path / "p.jpg").shape == (120, 160, 3) and "sharpness" in r.stdout
    r = subprocess.run([sys.executable, "-m", "dome.cli", "focus", "--socket", str(sock), "--frames", "3",
                        "--interval", "0"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert len(r.stdout.splitlines()) == 3 and all("best so far" in ln for ln in r.stdout.splitlines())


def test_camera_settings_and_presets_through_the_daemon(tmp_path, stack):
    """camera.config.get lists the simulated camera's settings; camera.config.set takes names or paths, refuses a
    value the setting does not offer (naming the setting and its choices) and then changes nothing; presets come
    from [camera.presets.NAME] and from camera.preset.save, and apply as they were; all refused while capturing."""
    conf = tmp_path / "domed.toml"
    conf.write_text('[camera.presets.coins]\niso = "400"\naperture = "f/11"\n')
    sock, sessions, proc = start_domed(tmp_path, stack.root, "--no-fit", "--config", str(conf))
    try:
        with DomeClient(str(sock)) as c:
            settings = {s["name"]: s for s in c.call("camera.config.get")}
            assert settings["imgsettings/iso"]["value"] == "100" and "6400" in settings["imgsettings/iso"]["choices"]
            assert c.call("camera.config.set", values={"iso": "800", "capturesettings/aperture": "f/5.6"})["set"] == \
                {"imgsettings/iso": "800", "capturesettings/aperture": "f/5.6"}
            with pytest.raises(DaemonError, match=r"imgsettings/whitebalance = 'Sunny': one of Auto, Daylight") as e:
                c.call("camera.config.set", values={"iso": "200", "whitebalance": "Sunny"})
            assert e.value.code == -32602
            with pytest.raises(DaemonError, match="values must be an object of settings"):
                c.call("camera.config.set", values=[1, 2])
            now = {s["name"]: s["value"] for s in c.call("camera.config.get")}
            assert now["imgsettings/iso"] == "800"                               # the bad request changed nothing
            assert c.call("camera.preset.save", preset="bright")["saved"] == "bright"
            presets = c.call("camera.presets")
            assert presets["coins"] == {"settings": {"iso": "400", "aperture": "f/11"}, "source": "config"}
            assert presets["bright"]["source"] == "saved" and presets["bright"]["settings"]["imgsettings/iso"] == "800"
            applied = c.call("camera.preset.apply", preset="coins")
            assert applied["set"] == {"imgsettings/iso": "400", "capturesettings/aperture": "f/11"}
            c.call("camera.preset.apply", preset="bright")
            assert {s["name"]: s["value"] for s in c.call("camera.config.get")}["imgsettings/iso"] == "800"
            with pytest.raises(DaemonError, match="no preset 'nope'; presets: bright, coins"):
                c.call("camera.preset.apply", preset="nope")
            sid = _refused_while_capturing(c, "is capturing", "camera.config.set", values={"iso": "100"})["session"]
            manifest = json.loads((sessions / sid / "session.json").read_text())
            assert manifest["camera"]["settings"]["imgsettings/iso"] == "800"     # the settings it was shot with
        r = subprocess.run([sys.executable, "-m", "dome.cli", "camera", "get", "iso", "--socket", str(sock)],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and r.stdout.split()[:2] == ["imgsettings/iso", "800"], r.stdout + r.stderr
    finally:
        proc.terminate()
        proc.wait(timeout=20)
    assert json.loads((sessions / "camera-presets.json").read_text())["bright"]["imgsettings/iso"] == "800"


def _brightness(frame: dict) -> float:
    return float(st.read_image_bytes(base64.b64decode(frame["jpeg"]), ".jpg").mean())


def _lit_preview(c, above: float, timeout: float = 5.0) -> dict:
    """A live-view frame brighter than `above` (the simulated camera learns the light's level from the simulator's
    trace within milliseconds)."""
    import time

    deadline = time.monotonic() + timeout
    while True:
        frame = c.call("camera.preview")
        if _brightness(frame) > above or time.monotonic() > deadline:
            return frame
        time.sleep(0.05)


def test_the_modelling_light_lights_the_live_view_and_a_session_stops_both(tmp_path, stack, monkeypatch):
    """modlight.set drives the firmware's output, which lights the simulated camera's live view; a bad level is
    refused by name; the live-view stream sends `preview` events with the focus figure; a session starting stops
    the stream and turns the light off first (the clients see both before the session's first frame), and the
    simulator's safety monitor saw no exposure lit by it (its trace, kept by DOMESIM_KEEP)."""
    monkeypatch.setenv("DOMESIM_KEEP", str(tmp_path / "sim"))
    sock, _, proc = start_domed(tmp_path, stack.root, "--no-fit")
    try:
        _modelling_light_session(sock, tmp_path)
    finally:
        stop_domed(proc)
    trace = [json.loads(line) for line in next((tmp_path / "sim").glob("*/trace.jsonl")).read_text().splitlines()]
    assert [e for e in trace if e["ev"] == "violation"] == []
    assert [e["level"] for e in trace if e["ev"] == "modlight"][:4] == [0, 100, 30, 0]


def _modelling_light_session(sock, tmp_path):
    with DomeClient(str(sock)) as c:
        assert c.call("modlight.get") == {"level": 0, "remaining_s": 0, "cause": "HOST"}
        dark = _brightness(c.call("camera.preview"))
        on = c.call("modlight.set", level=100)
        assert on["level"] == 100 and 299 <= on["remaining_s"] <= 300 and on["cause"] == "HOST"
        full = _brightness(_lit_preview(c, 4 * dark))
        assert full > 4 * dark, (dark, full)
        c.call("modlight.set", level=30)
        import time
        time.sleep(0.2)
        part = _brightness(c.call("camera.preview"))
        assert dark < part < full, (dark, part, full)
        with pytest.raises(DaemonError, match="level must be a whole number of percent, 0 .off. to 100") as e:
            c.call("modlight.set", level=101)
        assert e.value.code == -32602
        assert c.call("modlight.get")["level"] == 30                          # the bad request changed nothing
        c.subscribe()
        assert c.call("camera.liveview.start", fps=20)["streaming"] is True
        seen, order = [], []
        for ev in c.events():
            if ev["ev"] == "preview":
                seen.append(ev)
                if len(seen) == 3:
                    c.call("session.start", object="coin", lamps=[0, 8])
            elif ev["ev"] in ("preview_stopped", "modlight", "session_started", "frame_captured"):
                order.append((ev["ev"], ev.get("reason") or ev.get("level")))
            if ev["ev"] == "session_finished":
                assert ev["state"] == "done"
                break
    assert [f["frame"] for f in seen[:3]] == [0, 1, 2] and all(f["sharpness"] > 0 for f in seen)
    assert _brightness(seen[0]) > 2 * dark and seen[0]["width"] == 160
    assert order[:3] == [("preview_stopped", "a session started"), ("modlight", 0), ("session_started", None)]
    r = subprocess.run([sys.executable, "-m", "dome.cli", "light", "--socket", str(sock)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "modelling light off", r.stdout + r.stderr
    r = subprocess.run([sys.executable, "-m", "dome.cli", "light", "45", "--socket", str(sock)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith("modelling light 45 %, off by itself in"), r.stdout + r.stderr


@pytest.fixture(scope="module")
def matte_stack(tmp_path_factory):
    """A plain matte relief (no gloss, no noise added): one exposure serves all its lamps at ISO 100."""
    relief = synth.Relief(gold_albedo=(0.6, 0.5, 0.3), silver_albedo=(0.5, 0.5, 0.5))
    return synth.generate(tmp_path_factory.mktemp("matte"), synth.Scene(
        camera=synth.CameraModel(160, 120), noise=False, lobe=synth.Lobe(kind="none"), relief=relief))


def test_exposure_check_recommends_a_setting_that_then_passes(tmp_path, matte_stack):
    """At ISO 400 the matte object clips under its high lamps: exposure.check names the lamp that clips most, the
    clipped share, and recommends a lower ISO with the settings to apply; applied (dome exposure-check --apply),
    the next check passes. The check's session holds exposure.json and the marked picture; a lamp the calibration
    does not have is refused, and so is a check while a session is queued."""
    sock, sessions, proc = start_domed(tmp_path, matte_stack.root, "--no-fit")
    try:
        with DomeClient(str(sock)) as c:
            c.call("camera.config.set", values={"iso": "400"})
            with pytest.raises(DaemonError, match="99 not on the dome") as e:
                c.call("exposure.check", lamps=[0, 99])
            assert e.value.code == -32602
        r = subprocess.run([sys.executable, "-m", "dome.cli", "exposure-check", "--apply", "--socket", str(sock)],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 1, r.stdout + r.stderr                    # it did not pass ...
        out = r.stdout
        sid = out.splitlines()[1]
        check = json.loads((sessions / sid / "exposure.json").read_text())
        worst = max(check["lamps"], key=lambda x: x["clipped"])
        assert not check["passed"] and worst["verdict"] == "clips" and worst["clipped"] > 0.002
        assert f"lamp {worst['lamp']} (" in check["recommendation"] and "ISO 400 → " in check["recommendation"]
        lowered = check["apply"]["imgsettings/iso"]
        assert lowered in ("100", "200") and f"set imgsettings/iso={lowered}" in out     # ... and it was applied
        assert len(check["lamps"]) >= 2 and {x["lamp"] for x in check["lamps"]} == set(
            int(v) for v in out.splitlines()[0].split("lamps ")[1].split(", "))
        picture = st.read_image(sessions / sid / "exposure.png")
        red = (picture[..., 0] > 0.9) & (picture[..., 1] < 0.1) & (picture[..., 2] < 0.1)
        assert red.sum() > 0                                              # the clipped pixels are marked
        r = subprocess.run([sys.executable, "-m", "dome.cli", "exposure-check", "--socket", str(sock)],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stdout + r.stderr
        again = json.loads((sessions / r.stdout.splitlines()[1] / "exposure.json").read_text())
        assert again["passed"] and again["settings"]["imgsettings/iso"] == lowered
        assert all(x["verdict"] == "ok" and x["clipped"] <= 0.002 for x in again["lamps"])
        assert "PASSED: exposure good" in r.stdout
        with DomeClient(str(sock)) as c:
            c.call("session.start", object="coin", lamps=list(range(0, 64, 8)))
            with pytest.raises(DaemonError, match="check the exposure when the dome is idle") as e:
                c.call("exposure.check")
            assert e.value.code == -32000
    finally:
        proc.terminate()
        proc.wait(timeout=30)
