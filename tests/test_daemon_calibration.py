"""Lamp calibration through domed on the simulated dome: the sphere target captured and solved, the lamps' output
from the white card, the calibration in force used by the next session, servicing, versions, and bad requests."""
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from relight_tools import domeprobe

from dome.client import DaemonError, DomeClient
from dome.lightfiles import image_centre_mm
from dome.sim import synth
from dome.sim.calibscene import CalibrationScene, WhiteTargetScene, generate, generate_white

LAMPS = (0, 10, 20, 28, 36, 44, 50, 60)        # two or so per tier
# The daemon's part is under test here, not the solver's accuracy (host/tests/test_calibration.py, at the default
# 1600 x 1200): the sphere targets at half that and 2 x 2 samples per pixel render and solve in a quarter the time.
SMALL = dict(camera=synth.CameraModel(width=800, height=600, field_mm=440.0), supersample=2)


@pytest.fixture(scope="module")
def targets(tmp_path_factory):
    root = tmp_path_factory.mktemp("targets")
    spheres = generate(root / "spheres", CalibrationScene(lamps=LAMPS, **SMALL))
    true_pos = spheres.truth["lamp_positions_mm"]
    white = generate_white(root / "white", WhiteTargetScene(lamps=LAMPS, lamp_positions_mm=true_pos,
                                                            camera=synth.CameraModel(320, 240, field_mm=440.0)))
    serviced = generate(root / "serviced", CalibrationScene(lamps=LAMPS, lamp_offsets_mm={20: (0, 0, 5)}, **SMALL))
    coin = synth.generate(root / "coin", synth.Scene(camera=synth.CameraModel(160, 120)))
    return {"spheres": spheres, "white": white, "serviced": serviced, "coin": coin}


def _start(tmp_path, stack):
    sock = tmp_path / "domed.sock"
    sock.unlink(missing_ok=True)
    proc = subprocess.Popen([sys.executable, "-m", "dome.daemon", "--sim", str(stack.root), "--socket", str(sock),
                             "--sessions", str(tmp_path / "sessions"), "--calibrations", str(tmp_path / "cal"),
                             "--no-fit"], stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 20
    while not sock.exists():
        assert proc.poll() is None and time.monotonic() < deadline, "domed did not start"
        time.sleep(0.05)
    return sock, proc


def _dome(sock, *args):
    return subprocess.run([sys.executable, "-m", "dome.cli", *args, "--socket", str(sock)], capture_output=True,
                          text=True, timeout=600)


def _run(c, method, **params) -> list[dict]:
    c.subscribe()
    job = c.call(method, **params)["job"]
    seen = []
    for ev in c.events():
        seen.append(ev)
        if ev["ev"] == "session_finished" and ev.get("job") == job:
            return seen


def test_calibration_through_the_daemon(tmp_path, targets):
    sock, proc = _start(tmp_path, targets["spheres"])
    try:
        with DomeClient(str(sock)) as c:
            assert c.call("status")["calibration"] is None
            for bad, why in (({"target": "mirror"}, "target must be"), ({"target": "white"}, "positions first"),
                             ({"lamps": [3]}, "needs a calibration in force"), ({"sphere_diameter_mm": -1}, "5..200"),
                             ({"grid": [0, 4]}, "grid must be"), ({"colour": 1}, "unknown parameters"),
                             ({"sphere_hints": [[1, 2, 3]]}, "sphere_hints must be a list of \\[x, y\\]"),
                             ({"flash_ratios": True}, "flash_ratios are measured on the white target")):
                with pytest.raises(DaemonError, match=why):
                    c.call("calibration.run", **bad)
        # 1. The sphere target: `dome calibrate` through the daemon.
        r = _dome(sock, "calibrate", "--sphere-diameter-mm", "50.8")
        assert r.returncode == 0, r.stdout + r.stderr
        assert "now in force" in r.stdout and "moved" in r.stdout and "nominal position" in r.stdout
        first = Path(r.stdout.strip().splitlines()[-1])
        for suffix in (".json", ".lp", ".dome", ".html"):
            assert first.with_suffix(suffix).exists(), suffix
        truth = np.array(targets["spheres"].truth["lamp_positions_mm"])
        with DomeClient(str(sock)) as c:
            cal = c.call("calibration.get")
            assert c.call("status")["calibration_id"] == cal["id"] and cal["file"] == str(first)
            assert sorted(x["lamp"] for x in cal["lamps"] if x["ok"]) == list(LAMPS)
            for x in cal["lamps"]:
                assert np.linalg.norm(np.array(x["position_mm"]) - truth[x["lamp"]]) < 3.0, x
            # 2. The white card in the dome: every lamp's output at its calibrated position.
            assert c.call("sim.place", stack=str(targets["white"].root))["lamps"] == len(LAMPS)
        r = _dome(sock, "calibrate", "--target", "white", "--grid", "3x4", "--target-height-mm", "2",
                  "--flash-ratios")
        assert r.returncode == 0, r.stdout + r.stderr
        # ... and each lamp's light at the HDR brackets' pulses: the simulated tube's, not the pulses' 1/4 and 1/16
        ratios = json.loads((tmp_path / "cal" / "flash-ratios.json").read_text())["readings"]
        assert sorted(ratios) == sorted(f"{k}:500>{p}" for k in LAMPS for p in (125, 31))
        tube = {125: (1 - np.exp(-503 / 400)) / (1 - np.exp(-129 / 400)),
                31: (1 - np.exp(-503 / 400)) / (1 - np.exp(-35 / 400))}             # (2.6 and 8.5)
        for key, got in ratios.items():
            # (one reading each: now and then the firmware's pulse-off interrupt waits out a serial one, a few µs on
            # the 35 µs pulse; the flash table itself tolerates 10 % between readings)
            assert got[0] == pytest.approx(tube[int(key.split(">")[1])], rel=0.08), key
        with DomeClient(str(sock)) as c:
            cal2 = c.call("calibration.get")
            assert cal2["id"] != cal["id"] and cal2["method"]["previous"] == cal["id"]
            gains = np.array([x["gain"] for x in cal2["lamps"]])
            true = np.array(targets["white"].truth["lamp_gains"])[list(LAMPS)]
            assert np.abs(gains / (true / np.median(true, axis=0)) - 1).max() < 0.015
            assert [x["position_mm"] for x in cal2["lamps"]] == [x["position_mm"] for x in cal["lamps"]]
            # 3. An object: the session records the calibration and uses its positions and output.
            c.call("sim.place", stack=str(targets["coin"].root))
            seen = _run(c, "session.start", object="coin")
            assert seen[-1]["state"] == "done", seen[-1]
            folder = Path(seen[-1]["folder"])
            manifest = json.loads((folder / "session.json").read_text())
            assert manifest["calibration_id"] == cal2["id"] and manifest["lamps"] == list(LAMPS)
            lamps = {x["index"]: x for x in json.loads((folder / "stack.json").read_text())["lamps"]}
            for x in cal2["lamps"]:
                assert lamps[x["lamp"]]["position_mm"] == pytest.approx(x["position_mm"])
                assert lamps[x["lamp"]]["gain"] == pytest.approx(x["gain"])
                assert np.shape(x["grid"]) == (3, 4) and lamps[x["lamp"]]["beam"] == x["grid"]   # for the fit
            dome = domeprobe(folder / "export" / "lights.dome")          # as relight's Dome::load reads it
            assert len(dome["used"]) == len(LAMPS) and dome["ledAdjust"] == len(LAMPS)
            centre = image_centre_mm(manifest["camera_model"])
            assert np.abs(dome["used"] - (np.array([x["position_mm"] for x in cal2["lamps"]]) - centre)).max() < 0.01
            # 4. Servicing: lamp 20's new flash unit sits 5 mm higher; only it is re-measured.
            c.call("sim.place", stack=str(targets["serviced"].root))
            seen = _run(c, "calibration.run", lamps=[20])
            done = [e for e in seen if e["ev"] == "calibration_finished"]
            assert done and done[0]["active"], seen[-3:]
            assert any(p.startswith("lamp 20: moved") for p in done[0]["problems"])
            assert any("output not re-measured" in p for p in done[0]["problems"])
            cal3 = c.call("calibration.get")
            by3, by2 = {x["lamp"]: x for x in cal3["lamps"]}, {x["lamp"]: x for x in cal2["lamps"]}
            assert all(by3[k] == by2[k] for k in LAMPS if k != 20)            # the others kept exactly
            assert 2.0 < by3[20]["change_mm"] < 8.0 and by3[20]["gain"] is None
            assert cal3["method"]["history"] == [cal["id"], cal2["id"]]
            versions = c.call("calibration.list")
            assert [v["id"] for v in versions] == [cal["id"], cal2["id"], cal3["id"]]
            assert [v["active"] for v in versions] == [False, False, True]
            with pytest.raises(DaemonError, match="no calibration"):
                c.call("calibration.activate", id="cal-nonexistent")
            c.call("calibration.activate", id=cal2["id"])
        r = _dome(sock, "calibrations")
        assert r.returncode == 0 and f"* {cal2['id']}" in r.stdout, r.stdout
    finally:
        proc.terminate()
        assert proc.wait(timeout=30) == 0
    # The choice survives a restart.
    sock, proc = _start(tmp_path, targets["coin"])
    try:
        r = _dome(sock, "status")
        assert r.returncode == 0 and f"calibration: {cal2['id']}" in r.stdout and "output measured for 8" in r.stdout
    finally:
        proc.terminate()
        assert proc.wait(timeout=30) == 0


def test_one_sphere_moved_between_captures_through_the_daemon(tmp_path):
    """Capture the single ball in one place, move it, capture again; then solve from both sessions."""
    lamps = (0, 22, 55)
    a = generate(tmp_path / "a", CalibrationScene(lamps=lamps, spheres=[(-170.0, -120.0, 25.4)], **SMALL))
    b = generate(tmp_path / "b", CalibrationScene(lamps=lamps, spheres=[(170.0, 110.0, 25.4)], **SMALL))
    sock, proc = _start(tmp_path, a)
    try:
        r = _dome(sock, "calibrate", "--capture-only")
        assert r.returncode == 0 and "move the target" in r.stdout, r.stdout + r.stderr
        first = Path(r.stdout.strip().splitlines()[-1]).name
        with DomeClient(str(sock)) as c:
            assert c.call("status")["calibration"] is None              # nothing solved yet
            c.call("sim.place", stack=str(b.root))
            with pytest.raises(DaemonError, match="no session"):
                c.call("calibration.run", sessions=["nonexistent"])
        r = _dome(sock, "calibrate", "--capture-only")
        second = Path(r.stdout.strip().splitlines()[-1]).name
        r = _dome(sock, "calibrate", "--sessions", f"{first},{second}", "--spheres", "1")
        assert r.returncode == 0, r.stdout + r.stderr
        with DomeClient(str(sock)) as c:
            cal = c.call("calibration.get")
        truth = np.array(a.truth["lamp_positions_mm"])
        assert cal["method"]["spheres"] == 2 and len(cal["method"]["capture"]) == 2
        assert cal["controller"].get("board_id") is not None              # the controller it was shot on
        for x in cal["lamps"]:
            assert x["ok"] and x["rays_used"] == 2
            assert np.linalg.norm(np.array(x["position_mm"]) - truth[x["lamp"]]) < 3.0, x
    finally:
        proc.terminate()
        assert proc.wait(timeout=30) == 0
