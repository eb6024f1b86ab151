"""Lamp calibration on rendered sphere captures with ground truth (supersampled glints, blur, noise, saturation,
lamps off nominal): positions, a dead lamp, servicing, bad input."""
import json
import subprocess
import sys

import numpy as np
import pytest

from dome import stack as st
from dome.calibration import calibrate, load_calibration
from dome.sim.calibscene import CalibrationScene, generate

LAMPS = (0, 7, 22, 40, 55, 62)       # every tier


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return generate(tmp_path_factory.mktemp("cal") / "capture", CalibrationScene(lamps=LAMPS, dead_lamps=(7,)))


def test_lamp_centroids_within_3_mm_and_spheres_found(capture):
    cal = calibrate(capture, 25.4, lamps=list(LAMPS))
    truth = np.array(capture.truth["lamp_positions_mm"])
    assert len(cal.spheres) == 4
    for s in cal.spheres:
        nearest = min(np.linalg.norm(np.array(s["centre_mm"]) - t["centre_mm"]) for t in capture.truth["spheres"])
        assert nearest < 0.3, s
    for r in cal.lamps:
        if r.lamp == 7:
            assert not r.ok and "no highlight" in r.message and "fire" in r.message
            continue
        err = np.linalg.norm(np.array(r.position_mm) - truth[r.lamp])
        assert r.ok and err < 3.0, (r.lamp, err)
        assert 0 < r.bound95_mm < 6 and r.rays_used == 4
        assert r.change_mm is not None and r.change_mm > 0      # compared with the nominal position


def test_dome_calibrate_full_and_after_servicing(capture, tmp_path):
    cal1 = tmp_path / "cal1.json"
    r = subprocess.run([sys.executable, "-m", "dome.cli", "calibrate", str(capture.root), "--out", str(cal1),
                        "--tolerance-mm", "20"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and "lamp 7" in r.stdout and "previous calibration stays" in r.stderr
    assert not cal1.exists()                                    # nothing half-written
    r = subprocess.run([sys.executable, "-m", "dome.cli", "calibrate", str(capture.root), "--out", str(cal1),
                        "--tolerance-mm", "20", "--allow-missing"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    first = load_calibration(cal1)
    assert (tmp_path / "cal1.lp").read_text().splitlines()[0] == "5"
    # Lamp 22's flash unit is replaced and sits 6 mm off; the target is shot again (the whole sequence, as a
    # capture session does) and only 22 and 40 are re-measured.
    serviced = generate(tmp_path / "serviced", CalibrationScene(lamps=LAMPS, lamp_offsets_mm={22: (0, 6, 0)}))
    cal2 = tmp_path / "cal2.json"
    r = subprocess.run([sys.executable, "-m", "dome.cli", "calibrate", str(serviced.root), "--lamps", "22,40",
                        "--previous", str(cal1), "--out", str(cal2)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "lamp 22: moved" in r.stdout and "lamp 40" not in r.stdout
    second = load_calibration(cal2)
    by = {x["lamp"]: x for x in second["lamps"]}
    old = {x["lamp"]: x for x in first["lamps"]}
    assert by[0] == old[0] and by[62] == old[62]                # the others are kept as they were
    assert 3.0 < by[22]["change_mm"] < 9.0            # 6 mm, measured twice to about 1.5 mm each
    assert second["method"]["previous"] == first["id"] and second["method"]["partial"] == [22, 40]


def test_capture_without_camera_model_or_spheres_is_refused(capture, tmp_path):
    m = json.loads((capture.root / "stack.json").read_text())
    m["camera"] = None
    (tmp_path / "images").symlink_to(capture.root / "images")
    (tmp_path / "stack.json").write_text(json.dumps(m))
    with pytest.raises(ValueError, match="no camera model"):
        calibrate(tmp_path, 25.4)
    blank = tmp_path / "blank"
    (blank / "images").mkdir(parents=True)
    for k in range(3):
        st.write_image(blank / f"images/lamp{k}.tif", np.full((60, 80, 3), 0.2, np.float32), "uint16")
    st.write_manifest(blank, "blank", [st.Lamp(k, np.array([0, 0, 1.0])) for k in range(3)],
                      [st.StackImage(k, f"images/lamp{k}.tif") for k in range(3)], camera=capture.camera)
    r = subprocess.run([sys.executable, "-m", "dome.cli", "calibrate", str(blank), "--out", str(tmp_path / "c.json")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no sphere found" in r.stderr and not (tmp_path / "c.json").exists()
