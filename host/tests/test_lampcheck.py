"""The lamp check without spheres (dome.fit.lampcheck): on a matte relief, a lamp knocked 5 mm across its line
from the dome's centre is named from its own frame and the fit's normals and albedo; one moved 1 mm, and the
others, are not; a far-light fit has nothing to check."""
import subprocess
import sys

import numpy as np

from dome.fit.lampcheck import check_lamps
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


def test_on_a_glossy_coin_the_check_raises_its_own_bar_and_names_no_unmoved_lamp(tmp_path):
    """The synthetic coin (dark metal on a matte plate): unmoved lamps read several mm off; the check runs after
    every `dome fit` and names none of them, saying how far a lamp would have to move to be named."""
    import json
    stack = synth.generate(tmp_path / "s", synth.Scene(camera=synth.CameraModel(320, 240), seed=2))
    r = subprocess.run([sys.executable, "-m", "dome.cli", "fit", str(stack.root), "--out", str(tmp_path / "f"),
                        "--export", "none", "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    lc = json.loads((tmp_path / "f" / "lampcheck.json").read_text())
    assert lc["flagged"] == [] and "LAMP CHECK" not in r.stdout
    assert max(c["offset_mm"] for c in lc["lamps"]) > lc["tolerance_mm"]      # (what a fixed 3 mm would have named)
    assert lc["bar_mm"] > max(c["offset_mm"] for c in lc["lamps"]) and "matte object" in lc["note"]
    assert "unmoved lamps read up to" in (tmp_path / "f" / "index.html").read_text()
