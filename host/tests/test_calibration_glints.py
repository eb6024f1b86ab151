"""How the calibration trusts what it sees (dome.calibration.highlights, adjust, spheres): a glint beside a bright
arc is taken from its high contour and trusted less; the balls' centres come from every lamp's glints, not only
their limbs (a black plate biases the limbs); a ball whose glints disagree with the others' is weighted down and
named; a wrong ball diameter is refused with the diameter the limbs measure, one slightly wrong measured by the
glints."""
import importlib
import re

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from dome.calibration import calibrate
from dome.calibration.highlights import CLEAN_SIGMA_PX, highlight
from dome.calibration.spheres import Sphere, SphereError
from dome.calibration.report import write_report
from dome.sim.calibscene import CalibrationScene, generate
from dome.sim.synth import CameraModel

calibrate_module = importlib.import_module("dome.calibration.calibrate")
adjust_module = importlib.import_module("dome.calibration.adjust")
LAMPS = tuple(range(0, 64, 3))      # 22 lamps, every ring: enough for the glints to place the balls


def _ball_image(glint_at, arc: bool, size=200, centre=(100.0, 100.0), radius=80.0):
    """A (size, size) image of a ball (mirroring a dark dome, 0.05) with a clipped glint of radius 2 px at
    glint_at (col, row) after a 0.8 px blur, and optionally a saturated arc 5 px beside it (the lit plate mirrored
    near the rim) with a bloom's gradient toward it."""
    rr, cc = np.mgrid[0:size, 0:size].astype(float)
    sub = 8
    fine_r, fine_c = np.mgrid[0:size * sub, 0:size * sub].astype(float) / sub - 0.5 + 0.5 / sub
    glint = (np.hypot(fine_c - glint_at[0], fine_r - glint_at[1]) <= 2.0).astype(float)
    img = 0.05 + 3.0 * glint.reshape(size, sub, size, sub).mean(axis=(1, 3))
    if arc:
        d = np.hypot(cc - centre[0], rr - centre[1])
        band = np.abs(d - (np.hypot(glint_at[0] - centre[0], glint_at[1] - centre[1]) + 6.5)) < 1.5
        img = img + 3.0 * (band & (cc < glint_at[0] + 25) & (cc > glint_at[0] - 25))
        img = img + 0.25 * np.exp(-np.abs(d - np.hypot(glint_at[0] - centre[0], glint_at[1] - centre[1]) - 6.5) / 3)
    img = np.minimum(gaussian_filter(img, 0.8), 1.0)
    ball = Sphere(0, centre, radius, np.zeros(3), 25.4, 0.1, 0.0)
    return img, ball


def test_a_glint_beside_a_bright_arc_is_taken_from_its_contour_and_trusted_less():
    """A clean glint: its centroid, to 0.05 px, at the clean sigma. Beside an arc (and its bloom) the centroid is
    pulled toward it; the contour's centre is taken instead, nearer the truth than the centroid, and its sigma
    grows."""
    at = (150.3, 62.7)
    clean, ball = _ball_image(at, arc=False)
    g = highlight(clean, ball)
    assert not g.from_contour and np.hypot(g.col - at[0], g.row - at[1]) < 0.05
    assert g.sigma_px == pytest.approx(CLEAN_SIGMA_PX, abs=0.03)
    busy, ball = _ball_image(at, arc=True)
    g = highlight(busy, ball, expected=at)
    assert g.from_contour and g.sigma_px > 2 * CLEAN_SIGMA_PX
    off_contour = np.hypot(g.col - at[0], g.row - at[1])
    assert off_contour < 0.15 and off_contour < 0.5 * g.disagreement_px   # (the centroid is that far off)


@pytest.fixture(scope="module")
def black_plate(tmp_path_factory):
    """Four balls on a black (2 %) plate, 800 x 600: their limbs come out about 0.2 mm off."""
    return generate(tmp_path_factory.mktemp("glints") / "black",
                    CalibrationScene(camera=CameraModel(width=800, height=600, field_mm=440.0), lamps=LAMPS,
                                     supersample=2, baseplate_albedo=0.02))


def _lamp_rms(cal, stack):
    truth = np.array(stack.truth["lamp_positions_mm"])
    e = np.array([np.linalg.norm(np.array(r.position_mm) - truth[r.lamp]) for r in cal.lamps if r.ok])
    return float(np.sqrt(np.mean(e ** 2)))


def _ball_errors(cal, stack):
    truth = np.array([t["centre_mm"] for t in stack.truth["spheres"]])
    return [float(np.linalg.norm(truth - np.array(s["centre_mm"]), axis=1).min()) for s in cal.spheres]


def test_the_balls_are_placed_by_every_lamps_glints(black_plate, monkeypatch):
    """With the glints: every ball within 0.04 mm (from the limbs' 0.1 mm and more), each ball's move recorded, and
    the lamps closer to the truth by a fifth at least; without (too few lamps to refine, forced here) the limbs' centres."""
    refined = calibrate(black_plate, 25.4)
    assert "refined from every lamp's glints" in refined.method["centres"]
    assert max(_ball_errors(refined, black_plate)) < 0.04
    assert all(s["moved_by_glints_mm"] > 0.05 and s["ray_weight"] == 1.0 for s in refined.spheres)
    monkeypatch.setattr(adjust_module, "MIN_LAMPS", len(LAMPS) + 1)
    limbs = calibrate(black_plate, 25.4)
    assert "the limbs'" in limbs.method["centres"] and min(_ball_errors(limbs, black_plate)) > 0.1
    assert _lamp_rms(refined, black_plate) < 0.8 * _lamp_rms(limbs, black_plate)


def test_a_ball_whose_glints_disagree_is_weighted_down_and_named(black_plate, monkeypatch, tmp_path):
    """Ball 0's glints scattered by 0.4 px (a dented ball, or one nudged during the capture): its rays weigh
    less, it is named in the notes and in red in the report; the others keep their full weight, and every lamp
    stays within the clean capture's 95 % bound of where that puts it, its error within a fifth of the clean one's
    (with its full weight: 1.8 times)."""
    clean = calibrate(black_plate, 25.4)
    rng = np.random.default_rng(3)
    real = calibrate_module.highlight

    def scattered(img, sphere, **kw):
        g = real(img, sphere, **kw)
        if g is not None and sphere.index == 0:
            g.col, g.row = g.col + rng.normal(0, 0.4), g.row + rng.normal(0, 0.4)
        return g

    monkeypatch.setattr(calibrate_module, "highlight", scattered)
    cal = calibrate(black_plate, 25.4)
    weights = [s["ray_weight"] for s in cal.spheres]
    assert weights[0] < 0.3 and weights[1:] == [1.0, 1.0, 1.0], weights
    assert any("weighted down" in n and f"({cal.spheres[0]['centre_px'][0]:.0f}," in n
               for n in cal.method["sphere_notes"])
    beyond = [np.linalg.norm(np.array(a.position_mm) - b.position_mm) - b.bound95_mm
              for a, b in zip(cal.lamps, clean.lamps)]
    assert max(beyond) < 0, beyond
    assert _lamp_rms(cal, black_plate) < 1.2 * _lamp_rms(clean, black_plate)
    html = write_report(cal.as_dict(), tmp_path / "r.html").read_text()
    balls = html[html.index("<h2>balls</h2>"):html.index("<h2>per ring of lamps</h2>")]
    assert balls.count('<tr class="bad">') == 1 and '<tr class="bad"><td>0</td>' in balls and "weighted down" in balls


def test_a_wrong_ball_diameter_is_refused_with_the_measured_one(tmp_path):
    """2-inch balls (50.8 mm) given as 50 mm, on a grey plate: the limbs say so, and nothing is calibrated (every
    lamp would be several millimetres off); the right diameter calibrates."""
    grey = generate(tmp_path / "grey", CalibrationScene(camera=CameraModel(width=800, height=600, field_mm=440.0),
                                                        lamps=(0, 22, 40, 55), supersample=2))
    with pytest.raises(SphereError, match=r"larger than 50 mm across \(about 5[01]\.\d mm\).*--sphere-diameter-mm"):
        calibrate(grey, 25.0)
    assert len(calibrate(grey, 25.4).spheres) == 4


def test_a_diameter_slightly_wrong_is_measured_by_the_glints(black_plate):
    """2-inch balls given as 50.5 mm (0.6 % small: within the limbs' 1 % check): the glints of all the lamps agree
    best at the true size, the calibration says so and uses it, and the lamps come out as with the right diameter
    (held at the wrong one they would be over a millimetre further off on this coarse render, 3 on the bench's).
    The right diameter is kept as given. (On this coarse render the glints measure the radius to +-0.035 mm, so
    an error under about 0.1 mm, 3 sigmas, is within their noise and the given diameter is kept.)"""
    right = calibrate(black_plate, 25.4)
    assert right.method["sphere_radius_used_mm"] == 25.4
    assert right.method["sphere_radius_from_glints_mm"] == pytest.approx(25.4, abs=0.03)
    assert not [n for n in right.method["sphere_notes"] if "across" in n]
    wrong = calibrate(black_plate, 25.25)
    assert wrong.method["sphere_radius_used_mm"] == pytest.approx(25.4, abs=0.03)
    said = [re.search(r"glints say they are ([0-9.]+) ± [0-9.]+ mm across, not 50\.5 mm as given", n)
            for n in wrong.method["sphere_notes"]]
    assert [float(m[1]) for m in said if m] == [pytest.approx(50.8, abs=0.06)], wrong.method["sphere_notes"]
    assert _lamp_rms(wrong, black_plate) < 1.3 * _lamp_rms(right, black_plate)
    held = adjust_module.refine_centres

    def at_the_given_size(*a, **kw):
        return held(*a, **{**kw, "fit_radius": False})

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(calibrate_module, "refine_centres", at_the_given_size)
        assert _lamp_rms(calibrate(black_plate, 25.25), black_plate) > 1.3 * _lamp_rms(right, black_plate)


def test_a_glints_edge_pixels_are_rendered_as_a_dense_render_would():
    """The renderer integrates the pixels a glint's edge crosses at edge_supersample x edge_supersample: its image
    matches one rendered at that density everywhere on the ball, and the 4 x 4 point samples alone do not (a
    camera's pixel integrates the light; point samples alias a one-pixel glint's position)."""
    from dome.sim.calibscene import render

    ball = [(60.0, -40.0, 25.4)]
    lamp = np.array([300.0, 100.0, 400.0])
    lamp *= 520.0 / np.linalg.norm(lamp)

    def image(**kw):
        sc = CalibrationScene(camera=CameraModel(width=800, height=600, field_mm=440.0), blur_px=0.0, noise=False,
                              lamp_radiance=0.9,        # (unclipped: the integration is seen as it is)
                              **kw)
        return render(sc, lamp, ball, np.random.default_rng(0))[..., 0].astype(float)

    dense = image(supersample=16, edge_supersample=0)
    edges = image(supersample=4, edge_supersample=16)
    points = image(supersample=4, edge_supersample=0)
    assert 1 <= (dense > 0.3).sum() <= 30                  # (a glint of a pixel or a few, on this camera)
    r, c = np.unravel_index(np.argmax(dense), dense.shape)
    about = (slice(r - 4, r + 5), slice(c - 4, c + 5))     # (the limb differs too: its plate is sampled, not integrated)
    assert np.abs(points - dense)[about].max() > 0.01      # point samples miss part of the edge
    assert np.abs(edges - dense)[about].max() < 1e-4


def test_a_glint_on_a_sloping_background_is_not_pulled_uphill():
    """The mirrored plate slopes across a glint (here 0.1 per 10 px, under a glint rising 0.6 over it): the
    centroid's floor follows the background's plane, so the glint is placed as on a level one; under a level
    floor it would be pulled uphill."""
    at = (120.4, 90.6)
    img, ball = _ball_image(at, arc=False)
    rr, cc = np.mgrid[0:img.shape[0], 0:img.shape[1]].astype(float)
    dim = np.minimum(0.05 + 0.6 * (img - 0.05), 1.0)           # (unclipped: its tails carry the position)
    sloped = dim + 0.01 * (cc - at[0]) + 0.15
    g = highlight(sloped, ball)
    assert np.hypot(g.col - at[0], g.row - at[1]) < 0.03
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(importlib.import_module("dome.calibration.highlights"), "background_plane", lambda *a: None)
        level = highlight(sloped, ball)
    assert level.col - at[0] > 0.05                             # uphill: toward larger columns
