"""The lamp check without spheres (dome.fit.lampcheck): on a matte relief, a lamp knocked 5 mm across its line
from the dome's centre is named from its own frame and the fit's normals and albedo; one moved 1 mm, and the
others, are not; a far-light fit has nothing to check."""
import subprocess
import sys

import numpy as np

from dome.fit.lampcheck import LampCheck, check_lamps, held_to_spread
from dome.fit.pipeline import fit_stack
from dome.sim import synth


def _across(p: np.ndarray, mm: float) -> np.ndarray:
    u = p / np.linalg.norm(p)
    t = np.cross(u, [0.0, 0.0, 1.0])
    return mm * t / np.linalg.norm(t)


def test_a_knocked_lamp_is_named_and_the_others_are_not(tmp_path):
    nominal = synth.DomeGeometry().nominal_positions()
    true = nominal.copy()
    true[22] += _across(nominal[22], 5.0)
    true[40] += _across(nominal[40], 1.0)
    relief = synth.Relief(gold_albedo=(0.5, 0.4, 0.3), silver_albedo=(0.4, 0.4, 0.4))
    stack = synth.generate(tmp_path / "s", synth.Scene(camera=synth.CameraModel(320, 240), lobe=synth.Lobe(kind="none"),
                                                      relief=relief, lamp_positions_mm=true.tolist()))
    fit_stack(stack, tmp_path / "fit")
    checks = {c.lamp: c for c in check_lamps(tmp_path / "fit")}
    assert [k for k, c in checks.items() if c.flagged] == [22]
    assert 3.5 < checks[22].offset_mm < 6.5 and checks[22].sigma_mm < 1.0
    assert checks[40].offset_mm < 2.5 and max(c.offset_mm for k, c in checks.items() if k != 22) < 3.0
    moved = np.array(checks[22].estimated_mm) - nominal[22]
    assert np.dot(moved / np.linalg.norm(moved), _across(nominal[22], 1.0)) > 0.8       # the way it moved
    r = subprocess.run([sys.executable, "-m", "dome.cli", "fit", str(stack.root), "--out", str(tmp_path / "f2"),
                        "--export", "none", "--check-lamps", "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "LAMP CHECK: lamp 22 looks" in r.stdout and "dome calibrate --lamps 22" in r.stdout
    assert "lamp 22 looks" in (tmp_path / "f2" / "index.html").read_text()


def test_a_far_light_fit_has_no_lamp_positions_to_check(tmp_path):
    stack = synth.generate(tmp_path / "s", synth.Scene(camera=synth.CameraModel(64, 48)))
    fit_stack(stack, tmp_path / "fit", far=True)
    assert check_lamps(tmp_path / "fit") == []


def test_on_a_glossy_coin_a_knocked_lamp_is_named_and_the_others_are_not(tmp_path):
    """The synthetic coin (dark metal, Lorentzian lobe, on a matte plate): its pixels are read with the fit's lobe,
    so the gloss is predicted rather than taken for a moved lamp; the check after `dome fit` names the lamp knocked
    5 mm and neither the one moved 1 mm nor any other."""
    import json
    nominal = synth.DomeGeometry().nominal_positions()
    true = nominal.copy()
    true[45] += _across(nominal[45], 5.0)
    true[12] += _across(nominal[12], 1.0)
    stack = synth.generate(tmp_path / "s", synth.Scene(camera=synth.CameraModel(320, 240), seed=2,
                                                      lamp_positions_mm=true.tolist()))
    r = subprocess.run([sys.executable, "-m", "dome.cli", "fit", str(stack.root), "--out", str(tmp_path / "f"),
                        "--export", "none", "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    lc = json.loads((tmp_path / "f" / "lampcheck.json").read_text())
    offsets = {c["lamp"]: c["offset_mm"] for c in lc["lamps"]}
    assert [c["lamp"] for c in lc["lamps"] if c["flagged"]] == [45] and "LAMP CHECK: lamp 45 looks" in r.stdout
    assert 3.5 < offsets[45] < 6.5 and max(v for k, v in offsets.items() if k != 45) < 3.0
    assert lc["bar_mm"] < 4.0 and lc["note"] == "" and {c["reading"] for c in lc["lamps"]} == {"lobe"}


def test_on_a_metal_of_another_lobe_shape_the_lambertian_reading_is_kept(tmp_path):
    """GGX gold (a lobe the fit's Lorentzian mispredicts): the reading with the lobes spreads wider than the matte
    pixels' Lambertian one, which is kept; the bar rises over the object's spread (the report then says the check
    reads it poorly). No lamp moved, and at most one is named: on such metals the check's spread is wide, and its
    false alarms are not nil (this render names lamp 41, 10.8 mm against a bar of 9.8, on some machines; docs/
    fitting.md)."""
    from dome.sim.brdf import SUITE

    gold = next(m for m in SUITE if m.name == "gold GGX a0.3")
    stack = synth.generate(tmp_path / "s", synth.Scene(camera=synth.CameraModel(320, 240, field_mm=64.0), seed=1,
                                                      lobe=synth.Lobe(kind="brdf", material=gold)))
    fit_stack(stack, tmp_path / "fit")
    checks = check_lamps(tmp_path / "fit")
    assert len(checks) == 64 and {c.reading for c in checks} == {"lambert"}
    assert min(c.bar_mm for c in checks) > 3.5          # (over 3.5 mm the report's note says so)
    assert sum(c.flagged for c in checks) <= 1


def test_an_object_read_less_well_raises_the_bar_over_its_own_spread():
    """Where the unmoved lamps read several mm off (the check's own spread), only a lamp beyond that spread is
    named, and the bar says how far that is."""
    rng = np.random.default_rng(1)
    offsets = np.r_[rng.uniform(2.0, 6.0, 60), 5.5, 30.0]
    checks = [LampCheck(k, [0.0] * 3, [0.0] * 3, float(o), 0.3, 500, o > 3.0) for k, o in enumerate(offsets)]
    held = held_to_spread(checks)
    bar = held[0].bar_mm
    assert 6.0 < bar < 30.0
    assert [c.lamp for c in held if c.flagged] == [61]
    assert held_to_spread(checks[:5]) == checks[:5]          # too few lamps to tell a spread: as they were


def test_lamps_fitted_together_each_find_their_own_offset_and_one_its_samples_miss_stays_put():
    """The lamps' robust fits share array operations: each must still find its own offset (two lamps moved
    differently, a third not), and a lamp behind every sample (its frame all shadow) must neither move nor stop the
    others' fits."""
    from dome.fit.lampcheck import NEUTRAL_LOBE, Pixels, _fit_lamps

    rng = np.random.default_rng(3)
    n = 400
    pts = np.column_stack([rng.uniform(-60, 60, n), rng.uniform(-45, 45, n), np.zeros(n)])
    normals = np.tile([0.0, 0.0, 1.0], (n, 1))
    px = Pixels(np.arange(n), np.arange(n), normals, rng.uniform(0.3, 0.6, n), np.tile(NEUTRAL_LOBE, (n, 1)),
                normals.copy(), np.zeros(n, dtype=bool))
    X0 = np.array([[350.0, 0.0, 250.0], [-250.0, 250.0, 250.0], [0.0, -350.0, 250.0], [0.0, 0.0, -400.0]])
    moved = [X0[0] + _across(X0[0], 6.0), X0[1] + _across(X0[1], 2.5), X0[2], X0[3]]
    meas = np.stack([1.7 * px.albedo * np.clip((x - pts)[:, 2] / np.linalg.norm(x - pts, axis=1), 0, None)
                     * (500.0 / np.linalg.norm(x - pts, axis=1)) ** 2 for x in moved])
    checks = _fit_lamps([0, 1, 2, 3], X0, pts, px, meas, np.zeros_like(meas, dtype=bool), 500.0, 3.0,
                        np.array([0.0, 0.0, 900.0]), "lambert")
    assert [round(c.offset_mm, 2) for c in checks[:3]] == [6.0, 2.5, 0.0]
    assert checks[0].flagged and not checks[1].flagged and not checks[2].flagged
    assert checks[3].offset_mm == 0.0 and not checks[3].flagged
