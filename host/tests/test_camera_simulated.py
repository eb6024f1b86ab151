"""The simulated camera's unplug fault, driven by hand (no simulator): one unplug is reported once."""
import time

import numpy as np
import pytest

from dome import stack as st
from dome.camera.base import CameraUnplugged
from dome.camera.simulated import SimulatedCamera, Unplug


def one_lamp_stack(root, level: float, height: int, width: int) -> st.Stack:
    """A stack of one lamp (0, overhead) whose image is `level` everywhere."""
    (root / "images").mkdir()
    pos = np.array([0.0, 0.0, 400.0])
    st.write_image(root / "images/l0.tif", np.full((height, width, 3), level, np.float32))
    st.write_manifest(root, "t", [st.Lamp(index=0, direction=pos / 400, position_mm=pos)],
                      [st.StackImage(lamp=0, file="images/l0.tif")], camera={"width": width, "height": height})
    return st.open_stack(root)


@pytest.fixture
def camera(tmp_path):
    return SimulatedCamera(tmp_path / "trace.jsonl", lambda: None, one_lamp_stack(tmp_path, 0.2, 4, 5),
                           unplug=Unplug(frame=1, replug_s=0.3))


def test_an_unplug_seen_by_a_call_is_not_reported_again_after_the_replug(camera):
    camera._pull_plug()                     # the window opens before the host's next call
    with pytest.raises(CameraUnplugged):
        camera.wait_for_event(timeout=0.01)  # told by the failed call; the queued event is still there
    time.sleep(0.35)
    assert camera.wait_for_event(timeout=0.01).kind == "timeout"   # replugged: not told a second time


def test_an_unplug_while_waiting_is_reported_by_its_event(camera):
    camera._pull_plug()
    camera._unplugged_until = time.monotonic() - 1   # the window is already over: only the event tells
    with pytest.raises(CameraUnplugged, match="disconnected"):
        camera.wait_for_event(timeout=0.01)
    assert camera.wait_for_event(timeout=0.01).kind == "timeout"


def test_sensor_noise_follows_its_model_and_saturates(tmp_path):
    stack = one_lamp_stack(tmp_path, 0.4, 200, 300)
    cam = SimulatedCamera(tmp_path / "trace.jsonl", lambda: None, stack, read_noise=0.01, full_well_e=2000.0,
                          seed=3)
    level = stack.read(0).mean()                            # 0.4 as stored in 16 bits
    img = cam.render({"shot": 1, "lamps": {"0": 1.0}})
    assert img.dtype == np.float32 and img.shape == (200, 300, 3)
    assert img.mean() == pytest.approx(level, abs=1e-3)
    assert img.std() == pytest.approx(np.sqrt(level / 2000.0 + 0.01 ** 2), rel=0.02)   # shot and read noise
    again = cam.render({"shot": 1, "lamps": {"0": 1.0}})
    assert np.array_equal(img, again) and not np.array_equal(img, cam.render({"shot": 2, "lamps": {"0": 1.0}}))
    bright = cam.render({"shot": 3, "lamps": {"0": 3.0}})    # 1.2 before the sensor clips it
    assert bright.max() == 1.0 and (bright == 1.0).mean() > 0.99
    dark = cam.render({"shot": 4, "lamps": {}})
    assert dark.min() == 0.0 and dark.std() > 0             # read noise, clipped at black


def test_preload_decodes_the_whole_stack_when_the_camera_opens(tmp_path):
    stack = one_lamp_stack(tmp_path, 0.2, 4, 5)
    reads = []
    read = stack.read
    stack.read = lambda i: reads.append(i) or read(i)
    with SimulatedCamera(tmp_path / "trace.jsonl", lambda: None, stack, preload=True) as cam:
        assert reads == [0]                  # by the time open() returns (without: while idle, in the session)
        assert cam._lamp_image(0).shape == (4, 5, 3)
        time.sleep(0.05)
        assert reads == [0]                  # served from what open() decoded, and not decoded again


def test_the_focus_figure_of_the_live_view_peaks_at_the_sharp_setting_and_falls_on_both_sides(tmp_path):
    """The simulated camera's live view blurred as by the focus ring (defocus_px, the test's own setting): the
    normalised gradient energy of the centre peaks at 0 and falls monotonically either way of it, on an object of
    either contrast (the coin's centre at half its albedo peaks at the same setting, with figures of the same
    size: the figure does not scale with the scene's brightness)."""
    from dome.focus import FocusTracker, sharpness
    from dome.sim import synth

    def figures(albedo_scale):
        relief = synth.Relief(silver_albedo=tuple(albedo_scale * a for a in synth.Relief().silver_albedo))
        stack = synth.generate(tmp_path / f"s{albedo_scale}", synth.Scene(camera=synth.CameraModel(320, 240),
                                                                         relief=relief, noise=False))
        cam = SimulatedCamera(tmp_path / "trace.jsonl", lambda: None, stack, read_noise=0.0005)
        cam.modlight = 100
        out = []
        for ring in (-4, -2, -1, 0, 1, 2, 4):            # the ring's positions either side of sharp focus
            cam.defocus_px = abs(ring)
            out.append(sharpness(st.read_image_bytes(cam.preview(), ".jpg")))
        return np.array(out)
    f = figures(1.0)
    assert f.argmax() == 3 and (np.diff(f[:4]) > 0).all() and (np.diff(f[3:]) < 0).all(), f
    g = figures(0.5)
    assert g.argmax() == 3 and (np.diff(g[:4]) > 0).all() and (np.diff(g[3:]) < 0).all(), g
    assert np.allclose(f, g, rtol=0.35), (f, g)
    tracker = FocusTracker()
    for v in f:
        tracker.update(v)
    assert tracker.best == f.max() and tracker.last == f[-1] and tracker.frames == 7
    with pytest.raises(ValueError, match="inside"):
        sharpness(np.zeros((10, 10)), (5, 5, 20, 20))


def test_the_simulated_camera_s_settings_are_checked_and_its_flash_exposure_follows_iso_and_aperture(tmp_path):
    from dome.camera import CameraError

    cam = SimulatedCamera(tmp_path / "trace.jsonl", lambda: None, one_lamp_stack(tmp_path, 0.1, 4, 5),
                          read_noise=0.0, full_well_e=0.0)
    names = {s.name: s for s in cam.settings()}
    assert {"imgsettings/iso", "capturesettings/shutterspeed", "capturesettings/aperture", "imgsettings/whitebalance",
            "imgsettings/imageformat", "capturesettings/focusmode"} <= set(names)
    record = {"lamps": {"0": 1.0}, "shot": 0}
    base = cam.render(record).mean()
    cam.apply_settings({"iso": "200"})
    assert np.isclose(cam.render(record).mean(), 2 * base, rtol=1e-5)
    cam.apply_settings({"shutterspeed": "1/30"})                       # (the flash is shorter than the shutter)
    assert np.isclose(cam.render(record).mean(), 2 * base, rtol=1e-5)
    cam.apply_settings({"capturesettings/aperture": "f/11", "iso": "100"})
    assert np.isclose(cam.render(record).mean(), base * (8 / 11) ** 2, rtol=1e-5)
    with pytest.raises(CameraError, match=r"imgsettings/iso = '250': one of 100, 200, 400"):
        cam.apply_settings({"whitebalance": "Daylight", "iso": "250"})
    assert {s.name: s.value for s in cam.settings()}["imgsettings/whitebalance"] == "Flash"   # nothing changed
    with pytest.raises(CameraError, match="no setting 'zoom'"):
        cam.apply_settings({"zoom": "2x"})
    cam.apply_settings({"imageformat": "JPEG"})
    assert cam._encode(cam.render(record), 1)[0].endswith(".jpg")
