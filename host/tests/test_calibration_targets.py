"""Sphere detection on any target (dome.calibration.spheres): balls darker than a lit grey or white plate and
brighter than a black one, under a dark or a lit dome interior, found by their limbs; a ball partly outside the
frame and a ball whose limb does not fit are left out and named; balls touching are told apart; balls can be pointed
at by hand."""
import numpy as np
import pytest

from dome.calibration.calibrate import MONO, target_image
from dome.calibration.spheres import SphereError, find_spheres
from dome.sim.calibscene import CalibrationScene, generate
from dome.sim.synth import CameraModel

LAMPS = tuple(range(0, 64, 5))


def _capture(tmp_path, name, **scene):
    sc = CalibrationScene(camera=CameraModel(width=800, height=600, field_mm=440.0), lamps=LAMPS, supersample=2,
                          **scene)
    s = generate(tmp_path / name, sc)
    imgs = np.stack([(s.read(i) * MONO).sum(axis=2) for i in range(len(s.images))])
    return s, target_image(imgs)


def _errors(stack, found):
    truth = [np.array(t["centre_mm"]) for t in stack.truth["spheres"]]
    return [float(min(np.linalg.norm(f.centre_mm - t) for t in truth)) for f in found]


@pytest.mark.parametrize("plate", [0.02, 0.18, 0.80])
@pytest.mark.parametrize("interior", [0.0, 0.3])
def test_balls_are_found_on_black_grey_and_white_plates_under_a_dark_or_lit_dome(tmp_path, plate, interior):
    """Every ball to 0.3 mm, but on a black plate under a lit dome: there two balls' limbs (seen obliquely, the
    lit interior's horizon in their mirror lying across the limb) are left out and named, and the other two are
    found to 0.3 mm."""
    stack, img = _capture(tmp_path, "t", baseplate_albedo=plate, interior_radiance=interior)
    notes = []
    found = find_spheres(img, stack.camera, 25.4, expected=4, notes=notes)
    errors = _errors(stack, found)
    assert max(errors) < 0.3, errors
    if plate == 0.02 and interior > 0:
        assert len(found) >= 2 and len(notes) == 4 - len(found)
        assert all("left out: its limb fits a circle to" in n for n in notes)
    else:
        assert len(found) == 4 and not notes


def test_a_ball_partly_outside_the_frame_is_left_out_and_named(tmp_path):
    stack, img = _capture(tmp_path, "edge", spheres=[(-170.0, -120.0, 25.4), (0.0, 150.0, 25.4)],
                          placement_error_mm=0.0)
    notes = []
    found = find_spheres(img, stack.camera, 25.4, notes=notes)
    assert len(found) == 1 and _errors(stack, found)[0] < 0.3
    assert len(notes) == 1 and "partly outside the frame: left out; move it inward" in notes[0]
    alone, img = _capture(tmp_path, "alone", spheres=[(0.0, 150.0, 25.4)], placement_error_mm=0.0)
    with pytest.raises(SphereError, match=r"no sphere found.*partly outside the frame: left out; move it inward"):
        find_spheres(img, alone.camera, 25.4)


def test_balls_pointed_at_by_hand_are_fitted_from_there(tmp_path):
    """--sphere-hint: given only a rough position (20 px off), the ball is fitted as found by itself; a hint
    where there is no ball finds nothing there."""
    stack, img = _capture(tmp_path, "hint")
    auto = find_spheres(img, stack.camera, 25.4, expected=4)
    hinted = find_spheres(img, stack.camera, 25.4, hints=[(s.centre_px[0] + 14, s.centre_px[1] - 14) for s in auto])
    assert [round(s.centre_px[0], 1) for s in hinted] == [round(s.centre_px[0], 1) for s in auto]
    assert max(_errors(stack, hinted)) < 0.3
    with pytest.raises(SphereError, match="no sphere found"):
        find_spheres(img, stack.camera, 25.4, hints=[(400.0, 300.0)])


@pytest.mark.parametrize("plate", [0.18, 0.02])
def test_balls_touching_each_other_are_told_apart(tmp_path, plate):
    """Two balls 1 mm apart (their limbs meet in the image) and a third: each found, to 0.3 mm."""
    stack, img = _capture(tmp_path, "touching", spheres=[(-25.9, 0.0, 25.4), (25.9, 0.0, 25.4), (-170.0, -120.0, 25.4)],
                          placement_error_mm=0.0, baseplate_albedo=plate)
    notes = []
    found = find_spheres(img, stack.camera, 25.4, notes=notes)
    assert len(found) == 3 and not notes and max(_errors(stack, found)) < 0.3


def test_a_ball_of_another_size_among_the_others_is_left_out_and_named(tmp_path):
    """A 52.4 mm ball among 2-inch ones: its limb fits a circle, but its depth check disagrees with the others'
    (the plane prior would put its centre wrong): left out, named; the three others found."""
    stack, img = _capture(tmp_path, "odd", spheres=[(-170.0, -120.0, 25.4), (170.0, -120.0, 26.2),
                                                    (-170.0, 120.0, 25.4), (170.0, 120.0, 25.4)])
    notes = []
    found = find_spheres(img, stack.camera, 25.4, notes=notes)
    assert len(found) == 3 and max(_errors(stack, found)) < 0.3
    assert len(notes) == 1 and "nearer than the baseplate does" in notes[0] and "not of the diameter given" in notes[0]
