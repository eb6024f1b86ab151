"""The foot switch in a daemon on the simulated dome, behind hidapi's interface (no virtual HID device can run here:
tests/hid_replay.py replays recorded reports): each pedal does what the same API call does, refused by the same
rules, and an unplugged pedal is a warning, opened again when it is back."""
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from dome.client import DomeClient
from dome.daemon import Daemon, DaemonConfig
from dome.footswitch import read_recording
from dome.sim import synth
from hid_replay import ReplayingHid

RECORDING = read_recording(Path(__file__).parent / "data" / "footswitch" / "xkeys-pedal.jsonl")
LEFT, MIDDLE, RIGHT = RECORDING[0:2], RECORDING[2:5], RECORDING[5:7]    # taps of the three pedals


@pytest.fixture
def daemon(tmp_path):
    stack = synth.generate(tmp_path / "stack", synth.Scene(camera=synth.CameraModel(80, 60)))
    cfg = DaemonConfig(socket=str(tmp_path / "d.sock"), sessions_dir=str(tmp_path / "sessions"),
                       calibrations_dir=str(tmp_path / "cal"), controller_port="sim", sim_stack=str(stack.root),
                       fit_after_capture=False,
                       footswitch={"device": "05f3:0268", "offset": 1, "reopen_s": 0.2,
                                   "actions": {"2": "light", "3": "next", "4": "abort"}})
    d = Daemon(cfg)
    pedal = ReplayingHid()
    d.footswitch_opener = pedal.opener
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    deadline = time.monotonic() + 20
    while not (tmp_path / "d.sock").exists():
        assert t.is_alive() and time.monotonic() < deadline
        time.sleep(0.05)
    yield d, pedal, tmp_path / "d.sock"
    d.stop()
    t.join(timeout=20)


def _until(c, pred, what: str, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    for ev in c.events():
        if pred(ev):
            return ev
        assert time.monotonic() < deadline, f"no {what}"


def _press(c, pedal, taps, action: str) -> dict:
    pedal.play(taps)
    return _until(c, lambda e: e["ev"] == "footswitch" and e["action"] == action, f"footswitch {action}")


def test_pedals_start_waiting_sessions_toggle_the_light_and_abort_under_the_api_s_rules(daemon):
    d, pedal, sock = daemon
    with DomeClient(str(sock)) as c:
        c.subscribe()
        st = c.call("status")
        assert st["footswitch"]["device"] == "05f3:0268" and st["footswitch"]["actions"]["3"] == "next"
        # the light: on at the configured level, then off (the same call as modlight.set)
        ev = _press(c, pedal, LEFT, "light")
        assert ev["ok"] and ev["result"]["level"] == 100 and c.call("modlight.get")["level"] == 100
        ev = _press(c, pedal, LEFT, "light")
        assert ev["ok"] and c.call("modlight.get")["level"] == 0
        # nothing waits yet: "next" is refused, and says how to queue a waiting session
        ev = _press(c, pedal, MIDDLE, "next")
        assert not ev["ok"] and "no session waits for the operator" in ev["reason"]
        # two objects queued to wait for the operator: the first waits, and starts on the pedal
        # (coin 1: long enough to outlast two pedal presses on a loaded machine; coin 2, aborted, every lamp)
        c.call("queue.add", jobs=[{"object": "coin 1", "lamps": list(range(0, 64, 2)), "wait": True},
                                  {"object": "coin 2", "wait": True}])
        waiting = _until(c, lambda e: e["ev"] == "queue_waiting", "queue_waiting")
        assert waiting["object"] == "coin 1"
        time.sleep(0.5)
        st = c.call("status")
        assert st["state"] == "idle" and st["queue_waiting"]["object"] == "coin 1"     # it did not start by itself
        r = _dome("queue", sock)
        assert r.returncode == 0 and "coin 1  — waits for the operator" in r.stdout, r.stdout + r.stderr
        ev = _press(c, pedal, MIDDLE, "next")
        assert ev["ok"] and ev["result"]["object"] == "coin 1"
        _until(c, lambda e: e["ev"] == "session_started", "session_started")
        _until(c, lambda e: e["ev"] == "frame_verified", "a frame")
        # during the capture the light and another "next" are refused as the API refuses them
        ev = _press(c, pedal, LEFT, "light")
        assert not ev["ok"] and "the modelling light stays off" in ev["reason"]
        ev = _press(c, pedal, MIDDLE, "next")
        assert not ev["ok"] and "coin 1 is still being shot" in ev["reason"]
        done = _until(c, lambda e: e["ev"] == "session_finished", "session_finished")
        assert done["state"] == "done"
        assert _until(c, lambda e: e["ev"] == "queue_waiting", "queue_waiting")["object"] == "coin 2"
        _press(c, pedal, MIDDLE, "next")
        _until(c, lambda e: e["ev"] == "frame_verified", "a frame")
        ev = _press(c, pedal, RIGHT, "abort")
        assert ev["ok"] and ev["result"]["aborting"]
        assert _until(c, lambda e: e["ev"] == "session_finished", "session_finished")["state"] == "aborted"
        # the same from the command line
        # (every lamp: the capture must outlast a second command's start-up on a loaded machine; aborted after)
        c.call("session.start", object="coin 3", wait=True)
        _until(c, lambda e: e["ev"] == "queue_waiting", "queue_waiting")
        r = _dome("queue", sock, "next")
        assert r.returncode == 0 and "starting job" in r.stdout and "coin 3" in r.stdout, r.stdout + r.stderr
        _until(c, lambda e: e["ev"] == "session_started", "session_started")
        r = _dome("queue", sock, "next")
        assert r.returncode == 2 and "coin 3 is still being shot" in r.stderr, r.stdout + r.stderr
        c.call("session.abort")
        assert _until(c, lambda e: e["ev"] == "session_finished", "session_finished")["state"] == "aborted"


def _dome(command: str, sock, *args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dome.cli", command, *args, "--socket", str(sock)],
                          capture_output=True, text=True, timeout=60)


def test_an_unplugged_pedal_is_a_warning_and_works_again_when_plugged_back(daemon):
    d, pedal, sock = daemon
    with DomeClient(str(sock)) as c:
        c.subscribe()
        deadline = time.monotonic() + 10
        while not c.call("status")["footswitch"]["connected"]:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        pedal.unplug()
        ev = _until(c, lambda e: e["ev"] == "warning" and e["what"] == "footswitch_unavailable", "a warning")
        assert "stopped answering" in ev["reason"] and "unplugged?" in ev["reason"]
        assert not c.call("status")["footswitch"]["connected"]
        ev = _until(c, lambda e: e["ev"] == "warning" and e["what"] == "footswitch_unavailable", "a warning")
        assert "no foot switch 05f3:0268 is plugged in" in ev["reason"]          # said once, while it stays out
        pedal.plug()
        deadline = time.monotonic() + 10
        while not c.call("status")["footswitch"]["connected"]:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert pedal.opened == 2 and pedal.closed == 1
        assert _press(c, pedal, LEFT, "light")["ok"] and c.call("modlight.get")["level"] == 100
        assert c.call("status")["state"] == "idle"                                   # the daemon never stopped
