"""Camera drift over a whole capture, from every pair of nearby lamps (dome.drift, `dome verify --drift`)."""
import json
import subprocess
import sys

import numpy as np
import pytest

from dome import paths
from dome import stack as st
from dome.camera.simulated import shift_image
from dome.drift import DRIFT_LIMIT_PX, capture_drift, registration_image


@pytest.fixture(scope="module")
def glossy(tmp_path_factory):
    from dome.sim import synth

    scene = synth.Scene(seed=2, lobe=synth.Lobe(kind="ggx"), exposure=0.8)   # a dark, heavy-tailed metal
    s = synth.generate(tmp_path_factory.mktemp("glossy") / "s", scene)
    imgs = [s.read(i) for i in range(len(s.images))]
    return s, imgs, np.array([s.lamp(im.lamp).direction for im in s.images])


def drift_of(imgs, dirs, move=lambda k, img: img):
    return capture_drift([registration_image(move(k, img))[0] for k, img in enumerate(imgs)], dirs)


def test_a_perfectly_registered_stack_reads_no_drift(glossy):
    _, imgs, dirs = glossy
    d = drift_of(imgs, dirs)
    assert d.drift_px < DRIFT_LIMIT_PX / 3 and d.offsets.shape == (len(imgs), 2)


@pytest.mark.parametrize("dx, dy", [(0.25, 0.0), (0.0, 0.25), (-0.18, 0.18)])
def test_a_quarter_pixel_crept_over_the_capture_is_read_along_its_direction(glossy, dx, dy):
    _, imgs, dirs = glossy
    n = len(imgs)
    d = drift_of(imgs, dirs, lambda k, img: shift_image(img, dx * k / (n - 1), -dy * k / (n - 1)))  # +y: image top
    assert d.drift_px >= DRIFT_LIMIT_PX
    # (read short: the phase correlation pulls sub-pixel readings toward whole pixels, see dome.drift)
    assert d.drift[0] == pytest.approx(0.75 * dx, abs=0.06) and d.drift[1] == pytest.approx(0.75 * dy, abs=0.06)


def test_a_knock_midway_reads_as_drift_and_the_positions_show_the_step(glossy):
    _, imgs, dirs = glossy
    d = drift_of(imgs, dirs, lambda k, img: shift_image(img, 0.5, 0.0) if k >= 32 else img)
    assert d.drift[0] >= DRIFT_LIMIT_PX
    step = np.median(d.offsets[32:, 0]) - np.median(d.offsets[:32, 0])
    assert 0.3 <= step <= 0.6


def test_the_real_capture_reads_the_same_drift_from_either_half_of_its_frames():
    s = st.open_stack(paths.realrti_stacks() / "item12")
    grads = [registration_image(s.read(k))[0] for k in range(len(s.images))]
    dirs = np.array([s.lamp(im.lamp).direction for im in s.images])
    even, odd = capture_drift(grads[0::2], dirs[0::2]), capture_drift(grads[1::2], dirs[1::2])
    # Each half is shot over the whole session: a camera moving reads alike in both, shading would not.
    assert np.hypot(*(even.drift - odd.drift)) < 0.1
    assert min(even.drift_px, odd.drift_px) >= DRIFT_LIMIT_PX


def test_frames_the_lamps_do_not_link_or_of_different_sizes_are_refused():
    g = [np.random.default_rng(k).random((64, 80)) for k in range(4)]
    apart = np.array([[1, 0, 1], [-1, 0, 1], [0, 1, 1], [0, -1, 1]], dtype=float)   # 90 deg from one another
    with pytest.raises(ValueError, match="do not link every frame"):
        capture_drift(g, apart, max_deg=35)
    with pytest.raises(ValueError, match="differ in size: 80x64, 90x64"):
        capture_drift(g[:3] + [np.zeros((64, 90))], apart, max_deg=120)
    with pytest.raises(ValueError, match="three frames or more"):
        capture_drift(g[:2], apart[:2])


def test_dome_verify_drift_on_stack_folders(glossy, tmp_path):
    s, _, _ = glossy

    def verify(folder, *extra):
        return subprocess.run([sys.executable, "-m", "dome.cli", "verify", str(folder), "--drift", *extra],
                              capture_output=True, text=True, timeout=120)

    clean = verify(s.root, "--json")
    assert clean.returncode == 0, clean.stderr
    report = json.loads(clean.stdout)
    assert not report["moved"] and report["frames"] == len(s.images) == len(report["positions"])
    real = verify(paths.realrti_stacks() / "item12", "--plot", str(tmp_path / "drift.png"))
    assert real.returncode == 1 and "the camera moved during the capture" in real.stdout
    assert (tmp_path / "drift.png").read_bytes()[:4] == b"\x89PNG"
    missing = verify(tmp_path / "nothing-here")
    assert missing.returncode != 0 and "dome verify" in missing.stderr
