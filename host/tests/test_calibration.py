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
    (tmp_path / "a-file").write_text("")
    r = subprocess.run([sys.executable, "-m", "dome.cli", "calibrate", str(serviced.root), "--lamps", "22,40",
                        "--previous", str(cal1), "--out", str(tmp_path / "a-file" / "cal2.json")],
                       capture_output=True, text=True, timeout=300)                  # refused before the work
    assert r.returncode == 2 and "cannot write in" in r.stderr and "(not a folder)" in r.stderr, r.stderr
    cal2 = tmp_path / "new" / "folder" / "cal2.json"                                  # a folder not made yet
    r = subprocess.run([sys.executable, "-m", "dome.cli", "calibrate", str(serviced.root), "--lamps", "22,40",
                        "--previous", str(cal1), "--out", str(cal2)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and cal2.exists() and cal2.with_suffix(".lp").exists(), r.stderr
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


def test_one_sphere_moved_between_positions(tmp_path):
    """Three captures of a single ball in three places: their rays add up as three spheres would."""
    places = [(-170.0, -120.0, 25.4), (170.0, -120.0, 25.4), (0.0, 105.0, 25.4)]    # (each wholly in the frame)
    caps = [generate(tmp_path / f"pos{i}", CalibrationScene(lamps=(0, 22, 55), spheres=[p])) for i, p in
            enumerate(places)]
    cal = calibrate([c.root for c in caps], 25.4, spheres=1)
    truth = np.array(caps[0].truth["lamp_positions_mm"])
    assert len(cal.spheres) == 3 and [s["index"] for s in cal.spheres] == [0, 1, 2]
    assert len(cal.method["capture"]) == 3
    for r in cal.lamps:
        assert r.ok and r.rays_used == 3, r
        assert np.linalg.norm(np.array(r.position_mm) - truth[r.lamp]) < 3.0, r


@pytest.fixture(scope="module")
def white(tmp_path_factory):
    from dome.sim.calibscene import WhiteTargetScene, generate_white
    from dome.sim.synth import CameraModel

    scene = WhiteTargetScene(camera=CameraModel(width=240, height=180, field_mm=440.0), dead_lamps=(9,))
    return generate_white(tmp_path_factory.mktemp("white") / "white", scene)


def _positions_only(white):
    from dome.calibration.calibrate import Calibration, LampResult

    return Calibration("cal-x", "", white.camera, {"spheres": 4, "tolerance_mm": 3.0},
                       [], [LampResult(k, True, p, (np.array(p) / np.linalg.norm(p)).tolist(), 0.5, 0.2, 4)
                            for k, p in enumerate(white.truth["lamp_positions_mm"])])


def test_white_target_gives_each_lamps_output_colour_and_falloff(white):
    from dome.calibration.calibrate import add_outputs

    true = np.array(white.truth["lamp_gains"])
    cal = _positions_only(white)
    failed = add_outputs(cal, white.root, target_height_mm=2.0, grid=(3, 4))
    assert [o.lamp for o in failed] == [9] and "did the lamp fire" in failed[0].message
    lit = [r for r in cal.lamps if r.gain]
    assert len(lit) == 63 and cal.id != "cal-x"                 # a new version
    got = np.array([r.gain for r in lit])
    want = true[[r.lamp for r in lit]]
    want = want / np.median(want, axis=0)                         # the same normalisation: the median lamp is 1
    assert np.abs(got / want - 1).max() < 0.01
    for r in lit:
        assert abs(r.intensity - np.dot(r.gain, [0.2126, 0.7152, 0.0722])) < 1e-5
        assert np.allclose(np.array(r.colour) * r.intensity, r.gain, atol=1e-5)
        g = np.array(r.grid)
        assert g.shape == (3, 4) and g[1, 1:3].min() > 0.97     # flat in the middle ...
        assert g[[0, 0, 2, 2], [0, 3, 0, 3]].min() < 0.99       # ... falling off toward the corners (the beam)


def test_dome_calibrate_white_offline_keeps_the_positions_and_refuses_a_dead_lamp(white, tmp_path):
    from dome.calibration.calibrate import write_calibration

    prev = write_calibration(_positions_only(white), tmp_path / "prev.json")
    out = tmp_path / "new.json"
    cmd = [sys.executable, "-m", "dome.cli", "calibrate", "--white", str(white.root), "--previous", str(prev),
           "--target-height-mm", "2", "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "lamp 9: the white target is dark" in r.stdout and not out.exists()
    r = subprocess.run(cmd + ["--allow-missing"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "63 lamps' output measured" in r.stdout
    new, old = load_calibration(out), load_calibration(prev)
    assert new["method"]["previous"] == old["id"] and new["method"]["intensity"]["target_height_mm"] == 2.0
    assert [x["position_mm"] for x in new["lamps"]] == [x["position_mm"] for x in old["lamps"]]
    assert new["lamps"][9]["gain"] is None and new["lamps"][10]["gain"] is not None
    r = subprocess.run([sys.executable, "-m", "dome.cli", "calibrate", "--white", str(white.root), "--out",
                        str(tmp_path / "x.json")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--previous" in r.stderr


def test_camera_intrinsics_and_pose_from_rendered_checkerboards(tmp_path):
    from dome.calibration.camera import load_camera_file
    from dome.optics import pixel_rays, project
    from dome.sim.boards import board_pose, render_board

    cam = {"width": 640, "height": 480, "fx": 820.0, "fy": 820.0, "cx": 322.0, "cy": 236.0,
           "distortion": [-0.09, 0.02, 0, 0, 0]}
    views = []
    for k, (tx, ty, x, y, z) in enumerate([(0, 0, 0, 0, 560), (25, 0, -40, 20, 540), (-25, 0, 40, -20, 560),
                                           (0, 25, 30, 30, 580), (0, -25, -30, -30, 520), (20, 20, -60, 40, 600),
                                           (-20, -20, 60, -40, 540), (15, -20, 0, 50, 500)]):
        path = tmp_path / f"view{k}.png"
        st.write_image(path, np.repeat(render_board(cam, *board_pose(tx, ty, (x, y, z)), seed=k)[..., None] ** 2.2,
                                       3, axis=2), "uint16")
        views.append(str(path))
    st.write_image(tmp_path / "blank.png", np.full((480, 640, 3), 0.3, np.float32), "uint16")
    # The board lying on the baseplate, first inner corner at (-100, 62.5, 0) mm; the camera 560 mm up, 3 mm off.
    centre, origin = np.array([3.0, -2.0, 560.0]), np.array([-100.0, 62.5, 0.0])
    down = np.diag([1.0, -1.0, -1.0])
    plate = render_board(cam, down.T @ down, down.T @ (origin - centre), seed=99)
    st.write_image(tmp_path / "plate.png", np.repeat(plate[..., None] ** 2.2, 3, axis=2), "uint16")
    out = tmp_path / "camera.json"
    r = subprocess.run([sys.executable, "-m", "dome.cli", "camera-calibrate", *views, str(tmp_path / "blank.png"),
                        "--board", "9x6", "--square-mm", "25", "--plate-image", str(tmp_path / "plate.png"),
                        "--board-origin-mm=-100,62.5,0", "--out", str(out)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert "blank.png: board not found" in r.stdout and "8 views" in r.stdout
    got = load_camera_file(out)
    assert abs(got["fx"] / 820 - 1) < 0.005 and abs(got["fy"] / 820 - 1) < 0.005
    assert abs(got["cx"] - 322) < 3 and abs(got["cy"] - 236) < 3
    assert abs(got["distortion"][0] + 0.09) < 0.01
    assert np.linalg.norm(np.array(got["position_mm"]) - centre) < 5.0
    # Rays and projection through the distorted model are each other's inverse.
    rays = pixel_rays(got, [5.0, 320.0, 630.0], [4.0, 240.0, 470.0])
    back = project(got, np.array(got["position_mm"]) + 500 * rays)
    assert np.abs(back - [[5, 4], [320, 240], [630, 470]]).max() < 1e-3
    r = subprocess.run([sys.executable, "-m", "dome.cli", "camera-calibrate", str(tmp_path / "blank.png"),
                        "--square-mm", "25", "--out", str(tmp_path / "c2.json")], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "three or more" in r.stderr and not (tmp_path / "c2.json").exists()


def test_calibration_file_exports_and_report(capture, tmp_path):
    import re

    from dome.calibration.calibrate import write_calibration

    cal = calibrate(capture, 25.4, lamps=[0, 22, 55], reference_label="previous")
    for r, change in zip(cal.lamps, (0.4, 9.0, 1.2)):              # lamp 22 moved since the previous calibration
        r.change_mm = change
    cal.lamps[2].gain, cal.lamps[2].intensity = [1.1, 1.1, 1.1], 1.1
    path = write_calibration(cal, tmp_path / "c.json")
    # The .dome as relight itself loads it (its Dome::load, through domeprobe): the lamps in relight's frame, whose
    # origin is the baseplate point at the image centre, to 0.01 mm.
    from dome.lightfiles import image_centre_mm

    from relight_tools import domeprobe

    parsed = domeprobe(path.with_suffix(".dome"))
    mine = np.array([r.position_mm for r in cal.lamps]) - image_centre_mm(cal.camera)
    assert parsed["lightConfiguration"] == "lights3d" and parsed["ledAdjust"] == 3
    assert np.abs(parsed["used"] - mine).max() < 0.01 and np.abs(parsed["positions3d"] - mine).max() < 0.01
    assert np.allclose(parsed["directions"], mine / np.linalg.norm(mine, axis=1, keepdims=True), atol=1e-5)
    width = cal.camera["width"] * cal.camera["position_mm"][2] / cal.camera["fx"]
    assert abs(parsed["imageWidth"] - width) < 0.01
    assert abs(parsed["domeDiameter"] - 2 * np.median(np.linalg.norm(mine, axis=1))) < 0.01
    adjust = json.loads(path.with_suffix(".dome").read_text())["ledAdjust"]     # (domeprobe prints only the count)
    assert adjust[0] == {"r": 1.0, "g": 1.0, "b": 1.0}                 # not measured: no correction
    assert abs(adjust[2]["g"] - 1 / 1.1) < 1e-5                        # relight multiplies pixel values by it
    html = path.with_suffix(".html").read_text()
    assert html.count("data:image/png;base64,") >= 3
    bad = re.findall(r'<tr class="bad"><td>(\d+)</td>', html)
    assert bad == ["22"] and "Out of tolerance or failed: lamps 22" in html
    assert path.with_suffix(".lp").read_text().splitlines()[0] == "3"


def test_unreadable_image_and_too_few_spheres_are_reported_per_lamp(capture, tmp_path):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(capture.root, broken)
    victim = broken / "images" / "lamp22.tif"
    victim.write_bytes(victim.read_bytes()[:2000])                    # cut off: a copy that never finished
    out = tmp_path / "c.json"
    r = subprocess.run([sys.executable, "-m", "dome.cli", "calibrate", str(broken), "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "lamp22.tif" in r.stderr and "no calibration file was written" in r.stderr
    assert not out.exists() and not out.with_suffix(".lp").exists()
    cal = calibrate(capture, 25.4, spheres=1, lamps=[0, 22])       # one ball: one ray per lamp
    assert [r.ok for r in cal.lamps] == [False, False]
    assert all("at least two spheres" in r.message for r in cal.lamps)


@pytest.mark.parametrize("offset_mm, side", [(-15.0, "inside"), (15.0, "outside")])
def test_a_lamp_mounted_off_the_shell_is_placed_by_its_rays_in_a_rendered_capture(tmp_path, offset_mm, side):
    """Through the images: lamp 22's flash unit mounted 15 mm nearer the dome's centre than its neighbours, or
    farther (the renderer moves it; nothing else knows), is said to be off the shell and placed to 3 mm by its
    rays; the lamps on the shell are not."""
    from dome.nominal import DomeGeometry

    u = DomeGeometry().nominal_positions()[22]
    u = u / np.linalg.norm(u)
    lamps = (0, 22, 40, 55)
    capture = generate(tmp_path / "capture", CalibrationScene(lamps=lamps, lamp_offsets_mm={22: tuple(offset_mm * u)}))
    cal = calibrate(capture, 25.4, lamps=list(lamps))
    truth = np.array(capture.truth["lamp_positions_mm"])
    by_lamp = {r.lamp: r for r in cal.lamps}
    err22 = np.linalg.norm(np.array(by_lamp[22].position_mm) - truth[22])
    assert by_lamp[22].ok and err22 < 3.0, err22
    assert f"{side} the dome shell" in by_lamp[22].message, by_lamp[22].message
    for k in (0, 40, 55):
        assert "dome shell" not in by_lamp[k].message, by_lamp[k].message
        assert np.linalg.norm(np.array(by_lamp[k].position_mm) - truth[k]) < 3.0
