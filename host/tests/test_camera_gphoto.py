"""The python-gphoto2 backend against libgphoto2's own virtual PTP camera (the wheel's `vusb` port driver).

The virtual camera duplicates a JPEG of its DCIM folder per capture and reports its store full after about
26 shots, so these tests cover the backend's contract, not whole sessions (those run on the simulated dome)."""
import os
import shutil
from pathlib import Path

import gphoto2
import pytest

from dome import paths
from dome.camera import CameraError
from dome.camera.gphoto import GPhotoCamera
from dome.stack import read_image


@pytest.fixture
def vcam(tmp_path, monkeypatch):
    dcim = tmp_path / "vcam" / "DCIM" / "100DOME"
    dcim.mkdir(parents=True)
    for name in ("image00.jpg", "image01.jpg"):
        shutil.copy(paths.realrti_stacks() / "item9" / name, dcim)
    monkeypatch.setenv("IOLIBS", str(Path(gphoto2.__file__).parent / "libgphoto2" / "vusb"))
    monkeypatch.setenv("VCAMERADIR", str(tmp_path / "vcam"))
    cam = GPhotoCamera(capture_target="Internal RAM")
    cam.open()
    yield cam, dcim
    cam.close()


def _decoded(data: bytes, folder: Path):
    """A downloaded JPEG, decoded through OpenImageIO."""
    (folder / "got.jpg").write_bytes(data)
    return read_image(folder / "got.jpg")


def test_open_sets_and_checks_the_capture_target_and_dumps_config(vcam):
    cam, _ = vcam
    cfg = cam.config()
    assert any(k.endswith("capturetarget") and v == "Internal RAM" for k, v in cfg.items())
    assert "Model: VC" in cfg["summary"] and len(cfg) > 5


def test_impossible_capture_target_is_refused(vcam):
    cam, _ = vcam
    with pytest.raises(CameraError, match="cannot be 'Cloud'"):
        cam._set_config("capturetarget", "Cloud")


def test_trigger_then_file_added_event_then_download(vcam, tmp_path):
    cam, dcim = vcam
    cam.trigger()
    ev = cam.wait_for_event(timeout=5)
    while ev.kind != "file_added":
        assert ev.kind != "timeout", "no FILE_ADDED after a release"
        ev = cam.wait_for_event(timeout=5)
    assert ev.name.upper().endswith(".JPG") and ev.folder.startswith("/")
    img = _decoded(cam.download(ev.folder, ev.name), tmp_path)
    assert img.shape == (289, 279, 3)  # one of the virtual card's JPEGs, decoded through OpenImageIO


def test_quiet_camera_gives_a_timeout_event(vcam):
    cam, _ = vcam
    kinds = [cam.wait_for_event(timeout=0.3).kind for _ in range(6)]
    assert kinds[-1] == "timeout"


def test_usb_reset_of_a_wedged_camera_resets_its_port_then_reopens(vcam, tmp_path):
    # No physical USB here: the reset itself is a stand-in behind the same call; the port name comes from the
    # real libgphoto2, and the camera is re-opened through it after the reset.
    cam, _ = vcam
    assert cam.port_path and cam.port_path.startswith("usb:")
    resets = []
    cam.usb_reset = lambda port: resets.append(port) or f"device at {port}"
    assert cam.reset_usb() == f"device at {cam.port_path}" and resets == [cam.port_path]
    assert cam.camera is None                       # closed for the reset ...
    cam.trigger()                                   # ... and opened again on the next call
    ev = cam.wait_for_event(timeout=5)
    while ev.kind != "file_added":
        assert ev.kind != "timeout"
        ev = cam.wait_for_event(timeout=5)


def test_usb_reset_here_says_why_it_cannot():
    from dome.camera.usbreset import UsbResetError, parse_port, reset_port

    assert parse_port("usb:001,005") == (1, 5)
    with pytest.raises(UsbResetError, match="not a USB bus and address"):
        parse_port("ptpip:192.168.1.5")
    # this machine has no USB bus: libusb finds no device there (or is missing): a plain message either way
    with pytest.raises(UsbResetError, match="no USB device at bus 1 address 5|libusb-1.0 is not installed"):
        reset_port("usb:001,005")


def test_a_camera_that_goes_away_is_reported_unplugged_then_reopened_when_back(vcam, tmp_path):
    # The virtual camera with its card taken away answers libgphoto2's generic error, as a camera whose cable is
    # pulled does on most calls: the backend drops the handle and says so; the next call after it is back opens it
    # again through libgphoto2 and captures.
    from dome.camera import CameraUnplugged

    cam, dcim = vcam
    card = Path(os.environ["VCAMERADIR"])
    card.rename(tmp_path / "away")
    with pytest.raises(CameraUnplugged, match="went away during waiting for an event.*re-opened when it is back"):
        cam.trigger()
        cam.wait_for_event(timeout=2)
    assert cam.camera is None
    (tmp_path / "away").rename(card)
    cam.trigger()
    ev = cam.wait_for_event(timeout=5)
    while ev.kind != "file_added":
        assert ev.kind != "timeout", "no FILE_ADDED after the camera came back"
        ev = cam.wait_for_event(timeout=5)
    assert _decoded(cam.download(ev.folder, ev.name), tmp_path).shape == (289, 279, 3)


def test_live_view_on_a_camera_without_one_is_a_plain_camera_error(vcam):
    """libgphoto2's virtual camera has no capture_preview ("Unsupported operation"): the backend says the camera
    has no live view, for the daemon to pass on."""
    cam, _ = vcam
    with pytest.raises(CameraError, match="no live view"):
        cam.preview()


def test_the_camera_s_settings_as_its_widgets_have_them_checked_before_they_are_set(vcam):
    """The virtual camera's widget tree: its f-number is a choice, set and read back; a value it does not offer,
    a read-only setting and an unknown name are refused by name, with what is allowed."""
    cam, _ = vcam
    settings = {s.name: s for s in cam.settings()}
    f = settings["capturesettings/f-number"]
    assert f.kind == "choice" and "f/5.6" in f.choices and not f.readonly
    assert settings["status/cameramodel"].readonly and settings["status/cameramodel"].value == "VC"
    after = cam.apply_settings({"f-number": "f/5.6"})
    assert after["capturesettings/f-number"] == "f/5.6"
    with pytest.raises(CameraError, match=r"f-number = 'f/99': one of f/2.8, f/3.5"):
        cam.apply_settings({"f-number": "f/99"})
    with pytest.raises(CameraError, match="imagesize is read-only"):
        cam.apply_settings({"imagesize": "1024x768"})
    with pytest.raises(CameraError, match="no setting 'iso'"):
        cam.apply_settings({"iso": "100"})
    assert {s.name: s.value for s in cam.settings()}["capturesettings/f-number"] == "f/5.6"


def test_status_reads_the_camera_when_idle_and_never_while_a_session_captures(vcam, tmp_path, monkeypatch):
    # domed's status (polled by scripts and the console) shows the camera's configuration: read when the dome is
    # idle; while a session captures, the one last read, and the camera is not touched (here its handle is
    # closed: any call would open it again). Idle, a camera that cannot be opened is said, not raised.
    from dome.daemon.devices import Devices

    cam, _ = vcam
    devices = Devices(cfg=None)
    devices.camera = cam
    idle = devices.camera_status(capturing=False)
    full = cam.config()                                    # (the summary: what an operator checks, not the tree)
    assert idle["cameramodel"] == "VC" and idle["capturetarget"] == "Internal RAM"
    assert idle["settings"] == len(full) - 1 > len(idle) and "summary" not in idle
    cam.close()
    assert devices.camera_status(capturing=True) == idle and cam.camera is None       # (not opened again)
    monkeypatch.setenv("VCAMERADIR", str(tmp_path / "no-card"))
    monkeypatch.setenv("IOLIBS", str(tmp_path / "no-drivers"))
    gone = devices.camera_status(capturing=False)
    assert set(gone) == {"problem"} and gone["problem"].startswith(("no camera found", "the camera could not be")), gone


class _Overlaps:
    """The libgphoto2 camera object behind a counter of calls in progress at once (each held 20 ms longer, so two
    threads that are not kept apart do overlap)."""

    def __init__(self, camera):
        import threading

        self._camera, self._guard, self.inside, self.most, self.calls = camera, threading.Lock(), 0, 0, 0

    def __getattr__(self, name):
        import time

        target = getattr(self._camera, name)
        if not callable(target):
            return target

        def call(*args):
            with self._guard:
                self.inside += 1
                self.most, self.calls = max(self.most, self.inside), self.calls + 1
            try:
                time.sleep(0.02)
                return target(*args)
            finally:
                with self._guard:
                    self.inside -= 1
        return call


def test_libgphoto2_is_entered_by_one_thread_at_a_time(vcam):
    """The capture thread, a live-view stream and the socket's workers reach one camera: each call waits for the
    one in progress (libgphoto2 is not reentrant for a camera), and every one of them still completes."""
    from concurrent.futures import ThreadPoolExecutor

    cam, _ = vcam
    counter = _Overlaps(cam.camera)
    cam.camera = counter

    def shoot():
        cam.trigger()
        kinds = []
        while not kinds or kinds[-1] not in ("file_added", "timeout"):
            kinds.append(cam.wait_for_event(timeout=5).kind)
        return kinds[-1]

    with ThreadPoolExecutor(3) as pool:
        configs = [pool.submit(cam.config) for _ in range(4)]
        settings = [pool.submit(cam.settings) for _ in range(4)]
        shots = [pool.submit(shoot) for _ in range(3)]
        assert all("Model: VC" in f.result()["summary"] for f in configs)
        assert all(any(s.name.endswith("capturetarget") for s in f.result()) for f in settings)
        assert [f.result() for f in shots] == ["file_added"] * 3
    assert counter.calls > 11 and counter.most == 1
