"""Beam falloff in the fit: each lamp's beam over the image (the white-card calibration's grid, in stack.json) is
divided out of its samples, bilinearly between the grid's cell centres, so a lamp that lights the object unevenly
does not bend the normals."""
import json
import shutil

import numpy as np
import pytest
from scipy import ndimage

from dome.fit import FitParams
from dome.fit.kernels.strip import beam_at
from dome.fit.pipeline import FitError, fit_stack, lamp_beams
from dome.fit.report import truth_errors
from dome.sim import synth
from dome import stack as st


def test_the_beam_is_interpolated_bilinearly_between_cell_centres_and_clamped_outside():
    rng = np.random.default_rng(4)
    beam = rng.uniform(0.7, 1.3, (3, 4, 5))
    for gy, gx in [(0.0, 0.0), (1.5, 2.25), (2.9, 3.99), (3.0, 4.0), (-1.0, 7.0)]:
        fall = np.ones(3)
        beam_at(beam, gy, gx, fall)
        want = [ndimage.map_coordinates(beam[k], [[np.clip(gy, 0, 3)], [np.clip(gx, 0, 4)]], order=1)[0]
                for k in range(3)]
        assert 1 / fall == pytest.approx(want, rel=1e-12)


def test_a_uneven_beam_bends_the_normals_unless_the_fit_divides_it_out(tmp_path):
    """Lamps whose beams fall off by 20 % across the field: with their grids in stack.json the normals are as good
    as under even lamps; without, several times worse."""
    relief = synth.Relief(gold_albedo=(0.5, 0.4, 0.3), silver_albedo=(0.4, 0.4, 0.4))
    common = dict(camera=synth.CameraModel(160, 120), lobe=synth.Lobe(kind="none"), relief=relief)
    synth.generate(tmp_path / "with", synth.Scene(beam_tilt=0.2, beam_grid=(6, 8), **common))
    synth.generate(tmp_path / "flat", synth.Scene(**common))
    shutil.copytree(tmp_path / "with", tmp_path / "without")
    m = json.loads((tmp_path / "without" / "stack.json").read_text())
    for lamp in m["lamps"]:
        assert np.shape(lamp.pop("beam")) == (6, 8)
    (tmp_path / "without" / "stack.json").write_text(json.dumps(m))
    err = {}
    for name in ("with", "without", "flat"):
        fit_stack(tmp_path / name, tmp_path / f"fit-{name}", FitParams())
        err[name] = truth_errors(tmp_path / f"fit-{name}")["normals"]["mean"]
    assert json.loads((tmp_path / "fit-with" / "fit.json").read_text())["beam_grid"] == [6, 8]
    assert err["with"] < err["flat"] + 0.05 and err["without"] > 4 * err["with"], err


def test_beam_grids_of_unequal_size_are_refused_and_missing_cells_take_their_neighbours(tmp_path):
    s = synth.generate(tmp_path / "s", synth.Scene(camera=synth.CameraModel(32, 24), beam_tilt=0.2, beam_grid=(2, 3)))
    s.lamps[0].beam = [[1.0, float("nan"), 1.2], [0.9, 1.0, 1.1]]
    assert lamp_beams(s)[s.lamp_indices.index(0)][0, 1] in (1.0, 1.2)     # its nearest cell's
    s.lamps[1].beam = [[1.0, 1.0], [1.0, 1.0]]
    with pytest.raises(FitError, match="beam grids differ in size"):
        lamp_beams(s)
    assert lamp_beams(st.open_stack(synth.generate(tmp_path / "n", synth.Scene(camera=synth.CameraModel(32, 24))
                                                   ).root)).shape[0] == 0
