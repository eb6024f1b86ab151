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
    data = cam.download(ev.folder, ev.name)
    (tmp_path / "got.jpg").write_bytes(data)
    img = read_image(tmp_path / "got.jpg")
    assert img.shape == (289, 279, 3)  # one of the virtual card's JPEGs, decoded through OpenImageIO


def test_quiet_camera_gives_a_timeout_event(vcam):
    cam, _ = vcam
    kinds = [cam.wait_for_event(timeout=0.3).kind for _ in range(6)]
    assert kinds[-1] == "timeout"
