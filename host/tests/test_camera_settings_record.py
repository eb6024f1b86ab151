"""A session records the camera's settings, and one whose ISO, aperture, white balance or focus changed during the
capture (an operator's hand on the camera's dial) is marked so: its frames are no longer comparable."""
from types import SimpleNamespace

import numpy as np

from dome.camera.simulated import SimulatedCamera
from dome.daemon.jobs import camera_settings, check_camera_settings
from dome.session import Session
from .test_camera_simulated import one_lamp_stack


def _session(tmp_path, d) -> Session:
    return Session.create(tmp_path / "sessions", object_name="coin", lamps=[0], light_dirs={0: [0.0, 0.0, 1.0]},
                          camera={"model": "sim", "settings": camera_settings(d)})


def test_a_setting_changed_during_the_capture_marks_the_session(tmp_path):
    cam = SimulatedCamera(tmp_path / "trace.jsonl", lambda: None, one_lamp_stack(tmp_path, 0.2, 4, 5))
    events = []
    d = SimpleNamespace(devices=SimpleNamespace(camera=cam), publish=events.append)
    s = _session(tmp_path, d)
    assert s.manifest["camera"]["settings"]["imgsettings/iso"] == "100"
    cam.apply_settings({"shutterspeed": "1/250"})               # (the shutter does not change a flash frame)
    check_camera_settings(d, s, None)
    assert events == [] and "camera_changed" not in Session.open(s.root).manifest
    cam.apply_settings({"iso": "400", "whitebalance": "Daylight"})
    check_camera_settings(d, s, None)
    changed = Session.open(s.root).manifest["camera_changed"]
    assert changed == {"imgsettings/iso": ["100", "400"], "imgsettings/whitebalance": ["Flash", "Daylight"]}
    ev, = events
    assert ev["what"] == "camera_settings_changed" and ev["changed"] == changed and "not comparable" in ev["reason"]
    assert np.isfinite(cam.exposure_gain)
