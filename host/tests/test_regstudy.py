"""The registration study: a fiducial's positions as the truth for each per-frame registration method."""
import json
import subprocess
import sys

import numpy as np
import pytest

from dome.camera.simulated import shift_image
from dome.regstudy import blank_box, fiducial_positions, registration_study
from dome.sim import synth

BOX = (269, 189, 314, 234)      # the target below, 2 px around it, in the 320x240 frames


@pytest.fixture(scope="module")
def target(tmp_path_factory):
    """The relief with a matte 5x5 checkerboard (10 mm) in the field's lower right corner, clear of the relief."""
    scene = synth.Scene(fiducial=(28.0, -28.0, 10.0, 5), seed=4, exposure=0.7)
    corner = scene.camera.project(np.array([[28.0, -18.0, 0.0], [38.0, -28.0, 0.0]]))
    assert BOX[0] < corner[0, 0] and BOX[1] < corner[0, 1] and corner[1, 0] < BOX[2] and corner[1, 1] < BOX[3]
    return synth.generate(tmp_path_factory.mktemp("target") / "s", scene)


class Moved:
    """A stack read with each frame displaced by positions[i] = (dx right, dy up) px (cubic spline)."""

    def __init__(self, stack, positions):
        self.stack, self.positions = stack, positions
        self.images, self.lamp = stack.images, stack.lamp

    def read(self, i):
        dx, dy = self.positions[i]
        return shift_image(self.stack.read(i), dx, -dy)


def drift_and_knock(n, knock_at, knock):
    """A creep of (0.4, -0.2) px over the capture, and a knock of `knock` (dx, dy) px from frame knock_at on."""
    t = np.arange(n) / (n - 1)
    return np.stack([0.4 * t, -0.2 * t], axis=1) + np.where(np.arange(n)[:, None] >= knock_at, knock, 0.0)


def test_the_fiducial_reads_each_frames_position(target):
    n = len(target.images)
    clean = fiducial_positions([target.read(i) for i in range(n)], BOX)
    assert clean.shape == (n, 2) and np.abs(clean).max() < 0.02
    truth = drift_and_knock(n, 40, (0.3, 0.1))
    moved = Moved(target, truth)
    read = fiducial_positions([moved.read(i) for i in range(n)], BOX)
    assert np.abs(read - (truth - truth[0])).max() < 0.03


def test_the_box_is_blanked_flat():
    img = np.random.default_rng(0).random((40, 50, 3)).astype(np.float32)
    img[5:25, 10:30] = 7.0                                         # the target: bright, and not in the fill
    before = img.copy()
    out = blank_box(img, (10, 5, 30, 25))
    assert np.ptp(out[5:25, 10:30], axis=(0, 1)).max() == 0 and out[5:25, 10:30].max() < 1
    assert np.array_equal(out[:5], img[:5]) and np.array_equal(out[25:], img[25:])
    assert np.array_equal(img, before)                              # a copy: the frame itself is left alone


def test_a_knock_is_read_as_a_motion_and_each_reading_against_the_motion_it_should_show(target):
    n = len(target.images)
    truth = drift_and_knock(n, 40, (1.2, 0.0))
    report = registration_study(Moved(target, truth), BOX)
    pos = np.array([[p["dx"], p["dy"]] for p in report["positions"]])
    assert np.abs(pos - (truth - truth[0])).max() < 0.04
    for method, m in report["methods"].items():
        frames = {f["lamp"]: f for f in m["frames"]}
        assert len(frames) >= 60
        knocked = frames[target.images[40].lamp]
        assert knocked["flagged"] and knocked["expected_dx"] == pytest.approx(1.2, abs=0.15), method
        assert target.images[40].lamp not in m["summary"]["false_alarms"]
        for f in m["frames"]:    # the reading is the motion that frame shows against its references, and some error
            if f["registration"] == "nearest-lamp":
                i, j = (next(k for k, im in enumerate(target.images) if im.lamp == lamp)
                        for lamp in (f["lamp"], f["reference_lamps"][0]))
                assert f["expected_dx"] == pytest.approx(pos[i, 0] - pos[j, 0], abs=2e-4)
        # the frames after the knock registered against frames before it: flagged, as motions
        assert m["summary"]["misses"] == [] and m["summary"]["false_alarms"] == []
        assert m["summary"]["moved"] >= 10 and knocked["error_px"] < 0.15
    errors = {method: m["summary"]["error_median_px"] for method, m in report["methods"].items()}
    assert errors["lighting-model"] < errors["nearest-lamp"] < 0.15       # the model reads the shading out


def test_dome_verify_against_fiducial(target, tmp_path):
    def dome(*extra):
        return subprocess.run([sys.executable, "-m", "dome.cli", "verify", str(target.root), *extra],
                              capture_output=True, text=True, timeout=300)

    r = dome("--against-fiducial", ",".join(map(str, BOX)), "--json")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert set(report["methods"]) == {"nearest-lamp", "lighting-model"}
    for m in report["methods"].values():       # a clean stack: nothing flagged
        assert m["summary"]["flagged"] == 0 and m["summary"]["false_alarms"] == []
    r = dome("--against-fiducial", ",".join(map(str, BOX)), "--plot", str(tmp_path / "study.png"))
    assert r.returncode == 0 and "false alarms: none" in r.stdout and (tmp_path / "study.png").stat().st_size > 10000
    r = dome("--against-fiducial", "269,189,314,260")
    assert r.returncode != 0 and "reaches outside the 320x240 frames" in r.stderr
    r = dome("--against-fiducial", "1,2,3")
    assert r.returncode != 0 and "expected X0,Y0,X1,Y1" in r.stderr
    r = dome("--against-fiducial", ",".join(map(str, BOX)), "--drift")
    assert r.returncode != 0 and "two studies" in r.stderr
